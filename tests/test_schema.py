"""schemathesis against the served OpenAPI schema: the non-upload endpoints give no 5xx and conform.

schemathesis' pytest plugin does not run under pytest 9 (it reads a removed private attribute),
so each operation's hypothesis strategy is driven directly. Its "schema-valid data is accepted"
check is left out: a job's cross-field and data-dependent rules (preset or tau, tau within the
data point, a known upload) cannot be written in JSON Schema, and refusing them is a 422 by design.
"""

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.checks import positive_data_acceptance

from .service_helpers import Service


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    s = Service(tmp_path_factory.mktemp("schema")).start()
    yield schemathesis.openapi.from_url(f"{s.url}/openapi.json").exclude(path_regex="^/v1/uploads")
    s.stop()


def test_api_conforms(api):
    ops = [r.ok() for r in api.get_all_operations()]
    assert len(ops) >= 10
    for op in ops:

        @settings(max_examples=20, deadline=None, suppress_health_check=list(HealthCheck), database=None)
        @given(case=op.as_strategy())
        def check(case):
            case.call_and_validate(excluded_checks=[positive_data_acceptance])

        check()
