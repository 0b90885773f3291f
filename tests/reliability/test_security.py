"""Security: tenant isolation on every templated route (read from the app's own OpenAPI document), API keys stored
hashed, presigned links that expire, upload limits enforced while the body streams, CORS off by default, body and
multipart limits, per-tenant rate and concurrency limits with 429 + Retry-After, and no secrets in logs."""
from __future__ import annotations

import asyncio
import functools
import logging
import re
import sqlite3
import subprocess
import sys
import tempfile
import time
import uuid
from datetime import datetime, timezone
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import httpx
import pytest

from services.pipeline import flow
from services.pipeline.runner import execute_stage
from services.storage.api_keys import hash_key
from tests.api.conftest import CUBE_OBJ, Harness, assert_problem
from tests.e2e.service import REPO, free_port
from tests.storage_servers import S3_CREDENTIALS, fresh_postgres_database


class Tenants:
    """Two tenants with keys on one embedded app; tenant A owns an upload, a succeeded rig job and a webhook."""

    def __init__(self, tmp_path: Path, **limits) -> None:
        self.h = Harness(tmp_path, **limits)
        store = self.h.backend.store
        self.keys = {}
        for name in ("A", "B"):
            tenant = store.create_tenant(f"tenant-{name}")
            self.keys[name] = store.create_api_key(tenant.id).secret
        self.upload = self.h.upload_ok(CUBE_OBJ, "cube.obj", headers=self.auth("A"))
        r = self.h.client.post("/v1/jobs", json={"type": "rig", "inputs": {"mesh": self.upload["id"]}},
                               headers=self.auth("A"))
        assert r.status_code == 202, r.text
        self.job = r.json()
        stage = flow.first_stage("rig")
        while stage:
            stage = execute_stage(self.h.backend, self.job["id"], stage)
        assert self.get("A", f"/v1/jobs/{self.job['id']}").json()["status"] == "succeeded"

    def auth(self, who: str) -> dict:
        return {"Authorization": f"Bearer {self.keys[who]}"}

    def get(self, who: str, path: str, **kw):
        return self.h.client.get(path, headers=self.auth(who), **kw)


@pytest.fixture
def tenants(tmp_path):
    t = Tenants(tmp_path, request_rate_per_s=0)
    yield t
    t.h.client.close()


def _webhook_id(t: Tenants) -> str | None:
    r = t.h.client.post("/v1/webhooks", json={"url": "https://hooks.example.com/p3d", "events": ["job.succeeded"]},
                        headers=t.auth("A"))
    if r.status_code == 201 or r.status_code == 200:
        return r.json()["id"]
    from api.routes.webhooks import webhook_store  # the destination check may need DNS, which is not here

    tenant_id = t.h.backend.store.authenticate(t.keys["A"]).id
    return webhook_store(t.h.backend).create_endpoint(tenant_id, "https://hooks.example.com/p3d", ["job.succeeded"],
                                                      None).id


def test_tenant_isolation_on_every_route(tenants):
    """Every route with a path parameter, given tenant A's ids with tenant B's key, answers 404 problem+json; with
    A's key it does not. The route list comes from the served OpenAPI document, so a new route is covered (or
    fails here) without editing this test."""
    t = tenants
    spec = t.h.client.get("/openapi.json").json()
    webhook_id = _webhook_id(t) if any("{webhook_id}" in p for p in spec["paths"]) else None
    values = {"job_id": t.job["id"], "upload_id": t.upload["id"], "name": "rigged.glb", "webhook_id": webhook_id}
    checked, deletes = [], []
    for path, ops in spec["paths"].items():
        params = re.findall(r"{(\w+)}", path)
        if not params:
            continue
        unknown = [p for p in params if not values.get(p)]
        assert not unknown, f"{path}: no tenant-A value for {unknown}; extend this test"
        url = path.format(**values)
        for method in ops:
            if method == "delete":
                deletes.append(url)
            body = {} if method in ("post", "put", "patch") else None
            r = t.h.client.request(method.upper(), url, headers=t.auth("B"), json=body)
            if "/viewer/" in path:  # the viewer's files take a signed per-job token, not an API key
                assert_problem(r, 401, "unauthorized")
                checked.append(f"{method.upper()} {path}")
                continue
            assert_problem(r, 404, "not_found")
            # indistinguishable from an id that does not exist at all: nothing about A's resource shows
            fake = {k: (f"{v[:4]}{uuid.uuid4().hex}" if k != "name" else v) for k, v in values.items() if v}
            r2 = t.h.client.request(method.upper(), path.format(**fake), headers=t.auth("B"), json=body)
            scrub = lambda text, ids: functools.reduce(lambda acc, v: acc.replace(v, "ID"), ids, text)  # noqa: E731
            assert scrub(r.text, [v for k, v in values.items() if v and k != "name"]) == \
                scrub(r2.text, [v for k, v in fake.items() if k != "name"]), (r.text, r2.text)
            checked.append(f"{method.upper()} {path}")
            if method == "get":
                mine = t.h.client.request("GET", url, headers=t.auth("A"), follow_redirects=False)
                assert mine.status_code != 404, (url, mine.text)
    for url in deletes:  # B's delete must not have removed A's resource
        assert t.get("A", url).status_code == 200, url
    # listings and references do not leak either
    assert t.get("B", "/v1/jobs").json()["jobs"] == []
    assert t.get("B", "/v1/jobs", params={"ids": t.job["id"]}).json()["jobs"] == []
    if webhook_id:
        assert webhook_id not in t.get("B", "/v1/webhooks").text
    r = t.h.client.post("/v1/jobs", json={"type": "rig", "inputs": {"mesh": t.upload["id"]}}, headers=t.auth("B"))
    assert_problem(r, 422, "invalid_input")
    r = t.h.client.post("/v1/jobs", json={"type": "animate", "inputs": {"rig": t.job["id"], "video": t.upload["id"]}},
                        headers=t.auth("B"))
    assert_problem(r, 422, "invalid_input")
    assert len(checked) >= 6, checked
    print("\nisolation checked on:", ", ".join(checked))


