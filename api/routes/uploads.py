"""POST /v1/uploads (multipart, streamed, typed by content) and GET /v1/uploads/{id}."""
from __future__ import annotations

import os
import tempfile
import uuid
from datetime import datetime, timedelta, timezone
from pathlib import Path

from fastapi import APIRouter, Depends, Request
from fastapi.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile

from api.deps import backend, tenant
from api.idempotency import idempotent
from api.problems import Problem
from api.schemas import Upload
from services.pipeline.inputs import InputRejected, probe_upload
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
    tmp = Path(tmp_name)
    try:
        with os.fdopen(fd, "wb") as out:
            while chunk := await part.read(1 << 20):
                out.write(chunk)
        size = tmp.stat().st_size
        if size > limits.upload_bytes:
            raise Problem("payload_too_large", f"the file has {size} bytes; the limit is {limits.upload_bytes}")
        try:
            probed = await run_in_threadpool(probe_upload, tmp, limits)
        except InputRejected as exc:
            raise Problem(exc.code, str(exc)) from None
        upload_id = "upl_" + uuid.uuid4().hex
        key = f"uploads/{tenant_id}/{upload_id}"

        def store_blob():
            with open(tmp, "rb") as f:
                return be.blobs.put_stream(key, f, max_bytes=limits.upload_bytes, content_type=probed.media_type)

        info = await run_in_threadpool(store_blob)
        expires = datetime.now(timezone.utc) + timedelta(seconds=limits.job_retention_s)
        row = await run_in_threadpool(
            be.store.create_upload, tenant_id, id=upload_id, blob_key=key, filename=sanitize_filename(part.filename) if part.filename else None,
            kind=probed.kind, format=probed.format, media_type=probed.media_type, bytes=info.bytes,
            sha256=info.sha256, metadata=probed.metadata, expires_at=expires)
    finally:
        tmp.unlink(missing_ok=True)
        await form.close()
    return 201, upload_body(row), {"Location": f"/v1/uploads/{row.id}"}


@router.get("/{upload_id}", response_model=Upload, summary="An upload's type, size, checksum and probe results")
async def get_upload(upload_id: str, tenant_id: str = Depends(tenant), be=Depends(backend)):
    row = await run_in_threadpool(be.store.get_upload, tenant_id, upload_id)
    if row is None:
        raise Problem("not_found", f"no upload {upload_id}")
    return upload_body(row)
