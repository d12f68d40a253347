"""Human3.6M reader: cameras, silhouette mattes, 3D poses, evaluation protocols (docs/data.md).

Layout of a (licensed) Human3.6M copy under ``root``::

    root/S{n}/MyPoseFeatures/D3_Positions/{Seq}.cdf            variable "Pose", (1, N, 96), world mm
    root/S{n}/MySegmentsMat/ground_truth_bs/{Seq}.{cam}.mat    MATLAB v7.3 (HDF5), "Masks"
    root/S{n}/MySegmentsMat/ground_truth_bs/{Seq}.{cam}.mp4    (some copies) the same masks as gray video

``{Seq}`` is the original file name of a trial, e.g. ``"Directions"``, ``"Directions 1"``,
``"Sitting 2"``, ``"Photo 1"``, ``"WalkDog"`` (a space before the trial number, the number
sometimes missing); ``{cam}`` one of :data:`CAMERA_IDS`.

Calibration is not part of those folders: pass ``camera-parameters.json`` or ``cameras.h5`` (the
real, MIT-licensed copies in the project's ``shared/data/h36m/``) to :func:`load_cameras` or to
:class:`H36M`. Human3.6M's world frame already is the library's (+z up, millimetres), so nothing is
converted. Cameras use the ``"h36m"`` distortion model, ``dist = (k1, k2, k3, p1, p2)``.

Conventions of this module:

* Mattes come back as ``(H, W)`` ``uint8`` with foreground 255 (MATLAB ``logical`` masks, stored
  as 0/1, are scaled by 255 so the library threshold of 128 applies). Cameras 54138969 and
  60457274 are 1000 x 1002 (W x H), the other two 1000 x 1000.
* Frames are 0-based. Poses and mattes are aligned at the start and truncated to the shortest;
  every mismatch is reported in :attr:`H36M.issues`.
* Protocol strides are taken per sequence from frame 0 (frames 0, 64, 128, ... for testing;
  0, 5, 10, ... for training).
* Sequence names are the original file names. The literature names trials by metadata.xml's
  numbering ("Greeting-2"), which does not follow the file names; every lookup accepts either
  spelling for the sequences that matter (:data:`DAMAGED_SEQUENCES`, S11 "Directions-2"), and
  ``-``/``_``/space and ``Photo``/``TakingPhoto``, ``WalkDog``/``WalkingDog`` interchangeably.
* Damaged sequences (S9 "Greeting" = Greeting-2, "SittingDown 1" = SittingDown-2,
  "Waiting 1" = Waiting-1) are left out of both splits by default (``exclude_damaged``).
* S11 "Directions" (= Directions-2) has no usable camera 54138969: by default its records carry
  the other three cameras (``missing_camera="skip_camera"``); ``"skip_sequence"`` drops it,
  ``"error"`` refuses. Either way it is listed in :attr:`H36M.issues`.
"""

from __future__ import annotations

import json
import logging
import os
import re
import warnings
from collections import OrderedDict
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DeepfuseError, FormatError
from ..geometry import Camera
from ..skeleton import H36M_14, H36M_17, H36M_NUM_JOINTS_RAW

