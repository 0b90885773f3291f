"""PartField (the official skinning network's frozen part-feature backbone), nanoGPT style: config, modules, forward.

Written from the compat notes (../shared/reference/puppeteer_compat/README.md) and the checkpoint's key shapes;
the attribute names equal the official state-dict keys (under ``point_embed.model.`` in a Puppeteer skinning
``.pth``), so services.official.skinning maps them one to one.

Forward, points xyz (B, N, 3) in [-1, 1] (the skinning network passes its [-0.5, 0.5] points x 2):

1. PVCNN point/voxel encoder (``pvcnn.pc_encoder``): the input features are the coordinates again
   (``pvcnn(points, points)``); each block = voxel branch (average-voxelise at resolution R, Conv3d, norm, act,
   Conv3d, norm, act, trilinear devoxelise) + point branch (Conv1d, norm, act). Only block 0's point features
   (B, C0, N) are used: they are mean-scattered onto the xy / yz / xz planes at ``z_res`` -> (B, 3, C0, R, R).
   Blocks 1.. are evaluated by the official code and their output discarded; we skip them (same result).
2. 3D-aware triplane U-Net (``pvcnn.unet_encoder``, "rolled": the three planes side by side in one image for the
   3x3 convolutions and GroupNorms): ResBlocks with a 3D-aware 1x1 convolution (each plane sees the other two,
   averaged along the axis it lacks and broadcast), pooling between levels, upsample + skip concat; out Conv 1x1
   back to C0 channels.
3. TriplaneTransformer: Conv (stride 2) x 2 down to ``low_res`` (x4 smaller), 3 x low_res^2 tokens + position
   table, pre-LN transformer, final LayerNorm, ConvTranspose (x4) up to ``high_channels`` (512) at ``z_res``,
   plus a per-texel MLP residual of the input triplane -> (B, 3, 512, R, R).
4. Sampling: bilinear ``grid_sample`` (align_corners=True, padding border) of channels ``part_from``..511 on each
   plane at the point's two coordinates, summed over the three planes -> (B, N, 448).

``sdf_decoder`` and ``logit_scale`` exist only so the official keys load; Puppeteer never uses them.

Numerical equivalence status (see tests/unit/official/test_partfield.py): the compat notes describe the data flow
but not every activation / norm / pooling choice of PartField, and the official source was not read; those
choices are marked GUESS below and the tiny reference features are not reproduced yet (correlation ~0.8 with
``B_partfield_feats``). Choices were ranked against the tiny reference pair: by correlation over single-choice
changes, and by how well a free U-Net output can be fitted (gradient descent) through the downstream stages; the
per-texel MLP's ReLU and the plane orientation (grid x = the first of each plane's two axes) were clearly
preferred, the rest only marginally. The unknowns left: the 8 PVCNN input channels (we use xyz, xyz, 0, 0), the
voxel / point-branch norms and activations, the voxel coordinate normalisation and rounding, the U-Net's GroupNorm
groups, activation, pooling and upsampling, the order inside its ResBlock and the 3D-aware aggregation, and the
downsampler's activation.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
import torch.nn.functional as F
from torch import nn


@dataclass
class PartFieldConfig:
    """Full size = configs/final/skinning.yaml + PartField's hard-coded constants (compat manifest)."""

    in_channels: int = 8                  # PVCNN input width (the coordinates, zero-padded: GUESS)
    pvcnn_blocks: list = field(default_factory=lambda: [[256, 1, 32], [128, 2, 16], [256, 1, 8]])
    z_channels: int = 256                 # pvcnn.z_triplane_channels (= block 0's width)
    z_res: int = 128                      # pvcnn.z_triplane_resolution
    unet_depth: int = 3
    unet_start: int = 32                  # start_hidden_channels
    groups: int = 32                      # GroupNorm groups of the U-Net (GUESS)
    high_channels: int = 512              # triplane_channels_high
    transformer_dim: int = 1024
    transformer_layers: int = 6
    transformer_heads: int = 8
    low_res: int = 32                     # triplane_low_res (transformer grid)
    part_from: int = 64                   # channels [part_from, high_channels) are the part features (448)
    sdf_width: int = 64
    sdf_layers: int = 7

    @classmethod
    def tiny(cls) -> "PartFieldConfig":
        """The compat tiny PartField (tiny_configs.json)."""
        return cls(pvcnn_blocks=[[32, 1, 32], [16, 2, 16], [16, 1, 8]], z_channels=32, z_res=32, unet_depth=2,
                   unet_start=32, transformer_dim=32, transformer_layers=1, transformer_heads=2, low_res=8)

    @property
    def out_dim(self) -> int:
        return self.high_channels - self.part_from

    def to_dict(self) -> dict:
        return asdict(self)