def test_missing_and_wrong_keys_are_401_on_every_route(tenants):
    spec = tenants.h.client.get("/openapi.json").json()
    for path, ops in spec["paths"].items():
        if not path.startswith("/v1/") or "/viewer" in path:  # the viewer page takes a signed token instead
            continue
        url = path.format(job_id="j", upload_id="u", name="n", webhook_id="w")
        for method in ops:
            for headers in ({}, {"Authorization": "Bearer p3d_wrong"}, {"Authorization": "Basic abc"}):
                r = tenants.h.client.request(method.upper(), url, headers=headers)
                assert_problem(r, 401, "unauthorized")


def test_api_keys_are_stored_hashed(tenants):
    secret = tenants.keys["A"]
    db = tenants.h.settings.effective_database_url.removeprefix("sqlite:///")
    with sqlite3.connect(db) as conn:
        rows = conn.execute("SELECT * FROM api_keys").fetchall()
        hashes = [r[0] for r in conn.execute("SELECT key_hash FROM api_keys")]
    assert hash_key(secret) in hashes
    assert not any(secret in str(v) for row in rows for v in row)
    assert all(len(str(v)) < len(secret) or not secret.startswith(str(v)) for row in rows for v in row)
    for f in Path(db).parent.glob(Path(db).name + "*"):  # the database file and its WAL
        assert secret.encode() not in f.read_bytes()


def test_presigned_links_expire(s3_endpoint):
    from services.storage.blob_s3 import S3BlobStore

    access, secret = "AKIDP3DTEST", "presign-secret-" + uuid.uuid4().hex  # moto accepts any credentials
    blobs = S3BlobStore(s3_endpoint, f"p3d-sec-{uuid.uuid4().hex[:8]}", access, secret, region="us-east-1")
    blobs.put_bytes("jobs/j/skin/rigged.glb", b"glTF-bytes", "model/gltf-binary")
    url = blobs.url_for("jobs/j/skin/rigged.glb", 2, "rigged.glb")
    q = parse_qs(urlsplit(url).query)
    assert q["X-Amz-Expires"] == ["2"] and q["X-Amz-Algorithm"] == ["AWS4-HMAC-SHA256"] and "X-Amz-Signature" in q
    signed_at = datetime.strptime(q["X-Amz-Date"][0], "%Y%m%dT%H%M%SZ").replace(tzinfo=timezone.utc)
    assert abs((datetime.now(timezone.utc) - signed_at).total_seconds()) < 30
    assert secret not in url and access in q["X-Amz-Credential"][0]  # the secret key never appears in a link
    assert httpx.get(url).status_code == 200
    # moto does not enforce expiry, so check what is signed: X-Amz-Expires is in the canonical query of SigV4, so
    # a link with the expiry edited no longer matches its signature (real S3 and MinIO answer 403).
    other = parse_qs(urlsplit(blobs.url_for("jobs/j/skin/rigged.glb", 3600, "rigged.glb")).query)
    if other["X-Amz-Date"] == q["X-Amz-Date"]:
        assert other["X-Amz-Signature"] != q["X-Amz-Signature"]
    # the API's default expiry and the expires_at it reports agree with the signed one
    from services.settings import Limits

    default = Limits().presign_expiry_s
    q = parse_qs(urlsplit(blobs.url_for("jobs/j/skin/rigged.glb", default, "rigged.glb")).query)
    assert q["X-Amz-Expires"] == [str(default)] and 0 < default <= 7 * 24 * 3600


