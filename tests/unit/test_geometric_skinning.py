"""Geometric skin weights (heat diffusion, distance blend) and the shared per-vertex post-processing."""
import numpy as np
import pytest
import trimesh

from services.rig.rig import Rig
from services.skeleton.geometric import geometric_skeleton
from services.skinning.geometric import geometric_weights
from services.skinning.vertex_weights import (
    limit_influences,
    mesh_edges,
    points_to_vertices,
    smooth_one_ring,
    threshold_weights,
    vertex_weights,
)
from tests.unit.test_geometric_skeleton import LEGS, axis_distance, capsule, quadruped


def hand_rig() -> tuple[Rig, dict[str, list[int]]]:
    """A skeleton for :func:`quadruped` and the joint indices of each leg."""
    joints = [(0, 0, 0), (0.8, 0, 0), (-0.8, 0, 0), (1.05, 0.15, 0), (1.5, 0.7, 0), (-1.05, 0.05, 0), (-1.7, 0.3, 0)]
    parents = [-1, 0, 0, 1, 3, 2, 5]
    legs = {}
    for name, ((x, _, z), _, _) in LEGS.items():
        hip_parent = 1 if x > 0 else 2
        legs[name] = [len(joints), len(joints) + 1, len(joints) + 2]
        joints += [(x, -0.25, z), (x, -0.75, z), (x, -1.3, z)]
        parents += [hip_parent, legs[name][0], legs[name][1]]
    names = [f"j{i}" for i in range(len(joints))]
    return Rig(np.array(joints, dtype=np.float32), np.array(parents), names).validate(), legs


@pytest.fixture(scope="module")
def animal():
    return quadruped()


def leg_vertices(mesh, name, top=-0.5, bottom=-2.0) -> np.ndarray:
    """Indices of the vertices of leg ``name`` with bottom < y < top (the body's underside is at y = -0.35)."""
    a, b, r = LEGS[name]
    V = np.asarray(mesh.vertices)
    return np.nonzero((V[:, 1] < top) & (V[:, 1] > bottom) & (axis_distance(V, a, b) < r + 0.02))[0]


@pytest.mark.parametrize("method", ["heat", "distance"])
def test_weights_are_a_partition_of_unity(animal, method):
    rig, _ = hand_rig()
    W = geometric_weights(animal, rig, method=method)
    assert W.dtype == np.float32 and W.shape == (len(animal.vertices), rig.num_joints)
    assert np.all(W >= 0) and np.allclose(W.sum(axis=1), 1, atol=1e-5)
    Rig(rig.joints, rig.parents, rig.names, W).validate(num_vertices=len(animal.vertices))


def test_each_leg_is_driven_by_its_own_joints_only(animal):
    rig, legs = hand_rig()
    W = geometric_weights(animal, rig)
    for name, own in legs.items():
        v = leg_vertices(animal, name)
        assert len(v) > 50
        assert W[v][:, own].sum(axis=1).mean() > 0.9
        others = [j for other, cols in legs.items() if other != name for j in cols]
        assert W[v][:, others].max() < 0.02, f"{name} leg moved by another leg"


def test_bones_drive_their_parent_joint_and_blends_are_smooth(animal):
    rig, legs = hand_rig()
    W = geometric_weights(animal, rig)
    hip = legs["fl"][0]
    thigh = leg_vertices(animal, "fl", top=-0.4, bottom=-0.7)
    assert len(thigh) > 10
    assert np.argmax(np.bincount(W[thigh].argmax(axis=1))) == hip  # the segment hip -> knee moves with the hip
    # along the leg's edges the weights change over at least half a leg radius (no rigid cut at the knee)
    e = mesh_edges(animal.faces)
    in_leg = np.isin(e, leg_vertices(animal, "fl")).all(axis=1)
    a, b = e[in_leg, 0], e[in_leg, 1]
    change = np.abs(W[a] - W[b]).sum(axis=1) / np.linalg.norm(animal.vertices[a] - animal.vertices[b], axis=1)
    assert change.max() * LEGS["fl"][2] < 2.0


def test_geometric_skeleton_feet_follow_their_leg(animal):
    rig = geometric_skeleton(animal)
    W = geometric_weights(animal, rig)
    J = rig.joints.astype(float)
    for name, (a, b, r) in LEGS.items():
        foot = leg_vertices(animal, name, top=-1.0)
        owners = J[W[foot].argmax(axis=1)]
        assert np.all(axis_distance(owners, a, b) < r + 0.05), f"{name} foot bound outside its leg"


