"""Pose-error metrics, breakdowns and report files (docs/model.md).

Positions are millimetres in a common frame; pose arrays are ``(N, J, 3)`` (frames, joints, xyz).

* :func:`mpjpe` -- per-frame, per-joint Euclidean error, ``(N, J)`` mm.
* :func:`procrustes_align` -- per-frame similarity alignment (scale, rotation, translation) of a
  prediction *to* the ground truth (Umeyama's least-squares solution, proper rotation only).
* :func:`pa_mpjpe` -- error of the aligned prediction against the **ground truth** ``(N, J)``.
  (The DeepFuse authors' public script compared the aligned prediction with itself, which is
  always zero; this one does not.)
* :class:`Evaluator` / :func:`evaluate_predictions` -- MPJPE and PA-MPJPE for several named
  methods, overall, per joint and broken down by sequence, action, subject, seen/unseen subject,
  full/partial frame, camera subset and grid-centre mode, for each joint set (TotalCapture 21 and
  16, Human3.6M 17 and 14). The result is a JSON-ready nested dict.
* :func:`write_json`, :func:`write_csv` (long format), :func:`format_table` (markdown) and their
  readers :func:`read_json`, :func:`read_csv`. Files are written atomically (temp file + rename).

Result layout (``evaluate_predictions(...)`` / ``Evaluator.result()``)::

    {
      "meta": {"units": "mm", "num_frames": N, "num_frames_input": N0, "stride": s,
               "grid_centre": "hull", "grid_centre_modes": ["hull"], "camera_subsets": [...],
               "methods": [...], "metrics": ["mpjpe", "pa_mpjpe"], "dataset": "totalcapture",
               "root_joint": None, "pa_scale": True, "joint_sets": {name: {"indices", "names"}},
               "group_kinds": [...], "pa_alignment": "..."},
      "results": {
        method: {joint_set: {metric: {
            "overall": {"value", "count", "median", "std", "max"},   # over frames
            "mean_of_actions": {"value", "count"},   # unweighted mean of per-action means
            "per_joint": {joint_name: {"value", "count"}},
            "groups": {group_kind: {group: {"value", "count"}}},
        }}}
      }
    }

``value`` is a mean error in mm over the frames of the group and the joints of the joint set;
``count`` is the number of frames (for ``mean_of_actions``: the number of actions).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, overload

import numpy as np

from . import skeleton
from ._atomic import atomic_write_bytes
from ._validate import (
    as_float_array,
    as_int,
    check_finite,
    check_int,
    existing_file,
    int_value,
    is_bool,
    short_repr,
    stable_norm,
)
from .errors import ArgumentError, DTypeError, FormatError, ShapeError, UnknownKeyError
from .sample import subject_label

__all__ = [
    "METRICS",
    "GROUP_KINDS",
    "META_FIELDS",
    "RESULT_COLUMNS",
    "CSV_COLUMNS",
    "ResultRow",
    "Results",
    "GRID_CENTRE_MODES",
    "JointSet",
    "default_joint_sets",
    "action_of",
    "mpjpe",
    "joint_distances",
    "procrustes_align",
    "pa_mpjpe",
    "Evaluator",
    "evaluate_predictions",
    "result_rows",
    "write_json",
    "read_json",
    "write_csv",
    "read_csv",
    "format_table",
]

#: Metric names, in report order.
METRICS: tuple[str, ...] = ("mpjpe", "pa_mpjpe")
#: Breakdown kinds, in report order (a kind appears only where the metadata carries it).
GROUP_KINDS: tuple[str, ...] = (
    "sequence", "action", "subject", "seen", "seen_action", "partial", "camera_subset",
    "grid_centre",
)  # fmt: skip
#: Per-frame metadata fields accepted by :meth:`Evaluator.add`.
META_FIELDS: tuple[str, ...] = (
    "subject", "sequence", "action", "frame", "partial", "seen", "camera_subset", "grid_centre",
)  # fmt: skip
#: Columns of the flat result table (:class:`Results`) and of the CSV :func:`write_csv` writes.
RESULT_COLUMNS: tuple[str, ...] = ("stage", "joint_set", "metric", "breakdown", "group", "value", "count")
#: Columns of the CSV :func:`write_csv` writes (the same as :data:`RESULT_COLUMNS`).
CSV_COLUMNS = RESULT_COLUMNS
#: Grid-centre modes of docs/conventions.md (other strings are accepted and recorded as given).
GRID_CENTRE_MODES: tuple[str, ...] = ("gt", "hull", "previous")

_METRIC_LABEL = {"mpjpe": "MPJPE", "pa_mpjpe": "PA-MPJPE"}
_META_ALIASES = {"grid_center": "grid_centre", "action_name": "action", "seq": "sequence",
                 "frame_index": "frame", "cameras": "camera_subset"}  # fmt: skip
_TC_SEEN_SUBJECTS = ("S1", "S2", "S3")
_PA_DOC = (
    "per-frame similarity transform (scale, rotation, translation) of the prediction to the "
    "ground truth, least squares over the joints of each joint set; error against ground truth"
)


# ------------------------------------------------------------------------------------------------
# Core metrics
# ------------------------------------------------------------------------------------------------


def _pose_pair(pred: Any, gt: Any) -> tuple[np.ndarray, np.ndarray]:
    p = as_float_array(pred, "pred")
    g = as_float_array(gt, "gt")
    if p.ndim < 2 or p.shape[-1] != 3:
        raise ShapeError(f"pred: expected shape (N, J, 3), got {p.shape}")
    if g.ndim < 2 or g.shape[-1] != 3:
        raise ShapeError(f"gt: expected shape (N, J, 3), got {g.shape}")
    if p.shape != g.shape:
        raise ShapeError(f"pred and gt must have the same shape, got {p.shape} and {g.shape}")
    check_finite(p, "pred")
    check_finite(g, "gt")
    return p, g


def _flag(x: Any, name: str) -> bool:
    """``x`` as a bool: a Python or numpy bool (or a 0-d bool array); anything else (``"False"``,
    which is truthy, 1, None) is a :class:`DTypeError` naming ``name``."""
    if not is_bool(x):
        raise DTypeError(f"{name}: expected True or False, got {short_repr(x)}")
    return bool(x)


def _check_results(results: Any, where: str) -> None:
    """:class:`DTypeError` naming ``where`` unless ``results`` is a :class:`Results`."""
    if not isinstance(results, Results):
        raise DTypeError(f"{where}: expected Results, got {type(results).__name__}")


def _distance(p: np.ndarray, g: np.ndarray) -> np.ndarray:
    """``|p - g|`` along the last axis of two finite float64 arrays ``(..., 3)`` -> ``(...)``.

    Exactly ``np.linalg.norm(p - g, axis=-1)`` where that norm lies in [1e-150, 1e150] (every
    pose in mm); elsewhere the rows are scaled first (:func:`stable_norm`), so the result is
    finite whenever the true distance is, and ``inf`` only where it overflows float64 itself.
    """
    with np.errstate(over="ignore"):  # a difference that overflows is a distance that does too
        d = p - g
    return stable_norm(d)  # inf where ``p - g`` overflowed


def mpjpe(pred: Any, gt: Any) -> np.ndarray:
    """Per-joint Euclidean error.

    pred, gt : (N, J, 3) positions in mm (any leading shape ``(..., J, 3)`` works).
    Returns (N, J) float64 errors in mm. Average it for the usual MPJPE number. Coordinates of
    any finite magnitude give a finite error (no overflow of the squares near 1e154 mm).
    """
    p, g = _pose_pair(pred, gt)
    return _distance(p, g)


def joint_distances(pred: Any, gt: Any) -> np.ndarray:
    """Per-joint Euclidean distance of poses that may hold missing joints.

    pred, gt : (..., J, 3) positions in mm of the same shape. Returns (..., J) float64 mm: the
    distance of :func:`mpjpe` (bit for bit where both joints are finite) and NaN for a joint
    whose prediction or ground truth holds NaN or infinity, where :func:`mpjpe` raises (a
    capture's ground truth may lack markers; callers drop NaN pairs, e.g. confidence scoring).
    """
    p = as_float_array(pred, "pred")
    g = as_float_array(gt, "gt")
    if p.shape != g.shape or p.ndim < 2 or p.shape[-1] != 3:
        raise ShapeError(f"pred, gt: expected two arrays of one shape (..., J, 3), got {p.shape} and {g.shape}")
    ok = np.isfinite(p).all(axis=-1) & np.isfinite(g).all(axis=-1)
    if ok.all():
        return _distance(p, g)
    err = np.full(ok.shape, np.nan)
    err[ok] = _distance(p[ok], g[ok])
    return err


@overload
def procrustes_align(
    pred: Any, gt: Any, *, scale: bool = ..., return_transform: Literal[False] = ...
) -> np.ndarray: ...
@overload
def procrustes_align(
    pred: Any, gt: Any, *, scale: bool = ..., return_transform: Literal[True]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]: ...
@overload
def procrustes_align(
    pred: Any, gt: Any, *, scale: bool = ..., return_transform: bool
) -> np.ndarray | tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]: ...
def procrustes_align(
    pred: Any, gt: Any, *, scale: bool = True, return_transform: bool = False
) -> np.ndarray | tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Align each frame of ``pred`` to ``gt`` with the least-squares similarity transform.

    Solves ``min_{s, R, t} sum_j |s R p_j + t - g_j|^2`` per frame with ``R`` a proper rotation
    (``det R = +1``: a reflection is never used, Umeyama 1991), ``s > 0`` (or ``s = 1`` when
    ``scale=False``) and ``t`` a translation.

    pred, gt : (N, J, 3) mm (any leading shape ``(..., J, 3)``).
    Returns the aligned prediction (N, J, 3) mm; with ``return_transform=True`` returns
    ``(aligned, s (N,), R (N, 3, 3), t (N, 3))`` with ``aligned = s * pred @ R.T + t``.
    A frame whose prediction has all joints at one point gets ``s = 0`` (every joint at the
    ground-truth centroid). ``scale`` and ``return_transform`` are bools (Python or numpy);
    anything else (``"False"`` is truthy) is a :class:`~deepfuse.errors.DTypeError`.
    """
    scale = _flag(scale, "scale")
    return_transform = _flag(return_transform, "return_transform")
    p, g = _pose_pair(pred, gt)
    lead, nj = p.shape[:-2], p.shape[-2]
    if nj < 1:
        raise ShapeError(f"pred: needs at least one joint, got shape {p.shape}")
    p = p.reshape(-1, nj, 3)
    g = g.reshape(-1, nj, 3)
    mu_p = p.mean(axis=1, keepdims=True)
    mu_g = g.mean(axis=1, keepdims=True)
    pc = p - mu_p
    gc = g - mu_g
    # Frames whose coordinates would overflow or underflow the products below are fitted on both
    # poses divided by one common factor (rotation and scale do not change); others as they are.
    big = np.maximum(np.abs(pc).max(axis=(1, 2), initial=0.0), np.abs(gc).max(axis=(1, 2), initial=0.0))
    odd = (big > 1e100) | ((big < 1e-100) & (big > 0))
    fc, fg = pc, gc
    if np.any(odd):
        fc, fg = pc.copy(), gc.copy()
        fc[odd] /= big[odd, None, None]
        fg[odd] /= big[odd, None, None]
    cov = np.einsum("nji,njk->nik", fg, fc) / nj  # (n, 3, 3): sum_j g_j p_j^T / J
    u, d, vt = np.linalg.svd(cov)
    sign = np.sign(np.linalg.det(u) * np.linalg.det(vt))
    sign[sign == 0] = 1.0
    fix = np.ones((p.shape[0], 3))
    fix[:, 2] = sign
    rot = (u * fix[:, None, :]) @ vt
    if scale:
        var_p = np.einsum("nji,nji->n", fc, fc) / nj
        num = (d * fix).sum(axis=1)
        tiny = var_p <= 1e-300
        s = np.where(tiny, 0.0, num / np.where(tiny, 1.0, var_p))
    else:
        s = np.ones(p.shape[0])
    aligned = s[:, None, None] * np.einsum("nji,nki->njk", pc, rot) + mu_g
    aligned = aligned.reshape(*lead, nj, 3)
    if not return_transform:
        return aligned
    t = mu_g[:, 0] - s[:, None] * np.einsum("nki,ni->nk", rot, mu_p[:, 0])
    return aligned, s.reshape(lead), rot.reshape(*lead, 3, 3), t.reshape(*lead, 3)


def pa_mpjpe(pred: Any, gt: Any, *, scale: bool = True) -> np.ndarray:
    """Procrustes-aligned per-joint error: ``|procrustes_align(pred, gt)_j - gt_j|``.

    pred, gt : (N, J, 3) mm. Returns (N, J) mm. The alignment is fitted on all J joints given,
    so pass the joint subset you want to evaluate (e.g. ``pred[:, TC_EVAL16]``).
    """
    aligned = procrustes_align(pred, gt, scale=scale)
    g = np.asarray(gt, dtype=np.float64)
    return _distance(aligned, g)


# ------------------------------------------------------------------------------------------------
# Joint sets
# ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class JointSet:
    """A named subset of the joints of the evaluated arrays.

    name : label used in reports (``"tc21"``, ``"tc16"``, ``"h36m17"``, ``"h36m14"``, ...).
    indices : positions along the J axis of the (N, J, 3) arrays given to the evaluator.
    names : one joint name per index (used as the per-joint keys).
    """

    name: str
    indices: tuple[int, ...]
    names: tuple[str, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "indices", _indices(self.indices, f"JointSet {self.name!r}"))
        object.__setattr__(self, "names", tuple(str(n) for n in self.names))
        if not self.name:
            raise ArgumentError("JointSet: name must be a non-empty string")
        if not self.indices:
            raise ArgumentError(f"JointSet {self.name!r}: needs at least one joint index")
        if len(self.names) != len(self.indices):
            raise ArgumentError(f"JointSet {self.name!r}: {len(self.indices)} indices but {len(self.names)} names")
        if len(set(self.indices)) != len(self.indices) or min(self.indices) < 0:
            raise ArgumentError(f"JointSet {self.name!r}: indices must be distinct and >= 0")
        if len(set(self.names)) != len(self.names):
            raise ArgumentError(f"JointSet {self.name!r}: joint names must be distinct")

    def to_dict(self) -> dict[str, list]:
        """JSON-ready ``{"indices": [int, ...], "names": [str, ...]}`` without the name (results
        metadata keys it by name); ``JointSet(name, **d)`` rebuilds an equal set."""
        return {"indices": list(self.indices), "names": list(self.names)}


def _indices(idx: Any, where: str) -> tuple[int, ...]:
    """Joint indices as ints; ArgumentError naming ``where`` for a fraction, a bool or junk."""
    if isinstance(idx, (str, bytes)):
        raise ArgumentError(f"{where}: expected a sequence of joint indices, got {idx!r}")
    try:
        items = list(idx)
    except TypeError as exc:
        raise ArgumentError(f"{where}: expected a sequence of joint indices, got {idx!r}") from exc
    out: list[int] = []
    for k, i in enumerate(items):
        v = int_value(i)
        if v is None:
            raise ArgumentError(f"{where}: indices[{k}]: expected an integer joint index, got {i!r}")
        out.append(v)
    return tuple(out)


#: Dataset names :func:`default_joint_sets` and :class:`Evaluator` take: canonical name -> other
#: spellings (compared in lower case without separators: ``"Total Capture"``, ``"Human3.6M"``).
_DATASET_SPELLINGS = {"totalcapture": ("totalcapture", "tc"), "h36m": ("h36m", "human36m", "h36")}
_DATASETS_TEXT = "totalcapture (or tc), h36m (or human36m, h36) or None"


def _norm_dataset(dataset: str | None) -> str | None:
    """``"totalcapture"``, ``"h36m"`` or None for a ``dataset`` in one of their spellings (case,
    spaces, dots, dashes and underscores ignored); else :class:`DTypeError` (no str) or
    :class:`ArgumentError` (an unknown name) naming ``dataset`` and listing the known names."""
    if dataset is None:
        return None
    if not isinstance(dataset, str):
        raise DTypeError(f"dataset: expected a dataset name, {_DATASETS_TEXT}; got {short_repr(dataset)}")
    key = re.sub(r"[^a-z0-9]", "", dataset.lower())
    for name, spellings in _DATASET_SPELLINGS.items():
        if key in spellings:
            return name
    raise ArgumentError(f"dataset: unknown dataset {short_repr(dataset)}; expected {_DATASETS_TEXT}")


def default_joint_sets(num_joints: int, dataset: str | None = None) -> tuple[JointSet, ...]:
    """The standard joint sets for arrays with ``num_joints`` joints.

    * 21 joints (TotalCapture order, or ``dataset="totalcapture"``): ``tc21`` and ``tc16``
      (:data:`deepfuse.skeleton.TC_EVAL16`).
    * 17 joints (Human3.6M 17 order, :data:`~deepfuse.skeleton.H36M_17`): ``h36m17`` and
      ``h36m14`` (:data:`~deepfuse.skeleton.H36M_14` are indices into the 32 raw joints; they
      are mapped to their positions within the 17).
    * 32 joints (raw Human3.6M): ``h36m17`` and ``h36m14`` as indices into the 32.
    * anything else: one set ``all`` with names ``j0, j1, ...``.

    ``num_joints`` is an integer >= 1 (an integral float such as ``21.0`` is taken; a bool, None
    or a string is a :class:`~deepfuse.errors.DTypeError`, a fraction, NaN or an infinity an
    :class:`~deepfuse.errors.ArgumentError`). ``dataset``: ``"totalcapture"`` (or ``"tc"``),
    ``"h36m"`` (or ``"human36m"``, ``"h36"``), in any case, or None; another name is an
    :class:`~deepfuse.errors.ArgumentError` listing these, a value that is no string a
    :class:`~deepfuse.errors.DTypeError`.
    """
    dataset = _norm_dataset(dataset)
    nj = check_int(num_joints, "num_joints", 1)
    tc = skeleton.TC_JOINTS
    if dataset == "totalcapture" or (dataset is None and nj == len(tc)):
        if nj != len(tc):
            raise ShapeError(f"dataset 'totalcapture' has {len(tc)} joints, arrays have {nj}")
        return (
            JointSet("tc21", tuple(range(nj)), tc),
            JointSet("tc16", skeleton.TC_EVAL16, tuple(tc[i] for i in skeleton.TC_EVAL16)),
        )
    h17, h14, names17 = skeleton.H36M_17, skeleton.H36M_14, skeleton.H36M_17_NAMES
    if dataset == "h36m" or (dataset is None and nj in (len(h17), skeleton.H36M_NUM_JOINTS_RAW)):
        pos14 = tuple(h17.index(i) for i in h14)
        if nj == len(h17):
            return (
                JointSet("h36m17", tuple(range(nj)), names17),
                JointSet("h36m14", pos14, tuple(names17[p] for p in pos14)),
            )
        if nj == skeleton.H36M_NUM_JOINTS_RAW:
            return (
                JointSet("h36m17", h17, names17),
                JointSet("h36m14", h14, tuple(names17[p] for p in pos14)),
            )
        raise ShapeError(f"dataset 'h36m' needs {len(h17)} or {skeleton.H36M_NUM_JOINTS_RAW} joints, arrays have {nj}")
    return (JointSet("all", tuple(range(nj)), tuple(f"j{i}" for i in range(nj))),)


def _full_names(nj: int, dataset: str | None, joint_names: Any) -> tuple[str, ...]:
    """One name per joint of the arrays: given names, else the standard tables, else ``j{i}``."""
    if joint_names is not None:
        return _joint_names(joint_names, nj)
    full = [f"j{i}" for i in range(nj)]
    for s in default_joint_sets(nj, dataset):
        for i, name in zip(s.indices, s.names):
            full[i] = name
    return tuple(full)


def _resolve_joint_sets(spec: Any, nj: int, dataset: str | None, joint_names: Any) -> tuple[JointSet, ...]:
    if spec is None:
        sets = default_joint_sets(nj, dataset)
        if joint_names is not None:
            names = _joint_names(joint_names, nj)
            sets = tuple(JointSet(s.name, s.indices, tuple(names[i] for i in s.indices)) for s in sets)
        return sets
    if isinstance(spec, JointSet):
        spec = [spec]
    out: list[JointSet] = []
    if isinstance(spec, Mapping):
        names = _full_names(nj, dataset, joint_names)
        for name, idx in spec.items():
            idx = _indices(idx, f"joint set {name!r}")
            bad = [i for i in idx if not 0 <= i < nj]
            if bad:
                raise ShapeError(f"joint set {name!r}: index {bad[0]} out of range for arrays with {nj} joints")
            out.append(JointSet(str(name), idx, tuple(names[i] for i in idx)))
    else:
        for s in spec:
            if not isinstance(s, JointSet):
                raise DTypeError(
                    f"joint_sets: expected JointSet items or a mapping name -> indices, got {type(s).__name__}"
                )
            out.append(s)
    if not out:
        raise ArgumentError("joint_sets: needs at least one joint set")
    seen: set[str] = set()
    for s in out:
        if s.name in seen:
            raise ArgumentError(f"joint_sets: duplicate joint set name {s.name!r}")
        seen.add(s.name)
        if max(s.indices) >= nj:
            raise ShapeError(f"joint set {s.name!r}: index {max(s.indices)} out of range for arrays with {nj} joints")
    return tuple(out)


def _joint_names(joint_names: Any, nj: int) -> tuple[str, ...]:
    names = tuple(str(n) for n in joint_names)
    if len(names) != nj:
        raise ShapeError(f"joint_names: expected {nj} names, got {len(names)}")
    return names


# ------------------------------------------------------------------------------------------------
# Evaluator
# ------------------------------------------------------------------------------------------------


def _natural_key(s: str) -> list:
    return [(0, int(t), "") if t.isdigit() else (1, 0, t.lower()) for t in re.split(r"(\d+)", s) if t]


def _order(kind: str, groups: Iterable[str]) -> list[str]:
    fixed = {"seen": ["seen", "unseen"], "partial": ["full", "partial"]}.get(kind)
    groups = list(groups)
    if fixed is not None:
        return [g for g in fixed if g in groups] + sorted(set(groups) - set(fixed), key=_natural_key)
    if kind == "seen_action":
        return sorted(groups, key=lambda g: (0 if g.startswith("seen/") else 1, _natural_key(g)))
    return sorted(groups, key=_natural_key)


def action_of(sequence: str) -> str:
    """Action name of a sequence: trailing take numbers and separators removed.

    ``"walking2" -> "walking"``, ``"Walking 1" -> "Walking"``, ``"SittingDown-2" -> "SittingDown"``;
    surrounding spaces dropped, the spelling kept (:func:`deepfuse.skeleton.action_of` with
    ``dataset="totalcapture"``). A ``sequence`` that is not a string (None, a number) raises
    :class:`~deepfuse.errors.ArgumentError`.
    """
    return skeleton.action_of(sequence, "totalcapture")


def _to_bool(x: Any, field: str) -> bool | None:
    if x is None:
        return None
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)) and int(x) in (0, 1):
        return bool(x)
    if isinstance(x, str):
        v = x.strip().lower()
        if field == "seen" and v in ("seen", "unseen"):
            return v == "seen"
        if field == "partial" and v in ("full", "partial"):
            return v == "partial"
        if v in ("true", "false", "1", "0", "yes", "no"):
            return v in ("true", "1", "yes")
    if isinstance(x, float) and math.isnan(x):
        return None
    raise ArgumentError(f"meta[{field!r}]: expected a boolean, got {x!r}")


