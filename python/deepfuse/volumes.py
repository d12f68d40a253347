"""Volumes computed by the Rust core: multi-channel visual hulls, the probabilistic visual hull
and bone cylinders. All run in parallel with the GIL released.

Matte conventions (docs/conventions.md): a matte is an ``(H, W)`` array for one camera, with
``H, W`` equal to that camera's ``image_size`` (W, H). A pixel is foreground iff its value on the
[0, 1] scale is ``>= threshold``: ``uint8`` values are divided by 255 (threshold 0.5 -> 128),
``bool`` and floating mattes are already on [0, 1] (compared exactly, whatever their precision;
a float outside [0, 1], such as a 0-255 matte stored as floats, is an ArgumentError, NaN or
infinity a NonFiniteError), other integer dtypes must be 0/1 masks (any other value is an
ArgumentError: it has no scale). A voxel is 1 in camera k's channel iff its centre projects
(distortion included) to a foreground pixel of matte k; a centre behind the camera or outside
the image gives 0.

Kernels (``method``): ``"culled"`` (the default) decides whole blocks of voxels from uniform
regions of the mattes and projects only the voxels near silhouette boundaries; ``"plain"``
projects every voxel (the reference). Both give bit-identical results (docs/performance.md).

Bit-packed mattes (:class:`deepfuse.packed.PackedMatte`, what shards store) are voxelised
directly by :func:`multi_channel_volume_packed` / :func:`multi_channel_volume_packed_batch`,
without unpacking: the culled kernel reads only the crop, so its tables and lookups stay small.

The kernels run the widest SIMD variant the CPU offers; ``DEEPFUSE_KERNEL=auto|avx512|avx2|baseline``
forces one (all give identical volumes, bit for bit). Ctrl-C interrupts a long call
(``KeyboardInterrupt``); an output that does not fit in memory raises
:class:`~deepfuse.errors.AllocationError` (a ``MemoryError``) naming the requested size.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from . import _ext
from ._threads import resolve
from ._validate import as_float_array, caller_named, check_last_dim, check_threshold, float_value, is_bool, short_repr
from ._words import count as _count
from .errors import ArgumentError, DTypeError, GridError, ShapeError
from .geometry import Camera, VoxelGrid, camera_list
from .packed import (
    PackedMatte,
    check_mask_values,
    check_unit_matte,
    foreground,
    matte_array,
    uint8_threshold,
    unpack_matte,
)

__all__ = [
    "multi_channel_volume",
    "multi_channel_volume_batch",
    "multi_channel_volume_packed",
    "multi_channel_volume_packed_batch",
    "probabilistic_visual_hull",
    "bone_cylinders",
    "pack_cameras",
]


def pack_cameras(cameras: Sequence[Camera]) -> np.ndarray:
    """(K, 25) float64 records of the cameras for the Rust core.

    Raises :class:`~deepfuse.errors.ShapeError` for no camera, DTypeError for an entry that is
    not a :class:`Camera`.
    """
    cams = camera_list(cameras)
    if not cams:
        raise ShapeError("cameras: at least one camera is required")
    return np.ascontiguousarray(np.stack([c.packed() for c in cams]))


_check_threshold = check_threshold


def _matte_array(m: Any, name: str, cam: Camera) -> np.ndarray:
    """``m`` as an array, checked to be 2-D and of camera ``cam``'s image size."""
    a = matte_array(m, name)
    if a.ndim != 2:
        raise ShapeError(f"{name}: expected a 2-D (H, W) matte, got shape {a.shape}")
    if a.shape != (cam.height, cam.width):
        raise ShapeError(
            f"{name}: shape {a.shape} (H, W) does not match camera {cam.name!r} image_size {cam.image_size} (W, H)"
        )
    return a


