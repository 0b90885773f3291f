"""The periodic sweeper: the job table is the source of truth, so jobs whose broker message vanished (a broker
restart, a lost ack) are enqueued again, and expired jobs and uploads are deleted with their blobs."""
from __future__ import annotations

import logging
import os
import threading
from datetime import datetime, timedelta, timezone

from services.pipeline import flow

log = logging.getLogger("puppeteer3d.sweeper")
INTERVAL_S = float(os.environ.get("P3D_SWEEP_INTERVAL_S", 30.0))
# A queued job untouched this long, or a running one whose worker stopped heartbeating, is enqueued again; a
# duplicate delivery is harmless (start_stage lets only one delivery work on a stage).
STALE_S = float(os.environ.get("P3D_STALE_S", 120.0))


def sweep_once(backend, enqueue, now: datetime | None = None) -> dict:
    now = now or datetime.now(timezone.utc)
    store, blobs = backend.store, backend.blobs
    requeued = 0
    for job in store.stale_jobs(now, STALE_S):
        stage = job.next_stage or job.stage or flow.first_stage(job.type)
        if not store.requeue(job.id, stale_before=now - timedelta(seconds=STALE_S)):
            continue  # it ended, was cancelled, or its worker showed a sign of life meanwhile
        try:
            enqueue(job.id, stage)
            requeued += 1
        except Exception:
            log.warning("could not re-enqueue job %s; will retry", job.id, exc_info=True)
    deleted = 0
    for job in store.expired_jobs(now):
        blobs.delete_prefix(f"jobs/{job.id}/")
        store.delete_job(job.id)
        deleted += 1
    for upload in store.expired_uploads(now):
        blobs.delete(upload.blob_key)
        store.delete_upload(upload.id)
        deleted += 1
    return {"requeued": requeued, "deleted": deleted}


def run_forever(backend, enqueue, stop: threading.Event, interval_s: float = INTERVAL_S) -> None:
    while not stop.wait(interval_s):
        try:
            sweep_once(backend, enqueue)
        except Exception:
            log.warning("sweep failed; retrying in %.0f s", interval_s, exc_info=True)
