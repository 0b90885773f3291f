"""The official Puppeteer skinning checkpoints (``puppeteer_skin_w_diverse_pose_depth{1,2}.pth``) on our modules.

A file is ``{"model": state_dict}`` of the official ``SkinningNetStacked``: Michelangelo under ``point_encoder.``,
PartField under ``point_embed.model.`` and the skinning head. :func:`load_official_skin` builds our
:class:`~services.skinning.model.SkinningNet` with ``SkinConfig.official(...)`` (same code as our own models, with
the official layout / padded-slot options) and maps every tensor with an explicit, checked mapping
(nanoGPT ``from_pretrained`` style): equal key counts, equal shapes, the known exceptions by name
(Michelangelo's unused ``geo_decoder.*`` / ``shape_projection`` via services.official.michelangelo); a missing or
unexpected key or a wrong shape raises :class:`CheckpointError` naming it. Never ``strict=False``.

Head key mapping (official -> ours; ``i`` a block)::

    scale                                   -> sim_scale
    skeleton_condition.{basis, mlp.*}       -> joint_embed.{basis, proj.*}
    point_embed_pe.{basis, mlp.*}           -> point_embed.{basis, proj.*}
    proj.{0,2}.*                            -> part_proj.{0,2}.*
    point_embed.model.*                     -> part_field.*          (same names inside, see partfield.py)
    blocks.i.rel_pos_{scale, embedding, proj} -> blocks.i.taja.{scale, embed, to_heads}
    blocks.i.{self_attn_j, cross_attn_ps, cross_attn_js, cross_attn_jp, cross_attn_pj}
        .{norm, norm_context, fn.to_q, fn.to_kv, fn.to_out}
                                            -> blocks.i.{joint_self, point_shape, joint_shape, joint_point,
                                               point_joint}.{ln_q, ln_kv, q, kv, proj}
    blocks.i.ff_{j, ps, js, jp, pj}.{norm, fn.net.0, fn.net.2} -> blocks.i.ff.{0..4}.{ln, inp, out}
    point_encoder.*                         -> encoder.*             (services.official.michelangelo)

Pre- and post-processing: :func:`official_point_inputs` is SkinData's generate mode (README of the compat data,
method notes §3.1), :func:`official_vertex_weights` is ``main.py generate()``'s post-processing, and
:func:`official_skin_weights` runs the whole chain on a mesh and a Rig for the service.
"""
from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np
import torch

from services.official import michelangelo as mich
from services.official.michelangelo import CheckpointError
from services.official.skeleton import UNIT_CUBE_SCALE, marching_cubes_remesh
from services.skinning.model import SkinConfig, SkinningNet
from services.skinning.partfield import PartFieldConfig

MICH_PREFIX = "point_encoder."
PARTFIELD_PREFIX = "point_embed.model."
MAX_JOINTS = 70            # the official code's max_joints (slots)
NUM_SAMPLES = 8192         # surface samples; main.py uses all of them as query points
THRESHOLD = 0.35           # generate mode: weights below 0.35 x row max are zeroed
PARTFIELD_HEADS_BY_DIM = {1024: 8, 32: 2}   # transformer heads cannot be read from shapes (full / compat tiny)

ATTN = {"self_attn_j": "joint_self", "cross_attn_ps": "point_shape", "cross_attn_js": "joint_shape",
        "cross_attn_jp": "joint_point", "cross_attn_pj": "point_joint"}
FF = {"ff_j": "0", "ff_ps": "1", "ff_js": "2", "ff_jp": "3", "ff_pj": "4"}
ATTN_PARTS = {"norm": "ln_q", "norm_context": "ln_kv", "fn.to_q": "q", "fn.to_kv": "kv", "fn.to_out": "proj"}
FF_PARTS = {"norm": "ln", "fn.net.0": "inp", "fn.net.2": "out"}
TOP = {"scale": "sim_scale", "skeleton_condition.basis": "joint_embed.basis",
       "skeleton_condition.mlp.": "joint_embed.proj.", "point_embed_pe.basis": "point_embed.basis",
       "point_embed_pe.mlp.": "point_embed.proj.", "proj.": "part_proj.", PARTFIELD_PREFIX: "part_field."}
TAJA = {"rel_pos_scale": "taja.scale", "rel_pos_embedding.": "taja.embed.", "rel_pos_proj.": "taja.to_heads."}


