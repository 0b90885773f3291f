"""PartField (the official skinning network's frozen part-feature backbone), nanoGPT style: config, modules, forward.

Written from the compat notes (../shared/reference/puppeteer_compat/README.md), the checkpoint's key shapes and a
reading of the public PartField source (the fork Puppeteer uses); the attribute names equal the official state-dict
keys (under ``point_embed.model.`` in a Puppeteer skinning ``.pth``), so services.official.skinning maps them one to
one.

Forward, points xyz (B, N, 3) in [-1, 1] (the skinning network passes its [-0.5, 0.5] points x 2):

1. PVCNN point/voxel encoder (``pvcnn.pc_encoder``). Input (B, 8, N) = (2 c, 2 xyz, 0, 0) with the centred points
   c = (xyz + 1) / 2 - 0.5 (``pvcnn(points, points)``: the features are the xyz again), coordinates 2 c. Each block
   = voxel branch (average-voxelise at resolution R, (Conv3d, InstanceNorm3d, LeakyReLU 0.1) x 2, trilinear
   devoxelise) + point branch (Conv1d, InstanceNorm1d, ReLU). Only block 0's point features (B, C0, N) are used:
   they are mean-scattered onto the xy / yz / xz planes at ``z_res`` -> (B, 3, C0, R, R). Blocks 1.. are evaluated
   by the official code and their output discarded; we skip them (same result).
2. 3D-aware triplane U-Net (``pvcnn.unet_encoder``, "rolled": the three planes stacked vertically in one image for
   the 3x3 convolutions and GroupNorms): pre-activation ResBlocks (GroupNorm min(C, 32) groups eps 1e-6, swish) with
   a 3D-aware 1x1 convolution between the two 3x3 ones, 2x2 average pooling between levels, nearest x2 upsampling +
   skip concat + GroupNorm on the way up; GroupNorm, swish, Conv 1x1 back to C0 channels.
3. TriplaneTransformer: (Conv 3x3, ReLU, MaxPool 2) x 2 down to ``low_res`` (x4 smaller), 3 x low_res^2 tokens +
   position table, pre-LN transformer (LayerNorm eps 1e-6, exact GELU), final LayerNorm, ConvTranspose (x4) up to
   ``high_channels`` (512) at ``z_res``, plus a per-texel MLP (Linear, ReLU, Linear) of the input triplane
   -> (B, 3, 512, R, R).
4. Sampling: bilinear ``grid_sample`` (align_corners=True, padding border) of channels ``part_from``..511 on each
   plane at the point's two coordinates, summed over the three planes -> (B, N, 448).

``sdf_decoder`` and ``logit_scale`` exist only so the official keys load; Puppeteer never uses them.

Two official quirks are reproduced on purpose: the devoxeliser samples the voxel grid with x and z swapped
(:func:`trilinear_devoxelize`), and the 3D-aware convolution's broadcast axes assume another plane layout than the
scatter's (:class:`Conv3DAware`). With them the tiny reference pair is reproduced in float32 (max abs diff 9.5e-6 on
features of magnitude ~20, the float32 rounding level: see tests/unit/official/test_partfield.py).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
import torch.nn.functional as F
from torch import nn


@dataclass
class PartFieldConfig:
    """Full size = configs/final/skinning.yaml + PartField's hard-coded constants (compat manifest)."""

    in_channels: int = 8                  # PVCNN input width: (2 c, 2 xyz) + 2 zero channels
    pvcnn_blocks: list = field(default_factory=lambda: [[256, 1, 32], [128, 2, 16], [256, 1, 8]])
    z_channels: int = 256                 # pvcnn.z_triplane_channels (= block 0's width)
    z_res: int = 128                      # pvcnn.z_triplane_resolution
    unet_depth: int = 3
    unet_start: int = 32                  # start_hidden_channels
    groups: int = 32                      # U-Net GroupNorm groups (min(channels, groups))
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


def voxel_coords(coords: torch.Tensor, res: int) -> torch.Tensor:
    """(B, N, 3) in [-1, 1] -> continuous voxel coordinates (B, N, 3): ((c + 1) / 2) * R clamped to [0, R - 1]."""
    return ((coords + 1) / 2.0 * res).clamp(0, res - 1)


