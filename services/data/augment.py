"""Pose augmentation as in the Puppeteer paper: with probability 0.5 a shape is re-posed, each joint then rotated
with probability 0.3 by an angle within [-60°, 60°] about a random axis. The mesh follows by LBS, the joints by FK
(:mod:`services.rig.kinematics`); the posed shape becomes the new rest pose (identity rest rotations)."""
from __future__ import annotations

import numpy as np
import torch

from services.rig.kinematics import pose_vertices
from services.rig.rig import Rig

P_APPLY = 0.5
P_JOINT = 0.3
MAX_ANGLE_DEG = 60.0


def random_local_rotations(
    rng: np.random.Generator, num_joints: int, p_joint: float = P_JOINT, max_angle_deg: float = MAX_ANGLE_DEG
) -> np.ndarray:
    """(J, 4) xyzw unit quaternions: each joint, with probability ``p_joint``, turns about a uniformly random axis by
    an angle uniform in [-max_angle_deg, max_angle_deg]; the others stay identity."""
    axis = rng.normal(size=(num_joints, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True).clip(1e-12)
    angle = np.deg2rad(rng.uniform(-max_angle_deg, max_angle_deg, size=num_joints))
    angle *= rng.random(num_joints) < p_joint
    half = angle[:, None] / 2
    return np.concatenate([axis * np.sin(half), np.cos(half)], axis=1).astype(np.float32)


def pose(vertices: np.ndarray, rig: Rig, quaternions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) rest vertices posed by (J, 4) local xyzw rotations (root kept in place) with the rig's weights.

    Returns (posed vertices (V, 3), posed joints (J, 3)), float32.
    """
    verts, joints = pose_vertices(
        torch.as_tensor(np.asarray(vertices, dtype=np.float32)),
        torch.as_tensor(rig.weights),
        torch.as_tensor(rig.joints),
        rig.parents.tolist(),
        torch.as_tensor(quaternions, dtype=torch.float32),
        torch.zeros(3),
    )
    return verts.numpy(), joints.numpy()


def augment_pose(
    vertices: np.ndarray,
    rig: Rig,
    rng: np.random.Generator,
    p_apply: float = P_APPLY,
    p_joint: float = P_JOINT,
    max_angle_deg: float = MAX_ANGLE_DEG,
) -> tuple[np.ndarray, Rig]:
    """Paper pose augmentation of one shape: (V, 3) vertices and a Rig with weights -> (vertices', Rig').

    With probability 1 - p_apply the inputs come back unchanged; otherwise the returned Rig has the posed joints
    (same parents, names and weights) and ``meta['augmented_pose']`` holds the (J, 4) quaternions used.
    """
    if rig.weights is None:
        raise ValueError("pose augmentation needs skin weights")
    if rng.random() >= p_apply:
        return vertices, rig
    quats = random_local_rotations(rng, rig.num_joints, p_joint, max_angle_deg)
    posed_verts, posed_joints = pose(vertices, rig, quats)
    meta = dict(rig.meta, augmented_pose=quats)
    return posed_verts, Rig(posed_joints, rig.parents.copy(), list(rig.names), rig.weights, meta)
