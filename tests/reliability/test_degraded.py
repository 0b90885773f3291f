"""Fast in-process checks of the degraded paths the fault tests found: a broker outage at submit time and a Redis
outage under the rate limiter must not turn into 500s, and a 405 names every method of the resource."""
from __future__ import annotations

import time

from api.ratelimit import RateLimiter
from tests.api.conftest import CUBE_OBJ, Harness, assert_problem
from tests.e2e.service import free_port


def test_submit_is_accepted_when_the_broker_is_down(tmp_path):
    h = Harness(tmp_path)

    def broken_enqueue(job_id, stage):
        raise ConnectionRefusedError("broker down")

    h.app.state.enqueue = broken_enqueue
    up = h.upload_ok(CUBE_OBJ, "cube.obj")
    r = h.client.post("/v1/jobs", json={"type": "rig", "inputs": {"mesh": up["id"]}})
    assert r.status_code == 202, r.text  # the row is durable: the sweeper publishes it later
    job = h.backend.store.get_job_by_id(r.json()["id"])
    assert job is not None and str(job.status.value) == "queued"
    h.client.close()


def test_rate_limiter_survives_a_redis_outage():
    limiter = RateLimiter(1.0, 2, f"redis://127.0.0.1:{free_port()}/0")  # nothing listens there
    t = time.monotonic()
    waits = [limiter.acquire("t") for _ in range(3)]
    assert waits[:2] == [0.0, 0.0] and waits[2] > 0  # falls back to the in-process bucket
    assert time.monotonic() - t < 5


def test_405_lists_every_method_of_the_resource(tmp_path):
    h = Harness(tmp_path)
    r = h.client.request("PUT", "/v1/jobs")
    assert_problem(r, 405, "method_not_allowed")
    assert r.headers["allow"] == "GET, POST"
    r = h.client.request("TRACE", "/v1/jobs/abc:cancel")
    assert r.headers["allow"] == "POST"
    h.client.close()
