"""openapi/openapi.json is the exported document of the app, with examples everywhere."""

from __future__ import annotations

import json
from pathlib import Path

from toothseg_service.openapi_export import DEFAULT, render

ROOT = Path(__file__).resolve().parents[2]


def test_openapi_file_is_current() -> None:
    assert DEFAULT == ROOT / "openapi" / "openapi.json"
    assert DEFAULT.exists(), "run: python -m toothseg_service.openapi_export"
    assert DEFAULT.read_text() == render(), (
        "openapi/openapi.json is stale; run: python -m toothseg_service.openapi_export"
    )


def _has_example(node: object) -> bool:
    if isinstance(node, dict):
        if "example" in node or "examples" in node:
            return True
        return any(_has_example(v) for v in node.values())
    if isinstance(node, list):
        return any(_has_example(v) for v in node)
    return False


def test_every_endpoint_documented_with_examples() -> None:
    doc = json.loads(DEFAULT.read_text())
    schemas = doc["components"]["schemas"]
    expected = {
        ("/v1/jobs", "post"),
        ("/v1/jobs", "get"),
        ("/v1/jobs/{job_id}", "get"),
        ("/v1/jobs/{job_id}", "delete"),
        ("/v1/jobs/{job_id}/result", "get"),
        ("/v1/ct", "post"),
        ("/v1/ct/{job_id}", "get"),
        ("/v1/ct/{job_id}", "delete"),
        ("/v1/ct/{job_id}/result", "get"),
        ("/livez", "get"),
        ("/readyz", "get"),
        ("/metrics", "get"),
    }
    found = {(p, m) for p, ops in doc["paths"].items() for m in ops}
    assert expected <= found
    for path, method in expected:
        op = doc["paths"][path][method]
        ok = _has_example(op)
        for resp in op["responses"].values():
            for media in resp.get("content", {}).values():
                ref = media.get("schema", {}).get("$ref", "")
                if ref:
                    ok |= _has_example(schemas[ref.rsplit("/", 1)[1]])
        assert ok, f"{method.upper()} {path} has no example"
        if path.startswith("/v1/"):
            assert op["security"] == [{"bearerAuth": []}]
            codes = set(op["responses"])
            assert "401" in codes
    post = doc["paths"]["/v1/jobs"]["post"]
    assert {"413", "415", "422", "503"} <= set(post["responses"])
    assert "multipart/form-data" in post["requestBody"]["content"]
    for code in ("413", "415", "422"):
        assert "application/problem+json" in post["responses"][code]["content"]


OPERATION_IDS = {
    ("/v1/jobs", "post"): "submitJob",
    ("/v1/jobs", "get"): "listJobs",
    ("/v1/jobs/{job_id}", "get"): "getJob",
    ("/v1/jobs/{job_id}", "delete"): "cancelJob",
    ("/v1/jobs/{job_id}/result", "get"): "getJobResult",
    ("/v1/meshes", "post"): "submitMesh",
    ("/v1/meshes/{mesh_id}", "get"): "getMesh",
    ("/v1/meshes/{mesh_id}/partitions", "post"): "createPartition",
    ("/v1/meshes/{mesh_id}/labels", "put"): "saveLabels",
    ("/v1/meshes/{mesh_id}/labels", "get"): "getLabels",
    ("/v1/ct", "post"): "submitCtJob",
    ("/v1/ct/{job_id}", "get"): "getCtJob",
    ("/v1/ct/{job_id}", "delete"): "cancelCtJob",
    ("/v1/ct/{job_id}/result", "get"): "getCtJobResult",
    ("/v1/reconstructions", "post"): "submitReconstruction",
    ("/v1/reconstructions/{job_id}", "get"): "getReconstruction",
    ("/v1/reconstructions/{job_id}", "delete"): "cancelReconstruction",
    ("/v1/reconstructions/{job_id}/result", "get"): "getReconstructionResult",
    ("/livez", "get"): "getLiveness",
    ("/readyz", "get"): "getReadiness",
    ("/metrics", "get"): "getMetrics",
}


def _operations(doc: dict) -> list[tuple[str, str, dict]]:
    return [(p, m, op) for p, ops in doc["paths"].items() for m, op in ops.items()]


def test_document_is_valid_openapi() -> None:
    from openapi_spec_validator import validate

    validate(json.loads(DEFAULT.read_text()))


def test_every_operation_has_its_hand_chosen_operation_id() -> None:
    doc = json.loads(DEFAULT.read_text())
    found = {(p, m): op.get("operationId") for p, m, op in _operations(doc)}
    assert found == OPERATION_IDS


