"""Test-only worker entry point: ``python -m tests.reliability.fault_worker --queue skeleton``.

It installs fault hooks into the worker process before Celery forks its children, then runs the ordinary worker.
Nothing here is reachable from production code or from a request: only a process started with this module has the
hooks. Environment:

- ``P3D_FAULT_DIR``: folder for markers and the event log (``events.jsonl``). Required.
- ``P3D_FAULT_MODE``: ``once`` (kill each (job, stage) once, after its first output is written, i.e. mid-stage,
  while ``$P3D_FAULT_DIR/arm`` exists), ``always`` (kill every run of the stages: a poison pill), or empty.
- ``P3D_FAULT_STAGES``: comma-separated stages the kill applies to (default ``skeleton,skin``).

Every JobStore.complete_stage call is logged with its result, so a test can prove that no stage of a job ran to
completion twice.
"""
from __future__ import annotations

import json
import os
import signal
import sys
import time
from pathlib import Path

DIR = Path(os.environ["P3D_FAULT_DIR"])
MODE = os.environ.get("P3D_FAULT_MODE", "")
STAGES = set(os.environ.get("P3D_FAULT_STAGES", "skeleton,skin").split(","))


def log_event(**event) -> None:
    event.update(pid=os.getpid(), t=time.time())
    with open(DIR / "events.jsonl", "a") as f:
        f.write(json.dumps(event) + "\n")


def _should_kill(job_id: str, stage: str) -> bool:
    if stage not in STAGES:
        return False
    if MODE == "always":
        return True
    if MODE == "once" and (DIR / "arm").exists():
        try:
            os.close(os.open(DIR / f"killed-{job_id}-{stage}", os.O_CREAT | os.O_EXCL | os.O_WRONLY))
            return True
        except FileExistsError:
            return False
    return False


def install() -> None:
    from services.pipeline import runner
    from services.storage.jobstore import JobStore

    put_output = runner.StageContext.put_output

    def killing_put_output(self, name, kind, media_type, data, **kwargs):
        put_output(self, name, kind, media_type, data, **kwargs)
        if _should_kill(self.job.id, self.stage):
            log_event(event="kill", job=self.job.id, stage=self.stage, after=name)
            os.kill(os.getpid(), signal.SIGKILL)

    runner.StageContext.put_output = killing_put_output
    complete_stage = JobStore.complete_stage

    def logged_complete_stage(self, job_id, stage, next_stage):
        ok = complete_stage(self, job_id, stage, next_stage)
        log_event(event="complete", job=job_id, stage=stage, ok=bool(ok))
        return ok

    JobStore.complete_stage = logged_complete_stage


if __name__ == "__main__":
    install()
    from api.cli import main

    sys.exit(main(["worker", *sys.argv[1:]]))
