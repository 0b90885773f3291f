"""The helper-joint pruning rule on hand-made rigs, and that pruning changes no posed vertex."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from services.assets.gltf_reader import skinning_to_motion
from services.rig.kinematics import forward_kinematics, pose_vertices, skinning_transforms
from services.rig.prune import prune_helper_joints
from services.rig.rig import Rig, RigError

#  0 Root (unweighted) ─┬─ 1 Hips ─┬─ 3 Spine ── 5 Head ── 8 HeadTip (unweighted end tip)
#                       │          └─ 4 Leg ──── 6 Foot (unweighted, carries 9) ── 9 Toe
#                       ├─ 2 IKTarget (unweighted) ── 7 Pole (unweighted)
NAMES = ["Root", "Hips", "IKTarget", "Spine", "Leg", "Head", "Foot", "Pole", "HeadTip", "Toe"]
PARENTS = [-1, 0, 0, 1, 1, 3, 4, 2, 5, 6]
WEIGHTED = [1, 3, 4, 5, 9]


def make_rig(weighted=WEIGHTED, parents=PARENTS, names=NAMES) -> Rig:
    rng = np.random.default_rng(0)
    J = len(parents)
    V = 40
    W = np.zeros((V, J))
    for v in range(V):
        js = rng.choice(weighted, size=2, replace=False)
        W[v, js] = rng.random(2) + 0.1
    W /= W.sum(axis=1, keepdims=True)
    return Rig(rng.normal(size=(J, 3)), parents, names, W).validate()


def test_drops_helpers_and_collapses_unweighted_root():
    rig = make_rig()
    pruned, kept = prune_helper_joints(rig)
    assert pruned.names == ["Hips", "Spine", "Leg", "Head", "Foot", "Toe"]
    np.testing.assert_array_equal(kept, [1, 3, 4, 5, 6, 9])
    np.testing.assert_array_equal(pruned.joints, rig.joints[kept])
    np.testing.assert_array_equal(pruned.weights, rig.weights[:, kept])
    assert pruned.parents.tolist() == [-1, 0, 0, 1, 2, 4]
    np.testing.assert_allclose(pruned.weights.sum(axis=1), 1.0, atol=1e-6)


def test_unweighted_root_with_two_weighted_branches_stays():
    rig = make_rig(weighted=[1, 3, 4, 5, 7, 9])  # the pole target now holds weight: Root has two live children
    pruned, kept = prune_helper_joints(rig)
    assert pruned.names[0] == "Root"
    assert "IKTarget" in pruned.names and "Pole" in pruned.names and "HeadTip" not in pruned.names


def test_weighted_root_is_never_collapsed():
    rig = make_rig(weighted=[0, 3])
    pruned, kept = prune_helper_joints(rig)
    assert pruned.names == ["Root", "Hips", "Spine"]  # Hips weighs nothing but leads to Spine


def test_eps_treats_tiny_weights_as_nothing():
    rig = make_rig()
    W = rig.weights.copy()
    W[0, 8] = 1e-9  # a stray weight on the head tip
    W /= W.sum(axis=1, keepdims=True)
    rig = Rig(rig.joints, rig.parents, rig.names, W)
    assert "HeadTip" in prune_helper_joints(rig)[0].names
    assert "HeadTip" not in prune_helper_joints(rig, eps=1e-6)[0].names


def test_rig_without_weights_is_refused():
    rig = make_rig()
    with pytest.raises(RigError):
        prune_helper_joints(Rig(rig.joints, rig.parents, rig.names))


def test_pruning_changes_no_posed_vertex():
    """Pose the full rig with random rotations and root motion; the pruned rig with the Motion derived from the
    same skinning matrices gives the same vertices."""
    rig = make_rig()
    pruned, kept = prune_helper_joints(rig)
    T = 3
    rots = torch.tensor(Rotation.random(T * rig.num_joints, random_state=1).as_matrix().reshape(T, -1, 3, 3))
    joints = torch.tensor(rig.joints, dtype=torch.float64)
    grot, gpos = forward_kinematics(joints, rig.parents.tolist(), rots, torch.tensor([[0.0, 0.5, 1.0]] * T))
    R, t = skinning_transforms(joints, grot, gpos)
    S = np.zeros((T, rig.num_joints, 4, 4))
    S[..., :3, :3], S[..., :3, 3], S[..., 3, 3] = R.numpy(), t.numpy(), 1.0

    vertices = torch.tensor(np.random.default_rng(2).normal(size=(len(rig.weights), 3)))
    full = torch.einsum("vj,tjab,vb->tva", torch.tensor(rig.weights, dtype=torch.float64), R, vertices) + \
        torch.einsum("vj,tja->tva", torch.tensor(rig.weights, dtype=torch.float64), t)
    motion = skinning_to_motion(S[:, kept], pruned, fps=30)
    posed, _ = pose_vertices(vertices, torch.tensor(pruned.weights, dtype=torch.float64),
                             torch.tensor(pruned.joints, dtype=torch.float64), pruned.parents.tolist(),
                             torch.tensor(motion.rotations, dtype=torch.float64),
                             torch.tensor(motion.root_translation, dtype=torch.float64))
    assert float((posed - full).abs().max()) < 1e-5
