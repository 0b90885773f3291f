"""Joint orders for the skeleton sequence (paper §3.2 "Sequence ordering"; method notes §2.4).

- :func:`hierarchical_order`: breadth-first from the root; the joints of one BFS level are sorted spatially
  (ascending z, then y, then x, on the 128-grid bins, ties by the raw coordinates and then the input index), or, with
  ``within="siblings"``, only the children of one parent are sorted. This is the **canonical** order: a joint's slot in
  it is its identity (the parent token refers to it; the position indicator names it).
- :func:`random_group_order` + :func:`build_sequence`: the order randomisation with **target-aware position
  indicators**. The 4 tokens of a joint move together; every token of the k-th generated group carries the indicator
  of the canonical slot generated *next* (the (k+1)-th group's joint, or J after the last group); the shape tokens
  carry the indicator of the first group's joint; BOS and EOS carry none (-1). In the canonical order this is
  Puppeteer's inference rule: shape tokens row 0, joint j's tokens row j + 1.
- :func:`shuffle_probability`: the annealing schedule of the paper's eq. (4): r = 1 for the first half of training,
  then linearly down to 0 at three quarters, then 0 (pure hierarchical order).
"""
from __future__ import annotations

import numpy as np

from services.skeleton.tokenizer import BOS, EOS, OFFSET, quantize


def _children(parents: np.ndarray, root: int) -> list[list[int]]:
    J = len(parents)
    kids: list[list[int]] = [[] for _ in range(J)]
    for j, p in enumerate(parents.tolist()):
        if j != root and p >= 0:
            kids[p].append(j)
    return kids


def hierarchical_order(joints, parents, within: str = "level") -> np.ndarray:
    """(J, 3) joints, (J,) parents (-1 at the single root; any index order) -> (J,) int64 input indices in the
    canonical order. ``within``: 'level' (sort each BFS level by z-y-x) or 'siblings' (sort each joint's children).
    Joints the root does not reach are appended, also sorted, so the result is always a permutation."""
    joints = np.asarray(joints, dtype=np.float64).reshape(-1, 3)
    parents = np.asarray(parents, dtype=np.int64).reshape(-1)
    J = len(joints)
    roots = np.nonzero(parents < 0)[0]
    root = int(roots[0]) if len(roots) else 0
    q = quantize(joints)
    kids = _children(parents, root)

    def spatial(idx: list[int]) -> list[int]:
        if len(idx) < 2:
            return list(idx)
        a = np.asarray(idx)
        keys = (a, joints[a, 0], joints[a, 1], joints[a, 2], q[a, 0], q[a, 1], q[a, 2])
        return a[np.lexsort(keys)].tolist()  # last key is primary: z bin, y bin, x bin, then raw z, y, x, index

    order: list[int] = []
    seen = {root}
    level = [root]
    while level:
        order.extend(level)
        nxt: list[int] = []
        for v in level:
            ch = [c for c in kids[v] if c not in seen]
            seen.update(ch)
            nxt.extend(spatial(ch) if within == "siblings" else ch)
        level = spatial(nxt) if within == "level" else nxt
    if len(order) < J:
        order.extend(spatial([j for j in range(J) if j not in seen]))
    return np.asarray(order, dtype=np.int64)


def canonicalize(joints, parents, within: str = "level") -> tuple[np.ndarray, np.ndarray]:
    """Reorder a tree canonically: (joints (J, 3), parents (J,)) -> same, root at 0, parents[j] < j.
    Unreached joints (a forest) keep parent -1."""
    joints = np.asarray(joints, dtype=np.float64).reshape(-1, 3)
    parents = np.asarray(parents, dtype=np.int64).reshape(-1)
    order = hierarchical_order(joints, parents, within)
    index = np.empty(len(order), dtype=np.int64)
    index[order] = np.arange(len(order))
    new_parents = np.where(parents[order] >= 0, index[np.maximum(parents[order], 0)], -1)
    new_parents[0] = -1
    return joints[order], new_parents


def shuffle_probability(progress: float) -> float:
    """Eq. (4) with progress = epoch / E in [0, 1]: 1 on [0, 1/2], 1 - (progress - 1/2) / (1/4) on [1/2, 3/4],
    0 after."""
    if progress <= 0.5:
        return 1.0
    if progress >= 0.75:
        return 0.0
    return float(1.0 - (progress - 0.5) / 0.25)


def random_group_order(num_joints: int, rng: np.random.Generator, p_shuffle: float) -> np.ndarray:
    """(J,) generation order of canonical slots: a uniform random permutation with probability ``p_shuffle``,
    else the canonical order 0..J-1."""
    if num_joints > 1 and rng.random() < p_shuffle:
        return rng.permutation(num_joints).astype(np.int64)
    return np.arange(num_joints, dtype=np.int64)


def build_sequence(joints, parents, perm=None) -> tuple[np.ndarray, np.ndarray, int]:
    """Canonical tree (joints (J, 3) in [-0.5, 0.5], parents (J,) canonical indices, root -1) and a generation
    order ``perm`` (J,) (default canonical) -> (tokens (4J + 2,), indicators (4J + 2,) with -1 = none,
    prefix indicator for the shape tokens).

    Group k holds joint perm[k] as (x, y, z, parent value = canonical parent + 1, 0 for the root); its 4 tokens
    carry indicator perm[k + 1] (J for the last group)."""
    joints = np.asarray(joints, dtype=np.float64).reshape(-1, 3)
    parents = np.asarray(parents, dtype=np.int64).reshape(-1)
    J = len(joints)
    perm = np.arange(J, dtype=np.int64) if perm is None else np.asarray(perm, dtype=np.int64)
    body = np.empty((J, 4), dtype=np.int64)
    body[:, :3] = quantize(joints[perm]) + OFFSET
    body[:, 3] = parents[perm] + 1 + OFFSET
    tokens = np.concatenate([[BOS], body.reshape(-1), [EOS]]).astype(np.int64)
    nxt = np.append(perm[1:], J)
    ind = np.concatenate([[-1], np.repeat(nxt, 4), [-1]]).astype(np.int64)
    return tokens, ind, int(perm[0]) if J else 0


def canonical_indicators(num_tokens: int) -> np.ndarray:
    """Indicators of the first ``num_tokens`` sequence tokens (BOS first) in the canonical order:
    BOS -1, then token t >= 1 gets 1 + (t - 1) // 4."""
    t = np.arange(num_tokens)
    return np.where(t == 0, -1, 1 + (t - 1) // 4).astype(np.int64)
