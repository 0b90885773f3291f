"""API fuzzing: schemathesis generates requests from the committed openapi.yaml (the test in tests/api asserts it is
what the app serves) and runs every check on each response: no 5xx, responses conform to the schema (status
codes, headers, content types, bodies), invalid data rejected, valid data accepted. Bounded: a fixed number of
examples per operation, derandomised so CI is reproducible."""
from __future__ import annotations

from pathlib import Path

import pytest

schemathesis = pytest.importorskip("schemathesis")
from hypothesis import HealthCheck, settings  # noqa: E402

from tests.api.conftest import CUBE_OBJ, Harness  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
MAX_EXAMPLES = 12

_harness: Harness | None = None


def _app():
    global _harness
    if _harness is None:
        import tempfile

        _harness = Harness(Path(tempfile.mkdtemp(prefix="p3d-fuzz-")), request_rate_per_s=0,
                           active_jobs_per_tenant=100_000)
        _harness.upload_ok(CUBE_OBJ, "cube.obj")
    return _harness.app


# Every check is on. positive_data_acceptance also accepts the API's documented rejections of schema-valid
# requests that only the server can judge: an opaque page_token it did not issue (400), an upload or job id that
# does not exist (404/422 invalid_input), content that is sniffed and refused (415/422), a payload over a limit (413).
CONFIG = schemathesis.config.SchemathesisConfig.from_dict({"checks": {"positive_data_acceptance": {
    "expected-statuses": ["2xx", "3xx", "400", "401", "403", "404", "409", "413", "415", "422", "429"]}}})
schema = schemathesis.openapi.from_path(REPO / "openapi.yaml", config=CONFIG)
schema.app = _app()


@pytest.mark.timeout(300)
@schema.parametrize()
@settings(max_examples=MAX_EXAMPLES, deadline=None, derandomize=True, database=None,
          suppress_health_check=list(HealthCheck))
def test_api_conforms_to_openapi(case):
    response = case.call()
    assert response.status_code < 500, f"{case.method} {case.formatted_path}: {response.status_code} {response.text[:500]}"
    case.validate_response(response)
