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
    fdi_confidence : dict of int to float
        Per FDI code in the result: probability (0-1) that the tooth has this number,
        the marginal over all order-preserving numberings of the scan
        (:mod:`toothseg.auto.fdi_model`, calibrated on held-out patients).
    fdi_runner_up : dict of int to int
        Per FDI code: the next most probable number (0 = "not a tooth" / none).
    numbering_confidence : float
        Probability (0-1) that the whole numbering of the scan is right (NaN when the
        width DP numbered it).
    numbering : dict
        ``{"method", "missing_teeth", "dentition"}``: how the numbers were assigned and
        the client hints used.
    warnings : list of str
        Hints the scan contradicts (they were honoured nevertheless).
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
    fdi_confidence: dict[int, float] = field(default_factory=dict)
    fdi_runner_up: dict[int, int] = field(default_factory=dict)
    numbering_confidence: float = float("nan")
    numbering: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def teeth(self) -> list[dict[str, Any]]:
        """Summary per tooth: FDI, vertex count, area, centroid, bounding box."""
        from toothseg.export import teeth_summary

        return teeth_summary(self)

    def to_dict(self) -> dict[str, Any]:
        """The Teeth3DS-compatible JSON document (see :mod:`toothseg.export`)."""
        from toothseg.export import to_json_dict

        return to_json_dict(self)
