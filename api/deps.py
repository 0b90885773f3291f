"""Request-scoped dependencies: the backend, the calling tenant (API key), and the rate limit."""
from __future__ import annotations

import hmac

from fastapi import Depends, Request
from fastapi.concurrency import run_in_threadpool

from api.problems import Problem

LOCAL_TENANT = "local"


async def backend(request: Request):
    # async: FastAPI runs a plain-def dependency in the threadpool, a thread hop on every request
    return request.app.state.backend


async def tenant(request: Request, be=Depends(backend)) -> str:
    """The tenant id of the caller. With no API keys configured, every caller is the one local tenant."""
    auth = request.headers.get("authorization", "")
    scheme, _, token = auth.partition(" ")
    if not request.app.state.keys_required():
        tenant_id = LOCAL_TENANT
    else:
        if not hmac.compare_digest(scheme.lower().encode(), b"bearer") or not token.strip():
            raise Problem("unauthorized", "send 'Authorization: Bearer <api key>'", headers={"WWW-Authenticate": "Bearer"})
        found = await run_in_threadpool(be.store.authenticate, token.strip())
        if found is None:
            raise Problem("unauthorized", "the API key is not valid", headers={"WWW-Authenticate": "Bearer"})
        tenant_id = found.id
    limiter = request.app.state.rate_limiter
    wait = await run_in_threadpool(limiter.acquire, tenant_id) if limiter.remote else limiter.acquire(tenant_id)
    if wait > 0:
        retry = max(1, int(wait + 0.999))
        raise Problem("rate_limited", f"at most {limiter.rate:g} requests per second",
                      headers={"Retry-After": str(retry)}, retry_after=retry)
    return tenant_id
