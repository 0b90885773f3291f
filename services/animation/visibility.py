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
         eps: float = 1e-4, grid: int | None = None, chunk: int = 1 << 20) -> RayHits:
    """Rays from the camera centre to targets (N, 3) against the mesh vertices (V, 3), faces (F, 3).

    ``grid``: cells per side of the image grid the faces are binned on (default :func:`default_grid`); ``chunk``:
    about how many ray/face pairs are tested at once, which bounds the memory. Neither changes the result: the grid
    only prunes pairs that cannot hit.
    """
    o = camera.centre.astype(np.float64)
    V = vertices.astype(np.float64)
    T = targets.astype(np.float64)
    tri = V[faces]  # (F, 3, 3)
    bins = _FaceBins(camera, T, tri, grid)

    empty = np.zeros(0, dtype=np.int64)
    found = [_hits(o, T, tri, empty, empty, eps)] + [_hits(o, T, tri, r, f, eps) for r, f in bins.pairs(chunk)]
    r, f, u, v, s = (np.concatenate(c) for c in zip(*found))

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


def _image(camera: Camera, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points p (..., 3) -> normalised image coordinates (..., 2) and depth (...)."""
    pc = p @ camera.rotation.T + camera.translation
    return pc[..., :2] / np.maximum(pc[..., 2:], 1e-9), pc[..., 2]


def default_grid(faces: int) -> int:
    """Cells per side of :func:`cast`'s image grid for a mesh of ``faces`` faces: sqrt(F) / 2, in [64, 2048], so
    that a cell holds a few faces however dense the mesh (a fixed 64 x 64 grid paired each ray of a 250k-face mesh
    with hundreds of faces: 9 GB and 56 s for its vertices' visibility; ``bench/visibility.py``)."""
    return int(min(max(64, round(np.sqrt(faces) / 2)), 2048))


def _hits(o: np.ndarray, T: np.ndarray, tri: np.ndarray, r: np.ndarray, f: np.ndarray, eps: float):
    """Moller-Trumbore on the pairs (ray r (P,), face f (P,)): origin o (3,), targets T (N, 3), tri (F, 3, 3).
    Returns (ray, face, u, v, s) of the pairs that hit strictly between the camera and the target (s in
    (eps, 1 - eps), the fraction of the way)."""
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
    return r[hit], f[hit], u[hit], v[hit], s[hit]


class _FaceBins:
    """Faces binned by the image cells their projected bounding box covers, to pair the rays from the camera to
    targets (N, 3) with the faces tri (F, 3, 3) they may hit. The image is cut into grid x grid cells (default
    :func:`default_grid`); faces not fully in front of the camera pair with every ray. ``per_ray`` (N,) counts each
    ray's pairs."""

    def __init__(self, camera: Camera, targets: np.ndarray, tri: np.ndarray, grid: int | None = None):
        grid = grid or default_grid(len(tri))
        pts, _ = _image(camera, targets)
        tri_uv, tri_z = _image(camera, tri)
        in_front = (tri_z > 1e-9).all(axis=1)
        front = np.nonzero(in_front)[0]
        lo, hi = tri_uv[front].min(axis=1), tri_uv[front].max(axis=1)
        origin = np.minimum(pts.min(axis=0, initial=np.inf), lo.min(axis=0, initial=np.inf))
        size = np.maximum(np.maximum(pts.max(axis=0, initial=-np.inf), hi.max(axis=0, initial=-np.inf)) - origin,
                          1e-12) / grid
        c0 = np.clip(np.floor((lo - origin) / size), 0, grid - 1).astype(np.int64)
        c1 = np.clip(np.floor((hi - origin) / size), 0, grid - 1).astype(np.int64)
        nx, ny = c1[:, 0] - c0[:, 0] + 1, c1[:, 1] - c0[:, 1] + 1
        per = nx * ny
        fi = np.repeat(np.arange(len(front)), per)
        k = np.arange(len(fi)) - np.repeat(np.cumsum(per) - per, per)  # index inside each face's cell block
        cell = (c0[fi, 1] + k // nx[fi]) * grid + c0[fi, 0] + k % nx[fi]
        order = np.argsort(cell, kind="stable")
        self.cell_face = front[fi[order]]  # face ids sorted by cell
        cell = cell[order]
        pc = np.clip(np.floor((pts - origin) / size), 0, grid - 1).astype(np.int64)
        pcell = pc[:, 1] * grid + pc[:, 0]
        self.first = np.searchsorted(cell, pcell, "left")  # (N,) each ray's run in cell_face
        self.count = np.searchsorted(cell, pcell, "right") - self.first
        self.back = np.nonzero(~in_front)[0]
        self.per_ray = self.count + len(self.back)

    def pairs(self, chunk: int):
        """Yields (ray (P,), face (P,)) int64 arrays, about ``chunk`` pairs at a time, covering every candidate pair."""
        per_ray = self.per_ray
        bounds = np.searchsorted(np.cumsum(per_ray), np.arange(chunk, per_ray.sum() + chunk, chunk), "right")
        lo = 0
        for hi in np.unique(np.minimum(np.maximum(bounds, 1), len(per_ray))):
            rays = np.arange(lo, hi)
            n = self.count[rays]
            r = np.repeat(rays, n)
            f = self.cell_face[np.repeat(self.first[rays], n) + np.arange(len(r)) - np.repeat(np.cumsum(n) - n, n)]
            if len(self.back):
                r = np.concatenate([r, np.repeat(rays, len(self.back))])
                f = np.concatenate([f, np.tile(self.back, len(rays))])
            yield r, f
            lo = hi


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
