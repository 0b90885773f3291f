"""Load on loopback: concurrent submit and poll clients against a real ``puppeteer3d serve`` process, open loop at a
fixed request rate (a request is sent on schedule whether or not earlier ones have answered, so a slow server shows
up as latency rather than as a lower offered rate). Bounded in count and time. Prints throughput, median and p99 per
operation, and errors (transport errors, timeouts and any status other than 202 for submit, 200/304 for poll).

    .venv/bin/python bench/load.py [--rate 200] [--seconds 15] [--production] [--api-processes 2]

Embedded by default (SQLite, local blobs, filesystem broker); ``--production`` uses the machine's Redis (database
14, flushed), a fresh PostgreSQL database and local blobs. No workers run: jobs stay queued, so this measures the
API, the job store and the broker publish, not the stages. Targets (issue 8): p99 <= 50 ms at 200 requests/s, 0
errors.
"""
from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import random
import sys
import tempfile
import time
from pathlib import Path

import httptools
import httpx
import uvloop

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from api.process_groups import group_members  # noqa: E402
from bench.http1 import Client  # noqa: E402
from tests.e2e.service import Service  # noqa: E402

CUBE_OBJ = (b"v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\nv 1 0 1\nv 1 1 1\nv 0 1 1\n"
            b"f 1 3 2\nf 1 4 3\nf 5 6 7\nf 5 7 8\nf 1 2 6\nf 1 6 5\nf 2 3 7\nf 2 7 6\nf 3 4 8\nf 3 8 7\nf 4 1 5\nf 4 5 8\n")


def cpu_seconds(pgid: int) -> float:
    """User + system CPU of the live processes of a process group (Linux /proc), to report the server's cost per
    request apart from contention: on a shared 2-core machine the wall-clock figures depend on whatever else runs."""
    total = 0.0
    for pid in group_members(pgid):
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return total


def pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(q * (len(ordered) - 1))))] if ordered else float("nan")


