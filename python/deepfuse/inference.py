"""Inference: samples in, joints in world millimetres out.

The one path from data to the network (used by training, validation, evaluation and live use)::

    samples (Sample list) or a collated torch batch
        --model_input(batch, spec, config)-->  ModelInput (pooled MCV, grid-local bone directions,
                                               grid-local targets, the grids)
        --forward(model, inp)-->               (j1, j2) grid-local mm
        --inp.to_world(j)-->                   world mm (``center + Rz(yaw) local``)

Python API::

    import deepfuse as df
    model = df.load_model("runs/demo/train_fusion/model.safetensors")   # a LoadedModel
    est = df.Estimator(model, cameras, center="previous")
    out = est(mattes, bone_quats)        # {"stage1", "stage2"}: (J, 3) world mm; "center": (3,) mm
    out = est.predict_batch(mattes_seq, bone_quats_seq)   # (N, J, 3) each; "centers": (N, 3) mm

Frames and units: docs/conventions.md (world mm, +z up, w-first quaternions); the grid-local
frame is :func:`deepfuse.geometry.world_to_local`.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from ._argnames import argument_name
from ._validate import as_float_array, check_finite, check_threshold, is_bool, short_repr, unit_bone_quats
from .errors import (
    ArgumentError,
    DTypeError,
    GridError,
    NonFiniteError,
    ShapeError,
    UnknownKeyError,
)
from .geometry import bone_directions_local, camera_list, local_to_world, world_to_local
from .model import real_tensor
from .sample import InputSpec, Sample, joint_set_for
from .skeleton import IMU_BONE_DIRECTION, TC_ROOT
from .weights import WeightsInfo, bone_table_or_default, load_weights

__all__ = [
    "ModelInput",
    "LoadedModel",
    "load_model",
    "resolve_device",
    "autocast",
    "model_input",
    "pick_voxeliser",
    "VOXELISERS",
    "pvh_from_mcv",
    "voxelise",
    "forward",
    "Estimator",
]


# ------------------------------------------------------------------------------------------------
# Devices and mixed precision
# ------------------------------------------------------------------------------------------------


def resolve_device(device: Any = None) -> torch.device:
    """``device`` as a :class:`torch.device` (None or ``"auto"``: CUDA when available, else CPU).

    Raises :class:`~deepfuse.errors.ArgumentError` for an unknown device string, a device type
    deepfuse does not run on (``mps``, ``meta``, ...) or CUDA requested where torch sees no CUDA
    device.
    """
    if device is None or device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    where = argument_name("device", "device")  # "--device" on the command line
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError, OverflowError) as exc:  # ValueError: an index past int64 (2**70)
        raise ArgumentError(f"{where}: expected cpu, cuda or cuda:N, got {short_repr(device)}") from exc
    if dev.type not in ("cpu", "cuda"):
        raise ArgumentError(f"{where}: expected cpu, cuda or cuda:N, got {short_repr(device)}")
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ArgumentError(f"{where}: {device!r} requested but CUDA is not available")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ArgumentError(f"{where}: {device!r}, but only {torch.cuda.device_count()} CUDA device(s)")
    return dev


#: The autocast dtypes ``amp`` may name (besides None, True and False).
AMP_DTYPES: tuple[torch.dtype, ...] = (torch.bfloat16, torch.float16)


def check_amp(amp: Any) -> bool | torch.dtype | None:
    """``amp`` checked: None or True (bfloat16 autocast on CUDA), False (off), or one of
    :data:`AMP_DTYPES` (``torch.bfloat16``, ``torch.float16``); a numpy bool is taken as a bool.
    Anything else (``"yes"``, ``1``, ``torch.float32``) raises
    :class:`~deepfuse.errors.ArgumentError` naming ``amp`` (``--amp`` where a command maps it)."""
    if amp is None or (isinstance(amp, torch.dtype) and amp in AMP_DTYPES):
        return amp
    if is_bool(amp):
        return bool(amp)
    raise ArgumentError(
        f"{argument_name('amp', 'amp')}: expected None or True (bfloat16 autocast on CUDA), False (off), "
        f"torch.bfloat16 or torch.float16, got {short_repr(amp)}"
    )


def amp_dtype(amp: Any, device: torch.device) -> torch.dtype | None:
    """The autocast dtype for ``amp`` (:func:`check_amp`: ArgumentError for anything else):
    None/True -> bfloat16 on CUDA, False -> off, or the dtype given. Always None off CUDA."""
    amp = check_amp(amp)
    if device.type != "cuda" or amp is False:
        return None
    if isinstance(amp, torch.dtype):
        return amp
    return torch.bfloat16


def autocast(device: torch.device, dtype: torch.dtype | None) -> Any:
    """The one mixed-precision context of deepfuse: CUDA autocast to ``dtype`` (None: off).

    The model's heads stay in float32 under it: :func:`deepfuse.model.soft_argmax_3d` upcasts
    16-bit heatmaps, and the FC head returns float32.
    """
    if dtype is None or device.type != "cuda":
        return contextlib.nullcontext()
    return torch.autocast(device_type="cuda", dtype=dtype)


# ------------------------------------------------------------------------------------------------
# Loaded models
# ------------------------------------------------------------------------------------------------


@dataclass
class LoadedModel:
    """A :class:`~deepfuse.model.DeepFuse` in eval mode with the :class:`InputSpec` it was trained with.

    model : the network; spec : how to feed it; label : its name in reports (``fusion`` or
    ``vision`` by default); path : where it was loaded from; extra : run information;
    confidence_calibration : the :class:`~deepfuse.confidence.ConfidenceCalibration` stored with the
    weights (None when they carry none).

    The spec must describe the model's input (what :func:`~deepfuse.weights.load_weights`
    checks): its input channels, joints, a grid that pools to the model's input grid and, for a
    model with an IMU-bone layer, one bone direction per IMU; else
    :class:`~deepfuse.errors.ArgumentError` (a wrong type: :class:`~deepfuse.errors.DTypeError`).
    """

    model: Any
    spec: InputSpec
    label: str = ""
    path: str = ""
    extra: dict | None = None
    confidence_calibration: Any = None

    def __post_init__(self) -> None:
        if not hasattr(self.model, "config") or not callable(self.model):
            raise DTypeError(f"model: expected a deepfuse.model.DeepFuse, got {type(self.model).__name__}")
        if not isinstance(self.spec, InputSpec):
            raise DTypeError(f"spec: expected a deepfuse.InputSpec, got {type(self.spec).__name__}")
        _check_spec_matches(self.spec, self.config)
        if not self.label:
            self.label = "vision" if self.config.vision_only else "fusion"
        self.extra = dict(self.extra or {})

    @property
    def config(self) -> Any:
        """The model's :class:`~deepfuse.model.DeepFuseConfig`."""
        return self.model.config

    @property
    def device(self) -> torch.device:
        """The :class:`torch.device` the network's parameters are on (its first parameter's)."""
        return next(self.model.parameters()).device

    def to(self, device: Any) -> LoadedModel:
        """Move the network to ``device`` (``"cpu"``, ``"cuda"``, ``"cuda:1"``, a
        :class:`torch.device`, or None / ``"auto"``: CUDA when available) in place, keep it in eval
        mode, and return ``self``. ArgumentError for a device deepfuse cannot use
        (:func:`resolve_device`)."""
        self.model.to(resolve_device(device)).eval()
        return self


