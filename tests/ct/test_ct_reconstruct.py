"""Complete teeth (issue 14): CT roots registered to and fused with optical crowns.

Small phantoms (four upper teeth, 0.5 mm CT, 0.25 mm scan) keep this fast; the bars are
measured on whole jaws by benchmarks/bench_reconstruct.py.
"""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np
import pytest
import trimesh
from gltf_validator import problems as _problems
from gltf_validator import validate

from toothseg.cli import main
from toothseg.ct.complete import complete_teeth, crown_points, load_landmarks
from toothseg.ct.fusion import clip_below, fuse_tooth
from toothseg.ct.optical_phantom import make_pair, random_similarity
from toothseg.ct.pipeline import reconstruct
from toothseg.ct.recon_eval import registration_errors, score_complete, voxelize
from toothseg.ct.register import register, umeyama
from toothseg.ct.surface import mesh_checks, self_intersections
from toothseg.errors import NoTeethError, RegistrationError, ToothSegError
from toothseg.geometry.topology import vertex_normals
from toothseg.io.volume import Volume, write_nifti

KEEP = (11, 12, 13, 14)
MISSING = tuple(c for c in range(11, 19) if c not in KEEP)


def _pair(seed: int, pose_seed: int):
    return make_pair(
        jaw="upper",
        ct_jaws=("upper",),
        quadrants=(1,),
        missing=MISSING,
        spacing=(0.5,) * 3,
        supersample=1,
        seed=seed,
        pose_seed=pose_seed,
        optical_res_mm=0.25,
        holes=4,
    )


@pytest.fixture(scope="module")
def pair():
    return _pair(1, 3)


@pytest.fixture(scope="module")
def ct(pair):
    return reconstruct(pair.ct.volume)


@pytest.fixture(scope="module")
def result(pair, ct):
    return complete_teeth(ct, (pair.vertices, pair.faces))


def test_pair_knows_its_truth(pair):
    # a similarity within the drawn ranges
    s = np.cbrt(np.linalg.det(pair.matrix[:3, :3]))
    assert abs(s - pair.scale) < 1e-9 and 0.95 <= s <= 1.05
    r = pair.matrix[:3, :3] / s
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-9)
    # scanner noise of about 20 µm along the normal
    dev = np.linalg.norm(pair.vertices - pair.clean_vertices, axis=1)
    assert 0.01 < float(np.sqrt((dev**2).mean())) < 0.03
    # crowns of the three teeth and gum; an open scan with holes, nothing crossing
    assert set(np.unique(pair.vertex_fdi)) == {0, *KEEP}
    m = trimesh.Trimesh(pair.vertices, pair.faces, process=False)
    assert not m.is_watertight
    assert self_intersections(pair.vertices, pair.faces) == 0
    # finer than the CT: mean edge well under the 0.5 mm voxel
    assert m.edges_unique_length.mean() < 0.3


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(0)
    m = random_similarity(rng, np.zeros(3))
    p = rng.normal(0, 10, (50, 3))
    est = umeyama(p, p @ m[:3, :3].T + m[:3, 3])
    assert np.allclose(est, m, atol=1e-9)


@pytest.mark.parametrize("pose", [11, 12])
def test_registration_from_a_random_pose(pair, ct, pose):
    """No landmarks; the scan in yet another random pose (any rotation, +-50 mm, +-5 %)."""
    rng = np.random.default_rng(pose)
    m = random_similarity(rng, pair.vertices.mean(0))
    v = pair.vertices @ m[:3, :3].T + m[:3, 3]
    src, src_n = crown_points(ct.teeth)
    reg = register(src, src_n, v, vertex_normals(v, pair.faces), seed=pose)
    allv = np.concatenate([t.vertices for t in ct.teeth])
    err = registration_errors(reg.matrix, m @ pair.matrix, allv)
    assert err["rms_mm"] < 0.2
    assert err["rotation_deg"] < 1.0  # four teeth: a short lever arm (whole jaws: benchmark)
    assert err["scale_pct"] < 1.0
    assert reg.inlier_fraction > 0.8


