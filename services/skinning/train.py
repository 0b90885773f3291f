"""Training of the skinning network (services.skinning.model) on the dataset shards (services.data.shards).

Two steps, both in ``puppeteer3d train skin``:

1. **Cache** (``build_cache``, once per shard, resumable): for every shape, the 8,192 points + normals from the
   shard, the GT weights at the points (3 nearest vertices, inverse distance; top-4), and the part-aware prior (the
   geometric fallback's heat weights at the points; top-8), written to ``CACHE/{split}/shard_NNNNN.npz``. The heat
   solve dominates (~0.1-1 s a shape).
2. **Train** (``train``): conditioned on the GT skeleton (bone coordinates + hop distances), ``points_per_sample``
   random query points per shape (the shape encoder reads the same subset), pose augmentation on the fly (the
   paper's: with p = 0.5 every joint turns with p = 0.3 by up to ±60°; points follow by LBS with their GT weights,
   normals by the blended rotation, joints by FK; the prior moves with its points), cross-entropy between the GT
   point weights and the predicted distribution (soft-target CE, -sum_j w_j log p_j, as the paper's
   "cross-entropy" over joints), AdamW, cosine decay, gradient clipping 1.0. Every ``eval_every`` steps the
   validation shapes are scored (point L1 after the evaluator's 0.15 filter) and ``best.pt`` keeps the best;
   ``last.pt`` (model, optimiser, step, RNG) is written at the same time and ``--resume`` continues from it. The
   loss curve goes to ``loss.csv`` and ``loss.json`` (and ``loss.png`` when matplotlib is importable).
"""
from __future__ import annotations

import csv
import json
import math
import os
import random
import time
from pathlib import Path

import numpy as np
import torch

from services.data.shards import read_shard
from services.skinning.predict import (
    PRIOR_TOP_K, bone_coordinates, dense_from_sparse, hop_distances, point_prior, sparse_top_k,
)
from services.skinning.vertex_weights import points_to_vertices

TARGET_TOP_K = 4


# ----------------------------------------------------------------------------------------------------------- cache
def cache_shard(shard: Path, out: Path, log=print) -> Path:
    """One dataset shard -> one cache file (see the module docstring); skipped when ``out`` exists."""
    if out.is_file():
        return out
    samples = read_shard(shard)
    recs = {k: [] for k in ("points", "joints", "parents", "t_idx", "t_val", "p_idx", "p_val", "source")}
    jo = [0]
    start = time.perf_counter()
    for s in samples:
        pts = s.points.astype(np.float32)
        target = points_to_vertices(s.vertices, s.rig.weights, pts[:, :3], k=3)
        prior = point_prior(s.vertices, s.faces, s.rig, pts[:, :3])
        ti, tv = sparse_top_k(target, TARGET_TOP_K)
        pi, pv = sparse_top_k(prior, PRIOR_TOP_K)
        for k, v in (("points", s.points), ("joints", s.rig.joints), ("parents", s.rig.parents), ("t_idx", ti),
                     ("t_val", tv), ("p_idx", pi), ("p_val", pv), ("source", s.source)):
            recs[k].append(v)
        jo.append(jo[-1] + s.rig.num_joints)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp.npz")
    np.savez(tmp, points=np.stack(recs["points"]).astype(np.float16),
             joints=np.concatenate(recs["joints"]).astype(np.float32),
             parents=np.concatenate(recs["parents"]).astype(np.int16), joint_offsets=np.array(jo, np.int64),
             t_idx=np.stack(recs["t_idx"]), t_val=np.stack(recs["t_val"]), p_idx=np.stack(recs["p_idx"]),
             p_val=np.stack(recs["p_val"]), source=np.array(recs["source"]))
    os.replace(tmp, out)
    log(f"cached {shard} ({len(samples)} shapes, {time.perf_counter() - start:.0f} s) -> {out}")
    return out


def build_cache(data: Path, cache: Path, log=print) -> list[Path]:
    """Cache every shard of ``data/{validation,train}`` (validation first). Several processes may run this at once:
    each shard is claimed with an exclusive ``.lock`` file (a stale lock from a killed run must be deleted)."""
    todo = [p for split in ("validation", "train") for p in sorted((Path(data) / split).glob("shard_*.npz"))]
    done = []
    for shard in todo:
        out = Path(cache) / shard.parent.name / shard.name
        done.append(out)
        if out.is_file():
            continue
        out.parent.mkdir(parents=True, exist_ok=True)
        lock = out.with_suffix(".lock")
        try:
            os.close(os.open(lock, os.O_CREAT | os.O_EXCL))
        except FileExistsError:
            continue  # another process is on it
        try:
            cache_shard(shard, out, log)
        finally:
            lock.unlink(missing_ok=True)
    return done


