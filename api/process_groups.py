"""Stopping child processes that lead their own process group (``start_new_session=True``), so that a signal also
reaches their children (Celery pool processes, uvicorn workers)."""
from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path


def stop_groups(procs: list[subprocess.Popen], grace_s: float, sig: int = signal.SIGTERM) -> None:
    """Stop each live process, wait up to ``grace_s`` in all, then SIGKILL the groups left. SIGTERM goes to the
    leader only: a Celery worker then shuts down warm (its pool children finish or requeue their tasks; signalled
    directly they would die mid-task), `serve` stops its server processes and workers. Any other signal (SIGKILL)
    goes to the whole group, so that no child is left running a task. Returns once no live process is left in
    the groups (or 5 s after the SIGKILL)."""
    for p in procs:
        if p.poll() is None:
            if sig == signal.SIGTERM:
                os.kill(p.pid, sig)
            else:
                os.killpg(p.pid, sig)
    deadline = time.monotonic() + grace_s
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            pass
        try:  # the leader is gone or out of time: nothing of its group may outlive it
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        p.wait()
        # SIGKILL lands asynchronously: on a loaded machine a member still ran for a moment after killpg returned
        killed_by = time.monotonic() + 5.0
        while group_members(p.pid) and time.monotonic() < killed_by:
            time.sleep(0.01)


def group_members(pgid: int) -> list[int]:
    """The live (not zombie) pids of process group ``pgid``, read from /proc (Linux)."""
    members = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue  # the process ended while we looked
        if int(fields[2]) == pgid and fields[0] != "Z":
            members.append(int(stat.parent.name))
    return members