# ------------------------------------------------------------------------------------------------
# Results: one flat table
# ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ResultRow:
    """One number of an evaluation: the mean error in mm of ``stage`` over ``count`` frames.

    stage : the method (``stage1``, ``stage2_fusion``, ``grid_centre``...). joint_set : ``tc21``,
    ``tc16``, ``h36m17``, ``h36m14`` or a custom set. metric : ``mpjpe`` or ``pa_mpjpe``.
    breakdown : ``overall`` (group ``all``), ``frame_stats`` (groups ``median``/``std``/``max`` of
    the per-frame errors), ``mean_of_actions`` (group ``all``, count = actions), ``joint``
    (group = joint name) or one of :data:`GROUP_KINDS` (group = its label). value : mm (None when
    not finite).
    """

    stage: str
    joint_set: str
    metric: str
    breakdown: str
    group: str
    value: float | None
    count: int

    def key(self) -> tuple[str, str, str, str, str]:
        """``(stage, joint_set, metric, breakdown, group)``: what identifies the row in
        :class:`Results` (its lookup key; ``value`` and ``count`` are left out)."""
        return (self.stage, self.joint_set, self.metric, self.breakdown, self.group)


@dataclass(frozen=True, eq=False)
class Results:
    """Evaluation results: :class:`ResultRow` s plus run metadata (``meta``, JSON-ready dict).

    ``results.value("stage2", "tc21")`` is the overall MPJPE; ``results.groups("partial",
    "stage2")`` the full/partial rows; ``results.to_json()`` / :meth:`from_json` round-trip.
    """

    rows: tuple[ResultRow, ...]
    meta: dict = dataclasses.field(default_factory=dict)
    #: The rows by :meth:`ResultRow.key` (built in ``__post_init__``; not an argument).
    _index: dict[tuple[str, str, str, str, str], ResultRow] = dataclasses.field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "rows", tuple(self.rows))
        object.__setattr__(self, "_index", {r.key(): r for r in self.rows})

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Results) and self.rows == other.rows and _jsonable(self.meta) == _jsonable(other.meta)

    @property
    def stages(self) -> list[str]:
        """Methods in report order."""
        return list(dict.fromkeys(r.stage for r in self.rows))

    @property
    def joint_sets(self) -> list[str]:
        """Names of the joint sets of the rows (``"tc21"``, ...), distinct, in row order; the
        first is the default ``joint_set`` of :meth:`get` and :meth:`value`."""
        return list(dict.fromkeys(r.joint_set for r in self.rows))

    def _js(self, joint_set: str | None) -> str | None:
        if joint_set is not None:
            return joint_set
        sets = self.joint_sets
        return sets[0] if sets else None

    def _unknown(self, key: tuple) -> UnknownKeyError:
        """The error for a key with no row: the first level (stage, joint set, metric, breakdown,
        group) whose value no row has, with the values that level does have."""
        rows = list(self.rows)
        for depth, (level, k) in enumerate(zip(_KEY_LEVELS, key)):
            have = list(dict.fromkeys(r.key()[depth] for r in rows))
            if k not in have:
                within = ", ".join(f"{lv} {v!r}" for lv, v in zip(_KEY_LEVELS[:depth], key[:depth]))
                return UnknownKeyError(
                    f"unknown {level} {k!r}{f' for {within}' if within else ''} (have: {_listing(have)})"
                )
            rows = [r for r in rows if r.key()[depth] == k]
        return UnknownKeyError(f"no result for {key}")  # not reached: every level matched a row

    def get(self, stage: str, joint_set: str | None = None, metric: str = "mpjpe", breakdown: str = "overall",
            group: str = "all") -> ResultRow | None:  # fmt: skip
        """The row of these keys, or None."""
        js = self._js(joint_set)  # None only when there are no rows
        return None if js is None else self._index.get((stage, js, metric, breakdown, group))

    def value(self, stage: str, joint_set: str | None = None, metric: str = "mpjpe", breakdown: str = "overall",
              group: str = "all") -> float:  # fmt: skip
        """The mean error in mm of one row (NaN where it was not finite).

        No such row raises :class:`~deepfuse.errors.UnknownKeyError` (a ``KeyError``) naming the
        first unknown level (stage, joint set, metric, breakdown or group) and the keys it has."""
        row = self.get(stage, joint_set, metric, breakdown, group)
        if row is None:
            raise self._unknown((stage, self._js(joint_set), metric, breakdown, group))
        return float("nan") if row.value is None else row.value

    def select(self, **equal: Any) -> list[ResultRow]:
        """Rows whose fields equal the given values, e.g. ``select(stage="stage2", breakdown="joint")``."""
        return [r for r in self.rows if all(getattr(r, k) == v for k, v in equal.items())]

    def groups(self, breakdown: str, stage: str | None = None, joint_set: str | None = None,
               metric: str = "mpjpe") -> dict[str, ResultRow]:  # fmt: skip
        """``{group: row}`` of one breakdown, in report order (default: the first stage); empty
        where there is no such breakdown."""
        if not self.rows:
            return {}
        st = self.stages[0] if stage is None else stage
        return {
            r.group: r for r in self.select(stage=st, joint_set=self._js(joint_set), metric=metric, breakdown=breakdown)
        }

    def breakdowns(self) -> list[str]:
        """The :data:`GROUP_KINDS` present, in report order."""
        present = {r.breakdown for r in self.rows}
        return [k for k in GROUP_KINDS if k in present]

    def with_meta(self, **entries: Any) -> Results:
        """A copy with ``meta`` entries added or replaced."""
        return Results(self.rows, {**self.meta, **entries})

    def to_dict(self) -> dict[str, Any]:
        """``{"meta": ..., "columns": RESULT_COLUMNS, "rows": [[...], ...]}`` (JSON-ready)."""
        return _jsonable({"meta": self.meta, "columns": list(RESULT_COLUMNS),
                          "rows": [[getattr(r, c) for c in RESULT_COLUMNS] for r in self.rows]})  # fmt: skip

    def to_json(self, indent: int | None = 2) -> str:
        """:meth:`to_dict` as JSON text (non-finite numbers are null)."""
        return json.dumps(self.to_dict(), indent=indent, allow_nan=False) + "\n"

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Results:
        """Inverse of :meth:`to_dict`; :class:`~deepfuse.errors.FormatError` (a ``ValueError``)
        naming the field or row for anything else."""
        return _results_from_dict(d)

    @classmethod
    def from_json(cls, text: str | bytes) -> Results:
        """Inverse of :meth:`to_json`; :class:`~deepfuse.errors.FormatError` (a ``ValueError``)
        for text that is not JSON (naming the line and column) or not a results table,
        :class:`~deepfuse.errors.DTypeError` for an argument that is not ``str`` or ``bytes``."""
        return _results_from_json(text)


