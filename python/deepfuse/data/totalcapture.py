"""Reader for TotalCapture-format datasets (the real dataset and deepfuse's synthetic one).

Layout and formats (docs/data.md; folder and file names matched case-insensitively)::

    ROOT/calibration.cal
    ROOT/imu/s{N}/s{N}_{seq}_Xsens.sensors            (or ..._Xsens_AuxFields.sensors)
    ROOT/gyro_mag/s{N}/{Seq}_Xsens_AuxFields.sensors  (the official archive's AuxFields files)
    ROOT/imu/s{N}/s{N}_{seq}_calib_imu_ref.txt
    ROOT/imu/s{N}/s{N}_{seq}_calib_imu_bone.txt
    ROOT/vicon/S{N}/{seq}/gt_skel_gbl_pos.txt
    ROOT/vicon/S{N}/{seq}/gt_skel_gbl_ori.txt
    ROOT/mattes/S{N}/{seq}/TC_S{N}_{seq}_cam{K}.mp4   (or a folder TC_S{N}_{seq}_cam{K}/ of images)

Everything is converted once, at load time, into deepfuse's canonical frame: millimetres, +z up,
w-first quaternions. The Vicon world is +y up; a Vicon point ``p`` maps to ``M @ p`` with
``M: (x, y, z) -> (x, -z, y)`` (a +90 degree rotation about x), Vicon positions are in inches
(x 25.4) and camera translations in metres (x 1000). So

* joints: ``p_canon = 25.4 * M @ p_vicon``;
* cameras: ``R_canon = R @ M.T``, ``t_mm = 1000 * t``;
* orientations (joint-local or bone-local to world): ``q_canon = q_M ⊗ q_vicon``;
* bone orientations from the IMUs: ``q_M ⊗ q_ref ⊗ q_imu ⊗ conj(q_bone_calib)``.

Streams (IMU, Vicon positions, Vicon orientations, one matte source per camera) are all 60 Hz
and aligned at their first frame; a sequence is truncated to its shortest stream and every
mismatch is reported in :attr:`TCSequence.mismatches` (and logged as a warning).

A frame comes back as a :class:`deepfuse.sample.Sample` (``dataset="totalcapture"``, subject an
int, ``seen`` for S1-S3 = :data:`deepfuse.skeleton.SEEN_SUBJECTS`, ``partial`` when a joint leaves
a camera's image). A camera whose mattes are missing raises on read by default; with
``missing_camera="mask"`` its channel is a blank matte with ``camera_mask`` False.

Malformed files raise :class:`deepfuse.errors.FormatError` naming the file and the 1-based line.
"""

from __future__ import annotations

import itertools
import logging
import math
import os
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import quat, skeleton
from .._validate import QUAT_NON_UNIT, QUAT_OK, as_index, as_path, quat_fault_text, quat_faults
from ..errors import ArgumentError, FormatError, FrameIndexError, QuaternionError
from ..geometry import Camera
from ..imu import bone_orientation
from ..sample import Sample, partial_flags, subject_id
from ..skeleton import SEEN_SUBJECTS, UNSEEN_SUBJECTS, action_of, natural_key
from .mattes import MatteSource, find_matte_source, open_mattes

__all__ = [
    "TotalCapture",
    "TCSequence",
    "IMUData",
    "collate_frames",
    "QuaternionFormatError",
    "VICON_TO_CANON",
    "Q_VICON_TO_CANON",
    "INCH_MM",
    "NUM_CAMERAS",
    "JOINTS_21",
    "JOINTS_16",
    "TRAIN_SUBJECTS",
    "TEST_SUBJECTS",
    "SEEN_SUBJECTS",
    "UNSEEN_SUBJECTS",
    "TRAIN_SEQUENCES",
    "TEST_SEQUENCES",
    "SPLITS",
    "split_sequences",
    "VAL_PERCENT",
    "VAL_GAP_FRAMES",
    "FRAME_SPLITS",
    "TEST_SPLITS",
    "holdout_bounds",
    "split_frame_mask",
    "joint_subset",
    "vicon_to_canonical_points",
    "vicon_to_canonical_quats",
    "read_calibration",
    "read_sensors",
    "read_imu_calibration",
    "read_gt_positions",
    "read_gt_orientations",
    "find_ci",
    "camera_for_image_size",
    "bone_orientations_canonical",
]

log = logging.getLogger(__name__)

# --- frame conversion ----------------------------------------------------------------------
#: Vicon (+y up) -> canonical (+z up): (x, y, z) -> (x, -z, y). A rotation (+90 deg about x).
VICON_TO_CANON = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
VICON_TO_CANON.setflags(write=False)
#: The same rotation as a w-first quaternion.
Q_VICON_TO_CANON = np.array([math.sqrt(0.5), math.sqrt(0.5), 0.0, 0.0])
Q_VICON_TO_CANON.setflags(write=False)
#: Millimetres per inch (the unit of TotalCapture's Vicon files).
INCH_MM = 25.4
METRE_MM = 1000.0
#: Cameras of a TotalCapture studio.
NUM_CAMERAS = 8

# --- joint sets and the standard split -----------------------------------------------------
#: All 21 joints, in file order (indices into :data:`deepfuse.skeleton.TC_JOINTS`).
JOINTS_21: tuple[int, ...] = tuple(range(len(skeleton.TC_JOINTS)))
#: The 16-joint evaluation subset (:data:`deepfuse.skeleton.TC_EVAL16`).
JOINTS_16: tuple[int, ...] = tuple(skeleton.TC_EVAL16)
#: Training subjects: the ones "seen" in reports (:data:`deepfuse.skeleton.SEEN_SUBJECTS`, also
#: importable from here as ``SEEN_SUBJECTS`` / ``UNSEEN_SUBJECTS``).
TRAIN_SUBJECTS: tuple[int, ...] = SEEN_SUBJECTS
#: Subjects of the test split: the seen ones and the unseen S4, S5.
TEST_SUBJECTS: tuple[int, ...] = SEEN_SUBJECTS + UNSEEN_SUBJECTS
#: Sequences of the training split (of the seen subjects).
TRAIN_SEQUENCES: tuple[str, ...] = (
    "rom1", "rom2", "rom3", "walking1", "walking3", "freestyle1", "freestyle2", "acting1", "acting2",
)  # fmt: skip
#: Sequences of the test split (of every subject).
TEST_SEQUENCES: tuple[str, ...] = ("walking2", "freestyle3", "acting3")
#: split name -> (subjects, sequences)
SPLITS: dict[str, tuple[tuple[int, ...], tuple[str, ...]]] = {
    "train": (TRAIN_SUBJECTS, TRAIN_SEQUENCES),
    "test": (TEST_SUBJECTS, TEST_SEQUENCES),
    "test_seen": (SEEN_SUBJECTS, TEST_SEQUENCES),
    "test_unseen": (UNSEEN_SUBJECTS, TEST_SEQUENCES),
}


def split_sequences(split: str, available: Sequence[tuple[int, str]] | None = None) -> list[tuple[int, str]]:
    """The (subject, sequence) pairs of a standard split.

    split : ``"train"`` (S1-S3 x rom1-3, walking1/3, freestyle1-2, acting1-2), ``"test"``
        (S1-S5 x walking2, freestyle3, acting3), ``"test_seen"`` (S1-S3) or ``"test_unseen"`` (S4-S5).
    available : if given (e.g. ``TotalCapture.sequences()``), only pairs present in it are listed.
    """
    if split not in SPLITS:
        raise ArgumentError(f"split: unknown split {split!r}; expected one of {sorted(SPLITS)}")
    subjects, seqs = SPLITS[split]
    pairs = [(s, q) for s in subjects for q in seqs]
    if available is not None:
        have = {(int(s), str(q).lower()) for s, q in available}
        pairs = [p for p in pairs if p in have]
    return pairs


# --- held-out validation: frame-level splits of the training pipeline (docs/model.md) ---------
#: Percentage of every training sequence held out for validation: its last ``ceil(n * 10 / 100)``
#: frames (the end of a take, so the validation frames are one contiguous stretch per sequence).
VAL_PERCENT: int = 10
#: Frames between the training part and the held-out part that belong to neither (at most the
#: held-out length): 60 frames = 1 s at TotalCapture's 60 Hz, so no validation frame is a
#: near-copy of a training frame.
VAL_GAP_FRAMES: int = 60
#: Frame-level split name -> (sequence-level split of :data:`SPLITS`, part of each sequence):
#: ``"fit"`` (before the gap), ``"holdout"`` (the last :data:`VAL_PERCENT` %) or ``"all"``.
#: ``train`` is what training uses; ``train_all`` (every frame of the training sequences) is
#: for a final fit without validation.
FRAME_SPLITS: dict[str, tuple[str, str]] = {
    "train": ("train", "fit"),
    "val": ("train", "holdout"),
    "train_all": ("train", "all"),
    "test": ("test", "all"),
    "test_seen": ("test_seen", "all"),
    "test_unseen": ("test_unseen", "all"),
}
#: Split names (frame-level, sequence-level or of shard folders) that hold test-split frames:
#: validating on them selects a model on the test set.
TEST_SPLITS: frozenset[str] = frozenset({"test", "test_seen", "test_unseen", "all", "seen", "unseen"})


