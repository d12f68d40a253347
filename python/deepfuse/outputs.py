"""Per-sequence pose outputs: ``.npz``, ``.csv`` and C3D, each written atomically.

A :class:`PoseTrack` holds what a prediction run produces for one sequence: joints per frame in
world millimetres (+z up), the joint names, the frame indices, the grid centre per frame and a
per-joint confidence in [0, 1] (:mod:`deepfuse.confidence`). :func:`write_outputs` writes

* ``<name>.npz``: arrays ``names`` (J,) str, ``frames`` (N,) int64, ``joints`` (N, J, 3) float64 mm,
  ``centers`` (N, 3) float64 mm, ``confidence`` (N, J) float64 and, for a track with expected
  errors (weights with a confidence calibration), ``expected_error_mm`` (N, J) float64 mm;
* ``<name>.csv``: one row per frame, columns ``frame``, then for each joint ``<joint>_x``,
  ``<joint>_y``, ``<joint>_z`` (mm, 6 decimals), ``<joint>_conf`` and, with expected errors,
  ``<joint>_err_mm``;
* ``<name>.c3d``: the joints as C3D markers (labels = joint names, ``POINT:UNITS`` ``mm``,
  ``POINT:RATE`` the frame rate, 32-bit float storage so a coordinate ``x`` is kept to within
  ``|x| * 6e-8`` mm, i.e. better than 1e-3 mm anywhere in a 16 m studio). The C3D file's frame
  numbers count from ``frames[0] + 1`` (C3D frames are 1-based); its frames are the rows of the
  track in order. C3D's limits are checked before anything is written (:class:`ArgumentError`):
  1 to 255 joints, names of at most 255 characters, a first frame number ``frames[0] + 1`` of at
  most 65535 (a 16-bit header field; longer tracks from there on are fine), coordinates and a
  positive frame rate within the 32-bit float range.

The readers :func:`read_npz`, :func:`read_csv` and :func:`read_c3d` invert the writers.
C3D files are written and read with the ``c3d`` package.

Errors: a writer given a folder as its file (or a path below a file) or a track without joints
(which no format could be read back from) raises
:class:`~deepfuse.errors.ArgumentError` before it writes anything, and so does
:func:`write_outputs` for any file it cannot write (it writes all of its files or none). A
``track`` that is not a :class:`PoseTrack` raises :class:`~deepfuse.errors.DTypeError`. A reader
raises :class:`~deepfuse.errors.MissingInputError` (a :class:`FileNotFoundError`, naming the
path) for a missing file or a folder, :class:`~deepfuse.errors.DTypeError` for a ``path`` that
is no path (an int is never taken for a file descriptor), and
:class:`~deepfuse.errors.FormatError` naming the file (and the line, where known) for one that
is malformed or truncated, or whose values a :class:`PoseTrack` does not accept.
"""

from __future__ import annotations

import csv
import io
import os
import warnings
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypedDict

import numpy as np

from ._atomic import atomic_path, atomic_write_bytes, atomic_write_text, check_target
from ._validate import as_float_array, check_finite, existing_file
from .errors import ArgumentError, DeepfuseError, DTypeError, FormatError, ShapeError

__all__ = ["PoseTrack", "write_outputs", "write_npz", "write_csv", "write_c3d", "read_npz", "read_csv", "read_c3d"]

FORMATS: tuple[str, ...] = ("npz", "csv", "c3d")
_BAD_NAME_CHARS = set(',"\n\r\t ')
#: C3D limits: the header's 16-bit first frame number (the c3d package reads a larger one
#: back wrongly), one-byte parameter dimensions (markers, label length).
_C3D_MAX_FIRST_FRAME = 65535
_C3D_MAX_MARKERS = 255
_C3D_MAX_LABEL = 255
_INT64_LIMIT = 2.0**63


