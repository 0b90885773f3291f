"""End to end: recover a known motion from a rendered video (the synthetic protocol), cancel, pick the camera."""
from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np
import pytest
import torch
import trimesh

from services.animation import raster, synthetic
from services.animation.animate import AnimateConfig, Cancelled, animate
from services.animation.camera import from_preset
from services.animation.camera_fit import choose_preset, refine, silhouette_iou
from services.animation.optimize import Config, Stage, Weights
from services.animation.protocol import Case, evaluate_folder, render_case, run_case, tube_case
from services.animation.api import animate as service_animate
from services.animation.video import read_clip, write_video
from services.rig.motion import Motion

SMALL = AnimateConfig(work_side=256, samples=1600, optimize=Config(stages=(Stage(64, 800, 60, 3e-2),
                                                                           Stage(128, 1600, 40, 1e-2))))


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.mark.parametrize("background, flow", [("white", 0.0), ("noise", 0.0), ("white", 0.1)])
def test_recovers_a_known_motion(background, flow):
    """A 3-bone tube bending in and out of the image plane, 2 s at 30 fps, recovered at 10 fps from 256 px."""
    config = replace(SMALL, optimize=replace(SMALL.optimize, weights=Weights(flow=flow)))
    r = run_case(tube_case(seconds=2.0, background=background), size=256, config=config)
    assert r["frames"] == 20 and r["mask_method"] == ("white" if background == "white" else "static")
    assert r["joint_error_pct"] < 3.5  # measured 0.6 (white) and 0.9 (noise) % of the bbox diagonal
    assert r["iou"] > 0.94 and r["iou_min"] > 0.9  # measured 0.978 / 0.961 means
    assert r["jitter_ratio"] < 3.0


def test_turned_starts_recover_a_turn_out_of_the_image_plane():
    """The tube swinging 80 degrees towards and away from a front camera: from the rest pose alone the fit keeps it
    in the image plane; the first stage's turned starts find the turn."""
    V, F, rig = synthetic.tube()
    motion = synthetic.wave_motion(rig, 60, 30.0, bend=0.3, out_of_plane=0.1, root_turn=1.4)
    case = Case("turn", trimesh.Trimesh(V, F, process=False), rig, motion, "front", "white", "raster")
    errors = {}
    for starts in (((),), Config().starts):
        config = replace(SMALL, optimize=replace(SMALL.optimize, starts=starts))
        errors[len(starts)] = run_case(case, size=256, config=config)["joint_error_pct"]
    assert errors[1] > 8.0  # measured 13.2 % of the bbox diagonal from the rest pose alone (IoU 0.91)
    assert errors[3] < 3.0  # and 0.45 % with the turned starts


def test_a_bone_bent_towards_the_camera_is_found_on_that_side():
    """The tube's bones bending out of the image plane of a front camera, the root still: from the rest pose the
    fit bends one of them away from the camera, which shows the same silhouette; trying each bone on its other
    side after the first stage finds the side the video shows."""
    V, F, rig = synthetic.tube()
    motion = synthetic.wave_motion(rig, 60, 30.0, bend=0.1, out_of_plane=0.6, root_turn=0.0, root_shift=0.0, seed=2)
    case = Case("bend", trimesh.Trimesh(V, F, process=False), rig, motion, "front", "white", "raster")
    errors = {}
    for flips in (0, Config().flips):
        config = replace(SMALL, optimize=replace(SMALL.optimize, flips=flips))
        errors[flips] = run_case(case, size=256, config=config)["joint_error_pct"]
    assert errors[0] > 5.0  # measured 8.8 % of the bbox diagonal without the turns
    assert errors[Config().flips] < 3.0  # and 1.0 % with them


def test_a_fit_given_the_true_motion_as_a_start_keeps_it(tmp_path):
    """The same turn with the rest pose as the only turned start: given the truth among its starts (what the
    benchmark's --true-start does), the fit picks it and stays near it; a motion of the wrong shape is refused."""
    V, F, rig = synthetic.tube()
    motion = synthetic.wave_motion(rig, 60, 30.0, bend=0.3, out_of_plane=0.1, root_turn=1.4)
    case = Case("turn", trimesh.Trimesh(V, F, process=False), rig, motion, "front", "white", "raster")
    config = replace(SMALL, optimize=replace(SMALL.optimize, starts=((),)))
    r = run_case(case, size=256, config=config, true_start=True)
    assert r["fit_start"] != 0  # the true motion (start 1) or a stitch from it, not the rest pose's fit
    assert r["joint_error_pct"] < 6.0  # measured 0.5 %, against 13.2 % from the rest pose alone
    write_video(tmp_path / "clip.mp4", render_case(case, 256), motion.fps)
    wrong = Motion(motion.rotations[:, :2], motion.root_translation, motion.fps)
    with pytest.raises(ValueError, match="the initial motion has 2 joints"):
        animate(case.mesh, case.rig, tmp_path / "clip.mp4", camera="front", config=config, initial=wrong)