async def drive(url: str, rate: float, seconds: float, submit_share: float, timeout_s: float,
                warmup_s: float = 0.0) -> dict:
    """Offer ``rate`` requests/s for ``warmup_s`` (not recorded: connection pools fill, caches load), then for
    ``seconds`` (recorded)."""
    # the upload (multipart) goes through httpx; the measured requests through the lean client
    async with httpx.AsyncClient(base_url=url, timeout=timeout_s) as setup:
        up = await setup.post("/v1/uploads", files={"file": ("cube.obj", CUBE_OBJ)})
        up.raise_for_status()
    upload_id = up.json()["id"]
    host, port = url.removeprefix("http://").split(":")
    client = Client(host, int(port), max_connections=64, timeout_s=timeout_s)
    submit_body = json.dumps({"type": "rig", "inputs": {"mesh": upload_id}}).encode()
    first = await client.request("POST", "/v1/jobs", submit_body)
    if first.status_code != 202:
        raise RuntimeError(f"first submission answered {first.status_code}: {bytes(first.body)[:300]!r}")
    job_ids = [first.json()["id"]]
    lat: dict[str, list[float]] = {"submit": [], "poll": []}
    errors: dict[str, int] = {}
    rng = random.Random(0)

    async def one(kind: str, record: bool) -> None:
        t = time.perf_counter()
        try:
            if kind == "submit":
                r = await client.request("POST", "/v1/jobs", submit_body)
                ok = r.status_code == 202
                if ok:
                    job_ids.append(r.json()["id"])
            else:
                r = await client.request("GET", f"/v1/jobs/{rng.choice(job_ids)}")
                ok = r.status_code in (200, 304)
            status = str(r.status_code)
        except (OSError, asyncio.TimeoutError, httptools.HttpParserError) as exc:
            ok, status = False, type(exc).__name__
        if record:
            lat[kind].append((time.perf_counter() - t) * 1000)
            if not ok:
                errors[f"{kind} {status}"] = errors.get(f"{kind} {status}", 0) + 1

    async def offer(seconds: float, record: bool) -> float:
        tasks = []
        start = time.perf_counter()
        for i in range(int(rate * seconds)):
            delay = start + i / rate - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            tasks.append(asyncio.create_task(one("submit" if rng.random() < submit_share else "poll", record)))
        await asyncio.gather(*tasks)
        return time.perf_counter() - start

    await offer(warmup_s, record=False)
    total = int(rate * seconds)
    wall = await offer(seconds, record=True)
    await client.close()
    return {"lat": lat, "errors": errors, "wall": wall, "total": total, "sent": total + int(rate * warmup_s) + 1}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rate", type=float, default=200, help="requests per second, submit + poll together")
    ap.add_argument("--seconds", type=float, default=15, help="how long to offer load (bounded: at most 120)")
    ap.add_argument("--submit-share", type=float, default=0.5)
    ap.add_argument("--timeout", type=float, default=10)
    ap.add_argument("--production", action="store_true", help="Redis + PostgreSQL instead of the embedded stores")
    ap.add_argument("--api-processes", type=int, default=1, help="`serve --api-processes`")
    ap.add_argument("--warmup", type=float, default=3, help="seconds of the same load before measuring (not recorded)")
    args = ap.parse_args()
    seconds = min(args.seconds, 120)
    with tempfile.TemporaryDirectory(prefix="p3d-load-") as tmp, contextlib.ExitStack() as stack:
        env = {"PUPPETEER3D_DATA_DIR": str(Path(tmp) / "data"), "P3D_RATE_PER_S": "0",
               "P3D_MAX_ACTIVE_JOBS": str(10 ** 9)}
        if args.production:
            import redis

            from tests.storage_servers import fresh_postgres_database

            r = redis.Redis.from_url("redis://127.0.0.1:6379/14")
            r.flushdb()
            stack.callback(r.flushdb)
            env.update(REDIS_URL="redis://127.0.0.1:6379/14", DATABASE_URL=stack.enter_context(fresh_postgres_database()))
        service = Service(env, Path(tmp), workers=False, api_processes=args.api_processes)
        stack.callback(service.stop)
        service.wait_ready()
        cpu0, client0 = cpu_seconds(service.proc.pid), time.process_time()
        res = uvloop.run(drive(service.url, args.rate, seconds, args.submit_share, args.timeout, args.warmup))
        cpu, client = cpu_seconds(service.proc.pid) - cpu0, time.process_time() - client0
        load = os.getloadavg()[0]
    done = sum(len(v) for v in res["lat"].values())
    mode = "production (Redis + PostgreSQL)" if args.production else "embedded (SQLite + filesystem broker)"
    print(f"load: {mode}, {args.api_processes} API process(es), {args.warmup:g} s warm-up, then offered "
          f"{args.rate:g} req/s for {seconds:g} s = {res['total']} requests "
          f"({args.submit_share:.0%} submit), answered in {res['wall']:.1f} s -> {done / res['wall']:.1f} req/s")
    for kind, values in res["lat"].items():
        print(f"  {kind:6s} n={len(values):5d}  median {pct(values, 0.5):7.1f} ms  p99 {pct(values, 0.99):7.1f} ms  "
              f"max {max(values, default=float('nan')):7.1f} ms")
    sent = res["sent"]  # CPU is counted over the warm-up too
    print(f"  server CPU: {cpu:.1f} s for {sent} requests = {cpu / max(sent, 1) * 1000:.1f} ms/request "
          f"(one core sustains ~{sent / max(cpu, 1e-9):.0f} req/s); load client CPU {client:.1f} s; "
          f"load average {load:.1f} on {os.cpu_count()} cores")
    n_err = sum(res["errors"].values())
    print(f"  errors: {n_err}" + (f" {res['errors']}" if n_err else ""))
    worst = max(pct(v, 0.99) for v in res["lat"].values())
    print(f"  target p99 <= 50 ms and 0 errors: {'met' if worst <= 50 and n_err == 0 else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