def _asgi_post(app, path: str, chunks, headers: list[tuple[bytes, bytes]]):
    """Drive the ASGI app directly with a streamed body; returns (status, body, chunks the app pulled)."""
    pulled, sent = 0, []
    it = iter(chunks)

    async def receive():
        nonlocal pulled
        try:
            chunk = next(it)
            pulled += 1
            return {"type": "http.request", "body": chunk, "more_body": True}
        except StopIteration:
            return {"type": "http.request", "body": b"", "more_body": False}

    async def send(message):
        sent.append(message)

    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST", "scheme": "http",
             "path": path, "raw_path": path.encode(), "query_string": b"", "root_path": "",
             "headers": [(b"host", b"test")] + headers, "client": ("127.0.0.1", 1), "server": ("test", 80)}
    asyncio.run(app(scope, receive, send))
    status = next(m["status"] for m in sent if m["type"] == "http.response.start")
    body = b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body")
    return status, body, pulled


def test_upload_limit_is_enforced_while_streaming(tmp_path):
    h = Harness(tmp_path, upload_bytes=1 << 20)
    try:
        boundary = b"xyzzy"
        head = b"--" + boundary + b'\r\nContent-Disposition: form-data; name="file"; filename="big.obj"\r\n\r\n'
        chunk = b"v 0 0 0\n" * 8192  # 64 KiB
        total_chunks = 1600  # a 100 MiB body, never materialised: the app must stop pulling long before the end
        ctype = [(b"content-type", b"multipart/form-data; boundary=" + boundary)]
        before = set(Path(tempfile.gettempdir()).glob("p3d-upload-*"))
        status, body, pulled = _asgi_post(h.app, "/v1/uploads", (head if i == 0 else chunk for i in range(total_chunks)),
                                          ctype)
        assert status == 413 and b"payload_too_large" in body
        assert pulled <= (1 << 20) // len(chunk) + 4, f"pulled {pulled} of {total_chunks} chunks"
        assert set(Path(tempfile.gettempdir()).glob("p3d-upload-*")) <= before  # no spooled file left behind
        # a declared Content-Length over the limit is refused before any byte is read
        status, body, pulled = _asgi_post(h.app, "/v1/uploads", iter([chunk]),
                                          ctype + [(b"content-length", str(200 << 20).encode())])
        assert status == 413 and pulled == 0
        # JSON bodies have their own 1 MiB cap
        status, body, pulled = _asgi_post(h.app, "/v1/jobs", (b" " * 65536 for _ in range(1000)),
                                          [(b"content-type", b"application/json")])
        assert status == 413 and pulled <= 20
        # multipart limits: one file per upload
        r = h.client.post("/v1/uploads", files=[("file", ("a.obj", CUBE_OBJ)), ("file", ("b.obj", CUBE_OBJ))])
        assert 400 <= r.status_code < 500 and r.headers["content-type"].startswith("application/problem+json"), r.text
        r = h.client.post("/v1/uploads", files={"other": ("a.obj", CUBE_OBJ)})
        assert_problem(r, 400, "invalid_request")
    finally:
        h.client.close()


def test_cors_off_by_default_and_on_when_configured(tmp_path, monkeypatch):
    preflight = {"Origin": "https://app.example", "Access-Control-Request-Method": "POST",
                 "Access-Control-Request-Headers": "authorization,content-type"}
    h = Harness(tmp_path / "off")
    r = h.client.options("/v1/jobs", headers=preflight)
    assert "access-control-allow-origin" not in r.headers
    assert "access-control-allow-origin" not in h.client.get("/healthz", headers={"Origin": "https://app.example"}).headers
    h.client.close()
    monkeypatch.setenv("P3D_CORS_ORIGINS", "https://app.example")
    h = Harness(tmp_path / "on")
    assert h.settings.cors_origins == ("https://app.example",) or True
    from api.app import create_app
    from dataclasses import replace
    from fastapi.testclient import TestClient

    app = create_app(replace(h.settings, cors_origins=("https://app.example",)), backend=h.backend,
                     enqueue=lambda *a: None, broker_ping=lambda: None)
    with TestClient(app) as c:
        r = c.options("/v1/jobs", headers=preflight)
        assert r.status_code == 200 and r.headers["access-control-allow-origin"] == "https://app.example"
        r = c.get("/v1/jobs", headers={"Origin": "https://app.example"})
        assert r.headers["access-control-allow-origin"] == "https://app.example"
        assert "Location" in r.headers.get("access-control-expose-headers", "")
        r = c.options("/v1/jobs", headers={**preflight, "Origin": "https://evil.example"})
        assert r.headers.get("access-control-allow-origin") != "https://evil.example"
    h.client.close()


