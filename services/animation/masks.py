"""Foreground masks of the animated object on any background.

Three methods, all seeded by the rendered rest-pose silhouette where they need a prior:

* ``white``: the paper's rule, a pixel is background when all its channels exceed 0.95;
* ``static``: for a fixed camera, the first frame is the background outside the (dilated) rendered silhouette:
  there a pixel is foreground where it differs from frame 0 by more than the video's noise; inside that hole,
  where frame 0 shows the object, GrabCut decides from colour models fitted to the pixels the difference has
  decided, with the previous mask carried forward by optical flow as the prior;
* ``grabcut``: GrabCut on every frame from a trimap around the previous mask carried forward by flow (frame 0:
  around the silhouette); for moving cameras.

``auto`` takes ``white`` when the frame border is white, ``static`` when the border stays still over the clip,
and ``grabcut`` otherwise.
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
    cv2.setRNGSeed(0)  # GrabCut's k-means starts from OpenCV's global RNG: unseeded, masks depend on what ran before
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


def choose_method(frames: np.ndarray) -> str:
    """``white``, ``static`` or ``grabcut`` for frames (T, H, W, 3), as ``auto`` picks."""
    if border_is_white(frames[0]):
        return "white"
    return "static" if camera_is_static(frames) else "grabcut"


def camera_is_static(frames: np.ndarray, width: int = 8, tolerance: float = 6.0) -> bool:
    """True when the frame border (``width`` pixels) differs from the first frame's by at most ``tolerance`` grey
    levels (median over the border) in every frame."""
    g = frames.astype(np.int16).mean(axis=-1)
    border = np.ones(g.shape[1:], bool)
    border[width:-width, width:-width] = False
    return bool(max(np.median(np.abs(g[t][border] - g[0][border])) for t in range(len(g))) <= tolerance)


def static_masks(frames: np.ndarray, seed: np.ndarray, backward_flow: np.ndarray | None = None, *,
                 margin: float = 0.02, iterations: int = 1,
                 on_frame: Callable[[int], None] | None = None) -> np.ndarray:
    """Background subtraction against the first frame, with GrabCut where the background is unknown.

    frames (T, H, W, 3) uint8 RGB; seed (H, W) bool rendered silhouette for frame 0; backward_flow (T-1, H, W, 2)
    or None. The seed dilated by ``margin`` (fraction of the image diagonal) is where frame 0 does not show the
    background. Elsewhere a pixel is foreground when it differs from frame 0 by more than the video's noise;
    inside that hole GrabCut decides, on a crop around it, from a trimap: sure background and foreground where
    the difference decides outside the hole, and inside it the previous mask carried forward by flow as the
    probable side. A second pass decides by difference, on frames after the first, the hole pixels that at least
    a fifth of the frames showed uncovered. ``on_frame(t)`` is called after each frame of the first pass.
    Returns (T, H, W) bool.
    """
    cv2.setRNGSeed(0)  # as in grabcut_masks
    T, H, W = frames.shape[:3]
    r = max(1, int(round(margin * np.hypot(H, W))))
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    hole = cv2.dilate(seed.astype(np.uint8), disc) > 0
    ref = frames[0].astype(np.int16)
    diff = np.stack([cv2.GaussianBlur(np.abs(f.astype(np.int16) - ref).max(axis=-1).astype(np.float32), (3, 3), 0)
                     for f in frames])
    noise = float(np.median(diff[1:, ~hole])) if T > 1 else 0.0
    thr = max(18.0, 4.0 * noise + 8.0)
    ys, xs = np.nonzero(cv2.dilate(hole.astype(np.uint8), disc))
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1  # crop: the hole and a ring of known pixels
    out = np.zeros((T, H, W), bool)
    k = np.ones((3, 3), np.uint8)
    for t in range(T):
        prior = seed if t == 0 else (warp(out[t - 1].astype(np.uint8), backward_flow[t - 1], nearest=True) > 0
                                     if backward_flow is not None else out[t - 1])
        moved = diff[t] > thr
        gc = np.where(moved, cv2.GC_FGD, cv2.GC_BGD).astype(np.uint8)
        gc[hole] = np.where(prior[hole], cv2.GC_PR_FGD, cv2.GC_PR_BGD)
        crop = gc[y0:y1, x0:x1]
        if (crop == cv2.GC_BGD).any() and ((crop == cv2.GC_FGD) | (crop == cv2.GC_PR_FGD)).any():
            bgd, fgd = np.zeros((1, 65)), np.zeros((1, 65))
            cv2.grabCut(cv2.cvtColor(np.ascontiguousarray(frames[t, y0:y1, x0:x1]), cv2.COLOR_RGB2BGR), crop, None,
                        bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
            gc[y0:y1, x0:x1] = crop
        out[t] = _clean((gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD))
        if on_frame is not None:
            on_frame(t)
    # Second pass: where the object moved away at some frame, that frame showed the background behind it: average
    # those views into a background plate for the hole, and decide those pixels by difference as well.
    clear = np.stack([cv2.dilate(m.astype(np.uint8), k, iterations=2) == 0 for m in out]) & hole
    seen = clear.sum(axis=0)
    plate = (frames.astype(np.float32) * clear[..., None]).sum(axis=0) / np.maximum(seen, 1)[..., None]
    revealed = seen >= max(2, 0.2 * T)  # a plate from a few views would carry every miss of the first pass
    for t in range(1, T):  # frame 0 shows the object over the whole hole
        d = cv2.GaussianBlur(np.abs(frames[t].astype(np.float32) - plate).max(axis=-1), (3, 3), 0)
        out[t] = _clean(np.where(revealed, d > thr, out[t]))
    return out


def fill_holes(mask: np.ndarray, fraction: float = 0.05) -> np.ndarray:
    """Fill the background components that do not touch the image border and are smaller than ``fraction`` of
    the mask's area: under the white rule, white or highlighted parts of the object (an eye, a belly) read as
    background, and their holes would put false edges inside the silhouette. The tracks' edge test measures from
    this outline under every method (:func:`services.animation.tracks.inner_distance`)."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats((~mask).astype(np.uint8), connectivity=4)
    border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    small = stats[:, cv2.CC_STAT_AREA] < fraction * mask.sum()
    small[border] = False
    small[0] = False  # label 0 is the mask itself
    return mask | small[labels]


def _clean(mask: np.ndarray) -> np.ndarray:
    """Morphological opening then closing (3 x 3), then :func:`_drop_specks`."""
    k = np.ones((3, 3), np.uint8)
    m = cv2.morphologyEx(cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, k), cv2.MORPH_CLOSE, k) > 0
    return _drop_specks(m)


def foreground_masks(frames: np.ndarray, seed: np.ndarray, *, method: str = "auto",
                     backward_flow: np.ndarray | None = None,
                     on_frame: Callable[[int], None] | None = None) -> tuple[np.ndarray, str]:
    """(T, H, W) bool masks and the method used (``white``, ``static`` or ``grabcut``); see the module docstring."""
    if method == "auto":
        method = choose_method(frames)
    if method == "static":
        return static_masks(frames, seed, backward_flow, on_frame=on_frame), method
    if method == "white":
        return np.stack([fill_holes(_drop_specks(m)) for m in white_background(frames)]), method
    if method == "grabcut":
        return grabcut_masks(frames, seed, backward_flow, on_frame=on_frame), method
    raise ValueError(f"unknown mask method {method!r}")
