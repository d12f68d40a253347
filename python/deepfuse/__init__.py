"""deepfuse: real-time 3D human pose estimation fusing multi-view silhouettes with body-worn IMUs.

Public API (README.md)::

    import deepfuse as df
    cam = df.Camera(K, R, t, dist=(), dist_model="none", image_size=(W, H), name="cam1")
    grid = df.VoxelGrid(center=(x, y, z), yaw=0.0, resolution=64, voxel_size=35.0)
    df.multi_channel_volume(mattes, cameras, grid)           # (K, R, R, R) uint8
    df.multi_channel_volume_batch(mattes, cameras, grids)    # (N, K, R, R, R) uint8
    df.multi_channel_volume_packed([df.pack_matte(m) for m in mattes], cameras, grid)  # same, from packed crops
    df.probabilistic_visual_hull(mattes, cameras, grid)      # (R, R, R) float32
    df.bone_cylinders(starts, directions, grid, radius)      # (..., B, R, R, R) uint8
    df.quat.multiply(a, b), df.imu.bone_orientation(q_imu, q_ref, q_bone_calib)
    model = df.load_model("model.safetensors")              # weights + their InputSpec (torch)
    est = df.Estimator(model, cameras, center="previous")   # est(mattes, bone_quats)["stage2"]: (J, 3) mm

``load_model``, ``Estimator`` and ``LoadedModel`` live in :mod:`deepfuse.inference` and are imported
on first use, so ``import deepfuse`` does not import torch.

Units are millimetres, the world is +z up, quaternions are w-first.
"""

from __future__ import annotations

from . import errors, imu, quat, skeleton
from ._threads import get_num_threads, set_num_threads
from .errors import (
    AllocationError,
    ArgumentError,
    CameraError,
    DeepfuseError,
    DTypeError,
    EmptySelectionError,
    FormatError,
    FrameIndexError,
    GridError,
    InternalError,
    MissingInputError,
    NonFiniteError,
    OutputPathError,
    QuaternionError,
    ShapeError,
    UnknownKeyError,
)
from .geometry import Camera, VoxelGrid
from .packed import PackedMatte, pack_matte, unpack_matte
from .sample import InputSpec, Sample
from .volumes import (
    bone_cylinders,
    multi_channel_volume,
    multi_channel_volume_batch,
    multi_channel_volume_packed,
    multi_channel_volume_packed_batch,
    probabilistic_visual_hull,
)

__version__ = "0.1.0"

_LAZY = {"load_model": "inference", "Estimator": "inference", "LoadedModel": "inference"}


def __getattr__(name: str):
    """Torch-backed names, imported from their module on first access."""
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module 'deepfuse' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(f".{mod}", __name__), name)
    globals()[name] = value
    return value


__all__ = [
    "load_model",
    "Estimator",
    "LoadedModel",
    "Sample",
    "InputSpec",
    "Camera",
    "VoxelGrid",
    "multi_channel_volume",
    "multi_channel_volume_batch",
    "multi_channel_volume_packed",
    "multi_channel_volume_packed_batch",
    "PackedMatte",
    "pack_matte",
    "unpack_matte",
    "probabilistic_visual_hull",
    "bone_cylinders",
    "quat",
    "imu",
    "skeleton",
    "errors",
    "set_num_threads",
    "get_num_threads",
    "DeepfuseError",
    "ArgumentError",
    "ShapeError",
    "DTypeError",
    "NonFiniteError",
    "QuaternionError",
    "CameraError",
    "GridError",
    "FormatError",
    "MissingInputError",
    "OutputPathError",
    "EmptySelectionError",
    "UnknownKeyError",
    "FrameIndexError",
    "AllocationError",
    "InternalError",
]
