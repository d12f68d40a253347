"""The multi-channel volume in PyTorch, for mattes already on a device (live use on a GPU).

Same conventions as :func:`deepfuse.multi_channel_volume` (docs/conventions.md): a voxel is 1 in
camera k's channel iff its centre, projected through camera k (distortion included) to pixel
``(floor(u + 0.5), floor(v + 0.5))``, lands inside the image on a foreground pixel (value
``>= threshold`` on the [0, 1] scale; uint8 mattes are divided by 255); behind the camera or
outside the image gives 0. The projection runs in float64 with the operations of the Rust
kernel in the same order (one PyTorch operation per step, so nothing is fused into an FMA), so
it agrees with the Rust kernel except, possibly, for a voxel whose centre projects within about
1e-9 px of a pixel boundary: the per-camera affine coefficients are formed here in numpy,
whose rounding can differ from the Rust core's in the last bit. tests/test_torch_volumes.py
checks the agreement. Bad input raises what the Rust path raises: a floating matte holding NaN
or infinity :class:`~deepfuse.errors.NonFiniteError` naming ``mattes[frame][camera]``
(``mattes[camera]`` for one frame), one off [0, 1] or an integer matte that is no 0/1 mask
:class:`~deepfuse.errors.ArgumentError` naming it so, with its own range. The
float check is one min/max reduction over the mattes on their device per call, for floating mattes
only (uint8 and bool mattes, the usual live input, skip it); the one device-to-host read of its
result replaces a read of the camera models this function used to make (they now come from the
host copy), so a call waits for the device no more often than before.

Typical use (GPU):

.. code-block:: python

    import torch
    import deepfuse as df
    from deepfuse.torch_volumes import multi_channel_volume_torch

    cam = df.Camera([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]], [[1.0, 0, 0], [0, -1, 0], [0, 0, -1]],
                    [0.0, 0.0, 3000.0], image_size=(64, 48))
    grid = df.VoxelGrid(center=(0.0, 0.0, 0.0), yaw=0.0, resolution=16, voxel_size=40.0)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    mattes = torch.full((1, 48, 64), 255, dtype=torch.uint8, device=device)  # (K, H, W)
    vol = multi_channel_volume_torch(mattes, [cam], grid)  # (K, R, R, R) uint8 on `device`
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from ._validate import check_threshold
from ._words import count as _count
from .errors import ArgumentError, DTypeError, NonFiniteError, ShapeError
from .geometry import Camera, VoxelGrid, camera_list
from .packed import uint8_threshold

__all__ = ["multi_channel_volume_torch", "multi_channel_volume_batch_torch"]


def _grid_affine(grid: VoxelGrid) -> np.ndarray:
    """(4, 3) world ``origin, ex, ey, ez`` of voxel index -> world mm, as in the Rust core."""
    c, s = math.cos(grid.yaw), math.sin(grid.yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    axes = rot.T * grid.voxel_size  # rows: the columns of rot, scaled
    half = (grid.resolution - 1) / 2.0
    origin = np.asarray(grid.center, np.float64) - (axes[0] + axes[1] + axes[2]) * half
    return np.stack([origin, axes[0], axes[1], axes[2]])


def _camera_affines(cams: Sequence[Camera], grid: VoxelGrid) -> np.ndarray:
    """(K, 4, 3) camera-coordinate ``origin, ex, ey, ez`` of every camera for one grid."""
    w = _grid_affine(grid)
    out = np.empty((len(cams), 4, 3))
    for k, cam in enumerate(cams):
        out[k] = w @ cam.R.T
        out[k, 0] += cam.t
    return out


def _camera_params(cams: Sequence[Camera]) -> np.ndarray:
    """(K, 13): fx, fy, cx, cy, skew, model (0 none, 1 opencv, 2 h36m), k1, k2, k3, p1, p2, W, H."""
    rows = []
    for cam in cams:
        d = np.zeros(5) if cam.dist_model == "none" else np.asarray(cam.dist, np.float64)
        if cam.dist_model == "opencv":  # stored (k1, k2, p1, p2, k3)
            k1, k2, p1, p2, k3 = d
        else:  # h36m: stored (k1, k2, k3, p1, p2); none: zeros
            k1, k2, k3, p1, p2 = d
        model = {"none": 0, "opencv": 1, "h36m": 2}[cam.dist_model]
        K = cam.K
        rows.append([K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1], model, k1, k2, k3, p1, p2, cam.width, cam.height])
    return np.asarray(rows, np.float64)


def _distort(x: torch.Tensor, y: torch.Tensor, p: torch.Tensor, model: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The Rust kernel's distortion (same expressions, same order); p: (K, 1) columns."""
    if model == 0:
        return x, y
    k1, k2, k3, p1, p2 = p[:, 6:7], p[:, 7:8], p[:, 8:9], p[:, 9:10], p[:, 10:11]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    if model == 1:
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        return xd, yd
    f = radial + (p1 * y + p2 * x)
    return x * f + p2 * r2, y * f + p1 * r2


