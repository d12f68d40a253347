"""``deepfuse doctor ROOT``: check a TotalCapture-format tree before training on it.

Checks, per sequence (every check names the stream, sensor or camera it is about):

* **frame counts** of every stream (IMU, Vicon positions and orientations, each camera's mattes):
  mismatches are reported; a stream much shorter than the others (e.g. one matte video a third
  of the rest) is flagged as truncated; missing cameras and files are errors;
* **files**: every finding about a missing or unreadable file names it by its path relative to
  ROOT (``imu/s1/s1_walking2_Xsens.sensors not found``, ``mattes/S4/walking1 not found``); the
  mattes of cameras the calibration does not hold (``..._cam8.mp4`` beside a 7-camera
  ``calibration.cal``) are a warning ``unused_mattes`` (the readers ignore them), and so is a
  subject folder of ``imu/``, ``gyro_mag/``, ``vicon/`` or ``mattes/`` that gives no sequence
  (``empty_folder``: ``imu/s2 is empty: no sequence found``), a global issue of that subject;
* **units and axes**: gravity in the IMU accelerations (rotated into the Xsens world by ``q_imu``
  it must point along +z with magnitude ~9.81 m/s^2); ground-truth body size (the units check,
  :func:`body_size_mm`: ``|Head - Hips|`` + leg length, median over frames, must lie within
  ``THRESHOLDS["stature_min_mm"]`` .. ``["stature_max_mm"]``, 700-2800 mm; a file in metres
  instead of inches gives a skeleton ~40x too small), head above hips (+z up), feet near the
  floor and the performer inside the capture area; camera heights plausible after conversion
  (global check);
* **quaternion order**: global bone orientations from the IMU files must agree with the ground
  truth: the bone direction ``p_end - p_start`` expressed in the IMU bone frame must be constant
  over time, and the IMU bone orientation must match the GT orientation of its joint
  (``skeleton.IMU_JOINT``). When they do not, the doctor re-reads the quaternions in the other
  component order (w-x-y-z vs x-y-z-w) and says which file's order fixes it;
* **IMU vs GT error** per sensor (degrees, median over frames);
* **reprojection** of the GT joints into the mattes on a few sample frames: the fraction of
  in-image joints that land on foreground, per camera.

On a Human3.6M root (detected like ``deepfuse convert`` does) :func:`diagnose_h36m` runs instead:
calibration, each trial's pose file and mattes (openable, decodable), frame counts, the units
check and the reprojection check; there are no IMUs to check. The frame-count, units and
reprojection checks are the TotalCapture ones (same codes, severities, thresholds and, for the
units, the same body-size measure on the same joints). A missing camera differs on purpose:
an error on TotalCapture (``deepfuse convert`` stops at such a sequence), a warning on Human3.6M
(information for the known ones), whose converter stores the channel as absent. The Human3.6M
reader's messages (damaged trials, trials it skips) are warnings of the trial they name, or
global ones for a trial not checked; with a selection, those about trials or subjects outside
it are left out.

It prints a table and writes a JSON manifest of the usable frames of every sequence (atomic
write: temporary file + ``os.replace``). Exit status 0 when no error was found, 1 otherwise
(``--strict``: warnings count too), when ROOT is missing and when the manifest cannot be
written: a ``--manifest`` that is a folder, below a file or cannot be written (ROOT's default
manifest included) is found before anything is printed, a write that fails after all after the
table; 2 for a bad option value, found before anything is printed.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import re
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from collections.abc import Set as AbstractSet
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .. import quat, skeleton
from .._atomic import atomic_write_json
from .._words import count as _count
from ..errors import ArgumentError, FormatError, MissingInputError, OutputPathError, UnknownKeyError
from ..geometry import Camera
from .mattes import VIDEO_EXTENSIONS
from .totalcapture import (
    _SENSORS_RE,
    INCH_MM,
    IMUData,
    TCSequence,
    TotalCapture,
    _expected_path,
    _subject_dirs,
    bone_orientations_canonical,
    camera_for_image_size,
    find_ci,
)

__all__ = [
    "Issue",
    "SequenceReport",
    "DoctorReport",
    "diagnose",
    "diagnose_sequence",
    "check_cameras",
    "check_imu",
    "write_manifest",
    "format_report",
    "configure_parser",
    "run_cli",
    "MANIFEST_NAME",
    "THRESHOLDS",
    "body_size_mm",
]

log = logging.getLogger(__name__)

#: Default file name of the manifest, written in ROOT unless ``--manifest`` says otherwise.
MANIFEST_NAME = "doctor_manifest.json"

#: Cameras of a TotalCapture studio: what :func:`diagnose` expects of such a tree by default
#: (``expected_cameras="layout"``; a Human3.6M root has its own 4 per trial).
TOTALCAPTURE_CAMERAS = 8

#: Thresholds of the checks (degrees, mm, m/s^2, fractions).
THRESHOLDS: dict[str, float] = {
    "truncated_fraction": 0.9,  # a stream below this fraction of the longest is "truncated"
    "gravity_angle_deg": 30.0,  # mean specific force vs +z in the Xsens world
    "gravity_min": 7.0,
    "gravity_max": 12.5,
    "stature_min_mm": 700.0,  # body_size_mm: |Head - Hips| + leg length, median over frames (both layouts)
    "stature_max_mm": 2800.0,
    "head_above_hips": 0.8,  # fraction of frames
    "area_half_mm": 8000.0,  # performer within this of the origin (horizontal)
    "floor_tolerance_mm": 400.0,  # lowest foot within this of z = 0
    "camera_z_min_mm": 100.0,
    "camera_z_max_mm": 10000.0,
    "camera_dist_max_mm": 30000.0,
    "dir_spread_deg": 25.0,  # median spread of the bone direction in the IMU bone frame
    "ori_err_warn_deg": 30.0,  # median IMU-vs-GT orientation error per sensor
    "ori_err_fail_deg": 45.0,
    "reproj_min_fraction": 0.6,  # fraction of in-image joints on foreground, per camera
    "gt_dir_spread_deg": 15.0,  # GT orientation vs GT positions self-consistency
}

SEVERITIES = ("info", "warning", "error")


def _severity_rank(severity: Any, name: str) -> int:
    """Position of ``severity`` in :data:`SEVERITIES`; :class:`ArgumentError` naming ``name``."""
    if not isinstance(severity, str) or severity not in SEVERITIES:
        raise ArgumentError(f"{name}: expected one of {', '.join(map(repr, SEVERITIES))}, got {severity!r}")
    return SEVERITIES.index(severity)


@dataclass
class Issue:
    """One finding: ``severity`` in info/warning/error, a stable ``code`` and a message."""

    severity: str
    code: str
    message: str
    subject: int | None = None
    sequence: str | None = None
    stream: str | None = None

    def to_dict(self) -> dict:
        """JSON-ready dict of the fields, those that are None (``subject``, ``sequence``,
        ``stream``) left out; ``Issue(**d)`` rebuilds it (there is no ``from_dict``)."""
        return {k: v for k, v in asdict(self).items() if v is not None}


@dataclass
class SequenceReport:
    """Everything the doctor found about one sequence."""

    subject: int
    sequence: str
    frame_counts: dict[str, int] = field(default_factory=dict)
    num_frames: int = 0
    usable_ranges: list[tuple[int, int]] = field(default_factory=list)
    issues: list[Issue] = field(default_factory=list)
    metrics: dict[str, Any] = field(default_factory=dict)
    #: every BONE_SAMPLE_STEP-th usable frame's (joints (n, 21, 3), IMU bone orientations (n, 13, 4)),
    #: for the o_b estimate pooled over sequences (not written to the manifest)
    bone_samples: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False, compare=False)

    @property
    def status(self) -> str:
        """``"error"`` if any issue is an error, else ``"warning"`` if any is a warning, else
        ``"ok"`` (info issues do not count)."""
        sev = {i.severity for i in self.issues}
        return "error" if "error" in sev else "warning" if "warning" in sev else "ok"

    @property
    def usable(self) -> bool:
        """True when the sequence has no error and at least one usable frame (global errors are
        not seen here: see :meth:`DoctorReport.usable`)."""
        return self.status != "error" and self.num_usable_frames > 0

    @property
    def num_usable_frames(self) -> int:
        """Frames in ``usable_ranges`` (half-open ``[start, stop)`` frame ranges), whatever the
        status."""
        return int(sum(b - a for a, b in self.usable_ranges))

    def add(self, severity: str, code: str, message: str, stream: str | None = None) -> None:
        """Append an :class:`Issue` about this sequence (its subject and sequence filled in).
        ``severity`` must be one of ``"info"``, ``"warning"``, ``"error"``, else
        :class:`~deepfuse.errors.ArgumentError`."""
        _severity_rank(severity, "severity")
        self.issues.append(Issue(severity, code, message, self.subject, self.sequence, stream))

    def codes(self, min_severity: str = "warning") -> set[str]:
        """The codes of this sequence's issues of ``min_severity`` or worse (``"info"`` <
        ``"warning"`` < ``"error"``; another value raises ArgumentError)."""
        lo = _severity_rank(min_severity, "min_severity")
        return {i.code for i in self.issues if SEVERITIES.index(i.severity) >= lo}

    def to_dict(self) -> dict:
        """The sequence's manifest entry: subject, sequence, status, usable, num_frames,
        num_usable_frames and usable_frames (``[start, stop)`` frame ranges; 0 and ``[]`` when not
        usable), frame_counts per stream, issues (:meth:`Issue.to_dict`) and metrics (numpy values
        made plain, non-finite floats None, floats rounded to 4 decimals). JSON-ready; there is no
        ``from_dict``; ``bone_samples`` is left out."""
        usable = self.usable
        return {
            "subject": self.subject,
            "sequence": self.sequence,
            "status": self.status,
            "usable": usable,
            "num_frames": self.num_frames,
            "num_usable_frames": self.num_usable_frames if usable else 0,
            "usable_frames": [list(r) for r in self.usable_ranges] if usable else [],
            "frame_counts": dict(self.frame_counts),
            "issues": [i.to_dict() for i in self.issues],
            "metrics": _jsonable(self.metrics),
        }


@dataclass
class DoctorReport:
    """The whole tree: global issues (calibration, cameras) and one report per sequence."""

    root: str
    issues: list[Issue] = field(default_factory=list)
    sequences: list[SequenceReport] = field(default_factory=list)
    cameras: list[dict] = field(default_factory=list)
    #: the o_b table estimated from the training sequences' IMU orientations against the GT bones
    #: (skeleton.estimate_imu_bone_directions) with the residual angle per bone; None without data
    bone_directions: dict | None = None

    def all_issues(self) -> list[Issue]:
        """Global issues followed by every sequence's issues."""
        return list(self.issues) + [i for s in self.sequences for i in s.issues]

    def count(self, severity: str) -> int:
        """Number of issues (global and per sequence) of exactly ``severity``."""
        return sum(1 for i in self.all_issues() if i.severity == severity)

    def codes(self, min_severity: str = "warning") -> set[str]:
        """The codes of all issues (global and per sequence) of ``min_severity`` or worse
        (``"info"`` < ``"warning"`` < ``"error"``; another value raises ArgumentError)."""
        lo = _severity_rank(min_severity, "min_severity")
        return {i.code for i in self.all_issues() if SEVERITIES.index(i.severity) >= lo}

    def sequence(self, subject: int, seq: str) -> SequenceReport:
        """The report of one sequence, its name matched case-insensitively (TotalCapture names
        are lower case, Human3.6M ones keep their file spelling: ``"Greeting 1"``)."""
        for s in self.sequences:
            if s.subject == int(subject) and s.sequence.lower() == seq.lower():
                return s
        raise UnknownKeyError((subject, seq))

    @property
    def global_error(self) -> bool:
        """An error that concerns every sequence (calibration, cameras)."""
        return any(i.severity == "error" for i in self.issues)

    def usable(self, seq: SequenceReport) -> bool:
        """Whether ``seq`` may be trained on: :attr:`SequenceReport.usable` and no global error
        (:attr:`global_error`)."""
        return seq.usable and not self.global_error

    def to_dict(self) -> dict:
        """The manifest :func:`write_manifest` writes: format/version tag, root, creation time,
        a summary (sequence, usable-sequence and usable-frame counts, error and warning counts),
        the global issues, cameras, bone_directions, one :meth:`SequenceReport.to_dict` per
        sequence (all marked unusable when there is a global error) and the :data:`THRESHOLDS`
        used. Metric values are plain; ``cameras`` and ``bone_directions`` are passed through
        as stored (:func:`write_manifest` converts any numpy value left). There is no
        ``from_dict``."""
        seqs = []
        for s in self.sequences:
            d = s.to_dict()
            if self.global_error and d["usable"]:
                d.update(usable=False, num_usable_frames=0, usable_frames=[], status="error")
            seqs.append(d)
        return {
            "format": "deepfuse-doctor-manifest",
            "version": 1,
            "root": self.root,
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "summary": {
                "sequences": len(self.sequences),
                "usable_sequences": sum(1 for d in seqs if d["usable"]),
                "usable_frames": sum(d["num_usable_frames"] for d in seqs),
                "errors": self.count("error"),
                "warnings": self.count("warning"),
            },
            "issues": [i.to_dict() for i in self.issues],
            "cameras": self.cameras,
            "bone_directions": self.bone_directions,
            "sequences": seqs,
            "thresholds": dict(THRESHOLDS),
        }


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return round(v, 4) if math.isfinite(v) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


