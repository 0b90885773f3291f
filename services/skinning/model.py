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

Official checkpoints (``SkinConfig.official()``, loaded by services.official.skinning): the same modules with small
options where the official ``SkinningNetStacked`` differs: per-head width ``dim_head`` (64: inner 512 at dim 768);
``official_layout`` (PointEmbed [sin(x B), cos(x B), x] with the stored ``basis`` buffer, one TAJA per block with a
(1,) scale, a separate context LayerNorm in the joint self-attention, no final LayerNorms, unmasked joint
embeddings); ``part_dim`` + ``partfield`` (PartField's 448-d feature -> Linear, SiLU, Linear, added to the point
embedding, instead of our heat prior; services.skinning.partfield); ``padded_slots`` (the caller pads to ``slots``
= 70 joints; masks filled with -float32.max after the TAJA bias is added, query masks on the joints->shape and
joints->points attentions so padded rows attend uniformly, and the softmax runs over all slots, padded ones
included). Our defaults leave all of these off.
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
    # --- options for the official checkpoints (services.official.skinning); the defaults are our own model ---
    dim_head: int = 0               # per-head width; 0 = dim // heads (ours). Official: 64 (inner 512 at dim 768)
    official_layout: bool = False   # official parameter layout: PointEmbed [sin, cos, x] with a stored ``basis``,
    #                                 TAJA per block (scale shape (1,)), a separate context norm in the joint
    #                                 self-attention, no final LayerNorms, joint embeddings not masked
    padded_slots: bool = False      # official padded-slot semantics: softmax over all J slots (padded included),
    #                                 masks filled with -float32.max, query masks (padded query rows attend
    #                                 uniformly); the caller pads to ``slots`` joints
    slots: int = 0                  # the official code's max_joints (70): inputs are padded to this many slots
    part_dim: int = 0               # >0: a part feature of this width (PartField: 448) -> Linear, SiLU, Linear
    partfield: dict | None = None   # services.skinning.partfield.PartFieldConfig as a dict: the model owns one

    @classmethod
    def paper(cls) -> "SkinConfig":
        """The official sizes: dim 768, 8 heads, depth 1, official shape encoder, no prior (PartField instead)."""
        return cls(use_prior=False, encoder=ShapeEncoderConfig.official().to_dict())

    @classmethod
    def small(cls) -> "SkinConfig":
        """The CPU size we ship: dim 128, 8 heads x 16, depth 1, ff x 2, the default small shape encoder."""
        return cls(dim=128, heads=8, ff_mult=2, taja_dim=32)

    @classmethod
    def official(cls, depth: int = 1, dim: int = 768, heads: int = 8, dim_head: int = 64, ff_mult: int = 4,
                 encoder: dict | None = None, partfield: dict | None = None) -> "SkinConfig":
        """The layout of the official ``SkinningNetStacked`` checkpoints (main.py defaults 768 / 8 / 64 / 4, TAJA,
        max_joints 70, PartField inside). ``encoder`` / ``partfield`` default to the full official sizes."""
        if partfield is None:
            from services.skinning.partfield import PartFieldConfig
            partfield = PartFieldConfig().to_dict()
        return cls(dim=dim, heads=heads, depth=depth, ff_mult=ff_mult, num_freqs=4, taja_bins=10, taja_dim=192,
                   use_prior=False, max_joints=1024, encoder=encoder or ShapeEncoderConfig.official().to_dict(),
                   dim_head=dim_head, official_layout=True, padded_slots=True, slots=70, part_dim=448,
                   partfield=partfield)

    def to_dict(self) -> dict:
        return asdict(self)


