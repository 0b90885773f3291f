"""Blob key layout and validation: keys are '/'-separated segments that stay inside their namespace."""
from __future__ import annotations

import re

from services.storage.errors import InvalidBlobKey

# A segment never starts with '.', so no key reaches '..' or the local store's hidden '.tmp' directory.
_SEGMENT = re.compile(r"[A-Za-z0-9_\-][A-Za-z0-9_.\-]{0,254}")
MAX_KEY_LENGTH = 1024  # the S3 limit, in bytes; keys are ASCII here


def validate_key(key: str) -> str:
    """Return ``key`` unchanged, or raise InvalidBlobKey."""
    if not key or len(key) > MAX_KEY_LENGTH:
        raise InvalidBlobKey(f"key length must be 1..{MAX_KEY_LENGTH}: {key!r}")
    for segment in key.split("/"):
        if not _SEGMENT.fullmatch(segment):
            raise InvalidBlobKey(f"bad key segment {segment!r} in {key!r}")
    return key


def validate_prefix(prefix: str) -> str:
    """A prefix is a key, optionally ending with '/', so it can name a whole 'directory'."""
    validate_key(prefix.removesuffix("/"))
    return prefix


def upload_key(tenant_id: str, upload_id: str) -> str:
    return validate_key(f"uploads/{tenant_id}/{upload_id}")


def job_prefix(job_id: str) -> str:
    """Everything a job wrote; delete it with BlobStore.delete_prefix when the job expires."""
    return validate_prefix(f"jobs/{job_id}/")


def job_key(job_id: str, stage: str, name: str) -> str:
    """Where a stage writes an output: rewriting it on a redelivery replaces the same object."""
    return validate_key(f"jobs/{job_id}/{stage}/{name}")
