"""A differentiable silhouette term on the CPU: two-way chamfer between projected surface samples and a mask.

* outside: every projected sample should fall inside the mask; the cost is the area the samples cover outside it
  (each sample standing for its share of the projected surface, ramping in over half a pixel of the mask's
  signed distance) plus a little of their distance outside, which pulls far-off parts in.
* coverage: every foreground pixel along the mask's edge should have a projected sample near it; an uncovered
  pixel pulls its nearest sample (k-d tree) with a cost equal to their distance beyond ``radius`` pixels, the
  expected gap between neighbouring samples. Only the edge band counts: inside the mask, gaps between samples
  are noise, not evidence (counting all foreground pixels made the recovered joints twice as far off on
  synthetic clips).

Both are per unit of mask perimeter, in pixels of the working resolution: an offset of d pixels along the
whole edge costs about d either way (a plain mean distance over the samples made the outside term several times
weaker, and the fit grew past the mask). The distances and foreground points come from the full-resolution masks,
so a coarse working resolution does not quantise the boundary to its pixels. A frame with an empty mask adds
nothing.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial import cKDTree


@dataclass
class MaskTarget:
    """Masks at one working resolution (width, height), kept sub-pixel accurate by deriving everything from the
    full-resolution masks: ``sdf`` (T, 1, H, W) float32 signed distance to the mask boundary in working pixels
    (positive outside), and ``fg`` list of T (M_t, 2) float32 centres of the full-resolution foreground pixels
    along the mask's edge, in working pixel coordinates (at most ``max_points`` per frame, a seeded subset);
    ``area`` (T,) and ``edge_length`` (T,) the masks' areas and perimeters in working pixels."""

    sdf: torch.Tensor
    fg: list[torch.Tensor]
    area: torch.Tensor
    edge_length: torch.Tensor
    width: int
    height: int

    @property
    def size(self) -> tuple[int, int]:
        return self.width, self.height

    @classmethod
    def from_masks(cls, masks: np.ndarray, width: int, height: int, band: float = 1.0, max_points: int = 4000,
                   seed: int = 0) -> "MaskTarget":
        """masks (T, H0, W0) bool at full resolution; ``fg`` keeps the pixels within ``band`` working pixels of
        the mask's edge."""
        return cls.at_sizes(masks, [(width, height, max_points)], band, seed)[0]

    @classmethod
    def at_sizes(cls, masks: np.ndarray, sizes: list[tuple[int, int, int]], band: float = 1.0, seed: int = 0
                 ) -> list["MaskTarget"]:
        """masks (T, H0, W0) bool -> one target per (width, height, max_points) of ``sizes``, each as
        :meth:`from_masks` makes it; a frame's distance transforms, the costliest step, run once for all."""
        rngs = [np.random.default_rng(seed) for _ in sizes]
        H0, W0 = masks.shape[1:]
        # (sx, sy, s): the working pixels per full-resolution pixel along x, along y, and their mean
        scales = [(width / W0, height / H0, 0.5 * (width / W0 + height / H0)) for width, height, _ in sizes]
        sdfs, fgs, area, edge = ([[] for _ in sizes] for _ in range(4))
        for m in masks:
            u8 = m.astype(np.uint8)
            outside = cv2.distanceTransform(1 - u8, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
            inside = cv2.distanceTransform(u8, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
            sdf = np.where(m, 0.5 - inside, outside - 0.5)  # the boundary runs half a pixel from the centres
            pixels = float(m.sum())
            if pixels == 0:
                sdf = np.zeros_like(sdf)
            for k, ((width, height, max_points), (sx, sy, s), rng) in enumerate(zip(sizes, scales, rngs)):
                sdfs[k].append(cv2.resize(sdf, (width, height), interpolation=cv2.INTER_AREA) * s)
                y, x = np.nonzero(m & (inside < band / s))
                area[k].append(pixels * sx * sy)
                edge[k].append(max(len(x) * sx * sy / band, 1.0))
                if len(x) > max_points:
                    keep = rng.choice(len(x), max_points, replace=False)
                    x, y = x[keep], y[keep]
                pts = np.stack([(x + 0.5) * sx - 0.5, (y + 0.5) * sy - 0.5], 1)
                fgs[k].append(torch.as_tensor(pts, dtype=torch.float32))
        return [cls(torch.as_tensor(np.stack(sdfs[k])).unsqueeze(1), fgs[k], torch.tensor(area[k]),
                    torch.tensor(edge[k]), int(width), int(height)) for k, (width, height, _) in enumerate(sizes)]


def sample_at(maps: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """maps (T, C, H, W), uv (T, N, 2) pixels of the maps -> (T, C, N) bilinear values (border clamped)."""
    H, W = maps.shape[-2:]
    grid = torch.stack([uv[..., 0] * (2.0 / (W - 1)) - 1.0, uv[..., 1] * (2.0 / (H - 1)) - 1.0], dim=-1)
    return F.grid_sample(maps, grid.unsqueeze(1), mode="bilinear", padding_mode="border", align_corners=True)[:, :, 0]


def signed_distance(uv: torch.Tensor, sdf: torch.Tensor) -> torch.Tensor:
    """uv (T, N, 2) pixels, sdf (T, 1, H, W) -> (T, N) the signed distance at the points (bilinear; beyond the
    image border the distance to the image is added, to keep a gradient)."""
    H, W = sdf.shape[-2:]
    off = (uv[..., 0].clamp_max(0).neg() + (uv[..., 0] - (W - 1)).clamp_min(0)
           + uv[..., 1].clamp_max(0).neg() + (uv[..., 1] - (H - 1)).clamp_min(0))
    return sample_at(sdf, uv)[:, 0] + off


def sample_density(uv: torch.Tensor, target: MaskTarget, frame: int = 0) -> float:
    """Projected samples per square working pixel, from the samples uv (N, 2) inside the mask of ``frame``."""
    inside = (signed_distance(uv[None], target.sdf[frame:frame + 1]) < 0).sum()
    return max(float(inside), 1.0) / max(float(target.area[frame]), 1.0)


def outside_term(uv: torch.Tensor, target: MaskTarget, density: float, tau: float = 0.5,
                 far: float = 0.1, *, per_frame: bool = False) -> torch.Tensor:
    """uv (T, N, 2) pixels at the target's resolution -> () mean over frames of the area the samples cover
    outside the mask per unit of mask perimeter, in pixels, like the coverage term; ``per_frame``: the (T,)
    values it is the mean of.

    Each sample stands for 1 / ``density`` square pixels and counts fully once ``tau`` pixels outside (a linear
    ramp before, for the gradient), plus ``far`` times its distance outside so that far-off parts are pulled in.
    Measured per perimeter, an outward offset of d pixels along the whole edge costs about d: the same as the
    inward offset the coverage term measures.
    """
    d = signed_distance(uv, target.sdf).clamp_min(0)
    per_sample = (d / tau).clamp_max(1.0) + far * d
    frames = per_sample.sum(dim=1) / (density * target.edge_length)
    return frames if per_frame else frames.mean()


@dataclass
class CoveragePairs:
    """Uncovered edge pixels and the sample each one pulls: ``frame`` (P,) long, ``pixel`` (P, 2) float32,
    ``sample`` (P,) long; ``count`` the number of edge pixels of all frames (the mean's denominator)."""

    frame: torch.Tensor
    pixel: torch.Tensor
    sample: torch.Tensor
    count: int


def coverage_pairs(uv: torch.Tensor, target: MaskTarget, radius: float) -> CoveragePairs:
    """Assign, without gradients, each edge pixel farther than ``radius`` from every projected sample
    uv (T, N, 2) to its nearest sample (k-d tree per frame). The assignment changes slowly, so callers may reuse
    it for a few steps."""
    pts = uv.detach().numpy()
    frames, pixels, nearest = [], [], []
    for t, fg in enumerate(target.fg):
        if len(fg) == 0:
            continue
        # an unbalanced tree builds in half the time and answers the same nearest-neighbour queries
        tree = cKDTree(pts[t], balanced_tree=False, compact_nodes=False)
        gap, idx = tree.query(fg.numpy())
        far = np.nonzero(gap > radius)[0]
        frames.append(np.full(len(far), t))
        pixels.append(fg[torch.as_tensor(far)])
        nearest.append(idx[far])
    count = max(sum(len(fg) for fg in target.fg), 1)
    if not frames:
        none = torch.zeros(0, dtype=torch.long)
        return CoveragePairs(none, torch.zeros(0, 2), none, count)
    return CoveragePairs(torch.as_tensor(np.concatenate(frames)), torch.cat(pixels),
                         torch.as_tensor(np.concatenate(nearest)), count)


def coverage_term(uv: torch.Tensor, pairs: CoveragePairs, radius: float, *, per_frame: bool = False) -> torch.Tensor:
    """uv (T, N, 2) pixels at the target's resolution -> () mean over the edge pixels of the distance to their
    assigned sample beyond ``radius`` pixels (0 for covered pixels); ``per_frame``: (T,) each frame's share
    times T, whose mean is that value."""
    gap = ((pairs.pixel - uv[pairs.frame, pairs.sample]).norm(dim=-1) - radius).clamp_min(0)
    if not per_frame:
        return gap.sum() / pairs.count
    return uv.new_zeros(uv.shape[0]).index_add(0, pairs.frame, gap) * (uv.shape[0] / pairs.count)
