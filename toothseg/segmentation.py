"""The result of :func:`toothseg.segment`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from toothseg.types import Mesh


@dataclass
class Segmentation:
    """Per-vertex and per-face FDI labels of one scan, in the input's order.

    Attributes
    ----------
    mesh : Mesh
        The input mesh, unchanged.
    jaw : str
        ``"upper"`` or ``"lower"``.
    labels : (n,) int32
        FDI number per vertex (11–48), 0 for gum.
    instances : (n,) int32
        0 for gum, 1..k for the teeth (ordered by FDI number).
    face_labels : (m,) int32
        FDI number per face (majority of its vertices, tooth wins ties).
    repairs : list of dict
    timings_ms : dict of str to float
    model : dict
        ``{"name": ..., "sha256": ...}``.
    parameterization : dict
        How the harmonic map was made: sparse solver, weights, how the arch ends
        were found, flipped triangles, size of the working disk.
    scale : dict
        The physical scales used (:class:`toothseg.auto.proxy.ScaleInfo`): the input's
        median edge, whether the image came from a proxy and at what edge length, and
        the radius of the curvature of the full-resolution cut, all in mm.
    """

    mesh: Mesh
    jaw: str
    labels: np.ndarray
    instances: np.ndarray
    face_labels: np.ndarray
    repairs: list[dict[str, Any]] = field(default_factory=list)
    timings_ms: dict[str, float] = field(default_factory=dict)
    model: dict[str, str] = field(default_factory=dict)
    version: str = ""
    parameterization: dict[str, Any] = field(default_factory=dict)
    scale: dict[str, Any] = field(default_factory=dict)

    def teeth(self) -> list[dict[str, Any]]:
        """Summary per tooth: FDI, vertex count, area, centroid, bounding box."""
        from toothseg.export import teeth_summary

        return teeth_summary(self)

    def to_dict(self) -> dict[str, Any]:
        """The Teeth3DS-compatible JSON document (see :mod:`toothseg.export`)."""
        from toothseg.export import to_json_dict

        return to_json_dict(self)
