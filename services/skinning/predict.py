"""Skin weights from a trained skinning network: ``predict_weights(mesh, rig, model_path) -> (V, J)``.

Data prep follows the method notes §3.1 with our frames (services.eval.frame, the frame the shards use): the mesh
and skeleton go to the evaluation frame ([-0.5, 0.5], longest side of the 8,192-sample cloud = 1), 8,192 surface
points with face normals are sampled (seeded), the shape encoder reads the same points in its own frame
(``to_encoder_frame``). Per joint: 6-D bone coordinates (parent xyz, joint xyz; the root repeats itself) and the
hop distances of the skeleton graph (TAJA). The part-aware input is the geometric fallback's heat-diffusion
weights (services.skinning.geometric) transferred from the vertices to the points: it feeds the point embedding
(the prior-expected bone coordinates) and a learned logit bias (see services.skinning.model).

Back to vertices (services.skinning.vertex_weights): k nearest points blended by inverse distance, optional
symmetric 1-ring smoothing, an optional blend with the heat prior at the vertices (``prior_blend``: the network
alone ties its prior on held-out packs, the even blend beats both; models/skin-v1/MODEL_CARD.md), a threshold
relative to the row max, renormalised; the values used are stored in the checkpoint (``post``) and were picked with
``puppeteer3d eval skin``.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import trimesh

from services.eval.frame import eval_frame
from services.rig.rig import Rig
from services.skinning.vertex_weights import points_to_vertices, vertex_weights

NUM_POINTS = 8192
PRIOR_TOP_K = 8
DEFAULT_POST = {"k": 3, "smooth": False, "relative": 0.15, "prior_blend": 0.0}


def bone_coordinates(joints: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """(J, 3) joints, (J,) parents (root -1) -> (J, 6) float32 (parent xyz, joint xyz); the root repeats itself."""
    joints = np.asarray(joints, dtype=np.float32).reshape(-1, 3)
    parents = np.asarray(parents, dtype=np.int64).reshape(-1)
    par = np.where(parents < 0, np.arange(len(parents)), parents)
    return np.concatenate([joints[par], joints], axis=1).astype(np.float32)


def hop_distances(parents: np.ndarray) -> np.ndarray:
    """(J,) parents (root -1, any order) -> (J, J) int64 hop counts on the undirected skeleton tree (BFS from
    every joint; unreachable pairs, which a valid tree has none of, get 999)."""
    parents = np.asarray(parents, dtype=np.int64).reshape(-1)
    J = len(parents)
    nbrs: list[list[int]] = [[] for _ in range(J)]
    for j, p in enumerate(parents):
        if p >= 0:
            nbrs[j].append(int(p))
            nbrs[int(p)].append(j)
    out = np.full((J, J), 999, dtype=np.int64)
    for s in range(J):
        out[s, s] = 0
        frontier, d = [s], 0
        while frontier:
            d += 1
            nxt = []
            for u in frontier:
                for v in nbrs[u]:
                    if out[s, v] == 999:
                        out[s, v] = d
                        nxt.append(v)
            frontier = nxt
    return out


def sparse_top_k(W: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, J) rows -> (idx (N, k) int16, val (N, k) float16) of each row's k largest, renormalised (k clipped to J;
    missing slots have value 0)."""
    W = np.asarray(W, dtype=np.float64)
    N, J = W.shape
    kk = min(k, J)
    idx = np.argsort(-W, axis=1, kind="stable")[:, :kk]
    val = np.take_along_axis(W, idx, axis=1)
    val = val / np.maximum(val.sum(axis=1, keepdims=True), 1e-12)
    if kk < k:
        idx = np.concatenate([idx, np.zeros((N, k - kk), np.int64)], axis=1)
        val = np.concatenate([val, np.zeros((N, k - kk))], axis=1)
    return idx.astype(np.int16), val.astype(np.float16)


def dense_from_sparse(idx: np.ndarray, val: np.ndarray, J: int) -> np.ndarray:
    """Inverse of :func:`sparse_top_k`: (N, k) idx/val -> (N, J) float32."""
    out = np.zeros((idx.shape[0], J), np.float32)
    np.add.at(out, (np.arange(idx.shape[0])[:, None], idx.astype(np.int64)), val.astype(np.float32))
    return out


def vertex_prior(vertices: np.ndarray, faces: np.ndarray, rig: Rig) -> np.ndarray:
    """The geometric fallback's heat-diffusion weights (services.skinning.geometric) at the (V, 3) vertices of the
    (F, 3) faces: (V, J) float64, rows sum to 1; mesh and rig in one frame."""
    from services.skinning.geometric import geometric_weights

    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64), process=False)
    return geometric_weights(mesh, Rig(rig.joints, rig.parents, rig.names))