# --- small math ---------------------------------------------------------------------------
def _angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in degrees between vectors (..., 3) (NaN where one is zero)."""
    na = np.linalg.norm(a, axis=-1)
    nb = np.linalg.norm(b, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.sum(a * b, axis=-1) / (na * nb)
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def _quat_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation angle in degrees between unit quaternions (..., 4)."""
    d = np.abs(np.sum(a * b, axis=-1))
    return np.degrees(2.0 * np.arccos(np.clip(d, 0.0, 1.0)))


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return v / n


def _spread_deg(local: np.ndarray) -> float:
    """Median angle (deg) between per-frame unit directions (N, 3) and their mean direction."""
    u = _unit(local)
    ok = np.all(np.isfinite(u), axis=-1)
    if ok.sum() < 2:
        return float("nan")
    m = u[ok].mean(axis=0)
    if np.linalg.norm(m) < 1e-9:
        return 90.0
    return float(np.median(_angle_between(u[ok], m[None])))


def _median(x: Iterable[float]) -> float:
    a = np.asarray([v for v in x if v is not None and math.isfinite(v)], dtype=float)
    return float(np.median(a)) if a.size else float("nan")


def _fmt(v: Any, nd: int = 1) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def _rel(root: str | os.PathLike, path: str | os.PathLike) -> str:
    """``path`` relative to the dataset ``root`` (``/``-separated), as the doctor's messages name
    files (the report's first line names ROOT); a path outside ``root`` as given."""
    try:
        return Path(path).relative_to(root).as_posix()
    except ValueError:
        return str(path)


def _relative_messages(issues: Iterable[Issue], root: str | os.PathLike) -> None:
    """Rewrite in place the paths below ``root`` that the readers' errors name in full
    (``/data/tc/imu/s1/s1_acting1_Xsens.sensors:12: ...``) relative to it
    (``imu/s1/s1_acting1_Xsens.sensors:12: ...``), as the doctor's own messages name files."""
    sep = re.escape(os.sep)
    below = re.compile(rf"(?<![\w.{sep}-]){re.escape(str(Path(root)))}{sep}")
    for i in issues:
        i.message = below.sub("", i.message)


# --- global checks ------------------------------------------------------------------------
def check_cameras(cameras: Sequence[Camera], expected: int | None = 8) -> tuple[list[Issue], list[dict]]:
    """Plausibility of converted cameras: count, heights (mm, +z up), distance from the origin.

    Returns (issues, per-camera summaries).
    """
    issues: list[Issue] = []
    info: list[dict] = []
    th = THRESHOLDS
    if expected is not None and len(cameras) != expected:
        issues.append(
            Issue("warning", "camera_count", f"calibration holds {len(cameras)} cameras, expected {expected}")
        )
    for cam in cameras:
        c = cam.center
        dist = float(np.linalg.norm(c))
        info.append({"name": cam.name, "center_mm": c.round(1).tolist(), "image_size": list(cam.image_size)})
        if dist > th["camera_dist_max_mm"]:
            hint = " (translation in mm instead of metres?)" if dist > 1e5 else ""
            issues.append(
                Issue(
                    "error",
                    "camera_position",
                    f"{cam.name}: centre {dist / 1000:.1f} m from the origin{hint}",
                    stream=cam.name,
                )
            )
        elif dist < 300.0:
            issues.append(
                Issue(
                    "error",
                    "camera_position",
                    f"{cam.name}: centre only {dist:.1f} mm from the origin (translation in mm read as metres, or zero?)",
                    stream=cam.name,
                )
            )
        elif not th["camera_z_min_mm"] <= c[2] <= th["camera_z_max_mm"]:
            hint = " (below the floor: axes flipped?)" if c[2] < 0 else ""
            issues.append(
                Issue(
                    "error", "camera_height", f"{cam.name}: height {c[2]:.0f} mm is implausible{hint}", stream=cam.name
                )
            )
        # the optical axis should not point at the sky or straight down through the floor only
        axis = cam.R[2]  # camera z axis in world coordinates
        if axis[2] > 0.9:
            issues.append(
                Issue(
                    "warning",
                    "camera_axis",
                    f"{cam.name}: looks straight up ({axis.round(2).tolist()}): axes?",
                    stream=cam.name,
                )
            )
    return issues, info


# --- per-sequence checks -------------------------------------------------------------------
def _check_frame_counts(rep: SequenceReport) -> None:
    """Streams of different lengths (``rep.frame_counts``), on either layout: both readers align
    them at the start and truncate to the shortest, so a mismatch of up to 10 frames is
    information and a longer one a warning; a stream below ``truncated_fraction`` of the longest
    and more than 10 frames short is also flagged as a truncated file."""
    counts = rep.frame_counts
    if not counts:
        return
    top = max(counts.values())
    low = min(counts.values())
    if low != top:
        rep.add(
            "info" if top - low <= 10 else "warning",
            "frame_count_mismatch",
            "frame counts differ ("
            + ", ".join(f"{k}={v}" for k, v in counts.items())
            + f"); aligned at the start and truncated to {low}",
        )
    for k, v in counts.items():
        if top and v < THRESHOLDS["truncated_fraction"] * top and top - v > 10:
            rep.add(
                "warning",
                "truncated_stream",
                f"{k} has {_count(v, 'frame')}, {v / top:.0%} of the longest stream ({top}): truncated file?",
                stream=k,
            )