def _binary_matte(m: Any, name: str, cam: Camera, threshold: float) -> tuple[np.ndarray, int]:
    """A C-contiguous uint8 view/copy of one matte and the uint8 threshold to compare with."""
    a = _matte_array(m, name, cam)
    if a.dtype == np.uint8:  # thresholded by the kernel
        return np.ascontiguousarray(a), uint8_threshold(threshold)
    if a.dtype == np.bool_:
        return np.ascontiguousarray(a).view(np.uint8), (1 if threshold > 0 else 0)
    return np.ascontiguousarray(foreground(a, threshold, name)).view(np.uint8), 1


def _binary_frame(frame: Any, name: str, cams: Sequence[Camera], threshold: float) -> list[np.ndarray]:
    """One frame's K mattes checked as the voxeliser checks them and made binary, once: what
    the hull (:class:`~deepfuse.centering.HullCenterer`, same ``threshold``) and the voxeliser
    then take without reading the values again. ``frame``: a (K, H, W) array or K mattes (host
    arrays); ``threshold``: already checked. uint8 and bool mattes are kept as they are (the
    kernel thresholds uint8; they hold no bad value), any other dtype becomes its (H, W) bool
    foreground (:func:`~deepfuse.packed.foreground`, in camera order): volumes and hull
    centres of the result are those of ``frame``, bit for bit. Errors are the voxeliser's,
    naming ``name[c]`` (ShapeError, DTypeError, NonFiniteError, ArgumentError)."""
    items = _frame_list(frame, name, len(cams))
    out = []
    for c, (m, cam) in enumerate(zip(items, cams)):
        a = _matte_array(m, f"{name}[{c}]", cam)
        out.append(a if a.dtype == np.uint8 or a.dtype == np.bool_ else foreground(a, threshold, f"{name}[{c}]"))
    return out


_METHODS = ("culled", "plain")


def _check_method(method: str) -> str:
    if method not in _METHODS:
        raise ArgumentError(f"method: expected one of {_METHODS}, got {method!r}")
    return method


def _not_a_sequence(value: Any, name: str, what: str) -> DTypeError:
    """The DTypeError for ``value`` given where ``what`` (an array or a list) is expected; a path
    gets the hint to load the images first."""
    hint = " (load the images first)" if isinstance(value, (str, bytes, os.PathLike)) else ""
    return DTypeError(f"{name}: expected {what}, got {type(value).__name__}{hint}")


def _frame_list(mattes: Any, name: str, k: int) -> list:
    """The K mattes of one frame (a (K, H, W) array or a list of K mattes) as a list; errors name
    ``name``."""
    if isinstance(mattes, np.ndarray):
        if mattes.ndim != 3:
            raise ShapeError(f"{name}: expected (K, H, W) or a list of K (H, W) mattes, got shape {mattes.shape}")
        items = list(mattes)
    elif isinstance(mattes, (list, tuple)):
        items = list(mattes)
    else:
        raise _not_a_sequence(mattes, name, "an array or a list of arrays")
    if len(items) != k:
        raise ShapeError(f"{name}: {_count(len(items), 'matte')} for {_count(k, 'camera')}")
    return items


def _grid_list(grids: Any, n: int) -> list[VoxelGrid]:
    """The N grids of a batch: ``grids`` repeated if it is one :class:`VoxelGrid`, else checked to
    be N grids of one resolution."""
    if isinstance(grids, VoxelGrid):
        return [grids] * n
    try:
        gl = list(grids)
    except TypeError as exc:
        raise DTypeError(f"grids: expected a VoxelGrid or a sequence of {n}, got {type(grids).__name__}") from exc
    if len(gl) != n:
        raise ShapeError(f"grids: {_count(len(gl), 'grid')} for {_count(n, 'frame')}")
    for i, g in enumerate(gl):
        if not isinstance(g, VoxelGrid):
            raise DTypeError(f"grids[{i}]: expected a deepfuse.VoxelGrid, got {type(g).__name__}")
    if len({g.resolution for g in gl}) > 1:
        raise GridError("grids: all grids of one batch must have the same resolution")
    return gl


