"""From per-point skin weights to per-vertex weights: the post-processing shared by the skinning network and tools.

The official pipeline (method notes §3.3, §6.2) takes the weights of the nearest sampled point, optionally averages
each vertex over its 1-ring, zeroes weights below 0.35 x the row max (0.15 in most evaluations, after zeroing
< 1e-3) and renormalises. Here the transfer may blend the k nearest points by inverse distance (k=1 is the official
rule), the 1-ring is symmetric (RigNet's filter; the official code only looks at higher-index neighbours), and a
top-k limit (GLB: 4 influences) can follow. Every function returns rows summing to 1, except where
``normalise=False`` asks for the official intermediate (services.official.skinning reproduces main.py with
``points_to_vertices(k=1, normalise=False)``, ``smooth_one_ring(directed=True, normalise=False)`` and
``threshold_weights(relative=0.35)``).
"""
from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.spatial import cKDTree


def _normalise(W: np.ndarray) -> np.ndarray:
    """(V, J) non-negative -> rows summing to 1; an all-zero row goes to column 0 (the root)."""
    s = W.sum(axis=1, keepdims=True)
    out = np.divide(W, s, out=np.zeros_like(W), where=s > 0)
    out[s[:, 0] <= 0, 0] = 1.0
    return out


def points_to_vertices(
    points: np.ndarray, point_weights: np.ndarray, vertices: np.ndarray, k: int = 1, power: float = 2.0,
    normalise: bool = True,
) -> np.ndarray:
    """Transfer (N, J) weights at (N, 3) points to (V, 3) vertices: (V, J) float64, rows summing to 1.

    Each vertex blends its ``k`` nearest points with weights 1 / d**power (Shepard); a vertex on a point takes that
    point's weights. ``k=1`` copies the nearest point's row (the official rule). ``normalise=False``: the blended
    rows as they are (the official code copies the row of a softmax over all slots, then keeps the valid columns).
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    point_weights = np.clip(np.asarray(point_weights, dtype=np.float64), 0.0, None)
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    k = int(min(max(k, 1), len(points)))
    dist, idx = cKDTree(points).query(vertices, k=k)
    dist, idx = dist.reshape(len(vertices), k), idx.reshape(len(vertices), k)
    scale = max(float(np.ptp(points, axis=0).max()), 1e-30)
    inv = 1.0 / np.maximum(dist, 1e-12 * scale) ** power
    blend = inv / inv.sum(axis=1, keepdims=True)
    W = point_weights[idx[:, 0]] if k == 1 else np.einsum("vk,vkj->vj", blend, point_weights[idx])
    return _normalise(W) if normalise else W


def mesh_edges(faces: np.ndarray) -> np.ndarray:
    """(F, 3) triangles -> (E, 2) unique undirected edges, each as (min, max)."""
    F = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    e = np.sort(F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    e = e[e[:, 0] != e[:, 1]]
    return np.unique(e, axis=0)


def smooth_one_ring(weights: np.ndarray, edges: np.ndarray, iterations: int = 1, *, directed: bool = False,
                    normalise: bool = True) -> np.ndarray:
    """Replace each vertex's (V, J) weights by the mean over its 1-ring neighbours (itself excluded), symmetric over
    the (E, 2) edges, ``iterations`` times; a vertex without neighbours keeps its weights. Rows sum to 1.

    ``directed=True`` is the official ``post_filter``: the adjacency has only edge[0] -> edge[1], so with the
    (min, max) edges each vertex averages over its higher-index neighbours. ``normalise=False`` skips the final
    renormalisation."""
    W = np.asarray(weights, dtype=np.float64)
    V = len(W)
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    if directed:
        A = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(V, V)).tocsr()
    else:
        A = coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                       shape=(V, V)).tocsr()
    A.data[:] = 1.0  # repeated edges count once
    degree = np.asarray(A.sum(axis=1)).ravel()
    lonely = degree == 0
    for _ in range(iterations):
        mean = (A @ W) / np.maximum(degree, 1)[:, None]
        W = np.where(lonely[:, None], W, mean)
    return _normalise(W) if normalise else W


def threshold_weights(weights: np.ndarray, relative: float = 0.35, absolute: float = 0.0) -> np.ndarray:
    """Zero the (V, J) entries below ``absolute`` or below ``relative`` x their row max, then renormalise.

    The row max always survives (unless it is 0: that row goes to the root column).
    """
    W = np.clip(np.asarray(weights, dtype=np.float64), 0.0, None).copy()
    top = W.max(axis=1, keepdims=True)
    W[(W < absolute) & (W < top)] = 0.0
    W[W < relative * top] = 0.0
    return _normalise(W)


def limit_influences(weights: np.ndarray, k: int = 4) -> np.ndarray:
    """Keep the ``k`` largest entries of each (V, J) row (ties: lower column first), renormalise."""
    W = np.clip(np.asarray(weights, dtype=np.float64), 0.0, None)
    if k >= W.shape[1]:
        return _normalise(W)
    order = np.argsort(-W, axis=1, kind="stable")[:, :k]
    out = np.zeros_like(W)
    rows = np.arange(len(W))[:, None]
    out[rows, order] = W[rows, order]
    return _normalise(out)


def vertex_weights(
    points: np.ndarray,
    point_weights: np.ndarray,
    vertices: np.ndarray,
    faces: np.ndarray | None = None,
    *,
    k: int = 1,
    smooth: bool = False,
    relative: float = 0.35,
    absolute: float = 0.0,
    top_k: int | None = None,
    prior: np.ndarray | None = None,
    prior_blend: float = 0.0,
) -> np.ndarray:
    """The whole chain: transfer (k nearest), optional symmetric 1-ring smoothing over ``faces`` (F, 3), optional
    blend ``(1 - prior_blend) W + prior_blend prior`` with (V, J) rows summing to 1 (the skinning network's heat
    prior at the vertices), threshold, optional top-k. points (N, 3), point_weights (N, J), vertices (V, 3) ->
    (V, J) float32, rows summing to 1."""
    W = points_to_vertices(points, point_weights, vertices, k=k)
    if smooth and faces is not None and len(faces):
        W = smooth_one_ring(W, mesh_edges(faces))
    if prior_blend > 0:
        if prior is None or np.shape(prior) != W.shape:
            raise ValueError(f"prior_blend {prior_blend} needs a prior of shape {W.shape}")
        W = (1.0 - prior_blend) * W + prior_blend * np.asarray(prior, dtype=np.float64)
    W = threshold_weights(W, relative=relative, absolute=absolute)
    if top_k is not None:
        W = limit_influences(W, top_k)
    return W.astype(np.float32)
