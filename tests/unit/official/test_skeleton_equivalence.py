"""The official Puppeteer skeleton checkpoint layout runs on our model code and reproduces the official numbers.

The tiny official SkeletonGPT (tests/fixtures/puppeteer_compat, copied from shared/reference/puppeteer_compat) goes
through the same loader a user's ``puppeteer_skeleton_w_diverse_pose.pth`` goes through; every intermediate the
reference recorded is reproduced in float32 within 1e-5, token ids and index arrays exactly, the rig text byte for
byte."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from services.official.michelangelo import CheckpointError, load_shape_encoder, map_michelangelo
from services.official.skeleton import (decode_official, denormalize, generate_official, load_official_skeleton,
                                        official_skeleton, pc_frame, postprocess_official, preprocess_mesh, rig_text,
                                        teacher_forced_logits)
from tests.unit.official import ATOL, FIX

TINY = FIX / "tiny" / "tiny_skeleton.pth"


@pytest.fixture(scope="module")
def z():
    return np.load(FIX / "skeleton_vectors.npz")


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return load_official_skeleton(TINY)


@pytest.fixture(scope="module")
def pc(z):
    return torch.as_tensor(z["pc_normal"])[None]


def close(a, b, atol=ATOL):
    a = a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else np.asarray(a)
    b = np.asarray(b)
    assert a.shape == b.shape, (a.shape, b.shape)
    err = float(np.abs(a.astype(np.float64) - b.astype(np.float64)).max())
    assert err <= atol, f"max abs diff {err:.3g} > {atol}"


def test_loaded_config_is_the_tiny_official_one(model):
    c = model.cfg
    assert (c.d_model, c.n_layers, c.n_heads, c.d_ff, c.max_joints, c.indicator_rows) == (64, 2, 4, 128, 101, 101)
    assert (c.encoder.width, c.encoder.heads, c.encoder.self_layers, c.encoder.decoder_layers,
            c.encoder.embed_dim, c.encoder.num_latents) == (48, 4, 2, 2, 32, 256)
    assert c.post_ln and c.activation == "relu" and c.pos_offset == 2 and c.tie_head and c.cond_head_proj
    assert model.head.weight is model.tok_emb.weight and model.pos_emb.weight.shape[0] == 665
    assert not model.training


def test_michelangelo_stages(model, pc, z):
    with torch.no_grad():
        lat = model.encoder.encode_latents(pc[..., :3], pc[..., 3:])
        close(lat[0], z["mich_encode_latents"])
        mode = model.encoder.kl_mode(lat[:, 1:])
        close(mode[0], z["mich_kl_mode"])
        close(model.encoder.decode_latents(mode)[0], z["mich_decoded_latents"])


def test_shapevae_ckpt_maps_to_the_same_encoder(model):
    """tiny_shapevae-256.ckpt ('state_dict', no prefix) holds the same Michelangelo weights as the .pth."""
    sd = torch.load(FIX / "tiny" / "tiny_shapevae-256.ckpt", map_location="cpu", weights_only=True)["state_dict"]
    enc = load_shape_encoder(sd, "")
    ours = model.encoder.state_dict()
    assert set(enc.state_dict()) == set(ours)
    assert all(torch.equal(v, ours[k]) for k, v in enc.state_dict().items())
    # the 'point_encoder.model.shape_model.' spelling of the prefix is accepted too
    pth = torch.load(TINY, map_location="cpu", weights_only=True)["model"]
    mapped = map_michelangelo(pth, "point_encoder.model.shape_model.")
    assert all(torch.equal(v, ours[k]) for k, v in mapped.items())


def test_condition_tokens_and_prefix(model, pc, z):
    with torch.no_grad():
        shape = model.encode(pc[..., :3], pc[..., 3:])
        cond = model.cond_tokens(shape)[0]
        close(cond, z["cond_tokens"])
        close(cond + model.indicator[0], z["prefix_embeds"])  # the inputs_embeds handed to HF generate
        close(model.indicator[1 + torch.arange(400) // 4], z["target_pos_embed_expanded"], 0)


def test_prefill_and_teacher_forced_logits(model, z):
    prefill, tf = teacher_forced_logits(model, z["pc_normal"], z["tf_tokens"])
    close(prefill, z["prefill_logits_all"])
    close(tf, z["tf_logits"])
    _, alt = teacher_forced_logits(model, z["pc_normal"], z["tf_alt_tokens"])  # random tokens: not memorised
    close(alt, z["tf_alt_logits"])


def test_greedy_generation_matches_hf(model, z):
    tokens, logits = generate_official(model, z["pc_normal"], return_logits=True)
    assert np.array_equal(tokens, z["gen_tokens"])
    close(logits, z["gen_logits_hf"])
    assert np.array_equal(generate_official(model, z["pc_normal"], use_cache=False), z["gen_tokens"])
    # the grammar mask + deterministic root on top: this sequence is already valid, so it is unchanged
    assert np.array_equal(generate_official(model, z["pc_normal"], grammar=True), z["gen_tokens"])


def test_max_new_tokens_caps_generation(model, z):
    assert np.array_equal(generate_official(model, z["pc_normal"], max_new_tokens=9), z["gen_tokens"][:9])


def test_decode_postprocess_denormalize_and_rig_text(z):
    joints, parents = decode_official(z["gen_tokens"])
    close(joints, z["joints_decoded"], 0)
    assert np.array_equal(parents, z["parents_decoded"])
    child = np.nonzero(parents >= 0)[0]
    bones = np.stack([joints[parents[child]], joints[child]], 1).astype(np.float16)
    assert np.array_equal(bones, z["gen_bones_fp16"])
    pj, pb, root = postprocess_official(joints, parents)
    close(pj, z["pp_joints"], 0)
    assert np.array_equal(pb, z["pp_bones"]) and root == int(z["rig_root_index"])
    rj = denormalize(pj, z["transform_params"])
    close(rj, z["rig_joints_mesh_frame"], 0)
    meta = json.loads((FIX / "meta.json").read_text())
    expected = next(v for k, v in meta.items() if k.startswith("skeleton_rig_txt"))
    assert rig_text(rj, pb, root) == expected


def test_point_cloud_frame_of_the_reference_input(z):
    """transform_params[4:8] (pc_center, pc_scale = longest side + 1e-5) follow from pc_normal."""
    pc = z["pc_normal"]
    assert np.abs(pc[:, :3]).max() == pytest.approx(0.9995, abs=1e-3)
    assert np.array_equal(pc.astype(np.float16).astype(np.float32), pc)
    close(pc_frame(pc[:, :3]), z["transform_params"][4:8], 1e-6)


def test_preprocess_mesh(z):
    mesh = trimesh.Trimesh(z["mesh_vertices"], z["mesh_faces"], process=False)
    pc, params = preprocess_mesh(mesh, num_points=2048, seed=7)
    assert pc.shape == (2048, 6) and pc.dtype == np.float32 and params.shape == (8,)
    assert np.array_equal(pc.astype(np.float16).astype(np.float32), pc)
    assert np.abs(pc[:, :3]).max() == pytest.approx(0.9995, abs=1e-3)
    assert np.array_equal(params[:4].astype(np.float16).astype(np.float32), params[:4])  # fp16, as the reference
    assert np.allclose(np.linalg.norm(pc[:, 3:], axis=1), 1, atol=2e-3)
    back = pc[:, :3] / params[3] + params[:3]  # the documented inverse lands on the surface
    assert np.abs(trimesh.proximity.closest_point(mesh, back[:64])[1]).max() < 1e-2


def test_marching_cubes_remesh_keeps_one_closed_outer_shell_with_outward_normals():
    from services.official.skeleton import marching_cubes_remesh
    box = trimesh.creation.box((1.0, 2.0, 0.5))
    inner = trimesh.creation.box((0.3, 0.3, 0.3)).apply_translation((0, 0.2, 0))
    mc = marching_cubes_remesh(trimesh.util.concatenate([box, inner]), resolution=48, samples=20_000)
    assert mc.is_watertight and len(mc.split()) == 1  # the inner shell is gone
    offset = (2 / 48) / 0.95  # the iso level, in the mesh frame (longest side 2 -> 1.9)
    assert np.allclose(mc.extents, box.extents + 2 * offset, atol=0.05)
    outward = np.einsum("ij,ij->i", mc.face_normals, mc.triangles_center - mc.bounds.mean(0))
    assert (outward > 0).mean() > 0.99


def test_official_skeleton_on_the_mesh_is_a_valid_rig(model, z):
    mesh = trimesh.Trimesh(z["mesh_vertices"], z["mesh_faces"], process=False)
    for grammar in (False, True):
        rig = official_skeleton(mesh, model, grammar=grammar, seed=7)
        assert rig.num_joints >= 1 and rig.meta["skeleton_method"] == "official"
        # the fitted tiny model reproduces its designed skeleton from this mesh's own samples (no marching cubes
        # here, so the cloud differs from the reference input): every joint lies near a reference rig joint
        ref = z["rig_joints_mesh_frame"]
        near = np.linalg.norm(rig.joints[:, None] - ref[None], axis=-1).min(1)
        assert near.max() < 0.02 * np.ptp(mesh.vertices, axis=0).max(), near.max()
        assert np.allclose(rig.joints[0], ref[int(z["rig_root_index"])], atol=0.01)


def test_heads_override_gives_the_same_model(model, z):
    m = load_official_skeleton(TINY, heads=(4, 4))
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in m.state_dict().items())
    other = load_official_skeleton(TINY, heads=(2, 8))  # wrong heads load (shapes allow it) but compute otherwise
    _, tf = teacher_forced_logits(other, z["pc_normal"], z["tf_tokens"][:5])
    assert np.abs(tf - z["tf_logits"][:5]).max() > 1e-3


# -- the loader is strict and names the offending key ------------------------------------------------------------
def _pkg():
    return {"model": dict(torch.load(TINY, map_location="cpu", weights_only=True)["model"])}


@pytest.mark.parametrize("key", ["transformer.model.decoder.layers.1.fc2.bias", "cond_head_proj.weight",
                                 "point_encoder.model.shape_model.encoder.self_attn.resblocks.1.attn.c_qkv.weight",
                                 "point_encoder.model.shape_model.geo_decoder.output_proj.bias",
                                 "point_encoder.model.shape_projection", "transformer.lm_head.weight"])
def test_missing_key_is_named(key):
    pkg = _pkg()
    del pkg["model"][key]
    with pytest.raises(CheckpointError, match=f"missing key '{key}'"):
        load_official_skeleton(pkg)


@pytest.mark.parametrize("key", ["transformer.model.decoder.extra.weight", "point_encoder.model.extra",
                                 "cond_proj2.weight"])
def test_unexpected_key_is_named(key):
    pkg = _pkg()
    pkg["model"][key] = torch.zeros(3)
    with pytest.raises(CheckpointError, match=f"unexpected key '{key}'"):
        load_official_skeleton(pkg)


@pytest.mark.parametrize("key", ["transformer.model.decoder.layers.0.self_attn.q_proj.weight", "cond_proj.bias",
                                 "point_encoder.model.shape_model.encoder.cross_attn.attn.c_kv.weight",
                                 "point_encoder.model.shape_model.geo_decoder.query_proj.weight"])
def test_wrong_shape_is_named(key):
    pkg = _pkg()
    t = pkg["model"][key]
    pkg["model"][key] = torch.zeros(t.shape[0] + 1, *t.shape[1:])
    with pytest.raises(CheckpointError, match=f"'{key}': shape"):
        load_official_skeleton(pkg)


def test_untied_lm_head_and_wrong_layout_are_errors(tmp_path):
    pkg = _pkg()
    pkg["model"]["transformer.lm_head.weight"] = pkg["model"]["transformer.lm_head.weight"] + 1
    with pytest.raises(CheckpointError, match="transformer.lm_head.weight"):
        load_official_skeleton(pkg)
    path = tmp_path / "bare.pth"
    torch.save(_pkg()["model"], path)  # a bare state dict, not {'model': ...}
    with pytest.raises(CheckpointError, match="'model'"):
        load_official_skeleton(path)


def test_our_own_checkpoint_keeps_the_defaults():
    """The official options default to our models' behaviour: the shipped checkpoint loads strictly with none of
    them on, and a config saved before the newer options existed loads with them off."""
    from services.skeleton.model import SkeletonModel, SkeletonModelConfig
    from services.skeleton.predict import default_checkpoint
    ckpt = torch.load(default_checkpoint(), map_location="cpu", weights_only=False)
    cfg = SkeletonModelConfig.from_dict(ckpt["config"])
    assert (cfg.cond_head_proj, cfg.tie_head, cfg.pos_offset, cfg.indicator_rows) == (False, False, 0, 0)
    m = SkeletonModel(cfg)
    m.load_state_dict(ckpt["state_dict"], strict=True)
    assert m.cond_head_proj is None and m.head.weight is not m.tok_emb.weight
    assert m.indicator.shape[0] == cfg.max_joints + 1 and m.pos_emb.weight.shape[0] == cfg.max_len
    old = dict(ckpt["config"], encoder={k: v for k, v in ckpt["config"]["encoder"].items() if k != "point_queries"})
    for key in ("cond_norm", "bone_head"):
        old.pop(key, None)
    legacy = SkeletonModelConfig.from_dict(old)
    assert (legacy.cond_norm, legacy.bone_head, legacy.encoder.point_queries) == (False, False, False)
