"""Visibility from the camera by vectorised ray casting (Moller-Trumbore on candidate ray/face pairs).

Every ray starts at the camera centre, so a face can only hit a ray whose image point lies in the face's projected
bounding box: faces are binned by that box on an image grid, and only rays in the same cell are tested exactly.
Hits are counted strictly between the camera and the target point (the target's own faces, hit at the target, are
not counted). :func:`point_visible` is a cheaper per-frame test against a z-buffer splatted from surface samples.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from services.animation.camera import Camera


@dataclass
class RayHits:
    """Per ray: ``count`` (N,) distinct points where it crosses the surface before the target; for the nearest hit,
    ``face`` (N,) (-1 if none), ``bary`` (N, 3) and ``s`` (N,) the fraction of the way from the camera to the
    target."""

    count: np.ndarray
    face: np.ndarray
    bary: np.ndarray
    s: np.ndarray


def cast(camera: Camera, targets: np.ndarray, vertices: np.ndarray, faces: np.ndarray, *,
         eps: float = 1e-4, grid: int = 64) -> RayHits:
    """Rays from the camera centre to targets (N, 3) against the mesh vertices (V, 3), faces (F, 3)."""
    o = camera.centre.astype(np.float64)
    V = vertices.astype(np.float64)
    T = targets.astype(np.float64)
    tri = V[faces]  # (F, 3, 3)

    def image(p):  # normalised image coordinates (..., 2) and depth (...)
        pc = p @ camera.rotation.T + camera.translation
        return pc[..., :2] / np.maximum(pc[..., 2:], 1e-9), pc[..., 2]

    tri_uv, tri_z = image(tri)
    tgt_uv, _ = image(T)
    r, f = _candidates(tgt_uv, tri_uv, (tri_z > 1e-9).all(axis=1), grid)

    e1, e2 = tri[f, 1] - tri[f, 0], tri[f, 2] - tri[f, 0]
    d = T[r] - o
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > 1e-14
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tv = o - tri[f, 0]
    u = np.einsum("ij,ij->i", tv, p) * inv
    q = np.cross(tv, e1)
    v = np.einsum("ij,ij->i", d, q) * inv
    s = np.einsum("ij,ij->i", e2, q) * inv
    e = 1e-9  # rays through a shared edge must not slip between its two faces
    hit = ok & (u >= -e) & (v >= -e) & (u + v <= 1 + e) & (s > eps) & (s < 1 - eps)
    r, f, u, v, s = r[hit], f[hit], u[hit], v[hit], s[hit]

    N = len(T)
    # a ray through a shared edge or vertex hits several faces at one point: count each point once
    key = np.unique(np.stack([r, np.round(s * 1e6).astype(np.int64)], 1), axis=0)
    count = np.bincount(key[:, 0], minlength=N)
    face = np.full(N, -1, dtype=np.int64)
    bary = np.zeros((N, 3))
    s_best = np.full(N, np.inf)
    order = np.lexsort((s, r))
    first = order[np.r_[True, r[order][1:] != r[order][:-1]]] if len(order) else order
    face[r[first]], s_best[r[first]] = f[first], s[first]
    bary[r[first]] = np.stack([1 - u[first] - v[first], u[first], v[first]], axis=1)
    return RayHits(count, face, bary, s_best)


def _candidates(pts: np.ndarray, tri_uv: np.ndarray, in_front: np.ndarray, grid: int) -> tuple[np.ndarray, np.ndarray]:
    """(ray, face) pairs whose image point pts (N, 2) lies in the cells of a face's bounding box tri_uv (F, 3, 2).

    The image is cut into grid x grid cells; faces not fully in front of the camera pair with every ray.
    """
    front = np.nonzero(in_front)[0]
    lo, hi = tri_uv[front].min(axis=1), tri_uv[front].max(axis=1)
    origin = np.minimum(pts.min(axis=0), lo.min(axis=0, initial=np.inf))
    size = np.maximum(np.maximum(pts.max(axis=0), hi.max(axis=0, initial=-np.inf)) - origin, 1e-12) / grid
    c0 = np.clip(np.floor((lo - origin) / size), 0, grid - 1).astype(np.int64)
    c1 = np.clip(np.floor((hi - origin) / size), 0, grid - 1).astype(np.int64)
    nx, ny = c1[:, 0] - c0[:, 0] + 1, c1[:, 1] - c0[:, 1] + 1
    per = nx * ny
    fi = np.repeat(np.arange(len(front)), per)
    k = np.arange(len(fi)) - np.repeat(np.cumsum(per) - per, per)  # index inside each face's cell block
    cell = (c0[fi, 1] + k // nx[fi]) * grid + c0[fi, 0] + k % nx[fi]
    order = np.argsort(cell, kind="stable")
    cell, fi = cell[order], front[fi[order]]
    pc = np.clip(np.floor((pts - origin) / size), 0, grid - 1).astype(np.int64)
    pcell = pc[:, 1] * grid + pc[:, 0]
    a, b = np.searchsorted(cell, pcell, "left"), np.searchsorted(cell, pcell, "right")
    n = b - a
    r = np.repeat(np.arange(len(pts)), n)
    f = fi[np.repeat(a, n) + np.arange(len(r)) - np.repeat(np.cumsum(n) - n, n)]
    back = np.nonzero(~in_front)[0]
    if len(back):
        r = np.concatenate([r, np.repeat(np.arange(len(pts)), len(back))])
        f = np.concatenate([f, np.tile(back, len(pts))])
    return r, f


def visible_vertices(camera: Camera, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V,) bool: nothing lies between the camera and the vertex."""
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.reshape(-1)] = True
    return (cast(camera, vertices, vertices, faces).count == 0) & used


