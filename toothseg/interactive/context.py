"""Pre-computation for the interactive partition (paper 001, "pre-partition time").

:func:`prepare_partition` repairs the scan into a manifold working mesh and finds
what every click pair needs: vertex normals, the occlusal plane and the model
height ``H`` (§4.2), the cusp / incisal-edge feature candidates, the arch centre
(which side is lingual) and, when a model is available, the automatic labels
(for the suggested FDI number and for merging corrected labellings).

The context serialises to one compressed ``.npz`` blob (:meth:`PartitionContext.to_bytes`)
so any process that can read it answers clicks; the Laplacian, the KD-tree and the
incidence are rebuilt from it on first use (or by :meth:`PartitionContext.warm`) and
cached on the object.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from toothseg.errors import ToothSegError
from toothseg.types import Mesh

__all__ = ["PartitionContext", "prepare_partition", "FORMAT_VERSION"]

FORMAT_VERSION = 1

#: feature candidates: local height maxima over this radius (mm)
CUSP_RADIUS_MM = 1.5
#: ... no lower than this fraction of the model height below the occlusal plane
CUSP_DEPTH_FRACTION = 0.4


@dataclass
class PartitionContext:
    """Everything a click pair needs, computed once per mesh.

    Attributes
    ----------
    vertices : (k, 3) float64
        Working (repaired, manifold) mesh.
    faces : (l, 3) int64
    vertex_map : (k,) int64
        Input vertex id of each working vertex (-1 for hole-fill vertices).
    n_input_vertices : int
    normals : (k, 3) float64
        Unit outward vertex normals.
    occlusal : (3,) float64
        Unit normal of the occlusal plane, pointing from the gum to the cusps.
    z_top, z_base : float
        Heights (along ``occlusal``) of the occlusal plane and of the lowest point.
    arch_centre : (3,) float64
        A point inside the arch: the lingual side of a tooth faces it.
    features : (p,) int64
        Working vertex ids of cusp / incisal-edge candidates.
    median_edge : float
    crease : (k,) float64
        Mean curvature as the boundary cut sees it
        (:func:`toothseg.auto.refine.crease_curvature`), negative in creases.
    jaw : str
        ``"upper"``, ``"lower"`` or ``"unknown"``.
    repairs : list of dict
    auto_labels_input : (n,) int32 or None
        The automatic FDI labels of the INPUT vertices, as given, when a model was
        run (vertices the repair dropped keep theirs); :attr:`auto_labels` derives the
        working vertices' from them.
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_map: np.ndarray
    n_input_vertices: int
    normals: np.ndarray
    occlusal: np.ndarray
    z_top: float
    z_base: float
    arch_centre: np.ndarray
    features: np.ndarray
    median_edge: float
    crease: np.ndarray
    jaw: str = "unknown"
    repairs: list[dict[str, Any]] = field(default_factory=list)
    auto_labels_input: np.ndarray | None = None
    _cache: dict[Any, Any] = field(default_factory=dict, repr=False, compare=False)

    # ------------------------------------------------------------------ derived
    def input_auto_labels(self) -> np.ndarray | None:
        """(n,) int32 automatic labels per input vertex, or None without a model run."""
        return self.auto_labels_input

    @property
    def auto_labels(self) -> np.ndarray | None:
        """(k,) int32 automatic label per working vertex (hole-fill vertices 0), or None."""
        if self.auto_labels_input is None:
            return None
        if "auto_w" not in self._cache:
            vm = self.vertex_map
            self._cache["auto_w"] = np.where(
                vm >= 0, self.auto_labels_input[np.clip(vm, 0, None)], 0
            ).astype(np.int32)
        return self._cache["auto_w"]  # type: ignore[no-any-return]

    def border(self) -> np.ndarray:
        """(k,) bool: working vertices on the scan's open border (cached)."""
        if "border" not in self._cache:
            self._cache["border"] = self.topology().boundary_vertices(len(self.vertices))
        return self._cache["border"]  # type: ignore[no-any-return]

    @property
    def height(self) -> float:
        """Model height ``H``: occlusal plane to the lowest point (mm)."""
        return float(self.z_top - self.z_base)

    def heights(self) -> np.ndarray:
        """(k,) float64 height of every working vertex along ``occlusal``."""
        if "h" not in self._cache:
            self._cache["h"] = self.vertices @ self.occlusal
        return self._cache["h"]  # type: ignore[no-any-return]

    def topology(self) -> Any:
        if "topo" not in self._cache:
            from toothseg.geometry.topology import edge_topology

            self._cache["topo"] = edge_topology(self.faces, len(self.vertices))
        return self._cache["topo"]

    def laplacian(self, f_s: float, f_l: float, lam: float) -> sp.csr_matrix:
        """The damped Laplacian of Eq. 5 for these parameters (cached)."""
        key = ("L", float(f_s), float(f_l), float(lam))
        if key not in self._cache:
            from toothseg.interactive.field import damped_laplacian

            self._cache[key] = damped_laplacian(
                self.vertices,
                self.faces,
                f_s=f_s,
                f_l=f_l,
                lam=lam,
                topology=self.topology(),
                normals=self.normals,
            )
        return self._cache[key][0]

    def kdtree(self) -> Any:
        if "kd" not in self._cache:
            from scipy.spatial import cKDTree

            self._cache["kd"] = cKDTree(self.vertices)
        return self._cache["kd"]

    def vertex_faces(self) -> sp.csr_matrix:
        """(k, l) incidence: row ``i`` holds the faces around vertex ``i``."""
        if "vf" not in self._cache:
            f = self.faces
            rows = f.ravel()
            cols = np.repeat(np.arange(len(f)), 3)
            self._cache["vf"] = sp.csr_matrix(
                (np.ones(len(rows), np.int8), (rows, cols)), shape=(len(self.vertices), len(f))
            )
        return self._cache["vf"]

    def warm(self, f_s: float, f_l: float, lam: float) -> None:
        """Build every cached structure now (so the first click is as fast as the rest)."""
        self.heights()
        self.laplacian(f_s, f_l, lam)
        self.kdtree()
        self.vertex_faces()
        self.border()

    # ------------------------------------------------------------------ (de)serialisation
    def to_bytes(self) -> bytes:
        """One compressed ``.npz`` blob (format :data:`FORMAT_VERSION`)."""
        meta = {
            "format": FORMAT_VERSION,
            "n_input_vertices": int(self.n_input_vertices),
            "z_top": float(self.z_top),
            "z_base": float(self.z_base),
            "median_edge": float(self.median_edge),
            "jaw": self.jaw,
            "repairs": self.repairs,
        }
        arrays = {
            "vertices": self.vertices,
            "faces": self.faces.astype(np.int32),
            "vertex_map": self.vertex_map.astype(np.int32),
            "normals": self.normals.astype(np.float32),
            "occlusal": self.occlusal,
            "arch_centre": self.arch_centre,
            "features": self.features.astype(np.int32),
            "crease": self.crease.astype(np.float32),
            "meta": np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8),
        }
        if self.auto_labels_input is not None:
            arrays["auto_labels_input"] = self.auto_labels_input.astype(np.int16)
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)  # type: ignore[arg-type]
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> PartitionContext:
        """Inverse of :meth:`to_bytes`.

        Raises
        ------
        ToothSegError
            The blob is not a partition context of this format.
        """
        try:
            z = np.load(io.BytesIO(data), allow_pickle=False)
            meta = json.loads(bytes(z["meta"]).decode())
        except Exception as exc:
            raise ToothSegError(f"not a partition context ({type(exc).__name__}: {exc})") from None
        if meta.get("format") != FORMAT_VERSION:
            raise ToothSegError(
                f"partition context format {meta.get('format')!r}, this version reads "
                f"{FORMAT_VERSION}"
            )
        return cls(
            vertices=np.asarray(z["vertices"], np.float64),
            faces=np.asarray(z["faces"], np.int64),
            vertex_map=np.asarray(z["vertex_map"], np.int64),
            n_input_vertices=int(meta["n_input_vertices"]),
            normals=np.asarray(z["normals"], np.float64),
            occlusal=np.asarray(z["occlusal"], np.float64),
            z_top=float(meta["z_top"]),
            z_base=float(meta["z_base"]),
            arch_centre=np.asarray(z["arch_centre"], np.float64),
            features=np.asarray(z["features"], np.int64),
            median_edge=float(meta["median_edge"]),
            crease=np.asarray(z["crease"], np.float64),
            jaw=str(meta.get("jaw", "unknown")),
            repairs=list(meta.get("repairs", [])),
            auto_labels_input=(
                np.asarray(z["auto_labels_input"], np.int32)
                if "auto_labels_input" in z.files
                else None
            ),
        )


