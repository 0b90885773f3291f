"""CPU benchmark of the official Puppeteer models run with our code (issue 10): time and peak RSS.

Skeleton part (:func:`bench_skeleton`): the full-size skeleton model (490 M parameters, random weights written in the
official ``.pth`` layout and read back through ``load_official_skeleton``, so the loader's cost is included) encodes
an 8,192-point cloud and generates a 50-joint skeleton (grammar mask with min = max = 50 joints, so exactly
BOS + 200 + EOS tokens) with our KV-cached SDPA decoder; side by side the same decoder without a cache (every step
re-runs the prefix and all tokens). The no-cache run is timed for its first ``--nocache-steps`` steps and on single
full-sequence forwards at 4 lengths; the 201-step total is extrapolated linearly in the sequence length (stated in
the output). Skinning part: :func:`bench_skin`, when present.

    .venv/bin/python bench/official_cpu.py [--skeleton] [--skin] [--threads 2] [--nocache-steps 6]
"""
from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from services.official.skeleton import (generate_official, load_official_skeleton,  # noqa: E402
                                        official_state_dict)
from services.skeleton.model import SkeletonModel, SkeletonModelConfig  # noqa: E402

JOINTS = 50


def peak_rss_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # ru_maxrss is KiB on Linux


def random_cloud(n: int = 8192, seed: int = 0) -> np.ndarray:
    """An ellipsoid surface in the unit-cube frame (max |c| = 0.9995) with its normals, fp16-exact."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    axes = np.array([0.5, 1.0, 0.3])
    p = d * axes
    p *= 0.9995 / np.abs(p).max()
    nrm = d / axes
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    return np.concatenate([p, nrm], 1).astype(np.float16).astype(np.float32)


def bench_skeleton(args) -> dict:
    torch.manual_seed(0)
    t0 = time.perf_counter()
    src = SkeletonModel(SkeletonModelConfig.official())
    pkg = {"model": {k: v for k, v in official_state_dict(src.state_dict(), src.cfg).items()}}
    from services.official.michelangelo import known_unused_shapes
    for k, s in known_unused_shapes(src.cfg.encoder, "point_encoder.").items():
        pkg["model"][k] = torch.zeros(s)
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    model = load_official_skeleton(pkg)
    load_s = time.perf_counter() - t0
    del src, pkg
    n_params = model.num_parameters()
    pc = random_cloud()
    print(f"skeleton: {n_params / 1e6:.1f} M parameters (+ unused Michelangelo keys), {len(model.state_dict())} "
          f"tensors; random init {build_s:.1f} s, checked official-layout load {load_s:.1f} s; "
          f"peak RSS so far {peak_rss_gib():.2f} GiB")

    with torch.no_grad():
        x = torch.as_tensor(pc)[None]
        t0 = time.perf_counter()
        shape = model.encode(x[..., :3], x[..., 3:])
        enc_s = time.perf_counter() - t0
        prefix = model.embed_prefix(shape, torch.zeros(1, dtype=torch.long))
        t0 = time.perf_counter()
        model.run(prefix)
        prefill_s = time.perf_counter() - t0
    print(f"  encoder (8,192 points -> 257 tokens): {enc_s:.2f} s; decoder prefill (257 tokens): {prefill_s:.2f} s")

    kw = dict(grammar=True, min_joints=JOINTS, max_joints=JOINTS)
    t0 = time.perf_counter()
    tokens, logits = generate_official(model, pc, return_logits=True, **kw)
    cached_s = time.perf_counter() - t0
    steps = len(tokens) - 1  # forward calls after the prefill
    assert len(tokens) == 2 + 4 * JOINTS, len(tokens)
    dec_s = cached_s - enc_s - prefill_s
    print(f"  KV cache: {JOINTS} joints = {len(tokens)} tokens in {cached_s:.1f} s (encoder + prefill + "
          f"{steps} cached steps: {dec_s:.1f} s, {steps / dec_s:.1f} tokens/s); peak RSS {peak_rss_gib():.2f} GiB")

    n = args.nocache_steps
    t0 = time.perf_counter()
    short, short_logits = generate_official(model, pc, use_cache=False, max_new_tokens=n + 1, return_logits=True,
                                            **kw)
    first_s = time.perf_counter() - t0 - enc_s - prefill_s
    same = int(np.argmin(np.append(short == tokens[: len(short)], False)))  # length of the common token prefix
    upto = min(same + 1, len(short))  # rows computed from identical inputs
    a_, b_ = short_logits[:upto], logits[:upto]
    ok = np.isfinite(a_) & np.isfinite(b_)  # grammar-masked entries are -inf in both
    diff = float(np.abs(a_[ok] - b_[ok]).max())
    if same < len(short):
        top = np.sort(b_[-1][np.isfinite(b_[-1])])[-2:]
        print(f"  (cached vs no-cache first differ at token {same}: top-2 logit gap there {top[1] - top[0]:.1e})")
    lengths = [1, 68, 135, 201]
    per = []
    with torch.no_grad():
        for k in lengths:
            seq = torch.as_tensor(tokens[:k + 1])[None]
            ind = torch.as_tensor([[-1] + [1 + (i - 1) // 4 for i in range(1, k + 1)]])
            emb = torch.cat([prefix, model.embed_tokens(seq, ind)], 1)
            t0 = time.perf_counter()
            model.run(emb)
            per.append(time.perf_counter() - t0)
    a, b = np.polyfit(np.array(lengths, float), np.array(per), 1)
    nocache_total = float(sum(a * k + b for k in range(1, steps + 1)))
    print(f"  no cache: first {n} steps measured {first_s:.1f} s ({first_s / n:.2f} s/step; {same} of {len(short)} "
          f"tokens equal to the cached run's, logits within {diff:.1e} there)")
    print(f"  one full forward at 257 + {lengths} tokens: " + ", ".join(f"{p:.2f}" for p in per) + " s")
    print(f"  no cache, {steps} steps extrapolated (linear in length): {nocache_total:.0f} s "
          f"({steps / nocache_total:.2f} tokens/s) = {nocache_total / dec_s:.0f}x the cached decoder")
    print(f"  peak RSS {peak_rss_gib():.2f} GiB, torch threads {torch.get_num_threads()}, "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (other work on the machine slows it)")
    return {"params": n_params, "load_s": load_s, "encoder_s": enc_s, "prefill_s": prefill_s, "cached_s": cached_s,
            "cached_tok_s": steps / dec_s, "nocache_extrapolated_s": nocache_total, "peak_rss_gib": peak_rss_gib()}


SKIN_POINTS = 8192


def bench_skin(args) -> dict:
    """Full-size official skinning model (depth 1: Michelangelo + PartField + head, 337 M parameters; random
    weights in the official layout, read back through the checked loader) on 8,192 points x 50 joints (padded to
    the official 70 slots): forward time (median of 3) with a breakdown, peak RSS."""
    from services.official.skinning import (MAX_JOINTS, bone_and_graph, load_official_skin_state_dict,
                                            to_official_state_dict)
    from services.skinning.model import SkinConfig, SkinningNet

    print(f"skinning: full-size official depth-1 model, {SKIN_POINTS} points x {JOINTS} joints "
          f"({MAX_JOINTS} slots), CPU")
    torch.manual_seed(0)
    t0 = time.perf_counter()
    src = SkinningNet(SkinConfig.official(depth=1))
    sd = {k: (torch.zeros(v.shape) if v.is_meta else v) for k, v in to_official_state_dict(src).items()}
    del src
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    model = load_official_skin_state_dict(sd)
    del sd
    load_s = time.perf_counter() - t0
    n_params = sum(p.numel() for p in model.parameters())
    cloud = random_cloud(SKIN_POINTS, seed=1)
    pts = cloud.copy()
    pts[:, :3] = cloud[:, :3] / (2 * 0.9995)  # the [-0.5, 0.5] frame
    rng = np.random.default_rng(0)
    joints = rng.uniform(-0.4, 0.4, size=(JOINTS, 3))
    parents = np.r_[-1, [rng.integers(0, j) for j in range(1, JOINTS)]]
    bone, dist, valid = bone_and_graph(joints, parents, MAX_JOINTS)
    T = lambda a: torch.as_tensor(np.asarray(a))[None]  # noqa: E731
    inp = (T(pts).float(), T(bone).float(), T(dist), T(valid).bool())
    times = []
    with torch.no_grad():
        for _ in range(3):
            t0 = time.perf_counter()
            w = model(*inp, encoder_points=T(cloud).float())
            times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        model.part_features(inp[0])
        pf_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        model.shape_tokens(None, T(cloud).float())
        enc_s = time.perf_counter() - t0
    assert w.shape == (1, SKIN_POINTS, MAX_JOINTS) and torch.isfinite(w).all()
    med = float(np.median(times))
    print(f"  {n_params / 1e6:.1f} M parameters; build + official state dict {build_s:.1f} s, checked load "
          f"{load_s:.1f} s")
    print(f"  forward (median of 3): {med:.1f} s  [runs: " + ", ".join(f"{x:.1f}" for x in times) + "]")
    print(f"  of which PartField {pf_s:.1f} s, Michelangelo {enc_s:.1f} s, skinning head ~{med - pf_s - enc_s:.1f} s")
    print(f"  peak RSS {peak_rss_gib():.2f} GiB, torch threads {torch.get_num_threads()}, "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (other work on the machine slows it)")
    return {"params": n_params, "load_s": load_s, "forward_median_s": med, "forward_runs_s": times,
            "partfield_s": pf_s, "encoder_s": enc_s, "peak_rss_gib": peak_rss_gib()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--skeleton", action="store_true", help="run the skeleton part (default: every part)")
    ap.add_argument("--skin", action="store_true", help="run the skinning part (default: every part)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--nocache-steps", type=int, default=6)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    every = not (args.skeleton or args.skin)
    if args.skeleton or every:
        bench_skeleton(args)
    if args.skin or every:
        skin = globals().get("bench_skin")
        if skin is None:
            print("skinning: bench_skin() not available yet, skipped")
        else:
            skin(args)


if __name__ == "__main__":
    main()
