"""Skin weights from the mesh and skeleton alone: Pinocchio-style heat diffusion (Baran & Popovic 2007).

Handles: every bone (parent p, child c) is the segment joints[p] -> joints[c] and drives column p (a joint's rotation
moves the segment to its child). Every leaf joint is also a point handle driving its own column, listed first so
that it wins the exact tie with the end of its bone: the part beyond a leaf (a head past a leaf head joint, a hand,
a tail tip) follows that leaf. On the GT skeletons of 17 Quaternius assets this lowers the L1 error against their
weights from 1.10 (that part bound to the leaf's parent) to 0.76. The root gets the vertices around the bones to
its children; a one-joint rig gives every vertex weight 1.

Detached joints: a joint outside the solid voxels and farther than ``detached`` x the longest side from the surface
(a game rig's root on the floor between the feet, a control joint beside the body) gets no handle, so it drives no
vertex; the handles of its children still do. In the Quaternius rigs such joints carry almost no artist weight:
the 32 joints outside the solid in the validation packs' 19 rigs hold 0.04 of a mesh's vertices in all, where heat
gave them 1.7 meshes' worth; all but 4 of them (0.009-0.013 away) sit 0.11-0.23 of the longest side away. Joints
that do carry weight sit closer: tank roots 0.043-0.046 from their hull, the demo fish's root 0.053 from its thin
body (22 % of its vertices). On the training packs, mean L1 0.556 without the rule; 0.532, 0.533, 0.533, 0.542 and
0.560 at 0.05, 0.07, 0.08, 0.1 and 0.15; 0.07 is midway between the fish's root and the nearest weightless one
(0.083). On the validation packs it takes L1 from 0.776 to 0.715. If every handle would be detached, all are kept.

Rigid parts: a face-connected part of the welded mesh (an eye, a button, an armour plate, a robot's limb) that
holds at most half of its vertices and whose weight sum is at least ``rigid`` (0.8) in one column is bound wholly to
that column, so it moves as one piece instead of bending where heat spread it over the next bone. The Quaternius
artists bind most separate parts rigidly (1,577 of the 2,038 parts of their training and validation packs). Mean
L1 without the rule and at 0.9, 0.8 and 0.7: training packs 0.5327, 0.5322, 0.5308, 0.5339 (0.8 picked here: below
it fish fins and clothing, which the artists blend, lose); validation 0.7152, 0.7147, 0.7084, 0.7067; demos 0.6477,
0.6477, 0.6475, 0.6326.

Visibility: a vertex sees a handle when the segment from the vertex to its closest handle point stays inside the
solid voxels of :func:`services.skeleton.geometric.solid_voxels` (winding numbers, so holes, inner faces and
overlapping parts do not block); the ``candidates`` nearest handles are tested, nearest first.

``method="heat"`` solves ``(L + M H) w = M H p`` on the welded surface, all columns with one factorisation: L is a
cotangent Laplacian with cotangents clamped to [0, 1e3] plus a small uniform term (an M-matrix, so weights stay in
[0, 1] and every face-connected part stays connected, even non-manifold or degenerate), M the barycentric vertex
areas, H = c / d^2 for the nearest visible handle at distance d (c = ``sharpness``; H = 0 when none is visible), p
the one-hot column of that handle. A part with no visible vertex at all uses its nearest handles regardless of
visibility, so every part's system is non-singular; vertices in no face bind to their nearest handle.
``method="distance"`` blends the visible candidates by inverse fourth power of distance (no solve; also the fallback
if the factorisation fails). Heat is the default: on the same 17 assets its deformation error is 36 % lower than
the distance blend's (0.0109 vs 0.0170), its L1 0.76 vs 1.16. libigl's bounded biharmonic weights were not used:
they need a tetrahedral mesh (libigl's tetgen aborts the whole process on the self-intersecting demo crocodile) and
one QP per joint. Weights below ``min_weight`` are dropped and rows renormalised; non-finite vertices bind to the
root.
"""
from __future__ import annotations

