"""Interactive partition over HTTP (embedded mode): real uvicorn subprocess, real worker
process, real pre-computation, clicks taken from the synthetic jaw's exact labels."""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from meshes import gap_point

from toothseg.eval.synthetic import SyntheticJaw, make_jaw
from toothseg_service.testing import ServerProcess, model_for_tests, poll, upload, write_scan

N_FACES, SEED = 12000, 0


def assert_problem(r: httpx.Response, status: int, code: str | None = None) -> dict[str, Any]:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json"), r.headers
    doc = r.json()
    assert doc["status"] == status
    assert isinstance(doc["detail"], str) and doc["detail"]
    if code is not None:
        assert doc["type"] == f"https://toothseg.dev/problems/{code}", doc
    return doc


def upload_mesh(client: httpx.Client, path: Path, **fields: str) -> httpx.Response:
    with open(path, "rb") as fh:
        return client.post(
            "/v1/meshes", files={"file": (path.name, fh, "application/octet-stream")}, data=fields
        )


def poll_mesh(client: httpx.Client, mesh_id: str, timeout_s: float = 90.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    doc: dict[str, Any] = {}
    while time.monotonic() < deadline:
        r = client.get(f"/v1/meshes/{mesh_id}")
        assert r.status_code == 200, r.text
        doc = r.json()
        if doc["state"] in ("succeeded", "failed", "canceled"):
            return doc
        time.sleep(0.1)
    raise TimeoutError(f"mesh {mesh_id} still {doc.get('state')}")


@pytest.fixture(scope="module")
def jaw() -> SyntheticJaw:
    return make_jaw(jaw="lower", n_faces=N_FACES, seed=SEED)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory):
    d = tmp_path_factory.mktemp("meshes")
    srv = ServerProcess(
        {
            "TOOTHSEG_DATA_DIR": d / "data",
            "TOOTHSEG_MODEL_PATH": model_for_tests(d),
            "TOOTHSEG_WORKERS": 1,
        },
        d / "server.log",
    )
    srv.data_dir = d / "data"  # type: ignore[attr-defined]
    srv.scan = write_scan(d / "lower.ply", n_faces=N_FACES, seed=SEED)  # type: ignore[attr-defined]
    srv.start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def client(server: ServerProcess):
    with httpx.Client(base_url=server.url, timeout=60.0) as c:
        yield c


@pytest.fixture(scope="module")
def mesh(server: ServerProcess, client: httpx.Client) -> dict[str, Any]:
    r = upload_mesh(client, server.scan, jaw="lower")  # type: ignore[attr-defined]
    assert r.status_code == 202, r.text
    created = r.json()
    assert created["kind"] == "mesh" and created["state"] == "queued" and created["formats"] == []
    assert r.headers["location"] == f"/v1/meshes/{created['id']}"
    assert int(r.headers["retry-after"]) >= 1
    done = poll_mesh(client, created["id"])
    assert done["state"] == "succeeded", done
    return done


def test_mesh_job_precomputes_the_context(
    server: ServerProcess, client: httpx.Client, mesh, jaw
) -> None:
    res = mesh["result"]
    assert res["n_vertices"] == len(jaw.mesh.vertices) == mesh["input"]["n_vertices"]
    assert res["n_faces"] == len(jaw.mesh.faces)
    assert res["jaw"] == "lower"
    assert all(31 <= t <= 48 for t in res["auto_teeth"])
    assert (res["auto_error"] is None) == bool(res["auto_teeth"])
    path = server.data_dir / "jobs" / mesh["id"] / "partition.npz"  # type: ignore[attr-defined]
    blob = path.read_bytes()
    assert res["context"] == {"bytes": len(blob), "sha256": hashlib.sha256(blob).hexdigest()}
    assert not list(path.parent.glob("scan.*"))  # the upload is gone, the context stays
    assert {"prepare_partition", "write"} <= set(mesh["timings_ms"])
    assert mesh["links"]["partitions"] == f"/v1/meshes/{mesh['id']}/partitions"
    # the same store as /v1/jobs: listed there with its kind, and reachable by id
    listed = client.get("/v1/jobs", params={"limit": 100}).json()["items"]
    assert [j["kind"] for j in listed if j["id"] == mesh["id"]] == ["mesh"]
    assert client.get(f"/v1/jobs/{mesh['id']}").json()["kind"] == "mesh"
    # a mesh has no segmentation result files
    assert_problem(client.get(f"/v1/jobs/{mesh['id']}/result"), 404, "format-not-requested")


