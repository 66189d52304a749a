"""Dataset builder: labelled scans -> cached geometry images, targets and weights.

Training inputs are built **only** through :func:`toothseg.auto.pipeline.prepare_scan`,
the exact inference path (validation, repair, arch trimming, curvature, harmonic
map, geometry image), so training and inference cannot drift.

Targets
-------
Original per-face FDI labels (Teeth3DS ``face_labels``) are carried to the working
mesh through ``work.face_map`` and to pixels through ``gimage.pix2face``.  Then,
per tooth (at the target resolution, distances in that resolution's pixels):

* **shrinking** – a tooth pixel is dropped when it is within ``erode_px`` of a
  non-tooth pixel (gum or empty) or within ``gap_px`` of a pixel of *another* tooth,
  so neighbouring teeth are always separated by a background gap of at least
  ``2 * gap_px`` pixels.  The pipeline's max-flow refinement on the mesh re-grows
  the teeth to their true boundary (paper 000 §3.3);
* **core** – pixels of the shrunk tooth farther than ``core_frac`` × (its largest
  inner distance) from its border (seeds for the watershed in :mod:`toothseg.auto.decode`);
* **boundary weight** – ρ (20, paper 000 Eq. 7) on pixels within ``band_px`` of the
  shrunk mask's border and on every removed gap pixel; 1 elsewhere; 0 on pixels of
  hole-filling faces (no ground truth there).

Cache
-----
One ``.npz`` per scan in ``cache_dir`` (default ``~/.cache/toothseg/dataset``), keyed
by the sha256 of the scan and label files and :data:`CACHE_VERSION`.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage

from toothseg.errors import DatasetError, ToothSegError

CACHE_VERSION = "ds-v1"
MESH_SUFFIXES = (".ply", ".stl", ".obj", ".off", ".glb")
#: valid permanent-dentition FDI codes (0 = gum)
VALID_FDI = frozenset([0] + [q * 10 + i for q in (1, 2, 3, 4) for i in range(1, 9)])
UPPER_FDI = frozenset(q * 10 + i for q in (1, 2) for i in range(1, 9))
LOWER_FDI = frozenset(q * 10 + i for q in (3, 4) for i in range(1, 9))


def default_cache_dir() -> Path:
    """``$TOOTHSEG_CACHE`` or ``~/.cache/toothseg``, plus ``/dataset``."""
    base = os.environ.get("TOOTHSEG_CACHE") or str(Path.home() / ".cache" / "toothseg")
    return Path(base) / "dataset"


@dataclass
class ScanRecord:
    """One labelled scan of a training folder."""

    name: str
    mesh_path: Path
    label_path: Path
    patient: str


# ---------------------------------------------------------------------------- folder
def list_scans(data_dir: str | Path) -> list[ScanRecord]:
    """Pair every mesh with its label JSON.

    Parameters
    ----------
    data_dir : path
        Folder of ``NAME.ply`` (or .stl/.obj/.off/.glb) + ``NAME.json`` pairs.

    Returns
    -------
    list of ScanRecord, sorted by name.

    Raises
    ------
    DatasetError
        Folder missing or empty, a mesh without a label file or a label file
        without a mesh (the message names the file).
    """
    root = Path(data_dir)
    if not root.is_dir():
        raise DatasetError(f"training folder {root} does not exist or is not a directory")
    meshes = {p.stem: p for p in root.iterdir() if p.suffix.lower() in MESH_SUFFIXES}
    labels = {p.stem: p for p in root.iterdir() if p.suffix.lower() == ".json"}
    if not meshes:
        raise DatasetError(f"no scans ({', '.join(MESH_SUFFIXES)}) in {root}")
    for stem, p in sorted(meshes.items()):
        if stem not in labels:
            raise DatasetError(f"{p}: no label file {stem}.json beside it")
    for stem, p in sorted(labels.items()):
        if stem not in meshes:
            raise DatasetError(f"{p}: label file without a scan ({stem}.ply/.stl/...)")
    return [
        ScanRecord(stem, meshes[stem], labels[stem], stem.split("_")[0]) for stem in sorted(meshes)
    ]


def read_labels(label_path: Path, n_vertices: int, n_faces: int) -> dict[str, Any]:
    """Read and validate a Teeth3DS label JSON.

    Parameters
    ----------
    label_path : Path
    n_vertices, n_faces : int
        Counts of the scan the file belongs to.

    Returns
    -------
    dict with ``face_labels`` (m,) int32 FDI, ``labels`` (n,) int32 or None,
    ``jaw`` str or None, ``patient`` str or None.

    Raises
    ------
    DatasetError
        Unreadable JSON, no ``face_labels``/``labels``, wrong lengths, unknown FDI
        codes, or codes of the wrong jaw (naming the file).
    """
    try:
        doc = json.loads(Path(label_path).read_text())
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{label_path}: cannot read label JSON ({exc})") from exc
    if not isinstance(doc, dict):
        raise DatasetError(f"{label_path}: label JSON must be an object")
    out: dict[str, Any] = {"jaw": doc.get("jaw"), "patient": doc.get("id_patient"), "labels": None}
    try:
        if "labels" in doc:
            out["labels"] = np.asarray(doc["labels"], dtype=np.int64)
        if "face_labels" in doc:
            fl = np.asarray(doc["face_labels"], dtype=np.int64)
        elif out["labels"] is not None:
            fl = None
        else:
            raise DatasetError(f"{label_path}: has neither 'face_labels' nor 'labels'")
    except (TypeError, ValueError) as exc:
        raise DatasetError(f"{label_path}: labels are not integer lists ({exc})") from exc
    lab = out["labels"]
    if lab is not None and (lab.ndim != 1 or lab.shape[0] != n_vertices):
        raise DatasetError(
            f"{label_path}: 'labels' has {lab.size} entries but the scan has {n_vertices} vertices"
        )
    if fl is not None and (fl.ndim != 1 or fl.shape[0] != n_faces):
        raise DatasetError(
            f"{label_path}: 'face_labels' has {fl.size} entries but the scan has {n_faces} faces"
        )
    for key, arr in (("labels", lab), ("face_labels", fl)):
        if arr is None:
            continue
        bad = sorted(set(np.unique(arr).tolist()) - VALID_FDI)
        if bad:
            raise DatasetError(f"{label_path}: unknown FDI codes in '{key}': {bad[:10]}")
    out["face_labels"] = fl.astype(np.int32) if fl is not None else None
    if out["labels"] is not None:
        out["labels"] = out["labels"].astype(np.int32)
    codes = set(np.unique(fl if fl is not None else lab).tolist()) - {0}
    jaw = out["jaw"]
    if jaw in ("upper", "lower"):
        wrong = codes - (UPPER_FDI if jaw == "upper" else LOWER_FDI)
        if wrong:
            raise DatasetError(f"{label_path}: jaw is {jaw!r} but labels contain {sorted(wrong)}")
    elif codes:
        if codes <= UPPER_FDI:
            out["jaw"] = "upper"
        elif codes <= LOWER_FDI:
            out["jaw"] = "lower"
        else:
            raise DatasetError(f"{label_path}: labels mix upper and lower teeth {sorted(codes)}")
    if not codes:
        raise DatasetError(f"{label_path}: no tooth labels (all gum)")
    return out


def face_labels_from_vertices(faces: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Majority vertex label per face (tooth wins ties over gum).

    Parameters
    ----------
    faces : (m, 3) int64
    labels : (n,) int32

    Returns
    -------
    (m,) int32
    """
    fl = labels[faces]
    a, b, c = fl[:, 0], fl[:, 1], fl[:, 2]
    out = np.where((a == b) | (a == c), a, np.where(b == c, b, np.maximum(np.maximum(a, b), c)))
    result: np.ndarray = out.astype(np.int32)
    return result


