"""The job store on a real SQLite file and a real PostgreSQL server (each test runs on both)."""
from __future__ import annotations

import hashlib
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any, TypeVar

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import inspect, text
from sqlalchemy.engine import make_url

from services.storage.db import make_engine
from services.storage.errors import ActiveJobLimit, InvalidPageToken, StorageUnavailable, VersionMismatch
from services.storage.ids import new_id
from services.storage.jobstore import ATTEMPTS_EXHAUSTED, JobStore
from services.storage.migrate import upgrade
from services.storage.models import Base
from services.storage.records import IdempotencyState, Job, JobOutput, JobStatus, StoredResponse, UploadKind
from tests.storage_servers import (  # noqa: F401
    POSTGRES_ADMIN_URL,
    TABLES,
    database_url,
    fresh_postgres_database,
    jobstore,
    postgres_url,
    sqlite_url,
)

pytestmark = pytest.mark.integration

T = TypeVar("T")
T0 = datetime.now(timezone.utc).replace(microsecond=0)  # fake clocks start here; real-clock tests run near it
RETENTION = timedelta(days=30)
REPO_ROOT = Path(__file__).resolve().parents[2]


class FakeClock:
    def __init__(self) -> None:
        self.now = T0

    def __call__(self) -> datetime:
        return self.now

    def advance(self, **delta: float) -> None:
        self.now += timedelta(**delta)


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def store(database_url: str, clock: FakeClock) -> Iterator[JobStore]:  # noqa: F811
    job_store = JobStore(database_url, clock=clock)
    yield job_store
    job_store.close()


def rig_job(store: JobStore, tenant_id: str, **kwargs: Any) -> Job:
    """A queued rig job (skeleton -> skin), kept for RETENTION after T0 unless ``expires_at`` says otherwise."""
    kwargs.setdefault("expires_at", T0 + RETENTION)
    return store.create_job(tenant_id, "rig", {"mesh": "u1"}, {"skeleton_spec": "mixamo"}, **kwargs)


def job(store: JobStore, job_id: str) -> Job:
    found = store.get_job_by_id(job_id)
    assert found is not None
    return found


def started(store: JobStore, job_id: str, stage: str, redelivered: bool = False) -> Job:
    claimed = store.start_stage(job_id, stage, redelivered=redelivered)
    assert claimed is not None, f"start_stage({stage!r}) was refused"
    return claimed


def output(name: str, size: int = 10) -> JobOutput:
    return JobOutput(
        name=name, kind="rig", media_type="model/gltf-binary", blob_key=f"jobs/j/s/{name}", bytes=size, sha256="0" * 64
    )


