"""Benchmark of video-guided animation (issue 7): prints the figures of the synthetic protocol and the demos.

Synthetic protocol (services/animation/protocol.py): an asset's first clip, eased in from rest over 0.5 s and
ping-ponged to 5 s, is rendered with pyrender at 512 px and 30 fps (white or noise background), encoded as H.264,
and recovered at 10 fps from the rest mesh + rig + video with a preset camera. Figures: joint position error in %
of the bbox diagonal, silhouette IoU against the truth, jitter (joint acceleration / truth's), wall time.
The depth figure is the part of the joint error along the viewing axis, which one view pins least.
``--true-start`` also fits every clip with the true motion among its starts: its error is what the objective
allows, and the plain fit's excess over it (at a higher final loss) is the start search's.
``--oracle-depth`` also fits every clip given its true disparity as the depth model's output: an upper bound for
what a user's monocular depth model (``--depth-model``) can add.
Demos: fish and crocodile (real generated videos) with camera=auto: IoU against the video masks, time.

    .venv/bin/python bench/animation.py                 # everything (several minutes on 2 cores)
    .venv/bin/python bench/animation.py --only tube Tuna --skip-demos
    .venv/bin/python bench/animation.py --rest-start    # the same without the fit's turned starts
    .venv/bin/python bench/animation.py --seeds 0 1 --skip-demos --skip-timing  # compare changes over seeds
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from services.animation.animate import AnimateConfig, animate  # noqa: E402
from services.animation.optimize import Config  # noqa: E402
from services.animation.protocol import case_from_glb, run_case, tube_case  # noqa: E402
from services.assets.mesh_io import load_mesh  # noqa: E402
from services.assets.rignet import read_rignet  # noqa: E402

DATA = REPO.parent / "shared" / "data"
QUATERNIUS = DATA / "rigged" / "quaternius"
# (asset, camera, background): fish, quadrupeds, a crab, robots; side, diagonal and front views.
CASES = [
    ("cute_fish_pack/Tuna.glb", "right", "white"),
    ("cute_fish_pack/Koi.glb", "front_right", "white"),
    ("cute_fish_pack/Shark.glb", "left", "noise"),
    ("platformer_game_pack/Crab.glb", "front_right", "noise"),
    ("animals_pack/Fox.glb", "left", "white"),
    ("animals_pack/Horse.glb", "front_left", "noise"),
    ("cyberpunk_pack/Enemy_Flying.glb", "front", "white"),
    ("platformer_game_pack/Character.glb", "front", "white"),
]
TIMING = ("cyberpunk_pack/Enemy_Large_Gun.glb", "front_right", "white")  # 10.5k vertices, 50 frames
DEMOS = ("fish", "crocodile")


def _row(r: dict) -> str:
    return (f"{r['case'][:38]:38s} {r['camera']:11s} {r['background']:5s} V={r['vertices']:5d} J={r['joints']:2d} "
            f"T={r['frames']:2d}  joint_err={r['joint_error_pct']:5.2f}% (depth {r['depth_error_pct']:5.2f}%)  "
            f"IoU={r['iou']:.3f} (min {r['iou_min']:.3f})"
            f"  jitter={r['jitter_ratio']:.2f}  loss={r['fit_loss']:.3f}  {r['seconds']:5.1f}s  [{r['mask_method']}]")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", nargs="*", help="run only cases whose asset name contains one of these")
    ap.add_argument("--skip-demos", action="store_true")
    ap.add_argument("--skip-timing", action="store_true")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    ap.add_argument("--oracle-depth", action="store_true", help="also fit each clip with its true disparity")
    ap.add_argument("--true-start", action="store_true",
                    help="also fit each clip with the true motion among its starts: the error left is the "
                         "objective's, the rest of the plain fit's is the search's")
    ap.add_argument("--rest-start", action="store_true",
                    help="start the fit from the rest pose only (no turned starts), for comparison")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0],
                    help="fit every clip once per seed (surface samples, torch); summaries per seed and over all")
    ap.add_argument("--json", type=Path, help="write all figures here")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    keep = (lambda name: any(k in name for k in args.only)) if args.only else (lambda name: True)
    config = AnimateConfig(optimize=Config(starts=((),))) if args.rest_start else AnimateConfig()

    cases = ([tube_case()] if keep("tube") else []) + [
        case_from_glb(QUATERNIUS / asset, camera=camera, background=background)
        for asset, camera, background in CASES if keep(asset)]
    # the fits each clip also gets, when asked for: what run_case is given for them
    variants = {"true depth": ({"oracle_depth": True}, args.oracle_depth),
                "true start": ({"true_start": True}, args.true_start)}
    results, extra = [], {name: [] for name in variants}
    for seed in args.seeds:  # the fit is chaotic: one seed's figures move by tenths of a percent on a small change
        seeded = replace(config, optimize=replace(config.optimize, seed=seed))
        for case in cases:
            results.append({"seed": seed, **run_case(case, config=seeded)})
            print(f"seed {seed}", _row(results[-1]), flush=True)
            for name, (kwargs, asked) in variants.items():
                if asked:
                    extra[name].append({"seed": seed, **run_case(case, config=seeded, **kwargs)})
                    print(f"  + {name}:", _row(extra[name][-1]), flush=True)
    keys = ("joint_error_pct", "depth_error_pct", "iou", "jitter_ratio", "seconds")
    for label, rows in [("synthetic", results)] + [(f"synthetic + {name}", rows) for name, rows in extra.items()]:
        groups = [(f"seed {seed}", [r for r in rows if r["seed"] == seed]) for seed in args.seeds]
        for name, group in groups + ([("all seeds", rows)] if len(args.seeds) > 1 else []):
            if group:
                mean = {k: np.mean([r[k] for r in group]) for k in keys}
                print(f"SUMMARY {label} ({len(group)} clips, {name}): "
                      f"joint_err={mean['joint_error_pct']:.2f}% (depth {mean['depth_error_pct']:.2f}%)  "
                      f"IoU={mean['iou']:.3f}  jitter={mean['jitter_ratio']:.2f}  seconds/clip={mean['seconds']:.1f}")
    config = replace(config, optimize=replace(config.optimize, seed=args.seeds[0]))  # for the timing and demos
    timing = None
    if not args.skip_timing and keep(TIMING[0]):
        timing = run_case(case_from_glb(QUATERNIUS / TIMING[0], camera=TIMING[1], background=TIMING[2]),
                          config=config)
        print("TIMING", _row(timing), "stages:", timing["timings"], flush=True)
    demos = []
    if not args.skip_demos:
        for name in DEMOS:
            root = DATA / "demo" / name
            mesh = load_mesh(root / "objs" / "mesh.obj")
            rig = read_rignet(root / "objs" / "rig.txt", vertices=np.asarray(mesh.vertices), fill_unskinned=True)
            t0 = time.perf_counter()
            _, report = animate(mesh, rig, root / "input.mp4", camera="auto", config=config)
            demos.append({"demo": name, "iou_video_masks": report["iou_mean"], "iou_min": min(report["iou"]),
                          "track_error_px": report["track_error_mean_px"], "seconds": time.perf_counter() - t0,
                          "camera": report["camera"]["preset"], "frames": report["frames"],
                          "vertices": len(mesh.vertices), "joints": rig.num_joints, "timings": report["timings"]})
            d = demos[-1]
            print(f"DEMO {name:10s} V={d['vertices']} J={d['joints']} T={d['frames']} camera=auto->{d['camera']}  "
                  f"IoU(video masks)={d['iou_video_masks']:.3f} (min {d['iou_min']:.3f})  "
                  f"track_err={d['track_error_px']:.2f}px@512  {d['seconds']:.1f}s  {d['timings']}", flush=True)
    if args.json:
        args.json.write_text(json.dumps({"synthetic": results, "synthetic_true_depth": extra["true depth"],
                                         "synthetic_true_start": extra["true start"], "timing": timing,
                                         "demos": demos}, indent=1))


if __name__ == "__main__":
    main()
