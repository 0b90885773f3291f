"""Which skeleton / skinning method a job uses: a trained checkpoint when one is installed, else the geometric
fallback. ``auto`` picks the best installed one of ours; ``official`` the official Puppeteer weights a user dropped
into ``{models_dir}/official/`` (nothing is downloaded; see models/README.md)."""
from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from services.settings import Settings

CHECKPOINT_GLOBS = {"skeleton": "skeleton-*/model.pt", "skin": "skin-*/model.pt"}
# the official files as published (puppeteer_skeleton_w_diverse_pose.pth, puppeteer_skin_w_diverse_pose_depth1.pth
# ...); with several of a kind, the diverse-pose one, then by name
OFFICIAL_GLOBS = {"skeleton": "official/puppeteer_skeleton*.pth", "skin": "official/puppeteer_skin*.pth"}
# every job submission validates its methods: the models folder is listed at most every LISTING_TTL_S per process
# (a checkpoint dropped in is used within that)
LISTING_TTL_S = 2.0
_listings: dict[tuple[str, str], tuple[float, Path | None, bool, Path | None]] = {}
_listings_lock = threading.Lock()


class MethodUnavailable(ValueError):
    pass


class GenerationFailed(ValueError):
    """A model produced no usable result for this input (only possible with unconstrained official decoding)."""


def installed_checkpoint(kind: str, settings: Settings) -> Path | None:
    """The newest ``models/{kind}-*/model.pt``, or None."""
    return _listing(kind, settings)[0]


def preferred_by_auto(checkpoint: Path) -> bool:
    """A checkpoint is used for ``auto`` only when its ``metrics.json`` (written with the model card from our
    evaluator) says it beats the geometric fallback: ``{"auto": true, ...}``."""
    metrics = checkpoint.parent / "metrics.json"
    return metrics.is_file() and bool(json.loads(metrics.read_text()).get("auto"))


def depth_model_path(name: str, settings: Settings) -> Path:
    """The user-installed monocular depth model ``{models_dir}/depth/{name}.onnx`` (``name`` is a plain file stem,
    checked by the API's schema)."""
    folder = Path(settings.models_dir) / "depth"
    path = folder / f"{name}.onnx"
    if "/" in name or "\\" in name or name.startswith(".") or not path.is_file():
        have = sorted(p.stem for p in folder.glob("*.onnx")) if folder.is_dir() else []
        raise MethodUnavailable(f"no depth model {name!r} in {folder} (installed: {', '.join(have) or 'none'}); "
                                f"drop NAME.onnx there or leave depth_model out")
    return path


def _listing(kind: str, settings: Settings) -> tuple[Path | None, bool, Path | None]:
    """(newest checkpoint of ours or None, whether ``auto`` prefers it, official file or None), cached for
    LISTING_TTL_S."""
    key, now = (str(settings.models_dir), kind), time.monotonic()
    with _listings_lock:
        cached = _listings.get(key)
    if cached is not None and now - cached[0] < LISTING_TTL_S:
        return cached[1:]
    root = Path(settings.models_dir)
    found = sorted(root.glob(CHECKPOINT_GLOBS[kind])) if root.is_dir() else []
    checkpoint = found[-1] if found else None
    auto = checkpoint is not None and preferred_by_auto(checkpoint)
    official = sorted(root.glob(OFFICIAL_GLOBS[kind]), key=lambda p: ("w_diverse_pose" not in p.name, p.name)) \
        if root.is_dir() else []
    entry = (now, checkpoint, auto, official[0] if official else None)
    with _listings_lock:
        _listings[key] = entry
    return entry[1:]


@dataclass(frozen=True)
class Chosen:
    """The method a stage runs for one job, as its outputs report it: ``method`` 'model' | 'geometric' |
    'official', and ``checkpoint`` the file it loads (None for geometric)."""
    method: str
    checkpoint: Path | None = None

    @property
    def checkpoint_name(self) -> str | None:
        """Ours by folder ('skin-v1'), official ones by file name."""
        if self.checkpoint is None:
            return None
        return self.checkpoint.name if self.method == "official" else self.checkpoint.parent.name

    def as_dict(self) -> dict[str, str]:
        """As a job output and a rigged GLB's ``asset.extras.puppeteer3d`` report it (no checkpoint: geometric)."""
        return {"method": self.method} | ({"checkpoint": self.checkpoint_name} if self.checkpoint else {})


def reported(output: dict) -> dict[str, str]:
    """A job output's method fields, as :meth:`Chosen.as_dict` gave them ({} for an output without them)."""
    return {key: output[key] for key in ("method", "checkpoint") if output.get(key)}


def glb_extras(made_by: dict[str, dict[str, str]]) -> dict:
    """{"skeleton": ..., "skin": ...} as :meth:`Chosen.as_dict` gives them (empty ones left out) -> a rigged GLB's
    ``asset.extras``."""
    return {"puppeteer3d": {kind: fields for kind, fields in made_by.items() if fields}}


def choose(kind: str, requested: str, settings: Settings) -> Chosen:
    """kind 'skeleton' | 'skin'; requested 'auto' | 'model' | 'geometric' | 'official' -> the method and file,
    from one listing of the models folder."""
    if requested == "geometric":
        return Chosen("geometric")
    checkpoint, auto, official = _listing(kind, settings)
    if requested == "official":
        if official is None:
            raise MethodUnavailable(f"no official Puppeteer {kind} checkpoint in {Path(settings.models_dir) / 'official'} "
                                    f"(expected {OFFICIAL_GLOBS[kind].split('/')[-1]}); use 'auto' or 'geometric'")
        return Chosen("official", official)
    if requested == "model":
        if checkpoint is None:
            raise MethodUnavailable(f"no {kind} checkpoint is installed in {settings.models_dir}; use 'geometric' or 'auto'")
        return Chosen("model", checkpoint)
    return Chosen("model", checkpoint) if auto else Chosen("geometric")


def resolve(kind: str, requested: str, settings: Settings) -> str:
    """-> 'model' | 'geometric' | 'official' (see :func:`choose`)."""
    return choose(kind, requested, settings).method