def cached_files(data: Path, cache: Path) -> list[Path]:
    """The cache files that exist for the shards under ``data`` (validation first)."""
    todo = [p for split in ("validation", "train") for p in sorted((Path(data) / split).glob("shard_*.npz"))]
    return [f for f in (Path(cache) / p.parent.name / p.name for p in todo) if f.is_file()]


class CachedShape:
    """One cached shape, the GT weights and prior kept sparse."""

    __slots__ = ("points", "joints", "parents", "t_idx", "t_val", "p_idx", "p_val", "source", "bones", "dist")

    def __init__(self, **kw):
        for k, v in kw.items():
            setattr(self, k, v)
        self.bones = bone_coordinates(self.joints, self.parents)
        self.dist = hop_distances(self.parents)

    @property
    def num_joints(self) -> int:
        return len(self.joints)


def read_cache(path: Path) -> list[CachedShape]:
    with np.load(path) as z:
        d = {k: z[k] for k in z.files}
    jo = d["joint_offsets"]
    return [CachedShape(points=d["points"][i], joints=d["joints"][jo[i]:jo[i + 1]],
                        parents=d["parents"][jo[i]:jo[i + 1]].astype(np.int64), t_idx=d["t_idx"][i],
                        t_val=d["t_val"][i], p_idx=d["p_idx"][i], p_val=d["p_val"][i], source=str(d["source"][i]))
            for i in range(len(d["source"]))]


# ----------------------------------------------------------------------------------------------------------- train
def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def _pose_augment(pts: np.ndarray, W: np.ndarray, shape: CachedShape, rng: np.random.Generator,
                  p_apply: float) -> tuple[np.ndarray, np.ndarray]:
    """Paper pose augmentation of one training shape: (n, 6) points with (n, J) GT weights -> (points', joints'),
    re-normalised to the [-0.5, 0.5] frame; unchanged with probability 1 - p_apply (or for a 1-joint rig)."""
    from services.data.augment import random_local_rotations
    from services.rig.kinematics import forward_kinematics, quat_to_matrix, skinning_transforms

    J = shape.num_joints
    if J < 2 or rng.random() >= p_apply or not np.all(shape.parents[1:] < np.arange(1, J)):
        return pts, shape.joints
    quats = torch.as_tensor(random_local_rotations(rng, J))
    joints = torch.as_tensor(shape.joints, dtype=torch.float32)
    grot, gpos = forward_kinematics(joints, shape.parents.tolist(), quat_to_matrix(quats), torch.zeros(3))
    R, t = skinning_transforms(joints, grot, gpos)
    w = torch.as_tensor(W)
    Rb = torch.einsum("nj,jab->nab", w, R)  # blended rotations
    x = torch.as_tensor(pts[:, :3])
    xyz = torch.einsum("nab,nb->na", Rb, x) + w @ t
    nrm = torch.nn.functional.normalize(torch.einsum("nab,nb->na", Rb, torch.as_tensor(pts[:, 3:])), dim=-1)
    xyz, gpos = xyz.numpy(), gpos.numpy()
    lo, hi = xyz.min(0), xyz.max(0)
    c, s = (lo + hi) / 2, 1.0 / (float((hi - lo).max()) + 1e-5)
    return np.concatenate([(xyz - c) * s, nrm.numpy()], 1).astype(np.float32), ((gpos - c) * s).astype(np.float32)


