"""Synthetic Human3.6M archive in the real directory layout and file formats (docs/data.md).

:func:`generate_h36m` writes, deterministically from a seed::

    out/camera-parameters.json, out/cameras.h5           the real calibration (copied, MIT licence files beside)
    out/S{n}/MyPoseFeatures/D3_Positions/{Seq}.cdf       CDF, zVariable "Pose" (1, N, 96) float64, world mm
    out/S{n}/MySegmentsMat/ground_truth_bs/{Seq}.{cam}.mat   MATLAB v7.3, "Masks" cell of N logical masks
    out/_synth_truth/h36m.json                           what was generated (outside the real layout)

for the subjects S1, S5-S9, S11 and the 15 actions with both sub-actions, under the real file
names of each subject (:data:`SEQUENCE_NAMES`, from Human3.6M's metadata.xml: ``"Photo 1"`` /
``"TakingPhoto 1"``, ``"WalkDog"`` / ``"WalkingDog"``, ``"Discussion 2"`` and ``"Discussion 3"``
for S5, ...).

* Bodies and motion come from the synthetic studio (:mod:`deepfuse.synth.body`,
  :mod:`deepfuse.synth.motion`, 60 Hz) resampled to Human3.6M's 50 Hz by linear interpolation,
  centred on the point the four cameras look at, and mapped onto the 32-joint Human3.6M skeleton
  by :func:`deepfuse.skeleton.h36m_from_studio`. The studio's motion styles stand in for the
  actions (walking for Walking / WalkingDog / WalkTogether, freestyle for Posing, Purchases,
  Greeting, Waiting, acting for the rest); there is no chair, so Sitting is not sitting.
* Mattes are rendered through the subject's real cameras, lens distortion included: the capsule
  body is rendered on an undistorted pinhole canvas at ``render_scale`` times the real focal
  length, then every pixel of the full 1000 x 1002 / 1000 x 1000 image looks up its undistorted
  position (the ``"h36m"`` distortion model inverted by fixed-point iteration). So the masks
  have the real image sizes and agree with the real calibration. Noise imitates background
  subtraction (:class:`deepfuse.synth.render.MatteNoise`, milder holes by default).
* ``.mat`` files are what MATLAB's ``save -v7.3`` writes: an HDF5 file behind a 512-byte user
  block with the MATLAB header, a ``Masks`` dataset of HDF5 object references of shape (N, 1)
  (``MATLAB_class`` ``"cell"``), each pointing into ``#refs#`` at a ``uint8`` 0/1 array with
  ``MATLAB_class`` ``"logical"``, stored transposed, i.e. HDF5 shape (W, H), gzip-compressed.
* Known defects of the real data are reproduced (:data:`KNOWN_DEFECTS`), as far as they are public:

  - S11 "Directions" (= Directions-2): no camera 54138969 (its video is unusable; preprocessed
    copies have no frames for it: learnable-triangulation-pytorch issue 114, 3d-pose-baseline
    issue 34). The archive has no ``Directions.54138969.mat``.
  - S9 "Greeting" (= Greeting-2), "SittingDown 1" (= SittingDown-2), "Waiting 1" (= Waiting-1):
    ground truth that does not match the images over parts of the trials (the learnable
    triangulation paper: "parts of Greeting, SittingDown and Waiting"; MHFormer issue 92: the 2D
    ground truth of exactly these three files is shifted; learnable-triangulation-pytorch issue
    63: S9 Greeting MPJPE 76 mm against about 20 mm for the other actions). How large the real
    shift is, and where it starts, is not published: the archive shifts the pose file's joints by
    :data:`DAMAGE_SHIFT_MM` horizontally from the middle frame of the trial on.
  - S9 "Greeting" (s_09_act_05_subact_02): its pose file has fewer frames than the other
    streams (integral-human-pose issue 31: 1447 pose frames where the authors' data had more).
    The archive's pose file is an eighth shorter (at least one frame) than its masks.

Everything is byte-identical for the same arguments (no time stamps in any file).

Example::

    from deepfuse.synth.h36m import generate_h36m
    root = generate_h36m("data/h36m_synth", subjects=(1, 11), actions=("Directions",), frames=8)
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .._validate import as_bool, as_path, float_value
from ..data.h36m import CAMERA_IDS, IMAGE_SIZES, SUBJECTS
from ..errors import ArgumentError, DTypeError, FormatError
from ..geometry import Camera
from ..skeleton import H36M_ACTIONS, H36M_NUM_JOINTS_RAW, h36m_action, h36m_from_studio
from . import body as _body
from . import motion as _motion
from ._outdir import check_out_dir
from .pipeline import argument_name, check_frames, check_noise, check_seed, check_subject, subject_list
from .render import MatteNoise, MatteRenderer

__all__ = [
    "SUBJECTS",
    "CAMERA_IDS",
    "IMAGE_SIZES",
    "SEQUENCE_NAMES",
    "KNOWN_DEFECTS",
    "DAMAGE_SHIFT_MM",
    "FPS",
    "DEFAULT_NOISE",
    "TRUTH_FILE",
    "generate_h36m",
    "sequence_names",
    "write_mat_masks",
    "MatMaskWriter",
    "write_pose_cdf",
    "find_calibration_dir",
    "LensMap",
]

#: Frame rate of the synthetic Human3.6M archive, Hz (Human3.6M's).
FPS = 50.0
#: Generator truth, relative to the output folder.
TRUTH_FILE = "_synth_truth/h36m.json"
#: Horizontal ground-truth shift (mm, world x and y) of the damaged S9 sequences' second half.
DAMAGE_SHIFT_MM: tuple[float, float] = (180.0, -120.0)
#: Matte noise of the archive: the studio's, with fewer holes (Human3.6M's background-subtraction
#: masks are mostly solid).
DEFAULT_NOISE = MatteNoise(hole_fraction=0.01)

#: File name prefixes of every trial, per subject: 15 ``(sub-action 1, sub-action 2)`` pairs in
#: :data:`deepfuse.skeleton.H36M_ACTIONS` order (metadata.xml's ``<mapping>``).
SEQUENCE_NAMES: dict[int, tuple[tuple[str, str], ...]] = {
    1: (
        ("Directions 1", "Directions"), ("Discussion 1", "Discussion"), ("Eating 2", "Eating"),
        ("Greeting 1", "Greeting"), ("Phoning 1", "Phoning"), ("Posing 1", "Posing"), ("Purchases 1", "Purchases"),
        ("Sitting 1", "Sitting 2"), ("SittingDown 2", "SittingDown"), ("Smoking 1", "Smoking"),
        ("TakingPhoto 1", "TakingPhoto"), ("Waiting 1", "Waiting"), ("Walking 1", "Walking"),
        ("WalkingDog 1", "WalkingDog"), ("WalkTogether 1", "WalkTogether"),
    ),
    5: (
        ("Directions 1", "Directions 2"), ("Discussion 2", "Discussion 3"), ("Eating 1", "Eating"),
        ("Greeting 1", "Greeting 2"), ("Phoning 1", "Phoning"), ("Posing 1", "Posing"), ("Purchases 1", "Purchases"),
        ("Sitting 1", "Sitting"), ("SittingDown", "SittingDown 1"), ("Smoking 1", "Smoking"), ("Photo", "Photo 2"),
        ("Waiting 1", "Waiting 2"), ("Walking 1", "Walking"), ("WalkDog 1", "WalkDog"),
        ("WalkTogether 1", "WalkTogether"),
    ),
    6: (
        ("Directions 1", "Directions"), ("Discussion 1", "Discussion"), ("Eating 1", "Eating 2"),
        ("Greeting 1", "Greeting"), ("Phoning 1", "Phoning"), ("Posing 2", "Posing"), ("Purchases 1", "Purchases"),
        ("Sitting 1", "Sitting 2"), ("SittingDown 1", "SittingDown"), ("Smoking 1", "Smoking"), ("Photo", "Photo 1"),
        ("Waiting 3", "Waiting"), ("Walking 1", "Walking"), ("WalkDog 1", "WalkDog"),
        ("WalkTogether 1", "WalkTogether"),
    ),
    7: (
        ("Directions 1", "Directions"), ("Discussion 1", "Discussion"), ("Eating 1", "Eating"),
        ("Greeting 1", "Greeting"), ("Phoning 2", "Phoning"), ("Posing 1", "Posing"), ("Purchases 1", "Purchases"),
        ("Sitting 1", "Sitting"), ("SittingDown", "SittingDown 1"), ("Smoking 1", "Smoking"), ("Photo", "Photo 1"),
        ("Waiting 1", "Waiting 2"), ("Walking 1", "Walking 2"), ("WalkDog 1", "WalkDog"),
        ("WalkTogether 1", "WalkTogether"),
    ),
    8: (
        ("Directions 1", "Directions"), ("Discussion 1", "Discussion"), ("Eating 1", "Eating"),
        ("Greeting 1", "Greeting"), ("Phoning 1", "Phoning"), ("Posing 1", "Posing"), ("Purchases 1", "Purchases"),
        ("Sitting 1", "Sitting"), ("SittingDown", "SittingDown 1"), ("Smoking 1", "Smoking"), ("Photo 1", "Photo"),
        ("Waiting 1", "Waiting"), ("Walking 1", "Walking"), ("WalkDog 1", "WalkDog"),
        ("WalkTogether 1", "WalkTogether 2"),
    ),
    9: (
        ("Directions 1", "Directions"), ("Discussion 1", "Discussion 2"), ("Eating 1", "Eating"),
        ("Greeting 1", "Greeting"), ("Phoning 1", "Phoning"), ("Posing 1", "Posing"), ("Purchases 1", "Purchases"),
        ("Sitting 1", "Sitting"), ("SittingDown", "SittingDown 1"), ("Smoking 1", "Smoking"), ("Photo 1", "Photo"),
        ("Waiting 1", "Waiting"), ("Walking 1", "Walking"), ("WalkDog 1", "WalkDog"),
        ("WalkTogether 1", "WalkTogether"),
    ),
    11: (
        ("Directions 1", "Directions"), ("Discussion 1", "Discussion 2"), ("Eating 1", "Eating"),
        ("Greeting 2", "Greeting"), ("Phoning 3", "Phoning 2"), ("Posing 1", "Posing"), ("Purchases 1", "Purchases"),
        ("Sitting 1", "Sitting"), ("SittingDown", "SittingDown 1"), ("Smoking 2", "Smoking"), ("Photo 1", "Photo"),
        ("Waiting 1", "Waiting"), ("Walking 1", "Walking"), ("WalkDog 1", "WalkDog"),
        ("WalkTogether 1", "WalkTogether"),
    ),
}  # fmt: skip

#: Reproduced defects of the real data: (subject, file name) -> what is wrong.
#: ``"no_camera:<id>"``: that camera's mask file is absent; ``"shifted_gt"``: the pose file is
#: displaced by :data:`DAMAGE_SHIFT_MM` from the body in the masks over the second half;
#: ``"short_poses"``: the pose file has fewer frames than the masks (an eighth fewer, at least 1).
KNOWN_DEFECTS: dict[tuple[int, str], tuple[str, ...]] = {
    (11, "Directions"): ("no_camera:54138969",),
    (9, "Greeting"): ("shifted_gt", "short_poses"),
    (9, "SittingDown 1"): ("shifted_gt",),
    (9, "Waiting 1"): ("shifted_gt",),
}

# Studio motion style per action (the studio knows walking, acting, freestyle and rom).
_WALKING = {"Walking", "WalkingDog", "WalkTogether"}
_FREESTYLE = {"Posing", "Purchases", "Greeting", "Waiting"}

_MAT_HEADER = (
    (b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Thu Jan  1 00:00:00 2015 HDF5 schema 1.00 .").ljust(
        116, b" "
    )
    + b"\x00" * 8
    + b"\x00\x02"
    + b"IM"
)


def sequence_names(subject: int, actions: Iterable[str] | None = None) -> list[tuple[str, int, str]]:
    """``(canonical action, sub-action 1 or 2, file name)`` of a subject's trials.

    actions : canonical names or any spelling :func:`deepfuse.skeleton.h36m_action` knows
    (``"Photo"``, ``"WalkDog"``), one name or an iterable of them; None for all 15. subject :
    ``9`` or ``"S9"``. Raises DTypeError for a value of the wrong type, ArgumentError for an
    unknown subject or action.
    """
    s = check_subject(subject, "subject")
    if s not in SEQUENCE_NAMES:
        raise ArgumentError(f"subject: expected one of {list(SEQUENCE_NAMES)}, got {subject!r}")
    want = list(H36M_ACTIONS)
    if actions is not None:
        where = argument_name("actions", "actions")  # "--sequences" for deepfuse synth (argument_names)
        if not isinstance(actions, (str, Iterable)) or isinstance(actions, (bytes, Mapping)):
            raise DTypeError(f"{where}: expected an action name or a list of them, got {actions!r}")
        want = []
        for i, a in enumerate([actions] if isinstance(actions, str) else actions):
            if not isinstance(a, str):
                raise DTypeError(
                    f"{where}[{i}]: expected a Human3.6M action name (str), got {a!r} ({type(a).__name__})"
                )
            canon = h36m_action(a)
            if canon is None:
                raise ArgumentError(f"{where}: unknown Human3.6M action {a!r}; expected one of {list(H36M_ACTIONS)}")
            want.append(canon)
    out: list[tuple[str, int, str]] = []
    for action, pair in zip(H36M_ACTIONS, SEQUENCE_NAMES[s]):
        if action in want:
            out.extend((action, k + 1, name) for k, name in enumerate(pair))
    return out


def find_calibration_dir(path: str | os.PathLike | None = None) -> Path:
    """Folder holding the real ``camera-parameters.json`` and ``cameras.h5``: ``path``, else
    ``$DEEPFUSE_H36M_CALIBRATION``, else the copy bundled with deepfuse
    (:data:`deepfuse.data.h36m.BUNDLED_CALIBRATION_DIR`). Raises FormatError naming the folder
    when a file is missing."""
    if path is None:
        from ..data.h36m import BUNDLED_CALIBRATION_DIR

        env = os.environ.get("DEEPFUSE_H36M_CALIBRATION")
        path = env if env else BUNDLED_CALIBRATION_DIR
    p = Path(path)
    for name in ("camera-parameters.json", "cameras.h5"):
        if not (p / name).is_file():
            flag = argument_name("calibration", "")  # "--calibration" for deepfuse synth (argument_names)
            how = f"{flag} <folder" if flag else "calibration=<folder"
            raise FormatError(
                f"no {name} in the calibration folder (pass {how} with the real Human3.6M "
                "camera-parameters.json and cameras.h5> or set DEEPFUSE_H36M_CALIBRATION)",
                p,
            )
    return p


# --- writers -------------------------------------------------------------------------------------
def _ref_name(i: int) -> str:
    """``#refs#`` member names in MATLAB's style: a, b, ..., z, ba, bb, ..."""
    letters = "abcdefghijklmnopqrstuvwxyz"
    s = letters[i % 26]
    i //= 26
    while i:
        s = letters[i % 26] + s
        i //= 26
    return s


