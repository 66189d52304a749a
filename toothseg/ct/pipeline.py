"""CT volume in, one closed mesh per tooth out (paper 002 §3.1 and §3.4).

``reconstruct(volume)`` runs: Gaussian smoothing (sigma 0.25 mm) -> histogram threshold
(:func:`toothseg.ct.surface.tooth_threshold`) -> crop to the tooth-dense material -> tooth
mask -> watershed separation of touching teeth and jaws -> level-set refinement of the roots
-> per tooth: marching cubes on its own field, gradient normals, Taubin smoothing,
decimation, closed/manifold/outward checks -> axis, apex, crown-root junction ->
FDI numbers. Every coordinate is RAS+ mm.
"""

from __future__ import annotations

import json
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage as ndi

from toothseg.ct import surface, teeth
from toothseg.ct.numbering import assign_fdi, occlusal_plane
from toothseg.errors import NoTeethError, ToothSegError, VolumeDimensionError, VolumeTooLargeError
from toothseg.io.volume import MAX_VOXELS, Volume, load_volume

#: the stages of :func:`reconstruct` in order, with the fraction of a typical run done when
#: each one ends (measured on the phantoms of ``benchmarks/bench_ct.py``): what a progress
#: callback is told
STAGES: tuple[tuple[str, float], ...] = (
    ("load", 0.05),
    ("smooth", 0.08),
    ("threshold", 0.1),
    ("crop", 0.12),
    ("mask", 0.15),
    ("separate", 0.3),
    ("level_set", 0.45),
    ("meshes", 0.9),
    ("measure", 0.93),
    ("occlusal_plane", 0.94),
    ("numbering", 0.96),
    ("bone", 0.98),
    ("checks", 1.0),
)
_DONE_AFTER = dict(STAGES)
#: the occlusal plane splits the jaws where its valley is at least this strong (the
#: prominence over the lower of the two jaws' peaks; 0.25 for a closed mouth, 0.02 for one
#: jaw on the phantoms; see :func:`occlusal_plane`)
OCCLUSAL_MIN_STRENGTH = 0.1


@dataclass
class CTSettings:
    """Knobs of :func:`reconstruct` (defaults are the benchmarked ones)."""

    threshold_hu: float | None = None  # None: from the histogram
    smooth_mm: float = 0.25  # Gaussian sigma before thresholding
    h_mm: float = 0.45  # seed depth of the watershed
    level_set: str = "slices"  # roots: "slices" (Chan-Vese slice by slice), "gac" (3-D), "none"
    level_set_iterations: int = 6
    smoothing: str = "taubin"  # "taubin", "laplacian" or "none"
    smoothing_iterations: int = 10
    target_faces: int = 12000  # per tooth; 0 keeps every face
    max_voxels: int = MAX_VOXELS
    bone: bool = False  # also the bone's surface (CTResult.bone_vertices / bone_faces)
    bone_margin_mm: float = 10.0  # around the teeth
    bone_voxel_mm: float = 0.6  # the bone's surface is taken on a grid about this coarse
    bone_faces: int = 60000


@dataclass
class CTTooth:
    """One reconstructed tooth (world RAS mm)."""

    fdi: int
    vertices: np.ndarray  # (n, 3) float64
    faces: np.ndarray  # (m, 3) int64, outward
    normals: np.ndarray  # (n, 3) float64, from the intensity gradient
    volume_mm3: float
    root_length_mm: float
    crown_height_mm: float
    apex: np.ndarray  # (3,)
    cej: np.ndarray  # (3,) crown-root junction on the axis
    axis_direction: np.ndarray  # (3,) unit, apex -> crown
    watertight: bool
    manifold: bool
    label: int  # index in CTResult.labels


