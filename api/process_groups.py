"""Stopping child processes that lead their own process group (``start_new_session=True``), so that a signal also
reaches their children (Celery pool processes, uvicorn workers)."""
from __future__ import annotations

import os
import signal
import subprocess
import time


def stop_groups(procs: list[subprocess.Popen], grace_s: float, sig: int = signal.SIGTERM) -> None:
    """Send ``sig`` to each live process's group, wait up to ``grace_s`` in all, then SIGKILL the groups left.
    For a Celery worker SIGTERM is a warm shutdown (finish or requeue the current task; acks_late puts a killed
    task back on the queue)."""
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, sig)
    deadline = time.monotonic() + grace_s
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
