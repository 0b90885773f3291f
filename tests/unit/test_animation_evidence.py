"""Video evidence: reading and resampling, masks on white and cluttered backgrounds, LK tracks."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from services.animation import masks, tracks
from services.animation.flow import dense_flow
from services.animation.synthetic import noise_background
from services.animation.video import VideoError, read_clip, write_video


def _disc_clip(T=12, size=128, background=None):
    """A textured disc moving right 2 px per frame; returns (frames, true masks)."""
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (size, size, 3)).astype(np.float32), (0, 0), 2).astype(np.uint8)
    yy, xx = np.mgrid[:size, :size]
    frames, truth = [], []
    for t in range(T):
        cx = 40 + 2 * t
        m = (xx - cx) ** 2 + (yy - 64) ** 2 < 22 ** 2
        f = np.full((size, size, 3), 255, np.uint8) if background is None else background.copy()
        f[m] = np.roll(texture, 2 * t, axis=1)[m]
        frames.append(f)
        truth.append(m)
    return np.stack(frames), np.stack(truth)


def test_video_round_trip_and_resampling(tmp_path):
    frames = np.zeros((30, 48, 64, 3), np.uint8)
    frames[:, :, :, 0] = np.arange(30)[:, None, None] * 8  # the red level encodes the frame index
    write_video(tmp_path / "v.mp4", frames, 30)
    clip = read_clip(tmp_path / "v.mp4", fps=10, max_seconds=0.75, keep_source=True)
    assert clip.source_index.tolist() == [0, 3, 6, 9, 12, 15, 18, 21]
    assert clip.source_frames.shape[0] == 22
    assert np.abs(clip.frames[:, :, :, 0].mean(axis=(1, 2)) - clip.source_index * 8).max() < 4  # neighbours: 8 apart
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(5):
        cv2.imwrite(str(folder / f"f{i:03d}.png"), frames[i])
    assert read_clip(folder, fps=10, max_side=32).frames.shape == (5, 24, 32, 3)
    with pytest.raises(VideoError):
        read_clip(tmp_path / "missing.mp4")


def test_masks_on_white_and_cluttered_backgrounds():
    frames, truth = _disc_clip()
    assert masks.choose_method(frames) == "white"
    white, method = masks.foreground_masks(frames, truth[0])
    assert method == "white" and (white == truth).mean() > 0.999
    frames, truth = _disc_clip(background=noise_background(128, 128))
    assert masks.choose_method(frames) == "static"
    seed = truth[0]
    back = dense_flow(frames, backward=True)
    for method in ("auto", "grabcut"):  # auto picks static for a still border
        got, used = masks.foreground_masks(frames, seed, method=method, backward_flow=back)
        assert used == ("static" if method == "auto" else "grabcut")
        iou = (got & truth).sum(axis=(1, 2)) / (got | truth).sum(axis=(1, 2))
        assert iou.min() > 0.93


def test_white_parts_of_the_object_stay_foreground_but_real_gaps_stay_background():
    """Under the white rule a white eye reads as background; an enclosed hole that small is filled, while a gap
    the background shows through (a ring's large hole) and the outside stay background."""
    frame = np.full((1, 128, 128, 3), 255, np.uint8)
    yy, xx = np.mgrid[:128, :128]
    body = (xx - 40) ** 2 + (yy - 64) ** 2 < 24 ** 2
    eye = (xx - 40) ** 2 + (yy - 64) ** 2 < 4 ** 2
    ring_hole = (xx - 100) ** 2 + (yy - 64) ** 2 < 10 ** 2
    ring = ((xx - 100) ** 2 + (yy - 64) ** 2 < 16 ** 2) & ~ring_hole
    frame[0][body | ring] = (200, 120, 40)
    frame[0][eye] = 255  # white material
    got, method = masks.foreground_masks(frame, body | ring)
    assert method == "white"
    assert got[0][eye].all() and got[0][body].all()
    assert not got[0][ring_hole].any() and got[0][ring].all()
    assert not got[0][~(body | ring | ring_hole)].any()


def test_lk_tracks_follow_the_disc_and_stop_at_its_edge():
    frames, truth = _disc_clip()
    start = np.array([[40.0, 64.0], [30.0, 64.0], [58.0, 64.0]], np.float32)  # centre, inside, 4 px from the edge
    trk, valid = tracks.track(frames, start, list(truth), inset=6.0)
    assert valid[:, 0].all() and valid[:, 1].all()
    np.testing.assert_allclose(trk[-1, :2, 0], start[:2, 0] + 2 * (len(frames) - 1), atol=0.3)
    assert not valid[0, 2]  # starts closer than the inset to the mask's edge


def test_tracks_go_on_over_a_small_hole_in_the_mask():
    """A hole GrabCut cuts into the object (its own colours read as background) is no edge: a track on it goes on
    and follows the disc, while a track that starts 4 px from the outline is still not taken."""
    frames, truth = _disc_clip()
    holed = truth.copy()
    yy, xx = np.mgrid[:128, :128]
    for t, m in enumerate(holed):
        m[(xx - 40 - 2 * t) ** 2 + (yy - 64) ** 2 < 4 ** 2] = False  # a hole at the disc's centre, moving with it
    start = np.array([[40.0, 64.0], [58.0, 64.0]], np.float32)  # on the hole; 4 px from the outline
    trk, valid = tracks.track(frames, start, list(holed), inset=6.0)
    assert valid[:, 0].all() and not valid[0, 1]
    np.testing.assert_allclose(trk[-1, 0, 0], 40.0 + 2 * (len(frames) - 1), atol=0.3)


def test_a_track_on_an_edge_counts_along_the_edge_at_the_floor():
    """The aperture metric: on a straight edge a residual along the edge, which LK cannot see, is scaled by the
    floor and one across it kept; at a corner both directions count nearly in full, and where the image has no
    gradient, or with floor 1, the metric is the identity."""
    frame = np.full((64, 64, 3), 40, np.uint8)
    frame[:, 32:] = 200  # a vertical edge
    frame[40:, 32:] = 40  # ending in a corner at (32, 40)
    points = np.array([[[32.0, 12.0], [32.0, 40.0], [8.0, 8.0]]], np.float32)  # on the edge, the corner, flat
    M = tracks.aperture_metric(frame[None], points, floor=0.3)[0]
    across, along = np.array([1.0, 0.0]), np.array([0.0, 1.0])
    assert np.linalg.norm(M[0] @ across) == pytest.approx(1.0, abs=1e-3)
    assert np.linalg.norm(M[0] @ along) == pytest.approx(0.3, abs=1e-3)
    assert min(np.linalg.norm(M[1] @ across), np.linalg.norm(M[1] @ along)) > 0.5
    np.testing.assert_allclose(M[2], np.eye(2), atol=1e-6)
    np.testing.assert_allclose(tracks.aperture_metric(frame[None], points, floor=1.0)[0], np.eye(2)[None].repeat(3, 0),
                               atol=1e-5)
