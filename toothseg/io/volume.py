"""Read CT / CBCT volumes into one frame: HU values, world coordinates in RAS+ millimetres.

Readers are the libraries' own: nibabel (NIfTI), pynrrd (NRRD), pydicom (DICOM series in a
folder or a zip). Every reader returns a :class:`Volume` whose ``affine`` maps a voxel index
``(i, j, k)`` to RAS+ millimetres, the frame nibabel gives a NIfTI file; DICOM and NRRD in
LPS are converted with ``diag(-1, -1, 1)``.

Writers (:func:`write_nifti`, :func:`write_dicom_series`) exist for the phantoms and tests.
"""

from __future__ import annotations

import io
import posixpath
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from toothseg.errors import (
    ArchiveError,
    ToothSegError,
    VolumeDimensionError,
    VolumeFormatError,
    VolumeSeriesError,
    VolumeSlicesError,
    VolumeTooLargeError,
)
from toothseg.io._common import _one_line

if TYPE_CHECKING:
    from pydicom.dataset import FileDataset

#: default limit on the voxel count (a 600x600x500 CBCT at full field of view)
MAX_VOXELS = 180_000_000
#: a zip upload may unpack to at most this many bytes ...
MAX_UNPACKED_BYTES = 4 * 1024**3
#: ... and no member may be compressed more than this ratio (DICOM compresses ~2-10x)
MAX_COMPRESSION_RATIO = 200.0
MAX_MEMBERS = 5000
LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])


@dataclass
class Volume:
    """A scalar CT volume in HU with its voxel-to-world transform.

    Attributes
    ----------
    data : (I, J, K) float32
        Hounsfield units (rescale slope and intercept applied).
    affine : (4, 4) float64
        Voxel index ``(i, j, k, 1)`` to RAS+ millimetres.
    source : str
        ``"nifti"``, ``"nrrd"``, ``"dicom"`` or ``"array"``.
    """

    data: np.ndarray
    affine: np.ndarray
    source: str = "array"

    @property
    def spacing(self) -> np.ndarray:
        """(3,) float64 voxel size in mm along i, j, k."""
        result: np.ndarray = np.linalg.norm(self.affine[:3, :3], axis=0)
        return result

    @property
    def shape(self) -> tuple[int, int, int]:
        s = self.data.shape
        return (int(s[0]), int(s[1]), int(s[2]))

    def world(self, ijk: np.ndarray) -> np.ndarray:
        """Map ``(n, 3)`` voxel coordinates (float, index units) to ``(n, 3)`` RAS mm."""
        ijk = np.asarray(ijk, np.float64)
        result: np.ndarray = ijk @ self.affine[:3, :3].T + self.affine[:3, 3]
        return result

    def index(self, xyz: np.ndarray) -> np.ndarray:
        """Map ``(n, 3)`` RAS mm to ``(n, 3)`` float voxel coordinates."""
        inv = np.linalg.inv(self.affine)
        return np.asarray(xyz, np.float64) @ inv[:3, :3].T + inv[:3, 3]


def _check_shape(shape: Sequence[int], max_voxels: int, what: str) -> tuple[int, int, int]:
    dims = [int(s) for s in shape]
    while len(dims) > 3 and dims[-1] == 1:
        dims.pop()
    if len(dims) < 3 or min(dims) <= 1:
        raise VolumeDimensionError(
            f"{what}: a {len(dims)}-D image of shape {tuple(dims)}, not a 3-D volume"
        )
    if len(dims) > 3:
        raise VolumeDimensionError(
            f"{what}: a {len(dims)}-D image of shape {tuple(dims)}, not a 3-D volume"
        )
    n = dims[0] * dims[1] * dims[2]
    if n > max_voxels:
        raise VolumeTooLargeError(
            f"{what}: {n} voxels {tuple(dims)} exceed the limit of {max_voxels}"
        )
    return dims[0], dims[1], dims[2]


def _check_affine(affine: np.ndarray, what: str) -> np.ndarray:
    affine = np.asarray(affine, np.float64)
    if affine.shape != (4, 4) or not np.all(np.isfinite(affine)):
        raise VolumeFormatError(f"{what}: invalid voxel-to-world transform")
    sp = np.linalg.norm(affine[:3, :3], axis=0)
    if np.any(sp <= 1e-6) or abs(np.linalg.det(affine[:3, :3])) < 1e-12:
        raise VolumeFormatError(f"{what}: voxel spacing {sp.round(4).tolist()} is degenerate")
    if np.any(sp > 10.0) or np.any(sp < 0.01):
        raise VolumeFormatError(
            f"{what}: voxel spacing {sp.round(4).tolist()} mm is not that of a CT"
        )
    return affine


