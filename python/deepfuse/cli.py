"""The ``deepfuse`` command line: one parser per subcommand, one error path for all of them.

Arguments are defined in :mod:`deepfuse._cli_args` (argparse only, so ``--help`` and usage
errors are instant); the module that does the work is imported only to run the command and
provides ``run_cli(args: argparse.Namespace) -> int``.

Exit status: 0 success; 2 the command line is wrong on any machine (an unknown command or
option, a value out of range, a bad choice); 1 the command failed, anything about the file
system included (bad data, a missing or unreadable input file or folder, an output path that is
the wrong kind of entry, lies below a file, cannot be written or is a non-empty folder the
command may not write into, a selection that leaves nothing to do, a missing optional
dependency); 130 Ctrl-C. Every failure ends in one line on stderr naming the file or argument,
never a traceback. A file-system problem is exit 1 even where the library raises it as an
:class:`~deepfuse.errors.ArgumentError` that is also an ``OSError``
(:class:`~deepfuse.errors.OutputPathError`: ``deepfuse predict W ROOT --out a_file``;
:class:`deepfuse.train_config.ConfigNotFoundError`: ``deepfuse train nope.json``).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import sys
from collections.abc import Callable, Iterable, Iterator

from . import _cli_args as A

#: subcommand -> (module with run_cli, argument definitions, one-line help)
COMMANDS: dict[str, tuple[str, Callable[[argparse.ArgumentParser], None], str]] = {
    "synth": (
        "deepfuse.synth.cli",
        A.configure_synth,
        "generate a synthetic capture (TotalCapture layout, or a Human3.6M archive with --dataset h36m)",
    ),
    "doctor": (
        "deepfuse.data.doctor",
        A.configure_doctor,
        "check a TotalCapture-format or Human3.6M dataset before training on it",
    ),
    "convert": ("deepfuse.data.convert", A.configure_convert, "convert a dataset into training-ready shards"),
    "train": ("deepfuse.train", A.configure_train, "train a DeepFuse model from a config file"),
    "evaluate": ("deepfuse.evaluation", A.configure_evaluate, "evaluate a checkpoint on a dataset"),
    "calibrate": (
        "deepfuse.calibrate",
        A.configure_calibrate,
        "fit the per-joint confidence calibration of weights on held-out frames",
    ),
    "export": ("deepfuse.onnx_export", A.configure_export, "export trained weights as one ONNX graph (both stages)"),
    "predict": ("deepfuse.predict", A.configure_predict, "poses from a capture without ground truth (npz, csv, C3D)"),
    "live": ("deepfuse.live", A.configure_live, "replay a sequence at its frame rate; Hz and per-stage latency"),
    "demo": ("deepfuse.demo", A.configure_demo, "synthetic data -> doctor -> convert -> train -> evaluate -> report"),
    "reproduce": ("deepfuse.reproduce", A.configure_reproduce, "the paper's tables (and more) as one resumable run"),
}

#: optional dependency (top-level module) -> (what it is, the extra that installs it)
EXTRAS: dict[str, tuple[str, str]] = {
    "torch": ("PyTorch", "train"),
    "safetensors": ("safetensors", "train"),
    "matplotlib": ("matplotlib", "train"),
    "av": ("PyAV (video decoding)", "data"),
    "h5py": ("h5py (HDF5 shards)", "data"),
    "cdflib": ("cdflib (Human3.6M CDF files)", "data"),
    "onnx": ("onnx", "onnx"),
    "onnxruntime": ("onnxruntime", "onnx"),
    "onnxscript": ("onnxscript (the ONNX exporter)", "onnx"),
    "c3d": ("c3d (C3D files)", "predict"),
    "rerun": ("rerun-sdk (Rerun recordings)", "predict"),
    "tqdm": ("tqdm (progress bars)", "data"),
    "scipy": ("SciPy", "data"),
}
#: The distribution (pip) name of a module of :data:`EXTRAS` where it is not the module's name.
DISTRIBUTIONS: dict[str, str] = {"rerun": "rerun-sdk"}

#: The extra a whole command needs, where it is more than the one extra of the missing module:
#: the install hint names it (``deepfuse export`` needs both PyTorch and ONNX), and the commands
#: that run every stage (``demo``, ``reproduce``) check all of it before they start, so a missing
#: module stops them before anything is written, not half-way through.
COMMAND_EXTRAS: dict[str, str] = {"export": "train,onnx", "demo": "all", "reproduce": "all"}
#: The commands that check every module of :data:`EXTRAS` is installed before they start.
CHECKED_UP_FRONT = ("demo", "reproduce")


def _top_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="deepfuse", description="3D human pose from multi-view silhouettes and IMUs.")
    p.add_argument("--version", action="store_true", help="print the version and exit")
    p.add_argument("--info", action="store_true",
                   help="print the versions, the Rust core's kernel and thread default, PyTorch's devices and "
                        "which optional dependencies are installed (for a bug report), and exit")  # fmt: skip
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, _, help_) in COMMANDS.items():
        sub.add_parser(name, help=help_, add_help=False)
    return p


def command_parser(name: str) -> argparse.ArgumentParser:
    """The full parser of one subcommand (with ``--log-level``)."""
    _, configure, help_ = COMMANDS[name]
    parser = argparse.ArgumentParser(prog=f"deepfuse {name}", description=help_)
    configure(parser)
    parser.add_argument(
        "--log-level",
        default="warning",
        type=str.lower,
        choices=A.LOG_LEVELS,
        help="messages shown on stderr: debug, info, warning (default) or error",
    )
    return parser


@contextlib.contextmanager
def _logging(level: str) -> Iterator[None]:
    """Log deepfuse messages at ``level`` to stderr for one command (the level is restored)."""
    logging.basicConfig(format="%(levelname)s %(name)s: %(message)s")
    logger = logging.getLogger("deepfuse")
    old = logger.level
    logger.setLevel(getattr(logging, level.upper()))
    try:
        yield
    finally:
        logger.setLevel(old)


def missing_extra_message(name: str, exc: ModuleNotFoundError) -> str | None:
    """The install hint for a missing optional dependency of command ``name`` (the extra it names:
    the command's :data:`COMMAND_EXTRAS` entry, else the module's), None for any other module."""
    top = (exc.name or "").split(".")[0]
    if top not in EXTRAS:
        return None
    what, extra = EXTRAS[top]
    extra = COMMAND_EXTRAS.get(name, extra)
    return f"deepfuse {name} needs {what}, which is not installed: pip install 'deepfuse[{extra}]'"


def missing_modules(modules: Iterable[str] = EXTRAS) -> list[str]:
    """The names (as :data:`EXTRAS` describes them) of the ``modules`` that are not installed,
    found without importing them (``importlib.util.find_spec``)."""
    import importlib.util

    return [EXTRAS[m][0] for m in modules if importlib.util.find_spec(m) is None]


def _check_installed(name: str) -> str | None:
    """For a command of :data:`CHECKED_UP_FRONT`: the install hint if any optional module is
    missing (all of them named), else None."""
    if name not in CHECKED_UP_FRONT:
        return None
    missing = missing_modules()
    if not missing:
        return None
    which = "is" if len(missing) == 1 else "are"
    return (f"deepfuse {name} needs {', '.join(missing)}, which {which} not installed: "
            f"pip install 'deepfuse[{COMMAND_EXTRAS[name]}]'")  # fmt: skip


def _run(name: str, args: argparse.Namespace) -> int:
    import importlib

    from ._words import stderr_line
    from .errors import DeepfuseError, one_line

    hint = _check_installed(name)
    if hint is not None:
        stderr_line(hint)
        return 1
    try:
        module = importlib.import_module(COMMANDS[name][0])
        return int(module.run_cli(args) or 0)
    except KeyboardInterrupt:
        stderr_line(f"deepfuse {name}: interrupted")
        return 130
    except ModuleNotFoundError as exc:
        hint = missing_extra_message(name, exc)
        if hint is None:
            raise
        stderr_line(hint)
        return 1
    except (DeepfuseError, OSError) as exc:
        stderr_line(f"deepfuse {name}: error: {one_line(exc)}")
        return exit_status(exc)


def environment_report() -> str:
    """What ``deepfuse --info`` prints, one ``name: value`` line each: deepfuse's version and
    where it is installed, Python and the platform, the Rust core's SIMD kernel (the one chosen
    for this CPU, and those it supports) and default thread count (``DEEPFUSE_NUM_THREADS`` or
    the cores), then each optional dependency's version or "not installed" (found without
    importing those that are missing), and PyTorch's CUDA devices. Never raises for a missing
    or broken optional module: a bug report needs it most then."""
    import importlib.metadata as md
    import os
    import platform

    from . import __version__, _ext
    from ._threads import get_num_threads

    env = os.environ.get("DEEPFUSE_NUM_THREADS")
    lines = [
        f"deepfuse: {__version__} ({os.path.dirname(__file__)})",
        f"python: {platform.python_version()} ({platform.python_implementation()}, {platform.platform()})",
        f"core kernel: {_ext.selected_kernel()} (supported here: {', '.join(_ext.supported_kernels())})",
        f"threads: {get_num_threads()} ({'DEEPFUSE_NUM_THREADS=' + env if env is not None else 'DEEPFUSE_NUM_THREADS unset'}; "
        f"{os.cpu_count()} cores)",
    ]
    dists = {m: DISTRIBUTIONS.get(m, m) for m in ("numpy", *EXTRAS)}
    missing = set(missing_modules())
    for module, dist in dists.items():
        if module in EXTRAS and EXTRAS[module][0] in missing:
            lines.append(f"{dist}: not installed (pip install 'deepfuse[{EXTRAS[module][1]}]')")
            continue
        try:
            lines.append(f"{dist}: {md.version(dist)}")
        except md.PackageNotFoundError:
            lines.append(f"{dist}: installed, version unknown")
    if EXTRAS["torch"][0] not in missing:
        try:
            import torch

            cuda = torch.cuda.is_available()
            names = [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())] if cuda else []
            lines.append(f"torch CUDA: {torch.version.cuda or 'none (a CPU build)'}; "
                         f"devices: {', '.join(names) if names else 'none available'}")  # fmt: skip
        except Exception as exc:  # a broken CUDA set-up is what the report is for
            lines.append(f"torch CUDA: error ({type(exc).__name__}: {exc})")
    return "\n".join(lines)


def exit_status(exc: BaseException) -> int:
    """The exit status of a command that raised ``exc``: 2 for a command line that is wrong on
    any machine (an :class:`~deepfuse.errors.ArgumentError`: a bad option or config value), 1 for
    any other failure. Whatever is about the file system is 1 even where it is raised as an
    ArgumentError, because it is an ``OSError`` too: an unusable output path
    (:class:`~deepfuse.errors.OutputPathError`, :class:`deepfuse.demo.OutFolderError`: a folder
    where a file is wanted, a file where a folder is wanted, a place that cannot be written, a
    non-empty folder the command may not use), a missing input file
    (:class:`deepfuse.train_config.ConfigNotFoundError`). So is a selection that leaves nothing to
    do (an :class:`~deepfuse.errors.EmptySelectionError` too, such as
    :class:`deepfuse.train.EmptySplitError`)."""
    from .errors import ArgumentError, EmptySelectionError

    usage = isinstance(exc, ArgumentError) and not isinstance(exc, (OSError, EmptySelectionError))
    return 2 if usage else 1


def main(argv: list[str] | None = None) -> int:
    """Run ``deepfuse`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in COMMANDS:
        parser = _top_parser()
        try:  # --help (0), an unknown command or option (2, already printed)
            args = parser.parse_args(argv)
            if args.info:
                print(environment_report())
                return 0
            if not args.version:  # no command: argparse's usage error (usage + one line on stderr)
                parser.error(f"a command is required, one of {', '.join(COMMANDS)} (deepfuse --help describes them)")
        except SystemExit as exc:
            return int(exc.code or 0)
        from . import __version__

        print(__version__)
        return 0
    name = argv[0]
    try:
        args = command_parser(name).parse_args(argv[1:])
    except SystemExit as exc:  # --help (0) or a usage error (2, already printed)
        return int(exc.code or 0)
    with _logging(args.log_level):
        return _run(name, args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
