"""PyTorch datasets for training and evaluating DeepFuse.

Two sources, one sample layout:

* :class:`ShardTorchDataset` reads pre-voxelised shards (``deepfuse convert`` output, through
  :class:`deepfuse.data.shards.ShardDataset`). Yaw augmentation is restricted to multiples of
  ``pi/2`` and applied *exactly*: a quarter turn of the sampling grid about +z is a
  :func:`numpy.rot90` of the volume on its ``(i, j)`` axes (no interpolation), with the matching
  rotation of targets and bone directions (:func:`rotate_quarter_turns`). Optional exact
  translation by whole voxels (:func:`shift_voxels`).
* :class:`TotalCaptureTorchDataset` voxelises TotalCapture-format mattes on the fly in the
  DataLoader workers with :func:`deepfuse.multi_channel_volume`, rotating the *sampling grid* by a
  random yaw in ``[-pi, pi]`` (exact: the grid is rotated, the volume is never resampled).

Frames (docs/conventions.md): the network works in the grid-local frame,
``local = Rz(yaw)^T (p_world - center)`` in mm. Bone directions in that frame are
``Rz(yaw)^T R(q_bone_world) o_b`` with ``o_b`` the bone-frame table
(:data:`deepfuse.skeleton.IMU_BONE_DIRECTION` or one estimated from training ground truth with
:func:`deepfuse.skeleton.estimate_bone_directions`).

Every sample is a dict::

    mcv        (K, R, R, R) torch.uint8   occupancy, indexed [camera, i, j, k]
    bone_dirs  (13, 3) float32            unit bone directions, grid-local frame
    target     (J, 3) float32             ground-truth joints, grid-local mm
    joints     (J, 3) float64             ground-truth joints, world mm
    center     (3,) float64               grid centre, world mm (after any voxel shift)
    yaw        float                      grid yaw, radians (after any quarter turns)
    shut       int                        camera channel zeroed by Random Shut, -1 for none
    subject, sequence, frame, partial, seen, index   metadata (str, str, int, bool, bool, int)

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
    "TotalCaptureTorchDataset",
    "partial_flags",
    "MemoryShards",
    "shard_grid_centre",
]


# ------------------------------------------------------------------------------------------------
# Frames
# ------------------------------------------------------------------------------------------------


def rz(yaw: Any) -> np.ndarray:
    """(..., 3, 3) rotation(s) about +z by ``yaw`` radians (grid-to-world), float64."""
    y = np.asarray(yaw, dtype=np.float64)
    c, s = np.cos(y), np.sin(y)
    z, o = np.zeros_like(y), np.ones_like(y)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def world_to_local(points: Any, center: Any, yaw: Any) -> np.ndarray:
    """World mm -> grid-local mm: ``Rz(yaw)^T (p - center)``.

    points : (..., J, 3) world mm; center : (..., 3) mm; yaw : (...) radians (leading shapes
    broadcast, e.g. (N, J, 3), (N, 3), (N,)). Returns (..., J, 3) float64.
    """
    p = np.asarray(points, dtype=np.float64)
    c = np.asarray(center, dtype=np.float64)[..., None, :]
    r = rz(yaw)
    # v @ R == R^T v for row vectors
    return np.einsum("...jc,...cd->...jd", p - c, r)


def local_to_world(local: Any, center: Any, yaw: Any) -> np.ndarray:
    """Grid-local mm -> world mm: ``center + Rz(yaw) local``; the inverse of :func:`world_to_local`.

    local : (..., J, 3) mm; center : (..., 3) mm; yaw : (...) radians. Returns (..., J, 3) float64.
    """
    l = np.asarray(local, dtype=np.float64)
    r = rz(yaw)
    return np.einsum("...jd,...cd->...jc", l, r) + np.asarray(center, dtype=np.float64)[..., None, :]


def bone_directions_local(bone_quats: Any, yaw: Any, table: Any = None) -> np.ndarray:
    """Unit bone directions in the grid-local frame: ``Rz(yaw)^T R(q_b) o_b``.

    bone_quats : (..., B, 4) w-first global bone orientations (bone frame -> world).
    yaw : (...) radians, the grid's yaw. table : (B, 3) unit ``o_b`` in each bone's frame
    (default :data:`deepfuse.skeleton.IMU_BONE_DIRECTION`). Returns (..., B, 3) float64.
    Non-unit quaternions are normalised; zero or non-finite ones raise ``ValueError``.
    """
    q = np.asarray(bone_quats, dtype=np.float64)
    if q.shape[-1] != 4:
        raise ValueError(f"bone_quats: expected shape (..., B, 4), got {q.shape}")
    o = np.asarray(skeleton.IMU_BONE_DIRECTION if table is None else table, dtype=np.float64)
    if o.shape != (q.shape[-2], 3):
        raise ValueError(f"table: expected shape ({q.shape[-2]}, 3) for {q.shape[-2]} bones, got {o.shape}")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(q)) or np.any(n == 0):
        raise ValueError("bone_quats: holds a non-finite or zero-norm quaternion")
    q = q / n
    w, v = q[..., :1], q[..., 1:]
    # rotate o_b by q: o + 2w (v x o) + 2 v x (v x o)
    t = 2.0 * np.cross(v, o)
    world = o + w * t + np.cross(v, t)
    r = rz(yaw)
    return np.einsum("...bc,...cd->...bd", world, r)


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


def shift_voxels(mcv: np.ndarray, shift: Sequence[int], voxel_size: float, *vectors: np.ndarray) -> tuple:
    """Move the grid centre by whole voxels along the grid axes, exactly.

    mcv : (K, R, R, R). shift : (3,) integers ``n``: the new centre is ``center + Rz(yaw) n s``,
    so ``new[c, i, j, k] = old[c, i+n0, j+n1, k+n2]`` with voxels from outside the old cube set to
    0 (unknown, assumed empty). ``vectors`` ((..., 3) grid-local *positions* in mm) become
    ``v - n s``. Returns ``(mcv_shifted, *vectors_shifted)``; use the returned centre offset
    ``n s`` (grid frame) to update the world centre.
    """
    n = [int(x) for x in shift]
    if len(n) != 3:
        raise ValueError(f"shift: expected 3 integers, got {shift!r}")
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
    raise ValueError(f"pool_mcv: mode must be 'mean' or 'max', got {mode!r}")


# ------------------------------------------------------------------------------------------------
# Seeding and sampling
# ------------------------------------------------------------------------------------------------


def sample_rng(seed: int, epoch: int, index: int) -> np.random.Generator:
    """The augmentation generator of one sample: a function of ``(seed, epoch, index)`` only."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, int(epoch) & 0xFFFFFFFF, int(index) & 0xFFFFFFFF, 0x5EED])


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
    ) -> None:
        if num_samples < 1:
            raise ValueError(f"ResumableSampler: needs at least one sample, got {num_samples}")
        if not 0 <= rank < num_replicas:
            raise ValueError(f"ResumableSampler: rank {rank} out of range for {num_replicas} replicas")
        self.n = int(num_samples)
        self.shuffle = bool(shuffle)
        self.seed = int(seed)
        self.num_replicas = int(num_replicas)
        self.rank = int(rank)
        self.drop_last = bool(drop_last)
        self.epoch = 0
        self.start = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def set_start(self, start: int) -> None:
        """Skip the first ``start`` indices of this replica's share of the current epoch."""
        self.start = max(0, int(start))

    def _per_replica(self) -> int:
        if self.drop_last:
            return self.n // self.num_replicas
        return -(-self.n // self.num_replicas)

    def order(self) -> np.ndarray:
        """(per_replica,) int64 indices of this replica for the current epoch (no skipping)."""
        if self.shuffle:
            idx = np.random.default_rng([self.seed & 0xFFFFFFFF, self.epoch & 0xFFFFFFFF, 0x5A3]).permutation(self.n)
        else:
            idx = np.arange(self.n)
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


def _as_bool(x: Any, default: bool = False) -> bool:
    if x is None:
        return default
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer, float, np.floating)):
        return bool(x)
    if isinstance(x, np.ndarray) and x.size == 1:
        return bool(x.item())
    s = str(x).strip().lower()
    return s in ("1", "true", "yes", "seen", "partial")


