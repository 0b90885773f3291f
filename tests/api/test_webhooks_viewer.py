"""The webhook and viewer routes over the HTTP layer (broker replaced by a recorder; tests/e2e sends for real)."""
from tests.api.conftest import CUBE_OBJ, assert_problem


def test_webhook_endpoints_are_per_tenant_and_show_the_secret_once(harness, monkeypatch):
    monkeypatch.setenv("P3D_WEBHOOK_ALLOW_HOSTS", "127.0.0.1")
    store = harness.backend.store
    for t in ("acme", "globex"):
        store.ensure_tenant(t)
    A = {"Authorization": f"Bearer {store.create_api_key('acme').secret}"}
    B = {"Authorization": f"Bearer {store.create_api_key('globex').secret}"}
    c = harness.client
    assert_problem(c.post("/v1/webhooks", json={"url": "http://127.0.0.1:9/h"}), 401, "unauthorized")
    assert_problem(c.post("/v1/webhooks", json={"url": "http://192.168.1.1/h"}, headers=A), 422, "validation_error")
    assert_problem(c.post("/v1/webhooks", json={"url": "file:///etc/passwd"}, headers=A), 422, "validation_error")
    assert_problem(c.post("/v1/webhooks", json={"url": "http://127.0.0.1:9/h", "events": ["job.exploded"]},
                          headers=A), 422, "validation_error")
    r = c.post("/v1/webhooks", json={"url": "http://127.0.0.1:9/h"}, headers=A)
    assert r.status_code == 201
    hook = r.json()
    assert hook["secret"].startswith("whsec_") and hook["events"] == ["job.succeeded", "job.failed", "job.cancelled"]
    listed = c.get("/v1/webhooks", headers=A).json()["webhooks"]
    assert [w["id"] for w in listed] == [hook["id"]] and "secret" not in listed[0]
    assert "secret" not in c.get(f"/v1/webhooks/{hook['id']}", headers=A).json()
    assert c.get("/v1/webhooks", headers=B).json()["webhooks"] == []
    assert_problem(c.get(f"/v1/webhooks/{hook['id']}", headers=B), 404, "not_found")
    assert_problem(c.delete(f"/v1/webhooks/{hook['id']}", headers=B), 404, "not_found")
    rotated = c.post(f"/v1/webhooks/{hook['id']}:rotate-secret", headers=A).json()
    assert rotated["secret"] != hook["secret"] and rotated["previous_secret_expires_at"]

    # cancelling a queued job records a job.cancelled delivery for the tenant's endpoint, visible per job
    mesh = harness.upload_ok(CUBE_OBJ, "c.obj", headers=A)["id"]
    job = c.post("/v1/jobs", json={"type": "rig", "inputs": {"mesh": mesh}}, headers=A).json()
    assert c.post(f"/v1/jobs/{job['id']}:cancel", headers=A).json()["status"] == "cancelled"
    deliveries = c.get(f"/v1/jobs/{job['id']}/deliveries", headers=A).json()["deliveries"]
    assert [(d["event"], d["status"], d["endpoint_id"]) for d in deliveries] == [("job.cancelled", "pending", hook["id"])]
    assert deliveries[0]["id"].startswith("msg_")
    assert_problem(c.get(f"/v1/jobs/{job['id']}/deliveries", headers=B), 404, "not_found")
    assert c.delete(f"/v1/webhooks/{hook['id']}", headers=A).status_code == 204
    assert c.get("/v1/webhooks", headers=A).json()["webhooks"] == []


def test_viewer_link_token_and_redirect(harness):
    c = harness.client
    mesh = harness.upload_ok(CUBE_OBJ, "c.obj")["id"]
    r = c.post("/v1/jobs", json={"type": "rig", "inputs": {"mesh": mesh}})
    job = r.json()
    link = job["links"]["viewer"]
    assert "?token=" in link
    page = c.get(link)
    assert page.status_code == 200 and '"glb": null' in page.text and '"status": "queued"' in page.text
    assert c.get("/static/vendor/three/examples/jsm/loaders/GLTFLoader.js").status_code == 200
    assert_problem(c.get(f"/v1/jobs/{job['id']}/viewer"), 401, "unauthorized")
    # with an API key: redirected to a tokened URL (the key itself never goes into a URL)
    store = harness.backend.store
    key = store.create_api_key("local").secret
    r = c.get(f"/v1/jobs/{job['id']}/viewer", headers={"Authorization": f"Bearer {key}"}, follow_redirects=False)
    assert r.status_code == 303 and "?token=" in r.headers["location"] and key not in r.headers["location"]
    # the viewer link does not change the ETag
    h = {"Authorization": f"Bearer {key}"}
    etag = c.get(f"/v1/jobs/{job['id']}", headers=h).headers["etag"]
    assert c.get(f"/v1/jobs/{job['id']}", headers={**h, "If-None-Match": etag}).status_code == 304
