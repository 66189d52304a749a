"""The occlusal plane splits the jaws of a tilted head (toothseg.ct.numbering.occlusal_plane)."""

from __future__ import annotations

import numpy as np
import pytest

from toothseg.ct.evaluate import score_phantom
from toothseg.ct.numbering import occlusal_plane
from toothseg.ct.phantom import make_phantom
from toothseg.ct.pipeline import reconstruct


def _tilt(a_deg: float, b_deg: float) -> np.ndarray:
    n = np.array([np.tan(np.deg2rad(a_deg)), np.tan(np.deg2rad(b_deg)), 1.0])
    result: np.ndarray = n / np.linalg.norm(n)
    return result


def _two_jaws(normal: np.ndarray, level: float, gap: float, seed: int = 0) -> np.ndarray:
    """Points of two 20 mm slabs of teeth either side of a plane, ``gap`` mm apart, their area
    growing away from it, with a few cusps reaching across it."""
    rng = np.random.default_rng(seed)
    ex = np.array([1.0, 0.0, 0.0]) - normal * normal[0]
    ex /= np.linalg.norm(ex)
    ey = np.cross(normal, ex)
    n = 40_000
    u, v = rng.uniform(-25, 25, n), rng.uniform(-20, 20, n)
    # crowns narrow towards their cusps: the area grows away from the plane
    h = np.where(rng.random(n) < 0.5, 1.0, -1.0) * (gap / 2 + 20.0 * np.sqrt(rng.random(n)))
    cusps = rng.random(n) < 0.02
    h[cusps] = rng.uniform(-1.0, 1.0, cusps.sum())
    pts: np.ndarray = u[:, None] * ex + v[:, None] * ey + (level + h)[:, None] * normal
    return pts


@pytest.mark.parametrize(("a", "b"), [(0.0, 0.0), (18.0, 0.0), (-12.0, 9.0), (25.0, -20.0)])
def test_plane_of_two_tilted_jaws(a: float, b: float):
    normal = _tilt(a, b)
    pts = _two_jaws(normal, -44.0, 1.0)
    got, level, strength = occlusal_plane(pts)
    angle = np.degrees(np.arccos(np.clip(got @ normal, -1.0, 1.0)))
    assert angle < 1.5, (got, normal)
    assert abs(level - (-44.0)) < 1.0
    assert got[2] > 0  # towards S, the upper jaw
    assert strength > 0.8


def test_one_jaw_has_no_strong_plane():
    """A volume with one jaw: crowns and roots give no valley to split at."""
    rng = np.random.default_rng(1)
    n = 30_000
    pts = np.stack([rng.uniform(-25, 25, n), rng.uniform(-20, 20, n), rng.uniform(0, 20, n)], 1)
    assert occlusal_plane(pts)[2] < 0.5


def test_empty_points():
    normal, level, strength = occlusal_plane(np.zeros((0, 3)))
    assert normal.tolist() == [0.0, 0.0, 1.0] and strength == 0.0


def test_head_pitched_20_degrees_is_numbered_right():
    """A head pitched by 20° in the scanner, mouth closed (cusps overlap 0.4 mm): the posterior
    upper teeth lie lower in world S than the anterior lower ones' crowns; the jaws, axes
    and numbers still come out right."""
    ph = make_phantom(
        spacing=(0.5, 0.5, 0.5),
        quadrants=(1, 4),
        missing=(14, 15, 44, 45, 18, 48),
        pose=(0.0, 20.0, 0.0),
        seed=4,
        supersample=1,
    )
    res = reconstruct(ph.volume)
    sc = score_phantom(res, ph)
    assert sc["n_true"] == 10
    assert sc["found_fraction"] == 1.0 and sc["merged_pairs"] == []
    assert sc["fdi_accuracy"] == 1.0, sc["per_tooth"]
    assert "occlusal_plane" in res.timings_ms
    for t in res.teeth:
        # crowns face the other jaw: each axis within 25° of the true one, same sense
        truth = ph.teeth[t.fdi].axis
        assert float(t.axis_direction @ truth) > np.cos(np.deg2rad(25.0)), (t.fdi, t.axis_direction)
