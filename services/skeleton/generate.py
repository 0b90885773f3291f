"""Skeleton decoding that is valid by construction, then the official post-processing, back to the mesh frame.

Grammar (:func:`allowed_tokens`), applied to the logits at every step k (k = tokens generated after BOS; joint
j = k // 4 is being written, slot k mod 4):

- slot x: a coordinate token; EOS too once ``min_joints`` (2) joints exist; only EOS once ``max_joints`` exist;
- slots y, z: a coordinate token; a joint's z may not complete the bins of an earlier joint (no exact duplicates, so
  at least two distinct joints, hence at least one bone after the merge step, and no step is spent on a joint the
  merge would drop);
- slot parent: joint 0 takes value 0 (the **root, deterministic**: the first joint and only it); joint j >= 1 takes
  values 1..j (a parent among the joints already generated).

So every finished sequence decodes to a tree with the root at 0 and ``parents[j] < j``, and no generation can fail.
Decoding: ``greedy`` (default, as the official demo, except that it stops at the median length: :func:`_greedy`),
``sample`` (temperature / top-k, seeded) or ``beam``; all with the KV cache (``use_cache=False`` recomputes the whole
prefix each step, for tests and the benchmark). Indicators follow the canonical order (shape tokens row 0, joint j's
tokens row j + 1).

Then (:func:`tokens_to_rig`): decode at bin centres in the [-0.5, 0.5] evaluation frame, the official merge (0.0025)
and connectivity (0.02) post-processing (services.skeleton.postprocess), breadth-first order from the root, and the
inverse evaluation-frame transform to the mesh frame.
"""
from __future__ import annotations

import numpy as np
import torch
import trimesh

from services.eval.frame import eval_frame
from services.rig.rig import Rig
from services.skeleton.model import KVCache, SkeletonModel
from services.skeleton.ordering import canonical_indicators
from services.skeleton.postprocess import postprocess_skeleton
from services.skeleton.shape_encoder import to_encoder_frame
from services.skeleton.tokenizer import BOS, EOS, N_BINS, OFFSET, VOCAB_SIZE, decode_joints

MIN_JOINTS = 2


def allowed_tokens(generated: list[int], max_joints: int, min_joints: int = MIN_JOINTS) -> np.ndarray:
    """Tokens generated after BOS (a list of ids) -> (VOCAB_SIZE,) bool mask of the tokens allowed next."""
    k = len(generated)
    slot, j = k % 4, k // 4
    mask = np.zeros(VOCAB_SIZE, dtype=bool)
    if slot == 0:
        if j >= max_joints:
            mask[EOS] = True
            return mask
        mask[OFFSET:OFFSET + N_BINS] = True
        mask[EOS] = j >= max(min_joints, 1)
    elif slot in (1, 2):
        mask[OFFSET:OFFSET + N_BINS] = True
        if slot == 2:  # no joint may repeat an earlier one's bins (the merge step would drop it)
            xy = generated[4 * j:4 * j + 2]
            for i in range(j):
                if generated[4 * i:4 * i + 2] == xy:
                    mask[generated[4 * i + 2]] = False
    else:
        if j == 0:
            mask[OFFSET] = True
        else:
            mask[OFFSET + 1:OFFSET + 1 + j] = True
    return mask


def _prefill(model: SkeletonModel, shape: torch.Tensor) -> tuple[torch.Tensor, KVCache]:
    """shape (B, P, De) -> (logits after BOS (B, V), cache)."""
    B = shape.shape[0]
    dev = shape.device
    x = torch.cat([model.embed_prefix(shape, torch.zeros(B, dtype=torch.long, device=dev)),
                   model.embed_tokens(torch.full((B, 1), BOS, device=dev), torch.full((B, 1), -1, device=dev))], 1)
    logits, cache = model.run(x)
    return logits[:, -1], cache


def _full(model: SkeletonModel, shape: torch.Tensor, seqs: torch.Tensor) -> torch.Tensor:
    """No-cache step: shape (B, P, De), seqs (B, T) starting with BOS -> logits of the next token (B, V)."""
    ind = torch.as_tensor(canonical_indicators(seqs.shape[1]), device=seqs.device)[None].expand_as(seqs)
    B = shape.shape[0]
    x = torch.cat([model.embed_prefix(shape, torch.zeros(B, dtype=torch.long, device=shape.device)),
                   model.embed_tokens(seqs, ind)], 1)
    return model.run(x)[0][:, -1]