def test_a_stage_whose_lr_blows_up_still_fits_after_its_resets():
    """At 30x the first stage's lr the steps blow the loss up and the best-state reset fires; each reset lowers the
    lr, so the stage still fits the tube (kept at one lr, the stage ended far off). With Charbonnier tracks: under
    the Cauchy penalty the loss does not blow up at this lr (2.1 %), so no reset fires."""
    config = AnimateConfig(work_side=256, samples=800, optimize=Config(
        stages=(Stage(64, 800, 100, 1.0),), starts=((),), stitch=0, track_scale=None))
    r = run_case(tube_case(seconds=1.0), size=256, config=config)
    assert r["iou"] > 0.8  # measured 0.93; 0.58 with reset_lr_decay=1
    assert r["joint_error_pct"] < 6.0  # measured 1.7 %; 10.4 % with reset_lr_decay=1


def test_progress_and_cancellation(tmp_path):
    case = tube_case(seconds=1.0)
    write_video(tmp_path / "clip.mp4", render_case(case, 256), case.motion.fps)
    seen = []
    motion, report = animate(case.mesh, case.rig, tmp_path / "clip.mp4", camera="front", progress=seen.append,
                             config=SMALL)
    assert motion.num_frames == 10 and motion.fps == 10
    assert seen[0] == 0.0 and seen[-1] == 100.0 and all(b >= a for a, b in zip(seen, seen[1:]))
    assert len(report["iou"]) == 10 and report["timings"]["optimize"] > 0
    calls = []

    def cancel_after_20_checks():
        calls.append(time.perf_counter())
        return len(calls) > 20

    t0 = time.perf_counter()
    with pytest.raises(Cancelled):
        animate(case.mesh, case.rig, tmp_path / "clip.mp4", camera="front", should_cancel=cancel_after_20_checks,
                config=SMALL)
    assert time.perf_counter() - calls[-1] < 1.0  # stops right at the check that said so
    assert max(b - a for a, b in zip(calls, calls[1:])) < 1.0  # and checks at least once a second
    assert time.perf_counter() - t0 < 30


def test_two_frame_clip(tmp_path):
    """The shortest clip animate accepts: one frame to fit, which has no acceleration term."""
    case = tube_case(seconds=0.2)
    write_video(tmp_path / "clip.mp4", render_case(case, 256), case.motion.fps)
    motion, report = animate(case.mesh, case.rig, tmp_path / "clip.mp4", camera="front", config=SMALL)
    assert motion.num_frames == 2 and np.isfinite(motion.rotations).all()
    assert all(np.isfinite(v) for v in report["loss_curves"]["total"])


def test_auto_camera_picks_and_refines_the_view():
    case = tube_case(seconds=0.2)
    V = case.mesh.vertices.astype(np.float32)  # the tube is already centred with longest side 1
    F = np.asarray(case.mesh.faces)
    true = from_preset("back", 256, 256)
    true = replace(true, translation=true.translation + np.array([0.02, -0.01, 0.15]))  # nearer, off-centre
    with torch.no_grad():
        uv = true.project(torch.as_tensor(V))[0].numpy()
    mask = raster.silhouette(uv, F, 256, 256)
    frame = np.where(mask[..., None], 90, 255).astype(np.uint8).repeat(3, axis=2)
    name, scores, got = choose_preset(frame, V, F)
    assert name == "back" and scores["back"] > scores["front"]  # the taper tells the mirror views apart
    start = silhouette_iou(from_preset(name, 256, 256), V, F, got)
    cam, info = refine(from_preset(name, 256, 256), V, F, got)
    assert start < 0.9 and info["iou_after"] > 0.97
    assert math.isclose(silhouette_iou(cam, V, F, got), info["iou_after"], abs_tol=0.02)


def test_eval_folder_schema(tmp_path, shared_dir):
    """``puppeteer3d eval animation``'s engine on a folder: one animated GLB measured, one unanimated skipped."""
    rigged = shared_dir / "data" / "rigged" / "quaternius" / "platformer_game_pack"
    for name in ("Bouncer.glb", "Character_HumanoidRig.glb"):
        (tmp_path / name).write_bytes((rigged / name).read_bytes())
    config = AnimateConfig(work_side=128, samples=800, optimize=Config(stages=(Stage(64, 800, 40, 3e-2),)))
    out = evaluate_folder(tmp_path, seconds=1.0, size=128, config=config)
    assert out["summary"]["count"] == 1 and len(out["assets"]) == 2
    assert set(out["summary"]) == {"iou", "joint_error_pct", "jitter_ratio", "seconds_per_clip", "count"}
    measured, skipped = out["assets"]
    assert "no animation" in skipped["skipped"]
    assert measured["joint_error_pct"] < 3.0 and measured["iou"] > 0.9  # measured 0.7 % and 0.98 at 128 px


def test_service_entry_returns_a_playable_preview(tmp_path):
    case = tube_case(seconds=1.0)
    write_video(tmp_path / "clip.mp4", render_case(case, 256), case.motion.fps)
    seen = []
    motion, report, preview = service_animate(case.mesh, case.rig, tmp_path / "clip.mp4", camera="front",
                                              progress=seen.append, workdir=tmp_path, config=SMALL)
    (tmp_path / "preview.mp4").write_bytes(preview)
    clip = read_clip(tmp_path / "preview.mp4", fps=10)
    assert clip.num_frames == motion.num_frames == 10
    assert clip.frames.shape[1:3] == (256, 512)  # the video and our render side by side
    assert seen[-1] == 100.0 and all(b >= a for a, b in zip(seen, seen[1:]))
    assert report["preview"]["frames"] == 10
