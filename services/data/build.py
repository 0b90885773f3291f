"""``build_dataset``: rigged sources + procedural creatures -> train/validation shards (services.data.shards).

Per real asset (found like the evaluator does, services.eval.evaluate.find_sources; GT rules: bind pose, helper
joints pruned): the rest pose, plus for every animation clip the frame whose joints deviate most from the rest
pose (the paper's diverse-pose subset). Its split comes from services.data.split. Training shapes then pass once
through the paper's pose augmentation (p = 0.5), and every real training model adds ``REAL_AUGMENTED_COPIES``
copies re-posed for sure (p = 1); validation shapes are left as they are. Procedural creatures all go to training.
Work runs in ``workers`` processes in a fixed order, so the output depends only on the inputs and ``seed``.
"""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
from pathlib import Path

import numpy as np
import torch
import trimesh

from services.assets.gltf_reader import Clip, read_skinned
from services.data.augment import augment_pose
from services.data.procedural import generate_creature
from services.data.shards import Sample, make_sample, write_shard
from services.data.split import split_of
from services.eval.evaluate import Source, find_sources, load_source
from services.rig.prune import prune_helper_joints
from services.rig.rig import Rig

SHARD_SIZE = 256
REAL_AUGMENTED_COPIES = 4


def clip_pose(rig: Rig, skinning: np.ndarray, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One clip frame applied to the rest shape: (J, 4, 4) rest-to-posed matrices -> (posed (V, 3), joints (J, 3))."""
    R, t = skinning[:, :3, :3], skinning[:, :3, 3]
    per_joint = np.einsum("jab,vb->vja", R, vertices) + t  # (V, J, 3)
    return np.einsum("vj,vja->va", rig.weights, per_joint), np.einsum("jab,jb->ja", R, rig.joints) + t


def most_deviating_frame(rig: Rig, clip: Clip) -> int:
    """Index of the clip frame whose joints, relative to the root, lie farthest from the rest pose on average."""
    S = clip.skinning
    posed = np.einsum("tjab,jb->tja", S[:, :, :3, :3], rig.joints) + S[:, :, :3, 3]  # (T, J, 3)
    rel = posed - posed[:, :1]
    return int(np.linalg.norm(rel - (rig.joints - rig.joints[0]), axis=-1).mean(axis=1).argmax())


def _real_shapes(path: Path, rig_path: Path | None, name: str) -> list[tuple[str, trimesh.Trimesh, Rig]]:
    """(source tag, mesh, pruned rig) for the rest pose and each clip's most deviating frame."""
    if rig_path is not None:
        asset = load_source(Source(name, path, rig_path))
        return [(f"{name}#rest", asset.mesh, asset.rig)]
    skinned = read_skinned(path)
    mesh, rig = skinned.mesh, skinned.rig
    shapes = [(f"{name}#rest", mesh, prune_helper_joints(rig)[0])]
    for clip in skinned.clips:
        t = most_deviating_frame(rig, clip)
        verts, joints = clip_pose(rig, clip.skinning[t], np.asarray(mesh.vertices))
        posed_mesh = mesh.copy()
        posed_mesh.vertices = verts
        posed = Rig(joints, rig.parents, rig.names, rig.weights)
        shapes.append((f"{name}#{clip.name}@{t}", posed_mesh, prune_helper_joints(posed)[0]))
    return shapes


def _augmented(tag: str, mesh: trimesh.Trimesh, rig: Rig, rng: np.random.Generator,
               p_apply: float) -> tuple[str, trimesh.Trimesh, Rig]:
    verts, posed = augment_pose(mesh.vertices, rig, rng, p_apply=p_apply)
    if posed is rig:
        return tag, mesh, rig
    out = mesh.copy()
    out.vertices = verts
    return f"{tag}+aug", out, posed


def _work(task: tuple) -> list[tuple[str, Sample]]:
    """One task -> [(split, Sample)]: ('procedural', index, seed) or ('real', mesh path, rig path, name, seed)."""
    kind, seed = task[0], task[-1]
    rng = np.random.default_rng(seed)
    if kind == "procedural":
        mesh, rig = generate_creature(int(rng.integers(2**31)))
        tag, mesh, rig = _augmented(f"procedural/{rig.meta['plan']}/{task[1]}", mesh, rig, rng, 0.5)
        return [("train", make_sample(tag, mesh, rig, seed=int(rng.integers(2**31))))]
    _, path, rig_path, name, _ = task
    split = split_of(path)
    shapes = _real_shapes(Path(path), None if rig_path is None else Path(rig_path), name)
    if split == "train":
        rest = shapes[0]
        shapes = [_augmented(*s, rng, 0.5) for s in shapes]
        shapes += [_augmented(rest[0], rest[1], rest[2], rng, 1.0) for _ in range(REAL_AUGMENTED_COPIES)]
    return [(split, make_sample(tag, mesh, rig, seed=int(rng.integers(2**31)))) for tag, mesh, rig in shapes]


def _init_worker() -> None:
    torch.set_num_threads(1)


def build_dataset(
    out_dir: str | Path, sources: list[str | Path], n_procedural: int, seed: int = 0, workers: int = 2,
    shard_size: int = SHARD_SIZE,
) -> dict:
    """Write ``out_dir/{train,validation}/shard_NNNNN.npz`` and ``out_dir/manifest.json``; returns the manifest.

    sources: folders (searched recursively) or files of rigged assets; n_procedural creatures are added to training.
    """
    out_dir = Path(out_dir)
    ss = np.random.SeedSequence(seed)
    found = [s for root in sources for s in find_sources(root)]
    task_seeds = ss.generate_state(len(found) + n_procedural, dtype=np.uint64)
    tasks = [("real", str(s.mesh), None if s.rig is None else str(s.rig), s.name, int(task_seeds[i]))
             for i, s in enumerate(found)]
    tasks += [("procedural", i, int(task_seeds[len(found) + i])) for i in range(n_procedural)]

    start = time.perf_counter()
    pending: dict[str, list[Sample]] = {"train": [], "validation": []}
    shards: dict[str, list[str]] = {"train": [], "validation": []}
    counts = {"train": 0, "validation": 0}

    def flush(split: str) -> None:
        path = out_dir / split / f"shard_{len(shards[split]):05d}.npz"
        shards[split].append(str(write_shard(path, pending[split]).relative_to(out_dir)))
        pending[split] = []

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    with mp.get_context("spawn").Pool(workers, initializer=_init_worker) as pool:
        for results in pool.imap(_work, tasks, chunksize=4):
            for split, sample in results:
                pending[split].append(sample)
                counts[split] += 1
                if len(pending[split]) == shard_size:
                    flush(split)
    for split in pending:
        if pending[split]:
            flush(split)
    manifest = {
        "seed": seed, "n_procedural": n_procedural, "real_sources": [s.name for s in found],
        "counts": counts, "shards": shards, "seconds": round(time.perf_counter() - start, 1),
    }
    (out_dir / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return manifest