#: Where a skeleton's joints sit in the positions array, by the joint names the body-size measure
#: uses: TotalCapture's 21 (:data:`skeleton.TC_JOINTS`) and Human3.6M's 32
#: (:data:`skeleton.H36M_JOINTS32`, whose unnamed "Site" end points are not needed) share them.
_TC_SIZE_INDEX: dict[str, int] = dict(skeleton.TC_INDEX)
_H36M_SIZE_INDEX: dict[str, int] = {n: i for i, n in enumerate(skeleton.H36M_JOINTS32) if n != "Site"}

#: Body size (:func:`body_size_mm`) of the nominal performer, mm: the reference of the unit hints.
_NOMINAL_BODY_SIZE_MM = 1350.0

#: Units a positions file might be in, with their size in mm (the hints of :func:`_check_units`).
_LENGTH_UNITS_MM = (
    ("metres", 1000.0),
    ("centimetres", 10.0),
    ("millimetres", 1.0),
    ("inches", INCH_MM),
    ("feet", 12.0 * INCH_MM),
)


def body_size_mm(joints: np.ndarray, index: dict[str, int]) -> float:
    """The doctor's measure of body size: ``|Head - Hips|`` plus the mean of the two legs'
    lengths (hip-knee + knee-ankle: ``UpLeg -> Leg -> Foot``), median over frames, in the units
    of ``joints``. It depends on bone lengths only (not on the pose or the axes), so a sitting
    performer measures the same as a standing one.

    joints : (N, J, 3) positions (mm); index : joint name -> position in J (``_TC_SIZE_INDEX``,
    ``_H36M_SIZE_INDEX``). Returns a float.
    """
    hips, head = joints[:, index["Hips"]], joints[:, index["Head"]]
    legs = []
    for up, mid, foot in (("LeftUpLeg", "LeftLeg", "LeftFoot"), ("RightUpLeg", "RightLeg", "RightFoot")):
        legs.append(
            np.linalg.norm(joints[:, index[mid]] - joints[:, index[up]], axis=-1)
            + np.linalg.norm(joints[:, index[foot]] - joints[:, index[mid]], axis=-1)
        )
    return float(np.median(np.linalg.norm(head - hips, axis=-1) + 0.5 * (legs[0] + legs[1])))


def _fmt_factor(f: float) -> str:
    return f"{f:.3g}" if f < 1000 else f"{f:.0f}"


def _check_units(rep: SequenceReport, joints: np.ndarray, index: dict[str, int], file_unit: str, stream: str) -> bool:
    """The units check of both layouts: :func:`body_size_mm` of ``joints`` (N, J, 3) mm must lie
    in ``THRESHOLDS["stature_min_mm"]`` .. ``["stature_max_mm"]``; outside, an error ``units``
    (on ``stream``) with, where the size fits, the unit the file looks like it is in instead of
    ``file_unit`` (the unit the reader takes it to be in: TotalCapture "inches", Human3.6M
    "millimetres"). Stores ``metrics["stature_mm"]``; returns True when the size is plausible."""
    th = THRESHOLDS
    stature = body_size_mm(joints, index)
    rep.metrics["stature_mm"] = stature
    if th["stature_min_mm"] <= stature <= th["stature_max_mm"]:
        return True
    ratio = _NOMINAL_BODY_SIZE_MM / max(stature, 1e-9)
    expected = dict(_LENGTH_UNITS_MM)[file_unit]
    hint, best = "", math.inf
    for name, unit_mm in _LENGTH_UNITS_MM:
        f = unit_mm / expected  # a file in `name` read as `file_unit` is f times too small
        if name != file_unit and 0.6 < ratio / f < 1.6 and abs(math.log(ratio / f)) < best:
            hint = f" (positions look like {name}, not {file_unit}: x{_fmt_factor(f)} off)"
            best = abs(math.log(ratio / f))  # the nearest unit, where two windows overlap
    rep.add(
        "error",
        "units",
        f"ground-truth skeleton size {stature:.0f} mm (Head-Hips + leg) is implausible{hint}",
        stream=stream,
    )
    return False


def _check_units_axes(rep: SequenceReport, joints: np.ndarray) -> None:
    """GT size (:func:`_check_units`: inches vs metres), +z up, floor and capture area."""
    th = THRESHOLDS
    J = skeleton.TC_INDEX
    hips, head = joints[:, J["Hips"]], joints[:, J["Head"]]
    if not _check_units(rep, joints, _TC_SIZE_INDEX, "inches", "gt_pos"):
        return  # the other geometric checks are meaningless at the wrong scale
    up = float(np.mean(head[:, 2] > hips[:, 2]))
    rep.metrics["head_above_hips"] = up
    if up < th["head_above_hips"]:
        rep.add(
            "error", "axes", f"head above hips (+z) in only {up:.0%} of frames: vertical axis wrong?", stream="gt_pos"
        )
    feet = joints[:, [J["LeftFoot"], J["RightFoot"]], 2]
    floor = float(np.percentile(feet.min(axis=1), 5))
    rep.metrics["floor_mm"] = floor
    if abs(floor) > th["floor_tolerance_mm"]:
        rep.add(
            "warning",
            "floor",
            f"feet are {floor:.0f} mm from z = 0 (floor): world origin or axes off?",
            stream="gt_pos",
        )
    horiz = float(np.max(np.linalg.norm(hips[:, :2], axis=-1)))
    rep.metrics["max_radius_mm"] = horiz
    if horiz > th["area_half_mm"]:
        rep.add(
            "warning",
            "capture_area",
            f"performer goes {horiz / 1000:.1f} m from the origin: outside the capture volume?",
            stream="gt_pos",
        )


def _check_gravity(rep: SequenceReport, imu: IMUData) -> bool:
    """Mean specific force in the Xsens world (z-up) per sensor must be ~ +9.81 z. Returns ok."""
    th = THRESHOLDS
    g = quat.rotate(imu.q_imu, imu.acc).mean(axis=0)  # (13, 3)
    raw = np.linalg.norm(imu.acc, axis=-1).mean(axis=0)  # (13,)
    ang = _angle_between(g, np.array([0.0, 0.0, 1.0]))
    mag = np.linalg.norm(g, axis=-1)
    rep.metrics["gravity_angle_deg"] = dict(zip(skeleton.IMU_NAMES, ang.tolist()))
    rep.metrics["gravity_magnitude"] = dict(zip(skeleton.IMU_NAMES, mag.tolist()))
    ok = True
    raw_med = float(np.median(raw))
    if not th["gravity_min"] <= raw_med <= th["gravity_max"]:
        hint = " (acceleration in g instead of m/s^2?)" if 0.6 < raw_med < 1.4 else ""
        rep.add("error", "units", f"median |acceleration| {raw_med:.2f}, expected ~9.81 m/s^2{hint}", stream="imu")
        ok = False
    bad = [n for n, a in zip(skeleton.IMU_NAMES, ang) if not a <= th["gravity_angle_deg"]]
    if bad:
        sev = "error" if len(bad) > len(skeleton.IMU_NAMES) // 2 else "warning"
        rep.add(
            sev,
            "gravity",
            f"gravity (acceleration rotated by q_imu) is not along +z of the Xsens world for {', '.join(bad)} "
            f"(angles {', '.join(f'{a:.0f}' for n, a in zip(skeleton.IMU_NAMES, ang) if n in bad)} deg): "
            "IMU quaternion order or frame wrong?",
            stream="imu",
        )
        ok = False
    return ok


def _bone_vectors(joints: np.ndarray) -> tuple[list[int], np.ndarray]:
    """(sensor indices with an end joint, (N, B, 3) GT bone vectors p_end - p_start)."""
    idx = [b for b, e in enumerate(skeleton.IMU_BONE_END) if e >= 0]
    s = [skeleton.IMU_BONE_START[b] for b in idx]
    e = [skeleton.IMU_BONE_END[b] for b in idx]
    return idx, joints[:, e] - joints[:, s]


def _orientation_scores(bone_q: np.ndarray, joints: np.ndarray, joint_q: np.ndarray | None) -> dict[str, Any]:
    """Consistency of bone orientations (N, 13, 4) with GT positions (and orientations)."""
    idx, vec = _bone_vectors(joints)
    local = quat.rotate(quat.conjugate(bone_q[:, idx]), vec)  # (N, B, 3) bone direction in the IMU bone frame
    spread = {skeleton.IMU_NAMES[b]: _spread_deg(local[:, k]) for k, b in enumerate(idx)}
    out: dict[str, Any] = {"dir_spread_deg": spread, "dir_spread_median": _median(spread.values())}
    o_def = skeleton.IMU_BONE_DIRECTION[idx]
    derr0 = _angle_between(quat.rotate(bone_q[:, idx], np.broadcast_to(o_def, vec.shape)), vec)
    out["dir_err_table_deg"] = {skeleton.IMU_NAMES[b]: float(np.nanmedian(derr0[:, k])) for k, b in enumerate(idx)}
    out["dir_err_table_median"] = _median(out["dir_err_table_deg"].values())
    if joint_q is not None:
        gtq = joint_q[:, list(skeleton.IMU_JOINT)]
        err = _quat_angle(bone_q, gtq)  # (N, 13)
        per = {n: float(np.median(err[:, k])) for k, n in enumerate(skeleton.IMU_NAMES)}
        out["ori_err_deg"] = per
        out["ori_err_median"] = _median(per.values())
        # the GT o_b table from GT itself; IMU direction error against it
        gl = quat.rotate(quat.conjugate(joint_q[:, [skeleton.IMU_JOINT[b] for b in idx]]), vec)
        o_b = _unit(np.nanmean(_unit(gl), axis=0))  # (B, 3)
        d_imu = quat.rotate(bone_q[:, idx], np.broadcast_to(o_b, vec.shape))
        derr = _angle_between(d_imu, vec)
        out["dir_err_deg"] = {skeleton.IMU_NAMES[b]: float(np.nanmedian(derr[:, k])) for k, b in enumerate(idx)}
    return out