def _finish(data: np.ndarray, affine: np.ndarray, source: str, what: str) -> Volume:
    if not np.all(np.isfinite(data)):
        raise VolumeFormatError(f"{what}: the volume holds NaN or infinite values")
    return Volume(np.ascontiguousarray(data, np.float32), _check_affine(affine, what), source)


# --------------------------------------------------------------------------- NIfTI
def read_nifti(path: str | Path, max_voxels: int = MAX_VOXELS) -> Volume:
    """Read a ``.nii`` / ``.nii.gz`` file with nibabel; ``scl_slope``/``scl_inter`` applied.

    Returns
    -------
    Volume
        ``affine`` is nibabel's (RAS+ mm by the NIfTI standard).
    """
    import nibabel as nib

    what = str(path)
    img: Any
    try:
        img = nib.load(str(path))
    except Exception as exc:  # nibabel raises many types on corrupt files
        raise VolumeFormatError(f"{what}: not a readable NIfTI file ({_one_line(exc)})") from None
    _check_shape(img.shape, max_voxels, what)
    try:
        data = np.asarray(img.dataobj, dtype=np.float32)  # applies scl_slope / scl_inter
    except Exception as exc:
        raise VolumeFormatError(f"{what}: cannot read the image data ({_one_line(exc)})") from None
    data = data.reshape(data.shape[:3])
    return _finish(data, img.affine, "nifti", what)


def write_nifti(volume: Volume, path: str | Path) -> None:
    """Write ``volume`` as NIfTI-1 (float32 HU unless the values fit int16 exactly)."""
    import nibabel as nib

    data = volume.data
    if np.all(data == np.round(data)) and data.min() >= -32768 and data.max() <= 32767:
        arr: np.ndarray = data.astype(np.int16)
    else:
        arr = data.astype(np.float32)
    img = nib.Nifti1Image(arr, volume.affine)
    img.header.set_xyzt_units("mm")
    nib.save(img, str(path))


# --------------------------------------------------------------------------- NRRD
_NRRD_SPACES = {
    "left-posterior-superior": LPS_TO_RAS,
    "lps": LPS_TO_RAS,
    "right-anterior-superior": np.eye(4),
    "ras": np.eye(4),
}


def _nrrd_detached_ok(path: Path, header: dict[str, Any], what: str) -> None:
    """A detached header may only point at a data file in its own folder (never ``/etc/...``)."""
    name = header.get("data file", header.get("datafile"))
    if name is None:
        return
    first = str(name).split()[0] if str(name).strip() else ""
    if first.upper() == "LIST" or "%" in first:
        raise VolumeFormatError(f"{what}: NRRD data file lists are not supported")
    folder = path.resolve().parent
    target = (folder / first).resolve()
    if not first or Path(first).is_absolute() or not target.is_relative_to(folder):
        raise VolumeFormatError(f"{what}: NRRD data file {first!r} is outside the header's folder")


def _nrrd_inflated_ok(path: Path, header: dict[str, Any], what: str) -> None:
    """Refuse gzip / bzip2 data that inflates past the size the header declares (a bomb), by
    inflating it once in bounded pieces before pynrrd inflates it whole.
    """
    import bz2
    import zlib

    import nrrd

    enc = str(header.get("encoding", "raw")).lower()
    if enc not in ("gzip", "gz", "bzip2", "bz2") or "data file" in header or "datafile" in header:
        return
    try:
        itemsize = nrrd.reader._determine_datatype(header).itemsize
    except Exception:  # an unknown type: pynrrd refuses it when reading
        itemsize = 8
    limit = int(np.prod([int(x) for x in header.get("sizes", [])], dtype=np.int64)) * itemsize
    limit += max(int(header.get("byte skip", header.get("byteskip", 0)) or 0), 0)
    d: Any = (
        zlib.decompressobj(zlib.MAX_WBITS | 16) if enc.startswith("g") else bz2.BZ2Decompressor()
    )
    total = 0
    with open(path, "rb") as fh:
        nrrd.read_header(fh)
        buf = fh.read(1 << 20)
        while buf:
            total += len(d.decompress(buf, limit + 1 - total))
            if total > limit:
                raise VolumeFormatError(
                    f"{what}: NRRD {enc} data inflates past the {limit} bytes its header "
                    "declares (a decompression bomb?)"
                )
            if d.eof:
                break
            if enc.startswith("g"):
                buf = d.unconsumed_tail or fh.read(1 << 20)
            else:
                buf = fh.read(1 << 20) if d.needs_input else b""


