"""Exception hierarchy of :mod:`toothseg`.

A :class:`ToothSegError` means bad *user input* (a file, a scan, clicks, labels, a model
the user pointed at): it derives from :class:`ValueError` too, so callers may catch
either.  Each class carries its ``code`` (the RFC 9457 problem ``type`` suffix) and its
``http_status``; that is the one mapping: the CLI prints ``str(exc)`` as one line, and the
API and the worker answer / record :func:`toothseg_jobs.problems.problem_of_error`.

A caller's mistake -- a wrong argument, an array of the wrong shape from our own code --
raises a plain :class:`ValueError` or :class:`TypeError`, which the server reports as a
500 internal error.
"""

from __future__ import annotations


class ToothSegError(ValueError):
    """Base class of every input error raised by toothseg."""

    #: short machine-readable code, used as the RFC 9457 problem ``type`` suffix
    code = "toothseg-error"
    #: HTTP status of the problem document (422: the request was understood but unusable)
    http_status = 422


class MeshFormatError(ToothSegError):
    """The file cannot be parsed: empty, truncated, wrong magic bytes, unknown format."""

    code = "mesh-format"


class UnsupportedFormatError(MeshFormatError):
    """The file extension / content type is not one of STL, PLY, OBJ, OFF, GLB."""

    code = "unsupported-format"
    http_status = 415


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
    http_status = 500  # the server's model, not the request, is at fault


class DatasetError(ToothSegError):
    """A training folder is malformed (missing/mismatched labels, bad FDI codes)."""

    code = "dataset-error"


class ClickError(ToothSegError):
    """The clicks of an interactive partition are unusable (off the mesh, too far apart, ...)."""

    code = "invalid-clicks"


class PartitionError(ToothSegError):
    """The interactive partition found no closed tooth boundary for these clicks."""

    code = "partition-failed"


class VolumeFormatError(ToothSegError):
    """A CT volume cannot be read: unknown format, corrupt file, no image data."""

    code = "volume-format"


class VolumeSeriesError(VolumeFormatError):
    """The DICOM slices belong to more than one series or differ in size or orientation."""

    code = "volume-mixed-series"


class VolumeSlicesError(VolumeFormatError):
    """The DICOM slices are missing, duplicated or unevenly spaced."""

    code = "volume-slices"


class VolumeDimensionError(VolumeFormatError):
    """The image is not a 3-D volume (a 2-D image, a single slice, a 4-D series)."""

    code = "volume-not-3d"


class ArchiveError(VolumeFormatError):
    """A zip upload is unsafe: too large when unpacked (zip bomb) or a member escapes the folder."""

    code = "unsafe-archive"


class VolumeTooLargeError(ToothSegError):
    """The volume has more voxels than the configured limit."""

    code = "volume-too-large"


class NoTeethError(ToothSegError):
    """The volume holds no tooth-dense material (nothing near dentin or enamel in HU)."""

    code = "no-teeth"


class HintError(ToothSegError):
    """A numbering hint is malformed (an unknown FDI code or ``dentition``)."""

    code = "invalid-hint"


class RegistrationError(ToothSegError):
    """The CT teeth and the optical scan do not match (other patient, other jaw, no overlap)."""

    code = "registration-failed"


def error_classes() -> list[type[ToothSegError]]:
    """Every :class:`ToothSegError` class, the base first."""
    out: list[type[ToothSegError]] = [ToothSegError]
    for cls in out:
        out.extend(c for c in cls.__subclasses__() if c not in out)
    return out