def make_batch(shapes: list[CachedShape], n_points: int, rng: np.random.Generator | None, p_aug: float = 0.0):
    """Pad a list of shapes into tensors: points (B, n, 6), bones (B, Jm, 6), dist (B, Jm, Jm), mask (B, Jm),
    prior (B, n, Jm), target (B, n, Jm). With ``rng`` the points are a random subset and pose-augmented."""
    Jm = max(s.num_joints for s in shapes)
    B = len(shapes)
    P = np.zeros((B, n_points, 6), np.float32)
    bones = np.zeros((B, Jm, 6), np.float32)
    dist = np.full((B, Jm, Jm), 999, np.int64)
    mask = np.zeros((B, Jm), bool)
    prior = np.zeros((B, n_points, Jm), np.float32)
    target = np.zeros((B, n_points, Jm), np.float32)
    for b, s in enumerate(shapes):
        J = s.num_joints
        N = len(s.points)
        idx = (rng.choice(N, n_points, replace=N < n_points) if rng is not None
               else np.linspace(0, N - 1, n_points).astype(np.int64))
        pts = s.points[idx].astype(np.float32)
        T = dense_from_sparse(s.t_idx[idx], s.t_val[idx], J)
        joints = s.joints
        if rng is not None and p_aug > 0:
            pts, joints = _pose_augment(pts, T, s, rng, p_aug)
        P[b] = pts
        bones[b, :J] = bone_coordinates(joints, s.parents)
        dist[b, :J, :J] = s.dist
        mask[b, :J] = True
        prior[b, :, :J] = dense_from_sparse(s.p_idx[idx], s.p_val[idx], J)
        target[b, :, :J] = T
    t = torch.as_tensor
    return t(P), t(bones), t(dist), t(mask), t(prior), t(target)


def point_l1(model, shapes: list[CachedShape], n_points: int, batch: int = 4) -> dict:
    """Mean per-point L1 (evaluator filter: 1e-3 and 0.15 x row max) of the model and of the prior alone."""
    from services.eval.skin_metrics import filter_prediction

    model.eval()
    out_m, out_p = [], []
    with torch.no_grad():
        for i in range(0, len(shapes), batch):
            chunk = shapes[i:i + batch]
            P, bones, dist, mask, prior, target = make_batch(chunk, n_points, None)
            W = model(P, bones, dist, mask, prior if model.cfg.use_prior else None)
            for b, s in enumerate(chunk):
                J = s.num_joints
                g = target[b, :, :J].numpy()
                out_m.append(np.abs(filter_prediction(W[b, :, :J].numpy()) - g).sum(1).mean())
                out_p.append(np.abs(filter_prediction(prior[b, :, :J].numpy()) - g).sum(1).mean())
    model.train()
    return {"l1": float(np.mean(out_m)), "l1_prior": float(np.mean(out_p))}


def _save(path: Path, model, cfg, opt, step: int, rng: np.random.Generator, extra: dict) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save({"config": cfg.to_dict(), "model": model.state_dict(),
                "optimizer": None if opt is None else opt.state_dict(), "step": step,
                "rng": None if rng is None else rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
                **extra}, tmp)
    os.replace(tmp, path)


