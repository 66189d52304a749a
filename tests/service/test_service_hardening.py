"""The probes of issue 15 against a real `toothseg serve` (uvicorn + embedded store) on 127.0.0.1:
authentication before the body, per-route body limits, slow headers and bodies, the connection
cap, malformed requests, tenancy with an admin key, callbacks of jobs canceled while queued,
atomic queue admission, and upload face counting in bounded memory."""

from __future__ import annotations

import concurrent.futures as cf
import json
import os
import socket
import time
from pathlib import Path

import httpx
import pytest

from toothseg_jobs.callbacks import verify
from toothseg_jobs.settings import hash_api_key
from toothseg_service.testing import (
    CallbackSink,
    ServerProcess,
    model_for_tests,
    upload,
    write_scan,
)

KEY_A, KEY_B, KEY_ADMIN = (
    "tenant-a-key-0123456789",
    "tenant-b-key-0123456789",
    "ops-admin-key-0123456789",
)
SECRET = "hardening-callback-secret"


def assert_problem(r: httpx.Response, status: int, code: str | None = None) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json"), r.headers
    doc = r.json()
    assert doc["status"] == status and isinstance(doc["detail"], str) and doc["detail"]
    if code is not None:
        assert doc["type"].endswith("/" + code), doc
    return doc


def raw_answer(sock: socket.socket, timeout_s: float = 10.0) -> bytes:
    """Everything the server sends until it closes or goes quiet for ``timeout_s``."""
    sock.settimeout(timeout_s)
    out = b""
    try:
        while True:
            data = sock.recv(65536)
            if not data:
                break
            out += data
            if b"\r\n\r\n" in out:
                head, _, body = out.partition(b"\r\n\r\n")
                length = [
                    ln for ln in head.lower().split(b"\r\n") if ln.startswith(b"content-length:")
                ]
                if length and len(body) >= int(length[0].split(b":")[1]):
                    break
    except (TimeoutError, ConnectionResetError):
        pass
    return out


def problem_of(answer: bytes) -> tuple[int, dict]:
    head, _, body = answer.partition(b"\r\n\r\n")
    status = int(head.split(b" ")[1])
    assert b"content-type: application/problem+json" in head.lower(), head
    return status, json.loads(body)