def _rename_pairs():
    """(official prefix, our prefix) pairs, block-level ones with a ``{i}`` placeholder."""
    pairs = list(TOP.items())
    pairs += [(f"blocks.{{i}}.{k}", f"blocks.{{i}}.{v}") for k, v in TAJA.items()]
    for a, b in ATTN.items():
        pairs += [(f"blocks.{{i}}.{a}.{p}.", f"blocks.{{i}}.{b}.{q}.") for p, q in ATTN_PARTS.items()]
    for a, b in FF.items():
        pairs += [(f"blocks.{{i}}.{a}.{p}.", f"blocks.{{i}}.ff.{b}.{q}.") for p, q in FF_PARTS.items()]
    return pairs


def _compile(pairs, reverse=False):
    out = []
    for theirs, ours in pairs:
        src, dst = (ours, theirs) if reverse else (theirs, ours)
        rx = re.compile(re.escape(src).replace(r"\{i\}", r"(?P<i>\d+)") + ("" if src.endswith(".") else "$"))
        out.append((rx, dst))
    return out


_TO_OURS = _compile(_rename_pairs())
_TO_OFFICIAL = _compile(_rename_pairs(), reverse=True)


def _rename(key: str, rules) -> str | None:
    for rx, dst in rules:
        m = rx.match(key)
        if m:
            head = dst.replace("{i}", m.group("i")) if "i" in m.groupdict() else dst
            return head + key[m.end():]
    return None


def official_to_ours(key: str) -> str | None:
    """An official head / PartField key -> our SkinningNet key, or None (unknown, or Michelangelo's)."""
    return None if key.startswith(MICH_PREFIX) else _rename(key, _TO_OURS)


def ours_to_official(key: str) -> str | None:
    """Our SkinningNet key (not ``encoder.*``) -> the official key, or None."""
    return None if key.startswith("encoder.") else _rename(key, _TO_OFFICIAL)


# ---------------------------------------------------------------------------------------------------------------
# configuration from a state dict


def _count(sd: dict, pattern: str) -> int:
    rx = re.compile(pattern)
    return len({m.group(1) for k in sd if (m := rx.fullmatch(k))})


def _need(sd: dict, key: str) -> torch.Tensor:
    if key not in sd:
        raise CheckpointError(f"not an official skinning state dict: missing key {key!r}")
    return sd[key]


def partfield_config_from_state_dict(sd: dict, prefix: str = PARTFIELD_PREFIX, heads: int | None = None,
                                     **overrides) -> PartFieldConfig:
    """PartField sizes from the shapes under ``prefix`` (block resolutions and heads are not in the shapes: the
    defaults / :data:`PARTFIELD_HEADS_BY_DIM`, or pass them)."""
    p = prefix
    pos = _need(sd, p + "triplane_transformer.pos_embed")
    D = int(pos.shape[2])
    low = int(round((pos.shape[1] / 3) ** 0.5))
    up = _need(sd, p + "triplane_transformer.upsampler.weight")
    n_enc = _count(sd, re.escape(p) + r"pvcnn\.pc_encoder\.encoder\.(\d+)\.voxel_layers\.0\.weight")
    chans = [int(_need(sd, f"{p}pvcnn.pc_encoder.encoder.{i}.voxel_layers.0.weight").shape[0]) for i in range(n_enc)]
    default = PartFieldConfig()
    res = [b[2] for b in default.pvcnn_blocks]
    blocks = [[chans[0], 1, res[0]]] + [[c, 1, res[min(i + 1, len(res) - 1)]] for i, c in enumerate(chans[1:])]
    if heads is None:
        heads = PARTFIELD_HEADS_BY_DIM.get(D)
        if heads is None:
            raise CheckpointError(f"cannot infer PartField's transformer heads for width {D}: pass partfield_heads=")
    cfg = dict(
        in_channels=int(_need(sd, p + "pvcnn.pc_encoder.encoder.0.voxel_layers.0.weight").shape[1]),
        pvcnn_blocks=blocks, z_channels=int(_need(sd, p + "pvcnn.unet_encoder.conv_final.weight").shape[0]),
        z_res=low * int(up.shape[2]),
        unet_depth=_count(sd, re.escape(p) + r"pvcnn\.unet_encoder\.down_convs\.(\d+)\.block\.conv1\.weight"),
        unet_start=int(_need(sd, p + "pvcnn.unet_encoder.down_convs.0.block.conv1.weight").shape[0]),
        high_channels=int(up.shape[1]), transformer_dim=D,
        transformer_layers=_count(
            sd, re.escape(p) + r"triplane_transformer\.transformer\.layers\.(\d+)\.norm1\.weight"),
        transformer_heads=int(heads), low_res=low)
    cfg.update(overrides)
    return PartFieldConfig(**cfg)