def _write_curve(out: Path, rows: list[dict]) -> None:
    keys = sorted({k for r in rows for k in r}, key=lambda k: (k != "step", k))
    with open(out / "loss.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    (out / "loss.json").write_text(json.dumps(rows))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        steps = [r["step"] for r in rows if "loss" in r]
        plt.figure(figsize=(6, 4))
        plt.plot(steps, [r["loss"] for r in rows if "loss" in r], label="train CE")
        plt.xlabel("step")
        plt.legend()
        plt.savefig(out / "loss.png", dpi=80)
        plt.close()
    except ImportError:
        pass


def train(data: Path, out: Path, cache: Path | None = None, *, steps: int = 1000, batch: int = 8,
          points_per_sample: int = 512, lr: float = 5e-4, weight_decay: float = 0.01, p_aug: float = 0.5,
          eval_every: int = 100, eval_shapes: int = 32, eval_points: int = 1024, max_minutes: float | None = None,
          resume: bool = False, seed: int = 0, device: str = "cpu", config: dict | None = None,
          threads: int = 1, cache_only: bool = False, log=print) -> dict:
    """Train on the shards under ``data`` (cached to ``cache``, default DATA/skin_cache), write ``out/best.pt``,
    ``out/last.pt`` and the loss curve; returns a summary. Stops after ``steps`` or ``max_minutes``.

    ``cache_only``: do not cache missing shards here (another process is building them); training starts on the
    cached ones and picks up newly cached training shards at every evaluation."""
    from services.skinning.model import SkinConfig, SkinningNet

    torch.set_num_threads(threads)
    seed_everything(seed)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cache = Path(cache) if cache else Path(data) / "skin_cache"
    files = cached_files(Path(data), cache) if cache_only else build_cache(Path(data), cache, log=log)
    loaded = {f for f in files if f.parent.name == "train"}
    train_shapes = [s for f in sorted(loaded) for s in read_cache(f)]
    val_all = [s for f in files if f.parent.name == "validation" for s in read_cache(f)]
    if not val_all:  # no validation split: hold out the last shapes of training
        val_all, train_shapes = train_shapes[-eval_shapes:], train_shapes[:-eval_shapes]
    vrng = np.random.default_rng(seed + 1)
    val = [val_all[i] for i in sorted(vrng.choice(len(val_all), min(eval_shapes, len(val_all)), replace=False))]
    log(f"{len(train_shapes)} training shapes, {len(val)} of {len(val_all)} validation shapes for selection")

    cfg = SkinConfig(**config) if config else SkinConfig.small()
    model = SkinningNet(cfg).to(device)
    decay = [p for n, p in model.named_parameters() if p.dim() >= 2]
    no_decay = [p for n, p in model.named_parameters() if p.dim() < 2]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0}],
                            lr=lr, betas=(0.9, 0.99))
    rng = np.random.default_rng(seed)
    step, rows, best, elapsed0 = 0, [], float("inf"), 0.0
    if resume and (out / "last.pt").is_file():
        ck = torch.load(out / "last.pt", map_location=device, weights_only=False)
        cfg = SkinConfig(**ck["config"])
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        step, rows, best, elapsed0 = ck["step"], ck.get("rows", []), ck.get("best", best), ck.get("elapsed", 0.0)
        rng.bit_generator.state = ck["rng"]
        torch.set_rng_state(ck["torch_rng"])
        log(f"resumed at step {step}")
    log(f"model: {model.num_params() / 1e6:.2f} M parameters, config {cfg.to_dict()}")
    warmup = min(50, max(steps // 20, 1))
    start = time.perf_counter() - elapsed0

    def evaluate_now():
        nonlocal best
        m = point_l1(model, val, eval_points)
        m["step"] = step
        rows.append(m)
        if m["l1"] < best:
            best = m["l1"]
            _save(out / "best.pt", model, cfg, None, step, None, {"val": m})
        log(f"step {step}: val point L1 {m['l1']:.4f} (prior alone {m['l1_prior']:.4f}, best {best:.4f})")

    if step == 0:
        evaluate_now()
    running = None
    while step < steps:
        if max_minutes is not None and time.perf_counter() - start > 60 * max_minutes:
            log(f"time budget of {max_minutes} min reached at step {step}")
            break
        lr_now = lr * min(1.0, (step + 1) / warmup) * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * step / steps)))
        for g in opt.param_groups:
            g["lr"] = lr_now
        chosen = [train_shapes[i] for i in rng.choice(len(train_shapes), batch, replace=False)]
        P, bones, dist, mask, prior, target = [t.to(device) for t in make_batch(chosen, points_per_sample, rng, p_aug)]
        loss = model(P, bones, dist, mask, prior if cfg.use_prior else None, target=target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        step += 1
        running = loss.item() if running is None else 0.95 * running + 0.05 * loss.item()
        if step % 10 == 0:
            rows.append({"step": step, "loss": loss.item(), "loss_ema": running, "lr": lr_now,
                         "seconds": time.perf_counter() - start})
            log(f"step {step} loss {loss.item():.4f} (ema {running:.4f}) lr {lr_now:.2e} "
                f"{time.perf_counter() - start:.0f} s")
        if step % eval_every == 0 or step == steps:
            evaluate_now()
            if cache_only:
                new = [f for f in cached_files(Path(data), cache) if f.parent.name == "train" and f not in loaded]
                for f in new:
                    train_shapes += read_cache(f)
                    loaded.add(f)
                if new:
                    log(f"added {len(new)} newly cached shard(s): {len(train_shapes)} training shapes")
            _save(out / "last.pt", model, cfg, opt, step, rng,
                  {"rows": rows, "best": best, "elapsed": time.perf_counter() - start})
            _write_curve(out, rows)
    if not rows or rows[-1].get("step") != step or "l1" not in rows[-1]:
        evaluate_now()
    _save(out / "last.pt", model, cfg, opt, step, rng, {"rows": rows, "best": best,
                                                         "elapsed": time.perf_counter() - start})
    _write_curve(out, rows)
    summary = {"steps": step, "best_val_point_l1": best, "seconds": round(time.perf_counter() - start, 1),
               "train_shapes": len(train_shapes), "val_shapes": len(val), "params": model.num_params()}
    (out / "train_summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def export(checkpoint: Path, dest: Path, post: dict | None = None, extra: dict | None = None) -> Path:
    """Strip a training checkpoint to what inference needs (config, weights, post-processing) at ``dest``."""
    ck = torch.load(checkpoint, map_location="cpu", weights_only=False)
    dest.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"config": ck["config"], "model": ck["model"], "post": post or {}, "step": ck["step"],
                **(extra or {})}, dest)
    return dest