def holdout_bounds(num_frames: int) -> tuple[int, int]:
    """``(fit_stop, val_start)`` of a training sequence of ``num_frames`` frames: frames
    ``[0, fit_stop)`` are trained on, ``[val_start, num_frames)`` validate, the gap between
    (``min(VAL_GAP_FRAMES, held-out length)`` frames) belongs to neither.

    The held-out length is ``ceil(num_frames * VAL_PERCENT / 100)`` (integer arithmetic).
    """
    n = int(num_frames)
    if n < 0:
        raise ArgumentError(f"num_frames: expected an integer >= 0, got {num_frames!r}")
    n_val = (n * VAL_PERCENT + 99) // 100
    val_start = n - n_val
    return max(0, val_start - min(VAL_GAP_FRAMES, n_val)), val_start


def split_frame_mask(split: str, frames: Any, num_frames: int) -> np.ndarray:
    """(N,) bool: which of ``frames`` (0-based frame numbers of one sequence of ``num_frames``
    frames that belongs to the split's sequences) a frame-level split of :data:`FRAME_SPLITS` keeps."""
    if split not in FRAME_SPLITS:
        raise ArgumentError(f"split: unknown frame-level split {split!r}; expected one of {sorted(FRAME_SPLITS)}")
    f = np.asarray(frames, dtype=np.int64).reshape(-1)
    part = FRAME_SPLITS[split][1]
    if part == "all":
        return np.ones(f.shape, dtype=bool)
    fit_stop, val_start = holdout_bounds(num_frames)
    return f < fit_stop if part == "fit" else f >= val_start


def joint_subset(name: str | int) -> tuple[int, ...]:
    """Joint indices of a named TotalCapture subset: ``21`` (all) or ``16`` (the evaluation set)."""
    key = str(name).strip().lower()
    if key in ("21", "all", "tc21"):
        return JOINTS_21
    if key in ("16", "eval16", "tc16"):
        return JOINTS_16
    raise ArgumentError(f"joint subset: expected 21 or 16, got {name!r}")


def _canonical_sign(q: np.ndarray) -> np.ndarray:
    """Flip quaternions to w >= 0 (same rotation) so outputs are deterministic."""
    return np.where(q[..., :1] < 0, -q, q)


class QuaternionFormatError(FormatError, QuaternionError):
    """A quaternion in a dataset file is non-finite, zero or not unit norm (its norm off 1 by more
    than :data:`~deepfuse._validate.UNIT_QUAT_TOLERANCE`, 1e-3); names the file and line."""


def _check_quats(q: np.ndarray, path: Path, lines: np.ndarray, what: str) -> np.ndarray:
    """Reject non-finite, zero and non-unit quaternions (naming the line) and normalise the rest.

    q : (..., 4); lines : integer array of q.shape[:-1] with the 1-based source line of each.
    A norm within :data:`~deepfuse._validate.UNIT_QUAT_TOLERANCE` (1e-3) of 1 is unit: files
    print 4 to 8 decimals (norms within ~1e-4). Further off, the values are not a rotation (a
    mis-parsed or corrupted line) and :class:`QuaternionFormatError` names the line and the norm:
    ``calibration quaternion: quaternion [7.5, 0.0, 0.0, 0.0] has norm 7.5, expected a unit
    quaternion: norm 1 to within 0.001``; zero and non-finite ones are ``zero-norm quaternion
    [...]`` / ``non-finite quaternion [...]``.
    """
    fault, norm = quat_faults(q)
    bad = fault != QUAT_OK
    if np.any(bad):
        idx = tuple(np.argwhere(bad)[0])
        text = quat_fault_text(q[idx], int(fault[idx]), float(norm[idx]), zero="zero-norm")
        raise QuaternionFormatError(f"{what}: {text}", path, int(lines[idx]))
    return q / norm[..., None]


# --- path helpers ---------------------------------------------------------------------------
def find_ci(parent: str | os.PathLike | None, *names: str, kind: str = "any") -> Path | None:
    """Child of ``parent`` whose name equals one of ``names`` ignoring case (first name wins).

    kind : ``"file"``, ``"dir"`` or ``"any"``. Returns None if there is none. An entry of that
    name that cannot be looked at (a symlink loop, no permission) raises FormatError naming it
    (a name that is tried later does not hide it).
    """
    if parent is None:
        return None
    parent = Path(parent)
    if not parent.is_dir():
        return None
    entries: dict[str, list[Path]] = {}
    unreadable: dict[str, tuple[Path, OSError]] = {}  # a symlink loop, a permission denied, ...
    try:
        scan = list(os.scandir(parent))
    except OSError as exc:
        raise FormatError(f"cannot list the folder ({exc.strerror or exc})", parent) from exc
    for e in scan:
        try:
            if kind == "file" and not e.is_file():
                continue
            if kind == "dir" and not e.is_dir():
                continue
        except OSError as exc:  # is_file() / is_dir() follow links: ELOOP for a loop
            unreadable.setdefault(e.name.lower(), (Path(e.path), exc))
            continue
        entries.setdefault(e.name.lower(), []).append(Path(e.path))
    for n in names:
        hits = entries.get(n.lower())
        if hits:
            return sorted(hits)[0]
        if n.lower() in unreadable:  # the entry asked for is there, but cannot be read
            p, err = unreadable[n.lower()]
            raise FormatError(f"cannot read ({err.strerror or err})", p) from err
    return None


def _read_lines(path: Path) -> list[str]:
    try:
        with open(path, encoding="utf-8", errors="replace", newline=None) as f:
            return f.read().splitlines()
    except FileNotFoundError as exc:
        raise FormatError("file not found", path) from exc
    except OSError as exc:
        raise FormatError(f"cannot read file ({exc})", path) from exc


def _floats(tokens: Sequence[str], path: Path, line: int, what: str) -> list[float]:
    try:
        return [float(t) for t in tokens]
    except ValueError:
        bad = next(t for t in tokens if not _is_float(t))
        raise FormatError(f"{what}: non-numeric field {bad!r}", path, line) from None


def _is_float(t: str) -> bool:
    try:
        float(t)
        return True
    except ValueError:
        return False


def _int(token: str, path: Path, line: int, what: str) -> int:
    try:
        v = float(token)
    except ValueError:
        raise FormatError(f"{what}: expected an integer, got {token!r}", path, line) from None
    if not v.is_integer():
        raise FormatError(f"{what}: expected an integer, got {token!r}", path, line)
    return int(v)


# --- conversion -----------------------------------------------------------------------------
def vicon_to_canonical_points(p: Any, scale: float = INCH_MM) -> np.ndarray:
    """(..., 3) Vicon-world points (default inches) -> canonical z-up mm: ``scale * M @ p``."""
    p = np.asarray(p, dtype=np.float64)
    return scale * (p @ VICON_TO_CANON.T)


def vicon_to_canonical_quats(q: Any) -> np.ndarray:
    """(..., 4) w-first orientations into the Vicon world -> into the canonical world (``q_M ⊗ q``)."""
    return _canonical_sign(quat.multiply(Q_VICON_TO_CANON, q))


# --- calibration.cal ------------------------------------------------------------------------
_MAX_IMAGE_SIDE = 1 << 20
"""Largest image width or height (pixels) a calibration may give: the Rust core's limit."""


