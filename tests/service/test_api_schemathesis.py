"""Schemathesis against the live app (real uvicorn, embedded mode with one worker, so the
server is ready): no generated request may produce a 5xx, and every 4xx is problem+json."""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.checks import not_a_server_error

from toothseg_service.testing import ServerProcess, model_for_tests


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory):
    d = tmp_path_factory.mktemp("schemathesis")
    srv = ServerProcess(
        {
            "TOOTHSEG_DATA_DIR": d / "data",
            "TOOTHSEG_WORKERS": 1,
            "TOOTHSEG_MODEL_PATH": model_for_tests(d),
            "TOOTHSEG_MAX_UPLOAD_BYTES": 200_000,
            "TOOTHSEG_MAX_QUEUE_DEPTH": 1000,
        },
        d / "server.log",
    )
    srv.start()
    yield srv
    srv.stop()


def test_no_server_errors(live: ServerProcess) -> None:
    schema = schemathesis.openapi.from_url(live.url + "/openapi.json")
    operations = [r.ok() for r in schema.get_all_operations()]
    assert len(operations) >= 8
    tried = []
    for op in operations:

        @given(case=op.as_strategy())
        @settings(
            max_examples=12, deadline=None, suppress_health_check=list(HealthCheck), database=None
        )
        def run(case) -> None:
            response = case.call(timeout=30)
            case.validate_response(response, checks=[not_a_server_error])
            tried.append(response.status_code)
            if response.status_code >= 400:
                ctype = response.headers.get("content-type", "")
                ctype = ctype[0] if isinstance(ctype, list) else ctype
                assert ctype.startswith("application/problem+json"), (
                    case.operation.label,
                    response.status_code,
                    response.text[:300],
                )

        run()
    assert len(tried) >= len(operations)
    assert all(code < 500 for code in tried)