def main(argv: list[str] | None = None) -> int:
    """``puppeteer3d train skin --data SHARDS --out DIR [...]``."""
    import argparse

    ap = argparse.ArgumentParser(prog="puppeteer3d train skin")
    add_arguments(ap)
    return run(ap.parse_args(argv))


def add_arguments(ap) -> None:
    ap.add_argument("--data", required=True, help="shard folder (with train/ and validation/)")
    ap.add_argument("--out", required=True, help="output folder (best.pt, last.pt, loss.csv/json, model.pt)")
    ap.add_argument("--cache", help="prior/target cache folder (default DATA/skin_cache)")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--points", type=int, default=512, help="query points per training shape")
    ap.add_argument("--lr", type=float, default=5e-4)
    ap.add_argument("--eval-every", type=int, default=100)
    ap.add_argument("--max-minutes", type=float)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="cpu", help="cpu | cuda")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--cache-only", action="store_true",
                    help="train on the shards cached so far (and those cached meanwhile) instead of caching first")
    ap.add_argument("--config", help="JSON overrides of SkinConfig.small(), e.g. '{\"depth\": 2}'")


def run(args) -> int:
    from services.skinning.model import SkinConfig

    config = None
    if args.config:
        config = dict(SkinConfig.small().to_dict(), **json.loads(args.config))
    summary = train(Path(args.data), Path(args.out), args.cache, steps=args.steps, batch=args.batch,
                    points_per_sample=args.points, lr=args.lr, eval_every=args.eval_every,
                    max_minutes=args.max_minutes, resume=args.resume, seed=args.seed, device=args.device,
                    config=config, threads=args.threads, cache_only=args.cache_only,
                    log=lambda m: print(m, flush=True))
    export(Path(args.out) / "best.pt", Path(args.out) / "model.pt")
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())


# ------------------------------------------------------------------------------------ vertex post-processing
# prior_blend 0.5 is skin-v1's (models/skin-v1/MODEL_CARD.md); a network without a prior gets the 0 entries only
POST_GRID = [{"k": k, "smooth": sm, "relative": r, "prior_blend": b} for k in (1, 3, 8) for sm in (False, True)
             for r in (0.0, 0.15, 0.35) for b in (0.0, 0.5)]


def tune_post(model_path: Path, data: str | Path, split: str = "validation", grid: list[dict] | None = None,
              log=print) -> list[dict]:
    """Score each vertex post-processing setting of ``grid`` (default POST_GRID) on the GT assets under ``data`` of
    ``split`` with the evaluator's metrics (services.eval); the network runs once per asset. Returns one summary
    per setting, best (lowest mean L1) first."""
    from services.data.split import split_of
    from services.eval.evaluate import find_sources, load_source
    from services.eval.skin_metrics import deformation_error, skin_scores
    from services.rig.rig import Rig
    from services.skinning.predict import load_model, network_inputs, predict_point_weights
    from services.skinning.vertex_weights import vertex_weights

    model, _ = load_model(model_path)
    grid = grid or [p for p in POST_GRID if model.cfg.use_prior or not p["prior_blend"]]
    per = [[] for _ in grid]
    for src in find_sources(data):
        if split and split_of(src.mesh) != split:
            continue
        asset = load_source(src)
        rig = asset.rig
        x = network_inputs(asset.mesh, rig, model.cfg.use_prior)
        Wp = predict_point_weights(model, x.points, x.rig, x.prior)
        verts, framed = x.vertices, x.rig
        gt_framed = Rig(framed.joints, rig.parents, rig.names, rig.weights)
        for i, post in enumerate(grid):
            W = vertex_weights(x.points[:, :3], Wp, verts, np.asarray(asset.mesh.faces), prior=x.vertex_prior,
                               **post)
            sc = skin_scores(W, rig.weights)
            sc["deform_error"] = deformation_error(verts, W, gt_framed)
            per[i].append(sc)
        log(f"{src.name}: " + ", ".join(f"{per[i][-1]['l1']:.3f}" for i in range(len(grid))))
    out = []
    for post, scores in zip(grid, per):
        out.append({"post": post, **{k: float(np.mean([s[k] for s in scores])) for k in scores[0]}})
    return sorted(out, key=lambda r: r["l1"])
