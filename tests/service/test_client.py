"""``toothseg.client`` against the live embedded server (real uvicorn, real workers, real
pipeline): sync and async segment, problem documents in exceptions, retries on 503 and on
connection errors with one automatic Idempotency-Key."""

from __future__ import annotations

import asyncio
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from toothseg.client import (
    AsyncClient,
    Client,
    Job,
    JobFailedError,
    ServiceError,
    ServiceUnavailableError,
)
from toothseg_service.testing import ServerProcess, free_port, model_for_tests, upload, write_scan


@pytest.fixture(scope="module")
def model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return model_for_tests(tmp_path_factory.mktemp("model"))


@pytest.fixture(scope="module")
def scan(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_scan(tmp_path_factory.mktemp("scans") / "lower_scan.ply", n_faces=6000, seed=5)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory, model: Path):
    d = tmp_path_factory.mktemp("client")
    srv = ServerProcess(
        {"TOOTHSEG_DATA_DIR": d / "data", "TOOTHSEG_MODEL_PATH": model, "TOOTHSEG_WORKERS": 1},
        d / "server.log",
    )
    srv.start()
    yield srv
    srv.stop()


def _n_jobs(url: str) -> int:
    with httpx.Client(base_url=url, timeout=30) as c:
        return len(c.get("/v1/jobs", params={"limit": 100}).json()["items"])


def test_segment_returns_the_in_process_segmentation(
    server: ServerProcess, scan: Path, model: Path
) -> None:
    import toothseg
    from toothseg.auto.pipeline import load_model
    from toothseg.config import PipelineSettings

    with Client(server.url) as ts:
        seg = ts.segment(scan, jaw="lower")
    settings = PipelineSettings(onnx_threads=1)
    local = toothseg.segment(
        str(scan), jaw="lower", model=load_model(model, settings), settings=settings
    )
    assert type(seg) is type(local)
    assert seg.jaw == local.jaw == "lower"
    assert seg.mesh.n_vertices == local.mesh.n_vertices
    np.testing.assert_array_equal(seg.labels, local.labels)
    np.testing.assert_array_equal(seg.face_labels, local.face_labels)
    np.testing.assert_array_equal(seg.instances, local.instances)
    assert seg.labels.dtype == np.int32 and (seg.labels > 0).any()
    assert seg.model == local.model and seg.version == local.version
    assert [t["fdi"] for t in seg.teeth()] == [t["fdi"] for t in local.teeth()]
    assert seg.to_dict()["labels"] == local.to_dict()["labels"]


def test_segment_without_wait_and_the_job_api(server: ServerProcess, scan: Path) -> None:
    with Client(server.url) as ts:
        job = ts.segment(scan, wait=False)
        assert isinstance(job, Job) and job.state in ("queued", "running", "succeeded")
        done = ts.wait(job.id, timeout_s=120)
        assert done.state == "succeeded" and done.terminal and done.result is not None
        doc = ts.result(job.id)
        assert len(doc["labels"]) == done.raw["input"]["n_vertices"]
        with pytest.raises(ServiceError) as info:
            ts.result_glb(job.id)  # segment() asks for the JSON only
        assert info.value.status == 404 and info.value.code == "format-not-requested"
        page, _ = ts.jobs(limit=5, state="succeeded")
        assert job.id in {j.id for j in page}
        assert ts.cancel(job.id) is None  # a finished job is deleted
        with pytest.raises(ServiceError) as info:
            ts.job(job.id)
        assert info.value.status == 404 and info.value.code == "job-not-found"
        assert info.value.problem["type"] == "https://toothseg.dev/problems/job-not-found"


def test_submit_with_glb_and_wait(server: ServerProcess, scan: Path) -> None:
    with Client(server.url) as ts:
        job = ts.submit(scan, jaw="lower", formats=("json", "glb"), wait_s=30)
        assert job.state == "succeeded"  # one round trip
        glb = ts.result_glb(job.id)
        assert glb[:4] == b"glTF"


