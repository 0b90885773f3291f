"""The ``eval skeleton|skin`` driver: find ground-truth rigs under a folder, run a predictor on each, score them with
the paper's metrics (reference §6.1, §6.2), print a table and write JSON ``{"summary": {...}, "assets": [...]}``.

Ground truth, read recursively from DIR:
- skinned ``.glb`` / ``.gltf``: the bind pose (services.assets.gltf_reader), helper joints pruned (services.rig.prune);
- RigNet pairs ``NAME.obj`` + ``NAME_rig.txt`` (so also ``NAME_ori.obj`` + ``NAME_ori_rig.txt``), else
  ``NAME.obj`` + ``NAME.txt`` (the Articulation-XL sample), else ``mesh.obj`` + ``rig.txt`` in one folder (the
  Puppeteer demos), with the same pruning.

Skeleton scoring: GT and prediction are mapped to the evaluation frame (services.eval.frame), the GT clipped to
[-0.5, 0.5], both go through the merge (0.0025) and connectivity (0.02) post-processing, then CD-J2J/J2B/B2B x 100.
A predictor that raises, returns None, or leaves no bone is a **failed** asset: counted in ``failed`` and listed,
never dropped silently; the summary means are over the scored assets, as in the paper, next to that count.
Skin scoring gives the predictor the GT skeleton (no weights) and reports precision/recall in %, L1 and the
deformation error (mean vertex distance in the evaluation frame under 10 seeded random poses).
"""
from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import trimesh

from services.assets.gltf_reader import read_skinned
from services.assets.mesh_io import load_mesh
from services.assets.rignet import read_rignet, write_rignet
from services.data.split import split_of
from services.eval.frame import eval_frame
from services.eval.skeleton_metrics import skeleton_distances
from services.eval.skin_metrics import THRESHOLD, THRESHOLD_MODELSRESOURCE, deformation_error, skin_scores
from services.rig.prune import prune_helper_joints
from services.rig.rig import Rig
from services.skeleton.postprocess import postprocess_bones

SkeletonPredictor = Callable[[trimesh.Trimesh], Rig]
SkinPredictor = Callable[[trimesh.Trimesh, Rig], np.ndarray]
SKELETON_KEYS = ("cd_j2j", "cd_j2b", "cd_b2b")
SKIN_KEYS = ("precision", "recall", "l1", "deform_error")


@dataclass
class Source:
    """One ground-truth asset on disk: ``rig`` is None for a skinned glTF, else the RigNet txt beside ``mesh``."""

    name: str
    mesh: Path
    rig: Path | None = None


@dataclass
class Asset:
    """A loaded ground truth: the mesh and its pruned Rig (with (V, J) weights) in the mesh's own frame."""

    name: str
    mesh: trimesh.Trimesh
    rig: Rig


def find_sources(root: str | Path) -> list[Source]:
    """Every GT asset under the folder ``root`` (recursively, sorted by path; names relative to ``root``), or the
    one asset ``root`` names when it is a file (named by its stem)."""
    root = Path(root)
    out = []
    paths, base = ([root], root.parent) if root.is_file() else (sorted(root.rglob("*")), root)
    for path in paths:
        name = str(path.relative_to(base).with_suffix(""))
        if path.suffix.lower() in (".glb", ".gltf"):
            out.append(Source(name, path))
        elif path.suffix.lower() == ".obj":
            candidates = [path.with_name(path.stem + "_rig.txt"), path.with_suffix(".txt")]
            if path.name == "mesh.obj":
                candidates.append(path.with_name("rig.txt"))
            rig = next((c for c in candidates if c.is_file()), None)
            if rig is not None:
                out.append(Source(name, path, rig))
    return out


def load_source(src: Source) -> Asset:
    """Read a Source and apply the GT rules: bind pose, helper joints pruned, one connected tree."""
    if src.rig is None:
        skinned = read_skinned(src.mesh, load_clips=False)
        mesh, rig = skinned.mesh, skinned.rig
    else:
        mesh = load_mesh(src.mesh, keep_vertex_order=True)
        rig = read_rignet(src.rig, vertices=mesh.vertices)
    if rig.weights is None:
        raise ValueError(f"{src.name}: the ground truth has no skin weights")
    return Asset(src.name, mesh, prune_helper_joints(rig)[0])


