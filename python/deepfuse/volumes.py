"""Volumes computed by the Rust core: multi-channel visual hulls, the probabilistic visual hull
and bone cylinders. All run in parallel with the GIL released.

Matte conventions (docs/conventions.md): a matte is an ``(H, W)`` array for one camera, with
``H, W`` equal to that camera's ``image_size`` (W, H). A pixel is foreground iff its value on the
[0, 1] scale is ``>= threshold``: ``uint8`` values are divided by 255 (threshold 0.5 -> 128),
``bool`` and floating mattes are already on [0, 1] (compared exactly, whatever their precision),
other integer dtypes must be 0/1 masks (any other value is an ArgumentError: it has no scale). A voxel is 1 in camera k's channel iff its
centre projects (distortion included) to a foreground pixel of matte k; a centre behind the
camera or outside the image gives 0.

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

from collections.abc import Sequence
from typing import Any

import numpy as np

from . import _ext
from ._threads import resolve
from ._validate import as_float_array, check_last_dim, check_threshold, float_value, is_bool, short_repr
from .errors import ArgumentError, DTypeError, GridError, NonFiniteError, ShapeError
from .geometry import Camera, VoxelGrid, camera_list
from .packed import PackedMatte, foreground, uint8_threshold, unpack_matte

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
    """(K, 25) float64 records of the cameras for the Rust core."""
    cams = camera_list(cameras)
    if not cams:
        raise ShapeError("cameras: at least one camera is required")
    return np.ascontiguousarray(np.stack([c.packed() for c in cams]))


_check_threshold = check_threshold


def _matte_array(m: Any, name: str, cam: Camera) -> np.ndarray:
    """``m`` as an array, checked to be 2-D and of camera ``cam``'s image size."""
    try:
        a = np.asarray(m)
    except Exception as exc:
        raise DTypeError(f"{name}: cannot be converted to an array ({exc})") from exc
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


_METHODS = ("culled", "plain")


def _check_method(method: str) -> str:
    if method not in _METHODS:
        raise ArgumentError(f"method: expected one of {_METHODS}, got {method!r}")
    return method


def _frame_list(mattes: Any, name: str, k: int) -> list:
    if isinstance(mattes, np.ndarray):
        if mattes.ndim != 3:
            raise ShapeError(f"{name}: expected (K, H, W) or a list of K (H, W) mattes, got shape {mattes.shape}")
        items = list(mattes)
    elif isinstance(mattes, (list, tuple)):
        items = list(mattes)
    else:
        raise DTypeError(f"{name}: expected an array or a list of arrays, got {type(mattes).__name__}")
    if len(items) != k:
        raise ShapeError(f"{name}: {len(items)} mattes for {k} cameras")
    return items


def _grid_list(grids: Any, n: int) -> list[VoxelGrid]:
    if isinstance(grids, VoxelGrid):
        return [grids] * n
    try:
        gl = list(grids)
    except TypeError as exc:
        raise DTypeError(f"grids: expected a VoxelGrid or a sequence of {n}, got {type(grids).__name__}") from exc
    if len(gl) != n:
        raise ShapeError(f"grids: {len(gl)} grids for {n} frames")
    for i, g in enumerate(gl):
        if not isinstance(g, VoxelGrid):
            raise DTypeError(f"grids[{i}]: expected a deepfuse.VoxelGrid, got {type(g).__name__}")
    if len({g.resolution for g in gl}) > 1:
        raise GridError("grids: all grids of one batch must have the same resolution")
    return gl


def multi_channel_volume_batch(
    mattes: Any,
    cameras: Sequence[Camera],
    grids: VoxelGrid | Sequence[VoxelGrid],
    threshold: float = 0.5,
    *,
    num_threads: int | None = None,
    method: str = "culled",
) -> np.ndarray:
    """Multi-channel volumes of N frames.

    mattes : (N, K, H, W) array, or a sequence of N frames each a (K, H, W) array or a list of K
        (H_k, W_k) arrays (cameras may differ in size).
    cameras : K :class:`Camera` objects (shared by all frames).
    grids : one :class:`VoxelGrid` for every frame, or N grids of one resolution R.
    method : ``"culled"`` (default) or ``"plain"``, bit-identical (see the module docstring).
    Returns (N, K, R, R, R) uint8 in {0, 1}, indexed ``[frame, camera, i, j, k]``.
    """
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
        raise DTypeError(f"mattes: expected an array or a list of frames, got {type(mattes).__name__}")
    return _mcv_frames(frames, cams, packed, thr, grids, num_threads, method, single=False)


