"""GET /v1/jobs/{id}/viewer: a three.js page (vendored under /static/vendor/three, no CDN) that shows a job's GLB with
its skeleton and animation timeline, and for animate jobs the input video beside it. A browser cannot send a Bearer
header, so the page and its files are authorised by a short-lived signed ``token`` in the URL (api.viewer_tokens);
a request without a token but with a valid API key is redirected to a tokened URL."""
from __future__ import annotations

import html
import json
from pathlib import Path

from fastapi import APIRouter, Depends, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import HTMLResponse, RedirectResponse, StreamingResponse

from api import viewer_tokens
from api.deps import backend, tenant
from api.problems import Problem
from api.urls import JOBS_PREFIX, job_url

router = APIRouter(prefix=JOBS_PREFIX, tags=["viewer"])
TEMPLATE = Path(__file__).resolve().parents[1] / "templates" / "viewer.html"
INPUT_VIDEO = "input-video"
CSP = ("default-src 'none'; script-src 'self' 'unsafe-inline'; style-src 'unsafe-inline'; img-src 'self' blob: data:; "
       "media-src 'self'; connect-src 'self' blob: data:; base-uri 'none'; frame-ancestors 'self'")
PAGE_HEADERS = {"Content-Security-Policy": CSP, "Referrer-Policy": "no-referrer", "Cache-Control": "no-store",
                "X-Content-Type-Options": "nosniff"}


def viewer_url(request: Request, be, job) -> str:
    token = viewer_tokens.make_token(viewer_tokens.server_secret(be.settings.data_dir), job.tenant_id, job.id)
    return f"{job_url(request, job.id, 'viewer')}?token={token}"


def _job_for_token(be, job_id: str, token: str | None):
    job = be.store.get_job_by_id(job_id)
    secret = viewer_tokens.server_secret(be.settings.data_dir)
    if job is None or not token or not viewer_tokens.check_token(secret, job.tenant_id, job.id, token):
        # the same answer for an unknown job and a bad token: ids are not guessable through this route
        raise Problem("unauthorized", "the viewer token is missing, invalid or expired; get a fresh links.viewer "
                                      "from GET /v1/jobs/{id}")
    return job


def _model_output(job):
    glbs = [o for o in job.outputs or [] if o["media_type"] == "model/gltf-binary"]
    for name in ("animated.glb", "rigged.glb"):
        for o in glbs:
            if o["name"] == name:
                return o
    return glbs[0] if glbs else None


@router.get("/{job_id}/viewer", name="job_viewer", response_class=HTMLResponse,
            summary="A browser page showing the job's GLB, skeleton and animation (auth: ?token= from links.viewer)",
            responses={200: {"content": {"text/html": {}}}, 303: {"description": "Redirect to a tokened URL"}})
async def job_viewer(request: Request, job_id: str, token: str | None = Query(None, max_length=200),
                     be=Depends(backend)):
    if token is None and request.headers.get("authorization"):
        tenant_id = await tenant(request, be)
        job = await run_in_threadpool(be.store.get_job, tenant_id, job_id)
        if job is None:
            raise Problem("not_found", f"no job {job_id}")
        return RedirectResponse(viewer_url(request, be, job), status_code=303)
    job = await run_in_threadpool(_job_for_token, be, job_id, token)
    model = _model_output(job)
    q = f"?token={token}"
    video = job.inputs.get("video") if str(getattr(job.type, "value", job.type)) in ("animate", "pipeline") else None
    config = {"job": job.id, "type": str(getattr(job.type, "value", job.type)),
              "status": str(getattr(job.status, "value", job.status)),
              "glb": f"viewer/files/{model['name']}{q}" if model else None,
              "glbName": model["name"] if model else None,
              "video": f"viewer/files/{INPUT_VIDEO}{q}" if video else None}
    page = TEMPLATE.read_text().replace("__CONFIG__", json.dumps(config).replace("<", "\\u003c"))
    page = page.replace("__TITLE__", html.escape(f"Puppeteer3D job {job.id}"))
    return HTMLResponse(page, headers=PAGE_HEADERS)


@router.get("/{job_id}/viewer/files/{name}", name="job_viewer_file",
            summary="A file the viewer page loads: an output, or `input-video` (auth: ?token=)",
            responses={200: {"content": {"application/octet-stream": {}}}})
async def job_viewer_file(job_id: str, name: str, token: str | None = Query(None, max_length=200),
                          be=Depends(backend)):
    job = await run_in_threadpool(_job_for_token, be, job_id, token)
    if name == INPUT_VIDEO and job.inputs.get("video"):
        upload = await run_in_threadpool(be.store.get_upload, job.tenant_id, job.inputs["video"])
        if upload is None:
            raise Problem("not_found", f"the input video of job {job_id} is gone")
        key, media, size = upload.blob_key, upload.media_type, upload.bytes
    else:
        entry = next((o for o in (job.outputs or []) if o["name"] == name), None)
        if entry is None:
            raise Problem("not_found", f"job {job_id} has no output {name!r}")
        key, media, size = entry["blob_key"], entry["media_type"], entry["bytes"]
    # streamed through the API (not redirected to S3) so the page needs no CORS on the blob store
    stream = await run_in_threadpool(be.blobs.open, key)

    def chunks():
        with stream:
            while chunk := stream.read(1 << 20):
                yield chunk

    return StreamingResponse(chunks(), media_type=media, headers={
        "Content-Length": str(size), "Cache-Control": "private, max-age=300", "Referrer-Policy": "no-referrer"})