def _gt_self_consistency(rep: SequenceReport, joints: np.ndarray, joint_q: np.ndarray) -> bool:
    """GT orientations must make every bone a constant vector in its joint frame."""
    ok = True
    spreads = {}
    for j, p in enumerate(skeleton.TC_PARENTS):
        if p < 0:
            continue
        vec = joints[:, j] - joints[:, p]
        spreads[skeleton.TC_JOINTS[j]] = _spread_deg(quat.rotate(quat.conjugate(joint_q[:, p]), vec))
    med = _median(spreads.values())
    rep.metrics["gt_dir_spread_median"] = med
    if not med <= THRESHOLDS["gt_dir_spread_deg"]:
        ok = False
        rep.add(
            "error",
            "quaternion_order",
            f"gt_skel_gbl_ori.txt is inconsistent with gt_skel_gbl_pos.txt: bones are not fixed in their "
            f"parent's frame (median spread {med:.0f} deg): wrong quaternion order (x-y-z-w expected) or axes?",
            stream="gt_ori",
        )
    return ok


def _reorder_alternatives(
    seq: TCSequence, joints: np.ndarray, joint_q: np.ndarray | None, n: int
) -> list[tuple[str, float]]:
    """Re-read the IMU quaternions in the other component orders; return (description, score)
    for each variant, lower is better: the larger of the median IMU-vs-GT orientation error
    (where GT orientations exist; it sees constant offsets too) and the bone-direction spread
    (degrees), so a variant must pass both to score well; without GT orientations, the spread."""
    imu = seq._load_imu()
    variants = []
    q_imu, q_ref, q_bone = imu.q_imu[:n], imu.q_ref, imu.q_bone_calib
    assert q_ref is not None and q_bone is not None  # _load_imu reads both calibration files
    # a file read as w-x-y-z that really holds x-y-z-w: true = stored[[3, 0, 1, 2]]
    alt_sens = q_imu[..., [3, 0, 1, 2]]
    # a file read as x-y-z-w that really holds w-x-y-z: stored (w=c3, x=c0, y=c1, z=c2) -> true = stored[[1, 2, 3, 0]]
    alt_ref = q_ref[..., [1, 2, 3, 0]]
    alt_bone = q_bone[..., [1, 2, 3, 0]]
    names = {
        (0, 0, 0): "as read",
        (1, 0, 0): ".sensors quaternions as x-y-z-w",
        (0, 1, 0): "calib_imu_ref as w-x-y-z",
        (0, 0, 1): "calib_imu_bone as w-x-y-z",
        (0, 1, 1): "both calib files as w-x-y-z",
        (1, 1, 1): "all three files in the other order",
        (1, 1, 0): ".sensors as x-y-z-w and calib_imu_ref as w-x-y-z",
        (1, 0, 1): ".sensors as x-y-z-w and calib_imu_bone as w-x-y-z",
    }
    for key, desc in names.items():
        qs = alt_sens if key[0] else q_imu
        qr = alt_ref if key[1] else q_ref
        qb = alt_bone if key[2] else q_bone
        bq = bone_orientations_canonical(qs, qr, qb)
        sc = _orientation_scores(bq, joints, joint_q)
        score = sc["ori_err_median"] if joint_q is not None else sc["dir_spread_median"]
        variants.append((desc, max(score, sc["dir_spread_median"])))
    return variants


#: every n-th usable frame of a sequence enters the pooled o_b estimate
BONE_SAMPLE_STEP = 4


def _bone_direction_estimate(rep: SequenceReport, joints: np.ndarray, bone_q: np.ndarray) -> None:
    """``metrics["bone_directions"]``: the o_b table of this sequence and the residual angle per bone
    (degrees between ``R(q_b) o_b`` and the GT bone, mean and p95 over the usable frames)."""
    ok = np.isfinite(joints).all(axis=(1, 2)) & np.any(joints != 0, axis=(1, 2)) & np.isfinite(bone_q).all(axis=(1, 2))
    if not ok.any():
        return
    est = skeleton.estimate_imu_bone_directions(joints[ok], bone_q[ok])
    rep.metrics["bone_directions"] = est.to_dict()
    rep.bone_samples = (joints[ok][::BONE_SAMPLE_STEP], bone_q[ok][::BONE_SAMPLE_STEP])


def pooled_bone_directions(report: DoctorReport, pairs: Sequence[tuple[int, str]] | None = None) -> dict | None:
    """The o_b estimate over the sampled frames of ``pairs`` (default: every sequence with samples),
    as :meth:`skeleton.BoneDirectionEstimate.to_dict` plus the ``sequences`` used and the
    ``frame_step``. None when no sequence has usable IMU and ground truth."""
    want = None if pairs is None else {(int(s), str(q).lower()) for s, q in pairs}
    used = [
        (r, r.bone_samples)
        for r in report.sequences
        if r.bone_samples is not None and (want is None or (r.subject, r.sequence) in want)
    ]
    if not used:
        return None
    joints = np.concatenate([bs[0] for _, bs in used])
    bq = np.concatenate([bs[1] for _, bs in used])
    est = skeleton.estimate_imu_bone_directions(joints, bq)
    names = [f"S{r.subject} {r.sequence}" for r, _ in used]
    return {**est.to_dict(), "sequences": names, "frame_step": BONE_SAMPLE_STEP}


def _check_orientations(
    rep: SequenceReport, seq: TCSequence, imu: IMUData, joints: np.ndarray, joint_q: np.ndarray | None
) -> None:
    th = THRESHOLDS
    n = joints.shape[0]
    assert imu.q_ref is not None and imu.q_bone_calib is not None  # read with the IMU file (seq._load_imu)
    bone_q = bone_orientations_canonical(imu.q_imu[:n], imu.q_ref, imu.q_bone_calib)
    sc = _orientation_scores(bone_q, joints, joint_q)
    rep.metrics.update(sc)
    order_bad = sc["dir_spread_median"] > th["dir_spread_deg"]
    if joint_q is not None and sc["ori_err_median"] > th["ori_err_fail_deg"]:
        order_bad = True
    if order_bad:
        alts = _reorder_alternatives(seq, joints, joint_q, n)
        current = alts[0][1]
        best, best_score = sorted(alts, key=lambda v: v[1])[0]
        hint = ""
        if best != "as read" and best_score < 0.5 * current and best_score <= th["ori_err_warn_deg"]:
            hint = f"; reading {best} makes them consistent ({best_score:.0f} deg)"
        rep.metrics["order_alternatives"] = dict(alts)
        msg = (
            f"IMU bone orientations are inconsistent with the ground truth: median spread of the bone "
            f"direction in the bone frame {sc['dir_spread_median']:.0f} deg"
        )
        if joint_q is not None:
            msg += f", median IMU-vs-GT orientation error {sc['ori_err_median']:.0f} deg"
        rep.add(
            "error", "quaternion_order", msg + " (wrong quaternion order or calibration files?)" + hint, stream="imu"
        )
        return
    _bone_direction_estimate(rep, joints, bone_q)
    if joint_q is None and sc["dir_err_table_median"] > th["ori_err_fail_deg"]:
        rep.add(
            "warning",
            "imu_gt_error",
            f"IMU bone directions (skeleton.IMU_BONE_DIRECTION table) are {sc['dir_err_table_median']:.0f} deg "
            "from the GT bones (median): calib_imu_bone.txt order or bone frames wrong? "
            "(no gt_skel_gbl_ori.txt to check further)",
            stream="imu",
        )
    if joint_q is not None:
        bad = {k: v for k, v in sc["ori_err_deg"].items() if v > th["ori_err_warn_deg"]}
        if bad:
            rep.add(
                "warning",
                "imu_gt_error",
                "IMU-vs-GT bone orientation error above "
                f"{th['ori_err_warn_deg']:.0f} deg for " + ", ".join(f"{k} {v:.0f}" for k, v in bad.items()),
                stream="imu",
            )


def _sample_frames(n: int, sample_frames: int) -> list[int]:
    """The frames of a sequence of ``n`` the reprojection check reads: ``sample_frames`` spread
    evenly from the first to the last (all of them when there are fewer; none for 0)."""
    if n <= 0 or sample_frames <= 0:
        return []
    return sorted(set(np.linspace(0, n - 1, num=min(sample_frames, n)).round().astype(int).tolist()))


#: What can go wrong reading a matte frame (the readers raise FormatError; a short .mat or video
#: may surface as one of the others).
_READ_ERRORS = (FormatError, OSError, ValueError, IndexError, KeyError)


