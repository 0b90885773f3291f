"""PartField (services.skinning.partfield): key layout of the tiny official PartField, the scatter / sample helpers,
and the tiny reference pair (``B_partfield_feats``), which our implementation does not reproduce yet (xfail)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from services.official.skinning import PARTFIELD_PREFIX, partfield_config_from_state_dict
from services.skinning.partfield import (PartField, PartFieldConfig, avg_voxelize, sample_triplane,
                                         scatter_planes, trilinear_devoxelize, voxel_coords)

FIX = Path(__file__).resolve().parents[2] / "fixtures" / "puppeteer_compat"
torch.set_num_threads(1)


@pytest.fixture(scope="module")
def tiny_sd():
    sd = torch.load(FIX / "tiny" / "tiny_skin_depth1.pth", map_location="cpu", weights_only=True)["model"]
    return {k[len(PARTFIELD_PREFIX):]: v for k, v in sd.items() if k.startswith(PARTFIELD_PREFIX)}


def test_tiny_config_is_read_from_the_shapes(tiny_sd):
    cfg = partfield_config_from_state_dict({PARTFIELD_PREFIX + k: v for k, v in tiny_sd.items()})
    tiny = PartFieldConfig.tiny()
    for f in ("in_channels", "z_channels", "z_res", "unet_depth", "unet_start", "high_channels", "transformer_dim",
              "transformer_layers", "transformer_heads", "low_res"):
        assert getattr(cfg, f) == getattr(tiny, f), f
    assert len(tiny_sd) == 113


def test_tiny_partfield_loads_strictly_and_gives_448_features(tiny_sd):
    m = PartField(PartFieldConfig.tiny())
    m.load_state_dict(tiny_sd, strict=True)
    xyz = torch.rand(1, 300, 3) * 2 - 1
    with torch.no_grad():
        f = m.eval()(xyz)
    assert f.shape == (1, 300, 448) and torch.isfinite(f).all()


def test_scatter_planes_is_a_per_texel_mean():
    g = torch.Generator().manual_seed(0)
    xyz = torch.rand(1, 200, 3, generator=g) * 2 - 1
    feats = torch.randn(1, 5, 200, generator=g)
    R = 8
    tp = scatter_planes(feats, xyz, R)
    assert tp.shape == (1, 3, 5, R, R)
    pix = ((xyz[0] + 1) * 0.5 * (R - 1)).round().long()
    for p, (a, b) in enumerate(((0, 1), (1, 2), (0, 2))):
        for h in range(R):
            for w in range(R):
                sel = (pix[:, b] == h) & (pix[:, a] == w)
                want = feats[0][:, sel].mean(1) if sel.any() else torch.zeros(5)
                torch.testing.assert_close(tp[0, p, :, h, w], want)


def test_sampling_reads_the_scattered_texel_back():
    """A point at a texel centre samples exactly that texel (align_corners=True); the 3 planes are summed."""
    R = 9
    tp = torch.randn(1, 3, 4, R, R)
    ij = torch.tensor([[2, 5, 7]])
    xyz = (ij.float() / (R - 1) * 2 - 1)[None]
    got = sample_triplane(tp, xyz)[0, 0]
    want = tp[0, 0, :, 5, 2] + tp[0, 1, :, 7, 5] + tp[0, 2, :, 7, 2]
    torch.testing.assert_close(got, want)
    # outside [-1, 1]: border padding
    far = torch.tensor([[[3.0, -3.0, 0.0]]])
    torch.testing.assert_close(sample_triplane(tp, far)[0, 0],
                               tp[0, 0, :, 0, R - 1] + tp[0, 1, :, R // 2, 0] + tp[0, 2, :, R // 2, R - 1])


def test_voxelize_devoxelize_round_trip_on_voxel_centres():
    R = 6
    idx = torch.stack(torch.meshgrid(*[torch.arange(R)] * 3, indexing="ij"), -1).reshape(1, -1, 3)
    xyz = idx.float() / (R - 1) * 2 - 1
    feats = torch.randn(1, 3, idx.shape[1])
    vc = voxel_coords(xyz, R)
    grid = avg_voxelize(feats, vc, R)
    torch.testing.assert_close(trilinear_devoxelize(grid, vc), feats)


@pytest.mark.xfail(strict=True, reason="PartField details the compat notes leave open (PVCNN input width 8, norms, "
                                       "activations, pooling) are guesses: B_partfield_feats not reproduced yet")
def test_tiny_partfield_reproduces_the_reference_features(tiny_sd):
    z = np.load(FIX / "skinning_vectors.npz")
    m = PartField(PartFieldConfig.tiny())
    m.load_state_dict(tiny_sd, strict=True)
    with torch.no_grad():
        f = m.eval()(2 * torch.as_tensor(z["sample_points"][:, :3])[None])[0].numpy()
    assert float(np.abs(f - z["B_partfield_feats"]).max()) <= 1e-5


def test_grid_sample_convention_is_width_first():
    """Guard for the plane convention used by scatter and sample: grid x indexes the last (width) axis."""
    img = torch.arange(12.0).view(1, 1, 3, 4)
    out = F.grid_sample(img, torch.tensor([[[[1.0, -1.0]]]]), align_corners=True)
    assert out.item() == 3.0
