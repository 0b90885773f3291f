"""The Celery application: one queue per stage, settings for long CPU tasks that must never be lost.

Embedded mode (no ``REDIS_URL``) uses kombu's filesystem transport under the data directory (with the locking fix
of :mod:`workers.filesystem_broker`), so ``puppeteer3d serve`` needs no server. The job store, not Celery's result
backend, is the source of truth.
"""
from __future__ import annotations

from celery import Celery
from kombu import Queue

from services.pipeline.flow import QUEUES, WEBHOOK_QUEUE
from services.settings import Settings
from workers import filesystem_broker


def make_celery(settings: Settings | None = None) -> Celery:
    settings = settings or Settings()
    visibility = settings.time_limits.visibility_timeout()
    if settings.redis_url:
        broker, transport = settings.redis_url, {"visibility_timeout": visibility}
    else:
        folder = settings.broker_dir
        for sub in ("queue", "processed", "control"):
            (folder / sub).mkdir(parents=True, exist_ok=True)
        broker = f"{filesystem_broker.ALIAS}://"
        transport = {"data_folder_in": str(folder / "queue"), "data_folder_out": str(folder / "queue"),
                     "processed_folder": str(folder / "processed"), "control_folder": str(folder / "control"),
                     "store_processed": False}
    app = Celery("puppeteer3d", broker=broker, include=["workers.tasks"])
    app.conf.update(
        broker_transport_options=transport,
        broker_connection_retry_on_startup=True,
        task_queues=[Queue(q) for q in (*QUEUES, WEBHOOK_QUEUE)],
        task_default_queue="skeleton",
        task_ignore_result=True,
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        worker_max_memory_per_child=4_000_000,  # KiB; the child is replaced after its current task
        task_serializer="json",
        accept_content=["json"],
        worker_hijack_root_logger=False,
        worker_cancel_long_running_tasks_on_connection_loss=False,
        broker_pool_limit=4,
    )
    return app


app = make_celery()