def load_scan_mesh(path: Path) -> Any:
    """Load a scan as :class:`toothseg.types.Mesh` (through ``toothseg.io.mesh_io`` when
    present).
    """
    try:
        from toothseg.io.mesh_io import load_mesh
    except ImportError:  # pragma: no cover - before mesh_io lands
        import trimesh

        from toothseg.types import Mesh

        tm: Any = trimesh.load(str(path), process=False, force="mesh")
        return Mesh(
            np.asarray(tm.vertices, np.float64), np.asarray(tm.faces, np.int64), path.suffix[1:]
        )
    try:
        return load_mesh(path)
    except ToothSegError as exc:
        raise DatasetError(f"{path}: {exc}") from exc


# ---------------------------------------------------------------------------- targets
def pixel_fdi(pix2face: np.ndarray, face_map: np.ndarray, face_labels: np.ndarray) -> np.ndarray:
    """FDI label of every pixel.

    Parameters
    ----------
    pix2face : (H, W) int64
        Work face per pixel, -1 = empty.
    face_map : (l,) int64
        Original face per work face, -1 for hole-fill faces.
    face_labels : (m,) int32
        Original FDI per face.

    Returns
    -------
    (H, W) int16
        FDI per pixel, 0 gum, -1 empty pixel, -2 hole-fill face (no truth).
    """
    out = np.full(pix2face.shape, -1, np.int16)
    inside = pix2face >= 0
    orig = face_map[pix2face[inside]]
    vals = np.where(orig >= 0, face_labels[np.maximum(orig, 0)], -2)
    out[inside] = vals.astype(np.int16)
    return out


