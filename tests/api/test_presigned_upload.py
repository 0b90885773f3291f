"""Direct-to-S3 uploads: presigned POST with a size cap, then :complete checks the object like a direct upload."""
import hashlib

import httpx
import pytest
from fastapi.testclient import TestClient

from api.app import create_app
from services.pipeline.backend import open_backend
from services.settings import Limits, Settings
from tests.api.conftest import CUBE_OBJ, FISH_GLB, assert_problem
from tests.storage_servers import S3_CREDENTIALS, s3_endpoint  # noqa: F401


@pytest.fixture
def s3_client(s3_endpoint, tmp_path):  # noqa: F811
    def make(**limits):
        settings = Settings(data_dir=tmp_path / "data", database_url=None, redis_url=None, s3_endpoint_url=s3_endpoint,
                            s3_bucket=f"p3d-presign-{tmp_path.name[-8:].lower().replace('_', '-')}",
                            s3_access_key=S3_CREDENTIALS[0], s3_secret_key=S3_CREDENTIALS[1], limits=Limits(**limits))
        backend = open_backend(settings)
        return TestClient(create_app(settings, backend=backend, enqueue=lambda *_: None, broker_ping=lambda: None)), backend

    return make


def post_form(presigned: dict, data: bytes, name: str = "file.bin") -> httpx.Response:
    return httpx.post(presigned["url"], data=presigned["fields"], files={"file": (name, data)})


def test_presigned_upload_then_complete(s3_client):
    client, _ = s3_client()
    data = FISH_GLB.read_bytes()
    presigned = client.post("/v1/uploads/presign", json={"filename": "fish.glb"}).json()
    assert presigned["max_bytes"] > len(data) and presigned["fields"]["key"].endswith(presigned["id"])
    assert post_form(presigned, data).status_code in (200, 201, 204)
    done = client.post(presigned["complete_url"])
    assert done.status_code == 201, done.text
    body = done.json()
    assert body["id"] == presigned["id"] and body["kind"] == "mesh" and body["filename"] == "fish.glb"
    assert body["sha256"] == hashlib.sha256(data).hexdigest() and body["bytes"] == len(data)
    again = client.post(presigned["complete_url"])  # completing twice is harmless
    assert again.status_code == 200 and again.json()["id"] == body["id"]
    job = client.post("/v1/jobs", json={"type": "rig", "inputs": {"mesh": body["id"]}})
    assert job.status_code == 202


def test_complete_rejects_bad_or_missing_objects_and_deletes_them(s3_client):
    client, backend = s3_client(upload_bytes=100_000)
    assert_problem(client.post(f"/v1/uploads/upl_{'0' * 32}:complete"), 404, "not_found")
    assert_problem(client.post("/v1/uploads/upl_not-hex:complete"), 422, "validation_error")
    bad = client.post("/v1/uploads/presign", json={}).json()
    post_form(bad, b"this is not a mesh at all" * 10)
    assert_problem(client.post(bad["complete_url"]), 415, "unsupported_media_type")
    assert not backend.blobs.exists(bad["fields"]["key"])
    # moto does not enforce content-length-range (AWS and MinIO do); :complete enforces the limit itself
    big = client.post("/v1/uploads/presign", json={}).json()
    post_form(big, FISH_GLB.read_bytes())
    assert_problem(client.post(big["complete_url"]), 413, "payload_too_large")
    assert not backend.blobs.exists(big["fields"]["key"])


def test_presign_with_local_blobs_is_refused(harness):
    assert_problem(harness.client.post("/v1/uploads/presign", json={}), 422, "presign_unsupported")


def test_another_tenant_cannot_complete_my_upload(s3_client):
    client, backend = s3_client()
    store = backend.store
    for t in ("a", "b"):
        store.ensure_tenant(t)
    A = {"Authorization": f"Bearer {store.create_api_key('a').secret}"}
    B = {"Authorization": f"Bearer {store.create_api_key('b').secret}"}
    presigned = client.post("/v1/uploads/presign", json={}, headers=A).json()
    post_form(presigned, CUBE_OBJ)
    assert_problem(client.post(presigned["complete_url"], headers=B), 404, "not_found")
    assert client.post(presigned["complete_url"], headers=A).status_code == 201
