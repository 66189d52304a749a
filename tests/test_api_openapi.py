"""openapi/openapi.json is the exported document of the app, with examples everywhere."""

from __future__ import annotations

import json
from pathlib import Path

from service.openapi_export import DEFAULT, render

ROOT = Path(__file__).resolve().parents[1]


def test_openapi_file_is_current() -> None:
    assert DEFAULT == ROOT / "openapi" / "openapi.json"
    assert DEFAULT.exists(), "run: python -m service.openapi_export"
    assert DEFAULT.read_text() == render(), "openapi/openapi.json is stale; run: python -m service.openapi_export"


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
        ("/v1/jobs", "post"), ("/v1/jobs", "get"), ("/v1/jobs/{job_id}", "get"),
        ("/v1/jobs/{job_id}", "delete"), ("/v1/jobs/{job_id}/result", "get"),
        ("/livez", "get"), ("/readyz", "get"), ("/metrics", "get"),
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