def _check_spec_matches(spec: InputSpec, config: Any) -> None:
    """ArgumentError unless ``spec`` feeds a model of ``config`` (channels, joints, grid, IMUs)."""
    from .weights import _check_spec

    _check_spec(spec, config)
    if getattr(config, "num_imus", 0) > 0 and not config.vision_only:
        bones = len(bone_table_or_default(spec))
        if bones != config.num_imus:
            raise ArgumentError(f"spec: {bones} IMU bone directions, the model has {config.num_imus} IMUs")


def load_model(path: str | os.PathLike, device: Any = None, *, label: str | None = None) -> LoadedModel:
    """Load released weights (``.safetensors``) or a training checkpoint (``.pt``).

    path : the weights file (str or os.PathLike). device : ``"cpu"``, ``"cuda"``, ``"cuda:1"``,
    a :class:`torch.device`, or None / ``"auto"`` (default: CUDA when available, else the CPU).
    label : the model's name in reports (default ``"fusion"``, or ``"vision"`` for a
    vision-only model). Returns a :class:`LoadedModel` in eval mode on ``device``, with the
    :class:`~deepfuse.sample.InputSpec` the weights were trained with (its grid in mm).

    Raises :class:`~deepfuse.errors.ArgumentError` for a device deepfuse cannot use (an unknown
    name, ``mps``/``meta``, CUDA where torch sees none, a CUDA index beyond the devices;
    :func:`resolve_device`), checked before the file is read;
    :class:`~deepfuse.errors.MissingInputError` (a ``FileNotFoundError``) naming the path when
    there is no file; :class:`~deepfuse.errors.FormatError` naming the file when it is a folder,
    truncated, foreign, or its tensors or input description do not fit its model config;
    :class:`~deepfuse.errors.DTypeError` for a ``path`` that is no path.
    """
    dev = resolve_device(device)
    model, info = load_weights(path, dev)
    return _loaded(model, info, label)


def _loaded(model: Any, info: WeightsInfo, label: str | None) -> LoadedModel:
    return LoadedModel(model, info.spec, label or "", info.path, info.extra, info.confidence_calibration)


def as_loaded(
    model: Any, *, spec: InputSpec | None = None, label: str | None = None, device: Any = None
) -> LoadedModel:
    """A :class:`LoadedModel` from a path, a ``LoadedModel`` or a bare ``DeepFuse`` (+ ``spec``;
    default: volumes at the model's own input grid, ``IMU_BONE_DIRECTION`` bone table)."""
    if isinstance(model, LoadedModel):
        if label:
            model.label = label
        return model
    if isinstance(model, (str, os.PathLike)):
        return load_model(model, device, label=label)
    if not hasattr(model, "config"):
        raise DTypeError(f"model: expected a weights path, a LoadedModel or a DeepFuse, got {type(model).__name__}")
    cfg = model.config
    if spec is None:
        spec = InputSpec(
            resolution=cfg.input_resolution, voxel_size=cfg.voxel_size, num_cameras=cfg.num_cameras,
            num_joints=cfg.num_joints, joint_set=joint_set_for(cfg.num_joints),
            bone_directions=None if cfg.vision_only else tuple(map(tuple, IMU_BONE_DIRECTION.tolist())),
        )  # fmt: skip
    return LoadedModel(model, spec, label or "")


# ------------------------------------------------------------------------------------------------
# Samples -> model input
# ------------------------------------------------------------------------------------------------


@dataclass
class ModelInput:
    """One batch as the network takes it, plus what maps its output back to the world.

    mcv : (B, K, r, r, r) float32, the pooled volume on the model's device (r = the model's
        ``input_resolution``). bone_dirs : (B, 13, 3) float32 unit bone directions in the
        grid-local frame (None for a vision-only model). target : (B, J, 3) float32 ground truth
        in grid-local mm (None without ground truth). centers : (B, 3) float64 grid centres,
        world mm; yaws : (B,) float64 grid yaws, radians.
    """

    mcv: torch.Tensor
    bone_dirs: torch.Tensor | None
    target: torch.Tensor | None
    centers: np.ndarray
    yaws: np.ndarray

    def to_world(self, local: Any) -> np.ndarray:
        """(B, J, 3) grid-local mm (tensor or array) -> (B, J, 3) float64 world mm.

        A non-finite prediction (weights that diverged or were damaged) raises
        :class:`~deepfuse.errors.NonFiniteError` naming the network's output and the first bad
        frame and joint."""
        if isinstance(local, torch.Tensor):
            local = local.detach().double().cpu().numpy()
        a = np.asarray(local, dtype=np.float64)
        if a.ndim == 3 and not np.isfinite(a).all():
            b, j = (int(v[0]) for v in np.nonzero(~np.isfinite(a).all(axis=-1)))
            raise NonFiniteError(
                f"the network predicted NaN or infinity (frame {b} of the batch, joint {j}): the weights are "
                "damaged or diverged"
            )
        return local_to_world(a, self.centers, self.yaws)

    def grids(self, spec: InputSpec) -> list[Any]:
        """The :class:`~deepfuse.VoxelGrid` of each frame's computed volume."""
        return [spec.grid(c, y) for c, y in zip(self.centers, self.yaws)]


