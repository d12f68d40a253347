"""Human3.6M reader: cameras, silhouette mattes, 3D poses, evaluation protocols (docs/data.md).

Layout of a (licensed) Human3.6M copy under ``root``::

    root/S{n}/MyPoseFeatures/D3_Positions/{Seq}.cdf            variable "Pose", (1, N, 96), world mm
    root/S{n}/MySegmentsMat/ground_truth_bs/{Seq}.{cam}.mat    MATLAB v7.3 (HDF5), "Masks"
    root/S{n}/MySegmentsMat/ground_truth_bs/{Seq}.{cam}.mp4    (some copies) the same masks as gray video

``{Seq}`` is the original file name of a trial, e.g. ``"Directions"``, ``"Directions 1"``,
``"Sitting 2"``, ``"Photo 1"``, ``"WalkDog"`` (a space before the trial number, the number
sometimes missing); ``{cam}`` one of :data:`CAMERA_IDS`.

Calibration is not part of those folders. deepfuse ships the real one (MIT-licensed copies of
``camera-parameters.json`` and ``cameras.h5`` in ``deepfuse/data/h36m_calibration/``,
:data:`BUNDLED_CALIBRATION`); :class:`H36M` uses a file in the root if there is one, else that,
unless given another to :func:`load_cameras` or to :class:`H36M`. Human3.6M's world frame already is the library's (+z up, millimetres), so nothing is
converted. Cameras use the ``"h36m"`` distortion model, ``dist = (k1, k2, k3, p1, p2)``.

Conventions of this module:

* Subjects are integers (``1`` for ``S1``; every argument also accepts ``"S1"``, see
  :func:`deepfuse.sample.subject_id`); messages and folder names spell them ``S1``.
* :meth:`H36M.record` returns a :class:`deepfuse.sample.Sample` (``dataset="h36m"``, the 17
  joints in ``joints``, the 32 raw ones in ``joints_raw``; the 14 of the authors' scripts are
  :func:`deepfuse.skeleton.h36m_joints14` of either).
* Mattes are read through :mod:`deepfuse.data.mattes` (``.mat`` and video alike) and come back
  as ``(H, W)`` ``uint8`` with foreground 255 (MATLAB ``logical`` masks, stored as 0/1, are
  scaled by 255 so the library threshold of 128 applies). Cameras 54138969 and 60457274 are
  1000 x 1002 (W x H), the other two 1000 x 1000.
* Frames are 0-based. Poses and mattes are aligned at the start and truncated to the shortest;
  every mismatch is reported in :attr:`H36M.issues`.
* Protocol strides are taken per sequence from frame 0 (frames 0, 64, 128, ... for testing;
  0, 5, 10, ... for training).
* Sequence names are the original file names. The literature names trials by metadata.xml's
  numbering ("Greeting-2"), which does not follow the file names; every lookup accepts either
  spelling for the sequences that matter (:data:`DAMAGED_SEQUENCES`, S11 "Directions-2"), and
  ``-``/``_``/space and ``Photo``/``TakingPhoto``, ``WalkDog``/``WalkingDog`` interchangeably.
* Damaged sequences (S9 "Greeting" = Greeting-2, "SittingDown 1" = SittingDown-2,
  "Waiting 1" = Waiting-1) are kept by default, as the DeepFuse paper's Table 2 keeps them;
  ``exclude_damaged=True`` leaves them out of both splits.
* S11 "Directions" (= Directions-2) has no usable camera 54138969: by default its records carry
  all four cameras with ``camera_mask`` False (and an all-zero matte) for the absent one
  (``missing_camera="mask"``); ``"skip_camera"`` gives records of the other three cameras,
  ``"skip_sequence"`` drops the sequence, ``"error"`` refuses. Either way it is listed in
  :attr:`H36M.issues`.
* Actions are the canonical names of :data:`deepfuse.skeleton.H36M_ACTIONS` (``"Photo 1"`` is
  ``"TakingPhoto"``), from :func:`deepfuse.skeleton.action_of`.
"""

from __future__ import annotations

import json
import logging
import os
import re
import warnings
from collections import OrderedDict
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._validate import as_index, as_path
from ..errors import ArgumentError, DeepfuseError, FormatError, FrameIndexError, UnknownKeyError
from ..geometry import Camera
from ..sample import Sample, partial_flags, subject_id, subject_label
from ..skeleton import H36M_14, H36M_17, H36M_ACTIONS, H36M_NUM_JOINTS_RAW, action_key, action_of, h36m_action
from .mattes import MatMattes, MatteSource, VideoMattes, open_mattes

__all__ = [
    "BUNDLED_CALIBRATION",
    "BUNDLED_CALIBRATION_DIR",
    "CAMERA_IDS",
    "IMAGE_SIZES",
    "SUBJECTS",
    "UNRELIABLE_SUBJECTS",
    "ACTIONS",
    "FPS",
    "TRAIN_STRIDE",
    "TEST_STRIDE",
    "DAMAGED_SEQUENCES",
    "KNOWN_MISSING_CAMERAS",
    "Protocol",
    "PROTOCOLS",
    "UnreliableCalibrationWarning",
    "load_cameras",
    "MatMattes",
    "VideoMattes",
    "open_mattes",
    "load_poses",
    "count_pose_frames",
    "select_joints",
    "action_of",
    "normalize_sequence_name",
    "H36MSequence",
    "H36M",
]

log = logging.getLogger(__name__)

