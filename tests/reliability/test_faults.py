"""Fault injection on the production stack (own Redis, PostgreSQL, local or moto-S3 blobs, real Celery workers):
SIGKILL mid-stage, a poison-pill job, a Redis restart with every message lost, database and blob-store outages.
Each test prints one row of the report table: test | injected | jobs lost | jobs duplicated | 5xx seen."""
from __future__ import annotations

import time
from pathlib import Path

import httpx
import pytest

from tests.api.conftest import CUBE_OBJ
from tests.reliability.stack import Stack
from tests.storage_servers import fresh_postgres_database

pytestmark = pytest.mark.timeout(300)


def row(test: str, injected: str, lost: int, duplicated: int, five_xx: int) -> None:
    print(f"\nRELIABILITY | {test} | {injected} | lost={lost} | duplicated={duplicated} | 5xx={five_xx}")


@pytest.fixture
def make_stack(tmp_path):
    made = []

    def make(**kwargs) -> Stack:
        ctx = fresh_postgres_database()
        db = ctx.__enter__()
        stack = Stack(tmp_path / f"s{len(made)}", db, **kwargs)
        made.append((stack, ctx))
        return stack

    (tmp_path / "s0").mkdir()
    (tmp_path / "s1").mkdir()
    yield make
    for stack, ctx in made:
        stack.close()
        ctx.__exit__(None, None, None)


def outputs_by_name(job: dict) -> dict[str, str]:
    names = [o["name"] for o in job["outputs"]]
    assert len(names) == len(set(names)), f"duplicate outputs in {job['id']}: {names}"
    return {o["name"]: o["sha256"] for o in job["outputs"]}


def assert_exactly_once(stack: Stack, ids: list[str], stages=("skeleton", "skin")) -> int:
    """Every (job, stage) was accepted by complete_stage exactly once; returns the number of duplicates."""
    counts = stack.completions()
    dupes = sum(max(0, counts.get((j, s), 0) - 1) for j in ids for s in stages)
    missing = [(j, s) for j in ids for s in stages if counts.get((j, s), 0) == 0]
    assert not missing and dupes == 0, f"missing {missing}, counts {counts}"
    return dupes


@pytest.mark.timeout(480)
def test_sigkill_mid_stage_for_a_batch(make_stack):
    """The worker process running a stage is SIGKILLed right after the stage wrote its first output (a half-done
    stage: skin has written rig.txt but not rigged.glb). Every job must still succeed once, with the outputs of an
    undisturbed run, one entry per output, no stray blobs, and its attempt counter raised."""
    stack = make_stack()
    for q in ("skeleton", "skin"):
        stack.start_worker(q, P3D_FAULT_MODE="once")
    upload = stack.upload_fish()
    baseline_id = stack.submit_rig(upload)
    baseline = stack.wait_all([baseline_id], 180)[baseline_id]
    assert baseline["status"] == "succeeded" and baseline["attempts"] == 1, baseline
    expected = outputs_by_name(baseline)
    for proc in stack.workers.values():  # torch was imported once in the node, before the fork, not per child
        assert "libtorch_cpu" in Path(f"/proc/{proc.pid}/maps").read_text()
    (stack.fault_dir / "arm").touch()
    ids = [stack.submit_rig(upload) for _ in range(3)]
    done = stack.wait_all(ids, 360)  # six replaced children; a slow CI machine took over 240 s
    kills = [e for e in stack.events() if e["event"] == "kill"]
    assert len(kills) == 2 * len(ids), kills  # each stage of each job was killed once
    lost = sum(done[i]["status"] != "succeeded" for i in ids)
    assert lost == 0, [done[i]["error"] for i in ids]
    for i in ids:
        assert done[i]["attempts"] == 2, done[i]  # the last stage (skin) ran twice
        assert outputs_by_name(done[i]) == expected
        on_disk = sorted(p.name for p in (stack.tmp / "data" / "blobs" / "jobs" / i).rglob("*") if p.is_file())
        assert on_disk == sorted(expected), on_disk  # no half-written or orphaned blobs
        glb = stack.client.get(f"/v1/jobs/{i}/outputs/rigged.glb")
        assert glb.status_code == 200
    dupes = assert_exactly_once(stack, ids)
    assert all(w.poll() is None for w in stack.workers.values()), "a worker node died"
    row("sigkill_mid_stage", f"SIGKILL of the worker child mid-stage, {len(kills)} kills over {len(ids)} jobs",
        lost, dupes, 0)


