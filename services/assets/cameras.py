"""The Puppeteer paper's eight preset cameras (shared/reference/puppeteer_method.md §4.2) and their matrices.

They look at the origin from distance 2, with a 39.6° field of view (Blender's 50 mm lens on a 36 mm sensor), at a
mesh whose bounding box is centred on the origin with longest side 1. Puppeteer exports them from Blender (Z up,
front camera at (0, -2, 0)); here they are in the mesh/glTF frame (+Y up, the model's front facing +Z), which is the
image of Blender's frame under (x, y, z) -> (x, z, -y), the same map Blender's OBJ/glTF importers undo. So ``front``
is at (0, 0, 2), ``right`` at (2, 0, 0) (Blender's right view looks from +X) and the diagonals sit between them.

Conventions: camera frames are OpenGL's (the camera looks down its -Z, +Y up); pixel coordinates have x to the right
and y down from the top-left corner, pixel centres at half-integers; the field of view spans the larger image side
(Blender's automatic sensor fit), so square images have x_fov = y_fov = 39.6°.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.assets.normalize import ScaleShift, pc_bbox_frame

FOV = 2.0 * math.atan(18.0 / 50.0)  # 0.6911 rad
DISTANCE = 2.0
ZNEAR, ZFAR = 0.1, 100.0

_DIAG = DISTANCE / math.sqrt(2.0)
PRESET_POSITIONS = {
    "front": (0.0, 0.0, DISTANCE),
    "back": (0.0, 0.0, -DISTANCE),
    "left": (-DISTANCE, 0.0, 0.0),
    "right": (DISTANCE, 0.0, 0.0),
    "front_left": (-_DIAG, 0.0, _DIAG),
    "front_right": (_DIAG, 0.0, _DIAG),
    "back_left": (-_DIAG, 0.0, -_DIAG),
    "back_right": (_DIAG, 0.0, -_DIAG),
}


@dataclass(frozen=True)
class Camera:
    """A pinhole camera at ``position`` (3,) looking at ``target`` (3,) with world ``up`` (3,) in the mesh frame."""

    name: str
    position: tuple[float, float, float]
    target: tuple[float, float, float] = (0.0, 0.0, 0.0)
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    fov: float = FOV
    znear: float = ZNEAR
    zfar: float = ZFAR

    def pose(self) -> np.ndarray:
        """(4, 4) camera-to-world transform (columns: camera x, y, z axes and centre)."""
        eye, target, up = (np.asarray(v, dtype=np.float64) for v in (self.position, self.target, self.up))
        z = eye - target
        z /= np.linalg.norm(z)
        x = np.cross(up, z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        pose = np.eye(4)
        pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, y, z, eye
        return pose

    def view_matrix(self) -> np.ndarray:
        """(4, 4) world-to-camera transform, the inverse of :meth:`pose`."""
        pose = self.pose()
        view = np.eye(4)
        view[:3, :3] = pose[:3, :3].T
        view[:3, 3] = -pose[:3, :3].T @ pose[:3, 3]
        return view

    def focal_px(self, width: int, height: int) -> float:
        """Focal length in pixels for a width x height image (the fov spans the larger side)."""
        return 0.5 * max(width, height) / math.tan(0.5 * self.fov)

    def intrinsics(self, width: int, height: int) -> np.ndarray:
        """(3, 3) pixel intrinsics K: a point (x, y, z) in the camera frame lands on pixel K @ (x, -y, -z) / -z."""
        f = self.focal_px(width, height)
        return np.array([[f, 0.0, 0.5 * width], [0.0, f, 0.5 * height], [0.0, 0.0, 1.0]])

    def projection_matrix(self, width: int, height: int) -> np.ndarray:
        """(4, 4) OpenGL clip-space projection (NDC x, y, z in [-1, 1], y up) for a width x height image."""
        f = self.focal_px(width, height)
        n, far = self.znear, self.zfar
        return np.array(
            [
                [2.0 * f / width, 0.0, 0.0, 0.0],
                [0.0, 2.0 * f / height, 0.0, 0.0],
                [0.0, 0.0, (far + n) / (n - far), 2.0 * far * n / (n - far)],
                [0.0, 0.0, -1.0, 0.0],
            ]
        )

    def project(self, points: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """points (N, 3) in the mesh frame -> (pixels (N, 2) as (x right, y down), depth (N,) along the view axis)."""
        p = np.asarray(points, dtype=np.float64)
        cam = p @ self.view_matrix()[:3, :3].T + self.view_matrix()[:3, 3]
        depth = -cam[:, 2]
        f = self.focal_px(width, height)
        px = np.stack([0.5 * width + f * cam[:, 0] / depth, 0.5 * height - f * cam[:, 1] / depth], axis=1)
        return px, depth


PRESETS = {name: Camera(name, pos) for name, pos in PRESET_POSITIONS.items()}


def camera_frame(vertices: np.ndarray) -> ScaleShift:
    """The transform into the frame the presets expect, for mesh vertices (V, 3): bounding-box centre to the origin,
    longest side to 1 (Puppeteer's animation normalisation; joints get the same transform)."""
    return pc_bbox_frame(vertices, eps=0.0)


def preset(name: str) -> Camera:
    """One of :data:`PRESETS` by name (front, back, left, right, front_left, front_right, back_left, back_right)."""
    try:
        return PRESETS[name]
    except KeyError:
        raise KeyError(f"unknown camera {name!r}; presets are {sorted(PRESETS)}") from None