_KEY_LEVELS = ("stage", "joint set", "metric", "breakdown", "group")


def _listing(keys: Iterable[Any], most: int = 40) -> str:
    """``'a', 'b', 'c'`` (at most ``most`` of them, then a count), or ``none``."""
    keys = list(keys)
    text = ", ".join(repr(k) for k in keys[:most])
    if len(keys) > most:
        text += f", ... ({len(keys)} in all)"
    return text or "none"


def _json_type(x: Any) -> str:
    """The JSON name of a decoded value's type (for messages)."""
    if x is None:
        return "null"
    if isinstance(x, bool):
        return "a boolean"
    if isinstance(x, (int, float)):
        return "a number"
    if isinstance(x, str):
        return "a string"
    if isinstance(x, Mapping):
        return "an object"
    if isinstance(x, (list, tuple)):
        return "an array"
    return type(x).__name__


def _results_from_dict(d: Any, path: Any = None) -> Results:
    """:class:`Results` of a decoded :meth:`Results.to_dict`; FormatError naming ``path`` (if any)
    and the field or row otherwise."""

    def bad(what: str) -> FormatError:
        return FormatError(f"not a deepfuse results table: {what}", path)

    if not isinstance(d, Mapping):
        raise bad(f"expected an object with 'meta', 'columns' and 'rows', got {_json_type(d)}")
    missing = [k for k in ("columns", "rows") if k not in d]
    if missing:
        raise bad(f"missing {' and '.join(map(repr, missing))} (expected columns {list(RESULT_COLUMNS)})")
    cols = d["columns"]
    if isinstance(cols, (str, bytes)) or not isinstance(cols, Sequence) or list(cols) != list(RESULT_COLUMNS):
        shown = list(cols) if isinstance(cols, Sequence) and not isinstance(cols, (str, bytes)) else _json_type(cols)
        raise bad(f"'columns' must be {list(RESULT_COLUMNS)}, got {shown}")
    meta = d.get("meta")
    if meta is not None and not isinstance(meta, Mapping):
        raise bad(f"'meta' must be an object, got {_json_type(meta)}")
    raw = d["rows"]
    if isinstance(raw, (str, bytes)) or not isinstance(raw, Sequence):
        raise bad(f"'rows' must be an array of rows, got {_json_type(raw)}")
    rows = []
    for i, r in enumerate(raw):
        if isinstance(r, (str, bytes)) or not isinstance(r, Sequence) or len(r) != len(RESULT_COLUMNS):
            got = f"{len(r)} values" if isinstance(r, Sequence) and not isinstance(r, (str, bytes)) else _json_type(r)
            raise bad(f"rows[{i}]: expected {len(RESULT_COLUMNS)} values ({', '.join(RESULT_COLUMNS)}), got {got}")
        for col, v in zip(RESULT_COLUMNS[:5], r[:5]):
            if not isinstance(v, str):
                raise bad(f"rows[{i}]: {col} must be a string, got {_json_type(v)}")
        v, n = r[5], r[6]
        if v is not None and (
            isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating))
        ):
            raise bad(f"rows[{i}]: value must be a number of mm or null, got {_json_type(v)}")
        count = None if isinstance(n, (bool, np.bool_)) else int_value(n)
        if count is None or count < 0:
            raise bad(f"rows[{i}]: count must be a non-negative integer, got {n!r}")
        rows.append(ResultRow(r[0], r[1], r[2], r[3], r[4], None if v is None else float(v), count))
    return Results(tuple(rows), dict(meta or {}))