class MatMaskWriter:
    """Incremental writer of a MATLAB v7.3 ``.mat`` holding the cell array ``Masks`` of N logical
    H x W masks (see the module docstring): :meth:`add` one (H, W) mask at a time (bool, or
    numbers: foreground > 0), then :meth:`close`. Written to a temporary file and renamed on
    close; :meth:`abort` deletes it."""

    def __init__(self, path: str | os.PathLike, *, compression: int = 3):
        import h5py

        self.path = Path(path)
        self._tmp = self.path.with_name(self.path.name + ".tmp")
        self._f = h5py.File(self._tmp, "w", userblock_size=512, libver="earliest")
        self._group = self._f.create_group("#refs#")
        self._refs: list = []
        self._shape: tuple[int, int] | None = None
        self.compression = int(compression)

    def add(self, mask: np.ndarray) -> None:
        """Append the next frame's (H, W) mask (bool, or numbers: foreground > 0), stored as a
        MATLAB logical (gzip level :attr:`compression`). ArgumentError naming the mask's index
        for an empty or non-2-D array, or a shape other than the first mask's."""
        m = np.asarray(mask)
        i = len(self._refs)
        if m.ndim != 2 or m.size == 0 or (self._shape is not None and m.shape != self._shape):
            raise ArgumentError(f"masks[{i}]: expected a non-empty (H, W) array like the first, got shape {m.shape}")
        self._shape = m.shape
        data = np.ascontiguousarray((m > 0).T.astype(np.uint8))  # MATLAB column-major: (W, H)
        ds = self._group.create_dataset(
            _ref_name(i), data=data, chunks=data.shape, compression="gzip", compression_opts=self.compression
        )
        ds.attrs["MATLAB_class"] = np.bytes_("logical")
        ds.attrs["MATLAB_int_decode"] = np.int32(1)
        self._refs.append(ds.ref)

    def close(self) -> int:
        """Finish the file; returns the number of masks N."""
        import h5py

        if not self._refs:
            self.abort()
            raise ArgumentError("masks: expected at least one mask")
        ref_dt = h5py.special_dtype(ref=h5py.Reference)
        table = np.empty((len(self._refs), 1), dtype=ref_dt)
        for i, ref in enumerate(self._refs):
            table[i, 0] = ref
        cell = self._f.create_dataset("Masks", data=table, dtype=ref_dt)
        cell.attrs["MATLAB_class"] = np.bytes_("cell")
        self._f.close()
        with open(self._tmp, "r+b") as fh:
            fh.write(_MAT_HEADER)
        os.replace(self._tmp, self.path)
        return len(self._refs)

    def abort(self) -> None:
        """Close and delete the temporary file; nothing is written under :attr:`path`."""
        self._f.close()
        self._tmp.unlink(missing_ok=True)


