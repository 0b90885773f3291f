"""Textured pyrender frames of a posed mesh sequence seen by one camera (for previews and synthetic clips).

The scene, lights and headless EGL set-up are :mod:`services.assets.preview`'s, so animated frames look like the
first-frame renders a user gives a video generator.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
import trimesh

from services.animation.camera import Camera
from services.assets import cameras as presets
from services.assets import preview


def preset_of(camera: Camera) -> presets.Camera:
    """The look-at camera of :mod:`services.assets.cameras` with the same pose and field of view."""
    forward, down = camera.rotation[2], camera.rotation[1]
    c = camera.centre
    return presets.Camera(camera.name or "camera", tuple(c), tuple(c + forward), tuple(-down), camera.fov)


def render_frames(mesh: trimesh.Trimesh, posed: np.ndarray, camera: Camera,
                  on_frame: Callable[[int], None] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """mesh: faces and visuals (vertices are replaced); posed (T, V, 3) vertices in the camera's world frame;
    ``on_frame(t)`` is called after each frame.

    Returns (frames (T, H, W, 3) uint8 RGB on white, silhouettes (T, H, W) bool).
    """
    cam = preset_of(camera)
    W, H = camera.width, camera.height
    renderer = preview.pyrender.OffscreenRenderer(W, H)
    frames, sils = [], []
    try:
        for i, X in enumerate(posed):
            m = mesh.copy()
            m.vertices = np.asarray(X, dtype=np.float64)
            pm = preview.pyrender_mesh(m, smooth=True)  # one primitive per material
            for primitive in pm.primitives:  # fins and leaves are often single planes: draw both sides
                primitive.material.doubleSided = True
            color, depth = preview._render(renderer, [pm], cam, W, H)
            frames.append(color)
            sils.append(depth > 0)
            if on_frame is not None:
                on_frame(i)
    finally:
        renderer.delete()
    return np.stack(frames), np.stack(sils)
