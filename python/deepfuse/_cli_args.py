"""The arguments of every ``deepfuse`` subcommand, in one light module (argparse only).

:mod:`deepfuse.cli` builds its parsers from here, so ``deepfuse <command> --help`` and argument
errors never import numpy-heavy or torch modules. One grammar for every command:

* lists are comma-separated: ``--subjects 1,2,3`` (``S1,S2`` also accepted), ``--sequences
  walking2,acting3``, ``--cameras 1,3,5`` (each camera at most once);
* the grid centre is ``--center`` (``--centre``, ``--grid-centre`` and ``--grid-center`` are
  hidden aliases on every command that takes it); tracking the previous frame's estimate is
  ``previous`` or ``tracked`` wherever a command takes it (:data:`CENTER_ALIASES`);
* ``--threads`` defaults to ``DEEPFUSE_NUM_THREADS``, else all cores (:data:`THREADS_DEFAULT`);
  ``--device`` takes ``auto`` (:data:`DEVICE_HELP`);
* every command takes ``--log-level`` (added by :mod:`deepfuse.cli`);
* numbers are checked when parsed (``--batch-size 0``, ``--compression-level 99`` are usage
  errors, exit status 2).
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = [
    "LOG_LEVELS",
    "configure_synth",
    "configure_export",
    "configure_doctor",
    "configure_convert",
    "configure_train",
    "configure_evaluate",
    "configure_calibrate",
    "configure_demo",
    "configure_predict",
    "configure_live",
    "configure_reproduce",
    "subject_number",
    "sequence_name",
    "option_needs",
]

LOG_LEVELS = ("debug", "info", "warning", "error")
CENTER_MODES = ("hull", "gt", "gt_bbox")
EVAL_CENTER_MODES = ("hull", "gt", "gt_bbox", "previous")
#: Other names of the grid-centring modes, accepted wherever the mode is: ``tracked`` (predict's
#: and live's name) is evaluate's ``previous``, and :data:`PREDICT_CENTER_ALIASES` the reverse.
CENTER_ALIASES = {"tracked": "previous"}
#: ``--device`` help of every command that takes it (:func:`deepfuse.inference.resolve_device`)
DEVICE_HELP = "cpu, cuda, cuda:N (e.g. cuda:1) or auto: CUDA when available, else the CPU (default auto)"
#: The default every ``--threads`` help states (:mod:`deepfuse._threads` reads the variable)
THREADS_DEFAULT = "the DEEPFUSE_NUM_THREADS environment variable, else all cores"
#: ``split`` values of evaluation and calibration (``val``: the held-out end of each training sequence)
EVAL_SPLITS = ("test", "test_seen", "test_unseen", "train", "val", "all")


# --- messages -------------------------------------------------------------------------------
def option_needs(option: str, needed: str, why: str) -> str:
    """The one-line message of an option given without the one it applies with, naming each
    option once: ``option_needs("--render-cameras", "--render", "it picks the cameras of the mp4")``
    -> ``"--render-cameras needs --render (it picks the cameras of the mp4)"``. The commands raise
    it as an :class:`~deepfuse.errors.ArgumentError` (exit 2)."""
    return f"{option} needs {needed} ({why})"


# --- value types ----------------------------------------------------------------------------
def subject_number(text: str) -> int:
    """``"1"`` or ``"S1"`` -> 1 (subjects are numbered from 1)."""
    s = str(text).strip().lower().removeprefix("s")
    if not s.isdigit() or len(s) > 12 or not 1 <= int(s) <= INT_OPTION_MAX:
        raise argparse.ArgumentTypeError(f"expected subject numbers like 1,2 or S1,S2, got {text!r}")
    return int(s)


def sequence_name(text: str) -> str:
    """A sequence name, lower-cased (no path separators or spaces)."""
    s = str(text).strip().lower()
    if not s or any(c in s for c in "/\\ \t:="):
        raise argparse.ArgumentTypeError(f"expected a sequence name like walking2, got {text!r}")
    return s


def _camera_number(text: str) -> int:
    s = str(text).strip()
    if not s.isdigit() or len(s) > 12 or not 1 <= int(s) <= INT_OPTION_MAX:
        raise argparse.ArgumentTypeError(f"expected 1-based camera numbers like 1,3,5, got {text!r}")
    return int(s)


def _center_mode(choices: tuple[str, ...], aliases: dict[str, str] | None = None) -> Callable[[str], str]:
    """A grid-centring mode of ``choices``; ``aliases`` (other name -> one of ``choices``) are
    accepted and stored as the mode they name (``tracked`` -> ``previous``)."""
    other = {a: m for a, m in (aliases or {}).items() if m in choices}

    def parse(text: str) -> str:
        s = str(text).strip().lower().replace("-", "_")
        s = other.get(s, s)
        if s not in choices:
            also = "".join(f", {a} (= {m})" for a, m in other.items())
            raise argparse.ArgumentTypeError(f"expected one of {', '.join(choices)}{also}, got {text!r}")
        return s

    parse.__name__ = "centre mode"
    return parse


#: Largest value of an integer option that has no limit of its own (strides, frame counts, batch
#: sizes, worker counts, subject and camera numbers): int32's, far above any capture's frame count
#: and below the int64 arithmetic of the frame columns, so ``--stride 99999999999999999999`` is a
#: usage error (exit 2), not an overflow in the middle of a command.
INT_OPTION_MAX = 2**31 - 1
#: Largest ``--seed``: the seed of a training run (:class:`deepfuse.train_config.TrainConfig`) is
#: a 64-bit unsigned integer.
SEED_MAX = 2**64 - 1


def _short(text: str) -> str:
    """An option's text for a message, shortened past 40 characters."""
    text = str(text)
    return text if len(text) <= 40 else f"{text[:20]}... ({len(text)} characters)"