def config_from_state_dict(sd: dict, *, dim: int | None = None, heads: int | None = None,
                           dim_head: int | None = None, ff_mult: int | None = None, encoder_heads: int | None = None,
                           partfield_heads: int | None = None) -> SkinConfig:
    """SkinConfig.official(...) for an official state dict: depth from the block keys; dim / heads / dim_head /
    ff_mult from the shapes unless given (main.py's defaults are 768 / 8 / 64 / 4; the compat tiny file is
    48 / 4 / 16 / 4). Given values are checked against the shapes by the mapping."""
    w = _need(sd, "skeleton_condition.mlp.weight")
    depth = _count(sd, r"blocks\.(\d+)\.self_attn_j\.fn\.to_q\.weight")
    if depth == 0:
        raise CheckpointError("not an official skinning state dict: no 'blocks.N.self_attn_j.fn.to_q.weight'")
    dim = dim or int(w.shape[0])
    heads = heads or int(_need(sd, "blocks.0.rel_pos_proj.weight").shape[0])
    dim_head = dim_head or int(_need(sd, "blocks.0.self_attn_j.fn.to_q.weight").shape[0]) // heads
    ff_mult = ff_mult or int(_need(sd, "blocks.0.ff_j.fn.net.2.weight").shape[1]) // dim
    enc = mich.encoder_config_from_state_dict(sd, MICH_PREFIX, heads=encoder_heads)
    cfg = SkinConfig.official(depth=depth, dim=dim, heads=heads, dim_head=dim_head, ff_mult=ff_mult,
                              encoder=enc.to_dict(), partfield=partfield_config_from_state_dict(
                                  sd, heads=partfield_heads).to_dict())
    cfg.taja_dim = int(_need(sd, "blocks.0.rel_pos_embedding.weight").shape[1])
    cfg.taja_bins = int(sd["blocks.0.rel_pos_embedding.weight"].shape[0])
    return cfg


# ---------------------------------------------------------------------------------------------------------------
# the checked mapping


def map_official_skin(sd: dict, model: SkinningNet) -> dict[str, torch.Tensor]:
    """Official state dict -> ``model``'s state dict, checked: every official key is mapped (or a known unused
    Michelangelo key), every key of ``model`` is provided, shapes agree; otherwise CheckpointError naming them."""
    ours = model.state_dict()
    problems: list[str] = []
    out: dict[str, torch.Tensor] = {}
    try:
        enc = mich.map_michelangelo(sd, MICH_PREFIX, cfg=model.encoder.cfg)
    except CheckpointError as e:
        problems.append(str(e))
        enc = {}
    for k, v in enc.items():
        out["encoder." + k] = v
    mich_keys = mich.consumed_keys(sd, MICH_PREFIX)
    for k, v in sd.items():
        if k in mich_keys:
            continue
        o = official_to_ours(k)
        if o is None or o not in ours:
            problems.append(f"unexpected key {k!r}")
            continue
        if tuple(v.shape) != tuple(ours[o].shape):
            problems.append(f"{k!r}: shape {tuple(v.shape)} in the file, expected {tuple(ours[o].shape)}")
            continue
        out[o] = v
    if not problems:
        for o in ours:
            if o not in out:
                theirs = ours_to_official(o) if not o.startswith("encoder.") else f"{MICH_PREFIX}... ({o})"
                problems.append(f"missing key {theirs!r}")
        n_unused = len(mich_keys) - len(enc)
        if not problems and len(sd) - n_unused != len(ours):
            problems.append(f"key counts differ: {len(sd)} in the file ({n_unused} known unused), {len(ours)} ours")
    if problems:
        raise CheckpointError("official skinning checkpoint: " + "; ".join(problems))
    return out


def to_official_state_dict(model: SkinningNet) -> dict[str, torch.Tensor]:
    """Our model's state dict under the official keys, including Michelangelo's known-unused keys (as meta
    tensors of their shapes): what an official file for this configuration holds. Works on the meta device."""
    ours = model.state_dict()
    out: dict[str, torch.Tensor] = {}
    enc_cfg = model.encoder.cfg
    enc_sd = {k[len("encoder."):]: v for k, v in ours.items() if k.startswith("encoder.")}
    enc_official = mich.to_official_keys(enc_sd, enc_cfg, MICH_PREFIX)
    for k, v in ours.items():
        if k.startswith("encoder."):
            continue
        theirs = ours_to_official(k)
        if theirs is None:
            raise CheckpointError(f"no official name for our key {k!r}")
        out[theirs] = v
    out.update(enc_official)
    for k, shape in mich.known_unused_shapes(enc_cfg, MICH_PREFIX).items():
        out[k] = torch.empty(shape, device="meta")
    return out