def downsample_labels(fdi: np.ndarray, scale: int) -> np.ndarray:
    """Nearest (top-left of each block's centre) downsampling of a label image."""
    if scale == 1:
        return fdi
    o = scale // 2
    return np.ascontiguousarray(fdi[o::scale, o::scale])


def downsample_image(img: np.ndarray, scale: int) -> np.ndarray:
    """Area (block-mean) downsampling, identical to ``avg_pool2d(scale)``."""
    if scale == 1:
        return img.astype(np.float32)
    h, w = img.shape
    result: np.ndarray = (
        img.reshape(h // scale, scale, w // scale, scale).mean(axis=(1, 3)).astype(np.float32)
    )
    return result


@dataclass
class TargetConfig:
    """Shrinking / core / boundary parameters in pixels of the *target* resolution."""

    erode_px: float = 1.0
    gap_px: float = 1.5
    band_px: float = 1.0
    core_frac: float = 0.4
    rho: float = 20.0

    @classmethod
    def for_scale(cls, scale: int) -> TargetConfig:
        """Defaults for a target at ``256/scale × 1024/scale`` (given at 128×512)."""
        f = 2.0 / scale
        return cls(erode_px=1.0 * f, gap_px=1.5 * f, band_px=1.0 * f)


def make_targets(fdi: np.ndarray, cfg: TargetConfig | None = None) -> dict[str, np.ndarray]:
    """Shrunk tooth mask, instances, core mask and boundary weights.

    Parameters
    ----------
    fdi : (H, W) int16
        Pixel FDI labels as from :func:`pixel_fdi`.
    cfg : TargetConfig

    Returns
    -------
    dict with ``instances`` (H, W) int16 (FDI of the shrunk tooth, 0 elsewhere),
    ``tooth`` (H, W) uint8, ``core`` (H, W) uint8, ``weight`` (H, W) float32.
    """
    cfg = cfg or TargetConfig()
    teeth = [int(t) for t in np.unique(fdi) if t > 0]
    inst = np.zeros(fdi.shape, np.int16)
    core = np.zeros(fdi.shape, np.uint8)
    anytooth = fdi > 0
    not_tooth = (fdi == 0) | (fdi == -1)
    d_gum = (
        ndimage.distance_transform_edt(~not_tooth) if not_tooth.any() else np.full(fdi.shape, 1e9)
    )
    for t in teeth:
        m = fdi == t
        other = anytooth & ~m
        d_other = ndimage.distance_transform_edt(~other) if other.any() else np.full(fdi.shape, 1e9)
        keep = m & (d_other > cfg.gap_px) & (d_gum > cfg.erode_px)
        if not keep.any():
            continue
        lab, n = ndimage.label(keep)
        if n > 1:  # keep the largest piece so each tooth is one instance
            sizes = np.bincount(lab.ravel())
            sizes[0] = 0
            keep = lab == int(np.argmax(sizes))
        inst[keep] = t
        d_in = ndimage.distance_transform_edt(keep)
        core[keep & (d_in >= max(1.0, cfg.core_frac * float(d_in.max())))] = 1
    tooth = (inst > 0).astype(np.uint8)
    d_out = ndimage.distance_transform_edt(tooth == 0)
    d_in = ndimage.distance_transform_edt(tooth == 1)
    band = ((tooth == 1) & (d_in <= cfg.band_px)) | ((tooth == 0) & (d_out <= cfg.band_px + 0.5))
    band |= anytooth & (tooth == 0)  # removed gap / rim pixels
    weight = np.where(band, cfg.rho, 1.0).astype(np.float32)
    weight[fdi == -2] = 0.0
    return {"instances": inst, "tooth": tooth, "core": core, "weight": weight}


# ---------------------------------------------------------------------------- cache
#: modules whose source decides the geometry image; their code is part of the cache key
PIPELINE_MODULES = (
    "auto.pipeline",
    "geometry.repair",
    "geometry.validate",
    "geometry.topology",
    "auto.trim",
    "geometry.curvature",
    "auto.parameterize",
    "auto.geometry_image",
    "config",
    "io.mesh_io",
)
#: the modules that make a training variant and its proxy
VARIANT_MODULES = ("auto.proxy", "eval.variants")


def pipeline_fingerprint(modules: Iterable[str] = PIPELINE_MODULES) -> str:
    """sha256 (16 hex) of the source of ``toothseg.<module>`` for each of ``modules``
    (default: the modules on the inference path up to the image).

    Raises
    ------
    ValueError
        A module does not exist: a renamed module must not silently drop out of the key.
    """
    import importlib.util

    h = hashlib.sha256()
    for mod in modules:
        spec = importlib.util.find_spec(f"toothseg.{mod}")
        if spec is None or not spec.origin or not Path(spec.origin).is_file():
            raise ValueError(f"pipeline_fingerprint: no module toothseg.{mod}")
        h.update(Path(spec.origin).read_bytes())
    return h.hexdigest()[:16]


def _sha(paths: Iterable[Path]) -> str:
    h = hashlib.sha256(CACHE_VERSION.encode())
    h.update(pipeline_fingerprint().encode())
    for p in paths:
        h.update(Path(p).read_bytes())
    return h.hexdigest()[:20]


def build_example(mesh: Any, face_labels: np.ndarray, settings: Any = None) -> dict[str, Any]:
    """Run the inference path on one labelled mesh and return the arrays to cache.

    Parameters
    ----------
    mesh : toothseg.types.Mesh
    face_labels : (m,) int32
        FDI per original face.
    settings : toothseg.config.PipelineSettings or None

    Returns
    -------
    dict with ``image`` (256, 1024) float32, ``fdi`` (256, 1024) int16 (see
    :func:`pixel_fdi`), ``instances``/``tooth``/``core``/``weight`` at full resolution
    (:func:`make_targets` with ``TargetConfig.for_scale(1)``), ``fill`` () float32.
    """
    from toothseg.auto.pipeline import prepare_scan

    prep = prepare_scan(mesh, settings=settings)
    gi = prep.gimage
    fdi = pixel_fdi(np.asarray(gi.pix2face), np.asarray(prep.work.face_map), face_labels)
    image = np.asarray(gi.image, np.float32)
    empty = np.asarray(gi.pix2face) < 0
    fill = float(np.median(image[empty])) if empty.any() else float(np.median(image))
    tg = make_targets(fdi, TargetConfig.for_scale(1))
    return {"image": image, "fdi": fdi, "fill": np.asarray(fill, np.float32), **tg}


def cache_scan(
    rec: ScanRecord, cache_dir: Path, settings: Any = None, reuse_stale: bool = False
) -> Path:
    """Build (or reuse) the cache file of one scan; returns its path.

    ``reuse_stale`` takes the newest cache file of the same scan name even when the
    pipeline code changed since (development convenience; the default rebuilds).
    """
    key = _sha([rec.mesh_path, rec.label_path])
    out = Path(cache_dir) / f"{rec.name}-{key}.npz"
    if out.exists():
        return out
    if reuse_stale:
        old = sorted(Path(cache_dir).glob(f"{rec.name}-*.npz"), key=lambda p: p.stat().st_mtime)
        old = [p for p in old if ".tmp." not in p.name]
        if old:
            return old[-1]
    mesh = load_scan_mesh(rec.mesh_path)
    lab = read_labels(rec.label_path, mesh.n_vertices, mesh.n_faces)
    fl = lab["face_labels"]
    if fl is None:
        fl = face_labels_from_vertices(mesh.faces, lab["labels"])
    try:
        arrays = build_example(mesh, fl, settings)
    except ToothSegError as exc:
        raise DatasetError(f"{rec.mesh_path}: the pipeline rejected the scan ({exc})") from exc
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f"{out.stem}.{os.getpid()}.tmp.npz")
    meta = {"name": rec.name, "patient": str(lab["patient"] or rec.patient), "jaw": str(lab["jaw"])}
    np.savez_compressed(tmp, **{k: np.asarray(v) for k, v in {**meta, **arrays}.items()})  # type: ignore[arg-type]
    os.replace(tmp, out)
    return out


