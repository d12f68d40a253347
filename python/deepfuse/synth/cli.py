"""``deepfuse synth OUT``: generate a synthetic capture in the TotalCapture layout."""

from __future__ import annotations

import argparse
import json

from .._cli_args import option_needs
from .._words import count as _count
from .._words import stderr_line
from ..errors import ArgumentError, one_line


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``deepfuse synth``, defined in :mod:`deepfuse._cli_args` (argparse only, so
    that ``--help`` imports nothing heavy)."""
    from .._cli_args import configure_synth

    configure_synth(parser)


#: options of the TotalCapture generator that --dataset h36m has no use for: (attribute, flag,
#: why); their defaults come from the parser itself
_NOT_H36M = (
    ("workers", "--workers", "it writes in one process"),
    ("matte_format", "--format", "Human3.6M masks are MATLAB v7.3 .mat files"),
    ("crf", "--crf", "no video is encoded"),
    ("no_frame_mismatch", "--no-frame-mismatch", "trial lengths follow the real archive's"),
    ("aux_fields", "--aux-fields", "Human3.6M has no IMUs"),
    ("aux_fields_layout", "--aux-fields-layout", "Human3.6M has no IMUs"),
)


def _synth_defaults() -> argparse.Namespace:
    """The defaults of ``deepfuse synth``'s options, from its own parser (no copies to drift)."""
    from .._cli_args import configure_synth

    p = argparse.ArgumentParser()
    configure_synth(p)
    return p.parse_args(["OUT"])


_PRESETS = ("demo", "full")


def _h36m_actions(sequences: list[str] | None) -> list[str] | None:
    """--sequences as Human3.6M actions (None: all 15; the presets demo / full: all)."""
    if not sequences or (len(sequences) == 1 and sequences[0].lower() in _PRESETS):
        return None
    for name in sequences:
        if name.lower() in ("train", "test"):
            raise ArgumentError(
                f"--sequences {name}: TotalCapture presets do not apply to --dataset h36m; give actions "
                "(e.g. Directions,Walking) or subjects (--subjects; protocol splits are by subject)"
            )
    return list(sequences)


def _run_h36m(args: argparse.Namespace) -> int:
    from .h36m import DEFAULT_NOISE, FPS, SUBJECTS, check_h36m_render_scale, generate_h36m, sequence_names
    from .pipeline import check_frames

    defaults = _synth_defaults()
    bad = [f"{flag} ({why})" for attr, flag, why in _NOT_H36M
           if getattr(args, attr, getattr(defaults, attr)) != getattr(defaults, attr)]  # fmt: skip
    if bad:
        raise ArgumentError(f"options that do not apply to --dataset h36m: {'; '.join(bad)}")
    if args.render_scale is not None:
        check_h36m_render_scale(args.render_scale, "--render-scale")
    actions = _h36m_actions(args.sequences)
    subjects = args.subjects or SUBJECTS
    frames = 8 if args.frames is None else check_frames(args.frames, "--frames", 2, FPS)  # --frames 0: an error
    root = generate_h36m(
        args.out,
        subjects=subjects,
        actions=actions,
        frames=frames,
        seed=args.seed,
        render_scale=0.5 if args.render_scale is None else args.render_scale,
        noise=None if args.clean else DEFAULT_NOISE,
        calibration=args.calibration,
        progress=not args.no_progress,
        overwrite=bool(args.overwrite),
    )
    trials = [f"S{int(s)} {name}" for s in sorted({int(str(s).lstrip("Ss")) for s in subjects})
              for _, _, name in sequence_names(int(s), actions)]  # fmt: skip
    if args.json:
        print(json.dumps({"out_dir": str(root), "dataset": "h36m", "trials": trials, "frames": frames}, indent=1))
    else:
        print(f"wrote a synthetic Human3.6M archive to {root} ({len(trials)} trials)")
    return 0


#: The generators' arguments by the names a command-line user typed them (their errors name these)
CLI_NAMES = {"out_dir": "OUT", "subjects": "--subjects", "sequences": "--sequences", "actions": "--sequences",
             "frames": "--frames", "seed": "--seed", "render_scale": "--render-scale", "matte_format": "--format",
             "workers": "--workers", "crf": "--crf", "overwrite": "--overwrite", "calibration": "--calibration",
             "aux_fields": "--aux-fields"}  # fmt: skip


def run_cli(args: argparse.Namespace) -> int:
    """``deepfuse synth``: errors about an argument name the option (``--sequences``), not the
    Python parameter (``generate: sequences``)."""
    from .._argnames import argument_names

    with argument_names(CLI_NAMES):
        return _run_h36m(args) if args.dataset == "h36m" else _run_totalcapture(args)


def _run_totalcapture(args: argparse.Namespace) -> int:
    from .imus import ImuNoise
    from .pipeline import PRESETS, check_frames, check_render_scale, check_sequence_name, generate
    from .render import MatteNoise

    seqs = args.sequences
    if seqs is not None and len(seqs) == 1:
        seqs = seqs[0]
    try:
        if args.aux_fields_layout is not None and not args.aux_fields:
            raise ArgumentError(option_needs("--aux-fields-layout", "--aux-fields", "it places the AuxFields files"))
        if args.calibration is not None:
            raise ArgumentError(option_needs("--calibration", "--dataset h36m",
                                             "the TotalCapture generator writes its own calibration.cal"))  # fmt: skip
        if args.render_scale is not None:
            check_render_scale(args.render_scale, "--render-scale")
        if args.frames is not None:
            check_frames(args.frames, "--frames")  # before OUT is touched (generate checks it too)
        if not (isinstance(seqs, str) and seqs in PRESETS):
            for name in args.sequences or ():
                check_sequence_name(name, "--sequences")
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
            aux_fields=(args.aux_fields_layout or "official") if args.aux_fields else False,
            crf=args.crf,
            overwrite=bool(args.overwrite),
        )
    except ArgumentError as exc:  # exit 2 for a bad option value, 1 for an unusable OUT (deepfuse.cli)
        from ..cli import exit_status

        stderr_line(f"deepfuse synth: error: {one_line(exc)}")
        return exit_status(exc)
    if args.json:
        print(json.dumps(summary, indent=1, default=float))
    else:
        t = summary["times"]
        print(
            f"wrote {_count(len(summary['sequences']), 'sequence')}, {_count(summary['frames'], 'frame')}, "
            f"{_count(summary['images'], 'matte')} to {summary['out_dir']} in {summary['seconds']:.1f} s "
            f"({summary['frames_per_s']:.0f} frames/s, {_count(summary['workers'], 'worker')}; render {t['render']:.1f} s, encode {t['encode']:.1f} s, "
            f"motion+imu {t['motion'] + t['imu']:.1f} s, text {t['text']:.1f} s)"
        )
    return 0
