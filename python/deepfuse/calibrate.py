"""``deepfuse calibrate``: fit the per-joint confidence calibration of released weights on frames
with ground truth (by default the held-out validation split) and store it with the weights.

Training already does this on its validation split (``train.calibrate_confidence``); this command
is for weights trained before, or for calibrating on data of one's own studio. The calibration
(:class:`deepfuse.confidence.ConfidenceCalibration`) maps each joint's raw heatmap confidence to
an expected error in mm; ``deepfuse predict`` and :class:`deepfuse.Estimator` then report it.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ._argnames import argument_name, argument_names
from ._atomic import check_target
from ._threads import set_cli_threads
from .errors import ArgumentError, DTypeError, MissingInputError
from .evaluation import (
    EmptySelectionError,
    Selection,
    collect_predictions,
    load_models,
    open_source,
    parse_center_modes,
    parse_csv_list,
)

#: The fewest frames a calibration is fitted on (each joint needs 2 (confidence, error) pairs).
MIN_FRAMES = 2

__all__ = ["calibrate_weights", "run_cli"]


def calibrate_weights(
    weights: str | os.PathLike,
    data: str | os.PathLike | Sequence[str | os.PathLike],
    *,
    out: str | os.PathLike | None = None,
    center: str | Sequence[str] | None = None,
    bins: int = 10,
    device: Any = None,
    progress: bool = False,
    **selection: Any,
) -> dict[str, Any]:
    """Fit the per-joint confidence calibration of released weights on frames with ground truth
    and store it with the weights (:func:`deepfuse.weights.add_calibration`).

    weights : a ``.safetensors`` file; data : shard folder(s) (``deepfuse convert`` output) and/or
    TotalCapture-format root(s) with ground truth;
    out : where to write the calibrated weights, a ``.safetensors`` file (default: ``weights``
    itself, atomically).
    center : the grid centring (default as :func:`evaluate_weights`: use the test's);
    bins : confidence groups per joint (a positive integer, :meth:`ConfidenceCalibration.fit`);
    selection : :class:`Selection` fields; the default split is ``val`` (the held-out end of
    the training sequences): never calibrate on the frames the model is then tested on.
    Returns ``{"weights", "pairs", "source", "in_sample"}`` (``in_sample``: the expected-error
    statistics on the calibration frames themselves, optimistic by construction).

    The arguments, ``out`` (or the weights' folder: not a folder, not below a file, writable)
    and the data paths' presence are checked before the weights load. Raises
    :class:`ArgumentError` for bad arguments (exit status 2 on the command line),
    :class:`~deepfuse.errors.OutputPathError` for an ``out`` (or weights folder) that cannot be
    written, :class:`~deepfuse.errors.MissingInputError` (a ``FileNotFoundError``) for missing
    data or weights, naming the argument (``data: <path>: no such shard folder ...``), and
    :class:`~deepfuse.evaluation.EmptySelectionError` (a ``ValueError``) for fewer than
    :data:`MIN_FRAMES` frames selected (exit status 1 for these three).
    """
    from . import confidence as cf
    from .weights import add_calibration

    for param, value in (("weights", weights), ("out", out)):
        if value is None and param == "out":
            continue
        name = argument_name(param, param)  # "WEIGHTS", "--out" on the command line (run_cli)
        if not isinstance(value, (str, os.PathLike)) or not isinstance(os.fspath(value), str):
            raise DTypeError(f"{name}: expected a file path (str or os.PathLike), got {type(value).__name__}")
        if param == "out":  # a folder or a file's child is named as such, before its suffix
            check_target(value, name, writable=True)
        if Path(value).suffix != ".safetensors":
            raise ArgumentError(f"{name}: expected released weights (.safetensors), got {Path(value).name!r}")
    path = Path(weights)
    if out is None:  # the calibrated weights replace the file: its folder must take a new file
        check_target(path, argument_name("weights", "weights"), writable=True)
    bins = cf.check_bins(bins)
    fields = {f.name for f in dataclasses.fields(Selection)}
    unknown = sorted(set(selection) - fields)
    if unknown:
        raise ArgumentError(f"calibrate_weights: unknown selection field(s) {', '.join(unknown)}; "
                            f"expected {', '.join(sorted(fields))}")  # fmt: skip
    selection.setdefault("split", "val")
    sel = Selection(**selection)  # DTypeError / ArgumentError naming the field
    modes = parse_center_modes(center)
    paths = [data] if isinstance(data, (str, os.PathLike)) else list(data or [])
    if not paths:
        raise ArgumentError("data: no shard folder or capture root given")
    bad = [p for p in paths if not isinstance(p, (str, os.PathLike))]
    if bad:
        raise DTypeError(f"data: expected folder paths (str or os.PathLike), got {type(bad[0]).__name__}")
    missing = [p for p in paths if not Path(p).exists()]
    if missing:
        raise MissingInputError(
            f"{argument_name('data', 'data')}: {missing[0]}: no such shard folder or TotalCapture root"
        )
    models = load_models(path, None, None, device)
    sources = [open_source(p, sel, models, modes) for p in paths]
    preds = collect_predictions(models, sources, baseline=False, progress=progress)
    if preds.num_frames == 0:
        raise EmptySelectionError(f"no frames to calibrate on (split {sel.split!r}; check the split, subjects, "
                                  "sequences)")  # fmt: skip
    if preds.num_frames < MIN_FRAMES:
        raise EmptySelectionError(f"{preds.num_frames} frame to calibrate on (split {sel.split!r}): need at least "
                                  f"{MIN_FRAMES} (check the split, subjects, sequences, stride, max-frames)")  # fmt: skip
    c, e = preds.stage2_confidence(preds.methods[models[0].label][1])
    where = ", ".join(str(p) for p in paths)
    cal = cf.ConfidenceCalibration.fit(c, e, bins=bins, source=f"{where}, split {sel.split!r}, "
                                                               f"{'/'.join(s.info['grid_centre'] for s in sources)} centring")  # fmt: skip
    dest = add_calibration(path, cal, out)
    return {"weights": str(dest), "pairs": cal.pairs, "source": cal.source,
            "in_sample": cf.expected_error_stats(cal.expected_error(c), e)}  # fmt: skip


#: :func:`calibrate_weights`'s arguments by the names a ``deepfuse calibrate`` user typed them (its
#: errors name these: ``--out: f is a folder, not a file``; the Python API keeps ``out: ...``)
CLI_NAMES = {"weights": "WEIGHTS", "data": "DATA", "out": "--out", "device": "--device"}


def run_cli(args: argparse.Namespace) -> int:
    """``deepfuse calibrate``: :func:`calibrate_weights` with the options of ``args``, then what it
    fitted. Errors about an argument name the option (:data:`CLI_NAMES`: ``--out``, ``WEIGHTS``,
    ``DATA``)."""
    with argument_names(CLI_NAMES):
        return _run_cli(args)


def _run_cli(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.ERROR, format="%(levelname)s %(name)s: %(message)s")
    set_cli_threads(args.threads)
    r = calibrate_weights(
        args.weights, args.data, out=args.out, center=args.grid_centre, bins=args.bins, device=args.device,
        progress=not args.no_progress and sys.stderr.isatty(), split=args.split,
        subjects=parse_csv_list(args.subjects), sequences=parse_csv_list(args.sequences), stride=args.stride,
        max_frames=args.max_frames, batch_size=args.batch_size,
    )  # fmt: skip

    x = r["in_sample"]
    print(f"confidence calibration fitted on {r['pairs']} joints ({r['source']}); on those frames expected error vs "
          f"error Spearman {x['spearman']:.3f}, mean |expected - actual| {x['mean_abs_diff_mm']:.1f} mm (in sample)")  # fmt: skip
    print(f"written to {r['weights']}")
    return 0