def _check_names(names: Any, num_joints: int) -> tuple[str, ...]:
    if (
        isinstance(names, (str, bytes)) or not hasattr(names, "__iter__") or getattr(names, "ndim", 1) == 0
    ):  # 0-d: no items
        raise DTypeError(f"names: expected a sequence of {num_joints} joint names, got {type(names).__name__}")
    out = tuple(str(n) for n in names)
    if len(out) != num_joints:
        raise ShapeError(f"names: {len(out)} joint names for {num_joints} joints")
    for n in out:
        if not n or _BAD_NAME_CHARS & set(n) or not n.isascii():
            raise ArgumentError(f"names: joint name {n!r} must be non-empty ASCII without spaces, commas or quotes")
    if len(set(out)) != len(out):
        dup = sorted({n for n in out if out.count(n) > 1})
        raise ArgumentError(f"names: joint names must be unique, repeated: {dup}")
    return out


def _frame_indices(frames: Any, n: int) -> np.ndarray:
    """``frames`` as (n,) int64: integer-valued, within int64, non-negative, strictly increasing."""
    try:
        f = np.asarray(frames)
    except Exception as exc:  # ragged lists, a tensor that requires grad, ...
        raise DTypeError(f"frames: cannot be converted to an array of frame indices ({exc})") from exc
    if f.shape != (n,):
        raise ShapeError(f"frames: expected shape ({n},) like joints, got {f.shape}")
    if f.dtype.kind not in "iuf":
        raise DTypeError(f"frames: expected integer frame indices, got dtype {f.dtype}")
    if f.size and f.dtype.kind == "f" and not np.all(np.mod(f, 1) == 0):
        raise ArgumentError("frames: expected integer frame indices")
    if f.size and f.dtype.kind != "i" and not float(np.abs(f).max()) < _INT64_LIMIT:
        raise ArgumentError(f"frames: frame index {f[np.argmax(np.abs(f))]} does not fit int64")
    f = f.astype(np.int64)
    if f.size and (f.min() < 0 or np.any(np.diff(f) <= 0)):
        raise ArgumentError("frames: expected non-negative, strictly increasing frame indices")
    return f


@dataclass(frozen=True, eq=False)
class PoseTrack:
    """The poses of one sequence, validated on construction (arrays are copied, read-only).

    Attributes
    ----------
    joints : (N, J, 3) float64
        Joint positions per frame, world mm.
    names : tuple of J str
        Joint names (ASCII, unique, no spaces/commas/quotes: they become CSV columns and C3D labels).
    frames : (N,) int64
        Frame index of each row (>= 0, strictly increasing).
    centers : (N, 3) float64
        Grid centre per frame, world mm.
    confidence : (N, J) float64
        Per-joint confidence in [0, 1].
    expected_error : (N, J) float64 or None
        Per-joint expected error in mm from the weights' confidence calibration
        (:class:`deepfuse.confidence.ConfidenceCalibration`); None when the weights carry none.
    """

    joints: np.ndarray
    names: tuple[str, ...]
    frames: np.ndarray
    centers: np.ndarray
    confidence: np.ndarray
    expected_error: np.ndarray | None = None

    def __post_init__(self) -> None:
        put = object.__setattr__
        j = as_float_array(self.joints, "joints")
        if j.ndim != 3 or j.shape[-1] != 3:
            raise ShapeError(f"joints: expected shape (N, J, 3), got {j.shape}")
        n, nj = j.shape[:2]
        check_finite(j, "joints")
        put(self, "names", _check_names(self.names, nj))
        f = _frame_indices(self.frames, n)
        c = as_float_array(self.centers, "centers")
        if c.shape != (n, 3):
            raise ShapeError(f"centers: expected shape ({n}, 3) like joints, got {c.shape}")
        check_finite(c, "centers")
        q = as_float_array(self.confidence, "confidence")
        if q.shape != (n, nj):
            raise ShapeError(f"confidence: expected shape ({n}, {nj}) like joints, got {q.shape}")
        check_finite(q, "confidence")
        if q.size and (q.min() < 0 or q.max() > 1):
            raise ArgumentError(f"confidence: expected values in [0, 1], got [{q.min():.3g}, {q.max():.3g}]")
        arrays = [("joints", j), ("frames", f), ("centers", c), ("confidence", q)]
        if self.expected_error is not None:
            x = as_float_array(self.expected_error, "expected_error")
            if x.shape != (n, nj):
                raise ShapeError(f"expected_error: expected shape ({n}, {nj}) like joints, got {x.shape}")
            check_finite(x, "expected_error")
            if x.size and x.min() < 0:
                raise ArgumentError(f"expected_error: expected mm >= 0, got a minimum of {x.min():.3g}")
            arrays.append(("expected_error", x))
        for name, arr in arrays:
            arr = arr.copy()
            arr.setflags(write=False)
            put(self, name, arr)

    @property
    def num_frames(self) -> int:
        """N, the number of frames (rows of ``joints``)."""
        return int(self.joints.shape[0])