def _processed_bones(joints: np.ndarray, parents: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(J, 3) frame joints and their parents -> post-processed (J', 3) joints and (B, 2) bones."""
    child = np.nonzero(parents >= 0)[0]
    return postprocess_bones(joints, np.stack([parents[child], child], axis=1))


def score_skeleton(asset: Asset, predictor: SkeletonPredictor) -> dict:
    """Per-asset record: status 'ok' with the three distances x 100 and joint counts, or 'failed' with the error."""
    frame, samples, _ = eval_frame(asset.mesh)
    gt_joints, gt_bones = _processed_bones(np.clip(frame.apply(asset.rig.joints), -0.5, 0.5), asset.rig.parents)
    record = {"name": asset.name, "joints_gt": int(len(gt_joints))}
    if len(gt_bones) == 0:  # e.g. a one-bone prop rig whose two joints merge: nothing to compare against
        return dict(record, status="unscorable", time_s=0.0, error="the ground truth has no bone after post-processing")
    # what --plots draws (services.eval.plots), in the evaluation frame; evaluate() pops it from the JSON record
    record["overlay"] = {"gt_joints": gt_joints, "gt_bones": gt_bones, "points": frame.apply(samples[::4])}
    start = time.perf_counter()
    try:
        pred = predictor(asset.mesh)
        if pred is None:
            raise ValueError("the predictor returned no skeleton")
        record["time_s"] = time.perf_counter() - start
        pred_joints, pred_bones = _processed_bones(frame.apply(pred.joints), pred.parents)
        if len(pred_bones) == 0:
            raise ValueError("no bone left after post-processing")
    except Exception as exc:  # any failure of the predictor is a failed generation, counted below
        record.setdefault("time_s", time.perf_counter() - start)
        return dict(record, status="failed", error=f"{type(exc).__name__}: {exc}")
    dist = skeleton_distances(pred_joints, pred_bones, gt_joints, gt_bones)
    record.update({k: 100.0 * v for k, v in dist.items()}, status="ok", joints_pred=int(len(pred_joints)))
    record["joint_count_error"] = abs(record["joints_pred"] - record["joints_gt"])
    record["prediction"] = pred
    record["overlay"].update(pred_joints=pred_joints, pred_bones=pred_bones)
    return record


def score_skin(asset: Asset, predictor: SkinPredictor, threshold: float = THRESHOLD) -> dict:
    """Per-asset record: precision and recall in %, L1, deformation error (frame units), or 'failed'."""
    rig = asset.rig
    skeleton = Rig(rig.joints, rig.parents, rig.names)
    record = {"name": asset.name, "joints_gt": rig.num_joints}
    start = time.perf_counter()
    try:
        pred = np.asarray(predictor(asset.mesh, skeleton), dtype=np.float64)
        record["time_s"] = time.perf_counter() - start
        if pred.shape != rig.weights.shape or not np.all(np.isfinite(pred)):
            raise ValueError(f"weights of shape {pred.shape}, expected finite {rig.weights.shape}")
    except Exception as exc:  # counted as failed, like a failed skeleton
        record.setdefault("time_s", time.perf_counter() - start)
        return dict(record, status="failed", error=f"{type(exc).__name__}: {exc}")
    scores = skin_scores(pred, rig.weights, threshold)
    frame = eval_frame(asset.mesh)[0]
    framed = Rig(frame.apply(rig.joints), rig.parents, rig.names, rig.weights)
    record.update(
        precision=100.0 * scores["precision"], recall=100.0 * scores["recall"], l1=scores["l1"],
        deform_error=deformation_error(frame.apply(asset.mesh.vertices), pred, framed), status="ok",
    )
    record["prediction"] = Rig(rig.joints, rig.parents, rig.names, _rows_to_one(pred))
    return record


def _rows_to_one(w: np.ndarray) -> np.ndarray:
    """(V, J) non-negative weights with every row summing to 1 (an all-zero row goes to its first joint)."""
    w = np.clip(w, 0.0, None)
    s = w.sum(axis=1, keepdims=True)
    w = np.where(s > 0, w / np.where(s > 0, s, 1.0), 0.0)
    w[s[:, 0] <= 0, 0] = 1.0
    return w.astype(np.float32)


def summarize(records: list[dict], keys: tuple[str, ...]) -> dict:
    """Means of ``keys`` over the scored records, plus count (all assets), failed (the predictor's fault),
    unscorable (the ground truth's: reported, not averaged), and mean time per asset."""
    ok = [r for r in records if r["status"] == "ok"]
    summary = {k: (float(np.mean([r[k] for r in ok])) if ok else None) for k in keys}
    summary.update(count=len(records), failed=sum(r["status"] == "failed" for r in records),
                   unscorable=sum(r["status"] == "unscorable" for r in records),
                   time_s=float(np.mean([r["time_s"] for r in records])) if records else None)
    if ok and "joint_count_error" in ok[0]:
        summary["joint_count_error"] = float(np.mean([r["joint_count_error"] for r in ok]))
    return summary


def format_table(records: list[dict], summary: dict, keys: tuple[str, ...]) -> str:
    """A fixed-width table: one row per asset (failed ones show the error), then the mean row and counts."""
    cols = list(keys) + (["joint_count_error"] if "joint_count_error" in summary else []) + ["time_s"]
    width = max([len(r["name"]) for r in records] + [8])
    lines = [f"{'asset':<{width}} " + " ".join(f"{c:>13}" for c in cols)]
    for r in records:
        if r["status"] == "ok":
            lines.append(f"{r['name']:<{width}} " + " ".join(f"{r[c]:>13.4f}" for c in cols))
        else:
            lines.append(f"{r['name']:<{width}} {r['status'].upper()} {r['error']}")
    mean = " ".join(f"{summary[c]:>13.4f}" if summary.get(c) is not None else f"{'-':>13}" for c in cols)
    lines.append(f"{'mean':<{width}} {mean}")
    lines.append(f"{summary['count']} assets, {summary['failed']} failed, {summary['unscorable']} unscorable")
    return "\n".join(lines)


def resolve_predictor(task: str, spec: str) -> Callable:
    """'geometric' -> the geometric fallback of ``task``; 'default' -> the shipped checkpoint when one is installed
    (skeleton: the newest models/skeleton-*/model.pt, services.skeleton.predict), else the geometric fallback;
    'official' -> the official Puppeteer weights in models/official/ (services.pipeline.rigging);
    'module.path:function' -> that callable (skeleton: mesh -> Rig; skin: (mesh, Rig) -> (V, J))."""
    if spec == "official":
        from services.pipeline.rigging import make_skeleton, make_weights

        if task == "skeleton":
            return lambda mesh: make_skeleton(mesh, "official")[0]
        return lambda mesh, rig: make_weights(mesh, rig, "official")[0]
    if spec == "default" and task == "skeleton":
        from services.skeleton.predict import default_checkpoint, predict_default

        if default_checkpoint() is not None:
            return predict_default
    if spec == "default" and task == "skin":
        from services.skinning.predict import default_checkpoint, shipped_predictor

        if default_checkpoint() is not None:  # the shipped skinning network
            return shipped_predictor
    if spec in ("geometric", "default"):
        if task == "skeleton":
            from services.skeleton.geometric import geometric_skeleton

            return geometric_skeleton
        from services.skinning.geometric import geometric_weights

        return geometric_weights
    module, _, attr = spec.partition(":")
    if not attr:
        raise ValueError(f"--model must be 'default', 'geometric', 'official' or 'module:function', got {spec!r}")
    return getattr(importlib.import_module(module), attr)


def evaluate(
    task: str,
    assets: list[Asset],
    predictor: Callable,
    modelsresource: bool = False,
    save_predictions: str | Path | None = None,
    plots: str | Path | None = None,
) -> dict:
    """Score every asset; returns {"summary": {...}, "assets": [...]} (JSON-ready: predictions are not kept).

    ``save_predictions`` writes each predicted rig as DIR/<asset name>_rig.txt (RigNet format); ``plots`` writes the
    PNGs of services.eval.plots.write_plots into DIR (per-asset bars; skeleton: overlays of the worst assets).
    """
    if task == "skeleton":
        records = [score_skeleton(a, predictor) for a in assets]
        keys = SKELETON_KEYS
    else:
        threshold = THRESHOLD_MODELSRESOURCE if modelsresource else THRESHOLD
        records = [score_skin(a, predictor, threshold) for a in assets]
        keys = SKIN_KEYS
    overlays = []
    for r in records:
        pred = r.pop("prediction", None)
        overlay = r.pop("overlay", None)
        if overlay is not None:
            overlays.append(dict(overlay, name=r["name"], status=r["status"], cd_j2j=r.get("cd_j2j")))
        if save_predictions is not None and pred is not None:
            out = Path(save_predictions) / f"{r['name']}_rig.txt"
            out.parent.mkdir(parents=True, exist_ok=True)
            write_rignet(pred, out)
    result = {"summary": summarize(records, keys), "assets": records}
    if plots is not None:
        from services.eval.plots import write_plots

        for path in write_plots(task, result, overlays, plots):
            print(f"wrote {path}", file=sys.stderr)
    return result


def main(argv: list[str] | None = None) -> int:
    """CLI: ``eval skeleton|skin --data DIR [--model SPEC] [--json OUT] [--save-predictions DIR] [--plots DIR]
    [--modelsresource] [--split train|validation]``; prints the table, returns 0 (1 when no asset was found)."""
    ap = argparse.ArgumentParser(prog="puppeteer3d eval", description=__doc__.splitlines()[0])
    ap.add_argument("task", choices=("skeleton", "skin"))
    ap.add_argument("--data", required=True, help="folder searched recursively for GT assets")
    ap.add_argument("--model", default="default", help="default | geometric | module.path:function")
    ap.add_argument("--json", help="write {summary, assets} here")
    ap.add_argument("--save-predictions", help="write predicted rigs here as RigNet txt")
    ap.add_argument("--plots", help="write PNG plots here (per-asset bars; skeleton: overlays of the worst cases)")
    ap.add_argument("--modelsresource", action="store_true", help="skin threshold 0.35 instead of 0.15")
    ap.add_argument("--split", choices=("train", "validation"), help="keep only assets of this split (services.data.split)")
    args = ap.parse_args(argv)

    sources = [s for s in find_sources(args.data) if args.split is None or split_of(s.mesh) == args.split]
    if not sources:
        print(f"no ground-truth asset under {args.data}", file=sys.stderr)
        return 1
    assets = [load_source(s) for s in sources]
    result = evaluate(args.task, assets, resolve_predictor(args.task, args.model), args.modelsresource,
                      args.save_predictions, args.plots)
    keys = SKELETON_KEYS if args.task == "skeleton" else SKIN_KEYS
    print(format_table(result["assets"], result["summary"], keys))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
