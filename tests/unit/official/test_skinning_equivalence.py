"""The official Puppeteer skinning checkpoint layout runs on our SkinningNet and reproduces the official numbers.

The tiny official SkinningNetStacked (tests/fixtures/puppeteer_compat/tiny/tiny_skin_depth1.pth, copied from
shared/reference/puppeteer_compat) goes through ``load_official_skin``, the loader a user's
``puppeteer_skin_w_diverse_pose_depth1.pth`` goes through. Case A (fixed random PartField features, cast to f32)
reproduces every recorded intermediate and the post-processed vertex weights in float32 within 1e-5; the shape
tokens come out of our ShapeEncoder through the Michelangelo mapping. Case B (the tiny PartField inside): the head
reproduces ``B_weights`` from the reference PartField features, and with our PartField computing them (max abs diff
3.8e-6; the features themselves: tests/unit/official/test_partfield.py)."""
from __future__ import annotations


import numpy as np
import pytest
import torch

from services.official.skinning import load_official_skin, official_point_weights, official_vertex_weights
from tests.unit.official import ATOL, FIX

TINY = FIX / "tiny" / "tiny_skin_depth1.pth"


@pytest.fixture(scope="module")
def z():
    return np.load(FIX / "skinning_vectors.npz")


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return load_official_skin(TINY)


def t(z, k):
    return torch.as_tensor(np.asarray(z[k]))[None]


def close(a, b, atol=ATOL):
    a = a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else np.asarray(a)
    b = np.asarray(b)
    assert a.shape == b.shape, (a.shape, b.shape)
    err = float(np.abs(a.astype(np.float64) - b.astype(np.float64)).max())
    assert err <= atol, f"max abs diff {err:.3g} > {atol}"


@pytest.fixture(scope="module")
def case_a(model, z):
    trace: dict = {}
    with torch.no_grad():
        w = model(t(z, "sample_points"), t(z, "bone_coor"), t(z, "graph_dist"), t(z, "valid_mask"),
                  part_feats=t(z, "partfield_feats_random").float(), shape=t(z, "shape_tokens"), trace=trace)
    return w, trace


def test_loaded_config_is_the_tiny_official_one(model):
    c = model.cfg
    assert (c.dim, c.heads, c.dim_head, c.ff_mult, c.depth, c.taja_bins, c.slots, c.part_dim) == \
        (48, 4, 16, 4, 1, 10, 70, 448)
    assert c.official_layout and c.padded_slots and not c.use_prior
    assert (c.encoder["width"], c.encoder["heads"], c.encoder["self_layers"], c.encoder["decoder_layers"]) == \
        (48, 4, 2, 2)
    assert c.partfield["z_channels"] == 32 and c.partfield["transformer_dim"] == 32
    assert model.sim_scale.item() == 60.0 and model.blocks[0].taja.scale.item() == 1.5
    assert not model.training


def test_point_and_joint_inputs(case_a, z):
    _, tr = case_a
    close(tr["point_in"][0], z["A_point_in"])   # proj(feats) + point_embed_pe(sample_points)
    close(tr["joint_in"][0], z["A_joint_in"])   # skeleton_condition(bone_coor), padded rows included


def test_taja_bias(case_a, z):
    _, tr = case_a
    close(tr["block0_taja_bias"][0].permute(1, 2, 0), z["A_taja_bias"])


def test_block_outputs(case_a, z):
    _, tr = case_a
    close(tr["block0_points"][0], z["A_block_point_out"])
    close(tr["block0_joints"][0], z["A_block_joint_out"])  # padded joint rows too (they feed the 70-way softmax)


def test_case_a_weights_softmax_over_all_70_slots(case_a, z):
    w, _ = case_a
    close(w[0], z["A_weights"])
    assert float(w[0, :, ~torch.as_tensor(z["valid_mask"])].sum()) > 0  # padded slots are not masked


def test_case_a_vertex_weights_post_processing(z):
    W = official_vertex_weights(z["A_weights"], z["sample_points"][:, :3], z["vertices"], z["valid_mask"],
                                z["edges"], post_filter=True)
    close(W, z["A_vertex_weights"])
    np.testing.assert_allclose(W.sum(1), 1, atol=1e-5)


def test_shape_tokens_through_the_michelangelo_mapping(model, z):
    with torch.no_grad():
        close(model.shape_tokens(None, t(z, "pc_w_norm"))[0], z["shape_tokens"])


