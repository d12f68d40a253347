"""PyTorch datasets for training and evaluating DeepFuse.

Three sources, one sample layout:

* :class:`MatteShardTorchDataset` reads the packed mattes of shards (``deepfuse convert``
  output, through :class:`deepfuse.data.shards.ShardDataset`) and voxelises each sample in the
  DataLoader worker (:func:`deepfuse.data.shards.voxelize_packed`) on a grid drawn for it: any
  yaw in ``[-pi, pi]``, a continuous centre offset, the training centring (hull, GT, or GT plus
  a measured hull error) and a grid resolution / voxel size chosen by the training config.
* :class:`ShardTorchDataset` reads in-memory pre-voxelised sources (:class:`MemoryShards`).
  Yaw augmentation is restricted to multiples of ``pi/2`` and applied *exactly*: a quarter turn
  of the sampling grid about +z is a :func:`numpy.rot90` of the volume on its ``(i, j)`` axes
  (no interpolation), with the matching rotation of targets and bone directions
  (:func:`rotate_quarter_turns`). Optional exact translation by whole voxels (:func:`shift_voxels`).
* :class:`TotalCaptureTorchDataset` voxelises TotalCapture-format mattes on the fly in the
  DataLoader workers with :func:`deepfuse.multi_channel_volume`, rotating the *sampling grid* by a
  random yaw in ``[-pi, pi]`` (exact: the grid is rotated, the volume is never resampled).

Frames (docs/conventions.md): the network works in the grid-local frame,
``local = Rz(yaw)^T (p_world - center)`` in mm. Bone directions in that frame are
``Rz(yaw)^T R(q_bone_world) o_b`` with ``o_b`` the bone-frame table
(:data:`deepfuse.skeleton.IMU_BONE_DIRECTION` or one estimated from the training frames' ground
truth and IMU orientations with :func:`deepfuse.skeleton.estimate_imu_bone_directions`).

Both read :class:`deepfuse.sample.Sample` s (the shard source's items, or the reader's frames)
and turn each into an item dict (:func:`collate` stacks them; :func:`deepfuse.inference.model_input`
makes the batch model input)::

    mcv        (K, R, R, R) torch.uint8   occupancy, indexed [camera, i, j, k]
    bone_dirs  (13, 3) float32            unit bone directions, grid-local frame
    target     (J, 3) float32             ground-truth joints, grid-local mm
    joints     (J, 3) float64             ground-truth joints, world mm
    center     (3,) float64               grid centre, world mm (after any voxel shift)
    yaw        float                      grid yaw, radians (after any quarter turns)
    shut       int                        camera channel zeroed by Random Shut, -1 for none
    camera_mask (K,) torch.bool           False for a camera without mattes in that frame (its
                                          channel is all zero) and for the channel Random Shut
                                          zeroed: the cameras a probabilistic visual hull
                                          (``data.volume=pvh``) multiplies over
    subject, sequence, frame, partial, seen, index   metadata (int, str, int, bool, bool, int)

Each dataset also says what it yields as an :class:`~deepfuse.sample.InputSpec`
(``input_spec(num_joints=..., pooling=...)``), which training writes into the weights.

Augmentation randomness comes from a generator seeded by ``(seed, epoch, index)`` only, so a
sample is the same whichever worker loads it, in whatever order: this is what makes training
exactly resumable (see :class:`ResumableSampler`) and runs reproducible across worker counts.
"""

from __future__ import annotations

import math
import os
import random
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from .. import skeleton
from .._validate import as_index
from ..errors import ArgumentError, DTypeError, ShapeError
from ..geometry import bone_directions_local, local_to_world, rz, world_to_local
from ..sample import CENTER_MODES, InputSpec, Sample, joint_set_for

__all__ = [
    "rz",
    "world_to_local",
    "local_to_world",
    "bone_directions_local",
    "rotate_quarter_turns",
    "shift_voxels",
    "random_shut",
    "pool_mcv",
    "sample_rng",
    "seed_worker",
    "ResumableSampler",
    "ShardTorchDataset",
    "MatteShardTorchDataset",
    "TRAIN_CENTER_MODES",
    "hull_error_offsets",
    "TotalCaptureTorchDataset",
    "partial_flags",
    "MemoryShards",
    "base_dataset",
    "collate",
]


# The grid-local frame functions (rz, world_to_local, local_to_world, bone_directions_local) are
# deepfuse.geometry's, re-exported here for convenience.


# ------------------------------------------------------------------------------------------------
# Exact augmentations on a volume
# ------------------------------------------------------------------------------------------------


def _rz_quarter(m: int) -> np.ndarray:
    """Rz(m * pi/2) with exact integer entries."""
    m %= 4
    c, s = ((1, 0), (0, 1), (-1, 0), (0, -1))[m]
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


def rotate_quarter_turns(mcv: np.ndarray, turns: int, *vectors: np.ndarray, yaw: float | None = None) -> tuple:
    """Turn the sampling grid by ``turns * pi/2`` about +z, exactly.

    mcv : (K, R, R, R) volume indexed ``[c, i, j, k]`` sampled on a cube grid of yaw ``yaw0``.
    Returns the volume of the same cube sampled with yaw ``yaw0 + turns * pi/2``: voxel
    ``(i, j)`` of the new grid is voxel ``(R-1-j, i)`` of the old one for one quarter turn, i.e.
    ``np.rot90(mcv, -turns, axes=(1, 2))``. Each of ``vectors`` ((..., 3) grid-local mm positions
    or directions) is re-expressed in the new grid frame (``Rz(turns*pi/2)^T v``). With ``yaw``
    the new yaw (``yaw + turns*pi/2``) is returned last.

    Returns ``(mcv_rotated, *vectors_rotated[, yaw_new])``; the volume is a view when possible.
    """
    m = int(turns) % 4
    out_vol = np.rot90(mcv, -m, axes=(1, 2)) if m else mcv
    r = _rz_quarter(m)
    out = [out_vol] + [np.asarray(v, dtype=np.float64) @ r for v in vectors]
    if yaw is not None:
        out.append(math.remainder(float(yaw) + m * math.pi / 2, 2 * math.pi))
    return tuple(out)


