"""Benchmark of rig + animate on dense meshes: wall time per stage and peak RSS, up to the upload limit.

    .venv/bin/python bench/dense_mesh.py [--levels 0 2 4] [--faces 1000000] [--camera auto] [--json OUT]

The bundled example ``examples/fish/fish.glb`` subdivided ``level`` times (4x the faces each: level 4 is 426k
faces), or to ``--faces`` faces (whole subdivisions while they stay within it, then its largest faces split in
four until it is reached: 1000000 is the service's upload limit), is rigged with the geometric fallbacks
(``rig_mesh``) and animated from the example's video (``animate``, 10 fps, 5 s), each mesh in a fresh interpreter.
Prints the rig's time, the animate stages' times (``report["timings"]``) and the peak RSS of the process during
each part (sampled every 0.2 s).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

EXAMPLE = ROOT / "examples" / "fish"


class _PeakRSS:
    """Peak resident set size (MB) of this process per named part, sampled every 0.2 s from /proc."""

    def __init__(self):
        self.part, self.peak = "load", {}
        threading.Thread(target=self._watch, daemon=True).start()

    @staticmethod
    def _rss_mb() -> float:
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("VmRSS")) / 1024.0

    def _watch(self) -> None:
        while True:
            self.peak[self.part] = max(self.peak.get(self.part, 0.0), self._rss_mb())
            time.sleep(0.2)


def _subdivided(V, F, kind: str, n: int):
    """(V, F) subdivided ``n`` times (``kind`` "level"), or towards ``n`` faces ("faces": whole levels while they
    stay within it, then the largest faces split in four)."""
    import numpy as np
    import trimesh

    if kind == "level":
        for _ in range(n):
            V, F = trimesh.remesh.subdivide(V, F)
        return V, F
    while 4 * len(F) <= n:
        V, F = trimesh.remesh.subdivide(V, F)
    if n > len(F):
        area = trimesh.triangles.area(V[F])
        V, F = trimesh.remesh.subdivide(V, F, face_index=np.argsort(-area)[: (n - len(F)) // 3])
    return V, F


def _measure(kind: str, n: int, camera: str) -> dict:
    import numpy as np
    import trimesh

    from services.animation.animate import animate
    from services.assets.mesh_io import load_mesh
    from services.pipeline.rigging import rig_mesh

    rss = _PeakRSS()
    mesh = load_mesh(EXAMPLE / "fish.glb")
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    V, F = _subdivided(V, F, kind, n)
    mesh = trimesh.Trimesh(V, F, process=False)
    rss.part = "rig"
    t0 = time.perf_counter()
    rig, _ = rig_mesh(mesh, "geometric", "geometric")
    rig_s = time.perf_counter() - t0

    def progress(p: float) -> None:  # animate's progress: camera to 5, evidence to 15, fit to 95, report
        rss.part = "video+camera" if p < 5 else "evidence" if p < 15 else "optimize" if p < 95 else "report"

    rss.part = "video+camera"
    _, report = animate(mesh, rig, EXAMPLE / "input.mp4", camera=camera, progress=progress)
    time.sleep(0.3)  # one more sample of the report part
    return {"level": n if kind == "level" else None, "vertices": len(V), "faces": len(F), "joints": rig.num_joints,
            "rig_s": rig_s, "animate_s": report["seconds"], "timings": report["timings"], "iou": report["iou_mean"],
            "peak_rss_mb": {k: round(v) for k, v in rss.peak.items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--levels", type=int, nargs="*", default=[0, 2, 4])
    ap.add_argument("--faces", type=int, nargs="*", default=[], help="also meshes of about these many faces")
    ap.add_argument("--camera", default="auto")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--one", nargs=2, help=argparse.SUPPRESS)  # "level"|"faces", N: one mesh, in this process
    args = ap.parse_args()
    if args.one is not None:
        print(json.dumps(_measure(args.one[0], int(args.one[1]), args.camera)))
        return
    rows = []
    for kind, n in [("level", n) for n in args.levels] + [("faces", n) for n in args.faces]:
        out = subprocess.run([sys.executable, __file__, "--one", kind, str(n), "--camera", args.camera],
                             capture_output=True, text=True, check=True).stdout
        rows.append(json.loads(out.strip().splitlines()[-1]))
        r = rows[-1]
        print(f"{kind} {n}: V={r['vertices']} F={r['faces']} J={r['joints']}  rig {r['rig_s']:.1f} s  "
              f"animate {r['animate_s']:.1f} s {r['timings']}  IoU {r['iou']:.3f}  peak RSS MB {r['peak_rss_mb']}",
              flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
