"""Report plots: per-joint errors, errors along a sequence, 3D skeleton overlays, MCV slices
beside mattes, training curves.

Every function renders with matplotlib's Agg canvas on a private :class:`~matplotlib.figure.Figure`
(no pyplot, so the caller's backend and open figures are untouched, and it works headless and in
threads), writes a PNG atomically (temp file + rename) and returns its :class:`~pathlib.Path`.
The image is exactly ``figsize * dpi`` pixels. Errors are in mm, positions in world mm (+z up).

Bad input raises a :class:`~deepfuse.errors.DeepfuseError` naming the argument before any file
is written: :class:`~deepfuse.errors.ArgumentError` for a ``path`` that is a folder, a size or
``dpi`` that is not positive or gives an image side outside 1..65535 pixels, nothing to draw, a
``parents`` entry that is no joint; :class:`~deepfuse.errors.ShapeError` for wrong or empty
shapes; :class:`~deepfuse.errors.NonFiniteError` for a NaN or infinite coordinate of a drawn
skeleton.
"""

from __future__ import annotations

import io
import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, TypeGuard

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from . import skeleton
from ._atomic import atomic_write_bytes, check_target
from ._validate import existing_file
from .errors import ArgumentError, DTypeError, FormatError, NonFiniteError, ShapeError
from .metrics import Results, mpjpe

__all__ = [
    "plot_per_joint_errors",
    "plot_sequence_errors",
    "plot_skeletons",
    "plot_mcv_slices",
    "plot_training_curves",
    "load_jsonl",
]

_GT_COLOR = "black"
_METHOD_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown",
                  "tab:pink", "tab:olive", "tab:cyan", "tab:gray")  # fmt: skip
_LABEL = {"mpjpe": "MPJPE", "pa_mpjpe": "PA-MPJPE"}


def _color(i: int) -> str:
    return _METHOD_COLORS[i % len(_METHOD_COLORS)]


#: Agg renders at most this many pixels along a side.
_MAX_PIXELS = 65535


def _size(value: Any, name: str, n: int) -> tuple[float, ...]:
    """``value`` (one number, or ``n`` numbers for ``n > 1``) as positive finite floats, else
    :class:`ArgumentError` naming ``name``."""
    try:
        vals = (float(value),) if n == 1 else tuple(float(v) for v in value)
    except (TypeError, ValueError, OverflowError):
        vals = ()
    if len(vals) != n or not all(math.isfinite(v) and v > 0 for v in vals):
        want = "a positive number" if n == 1 else f"{n} positive numbers"
        raise ArgumentError(f"{name}: expected {want}, got {value!r}")
    return vals


def _new_figure(figsize: tuple[float, float], dpi: Any, layout: Literal["constrained", "compressed", "tight"] | None = "constrained", *,
                size_name: str = "figsize") -> Figure:  # fmt: skip
    """A figure of ``figsize`` inches (checked, named ``size_name``: the argument it came from)."""
    (d,) = _size(dpi, "dpi", 1)
    w, h = _size(figsize, size_name, 2)
    px = (round(w * d), round(h * d))
    if not all(1 <= v <= _MAX_PIXELS for v in px):
        raise ArgumentError(
            f"dpi, {size_name}: the image would be {px[0]} x {px[1]} pixels; each side must be 1..{_MAX_PIXELS}"
        )
    fig = Figure(figsize=(w, h), dpi=d, layout=layout)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: str | os.PathLike, dpi: float) -> Path:
    check_target(path)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return atomic_write_bytes(path, buf.getvalue())


def _array(x: Any, name: str, ndim: int | None = None) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ShapeError(f"{name}: expected a numeric array ({exc})") from exc
    if ndim is not None and a.ndim != ndim:
        raise ShapeError(f"{name}: expected {ndim} dimensions, got shape {a.shape}")
    if a.size == 0:  # nothing to draw: refused before a blank figure is written
        raise ShapeError(f"{name}: empty (shape {a.shape}); expected at least one value")
    return a


# ------------------------------------------------------------------------------------------------
# Per-joint bars
# ------------------------------------------------------------------------------------------------


