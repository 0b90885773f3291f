"""Template-free skeleton from the mesh alone: solid voxels -> TEASAR curve skeleton -> joint tree.

Pipeline, in the mesh's own frame (``size`` = the longest bounding-box side):

1. :func:`solid_voxels`: a grid of ``resolution`` cells along the longest side (coarser for bulky shapes, so that at
   most 300k cells); a cell is solid when the generalised winding number at its centre has ``|w| > 0.5`` (robust to
   holes, inner faces, overlapping components, flipped orientation) or when the surface crosses it (so sheets and
   parts thinner than a cell survive); enclosed cavities are filled.
2. :func:`_teasar`: per solid part of at least ``min_part`` of the volume, a root at its thickest cell; branches are
   traced from the geodesic extremities (tips of limbs, tail, head, ears) back along the medial ridge until they meet
   the skeleton; a branch that does not reach ``prune`` x size + ``protrude`` x the local radius beyond its anchor
   is a bump and is dropped. Each branch hangs from one cell, so the result is a tree per part whatever the
   topology (a handle, an arm touching the hip).
   Thin ends are then cut: the run of nodes from each leaf whose inscribed radius is at most ``thin`` cells (a
   part one or two cells thick: a fin, an antler, a flat sheet, and the boundary cell at the end of a limb), run
   after run, so a fin's fan of branches goes whole. Artist rigs do not rig such parts (the fish packs: a spine of
   6 joints) and place end joints inside the tip. On the 81 training rigs this takes CD-J2J from 11.11 to 9.68
   (fish 12.85 -> 9.77, people 4.1-4.4 -> 4.0-4.2), on the 19 validation rigs from 6.21 to 5.75; a mesh thin all
   over (thickest point under 4 x ``thin`` cells) is left as it is.
   3-D thinning (``skimage.morphology.skeletonize``, Lee) is not used: it deletes parts whose cross-section is an
   even number of cells wide (scikit-image issue #3757; reproduced here with 4x4-cell bars and cubes).
3. Joints: junctions, ends, the root, Ramer-Douglas-Peucker corners of every chain (tolerance ``corner`` x size) and
   even splits so that no bone is longer than ``bone_length`` x size; bones shorter than ``min_bone`` x size are
   contracted. Every joint is the centre of a solid cell on the skeleton, so it lies inside the mesh.
4. Root: the junction of least eccentricity (tree distance to the farthest joint) of the largest part, ties to the
   thicker one; with no junction, the centre of the chain. Other parts are linked by a bone between the closest
   pair of joints, closest first (as in the official connectivity fix). Joints are ordered breadth-first from the
   root. Over ``max_joints``: bones are lengthened, then leaf branches shorter than the local radius + a growing
   margin are pruned, then the tree is cut breadth-first.

Degenerate inputs never raise and give at least one joint: no finite vertex -> ``root`` at the origin; no extent
(a point, zero-area faces) -> ``root`` at that point; a sphere -> one joint at its centre; a thin strip -> a chain
along it; flat or boxy shapes get their medial axis (a triangle: a 3-branch star; a rectangle: its medial axis with
corner branches; a cube: a star to its 8 corners); a face-less point cloud -> the skeleton of its occupied cells.
"""
from __future__ import annotations

from dataclasses import dataclass

import igl
import numpy as np
import trimesh
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from skimage.graph import MCP_Geometric

from services.rig.rig import Rig

_CUBE = np.ones((3, 3, 3), dtype=bool)  # 26-connectivity