#: Voxelisers of :func:`voxelise`: the Rust kernel (numpy out) or PyTorch on the model's device
#: (:mod:`deepfuse.torch_volumes`, identical volumes); ``auto`` picks by :func:`pick_voxeliser`.
VOXELISERS: tuple[str, ...] = ("auto", "rust", "torch")


def voxelise(
    samples: Sequence[Sample],
    spec: InputSpec,
    *,
    num_threads: int | None = None,
    voxeliser: str = "rust",
    device: Any = None,
) -> np.ndarray | torch.Tensor:
    """(N, K, R, R, R) uint8 volumes of samples that carry mattes, cameras and a grid ``center``
    (yaw from the sample), on the spec's grid with the spec's matte threshold.

    voxeliser : ``"rust"`` (the Rust kernel; a numpy array) or ``"torch"`` (a tensor on ``device``;
    the mattes, numpy arrays or tensors already on the device, must share one image size).
    """
    return _voxelise(samples, spec, num_threads, voxeliser, device, None)


def _voxelise(
    samples: Sequence[Sample],
    spec: InputSpec,
    num_threads: int | None,
    voxeliser: str,
    device: Any,
    names: Sequence[str] | None,
) -> np.ndarray | torch.Tensor:
    """:func:`voxelise`, errors about sample f's mattes calling them ``names[f]`` (camera c's
    matte ``names[f][c]``; None: ``mattes[f]``, ``mattes[f][c]``)."""
    if voxeliser not in ("rust", "torch"):
        raise ArgumentError(f"voxeliser: expected 'rust' or 'torch', got {voxeliser!r}")
    if not samples:
        return np.zeros((0, spec.num_cameras, spec.resolution, spec.resolution, spec.resolution), np.uint8)
    cams = samples[0].cameras
    for s in samples:
        if s.mattes is None or not s.cameras or s.center is None:
            raise ArgumentError(f"voxelise: sample {s.label} needs mattes, cameras and a grid center")
    grids = [spec.grid(s.center, s.yaw) for s in samples]
    if voxeliser == "torch":
        from .torch_volumes import mcv_batch_torch_named

        dev = torch.device("cpu" if device is None else device)
        frames = [s.mattes if isinstance(s.mattes, torch.Tensor) else _stack_mattes(s) for s in samples]
        mattes = torch.stack([torch.as_tensor(m).to(dev, non_blocking=True) for m in frames])
        return mcv_batch_torch_named(mattes, list(cams), grids, spec.threshold, names)
    from .centering import host_frame
    from .volumes import mcv_batch_named

    # torch tensors of mattes (any device) are copied to the host for the Rust kernel
    frames = [host_frame(s.mattes, f"mattes[{f}]" if names is None else names[f]) for f, s in enumerate(samples)]
    return mcv_batch_named(frames, list(cams), grids, spec.threshold, names, num_threads=num_threads)


def _stack_mattes(s: Sample) -> np.ndarray:
    sizes = {np.shape(m) for m in s.mattes}
    if len(sizes) != 1:
        raise ShapeError(f"voxelise: the torch voxeliser needs one image size for all cameras, sample {s.label} has "
                         f"{sorted(sizes)} (use voxeliser='rust')")  # fmt: skip
    return np.stack([np.asarray(m) for m in s.mattes])


def pick_voxeliser(device: Any, trial: Any, repeats: int = 3) -> str:
    """``"rust"`` or ``"torch"``: whichever is faster on ``device`` for the caller's frames.

    On the CPU the Rust kernel (parallel, culled) always; on another device ``trial(name)``
    voxelises one batch with that voxeliser and the best of ``repeats`` wall times decides
    (the first call of each is a warm-up, not counted).
    """
    import time

    if torch.device(device).type == "cpu":
        return "rust"
    best = {}
    for name in ("rust", "torch"):
        trial(name)
        times = []
        for _ in range(int(repeats)):
            t0 = time.perf_counter()
            trial(name)
            times.append(time.perf_counter() - t0)
        best[name] = min(times)
    return min(best, key=lambda k: best[k])


def _from_samples(samples: Sequence[Sample], spec: InputSpec, config: Any, num_threads: int | None) -> dict:
    """The collated-batch layout (numpy) of a list of samples (empty arrays for no sample)."""
    if not samples:
        r = spec.resolution
        out: dict[str, Any] = {"mcv": torch.zeros((0, spec.num_cameras, r, r, r), dtype=torch.uint8),
                               "center": np.zeros((0, 3)), "yaw": np.zeros(0)}  # fmt: skip
        if not config.vision_only:
            out["bone_dirs"] = torch.zeros((0, len(bone_table_or_default(spec)), 3), dtype=torch.float64)
        return out
    given = [s.center for s in samples if s.center is not None]
    if len(given) < len(samples):
        bad = next(s for s in samples if s.center is None)
        raise ArgumentError(f"model_input: sample {bad.label} has no grid center (centre it first)")
    centers = np.stack(given).astype(np.float64)
    yaws = np.array([s.yaw for s in samples], dtype=np.float64)
    given_mcv: list[object] = [s.mcv for s in samples]  # arrays, or tensors on the device (Sample.mcv)
    on_device = [v for v in given_mcv if isinstance(v, torch.Tensor)]
    if len(on_device) == len(samples):  # volumes made on the device
        mcv: Any = torch.stack(on_device)
    elif all(s.mcv is not None for s in samples):
        mcv = torch.from_numpy(np.ascontiguousarray(np.stack([np.asarray(s.mcv) for s in samples])))
    else:
        mcv = torch.from_numpy(np.ascontiguousarray(voxelise(samples, spec, num_threads=num_threads)))
    out = {"mcv": mcv, "center": centers, "yaw": yaws}
    if not config.vision_only:
        quats = [s.bone_quats for s in samples if s.bone_quats is not None]
        if len(quats) < len(samples):
            raise ArgumentError("model_input: the fusion model needs bone_quats on every sample")
        q = np.stack(quats)
        out["bone_dirs"] = torch.from_numpy(bone_directions_local(q, yaws, bone_table_or_default(spec)))
    if any(s.camera_mask is not None for s in samples):
        out["camera_mask"] = np.stack([np.ones(len(s.cameras) or spec.num_cameras, bool) if s.camera_mask is None
                                       else np.asarray(s.camera_mask, bool) for s in samples])  # fmt: skip
    joints = [s.joints for s in samples if s.joints is not None]
    if len(joints) == len(samples):
        out["target"] = torch.from_numpy(world_to_local(np.stack(joints), centers, yaws))
    return out


