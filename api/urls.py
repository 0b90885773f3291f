"""Absolute URLs of job resources, built from the request's base URL (``request.url_for`` walks every route, which
is too slow for a status poll)."""
from __future__ import annotations

from urllib.parse import quote

from fastapi import Request

JOBS_PREFIX = "/v1/jobs"


def job_url(request: Request, job_id: str, *tail: str) -> str:
    """``{base}/v1/jobs/{job_id}[/tail...]``, each tail segment percent-encoded."""
    return str(request.base_url) + "/".join((JOBS_PREFIX.lstrip("/"), job_id, *(quote(t, safe="") for t in tail)))
