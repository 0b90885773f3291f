"""Retention: the periodic sweep deletes expired jobs with their blobs and expired uploads with theirs, honours
expires_at (nothing goes early, active jobs never), and runs on its own as a periodic task."""
from __future__ import annotations

import threading
import time
from datetime import datetime, timedelta, timezone

import pytest

from services.pipeline.backend import Backend
from services.settings import Settings
from services.storage.blob_local import LocalBlobStore
from services.storage.jobstore import JobStore
from tests.storage_servers import database_url, postgres_url  # noqa: F401  (fixtures)
from workers.sweeper import run_forever, sweep_once


def _finished_job(store: JobStore, blobs, tenant: str, expires: datetime):
    job = store.create_job(tenant, "rig", {"mesh": "upl_x"}, {}, expires_at=expires)
    store.start_stage(job.id, "skeleton")
    blobs.put_bytes(f"jobs/{job.id}/skeleton/skeleton.txt", b"joints")
    store.add_output(job.id, {"name": "skeleton.txt", "kind": "skeleton", "media_type": "text/plain",
                              "blob_key": f"jobs/{job.id}/skeleton/skeleton.txt", "bytes": 6, "sha256": "0" * 64})
    store.fail(job.id, "mesh_invalid", "test")
    return store.get_job_by_id(job.id)


def test_sweep_deletes_only_what_expired(database_url, tmp_path):  # noqa: F811
    store, blobs = JobStore(database_url), LocalBlobStore(tmp_path / "blobs")
    try:
        backend = Backend(Settings(data_dir=tmp_path), store, blobs)
        tenant = store.create_tenant("t").id
        now = datetime.now(timezone.utc)
        old = _finished_job(store, blobs, tenant, now + timedelta(seconds=60))
        active = store.create_job(tenant, "rig", {}, {}, expires_at=now + timedelta(seconds=60))
        blobs.put_bytes(f"uploads/{tenant}/upl_1", b"mesh")
        upload = store.create_upload(tenant, id="upl_1", blob_key=f"uploads/{tenant}/upl_1", filename="m.obj",
                                     kind="mesh", format="obj", media_type="model/obj", bytes=4, sha256="0" * 64,
                                     expires_at=now + timedelta(seconds=60))
        assert old.expires_at >= now + timedelta(seconds=59)
        # before expires_at nothing goes
        assert sweep_once(backend, lambda *a: None, now=now + timedelta(seconds=30))["deleted"] == 0
        assert store.get_job_by_id(old.id) and blobs.exists(f"jobs/{old.id}/skeleton/skeleton.txt")
        # after it the finished job, its blobs and the upload go; the active job stays whatever its expires_at
        later = max(old.expires_at, upload.expires_at) + timedelta(seconds=1)
        result = sweep_once(backend, lambda *a: None, now=later)
        assert result["deleted"] == 2
        assert store.get_job_by_id(old.id) is None and not blobs.exists(f"jobs/{old.id}/skeleton/skeleton.txt")
        assert store.get_upload(tenant, "upl_1") is None and not blobs.exists(f"uploads/{tenant}/upl_1")
        assert store.get_job_by_id(active.id) is not None
    finally:
        store.close()


@pytest.mark.timeout(60)
def test_the_sweep_runs_periodically(tmp_path):
    url = f"sqlite:///{tmp_path / 'jobs.db'}"
    from services.storage.migrate import upgrade

    upgrade(url)
    store, blobs = JobStore(url), LocalBlobStore(tmp_path / "blobs")
    stop = threading.Event()
    try:
        backend = Backend(Settings(data_dir=tmp_path), store, blobs)
        tenant = store.create_tenant("t").id
        job = store.create_job(tenant, "rig", {}, {}, expires_at=datetime.now(timezone.utc) + timedelta(seconds=1))
        store.request_cancel(tenant, job.id)  # queued -> cancelled at once; retention ~1 s more from now
        blobs.put_bytes(f"jobs/{job.id}/skin/rigged.glb", b"glTF")
        threading.Thread(target=run_forever, args=(backend, lambda *a: None, stop, 0.2), daemon=True).start()
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and store.get_job_by_id(job.id) is not None:
            time.sleep(0.2)
        assert store.get_job_by_id(job.id) is None and not blobs.exists(f"jobs/{job.id}/skin/rigged.glb")
    finally:
        stop.set()
        store.close()
