"""Standard Webhooks v1 signatures (standardwebhooks.com), self-contained: copy this file into a receiver.

    webhook-id:        msg_...            (the dedup key)
    webhook-timestamp: 1700000000         (seconds since the epoch)
    webhook-signature: v1,<base64(HMAC-SHA256(key, "{id}.{timestamp}.{body}"))> [v1,<...> ...]

The key is the base64 part of the secret ``whsec_<base64>`` (24-64 random bytes). While a secret is being rotated,
the sender signs with both the new and the old secret (space-separated), so either one verifies.
"""
from __future__ import annotations

import base64
import hashlib
import hmac
import secrets
import time
from collections.abc import Iterable, Mapping

PREFIX = "whsec_"
TOLERANCE_S = 5 * 60


class WebhookVerificationError(ValueError):
    pass


def generate_secret(nbytes: int = 32) -> str:
    if not 24 <= nbytes <= 64:
        raise ValueError("Standard Webhooks secrets have 24-64 bytes")
    return PREFIX + base64.b64encode(secrets.token_bytes(nbytes)).decode()


def _key(secret: str) -> bytes:
    return base64.b64decode(secret[len(PREFIX):] if secret.startswith(PREFIX) else secret)


def sign(secret: str, msg_id: str, timestamp: int, body: bytes | str) -> str:
    """One ``v1,<base64>`` signature."""
    payload = body.encode() if isinstance(body, str) else body
    to_sign = f"{msg_id}.{int(timestamp)}.".encode() + payload
    return "v1," + base64.b64encode(hmac.new(_key(secret), to_sign, hashlib.sha256).digest()).decode()


def signature_header(secrets_: Iterable[str], msg_id: str, timestamp: int, body: bytes | str) -> str:
    """The ``webhook-signature`` value: one signature per secret, space-separated."""
    return " ".join(sign(s, msg_id, timestamp, body) for s in secrets_)


def headers(secrets_: Iterable[str], msg_id: str, timestamp: int, body: bytes | str) -> dict[str, str]:
    return {"webhook-id": msg_id, "webhook-timestamp": str(int(timestamp)),
            "webhook-signature": signature_header(secrets_, msg_id, timestamp, body)}


def verify(payload: bytes | str, headers: Mapping[str, str], secret: str | Iterable[str], *,
           tolerance_s: int = TOLERANCE_S, now: float | None = None) -> None:
    """Raise WebhookVerificationError unless one ``v1`` signature in ``headers`` matches ``payload`` (the raw
    body, exactly as received) under ``secret`` (or any of several secrets) and the timestamp is within
    ``tolerance_s`` of ``now``. Header names are matched case-insensitively."""
    lower = {k.lower(): v for k, v in headers.items()}
    msg_id, ts, sigs = lower.get("webhook-id"), lower.get("webhook-timestamp"), lower.get("webhook-signature")
    if not msg_id or not ts or not sigs:
        raise WebhookVerificationError("missing webhook-id, webhook-timestamp or webhook-signature")
    try:
        timestamp = int(ts)
    except ValueError:
        raise WebhookVerificationError("webhook-timestamp is not an integer") from None
    now = time.time() if now is None else now
    if abs(now - timestamp) > tolerance_s:
        raise WebhookVerificationError("webhook-timestamp is too old or too new")
    candidates = [secret] if isinstance(secret, str) else list(secret)
    for s in candidates:
        expected = sign(s, msg_id, timestamp, payload).split(",", 1)[1].encode()
        for sig in sigs.split():
            version, _, value = sig.partition(",")
            if version == "v1" and hmac.compare_digest(value.encode(), expected):
                return
    raise WebhookVerificationError("no matching signature")
