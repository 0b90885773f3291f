"""Loss terms of the motion optimiser: 2-D tracks, optical flow, and the paper's temporal priors.

Quaternions are xyzw. For the temporal priors the rotation angle between unit quaternions a and b is measured by
the chordal form 4 (1 - <a, b>^2) = 4 sin^2(theta / 2), which equals theta^2 to second order and, unlike arccos,
has a gradient everywhere.
"""
from __future__ import annotations

import torch

from services.animation.silhouette import sample_at


def charbonnier(residual: torch.Tensor, eps: float) -> torch.Tensor:
    """residual (..., 2) -> (...,) sqrt(|r|^2 + eps^2) - eps: quadratic below eps pixels, linear above."""
    return (residual.pow(2).sum(-1) + eps * eps).sqrt() - eps


def cauchy(residual: torch.Tensor, scale: float) -> torch.Tensor:
    """residual (..., 2) -> (...,) scale * log(1 + |r|^2 / scale^2): quadratic below ``scale`` pixels, and a pull
    (gradient) that falls off as 2 scale / |r| above it, so a residual far out moves the fit little."""
    return scale * torch.log1p(residual.pow(2).sum(-1) / (scale * scale))


def track_term(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, weight: torch.Tensor | None = None,
               eps: float = 1.0, *, robust: float | None = None, per_frame: bool = False,
               metric: torch.Tensor | None = None) -> torch.Tensor:
    """pred, target (T, N, 2) pixels; valid (T, N) bool; weight (N,) or None -> () weighted mean Charbonnier
    distance over the valid entries (with ``robust``, the :func:`cauchy` penalty at that scale instead);
    ``per_frame``: (T,) each frame's share times T, whose mean is that value; ``metric`` (T, N, 2, 2) or None:
    each residual r is measured as metric @ r."""
    w = valid.to(pred.dtype) if weight is None else valid.to(pred.dtype) * weight
    r = pred - target
    if metric is not None:
        r = torch.einsum("tnij,tnj->tni", metric, r)
    cost = (charbonnier(r, eps) if robust is None else cauchy(r, robust)) * w
    if per_frame:
        return cost.sum(dim=1) * (pred.shape[0] / w.sum().clamp_min(1e-6))
    return cost.sum() / w.sum().clamp_min(1e-6)


def flow_term(pred: torch.Tensor, flow: torch.Tensor, visible: torch.Tensor, eps: float = 1.0) -> torch.Tensor:
    """Projected displacement versus measured optical flow.

    pred (T, N, 2) pixels at the flow's resolution; flow (T-1, 2, H, W) forward flow (frame t to t+1);
    visible (T-1, N) bool, points seen in frame t. Returns () mean Charbonnier residual in pixels.
    """
    p = pred[:-1]
    measured = sample_at(flow, p).transpose(1, 2)  # (T-1, N, 2)
    return track_term(pred[1:] - p, measured, visible, eps=eps)


def chromaticity(rgb: torch.Tensor, dark: float = 0.1) -> torch.Tensor:
    """rgb (T, 3, H, W) in [0, 1] -> (T, 3, H, W) rgb / (r + g + b + 3 dark): the colour without most of its
    shading (the brightness a turn towards or away from a light changes); ``dark`` damps near-black pixels, whose
    ratios are noise, towards 0."""
    return rgb / (rgb.sum(dim=1, keepdim=True) + 3.0 * dark)


def colour_term(pred: torch.Tensor, reference: torch.Tensor, shown: torch.Tensor, eps: float = 0.01, *,
                per_frame: bool = False) -> torch.Tensor:
    """pred (T, N, 3) the video's chromaticity where the samples project; reference (N, 3) the samples' own;
    shown (T, N) bool, samples the estimate shows inside the video's mask -> () mean Charbonnier difference
    (``per_frame``: (T,), as :func:`track_term`)."""
    return track_term(pred, reference.expand_as(pred), shown, eps=eps, per_frame=per_frame)


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of xyzw quaternions (..., 4) x (..., 4) -> (..., 4)."""
    ax, ay, az, aw = a.unbind(-1)
    bx, by, bz, bw = b.unbind(-1)
    return torch.stack([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ], dim=-1)


def quat_conj(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) xyzw -> conjugate (the inverse of a unit quaternion)."""
    return torch.cat([-q[..., :3], q[..., 3:]], dim=-1)


