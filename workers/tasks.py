"""One thin Celery task per stage: everything else lives in services.pipeline."""
from __future__ import annotations

import logging
import os
import random

from celery.signals import worker_init, worker_process_init

from services.pipeline.flow import QUEUE_OF_STAGE, WEBHOOK_QUEUE
from services.pipeline.runner import TransientStageError, execute_stage
from services.settings import Settings
from workers.celery_app import app

log = logging.getLogger("puppeteer3d.worker")
_backend = None


@worker_init.connect
def _preload(sender=None, **_):
    """In a prefork worker's main process, before the pool forks: torch and the stages' libraries are imported
    once, so each child, including one that replaces a child lost to a crash, a SIGKILL or memory recycling,
    starts without ~2 s of imports (far more on a cold disk). One BLAS/OpenMP thread from the start: no thread
    pool exists at the fork for a child to inherit broken."""
    from celery.concurrency import get_implementation
    from celery.concurrency.prefork import TaskPool

    pool = get_implementation(sender.pool_cls)
    if not (isinstance(pool, type) and issubclass(pool, TaskPool)):
        return  # the threads pool (webhooks) runs no stage
    os.environ["OMP_NUM_THREADS"] = "1"
    import torch  # noqa: F401
    import services.assets.mesh_io  # noqa: F401
    import services.pipeline.stages  # noqa: F401


@worker_process_init.connect
def _init_child(**_):
    """Per child: one BLAS thread (2 cores, one task per child), fresh RNG streams, models loaded once."""
    os.environ["OMP_NUM_THREADS"] = "1"
    import numpy as np
    import torch

    torch.set_num_threads(1)
    seed = int.from_bytes(os.urandom(4), "little")
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def backend():
    global _backend
    if _backend is None:
        from services.pipeline.backend import open_backend

        _backend = open_backend(Settings())
    return _backend


def enqueue(job_id: str, stage: str) -> None:
    app.send_task(f"stage.{stage}", args=[job_id], queue=QUEUE_OF_STAGE[stage])


def _run(task, stage: str, job_id: str) -> None:
    redelivered = bool((task.request.delivery_info or {}).get("redelivered"))
    nxt = execute_stage(backend(), job_id, stage, redelivered=redelivered)
    if nxt is not None:
        enqueue(job_id, nxt)
    else:
        notify_job_end(job_id)


def send_webhook(delivery_id: str, attempt: int, countdown_s: float = 0.0) -> None:
    app.send_task("webhooks.deliver", args=[delivery_id, attempt], queue=WEBHOOK_QUEUE,
                  countdown=countdown_s or None)


def notify_job_end(job_id: str) -> None:
    """If the job ended (in this stage, or earlier: attempts exhausted, cancelled), emit its webhook event once."""
    try:
        from services.webhooks.delivery import emit_job_event

        emit_job_event(backend(), job_id, send_webhook)
    except Exception:  # a webhook problem never fails a stage
        log.exception("could not emit the webhook event of job %s", job_id)


@app.task(name="webhooks.deliver", acks_late=True, soft_time_limit=60, time_limit=90)
def deliver_webhook(delivery_id: str, attempt: int) -> None:
    from services.webhooks.delivery import attempt_delivery

    retry_in = attempt_delivery(backend(), delivery_id, attempt)
    if retry_in is not None:
        send_webhook(delivery_id, attempt + 1, retry_in)


def _stage_task(stage: str):
    soft, hard = getattr(Settings().time_limits, "animate" if stage == "render" else stage)

    @app.task(name=f"stage.{stage}", bind=True, acks_late=True, soft_time_limit=soft, time_limit=hard,
              autoretry_for=(TransientStageError,), retry_backoff=2, retry_backoff_max=120, retry_jitter=True,
              max_retries=5)
    def run(self, job_id: str) -> None:
        _run(self, stage, job_id)

    return run


skeleton = _stage_task("skeleton")
skin = _stage_task("skin")
animate = _stage_task("animate")
render = _stage_task("render")