@dataclass(frozen=True)
class Voxels:
    """A solid occupancy grid.

    occupied: (X, Y, Z) bool; origin: (3,) float64 corner of cell (0, 0, 0); pitch: cell edge length;
    extent: the mesh's longest bounding-box side. Cell (i, j, k) has centre ``origin + (ijk + 0.5) * pitch``.
    """

    occupied: np.ndarray
    origin: np.ndarray
    pitch: float
    extent: float

    def centers(self, ijk: np.ndarray) -> np.ndarray:
        """(N, 3) integer cell indices -> (N, 3) float64 cell centres."""
        return self.origin + (np.asarray(ijk, dtype=np.float64) + 0.5) * self.pitch

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) points -> (N,) bool, True where the point lies in a solid cell."""
        ijk = np.floor((np.asarray(points, dtype=np.float64) - self.origin) / self.pitch).astype(np.int64)
        inside = np.all((ijk >= 0) & (ijk < np.array(self.occupied.shape)), axis=1)
        out = np.zeros(len(ijk), dtype=bool)
        out[inside] = self.occupied[tuple(ijk[inside].T)]
        return out


def _finite_geometry(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) float64 vertices and (F, 3) int64 faces, without faces that touch a non-finite vertex."""
    V = np.asarray(mesh.vertices, dtype=np.float64).reshape(-1, 3)
    F = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
    finite = np.all(np.isfinite(V), axis=1)
    if len(F):
        F = F[np.all(finite[F], axis=1)]
    return V, F


def _inside(V: np.ndarray, F: np.ndarray, origin: np.ndarray, pitch: float, surface: np.ndarray) -> np.ndarray:
    """(X, Y, Z) bool: |generalised winding number| > 0.5 at the cell centres of the grid of ``surface``'s shape.

    The winding number is evaluated on every second cell along each axis, then at every cell whose 2x2x2 block or
    a neighbouring block disagrees (``surface``, the cells the surface crosses, are solid anyway and skipped): on
    38 test meshes this differs from evaluating every cell in at most 10 cells of a mesh. Triangles are first split
    to at most 4 cells per edge, which keeps libigl's far-field approximation effective on coarse meshes (2-3x
    faster there, same winding numbers within 1e-2).
    """
    try:
        V, F = trimesh.remesh.subdivide_to_size(V, F, max_edge=4.0 * pitch, max_iter=12)
    except ValueError:
        pass  # a triangle too large to split 12 times: evaluate on the original triangles
    F = np.asarray(F, dtype=np.int64)

    def winding(ijk: np.ndarray) -> np.ndarray:
        return np.abs(igl.fast_winding_number(V, F, origin + (ijk + 0.5) * pitch)) > 0.5

    shape = surface.shape
    coarse = np.stack(np.meshgrid(*[np.arange(0, n, 2) for n in shape], indexing="ij"), axis=-1)
    lattice = winding(coarse.reshape(-1, 3)).reshape(coarse.shape[:3])
    uniform = ndimage.maximum_filter(lattice, size=3) == ndimage.minimum_filter(lattice, size=3)

    def up(a: np.ndarray) -> np.ndarray:
        return a.repeat(2, axis=0).repeat(2, axis=1).repeat(2, axis=2)[: shape[0], : shape[1], : shape[2]]

    inside = up(lattice)
    exact = np.zeros(shape, dtype=bool)
    exact[::2, ::2, ::2] = True
    todo = np.argwhere(~up(uniform) & ~exact & ~surface)
    inside[tuple(todo.T)] = winding(todo)
    return inside


