"""Blob stores against real backends: a directory on disk and a moto S3 server over HTTP."""
from __future__ import annotations

import base64
import hashlib
import io
import json
import os
from collections.abc import Callable
from pathlib import Path

import pytest
import requests

from services.storage.blob_keys import job_key, job_prefix, upload_key
from services.storage.blob_local import LocalBlobStore
from services.storage.blob_s3 import S3BlobStore
from services.storage.blobs import BlobStore
from services.storage.errors import BlobNotFound, BlobTooLarge, InvalidBlobKey, StorageUnavailable
from tests.storage_servers import S3_CREDENTIALS, blob_store, local_blobs, s3_blobs, s3_endpoint  # noqa: F401

pytestmark = pytest.mark.integration

MiB = 1 << 20
_POOL = os.urandom(2 * MiB)


class TrickleReader(io.RawIOBase):
    """A non-seekable stream of ``total`` pseudo-random bytes (``None``: endless) that hands out at most
    ``step`` bytes per read, like a socket, and calls ``on_read`` before each read."""

    def __init__(self, total: int | None, step: int = 300_000, on_read: Callable[[], None] = lambda: None) -> None:
        assert step <= MiB
        self.total = total
        self.step = step
        self.on_read = on_read
        self.served = 0
        self.digest = hashlib.sha256()

    def readable(self) -> bool:
        return True

    def readinto(self, buffer: memoryview) -> int:  # type: ignore[override]
        self.on_read()
        left = self.step if self.total is None else min(self.step, self.total - self.served)
        n = min(len(buffer), left)
        data = _POOL[self.served % MiB : self.served % MiB + n]
        buffer[:n] = data
        self.served += n
        self.digest.update(data)
        return n


def pending_multipart_uploads(store: S3BlobStore) -> list[object]:
    return store._client.list_multipart_uploads(Bucket=store._bucket).get("Uploads", [])


def test_put_get_roundtrip_and_sha256(blob_store: BlobStore) -> None:
    data = os.urandom(3 * MiB + 17)
    info = blob_store.put_bytes("uploads/t1/u1", data, "model/gltf-binary")
    assert (info.key, info.bytes, info.content_type) == ("uploads/t1/u1", len(data), "model/gltf-binary")
    assert info.sha256 == hashlib.sha256(data).hexdigest()
    assert blob_store.exists("uploads/t1/u1")
    assert not blob_store.exists("uploads/t1/u2")
    assert blob_store.get_bytes("uploads/t1/u1") == data
    with blob_store.open("uploads/t1/u1") as stream:
        assert stream.read(10) == data[:10]
        assert stream.read() == data[10:]


def test_put_stream_hashes_short_reads(blob_store: BlobStore) -> None:
    source = TrickleReader(2 * MiB + 5)
    info = blob_store.put_stream("jobs/j1/skin/weights.npz", source, max_bytes=4 * MiB)
    assert info.bytes == 2 * MiB + 5
    assert info.sha256 == source.digest.hexdigest()
    assert hashlib.sha256(blob_store.get_bytes(info.key)).hexdigest() == info.sha256


def test_exact_limit_is_allowed_one_more_byte_is_not(blob_store: BlobStore) -> None:
    assert blob_store.put_stream("a/exact", io.BytesIO(b"x" * 100), max_bytes=100).bytes == 100
    with pytest.raises(BlobTooLarge) as raised:
        blob_store.put_stream("a/over", io.BytesIO(b"x" * 101), max_bytes=100)
    assert raised.value.max_bytes == 100
    assert not blob_store.exists("a/over")


