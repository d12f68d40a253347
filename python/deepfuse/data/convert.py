"""``deepfuse convert ROOT OUT``: a TotalCapture-format or Human3.6M dataset -> training-ready shards.

The layout of ROOT is detected (:func:`deepfuse.data.h36m_convert.detect_dataset`). A Human3.6M
root gives 4 cameras per subject (each subject's own extrinsics, stored in the config's
``cameras_by_subject``), the 17 joints (``joints``) and the 32 raw ones (``joints_raw``), no IMU
(no ``bone_quats``), a camera without recordings stored as absent (``camera_present`` False, no
matte; S11 "Directions" has no camera 54138969) and by default the protocols' frames (every 5th
of training subjects, every 64th of test subjects;
:func:`deepfuse.h36m_protocols.convert_frames`); see :mod:`deepfuse.data.h36m_convert`.

Per sequence and frame: decode the mattes, find the visual-hull centre (the test-time grid
centre, :class:`deepfuse.centering.HullCenterer`), threshold, crop and bit-pack each camera's
matte (:func:`deepfuse.packed.pack_matte`), and store the packed mattes (deflate-compressed) with
the IMU bone orientations, the ground-truth joints, the hull centre and per-frame metadata in
HDF5 shards (format: :mod:`deepfuse.data.shards`). No volume is stored: the grid (resolution,
voxel size, yaw, centre) is chosen when the shards are read (:func:`deepfuse.data.shards.voxelize_packed`).

Work is split into shards of at most ``frames_per_shard`` consecutive selected frames of one
sequence (``S{subject}_{sequence}_{part:04d}.h5``). Reliability:

* each shard is written under a hidden temporary name and renamed into place when complete; the
  manifest (``OUT/manifest.json``, written atomically under a lock) lists only complete shards,
  with their sha256 checksums; readers only ever see listed shards; a listed shard that is
  converted again (it no longer verifies, its sequence changed length) leaves the manifest
  before its file is deleted, and ``overwrite`` deletes another configuration's shards only
  once the new manifest no longer lists them, so the manifest never lists a missing file;
* a restarted run skips shards that the manifest lists and whose checksum still matches
  (``verify="checksum"``; ``"size"`` only compares the file size), adopts complete shards that a
  kill left unlisted (their stored checksum is recomputed and must match), deletes the
  temporaries of killed runs, and redoes the rest; results are identical to an uninterrupted run;
* one process at a time converts a sequence into OUT (a lock file ``OUT/.S{n}_{seq}.lock``):
  a second run on the same folder waits for the sequence (saying so), then finds its shards
  done; temporaries of live processes are never removed; ``overwrite`` refuses to start while
  another run is live (``OUT/.convert.lock``);
* Ctrl-C or SIGTERM stops workers and deletes their temporaries; a SIGKILL can leave a hidden
  temporary, which the next run deletes;
* a malformed input file raises :class:`~deepfuse.errors.FormatError` naming the file (before
  anything of that sequence is written where the IMU / ground-truth files are at fault); a full
  disk raises an error naming the file and leaves no partial shard;
* the IMU orientations of a TotalCapture sequence must pass ``deepfuse doctor``'s consistency
  checks (:data:`IMU_CHECK_CODES`: gravity along +z of the Xsens world, bone orientations that
  agree with the ground truth) before its first shard is written: a sequence that fails
  (quaternion columns in the wrong order, swapped calibration files) raises
  :class:`IMUCheckError` naming its ``.sensors`` file and the doctor's hint (``"reading .sensors
  quaternions as x-y-z-w makes them consistent"``), a failed sequence like an unreadable file;
  ``imu_check=False`` (``--no-imu-check``) converts it anyway. The check reads nothing more
  than the conversion does (tens of milliseconds per sequence of ~1500 frames) and is skipped
  for a sequence whose shards are all complete;
* a run that stops at a failing sequence (without ``keep_going``) keeps the shards it
  completed (a rerun resumes there); its exception carries a note saying so (``"stopped at S1
  walking2: 1 of 4 sequences converted, kept in OUT (a rerun resumes; ...)"``), which the
  command line prints on the line before its error;
* an OUT (or ``--report``) that is the wrong kind of entry, lies below a file or takes no file
  raises :class:`ConvertOutputError` (an :class:`~deepfuse.errors.OutputPathError`) naming it
  before the dataset is read, and nothing is written (the errors name convert's parameters,
  ``out``, ``overwrite=True``, ...; on the command line the arguments typed, ``OUT``,
  ``--overwrite``, ...: :data:`CLI_NAMES`);
* the output folder remembers its configuration: converting into it with another
  configuration is refused while it holds shards (:class:`ConvertOutputError`;
  ``overwrite=True`` starts over); a folder holding other files is written into: the converter
  touches only its own names (the manifest, lock files, ``S{n}_{seq}_{part}.h5`` and their
  temporaries);
* a run that leaves no shard (every sequence failed, an interruption before the first one)
  removes the manifest and lock files it made, and OUT itself where it created it; an existing
  OUT keeps all it held before. With ``keep_going`` a failing sequence is reported (the report's
  ``failed_sequences``; the CLI's summary counts sequences converted, already done and failed,
  and exits 1) and the others are converted.

Parallelism: ``workers`` processes across sequences (spawned, so safe with threads and HDF5),
``threads`` rayon threads each (None: the process default, :func:`deepfuse.get_num_threads`:
``DEEPFUSE_NUM_THREADS``, else all cores, divided among the workers); ``shard=(i, n)`` keeps every n-th selected sequence starting at
i, for cluster array jobs sharing one OUT (all jobs must use the same selection options). What
the workers log or print (a sequence's warnings, Python warnings, prints) is sent to the parent
process and printed by it; while the progress bar is drawn every such line, and every line this
process logs or prints, goes above the bar on a line of its own, never into the bar's line.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import hashlib
import io
import logging
import math
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from .._argnames import argument_name, argument_names
from .._atomic import atomic_write_json, check_folder_target, check_target, check_writable, file_lock, stale_temps
from .._cli_args import HULL_RESOLUTION_RANGE, HULL_SIDE_RANGE
from .._words import count as _count
from ..centering import CaptureArea, HullCenterer
from ..errors import ArgumentError, DeepfuseError, FormatError, OutputPathError
from ..geometry import Camera
from . import shards as _sh
from .h36m_convert import H36MConvertSequence, H36MSource, detect_dataset
from .totalcapture import SEEN_SUBJECTS, SPLITS, TCSequence, TotalCapture

__all__ = [
    "ConvertConfig",
    "ConvertError",
    "ConvertOutputError",
    "convert",
    "select_sequences",
    "sequence_split",
    "configure_parser",
    "config_from_args",
    "bound_of",
    "run_cli",
    "STAGES",
    "IMU_CHECK_CODES",
    "IMUCheckError",
]

log = logging.getLogger(__name__)

#: Upper bound on the matte bytes decoded per batch (the batch shrinks for large images).
MATTE_BATCH_BYTES = 256 * 2**20
#: Strides at least this large read frames by seeking instead of decoding every frame.
SEEK_STRIDE = 16
#: Per-shard timing keys (seconds), summed into the report's ``timings``: ``decode`` is the time
#: spent waiting for decoded mattes (decoding overlaps the other stages), ``decode_busy`` the wall
#: time of decoding itself; ``meta`` (opening the sequence) and ``imu_check`` (the IMU
#: consistency check) are counted once per sequence, in its first shard converted.
STAGES = ("meta", "imu_check", "decode", "center", "pack", "write", "commit", "decode_busy")
#: The codes of ``deepfuse doctor``'s IMU checks (:mod:`deepfuse.data.doctor`) whose errors fail a
#: TotalCapture sequence's conversion (:class:`IMUCheckError`): ``gravity`` (the accelerations
#: rotated by the sensor quaternions do not point up) and ``quaternion_order`` (the IMU bone
#: orientations disagree with the ground truth). Their warnings, and the check's other findings
#: (accelerations in g: the shards store no accelerations), are logged and the sequence converted.
IMU_CHECK_CODES = ("gravity", "quaternion_order")

# test hooks (in-process runs only): called after each batch written / each shard committed
_after_batch_hook: Callable[[str, int], None] | None = None
_after_shard_hook: Callable[[dict], None] | None = None


class ConvertError(DeepfuseError, ValueError):
    """The conversion cannot proceed: the output folder's manifest is unreadable (``"...; out's
    manifest is unusable: rerun with overwrite=True ..."``, ``OUT's`` and ``--overwrite`` on the
    command line), another run holds the folder while ``overwrite`` would delete its shards, ...
    (an unusable ``out`` or report path is the subclass :class:`ConvertOutputError`). The command
    line exits 1 for it."""


class ConvertOutputError(OutputPathError, ConvertError):
    """The output folder ``out`` (or the path of ``deepfuse convert --report``) cannot be used,
    found before any conversion: it is the wrong kind of entry (``"out: X is a file, not a
    folder"``), lies below a file (``"out: P is a file, not a folder"``, P the parent), no file can
    be made there (``"out: X cannot be written (Permission denied in FOLDER)"``), or ``out`` holds
    shards of another configuration (``"out: X holds shards converted with another configuration
    (...); convert into a new folder or pass overwrite=True to start over"``, unless
    ``overwrite``). The messages name the Python parameters; ``deepfuse convert`` names the
    arguments typed instead (:data:`CLI_NAMES`: ``"OUT: X is a file, not a folder"``, ``"...
    pass --overwrite to start over"``, ``"--report: X is a folder, not a file"``). Nothing is
    written; a run that created the folder or its lock files removes them.

    An :class:`~deepfuse.errors.OutputPathError` (an ArgumentError and an ``OSError``: the command
    line exits 1, as for every command's unusable output path) and a :class:`ConvertError`, so
    ``except ConvertError`` keeps catching it."""


class IMUCheckError(FormatError):
    """The IMU orientations of a TotalCapture sequence fail ``deepfuse doctor``'s consistency
    check (:data:`IMU_CHECK_CODES`), found before anything of the sequence is written: the message
    names the ``.sensors`` file, what the doctor found and its hint where it has one (``"...;
    reading .sensors quaternions as x-y-z-w makes them consistent (1 deg)"``), the doctor command
    that shows the details and the option that converts anyway (``imu_check=False``;
    ``--no-imu-check`` on the command line). A :class:`~deepfuse.errors.FormatError`: a failed
    sequence like an unreadable file (``keep_going`` converts the others)."""


def _checked(check: Callable[..., Path], path: Any, what: str, **kw: Any) -> Path:
    """``check(path, what, **kw)`` (a check of :mod:`deepfuse._atomic`) with its
    OutputPathError raised as a :class:`ConvertOutputError` (same message)."""
    try:
        return check(path, what, **kw)
    except ConvertOutputError:
        raise
    except OutputPathError as exc:
        raise ConvertOutputError(str(exc)) from exc


def _name(param: str) -> str:
    """What an error calls convert's argument ``param``: the Python parameter (``"out"``), or
    within :func:`run_cli` what the user typed (:data:`CLI_NAMES`: ``"OUT"``, ``"--report"``)."""
    return argument_name(param, param)


def _advice(param: str, python: str, typed_value: str = "") -> str:
    """How advice names giving ``param`` a value: ``python`` from the API (``"overwrite=True"``,
    ``"center='gt'"``), the option typed with ``typed_value`` within :func:`run_cli`
    (``"--overwrite"``, ``"--center gt"``)."""
    typed = argument_name(param, "")
    return f"{typed} {typed_value}".rstrip() if typed else python


def _check_choice(param: str, value: Any, choices: Sequence[str]) -> None:
    """ArgumentError naming ``param`` unless ``value`` is one of ``choices`` (``"center: expected
    'hull', 'gt' or 'gt_bbox', got 'x'"``)."""
    if value not in choices:
        listed = ", ".join(repr(c) for c in choices[:-1]) + f" or {choices[-1]!r}"
        raise ArgumentError(f"{_name(param)}: expected {listed}, got {value!r}")


def _number(value: Any) -> float:
    """``value`` as a float; NaN for what is not a real number (the checks then fail)."""
    try:
        return float(value)
    except (TypeError, ValueError, OverflowError):
        return math.nan


@dataclass
class ConvertConfig:
    """Settings that determine the shards' contents (all recorded in the manifest).

    center : the shards' default grid centring (``"hull"``, ``"gt"`` root joint Hips, or
        ``"gt_bbox"``): what :class:`~deepfuse.data.shards.ShardDataset` and ``deepfuse evaluate``
        use when not told otherwise. The hull centre is stored whatever it says.
    threshold : matte foreground threshold on [0, 1] (uint8: 128); the mattes are packed at it,
        and reading them at another threshold is refused.
    margin : pixels kept around each matte's silhouette bounding box.
    stride, max_frames : take frames 0, stride, 2*stride, ... of each sequence, at most
        ``max_frames`` of them (None: all). ``stride=None``: the dataset's default (TotalCapture
        every frame; Human3.6M the protocols' frames, see the module docstring).
    frames_per_shard : selected frames per shard file (the unit of resumption).
    cameras : 1-based camera numbers to use, each at most once (None: all of the calibration).
    distortion : ``"apply"`` or ``"ignore"`` the calibration's radial distortion.
    compression, compression_level : of the packed mattes (``gzip``: deflate level 0..9 per
        crop, or ``none``).
    batch : frames packed per block (shrunk so the decoded mattes stay under 256 MiB).
    hull_* : :class:`~deepfuse.centering.HullCenterer` settings (``hull_side`` mm of the coarse
        area, None: from the camera layout, else in :data:`HULL_SIDE_RANGE`; ``hull_resolution``
        voxels per side in :data:`HULL_RESOLUTION_RANGE`; ``hull_floor`` finite
        or None; ``hull_min_views`` at most the number of cameras converted when ``center`` is
        ``hull``).
    """

    center: str = "hull"
    threshold: float = 0.5
    margin: int = 8
    stride: int | None = None
    max_frames: int | None = None
    frames_per_shard: int = 2048
    cameras: tuple[int, ...] | None = None
    distortion: str = "apply"
    compression: str = "gzip"
    compression_level: int = 1
    batch: int = 16
    hull_resolution: int = 48
    hull_side: float | None = None
    hull_min_views: int = 3
    hull_miss_tolerance: int = 1
    hull_refine: bool = True
    hull_statistic: str = "centroid"
    hull_floor: float | None = 0.0

    def validate(self) -> ConvertConfig:
        """Check every field (ArgumentError naming it) and normalise types; returns self."""
        c = self
        c.center = str(c.center).lower().replace("-", "_")
        _check_choice("center", c.center, ("hull", "gt", "gt_bbox"))
        if isinstance(c.margin, bool) or int(c.margin) != c.margin or int(c.margin) < 0:
            raise ArgumentError(f"{_name('margin')}: must be a non-negative integer of pixels, got {c.margin!r}")
        if not 0.0 <= float(c.threshold) <= 1.0:
            raise ArgumentError(f"{_name('threshold')}: must be in [0, 1], got {c.threshold}")
        res_lo, res_hi = HULL_RESOLUTION_RANGE
        limits = (("stride", 1), ("frames_per_shard", 1), ("batch", 1), ("hull_resolution", res_lo), ("max_frames", 1))
        for name, low in limits:
            if getattr(c, name) is None and name in ("stride", "max_frames"):
                continue
            if int(getattr(c, name)) < low:
                raise ArgumentError(f"{_name(name)}: must be >= {low}, got {getattr(c, name)}")
        if int(c.hull_resolution) > res_hi:  # VoxelGrid's limit: refused here, not deep in the first sequence
            raise ArgumentError(
                f"{_name('hull_resolution')}: must be {res_lo} to {res_hi} voxels per side, got {c.hull_resolution}"
            )
        _check_choice("distortion", c.distortion, ("apply", "ignore"))
        _check_choice("hull_statistic", c.hull_statistic, ("centroid", "bbox"))
        _sh._compression_options(c.compression, c.compression_level)  # ArgumentError if bad
        if c.cameras is not None:
            cams = [int(k) for k in c.cameras]
            dup = sorted({k for k in cams if cams.count(k) > 1})
            if dup or not cams or min(cams) < 1:
                why = f"camera {dup[0]} given twice" if dup else "expected 1-based camera numbers"
                raise ArgumentError(f"{_name('cameras')}: {why}, got {list(c.cameras)}")
            c.cameras = tuple(cams)
        c.margin, c.frames_per_shard, c.batch = map(int, (c.margin, c.frames_per_shard, c.batch))
        c.stride = None if c.stride is None else int(c.stride)
        c.threshold = float(c.threshold)
        c.max_frames = None if c.max_frames is None else int(c.max_frames)
        if c.hull_side is not None:
            lo, hi = HULL_SIDE_RANGE
            if not lo <= _number(c.hull_side) <= hi:
                raise ArgumentError(
                    f"{_name('hull_side')}: expected a side of {lo:.0f} to {hi:.0f} mm (or None), got {c.hull_side!r}"
                )
            c.hull_side = float(c.hull_side)
        if c.hull_floor is not None and not math.isfinite(_number(c.hull_floor)):
            raise ArgumentError(
                f"{_name('hull_floor')}: expected a finite height in mm (or None), got {c.hull_floor!r}"
            )
        c.hull_floor = None if c.hull_floor is None else float(c.hull_floor)
        for name, low in (("hull_min_views", 1), ("hull_miss_tolerance", 0)):
            v = getattr(c, name)
            if isinstance(v, bool) or not _number(v).is_integer() or _number(v) < low:
                raise ArgumentError(f"{_name(name)}: must be an integer >= {low}, got {v!r}")
            setattr(c, name, int(v))
        return c

    def content(self) -> dict:
        """The settings that affect shard contents (``batch`` does not)."""
        d = asdict(self)
        d.pop("batch")
        d["cameras"] = None if self.cameras is None else list(self.cameras)
        return d


# --- selection ----------------------------------------------------------------------------
def sequence_split(subject: int, sequence: str) -> str:
    """``"train"``, ``"test"`` or ``"other"``: the standard TotalCapture split of a sequence."""
    for name in ("train", "test"):
        subjects, seqs = SPLITS[name]
        if int(subject) in subjects and str(sequence).lower() in seqs:
            return name
    return "other"


def _parse_list(value: Any, kind: type) -> list | None:
    """A list from ``"1,2"`` / ``"S1,S2"`` / ints / names (lower-cased); None stays None."""
    if value is None:
        return None
    items: list[Any]
    if isinstance(value, str):
        items = [v.strip() for v in value.replace(";", ",").split(",") if v.strip()]
    elif isinstance(value, (int, np.integer)):
        items = [value]
    else:
        items = list(value)
    out: list[int | str] = []
    for v in items:
        if kind is int:
            s = str(v).strip().lower().lstrip("s")
            try:
                out.append(int(s))
            except ValueError:
                raise ArgumentError(
                    f"{_name('subjects')}: expected subject numbers like 1,2 or S1,S2, got {v!r}"
                ) from None
        else:
            out.append(str(v).strip().lower())
    return out


def select_sequences(
    available: Sequence[tuple[int, str]],
    split: str = "all",
    subjects: Any = None,
    sequences: Any = None,
    shard: tuple[int, int] = (0, 1),
    source: Any = None,
) -> list[tuple[int, str]]:
    """The (subject, sequence) pairs a run converts: present on disk, in ``split`` (``all``,
    ``train``, ``test``, ``test_seen``, ``test_unseen``; for a Human3.6M ``source`` its
    :data:`~deepfuse.data.h36m_convert.CONVERT_SPLITS`), in ``subjects`` / ``sequences`` if given,
    then every n-th of the sorted list starting at i for ``shard=(i, n)``.

    TotalCapture names are lower-cased; Human3.6M trials keep their file names (``"Directions 1"``)
    and ``sequences`` match them as :func:`deepfuse.data.h36m.normalize_sequence_name` does
    (``directions-1`` selects ``"Directions 1"``)."""
    from .h36m import normalize_sequence_name

    h36m = isinstance(source, H36MSource)
    key = normalize_sequence_name if h36m else str.lower
    pairs = sorted({(int(s), str(q) if h36m else str(q).lower()) for s, q in available})
    sp = str(split).lower()
    if h36m:
        pairs = source.select(sp, pairs)
    elif sp != "all":
        if sp not in SPLITS:
            raise ArgumentError(f"{_name('split')}: expected all or one of {sorted(SPLITS)}, got {split!r}")
        subj, seqs = SPLITS[sp]
        pairs = [p for p in pairs if p[0] in subj and p[1] in seqs]
    su = _parse_list(subjects, int)
    if su is not None:
        pairs = [p for p in pairs if p[0] in set(su)]
    sq = _parse_list(sequences, str)
    if sq is not None:
        want = {key(q) for q in sq}
        pairs = [p for p in pairs if key(p[1]) in want]
    i, n = int(shard[0]), int(shard[1])
    if n < 1 or not 0 <= i < n:
        raise ArgumentError(f"{_name('shard')}: expected i/n with 0 <= i < n, got {i}/{n}")
    return pairs[i::n]


# --- per-process state ------------------------------------------------------------------------
_CENTERERS: dict[str, HullCenterer] = {}


def _centerer(cams: list[Camera], cfg: ConvertConfig, threads: int | None) -> HullCenterer:
    key = hashlib.sha256(_sh.canonical_json([[c.to_dict() for c in cams], cfg.content(), threads]).encode()).hexdigest()
    hc = _CENTERERS.get(key)
    if hc is None:
        area = CaptureArea.from_cameras(cams, cfg.hull_resolution, cfg.hull_side)
        hc = HullCenterer(
            cams,
            area,
            threshold=cfg.threshold,
            min_views=cfg.hull_min_views,
            miss_tolerance=cfg.hull_miss_tolerance,
            refine=cfg.hull_refine,
            statistic=cfg.hull_statistic,
            floor=cfg.hull_floor,
            num_threads=threads,
        )
        _CENTERERS[key] = hc
    return hc


def _file_part(sequence: str) -> str:
    """A sequence name as it appears in file names (Human3.6M's spaces become ``-``)."""
    return str(sequence).replace(" ", "-")


def _label(subject: int, sequence: str) -> str:
    """How messages and the report name a sequence: ``"S1 walking2"``."""
    return f"S{subject} {sequence}"


def _shard_name(subject: int, sequence: str, part: int) -> str:
    return f"{_shard_prefix(subject, sequence)}{part:04d}{_sh.SHARD_SUFFIX}"


def _shard_prefix(subject: int, sequence: str) -> str:
    return f"S{subject}_{_file_part(sequence)}_"


def _part_of(name: str, subject: int, sequence: str) -> int | None:
    """The part number of ``name`` where it is a shard file name of this sequence
    (``S1_walking2_0003.h5``: 3), else None (another sequence's ``S1_walking2_extra_0000.h5``
    included)."""
    prefix = _shard_prefix(subject, sequence)
    tail = name[len(prefix) :] if name.startswith(prefix) else ""
    number = tail[: -len(_sh.SHARD_SUFFIX)] if tail.endswith(_sh.SHARD_SUFFIX) else ""
    return int(number) if number.isdigit() else None


def _entries_of(shards: dict, subject: int, sequence: str) -> dict:
    """The manifest entries (``{name: entry}``) of this sequence's shards."""
    return {k: v for k, v in shards.items() if _part_of(k, subject, sequence) is not None}


def _unlink_quietly(path: Path) -> None:
    """Delete ``path``; a file already gone (or that cannot be deleted) is left as it is."""
    with contextlib.suppress(OSError):
        path.unlink()


def _remove_stale_temps(out: Path, prefix: str) -> None:
    """Delete the temporaries that killed runs left in ``out`` for names starting with ``prefix``
    (never those of live processes: :func:`deepfuse._atomic.stale_temps`)."""
    for t in stale_temps(out, f".{prefix}"):
        _unlink_quietly(t)


#: lock file every run on OUT holds (shared; exclusive for --overwrite)
RUN_LOCK = ".convert.lock"
#: the files of OUT that every run makes (besides the shards and the per-sequence locks)
_OWN_FILES = (_sh.MANIFEST_NAME, _sh.MANIFEST_LOCK, RUN_LOCK)


def _lock_path(out: Path, subject: int, sequence: str) -> Path:
    """The lock file one process holds while it converts a sequence into ``out``."""
    return out / f".S{subject}_{_file_part(sequence)}.lock"


def _open_source(
    root: Any, cfg: ConvertConfig, calibration: Any = None, quiet: bool = False
) -> TotalCapture | H36MSource:
    """The dataset at ``root``, as the layout detected there (:func:`detect_dataset`)."""
    if detect_dataset(root) == "h36m":
        return H36MSource(root, distortion=cfg.distortion, calibration=calibration, quiet=quiet)
    if calibration is not None:
        raise ArgumentError(
            f"{_name('calibration')}: only applies to a Human3.6M root (TotalCapture has calibration.cal)"
        )
    return TotalCapture(root, distortion=cfg.distortion)


def _cameras_of(
    ds: TotalCapture | H36MSource, cfg: ConvertConfig, subject: int | None = None
) -> tuple[list[Camera], list[int]]:
    """(cameras, 1-based camera numbers) to convert; Human3.6M's are per subject (``subject``
    None: the first subject's, to check the numbers)."""
    if isinstance(ds, H36MSource):
        subj = subject if subject is not None else min(ds.ds.calibration)
        cams = ds.cameras_of(subj)
    else:
        cams = ds.cameras
    if cfg.cameras is None:
        numbers = list(range(1, len(cams) + 1))
    else:
        for k in cfg.cameras:
            if not 1 <= k <= len(cams):
                raise ArgumentError(f"{_name('cameras')}: camera {k} does not exist (the calibration has {len(cams)})")
        numbers = list(cfg.cameras)
    if cfg.hull_min_views > len(numbers) and cfg.center == "hull":
        # with --center gt the shards' hull centres are all fallbacks (counted in the report, and
        # training warns when it centres on them); with hull centring nothing would be usable
        views, cameras, gt = _name("hull_min_views"), _name("cameras"), _advice("center", "center='gt'", "gt")
        raise ArgumentError(
            f"{views}: {cfg.hull_min_views} is more than the {len(numbers)} cameras converted "
            f"({cameras}): no voxel could ever be in the hull; lower {views} or convert with {gt}"
        )
    return [cams[k - 1] for k in numbers], numbers


def _sequence_cameras(seq: Any, cams: list[Camera], cam_numbers: list[int]) -> list[Camera]:
    """The cameras of a TotalCapture sequence as its mattes are stored: the calibration camera,
    :meth:`~deepfuse.Camera.scaled` where the sequence's mattes are a uniformly resampled image
    (:attr:`TCSequence.matte_cameras`, what the reader and ``deepfuse doctor`` use). FormatError
    naming the matte file and the sequence where a camera's mattes are another size that no
    uniform scale explains."""
    matte_cams = seq.matte_cameras
    out = []
    for cam, c in zip(cams, cam_numbers):
        mc = matte_cams[c - 1]
        path = seq.paths.get(f"cam{c}")
        if path is not None:
            size = tuple(int(v) for v in seq.matte_source(c).size)
            if size != tuple(int(v) for v in mc.image_size):
                raise FormatError(
                    f"{_label(seq.subject, seq.sequence)}: cam{c} mattes are {size[0]}x{size[1]} but the calibration "
                    f"says {cam.width}x{cam.height}, which no uniform scale maps to the mattes' size",
                    path,
                )
        out.append(mc)
    return out


def _camera_frames(src: Any, frames: np.ndarray, stride: int, where: Any) -> Iterator[np.ndarray]:
    """The mattes (H, W) uint8 of one camera at the given (sorted, evenly spaced) frames: decoded
    in order, or read by seeking for strides of at least SEEK_STRIDE."""
    if frames.size == 0:
        return
    if stride >= SEEK_STRIDE:
        for i in frames:
            yield src.read(int(i))
        return
    start, stop = int(frames[0]), int(frames[-1]) + 1
    it = src.iter(start, stop)
    want = set(int(i) for i in frames)
    for i in range(start, stop):
        try:
            m = next(it)
        except StopIteration:
            raise FormatError(f"{where}: mattes end before frame {i}", src.path) from None
        if i in want:
            yield m


class _MatteBatches:
    """The mattes of one shard's frames, batch by batch, decoded by one thread per camera (PyAV
    releases the GIL) one batch ahead, so decoding overlaps voxelisation and writing.

    Iterating yields (K, H, W) uint8 arrays (a list of K arrays where sizes differ) per frame
    of each batch; ``waited`` is the time the caller waited for decoded mattes, ``busy`` the
    wall time the decode of the batches took (both seconds).
    """

    def __init__(self, job: _Job, frames: np.ndarray, batch: int) -> None:
        from concurrent.futures import ThreadPoolExecutor

        where = _label(job.subject, job.sequence)
        assert job.cfg.stride is not None  # fixed for every job: _plan (TotalCapture) or _open_job (Human3.6M)
        self.streams = [_camera_frames(job.seq.matte_source(c), frames, job.cfg.stride, where) for c in job.cam_numbers]
        self.bounds = [(a, min(frames.size, a + batch)) for a in range(0, frames.size, batch)]
        workers = max(1, min(len(self.streams), int(job.task["threads"] or 1)))
        self.pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="deepfuse-decode")
        self.waited = 0.0
        self.busy = 0.0

    def _decode(self, k: int, n: int) -> tuple[list[np.ndarray], float, float]:
        t0 = time.perf_counter()
        out = [next(self.streams[k]) for _ in range(n)]
        return out, t0, time.perf_counter()

    def _submit(self, i: int) -> list[Any]:
        a, b = self.bounds[i]
        return [self.pool.submit(self._decode, k, b - a) for k in range(len(self.streams))]

    def __enter__(self) -> _MatteBatches:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)

    def __iter__(self) -> Iterator[tuple[int, int, list]]:
        """(a, b, mattes of frames a..b-1 of the shard) per batch."""
        pending = self._submit(0) if self.bounds else []
        for i, (a, b) in enumerate(self.bounds):
            ts = time.perf_counter()
            per_cam = [f.result() for f in pending]
            self.waited += time.perf_counter() - ts
            self.busy += max(t1 for _, _, t1 in per_cam) - min(t0 for _, t0, _ in per_cam)
            # the next batch decodes while this one is voxelised and written
            pending = self._submit(i + 1) if i + 1 < len(self.bounds) else []
            yield a, b, [_stack([cam[j] for cam, _, _ in per_cam]) for j in range(b - a)]


def _stack(fs: list[np.ndarray]) -> Any:
    return np.stack(fs) if len({f.shape for f in fs}) == 1 else fs


def _visibility(cams: list[Camera], joints: np.ndarray) -> np.ndarray:
    """(n, K, J) bool: joint inside camera k's image (in front of it)."""
    if joints.shape[0] == 0:
        return np.zeros((0, len(cams), joints.shape[1]), dtype=bool)
    return np.stack([c.pixels(joints)[1] for c in cams], axis=1)


#: what a shard entry records of the sequence's plan: a shard whose values differ from the
#: current plan (the source got longer or shorter, another --max-frames) is converted again
_PLAN_ATTRS = ("num_parts", "frames", "first_frame", "last_frame", "stride")
_ENTRY_ATTRS = ("subject", "sequence", "part", *_PLAN_ATTRS)


def _entry(attrs: dict, sha: str, nbytes: int, stats: dict, timings: dict, status: str) -> dict:
    """The manifest entry of a shard. stats: partial_frames, center_fallbacks, mismatches, seconds."""
    e = {k: attrs[k] for k in _ENTRY_ATTRS}
    if attrs.get("cameras"):
        e["cameras"] = attrs["cameras"]
    e.update(split=attrs["split"], seen=attrs["seen"], sha256=sha, bytes=int(nbytes))
    e.update(
        partial_frames=int(stats["partial_frames"]),
        center_fallbacks=int(stats["center_fallbacks"]),
        mismatches=list(stats["mismatches"]),
        seconds=round(float(stats["seconds"]), 4),
        timings={k: round(float(v), 5) for k, v in timings.items()},
        status=status,
    )
    return e


def _adopt(path: Path, config_hash: str, mismatches: list[str]) -> dict | None:
    """Manifest entry of a complete shard a killed run left unlisted, if it checks out."""
    try:
        attrs = _sh.read_shard_attrs(path)
        if attrs.get("config_hash") != config_hash or not attrs.get("sha256"):
            return None
        sha = _sh.shard_checksum(path)
        if sha != attrs["sha256"]:
            return None
        import h5py

        with h5py.File(path, "r") as f:
            partial = int(np.count_nonzero(f["partial"][()]))
            fallbacks = int(np.count_nonzero(~f["center_ok"][()]))
    except (FormatError, OSError, KeyError):
        return None
    stats = {"partial_frames": partial, "center_fallbacks": fallbacks, "mismatches": mismatches, "seconds": 0.0}
    return _entry(attrs, sha, path.stat().st_size, stats, {}, "adopted")


def _existing_ok(path: Path, entry: dict, verify: str) -> bool:
    if not path.is_file():
        return False
    if verify == "size":
        return path.stat().st_size == int(entry.get("bytes", -1))
    try:
        return _sh.shard_checksum(path) == entry.get("sha256")
    except FormatError:
        return False


# --- the per-sequence worker -------------------------------------------------------------------
@dataclass
class _Job:
    """One sequence being converted, as a worker sees it."""

    task: dict
    cfg: ConvertConfig
    out: Path
    subject: int
    sequence: str
    cams: list[Camera]
    cam_numbers: list[int]
    seq: Any
    frames: np.ndarray
    num_parts: int
    mismatches: list[str]
    #: per-shard attributes from the source (Human3.6M: dataset, action, split, seen, damaged, ...)
    info: dict = field(default_factory=dict)


def _open_job(task: dict) -> _Job:
    """Open a task's sequence; parses IMU + ground truth (FormatError names the file)."""
    from ..h36m_protocols import convert_frames

    cfg = ConvertConfig(**task["config"]).validate()
    subject, sequence = int(task["subject"]), str(task["sequence"])
    ds = _open_source(task["root"], cfg, task.get("calibration"), quiet=True)
    cams, cam_numbers = _cameras_of(ds, cfg, subject)
    h36m_seq: H36MConvertSequence | None = None
    seq: TCSequence | H36MConvertSequence
    if isinstance(ds, H36MSource):
        seq = h36m_seq = ds.open(subject, sequence, cam_numbers)
    else:
        seq = ds.open(subject, sequence)
    try:
        n_all = seq.num_frames
        mismatches = seq.mismatches
        if h36m_seq is None:
            cams = _sequence_cameras(seq, cams, cam_numbers)
    except BaseException:
        seq.close()
        raise
    if h36m_seq is not None:
        frames = convert_frames(subject, n_all, cfg.stride)
        # the shard's ``stride``: the smallest gap between stored frames (the ``frame`` column is
        # authoritative); .mat masks are read by index, videos decoded at that step
        step = int(np.diff(frames).min()) if frames.size > 1 else int(cfg.stride or 1)
        cfg = replace(cfg, stride=max(step, SEEK_STRIDE) if h36m_seq.random_access else step)
    else:
        frames = np.arange(0, n_all, cfg.stride, dtype=np.int64)
    if cfg.max_frames is not None:
        frames = frames[: cfg.max_frames]
    num_parts = max(1, math.ceil(frames.size / cfg.frames_per_shard)) if frames.size else 0
    out = Path(task["out"])
    info = dict(h36m_seq.attrs(), stride=step) if h36m_seq is not None else {}
    return _Job(task, cfg, out, subject, sequence, cams, cam_numbers, seq, frames, num_parts, mismatches, info)


def _check_imu(job: _Job) -> float:
    """``deepfuse doctor``'s IMU checks on a TotalCapture sequence (its gravity and quaternion-order
    checks, :mod:`deepfuse.data.doctor`, on every frame of the aligned streams the conversion has
    read already). Errors of :data:`IMU_CHECK_CODES` raise :class:`IMUCheckError` naming the
    ``.sensors`` file; the other findings are logged as warnings. A Human3.6M trial (no IMU), or
    a sequence without ground truth (its conversion fails on that), is not checked. Returns the
    seconds the check took."""
    from . import doctor

    seq = job.seq
    if not isinstance(seq, TCSequence) or not seq.has_ground_truth:
        return 0.0
    t0 = time.perf_counter()
    rep = doctor.SequenceReport(job.subject, job.sequence)
    doctor.check_imu(rep, seq)
    tag = _label(job.subject, job.sequence)
    failing = [i for i in rep.issues if i.severity == "error" and i.code in IMU_CHECK_CODES]
    for issue in rep.issues:
        if issue not in failing and issue.severity in ("warning", "error"):
            log.warning("%s: IMU check: %s (converted anyway)", tag, issue.message)
    if failing:
        order = [i.message for i in failing if i.code == "quaternion_order"]
        found = order[0] if order else "; ".join(i.message for i in failing)
        if order and len(order) < len(failing):
            found += "; the gravity check fails too"
        doctor_cmd = f"deepfuse doctor {job.task['root']} --subjects {job.subject} --sequences {job.sequence}"
        raise IMUCheckError(
            f"deepfuse doctor's IMU check fails: {found}; no shard of {tag} was written ({doctor_cmd} shows "
            f"the details; {job.task['no_imu_check']} converts anyway)",
            seq.paths.get("sensors"),
        )
    return time.perf_counter() - t0


def _part_frames(job: _Job, part: int) -> np.ndarray:
    fps = job.cfg.frames_per_shard
    return job.frames[part * fps : (part + 1) * fps]


def _done_entries(job: _Job) -> dict:
    """Manifest entries of this sequence, re-read now that the sequence lock is held (another
    run may have finished shards while this one waited)."""
    done = dict(job.task["done"])
    with contextlib.suppress(FormatError):
        m = _sh.read_manifest(job.out)
        if m is not None and m.get("config_hash") == job.task["config_hash"]:
            done.update(_entries_of(m["shards"], job.subject, job.sequence))
    return done


def _resume(job: _Job, emit: Callable[[str, Any], None]) -> tuple[list[dict], list[tuple[int, str, np.ndarray]]]:
    """Skip listed shards that verify, adopt complete unlisted ones, remove stale temporaries.
    Returns (entries of the shards kept, [(part, name, frames)] still to convert).

    A listed shard that is converted again (it fails verification, or the sequence's plan
    changed) leaves the manifest before its file is deleted: an interrupted or failed rewrite
    never leaves the manifest listing a missing file, or an entry that describes another file."""
    entries, todo = [], []
    done = _done_entries(job)
    _drop_stale_parts(job, done)
    changed: set[str] = set()
    for part in range(job.num_parts):
        name = _shard_name(job.subject, job.sequence, part)
        final = job.out / name
        _remove_stale_temps(job.out, name)
        pf = _part_frames(job, part)
        e = None
        planned = _planned_part(job, part, pf)
        if name in done and not _same_part(done[name], planned):
            log.warning(
                "%s: S%d %s changed since %s was converted (%s); converting it again",
                job.out, job.subject, job.sequence, name, _part_change(done[name], planned),
            )  # fmt: skip
            changed.add(name)
        elif name in done and _existing_ok(final, done[name], job.task["verify"]):
            e = dict(done[name], status="skipped")
        elif name not in done and final.is_file():
            e = _adopt(final, job.task["config_hash"], job.mismatches)
            if e is not None and not _same_part(e, planned):
                e = None
        if e is not None:
            entries.append(e)
            emit("shard", (name, e))
            emit("progress", (int(pf.size), "skipped"))
            continue
        todo.append((part, name, pf))
    _unlist(job, [name for _, name, _ in todo if name in done])
    for _, name, _ in todo:
        final = job.out / name
        if name in changed:
            _unlink_quietly(final)
        elif final.exists():
            log.warning("%s: existing shard does not match the manifest; converting it again", final)
            final.unlink()
    return entries, todo


def _unlist(job: _Job, names: list[str]) -> None:
    """Remove ``names`` from OUT's manifest (done by the worker itself, before it deletes their
    files, so that no reader or later run ever sees a listed shard that is gone)."""
    if not names:
        return

    def remove(m: dict | None) -> dict:
        if m is None:  # nothing lists them (the manifest was deleted by hand meanwhile)
            raise _NothingListed
        if m.get("config_hash") == job.task["config_hash"]:
            for name in names:
                m["shards"].pop(name, None)
        return m

    with contextlib.suppress(_NothingListed):
        _sh.update_manifest(job.out, remove)


class _NothingListed(Exception):
    """Internal: OUT has no manifest to remove entries from."""


def _planned_part(job: _Job, part: int, pf: np.ndarray) -> dict:
    """The :data:`_PLAN_ATTRS` of part ``part`` (frames ``pf``) as the sequence is planned now.
    ``stride`` is the one the shard records: a Human3.6M trial's smallest frame gap (``job.info``),
    not the decoding step ``job.cfg.stride``, which seeks .mat masks at >= SEEK_STRIDE (comparing
    the latter made every rerun on .mat masks convert every shard again)."""
    return {"num_parts": job.num_parts, "frames": int(pf.size), "first_frame": int(pf[0]),
            "last_frame": int(pf[-1]), "stride": job.info.get("stride", job.cfg.stride)}  # fmt: skip


def _same_part(entry: dict, planned: dict) -> bool:
    return all(entry.get(k) == planned[k] for k in _PLAN_ATTRS)


def _part_change(entry: dict, planned: dict) -> str:
    return ", ".join(f"{k} {entry.get(k)} -> {planned[k]}" for k in _PLAN_ATTRS if entry.get(k) != planned[k])


def _drop_stale_parts(job: _Job, done: dict) -> None:
    """Delete the shards of parts the sequence no longer has (its source got shorter), taking
    them off the manifest first, so the folder equals a fresh conversion."""
    prefix = _shard_prefix(job.subject, job.sequence)
    names = set(done)
    with contextlib.suppress(OSError):
        names.update(p.name for p in job.out.glob(f"{prefix}*{_sh.SHARD_SUFFIX}"))
    parts = {name: _part_of(name, job.subject, job.sequence) for name in sorted(names)}
    stale = [name for name, part in parts.items() if part is not None and part >= job.num_parts]
    if not stale:
        return
    log.warning(
        "%s: S%d %s now has %d part(s); removing %s left from a conversion of a longer source",
        job.out, job.subject, job.sequence, job.num_parts, ", ".join(stale),
    )  # fmt: skip
    _unlist(job, [name for name in stale if name in done])
    for name in stale:
        _unlink_quietly(job.out / name)
        done.pop(name, None)


def _convert_sequence(task: dict, emit: Callable[[str, Any], None]) -> list[dict]:
    """Convert (or skip / adopt) every shard of one sequence. Returns the shard entries.

    In a worker process (not the one that made the task) what the sequence logs and prints
    (log records, Python warnings, lines written to ``sys.stdout`` / ``sys.stderr``) goes to the
    parent as events (:func:`_console_to_parent`), which prints it above its progress bar."""
    in_parent = os.getpid() == task.get("parent_pid", os.getpid())
    with contextlib.nullcontext() if in_parent else _console_to_parent(emit):
        return _convert_opened(task, emit)


def _convert_opened(task: dict, emit: Callable[[str, Any], None]) -> list[dict]:
    """:func:`_convert_sequence` in the process that runs it."""
    t_open = time.perf_counter()
    job = _open_job(task)
    try:
        emit("planned", int(job.frames.size))

        def waiting(holder: str) -> None:
            log.warning(
                "%s: S%d %s is being converted by %s; waiting for it", job.out, job.subject, job.sequence, holder
            )

        with file_lock(_lock_path(job.out, job.subject, job.sequence), on_wait=waiting):
            entries, todo = _resume(job, emit)
            if not todo:  # every shard complete: not checked again
                return entries
            for c in job.cam_numbers:  # a missing camera fails here, before any file is written
                job.seq.matte_source(c)
            t_check = time.perf_counter()
            check_s = _check_imu(job) if task.get("imu_check", True) else 0.0  # IMUCheckError: nothing written
            pre = {"meta": t_check - t_open, "imu_check": check_s}
            for part, name, pf in todo:
                e = _write_part(job, part, name, pf, pre, emit)
                pre = {}
                entries.append(e)
                emit("shard", (name, e))
            return entries
    finally:
        job.seq.close()


class _Lines(io.TextIOBase):
    """A text stream that hands what is written to it to ``write`` in whole lines (``"...\n"``,
    several at once where they arrive together); the last unfinished line waits for its newline
    or for :meth:`finish`. What ``sys.stdout`` / ``sys.stderr`` are while a worker's job runs
    (``write`` sends the lines to the parent) and while the parent's bar is drawn (``write``
    prints them above the bar). ``isatty``, ``fileno`` and ``encoding`` are those of ``like``."""

    def __init__(self, write: Callable[[str], None], like: Any) -> None:
        super().__init__()
        self._write, self._like = write, like
        self._partial = ""
        self._lock = threading.Lock()

    def writable(self) -> bool:
        return True

    def write(self, text: str) -> int:
        with self._lock:
            done, newline, self._partial = (self._partial + text).rpartition("\n")
        if newline:
            self._write(done + newline)
        return len(text)

    def finish(self) -> None:
        """Hand on the unfinished line, ended with a newline."""
        with self._lock:
            rest, self._partial = self._partial, ""
        if rest:
            self._write(rest + "\n")

    def isatty(self) -> bool:
        return bool(getattr(self._like, "isatty", lambda: False)())

    def fileno(self) -> int:
        fileno = getattr(self._like, "fileno", None)
        if fileno is None:
            raise io.UnsupportedOperation("fileno")
        return int(fileno())

    @property
    def encoding(self) -> str:  # type: ignore[override]  # TextIOBase's is a read-only property too
        return str(getattr(self._like, "encoding", None) or "utf-8")


#: what a worker sends of a log record (with ``msg``, the formatted message and traceback)
_RECORD_FIELDS = ("name", "levelno", "levelname", "pathname", "filename", "module", "lineno", "funcName",
                  "created", "msecs", "relativeCreated", "thread", "threadName", "process", "processName")  # fmt: skip


class _RecordsToParent(logging.Handler):
    """A worker's log handler: each record goes to the parent as a ``("log", fields)`` event,
    its message formatted here (the arguments need not pickle), for the parent's
    :meth:`_Recorder.event` to hand to its own handlers."""

    def __init__(self, emit: Callable[[str, Any], None]) -> None:
        super().__init__()
        self._emit = emit

    def emit(self, record: logging.LogRecord) -> None:
        try:
            fields = {k: getattr(record, k, None) for k in _RECORD_FIELDS}
            self._emit("log", dict(fields, msg=self.format(record), args=None))
        except Exception:
            self.handleError(record)


@contextlib.contextmanager
def _console_to_parent(emit: Callable[[str, Any], None]) -> Iterator[None]:
    """In a worker process, while it converts a sequence: its log records (every logger's: the
    root's handlers are replaced by :class:`_RecordsToParent`) and the lines written to
    ``sys.stdout`` / ``sys.stderr`` (prints, Python warnings) go to the parent as ``"log"`` and
    ``("output", (stream name, lines))`` events instead of straight to the terminal, where they
    would land inside the parent's progress bar. Restored afterwards (a worker runs several
    sequences)."""
    root = logging.getLogger()
    handlers = root.handlers
    out = _Lines(lambda text: emit("output", ("stdout", text)), sys.stdout)
    err = _Lines(lambda text: emit("output", ("stderr", text)), sys.stderr)
    root.handlers = [_RecordsToParent(emit)]
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            yield
    finally:
        root.handlers = handlers
        out.finish()
        err.finish()


def _shard_attrs(job: _Job, part: int, pf: np.ndarray) -> dict:
    return {
        "format": _sh.FORMAT_NAME,
        "version": _sh.FORMAT_VERSION,
        "subject": job.subject,
        "sequence": job.sequence,
        "part": part,
        **_planned_part(job, part, pf),
        "split": sequence_split(job.subject, job.sequence),
        "seen": bool(job.subject in SEEN_SUBJECTS),
        "config_hash": job.task["config_hash"],
        "config": job.task["content"],
        **_own_cameras(job),
        **job.info,
    }


def _own_cameras(job: _Job) -> dict:
    """``{"cameras": [...]}`` where a sequence's cameras differ from the configuration's (mattes
    stored at another resolution than the calibration's: the scaled cameras the shard's mattes
    were packed and its hull carved with, which :class:`ShardDataset` then uses), else ``{}``."""
    own = [c.to_dict() for c in job.cams]
    configured = job.task["content"].get("cameras") or []
    return {} if not configured or own == configured else {"cameras": own}


def _batch_size(job: _Job) -> int:
    frame_bytes = sum(c.width * c.height for c in job.cams)
    return max(1, min(job.cfg.batch, MATTE_BATCH_BYTES // max(frame_bytes, 1)))


def _write_part(
    job: _Job, part: int, name: str, pf: np.ndarray, pre: dict[str, float], emit: Callable[[str, Any], None]
) -> dict:
    """Convert and commit one shard (frames ``pf`` of the sequence); returns its entry. ``pre``:
    seconds of the per-sequence stages done before it (``meta``, ``imu_check``), counted in it."""
    t0 = time.perf_counter()
    tm = dict.fromkeys(STAGES, 0.0)
    tm.update(pre)
    cfg, threads = job.cfg, job.task["threads"]
    joints = np.ascontiguousarray(job.seq.joints[pf])
    bone = None if job.seq.bone_quats is None else np.ascontiguousarray(job.seq.bone_quats[pf])
    extra = _source_arrays(job, pf)
    jq_all = job.seq.joint_quats
    jq = None if jq_all is None else np.ascontiguousarray(jq_all[pf])
    vis = _visibility(job.cams, joints)
    attrs = _shard_attrs(job, part, pf)
    hc = _centerer(job.cams, cfg, threads)
    batch = _batch_size(job)
    state: dict[str, Any] = {"prev": None, "fallbacks": 0, "partial": 0}
    codec, level = _sh._compression_options(cfg.compression, cfg.compression_level)
    with _sh.ShardWriter(
        job.out / name, pf.size, len(job.cams), attrs, num_joints=joints.shape[1],
        num_bones=0 if bone is None else bone.shape[1], with_joint_quats=jq is not None, codec=codec, level=level,
        num_joints_raw=extra["joints_raw"].shape[1] if "joints_raw" in extra else 0,
    ) as w, _MatteBatches(job, pf, batch) as decoder:  # fmt: skip
        for a, b, mattes in decoder:
            arrays = _packed_batch(job, hc, mattes, state, tm)
            ts = time.perf_counter()
            present = np.array([[p is not None for p in fr] for fr in arrays["mattes"]], dtype=bool).reshape(b - a, -1)
            partial = np.any(present & ~vis[a:b].all(axis=2), axis=1)
            state["partial"] += int(partial.sum())
            arrays.update(joints=joints[a:b], frame=pf[a:b], partial=partial, joint_visible=vis[a:b],
                          **{k: v[a:b] for k, v in extra.items()})  # fmt: skip
            if bone is not None:
                arrays["bone_quats"] = bone[a:b]
            if jq is not None:
                arrays["joint_quats"] = jq[a:b]
            w.write(**arrays)
            tm["write"] += time.perf_counter() - ts
            emit("progress", (b - a, "converted"))
            if _after_batch_hook is not None:
                _after_batch_hook(name, b)
        tm["decode"], tm["decode_busy"] = decoder.waited, decoder.busy
        ts = time.perf_counter()
        sha, nbytes = w.commit()
        tm["commit"] += time.perf_counter() - ts
    stats = {
        "partial_frames": state["partial"],
        "center_fallbacks": state["fallbacks"],
        "mismatches": job.mismatches,
        "seconds": time.perf_counter() - t0,
    }
    return _entry(attrs, sha, nbytes, stats, tm, "converted")


def _source_arrays(job: _Job, pf: np.ndarray) -> dict[str, np.ndarray]:
    """Per-frame arrays only some sources have: Human3.6M's ``joints_raw`` (n, 32, 3) mm."""
    raw = getattr(job.seq, "joints_raw", None)
    return {} if raw is None else {"joints_raw": np.ascontiguousarray(raw[pf])}


def _packed_batch(job: _Job, hc: HullCenterer, mattes: list, state: dict, tm: dict) -> dict:
    """Hull centres and packed mattes of one batch of frames (``state`` carries the previous hull
    centre and the fallback count between batches; ``tm`` accumulates stage seconds). A matte
    that is None (a camera without a matte for that frame) stays None: an absent channel. So is
    every matte of a camera the source marks absent (``camera_present``: Human3.6M's S11
    "Directions" has no camera 54138969; its all-zero mattes only serve the hull, where they
    count as a camera that sees nothing)."""
    from ..packed import pack_matte

    cfg = job.cfg
    ts = time.perf_counter()
    res = hc.batch(mattes, previous=state["prev"])
    centers = np.stack([x.center for x in res])
    ok = np.array([x.ok for x in res])
    nvox = np.array([x.num_voxels for x in res], dtype=np.int32)
    state["prev"] = centers[-1]
    state["fallbacks"] += int(np.count_nonzero(~ok))
    tm["center"] += time.perf_counter() - ts
    ts = time.perf_counter()
    present = getattr(job.seq, "camera_present", None)
    keep = [True] * len(job.cams) if present is None else [bool(v) for v in present]
    packed = [
        [None if m is None or not keep[k] else pack_matte(m, cfg.threshold, cfg.margin) for k, m in enumerate(frame)]
        for frame in mattes
    ]
    tm["pack"] += time.perf_counter() - ts
    return {"mattes": packed, "center": centers, "center_ok": ok, "center_voxels": nvox}


# --- the driver ------------------------------------------------------------------------------
def _config_diff(a: dict, b: dict) -> list[str]:
    keys = sorted(set(a) | set(b))
    return [f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in keys if a.get(k) != b.get(k)]


def _prepare_output(out: Path) -> None:
    """Create OUT and its manifest lock file; :class:`ConvertOutputError` naming ``out`` otherwise.
    :func:`convert` checked OUT up front; the kind of entry is checked again here because a run
    that waited for the run lock comes back here (:func:`_locked_output`), and OUT's own files
    (manifest, lock files) must be files."""
    _checked(check_folder_target, out, _name("out"))
    for name in _OWN_FILES:
        _checked(check_target, out / name, _name("out"))
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd = os.open(out / _sh.MANIFEST_LOCK, os.O_RDWR | os.O_CREAT, 0o644)
        os.close(fd)
    except OSError as exc:
        raise ConvertOutputError(f"{_name('out')}: {out} cannot be written ({exc.strerror or exc})") from exc


@dataclass
class _Plan:
    """What a run converts and how its output folder is identified."""

    root: Path
    out: Path
    cfg: ConvertConfig
    pairs: list[tuple[int, str]]
    content: dict
    config_hash: str
    full_config: dict


def _h36m_content(ds: H36MSource, cfg: ConvertConfig, pairs: list, cam_numbers: list[int]) -> dict:
    """What a Human3.6M conversion adds to the recorded configuration: the per-subject cameras
    (``cameras`` is left empty: no camera set serves every subject), the joint sets, the frame
    selection and the absence of IMUs."""
    from ..h36m_protocols import PROTOCOL_METRICS

    subjects = sorted({s for s, _ in pairs})
    by_subject = {f"S{s}": [c.to_dict() for c in _cameras_of(ds, cfg, s)[0]] for s in subjects}
    frames = ({"mode": "stride", "stride": cfg.stride} if cfg.stride is not None else
              {"mode": "protocols", "train_stride": 5, "test_stride": 64, "protocols": sorted(PROTOCOL_METRICS)})  # fmt: skip
    return {
        "dataset": "h36m", "cameras": [], "cameras_by_subject": by_subject, "num_joints": 17,
        "num_joints_raw": 32, "num_imus": 0, "frame_selection": frames,
        "camera_ids": [ds.cameras_of(subjects[0] if subjects else 1)[c - 1].name for c in cam_numbers],
    }  # fmt: skip


def _plan(root: Any, out: Any, cfg: ConvertConfig, split: str, subjects: Any, sequences: Any, shard: Any,
          calibration: Any = None) -> _Plan:  # fmt: skip
    from .. import __version__

    root = Path(root).resolve()
    calibration = None if calibration is None else str(Path(calibration).resolve())
    ds = _open_source(root, cfg, calibration)
    if cfg.stride is None and not isinstance(ds, H36MSource):
        cfg.stride = 1  # TotalCapture: every frame
    cams, cam_numbers = _cameras_of(ds, cfg)
    pairs = select_sequences(ds.sequences(), split, subjects, sequences, shard, source=ds)
    content = cfg.content()
    content["cameras"] = [c.to_dict() for c in cams]
    content["camera_numbers"] = cam_numbers
    content["dataset"] = "totalcapture"
    content["matte_packing"] = "deepfuse.packed.pack_matte rows, numpy.packbits bitorder='big'"
    content["matte_codec"] = _sh._compression_options(cfg.compression, cfg.compression_level)[0]
    if isinstance(ds, H36MSource):
        content.update(_h36m_content(ds, cfg, pairs, cam_numbers))
    content["format_version"] = _sh.FORMAT_VERSION
    config_hash = hashlib.sha256(_sh.canonical_json(content).encode()).hexdigest()
    full_config = dict(content, dataset_root=str(root), center_mode=cfg.center, deepfuse_version=__version__)
    if calibration is not None:
        full_config["calibration"] = calibration
    return _Plan(root, Path(out), cfg, pairs, content, config_hash, full_config)


def _manifest_init(plan: _Plan, overwrite: bool) -> tuple[Callable[[dict | None], dict], list[str]]:
    """The manifest update that (re)starts the folder for this configuration, and the list it
    fills with the shards of the replaced manifest (``overwrite``), which the caller deletes
    once the new manifest is written: an interrupted or failed overwrite leaves the old
    manifest with all its files, never a manifest listing deleted shards.

    A manifest of another configuration is refused while it lists shards (unless
    ``overwrite``, which deletes them); one that lists none protects nothing and is replaced,
    so a run that failed before its first shard never blocks the corrected rerun."""
    out = plan.out
    replaced: list[str] = []

    def init(m: dict | None) -> dict:
        if m is not None and m.get("config_hash") != plan.config_hash:
            if m.get("shards") and not overwrite:
                diff = _config_diff(m.get("config", {}), plan.full_config)
                diff = [d for d in diff if not d.startswith(("dataset_root", "deepfuse_version"))]
                raise ConvertOutputError(
                    f"{_name('out')}: {out} holds shards converted with another configuration ({'; '.join(diff[:6]) or 'config hash differs'}); "
                    f"convert into a new folder or pass {_advice('overwrite', 'overwrite=True')} to start over"
                )
            replaced[:] = list(m.get("shards", {}))
            m = None
        if m is None:
            m = {"format": _sh.FORMAT_NAME, "version": _sh.FORMAT_VERSION, "config": plan.full_config,
                 "config_hash": plan.config_hash, "shards": {}}  # fmt: skip
        elif m["config"].get("dataset_root") != str(plan.root):
            log.warning(
                "%s: converting %s into shards made from %s (same configuration)",
                out,
                plan.root,
                m["config"].get("dataset_root"),
            )
        return m

    return init, replaced


#: ``extra`` of the log record of a sequence that failed with ``keep_going``: the command line,
#: which lists the failures after its summary, drops these records (each failure is said once).
_FAILURE_RECORD = {"deepfuse_convert_failure": True}


class _Recorder:
    """The parent's side of a run: progress bar, report and manifest updates per shard."""

    def __init__(self, plan: _Plan, init: Callable[[dict | None], dict], progress: bool, keep_going: bool) -> None:
        self.plan, self.init, self.keep_going = plan, init, keep_going
        self.shards: list[dict] = []
        self.failures: list[str] = []
        #: "S{n} seq" -> "converted" / "skipped" (every shard already complete) / "failed"
        self.outcomes: dict[str, str] = {}
        self.recorded: dict[str, str] = {}
        #: the task whose failure stopped the run (without keep_going)
        self.stopped: dict | None = None
        self.bar = None
        #: where the workers' printed lines go (the streams as they were before the bar)
        self.streams = {"stdout": sys.stdout, "stderr": sys.stderr}
        self._redirect = contextlib.ExitStack()
        if progress:
            from tqdm import tqdm
            from tqdm.contrib.logging import logging_redirect_tqdm

            # A sequence's frame count is known only once a worker has opened it, so the bar's
            # total grows sequence by sequence; the postfix says how many sequences are finished
            # (and how many have started) out of all, the honest measure of the whole run.
            self.bar = tqdm(total=0, unit="frame", desc="convert", dynamic_ncols=True, smoothing=0.1, file=sys.stderr)
            # while the bar is drawn every line printed goes above it, on its own line, instead of
            # after the bar's text: log records (of this process, and those the workers send),
            # Python warnings and prints (sys.stdout / sys.stderr), and the workers' printed lines
            self._redirect.enter_context(logging_redirect_tqdm())
            for name, redirect in (("stdout", contextlib.redirect_stdout), ("stderr", contextlib.redirect_stderr)):
                stream = self.streams[name]
                lines = _Lines(functools.partial(self.write, stream=stream), stream)
                self._redirect.callback(lines.finish)  # after the stream is restored
                self._redirect.enter_context(redirect(lines))
        self.sequences_started = self.sequences_done = 0
        self._show_counts()

    def _show_counts(self) -> None:
        """The bar's postfix: the sequences finished and running, of all."""
        if self.bar is not None:
            n = len(self.plan.pairs)
            self.bar.set_postfix_str(
                f"sequences {self.sequences_done}/{n} finished, {self.sequences_started - self.sequences_done} running"
            )

    def write(self, text: str, stream: Any) -> None:
        """Print ``text`` (whole lines) to ``stream``; while the bar is drawn, above it: the bar is
        cleared, the text written and the bar drawn again, under tqdm's lock (which its own
        redraws and ``tqdm.write`` take), so that no line is ever drawn into the bar's."""
        if self.bar is None:
            stream.write(text)
            stream.flush()
            return
        with self.bar.get_lock():
            self.bar.clear(nolock=True)
            stream.write(text)
            stream.flush()
            self.bar.refresh(nolock=True)

    def event(self, task: Any, kind: str, payload: Any) -> None:
        if kind == "planned" and self.bar is not None:
            self.sequences_started += 1
            self.bar.total += int(payload)
            self._show_counts()
        elif kind == "progress" and self.bar is not None:
            self.bar.update(int(payload[0]))
        elif kind == "shard":
            self.shard(*payload)
        elif kind == "log":  # a worker's log record: this process's handlers print it
            record = logging.makeLogRecord(payload)
            logger = logging.getLogger(record.name)
            if logger.isEnabledFor(record.levelno):
                logger.handle(record)
        elif kind == "output":  # lines a worker printed
            name, text = payload
            self.write(text, self.streams.get(name, self.streams["stderr"]))

    def shard(self, name: str, e: dict) -> None:
        if self.recorded.get(name) == e["sha256"]:
            return
        self.recorded[name] = e["sha256"]
        self.shards.append(dict(e, name=name))
        if e["status"] == "skipped":
            return

        def add(m: dict | None) -> dict:
            m = self.init(m)
            m["shards"][name] = {k: v for k, v in e.items() if k != "status"}
            return m

        _sh.update_manifest(self.plan.out, add)
        if _after_shard_hook is not None:
            _after_shard_hook(dict(e, name=name))

    def result(self, task: dict, entries: list[dict]) -> None:
        for e in entries:
            self.shard(_shard_name(e["subject"], e["sequence"], e["part"]), e)
        done = bool(entries) and all(e["status"] != "converted" for e in entries)
        self._sequence_finished(task, "skipped" if done else "converted")

    def _sequence_finished(self, task: dict, outcome: str) -> None:
        self.outcomes[_label(task["subject"], task["sequence"])] = outcome
        self.sequences_done += 1
        self.sequences_started = max(self.sequences_started, self.sequences_done)
        self._show_counts()

    def _finished(self) -> list[str]:
        """The sequences finished (converted, or every shard already complete)."""
        return [n for n, o in self.outcomes.items() if o in ("converted", "skipped")]

    def failed(self, task: dict, exc: BaseException) -> None:
        if not self.keep_going:
            self.stopped = task
            raise exc
        msg = f"{_label(task['subject'], task['sequence'])}: {type(exc).__name__}: {exc}"
        log.error("%s", msg, extra=_FAILURE_RECORD)
        self.failures.append(msg)
        self._sequence_finished(task, "failed")

    def stop_note(self) -> str | None:
        """What a run stopped by a failing sequence keeps (``"stopped at S1 walking2: 1 of 4
        sequences converted, kept in OUT (a rerun resumes; ...)"``); None when it keeps no shard."""
        if self.stopped is None or not self.shards:
            return None
        name = _label(self.stopped["subject"], self.stopped["sequence"])
        finished = self._finished()
        skipped = sum(self.outcomes[n] == "skipped" for n in finished)
        what = f"{len(finished)} of {_count(len(self.plan.pairs), 'sequence')}"
        if skipped:
            what += f" done ({len(finished) - skipped} converted, {skipped} already complete)"
        else:
            what += " converted"
        unfinished = [_label(e["subject"], e["sequence"]) for e in self.shards]
        unfinished = [n for n in unfinished if n not in finished]
        if unfinished:  # the shards the failing sequence (or others still running) completed
            whose = unfinished[0] if len(set(unfinished)) == 1 else "sequences not finished"
            what += f" and {_count(len(unfinished), 'shard')} of {whose}"
        going = _advice("keep_going", "keep_going=True")
        return (f"stopped at {name}: {what}, kept in {self.plan.out} (a rerun resumes; {going} converts the "
                "others and lists the failures)")  # fmt: skip

    def interrupt_note(self) -> str | None:
        """What a run stopped by Ctrl-C (or SIGTERM) keeps (``"interrupted: 1 of 4 sequences
        converted and 3 shards in all kept in OUT (a rerun resumes)"``); None when it keeps no shard."""
        if not self.shards:
            return None
        done = len(self._finished())
        return (f"interrupted: {done} of {_count(len(self.plan.pairs), 'sequence')} done and "
                f"{_count(len(self.shards), 'shard')} in all kept in {self.plan.out} (a rerun resumes)")  # fmt: skip

    def close(self) -> None:
        self._redirect.close()  # the streams and log handlers restored, unfinished lines printed
        if self.bar is not None:
            self.bar.close()


def _tasks(plan: _Plan, manifest: dict, verify: str, threads: int, imu_check: bool = True) -> list[dict]:
    tasks = []
    for s, q in plan.pairs:
        done = _entries_of(manifest["shards"], s, q)
        tasks.append(
            {"root": str(plan.root), "out": str(plan.out), "subject": s, "sequence": q, "config": asdict(plan.cfg),
             "content": plan.content, "config_hash": plan.config_hash, "done": done, "verify": verify,
             "threads": threads, "calibration": plan.full_config.get("calibration"), "imu_check": imu_check,
             "no_imu_check": _advice("imu_check", "imu_check=False"), "parent_pid": os.getpid()}
        )  # fmt: skip
    return tasks


def _sweep(plan: _Plan) -> None:
    """After an interrupted run: delete the temporaries its (now dead) workers left."""
    for s, q in plan.pairs:
        _remove_stale_temps(plan.out, _shard_prefix(s, q))


def _report(
    plan: _Plan,
    shards: list,
    failures: list,
    seconds: float,
    workers: int,
    threads: int | None,
    outcomes: dict[str, str] | None = None,
    imu_check: bool = True,
) -> dict:
    """The run report (see :func:`convert`); frame counts come from the shard entries, the
    sequence lists from ``outcomes`` ("S{n} seq" -> converted / skipped / failed)."""
    timings: dict[str, float] = {}
    for e in shards:
        if e["status"] != "converted":
            continue
        for k, v in e.get("timings", {}).items():
            timings[k] = timings.get(k, 0.0) + v
    converted = sum(e["frames"] for e in shards if e["status"] == "converted")
    skipped = sum(e["frames"] for e in shards if e["status"] != "converted")
    names = [_label(s, q) for s, q in plan.pairs]
    outcomes = outcomes or {}
    return {
        "out": str(plan.out),
        "root": str(plan.root),
        "sequences": names,
        "converted_sequences": [n for n in names if outcomes.get(n) == "converted"],
        "skipped_sequences": [n for n in names if outcomes.get(n) == "skipped"],
        "failed_sequences": [n for n in names if outcomes.get(n) == "failed"],
        "shards": shards,
        "frames": converted + skipped,
        "converted_frames": converted,
        "skipped_frames": skipped,
        "failures": failures,
        "config": plan.full_config,
        "seconds": seconds,
        "frames_per_s": converted / seconds if seconds > 0 else 0.0,
        "timings": timings,
        "partial_frames": sum(e["partial_frames"] for e in shards),
        "center_fallbacks": sum(e["center_fallbacks"] for e in shards),
        "workers": workers,
        "threads": threads,
        "imu_check": bool(imu_check),
    }


def convert(
    root: str | os.PathLike,
    out: str | os.PathLike,
    config: ConvertConfig | None = None,
    *,
    split: str = "all",
    subjects: Any = None,
    sequences: Any = None,
    shard: tuple[int, int] = (0, 1),
    workers: int = 1,
    threads: int | None = None,
    overwrite: bool = False,
    verify: str = "checksum",
    progress: bool = True,
    keep_going: bool = False,
    calibration: str | os.PathLike | None = None,
    imu_check: bool = True,
) -> dict:
    """Convert the selected sequences of a TotalCapture-format tree or a Human3.6M root at
    ``root`` into shards in ``out`` (see the module docstring; ``calibration`` is Human3.6M's
    ``camera-parameters.json`` / ``cameras.h5``, None: the one in ``root``). Returns a report dict:

    ``out``, ``sequences`` (list of ``S{n} seq``), ``converted_sequences`` (at least one shard
    converted by this run, or nothing to convert), ``skipped_sequences`` (every shard already
    complete), ``failed_sequences`` (with ``keep_going``), ``shards`` (entries of this run, each
    with a ``status`` of converted / skipped / adopted), ``frames`` (selected, of the sequences
    that did not fail), ``converted_frames``,
    ``skipped_frames``, ``seconds``, ``frames_per_s`` (converted frames / wall time),
    ``timings`` (seconds per stage summed over the shards converted by this run: meta,
    imu_check, decode (waiting for mattes), center, pack, write, commit, decode_busy; see
    :func:`bound_of`), ``partial_frames``, ``center_fallbacks``, ``failures`` (with
    ``keep_going``: ``"S{n} seq: ErrorType: message"``), ``config``, ``workers``, ``threads``,
    ``imu_check`` (whether the IMU check ran).

    imu_check : run ``deepfuse doctor``'s IMU checks (gravity, quaternion order:
        :data:`IMU_CHECK_CODES`) on each TotalCapture sequence before its first shard is
        written (not on one whose shards are all complete). A sequence that fails them is a
        failed sequence, like one with an unreadable file: :class:`IMUCheckError` (a
        :class:`~deepfuse.errors.FormatError`) naming its ``.sensors`` file and the doctor's
        hint; with ``keep_going`` the others are converted and it is listed in
        ``failed_sequences`` / ``failures``, without it the run stops. False converts such a
        sequence anyway (its ``bone_quats`` are then what the files say). Human3.6M has no IMU.

    A run stopped by a failing sequence (without ``keep_going``) keeps the shards it completed
    (the manifest lists them; a rerun resumes there) and adds a note to the exception saying
    what was kept (``"stopped at S1 walking2: 1 of 4 sequences converted, kept in OUT (a rerun
    resumes; keep_going=True converts the others and lists the failures)"``).

    A run that leaves no shard in ``out`` (every sequence failed, an interruption before the
    first shard, nothing to convert) removes what it created there: the manifest, the lock
    files, and ``out`` itself (with the parent folders it made) where it did not exist; a folder
    that existed keeps everything it held before. Nothing is removed while another run is live
    on ``out``.

    An ``out`` that is a file, lies below one or takes no file (a probe file is made and removed
    at once), or holds shards of another configuration (without ``overwrite``), raises
    :class:`ConvertOutputError` (an :class:`~deepfuse.errors.OutputPathError` and a
    :class:`ConvertError`) naming ``out`` and the path, before anything is written. Errors about
    an argument name its parameter (``"out: X is a file, not a folder"``, ``"pass
    overwrite=True"``); :func:`run_cli` names what the user typed (:data:`CLI_NAMES`: ``OUT``,
    ``--overwrite``).
    """
    from .._pool import run_tasks
    from .._threads import get_num_threads

    t_start = time.perf_counter()
    cfg = (config or ConvertConfig()).validate()
    default_threads = get_num_threads()  # a bad DEEPFUSE_NUM_THREADS fails here, before anything is written
    _check_choice("verify", verify, ("checksum", "size"))
    workers = int(workers)
    if workers < 1:
        raise ArgumentError(f"{_name('workers')}: must be >= 1, got {workers}")
    # an unusable OUT fails here, before the dataset is read (a probe file made and removed at once)
    out = _checked(check_folder_target, out, _name("out"), writable=True)
    plan = _plan(root, out, cfg, split, subjects, sequences, shard, calibration)
    if not plan.pairs:  # nothing selected: OUT is not created, nor a manifest or locks left in it
        return _report(plan, [], [], time.perf_counter() - t_start, workers, threads, imu_check=imu_check)
    if threads is None:  # the process default (DEEPFUSE_NUM_THREADS, else all cores), shared by the workers
        threads = max(1, default_threads // min(workers, len(plan.pairs)))
    before = _folder_state(plan.out)
    try:
        with _locked_output(plan.out, overwrite):
            init, replaced = _manifest_init(plan, overwrite)
            try:
                manifest = _sh.update_manifest(plan.out, init, replace_unreadable=overwrite)
            except FormatError as exc:
                if getattr(exc, "path", None) != plan.out / _sh.MANIFEST_NAME:
                    raise
                raise ConvertError(
                    f"{exc}; {_name('out')}'s manifest is unusable: rerun with {_advice('overwrite', 'overwrite=True')} "
                    "to start over (complete shards of this configuration are checked and kept), or delete the file"
                ) from exc
            for name in replaced:  # another configuration's, no longer listed
                _unlink_quietly(plan.out / name)
            rec = _Recorder(plan, init, progress, keep_going)
            try:
                run_tasks(
                    _convert_sequence, _tasks(plan, manifest, verify, threads or 1, imu_check), workers=workers,
                    on_event=rec.event, on_result=rec.result, on_error=rec.failed,
                    recoverable=(DeepfuseError, OSError, ValueError),
                )  # fmt: skip
            except BaseException as exc:
                _sweep(plan)
                note = rec.interrupt_note() if isinstance(exc, KeyboardInterrupt) else rec.stop_note()
                if note is not None and isinstance(exc, (Exception, KeyboardInterrupt)):
                    exc.add_note(note)
                raise
            finally:
                rec.close()
        return _report(plan, rec.shards, rec.failures, time.perf_counter() - t_start, workers, threads, rec.outcomes,
                       imu_check)  # fmt: skip
    finally:
        _remove_if_empty(plan, before)


@dataclass(frozen=True)
class _FolderState:
    """OUT before a run: whether it existed, the names it held, and the topmost of OUT and its
    parents that did not exist (what the run creates)."""

    existed: bool
    names: frozenset[str]
    top_created: Path | None


def _folder_state(out: Path) -> _FolderState:
    existed = out.is_dir()
    names: frozenset[str] = frozenset()
    if existed:
        with contextlib.suppress(OSError):
            names = frozenset(os.listdir(out))
    top = None
    if not out.exists():
        top = out
        for parent in out.parents:
            if parent.exists():
                break
            top = parent
    return _FolderState(existed, names, top)


def _remove_if_empty(plan: _Plan, before: _FolderState) -> None:
    """After a run: where OUT holds no shard (its manifest lists none, and nothing but the
    converter's own files appeared), delete the files this run created (manifest, lock files)
    and, if the run created OUT, OUT and the parent folders it made. Only while no other run is
    live (the run lock is free); never anything that was there before the run. Best effort: a
    failure to remove leaves the files (they are harmless to a later run)."""
    out = plan.out
    ours = set(_OWN_FILES) | {_lock_path(out, s, q).name for s, q in plan.pairs}
    made = ours - before.names
    if not made or not out.is_dir():
        return
    try:
        with file_lock(out / RUN_LOCK, blocking=False) as alone:
            if not alone:  # another run converts into OUT: it is that run's folder too
                return
            try:
                m = _sh.read_manifest(out)
            except FormatError:
                return
            now = set(os.listdir(out))
            if (m is not None and m.get("shards")) or not now <= before.names | ours:
                return  # a shard (or a temporary, or another file) is there: keep the folder as it is
            for name in sorted(made & now, key=lambda n: n == RUN_LOCK):  # the held run lock last
                (out / name).unlink()
    except OSError as exc:
        log.warning("%s: could not remove the files of a run that wrote no shard (%s)", out, exc)
        return
    if before.top_created is not None:
        with contextlib.suppress(OSError):
            for folder in (out, *out.parents):
                folder.rmdir()  # fails, and stops, at a folder something else was put in
                if folder == before.top_created:
                    break


@contextlib.contextmanager
def _locked_output(out: Path, overwrite: bool) -> Iterator[None]:
    """Create OUT (:func:`_prepare_output`) and hold its run lock (:func:`_run_lock`). A run
    that waited for the lock while a run that wrote no shard removed OUT (see
    :func:`_remove_if_empty`) holds the lock of a deleted file: it creates OUT again and retries."""
    for _ in range(8):
        _prepare_output(out)
        with contextlib.ExitStack() as stack:
            try:
                stack.enter_context(_run_lock(out, overwrite))
            except FileNotFoundError:  # OUT was removed between its creation and the lock
                continue
            if (out / RUN_LOCK).is_file():
                yield
                return
    raise ConvertError(f"{out}: the output folder was removed repeatedly while this run started")


@contextlib.contextmanager
def _run_lock(out: Path, overwrite: bool) -> Iterator[None]:
    """Every run holds ``OUT/.convert.lock`` shared; ``overwrite`` (which may delete shards)
    needs it exclusively and refuses while another run is live; a normal run waits for an
    overwriting one."""

    def waiting(holder: str) -> None:
        log.warning("%s: waiting for the overwriting run of %s to finish", out, holder)

    with file_lock(out / RUN_LOCK, shared=not overwrite, blocking=not overwrite, on_wait=waiting) as held:
        if not held:
            raise ConvertError(
                f"{out}: another deepfuse convert is running on this folder; {_advice('overwrite', 'overwrite=True')} "
                "(which deletes its shards) must wait until it has finished"
            )
        yield


# --- CLI -------------------------------------------------------------------------------------
def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``deepfuse convert`` (defined in :mod:`deepfuse._cli_args`)."""
    from .._cli_args import configure_convert

    configure_convert(parser)


def config_from_args(args: argparse.Namespace) -> ConvertConfig:
    """The validated :class:`ConvertConfig` of parsed ``deepfuse convert`` arguments."""
    return ConvertConfig(
        center=args.center,
        threshold=args.threshold,
        margin=args.margin,
        stride=args.stride,
        max_frames=args.max_frames,
        frames_per_shard=args.frames_per_shard,
        cameras=None if args.cameras is None else tuple(args.cameras),
        distortion=args.distortion,
        compression=args.compression,
        compression_level=args.compression_level,
        batch=args.batch,
        hull_side=args.hull_side,
        hull_resolution=args.hull_resolution,
        hull_statistic=args.hull_statistic,
        hull_floor=args.hull_floor,
        hull_min_views=args.hull_min_views,
        hull_miss_tolerance=args.hull_miss_tolerance,
        hull_refine=not args.no_hull_refine,
    ).validate()


def bound_of(timings: dict) -> tuple[str, dict[str, float]]:
    """What limits a conversion, from its summed stage timings (seconds): decoding runs in
    threads beside the rest, so it is the bound when its wall time exceeds the main thread's work
    (centre + pack + write + commit); otherwise the largest of those is. Returns
    (bound, {stage: seconds}) with ``decode`` the decode wall time and ``waited`` the part of
    it the main thread waited for."""
    t = {k: float(timings.get(k, 0.0)) for k in STAGES}
    split = {"decode": t["decode_busy"] or t["decode"], "waited": t["decode"], "center": t["center"],
             "pack": t["pack"], "write": t["write"] + t["commit"]}  # fmt: skip
    main = {k: split[k] for k in ("center", "pack", "write")}
    if not any(split.values()):
        return "-", split
    bound = "decode" if split["decode"] >= sum(main.values()) else max(main, key=lambda k: main[k])
    return bound, split


def _summary(rep: dict, cfg: ConvertConfig, out: str) -> str:
    """The one-line summary of a run (and the time split where it converted frames): the
    sequences converted, already done and failed, then the shards and frames."""
    n_conv = sum(1 for e in rep["shards"] if e["status"] == "converted")
    n_skip = len(rep["shards"]) - n_conv
    seqs = (
        f"{_count(len(rep['sequences']), 'sequence')} ({len(rep['converted_sequences'])} converted, "
        f"{len(rep['skipped_sequences'])} already done, {len(rep['failed_sequences'])} failed)"
    )
    bound, split = bound_of(rep["timings"])
    parts = ", ".join(f"{k} {v:.1f}" for k, v in split.items())
    line = f"\ndeepfuse convert: time split (s): {parts}; bound by {bound}" if rep["converted_frames"] else ""
    return (
        f"deepfuse convert: {seqs}, {_count(rep['frames'], 'frame')} -> {out} "
        f"({_count(n_conv, 'shard')} converted, {n_skip} already complete; {_count(rep['converted_frames'], 'frame')} "
        f"in {rep['seconds']:.1f} s = {rep['frames_per_s']:.1f} frames/s; centre {cfg.center}, "
        f"{_count(rep['center_fallbacks'], 'hull fallback')}, {_count(rep['partial_frames'], 'partial frame')}){line}"
    )


def _check_report_target(path: Path) -> None:
    """:class:`ConvertOutputError` naming the report (``report``; ``--report`` within
    :func:`run_cli`) and the path when the report cannot be
    written there, checked before the conversion (:func:`deepfuse._atomic.check_target` with a
    probe file made and removed at once): a folder, a path below a file, a folder that takes no
    file, or a folder that does not exist (the report is written after the conversion, into an
    existing folder)."""
    where = _name("report")
    target = _checked(check_target, path, where)
    if not target.parent.is_dir():
        raise ConvertOutputError(f"{where}: {target}: the folder {target.parent} does not exist (create it first)")
    _checked(check_writable, target, where)


#: :func:`convert`'s arguments (and the report path) by the names a ``deepfuse convert`` user
#: typed them: its errors name these (``OUT: f is a file, not a folder``, ``pass --overwrite``;
#: the Python API keeps ``out: ...``, ``pass overwrite=True``), and so do the messages of
#: :meth:`ConvertConfig.validate` for the fields that have an option (``convert --threshold 2``:
#: ``--threshold: must be in [0, 1], got 2.0``; the API says ``threshold: ...``) and of the
#: ``hull_min_views`` check against the cameras (``--hull-min-views: 9 is more than ...``).
CLI_NAMES = {"root": "ROOT", "out": "OUT", "report": "--report", "overwrite": "--overwrite",
             "calibration": "--calibration", "split": "--split", "subjects": "--subjects", "shard": "--shard",
             "workers": "--workers", "verify": "--verify", "cameras": "--cameras", "center": "--center",
             "threshold": "--threshold", "margin": "--margin", "stride": "--stride", "max_frames": "--max-frames",
             "frames_per_shard": "--frames-per-shard", "distortion": "--distortion", "batch": "--batch",
             "hull_side": "--hull-side", "hull_resolution": "--hull-resolution", "hull_floor": "--hull-floor",
             "hull_statistic": "--hull-statistic", "hull_min_views": "--hull-min-views",
             "hull_miss_tolerance": "--hull-miss-tolerance", "keep_going": "--keep-going",
             "imu_check": "--no-imu-check"}  # fmt: skip


class _DropFailureRecords(logging.Filter):
    """Drops the log records of sequences that failed with ``keep_going`` (:data:`_FAILURE_RECORD`)."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not getattr(record, "deepfuse_convert_failure", False)


def run_cli(args: argparse.Namespace) -> int:
    """Run ``deepfuse convert`` from parsed arguments; returns the exit status.

    Errors (DeepfuseError, OSError) propagate to :func:`deepfuse.cli.main`, which prints them
    on one line; SIGTERM is turned into KeyboardInterrupt so that temporaries are removed.
    Errors about an argument name what the user typed (:data:`CLI_NAMES`: ``OUT``,
    ``--report``), not the Python parameter. A run stopped by a failing sequence prints what it
    kept in OUT on the line before that error (``deepfuse convert: stopped at S1 walking2: 1 of 4
    sequences converted, kept in OUT (a rerun resumes; --keep-going converts the others and lists
    the failures)``); with ``--keep-going`` each failure is printed once, after the summary
    (``deepfuse convert: failed: S1 walking2: IMUCheckError: ...``). The progress bar is drawn
    only where stderr is a terminal (and not with ``--no-progress``)."""
    with argument_names(CLI_NAMES):
        return _run_cli(args)


def _run_cli(args: argparse.Namespace) -> int:
    import signal

    cfg = config_from_args(args)
    if args.report:
        _check_report_target(Path(args.report))  # before the conversion, not after it
    old = signal.getsignal(signal.SIGTERM)

    def _term(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    with contextlib.suppress(ValueError):  # not in the main thread
        signal.signal(signal.SIGTERM, _term)
    listed_later = _DropFailureRecords()  # the failures are printed after the summary, not logged too
    log.addFilter(listed_later)
    try:
        rep = convert(
            args.root, args.out, cfg, split=args.split, subjects=args.subjects, sequences=args.sequences,
            shard=args.shard, workers=args.workers, threads=args.threads, overwrite=args.overwrite,
            verify=args.verify, progress=not args.no_progress and sys.stderr.isatty(), keep_going=args.keep_going,
            calibration=getattr(args, "calibration", None), imu_check=not getattr(args, "no_imu_check", False),
        )  # fmt: skip
    except (DeepfuseError, OSError, KeyboardInterrupt) as exc:
        for note in getattr(exc, "__notes__", ()):
            if isinstance(note, str) and note.startswith(("stopped at ", "interrupted: ")):  # what OUT keeps
                print(f"deepfuse convert: {note}", file=sys.stderr)
        raise
    finally:
        log.removeFilter(listed_later)
        with contextlib.suppress(ValueError, TypeError):
            signal.signal(signal.SIGTERM, old)
    if not rep["sequences"]:
        print(f"deepfuse convert: error: no sequence of {args.root} matches the selection (--split, --subjects, "
              "--sequences, --shard); nothing was written", file=sys.stderr)  # fmt: skip
        return 1
    if args.report:
        try:
            atomic_write_json(args.report, rep, indent=1, sort_keys=True)
        except OSError as exc:
            raise ConvertError(f"{_name('report')}: {args.report} cannot be written ({exc.strerror or exc})") from exc
    print(_summary(rep, cfg, args.out))
    for f in rep["failures"]:
        print(f"deepfuse convert: failed: {f}", file=sys.stderr)
    if rep["failures"] and not Path(args.out).exists():
        print(f"deepfuse convert: no shard was written; {args.out} was not kept", file=sys.stderr)
    return 1 if rep["failures"] else 0