def _pick_methods(methods: Sequence[str] | None, available: list[str]) -> list[str]:
    """``methods`` (default: all of ``available``), checked: at least one, each available."""
    picked = list(available) if methods is None else list(methods)
    if not available:
        raise ArgumentError("errors: no method to plot (the errors hold none)")
    if not picked:
        raise ArgumentError(f"methods: expected at least one method; available: {available}")
    unknown = [m for m in picked if m not in available]
    if unknown:
        raise ArgumentError(f"methods: {unknown} not in the errors; available: {available}")
    return picked


def _is_results(x: object) -> TypeGuard[Results]:
    """True for an object with the ``groups`` and ``stages`` of a :class:`deepfuse.metrics.Results`
    (duck-typed, so an equivalent results object is drawn the same way)."""
    return hasattr(x, "groups") and hasattr(x, "stages")


def plot_per_joint_errors(
    errors: Results | Mapping[str, Any],
    path: str | os.PathLike,
    *,
    joint_names: Sequence[str] | None = None,
    joint_set: str | None = None,
    metric: str = "mpjpe",
    methods: Sequence[str] | None = None,
    title: str | None = None,
    figsize: tuple[float, float] = (11.0, 4.5),
    dpi: float = 100,
) -> Path:
    """Grouped bars of the mean error per joint, several methods side by side.

    errors : either :class:`deepfuse.metrics.Results` (then
        ``joint_set`` (default: the first), ``metric`` and ``methods`` select what is drawn and
        the joint names come from it), or a mapping ``method -> (J,)`` mean errors in mm with
        ``joint_names`` (J names; default ``j0..``).
    The legend gives each method's mean over the joints. Returns the PNG path.
    Raises :class:`ArgumentError` (naming the available ones) when there is no method to draw
    (empty ``errors`` or ``methods``), for a method of ``methods`` that ``errors`` does not hold,
    and for a ``joint_set`` a ``Results`` does not hold or one without per-joint rows of
    ``metric``; :class:`ShapeError` when a method lacks joints of the first method (or, for a
    mapping, its joint count differs).
    """
    if isinstance(errors, Results) or _is_results(errors):
        methods = _pick_methods(methods, errors.stages)
        sets = errors.joint_sets
        joint_set = joint_set if joint_set is not None else sets[0]
        if joint_set not in sets:
            raise ArgumentError(f"joint_set: {joint_set!r} is not in the results; available: {sets}")
        pj = {m: errors.groups("joint", m, joint_set, metric) for m in methods}
        names = list(pj[methods[0]])
        if not names:
            raise ArgumentError(f"errors: the results hold no per-joint {metric} of {methods[0]!r} ({joint_set})")
        for m in methods:
            missing = [n for n in names if n not in pj[m]]
            if missing:
                raise ShapeError(f"errors: {m!r} has no per-joint {metric} for {missing} (which {methods[0]!r} has)")
        values = {m: np.array([pj[m][n].value for n in names], dtype=float) for m in methods}
        grid = errors.meta.get("grid_centre")
        if title is None:
            title = f"{_LABEL.get(metric, metric)} per joint ({joint_set})" + (f", grid centre: {grid}" if grid else "")
    else:
        methods = _pick_methods(methods, list(errors))
        values = {m: _array(errors[m], f"errors[{m!r}]", 1) for m in methods}
        nj = len(values[methods[0]])
        for m, v in values.items():
            if len(v) != nj:
                raise ShapeError(f"errors[{m!r}]: {len(v)} joints, expected {nj} like {methods[0]!r}")
        names = list(joint_names) if joint_names is not None else [f"j{i}" for i in range(nj)]
        if len(names) != nj:
            raise ShapeError(f"joint_names: expected {nj} names, got {len(names)}")
        if title is None:
            title = f"{_LABEL.get(metric, metric)} per joint"

    fig = _new_figure(figsize, dpi)
    ax = fig.add_subplot()
    nj, nm = len(names), len(methods)
    width = 0.8 / nm
    x = np.arange(nj)
    for i, m in enumerate(methods):
        v = values[m]
        ax.bar(x - 0.4 + width * (i + 0.5), v, width, color=_color(i), label=f"{m} (mean {np.mean(v):.1f})")
    ax.set_xticks(x, names, rotation=60, ha="right", fontsize=8)
    ax.set_xlim(-0.6, nj - 0.4)
    ax.set_ylabel(f"{_LABEL.get(metric, metric)} (mm)")
    ax.set_title(title)
    ax.grid(axis="y", alpha=0.3)
    # outside the axes, where no bar can hide under it
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    return _save(fig, path, dpi)