def rooted_at(rig: Rig, position) -> Rig:
    """``rig`` under a new root joint at ``position`` (index 0), as game rigs root their body at the floor."""
    joints = np.vstack([np.asarray(position, dtype=np.float32)[None], rig.joints])
    parents = np.concatenate([[-1], np.where(rig.parents < 0, 0, rig.parents + 1)])
    return Rig(joints, parents, ["root", *rig.names]).validate()


def test_a_root_away_from_the_body_drives_nothing(animal):
    # between the feet, 0.6 from the nearest leg: the artist rigs we measured give such a root no weight
    floor = rooted_at(hand_rig()[0], (0.0, -1.41, 0.0))
    assert geometric_weights(animal, floor).max(axis=0)[0] == 0.0
    assert geometric_weights(animal, floor, detached=None).max(axis=0)[0] > 0.5
    # just under the belly (0.02 below it) it stays a bone of the body
    belly = rooted_at(hand_rig()[0], (0.0, -0.37, 0.0))
    assert geometric_weights(animal, belly).max(axis=0)[0] > 0.5


def test_one_joint_rig_gets_weight_one(animal):
    rig = Rig(np.zeros((1, 3)), np.array([-1]), ["root"])
    W = geometric_weights(animal, rig)
    assert W.shape == (len(animal.vertices), 1) and np.all(W == 1)


def test_separate_components_and_odd_vertices():
    a = capsule((0, 0, 0), (1, 0, 0), 0.1)
    b = capsule((0, 1, 0), (1, 1, 0), 0.1)
    mesh = trimesh.util.concatenate([a, b])
    V = np.vstack([mesh.vertices, [[0.5, 0.5, 3.0], [np.nan, 0, 0]]])  # an unreferenced and a non-finite vertex
    odd = trimesh.Trimesh(V, mesh.faces, process=False)
    rig = Rig(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]]), np.array([-1, 0, 0, 2]), ["r", "a", "b", "c"])
    W = geometric_weights(odd, rig)
    assert np.allclose(W.sum(axis=1), 1, atol=1e-5)
    na, nb = len(a.vertices), len(mesh.vertices)
    assert W[:na, 2:].max() < 0.05  # part a: root and a only
    far = na + np.nonzero(mesh.vertices[na:, 0] > 0.3)[0]  # part b beyond the linking bone root -> b
    assert W[far][:, 2:].sum(axis=1).min() > 0.95
    assert W[nb].sum() == 1.0 and W[-1, 0] == 1.0  # unreferenced: nearest handle; non-finite: root


def test_a_separate_plate_moves_rigidly_with_its_bone():
    # a plate on a bending body, over the end of bone a -> b and a little past joint b: heat gives it 18 % of
    # column b; as a part of its own held 82 % by column a, it follows a alone, while the body still blends
    body = capsule((0, 0, 0), (2, 0, 0), 0.15)
    plate = trimesh.creation.box((0.6, 0.1, 0.12)).subdivide().subdivide().subdivide()
    plate.apply_translation((0.75, 0.09, 0.01))  # no vertex shared with the body, so it stays a part of its own
    mesh = trimesh.util.concatenate([body, plate])
    rig = Rig(np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]]), np.array([-1, 0, 1]), ["a", "b", "c"])
    nb = len(body.vertices)
    W = geometric_weights(mesh, rig)
    assert np.all(W[nb:, 0] == 1.0)
    assert W[:nb].max(axis=1).min() < 0.7  # the body is more than half the mesh: never made rigid
    loose = geometric_weights(mesh, rig, rigid=None)
    assert loose[nb:, 1].max() > 0.3
    assert np.array_equal(loose[:nb], W[:nb])
    assert np.array_equal(geometric_weights(mesh, rig, rigid=0.9)[nb:], loose[nb:])  # 82 % is under 0.9


def test_non_manifold_fan_and_point_cloud():
    # three triangles on one edge: not manifold
    corners = [[0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, -1, 0], [0.5, 0, 1]]
    fan = trimesh.Trimesh(corners, [[0, 1, 2], [0, 1, 3], [0, 1, 4]], process=False)
    rig = Rig(np.array([[0, 0, 0], [1, 0, 0]]), np.array([-1, 0]), ["a", "b"])
    assert np.allclose(geometric_weights(fan, rig).sum(axis=1), 1, atol=1e-5)
    cloud = trimesh.Trimesh(np.random.default_rng(0).uniform(size=(30, 3)), process=False)
    assert np.allclose(geometric_weights(cloud, rig).sum(axis=1), 1, atol=1e-5)


