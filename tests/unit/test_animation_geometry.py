"""Posing, projection and ray casting of services/animation against independent references."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from services.animation import synthetic
from services.animation.camera import from_preset, look_at
from services.animation.deform import SurfacePoints, joint_transforms, max_influences, pose_mesh, skin
from services.animation.metrics import depth_error_pct, joint_error_pct
from services.animation.render import preset_of
from services.animation.visibility import cast, joint_anchors, point_visible, visible_vertices
from services.assets.cameras import PRESETS
from services.geometry.surface_samples import sample_faces
from services.rig.kinematics import pose_vertices


@pytest.fixture(scope="module")
def tube():
    return synthetic.tube(bones=3, rings=16, segments=10)


def _f64(a) -> torch.Tensor:
    return torch.as_tensor(a, dtype=torch.float64)


def test_topk_skinning_equals_dense_lbs(tube):
    V, F, rig = tube
    rng = np.random.default_rng(0)
    q = Rotation.from_rotvec(rng.normal(0, 0.4, (5 * rig.num_joints, 3))).as_quat().reshape(5, rig.num_joints, 4)
    tr = rng.normal(0, 0.1, (5, 3))
    ref, ref_j = pose_vertices(*map(_f64, (V, rig.weights, rig.joints)), rig.parents.tolist(), _f64(q), _f64(tr))
    assert max_influences(rig.weights) <= 4
    for chunk in (1 << 21, 2 * len(V)):  # all at once, and in blocks of vertices (the last block a short one)
        ours, ours_j = pose_mesh(V, rig.weights, rig.joints, rig.parents, q, tr, chunk=chunk)
        np.testing.assert_allclose(ours, ref.numpy(), atol=1e-5)
        np.testing.assert_allclose(ours_j, ref_j.numpy(), atol=1e-5)


def test_skinning_gradients_equal_dense_lbs():
    """The fit's gradients flow through the sparse product: against LBS with every joint's weight, dense."""
    rng = np.random.default_rng(0)
    T, J, N, K = 3, 7, 40, 3
    w = rng.random((N, J)) * (rng.random((N, J)) < 0.4)
    w[np.arange(N), rng.integers(0, J, N)] += 0.5  # every point follows a joint; at most K do per point here
    w = np.where(np.argsort(np.argsort(-w, axis=1), axis=1) < K, w, 0.0)
    w /= w.sum(axis=1, keepdims=True)
    pts = SurfacePoints.at_vertices(rng.normal(size=(N, 3)), w, np.arange(N), k=K)
    R = torch.as_tensor(rng.normal(size=(T, J, 3, 3)), dtype=torch.float32).requires_grad_(True)
    t = torch.as_tensor(rng.normal(size=(T, J, 3)), dtype=torch.float32).requires_grad_(True)
    probe = torch.as_tensor(rng.normal(size=(T, N, 3)), dtype=torch.float32)
    (skin(pts, R, t) * probe).sum().backward()
    ours = R.grad.clone(), t.grad.clone()
    R.grad = t.grad = None
    w32 = torch.as_tensor(w, dtype=torch.float32)
    dense = torch.einsum("nj,tjab,nb->tna", w32, R, pts.rest) + torch.einsum("nj,tja->tna", w32, t)
    (dense * probe).sum().backward()
    np.testing.assert_allclose(skin(pts, R, t).detach().numpy(), dense.detach().numpy(), atol=1e-5)
    np.testing.assert_allclose(ours[0].numpy(), R.grad.numpy(), atol=1e-5)
    np.testing.assert_allclose(ours[1].numpy(), t.grad.numpy(), atol=1e-5)


def test_barycentric_points_follow_their_face(tube):
    V, F, rig = tube
    face, bary = sample_faces(V, F, 50, np.random.default_rng(1))
    assert np.allclose(bary.sum(axis=1), 1) and (bary >= 0).all()
    pts = SurfacePoints.on_faces(V, F, rig.weights, face, bary)
    corner = SurfacePoints.on_faces(V, F, rig.weights, face, np.eye(3)[np.zeros(50, int)])
    np.testing.assert_allclose(corner.rest.numpy(), V[F[face, 0]], atol=1e-6)
    q = np.tile(np.array([0, 0, 0, 1.0]), (1, rig.num_joints, 1))
    R, t, _ = joint_transforms(torch.as_tensor(rig.joints), rig.parents.tolist(),
                               torch.as_tensor(q, dtype=torch.float32), torch.zeros(1, 3))
    np.testing.assert_allclose(skin(pts, R, t)[0].numpy(), pts.rest.numpy(), atol=1e-6)  # rest pose is identity


def test_presets_match_the_assets_cameras():
    p = np.random.default_rng(0).normal(0, 0.3, (20, 3))
    for name, ref in PRESETS.items():
        cam = from_preset(name, 640, 480)
        uv, z = cam.project(torch.as_tensor(p))
        px, depth = ref.project(p, 640, 480)
        np.testing.assert_allclose(uv.numpy() + 0.5, px, atol=1e-6)  # ours: pixel centres at integers
        np.testing.assert_allclose(z.numpy(), depth, atol=1e-9)
        back = from_preset(preset_of(cam), 640, 480)
        np.testing.assert_allclose(back.rotation, cam.rotation, atol=1e-9)
        np.testing.assert_allclose(back.translation, cam.translation, atol=1e-9)


def test_ray_casting_finds_the_visible_cap_of_a_sphere():
    m = trimesh.creation.icosphere(4)
    V, F = np.asarray(m.vertices), np.asarray(m.faces)
    cam = look_at((0, 0, 3), fov=0.69, width=256, height=256)
    vis = visible_vertices(cam, V, F)
    expected = V[:, 2] > 1 / 3  # tangent cone from distance 3 to a unit sphere
    clear = np.abs(V[:, 2] - 1 / 3) > 0.05  # away from the horizon, where facets decide
    assert (vis == expected)[clear].all() and (vis == expected).mean() > 0.97
    hits = joint_anchors(cam, np.array([[0.0, 0.0, 0.0], [0.02, 0.01, 0.0], [0.0, 0.0, 2.5]]), V, F)
    assert hits.count.tolist() == [1, 1, 0]  # inside: behind one surface (the first ray meets a vertex), outside: none
    assert hits.s[0] == pytest.approx(2 / 3, abs=2e-3)  # first hit near (0, 0, 1)


def test_ray_casting_is_the_same_for_any_grid_and_chunk():
    # two spheres, the near one hiding part of the far one, and a sheet that reaches behind the camera (its faces
    # pair with every ray); grid 1 pairs every ray with every face, which is brute force
    near, far = trimesh.creation.icosphere(2, radius=0.4), trimesh.creation.icosphere(2)
    sheet = trimesh.Trimesh([[1.2, -2, -1], [1.2, 2, -1], [1.2, 0, 5]], [[0, 1, 2]])
    m = trimesh.util.concatenate([near.apply_translation((0.3, 0.2, 1.2)), far, sheet])
    V, F = np.asarray(m.vertices), np.asarray(m.faces)
    cam = look_at((0, 0, 3), fov=0.69, width=256, height=256)
    targets = np.vstack([V, np.random.default_rng(0).uniform(-1.5, 1.5, (200, 3))])
    ref = cast(cam, targets, V, F, grid=1)
    assert (ref.count > 0).mean() > 0.3 and (ref.count == 0).mean() > 0.1
    for grid, chunk in ((None, 1 << 20), (7, 50), (300, 1), (64, 10_000)):
        hits = cast(cam, targets, V, F, grid=grid, chunk=chunk)
        np.testing.assert_array_equal(hits.count, ref.count)
        np.testing.assert_array_equal(hits.face, ref.face)
        np.testing.assert_allclose(hits.bary, ref.bary, atol=1e-12)
        np.testing.assert_allclose(hits.s, ref.s, atol=1e-12)
    assert cast(cam, np.zeros((0, 3)), V, F).face.shape == (0,)  # no ray: nothing to test, no error


def test_splatted_zbuffer_hides_the_far_side():
    m = trimesh.creation.icosphere(4)
    V = np.asarray(m.vertices, dtype=np.float32)
    cam = look_at((0, 0, 3), fov=0.69, width=128, height=128)
    uv, z = cam.project(torch.as_tensor(V))
    # vertices 2 px apart; a cell of 1.5 spacings and 10 % of the size in depth slack, as the optimiser uses
    seen = point_visible(uv[None], z[None], uv[None], z[None], cell=3.0, tol=0.2)[0].numpy()
    clear = np.abs(V[:, 2] - 1 / 3) > 0.2
    assert (seen == (V[:, 2] > 1 / 3))[clear].all()


def test_depth_error_is_the_part_of_the_joint_error_along_the_viewing_axis():
    cam = from_preset("front_left", 64, 64)
    gt = np.zeros((2, 3, 3))
    toward = gt + cam.rotation[2] * 0.3   # every joint 0.3 along the viewing axis
    sideways = gt + cam.rotation[0] * 0.3  # and 0.3 across the image
    assert depth_error_pct(toward, gt, 3.0, cam.rotation) == pytest.approx(10.0)
    assert depth_error_pct(sideways, gt, 3.0, cam.rotation) == pytest.approx(0.0, abs=1e-9)
    assert joint_error_pct(sideways, gt, 3.0) == pytest.approx(10.0)
