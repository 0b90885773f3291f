"""Skeleton training: the bone head's targets, token corruption, and a tiny run that writes its outputs, learns and
resumes where it stopped."""
import json

import numpy as np
import pytest
import torch

from services.data.procedural import generate_creature
from services.data.shards import make_sample, write_shard
from services.skeleton.model import SkeletonModelConfig
from services.skeleton.shape_encoder import ShapeEncoderConfig
from services.skeleton.tokenizer import OFFSET
from services.skeleton.train import (Item, TrainConfig, bone_offsets, collate, load_items, make_example, train)

torch.set_num_threads(1)


def test_bone_offsets_reach_the_nearest_bone():
    joints = torch.tensor([[0.0, 0, 0], [1.0, 0, 0], [1.0, 1, 0]])
    parents = np.array([-1, 0, 1])
    anchors = torch.tensor([[0.5, 0.2, 0.0], [1.3, 0.5, 0.0], [-0.5, 0.0, 0.0]])
    off = bone_offsets(anchors, joints, parents)
    assert torch.allclose(off, torch.tensor([[0.0, -0.2, 0], [-0.3, 0, 0], [0.5, 0, 0]]), atol=1e-6)
    # a lone root: the offset to the joint itself
    assert torch.allclose(bone_offsets(anchors[:1], joints[:1], np.array([-1])), -anchors[:1])


def _item(J=6, P=400, seed=0) -> Item:
    rng = np.random.default_rng(seed)
    joints = rng.uniform(-0.4, 0.4, (J, 3)).astype(np.float32)
    parents = np.array([-1] + [int(rng.integers(0, j)) for j in range(1, J)])
    pts = rng.uniform(-0.5, 0.5, (P, 3))
    nrm = rng.normal(size=(P, 3))
    points = np.concatenate([pts, nrm / np.linalg.norm(nrm, axis=1, keepdims=True)], 1).astype(np.float32)
    return Item("t", points, joints, parents, None, None)


def test_token_noise_corrupts_only_input_coordinates():
    item = _item(J=20)
    cfg = TrainConfig(token_noise=0.5, geo_p=0.0, pose_p=0.0, train_points=0)
    ex = make_example(item, np.random.default_rng(1), cfg, 0.0)
    t = np.arange(len(ex.tokens))
    changed = ex.inputs != ex.tokens
    coord = (t >= 1) & (t < len(t) - 1) & ((t - 1) % 4 < 3)
    assert changed.any() and not changed[~coord].any()  # BOS, parent slots and EOS are never touched
    assert (ex.inputs[changed] >= OFFSET).all()
    clean = make_example(item, np.random.default_rng(1), cfg, 0.0, augment=False)
    assert np.array_equal(clean.inputs, clean.tokens)  # validation batches are clean
    batch = collate([ex], "cpu", anchors=0)
    assert torch.equal(batch["targets"][0], torch.as_tensor(ex.tokens[1:]))
    assert torch.equal(batch["tokens"][0], torch.as_tensor(ex.inputs[:-1]))


def _tiny_config() -> SkeletonModelConfig:
    enc = ShapeEncoderConfig(width=32, heads=2, num_latents=8, self_layers=1, embed_dim=8, decoder_layers=1,
                             point_queries=True)
    return SkeletonModelConfig(encoder=enc, d_model=32, n_layers=1, n_heads=2, d_ff=64, max_joints=40)


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    root = tmp_path_factory.mktemp("shards")
    samples = [make_sample(f"proc/{s}", *generate_creature(s), seed=s) for s in range(3)]
    write_shard(root / "train" / "shard_00000.npz", samples[:2])
    write_shard(root / "validation" / "shard_00000.npz", samples[2:])
    return root


def test_tiny_run_learns_writes_outputs_and_resumes(shards, tmp_path):
    out = tmp_path / "run"
    cfg = TrainConfig(steps=30, batch_size=2, lr=3e-3, warmup=5, train_points=256, val_every=10, log_every=10,
                      val_shapes=1)
    summary = train(str(shards), str(out), cfg, _tiny_config(), log=lambda _: None)
    assert summary["steps"] == 30
    for name in ("model.pt", "ckpt.pt", "loss.csv", "loss.json", "train_summary.json"):
        assert (out / name).is_file()
    history = json.loads((out / "loss.json").read_text())
    bone = [h["bone_loss"] for h in history if "bone_loss" in h]
    assert len(bone) == 3 and bone[-1] < bone[0]  # the bone head learns
    assert history[-1]["loss"] < history[0]["loss"]
    assert "val_loss_swapped" in history[-1]
    # resume: the step count continues from the checkpoint up to the new budget
    cfg.steps = 40
    resumed = train(str(shards), str(out), cfg, None, resume=True, log=lambda _: None)
    assert resumed["steps"] == 40
    assert len(load_items([str(shards / "train" / "shard_00000.npz")], 40)) == 2
