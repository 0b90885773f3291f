"""Official Michelangelo ("shapevae-256" aligned shape latents) state dicts <-> our :class:`ShapeEncoder`.

The official module tree, relative to a Michelangelo *prefix* (``'point_encoder.'`` inside Puppeteer's skeleton and
skinning ``.pth`` files, ``''`` for ``shapevae-256.ckpt['state_dict']``)::

    model.shape_projection                                   (W, W)      loaded, unused (KNOWN_UNUSED)
    model.shape_model.encoder.query                          (257, W)    -> query
    model.shape_model.encoder.input_proj.{weight,bias}                   -> input_proj
    model.shape_model.encoder.cross_attn.attn.c_q / c_kv / c_proj        -> cross.attn.q / kv / proj
    model.shape_model.encoder.cross_attn.ln_1 / ln_2 / ln_3              -> cross.ln_q / ln_kv / ln_mlp
    model.shape_model.encoder.cross_attn.mlp.c_fc / c_proj               -> cross.mlp.0 / 2
    model.shape_model.encoder.self_attn.resblocks.i.attn.c_qkv           -> self_blocks.i.attn.q + attn.kv
    model.shape_model.encoder.self_attn.resblocks.i.attn.c_proj          -> self_blocks.i.attn.proj
    model.shape_model.encoder.self_attn.resblocks.i.ln_1 / ln_2          -> self_blocks.i.ln_attn / ln_mlp
    model.shape_model.encoder.self_attn.resblocks.i.mlp.c_fc / c_proj    -> self_blocks.i.mlp.0 / 2
    model.shape_model.encoder.ln_post                                    -> ln_post
    model.shape_model.pre_kl / post_kl                                   -> pre_kl / post_kl
    model.shape_model.transformer.resblocks.i.*  (as self_attn above)    -> decoder_blocks.i.*
    model.shape_model.geo_decoder.*                                      loaded, unused (KNOWN_UNUSED)

Packing: the official ``c_qkv`` output is viewed as (heads, 3 d), i.e. per head [q | k | v]; ``c_kv`` per head
[k | v]. Ours are a separate ``q`` and a ``kv`` laid out [K | V] over the full width, heads contiguous inside each
(see ``shape_encoder._Attention``), so the rows are permuted here (:func:`_split_qkv` / :func:`_join_qkv`).

The mapping is explicit and checked (nanoGPT ``from_pretrained`` style): every official key under the prefix must be
consumed by a rule or be in :data:`KNOWN_UNUSED` (those are still required to be present with their shapes); a missing
key, an unexpected key or a wrong shape raises :class:`CheckpointError` naming it. Keys under
:data:`IGNORED_PREFIXES` (CLIP weights a Lightning ckpt may carry; the official loader ignores them) are skipped.

Stable interface (the skinning loader imports it): :func:`encoder_config_from_state_dict`, :func:`map_michelangelo`,
:func:`to_official_keys`, :func:`official_key_shapes`, :func:`consumed_keys`, :data:`KNOWN_UNUSED`,
:class:`CheckpointError`.
"""
from __future__ import annotations

import re
from collections.abc import Iterator

import torch

from services.skeleton.shape_encoder import ShapeEncoder, ShapeEncoderConfig

SHAPE_MODEL = "model.shape_model."
# Relative to the Michelangelo prefix. Present in every official file, read by the official loader, never used by
# Puppeteer: the occupancy decoder (geo_decoder.*) and the CLIP-alignment projection.
KNOWN_UNUSED = ("model.shape_projection", "model.shape_model.geo_decoder.")
IGNORED_PREFIXES = ("model.clip_model.",)
# Heads cannot be read from shapes: the official width 768 uses 12, the tiny test model (width 48) 4.
ENCODER_HEADS_BY_WIDTH = {768: 12, 48: 4}


class CheckpointError(KeyError):
    """An official state dict that does not match the expected keys or shapes; the message names the key(s)."""

    def __str__(self) -> str:  # KeyError would repr() the message
        return str(self.args[0]) if self.args else ""


def _root(prefix: str) -> str:
    """Accept either the Michelangelo prefix ('point_encoder.') or that prefix + 'model.shape_model.'."""
    return prefix[: -len(SHAPE_MODEL)] if prefix.endswith(SHAPE_MODEL) else prefix


