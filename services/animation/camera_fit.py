"""Camera for a video: pick the preset whose rest-pose silhouette best matches the first frame, then refine the
camera's position (distance and offset) and field of view to maximise the silhouette IoU with that frame's mask.
"""
from __future__ import annotations

import math
from dataclasses import replace
from typing import Callable

import cv2
import numpy as np
import torch

from services.animation import raster
from services.animation.camera import Camera, from_preset
from services.animation.masks import border_is_white, grabcut_masks, white_background
from services.assets.cameras import PRESETS


def choose_preset(frame: np.ndarray, vertices: np.ndarray, faces: np.ndarray, method: str = "auto",
                  on_step: Callable[[], None] | None = None) -> tuple[str, dict[str, float], np.ndarray]:
    """The preset whose silhouette of the rest mesh (V, 3), (F, 3) overlaps the first frame's mask the most.

    The mask is the white rule on a white border (``method`` "auto" or "white"), else GrabCut seeded by each
    preset's silhouette. Returns (name, {preset: IoU}, the chosen preset's mask (H, W) bool). Mirror-image views
    (front/back) of a symmetric object tie on silhouettes; the first of equal scores wins, in
    :data:`services.assets.cameras.PRESETS` order. ``on_step()`` is called after each preset.
    """
    H, W = frame.shape[:2]
    white = method == "white" or (method == "auto" and border_is_white(frame))
    fixed = white_background(frame[None])[0] if white else None
    scores, masks = {}, {}
    for name in PRESETS:
        cam = from_preset(name, W, H)
        if white:
            masks[name] = fixed
        else:
            with torch.no_grad():
                uv, _ = cam.project(torch.as_tensor(vertices, dtype=torch.float32))
            masks[name] = grabcut_masks(frame[None], raster.silhouette(uv.numpy(), faces, W, H))[0]
        scores[name] = silhouette_iou(cam, vertices, faces, masks[name])
        if on_step is not None:
            on_step()
    best = max(scores, key=scores.get)
    return best, scores, masks[best]


def refine(camera: Camera, vertices: np.ndarray, faces: np.ndarray, mask: np.ndarray, *, side: int = 256,
           steps=(0.02, 0.02, 0.08, 0.03), min_step: float = 1 / 16, max_evals: int = 120,
           on_step: Callable[[], None] | None = None) -> tuple[Camera, dict]:
    """Move the camera (x, y offset and distance along its axes) and scale its focal length to maximise the IoU
    of the rest mesh's silhouette (vertices (V, 3), faces (F, 3)) with the frame-0 ``mask`` (H, W) bool.

    A compass search on the hard IoU at ``side`` pixels: try each parameter up and down by its step, keep any
    improvement, halve all steps when none helps, down to ``min_step`` of the first steps. ``on_step()`` is called
    after each evaluation. Returns (camera, info).
    """
    scale = side / max(camera.width, camera.height)
    size = (max(1, round(camera.width * scale)), max(1, round(camera.height * scale)))
    small_mask = cv2.resize(mask.astype(np.float32), size, interpolation=cv2.INTER_AREA) >= 0.5
    base = camera.resized(*size)

    def make(p):  # p = (offset x, offset y, distance, log focal scale); offsets and distance in camera axes
        fov = 2.0 * math.atan(math.tan(0.5 * base.fov) / math.exp(p[3]))
        return replace(base, translation=base.translation - np.asarray(p[:3]), fov=fov)

    p, best = np.zeros(4), silhouette_iou(base, vertices, faces, small_mask)
    start, step, evals = best, np.asarray(steps, dtype=np.float64), 1
    while evals < max_evals and step[0] >= steps[0] * min_step:
        improved = False
        for i in range(4):
            for sign in (1.0, -1.0):
                q = p.copy()
                q[i] += sign * step[i]
                score = silhouette_iou(make(q), vertices, faces, small_mask)
                evals += 1
                if on_step is not None:
                    on_step()
                if score > best:
                    p, best, improved = q, score, True
                    break
        if not improved:
            step /= 2
    refined = replace(make(p), width=camera.width, height=camera.height)
    info = {"offset": p[:3].tolist(), "fov_deg": math.degrees(refined.fov), "iou_before": start, "iou_after": best,
            "evaluations": evals}
    return refined, info


def silhouette_iou(camera: Camera, vertices: np.ndarray, faces: np.ndarray, mask: np.ndarray) -> float:
    """IoU of the mesh's hard silhouette seen by ``camera`` and ``mask`` (H, W) bool at the camera's size."""
    with torch.no_grad():
        uv, _ = camera.project(torch.as_tensor(vertices, dtype=torch.float32))
    sil = raster.silhouette(uv.numpy(), faces, camera.width, camera.height)
    return float((sil & mask).sum() / max((sil | mask).sum(), 1))
