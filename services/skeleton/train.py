"""Training of the skeleton generator: teacher forcing, order randomisation with the eq. (4) annealing, pose and
geometric augmentation, checkpoints and resumption; ``puppeteer3d train skeleton`` calls :func:`main`.

Data: dataset shards (services.data.shards; ``DIR/train/shard_*.npz`` and ``DIR/validation/shard_*.npz``, or a
folder of shards). Per step, each sampled shape:

1. **pose augmentation** (probability ``pose_p``; each joint rotated with probability 0.3 within +-60 deg, the
   paper's numbers, services.data.augment): the 8,192 points follow by LBS with the skin weights of their nearest
   vertex (top 4), normals by the same blended linear maps, joints by FK;
2. **geometric augmentation** (probability ``geo_p``): per-axis scale in [0.85, 1.15] and a rotation about the
   vertical (y) axis within +-``yaw_deg``; normals by the inverse transpose;
3. back to the point-cloud bbox frame (longest side 1), GT joints clipped to [-0.5, 0.5], points subsampled to
   ``train_points``, canonical hierarchical order (services.skeleton.ordering), then with probability r(progress)
   (eq. 4; progress = elapsed / budget, or step / steps) a random joint-group order with target-aware indicators.

Inputs: ``token_noise`` (default 15 %) of the teacher-forced x/y/z input tokens are replaced by random bins (targets
stay clean), so the next joint cannot be guessed from the previous ones alone. Loss: next-token cross-entropy over
the skeleton tokens (BOS excluded as a target, EOS included), plus, for models with ``bone_head``, ``bone_weight`` x
the bone head's smooth-L1 loss: each point-anchored shape latent regresses the offset from its anchor to the nearest
GT bone. Both keep the shape tokens informative; without them the encoder's output collapsed to the same tokens for
every shape within minutes (across-shape std 0.78 at init, 0.018 after 600 steps) and the decoder learned the joint
marginals only (skeleton-v1). The validation log has the loss with each skeleton conditioned on another shape
(``val_loss_swapped``): its gap to ``val_loss`` is how much the decoder reads the shape. AdamW, linear warm-up then
cosine decay to 10 %. Outputs in ``--out``: ``model.pt`` ({"config", "state_dict", "meta"}), ``ckpt.pt``
(model + optimiser + RNG + history, for ``--resume``), ``loss.csv`` / ``loss.json`` (the loss curve; a PNG is drawn
only when matplotlib is importable, which it is not in this image).
"""
from __future__ import annotations

import argparse
import csv
import glob
import json
import math
import random
import time
from dataclasses import dataclass
from typing import NamedTuple
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from services.data.augment import random_local_rotations
from services.data.shards import read_shard
from services.geometry.surface_samples import farthest_point_indices
from services.rig.kinematics import pose_vertices
from services.skeleton.model import SkeletonModel, SkeletonModelConfig
from services.skeleton.ordering import build_sequence, canonicalize, random_group_order, shuffle_probability
from services.skeleton.shape_encoder import to_encoder_frame
from services.skeleton.tokenizer import N_BINS, OFFSET, PAD


@dataclass
class TrainConfig:
    minutes: float = 40.0
    steps: int = 0                 # > 0: a fixed step budget (reproducible schedule) instead of wall time
    batch_size: int = 8
    lr: float = 1e-3
    weight_decay: float = 0.01
    warmup: int = 100
    train_points: int = 1024
    pose_p: float = 0.3
    geo_p: float = 0.5
    yaw_deg: float = 15.0
    shuffle: bool = True           # order randomisation + annealing (off: always hierarchical)
    token_noise: float = 0.15      # share of input coordinate tokens replaced by random bins (targets unchanged)
    bone_weight: float = 1.0       # weight of the bone head's loss (models with ``bone_head``)
    seed: int = 0
    ckpt_every_s: float = 300.0
    val_every: int = 200
    val_shapes: int = 48
    log_every: int = 20


@dataclass
class Item:
    """One training shape: points (P, 6) float32 in the bbox frame, joints (J, 3), parents (J,), and top-4 skin of
    each point (idx (P, 4) int16, w (P, 4) float32) for pose augmentation."""

    source: str
    points: np.ndarray
    joints: np.ndarray
    parents: np.ndarray
    skin_idx: np.ndarray | None
    skin_w: np.ndarray | None