def _int_at_least(low: int, high: int = INT_OPTION_MAX) -> Callable[[str], int]:
    """An integer option in ``low..high`` (by default at most :data:`INT_OPTION_MAX`)."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:  # also past Python's 4300-digit conversion limit
            raise argparse.ArgumentTypeError(f"expected an integer, got {_short(text)!r}") from None
        if v < low or v > high:
            raise argparse.ArgumentTypeError(f"expected an integer {low}..{high}, got {_short(str(v))}")
        return v

    parse.__name__ = "integer"
    return parse


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not v > 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def _float_or_none(text: str) -> float | None:
    if str(text).strip().lower() == "none":
        return None
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or 'none', got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number or 'none', got {text!r}")
    return v


#: ``deepfuse convert --hull-side`` range in mm (:data:`deepfuse.data.convert.HULL_SIDE_RANGE`)
HULL_SIDE_RANGE = (100.0, 1e6)


#: ``deepfuse convert --hull-resolution`` range in voxels per side: the least a
#: :class:`deepfuse.centering.CaptureArea` takes (2) to the most a :class:`deepfuse.geometry.VoxelGrid`
#: supports (1024); kept here so that argument errors import nothing heavy
#: (tests/test_cli_limits.py checks it against both)
HULL_RESOLUTION_RANGE = (2, 1024)


def _hull_side(text: str) -> float:
    v = _positive_float(text)
    lo, hi = HULL_SIDE_RANGE
    if not lo <= v <= hi:
        raise argparse.ArgumentTypeError(f"expected a side of {lo:.0f} to {hi:.0f} mm, got {text!r}")
    return v


#: ``--threads`` range of every command and the worker counts :func:`deepfuse.set_num_threads` and
#: every ``num_threads=`` accept (:mod:`deepfuse._threads` checks with it, the training config
#: bounds its thread counts by it; the Rust pool's ``MAX_THREADS`` is the same 1024, which
#: tests/test_cli_option_rules.py checks). Values are checked by :mod:`deepfuse._threads`
#: itself (:func:`_thread_count`).
THREADS_RANGE = (1, 1024)


def _thread_count(text: str) -> int:
    """A ``--threads`` value, refused while parsing (exit 2) unless :mod:`deepfuse._threads`
    accepts it: a larger count would reach ``torch.set_num_threads`` before the library's own
    check, which crashes the process for counts in the tens of thousands."""
    v = _int_at_least(*THREADS_RANGE)(text)
    from ._threads import _check  # the one limit (imported on use: the module imports numpy)
    from .errors import ArgumentError

    try:
        return _check(v)
    except ArgumentError:
        lo, hi = THREADS_RANGE
        raise argparse.ArgumentTypeError(f"expected an integer {lo}..{hi}, got {v}") from None


def _shard_spec(text: str) -> tuple[int, int]:
    a, sep, b = str(text).partition("/")
    digits = a.strip().isdigit() and b.strip().isdigit() and max(len(a.strip()), len(b.strip())) <= 12
    if not sep or not digits or not 0 <= int(a) < int(b) <= INT_OPTION_MAX:
        raise argparse.ArgumentTypeError(f"expected I/N with 0 <= I < N (e.g. 0/4), got {text!r}")
    return int(a), int(b)


def _camera_subset(text: str) -> str:
    """``NAME=1,2,3``: a named camera subset of ``deepfuse evaluate`` (kept as text)."""
    name, sep, cams = str(text).partition("=")
    items = [c.strip() for c in cams.split(",") if c.strip()]
    if not sep or not name.strip() or not items:
        raise argparse.ArgumentTypeError(f"expected NAME=1,2,3 (a name and at least one camera), got {text!r}")
    nums = [_camera_number(c) for c in items]
    if len(set(nums)) != len(nums):
        raise argparse.ArgumentTypeError(f"a camera is listed twice in {text!r}")
    return f"{name.strip()}={','.join(map(str, nums))}"


class _ListAction(argparse.Action):
    """A comma-separated list option; with ``nargs="+"`` the old space-separated form is still
    read (with a deprecation note). ``as_text`` stores the normalised list as ``"a,b"``."""

    def __init__(self, option_strings: list[str], dest: str, *, item: Callable[[str], Any] = str,
                 as_text: bool = False, unique: bool = False, **kw: Any) -> None:  # fmt: skip
        super().__init__(option_strings, dest, **kw)
        self.item, self.as_text, self.unique = item, as_text, unique

    def __call__(self, parser: argparse.ArgumentParser, ns: argparse.Namespace, values: Any, opt: Any = None) -> None:
        tokens = values if isinstance(values, list) else [values]
        if len(tokens) > 1:
            print(
                f"{parser.prog}: note: space-separated {opt} values are deprecated; write {opt} {','.join(tokens)}",
                file=sys.stderr,
            )
        items = []
        for tok in tokens:
            for part in str(tok).split(","):
                if part.strip():
                    try:
                        items.append(self.item(part.strip()))
                    except argparse.ArgumentTypeError as exc:
                        parser.error(f"argument {opt}: {exc}")
        if not items:
            parser.error(f"argument {opt}: expected a comma-separated list, got {' '.join(tokens)!r}")
        if self.unique and len(set(items)) != len(items):
            dup = next(v for v in items if items.count(v) > 1)
            parser.error(f"argument {opt}: {dup} is listed twice")
        setattr(ns, self.dest, ",".join(map(str, items)) if self.as_text else items)


def _doctor_sequence(text: str) -> Any:
    """A sequence name, or the older ``S1:acting1`` pair form (one subject's sequence)."""
    if ":" in text:
        subj, _, seq = text.partition(":")
        return subject_number(subj), sequence_name(seq)
    return sequence_name(text)


class _OneListFormatter(argparse.HelpFormatter):
    """Usage and help that show a list option still reading the deprecated space-separated form
    (a :class:`_ListAction` with ``nargs="+"``) as the one comma-separated list it is written as:
    ``--subjects 1,2,...``, not ``--subjects 1,2,... [1,2,... ...]``."""

    def _format_args(self, action: argparse.Action, default_metavar: str) -> str:
        if isinstance(action, _ListAction) and action.nargs == argparse.ONE_OR_MORE:
            return str(self._metavar_formatter(action, default_metavar)(1)[0])
        return super()._format_args(action, default_metavar)


#: frames per sequence ``deepfuse synth`` writes without ``--frames`` (the presets' counts,
#: :data:`deepfuse.synth.pipeline.PRESETS`, 1800 for a list of sequences; tests check them)
SYNTH_DEFAULT_FRAMES = {"demo": 200, "full": 1800, "train": 1800, "test": 1800, "list": 1800}


# --- subcommands ----------------------------------------------------------------------------
def configure_synth(p: argparse.ArgumentParser) -> None:
    """Arguments of ``deepfuse synth``."""
    p.formatter_class = _OneListFormatter  # one list in the usage (the old space-separated form still read)
    p.add_argument("out", metavar="OUT", help="output folder (created)")
    p.add_argument("--dataset", choices=("totalcapture", "h36m"), default="totalcapture",
                   help="file layout to write: TotalCapture (default) or Human3.6M (real cameras, .cdf poses, "
                   "v7.3 .mat masks)")  # fmt: skip
    p.add_argument("--subjects", action=_ListAction, item=subject_number, unique=True, nargs="+",
                   default=None, metavar="1,2,...",
                   help="subject numbers (default 1,2,3,4,5; with --dataset h36m 1,5,6,7,8,9,11)")  # fmt: skip
    p.add_argument("--calibration", default=None, metavar="DIR",
                   help="--dataset h36m: folder with the real camera-parameters.json and cameras.h5 "
                   "(default $DEEPFUSE_H36M_CALIBRATION, else the copy bundled with deepfuse)")  # fmt: skip
    p.add_argument("--sequences", action=_ListAction, item=sequence_name, nargs="+", default=None,
                   metavar="NAME,...", help="sequence names for every subject, rom|walking|freestyle|acting and a "
                   "take number (e.g. walking1,acting3), or one preset: demo (default), full, train, test")  # fmt: skip
    p.add_argument("--frames", type=int, default=None,
                   help="frames per sequence, 1..1000000 (TotalCapture at 60 Hz; default {demo} for the demo "
                   "preset, {full} for full, train and test or a list of sequences; --dataset h36m: 2..1000000 "
                   "at 50 Hz, default 8)".format(**SYNTH_DEFAULT_FRAMES))  # fmt: skip
    p.add_argument(
        "--seed",
        type=_int_at_least(0, SEED_MAX),
        default=0,
        help="random seed; the same seed gives identical files (default 0)",
    )
    p.add_argument("--render-scale", type=_positive_float, default=None,
                   help="matte resolution relative to 1920x1080 (default 0.25 -> 480x270); with --dataset h36m "
                   "the drawing canvas relative to the real focal length (default 0.5; masks stay full size)")  # fmt: skip
    p.add_argument("--format", choices=("mp4", "png"), default="mp4", dest="matte_format",
                   help="mattes as lossy video or PNG folders (default mp4)")  # fmt: skip
    p.add_argument("--workers", type=_int_at_least(1), default=None, help="worker processes (default: one per CPU)")
    p.add_argument(
        "--crf", type=_int_at_least(0, 51), default=23, help="x264 quality 0..51, higher is lossier (default 23)"
    )
    p.add_argument("--clean", action="store_true", help="no matte or IMU noise")
    p.add_argument("--no-frame-mismatch", action="store_true", help="give every stream exactly --frames frames")
    p.add_argument(
        "--aux-fields",
        action="store_true",
        help="also write *_Xsens_AuxFields.sensors (gyro in rad/s and magnetometer after the acceleration)",
    )
    p.add_argument("--aux-fields-layout", choices=("official", "beside"), default=None,
                   help="where --aux-fields writes them: official (the default), as the official archive keeps them, "
                   "gyro_mag/sN/{Seq}_Xsens_AuxFields.sensors; beside: imu/sN/sN_{seq}_Xsens_AuxFields.sensors next "
                   "to the plain file")  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--overwrite", action="store_true",
                   help="OUT holds another generated dataset: delete what synth wrote there first (nothing else)")  # fmt: skip


