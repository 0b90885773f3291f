"""The paper's frames: exact ranges, inverses for points and rigs, composition, seeded surface sampling."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from services.assets.errors import AssetError
from services.assets.normalize import ScaleShift, pc_bbox_frame, sample_surface, unit_cube
from services.rig.rig import Rig

POINTS = np.random.default_rng(0).normal(size=(500, 3)) * [3.0, 1.0, 0.5] + [10.0, -2.0, 7.0]


def test_unit_cube_range_and_inverse():
    tf = unit_cube(POINTS)
    out = tf.apply(POINTS)
    assert np.isclose(np.abs(out).max(), 0.9995)
    np.testing.assert_allclose((out.min(axis=0) + out.max(axis=0)) / 2, 0.0, atol=1e-12)  # bbox-centred
    np.testing.assert_allclose(tf.invert(out), POINTS, atol=1e-12)


def test_pc_bbox_frame_range_and_inverse():
    tf = pc_bbox_frame(POINTS)
    out = tf.apply(POINTS)
    extent = POINTS.max(axis=0) - POINTS.min(axis=0)
    assert np.isclose(np.ptp(out, axis=0).max(), extent.max() / (extent.max() + 1e-5))
    assert out.min() >= -0.5 and out.max() <= 0.5
    np.testing.assert_allclose(tf.invert(out), POINTS, atol=1e-12)


def test_chained_frames_compose_and_invert():
    cube = unit_cube(POINTS)
    pc = pc_bbox_frame(cube.apply(POINTS[:100]))  # the skinning prep: pc frame of points already in the cube
    both = cube.then(pc)
    np.testing.assert_allclose(both.apply(POINTS), pc.apply(cube.apply(POINTS)), atol=1e-12)
    np.testing.assert_allclose(both.invert(both.apply(POINTS)), POINTS, atol=1e-12)


def test_rig_joints_follow_and_come_back():
    rig = Rig(POINTS[:3], [-1, 0, 1], ["a", "b", "c"], np.full((4, 3), 1 / 3))
    tf = unit_cube(POINTS)
    moved = tf.apply_rig(rig)
    np.testing.assert_allclose(moved.joints, tf.apply(rig.joints), rtol=1e-6)
    assert moved.names == rig.names and moved.weights is not rig.weights
    np.testing.assert_allclose(tf.invert_rig(moved).joints, rig.joints, atol=1e-4)


def test_degenerate_inputs():
    with pytest.raises(AssetError) as err:
        unit_cube(np.ones((5, 3)))
    assert err.value.code == "mesh_degenerate"
    with pytest.raises(AssetError) as err:
        pc_bbox_frame(np.zeros((0, 3)))
    assert err.value.code == "mesh_empty"
    with pytest.raises(AssetError) as err:
        unit_cube(np.array([[0, 0, np.nan], [1, 1, 1]]))
    assert err.value.code == "mesh_non_finite"
    with pytest.raises(ValueError):
        ScaleShift(np.zeros(3), 0.0)


def test_surface_samples_are_seeded_on_surface_with_face_normals():
    box = trimesh.creation.box(extents=(2.0, 1.0, 0.5))
    p1, n1, f1 = sample_surface(box, 1000, seed=3)
    p2, _, _ = sample_surface(box, 1000, seed=3)
    p3, _, _ = sample_surface(box, 1000, seed=4)
    assert p1.shape == (1000, 3) and p1.dtype == np.float32
    np.testing.assert_array_equal(p1, p2)
    assert not np.array_equal(p1, p3)
    np.testing.assert_allclose(np.abs(box.nearest.signed_distance(p1)), 0.0, atol=1e-5)
    np.testing.assert_allclose(n1, box.face_normals[f1], atol=1e-6)
    with pytest.raises(AssetError):
        sample_surface(trimesh.Trimesh(np.zeros((3, 3)), [[0, 1, 2]], process=False), 10)