# --------------------------------------------------------------------------------------------------
# Writers
# --------------------------------------------------------------------------------------------------


def _check_track(track: Any) -> PoseTrack:
    if not isinstance(track, PoseTrack):
        raise DTypeError(f"track: expected a deepfuse.outputs.PoseTrack, got {type(track).__name__}")
    return track


def _check_c3d(track: PoseTrack, frame_rate: Any) -> float:
    """The frame rate as a float, after checking ``track`` and ``frame_rate`` against what a C3D
    file can hold (:class:`ArgumentError` naming the argument); see the module docstring."""
    try:
        rate = float(frame_rate)
    except (TypeError, ValueError, OverflowError):
        rate = float("nan")
    with np.errstate(over="ignore", under="ignore"):
        rate32 = np.float32(rate)
    if not (np.isfinite(rate32) and rate32 > 0):
        raise ArgumentError(
            f"frame_rate: expected a positive number of Hz (a 32-bit float in C3D, below 3.4e38), got {frame_rate!r}"
        )
    n, nj = track.joints.shape[:2]
    if n == 0:
        raise ArgumentError("track: a C3D file needs at least one frame")
    if not 1 <= nj <= _C3D_MAX_MARKERS:
        raise ArgumentError(f"names: a C3D file holds 1 to {_C3D_MAX_MARKERS} markers, the track has {nj} joints")
    long = [name for name in track.names if len(name) > _C3D_MAX_LABEL]
    if long:
        raise ArgumentError(
            f"names: C3D labels have at most {_C3D_MAX_LABEL} characters, {long[0][:20]!r}... has {len(long[0])}"
        )
    first = int(track.frames[0]) + 1
    if first > _C3D_MAX_FIRST_FRAME:
        raise ArgumentError(
            f"frames: a C3D file's frame numbers start at frames[0] + 1, which must be <= {_C3D_MAX_FIRST_FRAME} "
            f"(a 16-bit header field), got frames[0] = {first - 1}"
        )
    with np.errstate(over="ignore", invalid="ignore"):
        ok = np.isfinite(track.joints.astype(np.float32))
    if not ok.all():
        bad = tuple(int(i) for i in np.argwhere(~ok)[0])
        raise ArgumentError(
            f"joints: {track.joints[bad]:.3g} mm at index {bad} is beyond the 32-bit float range of C3D (|x| < 3.4e38)"
        )
    return rate


def _check_joints(track: PoseTrack, fmt: str) -> None:
    """:class:`ArgumentError` for a track without joints, which ``fmt`` (``"CSV"``, ``".npz"``)
    could not be read back from (like C3D, which holds 1 to 255 markers)."""
    if not track.names:
        raise ArgumentError(f"names: a {fmt} file needs at least one joint, the track has 0 joints")


def _csv_text(track: PoseTrack) -> str:
    _check_joints(track, "CSV")
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    cols = ("x", "y", "z", "conf") if track.expected_error is None else ("x", "y", "z", "conf", "err_mm")
    w.writerow(["frame"] + [f"{n}_{s}" for n in track.names for s in cols])
    nj = len(track.names)
    exp = track.expected_error if track.expected_error is not None else np.zeros((track.num_frames, nj, 0))
    for f, pose, conf, x in zip(track.frames, track.joints, track.confidence, exp):
        vals = np.concatenate([pose, conf[:, None], np.asarray(x).reshape(nj, len(cols) - 4)], axis=1).reshape(-1)
        w.writerow([str(int(f))] + [f"{v:.6f}" for v in vals])
    return buf.getvalue()


