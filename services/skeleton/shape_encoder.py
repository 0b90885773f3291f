"""Michelangelo-style shape encoder (method notes §2.2): (B, N, 3) points + (B, N, 3) normals -> (B, 257, D).

Layout, as the ``shapevae-256`` "aligned shape latents" encoder used by Puppeteer's skeleton and skinning stages:

1. :class:`FourierEmbedder`: xyz -> [xyz, sin(2^k xyz), cos(2^k xyz)] for k = 0..num_freqs-1 (``include_pi`` false),
   3 x (2 x 8 + 1) = 51 dims; the 3 normal components are appended raw (54) and a Linear maps to ``width``.
2. ``num_latents + 1`` learned queries (one "shape embed" CLS + the latents) read the points through **one**
   cross-attention block (with ``point_queries`` the latent queries are instead the embeddings of ``num_latents``
   farthest-point samples of the input, as 3DShape2VecSet: each latent starts anchored at a place on the surface,
   which a small model trained from scratch needs to tell shapes apart; the CLS query stays learned), then
   ``self_layers`` self-attention blocks (pre-LN, GELU MLP x 4), then ``ln_post``.
3. CLS (index 0) is returned as is. The latents go through the KL bottleneck at its **posterior mode**
   (``pre_kl``: width -> 2 x embed_dim, keep the mean; ``post_kl``: embed_dim -> width; deterministic) and
   ``decoder_layers`` more self-attention blocks (the official 16-layer "decoder"). ``embed_dim = 0`` skips the
   bottleneck.

Output: (B, 1 + num_latents, width) shape tokens; with the defaults 257 tokens. Projection to a consumer's width
(e.g. Linear 768 -> 1024 in the skeleton decoder) is the consumer's job.

Input frame: the official encoder takes points centred at their bbox midpoint and scaled to max |coord| = 0.9995
(:func:`to_encoder_frame`); normals are unit vectors.

``ShapeEncoderConfig()`` is a small CPU default (width 128, 2 self layers, 1 decoder layer);
``ShapeEncoderConfig.official()`` gives the shapevae-256 sizes (width 768, 12 heads, 8 + 16 layers, embed_dim 64).
No pretrained weights exist here; the encoder is trained with its consumer.

Stable interface (the skinning network imports it): ``ShapeEncoderConfig``, ``ShapeEncoder(cfg)``,
``ShapeEncoder.forward(points, normals) -> (B, 1 + num_latents, width)``, ``ShapeEncoder.num_tokens``,
``ShapeEncoder.width``, ``FourierEmbedder``, ``to_encoder_frame``; the stages of ``forward`` are public too
(``encode_latents``, ``kl_mode``, ``decode_latents``), so tests can compare intermediates with Michelangelo's.
Official Michelangelo weights map onto this module with ``services.official.michelangelo.map_michelangelo`` (its
per-head [q|k|v] packing is undone there; q.k scaled by d^-1/2 overall, as SDPA does; exact GELU; pre-LN).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from services.geometry.surface_samples import farthest_point_indices


@dataclass
class ShapeEncoderConfig:
    """Sizes of :class:`ShapeEncoder`. Defaults: small enough to train on 2 CPU cores."""

    width: int = 128            # token width D
    heads: int = 4
    num_latents: int = 256      # + 1 CLS token -> 257 shape tokens
    num_freqs: int = 8          # Fourier frequencies 2^0 .. 2^(num_freqs-1)
    include_pi: bool = False    # multiply frequencies by pi (Michelangelo's shapevae: False)
    use_normals: bool = True    # append the raw normals to the embedding (54 dims)
    self_layers: int = 2        # self-attention blocks after the cross-attention (official 8)
    embed_dim: int = 32         # KL bottleneck width (official 64); 0 = no bottleneck
    decoder_layers: int = 1     # self-attention blocks after post_kl (official 16)
    mlp_ratio: int = 4
    qkv_bias: bool = False
    init_scale: float = 0.25
    point_queries: bool = False  # latent queries = embedded farthest-point samples (official: learned)

    @classmethod
    def official(cls) -> "ShapeEncoderConfig":
        """The shapevae-256 sizes (method notes §2.2)."""
        return cls(width=768, heads=12, num_latents=256, num_freqs=8, self_layers=8, embed_dim=64,
                   decoder_layers=16)

    def to_dict(self) -> dict:
        return asdict(self)


def to_encoder_frame(xyz: torch.Tensor, max_abs: float = 0.9995) -> torch.Tensor:
    """(B, N, 3) or (N, 3) points -> the same shape, centred at each cloud's bbox midpoint, max |coord| = max_abs."""
    lo = xyz.amin(dim=-2, keepdim=True)
    hi = xyz.amax(dim=-2, keepdim=True)
    center = (lo + hi) / 2
    extent = (hi - center).amax(dim=-1, keepdim=True).clamp_min(1e-12)
    return (xyz - center) * (max_abs / extent)