def load_official_skin(path: str | Path, device: str | torch.device = "cpu", **sizes) -> SkinningNet:
    """An official skinning ``.pth`` (``{"model": state_dict}``, as published) -> our SkinningNet in eval mode.

    ``sizes``: dim, heads, dim_head, ff_mult, encoder_heads, partfield_heads (see :func:`config_from_state_dict`;
    all inferred for the published depth-1 / depth-2 files and the compat tiny file)."""
    pkg = torch.load(str(path), map_location="cpu", weights_only=True)
    if not isinstance(pkg, dict) or "model" not in pkg:
        raise CheckpointError(f"{path}: expected a dict with a 'model' state dict (the official .pth layout)")
    return load_official_skin_state_dict(pkg["model"], device=device, **sizes)


def load_official_skin_state_dict(sd: dict, device: str | torch.device = "cpu", **sizes) -> SkinningNet:
    cfg = config_from_state_dict(sd, **sizes)
    model = SkinningNet(cfg)
    model.load_state_dict(map_official_skin(sd, model), strict=True)
    return model.to(device).eval()


# ---------------------------------------------------------------------------------------------------------------
# SkinData generate-mode preprocessing and main.py post-processing


def unit_cube(v: np.ndarray, scale: float = UNIT_CUBE_SCALE) -> tuple[np.ndarray, float]:
    """(center (3,), factor) of normalize_to_unit_cube: centre at the bbox middle, largest |coord| -> ``scale``."""
    v = np.asarray(v, np.float64)
    center = (v.min(0) + v.max(0)) / 2
    return center, scale / max(np.abs(v - center).max(), 1e-12)


def bone_and_graph(joints: np.ndarray, parents: np.ndarray, slots: int):
    """(J, 3) joints, (J,) parents (root -1) -> bone_coor (slots, 6) f32 (parent xyz, joint xyz; the root is its
    own parent; padded rows 0), graph_dist (slots, slots) f32 (hop counts, unreachable inf, padding 999),
    valid (slots,) bool."""
    from services.skinning.predict import bone_coordinates, hop_distances

    J = len(parents)
    bone = np.zeros((slots, 6), np.float32)
    bone[:J] = bone_coordinates(joints, parents)
    hops = hop_distances(parents).astype(np.float32)
    hops[hops == 999] = np.inf
    dist = np.full((slots, slots), 999, np.float32)
    dist[:J, :J] = hops
    valid = np.zeros(slots, bool)
    valid[:J] = True
    return bone, dist, valid


def official_point_inputs(samples: np.ndarray, normals: np.ndarray, vertices: np.ndarray, joints: np.ndarray,
                          parents: np.ndarray, *, query_num: int | None = None, seed: int = 0,
                          slots: int = MAX_JOINTS) -> dict[str, np.ndarray]:
    """SkinData(mode='generate') from surface samples: samples (S, 3) and face normals (S, 3) of the (watertight)
    surface, mesh vertices (V, 3) and joints (J, 3) in the mesh frame -> the model inputs and the vertices, as in
    the compat notes: samples stored fp16; vertex unit-cube transform (0.9995) applied to all; then the sampled
    points' bbox frame (centre, / (longest side + 1e-5)); query points (``query_num`` drawn without replacement,
    all by default) and joints clipped to [-0.5, 0.5]; ``pc_w_norm`` = all samples rescaled to max |c| 0.9995 with
    renormalised normals."""
    pts = np.asarray(samples, np.float16).astype(np.float32)
    nrm = np.asarray(normals, np.float16).astype(np.float32)
    center, f = unit_cube(vertices)
    norm = lambda x: ((np.asarray(x, np.float64) - center) * f)  # noqa: E731
    p, v, j = norm(pts), norm(vertices), norm(joints)
    lo, hi = p.min(0), p.max(0)
    c, s = (lo + hi) / 2, (hi - lo).max() + 1e-5
    p, v, j = (p - c) / s, (v - c) / s, (j - c) / s
    j = np.clip(j, -0.5, 0.5)
    rng = np.random.default_rng(seed)
    q = np.arange(len(p)) if query_num is None or query_num >= len(p) else rng.choice(len(p), query_num, False)
    sample_points = np.concatenate([np.clip(p[q], -0.5, 0.5), nrm[q]], 1).astype(np.float32)
    pw = p / np.abs(p).max() * UNIT_CUBE_SCALE
    nn_ = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    bone, dist, valid = bone_and_graph(j, parents, max(slots, len(parents)))
    return {"sample_points": sample_points, "pc_w_norm": np.concatenate([pw, nn_], 1).astype(np.float32),
            "bone_coor": bone, "graph_dist": dist, "valid_mask": valid, "vertices": v.astype(np.float32)}


