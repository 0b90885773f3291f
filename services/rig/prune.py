"""Drop helper joints (IK/pole targets, end tips, unweighted extra roots) from a skinned Rig.

The rule, in two steps on the joint tree:

1. a joint is **kept** when its subtree (itself and all descendants) holds a joint with skin weight above
   ``eps`` on some vertex; everything else weighs nothing and drives nothing, so dropping it changes no
   skinned vertex. Dropped joints are whole subtrees, so the kept tree stays connected under the root.
2. while the root weighs nothing and has exactly one kept child, the root is dropped and that child becomes
   the root (an unweighted "Root"/armature bone above the hips). Nothing it carried is lost, and the new
   root can take the root translation of a :class:`~services.rig.motion.Motion`.

Skin weights of dropped joints are all zero, so the kept weight rows still sum to 1.
"""
from __future__ import annotations

import numpy as np

from services.rig.rig import Rig, RigError


def prune_helper_joints(rig: Rig, eps: float = 0.0) -> tuple[Rig, np.ndarray]:
    """Return (pruned Rig, kept (J',) int64 old joint indices in the new order: ``new.joints == rig.joints[kept]``).

    ``rig`` must have weights (V, J); a joint "weighs something" when its column max exceeds ``eps``.
    """
    rig.validate()
    if rig.weights is None:
        raise RigError("pruning helper joints needs skin weights")
    J = rig.num_joints
    live = rig.weights.max(axis=0) > eps if len(rig.weights) else np.zeros(J, dtype=bool)
    weighted = live.copy()
    for j in range(J - 1, 0, -1):  # children come after parents: one backward pass fills subtrees
        live[rig.parents[j]] |= live[j]
    live[0] = True

    kids = [[] for _ in range(J)]
    for j in range(1, J):
        if live[j]:
            kids[int(rig.parents[j])].append(j)
    root = 0
    while not weighted[root] and len(kids[root]) == 1:
        root = kids[root][0]

    # the new root's ancestors are gone; keep the subtree under it
    keep = np.zeros(J, dtype=bool)
    keep[root] = True
    for j in range(root + 1, J):
        keep[j] = live[j] and keep[rig.parents[j]]
    kept = np.nonzero(keep)[0]
    new_index = np.full(J, -1, dtype=np.int64)
    new_index[kept] = np.arange(len(kept))
    parents = np.where(kept == root, -1, new_index[rig.parents[kept]])
    pruned = Rig(rig.joints[kept], parents, [rig.names[j] for j in kept], rig.weights[:, kept], dict(rig.meta))
    return pruned.validate(), kept