def _reprojection(rep: SequenceReport, views: Sequence[tuple[str, Camera, Any]], joints: np.ndarray,
                  frames: Sequence[int], *, damaged: bool = False) -> None:  # fmt: skip
    """The reprojection check of either layout: the fraction of the GT ``joints`` (N, J, 3) mm that
    project into each camera's image and land on foreground (matte >= 128) over ``frames``.
    ``views``: (stream key, camera at the mattes' size, matte source with ``read(i)``).

    Per camera: an error below ``reproj_min_fraction`` (the calibration, the axes, the units or
    the mattes do not belong to the poses: volumes carved from them would miss the body), a
    warning when no joint projects into the image, an error when a sample frame cannot be read.
    ``damaged``: a trial whose ground truth is known to be damaged (Human3.6M's
    ``DAMAGED_SEQUENCES``, kept by the reader as the paper keeps them): a low fraction is a
    warning saying so, and the trial stays usable (convert converts it; evaluation decides).
    Fills ``metrics["reprojection"]`` (per camera: ``on_foreground``, ``joints_in_image``,
    ``frames``) and ``metrics["reprojection_min"]`` (NaN when no camera saw a joint)."""
    th = THRESHOLDS
    per_cam: dict[str, Any] = {}
    for key, cam, src in views:
        on = seen = 0
        try:
            for i in frames:
                m = src.read(int(i))
                px, vis = cam.pixels(joints[i])
                seen += int(vis.sum())
                if vis.any():
                    on += int((m[px[vis, 1], px[vis, 0]] >= 128).sum())
        except _READ_ERRORS as exc:
            rep.add("error", "unreadable", f"{key}: cannot read sample frames ({exc})", stream=key)
            continue
        frac = on / seen if seen else float("nan")
        per_cam[key] = {"on_foreground": frac, "joints_in_image": seen, "frames": len(frames)}
        if seen == 0:
            rep.add(
                "warning",
                "reprojection",
                f"{key}: no ground-truth joint projects into the image on {_count(len(frames), 'sample frame')} "
                "(camera or axes wrong?)",
                stream=key,
            )
        elif frac < th["reproj_min_fraction"]:
            why = (
                "expected of this trial's damaged ground truth"
                if damaged
                else "calibration, axes or units wrong, or the mattes of another trial?"
            )
            rep.add(
                "warning" if damaged else "error",
                "reprojection",
                f"{key}: only {frac:.0%} of the in-image GT joints land on foreground in the mattes ({why})",
                stream=key,
            )
    rep.metrics["reprojection"] = per_cam
    fr = [v["on_foreground"] for v in per_cam.values()]
    rep.metrics["reprojection_min"] = float(np.nanmin(fr)) if fr and np.any(np.isfinite(fr)) else float("nan")


def _check_reprojection(
    rep: SequenceReport, seq: TCSequence, joints: np.ndarray, sample_frames: int, skip: AbstractSet[int] = frozenset()
) -> None:
    """:func:`_reprojection` of a TotalCapture sequence, each camera scaled to its mattes' size
    (a size that is no uniform scale of the calibration's is an error)."""
    frames = _sample_frames(joints.shape[0], sample_frames)
    if not frames:
        return
    views = []
    for k, cam in enumerate(seq.cameras, start=1):
        key = f"cam{k}"
        if seq.paths.get(key) is None or k in skip:
            continue
        try:
            src = seq.matte_source(k)
            size = src.size
        except FormatError as exc:
            rep.add("error", "unreadable", f"{key}: {exc}", stream=key)
            continue
        pc = camera_for_image_size(cam, size)
        if pc is None:  # only for a size other than the calibration's
            rep.add(
                "error",
                "matte_size",
                f"{key}: mattes are {size[0]}x{size[1]} but the calibration says {cam.width}x{cam.height} "
                f"(not a uniform scale): {_rel(seq.root, seq.paths[key] or '')}",
                stream=key,
            )
            continue
        if tuple(size) != tuple(cam.image_size):
            rep.add(
                "info",
                "matte_size",
                f"{key}: mattes are {size[0]}x{size[1]}, calibration {cam.width}x{cam.height}: using the scaled camera",
                stream=key,
            )
        views.append((key, pc, src))
    _reprojection(rep, views, joints, frames)
    seq.close()


def _usable_ranges(joints: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) ranges of frames whose GT is present (not an all-zero Vicon dropout)."""
    good = np.any(joints != 0, axis=(1, 2)) & np.all(np.isfinite(joints), axis=(1, 2))
    out = []
    i, n = 0, len(good)
    while i < n:
        if not good[i]:
            i += 1
            continue
        j = i
        while j < n and good[j]:
            j += 1
        out.append((i, j))
        i = j
    return out


def _check_files(rep: SequenceReport, seq: TCSequence) -> bool:
    """Report missing files and cameras, each by the path it was looked for at (relative to the
    root: ``imu/s1/s1_walking2_Xsens.sensors not found``), and the matte sources of cameras the
    calibration does not hold (a warning ``unused_mattes``: they are ignored); False when a stream
    the other checks need is missing."""
    paths = seq.paths

    def expected(key: str) -> str:
        return _rel(seq.root, _expected_path(seq.root, rep.subject, rep.sequence, key))

    for key, desc in (
        ("sensors", "IMU .sensors file"),
        ("imu_ref", "calib_imu_ref.txt"),
        ("imu_bone", "calib_imu_bone.txt"),
        ("gt_pos", "gt_skel_gbl_pos.txt"),
    ):
        if paths.get(key) is None:
            rep.add("error", "missing_file", f"{expected(key)} not found ({desc})", stream=key)
    if paths.get("gt_ori") is None:
        rep.add("warning", "missing_file", f"{expected('gt_ori')} not found (no orientation checks)", stream="gt_ori")
    mdir = paths.get("mattes_dir")
    if mdir is None:
        rep.add("error", "missing_file", f"{expected('mattes_dir')} not found (the mattes folder)", stream="mattes")
        return not any(i.code == "missing_file" and i.severity == "error" and i.stream != "mattes" for i in rep.issues)
    where = _rel(seq.root, mdir)
    for k in range(1, len(seq.cameras) + 1):
        if paths.get(f"cam{k}") is None:
            rep.add(
                "error",
                "missing_camera",
                f"mattes of camera {k} missing (expected {where}/TC_S{rep.subject}_{rep.sequence}_cam{k}.mp4 "
                f"or a folder {where}/cam{k})",
                stream=f"cam{k}",
            )
    for k, found in sorted(_unused_mattes(mdir, rep.subject, rep.sequence, len(seq.cameras)).items()):
        rep.add(
            "warning",
            "unused_mattes",
            f"mattes of camera {k} ignored ({', '.join(_rel(seq.root, f) for f in found)}): the calibration "
            f"holds {_count(len(seq.cameras), 'camera')}",
            stream=f"cam{k}",
        )
    return not any(i.code == "missing_file" and i.severity == "error" and i.stream != "mattes" for i in rep.issues)


def _unused_mattes(mdir: Path, subject: int, sequence: str, num_cameras: int) -> dict[int, list[Path]]:
    """The matte sources in the mattes folder ``mdir`` of a sequence of cameras above
    ``num_cameras`` (named as :func:`~deepfuse.data.mattes.find_matte_source` takes them, case
    aside: a video ``TC_S{N}_{seq}_cam{K}.mp4``, a folder of that name or ``cam{K}``), by camera
    number K; the readers never open them."""
    stem = rf"tc_s{int(subject)}_{re.escape(sequence.lower())}_cam(\d+)"
    video, folder = re.compile(rf"^{stem}$"), re.compile(rf"^(?:{stem}|cam(\d+))$")
    found: dict[int, list[Path]] = {}
    for e in sorted(os.scandir(mdir), key=lambda e: e.name):
        name = e.name.lower()
        base, ext = os.path.splitext(name)
        m = video.match(base) if e.is_file() and ext in VIDEO_EXTENSIONS else folder.match(name) if e.is_dir() else None
        k = int(next(g for g in m.groups() if g is not None)) if m is not None else 0
        if k > num_cameras:
            found.setdefault(k, []).append(Path(e.path))
    return found


def _read_streams(rep: SequenceReport, seq: TCSequence) -> tuple[Any, Any, Any, set[int]]:
    """Read every stream separately so that one broken file does not hide the others; fills
    ``rep.frame_counts``. Returns (IMU data, GT positions, GT orientations, unreadable cameras)."""
    counts: dict[str, int] = {}
    imu_full = pos_full = ori_full = None
    try:
        imu_full = seq._load_imu()
        counts["imu"] = imu_full.num_frames
    except FormatError as exc:
        rep.add("error", "unreadable", str(exc), stream="imu")
    try:
        pos_full = seq._load_pos()
        counts["gt_pos"] = int(pos_full.shape[0])
    except FormatError as exc:
        rep.add("error", "unreadable", str(exc), stream="gt_pos")
    try:
        ori_full = seq._load_ori()
        if ori_full is not None:
            counts["gt_ori"] = int(ori_full.shape[0])
    except FormatError as exc:
        rep.add("error", "unreadable", str(exc), stream="gt_ori")
    broken: set[int] = set()
    for k in range(1, len(seq.cameras) + 1):
        cam_path = seq.paths.get(f"cam{k}")
        if cam_path is None:
            continue
        try:
            counts[f"cam{k}"] = seq.matte_source(k).num_frames
        except FormatError as exc:
            hint = "" if Path(cam_path).is_dir() else " (truncated or corrupt video?)"
            rep.add("error", "unreadable", f"cam{k}: {exc}{hint}", stream=f"cam{k}")
            broken.add(k)
    rep.frame_counts = counts
    return imu_full, pos_full, ori_full, broken


def diagnose_sequence(
    ds: TotalCapture,
    subject: int,
    sequence: str,
    *,
    sample_frames: int = 8,
    check_mattes: bool = True,
) -> SequenceReport:
    """Run every per-sequence check on one sequence; never raises on bad data (it reports it).
    Files are named relative to ``ds.root``."""
    rep = SequenceReport(int(subject), str(sequence).lower())
    _sequence_checks(rep, ds, sample_frames=sample_frames, check_mattes=check_mattes)
    _relative_messages(rep.issues, ds.root)
    return rep


def _sequence_checks(rep: SequenceReport, ds: TotalCapture, *, sample_frames: int, check_mattes: bool) -> None:
    """The checks of :func:`diagnose_sequence`, into ``rep``."""
    try:
        seq = ds.open(rep.subject, rep.sequence)
    except FormatError as exc:
        rep.add("error", "missing_file", str(exc))
        return
    if not _check_files(rep, seq):
        return
    imu_full, pos_full, ori_full, broken = _read_streams(rep, seq)
    if imu_full is None or pos_full is None:
        return
    n = min(rep.frame_counts.values())
    rep.num_frames = int(n)
    joints = pos_full[:n]
    joint_q = None if ori_full is None else ori_full[:n]
    imu = imu_full.truncated(n)
    _check_frame_counts(rep)
    rep.usable_ranges = _usable_ranges(joints)
    dropped = rep.num_frames - rep.num_usable_frames
    if dropped:
        rep.add("info", "gt_dropout", f"{_count(dropped, 'frame')} without ground truth (all-zero joints) excluded")
    if rep.num_frames == 0:
        rep.add("error", "empty", "no frames")
        return
    _check_units_axes(rep, joints)
    _check_gravity(rep, imu)
    if joint_q is not None:
        _gt_self_consistency(rep, joints, joint_q)
    if "units" not in rep.codes("error"):
        _check_orientations(rep, seq, imu, joints, joint_q)
        if check_mattes and seq.paths.get("mattes_dir") is not None:
            _check_reprojection(rep, seq, joints, sample_frames, skip=broken)


def check_imu(rep: SequenceReport, seq: TCSequence) -> None:
    """The IMU checks of :func:`diagnose_sequence` on every frame of an open TotalCapture
    sequence with ground truth, added to ``rep``: the gravity check (the accelerations at rest,
    rotated to the world, point down) and the orientation check (the bone orientations the IMUs
    give against the ground-truth bones, which finds quaternions stored in another order: codes
    ``gravity`` and ``quaternion_order``). ``deepfuse convert`` runs it before writing a
    sequence's shards."""
    imu = seq.imu_raw
    _check_gravity(rep, imu)
    _check_orientations(rep, seq, imu, seq.joints, seq.joint_quats)


