"""Evaluation: ``deepfuse evaluate WEIGHTS DATA [DATA ...]``.

Three steps, each its own function:

1. :func:`collect_predictions` runs every model over the frames of every DATA source (through
   :func:`deepfuse.inference.model_input`, the path training and live inference use) and keeps
   world-mm predictions, ground truth and per-frame metadata (:class:`Predictions`);
2. :func:`score` turns them into :class:`deepfuse.metrics.Results`: MPJPE and PA-MPJPE overall,
   per joint, per sequence / action / subject / seen-unseen, full vs partial frames, camera
   subsets and grid-centre modes, for both stages of every model (docs/model.md);
   :func:`score_by_condition` scores each *condition* (a grid-centring mode with a camera
   subset, :func:`conditions`) on its own frames, which is what the reports show when several
   modes or subsets are compared (one block per condition, never a figure that pools them);
3. :func:`write_reports` writes ``metrics.json``, ``metrics.csv``, ``report.md``,
   ``predictions.npz`` and PNG plots (per-joint bars, per-frame error along test sequences with
   partial frames marked, 3D skeletons, MCV slices beside the mattes).

:func:`evaluate_weights` does all three. Method names in the results: ``stage1`` / ``stage2``
for a single model; with ``compare`` ``stage1_<label>`` / ``stage2_<label>`` per model (labels
default to ``fusion`` / ``vision``); plus ``grid_centre`` (every joint predicted at the grid
centre, the trivial baseline) unless ``baseline=False``.

DATA is a shard folder (``deepfuse convert`` output: its packed mattes are voxelised here on the
weights' grid, yaw 0; ``center`` picks ``hull`` (the hull centre stored at conversion), ``gt``
and/or ``gt_bbox``, default the shards' own default, ``hull`` unless converted otherwise) or a
TotalCapture-format root (mattes are voxelised here; ``center`` picks ``gt``, ``gt_bbox``,
``hull`` (default) and/or ``previous`` (also called ``tracked``, as ``deepfuse predict`` and
``deepfuse live`` name it), comma-separated to compare). Several DATA arguments are
pooled into one evaluation.

Python API::

    from deepfuse.evaluation import evaluate_weights
    report = evaluate_weights("runs/demo/train_fusion/model.safetensors", "runs/demo/shards/test",
                              out_dir="runs/demo/eval")
    report.results.value("stage2", "tc21", "mpjpe")        # overall MPJPE, mm
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ._argnames import argument_name, argument_names
from ._cli_args import CENTER_ALIASES, EVAL_SPLITS, INT_OPTION_MAX
from ._threads import set_cli_threads
from ._validate import as_path, check_int, short_repr
from .errors import ArgumentError, DTypeError, EmptySelectionError, FormatError, MissingInputError
from .sample import CENTER_MODES, Sample

__all__ = [
    "EmptySelectionError",
    "EvalReport",
    "Predictions",
    "evaluate_weights",
    "collect_predictions",
    "score",
    "score_by_centre",
    "score_by_condition",
    "conditions",
    "centre_modes",
    "read_conditions",
    "comparison_table",
    "format_results",
    "write_reports",
    "configure_parser",
    "run_cli",
]

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------------------
# Options and models
# ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Selection:
    """Which frames to evaluate: ``split`` (``test``, ``test_seen``, ``test_unseen``, ``train``
    (every frame of the training sequences), ``val`` (the held-out end of the training
    sequences, the frames training validates on), ``all``/None), ``subjects`` (ints),
    ``sequences`` (names), every ``stride``-th frame, at most ``max_frames`` per sequence,
    ``batch_size`` frames per forward pass.

    ``subjects`` takes subject ids in any spelling :func:`deepfuse.sample.subject_id` reads
    (``3``, ``"S3"``), as an iterable or one of them alone; ``sequences`` takes names, as an
    iterable of strings or one string. A string is a comma-separated list, as the command line
    gives it (``"S1,S2"``, ``"walking1,acting3"``; see :func:`parse_csv_list`). ``stride``,
    ``batch_size`` and ``max_frames`` are stored as Python ints, at most 2**31 - 1 (an integral
    float such as ``2.0`` is taken as that int).

    A value of the wrong type raises :class:`~deepfuse.errors.DTypeError`, a bad value of the
    right type :class:`~deepfuse.errors.ArgumentError`, both naming the field.
    """

    split: str | None = "test"
    subjects: tuple[int, ...] | None = None
    sequences: tuple[str, ...] | None = None
    stride: int = 1
    max_frames: int | None = None
    batch_size: int = 16

    def __post_init__(self) -> None:
        if self.split is not None and not isinstance(self.split, str):
            raise DTypeError(f"split: expected a split name (str) or None, got {type(self.split).__name__}")
        if isinstance(self.split, str):
            object.__setattr__(self, "split", self.split.strip().lower())
        if self.split is not None and self.split not in EVAL_SPLITS:
            raise ArgumentError(f"split: unknown split {self.split!r}; expected one of {', '.join(EVAL_SPLITS)}")
        for name in ("stride", "batch_size", "max_frames"):
            v = getattr(self, name)
            if v is not None or name != "max_frames":
                object.__setattr__(self, name, _positive_int(v, name.replace("_", "-")))
        if self.subjects is not None:
            object.__setattr__(self, "subjects", _subject_ids(self.subjects))
        if self.sequences is not None:
            object.__setattr__(self, "sequences", _sequence_names(self.sequences))


def _positive_int(v: Any, name: str) -> int:
    """``v`` as a Python int >= 1 (an integral float is taken as its int), by the library's one
    integer check (:func:`deepfuse._validate.check_int`): a non-number or a bool is a
    :class:`~deepfuse.errors.DTypeError`; NaN, an infinity, a fraction or a value below 1 an
    :class:`~deepfuse.errors.ArgumentError`; both read ``"<name>: must be a positive integer, got <v>"``.
    A value above :data:`deepfuse._cli_args.INT_OPTION_MAX` (2**31 - 1, the command line's limit) is
    an :class:`~deepfuse.errors.ArgumentError` too (``"<name>: must be a positive integer <=
    2147483647, got <v>"``): a larger stride overflowed the int64 frame arithmetic."""
    n = check_int(v, name, 1, requirement="must be a positive integer")
    if n > INT_OPTION_MAX:
        raise ArgumentError(f"{name}: must be a positive integer <= {INT_OPTION_MAX}, got {short_repr(v)}")
    return n


def _items(value: Any, name: str, what: str) -> list:
    """The items of a ``subjects`` / ``sequences`` value: a string is a comma-separated list (as
    :func:`parse_csv_list` splits it), any other iterable its items; else a
    :class:`~deepfuse.errors.DTypeError` naming ``name``."""
    if isinstance(value, str):
        return parse_csv_list(value) or []
    if not isinstance(value, (bytes, bytearray)):
        try:
            return list(value)
        except TypeError:  # not iterable: a number, a 0-d array, ...
            pass
    raise DTypeError(f"{name}: expected {what}, got {type(value).__name__}")


def _subject_ids(value: Any) -> tuple[int, ...]:
    """``Selection.subjects`` as a tuple of subject ids (see :class:`Selection`)."""
    from .sample import subject_id

    what = "subject ids (ints or 'S<n>' strings, or an iterable of them)"
    out = []
    for s in [value] if isinstance(value, (int, np.integer, np.bool_)) else _items(value, "subjects", what):
        if not isinstance(s, (int, np.integer, np.bool_, str)):  # a bool: subject_id's ArgumentError
            raise DTypeError(f"subjects: expected an integer or 'S<n>', got {type(s).__name__} {s!r}")
        try:
            out.append(subject_id(s))
        except ArgumentError as exc:
            raise ArgumentError(f"subjects: {str(exc).removeprefix('subject: ')}") from exc
    return tuple(out)


def _sequence_names(value: Any) -> tuple[str, ...]:
    """``Selection.sequences`` as a tuple of lower-case names (see :class:`Selection`)."""
    names = _items(value, "sequences", "sequence names (a str or an iterable of str)")
    bad = [q for q in names if not isinstance(q, str)]
    if bad:
        raise DTypeError(f"sequences: expected sequence names (str), got {type(bad[0]).__name__} {bad[0]!r}")
    return tuple(str(q).lower() for q in names)


def parse_center_modes(center: str | Sequence[str] | None) -> list[str]:
    """``"gt,hull"`` / ``["gt", "hull"]`` -> validated mode list (empty: the source's default);
    ``tracked`` (predict's and live's name, :data:`deepfuse._cli_args.CENTER_ALIASES`) is
    taken as ``previous``.

    Shared with ``deepfuse calibrate`` and the Human3.6M protocols, which take the same option.
    Raises :class:`~deepfuse.errors.ArgumentError` naming an unknown mode.
    """
    items = [center] if isinstance(center, str) else list(center or [])
    modes = [m.strip().lower().replace("-", "_") for mm in items for m in str(mm).split(",") if m.strip()]
    modes = [CENTER_ALIASES.get(m, m) for m in modes]
    bad = [m for m in modes if m not in CENTER_MODES]
    if bad:
        also = "".join(f", {a} (= {m})" for a, m in CENTER_ALIASES.items())
        raise ArgumentError(
            f"center: unknown grid-centre mode {bad[0]!r}; expected one of {', '.join(CENTER_MODES)}{also}"
        )
    return list(dict.fromkeys(modes))


def load_models(weights: Any, compare: Mapping[str, Any] | None, label: str | None, device: Any) -> list[Any]:
    """The model under evaluation plus the ``compare`` ones (``{label: weights}``), all on ``device``.

    Each item is a weights path, a ``LoadedModel`` or a bare ``DeepFuse`` (whatever
    :func:`deepfuse.inference.as_loaded` accepts). Raises :class:`~deepfuse.errors.ArgumentError`
    when two labels repeat or the models take different cameras or joints.
    """
    from .inference import as_loaded, resolve_device

    dev = resolve_device(device)
    models = [as_loaded(weights, label=label, device=dev)]
    models += [as_loaded(path, label=lab, device=dev) for lab, path in (compare or {}).items()]
    labels = [m.label for m in models]
    if len(set(labels)) != len(labels):
        raise ArgumentError(f"model labels must be distinct, got {labels}")
    for m in models:
        m.to(dev)
        if m.spec.num_cameras != models[0].spec.num_cameras or m.spec.num_joints != models[0].spec.num_joints:
            raise ArgumentError(f"models {models[0].label!r} and {m.label!r} take different cameras or joints")
    return models


def _method_names(models: Sequence[Any]) -> dict[str, tuple[str, str]]:
    if len(models) == 1:
        return {models[0].label: ("stage1", "stage2")}
    return {m.label: (f"stage1_{m.label}", f"stage2_{m.label}") for m in models}


def _parse_subsets(spec: Any, k: int) -> dict[str, np.ndarray | None]:
    """Camera subsets: ``{name: (K,) 0/1 mask, or None for all cameras}``."""
    if not spec:
        return {"all": None}
    out: dict[str, np.ndarray | None] = {}
    items = spec.items() if isinstance(spec, Mapping) else [str(s).partition("=")[::2] for s in spec]
    for name, cams in items:
        if cams in (None, "", "all"):
            out[str(name)] = None
            continue
        try:
            nums = [int(c) for c in (cams.split(",") if isinstance(cams, str) else cams)]
        except ValueError as exc:
            raise ArgumentError(
                f"{argument_name('camera_subsets', 'camera_subsets')}: subset {name!r}: expected camera numbers like "
                f"1,2,3, got {cams!r}"
            ) from exc
        if not nums or any(not 1 <= c <= k for c in nums):
            raise ArgumentError(
                f"{argument_name('camera_subsets', 'camera_subsets')}: subset {name!r}: camera numbers must be in "
                f"1..{k}, got {nums}"
            )
        m = np.zeros(k, dtype=np.float32)
        m[[c - 1 for c in nums]] = 1.0
        out[str(name)] = m
    return out


# ------------------------------------------------------------------------------------------------
# Data sources: batches of Samples with a grid centre
# ------------------------------------------------------------------------------------------------


def _is_shards(path: Path) -> bool:
    return (
        (path.is_dir() and (path / "manifest.json").is_file()) or path.suffix == ".h5" or path.name == "manifest.json"
    )


def _capped(keys: Sequence[tuple[int, str]], max_frames: int | None) -> np.ndarray:
    """Positions of ``keys`` kept when each (subject, sequence) may have at most ``max_frames``."""
    if max_frames is None:
        return np.arange(len(keys))
    count: dict[tuple[int, str], int] = {}
    keep = []
    for i, k in enumerate(keys):
        if count.get(k, 0) < max_frames:
            count[k] = count.get(k, 0) + 1
            keep.append(i)
    return np.asarray(keep, dtype=np.int64)


def _ground_truth(samples: Sequence[Sample], where: str) -> np.ndarray:
    """(n, J, 3) ground-truth joints, world mm, of ``samples``; :class:`ArgumentError` naming
    ``where`` and the first sample that carries none (evaluation scores against them)."""
    joints = [s.joints for s in samples if s.joints is not None]
    if len(joints) < len(samples):
        bad = next(s for s in samples if s.joints is None)
        raise ArgumentError(f"{where}: sample {bad.label} has no ground-truth joints (evaluation needs them)")
    return np.stack(joints)


class ShardSource:
    """Frames of a shard folder, as batches of :class:`Sample` voxelised here from the packed
    mattes (:func:`deepfuse.data.shards.voxelize_packed`) on the models' grid, yaw 0, around
    the centres of each ``mode``: ``hull`` (the hull centre stored at conversion: test-time
    centring), ``gt`` or ``gt_bbox`` (from the ground truth); no mode given: the shards' default
    (the conversion's ``--center``). Refuses models trained at another matte threshold."""

    def __init__(self, path: Path, sel: Selection, models: Sequence[Any], modes: Sequence[str]) -> None:
        from .data.shards import ShardDataset, sequence_lengths, shard_keys, split_indices
        from .data.totalcapture import FRAME_SPLITS

        split = None if sel.split in (None, "all") else sel.split
        # ``val``: the held-out end of each training sequence, the frames training validates on
        # (selecting subjects or sequences drops whole sequences, so their lengths stay right)
        holdout = split == "val"
        self.ds = ShardDataset(path, split=FRAME_SPLITS["val"][0] if holdout else split, subjects=sel.subjects,
                               sequences=sel.sequences, float_dtype=np.float64)  # fmt: skip
        self.spec = models[0].spec
        for m in models:
            self.ds.check_threshold(m.spec.threshold)
            if (m.spec.resolution, m.spec.voxel_size) != (self.spec.resolution, self.spec.voxel_size):
                raise ArgumentError(
                    f"models {models[0].label!r} and {m.label!r} take different grids; evaluate them separately"
                )
            if self.ds.num_cameras and self.ds.num_cameras != m.spec.num_cameras:
                raise ArgumentError(
                    f"{path}: {self.ds.num_cameras} cameras, model {m.label!r} takes {m.spec.num_cameras}"
                )
        self.modes = list(modes) or [self.ds.center_mode]
        if "previous" in self.modes:
            raise ArgumentError(
                f"center: 'previous' (tracking, also called tracked) is not available on shards ({path}); use hull, "
                "gt or gt_bbox, "
                "or evaluate a TotalCapture root"
            )
        frames = self.ds.column("frame")
        keys = list(zip(self.ds.column("subject").tolist(), self.ds.column("sequence").tolist()))
        ok = frames % sel.stride == 0
        if holdout:
            held = shard_keys(self.ds)
            mask = np.zeros(ok.shape, dtype=bool)
            mask[split_indices(held, "val", sequence_lengths(held))] = True
            ok &= mask
        keep = np.flatnonzero(ok)
        self.index = keep[_capped([keys[i] for i in keep], sel.max_frames)]
        self.batch_size = sel.batch_size
        self.path = path
        self.info = {"kind": "shards", "dataset": self.ds.dataset, "path": str(path),
                     "grid_centre": ",".join(self.modes), "num_frames": int(self.index.size),
                     "dataset_root": self.ds.config.get("dataset_root"), "resolution": self.spec.resolution,
                     "voxel_size": self.spec.voxel_size, "threshold": self.ds.threshold}  # fmt: skip
        self.num_cameras = self.ds.num_cameras

    def _sample(self, item: dict, mode: str, cams: Sequence[Any]) -> Sample:
        """``cams``: the cameras the frame's mattes were packed for (:meth:`ShardDataset.cameras_at`:
        Human3.6M's per-subject ones, or a shard's own where its mattes are stored at another
        resolution than the calibration's)."""
        from .data.shards import voxelize_packed
        from .skeleton import action_of

        center = self.ds.grid_center(item, mode)
        mcv = voxelize_packed(item["mattes"], cams, self.spec.grid(center, 0.0), self.ds.threshold)
        return Sample(item["subject"], item["sequence"], item["frame"], dataset=self.ds.dataset,
                      action=action_of(item["sequence"], self.ds.dataset), cameras=tuple(cams),
                      camera_mask=item["camera_present"], mcv=mcv, bone_quats=item.get("bone_quats"),
                      joints=item["joints"], joints_raw=item.get("joints_raw"), center=center, yaw=0.0,
                      center_mode=mode, partial=item["partial"], seen=item["seen"])  # fmt: skip

    def __iter__(self) -> Iterator[tuple[list[Sample], str]]:
        for a in range(0, self.index.size, self.batch_size):
            idx = [int(i) for i in self.index[a : a + self.batch_size]]
            rows = [(self.ds.row(i), self.ds.cameras_at(i)) for i in idx]
            for mode in self.modes:
                yield [self._sample(r, mode, cams) for r, cams in rows], mode

    def feedback(self, mode: str, stage2_roots: np.ndarray) -> None:
        """Shard centres do not depend on predictions: nothing to track."""


class CaptureSource:
    """Frames of a TotalCapture-format root, voxelised here around centres of each ``mode``.

    ``previous`` mode centres frame t on the first model's stage-2 root of frame t-1 (the hull
    for a sequence's first frame): the collector passes it back through :meth:`feedback`."""

    def __init__(self, path: Path, sel: Selection, models: Sequence[Any], modes: Sequence[str]) -> None:
        from .centering import CenterTracker, HullCenterer
        from .data.totalcapture import TotalCapture

        self.tc = TotalCapture(path)
        # ``val``: the held-out end of each training sequence (the frames training validates on)
        self.holdout = sel.split == "val"
        pairs = (self.tc.sequences() if sel.split in (None, "all")
                 else self.tc.split("train" if self.holdout else sel.split))  # fmt: skip
        if sel.subjects is not None:
            pairs = [p for p in pairs if p[0] in sel.subjects]
        if sel.sequences is not None:
            pairs = [p for p in pairs if p[1].lower() in sel.sequences]
        self.pairs, self.sel, self.modes = pairs, sel, list(modes) or ["hull"]
        self.cameras = self.tc.cameras
        spec = models[0].spec
        if len(self.cameras) != spec.num_cameras:
            raise ArgumentError(f"{path}: {len(self.cameras)} cameras, the model takes {spec.num_cameras}")
        self.num_cameras = len(self.cameras)
        self._threshold = spec.threshold
        self.tracker = CenterTracker(HullCenterer(self.cameras, threshold=spec.threshold), mode="previous")
        self._tracked_cameras = self.cameras
        self.path = path
        self.info = {"kind": "totalcapture", "path": str(path), "grid_centre": ",".join(self.modes),
                     "dataset_root": str(path), "resolution": spec.resolution, "voxel_size": spec.voxel_size,
                     "pairs": [list(p) for p in pairs]}  # fmt: skip

    def _frames(self, s: int, q: str) -> Iterator[list[Sample]]:
        from .centering import CenterTracker, HullCenterer
        from .data.torch_data import partial_flags
        from .data.totalcapture import SEEN_SUBJECTS, split_frame_mask

        seq = self.tc.open(s, q)
        try:
            # the cameras of the mattes as stored (the calibration's, scaled where the videos are
            # smaller than the calibrated image)
            cams = list(seq.matte_cameras)
            frame_cams = tuple(cams)
            if cams != self._tracked_cameras:
                self.tracker = CenterTracker(HullCenterer(cams, threshold=self._threshold), mode="previous")
                self._tracked_cameras = cams
            fr = np.arange(0, seq.num_frames, self.sel.stride)
            if self.holdout:
                fr = fr[split_frame_mask("val", fr, seq.num_frames)]
            fr = fr[: self.sel.max_frames]
            if fr.size == 0:
                return
            joints, bq = np.asarray(seq.joints, dtype=np.float64), np.asarray(seq.bone_quats, dtype=np.float64)
            part = dict(zip(fr.tolist(), partial_flags(joints[fr], cams)))
            chunk: list[Sample] = []
            for f, m in enumerate(seq.iter_mattes(0, int(fr[-1]) + 1)):
                if f in part:
                    chunk.append(Sample(s, q, f, cameras=frame_cams, mattes=m, bone_quats=bq[f], joints=joints[f],
                                        partial=part[f], seen=s in SEEN_SUBJECTS))  # fmt: skip
                if len(chunk) == self.sel.batch_size:
                    yield chunk
                    chunk = []
            if chunk:
                yield chunk
        finally:
            seq.close()

    def _centred(self, chunk: list[Sample], mode: str) -> list[Sample]:
        from .centering import grid_centers

        if mode in ("gt", "gt_bbox"):
            cs = grid_centers(mode, joints=_ground_truth(chunk, f"center {mode}"))
        else:
            cs = np.stack([r.center for r in self.tracker.centerer.batch([x.mattes for x in chunk])])
        return [x.replace(center=c, center_mode=mode) for x, c in zip(chunk, cs)]

    def __iter__(self) -> Iterator[tuple[list[Sample], str]]:
        for s, q in self.pairs:
            self.tracker.reset()
            for chunk in self._frames(s, q):
                for mode in self.modes:
                    if mode != "previous":
                        yield self._centred(chunk, mode), mode
                        continue
                    for x in chunk:  # frame by frame: the centre depends on the last estimate
                        yield [x.replace(center=self.tracker.center(x.mattes), center_mode="previous")], mode

    def feedback(self, mode: str, stage2_roots: np.ndarray) -> None:
        """The first model's stage-2 roots (n, 3) of the batch just predicted in ``mode``: the
        last one centres the next ``previous`` frame."""
        if mode == "previous":
            self.tracker.update(stage2_roots[-1])


def open_source(path: str | os.PathLike, sel: Selection, models: Sequence[Any], modes: Sequence[str]) -> Any:
    """A :class:`ShardSource` or :class:`CaptureSource` for ``path``."""
    p = Path(path)
    if _is_shards(p):
        return ShardSource(p, sel, models, modes)
    from .data.h36m_convert import is_h36m_root

    if is_h36m_root(p):
        raise FormatError("a Human3.6M root: convert it first (deepfuse convert ROOT OUT) and evaluate the shards", p)
    if p.is_dir():
        return CaptureSource(p, sel, models, modes)
    if p.exists():
        raise FormatError("neither a shard folder nor a TotalCapture-format root", p)
    raise MissingInputError(f"{argument_name('data', 'data')}: {p}: no such shard folder or TotalCapture root")


# ------------------------------------------------------------------------------------------------
# 1. Collecting predictions
# ------------------------------------------------------------------------------------------------

_META_KEYS = ("subject", "sequence", "frame", "partial", "seen", "grid_centre", "camera_subset", "source")


@dataclass
class Predictions:
    """World-mm predictions of every method on every evaluated frame, with ground truth.

    pred : ``{method: [(n, J, 3) arrays]}``; gt, center, yaw : lists of (n, J, 3) / (n, 3) / (n,)
    arrays; meta : per-frame lists (``subject`` int, ``sequence``, ``frame``, ``partial``,
    ``seen``, ``grid_centre``, ``camera_subset``, ``source``); methods : ``{model label:
    (stage-1 name, stage-2 name)}``; first : the first frame's volume for the MCV plot;
    data : one info dict per source; num_frames : frames evaluated, each once per grid-centring
    mode (the camera subsets predict the same frames again and are not counted again); subsets :
    ``{camera subset: its camera numbers (1-based), or None for every camera}`` as
    :func:`collect_predictions` evaluated them (empty for hand-made predictions).

    Every row belongs to one *condition*, its (``grid_centre``, ``camera_subset``) pair
    (:func:`conditions`); the reports score each condition on its own rows.
    """

    methods: dict[str, tuple[str, str]]
    pred: dict[str, list[np.ndarray]] = field(default_factory=dict)
    gt: list[np.ndarray] = field(default_factory=list)
    center: list[np.ndarray] = field(default_factory=list)
    yaw: list[np.ndarray] = field(default_factory=list)
    meta: dict[str, list] = field(default_factory=lambda: {k: [] for k in _META_KEYS})
    first: dict[str, Any] = field(default_factory=dict)
    data: list[dict] = field(default_factory=list)
    num_frames: int = 0
    #: ``{stage-2 method: [(n, J) arrays]}``: the heatmap confidence of each stage-2 joint
    conf: dict[str, list[np.ndarray]] = field(default_factory=dict)
    subsets: dict[str, tuple[int, ...] | None] = field(default_factory=dict)

    def add(self, preds: Mapping[str, np.ndarray], samples: Sequence[Sample], centers: np.ndarray, mode: str,
            subset: str, source: str, conf: Mapping[str, np.ndarray] | None = None) -> None:  # fmt: skip
        """Record one batch: ``preds`` (n, J, 3) world mm per method for ``samples`` and
        ``conf`` (n, J) per stage-2 method."""
        gt = _ground_truth(samples, "Predictions.add")  # before anything is recorded
        for k, v in preds.items():
            self.pred.setdefault(k, []).append(np.asarray(v, dtype=np.float64))
        for k, v in (conf or {}).items():
            self.conf.setdefault(k, []).append(np.asarray(v, dtype=np.float64))
        n = len(samples)
        self.gt.append(gt)
        self.center.append(np.asarray(centers, dtype=np.float64).reshape(n, 3))
        self.yaw.append(np.array([s.yaw for s in samples], dtype=np.float64))
        for s in samples:
            self.meta["subject"].append(s.subject)
            self.meta["sequence"].append(s.sequence)
            self.meta["frame"].append(s.frame)
            self.meta["partial"].append(bool(s.partial))
            self.meta["seen"].append(s.seen)
        for col, value in (("grid_centre", mode), ("camera_subset", subset), ("source", source)):
            self.meta[col].extend([value] * n)

    def arrays(self) -> dict[str, np.ndarray]:
        """The ``predictions.npz`` layout: ``gt``, ``center``, ``yaw``, the metadata columns
        (``subject`` as ``"S<n>"``) and ``pred_<method>``; one row per frame and camera subset."""
        from .sample import subject_label

        out = {"gt": np.concatenate(self.gt), "center": np.concatenate(self.center), "yaw": np.concatenate(self.yaw)}
        for k in ("frame", "partial", "sequence", "grid_centre", "camera_subset"):
            out[k] = np.asarray(self.meta[k])
        out["subject"] = np.asarray([subject_label(s) for s in self.meta["subject"]])
        for k, v in self.pred.items():
            out[f"pred_{k}"] = np.concatenate(v)
        for k, v in self.conf.items():
            out[f"conf_{k}"] = np.concatenate(v)
        return out

    def stage2_confidence(
        self, method: str, *, grid_centre: str | None = None, camera_subset: str | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(confidence, errors)`` (N, J) of a stage-2 ``method`` (errors in mm against the
        ground truth) over the frames of ``camera_subset`` (default: the first camera subset)
        and, where ``grid_centre`` is given, of that grid-centring mode alone (default: every
        mode); one condition of :func:`conditions` is ``grid_centre=mode, camera_subset=subset``.
        A mode or subset that no frame has gives (0, J) arrays."""
        subset = np.asarray(self.meta["camera_subset"])
        want = camera_subset if camera_subset is not None else (subset[0] if subset.size else None)
        keep = subset == want if subset.size else np.zeros(0, dtype=bool)
        if grid_centre is not None:
            keep &= np.asarray(self.meta["grid_centre"]) == grid_centre
        from .metrics import joint_distances

        err = joint_distances(np.concatenate(self.pred[method]), np.concatenate(self.gt))
        return np.concatenate(self.conf[method])[keep], err[keep]


def _predict_batch(models: Sequence[Any], names: dict[str, tuple[str, str]], samples: list[Sample], mask: Any,
                   baseline: bool) -> tuple[dict[str, np.ndarray], np.ndarray, dict[str, np.ndarray]]:  # fmt: skip
    """Every model on one batch: ``({method: (n, J, 3) world mm}, (n, 3) centres, {stage-2
    method: (n, J) confidence})``."""
    from .inference import predict_world

    preds: dict[str, np.ndarray] = {}
    conf: dict[str, np.ndarray] = {}
    centers = None
    for m in models:
        p = predict_world(m, samples, camera_mask=mask)
        n1, n2 = names[m.label]
        preds[n1], preds[n2] = p["stage1"], p["stage2"]
        conf[n2] = p["confidence"]
        centers = p["centers"] if centers is None else centers
    assert centers is not None
    if baseline:
        preds["grid_centre"] = np.repeat(centers[:, None, :], models[0].spec.num_joints, axis=1)
    return preds, centers, conf


def collect_predictions(
    models: Sequence[Any],
    sources: Sequence[Any],
    *,
    camera_subsets: Any = None,
    baseline: bool = True,
    progress: bool = False,
) -> Predictions:
    """Run every model (:class:`~deepfuse.inference.LoadedModel`) over every source's batches,
    once per camera subset (the other cameras' channels zeroed). Returns :class:`Predictions`."""
    names = _method_names(models)
    out = Predictions(names)
    subsets = _parse_subsets(camera_subsets, sources[0].num_cameras or models[0].spec.num_cameras)
    out.subsets = {k: None if m is None else tuple(int(i) + 1 for i in np.flatnonzero(m)) for k, m in subsets.items()}
    bar = _progress_bar(progress, sum(int(s.info.get("num_frames") or 0) for s in sources))
    first_stage2 = names[models[0].label][1]
    for src in sources:
        out.data.append(dict(src.info))
        for samples, mode in src:
            for sname, mask in subsets.items():
                preds, centers, conf = _predict_batch(models, names, samples, mask, baseline)
                out.add(preds, samples, centers, mode, sname, str(src.path), conf)
                if sname == next(iter(subsets)):
                    src.feedback(mode, preds[first_stage2][:, 0])
            if not out.first and samples and samples[0].mcv is not None:
                out.first = {"sample": samples[0], "root": src.info.get("dataset_root"),
                             "voxel_size": src.info.get("voxel_size")}  # fmt: skip
            out.num_frames += len(samples)
            if bar is not None:
                bar.update(len(samples))
    if bar is not None:
        bar.close()
    return out


def _progress_bar(enabled: bool, total: int) -> Any:
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total or None, desc="evaluate", unit="frame", file=sys.stderr, dynamic_ncols=True)


# ------------------------------------------------------------------------------------------------
# 2. Scoring
# ------------------------------------------------------------------------------------------------


def score(preds: Predictions, *, stride: int = 1, dataset: str | None = "totalcapture") -> Any:
    """:class:`deepfuse.metrics.Results` of collected predictions (``dataset`` picks the joint
    sets and the seen subjects; None guesses from the joint count). No frame collected:
    :class:`EmptySelectionError`."""
    from .metrics import Evaluator

    if preds.num_frames == 0:
        raise EmptySelectionError("no frames to evaluate (check the split, subjects and sequences)")
    ev = Evaluator(dataset=dataset, stride=int(stride))
    meta = {
        k: preds.meta[k] for k in ("subject", "sequence", "frame", "partial", "seen", "grid_centre", "camera_subset")
    }
    ev.add({k: np.concatenate(v) for k, v in preds.pred.items()}, np.concatenate(preds.gt), meta)
    return ev.result()


def centre_modes(preds: Predictions) -> list[str]:
    """The grid-centring modes of the collected frames, in the order they were evaluated (the
    order ``center`` gives them)."""
    return list(dict.fromkeys(preds.meta["grid_centre"]))


def conditions(preds: Predictions) -> dict[str, tuple[str, str]]:
    """``{name: (grid-centring mode, camera subset)}``: the *conditions* of the collected frames
    (each frame is predicted once per condition), in the order they were evaluated (the modes in
    the order ``center`` gives them, within each mode the camera subsets in their order).

    A condition is named by its mode alone (``"hull"``) when every frame was evaluated with one
    camera subset, else ``"<mode>, cameras <subset>"`` (``"hull, cameras all"``,
    ``"hull, cameras odd"``): the keys of :func:`score_by_condition`, ``EvalReport.by_condition``,
    the blocks of ``report.md`` and the ``conditions`` of ``metrics.json``."""
    pairs = list(dict.fromkeys(zip(map(str, preds.meta["grid_centre"]), map(str, preds.meta["camera_subset"]))))
    several = len({sub for _, sub in pairs}) > 1
    return {(f"{mode}, cameras {sub}" if several else mode): (mode, sub) for mode, sub in pairs}


def _score_rows(preds: Predictions, keep: np.ndarray, stride: int, dataset: str | None,
                arrays: tuple[dict[str, np.ndarray], np.ndarray] | None = None) -> Any:  # fmt: skip
    """:class:`deepfuse.metrics.Results` of the frames ``keep`` (a boolean row mask) alone, as
    if they had been evaluated by themselves; ``arrays``: the concatenated ``(pred, gt)``."""
    from .metrics import Evaluator

    pred, gt = arrays or ({k: np.concatenate(v) for k, v in preds.pred.items()}, np.concatenate(preds.gt))
    idx = np.flatnonzero(keep)
    cols = ("subject", "sequence", "frame", "partial", "seen", "grid_centre", "camera_subset")
    ev = Evaluator(dataset=dataset, stride=int(stride))
    ev.add({k: v[idx] for k, v in pred.items()}, gt[idx], {k: [preds.meta[k][i] for i in idx] for k in cols})
    return ev.result()


def _score_pairs(preds: Predictions, pairs: dict[str, tuple[str, str]], stride: int,
                 dataset: str | None) -> dict[str, Any]:  # fmt: skip
    """``{key: Results}`` of the frames of each ``pairs[key]`` = ``(grid-centring mode, camera
    subset)`` alone (:func:`_score_rows`), the predictions concatenated once for all keys."""
    grid, cams = np.asarray(preds.meta["grid_centre"]), np.asarray(preds.meta["camera_subset"])
    arrays = ({k: np.concatenate(v) for k, v in preds.pred.items()}, np.concatenate(preds.gt))
    return {key: _score_rows(preds, (grid == mode) & (cams == sub), stride, dataset, arrays)
            for key, (mode, sub) in pairs.items()}  # fmt: skip


def score_by_condition(preds: Predictions, *, stride: int = 1, dataset: str | None = "totalcapture") -> dict[str, Any]:
    """``{condition: Results}`` (names as :func:`conditions` gives them, in its order): each
    (grid-centring mode, camera subset) scored on its own frames alone, as if it had been
    evaluated by itself (overall rows, breakdowns, per-joint errors and frame counts of that
    condition only; their meta adds ``condition``, the name, and ``subset_cameras``, the
    subset's camera numbers, ``"all"`` or None where :attr:`Predictions.subsets` does not
    record them). With one condition: ``{name: score(preds)}``.

    :func:`score` pools the conditions (its ``grid_centre`` and ``camera_subset`` breakdowns
    compare them): an overall figure over several would mix, say, an 8-camera and a 4-camera
    system, or two centrings, and count each frame once per condition; the reports show these
    results instead."""
    conds = conditions(preds)
    if len(conds) <= 1:
        res = score(preds, stride=stride, dataset=dataset)
        return {next(iter(conds)) if conds else str(res.meta.get("grid_centre")): res}
    scored = _score_pairs(preds, conds, stride, dataset)
    return {name: res.with_meta(condition=name, subset_cameras=_subset_cameras(preds, conds[name][1]))
            for name, res in scored.items()}  # fmt: skip


def score_by_centre(
    preds: Predictions, *, stride: int = 1, dataset: str | None = "totalcapture", camera_subset: str | None = None
) -> dict[str, Any]:
    """``{grid-centring mode: Results}``: each mode scored on its own frames alone, as if it had
    been evaluated by itself (overall rows, breakdowns, per-joint errors and frame counts of that
    mode only), in the order of :func:`centre_modes`. With one mode and one camera subset:
    ``{mode: score(preds)}``.

    With several camera subsets, each mode's frames of ``camera_subset`` alone (default: the
    first subset, ``all`` from the command line), never pooled over subsets; every (mode,
    subset) pair is in :func:`score_by_condition`. An unknown ``camera_subset`` is an
    :class:`~deepfuse.errors.ArgumentError` naming the ones evaluated.

    :func:`score` pools the modes (its ``grid_centre`` breakdown compares them): an overall
    figure over several centrings mixes them and counts each frame once per mode, so reports show
    these per-mode results instead."""
    modes = centre_modes(preds)
    subsets = list(dict.fromkeys(map(str, preds.meta["camera_subset"])))
    if camera_subset is not None and str(camera_subset) not in subsets:
        raise ArgumentError(
            f"camera_subset: {camera_subset!r} was not evaluated (have: {', '.join(subsets) or 'none'})"
        )
    if len(modes) <= 1 and len(subsets) <= 1:
        res = score(preds, stride=stride, dataset=dataset)
        return {modes[0] if modes else str(res.meta.get("grid_centre")): res}
    sub = str(camera_subset) if camera_subset is not None else subsets[0]
    return _score_pairs(preds, {mode: (mode, sub) for mode in modes}, stride, dataset)


# ------------------------------------------------------------------------------------------------
# 3. Reports
# ------------------------------------------------------------------------------------------------


def _data_paths(data: Any) -> list[Any]:
    """``data`` (one path or several) as a list; ArgumentError when it is empty or names one
    folder twice (compared after resolving ``..`` and links): its frames would count twice."""
    paths = [data] if isinstance(data, (str, os.PathLike)) else list(data)
    if not paths:
        raise ArgumentError("data: no shard folder or capture root given")
    seen: dict[Path, Any] = {}
    for p in paths:
        key = Path(p).resolve()
        if key in seen:
            same = f"{str(p)!r} is given twice" if str(seen[key]) == str(p) else (
                f"{str(seen[key])!r} and {str(p)!r} are the same folder")  # fmt: skip
            raise ArgumentError(f"data: {same}; every frame of it would be evaluated and counted twice")
        seen[key] = p
    return paths


def _check_mattes_root(mattes_root: Any) -> Path | None:
    """``mattes_root`` (None: the data's own root) as a Path, checked before any evaluation:
    :class:`~deepfuse.errors.MissingInputError` (a FileNotFoundError) when it does not exist,
    FormatError when it is a file or a folder without
    the TotalCapture layout's ``calibration.cal`` and ``mattes/`` (the MCV plot and the videos
    would be left out without a word). Messages name ``--mattes-root``."""
    if mattes_root is None:
        return None
    root = as_path(mattes_root, "--mattes-root", "folder")
    if not root.exists():
        raise MissingInputError(f"--mattes-root {root}: no such folder (expected a TotalCapture root with mattes/)")
    if not root.is_dir():
        raise FormatError(f"--mattes-root {root}: a file, not a folder (expected a TotalCapture root with mattes/)")
    missing = [n for n, ok in (("calibration.cal", (root / "calibration.cal").is_file()),
                               ("mattes/", (root / "mattes").is_dir())) if not ok]  # fmt: skip
    if missing:
        raise FormatError(f"--mattes-root {root}: not a TotalCapture root (no {' or '.join(missing)})")
    return root


def _output_folder(out_dir: Any, models: Sequence[Any]) -> Path:
    """The report folder (default ``<first weights' folder>/eval``);
    :class:`~deepfuse.errors.OutputPathError` naming ``out`` (``--out`` on the command line:
    :func:`~deepfuse._argnames.argument_name`) if it or a parent is a file or no file can be made
    there (checked before the evaluation: :func:`deepfuse._atomic.check_folder_target`)."""
    from ._atomic import check_folder_target

    if out_dir is None:
        out_dir = (Path(models[0].path).parent if models[0].path else Path("runs")) / "eval"
    return check_folder_target(out_dir, argument_name("out_dir", "out"), writable=True)


def _several_subsets(by_condition: Mapping[str, Any]) -> bool:
    """Whether the per-condition results come from more than one camera subset."""
    subs = {tuple(r.meta.get("camera_subsets") or ()) for r in by_condition.values()}
    return len(subs) > 1


def _condition_title(name: str, res: Any, several_subsets: bool) -> str:
    """A block's heading: ``Grid centre hull`` (one camera subset) or ``Grid centre hull,
    cameras odd (1,3,5,7)`` (the subset's camera numbers where they are known)."""
    if not several_subsets:
        return f"Grid centre {res.meta.get('grid_centre', name)}"
    subs = res.meta.get("camera_subsets") or []
    sub = subs[0] if len(subs) == 1 else name
    cams = res.meta.get("subset_cameras")
    nums = (
        f" ({','.join(map(str, cams))})"
        if isinstance(cams, list)
        else (" (every camera)" if cams == "all" and sub != "all" else "")
    )
    return f"Grid centre {res.meta.get('grid_centre', '?')}, cameras {sub}{nums}"


def format_results(results: Any, by_condition: Mapping[str, Any] | None = None, *, groups: bool = True) -> str:
    """The Markdown tables of an evaluation (:func:`deepfuse.metrics.format_table`): of
    ``results`` when there is one condition (one grid-centring mode, one camera subset); with
    several (``by_condition``, from :func:`score_by_condition`, or :func:`score_by_centre`'s
    ``{mode: Results}``), a side-by-side table of the overall errors per condition (with
    ``groups``), then one block per condition, each with its own header line (frames, centring
    and cameras of that condition), overall tables and (with ``groups``) breakdowns: never a
    figure that mixes centrings or camera subsets. ``results`` is then not shown (the pooled
    :func:`score` of several conditions would mix them)."""
    from .metrics import format_table

    if not by_condition or len(by_condition) < 2:
        return format_table(results, groups=groups, per_joint=False)
    names = list(by_condition)
    first = by_condition[names[0]]
    several = _several_subsets(by_condition)
    n = first.meta.get("num_frames", "?")
    if several:
        head = (f"Conditions (grid centre, camera subset): **{'; '.join(names)}**, each scored on its own (the same "
                f"{n} frames evaluated {len(names)} ways): one block per condition below\n")  # fmt: skip
    else:
        head = (f"Grid centres: **{', '.join(names)}**, each scored on its own (the same "
                f"{n} frames centred {len(names)} ways): one block per centring below\n")  # fmt: skip
    parts = [head]
    if groups:
        parts.append("\n" + _centre_table(by_condition, title="condition" if several else "grid centre") + "\n")
    for name, res in by_condition.items():
        parts.append(
            f"\n## {_condition_title(name, res, several)}\n\n" + format_table(res, groups=groups, per_joint=False)
        )
    return "".join(parts)


def _centre_table(by_condition: Mapping[str, Any], precision: int = 1, title: str = "grid centre") -> str:
    """``### Overall by <title>``: rows method x metric x joint set, a column per condition (its
    frame count in the header)."""
    from .metrics import METRICS

    labels = {"mpjpe": "MPJPE", "pa_mpjpe": "PA-MPJPE"}
    res0 = next(iter(by_condition.values()))
    cols = [f"{name} (n={res.meta.get('num_frames', '?')})" for name, res in by_condition.items()]
    lines = [f"### Overall by {title}", "", "| method | metric | joints | " + " | ".join(cols) + " |",
             "|---|---|---|" + "---:|" * len(cols)]  # fmt: skip
    for m in res0.stages:
        for mt in METRICS:
            for js in res0.joint_sets:
                cells = []
                for res in by_condition.values():
                    row = res.get(m, js, mt) if m in res.stages else None
                    cells.append("-" if row is None or row.value is None else f"{row.value:.{precision}f}")
                lines.append(f"| {m} | {labels.get(mt, mt)} | {js} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


#: The breakdowns of the pooled :func:`score` that compare conditions (kept in ``metrics.json``
#: when there are several; every other row of the pooled table mixes them).
_COMPARISON_KINDS = ("grid_centre", "camera_subset")


def comparison_table(results: Any, conds: Mapping[str, tuple[str, str]]) -> Any:
    """What ``metrics.json`` and ``EvalReport.results`` hold when there are several conditions
    ``conds`` (:func:`conditions`): the rows of the pooled ``results`` (:func:`score`) of its
    ``grid_centre`` and ``camera_subset`` breakdowns that have more than one group (the
    figures that compare the conditions), no overall, per-joint or other breakdown row (each
    of those would pool them); its meta adds ``conditions``: ``{name: {"grid_centre",
    "camera_subset"}}``. One condition: ``results`` itself."""
    from .metrics import Results

    if len(conds) < 2:
        return results
    kinds = [k for k in _COMPARISON_KINDS if len(results.groups(k)) > 1]
    rows = tuple(r for r in results.rows if r.breakdown in kinds)
    meta = {**results.meta, "conditions": {n: {"grid_centre": m, "camera_subset": c} for n, (m, c) in conds.items()}}
    return Results(rows, meta)


def _condition_slug(name: str, res: Any, several_subsets: bool) -> str:
    """The file-name part of a condition: its mode (one camera subset) or ``<mode>_<subset>``
    (:func:`_safe_name`)."""
    mode = str(res.meta.get("grid_centre", name))
    subs = res.meta.get("camera_subsets") or [name]
    return _safe_name(f"{mode}_{subs[0]}" if several_subsets else mode)


def _slugs(by_condition: Mapping[str, Any]) -> dict[str, str]:
    """``{condition: file-name part}``, distinct (a clash gets ``_2``, ``_3``, ...)."""
    several = _several_subsets(by_condition)
    out: dict[str, str] = {}
    for name, res in by_condition.items():
        base = slug = _condition_slug(name, res, several)
        k = 1
        while slug in out.values():
            k += 1
            slug = f"{base}_{k}"
        out[name] = slug
    return out


def _write_metrics(results: Any, by_condition: Mapping[str, Any] | None, out: Path) -> dict[str, str]:
    """``metrics.json`` and ``metrics.csv``: ``results`` as they are (one condition), or (several,
    ``results`` being :func:`comparison_table`'s) its rows plus one table per condition:
    ``metrics.json`` gets ``"conditions": {name: <results table>}`` beside its own ``meta`` /
    ``columns`` / ``rows``, ``metrics.csv`` a first column ``condition`` (empty on the rows that
    compare conditions)."""
    import csv
    import io
    import json

    from ._atomic import atomic_write_bytes
    from .metrics import RESULT_COLUMNS, result_rows, write_csv, write_json

    if not by_condition or len(by_condition) < 2:
        return {"json": str(write_json(results, out / "metrics.json")),
                "csv": str(write_csv(results, out / "metrics.csv"))}  # fmt: skip
    d = {**results.to_dict(), "conditions": {n: r.to_dict() for n, r in by_condition.items()}}
    files = {"json": str(atomic_write_bytes(out / "metrics.json",
                                            (json.dumps(d, indent=2, allow_nan=False) + "\n").encode("utf-8")))}  # fmt: skip
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=["condition", *RESULT_COLUMNS], lineterminator="\n")
    w.writeheader()
    for name, res in [("", results), *by_condition.items()]:
        for r in result_rows(res):
            v = r["value"]
            w.writerow({"condition": name, **r, "value": repr(float(v)) if v is not None else ""})
    files["csv"] = str(atomic_write_bytes(out / "metrics.csv", buf.getvalue().encode("utf-8")))
    return files


def read_conditions(path: str | os.PathLike) -> dict[str, Any]:
    """``{condition: Results}`` of a ``metrics.json`` that ``deepfuse evaluate`` wrote: its
    ``conditions`` (several conditions, see :func:`comparison_table`), else ``{its grid-centring
    mode: the table}``. :class:`~deepfuse.errors.FormatError` naming the file for anything else."""
    import json

    from .metrics import Results, read_json

    res = read_json(path)  # the checks of a results table, naming the file
    with open(path, "rb") as fh:
        d = json.loads(fh.read().decode("utf-8"))
    conds = d.get("conditions")
    if conds is None:
        return {str(res.meta.get("grid_centre", "unspecified")): res}
    if not isinstance(conds, Mapping):
        raise FormatError(f"'conditions' must be an object of results tables, got {type(conds).__name__}", path)
    out = {}
    for name, t in conds.items():
        try:
            out[str(name)] = Results.from_dict(t)
        except FormatError as exc:
            raise FormatError(f"conditions[{name!r}]: {exc}", path) from exc
    return out


def write_reports(results: Any, preds: Predictions, models: Sequence[Any], out: Path, *, plots: bool = True,
                  mattes_root: Any = None, max_sequence_plots: int = 3, render: bool = False,
                  render_cameras: Sequence[int] | None = None, by_centre: Mapping[str, Any] | None = None,
                  by_condition: Mapping[str, Any] | None = None) -> dict[str, str]:  # fmt: skip
    """Write ``metrics.json``, ``metrics.csv``, ``report.md``, ``predictions.npz`` and (with
    ``plots``) the PNG figures into ``out``. Returns ``{name: path}``; a failing plot is logged
    and recorded as ``files["plots_error"]``, never losing the numbers.

    results : :func:`score` of ``preds``. by_condition : ``{condition: Results}``
        (:func:`score_by_condition`; default: computed from ``preds`` when they hold several
        conditions, i.e. grid-centring modes and/or camera subsets; ``by_centre``, the older
        name, is taken for it where ``preds`` hold one camera subset). With one condition the
        files hold ``results``. With several, nothing pools them: ``report.md`` has one block
        per condition (:func:`format_results`), the per-joint figures are drawn per condition,
        ``per_joint_<joint set>_<mode>.png`` (one camera subset) or
        ``per_joint_<joint set>_<mode>_<subset>.png``, and ``metrics.json`` / ``.csv`` hold
        :func:`comparison_table` (the ``grid_centre`` / ``camera_subset`` breakdowns comparing
        them) plus every condition's own table (:func:`read_conditions` reads them back)."""
    conds = conditions(preds)
    if by_condition is None and by_centre is not None and len({s for _, s in conds.values()}) <= 1:
        by_condition = by_centre
    if by_condition is None and len(conds) > 1:
        by_condition = score_by_condition(preds, stride=int(results.meta.get("stride", 1)),
                                          dataset=results.meta.get("dataset"))  # fmt: skip
    several = by_condition is not None and len(by_condition) > 1
    table = comparison_table(results, conds) if several else results
    out.mkdir(parents=True, exist_ok=True)
    files = _write_metrics(table, by_condition if several else None, out)
    data = ", ".join(d["path"] for d in preds.data)
    text = (f"# Evaluation\n\nModels: {', '.join(f'{m.label} ({m.path})' for m in models)}\n\nData: {data}\n\n"
            f"{format_results(results, by_condition)}")  # fmt: skip
    files["report"] = str(_write_text(out / "report.md", text))
    # Any values: numpy >= 2.1 types ``**kwds`` beside its ``allow_pickle: bool`` keyword, which must not be
    # passed (before 2.1 it would be stored as one more array)
    arrays: dict[str, Any] = preds.arrays()
    from ._atomic import atomic_path

    with atomic_path(out / "predictions.npz") as tmp, open(tmp, "xb") as fh:  # a killed run leaves no half file
        np.savez_compressed(fh, **arrays)
    files["predictions"] = str(out / "predictions.npz")
    if plots:
        per = by_condition if several else None
        _optional(files, "plots",
                  lambda: _plots(results, arrays, preds, out, mattes_root, max_sequence_plots, per))  # fmt: skip
    if render:
        _optional(files, "render",
                  lambda: _render_videos(arrays, preds, out, mattes_root, render_cameras, max_sequence_plots))  # fmt: skip
    return files


def _optional(files: dict[str, str], kind: str, make: Callable[[], dict[str, str]]) -> None:
    """Add the files ``make()`` writes (plots, videos); a failure is logged and recorded as
    ``files[kind + "_error"]``, never raised: pictures must never lose the numbers."""
    try:
        files.update(make())
    except Exception as exc:
        log.warning("evaluation %s failed: %s: %s", kind, type(exc).__name__, exc)
        files[f"{kind}_error"] = f"{type(exc).__name__}: {exc}"


def _render_videos(arrays: dict, preds: Predictions, out: Path, mattes_root: Any, cameras: Sequence[int] | None,
                   max_seq: int) -> dict[str, str]:  # fmt: skip
    """``video_<S>_<seq>.mp4``: the first model's stage 2 beside the ground truth over the mattes
    (first centring mode and camera subset; mattes from ``mattes_root`` or the data's root)."""
    from .data.totalcapture import TotalCapture
    from .predict import FRAME_RATE, render_cameras, render_video

    root = mattes_root or (preds.data[0].get("dataset_root") if preds.data else None)
    if not root or not Path(root).is_dir():
        where = argument_name("mattes_root", "mattes_root")
        raise MissingInputError(
            f"{where}: no TotalCapture root with the mattes for the videos (got {root!r}; pass {where})"
        )
    pred = arrays[f"pred_{next(iter(preds.methods.values()))[1]}"]
    sel = (arrays["grid_centre"] == arrays["grid_centre"][0]) & (arrays["camera_subset"] == arrays["camera_subset"][0])
    files, tc = {}, TotalCapture(root)
    for s, q in list(dict.fromkeys(zip(arrays["subject"][sel].tolist(), arrays["sequence"][sel].tolist())))[:max_seq]:
        rows = np.flatnonzero(sel & (arrays["subject"] == s) & (arrays["sequence"] == q))
        rows = rows[np.argsort(arrays["frame"][rows])]
        fr = arrays["frame"][rows].astype(np.int64)
        seq = tc.open(s, q)
        step = float(np.median(np.diff(fr))) if len(fr) > 1 else 1.0
        show = render_cameras(cameras, len(seq.matte_cameras))
        p = render_video(
            seq, fr, pred[rows], out / f"video_{s}_{q}.mp4", show, FRAME_RATE / step, gt=arrays["gt"][rows]
        )
        files[f"video_{s}_{q}"] = str(p)
        seq.close()
    return files


def _write_text(path: Path, text: str) -> Path:
    from ._atomic import atomic_write_text

    return atomic_write_text(path, text)


def _plot_sequences(arrays: dict, methods: list[str], out: Path, max_seq: int) -> tuple[dict[str, str], list]:
    """Per-frame error along the sequences with the most partial frames (first centring mode and
    camera subset). Returns the files and the plotted (subject, sequence) pairs."""
    from .metrics import mpjpe
    from .plots import plot_sequence_errors

    mode, cams = arrays["grid_centre"][0], arrays["camera_subset"][0]
    sel = (arrays["grid_centre"] == mode) & (arrays["camera_subset"] == cams)
    seqs = list(dict.fromkeys(zip(arrays["subject"][sel].tolist(), arrays["sequence"][sel].tolist())))
    part = arrays["partial"].astype(bool)

    def rows(sq: tuple[str, str]) -> np.ndarray:
        return sel & (arrays["subject"] == sq[0]) & (arrays["sequence"] == sq[1])

    seqs.sort(key=lambda sq: -int(part[rows(sq)].sum()))
    files = {}
    for s, q in seqs[:max_seq]:
        m = np.flatnonzero(rows((s, q)))
        m = m[np.argsort(arrays["frame"][m])]
        errs = {k: mpjpe(arrays[f"pred_{k}"][m], arrays["gt"][m]).mean(axis=1) for k in methods}
        title = f"{s} {q}: MPJPE per frame (grid centre {mode}, cameras {cams})"
        p = plot_sequence_errors(errs, out / f"sequence_{s}_{q}.png", partial=part[m],
                                 frames=arrays["frame"][m].astype(float), title=title)  # fmt: skip
        files[f"sequence_{s}_{q}"] = str(p)
    return files, seqs


def _plot_skeletons(arrays: dict, names: dict[str, tuple[str, str]], seq: tuple[str, str], out: Path) -> str:
    """Ground truth beside each model's stage 2 (and stage 1 for a single model) on 4 frames."""
    from .plots import plot_skeletons

    s, q = seq
    am = (arrays["subject"] == s) & (arrays["sequence"] == q)
    am &= (arrays["grid_centre"] == arrays["grid_centre"][0]) & (arrays["camera_subset"] == arrays["camera_subset"][0])
    idx = np.flatnonzero(am)
    idx = idx[np.argsort(arrays["frame"][idx])]
    pick = idx[np.unique(np.linspace(0, idx.size - 1, min(4, idx.size)).round().astype(int))]
    if len(names) == 1:
        ((n1, n2),) = names.values()
        preds = {"stage 1": arrays[f"pred_{n1}"][pick], "stage 2": arrays[f"pred_{n2}"][pick]}
    else:
        preds = {label: arrays[f"pred_{n2}"][pick] for label, (_, n2) in names.items()}
    titles = [f"{s} {q} frame {int(f)}" for f in arrays["frame"][pick]]
    return str(plot_skeletons(arrays["gt"][pick], preds, out / "skeletons.png", titles=titles))


def _mcv_title(s: Sample, vol: np.ndarray, voxel_size: float | None) -> str:
    """The MCV figure's title: sequence, frame, grid (resolution, voxel size) and centring."""
    from .sample import subject_label

    r = vol.shape[-1]
    grid = f"{r}^3 voxels of {voxel_size:g} mm" if voxel_size else f"{r}^3 voxels"
    centre = "" if s.center is None else " at ({:.0f}, {:.0f}, {:.0f}) mm".format(*np.asarray(s.center, float))
    mode = f"{s.center_mode} centre" if s.center_mode else "centre"
    return f"{subject_label(s.subject)} {s.sequence} frame {s.frame}: {grid}, {mode}{centre}"


def _plot_mcv(first: dict, mattes_root: Any, out: Path) -> dict[str, str]:
    """The first evaluated frame's volume beside its mattes (shards: read from the dataset root),
    axes in grid-local mm (``first["voxel_size"]``), titled with the sequence, frame, grid and
    centring."""
    from .data.totalcapture import TotalCapture
    from .plots import plot_mcv_slices

    s: Sample = first["sample"]
    mats = s.mattes
    root = mattes_root or first.get("root")
    if mats is None and root and Path(root).is_dir():
        seq = TotalCapture(root).open(s.subject, s.sequence)
        mats = seq.mattes(s.frame)
        seq.close()
    if mats is None:
        log.info("no mattes for the MCV slice plot (pass mattes_root)")
        return {}
    vol = np.asarray(s.mcv)
    vs = first.get("voxel_size")
    p = plot_mcv_slices(mats, vol, out / "mcv_slices.png", hull=vol.min(axis=0),
                        camera_names=[f"cam{k + 1}" for k in range(vol.shape[0])], voxel_size=vs,
                        title=_mcv_title(s, vol, vs))  # fmt: skip
    return {"mcv_slices": str(p)}


def _plots(results: Any, arrays: dict, preds: Predictions, out: Path, mattes_root: Any, max_seq: int,
           by_condition: Mapping[str, Any] | None = None) -> dict:  # fmt: skip
    """The PNG figures. ``by_condition`` (several conditions): the per-joint bars per condition,
    ``per_joint_<joint set>_<mode>.png`` (one camera subset) or
    ``per_joint_<joint set>_<mode>_<subset>.png``, each from that condition's frames alone."""
    from .plots import plot_per_joint_errors

    names = preds.methods
    methods = [m for pair in names.values() for m in pair]
    files = {}
    slugs = _slugs(by_condition) if by_condition else {}
    several = by_condition is not None and _several_subsets(by_condition)
    for js in results.joint_sets:
        if not by_condition:
            p = plot_per_joint_errors(results, out / f"per_joint_{js}.png", joint_set=js, methods=methods)
            files[f"per_joint_{js}"] = str(p)
            continue
        for name, res in by_condition.items():
            title = (f"MPJPE per joint ({js}), {_condition_title(name, res, True).replace('Grid centre', 'grid centre:')}"
                     if several else None)  # fmt: skip
            p = plot_per_joint_errors(res, out / f"per_joint_{js}_{slugs[name]}.png", joint_set=js, methods=methods,
                                      title=title)  # fmt: skip
            files[f"per_joint_{js}_{slugs[name]}"] = str(p)
    series = methods[:1] + [n2 for _, n2 in names.values()] if len(names) > 1 else methods
    seq_files, seqs = _plot_sequences(arrays, series, out, max_seq)
    files.update(seq_files)
    if seqs:
        files["skeletons"] = _plot_skeletons(arrays, names, seqs[0], out)
    if preds.first:
        files.update(_plot_mcv(preds.first, mattes_root, out))
    return files


# ------------------------------------------------------------------------------------------------
# All three
# ------------------------------------------------------------------------------------------------


@dataclass
class EvalReport:
    """What :func:`evaluate_weights` returns: ``results`` (:class:`deepfuse.metrics.Results`,
    what ``metrics.json`` holds: with one condition its whole table; with several grid-centring
    modes and/or camera subsets only the ``grid_centre`` / ``camera_subset`` breakdowns that
    compare them, :func:`comparison_table`, no pooled overall row), ``files`` (``{name: path}``),
    ``num_frames`` (frames predicted: each frame once per grid-centring mode; the camera subsets
    predict the same frames again) and ``seconds`` (wall time)."""

    results: Any
    files: dict[str, str]
    num_frames: int
    seconds: float
    #: Human3.6M data: ``{method: {"p1/h36m17": ProtocolTable, ...}}`` (:mod:`deepfuse.h36m_protocols`);
    #: with several conditions the keys are ``"<condition>/p1/h36m17"`` (``"gt/p1/h36m17"``), one
    #: table per condition, never pooled (:func:`deepfuse.h36m_protocols.tables_by_condition`)
    protocols: dict | None = None
    #: what ``confidence.json`` holds (:func:`confidence_report`): ``{model label: statistics}``
    #: with one condition, ``{condition: {model label: statistics}}`` with several
    confidence: dict | None = None
    #: ``{grid-centring mode: Results}`` of that mode's frames alone (:func:`score_by_centre`), in
    #: the order evaluated; one mode: ``{mode: results}``. ``by_centre["hull"].value("stage2")`` is
    #: the overall MPJPE of hull centring. With several camera subsets: of the first subset's
    #: frames (``all`` from the command line); every subset is in ``by_condition``.
    by_centre: dict[str, Any] = field(default_factory=dict)
    #: ``{condition: Results}`` of each (grid-centring mode, camera subset)'s frames alone
    #: (:func:`score_by_condition`; names as :func:`conditions` gives them: ``"hull"`` with one
    #: camera subset, ``"hull, cameras odd"`` with several), in the order evaluated; the blocks of
    #: ``report.md`` and the printed tables. Empty: ``by_centre`` stands for it.
    by_condition: dict[str, Any] = field(default_factory=dict)
    #: ``{condition: {model label: statistics}}`` (:func:`confidence_by_condition`): each model's
    #: confidence against its error on each condition's frames alone
    confidence_by_condition: dict[str, dict] = field(default_factory=dict)

    @property
    def centre_modes(self) -> list[str]:
        """The grid-centring modes evaluated, in order."""
        return list(self.by_centre) or list(self.results.meta.get("grid_centre_modes") or [])

    @property
    def conditions(self) -> list[str]:
        """The conditions evaluated, in order (``by_condition``'s keys, else ``by_centre``'s)."""
        return list(self.by_condition or self.by_centre)

    @property
    def frames_per_centre(self) -> int:
        """Frames evaluated per grid-centring mode (``num_frames`` over the number of modes), which
        is also the number of frames of each condition."""
        return self.num_frames // max(len(self.centre_modes), 1)

    @property
    def methods(self) -> list[str]:
        """The methods of ``results`` (``"stage1"``, ``"stage2"``, baselines and compared models)
        in report order (the first row's first)."""
        return self.results.stages

    @property
    def frames_per_s(self) -> float | None:
        """Evaluated frames per wall-clock second (``num_frames / seconds``); None when no time
        was measured."""
        return self.num_frames / self.seconds if self.seconds > 0 else None


def evaluate_weights(
    weights: Any,
    data: str | os.PathLike | Sequence[str | os.PathLike],
    *,
    out_dir: str | os.PathLike | None = None,
    label: str | None = None,
    compare: Mapping[str, Any] | None = None,
    center: str | Sequence[str] | None = None,
    camera_subsets: Any = None,
    device: Any = None,
    baseline: bool = True,
    plots: bool = True,
    mattes_root: str | os.PathLike | None = None,
    progress: bool = False,
    max_sequence_plots: int = 3,
    render: bool = False,
    render_cameras: Sequence[int] | None = None,
    protocols: Sequence[int] | None = None,
    exclude_damaged: bool = False,
    root_relative: bool = False,
    **selection: Any,
) -> EvalReport:
    """Evaluate released weights on one or more datasets and write the report files.

    weights : a weights path (``.safetensors``, or a training checkpoint ``.pt``) or a
        :class:`~deepfuse.inference.LoadedModel`; label : its name (default ``fusion``/``vision``).
    compare : more models, ``{label: path}``, evaluated on the same frames.
    data : shard folder(s) and/or TotalCapture root(s), each at most once (ArgumentError for a
        folder named twice, however spelled). center : the centring mode(s), ``hull``, ``gt`` or
        ``gt_bbox`` (TotalCapture roots also ``previous``, or ``tracked``, its other name; default
        ``"hull"``, shards: the centring they were converted with); shards keep the mattes and are voxelised again
        around each centre. Several modes (``"hull,gt"``) are each scored on their own (see
        *conditions* below).
    mattes_root : the TotalCapture root whose mattes the MCV plot and the videos show (default:
        the data's own root, as recorded in the shards); checked before any evaluation
        (MissingInputError, a FileNotFoundError, when missing, FormatError for a file or a folder
        that is no such root).
    render : also write ``video_<S>_<seq>.mp4`` (stage 2 beside the ground truth over the mattes of
        ``render_cameras``, 1-based, default 4 spread evenly) for up to ``max_sequence_plots`` sequences.
    camera_subsets : ``{name: [camera numbers]}`` or ``["name=1,2,3", ...]``: frames are evaluated
        once per subset with the other cameras' channels zeroed. Default: all cameras.
    conditions : every (grid-centring mode, camera subset) pair is a condition
        (:func:`conditions`; named by the mode alone, ``"hull"``, with one camera subset, else
        ``"hull, cameras odd"``), each scored on its own frames and never pooled with another:
        ``EvalReport.by_condition`` (and ``by_centre``, per mode, of the first subset), one
        block per condition in ``report.md`` and the printed tables, per-joint figures
        ``per_joint_<joint set>_<mode>[_<subset>].png``, ``confidence.json`` per condition;
        ``metrics.json`` / ``.csv`` (and ``EvalReport.results``) then hold each condition's
        table and, pooled, only the ``grid_centre`` / ``camera_subset`` breakdowns that compare
        them (:func:`comparison_table`). With one condition every output is a single table.
    selection : :class:`Selection` fields (``split``, ``subjects``, ``sequences``, ``stride``,
        ``max_frames``, ``batch_size``). Bad arguments raise :class:`~deepfuse.errors.DeepfuseError`
        subclasses (a missing DATA folder or ``mattes_root``: :class:`~deepfuse.errors.MissingInputError`,
        also a ``FileNotFoundError``) before any frame is processed; a selection that
        leaves no frame raises :class:`EmptySelectionError` (a ``ValueError``) before anything is
        written.
    protocols, exclude_damaged, root_relative : Human3.6M data (17-joint models): the protocol
        tables to add (default both, 1 and 2; ``()`` none), whether the damaged S9 trials are left
        out of them (default kept, as in the paper) and whether errors are taken after moving both
        poses' hips to the origin (default absolute world positions); written to
        ``protocols.json`` / ``protocols.md`` (:mod:`deepfuse.h36m_protocols`), one set of tables
        per condition (centring mode x camera subset) when there are several.
    """
    with _repeats_silenced(_READER_LOGGERS):
        return _evaluate_weights(weights, data, out_dir=out_dir, label=label, compare=compare, center=center,
                                 camera_subsets=camera_subsets, device=device, baseline=baseline, plots=plots,
                                 mattes_root=mattes_root, progress=progress, max_sequence_plots=max_sequence_plots,
                                 render=render, render_cameras=render_cameras, protocols=protocols,
                                 exclude_damaged=exclude_damaged, root_relative=root_relative, **selection)  # fmt: skip


#: The data readers' loggers whose notes (frame counts that differ, several matte sources, ...)
#: an evaluation would repeat each time it opens a sequence again (the MCV plot, the videos).
_READER_LOGGERS = ("deepfuse.data.totalcapture", "deepfuse.data.mattes")


@contextlib.contextmanager
def _repeats_silenced(names: Sequence[str]) -> Iterator[None]:
    """Within the block, a message the loggers ``names`` have already passed once is dropped:
    an evaluation that opens a sequence again for its figures logs its notes once."""
    seen: set[tuple[int, str]] = set()

    def once(record: logging.LogRecord) -> bool:
        key = (record.levelno, record.getMessage())
        if key in seen:
            return False
        seen.add(key)
        return True

    loggers = [logging.getLogger(n) for n in names]
    for lg in loggers:
        lg.addFilter(once)
    try:
        yield
    finally:
        for lg in loggers:
            lg.removeFilter(once)


def _evaluate_weights(weights: Any, data: Any, *, out_dir: Any, label: str | None, compare: Any, center: Any,
                      camera_subsets: Any, device: Any, baseline: bool, plots: bool, mattes_root: Any,
                      progress: bool, max_sequence_plots: int, render: bool, render_cameras: Any, protocols: Any,
                      exclude_damaged: bool, root_relative: bool, **selection: Any) -> EvalReport:  # fmt: skip
    """:func:`evaluate_weights` itself."""
    t0 = time.perf_counter()
    sel = Selection(**selection)
    modes = parse_center_modes(center)
    paths = _data_paths(data)
    mattes_root = _check_mattes_root(mattes_root)
    models = load_models(weights, compare, label, device)
    out = _output_folder(out_dir, models)
    if render:
        from .predict import render_cameras as _check_cameras

        _check_cameras(render_cameras, models[0].spec.num_cameras)
    sources = [open_source(p, sel, models, modes) for p in paths]
    preds = collect_predictions(models, sources, camera_subsets=camera_subsets, baseline=baseline, progress=progress)
    h36m = models[0].spec.joint_set == "h36m17"
    results = score(preds, stride=sel.stride, dataset="totalcapture" if models[0].spec.num_joints == 21 else None)
    tables = _protocol_tables(preds, protocols, exclude_damaged, root_relative) if h36m else None
    seconds = time.perf_counter() - t0
    results = results.with_meta(
        models={m.label: {"path": m.path, "vision_only": bool(m.config.vision_only), "methods": list(preds.methods[m.label]),
                          "config": m.config.to_dict(), "input_spec": m.spec.to_dict(), "training": m.extra} for m in models},
        data=preds.data, seconds=seconds,
        grid_centre_note="the grid centre of every frame is in the grid_centre breakdown; 'gt' uses ground truth (reproduction only)",
    )  # fmt: skip
    conds = conditions(preds)
    shared = {m: results.meta[m] for m in ("models", "data", "seconds")}
    if len(conds) > 1:
        subsets = {s for _, s in conds.values()}
        per = score_by_condition(preds, stride=sel.stride, dataset=results.meta.get("dataset"))
        by_condition = {k: r.with_meta(**shared) for k, r in per.items()}
        first = next(iter(conds.values()))[1]
        by_centre = ({conds[k][0]: r for k, r in by_condition.items() if conds[k][1] == first} if len(subsets) > 1
                     else dict(by_condition))  # fmt: skip
    else:
        by_condition = {next(iter(conds)): results}
        by_centre = dict(by_condition)
    files = write_reports(results, preds, models, out, plots=plots, mattes_root=mattes_root,
                          max_sequence_plots=max_sequence_plots, render=render, render_cameras=render_cameras,
                          by_condition=by_condition)  # fmt: skip
    if tables is not None:
        files.update(_write_protocols(tables, out))
    conf_by = confidence_by_condition(preds, models)
    conf = _confidence_file(conf_by)
    from ._atomic import atomic_write_json

    files["confidence"] = str(atomic_write_json(out / "confidence.json", conf, indent=1))
    if plots:
        _optional(files, "confidence_plots", lambda: _confidence_plots(preds, models, out))
    report = results if len(conds) < 2 else comparison_table(results, conds)
    return EvalReport(report, files, preds.num_frames, seconds, tables, conf, by_centre, by_condition, conf_by)


def _subset_cameras(preds: Predictions, subset: str) -> list[int] | str | None:
    """The camera numbers of ``subset`` as recorded (``"all"`` for every camera, None unknown)."""
    if subset not in preds.subsets:
        return None
    cams = preds.subsets[subset]
    return "all" if cams is None else list(cams)


def _confidence_plots(preds: Predictions, models: Sequence[Any], out: Path) -> dict[str, str]:
    """``expected_vs_error_<label>.png`` for each model with a confidence calibration (several
    conditions: ``expected_vs_error_<label>_<condition>.png``, one per condition, each of its
    own frames)."""
    from .confidence import plot_expected_error

    conds = conditions(preds)
    several_subsets = len({s for _, s in conds.values()}) > 1
    slug = {n: n if not several_subsets else f"{m}_{s}" for n, (m, s) in conds.items()}
    files = {}
    for m in models:
        if m.confidence_calibration is None:
            continue
        for name, (mode, sub) in conds.items():
            c, e = preds.stage2_confidence(preds.methods[m.label][1], grid_centre=mode, camera_subset=sub)
            if c.shape[0] < 3:
                continue
            key = (
                f"expected_vs_error_{m.label}"
                if len(conds) < 2
                else _safe_name(f"expected_vs_error_{m.label}_{slug[name]}")
            )
            where = "" if len(conds) < 2 else f", {name}"
            p = plot_expected_error(m.confidence_calibration.expected_error(c), e, out / f"{key}.png",
                                    title=f"{m.label}: stage-2 joint error vs expected error ({c.shape[0]} frames{where})")  # fmt: skip
            files[key] = str(p)
    return files


def _safe_name(name: str) -> str:
    """``name`` with anything but letters, digits, ``_``, ``-`` and ``.`` made ``_`` (a file name)."""
    import re

    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


def confidence_by_condition(preds: Predictions, models: Sequence[Any]) -> dict[str, dict[str, dict]]:
    """``{condition: {model label: statistics}}``: :func:`confidence_report` of each condition
    (:func:`conditions`: grid-centring mode and camera subset) on its own frames alone."""
    return {name: confidence_report(preds, models, grid_centre=mode, camera_subset=sub)
            for name, (mode, sub) in conditions(preds).items()}  # fmt: skip


def _confidence_file(by_condition: Mapping[str, dict]) -> dict:
    """What ``confidence.json`` holds: ``{model label: statistics}`` (one condition) or
    ``{condition: {model label: statistics}}`` (several), never statistics of pooled conditions."""
    if len(by_condition) == 1:
        return next(iter(by_condition.values()))
    return dict(by_condition)


def confidence_report(
    preds: Predictions, models: Sequence[Any], *, grid_centre: str | None = None, camera_subset: str | None = None
) -> dict[str, dict]:
    """Per model, how its stage-2 confidence goes with the error on the evaluated frames:
    :func:`~deepfuse.confidence.confidence_error_correlation` and, for weights with a confidence
    calibration, ``expected_error`` (:func:`~deepfuse.confidence.expected_error_stats`). The
    frames: those of ``camera_subset`` (default: the first subset) and ``grid_centre`` (default:
    every mode); :func:`confidence_by_condition` takes each condition alone, as ``deepfuse
    evaluate`` does. A model with fewer than 3 such frames is left out."""
    from . import confidence as cf

    out: dict[str, dict] = {}
    for m in models:
        c, e = preds.stage2_confidence(preds.methods[m.label][1], grid_centre=grid_centre, camera_subset=camera_subset)
        if c.shape[0] < 3:
            continue
        st: dict[str, Any] = cf.confidence_error_correlation(c, e)  # + the calibration entries
        cal = m.confidence_calibration
        st["calibrated"] = cal is not None
        if cal is not None:
            st["expected_error"] = cf.expected_error_stats(cal.expected_error(c), e)
            st["calibration_source"] = cal.source
        out[m.label] = st
    return out


def _protocol_tables(preds: Predictions, protocols: Any, exclude_damaged: bool, root_relative: bool) -> dict | None:
    """Human3.6M protocol tables of the predictions (None: no protocol asked for)."""
    from .h36m_protocols import tables_from_predictions

    chosen = (1, 2) if protocols is None else tuple(int(p) for p in protocols)
    bad = [p for p in chosen if p not in (1, 2)]
    if bad:
        raise ArgumentError(f"protocols: expected 1 and/or 2, got {bad[0]}")
    if not chosen:
        return None
    return tables_from_predictions(
        preds, protocols=chosen, exclude_damaged=exclude_damaged, root_relative=root_relative
    )


def _write_protocols(tables: dict, out: Path) -> dict[str, str]:
    from ._atomic import atomic_write_json
    from .h36m_protocols import format_tables

    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "protocols.json", {m: {k: t.to_dict() for k, t in tabs.items()} for m, tabs in tables.items()},
                      indent=1)  # fmt: skip
    text = "".join(f"## Human3.6M protocols, {js}\n\n{format_tables(tables, js)}\n" for js in ("h36m17", "h36m14"))
    return {"protocols_json": str(out / "protocols.json"), "protocols_md": str(_write_text(out / "protocols.md", text))}


# ------------------------------------------------------------------------------------------------
# CLI
# ------------------------------------------------------------------------------------------------


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``deepfuse evaluate``, defined in :mod:`deepfuse._cli_args` (argparse only, so
    that ``--help`` imports nothing heavy)."""
    from ._cli_args import configure_evaluate

    configure_evaluate(parser)


def parse_csv_list(text: str | None) -> list[str] | None:
    """``"a, b,,c"`` -> ``["a", "b", "c"]``; ``None`` stays ``None`` (the option was not given)."""
    return None if text is None else [s.strip() for s in text.split(",") if s.strip()]


def _compare_arg(items: Sequence[str]) -> dict[str, str]:
    compare = {}
    for item in items:
        lab, sep, path = item.partition("=")
        if not sep or not lab or not path:
            raise ArgumentError(f"--compare expects LABEL=CHECKPOINT, got {item!r}")
        compare[lab] = path
    return compare


#: :func:`evaluate_weights`'s arguments by the names a ``deepfuse evaluate`` user typed them (its
#: errors name these: ``--out: f is a file, not a folder``; the Python API keeps ``out: ...``)
CLI_NAMES = {"out_dir": "--out", "device": "--device", "render_cameras": "--render-cameras",
             "camera_subsets": "--camera-subset", "data": "DATA", "mattes_root": "--mattes-root",
             "weights": "CHECKPOINT"}  # fmt: skip


def run_cli(args: argparse.Namespace) -> int:
    """``deepfuse evaluate``: run :func:`evaluate_weights` with the parsed command-line options,
    print the metrics table (and the Human3.6M protocol tables and confidence statistics when
    there are any) and where the files went. Returns the exit status, 0; bad input raises the
    library's errors, which the CLI turns into a one-line message and exit status 1 or 2. Errors
    about an argument name the option (:data:`CLI_NAMES`: ``--out``), not the Python parameter."""
    with argument_names(CLI_NAMES):
        return _run_cli(args)


def _run_cli(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.ERROR, format="%(levelname)s %(name)s: %(message)s")
    set_cli_threads(args.threads)
    report = evaluate_weights(
        args.checkpoint, args.data, out_dir=args.out, label=args.label, compare=_compare_arg(args.compare),
        split=args.split, subjects=parse_csv_list(args.subjects), sequences=parse_csv_list(args.sequences),
        center=args.grid_centre, stride=args.stride, max_frames=args.max_frames,
        camera_subsets=["all="] + list(args.camera_subset) if args.camera_subset else None,
        batch_size=args.batch_size, device=args.device, baseline=not args.no_baseline, plots=not args.no_plots,
        mattes_root=args.mattes_root, progress=not args.no_progress and sys.stderr.isatty(),
        render=args.render, render_cameras=args.render_cameras,
        protocols=getattr(args, "protocols", None), exclude_damaged=getattr(args, "exclude_damaged", False),
        root_relative=getattr(args, "root_relative", False),
    )  # fmt: skip

    per = report.by_condition or report.by_centre
    print(format_results(report.results if len(per) < 2 else next(iter(per.values())), per, groups=False))
    if report.protocols:
        from .h36m_protocols import format_tables

        print(format_tables({m: t for m, t in report.protocols.items() if m == "stage2"} or report.protocols))
    conf_by = report.confidence_by_condition or {"": report.confidence or {}}
    for cond, stats in conf_by.items():
        for lab, st in stats.items():
            line = f"{lab}{f' ({cond})' if len(conf_by) > 1 else ''}: confidence vs error Spearman {st['spearman']:.3f}"
            if "expected_error" in st:
                x = st["expected_error"]
                line += (f"; expected error vs error Spearman {x['spearman']:.3f}, mean |expected - actual| "
                         f"{x['mean_abs_diff_mm']:.1f} mm (each joint's mean error alone: "
                         f"{x.get('spearman_joint_level', float('nan')):.3f})")  # fmt: skip
            print(line)
    modes, conds = report.centre_modes, report.conditions
    if len(conds) > len(modes):  # several camera subsets
        frames = f"{report.frames_per_centre} frames x {len(conds)} conditions ({'; '.join(conds)})"
    elif len(modes) > 1:
        frames = f"{report.frames_per_centre} frames x {len(modes)} grid centrings ({', '.join(modes)})"
    else:
        frames = f"{report.num_frames} frames"
    print(f"{frames} in {report.seconds:.1f} s; files in {Path(report.files['json']).parent}")
    return 0