@dataclass
class CTResult:
    """Output of :func:`reconstruct`."""

    teeth: list[CTTooth]
    threshold_hu: float
    spacing: np.ndarray
    shape: tuple[int, int, int]
    affine: np.ndarray
    labels: np.ndarray  # (I', J', K') int32 crop of the volume
    offset: np.ndarray  # (3,) int voxel index of labels[0, 0, 0]
    jaw: str
    timings_ms: dict[str, float] = field(default_factory=dict)
    threshold_detail: dict[str, float] = field(default_factory=dict)
    #: (n, 3) float64 world RAS mm and (m, 3) int64 outward faces of the bone's surface
    #: (mineral that is not tooth, within ``bone_margin_mm`` of the teeth), when asked for
    bone_vertices: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    bone_faces: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int64))
    bone_hu: float | None = None

    def fdi_volume(self) -> np.ndarray:
        """(I, J, K) int16 FDI number of every voxel of the input volume (0 = not a tooth)."""
        lut = np.zeros(int(self.labels.max()) + 1, np.int16)
        for t in self.teeth:
            lut[t.label] = t.fdi
        out = np.zeros(self.shape, np.int16)
        sl = tuple(slice(o, o + s) for o, s in zip(self.offset, self.labels.shape, strict=True))
        out[sl] = lut[self.labels]
        return out

    def to_dict(self) -> dict[str, Any]:
        """The JSON document: frame, teeth, threshold_hu, spacing, timings_ms (and more)."""

        def r(a: np.ndarray | float, n: int = 4) -> Any:
            return np.round(np.asarray(a, np.float64), n).tolist()

        return {
            "frame": "RAS",
            "units": "mm",
            "jaw": self.jaw,
            "threshold_hu": round(float(self.threshold_hu), 2),
            "threshold": {k: round(float(v), 2) for k, v in self.threshold_detail.items()},
            "spacing": r(self.spacing, 6),
            "shape": list(self.shape),
            "teeth": [
                {
                    "fdi": t.fdi,
                    "volume_mm3": round(t.volume_mm3, 3),
                    "root_length_mm": round(t.root_length_mm, 3),
                    "crown_height_mm": round(t.crown_height_mm, 3),
                    "apex": r(t.apex),
                    "axis_origin": r(t.cej),
                    "axis_direction": r(t.axis_direction, 6),
                    "crown_root_junction": "cemento-enamel junction (lowest enamel on the axis)",
                    "watertight": t.watertight,
                    "manifold": t.manifold,
                    "faces": int(len(t.faces)),
                }
                for t in sorted(self.teeth, key=lambda t: t.fdi)
            ],
            "timings_ms": {k: round(v, 1) for k, v in self.timings_ms.items()},
        }

    def to_json_bytes(self) -> bytes:
        return json.dumps(self.to_dict(), indent=1).encode()

    def to_glb_bytes(self) -> bytes:
        """GLB with one node ``tooth_NN`` per tooth (world RAS mm, gradient normals)."""
        import trimesh

        if not self.teeth:  # trimesh cannot export an empty scene: a valid glTF with no nodes
            doc = json.dumps(
                {
                    "asset": {"version": "2.0", "generator": "toothseg"},
                    "scene": 0,
                    "scenes": [{"nodes": []}],
                }
            ).encode()
            doc += b" " * (-len(doc) % 4)
            return (
                struct.pack("<4sII", b"glTF", 2, 12 + 8 + len(doc))
                + struct.pack("<I4s", len(doc), b"JSON")
                + doc
            )
        scene = trimesh.Scene()
        for t in sorted(self.teeth, key=lambda t: t.fdi):
            m = trimesh.Trimesh(t.vertices, t.faces, vertex_normals=t.normals, process=False)
            name = f"tooth_{t.fdi:02d}"
            scene.add_geometry(m, node_name=name, geom_name=name)
        return bytes(scene.export(file_type="glb"))


def _axis_towards_s(affine: np.ndarray) -> int:
    rot = affine[:3, :3] / np.linalg.norm(affine[:3, :3], axis=0)
    return int(np.argmax(np.abs(rot[2])))