def test_case_a_end_to_end_with_our_encoder(model, z):
    """The shape tokens computed (not given): the whole network minus PartField."""
    with torch.no_grad():
        w = model(t(z, "sample_points"), t(z, "bone_coor"), t(z, "graph_dist"), t(z, "valid_mask"),
                  part_feats=t(z, "partfield_feats_random").float(), encoder_points=t(z, "pc_w_norm"))
    close(w[0], z["A_weights"])


def test_case_b_weights_from_the_reference_partfield_features(model, z):
    """B_weights = the head on B_partfield_feats (the PartField output recorded by the official run)."""
    with torch.no_grad():
        w = model(t(z, "sample_points"), t(z, "bone_coor"), t(z, "graph_dist"), t(z, "valid_mask"),
                  part_feats=t(z, "B_partfield_feats"), encoder_points=t(z, "pc_w_norm"))
    close(w[0], z["B_weights"])


def test_case_b_weights_with_partfield_inside(model, z):
    inputs = {k: z[k] for k in ("sample_points", "bone_coor", "graph_dist", "valid_mask", "pc_w_norm")}
    close(official_point_weights(model, inputs), z["B_weights"])


# -- SkinData generate-mode preprocessing and the mesh-level entry point -------------------------------------------

def test_bone_coordinates_and_graph_distances_match_the_reference(z):
    from services.official.skinning import bone_and_graph

    valid = z["valid_mask"]
    J = int(valid.sum())
    bone = z["bone_coor"]
    joints = bone[:J, 3:]
    # the parent is the joint at the bone's first endpoint; the root's parent is itself
    parents = np.array([int(np.flatnonzero((joints == bone[j, :3]).all(1))[0]) for j in range(J)])
    parents[parents == np.arange(J)] = -1
    assert (parents == -1).sum() == 1
    b, d, v = bone_and_graph(joints, parents, 70)
    np.testing.assert_array_equal(b, bone)
    np.testing.assert_array_equal(d, z["graph_dist"])
    np.testing.assert_array_equal(v, valid)


def test_point_inputs_frames():
    from services.official.skinning import official_point_inputs

    rng = np.random.default_rng(0)
    samples = rng.normal(size=(500, 3)) * [1.0, 2.0, 0.5] + 3.0
    normals = rng.normal(size=(500, 3))
    verts = samples[:100] * 1.01
    joints = np.array([[3.0, 3.0, 3.0], [3.0, 9.0, 3.0]])
    out = official_point_inputs(samples, normals, verts, joints, np.array([-1, 0]), query_num=200, seed=1)
    sp, pw = out["sample_points"], out["pc_w_norm"]
    assert sp.shape == (200, 6) and pw.shape == (500, 6)
    assert np.abs(sp[:, :3]).max() <= 0.5 and np.isclose(np.abs(pw[:, :3]).max(), 0.9995, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(pw[:, 3:], axis=1), 1, atol=1e-5)
    assert out["bone_coor"].shape == (70, 6) and np.abs(out["bone_coor"]).max() <= 0.5  # joints clipped
    assert out["graph_dist"][0, 1] == 1 and out["graph_dist"][5, 5] == 999 and out["valid_mask"].sum() == 2


def _capsule_rig():
    import trimesh

    from services.rig.rig import Rig
    mesh = trimesh.creation.capsule(height=2.0, radius=0.3, count=[12, 12])
    J = 5
    joints = np.stack([np.zeros(J), np.zeros(J), np.linspace(-1.0, 1.0, J)], 1)
    return mesh, Rig(joints, np.r_[-1, np.arange(J - 1)], [f"j{i}" for i in range(J)])


def test_official_skin_weights_on_a_mesh(model):
    from services.official.skinning import official_skin_weights

    mesh, rig = _capsule_rig()
    W = official_skin_weights(mesh, rig, model, seed=0, watertight=False)
    assert W.shape == (len(mesh.vertices), rig.num_joints) and W.dtype == np.float32
    np.testing.assert_allclose(W.sum(1), 1, atol=1e-5)
    assert (W >= 0).all()


def test_more_than_70_joints_runs_with_a_warning(model):
    from services.official.skinning import official_skin_weights
    from services.rig.rig import Rig

    mesh, _ = _capsule_rig()
    J = 75
    joints = np.stack([np.zeros(J), np.zeros(J), np.linspace(-1.0, 1.0, J)], 1)
    rig = Rig(joints, np.r_[-1, np.arange(J - 1)], [f"j{i}" for i in range(J)])
    with pytest.warns(RuntimeWarning, match="75 joints exceed the official max_joints=70"):
        W = official_skin_weights(mesh, rig, model, seed=0, watertight=False, query_num=1024)
    assert W.shape == (len(mesh.vertices), J)
    np.testing.assert_allclose(W.sum(1), 1, atol=1e-5)