def validate_folder(data_dir: str | Path) -> list[ScanRecord]:
    """:func:`list_scans` plus label checks of every pair (lengths, FDI codes)."""
    recs = list_scans(data_dir)
    for rec in recs:
        mesh = load_scan_mesh(rec.mesh_path)
        read_labels(rec.label_path, mesh.n_vertices, mesh.n_faces)
    return recs


def build_cache(
    data_dir: str | Path,
    cache_dir: str | Path | None = None,
    settings: Any = None,
    progress: Callable[[int, int, str], None] | None = None,
    skip_failures: bool = False,
    reuse_stale: bool = False,
) -> list[Path]:
    """Cache every scan of a folder (validated first, so bad labels fail fast).

    Parameters
    ----------
    data_dir : path
    cache_dir : path or None
        Default :func:`default_cache_dir`.
    settings : PipelineSettings or None
    progress : callable(done, total, name) or None
    reuse_stale : bool
        See :func:`cache_scan`.
    skip_failures : bool
        If True, scans the pipeline rejects are skipped (reported through
        ``progress`` with name ``"FAILED:<name>"``) instead of raising.

    Returns
    -------
    list of Path, one npz per scan that was cached.
    """
    recs = validate_folder(data_dir)
    cdir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    paths = []
    for i, rec in enumerate(recs):
        try:
            paths.append(cache_scan(rec, cdir, settings, reuse_stale))
            tag = rec.name
        except DatasetError:
            if not skip_failures:
                raise
            tag = f"FAILED:{rec.name}"
        if progress is not None:
            progress(i + 1, len(recs), tag)
    return paths