def test_tilted_starts_are_five_times_the_hypotheses_and_still_find_the_pose(pair, ct):
    """The third round of complete_teeth: the PCA starts also tilted by ±15° about the
    crowns' first two axes."""
    rng = np.random.default_rng(13)
    m = random_similarity(rng, pair.vertices.mean(0))
    v = pair.vertices @ m[:3, :3].T + m[:3, 3]
    src, src_n = crown_points(ct.teeth)
    n = vertex_normals(v, pair.faces)
    plain = register(src, src_n, v, n, seed=1)
    tilted = register(src, src_n, v, n, seed=1, tilts_deg=(15.0,))
    assert tilted.hypotheses == 5 * plain.hypotheses == 120
    err = registration_errors(
        tilted.matrix, m @ pair.matrix, np.concatenate([t.vertices for t in ct.teeth])
    )
    assert err["rms_mm"] < 0.2 and err["rotation_deg"] < 1.0 and err["scale_pct"] < 1.0


def test_landmarks_start(pair, ct, tmp_path):
    src, src_n = crown_points(ct.teeth)
    pts = np.array([t.cej for t in ct.teeth] + [ct.teeth[0].apex])
    opt = pts @ pair.matrix[:3, :3].T + pair.matrix[:3, 3] + 0.5  # rough clicks, 0.5 mm off
    f = tmp_path / "pairs.json"
    f.write_text(
        json.dumps(
            {
                "pairs": [
                    {"ct": a.tolist(), "optical": b.tolist()} for a, b in zip(pts, opt, strict=True)
                ]
            }
        )
    )
    lm = load_landmarks(f)
    reg = register(
        src, src_n, pair.vertices, vertex_normals(pair.vertices, pair.faces), landmarks=lm
    )
    assert reg.method.startswith("landmarks")
    err = registration_errors(
        reg.matrix, pair.matrix, np.concatenate([t.vertices for t in ct.teeth])
    )
    assert err["rms_mm"] < 0.2
    bad = tmp_path / "bad.json"
    bad.write_text('{"pairs": [[1, 2]]}')
    with pytest.raises(ToothSegError, match="landmarks"):
        load_landmarks(bad)


def test_complete_teeth_closed_crowns_exact(pair, result):
    assert result.jaw == "upper"
    assert sorted(t.fdi for t in result.teeth) == list(KEEP)
    for t in result.teeth:
        assert t.fused, t.note
        assert t.watertight and t.manifold, t.fdi
        assert t.self_intersections == 0, t.fdi
        assert self_intersections(t.vertices, t.faces) == 0
        # the optical crown's vertices, bit for bit
        assert t.n_crown > 500
        assert np.array_equal(t.vertices[: t.n_crown], pair.vertices[t.crown_ids])
    sc = score_complete(result, pair, pair.matrix, pair.vertices)
    assert sc["min_dice"] > 0.88
    assert sc["root_length_max_mm"] < 1.0
    assert sc["crown_vertex_max_dev_mm"] == 0.0


def test_cosegmentation_matches_the_truth(pair, result):
    lab = result.optical_labels
    truth = pair.vertex_fdi
    assert np.mean(lab == truth) > 0.97
    # the gum stays gum
    assert np.mean(lab[truth == 0] == 0) > 0.97


def test_outputs_contract(result):
    doc = json.loads(result.to_json_bytes())
    reg = doc["registration"]
    assert np.array(reg["matrix"]).shape == (4, 4)
    assert {"scale", "rms_mm", "inlier_fraction", "method"} <= set(reg)
    assert {
        "fdi",
        "root_length_mm",
        "crown_height_mm",
        "axis_origin",
        "axis_direction",
        "volume_mm3",
        "watertight",
    } <= set(doc["teeth"][0])
    assert "total" in doc["timings_ms"]
    scene = trimesh.load(io.BytesIO(result.to_glb_bytes()), file_type="glb")
    assert set(scene.graph.nodes_geometry) == {f"tooth_{c}" for c in KEEP} | {"gum"}
    with zipfile.ZipFile(io.BytesIO(result.to_stl_zip_bytes())) as z:
        assert sorted(z.namelist()) == [f"tooth_{c}.stl" for c in KEEP]
        m = trimesh.load(io.BytesIO(z.read("tooth_14.stl")), file_type="stl")
        assert m.is_watertight


def test_other_patient_is_refused(ct):
    other = _pair(2, 4)
    with pytest.raises(RegistrationError, match="do not match"):
        complete_teeth(ct, (other.vertices, other.faces))


