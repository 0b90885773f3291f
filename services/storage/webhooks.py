"""Webhook endpoints and their delivery log, on the job store's engine (tables from migration 0002).

An endpoint belongs to one tenant; its secret (``whsec_...``) is returned once, at creation or rotation. Rotation
keeps the previous secret valid until ``previous_secret_expires_at``: until then deliveries carry both signatures.
A delivery is one (endpoint, job, event); emitting the same event twice for a job records (and sends) it once.
"""
from __future__ import annotations

import uuid
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError

from services.storage.clock import Clock, utc_now
from services.storage.models import WebhookDeliveryRow, WebhookEndpointRow
from services.webhooks.signing import generate_secret

DELETED = "deleted"


@dataclass(frozen=True)
class WebhookEndpoint:
    id: str
    tenant_id: str
    url: str
    events: tuple[str, ...]
    description: str | None
    secret: str
    previous_secret: str | None
    previous_secret_expires_at: datetime | None
    disabled_at: datetime | None
    disabled_reason: str | None
    created_at: datetime

    def signing_secrets(self, now: datetime) -> list[str]:
        out = [self.secret]
        if self.previous_secret and self.previous_secret_expires_at and self.previous_secret_expires_at > now:
            out.append(self.previous_secret)
        return out


@dataclass(frozen=True)
class WebhookDelivery:
    id: str
    endpoint_id: str
    tenant_id: str
    job_id: str
    event: str
    payload: str
    status: str
    attempts: int
    next_attempt_at: datetime | None
    last_status_code: int | None
    last_error: str | None
    log: tuple[dict[str, Any], ...]
    created_at: datetime
    updated_at: datetime