def read_calibration(path: str | os.PathLike, *, distortion: str = "apply") -> list[Camera]:
    """Parse ``calibration.cal`` into canonical cameras (z-up world, mm).

    Format: line 1 ``<num_cameras> <distortion_order>``; per camera the lines
    ``min_row max_row min_col max_col``, ``fx fy cx cy`` (pixels), the ``distortion_order``
    radial coefficients (a line that may be absent when the order is 0), three lines of ``R``
    (row-major) and one line of ``t`` in metres, with ``x_cam = R p + t`` (``p`` Vicon world, m).

    distortion : ``"apply"`` (radial coefficients become an ``opencv`` model ``k1, k2`` then
        ``k3``; non-zero coefficients after the third raise :class:`~deepfuse.errors.FormatError`)
        or ``"ignore"`` (pinhole cameras; TotalCapture's single coefficient is negligible).
    Returns a list of :class:`~deepfuse.Camera` named ``cam1 .. camK`` with ``image_size =
    (max_col - min_col + 1, max_row - min_row + 1)``.
    """
    path = Path(path)
    if distortion not in ("apply", "ignore"):
        raise ArgumentError(f"distortion: expected 'apply' or 'ignore', got {distortion!r}")
    rows = _CalRows(path)
    ln0, tok0 = rows.rows[0]
    if len(tok0) < 1 or len(tok0) > 2:
        raise FormatError(f"header: expected '<num_cameras> <distortion_order>', got {' '.join(tok0)!r}", path, ln0)
    ncam = _int(tok0[0], path, ln0, "header num_cameras")
    order = _int(tok0[1], path, ln0, "header distortion_order") if len(tok0) > 1 else 0
    if ncam <= 0 or order < 0:
        raise FormatError(f"header: bad camera count {ncam} or distortion order {order}", path, ln0)
    rows.pos = 1
    cams = [_read_cal_camera(rows, c, order, distortion) for c in range(1, ncam + 1)]
    if rows.pos < len(rows.rows):
        left = len(rows.rows) - rows.pos
        start, line = rows.pos, rows.next_line
        try:  # trailing lines that parse as a camera block: the header under-counts the cameras
            _read_cal_camera(rows, ncam + 1, order, distortion)
        except FormatError:
            rows.pos = start
        else:
            more = 1
            while rows.pos < len(rows.rows):
                try:
                    _read_cal_camera(rows, ncam + more + 1, order, distortion)
                except FormatError:
                    break
                more += 1
            raise FormatError(
                f"the header (line {ln0}) says {ncam} cameras, but line {line} starts camera block "
                f"{ncam + 1} ({ncam + more} cameras in the file): fix the camera count in the header",
                path,
                line,
            )
        log.warning("%s:%d: %d trailing lines after %d cameras ignored", path, rows.next_line, left, ncam)
    return cams


class _CalRows:
    """The non-empty lines of a calibration file as (1-based line, tokens), read in order."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.rows = [(i + 1, ln.split()) for i, ln in enumerate(_read_lines(path)) if ln.strip()]
        if not self.rows:
            raise FormatError("empty calibration file", path, 1)
        self.pos = 0

    @property
    def next_line(self) -> int | None:
        """Line number of the next row (None at the end)."""
        return self.rows[self.pos][0] if self.pos < len(self.rows) else None

    def take(self, n_expected: int, what: str, cam: int) -> list[float]:
        """The next row as ``n_expected`` numbers (FormatError naming the line otherwise)."""
        if self.pos >= len(self.rows):
            raise FormatError(
                f"camera {cam}: file ends before its {what} (truncated?)", self.path, self.rows[-1][0] + 1
            )
        ln, tok = self.rows[self.pos]
        if len(tok) != n_expected:
            raise FormatError(f"camera {cam} {what}: expected {n_expected} values, got {len(tok)}", self.path, ln)
        self.pos += 1
        return _floats(tok, self.path, ln, f"camera {cam} {what}")


def _read_cal_camera(rows: _CalRows, c: int, order: int, distortion: str) -> Camera:
    """Camera ``c`` (1-based) of a calibration file, from the rows at ``rows.pos`` on."""
    path = rows.path
    b_line = rows.next_line
    bounds = rows.take(4, "image bounds 'min_row max_row min_col max_col'", c)
    fx, fy, cx, cy = rows.take(4, "intrinsics 'fx fy cx cy'", c)
    d_line = rows.next_line
    if order > 0:
        dist = rows.take(order, f"distortion ({order} coefficients)", c)
    else:
        dist = []
        if rows.pos < len(rows.rows) and len(rows.rows[rows.pos][1]) != 3:  # an explicit (empty-order) line
            ln, tok = rows.rows[rows.pos]
            dist = _floats(tok, path, ln, f"camera {c} distortion")
            rows.pos += 1
    r_line = rows.next_line
    R = np.array([rows.take(3, f"rotation row {k + 1}", c) for k in range(3)])
    t_line = rows.next_line
    t = np.array(rows.take(3, "translation (metres)", c))
    min_row, max_row, min_col, max_col = bounds
    wf, hf = max_col - min_col + 1, max_row - min_row + 1
    if not (math.isfinite(wf) and math.isfinite(hf)):
        raise FormatError(f"camera {c}: non-finite image bounds {bounds}", path, b_line)
    w, h = round(wf), round(hf)
    if w <= 0 or h <= 0:
        raise FormatError(f"camera {c}: empty image bounds {bounds}", path, b_line)
    if w > _MAX_IMAGE_SIDE or h > _MAX_IMAGE_SIDE:
        raise FormatError(
            f"camera {c}: image bounds {bounds} give a {wf:.7g} x {hf:.7g} pixel image; "
            f"at most {_MAX_IMAGE_SIDE} pixels a side",
            path,
            b_line,
        )
    if not np.all(np.isfinite(R)) or not np.all(np.isfinite(t)):
        raise FormatError(f"camera {c}: non-finite R or t", path, r_line)
    if not np.all(np.abs(t) <= np.finfo(np.float64).max / METRE_MM):  # finite in metres, infinite in mm
        raise FormatError(f"camera {c}: translation {t.tolist()} m overflows to infinity in mm", path, t_line)
    # re-orthonormalise R to double precision (files carry ~6 digits)
    u, _, vt = np.linalg.svd(R)
    Rn = u @ vt
    if np.abs(Rn - R).max() > 1e-3 or np.linalg.det(Rn) < 0:
        raise FormatError(f"camera {c}: R is not a rotation matrix ({R.tolist()})", path, r_line)
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    d = [float(v) for v in dist]
    coeffs: tuple[float, ...] = ()
    model = "none"
    if distortion == "apply":
        if any(v != 0 for v in d[3:]):  # OpenCV has 3 radial terms: a 4th would be lost
            raise FormatError(
                f"camera {c}: {len(d)} radial distortion coefficients {d}; at most 3 (k1, k2, k3) are "
                "supported, the ones after the third must be 0",
                path,
                d_line,
            )
        if any(v != 0 for v in d):
            # opencv order (k1, k2, p1, p2, k3): radial terms only
            k = d + [0.0] * (3 - len(d)) if len(d) < 3 else d[:3]
            coeffs, model = (k[0], k[1], 0.0, 0.0, k[2]), "opencv"
    try:
        return Camera(K, Rn @ VICON_TO_CANON.T, METRE_MM * t, coeffs, model, (w, h), name=f"cam{c}")
    except ValueError as exc:
        raise FormatError(f"camera {c}: {exc}", path, b_line) from exc


# --- IMU files ------------------------------------------------------------------------------
@dataclass
class IMUData:
    """Raw IMU streams of one sequence, sensors in :data:`deepfuse.skeleton.IMU_NAMES` order.

    q_imu : (N, 13, 4) float64 w-first, sensor -> Xsens world (z-up)
    acc : (N, 13, 3) float64 m/s^2 in the sensor frame, including gravity
    gyro : (N, 13, 3) rad/s sensor frame, or None (only in ``*_AuxFields.sensors``)
    mag : (N, 13, 3) magnetometer (sensor frame, file units), or None
    q_ref : (13, 4) w-first, Xsens world -> Vicon world (from ``calib_imu_ref.txt``), or None
    q_bone_calib : (13, 4) w-first sensor-to-bone offset (``calib_imu_bone.txt``), or None
    """

    q_imu: np.ndarray
    acc: np.ndarray
    gyro: np.ndarray | None = None
    mag: np.ndarray | None = None
    q_ref: np.ndarray | None = None
    q_bone_calib: np.ndarray | None = None
    names: tuple[str, ...] = skeleton.IMU_NAMES

    @property
    def num_frames(self) -> int:
        """N: frames of the streams (rows of ``q_imu``)."""
        return int(self.q_imu.shape[0])

    def truncated(self, n: int) -> IMUData:
        """A new IMUData with the per-frame streams (``q_imu``, ``acc``, ``gyro``, ``mag``) cut to
        their first ``n`` frames (slice views, not copies); ``q_ref``, ``q_bone_calib`` and
        ``names`` are shared."""
        return IMUData(
            self.q_imu[:n],
            self.acc[:n],
            None if self.gyro is None else self.gyro[:n],
            None if self.mag is None else self.mag[:n],
            self.q_ref,
            self.q_bone_calib,
            self.names,
        )


_IMU_LOOKUP = {n.lower(): i for i, n in enumerate(skeleton.IMU_NAMES)}


def _sensor_index(name: str, path: Path, line: int) -> int:
    i = _IMU_LOOKUP.get(name.lower())
    if i is None:
        raise FormatError(f"unknown sensor name {name!r}; expected one of {', '.join(skeleton.IMU_NAMES)}", path, line)
    return i


def read_sensors(path: str | os.PathLike) -> IMUData:
    """Parse an Xsens ``.sensors`` file (plain or ``_AuxFields``).

    Header ``<num_sensors> <num_frames>``; per frame a line with the 1-based frame number, then
    one tab-separated line per sensor ``Name qw qx qy qz ax ay az`` (AuxFields: then
    ``gx gy gz mx my mz``). Sensors may come in any order; all 13 of
    :data:`deepfuse.skeleton.IMU_NAMES` must be present in every frame. Returns :class:`IMUData`
    (``q_ref`` / ``q_bone_calib`` None). A file that ends inside a frame, or before the frame
    count of its header, is truncated and raises FormatError.
    """
    path = Path(path)
    raw = _read_lines(path)
    i, n_sens, n_frames = _sensors_header(raw, path)
    n_lines = len(raw)
    cap = min(n_frames, n_lines // (n_sens + 1) + 1)  # a corrupt header cannot blow up memory
    vals = np.full((cap, len(skeleton.IMU_NAMES), 13), np.nan)
    line_of = np.zeros(vals.shape[:2], dtype=np.int64)
    ncol: int | None = None
    f = 0
    while True:
        while i < n_lines and not raw[i].strip():
            i += 1
        if i >= n_lines:
            break
        if f >= n_frames:
            log.warning("%s:%d: data after the %d frames of the header ignored", path, i + 1, n_frames)
            break
        i = _sensors_frame_number(raw, i, f, path)
        i, ncol = _sensors_frame(raw, i, f, n_sens, ncol, vals, line_of, path)
        f += 1
    if f < n_frames:
        raise FormatError(
            f"header declares {n_frames} frames but the file ends after {f} (truncated)", path, n_lines + 1
        )
    ncol = 8 if ncol is None else ncol
    q = _check_quats(vals[..., 0:4], path, line_of, "IMU orientation")
    acc = vals[..., 4:7]
    if not np.all(np.isfinite(acc)):
        idx = tuple(np.argwhere(~np.isfinite(acc))[0][:2])
        raise FormatError("non-finite acceleration", path, int(line_of[idx]))
    gyro = vals[..., 7:10].copy() if ncol == 14 else None
    mag = vals[..., 10:13].copy() if ncol == 14 else None
    return IMUData(q_imu=q, acc=acc.copy(), gyro=gyro, mag=mag)


def _sensors_header(raw: list[str], path: Path) -> tuple[int, int, int]:
    """(index of the line after the header, sensors per frame, frames) of a ``.sensors`` file."""
    i = 0
    while i < len(raw) and not raw[i].strip():
        i += 1
    if i >= len(raw):
        raise FormatError("empty sensors file", path, 1)
    head = raw[i].split()
    if len(head) != 2:
        raise FormatError(f"header: expected '<num_sensors> <num_frames>', got {raw[i].strip()!r}", path, i + 1)
    n_sens = _int(head[0], path, i + 1, "header num_sensors")
    n_frames = _int(head[1], path, i + 1, "header num_frames")
    if n_sens <= 0 or n_frames < 0:
        raise FormatError(f"header: bad counts {n_sens} sensors, {n_frames} frames", path, i + 1)
    return i + 1, n_sens, n_frames


def _sensors_frame_number(raw: list[str], i: int, f: int, path: Path) -> int:
    """Check that line ``i`` is frame ``f``'s (0-based) number line; the index after it."""
    tok = raw[i].split()
    if len(tok) != 1:
        raise FormatError(
            f"expected the frame number line '{f + 1}', got {raw[i].strip()[:60]!r} "
            f"(wrong number of sensor lines in the previous frame?)",
            path,
            i + 1,
        )
    num = _int(tok[0], path, i + 1, "frame number")
    if num != f + 1:
        raise FormatError(f"expected frame number {f + 1}, got {num}", path, i + 1)
    return i + 1


