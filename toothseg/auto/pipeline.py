"""The automatic segmentation pipeline: a scan in, FDI labels out."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from toothseg import __version__
from toothseg.config import PipelineSettings
from toothseg.errors import ModelError
from toothseg.segmentation import Segmentation
from toothseg.types import Mesh, WorkMesh

ProgressFn = Callable[[str, float], None]

#: the stages, in order, with their share of the progress bar
STAGES: tuple[tuple[str, float], ...] = (
    ("load", 0.05),
    ("proxy", 0.10),
    ("repair", 0.15),
    ("curvature", 0.20),
    ("parameterize", 0.40),
    ("geometry_image", 0.45),
    ("inference", 0.60),
    ("backproject", 0.65),
    ("refine", 0.80),
    ("fdi", 0.85),
    ("full_resolution", 0.95),
    ("labels", 1.00),
)
_PROGRESS = dict(STAGES)


@dataclass
class PreparedScan:
    """Everything before inference; the training set is built from exactly this.

    Attributes
    ----------
    mesh : Mesh
        The input, unchanged.
    work : WorkMesh
        Repaired, trimmed disk.
    curvature : (k,) float64
        Signed mean curvature of the working vertices (1/mm).
    param : toothseg.auto.parameterize.Parameterization
    gimage : toothseg.auto.geometry_image.GeometryImage
    timings_ms : dict
    topology : toothseg.geometry.curvature.EdgeTopology
        Edges of the working mesh, computed once.
    """

    mesh: Mesh
    work: WorkMesh
    curvature: np.ndarray
    param: Any
    gimage: Any
    timings_ms: dict[str, float] = field(default_factory=dict)
    topology: Any = None


class _Clock:
    def __init__(self, progress: ProgressFn | None) -> None:
        self.timings: dict[str, float] = {}
        self.progress = progress

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        yield
        self.timings[name] = round(
            self.timings.get(name, 0.0) + (time.perf_counter() - t0) * 1e3, 3
        )
        if self.progress is not None:
            self.progress(name, _PROGRESS.get(name, 0.0))


def _as_mesh(
    source: Mesh | str | Path | bytes, settings: PipelineSettings, file_type: str | None
) -> Mesh:
    if isinstance(source, Mesh):
        return source
    from toothseg.io.mesh_io import load_mesh

    return load_mesh(source, file_type=file_type, max_faces=settings.max_faces)


def prepare_scan(
    source: Mesh | str | Path | bytes,
    settings: PipelineSettings | None = None,
    *,
    file_type: str | None = None,
    progress: ProgressFn | None = None,
    _clock: _Clock | None = None,
) -> PreparedScan:
    """Load, validate, repair, trim, map and rasterise one scan.

    Parameters
    ----------
    source : Mesh, path or bytes
    settings : PipelineSettings, optional
    file_type : str, optional
        Format when ``source`` is bytes (``"stl"``, ``"ply"``, ...).

    Returns
    -------
    PreparedScan
    """
    from toothseg.auto.geometry_image import build_geometry_image
    from toothseg.auto.parameterize import harmonic_rectangle
    from toothseg.auto.trim import trim_to_arch
    from toothseg.geometry.curvature import mean_curvature
    from toothseg.geometry.repair import repair_edges as input_edges
    from toothseg.geometry.repair import repair_topology
    from toothseg.geometry.topology import edge_topology as work_edges
    from toothseg.geometry.validate import validate_scan

    settings = settings or PipelineSettings()
    clock = _clock or _Clock(progress)
    if isinstance(source, Mesh) and _clock is not None:
        mesh = source  # segment() loaded it, inside its own "load" stage
    else:
        with clock.stage("load"):
            mesh = _as_mesh(source, settings, file_type)
    with clock.stage("repair"):
        edges = input_edges(mesh)  # shared by validation and repair
        validate_scan(mesh, edges=edges)
        work = repair_topology(mesh, edges=edges)
        if settings.trim:
            work = trim_to_arch(work)
    with clock.stage("curvature"):
        topo = work_edges(work.faces, len(work.vertices))  # shared by curvature and the map
        curv = mean_curvature(work.vertices, work.faces, topology=topo)
    with clock.stage("parameterize"):
        param = harmonic_rectangle(work.vertices, work.faces, topology=topo)
    with clock.stage("geometry_image"):
        gimage = build_geometry_image(
            work.vertices,
            work.faces,
            param.uv,
            curv,
            shape=(settings.image_height, settings.image_width),
        )
    return PreparedScan(mesh, work, curv, param, gimage, clock.timings, topo)


def warm_up() -> None:
    """Import the heavy numerical modules now, so the first job does not pay for it.

    Workers call this at start-up (pyamg alone costs ~0.15 s to import).
    """
    import onnxruntime  # noqa: F401
    import pyamg  # noqa: F401
    import scipy.sparse.csgraph  # noqa: F401
    import scipy.spatial  # noqa: F401

    from toothseg.auto import backproject, fdi, geometry_image, parameterize, refine, trim  # noqa: F401
    from toothseg.io import mesh_io  # noqa: F401
    from toothseg.io._common import _import_trimesh

    _import_trimesh()


def load_model(
    model: str | Path | Any | None = None, settings: PipelineSettings | None = None
) -> Any:
    """Load (and check) the segmentation model once, for reuse across scans.

    Parameters
    ----------
    model : path, loaded model or None
        ``None`` takes ``settings.model_path``, then the model shipped in the package.

    Raises
    ------
    ModelError
        No model available, or it is corrupt / foreign / fails its checksum.
    """
    from toothseg.auto.inference import OnnxSegmenter, default_model_path

    settings = settings or PipelineSettings()
    if model is not None and not isinstance(model, (str, Path)):
        return model
    path = Path(model) if model is not None else (settings.model_path or default_model_path())
    if path is None:
        raise ModelError(
            "no segmentation model: none is shipped in this install; pass --model PATH "
            "or set TOOTHSEG_MODEL_PATH"
        )
    return OnnxSegmenter(
        path,
        threads=settings.onnx_threads,
        expected_sha256=settings.model_sha256,
        flip_tta=settings.flip_tta,
        min_mean_prob=settings.min_tooth_confidence,
    )


def work_face_labels(work: WorkMesh, face_labels: np.ndarray) -> np.ndarray:
    """Map per-face labels of the original mesh onto the working mesh (hole fill -> 0).

    Parameters
    ----------
    work : WorkMesh
    face_labels : (m,) int
        Labels of the ORIGINAL faces.

    Returns
    -------
    (l,) int32
    """
    face_labels = np.asarray(face_labels)
    fm = work.face_map
    return np.where(fm >= 0, face_labels[np.clip(fm, 0, None)], 0).astype(np.int32)


def segment(
    source: Mesh | str | Path | bytes,
    jaw: str = "auto",
    model: str | Path | Any | None = None,
    settings: PipelineSettings | None = None,
    progress: ProgressFn | None = None,
    *,
    file_type: str | None = None,
    oracle_face_labels: np.ndarray | None = None,
    oracle_shrink_px: int = 2,
    missing_teeth: Any = None,
    dentition: str | None = None,
    fdi_model: Any = None,
) -> Segmentation:
    """Segment one intraoral scan into teeth with FDI numbers.

    Parameters
    ----------
    source : Mesh, path or bytes
        The scan (STL, PLY, OBJ, OFF or GLB), in millimetres.
    jaw : {"auto", "upper", "lower"}
    model : path or loaded model, optional
        See :func:`load_model`.
    settings : PipelineSettings, optional
    progress : callable(stage, fraction), optional
        Called after each stage.
    oracle_face_labels : (m,) int, optional
        Known per-face labels of the input: the mask is rendered from them
        (shrunk by ``oracle_shrink_px``) instead of running the model, through
        the same back-projection and refinement path.  For evaluation.
    missing_teeth : iterable of int or comma-separated str, optional
        Client hint: FDI codes known to be absent (e.g. ``[18, 28]``); the numbering
        never uses them unless there are more teeth than codes left (then with a
        warning in :attr:`Segmentation.warnings`).
    dentition : {"permanent", "mixed"}, optional
        Client hint: ``"mixed"`` makes second / third molars (7, 8) improbable.
    fdi_model : toothseg.auto.fdi_model.ToothClassifier, optional
        Instead of the shipped tooth classifier (cross-validation).

    Returns
    -------
    Segmentation
    """
    from toothseg.auto import proxy as px
    from toothseg.auto.backproject import image_to_faces
    from toothseg.auto.fdi import assign_fdi_details, validate_hints
    from toothseg.auto.inference import oracle_instances, pixel_areas
    from toothseg.auto.refine import merge_fragments, refine_faces
    from toothseg.geometry.curvature import crease_curvature
    from toothseg.geometry.labels import face_labels_from_vertex_labels as face_labels_from_vertices
    from toothseg.geometry.labels import propagate_labels, vertex_labels_from_face_labels
    from toothseg.geometry.topology import dual_graph

    if jaw not in ("auto", "upper", "lower"):
        raise ValueError(f"jaw must be 'auto', 'upper' or 'lower', got {jaw!r}")
    missing, dentition = validate_hints(missing_teeth, dentition)  # bad hints fail before any work
    settings = settings or PipelineSettings()
    clock = _Clock(progress)
    if oracle_face_labels is None:
        net = load_model(model, settings)
        model_info = {"name": net.name, "sha256": net.sha256}
    else:
        net = None
        model_info = {"name": "oracle", "sha256": ""}
    with clock.stage("load"):
        mesh = _as_mesh(source, settings, file_type)
    if oracle_face_labels is not None and len(oracle_face_labels) != mesh.n_faces:
        raise ValueError(
            f"oracle_face_labels has {len(oracle_face_labels)} entries, the mesh "
            f"{mesh.n_faces} faces"
        )
    # a scan finer than the training scans is segmented on a proxy at their scale
    # (toothseg.auto.proxy), then its boundaries are cut again at full resolution
    med_edge = px.median_edge_mm(mesh.vertices, mesh.faces)
    use_proxy = settings.proxy and px.needs_proxy(med_edge, settings.proxy_trigger_mm)
    image_mesh, oracle_image = mesh, oracle_face_labels
    if use_proxy:
        with clock.stage("proxy"):
            # spikes at the rim (meshing artefacts) would pull the arch ends into the gum;
            # the faces peeled off take their labels from the nearest proxy face below
            pv, pf, oracle_image, kept = px.make_proxy(
                mesh.vertices,
                mesh.faces,
                settings.proxy_edge_mm,
                med_edge,
                oracle_face_labels,
                smooth_mm=settings.proxy_smooth_mm,
            )
            image_mesh = Mesh(pv, pf, mesh.source_format, mesh.vertex_order)
    prep = prepare_scan(image_mesh, settings, _clock=clock)
    work, gimg = prep.work, prep.gimage

    with clock.stage("inference"):
        area = pixel_areas(gimg.pix2face, work.vertices, work.faces)
        if net is None:
            assert oracle_image is not None
            wl = work_face_labels(work, oracle_image)
            _, wl_inst = np.unique(wl, return_inverse=True)  # 0 stays 0 (gum is the smallest)
            if not np.any(wl == 0):
                wl_inst = wl_inst + 1
            mask = oracle_instances(wl_inst.reshape(-1), gimg.pix2face, oracle_shrink_px, area)
        else:
            mask = net.predict(gimg.image, pixel_area=area)
    with clock.stage("backproject"):
        graph = dual_graph(work.vertices, work.faces)  # shared by the face-level stages
        finst = image_to_faces(mask, gimg.pix2face, work.faces, graph=graph)
    with clock.stage("refine"):
        # the cut runs on the dual graph, so it lands on mesh edges as the truth does
        if settings.refine and finst.max() > 0:
            crease = crease_curvature(
                work.vertices, work.faces, prep.curvature, edges=prep.topology.edges
            )
            finst = refine_faces(
                work.vertices,
                work.faces,
                finst,
                crease,
                capacity=settings.capacity,
                on="faces",
                graph=graph,
            )
        finst = merge_fragments(work.vertices, work.faces, finst, graph=graph)
        inst = vertex_labels_from_face_labels(work.faces, finst, len(work.vertices))
    with clock.stage("fdi"):
        inst_img = propagate_labels(image_mesh, work, inst)
        fd = assign_fdi_details(
            image_mesh.vertices,
            image_mesh.faces,
            inst_img,
            jaw=jaw,
            missing_teeth=missing,
            dentition=dentition,
            classifier=fdi_model,
        )
        jaw_found, fdi_of = fd.jaw, fd.fdi
    # instances per face of the image mesh: faces outside the working mesh (islands,
    # trimmed, degenerate) follow their vertices, every other face the refined cut
    face_inst = face_labels_from_vertices(image_mesh.faces, inst_img)
    ok = work.face_map >= 0
    face_inst[work.face_map[ok]] = finst[ok]
    crease_scale = None
    if use_proxy:
        with clock.stage("full_resolution"):
            near = px.nearest_face(pv, pf, mesh.vertices[mesh.faces].mean(axis=1))
            if settings.refine and face_inst.max() > 0:
                crease_scale = settings.crease_scale_mm
                # the faces near a boundary, found on the proxy (cheap), cut again at full size
                margin = settings.full_band_mm + settings.full_inward_mm + 1.0
                # peeled spikes keep their nearest proxy face's label: a cut through them
                # would follow a curvature that is meaningless there
                band = px.boundary_band(pv, pf, face_inst, margin)[near] & kept
                face_inst = px.refine_full_resolution(
                    mesh.vertices,
                    mesh.faces,
                    face_inst[near],
                    band,
                    scale_mm=crease_scale,
                    band_mm=settings.full_band_mm,
                    inward_mm=settings.full_inward_mm,
                    capacity=settings.capacity,
                )
            else:
                face_inst = face_inst[near]
            inst_full = vertex_labels_from_face_labels(mesh.faces, face_inst, mesh.n_vertices)
    else:
        inst_full = inst_img
    with clock.stage("labels"):
        # a tiny tooth may own faces but no vertex (vertex majority): size for both
        lut = np.zeros(int(max(inst_full.max(), face_inst.max())) + 1, np.int32)
        for k, v in fdi_of.items():
            lut[int(k)] = int(v)
        labels = lut[inst_full]
        face_labels = lut[face_inst]
        # instances 1..k in FDI order, 0 = gum
        codes = np.unique(labels[labels > 0])
        instances = np.zeros_like(labels)
        if codes.size:
            instances = np.where(labels > 0, np.searchsorted(codes, labels) + 1, 0).astype(np.int32)
    scale = px.ScaleInfo(
        input_median_edge_mm=med_edge,
        proxy=use_proxy,
        image_median_edge_mm=px.median_edge_mm(image_mesh.vertices, image_mesh.faces)
        if use_proxy
        else med_edge,
        proxy_faces=image_mesh.n_faces,
        crease_scale_mm=crease_scale,
        smooth_mm=settings.proxy_smooth_mm if use_proxy else None,
    )
    timings = dict(clock.timings)
    timings["total"] = round(sum(timings.values()), 3)
    return Segmentation(
        mesh=mesh,
        jaw=jaw_found,
        labels=labels.astype(np.int32),
        instances=instances.astype(np.int32),
        face_labels=np.asarray(face_labels, np.int32),
        repairs=[r.to_dict() for r in work.repairs],
        timings_ms=timings,
        model=model_info,
        version=__version__,
        parameterization={
            "solver": prep.param.solver,
            "weights": prep.param.weights,
            "ends_method": getattr(prep.param, "ends_method", "eq2"),
            "flipped_triangles": int(prep.param.flipped),
            "work_vertices": len(work.vertices),
            "work_faces": len(work.faces),
            "trimmed_vertices": len(work.trimmed_vertices),
        },
        scale=scale.to_dict(),
        fdi_confidence={int(fdi_of[k]): float(c) for k, c in fd.confidence.items()},
        fdi_runner_up={int(fdi_of[k]): int(c) for k, c in fd.runner_up.items()},
        numbering_confidence=float(fd.numbering_confidence),
        numbering={
            "method": fd.method,
            "missing_teeth": sorted(missing),
            "dentition": dentition,
        },
        warnings=list(fd.warnings),
    )