def test_every_error_is_a_problem_and_no_http_validation_error() -> None:
    text = DEFAULT.read_text()
    assert "HTTPValidationError" not in text and '"ValidationError"' not in text
    doc = json.loads(text)
    problem = doc["components"]["schemas"]["Problem"]
    assert set(problem["required"]) == {"type", "title", "status", "detail"}
    assert problem["additionalProperties"] is True
    n_errors = 0
    for path, method, op in _operations(doc):
        takes_input = bool(op.get("parameters") or op.get("requestBody"))
        if takes_input:
            assert "422" in op["responses"], f"{method} {path} documents no 422"
        for code, resp in op["responses"].items():
            if code[0] in "45":
                if (path, code) == ("/readyz", "503"):  # not ready: the Health document says why
                    assert resp["content"]["application/json"]["schema"]["$ref"].endswith("/Health")
                    continue
                n_errors += 1
                assert set(resp["content"]) == {"application/problem+json"}, (path, method, code)
                media = resp["content"]["application/problem+json"]
                assert media["schema"] == {"$ref": "#/components/schemas/Problem"}
                assert media["example"]["status"] == int(code), (path, method, code)
    assert n_errors > 30


def test_result_route_has_a_schema_per_media_type() -> None:
    doc = json.loads(DEFAULT.read_text())
    content = doc["paths"]["/v1/jobs/{job_id}/result"]["get"]["responses"]["200"]["content"]
    assert content["application/json"]["schema"] == {"$ref": "#/components/schemas/ResultDocument"}
    assert content["model/gltf-binary"]["schema"] == {"type": "string", "format": "binary"}
    result = doc["components"]["schemas"]["ResultDocument"]
    assert {"id_patient", "jaw", "labels", "instances", "face_labels"} <= set(result["required"])
    ct = doc["paths"]["/v1/ct/{job_id}/result"]["get"]["responses"]["200"]["content"]
    assert ct["application/json"]["schema"] == {"$ref": "#/components/schemas/CTResultDocument"}
    assert ct["model/gltf-binary"]["schema"] == {"type": "string", "format": "binary"}
    ct_doc = doc["components"]["schemas"]["CTResultDocument"]
    assert {"frame", "teeth", "threshold_hu", "spacing", "timings_ms"} <= set(ct_doc["required"])
    ct_post = doc["paths"]["/v1/ct"]["post"]
    body = ct_post["requestBody"]["content"]["multipart/form-data"]["schema"]
    assert {"file", "jaw", "threshold_hu"} <= set(body["properties"])
    assert body["properties"]["jaw"]["enum"] == ["both", "upper", "lower"]
    assert {"413", "415", "422", "503"} <= set(ct_post["responses"])
    labels = doc["paths"]["/v1/meshes/{mesh_id}/labels"]["get"]["responses"]["200"]["content"]
    assert labels["application/json"]["schema"] == {"$ref": "#/components/schemas/SavedLabels"}


def test_prefer_wait_is_documented() -> None:
    doc = json.loads(DEFAULT.read_text())
    for path, method in (
        ("/v1/jobs", "post"),
        ("/v1/jobs/{job_id}", "get"),
        ("/v1/meshes", "post"),
        ("/v1/meshes/{mesh_id}", "get"),
        ("/v1/ct", "post"),
        ("/v1/ct/{job_id}", "get"),
    ):
        op = doc["paths"][path][method]
        names = {p["name"] for p in op["parameters"]}
        assert "Prefer" in names, (path, method)
        ok = "201" if method == "post" else "200"
        assert "Preference-Applied" in op["responses"][ok]["headers"], (path, method)
    post = doc["paths"]["/v1/jobs"]["post"]["responses"]
    assert post["201"]["content"]["application/json"]["schema"] == {
        "$ref": "#/components/schemas/Job"
    }


def test_live_errors_match_the_problem_schema(tmp_path: Path) -> None:
    """Real answers of a running server (422 from FastAPI's validation, 404, 415) validate
    against the document's Problem schema."""
    import httpx
    import jsonschema

    from toothseg_service.testing import ServerProcess

    doc = json.loads(DEFAULT.read_text())
    schemas = doc["components"]["schemas"]
    resolver_doc = {"components": {"schemas": schemas}}
    problem_schema = {**schemas["Problem"], "components": resolver_doc["components"]}
    srv = ServerProcess(
        {"TOOTHSEG_DATA_DIR": tmp_path / "data", "TOOTHSEG_WORKERS": 0}, tmp_path / "server.log"
    )
    srv.start(wait_ready=False)
    try:
        with httpx.Client(base_url=srv.url, timeout=30) as c:
            answers = [
                (c.get("/v1/jobs", params={"limit": "many"}), 422),
                (
                    c.post("/v1/meshes/0123456789abcdef01234567/partitions", json={"points": "x"}),
                    422,
                ),
                (c.get("/v1/jobs/0123456789abcdef01234567"), 404),
                (c.post("/v1/jobs", files={"file": ("a.docx", b"x" * 10)}), 415),
            ]
    finally:
        srv.stop()
    for r, status in answers:
        assert r.status_code == status, r.text
        assert r.headers["content-type"].startswith("application/problem+json")
        jsonschema.validate(r.json(), problem_schema)
    issues = answers[0][0].json()["errors"]
    assert issues and issues[0]["loc"] == ["query", "limit"]