def _results_from_json(text: Any, path: Any = None) -> Results:
    """:class:`Results` of JSON text (str or UTF-8 bytes); FormatError naming ``path`` (if any)
    and the line and column of a syntax error, or the field or row of a wrong value."""
    if isinstance(text, (bytes, bytearray, memoryview)):
        try:
            text = bytes(text).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise FormatError(f"not UTF-8 text ({exc})", path) from exc
    if not isinstance(text, str):
        raise DTypeError(f"Results.from_json: expected JSON text (str or bytes), got {type(text).__name__}")
    try:
        d = json.loads(text)
    except json.JSONDecodeError as exc:
        raise FormatError(
            f"not valid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})", path, exc.lineno
        ) from exc
    except RecursionError as exc:
        raise FormatError("not a deepfuse results table: JSON nested too deeply", path) from exc
    return _results_from_dict(d, path)


def _std(x: np.ndarray) -> float:
    """``x.std()`` of finite non-negative errors, exactly that up to 1e150 mm; larger ones are
    scaled by their maximum first so the squares do not overflow."""
    top = float(x.max(initial=0.0))
    if top <= 1e150 or not math.isfinite(top):
        return float(x.std())
    return top * float((x / top).std())


def _block_rows(stage: str, js: JointSet, metric: str, e: np.ndarray, group_index: dict) -> list[ResultRow]:
    """The rows of one (stage, joint set, metric) from its (N, J') per-joint errors."""
    fm = e.mean(axis=1)
    n = int(fm.size)
    rows = [ResultRow(stage, js.name, metric, "overall", "all", float(fm.mean()), n)]
    for stat, v in (("median", np.median(fm)), ("std", _std(fm)), ("max", fm.max())):
        rows.append(ResultRow(stage, js.name, metric, "frame_stats", stat, float(v), n))
    if "action" in group_index:
        means = [float(fm[ix].mean()) for ix in group_index["action"].values()]
        rows.append(ResultRow(stage, js.name, metric, "mean_of_actions", "all", float(np.mean(means)), len(means)))
    pj = e.mean(axis=0)
    rows += [ResultRow(stage, js.name, metric, "joint", name, float(v), n) for name, v in zip(js.names, pj)]
    for kind, groups in group_index.items():
        rows += [
            ResultRow(stage, js.name, metric, kind, g, float(fm[ix].mean()), int(ix.size)) for g, ix in groups.items()
        ]
    return rows