def _sensors_frame(
    raw: list[str],
    i: int,
    f: int,
    n_sens: int,
    ncol: int | None,
    vals: np.ndarray,
    line_of: np.ndarray,
    path: Path,
) -> tuple[int, int]:
    """Parse the ``n_sens`` sensor lines of frame ``f`` from line ``i`` into ``vals[f]`` (and
    their line numbers into ``line_of[f]``). ``ncol``: fields per line fixed by the first line
    of the file (None before it). Returns (index after the frame, ncol)."""
    seen = np.zeros(len(skeleton.IMU_NAMES), dtype=bool)
    for s in range(n_sens):
        if i >= len(raw) or not raw[i].strip():
            raise FormatError(f"frame {f + 1}: file ends after {s} of {n_sens} sensor lines (truncated)", path, i + 1)
        parts = raw[i].strip().split("\t") if "\t" in raw[i] else raw[i].split()
        parts = [p.strip() for p in parts if p.strip()]
        if ncol is None:
            if len(parts) not in (8, 14):
                raise FormatError(
                    f"sensor line: expected 8 fields 'Name qw qx qy qz ax ay az' (or 14 with "
                    f"gyro and magnetometer), got {len(parts)}",
                    path,
                    i + 1,
                )
            ncol = len(parts)
        elif len(parts) != ncol:
            if len(parts) == 1 and parts[0].lstrip("+-").isdigit():  # the next frame's number line
                absent = [skeleton.IMU_NAMES[k] for k in range(len(seen)) if not seen[k]]
                raise FormatError(
                    f"frame {f + 1}: {s} of {n_sens} sensor lines before the next frame number "
                    f"(missing: {', '.join(absent) or 'none'})",
                    path,
                    i + 1,
                )
            raise FormatError(f"sensor line: expected {ncol} fields like the first, got {len(parts)}", path, i + 1)
        k = _sensor_index(parts[0], path, i + 1)
        if seen[k]:
            raise FormatError(f"frame {f + 1}: sensor {parts[0]!r} appears twice", path, i + 1)
        seen[k] = True
        vals[f, k, : ncol - 1] = _floats(parts[1:], path, i + 1, f"sensor {parts[0]}")
        line_of[f, k] = i + 1
        i += 1
    if not seen.all():
        missing = [skeleton.IMU_NAMES[k] for k in np.flatnonzero(~seen)]
        raise FormatError(f"frame {f + 1}: missing sensor(s) {', '.join(missing)}", path, i)
    assert ncol is not None
    return i, ncol


def read_imu_calibration(path: str | os.PathLike) -> np.ndarray:
    """Parse ``calib_imu_ref.txt`` / ``calib_imu_bone.txt``: first line the sensor count, then
    ``Name x y z w`` per sensor (x-y-z-w order in the file). Returns (13, 4) **w-first**, in
    :data:`deepfuse.skeleton.IMU_NAMES` order (normalised; zero / non-finite rejected)."""
    path = Path(path)
    raw = _read_lines(path)
    rows = [(i + 1, ln) for i, ln in enumerate(raw) if ln.strip()]
    if not rows:
        raise FormatError("empty IMU calibration file", path, 1)
    ln0, first = rows[0]
    tok = first.split()
    if len(tok) != 1:
        raise FormatError(f"first line: expected the sensor count, got {first.strip()!r}", path, ln0)
    n = _int(tok[0], path, ln0, "sensor count")
    if n < 0:
        raise FormatError(f"first line: negative sensor count {n}", path, ln0)
    n_imu = len(skeleton.IMU_NAMES)
    out = np.full((n_imu, 4), np.nan)
    lines = np.zeros(n_imu, dtype=np.int64)
    if len(rows) - 1 < n:
        raise FormatError(f"expected {n} sensor lines, file ends after {len(rows) - 1} (truncated)", path, len(raw) + 1)
    for ln, text in rows[1 : n + 1]:
        parts = text.split()
        if len(parts) != 5:
            raise FormatError(f"expected 5 fields 'Name x y z w', got {len(parts)}", path, ln)
        k = _sensor_index(parts[0], path, ln)
        if lines[k]:
            raise FormatError(f"sensor {parts[0]!r} appears twice", path, ln)
        x, y, z, w = _floats(parts[1:], path, ln, f"sensor {parts[0]}")
        out[k] = (w, x, y, z)
        lines[k] = ln
    if not lines.all():
        missing = [skeleton.IMU_NAMES[k] for k in np.flatnonzero(lines == 0)]
        raise FormatError(f"missing sensor(s) {', '.join(missing)}", path, rows[min(n, len(rows) - 1)][0])
    return _check_quats(out, path, lines, "calibration quaternion")


