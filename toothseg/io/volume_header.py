"""What a CT volume file declares, read from its header alone (no voxel data is decoded).

:func:`peek_volume` is the cheap check the service runs on an upload before queueing it:
it names the format from the file name (``.nii``, ``.nii.gz``, ``.nrrd``, ``.zip`` of a
DICOM series), checks that the content is of that format, and reads the grid size from
the header (NIfTI ``dim`` with nibabel's header class, NRRD ``sizes`` with pynrrd's header
reader, a DICOM zip's slice size from its first image's header times its slice members),
so that a volume over ``max_voxels`` is refused before a worker unpacks it.  A zip is
checked from its directory with :func:`toothseg.io.volume.zip_member_infos` (member paths
that escape the folder, zip bombs).  The full read, with every other check, is
:func:`toothseg.io.volume.load_volume`.
"""

from __future__ import annotations

import gzip
import posixpath
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from toothseg.errors import ArchiveError, ToothSegError, UnsupportedFormatError, VolumeFormatError
from toothseg.io._common import _one_line
from toothseg.io.volume import MAX_UNPACKED_BYTES, MAX_VOXELS, _check_shape, zip_member_infos

#: file name ending -> (stored extension, format)
VOLUME_EXTENSIONS: dict[str, tuple[str, str]] = {
    ".nii.gz": ("nii.gz", "nifti"),
    ".nii": ("nii", "nifti"),
    ".nrrd": ("nrrd", "nrrd"),
    ".zip": ("zip", "dicom"),
}
#: largest NRRD header read (bytes)
MAX_NRRD_HEADER = 1 << 16
#: zip members tried for a DICOM image header before the upload is refused
MAX_DICOM_PROBES = 16


@dataclass(frozen=True)
class VolumeHeader:
    """The grid a volume file declares.

    Attributes
    ----------
    format : str
        ``"nifti"``, ``"nrrd"`` or ``"dicom"`` (a zip of one series).
    extension : str
        ``"nii"``, ``"nii.gz"``, ``"nrrd"`` or ``"zip"``: how the file must be named to be read.
    shape : (3,) int
        Voxels along i, j, k (a DICOM zip: columns, rows, slice members).
    """

    format: str
    extension: str
    shape: tuple[int, int, int]

    @property
    def n_voxels(self) -> int:
        """Voxels in the grid."""
        return self.shape[0] * self.shape[1] * self.shape[2]


def volume_extension(filename: str) -> tuple[str, str]:
    """(stored extension, format) of a volume file name.

    Raises
    ------
    UnsupportedFormatError
        The name ends in none of ``.nii``, ``.nii.gz``, ``.nrrd``, ``.zip``.
    """
    low = filename.lower()
    for end, found in VOLUME_EXTENSIONS.items():
        if low.endswith(end):
            return found
    raise UnsupportedFormatError(
        f"unsupported volume file {filename!r}; send a NIfTI (.nii, .nii.gz), an NRRD (.nrrd) "
        "or a zip of one DICOM series (.zip)"
    )


def peek_volume(path: str | Path, filename: str, max_voxels: int = MAX_VOXELS) -> VolumeHeader:
    """Format and grid size of the volume file ``path`` named ``filename``, from its header.

    Parameters
    ----------
    path : the file on disk (its own name does not matter).
    filename : the user's name of the file: it gives the format and every message names it.
    max_voxels : a larger grid is refused.

    Returns
    -------
    VolumeHeader

    Raises
    ------
    UnsupportedFormatError
        Unknown extension.
    VolumeFormatError
        The content is not of the extension's format, or its header is malformed or truncated,
        or it keeps its data in another file.
    ArchiveError
        A zip member escapes the folder, or the zip is a bomb.
    VolumeDimensionError, VolumeTooLargeError
        Not a 3-D grid; more than ``max_voxels`` voxels.
    """
    ext, fmt = volume_extension(filename)
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            head = fh.read(8)
        if fmt == "nifti":
            shape = _nifti_shape(p, filename, gz=ext == "nii.gz", head=head)
        elif fmt == "nrrd":
            shape = _nrrd_shape(p, filename, head)
        else:
            shape = _dicom_zip_shape(p, filename, head)
        return VolumeHeader(fmt, ext, _check_shape(shape, max_voxels, filename))
    except ToothSegError:
        raise
    except Exception as exc:  # the parsers' own errors on malformed headers: one line
        raise VolumeFormatError(
            f"{filename}: malformed {fmt} header ({type(exc).__name__}: {_one_line(exc)})"
        ) from None


