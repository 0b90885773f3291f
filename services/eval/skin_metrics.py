"""Skin-weight metrics of the Puppeteer evaluator (reference §6.2) and the appendix's deformation error.

Per shape, on (V, J) weights with the same joint columns on both sides: the prediction is zeroed below 1e-3,
then below ``threshold`` x its row max (0.15; 0.35 for ModelsResource), and rows are renormalised (+1e-10); only
vertices whose GT row sums to 1 within 1e-2 are scored. Callers average each metric per shape, then over shapes.
"""
from __future__ import annotations

import numpy as np

from services.data.augment import pose, random_local_rotations
from services.rig.rig import Rig

ZERO_BELOW = 1e-3
THRESHOLD = 0.15
THRESHOLD_MODELSRESOURCE = 0.35
GT_ROW_SUM_TOL = 1e-2
DEFORM_POSES = 10


def filter_prediction(pred: np.ndarray, threshold: float = THRESHOLD) -> np.ndarray:
    """(V, J) raw predicted weights -> (V, J) weights after the evaluator's zeroing and renormalisation."""
    w = np.asarray(pred, dtype=np.float64).copy()
    w[w < ZERO_BELOW] = 0.0
    w[w < threshold * w.max(axis=1, keepdims=True)] = 0.0
    return w / (w.sum(axis=1, keepdims=True) + 1e-10)


def skin_scores(pred: np.ndarray, gt: np.ndarray, threshold: float = THRESHOLD) -> dict[str, float]:
    """{'precision', 'recall' (fractions), 'l1' (per-vertex sum over joints, averaged)} for one shape.

    pred, gt: (V, J). Precision = |pred>0 & gt>0| / |pred>0|, recall = |pred>0 & gt>0| / |gt>0|, over the
    kept vertices.
    """
    pred = filter_prediction(pred, threshold)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"prediction {pred.shape} and GT {gt.shape} differ in shape")
    keep = np.abs(gt.sum(axis=1) - 1.0) < GT_ROW_SUM_TOL
    if not keep.any():
        raise ValueError("no GT row sums to 1 within 1e-2")
    p, g = pred[keep], gt[keep]
    hit = np.count_nonzero((p > 0) & (g > 0))
    return {
        "precision": float(hit / max(np.count_nonzero(p > 0), 1)),
        "recall": float(hit / max(np.count_nonzero(g > 0), 1)),
        "l1": float(np.abs(p - g).sum() / len(p)),
    }


def deformation_error(
    vertices: np.ndarray, pred: np.ndarray, rig: Rig, num_poses: int = DEFORM_POSES, seed: int = 0
) -> float:
    """Mean distance between vertices posed with the filtered prediction and with the GT weights of ``rig``.

    vertices (V, 3) and ``rig`` (with (V, J) GT weights) in the evaluation frame; pred (V, J). Pose k (k <
    num_poses) comes from ``random_local_rotations`` (every joint with probability 0.3, within ±60°) seeded with
    ``seed + k``, so every predictor meets the same poses. Vertices outside the GT row-sum filter are ignored.
    """
    weights = filter_prediction(pred).astype(np.float32)
    keep = np.abs(rig.weights.sum(axis=1) - 1.0) < GT_ROW_SUM_TOL
    pred_rig = Rig(rig.joints, rig.parents, rig.names, weights)
    errors = []
    for k in range(num_poses):
        quats = random_local_rotations(np.random.default_rng(seed + k), rig.num_joints)
        posed_gt, _ = pose(vertices, rig, quats)
        posed_pred, _ = pose(vertices, pred_rig, quats)
        errors.append(np.linalg.norm(posed_pred[keep] - posed_gt[keep], axis=1).mean())
    return float(np.mean(errors))
