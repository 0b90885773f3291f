"""`puppeteer3d demo`: start the service (API + queue + workers), rig the bundled example and animate it from its
video through the HTTP API (a `pipeline` job), download and validate the outputs, and print where they are."""
from __future__ import annotations

import hashlib
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

from api.process_groups import stop_groups

REPO = Path(__file__).resolve().parent.parent
EXAMPLE_MESH = REPO / "examples" / "fish" / "fish.glb"
EXAMPLE_VIDEO = REPO / "examples" / "fish" / "input.mp4"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_ready(client: httpx.Client, proc: subprocess.Popen, timeout_s: float = 180) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the server exited with code {proc.returncode}")
        try:
            if client.get("/readyz").status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.5)
    raise TimeoutError("the server did not become ready")


def poll(client: httpx.Client, job_id: str, timeout_s: float = 600) -> dict:
    deadline, last = time.monotonic() + timeout_s, None
    while time.monotonic() < deadline:
        r = client.get(f"/v1/jobs/{job_id}")
        r.raise_for_status()
        job = r.json()
        line = f"  {job['status']:<9} stage={job['stage'] or '-':<9} progress={job['progress']:3d}%"
        if line != last:
            print(line, flush=True)
            last = line
        if job["status"] in ("succeeded", "failed", "cancelled"):
            return job
        time.sleep(float(r.headers.get("Retry-After", 1)) / 2)
    raise TimeoutError(f"job {job_id} did not finish in {timeout_s} s")


def download_outputs(client: httpx.Client, job: dict, out_dir: Path) -> list[Path]:
    paths = []
    for o in job["outputs"]:
        data = client.get(o["url"], follow_redirects=True).raise_for_status().content
        if hashlib.sha256(data).hexdigest() != o["sha256"]:
            raise RuntimeError(f"{o['name']}: checksum mismatch")
        path = out_dir / o["name"]
        path.write_bytes(data)
        paths.append(path)
    return paths


def run_demo(out_dir: Path) -> int:
    out_dir = out_dir.resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    port = _free_port()
    env = {**os.environ, "PUPPETEER3D_DATA_DIR": str(out_dir / "service-data")}
    print(f"starting the service on http://127.0.0.1:{port} (data in {env['PUPPETEER3D_DATA_DIR']})", flush=True)
    proc = subprocess.Popen([sys.executable, "-m", "api.cli", "serve", "--port", str(port)], cwd=REPO, env=env,
                            start_new_session=True)
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60) as client:
            wait_ready(client, proc)
            uploads = {}
            for name, path in (("mesh", EXAMPLE_MESH), ("video", EXAMPLE_VIDEO)):
                with open(path, "rb") as f:
                    uploads[name] = client.post("/v1/uploads", files={"file": (path.name, f)}).raise_for_status().json()
                print(f"uploaded {path.name}: {uploads[name]['id']} ({uploads[name]['kind']})")
            # pipeline = rig (skeleton, skin) then animate from the video; the key makes a retried POST safe. It is
            # per upload: a rerun of the demo uploads again, and the same key with new inputs would be refused (422)
            key = f"demo-{uploads['mesh']['id']}-{uploads['video']['id']}"
            job = client.post("/v1/jobs", json={"type": "pipeline", "inputs": {k: u["id"] for k, u in uploads.items()}},
                              headers={"Idempotency-Key": key}).raise_for_status().json()
            print(f"pipeline job {job['id']} accepted")
            job = poll(client, job["id"])
            if job["status"] != "succeeded":
                print(f"the job {job['status']}: {job['error']}", file=sys.stderr)
                return 1
            paths = download_outputs(client, job, out_dir)
        from services.assets.gltf_validator import validate_glb

        for p in paths:
            if p.suffix == ".glb":
                issues = validate_glb(p)["issues"]
                print(f"glTF-Validator on {p.name}: {issues['numErrors']} errors, {issues['numWarnings']} warnings")
        print("outputs:")
        for p in paths:
            print(f"  {p}")
        return 0
    finally:
        stop_groups([proc], grace_s=60)  # serve stops its workers within its own grace period