# --- constants -----------------------------------------------------------------------------------
#: The four cameras, in the order of cameras.h5's camera1..camera4.
CAMERA_IDS: tuple[str, ...] = ("54138969", "55011271", "58860488", "60457274")
#: Image size (W, H) in pixels per camera id.
IMAGE_SIZES: dict[str, tuple[int, int]] = {
    "54138969": (1000, 1002),
    "55011271": (1000, 1000),
    "58860488": (1000, 1000),
    "60457274": (1000, 1002),
}
#: Subjects with public data and consistent calibration in both encodings (S1, S5-S9, S11).
SUBJECTS: tuple[int, ...] = (1, 5, 6, 7, 8, 9, 11)
#: Subjects whose calibration must not be relied on: S2-S4 disagree between the two encodings,
#: S10 is only in camera-parameters.json (nothing to check it against). None has public data.
UNRELIABLE_SUBJECTS: tuple[int, ...] = (2, 3, 4, 10)
#: The 15 actions by their canonical names (:data:`deepfuse.skeleton.H36M_ACTIONS`). File names use
#: "Photo", "WalkDog" for two of them.
ACTIONS: tuple[str, ...] = H36M_ACTIONS
#: Capture rate of poses and mattes, frames per second.
FPS = 50
#: Default frame stride of a protocol's training split: every 5th frame (at :data:`FPS`).
TRAIN_STRIDE = 5
#: Default frame stride of a protocol's test split: every 64th frame (at :data:`FPS`).
TEST_STRIDE = 64

#: Sequences with damaged ground truth, by original file name. The literature names them by the
#: trial numbering of Human3.6M's metadata.xml (as produced by h36m-fetch): S9 "Greeting-2",
#: "SittingDown-2", "Waiting-1". metadata.xml does not number trials by file name (the trial
#: without a number is sometimes trial 1, sometimes trial 2), so the aliases are spelled out here.
DAMAGED_SEQUENCES: dict[int, dict[str, str]] = {
    9: {"Greeting": "Greeting-2", "SittingDown 1": "SittingDown-2", "Waiting 1": "Waiting-1"},
}
#: Cameras known to be unusable for a sequence: (subject, original file name) -> camera ids.
#: S11 "Directions" (= "Directions-2" in metadata.xml numbering) has no valid 54138969 recording.
KNOWN_MISSING_CAMERAS: dict[tuple[int, str], tuple[str, ...]] = {(11, "Directions"): ("54138969",)}
#: Canonical (metadata.xml) names -> file names, for the sequences above (used to resolve user input).
_CANONICAL_TO_FILE: dict[tuple[int, str], str] = {
    (9, "greeting 2"): "Greeting",
    (9, "sittingdown 2"): "SittingDown 1",
    (9, "waiting 1"): "Waiting 1",
    (11, "directions 2"): "Directions",
}


@dataclass(frozen=True)
class Protocol:
    """An evaluation protocol: subjects (ints) per split, the error metric, frame strides."""

    name: str
    train: tuple[int, ...]
    test: tuple[int, ...]
    metric: str  # "pa_mpjpe" or "mpjpe"
    train_stride: int = TRAIN_STRIDE
    test_stride: int = TEST_STRIDE

    def subjects(self, split: str) -> tuple[int, ...]:
        """The subject ids of ``split``: ``"train"``/``"training"`` give :attr:`train`;
        ``"test"``, ``"testing"``, ``"val"``, ``"validation"``, ``"eval"`` give :attr:`test` (case
        and surrounding spaces ignored); another value raises ValueError."""
        s = _split_name(split)
        return self.train if s == "train" else self.test

    def stride(self, split: str) -> int:
        """Frame stride (every n-th frame, at 50 fps) of ``split``: :attr:`train_stride` or
        :attr:`test_stride`; ``split`` as for :meth:`subjects` (ValueError otherwise)."""
        return self.train_stride if _split_name(split) == "train" else self.test_stride


#: Protocol 1: train S1, S5-S9, test S11, PA-MPJPE. Protocol 2: train S1, S5-S8, test S9, S11, MPJPE.
PROTOCOLS: dict[int, Protocol] = {
    1: Protocol("protocol1", (1, 5, 6, 7, 8, 9), (11,), "pa_mpjpe"),
    2: Protocol("protocol2", (1, 5, 6, 7, 8), (9, 11), "mpjpe"),
}


class UnreliableCalibrationWarning(UserWarning):
    """Calibration of a subject without public data (S2, S3, S4, S10) was loaded."""


# --- small helpers -------------------------------------------------------------------------------
def _split_name(split: str) -> str:
    s = str(split).strip().lower()
    if s in ("train", "training"):
        return "train"
    if s in ("test", "testing", "val", "validation", "eval"):
        return "test"
    raise ArgumentError(f"split: expected 'train' or 'test', got {split!r}")


def _protocol(protocol: int | str | Protocol) -> Protocol:
    if isinstance(protocol, Protocol):
        return protocol
    m = re.fullmatch(r"\s*(?:p|protocol)?\s*[-_ #]?\s*([12])\s*", str(protocol).lower())
    if not m:
        raise ArgumentError(f"protocol: expected 1 or 2 (or a Protocol), got {protocol!r}")
    return PROTOCOLS[int(m.group(1))]


def normalize_sequence_name(name: str) -> str:
    """Comparison key of a sequence name: case-folded, ``-``/``_``/spaces collapsed to one space,
    action aliases unified (``Photo`` = ``TakingPhoto``, ``WalkDog`` = ``WalkingDog``,
    ``WalkingTogether`` = ``WalkTogether``). ``"Greeting-2"``, ``"greeting_2"`` and
    ``"Greeting 2"`` all give ``"greeting 2"``."""
    s = re.sub(r"[\s_\-]+", " ", str(name).strip()).lower()
    m = re.fullmatch(r"([a-z][a-z ]*?) ?(\d+)?", s)
    if not m:
        return s
    key = action_key(m.group(1))
    action = (h36m_action(key) or key).lower()
    return action if m.group(2) is None else f"{action} {int(m.group(2))}"


# --- cameras -------------------------------------------------------------------------------------
def _is_hdf5(path: Path) -> bool:
    try:
        import h5py

        return bool(h5py.is_hdf5(str(path)))
    except Exception:
        return False