def solid_voxels(
    mesh: trimesh.Trimesh, resolution: int = 80, seed: int = 0, max_cells: int = 300_000
) -> Voxels | None:
    """Solid occupancy of ``mesh`` with ``resolution`` cells along the longest side (2 cells of padding), coarser
    when the bounding box would hold more than ``max_cells`` cells (bulky shapes: the cost grows with the cells).

    Returns None when the mesh has no finite vertex or no extent. ``seed`` fixes the surface sampling.
    """
    V, F = _finite_geometry(mesh)
    V_ok = V[np.all(np.isfinite(V), axis=1)]
    if len(V_ok) == 0:
        return None
    lo, hi = V_ok.min(axis=0), V_ok.max(axis=0)
    extent = float((hi - lo).max())
    if not extent > 0:
        return None
    pitch = max(extent / resolution, float(np.prod(hi - lo + extent / resolution) / max_cells) ** (1 / 3))
    pad = 2
    shape = np.ceil((hi - lo) / pitch).astype(np.int64) + 2 * pad
    origin = lo - pad * pitch
    points = V_ok
    if len(F):
        area = float(trimesh.triangles.area(V[F]).sum())
        n_samples = int(np.clip(8.0 * area / pitch**2, 2_000, 400_000))
        samples, _ = trimesh.sample.sample_surface(trimesh.Trimesh(V, F, process=False), n_samples, seed=seed)
        points = np.vstack([samples, V_ok])
    surface = np.zeros(shape, dtype=bool)
    ijk = np.clip(np.floor((points - origin) / pitch).astype(np.int64), 0, shape - 1)
    surface[tuple(ijk.T)] = True
    occupied = surface | _inside(V, F, origin, pitch, surface) if len(F) else surface
    return Voxels(ndimage.binary_fill_holes(occupied), origin, pitch, extent)


@dataclass
class _SkeletonGraph:
    """A curve skeleton as a forest over cells.

    pos (N, 3) world cell centres; radius (N,) inscribed radius at the cell (world); adj: N neighbour sets.
    """

    pos: np.ndarray
    radius: np.ndarray
    adj: list[set[int]]


def _claim(owner: np.ndarray, path: np.ndarray, ids: np.ndarray, reach: np.ndarray) -> None:
    """Give, in place, the unclaimed cells (``owner`` < 0) closer than ``reach[i]`` cells to ``path[i]`` to ``ids[i]``.

    owner (X, Y, Z) int64; path (P, 3) int cell indices; ids (P,) skeleton node ids; reach (P,) float.
    Each cell is tested against its nearest path cell only.
    """
    r = int(np.ceil(reach.max())) + 1
    lo = np.maximum(path.min(axis=0) - r, 0)
    hi = np.minimum(path.max(axis=0) + r + 1, owner.shape)
    box = tuple(slice(a, b) for a, b in zip(lo, hi))
    mark = np.zeros(tuple(hi - lo), dtype=np.int64)
    mark[tuple((path - lo).T)] = np.arange(1, len(path) + 1)
    dist, nearest = ndimage.distance_transform_edt(mark == 0, return_indices=True)
    near = mark[tuple(nearest)] - 1
    sub = owner[box]
    grab = (sub < 0) & (dist < reach[near])
    sub[grab] = ids[near[grab]]


def _extremities(daf: np.ndarray, solid: np.ndarray, radius: int) -> np.ndarray:
    """Flat indices of the solid cells whose ``daf`` is the largest within ``radius`` 26-steps through the solid,
    farthest first (ties by index). daf, solid: (X, Y, Z)."""
    reach = np.where(solid, daf, -np.inf)
    for _ in range(radius):
        reach = np.where(solid, ndimage.maximum_filter(reach, size=3, mode="constant", cval=-np.inf), -np.inf)
    tips = np.nonzero((solid & (daf >= reach)).ravel())[0]
    return tips[np.lexsort((tips, -daf.ravel()[tips]))]


