"""Skeleton and skin weights for a mesh by the chosen method; used by the workers' stages and the in-process CLI."""
from __future__ import annotations

import numpy as np

from services.pipeline import methods
from services.rig.rig import Rig
from services.settings import Settings


def make_skeleton(mesh, requested: str = "auto", *, max_joints: int = 64, settings: Settings | None = None) -> Rig:
    """mesh: trimesh.Trimesh -> Rig without weights."""
    method = methods.resolve("skeleton", requested, settings or Settings())
    if method == "model":
        from services.skeleton.predict import predict_skeleton

        checkpoint = methods.installed_checkpoint("skeleton", settings or Settings())
        return predict_skeleton(mesh, checkpoint, max_joints=max_joints).validate()
    from services.skeleton.geometric import geometric_skeleton

    return geometric_skeleton(mesh, max_joints=max_joints).validate()


def make_weights(mesh, rig: Rig, requested: str = "auto", *, settings: Settings | None = None) -> np.ndarray:
    """mesh with V vertices, rig with J joints -> (V, J) float32 weights, rows summing to 1."""
    method = methods.resolve("skin", requested, settings or Settings())
    if method == "model":
        from services.skinning.predict import predict_weights

        checkpoint = methods.installed_checkpoint("skin", settings or Settings())
        return predict_weights(mesh, rig, checkpoint)
    from services.skinning.geometric import geometric_weights

    return geometric_weights(mesh, rig)


def rig_mesh(mesh, skeleton: str = "auto", skin: str = "auto", *, max_joints: int = 64,
             settings: Settings | None = None) -> Rig:
    rig = make_skeleton(mesh, skeleton, max_joints=max_joints, settings=settings)
    rig.weights = make_weights(mesh, rig, skin, settings=settings)
    return rig.validate(num_vertices=len(mesh.vertices))
