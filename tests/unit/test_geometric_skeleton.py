"""Geometric (template-free) skeleton: a union of capsules shaped like a quadruped, degenerate inputs, a regression
for the even-width thinning bug, thin parts, several parts, the joint budget and determinism."""
import numpy as np
import pytest
import trimesh

from services.skeleton.geometric import geometric_skeleton, solid_voxels

BODY = ((-1.0, 0.0, 0.0), (1.0, 0.0, 0.0), 0.35)
LEGS = {
    name: ((x, -0.1, z), (x, -1.3, z), 0.11)
    for name, x, z in [("fl", 0.7, 0.22), ("fr", 0.7, -0.22), ("bl", -0.7, 0.22), ("br", -0.7, -0.22)]
}
NECK = ((1.0, 0.1, 0.0), (1.5, 0.7, 0.0), 0.15)
TAIL = ((-1.0, 0.05, 0.0), (-1.7, 0.3, 0.0), 0.07)
PARTS = [BODY, NECK, TAIL, *LEGS.values()]


def capsule(a, b, radius) -> trimesh.Trimesh:
    """A capsule whose axis runs from a to b, with edges no longer than 0.08 (vertices all along the axis)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    m = trimesh.creation.capsule(height=float(np.linalg.norm(b - a)), radius=radius, count=[12, 12])
    T = trimesh.geometry.align_vectors([0, 0, 1], b - a)
    T[:3, 3] = (a + b) / 2
    m.apply_transform(T)
    return trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(m.vertices, m.faces, max_edge=0.08))


def quadruped() -> trimesh.Trimesh:
    """Overlapping capsules concatenated without a boolean union: inner faces, not watertight as a whole."""
    return trimesh.util.concatenate([capsule(*p) for p in PARTS])


def axis_distance(points, a, b) -> np.ndarray:
    a, b = np.asarray(a, float), np.asarray(b, float)
    t = np.clip((points - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
    return np.linalg.norm(points - (a + t[:, None] * (b - a)), axis=1)


@pytest.fixture(scope="module")
def animal():
    mesh = quadruped()
    return mesh, geometric_skeleton(mesh)


def test_quadruped_rig_is_valid_and_named(animal):
    _, rig = animal
    rig.validate()
    assert rig.weights is None
    assert rig.names[0] == "root" and rig.names[1:] == [f"joint_{i}" for i in range(1, rig.num_joints)]
    assert 8 <= rig.num_joints <= 64


def test_every_joint_lies_inside_some_capsule(animal):
    _, rig = animal
    slack = rig.meta["pitch"]
    inside = np.zeros(rig.num_joints, dtype=bool)
    for a, b, r in PARTS:
        inside |= axis_distance(rig.joints.astype(float), a, b) <= r + slack
    assert inside.all(), rig.joints[~inside]


def test_one_branch_per_leg_plus_head_and_tail(animal):
    _, rig = animal
    J = rig.joints.astype(float)
    leaves = np.setdiff1d(np.arange(rig.num_joints), rig.parents[1:])
    ends = {name: b for name, (_, b, _) in LEGS.items()} | {"head": NECK[1], "tail": TAIL[1]}
    tip_of = {}
    for name, end in ends.items():
        d = np.linalg.norm(J[leaves] - end, axis=1)
        assert d.min() < 0.3, f"no branch reaches the {name}"
        tip_of[name] = int(leaves[np.argmin(d)])
    assert len(set(tip_of.values())) == len(ends)
    # walking up from a foot never enters another leg below the body
    for name, tip in ((n, tip_of[n]) for n in LEGS):
        j = tip
        while j > 0:
            for other, (a, b, r) in LEGS.items():
                if other != name and J[j, 1] < -0.45:
                    assert axis_distance(J[j:j + 1], a, b)[0] > r, f"{name} leg runs through the {other} leg"
            j = rig.parents[j]


def test_root_is_a_central_junction_in_the_body(animal):
    _, rig = animal
    root = rig.joints[0].astype(float)
    assert axis_distance(root[None], *BODY[:2])[0] <= BODY[2]
    assert abs(root[0]) < 0.8
    assert len(rig.children()[0]) >= 2


def test_deterministic_and_seeded(animal):
    mesh, rig = animal
    again = geometric_skeleton(mesh)
    assert np.array_equal(again.joints, rig.joints) and np.array_equal(again.parents, rig.parents)


def test_joint_budget_is_respected(animal):
    mesh, _ = animal
    for budget in (1, 6, 12):
        rig = geometric_skeleton(mesh, max_joints=budget).validate()
        assert 1 <= rig.num_joints <= budget


def test_separate_parts_become_one_tree():
    mesh = trimesh.util.concatenate([capsule((0, 0, 0), (1, 0, 0), 0.1), capsule((0, 0.6, 0), (1, 0.6, 0), 0.1)])
    rig = geometric_skeleton(mesh).validate()
    assert (rig.joints[:, 1] < 0.2).any() and (rig.joints[:, 1] > 0.4).any()


def test_even_width_box_keeps_its_whole_axis():
    # scikit-image's 3-D thinning deletes bars an even number of cells wide (issue #3757); this must not.
    mesh = trimesh.creation.box([2.0, 0.1, 0.1])
    rig = geometric_skeleton(mesh).validate()
    span = np.ptp(rig.joints[:, 0])
    assert span > 1.6 and np.abs(rig.joints[:, 1:]).max() < 0.05


def test_a_fin_on_a_thick_body_gets_no_branch():
    # Artist rigs leave fins, antlers and other 1-2-cell-thick parts unrigged (fish: a spine of 6 joints).
    fin = trimesh.creation.box([0.8, 0.6, 0.0])
    fin.apply_translation([0.0, 0.55, 0.0])
    fish = trimesh.util.concatenate([capsule((-1, 0, 0), (1, 0, 0), 0.3), fin])
    assert geometric_skeleton(fish).joints[:, 1].max() < 0.3  # every joint inside the body
    assert geometric_skeleton(fish, thin=None).joints[:, 1].max() > 0.6  # branches up the fin without the rule
    plane = DEGENERATE["flat plane"]()  # a mesh thin all over keeps its medial axis
    assert np.allclose(geometric_skeleton(plane).joints, geometric_skeleton(plane, thin=None).joints)


def test_solid_voxels_fill_a_closed_shape_and_keep_a_sheet():
    ball = solid_voxels(trimesh.creation.icosphere(3), resolution=32)
    centre = ball.contains(np.zeros((1, 3)))
    assert centre.all() and ball.occupied.sum() > 0.4 * ball.occupied.size
    sheet = solid_voxels(trimesh.creation.box([1.0, 1.0, 0.0]), resolution=32)
    assert sheet.occupied.sum() > 32 * 32 * 0.8


DEGENERATE = {
    "empty": lambda: trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=int)),
    "one vertex": lambda: trimesh.Trimesh([[1.0, 2.0, 3.0]], np.zeros((0, 3), dtype=int), process=False),
    "zero-area face": lambda: trimesh.Trimesh(np.zeros((3, 3)), [[0, 1, 2]], process=False),
    "non-finite vertex": lambda: trimesh.Trimesh([[np.nan, 0, 0], [0, 0, 0]], [[0, 1, 1]], process=False),
    "single triangle": lambda: trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], process=False),
    "thin strip": lambda: trimesh.creation.box([1.0, 0.02, 0.0]),
    "flat plane": lambda: trimesh.creation.box([2.0, 1.0, 0.0]),
    "sphere": lambda: trimesh.creation.icosphere(3),
    "tiny": lambda: capsule((0, 0, 0), (1e-4, 0, 0), 2e-5),
    "point cloud": lambda: trimesh.Trimesh(np.random.default_rng(0).normal(size=(50, 3)), process=False),
}


@pytest.mark.parametrize("name", DEGENERATE)
def test_degenerate_inputs_give_a_valid_rig(name):
    rig = geometric_skeleton(DEGENERATE[name](), max_joints=16).validate()
    assert 1 <= rig.num_joints <= 16 and np.all(np.isfinite(rig.joints))


def test_degenerate_behaviour_is_as_documented():
    assert geometric_skeleton(DEGENERATE["empty"]()).num_joints == 1
    point = geometric_skeleton(DEGENERATE["one vertex"]())
    assert point.num_joints == 1 and np.allclose(point.joints[0], [1, 2, 3])
    sphere = geometric_skeleton(DEGENERATE["sphere"]())
    assert sphere.num_joints == 1 and np.linalg.norm(sphere.joints[0]) < 0.05
    strip = geometric_skeleton(DEGENERATE["thin strip"]())
    assert np.ptp(strip.joints[:, 0]) > 0.8 and np.ptp(strip.joints[:, 1]) < 0.05