class Evaluator:
    """Accumulates predictions of named methods frame by frame and computes the breakdowns.

    Parameters
    ----------
    joint_sets : None (standard sets for the joint count, see :func:`default_joint_sets`), a
        sequence of :class:`JointSet`, or a mapping ``name -> indices``.
    dataset : ``"totalcapture"`` / ``"h36m"`` / None (guess from the joint count). Selects the
        default joint sets and, for TotalCapture, the default seen subjects S1-S3.
    joint_names : optional J names for the per-joint keys of custom or ``all`` joint sets.
    stride : keep only frames whose frame index is a multiple of ``stride`` (e.g. 64 for the
        Human3.6M test protocol). Recorded in the result.
    seen_subjects : subjects counted as "seen" (in the training set) where a frame's metadata has
        no ``seen`` field. ``"S1"``, ``"s1"`` and ``1`` are the same subject.
    root_joint : None for absolute errors (default) or a joint index: MPJPE is then computed on
        root-relative positions (both poses translated so that this joint is at the origin).
    grid_centre, camera_subset : defaults for frames whose metadata lacks them. A frame with no
        grid-centre mode is recorded as ``"unspecified"``.
    pa_scale : fit the scale in PA-MPJPE (True, the standard) or only rotation + translation.

    Frame metadata (:data:`META_FIELDS`): ``subject``, ``sequence``, ``action`` (default: the
    sequence without its take number, :func:`action_of`; with ``dataset="h36m"`` the canonical
    Human3.6M action, :func:`deepfuse.skeleton.action_of`, so ``"Photo 1"`` and ``"TakingPhoto"``
    are one action), ``frame`` (index within the sequence;
    default: a running count, see below), ``partial`` (bool: some joint outside some
    camera's image), ``seen`` (bool), ``camera_subset`` (name), ``grid_centre`` (``gt``/``hull``/
    ``previous``). Missing fields are allowed; a breakdown kind is reported only for frames that
    carry its fields.

    To compare camera subsets (or grid-centre modes) on the same frames, add the frames once per
    subset with its ``camera_subset`` name: the ``camera_subset`` breakdown is the comparison (the
    overall numbers then pool the subsets). The default frame counter runs separately per
    (subject, sequence, camera subset, grid-centre mode), so the stride picks the same frames.
    """

    def __init__(
        self,
        joint_sets: Any = None,
        *,
        dataset: str | None = None,
        joint_names: Sequence[str] | None = None,
        stride: int = 1,
        seen_subjects: Iterable[Any] | None = None,
        root_joint: int | None = None,
        grid_centre: str | None = None,
        camera_subset: str | None = None,
        pa_scale: bool = True,
    ) -> None:
        self.stride = as_int(stride, "stride", minimum=1)
        self.dataset = _norm_dataset(dataset)
        if joint_sets is not None and (
            isinstance(joint_sets, (str, bytes)) or not isinstance(joint_sets, (JointSet, Mapping, Iterable))
        ):
            raise DTypeError(
                f"joint_sets: expected None, a JointSet, a sequence of JointSet or a mapping name -> indices, "
                f"got {type(joint_sets).__name__}"
            )
        if seen_subjects is not None and (
            isinstance(seen_subjects, (str, bytes)) or not isinstance(seen_subjects, Iterable)
        ):
            raise DTypeError(
                f"seen_subjects: expected None or an iterable of subjects ('S1', 1, ...), "
                f"got {short_repr(seen_subjects)}"
            )
        self._joint_sets_spec = joint_sets
        self._joint_names = joint_names
        self.joint_sets: tuple[JointSet, ...] | None = None
        if seen_subjects is None and self.dataset == "totalcapture":
            seen_subjects = _TC_SEEN_SUBJECTS
        self.seen_subjects = None if seen_subjects is None else {subject_label(s) for s in seen_subjects}
        self.root_joint = None if root_joint is None else as_int(root_joint, "root_joint", minimum=0)
        for name, v in (("grid_centre", grid_centre), ("camera_subset", camera_subset)):
            if v is not None and not isinstance(v, str):  # a name: it labels rows and sorts with others
                raise ArgumentError(f"{name}: expected a name (str) or None, got {v!r}")
        self.default_grid_centre = grid_centre
        self.default_camera_subset = camera_subset
        self.pa_scale = _flag(pa_scale, "pa_scale")
        self.methods: tuple[str, ...] | None = None
        self._num_joints: int | None = None
        self._num_input = 0
        self._counters: dict[tuple, int] = {}
        self._meta: dict[str, list] = {f: [] for f in META_FIELDS}
        self._errors: dict[tuple[str, str, str], list[np.ndarray]] = {}

    # -- input ----------------------------------------------------------------------------------

    @property
    def num_frames(self) -> int:
        """Frames kept so far (after the stride)."""
        return len(self._meta["frame"])

    def _columns(self, meta: Any, n: int) -> dict[str, list]:
        cols: dict[str, list] = {f: [None] * n for f in META_FIELDS}
        if meta is None:
            return cols
        if isinstance(meta, Mapping):
            items = {}
            for k, v in meta.items():
                key = _META_ALIASES.get(k, k)
                if key not in META_FIELDS:
                    raise ArgumentError(f"meta: unknown field {k!r} (known: {', '.join(META_FIELDS)})")
                items[key] = v
            for key, v in items.items():
                if isinstance(v, (str, bytes)) or np.ndim(v) == 0:
                    cols[key] = [v.item() if isinstance(v, np.generic) else v] * n
                else:
                    vals = list(v.tolist() if isinstance(v, np.ndarray) else v)
                    if len(vals) != n:
                        raise ShapeError(f"meta[{key!r}]: expected {n} values (one per frame), got {len(vals)}")
                    cols[key] = vals
            return cols
        if isinstance(meta, (str, bytes)) or not isinstance(meta, Iterable):
            raise DTypeError(
                f"meta: expected a mapping field -> values or a sequence of per-frame records (or None), "
                f"got {short_repr(meta)}"
            )
        records = list(meta)
        if len(records) != n:
            raise ShapeError(f"meta: expected {n} per-frame records, got {len(records)}")
        for i, rec in enumerate(records):
            if not isinstance(rec, Mapping):
                raise DTypeError(f"meta[{i}]: expected a mapping of metadata fields, got {type(rec).__name__}")
            for k, v in rec.items():
                key = _META_ALIASES.get(k, k)
                if key not in META_FIELDS:
                    raise ArgumentError(f"meta[{i}]: unknown field {k!r} (known: {', '.join(META_FIELDS)})")
                cols[key][i] = v
        return cols

    def _check_inputs(self, predictions: Any, gt: Any) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """Validated ``({method: (N, J, 3)}, (N, J, 3))`` float64; fixes the methods and joint sets."""
        g = as_float_array(gt, "gt")
        if g.ndim == 2 and g.shape[-1] == 3:
            g = g[None]
        if g.ndim != 3 or g.shape[-1] != 3:
            raise ShapeError(f"gt: expected shape (N, J, 3), got {g.shape}")
        check_finite(g, "gt")
        nj = g.shape[1]
        if not isinstance(predictions, Mapping):
            predictions = {"prediction": predictions}
        if not predictions:
            raise ArgumentError("predictions: needs at least one method")
        preds: dict[str, np.ndarray] = {}
        for name, arr in predictions.items():
            p = as_float_array(arr, f"predictions[{name!r}]")
            if p.ndim == 2 and g.shape[0] == 1:
                p = p[None]
            if p.shape != g.shape:
                raise ShapeError(f"predictions[{name!r}]: expected shape {g.shape} like gt, got {p.shape}")
            check_finite(p, f"predictions[{name!r}]")
            preds[str(name)] = p
        if self.methods is None:
            self.methods = tuple(preds)
            self._num_joints = nj
            self.joint_sets = _resolve_joint_sets(self._joint_sets_spec, nj, self.dataset, self._joint_names)
            if self.root_joint is not None and not 0 <= self.root_joint < nj:
                raise ShapeError(f"root_joint: {self.root_joint} out of range for {nj} joints")
        else:
            if set(preds) != set(self.methods):
                raise ArgumentError(
                    f"predictions: methods {sorted(preds)} differ from earlier batches {sorted(self.methods)}"
                )
            if nj != self._num_joints:
                raise ShapeError(f"gt: {nj} joints, earlier batches had {self._num_joints}")
        return preds, g

    def _normalised_meta(self, cols: dict[str, list]) -> dict[str, list]:
        """Per-frame metadata with one spelling each (subjects ``"S<n>"``, bools, frame indices)."""
        subject = [None if v is None else subject_label(v) for v in cols["subject"]]
        sequence = [None if v is None else str(v) for v in cols["sequence"]]
        # Human3.6M spells two actions two ways ("Photo" / "TakingPhoto", "WalkDog" / "WalkingDog"):
        # one canonical name each, or the mean over actions would count them twice
        default_action = (lambda q: skeleton.action_of(q, "h36m")) if self.dataset == "h36m" else action_of
        action = [
            (str(a) if a is not None else (default_action(s) if s is not None else None))
            for a, s in zip(cols["action"], sequence)
        ]
        cams = [str(v) if v is not None else self.default_camera_subset for v in cols["camera_subset"]]
        grid = [str(v) if v is not None else (self.default_grid_centre or "unspecified") for v in cols["grid_centre"]]
        frame: list[int] = []
        for i, f in enumerate(cols["frame"]):
            key = (subject[i], sequence[i], cams[i], grid[i])
            if f is None:
                f = self._counters.get(key, 0)
            else:
                fi = int_value(f)
                if fi is None:
                    raise ArgumentError(f"meta['frame']: expected an integer frame index, got {f!r}")
                f = fi
            self._counters[key] = f + 1
            frame.append(f)
        partial = [_to_bool(v, "partial") for v in cols["partial"]]
        seen = [_to_bool(v, "seen") for v in cols["seen"]]
        if self.seen_subjects is not None:
            seen = [
                (sv if sv is not None else (None if s is None else s in self.seen_subjects))
                for sv, s in zip(seen, subject)
            ]
        return {"subject": subject, "sequence": sequence, "action": action, "frame": frame, "partial": partial,
                "seen": seen, "camera_subset": cams, "grid_centre": grid}  # fmt: skip

    def add(self, predictions: Any, gt: Any, meta: Any = None) -> int:
        """Add N frames.

        predictions : mapping ``method name -> (N, J, 3)`` mm (e.g. ``"stage1"``,
            ``"stage2_vision"``, ``"stage2_fusion"``), or one (N, J, 3) array (method
            ``"prediction"``). Every call must give the same methods.
        gt : (N, J, 3) mm ground truth.
        meta : per-frame metadata: a mapping ``field -> scalar (broadcast) or N values``, or a
            sequence of N mappings (one per frame). See the class docstring for the fields.
        Returns the number of frames kept after the stride.
        """
        preds, g = self._check_inputs(predictions, gt)
        cols = self._normalised_meta(self._columns(meta, g.shape[0]))
        self._num_input += g.shape[0]
        idx = np.flatnonzero(np.array([f % self.stride == 0 for f in cols["frame"]], dtype=bool))
        for name, vals in cols.items():
            self._meta[name].extend(vals[i] for i in idx)
        if idx.size == 0:
            return 0
        g = g[idx]
        r = self.root_joint
        g_rel = g - g[:, r : r + 1] if r is not None else g
        assert self.joint_sets is not None
        for name, p in preds.items():
            p = p[idx]
            p_rel = p - p[:, r : r + 1] if r is not None else p
            for js in self.joint_sets:
                sel = list(js.indices)
                e = _distance(p_rel[:, sel], g_rel[:, sel])
                self._errors.setdefault((name, js.name, "mpjpe"), []).append(e.astype(np.float64))
                e_pa = pa_mpjpe(p[:, sel], g[:, sel], scale=self.pa_scale)
                self._errors.setdefault((name, js.name, "pa_mpjpe"), []).append(e_pa)
        return int(idx.size)

    def add_records(self, records: Iterable[Mapping[str, Any]]) -> int:
        """Add frames given one record per frame.

        Each record holds ``"gt"`` (J, 3) mm, ``"predictions"`` (mapping method -> (J, 3) mm)
        and any of the metadata fields. Returns the number of frames kept after the stride.
        """
        recs = list(records)
        if not recs:
            return 0
        gts, meta = [], []
        preds: dict[str, list] = {}
        for i, r in enumerate(recs):
            if "gt" not in r or "predictions" not in r:
                raise ArgumentError(f"records[{i}]: needs 'gt' and 'predictions'")
            gts.append(as_float_array(r["gt"], f"records[{i}]['gt']"))
            if i == 0:
                preds = {str(k): [] for k in r["predictions"]}
            if set(map(str, r["predictions"])) != set(preds):
                raise ArgumentError(f"records[{i}]: methods {sorted(r['predictions'])} differ from records[0]")
            for k, v in r["predictions"].items():
                preds[str(k)].append(as_float_array(v, f"records[{i}]['predictions'][{k!r}]"))
            meta.append({k: v for k, v in r.items() if k not in ("gt", "predictions")})
        shapes = {a.shape for a in gts}
        if len(shapes) != 1:
            raise ShapeError(f"records: ground-truth shapes differ: {sorted(shapes)}")
        try:
            stacked = {k: np.stack(v) for k, v in preds.items()}
        except ValueError as exc:
            raise ShapeError(f"records: prediction shapes differ ({exc})") from exc
        return self.add(stacked, np.stack(gts), meta)

    # -- access ---------------------------------------------------------------------------------

    def _check_ready(self) -> None:
        if self.methods is None or self.num_frames == 0:
            raise ArgumentError("Evaluator: no frames to evaluate (nothing added, or the stride dropped all)")

    def _joint_set(self, joint_set: str | None) -> JointSet:
        assert self.joint_sets is not None
        if joint_set is None:
            return self.joint_sets[0]
        for js in self.joint_sets:
            if js.name == joint_set:
                return js
        raise UnknownKeyError(
            f"unknown joint set {joint_set!r}: not evaluated (have: {_listing(j.name for j in self.joint_sets)})"
        )

    def joint_errors(self, method: str, metric: str = "mpjpe", joint_set: str | None = None) -> np.ndarray:
        """Per-frame per-joint errors (N_kept, J_set) mm of one method, metric and joint set.

        An unknown method, metric or joint set raises :class:`~deepfuse.errors.UnknownKeyError`
        (a ``KeyError``) naming it and listing those evaluated."""
        self._check_ready()
        if metric not in METRICS:
            raise UnknownKeyError(f"unknown metric {metric!r} (have: {_listing(METRICS)})")
        if method not in (self.methods or ()):
            raise UnknownKeyError(f"unknown method {method!r}: not evaluated (have: {_listing(self.methods or ())})")
        js = self._joint_set(joint_set)
        chunks = self._errors[(method, js.name, metric)]
        if len(chunks) > 1:  # consolidate once
            self._errors[(method, js.name, metric)] = chunks = [np.concatenate(chunks)]
        return chunks[0]

    def frame_errors(self, method: str, metric: str = "mpjpe", joint_set: str | None = None) -> np.ndarray:
        """Per-frame error (N_kept,) mm: mean over the joints of the joint set (first set by default)."""
        return self.joint_errors(method, metric, joint_set).mean(axis=1)

    def frame_meta(self) -> dict[str, np.ndarray]:
        """Metadata of the kept frames, one (N_kept,) array per field of :data:`META_FIELDS`
        (object arrays; missing values are None)."""
        out = {}
        for k, v in self._meta.items():
            a = np.empty(len(v), dtype=object)
            a[:] = v
            out[k] = a
        return out

    def _group_labels(self) -> dict[str, list[str | None]]:
        m = self._meta
        labels: dict[str, list[str | None]] = {
            "sequence": m["sequence"],
            "action": m["action"],
            "subject": m["subject"],
            "seen": [None if s is None else ("seen" if s else "unseen") for s in m["seen"]],
            "partial": [None if p is None else ("partial" if p else "full") for p in m["partial"]],
            "camera_subset": m["camera_subset"],
            "grid_centre": m["grid_centre"],
        }
        labels["seen_action"] = [
            None if (s is None or a is None) else f"{s}/{a}" for s, a in zip(labels["seen"], m["action"])
        ]
        return labels

    def _group_index(self) -> dict[str, dict[str, np.ndarray]]:
        """``{kind: {group: frame indices}}`` of the breakdown kinds the metadata carries."""
        labels = self._group_labels()
        group_index: dict[str, dict[str, np.ndarray]] = {}
        for kind in GROUP_KINDS:
            lab = labels[kind]
            known = [x for x in lab if x is not None]
            if not known:
                continue
            arr = np.array([x if x is not None else "\0" for x in lab], dtype=object)
            group_index[kind] = {gname: np.flatnonzero(arr == gname) for gname in _order(kind, set(known))}
        return group_index

    def result(self) -> Results:
        """The :class:`Results` table of every method x joint set x metric x breakdown."""
        self._check_ready()
        assert self.methods is not None and self.joint_sets is not None
        group_index = self._group_index()
        modes = sorted(set(self._meta["grid_centre"]))
        meta = {
            "units": "mm",
            "num_frames": self.num_frames,
            "num_frames_input": self._num_input,
            "stride": self.stride,
            "grid_centre": modes[0] if len(modes) == 1 else "mixed(" + ",".join(modes) + ")",
            "grid_centre_modes": modes,
            "camera_subsets": sorted({c for c in self._meta["camera_subset"] if c is not None}, key=_natural_key),
            "methods": list(self.methods),
            "metrics": list(METRICS),
            "dataset": self.dataset,
            "root_joint": self.root_joint,
            "pa_scale": self.pa_scale,
            "pa_alignment": _PA_DOC,
            "joint_sets": {js.name: js.to_dict() for js in self.joint_sets},
            "group_kinds": list(group_index),
        }
        rows: list[ResultRow] = []
        for method in self.methods:
            for js in self.joint_sets:
                for metric in METRICS:
                    rows += _block_rows(method, js, metric, self.joint_errors(method, metric, js.name), group_index)
        return Results(tuple(rows), meta)