def configure_doctor(p: argparse.ArgumentParser) -> None:
    """Arguments of ``deepfuse doctor``."""
    p.add_argument(
        "root", metavar="ROOT",
        help="TotalCapture-format dataset folder (calibration.cal, imu/, vicon/, mattes/) or Human3.6M root "
             "(S1/MyPoseFeatures, S1/MySegmentsMat, ...); the layout is detected",
    )  # fmt: skip
    p.add_argument("--manifest", metavar="PATH", default=None,
                   help="where to write the JSON manifest (default ROOT/doctor_manifest.json; '-' for none); "
                        "checked before anything runs")  # fmt: skip
    p.add_argument("--subjects", action=_ListAction, item=subject_number, default=None, metavar="1,2,...",
                   help="check only these subjects (default all)")  # fmt: skip
    p.add_argument("--sequences", action=_ListAction, item=_doctor_sequence, default=None, metavar="NAME,...",
                   help="check only these sequences, e.g. walking2,acting1 (the older S1:acting1 form also works)")  # fmt: skip
    p.add_argument("--sample-frames", type=_int_at_least(0), default=8,
                   help="frames per sequence for the reprojection check, spread evenly (default 8; 0: no "
                        "reprojection check, the matte files and frame counts are still checked)")  # fmt: skip
    p.add_argument("--no-mattes", action="store_true", help="skip decoding mattes (no reprojection check)")
    p.add_argument(
        "--exact-count", action="store_true", help="count video frames by demuxing, not from the container index"
    )
    p.add_argument("--expect-cameras", type=_int_at_least(1), default=None, metavar="N", dest="expect_cameras",
                   help="expected number of cameras (default: the layout's, 8 for TotalCapture, 4 per trial for "
                        "Human3.6M); another count is a warning")  # fmt: skip
    # the option's old name (an expected count, unlike convert --cameras 1,2,..., a list of cameras)
    p.add_argument("--cameras", type=_int_at_least(1), dest="expect_cameras", help=argparse.SUPPRESS)
    p.add_argument("--strict", action="store_true", help="exit 1 on warnings too")
    p.add_argument("--json", action="store_true", help="print the manifest JSON instead of the table")
    p.add_argument("-v", "--verbose", action="store_true", help="per-sensor and per-camera detail, info-level findings")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _add_center(p: Any, *, dest: str, default: Any, modes: tuple[str, ...], help: str, as_text: bool) -> None:
    """``--center`` with the hidden aliases ``--centre``, ``--grid-centre`` and ``--grid-center``;
    the modes' other names (:data:`CENTER_ALIASES`) are accepted too."""
    parse = _center_mode(modes, CENTER_ALIASES)
    if as_text:
        kw: dict[str, Any] = {"action": _ListAction, "item": parse, "as_text": True}
    else:
        kw = {"type": parse}
    p.add_argument("--center", dest=dest, default=default, metavar="|".join(modes), help=help, **kw)
    p.add_argument("--centre", "--grid-centre", "--grid-center", dest=dest, help=argparse.SUPPRESS, **kw)