def _empty_batch(grids: Any, k: int, name: str) -> np.ndarray:
    """The (0, K, R, R, R) volumes of a batch of no frames, R the resolution of ``grids`` if it is
    one :class:`VoxelGrid`; with a sequence of (no) grids R is unknown: ArgumentError naming
    ``name``, the empty argument."""
    if isinstance(grids, VoxelGrid):
        r = grids.resolution
        return np.zeros((0, k, r, r, r), dtype=np.uint8)
    raise ArgumentError(
        f"{name}: no frames, and no grids to give the resolution R of the (0, K, R, R, R) result; "
        "for an empty batch pass one VoxelGrid as grids"
    )


def multi_channel_volume_batch(
    mattes: Any,
    cameras: Sequence[Camera],
    grids: VoxelGrid | Sequence[VoxelGrid],
    threshold: float = 0.5,
    *,
    num_threads: int | None = None,
    method: str = "culled",
) -> np.ndarray:
    """Multi-channel volumes of N frames: one visual-hull channel per camera, not fused.

    mattes : (N, K, H, W) array, or a sequence of N frames, each a (K, H, W) array or a list of K
        (H_k, W_k) arrays, ``H_k, W_k`` camera k's ``image_size`` (W, H) reversed (cameras may
        differ in size). Accepted dtypes and how each is thresholded (docs/conventions.md):
        ``uint8`` on 0..255, foreground iff ``v / 255 >= threshold`` (0.5 -> ``v >= 128``);
        ``bool``, foreground where True (every pixel at ``threshold == 0``); floating on [0, 1],
        ``v >= threshold`` compared exactly in the matte's own precision (a value outside [0, 1],
        such as a 0-255 matte stored as floats, is an ArgumentError: divide it by 255 or pass
        uint8); other integer dtypes only as 0/1 masks.
    cameras : K :class:`Camera` objects (at least one), shared by all frames.
    grids : one :class:`VoxelGrid` for every frame, or a sequence of N grids of one resolution R.
    threshold : float in [0, 1], default 0.5; foreground iff the value on the [0, 1] scale is
        ``>= threshold``.
    num_threads : worker threads, an integer in 1..1024, or None (default) for the process
        default: :func:`deepfuse.set_num_threads`, else ``DEEPFUSE_NUM_THREADS``, else the number
        of cores.
    method : ``"culled"`` (default) or ``"plain"``, bit-identical (see the module docstring).
    Returns (N, K, R, R, R) uint8 in {0, 1}, indexed ``[frame, camera, i, j, k]``. No frames
        with one VoxelGrid gives (0, K, R, R, R).
    Raises (:mod:`deepfuse.errors`): ShapeError for a wrong count (mattes per frame, grids per
        frame, no camera) or a matte that is not 2-D or not its camera's size; DTypeError for a
        matte that is no array (a path: load the image first), a complex, string or object
        matte, or cameras / grids of the wrong type; ArgumentError for a threshold, method or
        num_threads out of range, float values outside [0, 1], an integer matte with values
        other than 0 and 1, or no frames with a sequence of (no) grids; NonFiniteError for NaN
        or infinity in a float matte; GridError for grids of different resolutions;
        AllocationError for an output too large for memory. Errors name the matte
        ``mattes[f][c]`` (frame f, camera c).
    """
    return mcv_batch_named(mattes, cameras, grids, threshold, None, num_threads=num_threads, method=method)