def write_mat_masks(path: str | os.PathLike, masks: Iterable[np.ndarray], *, compression: int = 3) -> int:
    """Write masks as a MATLAB v7.3 ``.mat`` (:class:`MatMaskWriter`); returns N.

    masks : an (N, H, W) array or an iterable of (H, W) arrays (bool, or numbers: foreground > 0).
    """
    w = MatMaskWriter(path, compression=compression)
    try:
        for m in masks:
            w.add(m)
    except BaseException:
        w.abort()
        raise
    return w.close()


def write_pose_cdf(path: str | os.PathLike, joints: np.ndarray) -> None:
    """Write (N, 32, 3) world mm joints as a ``D3_Positions`` CDF: zVariable ``Pose``, one record
    of N x 96 float64 (uncompressed, so no gzip time stamp). Written to a temporary file and renamed."""
    from cdflib.cdfwrite import CDF

    j = np.asarray(joints, dtype=np.float64)
    if j.ndim != 3 or j.shape[1:] != (H36M_NUM_JOINTS_RAW, 3) or j.shape[0] < 1:
        raise ArgumentError(f"joints: expected shape (N, {H36M_NUM_JOINTS_RAW}, 3) with N >= 1, got {j.shape}")
    path = Path(path)
    tmp = path.with_name(path.stem + ".tmp.cdf")
    if tmp.exists():
        tmp.unlink()
    n = j.shape[0]
    w = CDF(tmp, cdf_spec={"Majority": "Row_major", "Encoding": 6, "Checksum": False, "Compressed": 0})
    try:
        spec = {
            "Variable": "Pose",
            "Var_Type": "zVariable",
            "Data_Type": CDF.CDF_DOUBLE,
            "Num_Elements": 1,
            "Rec_Vary": True,
            "Dim_Sizes": [n, 3 * H36M_NUM_JOINTS_RAW],
            "Compress": 0,
        }
        w.write_var(spec, var_data=j.reshape(1, n, 3 * H36M_NUM_JOINTS_RAW))
    finally:
        w.close()
    os.replace(tmp, path)