def configure_calibrate(p: argparse.ArgumentParser) -> None:
    """Arguments of ``deepfuse calibrate``."""
    p.add_argument("weights", metavar="WEIGHTS", help="released weights (.safetensors)")
    p.add_argument(
        "data",
        metavar="DATA",
        nargs="+",
        help="shard folder(s) (deepfuse convert output) and/or TotalCapture-format root(s), with ground truth",
    )
    p.add_argument("--out", metavar="FILE", default=None,
                   help="write the calibrated weights here (default: replace WEIGHTS, atomically)")  # fmt: skip
    p.add_argument("--split", default="val", choices=["val", "train", "test", "test_seen", "test_unseen",
                                                      "all"],
                   help="frames to fit on (default val, the held-out end of the training sequences; calibrating on "
                        "the frames a model is then tested on makes its test scores optimistic)")  # fmt: skip
    p.add_argument("--subjects", action=_ListAction, item=subject_number, as_text=True, default=None,
                   metavar="1,2,...", help="subject numbers (default all of the split)")  # fmt: skip
    p.add_argument("--sequences", action=_ListAction, item=sequence_name, as_text=True, default=None,
                   metavar="NAME,...", help="sequence names (default all of the split)")  # fmt: skip
    _add_center(p, dest="grid_centre", default=None, modes=("hull", "gt", "gt_bbox"), as_text=True,
                help="grid centring (default as evaluate: the shards' own, hull for a TotalCapture root)")  # fmt: skip
    p.add_argument("--bins", type=_int_at_least(1), default=10, help="confidence groups per joint (default 10)")
    p.add_argument("--stride", type=_int_at_least(1), default=1, help="every n-th frame (default 1)")
    p.add_argument("--max-frames", type=_int_at_least(1), default=None, help="at most this many frames per sequence")
    p.add_argument("--batch-size", type=_int_at_least(1), default=16, help="frames per forward pass (default 16)")
    p.add_argument("--device", default=None, help=DEVICE_HELP)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--threads", type=_thread_count, default=None,
                   help="CPU threads for the volumes and PyTorch, {}..{} (default: {})".format(*THREADS_RANGE, THREADS_DEFAULT))  # fmt: skip


