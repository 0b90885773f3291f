"""The FastAPI gateway: HTTP only — routes, auth, limits and errors; jobs run in the workers."""
from __future__ import annotations

import importlib
import logging
from contextlib import asynccontextmanager

import anyio.to_thread
from fastapi import FastAPI, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse

from api import problems
from api.bodylimit import BodyLimitMiddleware
from api.deps import LOCAL_TENANT
from api.ratelimit import RateLimiter
from api.routes import jobs, uploads, viewer, webhooks
from api.schemas import Health, Problem as ProblemSchema
from services.settings import Settings

log = logging.getLogger("puppeteer3d.api")
JSON_BODY_LIMIT = 1 << 20
MULTIPART_OVERHEAD = 64 * 1024
KEYS_RECHECK_S = 1.0
THREADPOOL_THREADS = 8


def create_app(settings: Settings | None = None, *, backend=None, enqueue=None, broker_ping=None,
               send_webhook=None) -> FastAPI:
    """``backend``/``enqueue``/``broker_ping`` default to the configured stores and the Celery app;
    ``send_webhook(delivery_id, attempt, countdown_s)`` to the Celery webhooks queue when ``enqueue`` is not
    injected (else deliveries are only recorded)."""
    settings = settings or Settings()
    if backend is None:
        from services.pipeline.backend import open_backend

        backend = open_backend(settings)
    if send_webhook is None:
        if enqueue is None:
            from workers.tasks import send_webhook
        else:
            send_webhook = lambda *a: None  # noqa: E731
    if enqueue is None or broker_ping is None:
        from workers.tasks import app as celery_app, enqueue as celery_enqueue

        enqueue = enqueue or celery_enqueue
        broker_ping = broker_ping or (lambda: celery_app.connection_for_write().ensure_connection(max_retries=1))

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        # the handlers' blocking work (database, broker) runs in this many threads; more only contend for the GIL
        anyio.to_thread.current_default_thread_limiter().total_tokens = THREADPOOL_THREADS
        # uploads are parsed before acceptance: import the mesh/video readers (trimesh, scipy: ~2 s) now rather
        # than in the first upload
        for module in ("services.assets.mesh_io", "services.assets.gltf_reader", "av"):
            await run_in_threadpool(importlib.import_module, module)
        yield

    app = FastAPI(title="Puppeteer3D API", version="1.0.0", lifespan=lifespan,
                  description="Rig static 3D models (skeleton + skinning) and animate them from a reference video. "
                              "Every error is RFC 9457 application/problem+json with a stable `code`.",
                  responses={"default": {"model": ProblemSchema, "content": {"application/problem+json": {}},
                                         "description": "Problem details"}})
    backend.store.ensure_tenant(LOCAL_TENANT, "local (no API keys)")
    app.state.backend = backend
    app.state.enqueue = enqueue
    app.state.send_webhook = send_webhook
    app.state.rate_limiter = RateLimiter(settings.limits.request_rate_per_s, settings.limits.request_burst,
                                         settings.redis_url)
    keys_cache = {"value": False}

    def keys_required() -> bool:
        # Once a key exists it stays required (fail closed); until then the embedded default serves one local
        # tenant. Keys made by another process (`puppeteer3d keys create`) bind within KEYS_RECHECK_S.
        if not keys_cache["value"]:
            keys_cache["value"] = backend.store.has_api_keys(max_age_s=KEYS_RECHECK_S)
        return keys_cache["value"]

    app.state.keys_required = keys_required
    from services.storage.errors import StorageUnavailable

    problems.install(app, (StorageUnavailable,))
    upload_limit = settings.limits.upload_bytes + MULTIPART_OVERHEAD
    app.add_middleware(BodyLimitMiddleware,
                       limit_for=lambda path: upload_limit if path.startswith("/v1/uploads") else JSON_BODY_LIMIT)
    if settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=list(settings.cors_origins), allow_methods=["GET", "POST"],
                           allow_headers=["Authorization", "Content-Type", "Idempotency-Key", "If-None-Match"],
                           expose_headers=["Location", "Retry-After", "ETag"])
    app.include_router(uploads.router)
    app.include_router(jobs.router)
    app.include_router(webhooks.router)
    app.include_router(viewer.router)
    from fastapi.staticfiles import StaticFiles
    from pathlib import Path

    app.mount("/static", StaticFiles(directory=Path(__file__).with_name("static")), name="static")

    @app.get("/healthz", response_model=Health, tags=["health"], summary="The process is up")
    async def healthz():
        return {"status": "ok", "checks": {}}

    @app.get("/readyz", response_model=Health, tags=["health"], summary="Database, broker and blob store reachable",
             responses={503: {"model": Health}})
    async def readyz(request: Request):
        checks = {}
        for name, probe in (("database", backend.store.ping), ("blob_store", backend.blobs.ping),
                            ("broker", broker_ping)):
            try:
                await run_in_threadpool(probe)
                checks[name] = "ok"
            except Exception as exc:  # readiness reports any failure, whatever its type
                checks[name] = f"unavailable: {type(exc).__name__}"
        ok = all(v == "ok" for v in checks.values())
        return JSONResponse({"status": "ok" if ok else "unavailable", "checks": checks}, status_code=200 if ok else 503)

    return app
