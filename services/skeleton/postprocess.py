"""The official skeleton post-processing (method notes §2.5, §6.1), applied to predictions and GT alike.

All coordinates are in the [-0.5, 0.5] point-cloud bbox frame. Semantics follow the public
``merge_duplicate_joints_and_fix_bones`` / ``ensure_skeleton_connectivity`` code:

- **merge** (:func:`merge_duplicate_joints`): visiting joints in index order, each unvisited joint ``i`` groups the
  unvisited joints ``j > i`` closer than ``tolerance`` to it (not transitively); every group collapses onto the root
  when the root is in it, else onto its first joint, which keeps its own position. Self-loop bones and repeated
  (parent, child) pairs are dropped, then joints used by no bone (other than the root) are removed, keeping order.
- **connectivity** (:func:`ensure_connectivity`): while the bone graph has several components, take the globally
  closest joint pair between two components (components listed by breadth-first search from the lowest index; the
  first strict minimum wins); closer than ``threshold`` the second joint merges into the first (no position change),
  otherwise a bone (first, second) is added. The official threshold is 8 x the merge tolerance = 0.02.

:func:`postprocess_bones` chains both, as the evaluator needs; :func:`postprocess_skeleton` also turns the result into
a Rig-ordered tree (breadth-first from the root: parents before children, root at index 0).
"""
from __future__ import annotations

from collections import deque

import numpy as np
from scipy.spatial.distance import cdist

MERGE_TOLERANCE = 0.0025
CONNECT_FACTOR = 8  # connectivity threshold = CONNECT_FACTOR x merge tolerance (0.02)


def _as_bones(bones) -> np.ndarray:
    return np.asarray(bones, dtype=np.int64).reshape(-1, 2)


def merge_duplicate_joints(
    joints: np.ndarray, bones: np.ndarray, root: int | None = None, tolerance: float = MERGE_TOLERANCE
) -> tuple[np.ndarray, np.ndarray, int | None, np.ndarray]:
    """Merge joints closer than ``tolerance`` and clean the bones.

    joints (J, 3); bones (B, 2) (parent, child) indices; root index or None.
    Returns (joints (J', 3), bones (B', 2), root index in the new numbering or None, source (J',) int64: the input
    index each output joint comes from).
    """
    joints = np.asarray(joints, dtype=np.float64).reshape(-1, 3)
    bones = _as_bones(bones)
    J = len(joints)
    rep = np.arange(J)
    used = np.zeros(J, dtype=bool)
    for i in range(J):
        if used[i]:
            continue
        used[i] = True
        close = np.nonzero(~used[i + 1:] & (np.linalg.norm(joints[i + 1:] - joints[i], axis=1) < tolerance))[0] + i + 1
        used[close] = True
        group = np.concatenate([[i], close])
        rep[group] = root if root is not None and root in group else i
    new_root = None if root is None else int(rep[root])

    kept_bones: list[tuple[int, int]] = []
    seen: set[tuple[int, int]] = set()
    for p, c in zip(rep[bones[:, 0]].tolist(), rep[bones[:, 1]].tolist()):
        if p != c and (p, c) not in seen:
            seen.add((p, c))
            kept_bones.append((p, c))
    alive = {j for bone in kept_bones for j in bone}
    if new_root is not None:
        alive.add(new_root)
    source = np.array(sorted(alive), dtype=np.int64)
    index = np.full(J, -1, dtype=np.int64)
    index[source] = np.arange(len(source))
    out_bones = index[np.array(kept_bones, dtype=np.int64).reshape(-1, 2)]
    return joints[source], out_bones, None if new_root is None else int(index[new_root]), source


def _components(n: int, bones: np.ndarray) -> list[list[int]]:
    """Connected components of the undirected bone graph, each in breadth-first order from its lowest joint."""
    nbrs: list[list[int]] = [[] for _ in range(n)]
    for p, c in bones.tolist():
        nbrs[p].append(c)
        nbrs[c].append(p)
    seen = np.zeros(n, dtype=bool)
    out = []
    for start in range(n):
        if seen[start]:
            continue
        seen[start] = True
        comp, queue = [], deque([start])
        while queue:
            v = queue.popleft()
            comp.append(v)
            for w in nbrs[v]:
                if not seen[w]:
                    seen[w] = True
                    queue.append(w)
        out.append(comp)
    return out


