"""A schemathesis run over the OpenAPI: whatever it generates, the server answers without a 5xx and as the
schema says. Against the real app with a real worker (a fuzzed request that happens to start a run runs)."""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error, response_schema_conformance


@pytest.fixture(scope="module")
def fuzz_backend(backend_factory):
    b = backend_factory()
    b.fuzz_token = b.token("admin", "schemathesis")  # not the bootstrap token: a fuzzed revoke of id 1 is harmless
    return b


@pytest.fixture(scope="module")
def api_schema(fuzz_backend):
    return schemathesis.openapi.from_url(f"{fuzz_backend.url}/openapi.json")


schema = schemathesis.pytest.from_fixture("api_schema")


@schema.parametrize()
@settings(max_examples=20, deadline=None, suppress_health_check=list(HealthCheck))
def test_no_server_error_anywhere(case, fuzz_backend):
    # no 5xx, and every documented answer in its documented shape
    case.call_and_validate(headers={"Authorization": f"Bearer {fuzz_backend.fuzz_token}"},
                           checks=[not_a_server_error, response_schema_conformance])
