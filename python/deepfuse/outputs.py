"""Per-sequence pose outputs: ``.npz``, ``.csv`` and C3D, each written atomically.

A :class:`PoseTrack` holds what a prediction run produces for one sequence: joints per frame in
world millimetres (+z up), the joint names, the frame indices, the grid centre per frame and a
per-joint confidence in [0, 1] (:mod:`deepfuse.confidence`). :func:`write_outputs` writes

* ``<name>.npz``: arrays ``names`` (J,) str, ``frames`` (N,) int64, ``joints`` (N, J, 3) float64 mm,
  ``centers`` (N, 3) float64 mm, ``confidence`` (N, J) float64;
* ``<name>.csv``: one row per frame, columns ``frame``, then for each joint ``<joint>_x``,
  ``<joint>_y``, ``<joint>_z`` (mm, 6 decimals) and ``<joint>_conf``;
* ``<name>.c3d``: the joints as C3D markers (labels = joint names, ``POINT:UNITS`` ``mm``,
  ``POINT:RATE`` the frame rate, 32-bit float storage so a coordinate ``x`` is kept to within
  ``|x| * 6e-8`` mm, i.e. better than 1e-3 mm anywhere in a 16 m studio). The C3D file's frame
  numbers count from ``frames[0] + 1`` (C3D frames are 1-based); its frames are the rows of the
  track in order.

The readers :func:`read_npz`, :func:`read_csv` and :func:`read_c3d` invert the writers.
C3D files are written and read with the ``c3d`` package.

Errors: a writer given a folder as its file (or a path below a file) raises
:class:`~deepfuse.errors.ArgumentError` before it writes anything. A reader raises the builtin
:class:`FileNotFoundError` (naming the path) for a missing file, and
:class:`~deepfuse.errors.FormatError` naming the file for one that is malformed or truncated.
"""

from __future__ import annotations

import csv
import io
import os
import struct
import warnings
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ._atomic import atomic_path, atomic_write_text
from ._validate import as_float_array, check_finite
from .errors import ArgumentError, FormatError, ShapeError

__all__ = ["PoseTrack", "write_outputs", "write_npz", "write_csv", "write_c3d", "read_npz", "read_csv", "read_c3d"]

FORMATS: tuple[str, ...] = ("npz", "csv", "c3d")
_BAD_NAME_CHARS = set(',"\n\r\t ')


def _check_names(names: Any, num_joints: int) -> tuple[str, ...]:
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


def _check_file_path(path: str | os.PathLike, what: str = "path") -> Path:
    """``Path(path)`` if a file can be written there; else :class:`ArgumentError`
    ``"<what>: X is a folder, not a file"`` (or ``"X is a file, not a folder"`` for a parent).
    Checked before any work, so the error never names a temporary file."""
    p = Path(path)
    if p.is_dir():
        raise ArgumentError(f"{what}: {p} is a folder, not a file")
    for q in p.parents:
        if q.exists() and not q.is_dir():
            raise ArgumentError(f"{what}: {q} is a file, not a folder")
    return p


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
        f = np.asarray(self.frames)
        if f.shape != (n,):
            raise ShapeError(f"frames: expected shape ({n},) like joints, got {f.shape}")
        if f.size and (not np.issubdtype(f.dtype, np.integer) and not np.all(np.mod(f, 1) == 0)):
            raise ArgumentError("frames: expected integer frame indices")
        f = f.astype(np.int64)
        if f.size and (f.min() < 0 or np.any(np.diff(f) <= 0)):
            raise ArgumentError("frames: expected non-negative, strictly increasing frame indices")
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
        return int(self.joints.shape[0])


# --------------------------------------------------------------------------------------------------
# Writers
# --------------------------------------------------------------------------------------------------


def write_npz(path: str | os.PathLike, track: PoseTrack) -> Path:
    """Write ``track`` to an ``.npz`` (arrays ``names``, ``frames``, ``joints``, ``centers``,
    ``confidence`` and, when the track has it, ``expected_error_mm``), atomically. Returns the path.
    A ``path`` that is a folder raises :class:`ArgumentError`."""
    _check_file_path(path)
    extra = {} if track.expected_error is None else {"expected_error_mm": track.expected_error}
    with atomic_path(path) as tmp:
        with open(tmp, "xb") as fh:
            np.savez(fh, names=np.array(track.names), frames=track.frames, joints=track.joints,
                     centers=track.centers, confidence=track.confidence, **extra)  # fmt: skip
    return Path(path)


def write_csv(path: str | os.PathLike, track: PoseTrack) -> Path:
    """Write ``track`` as CSV: ``frame``, then ``<joint>_x,_y,_z`` (mm, 6 decimals),
    ``<joint>_conf`` (6 decimals) and, when the track has expected errors, ``<joint>_err_mm``
    (6 decimals) per joint; one row per frame. Returns the path. A ``path`` that is a folder
    raises :class:`ArgumentError`."""
    _check_file_path(path)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    cols = ("x", "y", "z", "conf") if track.expected_error is None else ("x", "y", "z", "conf", "err_mm")
    w.writerow(["frame"] + [f"{n}_{s}" for n in track.names for s in cols])
    nj = len(track.names)
    exp = track.expected_error if track.expected_error is not None else np.zeros((track.num_frames, nj, 0))
    for f, pose, conf, x in zip(track.frames, track.joints, track.confidence, exp):
        vals = np.concatenate([pose, conf[:, None], np.asarray(x).reshape(nj, -1)], axis=1).reshape(-1)
        w.writerow([str(int(f))] + [f"{v:.6f}" for v in vals])
    return atomic_write_text(path, buf.getvalue())