def test_limit_is_enforced_while_streaming_and_leaves_nothing(blob_store: BlobStore, tmp_path: Path) -> None:
    blob_store.put_bytes("uploads/t/old", b"previous version")
    endless = TrickleReader(None)
    with pytest.raises(BlobTooLarge):
        blob_store.put_stream("uploads/t/new", endless, max_bytes=MiB)
    # It stopped reading about one chunk past the limit rather than draining the stream.
    assert MiB < endless.served <= 3 * MiB
    with pytest.raises(BlobTooLarge):
        blob_store.put_stream("uploads/t/old", TrickleReader(3 * MiB), max_bytes=MiB)
    assert not blob_store.exists("uploads/t/new")
    assert blob_store.get_bytes("uploads/t/old") == b"previous version"
    if isinstance(blob_store, LocalBlobStore):
        root = tmp_path / "blobs"
        files = [path.relative_to(root).as_posix() for path in root.rglob("*") if path.is_file()]
        assert files == ["uploads/t/old"]  # no temp file left in .tmp either


def test_object_is_invisible_until_the_write_completes(blob_store: BlobStore) -> None:
    visible: list[bool] = []
    blob_store.put_stream(
        "jobs/j/export/new.glb",
        TrickleReader(MiB, on_read=lambda: visible.append(blob_store.exists("jobs/j/export/new.glb"))),
        max_bytes=2 * MiB,
    )
    assert len(visible) > 3 and not any(visible)
    blob_store.put_bytes("jobs/j/export/rig.glb", b"old")
    contents: list[bytes] = []
    blob_store.put_stream(
        "jobs/j/export/rig.glb",
        TrickleReader(MiB, on_read=lambda: contents.append(blob_store.get_bytes("jobs/j/export/rig.glb"))),
        max_bytes=2 * MiB,
    )
    assert len(contents) > 3 and set(contents) == {b"old"}  # readers see the old object until the switch
    assert len(blob_store.get_bytes("jobs/j/export/rig.glb")) == MiB


def test_missing_blob_and_idempotent_delete(blob_store: BlobStore) -> None:
    with pytest.raises(BlobNotFound):
        blob_store.open("uploads/t/none")
    with pytest.raises(BlobNotFound):
        blob_store.get_bytes("uploads/t/none")
    blob_store.put_bytes("uploads/t/one", b"1")
    blob_store.delete("uploads/t/one")
    blob_store.delete("uploads/t/one")
    assert not blob_store.exists("uploads/t/one")


def test_delete_prefix_removes_only_that_prefix(blob_store: BlobStore, tmp_path: Path) -> None:
    for name in ("skeleton/joints.txt", "skin/weights.npz", "export/rig.glb"):
        blob_store.put_bytes(job_key("abc", *name.split("/")), b"data")
    blob_store.put_bytes(job_key("abcd", "export", "rig.glb"), b"other job")
    assert blob_store.delete_prefix(job_prefix("abc")) == 3
    assert blob_store.delete_prefix(job_prefix("abc")) == 0
    assert not blob_store.exists("jobs/abc/export/rig.glb")
    assert blob_store.get_bytes("jobs/abcd/export/rig.glb") == b"other job"
    if isinstance(blob_store, LocalBlobStore):
        assert not (tmp_path / "blobs" / "jobs" / "abc").exists()  # empty directories pruned


def test_keys_cannot_escape_their_namespace(blob_store: BlobStore) -> None:
    for key in ["", "../etc/passwd", "/abs", "a//b", "a/../b", ".tmp/x", "a/.hidden", "a b", "é", "a/" + "x" * 1100]:
        with pytest.raises(InvalidBlobKey):
            blob_store.put_bytes(key, b"x")
        with pytest.raises(InvalidBlobKey):
            blob_store.exists(key)
        with pytest.raises(InvalidBlobKey):
            blob_store.delete_prefix(key)


def test_key_helpers() -> None:
    assert upload_key("t1", "u1") == "uploads/t1/u1"
    assert job_key("j1", "skin", "weights.npz") == "jobs/j1/skin/weights.npz"
    with pytest.raises(InvalidBlobKey):
        job_key("j1", "..", "x")


