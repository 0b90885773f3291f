"""Skeleton metrics of the Puppeteer / MagicArticulate evaluator (reference §6.1): CD-J2J, CD-J2B, CD-B2B.

Inputs are joints already in the evaluation frame (the point-cloud bbox frame, longest side 1, GT clipped to
[-0.5, 0.5]) and bones as (parent, child) index pairs, both already through merge (0.0025) and connectivity (0.02)
post-processing. Distances are Euclidean (not squared) and returned in frame units; reports multiply by 100.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

BONE_STEP = 0.005  # spacing of the bone samples, in frame units


def sample_bones(joints: np.ndarray, bones: np.ndarray, step: float = BONE_STEP) -> np.ndarray:
    """Points along every bone: (J, 3) joints, (B, 2) bones -> (N, 3).

    A bone of length L gets n = round(L / step) intervals, so n + 1 points from parent to child with both
    endpoints included; n = 0 (L < step / 2, zero length included) gives the parent alone.
    """
    joints = np.asarray(joints, dtype=np.float64)
    out = []
    for p, c in np.asarray(bones, dtype=np.int64).reshape(-1, 2):
        ray = joints[c] - joints[p]
        n = int(np.round(np.linalg.norm(ray) / step))
        t = np.arange(n + 1, dtype=np.float64) / max(n, 1)
        out.append(joints[p] + t[:, None] * ray)
    return np.concatenate(out, axis=0) if out else np.zeros((0, 3))


def one_way(src: np.ndarray, dst: np.ndarray) -> float:
    """Mean over the (N, 3) src points of the distance to the nearest of the (M, 3) dst points."""
    return float(cKDTree(dst).query(src, k=1)[0].mean())


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric chamfer distance: half the sum of the two one-way means."""
    return 0.5 * (one_way(a, b) + one_way(b, a))


def skeleton_distances(
    pred_joints: np.ndarray, pred_bones: np.ndarray, gt_joints: np.ndarray, gt_bones: np.ndarray
) -> dict[str, float]:
    """{'cd_j2j', 'cd_j2b', 'cd_b2b'} in frame units for one shape; both skeletons need at least one bone."""
    if len(pred_bones) == 0 or len(gt_bones) == 0:
        raise ValueError("both skeletons need at least one bone")
    pred_joints = np.asarray(pred_joints, dtype=np.float64)
    gt_joints = np.asarray(gt_joints, dtype=np.float64)
    pred_samples = sample_bones(pred_joints, pred_bones)
    gt_samples = sample_bones(gt_joints, gt_bones)
    return {
        "cd_j2j": chamfer(pred_joints, gt_joints),
        "cd_j2b": 0.5 * (one_way(pred_joints, gt_samples) + one_way(gt_joints, pred_samples)),
        "cd_b2b": chamfer(pred_samples, gt_samples),
    }
