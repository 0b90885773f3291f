from tests.api.conftest import CUBE_OBJ, FISH_VIDEO, assert_problem


def rig_job(h, mesh_id, **kw):
    return h.client.post("/v1/jobs", json={"type": "rig", "inputs": {"mesh": mesh_id}, **kw})


def test_create_rig_job_is_202_with_location_and_enqueued(harness):
    mesh = harness.upload_ok(CUBE_OBJ, "cube.obj")
    r = rig_job(harness, mesh["id"])
    assert r.status_code == 202, r.text
    job = r.json()
    assert r.headers["location"] == f"/v1/jobs/{job['id']}" and int(r.headers["retry-after"]) > 0
    assert job["status"] == "queued" and job["progress"] == 0 and job["queue_position"] == 0
    assert job["options"]["skeleton"] == "auto" and job["outputs"] == [] and job["error"] is None
    assert harness.enqueued == [(job["id"], "skeleton")]
    got = harness.client.get(f"/v1/jobs/{job['id']}")
    assert got.status_code == 200 and got.json()["id"] == job["id"]


def test_etag_gives_304(harness):
    job = rig_job(harness, harness.upload_ok(CUBE_OBJ, "c.obj")["id"]).json()
    first = harness.client.get(f"/v1/jobs/{job['id']}")
    etag = first.headers["etag"]
    again = harness.client.get(f"/v1/jobs/{job['id']}", headers={"If-None-Match": etag})
    assert again.status_code == 304 and again.content == b""
    assert harness.backend.store.start_stage(job["id"], "skeleton") is not None
    changed = harness.client.get(f"/v1/jobs/{job['id']}", headers={"If-None-Match": etag})
    assert changed.status_code == 200 and changed.headers["etag"] != etag


def test_bad_job_requests(harness):
    mesh = harness.upload_ok(CUBE_OBJ, "c.obj")
    video = harness.upload_ok(FISH_VIDEO.read_bytes(), "v.mp4")
    c = harness.client
    assert_problem(c.post("/v1/jobs", json={"type": "explode", "inputs": {"mesh": mesh["id"]}}), 422, "validation_error")
    assert_problem(c.post("/v1/jobs", json={"type": "rig", "inputs": {}}), 422, "invalid_input")
    assert_problem(c.post("/v1/jobs", json={"type": "rig", "inputs": {"mesh": "upl_nope"}}), 422, "invalid_input")
    assert_problem(c.post("/v1/jobs", json={"type": "rig", "inputs": {"mesh": video["id"]}}), 422, "invalid_input")
    assert_problem(rig_job(harness, mesh["id"], options={"max_joints": 0}), 422, "validation_error")
    assert_problem(rig_job(harness, mesh["id"], options={"colour": "red"}), 422, "validation_error")
    assert_problem(rig_job(harness, mesh["id"], options={"skeleton": "model"}), 422, "model_unavailable")
    missing = rig_job(harness, mesh["id"], options={"skin": "official"})
    assert_problem(missing, 422, "model_unavailable")
    assert "puppeteer_skin" in missing.json()["detail"]  # says which file to install
    assert_problem(rig_job(harness, mesh["id"], options={"skeleton_decoding": "sloppy"}), 422, "validation_error")
    animate = {"type": "pipeline", "inputs": {"mesh": mesh["id"], "video": video["id"]}}
    missing = c.post("/v1/jobs", json={**animate, "options": {"depth_model": "depth_anything"}})
    assert_problem(missing, 422, "model_unavailable")
    assert "installed: none" in missing.json()["detail"]
    for bad in ("../secrets", ".hidden", "a/b", ""):
        assert_problem(c.post("/v1/jobs", json={**animate, "options": {"depth_model": bad}}), 422, "validation_error")
    assert_problem(c.post("/v1/jobs", content=b"{not json", headers={"content-type": "application/json"}),
                   422, "validation_error")
    assert_problem(c.post("/v1/jobs", json={"type": "animate", "inputs": {"rig": mesh["id"], "video": video["id"]}}),
                   422, "invalid_input")
    assert harness.enqueued == []
    assert c.get("/v1/jobs").json()["jobs"] == []


def test_unknown_route_and_job_are_problem_json(harness):
    assert_problem(harness.client.get("/v1/jobs/job_missing"), 404, "not_found")
    assert_problem(harness.client.get("/v1/nothing-here"), 404, "not_found")
    assert_problem(harness.client.delete("/v1/jobs"), 405, "method_not_allowed")


def test_cancel_queued_then_terminal_is_409(harness):
    job = rig_job(harness, harness.upload_ok(CUBE_OBJ, "c.obj")["id"]).json()
    r = harness.client.post(f"/v1/jobs/{job['id']}:cancel")
    assert r.status_code == 202 and r.json()["status"] == "cancelled"
    assert_problem(harness.client.post(f"/v1/jobs/{job['id']}:cancel"), 409, "not_cancellable")


