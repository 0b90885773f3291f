"""The frame the official evaluator scores skeletons in (reference §2.1, §6.1), shared by the shards we train on.

Chain: vertex unit cube (bbox centre, max |coord| = 0.9995), then the bbox frame of 8,192 surface samples taken in
that cube (centre, divide by the longest side + 1e-5), so the shape spans [-0.5, 0.5] and distances are in units of
the cloud's longest side. The official samples come from a 128^3 marching-cubes remesh; ours are drawn on the mesh
itself (seeded), whose bounding box matches the remesh's to within a voxel.
"""
from __future__ import annotations

import numpy as np
import trimesh

from services.assets.normalize import ScaleShift, pc_bbox_frame, sample_surface, unit_cube

NUM_POINTS = 8192


def eval_frame(mesh: trimesh.Trimesh, seed: int = 0, count: int = NUM_POINTS) -> tuple[ScaleShift, np.ndarray, np.ndarray]:
    """(mesh frame -> evaluation frame, the (count, 3) float32 samples and (count, 3) normals, in the mesh frame)."""
    points, normals, _ = sample_surface(mesh, count, seed)
    unit = unit_cube(mesh.vertices)
    return unit.then(pc_bbox_frame(unit.apply(points))), points, normals