def _subject_str(s: Any) -> str:
    if isinstance(s, (int, np.integer)):
        return f"S{int(s)}"
    if isinstance(s, np.ndarray) and s.size == 1:
        return _subject_str(s.item())
    t = str(s)
    return f"S{t}" if t.isdigit() else t.upper() if t.lower().startswith("s") and t[1:].isdigit() else t


class _AugmentMixin:
    """Shared augmentation state: epoch, seed, Random Shut, bone table."""

    seed: int
    epoch: int
    train: bool
    random_shut_p: float

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose augmentation is drawn (call before building each epoch's iterator)."""
        self.epoch = int(epoch)

    def _finish(self, rng: np.random.Generator | None, mcv: np.ndarray, sample: dict) -> dict:
        shut = -1
        if rng is not None and self.random_shut_p > 0:
            mcv, shut = random_shut(mcv, rng, self.random_shut_p)
        sample["mcv"] = torch.from_numpy(np.ascontiguousarray(mcv, dtype=np.uint8))
        sample["shut"] = shut
        return sample


class ShardTorchDataset(_AugmentMixin, Dataset):
    """Training/evaluation samples from pre-voxelised shards.

    Parameters
    ----------
    shards : a folder of shards (opened with :class:`deepfuse.data.shards.ShardDataset`) or an
        object with ``__len__`` and ``__getitem__`` returning the shard item dict (``mcv`` (K, R,
        R, R) uint8, ``bone_quats`` (13, 4), ``joints`` (J, 3) world mm, ``center`` (3,),
        ``yaw``, ``subject``, ``sequence``, ``frame``, ``partial``, ``seen``).
    split : with a path, the ``ShardDataset`` split filter (``"train"``, ``"test"``, ...).
    train : draw augmentation (else every sample is returned as stored).
    quarter_turns : "random" (a uniformly random multiple of pi/2 per sample when training),
        "none", or a fixed integer number of quarter turns (applied in train and eval; tests).
    random_shut_p : Random Shut probability (training only).
    max_shift : largest whole-voxel shift of the grid centre per axis (training only; 0 = off).
    bone_directions : (13, 3) ``o_b`` table (default :data:`deepfuse.skeleton.IMU_BONE_DIRECTION`).
    voxel_size : mm per stored voxel (needed for ``max_shift``; default from the shard
        metadata, else 35).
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
        voxel_size: float | None = None,
        seed: int = 0,
        indices: Sequence[int] | None = None,
    ) -> None:
        if isinstance(shards, (str, os.PathLike)):
            from .shards import ShardDataset

            shards = ShardDataset(shards, split=split, float_dtype=np.float64)
        elif split is not None:
            raise ValueError("split: only applies when shards is a path")
        self.shards = shards
        self.train = bool(train)
        if not (quarter_turns in ("random", "none") or isinstance(quarter_turns, (int, np.integer))):
            raise ValueError(f"quarter_turns: expected 'random', 'none' or an integer, got {quarter_turns!r}")
        self.quarter_turns = quarter_turns
        if not 0.0 <= float(random_shut_p) <= 1.0:
            raise ValueError(f"random_shut_p: must be in [0, 1], got {random_shut_p}")
        self.random_shut_p = float(random_shut_p) if self.train else 0.0
        self.max_shift = int(max_shift) if self.train else 0
        self.bone_table = np.asarray(
            skeleton.IMU_BONE_DIRECTION if bone_directions is None else bone_directions, dtype=np.float64
        )
        if voxel_size is None:
            voxel_size = _shard_meta(shards, "voxel_size", 35.0)
        self.voxel_size = float(voxel_size)
        self.grid_centre = shard_grid_centre(shards)
        self.seed = int(seed)
        self.epoch = 0
        self.indices = None if indices is None else np.asarray(indices, dtype=np.int64)

    def __len__(self) -> int:
        return len(self.shards) if self.indices is None else int(self.indices.size)

    def __getitem__(self, index: int) -> dict:
        index = int(index)
        src = index if self.indices is None else int(self.indices[index])
        item = self.shards[src]
        mcv = np.asarray(item["mcv"])
        if mcv.ndim != 4 or not (mcv.shape[1] == mcv.shape[2] == mcv.shape[3]):
            raise ValueError(f"shard item {src}: mcv must be (K, R, R, R), got {mcv.shape}")
        joints = np.asarray(item["joints"], dtype=np.float64)
        center = np.asarray(item["center"], dtype=np.float64).reshape(3)
        yaw = float(item.get("yaw", 0.0))
        target = world_to_local(joints, center, yaw)
        dirs = bone_directions_local(item["bone_quats"], yaw, self.bone_table)
        rng = sample_rng(self.seed, self.epoch, index) if self.train else None
        turns = 0
        if isinstance(self.quarter_turns, (int, np.integer)):
            turns = int(self.quarter_turns)
        elif self.quarter_turns == "random" and rng is not None:
            turns = int(rng.integers(4))
        if rng is not None:
            shift = (
                rng.integers(-self.max_shift, self.max_shift + 1, size=3) if self.max_shift > 0 else np.zeros(3, int)
            )
        else:
            shift = np.zeros(3, int)
        if turns:
            mcv, target, dirs, yaw = rotate_quarter_turns(mcv, turns, target, dirs, yaw=yaw)
        if np.any(shift):
            mcv, target = shift_voxels(mcv, shift, self.voxel_size, target)
            center = center + rz(yaw) @ (shift * self.voxel_size)
        sample = {
            "bone_dirs": torch.from_numpy(dirs.astype(np.float32)),
            "target": torch.from_numpy(target.astype(np.float32)),
            "joints": torch.from_numpy(joints),
            "center": torch.from_numpy(center),
            "yaw": float(yaw),
            "subject": _subject_str(item.get("subject", "")),
            "sequence": str(item.get("sequence", "")),
            "frame": int(item.get("frame", index)),
            "partial": _as_bool(item.get("partial")),
            "seen": _as_bool(item.get("seen"), True),
            "index": src,
        }
        return self._finish(rng, mcv, sample)


def _shard_meta(shards: Any, key: str, default: Any) -> Any:
    """A metadata value of a shard source: its attribute, or a key of its ``meta``/``config`` dict."""
    v = getattr(shards, key, None)
    if v is not None and not callable(v):
        return v
    for attr in ("meta", "metadata", "config", "info"):
        m = getattr(shards, attr, None)
        if isinstance(m, dict) and key in m:
            return m[key]
    return default


def shard_grid_centre(shards: Any) -> str | None:
    """The grid-centre mode a shard source was made with (``"gt"``, ``"hull"``...), if recorded."""
    for key in ("grid_centre", "center_mode", "center"):
        v = _shard_meta(shards, key, None)
        if isinstance(v, str):
            return v
    return None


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
    bone_directions : ``o_b`` table, or ``"estimate"`` to estimate it from these sequences'
        ground truth (:func:`deepfuse.skeleton.estimate_bone_directions`).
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
            raise ValueError(f"TotalCaptureTorchDataset: no sequences selected in {self.ds.root}")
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
        index: list[tuple[int, int]] = []
        self._joints: list[np.ndarray] = []
        self._bone_quats: list[np.ndarray] = []
        self._partial: list[np.ndarray] = []
        jq_all, j_all = [], []
        for si, (s, q) in enumerate(pairs):
            seq = self.ds.open(s, q)
            self._seqs[si] = seq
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
                jq = seq.joint_quats
                if jq is not None:
                    jq_all.append(np.asarray(jq)[frames])
                    j_all.append(joints[frames])
        self.index = np.asarray(index, dtype=np.int64).reshape(-1, 2)
        if isinstance(bone_directions, str):
            if bone_directions != "estimate":
                raise ValueError(
                    f"bone_directions: expected a (13, 3) table, None or 'estimate', got {bone_directions!r}"
                )
            if not jq_all:
                raise ValueError("bone_directions='estimate' needs gt_skel_gbl_ori.txt joint orientations")
            self.bone_table = skeleton.estimate_bone_directions(np.concatenate(j_all), np.concatenate(jq_all))
        else:
            self.bone_table = np.asarray(
                skeleton.IMU_BONE_DIRECTION if bone_directions is None else bone_directions, dtype=np.float64
            )
        self._centerer: Any = None

    def __len__(self) -> int:
        return int(self.index.shape[0])

    def __getstate__(self) -> dict:
        st = self.__dict__.copy()
        st["_seqs"] = {k: v for k, v in self._seqs.items()}  # TCSequence drops decoders on pickling
        return st

    def _center(self, si: int, f: int, mattes: Any) -> np.ndarray:
        from ..centering import HullCenterer, grid_center

        joints = self._joints[si][f]
        if self.center_mode in ("gt", "gt_bbox"):
            return np.asarray(grid_center(self.center_mode, joints=joints), dtype=np.float64).reshape(3)
        if self.center_mode != "hull":
            raise ValueError(
                f"center_mode: expected 'gt', 'gt_bbox' or 'hull' for random access, got {self.center_mode!r}"
            )
        if self._centerer is None:
            self._centerer = HullCenterer(self.cameras, threshold=self.threshold)
        return np.asarray(self._centerer(mattes).center, dtype=np.float64).reshape(3)

    def __getitem__(self, index: int) -> dict:
        from ..geometry import VoxelGrid
        from ..volumes import multi_channel_volume

        index = int(index)
        si, f = (int(x) for x in self.index[index])
        seq = self._seqs[si]
        mattes = seq.mattes(f)
        joints = self._joints[si][f]
        rng = sample_rng(self.seed, self.epoch, index) if self.train else None
        yaw = float(rng.uniform(-self.yaw_range, self.yaw_range)) if rng is not None else 0.0
        center = self._center(si, f, mattes)
        grid = VoxelGrid(tuple(center), yaw, self.resolution, self.voxel_size)
        mcv = multi_channel_volume(mattes, self.cameras, grid, self.threshold)
        target = world_to_local(joints, center, grid.yaw)
        dirs = bone_directions_local(self._bone_quats[si][f], grid.yaw, self.bone_table)
        s, q = self.pairs[si]
        sample = {
            "bone_dirs": torch.from_numpy(dirs.astype(np.float32)),
            "target": torch.from_numpy(target.astype(np.float32)),
            "joints": torch.from_numpy(joints.copy()),
            "center": torch.from_numpy(center),
            "yaw": float(grid.yaw),
            "subject": f"S{s}",
            "sequence": q,
            "frame": f,
            "partial": bool(self._partial[si][f]),
            "seen": None,
            "index": index,
        }
        from .totalcapture import SEEN_SUBJECTS

        sample["seen"] = int(s) in SEEN_SUBJECTS
        return self._finish(rng, mcv, sample)


class MemoryShards:
    """Shard-like items held in memory: the ``ShardDataset`` item layout without files.

    For tests, notebooks and quick experiments. ``items`` is a list of dicts with ``mcv``
    (K, R, R, R) uint8, ``bone_quats`` (13, 4), ``joints`` (J, 3) world mm, ``center`` (3,) mm,
    ``yaw``, ``subject``, ``sequence``, ``frame``, ``partial``, ``seen``; ``meta`` holds at least
    ``resolution``, ``voxel_size`` and ``grid_centre``.
    """

    def __init__(self, items: list[dict], meta: dict | None = None) -> None:
        self.items = list(items)
        self.meta = dict(meta or {})

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict:
        return self.items[int(index)]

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
        items: list[dict] = []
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
            grids = [VoxelGrid(tuple(c), 0.0, resolution, voxel_size) for c in centers]
            mcv = multi_channel_volume_batch(mattes, cams, grids, threshold)
            part = partial_flags(joints, cams)
            for t, f in enumerate(frames):
                items.append({
                    "mcv": mcv[t], "bone_quats": bq[t], "joints": joints[t], "center": np.asarray(centers[t], dtype=np.float64),
                    "yaw": 0.0, "subject": f"S{s}", "sequence": q, "frame": f, "partial": bool(part[t]),
                    "seen": int(s) in SEEN_SUBJECTS,
                })  # fmt: skip
        meta = {"resolution": int(resolution), "voxel_size": float(voxel_size), "grid_centre": center_mode,
                "source": str(ds.root), "num_cameras": len(cams)}  # fmt: skip
        return cls(items, meta)
