"""Skeleton network (tiny configs): shapes, KV cache = no cache, grammar validity under random logits, overfit one
sample, end-to-end Rig in the mesh frame, checkpoint loading."""
import numpy as np
import pytest
import torch
import trimesh

from services.skeleton.generate import _greedy, allowed_tokens, decode, generate_rig, shape_input, tokens_to_skeleton
from services.skeleton.model import SkeletonModel, SkeletonModelConfig
from services.skeleton.ordering import build_sequence, canonicalize
from services.geometry.surface_samples import farthest_point_indices
from services.skeleton.shape_encoder import ShapeEncoder, ShapeEncoderConfig, to_encoder_frame
from services.skeleton.tokenizer import BOS, EOS, OFFSET, VOCAB_SIZE, decode_joints

torch.set_num_threads(1)


def tiny(max_joints=8, **kw) -> SkeletonModel:
    torch.manual_seed(0)
    enc = ShapeEncoderConfig(width=32, heads=2, num_latents=8, self_layers=1, embed_dim=8, decoder_layers=1)
    return SkeletonModel(SkeletonModelConfig(encoder=enc, d_model=32, n_layers=2, n_heads=2, d_ff=64,
                                             max_joints=max_joints, **kw)).eval()


def cloud(n=256, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.uniform(-0.5, 0.5, (n, 3))
    nrm = rng.normal(size=(n, 3))
    return np.concatenate([p, nrm / np.linalg.norm(nrm, axis=1, keepdims=True)], 1).astype(np.float32)


def test_shape_encoder_shapes_and_official_config():
    enc = ShapeEncoder(ShapeEncoderConfig(width=32, heads=2, num_latents=16, self_layers=1, decoder_layers=1))
    pts = torch.rand(2, 100, 3) * 2 - 1
    out = enc(pts, torch.nn.functional.normalize(torch.randn(2, 100, 3), dim=-1))
    assert out.shape == (2, 17, 32) and enc.num_tokens == 17
    assert ShapeEncoder().num_tokens == 257  # the default interface: (B, 257, D)
    off = ShapeEncoderConfig.official()
    assert (off.width, off.heads, off.num_latents, off.self_layers, off.decoder_layers, off.embed_dim) == \
        (768, 12, 256, 8, 16, 64)
    assert enc.fourier.out_dim == 51
    x = to_encoder_frame(torch.tensor([[0.0, 0, 0], [2, 1, 0]]))
    assert float(x.abs().max()) == pytest.approx(0.9995)


def test_point_queries_anchor_latents_to_the_input():
    """With point queries the latents differ between shapes from the first step; the CLS query stays learned."""
    cfg = ShapeEncoderConfig(width=32, heads=2, num_latents=16, self_layers=1, decoder_layers=1, point_queries=True)
    torch.manual_seed(0)
    enc = ShapeEncoder(cfg).eval()
    assert enc.query.shape == (1, 32) and enc.num_tokens == 17
    a, b = (torch.as_tensor(cloud(300, seed=s)) for s in (1, 2))
    with torch.no_grad():
        out = enc(torch.stack([a[:, :3], b[:, :3] * 0.5]), torch.stack([a[:, 3:], b[:, 3:]]))
    assert out.shape == (2, 17, 32)
    lat = out[:, 1:]
    assert (lat[0] - lat[1]).norm() > 0.1 * lat.norm()
    # anchors given by the caller (training passes the ones its bone targets use) are the ones used
    pts, nrm = a[None, :, :3], a[None, :, 3:]
    with torch.no_grad():
        default = enc(pts, nrm)
        assert torch.equal(enc(pts, nrm, farthest_point_indices(pts, 16)), default)
        assert not torch.allclose(enc(pts, nrm, torch.arange(16)[None]), default)
    # a checkpoint config without the key keeps the official (learned-query) layout
    assert ShapeEncoderConfig(**{k: v for k, v in cfg.to_dict().items() if k != "point_queries"}).point_queries is False


def test_opt350m_shape():
    c = SkeletonModelConfig.opt350m()
    assert (c.n_layers, c.d_model, c.n_heads, c.d_ff, c.post_ln, c.activation) == (24, 1024, 16, 4096, True, "relu")
    assert c.max_len == 663 and c.dropout == 0.1
    assert (c.cond_head_proj, c.tie_head, c.pos_offset) == (True, True, 2)  # trained in the official layout


@pytest.mark.parametrize("post_ln", [False, True])
def test_kv_cache_equals_no_cache(post_ln):
    model = tiny(post_ln=post_ln, activation="relu" if post_ln else "gelu")
    with torch.no_grad():
        shape = model.encode(*shape_input(cloud()))
        # sampling so the sequence is long and varied; same seed -> same draws when logits agree
        a = decode(model, shape, strategy="sample", seed=3, use_cache=True)
        b = decode(model, shape, strategy="sample", seed=3, use_cache=False)
        assert a == b
        # and the logits themselves agree position by position
        from services.skeleton.generate import _full, _prefill, _step
        logits, cache = _prefill(model, shape)
        seq = [BOS]
        for t, tok in enumerate(a[:-1], start=1):
            ref = _full(model, shape, torch.tensor([seq]))
            assert torch.allclose(logits, ref, atol=1e-5)
            seq.append(tok)
            logits, cache = _step(model, torch.tensor([tok]), t, cache)


def test_grammar_never_yields_an_invalid_tree_under_random_logits():
    rng = np.random.default_rng(0)
    for trial in range(300):
        cap = int(rng.integers(2, 12))
        out: list[int] = []
        while True:
            mask = allowed_tokens(out, cap)
            assert mask.any()
            logits = rng.normal(size=mask.shape) * 5
            if rng.random() < 0.3:
                logits[EOS] += 20  # push for early stops
            out.append(int(np.argmax(np.where(mask, logits, -np.inf))))
            if out[-1] == EOS:
                break
        joints, parents = decode_joints(out)
        assert 2 <= len(joints) <= cap and parents[0] == -1
        assert all(0 <= parents[j] < j for j in range(1, len(parents)))
        assert np.any(joints[1] != joints[0])
        pj, pp = tokens_to_skeleton(out)
        assert len(pj) >= 2 and pp[0] == -1 and all(0 <= pp[j] < j for j in range(1, len(pp)))


def test_grammar_forbids_duplicate_joints_even_when_the_logits_want_them():
    """A model that puts every joint in the same bins (an undertrained one does) still gets distinct joints."""
    rng = np.random.default_rng(1)
    cap = 20
    out: list[int] = []
    while True:
        mask = allowed_tokens(out, cap)
        logits = rng.normal(size=mask.shape)
        logits[OFFSET + 64] += 50  # every coordinate wants bin 64
        if len(out) < 4 * cap:
            logits[EOS] -= 100
        out.append(int(np.argmax(np.where(mask, logits, -np.inf))))
        if out[-1] == EOS:
            break
    joints, _ = decode_joints(out)
    assert len(joints) == cap
    assert len({tuple(j) for j in np.round(joints, 6)}) == cap


def test_greedy_stops_at_the_median_length_not_at_the_likeliest_token():
    """EOS at 0.3 against 100 bins sharing 0.7: a plain argmax would stop; greedy goes on to the likeliest bin, and
    stops at the next boundary that brings the chance of having stopped to 1/2 (1 - 0.7 * 0.7 = 0.51)."""
    def boundary(p_eos, best_bin):
        p = np.full(VOCAB_SIZE, 0.0)
        p[EOS], p[OFFSET:OFFSET + 100] = p_eos, (1 - p_eos) / 100
        p[best_bin] += 1e-3
        lg = torch.tensor(np.log(np.maximum(p, 1e-30)), dtype=torch.float32)
        return lg.masked_fill(torch.as_tensor(p == 0), float("-inf"))

    first = boundary(0.3, OFFSET + 7)
    assert int(first.argmax()) == EOS
    tok, survival = _greedy(first, 1.0)
    assert tok == OFFSET + 7 and survival == pytest.approx(0.7, abs=1e-3)
    assert _greedy(boundary(0.3, OFFSET + 9), survival)[0] == EOS
    assert _greedy(boundary(0.1, OFFSET + 9), survival)[0] == OFFSET + 9  # 1 - 0.7 * 0.9 < 1/2
    coord = torch.full((VOCAB_SIZE,), float("-inf"))
    coord[OFFSET + 3:OFFSET + 6] = torch.tensor([0.0, 2.0, 1.0])  # no EOS allowed: plain argmax, survival kept
    assert _greedy(coord, 0.6) == (OFFSET + 4, 0.6)
    only_eos = torch.full((VOCAB_SIZE,), float("-inf"))
    only_eos[EOS] = 0.0  # the joint cap: EOS is the one token allowed, whatever the survival
    assert _greedy(only_eos, 0.99)[0] == EOS


def test_random_model_generation_is_valid_with_all_strategies():
    model = tiny(max_joints=6)
    with torch.no_grad():
        model.head.weight.mul_(200)  # sharp random logits
        shape = model.encode(*shape_input(cloud()))
        for strategy in ("greedy", "sample", "beam"):
            tok = decode(model, shape, strategy=strategy, beams=3, seed=1)
            j, p = decode_joints(tok)
            assert tok[-1] == EOS and 2 <= len(j) <= 6 and p[0] == -1
            assert all(0 <= p[k] < k for k in range(1, len(p)))


def test_overfits_one_sample_and_generates_it():
    joints = np.array([[0.0, 0.0, 0.0], [0.0, 0.3, 0.0], [0.2, -0.3, 0.1], [-0.2, -0.3, 0.1]])
    parents = np.array([-1, 0, 0, 0])
    cj, cp = canonicalize(joints, parents)
    tok, ind, first = build_sequence(cj, cp)
    model = tiny(max_joints=8).train()
    pts = cloud(64)
    p, n = shape_input(pts)
    x = torch.tensor(tok)[None]
    i = torch.tensor(ind)[None]
    opt = torch.optim.Adam(model.parameters(), lr=5e-3)
    for _ in range(100):
        _, loss = model(p, n, x[:, :-1], i[:, :-1], torch.tensor([first]), x[:, 1:])
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.05
    model.eval()
    out = decode(model, model.encode(p, n))
    assert [BOS] + out == tok.tolist()


def test_generate_rig_is_valid_and_in_the_mesh_frame():
    model = tiny(max_joints=6)
    mesh = trimesh.creation.box(extents=(2.0, 4.0, 1.0))
    mesh.apply_translation((10.0, 0.0, -3.0))
    rig = generate_rig(model, mesh, max_joints=5)
    rig.validate()
    assert 2 <= rig.num_joints <= 5
    # decoded joints lie in the [-0.5, 0.5] evaluation cube: centre +- half the longest side (4) in the mesh frame
    assert np.all(np.abs(rig.joints - mesh.bounds.mean(axis=0)) <= 2.0 * 1.01)
    assert rig.joints[:, 0].mean() > 8.0  # not left at the origin


def test_checkpoint_round_trip(tmp_path):
    from services.skeleton.predict import load_model, predict_skeleton
    from services.skeleton.train import save_model

    model = tiny(max_joints=6)
    path = tmp_path / "skeleton-test" / "model.pt"
    path.parent.mkdir()
    save_model(model, path, {"note": "test"})
    loaded = load_model(path)
    assert loaded is load_model(path)  # cached
    for a, b in zip(model.state_dict().values(), loaded.state_dict().values()):
        assert torch.equal(a, b)
    rig = predict_skeleton(trimesh.creation.icosphere(2), path, max_joints=4)
    assert 2 <= rig.num_joints <= 4
