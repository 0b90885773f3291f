"""Reading an upload stream in chunks while counting and hashing it, stopping as soon as it passes its limit."""
from __future__ import annotations

import hashlib
from collections.abc import Iterator
from typing import BinaryIO

from services.storage.errors import BlobTooLarge

CHUNK_BYTES = 1 << 20


class MeteredChunks:
    """Iterate ``fileobj`` in chunks; ``bytes`` and ``sha256`` are final once iteration ends.

    Raises BlobTooLarge from inside the iteration the moment the running total exceeds ``max_bytes``, so a
    writer never has more than one chunk past the limit in hand.
    """

    def __init__(self, fileobj: BinaryIO, max_bytes: int, chunk_bytes: int = CHUNK_BYTES) -> None:
        if max_bytes < 0:
            raise ValueError(f"max_bytes must be >= 0, got {max_bytes}")
        self._fileobj = fileobj
        self._max_bytes = max_bytes
        self._chunk_bytes = chunk_bytes
        self._hash = hashlib.sha256()
        self.bytes = 0

    @property
    def sha256(self) -> str:
        return self._hash.hexdigest()

    def __iter__(self) -> Iterator[bytes]:
        while chunk := self._fileobj.read(self._chunk_bytes):
            self.bytes += len(chunk)
            if self.bytes > self._max_bytes:
                raise BlobTooLarge(self._max_bytes)
            self._hash.update(chunk)
            yield chunk