def rotation_smoothness(q: torch.Tensor) -> torch.Tensor:
    """q (T, ..., 4) unit -> () mean squared angle between consecutive frames."""
    d = (q[1:] * q[:-1]).sum(-1)
    return (4.0 * (1.0 - d * d)).mean()


def rotation_acceleration(q: torch.Tensor) -> torch.Tensor:
    """q (T, ..., 4) unit -> () mean |w_{t+1} - w_t|^2 with w_t the vector part of q_t^-1 q_{t+1}
    (half the rotation angle times the axis), sign-corrected to w >= 0; 0 for fewer than 3 frames (a two-frame
    clip fits one frame, whose acceleration an empty mean would make NaN)."""
    if q.shape[0] < 3:
        return q.new_zeros(())
    rel = quat_mul(quat_conj(q[:-1]), q[1:])
    rel = rel * torch.where(rel[..., 3:] < 0, -1.0, 1.0)
    w = rel[..., :3]
    return (w[1:] - w[:-1]).pow(2).sum(-1).mean()


def coherence(q: torch.Tensor, parents: list[int]) -> torch.Tensor:
    """q (T, J, 4) local -> () sum over non-root joints of mean_t |r_{t+1} - r_t|^2, r = q_parent^-1 q_child."""
    if q.shape[1] < 2:
        return q.new_zeros(())
    p = torch.as_tensor(parents[1:], dtype=torch.long)
    r = quat_mul(quat_conj(q[:, p]), q[:, 1:])
    r = r * torch.where(r[..., 3:] < 0, -1.0, 1.0)
    return (r[1:] - r[:-1]).pow(2).sum(-1).mean(0).sum()


def translation_smoothness(x: torch.Tensor) -> torch.Tensor:
    """x (T, 3) -> () mean |x_{t+1} - x_t|^2."""
    return (x[1:] - x[:-1]).pow(2).sum(-1).mean()


def translation_acceleration(x: torch.Tensor) -> torch.Tensor:
    """x (T, 3) -> () mean |x_{t+1} - 2 x_t + x_{t-1}|^2; 0 for fewer than 3 frames."""
    if x.shape[0] < 3:
        return x.new_zeros(())
    return (x[2:] - 2.0 * x[1:-1] + x[:-2]).pow(2).sum(-1).mean()


def offset_along(x: torch.Tensor, axis: torch.Tensor) -> torch.Tensor:
    """x (T, 3) translations, axis (3,) unit -> () mean |x . axis|: how far, on average, they move along it."""
    return (x @ axis).abs().mean()


def depth_term(pred: torch.Tensor, measured: torch.Tensor, valid: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Agreement of the fitted disparity of surface points with a monocular depth model's, which is known only up
    to a scale and shift that change from frame to frame.

    pred, measured (T, N) disparities (1 / depth) of points; valid (T, N) bool. Returns () the mean over frames
    with at least 3 valid points of 1 - the Pearson correlation of pred and measured over the valid points: 0 when
    they agree up to any positive scale and any shift, 2 when the depth order is mirrored.
    """
    w = valid.to(pred.dtype)
    n = w.sum(-1, keepdim=True).clamp_min(eps)
    dp = pred - (w * pred).sum(-1, keepdim=True) / n
    dm = measured - (w * measured).sum(-1, keepdim=True) / n
    cov = (w * dp * dm).sum(-1)
    var = (w * dp * dp).sum(-1) * (w * dm * dm).sum(-1)
    corr = cov / (var + eps * eps).sqrt()
    used = valid.sum(-1) >= 3
    return (1.0 - corr)[used].sum() / used.sum().clamp_min(1)