def mcv_batch_named(
    mattes: Any,
    cameras: Sequence[Camera],
    grids: VoxelGrid | Sequence[VoxelGrid],
    threshold: float,
    names: Sequence[str] | None,
    *,
    num_threads: int | None = None,
    method: str = "culled",
) -> np.ndarray:
    """:func:`multi_channel_volume_batch`, its errors calling frame f ``names[f]`` and its camera
    c's matte ``names[f][c]`` (``names`` None: ``mattes[f]`` and ``mattes[f][c]``), for a caller
    that passes on frames its own caller named otherwise: :class:`~deepfuse.Estimator` passes
    the one frame of a call, ``mattes`` (``mattes[c]``), or frame t of its batch, ``mattes[t]``,
    on as a batch of one. Not public (not in ``__all__``); ``names`` holds one name per frame."""
    _check_method(method)
    cams = camera_list(cameras)
    packed = pack_cameras(cams)
    thr = _check_threshold(threshold)
    if isinstance(mattes, np.ndarray):
        if mattes.ndim != 4:
            raise ShapeError(f"mattes: expected (N, K, H, W), got shape {mattes.shape}")
        frames = list(mattes)
    elif isinstance(mattes, (list, tuple)):
        frames = list(mattes)
    else:
        raise _not_a_sequence(mattes, "mattes", "an array or a list of frames")
    if names is None:
        names = [f"mattes[{f}]" for f in range(len(frames))]
    elif len(names) != len(frames):
        raise ArgumentError(f"names: {_count(len(names), 'name')} for {_count(len(frames), 'frame')} of mattes")
    return _mcv_frames(frames, cams, packed, thr, grids, num_threads, method, names)


def _mcv_frames(
    frames: list,
    cams: list[Camera],
    packed: np.ndarray,
    thr: float,
    grids: Any,
    num_threads: int | None,
    method: str,
    names: Sequence[str],
) -> np.ndarray:
    """The volumes of :func:`multi_channel_volume_batch` of N ``frames`` (each a (K, H, W) array or
    a list of K mattes), once ``method``, the cameras (``packed``: :func:`pack_cameras`) and the
    threshold ``thr`` are checked. The messages call frame f ``names[f]`` and its camera c's
    matte ``names[f][c]``: ``mattes[f]``, ``mattes[f][c]`` for a batch, ``mattes``, ``mattes[c]``
    for the one frame of :func:`multi_channel_volume`."""
    k = len(cams)
    n = len(frames)
    gl = _grid_list(grids, n)
    flat: list[np.ndarray] = []
    thresholds: list[int] = []
    for f, frame in enumerate(frames):
        for c, m in enumerate(_frame_list(frame, names[f], k)):
            arr, t = _binary_matte(m, f"{names[f]}[{c}]", cams[c], thr)
            flat.append(arr)
            thresholds.append(t)
    if n == 0:
        return _empty_batch(grids, k, "mattes")
    g = np.ascontiguousarray(np.stack([x.packed() for x in gl]))
    return _ext.mcv_batch(flat, thresholds, packed, g, resolve(num_threads), method)


def multi_channel_volume(
    mattes: Any,
    cameras: Sequence[Camera],
    grid: VoxelGrid,
    threshold: float = 0.5,
    *,
    num_threads: int | None = None,
    method: str = "culled",
) -> np.ndarray:
    """Multi-channel volume of one frame: one visual-hull channel per camera, not fused.

    mattes : (K, H, W) array or a list of K (H_k, W_k) arrays, one per camera, of the dtypes
        :func:`multi_channel_volume_batch` takes and thresholds (uint8 on 0..255, bool, floats
        on [0, 1], 0/1 integer masks).
    cameras : K :class:`Camera` objects (at least one).
    grid : the :class:`VoxelGrid` (R voxels a side).
    threshold : float in [0, 1], default 0.5; num_threads : 1..1024 or None (default: the process
        default, ``DEEPFUSE_NUM_THREADS``); method : ``"culled"`` (default) or ``"plain"``.
    Returns (K, R, R, R) uint8 in {0, 1}, indexed ``[camera, i, j, k]``.
    Raises as :func:`multi_channel_volume_batch` (ShapeError, DTypeError, ArgumentError,
        NonFiniteError, AllocationError), naming the matte ``mattes[c]``; DTypeError for a
        ``grid`` that is not a VoxelGrid.
    """
    if not isinstance(grid, VoxelGrid):
        raise DTypeError(f"grid: expected a deepfuse.VoxelGrid, got {type(grid).__name__}")
    cams = camera_list(cameras)
    packed = pack_cameras(cams)  # "at least one camera" before "1 matte for 0 cameras"
    frame = _frame_list(mattes, "mattes", len(cams))
    _check_method(method)
    thr = _check_threshold(threshold)
    return _mcv_frames([frame], cams, packed, thr, grid, num_threads, method, ["mattes"])[0]


