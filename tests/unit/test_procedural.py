"""Procedural creatures (seeded, watertight, skinned by construction), the paper's pose augmentation, shards and
the pack split."""
import numpy as np
import pytest
import trimesh

from services.data.augment import augment_pose, random_local_rotations
from services.data.implicit import Primitives, construction_weights, mesh_union
from services.data.procedural import PLAN_NAMES, generate_creature
from services.data.shards import make_sample, read_shard, top_k, write_shard
from services.data.split import TRAIN_PACKS, VALIDATION_PACKS, split_of


@pytest.fixture(scope="module")
def creatures():
    return {plan: generate_creature(3, plan) for plan in PLAN_NAMES}


def test_same_seed_same_creature_other_seed_other_creature():
    m1, r1 = generate_creature(11)
    m2, r2 = generate_creature(11)
    assert np.array_equal(m1.vertices, m2.vertices) and np.array_equal(m1.faces, m2.faces)
    assert np.array_equal(r1.joints, r2.joints) and r1.names == r2.names and np.array_equal(r1.weights, r2.weights)
    m3, r3 = generate_creature(12)
    assert len(m3.vertices) != len(m1.vertices) or not np.allclose(m3.vertices, m1.vertices)


@pytest.mark.parametrize("plan", PLAN_NAMES)
def test_every_plan_gives_a_closed_skinned_mesh_around_its_skeleton(creatures, plan):
    mesh, rig = creatures[plan]
    assert rig.meta["plan"] == plan
    rig.validate(len(mesh.vertices))  # root first, parents before children, rows sum to 1
    assert 5 <= rig.num_joints <= 70
    assert mesh.is_watertight and mesh.volume > 0  # outward faces
    assert len(mesh.split(only_watertight=False)) == 1
    # every joint sits inside the body
    assert mesh.contains(rig.joints).all()
    W = rig.weights
    assert ((W > 0).sum(axis=1) <= 4).all()
    # weights blend where bones meet: some vertices have two or more influences, most have one dominant joint
    assert ((W > 0).sum(axis=1) >= 2).mean() > 0.1
    assert np.median(W.max(axis=1)) > 0.7


def _bar(radius=0.1):
    """Two capsules in a row along x, 0 -> 1 owned by joint 0 and 1 -> 2 owned by joint 1."""
    return Primitives(
        cap_a=np.array([[0.0, 0, 0], [1.0, 0, 0]]), cap_b=np.array([[1.0, 0, 0], [2.0, 0, 0]]),
        cap_ra=np.full(2, radius), cap_rb=np.full(2, radius), cap_owner=np.array([0, 1]),
        ell_c=np.zeros((0, 3)), ell_rot=np.zeros((0, 3, 3)), ell_axes=np.zeros((0, 3)), ell_owner=np.zeros(0, int),
    )


def test_union_of_two_capsules_is_the_bar_they_make():
    r = 0.1
    verts, faces = mesh_union(_bar(r), spacing=0.02, blend=0.005)
    bar = trimesh.Trimesh(verts, faces)
    assert bar.is_watertight
    exact = np.pi * r**2 * 2.0 + 4 / 3 * np.pi * r**3  # a 2-long cylinder with two half-sphere caps
    assert bar.volume == pytest.approx(exact, rel=0.05)
    assert np.allclose(bar.bounds, [[-r, -r, -r], [2 + r, r, r]], atol=0.02)


def test_construction_weights_are_rigid_along_a_bone_and_shared_at_the_joint():
    r = 0.1
    x = np.array([0.2, 0.7, 0.95, 1.0, 1.05, 1.3, 1.8])
    surface = np.stack([x, np.full_like(x, r), np.zeros_like(x)], axis=1)
    w = construction_weights(_bar(r), surface, num_joints=3)
    assert np.allclose(w.sum(axis=1), 1) and np.all(w[:, 2] == 0)  # the end joint owns nothing here
    assert w[0, 0] == 1.0 and w[-1, 1] == 1.0  # mid-bone: one influence
    assert w[3, 0] == pytest.approx(0.5, abs=1e-6)  # at the joint: an even split
    assert w[2, 0] > 0.5 > w[4, 0] > 0  # blended on either side, symmetrically
    assert w[2, 0] == pytest.approx(w[4, 1], abs=1e-6)
    assert w[1, 1] == 0 and w[5, 0] == 0  # three radii away: rigid again


