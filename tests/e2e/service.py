"""Start the real service as child processes (API server + Celery workers) for end-to-end tests."""
from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

from api.process_groups import stop_groups

REPO = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Service:
    """``puppeteer3d serve`` (API + one worker per queue + sweeper) with the given environment."""

    def __init__(self, env: dict[str, str], log_dir: Path, workers: bool = True, api_processes: int = 1) -> None:
        self.port = free_port()
        self.env = {**os.environ, **env, "PYTHONUNBUFFERED": "1"}
        self.log = open(log_dir / f"serve-{self.port}.log", "wb")
        args = [sys.executable, "-m", "api.cli", "serve", "--port", str(self.port),
                "--api-processes", str(api_processes)] + ([] if workers else ["--no-workers"])
        self.proc = subprocess.Popen(args, cwd=REPO, env=self.env, stdout=self.log, stderr=subprocess.STDOUT,
                                     start_new_session=True)
        self.url = f"http://127.0.0.1:{self.port}"
        self.client = httpx.Client(base_url=self.url, timeout=60)

    def wait_ready(self, timeout_s: float = 120) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, f"server exited; log: {self.log.name}"
            try:
                if self.client.get("/readyz").status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.3)
        raise TimeoutError(f"service not ready; log: {self.log.name}")

    def poll(self, job_id: str, timeout_s: float = 300, headers=None) -> dict:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            job = self.client.get(f"/v1/jobs/{job_id}", headers=headers or {}).json()
            if job["status"] in ("succeeded", "failed", "cancelled"):
                return job
            time.sleep(0.5)
        raise TimeoutError(f"job {job_id} still {job['status']} after {timeout_s} s; log: {self.log.name}")

    def stop(self) -> None:
        self.client.close()
        stop_groups([self.proc], grace_s=40)
        self.log.close()