def shard_paths(data: str | Path, split: str) -> list[str]:
    data = Path(data)
    found = sorted(glob.glob(str(data / split / "shard_*.npz")))
    if not found and split == "train":
        found = sorted(glob.glob(str(data / "shard_*.npz")))
    return found


def load_items(paths: list[str], max_joints: int, with_skin: bool = True) -> list[Item]:
    """Shards -> Items (shapes with more than ``max_joints`` joints are skipped)."""
    items = []
    for path in paths:
        for s in read_shard(path):
            if s.rig.num_joints > max_joints:
                continue
            idx = w = None
            if with_skin:
                _, nearest = cKDTree(s.vertices).query(s.points[:, :3].astype(np.float32))
                W = s.rig.weights[nearest]  # (P, J)
                k = min(4, W.shape[1])
                idx = np.argsort(-W, axis=1)[:, :k].astype(np.int16)
                w = np.take_along_axis(W, idx.astype(np.int64), 1).astype(np.float32)
                w /= np.maximum(w.sum(1, keepdims=True), 1e-8)
            items.append(Item(s.source, s.points.astype(np.float32), s.rig.joints.astype(np.float32),
                              s.rig.parents.astype(np.int64), idx, w))
    return items


def _pose(item: Item, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Pose augmentation of the points (and normals) and joints -> (points (P, 6), joints (J, 3))."""
    J = len(item.joints)
    quats = random_local_rotations(rng, J)
    P = len(item.points)
    dense = np.zeros((P, J), np.float32)
    np.put_along_axis(dense, item.skin_idx.astype(np.int64), item.skin_w, 1)
    xyz, nrm = item.points[:, :3], item.points[:, 3:]
    verts = np.concatenate([xyz, xyz + nrm]).astype(np.float32)
    posed, joints = pose_vertices(torch.from_numpy(verts), torch.from_numpy(np.concatenate([dense, dense])),
                                  torch.from_numpy(item.joints), item.parents.tolist(),
                                  torch.from_numpy(quats), torch.zeros(3))
    posed = posed.numpy()
    n = posed[P:] - posed[:P]
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-8)
    return np.concatenate([posed[:P], n], 1), joints.numpy()


def _geometric(points: np.ndarray, joints: np.ndarray, rng: np.random.Generator, yaw_deg: float):
    a = np.deg2rad(rng.uniform(-yaw_deg, yaw_deg))
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    A = R @ np.diag(rng.uniform(0.85, 1.15, 3))
    n = points[:, 3:] @ np.linalg.inv(A)  # row vectors: n' = A^-T n
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-8)
    return np.concatenate([points[:, :3] @ A.T, n], 1), joints @ A.T


def _reframe(points: np.ndarray, joints: np.ndarray):
    lo, hi = points[:, :3].min(0), points[:, :3].max(0)
    c, s = (lo + hi) / 2, 1.0 / (float(np.max(hi - lo)) + 1e-5)
    out = points.copy()
    out[:, :3] = (points[:, :3] - c) * s
    return out, np.clip((joints - c) * s, -0.5, 0.5)


class Example(NamedTuple):
    """One teacher-forcing example: points (P, 6) float32 in the bbox frame, the target tokens (L,), indicators (L,),
    the prefix indicator, the input tokens (L,) (the targets, corrupted by ``token_noise``) and the canonical tree
    (joints (J, 3) in the bbox frame, parents (J,)) for the bone head's targets."""

    points: np.ndarray
    tokens: np.ndarray
    indicators: np.ndarray
    first: int
    inputs: np.ndarray
    joints: np.ndarray
    parents: np.ndarray


def make_example(item: Item, rng: np.random.Generator, cfg: TrainConfig, p_shuffle: float,
                 augment: bool = True) -> Example:
    """Item -> Example. With ``augment``, ``token_noise`` of the input x/y/z tokens are replaced by uniform random
    bins: the decoder cannot copy the previous joints' coordinates blindly and has to read the shape."""
    points, joints = item.points, item.joints.astype(np.float64)
    if augment and item.skin_idx is not None and rng.random() < cfg.pose_p:
        points, joints = _pose(item, rng)
    if augment and rng.random() < cfg.geo_p:
        points, joints = _geometric(points, joints, rng, cfg.yaw_deg)
    if augment:
        points, joints = _reframe(points, joints)
    else:
        joints = np.clip(joints, -0.5, 0.5)
    if cfg.train_points and cfg.train_points < len(points):
        points = points[rng.choice(len(points), cfg.train_points, replace=False)]
    cj, cp = canonicalize(joints, item.parents)
    perm = random_group_order(len(cj), rng, p_shuffle)
    tokens, ind, first = build_sequence(cj, cp, perm)
    inputs = tokens
    if augment and cfg.token_noise > 0:
        t = np.arange(len(tokens))
        coord = (t >= 1) & (t < len(tokens) - 1) & ((t - 1) % 4 < 3)
        hit = coord & (rng.random(len(tokens)) < cfg.token_noise)
        inputs = tokens.copy()
        inputs[hit] = OFFSET + rng.integers(0, N_BINS, int(hit.sum()))
    return Example(points.astype(np.float32), tokens, ind, first, inputs, cj.astype(np.float32), cp)


def bone_offsets(anchors: torch.Tensor, joints: torch.Tensor, parents: np.ndarray) -> torch.Tensor:
    """anchors (K, 3), joints (J, 3), parents (J,) (-1 = root) -> (K, 3) offset from each anchor to the nearest point
    of the skeleton's bones (to the nearest joint when there is no bone)."""
    child = np.nonzero(parents >= 0)[0]
    if len(child) == 0:
        d = torch.cdist(anchors, joints).argmin(1)
        return joints[d] - anchors
    a, b = joints[parents[child]], joints[child]  # (S, 3) bone ends
    ab = b - a
    t = (((anchors[:, None] - a[None]) * ab[None]).sum(-1) / ab.square().sum(-1).clamp_min(1e-12)).clamp(0, 1)
    nearest = a[None] + t[..., None] * ab[None]  # (K, S, 3)
    k = (nearest - anchors[:, None]).norm(dim=-1).argmin(1)
    return nearest[torch.arange(len(anchors)), k] - anchors


def collate(examples: list[Example], device, anchors: int = 0) -> dict:
    """Examples -> a padded batch; ``anchors`` > 0 adds the encoder's latent anchors (B, anchors) (a farthest-point
    sample) and ``bone_targets`` (B, anchors, 3): the offsets (x 2, about encoder-frame units) from them to the GT
    bones."""
    pts = torch.as_tensor(np.stack([e.points for e in examples]), device=device)
    L = max(len(e.tokens) for e in examples)
    tok = np.full((len(examples), L), PAD, np.int64)
    inp = np.full((len(examples), L), PAD, np.int64)
    ind = np.full((len(examples), L), -1, np.int64)
    for i, e in enumerate(examples):
        tok[i, : len(e.tokens)] = e.tokens
        ind[i, : len(e.indicators)] = e.indicators
        inp[i, : len(e.inputs)] = e.inputs
    tok, inp, ind = (torch.as_tensor(a, device=device) for a in (tok, inp, ind))
    enc = to_encoder_frame(pts[..., :3])
    batch = {"points": enc, "normals": pts[..., 3:], "tokens": inp[:, :-1],
             "indicators": ind[:, :-1], "targets": tok[:, 1:],
             "prefix": torch.as_tensor([e.first for e in examples], device=device)}
    if anchors > 0:
        idx = farthest_point_indices(enc, anchors)
        batch["anchors"] = idx
        batch["bone_targets"] = 2.0 * torch.stack([
            bone_offsets(pts[i, idx[i], :3], torch.as_tensor(e.joints, device=device), e.parents)
            for i, e in enumerate(examples)])
    return batch


def lr_at(step: int, progress: float, cfg: TrainConfig) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    return cfg.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0))))


