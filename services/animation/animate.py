"""Public entry point: animate a rigged mesh from a reference video.

``animate`` reads the video at the target rate, puts the mesh in the preset cameras' frame (bounding-box centre at
the origin, longest side 1), picks and refines the camera (``auto``) or takes a preset, gathers the video evidence
(masks, point tracks), fits the motion, and returns it as a :class:`Motion` in the mesh's own frame with a report.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from services.animation import raster
from services.animation.camera import Camera, from_preset
from services.animation.camera_fit import choose_preset, refine
from services.animation.deform import SurfacePoints, joint_transforms, max_influences, pose_mesh, skin
from services.animation.metrics import iou
from services.animation.observe import ObserveConfig, observe
from services.animation.optimize import Cancelled, Config, optimize
from services.animation.render import preset_of
from services.animation.video import VideoError, read_clip
from services.assets.cameras import PRESETS, camera_frame
from services.geometry.surface_samples import sample_faces_evenly
from services.rig.motion import Motion
from services.rig.rig import Rig

__all__ = ["AnimateConfig", "Cancelled", "animate"]


@dataclass(frozen=True)
class AnimateConfig:
    """``work_side``: long side of the frames the evidence is computed on; ``samples``: silhouette samples;
    ``influences``: skin weights kept per point (top-k); ``track_source_rate``: track points through every frame
    of the video, not only those kept at ``fps``; ``threads``: torch threads while fitting (the fit is many small
    tensor operations: on 2 busy cores, 2 threads made it 13x slower than 1)."""

    work_side: int = 512
    track_source_rate: bool = True
    threads: int = 1
    samples: int = 4800
    influences: int = 4
    observe: ObserveConfig = field(default_factory=ObserveConfig)
    optimize: Config = field(default_factory=Config)


def animate(mesh, rig: Rig, video_path, *, camera: str = "auto", fps: float = 10.0, max_seconds: float = 5.0,
            progress: Callable[[float], None] | None = None, should_cancel: Callable[[], bool] | None = None,
            config: AnimateConfig = AnimateConfig(),
            depth: Callable[..., np.ndarray] | None = None, initial: Motion | None = None) -> tuple[Motion, dict]:
    """Fit a motion of ``rig`` to the video.

    mesh: anything with ``vertices`` (V, 3) and ``faces`` (F, 3) (a trimesh.Trimesh); rig: a :class:`Rig` with
    (V, J) skin weights, in the mesh's frame. camera: ``auto`` or a preset name (front, back, left, right,
    front_left, front_right, back_left, back_right). The video (a file or a folder of frames) is resampled to
    ``fps`` for at most ``max_seconds``; its first frame must show the rest pose. ``progress`` receives 0..100;
    when ``should_cancel()`` returns True the call raises :class:`Cancelled` (checked at least once per
    optimiser iteration and per video frame). ``depth``: a monocular depth model, ``depth(frames (T, H, W, 3) uint8,
    on_frame=callback) -> (T, H', W')`` disparity up to a per-frame scale and shift (a
    :class:`services.animation.depth.DepthModel`), whose output adds the depth term to the fit. ``initial``: a
    motion of the rig in the mesh's frame, its time 0 at the video's first frame, that the fit also starts from
    (read at each kept frame's time, its last frame held; a fit to refine, or the truth in the benchmark). Returns
    (motion at ``fps`` in the mesh's frame, report).
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    try:
        return _animate(mesh, rig, video_path, camera, fps, max_seconds, progress, should_cancel, config, depth,
                        initial)
    finally:
        torch.set_num_threads(threads)


def _animate(mesh, rig: Rig, video_path, camera: str, fps: float, max_seconds: float, progress, should_cancel,
             config: AnimateConfig, depth, initial: Motion | None) -> tuple[Motion, dict]:
    t_start = time.perf_counter()
    timings: dict[str, float] = {}

    def tick(value: float) -> None:
        if should_cancel is not None and should_cancel():
            raise Cancelled("cancelled")
        if progress is not None:
            progress(float(min(max(value, 0.0), 100.0)))

    def lap(name: str, t0: float) -> float:
        now = time.perf_counter()
        timings[name] = round(now - t0, 3)
        return now

    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if rig.weights is None:
        raise ValueError("the rig has no skin weights")
    rig.validate(len(vertices))
    if camera != "auto" and camera not in PRESETS:
        raise ValueError(f"unknown camera {camera!r}; use 'auto' or one of {sorted(PRESETS)}")
    if initial is not None and initial.rotations.shape[1] != rig.num_joints:
        raise ValueError(f"the initial motion has {initial.rotations.shape[1]} joints; the rig has {rig.num_joints}")

    t0 = time.perf_counter()
    tick(0.0)
    clip = read_clip(video_path, fps=fps, max_seconds=max_seconds, max_side=config.work_side,
                     keep_source=config.track_source_rate)
    if clip.num_frames < 2:
        raise VideoError("the video must have at least two frames at the requested rate")
    frames = clip.frames
    H, W = frames.shape[1:3]
    frame_shift = camera_frame(vertices)
    V = frame_shift.apply(vertices).astype(np.float32)
    joints = frame_shift.apply(rig.joints).astype(np.float32)
    weights = rig.weights.astype(np.float32)
    t0 = lap("read_video", t0)
    tick(3.0)

    camera_report: dict = {"mode": camera}
    if camera == "auto":
        name, scores, mask0 = choose_preset(frames[0], V, faces, config.observe.mask_method,
                                            on_step=lambda: tick(3.0))
        cam, refined = refine(from_preset(name, W, H), V, faces, mask0, on_step=lambda: tick(4.0))
        camera_report.update(preset=name, preset_iou=scores, refine=refined)
    else:
        cam = from_preset(camera, W, H)
        camera_report.update(preset=camera)
    look = preset_of(cam)
    camera_report.update(position=list(look.position), target=list(look.target), up=list(look.up),
                         fov_deg=float(np.degrees(cam.fov)))
    t0 = lap("camera", t0)
    tick(5.0)

    k = min(config.influences, max_influences(weights))
    obs, track_points, evidence = observe(frames, V, faces, weights, joints, cam, config.observe, k,
                                          tick=lambda f: tick(5.0 + 10.0 * f), source=clip.source_frames,
                                          source_index=clip.source_index,
                                          with_flow=config.optimize.weights.flow > 0,
                                          with_metric=any(s.aperture for s in config.optimize.stages))
    t0 = lap("evidence", t0)
    if depth is not None:
        obs.depth = np.asarray(depth(frames, on_frame=lambda t: tick(15.0)), dtype=np.float32)
        t0 = lap("depth", t0)

    rng = np.random.default_rng(config.optimize.seed)
    # farthest-point order, not uniform samples. 9-clip bench, seeds 0 / 1 / 2 on one machine: joint error 1.83 /
    # 2.24 / 1.90 to 1.92 / 1.90 / 2.02 % (mean 1.99 to 1.95), IoU 0.965 / 0.961 / 0.964 to 0.967 in each. The fish no
    # longer depend on the seed (Tuna 0.82-1.63 to 0.63-0.70, Shark 1.37-1.72 to 0.77-0.79); the Horse (1.72-2.00 to
    # 2.02-2.33) and the Character (3.60-5.26 to 4.51-5.76) are worse
    face, bary = sample_faces_evenly(V, faces, config.samples, rng)
    samples = SurfacePoints.on_faces(V, faces, weights, face, bary, k)
    starts = []
    if initial is not None:
        at = np.round(clip.source_index / clip.source_fps * initial.fps).astype(int).clip(max=initial.num_frames - 1)
        starts.append((initial.rotations[at], initial.root_translation[at] * frame_shift.scale))
    quats, root, fit = optimize(joints, rig.parents.tolist(), samples, track_points, obs, config.optimize,
                                initial=starts, progress=lambda p: tick(15.0 + 0.8 * p), should_cancel=should_cancel)
    t0 = lap("optimize", t0)

    motion = Motion(quats, root / frame_shift.scale, clip.fps, "video")
    posed, _ = pose_mesh(V, weights, joints, rig.parents, quats, root)
    sil = np.stack([raster.silhouette(_pixels(cam, X), faces, W, H) for X in posed])
    per_frame_iou = iou(sil, obs.masks)
    track_err = _track_error(cam, track_points, joints, rig.parents.tolist(), quats, root, obs)
    lap("report", t0)
    tick(100.0)
    report = {
        "frames": clip.num_frames, "fps": clip.fps, "source_fps": clip.source_fps,
        "source_size": list(clip.source_size), "work_size": [W, H],
        "camera": camera_report, "evidence": evidence,
        "iou": per_frame_iou.round(4).tolist(), "iou_mean": float(per_frame_iou.mean()),
        "track_error_px": [None if np.isnan(e) else round(float(e), 3) for e in track_err],
        "track_error_mean_px": float(np.nanmean(track_err)) if np.isfinite(track_err).any() else None,
        "optimizer": {k_: v for k_, v in fit.items() if k_ != "curves"}, "loss_curves": fit["curves"],
        "timings": timings, "seconds": round(time.perf_counter() - t_start, 3),
    }
    return motion, report


def _pixels(cam: Camera, X: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return cam.project(torch.as_tensor(X))[0].numpy()


def _track_error(cam: Camera, points: SurfacePoints, joints: np.ndarray, parents: list[int], quats: np.ndarray,
                 root: np.ndarray, obs) -> np.ndarray:
    """(T,) mean distance in work pixels between the fitted projections of the tracked points and their valid
    tracks (NaN for frames without a valid track)."""
    with torch.no_grad():
        R, t, _ = joint_transforms(torch.as_tensor(joints), parents, torch.as_tensor(quats), torch.as_tensor(root))
        uv = cam.project(skin(points, R, t))[0].numpy()
    d = np.linalg.norm(uv - obs.tracks, axis=-1)
    n = obs.valid.sum(axis=1)
    return np.where(n > 0, (d * obs.valid).sum(axis=1) / np.maximum(n, 1), np.nan)
