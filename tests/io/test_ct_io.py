"""CT volume readers: one RAS+ mm frame and HU from NIfTI, NRRD and DICOM; every refusal."""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import pytest

from toothseg.ct.pipeline import CTSettings, reconstruct
from toothseg.errors import (
    ArchiveError,
    NoTeethError,
    ToothSegError,
    VolumeDimensionError,
    VolumeSeriesError,
    VolumeSlicesError,
    VolumeTooLargeError,
)
from toothseg.io.volume import (
    Volume,
    load_volume,
    read_dicom_series,
    write_dicom_series,
    write_nifti,
    write_nrrd,
)


def _volume(shape=(12, 10, 8), spacing=(0.3, 0.4, 0.5), seed=0) -> Volume:
    rng = np.random.default_rng(seed)
    data = np.round(rng.uniform(-1000, 3000, shape)).astype(np.float32)
    aff = np.diag([*spacing, 1.0])
    aff[:3, 3] = [-10.0, 5.0, 2.5]
    return Volume(data, aff)


def _oblique(shape=(12, 10, 8), spacing=(0.3, 0.4, 0.5)) -> Volume:
    v = _volume(shape, spacing)
    c, s = np.cos(0.4), np.sin(0.4)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ np.diag([1.0, -1.0, -1.0])
    aff = np.eye(4)
    aff[:3, :3] = rot @ np.diag(spacing)
    aff[:3, 3] = [3.0, -7.0, 11.0]
    return Volume(v.data, aff)


@pytest.mark.parametrize("fmt", ["nii", "nii.gz", "nrrd", "dicom", "zip"])
def test_round_trip_keeps_hu_and_ras_frame(tmp_path: Path, fmt: str):
    vol = _oblique()
    if fmt in ("nii", "nii.gz"):
        path = tmp_path / f"v.{fmt}"
        write_nifti(vol, path)
    elif fmt == "nrrd":
        path = tmp_path / "v.nrrd"
        write_nrrd(vol, path)
    else:
        path = tmp_path / "series"
        write_dicom_series(vol, path, order=list(range(vol.shape[2]))[::-1])
        if fmt == "zip":
            zp = tmp_path / "series.zip"
            with zipfile.ZipFile(zp, "w", zipfile.ZIP_DEFLATED) as zf:
                for f in sorted(path.iterdir()):
                    zf.write(f, f"study/{f.name}")
            path = zp
    got = load_volume(path)
    # the same world point has the same HU, whatever the index order the reader chose
    ijk = np.array([[1, 2, 3], [11, 9, 7], [0, 0, 0], [5, 4, 6]])
    world = vol.world(ijk)
    back = np.round(got.index(world)).astype(int)
    np.testing.assert_allclose(got.world(back), world, atol=1e-3)
    np.testing.assert_array_equal(got.data[tuple(back.T)], vol.data[tuple(ijk.T)])
    np.testing.assert_allclose(sorted(got.spacing), sorted(vol.spacing), atol=1e-5)


def test_dicom_lps_becomes_ras(tmp_path: Path):
    """A DICOM slice at patient LPS (x, y, z) lies at RAS (-x, -y, z)."""
    vol = _volume()
    write_dicom_series(vol, tmp_path)
    import pydicom

    first = pydicom.dcmread(sorted(tmp_path.iterdir())[0])
    lps = np.array([float(x) for x in first.ImagePositionPatient])
    got = read_dicom_series(tmp_path)
    np.testing.assert_allclose(got.world(np.zeros((1, 3)))[0], lps * [-1, -1, 1], atol=1e-4)
    np.testing.assert_allclose(got.world(np.zeros((1, 3)))[0], vol.affine[:3, 3], atol=1e-4)


def test_dicom_rescale_slope_and_intercept(tmp_path: Path):
    vol = _volume()
    vol.data[:] = np.round(vol.data / 2) * 2
    write_dicom_series(vol, tmp_path, slope=2.0, intercept=-2048.0)
    import pydicom

    ds = pydicom.dcmread(sorted(tmp_path.iterdir())[0])
    assert float(ds.RescaleSlope) == 2.0
    assert int(ds.pixel_array.max()) < 3100  # stored values are not HU
    got = read_dicom_series(tmp_path)
    assert got.data.max() == pytest.approx(vol.data.max())
    assert got.data.min() == pytest.approx(vol.data.min())


def test_refuses_mixed_series(tmp_path: Path):
    write_dicom_series(_volume(seed=1), tmp_path, series_uid="1.2.3.4")
    other = _volume(seed=2)
    other.affine[2, 3] += 100.0
    files = write_dicom_series(other, tmp_path / "b", series_uid="1.2.3.5")
    files[0].rename(tmp_path / "intruder.dcm")
    with pytest.raises(VolumeSeriesError, match="2 different series"):
        read_dicom_series(tmp_path)


def test_refuses_slices_of_different_sizes(tmp_path: Path):
    write_dicom_series(_volume(), tmp_path, series_uid="1.2.3.4")
    import pydicom

    f = sorted(tmp_path.iterdir())[3]
    ds = pydicom.dcmread(f)
    ds.Rows = 8
    ds.PixelData = np.zeros((8, 12), np.int16).tobytes()
    ds.save_as(f)
    with pytest.raises(VolumeSeriesError, match="different sizes"):
        read_dicom_series(tmp_path)


