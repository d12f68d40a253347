"""Human3.6M as a source of ``deepfuse convert`` (docs/data.md, "Converting Human3.6M").

:func:`detect_dataset` tells a Human3.6M root (``S{n}/MyPoseFeatures`` / ``S{n}/MySegmentsMat``
folders) from a TotalCapture-format one. :class:`H36MSource` gives the converter what it needs of
a Human3.6M copy, through the reader :class:`deepfuse.data.h36m.H36M`:

* the trials, as ``(subject, original file name)`` pairs (``(11, "Directions")``), and the
  selection by split (``all``; ``train`` / ``test``: protocol 2's subjects, S1, S5-S8 /
  S9, S11; ``p1_train``, ``p1_test``, ``p2_train``, ``p2_test``: the protocol's subjects);
* the four cameras of each subject (Human3.6M's extrinsics differ per subject), in
  :data:`~deepfuse.data.h36m.CAMERA_IDS` order, camera numbers 1-4 in that order;
* per trial (:class:`H36MConvertSequence`): the 17 evaluation joints (``joints``), the 32 raw
  joints (``joints_raw``), no IMU (``bone_quats`` is None), the per-camera matte sources and the
  cameras that are present. A camera without mattes (S11 "Directions", camera 54138969) reads as
  all-zero mattes (for the hull centre, where it sees nothing) and is stored absent (no matte,
  ``camera_present`` False), so its channel is never mistaken for an empty view.

Frames: without ``--stride``, each subject's frames are those its protocols use
(:func:`deepfuse.h36m_protocols.convert_frames`: every 5th where it trains, every 64th where it is
tested, the union for S9); ``--stride N`` takes every N-th frame of every trial instead.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ArgumentError, DeepfuseError, FormatError
from ..geometry import Camera
from .h36m import CAMERA_IDS, H36M, PROTOCOLS, select_joints

__all__ = ["detect_dataset", "is_h36m_root", "H36MSource", "H36MConvertSequence", "CONVERT_SPLITS"]

#: ``--split`` names for Human3.6M: subjects per name (``all``: every subject on disk).
CONVERT_SPLITS: dict[str, tuple[int, ...] | None] = {
    "all": None,
    "train": PROTOCOLS[2].train,
    "test": PROTOCOLS[2].test,
    "p1_train": PROTOCOLS[1].train,
    "p1_test": PROTOCOLS[1].test,
    "p2_train": PROTOCOLS[2].train,
    "p2_test": PROTOCOLS[2].test,
}


def is_h36m_root(root: str | os.PathLike) -> bool:
    """True if ``root`` holds a subject folder ``S{n}`` with ``MyPoseFeatures`` or ``MySegmentsMat``."""
    p = Path(root)
    if not p.is_dir():
        return False
    for d in p.iterdir():
        if d.is_dir() and d.name[:1] == "S" and d.name[1:].isdigit():
            if (d / "MyPoseFeatures").is_dir() or (d / "MySegmentsMat").is_dir():
                return True
    return False


def detect_dataset(root: str | os.PathLike) -> str:
    """``"h36m"`` or ``"totalcapture"``: which layout ``root`` has. FormatError naming the folder
    when it is neither (no ``S{n}/MyPoseFeatures`` and no TotalCapture ``calibration.cal``)."""
    from .totalcapture import find_ci

    p = Path(root)
    if not p.is_dir():
        raise FormatError("dataset root folder not found", p)
    if is_h36m_root(p):
        return "h36m"
    if find_ci(p, "calibration.cal", kind="file") is not None or any(
        find_ci(p, name, kind="dir") is not None for name in ("vicon", "imu", "mattes")
    ):
        return "totalcapture"
    raise FormatError(
        "neither a Human3.6M root (S{n}/MyPoseFeatures, S{n}/MySegmentsMat) nor a TotalCapture-format root "
        "(calibration.cal, vicon/, imu/, mattes/)",
        p,
    )


class _AbsentMattes:
    """The matte source of a camera without recordings: all-zero (H, W) frames (the converter
    stores the camera absent: ``camera_present`` False, no matte)."""

    def __init__(self, path: Path, size: tuple[int, int], num_frames: int) -> None:
        self.path = path
        self.width, self.height = int(size[0]), int(size[1])
        self.num_frames = int(num_frames)

    def __len__(self) -> int:
        return self.num_frames

    def read(self, index: int) -> np.ndarray:
        return np.zeros((self.height, self.width), dtype=np.uint8)

    def iter(self, start: int = 0, stop: int | None = None):
        for i in range(int(start), self.num_frames if stop is None else int(stop)):
            yield self.read(i)

    def close(self) -> None:
        pass


class H36MConvertSequence:
    """One trial as the converter reads it (the interface of a TotalCapture sequence).

    ``joints`` (N, 17, 3) and ``joints_raw`` (N, 32, 3) world mm; ``bone_quats`` and
    ``joint_quats`` None; ``num_frames`` N (poses and mattes aligned at the start and truncated
    to the shortest); ``mismatches`` the reader's messages about this trial; ``camera_present``
    (K,) bool for the converted cameras; :meth:`matte_source` by 1-based camera number.
    A mask file that cannot be opened (h5py's KeyError for a damaged object header included)
    raises :class:`~deepfuse.errors.FormatError` naming it, so that the converter counts the
    trial as failed (``--keep-going``) instead of stopping.
    """

    bone_quats = None
    joint_quats = None

    def __init__(self, ds: H36M, subject: int, name: str, cam_numbers: list[int]) -> None:
        self.ds = ds
        self.seq = ds.sequence(subject, name)
        self.subject, self.name = self.seq.subject, self.seq.name
        for cid in self.seq.cameras:
            path = self.seq.matte_paths[cid]
            try:
                ds.mattes(self.subject, self.name, cid)  # opened once here, kept by the reader
            except DeepfuseError:
                raise
            except (OSError, ValueError, KeyError, RuntimeError, TypeError) as exc:
                # h5py's error for a damaged object header of a mask file is a KeyError: it must
                # fail this trial as a malformed file (named), not stop the whole conversion
                raise FormatError(
                    f"{self.seq.label}: cannot read the masks ({type(exc).__name__}: {exc})", path
                ) from exc
        self.num_frames = ds.num_frames(self.subject, self.name)
        j32 = np.asarray(ds.poses(self.subject, self.name)[: self.num_frames], dtype=np.float64)
        self.joints_raw = j32
        self.joints = select_joints(j32, 17)
        self.cam_numbers = list(cam_numbers)
        self.camera_present = np.array([CAMERA_IDS[c - 1] in self.seq.matte_paths for c in cam_numbers], dtype=bool)
        #: every matte file is a .mat (read by index, no decoding of the frames between)
        self.random_access = all(p.suffix.lower() == ".mat" for p in self.seq.matte_paths.values())
        label = self.seq.label
        self.mismatches = [m for m in ds.issues if m.startswith((f"{label}:", f"{label} ("))]

    def matte_source(self, camera: int) -> Any:
        """The mattes of camera number ``camera`` (1-4, :data:`CAMERA_IDS` order); all zeros
        for a camera without recordings."""
        cid = CAMERA_IDS[int(camera) - 1]
        if cid in self.seq.matte_paths:
            return self.ds.mattes(self.subject, self.name, cid)
        cam = self.ds.calibration[self.subject][cid]
        where = self.ds.root / f"S{self.subject}" / "MySegmentsMat" / "ground_truth_bs" / f"{self.name}.{cid}.mat"
        return _AbsentMattes(where, cam.image_size, self.num_frames)

    def attrs(self) -> dict[str, Any]:
        """Per-shard attributes of this trial: dataset, action, split (protocol 2's), seen,
        damaged, the metadata.xml name of damaged / known-bad trials, and the present cameras."""
        test = self.subject in PROTOCOLS[2].test
        return {
            "dataset": "h36m", "action": self.seq.action, "split": "test" if test else "train",
            "seen": not test, "damaged": bool(self.seq.damaged), "canonical_name": self.seq.canonical_name,
            "camera_present": self.camera_present.tolist(),
        }  # fmt: skip

    def close(self) -> None:
        """Close this trial's matte files in the shared :class:`~deepfuse.data.h36m.H36M`
        reader (other trials' open files stay open; :meth:`matte_source` opens them again)."""
        self.ds.close(self.seq.matte_paths.values())


class H36MSource:
    """A Human3.6M root as the converter sees it (see the module docstring).

    root : the folder holding ``S1``, ``S5``, ...; calibration : ``camera-parameters.json`` or
    ``cameras.h5`` (None: looked for in ``root``, where the synthetic archive puts it);
    distortion : ``"apply"`` (the ``h36m`` lens model) or ``"ignore"`` (plain pinhole).
    Damaged trials are converted like the others (their shards say ``damaged``); evaluation
    decides whether to count them. quiet : do not log the reader's findings (missing cameras,
    damaged trials); they stay in ``self.ds.issues`` (conversion workers open the root once per
    trial and report them as the trial's mismatches).
    """

    dataset = "h36m"

    def __init__(
        self,
        root: str | os.PathLike,
        distortion: str = "apply",
        calibration: str | os.PathLike | None = None,
        quiet: bool = False,
    ) -> None:
        if distortion not in ("apply", "ignore"):
            raise ArgumentError(f"distortion: expected 'apply' or 'ignore', got {distortion!r}")
        self.root = Path(root)
        self.distortion = distortion
        logger = logging.getLogger("deepfuse.data.h36m")
        level = logger.level
        if quiet:
            logger.setLevel(logging.ERROR)
        try:
            self.ds = H36M(self.root, cameras=calibration, exclude_damaged=False, missing_camera="mask")
        finally:
            logger.setLevel(level)

    def sequences(self) -> list[tuple[int, str]]:
        """Every trial on disk with at least one camera, as (subject, original file name)."""
        return [(q.subject, q.name) for q in self.ds.sequences if q.cameras]

    def select(self, split: str, pairs: list[tuple[int, str]]) -> list[tuple[int, str]]:
        """The pairs of a ``--split`` name (:data:`CONVERT_SPLITS`)."""
        key = str(split).lower()
        if key not in CONVERT_SPLITS:
            raise ArgumentError(f"split: expected one of {', '.join(CONVERT_SPLITS)} for Human3.6M, got {split!r}")
        subjects = CONVERT_SPLITS[key]
        return [p for p in pairs if subjects is None or p[0] in subjects]

    @property
    def num_cameras(self) -> int:
        """4: the cameras of every subject (:data:`~deepfuse.data.h36m.CAMERA_IDS`)."""
        return len(CAMERA_IDS)

    def cameras_of(self, subject: int) -> list[Camera]:
        """The four cameras of a subject (:data:`CAMERA_IDS` order), without lens distortion
        when ``distortion="ignore"``."""
        try:
            cams = self.ds.calibration[int(subject)]
        except KeyError:
            raise FormatError(f"no calibration for subject S{int(subject)}", self.root) from None
        out = [cams[c] for c in CAMERA_IDS]
        if self.distortion == "ignore":
            out = [Camera(c.K, c.R, c.t, image_size=c.image_size, name=c.name) for c in out]
        return out

    def open(self, subject: int, name: str, cam_numbers: list[int]) -> H36MConvertSequence:
        """The trial ``(subject, name)`` (``name`` matched as :meth:`H36M.sequence
        <deepfuse.data.h36m.H36M.sequence>` does; KeyError when there is none) for the converter,
        with the cameras ``cam_numbers`` (1-based, :data:`~deepfuse.data.h36m.CAMERA_IDS` order).
        Its poses are read now; it shares this source's reader."""
        return H36MConvertSequence(self.ds, int(subject), str(name), cam_numbers)