def test_list_pagination_and_filters(harness):
    mesh = harness.upload_ok(CUBE_OBJ, "c.obj")["id"]
    ids = [rig_job(harness, mesh).json()["id"] for _ in range(5)]
    harness.client.post(f"/v1/jobs/{ids[0]}:cancel")
    seen, token = [], None
    while True:
        params = {"page_size": 2, **({"page_token": token} if token else {})}
        page = harness.client.get("/v1/jobs", params=params).json()
        seen += [j["id"] for j in page["jobs"]]
        token = page["next_page_token"]
        if not token:
            break
    assert seen == ids[::-1]
    queued = harness.client.get("/v1/jobs", params={"status": "queued"}).json()["jobs"]
    assert {j["id"] for j in queued} == set(ids[1:])
    page = harness.client.get("/v1/jobs", params={"page_size": 2}).json()
    r = harness.client.get("/v1/jobs", params={"page_size": 2, "status": "queued", "page_token": page["next_page_token"]})
    assert_problem(r, 400, "invalid_request")
    batch = harness.client.get("/v1/jobs", params={"ids": f"{ids[1]},{ids[2]},nope"}).json()["jobs"]
    assert sorted(j["id"] for j in batch) == sorted(ids[1:3])


def test_idempotency_key(harness):
    mesh = harness.upload_ok(CUBE_OBJ, "c.obj")["id"]
    h = {"Idempotency-Key": "batch-0001"}
    a = harness.client.post("/v1/jobs", json={"type": "rig", "inputs": {"mesh": mesh}}, headers=h)
    b = harness.client.post("/v1/jobs", json={"type": "rig", "inputs": {"mesh": mesh}}, headers=h)
    assert a.status_code == b.status_code == 202 and a.json()["id"] == b.json()["id"]
    assert b.headers.get("idempotent-replayed") == "true" and len(harness.enqueued) == 1
    c = harness.client.post("/v1/jobs", json={"type": "rig", "inputs": {"mesh": mesh}, "options": {"max_joints": 9}},
                            headers=h)
    assert_problem(c, 422, "idempotency_key_reused")


def test_api_keys_and_tenant_isolation(harness):
    store = harness.backend.store
    mesh = harness.upload_ok(CUBE_OBJ, "c.obj")["id"]  # before any key exists: the local tenant
    for t in ("acme", "globex"):
        store.ensure_tenant(t)
    key_a, key_b = store.create_api_key("acme").secret, store.create_api_key("globex").secret
    c = harness.client
    assert_problem(c.get("/v1/jobs"), 401, "unauthorized")
    assert_problem(c.get("/v1/jobs", headers={"Authorization": "Bearer wrong"}), 401, "unauthorized")
    assert_problem(c.get("/v1/jobs", headers={"Authorization": f"Basic {key_a}"}), 401, "unauthorized")
    A, B = {"Authorization": f"Bearer {key_a}"}, {"Authorization": f"Bearer {key_b}"}
    assert_problem(c.post("/v1/jobs", json={"type": "rig", "inputs": {"mesh": mesh}}, headers=A), 422, "invalid_input")
    mine = harness.upload_ok(CUBE_OBJ, "c.obj", headers=A)["id"]
    job = c.post("/v1/jobs", json={"type": "rig", "inputs": {"mesh": mine}}, headers=A).json()
    assert_problem(c.get(f"/v1/jobs/{job['id']}", headers=B), 404, "not_found")
    assert_problem(c.get(f"/v1/uploads/{mine}", headers=B), 404, "not_found")
    assert_problem(c.post(f"/v1/jobs/{job['id']}:cancel", headers=B), 404, "not_found")
    assert c.get("/v1/jobs", headers=B).json()["jobs"] == []
    assert [j["id"] for j in c.get("/v1/jobs", headers=A).json()["jobs"]] == [job["id"]]


def test_rate_limit_429_with_retry_after(make_harness):
    h = make_harness(request_rate_per_s=0.01, request_burst=3)  # no token refills within the test, however slow
    codes = [h.client.get("/v1/jobs").status_code for _ in range(5)]
    assert codes[:3] == [200, 200, 200] and codes[-1] == 429
    r = h.client.get("/v1/jobs")
    assert_problem(r, 429, "rate_limited")
    assert int(r.headers["retry-after"]) >= 1


def test_concurrency_limit(make_harness):
    h = make_harness(active_jobs_per_tenant=2)
    mesh = h.upload_ok(CUBE_OBJ, "c.obj")["id"]
    assert [rig_job(h, mesh).status_code for _ in range(2)] == [202, 202]
    assert_problem(rig_job(h, mesh), 429, "too_many_active_jobs")


def test_health(harness):
    assert harness.client.get("/healthz").json()["status"] == "ok"
    r = harness.client.get("/readyz")
    assert r.status_code == 200 and set(r.json()["checks"]) == {"database", "blob_store", "broker"}


def test_an_installed_depth_model_is_accepted_by_name(harness):
    depth = harness.settings.models_dir / "depth"
    depth.mkdir(parents=True)
    (depth / "dav2_small.onnx").write_bytes(b"checked by the animate worker, not by the API")
    mesh = harness.upload_ok(CUBE_OBJ, "c.obj")
    video = harness.upload_ok(FISH_VIDEO.read_bytes(), "v.mp4")
    r = harness.client.post("/v1/jobs", json={"type": "pipeline", "inputs": {"mesh": mesh["id"], "video": video["id"]},
                                              "options": {"depth_model": "dav2_small", "depth_output": "depth"}})
    assert r.status_code == 202, r.text
    assert r.json()["options"]["depth_model"] == "dav2_small" and r.json()["options"]["depth_output"] == "depth"