def evaluate_predictions(
    predictions: Any,
    gt: Any,
    meta: Any = None,
    joint_sets: Any = None,
    **options: Any,
) -> Results:
    """One-call evaluation: ``Evaluator(joint_sets, **options).add(predictions, gt, meta)`` and
    return its :meth:`~Evaluator.result`.

    predictions : mapping ``method -> (N, J, 3)`` mm; gt : (N, J, 3) mm; meta : per-frame
    metadata (see :class:`Evaluator`); options : ``dataset``, ``joint_names``, ``stride``,
    ``seen_subjects``, ``root_joint``, ``grid_centre``, ``camera_subset``, ``pa_scale``.
    """
    ev = Evaluator(joint_sets, **options)
    ev.add(predictions, gt, meta)
    return ev.result()


# ------------------------------------------------------------------------------------------------
# Output files
# ------------------------------------------------------------------------------------------------


def _jsonable(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.bool_, bool)):
        return bool(x)
    if isinstance(x, (np.integer, int)):
        return int(x)
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if math.isfinite(v) else None
    if x is None or isinstance(x, str):
        return x
    raise DTypeError(f"not JSON-serialisable: {type(x).__name__}")


def write_json(results: Results, path: str | os.PathLike) -> Path:
    """Write :meth:`Results.to_json` to ``path`` atomically (non-finite numbers become null)."""
    _check_results(results, "write_json")
    return atomic_write_bytes(path, results.to_json().encode("utf-8"))


