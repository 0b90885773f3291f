"""Blobs as files under one root directory (embedded mode): temp file + fsync + os.replace makes writes atomic."""
from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

from services.storage.blob_keys import validate_key, validate_prefix
from services.storage.blob_stream import MeteredChunks
from services.storage.blobs import DEFAULT_CONTENT_TYPE, BlobInfo, BlobStore, PresignedPost, check_expiry
from services.storage.errors import BlobNotFound, InvalidBlobKey, StorageUnavailable


@contextmanager
def _os_errors(key: str) -> Iterator[None]:
    try:
        yield
    except (IsADirectoryError, NotADirectoryError) as exc:
        # The local tree cannot hold both "a" and "a/b", which S3 allows.
        raise InvalidBlobKey(f"key {key!r} collides with another key's directory") from exc
    except OSError as exc:
        raise StorageUnavailable(f"local blob store: {exc}") from exc


class LocalBlobStore(BlobStore):
    def __init__(self, root_dir: str | os.PathLike[str]) -> None:
        self._root = Path(root_dir).resolve()
        # Temp files live on the same file system as their targets (so os.replace is atomic) but outside
        # the key space: no key segment may start with '.'.
        self._tmp = self._root / ".tmp"
        try:
            self._tmp.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StorageUnavailable(f"local blob store root {self._root}: {exc}") from exc

    def _path(self, key: str) -> Path:
        return self._root / validate_key(key)

    def put_stream(
        self, key: str, fileobj: BinaryIO, max_bytes: int, content_type: str = DEFAULT_CONTENT_TYPE
    ) -> BlobInfo:
        path = self._path(key)
        chunks = MeteredChunks(fileobj, max_bytes)
        with _os_errors(key):
            fd, tmp = tempfile.mkstemp(dir=self._tmp)
            try:
                with os.fdopen(fd, "wb") as out:
                    os.fchmod(out.fileno(), 0o644)  # mkstemp makes 0600; other service users read blobs too
                    for chunk in chunks:
                        out.write(chunk)
                    out.flush()
                    os.fsync(out.fileno())
                self._publish(Path(tmp), path)
            except BaseException:
                Path(tmp).unlink(missing_ok=True)
                raise
        return BlobInfo(key, chunks.bytes, chunks.sha256, content_type)

    def _publish(self, tmp: Path, path: Path) -> None:
        for attempt in range(3):
            path.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.replace(tmp, path)
                return
            except FileNotFoundError:
                # A concurrent delete pruned the (then empty) directory between mkdir and replace.
                if attempt == 2:
                    raise

    def open(self, key: str) -> BinaryIO:
        path = self._path(key)
        try:
            return path.open("rb")
        except (FileNotFoundError, IsADirectoryError, NotADirectoryError) as exc:
            raise BlobNotFound(key) from exc
        except OSError as exc:
            raise StorageUnavailable(f"local blob store: {exc}") from exc

    def exists(self, key: str) -> bool:
        return self._path(key).is_file()

    def delete(self, key: str) -> None:
        path = self._path(key)
        with _os_errors(key):
            path.unlink(missing_ok=True)
        self._prune(path.parent)

    def delete_prefix(self, prefix: str) -> int:
        validate_prefix(prefix)
        head = prefix.rpartition("/")[0]
        base = self._root / head if head else self._root
        victims = [
            path
            for path in base.rglob("*")
            if path.is_file() and path.relative_to(self._root).as_posix().startswith(prefix)
        ]
        with _os_errors(prefix):
            for path in victims:
                path.unlink(missing_ok=True)
        for directory in sorted({path.parent for path in victims}, key=lambda d: len(d.parts), reverse=True):
            self._prune(directory)
        return len(victims)

    def _prune(self, directory: Path) -> None:
        """Remove ``directory`` and its parents while they are empty, stopping at the root."""
        while directory != self._root and self._root in directory.parents:
            try:
                directory.rmdir()
            except OSError:  # not empty (or already gone): parents are not empty either
                return
            directory = directory.parent

    def url_for(self, key: str, expires_s: int, filename: str | None = None) -> str | None:
        validate_key(key)
        check_expiry(expires_s)
        return None

    def presigned_post(self, key: str, max_bytes: int, expires_s: int) -> PresignedPost | None:
        validate_key(key)
        check_expiry(expires_s)
        return None

    def ping(self) -> None:
        if not (self._tmp.is_dir() and os.access(self._tmp, os.W_OK)):
            raise StorageUnavailable(f"local blob store root {self._root} is not a writable directory")
