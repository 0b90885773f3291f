"""The job store: tenants and API keys, uploads, jobs and their state machine, idempotency keys.

The job table, not Celery's result backend, is the source of truth. Every state change is one transaction that
locks the job row (SELECT ... FOR UPDATE on PostgreSQL, BEGIN IMMEDIATE on SQLite), so concurrent deliveries,
cancels and sweeps serialise; a terminal job never changes again.

    queued  --start_stage--> running
    running --complete_stage(stage, next)--> running, next_stage pending --start_stage(next)--> running
    running --complete_stage(stage, None) | succeed--> succeeded
    running --requeue--> queued (stages kept: the next start of an unfinished stage counts one more attempt)
    queued | running --fail--> failed
    queued  --request_cancel--> cancelled
    running --request_cancel--> running with cancel_requested
            --mark_cancelled | start_stage | complete_stage | requeue--> cancelled
    a start beyond max_attempts --> failed ("attempts_exhausted"): the poison-pill guard for acks_late loops

The stage plan lives with the caller (which names the next stage on completion); the store only lets a job move
forward: a delivery of a stage that already completed, or that another delivery is running, does nothing.
Every method raises StorageUnavailable when the database cannot be reached or times out.
"""
from __future__ import annotations

from collections.abc import Callable, Iterator
import bisect
import threading
import time
from contextlib import contextmanager, nullcontext
from datetime import datetime, timedelta
from typing import Any, TypeVar

from sqlalchemy import String, and_, delete, func, or_, select, text, type_coerce
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from services.storage import page_tokens
from services.storage.api_keys import display_prefix, generate_key, hash_key
from services.storage.clock import Clock, utc_now
from services.storage.db import db_errors, make_engine, reader, write_lock, writer
from services.storage.errors import ActiveJobLimit, VersionMismatch
from services.storage.filenames import sanitize_filename
from services.storage.ids import new_id
from services.storage.models import DONE, IN_FLIGHT, ApiKeyRow, IdempotencyKeyRow, JobRow, TenantRow, UploadRow
from services.storage.records import (
    ACTIVE_STATUSES,
    ApiKey,
    IdempotencyBegin,
    IdempotencyState,
    IssuedApiKey,
    Job,
    JobOutput,
    JobPage,
    JobStatus,
    JobType,
    StoredResponse,
    Tenant,
    Upload,
    UploadKind,
)

T = TypeVar("T")

IDEMPOTENCY_TTL = timedelta(hours=24)
IDEMPOTENCY_LEASE = timedelta(seconds=60)  # an in-flight key older than this belongs to a request that died
MAX_PAGE_SIZE = 100
MAX_ERROR_MESSAGE = 4000
ATTEMPTS_EXHAUSTED = "attempts_exhausted"


RUN_MEAN_TTL_S = 10.0