def test_two_clicks_cut_off_the_tooth(client: httpx.Client, mesh, jaw) -> None:
    n = len(jaw.mesh.vertices)
    url = f"/v1/meshes/{mesh['id']}/partitions"
    caches = []
    for left, tooth, right in ((45, 44, 43), (43, 42, 41), (32, 33, 34)):
        body = {"points": [gap_point(jaw, left, tooth), gap_point(jaw, tooth, right)]}
        r = client.post(url, json=body)
        assert r.status_code == 200, r.text
        caches.append(r.headers["x-context-cache"])
        doc = r.json()
        assert set(doc) == {
            "boundary",
            "vertices",
            "fdi",
            "elapsed_ms",
            "level",
            "refined_lingual",
            "confidence",
            "checks_failed",
        }
        assert 0.0 <= doc["confidence"] <= 1.0 and isinstance(doc["checks_failed"], list)
        ids = np.asarray(doc["vertices"])
        assert ids.size > 20 and ids.min() >= 0 and ids.max() < n
        assert len(np.unique(ids)) == ids.size
        inside = float((jaw.labels[ids] == tooth).mean())
        assert inside > 0.6, (tooth, inside)
        loop = np.asarray(doc["boundary"], dtype=float)
        assert loop.ndim == 2 and loop.shape[1] == 3 and len(loop) >= 6
        # the boundary runs around the tooth: every point near one of its vertices
        tv = jaw.mesh.vertices[jaw.labels == tooth]
        near = np.min(np.linalg.norm(loop[:, None, :] - tv[None, :, :], axis=2), axis=1)
        assert np.median(near) < 1.5
        assert doc["fdi"] in (0, *mesh["result"]["auto_teeth"])
        assert doc["refined_lingual"] is False and doc["elapsed_ms"] > 0
    # the first click pair loaded the context from the shared storage, the others reused it
    assert caches == ["miss", "hit", "hit"]
    # the lingual refinement is a flag of the same request
    body = {"points": [gap_point(jaw, 47, 46), gap_point(jaw, 46, 45)], "refine_lingual": True}
    r = client.post(url, json=body)
    assert r.status_code == 200, r.text
    doc = r.json()
    assert isinstance(doc["refined_lingual"], bool)
    assert (jaw.labels[np.asarray(doc["vertices"])] == 46).mean() > 0.6
    # a third click inside the tooth is held on it (issue 17)
    tv = np.flatnonzero(jaw.labels == 44)
    top = int(tv[np.argmax(jaw.mesh.vertices[tv] @ np.asarray(jaw.occlusal))])
    body = {
        "points": [gap_point(jaw, 45, 44), gap_point(jaw, 44, 43)],
        "inside": jaw.mesh.vertices[top].tolist(),
    }
    r = client.post(url, json=body)
    assert r.status_code == 200, r.text
    doc = r.json()
    assert (
        top in set(doc["vertices"]) and (jaw.labels[np.asarray(doc["vertices"])] == 44).mean() > 0.6
    )