def diagnose(
    root: str | os.PathLike,
    *,
    sequences: Sequence[tuple[int, str]] | None = None,
    sample_frames: int = 8,
    check_mattes: bool = True,
    exact_video_count: bool = False,
    expected_cameras: int | str | None = "layout",
    progress: bool = False,
) -> DoctorReport:
    """Check a TotalCapture-format tree. Returns a :class:`DoctorReport` (nothing is written).

    sequences : (subject, sequence) pairs (default: every one present)
    sample_frames : frames per sequence used for the reprojection check
    check_mattes : set False to skip decoding mattes (frame counts are still checked)
    exact_video_count : count video frames by demuxing instead of the container's index
    expected_cameras : the camera count to expect, a warning (``camera_count``) when the data
        hold another: ``"layout"`` (default) the layout's own, 8 for TotalCapture and the 4 per
        trial of a Human3.6M root; an int >= 1 that count on either layout; None no count check
        on TotalCapture (a Human3.6M root's calibration is still checked for its 4 cameras)
    """
    from .h36m_convert import detect_dataset

    wanted = _expected_cameras(expected_cameras)  # a str is "layout": the layout's own count
    if detect_dataset(root) == "h36m":
        return diagnose_h36m(root, sequences=sequences, sample_frames=sample_frames, check_mattes=check_mattes,
                             progress=progress, expected_cameras=None if isinstance(wanted, str) else wanted)  # fmt: skip
    count: int | None = TOTALCAPTURE_CAMERAS if isinstance(wanted, str) else wanted
    report = DoctorReport(str(Path(root)))
    try:
        ds = TotalCapture(root, exact_video_count=exact_video_count)
        cams = ds.cameras
    except FormatError as exc:
        report.issues.append(Issue("error", "calibration", str(exc)))
        _relative_messages(report.issues, root)
        return report
    issues, info = check_cameras(cams, count)
    report.issues.extend(issues)
    report.cameras = info
    pairs = list(ds.sequences() if sequences is None else [(int(s), str(q).lower()) for s, q in sequences])
    if not pairs:
        report.issues.append(_no_sequences_issue(sequences, ds.sequences()))
    report.issues.extend(_subject_folder_issues(ds.root, None if sequences is None else {s for s, _ in pairs}))
    _relative_messages(report.issues, ds.root)
    _check_each(report, pairs, progress,
                lambda s, q: diagnose_sequence(ds, s, q, sample_frames=sample_frames, check_mattes=check_mattes))  # fmt: skip
    train = [p for p in ds.split("train") if p in set(pairs)]
    report.bone_directions = pooled_bone_directions(report, train or None)
    return report


#: What makes an entry of a subject folder a sequence, per stream folder of a TotalCapture root
#: (the rules of :meth:`TotalCapture.sequences`; a sub-folder of ``imu/s2`` holding the IMU files,
#: which the reader also reads, counts too): the message of a folder without one.
_SUBJECT_FOLDERS = {
    "imu": "no s{n}_<sequence>_Xsens.sensors file",
    "gyro_mag": "no <Sequence>_Xsens_AuxFields.sensors file",
    "vicon": "no <sequence>/gt_skel_gbl_pos.txt",
    "mattes": "no <sequence> folder",
}


def _holds_sequence(stream: str, subject: int, entry: os.DirEntry) -> bool:
    """Whether ``entry`` of the ``stream`` folder of ``subject`` (``imu/s2/...``) is a sequence
    the reader takes (:data:`_SUBJECT_FOLDERS`)."""
    if stream == "mattes":
        return entry.is_dir()
    if stream == "vicon":
        return entry.is_dir() and find_ci(entry.path, "gt_skel_gbl_pos.txt", kind="file") is not None
    if entry.is_dir():
        return any(e.is_file() and _SENSORS_RE.match(e.name) for e in os.scandir(entry.path))
    m = _SENSORS_RE.match(entry.name)
    return m is not None and entry.is_file() and (m.group(1) is None or int(m.group(1)) == subject)


def _subject_folder_issues(root: Path, subjects: AbstractSet[int] | None) -> list[Issue]:
    """A warning ``empty_folder`` of the subject for every subject folder of ``imu/``,
    ``gyro_mag/``, ``vicon/`` and ``mattes/`` (``imu/s2``, ``vicon/S2``) that gives the reader no
    sequence (:data:`_SUBJECT_FOLDERS`): ``imu/s2 is empty: no sequence found``, or, when it holds
    other entries, which it holds (they are ignored). ``subjects``: only those (None: every one),
    so that a selection leaves the other subjects' folders out. Hidden entries do not count."""
    out = []
    for stream, expect in _SUBJECT_FOLDERS.items():
        for subject, folder in _subject_dirs(find_ci(root, stream, kind="dir")).items():
            if subjects is not None and subject not in subjects:
                continue
            entries = sorted((e for e in os.scandir(folder) if not e.name.startswith(".")), key=lambda e: e.name)
            if any(_holds_sequence(stream, subject, e) for e in entries):
                continue
            where = _rel(root, folder)
            if not entries:
                msg = f"{where} is empty: no sequence found"
            else:
                names = ", ".join(e.name for e in entries[:3]) + (", ..." if len(entries) > 3 else "")
                msg = (f"{where} holds no sequence ({expect.format(n=subject)}): "
                       f"{_count(len(entries), 'entry', 'entries')} ignored ({names})")  # fmt: skip
            out.append(Issue("warning", "empty_folder", msg, subject=subject, stream=stream))
    return out


def _expected_cameras(value: Any) -> int | str | None:
    """``expected_cameras`` of :func:`diagnose` checked: ``"layout"``, None or an int >= 1
    (DTypeError / ArgumentError naming it)."""
    if value is None or (isinstance(value, str) and value == "layout"):
        return value
    if isinstance(value, str):
        raise ArgumentError(f"expected_cameras: expected an integer >= 1, 'layout' or None, got {value!r}")
    from .._validate import check_int

    return check_int(value, "expected_cameras", 1)


