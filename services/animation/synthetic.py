"""Synthetic clips with a known motion: a procedural rigged tube, a smooth test motion, and an OpenCV renderer.

The renderer (painter's algorithm, flat Lambert shading, a procedural checker albedo) needs no OpenGL, so tests
can make clips anywhere; the benchmark renders real assets with pyrender instead.
"""
from __future__ import annotations

import cv2
import numpy as np
import torch
from scipy.spatial.transform import Rotation

from services.animation import raster
from services.animation.camera import Camera
from services.rig.motion import Motion
from services.rig.rig import Rig


def tube(bones: int = 3, rings: int = 48, segments: int = 24,
         radius: float = 0.09) -> tuple[np.ndarray, np.ndarray, Rig]:
    """A tapering tube along x, length 1, with an elliptic section, skinned to a chain of ``bones`` bones.

    Returns (vertices (V, 3), faces (F, 3), rig with bones + 1 joints, the last a leaf at the tip).
    """
    x = np.linspace(-0.5, 0.5, rings)
    r = radius * (1.15 - 0.6 * (x + 0.5)) * (1 + 0.15 * np.sin(6 * np.pi * x))
    a = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([np.repeat(x, segments), np.outer(r, np.cos(a)).ravel(), 0.7 * np.outer(r, np.sin(a)).ravel()], 1)
    vertices = np.concatenate([ring, [[-0.5, 0, 0], [0.5, 0, 0]]]).astype(np.float32)
    faces = []
    for i in range(rings - 1):
        for j in range(segments):
            a0, a1 = i * segments + j, i * segments + (j + 1) % segments
            b0, b1 = a0 + segments, a1 + segments
            faces += [[a0, b0, a1], [a1, b0, b1]]
    cap0, cap1 = rings * segments, rings * segments + 1
    last = (rings - 1) * segments
    for j in range(segments):
        faces += [[cap0, (j + 1) % segments, j], [cap1, last + j, last + (j + 1) % segments]]
    joints = np.stack([np.linspace(-0.5, 0.5, bones + 1), np.zeros(bones + 1), np.zeros(bones + 1)], 1)
    # step[:, j]: a soft step (width 0.03) at joint j; joint j's weight is step j minus step j+1.
    soft = [1.0 / (1.0 + np.exp(-(vertices[:, 0] - joints[j, 0]) / 0.03)) for j in range(1, bones)]
    step = np.stack([np.ones(len(vertices))] + soft + [np.zeros(len(vertices))], 1)
    weights = np.concatenate([step[:, :-1] - step[:, 1:], np.zeros((len(vertices), 1))], 1)
    rig = Rig(joints, np.arange(-1, bones), [f"bone{j}" for j in range(bones + 1)], weights)
    return vertices, np.asarray(faces, dtype=np.int64), rig.validate(len(vertices))


def wave_motion(rig: Rig, num_frames: int, fps: float = 10.0, *, bend: float = 0.6, out_of_plane: float = 0.25,
                root_turn: float = 0.3, root_shift: float = 0.08, seed: int = 0) -> Motion:
    """A travelling wave: every joint with children bends about z (in the image plane of a front camera) and
    about y (out of it) with random phases; the root turns about y and drifts in x and y. Frame 0 is the rest pose."""
    rng = np.random.default_rng(seed)
    J = rig.num_joints
    t = np.arange(num_frames) / fps
    w = 2 * np.pi / max(t[-1], 1e-6) * 0.75
    phase = rng.uniform(0, np.pi, size=(J, 2))
    has_child = np.zeros(J, bool)
    has_child[rig.parents[1:]] = True
    rotvec = np.zeros((num_frames, J, 3))
    for j in np.nonzero(has_child)[0]:
        if j == 0:
            continue
        rotvec[:, j, 2] = bend * np.sin(w * t + phase[j, 0]) - bend * np.sin(phase[j, 0])
        rotvec[:, j, 1] = out_of_plane * np.sin(0.7 * w * t + phase[j, 1]) - out_of_plane * np.sin(phase[j, 1])
    rotvec[:, 0, 1] = root_turn * np.sin(0.5 * w * t)
    quats = Rotation.from_rotvec(rotvec.reshape(-1, 3)).as_quat().reshape(num_frames, J, 4)
    shift = root_shift * np.stack([np.sin(w * t), 0.5 * np.sin(2 * w * t), np.zeros_like(t)], 1)
    return Motion(quats, shift * _extent(rig.joints), fps, "wave")


def checker_colors(vertices: np.ndarray, faces: np.ndarray, cell: float = 0.05) -> np.ndarray:
    """(F, 3) uint8 albedo: a 3-D checker of the face centres at ``cell`` (fraction of the longest side) over a
    smooth hue ramp, so that the surface has corners to track."""
    c = vertices[faces].mean(axis=1)
    lo, ext = vertices.min(axis=0), _extent(vertices)
    u = (c - lo) / ext
    parity = np.floor(u / cell).astype(np.int64).sum(axis=1) % 2
    base = np.stack([0.55 + 0.4 * np.sin(6.0 * u[:, 0]), 0.5 + 0.4 * np.cos(5.0 * u[:, 1] + 1.0),
                     0.5 + 0.4 * np.sin(4.0 * u[:, 2] + 2.0)], 1)
    return (255 * base * np.where(parity, 1.0, 0.45)[:, None]).clip(0, 255).astype(np.uint8)


def noise_background(width: int, height: int, seed: int = 0) -> np.ndarray:
    """(height, width, 3) uint8 smooth colour noise with some fine grain: a cluttered, non-white backdrop."""
    rng = np.random.default_rng(seed)
    coarse = rng.uniform(40, 215, size=(6, 6, 3)).astype(np.float32)
    img = cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)
    img += rng.normal(0, 6, size=img.shape).astype(np.float32)
    return img.clip(0, 255).astype(np.uint8)


def render_posed(posed: np.ndarray, faces: np.ndarray, camera: Camera, colors: np.ndarray,
                 background=(255, 255, 255)) -> tuple[np.ndarray, np.ndarray]:
    """Draw posed vertices (T, V, 3) with faces (F, 3) and albedo colors (F, 3) uint8; background an RGB triple.

    Returns (frames (T, H, W, 3) uint8 RGB, silhouettes (T, H, W) bool).
    """
    frames, sils = [], []
    for X in posed:
        with torch.no_grad():
            uv, z = camera.project(torch.as_tensor(X))
        ids = raster.face_ids(uv.numpy(), z.numpy(), faces, camera.width, camera.height)
        cam_pts = X @ camera.rotation.T + camera.translation
        frames.append(raster.flat_shade(cam_pts, faces, ids, colors, background))
        sils.append(ids >= 0)
    return np.stack(frames), np.stack(sils)


def _extent(points: np.ndarray) -> float:
    return float((points.max(axis=0) - points.min(axis=0)).max())