def _packed_frames(frames: Any, cams: list[Camera], single: bool = False) -> list[list[PackedMatte]]:
    """``frames`` as N lists of K :class:`PackedMatte`, each checked against its camera's image size
    (``single``: one frame, whose mattes the messages call ``packed[c]``)."""
    if not isinstance(frames, (list, tuple)):
        raise DTypeError(f"frames: expected a sequence of frames of PackedMatte, got {type(frames).__name__}")
    out = []
    for f, frame in enumerate(frames):
        if not isinstance(frame, (list, tuple)):
            raise DTypeError(f"frames[{f}]: expected a sequence of {len(cams)} PackedMatte, got {type(frame).__name__}")
        if len(frame) != len(cams):
            raise ShapeError(
                f"{'packed' if single else f'frames[{f}]'}: {_count(len(frame), 'packed matte')} for "
                f"{_count(len(cams), 'camera')}"
            )
        for c, (p, cam) in enumerate(zip(frame, cams)):
            name = f"packed[{c}]" if single else f"frames[{f}][{c}]"
            if not isinstance(p, PackedMatte):
                raise DTypeError(f"{name}: expected a deepfuse.packed.PackedMatte, got {type(p).__name__}")
            if (p.width, p.height) != cam.image_size:
                raise ShapeError(
                    f"{name}: packed matte of a {p.width}x{p.height} image does not match camera {c} "
                    f"({cam.name!r}) image_size {cam.image_size} (W, H)"
                )
        out.append(list(frame))
    return out


def multi_channel_volume_packed_batch(
    frames: Sequence[Sequence[PackedMatte]],
    cameras: Sequence[Camera],
    grids: VoxelGrid | Sequence[VoxelGrid],
    *,
    num_threads: int | None = None,
    method: str = "culled",
) -> np.ndarray:
    """Multi-channel volumes of N frames of bit-packed mattes (:class:`~deepfuse.packed.PackedMatte`).

    frames : N sequences of K packed mattes, ``frames[f][c]`` for camera ``c``, each of its
        camera's ``image_size`` (already thresholded by :func:`~deepfuse.packed.pack_matte`:
        no threshold here).
    cameras : K :class:`Camera` objects (at least one); grids : one :class:`VoxelGrid` or N grids
        of one resolution R; num_threads : 1..1024 or None (default: the process default), as for
        :func:`multi_channel_volume_batch`.
    method : ``"culled"`` (default: the crops read directly) or ``"plain"`` (the reference:
        unpacked, then the plain kernel); bit-identical.
    Returns (N, K, R, R, R) uint8, exactly ``multi_channel_volume_batch`` of the unpacked
        mattes (:func:`~deepfuse.packed.unpack_matte`): a voxel whose centre rounds to a pixel
        outside a crop is 0, like one outside the image.
    Raises (:mod:`deepfuse.errors`): DTypeError for frames that are not sequences of
        PackedMatte; ShapeError for a wrong count or a packed matte of another image size than
        its camera's (naming ``frames[f][c]``); ArgumentError for a bad method or num_threads,
        or no frames with a sequence of (no) grids; GridError for grids of different
        resolutions.
    """
    return _packed_batch(frames, cameras, grids, num_threads, method, False)


def _packed_batch(
    frames: Any, cameras: Any, grids: Any, num_threads: int | None, method: str, single: bool
) -> np.ndarray:
    """:func:`multi_channel_volume_packed_batch` (``single``: called for one frame)."""
    _check_method(method)
    cams = camera_list(cameras)
    packed = pack_cameras(cams)
    fl = _packed_frames(frames, cams, single)
    n, k = len(fl), len(cams)
    gl = _grid_list(grids, n)
    if n == 0:
        return _empty_batch(grids, k, "frames")
    if method == "plain":
        full = [[unpack_matte(p) for p in frame] for frame in fl]
        return multi_channel_volume_batch(full, cams, gl, 0.5, num_threads=num_threads, method="plain")
    bits = [np.ascontiguousarray(p.bits) for frame in fl for p in frame]
    crops = np.array([(p.x0, p.y0, p.w, p.h, p.width, p.height) for frame in fl for p in frame], np.int64)
    g = np.ascontiguousarray(np.stack([x.packed() for x in gl]))
    return _ext.mcv_packed_batch(bits, crops.reshape(-1, 6), packed, g, resolve(num_threads))


