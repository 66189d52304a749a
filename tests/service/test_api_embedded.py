"""End-to-end tests of the embedded mode (`toothseg serve`): real uvicorn subprocess, real
worker processes, real pipeline, over real HTTP on 127.0.0.1."""

from __future__ import annotations

import concurrent.futures as cf
import gzip
import hashlib
import hmac
import json
import socket
import struct
import time
from pathlib import Path

import httpx
import pytest

from toothseg_service.testing import (
    CallbackSink,
    ServerProcess,
    children_of,
    model_for_tests,
    nice_of,
    poll,
    upload,
    write_scan,
)

SECRET = "test-callback-secret"


@pytest.fixture(scope="module")
def scans(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("scans")
    return {
        "small": write_scan(d / "small.ply", n_faces=8000, seed=1),
        "tiny": write_scan(d / "tiny.ply", n_faces=3000, seed=2),
        "large": write_scan(d / "large.ply", n_faces=40000, seed=3),
    }


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory):
    d = tmp_path_factory.mktemp("embedded")
    srv = ServerProcess(
        {
            "TOOTHSEG_DATA_DIR": d / "data",
            "TOOTHSEG_MODEL_PATH": model_for_tests(d),
            "TOOTHSEG_WORKERS": 1,
            "TOOTHSEG_MAX_UPLOAD_BYTES": 2_000_000,
            "TOOTHSEG_MAX_QUEUE_DEPTH": 50,
            "TOOTHSEG_CALLBACK_ALLOWLIST": "127.0.0.1",
            "TOOTHSEG_CALLBACK_SECRET": SECRET,
            "TOOTHSEG_CALLBACK_BACKOFF_S": 0.2,
        },
        d / "server.log",
    )
    srv.data_dir = d / "data"  # type: ignore[attr-defined]
    srv.start()
    yield srv
    srv.stop()


@pytest.fixture()
def client(server: ServerProcess):
    with httpx.Client(base_url=server.url, timeout=30.0) as c:
        yield c


def assert_problem(r: httpx.Response, status: int, code: str | None = None) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json"), r.headers
    doc = r.json()
    assert doc["status"] == status
    assert doc["type"].startswith("https://toothseg.dev/problems/")
    assert isinstance(doc["detail"], str) and doc["detail"]
    if code is not None:
        assert doc["type"].endswith("/" + code), doc
    return doc


