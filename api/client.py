"""A small typed client for the Puppeteer3D API (httpx). ``puppeteer3d submit`` is built on it.

    from api.client import Client
    with Client("http://127.0.0.1:8000", api_key="p3d_...") as c:
        up = c.upload("fish.glb")                                  # checks the server's sha256 of the bytes
        job = c.create_job("rig", {"mesh": up["id"]}, idempotency_key="fish-001")
        job = c.wait(job["id"])                                    # honours Retry-After, sends If-None-Match
        c.download(job, "rigged.glb", "out/fish.glb")              # verifies the sha256

Every error answer (RFC 9457 problem+json) raises an ApiError subclass with its stable ``code``.
"""
from __future__ import annotations

import hashlib
import os
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Literal, TypedDict

import httpx

JobType = Literal["rig", "animate", "pipeline", "render"]
TERMINAL = ("succeeded", "failed", "cancelled")


class Upload(TypedDict, total=False):
    id: str
    kind: str
    format: str
    media_type: str
    filename: str | None
    bytes: int
    sha256: str
    metadata: dict[str, Any]
    created_at: str
    expires_at: str


class Output(TypedDict):
    name: str
    kind: str
    media_type: str
    bytes: int
    sha256: str
    url: str
    expires_at: str | None
    method: str | None  # rig outputs: 'model' | 'geometric' | 'official'
    checkpoint: str | None


class JobError(TypedDict):
    code: str
    message: str


class Job(TypedDict, total=False):
    id: str
    type: str
    status: Literal["queued", "running", "succeeded", "failed", "cancelled"]
    stage: str | None
    progress: int
    queue_position: int | None
    eta_seconds: int | None
    attempts: int
    inputs: dict[str, str]
    options: dict[str, Any]
    outputs: list[Output]
    error: JobError | None
    created_at: str
    started_at: str | None
    finished_at: str | None
    expires_at: str
    links: dict[str, str]


# -- errors -------------------------------------------------------------------------------------------------------


class ClientError(Exception):
    """Raised by the client itself (not by an HTTP answer)."""


class IntegrityError(ClientError):
    """A checksum did not match: the bytes were corrupted on the way."""


class JobTimeout(ClientError):
    pass


class ApiError(Exception):
    """An error answer. ``code`` is the stable problem code (``not_found``, ``rate_limited``, ...)."""

    def __init__(self, status: int, code: str, title: str, detail: str | None, body: dict[str, Any],
                 retry_after: float | None = None) -> None:
        super().__init__(f"{status} {code}: {detail or title}")
        self.status, self.code, self.title, self.detail, self.body = status, code, title, detail, body
        self.retry_after = retry_after


class BadRequest(ApiError): pass            # noqa: E701  400
class Unauthorized(ApiError): pass          # noqa: E701  401
class NotFound(ApiError): pass              # noqa: E701  404
class Conflict(ApiError): pass              # noqa: E701  409 (idempotency_in_flight, not_cancellable)
class PayloadTooLarge(ApiError): pass       # noqa: E701  413
class UnsupportedMediaType(ApiError): pass  # noqa: E701  415
class Unprocessable(ApiError): pass         # noqa: E701  422 (validation_error, invalid_input, mesh_invalid, ...)
class RateLimited(ApiError): pass           # noqa: E701  429
class ServerError(ApiError): pass           # noqa: E701  5xx


_BY_STATUS = {400: BadRequest, 401: Unauthorized, 404: NotFound, 409: Conflict, 413: PayloadTooLarge,
              415: UnsupportedMediaType, 422: Unprocessable, 429: RateLimited}


def _retry_after(response: httpx.Response) -> float | None:
    try:
        return max(0.0, float(response.headers["retry-after"]))
    except (KeyError, ValueError):
        return None


