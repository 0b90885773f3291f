"""PNG plots of an evaluation (issue 4): per-asset bars of a metric, and overlays of predicted vs GT skeletons.

- ``plot_per_asset(result, metric, path)``: horizontal bars, one per asset in table order, for one metric or a
  group of metrics side by side (skin: ``("precision", "recall")``); a failed generation has no bar, a red
  "FAILED" tag and a red name instead; dashed lines are the summary means (over the scored assets).
- ``plot_skeleton_overlays(overlays, path, worst_k=4)``: the ``worst_k`` scored assets with the highest CD-J2J, one row
  each, three orthographic views of the evaluation frame ([-0.5, 0.5]^3: front x|y, side z|y, top x|z), GT bones
  blue and predicted bones red over grey surface samples, the row titled with the asset name and its CD-J2J.
  An overlay is a dict ``name, status, cd_j2j, gt_joints (J, 3), gt_bones (B, 2) or gt_parents (J,), pred_joints,
  pred_bones or pred_parents, points (optional (N, 3))``, all in the evaluation frame (what ``evaluate`` keeps).
- ``write_plots(task, result, overlays, out_dir)``: what ``eval --plots DIR`` writes; returns the paths.

Rendering uses matplotlib's Agg backend (no display); matplotlib is imported only when a plot is drawn.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

GT_COLOR = "#1f77b4"
PRED_COLOR = "#d62728"
FAILED_COLOR = "#d62728"
SERIES_COLORS = ("#4c72b0", "#dd8452", "#55a868", "#8172b2")
DPI = 100
LABELS = {
    "cd_j2j": "CD-J2J (x100, eval frame)", "cd_j2b": "CD-J2B (x100, eval frame)", "cd_b2b": "CD-B2B (x100, eval frame)",
    "precision": "precision (%)", "recall": "recall (%)", "l1": "L1 of skin weights",
    "deform_error": "deformation error (eval frame)", "joint_count_error": "joint-count error", "time_s": "time (s)",
}
# (horizontal axis, vertical axis, title) of the three orthographic views; y is up in the evaluation frame
VIEWS = ((0, 1, "front (x | y)"), (2, 1, "side (z | y)"), (0, 2, "top (x | z)"))
AXIS_NAMES = "xyz"


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, facecolor="white")
    _pyplot().close(fig)
    return path


def plot_per_asset(result: dict, metric: str | Sequence[str], path: str | Path) -> Path:
    """Horizontal bars of ``metric`` (a key, or several keys grouped) for each asset of ``result["assets"]``."""
    plt = _pyplot()
    metrics = [metric] if isinstance(metric, str) else list(metric)
    records, summary = result["assets"], result.get("summary", {})
    n = len(records)
    font = 9 if n <= 60 else 6
    fig, ax = plt.subplots(figsize=(8.0, min(max(3.4, 1.6 + 0.26 * n * max(1, len(metrics) * 0.6)), 300.0)),
                           layout="constrained")
    y = np.arange(n)
    height = 0.8 / len(metrics)
    scored = [r[m] for r in records if r.get("status") == "ok" for m in metrics if r.get(m) is not None]
    right = max(scored, default=1.0) or 1.0
    for i, m in enumerate(metrics):
        offset = (i - (len(metrics) - 1) / 2) * height
        values = [r.get(m) if r.get("status") == "ok" else None for r in records]
        ok = [j for j, v in enumerate(values) if v is not None]
        color = SERIES_COLORS[i % len(SERIES_COLORS)]
        bars = ax.barh(y[ok] + offset, [values[j] for j in ok], height=height * 0.95, color=color,
                       label=LABELS.get(m, m))
        if n <= 60:
            ax.bar_label(bars, fmt="%.3g", padding=2, fontsize=font - 1)
        if summary.get(m) is not None:
            ax.axvline(summary[m], color=color, linestyle="--", linewidth=1.0,
                       label=f"mean {m} = {summary[m]:.3g}")
    for j, r in enumerate(records):
        if r.get("status") != "ok":
            ax.text(right * 0.01, j, "FAILED", color=FAILED_COLOR, fontsize=font, fontweight="bold", va="center")
    ax.set_yticks(y, [_short(r["name"]) for r in records], fontsize=font)
    for tick, r in zip(ax.get_yticklabels(), records):
        if r.get("status") != "ok":
            tick.set_color(FAILED_COLOR)
    ax.set_ylim(n - 0.5, -0.5)  # first asset on top, as in the table
    ax.set_xlim(0, right * 1.12)
    ax.set_xlabel(" / ".join(LABELS.get(m, m) for m in metrics))
    failed = summary.get("failed", sum(r.get("status") != "ok" for r in records))
    ax.set_title(f"{' / '.join(metrics)} per asset: {summary.get('count', n)} assets, {failed} failed", fontsize=11)
    ax.grid(axis="x", alpha=0.3)
    if n:
        fig.legend(fontsize=8, loc="outside lower center", ncols=2 * len(metrics), frameon=False)
    return _save(fig, path)


def _short(name: str, width: int = 44) -> str:
    """``name`` cut in the middle to at most ``width`` characters (asset paths can be long hashes)."""
    return name if len(name) <= width else name[: width // 2 - 1] + "..." + name[-(width - width // 2 - 2):]


def _bones(overlay: dict, side: str) -> np.ndarray:
    """(B, 2) bones of ``side`` ('gt' or 'pred') from its ``*_bones`` or ``*_parents``."""
    if overlay.get(f"{side}_bones") is not None:
        return np.asarray(overlay[f"{side}_bones"], dtype=np.int64).reshape(-1, 2)
    parents = np.asarray(overlay[f"{side}_parents"], dtype=np.int64)
    child = np.nonzero(parents >= 0)[0]
    return np.stack([parents[child], child], axis=1)


def _draw_skeleton(ax, joints: np.ndarray, bones: np.ndarray, a: int, b: int, color: str, width: float, label: str):
    from matplotlib.collections import LineCollection

    joints = np.asarray(joints, dtype=np.float64).reshape(-1, 3)
    if len(bones):
        segs = joints[bones][:, :, [a, b]]
        ax.add_collection(LineCollection(segs, colors=color, linewidths=width, label=label))
    ax.scatter(joints[:, a], joints[:, b], s=9, color=color, zorder=3, edgecolors="none")


def worst_overlays(overlays: Sequence[dict], k: int) -> list[dict]:
    """The ``k`` scored overlays (status ok, with a prediction) of highest CD-J2J, worst first."""
    scored = [o for o in overlays if o.get("status", "ok") == "ok" and o.get("pred_joints") is not None]
    return sorted(scored, key=lambda o: -float(o.get("cd_j2j") or 0.0))[:max(0, k)]


def plot_skeleton_overlays(assets_with_pred_and_gt: Sequence[dict], path: str | Path, worst_k: int = 4) -> Path:
    """The ``worst_k`` scored overlays by CD-J2J, GT vs predicted, three orthographic views each (module doc)."""
    plt = _pyplot()
    worst = worst_overlays(assets_with_pred_and_gt, worst_k)
    scored = len(worst_overlays(assets_with_pred_and_gt, len(assets_with_pred_and_gt)))
    failed = len(assets_with_pred_and_gt) - scored
    rows = max(1, len(worst))
    fig, axes = plt.subplots(rows, 3, figsize=(9.6, 0.7 + 3.2 * rows), squeeze=False, layout="constrained")
    fig.suptitle(f"worst {len(worst)} of {scored} scored assets by CD-J2J ({failed} failed, not drawn) - "
                 f"GT blue, predicted red, eval frame [-0.5, 0.5]", fontsize=10)
    if not worst:
        for ax in axes[0]:
            ax.set_axis_off()
        axes[0][1].text(0.5, 0.5, "no scored asset to draw", ha="center", va="center", fontsize=12,
                        transform=axes[0][1].transAxes)
    for row, overlay in enumerate(worst):
        gt_j, pred_j = overlay["gt_joints"], overlay["pred_joints"]
        gt_b, pred_b = _bones(overlay, "gt"), _bones(overlay, "pred")
        points = overlay.get("points")
        for col, (a, b, view) in enumerate(VIEWS):
            ax = axes[row][col]
            if points is not None and len(points):
                pts = np.asarray(points).reshape(-1, 3)
                ax.scatter(pts[:, a], pts[:, b], s=0.6, color="0.82", edgecolors="none", zorder=1)
            _draw_skeleton(ax, gt_j, gt_b, a, b, GT_COLOR, 2.2, f"GT ({len(gt_j)} joints)")
            _draw_skeleton(ax, pred_j, pred_b, a, b, PRED_COLOR, 1.4, f"predicted ({len(pred_j)} joints)")
            ax.set_xlim(-0.5, 0.5)
            ax.set_ylim(-0.5, 0.5)
            ax.set_aspect("equal")
            ax.tick_params(labelsize=7)
            ax.set_xlabel(AXIS_NAMES[a], fontsize=8, labelpad=1)
            ax.set_ylabel(AXIS_NAMES[b], fontsize=8, labelpad=1)
            if col:
                ax.set_title(view, fontsize=8)
            else:  # the row's title: which asset, how far off
                ax.set_title(f"{overlay['name']}  CD-J2J {float(overlay['cd_j2j']):.2f}\n{view}", fontsize=9, loc="left")
            ax.grid(alpha=0.25)
        if row == 0:
            axes[row][2].legend(fontsize=7, loc="lower right")
    return _save(fig, path)


def write_plots(task: str, result: dict, overlays: Sequence[dict], out_dir: str | Path, worst_k: int = 4) -> list[Path]:
    """skeleton: ``skeleton_cd_j2j.png`` + ``skeleton_worst_overlays.png``; skin: ``skin_l1.png`` +
    ``skin_precision_recall.png``; all in ``out_dir``."""
    out = Path(out_dir)
    if task == "skeleton":
        return [plot_per_asset(result, "cd_j2j", out / "skeleton_cd_j2j.png"),
                plot_skeleton_overlays(overlays, out / "skeleton_worst_overlays.png", worst_k)]
    return [plot_per_asset(result, "l1", out / "skin_l1.png"),
            plot_per_asset(result, ("precision", "recall"), out / "skin_precision_recall.png")]