def count_layers(sd: dict, pattern: str) -> int:
    """Number of layers: 1 + the largest index any key of the stack uses (so a layer with a missing key still
    counts, and the missing key is then reported by name)."""
    rx = re.compile(pattern)
    return 1 + max((int(m.group(1)) for k in sd if (m := rx.match(k))), default=-1)


def encoder_config_from_state_dict(sd: dict, prefix: str, heads: int | None = None) -> ShapeEncoderConfig:
    """Sizes of the official encoder stored under ``prefix``. ``heads`` defaults by width (768 -> 12, 48 -> 4,
    otherwise width // 64); ``include_pi`` is taken as False (shapevae-256) since shapes cannot show it."""
    r = _root(prefix) + SHAPE_MODEL
    try:
        query = sd[r + "encoder.query"]
        in_dim = sd[r + "encoder.input_proj.weight"].shape[1]
    except KeyError as e:
        raise CheckpointError(f"not a Michelangelo state dict under {prefix!r}: missing key {e.args[0]!r}") from None
    width = int(query.shape[1])
    if heads is None:
        heads = ENCODER_HEADS_BY_WIDTH.get(width, width // 64 if width % 64 == 0 else 0)
        if not heads:
            raise CheckpointError(f"cannot infer the encoder heads for width {width}: pass heads=")
    num_freqs, rem = divmod(in_dim - 6, 6)  # 3 x (2 f + 1) Fourier dims + 3 normal components
    if rem or num_freqs < 1:
        raise CheckpointError(f"{r}encoder.input_proj.weight: {in_dim} input features is not 3 (2 f + 1) + 3")
    post_kl = sd.get(r + "post_kl.weight")
    return ShapeEncoderConfig(
        width=width, heads=int(heads), num_latents=int(query.shape[0]) - 1, num_freqs=num_freqs, include_pi=False,
        use_normals=True,
        self_layers=count_layers(sd, re.escape(r) + r"encoder\.self_attn\.resblocks\.(\d+)\."),
        embed_dim=0 if post_kl is None else int(post_kl.shape[1]),
        decoder_layers=count_layers(sd, re.escape(r) + r"transformer\.resblocks\.(\d+)\."),
        mlp_ratio=int(sd[r + "encoder.cross_attn.mlp.c_fc.weight"].shape[0]) // width,
        qkv_bias=(r + "encoder.cross_attn.attn.c_q.bias") in sd)


# -- per-head packing ---------------------------------------------------------------------------------------------
def _split_qkv(t: torch.Tensor, heads: int, parts: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Official per-head [q|k|v] (parts 3) or [k|v] (parts 2) rows (heads * parts * d, ...) -> ours:
    (q (heads*d, ...) or None, kv (2*heads*d, ...) laid out [K|V])."""
    d = t.shape[0] // (heads * parts)
    v = t.reshape(heads, parts, d, *t.shape[1:])
    q = v[:, 0].reshape(heads * d, *t.shape[1:]) if parts == 3 else None
    kv = v[:, parts - 2:].transpose(0, 1).reshape(2 * heads * d, *t.shape[1:])
    return q, kv


def _join_qkv(q: torch.Tensor | None, kv: torch.Tensor, heads: int) -> torch.Tensor:
    """Inverse of :func:`_split_qkv`."""
    d = kv.shape[0] // (2 * heads)
    kvh = kv.reshape(2, heads, d, *kv.shape[1:]).transpose(0, 1)
    if q is not None:
        kvh = torch.cat([q.reshape(heads, 1, d, *q.shape[1:]), kvh], dim=1)
    return kvh.reshape(-1, *kv.shape[1:])


# -- rules -------------------------------------------------------------------------------------------------------
def _rules(cfg: ShapeEncoderConfig) -> Iterator[tuple[str, tuple[str, ...], str]]:
    """(official key relative to the prefix, our keys, kind) with kind 'copy' | 'qkv' (1 -> q, kv) | 'kv'."""
    sm = SHAPE_MODEL
    params = ("weight", "bias") if cfg.qkv_bias else ("weight",)
    yield sm + "encoder.query", ("query",), "copy"
    for p in ("weight", "bias"):
        yield f"{sm}encoder.input_proj.{p}", (f"input_proj.{p}",), "copy"
    c = sm + "encoder.cross_attn."
    for p in params:
        yield f"{c}attn.c_q.{p}", (f"cross.attn.q.{p}",), "copy"
        yield f"{c}attn.c_kv.{p}", (f"cross.attn.kv.{p}",), "kv"
    for p in ("weight", "bias"):
        yield f"{c}attn.c_proj.{p}", (f"cross.attn.proj.{p}",), "copy"
        for theirs, ours in (("ln_1", "ln_q"), ("ln_2", "ln_kv"), ("ln_3", "ln_mlp"), ("mlp.c_fc", "mlp.0"),
                             ("mlp.c_proj", "mlp.2")):
            yield f"{c}{theirs}.{p}", (f"cross.{ours}.{p}",), "copy"
    stacks = ((sm + "encoder.self_attn.resblocks.", "self_blocks.", cfg.self_layers),
              (sm + "transformer.resblocks.", "decoder_blocks.", cfg.decoder_layers))
    for theirs_root, ours_root, n in stacks:
        for i in range(n):
            t, o = f"{theirs_root}{i}.", f"{ours_root}{i}."
            for p in params:
                yield f"{t}attn.c_qkv.{p}", (f"{o}attn.q.{p}", f"{o}attn.kv.{p}"), "qkv"
            for p in ("weight", "bias"):
                for theirs, ours in (("attn.c_proj", "attn.proj"), ("ln_1", "ln_attn"), ("ln_2", "ln_mlp"),
                                     ("mlp.c_fc", "mlp.0"), ("mlp.c_proj", "mlp.2")):
                    yield f"{t}{theirs}.{p}", (f"{o}{ours}.{p}",), "copy"
    for p in ("weight", "bias"):
        yield f"{sm}encoder.ln_post.{p}", (f"ln_post.{p}",), "copy"
        if cfg.embed_dim > 0:
            yield f"{sm}pre_kl.{p}", (f"pre_kl.{p}",), "copy"
            yield f"{sm}post_kl.{p}", (f"post_kl.{p}",), "copy"


def known_unused_shapes(cfg: ShapeEncoderConfig, prefix: str = "") -> dict[str, tuple[int, ...]]:
    """Official keys under ``prefix`` that the official loader reads but Puppeteer never uses -> their shapes
    (``shape_projection`` and the occupancy ``geo_decoder``: a query Linear on the 51 Fourier dims, one cross block,
    ``ln_post`` and a Linear to 1 logit)."""
    r = _root(prefix)
    W, F, H = cfg.width, 3 * (2 * cfg.num_freqs + 1), cfg.width * cfg.mlp_ratio
    g = f"{r}{SHAPE_MODEL}geo_decoder."
    out = {f"{r}model.shape_projection": (W, W),
           f"{g}query_proj.weight": (W, F), f"{g}query_proj.bias": (W,)}
    c = g + "cross_attn_decoder."
    out[f"{c}attn.c_q.weight"] = (W, W)
    out[f"{c}attn.c_kv.weight"] = (2 * W, W)
    if cfg.qkv_bias:
        out[f"{c}attn.c_q.bias"], out[f"{c}attn.c_kv.bias"] = (W,), (2 * W,)
    out[f"{c}attn.c_proj.weight"], out[f"{c}attn.c_proj.bias"] = (W, W), (W,)
    for ln in ("ln_1", "ln_2", "ln_3"):
        out[f"{c}{ln}.weight"], out[f"{c}{ln}.bias"] = (W,), (W,)
    out[f"{c}mlp.c_fc.weight"], out[f"{c}mlp.c_fc.bias"] = (H, W), (H,)
    out[f"{c}mlp.c_proj.weight"], out[f"{c}mlp.c_proj.bias"] = (W, H), (W,)
    out[f"{g}ln_post.weight"], out[f"{g}ln_post.bias"] = (W,), (W,)
    out[f"{g}output_proj.weight"], out[f"{g}output_proj.bias"] = (1, W), (1,)
    return out


def _is_ignored(rel: str) -> bool:
    return rel.startswith(IGNORED_PREFIXES)


def _in_scope(key: str, root: str) -> bool:
    """Keys this module accounts for: everything under a non-empty prefix; under '' only the 'model.' tree."""
    return key.startswith(root) if root else key.startswith("model.")


def to_official_keys(ours: dict, cfg: ShapeEncoderConfig, prefix: str = "") -> dict[str, torch.Tensor]:
    """Our ShapeEncoder state dict (no prefix) -> the official keys it provides, under ``prefix`` (the reverse of
    :func:`map_michelangelo`, without the KNOWN_UNUSED keys). Works on meta tensors."""
    r = _root(prefix)
    out = {}
    for theirs, keys, kind in _rules(cfg):
        if kind == "copy":
            out[r + theirs] = ours[keys[0]]
        elif kind == "kv":
            out[r + theirs] = _join_qkv(None, ours[keys[0]], cfg.heads)
        else:
            out[r + theirs] = _join_qkv(ours[keys[0]], ours[keys[1]], cfg.heads)
    return out


def official_key_shapes(cfg: ShapeEncoderConfig, prefix: str = "") -> dict[str, tuple[int, ...]]:
    """Every official key (mapped ones and KNOWN_UNUSED) -> shape, as an official file with ``cfg`` must hold."""
    with torch.device("meta"):
        ours = ShapeEncoder(cfg).state_dict()
    out = {k: tuple(v.shape) for k, v in to_official_keys(ours, cfg, prefix).items()}
    out.update(known_unused_shapes(cfg, prefix))
    return out


def consumed_keys(sd: dict, prefix: str) -> set[str]:
    """The keys of ``sd`` that belong to the Michelangelo tree under ``prefix`` (mapped, unused or ignored)."""
    root = _root(prefix)
    return {k for k in sd if _in_scope(k, root)}


def map_michelangelo(sd: dict, prefix: str, heads: int | None = None,
                     cfg: ShapeEncoderConfig | None = None) -> dict[str, torch.Tensor]:
    """Official keys under ``prefix`` -> our ShapeEncoder state dict (keys without prefix), checked.

    Raises :class:`CheckpointError` naming every missing key, unexpected key (under the prefix) and wrong shape."""
    root = _root(prefix)
    cfg = cfg or encoder_config_from_state_dict(sd, prefix, heads)
    expected = official_key_shapes(cfg, prefix)
    present = {k for k in consumed_keys(sd, prefix) if not _is_ignored(k[len(root):])}
    problems = [f"missing key {k!r}" for k in sorted(set(expected) - present)]
    problems += [f"unexpected key {k!r}" for k in sorted(present - set(expected))]
    problems += [f"{k!r}: shape {tuple(sd[k].shape)} in the file, expected {expected[k]}"
                 for k in sorted(present & set(expected)) if tuple(sd[k].shape) != expected[k]]
    if problems:
        raise CheckpointError(f"Michelangelo weights under {prefix!r}: " + "; ".join(problems))
    out: dict[str, torch.Tensor] = {}
    for theirs, keys, kind in _rules(cfg):
        t = sd[root + theirs]
        if kind == "copy":
            out[keys[0]] = t
        elif kind == "kv":
            out[keys[0]] = _split_qkv(t, cfg.heads, 2)[1].contiguous()
        else:
            q, kv = _split_qkv(t, cfg.heads, 3)
            out[keys[0]], out[keys[1]] = q.contiguous(), kv.contiguous()
    return out


def load_shape_encoder(sd: dict, prefix: str, heads: int | None = None) -> ShapeEncoder:
    """Build our ShapeEncoder from the official weights under ``prefix`` (checked mapping, strict load), eval mode."""
    cfg = encoder_config_from_state_dict(sd, prefix, heads)
    enc = ShapeEncoder(cfg)
    mapped = map_michelangelo(sd, prefix, cfg=cfg)
    ours = enc.state_dict()
    bad = sorted(set(ours) ^ set(mapped)) + [k for k in ours if k in mapped and ours[k].shape != mapped[k].shape]
    if bad:
        raise CheckpointError(f"internal mapping mismatch on ShapeEncoder keys: {bad}")
    enc.load_state_dict(mapped, strict=True)
    return enc.eval()
