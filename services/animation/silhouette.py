"""A differentiable silhouette term on the CPU: two-way chamfer between projected surface samples and a mask.

* outside: every projected sample should fall inside the mask; its cost is the mask's signed distance at the
  sample where positive (bilinear, so the gradient points to the nearest foreground pixel).
* coverage: every foreground pixel along the mask's edge should have a projected sample near it; an uncovered
  pixel pulls its nearest sample (found on an occupancy image with OpenCV's labelled distance transform,
  O(pixels)) with a cost equal to their distance beyond ``radius`` pixels, the expected gap between neighbouring
  samples. Only the edge band counts: inside the mask, gaps between samples are noise, not evidence (counting
  all foreground pixels made the recovered joints twice as far off on synthetic clips).

Both are in pixels of the working resolution, averaged over samples and foreground pixels respectively. The
distances and foreground points come from the full-resolution masks, so a coarse working resolution does not
quantise the boundary to its pixels.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F


@dataclass
class MaskTarget:
    """Masks at one working resolution (width, height), kept sub-pixel accurate by deriving everything from the
    full-resolution masks: ``sdf`` (T, 1, H, W) float32 signed distance to the mask boundary in working pixels
    (positive outside), and ``fg`` list of T (M_t, 2) float32 centres of the full-resolution foreground pixels
    along the mask's edge, in working pixel coordinates (at most ``max_points`` per frame, a seeded subset);
    ``fg_pixels`` per frame the (x, y) int64 working pixels holding those points."""

    sdf: torch.Tensor
    fg: list[torch.Tensor]
    fg_pixels: list[tuple[np.ndarray, np.ndarray]]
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
        rng = np.random.default_rng(seed)
        H0, W0 = masks.shape[1:]
        sx, sy = width / W0, height / H0
        sdfs, fgs, pix = [], [], []
        for m in masks:
            u8 = m.astype(np.uint8)
            outside = cv2.distanceTransform(1 - u8, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
            inside = cv2.distanceTransform(u8, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
            sdf = np.where(m, 0.5 - inside, outside - 0.5)  # the boundary runs half a pixel from the centres
            sdfs.append(cv2.resize(sdf, (width, height), interpolation=cv2.INTER_AREA) * (0.5 * (sx + sy)))
            y, x = np.nonzero(m & (inside < band / (0.5 * (sx + sy))))
            if len(x) > max_points:
                keep = rng.choice(len(x), max_points, replace=False)
                x, y = x[keep], y[keep]
            pts = np.stack([(x + 0.5) * sx - 0.5, (y + 0.5) * sy - 0.5], 1)
            fgs.append(torch.as_tensor(pts, dtype=torch.float32))
            pix.append((np.clip(np.round(pts[:, 0]), 0, width - 1).astype(np.int64),
                        np.clip(np.round(pts[:, 1]), 0, height - 1).astype(np.int64)))
        return cls(torch.as_tensor(np.stack(sdfs)).unsqueeze(1), fgs, pix, int(width), int(height))


def outside_term(uv: torch.Tensor, target: MaskTarget) -> torch.Tensor:
    """uv (T, N, 2) pixels at the target's resolution -> () mean distance of samples outside the mask."""
    W, H = target.size
    grid = torch.stack([uv[..., 0] * (2.0 / (W - 1)) - 1.0, uv[..., 1] * (2.0 / (H - 1)) - 1.0], dim=-1)
    d = F.grid_sample(target.sdf, grid.unsqueeze(1), mode="bilinear", padding_mode="border", align_corners=True)
    # Beyond the image border the sampled distance is flat; add the distance to the image to keep a gradient.
    off = (uv[..., 0].clamp_max(0).neg() + (uv[..., 0] - (W - 1)).clamp_min(0)
           + uv[..., 1].clamp_max(0).neg() + (uv[..., 1] - (H - 1)).clamp_min(0))
    return (d[:, 0, 0].clamp_min(0) + off).mean()


@dataclass
class CoveragePairs:
    """Uncovered edge pixels and the sample each one pulls: ``frame`` (P,) long, ``pixel`` (P, 2) float32,
    ``sample`` (P,) long; ``count`` the number of edge pixels of all frames (the mean's denominator)."""

    frame: torch.Tensor
    pixel: torch.Tensor
    sample: torch.Tensor
    count: int


def coverage_pairs(uv: torch.Tensor, target: MaskTarget, radius: float) -> CoveragePairs:
    """Assign, without gradients, each edge pixel farther than about ``radius`` from every projected sample
    uv (T, N, 2) to its nearest sample. The assignment changes slowly, so callers may reuse it for a few steps."""
    W, H = target.size
    flat = uv.detach().round().long().numpy()
    frames, pixels, nearest = [], [], []
    for t, (fg, (fx, fy)) in enumerate(zip(target.fg, target.fg_pixels)):
        x, y = flat[t, :, 0], flat[t, :, 1]
        inside = np.nonzero((x >= 0) & (x < W) & (y >= 0) & (y < H))[0]
        if len(fg) == 0 or len(inside) == 0:
            continue
        occ = np.full((H, W), -1, dtype=np.int64)
        occ[y[inside], x[inside]] = inside
        free = (occ < 0).astype(np.uint8)
        dist, labels = cv2.distanceTransformWithLabels(free, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
        far = np.nonzero(dist[fy, fx] > radius - 1.0)[0]  # the labelled transform is approximate: a pixel of slack
        if len(far) == 0:
            continue
        zy, zx = np.nonzero(free == 0)
        lab = labels[fy[far], fx[far]] - 1
        frames.append(np.full(len(far), t))
        pixels.append(fg[torch.as_tensor(far)])
        nearest.append(occ[zy[lab], zx[lab]])
    count = max(sum(len(fg) for fg in target.fg), 1)
    if not frames:
        return CoveragePairs(torch.zeros(0, dtype=torch.long), torch.zeros(0, 2), torch.zeros(0, dtype=torch.long), count)
    return CoveragePairs(torch.as_tensor(np.concatenate(frames)), torch.cat(pixels),
                         torch.as_tensor(np.concatenate(nearest)), count)


def coverage_term(uv: torch.Tensor, pairs: CoveragePairs, radius: float) -> torch.Tensor:
    """uv (T, N, 2) pixels at the target's resolution -> () mean over the edge pixels of the distance to their
    assigned sample beyond ``radius`` pixels (0 for covered pixels)."""
    gap = (pairs.pixel - uv[pairs.frame, pairs.sample]).norm(dim=-1)
    return (gap - radius).clamp_min(0).sum() / pairs.count