def _tooth_mesh(
    smoothed: np.ndarray,
    labels: np.ndarray,
    lab: int,
    sl: tuple[slice, ...],
    threshold: float,
    affine: np.ndarray,
    offset: np.ndarray,
    settings: CTSettings,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed mesh of one label: marching cubes of its own field (bright inside the label,
    mirrored below the threshold elsewhere, so neighbours are cut at the contact).
    """
    f = smoothed[sl].astype(np.float32)
    own = labels[sl] == lab
    f = np.where(own, np.maximum(f, threshold + 1.0), np.minimum(f, 2.0 * threshold - f))
    f = np.pad(f, 1, mode="constant", constant_values=threshold - 1000.0)
    start = np.array([s.start for s in sl]) + offset - 1
    v, fc = surface.marching_cubes_mm(f, threshold, affine, offset=start)
    # keep the largest closed piece (diagonal voxel bridges can shed slivers)
    import trimesh

    m = trimesh.Trimesh(v, fc, process=True)
    parts = m.split(only_watertight=False)
    if len(parts) > 1:
        m = max(parts, key=lambda p: len(p.faces))
    v0, f0 = np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)
    # smoothing can fold a thin spot and decimation can cross faces: fall back to half the
    # smoothing, then none, then the raw marching-cubes surface, until nothing crosses
    n_it = settings.smoothing_iterations if settings.smoothing in ("taubin", "laplacian") else 0
    v, fc = v0, f0
    for it in dict.fromkeys((n_it, n_it // 2, 0)):
        vs = v0
        if it and settings.smoothing == "taubin":
            vs = surface.taubin_smooth(v0, f0, it)
        elif it:
            vs = surface.laplacian_smooth(v0, f0, it)
        cv, cf = vs, f0
        if settings.target_faces:
            dv, df = surface.decimate(vs, f0, settings.target_faces)
            chk = surface.mesh_checks(dv, df)
            if chk["watertight"] and chk["manifold"] and chk["outward"]:
                cv, cf = dv, df
        if surface.self_intersections(cv, cf) == 0:
            v, fc = cv, cf
            break
    n = surface.gradient_normals(f, v, affine, offset=start)
    return v, fc, n


def bone_surface(
    field: np.ndarray,
    start: np.ndarray,
    step: np.ndarray,
    labels: np.ndarray,
    offset: np.ndarray,
    level: float,
    affine: np.ndarray,
    target_faces: int,
) -> tuple[np.ndarray, np.ndarray]:
    """The bone's surface: mineral above ``level`` that is not tooth, one closed mesh.

    Parameters
    ----------
    field : (I, J, K) float32 smoothed HU on a coarse grid: voxel ``start + step * (i, j, k)``
        of the volume.
    start, step : (3,) int, where the coarse grid lies in the volume.
    labels : (I', J', K') int teeth of the volume's crop starting at voxel ``offset``; their
        voxels (grown by one coarse voxel) are cut out, so the sockets stay open.
    level : float, the mineral iso-value (HU): the soft tissue / mineral split.
    affine : (4, 4) voxel -> world RAS mm of the volume.
    target_faces : about how many faces to decimate to.

    Returns
    -------
    vertices : (n, 3) float64 world RAS mm; faces : (m, 3) int64, outward (the pieces of
    at least 1 % of the largest one's voxels; decimated, so not always closed).
    """
    # the teeth on the coarse grid: is there a tooth voxel at each coarse voxel's position
    axes = [start[d] + step[d] * np.arange(field.shape[d]) - offset[d] for d in range(3)]
    inside = [(a >= 0) & (a < labels.shape[d]) for d, a in enumerate(axes)]
    tooth = np.zeros(field.shape, bool)
    sub = np.ix_(*[np.flatnonzero(m) for m in inside])
    tooth[sub] = labels[np.ix_(*[a[m] for a, m in zip(axes, inside, strict=True)])] > 0
    tooth = ndi.binary_dilation(tooth)
    low = np.float32(level - 500.0)
    mineral = (field > level) & ~tooth
    # the pieces of bone, not the specks of noise and streaks: those of >= 1 % of the largest
    pieces, n = ndi.label(mineral)
    if n == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    sizes = np.bincount(pieces.ravel())
    sizes[0] = 0
    keep = sizes >= 0.01 * sizes.max()
    f = np.where(keep[pieces], field, np.minimum(field, low)).astype(np.float32)
    del pieces, mineral
    f = np.pad(f, 1, mode="constant", constant_values=low)
    coarse = np.asarray(affine, np.float64).copy()
    coarse[:3, :3] = coarse[:3, :3] * step
    origin = np.asarray(start, np.float64) - step  # the pad
    coarse[:3, 3] = affine[:3, :3] @ origin + affine[:3, 3]
    v, fc = surface.marching_cubes_mm(f, level, coarse)
    return surface.decimate(v, fc.astype(np.int64), target_faces)


def reconstruct(
    source: Volume | str | Path,
    jaw: str = "both",
    settings: CTSettings | None = None,
    progress: Callable[[str, float], None] | None = None,
) -> CTResult:
    """Segment every tooth of a CT volume into its own closed mesh, numbered in FDI.

    Parameters
    ----------
    source : Volume or path (DICOM folder / zip, NIfTI, NRRD).
    jaw : ``"both"``, ``"upper"`` or ``"lower"``: which teeth to return.
    settings : CTSettings
    progress : callable ``(stage, fraction)``, optional
        Called after each stage of :data:`STAGES` with its name and the fraction (0..1) of
        the work done; an exception it raises (a canceled job) stops the reconstruction.

    Returns
    -------
    CTResult

    Raises
    ------
    ToothSegError subclasses
        Unreadable or unsafe input, too many voxels, no tooth-dense material.
    """
    if jaw not in ("both", "upper", "lower"):
        raise ToothSegError(f"jaw must be 'both', 'upper' or 'lower', not {jaw!r}")
    cfg = settings or CTSettings()
    timings: dict[str, float] = {}
    t0 = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal t0
        now = time.perf_counter()
        timings[name] = (now - t0) * 1000.0
        t0 = now
        if progress is not None:
            progress(name, _DONE_AFTER[name])

    vol = source if isinstance(source, Volume) else load_volume(source, max_voxels=cfg.max_voxels)
    if vol.data.ndim != 3 or min(vol.data.shape) < 2:
        raise VolumeDimensionError(
            f"a {vol.data.ndim}-D image of shape {vol.data.shape}, not a 3-D volume"
        )
    if vol.data.size > cfg.max_voxels:
        raise VolumeTooLargeError(f"{vol.data.size} voxels exceed the limit of {cfg.max_voxels}")
    lap("load")
    spacing = vol.spacing
    sm = ndi.gaussian_filter(
        vol.data.astype(np.float32, copy=False), cfg.smooth_mm / spacing, truncate=3.0
    )
    lap("smooth")
    if cfg.threshold_hu is None:
        thr = surface.tooth_threshold(sm)
        threshold, detail = (
            thr.value,
            {
                "hard_tissue": thr.hard_tissue,
                "otsu_tooth": thr.otsu_tooth,
                "bone_mean": thr.bone_mean,
                "tooth_mean": thr.tooth_mean,
                "enamel": thr.enamel,
            },
        )
        enamel = thr.enamel
    else:
        threshold, detail = float(cfg.threshold_hu), {}
        top = sm[sm > threshold]
        enamel = (
            surface._otsu(np.clip(top[:: max(1, top.size // 2_000_000)], None, 3500.0))
            if top.size > 100
            else threshold + 800.0
        )
    lap("threshold")
    dense = sm > threshold
    vox = float(np.prod(spacing))
    lab0, n0 = ndi.label(dense)
    sizes = np.bincount(lab0.ravel())[1:] * vox if n0 else np.zeros(0)
    if sizes.size == 0 or sizes.max() < surface.TOOTH_MIN_VOLUME_MM3:
        raise NoTeethError(
            f"no tooth-dense material in the volume (nothing of "
            f"{surface.TOOTH_MIN_VOLUME_MM3:.0f} mm³ above {threshold:.0f} HU)"
        )
    keep = np.flatnonzero(sizes >= teeth.MIN_FRAGMENT_MM3) + 1
    idx = np.argwhere(np.isin(lab0, keep))
    del lab0, dense
    pad = np.ceil(3.0 / spacing).astype(int)
    lo = np.maximum(idx.min(0) - pad, 0)
    hi = np.minimum(idx.max(0) + pad + 1, np.array(vol.shape))
    del idx
    crop = tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))
    smc = np.ascontiguousarray(sm[crop])
    bone_src: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    if cfg.bone:
        # the bone around the teeth, on a coarser grid (every ``step``-th voxel per axis)
        step = np.maximum(1, np.round(cfg.bone_voxel_mm / spacing)).astype(int)
        margin = np.ceil(cfg.bone_margin_mm / spacing).astype(int)
        b_lo = np.maximum(lo + pad - margin, 0)
        b_hi = np.minimum(hi - pad + margin, np.array(vol.shape))
        box = tuple(slice(a, b, k) for a, b, k in zip(b_lo, b_hi, step, strict=True))
        bone_src = (np.ascontiguousarray(sm[box]), b_lo, step)
    del sm
    lap("crop")
    mask = teeth.tooth_mask(smc, threshold, spacing, fill_axis=_axis_towards_s(vol.affine))
    lap("mask")
    labels = teeth.separate_teeth(mask, spacing, h_mm=cfg.h_mm)
    labels = teeth.clean_regions(labels, spacing)
    labels = teeth.merge_split_teeth(labels, spacing)
    del mask
    lap("separate")
    if cfg.level_set not in ("slices", "gac", "none"):
        raise ToothSegError(f"level_set must be 'slices', 'gac' or 'none', not {cfg.level_set!r}")
    if cfg.level_set == "gac":
        labels = teeth.level_set_roots(
            smc, labels, spacing, threshold, iterations=cfg.level_set_iterations
        )
        labels = teeth.clean_regions(labels, spacing)
    elif cfg.level_set == "slices":
        labels = teeth.slice_level_set_roots(smc, labels, vol.affine, lo, threshold, enamel)
        labels = teeth.clean_regions(labels, spacing)
    lap("level_set")
    if labels.max() == 0:
        raise NoTeethError("no tooth-sized object in the volume above the tooth threshold")
    occlusal: tuple[np.ndarray, float] | None = None
    meshes: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def mesh_of(lab: int, box: tuple[slice, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        sl = tuple(
            slice(max(s.start - 2, 0), min(s.stop + 2, n))
            for s, n in zip(box, labels.shape, strict=True)
        )
        return _tooth_mesh(smc, labels, lab, sl, threshold, vol.affine, lo, cfg)

    def measure() -> list[teeth.ToothRegion]:
        return teeth.measure_teeth(
            labels,
            smc,
            vol.affine,
            enamel,
            lo,
            vertices={k: v[0] for k, v in meshes.items()},
            occlusal=occlusal,
        )

    def number(regions: list[teeth.ToothRegion]) -> np.ndarray:
        return assign_fdi(
            np.array([r.centroid for r in regions]),
            np.array([r.axis for r in regions]),
            np.array([r.volume_mm3 for r in regions]),
            jaw="both",
            occlusal=occlusal,
        )

    for lab_i, box in enumerate(ndi.find_objects(labels)):
        if box is not None:
            meshes[lab_i + 1] = mesh_of(lab_i + 1, box)
    lap("meshes")
    regions = measure()
    lap("measure")
    # the occlusal plane, where the volume shows both jaws: it splits the jaws and turns every
    # axis towards the other jaw (the enamel can mislead: buds, molars, streaks)
    normal, level, strength = occlusal_plane(
        (np.argwhere(labels > 0) + lo) @ vol.affine[:3, :3].T + vol.affine[:3, 3],
        np.array([r.axis for r in regions]),
        np.array([r.volume_mm3 for r in regions]),
    )
    if strength >= OCCLUSAL_MIN_STRENGTH:
        occlusal = (normal, level)
        towards = np.where(np.array([r.centroid @ normal for r in regions]) < level, 1.0, -1.0)
        if (towards * np.array([r.axis @ normal for r in regions]) < 0).any():
            regions = measure()
    lap("occlusal_plane")
    fdi = number(regions)
    orphans = [r.label for r, c in zip(regions, fdi, strict=True) if c == 0]
    if orphans:
        # a region left without a number that is cut from a tooth's body joins that tooth
        labels, grown = teeth.absorb_regions(
            labels, spacing, orphans, [r.label for r, c in zip(regions, fdi, strict=True) if c]
        )
        if grown:
            objs = ndi.find_objects(labels, max_label=max(meshes))
            for lab in orphans:
                if objs[lab - 1] is None:
                    del meshes[lab]
            for lab in grown:
                meshes[lab] = mesh_of(lab, objs[lab - 1])
            regions = measure()
            fdi = number(regions)
    lap("numbering")
    bone_v, bone_f = np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    bone_hu = None
    if bone_src is not None:
        bone_hu = float(detail.get("hard_tissue", surface.hard_tissue_level(bone_src[0])))
        bone_v, bone_f = bone_surface(*bone_src, labels, lo, bone_hu, vol.affine, cfg.bone_faces)
        del bone_src
    lap("bone")  # (a stage of every run, as the progress reports it: ~0 ms without the bone)
    out = []
    for r, code in zip(regions, fdi, strict=True):
        if code == 0:
            continue
        upper = code // 10 in (1, 2)
        if (jaw == "upper" and not upper) or (jaw == "lower" and upper):
            continue
        v, f, nrm = meshes[r.label]
        chk = surface.mesh_checks(v, f)
        out.append(
            CTTooth(
                fdi=int(code),
                vertices=v,
                faces=f,
                normals=nrm,
                volume_mm3=float(chk["volume_mm3"]),
                root_length_mm=r.root_length_mm,
                crown_height_mm=r.crown_height_mm,
                apex=r.apex,
                cej=r.cej,
                axis_direction=r.axis,
                watertight=bool(chk["watertight"]),
                manifold=bool(chk["manifold"]),
                label=r.label,
            )
        )
    lap("checks")
    timings["total"] = float(sum(timings.values()))
    return CTResult(
        out,
        threshold,
        spacing,
        vol.shape,
        vol.affine,
        labels,
        lo,
        jaw,
        timings,
        detail,
        bone_v,
        bone_f,
        bone_hu,
    )
