"""Short-lived signed tokens for the browser viewer: a page opened from a link cannot send a Bearer header, so the
viewer URL carries ``?token=<expiry>.<HMAC-SHA256(server secret, job id + tenant + expiry)>`` instead; never the
API key. The secret is ``P3D_VIEWER_SECRET`` or, when unset, a random one kept in the data directory (set the
variable when several API replicas serve the same jobs)."""
from __future__ import annotations

import base64
import hashlib
import hmac
import math
import os
import secrets
import time
from pathlib import Path

TTL_S = int(os.environ.get("P3D_VIEWER_TOKEN_TTL_S", 3600))
_BUCKET_S = 300  # expiries are rounded up to this, so a job body (and its ETag) is stable between polls
_cache: dict[str, bytes] = {}


def server_secret(data_dir: Path) -> bytes:
    env = os.environ.get("P3D_VIEWER_SECRET")
    if env:
        return env.encode()
    key = str(data_dir)
    if key not in _cache:
        path = Path(data_dir) / "viewer.secret"
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            with os.fdopen(fd, "w") as f:
                f.write(secrets.token_hex(32))
        except FileExistsError:
            pass
        _cache[key] = path.read_text().strip().encode()
    return _cache[key]


def _sig(secret: bytes, tenant_id: str, job_id: str, expires: int) -> str:
    mac = hmac.new(secret, f"viewer\n{tenant_id}\n{job_id}\n{expires}".encode(), hashlib.sha256).digest()
    return base64.urlsafe_b64encode(mac).decode().rstrip("=")


def make_token(secret: bytes, tenant_id: str, job_id: str, ttl_s: int = TTL_S, now: float | None = None) -> str:
    now = time.time() if now is None else now
    expires = int(math.ceil((now + ttl_s) / _BUCKET_S) * _BUCKET_S)
    return f"{expires}.{_sig(secret, tenant_id, job_id, expires)}"


def check_token(secret: bytes, tenant_id: str, job_id: str, token: str, now: float | None = None) -> bool:
    expires_s, _, sig = (token or "").partition(".")
    if not expires_s.isdigit() or not sig:
        return False
    now = time.time() if now is None else now
    if int(expires_s) < now:
        return False
    return hmac.compare_digest(sig.encode(), _sig(secret, tenant_id, job_id, int(expires_s)).encode())
