"""The DeepFuse network (Huang et al., WACV 2020) in PyTorch: one file, one config dataclass.

Pipeline (docs/model.md)::

    MCV (B, K, R, R, R)  --stage 1: stem + residual 3D blocks + 3D hourglass-->  heatmaps1 (B, J, D, D, D)
    heatmaps1 --soft-argmax--> J1 (B, J, 3)
    J1 (start joints) + IMU bone directions (B, 13, 3) --IMU-bone layer--> bones (B, 13, D, D, D)
    [pooled MCV, heatmaps1, bones] --stage 2: hourglass--> heatmaps2 --soft-argmax--> J2 (B, J, 3)

Frames and units (a contract with the training code)
----------------------------------------------------
Everything here lives in the **grid-local frame**: millimetres relative to the grid centre, along
the grid's own axes, ``local = Rz(yaw)^T (p_world - center)``. Bone directions must be given in
the same frame (``VoxelGrid.to_grid_frame``). Voxel index ``i`` of a grid of resolution ``R`` and
voxel size ``s`` has local coordinate ``(i - (R-1)/2) * s`` -- the voxel-centre formula of docs/conventions.md with
centre 0 and yaw 0, so ``VoxelGrid(center, yaw, D, s).to_world(idx)`` maps heatmap indices to world
mm and ``to_world(local_to_index(local, D, s))`` maps local predictions to world mm. The heatmap
grid of an input grid ``(R, s)`` is ``(D, s * R / D)``, i.e. ``grid.downsample(R // D)``.

Quick start::

    cfg = DeepFuseConfig.small()
    net = DeepFuse(cfg)
    out = net(mcv, bone_dirs)              # mcv (B, 8, 32, 32, 32) uint8, bone_dirs (B, 13, 3)
    loss = net.loss(out, target_local)     # target_local (B, 21, 3) mm
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any, cast

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from ._validate import check_int as _check_int
from ._validate import float_value as _float_value
from ._validate import short_repr as _short
from .errors import ArgumentError, DTypeError, ShapeError
from .geometry import index_to_local, local_to_index
from .skeleton import IMU_BONE_START, TC_JOINTS

__all__ = [
    "DeepFuseConfig",
    "DeepFuse",
    "soft_argmax_3d",
    "hard_argmax_3d",
    "index_to_local",
    "local_to_index",
    "bone_volumes",
    "gaussian_heatmaps",
    "heatmap_mse_loss",
    "pose_loss",
]

HEADS = ("soft", "hard", "fc")


# ----------------------------------------------------------------------------------------------
# Pure functions (index <-> local mm come from deepfuse.geometry): soft/hard argmax, bone volumes, Gaussian targets, losses
# ----------------------------------------------------------------------------------------------


def _check_real_tensor(x: Any, name: str) -> None:
    """:class:`DTypeError` naming ``name`` unless ``x`` is a real (integer, float or bool) torch
    tensor: shape-free and sync-free, cheap enough for every forward pass."""
    if not isinstance(x, torch.Tensor):
        raise DTypeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if x.is_complex():
        raise DTypeError(f"{name}: expected a real tensor, got {x.dtype}")


def real_tensor(x: Any, name: str) -> torch.Tensor:
    """``x`` as a tensor: a real (bool, integer or float) tensor as it is, a numpy array or nested
    list as a CPU tensor of its dtype (as :func:`deepfuse.inference.model_input` takes volumes); else
    :class:`DTypeError` naming ``name``. Only the dtype is looked at (no device sync)."""
    if not isinstance(x, torch.Tensor):
        if x is None or isinstance(x, (str, bytes)):
            raise DTypeError(f"{name}: expected a tensor or numeric array, got {type(x).__name__}")
        try:
            arr = np.asarray(x)
        except Exception as exc:  # ragged lists and the like
            raise DTypeError(f"{name}: cannot be converted to a numeric array ({exc})") from exc
        if arr.dtype.kind not in "biuf":
            raise DTypeError(f"{name}: expected a real numeric array, got dtype {arr.dtype}")
        x = torch.as_tensor(np.ascontiguousarray(arr, dtype=arr.dtype.newbyteorder("=")))
    if x.is_complex():
        raise DTypeError(f"{name}: expected a real tensor, got {x.dtype}")
    return x


def _real_at_least(value: Any, low: float, strict: bool = False) -> bool:
    """Whether ``value`` is a real number (no bool, string or array) ``>= low`` (``> low`` if
    ``strict``); NaN never is."""
    v = _float_value(value)
    if v is None or _is_bool(value):
        return False
    return v > low if strict else v >= low


def _limit(name: str) -> Any:
    """The most :class:`DeepFuseConfig` takes for its field ``name``, the one table
    :data:`deepfuse.train_config.MODEL_FIELD_LIMITS` (1024 voxels a side, ``theta`` up to 1e6)."""
    from .train_config import MODEL_FIELD_LIMITS  # on use, as DeepFuseConfig._check_limits

    return MODEL_FIELD_LIMITS[name]


def _check_heatmaps(heatmaps: Any, name: str, dtypes: str = "real") -> None:
    """Type, dtype and shape checks of a (B, J, D1, D2, D3) heatmap tensor (no look at the values,
    so no device sync): :class:`DTypeError` naming ``name`` for a non-tensor, a complex tensor
    and, with ``dtypes`` ``"floating"``, a non-floating one (``"numeric"``: a bool one);
    :class:`ShapeError` for another number of dimensions or an empty grid (a D of 0; an empty
    batch or joint axis is fine)."""
    _check_real_tensor(heatmaps, name)
    if dtypes == "floating" and not heatmaps.is_floating_point():
        raise DTypeError(f"{name}: expected a floating-point tensor, got {heatmaps.dtype}")
    if dtypes == "numeric" and heatmaps.dtype == torch.bool:
        raise DTypeError(f"{name}: expected an integer or floating-point tensor, got {heatmaps.dtype}")
    if heatmaps.dim() != 5:
        raise ShapeError(f"{name}: expected shape (B, J, D, D, D), got {tuple(heatmaps.shape)}")
    if 0 in heatmaps.shape[2:]:
        raise ShapeError(
            f"{name}: expected a non-empty grid (B, J, D, D, D) with every D >= 1, got {tuple(heatmaps.shape)}"
        )


def _grid_resolution(resolution: Any, where: str) -> int:
    """``resolution`` as an int in 1..1024 (the most a grid has, :func:`_limit`): a Python or
    NumPy integer, no bool or float; else :class:`ArgumentError` ``"<where>: resolution must be
    an integer in 1..1024, got <value>"``."""
    most = _limit("heatmap_resolution")
    if _is_bool(resolution) or not isinstance(resolution, numbers.Integral) or not 1 <= int(resolution) <= most:
        raise ArgumentError(f"{where}: resolution must be an integer in 1..{most}, got {_short(resolution)}")
    return int(resolution)