def test_local_store_has_no_urls_and_reports_a_bad_root(local_blobs: LocalBlobStore, tmp_path: Path) -> None:
    assert local_blobs.url_for("uploads/t/u", 60, "a.glb") is None
    assert local_blobs.presigned_post("uploads/t/u", 100, 60) is None
    local_blobs.ping()
    (tmp_path / "file").write_bytes(b"")
    with pytest.raises(StorageUnavailable):
        LocalBlobStore(tmp_path / "file")


def test_presigned_get_is_fetchable_over_http(s3_blobs: S3BlobStore) -> None:
    data = os.urandom(1000)
    s3_blobs.put_bytes("jobs/j/export/rig.glb", data, "model/gltf-binary")
    url = s3_blobs.url_for("jobs/j/export/rig.glb", 300, filename="Mönster rig.glb")
    assert url is not None and "X-Amz-Signature=" in url and "X-Amz-Expires=300" in url
    response = requests.get(url, timeout=10)
    assert response.status_code == 200
    assert response.content == data
    assert response.headers["Content-Type"] == "model/gltf-binary"
    assert response.headers["Content-Disposition"] == (
        "attachment; filename=\"M_nster rig.glb\"; filename*=UTF-8''M%C3%B6nster%20rig.glb"
    )
    with pytest.raises(ValueError):
        s3_blobs.url_for("jobs/j/export/rig.glb", 604_801)


def test_presigned_post_uploads_with_a_size_policy(s3_blobs: S3BlobStore) -> None:
    form = s3_blobs.presigned_post("uploads/t/direct", max_bytes=1000, expires_s=600)
    assert form is not None
    policy = json.loads(base64.b64decode(form.fields["policy"]))
    assert ["content-length-range", 1, 1000] in policy["conditions"]
    assert {"key": "uploads/t/direct"} in policy["conditions"]
    response = requests.post(form.url, data=form.fields, files={"file": ("mesh.glb", b"g" * 999)}, timeout=10)
    assert response.status_code == 204
    assert s3_blobs.get_bytes("uploads/t/direct") == b"g" * 999
    # moto 5.2.7 does not evaluate POST policies: a 1001-byte upload is accepted there. AWS S3 and MinIO
    # answer 400 EntityTooLarge. Callers should still check the size of what arrived.


def test_s3_multipart_upload_and_abort(s3_endpoint: str) -> None:  # noqa: F811
    store = S3BlobStore(s3_endpoint, "p3d-test-multipart", *S3_CREDENTIALS, part_bytes=5 * MiB)
    visible: list[bool] = []
    source = TrickleReader(11 * MiB + 3, step=MiB, on_read=lambda: visible.append(store.exists("uploads/t/video.mp4")))
    info = store.put_stream("uploads/t/video.mp4", source, max_bytes=20 * MiB, content_type="video/mp4")
    assert info.bytes == 11 * MiB + 3 and info.sha256 == source.digest.hexdigest()
    assert len(visible) == 13 and not any(visible)  # parts 1 and 2 were sent while these reads happened
    assert hashlib.sha256(store.get_bytes("uploads/t/video.mp4")).hexdigest() == info.sha256
    assert pending_multipart_uploads(store) == []
    with pytest.raises(BlobTooLarge):
        store.put_stream("uploads/t/huge.mp4", TrickleReader(None, step=MiB), max_bytes=12 * MiB)
    assert not store.exists("uploads/t/huge.mp4")
    assert pending_multipart_uploads(store) == []  # the parts already sent were aborted


def test_s3_unreachable_is_storage_unavailable() -> None:
    with pytest.raises(StorageUnavailable):
        S3BlobStore("http://127.0.0.1:9", "bucket", *S3_CREDENTIALS)
    store = S3BlobStore("http://127.0.0.1:9", "bucket", *S3_CREDENTIALS, create_bucket=False)
    with pytest.raises(StorageUnavailable):
        store.put_bytes("a/b", b"x")
    with pytest.raises(StorageUnavailable):
        store.ping()
