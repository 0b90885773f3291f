"""Benchmark of the skinning network (services.skinning.model): forward time and peak RSS.

    .venv/bin/python bench/skinning.py [--checkpoint models/skin-v1/model.pt] [--repeats 5] [--threads 1]
                                       [--json OUT] [--full]

Cases: 8,192 points x 70 joints (the official slot count) and 8,192 points x 100 joints (the skeleton model's
ceiling, which the official code skips), batch 1, eval mode, no grad; each in a fresh interpreter so that the peak
RSS is the case's own ("base" = RSS after imports and model load). Reported: median forward seconds over
``--repeats`` runs after one warm-up. The prior input (heat weights at the points) is random here: its cost is the
geometric fallback's, reported separately with ``--full``, which times ``predict_weights`` end to end (sampling,
heat prior, network, vertex post-processing) on the Articulation-XL sample. Target: forward <= 0.3 s.
"""
from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CASES = [(8192, 70), (8192, 100)]
XL = ROOT.parent / "shared" / "data" / "demo" / "articulation_xl_sample"


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _one(checkpoint: str | None, N: int, J: int, repeats: int, threads: int) -> dict:
    import numpy as np
    import torch

    torch.set_num_threads(threads)
    from services.skinning.model import SkinConfig, SkinningNet
    from services.skinning.predict import hop_distances, load_model

    if checkpoint:
        model, _ = load_model(checkpoint)
    else:
        torch.manual_seed(0)
        model = SkinningNet(SkinConfig.small()).eval()
    base = _peak_mb()
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(1, N, 6, generator=g) - 0.5
    pts[..., 3:] = torch.nn.functional.normalize(pts[..., 3:], dim=-1)
    bones = torch.rand(1, J, 6, generator=g) - 0.5
    dist = torch.as_tensor(hop_distances(np.r_[-1, np.arange(J - 1) // 2]))[None]  # a binary tree
    prior = torch.softmax(4 * torch.randn(1, N, J, generator=g), -1) if model.cfg.use_prior else None
    times = []
    with torch.no_grad():
        for i in range(repeats + 1):
            t = time.perf_counter()
            w = model(pts, bones, dist, prior=prior)
            if i:
                times.append(time.perf_counter() - t)
    assert w.shape == (1, N, J)
    return {"points": N, "joints": J, "threads": threads, "params": model.num_params(),
            "forward_s": statistics.median(times), "min_s": min(times), "base_rss_mb": base,
            "peak_rss_mb": _peak_mb()}


def _full(checkpoint: str, threads: int) -> dict:
    import torch

    torch.set_num_threads(threads)
    from services.eval.evaluate import find_sources, load_source
    from services.skinning.predict import load_model, predict_weights

    load_model(checkpoint)
    asset = load_source(find_sources(XL)[0])
    t = time.perf_counter()
    W = predict_weights(asset.mesh, asset.rig, checkpoint)
    return {"case": "predict_weights end to end (Articulation-XL sample)", "vertices": int(W.shape[0]),
            "joints": int(W.shape[1]), "seconds": time.perf_counter() - t, "peak_rss_mb": _peak_mb()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=None, help="default: models/skin-v1/model.pt if present, else random")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json")
    ap.add_argument("--full", action="store_true", help="also time predict_weights end to end")
    ap.add_argument("--case", help=argparse.SUPPRESS)
    args = ap.parse_args()
    ckpt = args.checkpoint
    if ckpt is None and (ROOT / "models/skin-v1/model.pt").is_file():
        ckpt = str(ROOT / "models/skin-v1/model.pt")
    if args.case:  # child process
        if args.case == "full":
            print(json.dumps(_full(ckpt, args.threads)))
        else:
            N, J = map(int, args.case.split("x"))
            print(json.dumps(_one(ckpt, N, J, args.repeats, args.threads)))
        return 0
    results = []
    cases = [f"{N}x{J}" for N, J in CASES] + (["full"] if args.full and ckpt else [])
    for case in cases:
        cmd = [sys.executable, __file__, "--case", case, "--repeats", str(args.repeats), "--threads",
               str(args.threads)] + (["--checkpoint", ckpt] if ckpt else [])
        out = subprocess.run(cmd, capture_output=True, text=True, check=True, cwd=ROOT)
        r = json.loads(out.stdout.strip().splitlines()[-1])
        results.append(r)
        if case == "full":
            print(f"{r['case']}: {r['vertices']} vertices x {r['joints']} joints: {r['seconds']:.2f} s, "
                  f"peak RSS {r['peak_rss_mb']:.0f} MB")
        else:
            ok = "ok" if r["forward_s"] <= 0.3 else "over the 0.3 s target"
            print(f"{r['points']} points x {r['joints']} joints ({r['threads']} thread(s), {r['params'] / 1e6:.2f} M "
                  f"params): forward {r['forward_s']:.3f} s (min {r['min_s']:.3f}) [{ok}], peak RSS "
                  f"{r['peak_rss_mb']:.0f} MB (base {r['base_rss_mb']:.0f} MB)")
    print(f"checkpoint: {ckpt or 'random SkinConfig.small()'}; load average now {Path('/proc/loadavg').read_text().split()[:3]}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
