"""Per-joint confidence from the network's heatmaps, and how well it predicts the error.

The network decodes each joint as the soft-argmax of ``p = softmax(theta * h)`` over the voxels
of its heatmap ``h`` (:func:`deepfuse.model.soft_argmax_3d`). :func:`heatmap_confidence` is the
probability mass of ``p`` within ``radius`` heatmap voxels of that soft-argmax: 1 when the
distribution is a single peak, near 0 when it is spread out or has several modes far apart
(a flat heatmap of ``D^3`` voxels scores about ``(4/3) pi radius^3 / D^3``).
:func:`heatmap_spread` is the distribution's RMS distance from its mean, in voxels.

:func:`confidence_error_correlation` and :func:`plot_confidence_vs_error` check that the score
means something: on good data a higher confidence goes with a lower error (negative correlation).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .errors import ArgumentError, DTypeError, ShapeError

__all__ = ["heatmap_confidence", "heatmap_spread", "confidence_error_correlation", "binned_errors",
           "plot_confidence_vs_error"]  # fmt: skip


def _device_type(heatmaps: Any) -> str:
    if not isinstance(heatmaps, torch.Tensor):
        raise DTypeError(f"heatmaps: expected a torch.Tensor, got {type(heatmaps).__name__}")
    return heatmaps.device.type


def _probabilities(heatmaps: torch.Tensor, theta: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``(p, mu)``: softmax(theta * h) (B, J, D1, D2, D3) and its mean index (B, J, 3), fp32/fp64."""
    if heatmaps.dim() != 5 or 0 in heatmaps.shape:
        raise ShapeError(f"heatmaps: expected a non-empty shape (B, J, D, D, D), got {tuple(heatmaps.shape)}")
    if not heatmaps.is_floating_point():
        raise DTypeError(f"heatmaps: expected a floating-point tensor, got {heatmaps.dtype}")
    if not (float(theta) > 0 and np.isfinite(float(theta))):
        raise ArgumentError(f"theta: expected a positive softmax multiplier, got {theta!r}")
    h = heatmaps.detach()
    h = h if h.dtype == torch.float64 else h.float()
    b, j = h.shape[:2]
    p = torch.softmax(float(theta) * h.reshape(b, j, -1), dim=-1).reshape(h.shape)
    mu = []
    for axis in (2, 3, 4):
        marginal = p.sum(dim=tuple(a for a in (2, 3, 4) if a != axis))
        idx = torch.arange(p.shape[axis], device=p.device, dtype=p.dtype)
        mu.append((marginal * idx).sum(dim=-1))  # elementwise, so autocast cannot lower it
    return p, torch.stack(mu, dim=-1)


def _offsets2(p: torch.Tensor, mu: torch.Tensor) -> torch.Tensor:
    """(B, J, D1, D2, D3) squared distance (voxels^2) of each voxel index from ``mu`` (B, J, 3)."""
    d1, d2, d3 = p.shape[2:]
    ax = [torch.arange(n, device=p.device, dtype=p.dtype) for n in (d1, d2, d3)]
    o = [(a[None, None, :] - mu[..., i, None]) ** 2 for i, a in enumerate(ax)]  # (B, J, n) each
    return o[0][..., :, None, None] + o[1][..., None, :, None] + o[2][..., None, None, :]


def heatmap_confidence(heatmaps: torch.Tensor, theta: float = 3.0, radius: float = 1.0) -> torch.Tensor:
    """Per-joint confidence: the mass of ``softmax(theta * h)`` within ``radius`` voxels of its mean.

    heatmaps : (B, J, D1, D2, D3) float tensor of unnormalised scores (``heatmaps2`` of
        :class:`deepfuse.model.DeepFuse`), any device.
    theta : the softmax multiplier the model decodes with (``config.theta``).
    radius : ball radius in heatmap voxels (> 0); a voxel counts when its centre index lies
        within ``radius`` of the soft-argmax index.
    Returns (B, J) in [0, 1], float64 for float64 heatmaps and float32 otherwise (also for
    16-bit heatmaps under autocast), on the heatmaps' device, without gradient.
    """
    if not (float(radius) > 0 and np.isfinite(float(radius))):
        raise ArgumentError(f"radius: expected a positive number of voxels, got {radius!r}")
    with torch.no_grad(), torch.autocast(device_type=_device_type(heatmaps), enabled=False):
        p, mu = _probabilities(heatmaps, theta)
        inside = (_offsets2(p, mu) <= float(radius) ** 2).to(p.dtype)
        return (p * inside).sum(dim=(2, 3, 4)).clamp(0.0, 1.0)


