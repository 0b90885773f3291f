"""Points on a triangle mesh: barycentric blends, area-uniform samples, and farthest-point subsets of them.

Shared by the skeleton encoder and its training (latent anchors) and by the animation fit (surface samples whose
every prefix covers the mesh evenly).
"""
from __future__ import annotations

import numpy as np
import torch


def farthest_point_indices(points: torch.Tensor, k: int) -> torch.Tensor:
    """(B, N, 3) -> (B, k) int64 indices of a farthest-point sample, deterministic: it starts at the point farthest
    from the cloud's centroid (k <= N)."""
    B, N, _ = points.shape
    idx = torch.empty(B, k, dtype=torch.long, device=points.device)
    rows = torch.arange(B, device=points.device)
    dist = (points - points.mean(dim=1, keepdim=True)).square().sum(-1)  # (B, N)
    x, y, z = points.unbind(-1)  # (B, N) each: three flat passes, ~5x faster than a sum over a last dim of 3
    for i in range(k):
        j = dist.argmax(dim=1)
        idx[:, i] = j
        d = (x - x[rows, j, None]).square_() + (y - y[rows, j, None]).square_() + (z - z[rows, j, None]).square_()
        dist = d if i == 0 else torch.minimum(dist, d, out=dist)
    return idx


def face_points(values: np.ndarray, faces: np.ndarray, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Per-vertex values (V, C) (positions, skin weights, ...), faces (F, 3), face (N,) indices, bary (N, 3) ->
    (N, C) barycentric blends of each sample's face corners."""
    return np.einsum("nc,ncd->nd", bary, np.asarray(values)[faces[face]])


def sample_faces(vertices: np.ndarray, faces: np.ndarray, n: int,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted uniform samples on the surface: (face (n,) int64, bary (n, 3) float64)."""
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    face = rng.choice(len(faces), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    bary = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    return face.astype(np.int64), bary


def sample_faces_evenly(vertices: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator,
                        oversample: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """n surface samples in farthest-point order: (face (n,) int64, bary (n, 3) float64), picked from
    ``oversample`` x n area-weighted uniform ones (:func:`sample_faces`) by :func:`farthest_point_indices`, so that
    every prefix covers the surface evenly: the animation fit's coarse stages use the first samples only. Uniform
    samples clump and leave gaps that change with the seed, and the silhouette terms with them."""
    face, bary = sample_faces(vertices, faces, oversample * n, rng)
    points = face_points(np.asarray(vertices, dtype=np.float64), faces, face, bary)
    keep = farthest_point_indices(torch.as_tensor(points, dtype=torch.float32)[None], n)[0].numpy()
    return face[keep], bary[keep]
