"""The skeleton generator network (nanoGPT style: config, modules, forward; decoding lives in generate.py).

Shape tokens from :class:`~services.skeleton.shape_encoder.ShapeEncoder` (B, P = 1 + num_latents, De) are projected
to the decoder width and used as a **prefix** of a decoder-only causal transformer over the skeleton tokens (method
notes §2.3). Input embedding of every position:

- prefix: ``cond_proj(LN(shape)) + seg[0] + pos[i] + indicator[prefix_indicator]``;
- skeleton token t (t = 0 is BOS): ``tok[token] + seg[1] + pos[P + t] + slot[s] (+ indicator[ind] when ind >= 0)``,
  slot ``s`` = token id for BOS/EOS/PAD, else ``3 + (t - 1) mod 4`` (x / y / z / parent).

Blocks use PyTorch SDPA attention and a per-layer KV cache ``[(k, v)] * n_layers`` with k, v (B, H, L, Dh).
``SkeletonModelConfig()`` is the CPU default (4 x 192, 72 joints, a 65-token prefix from a 64-latent encoder);
``SkeletonModelConfig.official()`` the official model (24 layers x 1024, 16 heads, FFN 4096, ReLU, post-LN,
Michelangelo shapevae-256 encoder, 101 joints) with the options under which the *official* checkpoint's math is reproduced
exactly (weights mapped by ``services.official.skeleton``): ``cond_head_proj`` (shape token 0, the CLS, has its own
projection ``cond_head_proj``; the latents use ``cond_proj``), ``cond_norm=False``, ``tie_head`` (lm_head = token
embedding), ``pos_offset=2`` (OPT's +2: the table has max_len + 2 rows and row i + 2 serves position i) and
``indicator_rows=101`` (official target-aware table: prefix row 0, token t >= 1 row 1 + (t - 1) // 4 while that row
exists, no indicator for joint 101); ``opt350m()`` is the same with dropout 0.1, for training. The defaults keep our
own checkpoints' behaviour (``from_dict``).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

import torch
import torch.nn.functional as F
from torch import nn

from services.skeleton.shape_encoder import ShapeEncoder, ShapeEncoderConfig
from services.skeleton.tokenizer import OFFSET, PAD, TOKENS_PER_JOINT, VOCAB_SIZE

KVCache = list[tuple[torch.Tensor, torch.Tensor]]


@dataclass
class SkeletonModelConfig:
    # CPU default: 64 latents (65 shape tokens) keep the decoder context short on 2 cores; official 256 (257).
    # Point-anchored latents: with learned queries the encoder collapsed and the decoder ignored the shape (the retired
    # skeleton-v1; models/skeleton-v2/MODEL_CARD.md).
    encoder: ShapeEncoderConfig = field(default_factory=lambda: ShapeEncoderConfig(num_latents=64,
                                                                                   point_queries=True))
    d_model: int = 192
    n_layers: int = 4
    n_heads: int = 6
    d_ff: int = 768
    max_joints: int = 72
    dropout: float = 0.0
    post_ln: bool = False          # OPT-350M: post-LN (do_layer_norm_before = false)
    activation: str = "gelu"       # OPT: relu
    vocab_size: int = VOCAB_SIZE
    tokens_per_group: int = TOKENS_PER_JOINT
    # LayerNorm on the shape tokens before cond_proj (fixes the prefix scale whatever the encoder's output scale);
    # checkpoints saved before the option load with False
    cond_norm: bool = True
    # training-only head on the latent shape tokens: each point-anchored latent regresses the offset from its anchor
    # to the nearest GT bone (train.py). It stands in for the pretrained encoder the paper has and we do not: without
    # it the decoder learned to flatten the shape tokens to a constant in its first minutes (condition ignored).
    bone_head: bool = True
    # official-checkpoint options (defaults = our models; see the module docstring)
    cond_head_proj: bool = False   # separate projection for shape token 0 (CLS)
    tie_head: bool = False         # head.weight is tok_emb.weight
    pos_offset: int = 0            # OPT's +2: position p uses row p + pos_offset
    indicator_rows: int = 0        # 0 -> max_joints + 1; indicators >= rows add nothing

    @classmethod
    def opt350m(cls) -> "SkeletonModelConfig":
        """The official model to train: :meth:`official` with OPT's training dropout 0.1 (so a checkpoint trained
        here maps onto the official file layout too)."""
        return replace(cls.official(), dropout=0.1)

    @classmethod
    def official(cls, encoder: ShapeEncoderConfig | None = None, d_model: int = 1024, n_layers: int = 24,
                 n_heads: int = 16, d_ff: int = 4096, max_joints: int = 101,
                 indicator_rows: int = 101) -> "SkeletonModelConfig":
        """The official Puppeteer skeleton model (``puppeteer_skeleton_w_diverse_pose.pth``): OPT-350M shape on the
        shapevae-256 encoder, with the official embedding / head conventions. Dropout 0 (inference)."""
        return cls(encoder=encoder or ShapeEncoderConfig.official(), d_model=d_model, n_layers=n_layers,
                   n_heads=n_heads, d_ff=d_ff, max_joints=max_joints, dropout=0.0, post_ln=True, activation="relu",
                   cond_norm=False, bone_head=False, cond_head_proj=True, tie_head=True, pos_offset=2,
                   indicator_rows=indicator_rows)

    @property
    def n_indicator_rows(self) -> int:
        return self.indicator_rows or self.max_joints + 1

    @property
    def n_prefix(self) -> int:
        return 1 + self.encoder.num_latents

    @property
    def max_len(self) -> int:
        """Context: prefix + BOS + EOS + tokens_per_group x max_joints (official 257 + 2 + 404 = 663)."""
        return self.n_prefix + 2 + self.tokens_per_group * self.max_joints

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "SkeletonModelConfig":
        d = dict(d)
        d.setdefault("cond_norm", False)  # checkpoints older than the options
        d.setdefault("bone_head", False)
        d["encoder"] = ShapeEncoderConfig(**d["encoder"])
        return cls(**d)


class CausalSelfAttention(nn.Module):
    def __init__(self, cfg: SkeletonModelConfig):
        super().__init__()
        self.h = cfg.n_heads
        self.qkv = nn.Linear(cfg.d_model, 3 * cfg.d_model)
        self.proj = nn.Linear(cfg.d_model, cfg.d_model)

    def forward(self, x: torch.Tensor, past: tuple[torch.Tensor, torch.Tensor] | None = None):
        """x (B, L, D), past (k, v) each (B, H, Lp, Dh) or None -> (y (B, L, D), (k, v) with Lp + L keys)."""
        B, L, D = x.shape
        q, k, v = self.qkv(x).view(B, L, 3, self.h, D // self.h).permute(2, 0, 3, 1, 4)
        if past is not None:
            k = torch.cat([past[0], k], dim=2)
            v = torch.cat([past[1], v], dim=2)
        if past is None:
            y = F.scaled_dot_product_attention(q, k, v, is_causal=True)
        elif L == 1:
            y = F.scaled_dot_product_attention(q, k, v)
        else:  # a chunk after a cached past: query i sees keys up to Lp + i
            Lk = k.shape[2]
            mask = torch.ones(L, Lk, dtype=torch.bool, device=x.device).tril(Lk - L)
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.proj(y.transpose(1, 2).reshape(B, L, D)), (k, v)


class Block(nn.Module):
    def __init__(self, cfg: SkeletonModelConfig):
        super().__init__()
        self.post_ln = cfg.post_ln
        self.ln1, self.ln2 = nn.LayerNorm(cfg.d_model), nn.LayerNorm(cfg.d_model)
        self.attn = CausalSelfAttention(cfg)
        act = nn.ReLU() if cfg.activation == "relu" else nn.GELU()
        self.ffn = nn.Sequential(nn.Linear(cfg.d_model, cfg.d_ff), act, nn.Linear(cfg.d_ff, cfg.d_model))
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, x: torch.Tensor, past=None):
        if self.post_ln:
            a, kv = self.attn(x, past)
            x = self.ln1(x + self.drop(a))
            return self.ln2(x + self.drop(self.ffn(x))), kv
        a, kv = self.attn(self.ln1(x), past)
        x = x + self.drop(a)
        return x + self.drop(self.ffn(self.ln2(x))), kv


class SkeletonModel(nn.Module):
    """Shape encoder + prefix-conditioned decoder over the 131-token vocabulary."""

    def __init__(self, cfg: SkeletonModelConfig | None = None):
        super().__init__()
        cfg = cfg or SkeletonModelConfig()
        self.cfg = cfg
        D = cfg.d_model
        self.encoder = ShapeEncoder(cfg.encoder)
        self.cond_ln = nn.LayerNorm(cfg.encoder.width) if cfg.cond_norm else nn.Identity()
        self.cond_head_proj = nn.Linear(cfg.encoder.width, D) if cfg.cond_head_proj else None
        self.cond_proj = nn.Linear(cfg.encoder.width, D)
        self.tok_emb = nn.Embedding(cfg.vocab_size, D)
        self.pos_emb = nn.Embedding(cfg.max_len + cfg.pos_offset, D)
        self.seg_emb = nn.Embedding(2, D)
        self.slot_emb = nn.Embedding(OFFSET + cfg.tokens_per_group, D)
        self.indicator = nn.Parameter(torch.zeros(cfg.n_indicator_rows, D))
        self.drop = nn.Dropout(cfg.dropout)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layers))
        self.ln_f = nn.Identity() if cfg.post_ln else nn.LayerNorm(D)
        self.head = nn.Linear(D, cfg.vocab_size, bias=False)
        self.bone_head = nn.Linear(cfg.encoder.width, 3) if cfg.bone_head else None
        for name, m in self.named_modules():
            if name.startswith("encoder"):
                continue
            if isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, std=0.02)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.Embedding):
                nn.init.normal_(m.weight, std=0.02)
        nn.init.trunc_normal_(self.indicator, std=0.02)
        if cfg.tie_head:
            self.head.weight = self.tok_emb.weight

    # -- embeddings -------------------------------------------------------------------------------------------
    def encode(self, points: torch.Tensor, normals: torch.Tensor, anchors: torch.Tensor | None = None) -> torch.Tensor:
        """(B, N, 3) encoder-frame points, (B, N, 3) normals, optional (B, num_latents) anchor indices (see
        ``ShapeEncoder.encode_latents``) -> (B, P, encoder width) shape tokens."""
        return self.encoder(points, normals, anchors)

    def cond_tokens(self, shape: torch.Tensor) -> torch.Tensor:
        """shape (B, P, De) -> (B, P, D) projected condition tokens (CLS through ``cond_head_proj`` when set)."""
        x = self.cond_ln(shape)
        if self.cond_head_proj is None:
            return self.cond_proj(x)
        return torch.cat([self.cond_head_proj(x[:, :1]), self.cond_proj(x[:, 1:])], dim=1)

    def embed_prefix(self, shape: torch.Tensor, prefix_indicator: torch.Tensor) -> torch.Tensor:
        """shape (B, P, De), prefix_indicator (B,) int -> (B, P, D)."""
        P = shape.shape[1]
        pos = torch.arange(P, device=shape.device) + self.cfg.pos_offset
        return (self.cond_tokens(shape) + self.seg_emb.weight[0] + self.pos_emb(pos)
                + self.indicator[prefix_indicator][:, None])

    def embed_tokens(self, tokens: torch.Tensor, indicators: torch.Tensor, start: int = 0) -> torch.Tensor:
        """tokens (B, T) at skeleton positions start .. start + T - 1 (0 = BOS), indicators (B, T) (-1 = none)
        -> (B, T, D)."""
        T = tokens.shape[1]
        t = torch.arange(start, start + T, device=tokens.device)
        pos = self.pos_emb(self.cfg.n_prefix + t + self.cfg.pos_offset)
        cyc = OFFSET + (t - 1).remainder(self.cfg.tokens_per_group)
        slot = torch.where(tokens < OFFSET, tokens, cyc[None].expand_as(tokens))
        rows = self.indicator.shape[0]
        has = (indicators >= 0) & (indicators < rows)
        ind = self.indicator[indicators.clamp(0, rows - 1)] * has[..., None]
        return self.tok_emb(tokens) + self.seg_emb.weight[1] + pos + self.slot_emb(slot) + ind

    # -- transformer ------------------------------------------------------------------------------------------
    def run(self, x: torch.Tensor, cache: KVCache | None = None) -> tuple[torch.Tensor, KVCache]:
        """x (B, L, D) embeddings continuing ``cache`` -> (logits (B, L, V), new cache)."""
        x = self.drop(x)
        new: KVCache = []
        for i, blk in enumerate(self.blocks):
            x, kv = blk(x, None if cache is None else cache[i])
            new.append(kv)
        return self.head(self.ln_f(x)), new

    def forward(self, points, normals, tokens, indicators, prefix_indicator, targets=None, bone_targets=None,
                anchors=None):
        """Teacher forcing. points/normals (B, N, 3); tokens (B, T) starting with BOS, PAD-padded; indicators (B, T);
        prefix_indicator (B,). Returns logits (B, T, V) (position t predicts token t + 1) and, when ``targets``
        (B, T) is given (PAD = ignored), the mean cross-entropy; with ``bone_targets`` (B, num_latents, 3) (the
        offsets from the points ``anchors`` (B, num_latents) to the bones) also the bone head's smooth-L1 loss:
        (logits, ce, bone)."""
        shape = self.encode(points, normals, anchors)
        x = torch.cat([self.embed_prefix(shape, prefix_indicator), self.embed_tokens(tokens, indicators)], dim=1)
        logits, _ = self.run(x)
        logits = logits[:, shape.shape[1]:]
        if targets is None:
            return logits
        loss = F.cross_entropy(logits.reshape(-1, logits.shape[-1]).float(), targets.reshape(-1), ignore_index=PAD)
        if bone_targets is None:
            return logits, loss
        return logits, loss, F.smooth_l1_loss(self.bone_head(shape[:, 1:]), bone_targets, beta=0.02)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