import igl
import numpy as np
import trimesh
from scipy.sparse import coo_matrix, diags
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import splu

from services.rig.rig import Rig
from services.skeleton.geometric import Voxels, solid_voxels

METHODS = ("heat", "distance")


def _handles(rig: Rig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(starts (H, 3), ends (H, 3), column (H,)): leaf joints as points first, then bone segments for their parent."""
    joints = np.asarray(rig.joints, dtype=np.float64)
    bones = rig.bones()
    leaves = np.setdiff1d(np.arange(rig.num_joints), bones[:, 0])
    starts = np.vstack([joints[leaves], joints[bones[:, 0]]])
    ends = np.vstack([joints[leaves], joints[bones[:, 1]]])
    return starts, ends, np.concatenate([leaves, bones[:, 0]])


def _closest_on_segments(points: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """(n, 3) points, (H, 3) segment ends -> (n, H, 3) closest segment points."""
    ab = ends - starts
    denom = np.maximum((ab * ab).sum(axis=1), 1e-300)
    t = np.clip(((points[:, None, :] - starts[None]) * ab[None]).sum(axis=2) / denom, 0.0, 1.0)
    return starts[None] + t[..., None] * ab[None]


def _visible(vox: Voxels, points: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """(n, 3) points, (n, K, 3) targets -> (n, K) bool: the segment stays in solid cells (beyond one cell of the point).

    Samples are spaced at most half a cell apart (at most 128 per segment).
    """
    seg = targets - points[:, None, :]
    length = np.linalg.norm(seg, axis=2)
    steps = int(np.clip(np.ceil(length.max() / (0.5 * vox.pitch)), 2, 128))
    t = np.arange(1, steps + 1) / steps
    samples = points[:, None, None, :] + t[None, None, :, None] * seg[:, :, None, :]
    inside = vox.contains(samples.reshape(-1, 3)).reshape(samples.shape[:3])
    near = t[None, None, :] * length[..., None] < vox.pitch
    return np.all(inside | near, axis=2)


def _nearest_visible(vox, points, starts, ends, candidates, every, chunk=4096):
    """Distances (n, H) from (n, 3) points to every handle and visibility (n, H) bool among the ``candidates``
    nearest handles, tested nearest first; unless ``every``, a point stops at its first visible handle."""
    n, H = len(points), len(starts)
    dist = np.empty((n, H))
    vis = np.zeros((n, H), dtype=bool)
    for lo in range(0, n, chunk):
        p = points[lo:lo + chunk]
        closest = _closest_on_segments(p, starts, ends)
        d = np.linalg.norm(closest - p[:, None, :], axis=2)
        dist[lo:lo + chunk] = d
        order = np.argsort(d, axis=1, kind="stable")[:, :candidates]
        todo = np.arange(len(p))
        for k in range(order.shape[1]):
            h = order[todo, k]
            seen = _visible(vox, p[todo], closest[todo, h][:, None, :])[:, 0]
            vis[lo + todo[seen], h[seen]] = True
            todo = todo if every else todo[~seen]
            if not len(todo):
                break
    return dist, vis


def _weld(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Merge coincident vertices (UV seams): (U, 3) positions, (F', 3) faces without collapsed ones, (V,) map."""
    scale = max(float(np.ptp(V, axis=0).max()), 1e-12) * 1e-7
    _, first, inverse = np.unique(np.round(V / scale), axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    faces = inverse[F]
    ok = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    return V[first], faces[ok], inverse


def _parts(U: int, F: np.ndarray) -> np.ndarray:
    """(U,) label of each of U vertices' face-connected part under faces F (F, 3); a vertex in no face is a part."""
    A = coo_matrix((np.ones(F.size), (F.ravel(), np.roll(F, 1, axis=1).ravel())), shape=(U, U))
    return connected_components(A, directed=False)[1]


def _laplacian(V: np.ndarray, F: np.ndarray) -> tuple:
    """Clamped-cotangent Laplacian (U, U) (positive semi-definite) and (U,) barycentric vertex areas."""
    U = len(V)
    rows, cols, vals = [], [], []
    tri = V[F]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    for k in range(3):
        i, j = F[:, (k + 1) % 3], F[:, (k + 2) % 3]
        a, b = tri[:, (k + 1) % 3] - tri[:, k], tri[:, (k + 2) % 3] - tri[:, k]
        cot = (a * b).sum(axis=1) / np.maximum(np.linalg.norm(np.cross(a, b), axis=1), 1e-300)
        w = 0.5 * np.clip(cot, 0.0, 1e3) + 1e-3
        rows += [i, j]
        cols += [j, i]
        vals += [w, w]
    W = coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(U, U)).tocsr()
    L = diags(np.asarray(W.sum(axis=1)).ravel()) - W
    mass = np.bincount(F.ravel(), np.repeat(area / 3.0, 3), minlength=U)
    return L.tocsc(), mass


def _column_indicator(dist: np.ndarray, allowed: np.ndarray, column: np.ndarray, J: int):
    """Nearest allowed handle per point: (one-hot (n, J), distance (n,)); rows with no allowed handle are zero."""
    d = np.where(allowed, dist, np.inf)
    best = np.argmin(d, axis=1)
    dmin = d[np.arange(len(d)), best]
    P = np.zeros((len(d), J))
    ok = np.isfinite(dmin)
    P[np.nonzero(ok)[0], column[best[ok]]] = 1.0
    return P, dmin


def _finish(W: np.ndarray, fallback: np.ndarray, min_weight: float) -> np.ndarray:
    """Clip to [0, 1], drop entries below ``min_weight``, renormalise; empty rows take ``fallback`` (n, J)."""
    W = np.clip(W, 0.0, 1.0)
    W[W < min_weight] = 0.0
    s = W.sum(axis=1)
    W[s <= 0] = fallback[s <= 0]
    return W / W.sum(axis=1, keepdims=True)


def _heat(Vw, Fw, part, dist, vis, column, J, sharpness) -> np.ndarray:
    """Heat-diffusion weights on the welded mesh: (U,) parts (:func:`_parts`), (U, H) distances and visibility ->
    (U, J)."""
    L, mass = _laplacian(Vw, Fw)
    P, dmin = _column_indicator(dist, vis, column, J)
    seen = np.isfinite(dmin)
    blind = ~np.isin(part, np.unique(part[seen])) | (mass <= 0)
    P_any, d_any = _column_indicator(dist, np.ones_like(vis), column, J)
    P[blind], dmin[blind], seen = P_any[blind], d_any[blind], seen | blind
    heat = np.zeros(len(Vw))
    heat[seen] = sharpness / np.maximum(dmin[seen], 1e-12) ** 2
    mass = np.maximum(mass, 1e-12 * max(float(mass.max()), 1e-300))
    mh = mass * heat
    # a symmetric fill-reducing ordering: about 4x faster solves than SuperLU's default COLAMD on 30k vertices
    lu = splu((L + diags(mh)).tocsc(), permc_spec="MMD_AT_PLUS_A")
    return lu.solve(mh[:, None] * P)


def _distance(dist, vis, column, J) -> np.ndarray:
    """Inverse-fourth-power blend of the visible candidates (the nearest handle where none is visible)."""
    allowed = vis | ~vis.any(axis=1, keepdims=True) & (dist <= dist.min(axis=1, keepdims=True))
    inv = np.where(allowed, 1.0 / np.maximum(dist, 1e-12) ** 4, 0.0)
    W = np.zeros((len(dist), J))
    np.add.at(W.T, column, inv.T)
    return W


def _rigid_parts(W: np.ndarray, part: np.ndarray, share: float) -> np.ndarray:
    """(U, J) weights, (U,) parts (:func:`_parts`) -> the weights with each part of at most U / 2 vertices whose
    weight sum is at least ``share`` in one column bound wholly (one-hot) to that column."""
    U, n = len(W), int(part.max()) + 1
    mass = np.zeros((n, W.shape[1]))
    np.add.at(mass, part, W)
    top = mass.argmax(axis=1)
    rigid = (mass.max(axis=1) >= share * mass.sum(axis=1)) & (np.bincount(part, minlength=n) <= U / 2)
    rows = rigid[part]
    W = W.copy()
    W[rows] = 0.0
    W[np.nonzero(rows)[0], top[part[rows]]] = 1.0
    return W


def geometric_weights(
    mesh: trimesh.Trimesh,
    rig: Rig,
    *,
    method: str = "heat",
    resolution: int = 64,
    candidates: int = 6,
    min_weight: float = 1e-3,
    sharpness: float = 3.0,
    seed: int = 0,
    detached: float | None = 0.07,
    rigid: float | None = 0.8,
) -> np.ndarray:
    """(V, J) float32 skin weights for ``mesh`` (V vertices) and ``rig`` (J joints, same frame); rows sum to 1.

    ``method`` is "heat" (default) or "distance"; ``resolution`` is the visibility grid's cells along the longest
    side; ``candidates`` the nearest handles tested for visibility per vertex; ``sharpness`` is c in H = c / d^2
    (Pinocchio uses 1; 3 gave lower L1 and deformation error against 17 Quaternius and 2 Puppeteer-demo rigs);
    ``seed`` drives the grid's surface sampling; ``detached`` is the distance from the surface, over the longest side,
    beyond which a joint outside the solid gets no handle (None keeps every handle); ``rigid`` the share of one column
    above which a separate part is bound wholly to it (None: never). See the module docstring.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    V = np.asarray(mesh.vertices, dtype=np.float64).reshape(-1, 3)
    F = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
    J = rig.num_joints
    out = np.zeros((len(V), J), dtype=np.float32)
    out[:, 0] = 1.0
    finite = np.all(np.isfinite(V), axis=1)
    if J == 1 or not finite.any():
        return out
    F = F[np.all(finite[F], axis=1)] if len(F) else F
    keep = np.nonzero(finite)[0]
    remap = np.full(len(V), -1, dtype=np.int64)
    remap[keep] = np.arange(len(keep))
    Vw, Fw, inverse = _weld(V[keep], remap[F])

    starts, ends, column = _handles(rig)
    vox = solid_voxels(trimesh.Trimesh(V[keep], remap[F], process=False), resolution=resolution, seed=seed)
    if vox is not None and detached is not None and len(Fw):
        joints = np.asarray(rig.joints, dtype=np.float64)
        gap = np.sqrt(igl.point_mesh_squared_distance(joints, Vw, Fw)[0]) > detached * vox.extent
        off = np.isin(column, np.nonzero(gap & ~vox.contains(joints))[0])
        if not off.all():
            starts, ends, column = starts[~off], ends[~off], column[~off]
    if vox is None:
        dist = np.linalg.norm(_closest_on_segments(Vw, starts, ends) - Vw[:, None, :], axis=2)
        vis = np.ones_like(dist, dtype=bool)
    else:
        dist, vis = _nearest_visible(vox, Vw, starts, ends, candidates, every=method == "distance")
    fallback, _ = _column_indicator(dist, np.ones_like(vis), column, J)
    part = _parts(len(Vw), Fw)  # one labelling for the heat solve's blind parts and the rigid-part rule
    W = None
    if method == "heat" and len(Fw):
        try:
            W = _heat(Vw, Fw, part, dist, vis, column, J, sharpness)
        except (RuntimeError, MemoryError):
            W = None  # a singular or too large factorisation: the distance blend below still answers
    if W is None or not np.all(np.isfinite(W)):
        W = _distance(dist, vis, column, J)
    W = _finish(W, fallback, min_weight)
    if rigid is not None and len(Fw):
        W = _rigid_parts(W, part, rigid)
    out[keep] = W[inverse]
    return out