# --- Vicon ground truth ----------------------------------------------------------------------
def _read_gt(path: Path, width: int, what: str) -> tuple[np.ndarray, np.ndarray]:
    """Shared parser of gt_skel_gbl_{pos,ori}.txt: returns values (N, 21, width) in canonical
    joint order (still in the file's units and order of components) and the line numbers (N,)."""
    raw = _read_lines(path)
    i = 0
    while i < len(raw) and not raw[i].strip():
        i += 1
    if i >= len(raw):
        raise FormatError("empty ground-truth file", path, 1)
    names = [n.strip() for n in raw[i].split("\t") if n.strip()]
    if len(names) == 1:  # space-separated header
        names = raw[i].split()
    lookup = {n.lower(): k for k, n in enumerate(skeleton.TC_JOINTS)}
    order = []
    for n in names:
        k = lookup.get(n.lower())
        if k is None:
            raise FormatError(f"header: unknown joint name {n!r}", path, i + 1)
        order.append(k)
    if sorted(order) != list(range(len(skeleton.TC_JOINTS))):
        missing = [skeleton.TC_JOINTS[k] for k in range(len(skeleton.TC_JOINTS)) if k not in order]
        dup = sorted({skeleton.TC_JOINTS[k] for k in order if order.count(k) > 1})
        raise FormatError(
            f"header: expected the {len(skeleton.TC_JOINTS)} TotalCapture joints; "
            f"missing {missing or 'none'}, duplicated {dup or 'none'}",
            path,
            i + 1,
        )
    nj = len(order)
    data: list[list[float]] = []
    line_no: list[int] = []
    for ln in range(i + 1, len(raw)):
        text = raw[ln]
        if not text.strip():
            continue
        fields = [fld for fld in text.split("\t") if fld.strip()]
        if len(fields) == nj and all(len(fld.split()) == width for fld in fields):
            tokens = " ".join(fields).split()
        else:
            tokens = text.split()
            if len(tokens) != nj * width:
                raise FormatError(
                    f"expected {nj} tab-separated '{what}' fields ({nj * width} numbers), "
                    f"got {len(fields)} fields ({len(tokens)} numbers)",
                    path,
                    ln + 1,
                )
        data.append(_floats(tokens, path, ln + 1, what))
        line_no.append(ln + 1)
    arr = np.array(data, dtype=np.float64).reshape(len(data), nj, width)
    out = np.empty_like(arr)
    out[:, order] = arr
    return out, np.array(line_no, dtype=np.int64)


def read_gt_positions(path: str | os.PathLike) -> np.ndarray:
    """Parse ``gt_skel_gbl_pos.txt``. Returns (N, 21, 3) **Vicon-world inches** in
    :data:`deepfuse.skeleton.TC_JOINTS` order (convert with :func:`vicon_to_canonical_points`).
    A position that is not finite, or not finite once converted to mm (``1e308`` inches), raises
    FormatError naming the line, frame and joint."""
    path = Path(path)
    arr, lines = _read_gt(path, 3, "x y z")
    # finite in millimetres too (x 25.4, as the readers convert them): 1e308 inches is no place
    with np.errstate(over="ignore"):
        bad = ~np.isfinite(arr * INCH_MM)
    if np.any(bad):
        f, j = (int(i) for i in np.argwhere(bad)[0][:2])
        what = "non-finite" if not np.all(np.isfinite(arr[f, j])) else "overflowing (infinite in mm)"
        raise FormatError(
            f"frame {f + 1}, joint {skeleton.TC_JOINTS[j]}: {what} joint position {arr[f, j].tolist()} (inches)",
            path,
            int(lines[f]),
        )
    return arr


def read_gt_orientations(path: str | os.PathLike) -> np.ndarray:
    """Parse ``gt_skel_gbl_ori.txt`` (``x y z w`` per joint). Returns (N, 21, 4) **w-first**
    joint-local -> Vicon-world quaternions in :data:`deepfuse.skeleton.TC_JOINTS` order."""
    path = Path(path)
    arr, lines = _read_gt(path, 4, "x y z w")
    q = arr[..., [3, 0, 1, 2]]
    return _check_quats(q, path, np.broadcast_to(lines[:, None], q.shape[:-1]), "joint orientation")


# --- frames ---------------------------------------------------------------------------------
def _stack_or_none(values: list[Any], dtype: Any) -> Any:
    """``values`` stacked into one tensor of ``dtype``, or None if any is None."""
    import torch

    if any(v is None for v in values):
        return None
    return torch.from_numpy(np.stack(values).astype(dtype))


def collate_frames(batch: Sequence[Sample]) -> dict[str, Any]:
    """``collate_fn`` for a torch DataLoader over :class:`TCSequence` / H36M samples.

    Keys are the :class:`~deepfuse.sample.Sample` field names: ``mattes`` (B, K, H, W) uint8
    (a list of per-sample mattes when sizes differ), ``camera_mask`` (B, K) bool (all True where
    a sample has no mask), ``bone_quats`` (B, 13, 4) float32, ``joints`` (B, J, 3) float32 mm,
    ``joint_quats`` (B, J, 4) float32, ``joints_raw`` (B, N, 3) float32 (each None where a sample
    lacks it), ``subject`` / ``frame`` (B,) int64 tensors; ``sequence``, ``dataset``, ``action``,
    ``seen``, ``partial`` and ``cameras`` (tuples of Camera) as lists.
    """
    import torch

    out: dict[str, Any] = {}
    mattes = [b.mattes for b in batch]
    if all(isinstance(m, np.ndarray) for m in mattes) and len({m.shape for m in mattes}) == 1:
        out["mattes"] = torch.from_numpy(np.stack(mattes))
    else:
        out["mattes"] = mattes
    masks = [b.present for b in batch]
    out["camera_mask"] = torch.from_numpy(np.stack(masks)) if len({m.shape for m in masks}) == 1 else masks
    for key in ("bone_quats", "joints", "joint_quats", "joints_raw"):
        out[key] = _stack_or_none([getattr(b, key) for b in batch], np.float32)
    out["subject"] = torch.tensor([b.subject for b in batch], dtype=torch.int64)
    out["frame"] = torch.tensor([b.frame for b in batch], dtype=torch.int64)
    for key in ("sequence", "dataset", "action", "seen", "partial", "cameras"):
        out[key] = [getattr(b, key) for b in batch]
    return out