def read_nrrd(path: str | Path, max_voxels: int = MAX_VOXELS) -> Volume:
    """Read an NRRD file with pynrrd; ``space`` LPS or RAS (LPS is converted).

    A detached header's data file must lie in the header's folder, and compressed data may
    not inflate past the size the header declares.
    """
    import nrrd

    what = str(path)
    try:
        header = nrrd.read_header(str(path))
    except Exception as exc:
        raise VolumeFormatError(f"{what}: not a readable NRRD file ({_one_line(exc)})") from None
    try:
        _check_shape(header.get("sizes", []), max_voxels, what)
        space = str(header.get("space", "left-posterior-superior")).lower()
        if space not in _NRRD_SPACES:
            raise VolumeFormatError(f"{what}: NRRD space {space!r} is not LPS or RAS")
        dirs = header.get("space directions")
        if dirs is None:
            sp = np.asarray(header.get("spacings", [1.0, 1.0, 1.0]), np.float64)[:3]
            dirs = np.diag(sp)
        dirs = np.asarray(dirs, np.float64)
        if dirs.shape != (3, 3):
            raise VolumeDimensionError(
                f"{what}: NRRD space directions of shape {dirs.shape}, not 3x3"
            )
        origin = np.asarray(header.get("space origin", np.zeros(3)), np.float64)
        aff = np.eye(4)
        aff[:3, :3] = dirs.T  # pynrrd lists one direction vector per row (per axis)
        aff[:3, 3] = origin
        _nrrd_detached_ok(Path(path), header, what)
        _nrrd_inflated_ok(Path(path), header, what)
    except ToothSegError:
        raise
    except Exception as exc:  # malformed header fields: pynrrd hands them through as parsed
        raise VolumeFormatError(f"{what}: malformed NRRD header ({_one_line(exc)})") from None
    try:
        data, _ = nrrd.read(str(path))
    except Exception as exc:
        raise VolumeFormatError(f"{what}: cannot read the NRRD data ({_one_line(exc)})") from None
    data = np.asarray(data)
    if data.ndim != 3:
        raise VolumeDimensionError(f"{what}: a {data.ndim}-D image, not a 3-D volume")
    return _finish(data.astype(np.float32), _NRRD_SPACES[space] @ aff, "nrrd", what)


def write_nrrd(volume: Volume, path: str | Path) -> None:
    """Write ``volume`` as NRRD in LPS space (as 3D Slicer does)."""
    import nrrd

    aff = LPS_TO_RAS @ volume.affine
    header = {
        "space": "left-posterior-superior",
        "space directions": aff[:3, :3].T,
        "space origin": aff[:3, 3],
    }
    nrrd.write(str(path), volume.data.astype(np.float32), header)


# --------------------------------------------------------------------------- DICOM
def zip_member_infos(zf: zipfile.ZipFile, what: str, max_bytes: int) -> list[zipfile.ZipInfo]:
    """The file members of an open zip, checked from its directory alone (nothing unpacked).

    Refused (:class:`~toothseg.errors.ArchiveError`): more than :data:`MAX_MEMBERS` members, a
    member path that escapes the archive's folder (absolute, ``..``, a drive letter), more
    than ``max_bytes`` declared unpacked, a member compressed more than
    :data:`MAX_COMPRESSION_RATIO`:1 (a zip bomb).  The service checks an upload with this
    before queueing it; :func:`read_dicom_series` then also bounds what it really unpacks.
    """
    infos = [i for i in zf.infolist() if not i.is_dir()]
    if len(infos) > MAX_MEMBERS:
        raise ArchiveError(f"{what}: {len(infos)} members, more than {MAX_MEMBERS}")
    total = 0
    for info in infos:
        name = info.filename.replace("\\", "/")
        norm = posixpath.normpath(name)
        if name.startswith("/") or norm.startswith("..") or (len(name) > 1 and name[1] == ":"):
            raise ArchiveError(f"{what}: member {info.filename!r} escapes the archive's folder")
        total += info.file_size
        ratio = info.file_size / max(info.compress_size, 1)
        if total > max_bytes or ratio > MAX_COMPRESSION_RATIO:
            raise ArchiveError(
                f"{what}: unpacks to more than {max_bytes} bytes or member {info.filename!r} is "
                f"compressed {ratio:.0f}:1 (a zip bomb?)"
            )
    return infos


