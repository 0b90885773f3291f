"""2-D point tracks by pyramidal Lucas-Kanade, chained frame to frame, with a forward-backward check.

A track is dropped for good at the first frame where LK fails either way, where tracking back lands more than
``fb_threshold`` pixels from where it started, where the matched windows differ by more than ``max_residual`` grey
levels on average (LK can agree with itself both ways on a wrong match), or where the point leaves the image or
comes closer than ``inset`` pixels to the outline of the foreground mask: LK windows that straddle the edge see
the background too, and such tracks lag behind the object (on synthetic clips they drift three times as far as
tracks 8 pixels inside). The outline leaves out the mask's small enclosed holes (:func:`masks.fill_holes`), which
are as often parts of the object that look like the background, such as white teeth that GrabCut reads as
background. Measured from the outline, 145 of the benchmark crab's 174 tracks last its clip, where 21 did.
"""
from __future__ import annotations

from typing import Callable

import cv2
import numpy as np

from services.animation.masks import fill_holes

_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)


def track(frames: np.ndarray, start: np.ndarray, masks=None, *, fb_threshold: float = 1.0,
          window: int = 21, levels: int = 3, inset: float = 3.0, max_residual: float = 12.0,
          on_frame: Callable[[int], None] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """frames (T, H, W, 3) uint8 RGB; start (N, 2) pixel positions in frame 0; masks: None, or T entries each an
    (H, W) bool mask or None (no mask test on that frame); ``on_frame(t)`` is called after each step t (frame t
    to t + 1).

    Returns (tracks (T, N, 2) float32, valid (T, N) bool). Invalid entries hold the last valid position.
    """
    T, H, W = frames.shape[:3]
    N = len(start)
    gray = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames]
    depth = [None] * T if masks is None else [None if m is None else inner_distance(m) for m in masks]
    tracks = np.zeros((T, N, 2), np.float32)
    valid = np.zeros((T, N), bool)
    tracks[0] = start
    valid[0] = _inside(start, W, H) & (value_at(depth[0], start) >= inset if depth[0] is not None else True)
    params = dict(winSize=(window, window), maxLevel=levels, criteria=_CRITERIA)
    for t in range(T - 1):
        tracks[t + 1] = tracks[t]
        idx = np.nonzero(valid[t])[0]
        if len(idx):
            p0 = tracks[t, idx].reshape(-1, 1, 2)
            p1, st1, res = cv2.calcOpticalFlowPyrLK(gray[t], gray[t + 1], p0, None, **params)
            pb, st2, _ = cv2.calcOpticalFlowPyrLK(gray[t + 1], gray[t], p1, None, **params)
            p1, pb = p1.reshape(-1, 2), pb.reshape(-1, 2)
            ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (np.linalg.norm(pb - p0[:, 0], axis=1) < fb_threshold)
            ok &= _inside(p1, W, H) & (res.ravel() <= max_residual)
            if depth[t + 1] is not None:
                ok &= value_at(depth[t + 1], p1) >= inset
            tracks[t + 1, idx[ok]] = p1[ok]
            valid[t + 1, idx[ok]] = True
        if on_frame is not None:
            on_frame(t)
    return tracks, valid


def trackability(frame: np.ndarray, points: np.ndarray, block: int = 7) -> np.ndarray:
    """Shi-Tomasi score (smaller eigenvalue of the structure tensor) at points (N, 2) of frame (H, W, 3) -> (N,)."""
    return value_at(cv2.cornerMinEigenVal(cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY), block), points)


def aperture_metric(frames: np.ndarray, points: np.ndarray, block: int = 7, floor: float = 0.3) -> np.ndarray:
    """frames (T, H, W, 3) uint8 RGB, points (T, N, 2) pixels -> (T, N, 2, 2) float32 M: a track residual r is
    measured as M r, in full across the image's strongest gradient at the point (the structure tensor's first
    eigenvector over ``block`` pixels) and scaled by sqrt(l2 / l1), the eigenvalues' ratio, but not below ``floor``,
    along the other (``floor`` 1: the identity).

    LK pins a point on an edge only across it (the aperture problem). On the benchmark fox, the tracks' errors
    against the true projections were 3.6 px along the weaker direction and 1.3 px along the stronger one, and
    5.3 against 1.6 px where l2 / l1 < 0.05: the floor, 0.3, is about their ratio there.
    """
    T, N = points.shape[:2]
    out = np.empty((T, N, 2, 2), np.float32)
    for t in range(T):
        e = cv2.cornerEigenValsAndVecs(cv2.cvtColor(frames[t], cv2.COLOR_RGB2GRAY), block, 3)
        e = value_at(e, points[t])  # (N, 6): l1 >= l2, then the eigenvectors of l1 and of l2
        flat = e[:, 0] <= 1e-12  # no gradient in the block, no direction to prefer: the identity
        e[flat] = (1.0, 1.0, 1.0, 0.0, 0.0, 1.0)
        ratio = np.clip(e[:, 1] / e[:, 0], 0.0, 1.0)  # l1 > 1e-12 now; l2 may round below 0
        s = np.maximum(np.sqrt(ratio), floor)[:, None, None]
        strong, weak = e[:, 2:4], e[:, 4:6]
        out[t] = strong[:, :, None] * strong[:, None, :] + s * weak[:, :, None] * weak[:, None, :]
    return out


def value_at(image: np.ndarray, p: np.ndarray) -> np.ndarray:
    """image (H, W, ...) at the nearest pixels to points p (N, 2) -> (N, ...)."""
    H, W = image.shape[:2]
    x = np.clip(np.round(p[:, 0]).astype(int), 0, W - 1)
    y = np.clip(np.round(p[:, 1]).astype(int), 0, H - 1)
    return image[y, x]


def _inside(p: np.ndarray, W: int, H: int) -> np.ndarray:
    return (p[:, 0] >= 0) & (p[:, 0] <= W - 1) & (p[:, 1] >= 0) & (p[:, 1] <= H - 1)


def inner_distance(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool -> (H, W) float32 signed distance to the mask's outline in pixels, positive inside."""
    m = fill_holes(mask.astype(bool)).astype(np.uint8)
    return cv2.distanceTransform(m, cv2.DIST_L2, 3) - cv2.distanceTransform(1 - m, cv2.DIST_L2, 3)