def test_upload_poll_results_etag_gzip_delete(
    server: ServerProcess, client: httpx.Client, scans
) -> None:
    r = upload(client, scans["small"], jaw="lower")
    assert r.status_code == 202, r.text
    job = r.json()
    assert r.headers["location"] == f"/v1/jobs/{job['id']}"
    assert int(r.headers["retry-after"]) >= 1
    assert job["state"] == "queued" and job["input"]["format"] == "ply"
    assert job["input"]["sha256"] == hashlib.sha256(scans["small"].read_bytes()).hexdigest()
    seen_states = set()
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        cur = client.get(r.headers["location"]).json()
        seen_states.add(cur["state"])
        if cur["state"] == "running":
            assert cur["stage"] and 0.0 <= cur["progress"] <= 1.0
        if cur["state"] in ("succeeded", "failed", "canceled"):
            break
        time.sleep(0.05)
    assert cur["state"] == "succeeded", cur
    assert seen_states <= {"queued", "running", "succeeded"}
    n_vertices = cur["input"]["n_vertices"]
    assert cur["progress"] == 1.0 and cur["attempts"] == 1
    assert {"load", "parameterize", "inference", "export"} <= set(cur["timings_ms"])
    assert cur["result"]["jaw"] == "lower"
    assert cur["finished_at"] >= cur["started_at"] >= cur["created_at"]

    # JSON result: the Teeth3DS document, one label per vertex
    rj = client.get(cur["links"]["result_json"], headers={"accept-encoding": "identity"})
    assert rj.status_code == 200 and rj.headers["content-type"].startswith("application/json")
    doc = rj.json()
    assert len(doc["labels"]) == n_vertices
    assert doc["jaw"] == "lower"
    sha = cur["result"]["files"]["json"]["sha256"]
    assert hashlib.sha256(rj.content).hexdigest() == sha
    assert rj.headers["etag"] == f'"{sha}"'
    assert "content-encoding" not in rj.headers
    # conditional GET
    identity = {"accept-encoding": "identity"}
    r304 = client.get(
        cur["links"]["result_json"], headers={"if-none-match": rj.headers["etag"], **identity}
    )
    assert r304.status_code == 304 and r304.content == b""
    # the identity ETag does not match the gzip representation, and the other way round
    rgz = client.get(
        cur["links"]["result_json"],
        headers={"if-none-match": rj.headers["etag"], "accept-encoding": "gzip"},
    )
    assert rgz.status_code == 200 and rgz.headers["etag"] == f'W/"{sha}-gzip"'
    assert (
        client.get(
            cur["links"]["result_json"],
            headers={"if-none-match": rgz.headers["etag"], "accept-encoding": "gzip"},
        ).status_code
        == 304
    )
    assert (
        client.get(
            cur["links"]["result_json"], headers={"if-none-match": rgz.headers["etag"], **identity}
        ).status_code
        == 200
    )
    r200 = client.get(cur["links"]["result_json"], headers={"if-none-match": '"something-else"'})
    assert r200.status_code == 200
    # gzip: compressed on the wire, same document
    raw = httpx.get(
        server.url + cur["links"]["result_json"], headers={"accept-encoding": "gzip"}, timeout=30
    )
    assert raw.headers["content-encoding"] == "gzip"
    with httpx.stream(
        "GET", server.url + cur["links"]["result_json"], headers={"accept-encoding": "gzip"}
    ) as s:
        wire = b"".join(s.iter_raw())
    assert len(wire) < len(rj.content)
    assert gzip.decompress(wire) == rj.content

    # GLB: binary glTF, version 2, length in the header matches
    rg = client.get(f"/v1/jobs/{job['id']}/result", params={"format": "glb"})
    assert rg.status_code == 200 and rg.headers["content-type"] == "model/gltf-binary"
    magic, version, length = struct.unpack("<4sII", rg.content[:12])
    assert magic == b"glTF" and version == 2 and length == len(rg.content)
    assert hashlib.sha256(rg.content).hexdigest() == cur["result"]["files"]["glb"]["sha256"]

    # listed
    listed = client.get("/v1/jobs", params={"limit": 100}).json()
    assert job["id"] in [j["id"] for j in listed["items"]]

    # the upload itself is gone once the job finished; results are there until deleted
    job_dir = server.data_dir / "jobs" / job["id"]  # type: ignore[attr-defined]
    assert {"result.glb", "result.json"} <= {p.name for p in job_dir.iterdir()}
    assert not list(job_dir.glob("scan.*"))
    rd = client.delete(f"/v1/jobs/{job['id']}")
    assert rd.status_code == 204
    assert not job_dir.exists()
    assert_problem(client.get(f"/v1/jobs/{job['id']}"), 404, "job-not-found")
    assert_problem(client.get(f"/v1/jobs/{job['id']}/result"), 404)