def open_fds(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


@pytest.fixture(scope="module")
def sink():
    s = CallbackSink()
    yield s
    s.close()


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory):
    d = tmp_path_factory.mktemp("hardening")
    srv = ServerProcess(
        {
            "TOOTHSEG_DATA_DIR": d / "data",
            "TOOTHSEG_MODEL_PATH": model_for_tests(d),
            "TOOTHSEG_WORKERS": 0,  # jobs stay queued: what is tested here happens before a worker
            "TOOTHSEG_AUTH_ENABLED": "true",
            "TOOTHSEG_API_KEYS": f"{hash_api_key(KEY_A)},{hash_api_key(KEY_B)}",
            "TOOTHSEG_ADMIN_API_KEYS": hash_api_key(KEY_ADMIN),
            "TOOTHSEG_MAX_UPLOAD_BYTES": 4_000_000,
            "TOOTHSEG_MAX_FACES": 100_000,
            "TOOTHSEG_HEADER_TIMEOUT_S": 1.0,
            "TOOTHSEG_BODY_TIMEOUT_S": 1.0,
            "TOOTHSEG_MIN_UPLOAD_BYTES_PER_S": 2000,
            "TOOTHSEG_MAX_CONNECTIONS": 40,
            "TOOTHSEG_CALLBACK_ALLOWLIST": "127.0.0.1",
            "TOOTHSEG_CALLBACK_SECRET": SECRET,
            "TOOTHSEG_CALLBACK_BACKOFF_S": 0.2,
            "TOOTHSEG_WORKER_HEARTBEAT_S": 0.5,
        },
        d / "server.log",
    )
    srv.data_dir = d / "data"  # type: ignore[attr-defined]
    srv.start(wait_ready=False)
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def scan(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_scan(tmp_path_factory.mktemp("scan") / "lower.ply", n_faces=3000, seed=3)


def client(server: ServerProcess, key: str | None) -> httpx.Client:
    headers = {"Authorization": f"Bearer {key}"} if key else {}
    return httpx.Client(base_url=server.url, timeout=30, headers=headers)


def connect(server: ServerProcess) -> socket.socket:
    return socket.create_connection(("127.0.0.1", server.port), timeout=10)


# --------------------------------------------------------------------------- item 1


def test_auth_runs_before_the_body_is_read(server: ServerProcess) -> None:
    """A 63 MB JSON body without a key gets 401 after the headers, its body unread."""
    pid = server.proc.pid  # type: ignore[union-attr]
    before = rss_mb(pid)
    for auth in ("", "Authorization: Bearer wrong-key\r\n"):
        sock = connect(server)
        sock.sendall(
            (
                f"POST /v1/meshes/0123456789abcdef01234567/partitions HTTP/1.1\r\nHost: x\r\n{auth}"
                "Content-Type: application/json\r\nContent-Length: 63000000\r\n\r\n"
            ).encode()
            + b'{"points": ['
            + b"[1.0, 2.0, 3.0], " * 10000
        )
        status, doc = problem_of(
            raw_answer(sock, timeout_s=10)
        )  # 62 MB never sent: no wait for them
        sock.close()
        assert status == 401 and doc["type"].endswith("/unauthorized")
    assert rss_mb(pid) - before < 50


def test_content_length_over_the_route_limit_is_refused_unread(server: ServerProcess) -> None:
    for path, cl in (
        ("/v1/meshes/0123456789abcdef01234567/partitions", 2147483648),
        ("/v1/meshes/0123456789abcdef01234567/partitions", 1024 * 1024 + 1),
        ("/v1/jobs", 4_000_001),
    ):
        sock = connect(server)
        sock.sendall(
            (
                f"POST {path} HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {KEY_A}\r\n"
                f"Content-Type: application/json\r\nContent-Length: {cl}\r\n\r\n"
            ).encode()
        )
        status, doc = problem_of(raw_answer(sock))
        sock.close()
        assert status == 413 and doc["type"].endswith("/payload-too-large"), doc
    # the labels route has its own, larger limit: 2 MB of JSON reaches the route (unknown mesh: 422)
    with client(server, KEY_A) as c:
        body = {"teeth": [{"fdi": 44, "vertices": list(range(250_000))}]}
        r = c.put("/v1/meshes/0123456789abcdef01234567/labels", json=body)
        assert len(r.request.content) > 1024 * 1024
        assert_problem(r, 422, "mesh-not-found")
        big = c.post(
            "/v1/meshes/0123456789abcdef01234567/partitions",
            content=json.dumps(body).encode(),
            headers={"content-type": "application/json"},
        )
        assert_problem(big, 413, "payload-too-large")


def test_json_body_is_cut_off_while_streaming(server: ServerProcess) -> None:
    """A chunked JSON body (no Content-Length) gets 413 once it crosses 1 MiB."""
    sock = connect(server)
    sock.sendall(
        (
            f"POST /v1/meshes/0123456789abcdef01234567/partitions HTTP/1.1\r\nHost: x\r\n"
            f"Authorization: Bearer {KEY_A}\r\nContent-Type: application/json\r\n"
            "Transfer-Encoding: chunked\r\n\r\n"
        ).encode()
    )
    block = b" " * 65536
    sent, answer = 0, b""
    sock.settimeout(0.05)
    while sent < 20_000_000 and b"\r\n\r\n" not in answer:
        try:
            sock.sendall(f"{len(block):x}\r\n".encode() + block + b"\r\n")
            sent += len(block)
        except (BrokenPipeError, ConnectionResetError):
            break
        try:
            answer += sock.recv(65536)
        except TimeoutError:
            pass
    answer += raw_answer(sock, timeout_s=5)
    sock.close()
    status, doc = problem_of(answer)
    assert status == 413 and doc["max_body_bytes"] == 1024 * 1024
    assert sent < 4_000_000, f"the server let {sent} bytes through"


@pytest.mark.parametrize("value", ["-1", "abc", "1, 2", "+5"])
def test_malformed_content_length_is_a_problem_document(server: ServerProcess, value: str) -> None:
    sock = connect(server)
    sock.sendall(f"POST /v1/jobs HTTP/1.1\r\nHost: x\r\nContent-Length: {value}\r\n\r\n".encode())
    status, doc = problem_of(raw_answer(sock))
    sock.close()
    assert status == 400 and doc["type"].endswith("/bad-request")


# --------------------------------------------------------------------------- item 2


def test_half_sent_headers_are_timed_out_and_closed(server: ServerProcess) -> None:
    pid = server.proc.pid  # type: ignore[union-attr]
    base = open_fds(pid)
    socks = [connect(server) for _ in range(30)]
    for s in socks:
        s.sendall(b"GET /livez HTTP/1.1\r\nHost: x\r\nX-Slow: ")
    answers = [raw_answer(s, timeout_s=15) for s in socks]
    for a in answers:
        status, doc = problem_of(a)
        assert status == 408 and doc["type"].endswith("/request-timeout")
    for s in socks:
        assert s.recv(10) == b""  # closed by the server
        s.close()
    time.sleep(0.3)
    assert open_fds(pid) <= base + 2


def test_slow_and_stalled_bodies_get_408(server: ServerProcess) -> None:
    head = (
        f"POST /v1/jobs HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {KEY_A}\r\n"
        "Content-Type: multipart/form-data; boundary=bnd\r\nContent-Length: 100000\r\n\r\n"
    ).encode()
    part = b'--bnd\r\nContent-Disposition: form-data; name="file"; filename="s.ply"\r\n\r\nply\n'
    # stalled: nothing after the first bytes
    sock = connect(server)
    sock.sendall(head + part)
    status, doc = problem_of(raw_answer(sock, timeout_s=15))
    sock.close()
    assert status == 408 and "sent nothing" in doc["detail"]
    # trickling at ~4 bytes/s, under the 2000 bytes/s minimum
    sock = connect(server)
    sock.sendall(head + part)
    sock.settimeout(0.25)
    answer, t0 = b"", time.monotonic()
    while time.monotonic() - t0 < 30 and not answer:
        try:
            sock.sendall(b"0 ")
        except (BrokenPipeError, ConnectionResetError):
            break
        try:
            answer = sock.recv(65536)
        except TimeoutError:
            pass
    answer += raw_answer(sock, timeout_s=5)
    sock.close()
    status, doc = problem_of(answer)
    assert status == 408 and "minimum" in doc["detail"]


def test_connection_cap(server: ServerProcess) -> None:
    socks = [connect(server) for _ in range(50)]
    try:
        refused = 0
        for s in socks[40:]:
            status, doc = problem_of(raw_answer(s, timeout_s=0.9))  # before the 1 s header timeout
            assert status == 503 and doc["type"].endswith("/too-many-connections")
            refused += 1
        assert refused == 10
    finally:
        for s in socks:
            s.close()
    time.sleep(0.3)
    with client(server, None) as c:
        assert c.get("/livez").status_code == 200


# --------------------------------------------------------------------------- item 5


def test_tenancy_each_key_sees_its_own_jobs_admin_sees_all(
    server: ServerProcess, scan: Path
) -> None:
    with client(server, KEY_A) as a, client(server, KEY_B) as b, client(server, KEY_ADMIN) as adm:
        ja = upload(a, scan, filename="patient-a.ply").json()["id"]
        jb = upload(b, scan, filename="patient-b.ply").json()["id"]
        with open(scan, "rb") as fh:
            ma = a.post("/v1/meshes", files={"file": ("mesh-a.ply", fh)}).json()["id"]
        for path in (
            f"/v1/jobs/{ja}",
            f"/v1/jobs/{ja}/result",
            f"/v1/meshes/{ma}",
            f"/v1/jobs/{ma}",
        ):
            assert_problem(b.get(path), 404)
        assert_problem(b.delete(f"/v1/jobs/{ja}"), 404)
        assert_problem(
            b.post(f"/v1/meshes/{ma}/partitions", json={"points": [[0, 0, 0], [1, 1, 1]]}),
            422,
            "mesh-not-found",
        )
        assert_problem(b.get(f"/v1/meshes/{ma}/labels"), 422, "mesh-not-found")
        listed_b = b.get("/v1/jobs", params={"limit": 100}).json()["items"]
        assert jb in [j["id"] for j in listed_b] and ja not in [j["id"] for j in listed_b]
        assert all(j["input"]["filename"] == "patient-b.ply" for j in listed_b)
        listed_a = {j["id"] for j in a.get("/v1/jobs", params={"limit": 100}).json()["items"]}
        assert {ja, ma} <= listed_a and jb not in listed_a
        assert a.get(f"/v1/jobs/{ja}").status_code == 200
        # the admin key sees and manages every tenant's jobs
        listed = {j["id"] for j in adm.get("/v1/jobs", params={"limit": 100}).json()["items"]}
        assert {ja, jb, ma} <= listed
        assert adm.get(f"/v1/jobs/{jb}").json()["input"]["filename"] == "patient-b.ply"
        r = adm.delete(f"/v1/jobs/{jb}")
        assert r.status_code == 200 and r.json()["state"] == "canceled"
        # the same Idempotency-Key from two tenants makes two jobs
        key = {"Idempotency-Key": f"same-{time.time_ns()}"}
        assert (
            upload(a, scan, headers=key).json()["id"] != upload(b, scan, headers=key).json()["id"]
        )
        # metrics stay aggregate
        text = adm.get("/metrics").text
        queued = float(
            next(
                ln for ln in text.splitlines() if ln.startswith('toothseg_jobs{state="queued"}')
            ).split()[-1]
        )
        assert queued == len(
            adm.get("/v1/jobs", params={"state": "queued", "limit": 100}).json()["items"]
        )


# --------------------------------------------------------------------------- items 7, 10


def test_job_canceled_while_queued_sends_one_signed_callback(
    server: ServerProcess, scan: Path, sink
) -> None:
    with client(server, KEY_A) as a:
        r = upload(a, scan, callback_url=sink.url)
        assert r.status_code == 202, r.text
        jid = r.json()["id"]
        assert r.json()["callback"]["state"] == "pending"
        assert a.delete(f"/v1/jobs/{jid}").json()["state"] == "canceled"
        again = a.delete(f"/v1/jobs/{jid}")  # a retried DELETE: same answer, nothing deleted
        assert again.status_code == 200 and again.json()["state"] == "canceled"
        deadline = time.monotonic() + 20
        while (
            time.monotonic() < deadline
            and a.get(f"/v1/jobs/{jid}").json()["callback"]["state"] == "pending"
        ):
            time.sleep(0.1)
        job = a.get(f"/v1/jobs/{jid}").json()
        assert job["callback"]["state"] == "delivered", job["callback"]
        time.sleep(1.5)  # several pump ticks later: still exactly one
        mine = [q for q in sink.requests if json.loads(q["body"])["job"]["id"] == jid]
        assert len(mine) == 1
        q = mine[0]
        assert json.loads(q["body"])["job"]["state"] == "canceled"
        assert verify(
            q["body"],
            q["headers"]["x-toothseg-timestamp"],
            q["headers"]["x-toothseg-signature"],
            SECRET,
        )


def test_small_ones(server: ServerProcess, scan: Path) -> None:
    with client(server, None) as anon, client(server, KEY_A) as a:
        ready = anon.get("/readyz")  # not ready (no worker), but no path of the server in it
        assert str(server.data_dir) not in ready.text and "/tmp" not in ready.text  # type: ignore[attr-defined]
        doc = anon.get("/openapi.json").json()
        assert "bearerAuth" in doc["components"]["securitySchemes"]
        assert doc["paths"]["/v1/jobs"]["post"]["security"] == [{"bearerAuth": []}]
        # a broken upload is named by the user's file name, not the temporary file's
        bad = scan.parent / "broken.ply"
        bad.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_head")
        with open(bad, "rb") as fh:
            r = a.post("/v1/jobs", files={"file": ("Patient 7 lower.ply", fh)})
        d = assert_problem(r, 422, "mesh-format")
        assert "Patient 7 lower.ply" in d["detail"] and "upload-" not in d["detail"]


# --------------------------------------------------------------------------- item 3


def test_upload_face_count_is_triangles_not_lines(server: ServerProcess, tmp_path: Path) -> None:
    """One OBJ face line with 200k corners is 199,998 triangles: over TOOTHSEG_MAX_FACES=100000."""
    corners = 200_000
    obj = tmp_path / "fan.obj"
    with open(obj, "wb") as fh:
        for i in range(corners):
            fh.write(b"v %d %d 0\n" % (i % 400, i // 400))
        fh.write(b"f " + b" ".join(str(i + 1).encode() for i in range(corners)) + b"\n")
    assert obj.stat().st_size < 4_000_000
    with client(server, KEY_A) as a:
        d = assert_problem(upload(a, obj), 422, "mesh-too-large")
        assert "199998" in d["detail"] and "fan.obj" in d["detail"]
        # a binary PLY that declares more faces than the limit, and one whose polygons triangulate
        # past it
        ply = tmp_path / "many.ply"
        ply.write_bytes(
            b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n"
            b"property float y\nproperty float z\nelement face 200000\n"
            b"property list uchar int vertex_indices\nend_header\n" + bytes(36)
        )
        assert_problem(upload(a, ply), 422, "mesh-too-large")
        quads = tmp_path / "quads.ply"
        n = 60_000  # 60k hexagons = 240k triangles
        quads.write_bytes(
            b"ply\nformat binary_little_endian 1.0\nelement vertex 6\nproperty float "
            b"x\nproperty float y\n"
            + b"property float z\nelement face %d\nproperty list uchar int "
            b"vertex_indices\nend_header\n" % n + bytes(72) + (bytes([6]) + bytes(24)) * n
        )
        d = assert_problem(upload(a, quads), 422, "mesh-too-large")
        assert "240000" in d["detail"]


# --------------------------------------------------------------------------- item 6


def test_queue_admission_is_atomic_over_http(tmp_path: Path, scan: Path) -> None:
    srv = ServerProcess(
        {
            "TOOTHSEG_DATA_DIR": tmp_path / "data",
            "TOOTHSEG_WORKERS": 0,
            "TOOTHSEG_MAX_QUEUE_DEPTH": 5,
            "TOOTHSEG_MODEL_PATH": model_for_tests(tmp_path),
        },
        tmp_path / "queue.log",
    )
    srv.start(wait_ready=False)
    try:

        def go(i: int) -> int:
            with httpx.Client(base_url=srv.url, timeout=60) as c:
                return upload(c, scan, filename=f"s{i}.ply").status_code

        with cf.ThreadPoolExecutor(20) as ex:
            codes = list(ex.map(go, range(20)))
        assert codes.count(202) == 5 and codes.count(503) == 15, codes
        with httpx.Client(base_url=srv.url, timeout=30) as c:
            assert len(c.get("/v1/jobs", params={"state": "queued"}).json()["items"]) == 5
            assert "bearerAuth" not in c.get("/openapi.json").text  # auth off: none declared
    finally:
        srv.stop()