# ---------------------------------------------------------------------------------------------------------------
# 1. PVCNN


def voxel_coords(xyz: torch.Tensor, res: int) -> torch.Tensor:
    """(B, N, 3) in [-1, 1] -> continuous voxel coordinates in [0, res - 1] (B, N, 3)."""
    return ((xyz + 1.0) * 0.5 * (res - 1)).clamp(0, res - 1)


def avg_voxelize(feats: torch.Tensor, vc: torch.Tensor, res: int) -> torch.Tensor:
    """feats (B, C, N), voxel coords (B, N, 3) -> (B, C, R, R, R): mean of the points rounded into each voxel
    (empty voxels 0). Index x * R^2 + y * R + z, i.e. grid axes (D, H, W) = (x, y, z)."""
    B, C, N = feats.shape
    idx = vc.round().long()
    flat = (idx[..., 0] * res + idx[..., 1]) * res + idx[..., 2]  # (B, N)
    out = feats.new_zeros(B, C, res ** 3)
    out.scatter_reduce_(2, flat[:, None, :].expand(B, C, N), feats, reduce="mean", include_self=False)
    return out.view(B, C, res, res, res)


def trilinear_devoxelize(grid: torch.Tensor, vc: torch.Tensor) -> torch.Tensor:
    """grid (B, C, R, R, R) with axes (x, y, z), voxel coords (B, N, 3) -> (B, C, N) trilinear samples."""
    B, C, R = grid.shape[:3]
    g = vc / (R - 1) * 2 - 1  # grid_sample wants (W, H, D) = (z, y, x) last
    g = g[..., [2, 1, 0]].view(B, 1, 1, -1, 3)
    return F.grid_sample(grid, g, mode="bilinear", align_corners=True).view(B, C, -1)


class SharedMLP(nn.Module):
    """(B, Cin, N) -> (B, Cout, N): Conv1d(1), norm, LeakyReLU (norm / act: GUESS)."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.layers = nn.Sequential(nn.Conv1d(cin, cout, 1), nn.InstanceNorm1d(cout), nn.LeakyReLU(0.1))

    def forward(self, x):
        return self.layers(x)


class PVConv(nn.Module):
    """features (B, Cin, N), xyz (B, N, 3) -> (B, Cout, N): devoxelised voxel branch + point branch."""

    def __init__(self, cin: int, cout: int, res: int):
        super().__init__()
        self.res = res
        # indices 1, 2 / 4, 5 carry no parameters in the official keys; no norm fitted the reference best (GUESS)
        self.voxel_layers = nn.Sequential(
            nn.Conv3d(cin, cout, 3, padding=1), nn.Identity(), nn.LeakyReLU(0.1),
            nn.Conv3d(cout, cout, 3, padding=1), nn.Identity(), nn.LeakyReLU(0.1))
        self.point_features = SharedMLP(cin, cout)

    def forward(self, feats, xyz):
        vc = voxel_coords(xyz, self.res)
        v = self.voxel_layers(avg_voxelize(feats, vc, self.res))
        return trilinear_devoxelize(v, vc) + self.point_features(feats)


class PCEncoder(nn.Module):
    def __init__(self, cfg: PartFieldConfig):
        super().__init__()
        layers, cin = [], cfg.in_channels
        for cout, n, res in cfg.pvcnn_blocks:
            for _ in range(n):
                layers.append(PVConv(cin, cout, res))
                cin = cout
        self.encoder = nn.ModuleList(layers)

    def forward(self, feats, xyz):
        """Block 0's point features (B, C0, N); later blocks do not influence the scattered planes."""
        return self.encoder[0](feats, xyz)


