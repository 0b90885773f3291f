"""The official skeleton post-processing on hand-made cases: greedy merge at 0.0025, connectivity at 0.02."""
import numpy as np

from services.rig.rig import Rig
from services.skeleton.postprocess import (
    bones_to_tree,
    ensure_connectivity,
    merge_duplicate_joints,
    postprocess_bones,
    postprocess_skeleton,
)


def x_joints(*xs) -> np.ndarray:
    return np.array([[x, 0.0, 0.0] for x in xs])


def test_merge_collapses_close_joints_onto_the_first_and_keeps_its_position():
    joints = x_joints(0.0, 0.001, 0.1)
    j, b, root, src = merge_duplicate_joints(joints, [(0, 1), (1, 2)])
    assert np.allclose(j, x_joints(0.0, 0.1)) and b.tolist() == [[0, 1]] and root is None
    assert src.tolist() == [0, 2]


def test_merge_prefers_the_root_as_representative():
    joints = x_joints(0.0, 0.001, 0.1)
    j, b, root, src = merge_duplicate_joints(joints, [(1, 0), (0, 2)], root=1)
    assert np.allclose(j, x_joints(0.001, 0.1)) and root == 0 and b.tolist() == [[0, 1]] and src.tolist() == [1, 2]


def test_merge_is_greedy_in_index_order_not_transitive():
    # 0-1 are 0.002 apart (merged), 1-2 too, but 2 is 0.004 from 0 and 1 is already taken: 2 stays
    joints = x_joints(0.0, 0.002, 0.004, 0.5)
    j, b, _, _ = merge_duplicate_joints(joints, [(0, 1), (1, 2), (2, 3)])
    assert np.allclose(j, x_joints(0.0, 0.004, 0.5)) and b.tolist() == [[0, 1], [1, 2]]


def test_merge_drops_self_loops_repeats_and_unused_joints_but_not_the_root():
    joints = x_joints(0.0, 0.1, 0.2, 0.3, 0.4)
    bones = [(0, 1), (0, 1), (1, 0), (2, 2), (1, 3)]  # (1, 0) is kept: only identical (parent, child) pairs go
    j, b, root, src = merge_duplicate_joints(joints, bones, root=4)
    assert src.tolist() == [0, 1, 3, 4] and root == 3
    assert b.tolist() == [[0, 1], [1, 0], [1, 2]]


def test_connectivity_merges_close_components_and_bridges_far_ones():
    # pieces {0,1}, {2,3}, {4}: 1-2 are 0.01 apart (< 0.02: merge), 3-4 are 0.1 apart (bone)
    joints = x_joints(0.0, 0.1, 0.11, 0.2, 0.3)
    j, b, root, src = ensure_connectivity(joints, [(0, 1), (2, 3)], root=0)
    assert np.allclose(j, x_joints(0.0, 0.1, 0.2, 0.3)) and src.tolist() == [0, 1, 3, 4]
    assert sorted(map(tuple, b.tolist())) == [(0, 1), (1, 2), (2, 3)] and root == 0


def test_connectivity_takes_the_globally_closest_pair_first():
    # three pieces; the closest pair (0.05) is between pieces 2 and 3, bridged first, then piece 1 joins
    joints = x_joints(0.0, 1.0, 1.05)
    _, b, _, _ = ensure_connectivity(joints, [])
    assert b.tolist() == [[1, 2], [0, 1]]


def test_connectivity_moves_the_root_with_a_merge():
    joints = x_joints(0.0, 0.1, 0.105)
    j, _, root, _ = ensure_connectivity(joints, [(0, 1)], root=2)
    assert len(j) == 2 and root == 1 and np.allclose(j[root], [0.1, 0, 0])


def test_postprocess_bones_chains_merge_and_connectivity():
    joints = x_joints(0.0, 0.001, 0.1, 0.115, 0.3)
    j, b = postprocess_bones(joints, [(0, 2), (1, 2), (3, 4)])
    assert np.allclose(j, x_joints(0.0, 0.1, 0.3))
    assert sorted(map(tuple, b.tolist())) == [(0, 1), (1, 2)]


def test_postprocess_skeleton_returns_a_rig_ordered_tree():
    # two roots (a joint-token generation with two parentless joints), a duplicate, a far piece
    joints = x_joints(0.0, 0.3, 0.3005, 0.6, 0.9)
    parents = np.array([-1, 0, -1, 2, 3])
    j, p, src = postprocess_skeleton(joints, parents)
    rig = Rig(j, p, [f"j{i}" for i in range(len(j))]).validate()
    assert rig.num_joints == 4 and src[0] == 0 and sorted(src.tolist()) == [0, 1, 3, 4]
    assert np.allclose(j, joints[src])


def test_bones_to_tree_drops_a_cycle_edge_and_orders_breadth_first():
    joints = x_joints(0.0, 0.1, 0.2)
    j, p, order = bones_to_tree(joints, [(0, 1), (1, 2), (2, 0)], root=2)
    assert order.tolist() == [2, 1, 0] and p.tolist() == [-1, 0, 0]


def test_single_joint_and_empty_inputs():
    j, p, src = postprocess_skeleton(x_joints(0.2), np.array([-1]))
    assert j.shape == (1, 3) and p.tolist() == [-1] and src.tolist() == [0]
    j, b = postprocess_bones(np.zeros((0, 3)), np.zeros((0, 2), dtype=int))
    assert j.shape == (0, 3) and b.shape == (0, 2)