def _finite_mm(value: Any, where: str, name: str, strict: bool = True, what: str = "") -> float:
    """``value`` as a finite float > 0 (``>= 0`` unless ``strict``): a real number, no bool, string
    or array of one or more dimensions; else :class:`ArgumentError` ``"<where>: <name> must be
    <what>a finite number > 0 mm, got <value>"``."""
    v = None if _is_bool(value) else _float_value(value)
    if v is None or not math.isfinite(v) or not (v > 0.0 if strict else v >= 0.0):
        raise ArgumentError(
            f"{where}: {name} must be {what}a finite number {'>' if strict else '>='} 0 mm, got {_short(value)}"
        )
    return v


def soft_argmax_3d(heatmaps: torch.Tensor, theta: float = 3.0) -> torch.Tensor:
    """Differentiable 3D soft-argmax: ``sum_v softmax(theta * h)_v * index_v``.

    heatmaps : (B, J, D1, D2, D3) float, unnormalised scores.
    theta : softmax temperature multiplier (paper default 3; larger -> closer to hard argmax),
        a finite number in (0, 1e6] (the range of ``DeepFuseConfig.theta``).
    Returns (B, J, 3) continuous voxel indices ``(i, j, k)`` in the heatmap's index space, in
    float64 for float64 heatmaps and float32 otherwise (also under autocast: 16-bit heatmaps
    are upcast); (0, J, 3) for an empty batch. Convert to mm with :func:`index_to_local`.

    Only types, dtypes and shapes are checked (no device sync): a ``heatmaps`` that is no
    floating-point torch tensor raises :class:`~deepfuse.errors.DTypeError`, another number of
    dimensions or an empty grid (a D of 0) :class:`~deepfuse.errors.ShapeError`, a bad
    ``theta`` :class:`~deepfuse.errors.ArgumentError`.
    """
    _check_heatmaps(heatmaps, "soft_argmax_3d: heatmaps", "floating")
    most = _limit("theta")
    t = None if _is_bool(theta) or isinstance(theta, torch.Tensor) else _float_value(theta)  # float(): a sync
    if t is None or not 0.0 < t <= most:  # NaN fails too
        shown = f"{most:.0e}".replace("e+0", "e")
        raise ArgumentError(f"soft_argmax_3d: theta must be a finite number in (0, {shown}], got {_short(theta)}")
    b, j, d1, d2, d3 = heatmaps.shape
    h = heatmaps if heatmaps.dtype in (torch.float32, torch.float64) else heatmaps.float()
    # the voxel count is spelled out: reshape(b, j, -1) is ambiguous for an empty batch (b == 0)
    p = torch.softmax(t * h.reshape(b, j, d1 * d2 * d3), dim=-1).reshape(b, j, d1, d2, d3)
    coords = []
    for axis, n in ((2, d1), (3, d2), (4, d3)):
        other = tuple(a for a in (2, 3, 4) if a != axis)
        marginal = p.sum(dim=other)  # (B, J, n)
        # elementwise product + sum, not a matmul, so autocast cannot drop it to 16-bit precision
        coords.append((marginal * torch.arange(n, device=p.device, dtype=p.dtype)).sum(dim=-1))
    return torch.stack(coords, dim=-1)


