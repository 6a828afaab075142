"""Property-based run against the OpenAPI schema (schemathesis): every operation, bounded examples.

The server is a real uvicorn on 127.0.0.1 with the contract model. Checks: no 5xx, every status and
content type declared in the schema, every response body valid against its declared schema. The
/detect examples are random multipart bodies (mostly 4xx); one real pair is validated the same way.
"""

from __future__ import annotations

import pytest
import schemathesis
from tests.support.service import detect_files, live_server, wait_ready
from hypothesis import HealthCheck, given, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (content_type_conformance, response_schema_conformance,
                                               status_code_conformance)

from service.app import create_app
from service.settings import ServiceSettings

CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]


@pytest.fixture(scope="module")
def live_url(contract_model):
    import httpx

    app = create_app(ServiceSettings(model=contract_model, max_upload_bytes=2_000_000, max_queue=64))
    with live_server(app) as url:
        with httpx.Client(base_url=url, timeout=30) as c:
            wait_ready(c)
        yield url


@pytest.fixture(scope="module")
def api_schema(live_url):
    return schemathesis.openapi.from_url(f"{live_url}/openapi.json")


def test_every_operation_conforms_to_the_schema(api_schema) -> None:
    operations = [result.ok() for result in api_schema.get_all_operations()]
    assert {"/detect", "/healthz", "/readyz", "/metrics", "/v1/model"} <= {op.path for op in operations}
    for operation in operations:
        @given(case=operation.as_strategy())
        @settings(max_examples=12, deadline=None, derandomize=True, database=None,
                  suppress_health_check=list(HealthCheck))
        def run(case) -> None:
            case.call_and_validate(checks=CHECKS, timeout=30)

        run()


def test_a_real_detect_response_conforms_to_the_schema(api_schema, scene) -> None:
    files = detect_files(scene["left_png"], scene["right_png"], scene["calib"])
    operation = api_schema["/detect"]["POST"]
    case = operation.Case(media_type="multipart/form-data", body={k: v[1] for k, v in files.items()})
    response = case.call_and_validate(checks=CHECKS, timeout=30)
    assert response.status_code == 200 and len(response.json()["objects"]) == 2