def _camera(path: Path, where: str, K: Any, R: Any, t: Any, dist: Any, cam: str) -> Camera:
    try:
        return Camera(
            np.asarray(K, dtype=np.float64),
            np.asarray(R, dtype=np.float64),
            np.asarray(t, dtype=np.float64).reshape(-1),
            dist=np.asarray(dist, dtype=np.float64).reshape(-1),
            dist_model="h36m",
            image_size=IMAGE_SIZES[cam],
            name=cam,
        )
    except (DeepfuseError, ValueError, TypeError) as exc:
        raise FormatError(f"{where}: invalid camera ({exc})", path) from exc


def _array(path: Path, where: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as exc:
        raise FormatError(f"{where}: expected numbers of shape {shape}, got {value!r:.80}", path) from exc
    if arr.size != int(np.prod(shape)):
        raise FormatError(f"{where}: expected shape {shape}, got {arr.shape}", path)
    if not np.all(np.isfinite(arr)):
        raise FormatError(f"{where}: holds non-finite values", path)
    return arr.reshape(shape)


def _file_subject(path: Path, key: str) -> int:
    """Subject id of a calibration file's key (``"S1"``), FormatError naming the file if it is none."""
    try:
        return subject_id(key)
    except DeepfuseError:
        raise FormatError(f"extrinsics: subject key {key!r} is not like 'S1'", path) from None


def _json_type(value: Any) -> str:
    """How a JSON value reads in a message: its JSON type and (shortened) text."""
    kind = {dict: "an object", list: "an array", str: "a string", bool: "a boolean", type(None): "null"}.get(
        type(value), "a number"
    )
    return f"{kind} ({json.dumps(value)[:40]})" if not isinstance(value, dict) else kind


def _cameras_json(path: Path) -> dict[int, dict[str, Camera]]:
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise FormatError(f"not valid JSON ({exc.msg})", path, exc.lineno) from exc
    except UnicodeDecodeError as exc:
        raise FormatError("not a text (JSON) file", path) from exc
    if not isinstance(doc, dict) or "intrinsics" not in doc or "extrinsics" not in doc:
        raise FormatError("expected an object with 'intrinsics' and 'extrinsics'", path)
    intr, extr = doc["intrinsics"], doc["extrinsics"]
    for key, value in (("intrinsics", intr), ("extrinsics", extr)):
        if not isinstance(value, dict):
            raise FormatError(f"{key}: expected an object, got {_json_type(value)}", path)
    out: dict[int, dict[str, Camera]] = {}
    for subj, cams in extr.items():
        s = _file_subject(path, subj)
        if not isinstance(cams, dict):
            raise FormatError(f"extrinsics[{subj!r}]: expected an object of cameras, got {_json_type(cams)}", path)
        out[s] = {}
        for cam, e in cams.items():
            cam = str(cam)
            if cam not in IMAGE_SIZES:
                raise FormatError(f"extrinsics[{subj!r}]: unknown camera id {cam!r}", path)
            if cam not in intr:
                raise FormatError(f"intrinsics: no entry for camera {cam}", path)
            if not isinstance(intr[cam], dict):
                raise FormatError(f"intrinsics[{cam!r}]: expected an object, got {_json_type(intr[cam])}", path)
            if not isinstance(e, dict):
                raise FormatError(f"extrinsics[{subj!r}][{cam!r}]: expected an object, got {_json_type(e)}", path)
            try:
                K = _array(path, f"intrinsics[{cam}].calibration_matrix", intr[cam]["calibration_matrix"], (3, 3))
                d = _array(path, f"intrinsics[{cam}].distortion", intr[cam]["distortion"], (5,))
                R = _array(path, f"extrinsics[{subj}][{cam}].R", e["R"], (3, 3))
                t = _array(path, f"extrinsics[{subj}][{cam}].t", e["t"], (3,))
            except (KeyError, TypeError) as exc:
                raise FormatError(f"camera {subj}/{cam}: missing field {exc}", path) from exc
            # json: [k1, k2, p1, p2, k3] -> h36m model (k1, k2, k3, p1, p2)
            dist = (d[0], d[1], d[4], d[2], d[3])
            out[s][cam] = _camera(path, f"{subj}/{cam}", K, R, t, dist, cam)
    return out


def _cameras_h5(path: Path) -> dict[int, dict[str, Camera]]:
    import h5py

    out: dict[int, dict[str, Camera]] = {}
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise FormatError(f"cannot open as HDF5 ({exc})", path) from exc
    with f:
        for key in f:
            m = re.fullmatch(r"subject(\d+)", key)
            if not m or not isinstance(f[key], h5py.Group):
                continue
            s = int(m.group(1))
            out[s] = {}
            for ck in sorted(f[key]):
                g = f[key][ck]
                where = f"{key}/{ck}"
                if not isinstance(g, h5py.Group) or not re.fullmatch(r"camera\d+", ck):
                    continue
                try:
                    raw = {n: g[n][()] for n in ("R", "T", "f", "c", "k", "p", "Name")}
                except KeyError as exc:
                    raise FormatError(f"{where}: missing dataset {exc}", path) from exc
                name_codes = np.asarray(raw["Name"]).reshape(-1)
                try:
                    cam = "".join(chr(int(v)) for v in name_codes)
                except (TypeError, ValueError, OverflowError) as exc:
                    raise FormatError(f"{where}/Name: expected character codes, got {name_codes!r:.80}", path) from exc
                if cam not in IMAGE_SIZES:
                    raise FormatError(f"{where}/Name: unknown camera id {cam!r}", path)
                R = _array(path, f"{where}/R", raw["R"], (3, 3)).T  # stored transposed
                T = _array(path, f"{where}/T", raw["T"], (3,))  # camera centre, mm
                fx, fy = _array(path, f"{where}/f", raw["f"], (2,))
                cx, cy = _array(path, f"{where}/c", raw["c"], (2,))
                k = _array(path, f"{where}/k", raw["k"], (3,))
                p = _array(path, f"{where}/p", raw["p"], (2,))
                K = [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]
                out[s][cam] = _camera(path, where, K, R, -R @ T, (*k, *p), cam)
    return out


def load_cameras(
    path: str | os.PathLike,
    subjects: Iterable[str | int] | None = None,
    *,
    include_unreliable: bool = False,
) -> dict[int, dict[str, Camera]]:
    """Human3.6M calibration from ``camera-parameters.json`` or ``cameras.h5``.

    Parameters
    ----------
    path : path of either file (the format is detected from the content, not the suffix).
    subjects : subjects to return (``"S1"``, ``"s1"``, ``1`` all work). ``None``: every subject in
        the file with public data (:data:`SUBJECTS`), plus :data:`UNRELIABLE_SUBJECTS` if
        ``include_unreliable``. Asking for an unreliable subject emits an
        :class:`UnreliableCalibrationWarning`.

    Returns
    -------
    ``{subject (int): {camera id: Camera}}``, subjects in increasing order, cameras in :data:`CAMERA_IDS` order, each with
    ``K`` (pixels), ``R`` world-to-camera, ``t`` mm (``x_cam = R X + t``), ``dist_model="h36m"``,
    ``dist = (k1, k2, k3, p1, p2)``, ``image_size`` from :data:`IMAGE_SIZES` and ``name`` = id.

    Raises
    ------
    FormatError : the file is missing, malformed, or lacks a requested subject.
    """
    p = Path(path)
    if not p.is_file():
        raise FormatError("calibration file not found", p)
    allcams = _cameras_h5(p) if _is_hdf5(p) else _cameras_json(p)
    if subjects is None:
        want = [s for s in allcams if s in SUBJECTS or (include_unreliable and s in UNRELIABLE_SUBJECTS)]
    else:
        want = [subject_id(s) for s in subjects]
    out: dict[int, dict[str, Camera]] = {}
    bad = [subject_label(s) for s in want if s in UNRELIABLE_SUBJECTS]
    if bad:
        warnings.warn(
            f"{p}: calibration of {', '.join(bad)} is unreliable (S2-S4 disagree between "
            "camera-parameters.json and cameras.h5, S10 is in one file only, none has public data)",
            UnreliableCalibrationWarning,
            stacklevel=2,
        )
    for s in sorted(want):
        if s not in allcams:
            have = [subject_label(x) for x in sorted(allcams)]
            raise FormatError(f"no calibration for subject {subject_label(s)} (file has {have})", p)
        cams = allcams[s]
        missing = [c for c in CAMERA_IDS if c not in cams]
        if missing:
            raise FormatError(f"subject {subject_label(s)}: no calibration for camera(s) {missing}", p)
        out[s] = {c: cams[c] for c in CAMERA_IDS}
    return out


# --- poses ---------------------------------------------------------------------------------------
def load_poses(path: str | os.PathLike) -> np.ndarray:
    """3D joint positions from a ``D3_Positions/{Seq}.cdf``.

    Returns (N, 32, 3) float64, world mm (Human3.6M's world is already +z up). The file's variable
    ``Pose`` is (1, N, 96) (one record of N x 96; (N, 96) is accepted too), 96 = 32 joints x (x, y, z).

    Raises FormatError naming the file if it is missing, not a CDF, lacks ``Pose``, has another
    shape, or holds non-finite values.
    """
    import cdflib

    p = Path(path)
    if not p.is_file():
        raise FormatError("pose file not found", p)
    try:
        cdf = cdflib.CDF(str(p))
    except Exception as exc:  # cdflib raises bare OSError/ValueError/struct errors on garbage
        raise FormatError(f"not a readable CDF file ({type(exc).__name__}: {exc})", p) from exc
    try:
        info = cdf.cdf_info()
        names = list(info.zVariables) + list(info.rVariables)
        if "Pose" not in names:
            raise FormatError(f"no variable 'Pose' (file has {names})", p)
        raw = cdf.varget("Pose")
    except FormatError:
        raise
    except Exception as exc:
        raise FormatError(f"cannot read variable 'Pose' ({type(exc).__name__}: {exc})", p) from exc
    finally:
        close = getattr(cdf, "close", None)
        if close is not None:
            try:
                close()
            except Exception:  # pragma: no cover
                pass
    arr = np.asarray(raw)
    if arr.dtype == object or not np.issubdtype(arr.dtype, np.number):
        raise FormatError(f"'Pose': expected numbers, got dtype {arr.dtype}", p)
    shape = arr.shape
    while arr.ndim > 2 and arr.shape[0] == 1:
        arr = arr[0]
    if arr.ndim != 2 or arr.shape[1] != 3 * H36M_NUM_JOINTS_RAW:
        raise FormatError(f"'Pose': expected shape (1, N, {3 * H36M_NUM_JOINTS_RAW}), got {shape}", p)
    out = arr.astype(np.float64).reshape(arr.shape[0], H36M_NUM_JOINTS_RAW, 3)
    if not np.all(np.isfinite(out)):
        bad = int(np.argwhere(~np.isfinite(out))[0][0])
        raise FormatError(f"'Pose': non-finite value in frame {bad}", p)
    return out


def count_pose_frames(path: str | os.PathLike) -> int:
    """Number of frames N of a ``D3_Positions`` CDF, read from the variable's header (the data are
    only loaded, and checked, when the header is not the usual one record of N x 96)."""
    import cdflib

    p = Path(path)
    if not p.is_file():
        raise FormatError("pose file not found", p)
    try:
        cdf = cdflib.CDF(str(p))
        inq = cdf.varinq("Pose")
        dims, last = list(inq.Dim_Sizes), int(inq.Last_Rec)
    except Exception:
        return int(load_poses(p).shape[0])  # raises the precise FormatError
    if len(dims) == 2 and dims[1] == 3 * H36M_NUM_JOINTS_RAW and last == 0:
        return int(dims[0])
    return int(load_poses(p).shape[0])


def select_joints(joints: np.ndarray, subset: int | str = 17) -> np.ndarray:
    """(..., 32, 3) -> (..., 17, 3) (``subset=17``, :data:`deepfuse.skeleton.H36M_17`) or
    (..., 14, 3) (``subset=14``, the authors' :data:`deepfuse.skeleton.H36M_14`); 32 returns a copy."""
    a = np.asarray(joints)
    if a.ndim < 2 or a.shape[-2:] != (H36M_NUM_JOINTS_RAW, 3):
        raise ArgumentError(f"joints: expected shape (..., {H36M_NUM_JOINTS_RAW}, 3), got {a.shape}")
    s = str(subset)
    if s == "17":
        return a[..., list(H36M_17), :]
    if s == "14":
        return a[..., list(H36M_14), :]
    if s == "32":
        return a.copy()
    raise ArgumentError(f"subset: expected 17, 14 or 32, got {subset!r}")


# --- the dataset ---------------------------------------------------------------------------------
@dataclass
class H36MSequence:
    """One trial of one subject found on disk.

    ``subject`` is the subject id (``11`` for S11), ``name`` the original file name
    (``"Greeting 1"``), ``action`` the canonical action (``"Greeting"``; ``"TakingPhoto"`` for
    ``"Photo 1"``), ``cameras`` the ids whose mattes are read (present, not known-bad, calibrated,
    in :data:`CAMERA_IDS` order), ``missing_cameras`` those left out and why.
    """

    subject: int
    name: str
    pose_path: Path | None  # None: no D3_Positions file (``H36M(require_poses=False)``), no ground truth
    matte_paths: dict[str, Path]
    cameras: tuple[str, ...]
    missing_cameras: dict[str, str] = field(default_factory=dict)
    damaged: bool = False
    canonical_name: str | None = None

    @property
    def action(self) -> str:
        """The canonical action of the trial (:func:`deepfuse.skeleton.action_of` of
        :attr:`name`): ``"Greeting 1"`` -> ``"Greeting"``, ``"Photo 1"`` -> ``"TakingPhoto"``."""
        return action_of(self.name, "h36m")

    @property
    def key(self) -> tuple[int, str]:
        """``(subject, name)``, e.g. ``(11, "Greeting 1")``: the trial's identity."""
        return (self.subject, self.name)

    @property
    def label(self) -> str:
        """``"S11/Directions"``, for messages."""
        return f"{subject_label(self.subject)}/{self.name}"


#: Folder of the real Human3.6M calibration shipped with deepfuse (``camera-parameters.json``,
#: ``cameras.h5``, their MIT licences and a README).
BUNDLED_CALIBRATION_DIR: Path = Path(__file__).resolve().with_name("h36m_calibration")
#: The bundled calibration file :class:`H36M` reads when none is given or found in the root.
BUNDLED_CALIBRATION: Path = BUNDLED_CALIBRATION_DIR / "camera-parameters.json"


def _find_cameras_file(root: Path) -> Path | None:
    for name in ("camera-parameters.json", "cameras.h5", "metadata/camera-parameters.json", "metadata/cameras.h5"):
        if (root / name).is_file():
            return root / name
    return None


_MATTE_RE = re.compile(r"(.+)\.(\d{8})\.(mat|mp4)", flags=re.IGNORECASE)


def _matte_files(matte_dir: Path) -> dict[str, dict[str, dict[str, Path]]]:
    """``{sequence file name: {camera id: {"mat" | "mp4": path}}}`` of a ground_truth_bs folder."""
    out: dict[str, dict[str, dict[str, Path]]] = {}
    for p in matte_dir.iterdir():
        m = _MATTE_RE.fullmatch(p.name)
        if m and p.is_file():
            out.setdefault(m.group(1), {}).setdefault(m.group(2), {})[m.group(3).lower()] = p
    return out


class H36M:
    """A Human3.6M copy on disk: its sequences, protocol frame lists and per-frame samples.

    Parameters
    ----------
    root : folder holding ``S1``, ``S5``, ... (see the module docstring for the layout).
    cameras : calibration: a path to ``camera-parameters.json`` / ``cameras.h5``, or the dict
        :func:`load_cameras` returns (keys in any subject spelling). ``None``: either file in
        ``root`` if there is one, else the bundled real calibration (:data:`BUNDLED_CALIBRATION`).
    subjects : restrict to these subjects (``1``, ``"S1"``; default: every ``S{n}`` folder in ``root``).
    matte_format : ``"auto"`` (``.mat`` where present, else ``.mp4``), ``"mat"`` or ``"mp4"``.
    missing_camera : what to do with a sequence lacking a camera's mattes (S11 Directions has no
        valid 54138969 recording): ``"mask"`` (samples carry all calibrated cameras, the absent
        one with ``camera_mask`` False and an all-zero matte), ``"skip_camera"`` (samples have the
        other K-1 cameras), ``"skip_sequence"`` (left out of :meth:`frames`), or ``"error"``
        (raise FormatError).
    drop_known_bad_cameras : treat :data:`KNOWN_MISSING_CAMERAS` as missing even if a file is there.
    exclude_damaged : default for :meth:`frames`: leave out :data:`DAMAGED_SEQUENCES` (default
        False: they are in the paper's per-action table).
    extra_exclude : more sequences to leave out, as ``"S9/Greeting-2"``-style strings or
        ``(subject, name)`` pairs; names are matched tolerantly (:func:`normalize_sequence_name`,
        and the metadata.xml trial numbering of the known sequences).
    check_shapes : check each matte's (H, W) against its camera's image size.
    max_open_files : matte files kept open at once (least recently used are closed).
    pose_cache : sequences whose (N, 32, 3) poses are kept in memory (least recently used dropped).
    require_poses : True (default): a trial without a ``D3_Positions`` file is skipped. False
        (prediction without ground truth): it is kept with ``pose_path=None``; its records have
        ``joints=None`` and :meth:`poses` raises :class:`~deepfuse.errors.FormatError`.

    Everything found (missing cameras, damaged sequences, sequences without poses, frame-count
    mismatches once lengths are computed) is listed in :attr:`issues` and logged.
    """

    MISSING_CAMERA_POLICIES = ("mask", "skip_camera", "skip_sequence", "error")

    def __init__(
        self,
        root: str | os.PathLike,
        cameras: str | os.PathLike | Mapping[Any, Mapping[str, Camera]] | None = None,
        *,
        subjects: Iterable[str | int] | None = None,
        matte_format: str = "auto",
        missing_camera: str = "mask",
        drop_known_bad_cameras: bool = True,
        exclude_damaged: bool = False,
        extra_exclude: Iterable[str | tuple[Any, str]] = (),
        check_shapes: bool = True,
        max_open_files: int = 32,
        pose_cache: int = 64,
        require_poses: bool = True,
    ) -> None:
        self.root = as_path(root, "root", "folder")
        self.require_poses = bool(require_poses)
        if not self.root.is_dir():
            raise FormatError("Human3.6M root folder not found", self.root)
        if matte_format not in ("auto", "mat", "mp4"):
            raise ArgumentError(f"matte_format: expected 'auto', 'mat' or 'mp4', got {matte_format!r}")
        if missing_camera not in self.MISSING_CAMERA_POLICIES:
            raise ArgumentError(
                f"missing_camera: expected one of {self.MISSING_CAMERA_POLICIES}, got {missing_camera!r}"
            )
        self.matte_format = matte_format
        self.missing_camera = missing_camera
        self.drop_known_bad_cameras = bool(drop_known_bad_cameras)
        self.exclude_damaged = bool(exclude_damaged)
        self.check_shapes = bool(check_shapes)
        self.max_open_files = max(1, int(max_open_files))
        self.pose_cache = max(1, int(pose_cache))
        self.issues: list[str] = []
        self.calibration: dict[int, dict[str, Camera]] = self._load_calibration(cameras)
        if subjects is None:
            subj = sorted(int(d.name[1:]) for d in self.root.iterdir() if d.is_dir() and re.fullmatch(r"S\d+", d.name))
        else:
            subj = [subject_id(s) for s in subjects]
        self.subjects: tuple[int, ...] = tuple(subj)
        for s in self.subjects:
            if s in UNRELIABLE_SUBJECTS:
                self._issue(f"{subject_label(s)}: calibration is unreliable (no public data for this subject)")
        self._exclude = {self._resolve_key(x) for x in extra_exclude}
        self.sequences: list[H36MSequence] = []
        for s in self.subjects:
            self.sequences.extend(self._scan_subject(s))
        self._by_key = {q.key: q for q in self.sequences}
        for key in sorted(self._exclude):
            if not any(self._matches(q.subject, q.name, {key}) for q in self.sequences):
                self._issue(f"extra_exclude {subject_label(key[0])}/{key[1]!r} matches no sequence on disk")
        self._lengths: dict[tuple[int, str], int] = {}
        self._readers: OrderedDict[Path, MatteSource] = OrderedDict()
        self._poses: OrderedDict[tuple[int, str], np.ndarray] = OrderedDict()

    def _load_calibration(self, cameras: Any) -> dict[int, dict[str, Camera]]:
        if cameras is None:
            cameras = _find_cameras_file(self.root)
            if cameras is None:
                log.info("H36M %s: no calibration in the root; using the bundled one (%s)", self.root,
                         BUNDLED_CALIBRATION)  # fmt: skip
                cameras = BUNDLED_CALIBRATION
        if isinstance(cameras, Mapping):
            return {subject_id(s): dict(c) for s, c in cameras.items()}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UnreliableCalibrationWarning)
            return load_cameras(cameras, include_unreliable=True)

    # --- discovery ---------------------------------------------------------------------------
    def _issue(self, msg: str) -> None:
        self.issues.append(msg)
        log.warning("H36M %s: %s", self.root, msg)

    def _resolve_key(self, x: str | tuple[Any, str]) -> tuple[int, str]:
        if isinstance(x, str):
            parts = re.split(r"[/\\:]", x, maxsplit=1)
            if len(parts) != 2:
                raise ArgumentError(f"extra_exclude: expected 'S9/Greeting-2' or (subject, name), got {x!r}")
            subject, name = parts
        else:
            subject, name = x
        return (subject_id(subject), normalize_sequence_name(name))

    def _matches(self, subject: int, name: str, keys: set[tuple[int, str]]) -> bool:
        norm = normalize_sequence_name(name)
        for s, n in keys:
            if s != subject:
                continue
            if n == norm:
                return True
            alias = _CANONICAL_TO_FILE.get((s, n))
            if alias is not None and normalize_sequence_name(alias) == norm:
                return True
        return False

    def _scan_subject(self, s: int) -> list[H36MSequence]:
        label = subject_label(s)
        sdir = self.root / label
        pose_dir = sdir / "MyPoseFeatures" / "D3_Positions"
        matte_dir = sdir / "MySegmentsMat" / "ground_truth_bs"
        if not sdir.is_dir():
            raise FormatError(f"subject folder {label} not found", sdir)
        if not pose_dir.is_dir() and self.require_poses:
            self._issue(f"{label}: no MyPoseFeatures/D3_Positions folder; subject skipped")
            return []
        poses = (
            {p.stem: p for p in pose_dir.iterdir() if p.suffix.lower() == ".cdf" and p.is_file()}
            if pose_dir.is_dir()
            else {}
        )
        mattes: dict[str, dict[str, dict[str, Path]]] = {}
        if matte_dir.is_dir():
            mattes = _matte_files(matte_dir)
        else:
            self._issue(f"{label}: no MySegmentsMat/ground_truth_bs folder")
        for name in sorted(set(mattes) - set(poses)):
            self._issue(
                f"{label}/{name}: mattes without a D3_Positions pose file; "
                + ("skipped" if self.require_poses else "no ground truth")
            )
        calib = self.calibration.get(s)
        if calib is None:
            self._issue(f"{label}: no calibration for this subject; subject skipped")
            return []
        out = []
        for name in sorted(set(poses) if self.require_poses else set(poses) | set(mattes), key=str.lower):
            seq = self._sequence(s, name, poses.get(name), mattes.get(name, {}), calib)
            self._report(seq, matte_dir)
            out.append(seq)
        return out

    def _sequence(
        self, s: int, name: str, pose_path: Path | None, avail: dict[str, dict[str, Path]], calib: Mapping[str, Camera]
    ) -> H36MSequence:
        """One trial: which cameras' mattes are read, and why the others are not."""
        paths: dict[str, Path] = {}
        missing: dict[str, str] = {}
        for cam in CAMERA_IDS:
            files = avail.get(cam, {})
            p = (files.get("mat") or files.get("mp4")) if self.matte_format == "auto" else files.get(self.matte_format)
            if self.drop_known_bad_cameras and cam in KNOWN_MISSING_CAMERAS.get((s, name), ()):
                missing[cam] = "known to be missing/corrupt in Human3.6M"
            elif p is None:
                missing[cam] = f"no {name}.{cam}.{'mat|mp4' if self.matte_format == 'auto' else self.matte_format}"
            elif cam not in calib:
                missing[cam] = "no calibration"
            else:
                paths[cam] = p
        return H36MSequence(
            subject=s,
            name=name,
            pose_path=pose_path,
            matte_paths=paths,
            cameras=tuple(paths),
            missing_cameras=missing,
            damaged=name in DAMAGED_SEQUENCES.get(s, {}),
            canonical_name=DAMAGED_SEQUENCES.get(s, {}).get(name),
        )

    def _report(self, seq: H36MSequence, matte_dir: Path) -> None:
        """Add a sequence's missing cameras and damage to :attr:`issues` (or refuse, ``"error"``)."""
        if seq.missing_cameras:
            what = "; ".join(f"{c}: {why}" for c, why in seq.missing_cameras.items())
            if self.missing_camera == "error":
                raise FormatError(f"{seq.label}: missing camera(s) ({what})", matte_dir)
            action = {
                "skip_sequence": "sequence skipped",
                "skip_camera": "camera(s) left out",
                "mask": "camera(s) masked (camera_mask False)",
            }[self.missing_camera]
            if not seq.cameras:
                action = "sequence skipped (no camera left)"
            self._issue(f"{seq.label}: missing camera(s) ({what}); {action}")
        if seq.damaged:
            self._issue(
                f"{seq.label} ({seq.canonical_name}): damaged ground truth"
                + ("; excluded by default" if self.exclude_damaged else "")
            )

    # --- lookups -----------------------------------------------------------------------------
    def sequence(self, subject: str | int, name: str) -> H36MSequence:
        """The sequence ``(subject, name)``; ``name`` matched tolerantly (``"Greeting-2"`` works)."""
        s = subject_id(subject)
        q = self._by_key.get((s, name))
        if q is not None:
            return q
        norm = normalize_sequence_name(name)
        alias = _CANONICAL_TO_FILE.get((s, norm))
        for cand in self.sequences:
            if cand.subject == s and normalize_sequence_name(cand.name) == norm:
                return cand
        if alias is not None and (s, alias) in self._by_key:
            return self._by_key[(s, alias)]
        raise UnknownKeyError(f"no sequence {subject_label(s)}/{name} under {self.root}")

    def is_excluded(self, seq: H36MSequence, exclude_damaged: bool | None = None) -> bool:
        """True if :meth:`frames` leaves ``seq`` out (damaged, user-excluded, or missing cameras
        under ``missing_camera="skip_sequence"``, or no cameras at all)."""
        ed = self.exclude_damaged if exclude_damaged is None else exclude_damaged
        if ed and seq.damaged:
            return True
        if self._matches(seq.subject, seq.name, self._exclude):
            return True
        if not seq.cameras:
            return True
        return bool(seq.missing_cameras) and self.missing_camera == "skip_sequence"

    def num_frames(self, subject: str | int, name: str) -> int:
        """Usable frames of a sequence: the shortest of its pose file and its matte files.
        Mismatches are added to :attr:`issues` the first time they are seen."""
        seq = self.sequence(subject, name)
        if seq.key in self._lengths:
            return self._lengths[seq.key]
        counts = {"poses": count_pose_frames(seq.pose_path)} if seq.pose_path is not None else {}
        for cam in seq.cameras:
            counts[cam] = len(self._reader(seq, cam))
        n = min(counts.values()) if counts else 0
        if len(set(counts.values())) > 1:
            self._issue(
                f"{seq.label}: frame counts differ ({', '.join(f'{k} {v}' for k, v in counts.items())}); "
                f"aligned at the start and truncated to {n}"
            )
        self._lengths[seq.key] = n
        return n

    def poses(self, subject: str | int, name: str) -> np.ndarray:
        """(N, 32, 3) float64 world mm of a sequence (all frames of the pose file; cached)."""
        seq = self.sequence(subject, name)
        arr = self._poses.get(seq.key)
        if arr is None:
            if seq.pose_path is None:
                raise FormatError(f"{seq.label}: no ground truth (no D3_Positions pose file)",
                                  self.root / subject_label(seq.subject) / "MyPoseFeatures" / "D3_Positions" / f"{seq.name}.cdf")  # fmt: skip
            arr = load_poses(seq.pose_path)
            arr.setflags(write=False)
            self._poses[seq.key] = arr
            while len(self._poses) > self.pose_cache:
                self._poses.popitem(last=False)
        else:
            self._poses.move_to_end(seq.key)
        return arr

    def _reader(self, seq: H36MSequence, cam: str) -> MatteSource:
        path = seq.matte_paths[cam]
        r = self._readers.get(path)
        if r is None:
            w, h = self.calibration[seq.subject][cam].image_size
            r = open_mattes(path, (h, w) if self.check_shapes else None)
            self._readers[path] = r
            while len(self._readers) > self.max_open_files:
                _, old = self._readers.popitem(last=False)
                old.close()
        else:
            self._readers.move_to_end(path)
        return r

    def mattes(self, subject: str | int, name: str, camera: str) -> MatteSource:
        """The lazy matte source (:mod:`deepfuse.data.mattes`) of one camera of a sequence."""
        seq = self.sequence(subject, name)
        if camera not in seq.matte_paths:
            why = seq.missing_cameras.get(camera, "unknown camera")
            raise UnknownKeyError(f"{seq.label}: no mattes for camera {camera} ({why})")
        return self._reader(seq, camera)

    # --- protocols ---------------------------------------------------------------------------
    def frames(
        self,
        protocol: int | str | Protocol,
        split: str,
        *,
        stride: int | None = None,
        exclude_damaged: bool | None = None,
    ) -> list[tuple[int, str, int]]:
        """``(subject id, sequence file name, frame)`` triples of a protocol split.

        protocol : 1, 2 (``"p1"``, ``"protocol2"`` also work) or a :class:`Protocol`.
        split : ``"train"`` or ``"test"``.
        stride : every ``stride``-th frame from 0 within each sequence; default the protocol's
            (5 for train, 64 for test).
        exclude_damaged : override the instance default for :data:`DAMAGED_SEQUENCES`.

        Sequences come in subject order, then file-name order; subjects of the split that are not
        on disk are reported in :attr:`issues`.
        """
        proto = _protocol(protocol)
        st = proto.stride(split) if stride is None else int(stride)
        if st <= 0:
            raise ArgumentError(f"stride: must be a positive integer, got {stride!r}")
        want = proto.subjects(split)
        have = set(self.subjects)
        for s in want:
            if s not in have:
                msg = f"{proto.name} {_split_name(split)}: subject {subject_label(s)} not present"
                if msg not in self.issues:
                    self._issue(msg)
        out: list[tuple[int, str, int]] = []
        for s in sorted(s for s in want if s in have):
            for seq in self.sequences:
                if seq.subject != s or self.is_excluded(seq, exclude_damaged):
                    continue
                n = self.num_frames(s, seq.name)
                out.extend((s, seq.name, f) for f in range(0, n, st))
        return out

    # --- samples -----------------------------------------------------------------------------
    def _channels(self, seq: H36MSequence) -> list[str]:
        """Camera ids of a sample's channels: those read, plus (``"mask"``) the absent but
        calibrated ones, in :data:`CAMERA_IDS` order."""
        if self.missing_camera != "mask":
            return list(seq.cameras)
        calib = self.calibration[seq.subject]
        return [c for c in CAMERA_IDS if c in seq.matte_paths or c in calib]

    def record(self, subject: str | int, name: str, frame: int) -> Sample:
        """One frame as a :class:`~deepfuse.sample.Sample` (``dataset="h36m"``).

        ``cameras`` / ``mattes`` (a tuple of (H_k, W_k) uint8, foreground 255) follow
        :meth:`_channels`; a camera without mattes (``missing_camera="mask"``) has an all-zero
        matte and ``camera_mask`` False (``camera_mask`` is None when every camera is present).
        ``joints`` (17, 3) and ``joints_raw`` (32, 3) world mm; ``partial`` whether a joint falls
        outside a present camera's image; ``seen`` is None (it depends on the protocol).
        """
        seq = self.sequence(subject, name)
        n = self.num_frames(seq.subject, seq.name)
        f = as_index(frame, f"{seq.label}: frame")
        if not 0 <= f < n:
            raise FrameIndexError(f"{seq.label}: frame {frame} out of range (0..{n - 1})")
        j32 = np.array(self.poses(seq.subject, seq.name)[f]) if seq.pose_path is not None else None
        calib = self.calibration[seq.subject]
        ids = self._channels(seq)
        cams = tuple(calib[c] for c in ids)
        present = np.array([c in seq.matte_paths for c in ids], dtype=bool)
        mattes = tuple(
            self._reader(seq, c)[f] if on else np.zeros((cam.height, cam.width), np.uint8)
            for c, cam, on in zip(ids, cams, present)
        )
        return Sample(
            subject=seq.subject,
            sequence=seq.name,
            frame=f,
            dataset="h36m",
            action=seq.action,
            cameras=cams,
            mattes=mattes,
            camera_mask=None if present.all() else present,
            joints=None if j32 is None else select_joints(j32, 17),
            joints_raw=j32,
            partial=None if j32 is None else bool(partial_flags(j32[list(H36M_17)], cams, present)),
        )

    def __getitem__(self, key: tuple[Any, str, int]) -> Sample:
        subject, name, frame = key
        return self.record(subject, name, frame)

    def close(self, paths: Iterable[str | os.PathLike] | None = None) -> None:
        """Close every open matte file, or only those of ``paths`` (files not open are skipped);
        a matte source taken before reopens its file when read again."""
        if paths is None:
            for r in self._readers.values():
                r.close()
            self._readers.clear()
            return
        for p in map(Path, paths):
            if p in self._readers:
                self._readers.pop(p).close()

    def __getstate__(self) -> dict:
        d = self.__dict__.copy()
        d["_readers"] = OrderedDict()  # reopened lazily in the worker
        return d

    def __enter__(self) -> H36M:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        subjects = [subject_label(s) for s in self.subjects]
        return f"H36M({str(self.root)!r}, subjects={subjects}, sequences={len(self.sequences)})"