def _nifti_shape(path: Path, name: str, gz: bool, head: bytes) -> tuple[int, ...]:
    import nibabel as nib

    if gz and head[:2] != b"\x1f\x8b":
        raise VolumeFormatError(f"{name}: not gzip-compressed, as a .nii.gz file must be")
    opener: Any = gzip.open if gz else open
    try:
        with opener(path, "rb") as fh:
            first = fh.read(4)
        size_le, size_be = int.from_bytes(first, "little"), int.from_bytes(first, "big")
        klass: Any = nib.Nifti2Header if 540 in (size_le, size_be) else nib.Nifti1Header
        if 348 not in (size_le, size_be) and 540 not in (size_le, size_be):
            raise VolumeFormatError(f"{name}: not a NIfTI file (no NIfTI-1 or NIfTI-2 header)")
        with opener(path, "rb") as fh:
            hdr = klass.from_fileobj(fh, check=True)
    except (OSError, EOFError, gzip.BadGzipFile) as exc:
        raise VolumeFormatError(f"{name}: not a readable NIfTI file ({_one_line(exc)})") from None
    except VolumeFormatError:
        raise
    except Exception as exc:  # nibabel's HeaderDataError and friends
        raise VolumeFormatError(f"{name}: malformed NIfTI header ({_one_line(exc)})") from None
    magic = bytes(hdr["magic"])[:3]
    if magic not in (b"n+1", b"n+2"):
        raise VolumeFormatError(
            f"{name}: a NIfTI header whose data lies in another file (magic {magic!r}); send "
            "one .nii or .nii.gz file"
        )
    shape = tuple(int(s) for s in hdr.get_data_shape())
    if not gz:
        n = 1
        for s in shape:
            n *= max(s, 0)
        need = int(hdr.get_data_offset()) + n * int(hdr.get_data_dtype().itemsize)
        have = path.stat().st_size
        if have < need:
            raise VolumeFormatError(
                f"{name}: truncated NIfTI file ({have} bytes; its header declares {need})"
            )
    return shape


def _nrrd_shape(path: Path, name: str, head: bytes) -> tuple[int, ...]:
    import nrrd

    if not head.startswith(b"NRRD000"):
        raise VolumeFormatError(f"{name}: not an NRRD file (no 'NRRD000x' magic line)")
    with open(path, "rb") as fh:
        blob = fh.read(MAX_NRRD_HEADER)
    end = blob.find(b"\n\n")
    if end < 0:
        end = blob.find(b"\r\n\r\n")
    if end < 0:
        raise VolumeFormatError(
            f"{name}: NRRD header without its blank end line in the first {MAX_NRRD_HEADER} bytes"
        )
    lines = blob[:end].decode("ascii", "replace").splitlines()
    try:
        header = nrrd.read_header(lines)
    except Exception as exc:  # pynrrd's NRRDError and parse errors
        raise VolumeFormatError(f"{name}: malformed NRRD header ({_one_line(exc)})") from None
    if "data file" in header or "datafile" in header:
        raise VolumeFormatError(
            f"{name}: an NRRD header that keeps its data in another file; send one .nrrd file "
            "with attached data"
        )
    return tuple(int(s) for s in header.get("sizes", []))


def _dicom_zip_shape(path: Path, name: str, head: bytes) -> tuple[int, ...]:
    import pydicom

    if head[:4] not in (b"PK\x03\x04", b"PK\x05\x06"):
        raise VolumeFormatError(f"{name}: not a zip archive")
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as exc:
        raise ArchiveError(f"{name}: not a readable zip archive ({_one_line(exc)})") from None
    with zf:
        infos = zip_member_infos(zf, name, MAX_UNPACKED_BYTES)
        members = [
            i
            for i in infos
            if not posixpath.basename(i.filename.replace("\\", "/")).startswith(".")
            and posixpath.basename(i.filename.replace("\\", "/")).upper() != "DICOMDIR"
        ]
        for info in members[:MAX_DICOM_PROBES]:
            try:
                with zf.open(info) as fh:
                    ds = pydicom.dcmread(fh, stop_before_pixels=True)
                rows, cols = int(ds.Rows), int(ds.Columns)
            except Exception:  # not a DICOM image: try the next member
                continue
            return cols, rows, len(members)
    raise VolumeFormatError(
        f"{name}: no DICOM image slice among the first {MAX_DICOM_PROBES} members of the zip"
    )