__all__ = [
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
    "H36MRecord",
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
#: Subjects with public data and consistent calibration in both encodings.
SUBJECTS: tuple[str, ...] = ("S1", "S5", "S6", "S7", "S8", "S9", "S11")
#: Subjects whose calibration must not be relied on: S2-S4 disagree between the two encodings,
#: S10 is only in camera-parameters.json (nothing to check it against). None has public data.
UNRELIABLE_SUBJECTS: tuple[str, ...] = ("S2", "S3", "S4", "S10")
#: The 15 actions, in the usual order. File names use "Photo", "WalkDog" for two of them.
ACTIONS: tuple[str, ...] = (
    "Directions", "Discussion", "Eating", "Greeting", "Phoning", "Posing", "Purchases", "Sitting",
    "SittingDown", "Smoking", "TakingPhoto", "Waiting", "Walking", "WalkingDog", "WalkTogether",
)  # fmt: skip
_ACTION_ALIASES = {
    "photo": "TakingPhoto",
    "takingphoto": "TakingPhoto",
    "walkdog": "WalkingDog",
    "walkingdog": "WalkingDog",
    "walktogether": "WalkTogether",
    "walkingtogether": "WalkTogether",
}
_ACTION_BY_KEY = {a.lower(): a for a in ACTIONS} | _ACTION_ALIASES
#: Capture rate of poses and mattes, frames per second.
FPS = 50
TRAIN_STRIDE = 5
TEST_STRIDE = 64

#: Sequences with damaged ground truth, by original file name. The literature names them by the
#: trial numbering of Human3.6M's metadata.xml (as produced by h36m-fetch): S9 "Greeting-2",
#: "SittingDown-2", "Waiting-1". metadata.xml does not number trials by file name (the trial
#: without a number is sometimes trial 1, sometimes trial 2), so the aliases are spelled out here.
DAMAGED_SEQUENCES: dict[str, dict[str, str]] = {
    "S9": {"Greeting": "Greeting-2", "SittingDown 1": "SittingDown-2", "Waiting 1": "Waiting-1"},
}
#: Cameras known to be unusable for a sequence: (subject, original file name) -> camera ids.
#: S11 "Directions" (= "Directions-2" in metadata.xml numbering) has no valid 54138969 recording.
KNOWN_MISSING_CAMERAS: dict[tuple[str, str], tuple[str, ...]] = {("S11", "Directions"): ("54138969",)}
#: Canonical (metadata.xml) names -> file names, for the sequences above (used to resolve user input).
_CANONICAL_TO_FILE: dict[tuple[str, str], str] = {
    ("S9", "greeting 2"): "Greeting",
    ("S9", "sittingdown 2"): "SittingDown 1",
    ("S9", "waiting 1"): "Waiting 1",
    ("S11", "directions 2"): "Directions",
}


@dataclass(frozen=True)
class Protocol:
    """An evaluation protocol: subjects per split, the error metric, frame strides."""

    name: str
    train: tuple[str, ...]
    test: tuple[str, ...]
    metric: str  # "pa_mpjpe" or "mpjpe"
    train_stride: int = TRAIN_STRIDE
    test_stride: int = TEST_STRIDE

    def subjects(self, split: str) -> tuple[str, ...]:
        s = _split_name(split)
        return self.train if s == "train" else self.test

    def stride(self, split: str) -> int:
        return self.train_stride if _split_name(split) == "train" else self.test_stride


#: Protocol 1: train S1, S5-S9, test S11, PA-MPJPE. Protocol 2: train S1, S5-S8, test S9, S11, MPJPE.
PROTOCOLS: dict[int, Protocol] = {
    1: Protocol("protocol1", ("S1", "S5", "S6", "S7", "S8", "S9"), ("S11",), "pa_mpjpe"),
    2: Protocol("protocol2", ("S1", "S5", "S6", "S7", "S8"), ("S9", "S11"), "mpjpe"),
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
    raise ValueError(f"split: expected 'train' or 'test', got {split!r}")


def _protocol(protocol: int | str | Protocol) -> Protocol:
    if isinstance(protocol, Protocol):
        return protocol
    m = re.fullmatch(r"\s*(?:p|protocol)?\s*[-_ #]?\s*([12])\s*", str(protocol).lower())
    if not m:
        raise ValueError(f"protocol: expected 1 or 2 (or a Protocol), got {protocol!r}")
    return PROTOCOLS[int(m.group(1))]


def _subject_name(s: Any) -> str:
    """'S1', 's1', 1, 'subject1', 'S01' -> 'S1'."""
    m = re.fullmatch(r"\s*(?:s|subject)?\s*0*(\d+)\s*", str(s).lower())
    if not m:
        raise ValueError(f"subject: expected a name like 'S1', got {s!r}")
    return f"S{int(m.group(1))}"


def normalize_sequence_name(name: str) -> str:
    """Comparison key of a sequence name: case-folded, ``-``/``_``/spaces collapsed to one space,
    action aliases unified (``Photo`` = ``TakingPhoto``, ``WalkDog`` = ``WalkingDog``,
    ``WalkingTogether`` = ``WalkTogether``). ``"Greeting-2"``, ``"greeting_2"`` and
    ``"Greeting 2"`` all give ``"greeting 2"``."""
    s = re.sub(r"[\s_\-]+", " ", str(name).strip()).lower()
    m = re.fullmatch(r"([a-z][a-z ]*?) ?(\d+)?", s)
    if not m:
        return s
    key = m.group(1).replace(" ", "")
    action = _ACTION_BY_KEY.get(key, key).lower()
    return action if m.group(2) is None else f"{action} {int(m.group(2))}"


def action_of(sequence: str) -> str:
    """The action of a sequence file name: ``"Photo 1"`` -> ``"TakingPhoto"``,
    ``"SittingDown 2"`` -> ``"SittingDown"``. Unknown names are returned without the trial number."""
    base = re.sub(r"[\s_\-]*\d+$", "", str(sequence).strip())
    return _ACTION_BY_KEY.get(base.replace(" ", "").lower(), base)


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
    except (TypeError, ValueError) as exc:
        raise FormatError(f"{where}: expected numbers of shape {shape}, got {value!r:.80}", path) from exc
    if arr.size != int(np.prod(shape)):
        raise FormatError(f"{where}: expected shape {shape}, got {arr.shape}", path)
    if not np.all(np.isfinite(arr)):
        raise FormatError(f"{where}: holds non-finite values", path)
    return arr.reshape(shape)


def _cameras_json(path: Path) -> dict[str, dict[str, Camera]]:
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise FormatError(f"not valid JSON ({exc.msg})", path, exc.lineno) from exc
    except UnicodeDecodeError as exc:
        raise FormatError("not a text (JSON) file", path) from exc
    if not isinstance(doc, dict) or "intrinsics" not in doc or "extrinsics" not in doc:
        raise FormatError("expected an object with 'intrinsics' and 'extrinsics'", path)
    intr, extr = doc["intrinsics"], doc["extrinsics"]
    out: dict[str, dict[str, Camera]] = {}
    for subj, cams in extr.items():
        s = _subject_name(subj)
        out[s] = {}
        for cam, e in cams.items():
            cam = str(cam)
            if cam not in IMAGE_SIZES:
                raise FormatError(f"extrinsics[{subj!r}]: unknown camera id {cam!r}", path)
            if cam not in intr:
                raise FormatError(f"intrinsics: no entry for camera {cam}", path)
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


def _cameras_h5(path: Path) -> dict[str, dict[str, Camera]]:
    import h5py

    out: dict[str, dict[str, Camera]] = {}
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise FormatError(f"cannot open as HDF5 ({exc})", path) from exc
    with f:
        for key in f:
            m = re.fullmatch(r"subject(\d+)", key)
            if not m or not isinstance(f[key], h5py.Group):
                continue
            s = f"S{int(m.group(1))}"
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
) -> dict[str, dict[str, Camera]]:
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
    ``{subject: {camera id: Camera}}``, cameras in :data:`CAMERA_IDS` order, each with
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
        want = [_subject_name(s) for s in subjects]
    out: dict[str, dict[str, Camera]] = {}
    bad = [s for s in want if s in UNRELIABLE_SUBJECTS]
    if bad:
        warnings.warn(
            f"{p}: calibration of {', '.join(bad)} is unreliable (S2-S4 disagree between "
            "camera-parameters.json and cameras.h5, S10 is in one file only, none has public data)",
            UnreliableCalibrationWarning,
            stacklevel=2,
        )
    for s in sorted(want, key=lambda s: int(s[1:])):
        if s not in allcams:
            raise FormatError(
                f"no calibration for subject {s} (file has {sorted(allcams, key=lambda x: int(x[1:]))})", p
            )
        cams = allcams[s]
        missing = [c for c in CAMERA_IDS if c not in cams]
        if missing:
            raise FormatError(f"subject {s}: no calibration for camera(s) {missing}", p)
        out[s] = {c: cams[c] for c in CAMERA_IDS}
    return out


# --- mattes --------------------------------------------------------------------------------------
def _to_matte_uint8(arr: np.ndarray, logical: bool, path: Path, index: int) -> np.ndarray:
    """(H, W) array of any supported dtype -> uint8 with foreground 255."""
    if arr.dtype == np.bool_:
        return arr.astype(np.uint8) * np.uint8(255)
    if np.issubdtype(arr.dtype, np.floating):
        if not np.all(np.isfinite(arr)):
            raise FormatError(f"frame {index}: matte holds non-finite values", path)
        hi = float(arr.max()) if arr.size else 0.0
        scale = 255.0 if hi <= 1.0 else 1.0
        return np.clip(np.rint(arr * scale), 0, 255).astype(np.uint8)
    if np.issubdtype(arr.dtype, np.integer):
        hi = int(arr.max()) if arr.size else 0
        lo = int(arr.min()) if arr.size else 0
        if logical or hi <= 1:  # MATLAB logical, stored as 0/1
            return (arr != 0).astype(np.uint8) * np.uint8(255)
        if lo < 0 or hi > 255:
            raise FormatError(f"frame {index}: matte values {lo}..{hi} outside 0..255", path)
        return arr.astype(np.uint8)
    raise FormatError(f"frame {index}: matte has unsupported dtype {arr.dtype}", path)


class _LazyFile:
    """Base of the matte readers: reopen the file lazily, after pickling, and after a fork."""

    path: Path
    _handle: Any
    _pid: int

    def _close_handle(self) -> None:
        h = getattr(self, "_handle", None)
        self._handle = None
        if h is not None:
            try:
                h.close()
            except Exception:  # pragma: no cover - closing a broken handle
                pass

    def close(self) -> None:
        """Release the open file (reopened on next use)."""
        self._close_handle()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __getstate__(self) -> dict:
        d = self.__dict__.copy()
        d["_handle"] = None
        return d

    def __setstate__(self, d: dict) -> None:
        self.__dict__.update(d)

    def __del__(self) -> None:  # pragma: no cover - interpreter shutdown order
        try:
            self._close_handle()
        except Exception:
            pass

    def __len__(self) -> int:
        return self.num_frames  # type: ignore[attr-defined]

    def __iter__(self) -> Iterator[np.ndarray]:
        for i in range(len(self)):
            yield self[i]

    def __getitem__(self, index: int) -> np.ndarray:
        n = len(self)
        if isinstance(index, (bool, np.bool_)) or not isinstance(index, (int, np.integer)):
            raise TypeError(f"{self.path}: frame index must be an int, got {type(index).__name__}")
        i = int(index)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"{self.path}: frame {index} out of range (0..{n - 1})")
        return self.read(i)  # type: ignore[attr-defined]

    def frames(self, start: int = 0, stop: int | None = None, step: int = 1) -> Iterator[np.ndarray]:
        """Iterate frames ``range(start, stop, step)`` (``(H, W)`` uint8 each)."""
        for i in range(*slice(start, stop, step).indices(len(self))):
            yield self.read(i)  # type: ignore[attr-defined]


