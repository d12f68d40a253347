"""``deepfuse calibrate``: fit the per-joint confidence calibration of released weights on frames
with ground truth (by default the held-out validation split) and store it with the weights.

Training already does this on its validation split (``train.calibrate_confidence``); this command
is for weights trained before, or for calibrating on data of one's own studio. The calibration
(:class:`deepfuse.confidence.ConfidenceCalibration`) maps each joint's raw heatmap confidence to
an expected error in mm; ``deepfuse predict`` and :class:`deepfuse.Estimator` then report it.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .errors import ArgumentError
from .evaluation import Selection, collect_predictions, load_models, open_source, parse_center_modes, parse_csv_list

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
    out : where to write the calibrated weights (default: ``weights`` itself, atomically).
    center : the grid centring (default as :func:`evaluate_weights`: use the test's);
    selection : :class:`Selection` fields; the default split is ``val`` (the held-out end of
    the training sequences): never calibrate on the frames the model is then tested on.
    Returns ``{"weights", "pairs", "source", "in_sample"}`` (``in_sample``: the expected-error
    statistics on the calibration frames themselves, optimistic by construction).
    """
    from . import confidence as cf
    from .weights import add_calibration

    path = Path(weights)
    if path.suffix != ".safetensors":
        raise ArgumentError(f"weights: expected released weights (.safetensors), got {path.name!r}")
    selection.setdefault("split", "val")
    sel = Selection(**selection)
    modes = parse_center_modes(center)
    models = load_models(path, None, None, device)
    paths = [data] if isinstance(data, (str, os.PathLike)) else list(data)
    if not paths:
        raise ArgumentError("data: no shard folder or capture root given")
    sources = [open_source(p, sel, models, modes) for p in paths]
    preds = collect_predictions(models, sources, baseline=False, progress=progress)
    if preds.num_frames == 0:
        raise ArgumentError(f"no frames to calibrate on (split {sel.split!r}; check the split, subjects, sequences)")
    c, e = preds.stage2_confidence(preds.methods[models[0].label][1])
    where = ", ".join(str(p) for p in paths)
    cal = cf.ConfidenceCalibration.fit(c, e, bins=bins, source=f"{where}, split {sel.split!r}, "
                                                               f"{'/'.join(s.info['grid_centre'] for s in sources)} centring")  # fmt: skip
    dest = add_calibration(path, cal, out)
    return {"weights": str(dest), "pairs": cal.pairs, "source": cal.source,
            "in_sample": cf.expected_error_stats(cal.expected_error(c), e)}  # fmt: skip


def run_cli(args: argparse.Namespace) -> int:
    """``deepfuse calibrate``."""
    logging.basicConfig(level=logging.ERROR, format="%(levelname)s %(name)s: %(message)s")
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
