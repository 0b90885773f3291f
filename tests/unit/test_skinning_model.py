"""Skinning network (services.skinning.model), its data prep (predict) and training helpers (train): fast, tiny."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from services.rig.rig import Rig
from services.skinning.model import SkinConfig, SkinningNet
from services.skinning.predict import bone_coordinates, hop_distances, network_inputs, predict_weights, sparse_top_k

torch.set_num_threads(1)

TINY_ENCODER = dict(width=32, heads=4, num_latents=16, num_freqs=4, self_layers=1, embed_dim=8, decoder_layers=0)


def tiny(use_prior=True, **kw) -> SkinningNet:
    torch.manual_seed(0)
    cfg = SkinConfig(dim=32, heads=4, ff_mult=2, taja_dim=8, use_prior=use_prior, encoder=TINY_ENCODER, **kw)
    return SkinningNet(cfg).eval()


def chain(J: int) -> np.ndarray:
    return np.r_[-1, np.arange(J - 1)]


def inputs(N=64, J=5, B=1, seed=0):
    g = torch.Generator().manual_seed(seed)
    pts = torch.rand(B, N, 6, generator=g) - 0.5
    pts[..., 3:] = torch.nn.functional.normalize(pts[..., 3:], dim=-1)
    joints = (torch.rand(J, 3, generator=g) - 0.5).numpy()
    par = chain(J)
    bones = torch.as_tensor(bone_coordinates(joints, par))[None].repeat(B, 1, 1)
    dist = torch.as_tensor(hop_distances(par))[None].repeat(B, 1, 1)
    prior = torch.softmax(3 * torch.randn(B, N, J, generator=g), dim=-1)
    return pts, bones, dist, prior


def test_bone_coordinates_and_hops():
    j = np.array([[0, 0, 0], [0, 1, 0], [0, 2, 0], [1, 1, 0]], np.float32)
    par = np.array([-1, 0, 1, 1])
    b = bone_coordinates(j, par)
    assert b.shape == (4, 6)
    np.testing.assert_array_equal(b[0], [0, 0, 0, 0, 0, 0])  # the root repeats itself
    np.testing.assert_array_equal(b[2], [0, 1, 0, 0, 2, 0])
    d = hop_distances(par)
    np.testing.assert_array_equal(d, [[0, 1, 2, 2], [1, 0, 1, 1], [2, 1, 0, 2], [2, 1, 2, 0]])


def test_rows_sum_to_one_and_padding_is_masked():
    m = tiny()
    pts, bones, dist, prior = inputs(J=5)
    with torch.no_grad():
        ref = m(pts, bones, dist, prior=prior)
    assert ref.shape == (1, 64, 5)
    torch.testing.assert_close(ref.sum(-1), torch.ones(1, 64))
    # pad to 9 joints with garbage coordinates, distances and prior mass: padded columns are exactly 0 and the
    # valid ones are unchanged
    P = 9
    bones_p = torch.cat([bones, 5 * torch.randn(1, P - 5, 6)], 1)
    dist_p = torch.randint(0, 20, (1, P, P))
    dist_p[:, :5, :5] = dist
    prior_p = torch.cat([prior, torch.rand(1, 64, P - 5)], -1)
    mask = torch.tensor([[True] * 5 + [False] * (P - 5)])
    with torch.no_grad():
        out = m(pts, bones_p, dist_p, mask, prior=prior_p)
    assert torch.all(out[..., 5:] == 0)
    torch.testing.assert_close(out[..., :5], ref, atol=1e-5, rtol=1e-4)


def test_taja_bias_shape_and_values():
    m = tiny()
    taja = m.taja
    J = 6
    dist = torch.as_tensor(hop_distances(chain(J)))[None] * 3  # hops 0..15: 10+ clamp to bin 9
    mask = torch.tensor([[True, True, True, True, False, False]])
    bias = taja(dist, mask)
    assert bias.shape == (1, m.cfg.heads, J, J)
    assert torch.all(bias[0, :, 4:, :] == 0) and torch.all(bias[0, :, :, 4:] == 0)
    d = dist[0, :4, :4].clamp(0, 9)
    expected = (taja.to_heads(taja.embed(d)) * taja.scale).permute(2, 0, 1)
    torch.testing.assert_close(bias[0, :, :4, :4], expected)
    assert taja.scale.item() == pytest.approx(0.1)
    # distances beyond the last bin share it
    far = torch.tensor([[[0, 9], [12, 0]]])
    b2 = taja(far, torch.ones(1, 2, dtype=torch.bool))
    torch.testing.assert_close(b2[0, :, 0, 1], b2[0, :, 1, 0])


def test_permutation_equivariance():
    m = tiny()
    pts, bones, dist, prior = inputs(J=6)
    with torch.no_grad():
        ref = m(pts, bones, dist, prior=prior)
        # joints: permuting the joint order (bones, distances, prior columns) permutes the output columns
        perm = torch.tensor([3, 0, 5, 1, 4, 2])
        out = m(pts, bones[:, perm], dist[:, perm][:, :, perm], prior=prior[..., perm])
        torch.testing.assert_close(out, ref[..., perm], atol=1e-5, rtol=1e-4)
        # points: permuting the points permutes the rows (the shape encoder is order-invariant)
        pp = torch.randperm(64, generator=torch.Generator().manual_seed(1))
        out = m(pts[:, pp], bones, dist, prior=prior[:, pp])
        torch.testing.assert_close(out, ref[:, pp], atol=1e-5, rtol=1e-4)


def test_chunked_points_match_unchunked():
    m = tiny()
    pts, bones, dist, prior = inputs(N=100, J=4)
    with torch.no_grad():
        ref = m(pts, bones, dist, prior=prior)
        m.cfg.point_chunk = 32
        out = m(pts, bones, dist, prior=prior)
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-4)


def test_more_than_70_joints_and_the_limit():
    m = tiny(use_prior=False, max_joints=200)
    pts, bones, dist, _ = inputs(N=128, J=150)
    with torch.no_grad():
        w = m(pts, bones, dist)
    assert w.shape == (1, 128, 150)
    torch.testing.assert_close(w.sum(-1), torch.ones(1, 128))
    pts, bones, dist, _ = inputs(N=8, J=201)
    with pytest.raises(ValueError, match="max_joints=200"):
        m(pts, bones, dist)
    with pytest.raises(ValueError, match="prior"):
        tiny()(*inputs()[:3])


def test_overfits_a_tiny_sample():
    m = tiny(use_prior=False).train()
    pts, bones, dist, _ = inputs(N=48, J=4, seed=3)
    # target: each point belongs to the joint nearest to it, softened
    d = torch.cdist(pts[0, :, :3], bones[0, :, 3:])
    target = torch.softmax(-d / 0.05, dim=-1)[None]
    opt = torch.optim.AdamW(m.parameters(), lr=3e-3)
    first = None
    for _ in range(120):
        loss = m(pts, bones, dist, target=target)
        first = loss.item() if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    m.eval()
    with torch.no_grad():
        w = m(pts, bones, dist)
    assert loss.item() < 0.6 * first
    assert (w.argmax(-1) == target.argmax(-1)).float().mean() > 0.85


def test_sparse_top_k_roundtrip():
    from services.skinning.predict import dense_from_sparse

    W = np.array([[0.1, 0.6, 0.3], [1.0, 0, 0]])
    idx, val = sparse_top_k(W, 2)
    D = dense_from_sparse(idx, val, 3)
    np.testing.assert_allclose(D.sum(1), 1, atol=1e-3)
    assert D[0, 0] == 0 and D[0, 1] > D[0, 2]
    idx, val = sparse_top_k(W, 5)  # k > J pads with zeros
    np.testing.assert_allclose(dense_from_sparse(idx, val, 3), W / W.sum(1, keepdims=True), atol=1e-3)


def test_pose_augmentation_batch():
    from services.skinning.train import CachedShape, make_batch

    pts, bones, dist, prior = inputs(N=256, J=4)
    joints = bones[0, :, 3:].numpy()
    t_idx, t_val = sparse_top_k(prior[0].numpy(), 4)
    p_idx, p_val = sparse_top_k(prior[0].numpy(), 8)
    s = CachedShape(points=pts[0].numpy().astype(np.float16), joints=joints, parents=chain(4), t_idx=t_idx,
                    t_val=t_val, p_idx=p_idx, p_val=p_val, source="x")
    P, b, d, mask, pr, tg = make_batch([s, s], 64, np.random.default_rng(0), p_aug=1.0)
    assert P.shape == (2, 64, 6) and b.shape == (2, 4, 6) and tg.shape == (2, 64, 4)
    assert P[..., :3].abs().max() <= 0.5 + 1e-4  # re-normalised frame
    torch.testing.assert_close(P[..., 3:].norm(dim=-1), torch.ones(2, 64))
    torch.testing.assert_close(tg.sum(-1), torch.ones(2, 64), atol=2e-3, rtol=0)


def test_predict_weights_end_to_end(tmp_path):
    m = tiny()
    path = tmp_path / "model.pt"
    torch.save({"config": m.cfg.to_dict(), "model": m.state_dict(), "post": {"k": 3}}, path)
    mesh = trimesh.creation.cylinder(radius=0.1, height=1.0, sections=12)
    mesh = mesh.subdivide().subdivide()
    rig = Rig(np.array([[0, 0, -0.45], [0, 0, 0], [0, 0, 0.45]], np.float32), np.array([-1, 0, 1]),
              ["a", "b", "c"])
    W = predict_weights(mesh, rig, path)
    assert W.shape == (len(mesh.vertices), 3)
    np.testing.assert_allclose(W.sum(1), 1, atol=1e-5)
    assert W.dtype == np.float32 and np.all(W >= 0)

    # prior_blend: the network's vertex weights blended with the heat prior the network reads, before the threshold
    # (a network blind to its prior, so that the two differ)
    m.prior_gain.data.zero_()
    path = tmp_path / "blind.pt"
    torch.save({"config": m.cfg.to_dict(), "model": m.state_dict(), "post": {"k": 3}}, path)
    net, heat, half = (predict_weights(mesh, rig, path, post={"relative": 0.0, "prior_blend": b}) for b in (0, 1, 0.5))
    np.testing.assert_allclose(heat, network_inputs(mesh, rig, True).vertex_prior, atol=1e-5)
    np.testing.assert_allclose(half, (net + heat) / 2, atol=1e-5)
    assert np.abs(net - heat).max() > 0.1  # the blend is not a no-op on this untrained network


def test_tune_post_scores_the_blend_with_the_prior(tmp_path):
    from services.skinning.train import tune_post

    fixture = Path(__file__).resolve().parents[1] / "fixtures" / "quaternius" / "Lever.glb"
    grid = [{"k": 3, "smooth": False, "relative": 0.15, "prior_blend": b} for b in (0.0, 1.0)]
    scores = []
    for gain, name in ((0.0, "blind.pt"), (1.0, "prior.pt")):  # two networks that differ, one prior
        m = tiny()
        m.prior_gain.data.fill_(gain)
        torch.save({"config": m.cfg.to_dict(), "model": m.state_dict()}, tmp_path / name)
        out = tune_post(tmp_path / name, fixture, split=None, grid=grid, log=lambda *_: None)
        assert sorted(r["l1"] for r in out) == [r["l1"] for r in out]  # best first
        scores.append({r["post"]["prior_blend"]: r for r in out})
    assert scores[0][1.0]["l1"] == pytest.approx(scores[1][1.0]["l1"], abs=1e-9)  # blend 1: the prior alone
    assert abs(scores[0][0.0]["l1"] - scores[1][0.0]["l1"]) > 1e-3  # blend 0: each network's own weights