def test_bad_clicks_and_bodies_are_422(client: httpx.Client, mesh, jaw) -> None:
    url = f"/v1/meshes/{mesh['id']}/partitions"
    a, b = gap_point(jaw, 45, 44), gap_point(jaw, 44, 43)
    up = np.asarray(jaw.occlusal) * 20.0
    cases = {
        "off the mesh": [list(np.asarray(a) + up), b],
        "too far apart": [gap_point(jaw, 46, 45), gap_point(jaw, 43, 42)],
        "same gap": [a, list(np.asarray(a) + 0.05)],
        "across the arch": [gap_point(jaw, 45, 44), gap_point(jaw, 35, 34)],
    }
    assert np.linalg.norm(np.subtract(*cases["too far apart"])) > 16.0
    for name, pts in cases.items():
        doc = assert_problem(client.post(url, json={"points": pts}), 422, "invalid-clicks")
        assert "click" in doc["detail"], (name, doc)
    # a third click off the mesh is an invalid click too
    doc = assert_problem(
        client.post(url, json={"points": [a, b], "inside": list(np.asarray(a) + up)}),
        422,
        "invalid-clicks",
    )
    assert "inside" in doc["detail"]
    # malformed bodies: pydantic's reasons, as problem documents
    malformed: list[Any] = [
        {"points": [a]},
        {"points": [a, b, a]},
        {"points": [a[:2], b[:2]]},
        {"points": [["x", 1, 2], b]},
        {"points": [a, b], "refine_lingual": "maybe"},
        {"points": [a, b], "refine_lingual": "yes"},  # no string coercion (issue 15, item 10)
        {"points": [a, b], "refine_lingual": 1},
        {"points": [[str(a[0]), a[1], a[2]], b]},
        {"points": [[True, a[1], a[2]], b]},
        {"points": [a, b], "colour": "red"},
        {"points": [a, b], "inside": a, "outside": b},
        {"points": [a, b], "inside": [1, 2]},
        {"points": [a, b], "outside": ["x", 1, 2]},
        {},
        [a, b],
    ]
    for body in malformed:
        doc = assert_problem(client.post(url, json=body), 422, "validation-error")
        assert doc["errors"], body
    for raw in (
        b'{"points": [[NaN, 0, 0], [1, 2, 3]]}',
        b'{"points": [[1e999, 0, 0], [1, 2, 3]]}',
        b"not json",
    ):
        assert_problem(
            client.post(url, content=raw, headers={"content-type": "application/json"}), 422
        )
    # unknown mesh ids: 422 with a reason (the choice), never 404 or 500
    for mid in ("0123456789abcdef01234567", "nope", "ZZZ"):
        doc = assert_problem(
            client.post(f"/v1/meshes/{mid}/partitions", json={"points": [a, b]}),
            422,
            "mesh-not-found",
        )
        assert mid in doc["detail"]
    assert_problem(client.get("/v1/meshes/0123456789abcdef01234567"), 404, "mesh-not-found")


def test_a_segmentation_job_is_not_a_mesh(
    server: ServerProcess, client: httpx.Client, jaw, tmp_path: Path
) -> None:
    scan = write_scan(tmp_path / "tiny.ply", n_faces=3000, seed=5)
    jid = upload(client, scan).json()["id"]
    assert poll(client, jid)["state"] == "succeeded"
    assert client.get(f"/v1/jobs/{jid}").json()["kind"] == "segment"
    doc = assert_problem(
        client.post(f"/v1/meshes/{jid}/partitions", json={"points": [[0, 0, 0], [1, 1, 1]]}),
        422,
        "mesh-not-found",
    )
    assert "segmentation job" in doc["detail"]
    assert_problem(client.get(f"/v1/meshes/{jid}"), 404, "mesh-not-found")
    assert_problem(
        client.put(f"/v1/meshes/{jid}/labels", json={"teeth": []}), 422, "mesh-not-found"
    )


def test_upload_errors_match_jobs(
    client: httpx.Client, server: ServerProcess, tmp_path: Path
) -> None:
    bad = tmp_path / "notes.docx"
    bad.write_bytes(b"PK\x03\x04 not a mesh")
    assert_problem(upload_mesh(client, bad), 415, "unsupported-format")
    doc = assert_problem(upload_mesh(client, server.scan, formats="json"), 422, "validation-error")  # type: ignore[attr-defined]
    assert "'formats'" in doc["detail"]
    assert_problem(upload_mesh(client, server.scan, jaw="middle"), 422, "validation-error")  # type: ignore[attr-defined]
    junk = tmp_path / "junk.ply"
    junk.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    assert upload_mesh(client, junk).status_code == 422


def test_failed_mesh_is_409_with_its_error(client: httpx.Client, tmp_path: Path) -> None:
    import trimesh

    sphere = tmp_path / "ball.ply"
    sphere.write_bytes(trimesh.creation.icosphere(3, radius=12.0).export(file_type="ply"))
    r = upload_mesh(client, sphere)
    assert r.status_code == 202, r.text  # it parses; the worker finds it is no jaw
    done = poll_mesh(client, r.json()["id"])
    assert done["state"] == "failed" and done["error"]["type"].endswith("/not-a-jaw"), done
    doc = assert_problem(
        client.post(
            f"/v1/meshes/{done['id']}/partitions", json={"points": [[0, 0, 12], [0, 5, 11]]}
        ),
        409,
        "mesh-failed",
    )
    assert doc["job_error"]["type"].endswith("/not-a-jaw")
    assert "failed" in doc["detail"]