def test_refused_upload_raises_with_the_problem(server: ServerProcess, tmp_path: Path) -> None:
    bad = tmp_path / "notes.docx"
    bad.write_bytes(b"not a scan")
    with Client(server.url) as ts, pytest.raises(ServiceError) as info:
        ts.segment(bad)
    err = info.value
    assert err.status == 415 and err.code == "unsupported-format"
    assert "notes.docx" in err.detail and "415" in str(err)


def test_failed_job_raises_job_failed_with_its_error(server: ServerProcess, tmp_path: Path) -> None:
    # a flat square: a valid mesh, but not a jaw -> the worker fails the job
    flat = tmp_path / "plate.obj"
    n = 30
    verts = "".join(f"v {x:.1f} {y:.1f} 0\n" for y in range(n) for x in range(n))
    faces = "".join(
        f"f {y * n + x + 1} {y * n + x + 2} {(y + 1) * n + x + 2}\nf {y * n + x + 1} "
        f"{(y + 1) * n + x + 2} {(y + 1) * n + x + 1}\n"
        for y in range(n - 1)
        for x in range(n - 1)
    )
    flat.write_text(verts + faces)
    with Client(server.url) as ts, pytest.raises(JobFailedError) as info:
        ts.segment(flat)
    err = info.value
    assert err.job.state == "failed"
    assert err.problem == err.job.error and err.problem["type"].startswith(
        "https://toothseg.dev/problems/"
    )
    assert err.code and err.detail


def test_async_client_segments_concurrently(
    server: ServerProcess, scan: Path, tmp_path: Path
) -> None:
    other = write_scan(tmp_path / "upper_scan.ply", n_faces=5000, seed=6, jaw="upper")

    async def main() -> list:
        async with AsyncClient(server.url) as ts:
            return list(
                await asyncio.gather(ts.segment(scan, jaw="lower"), ts.segment(other, jaw="upper"))
            )

    lower, upper = asyncio.run(main())
    assert lower.jaw == "lower" and upper.jaw == "upper"
    with Client(server.url) as ts:
        assert ts.segment(scan, jaw="lower").labels.tolist() == lower.labels.tolist()
    assert len(upper.labels) == upper.mesh.n_vertices


def test_retries_503_after_retry_after(tmp_path: Path, scan: Path, model: Path) -> None:
    """Queue of one, no worker: the second upload gets 503 + Retry-After until the first job
    is canceled; the client retries and gets its job."""
    srv = ServerProcess(
        {
            "TOOTHSEG_DATA_DIR": tmp_path / "data",
            "TOOTHSEG_MODEL_PATH": model,
            "TOOTHSEG_WORKERS": 0,
            "TOOTHSEG_MAX_QUEUE_DEPTH": 1,
            "TOOTHSEG_RETRY_AFTER_S": 1,
        },
        tmp_path / "server.log",
    ).start(wait_ready=False)
    try:
        with httpx.Client(base_url=srv.url, timeout=30) as c:
            first = upload(c, scan).json()["id"]
            assert upload(c, scan).status_code == 503  # the queue is full
            timer = threading.Timer(2.5, lambda: httpx.delete(f"{srv.url}/v1/jobs/{first}"))
            timer.start()
            with (
                Client(srv.url, retries=0) as impatient,
                pytest.raises(ServiceUnavailableError) as info,
            ):
                impatient.submit(scan)
            assert info.value.status == 503 and info.value.code == "queue-full"
            t0 = time.perf_counter()
            with Client(srv.url, retries=6) as ts:
                job = ts.submit(scan)
            elapsed = time.perf_counter() - t0
            timer.join()
            assert job.state == "queued" and job.id != first
            assert 1.5 < elapsed < 15, elapsed  # it waited for the queue to drain
            metrics = c.get("/metrics").text
            refused = [
                ln
                for ln in metrics.splitlines()
                if ln.startswith('toothseg_uploads_total{outcome="queue_full"}')
            ]
            assert refused and float(refused[0].split()[-1]) >= 4  # 1 + 1 + the client's retries
    finally:
        srv.stop()