def _mcv_frames(
    frames: list,
    cams: list[Camera],
    packed: np.ndarray,
    thr: float,
    grids: Any,
    num_threads: int | None,
    method: str,
    single: bool,
) -> np.ndarray:
    """The volumes of :func:`multi_channel_volume_batch` of N ``frames`` (each a (K, H, W) array or
    a list of K mattes), once ``method``, the cameras (``packed``: :func:`pack_cameras`) and the
    threshold ``thr`` are checked. ``single``: the one frame of :func:`multi_channel_volume`,
    whose mattes the messages call ``mattes[c]`` (else ``mattes[f][c]``, f the frame)."""
    k = len(cams)
    n = len(frames)
    gl = _grid_list(grids, n)
    flat: list[np.ndarray] = []
    thresholds: list[int] = []
    for f, frame in enumerate(frames):
        for c, m in enumerate(_frame_list(frame, "mattes" if single else f"mattes[{f}]", k)):
            arr, t = _binary_matte(m, f"mattes[{c}]" if single else f"mattes[{f}][{c}]", cams[c], thr)
            flat.append(arr)
            thresholds.append(t)
    if n == 0:
        r = grids.resolution if isinstance(grids, VoxelGrid) else 0
        return np.zeros((0, k, r, r, r), dtype=np.uint8)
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

    mattes : (K, H, W) array or a list of K (H_k, W_k) arrays; cameras : K cameras;
    grid : the :class:`VoxelGrid` (R voxels a side); method : ``"culled"`` or ``"plain"``.
    Returns (K, R, R, R) uint8 in {0, 1}.
    """
    if not isinstance(grid, VoxelGrid):
        raise DTypeError(f"grid: expected a deepfuse.VoxelGrid, got {type(grid).__name__}")
    cams = camera_list(cameras)
    frame = _frame_list(mattes, "mattes", len(cams))
    _check_method(method)
    packed, thr = pack_cameras(cams), _check_threshold(threshold)
    return _mcv_frames([frame], cams, packed, thr, grid, num_threads, method, single=True)[0]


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
                f"{'packed' if single else f'frames[{f}]'}: {len(frame)} packed mattes for {len(cams)} cameras"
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
        camera's ``image_size``. cameras, grids : as for :func:`multi_channel_volume_batch`.
    method : ``"culled"`` (default: the crops read directly) or ``"plain"`` (the reference:
        unpacked, then the plain kernel); bit-identical.
    Returns (N, K, R, R, R) uint8, exactly ``multi_channel_volume_batch`` of the unpacked
    mattes (:func:`~deepfuse.packed.unpack_matte`): a voxel whose centre rounds to a pixel outside
    a crop is 0, like one outside the image.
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
        r = grids.resolution if isinstance(grids, VoxelGrid) else 0
        return np.zeros((0, k, r, r, r), dtype=np.uint8)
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
    unpacking. Returns (K, R, R, R) uint8 in {0, 1}; see :func:`multi_channel_volume_packed_batch`.
    """
    if not isinstance(grid, VoxelGrid):
        raise DTypeError(f"grid: expected a deepfuse.VoxelGrid, got {type(grid).__name__}")
    if not isinstance(packed, (list, tuple)):
        raise DTypeError(f"packed: expected a sequence of PackedMatte, got {type(packed).__name__}")
    return _packed_batch([packed], cameras, grid, num_threads, method, True)[0]


def _prob_matte(m: Any, name: str, cam: Camera) -> np.ndarray:
    a = _matte_array(m, name, cam)
    if a.dtype == np.uint8:
        return np.ascontiguousarray(a, dtype=np.float32) / np.float32(255.0)
    if a.dtype == np.bool_ or np.issubdtype(a.dtype, np.integer):
        p = np.ascontiguousarray(a, dtype=np.float32)
    elif np.issubdtype(a.dtype, np.floating):
        p = np.ascontiguousarray(a, dtype=np.float32)
    else:
        raise DTypeError(f"{name}: expected a numeric or bool matte, got dtype {a.dtype}")
    if not np.all(np.isfinite(p)):
        raise NonFiniteError(f"{name}: holds NaN or infinity")
    if p.size and (p.min() < 0 or p.max() > 1):
        raise ArgumentError(f"{name}: foreground probabilities must lie in [0, 1], got range [{p.min()}, {p.max()}]")
    return p


def probabilistic_visual_hull(
    mattes: Any, cameras: Sequence[Camera], grid: VoxelGrid, *, num_threads: int | None = None, method: str = "culled"
) -> np.ndarray:
    """Single-volume probabilistic visual hull (the representation of TotalCapture's authors).

    Voxel value = product over cameras of the matte's foreground value on [0, 1] at the voxel's
    pixel (uint8 / 255; 0 where a camera does not see the voxel). mattes as for
    :func:`multi_channel_volume`; method : ``"culled"`` or ``"plain"``, bit-identical.
    Returns (R, R, R) float32.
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

    starts : (..., B, 3) world mm ray origins (the bones' start joints); directions : (..., B, 3)
    world bone directions (normalised here; zero vectors raise). Leading shapes broadcast.
    A voxel is 1 iff the distance from its centre to the half-line ``{a + t d : t >= 0}`` is
    ``<= radius`` mm (a round cap at the start); with ``max_length`` (mm) the ray becomes a
    capsule segment of that length. Returns (..., B, R, R, R) uint8.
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
    out = _ext.bone_cylinders(sb, db, grid.packed(), rad, ml, resolve(num_threads))
    r = grid.resolution
    return out.reshape(shape[:-1] + (r, r, r))