@torch.no_grad()
def official_point_weights(model: SkinningNet, inputs: dict) -> np.ndarray:
    """The network on one prepared sample -> (N, slots) float32 weights (softmax over all slots)."""
    t = lambda k: torch.as_tensor(np.asarray(inputs[k]))[None]  # noqa: E731
    dist = t("graph_dist")
    return model(t("sample_points").float(), t("bone_coor").float(), dist, t("valid_mask").bool(),
                 encoder_points=t("pc_w_norm").float())[0].numpy()


def official_vertex_weights(point_weights: np.ndarray, points: np.ndarray, vertices: np.ndarray,
                            valid: np.ndarray, edges: np.ndarray | None = None, *, post_filter: bool = True,
                            threshold: float = THRESHOLD) -> np.ndarray:
    """main.py generate() post-processing: each vertex takes the row of its nearest query point (cKDTree), the valid
    columns are kept, optional ``post_filter`` (1-ring mean over the one-directional (min, max) adjacency, as the
    official code builds it), weights below ``threshold`` x row max zeroed, rows renormalised -> (V, J) float32."""
    from services.skinning.vertex_weights import points_to_vertices, smooth_one_ring, threshold_weights

    W = points_to_vertices(points, point_weights, vertices, k=1, normalise=False)
    W = W[:, np.asarray(valid, bool)]
    if post_filter and edges is not None and len(edges):
        W = smooth_one_ring(W, edges, directed=True, normalise=False)
    return threshold_weights(W, relative=threshold).astype(np.float32)


def official_skin_weights(mesh, rig, model: SkinningNet, *, seed: int = 0, query_num: int | None = None,
                          watertight: bool = True, post_filter: bool = True) -> np.ndarray:
    """mesh (trimesh.Trimesh, V vertices) + Rig (J joints, the mesh's frame) -> (V, J) float32 skin weights with the
    official pipeline: (optional) watertight marching-cubes remesh (the official 128^3 mesh2sdf step), 8,192 seeded
    surface samples with face normals, SkinData generate
    preprocessing, the network, main.py's post-processing (post_filter over the mesh's edges). The remesh is the
    skeleton side's mesh2sdf-style marching cubes (services.official.skeleton), an approximation of the official
    step, so mesh-level outputs are close to, not bit-identical with, the official pipeline's.

    More than 70 joints: the official code skips such a skeleton silently. Here the slot count grows to J (the
    network has no per-slot parameters; there are then no padded slots) and a RuntimeWarning says the result is
    outside the official range."""
    import trimesh

    from services.skinning.vertex_weights import mesh_edges

    J = rig.num_joints
    if J == 1:
        return np.ones((len(mesh.vertices), 1), np.float32)
    if J > MAX_JOINTS:
        warnings.warn(f"{J} joints exceed the official max_joints={MAX_JOINTS} (the official code skips such a "
                      f"skeleton); running with {J} slots", RuntimeWarning, stacklevel=2)
    surface = _watertight(mesh, seed) if watertight else mesh
    rng = np.random.default_rng(seed)
    pts, fidx = trimesh.sample.sample_surface(surface, NUM_SAMPLES, seed=int(rng.integers(2**31)))
    nrm = surface.face_normals[fidx]
    inputs = official_point_inputs(pts, nrm, np.asarray(mesh.vertices), rig.joints, rig.parents,
                                   query_num=query_num, seed=seed, slots=max(MAX_JOINTS, J))
    W = official_point_weights(model, inputs)
    return official_vertex_weights(W, inputs["sample_points"][:, :3], inputs["vertices"], inputs["valid_mask"],
                                   mesh_edges(np.asarray(mesh.faces)), post_filter=post_filter)


def _watertight(mesh, seed: int = 0):
    """The watertight marching-cubes surface at 128^3 (shared with the skeleton side's demo.py preprocessing,
    services.official.skeleton.marching_cubes_remesh); a mesh it cannot remesh samples its own surface."""
    try:
        wt = marching_cubes_remesh(mesh, 128, seed=seed)
        return wt if len(wt.faces) else mesh
    except Exception:  # noqa: BLE001 - degenerate input
        return mesh
