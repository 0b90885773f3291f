"""POST /v1/uploads (multipart, streamed, typed by content) and GET /v1/uploads/{id}."""
from __future__ import annotations

import hashlib
import os
import tempfile
import uuid
from datetime import datetime, timedelta, timezone
from pathlib import Path as FilePath

from urllib.parse import quote

from fastapi import APIRouter, Depends, Path, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field
from starlette.datastructures import UploadFile

from api.deps import backend, tenant
from api.idempotency import idempotent
from api.problems import Problem
from api.schemas import Upload
from services.pipeline.inputs import InputRejected, probe_upload
from services.storage.blob_keys import upload_key
from services.storage.errors import BlobNotFound
from services.storage.filenames import sanitize_filename

router = APIRouter(prefix="/v1/uploads", tags=["uploads"])


def upload_body(u) -> dict:
    return Upload(id=u.id, kind=str(u.kind), format=u.format, media_type=u.media_type, filename=u.filename,
                  bytes=u.bytes, sha256=u.sha256, metadata=u.metadata or {}, created_at=u.created_at,
                  expires_at=u.expires_at).model_dump(mode="json")


@router.post("", status_code=201, response_model=Upload, summary="Upload a mesh, rigged GLB or video",
             openapi_extra={"requestBody": {"required": True, "content": {"multipart/form-data": {"schema": {
                 "type": "object", "required": ["file"],
                 "properties": {"file": {"type": "string", "format": "binary"}}}}}}})
async def create_upload(request: Request, tenant_id: str = Depends(tenant), be=Depends(backend)):
    return await idempotent(request, tenant_id, be, b"", lambda: _create_upload(request, tenant_id, be))


async def _create_upload(request: Request, tenant_id: str, be) -> tuple[int, dict, dict]:
    if not request.headers.get("content-type", "").startswith("multipart/form-data"):
        raise Problem("unsupported_media_type", "send the file as multipart/form-data in the field 'file'")
    form = await request.form(max_files=1, max_fields=4)
    part = form.get("file")
    if not isinstance(part, UploadFile):
        raise Problem("invalid_request", "the multipart field 'file' is missing")
    limits = be.settings.limits
    fd, tmp_name = tempfile.mkstemp(prefix="p3d-upload-")
    tmp = FilePath(tmp_name)
    try:
        with os.fdopen(fd, "wb") as out:
            while chunk := await part.read(1 << 20):
                out.write(chunk)
        size = tmp.stat().st_size
        if size > limits.upload_bytes:
            raise Problem("payload_too_large", f"the file has {size} bytes; the limit is {limits.upload_bytes}")
        probed = await _probe(tmp, limits)
        upload_id = new_upload_id()
        key = upload_key(tenant_id, upload_id)

        def store_blob():
            with open(tmp, "rb") as f:
                return be.blobs.put_stream(key, f, max_bytes=limits.upload_bytes, content_type=probed.media_type)

        info = await run_in_threadpool(store_blob)
        row = await _register(be, tenant_id, upload_id, key, part.filename, probed, info.bytes, info.sha256)
    finally:
        tmp.unlink(missing_ok=True)
        await form.close()
    return 201, upload_body(row), {"Location": f"/v1/uploads/{row.id}"}


UPLOAD_ID_PATTERN = r"^upl_[0-9a-f]{32}$"


def new_upload_id() -> str:
    return "upl_" + uuid.uuid4().hex


async def _probe(path: FilePath, limits):
    try:
        return await run_in_threadpool(probe_upload, path, limits)
    except InputRejected as exc:
        raise Problem(exc.code, str(exc)) from None


async def _register(be, tenant_id: str, upload_id: str, key: str, filename: str | None, probed, size: int, sha256: str):
    expires = datetime.now(timezone.utc) + timedelta(seconds=be.settings.limits.job_retention_s)
    return await run_in_threadpool(
        be.store.create_upload, tenant_id, id=upload_id, blob_key=key,
        filename=sanitize_filename(filename) if filename else None, kind=probed.kind, format=probed.format,
        media_type=probed.media_type, bytes=size, sha256=sha256, metadata=probed.metadata, expires_at=expires)


class PresignRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    filename: str | None = Field(None, max_length=255)


class PresignedUpload(BaseModel):
    id: str
    url: str
    fields: dict[str, str]
    max_bytes: int
    expires_at: datetime
    complete_url: str


@router.post("/presign", status_code=201, response_model=PresignedUpload,
             summary="Direct-to-S3 upload: a presigned POST form with a size cap; then call :complete")
async def presign_upload(request: Request, spec: PresignRequest, tenant_id: str = Depends(tenant), be=Depends(backend)):
    upload_id = new_upload_id()
    limits = be.settings.limits
    form = await run_in_threadpool(be.blobs.presigned_post, upload_key(tenant_id, upload_id), limits.upload_bytes,
                                   limits.presign_expiry_s)
    if form is None:
        raise Problem("presign_unsupported", "this server stores blobs locally: upload with POST /v1/uploads")
    complete = f"/v1/uploads/{upload_id}:complete" + (f"?filename={quote(spec.filename)}" if spec.filename else "")
    return {"id": upload_id, "url": form.url, "fields": form.fields, "max_bytes": form.max_bytes,
            "expires_at": form.expires_at, "complete_url": complete}


@router.post("/{upload_id}:complete", status_code=201, response_model=Upload,
             summary="Register a presigned upload once its object is in S3: checked like a direct upload")
async def complete_upload(upload_id: str = Path(pattern=UPLOAD_ID_PATTERN), filename: str | None = Query(None, max_length=255),
                          tenant_id: str = Depends(tenant), be=Depends(backend)):
    existing = await run_in_threadpool(be.store.get_upload, tenant_id, upload_id)
    if existing is not None:
        return JSONResponse(upload_body(existing), status_code=200)
    key = upload_key(tenant_id, upload_id)  # the tenant is in the key: another tenant's id finds nothing
    limits = be.settings.limits
    fd, tmp_name = tempfile.mkstemp(prefix="p3d-upload-")
    tmp = FilePath(tmp_name)
    try:
        def fetch() -> tuple[int, str]:
            digest, size = hashlib.sha256(), 0
            try:
                src = be.blobs.open(key)
            except BlobNotFound:
                raise Problem("not_found", f"nothing was uploaded for {upload_id}") from None
            with src, os.fdopen(fd, "wb") as out:
                while chunk := src.read(1 << 20):
                    size += len(chunk)
                    if size > limits.upload_bytes:  # S3 enforces the form's cap; this covers servers that don't
                        break
                    digest.update(chunk)
                    out.write(chunk)
            return size, digest.hexdigest()

        size, sha256 = await run_in_threadpool(fetch)
        try:
            if size > limits.upload_bytes:
                raise Problem("payload_too_large", f"the object exceeds the limit of {limits.upload_bytes} bytes")
            probed = await _probe(tmp, limits)
        except Problem:
            await run_in_threadpool(be.blobs.delete, key)  # rejected input leaves nothing behind
            raise
        row = await _register(be, tenant_id, upload_id, key, filename, probed, size, sha256)
    finally:
        tmp.unlink(missing_ok=True)
    return JSONResponse(upload_body(row), status_code=201, headers={"Location": f"/v1/uploads/{row.id}"})


@router.get("/{upload_id}", response_model=Upload, summary="An upload's type, size, checksum and probe results")
async def get_upload(upload_id: str, tenant_id: str = Depends(tenant), be=Depends(backend)):
    row = await run_in_threadpool(be.store.get_upload, tenant_id, upload_id)
    if row is None:
        raise Problem("not_found", f"no upload {upload_id}")
    return upload_body(row)