def configure_convert(p: argparse.ArgumentParser) -> None:
    """Arguments of ``deepfuse convert`` (defaults: :class:`deepfuse.data.convert.ConvertConfig`)."""
    p.add_argument(
        "root", metavar="ROOT",
        help="TotalCapture-format dataset folder (calibration.cal, imu/, vicon/, mattes/) or Human3.6M root "
             "(S1/MyPoseFeatures, S1/MySegmentsMat, ...); the layout is detected",
    )  # fmt: skip
    p.add_argument("out", metavar="OUT", help="output folder (shards + manifest.json); resumes if it exists")
    g = p.add_argument_group("selection")
    g.add_argument("--split", default="all",
                   choices=["all", "train", "test", "test_seen", "test_unseen", "p1_train", "p1_test", "p2_train",
                            "p2_test"],
                   help="standard split to convert (default all); Human3.6M: train/test are protocol 2's subjects, "
                        "p1_*/p2_* a protocol's")  # fmt: skip
    g.add_argument("--subjects", action=_ListAction, item=subject_number, default=None, metavar="1,2,...",
                   help="subject numbers, e.g. 1,2,3 (default all)")  # fmt: skip
    g.add_argument("--sequences", action=_ListAction, item=sequence_name, default=None, metavar="NAME,...",
                   help="sequence names, e.g. walking2,acting3 (default all)")  # fmt: skip
    g.add_argument(
        "--max-frames", type=_int_at_least(1), default=None, help="at most this many (strided) frames per sequence"
    )
    g.add_argument("--stride", type=_int_at_least(1), default=None,
                   help="take every n-th frame (default: TotalCapture 1; Human3.6M the protocols' frames, every 5th "
                        "of training subjects, every 64th of test subjects, both for S9)")  # fmt: skip
    g.add_argument(
        "--calibration",
        default=None,
        metavar="FILE",
        help="Human3.6M: camera-parameters.json or cameras.h5 (default: the one in ROOT, else the bundled copy)",
    )
    g.add_argument("--shard", type=_shard_spec, default=(0, 1), metavar="I/N",
                   help="take every N-th selected sequence starting at I (cluster array jobs; default 0/1)")  # fmt: skip
    g.add_argument("--cameras", action=_ListAction, item=_camera_number, unique=True, default=None, metavar="1,2,...",
                   help="1-based camera numbers, each at most once (default all)")  # fmt: skip
    v = p.add_argument_group("volumes")
    _add_center(v, dest="center", default="hull", modes=CENTER_MODES, as_text=False,
                help="the shards' default grid centre: the visual hull, the GT root joint or the GT bounding box "
                     "(default hull; the hull centre is stored either way)")  # fmt: skip
    v.add_argument("--threshold", type=float, default=0.5,
                   help="matte foreground threshold on [0, 1]; the mattes are packed at it (default 0.5)")  # fmt: skip
    v.add_argument("--margin", type=_int_at_least(0), default=8,
                   help="pixels kept around each silhouette's bounding box (default 8)")  # fmt: skip
    v.add_argument("--distortion", default="apply", choices=["apply", "ignore"],
                   help="apply or ignore the calibration's radial distortion (default apply)")  # fmt: skip
    v.add_argument("--hull-side", type=_hull_side, default=None,
                   help="side of the coarse hull search area in mm (default: from the camera layout)")  # fmt: skip
    v.add_argument("--hull-resolution", type=_int_at_least(*HULL_RESOLUTION_RANGE), default=48,
                   help="voxels per side of the coarse hull grid, {} to {} (default 48)".format(*HULL_RESOLUTION_RANGE))  # fmt: skip
    v.add_argument("--hull-floor", type=_float_or_none, default=0.0, metavar="MM",
                   help="floor height in mm below which the hull is cut ('none': no cut; default 0)")  # fmt: skip
    v.add_argument("--hull-statistic", default="centroid", choices=["centroid", "bbox"],
                   help="hull centre: centroid or bounding-box centre of the hull voxels (default centroid)")  # fmt: skip
    v.add_argument("--hull-min-views", type=_int_at_least(1), default=3,
                   help="cameras that must see a voxel for it to count as hull (default 3)")  # fmt: skip
    v.add_argument("--hull-miss-tolerance", type=_int_at_least(0), default=1,
                   help="cameras that may miss a hull voxel (matte gaps, occlusion; default 1)")  # fmt: skip
    v.add_argument("--no-hull-refine", action="store_true", help="skip the finer second hull pass")
    o = p.add_argument_group("output and execution")
    o.add_argument("--frames-per-shard", type=_int_at_least(1), default=2048,
                   help="frames per shard file, the unit of resumption (default 2048)")  # fmt: skip
    o.add_argument("--compression", default="gzip", choices=["gzip", "none"],
                   help="compression of the packed mattes (default gzip: deflate per crop)")  # fmt: skip
    o.add_argument("--compression-level", type=_int_at_least(0, 9), default=1,
                   help="gzip level 0..9, higher is smaller and slower (default 1)")  # fmt: skip
    o.add_argument("--batch", type=_int_at_least(1), default=16, dest="batch",
                   help="frames decoded, hull-centred and packed per block, fewer for large mattes; the shards "
                        "do not depend on it (default 16)")  # fmt: skip
    o.add_argument("--batch-size", type=_int_at_least(1), dest="batch", help=argparse.SUPPRESS)  # the others' name
    o.add_argument("--workers", type=_int_at_least(1), default=1, help="processes across sequences (default 1)")
    o.add_argument("--threads", type=_thread_count, default=None,
                   help="threads per process for the hull and the matte decoding, {}..{} (default: {}, divided "
                        "among the --workers)".format(*THREADS_RANGE, THREADS_DEFAULT))  # fmt: skip
    o.add_argument("--overwrite", action="store_true", help="discard shards of another configuration in OUT")
    o.add_argument("--verify", default="checksum", choices=["checksum", "size"],
                   help="how complete shards are verified on resume (default checksum)")  # fmt: skip
    o.add_argument("--keep-going", action="store_true", help="report a failing sequence and continue with the others")
    o.add_argument("--no-imu-check", action="store_true",
                   help="convert a sequence even where its IMU orientations fail deepfuse doctor's gravity / "
                        "quaternion-order check (by default such a sequence fails, naming its .sensors file)")  # fmt: skip
    o.add_argument("--no-progress", action="store_true", help="no progress bar")
    o.add_argument("--report", default=None, metavar="FILE", help="also write the run report as JSON")


