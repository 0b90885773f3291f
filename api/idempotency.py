"""Idempotency-Key on POSTs (draft-ietf-httpapi-idempotency-key-header): the first response for a key is stored and
replayed; the same key with a different request is 422; while the first is still running, 409."""
from __future__ import annotations

import hashlib
import json

from fastapi import Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse

from api.problems import PROBLEM_MEDIA_TYPE, Problem, problem_response

# Transient answers are not remembered: the client may retry the same key and get a real result.
_NOT_STORED = {429, 500, 502, 503, 504}


async def idempotent(request: Request, tenant_id: str, be, fingerprint: bytes, handler) -> JSONResponse:
    """``handler()`` -> (status, json body, headers). For uploads the fingerprint is empty: the key alone counts."""
    key = request.headers.get("idempotency-key")
    if key is None:
        status, body, headers = await _answer(request, handler)
        return _response(status, body, headers)
    if not 1 <= len(key) <= 255 or not key.isprintable():
        raise Problem("invalid_request", "Idempotency-Key must be 1-255 printable characters")
    digest = hashlib.sha256(request.method.encode() + b" " + request.url.path.encode() + b"\n" + fingerprint).hexdigest()
    state, stored = await run_in_threadpool(be.store.idempotency_begin, tenant_id, key, digest)
    if state == "in_flight":
        raise Problem("idempotency_in_flight", headers={"Retry-After": "1"})
    if state == "mismatch":
        raise Problem("idempotency_key_reused")
    if state == "done":
        status, body, headers = stored
        return _response(status, body, {**headers, "Idempotent-Replayed": "true"})
    try:
        status, body, headers = await _answer(request, handler)
    except BaseException:
        await run_in_threadpool(be.store.idempotency_release, tenant_id, key)
        raise
    if status in _NOT_STORED:
        await run_in_threadpool(be.store.idempotency_release, tenant_id, key)
    else:
        await run_in_threadpool(be.store.idempotency_complete, tenant_id, key, status, body, headers)
    return _response(status, body, headers)


async def _answer(request: Request, handler) -> tuple[int, dict, dict]:
    try:
        return await handler()
    except Problem as p:
        resp = problem_response(request, p)
        return p.status, json.loads(resp.body), {**p.headers, "Content-Type": PROBLEM_MEDIA_TYPE}


def _response(status: int, body: dict, headers: dict) -> JSONResponse:
    headers = dict(headers)
    media = headers.pop("Content-Type", "application/json")
    return JSONResponse(body, status_code=status, headers=headers, media_type=media)