# --- lens: undistorted canvas -> distorted full image ---------------------------------------------
def _undistort_normalized(xd: np.ndarray, yd: np.ndarray, dist: np.ndarray, iters: int = 20):
    """Invert the ``"h36m"`` distortion (k1, k2, k3, p1, p2) by fixed-point iteration: the
    undistorted normalized coordinates (x, y) whose distortion is (xd, yd)."""
    k1, k2, k3, p1, p2 = (float(v) for v in dist)
    x, y = xd.copy(), yd.copy()
    for _ in range(iters):
        r2 = x * x + y * y
        scale = 1.0 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2 + p1 * y + p2 * x
        x = (xd - p2 * r2) / scale
        y = (yd - p1 * r2) / scale
    return x, y


def _undistorted_pixels(camera: Camera, step: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted normalized coordinates (H, W) of every pixel centre of ``camera``: exact on a
    grid every ``step`` pixels, linearly interpolated between
    (the distortion field is smooth: the error is below 0.01 px)."""
    from scipy.ndimage import map_coordinates

    K = camera.K
    w, h = camera.image_size
    gu = np.arange(0, w + 2 * step, step, dtype=np.float64)  # uniform, one node past the last pixel
    gv = np.arange(0, h + 2 * step, step, dtype=np.float64)
    v, u = np.meshgrid(gv, gu, indexing="ij")
    yd = (v - K[1, 2]) / K[1, 1]
    xd = (u - K[0, 2] - K[0, 1] * yd) / K[0, 0]
    x, y = _undistort_normalized(xd, yd, camera.dist) if camera.dist_model == "h36m" else (xd, yd)
    coords = np.stack(np.meshgrid(np.arange(h) / step, np.arange(w) / step, indexing="ij"))
    return (
        map_coordinates(x, coords, order=1),
        map_coordinates(y, coords, order=1),
    )


def _canvas_need(camera: Camera, scale: float) -> tuple[int, int]:
    """(W_c, H_c) of the smallest canvas at ``scale`` holding the whole undistorted image (from its
    border pixels), plus a 2-pixel margin."""
    K = camera.K
    w, h = camera.image_size
    u = np.concatenate([np.arange(w), np.arange(w), np.zeros(h), np.full(h, w - 1)]).astype(np.float64)
    v = np.concatenate([np.zeros(w), np.full(w, h - 1), np.arange(h), np.arange(h)]).astype(np.float64)
    yd = (v - K[1, 2]) / K[1, 1]
    xd = (u - K[0, 2] - K[0, 1] * yd) / K[0, 0]
    x, y = _undistort_normalized(xd, yd, camera.dist) if camera.dist_model == "h36m" else (xd, yd)
    uc = scale * (K[0, 0] * x + K[0, 1] * y + K[0, 2] + 0.5) - 0.5
    vc = scale * (K[1, 1] * y + K[1, 2] + 0.5) - 0.5
    return (
        math.ceil(float(uc.max())) - math.floor(float(uc.min())) + 3,
        math.ceil(float(vc.max())) - math.floor(float(vc.min())) + 3,
    )


class LensMap:
    """Rendering through a real Human3.6M camera: an undistorted pinhole *canvas* camera at
    ``scale`` times the focal length, and for every pixel of the real (H, W) image the flat index
    of the canvas pixel it shows (nearest neighbour).

    camera : a Human3.6M :class:`~deepfuse.Camera` (``"h36m"`` or ``"none"`` model);
    canvas_size : (W_c, H_c), or None for the smallest canvas holding the whole image.
    Attributes: ``canvas`` (the pinhole Camera), ``index`` ((H, W) int64 into the flat canvas).
    """

    def __init__(self, camera: Camera, scale: float, canvas_size: tuple[int, int] | None = None):
        self.camera, self.scale = camera, float(scale)
        K = camera.K
        x, y = _undistorted_pixels(camera)
        s = self.scale
        uc = s * (K[0, 0] * x + K[0, 1] * y + K[0, 2] + 0.5) - 0.5
        vc = s * (K[1, 1] * y + K[1, 2] + 0.5) - 0.5
        ox, oy = math.floor(float(uc.min())), math.floor(float(vc.min()))
        need = (int(math.ceil(float(uc.max()))) - ox + 1, int(math.ceil(float(vc.max()))) - oy + 1)
        self.canvas_size = need if canvas_size is None else (int(canvas_size[0]), int(canvas_size[1]))
        if self.canvas_size[0] < need[0] or self.canvas_size[1] < need[1]:
            raise ArgumentError(f"canvas_size: {self.canvas_size} is smaller than the {need} the image needs")
        Kc = np.array(
            [
                [s * K[0, 0], s * K[0, 1], s * (K[0, 2] + 0.5) - 0.5 - ox],
                [0.0, s * K[1, 1], s * (K[1, 2] + 0.5) - 0.5 - oy],
                [0, 0, 1],
            ]
        )
        self.canvas = Camera(Kc, camera.R, camera.t, image_size=self.canvas_size, name=camera.name)
        cu = np.clip(np.floor(uc - ox + 0.5).astype(np.int64), 0, self.canvas_size[0] - 1)
        cv = np.clip(np.floor(vc - oy + 0.5).astype(np.int64), 0, self.canvas_size[1] - 1)
        self.index = cv * self.canvas_size[0] + cu

    def with_pose(self, camera: Camera) -> Camera:
        """The canvas camera with ``camera``'s extrinsics (same intrinsics as this map's)."""
        return Camera(self.canvas.K, camera.R, camera.t, image_size=self.canvas_size, name=camera.name)

    def apply(self, canvas_images: np.ndarray) -> np.ndarray:
        """(F, H_c, W_c) canvas images -> (F, H, W) images of the real camera."""
        flat = np.asarray(canvas_images).reshape(canvas_images.shape[0], -1)
        return flat[:, self.index]


_LENS_CACHE: dict[tuple, LensMap] = {}


def _lens_maps(cameras: dict[str, Camera], scale: float) -> dict[str, LensMap]:
    """:class:`LensMap` of each camera's intrinsics, all with one common canvas size (so a single
    renderer draws every view); cached: the intrinsics are the same for every subject."""
    w, h = (max(_canvas_need(c, scale)[i] for c in cameras.values()) for i in (0, 1))
    size = (w, h)
    out = {}
    for cid, cam in cameras.items():
        key = (cam.K.tobytes(), cam.dist.tobytes(), cam.dist_model, cam.image_size, float(scale), size)
        if key not in _LENS_CACHE:
            if len(_LENS_CACHE) >= 16:
                _LENS_CACHE.clear()
            _LENS_CACHE[key] = LensMap(cam, scale, size)
        out[cid] = _LENS_CACHE[key]
    return out


# --- motion ----------------------------------------------------------------------------------------
def _capture_centre(cameras: Sequence[Camera]) -> np.ndarray:
    """(2,) world xy (mm) of the point closest to every camera's optical axis."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for c in cameras:
        d = c.R[2]
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ c.center
    return np.linalg.solve(A, b)[:2]