def _train_presets() -> list[str]:
    d = Path(__file__).with_name("configs")
    return sorted(p.stem for p in d.glob("*.json")) + sorted(p.stem for p in d.glob("*.toml"))


def configure_train(p: argparse.ArgumentParser) -> None:
    """Arguments of ``deepfuse train``."""
    p.add_argument("config", metavar="CONFIG",
                   help=f"JSON/TOML config file or preset name ({', '.join(_train_presets()) or 'none found'})")  # fmt: skip
    p.add_argument("--out", metavar="DIR", default=None, help="run folder (default from the config: runs/<name>)")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override a config key, e.g. --set train.epochs=2 --set optim.lr=1e-4 (repeatable)")  # fmt: skip
    p.add_argument("--train-data", metavar="PATH", default=None, help="shorthand for --set data.train=PATH")
    p.add_argument("--val-data", metavar="PATH", default=None, help="shorthand for --set data.val=PATH")
    p.add_argument("--device", metavar="DEVICE", default=None,
                   help="auto (CUDA when available, else the CPU), cpu, cuda or cuda:N; shorthand for --set "
                        "train.device=DEVICE (default: the config's, auto)")  # fmt: skip
    p.add_argument("--init", metavar="WEIGHTS", default=None, dest="init_weights",
                   help="fine-tune: start the model from these weights (.safetensors or checkpoint .pt) with a fresh "
                        "optimiser; shorthand for --set train.init_weights=WEIGHTS")  # fmt: skip
    start = p.add_mutually_exclusive_group()  # --fresh --resume CKPT: a usage error naming both
    start.add_argument(
        "--fresh", action="store_true", help="ignore existing checkpoints in the run folder and start afresh"
    )
    start.add_argument("--resume", metavar="CKPT", default=None,
                       help="resume from this checkpoint file (checkpoints/step_*.pt; default: the newest one in "
                       "the run folder, if any)")  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")


def configure_evaluate(p: argparse.ArgumentParser) -> None:
    """Arguments of ``deepfuse evaluate``."""
    p.add_argument("checkpoint", metavar="CHECKPOINT", help="weights (.safetensors) or training checkpoint (.pt)")
    p.add_argument("data", metavar="DATA", nargs="+",
                   help="shard folder(s) (deepfuse convert output) and/or TotalCapture-format root(s)")  # fmt: skip
    p.add_argument("--out", metavar="DIR", default=None, help="output folder (default: <checkpoint folder>/eval)")
    p.add_argument(
        "--label", default=None, help="name of the model in the report (default fusion/vision from its config)"
    )
    p.add_argument("--compare", metavar="LABEL=CKPT", action="append", default=[],
                   help="also evaluate this model on the same frames (repeatable)")  # fmt: skip
    p.add_argument("--split", default="test", choices=EVAL_SPLITS,
                   help="frames to evaluate (default test; val: the held-out end of each training sequence)")  # fmt: skip
    p.add_argument("--subjects", action=_ListAction, item=subject_number, as_text=True, default=None,
                   metavar="1,2,...", help="subject numbers, e.g. 4,5 (default all of the split)")  # fmt: skip
    p.add_argument("--sequences", action=_ListAction, item=sequence_name, as_text=True, default=None,
                   metavar="NAME,...", help="sequence names, e.g. walking2,acting3 (default all of the split)")  # fmt: skip
    _add_center(p, dest="grid_centre", default=None, modes=EVAL_CENTER_MODES, as_text=True,
                help="grid centring mode(s), comma-separated to compare: the visual hull, the GT root joint, the "
                "GT bounding box, or previous (also called tracked, as predict and live call it): the previous "
                "frame's estimate, TotalCapture roots only (default: hull for capture roots, the shards' own for "
                "shard folders)")  # fmt: skip
    p.add_argument("--stride", type=_int_at_least(1), default=1, help="evaluate every n-th frame (default 1)")
    p.add_argument("--max-frames", type=_int_at_least(1), default=None, help="at most this many frames per sequence")
    p.add_argument("--camera-subset", metavar="NAME=1,2,3", type=_camera_subset, action="append", default=[],
                   help="also evaluate with only these cameras (repeatable)")  # fmt: skip
    p.add_argument("--batch-size", type=_int_at_least(1), default=16, help="frames per forward pass (default 16)")
    p.add_argument("--device", default=None, help=DEVICE_HELP)
    p.add_argument("--mattes-root", default=None,
                   help="TotalCapture root for the MCV/matte plot when DATA are shards (default: recorded at conversion)")  # fmt: skip
    h = p.add_argument_group("Human3.6M (17-joint models)")
    h.add_argument("--protocols", action=_ListAction, item=_int_at_least(1, 2), default=None, metavar="1,2",
                   help="protocol tables to report: 1 (PA-MPJPE, S11), 2 (MPJPE, S9 + S11) (default both)")  # fmt: skip
    h.add_argument("--exclude-damaged", action="store_true",
                   help="leave the damaged S9 trials (Greeting-2, SittingDown-2, Waiting-1) out of the protocol "
                        "tables (default: kept, as in the paper)")  # fmt: skip
    h.add_argument("--root-relative", action="store_true",
                   help="protocol errors after moving both poses' hips to the origin (default: absolute world "
                        "positions, as the authors' script compares them)")  # fmt: skip
    p.add_argument("--no-baseline", action="store_true", help="do not report the grid-centre baseline")
    p.add_argument("--no-plots", action="store_true", help="numbers only")
    p.add_argument("--render", action="store_true",
                   help="also write mp4s of the prediction beside the ground truth over the mattes (first sequences)")  # fmt: skip
    p.add_argument("--render-cameras", action=_ListAction, item=_camera_number, unique=True, default=None,
                   metavar="1,3,...", help="--render: 1-4 camera numbers to show (default 4 spread evenly)")  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--threads", type=_thread_count, default=None,
                   help="CPU threads for the volumes and PyTorch, {}..{} (default: {})".format(*THREADS_RANGE, THREADS_DEFAULT))  # fmt: skip