def test_refuses_missing_slice(tmp_path: Path):
    write_dicom_series(_volume(), tmp_path)
    sorted(tmp_path.iterdir())[4].unlink()
    with pytest.raises(VolumeSlicesError, match="missing slices"):
        read_dicom_series(tmp_path)


def test_refuses_uneven_slices(tmp_path: Path):
    write_dicom_series(_volume(), tmp_path)
    import pydicom

    f = sorted(tmp_path.iterdir())[4]
    ds = pydicom.dcmread(f)
    pos = [float(x) for x in ds.ImagePositionPatient]
    ds.ImagePositionPatient = [pos[0], pos[1], pos[2] + 0.2]
    ds.save_as(f)
    with pytest.raises(VolumeSlicesError, match="unevenly spaced"):
        read_dicom_series(tmp_path)


def test_refuses_duplicate_slice(tmp_path: Path):
    files = write_dicom_series(_volume(), tmp_path)
    (tmp_path / "copy.dcm").write_bytes(files[2].read_bytes())
    with pytest.raises(VolumeSlicesError, match="same position"):
        read_dicom_series(tmp_path)


def test_refuses_2d_images(tmp_path: Path):
    files = write_dicom_series(_volume(), tmp_path / "s")
    with pytest.raises(VolumeDimensionError, match="single 2-D slice"):
        load_volume(files[0])
    flat = Volume(np.zeros((20, 20, 1), np.float32), np.eye(4) * 0.5 + np.diag([0, 0, 0, 0.5]))
    write_nifti(flat, tmp_path / "flat.nii.gz")
    with pytest.raises(VolumeDimensionError, match="not a 3-D volume"):
        load_volume(tmp_path / "flat.nii.gz")


def test_refuses_zip_bomb(tmp_path: Path):
    zp = tmp_path / "bomb.zip"
    with zipfile.ZipFile(zp, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("slice.dcm", b"\0" * 20_000_000)  # ~1000:1
    with pytest.raises(ArchiveError, match="zip bomb"):
        load_volume(zp)


def test_refuses_zip_over_the_size_limit(tmp_path: Path):
    write_dicom_series(_volume(), tmp_path / "s")
    zp = tmp_path / "s.zip"
    with zipfile.ZipFile(zp, "w") as zf:
        for f in sorted((tmp_path / "s").iterdir()):
            zf.write(f, f.name)
    with pytest.raises(ArchiveError, match="more than 1000 bytes"):
        read_dicom_series(zp, max_unpacked_bytes=1000)


@pytest.mark.parametrize(
    "member", ["../evil.dcm", "/etc/evil.dcm", "a/../../evil.dcm", "C:/evil.dcm"]
)
def test_refuses_zip_member_escaping_the_folder(tmp_path: Path, member: str):
    files = write_dicom_series(_volume(), tmp_path / "s")
    zp = tmp_path / "s.zip"
    with zipfile.ZipFile(zp, "w") as zf:
        for f in files:
            zf.write(f, f.name)
        zf.writestr(member, files[0].read_bytes())
    with pytest.raises(ArchiveError, match="escapes"):
        load_volume(zp)


@pytest.mark.parametrize("fmt", ["nii.gz", "nrrd", "dicom"])
def test_refuses_too_many_voxels(tmp_path: Path, fmt: str):
    vol = _volume()
    if fmt == "nii.gz":
        path = tmp_path / "v.nii.gz"
        write_nifti(vol, path)
    elif fmt == "nrrd":
        path = tmp_path / "v.nrrd"
        write_nrrd(vol, path)
    else:
        path = tmp_path / "d"
        write_dicom_series(vol, path)
    with pytest.raises(VolumeTooLargeError, match="exceed the limit of 500"):
        load_volume(path, max_voxels=500)
    assert load_volume(path, max_voxels=960).shape == vol.shape or fmt == "dicom"


def test_reconstruct_refuses_too_many_voxels():
    with pytest.raises(VolumeTooLargeError):
        reconstruct(_volume(), settings=CTSettings(max_voxels=100))


def test_refuses_volume_without_tooth_dense_material():
    """Soft tissue and bone (up to 1150 HU) but nothing dentin-dense."""
    rng = np.random.default_rng(0)
    data = np.full((40, 40, 40), 40.0, np.float32)
    data[10:30, 10:30, 10:30] = 650.0
    data[14:26, 14:26, 14:26] = 1100.0
    data += rng.normal(0, 30, data.shape).astype(np.float32)
    with pytest.raises(NoTeethError, match="no tooth-dense material"):
        reconstruct(Volume(data, np.diag([0.4, 0.4, 0.4, 1.0])))
    with pytest.raises(NoTeethError):
        reconstruct(
            Volume(np.full((20, 20, 20), -1000.0, np.float32), np.diag([0.4, 0.4, 0.4, 1.0]))
        )


def test_unknown_format_and_garbage(tmp_path: Path):
    (tmp_path / "v.mha").write_bytes(b"xx")
    with pytest.raises(ToothSegError, match="unknown volume format"):
        load_volume(tmp_path / "v.mha")
    (tmp_path / "bad.nii.gz").write_bytes(b"not a nifti")
    with pytest.raises(ToothSegError, match="not a readable NIfTI"):
        load_volume(tmp_path / "bad.nii.gz")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ToothSegError, match="no DICOM image slices"):
        load_volume(tmp_path / "empty")