def _safe_zip_members(path: Path, max_bytes: int) -> list[tuple[str, bytes]]:
    """The members of a zip, refused when any would escape the folder or it unpacks too big."""
    try:
        return _zip_members(path, max_bytes)
    except ArchiveError:
        raise
    except Exception as exc:  # zipfile raises BadZipFile, zlib.error, EOFError, OSError, ...
        raise ArchiveError(
            f"{path}: not a readable zip archive ({type(exc).__name__}: {_one_line(exc)})"
        ) from None


def _zip_members(path: Path, max_bytes: int) -> list[tuple[str, bytes]]:
    zf = zipfile.ZipFile(path)
    out: list[tuple[str, bytes]] = []
    with zf:
        infos = zip_member_infos(zf, str(path), max_bytes)
        read = 0
        for info in infos:
            with zf.open(info) as fh:
                # read at most the declared size + 1: a lying header cannot make us unpack more
                blob = fh.read(info.file_size + 1)
            if len(blob) > info.file_size:
                raise ArchiveError(f"{path}: member {info.filename!r} is larger than it declares")
            read += len(blob)
            if read > max_bytes:
                raise ArchiveError(f"{path}: unpacks to more than {max_bytes} bytes (a zip bomb?)")
            out.append((info.filename, blob))
    return out


def _dicom_datasets(sources: list[tuple[str, bytes | Path]]) -> list[FileDataset]:
    import pydicom
    from pydicom.errors import InvalidDicomError

    slices: list[FileDataset] = []
    others: list[FileDataset] = []
    for name, src in sources:
        base = posixpath.basename(name.replace("\\", "/"))
        if base.startswith(".") or base.upper() == "DICOMDIR":
            continue
        try:
            fh = io.BytesIO(src) if isinstance(src, bytes) else str(src)
            ds = pydicom.dcmread(fh, force=False)
        except InvalidDicomError:  # no DICM preamble: not a DICOM file, e.g. a README
            continue
        except Exception as exc:  # a DICOM file that pydicom cannot parse: never drop a slice
            raise VolumeFormatError(
                f"{name}: malformed DICOM file ({type(exc).__name__}: {_one_line(exc)})"
            ) from None
        ds._toothseg_name = name
        (slices if "PixelData" in ds else others).append(ds)
    # a DICOM object without pixels (a report, a DICOMDIR) may sit beside the series, but
    # not one of the series' own image slices: a damaged slice is refused, never dropped
    series = {str(ds.get("SeriesInstanceUID", "")) for ds in slices}
    for ds in others:
        if str(ds.get("SeriesInstanceUID", "")) in series or "ImagePositionPatient" in ds:
            raise VolumeFormatError(
                f"{ds._toothseg_name}: an image slice of the series without readable pixel "
                "data (a damaged file?)"
            )
    return slices


def read_dicom_series(
    path: str | Path, max_voxels: int = MAX_VOXELS, max_unpacked_bytes: int = MAX_UNPACKED_BYTES
) -> Volume:
    """Read one DICOM series from a folder or a zip with pydicom.

    Checks: one SeriesInstanceUID, the same rows, columns, pixel spacing and orientation on
    every slice, at least two slices, evenly spaced (no gaps, no duplicates). HU are
    ``pixel * RescaleSlope + RescaleIntercept`` per slice. The LPS patient frame of DICOM is
    converted to RAS+.

    Returns
    -------
    Volume
        ``data[i, j, k]``: i along a row (column index), j down the columns (row index),
        k along the slice normal, sorted by position.
    """
    p = Path(path)
    what = str(path)
    sources: list[tuple[str, bytes | Path]]
    if p.is_dir():
        sources = [(str(f.relative_to(p)), f) for f in sorted(p.rglob("*")) if f.is_file()]
    elif zipfile.is_zipfile(p):
        sources = list(_safe_zip_members(p, max_unpacked_bytes))
    else:
        sources = [(p.name, p)]
    try:
        return _dicom_volume(_dicom_datasets(sources), what, max_voxels)
    except ToothSegError:
        raise
    except Exception as exc:  # pydicom parses elements lazily: a corrupt one raises on access
        raise VolumeFormatError(
            f"{what}: malformed DICOM element ({type(exc).__name__}: {_one_line(exc)})"
        ) from None