def test_problem_documents(
    server: ServerProcess, client: httpx.Client, scans, tmp_path: Path
) -> None:
    # 404: unknown job, unknown route; 405
    assert_problem(client.get("/v1/jobs/0123456789abcdef01234567"), 404, "job-not-found")
    assert_problem(client.get("/v1/nope"), 404, "not-found")
    r405 = client.put("/v1/jobs")
    assert_problem(r405, 405, "method-not-allowed")
    assert {m.strip() for m in r405.headers["allow"].split(",")} >= {"GET", "POST"}
    r405 = client.post("/v1/jobs/0123456789abcdef01234567")
    assert_problem(r405, 405, "method-not-allowed")
    assert {m.strip() for m in r405.headers["allow"].split(",")} >= {"GET", "DELETE"}
    # 415: unsupported file type
    bad = tmp_path / "notes.docx"
    bad.write_bytes(b"PK\x03\x04 not a mesh")
    doc = assert_problem(upload(client, bad), 415, "unsupported-format")
    assert ".docx" in doc["detail"]
    # 415: not multipart at all
    assert_problem(
        client.post("/v1/jobs", content=b"{}", headers={"content-type": "application/json"}), 415
    )
    # 422: a .ply that does not parse, with the parser's reason
    junk = tmp_path / "junk.ply"
    junk.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    doc = assert_problem(upload(client, junk), 422)
    assert doc["type"].rsplit("/", 1)[1] in ("mesh-format", "invalid-mesh")
    # a scan that passes the upload checks but does not parse fails its job, with the same
    # problem document and the user's file name (never the stored file's)
    garbled = tmp_path / "garbled.ply"
    garbled.write_bytes(
        b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float "
        b"y\nproperty float z\n"
        b"element face 1\nproperty list uchar int vertex_indices\nend_header\na b c\n1 "
        b"0 0\n0 1 0\n3 0 1 2\n"
    )
    r = upload(client, garbled, filename="Patient 12 lower.ply")
    assert r.status_code == 202, r.text
    assert r.json()["input"]["n_faces"] == 1 and r.json()["input"]["n_vertices"] == 3
    failed = poll(client, r.json()["id"])
    assert failed["state"] == "failed" and failed["error"]["type"].endswith("/mesh-format"), failed
    assert (
        "Patient 12 lower.ply" in failed["error"]["detail"]
        and "scan.ply" not in failed["error"]["detail"]
    )
    # auth is off on this server: the OpenAPI document declares no bearer scheme
    assert "bearerAuth" not in client.get("/openapi.json").text
    # 422: form validation
    assert_problem(upload(client, scans["tiny"], jaw="middle"), 422, "validation-error")
    assert_problem(upload(client, scans["tiny"], formats="json,obj"), 422, "validation-error")
    assert_problem(client.post("/v1/jobs", files={"jaw": (None, "lower")}), 422, "validation-error")
    assert_problem(client.get("/v1/jobs", params={"limit": 0}), 422, "validation-error")
    assert_problem(client.get("/v1/jobs", params={"cursor": "'; drop table"}), 422)
    # 422: callback to a host outside the allowlist (SSRF guard)
    doc = assert_problem(
        upload(client, scans["tiny"], callback_url="http://169.254.169.254/latest/meta-data"),
        422,
        "callback-not-allowed",
    )
    assert "169.254.169.254" in doc["detail"]
    # 413 by Content-Length: refused before the body is read
    big = tmp_path / "big.ply"
    big.write_bytes(b"ply\n" + b"0" * 2_100_000)
    assert_problem(upload(client, big), 413, "payload-too-large")


def test_413_while_streaming(server: ServerProcess) -> None:
    """A chunked body (no Content-Length) is cut off as soon as it crosses the limit: the
    server answers 413 while the client is still sending, having read ~the limit only."""
    boundary = "xyzboundary"
    head = (
        f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="s.ply"\r\n'
        "Content-Type: application/octet-stream\r\n\r\n"
    ).encode()
    sock = socket.create_connection(("127.0.0.1", server.port), timeout=20)
    sock.sendall(
        (
            "POST /v1/jobs HTTP/1.1\r\nHost: 127.0.0.1\r\nTransfer-Encoding: chunked\r\n"
            f"Content-Type: multipart/form-data; boundary={boundary}\r\n\r\n"
        ).encode()
    )

    def chunk(data: bytes) -> bytes:
        return f"{len(data):x}\r\n".encode() + data + b"\r\n"

    sock.sendall(chunk(head))
    sent = len(head)
    block = b"\x00" * 65536
    answer = b""
    sock.settimeout(0.05)
    # send up to 10x the 2 MB limit, but stop as soon as the server has answered
    while sent < 20_000_000:
        try:
            sock.sendall(chunk(block))
        except (BrokenPipeError, ConnectionResetError):
            break
        sent += len(block)
        try:
            answer += sock.recv(65536)
            if b"\r\n\r\n" in answer:
                break
        except TimeoutError:
            pass
    sock.settimeout(10)
    try:
        while b"\r\n\r\n" not in answer:
            data = sock.recv(65536)
            if not data:
                break
            answer += data
    except (ConnectionResetError, TimeoutError):
        pass
    sock.close()
    assert answer.startswith(b"HTTP/1.1 413"), answer[:200]
    assert b"application/problem+json" in answer.lower()
    assert sent < 6_000_000, f"server let the client send {sent} bytes before answering"