# --- one sequence ---------------------------------------------------------------------------
class TCSequence:
    """One (subject, sequence) of a TotalCapture-format tree, opened lazily.

    Nothing is read until an attribute needs it; parsed text streams are cached, video decoders
    are opened on demand and dropped on pickling (so the object can be sent to DataLoader
    workers). ``len(seq)`` and ``seq[i]`` (= :meth:`frame`) make it a map-style dataset.

    Attributes (all truncated to :attr:`num_frames`)
    ------------------------------------------------
    num_frames : int, frames common to every stream present
    joints : (N, 21, 3) float64 canonical mm
    joint_quats : (N, 21, 4) float64 w-first joint-local -> canonical world
    bone_quats : (N, 13, 4) float64 w-first global bone orientations from the IMUs
    imu_raw : :class:`IMUData` (q_imu sensor -> Xsens world, acc, gyro, mag, q_ref, q_bone_calib)
    frame_counts : dict stream name -> frames on disk (``imu``, ``gt_pos``, ``gt_ori``, ``cam1``..)
    mismatches : list of str, every disagreement found (frame counts, missing files)

    ``missing_camera`` (see :class:`TotalCapture`): ``"error"`` (reading the mattes of a camera
    without files raises FormatError) or ``"mask"`` (its matte is blank and the sample's
    ``camera_mask`` is False there).
    """

    MISSING_CAMERA_POLICIES = ("error", "mask")

    def __init__(
        self,
        root: str | os.PathLike,
        subject: int | str,
        sequence: str,
        cameras: list[Camera],
        *,
        require_mattes: bool = False,
        exact_video_count: bool = False,
        prefer_aux: bool = False,
        missing_camera: str = "error",
    ) -> None:
        if missing_camera not in self.MISSING_CAMERA_POLICIES:
            raise ArgumentError(
                f"missing_camera: expected one of {self.MISSING_CAMERA_POLICIES}, got {missing_camera!r}"
            )
        self.root = as_path(root, "root", "folder")
        self.prefer_aux = bool(prefer_aux)
        self.subject = subject_id(subject)
        self.sequence = str(sequence).lower()
        self.cameras = list(cameras)
        self.missing_camera = missing_camera
        self.require_mattes = bool(require_mattes)
        self.exact_video_count = bool(exact_video_count)
        self._paths: dict[str, Path | None] | None = None
        self._imu: IMUData | None = None
        self._gt_pos: np.ndarray | None = None
        self._gt_ori: np.ndarray | None = None
        self._counts: dict[str, int] | None = None
        self._mismatches: list[str] | None = None
        self._num_frames: int | None = None
        self._bone: np.ndarray | None = None
        self._sources: dict[int, MatteSource] = {}
        self._matte_cams: list[Camera] = list(self.cameras)

    # --- pickling ------------------------------------------------------------------------
    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_sources"] = {}  # decoders reopen in the worker
        return state

    def close(self) -> None:
        """Close open video decoders (the sequence stays usable)."""
        for s in self._sources.values():
            s.close()

    def __repr__(self) -> str:
        n = self._num_frames if self._num_frames is not None else "?"
        return f"TCSequence(S{self.subject} {self.sequence}, frames={n}, root={str(self.root)!r})"

    # --- files ---------------------------------------------------------------------------
    @property
    def paths(self) -> dict[str, Path | None]:
        """Resolved file paths (None where absent): ``sensors``, ``imu_ref``, ``imu_bone``,
        ``gt_pos``, ``gt_ori``, ``mattes_dir``, ``cam1`` .. ``camK``."""
        if self._paths is None:
            self._paths = _sequence_paths(self.root, self.subject, self.sequence, len(self.cameras), self.prefer_aux)
        return self._paths

    def _require(self, key: str, desc: str) -> Path:
        p = self.paths.get(key)
        if p is None:
            raise FormatError(
                f"S{self.subject} {self.sequence}: {desc} not found",
                _expected_path(self.root, self.subject, self.sequence, key),
            )
        return p

    # --- raw streams (full length) ----------------------------------------------------------
    def _load_imu(self) -> IMUData:
        if self._imu is None:
            imu = read_sensors(self._require("sensors", "IMU .sensors file"))
            imu.q_ref = read_imu_calibration(self._require("imu_ref", "calib_imu_ref.txt"))
            imu.q_bone_calib = read_imu_calibration(self._require("imu_bone", "calib_imu_bone.txt"))
            self._imu = imu
        return self._imu

    @property
    def has_ground_truth(self) -> bool:
        """True when the sequence has Vicon joint positions (``gt_skel_gbl_pos.txt``). Without
        them the sequence still reads (IMU + mattes, e.g. for ``deepfuse predict``): samples have
        ``joints=None`` and :attr:`joints` raises :class:`~deepfuse.errors.FormatError`."""
        return self.paths.get("gt_pos") is not None

    def _load_pos(self) -> np.ndarray:
        if self._gt_pos is None:
            self._gt_pos = vicon_to_canonical_points(read_gt_positions(self._require("gt_pos", "gt_skel_gbl_pos.txt")))
        return self._gt_pos

    def _load_ori(self) -> np.ndarray | None:
        if self._gt_ori is None and (path := self.paths.get("gt_ori")) is not None:
            self._gt_ori = vicon_to_canonical_quats(read_gt_orientations(path))
        return self._gt_ori

    def matte_source(self, camera: int) -> MatteSource:
        """The matte source of camera ``camera`` (1-based). FormatError if it is missing."""
        c = as_index(camera, "camera")
        if c not in self._sources:
            p = self.paths.get(f"cam{c}")
            if p is None:
                raise FormatError(
                    f"S{self.subject} {self.sequence}: mattes of camera {c} not found",
                    _expected_path(self.root, self.subject, self.sequence, f"cam{c}"),
                )
            self._sources[c] = open_mattes(p, exact_count=self.exact_video_count)
        return self._sources[c]

    # --- alignment ------------------------------------------------------------------------
    def _align(self) -> None:
        if self._num_frames is not None:
            return
        counts: dict[str, int] = {}
        notes: list[str] = []
        tag = f"S{self.subject} {self.sequence}"
        counts["imu"] = self._load_imu().num_frames
        if self.has_ground_truth:
            counts["gt_pos"] = int(self._load_pos().shape[0])
            ori = self._load_ori()
            if ori is None:
                notes.append(f"{tag}: gt_skel_gbl_ori.txt missing (no joint orientations)")
            else:
                counts["gt_ori"] = int(ori.shape[0])
        else:  # a capture without Vicon (prediction): samples carry no ground truth
            log.info("%s: no ground truth (gt_skel_gbl_pos.txt not found): samples have joints=None", tag)
        if self.paths.get("mattes_dir") is None:
            notes.append(f"{tag}: no mattes folder")
            if self.require_mattes:
                raise FormatError(
                    f"{tag}: mattes folder not found",
                    _expected_path(self.root, self.subject, self.sequence, "mattes_dir"),
                )
        else:
            for c in range(1, len(self.cameras) + 1):
                if self.paths.get(f"cam{c}") is None:
                    notes.append(f"{tag}: mattes of camera {c} missing")
                    if self.require_mattes:
                        self.matte_source(c)  # raises FormatError naming the expected file
                    continue
                counts[f"cam{c}"] = self.matte_source(c).num_frames
        matte_cams = list(self.cameras)
        for c in range(1, len(self.cameras) + 1):
            if f"cam{c}" not in counts:
                continue
            cam = self.cameras[c - 1]
            size = self.matte_source(c).size
            if tuple(size) != tuple(cam.image_size):
                scaled = camera_for_image_size(cam, size)
                if scaled is None:
                    notes.append(
                        f"{tag}: cam{c} mattes are {size[0]}x{size[1]} but calibration.cal says "
                        f"{cam.width}x{cam.height} (not a uniform scale): camera left unscaled"
                    )
                else:
                    matte_cams[c - 1] = scaled
                    notes.append(
                        f"{tag}: cam{c} mattes are {size[0]}x{size[1]}, calibration {cam.width}x{cam.height}: "
                        f"camera scaled by {size[0] / cam.width:.4g}"
                    )
        self._matte_cams = matte_cams
        n = min(counts.values())
        top = max(counts.values())
        # the per-stream detail of a frame-count mismatch: DEBUG (the summary line, a WARNING,
        # already lists every count; a few frames apart is the real data's normal state), except
        # a stream so short that its file may be truncated
        detail_only: set[int] = set()
        if n != top:
            detail = ", ".join(f"{k}={v}" for k, v in counts.items())
            notes.append(f"{tag}: frame counts differ ({detail}); truncated to {n}")
            for k, v in counts.items():
                if v != top:
                    frac = v / top if top else 0.0
                    short = f" ({frac:.0%} of the longest: truncated file?)" if frac < 0.9 and top - v > 10 else ""
                    if not short:
                        detail_only.add(len(notes))
                    notes.append(f"{tag}: {k} has {v} frames, {top - v} fewer than the longest stream{short}")
        for i, msg in enumerate(notes):
            log.log(logging.DEBUG if i in detail_only else logging.WARNING, msg)
        self._counts = counts
        self._mismatches = notes
        self._num_frames = int(n)

    @property
    def matte_cameras(self) -> list[Camera]:
        """The cameras matching the mattes as stored: a calibration camera whose mattes are a
        uniformly resampled image (e.g. 480x270 for 1920x1080) is :meth:`Camera.scaled` to it."""
        self._align()
        return list(self._matte_cams)

    @property
    def num_frames(self) -> int:
        """N: frames common to every stream present (the shortest of :attr:`frame_counts`).
        The first access reads the IMU file, the ground truth and the matte frame counts
        (FormatError when the IMU files are missing, or a camera's mattes with
        ``require_mattes``); disagreements are logged and kept in :attr:`mismatches`."""
        self._align()
        assert self._num_frames is not None
        return self._num_frames

    @property
    def frame_counts(self) -> dict[str, int]:
        """Frames on disk per stream present (a new dict): ``imu``, ``gt_pos``, ``gt_ori`` and
        ``cam1`` .. ``camK`` (a missing file has no entry), before truncation to
        :attr:`num_frames`."""
        self._align()
        assert self._counts is not None
        return dict(self._counts)

    @property
    def mismatches(self) -> list[str]:
        """Every disagreement found while aligning (a new list of messages, each starting
        ``"S{n} {sequence}: "``): missing files, differing frame counts, matte sizes that differ
        from the calibration; empty when everything agrees."""
        self._align()
        assert self._mismatches is not None
        return list(self._mismatches)

    def __len__(self) -> int:
        return self.num_frames

    # --- aligned arrays -------------------------------------------------------------------
    @property
    def joints(self) -> np.ndarray:
        """(N, 21, 3) float64 ground-truth joints, canonical mm."""
        return self._load_pos()[: self.num_frames]

    @property
    def joint_quats(self) -> np.ndarray | None:
        """(N, 21, 4) float64 w-first joint-local -> canonical world (None without the file)."""
        ori = self._load_ori() if self.has_ground_truth else None
        return None if ori is None else ori[: self.num_frames]

    @property
    def imu_raw(self) -> IMUData:
        """Raw IMU data truncated to :attr:`num_frames` (sensor order of ``skeleton.IMU_NAMES``)."""
        return self._load_imu().truncated(self.num_frames)

    @property
    def bone_quats(self) -> np.ndarray:
        """(N, 13, 4) float64 w-first global bone orientations in the canonical world:
        ``q_M ⊗ q_ref ⊗ q_imu ⊗ conj(q_bone_calib)``."""
        if self._bone is None:
            imu = self._load_imu()
            assert imu.q_ref is not None and imu.q_bone_calib is not None  # _load_imu reads both calibrations
            self._bone = bone_orientations_canonical(imu.q_imu, imu.q_ref, imu.q_bone_calib)
        return self._bone[: self.num_frames]

    # --- mattes ---------------------------------------------------------------------------
    def _stack(self, frames: list[np.ndarray]) -> Any:
        if len({f.shape for f in frames}) == 1:
            return np.stack(frames)
        return tuple(frames)

    @property
    def camera_mask(self) -> np.ndarray:
        """(K,) bool: True where the camera's mattes exist (under ``missing_camera="mask"`` the
        others read as blank mattes; under ``"error"`` reading them raises)."""
        return np.array([self.paths.get(f"cam{c}") is not None for c in range(1, len(self.cameras) + 1)])

    def _blank(self, camera: int) -> np.ndarray:
        """The all-zero matte standing in for a missing camera (1-based), or FormatError."""
        if self.missing_camera != "mask":
            self.matte_source(camera)  # raises FormatError naming the expected file
        cam = self.matte_cameras[camera - 1]
        return np.zeros((cam.height, cam.width), dtype=np.uint8)

    def iter_mattes(self, start: int = 0, stop: int | None = None) -> Iterator[Any]:
        """Yield the mattes of frames ``start .. stop-1`` as (K, H, W) uint8 arrays (streamed;
        a tuple of K arrays if camera sizes differ). A camera without mattes raises FormatError,
        or reads blank under ``missing_camera="mask"``. A non-integer ``start`` or ``stop``
        raises :class:`~deepfuse.errors.ArgumentError` at once."""
        start = as_index(start, "start")
        stop = None if stop is None else as_index(stop, "stop")
        return self._iter_mattes(start, stop)

    def _iter_mattes(self, start: int, stop: int | None) -> Iterator[Any]:
        n = self.num_frames
        stop = n if stop is None else min(stop, n)
        if start < 0:
            raise FrameIndexError(f"{self!r}: start must be >= 0, got {start}")
        present = self.camera_mask
        iters = [
            self.matte_source(c).iter(start, stop) if on else itertools.repeat(self._blank(c))
            for c, on in enumerate(present, start=1)
        ]
        for _ in range(start, stop):
            yield self._stack([next(it) for it in iters])

    def mattes(self, index: int) -> Any:
        """(K, H, W) uint8 mattes of frame ``index`` (sequential calls reuse open decoders); a
        camera without mattes raises FormatError, or reads blank under ``missing_camera="mask"``."""
        i = self._index(index)
        return self._stack(
            [self.matte_source(c).read(i) if on else self._blank(c) for c, on in enumerate(self.camera_mask, start=1)]
        )

    def _index(self, index: int) -> int:
        i = as_index(index, "index")
        n = self.num_frames
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise FrameIndexError(f"{self!r}: frame {index} out of range [0, {n})")
        return i

    def frame(self, index: int) -> Sample:
        """Frame ``index`` (0-based; negative from the end) as a :class:`~deepfuse.sample.Sample`.

        ``mattes`` (K, H, W) uint8 (a tuple of K arrays if sizes differ), ``cameras`` the
        :attr:`matte_cameras`, ``camera_mask`` None when every camera has mattes (else the
        :attr:`camera_mask`), ``bone_quats`` (13, 4), ``joints`` (21, 3) mm, ``joint_quats``
        (21, 4) or None, ``action`` the sequence without its take number (``"acting"``), ``seen``
        for :data:`SEEN_SUBJECTS`, ``partial`` if a joint leaves a present camera's image.
        Without ground truth (:attr:`has_ground_truth` False) ``joints``, ``joint_quats`` and
        ``partial`` are None.
        """
        i = self._index(index)
        jq = self.joint_quats
        cams = self.matte_cameras
        present = self.camera_mask
        joints = self.joints[i] if self.has_ground_truth else None
        return Sample(
            subject=self.subject,
            sequence=self.sequence,
            frame=i,
            dataset="totalcapture",
            action=action_of(self.sequence, "totalcapture"),
            cameras=tuple(cams),
            mattes=self.mattes(i),
            camera_mask=None if present.all() else present,
            bone_quats=self.bone_quats[i],
            joints=joints,
            joint_quats=None if jq is None else jq[i],
            partial=None if joints is None else bool(partial_flags(joints, cams, present)),
            seen=self.subject in SEEN_SUBJECTS,
        )

    __getitem__ = frame