def configure_export(p: argparse.ArgumentParser) -> None:
    """Arguments of ``deepfuse export``."""
    p.add_argument("weights", metavar="WEIGHTS", help="released weights (.safetensors) or a training checkpoint (.pt)")
    p.add_argument("--onnx", required=True, metavar="OUT.onnx", help="the ONNX file to write (checked against PyTorch)")
    p.add_argument("--batch-size", type=_int_at_least(1), default=1,
                   help="batch size of the example inputs (default 1; the batch axis stays dynamic)")  # fmt: skip
    p.add_argument("--static-batch", action="store_true", help="fix the batch axis to --batch-size")
    p.add_argument("--no-heatmaps", action="store_true", help="only the joints as outputs (smaller graph)")


def configure_demo(p: argparse.ArgumentParser) -> None:
    """Arguments of ``deepfuse demo``."""
    p.add_argument("--out", default=None, help="output folder (default runs/demo, runs/demo_h36m for --dataset h36m)")
    p.add_argument("--dataset", default="totalcapture", choices=["totalcapture", "h36m"],
                   help="synthetic TotalCapture capture with IMUs (default) or the synthetic Human3.6M archive "
                        "(vision-only, protocols 1 and 2)")  # fmt: skip
    p.add_argument("--quick", action="store_true", help="tiny smoke version (about a minute; not a result)")
    p.add_argument("--seed", type=_int_at_least(0, SEED_MAX), default=0,
                   help="seed of the data, training and augmentation, >= 0 (default 0)")  # fmt: skip
    p.add_argument("--fresh", action="store_true",
                   help="delete --out first (only a folder the demo made) instead of resuming finished stages")  # fmt: skip
    p.add_argument("--workers", type=_int_at_least(1), default=None,
                   help="processes for data generation, --dataset totalcapture only (default 1)")  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


PREDICT_CENTER_MODES = ("tracked", "hull")


#: predict's and live's other name of a mode (evaluate's ``previous`` is their ``tracked``)
PREDICT_CENTER_ALIASES = {"previous": "tracked"}
_predict_center = _center_mode(PREDICT_CENTER_MODES, PREDICT_CENTER_ALIASES)


def _add_inference(p: argparse.ArgumentParser, default_center: str, *, one_sequence: bool = False) -> None:
    """Options shared by ``predict`` and ``live``: centring, backend, device, pictures
    (``one_sequence``: live's wording, which replays one sequence)."""
    p.add_argument("--center", dest="center", type=_predict_center, default=default_center,
                   metavar="tracked|hull", help="grid centre: the last frame's estimate (tracked, also called "
                   "previous, as evaluate calls it; the hull for the first frame) or every frame's visual hull "
                   f"(default {default_center})")  # fmt: skip
    p.add_argument("--centre", "--grid-centre", "--grid-center", dest="center", type=_predict_center,
                   help=argparse.SUPPRESS)  # fmt: skip
    p.add_argument("--backend", choices=("torch", "onnx"), default="torch",
                   help="torch (PyTorch, --device) or onnx (onnxruntime on the CPU, the whole network as one graph)")  # fmt: skip
    p.add_argument("--onnx", metavar="FILE", default=None,
                   help="--backend onnx: a graph exported from these weights (deepfuse export); default: export now")  # fmt: skip
    p.add_argument("--device", default=None, help=f"{DEVICE_HELP}; --backend onnx runs on the CPU")
    p.add_argument("--voxeliser", "--voxelizer", dest="voxeliser", choices=("auto", "rust", "torch"), default="auto",
                   help="who makes the volumes: the Rust kernel, PyTorch on --device (identical volumes), or auto "
                   "(Rust on the CPU; elsewhere both timed on the first frame, the faster kept; default)")  # fmt: skip
    p.add_argument("--threads", type=_thread_count, default=None,
                   help="CPU threads, {}..{} (default: {})".format(*THREADS_RANGE, THREADS_DEFAULT))  # fmt: skip
    per = "of the sequence" if one_sequence else "per sequence"
    p.add_argument("--max-frames", type=_int_at_least(1), default=None, help=f"at most this many frames {per}")
    video = "an mp4 of the sequence" if one_sequence else "an mp4 per sequence"
    p.add_argument("--render", action="store_true", help=f"also write {video} (skeleton over the mattes + 3D)")
    p.add_argument("--render-cameras", action=_ListAction, item=_camera_number, unique=True, default=None,
                   metavar="1,3,...", help="--render: 1-4 camera numbers to show (default 4 spread evenly)")  # fmt: skip