def heatmap_spread(heatmaps: torch.Tensor, theta: float = 3.0) -> torch.Tensor:
    """Per-joint spread: ``sqrt(sum_v p_v |index_v - mu|^2)`` of ``p = softmax(theta * h)``, in voxels.

    heatmaps : (B, J, D1, D2, D3) float tensor. Returns (B, J) >= 0 (0 for a single-voxel peak),
    float32 (float64 for float64 heatmaps), without gradient. Multiply by the heatmap voxel size
    for mm.
    """
    with torch.no_grad(), torch.autocast(device_type=_device_type(heatmaps), enabled=False):
        p, mu = _probabilities(heatmaps, theta)
        return (p * _offsets2(p, mu)).sum(dim=(2, 3, 4)).clamp_min(0.0).sqrt()


def _paired(confidence: Any, errors: Any) -> tuple[np.ndarray, np.ndarray]:
    c = np.asarray(confidence, dtype=np.float64)
    e = np.asarray(errors, dtype=np.float64)
    if c.shape != e.shape:
        raise ShapeError(f"confidence, errors: shapes differ: {c.shape} vs {e.shape}")
    c, e = c.reshape(-1), e.reshape(-1)
    keep = np.isfinite(c) & np.isfinite(e)
    if keep.sum() < 3:
        raise ArgumentError(f"confidence, errors: need at least 3 finite pairs, got {int(keep.sum())}")
    return c[keep], e[keep]


