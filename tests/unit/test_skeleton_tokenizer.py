"""Skeleton tokens and orders: official vocabulary, round trips, BFS order, indicators, eq. (4) schedule."""
import numpy as np
import pytest

from services.skeleton.ordering import (build_sequence, canonical_indicators, canonicalize, hierarchical_order,
                                        random_group_order, shuffle_probability)
from services.skeleton.tokenizer import (BOS, EOS, N_BINS, OFFSET, PAD, VOCAB_SIZE, TokenError, decode_bones,
                                         decode_joints, dequantize, encode_bones, encode_joints, quantize)


def _tree():
    # root, two children, one grandchild; not in canonical order on purpose
    joints = np.array([[0.3, 0.1, 0.2], [0.0, 0.0, 0.0], [-0.2, 0.3, -0.1], [0.1, -0.4, 0.4]])
    parents = np.array([1, -1, 1, 0])
    return joints, parents


def test_vocabulary_matches_the_official_one():
    assert (BOS, EOS, PAD, OFFSET, N_BINS, VOCAB_SIZE) == (0, 1, 2, 3, 128, 131)


def test_quantize_decodes_at_bin_centres_within_half_a_bin():
    c = np.random.default_rng(0).uniform(-0.5, 0.5, (200, 3))
    q = quantize(c)
    assert q.min() >= 0 and q.max() <= 127
    assert np.abs(dequantize(q) - c).max() <= 0.5 / N_BINS + 1e-12
    assert np.allclose(dequantize(q, centre=False), q / 128 - 0.5)
    assert quantize([[-0.7, 0.5, 0.9]]).tolist() == [[0, 127, 127]]


def test_joint_tokens_round_trip():
    joints, parents = _tree()
    cj, cp = canonicalize(joints, parents)
    tok = encode_joints(cj, cp)
    assert tok[0] == BOS and tok[-1] == EOS and len(tok) == 4 * 4 + 2
    assert tok[4] == OFFSET  # root parent value 0
    dj, dp = decode_joints(tok)
    assert dp.tolist() == cp.tolist()
    assert np.abs(dj - cj).max() <= 0.5 / N_BINS + 1e-9
    # trailing padding is ignored
    assert decode_joints(np.concatenate([tok, [PAD, PAD]]))[1].tolist() == cp.tolist()


def test_decode_rejects_malformed_sequences():
    with pytest.raises(TokenError):
        decode_joints([BOS, 10, 11, 12, EOS])
    with pytest.raises(TokenError):
        decode_joints([BOS, 10, 11, 12, OFFSET + 5, EOS])  # parent 4 of a 1-joint sequence
    with pytest.raises(TokenError):
        decode_joints([BOS, 10, BOS, 12, OFFSET, EOS])


def test_bone_tokens_round_trip():
    joints, parents = _tree()
    tok = encode_bones(joints, parents)
    assert len(tok) == 6 * 3 + 2
    dj, bones = decode_bones(tok)
    assert len(dj) == 4 and len(bones) == 3
    ends = {tuple(quantize(dj[b]).ravel()) for b in bones}
    q = quantize(joints)
    assert ends == {tuple(np.concatenate([q[p], q[c]])) for c, p in enumerate(parents) if p >= 0}


def test_hierarchical_order_is_bfs_with_zyx_sort_per_level():
    joints, parents = _tree()
    order = hierarchical_order(joints, parents)
    assert order[0] == 1  # root first
    assert sorted(order[1:3].tolist()) == [0, 2] and order[3] == 3  # level 1 before level 2
    assert order[1:3].tolist() == [2, 0]  # level 1 sorted by z: -0.1 before 0.2
    cj, cp = canonicalize(joints, parents)
    assert cp[0] == -1 and all(0 <= cp[j] < j for j in range(1, len(cp)))


def test_order_randomisation_with_target_aware_indicators():
    joints, parents = _tree()
    cj, cp = canonicalize(joints, parents)
    tok, ind, first = build_sequence(cj, cp)
    assert first == 0 and ind[0] == -1 and ind[-1] == -1
    assert ind[1:-1].tolist() == [1] * 4 + [2] * 4 + [3] * 4 + [4] * 4
    assert np.array_equal(ind[:-1], canonical_indicators(len(tok) - 1))
    perm = np.array([2, 0, 3, 1])
    tok2, ind2, first2 = build_sequence(cj, cp, perm)
    assert first2 == 2
    assert ind2[1:-1].tolist() == [0] * 4 + [3] * 4 + [1] * 4 + [4] * 4
    groups = tok2[1:-1].reshape(4, 4)
    assert np.array_equal(groups, tok[1:-1].reshape(4, 4)[perm])  # groups move whole, parents stay canonical
    rng = np.random.default_rng(0)
    assert random_group_order(5, rng, 0.0).tolist() == [0, 1, 2, 3, 4]
    assert sorted(random_group_order(5, rng, 1.0).tolist()) == [0, 1, 2, 3, 4]


def test_annealing_schedule_is_eq4():
    assert shuffle_probability(0.0) == 1.0 and shuffle_probability(0.5) == 1.0
    assert shuffle_probability(0.625) == pytest.approx(0.5)
    assert shuffle_probability(0.75) == 0.0 and shuffle_probability(1.0) == 0.0
