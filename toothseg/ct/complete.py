"""Complete teeth: CT roots registered to and fused with intraoral-scan crowns (issue 14).

``complete_teeth(volume, optical)`` is the library call behind ``toothseg reconstruct``:

1. the CT pipeline (:func:`toothseg.ct.pipeline.reconstruct`): one closed mesh per tooth,
   FDI numbers, axes and crown-root junctions;
2. registration (:mod:`toothseg.ct.register`): the crowns of each CT jaw (or the ``jaw``
   asked for) to the optical scan, 7 DOF from any pose; the jaw with the most inliers wins
   and must pass the inlier test;
3. co-segmentation (:func:`toothseg.ct.fusion.cosegment`): the optical vertices of each
   tooth, from the registered CT teeth; the rest of the scan is the gum. By default
   (``crowns="bending"``) its cores then seed paper 002's bending-function region growing
   (Eq. 6, :mod:`toothseg.ct.bending`), which moves each crown-gum and crown-crown border
   onto the scan's own concave crease;
4. fusion (:func:`toothseg.ct.fusion.fuse_tooth`): optical crown + CT root, one closed mesh
   per tooth, the crown's vertices unchanged;
5. outputs in the optical scan's frame: GLB nodes ``tooth_NN`` and ``gum``, per-tooth STL
   zip, JSON (registration, teeth, timings_ms).

The three ways to find the crowns on the optical scan (co-segmentation alone, Eq. 6 region
growing seeded by it, our own U-Net segmentation) are compared on the same phantom pairs by
``benchmarks/bench_crowns.py``; the region growing scored best and is
the default (``docs/RECONSTRUCT.md``).
"""

from __future__ import annotations

import io
import json
import time
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from toothseg.ct import fusion
from toothseg.ct.pipeline import CTResult, CTSettings, CTTooth, reconstruct
from toothseg.ct.register import Registration, register
from toothseg.errors import InvalidMeshError, RegistrationError, ToothSegError
from toothseg.geometry.topology import vertex_normals
from toothseg.io.volume import Volume

#: crown points: CT vertices this far above the crown-root junction (the gum covers the rest)
CROWN_OFFSET_MM = 1.5

#: the stages of :func:`complete_teeth` in order, with the fraction of a typical run done when
#: each one ends (what a progress callback is told; the CT pipeline's own stages report
#: within ``ct`` as ``ct/<stage>``)
STAGES: tuple[tuple[str, float], ...] = (
    ("load_optical", 0.02),
    ("ct", 0.4),
    ("registration", 0.65),
    ("cosegment", 0.7),
    ("fusion", 1.0),
)
_DONE_AFTER = dict(STAGES)


@dataclass
class CompleteTooth:
    """One fused tooth in the optical frame (mm).

    ``vertices[:n_crown]`` are the optical scan's vertices ``crown_ids``, unchanged.
    """

    fdi: int
    vertices: np.ndarray
    faces: np.ndarray
    n_crown: int
    crown_ids: np.ndarray
    root_length_mm: float
    crown_height_mm: float
    axis_origin: np.ndarray
    axis_direction: np.ndarray
    volume_mm3: float
    watertight: bool
    manifold: bool
    self_intersections: int
    fused: bool
    note: str = ""