class FourierEmbedder(nn.Module):
    """(..., 3) -> (..., 3 x (2 x num_freqs + 1)): [x, sin(f x), cos(f x)] with f = 2^0 .. 2^(num_freqs-1)."""

    def __init__(self, num_freqs: int = 8, include_pi: bool = False, input_dim: int = 3):
        super().__init__()
        freqs = 2.0 ** torch.arange(num_freqs, dtype=torch.float32)
        if include_pi:
            freqs = freqs * math.pi
        self.register_buffer("freqs", freqs, persistent=False)
        self.out_dim = input_dim * (2 * num_freqs + 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        emb = (x[..., None] * self.freqs).flatten(-2)  # (..., 3 * num_freqs), per input dim then per frequency
        return torch.cat([x, emb.sin(), emb.cos()], dim=-1)


class _Attention(nn.Module):
    """Multi-head attention (PyTorch SDPA); q from ``x`` (B, Lq, D), k/v from ``ctx`` (B, Lk, D)."""

    def __init__(self, width: int, heads: int, qkv_bias: bool):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(width, width, bias=qkv_bias)
        self.kv = nn.Linear(width, 2 * width, bias=qkv_bias)
        self.proj = nn.Linear(width, width)

    def forward(self, x: torch.Tensor, ctx: torch.Tensor) -> torch.Tensor:
        B, Lq, D = x.shape
        h = self.heads
        q = self.q(x).view(B, Lq, h, D // h).transpose(1, 2)
        k, v = self.kv(ctx).view(B, ctx.shape[1], 2, h, D // h).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v)
        return self.proj(y.transpose(1, 2).reshape(B, Lq, D))


class _MLP(nn.Sequential):
    def __init__(self, width: int, ratio: int):
        super().__init__(nn.Linear(width, width * ratio), nn.GELU(), nn.Linear(width * ratio, width))


class CrossBlock(nn.Module):
    """x (B, Lq, D), data (B, N, D) -> (B, Lq, D): x + attn(ln(x), ln(data)), then x + mlp(ln(x))."""

    def __init__(self, width: int, heads: int, qkv_bias: bool, mlp_ratio: int):
        super().__init__()
        self.ln_q, self.ln_kv, self.ln_mlp = nn.LayerNorm(width), nn.LayerNorm(width), nn.LayerNorm(width)
        self.attn = _Attention(width, heads, qkv_bias)
        self.mlp = _MLP(width, mlp_ratio)

    def forward(self, x: torch.Tensor, data: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.ln_q(x), self.ln_kv(data))
        return x + self.mlp(self.ln_mlp(x))


class SelfBlock(nn.Module):
    """(B, L, D) -> (B, L, D): pre-LN self-attention and MLP, both residual."""

    def __init__(self, width: int, heads: int, qkv_bias: bool, mlp_ratio: int):
        super().__init__()
        self.ln_attn, self.ln_mlp = nn.LayerNorm(width), nn.LayerNorm(width)
        self.attn = _Attention(width, heads, qkv_bias)
        self.mlp = _MLP(width, mlp_ratio)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.ln_attn(x)
        x = x + self.attn(h, h)
        return x + self.mlp(self.ln_mlp(x))


class ShapeEncoder(nn.Module):
    """points (B, N, 3) in the encoder frame, normals (B, N, 3) -> shape tokens (B, 1 + num_latents, width)."""

    def __init__(self, cfg: ShapeEncoderConfig | None = None):
        super().__init__()
        cfg = cfg or ShapeEncoderConfig()
        self.cfg = cfg
        self.fourier = FourierEmbedder(cfg.num_freqs, cfg.include_pi)
        in_dim = self.fourier.out_dim + (3 if cfg.use_normals else 0)
        self.input_proj = nn.Linear(in_dim, cfg.width)
        # learned queries: CLS + latents, or only CLS when the latents start from farthest-point samples
        self.query = nn.Parameter(torch.randn(1 if cfg.point_queries else 1 + cfg.num_latents, cfg.width) * 0.02)
        self.cross = CrossBlock(cfg.width, cfg.heads, cfg.qkv_bias, cfg.mlp_ratio)
        self.self_blocks = nn.ModuleList(
            SelfBlock(cfg.width, cfg.heads, cfg.qkv_bias, cfg.mlp_ratio) for _ in range(cfg.self_layers))
        self.ln_post = nn.LayerNorm(cfg.width)
        if cfg.embed_dim > 0:
            self.pre_kl = nn.Linear(cfg.width, 2 * cfg.embed_dim)
            self.post_kl = nn.Linear(cfg.embed_dim, cfg.width)
        self.decoder_blocks = nn.ModuleList(
            SelfBlock(cfg.width, cfg.heads, cfg.qkv_bias, cfg.mlp_ratio) for _ in range(cfg.decoder_layers))
        self._init(cfg)

    def _init(self, cfg: ShapeEncoderConfig) -> None:
        std = cfg.init_scale * math.sqrt(1.0 / cfg.width)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, std=std)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        nn.init.normal_(self.query, std=std)

    @property
    def num_tokens(self) -> int:
        """Shape tokens per cloud: 1 + num_latents (257 by default)."""
        return 1 + self.cfg.num_latents

    @property
    def width(self) -> int:
        return self.cfg.width

    def embed(self, points: torch.Tensor, normals: torch.Tensor | None) -> torch.Tensor:
        """(B, N, 3), (B, N, 3) -> (B, N, width) point features."""
        feats = self.fourier(points)
        if self.cfg.use_normals:
            if normals is None:
                raise ValueError("this encoder was configured with use_normals=True: pass normals")
            feats = torch.cat([feats, normals], dim=-1)
        return self.input_proj(feats)

    def encode_latents(self, points: torch.Tensor, normals: torch.Tensor | None = None,
                       anchors: torch.Tensor | None = None) -> torch.Tensor:
        """(B, N, 3), (B, N, 3) -> (B, 1 + num_latents, width): cross block, self blocks, ``ln_post`` (Michelangelo's
        ``encode_latents``: row 0 = CLS, rows 1.. = latents before the KL bottleneck). ``anchors`` (B, num_latents)
        int64: the points the latent queries start from (``point_queries``); by default a
        farthest-point sample of ``points`` (:func:`services.geometry.surface_samples.farthest_point_indices`)."""
        if points.dim() == 2:
            points = points[None]
            normals = None if normals is None else normals[None]
        data = self.embed(points, normals)
        x = self.query[None].expand(points.shape[0], -1, -1)
        if self.cfg.point_queries:
            if anchors is None:
                with torch.no_grad():
                    anchors = farthest_point_indices(points, self.cfg.num_latents)
            x = torch.cat([x, torch.gather(data, 1, anchors[..., None].expand(-1, -1, data.shape[-1]))], dim=1)
        x = self.cross(x, data)
        for blk in self.self_blocks:
            x = blk(x)
        return self.ln_post(x)

    def kl_mode(self, latents: torch.Tensor) -> torch.Tensor:
        """(B, L, width) latents -> (B, L, embed_dim) posterior mean (= mode) of ``pre_kl``; identity without one."""
        if self.cfg.embed_dim > 0:
            return self.pre_kl(latents)[..., : self.cfg.embed_dim]
        return latents

    def decode_latents(self, mode: torch.Tensor) -> torch.Tensor:
        """(B, L, embed_dim) -> (B, L, width): ``post_kl`` then the ``decoder_layers`` self blocks."""
        lat = self.post_kl(mode) if self.cfg.embed_dim > 0 else mode
        for blk in self.decoder_blocks:
            lat = blk(lat)
        return lat

    def forward(self, points: torch.Tensor, normals: torch.Tensor | None = None,
                anchors: torch.Tensor | None = None) -> torch.Tensor:
        """points (B, N, 3) (max |coord| ~ 1), normals (B, N, 3) -> (B, 1 + num_latents, width) float tokens:
        CLS from :meth:`encode_latents`, then ``decode_latents(kl_mode(latents))``."""
        x = self.encode_latents(points, normals, anchors)
        return torch.cat([x[:, :1], self.decode_latents(self.kl_mode(x[:, 1:]))], dim=1)