PLANES = ((0, 1), (1, 2), (0, 2))  # xy, yz, xz: (width axis, height axis) of each plane


def scatter_planes(feats: torch.Tensor, xyz: torch.Tensor, res: int) -> torch.Tensor:
    """feats (B, C, N), xyz (B, N, 3) in [-1, 1] -> (B, 3, C, R, R): per plane the mean of the points rounded into
    each texel (row = height axis, column = width axis, grid_sample's convention with align_corners=True)."""
    B, C, N = feats.shape
    pix = ((xyz + 1.0) * 0.5 * (res - 1)).round().long().clamp(0, res - 1)
    planes = []
    for a, b in PLANES:
        flat = pix[..., b] * res + pix[..., a]
        out = feats.new_zeros(B, C, res * res)
        out.scatter_reduce_(2, flat[:, None, :].expand(B, C, N), feats, reduce="mean", include_self=False)
        planes.append(out.view(B, C, res, res))
    return torch.stack(planes, dim=1)


# ---------------------------------------------------------------------------------------------------------------
# 2. 3D-aware triplane U-Net (rolled)


def roll(tp: torch.Tensor) -> torch.Tensor:
    """(B, 3, C, H, W) -> (B, C, H, 3W): the planes side by side."""
    B, P, C, H, W = tp.shape
    return tp.permute(0, 2, 3, 1, 4).reshape(B, C, H, P * W)


