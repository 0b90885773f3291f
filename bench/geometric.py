"""Benchmark of the geometric fallbacks: services.skeleton.geometric and services.skinning.geometric.

    .venv/bin/python bench/geometric.py [--repeats 3]

1. Speed: for each demo mesh (and subdivided copies, to reach ~20k faces / vertices) the median wall time of
   ``geometric_skeleton`` and ``geometric_weights`` over ``--repeats`` runs, and the process's peak RSS after the
   skeleton runs and after the weight runs. Every mesh is measured in a fresh interpreter, so the peaks do not
   carry over; "base" is the RSS after imports and loading.
2. Against ground truth, when services.assets.gltf_reader exists: on a handful of Quaternius GLBs, the skeleton's
   CD-J2J / J2B / B2B (x100, evaluation frame [-0.5, 0.5], both sides post-processed, as services.eval.evaluate
   scores them), and the weights computed on the GT skeleton (precision / recall %, L1, deformation error) for the
   heat and distance methods.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DATA = ROOT.parent / "shared" / "data"
DEMO = ["fish", "crocodile", "deer", "spiderman"]
SPEED_CASES = [(name, 0) for name in DEMO] + [("spiderman", 1), ("spiderman", 2)]
QUATERNIUS = [
    "animals_pack/Horse", "animals_pack/Fox", "animals_pack/Alpaca", "cute_fish_pack/Koi", "modular_men/Casual",
    "modular_women/Suit", "platformer_game_pack/Crab", "ultimate_space_pack/Astronaut_FinnTheFrog-transformed",
]
BIG_RIG = "modular_women/Suit"  # 51 GT joints: with one subdivision, the 20k-vertex x 50-joint weights case


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _median_time(fn, repeats: int):
    times, out = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), out


def measure_one(name: str, subdivisions: int, repeats: int) -> dict:
    """Run in a child process: time and memory of both stages on one mesh."""
    import trimesh

    from services.skeleton.geometric import geometric_skeleton
    from services.skinning.geometric import geometric_weights

    rig_in = None
    if name in DEMO:
        mesh = trimesh.load(DATA / "demo" / name / "objs" / "mesh.obj", force="mesh")
    else:
        from services.assets.gltf_reader import read_skinned
        from services.rig.prune import prune_helper_joints
        from services.rig.rig import Rig

        asset = read_skinned(DATA / "rigged" / "quaternius" / f"{name}.glb")
        mesh = asset.mesh
        gt = prune_helper_joints(asset.rig)[0]
        rig_in = Rig(gt.joints, gt.parents, gt.names)
    for _ in range(subdivisions):
        mesh = mesh.subdivide()
    base = _peak_mb()
    t_skel, rig = _median_time(lambda: geometric_skeleton(mesh), repeats)
    peak_skel = _peak_mb()
    rig = rig if rig_in is None else rig_in
    t_w, _ = _median_time(lambda: geometric_weights(mesh, rig), repeats)
    return {"mesh": name.split("/")[-1] + (f" x{4 ** subdivisions} faces" if subdivisions else ""),
            "V": len(mesh.vertices), "F": len(mesh.faces), "J": rig.num_joints, "skeleton_s": t_skel,
            "weights_s": t_w, "base_mb": base, "peak_skeleton_mb": peak_skel, "peak_weights_mb": _peak_mb(),
            "rig": "GT" if rig_in is not None else "geometric"}


def speed(repeats: int, with_gltf: bool) -> None:
    cases = SPEED_CASES + ([(BIG_RIG, 1)] if with_gltf else [])
    print(f"== speed: median of {repeats} runs, one process per mesh (cpu count {os.cpu_count()}) ==")
    print(f"{'mesh':<28}{'V':>7}{'F':>7}{'J':>4}  {'skeleton s':>10}{'weights s':>10}"
          f"  {'RSS MB: base':>12}{'after skel':>11}{'after wts':>10}")
    for name, sub in cases:
        out = subprocess.run([sys.executable, __file__, "--one", name, str(sub), str(repeats)],
                             capture_output=True, text=True, check=True)
        r = json.loads(out.stdout.strip().splitlines()[-1])
        rig = "" if r["rig"] == "geometric" else " (GT rig)"
        print(f"{r['mesh'] + rig:<28}{r['V']:>7}{r['F']:>7}{r['J']:>4}  {r['skeleton_s']:>10.2f}{r['weights_s']:>10.2f}"
              f"  {r['base_mb']:>12.0f}{r['peak_skeleton_mb']:>11.0f}{r['peak_weights_mb']:>10.0f}")


def against_ground_truth() -> None:
    import numpy as np

    from services.assets.gltf_reader import read_skinned
    from services.eval.evaluate import Asset, score_skeleton, score_skin
    from services.rig.prune import prune_helper_joints
    from services.skeleton.geometric import geometric_skeleton
    from services.skinning.geometric import geometric_weights

    print("\n== skeleton vs Quaternius GT (x100, evaluation frame; lower is better) ==")
    print(f"{'asset':<36}{'J gt':>5}{'J ours':>7}{'CD-J2J':>8}{'CD-J2B':>8}{'CD-B2B':>8}")
    assets, rows = [], []
    for name in QUATERNIUS:
        skinned = read_skinned(DATA / "rigged" / "quaternius" / f"{name}.glb")
        asset = Asset(name.split("/")[-1], skinned.mesh, prune_helper_joints(skinned.rig)[0])
        assets.append(asset)
        r = score_skeleton(asset, geometric_skeleton)
        if r["status"] != "ok":
            print(f"{asset.name:<36} FAILED {r['error']}")
            continue
        rows.append([r["cd_j2j"], r["cd_j2b"], r["cd_b2b"]])
        print(f"{asset.name:<36}{r['joints_gt']:>5}{r['joints_pred']:>7}{r['cd_j2j']:>8.2f}{r['cd_j2b']:>8.2f}"
              f"{r['cd_b2b']:>8.2f}")
    print(f"{'mean':<48}" + "".join(f"{v:>8.2f}" for v in np.mean(rows, axis=0)))

    print("\n== weights on the GT skeleton vs GT weights (mean over the same assets) ==")
    print(f"{'method':<10}{'precision %':>12}{'recall %':>10}{'L1':>8}{'deform':>9}")
    for method in ("heat", "distance"):
        scores = [score_skin(a, lambda m, s: geometric_weights(m, s, method=method)) for a in assets]
        ok = [s for s in scores if s["status"] == "ok"]
        mean = {k: float(np.mean([s[k] for s in ok])) for k in ("precision", "recall", "l1", "deform_error")}
        print(f"{method:<10}{mean['precision']:>12.1f}{mean['recall']:>10.1f}{mean['l1']:>8.3f}"
              f"{mean['deform_error']:>9.4f}  ({len(scores) - len(ok)} failed)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--one", nargs=3, metavar=("MESH", "SUBDIVISIONS", "REPEATS"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(measure_one(args.one[0], int(args.one[1]), int(args.one[2]))))
        return
    with_gltf = (ROOT / "services" / "assets" / "gltf_reader.py").exists()
    speed(args.repeats, with_gltf)
    if with_gltf:
        against_ground_truth()
    else:
        print("\n(services/assets/gltf_reader.py is missing: no comparison with Quaternius ground truth)")


if __name__ == "__main__":
    main()