# ------------------------------------------------------------------------------------------------
# Per-frame error along a sequence
# ------------------------------------------------------------------------------------------------


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Inclusive (start, end) index pairs of the True runs of a 1-D bool mask."""
    m = np.concatenate([[False], mask.astype(bool), [False]])
    d = np.diff(m.astype(np.int8))
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1) - 1
    return list(zip(starts.tolist(), ends.tolist()))


def plot_sequence_errors(
    errors: Any,
    path: str | os.PathLike,
    *,
    partial: Any = None,
    frames: Any = None,
    title: str | None = None,
    ylabel: str = "mean joint error (mm)",
    figsize: tuple[float, float] = (11.0, 4.0),
    dpi: float = 100,
) -> Path:
    """Per-frame error along a sequence, partial frames shaded.

    errors : (N,) mm, or a mapping ``method -> (N,)`` mm (e.g. from
        :meth:`deepfuse.metrics.Evaluator.frame_errors` for the frames of one sequence).
    partial : optional (N,) bool, True where the frame is partial (some joint outside some
        camera's image); those frames get a grey band.
    frames : optional (N,) frame indices for the x axis (default 0..N-1).
    Returns the PNG path.
    """
    series = dict(errors) if isinstance(errors, Mapping) else {"error": errors}
    if not series:
        raise ArgumentError("errors: needs at least one series")
    series = {k: _array(v, f"errors[{k!r}]", 1) for k, v in series.items()}
    n = len(next(iter(series.values())))
    for k, v in series.items():
        if len(v) != n:
            raise ShapeError(f"errors[{k!r}]: {len(v)} frames, expected {n}")
    x = np.arange(n, dtype=float) if frames is None else _array(frames, "frames", 1)
    if len(x) != n:
        raise ShapeError(f"frames: expected {n} values, got {len(x)}")

    fig = _new_figure(figsize, dpi)
    ax = fig.add_subplot()
    if partial is not None:
        pm = np.asarray(partial, dtype=bool)
        if pm.shape != (n,):
            raise ShapeError(f"partial: expected shape ({n},), got {pm.shape}")
        half = 0.5 * (float(np.median(np.diff(x))) if n > 1 else 1.0)
        for i, (a, b) in enumerate(_runs(pm)):
            ax.axvspan(x[a] - half, x[b] + half, color="0.6", alpha=0.3, lw=0,
                       label=f"partial frames ({int(pm.sum())})" if i == 0 else None)  # fmt: skip
    for i, (k, v) in enumerate(series.items()):
        ax.plot(x, v, color=_color(i), lw=1.2, label=f"{k} (mean {v.mean():.1f})",
                marker="." if n <= 60 else None)  # fmt: skip
    ax.set_xlabel("frame")
    ax.set_ylabel(ylabel)
    ax.set_title(title or "error along the sequence")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    # Outside the axes: a curve can run anywhere, so no corner inside is sure to be free.
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    return _save(fig, path, dpi)


# ------------------------------------------------------------------------------------------------
# 3D skeleton overlays
# ------------------------------------------------------------------------------------------------


def _parents(parents: Sequence[int] | None) -> tuple[int, ...]:
    """The parent table (default :data:`deepfuse.skeleton.TC_PARENTS`): integers, each -1 (a
    root) or the index of another joint, else :class:`ArgumentError`."""
    if parents is None:
        return tuple(skeleton.TC_PARENTS)
    try:
        out = tuple(int(p) for p in parents)
    except (TypeError, ValueError, OverflowError) as exc:
        raise ArgumentError(f"parents: expected a sequence of joint indices ({exc})") from exc
    for j, p in enumerate(out):
        if not -1 <= p < len(out):
            raise ArgumentError(f"parents: entry {j} is {p}, expected -1 (a root) or a joint index 0..{len(out) - 1}")
    return out


def _check_pose(a: Any, name: str, parents: Sequence[int]) -> np.ndarray:
    p = _array(a, name)
    if p.ndim == 2:
        p = p[None]
    if p.ndim != 3 or p.shape[-1] != 3:
        raise ShapeError(f"{name}: expected shape (N, J, 3), got {p.shape}")
    if p.shape[1] != len(parents):
        raise ShapeError(f"{name}: {p.shape[1]} joints but parents has {len(parents)} entries")
    return p


def _skeleton_frames(n: int, frames: Sequence[int] | None, max_frames: int, titles: Sequence[str] | None) -> list[int]:
    """The frame indices to draw (default: ``max_frames`` evenly spaced of ``n``), checked."""
    if frames is None:
        frames = np.unique(np.linspace(0, n - 1, min(max_frames, n)).round().astype(int)).tolist()
    frames = [int(f) for f in frames]
    if not frames:
        raise ArgumentError("frames: needs at least one frame")
    for f in frames:
        if not 0 <= f < n:
            raise ShapeError(f"frames: index {f} out of range for {n} frames")
    if titles is not None and len(titles) != len(frames):
        raise ShapeError(f"titles: expected {len(frames)} titles, got {len(titles)}")
    return frames


def _draw_skeleton_panel(ax: Any, layers: list[tuple[str, np.ndarray, str, float]], bones: list[tuple[int, int]],
                         elev: float, azim: float, zoom: float = 0.85) -> None:  # fmt: skip
    """Draw each ``(label, (J, 3) pose mm, colour, line width)`` layer on a 3D axis with equal
    scales; ``zoom`` < 1 shrinks the box so that its tick and axis labels stay inside the axes."""
    for label, pose, color, lw in layers:
        for bi, (j, p) in enumerate(bones):
            seg = pose[[p, j]]
            ax.plot(seg[:, 0], seg[:, 1], seg[:, 2], color=color, lw=lw,
                    label=label if bi == 0 else None)  # fmt: skip
        ax.scatter(pose[:, 0], pose[:, 1], pose[:, 2], color=color, s=6, depthshade=False)
    pts = np.concatenate([lay[1] for lay in layers])
    mid = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
    half = 0.5 * float((pts.max(axis=0) - pts.min(axis=0)).max()) * 1.05 or 1.0
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_box_aspect((1, 1, 1), zoom=zoom)
    ax.view_init(elev=elev, azim=azim)
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_major_locator(MaxNLocator(4))
    ax.tick_params(labelsize=6)
    ax.set_xlabel("x (mm)", fontsize=7)
    ax.set_ylabel("y (mm)", fontsize=7)
    ax.set_zlabel("z (mm)", fontsize=7)


def _pack(items: list[str], suffix: str, width: int) -> list[str]:
    """``items`` joined by two spaces into lines of at most ``width`` characters (an item is never
    split; one longer than ``width`` has a line of its own), ``suffix`` after the last one. 8 pt
    text is about 15 characters an inch."""
    lines: list[str] = []
    for item in items:
        if lines and len(lines[-1]) + 2 + len(item) <= width:
            lines[-1] += "  " + item
        else:
            lines.append(item)
    if lines:
        lines[-1] += suffix
    return lines


def plot_skeletons(
    gt: Any,
    predictions: Mapping[str, Any] | None,
    path: str | os.PathLike,
    *,
    frames: Sequence[int] | None = None,
    parents: Sequence[int] | None = None,
    max_frames: int = 4,
    ncols: int | None = None,
    titles: Sequence[str] | None = None,
    elev: float = 15.0,
    azim: float = -60.0,
    panel_size: float = 3.6,
    dpi: float = 100,
) -> Path:
    """3D skeletons of ground truth and predictions overlaid, a few frames in a grid.

    gt : (N, J, 3) world mm (+z up); predictions : mapping ``name -> (N, J, 3)`` mm (e.g.
    ``{"vision only": ..., "fusion": ...}``), may be None or empty.
    frames : indices into N to show (default: ``max_frames`` evenly spaced frames).
    parents : parent index per joint, -1 for a root (default
    :data:`deepfuse.skeleton.TC_PARENTS`; pass your own for Human3.6M or other skeletons).
    titles : one per shown frame, in place of ``frame <index>``; with predictions each panel's
        title also gives each prediction's mean joint error on that frame (mm).
    Ground truth is drawn in black, each prediction in its own colour (one legend above the
    panels); every panel has equal axis scales in mm. Returns the PNG path.
    """
    parents = _parents(parents)
    g = _check_pose(gt, "gt", parents)
    preds = {k: _check_pose(v, f"predictions[{k!r}]", parents) for k, v in (predictions or {}).items()}
    for k, v in preds.items():
        if v.shape != g.shape:
            raise ShapeError(f"predictions[{k!r}]: expected shape {g.shape} like gt, got {v.shape}")
    frames = _skeleton_frames(g.shape[0], frames, max_frames, titles)
    for name, pose in (("gt", g), *((f"predictions[{k!r}]", v) for k, v in preds.items())):
        for f in frames:
            if not np.isfinite(pose[f]).all():
                raise NonFiniteError(f"{name}: frame {f} holds a non-finite coordinate")
    cols = ncols or min(len(frames), 4)
    rows = math.ceil(len(frames) / cols)
    # 3D axes and constrained layout clip titles: place the panels by hand. The figure is
    # (panel + 0.5) inches per row: the legend takes the top 0.3, each panel's title sits inside
    # its own axes (a 3D box leaves that room empty).
    (panel,) = _size(panel_size, "panel_size", 1)
    height = (panel + 0.5) * rows
    fig = _new_figure((panel * cols, height), dpi, layout=None, size_name="panel_size")
    fig.subplots_adjust(left=0.0, right=1.0, bottom=0.0, top=1 - 0.3 / height, wspace=0.0, hspace=0.0)
    bones = [(j, p) for j, p in enumerate(parents) if p >= 0]
    for pi, f in enumerate(frames):
        ax = fig.add_subplot(rows, cols, pi + 1, projection="3d")
        layers = [("ground truth", g[f], _GT_COLOR, 2.2)] + [
            (k, v[f], _color(i), 1.5) for i, (k, v) in enumerate(preds.items())
        ]
        # the labels (7 pt, ~0.3 inch) stay inside the panel: the box shrinks more in a small one
        _draw_skeleton_panel(ax, layers, bones, elev, azim, zoom=min(0.85, max(0.5, 1.0 - 0.6 / panel)))
        errs = [f"{k}: {mpjpe(v[f], g[f]).mean():.0f}" for k, v in preds.items()]
        head = str(titles[pi]) if titles is not None else f"frame {f}"
        ax.set_title("\n".join([head, *_pack(errs, " mm", int(panel * 15))]), fontsize=8, y=0.93)
    handles, labels = fig.axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper center", fontsize=8, frameon=False,
               ncols=max(1, min(len(labels), int(panel * cols / 1.4))))  # fmt: skip
    return _save(fig, path, dpi)


# ------------------------------------------------------------------------------------------------
# MCV slices beside mattes
# ------------------------------------------------------------------------------------------------


def _thumb(img: np.ndarray, max_side: int = 480) -> np.ndarray:
    step = max(1, int(math.ceil(max(img.shape) / max_side)))
    return img[::step, ::step]


def plot_mcv_slices(
    mattes: Any,
    mcv: Any,
    path: str | os.PathLike,
    *,
    hull: Any = None,
    mode: str = "both",
    slice_index: int | None = None,
    camera_names: Sequence[str] | None = None,
    voxel_size: float | None = None,
    title: str | None = None,
    panel_size: float = 2.2,
    dpi: float = 100,
) -> Path:
    """Each camera's matte above slices of that camera's MCV channel (and of the fused hull).

    mattes : (K, H, W) or a list of K (H_k, W_k) arrays (any numeric dtype; shown in grey).
    mcv : (K, R, R, R) multi-channel volume indexed ``[k, i, j, kz]`` (grid x, y, z).
    hull : optional (R, R, R) fused visual hull (binary or probabilistic), an extra column with
        its colour scale.
    mode : ``"mid"`` (the z-slice ``slice_index``, default ``R // 2``), ``"max"`` (maximum over
        z, a top view) or ``"both"`` (one row of each). Slices are drawn with grid x to the right
        and grid y up.
    voxel_size : the grid's voxel side in mm; given, the slices' axes are in grid-local mm
        (0 at the grid centre) and the z-slice names its height, else they are unscaled.
    title : a title above the figure (e.g. the sequence, frame and grid). Returns the PNG path.
    """
    if mode not in ("mid", "max", "both"):
        raise ArgumentError(f"mode: expected 'mid', 'max' or 'both', got {mode!r}")
    vol = np.asarray(mcv)
    if vol.ndim != 4 or not (vol.shape[1] == vol.shape[2] == vol.shape[3]):
        raise ShapeError(f"mcv: expected shape (K, R, R, R), got {vol.shape}")
    k, r = vol.shape[0], vol.shape[1]
    if k == 0 or r == 0:
        raise ShapeError(f"mcv: expected at least one camera channel and a resolution >= 1, got shape {vol.shape}")
    mats = [np.asarray(m) for m in mattes]
    if len(mats) != k:
        raise ShapeError(f"mattes: {len(mats)} cameras but mcv has {k} channels")
    for i, m in enumerate(mats):
        if m.ndim != 2:
            raise ShapeError(f"mattes[{i}]: expected (H, W), got shape {m.shape}")
        if m.size == 0:
            raise ShapeError(f"mattes[{i}]: the matte is empty, shape {m.shape}")
    h = None
    if hull is not None:
        h = np.asarray(hull, dtype=np.float64)
        if h.shape != (r, r, r):
            raise ShapeError(f"hull: expected shape ({r}, {r}, {r}) like mcv, got {h.shape}")
    names = list(camera_names) if camera_names is not None else [f"cam{i + 1}" for i in range(k)]
    if len(names) != k:
        raise ShapeError(f"camera_names: expected {k} names, got {len(names)}")
    zi = r // 2 if slice_index is None else int(slice_index)
    if not 0 <= zi < r:
        raise ShapeError(f"slice_index: {zi} out of range for resolution {r}")
    step = None if voxel_size is None else _size(voxel_size, "voxel_size", 1)[0]
    # grid-local mm of the voxel edges (index i has its centre at (i - (R-1)/2) s)
    extent = None if step is None else (-0.5 * r * step, 0.5 * r * step, -0.5 * r * step, 0.5 * r * step)
    unit = "" if step is None else " (mm)"

    kinds = ["mid", "max"] if mode == "both" else [mode]
    ncols = k + (1 if h is not None else 0)
    nrows = 1 + len(kinds)
    (panel,) = _size(panel_size, "panel_size", 1)
    fig = _new_figure((panel * ncols, panel * nrows * 0.95 + 0.3), dpi, size_name="panel_size")
    if title:
        fig.suptitle(title, fontsize=9)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    hull_image = None
    for c in range(ncols):
        ax = axes[0, c]
        if c < k:
            m = _thumb(mats[c].astype(np.float32))
            top = max(1.0, float(m.max()))
            ax.imshow(m, cmap="gray", vmin=0, vmax=top, interpolation="nearest")
            ax.set_title(f"{names[c]} matte", fontsize=8)
        else:
            ax.text(0.5, 0.5, "fused hull", ha="center", va="center", fontsize=9)
            ax.set_axis_off()
        ax.set_xticks([])
        ax.set_yticks([])
        for ri, kind in enumerate(kinds, start=1):
            ax = axes[ri, c]
            if c < k:
                src, vmax = vol[c].astype(np.float32), 1.0
            else:
                assert h is not None  # the column after the K cameras exists only with a hull
                src, vmax = h, max(1e-9, float(h.max()))
            img = src[:, :, zi] if kind == "mid" else src.max(axis=2)
            im = ax.imshow(img.T, origin="lower", cmap="gray" if c < k else "viridis", vmin=0, vmax=vmax,
                           interpolation="nearest", extent=extent)  # fmt: skip
            if c == k:
                hull_image = im
            if kind == "max":
                label = "max over z"
            elif step is None:
                label = f"z-slice {zi} of {r}"
            else:
                label = f"z = {(zi - (r - 1) / 2) * step:+.0f} mm"
            ax.set_title(f"{names[c] if c < k else 'hull'}: {label}", fontsize=7)
            if step is not None and c == 0 and ri == nrows - 1:
                ax.xaxis.set_major_locator(MaxNLocator(3))
                ax.yaxis.set_major_locator(MaxNLocator(3))
                ax.tick_params(labelsize=6)
            else:
                ax.set_xticks([])
                ax.set_yticks([])
            if c == 0:
                ax.set_ylabel("grid y" + unit, fontsize=7)
            if ri == nrows - 1:
                ax.set_xlabel("grid x" + unit, fontsize=7)
    if hull_image is not None:
        cbar = fig.colorbar(hull_image, ax=list(axes[1:, -1]), shrink=0.8, aspect=25)
        cbar.ax.tick_params(labelsize=6)
        cbar.set_label("hull (1: foreground in every camera)", fontsize=7)
    return _save(fig, path, dpi)


# ------------------------------------------------------------------------------------------------
# Training curves
# ------------------------------------------------------------------------------------------------


def load_jsonl(path: str | os.PathLike) -> list[dict[str, Any]]:
    """Read a JSON-lines log (one object per line; blank lines skipped): a line that is no JSON
    or text that is no UTF-8 is a :class:`~deepfuse.errors.FormatError` naming the file (and the
    line), a missing file or a folder a :class:`~deepfuse.errors.MissingInputError` (a
    ``FileNotFoundError``), a ``path`` that is no path (an int is never taken for a file
    descriptor) a :class:`~deepfuse.errors.DTypeError`."""
    out = []
    path = existing_file(path, "JSON-lines log")
    with open(path, encoding="utf-8") as fh:
        try:
            for lineno, line in enumerate(fh, start=1):
                if line.strip():
                    try:
                        rec = json.loads(line)
                    except json.JSONDecodeError as exc:
                        raise FormatError(f"not valid JSON ({exc.msg})", path, lineno) from exc
                    if isinstance(rec, dict):
                        out.append(rec)
        except UnicodeDecodeError as exc:
            raise FormatError(f"not UTF-8 text ({exc.reason})", path) from exc
    return out


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def _finite(v: Any) -> float | None:
    """``v`` as a finite float, None for a non-number, NaN, infinity or an int too large for a float."""
    if not _is_number(v):
        return None
    try:
        f = float(v)
    except OverflowError:
        return None
    return f if math.isfinite(f) else None


#: Axis labels of the quantities deepfuse's training logs (``metrics.jsonl``, docs/model.md).
_QUANTITY_LABELS = {"loss": "loss", "train_loss_epoch": "loss", "lr": "learning rate", "samples_per_s": "samples/s",
                    "val_baseline_grid_centre": "MPJPE (mm)"}  # fmt: skip


def _quantity_label(key: str) -> str:
    """The y-axis label of a logged quantity, with its unit where the name gives it: MPJPE and
    ``*_mm`` in mm, ``*_ms`` in ms, ``*_per_s`` per second; else the key itself."""
    low = key.lower()
    if low in _QUANTITY_LABELS:
        return _QUANTITY_LABELS[low]
    if "pa_mpjpe" in low:
        return "PA-MPJPE (mm)"
    if "mpjpe" in low:
        return "MPJPE (mm)"
    if "loss" in low:
        return "loss"
    if low == "lr" or low.startswith("lr_"):
        return "learning rate"
    for suffix, unit in (("_mm", "mm"), ("_ms", "ms"), ("_per_s", "per second")):
        if low.endswith(suffix) and len(low) > len(suffix):
            return f"{key[: -len(suffix)]} ({unit})"
    return key


def _panels(keys: Sequence[str | Sequence[str]]) -> list[list[str]]:
    """``keys`` as panels: a string is a panel of its own, a sequence of strings one shared panel."""
    panels = []
    for i, entry in enumerate(keys):
        group = [entry] if isinstance(entry, str) else list(entry) if isinstance(entry, Sequence) else None
        if not group or not all(isinstance(k, str) for k in group):
            raise ArgumentError(f"keys[{i}]: expected a key or a non-empty sequence of keys, got {entry!r}")
        panels.append(group)
    return panels


def plot_training_curves(
    records: Iterable[Mapping[str, Any]] | str | os.PathLike,
    path: str | os.PathLike,
    *,
    x: str = "step",
    keys: Sequence[str | Sequence[str]] | None = None,
    logy: bool | str | Iterable[str] = "auto",
    ylabels: Mapping[str, str] | None = None,
    title: str | None = None,
    panel_size: tuple[float, float] = (4.0, 3.0),
    dpi: float = 100,
) -> Path:
    """One panel per logged quantity (or group of quantities) against ``x`` (``step`` by default).

    records : a list of dicts (e.g. ``{"step": 100, "loss": 1.2e4, "val_mpjpe": 48.0}``) or the
        path of a JSON-lines file of them. A record may lack some keys (validation runs only now
        and then); a record without ``x`` uses its position in the list.
    keys : quantities to plot (default: every numeric key except ``x``, in first-seen order, one
        panel each). An entry that is a sequence of keys (``("val_mpjpe_stage1",
        "val_mpjpe_stage2")``) draws them in one panel with a legend, so they can be compared on
        one scale.
    logy : ``"auto"`` (log scale for keys containing "loss" and for ``lr``, where all positive),
        True/False for all panels, or the collection of keys to draw on a log scale (a shared
        panel is logarithmic when all its keys are).
    ylabels : y-axis label per key (a shared panel takes its first key's); default from the
        name: ``MPJPE (mm)`` for keys containing "mpjpe", ``learning rate`` for ``lr``,
        ``samples/s``, a unit from the suffixes ``_mm``, ``_ms``, ``_per_s``, else the key.
    Each panel's title (or, in a shared panel, each legend entry) gives the last value.
    Returns the PNG path.
    """
    if isinstance(records, (str, os.PathLike)):
        records = load_jsonl(records)
    recs = []
    for i, r in enumerate(records):
        if not isinstance(r, Mapping):
            raise DTypeError(f"records[{i}]: expected a mapping, got {type(r).__name__}")
        recs.append(dict(r))
    if not recs:
        raise ArgumentError("records: no training records to plot")
    if keys is None:
        found: list[str] = []
        for rec in recs:
            for k, v in rec.items():
                if k != x and k not in found and _is_number(v):
                    found.append(k)
        keys = found
    panels = _panels([keys] if isinstance(keys, str) else keys)
    if not panels:
        raise ArgumentError(f"records: no numeric quantities besides {x!r}")
    if ylabels is not None and not isinstance(ylabels, Mapping):
        raise DTypeError(f"ylabels: expected a mapping key -> label, got {type(ylabels).__name__}")
    labels = {str(k): str(v) for k, v in (ylabels or {}).items()}
    if isinstance(logy, str) and logy != "auto":
        logy = frozenset([logy])  # one key, not the set of its characters
    elif not isinstance(logy, (bool, str)):
        logy = frozenset(logy)  # read once: an iterator would be spent after the first panel
    nk = len(panels)
    cols = min(nk, 3)
    rows = math.ceil(nk / cols)
    pw, ph = _size(panel_size, "panel_size", 2)
    fig = _new_figure((pw * cols, ph * rows + (0.3 if title else 0)), dpi, size_name="panel_size")
    if title:
        fig.suptitle(title)
    series = 0
    for i, group in enumerate(panels):
        ax = fig.add_subplot(rows, cols, i + 1)
        drawn, logs, whole = [], [], True
        for key in group:
            xs, ys = _series(recs, key, x)
            if not ys:
                continue
            whole = whole and all(float(v).is_integer() for v in xs)
            ax.plot(xs, ys, color=_color(series), lw=1.2, marker="." if len(ys) <= 50 else None,
                    label=f"{key} (last {ys[-1]:.4g})")  # fmt: skip
            series += 1
            drawn.append((key, ys))
            logs.append(_log_scale(key, ys, logy))
        if drawn and all(logs):
            ax.set_yscale("log")
        ylabel = labels.get(group[0], _quantity_label(group[0]))
        if not drawn:
            ax.set_title(f"{', '.join(group)} (no values)", fontsize=9)
        elif len(group) == 1:
            ax.set_title(f"{group[0]} (last {drawn[0][1][-1]:.4g})", fontsize=9)
        else:
            ax.set_title(ylabel, fontsize=9)
            ax.legend(fontsize=7, loc="best")
        ax.set_xlabel(x, fontsize=8)
        if drawn and whole:  # steps and epochs: no tick at step 0.25
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_ylabel(ylabel, fontsize=8)
        ax.tick_params(which="both", labelsize=7)
        ax.grid(alpha=0.3)
    return _save(fig, path, dpi)


def _series(recs: list[dict[str, Any]], key: str, x: str) -> tuple[list[float], list[float]]:
    """The finite values of ``key`` and their ``x`` (the record's position where it has none)."""
    xs, ys = [], []
    for pos, rec in enumerate(recs):
        v = _finite(rec.get(key))
        if v is not None:
            xv = rec.get(x, pos)
            try:
                xs.append(float(xv) if _is_number(xv) else float(pos))
            except OverflowError:  # an int too large for a float
                xs.append(float(pos))
            ys.append(v)
    return xs, ys


def _log_scale(key: str, ys: list[float], logy: bool | str | frozenset[str]) -> bool:
    """Whether ``key`` (values ``ys``) asks for a log axis under ``logy`` (never with a value <= 0)."""
    if logy == "auto":
        low = key.lower()
        want = "loss" in low or low == "lr" or low.startswith("lr_")
    elif isinstance(logy, bool):
        want = logy
    else:
        want = key in logy
    return want and min(ys) > 0
