"""The blob store interface shared by the local-directory and S3 implementations.

Every write is atomic: a reader sees either no object or the whole object, never a partial one. Backend
failures that may pass (connection refused, timeouts, 5xx, disk errors) are raised as StorageUnavailable.
"""
from __future__ import annotations

import io
from abc import ABC, abstractmethod
from dataclasses import dataclass
from datetime import datetime
from typing import BinaryIO

DEFAULT_CONTENT_TYPE = "application/octet-stream"
MAX_URL_EXPIRY_S = 604_800  # SigV4 presigned URLs live at most 7 days


@dataclass(frozen=True)
class BlobInfo:
    key: str
    bytes: int
    sha256: str  # hex digest of the stored bytes
    content_type: str


@dataclass(frozen=True)
class PresignedPost:
    """An HTML-form upload target: POST multipart/form-data to ``url`` with ``fields`` then the ``file`` part."""

    url: str
    fields: dict[str, str]
    max_bytes: int
    expires_at: datetime


def check_expiry(expires_s: int) -> int:
    if not 1 <= expires_s <= MAX_URL_EXPIRY_S:
        raise ValueError(f"expires_s must be in 1..{MAX_URL_EXPIRY_S}, got {expires_s}")
    return expires_s


class BlobStore(ABC):
    @abstractmethod
    def put_stream(
        self, key: str, fileobj: BinaryIO, max_bytes: int, content_type: str = DEFAULT_CONTENT_TYPE
    ) -> BlobInfo:
        """Store ``fileobj`` read to its end under ``key``, replacing any object there.

        Raises BlobTooLarge as soon as more than ``max_bytes`` were read; then nothing new is stored under
        ``key`` (an object already there stays as it was)."""

    def put_bytes(self, key: str, data: bytes, content_type: str = DEFAULT_CONTENT_TYPE) -> BlobInfo:
        return self.put_stream(key, io.BytesIO(data), len(data), content_type)

    @abstractmethod
    def open(self, key: str) -> BinaryIO:
        """A readable binary stream of the object (close it, or use it in a ``with``); BlobNotFound if absent."""

    def get_bytes(self, key: str) -> bytes:
        with self.open(key) as stream:
            return stream.read()

    @abstractmethod
    def exists(self, key: str) -> bool: ...

    @abstractmethod
    def delete(self, key: str) -> None:
        """Remove the object; a missing object is not an error."""

    @abstractmethod
    def delete_prefix(self, prefix: str) -> int:
        """Remove every object whose key starts with ``prefix``; returns how many were removed."""

    @abstractmethod
    def url_for(self, key: str, expires_s: int, filename: str | None = None) -> str | None:
        """A presigned GET URL valid for ``expires_s`` seconds (downloads as ``filename`` when given), or None
        where the backend has no URLs of its own and the API must serve the bytes itself."""

    @abstractmethod
    def presigned_post(self, key: str, max_bytes: int, expires_s: int) -> PresignedPost | None:
        """A direct-upload form for ``key`` accepting 1..``max_bytes`` bytes, or None where the backend has
        none (then clients upload through the API)."""

    @abstractmethod
    def ping(self) -> None:
        """Raise StorageUnavailable unless the backend answers (readiness probe)."""
