"""Benchmark of the ray casting behind the animation's first-frame visibility (services.animation.visibility).

    .venv/bin/python bench/visibility.py [--levels 0 1 2 3] [--repeats 3] [--json OUT]

``visible_vertices`` (one ray per vertex, from the ``front`` preset camera) on the bundled example
``examples/fish/fish.glb`` and its copies subdivided ``level`` times (4x the faces each), as ``observe`` calls it
for every animate job. Two settings of ``cast`` side by side, each in a fresh interpreter so that peak RSS does not
carry over: ``default`` (faces binned on a grid of sqrt(F) / 2 cells per side, pairs tested a million at a time) and
``grid64`` (a 64 x 64 grid and every candidate pair at once: the settings before the grid and the chunks adapted to
the mesh). Both give the same visibility, which the bench checks. Prints the median wall time over ``--repeats``,
the candidate ray/face pairs and the peak RSS.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

EXAMPLE = ROOT / "examples" / "fish" / "fish.glb"
SETTINGS = {"default": {}, "grid64": {"grid": 64, "chunk": 1 << 62}}


def _measure(level: int, setting: str, repeats: int) -> dict:
    """Runs in a fresh interpreter: one mesh, one setting."""
    import numpy as np
    import trimesh

    from services.animation import visibility
    from services.animation.camera import from_preset
    from services.assets.cameras import camera_frame
    from services.assets.mesh_io import load_mesh

    mesh = load_mesh(EXAMPLE)
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    for _ in range(level):
        V, F = trimesh.remesh.subdivide(V, F)
    V = camera_frame(V).apply(V)
    cam = from_preset("front", 512, 512)
    kwargs = SETTINGS[setting]
    times, vis = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        hits = visibility.cast(cam, V, V, F, **kwargs)
        times.append(time.perf_counter() - t0)
        vis = hits.count == 0
    pairs = visibility._FaceBins(cam, V, V[F], kwargs.get("grid")).per_ray.sum()  # what cast pairs
    return {"level": level, "setting": setting, "vertices": len(V), "faces": len(F),
            "median_s": statistics.median(times), "pairs": int(pairs),
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "visible": int(vis.sum()), "visible_sha256": hashlib.sha256(np.packbits(vis).tobytes()).hexdigest()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--levels", type=int, nargs="+", default=[0, 1, 2, 3])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--one", nargs=2, metavar=("LEVEL", "SETTING"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(_measure(int(args.one[0]), args.one[1], args.repeats)))
        return
    rows = []
    for level in args.levels:
        for setting in SETTINGS:
            out = subprocess.run([sys.executable, __file__, "--one", str(level), setting, "--repeats",
                                  str(args.repeats)], capture_output=True, text=True, check=True).stdout
            rows.append(json.loads(out.strip().splitlines()[-1]))
            r = rows[-1]
            print(f"level {level} {setting:8s} V={r['vertices']:7d} F={r['faces']:7d}  median {r['median_s']:7.3f} s  "
                  f"pairs {r['pairs'] / 1e6:8.2f} M  peak RSS {r['peak_rss_mb']:7.0f} MB  visible {r['visible']}",
                  flush=True)
        a, b = rows[-2], rows[-1]
        same = a["visible_sha256"] == b["visible_sha256"]
        print(f"level {level} grid64 / default: time {b['median_s'] / a['median_s']:.1f}x, peak RSS "
              f"{b['peak_rss_mb'] / a['peak_rss_mb']:.1f}x, same visibility: {same}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
