"""Benchmark of the skeleton generator (services.skeleton): time per shape, tokens/s with and without KV cache, RSS.

    .venv/bin/python bench/skeleton.py [--model models/skeleton-v2/model.pt] [--repeats 5] [--threads 1] [--json OUT]

For each demo mesh (../shared/data/demo/*/objs/mesh.obj and the Articulation-XL sample): the median over
``--repeats`` runs of the full ``predict_skeleton`` (8,192-point sampling + encoder + greedy grammar-masked decoding
with the KV cache + post-processing), of the encoder alone, and of the decoding alone with and without the KV cache
(the no-cache run recomputes the whole prefix each step and produces the same tokens), as tokens per second.
Peak RSS (ru_maxrss) is read at the end. Without a checkpoint, a randomly initialised default-config model is timed
(decoding then runs to the joint cap, the worst case).
"""
from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "demo"


def _meshes():
    from services.assets.mesh_io import load_mesh

    paths = sorted(DATA.glob("*/objs/mesh.obj")) + sorted(DATA.glob("articulation_xl_sample/*.obj"))
    return [(p.parent.parent.name if p.name == "mesh.obj" else p.parent.name, load_mesh(p)) for p in paths]


def _timed(fn, repeats: int):
    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", help="checkpoint (default: the newest models/skeleton-*/model.pt)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--max-joints", type=int, default=64)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    from services.eval.frame import eval_frame
    from services.skeleton.generate import decode, shape_input
    from services.skeleton.model import SkeletonModel
    from services.skeleton.predict import default_checkpoint, load_model, predict_skeleton

    path = Path(args.model) if args.model else default_checkpoint()
    model = load_model(path) if path else SkeletonModel().eval()
    print(f"model: {path or 'random default config'}; {model.num_parameters() / 1e6:.2f} M parameters; "
          f"{args.threads} thread(s); torch {torch.__version__}")
    rows = []
    for name, mesh in _meshes():
        frame, pts, nrm = eval_frame(mesh)
        cloud = np.concatenate([frame.apply(pts), nrm], 1)
        with torch.no_grad():
            p, n = shape_input(cloud)
            t_enc, shape = _timed(lambda: model.encode(p, n), args.repeats)
            t_kv, toks = _timed(lambda: decode(model, shape, args.max_joints), args.repeats)
            t_nc, toks_nc = _timed(lambda: decode(model, shape, args.max_joints, use_cache=False),
                                   max(1, args.repeats // 2))
        assert toks == toks_nc, "KV-cache and no-cache decoding disagree"
        if path:
            t_all, rig = _timed(lambda: predict_skeleton(mesh, path, args.max_joints), args.repeats)
            joints = rig.num_joints
        else:
            t_all, joints = float("nan"), None
        row = {"mesh": name, "points": len(cloud), "tokens": len(toks), "joints": joints,
               "predict_s": t_all, "encoder_s": t_enc, "decode_kv_s": t_kv, "decode_nocache_s": t_nc,
               "tokens_per_s_kv": len(toks) / t_kv, "tokens_per_s_nocache": len(toks) / t_nc}
        rows.append(row)
        print(f"{name:<24} tokens {len(toks):4d} joints {joints}  predict {t_all:.3f} s  encoder {t_enc:.3f} s  "
              f"decode kv {t_kv:.3f} s ({row['tokens_per_s_kv']:.0f} tok/s)  no cache {t_nc:.3f} s "
              f"({row['tokens_per_s_nocache']:.0f} tok/s)")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    summary = {k: statistics.median([r[k] for r in rows]) for k in
               ("predict_s", "encoder_s", "decode_kv_s", "decode_nocache_s", "tokens_per_s_kv", "tokens_per_s_nocache")}
    summary["peak_rss_mb"] = peak
    print("median: " + ", ".join(f"{k} {v:.3f}" for k, v in summary.items()))
    if args.json:
        Path(args.json).write_text(json.dumps({"summary": summary, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
