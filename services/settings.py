"""Configuration from the environment, shared by the API, the workers and the CLI.

With nothing set, everything runs on this machine with no servers: SQLite job store, a local blob directory and a
filesystem Celery broker, all under ``PUPPETEER3D_DATA_DIR`` (default ``./.puppeteer3d``). Production sets
``DATABASE_URL``, ``REDIS_URL`` and ``S3_*``.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path


def _int(name: str, default: int) -> int:
    return int(os.environ.get(name, default))


def _float(name: str, default: float) -> float:
    return float(os.environ.get(name, default))


@dataclass(frozen=True)
class Limits:
    """Every input limit, with its environment variable; the README lists them."""

    upload_bytes: int = field(default_factory=lambda: _int("P3D_MAX_UPLOAD_BYTES", 200 * 1024 * 1024))
    mesh_vertices: int = field(default_factory=lambda: _int("P3D_MAX_MESH_VERTICES", 500_000))
    mesh_faces: int = field(default_factory=lambda: _int("P3D_MAX_MESH_FACES", 1_000_000))
    video_seconds: float = field(default_factory=lambda: _float("P3D_MAX_VIDEO_SECONDS", 30.0))
    video_pixels: int = field(default_factory=lambda: _int("P3D_MAX_VIDEO_PIXELS", 1920 * 1080))
    request_rate_per_s: float = field(default_factory=lambda: _float("P3D_RATE_PER_S", 20.0))
    request_burst: int = field(default_factory=lambda: _int("P3D_RATE_BURST", 40))
    active_jobs_per_tenant: int = field(default_factory=lambda: _int("P3D_MAX_ACTIVE_JOBS", 20))
    page_size_max: int = 100
    job_retention_s: int = field(default_factory=lambda: _int("P3D_RETENTION_S", 3 * 24 * 3600))
    presign_expiry_s: int = field(default_factory=lambda: _int("P3D_PRESIGN_EXPIRY_S", 3600))
    max_attempts: int = field(default_factory=lambda: _int("P3D_MAX_ATTEMPTS", 3))


@dataclass(frozen=True)
class StageTimeLimits:
    """(soft, hard) seconds per Celery stage; the broker visibility timeout is kept above the largest hard one."""

    skeleton: tuple[int, int] = (600, 720)
    skin: tuple[int, int] = (600, 720)
    animate: tuple[int, int] = (1800, 2100)

    def visibility_timeout(self) -> int:
        return max(self.skeleton[1], self.skin[1], self.animate[1]) + 600


@dataclass(frozen=True)
class Settings:
    data_dir: Path = field(default_factory=lambda: Path(os.environ.get("PUPPETEER3D_DATA_DIR", ".puppeteer3d")).resolve())
    database_url: str | None = field(default_factory=lambda: os.environ.get("DATABASE_URL") or None)
    redis_url: str | None = field(default_factory=lambda: os.environ.get("REDIS_URL") or None)
    s3_endpoint_url: str | None = field(default_factory=lambda: os.environ.get("S3_ENDPOINT_URL") or None)
    s3_bucket: str = field(default_factory=lambda: os.environ.get("S3_BUCKET", "puppeteer3d"))
    s3_access_key: str | None = field(default_factory=lambda: os.environ.get("S3_ACCESS_KEY_ID") or os.environ.get("AWS_ACCESS_KEY_ID"))
    s3_secret_key: str | None = field(default_factory=lambda: os.environ.get("S3_SECRET_ACCESS_KEY") or os.environ.get("AWS_SECRET_ACCESS_KEY"))
    s3_region: str = field(default_factory=lambda: os.environ.get("S3_REGION", "us-east-1"))
    models_dir: Path = field(default_factory=lambda: Path(os.environ.get("PUPPETEER3D_MODELS_DIR", Path(__file__).resolve().parent.parent / "models")))
    cors_origins: tuple[str, ...] = field(default_factory=lambda: tuple(o for o in os.environ.get("P3D_CORS_ORIGINS", "").split(",") if o))
    limits: Limits = field(default_factory=Limits)
    time_limits: StageTimeLimits = field(default_factory=StageTimeLimits)

    @property
    def effective_database_url(self) -> str:
        return self.database_url or f"sqlite:///{self.data_dir / 'jobs.sqlite3'}"

    @property
    def blob_dir(self) -> Path:
        return self.data_dir / "blobs"

    @property
    def broker_dir(self) -> Path:
        return self.data_dir / "broker"

    @property
    def embedded(self) -> bool:
        return self.redis_url is None