class WebhookStore:
    def __init__(self, jobstore, *, clock: Clock = utc_now) -> None:
        """Shares ``jobstore``'s engine, transactions and error mapping."""
        self._jobs = jobstore
        self._clock = clock

    def _tx(self, write: bool = False):
        return self._jobs._tx(write)

    # -- endpoints ---------------------------------------------------------------------------------------------

    def create_endpoint(self, tenant_id: str, url: str, events: list[str], description: str | None = None
                        ) -> WebhookEndpoint:
        row = WebhookEndpointRow(id="we_" + uuid.uuid4().hex, tenant_id=tenant_id, url=url, events=list(events),
                                 description=description, secret=generate_secret(), previous_secret=None,
                                 previous_secret_expires_at=None, disabled_at=None, disabled_reason=None,
                                 created_at=self._clock())
        with self._tx(write=True) as session:
            session.add(row)
        return _endpoint(row)

    def list_endpoints(self, tenant_id: str) -> list[WebhookEndpoint]:
        query = (select(WebhookEndpointRow).where(WebhookEndpointRow.tenant_id == tenant_id)
                 .order_by(WebhookEndpointRow.created_at, WebhookEndpointRow.id))
        with self._tx() as session:
            return [_endpoint(r) for r in session.scalars(query) if r.disabled_reason != DELETED]

    def get_endpoint(self, tenant_id: str | None, endpoint_id: str) -> WebhookEndpoint | None:
        """None also for another tenant's or a deleted endpoint; ``tenant_id`` None: any tenant (workers)."""
        with self._tx() as session:
            row = session.get(WebhookEndpointRow, endpoint_id)
            if row is None or (tenant_id is not None and row.tenant_id != tenant_id) or row.disabled_reason == DELETED:
                return None
            return _endpoint(row)

    def delete_endpoint(self, tenant_id: str, endpoint_id: str) -> bool:
        """Soft delete: no more deliveries, but the delivery log of past jobs stays readable."""
        with self._tx(write=True) as session:
            row = session.get(WebhookEndpointRow, endpoint_id, with_for_update=True)
            if row is None or row.tenant_id != tenant_id or row.disabled_reason == DELETED:
                return False
            row.disabled_at, row.disabled_reason = self._clock(), DELETED
            return True

    def rotate_secret(self, tenant_id: str, endpoint_id: str, grace: timedelta) -> WebhookEndpoint | None:
        """A new secret; the current one stays valid (both signatures are sent) for ``grace``."""
        with self._tx(write=True) as session:
            row = session.get(WebhookEndpointRow, endpoint_id, with_for_update=True)
            if row is None or row.tenant_id != tenant_id or row.disabled_reason == DELETED:
                return None
            row.previous_secret, row.previous_secret_expires_at = row.secret, self._clock() + grace
            row.secret = generate_secret()
            return _endpoint(row)

    def disable_endpoint(self, endpoint_id: str, reason: str) -> None:
        with self._tx(write=True) as session:
            row = session.get(WebhookEndpointRow, endpoint_id, with_for_update=True)
            if row is not None and row.disabled_at is None:
                row.disabled_at, row.disabled_reason = self._clock(), reason[:200]

    def endpoints_for(self, tenant_id: str, event: str) -> list[WebhookEndpoint]:
        return [e for e in self.list_endpoints(tenant_id) if e.disabled_at is None and event in e.events]

    # -- deliveries --------------------------------------------------------------------------------------------

    def create_delivery(self, endpoint: WebhookEndpoint, job_id: str, event: str, payload: str, msg_id: str
                        ) -> WebhookDelivery | None:
        """A pending delivery, or None when this endpoint already has one for this job and event."""
        now = self._clock()
        row = WebhookDeliveryRow(id=msg_id, endpoint_id=endpoint.id, tenant_id=endpoint.tenant_id,
                                 job_id=job_id, event=event, payload=payload, status="pending", attempts=0,
                                 next_attempt_at=now, last_status_code=None, last_error=None, log=[],
                                 created_at=now, updated_at=now)
        try:
            with self._tx(write=True) as session:
                exists = session.scalar(select(WebhookDeliveryRow.id).where(
                    WebhookDeliveryRow.endpoint_id == endpoint.id, WebhookDeliveryRow.job_id == job_id,
                    WebhookDeliveryRow.event == event))
                if exists is not None:
                    return None
                session.add(row)
        except IntegrityError:
            return None
        return _delivery(row)

    def get_delivery(self, delivery_id: str) -> WebhookDelivery | None:
        with self._tx() as session:
            row = session.get(WebhookDeliveryRow, delivery_id)
            return None if row is None else _delivery(row)

    def deliveries_for_job(self, tenant_id: str, job_id: str) -> list[WebhookDelivery]:
        query = (select(WebhookDeliveryRow)
                 .where(WebhookDeliveryRow.tenant_id == tenant_id, WebhookDeliveryRow.job_id == job_id)
                 .order_by(WebhookDeliveryRow.created_at, WebhookDeliveryRow.id))
        with self._tx() as session:
            return [_delivery(r) for r in session.scalars(query)]

    def begin_attempt(self, delivery_id: str, attempt: int) -> WebhookDelivery | None:
        """Claim attempt number ``attempt`` (1-based): None if the delivery ended or that attempt already ran
        (a duplicated or redelivered message), so each attempt is sent at most once per message."""
        with self._tx(write=True) as session:
            row = session.get(WebhookDeliveryRow, delivery_id, with_for_update=True)
            if row is None or row.status != "pending" or row.attempts != attempt - 1:
                return None
            row.attempts = attempt
            row.updated_at = self._clock()
            return _delivery(row)

    def record_attempt(self, delivery_id: str, *, status_code: int | None, error: str | None, outcome: str,
                       next_attempt_at: datetime | None, duration_ms: int) -> None:
        """``outcome``: pending (a retry follows at ``next_attempt_at``), succeeded, failed or refused."""
        with self._tx(write=True) as session:
            row = session.get(WebhookDeliveryRow, delivery_id, with_for_update=True)
            if row is None:
                return
            now = self._clock()
            row.log = [*row.log, {"attempt": row.attempts, "at": now.isoformat(), "status_code": status_code,
                                  "error": error, "duration_ms": duration_ms}]
            row.status, row.last_status_code, row.last_error = outcome, status_code, error
            row.next_attempt_at = next_attempt_at
            row.updated_at = now


def _endpoint(r: WebhookEndpointRow) -> WebhookEndpoint:
    return WebhookEndpoint(r.id, r.tenant_id, r.url, tuple(r.events), r.description, r.secret, r.previous_secret,
                           r.previous_secret_expires_at, r.disabled_at, r.disabled_reason, r.created_at)


def _delivery(r: WebhookDeliveryRow) -> WebhookDelivery:
    return WebhookDelivery(r.id, r.endpoint_id, r.tenant_id, r.job_id, r.event, r.payload, r.status, r.attempts,
                           r.next_attempt_at, r.last_status_code, r.last_error, tuple(r.log), r.created_at,
                           r.updated_at)
