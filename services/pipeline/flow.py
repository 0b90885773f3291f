"""Which stages a job type runs, in order, and which worker queue runs each stage."""
from __future__ import annotations

JOB_TYPES = ("rig", "animate", "pipeline", "render")

STAGES: dict[str, tuple[str, ...]] = {
    "rig": ("skeleton", "skin"),
    "animate": ("animate",),
    "pipeline": ("skeleton", "skin", "animate"),
    "render": ("render",),
}

# render needs the offscreen renderer, which only the animate image carries.
QUEUE_OF_STAGE = {"skeleton": "skeleton", "skin": "skin", "animate": "animate", "render": "animate"}
QUEUES = ("skeleton", "skin", "animate")
# Webhook deliveries: short network calls, consumed by a thread-pool worker of their own (api.cli serve/worker).
WEBHOOK_QUEUE = "webhooks"

# Rough share of a job's work per stage, for overall progress and ETA.
STAGE_WEIGHT = {"skeleton": 1.0, "skin": 1.0, "animate": 6.0, "render": 1.0}


def first_stage(job_type: str) -> str:
    return STAGES[job_type][0]


def next_stage(job_type: str, stage: str) -> str | None:
    stages = STAGES[job_type]
    i = stages.index(stage)
    return stages[i + 1] if i + 1 < len(stages) else None


def overall_progress(job_type: str, stage: str, stage_progress: float) -> int:
    """Map a stage's own 0–100 progress onto the job's 0–100."""
    stages = STAGES[job_type]
    weights = [STAGE_WEIGHT[s] for s in stages]
    done = sum(weights[: stages.index(stage)])
    return int(min(99, (done + weights[stages.index(stage)] * stage_progress / 100.0) / sum(weights) * 100))