def test_ct_without_teeth_is_refused(pair):
    rng = np.random.default_rng(0)
    vol = Volume(
        rng.normal(40.0, 30.0, (60, 60, 40)).astype(np.float32),
        np.diag([0.5, 0.5, 0.5, 1.0]),
        "array",
    )
    with pytest.raises(NoTeethError):
        complete_teeth(vol, (pair.vertices, pair.faces))


def test_cli_reconstruct(pair, tmp_path, capsys):
    vol_path = tmp_path / "ct.nii.gz"
    write_nifti(pair.ct.volume, vol_path)
    scan = tmp_path / "scan.ply"
    trimesh.Trimesh(pair.vertices, pair.faces, process=False).export(scan)
    out, js, zp = tmp_path / "out.glb", tmp_path / "out.json", tmp_path / "out.zip"
    args = ["reconstruct", str(vol_path), str(scan), "-o", str(out), "--json", str(js)]
    args += ["--jaw", "upper"]
    rc = main([*args, "--stl-zip", str(zp)])
    assert rc == 0
    doc = json.loads(js.read_text())
    assert sorted(t["fdi"] for t in doc["teeth"]) == list(KEEP)
    assert out.stat().st_size > 1000 and zp.stat().st_size > 1000
    # the bone layer, in the optical frame: taken back to the CT by the true transform, its
    # vertices sit on the bone's iso-surface of the CT (the registration's frame, not the CT's)
    assert doc["bone"]["faces"] > 1000
    scene = trimesh.load(out, file_type="glb")
    assert set(scene.graph.nodes_geometry) == {f"tooth_{c}" for c in KEEP} | {"gum", "bone"}
    bone = scene.geometry["bone"]
    vol = pair.ct.volume
    from scipy import ndimage as ndi

    sm = ndi.gaussian_filter(vol.data, 0.25 / vol.spacing)

    def hu_at(world: np.ndarray) -> float:
        ijk = (world - vol.affine[:3, 3]) @ np.linalg.inv(vol.affine[:3, :3]).T
        return float(np.median(ndi.map_coordinates(sm, ijk.T, order=1)))

    inv = np.linalg.inv(pair.matrix)
    optical = np.asarray(bone.vertices)
    level = doc["bone"]["threshold_hu"]
    assert abs(hu_at(optical @ inv[:3, :3].T + inv[:3, 3]) - level) < 150.0
    assert abs(hu_at(optical) - level) > 150.0  # as the CT frame, they would miss it
    assert not _problems(validate(tmp_path, out.read_bytes()))
    # without it
    rc = main([*args, "--no-bone"])
    assert rc == 0 and json.loads(js.read_text())["bone"] is None
    scene = trimesh.load(out, file_type="glb")
    assert "bone" not in scene.graph.nodes_geometry
    # the other jaw: one line, no traceback
    capsys.readouterr()
    rc = main(["reconstruct", str(vol_path), str(scan), "--jaw", "lower"])
    err = capsys.readouterr().err.strip()
    assert rc != 0
    assert len(err.splitlines()) == 1 and "lower" in err


def test_clip_and_fuse_on_a_sphere():
    """A cap of a fine sphere (the 'crown') joined to a coarse ellipsoid (the 'root')."""
    fine = trimesh.creation.icosphere(5, radius=4.0)
    coarse = trimesh.creation.icosphere(3, radius=1.0)
    coarse.vertices = coarse.vertices * np.array([3.9, 3.9, 10.0]) - np.array([0, 0, 6.0])
    fine.vertices[:, 2] -= 0.0
    v, f = np.asarray(fine.vertices), np.asarray(fine.faces)
    cap = (v[f][:, :, 2] > 1.5).all(1)
    used = np.unique(f[cap])
    remap = np.full(len(v), -1)
    remap[used] = np.arange(len(used))
    cv, cf = v[used], remap[f[cap]]
    rv, rf = clip_below(
        np.asarray(coarse.vertices), np.asarray(coarse.faces), np.asarray(coarse.vertices)[:, 2]
    )
    assert (rv[:, 2] <= 1e-9).all()
    ft = fuse_tooth(
        11,
        cv,
        cf,
        used,
        np.asarray(coarse.vertices),
        np.asarray(coarse.faces),
        np.array([0.0, 0, 0]),
        np.array([0.0, 0, 1]),
        band_mm=0.8,
    )
    assert ft.checks["watertight"] and ft.checks["manifold"] and ft.checks["outward"]
    assert ft.checks["self_intersections"] == 0
    assert np.array_equal(ft.vertices[: ft.n_crown], cv)
    # the voxeliser: the fused solid's volume matches the mesh's
    aff = np.diag([0.25, 0.25, 0.25, 1.0])
    aff[:3, 3] = [-6, -6, -18]
    ins = voxelize(ft.vertices, ft.faces, aff, (48, 48, 96))
    assert (
        abs(ins.sum() * 0.25**3 - mesh_checks(ft.vertices, ft.faces)["volume_mm3"])
        < 0.03 * ins.sum() * 0.25**3
    )