def _check_each(report: DoctorReport, pairs: Sequence[tuple[int, str]], progress: bool,
                check: Callable[[int, str], SequenceReport]) -> None:  # fmt: skip
    """``check(subject, sequence)`` of every pair into ``report.sequences`` (a tqdm bar when
    ``progress``); a check that fails unexpectedly is reported as an internal error of that
    sequence and the others still run (Ctrl-C still stops)."""
    it: Iterable = pairs
    if progress:
        from tqdm import tqdm

        it = tqdm(pairs, desc="doctor", unit="seq", file=sys.stderr)
    for s, q in it:
        try:
            report.sequences.append(check(s, q))
        except KeyboardInterrupt:
            raise
        except ModuleNotFoundError as exc:
            from ..cli import EXTRAS

            if (exc.name or "").split(".")[0] in EXTRAS:  # not the data's fault: the command line's install hint
                raise
            _internal(report, s, q, exc)
        except Exception as exc:  # a bug or unforeseen data: report it, keep going
            _internal(report, s, q, exc)


def _internal(report: DoctorReport, s: int, q: str, exc: Exception) -> None:
    """Reports the unexpected failure ``exc`` of the check of S``s`` ``q`` as an internal error
    of that sequence (logged with its traceback)."""
    log.error("doctor: S%s %s failed", s, q, exc_info=exc)
    rep = SequenceReport(s, q)
    rep.add("error", "internal", f"check failed: {type(exc).__name__}: {exc}")
    report.sequences.append(rep)


def write_manifest(report: DoctorReport, path: str | os.PathLike) -> Path:
    """Write the report as JSON atomically (temporary file in the same folder + ``os.replace``)."""
    path = Path(path)
    atomic_write_json(path, report.to_dict(), indent=2, allow_nan=False, default=_jsonable)
    return path


def _bone_direction_lines(est: dict | None) -> list[str]:
    """The pooled o_b table and its residual angle per bone, one line per IMU."""
    if not est:
        return []
    lines = ["", f"IMU bone directions o_b from {_count(est['num_frames'], 'frame')} of {', '.join(est['sequences'])} "
             "(residual: angle between R(q_b) o_b and the GT bone, deg):"]  # fmt: skip
    for name, b in est["bones"].items():
        o = ", ".join(f"{v:+.3f}" for v in b["o_b"])
        if b["estimated"]:
            lines.append(
                f"  {name:<9} o_b ({o})  residual {b['residual_mean_deg']:.2f} mean, {b['residual_p95_deg']:.2f} p95"
            )
        else:
            lines.append(f"  {name:<9} o_b ({o})  (table default: no end joint)")
    return lines


def format_report(report: DoctorReport, *, verbose: bool = False) -> str:
    """Human-readable table of the report."""
    lines = [f"deepfuse doctor: {report.root}"]
    if report.cameras:
        hs = ", ".join(f"{c['name']} z={c['center_mm'][2] / 1000:.2f}m" for c in report.cameras)
        lines.append(f"cameras ({len(report.cameras)}): {hs}")
    cols = (("sequence", 16), ("status", 8), ("frames", 7), ("usable fr", 9), ("min/max fr", 11),
            ("IMU-GT deg", 10), ("spread deg", 10), ("on-fg %", 7), ("stature mm", 10))  # fmt: skip
    head = " ".join(f"{n:<{w}}" if i < 2 else f"{n:>{w}}" for i, (n, w) in enumerate(cols))
    lines += ["", head, "-" * len(head)]
    for s in report.sequences:
        c = s.frame_counts
        rp = s.metrics.get("reprojection_min")
        vals = (
            f"S{s.subject} {s.sequence}",
            s.status.upper(),
            s.num_frames,
            s.num_usable_frames if report.usable(s) else 0,
            f"{min(c.values())}/{max(c.values())}" if c else "-",
            _fmt(s.metrics.get("ori_err_median")),
            _fmt(s.metrics.get("dir_spread_median")),
            _fmt(100 * rp, 0) if rp is not None and math.isfinite(rp) else "-",
            _fmt(s.metrics.get("stature_mm"), 0),
        )
        lines.append(" ".join(f"{v:<{w}}" if i < 2 else f"{v!s:>{w}}" for i, (v, (_, w)) in enumerate(zip(vals, cols))))
    if verbose:
        for s in report.sequences:
            per = s.metrics.get("ori_err_deg")
            if per:
                lines.append(f"\nS{s.subject} {s.sequence} IMU-vs-GT orientation error per sensor (deg, median):")
                lines.append("  " + "  ".join(f"{k} {v:.1f}" for k, v in per.items()))
            rp = s.metrics.get("reprojection")
            if rp:
                lines.append(f"S{s.subject} {s.sequence} joints on foreground per camera:")
                lines.append(
                    "  "
                    + "  ".join(
                        f"{k} {100 * v['on_foreground']:.0f}%" if math.isfinite(v["on_foreground"]) else f"{k} -"
                        for k, v in rp.items()
                    )
                )
    lines += _bone_direction_lines(report.bone_directions)
    shown = [i for i in report.all_issues() if verbose or i.severity != "info"]
    if shown:
        lines += ["", "issues:"]
        for i in shown:
            where = (
                "" if i.subject is None else f"S{i.subject}: " if i.sequence is None else f"S{i.subject} {i.sequence}: "
            )
            lines.append(f"  [{i.severity.upper():<7}] {i.code:<20} {where}{i.message}")
    n_err, n_warn = report.count("error"), report.count("warning")
    usable = sum(1 for s in report.sequences if report.usable(s))
    lines += ["", f"{_count(len(report.sequences), 'sequence')}, {usable} usable, {_count(n_err, 'error')}, "
              f"{_count(n_warn, 'warning')}"]  # fmt: skip
    return "\n".join(lines)


def _no_sequences_issue(selection: Any, available: Sequence[tuple[int, str]], layout: str | None = None) -> Issue:
    """The error of a run with nothing to check: the selection matched nothing (listing what
    the tree holds), or the tree holds no sequence at all."""
    if selection is not None and available:
        have = ", ".join(f"S{s} {q}" for s, q in sorted(available)[:12]) + (", ..." if len(available) > 12 else "")
        return Issue("error", "no_sequences", f"the selection (--subjects / --sequences) matches no sequence; "
                     f"the tree has {len(available)}: {have}")  # fmt: skip
    return Issue(
        "error", "no_sequences", f"no sequence found (expected {layout or 'imu/, vicon/ and mattes/ folders'})"
    )


#: How the Human3.6M reader's messages about one trial begin: ``S9 Greeting:``, ``S9/Greeting:``
#: and ``S9/Greeting (Greeting-2):`` (its label followed by the canonical name).
_READER_LABELS = ((" ", ":"), ("/", ":"), ("/", " ("))


def diagnose_h36m(
    root: str | os.PathLike,
    *,
    sequences: Sequence[tuple[int, str]] | None = None,
    sample_frames: int = 8,
    check_mattes: bool = True,
    calibration: str | os.PathLike | None = None,
    progress: bool = False,
    expected_cameras: int | None = None,
) -> DoctorReport:
    """Check a Human3.6M root (what :func:`diagnose` runs on one): the calibration (readable,
    four plausible cameras per subject; an ``expected_cameras`` other than 4 is a ``camera_count``
    warning that the root has 4 cameras per trial; None: no such check), and per trial its pose
    file (readable, finite, in mm), each camera's mattes (openable; first and last frame decodable), the frame counts of the
    streams and, on ``sample_frames`` frames, the fraction of joints projecting onto foreground
    (:func:`_check_frame_counts`, :func:`_check_units` and :func:`_reprojection`, the checks of a
    TotalCapture sequence).
    There are no IMUs, so the IMU checks of TotalCapture do not apply. ``sequences`` are
    (subject, name) pairs, names matched case-insensitively."""
    from .h36m import CAMERA_IDS
    from .h36m_convert import H36MSource

    report = DoctorReport(str(Path(root)))
    try:
        src = H36MSource(root, calibration=calibration, quiet=True)
    except (FormatError, OSError) as exc:
        report.issues.append(Issue("error", "calibration", f"Human3.6M root: {exc}"))
        _relative_messages(report.issues, root)
        return report
    if expected_cameras is not None and int(expected_cameras) != len(CAMERA_IDS):
        report.issues.append(Issue("warning", "camera_count", f"a Human3.6M root has {len(CAMERA_IDS)} cameras per "
                                   f"trial ({', '.join(CAMERA_IDS)}), expected {int(expected_cameras)}"))  # fmt: skip
    available = src.sequences()
    for s in sorted({s for s, _ in available}):
        try:
            cams = src.cameras_of(s)
        except FormatError as exc:
            report.issues.append(Issue("error", "calibration", str(exc), subject=s))
            continue
        issues, info = check_cameras(cams, len(CAMERA_IDS))
        for i in issues:
            i.subject = s
        report.issues.extend(issues)
        report.cameras += [dict(c, subject=s) for c in info] if not report.cameras else []
    if sequences is None:
        pairs = list(available)
    else:
        by_key = {(s, q.lower()): (s, q) for s, q in available}
        pairs = [by_key.get((int(s), str(q).lower()), (int(s), str(q))) for s, q in sequences]
    if not pairs:
        report.issues.append(_no_sequences_issue(sequences, available, "S1/MyPoseFeatures/D3_Positions/*.cdf"))
    _check_each(report, pairs, progress, lambda s, q: _diagnose_h36m_trial(src, s, q, sample_frames, check_mattes))
    for m in src.ds.issues:  # the reader's other findings (damaged trials, ...)
        # "S9/Greeting: ...", or "S9/Greeting (Greeting-2): damaged ground truth" (the reader's
        # label, then the canonical name)
        reps = [r for r in report.sequences if _is_about_trial(m, r.subject, r.sequence)]
        if "missing camera" in m and reps:  # reported per trial above
            continue
        for rep in reps:
            rep.add("warning", "reader", m)
        if not reps and (sequences is None or _is_selected(m, pairs)):
            report.issues.append(Issue("warning", "reader", m))
    _relative_messages(report.all_issues(), root)
    return report