class MatMattes(_LazyFile):
    """Masks of one camera of one sequence from a MATLAB v7.3 ``.mat`` (HDF5, 512-byte userblock).

    The file holds a dataset ``Masks`` of HDF5 object references, one per frame (MATLAB cell array,
    shape (N, 1) or (1, N)); each referenced array is the (H, W) mask stored transposed, i.e. with
    HDF5 shape (W, H), as MATLAB writes column-major data. A plain numeric ``Masks`` of HDF5 shape
    (N, W, H) (an H x W x N MATLAB array) is accepted too.

    Lazy and seekable: ``len(m)``, ``m[i]`` -> (H, W) uint8 (foreground 255), iteration,
    :meth:`frames`. ``expected_shape`` = (H, W) makes every frame's shape checked.
    """

    def __init__(self, path: str | os.PathLike, expected_shape: tuple[int, int] | None = None) -> None:
        self.path = Path(path)
        self.expected_shape = None if expected_shape is None else (int(expected_shape[0]), int(expected_shape[1]))
        self._handle = None
        self._pid = os.getpid()
        self._refs: np.ndarray | None = None  # HDF5 references: valid for the open handle only
        self._numeric = False
        self._n = 0
        self._open()

    def _open(self):
        import h5py

        if self._handle is not None and self._pid == os.getpid():
            return self._handle
        self._handle = None  # after a fork, never reuse the parent's HDF5 handle
        if not self.path.is_file():
            raise FormatError("matte file not found", self.path)
        if not h5py.is_hdf5(str(self.path)):
            with open(self.path, "rb") as fh:
                head = fh.read(20)
            kind = " (a MATLAB v5 MAT-file; save with -v7.3)" if head.startswith(b"MATLAB 5.0") else ""
            raise FormatError(f"not a MATLAB v7.3 (HDF5) file{kind}", self.path)
        try:
            f = h5py.File(self.path, "r")
        except OSError as exc:
            raise FormatError(f"cannot open as HDF5 ({exc})", self.path) from exc
        if "Masks" not in f or not isinstance(f["Masks"], h5py.Dataset):
            keys = list(f.keys())
            f.close()
            raise FormatError(f"no dataset 'Masks' (file has {keys})", self.path)
        ds = f["Masks"]
        if h5py.check_dtype(ref=ds.dtype) is h5py.Reference:
            refs = ds[()]
            if refs.ndim > 2 or (refs.ndim == 2 and 1 not in refs.shape):
                f.close()
                raise FormatError(
                    f"'Masks': expected a (N, 1) cell array of references, got shape {refs.shape}", self.path
                )
            self._refs = refs.reshape(-1)
            self._numeric = False
            self._n = int(self._refs.size)
        elif ds.ndim == 3 and (np.issubdtype(ds.dtype, np.number) or ds.dtype == np.bool_):
            self._refs = None
            self._numeric = True
            self._n = int(ds.shape[0])
        else:
            dtype, shape = ds.dtype, ds.shape
            f.close()
            raise FormatError(
                f"'Masks': expected object references (one per frame), got dtype {dtype} shape {shape}", self.path
            )
        self._handle = f
        self._pid = os.getpid()
        return f

    @property
    def num_frames(self) -> int:
        return self._n

    def read(self, index: int) -> np.ndarray:
        """Frame ``index`` (0-based, in range) as (H, W) uint8."""
        import h5py

        f = self._open()
        logical = False
        try:
            if self._numeric:
                ds = f["Masks"]
                raw = ds[index]
                logical = _matlab_class(ds) == "logical"
            else:
                ref = self._refs[index]
                if not ref:
                    raise FormatError(f"'Masks'[{index}]: null object reference", self.path)
                obj = f[ref]
                if not isinstance(obj, h5py.Dataset):
                    raise FormatError(
                        f"'Masks'[{index}]: reference points to a {type(obj).__name__}, not an array", self.path
                    )
                if obj.attrs.get("MATLAB_empty", 0):
                    raise FormatError(f"'Masks'[{index}]: empty array", self.path)
                raw = obj[()]
                logical = _matlab_class(obj) == "logical"
        except FormatError:
            raise
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise FormatError(f"'Masks'[{index}]: cannot read ({exc})", self.path) from exc
        raw = np.asarray(raw)
        if raw.ndim != 2:
            raise FormatError(f"'Masks'[{index}]: expected a 2-D mask, got shape {raw.shape}", self.path)
        mask = np.ascontiguousarray(raw.T)  # MATLAB column-major: HDF5 (W, H) -> (H, W)
        if self.expected_shape is not None and mask.shape != self.expected_shape:
            raise FormatError(
                f"'Masks'[{index}]: mask is {mask.shape[0]}x{mask.shape[1]} (HxW) after transposing the stored "
                f"{raw.shape}, expected {self.expected_shape[0]}x{self.expected_shape[1]}",
                self.path,
            )
        return _to_matte_uint8(mask, logical, self.path, index)

    def __getstate__(self) -> dict:
        d = super().__getstate__()
        d["_refs"] = None  # h5py references do not pickle; re-read on reopening
        return d

    def __setstate__(self, d: dict) -> None:
        super().__setstate__(d)
        self._pid = -1

    def __repr__(self) -> str:
        return f"MatMattes({str(self.path)!r}, num_frames={self.num_frames})"