def shift_voxels(mcv: np.ndarray, shift: Sequence[int] | np.ndarray, voxel_size: float, *vectors: np.ndarray) -> tuple:
    """Move the grid centre by whole voxels along the grid axes, exactly.

    mcv : (K, R, R, R). shift : (3,) integers ``n``: the new centre is ``center + Rz(yaw) n s``,
    so ``new[c, i, j, k] = old[c, i+n0, j+n1, k+n2]`` with voxels from outside the old cube set to
    0 (unknown, assumed empty). ``vectors`` ((..., 3) grid-local *positions* in mm) become
    ``v - n s``. Returns ``(mcv_shifted, *vectors_shifted)``; use the returned centre offset
    ``n s`` (grid frame) to update the world centre.
    """
    n = [int(x) for x in shift]
    if len(n) != 3:
        raise ArgumentError(f"shift: expected 3 integers, got {shift!r}")
    out_vectors = [
        np.asarray(v, dtype=np.float64) - np.asarray(n, dtype=np.float64) * float(voxel_size) for v in vectors
    ]
    if not any(n):
        return (mcv, *out_vectors)
    r = mcv.shape[1]
    out = np.zeros_like(mcv)
    src, dst = [slice(None)], [slice(None)]
    for a in n:
        if abs(a) >= r:
            return (out, *out_vectors)
        src.append(slice(max(a, 0), r + min(a, 0)))
        dst.append(slice(max(-a, 0), r - max(a, 0)))
    out[tuple(dst)] = mcv[tuple(src)]
    return (out, *out_vectors)


def random_shut(mcv: np.ndarray, rng: np.random.Generator, p: float) -> tuple[np.ndarray, int]:
    """ "Random Shut" (DeepFuse section 3.4): with probability ``p`` zero one random camera channel.

    mcv : (K, R, R, R); rng : the sample's generator. Returns ``(mcv, k)`` where ``k`` is the
    zeroed channel (chosen uniformly) or -1 when none was; the input is copied, never modified.
    The generator is always advanced by the same two draws, whatever the outcome.
    """
    u = rng.random()
    k = int(rng.integers(mcv.shape[0]))
    if u < p:
        mcv = np.array(mcv, copy=True)
        mcv[k] = 0
        return mcv, k
    return mcv, -1


def pool_mcv(mcv: torch.Tensor, factor: int, mode: str = "mean") -> torch.Tensor:
    """Network input from a stored MCV: float in [0, 1], average- or max-pooled by ``factor``.

    mcv : (B, K, R, R, R) uint8/bool/float occupancy. factor : 1 (no pooling) or the ratio of the
    stored resolution to the model's ``input_resolution`` (the same 2.24 m cube: voxel size
    grows by ``factor``). mode : ``"mean"`` (fraction of occupied sub-voxels) or ``"max"``.
    Returns (B, K, R/factor, R/factor, R/factor) float32 on the input's device.
    """
    x = mcv.float()
    if not mcv.is_floating_point():
        x = x.clamp_(0, 1)
    if factor == 1:
        return x
    if mode == "mean":
        return torch.nn.functional.avg_pool3d(x, factor)
    if mode == "max":
        return torch.nn.functional.max_pool3d(x, factor)
    raise ArgumentError(f"pool_mcv: mode must be 'mean' or 'max', got {mode!r}")


# ------------------------------------------------------------------------------------------------
# Seeding and sampling
# ------------------------------------------------------------------------------------------------


def sample_rng(seed: int, epoch: int, index: int) -> np.random.Generator:
    """The augmentation generator of one sample: a function of ``(seed, epoch, index)`` only
    (every bit of a seed up to 2**64 - 1 counts; seeds below 2**32 keep their streams)."""
    return np.random.default_rng([int(seed) % 2**64, int(epoch) & 0xFFFFFFFF, int(index) & 0xFFFFFFFF, 0x5EED])


def seed_worker(worker_id: int) -> None:
    """DataLoader ``worker_init_fn``: seed Python's and numpy's global generators from the
    worker's torch seed (which torch derives from the loader's base seed and the worker id), and
    keep each worker's Rust and torch thread pools to one thread (the workers are the parallelism)."""
    s = torch.initial_seed() % 2**32
    random.seed(s)
    np.random.seed(s)
    torch.set_num_threads(1)
    try:
        from .. import set_num_threads

        set_num_threads(1)
    except Exception:  # pragma: no cover - extension missing
        pass