@torch.no_grad()
def validation_loss(model: SkeletonModel, items: list[Item], cfg: TrainConfig, device, swap: bool = False) -> float:
    """Teacher-forced CE in the canonical order, fixed seed and subsample, no augmentation. ``swap``: each skeleton
    is conditioned on the next shape of its batch instead of its own; the gap to the plain loss is how much the
    decoder reads the shape (0 = it ignores it)."""
    if not items:
        return float("nan")
    model.eval()
    rng = np.random.default_rng(1234)
    losses = []
    for i in range(0, len(items), cfg.batch_size):
        batch = collate([make_example(it, rng, cfg, 0.0, augment=False) for it in items[i:i + cfg.batch_size]],
                        device)
        if swap:
            batch["points"], batch["normals"] = batch["points"].roll(1, 0), batch["normals"].roll(1, 0)
        _, loss = model(batch["points"], batch["normals"], batch["tokens"], batch["indicators"], batch["prefix"],
                        batch["targets"])
        losses.append(float(loss))
    model.train()
    return float(np.mean(losses))


def _seed_all(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def save_model(model: SkeletonModel, path: Path, meta: dict) -> None:
    torch.save({"config": model.cfg.to_dict(), "state_dict": model.state_dict(), "meta": meta}, path)


def _write_curve(out: Path, history: list[dict]) -> None:
    keys = ["step", "elapsed_s", "lr", "p_shuffle", "loss", "bone_loss", "val_loss", "val_loss_swapped"]
    with open(out / "loss.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for h in history:
            w.writerow({k: h.get(k, "") for k in keys})
    (out / "loss.json").write_text(json.dumps(history))
    try:  # optional: matplotlib is not part of this image
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot([h["step"] for h in history], [h["loss"] for h in history], label="train")
    v = [h for h in history if h.get("val_loss") is not None]
    ax.plot([h["step"] for h in v], [h["val_loss"] for h in v], label="validation")
    ax.set_xlabel("step"), ax.set_ylabel("cross-entropy"), ax.legend()
    fig.savefig(out / "loss.png", dpi=100)


def train(data: str, out: str, cfg: TrainConfig, model_cfg: SkeletonModelConfig | None = None,
          device: str = "cpu", resume: bool = False, log=None) -> dict:
    """Train into ``out``; returns the final summary dict (also written to ``out/train_summary.json``)."""
    log = log or (lambda msg: print(msg, flush=True))
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    _seed_all(cfg.seed)
    ckpt_path = out_dir / "ckpt.pt"
    state = torch.load(ckpt_path, map_location="cpu", weights_only=False) if resume and ckpt_path.is_file() else None
    if state is not None:
        model_cfg = SkeletonModelConfig.from_dict(state["model_config"])
    model_cfg = model_cfg or SkeletonModelConfig()
    t_load = time.time()
    items = load_items(shard_paths(data, "train"), model_cfg.max_joints)
    val = load_items(shard_paths(data, "validation"), model_cfg.max_joints, with_skin=False)
    if not items:
        raise SystemExit(f"no training shape found under {data}")
    vrng = np.random.default_rng(0)
    val = [val[i] for i in sorted(vrng.choice(len(val), min(cfg.val_shapes, len(val)), replace=False))] if val else []
    log(f"loaded {len(items)} training / {len(val)} validation shapes in {time.time() - t_load:.0f} s")

    model = SkeletonModel(model_cfg).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, betas=(0.9, 0.95))
    rng = np.random.default_rng(cfg.seed)
    step, elapsed, history = 0, 0.0, []
    if state is not None:
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        step, elapsed, history = state["step"], state["elapsed_s"], state["history"]
        rng.bit_generator.state = state["np_rng"]
        torch.set_rng_state(state["torch_rng"])
        log(f"resumed at step {step} ({elapsed:.0f} s)")
    log(f"model: {model.num_parameters() / 1e6:.2f} M parameters; device {device}")
    budget = cfg.minutes * 60.0

    def progress() -> float:
        if cfg.steps > 0:
            return step / cfg.steps
        return elapsed / budget if budget > 0 else 1.0

    def checkpoint() -> None:
        torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "step": step, "elapsed_s": elapsed,
                    "history": history, "np_rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
                    "model_config": model_cfg.to_dict(), "train_config": cfg.__dict__}, ckpt_path)
        _write_curve(out_dir, history)

    model.train()
    last_ckpt = time.time()
    running, running_bone = [], []
    anchors = model_cfg.encoder.num_latents if model_cfg.bone_head else 0
    while progress() < 1.0:
        t0 = time.time()
        p = progress()
        r = shuffle_probability(p) if cfg.shuffle else 0.0
        lr = lr_at(step, p, cfg)
        for g in opt.param_groups:
            g["lr"] = lr
        batch = collate([make_example(items[i], rng, cfg, r) for i in rng.integers(0, len(items), cfg.batch_size)],
                        device, anchors)
        out = model(batch["points"], batch["normals"], batch["tokens"], batch["indicators"], batch["prefix"],
                    batch["targets"], batch.get("bone_targets"), batch.get("anchors"))
        loss = out[1]
        total = loss + cfg.bone_weight * out[2] if anchors else loss
        opt.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        step += 1
        elapsed += time.time() - t0
        running.append(loss.item())
        if anchors:
            running_bone.append(out[2].item())
        if step % cfg.log_every == 0:
            rec = {"step": step, "elapsed_s": round(elapsed, 1), "lr": lr, "p_shuffle": r,
                   "loss": float(np.mean(running))}
            if running_bone:
                rec["bone_loss"] = float(np.mean(running_bone))
            running, running_bone = [], []
            if step % cfg.val_every == 0:
                rec["val_loss"] = validation_loss(model, val, cfg, device)
                rec["val_loss_swapped"] = validation_loss(model, val, cfg, device, swap=True)
            history.append(rec)
            log(json.dumps(rec))
        if time.time() - last_ckpt > cfg.ckpt_every_s:
            checkpoint()
            last_ckpt = time.time()
    final_val = validation_loss(model, val, cfg, device)
    final_swapped = validation_loss(model, val, cfg, device, swap=True)
    history.append({"step": step, "elapsed_s": round(elapsed, 1), "lr": lr_at(step, 1.0, cfg), "p_shuffle": 0.0,
                    "loss": float(np.mean(running)) if running else history[-1]["loss"] if history else None,
                    "val_loss": final_val, "val_loss_swapped": final_swapped})
    checkpoint()
    summary = {"steps": step, "train_seconds": round(elapsed, 1), "final_val_loss": final_val,
               "final_val_loss_swapped": final_swapped,
               "train_shapes": len(items), "val_shapes": len(val), "parameters": model.num_parameters(),
               "train_config": cfg.__dict__, "model_config": model_cfg.to_dict()}
    save_model(model, out_dir / "model.pt", summary)
    (out_dir / "train_summary.json").write_text(json.dumps(summary, indent=2))
    log(f"done: {step} steps, {elapsed / 60:.1f} min, validation loss {final_val:.4f}")
    return summary