def _ring_max(adj: sp.csr_matrix, h: np.ndarray, rings: int) -> np.ndarray:
    """(k,) max of ``h`` over each vertex's ``rings``-ring (including itself)."""
    out = h.copy()
    indptr, indices = adj.indptr, adj.indices
    has = np.diff(indptr) > 0
    starts = indptr[:-1][has]
    for _ in range(rings):
        vals = out[indices]
        m = np.maximum.reduceat(vals, starts) if len(starts) else np.zeros(0)
        nxt = out.copy()
        nxt[has] = np.maximum(out[has], m)
        out = nxt
    return out


def cusp_features(
    vertices: np.ndarray,
    adj: sp.csr_matrix,
    heights: np.ndarray,
    median_edge: float,
    z_top: float,
    height: float,
) -> np.ndarray:
    """Working vertex ids of local height maxima near the occlusal plane (cusp tips, incisal edges).

    Parameters
    ----------
    vertices : (k, 3) float64
    adj : (k, k) csr_matrix, bool
    heights : (k,) float64
    median_edge, z_top, height : float

    Returns
    -------
    (p,) int64
    """
    rings = int(np.clip(np.ceil(CUSP_RADIUS_MM / max(median_edge, 1e-6)), 1, 12))
    hm = _ring_max(adj, heights, rings)
    deg = np.diff(adj.indptr)
    ok = (heights >= hm) & (deg > 0) & (heights >= z_top - CUSP_DEPTH_FRACTION * height)
    return np.flatnonzero(ok).astype(np.int64)


