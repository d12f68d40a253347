"""``deepfuse synth OUT``: generate a synthetic capture in the TotalCapture layout."""

from __future__ import annotations

import argparse
import json
import sys


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``deepfuse synth``, defined in :mod:`deepfuse._cli_args` (argparse only, so
    that ``--help`` imports nothing heavy)."""
    from .._cli_args import configure_synth

    configure_synth(parser)


def _run_h36m(args: argparse.Namespace) -> int:
    from .h36m import DEFAULT_NOISE, SUBJECTS, generate_h36m

    root = generate_h36m(
        args.out,
        subjects=args.subjects or SUBJECTS,
        frames=args.frames or 8,
        seed=args.seed,
        render_scale=0.5 if args.render_scale is None else args.render_scale,
        noise=None if args.clean else DEFAULT_NOISE,
        calibration=args.calibration,
        progress=not args.no_progress,
    )
    print(f"wrote a synthetic Human3.6M archive to {root}")
    return 0


def run_cli(args: argparse.Namespace) -> int:
    if args.dataset == "h36m":
        return _run_h36m(args)
    from .imus import ImuNoise
    from .pipeline import generate
    from .render import MatteNoise

    seqs = args.sequences
    if seqs is not None and len(seqs) == 1:
        seqs = seqs[0]
    try:
        summary = generate(
            args.out,
            subjects=args.subjects or [1, 2, 3, 4, 5],
            sequences=seqs,
            frames=args.frames,
            seed=args.seed,
            render_scale=0.25 if args.render_scale is None else args.render_scale,
            matte_format=args.matte_format,
            progress=not args.no_progress,
            workers=args.workers,
            matte_noise=None if args.clean else MatteNoise(),
            imu_noise=None if args.clean else ImuNoise(),
            frame_mismatch=not args.no_frame_mismatch,
            aux_fields=args.aux_fields,
            crf=args.crf,
        )
    except ValueError as exc:
        print(f"deepfuse synth: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(summary, indent=1, default=float))
    else:
        t = summary["times"]
        print(
            f"wrote {len(summary['sequences'])} sequences, {summary['frames']} frames, {summary['images']} mattes "
            f"to {summary['out_dir']} in {summary['seconds']:.1f} s ({summary['frames_per_s']:.0f} frames/s, "
            f"{summary['workers']} workers; render {t['render']:.1f} s, encode {t['encode']:.1f} s, "
            f"motion+imu {t['motion'] + t['imu']:.1f} s, text {t['text']:.1f} s)"
        )
    return 0