def test_retries_until_the_server_is_up(tmp_path: Path, scan: Path, model: Path) -> None:
    port = free_port()
    srv = ServerProcess(
        {
            "TOOTHSEG_DATA_DIR": tmp_path / "data",
            "TOOTHSEG_MODEL_PATH": model,
            "TOOTHSEG_WORKERS": 0,
        },
        tmp_path / "server.log",
        port=port,
    )
    starter = threading.Timer(1.0, lambda: srv.start(wait_ready=False))
    starter.start()
    try:
        with Client(srv.url, retries=12, backoff_s=0.25, max_retry_delay_s=2.0) as ts:
            job = ts.submit(scan)
        assert job.state == "queued"
        with (
            Client(f"http://127.0.0.1:{free_port()}", retries=1, backoff_s=0.05) as nobody,
            pytest.raises(ServiceUnavailableError) as info,
        ):
            nobody.job("0123456789abcdef01234567")
        assert info.value.status == 0 and "2 attempts" in str(info.value)
    finally:
        starter.join()
        srv.stop()


class DroppingProxy:
    """A TCP proxy in front of the server that forwards the first ``drop`` requests but cuts
    the connection instead of relaying their answers (a response lost in the network)."""

    def __init__(self, upstream_port: int, drop: int = 1) -> None:
        self.upstream_port = upstream_port
        self.drop = drop
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(16)
        self.port = int(self.sock.getsockname()[1])
        self.connections = 0
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        while True:
            try:
                client, _ = self.sock.accept()
            except OSError:
                return
            self.connections += 1
            drop = self.connections <= self.drop
            threading.Thread(target=self._pipe, args=(client, drop), daemon=True).start()

    def _pipe(self, client: socket.socket, drop: bool) -> None:
        upstream = socket.create_connection(("127.0.0.1", self.upstream_port))

        def up() -> None:
            try:
                while data := client.recv(65536):
                    upstream.sendall(data)
            except OSError:
                pass

        threading.Thread(target=up, daemon=True).start()
        try:
            first = upstream.recv(65536)  # the server answered ...
            if drop or not first:
                return  # ... and the answer is lost
            client.sendall(first)
            while data := upstream.recv(65536):
                client.sendall(data)
        except OSError:
            pass
        finally:
            for s in (client, upstream):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                s.close()

    def close(self) -> None:
        self.sock.close()


def test_lost_answer_is_retried_with_the_same_idempotency_key(
    tmp_path: Path, scan: Path, model: Path
) -> None:
    srv = ServerProcess(
        {
            "TOOTHSEG_DATA_DIR": tmp_path / "data",
            "TOOTHSEG_MODEL_PATH": model,
            "TOOTHSEG_WORKERS": 0,
        },
        tmp_path / "server.log",
    ).start(wait_ready=False)
    proxy = DroppingProxy(srv.port, drop=1)
    try:
        assert _n_jobs(srv.url) == 0
        with Client(f"http://127.0.0.1:{proxy.port}", retries=3, backoff_s=0.1) as ts:
            job = ts.submit(scan)
        assert proxy.connections >= 2  # the first answer was lost, the retry got through
        assert _n_jobs(srv.url) == 1  # the first attempt created the job; the retry replayed it
        with httpx.Client(base_url=srv.url, timeout=30) as c:
            assert c.get("/v1/jobs").json()["items"][0]["id"] == job.id
    finally:
        proxy.close()
        srv.stop()


def test_import_toothseg_client_needs_no_httpx() -> None:
    code = (
        "import sys; sys.modules['httpx'] = None\n"  # any import of httpx now raises ImportError
        "import toothseg, toothseg.client\n"
        "try:\n    toothseg.client.Client('http://127.0.0.1:1')\nexcept ImportError as "
        "e:\n    print(e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "pip install 'toothseg[client]'" in out.stdout
