"""The RigNet text rig format (used by RigNet, MagicArticulate and Puppeteer) to and from :class:`Rig`.

One entity per line, whitespace-separated::

    joints <name> <x> <y> <z>
    root <name>
    hier <parent> <child>
    skin <vertex_index> <joint> <weight> [<joint> <weight> ...]

Vertex indices follow the OBJ ``v`` order of the mesh the rig belongs to (load that OBJ with
``load_mesh(..., keep_vertex_order=True)``). Reading rules:

- a child named by several ``hier`` lines keeps the first parent (Puppeteer's loader does the same);
- skin weights are renormalised per vertex; a ``skin`` line whose weights sum to 0 counts as missing;
- a file without any ``skin`` line gives a Rig with ``weights=None``;
- **unskinned vertices** (no ``skin`` line) are an error, unless ``fill_unskinned=True`` and ``vertices`` are
  given: each such vertex is then bound with weight 1 to its nearest joint (Euclidean, rest pose).
"""
from __future__ import annotations

import os
import re

import numpy as np
from scipy.spatial import cKDTree

from services.assets.errors import AssetError
from services.rig.rig import Rig, RigError


def read_rignet(path: str | os.PathLike, vertices: np.ndarray | None = None, fill_unskinned: bool = False) -> Rig:
    """Read a RigNet rig file; see :func:`parse_rignet`."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise AssetError("rig_invalid", f"cannot read rig file {os.fspath(path)!r}: {e.strerror}") from None
    return parse_rignet(data, vertices, fill_unskinned)


def parse_rignet(text: str | bytes, vertices: np.ndarray | None = None, fill_unskinned: bool = False) -> Rig:
    """Parse RigNet rig text (str or UTF-8 bytes) into a validated :class:`Rig`.

    ``vertices`` (V, 3), when given, fixes the vertex count V (skin indices must be < V) and enables
    ``fill_unskinned``; without it V is the largest skin index + 1. Returns joints (J, 3), weights (V, J) or None.
    Raises ``AssetError('rig_invalid')`` naming the first bad line.
    """
    names: list[str] = []
    index: dict[str, int] = {}
    positions: list[tuple[float, float, float]] = []
    hier: list[tuple[str, str, int]] = []
    skins: dict[int, list[tuple[str, float]]] = {}
    root_name: str | None = None

    if isinstance(text, bytes):
        try:
            text = text.decode("utf-8")
        except UnicodeDecodeError as e:
            raise AssetError("rig_invalid", f"rig text is not UTF-8 ({e})") from None
    for lineno, line in enumerate(text.splitlines(), start=1):
        tok = line.split()
        if not tok or tok[0].startswith("#"):
            continue
        kind = tok[0]
        try:
            if kind == "joints":
                if len(tok) != 5:
                    raise ValueError("expected 'joints name x y z'")
                if tok[1] in index:
                    raise ValueError(f"joint {tok[1]!r} defined twice")
                index[tok[1]] = len(names)
                names.append(tok[1])
                positions.append((float(tok[2]), float(tok[3]), float(tok[4])))
            elif kind == "root":
                if len(tok) != 2:
                    raise ValueError("expected 'root name'")
                if root_name is not None and root_name != tok[1]:
                    raise ValueError(f"second root {tok[1]!r} (root is already {root_name!r})")
                root_name = tok[1]
            elif kind == "hier":
                if len(tok) != 3:
                    raise ValueError("expected 'hier parent child'")
                hier.append((tok[1], tok[2], lineno))
            elif kind == "skin":
                if len(tok) < 4 or len(tok) % 2 != 0:
                    raise ValueError("expected 'skin vertex joint weight [joint weight ...]'")
                v = int(tok[1])
                if v < 0:
                    raise ValueError(f"negative vertex index {v}")
                if v in skins:
                    raise ValueError(f"vertex {v} has two skin lines")
                skins[v] = [(tok[i], float(tok[i + 1])) for i in range(2, len(tok), 2)]
            else:
                raise ValueError(f"unknown line type {kind!r}")
        except ValueError as e:
            raise AssetError("rig_invalid", f"rig line {lineno}: {e}") from None

    if not names:
        raise AssetError("rig_invalid", "rig has no 'joints' lines")
    if root_name is None:
        raise AssetError("rig_invalid", "rig has no 'root' line")
    if root_name not in index:
        raise AssetError("rig_invalid", f"root {root_name!r} is not a declared joint")
    joints = np.asarray(positions, dtype=np.float64)
    if not np.all(np.isfinite(joints)):
        raise AssetError("rig_invalid", "joint positions contain NaN or Inf")

    parents = np.full(len(names), -1, dtype=np.int64)
    for parent, child, lineno in hier:
        for n in (parent, child):
            if n not in index:
                raise AssetError("rig_invalid", f"rig line {lineno}: unknown joint {n!r}")
        if parents[index[child]] < 0:  # first occurrence wins
            parents[index[child]] = index[parent]
    root = index[root_name]
    if parents[root] >= 0:
        raise AssetError("rig_invalid", f"root {root_name!r} has a parent")
    orphans = [names[j] for j in range(len(names)) if parents[j] < 0 and j != root]
    if orphans:
        raise AssetError("rig_invalid", f"joints {orphans[:5]} have no 'hier' parent and are not the root")

    weights = _dense_weights(skins, index, vertices, fill_unskinned, joints) if skins else None
    try:
        return Rig.from_unordered(joints, parents, names, weights, root=root).validate()
    except RigError as e:
        raise AssetError("rig_invalid", f"rig is invalid: {e}") from None


def _dense_weights(skins: dict[int, list[tuple[str, float]]], index: dict[str, int], vertices, fill_unskinned: bool,
                   joints: np.ndarray) -> np.ndarray:
    """(V, J) float64 rows summing to 1, from the parsed skin lines (joint names, raw weights)."""
    num_vertices = max(skins) + 1 if vertices is None else len(vertices)
    W = np.zeros((num_vertices, len(index)), dtype=np.float64)
    for v, pairs in skins.items():
        if v >= num_vertices:
            raise AssetError("rig_invalid", f"skin line for vertex {v} but the mesh has {num_vertices} vertices")
        for name, w in pairs:
            if name not in index:
                raise AssetError("rig_invalid", f"skin line for vertex {v} names unknown joint {name!r}")
            W[v, index[name]] += w
    return complete_weights(W, joints, vertices, fill_unskinned)


def complete_weights(W: np.ndarray, joints: np.ndarray, vertices: np.ndarray | None = None,
                     fill_unskinned: bool = False) -> np.ndarray:
    """Check raw (V, J) weights and renormalise rows to sum 1 (float64).

    Weights must be finite and >= 0. Rows summing to 0 are unskinned vertices: an ``AssetError('rig_invalid')``,
    or, with ``fill_unskinned`` and ``vertices`` (V, 3), weight 1 on the joint nearest to the vertex
    (``joints`` (J, 3), same frame).
    """
    W = np.asarray(W, dtype=np.float64)
    if not np.all(np.isfinite(W)) or (W < 0).any():
        raise AssetError("rig_invalid", "skin weights must be finite and non-negative")
    sums = W.sum(axis=1)
    missing = np.nonzero(sums <= 0)[0]
    if len(missing):
        if not (fill_unskinned and vertices is not None):
            raise AssetError("rig_invalid", f"{len(missing)} vertices have no skin weights (first: "
                                            f"{missing[:5].tolist()}); pass vertices and fill_unskinned=True to bind"
                                            " them to the nearest joint")
        tree = cKDTree(np.asarray(joints, dtype=np.float64))
        _, nearest = tree.query(np.asarray(vertices, dtype=np.float64)[missing])
        W = W.copy()
        W[missing, nearest] = 1.0
        sums = W.sum(axis=1)
    return W / sums[:, None]


_WS = re.compile(r"\s+")


def rignet_names(names: list[str]) -> list[str]:
    """Names usable in the text format: whitespace runs become ``_``; clashes created that way get ``_2``, ``_3``..."""
    out: list[str] = []
    taken: set[str] = set()
    for n in names:
        base = _WS.sub("_", n.strip()) or "joint"
        cand, k = base, 2
        while cand in taken:
            cand, k = f"{base}_{k}", k + 1
        taken.add(cand)
        out.append(cand)
    return out


def format_rignet(rig: Rig, min_weight: float = 1e-6) -> str:
    """The RigNet text of ``rig``: joint lines in rig order, then root, hier (parent order) and skin lines.

    Names are made whitespace-free with :func:`rignet_names`. Skin weights below ``min_weight`` are left out
    (the reader renormalises). Coordinates are written with 8 decimals, weights with 6.
    """
    rig.validate()
    names = rignet_names(rig.names)
    lines = [f"joints {n} {x:.8f} {y:.8f} {z:.8f}" for n, (x, y, z) in zip(names, rig.joints.astype(np.float64))]
    lines.append(f"root {names[0]}")
    lines += [f"hier {names[p]} {names[c]}" for p, c in rig.bones()]
    if rig.weights is not None:
        for v, row in enumerate(rig.weights):
            js = np.nonzero(row >= min_weight)[0]
            lines.append(f"skin {v} " + " ".join(f"{names[j]} {row[j]:.6f}" for j in js))
    return "\n".join(lines) + "\n"


def write_rignet(rig: Rig, path: str | os.PathLike, min_weight: float = 1e-6) -> None:
    """Write :func:`format_rignet` of ``rig`` to ``path`` (UTF-8)."""
    with open(path, "w", encoding="utf-8") as f:
        f.write(format_rignet(rig, min_weight))
