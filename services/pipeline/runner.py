"""Run one stage of one job: claim it in the job store, fetch inputs from the blob store, call the stage, write its
outputs under job-scoped keys, and record the result. Safe under redelivery: a stage that already completed, a
cancelled or a terminal job does nothing; a job whose deliveries keep dying fails after ``max_attempts``."""
from __future__ import annotations

import logging
import os
import shutil
import tempfile
import threading
import time
from pathlib import Path

from services.pipeline import flow
from services.pipeline.methods import Chosen
from services.storage.blob_keys import job_key
from services.storage.records import JobOutput

log = logging.getLogger("puppeteer3d.pipeline")


class TransientStageError(RuntimeError):
    """A backing service failed; the task is retried with backoff."""


class Cancelled(Exception):
    pass


class StageFailed(Exception):
    """A deterministic failure with a stable code (never retried)."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code


class StageContext:
    """What a stage function sees: its job, a scratch directory, inputs, outputs, progress and cancellation."""

    def __init__(self, backend, job, stage: str, workdir: Path) -> None:
        self.backend, self.job, self.stage, self.workdir = backend, job, stage, workdir
        self.store, self.blobs, self.settings = backend.store, backend.blobs, backend.settings
        self._last_report = 0.0

    @property
    def options(self) -> dict:
        return self.job.options or {}

    def fetch_upload(self, upload_id: str) -> tuple[Path, object]:
        upload = self.store.get_upload(self.job.tenant_id, upload_id)
        if upload is None:
            raise StageFailed("invalid_input", f"upload {upload_id} no longer exists")
        dest = self.workdir / f"upload-{upload.id}.{upload.format}"
        with self.blobs.open(upload.blob_key) as src, open(dest, "wb") as out:
            shutil.copyfileobj(src, out, 1 << 20)
        return dest, upload

    def fetch_output(self, name: str, job=None) -> Path:
        job = job or self.store.get_job_by_id(self.job.id)
        entry = next((o for o in job.outputs if o["name"] == name), None)
        if entry is None:
            raise StageFailed("invalid_input", f"job {job.id} has no output {name!r}")
        dest = self.workdir / f"{job.id}-{name}"
        with self.blobs.open(entry["blob_key"]) as src, open(dest, "wb") as out:
            shutil.copyfileobj(src, out, 1 << 20)
        return dest

    def put_output(self, name: str, kind: str, media_type: str, data: bytes | Path, *,
                   made_by: Chosen | None = None) -> None:
        """``made_by``: the skeleton or skin method behind a rig output, reported with it."""
        key = job_key(self.job.id, self.stage, name)
        payload = Path(data).read_bytes() if isinstance(data, Path) else data
        info = self.blobs.put_bytes(key, payload, media_type)
        entry = JobOutput(name=name, kind=kind, media_type=media_type, blob_key=key, bytes=info.bytes,
                          sha256=info.sha256)
        if made_by is not None:
            entry.update(made_by.as_dict())
        self.store.add_output(self.job.id, entry)

    def progress(self, stage_percent: float) -> None:
        """Record progress (throttled to twice a second) and stop if the job was cancelled."""
        now = time.monotonic()
        if now - self._last_report >= 0.5 or stage_percent >= 100:
            self._last_report = now
            self.store.set_progress(self.job.id, flow.overall_progress(self.job.type, self.stage, stage_percent))
            self.check_cancel()

    def check_cancel(self) -> None:
        if self.store.is_cancel_requested(self.job.id):
            raise Cancelled()

    def should_cancel(self) -> bool:
        return self.store.is_cancel_requested(self.job.id)


HEARTBEAT_S = float(os.environ.get("P3D_HEARTBEAT_S", 15.0))  # well under the sweeper's staleness threshold


class _Heartbeat:
    """Signs of life from a background thread while a stage computes, so the sweeper leaves the job alone."""

    def __init__(self, store, job_id: str) -> None:
        self.store, self.job_id = store, job_id
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self.stop.wait(HEARTBEAT_S):
            try:
                self.store.heartbeat(self.job_id)
            except Exception:  # a missed beat is harmless; the next one retries
                log.debug("heartbeat for %s failed", self.job_id, exc_info=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join()


def execute_stage(backend, job_id: str, stage: str, *, redelivered: bool = False) -> str | None:
    """Run ``stage`` of ``job_id``; returns the next stage to enqueue, or None."""
    from services.assets.errors import AssetError
    from services.pipeline.inputs import InputRejected
    from services.pipeline.stages import STAGE_FUNCTIONS
    from services.rig.rig import RigError
    from services.storage.errors import StorageUnavailable

    store = backend.store
    try:
        job = store.start_stage(job_id, stage, redelivered=redelivered)
    except StorageUnavailable as exc:
        raise TransientStageError(str(exc)) from exc
    if job is None:  # cancelled, terminal, already past this stage, or out of attempts (the store failed it)
        return None
    try:
        with tempfile.TemporaryDirectory(prefix=f"p3d-{stage}-") as tmp, _Heartbeat(store, job_id):
            ctx = StageContext(backend, job, stage, Path(tmp))
            ctx.check_cancel()
            STAGE_FUNCTIONS[stage](ctx)
        nxt = flow.next_stage(job.type, stage)
        return nxt if store.complete_stage(job_id, stage, nxt) and nxt else None
    except Cancelled:
        store.mark_cancelled(job_id)
    except StorageUnavailable as exc:
        _requeue_for_retry(store, job_id)
        raise TransientStageError(str(exc)) from exc
    except StageFailed as exc:
        store.fail(job_id, exc.code, str(exc))
    except (AssetError, InputRejected) as exc:
        store.fail(job_id, exc.code, str(exc))
    except RigError as exc:
        store.fail(job_id, "rig_invalid", str(exc))
    except Exception as exc:
        if type(exc).__name__ == "SoftTimeLimitExceeded":
            store.fail(job_id, "stage_timeout", f"the {stage} stage ran past its time limit")
        else:
            log.exception("stage %s of job %s crashed", stage, job_id)
            store.fail(job_id, "internal_error", f"the {stage} stage failed unexpectedly ({type(exc).__name__})")
    return None


def _requeue_for_retry(store, job_id: str) -> None:
    """Mark the job queued so the retried delivery is accepted; if the store is down too, the sweeper does it."""
    try:
        store.requeue(job_id)
    except Exception:
        log.warning("could not requeue %s before retrying; the sweeper will", job_id)
