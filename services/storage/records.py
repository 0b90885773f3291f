"""What the job store hands out: immutable snapshots, detached from any database session."""
from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from enum import StrEnum
from typing import Any, NamedTuple, NotRequired, TypedDict


class JobStatus(StrEnum):
    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"

    @property
    def terminal(self) -> bool:
        return self in TERMINAL_STATUSES


TERMINAL_STATUSES = frozenset({JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELLED})
ACTIVE_STATUSES = frozenset({JobStatus.QUEUED, JobStatus.RUNNING})


class JobType(StrEnum):
    RIG = "rig"
    ANIMATE = "animate"
    PIPELINE = "pipeline"
    RENDER = "render"


class UploadKind(StrEnum):
    MESH = "mesh"
    VIDEO = "video"
    RIG = "rig"


class IdempotencyState(StrEnum):
    NEW = "new"  # the caller owns the key now: do the work, then idempotency_complete or idempotency_release
    IN_FLIGHT = "in_flight"  # another request with this key is still running (409)
    DONE = "done"  # done before with the same request: send the stored response again
    MISMATCH = "mismatch"  # the key was used for a different request (422)


@dataclass(frozen=True)
class Tenant:
    id: str
    name: str
    created_at: datetime


@dataclass(frozen=True)
class ApiKey:
    id: str
    tenant_id: str
    prefix: str  # the first characters of the key, safe to show
    created_at: datetime
    revoked_at: datetime | None


@dataclass(frozen=True)
class IssuedApiKey:
    """The only time the plaintext key exists on the server side; it is not stored."""

    api_key: ApiKey
    secret: str


@dataclass(frozen=True)
class Upload:
    id: str
    tenant_id: str
    blob_key: str
    filename: str | None  # sanitised; None when the client sent no name
    kind: UploadKind
    format: str  # e.g. glb, obj, mp4, as sniffed by the caller
    media_type: str
    bytes: int
    sha256: str
    metadata: dict[str, Any]
    created_at: datetime
    expires_at: datetime


class JobOutput(TypedDict):
    name: str  # unique within a job; adding the same name again replaces the entry
    kind: str
    media_type: str
    blob_key: str
    bytes: int
    sha256: str
    # rig outputs: the skeleton or skin method that made them ('model' | 'geometric' | 'official') and its
    # checkpoint ('skin-v1', an official file name; None for geometric)
    method: NotRequired[str]
    checkpoint: NotRequired[str | None]


@dataclass(frozen=True)
class Job:
    id: str
    tenant_id: str
    type: JobType
    status: JobStatus
    stage: str | None  # the stage running, or the last one run; None before the first start
    next_stage: str | None  # set once ``stage`` completed and until ``next_stage`` starts
    progress: int
    options: dict[str, Any]
    inputs: dict[str, Any]
    outputs: tuple[JobOutput, ...]
    error_code: str | None
    error_message: str | None
    attempts: int  # starts of the current stage; a requeue or a broker redelivery counts one more
    max_attempts: int
    cancel_requested: bool
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    updated_at: datetime
    expires_at: datetime
    heartbeat_at: datetime  # last sign of life: a worker's heartbeat, or the (re)enqueue time while queued
    version: int  # bumped on every change a client can see; use it for ETags


class JobPage(NamedTuple):
    jobs: list[Job]
    next_page_token: str | None


class StoredResponse(NamedTuple):
    status: int
    body: Any  # a JSON value
    headers: dict[str, str]


class IdempotencyBegin(NamedTuple):
    state: IdempotencyState
    response: StoredResponse | None  # set when state is DONE