def _seq_rng(seed: int, subject: int, name: str, stream: int) -> np.random.Generator:
    return np.random.default_rng(
        np.random.SeedSequence([int(seed), 0x48364D, int(subject), _body.name_hash(name), stream])
    )


def _resample(arr: np.ndarray, n: int) -> np.ndarray:
    """(M, ...) at the studio's 60 Hz -> (n, ...) at 50 Hz, linear interpolation in time."""
    t = np.arange(n) * (_motion.FPS / FPS)
    i0 = np.minimum(np.floor(t).astype(np.int64), arr.shape[0] - 1)
    i1 = np.minimum(i0 + 1, arr.shape[0] - 1)
    w = (t - i0).reshape((n,) + (1,) * (arr.ndim - 1))
    return (1.0 - w) * arr[i0] + w * arr[i1]


def _clip(subject: _body.Subject, action: str, sub: int, name: str, n: int, seed: int, centre: np.ndarray):
    """One trial's body: ``(joints (n, 32, 3), capsule ends a, b (n, C, 3), radii (C, 2))``, world mm,
    50 Hz, the Hips' mean xy on ``centre``."""
    style = "walking" if action in _WALKING else ("freestyle" if action in _FREESTYLE else "acting")
    m = int(math.ceil((n - 1) * _motion.FPS / FPS)) + 1
    mo = _motion.generate_motion(subject, f"{style}{sub}", m, _seq_rng(seed, subject.index, name, 0))
    j32 = h36m_from_studio(mo.positions, mo.rotations, subject.scale)
    a, b, r = _body.capsules(subject, mo.positions, mo.rotations)
    j32, a, b = (_resample(x, n) for x in (j32, a, b))
    shift = np.zeros(3)
    shift[:2] = centre - j32[:, 0, :2].mean(axis=0)
    return j32 + shift, a + shift, b + shift, r


