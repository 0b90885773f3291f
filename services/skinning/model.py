"""The skinning network (method notes §3.2), nanoGPT style: one config, small modules, one forward.

Inputs, all in the evaluation frame ([-0.5, 0.5]):
- points (B, N, 6): surface samples, xyz + unit normal;
- bones (B, J, 6): per joint (parent xyz, joint xyz), the root repeating itself; padded rows are ignored;
- dist (B, J, J) long: hop distances on the skeleton graph (any value on padded pairs);
- joint_mask (B, J) bool: True for real joints (default: all);
- prior (B, N, J) optional: a part-aware prior, the geometric fallback's heat weights at the points (rows ~1).

Embeddings: points = PointEmbed(xyz, normal) [+ part feature]; joints = PointEmbed(bone 6-D). PointEmbed is the
official sin/cos at frequencies pi * 2^k (k < ``num_freqs``) of the 6 inputs, concatenated with the raw 6, then a
Linear. PartField (the official part feature) is not available: with ``use_prior`` the part feature is
MLP(PointEmbed(prior @ bones)), i.e. the bone coordinates the heat weights expect for the point, and the head adds
``prior_gain * log(prior + 1e-4)`` to the logits (gain learnable, init ``prior_init``), so training starts from the
geometric answer and learns corrections. Shape tokens come from services.skeleton.shape_encoder (trained jointly;
Linear to ``dim`` when its width differs).

Block (repeated ``depth`` times), every sub-layer pre-norm (LayerNorm on query and context), residual, followed by
a residual GEGLU feed-forward: (1) joint self-attention with TAJA, keys masked to valid joints; (2) points attend
to shape tokens; (3) joints attend to shape tokens; (4) joints attend to points; (5) points attend to joints (keys
masked to valid joints). TAJA: hop distances clamped to [0, taja_bins - 1] -> Embedding(taja_bins, taja_dim) ->
Linear(taja_dim, heads) -> times a learnable scale (init 0.1), added to the logits; pairs with a padded joint get 0.

Head: cosine similarity of L2-normalised point and joint features (after a final LayerNorm each) times (|s| + 1e-9) (s learnable, init 1), the
prior bias, then softmax over the **valid** joints only (padded columns get exactly 0).

Joint count: no fixed slots; any J up to ``max_joints`` (default 1024) works, batched with padding. Points never
attend to each other, so in eval mode the point path runs in chunks of ``point_chunk`` points and memory grows as
point_chunk x J x heads (sub-layer 5 and the head) plus J x J x heads (TAJA). Beyond ``max_joints`` the forward
raises ValueError (a guard against a runaway skeleton, not an architectural limit; raise it in the config).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from services.skeleton.shape_encoder import ShapeEncoder, ShapeEncoderConfig, to_encoder_frame


@dataclass
class SkinConfig:
    dim: int = 768
    heads: int = 8
    depth: int = 1
    ff_mult: int = 4
    num_freqs: int = 4
    taja_bins: int = 10
    taja_dim: int = 192
    taja_scale_init: float = 0.1
    use_prior: bool = True
    prior_init: float = 1.0
    prior_eps: float = 1e-4
    max_joints: int = 1024
    point_chunk: int = 4096
    encoder: dict = field(default_factory=lambda: ShapeEncoderConfig().to_dict())

    @classmethod
    def paper(cls) -> "SkinConfig":
        """The official sizes: dim 768, 8 heads, depth 1, official shape encoder, no prior (PartField instead)."""
        return cls(use_prior=False, encoder=ShapeEncoderConfig.official().to_dict())

    @classmethod
    def small(cls) -> "SkinConfig":
        """The CPU size we ship: dim 128, 8 heads x 16, depth 1, ff x 2, the default small shape encoder."""
        return cls(dim=128, heads=8, ff_mult=2, taja_dim=32)

    def to_dict(self) -> dict:
        return asdict(self)


class PointEmbed(nn.Module):
    """(..., 6) -> (..., dim): [x, sin(pi 2^k x), cos(pi 2^k x)] for k < num_freqs, then Linear."""

    def __init__(self, dim: int, num_freqs: int = 4, in_dim: int = 6):
        super().__init__()
        self.register_buffer("freqs", math.pi * 2.0 ** torch.arange(num_freqs, dtype=torch.float32),
                             persistent=False)
        self.proj = nn.Linear(in_dim * (2 * num_freqs + 1), dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        e = (x[..., None] * self.freqs).flatten(-2)
        return self.proj(torch.cat([x, e.sin(), e.cos()], dim=-1))


class GEGLU(nn.Module):
    """Pre-norm feed-forward: LN -> Linear(dim, 2 * mult * dim) -> a * gelu(g) -> Linear(mult * dim, dim)."""

    def __init__(self, dim: int, mult: int):
        super().__init__()
        self.ln = nn.LayerNorm(dim)
        self.inp = nn.Linear(dim, 2 * mult * dim)
        self.out = nn.Linear(mult * dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a, g = self.inp(self.ln(x)).chunk(2, dim=-1)
        return self.out(a * F.gelu(g))


class Attention(nn.Module):
    """Pre-norm multi-head attention: x (B, Lq, D) attends to ctx (B, Lk, D) (ctx = x for self-attention).

    ``key_mask`` (B, Lk) bool keeps valid keys; ``bias`` (B, H, Lq, Lk) is added to the logits. Query rows whose
    keys are all masked (padded joints) attend to every key instead, so no NaN appears; their outputs are unused.
    """

    def __init__(self, dim: int, heads: int, self_attn: bool = False):
        super().__init__()
        self.heads = heads
        self.ln_q = nn.LayerNorm(dim)
        self.ln_kv = self.ln_q if self_attn else nn.LayerNorm(dim)
        self.q = nn.Linear(dim, dim, bias=False)
        self.kv = nn.Linear(dim, 2 * dim, bias=False)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x, ctx=None, key_mask=None, bias=None):
        B, Lq, D = x.shape
        h = self.heads
        xq = self.ln_q(x)
        kv_in = xq if ctx is None else self.ln_kv(ctx)
        q = self.q(xq).view(B, Lq, h, D // h).transpose(1, 2)
        k, v = self.kv(kv_in).view(B, kv_in.shape[1], 2, h, D // h).permute(2, 0, 3, 1, 4)
        mask = None
        if key_mask is not None:
            mask = torch.zeros(B, 1, 1, key_mask.shape[1], dtype=q.dtype, device=q.device)
            mask = mask.masked_fill(~key_mask[:, None, None, :], float("-inf"))
        if bias is not None:
            mask = bias if mask is None else bias + mask
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.proj(y.transpose(1, 2).reshape(B, Lq, D))


class TAJA(nn.Module):
    """Topology-aware joint attention bias: (B, J, J) hop distances, (B, J) mask -> (B, H, J, J)."""

    def __init__(self, cfg: SkinConfig):
        super().__init__()
        self.bins = cfg.taja_bins
        self.embed = nn.Embedding(cfg.taja_bins, cfg.taja_dim)
        self.to_heads = nn.Linear(cfg.taja_dim, cfg.heads)
        self.scale = nn.Parameter(torch.tensor(float(cfg.taja_scale_init)))

    def forward(self, dist: torch.Tensor, joint_mask: torch.Tensor) -> torch.Tensor:
        pair = joint_mask[:, :, None] & joint_mask[:, None, :]
        d = torch.where(pair, dist, torch.zeros_like(dist)).clamp(0, self.bins - 1).long()
        bias = self.to_heads(self.embed(d)) * self.scale  # (B, J, J, H)
        bias = bias * pair[..., None]
        return bias.permute(0, 3, 1, 2)


class SkinningBlock(nn.Module):
    def __init__(self, cfg: SkinConfig):
        super().__init__()
        D, H, m = cfg.dim, cfg.heads, cfg.ff_mult
        self.joint_self = Attention(D, H, self_attn=True)
        self.point_shape = Attention(D, H)
        self.joint_shape = Attention(D, H)
        self.joint_point = Attention(D, H)
        self.point_joint = Attention(D, H)
        self.ff = nn.ModuleList(GEGLU(D, m) for _ in range(5))

    def joints_step(self, joints, shape, joint_mask, taja_bias):
        """Sub-layers 1 and 3 (they need no points)."""
        joints = joints + self.joint_self(joints, key_mask=joint_mask, bias=taja_bias)
        joints = joints + self.ff[0](joints)
        joints = joints + self.joint_shape(joints, shape)
        return joints + self.ff[2](joints)

    def points_shape(self, points, shape):
        """Sub-layer 2 (per point)."""
        points = points + self.point_shape(points, shape)
        return points + self.ff[1](points)

    def joints_points(self, joints, points):
        """Sub-layer 4: joints read all points."""
        joints = joints + self.joint_point(joints, points)
        return joints + self.ff[3](joints)

    def points_joints(self, points, joints, joint_mask):
        """Sub-layer 5 (per point)."""
        points = points + self.point_joint(points, joints, key_mask=joint_mask)
        return points + self.ff[4](points)


class SkinningNet(nn.Module):
    def __init__(self, cfg: SkinConfig | None = None):
        super().__init__()
        cfg = cfg or SkinConfig()
        self.cfg = cfg
        D = cfg.dim
        enc_cfg = ShapeEncoderConfig(**cfg.encoder)
        self.encoder = ShapeEncoder(enc_cfg)
        self.shape_proj = nn.Identity() if enc_cfg.width == D else nn.Linear(enc_cfg.width, D)
        self.point_embed = PointEmbed(D, cfg.num_freqs)
        self.joint_embed = PointEmbed(D, cfg.num_freqs)
        if cfg.use_prior:
            self.part_embed = nn.Sequential(PointEmbed(D, cfg.num_freqs), nn.SiLU(), nn.Linear(D, D))
            self.prior_gain = nn.Parameter(torch.tensor(float(cfg.prior_init)))
        self.taja = TAJA(cfg)
        self.blocks = nn.ModuleList(SkinningBlock(cfg) for _ in range(cfg.depth))
        self.ln_p = nn.LayerNorm(D)
        self.ln_j = nn.LayerNorm(D)
        self.sim_scale = nn.Parameter(torch.tensor(1.0))

    def num_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def _check(self, points, bones, dist, joint_mask, prior):
        B, N, _ = points.shape
        J = bones.shape[1]
        if points.shape[-1] != 6 or bones.shape[-1] != 6:
            raise ValueError(f"points must be (B, N, 6) and bones (B, J, 6), got {tuple(points.shape)}, "
                             f"{tuple(bones.shape)}")
        if J == 0:
            raise ValueError("the skeleton has no joints")
        if J > self.cfg.max_joints:
            raise ValueError(f"{J} joints exceed this model's max_joints={self.cfg.max_joints} (memory grows as "
                             f"point_chunk x J and J^2; raise SkinConfig.max_joints to allow more)")
        if dist.shape != (B, J, J):
            raise ValueError(f"dist must be (B, J, J) = {(B, J, J)}, got {tuple(dist.shape)}")
        if joint_mask is None:
            joint_mask = torch.ones(B, J, dtype=torch.bool, device=bones.device)
        if not joint_mask.any(dim=1).all():
            raise ValueError("every shape needs at least one valid joint")
        if self.cfg.use_prior and prior is None:
            raise ValueError("this model was trained with use_prior: pass the (B, N, J) prior")
        return joint_mask

    def forward(self, points, bones, dist, joint_mask=None, prior=None, target=None):
        """-> weights (B, N, J) (softmax over valid joints; padded columns 0), or with ``target`` (B, N, J) the
        soft-target cross-entropy loss (a scalar; the paper's CE over joints, averaged over points)."""
        joint_mask = self._check(points, bones, dist, joint_mask, prior)
        xyz, nrm = points[..., :3], points[..., 3:]
        shape = self.shape_proj(self.encoder(to_encoder_frame(xyz), nrm))
        taja_bias = self.taja(dist, joint_mask)
        joints = self.joint_embed(bones) * joint_mask[..., None]
        chunk = points.shape[1] if self.training or target is not None else self.cfg.point_chunk
        logp = None if prior is None else torch.log(prior.clamp_min(0) + self.cfg.prior_eps)

        def embed_points(sl):
            p = self.point_embed(points[:, sl])
            if self.cfg.use_prior:
                expected = torch.einsum("bnj,bjc->bnc", prior[:, sl] * joint_mask[:, None, :], bones)
                expected = expected / (prior[:, sl] * joint_mask[:, None, :]).sum(-1, keepdim=True).clamp_min(1e-6)
                p = p + self.part_embed(expected)
            return p

        slices = [slice(i, i + chunk) for i in range(0, points.shape[1], chunk)]
        # the point path is per point except for sub-layer 4 (joints read all points): keep per-chunk states
        states = [embed_points(sl) for sl in slices]
        for blk in self.blocks:
            joints = blk.joints_step(joints, shape, joint_mask, taja_bias)
            states = [blk.points_shape(p, shape) for p in states]
            joints = blk.joints_points(joints, torch.cat(states, dim=1) if len(states) > 1 else states[0])
            states = [blk.points_joints(p, joints, joint_mask) for p in states]
        jn = F.normalize(self.ln_j(joints), dim=-1)
        scale = self.sim_scale.abs() + 1e-9
        outs = []
        for sl, p in zip(slices, states):
            logits = torch.einsum("bnd,bjd->bnj", F.normalize(self.ln_p(p), dim=-1), jn) * scale
            if logp is not None:
                logits = logits + self.prior_gain * logp[:, sl]
            logits = logits.masked_fill(~joint_mask[:, None, :], float("-inf"))
            outs.append(logits)
        logits = torch.cat(outs, dim=1) if len(outs) > 1 else outs[0]
        if target is None:
            return torch.softmax(logits, dim=-1)
        logq = torch.log_softmax(logits, dim=-1).masked_fill(~joint_mask[:, None, :], 0.0)
        return -(target * logq).sum(-1).mean()
