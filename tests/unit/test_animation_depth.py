"""The optional depth evidence: the scale- and shift-free depth term, a user's ONNX depth model, and a fit that uses
the true disparity of a synthetic clip."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from services.animation.depth import DepthModel, DepthModelConfig, DepthModelError
from services.animation.losses import depth_term
from services.animation.optimize import Weights
from services.animation.protocol import run_case, true_disparity, tube_case

FIXTURES = Path(__file__).resolve().parent.parent / "fixtures" / "depth"


def test_depth_term_ignores_scale_and_shift_and_sees_mirrored_order():
    g = torch.Generator().manual_seed(0)
    pred = torch.rand(4, 50, generator=g) + 0.3
    valid = torch.ones(4, 50, dtype=torch.bool)
    scale = torch.tensor([[0.5], [2.0], [7.0], [0.1]])
    assert float(depth_term(pred, scale * pred + 3.0, valid)) < 1e-5
    assert float(depth_term(pred, -pred, valid)) == pytest.approx(2.0, abs=1e-5)
    unrelated = torch.rand(4, 50, generator=g)
    assert 0.5 < float(depth_term(pred, unrelated, valid)) < 1.5
    # only valid points count, and a frame with fewer than 3 of them is left out
    noisy = pred.clone()
    noisy[:, :10] = -5.0
    mask = valid.clone()
    mask[:, :10] = False
    assert float(depth_term(pred, noisy, mask)) < 1e-5
    mask[0, 10:48] = False
    assert float(depth_term(pred, noisy, mask)) < 1e-5


def test_depth_term_gradient_pulls_towards_the_measured_order():
    measured = torch.linspace(0.0, 1.0, 20).repeat(2, 1)
    pred = (measured + 0.3 * torch.sin(7 * measured)).requires_grad_(True)
    loss = depth_term(pred, measured, torch.ones(2, 20, dtype=torch.bool))
    loss.backward()
    with torch.no_grad():
        assert float(depth_term(pred - 0.05 * pred.grad / pred.grad.abs().max(), measured,
                                torch.ones(2, 20, dtype=torch.bool))) < float(loss)


def _frames(T=2, H=30, W=45):
    return np.random.default_rng(0).integers(0, 256, (T, H, W, 3), dtype=np.uint8)


def test_onnx_model_with_a_dynamic_input_runs_at_the_frames_aspect_and_returns_their_size():
    model = DepthModel(FIXTURES / "brightness.onnx", DepthModelConfig(side=70))
    assert model.input_size(45, 30) == (70, 42)  # long side 70, short side rounded to a multiple of 14
    frames = _frames()
    out = model(frames)
    assert out.shape == (2, 30, 45) and out.dtype == np.float32
    # the fixture returns the mean of the normalised channels: brighter pixels come out nearer
    mean, std = np.array(DepthModelConfig().mean), np.array(DepthModelConfig().std)
    expected = ((frames / 255.0 - mean) / std).mean(-1)
    assert np.corrcoef(out.ravel(), expected.ravel())[0, 1] > 0.6


def test_onnx_model_with_a_fixed_input_and_depth_output_is_inverted():
    model = DepthModel(FIXTURES / "depth_fixed32.onnx", DepthModelConfig(output="depth"))
    assert model.input_size(45, 30) == (32, 32)
    white, black = np.full((1, 30, 45, 3), 255, np.uint8), np.zeros((1, 30, 45, 3), np.uint8)
    # depth = 2 - mean / 10: white is nearer, so its disparity is larger
    assert float(model(white).mean()) > float(model(black).mean())
    np.testing.assert_allclose(model(black), 1.0 / (2.0 + np.mean(np.array(DepthModelConfig().mean)
                                                                  / np.array(DepthModelConfig().std)) / 10.0),
                               rtol=1e-4)


def test_files_that_are_not_depth_models_are_refused_clearly(tmp_path):
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model")
    with pytest.raises(DepthModelError, match="junk.onnx: not a loadable ONNX model"):
        DepthModel(junk)
    with pytest.raises(DepthModelError, match="not a loadable"):
        DepthModel(tmp_path / "missing.onnx")
    with pytest.raises(ValueError, match="output must be"):
        DepthModel(FIXTURES / "brightness.onnx", DepthModelConfig(output="inverse"))


@pytest.mark.parametrize("colour", [10.0, 0.0])  # with and without the colour term, which shares its visibility
def test_fit_with_true_disparity_uses_the_depth_term(colour):
    from tests.unit.test_animation_recovery import SMALL

    case = tube_case(seconds=2.0)
    truth = true_disparity(case, 256)
    assert truth.shape == (60, 256, 256) and (truth > 0).any() and (truth[truth > 0] > 0.2).all()
    torch.set_num_threads(1)
    config = replace(SMALL, optimize=replace(SMALL.optimize, weights=Weights(colour=colour)))
    r = run_case(case, size=256, config=config, oracle_depth=True)
    assert r["joint_error_pct"] < 3.5 and r["iou"] > 0.94
    curve = r["loss_curves"]["depth"]
    assert curve[-1] < 0.5 * curve[0]