def _is_about_trial(message: str, subject: int, name: str) -> bool:
    """Whether a Human3.6M reader message is about trial ``(subject, name)`` (names matched
    case-insensitively, as the selection is)."""
    m = message.lower()
    return m.startswith(tuple(f"s{subject}{sep}{name.lower()}{end}" for sep, end in _READER_LABELS))


def _is_selected(message: str, pairs: Sequence[tuple[int, str]]) -> bool:
    """Whether a reader message that no checked trial took is kept under a selection: one about
    a trial (``S9/Waiting: ...``) only when that trial is selected, one about a subject
    (``S2: calibration is unreliable``) when one of its trials is, any other one always."""
    subjects = {int(s) for s, _ in pairs}
    head = message.split(":", 1)[0].split("/", 1)[0].split(" ", 1)[0]
    if len(head) < 2 or head[0] != "S" or not head[1:].isdigit():
        return True  # about no subject or trial
    subject = int(head[1:])
    if message.startswith(f"{head}:"):
        return subject in subjects
    return any(_is_about_trial(message, s, q) for s, q in pairs if int(s) == subject)


def _diagnose_h36m_trial(src: Any, subject: int, name: str, sample_frames: int, check_mattes: bool) -> SequenceReport:
    """Per-trial checks of :func:`diagnose_h36m`; never raises on bad data (it reports it)."""
    from .h36m import CAMERA_IDS, KNOWN_MISSING_CAMERAS, count_pose_frames

    rep = SequenceReport(int(subject), str(name))
    ds = src.ds
    try:
        seq = ds.sequence(subject, name)
    except (KeyError, FormatError) as exc:
        rep.add("error", "missing_file", f"no such trial ({exc})")
        return rep
    joints = None
    if seq.pose_path is None:
        rep.add("error", "missing_file", f"S{rep.subject}/MyPoseFeatures/D3_Positions/{seq.name}.cdf not found (no "
                "D3_Positions pose file)", stream="poses")  # fmt: skip
    else:
        try:
            rep.frame_counts["poses"] = count_pose_frames(seq.pose_path)
            joints = np.asarray(ds.poses(subject, seq.name), dtype=np.float64)
        except (FormatError, OSError, ValueError) as exc:
            rep.add("error", "unreadable", str(exc), stream="poses")
    sources = {}
    for k, cid in enumerate(CAMERA_IDS, start=1):
        if cid not in seq.matte_paths:
            why = seq.missing_cameras.get(cid, "no matte file")
            known = cid in KNOWN_MISSING_CAMERAS.get((seq.subject, seq.name), ())
            rep.add("info" if known else "warning", "missing_camera",
                    f"cam{k} ({cid}): no mattes ({why}); its channel is stored absent", stream=f"cam{k}")  # fmt: skip
            continue
        try:
            m = ds.mattes(subject, seq.name, cid)
            n = len(m)
            rep.frame_counts[f"cam{k}"] = int(n)
            if check_mattes and n:
                m.read(0)
                m.read(n - 1)
            sources[k] = m
        except (FormatError, OSError, ValueError, KeyError) as exc:
            rep.add("error", "unreadable", f"cam{k} ({cid}): {exc}", stream=f"cam{k}")
    counts = rep.frame_counts
    _check_frame_counts(rep)
    n = min(counts.values()) if counts else 0
    rep.num_frames = int(n)
    if joints is None or rep.codes("error"):
        return rep
    if n == 0:
        rep.add("error", "empty", "no frames")
        return rep
    joints = joints[:n]
    bad = ~np.all(np.isfinite(joints), axis=(1, 2))
    if bad.any():
        nb = int(bad.sum())
        rep.add("error", "non_finite", f"{_count(nb, 'frame')} of the pose file {'holds' if nb == 1 else 'hold'} NaN or "
                "infinity", stream="poses")  # fmt: skip
        return rep
    rep.usable_ranges = [(0, int(n))]
    if not _check_units(rep, joints, _H36M_SIZE_INDEX, "millimetres", "poses"):
        return rep
    if check_mattes and sources:
        cams = src.cameras_of(subject)
        views = [(f"cam{k}", cams[k - 1], m) for k, m in sources.items()]
        frames = _sample_frames(n, sample_frames)
        if frames:
            _reprojection(rep, views, joints, frames, damaged=bool(getattr(seq, "damaged", False)))
    return rep


# --- CLI ----------------------------------------------------------------------------------
def _selected_pairs(root: Path, subjects: Any, sequences: Any) -> list[tuple[int, str]] | None:
    """The (subject, sequence) pairs ``--subjects`` / ``--sequences`` select (None: all).

    ``sequences`` holds names (every selected subject) and (subject, name) pairs (the older
    ``S1:acting1`` form); a pair is kept as given, names are matched against the tree: lower-cased
    for TotalCapture, as ``deepfuse convert`` matches Human3.6M trials
    (:func:`deepfuse.data.h36m.normalize_sequence_name`: ``greeting-1`` selects ``"Greeting 1"``)."""
    if subjects is None and sequences is None:
        return None
    names = None if sequences is None else [q for q in sequences if isinstance(q, str)]
    pairs = [tuple(q) for q in (sequences or ()) if not isinstance(q, str)]
    if names or subjects is not None and not pairs:
        from .h36m_convert import H36MSource, detect_dataset

        h36m = detect_dataset(root) == "h36m"
        try:
            available = H36MSource(root, quiet=True).sequences() if h36m else TotalCapture(root).sequences()
        except FormatError:
            available = []
        from .h36m import normalize_sequence_name

        key = normalize_sequence_name if h36m else str.lower
        wanted = None if not names else {key(str(n)) for n in names}
        for s, q in sorted({(int(s), str(q) if h36m else str(q).lower()) for s, q in available}):
            if (subjects is None or s in subjects) and (wanted is None or key(q) in wanted):
                pairs.append((s, q))
    return sorted(set(pairs))


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``deepfuse doctor``, defined in :mod:`deepfuse._cli_args` (argparse only, so
    that ``--help`` imports nothing heavy)."""
    from .._cli_args import configure_doctor

    configure_doctor(parser)


def _manifest_target(args: argparse.Namespace, root: Path) -> Path | None:
    return None if args.manifest == "-" else Path(args.manifest) if args.manifest else root / MANIFEST_NAME


def _check_manifest_target(target: Path, *, default: bool) -> None:
    """:class:`~deepfuse.errors.OutputPathError` (exit 1) naming ``--manifest`` when the manifest
    cannot go to ``target``: a folder, a path below a file, a place where no file can be made
    (:func:`deepfuse._atomic.check_target`, a probe file made and removed at once). Checked
    before anything else runs or is printed, so that the diagnosis is not run for nothing."""
    from .._atomic import check_target

    try:
        check_target(target, "--manifest", writable=True)
    except OutputPathError as exc:
        if not default:
            raise
        hint = "pass --manifest PATH to write the manifest elsewhere, or --manifest - for none"
        raise OutputPathError(f"{str(exc).removeprefix('--manifest: ')}: {hint}") from None


def run_cli(args: argparse.Namespace) -> int:
    """Run ``deepfuse doctor`` from parsed arguments; returns the exit status.

    Exit status 0: no error found (``--strict``: no warning either); 1: errors found, ROOT is
    missing or no folder (:class:`~deepfuse.errors.MissingInputError` naming ``ROOT``), or the
    manifest cannot be written; 2 (an
    :class:`~deepfuse.errors.ArgumentError`, before anything is printed): a bad option value. The
    manifest goes where ``--manifest`` says (default ROOT/doctor_manifest.json) and nowhere else:
    a target that is a folder, below a file or not writable is an
    :class:`~deepfuse.errors.OutputPathError` naming it, found before anything is printed."""
    if args.manifest not in (None, "-"):
        _check_manifest_target(Path(args.manifest), default=False)
    root = Path(args.root)
    if not root.exists():
        raise MissingInputError(f"ROOT: {root}: dataset root folder not found")
    if not root.is_dir():
        raise MissingInputError(f"ROOT: {root}: a file, not a dataset root folder")
    target = _manifest_target(args, root)
    if args.manifest is None and target is not None:
        _check_manifest_target(target, default=True)
    report = diagnose(
        root,
        sequences=_selected_pairs(root, args.subjects, args.sequences),
        sample_frames=args.sample_frames,
        check_mattes=not args.no_mattes,
        exact_video_count=args.exact_count,
        expected_cameras="layout" if args.expect_cameras is None else args.expect_cameras,
        progress=not args.no_progress and sys.stderr.isatty(),
    )
    if args.json:
        print(json.dumps(report.to_dict(), indent=2, default=_jsonable))
    else:
        print(format_report(report, verbose=args.verbose))
    if target is not None:
        try:
            write_manifest(report, target)
        except OSError as exc:  # checked up front: a full disk, a folder changed meanwhile
            print(f"deepfuse doctor: error: cannot write the manifest {target}: {exc.strerror or exc}", file=sys.stderr)
            return 1
        if not args.json:
            print(f"manifest: {target}")
    if report.count("error") or (args.strict and report.count("warning")):
        return 1
    return 0
