"""Webhook endpoints per tenant (POST/GET/DELETE /v1/webhooks, secret rotation) and a job's delivery log."""
from __future__ import annotations

from datetime import datetime, timedelta
from typing import Literal

from fastapi import APIRouter, Depends, Response
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel, ConfigDict, Field

from api.deps import backend, tenant
from api.problems import Problem
from services.webhooks.config import EVENTS, WebhookSettings
from services.webhooks.delivery import UnsafeDestination, check_destination, webhook_store

router = APIRouter(tags=["webhooks"])
Event = Literal["job.succeeded", "job.failed", "job.cancelled"]


class WebhookCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    url: str = Field(max_length=2048, description="http(s) URL that receives POSTs")
    events: list[Event] = Field(default_factory=lambda: list(EVENTS), min_length=1)
    description: str | None = Field(None, max_length=500)


class Webhook(BaseModel):
    id: str
    url: str
    events: list[str]
    description: str | None = None
    created_at: datetime
    disabled_at: datetime | None = None
    disabled_reason: str | None = None
    previous_secret_expires_at: datetime | None = None
    secret: str | None = Field(None, description="whsec_...: returned only on creation and rotation")


class WebhookList(BaseModel):
    webhooks: list[Webhook]


class DeliveryAttempt(BaseModel):
    attempt: int
    at: str
    status_code: int | None = None
    error: str | None = None
    duration_ms: int


class Delivery(BaseModel):
    id: str = Field(description="the webhook-id header")
    endpoint_id: str
    event: str
    status: Literal["pending", "succeeded", "failed", "refused"]
    attempts: int
    next_attempt_at: datetime | None = None
    last_status_code: int | None = None
    last_error: str | None = None
    log: list[DeliveryAttempt]
    created_at: datetime


class DeliveryList(BaseModel):
    deliveries: list[Delivery]


def _body(e, with_secret: bool = False) -> dict:
    return Webhook(id=e.id, url=e.url, events=list(e.events), description=e.description, created_at=e.created_at,
                   disabled_at=e.disabled_at, disabled_reason=e.disabled_reason,
                   previous_secret_expires_at=e.previous_secret_expires_at,
                   secret=e.secret if with_secret else None).model_dump(mode="json", exclude_none=not with_secret)


@router.post("/v1/webhooks", status_code=201, response_model=Webhook, response_model_exclude_none=True,
             summary="Register a webhook endpoint (its secret is returned once)")
async def create_webhook(spec: WebhookCreate, tenant_id: str = Depends(tenant), be=Depends(backend)):
    try:
        await run_in_threadpool(check_destination, spec.url, WebhookSettings())
    except UnsafeDestination as exc:
        raise Problem("validation_error", f"url: {exc}") from None
    e = await run_in_threadpool(webhook_store(be).create_endpoint, tenant_id, spec.url, spec.events, spec.description)
    return _body(e, with_secret=True)


@router.get("/v1/webhooks", response_model=WebhookList, response_model_exclude_none=True,
            summary="The tenant's webhook endpoints")
async def list_webhooks(tenant_id: str = Depends(tenant), be=Depends(backend)):
    return {"webhooks": [_body(e) for e in await run_in_threadpool(webhook_store(be).list_endpoints, tenant_id)]}


@router.get("/v1/webhooks/{webhook_id}", response_model=Webhook, response_model_exclude_none=True,
            summary="One webhook endpoint")
async def get_webhook(webhook_id: str, tenant_id: str = Depends(tenant), be=Depends(backend)):
    e = await run_in_threadpool(webhook_store(be).get_endpoint, tenant_id, webhook_id)
    if e is None:
        raise Problem("not_found", f"no webhook {webhook_id}")
    return _body(e)


@router.delete("/v1/webhooks/{webhook_id}", status_code=204, summary="Delete a webhook endpoint")
async def delete_webhook(webhook_id: str, tenant_id: str = Depends(tenant), be=Depends(backend)):
    if not await run_in_threadpool(webhook_store(be).delete_endpoint, tenant_id, webhook_id):
        raise Problem("not_found", f"no webhook {webhook_id}")
    return Response(status_code=204)


@router.post("/v1/webhooks/{webhook_id}:rotate-secret", response_model=Webhook,
             summary="A new secret; the old one stays valid (both signatures are sent) for a grace period")
async def rotate_webhook_secret(webhook_id: str, tenant_id: str = Depends(tenant), be=Depends(backend)):
    grace = timedelta(seconds=WebhookSettings().rotation_grace_s)
    e = await run_in_threadpool(webhook_store(be).rotate_secret, tenant_id, webhook_id, grace)
    if e is None:
        raise Problem("not_found", f"no webhook {webhook_id}")
    return _body(e, with_secret=True)


@router.get("/v1/jobs/{job_id}/deliveries", response_model=DeliveryList, tags=["jobs"],
            summary="The webhook deliveries of a job, with every attempt")
async def job_deliveries(job_id: str, tenant_id: str = Depends(tenant), be=Depends(backend)):
    def read():
        if be.store.get_job(tenant_id, job_id) is None:
            raise Problem("not_found", f"no job {job_id}")
        return webhook_store(be).deliveries_for_job(tenant_id, job_id)

    rows = await run_in_threadpool(read)
    return {"deliveries": [Delivery(id=d.id, endpoint_id=d.endpoint_id, event=d.event, status=d.status,
                                    attempts=d.attempts, next_attempt_at=d.next_attempt_at,
                                    last_status_code=d.last_status_code, last_error=d.last_error,
                                    log=list(d.log), created_at=d.created_at).model_dump(mode="json")
                           for d in rows]}
