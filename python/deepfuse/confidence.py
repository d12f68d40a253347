"""Per-joint confidence from the network's heatmaps, and how well it predicts the error.

The network decodes each joint as the soft-argmax of ``p = softmax(theta * h)`` over the voxels
of its heatmap ``h`` (:func:`deepfuse.model.soft_argmax_3d`). :func:`heatmap_confidence` is the
probability mass of ``p`` within ``radius`` heatmap voxels of that soft-argmax: 1 when the
distribution is a single peak, near 0 when it is spread out or has several modes far apart
(a flat heatmap of ``D^3`` voxels scores the number of voxel centres within ``radius`` of the
grid's centre over ``D^3``: for radius 1, ``7 / D^3`` on odd grids and ``8 / D^3`` on even ones;
about ``(4/3) pi radius^3 / D^3`` for radii of several voxels).
:func:`heatmap_spread` is the distribution's RMS distance from its mean, in voxels.

:func:`confidence_error_correlation` and :func:`plot_confidence_vs_error` check that the score
means something: on good data a higher confidence goes with a lower error (negative correlation).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ._atomic import check_target
from ._validate import as_float_array, float_value, int_value
from .errors import ArgumentError, DTypeError, ShapeError

__all__ = ["heatmap_confidence", "heatmap_spread", "confidence_error_correlation", "binned_errors",
           "plot_confidence_vs_error", "ConfidenceCalibration", "isotonic_decreasing", "expected_error_stats",
           "plot_expected_error", "collect_confidence", "CALIBRATION_FORMAT"]  # fmt: skip


#: The most equal-width bins :func:`binned_errors` and :func:`plot_confidence_vs_error` take (each
#: bin is an array entry and a loop step; confidences are float32 at best, ~1e-7 apart).
MAX_BINS = 1_000_000


def _positive(x: Any, name: str, what: str) -> float:
    """``x`` as a finite float > 0 (not a bool); else :class:`ArgumentError` ``"<name>: expected <what>"``."""
    v = None if isinstance(x, (bool, np.bool_)) else float_value(x)
    if v is None or not (v > 0 and math.isfinite(v)):
        raise ArgumentError(f"{name}: expected {what}, got {x!r}")
    return v


def check_bins(bins: Any, limit: int | None = None) -> int:
    """``bins`` as an int >= 1 (and <= ``limit``): an integer or an integral float, not a bool or a
    string; else :class:`ArgumentError` naming ``bins``."""
    v = int_value(bins)
    if v is None or v < 1:
        raise ArgumentError(f"bins: expected a positive integer, got {bins!r}")
    if limit is not None and v > limit:
        raise ArgumentError(f"bins: expected a positive integer <= {limit}, got {bins!r}")
    return v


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
    theta = _positive(theta, "theta", "a positive softmax multiplier")
    h = heatmaps.detach()
    h = h if h.dtype == torch.float64 else h.float()
    b, j = h.shape[:2]
    x = theta * h.reshape(b, j, -1)
    p = torch.softmax(x, dim=-1)
    # Cheap: a NaN or an infinity anywhere makes the sum non-finite. CPU only: on an accelerator the
    # test is a host sync on every call of the real-time path, for scores (|theta * h| > 3e38) no
    # trained network produces; there such a joint's confidence is NaN, as for a NaN heatmap.
    if x.device.type == "cpu" and not bool(torch.isfinite(x.sum())):
        # theta * h overflowed (|theta * h| beyond the dtype's range, or theta itself beyond
        # float32) where h is finite: softmax(theta * (h - max h)) in float64 instead, only for
        # those joints (the same distribution; a heatmap with NaN or +inf still gives NaN).
        flat = h.reshape(b, j, -1)
        over = (~torch.isfinite(x) & torch.isfinite(flat)).any(dim=-1, keepdim=True)
        h64 = flat.double()
        stable = torch.softmax(theta * (h64 - h64.amax(dim=-1, keepdim=True)), dim=-1).to(p.dtype)
        p = torch.where(over, stable, p)
    p = p.reshape(h.shape)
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


#: Rounding allowance of the ball test of :func:`heatmap_confidence`, in units of ``eps * (max(D) + radius)``
#: voxels: the soft-argmax of a symmetric heatmap measured up to 6 of them off the centre (D = 127,
#: float32), the squared distances up to 3 ``eps * radius^2``.
_BALL_TOL_ULPS = 64


def _ball_bound(radius: float, size: int, dtype: torch.dtype) -> float:
    """The largest squared distance (voxels^2) :func:`heatmap_confidence` counts as inside a ball
    of ``radius`` voxels on a grid of at most ``size`` voxels a side: ``(radius + tol)^2`` with
    ``tol = _BALL_TOL_ULPS * eps(dtype) * (size + radius)``; ``inf`` where that overflows (a
    ball wider than any grid: every voxel is inside)."""
    tol = _BALL_TOL_ULPS * torch.finfo(dtype).eps * (size + radius)
    try:
        return (radius + tol) ** 2
    except OverflowError:
        return math.inf


def heatmap_confidence(heatmaps: torch.Tensor, theta: float = 3.0, radius: float = 1.0) -> torch.Tensor:
    """Per-joint confidence: the mass of ``softmax(theta * h)`` within ``radius`` voxels of its mean.

    heatmaps : (B, J, D1, D2, D3) float tensor of unnormalised scores (``heatmaps2`` of
        :class:`deepfuse.model.DeepFuse`), any device.
    theta : the softmax multiplier the model decodes with (``config.theta``).
    radius : ball radius in heatmap voxels (> 0); a voxel counts when its centre index lies
        within ``radius`` of the soft-argmax index, the boundary included. The soft-argmax
        carries the rounding of its sums (a few units in the last place of the grid size), so
        the test allows ``64 * eps * (max(D) + radius)`` voxels (``eps`` of the computation
        dtype; 2.4e-4 voxels for a 32^3 float32 heatmap): a voxel exactly on the sphere, as the
        6 neighbours of the centre voxel of a symmetric heatmap on an odd grid are, counts on
        every side and in every dtype, instead of on whichever side the rounding fell.
    Returns (B, J) in [0, 1], float64 for float64 heatmaps and float32 otherwise (also for
    16-bit heatmaps under autocast), on the heatmaps' device, without gradient; NaN for a joint
    whose heatmap holds NaN or +inf (finite scores of any size are fine on the CPU: where
    ``theta * h`` would overflow, the softmax is taken of ``theta * (h - max h)``; on an
    accelerator that test would cost a host sync per call, so there such a joint is NaN too).
    """
    radius = _positive(radius, "radius", "a positive number of voxels")
    with torch.no_grad(), torch.autocast(device_type=_device_type(heatmaps), enabled=False):
        p, mu = _probabilities(heatmaps, theta)
        inside = (_offsets2(p, mu) <= _ball_bound(radius, max(p.shape[2:]), p.dtype)).to(p.dtype)
        return (p * inside).sum(dim=(2, 3, 4)).clamp(0.0, 1.0)


def heatmap_spread(heatmaps: torch.Tensor, theta: float = 3.0) -> torch.Tensor:
    """Per-joint spread: ``sqrt(sum_v p_v |index_v - mu|^2)`` of ``p = softmax(theta * h)``, in voxels.

    heatmaps : (B, J, D1, D2, D3) float tensor. Returns (B, J) >= 0 (0 for a single-voxel peak),
    float32 (float64 for float64 heatmaps), without gradient (NaN for a joint whose heatmap holds
    NaN or +inf). Multiply by the heatmap voxel size for mm.
    """
    with torch.no_grad(), torch.autocast(device_type=_device_type(heatmaps), enabled=False):
        p, mu = _probabilities(heatmaps, theta)
        return (p * _offsets2(p, mu)).sum(dim=(2, 3, 4)).clamp_min(0.0).sqrt()


def _arrays(a: Any, b: Any, names: tuple[str, str] = ("confidence", "errors")) -> tuple[np.ndarray, np.ndarray]:
    """Both as float64 arrays of one shape: :class:`DTypeError` for non-numeric input (strings,
    complex, objects, ragged lists), :class:`ShapeError` for different shapes."""
    x, y = as_float_array(a, names[0]), as_float_array(b, names[1])
    if x.shape != y.shape:
        raise ShapeError(f"{names[0]}, {names[1]}: shapes differ: {x.shape} vs {y.shape}")
    return x, y


def _paired(
    confidence: Any, errors: Any, names: tuple[str, str] = ("confidence", "errors")
) -> tuple[np.ndarray, np.ndarray]:
    c, e = _arrays(confidence, errors, names)
    c, e = c.reshape(-1), e.reshape(-1)
    keep = np.isfinite(c) & np.isfinite(e)
    if keep.sum() < 3:
        raise ArgumentError(f"{names[0]}, {names[1]}: need at least 3 finite pairs, got {int(keep.sum())}")
    return c[keep], e[keep]


def _in_unit_interval(c: np.ndarray, e: np.ndarray, name: str = "confidence") -> None:
    """:class:`ArgumentError` naming (by its index in ``c``) the first confidence of a finite
    (confidence, error) pair outside [0, 1]: the range of the equal-width bins, which would
    otherwise take it into the first or last bin."""
    bad = np.isfinite(c) & np.isfinite(e) & ((c < 0.0) | (c > 1.0))
    if bad.any():
        at = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ArgumentError(
            f"{name}: expected scores in [0, 1] (heatmap_confidence), got {float(c[at])!r} at index {at}"
        )


def confidence_error_correlation(confidence: Any, errors: Any) -> dict[str, float]:
    """How confidence goes with error, over every (frame, joint) pair.

    confidence : (...) scores; errors : (...) per-joint errors in mm, same shape (e.g. both
    (N, J)). Pairs where either is non-finite are dropped. Returns ``{"spearman", "pearson",
    "n", "mean_error_top", "mean_error_bottom"}``: rank and linear correlation coefficients
    (negative when confident joints have lower errors), the number of pairs used, and the mean
    error (mm) of the most and the least confident quarter of the pairs. NaN coefficients when
    either input is constant. For (N, J) inputs with N >= 3 frames also
    ``"spearman_per_joint"`` (the median over joints of each joint's own rank correlation) and
    ``"spearman_within_joint"`` (the rank correlation after each joint's scores are replaced by
    their rank among that joint's frames): a score can rank one joint's frames well while its
    level differs from joint to joint.
    """
    from scipy import stats

    confidence, errors = _arrays(confidence, errors)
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
    ok = both.sum() >= 3 and np.ptp(ranks[both]) > 0 and np.ptp(e[both]) > 0  # NaN, without scipy's warning, if not
    within = float(stats.spearmanr(ranks[both], e[both]).statistic) if ok else float("nan")
    return {"spearman_per_joint": float(np.median(per)) if per else float("nan"), "spearman_within_joint": within}


def binned_errors(confidence: Any, errors: Any, bins: int = 10) -> list[dict[str, float]]:
    """Error statistics per equal-width confidence bin over [0, 1] (the curve of
    :func:`plot_confidence_vs_error`): one dict per non-empty bin with ``lo``, ``hi`` (bin edges),
    ``n`` (pairs), ``mean_mm`` and ``median_mm``. Non-finite pairs are dropped; the last bin
    includes confidence 1. bins : 1 to :data:`MAX_BINS`. Raises :class:`ArgumentError` for a
    finite confidence outside [0, 1]."""
    bins = check_bins(bins, MAX_BINS)
    ca, ea = _arrays(confidence, errors)
    _in_unit_interval(ca, ea)
    c, e = _paired(ca, ea)
    edges = np.linspace(0.0, 1.0, bins + 1)
    which = np.clip(np.digitize(c, edges) - 1, 0, bins - 1)
    out = []
    for b in np.unique(which).tolist():  # the non-empty bins, in order (not a loop over every bin)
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

    confidence, errors : same shape (e.g. (N, J)); non-finite pairs are dropped; finite
        confidences must lie in [0, 1].
    bins : equal-width confidence bins over [0, 1] for the binned curves (1 to :data:`MAX_BINS`);
        each bin's markers sit at the mean confidence of its points (not at the bin's centre),
        so a bin whose points crowd one end is drawn where they are. The legend's scatter marker
        is opaque, whatever the transparency of the points themselves.
    Returns the PNG path. ``path`` (a folder, below a file) and the arguments are checked before
    anything is drawn.
    """
    from .plots import _new_figure, _save

    bins = check_bins(bins, MAX_BINS)
    check_target(path)
    ca, ea = _arrays(confidence, errors)
    _in_unit_interval(ca, ea)
    c, e = _paired(ca, ea)
    stats_ = confidence_error_correlation(c, e)
    fig = _new_figure(figsize, dpi)
    ax = fig.add_subplot()
    from matplotlib.lines import Line2D

    alpha = float(np.clip(300.0 / len(c), 0.03, 0.6))
    ax.scatter(c, e, s=4, color="tab:blue", alpha=alpha, lw=0)
    edges = np.linspace(0.0, 1.0, bins + 1)
    which = np.clip(np.digitize(c, edges) - 1, 0, bins - 1)
    xs, means, medians = [], [], []
    for b in np.unique(which).tolist():
        inside = which == b
        if inside.any():
            xs.append(c[inside].mean())  # where the bin's points are
            means.append(e[inside].mean())
            medians.append(np.median(e[inside]))
    mean_line = ax.plot(xs, means, color="tab:red", marker="o", lw=1.5, label="mean per bin")[0]
    median_line = ax.plot(xs, medians, color="tab:orange", marker="s", lw=1.2, ls="--", label="median per bin")[0]
    # the points may be nearly transparent (thousands of them): an opaque marker stands for them
    points = Line2D([], [], ls="", marker="o", ms=4, color="tab:blue", label=f"joints (n={len(c)})")
    ax.set_xlim(-0.02, 1.02)
    ax.set_ylim(bottom=0)
    ax.set_xlabel("confidence")
    ax.set_ylabel("joint error (mm)")
    head = title or "error vs confidence"
    ax.set_title(f"{head}\nSpearman {stats_['spearman']:.3f}, Pearson {stats_['pearson']:.3f}", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(handles=[points, mean_line, median_line], fontsize=8)
    return _save(fig, path, dpi)


# ------------------------------------------------------------------------------------------------
# Calibration: raw confidence -> expected error, per joint
# ------------------------------------------------------------------------------------------------

#: The ``deepfuse_confidence_calibration`` format tag (see :meth:`ConfidenceCalibration.to_dict`).
CALIBRATION_FORMAT = "deepfuse-confidence-calibration-1"


def isotonic_decreasing(y: Any, w: Any = None) -> np.ndarray:
    """The non-increasing sequence closest to ``y`` in weighted least squares (pool adjacent
    violators). y : (n,) values in order (a scalar counts as (1,)); w : (n,) positive weights
    (default 1) whose sum is finite. Returns (n,) float64; the weighted mean is preserved.
    Raises :class:`ShapeError` for arrays of more than one dimension or unequal lengths and
    :class:`ArgumentError` naming the first non-finite value or non-positive weight."""
    y = as_float_array(y, "y")
    if y.ndim > 1:
        raise ShapeError(f"y: expected a (n,) sequence, got shape {y.shape}")
    y = y.reshape(-1)
    if w is None:
        w = np.ones_like(y)
    else:
        w = as_float_array(w, "w")
        if w.ndim > 1:
            raise ShapeError(f"w: expected a (n,) sequence like y, got shape {w.shape}")
        w = w.reshape(-1)
    if w.shape != y.shape:
        raise ShapeError(f"w: expected shape {y.shape} like y, got {w.shape}")
    for name, a, bad in (("y", y, ~np.isfinite(y)), ("w", w, ~(np.isfinite(w) & (w > 0)))):
        if bad.any():
            i = int(np.argmax(bad))
            want = "finite values" if name == "y" else "positive finite weights"
            raise ArgumentError(f"isotonic_decreasing: {name}: expected {want}, got {float(a[i])!r} at index {i}")
    with np.errstate(over="ignore"):
        total = w.sum()
    if w.size and not np.isfinite(total):
        raise ArgumentError("isotonic_decreasing: w: the weights sum to more than float64 holds")
    # Blocks as (mean, weight, count); merge while a block's mean exceeds the one before it.
    means: list[float] = []
    weights: list[float] = []
    counts: list[int] = []
    for yi, wi in zip(y.tolist(), w.tolist()):
        means.append(yi)
        weights.append(wi)
        counts.append(1)
        while len(means) > 1 and means[-1] > means[-2]:
            m2, w2, c2 = means.pop(), weights.pop(), counts.pop()
            m1, w1 = means[-1], weights[-1]
            m = (m1 * w1 + m2 * w2) / (w1 + w2)
            if not math.isfinite(m):  # m * w overflowed: the same mean as a convex combination
                m = m1 * (w1 / (w1 + w2)) + m2 * (w2 / (w1 + w2))
            means[-1] = m
            weights[-1] = w1 + w2
            counts[-1] += c2
    return np.repeat(np.asarray(means), counts) if means else np.zeros(0)


@dataclass(frozen=True)
class ConfidenceCalibration:
    """Per joint, the expected stage-2 error (mm) as a non-increasing function of the raw
    :func:`heatmap_confidence`, fitted on held-out frames (training fits it on its validation
    split and stores it with the weights, :mod:`deepfuse.weights`).

    The raw score ranks one joint's frames well but its level differs from joint to joint (a
    wrist is rarely as confident as the hips at the same error); the expected error puts every
    joint on one scale, in mm, so that scores of different joints compare.

    knots : J tuples of confidence values (increasing) at which ``errors`` are given.
    errors : J tuples of expected errors (mm, non-increasing), same lengths as ``knots``.
    pairs : (frame, joint) pairs it was fitted on. source : where (free text, e.g. the split).
    Between knots the expected error is interpolated linearly; beyond them it is held constant.
    """

    knots: tuple[tuple[float, ...], ...]
    errors: tuple[tuple[float, ...], ...]
    pairs: int = 0
    source: str = ""

    def __post_init__(self) -> None:
        put = object.__setattr__
        k = _number_rows(self.knots, "knots")
        e = _number_rows(self.errors, "errors")
        pairs = int_value(self.pairs)
        if pairs is None or pairs < 0:
            raise ArgumentError(f"calibration: pairs: expected a count >= 0, got {self.pairs!r}")
        if not k or len(k) != len(e):
            raise ArgumentError(f"calibration: expected one knot row and one error row per joint, "
                                f"got {len(k)} and {len(e)}")  # fmt: skip
        for j, (kr, er) in enumerate(zip(k, e)):
            if not kr or len(kr) != len(er):
                raise ArgumentError(f"calibration: joint {j}: {len(kr)} knots but {len(er)} errors")
            if not (np.all(np.isfinite(kr)) and np.all(np.isfinite(er))):
                raise ArgumentError(f"calibration: joint {j}: non-finite knots or errors")
            if np.any(np.diff(kr) <= 0) or np.any(np.diff(er) > 1e-9) or min(er) < 0:
                raise ArgumentError(f"calibration: joint {j}: knots must increase and errors (>= 0 mm) "
                                    "must not increase")  # fmt: skip
        put(self, "knots", k)
        put(self, "errors", e)
        put(self, "pairs", pairs)
        put(self, "source", str(self.source))

    @property
    def num_joints(self) -> int:
        """J, the number of joints the calibration covers (one knot row per joint)."""
        return len(self.knots)

    @classmethod
    def fit(cls, confidence: Any, errors: Any, bins: int = 10, source: str = "") -> ConfidenceCalibration:
        """Fit on (N, J) raw confidences and (N, J) errors (mm) of the same (frame, joint) pairs.

        Per joint the pairs are sorted by confidence and cut into ``bins`` groups of equal size
        (fewer when a joint has fewer than ``2 * bins`` pairs); each group gives a knot (its mean
        confidence) and its mean error; the errors are then made non-increasing
        (:func:`isotonic_decreasing`, weighted by group size). Non-finite pairs are dropped; a
        joint needs at least 2 finite pairs. Raises :class:`DTypeError` for non-numeric input,
        :class:`ShapeError` for other shapes or no joints, :class:`ArgumentError` for a negative
        finite error (errors are distances) or a joint with too few pairs.
        """
        c = as_float_array(confidence, "confidence")
        e = as_float_array(errors, "errors")
        if c.ndim != 2 or c.shape != e.shape:
            raise ShapeError(
                f"confidence, errors: expected two (N, J) arrays of one shape, got {c.shape} and {e.shape}"
            )
        if c.shape[1] == 0:
            raise ShapeError(f"confidence, errors: expected (N, J) arrays with J >= 1 joints, got shape {c.shape}")
        bins = check_bins(bins)
        neg = np.isfinite(c) & np.isfinite(e) & (e < 0)  # non-finite pairs are dropped below
        if neg.any():
            at = tuple(int(i) for i in np.argwhere(neg)[0])
            raise ArgumentError(f"errors: expected distances >= 0 mm, got {float(e[at])!r} at (frame, joint) {at}")
        knots, errs, total = [], [], 0
        for j in range(c.shape[1]):
            keep = np.isfinite(c[:, j]) & np.isfinite(e[:, j])
            cj, ej = c[keep, j], e[keep, j]
            if cj.size < 2:
                raise ArgumentError(f"calibration: joint {j} has {cj.size} finite (confidence, error) pairs, need 2")
            total += cj.size
            order = np.argsort(cj, kind="stable")
            groups = np.array_split(order, max(1, min(bins, cj.size // 2)))
            with np.errstate(over="ignore"):  # an overflow is refused just below
                kx = np.array([cj[g].mean() for g in groups])
                ky = np.array([ej[g].mean() for g in groups])
            if not (np.all(np.isfinite(kx)) and np.all(np.isfinite(ky))):
                raise ArgumentError(f"calibration: joint {j}: the mean confidence or error of a group overflows "
                                    "float64 (values near 1e308)")  # fmt: skip
            kw = np.array([float(g.size) for g in groups])
            # Equal confidences in neighbouring groups: one knot (weighted mean of their errors).
            ux, inv = np.unique(kx, return_inverse=True)
            uw = np.bincount(inv, weights=kw)
            uy = np.bincount(inv, weights=ky * kw) / uw
            knots.append(tuple(ux.tolist()))
            errs.append(tuple(np.maximum(isotonic_decreasing(uy, uw), 0.0).tolist()))
        return cls(tuple(knots), tuple(errs), pairs=total, source=source)

    def expected_error(self, confidence: Any) -> np.ndarray:
        """(..., J) raw confidences -> (..., J) expected errors in mm (float64; NaN where the
        confidence is not finite)."""
        c = as_float_array(confidence, "confidence")
        if c.ndim < 1 or c.shape[-1] != self.num_joints:
            raise ShapeError(f"confidence: expected shape (..., {self.num_joints}), got {c.shape}")
        out = np.empty_like(c)
        for j in range(self.num_joints):
            out[..., j] = np.interp(c[..., j], self.knots[j], self.errors[j])
        out[~np.isfinite(c)] = np.nan
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict: ``format`` (the calibration format version), ``knots`` and ``errors``
        (J lists of floats, errors in mm), ``pairs`` and ``source``; :meth:`from_dict` reads it
        back to an equal calibration."""
        return {"format": CALIBRATION_FORMAT, "knots": [list(k) for k in self.knots],
                "errors": [list(e) for e in self.errors], "pairs": self.pairs, "source": self.source}  # fmt: skip

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ConfidenceCalibration:
        """The calibration of a :meth:`to_dict` dict; :class:`ArgumentError` naming the missing or
        malformed field otherwise."""
        if not isinstance(d, Mapping) or d.get("format") != CALIBRATION_FORMAT:
            raise ArgumentError(f"calibration: expected a dict with format {CALIBRATION_FORMAT!r}")
        missing = [k for k in ("knots", "errors") if k not in d]
        if missing:
            raise ArgumentError(f"calibration: no {' and no '.join(map(repr, missing))} entry")
        return cls(d["knots"], d["errors"], d.get("pairs", 0), str(d.get("source", "")))


def _number_rows(x: Any, name: str) -> tuple[tuple[float, ...], ...]:
    """A sequence of sequences of real numbers (J rows) as a tuple of float tuples; else
    :class:`ArgumentError` naming ``name`` (strings are not rows of numbers)."""
    if isinstance(x, (str, bytes)) or x is None:
        raise ArgumentError(f"calibration: {name}: expected one sequence of numbers per joint, got {x!r}")
    try:
        rows = list(x)
    except TypeError:
        raise ArgumentError(f"calibration: {name}: expected one sequence of numbers per joint, got {x!r}") from None
    out = []
    for j, row in enumerate(rows):
        vals = _number_row(row)
        if vals is None:
            raise ArgumentError(f"calibration: {name}: joint {j}: expected a sequence of numbers, got {row!r}")
        out.append(vals)
    return tuple(out)


def _number_row(row: Any) -> tuple[float, ...] | None:
    """``row`` as a tuple of floats if it is a (non-string) iterable of real numbers, else None."""
    if isinstance(row, (str, bytes)):
        return None
    try:
        vals = [float_value(v) for v in row]
    except TypeError:
        return None
    nums: list[float] = []
    for v in vals:
        if v is None:
            return None
        nums.append(v)
    return tuple(nums)


def expected_error_stats(expected: Any, errors: Any, bins: int = 8) -> dict[str, Any]:
    """How well expected errors (mm, e.g. :meth:`ConfidenceCalibration.expected_error`) predict
    the errors (mm) over every (frame, joint) pair: ``spearman`` and ``pearson`` (positive when
    larger expected errors go with larger errors), ``n``, ``mean_abs_diff_mm`` (mean of
    ``|expected - error|``), and ``bins``: per equal-count bin of expected error its ``n``,
    ``expected_mm`` and ``actual_mm`` (means; a calibrated score has the two close).

    For (N, J) inputs also the two references that say where the ranking comes from:
    ``spearman_joint_level`` (the rank correlation reached by each joint's own mean error on these
    very frames, an oracle that knows only which joint it is) and ``spearman_per_joint`` (the
    median over joints of each joint's own rank correlation: the ranking of one joint's frames).
    """
    from scipy import stats

    bins = check_bins(bins)
    xa, ya = _arrays(expected, errors, ("expected", "errors"))
    x, y = _paired(xa, ya, ("expected", "errors"))
    const = np.ptp(x) == 0 or np.ptp(y) == 0
    order = np.argsort(x, kind="stable")
    rows = [{"n": int(g.size), "expected_mm": float(x[g].mean()), "actual_mm": float(y[g].mean())}
            for g in np.array_split(order, max(1, min(bins, len(x))))]  # fmt: skip
    out = {
        "spearman": float("nan") if const else float(stats.spearmanr(x, y).statistic),
        "pearson": float("nan") if const else float(stats.pearsonr(x, y).statistic),
        "n": int(len(x)),
        "mean_abs_diff_mm": float(np.abs(x - y).mean()),
        "bins": rows,
    }
    if xa.ndim == 2 and xa.shape == ya.shape and xa.shape[0] >= 3:
        ok = np.isfinite(xa) & np.isfinite(ya)
        level = np.where(ok, ya, 0.0).sum(axis=0) / np.maximum(ok.sum(axis=0), 1)
        lv = np.broadcast_to(level, ya.shape)[ok]
        out["spearman_joint_level"] = float("nan") if np.ptp(lv) == 0 else float(stats.spearmanr(lv, ya[ok]).statistic)
        per = [float(stats.spearmanr(xa[ok[:, j], j], ya[ok[:, j], j]).statistic) for j in range(xa.shape[1])
               if ok[:, j].sum() >= 3 and np.ptp(xa[ok[:, j], j]) > 0 and np.ptp(ya[ok[:, j], j]) > 0]  # fmt: skip
        out["spearman_per_joint"] = float(np.median(per)) if per else float("nan")
    return out


def plot_expected_error(
    expected: Any, errors: Any, path: str | os.PathLike, *, bins: int = 8, title: str | None = None,
    dpi: float = 100,
) -> Path:  # fmt: skip
    """Reliability plot: the mean actual error against the mean expected error per equal-count
    bin of expected error (a calibrated score lies on the diagonal), over a faint scatter of all
    (frame, joint) pairs (an opaque marker stands for them in the legend); written to a PNG
    atomically. Returns the path. ``path`` (a folder, below
    a file) and ``bins`` are checked before anything is drawn."""
    from .plots import _new_figure, _save

    bins = check_bins(bins)
    check_target(path)
    x, y = _paired(expected, errors, ("expected", "errors"))
    st = expected_error_stats(x, y, bins=bins)
    fig = _new_figure((6.0, 4.5), dpi)
    ax = fig.add_subplot()
    from matplotlib.lines import Line2D

    ax.scatter(x, y, s=4, color="tab:blue", alpha=float(np.clip(300.0 / len(x), 0.03, 0.6)), lw=0)
    bx = [b["expected_mm"] for b in st["bins"]]
    by = [b["actual_mm"] for b in st["bins"]]
    per_bin = ax.plot(bx, by, color="tab:red", marker="o", lw=1.5, label="mean error per bin")[0]
    top = float(max(max(bx), max(by))) * 1.1
    top = top if top > 0 else 1.0  # every error 0 mm: still a visible (non-singular) range
    diagonal = ax.plot([0, top], [0, top], color="0.4", lw=1.0, ls=":", label="calibrated")[0]
    # an opaque legend marker for the (possibly nearly transparent) points
    points = Line2D([], [], ls="", marker="o", ms=4, color="tab:blue", label=f"joints (n={len(x)})")
    ax.set_xlim(0, top)
    ax.set_ylim(bottom=0)
    ax.set_xlabel("expected error (mm)")
    ax.set_ylabel("joint error (mm)")
    head = title or "error vs expected error"
    ax.set_title(f"{head}\nSpearman {st['spearman']:.3f}, mean |expected - actual| {st['mean_abs_diff_mm']:.1f} mm",
                 fontsize=10)  # fmt: skip
    ax.grid(alpha=0.3)
    ax.legend(handles=[points, per_bin, diagonal], fontsize=8)
    return _save(fig, path, dpi)


@torch.no_grad()
def collect_confidence(
    model: Any, loader: Any, spec: Any, device: Any, *, amp_dtype: Any = None, max_batches: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Raw confidences and stage-2 errors over a loader of samples with ground truth.

    model : a :class:`~deepfuse.model.DeepFuse` (or DDP wrapper); loader : batches that
    :func:`deepfuse.inference.model_input` accepts (lists of samples or collated batches);
    spec : the :class:`~deepfuse.sample.InputSpec`. Returns ``(confidence, errors)``, both (N, J)
    float64 (errors in mm). The model is put back in the mode it was in.
    """
    from .inference import autocast, model_input
    from .model import unwrap

    if max_batches is not None and ((limit := int_value(max_batches)) is None or limit < 0):
        raise ArgumentError(f"max_batches: expected None or an integer >= 0, got {max_batches!r}")
    core = unwrap(model)
    was = core.training
    core.eval()
    conf, err = [], []
    try:
        for b, batch in enumerate(loader):
            if max_batches is not None and b >= max_batches:
                break
            inp = model_input(batch, spec, core.config, device)
            if inp.target is None:
                raise ArgumentError("collect_confidence: the samples carry no ground-truth joints")
            with autocast(inp.mcv.device, amp_dtype):
                out = core(inp.mcv, inp.bone_dirs)
            conf.append(heatmap_confidence(out["heatmaps2"], theta=core.config.theta).double().cpu().numpy())
            err.append((out["j2"].double() - inp.target.double()).norm(dim=-1).cpu().numpy())
    finally:
        core.train(was)
    j = core.config.num_joints
    if not conf:
        return np.zeros((0, j)), np.zeros((0, j))
    return np.concatenate(conf), np.concatenate(err)