@dataclass
class CompleteResult:
    """Output of :func:`complete_teeth`."""

    teeth: list[CompleteTooth]
    registration: Registration
    jaw: str
    gum_vertices: np.ndarray
    gum_faces: np.ndarray
    optical_labels: np.ndarray  # (n,) int16 FDI per optical vertex, 0 gum
    ct: CTResult | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)
    #: the CT's bone surface in the optical frame ((n, 3) float64, (m, 3) int64), when the
    #: CT result carries one (:attr:`CTSettings.bone <toothseg.ct.pipeline.CTSettings>`)
    bone_vertices: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    bone_faces: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int64))

    def to_dict(self) -> dict[str, Any]:
        def r(a: Any, n: int = 4) -> Any:
            return np.round(np.asarray(a, np.float64), n).tolist()

        return {
            "frame": "optical",
            "units": "mm",
            "jaw": self.jaw,
            "registration": self.registration.to_dict(),
            "teeth": [
                {
                    "fdi": t.fdi,
                    "root_length_mm": round(t.root_length_mm, 3),
                    "crown_height_mm": round(t.crown_height_mm, 3),
                    "axis_origin": r(t.axis_origin),
                    "axis_direction": r(t.axis_direction, 6),
                    "volume_mm3": round(t.volume_mm3, 3),
                    "watertight": t.watertight,
                    "manifold": t.manifold,
                    "self_intersections": t.self_intersections,
                    "fused": t.fused,
                    "crown_vertices": t.n_crown,
                    "faces": int(len(t.faces)),
                    **({"note": t.note} if t.note else {}),
                }
                for t in sorted(self.teeth, key=lambda t: t.fdi)
            ],
            "bone": (
                {
                    "faces": int(len(self.bone_faces)),
                    "threshold_hu": None
                    if self.ct is None or self.ct.bone_hu is None
                    else round(float(self.ct.bone_hu), 1),
                }
                if len(self.bone_faces)
                else None
            ),
            "timings_ms": {k: round(v, 1) for k, v in self.timings_ms.items()},
        }

    def to_json_bytes(self) -> bytes:
        return json.dumps(self.to_dict(), indent=1).encode()

    def to_glb_bytes(self) -> bytes:
        """GLB in the optical frame: nodes ``tooth_NN`` (FDI), ``gum`` and ``bone`` (when the
        CT's bone surface was taken), each a layer a viewer can hide.
        """
        import trimesh

        scene = trimesh.Scene()
        for t in sorted(self.teeth, key=lambda t: t.fdi):
            name = f"tooth_{t.fdi:02d}"
            scene.add_geometry(
                trimesh.Trimesh(t.vertices, t.faces, process=False), node_name=name, geom_name=name
            )
        if len(self.gum_faces):
            scene.add_geometry(
                trimesh.Trimesh(self.gum_vertices, self.gum_faces, process=False),
                node_name="gum",
                geom_name="gum",
            )
        if len(self.bone_faces):
            scene.add_geometry(
                trimesh.Trimesh(self.bone_vertices, self.bone_faces, process=False),
                node_name="bone",
                geom_name="bone",
            )
        return bytes(scene.export(file_type="glb"))

    def to_stl_zip_bytes(self) -> bytes:
        """A zip of binary STL files ``tooth_NN.stl``, one per tooth."""
        import trimesh

        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
            for t in sorted(self.teeth, key=lambda t: t.fdi):
                data = trimesh.Trimesh(t.vertices, t.faces, process=False).export(file_type="stl")
                z.writestr(f"tooth_{t.fdi:02d}.stl", bytes(data))  # type: ignore[arg-type]
        return buf.getvalue()


def _apply(m: np.ndarray, p: np.ndarray) -> np.ndarray:
    result: np.ndarray = np.asarray(p, np.float64) @ m[:3, :3].T + m[:3, 3]
    return result


def crown_points(
    teeth: Sequence[CTTooth], offset_mm: float = CROWN_OFFSET_MM
) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) CT vertices above each tooth's crown-root junction + offset, and their normals."""
    pts, nrm = [], []
    for t in teeth:
        n = vertex_normals(t.vertices, t.faces)
        s = (t.vertices - t.cej) @ t.axis_direction > offset_mm
        pts.append(t.vertices[s])
        nrm.append(n[s])
    if not pts:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return np.concatenate(pts), np.concatenate(nrm)


