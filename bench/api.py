"""Submit + poll latency of the API on loopback (embedded stores, no workers: it measures the HTTP layer, the job
store and the blob store, not the stages). Prints median and p99 per operation.

    .venv/bin/python bench/api.py [--jobs 200]
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path


sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.e2e.service import REPO, Service  # noqa: E402


def pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(q * (len(ordered) - 1))))]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--jobs", type=int, default=200)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        env = {"PUPPETEER3D_DATA_DIR": os.path.join(tmp, "data"), "P3D_RATE_PER_S": "0",
               "P3D_MAX_ACTIVE_JOBS": str(args.jobs + 1)}
        service = Service(env, Path(tmp), workers=False)
        try:
            service.wait_ready()
            c = service.client
            mesh = (REPO / "examples" / "fish" / "fish.glb").read_bytes()
            t0 = time.perf_counter()
            upload = c.post("/v1/uploads", files={"file": ("fish.glb", mesh)}).raise_for_status().json()
            upload_s = time.perf_counter() - t0
            submit, poll, poll304, ids = [], [], [], []
            for _ in range(args.jobs):
                t = time.perf_counter()
                r = c.post("/v1/jobs", json={"type": "rig", "inputs": {"mesh": upload["id"]}}).raise_for_status()
                submit.append(time.perf_counter() - t)
                ids.append(r.json()["id"])
            for job_id in ids:
                t = time.perf_counter()
                r = c.get(f"/v1/jobs/{job_id}").raise_for_status()
                poll.append(time.perf_counter() - t)
                t = time.perf_counter()
                r2 = c.get(f"/v1/jobs/{job_id}", headers={"If-None-Match": r.headers["etag"]})
                assert r2.status_code == 304
                poll304.append(time.perf_counter() - t)
        finally:
            service.stop()
    print(f"upload of fish.glb ({len(mesh) / 1e6:.1f} MB, parsed and stored): {upload_s * 1000:.1f} ms")
    for name, xs in (("submit POST /v1/jobs", submit), ("poll GET /v1/jobs/{id}", poll),
                     ("poll with If-None-Match (304)", poll304)):
        print(f"{name:32s} n={len(xs)}  median {statistics.median(xs) * 1000:6.2f} ms   p99 {pct(xs, 0.99) * 1000:6.2f} ms")


if __name__ == "__main__":
    main()
