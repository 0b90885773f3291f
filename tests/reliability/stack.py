"""The production stack on loopback for fault tests: a Redis server of the test's own (so it can be killed and
restarted), a fresh PostgreSQL database reached through a FlakyProxy, blobs in a local folder or on moto S3 behind
another FlakyProxy, ``puppeteer3d serve --no-workers`` (API + sweeper) and workers started with the fault hooks."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import pytest
import redis as redis_lib
from sqlalchemy.engine import make_url

from api.process_groups import stop_groups
from tests.e2e.service import REPO, free_port
from tests.reliability.netfault import FlakyProxy
from tests.storage_servers import S3_CREDENTIALS

FISH = REPO / "examples" / "fish" / "fish.glb"
TERMINAL = ("succeeded", "failed", "cancelled")
# Fast sweeps for tests: a job without a sign of life for STALE_S is re-enqueued; workers beat every second.
FAST_SWEEP = {"P3D_SWEEP_INTERVAL_S": "1", "P3D_STALE_S": "6", "P3D_HEARTBEAT_S": "1"}


class RedisServer:
    """``redis-server`` on a free loopback port, no persistence: a restart loses every message (the worst case)."""

    def __init__(self, workdir: Path) -> None:
        if shutil.which("redis-server") is None:
            pytest.skip("redis-server is not installed")
        self.port, self.workdir, self.proc = free_port(), workdir, None
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.start()

    def start(self) -> None:
        self.proc = subprocess.Popen(["redis-server", "--port", str(self.port), "--bind", "127.0.0.1", "--save", "",
                                      "--appendonly", "no", "--dir", str(self.workdir)],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        client = redis_lib.Redis(port=self.port, socket_connect_timeout=1)
        for _ in range(100):
            try:
                client.ping()
                return
            except redis_lib.ConnectionError:
                time.sleep(0.05)
        raise RuntimeError("redis-server did not start")

    def kill(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait()

    def stop(self) -> None:
        self.kill()


class Stack:
    def __init__(self, tmp: Path, db_url: str, *, s3_endpoint: str | None = None, extra_env: dict | None = None):
        self.tmp = tmp
        self.fault_dir = tmp / "faults"
        self.fault_dir.mkdir()
        self.redis = RedisServer(tmp)
        url = make_url(db_url)
        self.db_proxy = FlakyProxy(url.host or "127.0.0.1", url.port or 5432)
        self.db_url = url.set(host="127.0.0.1", port=self.db_proxy.port).render_as_string(hide_password=False)
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1", "REDIS_URL": self.redis.url, "DATABASE_URL": self.db_url,
                    "PUPPETEER3D_DATA_DIR": str(tmp / "data"), "P3D_FAULT_DIR": str(self.fault_dir),
                    "P3D_RATE_PER_S": "1000", "P3D_RATE_BURST": "1000", "P3D_MAX_ACTIVE_JOBS": "100", **FAST_SWEEP}
        self.s3_proxy = None
        if s3_endpoint:
            target = urlsplit(s3_endpoint)
            self.s3_proxy = FlakyProxy(target.hostname, target.port)
            self.env.update({"S3_ENDPOINT_URL": f"http://127.0.0.1:{self.s3_proxy.port}",
                             "S3_BUCKET": f"p3d-rel-{uuid.uuid4().hex[:8]}", "S3_ACCESS_KEY_ID": S3_CREDENTIALS[0],
                             "S3_SECRET_ACCESS_KEY": S3_CREDENTIALS[1]})
        self.env.update(extra_env or {})
        self.port = free_port()
        self.api_log = open(tmp / "api.log", "wb")
        self.api = subprocess.Popen([sys.executable, "-m", "api.cli", "serve", "--no-workers", "--port", str(self.port)],
                                    cwd=REPO, env=self.env, stdout=self.api_log, stderr=subprocess.STDOUT,
                                    start_new_session=True)
        self.client = httpx.Client(base_url=f"http://127.0.0.1:{self.port}", timeout=30)
        self.workers: dict[str, subprocess.Popen] = {}
        self._wait_api()

    def _wait_api(self, timeout_s: float = 90) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            assert self.api.poll() is None, (self.tmp / "api.log").read_text()[-3000:]
            try:
                if self.client.get("/healthz").status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.2)
        raise TimeoutError("API did not start")

    def start_worker(self, queue: str, **env) -> subprocess.Popen:
        log = open(self.tmp / f"worker-{queue}-{len(self.workers)}.log", "ab")
        proc = subprocess.Popen([sys.executable, "-m", "tests.reliability.fault_worker", "--queue", queue,
                                 "--loglevel", "WARNING"], cwd=REPO, env={**self.env, **env}, stdout=log,
                                stderr=subprocess.STDOUT, start_new_session=True)
        self.workers[queue] = proc
        return proc

    def stop_worker(self, queue: str, sig=signal.SIGTERM) -> None:
        proc = self.workers.pop(queue, None)
        if proc:
            stop_groups([proc], grace_s=20, sig=sig)

    def upload_fish(self) -> str:
        r = self.client.post("/v1/uploads", files={"file": ("fish.glb", FISH.read_bytes())})
        assert r.status_code == 201, r.text
        return r.json()["id"]

    def submit_rig(self, upload_id: str) -> str:
        r = self.client.post("/v1/jobs", json={"type": "rig", "inputs": {"mesh": upload_id}})
        assert r.status_code == 202, r.text
        return r.json()["id"]

    def wait_all(self, ids: list[str], timeout_s: float) -> dict[str, dict]:
        deadline, done = time.monotonic() + timeout_s, {}
        while time.monotonic() < deadline and len(done) < len(ids):
            for i in ids:
                if i in done:
                    continue
                try:
                    r = self.client.get(f"/v1/jobs/{i}")
                except httpx.TransportError:
                    continue
                if r.status_code == 200 and r.json()["status"] in TERMINAL:
                    done[i] = r.json()
            time.sleep(0.5)
        missing = [i for i in ids if i not in done]
        assert not missing, f"not finished after {timeout_s} s: {[self.client.get(f'/v1/jobs/{i}').json() for i in missing]}"
        return done

    def events(self) -> list[dict]:
        path = self.fault_dir / "events.jsonl"
        return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []

    def completions(self) -> dict[tuple[str, str], int]:
        """(job, stage) -> how many times complete_stage accepted it (must be exactly 1)."""
        counts: dict[tuple[str, str], int] = {}
        for e in self.events():
            if e["event"] == "complete" and e["ok"]:
                counts[(e["job"], e["stage"])] = counts.get((e["job"], e["stage"]), 0) + 1
        return counts

    def close(self) -> None:
        for q in list(self.workers):
            self.stop_worker(q)
        self.client.close()
        stop_groups([self.api], grace_s=20)
        self.api_log.close()
        self.redis.stop()
        self.db_proxy.close()
        if self.s3_proxy:
            self.s3_proxy.close()