def parse_landmarks(doc: Any, source: str = "landmarks") -> tuple[np.ndarray, np.ndarray]:
    """Landmark pairs from a parsed JSON document: ``{"pairs": [{"ct": [x, y, z], "optical":
    [x, y, z]}, ...]}`` or ``[[[ct xyz], [optical xyz]], ...]``.

    Parameters
    ----------
    doc : the parsed JSON (a dict with ``pairs``, or the list of pairs itself).
    source : what the error message names (a file path, a form field).

    Returns
    -------
    tuple of numpy.ndarray
        (k, 3) CT RAS mm and (k, 3) optical points, k >= 3.

    Raises
    ------
    ToothSegError
        Not a list of CT/optical point pairs, fewer than 3 pairs, or a point that is not 3
        finite numbers.
    """
    try:
        pairs = doc["pairs"] if isinstance(doc, dict) else doc
        if not isinstance(pairs, list):
            raise TypeError("no list of pairs")
        ct = np.array([p["ct"] if isinstance(p, dict) else p[0] for p in pairs], np.float64)
        op = np.array([p["optical"] if isinstance(p, dict) else p[1] for p in pairs], np.float64)
    except (ValueError, KeyError, TypeError, IndexError, OverflowError) as exc:
        raise ToothSegError(
            f"{source}: not a JSON list of CT/optical point pairs ({exc})"
        ) from None
    if (
        ct.shape != op.shape
        or ct.ndim != 2
        or ct.shape[1] != 3
        or len(ct) < 3
        or not np.isfinite(ct).all()
        or not np.isfinite(op).all()
    ):
        raise ToothSegError(f"{source}: need at least 3 pairs of finite 3-D points")
    return ct, op