def hard_argmax_3d(heatmaps: torch.Tensor) -> torch.Tensor:
    """Index of each heatmap's maximum (first one on ties), not differentiable.

    heatmaps : (B, J, D1, D2, D3) integer or float. Returns (B, J, 3) float32 indices ``(i, j, k)``
    (whole numbers), (0, J, 3) for an empty batch. A ``heatmaps`` that is no torch tensor, or a
    bool or complex one, raises :class:`~deepfuse.errors.DTypeError`; another number of
    dimensions or an empty grid (a D of 0) :class:`~deepfuse.errors.ShapeError`.
    """
    _check_heatmaps(heatmaps, "hard_argmax_3d: heatmaps", "numeric")
    b, j, d1, d2, d3 = heatmaps.shape
    flat = heatmaps.detach().reshape(b, j, d1 * d2 * d3).argmax(dim=-1)  # not -1: ambiguous for b == 0
    i = flat // (d2 * d3)
    jj = (flat // d3) % d2
    k = flat % d3
    return torch.stack([i, jj, k], dim=-1).to(torch.float32)


def _axis_centres(resolution: int, voxel_size: float, like: torch.Tensor) -> torch.Tensor:
    """(resolution,) local mm voxel-centre coordinates along one axis, dtype/device of ``like``."""
    idx = torch.arange(resolution, device=like.device, dtype=like.dtype)
    return index_to_local(idx, resolution, voxel_size)


def bone_volumes(
    starts: torch.Tensor,
    directions: torch.Tensor,
    resolution: int,
    voxel_size: float,
    radius: float,
    max_length: float | None = None,
    soft: bool = False,
    temperature: float = 17.5,
) -> torch.Tensor:
    """The IMU-bone layer: one volume per bone ray on a centred, unrotated grid (batched, torch).

    starts : (..., 3) ray start points (the bone's start joint), grid-local mm.
    directions : (..., 3) bone directions in the grid-local frame, same shape as ``starts``. They
        are normalised here; a zero row means "no IMU" and gives an all-zero volume.
    resolution, voxel_size : the grid (``D`` voxels of ``voxel_size`` mm, centre 0, yaw 0).
    radius : mm. max_length : None for a half-line, else the ray is the segment ``t in [0, L]``
        (a capsule). soft, temperature : see below.
    Returns (..., D, D, D) volumes on the inputs' device, in their floating dtype (float32 for
    integer inputs), indexed ``[..., i, j, k]``.

    With ``soft=False`` a voxel is 1 iff the distance from its centre to the half-line
    ``{a + t d : t >= 0}`` (or the segment) is <= ``radius``: a round cap at the start joint.
    It is computed in float64 and equals ``deepfuse.bone_cylinders(starts, directions,
    VoxelGrid((0, 0, 0), 0.0, D, voxel_size), radius, max_length)`` except for voxels whose
    distance is within ~1e-6 mm of the radius. No gradient flows (inputs are detached).

    With ``soft=True`` the value is ``sigmoid((radius - distance) / temperature)`` (temperature
    in mm), differentiable with respect to ``starts``; thresholding it at 0.5 gives the binary
    volume (up to rounding at the boundary).

    Raises :class:`~deepfuse.errors.DTypeError` for inputs that are not real torch tensors and a
    ``soft`` that is no bool, :class:`~deepfuse.errors.ShapeError` for mismatched shapes and
    :class:`~deepfuse.errors.ArgumentError` for a bad resolution (an integer in 1..1024), voxel
    size, radius, length or temperature (finite numbers; each naming the argument).
    """
    for name, t in (("starts", starts), ("directions", directions)):
        _check_real_tensor(t, f"bone_volumes: {name}")
    if starts.shape != directions.shape or starts.shape[-1:] != (3,):
        raise ShapeError(
            f"bone_volumes: starts and directions must both have shape (..., 3), got "
            f"{tuple(starts.shape)} and {tuple(directions.shape)}"
        )
    resolution = _grid_resolution(resolution, "bone_volumes")
    voxel_size = _finite_mm(voxel_size, "bone_volumes", "voxel_size")
    radius = _finite_mm(radius, "bone_volumes", "radius", strict=False)
    if max_length is not None:
        max_length = _finite_mm(max_length, "bone_volumes", "max_length", strict=False, what="None or ")
    if not _is_bool(soft):
        raise DTypeError(f"bone_volumes: soft must be True or False, got {_short(soft)}")
    if soft:
        temperature = _finite_mm(temperature, "bone_volumes", "temperature")
    out_dtype = starts.dtype if starts.is_floating_point() else torch.float32
    lead = starts.shape[:-1]
    a = starts.reshape(-1, 3).to(torch.float64)
    d = directions.reshape(-1, 3).detach().to(torch.float64)
    if not soft:
        a = a.detach()
    norm = d.norm(dim=-1, keepdim=True)
    present = (norm[:, 0] > 0).to(torch.float64)
    d = d / norm.clamp_min(1e-300)
    c = _axis_centres(resolution, voxel_size, a)  # (D,)
    v = c[None, None, :] - a[:, :, None]  # (M, 3, D): per-axis offsets of voxel centres from a
    # Everything is separable per axis: t = sum_x v_x d_x and |v|^2 = sum_x v_x^2.
    tv = v * d[:, :, None]
    t = tv[:, 0, :, None, None] + tv[:, 1, None, :, None] + tv[:, 2, None, None, :]  # (M, D, D, D)
    v2 = v * v
    vv = v2[:, 0, :, None, None] + v2[:, 1, None, :, None] + v2[:, 2, None, None, :]
    tc = t.clamp(min=0.0) if max_length is None else t.clamp(0.0, float(max_length))
    # |v - tc d|^2 with |d| = 1
    dist2 = vv - 2.0 * tc * t + tc * tc
    if soft:
        dist = dist2.clamp_min(1e-12).sqrt()
        vol = torch.sigmoid((radius - dist) / temperature)
    else:
        vol = (dist2 <= radius * radius).to(torch.float64)  # inf for a radius over 1e154: every voxel
    vol = vol * present[:, None, None, None]
    return vol.to(out_dtype).reshape(*lead, resolution, resolution, resolution)


def gaussian_heatmaps(targets_local: torch.Tensor, resolution: int, voxel_size: float, sigma: float) -> torch.Tensor:
    """Gaussian heatmap targets for the "hard" head: ``exp(-|c_v - p|^2 / (2 sigma^2))``, peak 1.

    targets_local : (B, J, 3) grid-local mm. resolution, voxel_size : the heatmap grid (``D``
    voxels of ``voxel_size`` mm, centre 0, yaw 0; voxel ``v`` has the centre ``c_v =
    (v - (D-1)/2) voxel_size``, so the peak sits at the target's continuous index
    :func:`local_to_index`). sigma : mm (the model's default ``heatmap_sigma`` is one heatmap
    voxel). Returns (B, J, D, D, D) in the targets' floating dtype (float32 otherwise).

    Raises :class:`~deepfuse.errors.DTypeError` for targets that are not a real torch tensor,
    :class:`~deepfuse.errors.ShapeError` for a bad shape and
    :class:`~deepfuse.errors.ArgumentError` for a bad resolution (an integer in 1..1024), voxel
    size or sigma (finite numbers > 0; a ``sigma`` of 0 divided by zero: NaN at a target on a
    voxel centre, 0 everywhere else).
    """
    _check_real_tensor(targets_local, "gaussian_heatmaps: targets_local")
    t = targets_local if targets_local.is_floating_point() else targets_local.float()
    if t.dim() != 3 or t.shape[-1] != 3:
        raise ShapeError(f"gaussian_heatmaps: targets_local must be (B, J, 3), got {tuple(t.shape)}")
    resolution = _grid_resolution(resolution, "gaussian_heatmaps")
    voxel_size = _finite_mm(voxel_size, "gaussian_heatmaps", "voxel_size")
    sigma = _finite_mm(sigma, "gaussian_heatmaps", "sigma")
    c = _axis_centres(resolution, voxel_size, t)  # (D,)
    g = torch.exp(-((c - t[..., None]) ** 2) / (2.0 * sigma * sigma))  # (B, J, 3, D)
    return g[:, :, 0, :, None, None] * g[:, :, 1, None, :, None] * g[:, :, 2, None, None, :]


def _check_pair(pred: Any, target: Any, where: str) -> None:
    """Both real torch tensors (:class:`DTypeError` naming ``<where>: pred`` / ``target``) of one
    shape (:class:`ShapeError` ``"<where>: shapes differ"``); dtypes and devices may differ."""
    _check_real_tensor(pred, f"{where}: pred")
    _check_real_tensor(target, f"{where}: target")
    if pred.shape != target.shape:
        raise ShapeError(f"{where}: shapes differ: {tuple(pred.shape)} vs {tuple(target.shape)}")


def heatmap_mse_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Heatmap MSE: mean over voxels, sum over joints, mean over the batch.

    pred, target : (B, J, D, D, D) real tensors. Returns a scalar tensor (at least float32).
    Raises :class:`~deepfuse.errors.DTypeError` for an argument that is no real torch tensor,
    :class:`~deepfuse.errors.ShapeError` for shapes that differ, another number of dimensions or
    an empty grid (a D of 0).
    """
    _check_pair(pred, target, "heatmap_mse_loss")
    _check_heatmaps(pred, "heatmap_mse_loss: pred, target")
    dt = torch.promote_types(pred.dtype, torch.float32)  # never accumulate in 16 bits
    return ((pred.to(dt) - target.to(dt)) ** 2).mean(dim=(2, 3, 4)).sum(dim=1).mean()


def pose_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``sum_j |pred_j - target_j|^2`` (mm^2), mean over the batch. pred, target : (B, J, 3).
    Returns a scalar tensor (at least float32).

    pred and target are real torch tensors: :class:`~deepfuse.errors.DTypeError` for another
    argument, :class:`~deepfuse.errors.ShapeError` for shapes that differ or are not (B, J, 3)."""
    _check_pair(pred, target, "pose_loss")
    if pred.dim() != 3 or pred.shape[-1] != 3:
        raise ShapeError(f"pose_loss: pred, target: expected shape (B, J, 3), got {tuple(pred.shape)}")
    dt = torch.promote_types(pred.dtype, torch.float32)
    return ((pred.to(dt) - target.to(dt)) ** 2).sum(dim=(1, 2)).mean()


# ----------------------------------------------------------------------------------------------
# Configuration
# ----------------------------------------------------------------------------------------------


#: What None means for each optional mm field of :class:`DeepFuseConfig` (for messages).
_DEFAULT_MM = {
    "heatmap_sigma": "one heatmap voxel",
    "bone_radius": "one heatmap voxel",
    "bone_temperature": "a quarter heatmap voxel",
}


def _is_bool(value: Any) -> bool:
    """Whether ``value`` is a Python or NumPy bool (never a number here)."""
    return isinstance(value, (bool, np.bool_))


#: The integer and the real fields of :class:`DeepFuseConfig` with an upper limit.
_INT_FIELDS = ("num_cameras", "num_joints", "num_imus", "input_resolution", "heatmap_resolution", "fc_pool",
               "stem_channels", "channels", "channel_increase", "depth", "num_blocks")  # fmt: skip
_REAL_FIELDS = ("voxel_size", "heatmap_sigma", "bone_radius", "bone_max_length", "bone_temperature", "theta",
                "loss_scale")  # fmt: skip


def _config_int(name: str, value: Any, what: str, lowest: int | None = None, message: str | None = None) -> int:
    """``DeepFuseConfig.<name>`` as an ``int`` (>= ``lowest`` unless None) by
    :func:`deepfuse._validate.check_int`: an integer (Python or NumPy) or a real number holding
    one. DTypeError for a non-number or a bool, ArgumentError for a fraction, a non-finite number
    or a value below ``lowest``, reading ``"DeepFuseConfig.<name>: must be <what>, got <value>"``
    (``message``: this text instead)."""
    return _check_int(value, f"DeepFuseConfig.{name}", lowest, requirement=f"must be {what}", message=message)


def _config_real(name: str, value: Any, what: str) -> float:
    """``DeepFuseConfig.<name>`` as a float (inf for a number too large for one; the caller
    checks the range): DTypeError naming the field for a non-number or a bool."""
    if _is_bool(value) or not isinstance(value, numbers.Real):
        raise DTypeError(f"DeepFuseConfig.{name}: must be {what}, got {_short(value)}")
    try:
        return float(value)
    except OverflowError:
        return -math.inf if value < 0 else math.inf


def _config_bool(name: str, value: Any) -> bool:
    """``DeepFuseConfig.<name>`` as a ``bool``: DTypeError naming the field for anything else."""
    if not _is_bool(value):
        raise DTypeError(f"DeepFuseConfig.{name}: must be True or False, got {_short(value)}")
    return bool(value)


def _config_joint_indices(value: Any) -> tuple[int, ...]:
    """``DeepFuseConfig.imu_bone_start`` as a tuple of ``int``: a sequence of integers (Python or
    NumPy, or floats holding one). DTypeError for a non-sequence (a string included) or an entry
    that is no number, ArgumentError for a fractional or non-finite entry."""
    msg = f"DeepFuseConfig.imu_bone_start: must be a sequence of joint indices (or None), got {_short(value)}"
    if isinstance(value, (str, bytes, Mapping)) or not isinstance(value, Iterable):
        raise DTypeError(msg)
    try:
        entries = tuple(value)
    except TypeError:  # an Iterable that cannot be iterated (a 0-d NumPy array)
        raise DTypeError(msg) from None
    msg = f"DeepFuseConfig.imu_bone_start: indices must be integers, got {_short(entries)}"
    return tuple(_config_int("imu_bone_start", i, "", message=msg) for i in entries)


@dataclass
class DeepFuseConfig:
    """Everything that defines a DeepFuse network; ``to_dict``/``from_dict`` for checkpoints.

    Geometry: the input MCV is ``(num_cameras, R, R, R)`` with ``R = input_resolution`` voxels of
    ``voxel_size`` mm; heatmaps and bone volumes are ``D = heatmap_resolution`` voxels of
    ``voxel_size * R / D`` mm (:attr:`heatmap_voxel_size`). ``R / D`` must be a power of two.

    Network: ``stem_channels`` wide 3^3 conv on the MCV with stride ``stem_stride`` (1 or 2),
    max-pool / residual steps down to ``D`` ending at width ``channels``, ``num_blocks`` residual
    3D blocks, then per stage one 3D hourglass with ``depth`` pooling levels whose width grows by
    ``channel_increase`` per level. ``stage2_features`` also hands stage-1 features to stage 2
    (1x1 conv, as between stacked hourglasses); the stage-2 input is always
    ``[max-pooled MCV (K), heatmaps1 (J), bone volumes (num_imus)]``.

    Head: ``"soft"`` (soft-argmax with ``theta``), ``"hard"`` (trained on Gaussian heatmaps of
    ``heatmap_sigma`` mm with MSE, argmax at inference), ``"fc"`` (heatmap channels average-pooled
    to ``fc_pool^3`` cells, then a linear layer to mm; ``fc_pool=1`` is a global pool).

    IMU-bone layer: ``bone_radius`` mm (default one heatmap voxel), ``bone_max_length`` (None:
    half-lines), ``soft_bones`` (sigmoid of ``(radius - distance) / bone_temperature``, lets the
    stage-2 loss reach stage 1 through J1; binary volumes pass no gradient), ``imu_bone_start``
    (start joint of each of the ``num_imus`` bones; None: ``skeleton.IMU_BONE_START`` for the 21
    TotalCapture joints). ``vision_only`` feeds zeros instead of bone volumes (same capacity: a
    fair ablation). ``num_imus=0`` is a network without an IMU-bone layer (no bone inputs at all,
    so ``vision_only`` is set):
    a vision-only config whose joints have no default start table (Human3.6M's 17) gets it
    automatically, since it has no fusion counterpart to be compared with.

    Training knobs stored for the trainer: ``random_shut_p`` (Random Shut probability) and
    ``loss_scale`` (see :meth:`DeepFuse.loss`).
    """

    num_cameras: int = 8
    num_joints: int = 21
    input_resolution: int = 64
    voxel_size: float = 35.0
    heatmap_resolution: int = 32
    stem_channels: int = 32
    stem_stride: int = 1
    channels: int = 64
    channel_increase: int = 32
    depth: int = 3
    num_blocks: int = 1
    stage2_features: bool = True
    head: str = "soft"
    theta: float = 3.0
    heatmap_sigma: float | None = None  # mm; None -> one heatmap voxel
    fc_pool: int = 4
    vision_only: bool = False
    num_imus: int = 13
    imu_bone_start: tuple[int, ...] | None = None
    bone_radius: float | None = None  # mm; None -> one heatmap voxel
    bone_max_length: float | None = None
    soft_bones: bool = False
    bone_temperature: float | None = None  # mm; None -> a quarter heatmap voxel
    random_shut_p: float = 0.2
    loss_scale: float = 1e-6

    def __post_init__(self) -> None:
        """Check every field (:class:`~deepfuse.errors.DTypeError` for a wrong type,
        :class:`~deepfuse.errors.ArgumentError` for a bad value, both naming the field) and
        normalise: integer fields to ``int``, flags to ``bool``, ``imu_bone_start`` to a tuple of
        ``int``, the mm fields ``voxel_size`` / ``heatmap_sigma`` / ``bone_radius`` /
        ``bone_temperature`` to ``float`` (None resolved to its default)."""
        for name in ("num_cameras", "num_joints", "input_resolution", "heatmap_resolution",
                     "stem_channels", "channels", "num_imus", "fc_pool"):  # fmt: skip
            lowest = 0 if name == "num_imus" else 1
            what = "a non-negative integer" if lowest == 0 else "a positive integer"
            setattr(self, name, _config_int(name, getattr(self, name), what, lowest))
        for name in ("channel_increase", "depth", "num_blocks"):
            setattr(self, name, _config_int(name, getattr(self, name), "a non-negative integer", 0))
        for name in ("stage2_features", "vision_only", "soft_bones"):
            setattr(self, name, _config_bool(name, getattr(self, name)))
        self._check_limits(_INT_FIELDS)
        self._resolve_bone_start()
        r, d = self.input_resolution, self.heatmap_resolution
        f = r // d
        if r % d or f & (f - 1):
            raise ArgumentError(
                "DeepFuseConfig: input_resolution / heatmap_resolution must be a power of two, "
                f"got {_short(r)} / {_short(d)}"
            )
        stride_msg = f"DeepFuseConfig.stem_stride: must be 1 or 2 (and <= {_short(f)}), got {_short(self.stem_stride)}"
        self.stem_stride = _config_int("stem_stride", self.stem_stride, "1 or 2", 1, message=stride_msg)
        if self.stem_stride not in (1, 2) or self.stem_stride > f:
            raise ArgumentError(stride_msg)
        # 2**depth > d (depth >= d.bit_length()) leaves < 2 voxels: refused before computing the power
        if self.depth >= d.bit_length() or d % (2**self.depth) or d // (2**self.depth) < 2:
            raise ArgumentError(
                f"DeepFuseConfig.depth: heatmap_resolution {_short(d)} must be divisible by 2**depth with at "
                f"least 2 voxels left at the bottom, got depth={_short(self.depth)}"
            )
        if not isinstance(self.head, str):
            raise DTypeError(f"DeepFuseConfig.head: expected one of {HEADS}, got {_short(self.head)}")
        if self.head not in HEADS:
            raise ArgumentError(f"DeepFuseConfig.head: expected one of {HEADS}, got {_short(self.head)}")
        theta = _config_real("theta", self.theta, "a finite number > 0")
        if not (math.isfinite(theta) and theta > 0):
            raise ArgumentError(f"DeepFuseConfig.theta: must be a finite number > 0, got {_short(self.theta)}")
        if d % self.fc_pool:
            raise ArgumentError(
                f"DeepFuseConfig.fc_pool: must divide heatmap_resolution {_short(d)}, got {_short(self.fc_pool)}"
            )
        starts = self.imu_bone_start
        assert starts is not None  # _resolve_bone_start filled it
        if len(starts) != self.num_imus:
            raise ArgumentError(
                f"DeepFuseConfig.imu_bone_start: needs num_imus={_short(self.num_imus)} entries, got {len(starts)}"
            )
        if any(not 0 <= i < self.num_joints for i in starts):
            raise ArgumentError(
                f"DeepFuseConfig.imu_bone_start: indices must be in [0, {_short(self.num_joints)}), "
                f"got {_short(self.imu_bone_start)}"
            )
        p = _config_real("random_shut_p", self.random_shut_p, "in [0, 1]")
        if not 0 <= p <= 1:
            raise ArgumentError(f"DeepFuseConfig.random_shut_p: must be in [0, 1], got {_short(self.random_shut_p)}")
        scale = _config_real("loss_scale", self.loss_scale, "a finite number > 0")
        if not (math.isfinite(scale) and scale > 0):  # <= 0: gradient ascent or no training
            raise ArgumentError(
                f"DeepFuseConfig.loss_scale: must be a finite number > 0, got {_short(self.loss_scale)}"
            )
        if self.bone_max_length is not None:
            what = "a finite number > 0 (or None: half-lines)"
            length = _config_real("bone_max_length", self.bone_max_length, what)
            if not (math.isfinite(length) and length > 0):
                raise ArgumentError(
                    f"DeepFuseConfig.bone_max_length: must be {what}, got {_short(self.bone_max_length)}"
                )
        voxel_size = _config_real("voxel_size", self.voxel_size, "a finite number > 0")
        if not (math.isfinite(voxel_size) and voxel_size > 0):
            raise ArgumentError(
                f"DeepFuseConfig.voxel_size: must be a finite number > 0, got {_short(self.voxel_size)}"
            )
        self.voxel_size = voxel_size
        hv = self.heatmap_voxel_size  # resolutions are <= 1024 here (_check_limits), so no int overflows a float
        if not (math.isfinite(hv) and hv > 0):
            raise ArgumentError(
                "DeepFuseConfig.voxel_size: the heatmap voxel size voxel_size * input_resolution / "
                f"heatmap_resolution must be a finite number > 0, got {hv!r}"
            )
        # a default derived from the grid (one heatmap voxel) is not the user's value to limit
        defaulted = {k for k in ("heatmap_sigma", "bone_radius", "bone_temperature") if getattr(self, k) is None}
        for key, default, bound in (("heatmap_sigma", hv, "> 0"), ("bone_radius", hv, ">= 0"),
                                    ("bone_temperature", hv / 4, "> 0")):  # fmt: skip
            want = f"a finite number {bound} (or None: {_DEFAULT_MM[key]})"
            given = getattr(self, key)
            value = default if given is None else _config_real(key, given, want)
            if not (math.isfinite(value) and (value >= 0 if bound == ">= 0" else value > 0)):
                raise ArgumentError(
                    f"DeepFuseConfig.{key}: must be {want}, got {_short(value if given is None else given)}"
                )
            setattr(self, key, value)
        self._check_limits(tuple(n for n in _REAL_FIELDS if n not in defaulted))

    def _check_limits(self, names: tuple[str, ...]) -> None:
        """ArgumentError for a field of ``names`` (already checked as a number, or None) above its
        entry in :data:`deepfuse.train_config.MODEL_FIELD_LIMITS`, the most the library runs (past
        it a network failed far from the config: memory running out, float32 overflow)."""
        from .train_config import MODEL_FIELD_LIMITS

        for name in names:
            value, most = getattr(self, name), MODEL_FIELD_LIMITS[name]
            if value is not None and value > most:
                shown = f"{most:.0e}".replace("e+0", "e") if isinstance(most, float) else str(most)
                raise ArgumentError(
                    f"DeepFuseConfig.{name}: must be at most {shown} (the most the library runs), got {_short(value)}"
                )

    def _resolve_bone_start(self) -> None:
        """Fill ``imu_bone_start`` when it is None (see the class docstring); check a given one is
        a sequence of integers and make it a tuple of ``int``."""
        if self.num_imus == 0:
            self.vision_only = True  # nothing to fuse
        if self.imu_bone_start is not None:
            self.imu_bone_start = _config_joint_indices(self.imu_bone_start)
            return
        if self.num_imus == 0:
            self.imu_bone_start = ()
        elif self.num_joints == len(TC_JOINTS) and self.num_imus == len(IMU_BONE_START):
            self.imu_bone_start = tuple(IMU_BONE_START)
        elif self.vision_only:
            self.num_imus, self.imu_bone_start = 0, ()
        else:
            raise ArgumentError(
                f"DeepFuseConfig.imu_bone_start: no default start joints for num_joints={_short(self.num_joints)} "
                f"with num_imus={_short(self.num_imus)}; give one start joint per IMU, or num_imus=0 (no IMU-bone layer)"
            )

    @property
    def has_bones(self) -> bool:
        """Whether the network takes bone directions (an IMU-bone layer that is not zeroed)."""
        return self.num_imus > 0 and not self.vision_only

    @property
    def heatmap_voxel_size(self) -> float:
        """mm per heatmap / bone-volume voxel: ``voxel_size * input_resolution / heatmap_resolution``."""
        return float(self.voxel_size) * self.input_resolution / self.heatmap_resolution

    def to_dict(self) -> dict:
        """Plain JSON-/``torch.load(weights_only=True)``-safe dict (tuples become lists)."""
        d = asdict(self)
        d["imu_bone_start"] = list(self.imu_bone_start or ())  # never None after __post_init__
        return d

    @classmethod
    def from_dict(cls, d: dict) -> DeepFuseConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error (they mean a different version)."""
        if not isinstance(d, Mapping):
            raise DTypeError(f"DeepFuseConfig.from_dict: expected a dict, got {type(d).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known, key=str)  # key: non-string keys do not compare with strings
        if unknown:
            raise ArgumentError(f"DeepFuseConfig.from_dict: unknown keys {_short(unknown, 400)}")
        return cls(**d)

    @classmethod
    def paper(cls, num_cameras: int = 8, num_joints: int = 21, **overrides: Any) -> DeepFuseConfig:
        """The paper's setting: 64^3 MCV of 35 mm, 32^3 heatmaps of 70 mm, 3-level hourglasses
        (32 -> 16 -> 8 -> 4, widths 64/96/128/160) of bottleneck residual 3D blocks, one per stage.
        2.45 M parameters (soft head; 2.62 M with the fc head); for a GPU. Eval forward on 2 CPU
        cores takes ~0.3 s per sample."""
        kw: dict[str, Any] = dict(
            num_cameras=num_cameras, num_joints=num_joints, input_resolution=64, voxel_size=35.0,
            heatmap_resolution=32, stem_channels=32, stem_stride=1, channels=64,
            channel_increase=32, depth=3, num_blocks=1,
        )  # fmt: skip
        kw.update(overrides)
        return cls(**kw)

    @classmethod
    def small(cls, num_cameras: int = 8, num_joints: int = 21, **overrides: Any) -> DeepFuseConfig:
        """A CPU demo model: 32^3 MCV of 70 mm (the same 2.24 m cube), 16^3 heatmaps of 140 mm,
        stride-2 stem, 2-level hourglasses of width 32/48/64. 0.33 M parameters (0.50 M with fc).

        Measured (PyTorch 2.15, 2 shared CPU cores, batch 8, float32): training step
        (forward + backward + RMSProp) 26 ms/sample best, ~31 ms median (~32-39 samples/s);
        eval forward ~10 ms/sample."""
        kw: dict[str, Any] = dict(
            num_cameras=num_cameras, num_joints=num_joints, input_resolution=32, voxel_size=70.0,
            heatmap_resolution=16, stem_channels=16, stem_stride=2, channels=32,
            channel_increase=16, depth=2, num_blocks=1,
        )  # fmt: skip
        kw.update(overrides)
        return cls(**kw)


# ----------------------------------------------------------------------------------------------
# Network blocks
# ----------------------------------------------------------------------------------------------


class Residual(nn.Module):
    """Pre-activation bottleneck residual 3D block (the hourglass block of Newell et al., in 3D):
    BN-ReLU-1^3 conv (cout/2) - BN-ReLU-3^3 conv (stride) - BN-ReLU-1^3 conv (cout), plus a skip
    (1^3 conv when the width or stride changes). (B, cin, n, n, n) -> (B, cout, n/stride, ...)."""

    def __init__(self, cin: int, cout: int, stride: int = 1) -> None:
        super().__init__()
        mid = max(cout // 2, 1)
        self.bn1 = nn.BatchNorm3d(cin)
        self.conv1 = nn.Conv3d(cin, mid, 1, bias=False)
        self.bn2 = nn.BatchNorm3d(mid)
        self.conv2 = nn.Conv3d(mid, mid, 3, stride=stride, padding=1, bias=False)
        self.bn3 = nn.BatchNorm3d(mid)
        self.conv3 = nn.Conv3d(mid, cout, 1)
        self.skip = nn.Conv3d(cin, cout, 1, stride=stride) if (cin != cout or stride != 1) else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.conv1(F.relu(self.bn1(x)))
        y = self.conv2(F.relu(self.bn2(y)))
        y = self.conv3(F.relu(self.bn3(y)))
        return y + (x if self.skip is None else self.skip(x))


class Hourglass(nn.Module):
    """Recursive 3D hourglass: ``widths[0]`` at full resolution, one max-pool level per further
    width. (B, widths[0], n, n, n) -> same shape; ``n`` must be divisible by 2**(len(widths)-1)."""

    def __init__(self, widths: list[int]) -> None:
        super().__init__()
        c = widths[0]
        self.skip = Residual(c, c)
        if len(widths) == 1:
            self.inner = None
            return
        self.down = Residual(c, widths[1])
        self.inner = Hourglass(widths[1:]) if len(widths) > 2 else Residual(widths[1], widths[1])
        self.up = Residual(widths[1], c)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.inner is None:
            return self.skip(x)
        y = self.up(self.inner(self.down(F.max_pool3d(x, 2))))
        return self.skip(x) + F.interpolate(y, scale_factor=2, mode="nearest")


class Stage(nn.Module):
    """Hourglass + residual block + 1^3 heatmap conv: (B, c, D, D, D) -> features, heatmaps (B, J, D, D, D)."""

    def __init__(self, cfg: DeepFuseConfig) -> None:
        super().__init__()
        widths = [cfg.channels + i * cfg.channel_increase for i in range(cfg.depth + 1)]
        self.hourglass = Hourglass(widths)
        self.post = Residual(cfg.channels, cfg.channels)
        self.bn = nn.BatchNorm3d(cfg.channels)
        self.heatmap = nn.Conv3d(cfg.channels, cfg.num_joints, 1)

    def head(self, feat: torch.Tensor) -> torch.Tensor:
        """The heatmap layer (BN-ReLU-1^3 conv), always in float32 (autocast off; 16-bit features are
        upcast): bf16 heatmap logits would shift the soft-argmax joints by ~1 mm."""
        with torch.autocast(device_type=feat.device.type, enabled=False):
            f = feat if feat.dtype in (torch.float32, torch.float64) else feat.float()
            return self.heatmap(F.relu(self.bn(f)))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        feat = self.post(self.hourglass(x))
        return feat, self.head(feat)


class FCHead(nn.Module):
    """The "fc" output layer: heatmap channels average-pooled to P^3, linear to (B, J, 3) mm."""

    def __init__(self, cfg: DeepFuseConfig) -> None:
        super().__init__()
        self.pool = cfg.fc_pool
        self.num_joints = cfg.num_joints
        self.linear = nn.Linear(cfg.num_joints * cfg.fc_pool**3, cfg.num_joints * 3)
        # outputs of order one map to the half side of the grid
        self.scale = cfg.heatmap_voxel_size * cfg.heatmap_resolution / 2

    def forward(self, heatmaps: torch.Tensor) -> torch.Tensor:
        """(B, J, D, D, D) heatmaps -> (B, J, 3) float32 mm, in float32 even under autocast."""
        with torch.autocast(device_type=heatmaps.device.type, enabled=False):
            h = heatmaps if heatmaps.dtype in (torch.float32, torch.float64) else heatmaps.float()
            x = F.adaptive_avg_pool3d(h, self.pool).flatten(1)
            return self.linear(x).float().reshape(-1, self.num_joints, 3) * self.scale


# ----------------------------------------------------------------------------------------------
# The model
# ----------------------------------------------------------------------------------------------


def unwrap(model: nn.Module) -> DeepFuse:
    """The :class:`DeepFuse` that ``model`` is, or that its wrapper (DistributedDataParallel)
    holds as ``module``: the one place training, checkpoints, weights and calibration unwrap it."""
    core = model.module if hasattr(model, "module") else model
    return cast(DeepFuse, core)  # nn.Module.__getattr__ is typed Tensor | Module


class DeepFuse(nn.Module):
    """Two-stage DeepFuse network. See the module docstring for frames and units."""

    #: (num_imus,) int64 buffer: the joint each IMU bone starts at (``config.imu_bone_start``)
    bone_start: torch.Tensor

    def __init__(self, config: DeepFuseConfig) -> None:
        super().__init__()
        cfg = self.config = config
        k, c = cfg.num_cameras, cfg.channels
        f = cfg.input_resolution // cfg.heatmap_resolution
        # stage 1 stem: 3^3 conv at R (or R/2), then pool + residual per remaining factor of 2
        stem: list[nn.Module] = [
            nn.Conv3d(k, cfg.stem_channels, 3, stride=cfg.stem_stride, padding=1, bias=False),
            nn.BatchNorm3d(cfg.stem_channels),
            nn.ReLU(inplace=True),
        ]
        steps = int(math.log2(f // cfg.stem_stride))
        cin = cfg.stem_channels
        for s in range(steps):
            cout = c if s == steps - 1 else max(cin, c // 2)
            stem += [nn.MaxPool3d(2), Residual(cin, cout)]
            cin = cout
        stem += [Residual(cin, c)] + [Residual(c, c) for _ in range(cfg.num_blocks - 1)]
        self.stem1 = nn.Sequential(*stem)
        self.stage1 = Stage(cfg)
        # stage 2: [pooled MCV, heatmaps1, bone volumes] -1^3 conv-> width c (+ stage-1 features)
        self.pool_factor = f
        self.stem2 = nn.Sequential(
            nn.Conv3d(k + cfg.num_joints + cfg.num_imus, c, 1, bias=False),
            nn.BatchNorm3d(c),
            nn.ReLU(inplace=True),
            *[Residual(c, c) for _ in range(max(cfg.num_blocks, 1))],
        )
        self.features2 = nn.Conv3d(c, c, 1) if cfg.stage2_features else None
        self.stage2 = Stage(cfg)
        if cfg.head == "fc":
            self.fc1, self.fc2 = FCHead(cfg), FCHead(cfg)
        self.register_buffer("bone_start", torch.tensor(cfg.imu_bone_start, dtype=torch.long), persistent=False)

    # --- helpers -------------------------------------------------------------------------------
    def num_parameters(self) -> int:
        """Total number of parameter elements (trainable or not) of the network; buffers are not
        counted."""
        return sum(p.numel() for p in self.parameters())

    def _decode(self, heatmaps: torch.Tensor, fc: nn.Module | None) -> torch.Tensor:
        """Heatmaps (B, J, D, D, D) -> joints (B, J, 3) local mm with the configured head."""
        cfg = self.config
        if cfg.head == "fc":
            assert fc is not None  # built in __init__ for the "fc" head
            return fc(heatmaps)
        idx = soft_argmax_3d(heatmaps, cfg.theta) if cfg.head == "soft" else hard_argmax_3d(heatmaps)
        return index_to_local(idx, cfg.heatmap_resolution, cfg.heatmap_voxel_size)

    def _check_inputs(self, mcv: torch.Tensor, bone_dirs: Any) -> Any:
        """Type, dtype and shape checks of :meth:`forward`'s inputs (no look at the values, so no
        device sync). Returns ``bone_dirs``, an array-like (list, numpy array) as a CPU tensor.
        Raises :class:`DTypeError` / :class:`ShapeError` / :class:`ArgumentError` naming the argument."""
        cfg = self.config
        r = cfg.input_resolution
        _check_real_tensor(mcv, "DeepFuse: mcv")
        if mcv.dim() != 5 or tuple(mcv.shape[1:]) != (cfg.num_cameras, r, r, r):
            raise ShapeError(
                f"DeepFuse: mcv must have shape (B, {cfg.num_cameras}, {r}, {r}, {r}), got {tuple(mcv.shape)}"
            )
        if not cfg.has_bones:
            return bone_dirs
        if bone_dirs is None:
            raise ArgumentError("DeepFuse: bone_dirs (B, num_imus, 3) is required unless config.vision_only")
        bone_dirs = real_tensor(bone_dirs, "DeepFuse: bone_dirs")
        if tuple(bone_dirs.shape) != (mcv.shape[0], cfg.num_imus, 3):
            raise ShapeError(
                f"DeepFuse: bone_dirs must have shape ({mcv.shape[0]}, {cfg.num_imus}, 3), got {tuple(bone_dirs.shape)}"
            )
        return bone_dirs

    # --- forward -------------------------------------------------------------------------------
    def forward(self, mcv: torch.Tensor, bone_dirs: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Run both stages.

        mcv : (B, K, R, R, R) multi-channel volume; uint8/bool occupancy (0/1, values above 1
            are clipped to 1) or float in [0, 1].
        bone_dirs : (B, num_imus, 3) unit bone directions in the grid-local frame, a tensor or
            array-like (ignored and optional when ``config.vision_only``). A zero row marks a
            missing IMU (empty volume).
        Only types, dtypes and shapes are checked (nothing that would sync a CUDA device): a
        non-tensor or complex ``mcv`` or a non-numeric ``bone_dirs`` raises
        :class:`~deepfuse.errors.DTypeError`, a wrong shape :class:`~deepfuse.errors.ShapeError`,
        a missing ``bone_dirs`` :class:`~deepfuse.errors.ArgumentError`, each naming the argument.
        An empty batch (B = 0) gives the outputs below with B = 0 (nothing to compute).
        Returns a dict of
            ``j1``, ``j2`` : (B, J, 3) stage-1 / stage-2 joints, grid-local mm;
            ``heatmaps1``, ``heatmaps2`` : (B, J, D, D, D) unnormalised heatmap scores;
            ``bones`` : (B, num_imus, D, D, D) the IMU-bone volumes fed to stage 2 (zeros when
            ``vision_only``).
        """
        cfg = self.config
        bone_dirs = self._check_inputs(mcv, bone_dirs)
        dtype = next(self.parameters()).dtype
        x = mcv.to(dtype)
        if not mcv.is_floating_point():
            x = x.clamp(0, 1)
        d, hv = cfg.heatmap_resolution, cfg.heatmap_voxel_size
        feat1, h1 = self.stage1(self.stem1(x))
        j1 = self._decode(h1, getattr(self, "fc1", None))
        b = mcv.shape[0]
        if not cfg.has_bones:
            bones = x.new_zeros(b, cfg.num_imus, d, d, d)
        else:
            starts = j1[:, self.bone_start]  # (B, num_imus, 3)
            dirs = torch.as_tensor(bone_dirs, device=x.device).to(dtype)
            if not cfg.soft_bones:
                starts = starts.detach()
            radius, temperature = cfg.bone_radius, cfg.bone_temperature
            assert radius is not None and temperature is not None  # resolved in DeepFuseConfig.__post_init__
            bones = bone_volumes(
                starts, dirs, d, hv, radius, cfg.bone_max_length, soft=cfg.soft_bones, temperature=temperature
            )
        pooled = F.max_pool3d(x, self.pool_factor) if self.pool_factor > 1 else x
        y = self.stem2(torch.cat([pooled, h1, bones], dim=1))
        if self.features2 is not None:
            y = y + self.features2(feat1)
        _, h2 = self.stage2(y)
        j2 = self._decode(h2, getattr(self, "fc2", None))
        return {"j1": j1, "j2": j2, "heatmaps1": h1, "heatmaps2": h2, "bones": bones}

    def loss(self, out: dict[str, torch.Tensor], target_local: torch.Tensor) -> torch.Tensor:
        """Training loss, a scalar averaged over the batch.

        target_local : (B, J, 3) ground-truth joints, grid-local mm.
        "soft" / "fc" heads: ``loss_scale * (sum_j |J1_j - Jgt_j|^2 + sum_j |J2_j - Jgt_j|^2)``
        with positions in mm -- the paper's loss up to the constant ``loss_scale`` (default 1e-6,
        i.e. squared errors in metres, so the loss is O(1) at initialisation and ~0.04 at 30 mm
        MPJPE for 21 joints). "hard" head: heatmap MSE (:func:`heatmap_mse_loss`) of both stages
        against :func:`gaussian_heatmaps` of ``heatmap_sigma`` mm.

        ``out`` is what :meth:`forward` returned (an :class:`~deepfuse.errors.ArgumentError` names
        a missing key). ``target_local`` of another shape than ``out["j1"]``, or an empty batch
        (B = 0, whose mean would be NaN), raises :class:`~deepfuse.errors.ShapeError`; a
        non-numeric or complex target :class:`~deepfuse.errors.DTypeError`.
        """
        cfg = self.config
        needed = ("j1", "j2") + (("heatmaps1", "heatmaps2") if cfg.head == "hard" else ())
        if not isinstance(out, Mapping):
            raise DTypeError(f"DeepFuse.loss: out must be the dict that forward() returned, got {type(out).__name__}")
        missing = [k for k in needed if k not in out]
        if missing:
            raise ArgumentError(f"DeepFuse.loss: out lacks {missing} (pass what forward() returned; head={cfg.head!r})")
        tgt = real_tensor(target_local, "DeepFuse.loss: target_local").to(out["j1"].device)
        if tuple(tgt.shape) != tuple(out["j1"].shape):
            raise ShapeError(
                f"DeepFuse.loss: target_local must be {tuple(out['j1'].shape)} like out['j1'], got {tuple(tgt.shape)}"
            )
        if tgt.shape[0] == 0:
            raise ShapeError("DeepFuse.loss: empty batch (B = 0): the mean over the batch is undefined")
        if cfg.head == "hard":
            sigma = cfg.heatmap_sigma
            assert sigma is not None  # resolved in DeepFuseConfig.__post_init__
            g = gaussian_heatmaps(tgt.to(out["heatmaps1"].dtype), cfg.heatmap_resolution, cfg.heatmap_voxel_size, sigma)
            return heatmap_mse_loss(out["heatmaps1"], g) + heatmap_mse_loss(out["heatmaps2"], g)
        return cfg.loss_scale * (pose_loss(out["j1"], tgt) + pose_loss(out["j2"], tgt))