def multi_channel_volume_packed(
    packed: Sequence[PackedMatte],
    cameras: Sequence[Camera],
    grid: VoxelGrid,
    *,
    num_threads: int | None = None,
    method: str = "culled",
) -> np.ndarray:
    """Multi-channel volume of one frame of K bit-packed mattes (one per camera).

    Exactly ``multi_channel_volume([unpack_matte(p) for p in packed], cameras, grid)``, without
    unpacking.

    packed : a list or tuple of K :class:`~deepfuse.packed.PackedMatte`, ``packed[c]`` of camera
        c's ``image_size``; cameras : K cameras; grid : the :class:`VoxelGrid`; num_threads,
        method : as for :func:`multi_channel_volume_packed_batch`.
    Returns (K, R, R, R) uint8 in {0, 1}.
    Raises as :func:`multi_channel_volume_packed_batch` (ShapeError, DTypeError, ArgumentError),
        naming ``packed[c]``; DTypeError for a ``grid`` that is not a VoxelGrid or ``packed``
        that is not a list or tuple.
    """
    if not isinstance(grid, VoxelGrid):
        raise DTypeError(f"grid: expected a deepfuse.VoxelGrid, got {type(grid).__name__}")
    if not isinstance(packed, (list, tuple)):
        raise DTypeError(f"packed: expected a sequence of PackedMatte, got {type(packed).__name__}")
    return _packed_batch([packed], cameras, grid, num_threads, method, True)[0]


def _prob_matte(m: Any, name: str, cam: Camera) -> np.ndarray:
    """One matte of :func:`probabilistic_visual_hull` as C-contiguous float32 foreground values on
    [0, 1]: uint8 / 255, bool and 0/1 integer masks as 0.0 / 1.0 (other integers: ArgumentError,
    :func:`~deepfuse.packed.check_mask_values`), floats as they are once checked to be finite and
    on [0, 1] (:func:`~deepfuse.packed.check_unit_matte`, the check of every float matte)."""
    a = _matte_array(m, name, cam)
    if a.dtype == np.uint8:
        return np.ascontiguousarray(a, dtype=np.float32) / np.float32(255.0)
    if np.issubdtype(a.dtype, np.floating):
        check_unit_matte(a, name)
    elif np.issubdtype(a.dtype, np.integer):
        check_mask_values(a, name)
    elif a.dtype != np.bool_:
        raise DTypeError(f"{name}: expected a numeric or bool matte, got dtype {a.dtype}")
    return np.ascontiguousarray(a, dtype=np.float32)


def probabilistic_visual_hull(
    mattes: Any, cameras: Sequence[Camera], grid: VoxelGrid, *, num_threads: int | None = None, method: str = "culled"
) -> np.ndarray:
    """Single-volume probabilistic visual hull (the representation of TotalCapture's authors).

    Voxel value = product over cameras of the matte's foreground value on [0, 1] at the voxel's
    pixel (0 where a camera does not see the voxel).

    mattes : (K, H, W) array or a list of K (H_k, W_k) arrays, as for
        :func:`multi_channel_volume`: ``uint8`` (divided by 255), ``bool`` or 0/1 integer masks
        (0.0 / 1.0), or floating probabilities on [0, 1] (used as float32).
    cameras : K cameras; grid : the :class:`VoxelGrid`; num_threads : 1..1024 or None (default:
        the process default); method : ``"culled"`` (default) or ``"plain"``, bit-identical.
    Returns (R, R, R) float32 on [0, 1].
    Raises (:mod:`deepfuse.errors`): ArgumentError for float values outside [0, 1] (a 0-255
        matte stored as floats: divide it by 255 or pass uint8), an integer matte with values
        other than 0 and 1, or a bad method or num_threads; NonFiniteError for NaN or infinity;
        ShapeError and DTypeError as for :func:`multi_channel_volume`. Errors name ``mattes[c]``.
    """
    _check_method(method)
    cams = camera_list(cameras)
    packed = pack_cameras(cams)
    if not isinstance(grid, VoxelGrid):
        raise DTypeError(f"grid: expected a deepfuse.VoxelGrid, got {type(grid).__name__}")
    frame = _frame_list(mattes, "mattes", len(cams))
    probs = [_prob_matte(m, f"mattes[{c}]", cams[c]) for c, m in enumerate(frame)]
    return _ext.pvh(probs, packed, grid.packed(), resolve(num_threads), method)