def prepare_partition(
    source: Mesh | str | Path | bytes,
    *,
    file_type: str | None = None,
    auto_labels: np.ndarray | None = None,
    jaw: str | None = None,
    max_faces: int | None = None,
) -> PartitionContext:
    """Repair a scan and pre-compute what the click pairs need.

    Parameters
    ----------
    source : Mesh, path or bytes
    file_type : str, optional
        Format when ``source`` is bytes.
    auto_labels : (n,) int, optional
        Automatic FDI labels of the INPUT vertices (e.g. ``Segmentation.labels``).
    jaw : str, optional
    max_faces : int, optional
        Refuse larger meshes (:class:`~toothseg.errors.MeshTooLargeError`).

    Returns
    -------
    PartitionContext

    Raises
    ------
    ToothSegError
        Unreadable or invalid scan (the same checks as the automatic pipeline).
    """
    from toothseg.auto.trim import occlusal_axis
    from toothseg.geometry.curvature import crease_curvature, mean_curvature
    from toothseg.geometry.repair import repair_edges as input_edges
    from toothseg.geometry.repair import repair_topology
    from toothseg.geometry.topology import edge_topology, vertex_normals
    from toothseg.geometry.validate import validate_scan

    if isinstance(source, Mesh):
        mesh = source
    else:
        from toothseg.io.mesh_io import load_mesh

        kw: dict[str, Any] = {"file_type": file_type}
        if max_faces is not None:
            kw["max_faces"] = max_faces
        mesh = load_mesh(source, **kw)
    edges = input_edges(mesh)
    validate_scan(mesh, edges=edges)
    work = repair_topology(mesh, edges=edges)
    v, f = work.vertices, work.faces
    topo = edge_topology(f, len(v))
    normals = vertex_normals(v, f)
    z = occlusal_axis(v, f, boundary_mask=topo.boundary_vertices(len(v)))
    h = v @ z
    el = np.linalg.norm(v[topo.edges[:, 0]] - v[topo.edges[:, 1]], axis=1)
    median_edge = float(np.median(el)) if len(el) else 1.0
    z_top = float(np.percentile(h, 99.5))
    z_base = float(h.min())
    height = max(z_top - z_base, 1e-6)
    n = len(v)
    a = sp.csr_matrix(
        (np.ones(len(topo.edges), bool), (topo.edges[:, 0], topo.edges[:, 1])), shape=(n, n)
    )
    adj = (a + a.T).tocsr()
    feats = cusp_features(v, adj, h, median_edge, z_top, height)
    crease = crease_curvature(v, f, mean_curvature(v, f, topology=topo), edges=topo.edges)
    crown = h >= z_top - 0.4 * height
    centre = v[crown].mean(axis=0) if crown.any() else v.mean(axis=0)
    if auto_labels is not None and np.shape(auto_labels) != (mesh.n_vertices,):
        raise ValueError(
            f"auto_labels must have shape ({mesh.n_vertices},), got {np.shape(auto_labels)}"
        )
    ctx = PartitionContext(
        vertices=v,
        faces=f,
        vertex_map=work.vertex_map.astype(np.int64),
        n_input_vertices=mesh.n_vertices,
        normals=normals,
        occlusal=z,
        z_top=z_top,
        z_base=z_base,
        arch_centre=centre,
        features=feats,
        median_edge=median_edge,
        crease=crease,
        jaw=jaw or "unknown",
        repairs=[r.to_dict() for r in work.repairs],
        auto_labels_input=None if auto_labels is None else np.asarray(auto_labels, np.int32),
    )
    ctx._cache["topo"] = topo
    ctx._cache["h"] = h
    return ctx