def write_c3d(path: str | os.PathLike, track: PoseTrack, frame_rate: float) -> Path:
    """Write the joints of ``track`` as C3D markers (mm, float storage, ``frame_rate`` Hz).

    Marker residuals are 0 (valid) and camera masks empty. Returns the path. A ``path`` that
    is a folder raises :class:`ArgumentError`.
    """
    import c3d

    _check_file_path(path)
    rate = float(frame_rate)
    if not (np.isfinite(rate) and rate > 0):
        raise ArgumentError(f"frame_rate: expected a positive number of Hz, got {frame_rate!r}")
    if track.num_frames == 0:
        raise ArgumentError("track: a C3D file needs at least one frame")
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
    with atomic_path(path) as tmp:
        with open(tmp, "xb") as fh, warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="No analog data")
            writer.write(fh)
    return Path(path)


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
    An ``out_dir`` that is a file, or a ``<name>.<fmt>`` that is a folder, raises
    :class:`ArgumentError` before any file is written.
    """
    bad = [f for f in formats if f not in FORMATS]
    if bad or not formats:
        raise ArgumentError(f"formats: expected a non-empty subset of {FORMATS}, got {list(formats)}")
    stem = str(name)
    if not stem or "/" in stem or "\\" in stem or stem in (".", ".."):
        raise ArgumentError(f"name: expected a file stem without path separators, got {name!r}")
    out = Path(out_dir)
    for fmt in formats:
        _check_file_path(out / f"{stem}.{fmt}")
    paths: dict[str, Path] = {}
    for fmt in formats:
        p = out / f"{stem}.{fmt}"
        if fmt == "npz":
            paths[fmt] = write_npz(p, track)
        elif fmt == "csv":
            paths[fmt] = write_csv(p, track)
        else:
            paths[fmt] = write_c3d(p, track, frame_rate)
    return paths


# --------------------------------------------------------------------------------------------------
# Readers
# --------------------------------------------------------------------------------------------------


def read_npz(path: str | os.PathLike) -> PoseTrack:
    """Read a file written by :func:`write_npz` back into a :class:`PoseTrack`.

    A missing file raises :class:`FileNotFoundError` (other errors opening it their
    :class:`OSError`); a file that is not such an ``.npz`` (junk, truncated, an array
    missing) raises :class:`FormatError` naming the file.
    """
    with open(path, "rb") as fh:
        try:
            with np.load(fh, allow_pickle=False) as z:
                data = {k: z[k] for k in ("names", "frames", "joints", "centers", "confidence")}
                extra = z["expected_error_mm"] if "expected_error_mm" in z.files else None
        except KeyError as exc:
            raise FormatError(f"missing array {exc}", path) from exc
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
            raise FormatError(f"not a readable .npz ({exc})", path) from exc
    return PoseTrack(data["joints"], tuple(data["names"].tolist()), data["frames"], data["centers"],
                     data["confidence"], extra)  # fmt: skip


def read_csv(path: str | os.PathLike, centers: Any = None) -> PoseTrack:
    """Read a file written by :func:`write_csv`. The CSV holds no grid centres: they are
    ``centers`` if given, else zeros. Values are as written (6 decimals).

    A missing file raises :class:`FileNotFoundError`; a malformed one :class:`FormatError`
    naming the file (and the line, for a bad header)."""
    with open(path, encoding="utf-8", newline="") as fh:
        rows = list(csv.reader(fh))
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
    try:
        table = np.array([[float(v) for v in r] for r in rows[1:]], dtype=np.float64).reshape(-1, len(rows[0]))
    except ValueError as exc:
        raise FormatError(f"bad row ({exc})", path) from exc
    vals = table[:, 1:].reshape(len(table), len(names), w)
    c = np.zeros((len(table), 3)) if centers is None else centers
    extra = vals[..., 4] if w == 5 else None
    return PoseTrack(vals[..., :3], tuple(names), table[:, 0].astype(np.int64), c, vals[..., 3], extra)


def read_c3d(path: str | os.PathLike) -> tuple[tuple[str, ...], np.ndarray, float, int]:
    """Read the markers of a C3D file (any C3D, not only ours).

    Returns ``(labels, points, rate, first_frame)``: labels (M,) str, points (N, M, 3) float64
    in the file's units (mm for ours), the point rate in Hz and the 1-based first frame number.
    A missing file raises :class:`FileNotFoundError`; junk, a cut header or fewer frames than
    the header declares (a truncated file) raise :class:`FormatError` naming the file.
    """
    import c3d

    with open(path, "rb") as fh:
        try:
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message="No analog data")
                warnings.filterwarnings("ignore", message="reached end of file")  # checked below
                reader = c3d.Reader(fh)
                labels = tuple(str(s).strip() for s in reader.point_labels)
                pts = [p[:, :3].astype(np.float64) for _, p, _ in reader.read_frames()]
                rate, first = float(reader.point_rate), int(reader.first_frame)
                declared = int(reader.last_frame) - first + 1
        except (ValueError, EOFError, AssertionError, IndexError, KeyError, struct.error) as exc:
            raise FormatError(f"not a readable C3D file ({exc})", path) from exc
    if len(pts) < declared:
        raise FormatError(
            f"truncated C3D file: it holds {len(pts)} complete frames, fewer than the {declared} its header declares",
            path,
        )
    points = np.stack(pts) if pts else np.zeros((0, len(labels), 3))
    return labels, points, rate, first
