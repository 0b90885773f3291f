"""Skeleton tokens, with the official vocabulary (method notes §2.3–2.4), so official checkpoints map onto it.

Vocabulary: 131 ids. ``BOS = 0``, ``EOS = 1``, ``PAD = 2``; a coordinate bin or a parent value ``v`` in 0..127 is the
token ``v + 3``. Coordinates live in the [-0.5, 0.5] point-cloud bbox frame on a 128 grid: bin
``floor((c + 0.5) * 128)`` clipped to 0..127, decoded at the bin **centre** ``(v + 0.5) / 128 - 0.5`` by default
(the official decoder uses the lower edge ``v / 128 - 0.5``; ``centre=False`` reproduces it).

**Joint mode** (the default, 4 tokens per joint): ``[BOS, x0, y0, z0, p0, x1, y1, z1, p1, ..., EOS]`` where the
parent value is 0 for the root and ``parent index + 1`` otherwise. The index is a joint's *canonical* index (its
slot in the hierarchical order); in the canonical order it equals the sequence position, so at inference the parent
slot points at an already generated joint.

**Bone mode** (comparison, 6 tokens per bone, MagicArticulate style): ``[BOS, px, py, pz, cx, cy, cz, ..., EOS]``,
one group per non-root joint (parent then child coordinates); decoding rebuilds joints from the unique coordinates.
"""
from __future__ import annotations

import numpy as np

N_BINS = 128
BOS, EOS, PAD = 0, 1, 2
OFFSET = 3
VOCAB_SIZE = N_BINS + OFFSET  # 131
TOKENS_PER_JOINT = 4
TOKENS_PER_BONE = 6
MAX_JOINTS = 101              # official cap (101 joints -> 663-token context with 257 shape tokens)
MAX_PARENT_VALUE = N_BINS - 1  # parents share the coordinate vocabulary: at most 127 joints can be addressed


class TokenError(ValueError):
    """A token sequence that does not decode to a skeleton."""


def quantize(coords) -> np.ndarray:
    """(..., 3) coordinates in [-0.5, 0.5] -> (..., 3) int64 bins in 0..127 (outside values are clipped)."""
    c = np.asarray(coords, dtype=np.float64)
    return np.clip(np.floor((c + 0.5) * N_BINS), 0, N_BINS - 1).astype(np.int64)


def dequantize(bins, centre: bool = True) -> np.ndarray:
    """(..., 3) bins -> (..., 3) float64 coordinates: bin centres (default) or lower edges (official)."""
    b = np.asarray(bins, dtype=np.float64)
    return (b + (0.5 if centre else 0.0)) / N_BINS - 0.5


def encode_joints(joints, parents) -> np.ndarray:
    """(J, 3) joints in the [-0.5, 0.5] frame and (J,) parents (-1 for the root, else a joint index, any order)
    -> (4J + 2,) int64 tokens ``[BOS, x, y, z, p, ..., EOS]``."""
    joints = np.asarray(joints, dtype=np.float64).reshape(-1, 3)
    parents = np.asarray(parents, dtype=np.int64).reshape(-1)
    J = len(joints)
    if len(parents) != J:
        raise TokenError(f"{len(parents)} parents for {J} joints")
    if J + 1 > N_BINS:
        raise TokenError(f"{J} joints: parent values can address at most {MAX_PARENT_VALUE} joints")
    if np.any(parents >= J) or np.any(parents < -1):
        raise TokenError("a parent index is out of range")
    body = np.empty((J, 4), dtype=np.int64)
    body[:, :3] = quantize(joints) + OFFSET
    body[:, 3] = parents + 1 + OFFSET  # root -1 -> value 0
    return np.concatenate([[BOS], body.reshape(-1), [EOS]]).astype(np.int64)


def _body(tokens, group: int) -> np.ndarray:
    """The values (token - OFFSET) between an optional BOS and the first EOS/PAD, checked to be whole groups of
    ``group`` non-special tokens; raises TokenError otherwise."""
    t = np.asarray(tokens, dtype=np.int64).reshape(-1)
    if len(t) and t[0] == BOS:
        t = t[1:]
    stop = np.nonzero((t == EOS) | (t == PAD))[0]
    if len(stop):
        t = t[: stop[0]]
    if len(t) % group:
        raise TokenError(f"{len(t)} skeleton tokens is not a multiple of {group}")
    if np.any(t < OFFSET) or np.any(t >= VOCAB_SIZE):
        raise TokenError("a special or out-of-vocabulary token inside the skeleton")
    return t - OFFSET


def decode_joints(tokens, centre: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Tokens (with or without BOS / EOS / trailing PAD) -> (joints (J, 3) float64, parents (J,) int64, -1 = root).

    Strict: raises TokenError when the body is not a multiple of 4 tokens, holds a special token, or a parent
    value points outside the sequence. Several roots (parent value 0) are returned as several -1 entries.
    """
    body = _body(tokens, TOKENS_PER_JOINT).reshape(-1, TOKENS_PER_JOINT)
    parents = body[:, 3] - 1
    if np.any(parents >= len(body)):
        raise TokenError("a parent value points past the last joint")
    return dequantize(body[:, :3], centre), parents


def encode_bones(joints, parents) -> np.ndarray:
    """(J, 3) joints and (J,) parents -> (6B + 2,) tokens ``[BOS, parent xyz, child xyz, ..., EOS]``, one group
    per non-root joint in index order."""
    joints = np.asarray(joints, dtype=np.float64).reshape(-1, 3)
    parents = np.asarray(parents, dtype=np.int64).reshape(-1)
    child = np.nonzero(parents >= 0)[0]
    q = quantize(joints) + OFFSET
    body = np.concatenate([q[parents[child]], q[child]], axis=1)
    return np.concatenate([[BOS], body.reshape(-1), [EOS]]).astype(np.int64)


def decode_bones(tokens, centre: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Bone-mode tokens -> (joints (J, 3) float64 unique coordinates, bones (B, 2) int64 (parent, child)).
    Bones with identical endpoints are dropped (as the official code does)."""
    ends = _body(tokens, TOKENS_PER_BONE).reshape(-1, 2, 3)
    uniq, inverse = np.unique(ends.reshape(-1, 3), axis=0, return_inverse=True)
    bones = inverse.reshape(-1, 2)
    bones = bones[bones[:, 0] != bones[:, 1]]
    return dequantize(uniq, centre), bones.astype(np.int64)