def avg_voxelize(feats: torch.Tensor, vc: torch.Tensor, res: int) -> torch.Tensor:
    """feats (B, C, N), voxel coords (B, N, 3) -> (B, C, R, R, R): mean of the points whose rounded (half to even)
    coordinates fall into each voxel, empty voxels 0. Flat index x * R^2 + y * R + z: grid axes (D, H, W) =
    (x, y, z)."""
    B, C, N = feats.shape
    idx = vc.round().long()
    flat = (idx[..., 0] * res + idx[..., 1]) * res + idx[..., 2]  # (B, N)
    out = feats.new_zeros(B, C, res ** 3)
    out.scatter_reduce_(2, flat[:, None, :].expand(B, C, N), feats, reduce="mean", include_self=False)
    return out.view(B, C, res, res, res)


def trilinear_devoxelize(grid: torch.Tensor, vc: torch.Tensor) -> torch.Tensor:
    """grid (B, C, R, R, R), voxel coords (B, N, 3) -> (B, C, N): trilinear samples at voxel position vc, as
    ``grid_sample(align_corners=False, border)`` at (2 vc + 1) / R - 1.

    The official sampler hands the coordinates (x, y, z) to grid_sample unpermuted, and grid_sample reads the last
    grid component as the first spatial axis: the sample is taken at grid[D = z, H = y, W = x], i.e. with x and z
    swapped relative to the voxelisation (grid[D = x, H = y, W = z]). We reproduce that."""
    B, C, R = grid.shape[:3]
    g = ((vc * 2 + 1.0) / R - 1.0).view(B, 1, 1, -1, 3)
    return F.grid_sample(grid, g, mode="bilinear", padding_mode="border", align_corners=False).view(B, C, -1)


class SharedMLP(nn.Module):
    """(B, Cin, N) -> (B, Cout, N): Conv1d(1), InstanceNorm1d (no affine, eps 1e-5), ReLU."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.layers = nn.Sequential(nn.Conv1d(cin, cout, 1), nn.InstanceNorm1d(cout), nn.ReLU())

    def forward(self, x):
        return self.layers(x)


class PVConv(nn.Module):
    """features (B, Cin, N), coords (B, N, 3) in [-1, 1] -> (B, Cout, N): devoxelised voxel branch + point branch.
    The voxel branch is (Conv3d 3x3x3, InstanceNorm3d (no affine, eps 1e-4) over the whole grid, LeakyReLU 0.1) x 2."""

    def __init__(self, cin: int, cout: int, res: int):
        super().__init__()
        self.res = res
        self.voxel_layers = nn.Sequential(
            nn.Conv3d(cin, cout, 3, padding=1), nn.InstanceNorm3d(cout, eps=1e-4), nn.LeakyReLU(0.1),
            nn.Conv3d(cout, cout, 3, padding=1), nn.InstanceNorm3d(cout, eps=1e-4), nn.LeakyReLU(0.1))
        self.point_features = SharedMLP(cin, cout)

    def forward(self, feats, coords):
        vc = voxel_coords(coords, self.res)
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

    def forward(self, feats, coords):
        """Block 0's point features (B, C0, N); later blocks do not influence the scattered planes."""
        return self.encoder[0](feats, coords)


PLANES = ((0, 1), (1, 2), (0, 2))  # xy, yz, xz: (width axis, height axis) of each plane


def plane_texels(centred: torch.Tensor, res: int) -> torch.Tensor:
    """Centred points (B, N, 3) in [-0.5, 0.5] -> integer texel coordinates (B, N, 3) in [0, R): u = c / (1 + 1e-5)
    + 0.5, u >= 1 set to 1 - 1e-5, u < 0 set to 0, then floor(u * R)."""
    u = centred / (1 + 10e-6) + 0.5
    u = torch.where(u >= 1, torch.full_like(u, 1 - 10e-6), u).clamp_min(0.0)
    return (u * res).long()