def _c3d_bytes(track: PoseTrack, rate: float) -> bytes:
    """The C3D file of a track checked by :func:`_check_c3d`."""
    import c3d

    writer = c3d.Writer(point_rate=rate, analog_rate=0.0, point_scale=-1.0, point_units="mm  ")
    nj = len(track.names)
    analog = np.zeros((0, 0), dtype=np.float32)
    frames = []
    for pose in track.joints:
        pts = np.zeros((nj, 5), dtype=np.float32)
        pts[:, :3] = pose
        frames.append((pts, analog))
    writer.add_frames(frames)
    writer.set_point_labels(list(track.names))
    writer.set_start_frame(int(track.frames[0]) + 1)
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="No analog data")
        writer.write(buf)
    return buf.getvalue()


class _NpzExtra(TypedDict, total=False):
    """The optional arrays of :func:`write_npz`."""

    expected_error_mm: np.ndarray


def write_npz(path: str | os.PathLike, track: PoseTrack) -> Path:
    """Write ``track`` to an ``.npz`` (arrays ``names``, ``frames``, ``joints``, ``centers``,
    ``confidence`` and, when the track has it, ``expected_error_mm``), atomically. Returns the path.
    A ``path`` that is a folder and a track without joints raise :class:`ArgumentError` before
    anything is written."""
    check_target(path)
    track = _check_track(track)
    _check_joints(track, ".npz")
    extra: _NpzExtra = {} if track.expected_error is None else {"expected_error_mm": track.expected_error}
    with atomic_path(path) as tmp:
        with open(tmp, "xb") as fh:
            np.savez(fh, names=np.array(track.names), frames=track.frames, joints=track.joints,
                     centers=track.centers, confidence=track.confidence, **extra)  # fmt: skip
    return Path(path)


def write_csv(path: str | os.PathLike, track: PoseTrack) -> Path:
    """Write ``track`` as CSV: ``frame``, then ``<joint>_x,_y,_z`` (mm, 6 decimals),
    ``<joint>_conf`` (6 decimals) and, when the track has expected errors, ``<joint>_err_mm``
    (6 decimals) per joint; one row per frame. Returns the path. A ``path`` that is a folder
    and a track without joints (no column to read back) raise :class:`ArgumentError` before
    anything is written."""
    check_target(path)
    return atomic_write_text(path, _csv_text(_check_track(track)))


def write_c3d(path: str | os.PathLike, track: PoseTrack, frame_rate: float) -> Path:
    """Write the joints of ``track`` as C3D markers (mm, float storage, ``frame_rate`` Hz).

    Marker residuals are 0 (valid) and camera masks empty. Returns the path. A ``path`` that
    is a folder, a bad ``frame_rate`` and a track beyond C3D's limits (module docstring) raise
    :class:`ArgumentError` before anything is written.
    """
    check_target(path)
    track = _check_track(track)
    rate = _check_c3d(track, frame_rate)
    return atomic_write_bytes(path, _c3d_bytes(track, rate))


def write_outputs(
    out_dir: str | os.PathLike,
    name: str,
    track: PoseTrack,
    *,
    frame_rate: float,
    formats: Sequence[str] = FORMATS,
) -> dict[str, Path]:
    """Write ``track`` as ``out_dir/<name>.<fmt>`` for each of ``formats`` (``npz``, ``csv``, ``c3d``).

    Returns ``{fmt: path}``. Each file is written atomically (a failing write leaves no file).
    Everything is checked before the first file is written, so bad input leaves no file at all:
    an ``out_dir`` that is a file, a ``<name>.<fmt>`` that is a folder, a track without joints
    and, with ``c3d`` among the formats, a bad ``frame_rate`` or a track beyond C3D's limits
    (module docstring) raise :class:`ArgumentError`. ``frame_rate`` is only used (and checked) for the C3D file.
    """
    track = _check_track(track)
    try:
        fmts = list(formats)
    except TypeError:
        fmts = []
    bad = [f for f in fmts if f not in FORMATS]
    if bad or not fmts or isinstance(formats, str):
        raise ArgumentError(f"formats: expected a non-empty subset of {FORMATS}, got {formats!r}")
    stem = str(name)
    if not stem or "/" in stem or "\\" in stem or stem in (".", ".."):
        raise ArgumentError(f"name: expected a file stem without path separators, got {name!r}")
    out = Path(out_dir)
    for fmt in fmts:
        check_target(out / f"{stem}.{fmt}")
    # every file's content is made before the first is written: nothing is left half-written
    c3d_data = _c3d_bytes(track, _check_c3d(track, frame_rate)) if "c3d" in fmts else b""
    csv_text = _csv_text(track) if "csv" in fmts else ""
    if "npz" in fmts:
        _check_joints(track, ".npz")
    paths: dict[str, Path] = {}
    for fmt in fmts:
        p = out / f"{stem}.{fmt}"
        if fmt == "npz":
            paths[fmt] = write_npz(p, track)
        elif fmt == "csv":
            paths[fmt] = atomic_write_text(p, csv_text)
        else:
            paths[fmt] = atomic_write_bytes(p, c3d_data)
    return paths