def _dicom_volume(slices: list[FileDataset], what: str, max_voxels: int) -> Volume:
    """Stack the slices of one series (checked: one series, one size, even spacing)."""
    if not slices:
        raise VolumeFormatError(f"{what}: no DICOM image slices found")
    series = {str(getattr(ds, "SeriesInstanceUID", "")) for ds in slices}
    if len(series) > 1:
        raise VolumeSeriesError(
            f"{what}: slices of {len(series)} different series; give one series"
        )
    if len(slices) == 1:
        frames = int(getattr(slices[0], "NumberOfFrames", 1) or 1)
        if frames <= 1:
            raise VolumeDimensionError(f"{what}: a single 2-D slice, not a 3-D volume")
        raise VolumeFormatError(
            f"{what}: multi-frame DICOM is not supported; give a series of slices"
        )
    sizes = {(int(ds.Rows), int(ds.Columns)) for ds in slices}
    if len(sizes) > 1:
        raise VolumeSeriesError(f"{what}: slices of different sizes {sorted(sizes)}")
    try:
        orients = np.array([[float(x) for x in ds.ImageOrientationPatient] for ds in slices])
        positions = np.array([[float(x) for x in ds.ImagePositionPatient] for ds in slices])
        pix = np.array([[float(x) for x in ds.PixelSpacing] for ds in slices])
    except (AttributeError, TypeError, ValueError):
        raise VolumeFormatError(
            f"{what}: slices lack ImageOrientationPatient, ImagePositionPatient or PixelSpacing"
        ) from None
    if np.abs(orients - orients[0]).max() > 1e-4 or np.abs(pix - pix[0]).max() > 1e-4:
        raise VolumeSeriesError(f"{what}: slices differ in orientation or pixel spacing")
    rows, cols = sizes.pop()
    _check_shape((cols, rows, len(slices)), max_voxels, what)
    row_dir = orients[0, :3] / np.linalg.norm(orients[0, :3])
    col_dir = orients[0, 3:] / np.linalg.norm(orients[0, 3:])
    normal = np.cross(row_dir, col_dir)
    depth = positions @ normal
    order = np.argsort(depth, kind="stable")
    depth = depth[order]
    steps = np.diff(depth)
    if np.any(steps < 1e-3):
        raise VolumeSlicesError(
            f"{what}: two slices at the same position (duplicates or mixed series)"
        )
    step = float(np.median(steps))
    if np.any(np.abs(steps - step) > max(0.05 * step, 0.01)):
        worst = int(np.argmax(np.abs(steps - step)))
        kind = "missing" if steps[worst] > 1.5 * step else "unevenly spaced"
        raise VolumeSlicesError(
            f"{what}: {kind} slices: gap of {steps[worst]:.3f} mm after slice "
            f"{worst + 1} where the series steps {step:.3f} mm"
        )
    off_axis = positions[order] - positions[order[0]] - np.outer(depth - depth[0], normal)
    if np.abs(off_axis).max() > max(0.05 * step, 0.01):
        raise VolumeSlicesError(f"{what}: slice positions do not lie along the slice normal")
    data = np.empty((cols, rows, len(slices)), np.float32)
    for k, idx in enumerate(order):
        ds = slices[idx]
        try:
            arr = ds.pixel_array
        except Exception as exc:
            raise VolumeFormatError(
                f"{what}: cannot decode the pixels of {ds._toothseg_name} ({_one_line(exc)})"
            ) from None
        if arr.ndim != 2:
            raise VolumeFormatError(f"{what}: slice {ds._toothseg_name} is not one 2-D frame")
        slope = float(getattr(ds, "RescaleSlope", 1.0) or 1.0)
        inter = float(getattr(ds, "RescaleIntercept", 0.0) or 0.0)
        data[:, :, k] = arr.T.astype(np.float32) * slope + inter
    lps = np.eye(4)
    lps[:3, 0] = row_dir * pix[0, 1]  # PixelSpacing = (between rows, between columns)
    lps[:3, 1] = col_dir * pix[0, 0]
    lps[:3, 2] = normal * step
    lps[:3, 3] = positions[order[0]]
    return _finish(data, LPS_TO_RAS @ lps, "dicom", what)


