"""The paper's coordinate frames as small invertible transforms, and seeded surface sampling.

Puppeteer (method notes §2.1, §3.1) uses two frames, both a uniform scale about a bbox centre:

- **unit cube** (encoder input): centre at the bbox midpoint, scale so that max |coord| = 0.9995;
- **point-cloud bbox frame** (joints, metrics): centre at the bbox midpoint, divide by the longest bbox side
  + 1e-5, giving [-0.5, 0.5].

The skinning data prep chains them: ``unit_cube(vertices).then(pc_bbox_frame(points_in_unit_cube))``, and
outputs come back with :meth:`ScaleShift.invert`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from services.assets.errors import AssetError
from services.rig.rig import Rig


@dataclass(frozen=True)
class ScaleShift:
    """``x' = (x - center) * scale`` with ``center`` (3,) float64 and ``scale`` > 0."""

    center: np.ndarray
    scale: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", np.asarray(self.center, dtype=np.float64).reshape(3))
        object.__setattr__(self, "scale", float(self.scale))
        if not (np.isfinite(self.scale) and self.scale > 0 and np.all(np.isfinite(self.center))):
            raise ValueError(f"ScaleShift needs a finite positive scale and finite centre, got {self.scale}")

    def apply(self, points) -> np.ndarray:
        """(..., 3) points -> (..., 3) float64 points in the new frame."""
        return (np.asarray(points, dtype=np.float64) - self.center) * self.scale

    def invert(self, points) -> np.ndarray:
        """(..., 3) points in the new frame -> (..., 3) float64 points in the original frame."""
        return np.asarray(points, dtype=np.float64) / self.scale + self.center

    def apply_rig(self, rig: Rig) -> Rig:
        """A copy of ``rig`` with its joints mapped into the new frame (weights and tree unchanged)."""
        return Rig(self.apply(rig.joints), rig.parents.copy(), list(rig.names),
                   None if rig.weights is None else rig.weights.copy(), dict(rig.meta))

    def invert_rig(self, rig: Rig) -> Rig:
        """A copy of ``rig`` with its joints mapped back to the original frame."""
        return Rig(self.invert(rig.joints), rig.parents.copy(), list(rig.names),
                   None if rig.weights is None else rig.weights.copy(), dict(rig.meta))

    def then(self, other: "ScaleShift") -> "ScaleShift":
        """The transform that applies ``self`` and then ``other``."""
        return ScaleShift(self.center + other.center / self.scale, self.scale * other.scale)


def _bbox(points) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0:
        raise AssetError("mesh_empty", "cannot normalise an empty point set")
    if not np.all(np.isfinite(p)):
        raise AssetError("mesh_non_finite", "cannot normalise points with NaN or Inf coordinates")
    return p.min(axis=0), p.max(axis=0)


def unit_cube(points, max_abs: float = 0.9995) -> ScaleShift:
    """Centre (N, 3) ``points`` at their bbox midpoint and scale so that max |coord| = ``max_abs``."""
    lo, hi = _bbox(points)
    center = (lo + hi) / 2
    extent = float(np.max(hi - center))
    if extent <= 0:
        raise AssetError("mesh_degenerate", "all points coincide: the unit-cube scale is undefined")
    return ScaleShift(center, max_abs / extent)


def pc_bbox_frame(points, eps: float = 1e-5) -> ScaleShift:
    """Centre (N, 3) ``points`` at their bbox midpoint and divide by the longest bbox side + ``eps``."""
    lo, hi = _bbox(points)
    return ScaleShift((lo + hi) / 2, 1.0 / (float(np.max(hi - lo)) + eps))


def sample_surface(mesh: trimesh.Trimesh, count: int = 8192,
                   seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Area-uniform samples on ``mesh``: points (N, 3) float32, their face normals (N, 3) float32, face ids (N,).

    Deterministic for a given ``seed``. Faces of zero area are never sampled.
    """
    if len(mesh.faces) == 0 or not mesh.area > 0:
        raise AssetError("mesh_degenerate", "cannot sample a surface of zero area")
    points, face_index = trimesh.sample.sample_surface(mesh, count, seed=seed)
    normals = mesh.face_normals[face_index]
    return points.astype(np.float32), normals.astype(np.float32), np.asarray(face_index, dtype=np.int64)
