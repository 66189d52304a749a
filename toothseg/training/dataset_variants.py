"""More training examples than the labelled scans: synthetic jaws
(:func:`build_synthetic_cache`) and resolution / noise variants of the real scans through
the proxy path (:func:`build_variant_cache`), cached like :mod:`toothseg.training.dataset`.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from toothseg.errors import ToothSegError
from toothseg.training.dataset import (
    CACHE_VERSION,
    VARIANT_MODULES,
    _sha,
    build_example,
    default_cache_dir,
    face_labels_from_vertices,
    list_scans,
    load_scan_mesh,
    pipeline_fingerprint,
    read_labels,
)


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
            if settings.proxy_smooth_mm:  # (keys made without it stay valid)
                tag += f"-smooth{settings.proxy_smooth_mm}"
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
                    var.vertices,
                    var.faces,
                    settings.proxy_edge_mm,
                    face_labels=var.face_labels,
                    smooth_mm=settings.proxy_smooth_mm,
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