def _teasar(
    vox: Voxels, min_part: float, scale: float, const: float, spur: float, protrude: float, tip: int
) -> _SkeletonGraph:
    """TEASAR-style curve skeleton of the solid (after Sato et al. 2000 and kimimaro), rooted at each part's centre.

    Per part, the root is the thickest cell (nearest the part's centroid among the cells within half a cell of the
    largest inscribed radius). Targets are the geodesic extremities: cells whose distance from the roots is the
    largest within ``tip`` steps. Farthest first, each unclaimed target is traced back along the cheapest path
    through a penalty field that is large near the boundary (so paths run on the medial ridge), up to the first
    claimed cell; the branch hangs from that cell's owner when it reaches at least ``spur`` cells + ``protrude`` x
    the owner's inscribed radius from it (else it is a bump and its cells go to the owner), and claims the cells
    within ``scale`` x inscribed radius + ``const`` cells of itself. ``vox`` must have a solid cell.
    """
    labels, _ = ndimage.label(vox.occupied, structure=_CUBE)
    part_size = np.bincount(labels.ravel())[1:]
    keep = np.nonzero(part_size >= min_part * part_size.sum())[0] + 1
    solid = np.isin(labels, keep)
    depth = ndimage.distance_transform_edt(solid)

    roots = []
    for part in keep:
        cells = np.argwhere(labels == part)
        d = depth[tuple(cells.T)]
        deep = cells[d >= d.max() - 0.5]
        roots.append(tuple(deep[np.argmin(np.linalg.norm(deep - cells.mean(axis=0), axis=1))].tolist()))
    daf, _ = MCP_Geometric(np.where(solid, 1.0, np.inf), fully_connected=True).find_costs(roots)
    daf = np.where(solid, daf, -1.0)
    penalty = np.where(solid, 1.0 + 1e4 * (1.0 - depth / depth.max()) ** 16, np.inf)
    mcp = MCP_Geometric(penalty, fully_connected=True)
    mcp.find_costs(roots)

    owner = np.where(solid, -1, -2).astype(np.int64)
    cells: list[tuple[int, ...]] = []
    adj: list[set[int]] = []
    for root in roots:
        cells.append(root)
        adj.append(set())
        _claim(owner, np.array([root]), np.array([len(cells) - 1]), np.array([scale * depth[root] + const]))
    for target in _extremities(daf, solid, tip).tolist():
        if owner.flat[target] != -1:
            continue
        branch, anchor = [], -1
        for c in reversed(mcp.traceback(np.unravel_index(target, solid.shape))):
            if owner[c] >= 0:
                anchor = int(owner[c])
                break
            branch.append(c)
        path = np.array(branch[::-1])
        reach = scale * depth[tuple(path.T)] + const
        length = np.linalg.norm(np.diff(np.vstack([cells[anchor], path]), axis=0), axis=1).sum()
        if length < spur + protrude * depth[cells[anchor]]:
            _claim(owner, path, np.full(len(path), anchor), reach)
            continue
        ids = np.arange(len(cells), len(cells) + len(path))
        cells += branch[::-1]
        adj += [set() for _ in branch]
        for a, b in zip([anchor] + ids[:-1].tolist(), ids.tolist()):
            adj[a].add(b)
            adj[b].add(a)
        _claim(owner, path, ids, reach)
    ijk = np.array(cells)
    return _SkeletonGraph(vox.centers(ijk), depth[tuple(ijk.T)] * vox.pitch, adj)


def _chains(adj: list[set[int]], alive: np.ndarray, keys: set[int] = frozenset()) -> list[list[int]]:
    """Maximal paths between key nodes (degree != 2, plus ``keys``) of a forest; each path is listed once."""
    is_key = np.array([alive[v] and (len(adj[v]) != 2 or v in keys) for v in range(len(adj))])
    out, seen = [], set()
    for k in np.nonzero(is_key)[0].tolist():
        for nb in sorted(adj[k]):
            if (k, nb) in seen:
                continue
            path, prev, cur = [k, nb], k, nb
            while not is_key[cur]:
                prev, cur = cur, next(v for v in adj[cur] if v != prev)
                path.append(cur)
            seen.add((path[-1], path[-2]))
            out.append(path)
    return out


def _path_length(pos: np.ndarray, path: list[int]) -> float:
    return float(np.linalg.norm(np.diff(pos[path], axis=0), axis=1).sum())


