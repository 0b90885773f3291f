"""Procedural rigged creatures: a random body plan (services.data.body_plans) fleshed out as a smooth implicit union
of its capsules and ellipsoids, meshed with marching cubes, skinned by construction (services.data.implicit), then
randomly oriented, scaled and moved. Deterministic in ``seed``.
"""
from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from services.data.body_plans import PLANS, build
from services.data.implicit import construction_weights, mesh_union
from services.rig.rig import Rig

PLAN_NAMES = tuple(PLANS)
# bipeds and quadrupeds dominate real rigs; every other plan still appears often
PLAN_PROBS = np.array([0.22, 0.22, 0.09, 0.09, 0.1, 0.1, 0.1, 0.08])
RESOLUTION = 64  # marching-cubes cells along the longest side
MAX_JOINTS = 70  # the skinning network's joint slots (reference §3.1)
UPRIGHT_PROB = 0.5  # otherwise a uniformly random orientation


def generate_creature(
    seed: int, plan: str | None = None, resolution: int = RESOLUTION, max_joints: int = MAX_JOINTS
) -> tuple[trimesh.Trimesh, Rig]:
    """One creature: (watertight mesh with V vertices, Rig with (V, J) weights), J <= max_joints.

    ``plan`` forces a body plan (a key of ``services.data.body_plans.PLANS``); otherwise it is drawn from
    PLAN_PROBS. The rig's meta holds 'plan' and 'seed'. Thin parts are thickened to 1.2 grid cells so that
    marching cubes keeps them.
    """
    rng = np.random.default_rng(seed)
    plan = plan or str(rng.choice(PLAN_NAMES, p=PLAN_PROBS / PLAN_PROBS.sum()))
    b = build(plan, rng)
    for _ in range(100):  # redraw the rare oversized skeleton (many tentacles or heads)
        if len(b.pos) <= max_joints:
            break
        b = build(plan, rng)
    else:
        raise ValueError(f"no {plan} with at most {max_joints} joints in 100 draws")
    prims = b.primitives()
    boxes = prims.bounds()
    spacing = float((boxes[:, 1].max(axis=0) - boxes[:, 0].min(axis=0)).max()) / resolution
    floor = 1.2 * spacing
    prims.cap_ra, prims.cap_rb = np.maximum(prims.cap_ra, floor), np.maximum(prims.cap_rb, floor)
    prims.ell_axes = np.maximum(prims.ell_axes, floor)
    verts, faces = mesh_union(prims, spacing, blend=spacing)
    mesh = trimesh.Trimesh(verts, faces, process=True)
    weights = construction_weights(prims, mesh.vertices, len(b.pos))

    rot = (Rotation.from_euler("y", rng.uniform(0, 2 * np.pi)) if rng.random() < UPRIGHT_PROB
           else Rotation.random(random_state=rng)).as_matrix()
    scale = float(np.exp(rng.uniform(np.log(0.25), np.log(4.0))))
    shift = rng.normal(0.0, scale, size=3)
    mesh.vertices = scale * mesh.vertices @ rot.T + shift
    joints = scale * np.asarray(b.pos) @ rot.T + shift
    rig = Rig(joints, b.parent, b.names, weights, {"plan": plan, "seed": int(seed)})
    return mesh, rig.validate(len(mesh.vertices))
