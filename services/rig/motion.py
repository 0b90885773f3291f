"""A motion clip for a Rig: per-frame local joint rotations plus root displacement, sampled at a fixed rate."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Motion:
    """``rotations`` (T, J, 4) unit quaternions **xyzw** (glTF order), each joint's rotation relative to its
    parent on top of the rest pose (rest rotations are identity, see :mod:`services.rig.rig`);
    ``root_translation`` (T, 3) displacement of the root from its rest position, in the mesh frame;
    ``fps`` frames per second; frame t is at time ``t / fps``."""

    rotations: np.ndarray
    root_translation: np.ndarray
    fps: float
    name: str = "motion"

    def __post_init__(self) -> None:
        self.rotations = np.asarray(self.rotations, dtype=np.float32)
        self.root_translation = np.asarray(self.root_translation, dtype=np.float32).reshape(-1, 3)
        if self.rotations.ndim != 3 or self.rotations.shape[2] != 4:
            raise ValueError(f"rotations must be (T, J, 4), got {self.rotations.shape}")
        if self.root_translation.shape[0] != self.rotations.shape[0]:
            raise ValueError("rotations and root_translation disagree on the frame count")
        if not self.fps > 0:
            raise ValueError("fps must be positive")
        norms = np.linalg.norm(self.rotations, axis=-1, keepdims=True)
        if not np.all(np.isfinite(norms)) or (norms < 1e-6).any():
            raise ValueError("rotations contain NaN or zero quaternions")
        self.rotations = self.rotations / norms

    @property
    def num_frames(self) -> int:
        return int(self.rotations.shape[0])

    @property
    def times(self) -> np.ndarray:
        return np.arange(self.num_frames, dtype=np.float32) / np.float32(self.fps)

    @classmethod
    def rest(cls, num_frames: int, num_joints: int, fps: float, name: str = "rest") -> "Motion":
        q = np.zeros((num_frames, num_joints, 4), dtype=np.float32)
        q[..., 3] = 1.0
        return cls(q, np.zeros((num_frames, 3), dtype=np.float32), fps, name)