def _prune(adj: list[set[int]], alive: np.ndarray, graph: _SkeletonGraph, margin: float) -> None:
    """Remove, in place, leaf branches shorter than their junction's radius + ``margin`` (world units), shortest
    first and one per junction per pass, until none is left."""
    while True:
        spurs = []
        for path in _chains(adj, alive):
            if len(adj[path[0]]) == 1 and len(adj[path[-1]]) >= 3:
                path = path[::-1]
            if len(adj[path[0]]) >= 3 and len(adj[path[-1]]) == 1:
                length = _path_length(graph.pos, path)
                if length < graph.radius[path[0]] + margin:
                    spurs.append((length, path))
        if not spurs:
            return
        done: set[int] = set()
        for _, path in sorted(spurs, key=lambda s: (s[0], s[1][0], s[1][-1])):
            if path[0] in done or len(adj[path[0]]) < 3:
                continue
            done.add(path[0])
            adj[path[0]].discard(path[1])
            for v in path[1:]:
                adj[v].clear()
                alive[v] = False


def _trim_thin(adj: list[set[int]], alive: np.ndarray, graph: _SkeletonGraph, thin: float) -> None:
    """Cut, in place, the thin end of every branch: the run of nodes from a leaf up to the first junction or node of
    radius above ``thin`` (world units); repeated until none is cut, so a thin subtree (a fin's fan of branches)
    goes run by run. A tree that is one thin chain is kept."""
    while True:
        cut = False
        for leaf in np.nonzero(alive)[0].tolist():
            if len(adj[leaf]) != 1 or graph.radius[leaf] > thin:
                continue
            run, prev, cur = [leaf], leaf, next(iter(adj[leaf]))
            while len(adj[cur]) == 2 and graph.radius[cur] <= thin:
                run.append(cur)
                prev, cur = cur, next(v for v in adj[cur] if v != prev)
            if len(adj[cur]) == 1:
                continue  # the whole tree is thin
            adj[cur].discard(run[-1])
            for v in run:
                adj[v].clear()
                alive[v] = False
            cut = True
        if not cut:
            return


def _root_node(adj: list[set[int]], alive: np.ndarray, graph: _SkeletonGraph, tie: float) -> int:
    """The junction of least eccentricity in the largest part (within ``tie``: thicker, then lower index); the
    chain centre if the part has no junction."""
    n = len(adj)
    rows = [a for a in range(n) for b in adj[a]]
    cols = [b for a in range(n) for b in adj[a]]
    length = np.linalg.norm(graph.pos[rows] - graph.pos[cols], axis=1) + 1e-12
    tree = coo_matrix((length, (rows, cols)), shape=(n, n)).tocsr()
    _, comp = connected_components(tree, directed=False)
    live = np.nonzero(alive)[0]
    weight = np.bincount(comp[live], graph.radius[live] ** 2)
    main = live[comp[live] == np.argmax(weight)]
    junctions = [v for v in main.tolist() if len(adj[v]) >= 3]
    candidates = np.array(junctions if junctions else main.tolist())
    dist = dijkstra(tree, directed=False, indices=candidates)[:, main]
    ecc = dist.max(axis=1)
    order = np.lexsort((candidates, -graph.radius[candidates], np.floor(ecc / tie)))
    return int(candidates[order[0]])


def _rdp(points: np.ndarray, tol: float) -> list[int]:
    """Indices kept by Ramer-Douglas-Peucker on a (M, 3) polyline (ends always kept)."""
    keep, stack = {0, len(points) - 1}, [(0, len(points) - 1)]
    while stack:
        i, k = stack.pop()
        if k - i < 2:
            continue
        a, b = points[i], points[k]
        ab = b - a
        t = np.clip((points[i + 1:k] - a) @ ab / max(float(ab @ ab), 1e-300), 0.0, 1.0)
        dev = np.linalg.norm(points[i + 1:k] - (a + t[:, None] * ab), axis=1)
        m = int(np.argmax(dev))
        if dev[m] > tol:
            keep.add(i + 1 + m)
            stack += [(i, i + 1 + m), (i + 1 + m, k)]
    return sorted(keep)


