"""Identifiers of tenants, keys, uploads and jobs: random UUID4 strings (36 characters; columns hold 64)."""
from __future__ import annotations

import uuid


def new_id() -> str:
    return str(uuid.uuid4())
