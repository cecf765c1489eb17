"""Schemathesis against the real server's own /openapi.json: requests generated from the schema
(every operation, multipart uploads included) never get a 5xx, and every refusal says why.

Driven through schemathesis's Python API with hypothesis directly: its pytest plugin does not
load under pytest 9 (``'Function' object has no attribute '_nodeid'``)."""

from __future__ import annotations

import pytest

schemathesis = pytest.importorskip("schemathesis", reason="part of the dev extra")
from hypothesis import HealthCheck, given, settings  # noqa: E402

from tests.live_server import live_server  # noqa: E402

pytestmark = pytest.mark.e2e


@pytest.fixture(scope="module")
def server():
    with live_server({"WARPGRASP_QUEUE_SIZE": "4"}) as url:
        yield url


def test_generated_requests_never_get_a_server_error(server) -> None:
    schema = schemathesis.openapi.from_url(f"{server}/openapi.json")
    operations = [result.ok() for result in schema.get_all_operations()]
    labels = {op.label for op in operations}
    assert {"POST /predict", "POST /v1/demonstrations", "GET /v1/models"} <= labels
    seen: dict[str, set[int]] = {}

    def check(op) -> None:
        @given(case=op.as_strategy())
        @settings(max_examples=15, deadline=None, suppress_health_check=list(HealthCheck))
        def call(case) -> None:
            response = case.call(base_url=server, timeout=120)
            seen.setdefault(op.label, set()).add(response.status_code)
            assert response.status_code < 500, (
                f"{op.label} -> {response.status_code}: {response.text[:500]}"
            )
            if response.status_code >= 400:
                assert "detail" in response.json()

        call()

    for op in operations:
        check(op)
    assert seen["POST /predict"] & {400, 413, 422}  # malformed uploads were refused