def _step(model: SkeletonModel, token: torch.Tensor, t: int, cache: KVCache) -> tuple[torch.Tensor, KVCache]:
    """token (B,) at skeleton position t (>= 1) -> (logits of the next token (B, V), cache)."""
    ind = torch.full((token.shape[0], 1), 1 + (t - 1) // 4, dtype=torch.long, device=token.device)
    logits, cache = model.run(model.embed_tokens(token[:, None], ind, start=t), cache)
    return logits[:, -1], cache


def _greedy(lg: torch.Tensor, survival: float) -> tuple[int, float]:
    """Masked logits (V,) and the path's survival so far -> (greedy token, survival after this step).

    At a joint boundary, where EOS competes with the coordinate bins, the skeleton stops at the median of the length
    the model gives along the path: once the probability of having stopped at some boundary so far reaches 1/2.
    Otherwise the likeliest bin. A plain argmax sets EOS against the single likeliest bin, so it stops while most
    of the mass says go on (8 joints for the validation quadrupeds' 38-42); stopping only where this boundary's own
    EOS probability passes 1/2 runs to the joint cap instead."""
    if torch.isinf(lg[EOS]):
        return int(lg.argmax()), survival
    survival *= 1.0 - float(torch.softmax(lg, -1)[EOS])
    if survival <= 0.5:
        return EOS, survival
    go_on = lg.clone()
    go_on[EOS] = float("-inf")
    return int(go_on.argmax()), survival


@torch.no_grad()
def decode(model: SkeletonModel, shape: torch.Tensor, max_joints: int | None = None, strategy: str = "greedy",
           temperature: float = 1.0, top_k: int = 0, beams: int = 4, seed: int = 0,
           use_cache: bool = True) -> list[int]:
    """shape tokens (1, P, De) -> generated token ids after BOS (ending with EOS), grammar-valid.

    ``strategy``: 'greedy' | 'sample' (``temperature``, ``top_k``, seeded by ``seed``) | 'beam' (``beams``)."""
    cap = min(max_joints or model.cfg.max_joints, model.cfg.max_joints)
    if strategy == "beam":
        return _beam(model, shape, cap, beams)
    gen = torch.Generator().manual_seed(seed)
    out: list[int] = []
    survival = 1.0  # greedy: the probability, along this path, that the skeleton goes on past the last boundary
    if use_cache:
        logits, cache = _prefill(model, shape)
    else:
        logits = _full(model, shape, torch.tensor([[BOS]], device=shape.device))
    while True:
        mask = torch.as_tensor(allowed_tokens(out, cap), device=logits.device)
        lg = logits[0].float().masked_fill(~mask, float("-inf"))
        if strategy == "greedy":
            tok, survival = _greedy(lg, survival)
        elif strategy == "sample":
            lg = lg / max(temperature, 1e-6)
            if top_k > 0:
                kth = torch.topk(lg, min(top_k, int(mask.sum()))).values[-1]
                lg = lg.masked_fill(lg < kth, float("-inf"))
            tok = int(torch.multinomial(torch.softmax(lg, -1).cpu(), 1, generator=gen))
        else:
            raise ValueError(f"unknown decoding strategy {strategy!r}")
        out.append(tok)
        if tok == EOS:
            return out
        if use_cache:
            logits, cache = _step(model, torch.tensor([tok], device=shape.device), len(out), cache)
        else:
            seq = torch.tensor([[BOS] + out], device=shape.device)
            logits = _full(model, shape, seq)


def _beam(model: SkeletonModel, shape: torch.Tensor, cap: int, width: int) -> list[int]:
    """Beam search under the grammar; finished hypotheses are ranked by mean log-probability."""
    logits, cache = _prefill(model, shape)
    beams: list[tuple[float, list[int]]] = [(0.0, [])]
    done: list[tuple[float, list[int]]] = []
    while beams:
        logp = torch.log_softmax(logits.float(), -1)
        cand = []
        for b, (score, seq) in enumerate(beams):
            mask = torch.as_tensor(allowed_tokens(seq, cap))
            lp = logp[b].cpu().masked_fill(~mask, float("-inf"))
            vals, idx = torch.topk(lp, min(width, int(mask.sum())))
            cand += [(score + float(v), b, int(i)) for v, i in zip(vals, idx)]
        cand.sort(key=lambda c: -c[0])
        keep, rows = [], []
        for score, b, tok in cand:
            seq = beams[b][1] + [tok]
            if tok == EOS:
                done.append((score / len(seq), seq))
            elif len(keep) < width:
                keep.append((score, seq))
                rows.append(b)
            if len(keep) >= width:
                break
        if len(done) >= width or not keep:
            break
        idx = torch.tensor(rows, device=shape.device)
        cache = [(k.index_select(0, idx), v.index_select(0, idx)) for k, v in cache]
        toks = torch.tensor([s[-1] for _, s in keep], device=shape.device)
        logits, cache = _step(model, toks, len(keep[0][1]), cache)
        beams = keep
    if not done:  # unreachable with the grammar's joint cap, kept as a guard
        done = [(s / max(len(q), 1), q + [EOS]) for s, q in beams]
    return max(done, key=lambda d: d[0])[1]


def shape_input(points6: np.ndarray, device: str | torch.device = "cpu") -> tuple[torch.Tensor, torch.Tensor]:
    """(N, 6) xyz + normals in the evaluation frame -> encoder-frame points (1, N, 3), normals (1, N, 3)."""
    p = torch.as_tensor(np.asarray(points6, dtype=np.float32), device=device)
    return to_encoder_frame(p[None, :, :3]), p[None, :, 3:6]


def tokens_to_skeleton(tokens: list[int], max_joints: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Generated tokens -> post-processed (joints (J, 3) in the evaluation frame, parents (J,), root at 0)."""
    joints, parents = decode_joints(tokens)
    joints, parents, _ = postprocess_skeleton(joints, parents)
    if max_joints is not None and len(joints) > max_joints:  # BFS order: a prefix is still a tree
        joints, parents = joints[:max_joints], parents[:max_joints]
    return joints, parents


@torch.no_grad()
def generate_rig(model: SkeletonModel, mesh: trimesh.Trimesh, max_joints: int | None = None,
                 strategy: str = "greedy", seed: int = 0, **kwargs) -> Rig:
    """mesh (its own frame) -> Rig without weights, in the mesh frame (8,192 seeded samples, as the shards)."""
    model.eval()
    frame, points, normals = eval_frame(mesh, seed=0)
    cloud = np.concatenate([frame.apply(points), normals], axis=1)
    dev = next(model.parameters()).device
    shape = model.encode(*shape_input(cloud, dev))
    tokens = decode(model, shape, max_joints, strategy, seed=seed, **kwargs)
    joints, parents = tokens_to_skeleton(tokens, max_joints)
    names = [f"joint{i}" for i in range(len(joints))]
    return Rig(frame.invert(joints), parents, names, meta={"skeleton_method": "model"}).validate()
