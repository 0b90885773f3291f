"""Typed errors of the storage layer; callers map them to HTTP statuses or Celery retries."""
from __future__ import annotations


class StorageError(Exception):
    """Base class of every error raised by services.storage."""


class StorageUnavailable(StorageError):
    """A backend (database, disk, S3) failed in a way that may pass: retry later, answer 503."""


class BlobNotFound(StorageError, KeyError):
    """No blob is stored under the key."""

    def __init__(self, key: str) -> None:
        super().__init__(key)
        self.key = key

    def __str__(self) -> str:
        return f"no blob under key {self.key!r}"


class BlobTooLarge(StorageError):
    """A stream went past its byte limit; nothing was stored."""

    def __init__(self, max_bytes: int) -> None:
        super().__init__(f"blob exceeds the limit of {max_bytes} bytes")
        self.max_bytes = max_bytes


class InvalidBlobKey(StorageError, ValueError):
    """A key that could escape its namespace or the local root (empty segment, '..', leading dot, odd characters)."""


class InvalidPageToken(StorageError, ValueError):
    """A page token that is malformed or was issued for other list parameters."""


class VersionMismatch(StorageError):
    """The job changed since the version the caller last saw (If-Match failed)."""

    def __init__(self, current_version: int) -> None:
        super().__init__(f"job is at version {current_version}")
        self.current_version = current_version


class ActiveJobLimit(StorageError):
    """The tenant already has as many queued or running jobs as it may."""

    def __init__(self, limit: int) -> None:
        super().__init__(f"at most {limit} queued or running jobs per tenant")
        self.limit = limit
