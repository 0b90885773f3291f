"""Request and response bodies of API v1 (they generate openapi.yaml)."""
from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

JobStatus = Literal["queued", "running", "succeeded", "failed", "cancelled"]
JobType = Literal["rig", "animate", "pipeline", "render"]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class RigOptions(Strict):
    skeleton: Literal["auto", "model", "geometric", "official"] = Field(
        "auto", description="auto: the shipped model when it beats the geometric fallback, else geometric; official: "
                            "the official Puppeteer weights installed in the models folder")
    skin: Literal["auto", "model", "geometric", "official"] = "auto"
    skeleton_decoding: Literal["constrained", "exact"] = Field(
        "constrained", description="official skeleton weights only: constrained adds a grammar mask and a "
                                   "deterministic root (no generation can fail); exact reproduces the official outputs")
    max_joints: int = Field(64, ge=1, le=256, description="joint cap of our generators (the official model: up to 100)")
    influences: Literal[4, 8] = Field(4, description="skin influences per vertex in the GLB (8 adds JOINTS_1/WEIGHTS_1)")


class AnimateOptions(Strict):
    camera: str = Field("auto", description="a preset camera name or auto", max_length=32)
    fps: float = Field(10, gt=0, le=60)
    max_seconds: float = Field(5, gt=0, le=30)
    depth_model: str | None = Field(
        None, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$", max_length=64,
        description="name of a monocular depth model (ONNX, e.g. Depth Anything) installed as "
                    "{models dir}/depth/NAME.onnx: its disparity adds a depth term to the fit")
    depth_output: Literal["disparity", "depth"] = Field(
        "disparity", description="what the depth model returns: disparity (larger is nearer) or depth")


class RenderOptions(Strict):
    width: int = Field(512, ge=64, le=2048)
    height: int = Field(512, ge=64, le=2048)
    cameras: list[str] | None = Field(None, max_length=8, description="preset names; all eight when omitted")


class PipelineOptions(RigOptions, AnimateOptions):
    pass


class JobInputs(Strict):
    mesh: str | None = Field(None, description="upload id of a mesh (rig, pipeline, render)", max_length=64)
    rig: str | None = Field(None, description="upload id of a rigged GLB, or the id of a succeeded rig job (animate)", max_length=64)
    video: str | None = Field(None, description="upload id of a video (animate, pipeline)", max_length=64)


class JobCreate(Strict):
    type: JobType
    inputs: JobInputs
    options: dict = Field(default_factory=dict, description="per type: RigOptions, AnimateOptions, PipelineOptions or RenderOptions")


OPTIONS_MODEL = {"rig": RigOptions, "animate": AnimateOptions, "pipeline": PipelineOptions, "render": RenderOptions}


class Upload(BaseModel):
    id: str
    kind: Literal["mesh", "rig", "video"]
    format: str
    media_type: str
    filename: str | None
    bytes: int
    sha256: str
    metadata: dict
    created_at: datetime
    expires_at: datetime | None


class JobError(BaseModel):
    code: str
    message: str


class Output(BaseModel):
    name: str
    kind: str
    media_type: str
    bytes: int
    sha256: str
    url: str
    expires_at: datetime | None = None
    method: Literal["model", "geometric", "official"] | None = Field(
        None, description="Rig outputs: the method that made them (what 'auto' chose); null for other outputs")
    checkpoint: str | None = Field(
        None, description="With method 'model' or 'official': the checkpoint used (e.g. 'skin-v1')")


class Job(BaseModel):
    id: str
    type: JobType
    status: JobStatus
    stage: str | None
    progress: int = Field(ge=0, le=100)
    queue_position: int | None
    eta_seconds: int | None
    attempts: int
    inputs: dict
    options: dict
    outputs: list[Output]
    error: JobError | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    expires_at: datetime | None
    links: dict[str, str]


class JobList(BaseModel):
    jobs: list[Job]
    next_page_token: str | None


class Health(BaseModel):
    status: Literal["ok", "unavailable"]
    checks: dict[str, str] = Field(default_factory=dict)


class Problem(BaseModel):
    """RFC 9457 problem details (media type application/problem+json)."""

    type: str
    title: str
    status: int
    code: str
    detail: str | None = None
    instance: str | None = None
