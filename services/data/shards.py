"""Dataset shards: many rigged shapes per ``.npz``, ragged arrays concatenated with offsets.

Every shape is stored in the evaluation frame (services.eval.frame: longest side of its 8,192-point cloud = 1,
centred, so the skeleton targets and the metrics share units): ``x = (x_mesh - frame_center) * frame_scale``.
GT joints are stored unclipped; the evaluator clips them to [-0.5, 0.5]. Keys of a shard holding N shapes:

==================  =====================  ==============================================================
vertices            (sum V, 3) float32     mesh vertices, ``vertex_offsets`` (N+1,) int64
faces               (sum F, 3) int32       indices local to the shape, ``face_offsets`` (N+1,)
joints              (sum J, 3) float32     ``joint_offsets`` (N+1,); ``parents`` (sum J,) int16 local, root -1
names               (sum J,) str           joint names
skin_rows/cols      (nnz,) int32 / int16   top-k COO skin (k = 4, renormalised), local indices,
skin_values         (nnz,) float32         ``skin_offsets`` (N+1,)
points              (N, 8192, 6) float16   surface samples: xyz then unit face normal
frame_scale         (N,) float64           and ``frame_center`` (N, 3) float64
source              (N,) str               where the shape came from (e.g. ``procedural/biped/17``)
==================  =====================  ==============================================================
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from services.eval.frame import eval_frame
from services.rig.rig import Rig

TOP_K = 4


@dataclass
class Sample:
    """One shape in the evaluation frame: vertices (V, 3), faces (F, 3), rig (weights (V, J)), points (P, 6)."""

    source: str
    vertices: np.ndarray
    faces: np.ndarray
    rig: Rig
    points: np.ndarray
    frame_scale: float
    frame_center: np.ndarray


def make_sample(source: str, mesh: trimesh.Trimesh, rig: Rig, seed: int = 0) -> Sample:
    """Put a rigged mesh (rig with (V, J) weights, mesh frame) into the evaluation frame with its 8,192 samples."""
    frame, points, normals = eval_frame(mesh, seed)
    cloud = np.concatenate([frame.apply(points), normals], axis=1).astype(np.float16)
    framed = frame.apply_rig(rig)
    return Sample(source, frame.apply(mesh.vertices).astype(np.float32), np.asarray(mesh.faces, np.int32), framed,
                  cloud, frame.scale, frame.center)


def keep_largest(weights: np.ndarray, k: int = TOP_K) -> np.ndarray:
    """(V, J) weights with all but each row's k largest set to 0 (exactly k: mirrored limbs tie), not renormalised."""
    w = np.array(weights, dtype=np.float64)
    if w.shape[1] > k:
        drop = np.argpartition(w, w.shape[1] - k, axis=1)[:, : w.shape[1] - k]
        np.put_along_axis(w, drop, 0.0, axis=1)
    return w


def top_k(weights: np.ndarray, k: int = TOP_K) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(V, J) weights -> COO (rows (nnz,), cols (nnz,), values (nnz,)) of each row's k largest, renormalised."""
    w = keep_largest(weights, k)
    w /= w.sum(axis=1, keepdims=True)
    rows, cols = np.nonzero(w > 0)
    return rows.astype(np.int32), cols.astype(np.int16), w[rows, cols].astype(np.float32)


def _offsets(arrays: list[np.ndarray]) -> np.ndarray:
    return np.concatenate([[0], np.cumsum([len(a) for a in arrays])]).astype(np.int64)


def write_shard(path: str | Path, samples: list[Sample]) -> Path:
    """Write ``samples`` to one compressed ``.npz`` at ``path``; returns the path."""
    skins = [top_k(s.rig.weights) for s in samples]
    arrays = {
        "vertices": np.concatenate([s.vertices for s in samples]).astype(np.float32),
        "vertex_offsets": _offsets([s.vertices for s in samples]),
        "faces": np.concatenate([s.faces for s in samples]).astype(np.int32),
        "face_offsets": _offsets([s.faces for s in samples]),
        "joints": np.concatenate([s.rig.joints for s in samples]).astype(np.float32),
        "parents": np.concatenate([s.rig.parents for s in samples]).astype(np.int16),
        "names": np.array([n for s in samples for n in s.rig.names]),
        "joint_offsets": _offsets([s.rig.joints for s in samples]),
        "skin_rows": np.concatenate([k[0] for k in skins]),
        "skin_cols": np.concatenate([k[1] for k in skins]),
        "skin_values": np.concatenate([k[2] for k in skins]),
        "skin_offsets": _offsets([k[0] for k in skins]),
        "points": np.stack([s.points for s in samples]).astype(np.float16),
        "frame_scale": np.array([s.frame_scale for s in samples], np.float64),
        "frame_center": np.array([s.frame_center for s in samples], np.float64).reshape(-1, 3),
        "source": np.array([s.source for s in samples]),
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)
    return path


def read_shard(path: str | Path) -> list[Sample]:
    """All shapes of a shard, with dense (V, J) weights rebuilt from the top-k COO."""
    with np.load(path) as z:
        d = {k: z[k] for k in z.files}
    vo, fo, jo, so = d["vertex_offsets"], d["face_offsets"], d["joint_offsets"], d["skin_offsets"]
    out = []
    for i in range(len(d["source"])):
        V, J = vo[i + 1] - vo[i], jo[i + 1] - jo[i]
        w = np.zeros((V, J), np.float32)
        s = slice(so[i], so[i + 1])
        w[d["skin_rows"][s], d["skin_cols"][s]] = d["skin_values"][s]
        rig = Rig(d["joints"][jo[i]:jo[i + 1]], d["parents"][jo[i]:jo[i + 1]], list(d["names"][jo[i]:jo[i + 1]]), w)
        out.append(Sample(str(d["source"][i]), d["vertices"][vo[i]:vo[i + 1]], d["faces"][fo[i]:fo[i + 1]], rig,
                          d["points"][i], float(d["frame_scale"][i]), d["frame_center"][i]))
    return out
