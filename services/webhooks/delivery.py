"""Emit job events to the tenant's webhook endpoints and send them: signed (Standard Webhooks), one attempt per
message on the ``webhooks`` queue, retried on the spec's schedule, never to loopback/private/link-local addresses
unless allow-listed. ``send(delivery_id, attempt, countdown_s)`` is how attempts are scheduled (Celery in the
workers, anything in tests)."""
from __future__ import annotations

import ipaddress
import json
import logging
import socket
import time
import uuid
from datetime import timedelta
from urllib.parse import urlsplit

import httpx

from services.pipeline.methods import reported
from services.storage.clock import utc_now
from services.storage.webhooks import WebhookStore
from services.webhooks import signing
from services.webhooks.config import WebhookSettings

log = logging.getLogger("puppeteer3d.webhooks")
TERMINAL = ("succeeded", "failed", "cancelled")
USER_AGENT = "Puppeteer3D-Webhooks/1.0"


class UnsafeDestination(ValueError):
    pass


def webhook_store(backend) -> WebhookStore:
    """The backend's webhook store (created once, on the job store's engine)."""
    store = getattr(backend, "_webhook_store", None)
    if store is None:
        store = WebhookStore(backend.store)
        backend._webhook_store = store
    return store


def _allowed(host: str, ip: ipaddress._BaseAddress, allow: tuple[str, ...]) -> bool:
    for entry in allow:
        if entry == host:
            return True
        try:
            if ip in ipaddress.ip_network(entry, strict=False):
                return True
        except ValueError:
            continue
    return False


def check_destination(url: str, settings: WebhookSettings) -> None:
    """Raise UnsafeDestination for a non-http(s) URL or one whose host resolves to a loopback, private,
    link-local, multicast, reserved or unspecified address that is not allow-listed."""
    parts = urlsplit(url)
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise UnsafeDestination("webhook URLs must be http(s)://host/...")
    host = parts.hostname
    try:
        infos = socket.getaddrinfo(host, parts.port or (443 if parts.scheme == "https" else 80),
                                   proto=socket.IPPROTO_TCP)
    except socket.gaierror as exc:
        raise UnsafeDestination(f"cannot resolve {host}: {exc}") from None
    for info in infos:
        ip = ipaddress.ip_address(info[4][0].split("%")[0])
        if getattr(ip, "ipv4_mapped", None):
            ip = ip.ipv4_mapped
        bad = (ip.is_loopback or ip.is_private or ip.is_link_local or ip.is_multicast or ip.is_reserved
               or ip.is_unspecified)
        if bad and not _allowed(host, ip, settings.allow_hosts):
            raise UnsafeDestination(f"{host} resolves to {ip}, a loopback/private/link-local address")


def event_payload(job, event: str) -> str:
    data = {"id": job.id, "type": str(job.type.value if hasattr(job.type, "value") else job.type),
            "status": str(job.status.value if hasattr(job.status, "value") else job.status),
            "error": {"code": job.error_code, "message": job.error_message or ""} if job.error_code else None,
            # each output as the job's own view lists it, with what made it (rig outputs: method, checkpoint)
            "outputs": [{"name": o["name"], "bytes": o["bytes"], "sha256": o["sha256"]} | reported(o)
                        for o in job.outputs or []],
            "finished_at": job.finished_at.isoformat() if job.finished_at else None,
            "links": {"self": f"/v1/jobs/{job.id}"}}
    return json.dumps({"type": event, "timestamp": utc_now().isoformat(), "data": data}, separators=(",", ":"))


def emit_job_event(backend, job_id: str, send) -> list[str]:
    """If the job has ended, record one delivery per subscribed endpoint (once per job and event) and schedule
    its first attempt. Returns the new delivery ids."""
    job = backend.store.get_job_by_id(job_id)
    if job is None:
        return []
    status = job.status.value if hasattr(job.status, "value") else str(job.status)
    if status not in TERMINAL:
        return []
    event = f"job.{status}"
    store = webhook_store(backend)
    created = []
    for endpoint in store.endpoints_for(job.tenant_id, event):
        delivery = store.create_delivery(endpoint, job.id, event, event_payload(job, event), "msg_" + uuid.uuid4().hex)
        if delivery is not None:
            created.append(delivery.id)
            send(delivery.id, 1, 0.0)
    return created


def _retry_after(response: httpx.Response) -> float | None:
    try:
        return float(response.headers["retry-after"])
    except (KeyError, ValueError):
        return None


def attempt_delivery(backend, delivery_id: str, attempt: int, settings: WebhookSettings | None = None,
                     client: httpx.Client | None = None) -> float | None:
    """Run attempt ``attempt`` of a delivery; returns the seconds until the next attempt, or None when done."""
    settings = settings or WebhookSettings()
    store = webhook_store(backend)
    delivery = store.begin_attempt(delivery_id, attempt)
    if delivery is None:
        return None
    endpoint = store.get_endpoint(None, delivery.endpoint_id)
    started = time.monotonic()

    def record(outcome, status_code=None, error=None, retry_in=None):
        nxt = utc_now() + timedelta(seconds=retry_in) if retry_in is not None else None
        store.record_attempt(delivery_id, status_code=status_code, error=error, outcome=outcome,
                             next_attempt_at=nxt, duration_ms=int((time.monotonic() - started) * 1000))
        return retry_in

    if endpoint is None or endpoint.disabled_at is not None:
        return record("failed", error="the endpoint was deleted or disabled")
    try:
        check_destination(endpoint.url, settings)
    except UnsafeDestination as exc:
        return record("refused", error=str(exc))
    body = delivery.payload.encode()
    ts = int(time.time())
    headers = {**signing.headers(endpoint.signing_secrets(utc_now()), delivery.id, ts, body),
               "content-type": "application/json", "user-agent": USER_AGENT}
    status_code, error, retry_hint = None, None, None
    own = client is None
    client = client or httpx.Client(timeout=settings.timeout_s, follow_redirects=False, trust_env=False)
    try:
        response = client.post(endpoint.url, content=body, headers=headers)
        status_code = response.status_code
        if 200 <= status_code < 300:
            return record("succeeded", status_code)
        if status_code == 410:
            store.disable_endpoint(endpoint.id, "the receiver answered 410 Gone")
            return record("failed", status_code, "410 Gone: the endpoint is disabled")
        error = f"HTTP {status_code}"
        if status_code in (429, 502, 503, 504):
            retry_hint = _retry_after(response)
    except httpx.HTTPError as exc:
        error = f"{type(exc).__name__}: {exc}"[:500]
    finally:
        if own:
            client.close()
    if attempt >= settings.max_attempts:
        return record("failed", status_code, error)
    delay = settings.delay_before(attempt + 1)
    if retry_hint is not None:
        delay = max(delay, min(retry_hint, 24 * 3600))
    return record("pending", status_code, error, delay)
