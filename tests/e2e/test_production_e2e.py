"""End to end in the production configuration on real servers: Celery on the machine's Redis, the job store on
its PostgreSQL, blobs on an S3 server (moto on loopback; compose uses MinIO), API keys required."""
import hashlib
import subprocess
import sys
import uuid

import httpx
import pytest
import redis

from services.assets.gltf_validator import validate_glb
from tests.e2e.service import REPO, Service
from tests.storage_servers import S3_CREDENTIALS, fresh_postgres_database

REDIS_URL = "redis://127.0.0.1:6379/13"  # a database of its own, flushed by the test


@pytest.fixture
def production_env(s3_endpoint, tmp_path):
    r = redis.Redis.from_url(REDIS_URL)
    try:
        r.ping()
    except redis.ConnectionError as exc:
        pytest.skip(f"Redis not reachable: {exc}")
    r.flushdb()
    with fresh_postgres_database() as db_url:
        yield {"REDIS_URL": REDIS_URL, "DATABASE_URL": db_url, "S3_ENDPOINT_URL": s3_endpoint,
               "S3_BUCKET": f"p3d-e2e-{uuid.uuid4().hex[:8]}", "S3_ACCESS_KEY_ID": S3_CREDENTIALS[0],
               "S3_SECRET_ACCESS_KEY": S3_CREDENTIALS[1], "PUPPETEER3D_DATA_DIR": str(tmp_path / "data")}
    r.flushdb()


def test_rig_job_on_redis_postgres_and_s3(production_env, tmp_path):
    key = subprocess.run([sys.executable, "-m", "api.cli", "keys", "create", "studio"], cwd=REPO, check=True,
                         capture_output=True, text=True, env={**__import__("os").environ, **production_env}).stdout.strip()
    service = Service(production_env, tmp_path)
    try:
        service.wait_ready()
        auth = {"Authorization": f"Bearer {key}"}
        assert service.client.get("/v1/jobs").status_code == 401
        mesh = (REPO / "examples" / "fish" / "fish.glb").read_bytes()
        up = service.client.post("/v1/uploads", files={"file": ("fish.glb", mesh)}, headers=auth)
        assert up.status_code == 201, up.text
        job = service.client.post("/v1/jobs", json={"type": "rig", "inputs": {"mesh": up.json()["id"]}},
                                  headers={**auth, "Idempotency-Key": "e2e-1"})
        assert job.status_code == 202, job.text
        done = service.poll(job.json()["id"], headers=auth)
        assert done["status"] == "succeeded", done["error"]
        glb = next(o for o in done["outputs"] if o["name"] == "rigged.glb")
        assert glb["url"].startswith(production_env["S3_ENDPOINT_URL"]) and glb["expires_at"]
        data = httpx.get(glb["url"]).raise_for_status().content  # presigned: no API key needed
        assert hashlib.sha256(data).hexdigest() == glb["sha256"]
        assert validate_glb(data)["issues"]["numErrors"] == 0
        redirect = service.client.get(f"/v1/jobs/{done['id']}/outputs/rigged.glb", headers=auth)
        assert redirect.status_code == 307 and redirect.headers["location"].startswith(production_env["S3_ENDPOINT_URL"])
        ready = service.client.get("/readyz").json()
        assert ready["checks"] == {"database": "ok", "blob_store": "ok", "broker": "ok"}
    finally:
        service.stop()