def _mm(value: Any, name: str) -> float:
    """A length argument in mm as a float: a real number (not a bool, not a string: ``float``
    took ``"70"`` as 70 mm and ``True`` as 1 mm); else :class:`DTypeError` naming ``name``. Its
    range is checked by the core."""
    f = None if is_bool(value) else float_value(value)
    if f is None:
        raise DTypeError(f"{name}: expected a number of mm, got {short_repr(value)}")
    return f


def bone_cylinders(
    starts: Any,
    directions: Any,
    grid: VoxelGrid,
    radius: float,
    max_length: float | None = None,
    *,
    num_threads: int | None = None,
) -> np.ndarray:
    """Bone-cylinder volumes (the IMU-bone layer's input).

    A voxel is 1 iff the distance from its centre to the half-line ``{a + t d : t >= 0}`` is
    ``<= radius`` mm (a round cap at the start); with ``max_length`` the ray becomes a capsule
    segment of that length.

    starts : (..., B, 3) world mm ray origins (the bones' start joints), real numbers.
    directions : (..., B, 3) world bone directions, any non-zero length (normalised here).
        The leading shapes of ``starts`` and ``directions`` broadcast.
    grid : the :class:`VoxelGrid` (R voxels a side).
    radius : cylinder radius in mm, finite and ``>= 0``.
    max_length : segment length in mm, finite and ``>= 0``, or None (default: a half-line).
    num_threads : 1..1024 or None (default: the process default, ``DEEPFUSE_NUM_THREADS``).
    Returns (..., B, R, R, R) uint8 in {0, 1}.
    Raises (:mod:`deepfuse.errors`): ArgumentError for a zero direction vector (naming
        ``directions[i]``), a negative or non-finite radius or max_length, or a bad num_threads;
        NonFiniteError for NaN or infinity in starts or directions; ShapeError for a last axis
        other than 3 or leading shapes that do not broadcast; DTypeError for a non-numeric
        array, a radius or max_length that is no number (a string, a bool), or a ``grid`` that is
        not a VoxelGrid.
    """
    if not isinstance(grid, VoxelGrid):
        raise DTypeError(f"grid: expected a deepfuse.VoxelGrid, got {type(grid).__name__}")
    s = as_float_array(starts, "starts")
    d = as_float_array(directions, "directions")
    check_last_dim(s, 3, "starts")
    check_last_dim(d, 3, "directions")
    try:
        shape = np.broadcast_shapes(s.shape, d.shape)
    except ValueError as exc:
        raise ShapeError(f"starts, directions: shapes {s.shape} and {d.shape} do not broadcast") from exc
    sb = np.ascontiguousarray(np.broadcast_to(s, shape)).reshape(-1, 3)
    db = np.ascontiguousarray(np.broadcast_to(d, shape)).reshape(-1, 3)
    rad = _mm(radius, "radius")
    ml = None if max_length is None else _mm(max_length, "max_length")
    lead = shape[:-1]
    out = caller_named(lambda: _ext.bone_cylinders(sb, db, grid.packed(), rad, ml, resolve(num_threads)),
                       starts=(s, lead, (3,)), directions=(d, lead, (3,)))  # fmt: skip
    r = grid.resolution
    return out.reshape(shape[:-1] + (r, r, r))