def model_input(
    batch: Mapping[str, Any] | Sequence[Sample],
    spec: InputSpec,
    config: Any,
    device: Any,
    *,
    camera_mask: Any = None,
    channels_last: bool = False,
    num_threads: int | None = None,
) -> ModelInput:
    """Turn samples into network input: the one function training, evaluation and inference use.

    batch : a list of :class:`~deepfuse.sample.Sample` (each with a ``center``, and an ``mcv`` or
        mattes + cameras to voxelise), or a batch collated from :mod:`deepfuse.data.torch_data`
        (``mcv`` (B, K, R, R, R), ``bone_dirs`` (B, 13, 3) and ``target`` (B, J, 3) already in
        the grid-local frame, ``center`` (B, 3), ``yaw`` (B,)).
    spec : the :class:`InputSpec` (grid, threshold, pooling, bone table); config : the model's
        :class:`~deepfuse.model.DeepFuseConfig`; device : where the tensors go (``"cpu"``,
        ``"cuda"``, ``"cuda:1"``, a :class:`torch.device`, or None / ``"auto"``: CUDA when
        available; :func:`resolve_device`).
    camera_mask : optional (K,) 0/1 weights: the channels of cameras left out are zeroed.
    An empty batch (no sample, or a collated batch of 0 volumes) gives a :class:`ModelInput` of
    B = 0 (as :func:`voxelise` and :meth:`Estimator.predict_batch` do).
    Raises :class:`~deepfuse.errors.UnknownKeyError` (a ``KeyError``) for a collated batch
    without an ``mcv`` key, :class:`~deepfuse.errors.DTypeError` for an ``mcv`` that is no
    numeric array, :class:`~deepfuse.errors.GridError` when the volumes are not on the spec's grid,
    :class:`~deepfuse.errors.ShapeError` naming ``camera_mask``, ``center`` or ``yaw`` when
    their sizes do not match the K cameras or the B volumes, and
    :class:`~deepfuse.errors.ArgumentError` for a device deepfuse cannot use.
    """
    dev = resolve_device(device)
    if isinstance(batch, Mapping) and "mcv" not in batch:
        raise UnknownKeyError(
            f"model_input: the batch has no 'mcv' key (the volumes, (B, K, R, R, R)); its keys are "
            f"{short_repr(list(batch), 400)}"
        )
    b = _from_samples(list(batch), spec, config, num_threads) if not isinstance(batch, Mapping) else batch
    mcv = b["mcv"] if isinstance(b["mcv"], torch.Tensor) else real_tensor(b["mcv"], "model_input: mcv")
    if mcv.dim() != 5 or mcv.shape[1] != spec.num_cameras:
        raise ShapeError(f"model_input: mcv must be (B, {spec.num_cameras}, R, R, R), got {tuple(mcv.shape)}")
    if mcv.shape[-1] != spec.resolution:
        raise GridError(f"model_input: volumes of {mcv.shape[-1]}^3 voxels, the model takes {spec.resolution}^3")
    if camera_mask is not None:
        mask = as_float_array(camera_mask, "camera_mask")
        if mask.shape != (spec.num_cameras,):
            raise ShapeError(
                f"camera_mask: expected shape ({spec.num_cameras},), one weight per camera, got {mask.shape}"
            )
        check_finite(mask, "camera_mask")
    n = int(mcv.shape[0])
    centers = _float64(b.get("center"), (n, 3), "center")
    yaws = _float64(b.get("yaw"), (n,), "yaw")
    from .data.torch_data import pool_mcv

    mcv = mcv.to(dev, non_blocking=True)
    if spec.volume == "pvh":
        mcv = pvh_from_mcv(mcv, _channel_mask(b.get("camera_mask"), camera_mask, mcv.shape[:2], dev))
        camera_mask = None  # the cameras left out have left the product
    x = pool_mcv(mcv, spec.pool_factor(config), spec.pooling)
    if camera_mask is not None:
        x = x * torch.as_tensor(np.asarray(camera_mask, dtype=np.float32), device=dev).view(1, -1, 1, 1, 1)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last_3d)
    dirs = b.get("bone_dirs")
    dirs = None if dirs is None or config.vision_only else torch.as_tensor(dirs).to(dev, torch.float32)
    target = b.get("target")
    target = None if target is None else torch.as_tensor(target).to(dev, torch.float32, non_blocking=True)
    return ModelInput(x, dirs, target, centers, yaws)


def pvh_from_mcv(mcv: torch.Tensor, present: torch.Tensor | None = None) -> torch.Tensor:
    """The probabilistic visual hull of thresholded mattes from their multi-channel volume.

    mcv : (B, K, R, R, R) 0/1 (uint8 or float); present : optional (B, K) bool, the cameras that
    take part (absent or shut ones leave the product instead of zeroing it). Both are tensors, or
    numpy arrays (taken as CPU tensors of their dtype, as :func:`model_input` takes volumes).
    Returns a (B, 1, R, R, R) tensor, same dtype: the product over the present cameras of each
    camera's 0/1 value, i.e. what :func:`deepfuse.probabilistic_visual_hull` gives on the
    thresholded mattes; 0 where no camera is present. A complex, string or object input raises
    :class:`~deepfuse.errors.DTypeError` naming it.
    """
    mcv = real_tensor(mcv, "pvh_from_mcv: mcv")
    if mcv.dim() != 5:
        raise ShapeError(f"pvh_from_mcv: mcv must be (B, K, R, R, R), got {tuple(mcv.shape)}")
    if present is None:
        return mcv.amin(dim=1, keepdim=True)
    present = real_tensor(present, "pvh_from_mcv: present")
    if tuple(present.shape) != tuple(mcv.shape[:2]):
        raise ShapeError(f"pvh_from_mcv: present must be {tuple(mcv.shape[:2])}, got {tuple(present.shape)}")
    keep = present.to(device=mcv.device, dtype=torch.bool).view(*present.shape, 1, 1, 1)
    hull = torch.where(keep, mcv, torch.ones((), dtype=mcv.dtype, device=mcv.device)).amin(dim=1, keepdim=True)
    return hull * keep.any(dim=1, keepdim=True).to(mcv.dtype)


