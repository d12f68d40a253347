"""``deepfuse synth OUT``: generate a synthetic capture in the TotalCapture layout."""

from __future__ import annotations

import argparse
import json
import sys


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", help="output folder (created)")
    parser.add_argument(
        "--subjects",
        type=int,
        nargs="+",
        default=[1, 2, 3, 4, 5],
        metavar="N",
        help="subject indices (default: 1 2 3 4 5)",
    )
    parser.add_argument(
        "--sequences", nargs="+", default=None, metavar="NAME",
        help="sequence names for every subject (e.g. walking1 acting3), or one preset: demo (default), full, train, test",
    )  # fmt: skip
    parser.add_argument("--frames", type=int, default=None, help="frames per sequence at 60 Hz (default: the preset's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--render-scale",
        type=float,
        default=0.25,
        help="matte resolution relative to 1920x1080 (default 0.25 -> 480x270)",
    )
    parser.add_argument(
        "--format",
        choices=("mp4", "png"),
        default="mp4",
        dest="matte_format",
        help="mattes as lossy video or PNG folders",
    )
    parser.add_argument("--workers", type=int, default=None, help="worker processes (default: one per CPU)")
    parser.add_argument("--crf", type=int, default=23, help="x264 quality, higher is lossier (default 23)")
    parser.add_argument("--clean", action="store_true", help="no matte or IMU noise")
    parser.add_argument("--no-frame-mismatch", action="store_true", help="give every stream exactly --frames frames")
    parser.add_argument("--aux-fields", action="store_true", help="also write *_Xsens_AuxFields.sensors with gyro")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def run_cli(args: argparse.Namespace) -> int:
    from .imus import ImuNoise
    from .pipeline import generate
    from .render import MatteNoise

    seqs = args.sequences
    if seqs is not None and len(seqs) == 1:
        seqs = seqs[0]
    try:
        summary = generate(
            args.out,
            subjects=args.subjects,
            sequences=seqs,
            frames=args.frames,
            seed=args.seed,
            render_scale=args.render_scale,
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