class JobStore:
    def __init__(self, database_url: str, *, clock: Clock = utc_now) -> None:
        """``database_url``: ``sqlite:///path/to/file.db`` or ``postgresql://user@host/db``. The schema must
        exist: run ``services.storage.migrate.upgrade(database_url)`` at start-up first."""
        self._engine = make_engine(database_url)
        self._reader = reader(self._engine)  # every read below is one statement: autocommit is safe
        self._writer = writer(self._engine)
        self._write_lock = write_lock(self._engine)
        self._clock = clock
        # (job type, history) -> (monotonic time, mean run seconds or None): ETAs are estimates, and every status read of a
        # queued job needs one, so the history query runs at most every RUN_MEAN_TTL_S per type and process
        self._run_means: dict[tuple[str, int], tuple[float, float | None]] = {}
        self._run_means_lock = threading.Lock()
        self._has_keys: tuple[float, bool] | None = None  # (monotonic time, answer) of has_api_keys
        # (monotonic time, sorted (created_at as stored, id) of the queued jobs) for queue_position(max_age_s=...)
        self._queue: tuple[float, list[tuple[Any, str]]] | None = None
        impl = JobRow.created_at.type.dialect_impl(self._engine.dialect)
        self._stored_time = impl.bind_processor(self._engine.dialect) or (lambda t: t)
        self._queue_lock = threading.Lock()

    def close(self) -> None:
        self._engine.dispose()

    @contextmanager
    def _tx(self, write: bool = False) -> Iterator[Session]:
        with (self._write_lock() if write else nullcontext()), db_errors(), \
                Session(self._writer if write else self._reader, expire_on_commit=False) as session:
            with session.begin():
                yield session

    def ping(self) -> None:
        """Raise StorageUnavailable unless the database answers (readiness probe)."""
        with self._tx() as session:
            session.execute(text("SELECT 1"))

    # -- tenants and API keys ----------------------------------------------------------------------------------

    def create_tenant(self, name: str) -> Tenant:
        row = TenantRow(id=new_id(), name=name, created_at=self._clock())
        with self._tx(write=True) as session:
            session.add(row)
        return _tenant(row)

    def ensure_tenant(self, tenant_id: str, name: str | None = None) -> Tenant:
        """The tenant with this id, created (named ``name`` or its id) if missing: for fixed ids such as the
        embedded mode's single local tenant. Safe to call from several processes at once."""
        try:
            with self._tx(write=True) as session:
                row = session.get(TenantRow, tenant_id)
                if row is None:
                    row = TenantRow(id=tenant_id, name=name or tenant_id, created_at=self._clock())
                    session.add(row)
                return _tenant(row)
        except IntegrityError:  # created concurrently: it exists now
            return self.ensure_tenant(tenant_id, name)

    def create_api_key(self, tenant_id: str) -> IssuedApiKey:
        """A new key for the tenant; its plaintext is in the result and nowhere else."""
        secret = generate_key()
        row = ApiKeyRow(
            id=new_id(),
            tenant_id=tenant_id,
            key_hash=hash_key(secret),
            prefix=display_prefix(secret),
            created_at=self._clock(),
            revoked_at=None,
        )
        with self._tx(write=True) as session:
            session.add(row)
        self._has_keys = None
        return IssuedApiKey(ApiKey(row.id, row.tenant_id, row.prefix, row.created_at, row.revoked_at), secret)

    def revoke_api_key(self, tenant_id: str, key_id: str) -> bool:
        with self._tx(write=True) as session:
            row = session.get(ApiKeyRow, key_id, with_for_update=True)
            if row is None or row.tenant_id != tenant_id or row.revoked_at is not None:
                return False
            row.revoked_at = self._clock()
            self._has_keys = None
            return True

    def has_api_keys(self, max_age_s: float = 0.0) -> bool:
        """Whether any unrevoked key exists (the API requires keys once one does). With ``max_age_s``, an answer
        read at most that long ago is reused; a key created or revoked through this store invalidates it."""
        now = time.monotonic()
        if self._has_keys is not None and now - self._has_keys[0] < max_age_s:
            return self._has_keys[1]
        query = select(ApiKeyRow.id).where(ApiKeyRow.revoked_at.is_(None)).limit(1)
        with self._tx() as session:
            found = session.scalar(query) is not None
        self._has_keys = (now, found)
        return found

    def authenticate(self, key: str) -> Tenant | None:
        """The tenant owning ``key``, or None for an unknown or revoked key."""
        query = (
            select(TenantRow)
            .join(ApiKeyRow, ApiKeyRow.tenant_id == TenantRow.id)
            .where(ApiKeyRow.key_hash == hash_key(key), ApiKeyRow.revoked_at.is_(None))
        )
        with self._tx() as session:
            row = session.scalars(query).one_or_none()
            return None if row is None else _tenant(row)

    # -- uploads -----------------------------------------------------------------------------------------------

    def create_upload(
        self,
        tenant_id: str,
        *,
        id: str,
        blob_key: str,
        filename: str | None,
        kind: UploadKind | str,
        format: str,
        media_type: str,
        bytes: int,
        sha256: str,
        metadata: dict[str, Any] | None = None,
        expires_at: datetime,
    ) -> Upload:
        """Record a stored blob. ``id`` comes from the caller (e.g. ``ids.new_id()``) before the blob is written,
        so that the blob can live at ``blob_keys.upload_key(tenant_id, id)``; ``filename`` is sanitised here."""
        row = UploadRow(
            id=id,
            tenant_id=tenant_id,
            blob_key=blob_key,
            filename=None if filename is None else sanitize_filename(filename),
            kind=UploadKind(kind).value,
            format=format,
            media_type=media_type,
            bytes=bytes,
            sha256=sha256,
            meta=dict(metadata or {}),
            created_at=self._clock(),
            expires_at=expires_at,
        )
        with self._tx(write=True) as session:
            session.add(row)
        return _upload(row)

    def get_upload(self, tenant_id: str, upload_id: str) -> Upload | None:
        """None also when the upload belongs to another tenant."""
        with self._tx() as session:
            row = session.get(UploadRow, upload_id)
            return None if row is None or row.tenant_id != tenant_id else _upload(row)

    def delete_upload(self, upload_id: str) -> bool:
        with self._tx(write=True) as session:
            return session.execute(delete(UploadRow).where(UploadRow.id == upload_id)).rowcount > 0

    # -- jobs: the API's side ----------------------------------------------------------------------------------

    def create_job(
        self,
        tenant_id: str,
        type: JobType | str,
        inputs: dict[str, Any] | None = None,
        options: dict[str, Any] | None = None,
        *,
        max_attempts: int = 3,
        expires_at: datetime,
        max_active: int | None = None,
    ) -> Job:
        """A queued job. ``expires_at`` is when its record and outputs may go; a job that ends later keeps them
        for as long again after it ends (its retention counts from the end at the latest). With ``max_active``,
        raises ActiveJobLimit instead when the tenant already has that many queued or running jobs (checked in
        the same write transaction; on SQLite writers are serialised, so the limit is exact there)."""
        now = self._clock()
        if max_attempts < 1 or expires_at <= now:
            raise ValueError("max_attempts must be >= 1 and expires_at in the future")
        row = JobRow(
            id=new_id(),
            tenant_id=tenant_id,
            type=JobType(type).value,
            status=JobStatus.QUEUED.value,
            stage=None,
            next_stage=None,
            progress=0,
            options=dict(options or {}),
            inputs=dict(inputs or {}),
            outputs=[],
            error_code=None,
            error_message=None,
            attempts=0,
            max_attempts=max_attempts,
            cancel_requested=False,
            created_at=now,
            started_at=None,
            finished_at=None,
            updated_at=now,
            expires_at=expires_at,
            heartbeat_at=now,
            version=1,
        )
        with self._tx(write=True) as session:
            if max_active is not None and session.scalar(self._active_count(tenant_id)) >= max_active:
                raise ActiveJobLimit(max_active)
            session.add(row)
        with self._queue_lock:
            if self._queue is not None:
                bisect.insort(self._queue[1], (self._stored_time(row.created_at), row.id))
        return _job(row)

    def get_job(self, tenant_id: str, job_id: str) -> Job | None:
        """None also when the job belongs to another tenant."""
        job = self.get_job_by_id(job_id)
        return job if job is not None and job.tenant_id == tenant_id else None

    def get_job_by_id(self, job_id: str) -> Job | None:
        """Any tenant's job: for workers and sweepers, which act on job ids alone. The API uses get_job."""
        # a Core read: every status poll lands here, and the ORM's identity map and unit of work cost 2-3x
        query = select(JobRow.__table__).where(JobRow.id == job_id)
        with db_errors(), self._reader.connect() as conn:
            row = conn.execute(query).first()
        return None if row is None else _job(row)

    def list_jobs(
        self,
        tenant_id: str,
        *,
        status: JobStatus | str | None = None,
        type: JobType | str | None = None,
        page_size: int = 20,
        page_token: str | None = None,
    ) -> JobPage:
        """Newest first, keyset-paginated on (created_at, id): paging while jobs are created neither repeats nor
        skips a job that existed when the first page was read. Raises InvalidPageToken (a ValueError) when the
        token is malformed or was issued for another tenant, status or type."""
        if not 1 <= page_size <= MAX_PAGE_SIZE:
            raise ValueError(f"page_size must be in 1..{MAX_PAGE_SIZE}, got {page_size}")
        status_value = None if status is None else JobStatus(status).value
        type_value = None if type is None else JobType(type).value
        digest = page_tokens.filter_digest(tenant_id, status_value, type_value)
        query = select(JobRow).where(JobRow.tenant_id == tenant_id)
        if status_value is not None:
            query = query.where(JobRow.status == status_value)
        if type_value is not None:
            query = query.where(JobRow.type == type_value)
        if page_token is not None:
            after = page_tokens.decode(page_token, digest)
            query = query.where(
                or_(
                    JobRow.created_at < after.created_at,
                    and_(JobRow.created_at == after.created_at, JobRow.id < after.id),
                )
            )
        query = query.order_by(JobRow.created_at.desc(), JobRow.id.desc()).limit(page_size + 1)
        with self._tx() as session:
            rows = list(session.scalars(query))
        jobs = [_job(row) for row in rows[:page_size]]
        token = None
        if len(rows) > page_size:
            token = page_tokens.encode(page_tokens.Cursor(jobs[-1].created_at, jobs[-1].id), digest)
        return JobPage(jobs, token)

    def count_active_jobs(self, tenant_id: str) -> int:
        """Queued plus running jobs of the tenant, for concurrency limits."""
        with self._tx() as session:
            return int(session.scalar(self._active_count(tenant_id)) or 0)

    @staticmethod
    def _active_count(tenant_id: str):
        return select(func.count()).where(
            JobRow.tenant_id == tenant_id, JobRow.status.in_([s.value for s in ACTIVE_STATUSES])
        )

    def queue_position(self, job: Job, max_age_s: float = 0.0) -> int | None:
        """How many queued jobs, of any tenant, were created before this one; None unless it is queued. With
        ``max_age_s``, counted in a snapshot of the queue read at most that long ago (plus the jobs created and
        less the jobs changed through this store since): one query per interval instead of a count per call."""
        if job.status is not JobStatus.QUEUED:
            return None
        if max_age_s > 0:
            with self._queue_lock:
                snapshot = self._queue
            if snapshot is None or time.monotonic() - snapshot[0] >= max_age_s:
                read_at = time.monotonic()
                # times as stored (SQLite: fixed-width text), not parsed: thousands of rows a second otherwise
                query = (select(type_coerce(JobRow.created_at, String), JobRow.id)
                         .where(JobRow.status == JobStatus.QUEUED.value).order_by(JobRow.created_at, JobRow.id))
                with db_errors(), self._reader.connect() as conn:
                    snapshot = (read_at, [tuple(r) for r in conn.execute(query)])
                with self._queue_lock:
                    self._queue = snapshot
            return bisect.bisect_left(snapshot[1], (self._stored_time(job.created_at), job.id))
        query = select(func.count()).where(
            JobRow.status == JobStatus.QUEUED.value,
            or_(
                JobRow.created_at < job.created_at,
                and_(JobRow.created_at == job.created_at, JobRow.id < job.id),
            ),
        )
        with self._tx() as session:
            return int(session.scalar(query) or 0)

    def eta_seconds(
        self, job: Job, queue_position: int | None = None, *, parallelism: int = 1, history: int = 20
    ) -> int | None:
        """A rough estimate of the seconds until the job ends: 0 once it has; for a running job with progress,
        its elapsed time scaled by the progress; otherwise from the mean run time of the last ``history``
        succeeded jobs of its type (a queued job waits behind ``queue_position`` others, computed when not
        given, ``parallelism`` at a time). None with neither progress nor history to go on."""
        if job.status.terminal:
            return 0
        now = self._clock()
        if job.status is JobStatus.RUNNING and job.started_at is not None and job.progress > 0:
            elapsed = (now - job.started_at).total_seconds()
            return round(elapsed * (100 - job.progress) / job.progress)
        mean = self.mean_run_seconds(job.type.value, history)
        if mean is None:
            return None
        if job.status is JobStatus.RUNNING:
            elapsed = (now - job.started_at).total_seconds() if job.started_at else 0.0
            return round(max(mean - elapsed, 0.0))
        ahead = self.queue_position(job) if queue_position is None else queue_position
        return round(((ahead or 0) // max(parallelism, 1) + 1) * mean)

    def mean_run_seconds(self, job_type: str, history: int = 20) -> float | None:
        """Mean run time of the last ``history`` succeeded jobs of a type (None without any), cached for
        RUN_MEAN_TTL_S; a success recorded through this store refreshes it at once."""
        now = time.monotonic()
        with self._run_means_lock:
            cached = self._run_means.get((job_type, history))
        if cached is not None and now - cached[0] < RUN_MEAN_TTL_S:
            return cached[1]
        query = (
            select(JobRow.started_at, JobRow.finished_at)
            .where(JobRow.type == job_type, JobRow.status == JobStatus.SUCCEEDED.value,
                   JobRow.started_at.is_not(None))
            .order_by(JobRow.finished_at.desc())
            .limit(history)
        )
        with self._tx() as session:
            runs = [(finished - started).total_seconds() for started, finished in session.execute(query)]
        mean = sum(runs) / len(runs) if runs else None
        with self._run_means_lock:
            self._run_means[(job_type, history)] = (now, mean)
        return mean

    def request_cancel(self, tenant_id: str, job_id: str, *, expected_version: int | None = None) -> Job | None:
        """Cancel a queued job at once; flag a running one for its worker to stop at the next check; leave a
        finished one as it is. Returns the job after the change (None if not found for this tenant). With
        ``expected_version`` (If-Match), raises VersionMismatch when the job has changed since."""

        def change(row: JobRow, now: datetime) -> Job | None:
            if row.tenant_id != tenant_id:
                return None
            if expected_version is not None and row.version != expected_version:
                raise VersionMismatch(row.version)
            if row.status == JobStatus.QUEUED:
                self._finish(row, JobStatus.CANCELLED, now)
            elif row.status == JobStatus.RUNNING and not row.cancel_requested:
                row.cancel_requested = True
                self._touch(row, now)
            return _job(row)

        return self._change_job(job_id, change, None)

    # -- jobs: the workers' side -------------------------------------------------------------------------------

    def start_stage(self, job_id: str, stage: str, *, redelivered: bool = False) -> Job | None:
        """Claim ``stage`` for this delivery: the running job to work on, or None to do nothing and ack.

        Accepted: the first stage of a new job; the ``next_stage`` named by complete_stage; the current stage
        again when the job was requeued, or when the broker says the message is a ``redelivered`` one (its
        first holder died), each counting one more attempt. None: the job ended or was cancelled (a pending
        cancel takes effect here), the stage already completed or is running under another delivery, or the
        attempts are used up (then the job is failed here with "attempts_exhausted")."""

        def change(row: JobRow, now: datetime) -> Job | None:
            if JobStatus(row.status).terminal:
                return None
            if row.cancel_requested:
                self._finish(row, JobStatus.CANCELLED, now)
                return None
            if row.next_stage is not None:
                if stage != row.next_stage:  # e.g. the stage that just completed, delivered again
                    return None
                attempts = 1
            elif row.stage is None:  # the first start
                attempts = 1
            elif stage == row.stage and (row.status == JobStatus.QUEUED or redelivered):
                attempts = row.attempts + 1
            else:
                return None
            if attempts > row.max_attempts:
                message = f"stage {stage!r} was started {row.max_attempts} times without finishing"
                self._finish(row, JobStatus.FAILED, now, ATTEMPTS_EXHAUSTED, message)
                return None
            row.status = JobStatus.RUNNING.value
            row.stage = stage
            row.next_stage = None
            row.attempts = attempts
            row.started_at = row.started_at or now
            row.heartbeat_at = now
            self._touch(row, now)
            return _job(row)

        return self._change_job(job_id, change, None)

    def complete_stage(self, job_id: str, stage: str, next_stage: str | None) -> bool:
        """``stage`` finished: the job succeeds when ``next_stage`` is None (even with a cancel pending: the work
        is done), else it waits for ``next_stage``, which the sweeper re-enqueues if its message is lost. True:
        enqueue ``next_stage``. False: nothing changed, because ``stage`` is not the running, unfinished stage,
        or a pending cancel took effect here instead."""

        def change(row: JobRow, now: datetime) -> bool:
            if row.status != JobStatus.RUNNING or row.stage != stage or row.next_stage is not None:
                return False
            if next_stage is None:
                self._finish(row, JobStatus.SUCCEEDED, now)
                return True
            if row.cancel_requested:
                self._finish(row, JobStatus.CANCELLED, now)
                return False
            row.next_stage = next_stage
            row.heartbeat_at = now
            self._touch(row, now)
            return True

        return self._change_job(job_id, change, False)

    def set_progress(self, job_id: str, progress: int) -> bool:
        """Record progress (0-100) and a heartbeat. True: keep going; False: stop, because the job is no
        longer running or a cancel was requested (then call mark_cancelled)."""
        if not 0 <= progress <= 100:
            raise ValueError(f"progress must be in 0..100, got {progress}")
        return self._beat(job_id, progress)

    def heartbeat(self, job_id: str) -> bool:
        """A sign of life from a long step without progress to report; returns like set_progress."""
        return self._beat(job_id, None)

    def _beat(self, job_id: str, progress: int | None) -> bool:
        def change(row: JobRow, now: datetime) -> bool:
            if row.status != JobStatus.RUNNING:
                return False
            row.heartbeat_at = now  # not a visible change: pollers keep their ETag
            if progress is not None and progress != row.progress:
                row.progress = progress
                self._touch(row, now)
            return not row.cancel_requested

        return self._change_job(job_id, change, False)

    def is_cancel_requested(self, job_id: str) -> bool:
        """Whether the worker should stop: a cancel was requested, or the job is gone or already ended."""
        job = self.get_job_by_id(job_id)
        return job is None or job.cancel_requested or job.status.terminal

    def add_output(self, job_id: str, output: JobOutput) -> bool:
        """Attach an output to a running job; an output of the same name is replaced, so a redelivered stage
        that rewrites its blobs leaves one entry each. False if the job is not running."""

        def change(row: JobRow, now: datetime) -> bool:
            if row.status != JobStatus.RUNNING:
                return False
            entry = JobOutput(
                name=output["name"],
                kind=output["kind"],
                media_type=output["media_type"],
                blob_key=output["blob_key"],
                bytes=output["bytes"],
                sha256=output["sha256"],
            )
            if "method" in output:
                entry.update(method=output["method"], checkpoint=output.get("checkpoint"))
            names = [item["name"] for item in row.outputs]
            outputs = list(row.outputs)  # a new list, so the ORM sees the JSON change
            if entry["name"] in names:
                outputs[names.index(entry["name"])] = entry
            else:
                outputs.append(entry)
            row.outputs = outputs
            self._touch(row, now)
            return True

        return self._change_job(job_id, change, False)

    def succeed(self, job_id: str) -> bool:
        """running -> succeeded (progress 100), whatever its stage. False from any other state."""

        def change(row: JobRow, now: datetime) -> bool:
            if row.status != JobStatus.RUNNING:
                return False
            self._finish(row, JobStatus.SUCCEEDED, now)
            return True

        done = self._change_job(job_id, change, False)
        if done:
            with self._run_means_lock:
                self._run_means.clear()
        return done

    def fail(self, job_id: str, code: str, message: str) -> bool:
        """queued | running -> failed with a stable machine-readable ``code``. False once terminal."""
        if not 0 < len(code) <= 64:
            raise ValueError("error code must be 1..64 characters")

        def change(row: JobRow, now: datetime) -> bool:
            if JobStatus(row.status).terminal:
                return False
            self._finish(row, JobStatus.FAILED, now, code, message[:MAX_ERROR_MESSAGE])
            return True

        return self._change_job(job_id, change, False)

    def mark_cancelled(self, job_id: str) -> bool:
        """The worker saw the cancel flag and stopped: running (cancel requested) -> cancelled."""

        def change(row: JobRow, now: datetime) -> bool:
            if JobStatus(row.status).terminal or not row.cancel_requested:
                return False
            self._finish(row, JobStatus.CANCELLED, now)
            return True

        return self._change_job(job_id, change, False)

    def requeue(self, job_id: str, *, stale_before: datetime | None = None) -> bool:
        """Call before publishing the job's stage (``next_stage or stage``) again, from the sweeper or from a
        worker retrying a transient error: running -> queued, heartbeat reset to now. True: publish. False:
        the job ended, a pending cancel took effect here, or (with ``stale_before``) it showed a sign of life
        at or after ``stale_before``, so its worker is alive."""

        def change(row: JobRow, now: datetime) -> bool:
            if JobStatus(row.status).terminal:
                return False
            if stale_before is not None and row.heartbeat_at >= stale_before:
                return False
            if row.cancel_requested:
                self._finish(row, JobStatus.CANCELLED, now)
                return False
            if row.status == JobStatus.RUNNING:
                row.status = JobStatus.QUEUED.value
                self._touch(row, now)
            row.heartbeat_at = now
            return True

        return self._change_job(job_id, change, False)

    # -- sweeping and retention --------------------------------------------------------------------------------

    def stale_jobs(
        self, now: datetime, stale_s: float, *, status: JobStatus | str | None = None, limit: int = 100
    ) -> list[Job]:
        """Queued or running jobs (or only ``status``) without a sign of life in the ``stale_s`` seconds before
        ``now``, oldest first: their messages may be lost. For each: requeue(job.id, stale_before=now -
        stale_s), and publish ``job.next_stage or job.stage`` (or the first stage when both are None) if True."""
        statuses = [JobStatus(status).value] if status is not None else [s.value for s in ACTIVE_STATUSES]
        query = (
            select(JobRow)
            .where(JobRow.status.in_(statuses), JobRow.heartbeat_at < now - timedelta(seconds=stale_s))
            .order_by(JobRow.heartbeat_at)
            .limit(limit)
        )
        with self._tx() as session:
            return [_job(row) for row in session.scalars(query)]

    def expired_jobs(self, now: datetime, *, limit: int = 100) -> list[Job]:
        """Finished jobs past expires_at. Delete their blobs (blob_keys.job_prefix) before delete_job, so that a
        crash in between leaves the row to retry."""
        query = (
            select(JobRow)
            .where(JobRow.expires_at <= now, JobRow.status.not_in([s.value for s in ACTIVE_STATUSES]))
            .order_by(JobRow.expires_at)
            .limit(limit)
        )
        with self._tx() as session:
            return [_job(row) for row in session.scalars(query)]

    def expired_uploads(self, now: datetime, *, limit: int = 100) -> list[Upload]:
        """Uploads past expires_at; delete the blob before delete_upload."""
        query = select(UploadRow).where(UploadRow.expires_at <= now).order_by(UploadRow.expires_at).limit(limit)
        with self._tx() as session:
            return [_upload(row) for row in session.scalars(query)]

    def delete_job(self, job_id: str) -> bool:
        with self._tx(write=True) as session:
            return session.execute(delete(JobRow).where(JobRow.id == job_id)).rowcount > 0

    # -- idempotency keys --------------------------------------------------------------------------------------

    def idempotency_begin(
        self,
        tenant_id: str,
        key: str,
        fingerprint: str,
        *,
        ttl: timedelta = IDEMPOTENCY_TTL,
        lease: timedelta = IDEMPOTENCY_LEASE,
    ) -> IdempotencyBegin:
        """Claim ``key`` for a request whose payload digest is ``fingerprint``; returns (state, response).
        NEW: the caller owns the key (also when it expired after ``ttl`` or its holder has been in flight past
        ``lease``) and must end with idempotency_complete or idempotency_release. IN_FLIGHT (409), MISMATCH
        (422), DONE (replay the stored response)."""
        if not 0 < len(key) <= 255:
            raise ValueError("idempotency keys are 1..255 characters")
        try:
            return self._claim(tenant_id, key, fingerprint, ttl, lease)
        except IntegrityError:  # a concurrent request inserted the key first: the second look finds its row
            return self._claim(tenant_id, key, fingerprint, ttl, lease)

    def _claim(
        self, tenant_id: str, key: str, fingerprint: str, ttl: timedelta, lease: timedelta
    ) -> IdempotencyBegin:
        with self._tx(write=True) as session:
            now = self._clock()
            row = session.get(IdempotencyKeyRow, (tenant_id, key), with_for_update=True)
            if row is None:
                row = IdempotencyKeyRow(tenant_id=tenant_id, key=key)
                session.add(row)
            elif row.expires_at > now and (row.state == DONE or row.created_at > now - lease):
                if row.fingerprint != fingerprint:
                    return IdempotencyBegin(IdempotencyState.MISMATCH, None)
                if row.state == IN_FLIGHT:
                    return IdempotencyBegin(IdempotencyState.IN_FLIGHT, None)
                stored = StoredResponse(row.response_status or 0, row.response_body, row.response_headers or {})
                return IdempotencyBegin(IdempotencyState.DONE, stored)
            row.fingerprint = fingerprint
            row.state = IN_FLIGHT
            row.response_status = row.response_body = row.response_headers = None
            row.created_at = now
            row.expires_at = now + ttl
            session.flush()
            return IdempotencyBegin(IdempotencyState.NEW, None)

    def idempotency_complete(
        self, tenant_id: str, key: str, status: int, body: Any, headers: dict[str, str]
    ) -> bool:
        """Store the response (``body`` a JSON value) to replay for this key; False if it is no longer in flight."""
        with self._tx(write=True) as session:
            row = session.get(IdempotencyKeyRow, (tenant_id, key), with_for_update=True)
            if row is None or row.state != IN_FLIGHT:
                return False
            row.state = DONE
            row.response_status = status
            row.response_body = body
            row.response_headers = dict(headers)
            return True

    def idempotency_release(self, tenant_id: str, key: str) -> None:
        """Give up an in-flight key (the request failed before it had an effect) so a retry can run."""
        with self._tx(write=True) as session:
            session.execute(
                delete(IdempotencyKeyRow).where(
                    IdempotencyKeyRow.tenant_id == tenant_id,
                    IdempotencyKeyRow.key == key,
                    IdempotencyKeyRow.state == IN_FLIGHT,
                )
            )

    def purge_idempotency_keys(self, now: datetime) -> int:
        with self._tx(write=True) as session:
            return session.execute(delete(IdempotencyKeyRow).where(IdempotencyKeyRow.expires_at <= now)).rowcount

    # -- helpers -----------------------------------------------------------------------------------------------

    def _change_job(self, job_id: str, change: Callable[[JobRow, datetime], T], missing: T) -> T:
        """Run ``change`` on the locked job row in one write transaction; ``missing`` if there is no such job."""
        with self._queue_lock:
            self._queue = None
        with self._tx(write=True) as session:
            row = session.get(JobRow, job_id, with_for_update=True)
            return missing if row is None else change(row, self._clock())

    @staticmethod
    def _touch(row: JobRow, now: datetime) -> None:
        row.updated_at = now
        row.version += 1

    def _finish(
        self, row: JobRow, status: JobStatus, now: datetime, code: str | None = None, message: str | None = None
    ) -> None:
        row.status = status.value
        row.finished_at = now
        # Retention counts from creation, but never ends sooner after the job ends than it was meant to last.
        row.expires_at = max(row.expires_at, now + (row.expires_at - row.created_at))
        row.error_code = code
        row.error_message = message
        if status is JobStatus.SUCCEEDED:
            row.progress = 100
        self._touch(row, now)


def _tenant(row: TenantRow) -> Tenant:
    return Tenant(row.id, row.name, row.created_at)


def _upload(row: UploadRow) -> Upload:
    return Upload(
        id=row.id,
        tenant_id=row.tenant_id,
        blob_key=row.blob_key,
        filename=row.filename,
        kind=UploadKind(row.kind),
        format=row.format,
        media_type=row.media_type,
        bytes=row.bytes,
        sha256=row.sha256,
        metadata=dict(row.meta),
        created_at=row.created_at,
        expires_at=row.expires_at,
    )


def _job(row: JobRow) -> Job:
    return Job(
        id=row.id,
        tenant_id=row.tenant_id,
        type=JobType(row.type),
        status=JobStatus(row.status),
        stage=row.stage,
        next_stage=row.next_stage,
        progress=row.progress,
        options=dict(row.options),
        inputs=dict(row.inputs),
        outputs=tuple(JobOutput(**item) for item in row.outputs),
        error_code=row.error_code,
        error_message=row.error_message,
        attempts=row.attempts,
        max_attempts=row.max_attempts,
        cancel_requested=row.cancel_requested,
        created_at=row.created_at,
        started_at=row.started_at,
        finished_at=row.finished_at,
        updated_at=row.updated_at,
        expires_at=row.expires_at,
        heartbeat_at=row.heartbeat_at,
        version=row.version,
    )
