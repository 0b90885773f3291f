"""Run the official Puppeteer skeleton checkpoint (``puppeteer_skeleton_w_diverse_pose.pth``) with our model code.

The official file is ``{"model": state_dict}`` of SkeletonGPT: the Michelangelo encoder under ``point_encoder.``,
an OPT-350M-shaped decoder under ``transformer.`` (24 x 1024, 16 heads, post-LN, ReLU, tied lm_head, +2 positions),
``cond_head_proj`` / ``cond_proj`` and ``target_aware_pos_embed`` (702 keys, 490 M parameters). It maps onto our
:class:`~services.skeleton.model.SkeletonModel` built with :meth:`SkeletonModelConfig.official` (no second copy of the
network): :func:`load_official_skeleton` infers the sizes from the shapes, maps every tensor with an explicit rule
table (nanoGPT ``from_pretrained`` style) and raises :class:`CheckpointError` naming any missing key, unexpected key,
wrong shape or untied ``transformer.lm_head.weight``. Never a ``strict=False``.

Decoder rules (layer i)::

    target_aware_pos_embed (1, R, D)                     -> indicator (R, D)
    transformer.model.decoder.embed_tokens               -> tok_emb        (transformer.lm_head: tied, -> head)
    transformer.model.decoder.embed_positions (663+2, D) -> pos_emb        (pos_offset 2)
    transformer.model.decoder.token_embed_positions      -> slot_emb
    transformer.model.decoder.cond_embed                 -> seg_emb
    ...layers.i.self_attn.{q,k,v}_proj                   -> blocks.i.attn.qkv ([Q|K|V] rows)
    ...layers.i.self_attn.out_proj                       -> blocks.i.attn.proj
    ...layers.i.self_attn_layer_norm / final_layer_norm  -> blocks.i.ln1 / ln2   (post-LN)
    ...layers.i.fc1 / fc2                                -> blocks.i.ffn.0 / ffn.2
    cond_head_proj / cond_proj                           -> cond_head_proj / cond_proj
    point_encoder.*                                      -> encoder.*  (services.official.michelangelo)

Generation (:func:`generate_official`) reproduces HF greedy ``generate`` inside ``SkeletonGPT.generate``: the 257
condition tokens are prefilled causally, the model predicts BOS itself, stops at EOS or after 406 new tokens; with
``grammar=True`` our grammar mask and deterministic root (services.skeleton.generate.allowed_tokens) apply on top.
Then :func:`decode_official` (lower bin edges), :func:`postprocess_official` (demo.py: np.unique + merge 0.0025 +
connectivity 0.02, root = a parent that is never a child), :func:`denormalize` and :func:`rig_text`
(``save_skeleton_to_txt_joint``). :func:`official_skeleton` runs demo.py's preprocessing on a mesh and returns a Rig.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import torch
import trimesh

from services.official.michelangelo import (CheckpointError, consumed_keys, count_layers,
                                            encoder_config_from_state_dict, known_unused_shapes, map_michelangelo,
                                            to_official_keys)
from services.rig.rig import Rig
from services.skeleton.generate import allowed_tokens
from services.skeleton.model import SkeletonModel, SkeletonModelConfig
from services.skeleton.postprocess import bones_to_tree, ensure_connectivity, merge_duplicate_joints
from services.skeleton.tokenizer import BOS, EOS, TOKENS_PER_JOINT, decode_joints

ENCODER_PREFIX = "point_encoder."
DEC = "transformer.model.decoder."
LM_HEAD = "transformer.lm_head.weight"
TIED = {LM_HEAD: DEC + "embed_tokens.weight"}
DECODER_HEADS_BY_WIDTH = {1024: 16, 64: 4}  # heads are not in the shapes: OPT-350M 16, the tiny test model 4
MAX_NEW_TOKENS = 406
UNIT_CUBE_SCALE = 0.9995

__all__ = ["CheckpointError", "load_official_skeleton", "official_config_from_state_dict", "official_state_dict",
           "expected_official_shapes", "generate_official", "decode_official", "postprocess_official",
           "denormalize", "rig_text", "preprocess_mesh", "pc_frame", "official_skeleton", "teacher_forced_logits"]


# -- configuration and key mapping ---------------------------------------------------------------------------------
def _split_heads(heads) -> tuple[int | None, int | None]:
    if heads is None or isinstance(heads, int):
        return heads, heads
    enc, dec = heads
    return enc, dec


def official_config_from_state_dict(sd: dict, heads: int | tuple[int, int] | None = None) -> SkeletonModelConfig:
    """Sizes of an official skeleton state dict. ``heads``: None (by width: decoder 1024 -> 16, 64 -> 4; encoder
    768 -> 12, 48 -> 4), an int for both, or (encoder heads, decoder heads)."""
    enc_heads, dec_heads = _split_heads(heads)
    try:
        tok = sd[DEC + "embed_tokens.weight"]
        pos = sd[DEC + "embed_positions.weight"]
        ind = sd["target_aware_pos_embed"]
        ffn = sd[DEC + "layers.0.fc1.weight"]
    except KeyError as e:
        raise CheckpointError(f"not an official skeleton state dict: missing key {e.args[0]!r}") from None
    enc = encoder_config_from_state_dict(sd, ENCODER_PREFIX, enc_heads)
    D = int(tok.shape[1])
    if dec_heads is None:
        dec_heads = DECODER_HEADS_BY_WIDTH.get(D, D // 64 if D % 64 == 0 else 0)
        if not dec_heads:
            raise CheckpointError(f"cannot infer the decoder heads for width {D}: pass heads=")
    ctx = int(pos.shape[0]) - 2                                   # OPT +2 offset
    max_joints, rem = divmod(ctx - (1 + enc.num_latents) - 2, TOKENS_PER_JOINT)
    if rem or max_joints < 1:
        raise CheckpointError(f"{DEC}embed_positions.weight: {ctx + 2} rows do not fit a joint-token context")
    cfg = SkeletonModelConfig.official(
        encoder=enc, d_model=D, n_layers=count_layers(sd, re.escape(DEC) + r"layers\.(\d+)\."),
        n_heads=int(dec_heads), d_ff=int(ffn.shape[0]), max_joints=max_joints, indicator_rows=int(ind.shape[1]))
    cfg.vocab_size = int(tok.shape[0])
    return cfg


def _decoder_rules(cfg: SkeletonModelConfig):
    """(official key, our key(s), kind): 'copy' | 'qkv' (three official keys -> one of ours) | 'indicator'."""
    yield ("target_aware_pos_embed",), "indicator", "indicator"
    for theirs, ours in (("embed_tokens", "tok_emb"), ("embed_positions", "pos_emb"),
                         ("token_embed_positions", "slot_emb"), ("cond_embed", "seg_emb")):
        yield (f"{DEC}{theirs}.weight",), f"{ours}.weight", "copy"
    yield (LM_HEAD,), "head.weight", "copy"
    for i in range(cfg.n_layers):
        t, o = f"{DEC}layers.{i}.", f"blocks.{i}."
        for p in ("weight", "bias"):
            yield tuple(f"{t}self_attn.{x}_proj.{p}" for x in "qkv"), f"{o}attn.qkv.{p}", "qkv"
            for theirs, ours in (("self_attn.out_proj", "attn.proj"), ("self_attn_layer_norm", "ln1"),
                                 ("final_layer_norm", "ln2"), ("fc1", "ffn.0"), ("fc2", "ffn.2")):
                yield (f"{t}{theirs}.{p}",), f"{o}{ours}.{p}", "copy"
    for p in ("weight", "bias"):
        yield (f"cond_head_proj.{p}",), f"cond_head_proj.{p}", "copy"
        yield (f"cond_proj.{p}",), f"cond_proj.{p}", "copy"


def official_state_dict(ours: dict, cfg: SkeletonModelConfig) -> dict[str, torch.Tensor]:
    """Our SkeletonModel state dict -> the official keys it provides (all but the Michelangelo KNOWN_UNUSED ones).
    Works on meta tensors; ``transformer.lm_head.weight`` is the token embedding (tied)."""
    out = to_official_keys({k[len("encoder."):]: v for k, v in ours.items() if k.startswith("encoder.")},
                           cfg.encoder, ENCODER_PREFIX)
    for theirs, key, kind in _decoder_rules(cfg):
        t = ours[key]
        if kind == "indicator":
            out[theirs[0]] = t[None]
        elif kind == "qkv":
            for name, part in zip(theirs, t.chunk(3, dim=0)):
                out[name] = part
        else:
            out[theirs[0]] = t
    return out


def expected_official_shapes(cfg: SkeletonModelConfig) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
    """Every key an official file for ``cfg`` must hold -> (shape, dtype), from our model built on the meta device
    plus the Michelangelo keys that are loaded but unused."""
    with torch.device("meta"):
        ours = SkeletonModel(cfg).state_dict()
    out = {k: (tuple(v.shape), v.dtype) for k, v in official_state_dict(ours, cfg).items()}
    out.update({k: (s, torch.float32) for k, s in known_unused_shapes(cfg.encoder, ENCODER_PREFIX).items()})
    return out


def _check_keys(sd: dict, cfg: SkeletonModelConfig) -> None:
    expected = expected_official_shapes(cfg)
    problems = [f"missing key {k!r}" for k in sorted(set(expected) - set(sd))]
    problems += [f"unexpected key {k!r}" for k in sorted(set(sd) - set(expected))]
    problems += [f"{k!r}: shape {tuple(sd[k].shape)} in the file, expected {expected[k][0]}"
                 for k in sorted(set(sd) & set(expected)) if tuple(sd[k].shape) != expected[k][0]]
    if problems:
        raise CheckpointError("official skeleton checkpoint: " + "; ".join(problems))
    for a, b in TIED.items():
        if not torch.equal(sd[a], sd[b]):
            raise CheckpointError(f"{a!r} must be tied to {b!r} but the values differ")


def map_official_skeleton(sd: dict, cfg: SkeletonModelConfig) -> dict[str, torch.Tensor]:
    """Checked official state dict -> our SkeletonModel state dict."""
    _check_keys(sd, cfg)
    out = {f"encoder.{k}": v for k, v in map_michelangelo(sd, ENCODER_PREFIX, cfg=cfg.encoder).items()}
    used = consumed_keys(sd, ENCODER_PREFIX)
    for theirs, key, kind in _decoder_rules(cfg):
        used.update(theirs)
        if kind == "indicator":
            out[key] = sd[theirs[0]][0]
        elif kind == "qkv":
            out[key] = torch.cat([sd[k] for k in theirs], dim=0)
        else:
            out[key] = sd[theirs[0]]
    left = sorted(set(sd) - used)
    if left:
        raise CheckpointError(f"official skeleton checkpoint: keys not consumed by any rule: {left}")
    return out


def _read(path_or_sd) -> dict:
    if isinstance(path_or_sd, dict):
        pkg = path_or_sd
    else:
        pkg = torch.load(Path(path_or_sd), map_location="cpu", weights_only=True)
    if not isinstance(pkg, dict) or "model" not in pkg:
        raise CheckpointError("an official Puppeteer .pth holds {'model': state_dict}; key 'model' not found")
    return pkg["model"]


def load_official_skeleton(path, device: str | torch.device = "cpu",
                           heads: int | tuple[int, int] | None = None) -> SkeletonModel:
    """Official skeleton file (or an already loaded ``{'model': sd}``) -> our SkeletonModel in eval mode, float32.

    ``heads``: see :func:`official_config_from_state_dict` (full size: encoder 12, decoder 16; the tiny test model:
    4 and 4, inferred from the widths)."""
    sd = _read(path)
    cfg = official_config_from_state_dict(sd, heads)
    mapped = map_official_skeleton(sd, cfg)
    model = SkeletonModel(cfg)
    ours = model.state_dict()
    problems = [f"missing {k!r}" for k in sorted(set(ours) - set(mapped))]
    problems += [f"unexpected {k!r}" for k in sorted(set(mapped) - set(ours))]
    problems += [f"{k!r} shape {tuple(mapped[k].shape)} vs {tuple(ours[k].shape)}"
                 for k in sorted(set(ours) & set(mapped)) if mapped[k].shape != ours[k].shape]
    if problems:
        raise CheckpointError("internal mapping mismatch: " + "; ".join(problems))
    model.load_state_dict({k: v.float() for k, v in mapped.items()}, strict=True)
    assert model.head.weight is model.tok_emb.weight
    return model.to(device).eval()


# -- generation ------------------------------------------------------------------------------------------------------
def _indicator(k: int) -> int:
    """Target-aware row of the token at sequence index k (0 = BOS): none for BOS, else 1 + (k - 1) // 4 (rows past
    the table add nothing, see SkeletonModel.embed_tokens)."""
    return -1 if k == 0 else 1 + (k - 1) // TOKENS_PER_JOINT


@torch.no_grad()
def generate_official(model: SkeletonModel, pc_normal, *, grammar: bool = False,
                      max_new_tokens: int = MAX_NEW_TOKENS, use_cache: bool = True, min_joints: int | None = None,
                      max_joints: int | None = None, return_logits: bool = False):
    """pc_normal (N, 6) (xyz in the unit-cube frame, max |c| = 0.9995, then unit normals) -> token ids [BOS, ..., EOS]
    (np.int64), greedy.

    ``grammar=False`` reproduces HF greedy ``generate`` exactly (the first token is predicted from the prefix; stop
    at EOS or after ``max_new_tokens``). ``grammar=True`` forces BOS, then applies our grammar mask (valid joints,
    root first and only, parents among earlier joints) with ``min_joints`` / ``max_joints`` (default 2 / as many as
    fit in ``max_new_tokens``; an explicit ``max_joints`` is kept even when ``max_new_tokens`` cuts the sequence).
    ``use_cache=False`` recomputes the whole sequence each step (benchmark). ``return_logits`` also returns the
    (T, V) float32 logits that chose each token."""
    dev = next(model.parameters()).device
    pc = torch.as_tensor(np.asarray(pc_normal, dtype=np.float32), device=dev)[None]
    shape = model.encode(pc[..., :3], pc[..., 3:])
    prefix = model.embed_prefix(shape, torch.zeros(1, dtype=torch.long, device=dev))
    logits, cache = model.run(prefix)
    lg = logits[0, -1]
    cap = min(model.cfg.max_joints, (max_new_tokens - 2) // TOKENS_PER_JOINT) if max_joints is None else max_joints
    lo = 2 if min_joints is None else min_joints
    out: list[int] = []
    rows = []
    for step in range(max_new_tokens):
        lg = lg.float()
        if grammar:
            if step == 0:
                mask = np.zeros(lg.shape[0], dtype=bool)
                mask[BOS] = True
            else:
                mask = allowed_tokens(out[1:], cap, lo)
            lg = lg.masked_fill(~torch.as_tensor(mask, device=dev), float("-inf"))
        rows.append(lg)
        tok = int(lg.argmax())
        out.append(tok)
        if tok == EOS or step == max_new_tokens - 1:
            break
        k = len(out) - 1
        if use_cache:
            x = model.embed_tokens(torch.tensor([[tok]], device=dev), torch.tensor([[_indicator(k)]], device=dev),
                                   start=k)
            logits, cache = model.run(x, cache)
        else:
            seq = torch.tensor([out], device=dev)
            ind = torch.tensor([[_indicator(i) for i in range(len(out))]], device=dev)
            logits, _ = model.run(torch.cat([prefix, model.embed_tokens(seq, ind)], dim=1))
        lg = logits[0, -1]
    tokens = np.array(out, dtype=np.int64)
    if return_logits:
        return tokens, torch.stack(rows).cpu().numpy()
    return tokens


@torch.no_grad()
def teacher_forced_logits(model: SkeletonModel, pc_normal, tokens) -> tuple[np.ndarray, np.ndarray]:
    """The calls generation makes, on given tokens: (prefill logits at every prefix position (P, V), logits
    (T, V) where row 0 is the prefill's last position and row i >= 1 follows ``tokens[i - 1]`` fed with the cache)."""
    dev = next(model.parameters()).device
    pc = torch.as_tensor(np.asarray(pc_normal, dtype=np.float32), device=dev)[None]
    shape = model.encode(pc[..., :3], pc[..., 3:])
    logits, cache = model.run(model.embed_prefix(shape, torch.zeros(1, dtype=torch.long, device=dev)))
    prefill, rows = logits[0], [logits[0, -1]]
    for k, tok in enumerate(list(tokens)[:-1]):
        x = model.embed_tokens(torch.tensor([[int(tok)]], device=dev), torch.tensor([[_indicator(k)]], device=dev),
                               start=k)
        lg, cache = model.run(x, cache)
        rows.append(lg[0, -1])
    return prefill.float().cpu().numpy(), torch.stack(rows).float().cpu().numpy()


# -- decoding and post-processing -----------------------------------------------------------------------------------
def decode_official(tokens) -> tuple[np.ndarray, np.ndarray]:
    """[BOS, x, y, z, p, ..., EOS] -> (joints (J, 3) float32 at bin lower edges ``v/128 - 0.5``, in sequence order;
    parents (J,) int64, -1 for p = 0). Raises TokenError as the official decoder fails (not whole joints, a parent
    out of range)."""
    joints, parents = decode_joints(tokens, centre=False)
    return joints.astype(np.float32), parents


def postprocess_official(joints, parents) -> tuple[np.ndarray, np.ndarray, int]:
    """demo.py's joint-mode post-processing -> (joints (J', 3) float32, bones (B, 2) int64 (parent, child), root).

    Bones (parent xyz, child xyz) for every joint with a parent (as fp16, like SkeletonGPT.generate returns them);
    unique endpoint coordinates (np.unique: lexicographic order; identical-endpoint bones dropped); the 0.0025 merge
    and the 0.02 connectivity repair (services.skeleton.postprocess, official semantics); the root is a joint that is
    a parent but never a child (the first element of that Python set, as the official code takes)."""
    joints = np.asarray(joints, dtype=np.float32).reshape(-1, 3)
    parents = np.asarray(parents, dtype=np.int64).reshape(-1)
    child = np.nonzero(parents >= 0)[0]
    ends = np.stack([joints[parents[child]], joints[child]], axis=1).astype(np.float16)  # (B, 2, 3)
    uniq, inverse = np.unique(ends.reshape(-1, 3), axis=0, return_inverse=True)
    bones = inverse.reshape(-1, 2)
    bones = bones[bones[:, 0] != bones[:, 1]]
    j, b, _, s = merge_duplicate_joints(uniq.astype(np.float32), bones, None)
    j, b, _, _ = ensure_connectivity(j, b, None, source=s)
    roots = set(b[:, 0].tolist()) - set(b[:, 1].tolist())
    root = next(iter(roots)) if roots else 0
    return j.astype(np.float32), b.astype(np.int64), int(root)


def denormalize(joints, transform_params) -> np.ndarray:
    """[-0.5, 0.5] point-cloud frame -> mesh frame: ``(j * pc_scale + pc_center) / scale + center`` with
    transform_params = [center(3), scale, pc_center(3), pc_scale]."""
    t = np.asarray(transform_params, dtype=np.float32)
    center, scale, pc_center, pc_scale = t[0:3], t[3], t[4:7], t[7]
    return ((np.asarray(joints, dtype=np.float32) * pc_scale + pc_center) / scale + center).astype(np.float32)


def rig_text(joints, bones, root: int) -> str:
    """RigNet text as ``save_skeleton_to_txt_joint`` writes it: ``joints jointI x y z`` (8 decimals), ``root``, then
    one ``hier parent child`` line per bone in bone order."""
    lines = [f"joints joint{i} {x:.8f} {y:.8f} {z:.8f}" for i, (x, y, z) in enumerate(np.asarray(joints))]
    lines.append(f"root joint{root}")
    lines += [f"hier joint{int(p)} joint{int(c)}" for p, c in np.asarray(bones).reshape(-1, 2)]
    return "\n".join(lines) + "\n"


# -- mesh level ------------------------------------------------------------------------------------------------------
def marching_cubes_remesh(mesh: trimesh.Trimesh, resolution: int = 128, samples: int = 400_000,
                    seed: int = 0) -> trimesh.Trimesh:
    """Watertight remesh in the manner of demo.py's ``--apply_marching_cubes`` (mesh2sdf ``fix=True`` at 2^7 = 128,
    iso 2 / resolution, in the [-0.95, 0.95] frame): an unsigned distance on the grid's voxel centres, its exterior
    found by flood fill from the grid corner (so only the outer shell is kept), skimage marching cubes at the iso
    level. The distance is measured to ``samples`` dense surface samples (KD-tree) rather than to the exact
    triangles, an approximation well below the iso offset. Returned in the mesh frame."""
    from scipy import ndimage
    from scipy.spatial import cKDTree
    from skimage import measure

    lo, hi = mesh.bounds
    center = (lo + hi) / 2
    scale = 2 * 0.95 / float((hi - lo).max())
    pts, _ = trimesh.sample.sample_surface(mesh, samples, seed=seed)
    pts = np.concatenate([(pts - center) * scale, (mesh.vertices - center) * scale])
    g = (np.arange(resolution) + 0.5) / resolution * 2 - 1
    grid = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    level = 2.0 / resolution
    dist, _ = cKDTree(pts).query(grid, distance_upper_bound=4 * level, workers=-1)
    udf = np.minimum(dist, 1.0).reshape((resolution,) * 3)
    labels, _ = ndimage.label(udf >= level)
    outside = labels == labels[0, 0, 0]
    field = np.where(outside, udf, -udf)  # shell and interior below the level: one outer surface
    field = np.pad(field, 1, constant_values=1.0)  # an outside border: the surface is closed even at the grid edge
    verts, faces, _, _ = measure.marching_cubes(field, level)
    verts = (verts - 1) * (2.0 / resolution) - 1 + 1.0 / resolution
    return trimesh.Trimesh(verts / scale + center, faces, process=False)


def preprocess_mesh(mesh: trimesh.Trimesh, *, num_points: int = 8192, seed: int = 0, marching_cubes: bool = False,
                    mc_resolution: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """demo.py's preprocessing -> (pc_normal (N, 6) float32, transform_params (8,) float32).

    Optional watertight remesh (:func:`marching_cubes_remesh` at ``mc_resolution``^3), ``num_points`` seeded surface
    samples with face normals rounded to fp16, ``normalize_to_unit_cube(0.9995)`` (bbox centre, max |c| = 0.9995;
    computed in fp16, as the reference's fp16-exact center and scale show), fp16 again; transform_params =
    [center(3), scale, pc_center(3), pc_scale] with pc_scale = longest bbox side + 1e-5."""
    src = marching_cubes_remesh(mesh, mc_resolution, seed=seed) if marching_cubes else mesh
    pts, face = trimesh.sample.sample_surface(src, num_points, seed=seed)
    p16 = pts.astype(np.float16)
    nrm = np.asarray(src.face_normals, dtype=np.float32)[face].astype(np.float16).astype(np.float32)
    # fp16 arithmetic, as on the official fp16 arrays (the reference's center and scale are fp16 values)
    center = (p16.min(0) + p16.max(0)) / np.float16(2)
    scale = np.float16(UNIT_CUBE_SCALE) / np.abs(p16 - center).max()
    pc = ((p16 - center) * scale).astype(np.float16).astype(np.float32)
    params = np.concatenate([center.astype(np.float32), [np.float32(scale)], pc_frame(pc)]).astype(np.float32)
    return np.concatenate([pc, nrm], axis=1), params


def pc_frame(xyz) -> np.ndarray:
    """(N, 3) unit-cube points -> [pc_center(3), pc_scale] float32: bbox middle and longest side + 1e-5 (the frame
    the decoded joints live in: mesh-cube coordinates = joint * pc_scale + pc_center)."""
    xyz = np.asarray(xyz, dtype=np.float32)
    lo, hi = xyz.min(0), xyz.max(0)
    return np.concatenate([(lo + hi) / 2, [float((hi - lo).max()) + 1e-5]]).astype(np.float32)


@torch.no_grad()
def official_skeleton(mesh: trimesh.Trimesh, model: SkeletonModel, *, grammar: bool = False, seed: int = 0,
                      marching_cubes: bool = False, mc_resolution: int = 128, num_points: int = 8192) -> Rig:
    """mesh (its own frame) -> Rig without weights, in the mesh frame, through the official pipeline
    (preprocessing, greedy decoding, official post-processing and denormalisation). Joints are reordered
    breadth-first from the official root so the Rig invariants hold; ``meta['official_joint_order']`` keeps each
    joint's index in the official (rig text) numbering."""
    model.eval()
    pc, params = preprocess_mesh(mesh, num_points=num_points, seed=seed, marching_cubes=marching_cubes,
                                 mc_resolution=mc_resolution)
    tokens = generate_official(model, pc, grammar=grammar)
    joints, parents = decode_official(tokens)
    if len(joints) == 0:
        raise ValueError("the official skeleton model generated no joint")
    j, b, root = postprocess_official(joints, parents)
    if len(b) == 0:  # the official pipeline keeps only bone endpoints: nothing is left
        raise ValueError("the official skeleton model generated no bone")
    tree_j, tree_p, order = bones_to_tree(j, b, root)
    names = [f"joint{int(i)}" for i in order]
    meta = {"skeleton_method": "official", "grammar": grammar, "official_joint_order": order.tolist(),
            "num_tokens": int(len(tokens))}
    return Rig(denormalize(tree_j, params), tree_p, names, meta=meta).validate()
