"""Dense optical flow between consecutive frames with OpenCV DIS, and warping of images or masks by a flow."""
from __future__ import annotations

from typing import Callable

import cv2
import numpy as np


def dense_flow(frames: np.ndarray, *, backward: bool = False, preset: int = cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
               on_frame: Callable[[int], None] | None = None) -> np.ndarray:
    """frames (T, H, W, 3) uint8 RGB -> (T-1, H, W, 2) float32 pixel displacement.

    Forward: flow[t] maps frame t to t+1 (x_t + flow[t](x_t) = x_{t+1}). Backward: flow[t] maps frame t+1 to t.
    ``on_frame(t)`` is called after each pair.
    """
    dis = cv2.DISOpticalFlow_create(preset)
    gray = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames]
    pairs = zip(gray[1:], gray[:-1]) if backward else zip(gray[:-1], gray[1:])
    out = []
    for t, (a, b) in enumerate(pairs):
        out.append(dis.calc(a, b, None))
        if on_frame is not None:
            on_frame(t)
    h, w = frames.shape[1:3]
    return np.stack(out) if out else np.zeros((0, h, w, 2), np.float32)


def warp(image: np.ndarray, flow: np.ndarray, *, nearest: bool = False) -> np.ndarray:
    """Pull-warp: out(x) = image(x + flow(x)). image (H, W[, C]); flow (H, W, 2) float32."""
    h, w = flow.shape[:2]
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    return cv2.remap(image, gx + flow[..., 0], gy + flow[..., 1], interp, borderMode=cv2.BORDER_REPLICATE)