def test_unknown_method_is_rejected(animal):
    with pytest.raises(ValueError):
        geometric_weights(animal, hand_rig()[0], method="magic")


# --- services.skinning.vertex_weights ---

POINTS = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
PW = np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 1]])


def test_nearest_point_transfer_and_inverse_distance_blend():
    V = np.array([[0.1, 0, 0], [0.5, 0, 0], [1, 0, 0]])
    assert np.allclose(points_to_vertices(POINTS, PW, V, k=1), [[1, 0, 0], [1, 0, 0], [0, 1, 0]])
    blend = points_to_vertices(POINTS, PW, V, k=2)
    assert np.allclose(blend[1], [0.5, 0.5, 0])  # equidistant: equal shares
    assert blend[0, 0] > 0.98 and np.allclose(blend[2], [0, 1, 0])  # on a point: that point's weights
    assert np.allclose(points_to_vertices(POINTS, PW, V, k=10).sum(axis=1), 1)  # k is capped at N


def test_one_ring_smoothing_is_symmetric_and_excludes_self():
    W = np.array([[1.0, 0], [0, 1], [1, 0], [0.3, 0.7]])
    out = smooth_one_ring(W, np.array([[0, 1], [1, 2], [0, 1]]))  # vertex 3 has no edge
    assert np.allclose(out[1], [1, 0])  # mean of 0 and 2, itself excluded
    assert np.allclose(out[0], [0, 1]) and np.allclose(out[2], [0, 1])  # both directions of each edge
    assert np.allclose(out[3], W[3])


def test_threshold_relative_to_row_max_then_renormalise():
    W = np.array([[0.5, 0.3, 0.15, 0.05], [0.0, 0.0, 0.0, 0.0], [0.0005, 0.0002, 0, 0]])
    out = threshold_weights(W, relative=0.35, absolute=1e-3)
    assert np.allclose(out[0], [0.625, 0.375, 0, 0])
    assert np.allclose(out[1], [1, 0, 0, 0])  # an empty row goes to the root
    assert np.allclose(out[2], [1, 0, 0, 0])  # the row max survives the absolute cut


def test_top_k_limit_with_ties():
    W = np.array([[0.4, 0.2, 0.2, 0.2]])
    assert np.allclose(limit_influences(W, 2), [[2 / 3, 1 / 3, 0, 0]])
    assert np.allclose(limit_influences(W, 8), W)


def test_full_chain_gives_float32_partition_of_unity():
    rng = np.random.default_rng(0)
    mesh = trimesh.creation.icosphere(2)
    pts = mesh.sample(500, seed=1)
    pw = rng.dirichlet(np.ones(5), size=len(pts))
    W = vertex_weights(pts, pw, mesh.vertices, mesh.faces, k=3, smooth=True, relative=0.35, top_k=4)
    assert W.dtype == np.float32 and W.shape == (len(mesh.vertices), 5)
    assert np.allclose(W.sum(axis=1), 1, atol=1e-5) and ((W > 0).sum(axis=1) <= 4).all()


def test_prior_blend_mixes_the_network_and_the_prior_before_the_threshold():
    mesh = trimesh.creation.icosphere(1)
    pts = mesh.vertices.copy()
    net = np.tile([1.0, 0.0, 0.0], (len(pts), 1))  # the network says joint 0
    prior = np.tile([0.0, 1.0, 0.0], (len(pts), 1))  # the prior says joint 1
    for blend, relative, row in ((0.5, 0.15, [0.5, 0.5, 0]), (0.25, 0.3, [0.75, 0.25, 0]), (0.25, 0.35, [1, 0, 0]),
                                 (0.2, 0.35, [1, 0, 0]), (0.0, 0.15, [1, 0, 0]), (1.0, 0.15, [0, 1, 0])):
        W = vertex_weights(pts, net, mesh.vertices, relative=relative, prior=prior, prior_blend=blend)
        np.testing.assert_allclose(W, np.tile(row, (len(pts), 1)), atol=1e-6, err_msg=f"blend {blend}")
    with pytest.raises(ValueError, match="prior"):
        vertex_weights(pts, net, mesh.vertices, prior_blend=0.5)
    with pytest.raises(ValueError, match="prior"):
        vertex_weights(pts, net, mesh.vertices, prior=prior[:, :2], prior_blend=0.5)