def read_json(path: str | os.PathLike) -> Results:
    """Read a file written by :func:`write_json`; :class:`~deepfuse.errors.FormatError` naming
    the file for anything else, :class:`~deepfuse.errors.MissingInputError` (a
    ``FileNotFoundError``) for a missing file or a folder, :class:`~deepfuse.errors.DTypeError`
    for a ``path`` that is no path (an int is never taken for a file descriptor)."""
    path = existing_file(path, "results file")
    with open(path, "rb") as fh:
        data = fh.read()
    return _results_from_json(data, path)


def result_rows(results: Results) -> list[dict[str, Any]]:
    """The rows as dicts with keys :data:`RESULT_COLUMNS` (what :func:`write_csv` writes)."""
    _check_results(results, "result_rows")
    return [{c: getattr(r, c) for c in RESULT_COLUMNS} for r in results.rows]


def write_csv(results: Results, path: str | os.PathLike) -> Path:
    """Write the rows as CSV with header :data:`RESULT_COLUMNS`, atomically."""
    _check_results(results, "write_csv")
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(RESULT_COLUMNS), lineterminator="\n")
    w.writeheader()
    for r in result_rows(results):
        v = r["value"]
        w.writerow({**r, "value": repr(float(v)) if v is not None else ""})
    return atomic_write_bytes(path, buf.getvalue().encode("utf-8"))