def write_dicom_series(
    volume: Volume,
    folder: str | Path,
    series_uid: str | None = None,
    slope: float = 1.0,
    intercept: float = -1024.0,
    order: Sequence[int] | None = None,
) -> list[Path]:
    """Write ``volume`` as a CT Image Storage series, one file per k-slice (int16 stored values).

    The affine's third column must be orthogonal to the first two (DICOM slices are planar
    and stacked along their normal); ``order`` permutes the file names (readers must sort by
    position, not name).

    Returns
    -------
    list of Path
        The files written, in k order.
    """
    import pydicom
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import CTImageStorage, ExplicitVRLittleEndian, generate_uid

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    lps = LPS_TO_RAS @ volume.affine
    sp = np.linalg.norm(lps[:3, :3], axis=0)
    row_dir, col_dir, normal = (lps[:3, a] / sp[a] for a in range(3))
    if abs(np.dot(np.cross(row_dir, col_dir), normal) - 1.0) > 1e-6:
        raise VolumeFormatError(
            "the volume's slice axis is not the right-handed normal of its rows"
        )
    stored = np.round((volume.data - intercept) / slope)
    stored = np.clip(stored, -32768, 32767).astype(np.int16)
    series_uid = series_uid or generate_uid()
    study_uid = generate_uid()
    frame_uid = generate_uid()
    nk = volume.shape[2]
    names = list(order) if order is not None else list(range(nk))
    paths = []
    for k in range(nk):
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = CTImageStorage
        meta.MediaStorageSOPInstanceUID = generate_uid()
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        out = folder / f"slice_{names[k]:04d}.dcm"
        ds = FileDataset(str(out), {}, file_meta=meta, preamble=b"\0" * 128)
        ds.SOPClassUID = CTImageStorage
        ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
        ds.StudyInstanceUID = study_uid
        ds.SeriesInstanceUID = series_uid
        ds.FrameOfReferenceUID = frame_uid
        ds.Modality = "CT"
        ds.PatientName = "Phantom^ToothSeg"
        ds.PatientID = "phantom"
        ds.InstanceNumber = k + 1
        ds.ImageOrientationPatient = [float(x) for x in (*row_dir, *col_dir)]
        pos = lps[:3, 3] + lps[:3, 2] * k
        ds.ImagePositionPatient = [float(x) for x in pos]
        ds.PixelSpacing = [float(sp[1]), float(sp[0])]
        ds.SliceThickness = float(sp[2])
        ds.Rows = volume.shape[1]
        ds.Columns = volume.shape[0]
        ds.SamplesPerPixel = 1
        ds.PhotometricInterpretation = "MONOCHROME2"
        ds.BitsAllocated = 16
        ds.BitsStored = 16
        ds.HighBit = 15
        ds.PixelRepresentation = 1
        ds.RescaleSlope = f"{slope:g}"
        ds.RescaleIntercept = f"{intercept:g}"
        ds.PixelData = np.ascontiguousarray(stored[:, :, k].T).tobytes()
        pydicom.dcmwrite(str(out), ds, enforce_file_format=True)
        paths.append(out)
    return paths


# --------------------------------------------------------------------------- dispatch
def load_volume(path: str | Path, max_voxels: int = MAX_VOXELS) -> Volume:
    """Read a CT volume: a DICOM folder or zip, a NIfTI (``.nii``, ``.nii.gz``) or an NRRD file.

    Raises
    ------
    VolumeFormatError, VolumeSeriesError, VolumeSlicesError, VolumeDimensionError,
    ArchiveError, VolumeTooLargeError
        With one readable line.
    """
    p = Path(path)
    if not p.exists():
        raise VolumeFormatError(f"{path}: no such file or folder")
    name = p.name.lower()
    if p.is_dir() or name.endswith((".zip", ".dcm")):
        return read_dicom_series(p, max_voxels=max_voxels)
    if name.endswith((".nii", ".nii.gz")):
        return read_nifti(p, max_voxels=max_voxels)
    if name.endswith((".nrrd", ".nhdr")):
        return read_nrrd(p, max_voxels=max_voxels)
    raise VolumeFormatError(
        f"{path}: unknown volume format; give a DICOM folder or zip, .nii, .nii.gz or .nrrd"
    )
