"""The paper's skeleton and skin metrics on hand-made cases with known answers."""
import numpy as np
import pytest

from services.eval.skeleton_metrics import chamfer, sample_bones, skeleton_distances
from services.eval.skin_metrics import deformation_error, filter_prediction, skin_scores
from services.rig.rig import Rig

# a bent chain: 0.1 up, then 0.1 along x; bones sample every 0.005 -> 21 points each
JOINTS = np.array([[0.0, 0.0, 0.0], [0.0, 0.1, 0.0], [0.1, 0.1, 0.0]])
BONES = np.array([[0, 1], [1, 2]])


def test_bone_sampling_includes_both_ends_at_the_step():
    pts = sample_bones(JOINTS, BONES[:1])
    assert len(pts) == 21  # n = round(0.1 / 0.005) = 20 intervals
    assert np.allclose(pts[0], JOINTS[0]) and np.allclose(pts[-1], JOINTS[1])
    assert np.allclose(np.diff(pts[:, 1]), 0.005)
    # a bone shorter than half a step, and a zero-length one, give the parent alone
    short = np.array([[0.0, 0.0, 0.0], [0.002, 0.0, 0.0], [0.002, 0.0, 0.0]])
    assert np.allclose(sample_bones(short, [[0, 1]]), short[:1])
    assert np.allclose(sample_bones(short, [[1, 2]]), short[1:2])
    # 0.0126 / 0.005 rounds to 3 intervals of 0.0042
    assert np.allclose(np.diff(sample_bones([[0, 0, 0], [0.0126, 0, 0]], [[0, 1]])[:, 0]), 0.0042)


def test_identical_skeletons_score_zero():
    d = skeleton_distances(JOINTS, BONES, JOINTS, BONES)
    assert d == {"cd_j2j": 0.0, "cd_j2b": 0.0, "cd_b2b": 0.0}


def test_a_shift_along_z_gives_the_shift_on_every_metric():
    # moving the whole skeleton off its plane by s: every nearest neighbour is the shifted twin at distance s
    s = 0.03
    d = skeleton_distances(JOINTS + [0, 0, s], BONES, JOINTS, BONES)
    assert d["cd_j2j"] == pytest.approx(s) and d["cd_j2b"] == pytest.approx(s) and d["cd_b2b"] == pytest.approx(s)


def test_in_plane_shift_counts_distance_to_bones_not_joints():
    # shift by s = 0.01 along x: every joint is s from its twin (J2J = s), but J2B sees the bones:
    # pred joints (s,0), (s,0.1), (0.1+s,0.1) lie s, 0, s from the GT bone samples;
    # GT joints (0,0), (0,0.1), (0.1,0.1) lie s, s, 0 from the predicted ones -> J2B = 2s/3
    s = 0.01
    d = skeleton_distances(JOINTS + [s, 0, 0], BONES, JOINTS, BONES)
    assert d["cd_j2j"] == pytest.approx(s)
    assert d["cd_j2b"] == pytest.approx(2 * s / 3)


def test_chamfer_is_half_the_two_one_way_means():
    a = np.array([[0.0, 0, 0]])
    b = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    assert chamfer(a, b) == pytest.approx(0.5 * (0.0 + 0.5))


def test_a_skeleton_without_bones_is_refused():
    with pytest.raises(ValueError):
        skeleton_distances(JOINTS[:1], np.zeros((0, 2), int), JOINTS, BONES)


def test_prediction_filter_zeroes_small_weights_then_renormalises():
    pred = np.array([[0.5, 0.42, 0.07, 0.0005], [0.9, 0.1, 0.0, 0.0]])
    w = filter_prediction(pred)
    # row 0: 0.0005 < 1e-3 and 0.07 < 0.15 * 0.5 go; row 1: 0.1 < 0.15 * 0.9 goes
    assert np.allclose(w[0], [0.5 / 0.92, 0.42 / 0.92, 0, 0], atol=1e-9)
    assert np.allclose(w[1], [1, 0, 0, 0], atol=1e-9)
    # the ModelsResource threshold 0.35 also removes 0.1 / 0.9 and keeps 0.42 / 0.5
    assert np.allclose(filter_prediction(pred, 0.35)[0], [0.5 / 0.92, 0.42 / 0.92, 0, 0], atol=1e-9)
    assert filter_prediction([[0.5, 0.16]], 0.35)[0, 1] == 0.0


def test_skin_scores_precision_recall_l1_on_a_known_case():
    gt = np.array([[1.0, 0.0, 0.0], [0.5, 0.5, 0.0], [0.0, 0.0, 1.0]])
    pred = np.array([[0.6, 0.4, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    s = skin_scores(pred, gt)
    # predicted nonzeros: 2 + 1 + 1 = 4, of which 3 hit GT nonzeros; GT nonzeros: 1 + 2 + 1 = 4
    assert s["precision"] == pytest.approx(3 / 4) and s["recall"] == pytest.approx(3 / 4)
    # per-vertex L1: 0.8, 1.0, 0.0 -> mean 0.6
    assert s["l1"] == pytest.approx(0.6, abs=1e-9)
    assert skin_scores(gt, gt) == {"precision": 1.0, "recall": 1.0, "l1": pytest.approx(0.0, abs=1e-9)}


def test_vertices_whose_gt_does_not_sum_to_one_are_not_scored():
    gt = np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 0.985]])  # row 1 unrigged, row 2 off by 0.015
    pred = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0]])
    s = skin_scores(pred, gt)
    assert s == {"precision": 1.0, "recall": 1.0, "l1": pytest.approx(0.0, abs=1e-9)}


def _two_bone_rig(weights):
    return Rig([[0, 0, 0], [0, 0.2, 0], [0, 0.4, 0]], [-1, 0, 1], ["a", "b", "c"], weights)


def test_deformation_error_is_zero_for_the_gt_and_grows_with_wrong_weights():
    verts = np.array([[0.05, y, 0.0] for y in np.linspace(0, 0.4, 9)])
    gt = np.zeros((9, 3), np.float32)
    gt[:5, 0], gt[5:, 1] = 1.0, 1.0
    rig = _two_bone_rig(gt)
    assert deformation_error(verts, gt, rig) == pytest.approx(0.0, abs=1e-7)
    wrong = np.zeros_like(gt)
    wrong[:, 2] = 1.0
    err = deformation_error(verts, wrong, rig)
    assert err > 1e-3
    assert err == deformation_error(verts, wrong, rig)  # seeded poses
