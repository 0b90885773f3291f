"""API key material: random secrets shown once, stored only as a SHA-256 digest plus a short display prefix.

A plain (unsalted, fast) hash is right here: keys carry 256 random bits, so there is nothing to brute-force, and
the digest doubles as the lookup index.
"""
from __future__ import annotations

import hashlib
import secrets

KEY_PREFIX = "p3d_"
DISPLAY_CHARS = 12


def generate_key() -> str:
    return KEY_PREFIX + secrets.token_urlsafe(32)


def hash_key(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


def display_prefix(key: str) -> str:
    return key[:DISPLAY_CHARS]