def test_idempotency_key(client: httpx.Client, scans) -> None:
    key = {"Idempotency-Key": f"k-{time.time_ns()}"}
    a = upload(client, scans["tiny"], headers=key)
    b = upload(client, scans["tiny"], headers=key)
    assert a.status_code == 202 and b.status_code == 202
    assert a.json()["id"] == b.json()["id"]
    assert b.headers.get("idempotent-replayed") == "true"
    # same key, different payload (other jaw) -> 422
    doc = assert_problem(
        upload(client, scans["tiny"], jaw="upper", headers=key), 422, "idempotency-key-reused"
    )
    assert doc["job_id"] == a.json()["id"]
    # same key, other file -> 422
    assert_problem(upload(client, scans["small"], headers=key), 422, "idempotency-key-reused")
    # another key -> another job
    c = upload(client, scans["tiny"], headers={"Idempotency-Key": f"other-{time.time_ns()}"})
    assert c.status_code == 202 and c.json()["id"] != a.json()["id"]
    for j in (a.json()["id"], c.json()["id"]):
        assert poll(client, j)["state"] == "succeeded"


def test_callback_signed_and_retried(client: httpx.Client, scans) -> None:
    sink = CallbackSink(script=[500])  # first attempt fails, the retry succeeds
    try:
        r = upload(client, scans["tiny"], callback_url=sink.url)
        assert r.status_code == 202, r.text
        jid = r.json()["id"]
        assert poll(client, jid)["state"] == "succeeded"
        deadline = time.monotonic() + 20
        job = {}
        while time.monotonic() < deadline:
            job = client.get(f"/v1/jobs/{jid}").json()
            if job["callback"]["state"] != "pending":
                break
            time.sleep(0.1)
        assert job["callback"]["state"] == "delivered", job["callback"]
        assert job["callback"]["attempts"] == 2
        assert len(sink.requests) == 2
        req = sink.requests[-1]
        ts = req["headers"]["x-toothseg-timestamp"]
        assert abs(int(ts) - time.time()) < 60
        signed = ts.encode() + b"." + req["body"]  # the timestamp is signed with the body
        expected = "sha256=" + hmac.new(SECRET.encode(), signed, hashlib.sha256).hexdigest()
        assert req["headers"]["x-toothseg-signature"] == expected
        body = json.loads(req["body"])
        assert body["event"] == "job.finished" and body["job"]["id"] == jid
        assert body["job"]["state"] == "succeeded"
    finally:
        sink.close()


def test_cancel_running_job(client: httpx.Client, scans) -> None:
    """Cancel while running: the worker stops at the next stage boundary -> canceled."""
    outcomes = []
    for _ in range(3):
        jid = upload(client, scans["large"]).json()["id"]
        poll(client, jid, until=("running", "succeeded", "failed"), interval_s=0.02)
        r = client.delete(f"/v1/jobs/{jid}")
        if r.status_code == 202:
            assert r.json()["cancel_requested"] is True
            job = poll(client, jid)
            outcomes.append(job["state"])
            if job["state"] == "canceled":
                assert job["result"] is None
                assert_problem(client.get(f"/v1/jobs/{jid}/result"), 409, "job-has-no-result")
                # a DELETE retried on the canceled job answers the same and deletes nothing
                again = client.delete(f"/v1/jobs/{jid}")
                assert again.status_code == 200 and again.json()["state"] == "canceled"
                assert client.get(f"/v1/jobs/{jid}").json()["state"] == "canceled"
                break
        else:
            outcomes.append(f"http {r.status_code}")
    assert "canceled" in outcomes, outcomes