# --- the archive -----------------------------------------------------------------------------------
def _render_views(lenses: list[LensMap], cams: list[Camera], a, b, r, rng, noise: MatteNoise, chunk: int = 8):
    """Yield, frame by frame, the K (H_k, W_k) masks of one trial seen by ``cams``."""
    canvases = [lens.with_pose(cam) for lens, cam in zip(lenses, cams)]
    # the studio's noise sizes are in 1920-wide pixels; the canvas is scale * 1000 wide
    ren = MatteRenderer(canvases, rng, noise, render_scale=lenses[0].scale * cams[0].width / 1920.0)
    for s in range(0, a.shape[0], chunk):
        imgs = ren.render(a[s : s + chunk], b[s : s + chunk], r, frame0=s)  # (F, K, H_c, W_c)
        views = [lens.apply(imgs[:, k]) for k, lens in enumerate(lenses)]
        for f in range(imgs.shape[0]):
            yield [v[f] for v in views]


def _write_sequence(out: Path, job: dict, cams: dict[str, Camera], lenses: dict[str, LensMap], ctx: dict) -> dict:
    """Write one trial's pose file and mask files; returns its truth record."""
    s, name, n = job["subject"], job["name"], ctx["frames"]
    subj = ctx["bodies"][s]
    j32, a, b, r = _clip(subj, job["action"], job["subaction"], name, n, ctx["seed"], ctx["centres"][s])
    defects = KNOWN_DEFECTS.get((s, name), ())
    pose = j32.copy()
    shifted_from = None
    if "shifted_gt" in defects:
        shifted_from = n // 2
        pose[shifted_from:, :, :2] += np.asarray(DAMAGE_SHIFT_MM)
    if "short_poses" in defects:
        pose = pose[: n - max(1, n // 8)]
    sdir = out / f"S{s}"
    write_pose_cdf(sdir / "MyPoseFeatures" / "D3_Positions" / f"{name}.cdf", pose)
    written = [cid for cid in CAMERA_IDS if f"no_camera:{cid}" not in defects]
    mdir = sdir / "MySegmentsMat" / "ground_truth_bs"
    writers = [MatMaskWriter(mdir / f"{name}.{cid}.mat") for cid in written]
    try:
        rng = _seq_rng(ctx["seed"], s, name, 1)
        views = _render_views([lenses[c] for c in written], [cams[c] for c in written], a, b, r, rng, ctx["noise"])
        for masks in views:
            for w, m in zip(writers, masks):
                w.add(m)
    except BaseException:
        for w in writers:
            w.abort()
        raise
    for w in writers:
        w.close()
    return {
        "subject": s,
        "name": name,
        "action": job["action"],
        "subaction": job["subaction"],
        "mask_frames": n,
        "pose_frames": int(pose.shape[0]),
        "cameras": written,
        "defects": list(defects),
        "shifted_from_frame": shifted_from,
        "shift_mm": list(DAMAGE_SHIFT_MM) if shifted_from is not None else None,
    }


def _copy_calibration(src: Path, out: Path) -> None:
    for p in sorted(src.iterdir()):
        if p.name in ("camera-parameters.json", "cameras.h5") or p.name.startswith("LICENSE"):
            shutil.copyfile(p, out / p.name)


def generate_h36m(
    out_dir: str | os.PathLike,
    *,
    subjects: Sequence[int | str] = SUBJECTS,
    actions: Iterable[str] | None = None,
    frames: int = 8,
    seed: int = 0,
    render_scale: float = 0.5,
    noise: MatteNoise | None = DEFAULT_NOISE,
    calibration: str | os.PathLike | None = None,
    progress: bool = True,
    overwrite: bool | None = None,
) -> Path:
    """Write a synthetic Human3.6M archive (see the module docstring) and return its root.

    out_dir : folder to write into (created; files of the same names are replaced).
    subjects : subset of S1, S5-S9, S11 (``1`` or ``"S1"``). actions : canonical action names or file
        spellings (``"Photo"``), None for all 15; both sub-actions of each are written.
    frames : mask frames per trial at 50 Hz, 2..:data:`~deepfuse.synth.pipeline.MAX_FRAMES`; pose
        files have as many, except the defects of :data:`KNOWN_DEFECTS`.
    seed : every body, motion and noise field derives from it; same arguments -> same bytes.
    render_scale : canvas resolution relative to the real focal length (1.0 renders at full
        resolution; the masks are always written at the real 1000 x 1002 / 1000 x 1000).
    noise : matte noise, None for clean masks. calibration : folder of the real calibration
        files (:func:`find_calibration_dir`). progress : one line per subject on stderr.
    overwrite : what to do when ``out_dir`` already holds another generated dataset (see
        :func:`deepfuse.synth.generate`): False raises ArgumentError, True first deletes what
        synth writes, None (default) logs a warning and replaces files of the same names.
    """
    from ..data.h36m import load_cameras

    out = check_out_dir(out_dir, argument_name("out_dir", "out_dir"))
    subs, n, rs = _check_args(subjects, frames, render_scale)
    seed = check_seed(seed, argument_name("seed", "seed"))
    if isinstance(actions, Iterable) and not isinstance(actions, (str, bytes, Mapping)):
        actions = list(actions)  # read once (an iterator would be used up by the first subject)
    jobs = [
        {"subject": s, "action": a, "subaction": k, "name": name}
        for s in subs
        for a, k, name in sequence_names(s, actions)
    ]
    if not jobs:
        raise ArgumentError(
            f"{argument_name('actions', 'actions')}: expected at least one Human3.6M action, got {actions!r}"
        )
    check_noise(noise, MatteNoise, argument_name("noise", "noise"))
    progress = as_bool(progress, argument_name("progress", "progress"))
    overwrite = None if overwrite is None else as_bool(overwrite, argument_name("overwrite", "overwrite"))
    where = argument_name("calibration", "calibration")
    src = find_calibration_dir(None if calibration is None else as_path(calibration, where, "folder"))
    calib = load_cameras(src / "camera-parameters.json", subs)
    from ._outdir import prepare, record_start

    request = {"dataset": "h36m", "trials": [[j["subject"], j["name"]] for j in jobs], "frames": n,
               "seed": int(seed), "render_scale": rs, "noise": noise.to_dict() if noise is not None else None}  # fmt: skip
    prepare(out, request, TRUTH_FILE, overwrite)
    out.mkdir(parents=True, exist_ok=True)
    record_start(out, request, TRUTH_FILE)  # a failure half way leaves a folder synth can clear
    _copy_calibration(src, out)
    ctx = {
        "frames": n,
        "seed": int(seed),
        "render_scale": rs,
        "noise": noise if noise is not None else MatteNoise.none(),
        "bodies": _body.make_subjects(seed, subs),
        "centres": {s: _capture_centre(list(calib[s].values())) for s in subs},
    }
    lenses = _lens_maps(calib[subs[0]], rs)  # the intrinsics are per camera, not per subject
    records: list[dict] = []
    for s in subs:
        for sub in ("MyPoseFeatures/D3_Positions", "MySegmentsMat/ground_truth_bs"):
            (out / f"S{s}" / sub).mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        mine = [j for j in jobs if j["subject"] == s]
        records.extend(_write_sequence(out, j, calib[s], lenses, ctx) for j in mine)
        if progress:
            dt = time.perf_counter() - t0
            print(f"h36m synth: S{s}: {len(mine)} trials x {n} frames in {dt:.1f} s", file=sys.stderr)
    _write_truth(out, ctx, records, request)
    return out


def _check_args(subjects: Sequence[int | str], frames: int, render_scale: float) -> tuple[list[int], int, float]:
    """Validated ``(sorted subject ids, frames, render_scale)`` of :func:`generate_h36m`: one
    subject (``1``, ``"S1"``) or several; DTypeError for a value of the wrong type."""
    where = argument_name("subjects", "subjects")
    try:
        subs = sorted(set(subject_list(subjects, where)))
    except ArgumentError:
        subs = []
    if not subs or any(s not in SEQUENCE_NAMES for s in subs):
        shown = list(subjects) if isinstance(subjects, Iterable) and not isinstance(subjects, str) else subjects
        raise ArgumentError(f"{where}: expected some of {list(SUBJECTS)} (or 'S1', ...), got {shown!r}")
    n = check_frames(frames, argument_name("frames", "frames"), 2, FPS)
    rs = float_value(render_scale)
    where = argument_name("render_scale", "render_scale")
    if rs is None or isinstance(render_scale, (bool, np.bool_)):
        raise DTypeError(f"{where}: expected a number, got {render_scale!r} ({type(render_scale).__name__})")
    check_h36m_render_scale(rs, where, render_scale)
    return subs, n, rs


#: the range of :func:`generate_h36m`'s ``render_scale``
RENDER_SCALE_RANGE = (0.05, 1.0)


def check_h36m_render_scale(rs: float, name: str, given: Any = None) -> None:
    """ArgumentError naming ``name`` unless ``rs`` is in :data:`RENDER_SCALE_RANGE`."""
    lo, hi = RENDER_SCALE_RANGE
    if not (lo <= rs <= hi):
        raise ArgumentError(f"{name}: expected a number in [{lo:g}, {hi:g}], got {rs if given is None else given!r}")


def _write_truth(out: Path, ctx: dict, records: list[dict], request: dict | None = None) -> None:
    """The generator's truth (``TRUTH_FILE``): settings, subjects, capture centres, per-trial records."""
    subs = sorted(ctx["bodies"])
    truth = {
        "seed": ctx["seed"],
        "frames": ctx["frames"],
        "fps": FPS,
        "render_scale": ctx["render_scale"],
        "noise": ctx["noise"].to_dict(),
        "subjects": {f"S{s}": ctx["bodies"][s].to_dict() for s in subs},
        "capture_centre_mm": {f"S{s}": [round(float(v), 3) for v in ctx["centres"][s]] for s in subs},
        "sequences": records,
        "request": request,
    }
    path = out / TRUTH_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(truth, indent=1, sort_keys=True) + "\n")