def test_poison_pill_job_fails_after_max_attempts(make_stack):
    """A stage that kills its worker every time ends failed with attempts_exhausted after max_attempts (3), instead
    of being redelivered forever; the worker node survives."""
    stack = make_stack()
    stack.start_worker("skeleton", P3D_FAULT_MODE="always", P3D_FAULT_STAGES="skeleton")
    job_id = stack.submit_rig(stack.upload_fish())
    job = stack.wait_all([job_id], 180)[job_id]
    assert job["status"] == "failed" and job["error"]["code"] == "attempts_exhausted", job
    assert job["attempts"] == 3 and job["outputs"] == [] or all(o["name"] == "skeleton.txt" for o in job["outputs"])
    kills = [e for e in stack.events() if e["event"] == "kill" and e["job"] == job_id]
    assert len(kills) == 3, kills
    time.sleep(2)
    assert stack.workers["skeleton"].poll() is None, "the worker node died"
    row("poison_pill", "a stage that SIGKILLs its worker on every run", 0, 0, 0)


def test_redis_restart_loses_no_job_and_runs_none_twice(make_stack):
    """Redis (no persistence) is SIGKILLed while jobs are queued and running, and comes back empty: every message
    is gone. Jobs submitted during the outage are accepted (the row is durable). The sweeper re-enqueues from the
    job table; every job succeeds and no stage completes twice."""
    stack = make_stack()
    for q in ("skeleton", "skin"):
        stack.start_worker(q)
    upload = stack.upload_fish()
    ids = [stack.submit_rig(upload) for _ in range(5)]
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        statuses = [stack.client.get(f"/v1/jobs/{i}").json()["status"] for i in ids]
        if "running" in statuses:
            break
        time.sleep(0.2)
    assert "running" in statuses and "queued" in statuses, statuses
    stack.redis.kill()
    five_xx = 0
    during = []
    for _ in range(2):  # accepted while the broker is down; the sweeper sends their messages later
        r = stack.client.post("/v1/jobs", json={"type": "rig", "inputs": {"mesh": upload}})
        five_xx += r.status_code >= 500
        assert r.status_code == 202, r.text
        during.append(r.json()["id"])
    r = stack.client.get(f"/v1/jobs/{ids[0]}")
    five_xx += r.status_code >= 500
    assert r.status_code == 200, r.text
    time.sleep(2)
    stack.redis.start()
    ids += during
    done = stack.wait_all(ids, 240)
    lost = sum(done[i]["status"] != "succeeded" for i in ids)
    assert lost == 0, {i: (done[i]["status"], done[i]["error"]) for i in ids}
    dupes = assert_exactly_once(stack, ids)
    row("redis_restart", f"SIGKILL + empty restart of Redis with {len(ids) - 2} jobs queued/running, "
        f"2 submitted while down", lost, dupes, five_xx)


def _timed(fn):
    t = time.monotonic()
    r = fn()
    return r, time.monotonic() - t


def _assert_503(r, took: float) -> None:
    assert r.status_code == 503, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    assert r.json()["code"] == "service_unavailable" and int(r.headers["retry-after"]) > 0
    assert took < 10, f"took {took:.1f} s"


