"""Which skeleton / skinning method a job uses: a trained checkpoint when one is installed, else the geometric
fallback. ``auto`` picks the best installed one."""
from __future__ import annotations

import json
from pathlib import Path

from services.settings import Settings

CHECKPOINT_GLOBS = {"skeleton": "skeleton-*/model.pt", "skin": "skin-*/model.pt"}


class MethodUnavailable(ValueError):
    pass


def installed_checkpoint(kind: str, settings: Settings) -> Path | None:
    """The newest ``models/{kind}-*/model.pt``, or None."""
    root = Path(settings.models_dir)
    found = sorted(root.glob(CHECKPOINT_GLOBS[kind])) if root.is_dir() else []
    return found[-1] if found else None


def preferred_by_auto(checkpoint: Path) -> bool:
    """A checkpoint is used for ``auto`` only when its ``metrics.json`` (written with the model card from our
    evaluator) says it beats the geometric fallback: ``{"auto": true, ...}``."""
    metrics = checkpoint.parent / "metrics.json"
    return metrics.is_file() and bool(json.loads(metrics.read_text()).get("auto"))


def resolve(kind: str, requested: str, settings: Settings) -> str:
    """kind 'skeleton' | 'skin'; requested 'auto' | 'model' | 'geometric' -> 'model' | 'geometric'."""
    if requested == "geometric":
        return "geometric"
    checkpoint = installed_checkpoint(kind, settings)
    if requested == "model":
        if checkpoint is None:
            raise MethodUnavailable(f"no {kind} checkpoint is installed in {settings.models_dir}; use 'geometric' or 'auto'")
        return "model"
    return "model" if checkpoint is not None and preferred_by_auto(checkpoint) else "geometric"