def _pixel_index(aff: torch.Tensor, p: torch.Tensor, r: int, model: int) -> torch.Tensor:
    """(K, R^3) int64 flat pixel index of every voxel ([i, j, k] order), -1 where not seen.

    aff : (K, 4, 3) float64 camera affines; p : (K, 13) float64 camera parameters (one model).
    """
    dev = aff.device
    ax = torch.arange(r, dtype=torch.float64, device=dev)
    fi = ax.view(1, r, 1, 1)
    fj = ax.view(1, 1, r, 1)
    fk = ax.view(1, 1, 1, r)
    o, ex, ey, ez = (aff[:, n].reshape(-1, 3, 1, 1, 1) for n in range(4))
    # row = origin + ex i + ez k, then + ey j (the Rust kernel's order)
    row = o + ex * fi.unsqueeze(1) + ez * fk.unsqueeze(1)  # (K, 3, R, 1, R)
    cam = row + ey * fj.unsqueeze(1)  # (K, 3, R, R, R)
    k = aff.shape[0]
    xc, yc, zc = (cam[:, d].reshape(k, -1) for d in range(3))
    inv = 1.0 / zc
    xd, yd = _distort(xc * inv, yc * inv, p, model)
    fx, fy, cx, cy, skew = (p[:, n : n + 1] for n in range(5))
    u = fx * xd + skew * yd + cx + 0.5
    v = fy * yd + cy + 0.5
    w, h = p[:, 11:12], p[:, 12:13]
    ok = (zc > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    col = torch.where(ok, u, 0.0).floor().to(torch.int64)
    lin = torch.where(ok, v, 0.0).floor().to(torch.int64)
    return torch.where(ok, lin * w.to(torch.int64) + col, -1)


def _float_threshold(threshold: float, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """The least value of the floating ``dtype`` that is ``>= threshold`` (as
    :func:`deepfuse.packed.float_threshold`: a comparison in the mattes' own precision is then
    exactly ``value >= threshold``), a 0-d tensor on ``device`` (no host sync)."""
    t = torch.tensor(threshold, dtype=dtype)
    if float(t) < threshold:  # the next value up; threshold >= 0, so one more in the bits
        if dtype in (torch.float16, torch.bfloat16):
            t = (t.view(torch.int16) + 1).view(dtype)
        else:
            t = torch.nextafter(t, torch.tensor(math.inf, dtype=dtype))
    return t.to(device)


def _matte_name(names: Sequence[str] | None, f: int, k: int) -> str:
    """What errors call camera k's matte of frame f: ``names[f][k]`` (``names`` None:
    ``mattes[f][k]``; a single frame's call passes ``["mattes"]``: ``mattes[k]``)."""
    return f"mattes[{f}][{k}]" if names is None else f"{names[f]}[{k}]"


def _foreground(mattes: torch.Tensor, threshold: float, names: Sequence[str] | None = None) -> torch.Tensor:
    """(N, K, H, W) bool foreground of mattes on the [0, 1] scale, by the rule of
    :func:`deepfuse.packed.foreground`: uint8 / 255, bool as it is, floats compared exactly,
    other integers only as 0/1 masks (one ``aminmax`` and a read of it, for those only; a matte
    with other values raises :class:`ArgumentError` naming it as :func:`_matte_name` does, with
    its own range, as the Rust path does)."""
    if mattes.dtype == torch.bool:
        return mattes if threshold > 0 else torch.ones_like(mattes)
    if mattes.dtype == torch.uint8:
        return mattes >= uint8_threshold(threshold)
    if mattes.is_floating_point():
        return mattes >= _float_threshold(threshold, mattes.dtype, mattes.device)
    if mattes.is_complex():
        raise DTypeError(f"mattes: expected a real or bool tensor, got {mattes.dtype}")
    if mattes.numel():
        lo, hi = (int(v) for v in torch.stack(torch.aminmax(mattes)).tolist())
        if lo < 0 or hi > 1:  # the first bad matte, in frame then camera order, and its own range
            f, k = (int(i) for i in torch.nonzero(((mattes < 0) | (mattes > 1)).flatten(2).any(dim=2))[0])
            lo, hi = (int(v) for v in torch.stack(torch.aminmax(mattes[f, k])).tolist())
            raise ArgumentError(
                f"{_matte_name(names, f, k)}: an integer matte of dtype {str(mattes.dtype).removeprefix('torch.')} "
                f"must hold only 0 and 1 (a mask), got values {lo}..{hi}; pass uint8 for a 0-255 matte or floats "
                "on [0, 1]"
            )
    return mattes >= threshold


def _check_unit(mattes: torch.Tensor, names: Sequence[str] | None = None) -> None:
    """Refuse (N, K, H, W) floating ``mattes`` that are not all finite and on [0, 1], by the rule of
    :func:`deepfuse.packed.check_unit_matte`: :class:`NonFiniteError` naming ``mattes[f][k]``
    (``names[f][k]`` given the frames' ``names``: ``mattes[k]`` for a single frame's call, whose
    names are ``["mattes"]``) and the first such pixel (``nan at row r, column c``) for NaN or
    infinity, else
    :class:`ArgumentError` with the range found (a 0-255 matte stored as floats would otherwise be
    thresholded as if on [0, 1]). One reduction on the device (``aminmax``, which propagates NaN:
    no bool copy of the mattes) and one read of its two values, the only host sync here; the
    search for the frame and camera runs only on failure."""
    if not mattes.is_floating_point() or not mattes.numel():
        return
    lo, hi = (float(v) for v in torch.stack(torch.aminmax(mattes)).tolist())
    if 0.0 <= lo and hi <= 1.0:
        return
    if not (math.isfinite(lo) and math.isfinite(hi)):
        f, k = (int(i) for i in torch.nonzero(~torch.isfinite(mattes).flatten(2).all(dim=2))[0])
        r, c = (int(i) for i in torch.nonzero(~torch.isfinite(mattes[f, k]))[0])
        value = float(mattes[f, k, r, c])  # the first such pixel, as the Rust path and numpy name it
        raise NonFiniteError(f"{_matte_name(names, f, k)}: holds NaN or infinity ({value} at row {r}, column {c})")
    f, k = (int(i) for i in torch.nonzero(((mattes < 0) | (mattes > 1)).flatten(2).any(dim=2))[0])
    one = mattes[f, k]
    raise ArgumentError(
        f"{_matte_name(names, f, k)}: a floating-point matte must lie on [0, 1], got values in [{float(one.min()):g}, "
        f"{float(one.max()):g}] (dtype {str(mattes.dtype).removeprefix('torch.')}); divide a 0-255 matte by 255, "
        "or pass it as uint8"
    )


def multi_channel_volume_batch_torch(
    mattes: torch.Tensor, cameras: Sequence[Camera], grids: VoxelGrid | Sequence[VoxelGrid], threshold: float = 0.5
) -> torch.Tensor:
    """Multi-channel volumes of N frames from mattes on any device.

    mattes : (N, K, H, W) tensor (uint8 0..255, bool, or real on [0, 1]; all K cameras of one
        image size W x H). cameras : K :class:`Camera`. grids : one :class:`VoxelGrid` or N of
        one resolution R. threshold : foreground iff value >= threshold on the [0, 1] scale.
    Returns (N, K, R, R, R) uint8 in {0, 1} on ``mattes.device``, indexed ``[frame, camera, i, j, k]``.
    """
    return mcv_batch_torch_named(mattes, cameras, grids, threshold, None)


def mcv_batch_torch_named(
    mattes: torch.Tensor,
    cameras: Sequence[Camera],
    grids: VoxelGrid | Sequence[VoxelGrid],
    threshold: float,
    names: Sequence[str] | None,
) -> torch.Tensor:
    """:func:`multi_channel_volume_batch_torch`, a matte's value errors calling camera k's
    matte of frame f ``names[f][k]`` (``names`` None: ``mattes[f][k]``), as
    :func:`deepfuse.volumes.mcv_batch_named` does for the Rust kernel (for
    :class:`~deepfuse.Estimator`, which passes one frame on as a batch of one). Not public (not
    in ``__all__``); ``names`` holds one name per frame."""
    if not isinstance(mattes, torch.Tensor):
        raise DTypeError(f"mattes: expected a torch.Tensor, got {type(mattes).__name__}")
    return _batch_torch(mattes, camera_list(cameras), grids, threshold, single=False, names=names)


def _batch_torch(
    mattes: torch.Tensor,
    cams: list[Camera],
    grids: Any,
    threshold: float,
    single: bool,
    names: Sequence[str] | None = None,
) -> torch.Tensor:
    """:func:`multi_channel_volume_batch_torch` of (N, K, H, W) ``mattes``; ``single``: the call is
    :func:`multi_channel_volume_torch`'s (N = 1), whose errors name ``mattes[k]`` and (K, H, W);
    ``names``: what a matte's value errors call each frame (:func:`_check_unit`, :func:`_foreground`)."""
    if mattes.ndim != 4 or mattes.shape[1] != len(cams):
        shape = tuple(mattes.shape[1:]) if single else tuple(mattes.shape)
        want = f"({len(cams)}, H, W)" if single else f"(N, {len(cams)}, H, W)"
        raise ShapeError(f"mattes: expected {want}, got shape {shape}")
    n, k, h, w = mattes.shape
    if names is not None and len(names) != n:
        raise ArgumentError(f"names: {_count(len(names), 'name')} for {_count(n, 'frame')} of mattes")
    for c in cams:
        if (c.width, c.height) != (w, h):
            raise ShapeError(f"mattes: (H, W) = ({h}, {w}) does not match camera {c.name!r} image_size {c.image_size}")
    try:
        gl = [grids] * n if isinstance(grids, VoxelGrid) else list(grids)
    except TypeError as exc:
        raise DTypeError(f"grids: expected one VoxelGrid or {n} VoxelGrids, got {type(grids).__name__}") from exc
    if len(gl) != n or not all(isinstance(g, VoxelGrid) for g in gl):
        raise ShapeError(f"grids: expected one VoxelGrid or {n} VoxelGrids")
    if len({g.resolution for g in gl}) > 1:
        raise ShapeError("grids: all grids of one batch must have the same resolution")
    thr = check_threshold(threshold)
    r = gl[0].resolution if gl else 0
    dev = mattes.device
    named = ["mattes"] if single else names
    _check_unit(mattes, named)
    fg = _foreground(mattes, thr, named).reshape(n, k, h * w)
    pnp = _camera_params(cams)
    params = torch.as_tensor(pnp, device=dev)
    out = torch.zeros((n, k, r * r * r), dtype=torch.uint8, device=dev)
    models = sorted({int(m) for m in pnp[:, 5]})  # from the host copy: no device read
    for f, g in enumerate(gl):
        aff = torch.as_tensor(_camera_affines(cams, g), device=dev)
        for model in models:
            sel = torch.nonzero(params[:, 5] == model).flatten()
            idx = _pixel_index(aff[sel], params[sel], r, model)
            seen = torch.gather(fg[f, sel], 1, idx.clamp(min=0)) & (idx >= 0)
            out[f, sel] = seen.to(torch.uint8)
    return out.reshape(n, k, r, r, r)


def multi_channel_volume_torch(
    mattes: torch.Tensor, cameras: Sequence[Camera], grid: VoxelGrid, threshold: float = 0.5
) -> torch.Tensor:
    """Multi-channel volume of one frame: mattes (K, H, W) tensor -> (K, R, R, R) uint8 on its device."""
    if not isinstance(mattes, torch.Tensor):
        raise DTypeError(f"mattes: expected a torch.Tensor, got {type(mattes).__name__}")
    if mattes.ndim != 3:
        raise ShapeError(f"mattes: expected (K, H, W), got shape {tuple(mattes.shape)}")
    return _batch_torch(mattes.unsqueeze(0), camera_list(cameras), grid, threshold, single=True)[0]