def _chain_joints(points: np.ndarray, corner: float, bone: float) -> list[int]:
    """Indices of a (M, 3) chain that become joints: RDP corners, then even splits of spans longer than ``bone``."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    out: list[int] = []
    kept = _rdp(points, corner)
    for i, k in zip(kept[:-1], kept[1:]):
        pieces = int(np.ceil((arc[k] - arc[i]) / bone - 1e-9))
        targets = arc[i] + (arc[k] - arc[i]) * np.arange(1, pieces) / max(pieces, 1)
        inner = np.searchsorted(arc[i:k + 1], targets) + i
        out += [i] + sorted(set(inner.tolist()) - {i, k})
    return out + [kept[-1]]


def _joint_tree(adj, alive, graph, root, corner, bone, min_bone) -> tuple[np.ndarray, list[tuple[int, int]], int]:
    """Joints on the pruned forest: (positions (J, 3), undirected bones, root joint index)."""
    joint_of: dict[int, int] = {}
    bones: set[tuple[int, int]] = set()

    def joint(node: int) -> int:
        return joint_of.setdefault(node, len(joint_of))

    joint(root)
    for path in _chains(adj, alive, keys={root}):
        picks = [path[i] for i in _chain_joints(graph.pos[path], corner, bone)]
        ids = [joint(v) for v in picks]
        bones.update((min(a, b), max(a, b)) for a, b in zip(ids[:-1], ids[1:]))
    for v in np.nonzero(alive)[0].tolist():
        if not adj[v]:
            joint(v)  # a part that collapsed to a single node
    nodes = np.array(sorted(joint_of, key=joint_of.get))
    pos = graph.pos[nodes]
    return _contract_short(pos, sorted(bones), 0, min_bone)


def _contract_short(pos, bones, root, min_bone) -> tuple[np.ndarray, list[tuple[int, int]], int]:
    """Merge the ends of bones shorter than ``min_bone``, shortest first (keeps the root, else the busier joint)."""
    J = len(pos)
    nbrs: list[set[int]] = [set() for _ in range(J)]
    for a, b in bones:
        nbrs[a].add(b)
        nbrs[b].add(a)
    alive = np.ones(J, dtype=bool)
    lengths = [(float(np.linalg.norm(pos[a] - pos[b])), a, b) for a, b in bones]
    for length, a, b in sorted(lengths):
        if length >= min_bone:
            break
        if not (alive[a] and alive[b] and b in nbrs[a]):
            continue
        keep, drop = (a, b) if (a == root or (b != root and (len(nbrs[a]), -a) >= (len(nbrs[b]), -b))) else (b, a)
        for c in nbrs[drop] - {keep}:
            nbrs[c].discard(drop)
            nbrs[c].add(keep)
            nbrs[keep].add(c)
        nbrs[keep].discard(drop)
        nbrs[drop].clear()
        alive[drop] = False
    new = np.cumsum(alive) - 1
    out = sorted({(int(new[min(a, c)]), int(new[max(a, c)])) for a in np.nonzero(alive)[0] for c in nbrs[a]})
    return pos[alive], out, int(new[root])


def _link_parts(pos: np.ndarray, bones: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """Join the pieces of a joint forest by repeatedly adding a bone between the closest pair of pieces."""
    J = len(pos)
    if J < 2:
        return bones
    graph = coo_matrix((np.ones(len(bones)), tuple(np.array(bones, dtype=np.int64).reshape(-1, 2).T)), shape=(J, J))
    n, comp = connected_components(graph, directed=False)
    bones = list(bones)
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    while n > 1:
        masked = np.where(comp[:, None] != comp[None], d, np.inf)
        a, b = np.unravel_index(int(np.argmin(masked)), masked.shape)
        bones.append((min(a, b), max(a, b)))
        comp[comp == comp[b]] = comp[a]
        n -= 1
    return bones


def _bfs_order(pos: np.ndarray, bones: list[tuple[int, int]], root: int, max_joints: int):
    """Breadth-first order from ``root`` (neighbours by index), cut at ``max_joints``: (joints (J, 3), parents (J,))."""
    nbrs: list[list[int]] = [[] for _ in range(len(pos))]
    for a, b in bones:
        nbrs[a].append(b)
        nbrs[b].append(a)
    order, parent_of, seen = [root], {root: -1}, {root}
    for j in order:
        for c in sorted(nbrs[j]):
            if c not in seen and len(order) < max_joints:
                seen.add(c)
                parent_of[c] = j
                order.append(c)
    index = {j: i for i, j in enumerate(order)}
    parents = np.array([-1] + [index[parent_of[j]] for j in order[1:]], dtype=np.int64)
    return pos[order], parents


def _single_joint(mesh: trimesh.Trimesh) -> Rig:
    """The rig of a mesh without extent: one ``root`` at its bounding-box centre (the origin if nothing is finite)."""
    V, _ = _finite_geometry(mesh)
    V = V[np.all(np.isfinite(V), axis=1)]
    center = (V.min(axis=0) + V.max(axis=0)) / 2 if len(V) else np.zeros(3)
    return Rig(center[None], np.array([-1]), ["root"], meta={"method": "geometric", "degenerate": "no extent"})


def geometric_skeleton(
    mesh: trimesh.Trimesh,
    *,
    max_joints: int = 64,
    seed: int = 0,
    resolution: int = 80,
    min_part: float = 0.01,
    reach: float = 1.0,
    tip: float = 0.06,
    protrude: float = 1.5,
    prune: float = 0.05,
    corner: float = 0.02,
    bone_length: float = 0.1,
    min_bone: float = 0.025,
    thin: float | None = 1.0,
) -> Rig:
    """A joint tree (weights None) for ``mesh``, in its own frame; see the module docstring for the method.

    ``resolution``: cells along the longest side; ``min_part``: smallest solid part (fraction of the volume) that
    gets joints (smaller ones are skinned to the nearest bone); ``reach``: a branch claims the cells within ``reach``
    x local radius + 2 cells; ``tip``: extremities are the farthest cells within ``tip`` x size; ``protrude`` and
    ``prune``: a branch must reach ``prune`` x size + ``protrude`` x the anchor's radius; ``corner``,
    ``bone_length``, ``min_bone``: fractions of size; ``thin``: radius in cells of the thin ends that are cut (None
    keeps them; see the module docstring). Names are ``root``, ``joint_1``, ... in breadth-first order.
    Deterministic for a given ``seed`` (which only drives the surface sampling).
    """
    max_joints = max(1, int(max_joints))
    vox = solid_voxels(mesh, resolution=resolution, seed=seed)
    if vox is None:
        return _single_joint(mesh)
    size = vox.extent
    cells = size / vox.pitch
    graph = _teasar(vox, min_part, reach, 2.0, prune * cells, protrude, max(2, round(tip * cells)))
    margin = prune * size
    for _ in range(8):
        adj = [set(s) for s in graph.adj]
        alive = np.ones(len(adj), dtype=bool)
        _prune(adj, alive, graph, margin)
        if thin is not None and graph.radius.max() >= 4 * thin * vox.pitch:  # not on a mesh that is thin all over
            _trim_thin(adj, alive, graph, thin * vox.pitch)
            _prune(adj, alive, graph, margin)
        root = _root_node(adj, alive, graph, vox.pitch)
        for scale in (1.0, 1.3, 1.7, 2.2, 3.0):
            pos, bones, root_joint = _joint_tree(
                adj, alive, graph, root, corner * size * scale, bone_length * size * scale, min_bone * size
            )
            if len(pos) <= max_joints:
                break
        if len(pos) <= max_joints:
            break
        margin *= 1.6
    joints, parents = _bfs_order(pos, _link_parts(pos, bones), root_joint, max_joints)
    names = ["root"] + [f"joint_{i}" for i in range(1, len(joints))]
    meta = {"method": "geometric", "resolution": resolution, "pitch": vox.pitch}
    return Rig(joints, parents, names, meta=meta).validate()
