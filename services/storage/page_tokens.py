"""Opaque keyset page tokens: the (created_at, id) of the last row served plus a digest of the list filter, so a
token is refused when the other list parameters changed between pages (AIP-158)."""
from __future__ import annotations

import base64
import binascii
import hashlib
import json
from dataclasses import dataclass
from datetime import datetime

from services.storage.errors import InvalidPageToken


@dataclass(frozen=True)
class Cursor:
    created_at: datetime
    id: str


def filter_digest(*params: str | None) -> str:
    return hashlib.sha256(json.dumps(params).encode()).hexdigest()[:16]


def encode(cursor: Cursor, digest: str) -> str:
    raw = json.dumps({"t": cursor.created_at.isoformat(), "i": cursor.id, "f": digest}, separators=(",", ":"))
    return base64.urlsafe_b64encode(raw.encode()).decode().rstrip("=")


def decode(token: str, digest: str) -> Cursor:
    try:
        data = json.loads(base64.urlsafe_b64decode(token + "=" * (-len(token) % 4)))
        cursor = Cursor(datetime.fromisoformat(data["t"]), str(data["i"]))
        matches = data["f"] == digest
    except (ValueError, TypeError, KeyError, binascii.Error) as exc:
        raise InvalidPageToken("malformed page token") from exc
    if not matches:
        raise InvalidPageToken("page token was issued for different list parameters")
    if cursor.created_at.tzinfo is None:
        raise InvalidPageToken("malformed page token")
    return cursor