def raise_for_problem(response: httpx.Response) -> None:
    if response.status_code < 400:
        return
    try:
        body = response.json()
    except ValueError:
        body = {}
    if not isinstance(body, dict):
        body = {}
    cls = _BY_STATUS.get(response.status_code, ServerError if response.status_code >= 500 else ApiError)
    raise cls(response.status_code, body.get("code") or f"http_{response.status_code}",
              body.get("title") or response.reason_phrase, body.get("detail"), body, _retry_after(response))


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


# -- the client ---------------------------------------------------------------------------------------------------


class Client:
    """Thread-safe (one httpx.Client). Transient answers (429, 503, connection errors) are retried ``retries``
    times, waiting ``Retry-After`` when given; POSTs are retried only with an Idempotency-Key."""

    def __init__(self, base_url: str, api_key: str | None = None, *, timeout: float = 60.0, retries: int = 4,
                 transport: httpx.BaseTransport | None = None) -> None:
        headers = {"User-Agent": "puppeteer3d-client/1.0"}
        if api_key:
            headers["Authorization"] = f"Bearer {api_key}"
        self.retries = retries
        self._http = httpx.Client(base_url=base_url.rstrip("/"), headers=headers, timeout=timeout,
                                  transport=transport, follow_redirects=False)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _request(self, method: str, url: str, *, retry: bool = True, **kw) -> httpx.Response:
        attempt = 0
        while True:
            try:
                r = self._http.request(method, url, **kw)
            except httpx.TransportError:
                if not retry or attempt >= self.retries:
                    raise
                time.sleep(min(2 ** attempt * 0.5, 10))
                attempt += 1
                continue
            if r.status_code in (429, 502, 503, 504) and retry and attempt < self.retries:
                time.sleep(min(_retry_after(r) or 2 ** attempt * 0.5, 60))
                attempt += 1
                continue
            raise_for_problem(r)
            return r

    # uploads

    def upload(self, path: str | os.PathLike, *, idempotency_key: str | None = None,
               sha256: str | None = None) -> Upload:
        """Upload a file; raises IntegrityError when the server's sha256 of what it stored differs."""
        path = Path(path)
        digest = sha256 or sha256_file(path)
        headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}

        def send():
            with open(path, "rb") as f:
                return self._http.post("/v1/uploads", files={"file": (path.name, f)}, headers=headers)

        attempt = 0
        while True:  # the file is re-opened per try, so retries resend the whole body
            try:
                r = send()
            except httpx.TransportError:
                if not idempotency_key or attempt >= self.retries:
                    raise
                attempt += 1
                time.sleep(min(2 ** attempt * 0.5, 10))
                continue
            if r.status_code in (409, 429, 503) and attempt < self.retries and (idempotency_key or r.status_code != 409):
                attempt += 1
                time.sleep(min(_retry_after(r) or 2 ** attempt * 0.5, 60))
                continue
            raise_for_problem(r)
            break
        body: Upload = r.json()
        if body.get("sha256") != digest:
            raise IntegrityError(f"{path}: uploaded sha256 {digest}, the server stored {body.get('sha256')}")
        return body

    def get_upload(self, upload_id: str) -> Upload:
        return self._request("GET", f"/v1/uploads/{upload_id}").json()

    # jobs

    def create_job(self, type: JobType, inputs: dict[str, str], options: dict[str, Any] | None = None, *,
                   idempotency_key: str | None = None) -> Job:
        headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
        body = {"type": type, "inputs": inputs, "options": options or {}}
        return self._request("POST", "/v1/jobs", json=body, headers=headers, retry=idempotency_key is not None).json()

    def get_job(self, job_id: str) -> Job:
        return self._request("GET", f"/v1/jobs/{job_id}").json()

    def list_jobs(self, *, status: str | None = None, type: str | None = None, ids: list[str] | None = None,
                  page_size: int = 100) -> Iterator[Job]:
        """Every matching job, newest first, following next_page_token."""
        params: dict[str, Any] = {"page_size": page_size}
        if status:
            params["status"] = status
        if type:
            params["type"] = type
        if ids:
            params["ids"] = ",".join(ids)
        while True:
            page = self._request("GET", "/v1/jobs", params=params).json()
            yield from page["jobs"]
            if not page.get("next_page_token") or ids:
                return
            params["page_token"] = page["next_page_token"]

    def cancel(self, job_id: str) -> Job:
        return self._request("POST", f"/v1/jobs/{job_id}:cancel").json()

    def wait(self, job_id: str, *, timeout_s: float = 3600, on_update: Callable[[Job], None] | None = None,
             min_interval_s: float = 0.5) -> Job:
        """Poll until the job ends: sleeps what Retry-After says and sends the last ETag as If-None-Match
        (a 304 costs the server nothing). ``on_update`` sees every changed job body."""
        deadline = time.monotonic() + timeout_s
        etag, job = None, None
        while True:
            headers = {"If-None-Match": etag} if etag else {}
            r = self._request("GET", f"/v1/jobs/{job_id}", headers=headers)
            if r.status_code != 304:
                job = r.json()
                etag = r.headers.get("etag")
                if on_update:
                    on_update(job)
            if job is not None and job["status"] in TERMINAL:
                return job
            if time.monotonic() > deadline:
                raise JobTimeout(f"job {job_id} did not end within {timeout_s} s")
            time.sleep(max(min_interval_s, min(_retry_after(r) or 2.0, 30.0)))

    def deliveries(self, job_id: str) -> list[dict[str, Any]]:
        return self._request("GET", f"/v1/jobs/{job_id}/deliveries").json()["deliveries"]

    # outputs

    def download(self, job: Job, name: str, dest: str | os.PathLike) -> Path:
        """Download output ``name`` of a (succeeded) job to ``dest``, verifying its sha256 before the file
        appears at ``dest`` (written to a temporary file, then renamed). Follows presigned S3 redirects (which
        carry no Authorization header)."""
        entry = next((o for o in job.get("outputs", []) if o["name"] == name), None)
        if entry is None:
            raise NotFound(404, "not_found", "No such resource", f"job {job['id']} has no output {name!r}", {})
        dest = Path(dest)
        dest.parent.mkdir(parents=True, exist_ok=True)
        url = entry["url"]
        fd, tmp = tempfile.mkstemp(dir=dest.parent, prefix=f".{dest.name}.")
        h = hashlib.sha256()
        try:
            with os.fdopen(fd, "wb") as out:
                with self._http.stream("GET", url) as r:
                    if r.status_code in (301, 302, 303, 307, 308):
                        location = r.headers["location"]
                        r.close()
                        with httpx.stream("GET", location, timeout=self._http.timeout) as r2:
                            raise_for_problem(r2)
                            for chunk in r2.iter_bytes(1 << 20):
                                h.update(chunk)
                                out.write(chunk)
                    else:
                        if r.status_code >= 400:
                            r.read()
                        raise_for_problem(r)
                        for chunk in r.iter_bytes(1 << 20):
                            h.update(chunk)
                            out.write(chunk)
            if h.hexdigest() != entry["sha256"]:
                raise IntegrityError(f"{name}: downloaded sha256 {h.hexdigest()}, expected {entry['sha256']}")
            os.replace(tmp, dest)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        return dest

    # webhooks

    def create_webhook(self, url: str, events: list[str] | None = None, description: str | None = None) -> dict:
        body: dict[str, Any] = {"url": url}
        if events:
            body["events"] = events
        if description:
            body["description"] = description
        return self._request("POST", "/v1/webhooks", json=body, retry=False).json()

    def list_webhooks(self) -> list[dict]:
        return self._request("GET", "/v1/webhooks").json()["webhooks"]

    def rotate_webhook_secret(self, webhook_id: str) -> dict:
        return self._request("POST", f"/v1/webhooks/{webhook_id}:rotate-secret", retry=False).json()

    def delete_webhook(self, webhook_id: str) -> None:
        self._request("DELETE", f"/v1/webhooks/{webhook_id}")