def _matlab_class(obj: Any) -> str:
    c = obj.attrs.get("MATLAB_class", b"")
    return c.decode("ascii", "replace") if isinstance(c, bytes) else str(c)


class VideoMattes(_LazyFile):
    """Masks of one camera of one sequence from a gray video (``.mp4`` or anything PyAV reads).

    Frames are decoded to their luma plane, (H, W) uint8, values 0..255 (lossy: threshold at 128).
    Lazy and seekable like :class:`MatMattes`; forward reads stream, backward or far reads seek to
    the preceding keyframe.
    """

    #: forward gaps up to this many frames are decoded through instead of seeking
    SEEK_THRESHOLD = 32

    def __init__(self, path: str | os.PathLike, expected_shape: tuple[int, int] | None = None) -> None:
        self.path = Path(path)
        self.expected_shape = None if expected_shape is None else (int(expected_shape[0]), int(expected_shape[1]))
        self._handle = None
        self._pid = os.getpid()
        self._iter: Iterator | None = None
        self._next = 0
        self._n: int | None = None
        self._no_seek = False  # set when seeking proved unreliable for this file
        self._open()
        self.num_frames  # noqa: B018 - count once, raising on broken files now

    def _open(self):
        import av

        if self._handle is not None and self._pid == os.getpid():
            return self._handle
        self._handle = None
        if not self.path.is_file():
            raise FormatError("matte video not found", self.path)
        try:
            c = av.open(str(self.path))
        except (av.error.FFmpegError, OSError, ValueError) as exc:
            raise FormatError(f"cannot open video ({exc})", self.path) from exc
        if not c.streams.video:
            c.close()
            raise FormatError("no video stream", self.path)
        s = c.streams.video[0]
        s.thread_type = "AUTO"
        self._stream = s
        self._tb = Fraction(s.time_base) if s.time_base else Fraction(1, FPS)
        rate = s.average_rate or s.guessed_rate or s.base_rate
        self._rate = Fraction(rate) if rate else Fraction(FPS)
        self._start = s.start_time if s.start_time is not None else 0
        self._handle = c
        self._pid = os.getpid()
        self._iter = None
        self._next = 0
        return c

    @property
    def num_frames(self) -> int:
        if self._n is None:
            c = self._open()
            n = int(self._stream.frames or 0)
            if n <= 0:  # no count in the header: count packets (no decoding)
                n = 0
                try:
                    for pkt in c.demux(self._stream):
                        if pkt.size:
                            n += 1
                except Exception as exc:
                    raise FormatError(f"cannot read video packets ({exc})", self.path) from exc
                self._close_handle()
            self._n = n
        return self._n

    def _index_of(self, frame) -> int | None:
        if frame.pts is None:
            return None
        return int(round((frame.pts - self._start) * self._tb * self._rate))

    def _restart(self, target: int) -> None:
        """Position the decoder at or before frame ``target``."""
        if target > 0 and not self._no_seek:
            c = self._open()
            pts = self._start + int(Fraction(target) / self._rate / self._tb)
            try:
                c.seek(pts, stream=self._stream, backward=True, any_frame=False)
                self._iter = c.decode(self._stream)
                self._next = -1  # unknown until the first decoded frame tells us
                return
            except Exception:  # fall back to decoding from the start
                pass
        self._close_handle()  # a fresh demuxer and decoder: cheap, and immune to EOF state
        c = self._open()
        self._iter = c.decode(self._stream)
        self._next = 0

    def read(self, index: int) -> np.ndarray:
        """Frame ``index`` (0-based, in range) as (H, W) uint8."""
        import av

        self._open()
        if self._iter is None or self._next < 0 or index < self._next or index - self._next > self.SEEK_THRESHOLD:
            self._restart(index)
        for _attempt in range(2):
            try:
                while True:
                    try:
                        frame = next(self._iter)
                    except StopIteration:
                        raise FormatError(
                            f"frame {index}: video ended early (header says {self.num_frames} frames)", self.path
                        ) from None
                    k = self._index_of(frame)
                    if k is None:
                        if self._next < 0:  # no timestamps after a seek: position unknown
                            self._no_seek = True
                            break
                        k = self._next
                    if self._next >= 0 and k < self._next:
                        k = self._next
                    self._next = k + 1
                    if k < index:
                        continue
                    if k > index:  # seek overshot (bad keyframe index): decode from the start from now on
                        self._no_seek = True
                        break
                    return self._convert(frame, index)
            except av.error.FFmpegError as exc:
                raise FormatError(f"frame {index}: decoding failed ({exc})", self.path) from exc
            self._restart(0)
        raise FormatError(f"frame {index}: cannot be located in the video", self.path)

    def _convert(self, frame, index: int) -> np.ndarray:
        img = frame.to_ndarray(format="gray")
        if img.ndim != 2:
            img = img[..., 0]
        img = np.ascontiguousarray(img, dtype=np.uint8)
        if self.expected_shape is not None and img.shape != self.expected_shape:
            raise FormatError(
                f"frame {index}: video frame is {img.shape[0]}x{img.shape[1]} (HxW), "
                f"expected {self.expected_shape[0]}x{self.expected_shape[1]}",
                self.path,
            )
        return img

    def __setstate__(self, d: dict) -> None:
        super().__setstate__(d)
        self._iter = None
        self._pid = -1

    def __getstate__(self) -> dict:
        d = super().__getstate__()
        d["_iter"] = None
        d.pop("_stream", None)
        return d

    def __repr__(self) -> str:
        return f"VideoMattes({str(self.path)!r}, num_frames={self.num_frames})"


