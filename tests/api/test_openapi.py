from pathlib import Path

import yaml

from api.openapi import spec

REPO = Path(__file__).resolve().parents[2]


def test_committed_openapi_equals_what_the_app_serves():
    committed = yaml.safe_load((REPO / "openapi.yaml").read_text())
    assert committed == spec(), "openapi.yaml is stale: run `python -m api.openapi > openapi.yaml`"


def test_the_served_routes_are_the_documented_set(harness):
    served = harness.client.get("/openapi.json").json()
    assert set(served["paths"]) == {"/v1/uploads", "/v1/uploads/{upload_id}", "/v1/jobs", "/v1/jobs/{job_id}",
                                    "/v1/jobs/{job_id}:cancel", "/v1/jobs/{job_id}/outputs/{name}", "/healthz", "/readyz",
                                    "/v1/jobs/{job_id}/deliveries", "/v1/jobs/{job_id}/viewer",
                                    "/v1/jobs/{job_id}/viewer/files/{name}", "/v1/webhooks",
                                    "/v1/webhooks/{webhook_id}", "/v1/webhooks/{webhook_id}:rotate-secret",
                                    "/v1/uploads/presign", "/v1/uploads/{upload_id}:complete"}
