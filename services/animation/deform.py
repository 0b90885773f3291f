"""Posed surface points: FK from :mod:`services.rig.kinematics`, then skinning with each point's top-k joints.

A surface point is a vertex or a barycentric point on a face; its rest position and skin weights are the
barycentric blends of its face's vertices. Keeping only the k largest weights per point makes skinning cost
O(points * k) instead of O(points * joints), which is what lets every frame be posed at every iteration.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from services.geometry.surface_samples import face_points
from services.rig.kinematics import forward_kinematics, quat_to_matrix, skinning_transforms


@dataclass
class SurfacePoints:
    """rest (N, 3) float32; joint (N, K) int64 indices; weight (N, K) float32, rows summing to 1."""

    rest: torch.Tensor
    joint: torch.Tensor
    weight: torch.Tensor
    _lbs: dict[int, torch.Tensor] = field(default_factory=dict, init=False, repr=False, compare=False)

    @property
    def count(self) -> int:
        return int(self.rest.shape[0])

    def lbs_matrix(self, num_joints: int) -> torch.Tensor:
        """Sparse (N, J*4) COO, made once per J: row n holds point n's weight of its k-th joint j times its
        homogeneous rest position (x, y, z, 1) at columns 4j..4j+3, so that a frame's posed points are this
        times the joints' [R | t] transposed and stacked (:func:`skin`)."""
        if num_joints not in self._lbs:
            N, K = self.joint.shape
            h = torch.cat([self.rest, torch.ones(N, 1)], dim=1)  # (N, 4)
            rows = torch.arange(N).repeat_interleave(K * 4)
            cols = (self.joint[:, :, None] * 4 + torch.arange(4)).reshape(-1)
            values = (self.weight[:, :, None] * h[:, None, :]).reshape(-1)
            self._lbs[num_joints] = torch.sparse_coo_tensor(torch.stack([rows, cols]), values,
                                                            (N, num_joints * 4), check_invariants=True).coalesce()
        return self._lbs[num_joints]

    @classmethod
    def on_faces(cls, vertices: np.ndarray, faces: np.ndarray, weights: np.ndarray, face: np.ndarray,
                 bary: np.ndarray, k: int = 4) -> "SurfacePoints":
        """vertices (V, 3), faces (F, 3), weights (V, J), face (N,) indices, bary (N, 3) -> N points."""
        return cls._build(face_points(vertices, faces, face, bary), face_points(weights, faces, face, bary), k)

    @classmethod
    def at_vertices(cls, vertices: np.ndarray, weights: np.ndarray, index: np.ndarray, k: int = 4) -> "SurfacePoints":
        """The vertices ``index`` (N,) themselves."""
        return cls._build(vertices[index], weights[index], k)

    @classmethod
    def _build(cls, rest: np.ndarray, w: np.ndarray, k: int) -> "SurfacePoints":
        k = min(k, w.shape[1])
        idx = np.argsort(-w, axis=1, kind="stable")[:, :k]
        top = np.take_along_axis(w, idx, axis=1)
        top /= top.sum(axis=1, keepdims=True).clip(1e-12)
        return cls(torch.as_tensor(rest, dtype=torch.float32), torch.as_tensor(idx, dtype=torch.long),
                   torch.as_tensor(top, dtype=torch.float32))


def max_influences(weights: np.ndarray, tol: float = 1e-6) -> int:
    """Largest number of non-zero weights on one vertex of weights (V, J)."""
    return int((weights > tol).sum(axis=1).max())


def joint_transforms(joints: torch.Tensor, parents: list[int], quaternions: torch.Tensor,
                     root_translation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """quaternions (T, J, 4) xyzw local, root_translation (T, 3) ->
    (R (T, J, 3, 3), t (T, J, 3) rest-to-posed skinning transforms, posed joints (T, J, 3))."""
    grot, gpos = forward_kinematics(joints, parents, quat_to_matrix(quaternions), root_translation)
    R, t = skinning_transforms(joints, grot, gpos)
    return R, t, gpos


def skin(points: SurfacePoints, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Posed points (T, N, 3) from skinning transforms R (T, J, 3, 3), t (T, J, 3).

    One sparse product, :meth:`SurfacePoints.lbs_matrix` (N, J*4) times the frames' [R | t] as (J*4, T*3): its
    cost grows with the points' k joints, not with J. On the CPU, forward and backward, it takes about half the
    time of blending each point's [R | t] first (an ``embedding_bag``) and applying that: 8.5 against 16.4 ms
    for 4,800 points x 49 frames of 15 joints, 8.3 against 17.6 ms of 200.
    """
    T, J = R.shape[:2]
    Rt = torch.cat([R, t.unsqueeze(-1)], dim=-1).permute(1, 3, 0, 2).reshape(J * 4, T * 3)
    return torch.sparse.mm(points.lbs_matrix(J), Rt).reshape(-1, T, 3).transpose(0, 1)


def pose_mesh(vertices: np.ndarray, weights: np.ndarray, joints: np.ndarray, parents, rotations: np.ndarray,
              root_translation: np.ndarray, chunk: int = 1 << 21) -> tuple[np.ndarray, np.ndarray]:
    """Exact LBS of every vertex for every frame, without gradients, in blocks of vertices whose skinning matrix
    holds at most ``chunk`` entries, each posed in runs of frames of at most ``chunk`` vertex-frames: the memory
    stays bounded at any mesh size (posing all at once took 2.4 GB at 500k vertices x 50 frames).

    vertices (V, 3), weights (V, J), joints (J, 3), rotations (T, J, 4) xyzw, root_translation (T, 3) ->
    (posed vertices (T, V, 3), posed joints (T, J, 3)) float32.
    """
    V, k = len(vertices), max_influences(weights)
    block = max(1, chunk // (4 * max(k, 1)))
    with torch.no_grad():
        R, t, pj = joint_transforms(torch.as_tensor(joints, dtype=torch.float32), list(map(int, parents)),
                                    torch.as_tensor(rotations, dtype=torch.float32),
                                    torch.as_tensor(root_translation, dtype=torch.float32))
        posed = np.empty((R.shape[0], V, 3), np.float32)
        for v in range(0, V, block):
            pts = SurfacePoints.at_vertices(vertices, weights, np.arange(v, min(v + block, V)), k=k)
            step = max(1, chunk // pts.count)
            for a in range(0, R.shape[0], step):
                posed[a:a + step, v:v + block] = skin(pts, R[a:a + step], t[a:a + step]).numpy()
        return posed, pj.numpy()