# --------------------------------------------------------------------------------------------------
# Readers
# --------------------------------------------------------------------------------------------------


def _track_from_file(path: Any, *args: Any) -> PoseTrack:
    """``PoseTrack(*args)`` of values read from ``path``: what it refuses is a FormatError naming the file."""
    try:
        return PoseTrack(*args)
    except DeepfuseError as exc:
        raise FormatError(str(exc), path) from exc


def read_npz(path: str | os.PathLike) -> PoseTrack:
    """Read a file written by :func:`write_npz` back into a :class:`PoseTrack`.

    A missing file or a folder raises :class:`~deepfuse.errors.MissingInputError` (a
    :class:`FileNotFoundError`; other errors opening it their :class:`OSError`); a file that is not such an ``.npz`` (junk, truncated, an array
    missing, a single ``.npy`` array, values a :class:`PoseTrack` refuses) raises
    :class:`FormatError` naming the file.
    """
    path = existing_file(path, ".npz pose file")
    with open(path, "rb") as fh:
        try:
            z = np.load(fh, allow_pickle=False)
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
            raise FormatError(f"not a readable .npz ({exc})", path) from exc
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise FormatError("not an .npz archive (a single .npy array?)", path)
        try:
            with z:
                data = {k: z[k] for k in ("names", "frames", "joints", "centers", "confidence")}
                extra = z["expected_error_mm"] if "expected_error_mm" in z.files else None
        except KeyError as exc:
            raise FormatError(f"missing array {exc}", path) from exc
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
            raise FormatError(f"not a readable .npz ({exc})", path) from exc
    names = data["names"]
    if names.ndim != 1 or names.dtype.kind != "U":
        raise FormatError(
            f"names: expected a 1-D array of joint name strings, got shape {names.shape} dtype {names.dtype}", path
        )
    return _track_from_file(path, data["joints"], tuple(names.tolist()), data["frames"], data["centers"],
                            data["confidence"], extra)  # fmt: skip


def _csv_rows(path: str | os.PathLike) -> list[tuple[int, list[str]]]:
    """``(line, fields)`` of every row of a UTF-8 CSV file (FormatError for undecodable text or
    a row the csv module refuses)."""
    with open(path, encoding="utf-8", newline="") as fh:
        reader = csv.reader(fh)
        rows: list[tuple[int, list[str]]] = []
        try:
            for row in reader:
                rows.append((reader.line_num, row))
        except UnicodeDecodeError as exc:
            raise FormatError(f"not UTF-8 text ({exc.reason})", path) from exc
        except csv.Error as exc:
            raise FormatError(f"not a readable CSV ({exc})", path, reader.line_num) from exc
    return rows


