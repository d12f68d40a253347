"""Human3.6M protocols 1 and 2: which frames each split holds, and the per-action table (docs/data.md).

Protocols (:data:`deepfuse.data.h36m.PROTOCOLS`):

* **Protocol 1**: train S1, S5, S6, S7, S8, S9; test S11; **PA-MPJPE** (per-frame similarity
  alignment of the prediction to the ground truth, :func:`deepfuse.metrics.pa_mpjpe`).
* **Protocol 2**: train S1, S5, S6, S7, S8; test S9, S11; **MPJPE**.

Both train on every 5th frame of each trial and test on every 64th (frames 0, 64, 128, ... of
each trial, counted from 0), as the DeepFuse paper and its released code did.

Split names used by ``deepfuse convert --split``, the training config (``data.train_sequences``
/ ``data.val_sequences``) and evaluation: ``p1_train``, ``p1_val``, ``p1_test``, ``p2_train``,
``p2_val``, ``p2_test``. ``*_train`` is the protocol's training subjects, frames before the
held-out end of each trial (:func:`deepfuse.data.totalcapture.holdout_bounds`: the last 10 %
after a gap), every 5th frame; ``*_val`` the held-out end of the same trials, every 5th frame
(validation is carved from the training subjects and never touches the test subjects);
``*_test`` the test subjects, every 64th frame, whole trials.

Per-action table (:func:`protocol_table`): each action's value is the mean error over all test
frames of that action (both sub-actions, and for protocol 2 both subjects, pooled frame by frame,
as the authors' ``statistics.py`` pools them); ``mean_of_actions`` is the unweighted mean of the 15
action values (the "Average" of the paper's Table 2) and ``all_frames`` the mean over every frame.
Damaged trials (:data:`deepfuse.data.h36m.DAMAGED_SEQUENCES`: S9 Greeting-2, SittingDown-2,
Waiting-1) are included by default, as in the paper's table; ``exclude_damaged=True`` leaves
them out. Errors are in absolute world coordinates by default (``root_relative=False``: DeepFuse
predicts positions in the world, and the authors' script compares them so); ``root_relative=True``
subtracts each pose's hip (joint 0 of the 17) from prediction and ground truth first. PA-MPJPE
does not depend on that choice (the alignment removes any translation).

Conditions (:func:`tables_from_predictions`): ``deepfuse evaluate`` predicts every frame once per
*condition*, a grid-centring mode with a camera subset (:func:`deepfuse.evaluation.conditions`),
and a protocol table never pools two of them. With one condition the tables are keyed
``"p1/h36m17"``, ``"p2/h36m14"``, ... as always; with several each condition gets its own tables,
keyed ``"<condition>/p1/h36m17"`` (``"gt/p1/h36m17"``, ``"hull, cameras odd/p2/h36m14"``: the
condition's name as evaluation spells it, then protocol and joint set), each table naming its
``condition``, ``grid_centre``, ``camera_subset`` and ``subset_cameras``;
:func:`tables_by_condition` regroups them per condition and :func:`format_tables` prints one
block per condition.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeGuard

import numpy as np

from ._validate import as_bool, as_float_array, as_int, as_int_array, as_path, check_finite, int_value
from .data.h36m import DAMAGED_SEQUENCES, PROTOCOLS, TEST_STRIDE, TRAIN_STRIDE
from .errors import AllocationError, ArgumentError, EmptySelectionError, ShapeError
from .sample import subject_id

__all__ = [
    "SPLITS",
    "PROTOCOL_METRICS",
    "parse_split",
    "is_split",
    "is_test_split",
    "convert_frames",
    "split_frame_mask",
    "is_damaged",
    "ProtocolTable",
    "protocol_table",
    "protocol_tables",
    "format_tables",
    "tables_by_condition",
    "tables_from_predictions",
    "evaluate_protocols",
]

#: The split names of this module (see the module docstring).
SPLITS: tuple[str, ...] = ("p1_train", "p1_val", "p1_test", "p2_train", "p2_val", "p2_test")
#: Metric of each protocol.
PROTOCOL_METRICS: dict[int, str] = {1: "pa_mpjpe", 2: "mpjpe"}

_SPLIT_RE = re.compile(r"\s*(?:p|protocol)\s*[-_ ]?([12])\s*[-_ ]\s*(train|val|test)\s*")


#: The joint sets of the per-action tables.
_JOINT_SETS: tuple[str, ...] = ("h36m17", "h36m14")


# --- argument checks (messages name the argument) ------------------------------------------------
def _protocol(p: Any, name: str = "protocol") -> int:
    v = int_value(p)
    if v is None or v not in PROTOCOLS:
        raise ArgumentError(f"{name}: expected 1 or 2, got {p!r}")
    return v


def _items(x: Any, name: str, what: str) -> list:
    """The items of a sequence (not a string; a 0-d array is no sequence); else ArgumentError."""
    if not isinstance(x, (str, bytes)):
        try:
            return list(x)
        except TypeError:
            pass
    raise ArgumentError(f"{name}: expected {what}, got {x!r}")


def _protocols(ps: Any, name: str = "protocols") -> tuple[int, ...]:
    """A sequence of protocol numbers (a lone number is one protocol) as a tuple of ints."""
    items = [ps] if int_value(ps) is not None else _items(ps, name, "a sequence of protocol numbers (1, 2)")
    return tuple(_protocol(p, f"{name}[{i}]") for i, p in enumerate(items))


def _joint_set(js: Any, name: str = "joints") -> str:
    k = js.strip().lower() if isinstance(js, str) else None
    if k not in _JOINT_SETS:
        raise ArgumentError(f"{name}: expected 'h36m17' or 'h36m14', got {js!r}")
    return k


def _joint_sets(jss: Any, name: str = "joints") -> tuple[str, ...]:
    """A sequence of joint-set names (a lone name is one set) as a tuple of canonical names."""
    items = [jss] if isinstance(jss, str) else _items(jss, name, "a sequence of joint sets ('h36m17', 'h36m14')")
    return tuple(_joint_set(js, f"{name}[{i}]") for i, js in enumerate(items))


def _subjects(x: Any, name: str = "subjects") -> np.ndarray:
    """(N,) int64 subject ids from ints (``11``) or labels (``"S11"``, as ``predictions.npz`` holds)."""
    try:
        kind = np.asarray(x).dtype.kind
    except Exception:  # ragged: as_float_array names it
        kind = "f"
    if kind not in "USO":
        return as_int_array(x, name)
    flat = np.asarray(x).reshape(-1).tolist()
    out = np.empty(len(flat), dtype=np.int64)
    for i, v in enumerate(flat):
        try:
            out[i] = subject_id(v)
        except ArgumentError:
            raise ArgumentError(f"{name}[{i}]: expected a subject id (11 or 'S11'), got {v!r}") from None
    return out


def parse_split(name: Any) -> tuple[int, str]:
    """``"p1_test"`` (also ``"protocol1-test"``) -> ``(1, "test")``; ArgumentError for anything else."""
    m = _SPLIT_RE.fullmatch(str(name).lower()) if isinstance(name, str) else None
    if m is None:
        raise ArgumentError(f"split: expected one of {', '.join(SPLITS)}, got {name!r}")
    return int(m.group(1)), m.group(2)


def is_split(name: Any) -> TypeGuard[str]:
    """Whether ``name`` is one of the Human3.6M protocol split names."""
    return isinstance(name, str) and _SPLIT_RE.fullmatch(name.lower()) is not None


def is_test_split(name: Any) -> bool:
    """Whether ``name`` is a protocol test split (``p1_test``, ``p2_test``)."""
    return is_split(name) and parse_split(name)[1] == "test"


def convert_frames(
    subject: Any, num_frames: int, stride: int | None = None, protocols: Sequence[int] = (1, 2)
) -> np.ndarray:
    """Frames of one trial that ``deepfuse convert`` stores: every ``stride``-th from 0 if given,
    else the union of what the ``protocols`` need of this subject (every 5th frame where it
    trains, every 64th where it is tested; S9 trains in protocol 1 and is tested in protocol 2, so
    it gets both). Subjects in no protocol (none has public data) get every 5th frame.
    Returns sorted int64 frame numbers. Raises ArgumentError for a negative or fractional
    ``num_frames``, a ``stride`` < 1, an unknown subject or protocol."""
    n = as_int(num_frames, "num_frames", minimum=0)
    step = None if stride is None else as_int(stride, "stride", minimum=1)
    s = subject_id(subject)
    ps = _protocols(protocols)
    try:
        if step is not None:
            return np.arange(0, n, step, dtype=np.int64)
        keep = np.zeros(n, dtype=bool)
        f = np.arange(n)
        for p in ps:
            proto = PROTOCOLS[p]
            if s in proto.train:
                keep |= f % proto.train_stride == 0
            if s in proto.test:
                keep |= f % proto.test_stride == 0
        if not keep.any() and n:
            keep = f % TRAIN_STRIDE == 0
        return np.flatnonzero(keep).astype(np.int64)
    except (ValueError, MemoryError) as exc:  # numpy's "array is too big" / "maximum dimension"
        raise AllocationError(f"num_frames: {num_frames!r} frames do not fit in memory ({exc})") from exc


def split_frame_mask(split: str, subjects: Any, frames: Any, num_frames: Any) -> np.ndarray:
    """(N,) bool: which frames a protocol split keeps (see the module docstring).

    subjects, frames, num_frames : (N,) per frame: subject id (``11`` or ``"S11"``), 0-based frame
    in its trial, and the trial's length (one number for all: a scalar); frames at or past the
    hold-out bound go to ``*_val``. Raises ShapeError (lengths differ), ArgumentError (negative or
    fractional frame numbers, a frame at or past its trial's end, an unknown split)."""
    from .data.totalcapture import holdout_bounds

    p, part = parse_split(split)
    proto = PROTOCOLS[p]
    s = _subjects(subjects)
    f = as_int_array(frames, "frames")
    n = as_int_array(num_frames, "num_frames")
    if s.size != f.size or n.size not in (1, f.size) or (n.size == 1 and np.ndim(num_frames) > 1):
        raise ShapeError(
            f"subjects, frames, num_frames: expected (N,) each (num_frames may be one number), got "
            f"{np.shape(subjects)}, {np.shape(frames)} and {np.shape(num_frames)}"
        )
    n = np.broadcast_to(n, f.shape)
    past = np.flatnonzero(f >= n)
    if past.size:
        i = int(past[0])
        raise ArgumentError(f"frames[{i}]: frame {int(f[i])} is past the end of its trial ({int(n[i])} frames)")
    if part == "test":
        return np.isin(s, proto.test) & (f % proto.test_stride == 0)
    bounds = {int(k): holdout_bounds(int(k)) for k in np.unique(n)}
    fit_stop = np.array([bounds[int(k)][0] for k in n], dtype=np.int64)
    val_start = np.array([bounds[int(k)][1] for k in n], dtype=np.int64)
    held = f < fit_stop if part == "train" else f >= val_start
    return np.isin(s, proto.train) & (f % proto.train_stride == 0) & held


def is_damaged(subject: Any, sequence: str) -> bool:
    """Whether a trial (original file name) has damaged ground truth (:data:`DAMAGED_SEQUENCES`)."""
    return str(sequence) in DAMAGED_SEQUENCES.get(subject_id(subject), {})


# ------------------------------------------------------------------------------------------------
# The per-action table
# ------------------------------------------------------------------------------------------------


@dataclass
class ProtocolTable:
    """One protocol's result for one method.

    protocol : 1 or 2; metric : ``"pa_mpjpe"`` or ``"mpjpe"``; subjects : the test subjects;
    actions : ``{action: (mean error mm, frames)}`` in :data:`deepfuse.skeleton.H36M_ACTIONS`
    order (actions without frames left out); mean_of_actions : unweighted mean of the action
    values (mm); all_frames : mean over every frame (mm); num_frames; root_relative;
    exclude_damaged; joints : the joint set's name (``"h36m17"`` / ``"h36m14"``).

    condition : the evaluation condition the frames come from (:func:`tables_from_predictions`
    with several grid-centring modes or camera subsets: ``"gt"``, ``"hull, cameras odd"``), with
    its grid_centre, camera_subset and subset_cameras (the subset's camera numbers, ``"all"``, or
    None where not recorded); all None for a table of a single condition.
    """

    protocol: int
    metric: str
    subjects: tuple[int, ...]
    actions: dict[str, tuple[float, int]] = field(default_factory=dict)
    mean_of_actions: float = math.nan
    all_frames: float = math.nan
    num_frames: int = 0
    root_relative: bool = False
    exclude_damaged: bool = False
    joints: str = "h36m17"
    condition: str | None = None
    grid_centre: str | None = None
    camera_subset: str | None = None
    subset_cameras: list[int] | str | None = None

    def to_dict(self) -> dict[str, Any]:
        """Dict of the fields (errors in mm, NaN where no frame was evaluated), subjects spelled ``"S9"``, each action as
        ``{"value": mean error mm, "count": frames}``; ``condition``, ``grid_centre``, ``camera_subset`` and
        ``subset_cameras`` only for a table of one of several conditions (a single condition's dict is as it was)."""
        out = {
            "protocol": self.protocol, "metric": self.metric, "subjects": [f"S{s}" for s in self.subjects],
            "actions": {a: {"value": v, "count": n} for a, (v, n) in self.actions.items()},
            "mean_of_actions": self.mean_of_actions, "all_frames": self.all_frames, "num_frames": self.num_frames,
            "root_relative": self.root_relative, "exclude_damaged": self.exclude_damaged, "joints": self.joints,
        }  # fmt: skip
        if self.condition is not None:
            out.update(condition=self.condition, grid_centre=self.grid_centre, camera_subset=self.camera_subset,
                       subset_cameras=self.subset_cameras)  # fmt: skip
        return out


def _frame_errors(pred: np.ndarray, gt: np.ndarray, metric: str, root_relative: bool, cols: list[int]) -> np.ndarray:
    """(N,) mean error (mm) over the joints ``cols`` of (N, 17, 3) poses; ``root_relative``
    subtracts the hip (joint 0 of the 17) first, also for the 14, which do not hold it."""
    from .metrics import mpjpe, pa_mpjpe

    if root_relative:
        pred = pred - pred[:, :1]
        gt = gt - gt[:, :1]
    pred, gt = pred[:, cols], gt[:, cols]
    e = pa_mpjpe(pred, gt) if metric == "pa_mpjpe" else mpjpe(pred, gt)
    return np.asarray(e, dtype=np.float64).reshape(len(gt), -1).mean(axis=1)


def _joint_columns(joints: str, nj: int) -> list[int]:
    from .skeleton import H36M_14_IN_17

    if nj != 17:
        raise ShapeError(f"protocol_table: expected 17 Human3.6M joints per pose, got {nj}")
    return list(range(17)) if joints == "h36m17" else list(H36M_14_IN_17)


def protocol_table(
    pred: Any,
    gt: Any,
    subjects: Any,
    sequences: Sequence[str],
    frames: Any,
    protocol: int,
    *,
    exclude_damaged: bool = False,
    root_relative: bool = False,
    joints: str = "h36m17",
) -> ProtocolTable:
    """The per-action table of one protocol from per-frame predictions.

    pred, gt : (N, 17, 3) world mm (the 17 Human3.6M joints); subjects, frames : (N,) ints
    (subjects also as ``"S11"``); sequences : N original trial names (``"Photo 1"``). Frames
    outside the protocol's test split (other subjects, frames not a multiple of 64) are ignored,
    NaN in them too. See the module docstring for the options and how the values are pooled.
    No test frame gives an empty table (``num_frames`` 0, NaN means). Raises ShapeError,
    DTypeError, NonFiniteError (a test frame's pose) and ArgumentError (an unknown protocol or
    joint set, a test frame whose trial name is no Human3.6M action, frame numbers that are
    negative or fractional).
    """
    from .skeleton import H36M_ACTIONS, action_of

    p = _protocol(protocol)
    joints = _joint_set(joints)
    root_relative = as_bool(root_relative, "root_relative")
    exclude_damaged = as_bool(exclude_damaged, "exclude_damaged")
    pr, g = as_float_array(pred, "pred"), as_float_array(gt, "gt")
    if pr.shape != g.shape or pr.ndim != 3 or pr.shape[-1] != 3:
        raise ShapeError(f"protocol_table: pred and gt must both be (N, 17, 3), got {pr.shape} and {g.shape}")
    cols = _joint_columns(joints, pr.shape[1])
    subj = _subjects(subjects)
    fr = as_int_array(frames, "frames")
    seqs = [str(q) for q in _items(sequences, "sequences", "N trial names")]
    if not (subj.size == fr.size == len(seqs) == len(g)):
        raise ShapeError("protocol_table: subjects, sequences and frames need one entry per pose")
    proto = PROTOCOLS[p]
    keep = split_frame_mask(f"p{p}_test", subj, fr, fr + 1)
    if exclude_damaged:
        keep &= ~np.array([is_damaged(s, q) for s, q in zip(subj.tolist(), seqs)], dtype=bool)
    idx = np.flatnonzero(keep)
    metric = PROTOCOL_METRICS[p]
    out = ProtocolTable(p, metric, tuple(proto.test), root_relative=root_relative,
                        exclude_damaged=exclude_damaged, joints=joints)  # fmt: skip
    if idx.size == 0:
        return out
    for name, a in (("pred", pr), ("gt", g)):
        fin = np.isfinite(a[idx]).all(axis=(1, 2))
        if not fin.all():
            i = int(idx[np.argmin(fin)])
            check_finite(a[i], f"{name}[{i}] (S{subj[i]} {seqs[i]!r} frame {fr[i]})")
    acts = np.array([action_of(seqs[i], "h36m") for i in idx])
    unknown = np.flatnonzero(~np.isin(acts, H36M_ACTIONS))
    if unknown.size:
        i = int(idx[unknown[0]])
        raise ArgumentError(
            f"sequences[{i}]: {seqs[i]!r} (a test frame of S{subj[i]}) names no Human3.6M action; "
            f"expected a trial of one of {', '.join(H36M_ACTIONS)}"
        )
    err = _frame_errors(pr[idx], g[idx], metric, root_relative, cols)
    for act in H36M_ACTIONS:
        m = acts == act
        if m.any():
            out.actions[act] = (float(err[m].mean()), int(m.sum()))
    out.mean_of_actions = float(np.mean([v for v, _ in out.actions.values()]))
    out.all_frames = float(err.mean())
    out.num_frames = int(idx.size)
    return out


def protocol_tables(
    predictions: Mapping[str, Any],
    gt: Any,
    meta: Mapping[str, Any],
    *,
    protocols: Sequence[int] = (1, 2),
    exclude_damaged: bool = False,
    root_relative: bool = False,
    joints: Sequence[str] = ("h36m17", "h36m14"),
) -> dict[str, dict[str, ProtocolTable]]:
    """:func:`protocol_table` for every method, protocol and joint set.

    predictions : ``{method: (N, 17, 3)}``; gt : (N, 17, 3); meta : ``subject``, ``sequence``,
    ``frame`` columns of length N. Returns ``{method: {"p1/h36m17": table, ...}}``; protocols
    without test frames among the poses are left out (no test frame at all: ``{method: {}}``).
    """
    if not isinstance(predictions, Mapping):
        raise ArgumentError(f"predictions: expected {{method: (N, 17, 3) array}}, got {type(predictions).__name__}")
    if not isinstance(meta, Mapping):
        raise ArgumentError(f"meta: expected a mapping of per-frame columns, got {type(meta).__name__}")
    missing = [k for k in ("subject", "sequence", "frame") if k not in meta]
    if missing:
        raise ArgumentError(f"meta: missing column {missing[0]!r} (needs subject, sequence, frame; has {sorted(meta)})")
    ps, jss = _protocols(protocols), _joint_sets(joints)
    out: dict[str, dict[str, ProtocolTable]] = {}
    for method, pred in predictions.items():
        tabs = {}
        for p in ps:
            for js in jss:
                t = protocol_table(pred, gt, meta["subject"], meta["sequence"], meta["frame"], p,
                                   exclude_damaged=exclude_damaged, root_relative=root_relative, joints=js)  # fmt: skip
                if t.num_frames:
                    tabs[f"p{p}/{js}"] = t
        out[method] = tabs
    return out


def _check_tables(tables: Any) -> None:
    """ArgumentError naming the first entry of ``tables`` that is not ``{method: {key: ProtocolTable}}``."""
    if not isinstance(tables, Mapping):
        raise ArgumentError(f"tables: expected {{method: {{'p1/h36m17': ProtocolTable}}}}, got {type(tables).__name__}")
    for m, tabs in tables.items():
        if not isinstance(tabs, Mapping):
            raise ArgumentError(f"tables[{m!r}]: expected {{'p1/h36m17': ProtocolTable}}, got {type(tabs).__name__}")
        for k, t in tabs.items():
            if not isinstance(t, ProtocolTable):
                raise ArgumentError(f"tables[{m!r}][{k!r}]: expected a ProtocolTable, got {type(t).__name__}")


def tables_by_condition(
    tables: Mapping[str, Mapping[str, ProtocolTable]],
) -> dict[str | None, dict[str, dict[str, ProtocolTable]]]:
    """``{condition: {method: {"p1/h36m17": table}}}``: the tables of :func:`tables_from_predictions`
    regrouped per evaluation condition (in the order they first appear), the condition prefix
    taken off their keys. Tables of a single condition (no ``condition`` recorded) come under
    None with their keys as they are. Raises ArgumentError for anything but ``{method: {key:
    ProtocolTable}}``."""
    _check_tables(tables)
    out: dict[str | None, dict[str, dict[str, ProtocolTable]]] = {}
    for m, tabs in tables.items():
        for k, t in tabs.items():
            c = t.condition
            key = k[len(c) + 1 :] if c is not None and k.startswith(f"{c}/") else k
            out.setdefault(c, {}).setdefault(m, {})[key] = t
    return out


def _condition_title(t: ProtocolTable) -> str:
    """A condition block's heading, as ``deepfuse evaluate``'s report spells it: ``Grid centre
    hull`` (one camera subset) or ``Grid centre hull, cameras odd (1,3,5,7)``."""
    if t.condition is None or t.condition == t.grid_centre:
        return f"Grid centre {t.grid_centre or t.condition or '?'}"
    cams = t.subset_cameras
    nums = (f" ({','.join(map(str, cams))})" if isinstance(cams, list)
            else (" (every camera)" if cams == "all" and t.camera_subset != "all" else ""))  # fmt: skip
    return f"Grid centre {t.grid_centre}, cameras {t.camera_subset}{nums}"


def format_tables(tables: Mapping[str, Mapping[str, ProtocolTable]], joints: str = "h36m17") -> str:
    """Markdown: one row per action, one column per (protocol, method), then the mean over actions
    and over all frames (mm, one decimal). tables: as :func:`protocol_tables` or
    :func:`tables_from_predictions` returns them; joints : ``"h36m17"`` or ``"h36m14"``.

    Tables of several evaluation conditions (grid-centring modes, camera subsets) come as one
    line naming the conditions, then one block per condition, headed ``### Grid centre hull``
    (or ``### Grid centre hull, cameras odd (1,3,5,7)``), each a table of that condition's
    frames alone: no column pools two conditions."""
    joints = _joint_set(joints)
    groups = tables_by_condition(tables)
    if None in groups and len(groups) == 1:
        return _format_block(groups[None], joints)
    blocks = [
        (c, g) for c, g in groups.items() if any(t.joints == joints for tabs in g.values() for t in tabs.values())
    ]
    if not blocks:
        return "(no Human3.6M protocol test frames)\n"
    names = [str(c) for c, _ in blocks]
    parts = [f"Human3.6M protocol tables per condition (grid centre, camera subset): **{'; '.join(names)}**, each of "
             "its own frames: one block per condition below\n"]  # fmt: skip
    for _, g in blocks:
        first = next(t for tabs in g.values() for t in tabs.values())
        parts.append(f"\n### {_condition_title(first)}\n\n{_format_block(g, joints)}")
    return "".join(parts)


def _format_block(tables: Mapping[str, Mapping[str, ProtocolTable]], joints: str) -> str:
    """:func:`format_tables` of the tables of one condition (checked, ``joints`` canonical)."""
    from .skeleton import H36M_ACTIONS

    cols = [(m, k, t) for m, tabs in tables.items() for k, t in tabs.items() if t.joints == joints]
    if not cols:
        return "(no Human3.6M protocol test frames)\n"
    head = [f"P{t.protocol} {t.metric.replace('_', '-').upper()} {m}" for m, _, t in cols]
    lines = ["| action | " + " | ".join(head) + " |", "|---|" + "---:|" * len(cols)]

    def cell(v: float) -> str:
        return "-" if not math.isfinite(v) else f"{v:.1f}"

    for a in H36M_ACTIONS:
        if any(a in t.actions for _, _, t in cols):
            lines.append(f"| {a} | " + " | ".join(cell(t.actions.get(a, (math.nan, 0))[0]) for _, _, t in cols) + " |")
    lines.append("| **mean over actions** | " + " | ".join(cell(t.mean_of_actions) for _, _, t in cols) + " |")
    lines.append("| all frames | " + " | ".join(cell(t.all_frames) for _, _, t in cols) + " |")
    lines.append("| frames | " + " | ".join(str(t.num_frames) for _, _, t in cols) + " |")
    t0 = cols[0][2]
    note = (f"joints {joints}; {'root-relative' if t0.root_relative else 'absolute (world)'} positions; damaged S9 "
            f"trials {'excluded' if t0.exclude_damaged else 'included'}; test frames every {TEST_STRIDE}th")  # fmt: skip
    return "\n".join(lines) + "\n\n" + note + "\n"


def tables_from_predictions(
    preds: Any,
    *,
    protocols: Sequence[int] = (1, 2),
    exclude_damaged: bool = False,
    root_relative: bool = False,
    joints: Sequence[str] = ("h36m17", "h36m14"),
) -> dict[str, dict[str, ProtocolTable]]:
    """:func:`protocol_tables` of :class:`deepfuse.evaluation.Predictions`, per evaluation
    condition (:func:`deepfuse.evaluation.conditions`: a grid-centring mode with a camera
    subset), each on that condition's frames alone; the ``grid_centre`` baseline is left out.

    One condition: ``{method: {"p1/h36m17": table, ...}}``, as :func:`protocol_tables` gives it.
    Several: ``{method: {"<condition>/p1/h36m17": table, ...}}`` (``"gt/p1/h36m17"``,
    ``"hull, cameras odd/p1/h36m17"``), conditions in the order evaluated, each table with its
    ``condition``, ``grid_centre``, ``camera_subset`` and ``subset_cameras`` set
    (:func:`tables_by_condition` regroups them). No frame: ``{method: {}}``. Raises
    ArgumentError for anything but predictions (``meta``, ``gt``, ``pred``; non-empty ones
    need the ``subject``, ``sequence``, ``frame``, ``grid_centre`` and ``camera_subset``
    columns)."""
    if not all(hasattr(preds, a) for a in ("meta", "gt", "pred")):
        raise ArgumentError(f"preds: expected a deepfuse.evaluation.Predictions, got {type(preds).__name__}")
    protocols, joints = _protocols(protocols), _joint_sets(joints)
    methods = [m for m in preds.pred if m != "grid_centre"]
    if not len(preds.gt) or not len(preds.meta.get("camera_subset", ())):
        return {m: {} for m in methods}
    missing = [k for k in ("subject", "sequence", "frame", "grid_centre", "camera_subset") if k not in preds.meta]
    if missing:
        raise ArgumentError(f"preds.meta: missing column {missing[0]!r} (has {sorted(preds.meta)})")
    from .evaluation import conditions

    conds = conditions(preds)
    grid, cams = np.asarray(preds.meta["grid_centre"]).astype(str), np.asarray(preds.meta["camera_subset"]).astype(str)
    gt_all = np.concatenate(preds.gt)
    pred_all = {m: np.concatenate(preds.pred[m]) for m in methods}
    recorded = getattr(preds, "subsets", None) or {}
    out: dict[str, dict[str, ProtocolTable]] = {m: {} for m in methods}
    for name, (mode, sub) in conds.items():
        keep = (grid == mode) & (cams == sub)
        meta = {k: np.asarray(preds.meta[k])[keep] for k in ("subject", "sequence", "frame")}
        tabs = protocol_tables({m: v[keep] for m, v in pred_all.items()}, gt_all[keep], meta, protocols=protocols,
                               exclude_damaged=exclude_damaged, root_relative=root_relative, joints=joints)  # fmt: skip
        if len(conds) == 1:
            return tabs
        cameras = None if sub not in recorded else ("all" if recorded[sub] is None else [int(c) for c in recorded[sub]])
        for m, by_key in tabs.items():
            for k, t in by_key.items():
                t.condition, t.grid_centre, t.camera_subset, t.subset_cameras = name, mode, sub, cameras
                out[m][f"{name}/{k}"] = t
    return out


def evaluate_protocols(
    weights: Any,
    shards: Any,
    *,
    protocols: Sequence[int] = (1, 2),
    exclude_damaged: bool = False,
    root_relative: bool = False,
    joints: Sequence[str] = ("h36m17", "h36m14"),
    device: Any = None,
    batch_size: int = 16,
    progress: bool = False,
) -> dict[str, dict[str, ProtocolTable]]:
    """The paper's Table 2 rows for trained weights on Human3.6M shards.

    weights : a ``.safetensors`` / ``.pt`` path or a :class:`~deepfuse.inference.LoadedModel`
    (17 joints, 4 cameras); shards : a ``deepfuse convert`` folder of a Human3.6M root (or a
    list of them) holding the test subjects (S9, S11). Returns ``{"stage1" | "stage2":
    {"p1/h36m17": ProtocolTable, "p1/h36m14": ..., "p2/...": ...}}`` (:func:`protocol_table`);
    :func:`format_tables` prints them. Raises ArgumentError when the shards hold no test frame,
    :class:`~deepfuse.errors.DTypeError` (before loading the model) for a ``shards`` value that
    is no path (bytes, None, ...).
    """
    from .evaluation import Selection, collect_predictions, load_models, open_source

    protocols, joints = _protocols(protocols), _joint_sets(joints)  # before the (slow) model load
    root_relative = as_bool(root_relative, "root_relative")
    exclude_damaged = as_bool(exclude_damaged, "exclude_damaged")
    one = isinstance(shards, (str, bytes)) or not isinstance(shards, Sequence)
    paths = [shards] if one else list(shards)
    folders = [as_path(p, "shards" if one else f"shards[{i}]", "folder") for i, p in enumerate(paths)]
    models = load_models(weights, None, None, device)
    test_subjects = sorted({s for p in protocols for s in PROTOCOLS[p].test})
    sel = Selection(split="all", subjects=tuple(test_subjects), stride=TEST_STRIDE, batch_size=batch_size)
    sources = [open_source(p, sel, models, ()) for p in folders]
    preds = collect_predictions(models, sources, baseline=False, progress=progress)
    if preds.num_frames == 0:
        raise EmptySelectionError(f"{paths}: no frames to evaluate")
    out = tables_from_predictions(preds, protocols=protocols, exclude_damaged=exclude_damaged,
                                  root_relative=root_relative, joints=joints)  # fmt: skip
    if not any(out.values()):
        raise ArgumentError(f"{paths}: no Human3.6M protocol test frame (S11 / S9, every 64th frame) in the shards")
    return out