def test_plans_cover_varied_topologies():
    counts = {plan: generate_creature(1, plan)[1].num_joints for plan in ("fish", "octopod", "cephalopod")}
    assert counts["fish"] < counts["octopod"]
    leaves = lambda rig: rig.num_joints - len({int(p) for p in rig.parents[1:]})
    assert leaves(generate_creature(1, "octopod")[1]) >= 8  # eight legs end in eight leaves (plus palps)


def test_random_rotations_respect_the_paper_limits():
    q = random_local_rotations(np.random.default_rng(0), 20000)
    angle = np.degrees(2 * np.arccos(np.clip(np.abs(q[:, 3]), 0, 1)))
    assert angle.max() <= 60.0 + 1e-3
    rotated = angle > 1e-3
    assert 0.28 < rotated.mean() < 0.32  # each joint with probability 0.3
    assert np.allclose(np.linalg.norm(q, axis=1), 1, atol=1e-6)


def test_augmentation_keeps_bone_lengths_and_moves_the_mesh_with_the_joints():
    mesh, rig = generate_creature(2, "biped")
    verts, posed = augment_pose(mesh.vertices, rig, np.random.default_rng(0), p_apply=1.0)
    bone = lambda j: np.linalg.norm(j[1:] - j[rig.parents[1:]], axis=1)
    assert np.allclose(bone(posed.joints), bone(rig.joints), atol=1e-5)
    assert not np.allclose(posed.joints, rig.joints, atol=1e-3)
    assert posed.names == rig.names and np.array_equal(posed.weights, rig.weights)
    # vertices bound to one joint only move rigidly with it: their distance to that joint is kept
    solo = np.nonzero(rig.weights.max(axis=1) == 1.0)[0]
    j = rig.weights[solo].argmax(axis=1)
    before = np.linalg.norm(mesh.vertices[solo] - rig.joints[j], axis=1)
    after = np.linalg.norm(verts[solo] - posed.joints[j], axis=1)
    assert np.allclose(before, after, atol=1e-4)
    # with probability 0.5 nothing happens; p_apply=0 never poses
    same_v, same = augment_pose(mesh.vertices, rig, np.random.default_rng(0), p_apply=0.0)
    assert same is rig and same_v is mesh.vertices
    applied = [augment_pose(mesh.vertices, rig, np.random.default_rng(s))[1] is not rig for s in range(200)]
    assert 0.4 < np.mean(applied) < 0.6


def test_shards_round_trip_in_the_evaluation_frame(tmp_path):
    shapes = [generate_creature(s) for s in (21, 22)]
    samples = [make_sample(f"procedural/{r.meta['plan']}/{i}", m, r) for i, (m, r) in enumerate(shapes)]
    back = read_shard(write_shard(tmp_path / "shard.npz", samples))
    assert [s.source for s in back] == [s.source for s in samples]
    for (mesh, rig), s in zip(shapes, back):
        s.rig.validate(len(s.vertices))
        assert s.rig.names == rig.names and np.array_equal(s.rig.parents, rig.parents)
        assert np.array_equal(s.faces, mesh.faces)
        # the stored frame maps the source mesh onto the stored vertices; the cloud spans [-0.5, 0.5]
        assert np.allclose((mesh.vertices - s.frame_center) * s.frame_scale, s.vertices, atol=1e-5)
        assert np.allclose((rig.joints - s.frame_center) * s.frame_scale, s.rig.joints, atol=1e-5)
        xyz = s.points[:, :3].astype(np.float32)
        assert s.points.shape == (8192, 6) and np.ptp(xyz, axis=0).max() == pytest.approx(1.0, abs=1e-3)
        assert np.allclose(np.linalg.norm(s.points[:, 3:].astype(np.float32), axis=1), 1, atol=1e-2)
        assert np.allclose(s.rig.weights, rig.weights, atol=1e-6)  # construction skins have <= 4 influences


def test_top_k_keeps_exactly_k_largest_and_renormalises():
    rows, cols, vals = top_k(np.array([[0.4, 0.2, 0.2, 0.1, 0.1, 0.0]]), k=4)
    assert len(vals) == 4 and vals.sum() == pytest.approx(1.0)
    assert set(cols[:3].tolist()) == {0, 1, 2} and vals[0] == pytest.approx(0.4 / 0.9)


def test_split_holds_out_whole_packs():
    assert split_of("/x/quaternius/animals_pack/Fox.glb") == "validation"
    assert split_of("/x/quaternius/cyberpunk_pack/Character.glb") == "validation"
    assert split_of("/x/quaternius/modular_men/Punk.glb") == "train"
    assert not set(VALIDATION_PACKS) & set(TRAIN_PACKS)