def build_synthetic_cache(
    n: int,
    cache_dir: str | Path | None = None,
    seed: int = 0,
    n_faces: int = 16000,
    settings: Any = None,
) -> list[Path]:
    """Cache ``n`` synthetic jaws from :func:`toothseg.eval.synthetic.make_jaw`.

    Jaws alternate upper / lower; 0–3 random missing teeth.
    """
    from toothseg.eval.synthetic import make_jaw

    cdir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        jaw = "upper" if i % 2 == 0 else "lower"
        q = (1, 2) if jaw == "upper" else (3, 4)
        pool = [a * 10 + b for a in q for b in range(1, 8)]
        k = int(rng.integers(0, 4))
        missing = tuple(int(x) for x in rng.choice(pool, size=k, replace=False))
        s = int(seed * 100003 + i)
        name = f"syn{s:07d}_{jaw[0].upper()}"
        crowd = float(rng.uniform(0.0, 1.0))
        miss = ".".join(map(str, missing))
        tag = f"{CACHE_VERSION}-{pipeline_fingerprint()}-{n_faces}-{miss}-{crowd:.3f}"
        path = cdir / f"{name}-{hashlib.sha256(tag.encode()).hexdigest()[:16]}.npz"
        if not path.exists():
            sj = make_jaw(
                jaw=jaw, n_faces=n_faces, missing=missing, seed=s, crowding=crowd, rotate=True
            )
            arrays = build_example(sj.mesh, np.asarray(sj.face_labels, np.int32), settings)
            cdir.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")
            meta = {"name": name, "patient": f"syn{s}", "jaw": jaw}
            np.savez_compressed(tmp, **{k: np.asarray(v) for k, v in {**meta, **arrays}.items()})  # type: ignore[arg-type]
            os.replace(tmp, path)
        out.append(path)
    return out


