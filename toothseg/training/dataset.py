"""Dataset builder: labelled scans -> cached geometry images, targets and weights.

Training inputs are built **only** through :func:`toothseg.auto.pipeline.prepare_scan`,
the exact inference path (validation, repair, arch trimming, curvature, harmonic
map, geometry image), so training and inference cannot drift.

The targets (shrunk teeth, cores, boundary weights) and the in-memory training arrays
are :mod:`toothseg.training.dataset_targets`; synthetic jaws and resolution / noise
variants are :mod:`toothseg.training.dataset_variants`.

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

from toothseg.errors import DatasetError, ToothSegError
from toothseg.training.dataset_targets import TargetConfig, make_targets, pixel_fdi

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
    """Load a scan as :class:`toothseg.types.Mesh` (``toothseg.io.mesh_io``, else trimesh)."""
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
VARIANT_MODULES = ("auto.proxy", "eval.variants", "geometry.labels")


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