def read_csv(path: str | os.PathLike, centers: Any = None) -> PoseTrack:
    """Read a file written by :func:`write_csv`. The CSV holds no grid centres: they are
    ``centers`` if given, else zeros. Values are as written (6 decimals).

    A missing file or a folder raises :class:`~deepfuse.errors.MissingInputError` (a
    :class:`FileNotFoundError`); a malformed one :class:`FormatError`
    naming the file (and the line, for a bad header, a bad row or a frame number that is not a
    non-negative integer above the previous one). A ``centers`` of the wrong shape raises
    :class:`~deepfuse.errors.ShapeError`."""
    path = existing_file(path, "CSV pose file")
    lines = _csv_rows(path)
    rows = [r for _, r in lines]
    if not rows or not rows[0] or rows[0][0] != "frame" or len(rows[0]) < 5:
        raise FormatError("expected a header 'frame,<joint>_x,<joint>_y,<joint>_z,<joint>_conf,...'", path, 1)
    head = rows[0][1:]
    cols = (
        ("x", "y", "z", "conf", "err_mm") if len(head) > 4 and head[4].endswith("_err_mm") else ("x", "y", "z", "conf")
    )
    w = len(cols)
    if len(head) % w:
        raise FormatError(f"expected {w} columns per joint, got {len(head)} columns after 'frame'", path, 1)
    names = []
    for i in range(0, len(head), w):
        base = head[i][:-2]
        if [f"{base}_{s}" for s in cols] != head[i : i + w]:
            raise FormatError(f"unexpected columns {head[i : i + w]}", path, 1)
        names.append(base)
    ncol = len(rows[0])
    values = []
    for line, r in lines[1:]:
        if len(r) != ncol:
            raise FormatError(f"expected {ncol} fields, got {len(r)}", path, line)
        try:
            values.append([float(v) for v in r])
        except ValueError as exc:
            raise FormatError(f"bad value ({exc})", path, line) from exc
    table = np.array(values, dtype=np.float64).reshape(-1, ncol)
    f = table[:, 0]
    with np.errstate(invalid="ignore"):
        bad = np.flatnonzero(~((np.mod(f, 1) == 0) & (np.abs(f) < _INT64_LIMIT)))
    if bad.size:
        i = int(bad[0])
        raise FormatError(f"frame: expected an integer frame number, got {lines[i + 1][1][0]!r}", path, lines[i + 1][0])
    frames = f.astype(np.int64)
    for i in np.flatnonzero(frames < 0)[:1]:
        raise FormatError(f"frame: {frames[i]} is negative", path, lines[i + 1][0])
    for i in np.flatnonzero(np.diff(frames) <= 0)[:1] + 1:
        raise FormatError(f"frame: {frames[i]} does not follow {frames[i - 1]}", path, lines[i + 1][0])
    vals = table[:, 1:].reshape(len(table), len(names), w)
    extra = vals[..., 4] if w == 5 else None
    track = _track_from_file(path, vals[..., :3], tuple(names), frames, np.zeros((len(table), 3)), vals[..., 3], extra)
    if centers is None:
        return track
    return PoseTrack(track.joints, track.names, track.frames, centers, track.confidence, track.expected_error)


def read_c3d(path: str | os.PathLike) -> tuple[tuple[str, ...], np.ndarray, float, int]:
    """Read the markers of a C3D file (any C3D, not only ours).

    Returns ``(labels, points, rate, first_frame)``: labels (M,) str, points (N, M, 3) float64
    in the file's units (mm for ours), the point rate in Hz and the 1-based first frame number.
    A missing file or a folder raises :class:`~deepfuse.errors.MissingInputError` (a
    :class:`FileNotFoundError`); junk, a cut or corrupted header or
    parameter section, or fewer frames than the header declares (a truncated file) raise
    :class:`FormatError` naming the file.
    """
    import c3d

    path = existing_file(path, "C3D file")
    with open(path, "rb") as fh:
        try:
            with warnings.catch_warnings(), np.errstate(all="ignore"):
                warnings.filterwarnings("ignore", message="No analog data")
                warnings.filterwarnings("ignore", message="reached end of file")  # checked below
                reader = c3d.Reader(fh)
                labels = tuple(str(s).strip() for s in reader.point_labels)
                pts = [p[:, :3].astype(np.float64) for _, p, _ in reader.read_frames()]
                rate, first = float(reader.point_rate), int(reader.first_frame)
                declared = int(reader.last_frame) - first + 1
        except Exception as exc:  # the c3d package fails on corrupted files in any way (Attribute-, Type-, OSError...)
            raise FormatError(f"not a readable C3D file ({type(exc).__name__}: {exc})", path) from exc
    if len(pts) < declared:
        raise FormatError(
            f"truncated C3D file: it holds {len(pts)} complete frames, fewer than the {declared} its header declares",
            path,
        )
    points = np.stack(pts) if pts else np.zeros((0, len(labels), 3))
    return labels, points, rate, first