def test_twenty_concurrent_uploads(server: ServerProcess, scans, tmp_path: Path) -> None:
    # 20 distinct scans (different seeds -> different vertex counts) at once
    paths = [
        write_scan(tmp_path / f"c{i}.ply", n_faces=2000 + 40 * i, seed=100 + i) for i in range(20)
    ]

    def go(p: Path) -> tuple[Path, str]:
        with httpx.Client(base_url=server.url, timeout=60) as c:
            r = upload(c, p)
            assert r.status_code == 202, r.text
            return p, r.json()["id"]

    with cf.ThreadPoolExecutor(20) as ex:
        submitted = list(ex.map(go, paths))
    assert len({jid for _, jid in submitted}) == 20
    with httpx.Client(base_url=server.url, timeout=60) as c:
        for p, jid in submitted:
            job = poll(c, jid, timeout_s=180, interval_s=0.25)
            assert job["state"] == "succeeded", job.get("problem", job)
            assert job["input"]["sha256"] == hashlib.sha256(p.read_bytes()).hexdigest()
            labels = c.get(f"/v1/jobs/{jid}/result").json()["labels"]
            assert len(labels) == job["input"]["n_vertices"]
        sizes = {
            job_n
            for job_n in (
                c.get(f"/v1/jobs/{jid}").json()["input"]["n_vertices"] for _, jid in submitted
            )
        }
        assert len(sizes) > 10  # each job answered with its own scan's labels


def test_list_pagination(client: httpx.Client) -> None:
    ids, cursor = [], None
    while True:
        page = client.get(
            "/v1/jobs", params={"limit": 3, **({"cursor": cursor} if cursor else {})}
        ).json()
        ids += [j["id"] for j in page["items"]]
        assert len(page["items"]) <= 3
        cursor = page["next_cursor"]
        if not cursor:
            break
        assert page["links"]["next"].endswith(f"cursor={cursor}")
    assert ids == sorted(ids, reverse=True) and len(ids) == len(set(ids)) and len(ids) >= 3
    succeeded = client.get("/v1/jobs", params={"state": "succeeded", "limit": 1000}).json()["items"]
    assert succeeded and all(j["state"] == "succeeded" for j in succeeded)


def test_health_and_metrics(client: httpx.Client) -> None:
    assert client.get("/livez").json()["status"] == "ok"
    ready = client.get("/readyz")
    assert ready.status_code == 200, ready.text
    assert all(c["ok"] for c in ready.json()["checks"].values())
    text = client.get("/metrics").text
    assert 'toothseg_jobs{state="succeeded"}' in text
    assert "toothseg_queue_depth" in text
    assert 'toothseg_stage_duration_seconds_count{stage="parameterize"}' in text
    up = [ln for ln in text.splitlines() if ln.startswith("toothseg_upload_bytes_total")]
    assert up and float(up[0].split()[-1]) > 0
    n_succ = float(
        next(
            ln for ln in text.splitlines() if ln.startswith('toothseg_jobs{state="succeeded"}')
        ).split()[-1]
    )
    listed = client.get("/v1/jobs", params={"state": "succeeded", "limit": 1000}).json()["items"]
    assert n_succ == len(listed)


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")
def test_workers_run_below_the_api_priority(
    server: ServerProcess, client: httpx.Client, scans: dict[str, Path]
) -> None:
    # a job has run, so the worker child has started and loaded the model
    resp = upload(client, scans["tiny"])
    assert resp.status_code == 202, resp.text
    assert poll(client, resp.json()["id"])["state"] == "succeeded"
    api = server.proc.pid
    # the worker children are the ones holding the model; the API keeps its own priority
    niced = [k for k in children_of(api) if nice_of(k) > nice_of(api)]
    assert niced, "no worker process with a higher nice value than the API"
    for k in niced:
        assert nice_of(k) == min(19, nice_of(api) + 10)
