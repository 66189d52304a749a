"""File layout of the storage directory shared by the API and the workers.

``<data_dir>/jobs/<id>/scan.<ext>``        the upload (deleted when the job finishes)
``<data_dir>/jobs/<id>/optical.<ext>``     a reconstruction's optical scan (deleted with it)
``<data_dir>/jobs/<id>/result.json``       Teeth3DS-compatible labels
``<data_dir>/jobs/<id>/result.json.gz``    cached gzip of it (made on first gzip request)
``<data_dir>/jobs/<id>/result.glb``        coloured GLB
``<data_dir>/jobs/<id>/result.stl.zip``    a reconstruction's per-tooth STL files
``<data_dir>/jobs/<id>/partition.npz``     pre-computed partition context of a mesh job
``<data_dir>/jobs/<id>/labels.json``       labels saved with PUT /v1/meshes/<id>/labels
``<data_dir>/tmp/``                        uploads while they stream
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from pathlib import Path

#: the result formats of a segmentation or CT job
RESULT_FORMATS = ("json", "glb")
#: the result formats of a reconstruction job (``POST /v1/reconstructions``)
RECONSTRUCTION_FORMATS = ("json", "glb", "stl-zip")
MEDIA_TYPES = {"json": "application/json", "glb": "model/gltf-binary", "stl-zip": "application/zip"}
#: the file extension of each result format
FILE_EXTENSIONS = {"json": "json", "glb": "glb", "stl-zip": "stl.zip"}


class Storage:
    def __init__(self, root: str | Path) -> None:
        self.root = Path(root).resolve()
        self.jobs = self.root / "jobs"
        self.tmp = self.root / "tmp"
        self.jobs.mkdir(parents=True, exist_ok=True)
        self.tmp.mkdir(parents=True, exist_ok=True)

    def job_dir(self, job_id: str) -> Path:
        if not job_id.isalnum():
            raise ValueError(f"bad job id {job_id!r}")
        return self.jobs / job_id

    def scan_path(self, job_id: str, ext: str) -> Path:
        return self.job_dir(job_id) / f"scan.{ext}"

    def result_path(self, job_id: str, fmt: str) -> Path:
        if fmt not in FILE_EXTENSIONS:
            raise ValueError(f"unknown result format {fmt!r}")
        return self.job_dir(job_id) / f"result.{FILE_EXTENSIONS[fmt]}"

    def optical_path(self, job_id: str, ext: str) -> Path:
        """The optical scan of a reconstruction job (deleted with the volume)."""
        return self.job_dir(job_id) / f"optical.{ext}"

    def partition_path(self, job_id: str) -> Path:
        """The serialised :class:`~toothseg.interactive.context.PartitionContext` of a mesh job."""
        return self.job_dir(job_id) / "partition.npz"

    def labels_path(self, job_id: str) -> Path:
        """The labelling saved for a mesh job (Teeth3DS-style JSON)."""
        return self.job_dir(job_id) / "labels.json"

    def temp_file(self) -> tuple[int, Path]:
        fd, name = tempfile.mkstemp(prefix="upload-", dir=self.tmp)
        return fd, Path(name)

    def adopt_upload(self, tmp: Path, job_id: str, ext: str, dest: Path | None = None) -> Path:
        """Move a streamed upload into the job's folder (to ``dest``, default its scan path)."""
        dest = dest or self.scan_path(job_id, ext)
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.replace(tmp, dest)
        return dest

    def write_atomic(self, path: Path, data: bytes) -> str:
        """Write ``data`` via a temp file + rename; returns its sha256 hex digest."""
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=path.name + ".", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return hashlib.sha256(data).hexdigest()

    def delete_job_files(self, job_id: str) -> None:
        shutil.rmtree(self.job_dir(job_id), ignore_errors=True)

    def delete_scan(self, job_id: str) -> None:
        d = self.job_dir(job_id)
        for p in [*d.glob("scan.*"), *d.glob("optical.*")]:
            p.unlink(missing_ok=True)

    def check_writable(self) -> None:
        """Raise OSError if the storage cannot take a file."""
        fd, p = self.temp_file()
        try:
            os.write(fd, b"ok")
            os.fsync(fd)
        finally:
            os.close(fd)
            p.unlink(missing_ok=True)

    def sweep_tmp(self, older_than_s: float, now: float) -> int:
        """Remove abandoned partial uploads."""
        n = 0
        for p in self.tmp.iterdir():
            try:
                if now - p.stat().st_mtime > older_than_s:
                    p.unlink()
                    n += 1
            except OSError:
                pass
        return n