class PointEmbed(nn.Module):
    """(..., in_dim) -> (..., dim): sin/cos of x at frequencies pi 2^k (k < num_freqs), with x itself, then Linear.

    Our layout: [x, sin(e), cos(e)] with e = (x_0 f_0 .. x_0 f_K, x_1 f_0, ..), frequencies a non-persistent
    buffer. ``official=True``: [sin(x @ basis), cos(x @ basis), x] with ``basis`` (in_dim, in_dim * K) a stored
    (persistent) buffer, block-diagonal pi 2^k per input dimension (the official checkpoint carries it).
    """

    def __init__(self, dim: int, num_freqs: int = 4, in_dim: int = 6, official: bool = False):
        super().__init__()
        self.official = official
        freqs = math.pi * 2.0 ** torch.arange(num_freqs, dtype=torch.float32)
        if official:
            self.register_buffer("basis", torch.block_diag(*[freqs[None]] * in_dim))  # (in_dim, in_dim * K)
        else:
            self.register_buffer("freqs", freqs, persistent=False)
        self.proj = nn.Linear(in_dim * (2 * num_freqs + 1), dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.official:
            e = x @ self.basis
            return self.proj(torch.cat([e.sin(), e.cos(), x], dim=-1))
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

    q = Linear(D, H*dh), [k | v] = Linear(D, 2*H*dh) split in halves (heads contiguous), scale dh^-1/2, out
    Linear(H*dh, D). ``key_mask`` (B, Lk) bool keeps valid keys; ``bias`` (B, H, Lq, Lk) is added to the logits.

    Our semantics (``finfo_fill=False``): masked keys get -inf; query rows are never masked. Official
    (``finfo_fill=True``): the bias is added first, then every entry outside ``query_mask`` (B, Lq) x ``key_mask``
    is set to -float32.max, so a masked query row attends uniformly to all keys. ``separate_ctx_norm``: the
    self-attention normalises the context with its own LayerNorm (the official PreNorm's norm_context).
    """

    def __init__(self, dim: int, heads: int, self_attn: bool = False, dim_head: int = 0,
                 separate_ctx_norm: bool = False):
        super().__init__()
        self.heads = heads
        self.dh = dim_head or dim // heads
        inner = heads * self.dh
        self.self_attn = self_attn
        self.ln_q = nn.LayerNorm(dim)
        self.ln_kv = self.ln_q if self_attn and not separate_ctx_norm else nn.LayerNorm(dim)
        self.q = nn.Linear(dim, inner, bias=False)
        self.kv = nn.Linear(dim, 2 * inner, bias=False)
        self.proj = nn.Linear(inner, dim)

    def forward(self, x, ctx=None, key_mask=None, bias=None, query_mask=None, finfo_fill=False):
        B, Lq, _ = x.shape
        h, dh = self.heads, self.dh
        xq = self.ln_q(x)
        if ctx is None:
            kv_in = xq if self.ln_kv is self.ln_q else self.ln_kv(x)
        else:
            kv_in = self.ln_kv(ctx)
        q = self.q(xq).view(B, Lq, h, dh).transpose(1, 2)
        k, v = self.kv(kv_in).view(B, kv_in.shape[1], 2, h, dh).permute(2, 0, 3, 1, 4)
        mask = None
        if finfo_fill:
            if key_mask is not None or query_mask is not None:
                allowed = torch.ones(B, 1, Lq, kv_in.shape[1], dtype=torch.bool, device=q.device)
                if key_mask is not None:
                    allowed = allowed & key_mask[:, None, None, :]
                if query_mask is not None:
                    allowed = allowed & query_mask[:, None, :, None]
                base = torch.zeros((), dtype=q.dtype, device=q.device) if bias is None else bias
                mask = torch.where(allowed, base, torch.finfo(q.dtype).min)
            else:
                mask = bias
        else:
            if key_mask is not None:
                mask = torch.zeros(B, 1, 1, key_mask.shape[1], dtype=q.dtype, device=q.device)
                mask = mask.masked_fill(~key_mask[:, None, None, :], float("-inf"))
            if bias is not None:
                mask = bias if mask is None else bias + mask
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.proj(y.transpose(1, 2).reshape(B, Lq, h * dh))


class TAJA(nn.Module):
    """Topology-aware joint attention bias: (B, J, J) hop distances, (B, J) mask -> (B, H, J, J)."""

    def __init__(self, cfg: SkinConfig):
        super().__init__()
        self.bins = cfg.taja_bins
        self.embed = nn.Embedding(cfg.taja_bins, cfg.taja_dim)
        self.to_heads = nn.Linear(cfg.taja_dim, cfg.heads)
        init = torch.tensor(float(cfg.taja_scale_init))
        self.scale = nn.Parameter(init.reshape(1) if cfg.official_layout else init)  # official: shape (1,)

    def forward(self, dist: torch.Tensor, joint_mask: torch.Tensor) -> torch.Tensor:
        pair = joint_mask[:, :, None] & joint_mask[:, None, :]
        d = torch.where(pair, dist, torch.zeros_like(dist)).clamp(0, self.bins - 1).long()
        bias = self.to_heads(self.embed(d)) * self.scale  # (B, J, J, H)
        bias = bias * pair[..., None]
        return bias.permute(0, 3, 1, 2)


class SkinningBlock(nn.Module):
    """One block. With ``official_layout`` it owns its TAJA (the official per-block rel_pos_*); with
    ``padded_slots`` the masks follow the official code (see :class:`Attention`; found against the compat vectors):
    the joint self-attention masks keys, joints->shape and joints->points mask queries (padded joint rows attend
    uniformly), points->joints masks keys, points->shape is unmasked."""

    def __init__(self, cfg: SkinConfig):
        super().__init__()
        D, H, m, dh = cfg.dim, cfg.heads, cfg.ff_mult, cfg.dim_head
        sep = cfg.official_layout
        self.official = cfg.padded_slots
        self.joint_self = Attention(D, H, self_attn=True, dim_head=dh, separate_ctx_norm=sep)
        self.point_shape = Attention(D, H, dim_head=dh)
        self.joint_shape = Attention(D, H, dim_head=dh)
        self.joint_point = Attention(D, H, dim_head=dh)
        self.point_joint = Attention(D, H, dim_head=dh)
        self.ff = nn.ModuleList(GEGLU(D, m) for _ in range(5))
        if cfg.official_layout:
            self.taja = TAJA(cfg)

    def _masks(self, name: str, joint_mask):
        """(key_mask, query_mask) of sub-layer ``name`` for the joint mask (B, J)."""
        if not self.official:
            return {"joint_self": (joint_mask, None), "point_joint": (joint_mask, None)}.get(name, (None, None))
        return OFFICIAL_MASKS[name](joint_mask)

    def _attn(self, name, x, ctx, joint_mask, bias=None):
        km, qm = self._masks(name, joint_mask)
        return getattr(self, name)(x, ctx, key_mask=km, bias=bias, query_mask=qm, finfo_fill=self.official)

    def joints_step(self, joints, shape, joint_mask, taja_bias):
        """Sub-layers 1 and 3 (they need no points)."""
        joints = joints + self._attn("joint_self", joints, None, joint_mask, bias=taja_bias)
        joints = joints + self.ff[0](joints)
        joints = joints + self._attn("joint_shape", joints, shape, joint_mask)
        return joints + self.ff[2](joints)

    def points_shape(self, points, shape):
        """Sub-layer 2 (per point)."""
        points = points + self.point_shape(points, shape)
        return points + self.ff[1](points)

    def joints_points(self, joints, points, joint_mask=None):
        """Sub-layer 4: joints read all points."""
        joints = joints + self._attn("joint_point", joints, points, joint_mask)
        return joints + self.ff[3](joints)

    def points_joints(self, points, joints, joint_mask):
        """Sub-layer 5 (per point)."""
        points = points + self._attn("point_joint", points, joints, joint_mask)
        return points + self.ff[4](points)


# The official masks per sub-layer: joint mask (B, J) -> (key_mask, query_mask).
OFFICIAL_MASKS = {
    "joint_self": lambda m: (m, None),
    "joint_shape": lambda m: (None, m),
    "joint_point": lambda m: (None, m),
    "point_joint": lambda m: (m, None),
}


class SkinningNet(nn.Module):
    """The skinning network; see the module docstring. With ``SkinConfig.official()`` it has the official
    ``SkinningNetStacked`` layout and semantics (services.official.skinning maps the checkpoint's keys)."""

    def __init__(self, cfg: SkinConfig | None = None):
        super().__init__()
        cfg = cfg or SkinConfig()
        self.cfg = cfg
        D = cfg.dim
        off = cfg.official_layout
        enc_cfg = ShapeEncoderConfig(**cfg.encoder)
        self.encoder = ShapeEncoder(enc_cfg)
        self.shape_proj = nn.Identity() if enc_cfg.width == D else nn.Linear(enc_cfg.width, D)
        self.point_embed = PointEmbed(D, cfg.num_freqs, official=off)
        self.joint_embed = PointEmbed(D, cfg.num_freqs, official=off)
        if cfg.use_prior:
            self.part_embed = nn.Sequential(PointEmbed(D, cfg.num_freqs), nn.SiLU(), nn.Linear(D, D))
            self.prior_gain = nn.Parameter(torch.tensor(float(cfg.prior_init)))
        if cfg.part_dim:
            self.part_proj = nn.Sequential(nn.Linear(cfg.part_dim, D), nn.SiLU(), nn.Linear(D, D))
        if cfg.partfield is not None:
            from services.skinning.partfield import PartField, PartFieldConfig
            self.part_field = PartField(PartFieldConfig(**cfg.partfield))
        if not off:
            self.taja = TAJA(cfg)
        self.blocks = nn.ModuleList(SkinningBlock(cfg) for _ in range(cfg.depth))
        if not off:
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

    def shape_tokens(self, points: torch.Tensor, encoder_points: torch.Tensor | None = None) -> torch.Tensor:
        """(B, N, 6) points -> (B, 257, dim) shape tokens. ``encoder_points`` (B, M, 6) gives the encoder's input
        (xyz already in its frame, + normals) directly (the official pipeline's ``pc_w_norm``)."""
        if encoder_points is not None:
            return self.shape_proj(self.encoder(encoder_points[..., :3], encoder_points[..., 3:]))
        return self.shape_proj(self.encoder(to_encoder_frame(points[..., :3]), points[..., 3:]))

    def part_features(self, points: torch.Tensor) -> torch.Tensor:
        """(B, N, 6) points in [-0.5, 0.5] -> (B, N, part_dim) PartField features (it sees xyz x 2)."""
        return self.part_field(2.0 * points[..., :3])

    def forward(self, points, bones, dist, joint_mask=None, prior=None, target=None, *, part_feats=None,
                shape=None, encoder_points=None, trace: dict | None = None):
        """-> weights (B, N, J) (softmax over valid joints; padded columns 0), or with ``target`` (B, N, J) the
        soft-target cross-entropy loss (a scalar; the paper's CE over joints, averaged over points).

        With ``padded_slots`` the softmax runs over all J slots (the official output; padded columns are not 0).
        ``part_feats`` (B, N, part_dim) replaces the PartField output; ``shape`` (B, T, dim) replaces the shape
        tokens; ``encoder_points`` see :meth:`shape_tokens`. ``trace``: a dict that receives intermediates
        (point_in, joint_in, taja_bias, block{i}_points / block{i}_joints) for equivalence tests."""
        cfg = self.cfg
        joint_mask = self._check(points, bones, dist, joint_mask, prior)
        if shape is None:
            shape = self.shape_tokens(points, encoder_points)
        taja_bias = None if cfg.official_layout else self.taja(dist, joint_mask)
        joints = self.joint_embed(bones)
        if not cfg.official_layout:
            joints = joints * joint_mask[..., None]
        if cfg.part_dim and part_feats is None:
            if cfg.partfield is None:
                raise ValueError("this model takes part features: pass part_feats (B, N, part_dim)")
            part_feats = torch.cat([self.part_features(points[:, i:i + cfg.point_chunk])
                                    for i in range(0, points.shape[1], cfg.point_chunk)], dim=1)
        chunk = points.shape[1] if self.training or target is not None else cfg.point_chunk
        logp = None if prior is None else torch.log(prior.clamp_min(0) + cfg.prior_eps)

        def embed_points(sl):
            p = self.point_embed(points[:, sl])
            if cfg.use_prior:
                expected = torch.einsum("bnj,bjc->bnc", prior[:, sl] * joint_mask[:, None, :], bones)
                expected = expected / (prior[:, sl] * joint_mask[:, None, :]).sum(-1, keepdim=True).clamp_min(1e-6)
                p = p + self.part_embed(expected)
            if cfg.part_dim:
                p = self.part_proj(part_feats[:, sl]) + p
            return p

        slices = [slice(i, i + chunk) for i in range(0, points.shape[1], chunk)]
        # the point path is per point except for sub-layer 4 (joints read all points): keep per-chunk states
        states = [embed_points(sl) for sl in slices]
        if trace is not None:
            trace["point_in"], trace["joint_in"] = torch.cat(states, dim=1), joints
        for i, blk in enumerate(self.blocks):
            bias = blk.taja(dist, joint_mask) if cfg.official_layout else taja_bias
            if trace is not None:
                trace[f"block{i}_taja_bias"] = bias
            joints = blk.joints_step(joints, shape, joint_mask, bias)
            states = [blk.points_shape(p, shape) for p in states]
            joints = blk.joints_points(joints, torch.cat(states, dim=1) if len(states) > 1 else states[0],
                                       joint_mask)
            states = [blk.points_joints(p, joints, joint_mask) for p in states]
            if trace is not None:
                trace[f"block{i}_points"], trace[f"block{i}_joints"] = torch.cat(states, dim=1), joints
        jn = F.normalize(joints if cfg.official_layout else self.ln_j(joints), dim=-1)
        scale = self.sim_scale.abs() + 1e-9
        outs = []
        for sl, p in zip(slices, states):
            pn = F.normalize(p if cfg.official_layout else self.ln_p(p), dim=-1)
            logits = torch.einsum("bnd,bjd->bnj", pn, jn) * scale
            if logp is not None:
                logits = logits + self.prior_gain * logp[:, sl]
            if not cfg.padded_slots:
                logits = logits.masked_fill(~joint_mask[:, None, :], float("-inf"))
            outs.append(logits)
        logits = torch.cat(outs, dim=1) if len(outs) > 1 else outs[0]
        if target is None:
            return torch.softmax(logits, dim=-1)
        logq = torch.log_softmax(logits, dim=-1).masked_fill(~joint_mask[:, None, :], 0.0)
        return -(target * logq).sum(-1).mean()
