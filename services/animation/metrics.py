"""Accuracy figures of a recovered motion: joint position error, silhouette IoU, jitter."""
from __future__ import annotations

import numpy as np


def joint_error_pct(pred: np.ndarray, gt: np.ndarray, diagonal: float) -> float:
    """pred, gt (T, J, 3) posed joints -> mean Euclidean error in percent of ``diagonal`` (the rest bbox's)."""
    return float(np.linalg.norm(pred - gt, axis=-1).mean() / diagonal * 100.0)


def depth_error_pct(pred: np.ndarray, gt: np.ndarray, diagonal: float, rotation: np.ndarray) -> float:
    """The depth part of :func:`joint_error_pct`: mean |error along the viewing axis| in percent of ``diagonal``;
    rotation (3, 3) world-to-camera, its last row the viewing axis. One view cannot pin depth: this is the part
    of the error a monocular fit is least sure of."""
    return float(np.abs((pred - gt) @ rotation[2]).mean() / diagonal * 100.0)


def iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a, b (T, H, W) bool -> (T,) intersection over union (1 where both are empty)."""
    inter = (a & b).sum(axis=(1, 2))
    union = (a | b).sum(axis=(1, 2))
    return np.where(union > 0, inter / np.maximum(union, 1), 1.0)


def jitter_ratio(pred: np.ndarray, gt: np.ndarray, floor: float = 0.0) -> float:
    """pred, gt (T, J, 3) -> mean |second difference| of pred over that of gt (1 = as smooth as the truth);
    ``floor`` is added to both, so that a still truth does not make any noise infinite."""
    return float((_acceleration(pred) + floor) / max(_acceleration(gt) + floor, 1e-12))


def _acceleration(x: np.ndarray) -> float:
    return float(np.linalg.norm(x[2:] - 2 * x[1:-1] + x[:-2], axis=-1).mean())
