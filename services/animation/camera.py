"""Pinhole camera in torch: OpenCV axes (x right, y down, z forward), pixel coordinates with (0, 0) at the centre
of the top-left pixel. The field of view spans the longer image side (Blender's automatic sensor fit)."""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import torch

from services.assets import cameras as presets


@dataclass(frozen=True)
class Camera:
    """``rotation`` (3, 3) and ``translation`` (3,) map world points to camera coordinates: x_c = R x_w + t."""

    rotation: np.ndarray
    translation: np.ndarray
    fov: float
    width: int
    height: int
    name: str = ""

    @property
    def focal(self) -> float:
        """Focal length in pixels."""
        return 0.5 * max(self.width, self.height) / math.tan(0.5 * self.fov)

    @property
    def principal(self) -> tuple[float, float]:
        return (0.5 * self.width - 0.5, 0.5 * self.height - 0.5)

    @property
    def centre(self) -> np.ndarray:
        """(3,) camera centre in world coordinates."""
        return -self.rotation.T @ self.translation

    def resized(self, width: int, height: int) -> "Camera":
        """The same view at another resolution (same aspect ratio assumed)."""
        return replace(self, width=int(width), height=int(height))

    def project(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """points (..., 3) world -> (uv (..., 2) pixels, depth (...,))."""
        R = torch.as_tensor(self.rotation, dtype=points.dtype)
        t = torch.as_tensor(self.translation, dtype=points.dtype)
        return project(points, R, t, torch.tensor(self.focal, dtype=points.dtype),
                       torch.tensor(self.principal, dtype=points.dtype))


def project(
    points: torch.Tensor, R: torch.Tensor, t: torch.Tensor, focal: torch.Tensor, principal: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Differentiable pinhole projection.

    points (..., 3) world; R (3, 3); t (3,); focal () pixels; principal (2,) pixels.
    Returns (uv (..., 2) pixels, depth (...,)); depth is clamped at 1e-4 before the division.
    """
    pc = points @ R.T + t
    z = pc[..., 2]
    uv = focal * pc[..., :2] / z.clamp_min(1e-4).unsqueeze(-1) + principal
    return uv, z


def from_preset(camera: "str | presets.Camera", width: int, height: int) -> Camera:
    """One of the paper's preset cameras (:mod:`services.assets.cameras`, OpenGL axes) as a :class:`Camera`."""
    cam = presets.preset(camera) if isinstance(camera, str) else camera
    view = cam.view_matrix()
    flip = np.diag([1.0, -1.0, -1.0])  # OpenGL (y up, looking down -z) to OpenCV (y down, looking down +z)
    return Camera(flip @ view[:3, :3], flip @ view[:3, 3], float(cam.fov), int(width), int(height), cam.name)


def look_at(eye, target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), *, fov: float, width: int, height: int,
            name: str = "") -> Camera:
    """Camera at ``eye`` looking at ``target`` with ``up`` pointing up in the image."""
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-8:
        raise ValueError("up is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return Camera(R, -R @ eye, float(fov), int(width), int(height), name)
