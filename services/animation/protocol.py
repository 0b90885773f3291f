"""The synthetic protocol: render a known motion of a rigged mesh to a video, recover the motion from the rest mesh,
the rig and that video with :func:`services.animation.animate.animate`, and measure the recovery.

Figures: mean joint position error in percent of the rest mesh's bounding-box diagonal, mean silhouette IoU of the
recovered against the true motion (both drawn by :mod:`.raster` at the working size), jitter (mean joint
acceleration over the truth's, both plus 0.1 % of the diagonal per frame^2) and wall time. The video starts at the
rest pose, as a generated video starts from the rendered first frame: the clip is eased in from rest over ``ease``
seconds, and played forward then backward when it is shorter than the length asked for. Videos are rendered at
``video_fps`` (30, like generated videos) and recovered at ``fps`` (10); the truth is compared at the recovered
frames' times.
"""
from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import trimesh

from services.animation import raster, synthetic
from services.animation.animate import AnimateConfig, animate
from services.animation.camera import from_preset
from services.animation.deform import joint_transforms, pose_mesh
from services.animation.metrics import depth_error_pct, iou, jitter_ratio, joint_error_pct
from services.animation.video import write_video
from services.assets.cameras import camera_frame
from services.assets.gltf_reader import read_skinned, skinning_to_motion
from services.rig.motion import Motion
from services.rig.rig import Rig


@dataclass
class Case:
    """A mesh and rig in their own frame, the true motion at the video's rate (frame 0 at rest), the camera
    preset and background (``white`` or ``noise``), the renderer for the video (``pyrender`` textured, or
    ``raster`` checker) and the rate ``fps`` to recover the motion at."""

    name: str
    mesh: trimesh.Trimesh
    rig: Rig
    motion: Motion
    camera: str = "front"
    background: str = "white"
    renderer: str = "pyrender"
    fps: float = 10.0


def ease_from_rest(motion: Motion, frames: int) -> Motion:
    """Blend from the rest pose into ``motion`` over its first ``frames`` frames (smoothstep, normalised lerp of
    quaternions on the identity's hemisphere); frame 0 becomes the rest pose exactly."""
    T = motion.num_frames
    s = np.clip(np.arange(T) / max(frames, 1), 0.0, 1.0)
    s = (s * s * (3 - 2 * s))[:, None, None]
    q = motion.rotations * np.where(motion.rotations[..., 3:] < 0, -1.0, 1.0)
    ident = np.zeros_like(q)
    ident[..., 3] = 1.0
    q = (1 - s) * ident + s * q
    return Motion(q / np.linalg.norm(q, axis=-1, keepdims=True), motion.root_translation * s[:, :, 0],
                  motion.fps, motion.name)


def ping_pong(motion: Motion, frames: int) -> Motion:
    """``motion`` played forward then backward until it has ``frames`` frames (or cut to ``frames``)."""
    T = motion.num_frames
    cycle = np.r_[np.arange(T), np.arange(T - 2, 0, -1)] if T > 2 else np.arange(T)
    idx = np.resize(cycle, frames)
    return Motion(motion.rotations[idx], motion.root_translation[idx], motion.fps, motion.name)


def case_from_glb(path, *, camera: str = "front", background: str = "white", seconds: float = 5.0,
                  video_fps: float = 30.0, fps: float = 10.0, ease: float = 0.5, clip: int = 0) -> Case:
    """The asset's clip number ``clip``, ping-ponged to ``seconds`` and eased in from rest."""
    asset = read_skinned(path, fps=video_fps)
    if not asset.clips:
        raise ValueError(f"{path} has no animation")
    c = asset.clips[clip]
    motion = skinning_to_motion(c.skinning, asset.rig, video_fps, c.name)
    motion = ease_from_rest(ping_pong(motion, round(seconds * video_fps)), round(ease * video_fps))
    return Case(f"{Path(path).stem}:{c.name}", asset.mesh, asset.rig, motion, camera, background, fps=fps)


