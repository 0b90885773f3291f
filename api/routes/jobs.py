"""Jobs: create (validated before acceptance), read (ETag/304), list (opaque pagination), cancel, download outputs."""
from __future__ import annotations

import hashlib
import json
import logging
from datetime import datetime, timedelta, timezone

from fastapi import APIRouter, Depends, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, RedirectResponse, Response, StreamingResponse
from pydantic import ValidationError

from api.deps import backend, tenant
from api.idempotency import idempotent
from api.problems import Problem
from api.routes.viewer import viewer_url
from api.urls import JOBS_PREFIX, job_url
from api.schemas import OPTIONS_MODEL, Job, JobCreate, JobList
from services.pipeline import flow, methods
from services.storage.errors import ActiveJobLimit

router = APIRouter(prefix=JOBS_PREFIX, tags=["jobs"])
log = logging.getLogger("puppeteer3d.api")
POLL_SECONDS = 2
QUEUE_SNAPSHOT_S = 1.0  # queue positions are counted in a snapshot of the queue at most this old
TERMINAL = ("succeeded", "failed", "cancelled")
NEEDS = {"rig": {"mesh": ("mesh", "rig")}, "render": {"mesh": ("mesh", "rig")},
         "animate": {"rig": ("rig",), "video": ("video",)},
         "pipeline": {"mesh": ("mesh", "rig"), "video": ("video",)}}


def queue_state(be, job) -> tuple[int | None, int | None]:
    """(queue position, ETA seconds) of a job; database reads, so call it in the threadpool."""
    position = be.store.queue_position(job, max_age_s=QUEUE_SNAPSHOT_S) if job.status == "queued" else None
    eta = be.store.eta_seconds(job, position) if job.status in ("queued", "running") else None
    return position, eta


def job_body(request: Request, be, job, state: tuple[int | None, int | None] = (None, None)) -> dict:
    """The Job resource; ``state`` from :func:`queue_state`."""
    queue_position, eta = state
    outputs = []
    for o in job.outputs or []:
        url = be.blobs.url_for(o["blob_key"], be.settings.limits.presign_expiry_s, o["name"])
        expires = None
        if url is None:
            url = job_url(request, job.id, "outputs", o["name"])
        else:
            expires = datetime.now(timezone.utc) + timedelta(seconds=be.settings.limits.presign_expiry_s)
        outputs.append({"name": o["name"], "kind": o["kind"], "media_type": o["media_type"], "bytes": o["bytes"],
                        "sha256": o["sha256"], "url": url, "expires_at": expires, "method": o.get("method"),
                        "checkpoint": o.get("checkpoint")})
    body = Job(id=job.id, type=str(job.type), status=str(job.status), stage=job.stage, progress=job.progress,
               queue_position=queue_position, eta_seconds=eta, attempts=job.attempts, inputs=job.inputs or {},
               options=job.options or {}, outputs=outputs,
               error={"code": job.error_code, "message": job.error_message or ""} if job.error_code else None,
               created_at=job.created_at, started_at=job.started_at, finished_at=job.finished_at,
               expires_at=job.expires_at, links={"self": job_url(request, job.id),
                                                 "viewer": viewer_url(request, be, job)})
    return body.model_dump(mode="json")


def _etag(body: dict) -> str:
    stable = {k: v for k, v in body.items() if k not in ("outputs", "links")}
    stable["links"] = {k: v for k, v in body.get("links", {}).items() if k != "viewer"}  # its token expires
    stable["outputs"] = [{k: v for k, v in o.items() if k not in ("url", "expires_at")} for o in body["outputs"]]
    return '"' + hashlib.sha256(json.dumps(stable, sort_keys=True).encode()).hexdigest()[:32] + '"'


