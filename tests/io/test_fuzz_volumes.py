"""Short structure-aware fuzz of the CT volume readers, in CI (the long run is
benchmarks/bench_fuzz_parsers.py), and the defects the long run found, one test each.

Property: ``toothseg.io.volume.load_volume`` and the API's upload check
``toothseg.io.volume_header.peek_volume`` return or raise a ``ToothSegError`` with one
line, never anything else and never a hang, on mutated NIfTI, NIfTI-gz, NRRD (raw and
gzip), DICOM zips (stored and deflated) and a DICOM folder with one mutated slice; where
both succeed, the check declares at least the voxels the reader reads.
"""

from __future__ import annotations

import gzip
import json
import re
import signal
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from toothseg.errors import ArchiveError, ToothSegError, VolumeFormatError
from toothseg.io.volume import load_volume
from toothseg.io.volume_header import peek_volume
from toothseg_service.testing import volume_fuzz_seeds

SEEDS = volume_fuzz_seeds()
OTHERS = {k: bytes.fromhex(v) for k, v in json.loads(SEEDS.pop("_dicomdir-others")).items()}
SUFFIX = {"nifti": "nii", "niftigz": "nii.gz", "nrrd": "nrrd", "dicomzip": "zip"}
HANG_S = 10
_NUMBER = re.compile(rb"-?\d+(\.\d+)?")
_EXTREME = [b"0", b"-1", b"65536", b"4294967295", b"99999999999", b"1e308", b"nan"]


def _place(name: str, data: bytes, tmp: Path) -> Path:
    kind = name.split("-")[0]
    if kind == "dicomdir":
        folder = tmp / "series"
        folder.mkdir(exist_ok=True)
        for fname, blob in OTHERS.items():
            (folder / fname).write_bytes(blob)
        (folder / "slice_0001.dcm").write_bytes(data)
        return folder
    path = tmp / f"volume.{SUFFIX[kind]}"
    path.write_bytes(data)
    return path


@st.composite
def mutated(draw: st.DrawFn, name: str) -> bytes:
    data = bytearray(SEEDS[name])
    for _ in range(draw(st.integers(1, 4))):
        op = draw(
            st.sampled_from(["flip", "truncate", "insert", "delete", "dup", "number", "word"])
        )
        n = len(data)
        if n == 0:
            break
        i = draw(st.integers(0, n - 1))
        if op == "flip":
            data[i] = draw(st.integers(0, 255))
        elif op == "truncate":
            del data[i:]
        elif op == "insert":
            data[i:i] = draw(st.binary(min_size=1, max_size=16))
        elif op == "delete":
            del data[i : i + draw(st.integers(1, 64))]
        elif op == "dup":
            data[i:i] = data[i : min(n, i + draw(st.integers(1, 256)))]
        elif op == "word" and n >= 4:
            j = draw(st.integers(0, n - 4))
            data[j : j + 4] = draw(
                st.sampled_from([b"\xff\xff\xff\xff", b"\x00\x00\x00\x80", b"\xff\x7f\x00\x00"])
            )
        else:
            spans = [m.span() for m in _NUMBER.finditer(bytes(data[:4096]))]
            if spans:
                a, b = spans[draw(st.integers(0, len(spans) - 1))]
                data[a:b] = draw(st.sampled_from(_EXTREME))
    return bytes(data)


def _alarm(*_: object) -> None:
    raise TimeoutError(f"a volume read ran over {HANG_S} s")


def check(name: str, data: bytes, tmp: Path) -> None:
    path = _place(name, data, tmp)
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(HANG_S)
    vol = header = None
    try:
        try:
            vol = load_volume(path)
        except ToothSegError as exc:
            assert "\n" not in str(exc), str(exc)
        if path.is_file():  # the API's upload check sees files only
            try:
                header = peek_volume(path, path.name)
            except ToothSegError as exc:
                assert "\n" not in str(exc), str(exc)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    if vol is not None:
        assert vol.data.ndim == 3 and vol.affine.shape == (4, 4)
        if header is not None:  # the upload check's voxel limit cannot be fooled
            assert header.n_voxels >= vol.data.size, (header.shape, vol.shape)


def test_volume_seeds_read(tmp_path: Path) -> None:
    for name, data in SEEDS.items():
        sub = tmp_path / name
        sub.mkdir()
        vol = load_volume(_place(name, data, sub))
        assert vol.shape == (8, 8, 3), name
        assert vol.data.max() > 2000.0, name  # the tooth-dense block survived every format