def prior_at_points(vertices: np.ndarray, weights: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(V, J) prior weights at the (V, 3) vertices -> (N, J) float32 at the (N, 3) points by 3 nearest vertices,
    rows sum to 1."""
    return points_to_vertices(np.asarray(vertices), weights, points, k=3).astype(np.float32)


def point_prior(vertices: np.ndarray, faces: np.ndarray, rig: Rig, points: np.ndarray) -> np.ndarray:
    """:func:`vertex_prior` at the (N, 3) points (:func:`prior_at_points`): (N, J) float32, rows sum to 1."""
    return prior_at_points(vertices, vertex_prior(vertices, faces, rig), points)


@functools.lru_cache(maxsize=4)
def _load(path: str, mtime: float):
    from services.skinning.model import SkinningNet, SkinConfig

    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    model = SkinningNet(SkinConfig(**ckpt["config"]))
    model.load_state_dict(ckpt["model"])
    model.eval()
    return model, dict(DEFAULT_POST, **ckpt.get("post", {}))


def load_model(path: str | Path):
    """(model in eval mode, post-processing dict) for a checkpoint, cached per process (reloaded if the file
    changes)."""
    p = Path(path).resolve()
    if not p.is_file():
        raise FileNotFoundError(f"no skinning checkpoint at {p}")
    return _load(str(p), p.stat().st_mtime)


def default_checkpoint() -> Path | None:
    """The shipped checkpoint (newest ``models/skin-*/model.pt`` under the configured models dir), or None."""
    from services.pipeline.methods import installed_checkpoint
    from services.settings import Settings

    return installed_checkpoint("skin", Settings())


@torch.no_grad()
def predict_point_weights(model, points: np.ndarray, rig: Rig, prior: np.ndarray | None) -> np.ndarray:
    """(N, 6) points + normals and a rig in the evaluation frame, (N, J) prior -> (N, J) float32 weights."""
    pts = torch.as_tensor(np.asarray(points, np.float32))[None]
    bones = torch.as_tensor(bone_coordinates(rig.joints, rig.parents))[None]
    dist = torch.as_tensor(hop_distances(rig.parents))[None]
    pri = None if prior is None else torch.as_tensor(np.asarray(prior, np.float32))[None]
    return model(pts, bones, dist, prior=pri)[0].numpy()


@dataclass
class NetworkInputs:
    """One mesh and skeleton prepared for the network, in the evaluation frame: ``points`` (N, 6) points + normals,
    ``vertices`` (V, 3), ``rig`` the framed skeleton, ``vertex_prior`` (V, J) and ``prior`` (N, J) the heat weights
    at the vertices and points (None when the network takes no prior)."""

    points: np.ndarray
    vertices: np.ndarray
    rig: Rig
    vertex_prior: np.ndarray | None
    prior: np.ndarray | None


def network_inputs(mesh: trimesh.Trimesh, rig: Rig, use_prior: bool, seed: int = 0) -> NetworkInputs:
    """mesh (V vertices) and a Rig in the mesh's frame -> :class:`NetworkInputs` (NUM_POINTS seeded samples)."""
    frame, pts, normals = eval_frame(mesh, seed, NUM_POINTS)
    verts = frame.apply(mesh.vertices).astype(np.float32)
    framed = frame.apply_rig(Rig(rig.joints, rig.parents, rig.names))
    points = np.concatenate([frame.apply(pts), normals], axis=1).astype(np.float32)
    if not use_prior:
        return NetworkInputs(points, verts, framed, None, None)
    Wv = vertex_prior(verts, mesh.faces, framed)
    return NetworkInputs(points, verts, framed, Wv, prior_at_points(verts, Wv, points[:, :3]))


def predict_weights(mesh: trimesh.Trimesh, rig: Rig, model_path: str | Path | None = None, *, seed: int = 0,
                    post: dict | None = None) -> np.ndarray:
    """mesh (V vertices) and a Rig (J joints, the mesh's frame; weights ignored) -> (V, J) float32, rows sum to 1.

    ``model_path`` defaults to the shipped checkpoint; ``post`` overrides the checkpoint's vertex post-processing
    (keys k, smooth, relative, prior_blend: see :func:`services.skinning.vertex_weights.vertex_weights`). Any J
    works; see :class:`services.skinning.model.SkinningNet` for the memory limit. A one-joint rig gives every vertex
    weight 1.
    """
    path = model_path or default_checkpoint()
    if path is None:
        raise FileNotFoundError("no skinning checkpoint is installed (models/skin-*/model.pt)")
    model, ckpt_post = load_model(path)
    post = dict(ckpt_post, **(post or {}))
    if rig.num_joints == 1:
        return np.ones((len(mesh.vertices), 1), np.float32)
    x = network_inputs(mesh, rig, model.cfg.use_prior, seed)
    W = predict_point_weights(model, x.points, x.rig, x.prior)
    return vertex_weights(x.points[:, :3], W, x.vertices, np.asarray(mesh.faces), k=int(post["k"]),
                          smooth=bool(post["smooth"]), relative=float(post["relative"]), prior=x.vertex_prior,
                          prior_blend=float(post["prior_blend"]))


def shipped_predictor(mesh: trimesh.Trimesh, rig: Rig) -> np.ndarray:
    """The evaluator's ``--model default`` predictor when a checkpoint ships: the shipped model."""
    return predict_weights(mesh, rig)