def run_together(n: int, work: Callable[[], T]) -> list[T]:
    """Run ``work`` in ``n`` threads released at the same instant; re-raise the first failure."""
    barrier = threading.Barrier(n)
    results: list[T] = []
    errors: list[BaseException] = []

    def target() -> None:
        barrier.wait()
        try:
            results.append(work())
        except BaseException as exc:  # reported to the test thread below
            errors.append(exc)

    threads = [threading.Thread(target=target, daemon=True) for _ in range(n)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(30)
    if errors:
        raise errors[0]
    return results


@pytest.fixture(params=["sqlite", "postgresql"])
def empty_database_url(request: pytest.FixtureRequest, sqlite_url: str) -> Iterator[str]:  # noqa: F811
    if request.param == "sqlite":
        yield sqlite_url
    else:
        with fresh_postgres_database() as url:
            yield url


def test_migrations_upgrade_an_empty_database(empty_database_url: str) -> None:
    # Two replicas starting at once, through the CLI (alembic keeps global state: one upgrade per process).
    replicas = [
        subprocess.Popen([sys.executable, "-m", "services.storage.migrate", empty_database_url], cwd=REPO_ROOT)
        for _ in range(2)
    ]
    assert [replica.wait(60) for replica in replicas] == [0, 0]
    upgrade(empty_database_url)  # and a later restart: a no-op
    engine = make_engine(empty_database_url)
    try:
        with engine.connect() as connection:
            assert set(inspect(connection).get_table_names()) == {*TABLES, "alembic_version"}
            assert connection.execute(text("SELECT version_num FROM alembic_version")).scalar_one() == "0003"
            # The migrations create exactly the schema the ORM models describe.
            assert compare_metadata(MigrationContext.configure(connection), Base.metadata) == []
    finally:
        engine.dispose()
    store = JobStore(empty_database_url)
    assert store.create_tenant("first").name == "first"
    store.close()


def test_api_keys_are_stored_as_hashes(store: JobStore, database_url: str) -> None:  # noqa: F811
    tenant = store.create_tenant("acme")
    other = store.ensure_tenant("local")
    assert store.ensure_tenant("local") == other and other.name == "local"
    assert not store.has_api_keys()
    issued = store.create_api_key(tenant.id)
    assert store.has_api_keys()
    assert issued.secret.startswith("p3d_") and len(issued.secret) > 40
    assert store.authenticate(issued.secret) == tenant
    assert store.authenticate(issued.secret + "x") is None
    assert store.authenticate("") is None
    engine = make_engine(database_url)
    with engine.connect() as connection:
        rows = connection.execute(text("SELECT * FROM api_keys")).all()
    engine.dispose()
    assert len(rows) == 1 and issued.secret not in repr(tuple(rows[0]))
    assert rows[0].key_hash == hashlib.sha256(issued.secret.encode()).hexdigest()
    assert rows[0].prefix == issued.api_key.prefix == issued.secret[:12]
    assert not store.revoke_api_key(other.id, issued.api_key.id)
    assert store.revoke_api_key(tenant.id, issued.api_key.id)
    assert not store.revoke_api_key(tenant.id, issued.api_key.id)
    assert store.authenticate(issued.secret) is None
    assert not store.has_api_keys()


def test_uploads_are_tenant_scoped(store: JobStore) -> None:
    tenant, other = store.create_tenant("a"), store.create_tenant("b")
    upload_id = new_id()
    created = store.create_upload(
        tenant.id,
        id=upload_id,
        blob_key=f"uploads/{tenant.id}/{upload_id}",
        filename="../../etc/pass\x00wd;.glb",
        kind="mesh",
        format="glb",
        media_type="model/gltf-binary",
        bytes=1234,
        sha256="a" * 64,
        metadata={"triangles": 5000, "bbox": [[0, 0, 0], [1, 2, 3]]},
        expires_at=T0 + timedelta(hours=2),
    )
    assert created.filename == "pass_wd_.glb"
    assert store.get_upload(tenant.id, upload_id) == created
    assert store.get_upload(other.id, upload_id) is None
    assert created.kind is UploadKind.MESH and created.metadata["bbox"] == [[0, 0, 0], [1, 2, 3]]
    assert created.created_at == T0 and created.expires_at == T0 + timedelta(hours=2)
    unnamed = store.create_upload(
        tenant.id, id=new_id(), blob_key="uploads/a/v", filename=None, kind="video", format="mp4",
        media_type="video/mp4", bytes=1, sha256="b" * 64, expires_at=T0 + RETENTION,
    )
    assert unnamed.filename is None and unnamed.metadata == {}
    with pytest.raises(ValueError):  # the kinds are mesh, video, rig
        store.create_upload(
            tenant.id, id=new_id(), blob_key="k", filename="f", kind="image", format="png", media_type="image/png",
            bytes=1, sha256="a", expires_at=T0 + RETENTION,
        )
    assert store.delete_upload(upload_id) and not store.delete_upload(upload_id)
    assert store.get_upload(tenant.id, upload_id) is None


def test_jobs_are_tenant_scoped(store: JobStore) -> None:
    tenant, other = store.create_tenant("a"), store.create_tenant("b")
    mine = rig_job(store, tenant.id)
    rig_job(store, other.id)
    assert store.get_job(tenant.id, mine.id) == mine
    assert store.get_job(other.id, mine.id) is None
    assert [j.id for j in store.list_jobs(tenant.id).jobs] == [mine.id]
    assert store.request_cancel(other.id, mine.id) is None
    assert job(store, mine.id).status is JobStatus.QUEUED
    assert store.count_active_jobs(tenant.id) == 1


def test_active_job_limit_is_checked_with_the_insert(store: JobStore) -> None:
    tenant, other = store.create_tenant("a"), store.create_tenant("b")
    first = store.create_job(tenant.id, "rig", expires_at=T0 + RETENTION, max_active=2)
    store.create_job(tenant.id, "rig", expires_at=T0 + RETENTION, max_active=2)
    with pytest.raises(ActiveJobLimit):
        store.create_job(tenant.id, "rig", expires_at=T0 + RETENTION, max_active=2)
    assert store.count_active_jobs(tenant.id) == 2  # nothing was written
    store.create_job(other.id, "rig", expires_at=T0 + RETENTION, max_active=2)  # per tenant
    store.request_cancel(tenant.id, first.id)  # a finished job frees its place
    store.create_job(tenant.id, "rig", expires_at=T0 + RETENTION, max_active=2)


def test_rig_job_lifecycle(store: JobStore, clock: FakeClock) -> None:
    tenant = store.create_tenant("a")
    created = rig_job(store, tenant.id, expires_at=T0 + timedelta(days=3))
    assert (created.status, created.stage, created.progress, created.attempts, created.version) == (
        JobStatus.QUEUED, None, 0, 0, 1
    )
    assert created.options == {"skeleton_spec": "mixamo"} and created.inputs == {"mesh": "u1"}
    assert created.outputs == ()
    clock.advance(seconds=5)
    running = store.start_stage(created.id, "skeleton")
    assert running is not None and running == job(store, created.id)
    assert (running.status, running.stage, running.attempts, running.version) == (JobStatus.RUNNING, "skeleton", 1, 2)
    assert running.started_at == T0 + timedelta(seconds=5)
    assert store.set_progress(created.id, 30)
    assert store.heartbeat(created.id)
    assert store.set_progress(created.id, 30)  # unchanged progress: heartbeat only, same version (ETag)
    assert job(store, created.id).version == 3 and not store.is_cancel_requested(created.id)
    assert store.add_output(created.id, output("joints.txt"))
    assert store.complete_stage(created.id, "skeleton", "skin")
    assert job(store, created.id).next_stage == "skin"
    assert store.start_stage(created.id, "skin")
    assert store.add_output(created.id, output("rig.glb"))
    # a redelivery rewrote it, with the method that made it
    assert store.add_output(created.id, {**output("rig.glb", size=99), "method": "model", "checkpoint": "skin-v1"})
    clock.advance(seconds=60)
    assert store.complete_stage(created.id, "skin", None)
    done = job(store, created.id)
    assert done.status is JobStatus.SUCCEEDED and done.progress == 100 and done.attempts == 1
    assert [(o["name"], o["bytes"]) for o in done.outputs] == [("joints.txt", 10), ("rig.glb", 99)]
    assert "method" not in done.outputs[0] and (done.outputs[1]["method"], done.outputs[1]["checkpoint"]) == (
        "model", "skin-v1")
    assert done.finished_at == T0 + timedelta(seconds=65)
    assert done.expires_at == done.finished_at + timedelta(days=3)  # retention counts from the end at the latest
    assert done.updated_at == done.finished_at and done.version == 9  # one bump per visible change
    times = (done.created_at, done.started_at, done.finished_at, done.heartbeat_at, done.expires_at)
    assert all(t is not None and t.tzinfo == timezone.utc for t in times)
    assert store.count_active_jobs(tenant.id) == 0


def terminal_jobs(store: JobStore, tenant_id: str) -> list[Job]:
    succeeded, failed, cancelled = (rig_job(store, tenant_id) for _ in range(3))
    for j in (succeeded, failed, cancelled):
        assert store.start_stage(j.id, "skeleton")
    assert store.succeed(succeeded.id)
    assert store.fail(failed.id, "not_a_character", "no humanoid found")
    assert store.request_cancel(tenant_id, cancelled.id) is not None and store.mark_cancelled(cancelled.id)
    return [job(store, j.id) for j in (succeeded, failed, cancelled)]


def test_terminal_jobs_never_change(store: JobStore, clock: FakeClock) -> None:
    tenant = store.create_tenant("a")
    ended = terminal_jobs(store, tenant.id)
    assert [j.status for j in ended] == [JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELLED]
    assert ended[1].error_code == "not_a_character" and ended[1].error_message == "no humanoid found"
    clock.advance(hours=1)
    for before in ended:
        assert store.start_stage(before.id, "skeleton") is None
        assert store.start_stage(before.id, "skeleton", redelivered=True) is None
        assert store.start_stage(before.id, "skin") is None
        assert not store.complete_stage(before.id, "skeleton", None)
        assert not store.set_progress(before.id, 50)
        assert not store.heartbeat(before.id)
        assert store.is_cancel_requested(before.id)  # a worker still on it should stop
        assert not store.add_output(before.id, output("late.glb"))
        assert not store.succeed(before.id)
        assert not store.fail(before.id, "late", "too late")
        assert not store.mark_cancelled(before.id)
        assert not store.requeue(before.id)
        assert store.request_cancel(tenant.id, before.id) == before
        assert job(store, before.id) == before


def test_stage_deliveries_only_move_forward(store: JobStore) -> None:
    tenant = store.create_tenant("a")
    queued = rig_job(store, tenant.id)
    assert not store.succeed(queued.id)
    assert not store.mark_cancelled(queued.id)
    assert not store.add_output(queued.id, output("x.glb"))
    assert not store.set_progress(queued.id, 10)
    assert not store.complete_stage(queued.id, "skeleton", "skin")
    assert store.start_stage("no-such-job", "skeleton") is None
    assert store.is_cancel_requested("no-such-job")
    assert store.start_stage(queued.id, "skeleton")
    assert store.start_stage(queued.id, "skeleton") is None  # a duplicate delivery while it runs
    assert store.start_stage(queued.id, "skin") is None  # skeleton has not completed
    assert not store.complete_stage(queued.id, "skin", None)  # not the running stage
    assert not store.mark_cancelled(queued.id)  # no cancel was requested
    assert store.complete_stage(queued.id, "skeleton", "skin")
    assert not store.complete_stage(queued.id, "skeleton", "skin")  # completed once only
    assert store.start_stage(queued.id, "skeleton", redelivered=True) is None  # a late copy of a finished stage
    assert store.start_stage(queued.id, "skin")
    assert job(store, queued.id).stage == "skin" and job(store, queued.id).version == 4
    with pytest.raises(ValueError):
        store.set_progress(queued.id, 101)
    with pytest.raises(ValueError):
        store.fail(queued.id, "", "no code")
    with pytest.raises(ValueError):
        store.create_job(tenant.id, "sculpt", expires_at=T0 + RETENTION)
    with pytest.raises(ValueError):
        store.create_job(tenant.id, "rig", expires_at=T0)


def test_cancellation(store: JobStore) -> None:
    tenant = store.create_tenant("a")
    queued = rig_job(store, tenant.id)
    cancelled = store.request_cancel(tenant.id, queued.id)
    assert cancelled is not None and cancelled.status is JobStatus.CANCELLED and cancelled.finished_at is not None
    assert store.start_stage(queued.id, "skeleton") is None  # its message arrives later: nothing to do

    running = rig_job(store, tenant.id)
    assert store.start_stage(running.id, "skeleton")
    flagged = store.request_cancel(tenant.id, running.id, expected_version=2)
    assert flagged is not None and flagged.status is JobStatus.RUNNING and flagged.cancel_requested
    with pytest.raises(VersionMismatch) as raised:
        store.request_cancel(tenant.id, running.id, expected_version=2)
    assert raised.value.current_version == 3
    assert store.is_cancel_requested(running.id)
    assert not store.set_progress(running.id, 40)  # the worker's signal to stop
    assert job(store, running.id).progress == 40
    assert store.mark_cancelled(running.id)
    assert job(store, running.id).status is JobStatus.CANCELLED

    between_stages = rig_job(store, tenant.id)
    assert store.start_stage(between_stages.id, "skeleton")
    store.request_cancel(tenant.id, between_stages.id)
    assert not store.complete_stage(between_stages.id, "skeleton", "skin")  # the stage boundary honours it
    assert job(store, between_stages.id).status is JobStatus.CANCELLED

    last_stage = rig_job(store, tenant.id)
    assert store.start_stage(last_stage.id, "skeleton")
    store.request_cancel(tenant.id, last_stage.id)
    assert store.complete_stage(last_stage.id, "skeleton", None)  # finished anyway: the result is kept
    assert job(store, last_stage.id).status is JobStatus.SUCCEEDED


def test_redeliveries_count_attempts_until_the_job_fails(store: JobStore) -> None:
    tenant = store.create_tenant("a")
    flaky = rig_job(store, tenant.id, max_attempts=3)
    assert store.start_stage(flaky.id, "skeleton")
    assert store.complete_stage(flaky.id, "skeleton", "skin")
    assert store.start_stage(flaky.id, "skin")
    assert store.requeue(flaky.id)  # the sweeper found its worker dead
    assert job(store, flaky.id).status is JobStatus.QUEUED
    assert started(store, flaky.id, "skin").attempts == 2
    assert started(store, flaky.id, "skin", redelivered=True).attempts == 3  # the broker gave the message back
    assert store.start_stage(flaky.id, "skin", redelivered=True) is None
    poisoned = job(store, flaky.id)
    assert poisoned.status is JobStatus.FAILED and poisoned.error_code == ATTEMPTS_EXHAUSTED

    recovered = rig_job(store, tenant.id, max_attempts=2)
    assert store.start_stage(recovered.id, "skeleton")
    assert store.requeue(recovered.id)
    assert store.requeue(recovered.id)  # re-publishing a queued job counts nothing by itself
    assert store.start_stage(recovered.id, "skeleton") and job(store, recovered.id).attempts == 2
    assert store.start_stage(recovered.id, "skeleton") is None  # the duplicate message of the double requeue
    assert store.complete_stage(recovered.id, "skeleton", "skin")
    assert store.start_stage(recovered.id, "skin") and job(store, recovered.id).attempts == 1  # per stage


def test_sweeper_finds_and_requeues_stale_jobs(store: JobStore, clock: FakeClock) -> None:
    tenant = store.create_tenant("a")
    lost_message = rig_job(store, tenant.id)
    dead_worker = rig_job(store, tenant.id)
    between_stages = rig_job(store, tenant.id)
    alive = rig_job(store, tenant.id)
    for j in (dead_worker, between_stages, alive):
        assert store.start_stage(j.id, "skeleton")
    assert store.complete_stage(between_stages.id, "skeleton", "skin")  # then the skin message was lost
    clock.advance(minutes=10)
    assert store.set_progress(alive.id, 50)
    stale = store.stale_jobs(clock.now, 300)
    assert {j.id for j in stale} == {lost_message.id, dead_worker.id, between_stages.id}
    assert {j.id for j in store.stale_jobs(clock.now, 300, status="running")} == {dead_worker.id, between_stages.id}
    cutoff = clock.now - timedelta(seconds=300)
    assert not store.requeue(alive.id, stale_before=cutoff)
    for j in stale:
        assert store.requeue(j.id, stale_before=cutoff)
    assert store.stale_jobs(clock.now, 300) == []
    # What the sweeper publishes, and what the deliveries then do:
    found = {j.id: j for j in stale}
    assert [found[j.id].next_stage or found[j.id].stage for j in (dead_worker, between_stages)] == ["skeleton", "skin"]
    assert started(store, dead_worker.id, "skeleton").attempts == 2
    assert started(store, between_stages.id, "skin").attempts == 1
    assert started(store, lost_message.id, "skeleton").attempts == 1
    assert job(store, alive.id).status is JobStatus.RUNNING


def test_concurrent_start_stage_has_one_winner(jobstore: JobStore) -> None:  # noqa: F811
    tenant = jobstore.create_tenant("a")
    for _ in range(5):
        contested = rig_job(jobstore, tenant.id)
        wins = run_together(2, lambda: jobstore.start_stage(contested.id, "skeleton") is not None)
        assert sorted(wins) == [False, True]
        assert job(jobstore, contested.id).attempts == 1 and job(jobstore, contested.id).version == 2


def test_concurrent_ensure_tenant_creates_one(jobstore: JobStore) -> None:  # noqa: F811
    tenants = run_together(3, lambda: jobstore.ensure_tenant("local", "Local tenant"))
    assert len(set(tenants)) == 1 and tenants[0].name == "Local tenant"


def test_concurrent_outputs_are_all_kept(jobstore: JobStore) -> None:  # noqa: F811
    tenant = jobstore.create_tenant("a")
    busy = rig_job(jobstore, tenant.id)
    assert jobstore.start_stage(busy.id, "skeleton")
    names = iter(f"part{i}.bin" for i in range(6))
    lock = threading.Lock()

    def add() -> bool:
        with lock:
            name = next(names)
        return jobstore.add_output(busy.id, output(name))

    assert run_together(6, add) == [True] * 6
    final = job(jobstore, busy.id)
    assert sorted(o["name"] for o in final.outputs) == [f"part{i}.bin" for i in range(6)] and final.version == 8


def test_pagination_is_stable_while_jobs_are_inserted(store: JobStore, clock: FakeClock) -> None:
    tenant, other = store.create_tenant("a"), store.create_tenant("b")
    existing = []
    for i in range(23):
        if i % 3 == 0:  # groups of three share a created_at: the id breaks the tie
            clock.advance(milliseconds=1)
        existing.append(rig_job(store, tenant.id).id)
        rig_job(store, other.id)
    seen: list[Job] = []
    token = None
    pages = 0
    while True:
        jobs, token = store.list_jobs(tenant.id, page_size=5, page_token=token)
        seen.extend(jobs)
        pages += 1
        clock.advance(milliseconds=1)
        rig_job(store, tenant.id)  # created between page reads
        if token is None:
            break
    assert pages == 5 and len(seen) == 23
    assert sorted(j.id for j in seen) == sorted(existing)
    keys = [(j.created_at, j.id) for j in seen]
    assert keys == sorted(keys, reverse=True) and len(set(keys)) == 23

    first = store.list_jobs(tenant.id, status="queued", page_size=2)
    assert first.next_page_token is not None
    assert len(store.list_jobs(tenant.id, status="queued", page_size=7, page_token=first.next_page_token).jobs) == 7
    for changed in (
        lambda t: store.list_jobs(tenant.id, page_token=t),
        lambda t: store.list_jobs(tenant.id, status="running", page_token=t),
        lambda t: store.list_jobs(tenant.id, status="queued", type="animate", page_token=t),
        lambda t: store.list_jobs(other.id, status="queued", page_token=t),
    ):
        with pytest.raises(InvalidPageToken):
            changed(first.next_page_token)
    for garbage in ("", "not-a-token", "eyJ0IjogMX0", first.next_page_token[:-3]):
        with pytest.raises(InvalidPageToken):
            store.list_jobs(tenant.id, status="queued", page_token=garbage)
    with pytest.raises(ValueError):
        store.list_jobs(tenant.id, page_size=101)


def test_list_filters(store: JobStore) -> None:
    tenant = store.create_tenant("a")
    rigs = [rig_job(store, tenant.id) for _ in range(3)]
    animate = store.create_job(tenant.id, "animate", {"rig": rigs[0].id}, expires_at=T0 + RETENTION)
    assert store.start_stage(rigs[0].id, "skeleton")
    assert [j.id for j in store.list_jobs(tenant.id, status="running").jobs] == [rigs[0].id]
    assert [j.id for j in store.list_jobs(tenant.id, type="animate").jobs] == [animate.id]
    assert len(store.list_jobs(tenant.id, status=JobStatus.QUEUED, type="rig").jobs) == 2


def test_queue_position_and_eta(store: JobStore, clock: FakeClock) -> None:
    a, b = store.create_tenant("a"), store.create_tenant("b")
    history = rig_job(store, a.id)
    assert store.eta_seconds(history) is None  # nothing to go on yet
    assert store.start_stage(history.id, "skeleton")
    clock.advance(seconds=100)
    assert store.succeed(history.id)
    assert store.eta_seconds(job(store, history.id)) == 0
    queued = []
    for tenant in (a, b, a):
        clock.advance(seconds=1)
        queued.append(rig_job(store, tenant.id))
    first, second, third = queued
    assert [store.queue_position(j) for j in (first, second, third)] == [0, 1, 2]
    assert store.eta_seconds(third) == 300
    assert store.eta_seconds(third, 0) == 100  # a position the caller already has
    assert store.eta_seconds(third, parallelism=2) == 200
    assert store.start_stage(first.id, "skeleton")
    assert store.queue_position(job(store, first.id)) is None
    assert [store.queue_position(job(store, j.id)) for j in (second, third)] == [0, 1]
    clock.advance(seconds=30)
    assert store.eta_seconds(job(store, first.id)) == 70  # from the mean run time
    assert store.set_progress(first.id, 25)
    assert store.eta_seconds(job(store, first.id)) == 90  # from its own progress


def test_queue_positions_from_a_snapshot(store: JobStore, clock: FakeClock) -> None:
    """The API's cheap positions (max_age_s) agree with exact counts: read once, kept up to date by this store's
    own submissions, dropped on its own changes; another process's changes show within max_age_s."""
    tenant = store.create_tenant("a")
    jobs = []
    for _ in range(4):
        clock.advance(seconds=1)
        jobs.append(rig_job(store, tenant.id))
    snap = [store.queue_position(j, max_age_s=60) for j in jobs]
    assert snap == [store.queue_position(j) for j in jobs] == [0, 1, 2, 3]
    clock.advance(seconds=1)
    jobs.append(rig_job(store, tenant.id))  # added to the snapshot
    assert store.queue_position(jobs[-1], max_age_s=60) == 4
    assert store.start_stage(jobs[0].id, "skeleton")  # a change through this store: a fresh read
    assert [store.queue_position(job(store, j.id), max_age_s=60) for j in jobs[1:]] == [0, 1, 2, 3]
    other = JobStore(store._engine.url.render_as_string(hide_password=False))  # another process's store
    try:
        assert other.start_stage(jobs[1].id, "skeleton")
        assert store.queue_position(job(store, jobs[4].id), max_age_s=60) == 3  # not seen yet
        assert store.queue_position(job(store, jobs[4].id), max_age_s=0.0) == 2
    finally:
        other.close()


def test_idempotency_keys(store: JobStore, clock: FakeClock) -> None:
    tenant, other = store.create_tenant("a"), store.create_tenant("b")
    body = {"status": "queued", "id": "j1", "outputs": [], "error": None}  # key order survives the round trip
    response = StoredResponse(202, body, {"Location": "/v1/jobs/j1", "Retry-After": "5"})
    assert store.idempotency_begin(tenant.id, "k1", "fp1").state is IdempotencyState.NEW
    assert store.idempotency_begin(tenant.id, "k1", "fp1") == (IdempotencyState.IN_FLIGHT, None)
    assert store.idempotency_begin(tenant.id, "k1", "fp2").state is IdempotencyState.MISMATCH
    assert store.idempotency_begin(other.id, "k1", "fp2").state is IdempotencyState.NEW  # keys are per tenant
    assert store.idempotency_complete(tenant.id, "k1", *response)
    assert not store.idempotency_complete(tenant.id, "k1", 500, None, {})  # done already
    state, stored = store.idempotency_begin(tenant.id, "k1", "fp1")
    assert state == "done" and stored == response and list(stored.body) == list(body)
    assert store.idempotency_begin(tenant.id, "k1", "fp2").state is IdempotencyState.MISMATCH
    store.idempotency_release(tenant.id, "k1")  # only in-flight keys are released
    assert store.idempotency_begin(tenant.id, "k1", "fp1").state is IdempotencyState.DONE

    assert store.idempotency_begin(tenant.id, "k2", "fp").state is IdempotencyState.NEW
    store.idempotency_release(tenant.id, "k2")  # the request failed before it had an effect
    assert store.idempotency_begin(tenant.id, "k2", "fp").state is IdempotencyState.NEW
    clock.advance(seconds=61)  # its holder died without completing or releasing
    assert store.idempotency_begin(tenant.id, "k2", "other").state is IdempotencyState.NEW

    clock.advance(hours=24)
    assert store.idempotency_begin(tenant.id, "k1", "fp2").state is IdempotencyState.NEW  # expired
    assert store.purge_idempotency_keys(clock.now) == 2  # k2 and b's k1; the renewed k1 stays
    assert store.idempotency_begin(tenant.id, "k1", "fp2").state is IdempotencyState.IN_FLIGHT
    with pytest.raises(ValueError):
        store.idempotency_begin(tenant.id, "k" * 256, "fp")


def test_concurrent_idempotency_begin_has_one_owner(jobstore: JobStore) -> None:  # noqa: F811
    tenant = jobstore.create_tenant("a")
    states = run_together(4, lambda: jobstore.idempotency_begin(tenant.id, "same-key", "fp").state)
    assert sorted(states) == sorted([IdempotencyState.NEW] + [IdempotencyState.IN_FLIGHT] * 3)


def test_retention_finds_expired_jobs_and_uploads(store: JobStore, clock: FakeClock) -> None:
    tenant = store.create_tenant("a")
    finished = rig_job(store, tenant.id, expires_at=T0 + timedelta(hours=1))
    late = rig_job(store, tenant.id, expires_at=T0 + timedelta(hours=1))
    assert store.start_stage(finished.id, "skeleton") and store.start_stage(late.id, "skeleton")
    assert store.fail(finished.id, "internal", "boom")
    store.create_upload(
        tenant.id, id="up1", blob_key="uploads/a/up1", filename="v.mp4", kind="video", format="mp4",
        media_type="video/mp4", bytes=1, sha256="b" * 64, expires_at=T0 + timedelta(hours=2),
    )
    assert store.expired_jobs(clock.now) == [] and store.expired_uploads(clock.now) == []
    clock.advance(hours=1)
    assert [j.id for j in store.expired_jobs(clock.now)] == [finished.id]  # not the job still running
    clock.advance(minutes=30)
    assert store.succeed(late.id)  # it ended past its expiry: it is kept an hour from now
    assert job(store, late.id).expires_at == clock.now + timedelta(hours=1)
    clock.advance(minutes=45)
    assert [j.id for j in store.expired_jobs(clock.now)] == [finished.id]
    assert [u.id for u in store.expired_uploads(clock.now)] == ["up1"]
    assert store.delete_job(finished.id) and not store.delete_job(finished.id)
    clock.advance(hours=1)
    assert [j.id for j in store.expired_jobs(clock.now)] == [late.id]


def test_times_come_back_as_utc(database_url: str) -> None:  # noqa: F811
    plus_five = timezone(timedelta(hours=5))
    store = JobStore(database_url, clock=lambda: T0.astimezone(plus_five))
    created = job(store, rig_job(store, store.create_tenant("tz").id).id)
    store.close()
    assert created.created_at == T0 and created.created_at.tzinfo == timezone.utc
    assert created.heartbeat_at.tzinfo == timezone.utc and created.expires_at.tzinfo == timezone.utc


def test_unreachable_database_is_storage_unavailable(tmp_path: Path) -> None:
    for url in ("postgresql://postgres@127.0.0.1:9/none", f"sqlite:///{tmp_path}/missing/dir/jobs.db"):
        store = JobStore(url)
        with pytest.raises(StorageUnavailable):
            store.ping()
        with pytest.raises(StorageUnavailable):
            store.create_tenant("x")
        with pytest.raises(StorageUnavailable):
            upgrade(url)
        store.close()


def test_a_pooled_connection_killed_while_idle_is_replaced(postgres_url: str, monkeypatch) -> None:
    """PostgreSQL restarted (or its backends terminated) while the API's pool sat idle: after PING_IDLE_S the
    checkout ping notices and the pool reconnects, so no request fails; a connection checked out again sooner
    fails once with StorageUnavailable (503) and the pool then reconnects."""
    import psycopg

    from services.storage import db

    store = JobStore(postgres_url)
    try:
        def kill_backends() -> None:
            name = make_url(postgres_url).database
            with psycopg.connect(POSTGRES_ADMIN_URL, autocommit=True) as admin:
                admin.execute("SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                              "WHERE datname = %s AND pid <> pg_backend_pid()", (name,))

        assert store.get_job_by_id("nope") is None  # a pooled connection now exists
        kill_backends()
        monkeypatch.setattr(db, "PING_IDLE_S", 0.0)  # as if it had been idle long enough
        assert store.get_job_by_id("nope") is None
        monkeypatch.setattr(db, "PING_IDLE_S", 3600.0)
        kill_backends()
        with pytest.raises(StorageUnavailable):
            store.get_job_by_id("nope")
        assert store.get_job_by_id("nope") is None
    finally:
        store.close()