class ResumableSampler(Sampler[int]):
    """Seeded epoch-wise sampler with a resumable position; partitions like ``DistributedSampler``.

    The order of epoch ``e`` is ``permutation(n)`` of a generator seeded by ``(seed, e)`` (or
    ``0..n-1`` without shuffling), padded by wrapping (or truncated with ``drop_last``) to a
    multiple of ``num_replicas``; replica ``rank`` takes every ``num_replicas``-th index from
    position ``rank``. :meth:`set_epoch` selects the epoch and :meth:`set_start` skips the first
    ``start`` indices of this replica's share (the samples already consumed when a checkpoint was
    written), so a resumed run sees exactly the samples the uninterrupted one would have.
    ``pad=False`` (evaluation: every sample exactly once over all replicas) neither pads nor
    truncates: the first ``n % num_replicas`` replicas take one sample more than the others.
    """

    def __init__(
        self,
        num_samples: int,
        *,
        shuffle: bool = True,
        seed: int = 0,
        num_replicas: int = 1,
        rank: int = 0,
        drop_last: bool = False,
        pad: bool = True,
    ) -> None:
        if num_samples < 1:
            raise ArgumentError(f"ResumableSampler: needs at least one sample, got {num_samples}")
        if not 0 <= rank < num_replicas:
            raise ArgumentError(f"ResumableSampler: rank {rank} out of range for {num_replicas} replicas")
        self.n = int(num_samples)
        self.shuffle = bool(shuffle)
        self.seed = int(seed)
        self.num_replicas = int(num_replicas)
        self.rank = int(rank)
        self.drop_last = bool(drop_last)
        self.pad = bool(pad)
        self.epoch = 0
        self.start = 0

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose order is drawn (its shuffle is seeded by ``(seed, epoch)``);
        call before iterating each epoch. Does not reset :meth:`set_start`'s skip."""
        self.epoch = int(epoch)

    def set_start(self, start: int) -> None:
        """Skip the first ``start`` indices of this replica's share of the current epoch."""
        self.start = max(0, int(start))

    def _per_replica(self) -> int:
        if self.drop_last:
            return self.n // self.num_replicas
        if not self.pad:
            return len(range(self.rank, self.n, self.num_replicas))
        return -(-self.n // self.num_replicas)

    def order(self) -> np.ndarray:
        """(per_replica,) int64 indices of this replica for the current epoch (no skipping)."""
        if self.shuffle:
            idx = np.random.default_rng([self.seed % 2**64, self.epoch & 0xFFFFFFFF, 0x5A3]).permutation(self.n)
        else:
            idx = np.arange(self.n)
        if not self.pad and not self.drop_last:
            return idx[self.rank :: self.num_replicas]
        total = self._per_replica() * self.num_replicas
        if total > self.n:
            idx = np.concatenate([idx, np.resize(idx, total - self.n)])
        idx = idx[:total]
        return idx[self.rank :: self.num_replicas]

    def __iter__(self) -> Iterator[int]:
        return iter(self.order()[self.start :].tolist())

    def __len__(self) -> int:
        return max(0, self._per_replica() - self.start)


# ------------------------------------------------------------------------------------------------
# Datasets
# ------------------------------------------------------------------------------------------------


def base_dataset(ds: Any) -> Any:
    """The dataset under any :class:`torch.utils.data.Subset` wrappers."""
    from torch.utils.data import Subset

    while isinstance(ds, Subset):
        ds = ds.dataset
    return ds


def collate(batch: list[dict]) -> dict[str, Any]:
    """DataLoader ``collate_fn`` for the items of these datasets: tensors are stacked; bools,
    ints and floats become (B,) tensors (bool, int64, float64); anything else a list."""
    out: dict[str, Any] = {}
    for k in batch[0]:
        vals = [b[k] for b in batch]
        if isinstance(vals[0], torch.Tensor):
            out[k] = torch.stack(vals)
        elif isinstance(vals[0], (bool, np.bool_)):
            out[k] = torch.tensor([bool(v) for v in vals])
        elif isinstance(vals[0], (int, np.integer)):
            out[k] = torch.tensor([int(v) for v in vals], dtype=torch.int64)
        elif isinstance(vals[0], (float, np.floating)):
            out[k] = torch.tensor([float(v) for v in vals], dtype=torch.float64)
        else:
            out[k] = vals
    return out


def _item(
    s: Sample, index: int, mcv: np.ndarray, target: np.ndarray, dirs: np.ndarray, center: Any, yaw: float
) -> dict:
    """The item layout of the module docstring, from a sample and its (augmented) grid-local data."""
    return {
        "mcv": mcv,
        "bone_dirs": torch.from_numpy(np.asarray(dirs, dtype=np.float32)),
        "target": torch.from_numpy(np.asarray(target, dtype=np.float32)),
        "joints": torch.from_numpy(np.array(s.joints, dtype=np.float64)),
        "center": torch.from_numpy(np.array(center, dtype=np.float64).reshape(3)),
        "yaw": float(yaw),
        "subject": int(s.subject),
        "sequence": s.sequence,
        "frame": int(s.frame),
        "partial": bool(s.partial),
        "seen": True if s.seen is None else bool(s.seen),
        "index": int(index),
    }


def _spec(*, resolution: int, voxel_size: float, cameras: Sequence[Any], num_cameras: int, center: Any,
          bone_table: np.ndarray | None, threshold: float, pooling: str, num_joints: int) -> InputSpec:  # fmt: skip
    names = tuple(str(getattr(c, "name", "") or f"cam{i + 1}") for i, c in enumerate(cameras))
    return InputSpec(
        resolution=int(resolution), voxel_size=float(voxel_size), num_cameras=int(num_cameras),
        camera_names=names if len(names) == int(num_cameras) else (), num_joints=int(num_joints),
        joint_set=joint_set_for(num_joints), threshold=float(threshold),
        center=center if center in CENTER_MODES else "hull", pooling=pooling,
        bone_directions=None if bone_table is None else tuple(map(tuple, np.asarray(bone_table, dtype=np.float64).tolist())),
    )  # fmt: skip


class _AugmentMixin:
    """Shared augmentation state: epoch, seed, Random Shut, bone table."""

    seed: int
    epoch: int
    train: bool
    random_shut_p: float

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose augmentation is drawn (call before building each epoch's iterator)."""
        self.epoch = int(epoch)

    def _finish(self, rng: np.random.Generator | None, sample: dict, present: Any) -> dict:
        """Random Shut (the sample generator's last draws), the volume as a uint8 tensor, and
        ``camera_mask``: ``present`` ((K,) bools, the cameras with mattes) less the shut channel.
        Every dataset yields the mask, so a probabilistic visual hull leaves a shut camera out of
        its product instead of being zeroed by its empty channel."""
        shut = -1
        mcv = sample["mcv"]
        if rng is not None and self.random_shut_p > 0:
            mcv, shut = random_shut(mcv, rng, self.random_shut_p)
        sample["mcv"] = torch.from_numpy(np.ascontiguousarray(mcv, dtype=np.uint8))
        sample["shut"] = shut
        mask = np.array(present, dtype=bool).reshape(-1)
        if mask.shape != (mcv.shape[0],):
            raise ShapeError(f"camera_mask: {mask.shape[0]} camera flags for a volume of {mcv.shape[0]} channels")
        if shut >= 0:
            mask[shut] = False
        sample["camera_mask"] = torch.from_numpy(mask)
        return sample


class ShardTorchDataset(_AugmentMixin, Dataset):
    """Training/evaluation samples from an in-memory source of pre-voxelised volumes.

    Parameters
    ----------
    shards : a volume source like :class:`MemoryShards`: ``__len__``, ``__getitem__`` returning a
        :class:`~deepfuse.sample.Sample` with ``mcv``, ``joints``, ``bone_quats`` and
        ``center``, and the attributes ``resolution``, ``voxel_size`` (mm), ``center_mode``,
        ``cameras`` and ``num_cameras``.
    train : draw augmentation (else every sample is returned as stored).
    quarter_turns : "random" (a uniformly random multiple of pi/2 per sample when training),
        "none", or a fixed integer number of quarter turns (applied in train and eval; tests).
    random_shut_p : Random Shut probability (training only).
    max_shift : largest whole-voxel shift of the grid centre per axis (training only; 0 = off).
    bone_directions : (13, 3) ``o_b`` table (default :data:`deepfuse.skeleton.IMU_BONE_DIRECTION`).
    seed, indices : augmentation seed; optional subset of shard item indices.
    """

    def __init__(
        self,
        shards: Any,
        *,
        split: str | None = None,
        train: bool = True,
        quarter_turns: str | int = "random",
        random_shut_p: float = 0.0,
        max_shift: int = 0,
        bone_directions: Any = None,
        seed: int = 0,
        indices: Sequence[int] | np.ndarray | None = None,
    ) -> None:
        if isinstance(shards, (str, os.PathLike)):
            raise DTypeError(
                f"ShardTorchDataset: {os.fspath(shards)!r} is a path; shards on disk keep mattes, read them with "
                "MatteShardTorchDataset (ShardTorchDataset takes in-memory volume sources such as MemoryShards)"
            )
        if split is not None:
            raise ArgumentError("split: only applies to MatteShardTorchDataset")
        for attr in ("resolution", "voxel_size", "center_mode", "num_cameras"):
            if not hasattr(shards, attr):
                raise DTypeError(f"ShardTorchDataset: the shard source {type(shards).__name__} has no {attr!r}")
        self.shards = shards
        self.train = bool(train)
        if not (quarter_turns in ("random", "none") or isinstance(quarter_turns, (int, np.integer))):
            raise ArgumentError(f"quarter_turns: expected 'random', 'none' or an integer, got {quarter_turns!r}")
        self.quarter_turns = quarter_turns
        if not 0.0 <= float(random_shut_p) <= 1.0:
            raise ArgumentError(f"random_shut_p: must be in [0, 1], got {random_shut_p}")
        self.random_shut_p = float(random_shut_p) if self.train else 0.0
        self.max_shift = int(max_shift) if self.train else 0
        self.bone_table: np.ndarray | None = np.asarray(
            skeleton.IMU_BONE_DIRECTION if bone_directions is None else bone_directions, dtype=np.float64
        )
        if not getattr(shards, "has_imus", True):
            self.bone_table = None  # Human3.6M: no IMU, no bone directions
        self.voxel_size = float(shards.voxel_size)
        self.resolution = int(shards.resolution)
        self.center_mode = shards.center_mode
        self.seed = int(seed)
        self.epoch = 0
        self.indices = None if indices is None else np.asarray(indices, dtype=np.int64)

    def __len__(self) -> int:
        return len(self.shards) if self.indices is None else int(self.indices.size)

    def input_spec(self, *, num_joints: int, pooling: str = "mean", threshold: float = 0.5) -> InputSpec:
        """The :class:`~deepfuse.sample.InputSpec` of the volumes this dataset yields."""
        return _spec(resolution=self.resolution, voxel_size=self.voxel_size, cameras=list(getattr(self.shards, "cameras", [])),
                     num_cameras=self.shards.num_cameras or self.shards[0].num_cameras, center=self.center_mode, bone_table=self.bone_table,
                     threshold=threshold, pooling=pooling, num_joints=num_joints)  # fmt: skip

    def _augmentation(self, rng: np.random.Generator | None) -> tuple[int, np.ndarray]:
        """(quarter turns, (3,) whole-voxel shift) of one sample."""
        turns = 0
        if isinstance(self.quarter_turns, (int, np.integer)):
            turns = int(self.quarter_turns)
        elif self.quarter_turns == "random" and rng is not None:
            turns = int(rng.integers(4))
        shift = np.zeros(3, int)
        if rng is not None and self.max_shift > 0:
            shift = rng.integers(-self.max_shift, self.max_shift + 1, size=3)
        return turns, shift

    def __getitem__(self, index: int) -> dict:
        index = as_index(index)
        src = index if self.indices is None else int(self.indices[index])
        s = self.shards[src]
        bones = self.bone_table is not None
        if (
            not isinstance(s, Sample)
            or s.mcv is None
            or s.center is None
            or s.joints is None
            or (bones and s.bone_quats is None)
        ):
            raise DTypeError(f"shard item {src}: expected a Sample with mcv, center, joints and bone_quats")
        mcv, center, yaw = np.asarray(s.mcv), s.center, s.yaw
        if mcv.shape[-1] != self.resolution:
            raise ArgumentError(
                f"shard item {src} ({s.label}): {mcv.shape[-1]}^3 volume, the source says {self.resolution}^3"
            )
        target = world_to_local(s.joints, center, yaw)
        dirs = bone_directions_local(s.bone_quats, yaw, self.bone_table) if bones else np.zeros((0, 3))
        rng = sample_rng(self.seed, self.epoch, index) if self.train else None
        turns, shift = self._augmentation(rng)
        if turns:
            mcv, target, dirs, yaw = rotate_quarter_turns(mcv, turns, target, dirs, yaw=yaw)
        if np.any(shift):
            mcv, target = shift_voxels(mcv, shift, self.voxel_size, target)
            center = center + rz(yaw) @ (shift * self.voxel_size)
        return self._finish(rng, _item(s, src, mcv, target, dirs, center, yaw), s.present)


def partial_flags(joints: np.ndarray, cameras: Sequence[Any]) -> np.ndarray:
    """(N,) bool: True where some joint of the frame projects outside some camera's image (or
    behind it). joints : (N, J, 3) world mm; cameras : :class:`deepfuse.Camera` list."""
    j = np.asarray(joints, dtype=np.float64)
    out = np.zeros(j.shape[0], dtype=bool)
    for cam in cameras:
        _, vis = cam.pixels(j)
        out |= ~np.all(vis, axis=-1)
    return out


class TotalCaptureTorchDataset(_AugmentMixin, Dataset):
    """Samples voxelised on the fly from a TotalCapture-format tree (real or synthetic).

    Each sample's grid is ``VoxelGrid(center, yaw, resolution, voxel_size)`` with the centre from
    :func:`deepfuse.centering.grid_center` (``center_mode``; ``"gt"`` is the default for
    training) and, when training, a yaw drawn uniformly from ``[-pi, pi]`` (``yaw_range``); the
    MCV is computed by :func:`deepfuse.multi_channel_volume` from the frame's mattes with that
    grid (exact: rotating the sampling grid, never resampling a volume). Targets are the joints
    in grid-local mm, bone directions ``Rz(yaw)^T R(q_b) o_b``.

    Parameters
    ----------
    root : dataset folder, or an open :class:`deepfuse.data.TotalCapture`.
    sequences : (subject, sequence) pairs, or a split name (``"train"``, ``"test"``...);
        default: every sequence present.
    frame_stride : use every ``frame_stride``-th frame.
    resolution, voxel_size : the sampling grid (default 64 voxels of 35 mm).
    train : draw augmentation. yaw_range : half-width of the random yaw (default pi).
    random_shut_p : Random Shut probability (training only).
    center_mode : ``"gt"`` / ``"hull"`` (see :mod:`deepfuse.centering`).
    bone_directions : ``o_b`` table, or ``"estimate"`` to estimate it from the selected frames'
        ground-truth joints and their IMU bone orientations, the quantity the bone layer uses
        (:func:`deepfuse.skeleton.estimate_imu_bone_directions`, as training's
        ``data.bone_directions="estimate"``; a constant IMU-to-bone offset is absorbed).
    threshold : matte threshold on [0, 1]. seed : augmentation seed.
    """

    def __init__(
        self,
        root: Any,
        sequences: Sequence[tuple[int, str]] | str | None = None,
        *,
        frame_stride: int = 1,
        resolution: int = 64,
        voxel_size: float = 35.0,
        train: bool = True,
        yaw_range: float = math.pi,
        random_shut_p: float = 0.0,
        center_mode: str = "gt",
        bone_directions: Any = None,
        threshold: float = 0.5,
        seed: int = 0,
        max_frames_per_sequence: int | None = None,
    ) -> None:
        from .totalcapture import TotalCapture

        self.ds = root if isinstance(root, TotalCapture) else TotalCapture(root)
        if sequences is None:
            pairs = self.ds.sequences()
        elif isinstance(sequences, str):
            pairs = self.ds.split(sequences)
        else:
            pairs = [(int(s), str(q).lower()) for s, q in sequences]
        if not pairs:
            raise ArgumentError(f"TotalCaptureTorchDataset: no sequences selected in {self.ds.root}")
        if not 0.0 <= float(random_shut_p) <= 1.0:
            raise ArgumentError(f"random_shut_p: must be in [0, 1], got {random_shut_p}")
        if not (math.isfinite(float(yaw_range)) and float(yaw_range) >= 0):
            raise ArgumentError(f"yaw_range: must be a finite number >= 0, got {yaw_range!r}")
        self.pairs = pairs
        self.cameras = self.ds.cameras
        self.frame_stride = max(1, int(frame_stride))
        self.resolution = int(resolution)
        self.voxel_size = float(voxel_size)
        self.train = bool(train)
        self.yaw_range = float(yaw_range)
        self.random_shut_p = float(random_shut_p) if self.train else 0.0
        self.center_mode = str(center_mode)
        self.threshold = float(threshold)
        self.seed = int(seed)
        self.epoch = 0
        self._seqs: dict[int, Any] = {}
        # per sequence, the cameras of its mattes as stored (the calibration's, scaled where the
        # videos are smaller than the calibrated image)
        self._cams: dict[int, tuple] = {}
        # per sequence, (K,) bool: the cameras whose mattes exist (TCSequence.camera_mask)
        self._present: dict[int, np.ndarray] = {}
        index: list[tuple[int, int]] = []
        self._joints: list[np.ndarray] = []
        self._bone_quats: list[np.ndarray] = []
        self._partial: list[np.ndarray] = []
        q_all, j_all = [], []
        for si, (s, q) in enumerate(pairs):
            seq = self.ds.open(s, q)
            self._seqs[si] = seq
            self._cams[si] = tuple(seq.matte_cameras)
            self._present[si] = np.asarray(seq.camera_mask, dtype=bool)
            n = seq.num_frames
            frames = np.arange(0, n, self.frame_stride)
            if max_frames_per_sequence is not None:
                frames = frames[: int(max_frames_per_sequence)]
            joints = np.asarray(seq.joints, dtype=np.float64)
            self._joints.append(joints)
            self._bone_quats.append(np.asarray(seq.bone_quats, dtype=np.float64))
            self._partial.append(partial_flags(joints, self.cameras))
            index.extend((si, int(f)) for f in frames)
            if isinstance(bone_directions, str):
                q_all.append(self._bone_quats[-1][frames])
                j_all.append(joints[frames])
        self.index = np.asarray(index, dtype=np.int64).reshape(-1, 2)
        if isinstance(bone_directions, str):
            if bone_directions != "estimate":
                raise ArgumentError(
                    f"bone_directions: expected a (13, 3) table, None or 'estimate', got {bone_directions!r}"
                )
            # the IMU orientations the table is applied to (R(q_b) o_b), not the Vicon joint frames
            # of gt_skel_gbl_ori.txt: a bone whose IMU sits turned on it would point off its joints
            self.bone_table = skeleton.estimate_imu_bone_directions(np.concatenate(j_all), np.concatenate(q_all)).table
        else:
            self.bone_table = np.asarray(
                skeleton.IMU_BONE_DIRECTION if bone_directions is None else bone_directions, dtype=np.float64
            )
        self._centerers: dict[int, Any] = {}  # per sequence (its cameras)

    def __len__(self) -> int:
        return int(self.index.shape[0])

    def __getstate__(self) -> dict:
        st = self.__dict__.copy()
        st["_seqs"] = {k: v for k, v in self._seqs.items()}  # TCSequence drops decoders on pickling
        return st

    def sample(self, index: int) -> Sample:
        """Frame ``index`` as a :class:`~deepfuse.sample.Sample` (mattes, IMU, ground truth; no grid yet)."""
        from .totalcapture import SEEN_SUBJECTS

        si, f = (int(x) for x in self.index[as_index(index)])
        s, q = self.pairs[si]
        present = self._present[si]
        return Sample(s, q, f, cameras=self._cams[si], mattes=self._seqs[si].mattes(f), bone_quats=self._bone_quats[si][f],
                      joints=self._joints[si][f], partial=bool(self._partial[si][f]), seen=int(s) in SEEN_SUBJECTS,
                      camera_mask=None if present.all() else present)  # fmt: skip

    def input_spec(self, *, num_joints: int, pooling: str = "mean", threshold: float | None = None) -> InputSpec:
        """The :class:`~deepfuse.sample.InputSpec` of the volumes this dataset yields."""
        return _spec(resolution=self.resolution, voxel_size=self.voxel_size, cameras=self.cameras,
                     num_cameras=len(self.cameras), center=self.center_mode, bone_table=self.bone_table,
                     threshold=self.threshold if threshold is None else threshold, pooling=pooling, num_joints=num_joints)  # fmt: skip

    def _center(self, s: Sample, si: int) -> np.ndarray:
        from ..centering import HullCenterer, grid_center

        if self.center_mode in ("gt", "gt_bbox"):
            return np.asarray(grid_center(self.center_mode, joints=s.joints), dtype=np.float64).reshape(3)
        if self.center_mode != "hull":
            raise ArgumentError(
                f"center_mode: expected 'gt', 'gt_bbox' or 'hull' for random access, got {self.center_mode!r}"
            )
        hc = self._centerers.get(si)
        if hc is None:
            hc = self._centerers[si] = HullCenterer(list(self._cams[si]), threshold=self.threshold)
        return np.asarray(hc(s.mattes).center, dtype=np.float64).reshape(3)

    def __getitem__(self, index: int) -> dict:
        from ..geometry import VoxelGrid
        from ..volumes import multi_channel_volume

        index = as_index(index)
        s = self.sample(index)
        rng = sample_rng(self.seed, self.epoch, index) if self.train else None
        yaw = float(rng.uniform(-self.yaw_range, self.yaw_range)) if rng is not None else 0.0
        si = int(self.index[index][0])
        center = self._center(s, si)
        grid = VoxelGrid(tuple(center), yaw, self.resolution, self.voxel_size)
        mcv = multi_channel_volume(s.mattes, list(self._cams[si]), grid, self.threshold)
        target = world_to_local(s.joints, center, grid.yaw)
        dirs = bone_directions_local(s.bone_quats, grid.yaw, self.bone_table)
        return self._finish(rng, _item(s, index, mcv, target, dirs, center, grid.yaw), s.present)


#: Training centrings of :class:`MatteShardTorchDataset` (``gt_hull_error``: the ground-truth
#: root plus a hull-minus-root offset drawn from those measured on the training frames).
TRAIN_CENTER_MODES = ("hull", "gt", "gt_bbox", "gt_hull_error")


def hull_error_offsets(shards: Any, indices: Sequence[int] | np.ndarray | None = None) -> np.ndarray:
    """(M, 3) float64 mm: stored hull centre minus ground-truth root joint, over the frames
    ``indices`` of a :class:`~deepfuse.data.shards.ShardDataset` (all by default) whose hull was
    found (``center_ok``). The distribution ``gt_hull_error`` centring samples from."""
    idx = slice(None) if indices is None else np.asarray(indices, dtype=np.int64)
    hull = np.asarray(shards.column("center"), dtype=np.float64)[idx]
    root = np.asarray(shards.column("joints"), dtype=np.float64)[idx][:, 0]
    ok = np.asarray(shards.column("center_ok"), dtype=bool)[idx]
    off = (hull - root)[ok]
    if off.shape[0] == 0:
        raise ArgumentError("hull_error_offsets: no frame with a hull centre to measure the hull error on")
    return off


class MatteShardTorchDataset(_AugmentMixin, Dataset):
    """Training/evaluation samples voxelised on the fly from matte shards (``deepfuse convert``).

    Each sample's grid is ``VoxelGrid(center, yaw, resolution, voxel_size)``, built in the
    DataLoader worker: when training, ``yaw`` is uniform in ``[-yaw_range, yaw_range]`` (exact:
    the sampling grid rotates, nothing is resampled) and the centre moves by a continuous offset
    uniform in ``[-center_jitter, center_jitter]`` mm per world axis and by ``max_shift`` whole
    voxels along the grid axes; the volume comes from the frame's packed mattes through
    :func:`deepfuse.data.shards.voxelize_packed`. Targets are the joints in that grid's local frame
    (:func:`deepfuse.geometry.world_to_local`), bone directions ``Rz(yaw)^T R(q_b) o_b``.

    Parameters
    ----------
    shards : a shard folder / file or an open :class:`~deepfuse.data.shards.ShardDataset`.
    split : with a path, the ShardDataset split filter. indices : optional subset of its frames.
    train : draw augmentation; False: yaw 0, no offset, no Random Shut.
    resolution, voxel_size : the grid (voxels per side, mm): a training choice.
    center_mode : ``"hull"`` (the stored hull centre: what the test sees), ``"gt"``,
        ``"gt_bbox"``, or ``"gt_hull_error"`` (training only: GT root + a random offset from
        ``hull_errors``, by default :func:`hull_error_offsets` over ``indices``).
    random_shut_p : Random Shut probability (training only). bone_directions : ``o_b`` table.
    threshold : the matte threshold training uses; must be the shards' (None: theirs), else
        :class:`~deepfuse.data.shards.ThresholdMismatchError`.
    seed : augmentation seed (a sample depends on ``(seed, epoch, index)`` only).

    Items are the module's item dict; its ``camera_mask`` (K,) bool is False for a camera that
    has no matte in that frame (its channel is all zero) and for the channel Random Shut zeroed.
    The model sees absent cameras exactly as Random Shut trains it to: a zero channel.
    """

    def __init__(
        self,
        shards: Any,
        *,
        split: str | None = None,
        indices: Sequence[int] | np.ndarray | None = None,
        train: bool = True,
        resolution: int = 64,
        voxel_size: float = 35.0,
        center_mode: str = "hull",
        yaw_range: float = math.pi,
        center_jitter: float = 0.0,
        max_shift: int = 0,
        random_shut_p: float = 0.0,
        bone_directions: Any = None,
        threshold: float | None = None,
        hull_errors: Any = None,
        seed: int = 0,
    ) -> None:
        from ..geometry import VoxelGrid
        from .shards import ShardDataset

        if isinstance(shards, (str, os.PathLike)):
            shards = ShardDataset(shards, split=split, float_dtype=np.float64)
        elif split is not None:
            raise ArgumentError("split: only applies when shards is a path")
        if not isinstance(shards, ShardDataset):
            raise DTypeError(
                f"MatteShardTorchDataset: expected a shard path or a ShardDataset, got {type(shards).__name__}"
            )
        VoxelGrid((0.0, 0.0, 0.0), 0.0, int(resolution), float(voxel_size))  # GridError if unusable
        if center_mode not in TRAIN_CENTER_MODES:
            raise ArgumentError(f"center_mode: expected one of {TRAIN_CENTER_MODES}, got {center_mode!r}")
        if center_mode == "gt_hull_error" and not train:
            raise ArgumentError(
                "center_mode 'gt_hull_error' is random, for training only; evaluate with 'hull' or 'gt'"
            )
        if not 0.0 <= float(random_shut_p) <= 1.0:
            raise ArgumentError(f"random_shut_p: must be in [0, 1], got {random_shut_p}")
        for name, v in (("yaw_range", yaw_range), ("center_jitter", center_jitter), ("max_shift", max_shift)):
            if not (math.isfinite(float(v)) and float(v) >= 0):
                raise ArgumentError(f"{name}: must be a finite number >= 0, got {v!r}")
        self.shards = shards
        self.threshold = shards.check_threshold(threshold)
        self.indices = None if indices is None else np.asarray(indices, dtype=np.int64)
        self.train = bool(train)
        self.resolution, self.voxel_size = int(resolution), float(voxel_size)
        self.center_mode = str(center_mode)
        self.yaw_range = float(yaw_range) if self.train else 0.0
        self.center_jitter = float(center_jitter) if self.train else 0.0
        self.max_shift = int(max_shift) if self.train else 0
        self.random_shut_p = float(random_shut_p) if self.train else 0.0
        self.bone_table: np.ndarray | None = np.asarray(
            skeleton.IMU_BONE_DIRECTION if bone_directions is None else bone_directions, dtype=np.float64
        )
        if not shards.has_imus:
            self.bone_table = None  # Human3.6M: no IMU, no bone directions
        self.hull_errors: np.ndarray | None = None
        if self.center_mode == "gt_hull_error":
            off = hull_error_offsets(shards, self.indices) if hull_errors is None else hull_errors
            self.hull_errors = np.asarray(off, dtype=np.float64).reshape(-1, 3)
            if self.hull_errors.shape[0] == 0:
                raise ArgumentError("hull_errors: no offset to draw from")
        self.seed = int(seed)
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.shards) if self.indices is None else int(self.indices.size)

    @property
    def num_cameras(self) -> int:
        """K: the shards' cameras, the channels of every item's ``mcv``."""
        return self.shards.num_cameras

    def input_spec(self, *, num_joints: int, pooling: str = "mean", threshold: float | None = None) -> InputSpec:
        """The :class:`~deepfuse.sample.InputSpec` of the volumes this dataset yields."""
        t = self.threshold if threshold is None else self.shards.check_threshold(threshold)
        centre = "hull" if self.center_mode == "gt_hull_error" else self.center_mode
        return _spec(resolution=self.resolution, voxel_size=self.voxel_size, cameras=self.shards.cameras,
                     num_cameras=self.num_cameras, center=centre, bone_table=self.bone_table, threshold=t,
                     pooling=pooling, num_joints=num_joints)  # fmt: skip

    def grid(self, index: int) -> Any:
        """The :class:`~deepfuse.VoxelGrid` of sample ``index`` this epoch (augmentation included)."""
        index = as_index(index)
        return self._grid(index, self.shards.row(index if self.indices is None else int(self.indices[index])))[0]

    def _grid(self, index: int, item: dict) -> tuple[Any, np.random.Generator | None]:
        """(grid, the sample's generator after the grid's draws) of sample ``index``."""
        from ..geometry import VoxelGrid

        rng = sample_rng(self.seed, self.epoch, index) if self.train else None
        yaw, offset, pick = 0.0, np.zeros(3), None
        if rng is not None:
            if self.yaw_range > 0:
                yaw = float(rng.uniform(-self.yaw_range, self.yaw_range))
            if self.hull_errors is not None:
                pick = self.hull_errors[int(rng.integers(self.hull_errors.shape[0]))]
            if self.center_jitter > 0:
                offset = offset + rng.uniform(-self.center_jitter, self.center_jitter, size=3)
            if self.max_shift > 0:
                n = rng.integers(-self.max_shift, self.max_shift + 1, size=3)
                offset = offset + rz(yaw) @ (n * self.voxel_size)
        mode = "gt" if self.center_mode == "gt_hull_error" else self.center_mode
        center = self.shards.grid_center(item, mode) + offset + (0.0 if pick is None else pick)
        # (3,): grid_center is a (3,) centre, offset and pick (3,) mm
        xyz = (float(center[0]), float(center[1]), float(center[2]))
        return VoxelGrid(xyz, yaw, self.resolution, self.voxel_size), rng

    def __getitem__(self, index: int) -> dict:
        from .shards import voxelize_packed

        index = as_index(index)
        src = index if self.indices is None else int(self.indices[index])
        item = self.shards.row(src)
        grid, rng = self._grid(index, item)
        # the frame's own cameras (Human3.6M's extrinsics differ per subject; mattes stored at
        # another resolution than the calibration's have scaled cameras)
        mcv = voxelize_packed(item["mattes"], self.shards.cameras_at(src), grid, self.threshold)
        center = np.asarray(grid.center, dtype=np.float64)
        target = world_to_local(item["joints"], center, grid.yaw)
        bq = item.get("bone_quats")
        bones = bq is not None and self.bone_table is not None
        dirs = bone_directions_local(bq, grid.yaw, self.bone_table) if bones else np.zeros((0, 3))
        s = Sample(item["subject"], item["sequence"], item["frame"], joints=item["joints"], partial=item["partial"],
                   seen=item["seen"])  # fmt: skip
        return self._finish(rng, _item(s, src, mcv, target, dirs, center, grid.yaw), item["camera_present"])


class MemoryShards:
    """A shard source held in memory: :class:`~deepfuse.sample.Sample` items without files.

    For tests, notebooks and quick experiments. ``items`` is a list of samples with ``mcv``
    (K, R, R, R) uint8, ``bone_quats`` (13, 4), ``joints`` (J, 3) world mm and ``center`` (3,) mm;
    ``meta`` holds ``resolution``, ``voxel_size`` (mm), ``grid_centre`` (the centring mode) and
    optionally ``num_cameras``.
    """

    def __init__(self, items: list[Sample], meta: dict | None = None) -> None:
        self.items = list(items)
        bad = [i for i, s in enumerate(self.items) if not isinstance(s, Sample)]
        if bad:
            raise DTypeError(f"MemoryShards: item {bad[0]} is a {type(self.items[bad[0]]).__name__}, not a Sample")
        self.meta = dict(meta or {})

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> Sample:
        return self.items[as_index(index)]

    @property
    def resolution(self) -> int:
        """R: voxels per grid side, ``meta["resolution"]`` or else the first item's ``mcv`` size
        (:class:`~deepfuse.errors.DTypeError`, a ``TypeError``, when that item has no ``mcv``)."""
        res = self.meta.get("resolution")
        if res:
            return int(res)
        mcv = self.items[0].mcv
        if mcv is None:
            raise DTypeError("MemoryShards: item 0 has no mcv and meta has no 'resolution' to take R from")
        return int(mcv.shape[-1])

    @property
    def voxel_size(self) -> float:
        """Voxel edge in mm, ``meta["voxel_size"]`` (35.0 when absent)."""
        return float(self.meta.get("voxel_size", 35.0))

    @property
    def center_mode(self) -> str | None:
        """The grid-centring mode the volumes were made with, ``meta["grid_centre"]`` (None when
        absent)."""
        return self.meta.get("grid_centre")

    @property
    def num_cameras(self) -> int:
        """K: ``meta["num_cameras"]`` or else the first item's camera count."""
        return int(self.meta.get("num_cameras") or self.items[0].num_cameras)

    cameras: tuple = ()

    @classmethod
    def from_totalcapture(
        cls,
        root: Any,
        sequences: Sequence[tuple[int, str]] | str | None = None,
        *,
        resolution: int = 64,
        voxel_size: float = 35.0,
        center_mode: str = "gt",
        frame_stride: int = 1,
        max_frames_per_sequence: int | None = None,
        threshold: float = 0.5,
    ) -> MemoryShards:
        """Voxelise frames of a TotalCapture-format tree (grid yaw 0) into memory.

        center_mode : ``"gt"``, ``"gt_bbox"`` or ``"hull"`` (:mod:`deepfuse.centering`).
        Memory: K * R^3 bytes per frame (2 MiB at 8 x 64^3, 256 KiB at 8 x 32^3).
        """
        from ..centering import grid_centers
        from ..geometry import VoxelGrid
        from ..volumes import multi_channel_volume_batch
        from .totalcapture import SEEN_SUBJECTS, TotalCapture

        ds = root if isinstance(root, TotalCapture) else TotalCapture(root)
        if sequences is None:
            pairs = ds.sequences()
        elif isinstance(sequences, str):
            pairs = ds.split(sequences)
        else:
            pairs = [(int(s), str(q).lower()) for s, q in sequences]
        cams = ds.cameras
        items: list[Sample] = []
        stride = max(1, int(frame_stride))
        for s, q in pairs:
            seq = ds.open(s, q)
            n = seq.num_frames
            frames = list(range(0, n, stride))
            if max_frames_per_sequence is not None:
                frames = frames[: int(max_frames_per_sequence)]
            if not frames:
                continue
            stop = frames[-1] + 1
            mattes = [m for i, m in enumerate(seq.iter_mattes(0, stop)) if i % stride == 0][: len(frames)]
            joints = np.asarray(seq.joints, dtype=np.float64)[frames]
            bq = np.asarray(seq.bone_quats, dtype=np.float64)[frames]
            if center_mode in ("gt", "gt_bbox"):
                centers = grid_centers(center_mode, joints=joints)
            else:
                centers = grid_centers(center_mode, mattes=mattes, cameras=cams, threshold=threshold)
            assert isinstance(centers, np.ndarray)  # (N, 3) mm: no return_info, so no CenterResult list
            grids = [VoxelGrid(tuple(c), 0.0, resolution, voxel_size) for c in centers]
            mcv = multi_channel_volume_batch(mattes, cams, grids, threshold)
            part = partial_flags(joints, cams)
            for t, f in enumerate(frames):
                items.append(Sample(s, q, f, mcv=mcv[t], bone_quats=bq[t], joints=joints[t], center=centers[t],
                                    center_mode=center_mode, partial=bool(part[t]), seen=int(s) in SEEN_SUBJECTS))  # fmt: skip
        meta = {"resolution": int(resolution), "voxel_size": float(voxel_size), "grid_centre": center_mode,
                "source": str(ds.root), "num_cameras": len(cams)}  # fmt: skip
        return cls(items, meta)