def tube_case(*, camera: str = "front", background: str = "white", seconds: float = 3.0, video_fps: float = 30.0,
              fps: float = 10.0, bones: int = 3, rings: int = 48, segments: int = 24) -> Case:
    """The procedural tube of :func:`services.animation.synthetic.tube` with its wave motion, drawn by the raster
    renderer (no OpenGL needed)."""
    V, F, rig = synthetic.tube(bones, rings, segments)
    motion = synthetic.wave_motion(rig, round(seconds * video_fps), video_fps)
    return Case("tube", trimesh.Trimesh(V, F, process=False), rig, motion, camera, background, "raster", fps)


def render_case(case: Case, size: int = 512) -> np.ndarray:
    """(T, size, size, 3) uint8 RGB frames of the case's true motion."""
    V, posed, cam, faces = _posed(case, case.motion, case.motion.num_frames, size)
    if case.renderer == "raster":
        colors = synthetic.checker_colors(V, faces)
        frames, sils = synthetic.render_posed(posed, faces, cam, colors)
    else:
        from services.animation.render import render_frames  # needs an OpenGL context (EGL)

        normalised = case.mesh.copy()
        normalised.vertices = V
        frames, sils = render_frames(normalised, posed, cam)
    if case.background == "noise":
        bg = synthetic.noise_background(size, size)
        frames = np.where(sils[..., None], frames, bg[None])
    return frames


def true_disparity(case: Case, size: int = 512) -> np.ndarray:
    """(T, size, size) float32 1 / camera depth of the case's true motion, 0 off the object: what a perfect
    monocular depth model would see (faces drawn flat at their mean depth)."""
    _, posed, cam, faces = _posed(case, case.motion, case.motion.num_frames, size)
    out = np.zeros((len(posed), size, size), np.float32)
    for i, X in enumerate(posed):
        with torch.no_grad():
            uv, z = (a.numpy() for a in cam.project(torch.as_tensor(X)))
        ids = raster.face_ids(uv, z, faces, size, size)
        hit = ids >= 0
        out[i][hit] = 1.0 / z[faces].mean(axis=1)[ids[hit]]
    return out


def run_case(case: Case, *, size: int = 512, config: AnimateConfig = AnimateConfig(), workdir=None,
             oracle_depth: bool = False, true_start: bool = False) -> dict:
    """Render, write an MP4, recover and measure. Returns the figures and the animate report's summary.
    ``oracle_depth``: give the fit the true disparity as its depth model's output (an upper bound for the depth
    term). ``true_start``: the fit also starts from the true motion (what is left of the error is the
    objective's, not the search's)."""
    frames = render_case(case, size)
    depth = None
    if oracle_depth:
        truth_maps = true_disparity(case, size)
        step = case.motion.fps / case.fps

        def depth(clip_frames, on_frame=None):  # the recovered frames are the video's frames at round(i * step)
            idx = np.minimum(np.round(np.arange(len(clip_frames)) * step).astype(int), len(truth_maps) - 1)
            return truth_maps[idx]
    with tempfile.TemporaryDirectory(dir=workdir) as tmp:
        video = Path(tmp) / "clip.mp4"
        write_video(video, frames, case.motion.fps)
        t0 = time.perf_counter()
        motion, report = animate(case.mesh, case.rig, video, camera=case.camera, fps=case.fps,
                                 max_seconds=case.motion.num_frames / case.motion.fps, config=config, depth=depth,
                                 initial=case.motion if true_start else None)
        seconds = time.perf_counter() - t0
    at = np.round(motion.times * case.motion.fps).astype(int)
    at = at[at < case.motion.num_frames]
    truth = Motion(case.motion.rotations[at], case.motion.root_translation[at], case.fps)
    T = len(at)
    gt = _joints(case.rig, truth, T)
    rec = _joints(case.rig, motion, T)
    bounds = np.asarray(case.mesh.bounds)
    diagonal = float(np.linalg.norm(bounds[1] - bounds[0]))
    sil_gt = _silhouettes(case, truth, T, size)
    sil_rec = _silhouettes(case, motion, T, size)
    per_frame = iou(sil_rec, sil_gt)
    return {
        "case": case.name, "camera": case.camera, "background": case.background, "frames": T,
        "vertices": len(case.mesh.vertices), "joints": case.rig.num_joints,
        "joint_error_pct": joint_error_pct(rec, gt, diagonal),
        "depth_error_pct": depth_error_pct(rec, gt, diagonal, from_preset(case.camera, size, size).rotation),
        "iou": float(per_frame.mean()),
        "iou_min": float(per_frame.min()), "jitter_ratio": jitter_ratio(rec, gt, 1e-3 * diagonal), "seconds": seconds,
        "iou_video_masks": report["iou_mean"], "track_error_px": report["track_error_mean_px"],
        "mask_method": report["evidence"]["mask_method"], "timings": report["timings"],
        "fit_loss": report["optimizer"]["stages"][-1]["best_loss"],
        "fit_start": report["optimizer"]["stages"][0]["start"],
        "loss_curves": report["loss_curves"],
    }


