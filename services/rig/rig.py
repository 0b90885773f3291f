"""The Rig data model: a joint tree in the mesh's own frame plus dense skin weights.

Invariants (checked by :meth:`Rig.validate`):
- ``joints`` is (J, 3) float32, finite;
- ``parents`` is (J,) int64 with exactly one ``-1`` (the root) at index 0 and ``parents[j] < j`` for every other
  joint, so a single forward pass visits parents before children;
- ``names`` are J unique non-empty strings;
- ``weights`` is None or (V, J) float32, non-negative, every row summing to 1 (rows of vertices that no joint
  influences are not allowed: assign them before building the Rig).
Rest rotations are identity: a joint's rest local transform is the translation ``joints[j] - joints[parents[j]]``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


class RigError(ValueError):
    """A rig that breaks one of the invariants; the message names the problem."""


@dataclass
class Rig:
    joints: np.ndarray
    parents: np.ndarray
    names: list[str]
    weights: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.joints = np.asarray(self.joints, dtype=np.float32).reshape(-1, 3)
        self.parents = np.asarray(self.parents, dtype=np.int64).reshape(-1)
        self.names = [str(n) for n in self.names]
        if self.weights is not None:
            self.weights = np.asarray(self.weights, dtype=np.float32)

    @property
    def num_joints(self) -> int:
        return int(self.joints.shape[0])

    @property
    def root(self) -> int:
        return 0

    def bones(self) -> np.ndarray:
        """(J-1, 2) int64 (parent, child) index pairs."""
        child = np.nonzero(self.parents >= 0)[0]
        return np.stack([self.parents[child], child], axis=1)

    def children(self) -> list[list[int]]:
        out: list[list[int]] = [[] for _ in range(self.num_joints)]
        for j, p in enumerate(self.parents):
            if p >= 0:
                out[int(p)].append(j)
        return out

    def local_offsets(self) -> np.ndarray:
        """(J, 3) rest translation of each joint relative to its parent (the root's is its position)."""
        off = self.joints.copy()
        nonroot = self.parents >= 0
        off[nonroot] -= self.joints[self.parents[nonroot]]
        return off

    def validate(self, num_vertices: int | None = None) -> "Rig":
        J = self.num_joints
        if J == 0:
            raise RigError("rig has no joints")
        if not np.all(np.isfinite(self.joints)):
            raise RigError("joint positions contain NaN or Inf")
        if self.parents.shape != (J,):
            raise RigError(f"parents has shape {self.parents.shape}, expected ({J},)")
        roots = np.nonzero(self.parents < 0)[0]
        if len(roots) != 1 or roots[0] != 0 or self.parents[0] != -1:
            raise RigError(f"rig must have exactly one root at index 0 with parent -1, found roots {roots.tolist()}")
        if J > 1 and not np.all(self.parents[1:] < np.arange(1, J)):
            bad = int(np.nonzero(self.parents[1:] >= np.arange(1, J))[0][0]) + 1
            raise RigError(f"joint {bad} ({self.names[bad]!r}) comes before its parent {int(self.parents[bad])}")
        if len(self.names) != J:
            raise RigError(f"{len(self.names)} names for {J} joints")
        if len(set(self.names)) != J or any(not n for n in self.names):
            raise RigError("joint names must be unique and non-empty")
        if self.weights is not None:
            W = self.weights
            if W.ndim != 2 or W.shape[1] != J:
                raise RigError(f"weights have shape {W.shape}, expected (V, {J})")
            if num_vertices is not None and W.shape[0] != num_vertices:
                raise RigError(f"weights have {W.shape[0]} rows for {num_vertices} vertices")
            if not np.all(np.isfinite(W)) or (W < 0).any():
                raise RigError("skin weights must be finite and non-negative")
            sums = W.sum(axis=1)
            if not np.allclose(sums, 1.0, atol=1e-4):
                worst = int(np.argmax(np.abs(sums - 1)))
                raise RigError(f"skin weight rows must sum to 1 (vertex {worst} sums to {sums[worst]:.6f})")
        return self

    @classmethod
    def from_unordered(cls, joints, parents, names, weights=None, root: int | None = None, meta=None) -> "Rig":
        """Build a Rig from any joint order: reorders breadth-first from the root so that parents come first.

        ``parents`` holds -1 for the root (or pass ``root`` explicitly; other -1 entries are then an error).
        """
        joints = np.asarray(joints, dtype=np.float32).reshape(-1, 3)
        parents = np.asarray(parents, dtype=np.int64).reshape(-1)
        J = len(parents)
        if root is None:
            roots = np.nonzero(parents < 0)[0]
            if len(roots) != 1:
                raise RigError(f"expected exactly one root, found {len(roots)}")
            root = int(roots[0])
        kids: list[list[int]] = [[] for _ in range(J)]
        for j, p in enumerate(parents):
            if j != root:
                if not 0 <= p < J:
                    raise RigError(f"joint {j} has parent {int(p)} outside 0..{J - 1}")
                kids[int(p)].append(j)
        order, seen = [root], {root}
        for j in order:
            for c in kids[j]:
                if c in seen:
                    raise RigError("the joint hierarchy has a cycle")
                seen.add(c)
                order.append(c)
        if len(order) != J:
            missing = sorted(set(range(J)) - seen)
            raise RigError(f"joints {missing[:5]} are not connected to the root")
        new_index = np.empty(J, dtype=np.int64)
        new_index[order] = np.arange(J)
        new_parents = np.array([-1] + [int(new_index[parents[j]]) for j in order[1:]], dtype=np.int64)
        w = None if weights is None else np.asarray(weights, dtype=np.float32)[:, order]
        return cls(joints[order], new_parents, [names[j] for j in order], w, dict(meta or {}))