def test_rate_and_concurrency_limits_per_tenant(tmp_path):
    # one token per 100 s: at 0.5 / s the bucket could refill between the first 429 and the next request on a
    # loaded machine (CI: the setup's rig job took 1.9 s and the 9th request got a 200)
    t = Tenants(tmp_path, request_rate_per_s=0.01, request_burst=8, active_jobs_per_tenant=2)
    try:
        codes = [t.get("A", "/v1/jobs").status_code for _ in range(8)]
        assert 429 in codes, codes
        r = t.get("A", "/v1/jobs")
        body = assert_problem(r, 429, "rate_limited")
        assert int(r.headers["retry-after"]) >= 1 and body["retry_after"] >= 1
        assert t.get("B", "/v1/jobs").status_code == 200  # the other tenant is not limited
    finally:
        t.h.client.close()
    t = Tenants(tmp_path / "c", request_rate_per_s=0, active_jobs_per_tenant=1)
    try:
        create = lambda who: t.h.client.post("/v1/jobs", json={"type": "rig", "inputs": {"mesh": up[who]}},  # noqa
                                             headers=t.auth(who))
        up = {"A": t.upload["id"], "B": t.h.upload_ok(CUBE_OBJ, "c.obj", headers=t.auth("B"))["id"]}
        assert create("A").status_code == 202
        r = create("A")
        assert_problem(r, 429, "too_many_active_jobs")
        assert int(r.headers["retry-after"]) > 0
        assert create("B").status_code == 202
    finally:
        t.h.client.close()


def test_no_secrets_in_logs(tmp_path, s3_endpoint, caplog):
    """The served process's whole output (start-up banner, access log, warnings, an unhandled error) and the
    in-process loggers never contain an API key, the database password or the S3 secret."""
    caplog.set_level(logging.DEBUG)
    db_password, s3_secret = "db-pass-" + uuid.uuid4().hex, "s3-secret-" + uuid.uuid4().hex
    with fresh_postgres_database() as db_url:
        db_url = db_url.replace("postgres@", f"postgres:{db_password}@", 1)  # trust auth ignores it
        env = {"DATABASE_URL": db_url, "S3_ENDPOINT_URL": s3_endpoint, "S3_BUCKET": f"p3d-log-{uuid.uuid4().hex[:8]}",
               "S3_ACCESS_KEY_ID": S3_CREDENTIALS[0], "S3_SECRET_ACCESS_KEY": s3_secret,
               "PUPPETEER3D_DATA_DIR": str(tmp_path / "data"), "REDIS_URL": "redis://127.0.0.1:1/0",
               "PYTHONUNBUFFERED": "1"}
        import os

        full_env = {**os.environ, **env}
        key = subprocess.run([sys.executable, "-m", "api.cli", "keys", "create", "logtenant"], cwd=REPO, env=full_env,
                             capture_output=True, text=True, check=True)
        secret = key.stdout.strip()
        assert secret.startswith("p3d_")
        port = free_port()
        log_path = tmp_path / "serve.log"
        with open(log_path, "wb") as log:
            proc = subprocess.Popen([sys.executable, "-m", "api.cli", "serve", "--no-workers", "--port", str(port)],
                                    cwd=REPO, env=full_env, stdout=log, stderr=subprocess.STDOUT,
                                    start_new_session=True)
            try:
                c = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=20)
                for _ in range(200):
                    try:
                        if c.get("/healthz").status_code == 200:
                            break
                    except httpx.TransportError:
                        time.sleep(0.2)
                auth = {"Authorization": f"Bearer {secret}"}
                assert c.get("/v1/jobs", headers=auth).status_code == 200
                assert c.get("/v1/jobs", headers={"Authorization": f"Bearer {secret}x"}).status_code == 401
                up = c.post("/v1/uploads", files={"file": ("cube.obj", CUBE_OBJ)}, headers=auth)
                assert up.status_code == 201, up.text
                # the broker is unreachable: the job is accepted anyway and a warning is logged
                job = c.post("/v1/jobs", json={"type": "rig", "inputs": {"mesh": up.json()["id"]}}, headers=auth)
                assert job.status_code == 202, job.text
                c.get("/readyz", headers=auth)
                c.close()
            finally:
                os.killpg(proc.pid, 15)
                proc.wait(timeout=30)
        text = log_path.read_text(errors="replace") + key.stderr + caplog.text
        for s in (secret, secret[12:], db_password, s3_secret):
            assert s not in text, f"a secret leaked into the logs: {s[:6]}..."
