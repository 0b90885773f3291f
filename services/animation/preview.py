"""The preview MP4: the input video and our render of the fitted motion side by side, at the motion's rate."""
from __future__ import annotations

from typing import Callable

import cv2
import numpy as np

from services.animation.camera import from_preset
from services.animation.deform import pose_mesh
from services.animation.render import render_frames
from services.animation.video import read_clip, write_video
from services.assets import cameras as presets
from services.assets.cameras import camera_frame
from services.rig.motion import Motion
from services.rig.rig import Rig


def camera_of(report_camera: dict, width: int, height: int):
    """The camera :func:`services.animation.animate.animate` used, from its report's ``camera`` entry."""
    look = presets.Camera(report_camera.get("preset", "camera"), tuple(report_camera["position"]),
                          tuple(report_camera["target"]), tuple(report_camera["up"]),
                          float(np.radians(report_camera["fov_deg"])))
    return from_preset(look, width, height)


def side_by_side(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """(T, H, W, 3) and (T, H2, W2, 3) uint8 -> (T, H, W + W2 * H / H2, 3): right scaled to left's height."""
    H = left.shape[1]
    scale = H / right.shape[1]
    size = (max(1, round(right.shape[2] * scale)), H)
    right = np.stack([cv2.resize(f, size, interpolation=cv2.INTER_AREA) for f in right]) if scale != 1 else right
    return np.concatenate([left, right], axis=2)


def write_preview(path, mesh, rig: Rig, motion: Motion, video_path, report_camera: dict, *,
                  max_seconds: float = 5.0, side: int = 512, on_frame: Callable[[int], None] | None = None) -> dict:
    """Render ``motion`` of the mesh (its own frame, as ``animate`` takes it) with the camera from the animate
    report and write it beside the video, resampled to the motion's rate, as an H.264 MP4 at ``path``;
    ``on_frame(t)`` is called after each rendered frame. Returns {"frames", "width", "height"}."""
    clip = read_clip(video_path, fps=motion.fps, max_seconds=max_seconds, max_side=side)
    T = min(clip.num_frames, motion.num_frames)
    H, W = clip.frames.shape[1:3]
    shift = camera_frame(np.asarray(mesh.vertices))
    V = shift.apply(mesh.vertices).astype(np.float32)
    posed, _ = pose_mesh(V, rig.weights, shift.apply(rig.joints), rig.parents, motion.rotations[:T],
                         motion.root_translation[:T] * shift.scale)
    normalised = mesh.copy()
    normalised.vertices = V
    ours, _ = render_frames(normalised, posed, camera_of(report_camera, W, H), on_frame)
    both = side_by_side(clip.frames[:T], ours)
    write_video(path, both, motion.fps)
    return {"frames": int(T), "width": int(both.shape[2]), "height": int(both.shape[1])}