def open_mattes(path: str | os.PathLike, expected_shape: tuple[int, int] | None = None) -> MatMattes | VideoMattes:
    """Open a matte file: ``.mat`` (MATLAB v7.3) -> :class:`MatMattes`, anything else ->
    :class:`VideoMattes`. ``expected_shape`` = (H, W) to check every frame's size."""
    p = Path(path)
    if p.suffix.lower() == ".mat":
        return MatMattes(p, expected_shape)
    return VideoMattes(p, expected_shape)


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
        raise ValueError(f"joints: expected shape (..., {H36M_NUM_JOINTS_RAW}, 3), got {a.shape}")
    s = str(subset)
    if s == "17":
        return a[..., list(H36M_17), :]
    if s == "14":
        return a[..., list(H36M_14), :]
    if s == "32":
        return a.copy()
    raise ValueError(f"subset: expected 17, 14 or 32, got {subset!r}")


# --- the dataset ---------------------------------------------------------------------------------
@dataclass
class H36MSequence:
    """One trial of one subject found on disk.

    ``name`` is the original file name (``"Greeting 1"``), ``action`` the normalised action
    (``"Greeting"``), ``cameras`` the ids used (present, not known-bad, calibrated, in
    :data:`CAMERA_IDS` order), ``missing_cameras`` those left out and why.
    """

    subject: str
    name: str
    pose_path: Path
    matte_paths: dict[str, Path]
    cameras: tuple[str, ...]
    missing_cameras: dict[str, str] = field(default_factory=dict)
    damaged: bool = False
    canonical_name: str | None = None

    @property
    def action(self) -> str:
        return action_of(self.name)

    @property
    def key(self) -> tuple[str, str]:
        return (self.subject, self.name)