def read_csv(path: str | os.PathLike) -> list[dict[str, Any]]:
    """Read a CSV written by :func:`write_csv` back into rows (``value`` float, ``count`` int);
    :class:`~deepfuse.errors.FormatError` naming the file (and line) for anything else; a missing
    file, a folder or a ``path`` that is no path as for :func:`read_json`."""
    path = existing_file(path, "results CSV")
    with open(path, "rb") as fh:
        data = fh.read()
    try:
        reader = csv.DictReader(io.StringIO(data.decode("utf-8"), newline=""))
        if not set(RESULT_COLUMNS) <= set(reader.fieldnames or []):
            raise FormatError(f"expected the columns {list(RESULT_COLUMNS)}, got {reader.fieldnames}", path, 1)
        rows = list(reader)
    except (UnicodeDecodeError, csv.Error) as exc:
        raise FormatError(f"not a deepfuse results CSV ({exc})", path) from exc
    for line, r in enumerate(rows, start=2):
        try:
            r["value"] = float(r["value"]) if r["value"] != "" else None
            r["count"] = int(r["count"])
        except (TypeError, ValueError) as exc:
            raise FormatError(f"bad value or count ({exc})", path, line) from exc
    return rows


def _md_table(header: list[str], rows: list[list[str]], text_cols: int = 1) -> str:
    rule = "|" + "|".join("---" if i < text_cols else "---:" for i in range(len(header))) + "|"
    lines = ["| " + " | ".join(header) + " |", rule]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _fmt(row: ResultRow | None, precision: int) -> str:
    return "-" if row is None or row.value is None else f"{row.value:.{precision}f}"


def _header_line(meta: Mapping[str, Any]) -> str:
    line = (
        f"Grid centre: **{meta.get('grid_centre', 'unspecified')}** · stride: {meta.get('stride', 1)}"
        f" · frames: {meta.get('num_frames', '?')} · errors in mm"
    )
    if meta.get("root_joint") is not None:
        line += f" · MPJPE root-relative (joint {meta['root_joint']})"
    if meta.get("camera_subsets"):
        line += " · cameras: " + ", ".join(meta["camera_subsets"])
    return line


def _overall_tables(res: Results, precision: int) -> list[str]:
    sets, stages = res.joint_sets, res.stages
    header = ["method"] + [f"{_METRIC_LABEL.get(mt, mt)} {js}" for js in sets for mt in METRICS]
    out = []
    for title, bd in (("Overall", "overall"), ("Mean over actions (unweighted)", "mean_of_actions")):
        rows = [[m] + [_fmt(res.get(m, js, mt, bd), precision) for js in sets for mt in METRICS] for m in stages]
        if bd == "overall" or any(c != "-" for r in rows for c in r[1:]):
            out += ["", f"### {title}", "", _md_table(header, rows)]
    return out


def format_table(
    results: Results,
    *,
    joint_sets: Sequence[str] | None = None,
    metrics: Sequence[str] | None = None,
    groups: bool = True,
    per_joint: bool = False,
    precision: int = 1,
) -> str:
    """Markdown report of :class:`Results`, errors in mm.

    A header line (grid-centre mode, stride, frame count); an overall table (one row per method,
    one column per joint set x metric); the mean over actions where actions are known; then one
    table per breakdown kind that has more than one group (rows: method x metric x joint set,
    columns: the groups with their frame counts); with ``per_joint=True`` one table per joint set
    (rows: joints, columns: method x metric).

    joint_sets, metrics : restrict the breakdown and per-joint tables (default: all); the overall
    table always lists every joint set and metric. groups, per_joint : bools (Python or numpy;
    anything else is a :class:`~deepfuse.errors.DTypeError`). precision : decimals, an integer
    in 0..20.
    """
    _check_results(results, "format_table")
    groups = _flag(groups, "groups")
    per_joint = _flag(per_joint, "per_joint")
    try:
        precision = check_int(precision, "precision", 0, 20)
    except DTypeError as exc:  # a wrong type too is an ArgumentError here, as it always was
        raise ArgumentError(str(exc)) from None
    stages = results.stages
    sets = list(joint_sets) if joint_sets is not None else results.joint_sets
    mets = list(metrics) if metrics is not None else list(METRICS)
    out = [_header_line(results.meta), *_overall_tables(results, precision)]
    if groups and sets and mets:
        for kind in results.breakdowns():
            gr = results.groups(kind, stages[0], sets[0], mets[0])
            if len(gr) < 2:
                continue
            header_g = ["method", "metric", "joints"] + [f"{g} (n={r.count})" for g, r in gr.items()]
            rows = [[m, _METRIC_LABEL.get(mt, mt), js] + [_fmt(results.get(m, js, mt, kind, g), precision) for g in gr]
                    for m in stages for mt in mets for js in sets]  # fmt: skip
            out += ["", f"### By {kind.replace('_', ' ')}", "", _md_table(header_g, rows, 3)]
    if per_joint:
        for js in sets:
            names = list(results.groups("joint", stages[0], js, mets[0]))
            header_j = ["joint"] + [f"{m} {_METRIC_LABEL.get(mt, mt)}" for m in stages for mt in mets]
            rows = [[name] + [_fmt(results.get(m, js, mt, "joint", name), precision) for m in stages for mt in mets]
                    for name in names]  # fmt: skip
            out += ["", f"### Per joint, {js}", "", _md_table(header_j, rows)]
    return "\n".join(out) + "\n"