def joint_anchors(camera: Camera, joints: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> RayHits:
    """For each joint (J, 3), the first surface point on the ray from the camera to the joint.

    That point is what a 2-D tracker started at the joint's projection actually follows; the paper calls a joint
    occluded when the ray meets more than 2 surfaces before it (``count > 2``).
    """
    return cast(camera, joints, vertices, faces)


def point_visible(uv: torch.Tensor, depth: torch.Tensor, occ_uv: torch.Tensor, occ_depth: torch.Tensor,
                  cell: float, tol: float) -> torch.Tensor:
    """Per-frame visibility of points against a z-buffer splatted from other surface points (no gradients).

    uv (T, N, 2), depth (T, N) the points; occ_uv (T, M, 2), occ_depth (T, M) dense surface samples; ``cell`` the
    z-buffer's cell size in pixels (about the samples' spacing), ``tol`` the depth slack. Returns (T, N) bool:
    no sample in the point's cell or its 8 neighbours is nearer than its depth minus ``tol`` (the neighbours
    close the holes a sparse splat leaves).
    """
    T = uv.shape[0]
    lo = torch.minimum(uv.reshape(-1, 2).min(0).values, occ_uv.reshape(-1, 2).min(0).values)
    gw = int(((torch.maximum(uv.reshape(-1, 2).max(0).values, occ_uv.reshape(-1, 2).max(0).values) - lo)
              / cell).max()) + 2

    def key(p):
        c = ((p - lo) / cell).long().clamp(0, gw - 1)
        return c[..., 1] * gw + c[..., 0] + torch.arange(T).unsqueeze(1) * gw * gw

    far = float(occ_depth.max()) + 1.0
    zbuf = torch.full((T * gw * gw,), far)
    zbuf.scatter_reduce_(0, key(occ_uv).reshape(-1), occ_depth.reshape(-1), reduce="amin")
    zbuf = -torch.nn.functional.max_pool2d(-zbuf.reshape(T, 1, gw, gw), 3, stride=1, padding=1).reshape(-1)
    return depth <= zbuf[key(uv)] + tol