def test_labels_merge_overlap_and_get(
    server: ServerProcess, client: httpx.Client, mesh, jaw
) -> None:
    mid = mesh["id"]
    n = len(jaw.mesh.vertices)
    assert_problem(client.get(f"/v1/meshes/{mid}/labels"), 404, "labels-not-found")
    parts = {}
    for left, tooth, right in ((45, 44, 43), (43, 42, 41)):
        r = client.post(
            f"/v1/meshes/{mid}/partitions",
            json={"points": [gap_point(jaw, left, tooth), gap_point(jaw, tooth, right)]},
        )
        assert r.status_code == 200, r.text
        parts[tooth] = r.json()["vertices"]
    teeth = [{"fdi": t, "vertices": v} for t, v in parts.items()]

    # over all gum: exactly the two given teeth
    r = client.put(f"/v1/meshes/{mid}/labels", json={"teeth": teeth, "keep_automatic": False})
    assert r.status_code == 200, r.text
    summary = r.json()
    assert (
        summary["fdi"] == [42, 44]
        and summary["n_teeth"] == 2
        and summary["interactive"] == [42, 44]
    )
    saved = client.get(f"/v1/meshes/{mid}/labels")
    assert saved.status_code == 200 and saved.headers["content-type"].startswith("application/json")
    assert hashlib.sha256(saved.content).hexdigest() == summary["sha256"]
    doc = saved.json()
    labels = np.asarray(doc["labels"])
    assert labels.shape == (n,) and doc["jaw"] == "lower"
    for t, ids in parts.items():
        assert (labels[ids] == t).all()
    assert set(np.unique(labels).tolist()) == {0, 42, 44}
    assert int((labels > 0).sum()) == len(parts[42]) + len(parts[44])
    inst = np.asarray(doc["instances"])
    assert set(np.unique(inst[labels == 42]).tolist()) == {1} and set(
        np.unique(inst[labels == 44]).tolist()
    ) == {2}
    assert (inst[labels == 0] == 0).all()
    on_disk = server.data_dir / "jobs" / mid / "labels.json"  # type: ignore[attr-defined]
    assert json.loads(on_disk.read_text()) == doc

    # over the automatic labels: the given teeth replace theirs, the other automatic teeth stay
    r = client.put(f"/v1/meshes/{mid}/labels", json={"teeth": teeth})
    assert r.status_code == 200, r.text
    merged = np.asarray(client.get(f"/v1/meshes/{mid}/labels").json()["labels"])
    for t, ids in parts.items():
        assert (merged[ids] == t).all()
        assert set(np.flatnonzero(merged == t).tolist()) == set(ids)
    others = set(mesh["result"]["auto_teeth"]) - {42, 44}
    assert others <= set(np.unique(merged).tolist())

    # overlapping teeth, bad FDI numbers, out-of-range ids: 422, and the saved labels stay
    before = client.get(f"/v1/meshes/{mid}/labels").content
    overlap = [{"fdi": 44, "vertices": parts[44]}, {"fdi": 45, "vertices": parts[44][:10]}]
    doc = assert_problem(client.put(f"/v1/meshes/{mid}/labels", json={"teeth": overlap}), 422)
    assert "overlap" in doc["detail"]
    for bad in (
        [{"fdi": 19, "vertices": [1, 2]}],
        [{"fdi": 44, "vertices": [n]}],
        [{"fdi": 44, "vertices": [1]}, {"fdi": 44, "vertices": [2]}],
        [{"fdi": 11, "vertices": [1, 2]}],  # an upper tooth on this lower jaw
        [{"fdi": 44, "vertices": [1]}, {"fdi": 26, "vertices": [2]}],
        [{"fdi": 40, "vertices": [1]}],
        [{"fdi": "44", "vertices": [1]}],
        [{"fdi": 44, "vertices": ["1"]}],
    ):
        assert_problem(client.put(f"/v1/meshes/{mid}/labels", json={"teeth": bad}), 422)
    doc = assert_problem(
        client.put(f"/v1/meshes/{mid}/labels", json={"teeth": [{"fdi": 11, "vertices": [1]}]}),
        422,
        "validation-error",
    )
    assert "lower jaw" in doc["detail"]
    assert_problem(
        client.put(f"/v1/meshes/{mid}/labels", json={"teeth": teeth, "keep_automatic": "no"}), 422
    )
    for body in (
        {"teeth": [{"fdi": 44, "vertices": [-1]}]},
        {"teeth": [{"fdi": 44}]},
        {"teeth": "all"},
        {},
    ):
        assert_problem(client.put(f"/v1/meshes/{mid}/labels", json=body), 422, "validation-error")
    assert client.get(f"/v1/meshes/{mid}/labels").content == before
    assert_problem(client.get("/v1/meshes/0123456789abcdef01234567/labels"), 422, "mesh-not-found")
