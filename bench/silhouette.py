"""Benchmark of the silhouette coverage assignment (services.animation.silhouette.coverage_pairs), the animation
fit's largest cost beside the backward pass (on the timing clip, under cProfile, 24 s of 98 s in 199 calls,
against 20 s for the backward passes, before the tree settings).

    .venv/bin/python bench/silhouette.py [--repeats 20] [--frames 50]

At each of the default schedule's stages (mask side, samples, mask-edge pixels kept), the masks are a 2:1 ellipse
that moves across the frames and the samples are spread over it with a pixel of noise, as the fit's projected
surface would be. Prints the median milliseconds per call over ``--repeats`` (one thread: the k-d trees use one)
and the uncovered edge pixels found, which any change of the tree must leave as they are.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.animation.optimize import Config  # noqa: E402
from services.animation.silhouette import MaskTarget, coverage_pairs  # noqa: E402

FULL = 512  # the video masks' side


def _case(side: int, samples: int, edge_points: int, frames: int, rng: np.random.Generator
          ) -> tuple[MaskTarget, torch.Tensor]:
    """Masks (frames, FULL, FULL) -> the target at ``side``, and samples uv (frames, samples, 2) over them."""
    yy, xx = np.mgrid[:FULL, :FULL]
    centres = np.linspace(0.35, 0.65, frames) * FULL
    masks = np.stack([((xx - c) / (0.25 * FULL)) ** 2 + ((yy - FULL / 2) / (0.125 * FULL)) ** 2 <= 1
                      for c in centres])
    target = MaskTarget.from_masks(masks, side, side, max_points=edge_points)
    r = np.sqrt(rng.uniform(0, 1, (frames, samples)))
    a = rng.uniform(0, 2 * np.pi, (frames, samples))
    s = side / FULL
    uv = np.stack([centres[:, None] * s + 0.25 * side * r * np.cos(a), side / 2 + 0.125 * side * r * np.sin(a)], -1)
    uv += rng.normal(0, 1.0, uv.shape)
    return target, torch.as_tensor(uv, dtype=torch.float32)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--frames", type=int, default=50)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    config = Config()
    for stage in config.stages:
        target, uv = _case(stage.mask_side, stage.samples, config.edge_points_at(stage.mask_side), args.frames, rng)
        radius = 0.75 / np.sqrt(stage.samples / float(target.area.mean()))
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            pairs = coverage_pairs(uv, target, radius)
            times.append(time.perf_counter() - t0)
        print(f"mask {stage.mask_side:3d} px  samples {stage.samples:4d}  {1e3 * statistics.median(times):6.1f} ms/call"
              f"  uncovered {len(pairs.frame)} of {pairs.count}", flush=True)


if __name__ == "__main__":
    main()