def load_landmarks(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Landmark pairs from a JSON file (the format of :func:`parse_landmarks`). Returns (k, 3)
    CT and (k, 3) optical points.
    """
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise ToothSegError(
            f"landmarks {path}: not a JSON list of CT/optical point pairs ({exc})"
        ) from None
    return parse_landmarks(doc, f"landmarks {path}")


def _local_crossings(ft: fusion.FusedTooth, reach_mm: float = 2.0) -> np.ndarray:
    """(p, 2) crossing face pairs near the seams (holes and band), where fusion adds faces.

    Only pairs that fusion can have made are tested: an added face against any face, and a
    crown face against a root face; the crown's faces among themselves are the scan's and
    the root's are the CT mesh's, both checked in full once the tooth is final.
    """
    from scipy.spatial import cKDTree

    from toothseg.ct.surface import self_intersections

    n_crown = ft.parts["crown"]
    n_added = ft.parts["holes"] + ft.parts["band"]
    added = np.arange(n_crown, n_crown + n_added)
    seam_v = np.unique(ft.faces[added])
    d, _ = cKDTree(ft.vertices[seam_v]).query(ft.vertices, distance_upper_bound=reach_mm)
    near = np.flatnonzero((d[ft.faces] < reach_mm).any(1))
    groups = np.ones(len(ft.faces), np.int64)  # root
    groups[:n_crown] = 0
    groups[n_crown : n_crown + n_added] = -1
    pairs = np.asarray(
        self_intersections(ft.vertices, ft.faces[near], return_pairs=True, groups=groups[near])
    )
    result: np.ndarray = near[pairs]
    return result


def _fuse(
    fdi: int,
    opt_v: np.ndarray,
    opt_f: np.ndarray,
    lab: np.ndarray,
    root_v: np.ndarray,
    root_f: np.ndarray,
    origin: np.ndarray,
    axis: np.ndarray,
    schedule: tuple[tuple[float, int], ...] = ((0.8, 4), (1.2, 4), (0.8, 8)),
) -> tuple[fusion.FusedTooth | None, str]:
    """Fuse crown and root; untangle crossing band faces; where the seams still cross the
    crown, shave the crown's optical vertices there off (they become gum, 0.3 mm around the
    crossings in the first pass, 0.3 mm more in every further pass) and fuse again.

    ``schedule``: (band width mm, passes) tried in turn until a pass has no crossing; the
    last entry goes on shaving wider (up to 2.4 mm) for the rare tooth the first two leave
    crossing. Two failures are met on the way: a crown border that does not go around the
    CT axis (a thin, tilted incisor whose neck the axis passes beside) is tried once more
    with the angles taken about the axis line through the crown's centre; a cut root that is
    not one tube (the crown's border reaches below the CT tooth's furcation) has the crown's
    lowest 0.5 mm turned to gum, up to 6 times. Returns the fused tooth with the fewest
    crossings and a note, or None (and why) when the crown and root cannot be joined, or
    when even that tooth still crosses itself or is not closed and manifold.
    """
    from toothseg.ct.surface import mesh_checks, self_intersections

    lab = lab.copy()
    note = ""
    best, best_n = None, None
    a = axis / np.linalg.norm(axis)
    centre = origin  # the point on the axis line that angles about the axis are taken from
    for band, passes in schedule:
        lab_b = lab.copy()
        k = lowered = 0
        while k < passes:
            try:
                cv, cf, ids = fusion.crown_patch(opt_v, opt_f, lab_b, fdi, centre, axis)
                ft = fusion.fuse_tooth(
                    fdi, cv, cf, ids, root_v, root_f, centre, axis, band_mm=band, check=False
                )
            except fusion.CrownBorderError as exc:
                note = str(exc)
                if centre is not origin:
                    break
                # the CT axis passes beside a thin, tilted crown's neck (lower incisors):
                # take the angles about the axis line through the crown's own centre
                rel = opt_v[lab_b == fdi].mean(0) - origin
                centre = origin + rel - (rel @ a) * a
                continue
            except fusion.RootCutError as exc:
                note = str(exc)
                lowered += 1
                if lowered > 6:
                    break
                # the optical crown reaches below the CT tooth's furcation (the cut under
                # its border runs between the roots): its lowest 0.5 mm become gum, again
                h = (cv - origin) @ a
                lab_b[ids[h < h.min() + 0.5]] = 0
                continue
            except ToothSegError as exc:
                note = str(exc)
                break
            k += 1
            pairs = _local_crossings(ft)
            if len(pairs):
                ft, pairs = fusion.untangle_band(ft, pairs)
            if best_n is None or len(pairs) < best_n:
                best, best_n = ft, len(pairs)
            if len(pairs) == 0:
                break
            from scipy.spatial import cKDTree

            # shave the crown near the crossing faces, wider with every pass
            reach = 0.3 * k
            cen = ft.vertices[ft.faces[np.unique(pairs.ravel())]].mean(1)
            d, _ = cKDTree(cen).query(ft.vertices[: ft.n_crown], distance_upper_bound=reach)
            bad_v = np.flatnonzero(d < reach)
            if bad_v.size == 0:
                break
            lab_b[ft.crown_ids[bad_v]] = 0
        if best_n == 0:
            break
    if best is None:
        return None, note
    ft = best
    c: dict[str, Any] = dict(mesh_checks(ft.vertices, ft.faces))
    c["self_intersections"] = self_intersections(ft.vertices, ft.faces)
    ft.checks = c
    if c["self_intersections"] or not (c["watertight"] and c["manifold"]):
        # a mesh that crosses itself breaks a CAD client's booleans and collision checks:
        # the caller gives the registered CT tooth (closed, crossing-free) instead
        return None, (
            f"fusion left {c['self_intersections']} crossing face pairs"
            + ("" if c["watertight"] and c["manifold"] else " and an open or non-manifold seam")
            + " after every band and shave; the registered CT tooth is given"
        )
    return ft, ""


def complete_teeth(
    volume: Volume | str | Path | CTResult,
    optical: Any,
    jaw: str | None = None,
    landmarks: tuple[np.ndarray, np.ndarray] | None = None,
    settings: CTSettings | None = None,
    seed: int = 0,
    progress: Callable[[str, float], None] | None = None,
    crowns: str = "bending",
    bone: bool = True,
) -> CompleteResult:
    """Register a CT's teeth to an optical scan and fuse crowns with roots.

    Parameters
    ----------
    volume : Volume, path, or an already computed CTResult.
    optical : path or bytes of a scan ``toothseg segment`` reads, a
        :class:`~toothseg.types.Mesh`, or a ((n, 3) vertices, (m, 3) faces) tuple.
    jaw : ``"upper"``, ``"lower"`` or None (try the CT's jaws, keep the better fit).
    landmarks : optional ((k, 3) CT RAS mm, (k, 3) optical) point pairs for the start.
    settings : CT pipeline settings.
    seed : random subsampling seed of the registration.
    progress : callable ``(stage, fraction)``, optional
        Called after each stage of :data:`STAGES` with its name and the fraction (0..1) of
        the work done, and within ``ct`` after each stage of the CT pipeline as
        ``("ct/<stage>", fraction)``; an exception it raises (a canceled job) stops the run.
    crowns : ``"bending"`` (default) or ``"cosegment"``
        How the optical crowns are found: the CT-guided co-segmentation refined by Eq. 6
        region growing (:func:`toothseg.ct.bending.bending_segmentation`), or the
        co-segmentation alone.
    bone : take the CT's bone surface too (the GLB's ``bone`` layer), when the CT is
        reconstructed here; a given CTResult brings its own (or none).

    Returns
    -------
    CompleteResult

    Raises
    ------
    NoTeethError
        The CT holds no teeth (or none of ``jaw``).
    RegistrationError
        The best fit fails the inlier test (other patient, other jaw).
    """
    timings: dict[str, float] = {}
    t0 = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal t0
        now = time.perf_counter()
        timings[name] = (now - t0) * 1000.0
        t0 = now
        if progress is not None:
            progress(name, _DONE_AFTER[name])

    def ct_progress(name: str, fraction: float) -> None:
        if progress is not None:
            lo = _DONE_AFTER["load_optical"]
            progress(f"ct/{name}", lo + (_DONE_AFTER["ct"] - lo) * float(fraction))

    if jaw not in (None, "upper", "lower"):
        raise ToothSegError(f"jaw must be 'upper' or 'lower', not {jaw!r}")
    if crowns not in ("bending", "cosegment"):
        raise ToothSegError(f"crowns must be 'bending' or 'cosegment', not {crowns!r}")
    if isinstance(optical, tuple):
        ov, of = (np.asarray(x) for x in optical)
    else:
        from toothseg.io.mesh_io import load_mesh
        from toothseg.types import Mesh

        mesh = optical if isinstance(optical, Mesh) else load_mesh(optical)
        ov, of = mesh.vertices, mesh.faces
    ov = np.asarray(ov, np.float64)
    of = np.asarray(of, np.int64)
    if (
        ov.ndim != 2
        or ov.shape[1] != 3
        or of.ndim != 2
        or of.shape[1] != 3
        or len(of) < 100
        or not np.isfinite(ov).all()
        or of.min() < 0
        or of.max() >= len(ov)
    ):
        raise InvalidMeshError(
            "the optical scan is not a valid triangle mesh of at least 100 faces"
        )
    lap("load_optical")
    ct = (
        volume
        if isinstance(volume, CTResult)
        else reconstruct(
            volume,
            jaw="both",
            settings=replace(settings or CTSettings(), bone=bone),
            progress=ct_progress,
        )
    )
    lap("ct")
    from toothseg.errors import NoTeethError

    by_jaw = {
        j: [t for t in ct.teeth if (t.fdi // 10 in (1, 2)) == (j == "upper")]
        for j in ("upper", "lower")
    }
    cands = [jaw] if jaw else [j for j in ("upper", "lower") if by_jaw[j]]
    cands = [j for j in cands if by_jaw[j]]
    if not cands:
        raise NoTeethError(f"the CT holds no {jaw or ''} teeth to register".replace("  ", " "))
    on = vertex_normals(ov, of)
    from toothseg.ct.register import MAX_RMS_MM, MIN_INLIERS

    def fit_jaws(
        max_starts: int, tilts_deg: tuple[float, ...] = ()
    ) -> list[tuple[Registration, str, np.ndarray, np.ndarray]]:
        out = []
        for j in cands:
            src, src_n = crown_points(by_jaw[j])
            if len(src) < 50:
                continue
            reg = register(
                src,
                src_n,
                ov,
                on,
                landmarks=landmarks,
                seed=seed,
                check=False,
                max_starts=max_starts,
                tilts_deg=tilts_deg,
            )
            out.append((reg, j, src, src_n))
        return out

    def passes(r: Registration) -> bool:
        return r.inlier_fraction >= MIN_INLIERS and r.rms_mm <= MAX_RMS_MM

    # the best 6 starts of each jaw first; only when no jaw passes, the next 6 too (the wrong
    # jaw of the CT never passes, so a second pass for it every time would cost seconds), and
    # then the starts tilted by 15° (a scan whose gum and palate tilt its axes)
    fits = fit_jaws(6)
    if fits and not any(passes(f[0]) for f in fits):
        fits = fit_jaws(12)
    if fits and not any(passes(f[0]) for f in fits) and landmarks is None:
        fits = fit_jaws(12, (15.0,))
    if not fits:
        raise NoTeethError("the CT's teeth have no crowns to register")
    reg, jaw_used, src, src_n = max(fits, key=lambda x: (x[0].inlier_fraction, -x[0].rms_mm))

    if reg.inlier_fraction < MIN_INLIERS or reg.rms_mm > MAX_RMS_MM:
        raise RegistrationError(
            f"the CT teeth do not match the optical scan: {100 * reg.inlier_fraction:.0f} % of the "
            f"crown points lie within 0.3 mm of it (need {100 * MIN_INLIERS:.0f} %), RMS "
            f"{reg.rms_mm:.3f} mm (limit {MAX_RMS_MM} mm): another patient, the other "
            "jaw, or a scan without these teeth"
        )
    lap("registration")
    m = reg.matrix
    s = reg.scale
    rot = m[:3, :3] / s
    reg_teeth = []
    for t in by_jaw[jaw_used]:
        v = _apply(m, t.vertices)
        reg_teeth.append((t, v))
    lab = fusion.cosegment(ov, [(t.fdi, v, vertex_normals(v, t.faces)) for t, v in reg_teeth], on)
    if crowns == "bending":
        from toothseg.ct.bending import bending_segmentation

        lab = bending_segmentation(ov, of, lab)
    lap("cosegment")
    out = []
    for t, v in reg_teeth:
        origin = _apply(m, t.cej[None])[0]
        axis = rot @ t.axis_direction
        ft, note = _fuse(t.fdi, ov, of, lab, v, t.faces, origin, axis)
        if ft is None:  # no optical crown, or no crossing-free fusion: the CT tooth alone
            from toothseg.ct.surface import mesh_checks, self_intersections

            cc: dict[str, Any] = dict(mesh_checks(v, t.faces))
            cc["self_intersections"] = self_intersections(v, t.faces)
            ft = fusion.FusedTooth(t.fdi, v, t.faces, 0, np.zeros(0, np.int64), cc)
            fused = False
        else:
            fused, note = True, ""
        crown_h = (
            float(((ft.vertices[: ft.n_crown] - origin) @ axis).max())
            if ft.n_crown
            else t.crown_height_mm * s
        )
        c = ft.checks
        out.append(
            CompleteTooth(
                t.fdi,
                ft.vertices,
                ft.faces,
                ft.n_crown,
                ft.crown_ids,
                t.root_length_mm * s,
                crown_h,
                origin,
                axis,
                float(c["volume_mm3"]),
                bool(c["watertight"]),
                bool(c["manifold"]),
                int(c["self_intersections"]),
                fused,
                note,
            )
        )
    lap("fusion")
    gum_sel = (lab[of] == 0).all(1)
    used = np.unique(of[gum_sel])
    remap = np.full(len(ov), -1, np.int64)
    remap[used] = np.arange(len(used))
    timings["total"] = float(sum(timings.values()))
    return CompleteResult(
        out,
        reg,
        jaw_used,
        ov[used],
        remap[of[gum_sel]],
        lab,
        ct,
        timings,
        _apply(m, ct.bone_vertices) if len(ct.bone_faces) else np.zeros((0, 3)),
        ct.bone_faces,
    )
