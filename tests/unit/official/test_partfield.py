"""PartField (services.skinning.partfield): key layout of the tiny official PartField, the voxel / scatter / sample
helpers, and the tiny reference pair (``B_partfield_feats``), reproduced in float32 within 1e-5 (max abs diff
9.5e-6 on features of magnitude ~20: float32 rounding; a float64 run of ours is 5.9e-6 from the reference)."""
from __future__ import annotations


import numpy as np
import pytest
import torch
import torch.nn.functional as F

from services.official.skinning import PARTFIELD_PREFIX, partfield_config_from_state_dict
from services.skinning.partfield import (PartField, PartFieldConfig, avg_voxelize, plane_texels, sample_triplane,
                                         scatter_planes, trilinear_devoxelize, voxel_coords)
from tests.unit.official import FIX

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


def test_plane_texels_floor_the_centred_coordinates():
    R = 8
    c = torch.tensor([[[-0.5, 0.0, 0.5], [-0.7, 0.49, 0.123], [0.125, 0.1251, 0.75]]])
    want = torch.tensor([[[0, 4, 7], [0, 7, 4], [4, 5, 7]]])  # u = c / (1 + 1e-5) + 0.5, floored
    torch.testing.assert_close(plane_texels(c, R), want)


def test_scatter_planes_is_a_per_texel_mean():
    g = torch.Generator().manual_seed(0)
    c = torch.rand(1, 200, 3, generator=g) - 0.5
    feats = torch.randn(1, 5, 200, generator=g)
    R = 8
    tp = scatter_planes(feats, c, R)
    assert tp.shape == (1, 3, 5, R, R)
    pix = ((c[0] + 0.5) * R).floor().long()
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


def test_voxel_coords_scale_by_the_resolution_and_clamp():
    R = 6
    vc = voxel_coords(torch.tensor([[[-1.0, 0.0, 1.0], [-3.0, 0.5, 0.9]]]), R)
    torch.testing.assert_close(vc, torch.tensor([[[0.0, 3.0, 5.0], [0.0, 4.5, 5.0]]]))


def test_devoxelize_reads_the_grid_with_x_and_z_swapped():
    """Voxelised at (x, y, z), read back at voxel (z, y, x) (the official sampler's axis order); trilinear between."""
    R = 5
    idx = torch.stack(torch.meshgrid(*[torch.arange(R)] * 3, indexing="ij"), -1).reshape(1, -1, 3)
    feats = torch.randn(1, 3, idx.shape[1])
    grid = avg_voxelize(feats, idx.float(), R)
    torch.testing.assert_close(grid.view(1, 3, -1), feats)  # one point per voxel, flat index x R^2 + y R + z
    got = trilinear_devoxelize(grid, idx.float())
    torch.testing.assert_close(got, grid[0][:, idx[0, :, 2], idx[0, :, 1], idx[0, :, 0]][None])
    mid = trilinear_devoxelize(grid, torch.tensor([[[1.25, 2.0, 3.0]]]))[0, :, 0]
    torch.testing.assert_close(mid, 0.75 * grid[0, :, 3, 2, 1] + 0.25 * grid[0, :, 3, 2, 2])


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
