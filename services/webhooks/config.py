"""Webhook and viewer settings, from the environment (the README's settings table lists them)."""
from __future__ import annotations

import os
from dataclasses import dataclass, field

# Standard Webhooks retry schedule: the delay before each attempt (the first is immediate).
SCHEDULE_S = (0, 5, 5 * 60, 30 * 60, 2 * 3600, 5 * 3600, 10 * 3600, 14 * 3600, 20 * 3600, 24 * 3600)
EVENTS = ("job.succeeded", "job.failed", "job.cancelled")


@dataclass(frozen=True)
class WebhookSettings:
    # hosts, IPs or CIDRs that may be private/loopback anyway (tests: 127.0.0.1)
    allow_hosts: tuple[str, ...] = field(default_factory=lambda: tuple(
        h.strip() for h in os.environ.get("P3D_WEBHOOK_ALLOW_HOSTS", "").split(",") if h.strip()))
    backoff_scale: float = field(default_factory=lambda: float(os.environ.get("P3D_WEBHOOK_BACKOFF_SCALE", 1.0)))
    timeout_s: float = field(default_factory=lambda: float(os.environ.get("P3D_WEBHOOK_TIMEOUT_S", 15)))
    rotation_grace_s: int = field(default_factory=lambda: int(os.environ.get("P3D_WEBHOOK_ROTATION_GRACE_S", 86400)))
    max_attempts: int = len(SCHEDULE_S)

    def delay_before(self, attempt: int) -> float:
        """Seconds to wait before attempt number ``attempt`` (1-based)."""
        return SCHEDULE_S[min(attempt, len(SCHEDULE_S)) - 1] * self.backoff_scale
