"""Blobs in an S3-compatible bucket (AWS, MinIO, moto). An object becomes visible only when its single PUT or
its multipart upload completes, so readers never see a partial object; an aborted upload leaves nothing."""
from __future__ import annotations

import io
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import timedelta
from typing import Any, BinaryIO

import boto3
from botocore.config import Config
from botocore.exceptions import ClientError, HTTPClientError, IncompleteReadError
from botocore.exceptions import ConnectionError as BotoConnectionError

from services.storage.blob_keys import validate_key, validate_prefix
from services.storage.blob_stream import MeteredChunks
from services.storage.blobs import DEFAULT_CONTENT_TYPE, BlobInfo, BlobStore, PresignedPost, check_expiry
from services.storage.clock import utc_now
from services.storage.errors import BlobNotFound, StorageError, StorageUnavailable
from services.storage.filenames import content_disposition

PART_BYTES = 8 << 20  # S3 parts are 5 MiB..5 GiB (the last may be smaller), at most 10,000 per upload
_TRANSIENT_NETWORK = (BotoConnectionError, HTTPClientError, IncompleteReadError)
_TRANSIENT_CODES = {"InternalError", "ServiceUnavailable", "SlowDown", "RequestTimeout", "OperationAborted"}
_MISSING_CODES = {"NoSuchKey", "NoSuchBucket", "NotFound", "404"}


@contextmanager
def _s3_errors(key: str) -> Iterator[None]:
    try:
        yield
    except ClientError as exc:
        code = str(exc.response.get("Error", {}).get("Code", ""))
        status = int(exc.response.get("ResponseMetadata", {}).get("HTTPStatusCode", 0))
        if code in _MISSING_CODES:
            raise BlobNotFound(key) from exc
        if status >= 500 or code in _TRANSIENT_CODES:
            raise StorageUnavailable(f"S3 {code or status} on {key!r}") from exc
        raise StorageError(f"S3 {code or status} on {key!r}: {exc}") from exc
    except _TRANSIENT_NETWORK as exc:
        raise StorageUnavailable(f"S3 unreachable on {key!r}: {exc}") from exc


class _S3Reader(io.RawIOBase):
    """A GetObject body whose read failures surface as storage errors."""

    def __init__(self, key: str, body: Any) -> None:
        self._key = key
        self._body = body

    def readable(self) -> bool:
        return True

    def readinto(self, buffer: Any) -> int:
        with _s3_errors(self._key):
            data = self._body.read(len(buffer))
        buffer[: len(data)] = data
        return len(data)

    def close(self) -> None:
        if not self.closed:
            self._body.close()
        super().close()


