"""RFC 9457 problem details: every error the API returns is ``application/problem+json`` with a stable ``code``."""
from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

log = logging.getLogger("puppeteer3d.api")

PROBLEM_MEDIA_TYPE = "application/problem+json"
PROBLEM_BASE = "https://puppeteer3d.dev/problems/"

# Stable codes and their HTTP status; the README and openapi.yaml document the same table.
CODES: dict[str, tuple[int, str]] = {
    "invalid_request": (400, "The request is malformed"),
    "unauthorized": (401, "Missing or invalid API key"),
    "not_found": (404, "No such resource"),
    "method_not_allowed": (405, "Method not allowed"),
    "idempotency_in_flight": (409, "A request with this Idempotency-Key is still being processed"),
    "not_cancellable": (409, "The job can no longer be cancelled"),
    "payload_too_large": (413, "The upload exceeds the size limit"),
    "unsupported_media_type": (415, "The upload is not a supported mesh, rig or video format"),
    "validation_error": (422, "The request body does not match the schema"),
    "idempotency_key_reused": (422, "This Idempotency-Key was used with a different request"),
    "invalid_input": (422, "An input upload cannot be used for this job"),
    "mesh_invalid": (422, "The mesh cannot be used"),
    "video_invalid": (422, "The video cannot be used"),
    "too_many_faces": (422, "The mesh exceeds the face or vertex limit"),
    "clip_too_long": (422, "The video exceeds the duration or resolution limit"),
    "model_unavailable": (422, "The requested model is not installed on this server"),
    "presign_unsupported": (422, "Direct-to-storage uploads need an S3 blob store"),
    "rate_limited": (429, "Too many requests"),
    "too_many_active_jobs": (429, "Too many queued or running jobs for this tenant"),
    "internal_error": (500, "Internal server error"),
    "service_unavailable": (503, "A backing service is unavailable; retry later"),
}


class Problem(Exception):
    """Raise anywhere in a request to answer with problem+json."""

    def __init__(self, code: str, detail: str | None = None, *, status: int | None = None,
                 headers: dict[str, str] | None = None, **extra) -> None:
        default_status, title = CODES[code]
        self.code, self.status, self.title = code, status or default_status, title
        self.detail, self.headers, self.extra = detail, headers or {}, extra
        super().__init__(detail or title)


def problem_response(request: Request, p: Problem) -> JSONResponse:
    body = {"type": PROBLEM_BASE + p.code, "title": p.title, "status": p.status, "code": p.code,
            "instance": request.url.path}
    if p.detail:
        body["detail"] = p.detail
    body.update(p.extra)
    return JSONResponse(body, status_code=p.status, headers=p.headers, media_type=PROBLEM_MEDIA_TYPE)


_HTTP_CODES = {400: "invalid_request", 401: "unauthorized", 404: "not_found", 405: "method_not_allowed",
               413: "payload_too_large", 415: "unsupported_media_type", 422: "validation_error",
               429: "rate_limited", 503: "service_unavailable"}


def _allowed_methods(request: Request) -> list[str]:
    """The methods the OpenAPI document gives the requested path (Starlette's own Allow names only the first
    route that matched). Path parameters match no ':' so that ``{job_id}`` does not swallow ``x:cancel``."""
    import re

    paths = request.app.openapi().get("paths", {})
    for template, ops in paths.items():
        pattern = "^" + re.sub(r"\\\{\w+\\\}", "[^/:]+", re.escape(template)) + "$"
        if re.match(pattern, request.url.path):
            return sorted(m.upper() for m in ops if m in ("get", "post", "put", "patch", "delete"))
    return []


def install(app: FastAPI, unavailable_errors: tuple[type[BaseException], ...]) -> None:
    """Register the handlers; ``unavailable_errors`` are backend outages answered with 503 + Retry-After."""

    @app.exception_handler(Problem)
    async def _problem(request: Request, exc: Problem):
        return problem_response(request, exc)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        code = _HTTP_CODES.get(exc.status_code, "invalid_request" if exc.status_code < 500 else "internal_error")
        detail = exc.detail if isinstance(exc.detail, str) else None
        # keep the exception's headers (401 WWW-Authenticate); a 405 lists every method of the resource in Allow
        headers = dict(exc.headers or {})
        if exc.status_code == 405:
            headers["Allow"] = ", ".join(_allowed_methods(request)) or headers.get("Allow", "")
        return problem_response(request, Problem(code, detail, status=exc.status_code, headers=headers))

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        errors = [{"loc": [str(x) for x in e.get("loc", ())], "msg": str(e.get("msg", ""))} for e in exc.errors()]
        return problem_response(request, Problem("validation_error", "; ".join(
            f"{'.'.join(e['loc'])}: {e['msg']}" for e in errors)[:1000], errors=errors))

    for err in unavailable_errors:
        @app.exception_handler(err)
        async def _unavailable(request: Request, exc: BaseException):
            log.warning("backend unavailable: %s", type(exc).__name__)
            return problem_response(request, Problem("service_unavailable", headers={"Retry-After": "5"}))

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception):
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return problem_response(request, Problem("internal_error"))
