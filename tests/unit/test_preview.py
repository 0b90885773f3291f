"""Preset cameras and offscreen previews: the matrices agree with each other and with what pyrender draws, and the
presets reproduce Puppeteer's own renders (fish from ``front``; the deer video was generated from ``front_left``)."""
from __future__ import annotations

import io
import math

import numpy as np
import pytest
from PIL import Image

from services.assets.cameras import FOV, PRESETS, Camera, camera_frame, preset
from services.assets.mesh_io import load_mesh
from services.assets.preview import render_first_frames, render_rig_preview, to_png
from tests.helpers_gltf import FIXTURES, fish

FISH_MESH, FISH_RIG = fish()
NAMES = ["front", "back", "left", "right", "front_left", "front_right", "back_left", "back_right"]


def silhouette(image: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels that are not (near) white."""
    return ~np.all(image > 242, axis=-1)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


def reference(path, size: int = 256) -> np.ndarray:
    return np.asarray(Image.open(path).convert("RGB").resize((size, size), Image.BILINEAR))


def test_presets_are_the_papers_eight():
    assert sorted(PRESETS) == sorted(NAMES)
    assert FOV == pytest.approx(math.radians(39.6), abs=1e-3)
    for cam in PRESETS.values():
        assert np.linalg.norm(cam.position) == pytest.approx(2.0)
        assert cam.position[1] == 0
        pose = cam.pose()
        np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(cam.view_matrix() @ pose, np.eye(4), atol=1e-12)
        np.testing.assert_allclose(cam.view_matrix() @ [0, 0, 0, 1], [0, 0, -2, 1], atol=1e-12)  # looks at origin
        assert pose[1, 1] == pytest.approx(1.0)  # upright
    assert preset("front").position == (0.0, 0.0, 2.0)
    assert preset("front_left").position[0] < 0 < preset("front_left").position[2]
    with pytest.raises(KeyError, match="presets are"):
        preset("top")


@pytest.mark.parametrize("size", [(256, 256), (320, 200)])
def test_projection_matrix_matches_project(size):
    width, height = size
    cam = preset("front_right")
    pts = np.random.default_rng(0).uniform(-0.5, 0.5, size=(50, 3))
    px, depth = cam.project(pts, width, height)
    clip = np.concatenate([pts, np.ones((50, 1))], 1) @ (cam.projection_matrix(width, height) @ cam.view_matrix()).T
    ndc = clip[:, :3] / clip[:, 3:]
    np.testing.assert_allclose(px[:, 0], (ndc[:, 0] + 1) / 2 * width, atol=1e-9)
    np.testing.assert_allclose(px[:, 1], (1 - ndc[:, 1]) / 2 * height, atol=1e-9)
    assert (np.abs(ndc[:, 2]) < 1).all() and (depth > 1).all()
    cam_pts = pts @ cam.view_matrix()[:3, :3].T + cam.view_matrix()[:3, 3]
    uvw = np.stack([cam_pts[:, 0], -cam_pts[:, 1], -cam_pts[:, 2]], 1) @ cam.intrinsics(width, height).T
    np.testing.assert_allclose(uvw[:, :2] / uvw[:, 2:], px, atol=1e-9)
    # the field of view spans the larger side
    edge = np.array([[math.tan(FOV / 2) * 2.0, 0.0, 0.0]])
    assert Camera("probe", (0.0, 0.0, 2.0)).project(edge, width, height)[0][0, 0] == pytest.approx(width)


@pytest.fixture(scope="module")
def fish_frames() -> dict[str, np.ndarray]:
    return render_first_frames(FISH_MESH, size=(256, 256))


def test_first_frames_all_presets(fish_frames):
    assert sorted(fish_frames) == sorted(NAMES)
    for img in fish_frames.values():
        assert img.shape == (256, 256, 3) and img.dtype == np.uint8
        assert (img[0, 0] == 255).all()  # white background
        assert 0.05 < silhouette(img).mean() < 0.5
    assert iou(silhouette(fish_frames["left"]), silhouette(fish_frames["right"])) < 0.9


def test_front_matches_puppeteers_fish_render(fish_frames):
    ours = silhouette(fish_frames["front"])
    theirs = silhouette(reference(FIXTURES / "fish" / "render_front.png"))
    assert iou(ours, theirs) > 0.93
    # the texture is there: the body is blue-grey, not a flat shade
    body = fish_frames["front"][ours]
    assert body[:, 2].mean() > body[:, 0].mean() + 20 and body.std(0).mean() > 15


def test_front_left_matches_the_deer_video():
    mesh = load_mesh(FIXTURES / "deer" / "mesh.obj")
    frames = render_first_frames(mesh, size=(256, 256), cameras=["front_left", "front_right"])
    video = silhouette(reference(FIXTURES / "deer" / "video_frame0.png"))
    left, right = iou(silhouette(frames["front_left"]), video), iou(silhouette(frames["front_right"]), video)
    assert left > 0.88 and left > right + 0.2


@pytest.mark.parametrize("size", [(256, 256), (320, 200)])
def test_projected_vertices_cover_the_rendered_silhouette(size):
    width, height = size
    cam = Camera("probe", (1.8, 1.0, 2.1))
    img = render_first_frames(FISH_MESH, size=size, cameras=[cam])["probe"]
    px, _ = cam.project(camera_frame(FISH_MESH.vertices).apply(FISH_MESH.vertices), width, height)
    ys, xs = np.nonzero(silhouette(img))
    drawn = np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])
    projected = np.array([*px.min(0), *px.max(0)])
    assert np.abs(drawn - projected).max() <= 1.5


def test_rig_preview_draws_bones_over_the_mesh():
    size = (256, 256)
    plain = render_first_frames(FISH_MESH, size=size, cameras=["front"])["front"]
    img = render_rig_preview(FISH_MESH, FISH_RIG, size=size)["front"]
    assert img.shape == plain.shape
    px, _ = preset("front").project(camera_frame(FISH_MESH.vertices).apply(FISH_RIG.joints), *size)
    x, y = np.round(px[0] - 0.5).astype(int)
    r, g, b = img[y, x].astype(int)
    assert r > 120 and r > g + 60 and r > b + 60  # the root is drawn in red, x-rayed through the mesh if hidden
    changed = np.abs(img.astype(int) - plain).max(-1) > 30
    assert 0.002 < changed.mean() < 0.2
    both = render_rig_preview(FISH_MESH, FISH_RIG, size=size, cameras=["left", "right"])
    assert sorted(both) == ["left", "right"]


def test_to_png_round_trip(fish_frames):
    data = to_png(fish_frames["back"])
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    np.testing.assert_array_equal(np.asarray(Image.open(io.BytesIO(data))), fish_frames["back"])


def test_camera_frame():
    frame = camera_frame(np.array([[0.0, 0.0, 0.0], [2.0, 1.0, 4.0]]))
    np.testing.assert_allclose(frame.center, [1.0, 0.5, 2.0])
    assert frame.scale == 0.25


def _colour_counts(image: np.ndarray) -> dict[str, int]:
    r, g, b = image.reshape(-1, 3).astype(int).T
    return {"red": int(((r > g + 80) & (r > b + 80)).sum()), "blue": int(((b > r + 80) & (b > g + 80)).sum()),
            "green": int(((g > r + 80) & (g > b + 80)).sum()), "yellow": int(((r > b + 80) & (g > b + 80)).sum())}


def test_every_material_of_a_multi_material_mesh_is_drawn():
    """The four quads of the multi-material GLB (red and blue factors, a green texture, yellow vertex colours) show
    all four colours in the first-frame render and in an animation frame (one pyrender primitive per material)."""
    from services.animation.camera import Camera as ViewCamera
    from services.animation.render import render_frames
    from services.assets.gltf_reader import read_mesh
    from services.assets.preview import pyrender_mesh
    from tests.helpers_gltf import multi_material_glb

    mesh = read_mesh(multi_material_glb())
    assert len(pyrender_mesh(mesh).primitives) == 4
    front = render_first_frames(mesh, size=(256, 128), cameras=["front"])["front"]
    assert min(_colour_counts(front).values()) > 500
    camera = ViewCamera(np.diag([1.0, -1.0, -1.0]), np.array([-2.75, 0.5, 8.0]), math.radians(50), 256, 128)
    frames, silhouettes = render_frames(mesh, mesh.vertices[None], camera)
    assert min(_colour_counts(frames[0]).values()) > 500 and silhouettes[0].mean() > 0.1