class S3BlobStore(BlobStore):
    def __init__(
        self,
        endpoint_url: str | None,
        bucket: str,
        access_key: str | None,
        secret_key: str | None,
        region: str = "us-east-1",
        *,
        public_endpoint_url: str | None = None,
        create_bucket: bool = True,
        part_bytes: int = PART_BYTES,
    ) -> None:
        """``public_endpoint_url`` signs the URLs handed to clients when they reach the store under another host
        than this process does (compose: ``http://minio:9000`` inside, ``http://localhost:9000`` outside)."""
        if part_bytes < 5 << 20:
            raise ValueError("S3 multipart parts must be at least 5 MiB")
        self._bucket = bucket
        self._region = region
        self._part_bytes = part_bytes
        self._client = self._make_client(endpoint_url, access_key, secret_key)
        self._signer = (
            self._make_client(public_endpoint_url, access_key, secret_key) if public_endpoint_url else self._client
        )
        if create_bucket:
            self._ensure_bucket()

    def _make_client(self, endpoint_url: str | None, access_key: str | None, secret_key: str | None) -> Any:
        config = Config(
            signature_version="s3v4",
            # MinIO and moto serve buckets under paths, not subdomains of their host.
            s3={"addressing_style": "path" if endpoint_url else "auto"},
            retries={"max_attempts": 3, "mode": "standard"},
            connect_timeout=5,
            read_timeout=60,
            # The default CRC32 trailers (botocore >= 1.36) are rejected by some S3-compatible servers.
            request_checksum_calculation="when_required",
            response_checksum_validation="when_required",
        )
        return boto3.session.Session().client(
            "s3",
            endpoint_url=endpoint_url,
            aws_access_key_id=access_key,
            aws_secret_access_key=secret_key,
            region_name=self._region,
            config=config,
        )

    def _ensure_bucket(self) -> None:
        with _s3_errors(self._bucket):
            try:
                self._client.head_bucket(Bucket=self._bucket)
                return
            except ClientError as exc:
                if str(exc.response.get("Error", {}).get("Code")) not in _MISSING_CODES:
                    raise
            extra = {} if self._region == "us-east-1" else {
                "CreateBucketConfiguration": {"LocationConstraint": self._region}
            }
            try:
                self._client.create_bucket(Bucket=self._bucket, **extra)
            except ClientError as exc:  # another process created it first
                if exc.response.get("Error", {}).get("Code") not in {"BucketAlreadyOwnedByYou", "BucketAlreadyExists"}:
                    raise

    def put_stream(
        self, key: str, fileobj: BinaryIO, max_bytes: int, content_type: str = DEFAULT_CONTENT_TYPE
    ) -> BlobInfo:
        validate_key(key)
        chunks = MeteredChunks(fileobj, max_bytes)
        buffer = bytearray()
        upload_id: str | None = None
        parts: list[dict[str, Any]] = []
        with _s3_errors(key):
            try:
                for chunk in chunks:
                    buffer += chunk
                    if len(buffer) >= self._part_bytes:
                        if upload_id is None:
                            upload_id = self._client.create_multipart_upload(
                                Bucket=self._bucket, Key=key, ContentType=content_type
                            )["UploadId"]
                        part = bytes(buffer[: self._part_bytes])
                        del buffer[: self._part_bytes]
                        parts.append(self._upload_part(key, upload_id, len(parts) + 1, part))
                if upload_id is None:
                    self._client.put_object(Bucket=self._bucket, Key=key, Body=bytes(buffer), ContentType=content_type)
                else:
                    if buffer:
                        parts.append(self._upload_part(key, upload_id, len(parts) + 1, bytes(buffer)))
                    self._client.complete_multipart_upload(
                        Bucket=self._bucket, Key=key, UploadId=upload_id, MultipartUpload={"Parts": parts}
                    )
            except BaseException:
                if upload_id is not None:
                    self._abort(key, upload_id)
                raise
        return BlobInfo(key, chunks.bytes, chunks.sha256, content_type)

    def _upload_part(self, key: str, upload_id: str, number: int, data: bytes) -> dict[str, Any]:
        etag = self._client.upload_part(
            Bucket=self._bucket, Key=key, UploadId=upload_id, PartNumber=number, Body=data
        )["ETag"]
        return {"PartNumber": number, "ETag": etag}

    def _abort(self, key: str, upload_id: str) -> None:
        """Best effort: the original error matters more; a bucket lifecycle rule reaps what this misses."""
        try:
            self._client.abort_multipart_upload(Bucket=self._bucket, Key=key, UploadId=upload_id)
        except (ClientError, *_TRANSIENT_NETWORK):
            pass

    def open(self, key: str) -> BinaryIO:
        validate_key(key)
        with _s3_errors(key):
            body = self._client.get_object(Bucket=self._bucket, Key=key)["Body"]
        return io.BufferedReader(_S3Reader(key, body), buffer_size=1 << 20)  # type: ignore[return-value]

    def exists(self, key: str) -> bool:
        validate_key(key)
        try:
            with _s3_errors(key):
                self._client.head_object(Bucket=self._bucket, Key=key)
        except BlobNotFound:
            return False
        return True

    def delete(self, key: str) -> None:
        validate_key(key)
        with _s3_errors(key):
            self._client.delete_object(Bucket=self._bucket, Key=key)

    def delete_prefix(self, prefix: str) -> int:
        validate_prefix(prefix)
        deleted = 0
        with _s3_errors(prefix):
            for page in self._client.get_paginator("list_objects_v2").paginate(Bucket=self._bucket, Prefix=prefix):
                objects = [{"Key": item["Key"]} for item in page.get("Contents", [])]
                if not objects:
                    continue
                result = self._client.delete_objects(Bucket=self._bucket, Delete={"Objects": objects, "Quiet": True})
                if result.get("Errors"):
                    raise StorageUnavailable(f"S3 kept {len(result['Errors'])} objects under {prefix!r}")
                deleted += len(objects)
        return deleted

    def url_for(self, key: str, expires_s: int, filename: str | None = None) -> str | None:
        params = {"Bucket": self._bucket, "Key": validate_key(key)}
        if filename is not None:
            params["ResponseContentDisposition"] = content_disposition(filename)
        return str(
            self._signer.generate_presigned_url("get_object", Params=params, ExpiresIn=check_expiry(expires_s))
        )

    def presigned_post(self, key: str, max_bytes: int, expires_s: int) -> PresignedPost | None:
        if max_bytes < 1:
            raise ValueError(f"max_bytes must be >= 1, got {max_bytes}")
        form = self._signer.generate_presigned_post(
            Bucket=self._bucket,
            Key=validate_key(key),
            Conditions=[["content-length-range", 1, max_bytes]],
            ExpiresIn=check_expiry(expires_s),
        )
        return PresignedPost(
            url=form["url"],
            fields=dict(form["fields"]),
            max_bytes=max_bytes,
            expires_at=utc_now() + timedelta(seconds=expires_s),
        )

    def ping(self) -> None:
        try:
            with _s3_errors(self._bucket):
                self._client.head_bucket(Bucket=self._bucket)
        except BlobNotFound as exc:
            raise StorageUnavailable(f"bucket {self._bucket!r} does not exist") from exc