def configure_predict(p: argparse.ArgumentParser) -> None:
    """Arguments of ``deepfuse predict``."""
    p.add_argument("weights", metavar="WEIGHTS", help="trained weights (.safetensors) or a training checkpoint (.pt)")
    p.add_argument("root", metavar="ROOT",
                   help="TotalCapture-layout capture: calibration.cal, imu/, mattes/ (vicon/ not needed); or a "
                   "Human3.6M-layout root (S<n>/MySegmentsMat; poses not needed)")  # fmt: skip
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created)")
    p.add_argument("--split", default="all", choices=["all", "train", "test", "test_seen", "test_unseen"],
                   help="sequences of a standard TotalCapture split (default all); a Human3.6M root takes no "
                        "split (the protocols' p1_*/p2_* are convert's): select with --subjects and --sequences")  # fmt: skip
    p.add_argument("--subjects", action=_ListAction, item=subject_number, default=None, metavar="1,2,...",
                   help="subject numbers (default all)")  # fmt: skip
    p.add_argument("--sequences", action=_ListAction, item=sequence_name, default=None, metavar="NAME,...",
                   help="sequence names, e.g. walking2,acting3 (default all)")  # fmt: skip
    p.add_argument("--stride", type=_int_at_least(1), default=1, help="predict every n-th frame (default 1)")
    p.add_argument("--batch-size", type=_int_at_least(1), default=16,
                   help="frames per forward pass with hull centring (default 16; tracked runs frame by frame)")  # fmt: skip
    _add_inference(p, "hull")
    p.add_argument("--rerun", metavar="OUT.rrd", default=None,
                   help="also record cameras, mattes, MCV, hull, IMU rays and skeletons for the Rerun viewer")  # fmt: skip
    p.add_argument("--calibration", metavar="FILE", default=None,
                   help="Human3.6M roots: camera-parameters.json or cameras.h5 (default: the one in ROOT, else the bundled copy)")  # fmt: skip
    p.add_argument("--score", action="store_true",
                   help="compare with the ground truth (needs vicon/): confidence-vs-error correlation and plot")  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def configure_live(p: argparse.ArgumentParser) -> None:
    """Arguments of ``deepfuse live``."""
    p.add_argument("root", metavar="ROOT", help="TotalCapture-layout capture: calibration.cal, imu/, mattes/")
    p.add_argument("--weights", required=True, metavar="WEIGHTS", help="trained weights (.safetensors or .pt)")
    p.add_argument("--subject", type=subject_number, default=None, help="subject of the sequence (default: the first)")
    p.add_argument("--sequence", type=sequence_name, default=None,
                   help="sequence to replay, e.g. walking2 (default: the subject's first)")  # fmt: skip
    p.add_argument(
        "--fps", type=_positive_float, default=None, help="replay rate in Hz, 0.001 to 1e9 (default the capture's, 60)"
    )
    p.add_argument(
        "--no-throttle", action="store_true", help="as fast as possible instead of at the frame rate (not with --fps)"
    )
    p.add_argument("--warmup", type=_int_at_least(0), default=2,
                   help="frames run before timing starts (not in the table; default 2)")  # fmt: skip
    _add_inference(p, "tracked", one_sequence=True)
    p.add_argument("--out", metavar="DIR", default=None,
                   help="write the poses (npz/csv/c3d), the timing (live.json) and --render's mp4 here")  # fmt: skip
    p.add_argument("--json", action="store_true", help="print the result as JSON instead of the table")


#: The tables ``deepfuse reproduce --rows`` takes, as it spells them (the tables of
#: :data:`deepfuse.reproduce.ROWS` by :func:`deepfuse.reproduce.table_key`; tests check them)
REPRODUCE_TABLES = ("table2", "table3", "table4", "table5", "table6", "input", "cameras_shut", "imu_at_test_time",
                    "bone_radius", "grid_centre", "training_centring", "bf16_vs_fp32")  # fmt: skip


def configure_reproduce(p: argparse.ArgumentParser) -> None:
    """Arguments of ``deepfuse reproduce``."""
    p.add_argument("out", help="output folder (one sub-folder per run, report.md and report.json; rerun to resume)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--quick", action="store_true", help="reduced version on the synthetic studio (the default)")
    src.add_argument("--data", metavar="ROOT", help="a TotalCapture-format root: the paper's preset, unchanged")
    src.add_argument("--tiny", action="store_true", help=argparse.SUPPRESS)  # smoke size, for tests
    p.add_argument("--seeds", type=_int_at_least(1), default=None, help="seeds per row (default 2)")
    p.add_argument("--rows", action=_ListAction, default=None, metavar="KEY,...",
                   help="comma-separated row keys (t3_fusion; shell patterns such as imu_*) or tables: {} "
                        "(default: all; docs/reproduce.md lists the rows)".format(", ".join(REPRODUCE_TABLES)))  # fmt: skip
    p.add_argument("--h36m", metavar="ROOT", default=None,
                   help="a Human3.6M archive root for Table 2: converted, presets paper_h36m_p1/p2 unchanged "
                   "(default with --quick: a synthetic archive per seed)")  # fmt: skip
