"""Skeleton and skin weights for a mesh by the chosen method; used by the workers' stages and the in-process CLI."""
from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from services.pipeline import methods
from services.rig.rig import Rig
from services.settings import Settings


@functools.lru_cache(maxsize=2)
def _official_model(kind: str, path: str, mtime: float):
    """The official network of ``path`` (490 M / 337 M parameters: loaded once per process and file version)."""
    if kind == "skeleton":
        from services.official.skeleton import load_official_skeleton

        return load_official_skeleton(path)
    from services.official.skinning import load_official_skin

    return load_official_skin(path)


def official_model(kind: str, path: Path):
    return _official_model(kind, str(path), Path(path).stat().st_mtime)


def make_skeleton(mesh, requested: str = "auto", *, max_joints: int = 64, decoding: str = "constrained",
                  settings: Settings | None = None) -> tuple[Rig, methods.Chosen]:
    """mesh: trimesh.Trimesh -> (Rig without weights, the method that made it). ``decoding`` (official weights
    only): 'constrained' adds our grammar mask and deterministic root to the official greedy decoding (no
    generation can fail), 'exact' reproduces the official outputs."""
    chosen = methods.choose("skeleton", requested, settings or Settings())
    if chosen.method == "official":
        from services.official.skeleton import official_skeleton

        try:
            rig = official_skeleton(mesh, official_model("skeleton", chosen.checkpoint),
                                    grammar=decoding == "constrained").validate()
        except ValueError as exc:  # exact official decoding can end without a usable skeleton
            raise methods.GenerationFailed(f"{exc}; skeleton_decoding 'constrained' cannot fail this way") from None
    elif chosen.method == "model":
        from services.skeleton.predict import predict_skeleton

        rig = predict_skeleton(mesh, chosen.checkpoint, max_joints=max_joints).validate()
    else:
        from services.skeleton.geometric import geometric_skeleton

        rig = geometric_skeleton(mesh, max_joints=max_joints).validate()
    return rig, chosen


def make_weights(mesh, rig: Rig, requested: str = "auto", *,
                 settings: Settings | None = None) -> tuple[np.ndarray, methods.Chosen]:
    """mesh with V vertices, rig with J joints -> ((V, J) float32 weights, rows summing to 1; the method)."""
    chosen = methods.choose("skin", requested, settings or Settings())
    if chosen.method == "official":
        from services.official.skinning import official_skin_weights

        weights = official_skin_weights(mesh, rig, official_model("skin", chosen.checkpoint))
    elif chosen.method == "model":
        from services.skinning.predict import predict_weights

        weights = predict_weights(mesh, rig, chosen.checkpoint)
    else:
        from services.skinning.geometric import geometric_weights

        weights = geometric_weights(mesh, rig)
    return weights, chosen


def rig_mesh(mesh, skeleton: str = "auto", skin: str = "auto", *, max_joints: int = 64,
             decoding: str = "constrained", settings: Settings | None = None) -> tuple[Rig, dict[str, methods.Chosen]]:
    """-> (the validated rig, {"skeleton": method, "skin": method})."""
    rig, skeleton_method = make_skeleton(mesh, skeleton, max_joints=max_joints, decoding=decoding, settings=settings)
    rig.weights, skin_method = make_weights(mesh, rig, skin, settings=settings)
    return rig.validate(num_vertices=len(mesh.vertices)), {"skeleton": skeleton_method, "skin": skin_method}