def _channel_mask(batch_mask: Any, camera_mask: Any, shape: Any, dev: torch.device) -> torch.Tensor | None:
    """(B, K) bool: the batch's own ``camera_mask`` (absent / shut cameras) and the caller's (K,) one."""
    if batch_mask is None and camera_mask is None:
        return None
    out = torch.ones(tuple(shape), dtype=torch.bool, device=dev)
    if batch_mask is not None:
        m = torch.as_tensor(np.asarray(batch_mask) if not isinstance(batch_mask, torch.Tensor) else batch_mask,
                            device=dev)  # fmt: skip
        if m.numel() != out.numel():
            raise ShapeError(f"camera_mask: the batch's (or samples') camera_mask must be {tuple(out.shape)} "
                             f"(volumes, cameras), got {tuple(m.shape)}")  # fmt: skip
        out &= m.to(torch.bool).view(out.shape)
    if camera_mask is not None:
        out &= torch.as_tensor(np.asarray(camera_mask, dtype=np.float32) > 0, device=dev).view(1, -1)
    return out


def _float64(value: Any, shape: tuple[int, ...], name: str) -> np.ndarray:
    """``value`` (tensor, array, list or None = zeros) as a float64 array broadcast to ``shape``
    (one row for the whole batch, or one per volume): :class:`ShapeError` naming ``name`` else."""
    if value is None:
        return np.zeros(shape)
    if isinstance(value, torch.Tensor):
        value = value.detach().double().cpu().numpy()
    a = as_float_array(value, name)
    row = int(np.prod(shape[1:]))
    if a.size % row or a.size // row not in (1, shape[0]):
        what = f"({shape[0]}, 3) grid centres (mm)" if len(shape) == 2 else f"({shape[0]},) grid yaws (radians)"
        raise ShapeError(f"{name}: expected {what}, one per volume of the batch or one for all, got shape {a.shape}")
    return np.broadcast_to(a.reshape(-1, *shape[1:]), shape).copy()


def forward(model: Any, inp: ModelInput, amp: torch.dtype | None = None) -> dict[str, torch.Tensor]:
    """The network on one :class:`ModelInput` under :func:`autocast` (``amp`` dtype, CUDA only)."""
    with autocast(inp.mcv.device, amp):
        return model(inp.mcv, inp.bone_dirs)


@torch.inference_mode()
def predict_world(
    loaded: LoadedModel,
    samples: Sequence[Sample] | Mapping[str, Any],
    *,
    camera_mask: Any = None,
    amp: Any = None,
    num_threads: int | None = None,
) -> dict[str, np.ndarray]:
    """Both stages in world mm for one batch of samples: ``{"stage1", "stage2"}`` (N, J, 3)
    float64, ``"centers"`` (N, 3), ``"confidence"`` (N, J) in [0, 1]
    (:func:`~deepfuse.confidence.heatmap_confidence` of the stage-2 heatmaps) and, when the
    weights carry a calibration, ``"expected_error"`` (N, J) mm."""
    dev = loaded.device
    inp = model_input(samples, loaded.spec, loaded.config, dev, camera_mask=camera_mask, num_threads=num_threads)
    out = forward(loaded.model, inp, amp_dtype(amp, dev))
    res = {"stage1": inp.to_world(out["j1"]), "stage2": inp.to_world(out["j2"]), "centers": inp.centers}
    return {**res, **confidence_outputs(loaded, out["heatmaps2"])}


def confidence_outputs(loaded: LoadedModel, heatmaps: torch.Tensor) -> dict[str, np.ndarray]:
    """``{"confidence"}`` (N, J) float64 in [0, 1] (:func:`~deepfuse.confidence.heatmap_confidence`
    of stage-2 ``heatmaps`` (N, J, D, D, D)) and, for weights with a confidence calibration,
    ``"expected_error"`` (N, J) mm."""
    from .confidence import heatmap_confidence

    conf = heatmap_confidence(heatmaps, theta=loaded.config.theta).double().cpu().numpy()
    cal = loaded.confidence_calibration
    return {"confidence": conf} if cal is None else {"confidence": conf, "expected_error": cal.expected_error(conf)}


# ------------------------------------------------------------------------------------------------
# Live and batch estimation from mattes + IMU
# ------------------------------------------------------------------------------------------------


