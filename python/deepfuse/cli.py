"""The ``deepfuse`` command line. Each subcommand lives in its own module, imported on use.

A subcommand module provides ``configure_parser(parser: argparse.ArgumentParser) -> None`` and
``run_cli(args: argparse.Namespace) -> int``.
"""

from __future__ import annotations

import argparse
import importlib
import sys

#: subcommand -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("deepfuse.synth.cli", "generate a synthetic capture in the TotalCapture layout"),
    "doctor": ("deepfuse.data.doctor", "check a TotalCapture-format dataset before training on it"),
    "convert": ("deepfuse.data.convert", "convert a dataset into training-ready shards"),
    "train": ("deepfuse.train", "train a DeepFuse model from a config file"),
    "evaluate": ("deepfuse.evaluation", "evaluate a checkpoint on a dataset"),
    "demo": ("deepfuse.demo", "synthetic data -> doctor -> convert -> train -> evaluate -> report"),
}


def _top_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="deepfuse", description="3D human pose from multi-view silhouettes and IMUs.")
    p.add_argument("--version", action="store_true", help="print the version and exit")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_) in COMMANDS.items():
        sub.add_parser(name, help=help_, add_help=False)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in COMMANDS:
        parser = _top_parser()
        args = parser.parse_args(argv)
        if args.version:
            from . import __version__

            print(__version__)
            return 0
        parser.print_help()
        return 2
    name, rest = argv[0], argv[1:]
    module = importlib.import_module(COMMANDS[name][0])
    parser = argparse.ArgumentParser(prog=f"deepfuse {name}", description=COMMANDS[name][1])
    module.configure_parser(parser)
    args = parser.parse_args(rest)
    try:
        return int(module.run_cli(args) or 0)
    except KeyboardInterrupt:
        print(f"deepfuse {name}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