@dataclass
class H36MRecord:
    """Everything about one frame.

    mattes : list of K (H_k, W_k) uint8 arrays (foreground 255), one per camera (sizes differ).
    cameras : list of K :class:`~deepfuse.Camera`, same order; ``camera_names`` their ids.
    joints : (17, 3) float64 world mm (:data:`~deepfuse.skeleton.H36M_17`).
    joints14 : (14, 3) float64 world mm (:data:`~deepfuse.skeleton.H36M_14`).
    joints32 : (32, 3) float64 world mm, all of D3_Positions.
    """

    subject: str
    sequence: str
    frame: int
    action: str
    camera_names: tuple[str, ...]
    cameras: list[Camera]
    mattes: list[np.ndarray]
    joints: np.ndarray
    joints14: np.ndarray
    joints32: np.ndarray


def _find_cameras_file(root: Path) -> Path | None:
    for name in ("camera-parameters.json", "cameras.h5", "metadata/camera-parameters.json", "metadata/cameras.h5"):
        if (root / name).is_file():
            return root / name
    return None


class H36M:
    """A Human3.6M copy on disk: its sequences, protocol frame lists and per-frame records.

    Parameters
    ----------
    root : folder holding ``S1``, ``S5``, ... (see the module docstring for the layout).
    cameras : calibration: a path to ``camera-parameters.json`` / ``cameras.h5``, or the dict
        :func:`load_cameras` returns. ``None``: look for either file in ``root``.
    subjects : restrict to these subjects (default: every ``S{n}`` folder in ``root``).
    matte_format : ``"auto"`` (``.mat`` where present, else ``.mp4``), ``"mat"`` or ``"mp4"``.
    missing_camera : what to do with a sequence lacking a camera's mattes (S11 Directions has no
        valid 54138969 recording): ``"skip_camera"`` (records have the other K-1 cameras),
        ``"skip_sequence"`` (left out of :meth:`frames`), or ``"error"`` (raise FormatError).
    drop_known_bad_cameras : treat :data:`KNOWN_MISSING_CAMERAS` as missing even if a file is there.
    exclude_damaged : default for :meth:`frames`: leave out :data:`DAMAGED_SEQUENCES`.
    extra_exclude : more sequences to leave out, as ``"S9/Greeting-2"``-style strings or
        ``(subject, name)`` pairs; names are matched tolerantly (:func:`normalize_sequence_name`,
        and the metadata.xml trial numbering of the known sequences).
    check_shapes : check each matte's (H, W) against its camera's image size.
    max_open_files : matte files kept open at once (least recently used are closed).
    pose_cache : sequences whose (N, 32, 3) poses are kept in memory (least recently used dropped).

    Everything found (missing cameras, damaged sequences, sequences without poses, frame-count
    mismatches once lengths are computed) is listed in :attr:`issues` and logged.
    """

    MISSING_CAMERA_POLICIES = ("skip_camera", "skip_sequence", "error")

    def __init__(
        self,
        root: str | os.PathLike,
        cameras: str | os.PathLike | Mapping[str, Mapping[str, Camera]] | None = None,
        *,
        subjects: Iterable[str | int] | None = None,
        matte_format: str = "auto",
        missing_camera: str = "skip_camera",
        drop_known_bad_cameras: bool = True,
        exclude_damaged: bool = True,
        extra_exclude: Iterable[str | tuple[str, str]] = (),
        check_shapes: bool = True,
        max_open_files: int = 32,
        pose_cache: int = 64,
    ) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise FormatError("Human3.6M root folder not found", self.root)
        if matte_format not in ("auto", "mat", "mp4"):
            raise ValueError(f"matte_format: expected 'auto', 'mat' or 'mp4', got {matte_format!r}")
        if missing_camera not in self.MISSING_CAMERA_POLICIES:
            raise ValueError(f"missing_camera: expected one of {self.MISSING_CAMERA_POLICIES}, got {missing_camera!r}")
        self.matte_format = matte_format
        self.missing_camera = missing_camera
        self.drop_known_bad_cameras = bool(drop_known_bad_cameras)
        self.exclude_damaged = bool(exclude_damaged)
        self.check_shapes = bool(check_shapes)
        self.max_open_files = max(1, int(max_open_files))
        self.pose_cache = max(1, int(pose_cache))
        self.issues: list[str] = []

        if cameras is None:
            found = _find_cameras_file(self.root)
            if found is None:
                raise FormatError(
                    "no calibration given and none found in the root (camera-parameters.json or cameras.h5); "
                    "pass cameras=<path>",
                    self.root,
                )
            cameras = found
        if isinstance(cameras, Mapping):
            self.calibration = {_subject_name(s): dict(c) for s, c in cameras.items()}
        else:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UnreliableCalibrationWarning)
                self.calibration = load_cameras(cameras, include_unreliable=True)

        if subjects is None:
            subj = sorted(
                (d.name for d in self.root.iterdir() if d.is_dir() and re.fullmatch(r"S\d+", d.name)),
                key=lambda s: int(s[1:]),
            )
        else:
            subj = [_subject_name(s) for s in subjects]
        self.subjects: tuple[str, ...] = tuple(subj)
        for s in self.subjects:
            if s in UNRELIABLE_SUBJECTS:
                self._issue(f"{s}: calibration is unreliable (no public data for this subject)")

        self._exclude = {self._resolve_key(x) for x in extra_exclude}
        self.sequences: list[H36MSequence] = []
        for s in self.subjects:
            self.sequences.extend(self._scan_subject(s))
        self._by_key = {q.key: q for q in self.sequences}
        for key in sorted(self._exclude):
            if not any(self._matches(q.subject, q.name, {key}) for q in self.sequences):
                self._issue(f"extra_exclude {key[0]}/{key[1]!r} matches no sequence on disk")
        self._lengths: dict[tuple[str, str], int] = {}
        self._readers: OrderedDict[Path, MatMattes | VideoMattes] = OrderedDict()
        self._poses: OrderedDict[tuple[str, str], np.ndarray] = OrderedDict()

    # --- discovery ---------------------------------------------------------------------------
    def _issue(self, msg: str) -> None:
        self.issues.append(msg)
        log.warning("H36M %s: %s", self.root, msg)

    def _resolve_key(self, x: str | tuple[str, str]) -> tuple[str, str]:
        if isinstance(x, str):
            parts = re.split(r"[/\\:]", x, maxsplit=1)
            if len(parts) != 2:
                raise ValueError(f"extra_exclude: expected 'S9/Greeting-2' or (subject, name), got {x!r}")
            subject, name = parts
        else:
            subject, name = x
        return (_subject_name(subject), normalize_sequence_name(name))

    def _matches(self, subject: str, name: str, keys: set[tuple[str, str]]) -> bool:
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

    def _scan_subject(self, s: str) -> list[H36MSequence]:
        sdir = self.root / s
        pose_dir = sdir / "MyPoseFeatures" / "D3_Positions"
        matte_dir = sdir / "MySegmentsMat" / "ground_truth_bs"
        if not sdir.is_dir():
            raise FormatError(f"subject folder {s} not found", sdir)
        if not pose_dir.is_dir():
            self._issue(f"{s}: no MyPoseFeatures/D3_Positions folder; subject skipped")
            return []
        poses = {p.stem: p for p in pose_dir.iterdir() if p.suffix.lower() == ".cdf" and p.is_file()}
        mattes: dict[str, dict[str, dict[str, Path]]] = {}
        if matte_dir.is_dir():
            for p in matte_dir.iterdir():
                m = re.fullmatch(r"(.+)\.(\d{8})\.(mat|mp4)", p.name, flags=re.IGNORECASE)
                if m and p.is_file():
                    mattes.setdefault(m.group(1), {}).setdefault(m.group(2), {})[m.group(3).lower()] = p
        else:
            self._issue(f"{s}: no MySegmentsMat/ground_truth_bs folder")
        for name in sorted(set(mattes) - set(poses)):
            self._issue(f"{s}/{name}: mattes without a D3_Positions pose file; skipped")
        calib = self.calibration.get(s)
        if calib is None:
            self._issue(f"{s}: no calibration for this subject; subject skipped")
            return []
        out = []
        for name in sorted(poses, key=str.lower):
            paths: dict[str, Path] = {}
            missing: dict[str, str] = {}
            for cam in CAMERA_IDS:
                avail = mattes.get(name, {}).get(cam, {})
                if self.matte_format == "auto":
                    p = avail.get("mat") or avail.get("mp4")
                else:
                    p = avail.get(self.matte_format)
                if self.drop_known_bad_cameras and cam in KNOWN_MISSING_CAMERAS.get((s, name), ()):
                    missing[cam] = "known to be missing/corrupt in Human3.6M"
                elif p is None:
                    missing[cam] = f"no {name}.{cam}.{'mat|mp4' if self.matte_format == 'auto' else self.matte_format}"
                elif cam not in calib:
                    missing[cam] = "no calibration"
                else:
                    paths[cam] = p
            damaged = s in DAMAGED_SEQUENCES and name in DAMAGED_SEQUENCES[s]
            seq = H36MSequence(
                subject=s,
                name=name,
                pose_path=poses[name],
                matte_paths=paths,
                cameras=tuple(paths),
                missing_cameras=missing,
                damaged=damaged,
                canonical_name=DAMAGED_SEQUENCES.get(s, {}).get(name),
            )
            if missing:
                what = "; ".join(f"{c}: {why}" for c, why in missing.items())
                if self.missing_camera == "error":
                    raise FormatError(f"{s}/{name}: missing camera(s) ({what})", matte_dir)
                action = "sequence skipped" if self.missing_camera == "skip_sequence" else "camera(s) left out"
                if not paths:
                    action = "sequence skipped (no camera left)"
                self._issue(f"{s}/{name}: missing camera(s) ({what}); {action}")
            if damaged:
                self._issue(
                    f"{s}/{name} ({seq.canonical_name}): damaged ground truth"
                    + ("; excluded by default" if self.exclude_damaged else "")
                )
            out.append(seq)
        return out

    # --- lookups -----------------------------------------------------------------------------
    def sequence(self, subject: str | int, name: str) -> H36MSequence:
        """The sequence ``(subject, name)``; ``name`` matched tolerantly (``"Greeting-2"`` works)."""
        s = _subject_name(subject)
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
        raise KeyError(f"no sequence {s}/{name} under {self.root}")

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
        counts = {"poses": count_pose_frames(seq.pose_path)}
        for cam in seq.cameras:
            counts[cam] = len(self._reader(seq, cam))
        n = min(counts.values())
        if len(set(counts.values())) > 1:
            self._issue(
                f"{seq.subject}/{seq.name}: frame counts differ ({', '.join(f'{k} {v}' for k, v in counts.items())}); "
                f"aligned at the start and truncated to {n}"
            )
        self._lengths[seq.key] = n
        return n

    def poses(self, subject: str | int, name: str) -> np.ndarray:
        """(N, 32, 3) float64 world mm of a sequence (all frames of the pose file; cached)."""
        seq = self.sequence(subject, name)
        arr = self._poses.get(seq.key)
        if arr is None:
            arr = load_poses(seq.pose_path)
            arr.setflags(write=False)
            self._poses[seq.key] = arr
            while len(self._poses) > self.pose_cache:
                self._poses.popitem(last=False)
        else:
            self._poses.move_to_end(seq.key)
        return arr

    def _reader(self, seq: H36MSequence, cam: str) -> MatMattes | VideoMattes:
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

    def mattes(self, subject: str | int, name: str, camera: str) -> MatMattes | VideoMattes:
        """The lazy matte reader of one camera of a sequence."""
        seq = self.sequence(subject, name)
        if camera not in seq.matte_paths:
            raise KeyError(
                f"{seq.subject}/{seq.name}: no mattes for camera {camera} ({seq.missing_cameras.get(camera, 'unknown camera')})"
            )
        return self._reader(seq, camera)

    # --- protocols ---------------------------------------------------------------------------
    def frames(
        self,
        protocol: int | str | Protocol,
        split: str,
        *,
        stride: int | None = None,
        exclude_damaged: bool | None = None,
    ) -> list[tuple[str, str, int]]:
        """``(subject, sequence file name, frame)`` triples of a protocol split.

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
            raise ValueError(f"stride: must be a positive integer, got {stride!r}")
        want = proto.subjects(split)
        have = set(self.subjects)
        for s in want:
            if s not in have:
                msg = f"{proto.name} {_split_name(split)}: subject {s} not present"
                if msg not in self.issues:
                    self._issue(msg)
        out: list[tuple[str, str, int]] = []
        for s in sorted((s for s in want if s in have), key=lambda x: int(x[1:])):
            for seq in self.sequences:
                if seq.subject != s or self.is_excluded(seq, exclude_damaged):
                    continue
                n = self.num_frames(s, seq.name)
                out.extend((s, seq.name, f) for f in range(0, n, st))
        return out

    # --- records -----------------------------------------------------------------------------
    def record(self, subject: str | int, name: str, frame: int) -> H36MRecord:
        """All data of one frame: mattes and cameras of the sequence's cameras, joints (17, 14, 32)."""
        seq = self.sequence(subject, name)
        n = self.num_frames(seq.subject, seq.name)
        f = int(frame)
        if not 0 <= f < n:
            raise IndexError(f"{seq.subject}/{seq.name}: frame {frame} out of range (0..{n - 1})")
        j32 = np.array(self.poses(seq.subject, seq.name)[f])
        calib = self.calibration[seq.subject]
        return H36MRecord(
            subject=seq.subject,
            sequence=seq.name,
            frame=f,
            action=seq.action,
            camera_names=seq.cameras,
            cameras=[calib[c] for c in seq.cameras],
            mattes=[self._reader(seq, c)[f] for c in seq.cameras],
            joints=select_joints(j32, 17),
            joints14=select_joints(j32, 14),
            joints32=j32,
        )

    def __getitem__(self, key: tuple[str, str, int]) -> H36MRecord:
        subject, name, frame = key
        return self.record(subject, name, frame)

    def close(self) -> None:
        """Close every open matte file."""
        for r in self._readers.values():
            r.close()
        self._readers.clear()

    def __getstate__(self) -> dict:
        d = self.__dict__.copy()
        d["_readers"] = OrderedDict()  # reopened lazily in the worker
        return d

    def __enter__(self) -> H36M:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"H36M({str(self.root)!r}, subjects={list(self.subjects)}, sequences={len(self.sequences)})"
