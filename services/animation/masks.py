"""Foreground masks of the animated object on any background.

Two methods: the paper's white-background rule (a pixel is background when all its channels exceed 0.95), and
GrabCut, whose colour models are seeded by a prior mask: the rendered rest-pose silhouette on the first frame, and
the previous frame's mask carried forward by optical flow on later frames. ``auto`` takes the white rule when the
frame border is white and GrabCut otherwise.
"""
from __future__ import annotations

from typing import Callable

import cv2
import numpy as np

from services.animation.flow import warp


def white_background(frames: np.ndarray, threshold: float = 0.95) -> np.ndarray:
    """frames (T, H, W, 3) uint8 -> (T, H, W) bool, True where some channel is at most threshold * 255."""
    return ~(frames > threshold * 255).all(axis=-1)


def border_is_white(frame: np.ndarray, threshold: float = 0.95, fraction: float = 0.9, width: int = 4) -> bool:
    """True when at least ``fraction`` of the pixels in a ``width``-pixel frame border pass the white rule."""
    b = np.concatenate([frame[:width].reshape(-1, 3), frame[-width:].reshape(-1, 3),
                        frame[:, :width].reshape(-1, 3), frame[:, -width:].reshape(-1, 3)])
    return bool((b > threshold * 255).all(axis=1).mean() >= fraction)


def grabcut_masks(frames: np.ndarray, seed: np.ndarray, backward_flow: np.ndarray | None = None, *,
                  iterations: int = 2, seed_band: float = 0.04, band: float = 0.02,
                  on_frame: Callable[[int], None] | None = None) -> np.ndarray:
    """GrabCut every frame from a trimap around a prior mask.

    frames (T, H, W, 3) uint8 RGB; seed (H, W) bool prior for frame 0; backward_flow (T-1, H, W, 2) from
    :func:`services.animation.flow.dense_flow` (``backward=True``), or None to reuse the previous mask as is;
    ``on_frame(t)`` is called after each frame.
    The unknown band of the trimap is ``seed_band`` (frame 0) or ``band`` (later frames) times the image diagonal
    on each side of the prior's boundary. Returns (T, H, W) bool.
    """
    T, H, W = frames.shape[:3]
    diag = float(np.hypot(H, W))
    out = np.zeros((T, H, W), dtype=bool)
    prior = seed.astype(bool)
    for t in range(T):
        if t > 0:
            prev = out[t - 1].astype(np.uint8)
            prior = (warp(prev, backward_flow[t - 1], nearest=True) if backward_flow is not None else prev) > 0
        r = max(1, int(round((seed_band if t == 0 else band) * diag)))
        out[t] = _grabcut(frames[t], prior, r, iterations)
        if on_frame is not None:
            on_frame(t)
    return out


def _grabcut(frame: np.ndarray, prior: np.ndarray, r: int, iterations: int) -> np.ndarray:
    if not prior.any():
        return prior.copy()
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    p = prior.astype(np.uint8)
    inner, outer = cv2.erode(p, k) > 0, cv2.dilate(p, k) > 0
    gc = np.where(prior, cv2.GC_PR_FGD, cv2.GC_PR_BGD).astype(np.uint8)
    gc[inner] = cv2.GC_FGD
    gc[~outer] = cv2.GC_BGD
    if not (gc == cv2.GC_BGD).any() or not inner.any():  # GrabCut needs both sure sides to fit its models
        return prior.copy()
    bgd, fgd = np.zeros((1, 65)), np.zeros((1, 65))
    cv2.grabCut(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR), gc, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
    return _drop_specks((gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD))


def _drop_specks(mask: np.ndarray, keep: float = 0.02) -> np.ndarray:
    """Remove connected components smaller than ``keep`` times the largest one."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 2:
        return mask
    area = stats[1:, cv2.CC_STAT_AREA]
    good = np.concatenate([[False], area >= keep * area.max()])
    return good[labels]


def foreground_masks(frames: np.ndarray, seed: np.ndarray, *, method: str = "auto",
                     backward_flow: np.ndarray | None = None,
                     on_frame: Callable[[int], None] | None = None) -> tuple[np.ndarray, str]:
    """(T, H, W) bool masks and the method used (``white`` or ``grabcut``); see the module docstring."""
    if method == "auto":
        method = "white" if border_is_white(frames[0]) else "grabcut"
    if method == "white":
        return np.stack([_drop_specks(m) for m in white_background(frames)]), method
    if method == "grabcut":
        return grabcut_masks(frames, seed, backward_flow, on_frame=on_frame), method
    raise ValueError(f"unknown mask method {method!r}")
