"""Load a skeleton checkpoint (cached per process) and predict a Rig for a mesh.

``model.pt`` holds ``{"config": SkeletonModelConfig.to_dict(), "state_dict": ..., "meta": {...}}`` (written by
services.skeleton.train). :func:`default_checkpoint` is the newest ``models/skeleton-*/model.pt`` of the repository.
"""
from __future__ import annotations

import threading
from pathlib import Path

import torch
import trimesh

from services.rig.rig import Rig
from services.skeleton.generate import generate_rig
from services.skeleton.model import SkeletonModel, SkeletonModelConfig

REPO = Path(__file__).resolve().parents[2]
_CACHE: dict[tuple[str, float, str], SkeletonModel] = {}
_LOCK = threading.Lock()


def default_checkpoint(models_dir: str | Path | None = None) -> Path | None:
    """The newest ``models/skeleton-*/model.pt`` (sorted by name), or None."""
    root = Path(models_dir) if models_dir is not None else REPO / "models"
    found = sorted(root.glob("skeleton-*/model.pt")) if root.is_dir() else []
    return found[-1] if found else None


def load_model(path: str | Path, device: str = "cpu") -> SkeletonModel:
    """The model of checkpoint ``path`` in eval mode; loaded once per process (per path, mtime and device)."""
    path = Path(path).resolve()
    key = (str(path), path.stat().st_mtime, str(device))
    with _LOCK:
        model = _CACHE.get(key)
        if model is None:
            ckpt = torch.load(path, map_location=device, weights_only=False)
            model = SkeletonModel(SkeletonModelConfig.from_dict(ckpt["config"])).to(device)
            model.load_state_dict(ckpt["state_dict"])
            model.eval()
            _CACHE[key] = model
    return model


def predict_skeleton(mesh: trimesh.Trimesh, model_path: str | Path | None = None, max_joints: int = 64,
                     strategy: str = "greedy") -> Rig:
    """mesh (its own frame) -> Rig without weights in the mesh frame, at most ``max_joints`` joints (>= 2)."""
    path = model_path if model_path is not None else default_checkpoint()
    if path is None:
        raise FileNotFoundError("no skeleton checkpoint: train one with `puppeteer3d train skeleton`")
    model = load_model(path)
    if torch.get_num_threads() > 2:
        torch.set_num_threads(2)
    return generate_rig(model, mesh, max_joints=max(2, int(max_joints)), strategy=strategy)


def predict_default(mesh: trimesh.Trimesh) -> Rig:
    """``puppeteer3d eval skeleton --model default`` when a checkpoint ships: the newest one, 64 joints at most."""
    return predict_skeleton(mesh, None, 64)