def build_variant_cache(
    data_dir: str | Path,
    cache_dir: str | Path | None = None,
    per_scan: int = 1,
    seed: int = 0,
    settings: Any = None,
    names: Iterable[str] | None = None,
    progress: Callable[[int, int, str], None] | None = None,
) -> list[Path]:
    """Cache resolution / noise variants of the real scans, through the proxy path.

    Each variant (:func:`toothseg.eval.variants.make_variant`) is one of the real scans
    made finer (Loop or midpoint+Taubin subdivision, or a quadric remesh, to 64k or
    256k faces) with 0-25 µm of Gaussian noise, then taken to the training scale
    exactly as the pipeline does for a fine scan (:func:`toothseg.auto.proxy.make_proxy`); its
    labels follow each step.  A variant keeps the patient of its source scan, so the
    patient folds never mix a variant of a validation patient into training.

    Parameters
    ----------
    data_dir : path
    cache_dir : path or None
    per_scan : int
        Variants per scan.
    seed : int
    settings : PipelineSettings or None
    names : iterable of str, optional
        Only these scans (default all).
    progress : callable(done, total, name) or None

    Returns
    -------
    list of Path
    """
    from toothseg.auto import proxy as px
    from toothseg.config import PipelineSettings
    from toothseg.eval.variants import make_variant
    from toothseg.types import Mesh

    settings = settings or PipelineSettings()
    cdir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    recs = list_scans(data_dir)
    if names is not None:
        keep = set(names)
        recs = [r for r in recs if r.name in keep]
    out = []
    total = len(recs) * per_scan
    for i, rec in enumerate(recs):
        for j in range(per_scan):
            rng = np.random.default_rng([seed, i, j])
            method = ("loop", "midpoint", "remesh")[(i + j) % 3]
            faces = int(rng.choice([64_000, 256_000]))
            sigma = round(float(rng.uniform(0.0, 25.0)), 1)
            vname = f"{rec.name}~{method}{faces // 1000}k-{sigma:g}um"
            tag = (
                f"{_sha([rec.mesh_path, rec.label_path])}-{pipeline_fingerprint(VARIANT_MODULES)}"
                f"-{method}-{faces}-{sigma}-{settings.proxy_edge_mm}"
            )
            path = cdir / f"{vname}-{hashlib.sha256(tag.encode()).hexdigest()[:16]}.npz"
            if not path.exists():
                mesh = load_scan_mesh(rec.mesh_path)
                lab = read_labels(rec.label_path, mesh.n_vertices, mesh.n_faces)
                fl = lab["face_labels"]
                if fl is None:
                    fl = face_labels_from_vertices(mesh.faces, lab["labels"])
                var = make_variant(
                    mesh.vertices,
                    mesh.faces,
                    fl,
                    faces,
                    method,
                    sigma,
                    seed=int(rng.integers(1 << 30)),
                )
                pv, pf, plab, _ = px.make_proxy(
                    var.vertices, var.faces, settings.proxy_edge_mm, face_labels=var.face_labels
                )
                assert plab is not None  # labels were given
                try:
                    arrays = build_example(Mesh(pv, pf), plab, settings)
                except ToothSegError as exc:
                    if progress is not None:
                        progress(i * per_scan + j + 1, total, f"FAILED:{vname}: {exc}")
                    continue
                cdir.mkdir(parents=True, exist_ok=True)
                tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")
                meta = {
                    "name": vname,
                    "patient": str(lab["patient"] or rec.patient),
                    "jaw": str(lab["jaw"]),
                }
                payload = {k: np.asarray(v) for k, v in {**meta, **arrays}.items()}
                np.savez_compressed(tmp, **payload)  # type: ignore[arg-type]
                os.replace(tmp, path)
            out.append(path)
            if progress is not None:
                progress(i * per_scan + j + 1, total, vname)
    return out


# ---------------------------------------------------------------------------- arrays
@dataclass
class Arrays:
    """Training arrays at one resolution.

    Attributes
    ----------
    image : (N, 1, h, w) float32
    targets : (N, 3, h, w) float32  (tooth, core, weight)
    instances : (N, h, w) int16  FDI of the shrunk teeth
    fill : (N,) float32
    names, patients : list of str
    """

    image: np.ndarray
    targets: np.ndarray
    instances: np.ndarray
    fill: np.ndarray
    names: list[str]
    patients: list[str]


def load_arrays(paths: list[Path], scale: int = 2, cfg: TargetConfig | None = None) -> Arrays:
    """Load cache files and build targets at ``256/scale × 1024/scale``."""
    if not paths:
        raise DatasetError("no cached scans to load")
    cfg = cfg or TargetConfig.for_scale(scale)
    imgs, tgs, insts, fills, names, pats = [], [], [], [], [], []
    for p in paths:
        with np.load(p, allow_pickle=False) as z:
            img = downsample_image(z["image"], scale)
            fdi = downsample_labels(z["fdi"], scale)
            t = make_targets(fdi, cfg)
            imgs.append(img[None])
            tgs.append(np.stack([t["tooth"], t["core"], t["weight"]]).astype(np.float32))
            insts.append(t["instances"])
            fills.append(float(z["fill"]))
            names.append(str(z["name"]))
            pats.append(str(z["patient"]))
    return Arrays(
        np.stack(imgs).astype(np.float32),
        np.stack(tgs),
        np.stack(insts),
        np.asarray(fills, np.float32),
        names,
        pats,
    )