def ensure_connectivity(
    joints: np.ndarray,
    bones: np.ndarray,
    root: int | None = None,
    threshold: float = CONNECT_FACTOR * MERGE_TOLERANCE,
    source: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, int | None, np.ndarray]:
    """Join the bone graph's components, closest pair first (merge below ``threshold``, else add a bone).

    joints (J, 3); bones (B, 2); root or None; source (J,) labels carried along (default: arange(J)).
    Returns (joints (J', 3), bones (B', 2), root or None, source (J',)).
    """
    joints = np.asarray(joints, dtype=np.float64).reshape(-1, 3)
    bones = [tuple(b) for b in _as_bones(bones).tolist()]
    source = np.arange(len(joints), dtype=np.int64) if source is None else np.asarray(source, dtype=np.int64)
    for _ in range(len(joints) + 1):
        comps = _components(len(joints), np.array(bones, dtype=np.int64).reshape(-1, 2))
        if len(comps) <= 1:
            break
        best, pair = np.inf, None
        for a in range(len(comps)):
            for b in range(a + 1, len(comps)):
                d = cdist(joints[comps[a]], joints[comps[b]])
                k = np.unravel_index(int(np.argmin(d)), d.shape)
                if d[k] < best:
                    best, pair = float(d[k]), (comps[a][k[0]], comps[b][k[1]])
        keep, drop = pair
        if best >= threshold:
            bones.append((keep, drop))
            continue
        remap = np.arange(len(joints))
        remap[drop] = keep
        remap = remap - (remap > drop)
        bones = [(int(remap[p]), int(remap[c])) for p, c in bones if remap[p] != remap[c]]
        if root is not None:
            root = int(remap[root])
        joints = np.delete(joints, drop, axis=0)
        source = np.delete(source, drop)
    return joints, np.array(bones, dtype=np.int64).reshape(-1, 2), root, source


def postprocess_bones(
    joints: np.ndarray, bones: np.ndarray, root: int | None = None, tolerance: float = MERGE_TOLERANCE
) -> tuple[np.ndarray, np.ndarray]:
    """Merge (``tolerance``) then connectivity (8 x ``tolerance``), as the official evaluator does.

    joints (J, 3) in the [-0.5, 0.5] frame; bones (B, 2) (parent, child). Returns (joints (J', 3), bones (B', 2)).
    The bones may still hold a cycle or a (child, parent) duplicate, exactly as the official code leaves them.
    """
    j, b, r, s = merge_duplicate_joints(joints, bones, root, tolerance)
    j, b, _, _ = ensure_connectivity(j, b, r, CONNECT_FACTOR * tolerance, s)
    return j, b


def bones_to_tree(joints: np.ndarray, bones: np.ndarray, root: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Breadth-first tree from ``root`` over the undirected bones (neighbours visited in bone order).

    Extra edges of a cycle are dropped; joints the root cannot reach are dropped.
    Returns (joints (J', 3) in Rig order, parents (J',) with -1 at index 0, order (J',): input index of each joint).
    """
    joints = np.asarray(joints, dtype=np.float64).reshape(-1, 3)
    nbrs: list[list[int]] = [[] for _ in range(len(joints))]
    for p, c in _as_bones(bones).tolist():
        nbrs[p].append(c)
        nbrs[c].append(p)
    order, parent, seen = [root], {root: -1}, {root}
    for v in order:
        for w in nbrs[v]:
            if w not in seen:
                seen.add(w)
                parent[w] = v
                order.append(w)
    index = {v: i for i, v in enumerate(order)}
    parents = np.array([-1] + [index[parent[v]] for v in order[1:]], dtype=np.int64)
    order = np.array(order, dtype=np.int64)
    return joints[order], parents, order


def postprocess_skeleton(
    joints: np.ndarray, parents: np.ndarray, tolerance: float = MERGE_TOLERANCE
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Official post-processing of a joint tree, returned as a Rig-ordered tree.

    joints (J, 3) in the [-0.5, 0.5] frame; parents (J,) with -1 for roots (the first -1 is the root; further -1
    entries are parts the connectivity step joins). Returns (joints (J', 3), parents (J',) with parents before
    children and the root at 0, source (J',) int64: the input joint each output joint comes from). J' >= 1.
    """
    joints = np.asarray(joints, dtype=np.float64).reshape(-1, 3)
    parents = np.asarray(parents, dtype=np.int64).reshape(-1)
    roots = np.nonzero(parents < 0)[0]
    root = int(roots[0]) if len(roots) else 0
    child = np.nonzero(parents >= 0)[0]
    bones = np.stack([parents[child], child], axis=1)
    j, b, r, s = merge_duplicate_joints(joints, bones, root, tolerance)
    j, b, r, s = ensure_connectivity(j, b, r, CONNECT_FACTOR * tolerance, s)
    j, p, order = bones_to_tree(j, b, r)
    return j, p, s[order]