class Estimator:
    """Mattes + IMU bone orientations in, joints in world millimetres out.

    ::

        est = Estimator("model.safetensors", cameras, center="previous")
        out = est(mattes, bone_quats)                      # one frame
        out["stage2"], out["center"]                       # (J, 3) and (3,) float64, world mm
        batch = est.predict_batch(frames, bone_quats_seq)  # N frames
        batch["stage2"], batch["centers"]                  # (N, J, 3) and (N, 3) float64, world mm

    Parameters
    ----------
    model : str, os.PathLike, :class:`LoadedModel` or :class:`~deepfuse.model.DeepFuse`
        A weights path (:func:`load_model`), a loaded model (shared, not copied: it is moved to
        ``device``), or a bare network (fed at its own input grid, :func:`as_loaded`).
    cameras : sequence of K :class:`~deepfuse.Camera`
        The calibrated cameras in the model's channel order (K = the weights' camera count).
    center : str, default ``"previous"``
        ``"hull"`` (every frame centred on its visual hull) or ``"previous"`` (tracking: centred
        on the last stage-2 root; the hull for the first frame, after :meth:`reset`, or when the
        last estimate is not finite; ``"tracked"``, the CLI's name, is the same). A fixed point
        is refused: give fixed centres to :meth:`predict_batch` as ``centers``.
    device : None, ``"auto"``, ``"cpu"``, ``"cuda"``, ``"cuda:N"`` or a :class:`torch.device`
        Where the network runs; None (default) or ``"auto"``: CUDA when available, else the CPU.
    num_threads : int or None
        Rust worker threads for the volumes and the hull (None, default: the process default).
    amp : None, bool, ``torch.bfloat16`` or ``torch.float16``
        Mixed precision on CUDA (ignored on the CPU): None or True (default) bfloat16 autocast,
        False off, or the autocast dtype (:func:`check_amp`).
    voxeliser : str, default ``"auto"``
        ``"rust"``, ``"torch"`` (the volume made on ``device`` by :mod:`deepfuse.torch_volumes`,
        identical; all cameras must share one image size) or ``"auto"``: the Rust kernel on the
        CPU (or for cameras of different image sizes); elsewhere both are timed on the first
        frame and the faster one is kept (:func:`pick_voxeliser`; :attr:`voxeliser` holds the
        choice afterwards).

    Inputs per frame: the K mattes, a (K, H, W) array or tensor or a sequence of K (H_k, W_k)
    arrays, each of its camera's image size (uint8 0-255, bool, or float in [0, 1]; foreground
    at or above the weights' matte threshold, ``spec.threshold``, 0.5 = uint8 128), and
    ``bone_quats``, (B, 4) w-first global IMU bone orientations (bone frame -> world; B = 13 for
    the TotalCapture table) in the weights' IMU order. Quaternions must be unit to within 1e-3
    (values printed with 4 decimals pass; each is used normalised); one further off is a
    :class:`~deepfuse.errors.QuaternionError`, as a zero or non-finite one is (normalise drifting
    IMU output first: :func:`deepfuse.quat.normalize`). Vision-only models ignore ``bone_quats``
    (None is accepted). Outputs are float64 numpy arrays in the world frame, millimetres
    (docs/conventions.md: +z up): see :meth:`__call__` and :meth:`predict_batch`.

    Raises (at construction, before any frame): :class:`~deepfuse.errors.ArgumentError` for a
    ``center``, ``voxeliser``, ``amp``, ``num_threads`` or ``device`` that is not one of the
    values above, for a camera count that is not the model's, and for ``voxeliser="torch"``
    with cameras of different image sizes; :class:`~deepfuse.errors.DTypeError` for a
    ``model`` or ``cameras`` of the wrong type; :class:`~deepfuse.errors.MissingInputError` /
    :class:`~deepfuse.errors.FormatError` for a weights path that is missing or unreadable.
    Per frame, errors name the argument as the caller passed it: ``mattes`` (``mattes[c]`` for
    camera c; ``mattes[t]`` / ``mattes[t][c]`` for frame t of :meth:`predict_batch`) and
    ``bone_quats`` (``bone_quats[b]``, ``bone_quats[t, b]``).
    """

    def __init__(
        self,
        model: Any,
        cameras: Sequence[Any],
        *,
        center: str = "previous",
        device: Any = None,
        num_threads: int | None = None,
        amp: Any = None,
        voxeliser: str = "auto",
    ) -> None:
        from .centering import CenterTracker, HullCenterer

        if not isinstance(voxeliser, str) or voxeliser not in VOXELISERS:
            raise ArgumentError(f"voxeliser: expected one of {VOXELISERS}, got {short_repr(voxeliser)}")
        if not isinstance(center, str) or center not in ("hull", "previous", "tracked"):
            raise ArgumentError(
                f"center: expected 'hull' or 'previous' (tracking), got {short_repr(center)} (a fixed grid centre "
                "goes to predict_batch(..., centers=))"
            )
        center = "previous" if center == "tracked" else center  # the CLI's name for it
        amp = check_amp(amp)
        if num_threads is not None:
            from ._threads import resolve

            resolve(num_threads)  # refused here, not at the first frame
        cams = camera_list(cameras)  # DTypeError naming the argument for anything but cameras
        sizes = sorted({tuple(c.image_size) for c in cams})
        if voxeliser == "torch" and len(sizes) > 1:
            raise ArgumentError(
                f"voxeliser: 'torch' needs one image size for all cameras, these have {sizes} (W, H): use 'rust' "
                "or 'auto'"
            )
        self.device = resolve_device(device)
        self.loaded = as_loaded(model, device=self.device).to(self.device)
        self.cameras = cams
        if len(self.cameras) != self.loaded.spec.num_cameras:
            raise ArgumentError(f"cameras: the model takes {self.loaded.spec.num_cameras}, got {len(self.cameras)}")
        self.center = center
        self.num_threads = num_threads
        self.amp = amp
        hull = HullCenterer(self.cameras, threshold=self.loaded.spec.threshold, num_threads=num_threads)
        self.tracker = CenterTracker(hull, mode=center)
        if voxeliser == "auto" and (self.device.type == "cpu" or len(sizes) > 1):
            voxeliser = "rust"  # the torch voxeliser takes one image size only
        self.voxeliser = voxeliser

    def make_volumes(self, samples: Sequence[Sample]) -> np.ndarray | torch.Tensor:
        """(N, K, R, R, R) uint8 volumes of ``samples`` (with mattes and centres) made by
        :attr:`voxeliser` (chosen here on first use when ``"auto"``): an array, or a tensor on
        the device."""
        return self._make_volumes(samples, None)

    def _make_volumes(self, samples: Sequence[Sample], names: Sequence[str] | None) -> np.ndarray | torch.Tensor:
        """:meth:`make_volumes`, errors calling sample f's mattes ``names[f]`` (:func:`_voxelise`)."""

        def made(voxeliser: str) -> np.ndarray | torch.Tensor:
            return _voxelise(samples, self.spec, self.num_threads, voxeliser, self.device, names)

        if self.voxeliser == "auto":
            self.voxeliser = pick_voxeliser(self.device, lambda v: self._sync(made(v)))
        return made(self.voxeliser)

    def volumes(self, samples: Sequence[Sample]) -> list[Sample]:
        """The samples with their ``mcv`` from :meth:`make_volumes` and their mattes dropped."""
        return self._volumes(samples, None)

    def _volumes(self, samples: Sequence[Sample], names: Sequence[str] | None) -> list[Sample]:
        """:meth:`volumes`, errors calling sample f's mattes ``names[f]`` (:func:`_voxelise`)."""
        return [s.replace(mcv=v, mattes=None) for s, v in zip(samples, self._make_volumes(samples, names))]

    def _sync(self, vol: Any) -> Any:
        if isinstance(vol, torch.Tensor) and vol.device.type == "cuda":
            torch.cuda.synchronize(vol.device)
        return vol

    @property
    def spec(self) -> InputSpec:
        """The model's :class:`~deepfuse.sample.InputSpec` (grid, cameras, threshold, joints):
        how the volumes are made."""
        return self.loaded.spec

    def reset(self) -> None:
        """Forget the tracked centre (the next frame is centred on its hull)."""
        self.tracker.reset()

    def _empty(self) -> dict[str, np.ndarray]:
        """The result of a batch of no frame: every array with a leading 0."""
        j = self.spec.num_joints
        shapes = {"stage1": (j, 3), "stage2": (j, 3), "centers": (3,), "confidence": (j,)}
        if self.loaded.confidence_calibration is not None:
            shapes["expected_error"] = (j,)
        return {k: np.zeros((0, *v)) for k, v in shapes.items()}

    def _quats(self, bone_quats: Any, n: int | None) -> np.ndarray | None:
        """``bone_quats`` as float64 (B, 4) (``n`` None) or (n, B, 4); None for a vision-only
        model. Raises ShapeError naming the expected shape (IMU count B from the bone table) and
        QuaternionError naming the first zero, non-finite or non-unit quaternion (norm off 1 by
        more than 1e-3) by its index in ``bone_quats`` as passed (``bone_quats[4]``,
        ``bone_quats[2, 4]``; :func:`deepfuse._validate.unit_bone_quats`)."""
        if self.loaded.config.vision_only:
            return None
        bones = len(bone_table_or_default(self.spec))
        want = (bones, 4) if n is None else (n, bones, 4)
        if bone_quats is None and n == 0:
            return None
        if bone_quats is None:
            raise ArgumentError(f"bone_quats: the fusion model needs {want} w-first IMU bone orientations, got None")
        q = as_float_array(bone_quats, "bone_quats")
        if q.shape != want:
            what = f"{bones} IMU bones" + ("" if n is None else f" for {n} frames")
            raise ShapeError(f"bone_quats: expected shape {want} ({what}), got {q.shape}")
        unit_bone_quats(q)  # checked before any frame is processed: geometry.bone_directions_local's message
        return q

    def _check_frame(self, mattes: Any, name: str) -> None:
        """Check the structure of one frame of mattes (``name``: ``mattes``, or ``mattes[t]`` for
        frame t of a batch) before anything is made of it: :class:`DTypeError` for None, text or
        a value that is no array or sequence; :class:`ShapeError` for an array that is not
        (K, H, W), a count other than the K cameras, or a matte (``name[c]``) that is not 2-D or
        not its camera's image size. Shapes only: the values are read once after it (:meth:`_checked_frame`)."""
        k = len(self.cameras)
        want = f"the {k} mattes of one frame (a ({k}, H, W) array or {k} (H, W) arrays)"
        if isinstance(mattes, (list, tuple)):
            count = len(mattes)
            shapes = None
        else:
            shape = None if mattes is None or isinstance(mattes, (str, bytes)) else getattr(mattes, "shape", None)
            if shape is None:
                raise DTypeError(f"{name}: expected {want}, got {type(mattes).__name__}")
            shape = tuple(int(s) for s in shape)
            if len(shape) != 3:
                hint = "one matte per camera" if len(shape) < 3 else (
                    "one frame per call (several frames go to predict_batch)" if name == "mattes" else "one frame")  # fmt: skip
                raise ShapeError(f"{name}: expected (K, H, W) = ({k}, H, W) mattes, got a {len(shape)}-D array "
                                 f"{shape}: {hint}")  # fmt: skip
            count = shape[0]
            shapes = [shape[1:]] * count
        if count != k:
            raise ShapeError(f"{name}: {count} mattes for {k} cameras")
        for c, cam in enumerate(self.cameras):
            if shapes is None:
                try:
                    s = tuple(int(d) for d in np.shape(mattes[c]))
                except (TypeError, ValueError) as exc:  # ragged lists, objects numpy cannot size
                    raise DTypeError(f"{name}[{c}]: cannot be read as a 2-D (H, W) matte ({exc})") from exc
            else:
                s = shapes[c]
            if len(s) != 2:
                raise ShapeError(f"{name}[{c}]: expected a 2-D (H, W) matte, got shape {s}")
            if s != (cam.height, cam.width):
                raise ShapeError(f"{name}[{c}]: shape {s} (H, W) does not match camera {cam.name!r} image_size "
                                 f"{cam.image_size} (W, H)")  # fmt: skip

    def _checked_frame(self, mattes: Any, name: str) -> Any:
        """One frame's mattes, structure already checked (:meth:`_check_frame`), read once for the
        hull and the volume alike: with the Rust voxeliser, host arrays whose values are checked
        and thresholded here (:func:`deepfuse.volumes._binary_frame`: uint8 and bool as they
        are, anything else its bool foreground), so that neither the hull nor the voxeliser reads
        them again; the same centres and volumes, bit for bit, and the same errors naming
        ``name[c]``. Else (the torch voxeliser, or ``"auto"`` before its choice) ``mattes`` as
        passed: the voxeliser on the device reads its own copy."""
        if self.voxeliser != "rust":
            return mattes
        from .centering import host_frame
        from .volumes import _binary_frame

        return _binary_frame(host_frame(mattes, name), name, self.cameras, check_threshold(self.spec.threshold))

    def _hull_frame(self, mattes: Any, checked: Any) -> Any:
        """What the tracker's hull carves: the ``checked`` frame when the hull is the one made here
        (a :class:`~deepfuse.centering.HullCenterer` of the spec's threshold, for which the
        thresholded frame is the same input), else the ``mattes`` as passed."""
        from .centering import HullCenterer

        hull = getattr(self.tracker, "centerer", None)
        return checked if isinstance(hull, HullCenterer) and hull.threshold == self.spec.threshold else mattes

    def _samples(self, mattes: Sequence[Any], q: np.ndarray | None, centers: np.ndarray) -> list[Sample]:
        cams = tuple(self.cameras)
        return [
            Sample(0, "live", t, cameras=cams, mattes=m, bone_quats=None if q is None else q[t], center=c)
            for t, (m, c) in enumerate(zip(mattes, centers))
        ]

    def predict_batch(self, mattes: Sequence[Any], bone_quats: Any, centers: Any = None) -> dict[str, np.ndarray]:
        """Several frames at once.

        mattes : N frames, each as one frame of :meth:`__call__` ((K, H, W) or K (H_k, W_k)
            arrays), as a sequence or an (N, K, H, W) array. bone_quats : (N, B, 4) w-first
            (None for a vision-only model). centers : (N, 3) float, world mm: fixed grid centres,
            one per frame; None (default): each frame's visual hull, or, with
            ``center="previous"``, tracked through the frames one by one (as N calls would).

        Returns a dict of float64 numpy arrays, world frame, mm:

        - ``"stage1"``, ``"stage2"``: (N, J, 3) joints of the two stages;
        - ``"centers"``: (N, 3) the grid centre each frame was voxelised around (the one-frame
          :meth:`__call__` names its (3,) centre ``"center"``);
        - ``"confidence"``: (N, J) per-joint confidence in [0, 1] (unitless);
        - ``"expected_error"``: (N, J) mm, only for weights with a confidence calibration.

        No frame (N = 0) gives these arrays with a leading 0. Raises
        :class:`~deepfuse.errors.DTypeError` / :class:`~deepfuse.errors.ShapeError` naming
        ``mattes[t]`` (or ``mattes[t][c]``) for frame t's mattes, ``bone_quats`` or ``centers``
        of the wrong type or shape (N frames each), :class:`~deepfuse.errors.QuaternionError`
        naming ``bone_quats[t, b]`` for a zero, non-finite or non-unit quaternion,
        :class:`~deepfuse.errors.NonFiniteError` naming ``centers[t]`` or a matte holding NaN;
        all before any frame is processed except the matte values."""
        if mattes is None or isinstance(mattes, (str, bytes, memoryview)):  # a memoryview as the hull refuses it
            raise DTypeError(f"mattes: expected a sequence of frames of mattes, got {type(mattes).__name__}")
        try:
            frames = list(mattes)
        except TypeError as exc:
            raise DTypeError(f"mattes: expected a sequence of frames of mattes, got {type(mattes).__name__}") from exc
        n = len(frames)
        for t, m in enumerate(frames):
            self._check_frame(m, f"mattes[{t}]")
        q = self._quats(bone_quats, n)
        if centers is not None:
            c = as_float_array(centers, "centers")
            if c.shape != (n, 3):
                raise ShapeError(f"centers: expected shape ({n}, 3) for {n} frames of mattes, got {c.shape}")
            bad = ~np.isfinite(c).all(axis=1)
            if bad.any():
                f = int(np.argmax(bad))
                raise NonFiniteError(f"centers[{f}]: non-finite grid centre {c[f].tolist()} (frame {f})")
        if n == 0:
            return self._empty()
        if centers is None and self.center == "previous":
            outs = [self._frame(m, None if q is None else q[t], f"mattes[{t}]") for t, m in enumerate(frames)]
            return {("centers" if k == "center" else k): np.stack([o[k] for o in outs]) for k in outs[0]}
        if centers is None:  # the errors below name frame t's mattes mattes[t], as the caller passed them
            checked = [self._checked_frame(m, f"mattes[{t}]") for t, m in enumerate(frames)]
            hull = [self._hull_frame(m, k) for m, k in zip(frames, checked)]
            c = np.stack([r.center for r in self.tracker.centerer.batch(hull)])
            frames = checked
        return predict_world(self.loaded, self.volumes(self._samples(frames, q, c)), amp=self.amp,
                             num_threads=self.num_threads)  # fmt: skip

    def __call__(self, mattes: Any, bone_quats: Any) -> dict[str, np.ndarray]:
        """One frame.

        mattes : the K mattes, a (K, H, W) array or tensor or K (H_k, W_k) arrays, each of its
            camera's image size (see the class docstring for dtypes and the threshold).
        bone_quats : (B, 4) w-first IMU bone orientations (B = 13 for the TotalCapture table;
            None for a vision-only model).

        Returns a dict of float64 numpy arrays, world frame, mm:

        - ``"stage1"``, ``"stage2"``: (J, 3) joints of the two stages;
        - ``"center"``: (3,) the grid centre the frame was voxelised around (the hull's, or
          the tracked one; :meth:`predict_batch` names its (N, 3) centres ``"centers"``);
        - ``"confidence"``: (J,) per-joint confidence in [0, 1] (unitless);
        - ``"expected_error"``: (J,) mm, only for weights with a confidence calibration.

        With ``center="previous"`` the stage-2 root is the next frame's grid centre. Raises
        :class:`~deepfuse.errors.DTypeError` / :class:`~deepfuse.errors.ShapeError` naming
        ``mattes`` (``mattes: 3 mattes for 8 cameras``) or the camera's matte ``mattes[c]``,
        and ``bone_quats``; :class:`~deepfuse.errors.QuaternionError` naming ``bone_quats[b]``;
        :class:`~deepfuse.errors.NonFiniteError` naming ``mattes[c]`` for a matte holding NaN."""
        return self._frame(mattes, bone_quats, "mattes")

    def _frame(self, mattes: Any, bone_quats: Any, name: str) -> dict[str, np.ndarray]:
        """:meth:`__call__` on one frame whose mattes the errors call ``name``."""
        self._check_frame(mattes, name)
        q = self._quats(bone_quats, None)
        checked = self._checked_frame(mattes, name)  # the values read once, for the hull and the volume
        c = self.tracker.center(self._hull_frame(mattes, checked), name=name)
        q = None if q is None else q[None]
        samples = self._volumes(self._samples([checked], q, c[None]), [name])  # a batch of one frame, named as passed
        out = predict_world(self.loaded, samples, amp=self.amp, num_threads=self.num_threads)
        self.tracker.update(out["stage2"][0, TC_ROOT])
        res = {"stage1": out["stage1"][0], "stage2": out["stage2"][0], "center": out["centers"][0],
               "confidence": out["confidence"][0]}  # fmt: skip
        if "expected_error" in out:
            res["expected_error"] = out["expected_error"][0]
        return res
