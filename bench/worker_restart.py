"""What a lost worker child costs: rig jobs (the fish example) on the production stack of the reliability tests
(own Redis, a fresh PostgreSQL database, local blobs, a real Celery skeleton and skin node, prefork, one child
each), timed from submission to the job's end by the job's own timestamps.

    .venv/bin/python bench/worker_restart.py [--rounds 5] [--json OUT]

Cases: ``warm`` (the children that ran the previous job run this one) and ``replaced`` (both children are
SIGKILLed right before the job is submitted, as by the OOM killer: the job runs on the children Celery forks to
replace them). Prints the median and the range of each, and the PSS of each node (main process + child) after
the warm jobs. Needs PostgreSQL (P3D_TEST_POSTGRES_URL, default 127.0.0.1:5432) and redis-server on PATH.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.reliability.stack import Stack  # noqa: E402
from tests.storage_servers import fresh_postgres_database  # noqa: E402


def pss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
        if line.startswith("Pss:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no Pss for {pid}")


def children(pid: int) -> list[int]:
    return [int(c) for t in os.listdir(f"/proc/{pid}/task")
            for c in Path(f"/proc/{pid}/task/{t}/children").read_text().split()]


def job_seconds(stack: Stack, upload: str) -> float:
    job_id = stack.submit_rig(upload)
    job = stack.wait_all([job_id], 300)[job_id]
    assert job["status"] == "succeeded", job
    return (datetime.fromisoformat(job["finished_at"]) - datetime.fromisoformat(job["created_at"])).total_seconds()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    times: dict[str, list[float]] = {"warm": [], "replaced": []}
    with tempfile.TemporaryDirectory() as tmp, fresh_postgres_database() as db:
        stack = Stack(Path(tmp), db)
        try:
            for queue in ("skeleton", "skin"):
                stack.start_worker(queue)
            upload = stack.upload_fish()
            job_seconds(stack, upload)  # the nodes start and each child runs its first job
            for _ in range(args.rounds):
                times["warm"].append(job_seconds(stack, upload))
            pss = {q: {"main_mb": round(pss_mb(p.pid)), "children_mb": [round(pss_mb(c)) for c in children(p.pid)]}
                   for q, p in stack.workers.items()}
            for _ in range(args.rounds):
                for proc in stack.workers.values():
                    for child in children(proc.pid):
                        os.kill(child, signal.SIGKILL)
                times["replaced"].append(job_seconds(stack, upload))
        finally:
            stack.close()
    result = {case: {"median_s": round(statistics.median(t), 2), "min_s": round(min(t), 2), "max_s": round(max(t), 2),
                     "runs": len(t)} for case, t in times.items()}
    result["pss"] = pss
    for case in ("warm", "replaced"):
        r = result[case]
        print(f"{case:9s} rig job (fish): median {r['median_s']:.2f} s  (min {r['min_s']:.2f}, max {r['max_s']:.2f}, "
              f"{r['runs']} runs)")
    for queue, p in pss.items():
        print(f"{queue:9s} node PSS: main {p['main_mb']} MB + children {p['children_mb']} MB")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
