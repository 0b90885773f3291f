"""Video evidence for the optimiser: foreground masks, 2-D tracks of visible vertices and of joint anchors, and
dense optical flow between consecutive frames.

The tracked points are chosen on the rest pose seen by the camera in the first frame: vertices that nothing
hides (ray casting), spread over the image one per grid cell where the image has texture to track, plus for each
joint the first surface point on the camera ray through it (what a tracker started at the joint's projection
follows; the paper tracks the joint's projection itself).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np
import torch

from services.animation import flow as flow_mod
from services.animation import raster, tracks, visibility
from services.animation.camera import Camera
from services.animation.deform import SurfacePoints
from services.animation.masks import choose_method, foreground_masks
from services.animation.optimize import Observations


@dataclass(frozen=True)
class ObserveConfig:
    mask_method: str = "auto"
    max_vertex_tracks: int = 600
    joint_track_weight: float = 0.5  # the paper weighs joint tracks 1.5 against vertex tracks 3.0
    min_texture: float = 1e-3        # Shi-Tomasi score below which a vertex is not tracked
    fb_threshold: float = 1.0        # pixels at 512 on the long side
    inset: float = 3.0               # pixels at 512: tracks stop this close to the mask's outline
    aperture_floor: float = 0.3      # least weight of a track along an edge (tracks.aperture_metric; 1: none)
    flow_side: int = 256             # long side of the dense forward flow for the flow term
    seed: int = 0


def observe(frames: np.ndarray, vertices: np.ndarray, faces: np.ndarray, weights: np.ndarray, joints: np.ndarray,
            camera: Camera, config: ObserveConfig = ObserveConfig(), k: int = 4,
            tick: Callable[[float], None] | None = None, source: np.ndarray | None = None,
            source_index: np.ndarray | None = None, with_flow: bool = False, with_metric: bool = False
            ) -> tuple[Observations, SurfacePoints, dict]:
    """frames (T, H, W, 3) uint8 RGB at the camera's resolution; mesh and rig in the camera's world frame;
    ``tick(fraction done)`` is called after every frame of each per-frame step. With ``source`` (S, H, W, 3), the
    video at its own rate, and ``source_index`` (T,) the source frame of each frame, points are tracked through
    every source frame (smaller steps for LK) and sampled at the frames. ``with_flow``: also compute the dense
    forward flow (at ``config.flow_side``) for the optimiser's flow term; ``with_metric``: also measure each track
    entry's aperture metric (:func:`tracks.aperture_metric`) for the optimiser's stages that use it.

    Returns (observations, the tracked surface points, info with the mask method and track counts).
    """
    T, H, W = frames.shape[:3]
    rng = np.random.default_rng(config.seed)
    with torch.no_grad():
        uv, depth = camera.project(torch.as_tensor(vertices, dtype=torch.float32))
    uv, depth = uv.numpy(), depth.numpy()
    seed = raster.silhouette(uv, faces, W, H)

    method = choose_method(frames) if config.mask_method == "auto" else config.mask_method
    share = 0.0 if method == "white" else 0.6  # of the per-frame work, for the progress ticks

    def at(lo: float, hi: float, n: int):  # tick from lo to hi over n per-frame callbacks
        return None if tick is None else lambda t: tick(lo + (hi - lo) * (t + 1) / n)

    back = flow_mod.dense_flow(frames, backward=True, on_frame=at(0, 0.2 * share, T - 1)) if share else None
    masks, method = foreground_masks(frames, seed, method=method, backward_flow=back,
                                     on_frame=at(0.2 * share, share, T))

    px = max(W, H) / 512.0
    vis = visibility.visible_vertices(camera, vertices, faces)
    cand = np.nonzero(vis & (depth > 0))[0]
    cand = cand[(tracks.trackability(frames[0], uv[cand]) >= config.min_texture)
                & (tracks.value_at(tracks.inner_distance(masks[0]), uv[cand]) >= config.inset * px)]
    chosen = _spread(uv[cand], cand, config.max_vertex_tracks, (W, H), rng)
    vert_pts = SurfacePoints.at_vertices(vertices, weights, chosen, k)

    hits = visibility.joint_anchors(camera, joints, vertices, faces)
    anchored = np.nonzero(hits.face >= 0)[0]
    joint_pts = SurfacePoints.on_faces(vertices, faces, weights, hits.face[anchored], hits.bary[anchored], k)

    points = SurfacePoints(torch.cat([vert_pts.rest, joint_pts.rest]), torch.cat([vert_pts.joint, joint_pts.joint]),
                           torch.cat([vert_pts.weight, joint_pts.weight]))
    with torch.no_grad():
        start, _ = camera.project(points.rest)
    video, video_masks = frames, list(masks)
    if source is not None:
        video = source
        if method == "white":
            video_masks = list(foreground_masks(source, seed, method="white")[0])
        else:
            video_masks = [None] * len(source)
            for i, s in enumerate(source_index):
                video_masks[s] = masks[i]
    S = len(video)
    trk, valid = tracks.track(video, start.numpy(), video_masks, fb_threshold=config.fb_threshold * px,
                              inset=config.inset * px, on_frame=at(share, 1.0, S - 1))
    if source is not None:
        trk, valid = trk[source_index], valid[source_index]
    tw = np.concatenate([np.ones(len(chosen)), np.full(len(anchored), config.joint_track_weight)]).astype(np.float32)
    flow = None
    if with_flow:
        scale = config.flow_side / max(W, H)
        size = (max(1, round(W * scale)), max(1, round(H * scale)))
        small = np.stack([cv2.resize(f, size, interpolation=cv2.INTER_AREA) for f in frames])
        flow = flow_mod.dense_flow(small, on_frame=at(1.0, 1.0, T - 1))
    metric = tracks.aperture_metric(frames, trk, floor=config.aperture_floor) if with_metric else None
    obs = Observations(camera, trk, valid, tw, masks, flow, frames=frames, track_metric=metric)
    info = {"mask_method": method, "vertex_tracks": int(len(chosen)), "joint_tracks": int(len(anchored)),
            "tracks_alive_at_end": float(valid[-1].mean()) if len(valid[-1]) else 0.0}
    return obs, points, info


def _spread(uv: np.ndarray, index: np.ndarray, n: int, size: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """Up to n of ``index`` with image points uv (M, 2), at most one per cell of a grid sized for n cells."""
    if len(index) <= n:
        return index
    W, H = size
    cell = max(1.0, float(np.sqrt(W * H / n)))
    key = (uv[:, 1] // cell).astype(np.int64) * (int(W // cell) + 1) + (uv[:, 0] // cell).astype(np.int64)
    order = rng.permutation(len(index))
    _, first = np.unique(key[order], return_index=True)
    pick = order[first]
    if len(pick) > n:
        pick = rng.choice(pick, n, replace=False)
    return index[np.sort(pick)]