def camera_for_image_size(cam: Camera, size: tuple[int, int]) -> Camera | None:
    """``cam`` for images of ``size = (W, H)``: the same camera if the size matches, the
    :meth:`~deepfuse.Camera.scaled` camera if ``size`` is a uniform resampling (to 1%), else None."""
    size = (int(size[0]), int(size[1]))
    if size == tuple(cam.image_size):
        return cam
    fx, fy = size[0] / cam.width, size[1] / cam.height
    if abs(fx - fy) > 0.01 * max(fx, fy):
        return None
    c = cam.scaled(fx)
    if tuple(c.image_size) != size:
        c = Camera(c.K, c.R, c.t, c.dist, c.dist_model, size, c.name)
    return c


def bone_orientations_canonical(q_imu: np.ndarray, q_ref: np.ndarray, q_bone_calib: np.ndarray) -> np.ndarray:
    """(N, 13, 4) ``q_M ⊗ q_ref ⊗ q_imu ⊗ conj(q_bone_calib)``: global bone orientations from the
    IMU files, rotated into the canonical z-up world (w-first, w >= 0), normalised.

    The inputs are unit quaternions (as the readers return them) to within
    :data:`~deepfuse._validate.UNIT_QUAT_TOLERANCE`; one further off raises
    :class:`~deepfuse.errors.QuaternionError` naming it (``q_imu[t, b]``), a zero or non-finite
    one the errors of :func:`deepfuse.imu.bone_orientation`."""
    q = quat.multiply(Q_VICON_TO_CANON, bone_orientation(q_imu, q_ref, q_bone_calib))
    for name, arg in (("q_imu", q_imu), ("q_ref", q_ref), ("q_bone_calib", q_bone_calib)):
        a = np.asarray(arg, dtype=np.float64)  # bone_orientation took it: real, finite, (..., 4), no zero
        fault, norm = quat_faults(a)
        if np.any(fault == QUAT_NON_UNIT):
            at = tuple(int(i) for i in np.argwhere(fault == QUAT_NON_UNIT)[0])
            where = f"[{', '.join(map(str, at))}]" if at else ""
            raise QuaternionError(f"{name}{where}: {quat_fault_text(a[at], QUAT_NON_UNIT, float(norm[at]))}")
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return _canonical_sign(q)


# --- the dataset ----------------------------------------------------------------------------
_SUBJ_RE = re.compile(r"^s(\d+)$", re.IGNORECASE)


def _subject_dirs(parent: Path | None) -> dict[int, Path]:
    out: dict[int, Path] = {}
    if parent is None or not parent.is_dir():
        return out
    for e in sorted(os.scandir(parent), key=lambda e: e.name):
        m = _SUBJ_RE.match(e.name)
        if m and e.is_dir():
            out.setdefault(int(m.group(1)), Path(e.path))
    return out