def test_untangle_band_removes_crossings_and_keeps_the_crown(pair, ct, result):
    """A band laid out with crossings (the first fusion pass of the worst tooth of the
    unit-test pair) loses them by edge flips; the mesh stays closed and the crown's faces
    stay as they were."""
    from toothseg.ct import fusion
    from toothseg.ct.complete import _apply, _local_crossings

    res_lab = result.optical_labels
    m = result.registration.matrix
    rot = m[:3, :3] / result.registration.scale
    worst = None
    for t in ct.teeth:
        v = _apply(m, t.vertices)
        origin, axis = _apply(m, t.cej[None])[0], rot @ t.axis_direction
        cv, cf, ids = fusion.crown_patch(pair.vertices, pair.faces, res_lab, t.fdi, origin, axis)
        ft = fusion.fuse_tooth(t.fdi, cv, cf, ids, v, t.faces, origin, axis, check=False)
        pairs = _local_crossings(ft)
        if worst is None or len(pairs) > len(worst[1]):
            worst = (ft, pairs)
    assert worst is not None
    ft, pairs = worst
    assert len(pairs) > 0  # the layout does cross somewhere on this pair
    out, left = fusion.untangle_band(ft, pairs)
    assert len(left) < len(pairs)
    # the pairs it reports are the tooth's crossings near the seams
    assert len(_local_crossings(out)) == len(left)
    c = mesh_checks(out.vertices, out.faces)
    assert c["watertight"] and c["manifold"]
    n = ft.parts["crown"] + ft.parts["holes"]
    assert np.array_equal(out.faces[:n], ft.faces[:n])
    assert np.array_equal(out.vertices, ft.vertices)


def test_hole_cap_must_close_its_loop():
    """A cap is kept only when its border is the hole's loop reversed and it reuses no edge of
    the patch; otherwise the hole gets a fan to its centre."""
    from toothseg.ct.fusion import _closes

    # a square patch ring around the hole 0-1-2-3 (patch faces hold the loop's edges a -> b)
    loop = np.array([0, 1, 2, 3])
    patch = np.array([[0, 1, 4], [1, 2, 5], [2, 3, 6], [3, 0, 7]])
    he = np.concatenate([patch[:, [0, 1]], patch[:, [1, 2]], patch[:, [2, 0]]])
    n = 8
    keys = np.sort(he[:, 0] * n + he[:, 1])
    good = np.array([[1, 0, 3], [2, 1, 3]])  # runs against the loop
    assert _closes(good, loop, keys, n)
    assert not _closes(good[:, ::-1], loop, keys, n)  # same direction as the patch
    assert not _closes(good[:1], loop, keys, n)  # leaves part of the hole open
    assert not _closes(np.array([[1, 0, 2], [2, 0, 3], [3, 0, 2]]), loop, keys, n)


def _registered(ct, result, fdi):
    from toothseg.ct.complete import _apply

    m = result.registration.matrix
    t = next(x for x in ct.teeth if x.fdi == fdi)
    axis = m[:3, :3] / result.registration.scale @ t.axis_direction
    return t, _apply(m, t.vertices), _apply(m, t.cej[None])[0], axis / np.linalg.norm(axis)


def _exact_closed_crown(ft, pair):
    assert ft.checks["watertight"] and ft.checks["manifold"]
    assert ft.checks["self_intersections"] == 0
    assert np.array_equal(ft.vertices[: ft.n_crown], pair.vertices[ft.crown_ids])