def scatter_planes(feats: torch.Tensor, centred: torch.Tensor, res: int) -> torch.Tensor:
    """feats (B, C, N), centred points (B, N, 3) in [-0.5, 0.5] -> (B, 3, C, R, R): per plane the mean of the points
    falling into each texel (:func:`plane_texels`; row = height axis, column = width axis), empty texels 0."""
    B, C, N = feats.shape
    pix = plane_texels(centred, res)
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
    """(B, 3, C, H, W) -> (B, C, 3H, W): the planes stacked vertically (xy on top, then yz, then xz)."""
    B, P, C, H, W = tp.shape
    return tp.transpose(1, 2).reshape(B, C, P * H, W)


def unroll(x: torch.Tensor) -> torch.Tensor:
    """(B, C, 3H, W) -> (B, 3, C, H, W)."""
    B, C, H3, W = x.shape
    return x.view(B, C, 3, H3 // 3, W).transpose(1, 2)


def swish(x: torch.Tensor) -> torch.Tensor:
    return x * torch.sigmoid(x)


def group_norm(channels: int, groups: int) -> nn.GroupNorm:
    """GroupNorm with min(channels, groups) groups, eps 1e-6, affine."""
    return nn.GroupNorm(min(channels, groups), channels, eps=1e-6)


class Conv3DAware(nn.Module):
    """Rolled (B, C, 3H, W) -> (B, Cout, 3H, W): each plane is concatenated with the two others, each averaged over
    one axis and broadcast, then a 1x1 conv per plane.

    The planes are taken in the cyclic order (xy, yz, zx), zx being the xz plane transposed; for plane i,
    plane i+1 is averaged over its columns and its row profile laid along plane i's columns, and plane i+2 is averaged
    over its rows and its column profile laid along plane i's rows. (This assumes each plane stored as (first axis,
    second axis); our planes are stored (second, first), so the broadcast profiles are not geometrically aligned with
    plane i's axes: that is the official math, reproduced as is.)"""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.plane_convs = nn.ModuleList(nn.Conv2d(3 * cin, cout, 1) for _ in range(3))

    def forward(self, x):
        xy, yz, xz = unroll(x).unbind(1)
        planes = [xy, yz, xz.transpose(2, 3)]
        out = []
        for i in range(3):
            p, pj, pk = planes[i], planes[(i + 1) % 3], planes[(i + 2) % 3]
            H, W = p.shape[-2:]
            j = pj.mean(3, keepdim=True).transpose(2, 3).expand(-1, -1, H, -1)  # (B, C, H, W), varies along W
            k = pk.mean(2, keepdim=True).transpose(2, 3).expand(-1, -1, -1, W)  # (B, C, H, W), varies along H
            out.append(self.plane_convs[i](torch.cat([p, j, k], 1)))
        out[2] = out[2].transpose(2, 3)
        return roll(torch.stack(out, 1))


class ResBlock(nn.Module):
    """Rolled (B, Cin, 3H, W) -> (B, Cout, 3H, W): GN, swish, conv3x3, GN, swish, 3D-aware 1x1, GN, swish, conv3x3,
    plus the input (through a 1x1 conv when the width changes). The 3x3 convs run on the rolled image, so they see
    across the plane boundaries."""

    def __init__(self, cin: int, cout: int, groups: int):
        super().__init__()
        self.norm1 = group_norm(cin, groups)
        self.conv1 = nn.Conv2d(cin, cout, 3, padding=1)
        self.norm_mid = group_norm(cout, groups)
        self.conv_3daware = Conv3DAware(cout, cout)
        self.norm2 = group_norm(cout, groups)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1)
        if cin != cout:
            self.nin_shortcut = nn.Conv2d(cin, cout, 1)

    def forward(self, x):
        h = self.conv1(swish(self.norm1(x)))
        h = self.conv_3daware(swish(self.norm_mid(h)))
        h = self.conv2(swish(self.norm2(h)))
        return (self.nin_shortcut(x) if hasattr(self, "nin_shortcut") else x) + h


class DownConv(nn.Module):
    def __init__(self, cin, cout, groups):
        super().__init__()
        self.block = ResBlock(cin, cout, groups)

    def forward(self, x):
        return self.block(x)