def _check_inputs(be, tenant_id: str, spec: JobCreate) -> dict:
    inputs = spec.inputs.model_dump(exclude_none=True)
    needs = NEEDS[spec.type]
    extra = set(inputs) - set(needs)
    if extra:
        raise Problem("invalid_input", f"a {spec.type} job takes inputs {sorted(needs)}, not {sorted(extra)}")
    for name, kinds in needs.items():
        ref = inputs.get(name)
        if ref is None:
            raise Problem("invalid_input", f"a {spec.type} job needs inputs.{name}")
        upload = be.store.get_upload(tenant_id, ref)
        if upload is None and name == "rig":
            rig_job = be.store.get_job(tenant_id, ref)
            if rig_job is not None and rig_job.type in ("rig", "pipeline") and rig_job.status == "succeeded":
                continue
            raise Problem("invalid_input", f"inputs.rig {ref} is neither a rigged GLB upload nor a succeeded rig job")
        if upload is None:
            raise Problem("invalid_input", f"inputs.{name}: no upload {ref}")
        if upload.kind not in kinds:
            raise Problem("invalid_input", f"inputs.{name} must be a {' or '.join(kinds)} upload; {ref} is a {upload.kind}")
    return inputs


def _check_options(be, spec: JobCreate) -> dict:
    try:
        options = OPTIONS_MODEL[spec.type].model_validate(spec.options)
    except ValidationError as exc:
        detail = "; ".join(f"options.{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
        raise Problem("validation_error", detail) from None
    opts = options.model_dump()
    try:
        for kind in ("skeleton", "skin"):
            if kind in opts:
                methods.resolve(kind, opts[kind], be.settings)
        if opts.get("depth_model"):
            methods.depth_model_path(opts["depth_model"], be.settings)
    except methods.MethodUnavailable as exc:
        raise Problem("model_unavailable", str(exc)) from None
    cams = [opts["camera"]] if "camera" in opts and opts["camera"] != "auto" else []
    cams += opts.get("cameras") or []
    if cams:
        from services.assets.cameras import PRESETS

        unknown = [c for c in cams if c not in PRESETS]
        if unknown:
            raise Problem("validation_error", f"unknown camera {unknown[0]!r}; presets: {', '.join(PRESETS)}")
    return opts


@router.post("", status_code=202, response_model=Job, summary="Create a rig, animate, pipeline or render job",
             responses={202: {"headers": {"Location": {"schema": {"type": "string"}},
                                          "Retry-After": {"schema": {"type": "integer"}}}}})
async def create_job(request: Request, spec: JobCreate, tenant_id: str = Depends(tenant), be=Depends(backend)):
    fingerprint = json.dumps(spec.model_dump(mode="json"), sort_keys=True).encode()
    return await idempotent(request, tenant_id, be, fingerprint, lambda: _create_job(request, spec, tenant_id, be))


async def _create_job(request: Request, spec: JobCreate, tenant_id: str, be) -> tuple[int, dict, dict]:
    def accept():
        inputs = _check_inputs(be, tenant_id, spec)
        options = _check_options(be, spec)
        limit = be.settings.limits.active_jobs_per_tenant
        expires = datetime.now(timezone.utc) + timedelta(seconds=be.settings.limits.job_retention_s)
        try:
            job = be.store.create_job(tenant_id, spec.type, inputs, options, max_attempts=be.settings.limits.max_attempts,
                                      expires_at=expires, max_active=limit)
        except ActiveJobLimit as exc:
            raise Problem("too_many_active_jobs", str(exc), headers={"Retry-After": "30"}) from None
        # The row is durable before the message is sent; if the broker is down the sweeper enqueues it later, so
        # a broker outage must not turn an accepted job into an error (the client would retry: a duplicate).
        try:
            request.app.state.enqueue(job.id, flow.first_stage(job.type))
        except Exception as exc:  # any broker failure: kombu/redis raise many types
            log.warning("could not enqueue job %s (%s); the sweeper will", job.id, type(exc).__name__)
        return job, queue_state(be, job)

    job, state = await run_in_threadpool(accept)
    body = job_body(request, be, job, state)
    return 202, body, {"Location": f"/v1/jobs/{job.id}", "Retry-After": str(POLL_SECONDS), "ETag": _etag(body)}


@router.get("", response_model=JobList, summary="List jobs, newest first")
async def list_jobs(request: Request, tenant_id: str = Depends(tenant), be=Depends(backend),
                    status: str | None = Query(None, pattern="^(queued|running|succeeded|failed|cancelled)$"),
                    type: str | None = Query(None, pattern="^(rig|animate|pipeline|render)$"),
                    ids: str | None = Query(None, max_length=4000, description="comma-separated job ids"),
                    page_size: int = Query(20, ge=1, le=100), page_token: str | None = Query(None, max_length=512)):
    def read():
        if ids:
            found = [be.store.get_job(tenant_id, i) for i in ids.split(",")[:100]]
            jobs, token = [j for j in found if j is not None], None
        else:
            try:
                jobs, token = be.store.list_jobs(tenant_id, status=status, type=type, page_size=page_size,
                                                 page_token=page_token)
            except ValueError as exc:
                raise Problem("invalid_request", f"page_token: {exc}") from None
        return [(j, queue_state(be, j)) for j in jobs], token

    listed, token = await run_in_threadpool(read)
    bodies = [job_body(request, be, j, state) for j, state in listed]
    return {"jobs": bodies, "next_page_token": token}


@router.get("/{job_id}", response_model=Job, summary="A job's status, progress and outputs",
            responses={304: {"description": "Not modified (If-None-Match)"}})
async def get_job(request: Request, job_id: str, tenant_id: str = Depends(tenant), be=Depends(backend)):
    def read():
        job = be.store.get_job(tenant_id, job_id)
        if job is None:
            raise Problem("not_found", f"no job {job_id}")
        return job, queue_state(be, job)

    job, state = await run_in_threadpool(read)
    body = job_body(request, be, job, state)
    etag = _etag(body)
    headers = {"ETag": etag, "Cache-Control": "no-cache"}
    if job.status not in TERMINAL:
        headers["Retry-After"] = str(POLL_SECONDS)
    if etag in [t.strip() for t in request.headers.get("if-none-match", "").split(",")]:
        return Response(status_code=304, headers=headers)
    return JSONResponse(body, headers=headers)


@router.post("/{job_id}:cancel", status_code=202, response_model=Job, summary="Cancel a queued or running job")
async def cancel_job(request: Request, job_id: str, tenant_id: str = Depends(tenant), be=Depends(backend)):
    def cancel():
        job = be.store.get_job(tenant_id, job_id)
        if job is None:
            raise Problem("not_found", f"no job {job_id}")
        if job.status in TERMINAL:
            raise Problem("not_cancellable", f"job {job_id} already {job.status}")
        return be.store.request_cancel(tenant_id, job_id)

    job = await run_in_threadpool(cancel)
    if job.status in TERMINAL:  # a queued job is cancelled at once: tell its webhooks
        await run_in_threadpool(_emit_cancelled, request, be, job.id)
    state = await run_in_threadpool(queue_state, be, job)
    return JSONResponse(job_body(request, be, job, state), status_code=202)


def _emit_cancelled(request: Request, be, job_id: str) -> None:
    from services.webhooks.delivery import emit_job_event

    try:
        emit_job_event(be, job_id, request.app.state.send_webhook)
    except Exception:  # the cancel happened; a webhook problem must not turn it into an error
        log.exception("could not emit job.cancelled for %s", job_id)


@router.get("/{job_id}/outputs/{name}", name="download_output", summary="Download one output",
            responses={200: {"content": {"application/octet-stream": {}}}, 307: {"description": "Redirect to a presigned URL"}})
async def download_output(job_id: str, name: str, tenant_id: str = Depends(tenant), be=Depends(backend)):
    job = await run_in_threadpool(be.store.get_job, tenant_id, job_id)
    entry = next((o for o in (job.outputs or []) if o["name"] == name), None) if job else None
    if entry is None:
        raise Problem("not_found", f"job {job_id} has no output {name!r}")
    url = be.blobs.url_for(entry["blob_key"], be.settings.limits.presign_expiry_s, name)
    if url is not None:
        return RedirectResponse(url, status_code=307)
    stream = await run_in_threadpool(be.blobs.open, entry["blob_key"])

    def chunks():
        with stream:
            while chunk := stream.read(1 << 20):
                yield chunk

    return StreamingResponse(chunks(), media_type=entry["media_type"], headers={
        "Content-Length": str(entry["bytes"]), "ETag": f'"{entry["sha256"]}"',
        "Content-Disposition": f'attachment; filename="{name}"'})