def _imu_files(
    imu_subject_dir: Path, subject: int, seq: str, prefer_aux: bool = False, gyro_mag_dir: Path | None = None
) -> dict[str, Path | None]:
    """The IMU files of one sequence. ``.sensors``: the plain file beside the calibration files,
    else an ``_AuxFields`` file there or in ``gyro_mag_dir`` (the official archive's
    ``gyro_mag/s{N}/{Seq}_Xsens_AuxFields.sensors``); ``prefer_aux`` tries the AuxFields files first."""
    s = f"s{subject}_{seq}"
    sub = find_ci(imu_subject_dir, seq, kind="dir")
    here = [d for d in (imu_subject_dir, sub) if d is not None]
    gm = [d for d in (gyro_mag_dir, find_ci(gyro_mag_dir, seq, kind="dir")) if d is not None]
    plain = (f"{s}_Xsens.sensors", f"{seq}_Xsens.sensors")
    aux = (f"{s}_Xsens_AuxFields.sensors", f"{seq}_Xsens_AuxFields.sensors")
    tries = [(d, plain) for d in here] + [(d, aux) for d in here + gm]
    if prefer_aux:
        tries = tries[len(here) :] + tries[: len(here)]
    out: dict[str, Path | None] = {"sensors": next((p for d, n in tries if (p := find_ci(d, *n, kind="file"))), None)}
    for key, names in (
        ("imu_ref", (f"{s}_calib_imu_ref.txt", f"{seq}_calib_imu_ref.txt", "calib_imu_ref.txt")),
        ("imu_bone", (f"{s}_calib_imu_bone.txt", f"{seq}_calib_imu_bone.txt", "calib_imu_bone.txt")),
    ):
        out[key] = next((p for d in here if (p := find_ci(d, *names, kind="file"))), None)
    return out


def _sequence_paths(
    root: Path, subject: int, seq: str, num_cameras: int, prefer_aux: bool = False
) -> dict[str, Path | None]:
    paths: dict[str, Path | None] = {}
    imu_dir = _subject_dirs(find_ci(root, "imu", kind="dir")).get(subject)
    gm_dir = _subject_dirs(find_ci(root, "gyro_mag", kind="dir")).get(subject)
    paths.update(
        _imu_files(imu_dir, subject, seq, prefer_aux, gm_dir)
        if imu_dir
        else {"sensors": None, "imu_ref": None, "imu_bone": None}
    )
    vdir = find_ci(_subject_dirs(find_ci(root, "vicon", kind="dir")).get(subject), seq, kind="dir")
    paths["gt_pos"] = find_ci(vdir, "gt_skel_gbl_pos.txt", kind="file")
    paths["gt_ori"] = find_ci(vdir, "gt_skel_gbl_ori.txt", kind="file")
    mdir = find_ci(_subject_dirs(find_ci(root, "mattes", kind="dir")).get(subject), seq, kind="dir")
    paths["mattes_dir"] = mdir
    for c in range(1, num_cameras + 1):
        paths[f"cam{c}"] = find_matte_source(mdir, subject, seq, c)
    return paths


def _expected_path(root: Path, subject: int, seq: str, key: str) -> Path:
    """Where a missing file would be, for error messages."""
    s = f"s{subject}_{seq}"
    table = {
        "sensors": Path("imu") / f"s{subject}" / f"{s}_Xsens.sensors",
        "imu_ref": Path("imu") / f"s{subject}" / f"{s}_calib_imu_ref.txt",
        "imu_bone": Path("imu") / f"s{subject}" / f"{s}_calib_imu_bone.txt",
        "gt_pos": Path("vicon") / f"S{subject}" / seq / "gt_skel_gbl_pos.txt",
        "gt_ori": Path("vicon") / f"S{subject}" / seq / "gt_skel_gbl_ori.txt",
        "mattes_dir": Path("mattes") / f"S{subject}" / seq,
    }
    if key.startswith("cam"):
        return root / "mattes" / f"S{subject}" / seq / f"TC_S{subject}_{seq}_{key}.mp4"
    return root / table[key]


_SENSORS_RE = re.compile(r"^(?:s(\d+)_)?(.+?)_xsens(?:_auxfields)?\.sensors$", re.IGNORECASE)


class TotalCapture:
    """A TotalCapture-format dataset tree (real or synthetic).

    Parameters
    ----------
    root : folder holding ``calibration.cal``, ``imu/``, ``vicon/``, ``mattes/``
    distortion : ``"apply"`` or ``"ignore"`` the calibration's radial coefficient(s)
    require_mattes : if True, :meth:`open` fails (FormatError) when a camera's mattes are missing;
        by default a missing camera is only reported in ``mismatches`` and handled on read as
        ``missing_camera`` says.
    missing_camera : ``"error"`` (default: reading a missing camera's mattes raises FormatError
        naming the expected file) or ``"mask"`` (the camera's matte is blank and the sample's
        ``camera_mask`` is False for it: an absent camera is never a silent zero).
    exact_video_count : count video frames by demuxing rather than from the container's index
    prefer_aux : read ``*_Xsens_AuxFields.sensors`` (adds gyro and magnetometer) where both it
        and the plain ``*_Xsens.sensors`` exist; by default the plain file wins and the AuxFields
        file is used only when it is the only one.

    Picklable; everything is read lazily.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        distortion: str = "apply",
        require_mattes: bool = False,
        exact_video_count: bool = False,
        prefer_aux: bool = False,
        missing_camera: str = "error",
    ) -> None:
        self.root = as_path(root, "root", "folder")
        self.prefer_aux = bool(prefer_aux)
        if not self.root.is_dir():
            raise FormatError("dataset root is not a folder", self.root)
        if missing_camera not in TCSequence.MISSING_CAMERA_POLICIES:
            raise ArgumentError(
                f"missing_camera: expected one of {TCSequence.MISSING_CAMERA_POLICIES}, got {missing_camera!r}"
            )
        self.missing_camera = missing_camera
        self.distortion = distortion
        self.require_mattes = bool(require_mattes)
        self.exact_video_count = bool(exact_video_count)
        self._cameras: list[Camera] | None = None

    def __repr__(self) -> str:
        return f"TotalCapture({str(self.root)!r})"

    @property
    def calibration_path(self) -> Path:
        """The ``calibration.cal`` in :attr:`root` (name matched case-insensitively);
        FormatError when there is none."""
        p = find_ci(self.root, "calibration.cal", kind="file")
        if p is None:
            raise FormatError("calibration.cal not found", self.root / "calibration.cal")
        return p

    @property
    def cameras(self) -> list[Camera]:
        """The calibrated cameras (canonical z-up world, mm), ``cam1`` .. ``cam8``."""
        if self._cameras is None:
            self._cameras = read_calibration(self.calibration_path, distortion=self.distortion)
        return list(self._cameras)

    def sequences(self) -> list[tuple[int, str]]:
        """(subject, sequence) pairs present on disk (ground truth, IMU or mattes), sorted.
        Sequence names are lower case (``"acting1"``)."""
        found: set[tuple[int, str]] = set()
        for subj, d in _subject_dirs(find_ci(self.root, "vicon", kind="dir")).items():
            for e in os.scandir(d):
                if e.is_dir() and find_ci(e.path, "gt_skel_gbl_pos.txt", kind="file") is not None:
                    found.add((subj, e.name.lower()))
        imu_dirs = [_subject_dirs(find_ci(self.root, name, kind="dir")) for name in ("imu", "gyro_mag")]
        for subj, d in [item for dirs in imu_dirs for item in dirs.items()]:
            for e in os.scandir(d):
                m = _SENSORS_RE.match(e.name)
                if m and e.is_file() and (m.group(1) is None or int(m.group(1)) == subj):
                    found.add((subj, m.group(2).lower()))
        for subj, d in _subject_dirs(find_ci(self.root, "mattes", kind="dir")).items():
            for e in os.scandir(d):
                if e.is_dir() and not e.name.startswith("."):
                    found.add((subj, e.name.lower()))
        return sorted(found, key=lambda p: (p[0], natural_key(p[1])))

    def split(self, name: str) -> list[tuple[int, str]]:
        """The present (subject, sequence) pairs of a standard split (see :func:`split_sequences`)."""
        return split_sequences(name, self.sequences())

    def open(self, subject: int | str, sequence: str) -> TCSequence:
        """A lazily-read :class:`TCSequence` (files are parsed on first use); ``subject`` as
        ``1`` or ``"S1"``."""
        seq = TCSequence(
            self.root,
            subject,
            sequence,
            self.cameras,
            require_mattes=self.require_mattes,
            exact_video_count=self.exact_video_count,
            prefer_aux=self.prefer_aux,
            missing_camera=self.missing_camera,
        )
        p = seq.paths
        if p["gt_pos"] is None and p["sensors"] is None and p["mattes_dir"] is None:
            raise FormatError(
                f"no sequence S{seq.subject} {sequence} (no ground truth, IMU or mattes found)",
                _expected_path(self.root, seq.subject, seq.sequence, "gt_pos"),
            )
        if self.require_mattes:
            seq._align()
        return seq

    def open_all(self, pairs: Sequence[tuple[int, str]] | None = None) -> list[TCSequence]:
        """Open several sequences (default: all present)."""
        return [self.open(s, q) for s, q in (self.sequences() if pairs is None else pairs)]
