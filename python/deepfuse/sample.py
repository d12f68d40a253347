"""The one frame type every data source yields, and the input contract between training and inference.

:class:`Sample` is what the TotalCapture reader, the Human3.6M reader, the synthetic generator's
output (read back through the TotalCapture reader) and the shard reader all produce: one frame,
in the canonical world frame (millimetres, +z up, quaternions w-first; see docs/conventions.md).
Fields a source does not have are ``None``.

:class:`InputSpec` fixes everything about how samples become model input (grid resolution and
voxel size, cameras, joints, matte threshold, centring mode, pooling, the bone-direction table).
Training writes it into the weights file; inference reads it back, so a model is always fed the
way it was trained.

Subjects are plain integers everywhere (``1`` for TotalCapture's ``s1`` and for Human3.6M's
``S1``); :func:`subject_id` turns any spelling into that integer and :func:`subject_label` back
into ``"S1"`` for reports.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from collections.abc import Iterable, Mapping
from collections.abc import Set as AbstractSet
from dataclasses import dataclass
from typing import Any, TypeGuard

import numpy as np

from ._validate import as_bool, as_float_array, check_finite, check_int, float_value, int_value, short_repr
from .errors import ArgumentError, DeepfuseError, DTypeError, GridError, NonFiniteError, ShapeError
from .geometry import camera_list

__all__ = [
    "Sample",
    "InputSpec",
    "subject_id",
    "subject_label",
    "partial_flags",
    "CENTER_MODES",
    "DATASETS",
    "JOINT_SETS",
    "POOLINGS",
    "joint_set_for",
    "VOLUMES",
]

#: Grid-centre modes: ``gt`` (ground-truth root, for reproduction only), ``gt_bbox`` (centre of the
#: ground-truth joints' bounding box, reproduction only), ``hull`` (centroid of a coarse visual
#: hull: the default for evaluation and live use), ``previous`` (tracking).
CENTER_MODES: tuple[str, ...] = ("gt", "gt_bbox", "hull", "previous")
#: Model input volumes: the multi-channel volume (one channel per camera) or the probabilistic
#: visual hull (one channel).
VOLUMES: tuple[str, ...] = ("mcv", "pvh")
#: Dataset families a sample can come from.
DATASETS: tuple[str, ...] = ("totalcapture", "h36m")
#: Joint tables a model predicts (:attr:`InputSpec.joint_set`): ``tc21``, the 21 TotalCapture
#: joints of :data:`deepfuse.skeleton.TC_JOINTS`, or ``h36m17``, the 17 Human3.6M joints of
#: :data:`deepfuse.skeleton.H36M_17` (the names of the first joint set
#: :func:`deepfuse.metrics.default_joint_sets` reports for 21 and 17 joints).
JOINT_SETS: tuple[str, ...] = ("tc21", "h36m17")
#: How the computed volume is pooled to the model's input resolution (:attr:`InputSpec.pooling`).
POOLINGS: tuple[str, ...] = ("mean", "max")


def joint_set_for(num_joints: int) -> str:
    """The :data:`JOINT_SETS` name a model of ``num_joints`` joints is written with: ``tc21`` for
    21 (TotalCapture), ``h36m17`` otherwise (the rule of every spec the trainer, inference and
    old weights files produce). ``num_joints``: an integer >= 1 (an integral float such as
    ``21.0`` is taken); a bool, None or a string is a :class:`~deepfuse.errors.DTypeError`, a
    fraction, NaN or an infinity an :class:`~deepfuse.errors.ArgumentError`."""
    return "tc21" if check_int(num_joints, "num_joints", 1) == 21 else "h36m17"


_SUBJECT_RE = re.compile(r"^\s*[sS]?\s*(\d+)\s*$")


def subject_id(subject: Any) -> int:
    """The integer id of a subject given as ``3``, ``"3"``, ``"s3"`` or ``"S3"``.

    Raises :class:`~deepfuse.errors.ArgumentError` for anything else (``"S"``, ``"x1"``, ``-1``).
    """
    if isinstance(subject, (bool, np.bool_)):
        raise ArgumentError(f"subject: expected an integer or 'S<n>', got {subject!r}")
    if isinstance(subject, (int, np.integer)):
        value = int(subject)
    else:
        m = _SUBJECT_RE.match(str(subject))
        if m is None:
            raise ArgumentError(f"subject: expected an integer or 'S<n>', got {subject!r}")
        value = int(m.group(1))
    if value < 0:
        raise ArgumentError(f"subject: must be >= 0, got {subject!r}")
    return value


def subject_label(subject: Any) -> str:
    """``"S<n>"`` for a subject given in any spelling :func:`subject_id` accepts."""
    return f"S{subject_id(subject)}"


def partial_flags(joints: Any, cameras: Any, present: Any = None) -> np.ndarray:
    """True where some joint projects outside some present camera's image (or lies behind it).

    joints : (..., J, 3) world mm, real numbers; cameras : K :class:`~deepfuse.Camera` (one
    camera is taken as a list of one); present : (K,) bools or 0/1 (default all): absent
    cameras are not looked at. Returns a bool array of shape ``joints.shape[:-2]`` (a 0-d array
    for one (J, 3) frame: ``bool()`` it). Errors name the argument: :class:`DTypeError` for
    non-numeric or complex joints and for anything but cameras, :class:`ShapeError` for wrong
    shapes, :class:`ArgumentError` for a ``present`` value other than 0/1.
    """
    j = as_float_array(joints, "joints")  # DTypeError for complex, strings, objects, ragged lists
    if j.ndim < 2 or j.shape[-1] != 3:
        raise ShapeError(f"joints: expected shape (..., J, 3), got {j.shape}")
    cams = camera_list(cameras)
    use = np.ones(len(cams), dtype=bool) if present is None else _flag_array(present, "present")
    if use.shape != (len(cams),):
        raise ShapeError(f"present: expected shape ({len(cams)},), got {use.shape}")
    out = np.zeros(j.shape[:-2], dtype=bool)
    for cam, on in zip(cams, use):
        if on:
            _, vis = cam.pixels(j)
            out |= ~np.all(vis, axis=-1)
    return out


def _flag_array(value: Any, name: str) -> np.ndarray:
    """``value`` (any shape) as a bool array: bools, or real numbers that are all exactly 0 or 1
    (a 0/1 integer or float mask; a bool array is returned as it is, not copied). Errors name
    ``name``: :class:`DTypeError` for strings, objects, complex numbers or ragged lists,
    :class:`ArgumentError` (with the index of the first) for any other value (0.5, 2, NaN).
    One vectorised comparison: cheap enough for per-frame use."""
    try:
        a = np.asarray(value)
    except Exception as exc:  # ragged lists and the like
        raise DTypeError(f"{name}: expected an array of True/False (or 0/1), got {short_repr(value)}") from exc
    if a.dtype.kind == "b":
        return a
    if a.dtype.kind not in "iuf":
        raise DTypeError(f"{name}: expected an array of True/False (or 0/1), got dtype {a.dtype}")
    bad = (a != 0) & (a != 1)  # NaN is neither
    if bad.any():
        i = tuple(int(x) for x in np.argwhere(bad)[0])
        where = "".join(f"[{x}]" for x in i)
        raise ArgumentError(f"{name}{where}: expected True/False or 0/1, got {a[i].item()!r}")
    return np.asarray(a, dtype=bool)


def _frame_index(value: Any) -> int:
    """``Sample.frame`` as an int: a Python or numpy integer, or a real number with an integral
    value (``2.0``, a 0-d array); :class:`DTypeError` for a non-number (None, a string, a bool),
    :class:`ArgumentError` for a fraction, NaN or infinity (``int()`` truncated 1.7 to 1)."""
    v = int_value(value)
    if v is not None:
        return v
    error = DTypeError if _real(value) is None else ArgumentError
    raise error(f"Sample.frame: expected an integer frame index, got {short_repr(value)}")


def _yaw(value: Any) -> float:
    """``Sample.yaw`` as a float: a real number other than a bool (Python, numpy, a 0-d array or
    tensor); :class:`DTypeError` for anything else (None, ``"0.5"``, True), :class:`NonFiniteError`
    for NaN or infinity."""
    v = _real(value)
    if v is None:
        raise DTypeError(f"Sample.yaw: expected a real number of radians, got {short_repr(value)}")
    if not math.isfinite(v):
        raise NonFiniteError(f"Sample.yaw: must be finite, got {v}")
    return v


def _check_mattes(value: Any) -> None:
    """:class:`DTypeError` unless ``value`` is None or a sized, indexable container of K mattes
    (a (K, H, W) array or tensor, a tuple or list of K (H, W) arrays): a generator or iterator
    (no length, read once), a string (one "matte" per character), a mapping, a set or a 0-d
    array is refused; an array or tensor that is not 3-D (one (H, W) matte, whose rows would be
    counted as cameras, or a batch of frames) is a :class:`ShapeError`. The mattes themselves
    are checked where they are used."""
    if value is None:
        return
    ok = not isinstance(value, (str, bytes, Mapping, AbstractSet)) and hasattr(value, "__getitem__")
    if ok:
        try:
            len(value)
        except TypeError:  # a 0-d array or tensor
            ok = False
    if not ok:
        raise DTypeError(
            "Sample.mattes: expected a (K, H, W) array or a sequence of K (H, W) arrays (or None), "
            f"got {type(value).__name__}"
        )
    shape = getattr(value, "shape", None)  # arrays and tensors (a list or tuple holds K mattes)
    if shape is not None and not isinstance(value, (list, tuple)) and len(shape) != 3:
        raise ShapeError(
            f"Sample.mattes: expected a (K, H, W) array (one matte per camera), got a {len(shape)}-D array "
            f"{tuple(int(s) for s in shape)}"
        )


def _opt_array(name: str, value: Any, shape: tuple[int | None, ...], dtype: Any) -> np.ndarray | None:
    """``value`` as a read-only array of ``dtype`` whose shape matches ``shape`` (None = any size);
    for ``dtype=bool``, bools or 0/1 values only (:func:`_flag_array`)."""
    if value is None:
        return None
    if dtype is bool:
        arr = np.array(_flag_array(value, f"Sample.{name}"), dtype=dtype, copy=True)
    else:  # complex, string or object input raises instead of being cast
        arr = np.array(as_float_array(value, f"Sample.{name}", dtype=dtype), copy=True)
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        want = "(" + ", ".join("n" if s is None else str(s) for s in shape) + ")"
        raise ShapeError(f"Sample.{name}: expected shape {want}, got {arr.shape}")
    arr.flags.writeable = False
    return arr


def _is_array_like(x: object) -> TypeGuard[Iterable[Any]]:
    """True for an iterable that can stand for an array: not a string (it would be split into
    letters), a set or a mapping (no order)."""
    return isinstance(x, Iterable) and not isinstance(x, (str, bytes, Mapping, AbstractSet))


def _real(x: Any) -> float | None:
    """``x`` as a float if it is a real number other than a bool (see :func:`float_value`), else None."""
    return None if isinstance(x, (bool, np.bool_)) else float_value(x)


@dataclass(frozen=True, eq=False)
class Sample:
    """One frame from any source, in the canonical world frame (mm, +z up, w-first quaternions).

    Attributes
    ----------
    subject : int
        Subject id (TotalCapture ``s3`` and Human3.6M ``S3`` are both ``3``).
    sequence : str
        Sequence name as the dataset spells it (``"walking2"``, ``"Directions 1"``).
    frame : int
        0-based frame index within the sequence (after the reader's alignment).
    dataset : str
        ``"totalcapture"`` or ``"h36m"`` (:data:`DATASETS`).
    action : str or None
        Canonical action name for per-action reports, :func:`deepfuse.skeleton.action_of` of the
        sequence (Human3.6M ``"TakingPhoto"`` for ``"Photo 1"``, TotalCapture ``"walking"``).
    cameras : tuple of :class:`~deepfuse.Camera`
        The K cameras, in channel order (may be empty for a shard sample that only carries volumes).
    mattes : (K, H, W) uint8 array, tuple of K (H_k, W_k) arrays, or None
        Silhouette mattes, one per camera (foreground >= 128; an absent camera's entry is an
        all-zero matte and ``camera_mask`` says it is absent).
    camera_mask : (K,) bool array or None
        True where the camera's channel exists; None means all present.
    bone_quats : (B, 4) float64 or None
        Global bone orientations from the IMUs (w-first, bone frame -> world), B = 13 on TotalCapture.
    joints : (J, 3) float64 or None
        Ground-truth joint positions, world mm (21 TotalCapture joints, 17 Human3.6M joints).
    joint_quats : (J, 4) float64 or None
        Ground-truth joint-local -> world orientations (TotalCapture only).
    joints_raw : (N, 3) float64 or None
        All joints the dataset has, world mm (Human3.6M: the 32 of ``D3_Positions``).
    mcv : (K, R, R, R) uint8 (array, or a tensor already on the model's device) or None
        A precomputed multi-channel volume (shards): ``mcv[c, i, j, k]`` is camera ``c`` at voxel
        ``(i, j, k)`` of ``grid()``.
    center : (3,) float64 or None
        Grid centre in world mm where the source fixed one (shards; ``center_mode`` says how).
    yaw : float
        Grid yaw in radians about +z (0 unless the source rotated the grid).
    center_mode : str or None
        How ``center`` was chosen (:data:`CENTER_MODES`).
    partial : bool or None
        True if some joint projects outside some camera's image.
    seen : bool or None
        True for subjects seen in training (TotalCapture S1-S3).

    Every field is checked on construction (also by :meth:`replace`); an invalid one raises an
    error naming it (``Sample.<field>: ...``), nothing is silently cast: ``frame`` must be an
    integer (``2.0`` is taken, ``1.7`` is an :class:`~deepfuse.errors.ArgumentError`), ``sequence``
    a ``str`` (numpy's ``str_`` included; None is no sequence name), ``yaw`` a
    finite real number, ``partial`` / ``seen`` bools or 0/1 (Python, numpy or 0-d arrays),
    ``camera_mask`` bools or 0/1 values, ``cameras`` a :class:`~deepfuse.Camera` or a sequence of
    them (one camera is taken as a tuple of one) and ``mattes`` an array or a sequence (not a
    generator). A value of the wrong type raises :class:`~deepfuse.errors.DTypeError`.
    """

    subject: int
    sequence: str
    frame: int
    dataset: str = "totalcapture"
    action: str | None = None
    cameras: tuple = ()
    mattes: Any = None
    camera_mask: np.ndarray | None = None
    bone_quats: np.ndarray | None = None
    joints: np.ndarray | None = None
    joint_quats: np.ndarray | None = None
    joints_raw: np.ndarray | None = None
    mcv: np.ndarray | None = None
    center: np.ndarray | None = None
    yaw: float = 0.0
    center_mode: str | None = None
    partial: bool | None = None
    seen: bool | None = None

    def __post_init__(self) -> None:
        put = object.__setattr__
        put(self, "subject", subject_id(self.subject))
        if not isinstance(self.sequence, str):  # str() would make None "None"
            raise DTypeError(f"Sample.sequence: expected a sequence name (str), got {short_repr(self.sequence)}")
        put(self, "sequence", str(self.sequence))  # numpy's str_ -> str
        put(self, "frame", _frame_index(self.frame))
        if self.dataset not in DATASETS:
            raise ArgumentError(f"Sample.dataset: expected one of {DATASETS}, got {self.dataset!r}")
        if self.center_mode is not None and self.center_mode not in CENTER_MODES:
            raise ArgumentError(f"Sample.center_mode: expected one of {CENTER_MODES}, got {self.center_mode!r}")
        put(self, "cameras", tuple(camera_list(self.cameras, "Sample.cameras")))
        _check_mattes(self.mattes)
        put(self, "yaw", _yaw(self.yaw))
        put(self, "bone_quats", _opt_array("bone_quats", self.bone_quats, (None, 4), np.float64))
        put(self, "joints", _opt_array("joints", self.joints, (None, 3), np.float64))
        put(self, "joint_quats", _opt_array("joint_quats", self.joint_quats, (None, 4), np.float64))
        put(self, "joints_raw", _opt_array("joints_raw", self.joints_raw, (None, 3), np.float64))
        put(self, "center", _opt_array("center", self.center, (3,), np.float64))
        put(self, "camera_mask", _opt_array("camera_mask", self.camera_mask, (None,), bool))
        if self.mcv is not None:  # an array, or a tensor already on the model's device (kept as it is)
            shape = tuple(np.shape(self.mcv))  # .shape: no copy off the device
            if len(shape) != 4 or not (shape[1] == shape[2] == shape[3]):
                raise ShapeError(f"Sample.mcv: expected shape (K, R, R, R), got {shape}")
        for name in ("partial", "seen"):
            v = getattr(self, name)
            if v is not None:
                put(self, name, as_bool(v, f"Sample.{name}"))
        self._check_camera_count()

    def _check_camera_count(self) -> None:
        counts = {}
        if self.cameras:
            counts["cameras"] = len(self.cameras)
        if self.mattes is not None:
            counts["mattes"] = len(self.mattes)
        if self.camera_mask is not None:
            counts["camera_mask"] = len(self.camera_mask)
        if self.mcv is not None:
            counts["mcv"] = int(np.shape(self.mcv)[0])
        if len(set(counts.values())) > 1:
            raise ShapeError(f"Sample: the camera counts disagree: {counts}")

    @property
    def num_cameras(self) -> int:
        """K, from whichever of cameras / mattes / mcv / camera_mask the sample carries (0 if none)."""
        for v in (self.cameras, self.mattes, self.mcv, self.camera_mask):
            if v is not None and len(v):
                return len(v)
        return 0

    @property
    def present(self) -> np.ndarray:
        """(K,) bool: which camera channels exist (all True when ``camera_mask`` is None)."""
        if self.camera_mask is not None:
            return self.camera_mask
        return np.ones(self.num_cameras, dtype=bool)

    @property
    def camera_names(self) -> tuple[str, ...]:
        """The cameras' names in channel order (``"cam1"``, ``"54138969"``, ...)."""
        return tuple(c.name for c in self.cameras)

    @property
    def label(self) -> str:
        """``"S3/walking2#120"``: where the frame comes from, for messages and reports."""
        return f"{subject_label(self.subject)}/{self.sequence}#{self.frame}"

    def replace(self, **changes: Any) -> Sample:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class InputSpec:
    """How samples become model input; written into the weights by training, read by inference.

    Attributes
    ----------
    resolution : int
        Voxels per side of the multi-channel volume that is computed (before pooling to the model's
        input resolution; must be a multiple of it).
    voxel_size : float
        Voxel edge in mm (64 x 35 mm = a 2.24 m cube).
    num_cameras : int
        K, the number of MCV channels.
    camera_names : tuple of str
        Names of the cameras in channel order (may be empty when unknown).
    num_joints : int
        J, joints the model predicts.
    joint_set : str
        Which joint table ``num_joints`` indexes (:data:`JOINT_SETS`): ``"tc21"`` (TotalCapture)
        or ``"h36m17"``. Not checked against ``num_joints`` (weights files and datasets write
        ``"h36m17"`` for every joint count other than 21).
    threshold : float
        Matte foreground threshold on the [0, 1] scale (0.5 = uint8 128).
    center : str
        Grid-centre mode used to feed the model (:data:`CENTER_MODES`).
    pooling : str
        How the MCV is pooled to the model's input resolution (:data:`POOLINGS`): ``"mean"`` or ``"max"``.
    bone_directions : tuple of (x, y, z) or None
        The ``o_b`` table, unit bone direction per IMU in the bone's own frame (None: no IMU input).
    volume : str
        What the network sees (:data:`VOLUMES`): ``"mcv"``, the K-channel multi-channel volume (the
        paper), or ``"pvh"``, one channel holding the probabilistic visual hull of the thresholded
        mattes, the product over the cameras present (absent or shut cameras leave the product), so
        the model's stem takes :attr:`input_channels` channels.

    Every field is checked on construction (also by :func:`dataclasses.replace`,
    :meth:`from_dict` and :meth:`from_json`); an invalid one raises an error naming it
    (``InputSpec.<field>: ...``): :class:`~deepfuse.errors.ArgumentError` for a bad value,
    :class:`~deepfuse.errors.DTypeError` / :class:`~deepfuse.errors.ShapeError` /
    :class:`~deepfuse.errors.NonFiniteError` for a wrongly typed, shaped or non-finite
    ``camera_names`` or ``bone_directions`` (:meth:`from_dict` raises ArgumentError for all).
    """

    resolution: int = 64
    voxel_size: float = 35.0
    num_cameras: int = 8
    camera_names: tuple[str, ...] = ()
    num_joints: int = 21
    joint_set: str = "tc21"
    threshold: float = 0.5
    center: str = "hull"
    pooling: str = "mean"
    bone_directions: tuple[tuple[float, float, float], ...] | None = None
    volume: str = "mcv"

    def __post_init__(self) -> None:
        # The one place every field is checked (the constructor, dataclasses.replace, from_dict and
        # from_json all come here); each error names its field as ``InputSpec.<field>``.
        put = object.__setattr__
        for name in ("resolution", "num_cameras", "num_joints"):
            v = int_value(getattr(self, name))
            if v is None or v < 1:
                raise ArgumentError(f"InputSpec.{name}: must be a positive integer, got {getattr(self, name)!r}")
            put(self, name, v)
        vs = _real(self.voxel_size)
        if vs is None or not np.isfinite(vs) or vs <= 0:
            raise ArgumentError(f"InputSpec.voxel_size: must be a positive number of mm, got {self.voxel_size!r}")
        put(self, "voxel_size", vs)
        thr = _real(self.threshold)
        if thr is None or not 0.0 < thr <= 1.0:
            raise ArgumentError(f"InputSpec.threshold: must be in (0, 1], got {self.threshold!r}")
        put(self, "threshold", thr)
        for name, options in (("joint_set", JOINT_SETS), ("center", CENTER_MODES), ("pooling", POOLINGS),
                              ("volume", VOLUMES)):  # fmt: skip
            v = getattr(self, name)
            if not isinstance(v, str) or v not in options:
                raise ArgumentError(f"InputSpec.{name}: expected one of {list(options)}, got {v!r}")
        put(self, "camera_names", self._checked_names())
        if self.bone_directions is not None:
            put(self, "bone_directions", self._checked_table())

    def _checked_names(self) -> tuple[str, ...]:
        """``camera_names`` as a tuple of str: none, or one string per camera, in order."""
        names = self.camera_names
        bad = f"InputSpec.camera_names: expected an array of name strings, got {names!r}"
        if not _is_array_like(names):
            raise DTypeError(bad)
        try:
            names = tuple(names)
        except TypeError:  # a 0-d array, an object whose iteration fails
            raise DTypeError(bad) from None
        if not all(isinstance(n, str) for n in names):
            raise DTypeError(bad)
        if names and len(names) != self.num_cameras:
            raise ArgumentError(f"InputSpec.camera_names: {len(names)} names for {self.num_cameras} cameras")
        return tuple(str(n) for n in names)

    def _checked_table(self) -> tuple[tuple[float, float, float], ...]:
        """``bone_directions`` as a tuple of B >= 1 finite, non-zero (x, y, z) float rows."""
        # The field holds whatever the caller passed (a list, an ndarray, ...) until this check.
        raw: object = self.bone_directions
        bad = f"InputSpec.bone_directions: expected an array of (x, y, z) arrays, got {raw!r}"
        if not _is_array_like(raw):
            raise DTypeError(bad)
        table: np.ndarray | list[Any]
        if isinstance(raw, np.ndarray):
            table = raw
        else:
            try:
                table = list(raw)
            except TypeError:  # an object whose iteration fails
                raise DTypeError(bad) from None
            for b, row in enumerate(table):
                if not _is_array_like(row):
                    raise DTypeError(f"InputSpec.bone_directions[{b}]: expected an (x, y, z) array, got {row!r}")
        arr = as_float_array(table, "InputSpec.bone_directions")
        if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] < 1:
            raise ShapeError(f"InputSpec.bone_directions: expected a finite (B, 3) table with B >= 1, got {arr.shape}")
        if isinstance(table, np.ndarray):
            booleans = table.dtype.kind == "b"
        else:
            booleans = any(isinstance(x, (bool, np.bool_)) for row in table for x in row)
        if booleans:
            raise DTypeError("InputSpec.bone_directions: expected real numbers, got booleans")
        if not np.all(np.isfinite(arr)):
            b = int(np.argwhere(~np.isfinite(arr))[0, 0])
            raise NonFiniteError(f"InputSpec.bone_directions[{b}]: non-finite direction {arr[b].tolist()}")
        zero = np.all(arr == 0, axis=1)
        if zero.any():
            b = int(np.argmax(zero))
            raise ArgumentError(f"InputSpec.bone_directions[{b}]: zero direction (the table holds unit directions)")
        return tuple((float(row[0]), float(row[1]), float(row[2])) for row in arr)

    @property
    def input_channels(self) -> int:
        """Channels of the network input: K for the MCV, 1 for the probabilistic visual hull."""
        return self.num_cameras if self.volume == "mcv" else 1

    def pool_factor(self, config: Any) -> int:
        """How many computed voxels per side the model's input voxel pools (a power of two).

        config : the model's :class:`~deepfuse.model.DeepFuseConfig` (``input_resolution``,
        ``voxel_size``). Raises :class:`~deepfuse.errors.GridError` when the spec's cube
        (``resolution x voxel_size`` mm) is not the model's or the ratio is not a power of two.
        """
        r, ri = self.resolution, int(config.input_resolution)
        f = r // ri
        if r % ri or f < 1 or f & (f - 1):
            raise GridError(
                f"InputSpec: {r}^3 voxels cannot be pooled to the model's {ri}^3 input (the ratio must be a power of two)"
            )
        if abs(self.voxel_size * r - float(config.voxel_size) * ri) > 1e-6:
            raise GridError(
                f"InputSpec: the cube of {r} x {self.voxel_size:g} mm differs from the model's "
                f"{ri} x {float(config.voxel_size):g} mm"
            )
        return f

    def check_grid(self, resolution: int, voxel_size: float, source: Any) -> None:
        """Raise :class:`~deepfuse.errors.GridError` naming ``source`` unless volumes of
        ``resolution``^3 voxels of ``voxel_size`` mm are what this spec feeds the model."""
        if int(resolution) != self.resolution or abs(float(voxel_size) - self.voxel_size) > 1e-9:
            raise GridError(
                f"{source}: volumes of {int(resolution)}^3 x {float(voxel_size):g} mm, but the model was trained on "
                f"{self.resolution}^3 x {self.voxel_size:g} mm (convert the data again with that grid)"
            )

    def grid(self, center: Any, yaw: float = 0.0) -> Any:
        """The :class:`~deepfuse.VoxelGrid` of this spec centred at ``center`` (3,) mm, ``yaw`` radians.

        ``center`` may have any shape holding three values (``(3,)``, ``(1, 3)``, ``(3, 1)``); one
        of another size raises :class:`~deepfuse.errors.ShapeError`, a non-numeric one
        :class:`~deepfuse.errors.DTypeError`, a non-finite one
        :class:`~deepfuse.errors.NonFiniteError` (each naming ``center``); ``yaw`` is checked by
        :class:`~deepfuse.VoxelGrid`.
        """
        from .geometry import VoxelGrid

        c = as_float_array(center, "center")  # DTypeError for strings, complex, objects, ragged lists
        if c.size != 3:
            raise ShapeError(f"center: expected 3 coordinates (shape (3,)), got shape {c.shape}")
        c = c.reshape(3)
        check_finite(c, "center")
        return VoxelGrid((float(c[0]), float(c[1]), float(c[2])), yaw, self.resolution, self.voxel_size)

    @property
    def bone_table(self) -> np.ndarray | None:
        """``bone_directions`` as a (B, 3) float64 array (None without IMU input)."""
        return None if self.bone_directions is None else np.array(self.bone_directions, dtype=np.float64)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (tuples become lists)."""
        d = dataclasses.asdict(self)
        d["camera_names"] = list(self.camera_names)
        if self.bone_directions is not None:
            d["bone_directions"] = [list(r) for r in self.bone_directions]
        return d

    def to_json(self) -> str:
        """Canonical JSON (sorted keys): what training stores in the weights' metadata."""
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> InputSpec:
        """Inverse of :meth:`to_dict`; unknown keys are an error (a newer or foreign file), missing
        ones take their defaults (files from before a field existed).

        Anything wrong raises :class:`~deepfuse.errors.ArgumentError` naming the field
        (``InputSpec.joint_set: expected one of [...], got 5``), whatever the constructor would
        raise for the same value (a wrongly typed or shaped field is a malformed description).
        """
        if not isinstance(d, Mapping):
            raise ArgumentError(f"InputSpec: expected a dict of fields, got {type(d).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known, key=str)
        if unknown:
            raise ArgumentError(f"InputSpec: unknown field(s) {unknown}")
        try:
            return cls(**d)
        except DeepfuseError as exc:
            if isinstance(exc, ArgumentError):
                raise
            raise ArgumentError(str(exc)) from exc

    @classmethod
    def from_json(cls, text: str) -> InputSpec:
        """Inverse of :meth:`to_json`; :class:`~deepfuse.errors.ArgumentError` for text that is not
        the JSON of an InputSpec (a syntax error names its line and column; a wrongly typed or
        invalid field names the field, as :meth:`from_dict`)."""
        try:
            d = json.loads(text)
        except (TypeError, ValueError) as exc:
            raise ArgumentError(f"InputSpec: not valid JSON ({exc})") from exc
        return cls.from_dict(d)