def evaluate_folder(folder, *, cameras=("front_right", "left", "front_left", "right"), background: str = "white",
                    seconds: float = 5.0, size: int = 512, config: AnimateConfig = AnimateConfig(),
                    on_asset=None) -> dict:
    """The protocol on every animated skinned GLB under ``folder`` (sorted paths; the i-th asset is seen by
    ``cameras[i % len(cameras)]``). Files without a skin or an animation are listed as skipped.

    Returns {"summary": {"iou", "joint_error_pct", "jitter_ratio", "seconds_per_clip", "count"}, "assets": [...]}
    (the schema of ``puppeteer3d eval animation``); ``on_asset(result)`` is called after each asset.
    """
    assets = []
    for i, path in enumerate(sorted(Path(folder).rglob("*.glb"))):
        try:
            case = case_from_glb(path, camera=cameras[i % len(cameras)], background=background, seconds=seconds)
        except ValueError as e:  # AssetError included: unreadable, unskinned or unanimated
            assets.append({"path": str(path), "skipped": str(e)})
            continue
        result = {"path": str(path), **run_case(case, size=size, config=config)}
        assets.append(result)
        if on_asset is not None:
            on_asset(result)
    done = [a for a in assets if "skipped" not in a]
    summary = {name: float(np.mean([a[key] for a in done])) if done else None
               for name, key in (("iou", "iou"), ("joint_error_pct", "joint_error_pct"),
                                 ("jitter_ratio", "jitter_ratio"), ("seconds_per_clip", "seconds"))}
    return {"summary": {**summary, "count": len(done)}, "assets": assets}


def _joints(rig: Rig, motion: Motion, T: int) -> np.ndarray:
    with torch.no_grad():
        _, _, j = joint_transforms(torch.as_tensor(rig.joints, dtype=torch.float64), rig.parents.tolist(),
                                   torch.as_tensor(motion.rotations[:T], dtype=torch.float64),
                                   torch.as_tensor(motion.root_translation[:T], dtype=torch.float64))
    return j.numpy()


def _posed(case: Case, motion: Motion, T: int, size: int):
    """(rest vertices (V, 3) and posed ones (T, V, 3) in the camera's world frame, the case's camera at ``size``,
    faces (F, 3))."""
    shift = camera_frame(case.mesh.vertices)
    V = shift.apply(case.mesh.vertices).astype(np.float32)
    posed, _ = pose_mesh(V, case.rig.weights, shift.apply(case.rig.joints), case.rig.parents,
                         motion.rotations[:T], motion.root_translation[:T] * shift.scale)
    return V, posed, from_preset(case.camera, size, size), np.asarray(case.mesh.faces)


def _silhouettes(case: Case, motion: Motion, T: int, size: int) -> np.ndarray:
    _, posed, cam, faces = _posed(case, motion, T, size)
    out = []
    for X in posed:
        with torch.no_grad():
            uv = cam.project(torch.as_tensor(X))[0].numpy()
        out.append(raster.silhouette(uv, faces, size, size))
    return np.stack(out)