def test_a_crown_beside_the_ct_axis_is_fused_about_its_own_centre(pair, ct, result):
    """The CT axis 8 mm beside the crown (as a thin, tilted incisor's neck can lie beside its
    PCA axis): the crown's border does not go around it, and ``_fuse`` takes the angles about
    the axis line through the crown instead."""
    from toothseg.ct import fusion
    from toothseg.ct.complete import _fuse

    t, v, origin, axis = _registered(ct, result, 12)
    e1, _ = fusion._frame(axis)
    beside = origin + 8.0 * e1
    lab = result.optical_labels
    cv, cf, ids = fusion.crown_patch(pair.vertices, pair.faces, lab, 12, beside, axis)
    with pytest.raises(fusion.CrownBorderError, match="around the tooth's axis"):
        fuse_tooth(12, cv, cf, ids, v, t.faces, beside, axis, check=False)
    ft, note = _fuse(12, pair.vertices, pair.faces, lab, v, t.faces, beside, axis)
    assert ft is not None and note == ""
    _exact_closed_crown(ft, pair)
    assert ft.n_crown > 0.8 * (lab == 12).sum()


def test_a_crown_below_the_furcation_is_lowered_until_the_root_cuts_clean(pair, ct, result):
    """Tooth 14 (two roots) moved up so that its furcation lies 0.6 mm above the crown's
    lowest border: the cut under the border runs between the roots; ``_fuse`` turns the
    crown's lowest part to gum until the cut root is one tube."""
    from toothseg.ct import fusion
    from toothseg.ct.complete import _fuse

    t, v, origin, axis = _registered(ct, result, 14)
    tm = trimesh.Trimesh(v, t.faces, process=False)
    heights = np.arange(2.0, -12.0, -0.25)
    sections = [tm.section(plane_origin=origin + axis * h, plane_normal=axis) for h in heights]
    furcation = next(h for h, s in zip(heights, sections, strict=True) if len(s.discrete) >= 2)
    lab = result.optical_labels
    cv, cf, ids = fusion.crown_patch(pair.vertices, pair.faces, lab, 14, origin, axis)
    lowest = float(((cv - origin) @ axis).min())
    up = lowest + 0.6 - furcation
    v_up, o_up = v + axis * up, origin + axis * up
    with pytest.raises(fusion.RootCutError):
        fuse_tooth(14, cv, cf, ids, v_up, t.faces, o_up, axis, check=False)
    ft, note = _fuse(14, pair.vertices, pair.faces, lab, v_up, t.faces, o_up, axis)
    assert ft is not None and note == ""
    _exact_closed_crown(ft, pair)
    kept = ((ft.vertices[: ft.n_crown] - origin) @ axis).min()
    assert kept >= lowest + 0.5  # the crown's lowest part went to the gum ...
    assert ft.n_crown > 0.5 * len(cv)  # ... and no more than that


def test_a_fusion_that_still_crosses_itself_gives_the_ct_tooth(pair, ct, result):
    """A root that crosses itself away from the seams (one vertex 3 mm above the apex pushed
    through the root's far wall, where no band or shave reaches): the fused tooth would cross
    itself, so ``_fuse`` gives it up with a note and complete_teeth gives the CT tooth."""
    from toothseg.ct.complete import _apply, _fuse

    m = result.registration.matrix
    rot = m[:3, :3] / result.registration.scale
    t = max(ct.teeth, key=lambda x: x.root_length_mm)
    v = _apply(m, t.vertices)
    origin, axis = _apply(m, t.cej[None])[0], rot @ t.axis_direction
    ok, note = _fuse(
        t.fdi, pair.vertices, pair.faces, result.optical_labels, v, t.faces, origin, axis
    )
    assert ok is not None and note == "" and ok.checks["self_intersections"] == 0
    apex = v[np.argmin((v - origin) @ axis)]
    i = int(np.argmin(np.linalg.norm(v - (apex + 3.0 * axis), axis=1)))
    rv = v.copy()
    rv[i] -= 4.0 * vertex_normals(v, t.faces)[i]
    rf = t.faces
    assert self_intersections(rv, rf) > 0
    got, note = _fuse(t.fdi, pair.vertices, pair.faces, result.optical_labels, rv, rf, origin, axis)
    assert got is None
    assert "crossing face pairs" in note and "CT tooth is given" in note