@pytest.mark.parametrize("name", sorted(SEEDS))
def test_fuzz_volume_reader(name: str, tmp_path_factory: pytest.TempPathFactory) -> None:
    tmp = tmp_path_factory.mktemp(f"fuzz-{name}")

    @settings(
        max_examples=150,
        deadline=None,
        database=None,
        derandomize=True,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )
    @given(data=mutated(name))
    def run(data: bytes) -> None:
        check(name, data, tmp)

    run()


# ----------------------------------------------------------------- what the long run found
def test_zip_member_with_a_bad_crc_is_an_archive_error(tmp_path: Path) -> None:
    """zipfile raised BadZipFile (CRC), zlib.error and EOFError while reading members."""
    data = bytearray(SEEDS["dicomzip-stored"])
    start = data.index(b"DICM") + 200  # inside the first member's pixel data
    data[start : start + 8] = b"\xaa" * 8
    path = tmp_path / "series.zip"
    path.write_bytes(bytes(data))
    with pytest.raises(ArchiveError, match="not a readable zip archive"):
        load_volume(path)


def test_damaged_dicom_slice_is_refused_not_dropped(tmp_path: Path) -> None:
    """A wrong element length shifts the rest of the parse: pydicom then raised
    BytesLengthException on first access of Rows, or lost PixelData, and the reader dropped
    the slice silently (a 3-slice series came back with 2 slices, its spacing doubled)."""
    data = bytearray(SEEDS["dicomdir-slice"])
    rows = data.index(b"\x28\x00\x10\x00")  # (0028,0010) Rows, explicit VR US, length 2
    data[rows + 6 : rows + 8] = b"\x03\x00"  # length 3 for a 2-byte US value
    path = _place("dicomdir-slice", bytes(data), tmp_path)
    with pytest.raises(VolumeFormatError) as info:
        load_volume(path)
    assert "\n" not in str(info.value)


def test_nrrd_gzip_bomb_is_refused_without_inflating_it(tmp_path: Path) -> None:
    """pynrrd inflates gzip data whole: 256 MB of zeros behind a header of 8x8x3 voxels."""
    import resource

    head = SEEDS["nrrd-gzip"]
    header = head[: head.index(b"\n\n") + 2]
    path = tmp_path / "bomb.nrrd"
    with open(path, "wb") as fh:
        fh.write(header)
        with gzip.GzipFile(fileobj=fh, mode="wb", compresslevel=1) as gz:
            block = bytes(1 << 20)
            for _ in range(256):
                gz.write(block)
    assert path.stat().st_size < 2 << 20
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(VolumeFormatError, match="decompression bomb"):
        load_volume(path)
    assert (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024 < 64


def test_nrrd_detached_data_outside_its_folder_is_refused(tmp_path: Path) -> None:
    """A detached header could make the server read any file (``data file: /etc/passwd``)."""
    header = SEEDS["nrrd-raw"][: SEEDS["nrrd-raw"].index(b"\n\n") + 1]
    for target in (b"/etc/passwd", b"../secret.raw"):
        nhdr = tmp_path / "v.nhdr"
        nhdr.write_bytes(
            header.replace(b"encoding: raw", b"encoding: raw\ndata file: " + target) + b"\n"
        )
        with pytest.raises(VolumeFormatError, match="outside the header's folder"):
            load_volume(nhdr)


def test_nrrd_detached_data_beside_the_header_still_reads(tmp_path: Path) -> None:
    seed = SEEDS["nrrd-raw"]
    cut = seed.index(b"\n\n")
    (tmp_path / "v.raw").write_bytes(seed[cut + 2 :])
    (tmp_path / "v.nhdr").write_bytes(
        seed[: cut + 1].replace(b"encoding: raw", b"encoding: raw\ndata file: v.raw") + b"\n\n"
    )
    vol = load_volume(tmp_path / "v.nhdr")
    assert vol.shape == (8, 8, 3)
    assert np.isclose(vol.data.max(), 2560.0)


def test_zip_with_unsupported_compression_is_an_archive_error(tmp_path: Path) -> None:
    """zipfile raised NotImplementedError for an unknown compression method."""
    data = bytearray(SEEDS["dicomzip-stored"])
    # method field of the first local header (offset 8) and its central-directory entry
    data[8:10] = b"\x63\x00"
    cd = data.index(b"PK\x01\x02")
    data[cd + 10 : cd + 12] = b"\x63\x00"
    path = tmp_path / "series.zip"
    path.write_bytes(bytes(data))
    with pytest.raises(ArchiveError):
        load_volume(path)
    assert zipfile.is_zipfile(path)