class UpConv(nn.Module):
    """(low (B, Cl, 3h, w), skip (B, Cs, 6h, 2w)) -> (B, Cout, 6h, 2w): nearest x2 upsample, concat [up, skip], GN,
    block."""

    def __init__(self, cin, cout, groups):
        super().__init__()
        self.norm1 = group_norm(cin, groups)
        self.block = ResBlock(cin, cout, groups)

    def forward(self, low, skip):
        up = F.interpolate(low, scale_factor=2.0, mode="nearest")
        return self.block(self.norm1(torch.cat([up, skip], 1)))


class TriplaneUNet(nn.Module):
    """(B, 3, C0, R, R) -> (B, 3, C0, R, R). Between levels 2x2 average pooling inside each plane."""

    def __init__(self, cfg: PartFieldConfig):
        super().__init__()
        ch = [cfg.unet_start * 2 ** i for i in range(cfg.unet_depth)]
        self.down_convs = nn.ModuleList(
            DownConv(cfg.z_channels if i == 0 else ch[i - 1], ch[i], cfg.groups) for i in range(cfg.unet_depth))
        self.up_convs = nn.ModuleList(
            UpConv(ch[i] + ch[i - 1], ch[i - 1], cfg.groups) for i in range(cfg.unet_depth - 1, 0, -1))
        self.norm_out = group_norm(ch[0], cfg.groups)
        self.conv_final = nn.Conv2d(ch[0], cfg.z_channels, 1)

    def forward(self, tp):
        x = roll(tp)
        skips = []
        for i, d in enumerate(self.down_convs):
            x = d(x)
            if i < len(self.down_convs) - 1:
                skips.append(x)
                x = F.avg_pool2d(x, 2)  # R is even at every level, so no window straddles two planes
        for u in self.up_convs:
            x = u(x, skips.pop())
        return unroll(self.conv_final(swish(self.norm_out(x))))


class PVCNN(nn.Module):
    def __init__(self, cfg: PartFieldConfig):
        super().__init__()
        self.cfg = cfg
        self.pc_encoder = PCEncoder(cfg)
        self.unet_encoder = TriplaneUNet(cfg)

    def forward(self, xyz):
        """xyz (B, N, 3) in [-1, 1] -> triplane (B, 3, C0, R, R).

        The official encoder centres the points to [-0.5, 0.5] ((xyz + 1) / 2 - 0.5), appends the point features
        (``pvcnn(points, points)``: the xyz again), doubles all six and pads two zero channels: PVCNN input
        (2 c, 2 xyz, 0, 0), its coordinates 2 c. The planes are scattered from the centred points."""
        B, N, _ = xyz.shape
        centred = (xyz + 1) / 2.0 - 0.5
        f = torch.cat([centred, xyz], -1).transpose(1, 2) * 2
        f = torch.cat([f, f.new_zeros(B, self.cfg.in_channels - 6, N)], 1)
        pf = self.pc_encoder(f, f[:, :3].transpose(1, 2))
        return self.unet_encoder(scatter_planes(pf, centred, self.cfg.z_res))


# ---------------------------------------------------------------------------------------------------------------
# 3. TriplaneTransformer


class TransformerLayer(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.self_attn = nn.MultiheadAttention(dim, heads, bias=False, batch_first=True)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Dropout(0.0), nn.Linear(4 * dim, dim))

    def forward(self, x):
        h = self.norm1(x)
        x = x + self.self_attn(h, h, h, need_weights=False)[0]
        return x + self.mlp(self.norm2(x))


class Transformer(nn.Module):
    def __init__(self, dim, layers, heads):
        super().__init__()
        self.layers = nn.ModuleList(TransformerLayer(dim, heads) for _ in range(layers))
        self.norm = nn.LayerNorm(dim, eps=1e-6)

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
        # (conv 3x3, ReLU, 2x2 max pool) x 2: R -> R / 4
        self.downsampler = nn.Sequential(nn.Conv2d(C, D, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2),
                                         nn.Conv2d(D, D, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2))
        up = cfg.z_res // cfg.low_res
        self.upsampler = nn.ConvTranspose2d(D, cfg.high_channels, up, stride=up)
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
