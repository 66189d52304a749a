"""Exception hierarchy of :mod:`toothseg`.

Every error the library raises on bad input derives from :class:`ToothSegError`
and from :class:`ValueError`, so callers may catch either.  The CLI prints
``str(exc)`` as one line; the HTTP service maps each class to a problem type.
"""

from __future__ import annotations


class ToothSegError(ValueError):
    """Base class of every input error raised by toothseg."""

    #: short machine-readable code, used as the RFC 9457 problem ``type`` suffix
    code = "toothseg-error"


class MeshFormatError(ToothSegError):
    """The file cannot be parsed: empty, truncated, wrong magic bytes, unknown format."""

    code = "mesh-format"


class UnsupportedFormatError(MeshFormatError):
    """The file extension / content type is not one of STL, PLY, OBJ, OFF, GLB."""

    code = "unsupported-format"


class InvalidMeshError(ToothSegError):
    """The mesh parses but its arrays are invalid (NaN, out-of-range indices, no faces)."""

    code = "invalid-mesh"


class MeshTooLargeError(ToothSegError):
    """The mesh has more faces than the configured limit."""

    code = "mesh-too-large"


class NotAJawError(ToothSegError):
    """The surface is not an open, disk-like intraoral scan of one jaw."""

    code = "not-a-jaw"


class UnitMismatchError(ToothSegError):
    """The scan is not in millimetres (e.g. metres or inches)."""

    code = "unit-mismatch"


class ModelError(ToothSegError):
    """The ONNX model is missing, corrupt, foreign or fails its checksum."""

    code = "model-error"


class DatasetError(ToothSegError):
    """A training folder is malformed (missing/mismatched labels, bad FDI codes)."""

    code = "dataset-error"


class ClickError(ToothSegError):
    """The clicks of an interactive partition are unusable (off the mesh, too far apart, ...)."""

    code = "invalid-clicks"


class PartitionError(ToothSegError):
    """The interactive partition found no closed tooth boundary for these clicks."""

    code = "partition-failed"
