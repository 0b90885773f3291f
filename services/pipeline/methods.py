"""Which skeleton / skinning method a job uses: a trained checkpoint when one is installed, else the geometric
fallback. ``auto`` picks the best installed one."""
from __future__ import annotations

from pathlib import Path

from services.settings import Settings

CHECKPOINT_GLOBS = {"skeleton": "skeleton-*/model.pt", "skin": "skin-*/model.pt"}


class MethodUnavailable(ValueError):
    pass


def installed_checkpoint(kind: str, settings: Settings) -> Path | None:
    found = sorted(Path(settings.models_dir).glob(CHECKPOINT_GLOBS[kind])) if Path(settings.models_dir).is_dir() else []
    return found[-1] if found else None


def resolve(kind: str, requested: str, settings: Settings) -> str:
    """kind 'skeleton' | 'skin'; requested 'auto' | 'model' | 'geometric' -> 'model' | 'geometric'."""
    if requested == "geometric":
        return "geometric"
    has_model = installed_checkpoint(kind, settings) is not None
    if requested == "model" and not has_model:
        raise MethodUnavailable(f"no {kind} checkpoint is installed in {settings.models_dir}; use 'geometric' or 'auto'")
    return "model" if has_model else "geometric"