def test_database_outage_answers_503_and_workers_recover(make_stack):
    """PostgreSQL unreachable for a while (every connection reset, new ones refused): the API answers 503
    problem+json with Retry-After within seconds, never hangs; jobs caught mid-flight retry and succeed."""
    stack = make_stack()
    for q in ("skeleton", "skin"):
        stack.start_worker(q)
    upload = stack.upload_fish()
    ids = [stack.submit_rig(upload) for _ in range(3)]
    time.sleep(1.0)
    stack.db_proxy.down()
    t_down = time.monotonic()
    for call in (lambda: stack.client.get(f"/v1/jobs/{ids[0]}"),
                 lambda: stack.client.post("/v1/jobs", json={"type": "rig", "inputs": {"mesh": upload}}),
                 lambda: stack.client.get("/v1/jobs"),
                 lambda: stack.client.post("/v1/uploads", files={"file": ("a.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")})):
        _assert_503(*_timed(call))
    ready, took = _timed(lambda: stack.client.get("/readyz"))
    assert ready.status_code == 503 and ready.json()["checks"]["database"].startswith("unavailable") and took < 10
    time.sleep(max(0.0, 6 - (time.monotonic() - t_down)))
    stack.db_proxy.up()
    done = stack.wait_all(ids, 240)
    lost = sum(done[i]["status"] != "succeeded" for i in ids)
    assert lost == 0, {i: (done[i]["status"], done[i]["error"]) for i in ids}
    dupes = assert_exactly_once(stack, ids)
    row("database_outage", "PostgreSQL connections reset and refused for 6 s with 3 jobs in flight", lost, dupes,
        0)


def test_blob_store_outage_answers_503_and_workers_retry(make_stack, s3_endpoint):
    """The S3 server unreachable while a job needs its input: uploads answer 503 at once; the stage's fetch fails
    with a transient error, the task retries with backoff, and the job succeeds once S3 is back."""
    stack = make_stack(s3_endpoint=s3_endpoint)
    for q in ("skeleton", "skin"):
        stack.start_worker(q)
    upload = stack.upload_fish()
    stack.s3_proxy.down()
    _assert_503(*_timed(lambda: stack.client.post("/v1/uploads", files={"file": ("cube.obj", CUBE_OBJ)})))
    ready = stack.client.get("/readyz")
    assert ready.status_code == 503 and ready.json()["checks"]["blob_store"].startswith("unavailable")
    job_id = stack.submit_rig(upload)  # job creation needs only the database
    time.sleep(5)
    stack.s3_proxy.up()
    job = stack.wait_all([job_id], 240)[job_id]
    assert job["status"] == "succeeded", job
    assert job["outputs"] and all(o["url"].startswith(f"http://127.0.0.1:{stack.s3_proxy.port}") for o in job["outputs"])
    glb = next(o for o in job["outputs"] if o["name"] == "rigged.glb")
    assert httpx.get(glb["url"]).content[:4] == b"glTF"
    # the link's signed expiry is the configured one, and expires_at in the body says when
    from datetime import datetime, timedelta, timezone
    from urllib.parse import parse_qs, urlsplit

    q = parse_qs(urlsplit(glb["url"]).query)
    signed = datetime.strptime(q["X-Amz-Date"][0], "%Y%m%dT%H%M%SZ").replace(tzinfo=timezone.utc)
    expires_at = datetime.fromisoformat(glb["expires_at"].replace("Z", "+00:00"))
    assert abs((signed + timedelta(seconds=int(q["X-Amz-Expires"][0])) - expires_at).total_seconds()) < 5
    row("blob_store_outage", "S3 connections refused for 5 s while a job fetched its input", 0, 0, 0)


def test_whole_worker_node_sigkilled_mid_stage(make_stack):
    """The whole worker node (Celery parent and child) is SIGKILLed while a stage runs: its unacked message stays
    in Redis until the visibility timeout, so the sweeper notices the silent job (no heartbeat for STALE_S) and
    re-enqueues it; a replacement worker finishes it once."""
    stack = make_stack()
    stack.start_worker("skin")
    stack.start_worker("skeleton")
    upload = stack.upload_fish()
    ids = [stack.submit_rig(upload) for _ in range(2)]
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        job = stack.client.get(f"/v1/jobs/{ids[0]}").json()
        if job["status"] == "running" and job["stage"] == "skeleton":
            break
        time.sleep(0.1)
    assert job["status"] == "running", job
    stack.stop_worker("skeleton", sig=__import__("signal").SIGKILL)
    stack.start_worker("skeleton")
    done = stack.wait_all(ids, 240)
    lost = sum(done[i]["status"] != "succeeded" for i in ids)
    assert lost == 0, {i: (done[i]["status"], done[i]["error"]) for i in ids}
    dupes = assert_exactly_once(stack, ids)
    row("worker_node_sigkill", "SIGKILL of a whole worker node (parent + child) mid-stage, then a new worker", lost,
        dupes, 0)