def main(argv: list[str] | None = None) -> int:
    """``train skeleton --data SHARDS --out DIR [--minutes N] [--steps N] [--device cpu|cuda] [--resume]
    [--size tiny|opt350m] [--batch-size B] [--lr LR] [--seed S] [--threads T] [--no-shuffle]``."""
    ap = argparse.ArgumentParser(prog="puppeteer3d train skeleton", description=__doc__.splitlines()[0])
    ap.add_argument("task", nargs="?", default="skeleton", choices=("skeleton",))
    ap.add_argument("--data", required=True, help="shard folder (with train/ and validation/ subfolders)")
    ap.add_argument("--out", required=True, help="output folder, e.g. models/skeleton-v1")
    ap.add_argument("--minutes", type=float, default=40.0, help="wall-clock training budget")
    ap.add_argument("--steps", type=int, default=0, help="fixed number of steps instead of --minutes")
    ap.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    ap.add_argument("--resume", action="store_true", help="continue from OUT/ckpt.pt")
    ap.add_argument("--size", default="tiny", choices=("tiny", "opt350m"))
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--lr", type=float, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    ap.add_argument("--no-shuffle", action="store_true", help="always the hierarchical order (ablation)")
    ap.add_argument("--token-noise", type=float, default=TrainConfig.token_noise,
                    help="share of input x/y/z tokens replaced by random bins during teacher forcing")
    ap.add_argument("--bone-weight", type=float, default=TrainConfig.bone_weight,
                    help="weight of the bone head's loss (models with a bone head)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: no CUDA device is available")
    model_cfg = SkeletonModelConfig.opt350m() if args.size == "opt350m" else SkeletonModelConfig()
    cfg = TrainConfig(minutes=args.minutes, steps=args.steps, batch_size=args.batch_size, seed=args.seed,
                      shuffle=not args.no_shuffle, token_noise=args.token_noise, bone_weight=args.bone_weight)
    if args.lr is not None:
        cfg.lr = args.lr
    elif args.size == "opt350m":
        cfg.lr = 1e-4
    train(args.data, args.out, cfg, model_cfg, args.device, args.resume)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