def confidence_error_correlation(confidence: Any, errors: Any) -> dict[str, float]:
    """How confidence goes with error, over every (frame, joint) pair.

    confidence : (...) scores; errors : (...) per-joint errors in mm, same shape (e.g. both
    (N, J)). Pairs where either is non-finite are dropped. Returns ``{"spearman", "pearson",
    "n", "mean_error_top", "mean_error_bottom"}``: rank and linear correlation coefficients
    (negative when confident joints have lower errors), the number of pairs used, and the mean
    error (mm) of the most and the least confident quarter of the pairs. NaN coefficients when
    either input is constant. For (N, J) inputs also ``"spearman_per_joint"`` (the median over
    joints of each joint's own rank correlation) and ``"spearman_within_joint"`` (the rank
    correlation after each joint's scores are replaced by their rank among that joint's frames):
    a score can rank one joint's frames well while its level differs from joint to joint.
    """
    from scipy import stats

    out = _within_joint(confidence, errors)
    c, e = _paired(confidence, errors)
    const = np.ptp(c) == 0 or np.ptp(e) == 0
    rho = float("nan") if const else float(stats.spearmanr(c, e).statistic)
    r = float("nan") if const else float(stats.pearsonr(c, e).statistic)
    order = np.argsort(c, kind="stable")
    q = max(1, len(c) // 4)
    return {
        "spearman": rho,
        "pearson": r,
        "n": int(len(c)),
        "mean_error_top": float(e[order[-q:]].mean()),
        "mean_error_bottom": float(e[order[:q]].mean()),
        **out,
    }


def _within_joint(confidence: Any, errors: Any) -> dict[str, float]:
    """The per-joint statistics of :func:`confidence_error_correlation` for (N, J) inputs."""
    from scipy import stats

    c = np.asarray(confidence, dtype=np.float64)
    e = np.asarray(errors, dtype=np.float64)
    if c.ndim != 2 or c.shape != e.shape or c.shape[0] < 3:
        return {}
    per, ranks = [], np.full(c.shape, np.nan)
    for j in range(c.shape[1]):
        keep = np.isfinite(c[:, j]) & np.isfinite(e[:, j])
        if keep.sum() < 3:
            continue
        ranks[keep, j] = stats.rankdata(c[keep, j]) / keep.sum()
        if np.ptp(c[keep, j]) > 0 and np.ptp(e[keep, j]) > 0:
            per.append(float(stats.spearmanr(c[keep, j], e[keep, j]).statistic))
    both = np.isfinite(ranks) & np.isfinite(e)
    within = float(stats.spearmanr(ranks[both], e[both]).statistic) if both.sum() >= 3 else float("nan")
    return {"spearman_per_joint": float(np.median(per)) if per else float("nan"), "spearman_within_joint": within}


def binned_errors(confidence: Any, errors: Any, bins: int = 10) -> list[dict[str, float]]:
    """Error statistics per equal-width confidence bin over [0, 1] (the curve of
    :func:`plot_confidence_vs_error`): one dict per non-empty bin with ``lo``, ``hi`` (bin edges),
    ``n`` (pairs), ``mean_mm`` and ``median_mm``. Non-finite pairs are dropped; the last bin
    includes confidence 1."""
    if isinstance(bins, bool) or int(bins) < 1:
        raise ArgumentError(f"bins: expected a positive integer, got {bins!r}")
    c, e = _paired(confidence, errors)
    edges = np.linspace(0.0, 1.0, int(bins) + 1)
    which = np.clip(np.digitize(c, edges) - 1, 0, int(bins) - 1)
    out = []
    for b in range(int(bins)):
        sel = e[which == b]
        if sel.size:
            out.append({"lo": float(edges[b]), "hi": float(edges[b + 1]), "n": int(sel.size),
                        "mean_mm": float(sel.mean()), "median_mm": float(np.median(sel))})  # fmt: skip
    return out


def plot_confidence_vs_error(
    confidence: Any,
    errors: Any,
    path: str | os.PathLike,
    *,
    bins: int = 10,
    title: str | None = None,
    figsize: tuple[float, float] = (6.0, 4.5),
    dpi: float = 100,
) -> Path:
    """Scatter of per-joint error (mm) against confidence, with the mean and median error per
    confidence bin and the correlations in the title; written to a PNG atomically.

    confidence, errors : same shape (e.g. (N, J)); non-finite pairs are dropped.
    bins : equal-width confidence bins over [0, 1] for the binned curves. Returns the PNG path.
    """
    from .plots import _new_figure, _save

    if int(bins) < 1:
        raise ArgumentError(f"bins: expected a positive integer, got {bins!r}")
    c, e = _paired(confidence, errors)
    stats_ = confidence_error_correlation(c, e)
    fig = _new_figure(figsize, dpi)
    ax = fig.add_subplot()
    alpha = float(np.clip(300.0 / len(c), 0.03, 0.6))
    ax.scatter(c, e, s=4, color="tab:blue", alpha=alpha, lw=0, label=f"joints (n={len(c)})")
    edges = np.linspace(0.0, 1.0, int(bins) + 1)
    which = np.clip(np.digitize(c, edges) - 1, 0, int(bins) - 1)
    mids, means, medians = [], [], []
    for b in range(int(bins)):
        sel = e[which == b]
        if sel.size:
            mids.append(0.5 * (edges[b] + edges[b + 1]))
            means.append(sel.mean())
            medians.append(np.median(sel))
    ax.plot(mids, means, color="tab:red", marker="o", lw=1.5, label="mean per bin")
    ax.plot(mids, medians, color="tab:orange", marker="s", lw=1.2, ls="--", label="median per bin")
    ax.set_xlim(-0.02, 1.02)
    ax.set_ylim(bottom=0)
    ax.set_xlabel("confidence")
    ax.set_ylabel("joint error (mm)")
    head = title or "error vs confidence"
    ax.set_title(f"{head}\nSpearman {stats_['spearman']:.3f}, Pearson {stats_['pearson']:.3f}", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path, dpi)