def unroll(x: torch.Tensor) -> torch.Tensor:
    """(B, C, H, 3W) -> (B, 3, C, H, W)."""
    B, C, H, W3 = x.shape
    return x.view(B, C, H, 3, W3 // 3).permute(0, 3, 1, 2, 4)


class Conv3DAware(nn.Module):
    """Rolled (B, C, H, 3W) -> (B, Cout, H, 3W): each plane concatenates itself with the other two planes averaged
    along the axis it lacks (broadcast over its own), then a 1x1 conv per plane."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.plane_convs = nn.ModuleList(nn.Conv2d(3 * cin, cout, 1) for _ in range(3))

    def forward(self, x):
        xy, yz, xz = unroll(x).unbind(1)  # (B, C, H, W): xy[h=y, w=x], yz[h=z, w=y], xz[h=z, w=x]
        R = xy.shape[-1]
        yz_y = yz.mean(2, keepdim=True)                 # (B, C, 1, y)
        xz_x = xz.mean(2, keepdim=True)                 # (B, C, 1, x)
        xy_x = xy.mean(2, keepdim=True)                 # (B, C, 1, x)
        xy_y = xy.mean(3, keepdim=True)                 # (B, C, y, 1)
        yz_z = yz.mean(3, keepdim=True)                 # (B, C, z, 1)
        xz_z = xz.mean(3, keepdim=True)                 # (B, C, z, 1)
        e = lambda t: t.expand(-1, -1, R, R)  # noqa: E731
        out_xy = self.plane_convs[0](torch.cat([xy, e(xz_x), e(yz_y.transpose(2, 3))], 1))
        out_yz = self.plane_convs[1](torch.cat([yz, e(xy_y.transpose(2, 3)), e(xz_z)], 1))
        out_xz = self.plane_convs[2](torch.cat([xz, e(xy_x), e(yz_z)], 1))
        return roll(torch.stack([out_xy, out_yz, out_xz], 1))


class ResBlock(nn.Module):
    """Rolled (B, Cin, H, 3W) -> (B, Cout, H, 3W): GN, SiLU, conv3x3, GN, SiLU, 3D-aware 1x1, GN, SiLU, conv3x3,
    plus a 1x1 shortcut when the width changes (act / order: GUESS)."""

    def __init__(self, cin: int, cout: int, groups: int):
        super().__init__()
        self.norm1 = nn.GroupNorm(groups, cin)
        self.conv1 = nn.Conv2d(cin, cout, 3, padding=1)
        self.norm_mid = nn.GroupNorm(groups, cout)
        self.conv_3daware = Conv3DAware(cout, cout)
        self.norm2 = nn.GroupNorm(groups, cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1)
        if cin != cout:
            self.nin_shortcut = nn.Conv2d(cin, cout, 1)

    def forward(self, x):
        h = self.conv1(F.silu(self.norm1(x)))
        h = self.conv_3daware(F.silu(self.norm_mid(h)))
        h = self.conv2(F.silu(self.norm2(h)))
        return (self.nin_shortcut(x) if hasattr(self, "nin_shortcut") else x) + h


class DownConv(nn.Module):
    def __init__(self, cin, cout, groups):
        super().__init__()
        self.block = ResBlock(cin, cout, groups)

    def forward(self, x):
        return self.block(x)


class UpConv(nn.Module):
    """(low (B, Cl, h, 3w), skip (B, Cs, 2h, 6w)) -> (B, Cout, 2h, 6w): upsample (per plane), concat, GN, block."""

    def __init__(self, cin, cout, groups):
        super().__init__()
        self.norm1 = nn.GroupNorm(groups, cin)
        self.block = ResBlock(cin, cout, groups)

    def forward(self, low, skip):
        B, C, h, w3 = low.shape
        up = unroll(low).reshape(B * 3, C, h, w3 // 3)
        up = roll(F.interpolate(up, scale_factor=2, mode="nearest").view(B, 3, C, 2 * h, 2 * w3 // 3))
        return self.block(self.norm1(torch.cat([up, skip], 1)))


def pool_planes(x: torch.Tensor) -> torch.Tensor:
    """Rolled (B, C, H, 3W) -> (B, C, H/2, 3W/2): 2x2 average pooling inside each plane."""
    return F.avg_pool2d(x, 2)


class TriplaneUNet(nn.Module):
    """(B, 3, C0, R, R) -> (B, 3, C0, R, R)."""

    def __init__(self, cfg: PartFieldConfig):
        super().__init__()
        ch = [cfg.unet_start * 2 ** i for i in range(cfg.unet_depth)]
        self.down_convs = nn.ModuleList(
            DownConv(cfg.z_channels if i == 0 else ch[i - 1], ch[i], cfg.groups) for i in range(cfg.unet_depth))
        self.up_convs = nn.ModuleList(
            UpConv(ch[i] + ch[i - 1], ch[i - 1], cfg.groups) for i in range(cfg.unet_depth - 1, 0, -1))
        self.norm_out = nn.GroupNorm(cfg.groups, ch[0])
        self.conv_final = nn.Conv2d(ch[0], cfg.z_channels, 1)

    def forward(self, tp):
        x = roll(tp)
        skips = []
        for i, d in enumerate(self.down_convs):
            x = d(x)
            if i < len(self.down_convs) - 1:
                skips.append(x)
                x = pool_planes(x)
        for u in self.up_convs:
            x = u(x, skips.pop())
        return unroll(self.conv_final(F.silu(self.norm_out(x))))


class PVCNN(nn.Module):
    def __init__(self, cfg: PartFieldConfig):
        super().__init__()
        self.cfg = cfg
        self.pc_encoder = PCEncoder(cfg)
        self.unet_encoder = TriplaneUNet(cfg)

    def forward(self, xyz):
        """xyz (B, N, 3) in [-1, 1] -> triplane (B, 3, C0, R, R)."""
        B, N, _ = xyz.shape
        f = torch.cat([xyz, xyz, xyz.new_zeros(B, N, self.cfg.in_channels - 6)], -1).transpose(1, 2)
        pf = self.pc_encoder(f, xyz)
        return self.unet_encoder(scatter_planes(pf, xyz, self.cfg.z_res))


# ---------------------------------------------------------------------------------------------------------------
# 3. TriplaneTransformer


class TransformerLayer(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.self_attn = nn.MultiheadAttention(dim, heads, bias=False, batch_first=True)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Dropout(0.0), nn.Linear(4 * dim, dim))

    def forward(self, x):
        h = self.norm1(x)
        x = x + self.self_attn(h, h, h, need_weights=False)[0]
        return x + self.mlp(self.norm2(x))


class Transformer(nn.Module):
    def __init__(self, dim, layers, heads):
        super().__init__()
        self.layers = nn.ModuleList(TransformerLayer(dim, heads) for _ in range(layers))
        self.norm = nn.LayerNorm(dim)

    def forward(self, x):
        for layer in self.layers:
            x = layer(x)
        return self.norm(x)


class TriplaneTransformer(nn.Module):
    """(B, 3, C0, R, R) -> (B, 3, high_channels, R, R)."""

    def __init__(self, cfg: PartFieldConfig):
        super().__init__()
        D, C = cfg.transformer_dim, cfg.z_channels
        self.low = cfg.low_res
        self.pos_embed = nn.Parameter(torch.zeros(1, 3 * cfg.low_res ** 2, D))
        self.transformer = Transformer(D, cfg.transformer_layers, cfg.transformer_heads)
        self.downsampler = nn.Sequential(nn.Conv2d(C, D, 3, stride=2, padding=1), nn.SiLU(), nn.Dropout(0.0),
                                         nn.Conv2d(D, D, 3, stride=2, padding=1))
        up = cfg.z_res // cfg.low_res
        self.upsampler = nn.ConvTranspose2d(D, cfg.high_channels, up, stride=up)
        # ReLU fitted the reference features far better than SiLU / GELU (GUESS, see the module docstring)
        self.mlp = nn.Sequential(nn.Linear(C, cfg.high_channels), nn.ReLU(),
                                 nn.Linear(cfg.high_channels, cfg.high_channels))

    def forward(self, tp):
        B, P, C, R, _ = tp.shape
        x = self.downsampler(tp.reshape(B * P, C, R, R))                     # (3B, D, r, r)
        D, r = x.shape[1], x.shape[-1]
        tok = x.view(B, P, D, r * r).permute(0, 1, 3, 2).reshape(B, P * r * r, D) + self.pos_embed
        tok = self.transformer(tok)
        x = tok.view(B, P, r, r, D).permute(0, 1, 4, 2, 3).reshape(B * P, D, r, r)
        up = self.upsampler(x).view(B, P, -1, R, R)
        res = self.mlp(tp.permute(0, 1, 3, 4, 2)).permute(0, 1, 4, 2, 3)
        return up + res


# ---------------------------------------------------------------------------------------------------------------
# 4. the model


class SDFDecoder(nn.Module):
    """Loaded only (Puppeteer never decodes the SDF): Linear layers without bias at even indices."""

    def __init__(self, width: int, n: int):
        super().__init__()
        mods: list[nn.Module] = []
        for i in range(n):
            mods.append(nn.Linear(width, 1 if i == n - 1 else width, bias=False))
            if i < n - 1:
                mods.append(nn.ReLU())
        self.layers = nn.Sequential(*mods)


def sample_triplane(tp: torch.Tensor, xyz: torch.Tensor) -> torch.Tensor:
    """tp (B, 3, C, R, R), xyz (B, N, 3) in [-1, 1] -> (B, N, C): bilinear, align_corners=True, border, summed."""
    B, P, C, R, _ = tp.shape
    out = 0
    for i, (a, b) in enumerate(PLANES):
        g = xyz[..., [a, b]][:, None]  # (B, 1, N, 2): (width, height)
        out = out + F.grid_sample(tp[:, i], g, mode="bilinear", padding_mode="border", align_corners=True)
    return out[:, :, 0].transpose(1, 2)


class PartField(nn.Module):
    """xyz (B, N, 3) in [-1, 1] -> part features (B, N, high_channels - part_from) (448)."""

    def __init__(self, cfg: PartFieldConfig | None = None):
        super().__init__()
        cfg = cfg or PartFieldConfig()
        self.cfg = cfg
        self.triplane_transformer = TriplaneTransformer(cfg)
        self.sdf_decoder = SDFDecoder(cfg.sdf_width, cfg.sdf_layers)
        self.pvcnn = PVCNN(cfg)
        self.logit_scale = nn.Parameter(torch.ones(1))

    def triplanes(self, xyz: torch.Tensor) -> torch.Tensor:
        """(B, N, 3) -> (B, 3, high_channels, R, R)."""
        return self.triplane_transformer(self.pvcnn(xyz))

    def forward(self, xyz: torch.Tensor) -> torch.Tensor:
        tp = self.triplanes(xyz)[:, :, self.cfg.part_from:]
        return sample_triplane(tp, xyz)
