"""Training: ``deepfuse train CONFIG``.

CONFIG is a JSON or TOML file, or the name of a preset in ``deepfuse/configs/``
(``demo_small_fusion``, ``demo_small_vision``, ``paper_totalcapture``, ``paper_synthetic``,
...). A config may ``"extends"`` another (deep merge). Its keys, types, ranges and defaults are
the fields of :class:`~deepfuse.train_config.TrainConfig` (sections ``model``, ``data``,
``optim``, ``train``); ``--set section.key=value`` overrides one, checked against its field.

What a run does (docs/model.md, docs/performance.md):

* loss ``L = sum_j |J1_j - Jgt_j|^2 + sum_j |J2_j - Jgt_j|^2`` in grid-local mm (times the
  model's constant ``loss_scale``: :meth:`deepfuse.model.DeepFuse.loss`);
* RMSProp with step decay (the paper: lr 1e-5, x0.2 every 5 epochs; the authors' public code
  used 5e-5: both are just ``optim.lr``), optional gradient clipping;
* volumes made on the fly (from the packed mattes of shards, or from the mattes of a
  TotalCapture root) on the ``data.mcv_resolution`` x ``data.mcv_voxel_size`` grid, centred as
  ``data.center_mode`` says, with an exact random yaw in [-pi, pi], optional centre offsets
  (``data.center_jitter`` mm, ``data.max_shift`` voxels) and Random Shut (``data.random_shut_p``);
* AMP (bfloat16 autocast by default) on CUDA; DistributedDataParallel when launched by
  ``torchrun`` (``RANK``/``LOCAL_RANK``/``WORLD_SIZE`` from the environment) with a
  DistributedSampler-style partition of a seeded order (:class:`~deepfuse.data.torch_data.ResumableSampler`);
* checkpoints every ``train.checkpoint_every`` steps, at each epoch end and on Ctrl-C, written
  atomically, with everything needed for an *exact* resume (model, optimiser, scheduler, AMP
  scaler, Python/numpy/torch RNG states, epoch and step within the epoch): a resumed run
  reproduces the uninterrupted run's losses and weights bit for bit. Ctrl-C lets the running
  step finish and checkpoints at that step boundary (a second Ctrl-C stops at once, without a
  checkpoint: the last one still resumes exactly). A damaged latest checkpoint is skipped for the
  one before it. Checkpoints load with ``torch.load(weights_only=True)``. Under DDP only the
  main process writes checkpoints and every process must find the same one to resume from (else
  :class:`RunFolderNotSharedError` on every process). A resume refuses a
  config that differs from the checkpoint's in any key but :data:`RESUME_MAY_CHANGE`, and writes
  the same ``metrics.jsonl`` and ``summary.json`` history as the uninterrupted run;
* a non-finite training loss (or weights) stops the run at that step (``NonFiniteError``), with
  nothing of that step written;
* validation MPJPE (stage 1 and 2, mm) every epoch, with the error of predicting every joint at
  the grid centre as a baseline, on the held-out ``val`` split (the last 10 % of each training
  sequence, after a gap; :func:`build_run_data`) centred as the test is (``data.test_center_mode``);
  a config cannot validate on the test split except for monitoring
  (``data.allow_test_validation``, then no best weights are chosen);
* metrics as JSON lines (``metrics.jsonl``), plotted at the end (``training_curves.png``);
* released weights as safetensors (``model.safetensors``, the final weights; ``best.safetensors``
  by validation MPJPE; ``summary.json`` names both and the split best was chosen on) with the
  model config, the input description and the bone-direction table in the metadata
  (:func:`deepfuse.weights.save_weights`, :func:`deepfuse.weights.load_weights`: the run's
  :class:`~deepfuse.sample.InputSpec` from :func:`input_spec`); an estimated bone-direction table
  comes from the training frames' IMU orientations, with per-bone residual angles in the summary.

Python API::

    from deepfuse.train import train, load_config
    result = train("demo_small_fusion", overrides={"train.epochs": 2})
    result["val"]["mpjpe_stage2"]
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import json
import math
import os
import random
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from . import skeleton
from ._argnames import argument_names
from ._atomic import atomic_path, atomic_write_text, check_writable, is_disk_full
from ._words import stderr_line
from .data.shards import open_split, sequence_lengths, shard_keys, split_indices
from .data.torch_data import ResumableSampler, base_dataset, seed_worker
from .data.torch_data import collate as _collate
from .errors import (
    ArgumentError,
    DeepfuseError,
    DTypeError,
    EmptySelectionError,
    FormatError,
    GridError,
    NonFiniteError,
    OutputPathError,
    one_line,
)
from .inference import autocast as _autocast
from .inference import model_input
from .model import DeepFuse, DeepFuseConfig, unwrap
from .sample import InputSpec, subject_label
from .train_config import (
    CONFIG_DIR,
    ConfigError,
    ConfigNotFoundError,
    TrainConfig,
    apply_overrides,
    list_presets,
    load_config,
)
from .weights import CHECKPOINT_FORMAT, load_weights, save_weights

__all__ = [
    "DEFAULTS",
    "CONFIG_DIR",
    "TrainConfig",
    "ConfigError",
    "ConfigNotFoundError",
    "CheckpointError",
    "CheckpointNotFoundError",
    "CheckpointWriteError",
    "OutputWriteError",
    "RunFolderError",
    "RunFolderNotSharedError",
    "RESUME_MAY_CHANGE",
    "config_key",
    "TrainState",
    "list_presets",
    "load_config",
    "apply_overrides",
    "model_config",
    "build_model",
    "build_datasets",
    "build_run_data",
    "RunData",
    "make_loader",
    "train",
    "train_one_epoch",
    "validate",
    "save_checkpoint",
    "load_checkpoint",
    "list_checkpoints",
    "find_latest_checkpoint",
    "save_weights",
    "load_weights",
    "input_spec",
    "configure_parser",
    "run_cli",
]

#: Every config key and its default, as a plain dict (the defaults of :class:`TrainConfig`).
DEFAULTS: dict[str, Any] = TrainConfig().to_dict()


# ------------------------------------------------------------------------------------------------
# Configs (the dataclasses and their loading live in deepfuse.train_config)
# ------------------------------------------------------------------------------------------------


def _as_config(cfg: str | os.PathLike | Mapping[str, Any] | TrainConfig) -> TrainConfig:
    return cfg if isinstance(cfg, TrainConfig) else load_config(cfg)


def model_config(cfg: str | os.PathLike | Mapping[str, Any] | TrainConfig) -> DeepFuseConfig:
    """The :class:`DeepFuseConfig` of a run config (``model.preset`` + overrides)."""
    return _as_config(cfg).network()


def build_model(cfg: str | os.PathLike | Mapping[str, Any] | TrainConfig) -> DeepFuse:
    """A freshly initialised :class:`DeepFuse` for the run config (uses torch's global RNG)."""
    return DeepFuse(model_config(cfg))


# ------------------------------------------------------------------------------------------------
# Data
# ------------------------------------------------------------------------------------------------


def _bone_table(spec: Any) -> Any:
    """The o_b table of ``data.bone_directions`` (already checked by DataConfig), or "estimate"."""
    if spec in (None, "default"):
        return np.asarray(skeleton.IMU_BONE_DIRECTION, dtype=np.float64)
    if isinstance(spec, str):
        return spec
    t = np.asarray(spec, dtype=np.float64)
    return t / np.linalg.norm(t, axis=-1, keepdims=True)


@dataclass
class RunData:
    """The datasets of a run and what they are (:func:`build_run_data`).

    train, val : torch datasets (val may be None). val_split : ``data.val_sequences`` as
    configured (None: no validation). val_centre : the grid centring of the validation samples
    (``"hull"``, ``"gt"``...; what the validation pass uses). selects_best : whether
    ``best.safetensors`` is chosen on the validation split (False for test-split monitoring).
    bones : the bone-direction table's origin (``{"source": "default" | "config" | "estimate", ...}``
    with the estimator's per-bone residual angles).
    """

    train: Any
    val: Any
    val_split: Any = None
    val_centre: str | None = None
    selects_best: bool = True
    bones: dict[str, Any] = field(default_factory=lambda: {"source": "default"})
    #: warnings about the data the run prints at its start (for example hull fallbacks)
    warnings: list[str] = field(default_factory=list)


def _split_name(key: str, spec: Any) -> str | None:
    """A shards split filter from ``data.*_sequences`` (explicit pairs only apply to TotalCapture)."""
    if spec is None or isinstance(spec, str):
        return spec
    raise ConfigError(
        f"data.{key}: [subject, sequence] pairs only apply to data.source='totalcapture'; for shards give a "
        "split name (train, val, train_all, test, test_seen, test_unseen, other, all)"
    )


class EmptySplitError(ConfigError, EmptySelectionError):
    """A config's data split selects no frame (or sequence) of the data: every value is valid,
    the data do not hold what they select; a :class:`ConfigError` that ``deepfuse train`` exits
    1 for, as ``evaluate`` does for an empty selection (not 2, a bad value)."""


def _not_empty(ds: Any, key: str, spec: Any, where: Any) -> Any:
    if ds is not None and len(ds) == 0:
        raise EmptySplitError(f"data.{key}: {spec!r} selects no frame in {where}")
    return ds


def _estimate_bones(joints: np.ndarray, bone_quats: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
    """o_b from the training frames (:func:`~deepfuse.skeleton.estimate_imu_bone_directions`)."""
    if len(joints) == 0:
        raise ConfigError("data.bone_directions='estimate': no training frame to estimate the bone directions from")
    est = skeleton.estimate_imu_bone_directions(joints, bone_quats)
    return est.table, {"source": "estimate", **est.to_dict(), "lines": est.lines()}


def _bones_record(spec: Any) -> dict[str, Any]:
    return {"source": "default" if spec in (None, "default") else "config"}


def build_datasets(cfg: str | os.PathLike | Mapping[str, Any] | TrainConfig) -> tuple[Any, Any]:
    """(train, val) torch datasets of a run config (val may be None); see :func:`build_run_data`."""
    d = build_run_data(cfg)
    return d.train, d.val


def build_run_data(cfg: str | os.PathLike | Mapping[str, Any] | TrainConfig) -> RunData:
    """The datasets of a run config with the held-out validation split (docs/model.md).

    ``data.train_sequences="train"`` keeps each training sequence's frames before the gap,
    ``data.val_sequences="val"`` its last 10 % (:func:`deepfuse.data.totalcapture.holdout_bounds`),
    so the two are disjoint; validation samples are centred with ``data.test_center_mode`` and
    never augmented (volumes are made on the fly for both). An ``"estimate"`` bone table comes
    from the training frames only. Raises :class:`ConfigError` when the data path is unset or a
    filter selects nothing, :class:`~deepfuse.data.shards.ThresholdMismatchError` when
    ``data.threshold`` is not the shards' packing threshold.
    """
    cfg = _as_config(cfg)
    if cfg.data.train is None:
        raise ConfigError("data.train: the training data path is not set (--train-data PATH or --set data.train=PATH)")
    shut = cfg.network().random_shut_p if cfg.data.random_shut_p is None else cfg.data.random_shut_p
    out = _shard_data(cfg, shut) if cfg.data.source == "shards" else _totalcapture_data(cfg, shut)
    out.val_split = None if out.val is None else cfg.data.val_sequences
    out.selects_best = not _on_test(cfg.data.val_sequences)
    return out


def _on_test(spec: Any) -> bool:
    from .data.totalcapture import SPLITS, TEST_SPLITS
    from .h36m_protocols import is_test_split

    if spec is None:
        return False
    if isinstance(spec, str):
        return spec.lower() in TEST_SPLITS or is_test_split(spec)
    subjects, seqs = SPLITS["test"]
    return any(int(s) in subjects and str(q).lower() in seqs for s, q in spec)


def _shard_data(cfg: TrainConfig, shut: float) -> RunData:
    """Train and validation datasets voxelised on the fly from matte shards: training centred
    with ``data.center_mode`` (+ augmentation), validation with ``data.test_center_mode``, both
    on the ``data.mcv_resolution`` x ``data.mcv_voxel_size`` grid at the shards' threshold."""
    from .data.torch_data import MatteShardTorchDataset

    d, seed = cfg.data, cfg.seed
    tr_split = _split_name("train_sequences", d.train_sequences)
    va_split = _split_name("val_sequences", d.val_sequences)
    tr_ds = open_split(d.train, tr_split)
    va_ds = open_split(d.val, va_split) if d.val is not None and va_split is not None else None
    tr_keys = shard_keys(tr_ds)
    va_keys = shard_keys(va_ds) if va_ds is not None else None
    lengths = sequence_lengths(tr_keys, *([va_keys] if va_keys is not None else []))
    tr_idx = split_indices(tr_keys, tr_split, lengths)
    table, bones = _bone_table(d.bone_directions), _bones_record(d.bone_directions)
    if isinstance(table, str):
        table, bones = _estimate_bones(tr_ds.column("joints")[tr_idx], tr_ds.column("bone_quats")[tr_idx])
    _not_empty(tr_idx, "train_sequences", d.train_sequences, d.train)
    grid = {"resolution": d.mcv_resolution, "voxel_size": d.mcv_voxel_size, "bone_directions": table,
            "threshold": d.threshold, "seed": seed}  # fmt: skip
    tr = MatteShardTorchDataset(
        tr_ds, indices=tr_idx, train=True, center_mode=d.center_mode, yaw_range=math.pi if d.yaw_augmentation else 0.0,
        center_jitter=d.center_jitter, max_shift=d.max_shift, random_shut_p=shut, **grid,
    )  # fmt: skip
    va, centre = None, None
    if va_ds is not None and va_keys is not None:  # both or neither
        from .data.shards import ThresholdMismatchError

        centre = d.test_center_mode
        va_idx = split_indices(va_keys, va_split, lengths)
        # validated at the training threshold (data.threshold, or the training shards' packing
        # threshold): validation shards packed at another one are refused like training shards
        try:
            va = MatteShardTorchDataset(va_ds, indices=va_idx, train=False, center_mode=centre,
                                        **{**grid, "threshold": tr.threshold})  # fmt: skip
        except ThresholdMismatchError as exc:
            raise ThresholdMismatchError(f"data.val (validation data): {exc}; validation must use the training "
                                         f"data's threshold {tr.threshold:g}") from exc  # fmt: skip
        va = _subset(_not_empty(va, "val_sequences", d.val_sequences, d.val), d.val_max_samples)
    warn = [w for w in (_hull_fallbacks(tr_ds, tr_idx, "data.train", d.train) if d.center_mode == "hull" else None,
                        _hull_fallbacks(va_ds, va_idx, "data.val", d.val) if centre == "hull" else None) if w]  # fmt: skip
    return RunData(tr, va, val_centre=centre, bones=bones, warnings=warn)


#: Share of a split's frames whose stored hull centre is a fallback (empty hull) above which the
#: run warns: their grids are centred on a neighbour's or the capture area's centre, not the body.
HULL_FALLBACK_WARN = 0.1


def _hull_fallbacks(ds: Any, idx: np.ndarray, key: str, path: Any) -> str | None:
    """A warning when more than :data:`HULL_FALLBACK_WARN` of the frames ``idx`` of shard dataset
    ``ds`` have no hull centre of their own (``center_ok`` False), else None: hull-centred grids
    then miss the body (the mattes, or convert's ``--hull-side``, are the usual cause)."""
    ok = np.asarray(ds.column("center_ok"), dtype=bool)[np.asarray(idx, dtype=np.int64)]
    bad = int(ok.size - np.count_nonzero(ok))
    if not ok.size or bad <= HULL_FALLBACK_WARN * ok.size:
        return None
    return (f"{key} ({path}): {bad} of {ok.size} frames ({100 * bad / ok.size:.0f} %) have no hull centre of their "
            "own (the hull was empty at conversion; a neighbour's or the capture area's centre stands in), so "
            "hull-centred grids may miss the body: check the mattes and convert's --hull-side")  # fmt: skip


def _tc_pairs(tc: Any, key: str, spec: Any) -> tuple[list[tuple[int, str]], str | None]:
    """(sequence pairs, frame-level split or None) of ``data.*_sequences`` on a TotalCapture root."""
    from .data.totalcapture import FRAME_SPLITS, SPLITS

    if spec is None:
        return tc.sequences(), None
    if not isinstance(spec, str):
        return [(int(s), str(q).lower()) for s, q in spec], None
    name = spec.lower()
    if name in FRAME_SPLITS:
        return tc.split(FRAME_SPLITS[name][0]), name
    if name in SPLITS:
        return tc.split(name), None
    raise ConfigError(f"data.{key}: unknown split {spec!r} for TotalCapture; expected one of {sorted(FRAME_SPLITS)}")


def _tc_dataset(tc: Any, key: str, spec: Any, **kw: Any) -> Any:
    """A TotalCaptureTorchDataset restricted to the frames of a frame-level split (a Subset)."""
    from torch.utils.data import Subset

    from .data.torch_data import TotalCaptureTorchDataset
    from .data.totalcapture import split_frame_mask

    pairs, split = _tc_pairs(tc, key, spec)
    if not pairs:
        raise EmptySplitError(f"data.{key}: {spec!r} selects no sequence in {tc.root}")
    ds = TotalCaptureTorchDataset(tc, pairs, **kw)
    if split is None:
        return ds
    keep = np.zeros(len(ds), dtype=bool)
    for si in range(len(ds.pairs)):
        m = ds.index[:, 0] == si
        keep[m] = split_frame_mask(split, ds.index[m, 1], len(ds._joints[si]))
    return Subset(ds, np.flatnonzero(keep).tolist())


def _tc_arrays(ds: Any) -> tuple[np.ndarray, np.ndarray]:
    """(joints, bone_quats) of the frames a (Subset of a) TotalCaptureTorchDataset yields."""
    base = base_dataset(ds)
    rows = base.index if base is ds else base.index[np.asarray(ds.indices, dtype=np.int64)]
    if rows.size == 0:
        return np.zeros((0, 21, 3)), np.zeros((0, 13, 4))
    j = np.stack([base._joints[si][f] for si, f in rows])
    q = np.stack([base._bone_quats[si][f] for si, f in rows])
    return j, q


def _totalcapture_data(cfg: TrainConfig, shut: float) -> RunData:
    from .data.totalcapture import TotalCapture

    d, seed = cfg.data, cfg.seed
    if d.center_mode == "gt_hull_error":
        raise ConfigError("data.center_mode: 'gt_hull_error' needs shards (their stored hull centres); "
                          "with data.source='totalcapture' use 'hull' or 'gt'")  # fmt: skip
    table, bones = _bone_table(d.bone_directions), _bones_record(d.bone_directions)
    grid = {"resolution": d.mcv_resolution, "voxel_size": d.mcv_voxel_size, "seed": seed,
            "threshold": 0.5 if d.threshold is None else d.threshold}  # fmt: skip
    assert d.train is not None  # build_run_data refuses an unset data.train
    tc = TotalCapture(d.train)
    tr = _tc_dataset(tc, "train_sequences", d.train_sequences, frame_stride=d.frame_stride, train=True,
                     yaw_range=math.pi if d.yaw_augmentation else 0.0, random_shut_p=shut, center_mode=d.center_mode,
                     bone_directions=None if isinstance(table, str) else table, **grid)  # fmt: skip
    _not_empty(tr, "train_sequences", d.train_sequences, d.train)
    if isinstance(table, str):
        table, bones = _estimate_bones(*_tc_arrays(tr))
        base_dataset(tr).bone_table = table
    va = None
    if d.val_sequences is not None:
        root = tc if d.val is None else TotalCapture(d.val)
        va = _tc_dataset(root, "val_sequences", d.val_sequences, frame_stride=d.val_frame_stride, train=False,
                         center_mode=d.test_center_mode, bone_directions=table, **grid)  # fmt: skip
        va = _subset(_not_empty(va, "val_sequences", d.val_sequences, d.val or d.train), d.val_max_samples)
    return RunData(tr, va, val_centre=None if va is None else d.test_center_mode, bones=bones)


def _subset(ds: Any, max_samples: Any) -> Any:
    if ds is None or max_samples is None or len(ds) <= int(max_samples):
        return ds
    from torch.utils.data import Subset

    idx = np.unique(np.linspace(0, len(ds) - 1, int(max_samples)).round().astype(int))
    return Subset(ds, idx.tolist())


def input_spec(cfg: TrainConfig | Mapping[str, Any], mc: DeepFuseConfig, train_ds: Any) -> InputSpec:
    """The :class:`~deepfuse.sample.InputSpec` of a run: the training dataset's grid, cameras,
    centring and bone table, the config's ``data.pooling``, the model's joints; written into the
    weights. Raises :class:`~deepfuse.errors.GridError` when the volumes do not pool to the model's
    input and :class:`TypeError` for a dataset without ``input_spec()``."""
    base = base_dataset(train_ds)
    if not hasattr(base, "input_spec"):
        raise DTypeError(
            f"training dataset {type(base).__name__}: needs an input_spec() (see deepfuse.data.torch_data)"
        )
    pooling = cfg.data.pooling if isinstance(cfg, TrainConfig) else cfg["data"]["pooling"]
    volume = cfg.data.volume if isinstance(cfg, TrainConfig) else cfg["data"].get("volume", "mcv")
    spec = dataclasses.replace(base.input_spec(num_joints=mc.num_joints, pooling=str(pooling)), volume=str(volume))
    spec.pool_factor(mc)
    return spec


def _worker_init(worker_id: int) -> None:
    """DataLoader worker start: leave Ctrl-C to the main process (which stops at a step boundary
    and shuts the workers down), then seed the worker (:func:`~deepfuse.data.torch_data.seed_worker`)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    seed_worker(worker_id)


def make_loader(
    ds: Any,
    *,
    batch_size: int,
    sampler: Any = None,
    num_workers: int = 0,
    seed: int = 0,
    epoch: int = 0,
    pin_memory: bool = False,
) -> DataLoader:
    """A DataLoader with deepfuse's collate, worker seeding and a generator seeded by
    ``(seed, epoch)`` (so building it never touches torch's global RNG)."""
    g = torch.Generator()
    g.manual_seed((int(seed) * 1_000_003 + int(epoch)) % 2**63)
    return DataLoader(
        ds, batch_size=int(batch_size), sampler=sampler, shuffle=False, num_workers=int(num_workers),
        collate_fn=_collate, worker_init_fn=_worker_init, generator=g, pin_memory=pin_memory,
        persistent_workers=False, drop_last=False,
    )  # fmt: skip


# ------------------------------------------------------------------------------------------------
# One epoch, evaluation
# ------------------------------------------------------------------------------------------------


def train_one_epoch(
    model: torch.nn.Module,
    loader: Iterable[Mapping[str, Any]],
    optimizer: torch.optim.Optimizer,
    *,
    device: torch.device,
    loss_fn: Callable[[dict, torch.Tensor], torch.Tensor] | None = None,
    spec: InputSpec,
    amp_dtype: torch.dtype | None = None,
    scaler: Any = None,
    grad_clip: float | None = None,
    channels_last: bool = False,
    on_step: Callable[[dict[str, Any]], bool | None] | None = None,
) -> dict[str, Any]:
    """Train over ``loader`` once (or until ``on_step`` returns True).

    Each batch becomes model input through :func:`deepfuse.inference.model_input` (``spec``: the
    run's :class:`~deepfuse.sample.InputSpec`), then forward under autocast (``amp_dtype``, CUDA
    only), ``loss_fn(out, target)`` (default the model's
    :meth:`~deepfuse.model.DeepFuse.loss`), backward (through ``scaler`` for float16), optional
    gradient-norm clipping, one optimiser step. ``on_step`` gets a dict with ``loss`` (float),
    ``mpjpe1``/``mpjpe2`` (batch mean joint errors, mm), ``batch_size`` and ``seconds``.

    Returns ``{"steps", "samples", "loss_mean", "mpjpe2_mean", "seconds", "stopped"}``.
    """
    model.train()
    core = unwrap(model)
    if loss_fn is None:
        loss_fn = core.loss
    steps = samples = 0
    loss_sum = mp_sum = 0.0
    t_epoch = time.perf_counter()
    stopped = False
    t0 = time.perf_counter()
    for batch in loader:
        inp = model_input(batch, spec, core.config, device, channels_last=channels_last)
        x, dirs, target = inp.mcv, inp.bone_dirs, inp.target
        if target is None:
            raise ArgumentError("train_one_epoch: a batch carries no ground-truth joints (training needs them)")
        optimizer.zero_grad(set_to_none=True)
        with _autocast(device, amp_dtype):
            out = model(x, dirs)
        loss = loss_fn(out, target)
        if scaler is not None:
            scaler.scale(loss).backward()
            if grad_clip:
                scaler.unscale_(optimizer)
                torch.nn.utils.clip_grad_norm_(model.parameters(), float(grad_clip))
            scaler.step(optimizer)
            scaler.update()
        else:
            loss.backward()
            if grad_clip:
                torch.nn.utils.clip_grad_norm_(model.parameters(), float(grad_clip))
            optimizer.step()
        with torch.no_grad():
            e1 = (out["j1"].float() - target).norm(dim=-1).mean()
            e2 = (out["j2"].float() - target).norm(dim=-1).mean()
        lv, m1, m2 = float(loss.detach()), float(e1), float(e2)
        bs = int(target.shape[0])
        steps += 1
        samples += bs
        loss_sum += lv
        mp_sum += m2
        now = time.perf_counter()
        info = {"loss": lv, "mpjpe1": m1, "mpjpe2": m2, "batch_size": bs, "seconds": now - t0}
        t0 = now
        if on_step is not None and on_step(info):
            stopped = True
            break
    return {
        "steps": steps,
        "samples": samples,
        "loss_mean": loss_sum / max(steps, 1),
        "mpjpe2_mean": mp_sum / max(steps, 1),
        "seconds": time.perf_counter() - t_epoch,
        "stopped": stopped,
    }


@torch.no_grad()
def validate(
    model: torch.nn.Module,
    loader: Iterable[Mapping[str, Any]],
    *,
    device: torch.device,
    spec: InputSpec,
    amp_dtype: torch.dtype | None = None,
    channels_last: bool = False,
    distributed: bool = False,
) -> dict[str, float]:
    """The in-training validation pass: errors in mm, averaged over frames and joints
    (grid-local = world distances). Batches go through :func:`deepfuse.inference.model_input`.

    Returns ``mpjpe_stage1``, ``mpjpe_stage2``, ``baseline_grid_centre`` (every joint predicted
    at the grid centre), ``num_samples``. With ``distributed`` the sums are all-reduced.
    """
    core = unwrap(model)
    was_training = core.training
    core.eval()
    sums = torch.zeros(4, dtype=torch.float64)
    try:  # the model goes back to its mode whatever happens (a bad batch, an interrupt)
        for batch in loader:
            inp = model_input(batch, spec, core.config, device, channels_last=channels_last)
            if inp.target is None:
                raise ArgumentError("validate: a batch carries no ground-truth joints (validation needs them)")
            with _autocast(device, amp_dtype):
                out = core(inp.mcv, inp.bone_dirs)
            t = inp.target.double()
            sums[0] += (out["j1"].double() - t).norm(dim=-1).mean(dim=-1).sum().cpu()
            sums[1] += (out["j2"].double() - t).norm(dim=-1).mean(dim=-1).sum().cpu()
            sums[2] += t.norm(dim=-1).mean(dim=-1).sum().cpu()
            sums[3] += t.shape[0]
        if distributed and torch.distributed.is_initialized():
            s = sums.to(device)
            torch.distributed.all_reduce(s)
            sums = s.cpu()
    finally:
        core.train(was_training)
    n = max(float(sums[3]), 1.0)
    return {
        "mpjpe_stage1": float(sums[0]) / n,
        "mpjpe_stage2": float(sums[1]) / n,
        "baseline_grid_centre": float(sums[2]) / n,
        "num_samples": int(sums[3]),
    }


# ------------------------------------------------------------------------------------------------
# Checkpoints and released weights
# ------------------------------------------------------------------------------------------------


class CheckpointError(FormatError):
    """A training checkpoint that cannot be read (truncated, empty, not a deepfuse checkpoint)."""


class CheckpointNotFoundError(DeepfuseError, FileNotFoundError):
    """A checkpoint path that does not exist, or ``resume=True`` with no checkpoint in the run folder."""


class OutputWriteError(DeepfuseError, OSError):
    """An output of a run (a checkpoint, the weights) could not be written: the message names the
    file and the cause (a full disk, a file size limit, ...)."""


class CheckpointWriteError(OutputWriteError):
    """A training checkpoint could not be written (see :class:`OutputWriteError`)."""


class RunFolderError(OutputPathError, NotADirectoryError):
    """The run folder (``--out`` / ``out_dir``) exists and is not a folder, or lies below a file.
    An :class:`~deepfuse.errors.OutputPathError` (exit 1 on the command line)."""


class RunFolderNotSharedError(DeepfuseError, OSError):
    """Under DDP, the processes of a run do not find the same checkpoint to resume from in the run
    folder (``--out`` / ``out_dir``): it is not on a file system every process sees (several
    nodes, each with its own disk), while only the main process writes checkpoints. Raised on
    every process; the message says what each one found."""


def _write_failure(exc: BaseException, folder: Path) -> str:
    """Why writing into ``folder`` failed, for people: the disk or a size limit where that is the
    cause (torch reports a file size limit as an ``unexpected pos`` RuntimeError), else the error."""
    import shutil

    first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
    if is_disk_full(exc):
        return f"no room to write: the disk is full or a size limit (quota, ulimit -f) was reached ({first})"
    with contextlib.suppress(ImportError, OSError, ValueError):
        import resource

        soft = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
        if soft != resource.RLIM_INFINITY:
            return f"the file size limit (ulimit -f: {soft} bytes) was probably reached ({type(exc).__name__}: {first})"
    with contextlib.suppress(OSError):
        if shutil.disk_usage(folder).free < 64 * 2**20:
            return f"the disk is full ({type(exc).__name__}: {first})"
    return f"{type(exc).__name__}: {first}"


def _rng_state() -> dict[str, Any]:
    np_state = np.random.get_state(legacy=True)  # numpy's default (its stub picks the legacy=False overload)
    assert isinstance(np_state, tuple)  # the legacy global RandomState is MT19937: a tuple
    st: dict[str, Any] = {
        "python": random.getstate(),
        "numpy": {
            "key": torch.from_numpy(np.asarray(np_state[1], dtype=np.int64)),
            "pos": int(np_state[2]),
            "has_gauss": int(np_state[3]),
            "gauss": float(np_state[4]),
        },
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        st["cuda"] = torch.cuda.get_rng_state_all()
    return st


def _set_rng_state(st: Mapping[str, Any]) -> None:
    py = st["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    n = st["numpy"]
    np.random.set_state(
        ("MT19937", n["key"].numpy().astype(np.uint32), int(n["pos"]), int(n["has_gauss"]), float(n["gauss"]))
    )
    torch.set_rng_state(st["torch"])
    if "cuda" in st and torch.cuda.is_available():
        with contextlib.suppress(Exception):
            torch.cuda.set_rng_state_all(list(st["cuda"]))


def save_checkpoint(
    path: str | os.PathLike,
    *,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    scaler: Any,
    state: Mapping[str, Any],
    config: TrainConfig | Mapping[str, Any],
    info: Mapping[str, Any],
) -> Path:
    """Write a resumable training checkpoint atomically (temp file, fsync, rename).

    Holds ``model``/``optimizer``/``scheduler``/``scaler`` state dicts, ``state`` (``epoch``,
    ``step_in_epoch``, ``global_step``, running sums), ``rng`` (Python, numpy, torch, CUDA),
    the run ``config``, the ``model_config`` and the ``input`` description. Only plain containers,
    numbers, strings and tensors: loadable with ``torch.load(weights_only=True)``.
    """
    core = unwrap(model)
    obj = {
        "format": CHECKPOINT_FORMAT,
        "model": core.state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict() if scheduler is not None else None,
        "scaler": scaler.state_dict() if scaler is not None else None,
        "state": dict(state),
        "rng": _rng_state(),
        "config": config.to_dict() if isinstance(config, TrainConfig) else json.loads(json.dumps(config)),
        "model_config": core.config.to_dict(),
        "input": json.loads(json.dumps(info)),
    }
    path = Path(path)
    try:
        with atomic_path(path) as tmp:
            torch.save(obj, tmp)
    except (OSError, RuntimeError) as exc:  # torch reports a short write as a RuntimeError
        raise CheckpointWriteError(f"{path}: cannot write the checkpoint: {_write_failure(exc, path.parent)}") from exc
    return path


#: Entries every checkpoint holds (see :func:`save_checkpoint`).
_CHECKPOINT_KEYS = ("model", "optimizer", "state", "rng", "model_config")


def load_checkpoint(path: str | os.PathLike, map_location: Any = "cpu") -> dict[str, Any]:
    """Read a checkpoint with ``torch.load(weights_only=True)`` (no arbitrary code runs).

    Raises :class:`CheckpointNotFoundError` for a missing file and :class:`CheckpointError`
    (naming the path) for an empty, truncated or foreign one.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointNotFoundError(f"{path}: no such checkpoint file")
    try:
        obj = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises RuntimeError, EOFError, UnpicklingError, ... for bad files
        why = str(exc).strip().splitlines()[0] if str(exc).strip() else "no details"
        size = path.stat().st_size
        raise CheckpointError(
            f"not a readable training checkpoint ({size} bytes; {type(exc).__name__}: {why})", path
        ) from exc
    if not isinstance(obj, dict) or obj.get("format") != CHECKPOINT_FORMAT:
        found = obj.get("format") if isinstance(obj, dict) else type(obj).__name__
        raise CheckpointError(
            f"not a deepfuse training checkpoint (format {found!r}, expected {CHECKPOINT_FORMAT!r})", path
        )
    missing = [k for k in _CHECKPOINT_KEYS if k not in obj]
    if missing:
        raise CheckpointError(f"incomplete training checkpoint: no {', '.join(missing)}", path)
    return obj


def list_checkpoints(out_dir: str | os.PathLike) -> list[Path]:
    """The checkpoints ``out_dir/checkpoints/step_*.pt``, highest step first."""
    d = Path(out_dir) / "checkpoints"
    found: list[tuple[int, Path]] = []
    if d.is_dir():
        for p in d.glob("step_*.pt"):
            with contextlib.suppress(ValueError):
                found.append((int(p.stem.split("_", 1)[1]), p))
    return [p for _, p in sorted(found, reverse=True)]


def find_latest_checkpoint(out_dir: str | os.PathLike) -> Path | None:
    """The checkpoint of the highest step in ``out_dir/checkpoints`` (None if there is none)."""
    found = list_checkpoints(out_dir)
    return found[0] if found else None


# ------------------------------------------------------------------------------------------------
# Distributed setup
# ------------------------------------------------------------------------------------------------


def _dist_env() -> tuple[int, int, int]:
    """(rank, local rank, world size) from torchrun's environment (RANK, LOCAL_RANK, WORLD_SIZE;
    none set: one process). Raises :class:`ConfigError` for values that are not integers or out
    of range, and for a world of several processes without the rendezvous address torchrun sets
    (MASTER_ADDR, MASTER_PORT), which torch would only report from deep inside its setup."""
    try:
        world = int(os.environ.get("WORLD_SIZE", "1"))
        rank = int(os.environ.get("RANK", "0"))
        local = int(os.environ.get("LOCAL_RANK", str(rank)))
    except ValueError as exc:
        raise ConfigError(f"RANK/LOCAL_RANK/WORLD_SIZE: environment variables are not integers ({exc})") from exc
    if world < 1 or not 0 <= rank < world or local < 0:
        raise ConfigError(f"RANK={rank}, LOCAL_RANK={local}, WORLD_SIZE={world}: need WORLD_SIZE >= 1, "
                          "0 <= RANK < WORLD_SIZE and LOCAL_RANK >= 0")  # fmt: skip
    missing = [k for k in ("MASTER_ADDR", "MASTER_PORT") if world > 1 and not os.environ.get(k)]
    if missing:
        raise ConfigError(
            f"WORLD_SIZE={world} but {' and '.join(missing)} {'is' if len(missing) == 1 else 'are'} not set: start "
            "several processes with torchrun (torchrun --nproc_per_node N -m deepfuse.cli train CONFIG ...), "
            "which sets them, or set them to the rendezvous address and port yourself"
        )
    return rank, local, world


def _resolve_device(spec: str, local_rank: int) -> torch.device:
    if spec == "auto":
        spec = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(spec)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"train.device: {spec!r} requested but CUDA is not available (use 'cpu' or 'auto')")
        if dev.index is None:
            dev = torch.device("cuda", local_rank % max(torch.cuda.device_count(), 1))
        elif dev.index >= torch.cuda.device_count():
            raise ConfigError(f"train.device: {spec!r} but only {torch.cuda.device_count()} CUDA device(s) are visible")
        torch.cuda.set_device(dev)
    return dev


# ------------------------------------------------------------------------------------------------
# Run state, the pieces of a run
# ------------------------------------------------------------------------------------------------


def _json_safe(obj: Any) -> Any:
    """``obj`` with every non-finite float (NaN, inf) replaced by None: what the JSON outputs
    hold (JSON has no NaN; ``json.dumps`` would write a bare ``NaN`` token)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    return obj


class _JsonlLog:
    """Append-only JSON-lines metrics log (rank 0). :attr:`count` is the number of records in
    the file; a checkpoint stores it, and a resume cuts the file back to it (the records written
    after the checkpoint, the final validation of a run stopped at ``train.max_steps`` included,
    are written again by the resumed run where it gets there)."""

    def __init__(self, path: Path, enabled: bool) -> None:
        self.path = path
        self.enabled = enabled
        self.count = 0

    def _lines(self) -> list[tuple[str, dict[str, Any]]]:
        out = []
        if self.path.exists():
            for line in self.path.read_text(encoding="utf-8").splitlines():
                with contextlib.suppress(json.JSONDecodeError):
                    rec = json.loads(line) if line.strip() else None
                    if isinstance(rec, dict):
                        out.append((line, rec))
        return out

    def _keep(self, lines: list[tuple[str, dict[str, Any]]]) -> list[dict[str, Any]]:
        atomic_write_text(self.path, "".join(x + "\n" for x, _ in lines))
        self.count = len(lines)
        return [r for _, r in lines]

    def truncate_to(self, count: int) -> list[dict[str, Any]]:
        """Keep the first ``count`` records (those a checkpoint saw); returns them."""
        if not self.enabled or not self.path.exists():
            return []
        return self._keep(self._lines()[: max(int(count), 0)])

    def truncate_after(self, step: int) -> list[dict[str, Any]]:
        """Keep the records up to ``step`` (checkpoints that do not record :attr:`count`)."""
        if not self.enabled or not self.path.exists():
            return []
        return self._keep([(x, r) for x, r in self._lines() if int(r.get("step", 0)) <= step])

    def reset(self) -> None:
        if self.enabled and self.path.exists():
            self.path.unlink()
        self.count = 0

    def write(self, rec: Mapping[str, Any]) -> None:
        if not self.enabled:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "a", encoding="utf-8") as fh:
            fh.write(json.dumps(_json_safe(rec), allow_nan=False) + "\n")
        self.count += 1


def _make_optimizer(params: Iterable[torch.nn.Parameter], o: Any) -> torch.optim.Optimizer:
    """The optimiser of an :class:`~deepfuse.train_config.OptimConfig`."""
    if o.name == "rmsprop":
        return torch.optim.RMSprop(
            params, lr=o.lr, alpha=o.alpha, eps=o.eps, momentum=o.momentum, weight_decay=o.weight_decay
        )
    if o.name == "adam":
        return torch.optim.Adam(params, lr=o.lr, eps=o.eps, weight_decay=o.weight_decay)
    return torch.optim.AdamW(params, lr=o.lr, eps=o.eps, weight_decay=o.weight_decay)


def _amp_dtype(t: Any, device: torch.device) -> torch.dtype | None:
    """Autocast dtype of a :class:`~deepfuse.train_config.LoopConfig` on ``device`` (None: off)."""
    on = (device.type == "cuda") if t.amp == "auto" else bool(t.amp)
    if not on or device.type != "cuda":
        return None
    return torch.bfloat16 if t.amp_dtype == "bfloat16" else torch.float16


@dataclass
class TrainState:
    """Where a run stands; saved in every checkpoint (as a plain dict) and restored on resume.

    ``epoch`` (epochs finished), ``step_in_epoch`` (steps done in the current epoch),
    ``global_step``, the running loss sum/count of the epoch, ``best_val`` (best validation
    MPJPE stage 2, mm) with its ``best_epoch`` / ``best_step``, and ``val_initial`` (validation
    before training, if run).
    """

    epoch: int = 0
    step_in_epoch: int = 0
    global_step: int = 0
    epoch_loss_sum: float = 0.0
    epoch_loss_count: int = 0
    best_val: float | None = None
    best_epoch: int | None = None
    best_step: int | None = None
    val_initial: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        """The fields as a plain dict (a deep copy; ints, floats, None and the ``val_initial``
        dict), as stored in a checkpoint; :meth:`from_dict` inverts it exactly."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrainState:
        """The state of a :meth:`to_dict` dict: keys that are not fields are ignored (checkpoints
        of other versions), missing ones take their defaults; values are not checked."""
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


class _StopRequest:
    """Ctrl-C during the epoch loop (a context manager, active in the main thread only).

    The first SIGINT only sets :attr:`requested`: the running step finishes (forward, backward and
    optimiser step, so no half-applied update or BatchNorm statistics of an unfinished step reach
    the checkpoint) and the loop stops at that step boundary with a checkpoint. A second SIGINT
    raises ``KeyboardInterrupt`` at once; then no checkpoint is written and the last one resumes.
    """

    def __init__(self, log: Callable[[str], None]) -> None:
        self.log = log
        self.requested = False
        self._previous: Any = None
        self._installed = False

    def __enter__(self) -> _StopRequest:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
            self._installed = True
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._installed:
            signal.signal(signal.SIGINT, self._previous if self._previous is not None else signal.default_int_handler)
            self._installed = False

    def _handle(self, signum: int, frame: Any) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        self.log("Ctrl-C: stopping after this step with a checkpoint (Ctrl-C again stops at once, without one)")

    def agreed(self, device: torch.device) -> bool:
        """Whether to stop now; under DDP every rank must call it at the same step and they agree
        (any rank's request stops all, at the same step)."""
        return self.poll(device)[0]

    def poll(self, device: torch.device, diverged: bool = False) -> tuple[bool, bool]:
        """(stop requested, diverged) agreed over the ranks (either on any rank counts for all):
        one all-reduce per step under DDP, so a non-finite loss on one rank stops every rank at
        the same step."""
        if not (torch.distributed.is_available() and torch.distributed.is_initialized()):
            return self.requested, diverged
        flag = torch.tensor([1.0 if self.requested else 0.0, 1.0 if diverged else 0.0], device=device)
        torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)
        return bool(flag[0].item() > 0), bool(flag[1].item() > 0)


class _Log:
    """The run's line printer: while the progress bar is open (:attr:`bar`), each line is written
    around it (``tqdm.external_write_mode``, what ``tqdm.write`` does) instead of gluing to it."""

    def __init__(self, emit: Callable[[str], None]) -> None:
        self.emit = emit
        self.bar: Any = None

    def __call__(self, line: str) -> None:
        if self.bar is None:
            self.emit(line)
            return
        from tqdm import tqdm

        with tqdm.external_write_mode(file=sys.stderr):
            self.emit(line)


@dataclass
class _Run:
    """Everything one training run holds: built by :func:`_setup`, advanced by :func:`_fit`."""

    cfg: TrainConfig
    out: Path
    log: Callable[[str], None]
    rank: int
    world: int
    device: torch.device
    train_ds: Any
    val_ds: Any
    data: RunData
    model: DeepFuse  # the bare model: checkpoints and exports
    optimizer: torch.optim.Optimizer
    scheduler: Any
    scaler: Any
    amp_dtype: torch.dtype | None
    info: InputSpec  # how samples become model input (saved with weights)
    sampler: ResumableSampler
    steps_per_epoch: int
    metrics: _JsonlLog
    stop: _StopRequest
    train_model: torch.nn.Module | None = None  # the model or its DDP wrapper (set after resuming)
    val_loader: DataLoader | None = None
    state: TrainState = field(default_factory=TrainState)
    history: list[dict[str, Any]] = field(default_factory=list)
    bar: Any = None
    train_samples: int = 0
    train_seconds: float = 0.0
    last_val: dict[str, Any] | None = None
    val_frames: str | None = None  # validation_frames.npz, once the first validation pass wrote it
    t_start: float = field(default_factory=time.perf_counter)

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world > 1

    @property
    def max_steps(self) -> int | None:
        return self.cfg.train.max_steps

    @property
    def total_steps(self) -> int:
        n = self.steps_per_epoch * self.cfg.train.epochs
        return n if self.max_steps is None else min(self.max_steps, n)


# ------------------------------------------------------------------------------------------------
# Setup
# ------------------------------------------------------------------------------------------------


def _setup_runtime(cfg: TrainConfig) -> tuple[int, int, torch.device]:
    """(rank, world size, device): distributed environment, CPU threads, device, global seeds."""
    rank, local_rank, world = _dist_env()
    if cfg.train.threads:
        torch.set_num_threads(cfg.train.threads)
    device = _resolve_device(cfg.train.device, local_rank)
    if world > 1 and not torch.distributed.is_initialized():
        # imported before the group exists: torch.distributed.nn.functional (which the DDP wrapper
        # imports) takes group.WORLD as a default argument, evaluated on import, and would keep
        # the group alive to the interpreter's exit (see _leave_process_group)
        from torch.distributed import nn as _  # noqa: F401

        torch.distributed.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    random.seed(cfg.seed)
    np.random.seed(cfg.seed % 2**32)
    torch.manual_seed(cfg.seed)
    return rank, world, device


def _setup_model(cfg: TrainConfig, device: torch.device, distributed: bool) -> tuple[DeepFuse, Any, Any, Any]:
    """(model, optimizer, scheduler, scaler) freshly initialised from torch's seeded global RNG."""
    if distributed and cfg.train.sync_bn and device.type != "cuda":
        raise ConfigError(
            f"train.sync_bn: SyncBatchNorm works on CUDA devices only, and this run is on {device.type} "
            "(set train.sync_bn=false: each process then keeps its own BatchNorm statistics)"
        )
    model = DeepFuse(cfg.network()).to(device)
    if cfg.train.channels_last:
        model = model.to(memory_format=torch.channels_last_3d)
    if distributed and cfg.train.sync_bn:
        model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
    optimizer = _make_optimizer(model.parameters(), cfg.optim)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=cfg.optim.lr_step_epochs, gamma=cfg.optim.lr_decay)
    scaler = torch.amp.GradScaler("cuda") if _amp_dtype(cfg.train, device) == torch.float16 else None
    return model, optimizer, scheduler, scaler


def _check_data(cfg: TrainConfig, mc: DeepFuseConfig, train_ds: Any, val_ds: Any, from_config: bool) -> InputSpec:
    """The :func:`input_spec` of the training data, after checking that both datasets are
    non-empty and give MCVs this model takes (camera count, grid); :class:`ConfigError` naming
    the config keys if not."""
    labels = ("the training data", "the validation data")
    if from_config:
        labels = (f"the training data ({cfg.data.train})", f"the validation data ({cfg.data.val or cfg.data.train})")
    for label, ds in zip(labels, (train_ds, val_ds)):
        if ds is not None and len(ds) == 0:
            raise ConfigError(f"{label}: the dataset holds no sample")
    try:
        spec = input_spec(cfg, mc, train_ds)
    except GridError as exc:
        base = base_dataset(train_ds)
        grid = (f"data.mcv_resolution={cfg.data.mcv_resolution}, data.mcv_voxel_size={cfg.data.mcv_voxel_size:g}"
                if from_config else f"the given training dataset's {getattr(base, 'resolution', '?')}^3 x "
                f"{getattr(base, 'voxel_size', '?')} mm")  # fmt: skip
        raise ConfigError(
            f"the training data's grid ({grid}) does not pool to the model's input (model.input_resolution="
            f"{mc.input_resolution}, model.voxel_size={mc.voxel_size:g}): {exc}; the cube side (resolution x "
            "voxel size) must be the same and the ratio of the resolutions a power of two"
        ) from exc
    except DeepfuseError:
        raise
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"the training data do not fit the model: {exc}") from exc
    for label, ds in zip(labels, (train_ds, val_ds)):
        if ds is None:
            continue
        shape = tuple(ds[0]["mcv"].shape)
        if spec.volume == "pvh" and mc.num_cameras != 1:
            raise ConfigError(f"data.volume=pvh feeds the model one channel; set model.num_cameras=1 "
                              f"(got {mc.num_cameras})")  # fmt: skip
        if spec.volume == "mcv" and shape[0] != mc.num_cameras:
            raise ConfigError(
                f"{label}: the samples have {shape[0]} camera channels but the model takes {mc.num_cameras} (model.num_cameras)"
            )
        vs = getattr(base_dataset(ds), "voxel_size", None)
        if shape[-1] != spec.resolution or (vs is not None and abs(float(vs) - spec.voxel_size) > 1e-6):
            raise ConfigError(
                f"{label}: the MCVs are {shape[-1]}^3 voxels of {vs} mm, the model was set up for "
                f"{spec.resolution}^3 of {spec.voxel_size} mm"
            )
    return spec


def _dataset_centre(ds: Any) -> str | None:
    """The grid centring a dataset's samples were made with, as far as it records it."""
    if ds is None:
        return None
    base = base_dataset(ds)
    centre = getattr(base, "center_mode", None)
    return str(centre) if isinstance(centre, str) else None


def _given_data(train_ds: Any, val_ds: Any) -> RunData:
    """The :class:`RunData` of datasets handed to :func:`train` (their split is the caller's)."""
    table = getattr(base_dataset(train_ds), "bone_table", None)
    default = table is None or np.allclose(np.asarray(table), skeleton.IMU_BONE_DIRECTION)
    return RunData(train_ds, val_ds, val_split=None if val_ds is None else "given", val_centre=_dataset_centre(val_ds),
                   bones={"source": "default" if default else "given"})  # fmt: skip


def _setup(cfg: TrainConfig, datasets: tuple[Any, Any] | None, log: Callable[[str], None]) -> _Run:
    """Device, distributed environment, seeds, datasets (checked against the model), model,
    optimiser, scheduler, sampler and validation loader of a run (nothing restored yet)."""
    rank, world, device = _setup_runtime(cfg)
    data = _given_data(*datasets) if datasets is not None else build_run_data(cfg)
    train_ds, val_ds = data.train, data.val
    model, optimizer, scheduler, scaler = _setup_model(cfg, device, world > 1)
    info = _check_data(cfg, model.config, train_ds, val_ds, from_config=datasets is None)
    sampler = ResumableSampler(len(train_ds), shuffle=True, seed=cfg.seed, num_replicas=world, rank=rank)
    out = Path(str(cfg.out_dir))
    run = _Run(
        cfg=cfg, out=out, log=log, rank=rank, world=world, device=device, train_ds=train_ds, val_ds=val_ds,
        data=data, model=model, optimizer=optimizer, scheduler=scheduler, scaler=scaler, amp_dtype=_amp_dtype(cfg.train, device),
        info=info, sampler=sampler, steps_per_epoch=math.ceil(len(sampler) / cfg.train.batch_size),
        metrics=_JsonlLog(out / "metrics.jsonl", rank == 0), stop=_StopRequest(log),
    )  # fmt: skip
    if val_ds is not None:
        # unpadded: every validation sample counted once over the replicas (a padded share would
        # count the wrapped-around samples twice in the all-reduced sums and the calibration)
        val_sampler = (ResumableSampler(len(val_ds), shuffle=False, num_replicas=world, rank=rank, pad=False)
                       if world > 1 else None)  # fmt: skip
        run.val_loader = make_loader(val_ds, batch_size=cfg.train.batch_size, sampler=val_sampler,
                                     num_workers=cfg.data.num_workers, seed=cfg.seed, pin_memory=device.type == "cuda")  # fmt: skip
    return run


# ------------------------------------------------------------------------------------------------
# Resume
# ------------------------------------------------------------------------------------------------


#: Config keys that may differ between a checkpoint and the run that resumes from it: they extend
#: the run (``train.epochs``, ``train.max_steps``) or change only how it is watched, logged and
#: checkpointed, where it runs and how fast (docs/model.md). Any other difference is refused when
#: resuming (:func:`_check_resume_config`): the restored optimiser, schedule, sampler position and
#: RNG states belong to the checkpoint's config, so a changed one would be partly ignored.
RESUME_MAY_CHANGE: tuple[str, ...] = (
    "name", "out_dir", "train.epochs", "train.max_steps", "train.progress", "train.log_every",
    "train.checkpoint_every", "train.keep_checkpoints", "train.validate_at_start", "train.calibrate_confidence",
    "train.device", "train.threads", "data.num_workers",
)  # fmt: skip


#: Config keys holding paths: a resume compares them, and :func:`config_key` hashes them, resolved.
_PATH_KEYS: tuple[str, ...] = ("data.train", "data.val", "train.init_weights")


def _flat_config(d: Mapping[str, Any], network: Mapping[str, Any] | None) -> dict[str, Any]:
    """``{"train.epochs": 3, ...}`` of a config dict; the model section as the resolved network
    (``model.<DeepFuseConfig field>``), so a preset and the same fields written out compare equal."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if k == "model":
            continue
        if isinstance(v, Mapping):
            out.update({f"{k}.{n}": x for n, x in v.items()})
        else:
            out[k] = v
    if isinstance(network, Mapping):
        out.update({f"model.{n}": x for n, x in network.items()})
    return out


def config_key(config: str | os.PathLike | Mapping[str, Any] | TrainConfig, overrides: Any = None) -> str:
    """A short hash of what a resume compares (:func:`_check_resume_config`): the resolved
    config minus :data:`RESUME_MAY_CHANGE`, data paths resolved. Two configs with the same key
    can resume each other's checkpoints; the demo and the reproduction key their run folders
    with it, so a folder is continued only by a run that may resume it."""
    import hashlib

    cfg = config if isinstance(config, TrainConfig) else load_config(config, overrides)
    flat = _flat_config(cfg.to_dict(), cfg.network().to_dict())
    if flat.get("train.init_weights") is None:  # keys of configs written before the option stay
        flat.pop("train.init_weights", None)
    for k in _PATH_KEYS:
        if isinstance(flat.get(k), str):
            with contextlib.suppress(OSError, RuntimeError):
                flat[k] = str(Path(flat[k]).resolve())
    kept = {k: v for k, v in sorted(flat.items()) if k not in RESUME_MAY_CHANGE}
    return hashlib.sha256(json.dumps(kept, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _same_setting(key: str, a: Any, b: Any) -> bool:
    if isinstance(a, bool) != isinstance(b, bool):
        return False
    if a == b:
        return True
    if key in _PATH_KEYS and isinstance(a, str) and isinstance(b, str):
        with contextlib.suppress(OSError, RuntimeError):
            return Path(a).resolve() == Path(b).resolve()
    return False


def _check_resume_config(run: _Run, path: Path, ck: Mapping[str, Any]) -> None:
    """Refuse (:class:`ConfigError`) to resume from a checkpoint written with another config than
    ``run.cfg`` in any key but :data:`RESUME_MAY_CHANGE`; the message lists each differing key
    with both values. Keys the checkpoint does not record are not compared."""
    saved = ck.get("config")
    if not isinstance(saved, Mapping):
        return
    then = _flat_config(saved, ck.get("model_config"))
    now = _flat_config(run.cfg.to_dict(), run.cfg.network().to_dict())
    diffs = [f"{k}: {json.dumps(then[k], default=str)} in the checkpoint, {json.dumps(now[k], default=str)} now"
             for k in now if k in then and k not in RESUME_MAY_CHANGE and not _same_setting(k, then[k], now[k])]  # fmt: skip
    if diffs:
        raise ConfigError(
            f"resume: {path} was written by a run with another config ({'; '.join(diffs)}). A resumed run "
            "continues the run of its checkpoint, so only these keys may change: "
            f"{', '.join(RESUME_MAY_CHANGE)}. Resume with the checkpoint's values, or start a new run: another "
            "--out (a new run folder), or --fresh (start afresh in this folder, removing its checkpoints)"
        )


def _first_readable(run: _Run, candidates: list[Path]) -> tuple[Path, dict[str, Any]]:
    """The newest checkpoint that loads; damaged ones are skipped with a warning."""
    damaged = []
    for p in candidates:
        try:
            return p, load_checkpoint(p, map_location=run.device)
        except CheckpointError as exc:
            damaged.append(str(exc))
            run.log(f"warning: skipping a damaged checkpoint: {exc}")
    raise CheckpointError(
        f"no readable checkpoint ({'; '.join(damaged)}); start afresh with --fresh (resume=False)",
        run.out / "checkpoints",
    )


def _restore(run: _Run, path: Path, ck: Mapping[str, Any]) -> None:
    """Model, optimiser, scheduler, scaler, run state and RNG states from a loaded checkpoint."""
    try:
        run.model.load_state_dict(ck["model"])
        run.optimizer.load_state_dict(ck["optimizer"])
    except (RuntimeError, ValueError, KeyError) as exc:
        why = str(exc).strip().splitlines()[0]
        raise CheckpointError(
            f"written for another model or optimiser than this config's ({why}); use --fresh or another --out", path
        ) from exc
    if ck.get("scheduler") is not None:
        run.scheduler.load_state_dict(ck["scheduler"])
    if run.scaler is not None and ck.get("scaler") is not None:
        run.scaler.load_state_dict(ck["scaler"])
    run.state = TrainState.from_dict(ck["state"])
    _set_rng_state(ck["rng"])
    saved = ck["state"]
    count = saved.get("metrics_records")
    if isinstance(count, int) and not isinstance(count, bool):
        run.metrics.truncate_to(count)  # drops what was written after the checkpoint
        kept = None
    else:  # a checkpoint of an older version: the records up to its step
        kept = run.metrics.truncate_after(run.state.global_step)
    history = saved.get("history")
    if isinstance(history, list):
        run.history = [dict(r) for r in history if isinstance(r, Mapping)]
    elif kept is not None:
        run.history = [r for r in kept if "train_loss_epoch" in r or "val_mpjpe_stage2" in r]
    _restore_best(run)


#: Where the final validation of a run stopped at ``train.max_steps`` keeps the best weights it
#: replaced, so that a resume (which does not replay that validation) can put them back. Not
#: weights to use (``best.safetensors`` is the stopped run's best): the log line of the stop and
#: the summary's ``best_before_stop`` name it, and it goes when a resume puts it back, when the run
#: finishes all its epochs, or with ``--fresh`` (resume=False).
_BEST_BEFORE_STOP = Path("checkpoints") / "best_before_stop.safetensors"
#: The run's best weights so far (lowest stage-2 validation MPJPE, see `_keep_best`), in its folder.
_BEST = Path("best.safetensors")


def _restore_best(run: _Run) -> None:
    """After a restore: make ``best.safetensors`` the best weights the restored state knows of.
    The final validation of a run stopped at ``train.max_steps`` runs after its last checkpoint;
    where it chose new best weights, the ones it replaced come back (or, if there were none, the
    file goes), as an uninterrupted run never validated at that step."""
    from .weights import read_weights_info

    best, prev, st = run.out / _BEST, run.out / _BEST_BEFORE_STOP, run.state
    if not run.is_main or not best.is_file():
        return

    def step_of(p: Path) -> Any:
        try:
            return read_weights_info(p).extra.get("global_step")
        except (DeepfuseError, OSError):
            return "unreadable"

    if step_of(best) == st.best_step:
        return
    if prev.is_file() and step_of(prev) == st.best_step:
        os.replace(prev, best)
        run.log(f"best.safetensors: back to the best weights of step {st.best_step} (the checkpoint's)")
    elif st.best_step is None:
        best.unlink()


def _find_checkpoint(run: _Run, resume: bool | str | os.PathLike) -> tuple[Path, dict[str, Any]] | None:
    """The checkpoint (path, loaded) that ``resume`` (``"auto"``, True or a path) asks for, as
    this process sees the run folder; None for ``"auto"``/True when there is none."""
    if resume in ("auto", True):
        candidates = list_checkpoints(run.out)
        return _first_readable(run, candidates) if candidates else None
    assert not isinstance(resume, bool)  # False: no resume, never asked for here (_resume)
    return Path(resume), load_checkpoint(resume, map_location=run.device)


#: What one process found to resume from (:func:`_agreed_checkpoint`): ``("resume", path,
#: global step, sha256 of the file)``, ``("none", checkpoints folder, None, None)`` or
#: ``("error", message, None, None)``.
_Found = tuple[str, str, int | None, str | None]


def _file_sha256(path: Path) -> str:
    """Hex SHA-256 of a file's bytes (read in 1 MiB pieces)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while piece := f.read(1 << 20):
            h.update(piece)
    return h.hexdigest()


def _checkpoint_disagreement(views: list[_Found]) -> str | None:
    """None when every process (``views[rank]``) found the same: the same checkpoint (file name,
    global step and contents; the folder may be spelled otherwise), none, or an error (each then
    raises its own). Otherwise the message of :class:`RunFolderNotSharedError`, saying what each
    process found (processes that found the same are named together; where files of the same name
    and step differ, the start of each one's SHA-256 is given)."""

    def key(v: _Found) -> tuple[Any, ...]:
        return (v[0], Path(v[1]).name, v[2], v[3]) if v[0] == "resume" else (v[0],)

    groups: dict[tuple[Any, ...], list[int]] = {}
    for rank, v in enumerate(views):
        groups.setdefault(key(v), []).append(rank)
    if len(groups) <= 1:
        return None
    # (name, step) pairs found with different contents
    seen: dict[tuple[Any, ...], int] = {}
    for k in groups:
        if k[0] == "resume":
            seen[k[1:3]] = seen.get(k[1:3], 0) + 1
    parts = []
    for k, ranks in groups.items():
        kind, what, step, digest = views[ranks[0]]
        who = f"rank {ranks[0]}" if len(ranks) == 1 else f"ranks {', '.join(map(str, ranks))}"
        if kind == "resume":
            contents = f", contents sha256 {digest[:12]}..." if seen[k[1:3]] > 1 and digest else ""
            parts.append(f"{who} found {what} (global step {step}{contents})")
        elif kind == "none":
            parts.append(f"{who} found no checkpoint in {what}")
        else:
            parts.append(f"{who} could not read a checkpoint ({what})")
    return (
        f"resume: the processes of this run do not see the same checkpoints: {'; '.join(parts)}. Every process "
        "resumes from the run folder as it sees it, but only rank 0 writes checkpoints there: the run folder "
        "(--out) must be on a file system every process sees (across nodes, a shared one). Nothing was resumed"
    )


def _agreed_checkpoint(run: _Run, resume: bool | str | os.PathLike) -> tuple[Path, dict[str, Any]] | None:
    """:func:`_find_checkpoint` under DDP, where every process reads the run folder it sees: what
    each found (the file, its step and the SHA-256 of its bytes) is gathered, and unless all
    found the same (:func:`_checkpoint_disagreement`) every process raises :class:`RunFolderNotSharedError` (instead of one resuming while
    another starts afresh or from another step: DDP syncs the gradients, not the step count,
    the schedule or the data order). A process whose checkpoint could not be read re-raises
    its own error when every process failed."""
    failure: DeepfuseError | OSError | None = None
    digest: str | None = None
    try:
        found = _find_checkpoint(run, resume)
    except (DeepfuseError, OSError) as exc:
        found, failure = None, exc
    if failure is None and found is not None:
        # The contents too: a copy of another run's (or an older) checkpoint under the same name
        # would resume the processes from different weights and optimiser states.
        try:
            digest = _file_sha256(found[0])
        except OSError as exc:
            found, failure = None, exc
    if failure is not None:
        mine: _Found = ("error", one_line(failure), None, None)
    elif found is None:
        mine = ("none", str(run.out / "checkpoints"), None, None)
    else:
        state = found[1].get("state")
        step = state.get("global_step") if isinstance(state, Mapping) else None
        mine = ("resume", str(found[0]), step, digest)
    views: list[Any] = [None] * run.world
    torch.distributed.all_gather_object(views, mine)
    why = _checkpoint_disagreement(views)
    if why is not None:
        raise RunFolderNotSharedError(why) from failure
    if failure is not None:
        raise failure
    return found


def _resume(run: _Run, resume: bool | str | os.PathLike | None) -> None:
    """Restore a run from a checkpoint: ``"auto"`` (the newest readable one, if any), True (the
    same, but there must be one), a path (that one), False/None (start afresh: the metrics log,
    older checkpoints and an earlier run's ``best.safetensors`` are removed so that a later
    auto-resume or a reader of the folder cannot pick them up). Under
    DDP the processes must find the same checkpoint (or all none): :func:`_agreed_checkpoint`."""
    found = None
    if resume not in (False, None):
        found = _agreed_checkpoint(run, resume) if run.distributed else _find_checkpoint(run, resume)
        if found is None and resume is True:
            raise CheckpointNotFoundError(f"resume: no checkpoint in {run.out / 'checkpoints'}")
    if found is None:  # a run starting afresh
        if run.cfg.train.init_weights:  # first: with resume=False it may be a checkpoint removed below
            _init_weights(run, run.cfg.train.init_weights)
        if resume in (False, None):
            if run.distributed:
                torch.distributed.barrier()  # every rank has read the init before rank 0 removes files
            if run.is_main:
                # an earlier run's best weights too: a stop of this run would keep them as its own
                # best_before_stop, and a run that never selects best weights would leave them
                for old in [*list_checkpoints(run.out), run.out / _BEST_BEFORE_STOP, run.out / _BEST]:
                    with contextlib.suppress(OSError):
                        old.unlink()
        run.metrics.reset()
        return
    _check_resume_config(run, *found)
    _restore(run, *found)
    st = run.state
    # epochs counted from 1, as the progress bar and the epoch lines count them
    n = run.cfg.train.epochs
    where = (f"epoch {st.epoch + 1}/{n}, step {st.step_in_epoch} of {run.steps_per_epoch}" if st.epoch < n
             else f"all {n} epochs done")  # fmt: skip
    run.log(f"resumed from {found[0]} ({where}, global step {st.global_step})")


#: ``model.<field>`` settings that shape no parameter: fine-tuning (``train.init_weights``) may
#: change them; any other difference to the weights' model config is refused.
_INIT_MAY_CHANGE: frozenset[str] = frozenset(
    {"heatmap_sigma", "loss_scale", "random_shut_p", "theta", "head", "bone_temperature", "bone_radius",
     "bone_max_length", "soft_bones", "imu_bone_start"}
)  # fmt: skip


#: how the weights readers' errors name the fine-tuning weights: by their config key
_INIT_WEIGHTS = {"weights": "train.init_weights"}


def _init_weights(run: _Run, path: str) -> None:
    """Fine-tuning: the model's parameters and buffers from the weights file or checkpoint at
    ``path`` (a run starting afresh; a resume restores its checkpoint instead). The optimiser,
    schedule and step count start afresh. :class:`ConfigError` naming each differing
    ``model.<field>`` when the weights' model is built otherwise than this config's; a
    different grid, centring or threshold of the data the weights were trained on is logged."""
    from .weights import load_weights

    try:
        with argument_names(_INIT_WEIGHTS):  # "train.init_weights: P: no such weights file"
            loaded, info = load_weights(path)
    except FileNotFoundError as exc:
        raise CheckpointNotFoundError(str(exc)) from exc
    now = run.cfg.network().to_dict()
    diffs = [f"model.{k}: {json.dumps(info.config.get(k), default=str)} in the weights, {json.dumps(v, default=str)} now"
             for k, v in now.items() if k not in _INIT_MAY_CHANGE and k in info.config and info.config[k] != v]  # fmt: skip
    if diffs:
        raise ConfigError(
            f"train.init_weights: {path} holds a model built otherwise than this config's ({'; '.join(diffs)}); "
            "fine-tuning keeps the architecture: set these model keys to the weights' values"
        )
    try:
        run.model.load_state_dict(loaded.state_dict())
    except RuntimeError as exc:
        why = str(exc).strip().splitlines()[0]
        raise ConfigError(f"train.init_weights: {path} does not fit this config's model ({why})") from exc
    then, spec = info.spec, run.info
    notes = [f"{name} {a} (now {b})" for name, a, b in (
        ("grid", f"{then.resolution}^3 x {then.voxel_size:g} mm", f"{spec.resolution}^3 x {spec.voxel_size:g} mm"),
        ("centring", then.center, spec.center), ("matte threshold", f"{then.threshold:g}", f"{spec.threshold:g}"),
        ("volume", then.volume, spec.volume), ("joint set", then.joint_set, spec.joint_set),
    ) if a != b]  # fmt: skip
    step = info.extra.get("global_step")
    run.log(f"initialised the model from {path}{f' (its global step {step})' if step is not None else ''}; "
            "fresh optimiser and schedule")  # fmt: skip
    if notes:
        run.log(f"note: those weights were trained with {'; '.join(notes)}")


def _start(run: _Run, progress: bool | None) -> None:
    """After setup and resume: config.json, the DDP wrapper, the banner and the progress bar."""
    cfg = run.cfg
    if run.is_main:
        atomic_write_text(run.out / "config.json", str(cfg) + "\n")
    run.train_model = run.model
    if run.distributed:
        ids = [run.device.index] if run.device.type == "cuda" else None
        run.train_model = torch.nn.parallel.DistributedDataParallel(run.model, device_ids=ids)
    amp = f", AMP {str(run.amp_dtype).split('.')[-1]}" if run.amp_dtype else ""
    val = ""
    if run.val_ds is not None:
        sel = _selection(run)
        role = "selects best.safetensors" if run.data.selects_best else "monitoring only, no best.safetensors"
        val = f", {len(run.val_ds)} validation (split {sel['split']!r}, {sel['center_mode']} centring; {role})"
    for w in run.data.warnings if run.is_main else ():  # found in the same data by every process: said once
        run.log(f"warning: {w}")
    for line in run.data.bones.get("lines", []):
        run.log(f"bone directions estimated from {run.data.bones['num_frames']} training frames: {line}")
    run.log(
        f"train {cfg.name}: {run.model.num_parameters() / 1e6:.2f} M parameters, {len(run.train_ds)} training samples"
        f"{val}, batch {cfg.train.batch_size} x {run.world} replica(s), {run.steps_per_epoch} steps/epoch, "
        f"device {run.device}{amp}; out {run.out}"
    )
    if (cfg.train.progress if progress is None else progress) and run.is_main:
        from tqdm import tqdm

        run.bar = tqdm(total=run.total_steps, initial=min(run.state.global_step, run.total_steps), desc=f"train {cfg.name}",
                       unit="step", file=sys.stderr, dynamic_ncols=True, leave=True)  # fmt: skip
        if isinstance(run.log, _Log):
            run.log.bar = run.bar


# ------------------------------------------------------------------------------------------------
# The epoch loop
# ------------------------------------------------------------------------------------------------


def _diverged(run: _Run, step: int, epoch: int, what: str) -> NonFiniteError:
    """The error that stops a diverged run (nothing of the step is written; the last checkpoint,
    of a finite step, stays)."""
    last = find_latest_checkpoint(run.out) if run.is_main else None
    keep = f"; the last checkpoint, {last}, holds the last finite state" if last else ""
    return NonFiniteError(
        f"training diverged at global step {step} (epoch {epoch + 1}): {what}; no checkpoint or weights were written for it"
        f"{keep}. Lower optim.lr (now {run.cfg.optim.lr:g}) or set optim.grad_clip, and start again with --fresh"
    )


def _check_finite_weights(run: _Run) -> None:
    """Raise :func:`_diverged` when a weight or BatchNorm statistic is NaN or infinite (a step
    whose loss was still finite can make them so): no checkpoint, validation or weights file is
    made of a diverged model."""
    named = [(n, t) for n, t in run.model.state_dict().items() if t.is_floating_point()]
    # one reduction on the device and one transfer (a sync per tensor would be ~100 on CUDA)
    flags = torch.stack([torch.isfinite(t).all() for _, t in named]).tolist() if named else []
    bad = [n for (n, _), ok in zip(named, flags) if not ok]
    if bad:
        st = run.state
        raise _diverged(run, st.global_step, max(st.epoch - (st.step_in_epoch == 0), 0),
                        f"{len(bad)} weight tensor(s) hold NaN or infinity ({', '.join(bad[:3])})")  # fmt: skip


def _checkpoint(run: _Run) -> Path | None:
    """Save the run at the current step boundary (rank 0), keeping ``train.keep_checkpoints``.
    The saved state also holds the validation ``history`` and the number of metrics records so
    far (``metrics_records``), which a resume restores."""
    _check_finite_weights(run)
    if not run.is_main:
        return None
    d = run.out / "checkpoints"
    state = {**run.state.to_dict(), "history": _json_safe(run.history), "metrics_records": run.metrics.count}
    p = save_checkpoint(d / f"step_{run.state.global_step:08d}.pt", model=run.model, optimizer=run.optimizer,
                        scheduler=run.scheduler, scaler=run.scaler, state=state, config=run.cfg,
                        info=run.info.to_dict())  # fmt: skip
    for old in list_checkpoints(run.out)[run.cfg.train.keep_checkpoints :]:
        with contextlib.suppress(OSError):
            old.unlink()
    return p


class _SeenFrames:
    """Iterates a loader and keeps, per sample, the subject, sequence, frame and grid centre the
    validation pass was given (written to ``validation_frames.npz``)."""

    def __init__(self, loader: Iterable[Mapping[str, Any]]) -> None:
        self.loader = loader
        self.subject: list[str] = []
        self.sequence: list[str] = []
        self.frame: list[np.ndarray] = []
        self.center: list[np.ndarray] = []

    def __iter__(self) -> Any:
        for batch in self.loader:
            self.subject += [subject_label(int(x)) for x in batch["subject"]]  # "S<n>", ids in items
            self.sequence += [str(x) for x in batch["sequence"]]
            self.frame.append(np.asarray(batch["frame"], dtype=np.int64).reshape(-1))
            self.center.append(np.asarray(batch["center"], dtype=np.float64).reshape(-1, 3))
            yield batch

    def save(self, path: Path, split: Any, centre: str | None) -> Path:
        # Any values: see evaluation's predictions.npz (``allow_pickle`` must not be passed)
        arrays: dict[str, Any] = {
            "subject": np.asarray(self.subject, dtype=str), "sequence": np.asarray(self.sequence, dtype=str),
            "frame": np.concatenate(self.frame) if self.frame else np.zeros(0, np.int64),
            "center": np.concatenate(self.center) if self.center else np.zeros((0, 3)),
            "split": np.asarray(json.dumps(split if not isinstance(split, tuple) else [list(p) for p in split])),
            "center_mode": np.asarray(str(centre)),
        }  # fmt: skip
        with atomic_path(path) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
        return path


def _validate(run: _Run) -> dict[str, float]:
    """The validation pass (:func:`validate`) on the run's validation loader; kept as ``last_val``.
    The first pass of a single-process run also writes ``validation_frames.npz`` (the frames and
    grid centres it was given)."""
    assert run.val_loader is not None and run.train_model is not None
    seen = _SeenFrames(run.val_loader)
    v = validate(run.train_model, seen, device=run.device, spec=run.info, amp_dtype=run.amp_dtype,
                 channels_last=run.cfg.train.channels_last, distributed=run.distributed)  # fmt: skip
    if run.val_frames is None and run.is_main and not run.distributed:
        p = seen.save(run.out / "validation_frames.npz", run.data.val_split, run.data.val_centre)
        run.val_frames = str(p)
    run.last_val = v
    return v


def _val_record(step: int, epoch: int, v: Mapping[str, Any]) -> dict[str, Any]:
    return {"step": step, "epoch": epoch, **{f"val_{k}": x for k, x in v.items() if k != "num_samples"}}


def _val_line(v: Mapping[str, Any]) -> str:
    return (f"val MPJPE stage 1 {v['mpjpe_stage1']:.1f} mm, stage 2 {v['mpjpe_stage2']:.1f} mm "
            f"(grid-centre baseline {v['baseline_grid_centre']:.1f} mm)")  # fmt: skip


def _validate_at_start(run: _Run) -> None:
    v = _validate(run)
    run.state.val_initial = v
    rec = _val_record(0, 0, v)
    run.metrics.write(rec)
    run.history.append(rec)
    run.log(f"before training: {_val_line(v)}")


class _StepHook:
    """``on_step`` of :func:`train_one_epoch` for one epoch of a run: advances the run state,
    updates the bar, writes metrics and periodic checkpoints, and says when to stop (``max_steps``
    reached, or Ctrl-C: :attr:`interrupted`)."""

    def __init__(self, run: _Run, epoch: int) -> None:
        self.run, self.epoch = run, epoch
        self.interrupted = False

    def __call__(self, s: Mapping[str, Any]) -> bool:
        run, st, t = self.run, self.run.state, self.run.cfg.train
        st.step_in_epoch += 1
        st.global_step += 1
        st.epoch_loss_sum += s["loss"]
        st.epoch_loss_count += 1
        run.train_samples += s["batch_size"] * run.world
        run.train_seconds += s["seconds"]
        g = st.global_step
        # one all-reduce under DDP: a Ctrl-C or a non-finite loss on any rank counts for all
        stop, diverged = run.stop.poll(run.device, not math.isfinite(s["loss"]))
        if diverged:
            what = (
                f"the loss is {s['loss']}" if not math.isfinite(s["loss"]) else "another process's loss is not finite"
            )
            raise _diverged(run, g, self.epoch, what)
        if run.bar is not None:  # the postfix first: update() draws the bar with it
            run.bar.set_postfix(loss=f"{s['loss']:.4g}", mpjpe=f"{s['mpjpe2']:.0f}mm", ep=f"{self.epoch + 1}/{t.epochs}",
                                refresh=False)  # fmt: skip
            run.bar.update(1)
        if g % t.log_every == 0:
            run.metrics.write({
                "step": g, "epoch": self.epoch, "loss": s["loss"], "train_mpjpe_stage1": s["mpjpe1"],
                "train_mpjpe_stage2": s["mpjpe2"], "lr": run.optimizer.param_groups[0]["lr"],
                "samples_per_s": s["batch_size"] * run.world / max(s["seconds"], 1e-9),
            })  # fmt: skip
        if t.checkpoint_every and g % t.checkpoint_every == 0:
            _checkpoint(run)
        if stop:
            self.interrupted = True
            return True
        return run.max_steps is not None and g >= run.max_steps


def _run_epoch(run: _Run) -> str:
    """Train the current epoch from ``state.step_in_epoch`` on. Returns ``"epoch_done"``,
    ``"max_steps"`` or ``"interrupted"`` (the last two at a step boundary inside the epoch)."""
    epoch, cfg = run.state.epoch, run.cfg
    base = base_dataset(run.train_ds)
    if hasattr(base, "set_epoch"):
        base.set_epoch(epoch)
    run.sampler.set_epoch(epoch)
    run.sampler.set_start(run.state.step_in_epoch * cfg.train.batch_size)
    loader = make_loader(run.train_ds, batch_size=cfg.train.batch_size, sampler=run.sampler,
                         num_workers=cfg.data.num_workers, seed=cfg.seed, epoch=epoch,
                         pin_memory=run.device.type == "cuda")  # fmt: skip
    hook = _StepHook(run, epoch)
    assert run.train_model is not None  # set once the run is resumed, before the first epoch
    try:
        res = train_one_epoch(run.train_model, loader, run.optimizer, device=run.device, spec=run.info,
                              amp_dtype=run.amp_dtype, scaler=run.scaler,
                              grad_clip=cfg.optim.grad_clip, channels_last=cfg.train.channels_last, on_step=hook)  # fmt: skip
    except Exception as exc:
        if not run.stop.requested:
            raise
        # a warning: printed by every process (the one whose loader stopped may not be the main one)
        run.log(f"warning: the data loader stopped after Ctrl-C ({type(exc).__name__}: {exc})")
        return "interrupted"  # the state is still that of the last finished step
    if hook.interrupted:
        return "interrupted"
    if res["stopped"] and run.state.step_in_epoch < run.steps_per_epoch:
        return "max_steps"
    return "epoch_done"


def _selection(run: _Run) -> dict[str, Any]:
    """Where ``best.safetensors`` is chosen: the validation split and its grid centring."""
    split = run.data.val_split
    return {
        "split": [list(p) for p in split] if isinstance(split, tuple) else split,
        "center_mode": run.data.val_centre,
    }


def _save_weights(run: _Run, path: Path, **kw: Any) -> Path:
    """:func:`~deepfuse.weights.save_weights` of the run's model, a failed write as
    :class:`OutputWriteError` naming the file and the cause."""
    try:
        return save_weights(run.model, path, run.info, **kw)
    except DeepfuseError:
        raise
    except Exception as exc:  # OSError, or safetensors' own error for a short write
        raise OutputWriteError(f"{path}: cannot write the weights: {_write_failure(exc, path.parent)}") from exc


def _epoch_number(st: TrainState) -> int:
    """The 1-based epoch the state's last step belongs to, as the progress bar (``ep=E/N``) and
    the log lines (``epoch E/N``) count: ``epoch + 1`` inside an epoch (a stop at
    ``train.max_steps``), the epoch just finished at an epoch boundary, 0 before the first step."""
    return st.epoch + 1 if st.step_in_epoch > 0 else st.epoch


def _keep_best(run: _Run, v: Mapping[str, Any], *, before_stop: bool = False) -> None:
    """``best.safetensors`` when the validation MPJPE (stage 2) improves; never on the test split,
    never on a non-finite MPJPE. ``before_stop``: the final validation of a run stopped at
    ``train.max_steps``, which may be resumed: the weights it replaces are kept for the resume
    (:func:`_restore_best`)."""
    st = run.state
    if not run.data.selects_best or not math.isfinite(v["mpjpe_stage2"]):
        return
    if st.best_val is None or v["mpjpe_stage2"] < st.best_val:
        st.best_val, st.best_epoch, st.best_step = v["mpjpe_stage2"], _epoch_number(st), st.global_step
        if run.is_main:
            best, prev = run.out / _BEST, run.out / _BEST_BEFORE_STOP
            if before_stop and best.is_file():
                prev.parent.mkdir(parents=True, exist_ok=True)
                os.replace(best, prev)
                run.log(f"best.safetensors: the weights of step {st.global_step} (the final validation); the best "
                        f"weights they replace are kept in {prev} for a resume, which puts them back")  # fmt: skip
            elif before_stop:
                prev.unlink(missing_ok=True)
            extra = {"name": run.cfg.name, "weights": "best", "epoch": _epoch_number(st), "global_step": st.global_step,
                     "val": dict(v), "selected_on": _selection(run)}  # fmt: skip
            _save_weights(run, best, extra=_json_safe(extra))


def _end_epoch(run: _Run) -> None:
    """After the last step of an epoch: scheduler step, validation (every ``train.val_every``
    epochs and after the last), best weights, an epoch record in the metrics, a checkpoint."""
    st, t = run.state, run.cfg.train
    _check_finite_weights(run)
    done = st.epoch + 1
    ep_loss = st.epoch_loss_sum / max(st.epoch_loss_count, 1)
    run.scheduler.step()
    st.epoch, st.step_in_epoch, st.epoch_loss_sum, st.epoch_loss_count = done, 0, 0.0, 0
    rec: dict[str, Any] = {"step": st.global_step, "epoch": done, "train_loss_epoch": ep_loss}
    if run.val_loader is not None and (done % t.val_every == 0 or done == t.epochs):
        v = _validate(run)
        rec.update(_val_record(st.global_step, done, v))
        _keep_best(run, v)
        run.log(f"epoch {done}/{t.epochs}: train loss {ep_loss:.4g}; {_val_line(v)}")
    run.metrics.write(rec)
    run.history.append(rec)
    _checkpoint(run)


def _fit(run: _Run) -> str:
    """The epoch loop, from wherever the run stands. Returns ``"done"`` (all epochs),
    ``"max_steps"`` or ``"interrupted"`` (Ctrl-C), each at a step boundary."""
    st, t = run.state, run.cfg.train
    if st.global_step == 0 and st.val_initial is None and t.validate_at_start and run.val_loader is not None:
        _validate_at_start(run)
    while st.epoch < t.epochs:
        if run.max_steps is not None and st.global_step >= run.max_steps:
            return "max_steps"
        if run.stop.agreed(run.device):
            return "interrupted"
        outcome = _run_epoch(run)
        if outcome != "epoch_done":
            return outcome
        _end_epoch(run)
    return "done"


# ------------------------------------------------------------------------------------------------
# Finalisation
# ------------------------------------------------------------------------------------------------


def _final_validation(run: _Run, outcome: str) -> None:
    """Validate the final weights unless the last record already did (they may be the best)."""
    h, g = run.history, run.state.global_step
    if run.val_loader is not None and (not h or h[-1].get("step") != g or "val_mpjpe_stage2" not in h[-1]):
        v = _validate(run)
        rec = _val_record(g, run.state.epoch, v)
        run.metrics.write(rec)
        h.append(rec)
        _keep_best(run, v, before_stop=outcome == "max_steps")
        run.log(f"final: {_val_line(v)}")
    elif run.last_val is None and h and "val_mpjpe_stage2" in h[-1]:
        run.last_val = {k[4:]: x for k, x in h[-1].items() if k.startswith("val_")}


def _plot_curves(run: _Run) -> str | None:
    """``training_curves.png`` from the metrics log (None, with a log line, if plotting fails)."""
    try:
        from .plots import plot_training_curves

        recs = _read_jsonl(run.out / "metrics.jsonl")
        if not recs:
            return None
        keys = _curve_keys(recs)
        plot_training_curves(recs, run.out / "training_curves.png", keys=keys, title=f"training {run.cfg.name}",
                             ylabels={"loss": _loss_label(run.model.config)})  # fmt: skip
        return str(run.out / "training_curves.png")
    except Exception as exc:  # plotting must never lose a finished run
        run.log(f"could not plot the training curves: {type(exc).__name__}: {exc}")
        return None


def _curve_keys(recs: Sequence[Mapping[str, Any]]) -> list[str | tuple[str, ...]]:
    """The panels of ``training_curves.png``: the loss; the training and validation MPJPE in one
    panel, on one scale; the learning rate; samples/s (each only where the log has it)."""
    have = [k for k in ("loss", "train_mpjpe_stage2", "val_mpjpe_stage1", "val_mpjpe_stage2", "lr", "samples_per_s")
            if any(k in r for r in recs)]  # fmt: skip
    mpjpe = tuple(k for k in have if "mpjpe" in k)
    keys: list[str | tuple[str, ...]] = []
    for k in have:
        if "mpjpe" not in k:
            keys.append(k)
        elif k == mpjpe[0]:
            keys.append(mpjpe if len(mpjpe) > 1 else k)
    return keys


def _loss_label(mc: DeepFuseConfig) -> str:
    """The loss axis label with its unit (:meth:`deepfuse.model.DeepFuse.loss`): squared joint
    errors of both stages, summed over the joints, in mm^2 times ``loss_scale`` (m^2 at the
    default 1e-6); the heatmap MSE of both stages for the hard-argmax head."""
    if mc.head == "hard":
        return "loss (heatmap MSE, both stages)"
    scale = float(mc.loss_scale)
    unit = {1e-6: "m²", 1.0: "mm²", 1e-2: "cm²"}.get(scale, f"{scale:g} mm²")
    return f"loss ({unit}, sum of squared joint errors)"


def _best_record(run: _Run) -> dict[str, Any] | None:
    """``best.safetensors`` and where it was chosen (None when no best weights were selected)."""
    best, st = run.out / _BEST, run.state
    if not run.data.selects_best or st.best_val is None or not best.exists():
        return None
    return {"weights": str(best), **_selection(run), "epoch": st.best_epoch, "global_step": st.best_step,
            "val_mpjpe_stage2": st.best_val}  # fmt: skip


def _validation_record(run: _Run) -> dict[str, Any] | None:
    if run.val_ds is None:
        return None
    return {**_selection(run), "num_samples": len(run.val_ds), "selects_best": run.data.selects_best,
            "frames_file": run.val_frames}  # fmt: skip


def _summary(run: _Run, outcome: str) -> dict[str, Any]:
    best, prev = _best_record(run), run.out / _BEST_BEFORE_STOP
    return {
        "name": run.cfg.name,
        "out_dir": str(run.out),
        "global_step": run.state.global_step,
        "epochs_done": run.state.epoch,
        "val": run.last_val,
        "val_initial": run.state.val_initial,
        "history": run.history,
        "samples_per_s": run.train_samples / run.train_seconds if run.train_seconds > 0 else None,
        "train_seconds": run.train_seconds,
        "seconds": time.perf_counter() - run.t_start,
        "num_parameters": run.model.num_parameters(),
        "device": str(run.device),
        "world_size": run.world,
        "interrupted": False,
        "stopped_at_max_steps": outcome == "max_steps",
        "weights": None,
        "weights_kind": "final",
        "best_weights": None if best is None else best["weights"],
        "best": best,
        "best_before_stop": str(prev) if outcome == "max_steps" and prev.is_file() else None,
        "validation": _validation_record(run),
        "bone_directions": run.data.bones,
    }


def _finish(run: _Run, outcome: str) -> dict[str, Any]:
    """Final validation, ``model.safetensors``, the curves, ``summary.json``; returns the summary.
    A run that finished its epochs removes any ``checkpoints/best_before_stop.safetensors`` left
    from an earlier stop: its last checkpoint agrees with ``best.safetensors``, so no resume needs it."""
    _final_validation(run, outcome)
    if outcome == "done" and run.is_main:
        with contextlib.suppress(OSError):
            (run.out / _BEST_BEFORE_STOP).unlink(missing_ok=True)
    summary = _summary(run, outcome)
    # every process takes part in the calibration passes (under DDP each one collects its own
    # share of the validation frames); the main process fits and writes
    cal = _calibration(run, run.model, "final")
    best_cal = None
    if run.cfg.train.calibrate_confidence and run.data.selects_best and run.state.best_val is not None:
        best = _best_model(run)
        if best is not None:
            best_cal = _calibration(run, best, "best")
    if run.is_main:
        st = run.state
        extra = {"name": run.cfg.name, "weights": "final", "epoch": _epoch_number(st), "global_step": st.global_step,
                 "val": run.last_val, "validated_on": _selection(run) if run.val_ds is not None else None}  # fmt: skip
        summary["weights"] = str(_save_weights(run, run.out / "model.safetensors", extra=_json_safe(extra),
                                               calibration=cal))  # fmt: skip
        summary["confidence_calibration"] = {"final": None if cal is None else cal.pairs}
        if summary["best_weights"] and best_cal is not None:
            from .weights import add_calibration

            add_calibration(Path(summary["best_weights"]), best_cal)
            summary["confidence_calibration"]["best"] = best_cal.pairs
        curves = _plot_curves(run)
        if curves:
            summary["curves"] = curves
        text = json.dumps(_json_safe(summary), indent=2, default=str, allow_nan=False)
        atomic_write_text(run.out / "summary.json", text + "\n")
        val = f"; {_val_line(run.last_val)}" if run.last_val else ""
        run.log(f"{_DONE}{st.global_step} steps in {summary['seconds']:.0f} s ({summary['samples_per_s'] or 0:.1f} "
                f"samples/s){val}; {_weights_line(summary)}")  # fmt: skip
    if run.distributed:
        torch.distributed.barrier()  # every process is done with the group: train() leaves it
    return summary


def _best_model(run: _Run) -> DeepFuse | None:
    """The weights of ``best.safetensors`` as a model on ``run.device`` in every process, or None
    where the main process finds no such file. The main process reads the file; under DDP it
    sends the tensors to the others, so their run folders need not be on a shared file system."""
    state = None
    if run.is_main and (run.out / _BEST).is_file():
        state = load_weights(run.out / _BEST, "cpu")[0].state_dict()
    if run.distributed:
        box = [state]
        torch.distributed.broadcast_object_list(box, src=0)
        state = box[0]
    if state is None:
        return None
    model = DeepFuse(unwrap(run.model).config)
    model.load_state_dict(state)
    return model.to(run.device)


def _calibration(run: _Run, model: Any, which: str) -> Any:
    """The :class:`~deepfuse.confidence.ConfidenceCalibration` of ``model`` on the validation
    split, or None: when ``train.calibrate_confidence`` is off, when there is no held-out
    validation split (validation on the test split only monitors: fitting there would leak the
    test into the weights), or when the pass fails (logged; the weights are written anyway).
    Under DDP every process must call it: each collects the confidences of its own share of the
    validation frames (disjoint shares covering the split), the main process fits on all of
    them and gets the calibration, the others get None."""
    from .confidence import ConfidenceCalibration, collect_confidence

    if not run.cfg.train.calibrate_confidence or run.val_loader is None or not run.data.selects_best:
        return None
    try:
        mine: tuple[Any, Any, str | None] = (
            *collect_confidence(model, run.val_loader, run.info, run.device, amp_dtype=run.amp_dtype), None)  # fmt: skip
    except (DeepfuseError, ValueError, RuntimeError) as exc:
        mine = (None, None, f"{type(exc).__name__}: {exc}")
    parts = [mine]
    if run.distributed:
        gathered: list[Any] = [None] * run.world  # every process's ``mine``, once gathered
        torch.distributed.all_gather_object(gathered, mine)
        parts = gathered
    if not run.is_main:
        return None
    failed = [f"process {r}: {p[2]}" for r, p in enumerate(parts) if p[2] is not None]
    if failed:
        run.log(f"no confidence calibration for the {which} weights: {'; '.join(failed)}")
        return None
    try:
        split = _selection(run)
        cal = ConfidenceCalibration.fit(np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]),
                                        source=f"validation split {split['split']!r}, "
                                               f"{split['center_mode']} centring, {which} weights")  # fmt: skip
    except (DeepfuseError, ValueError, RuntimeError) as exc:
        run.log(f"no confidence calibration for the {which} weights: {type(exc).__name__}: {exc}")
        return None
    run.log(f"confidence calibration ({which} weights) fitted on {cal.pairs} validation joints")
    return cal


#: How the run's last log line begins (:func:`_finish`): what it did, its validation and the
#: weights it wrote. ``deepfuse train`` prints that line once, on stdout (:func:`run_cli`).
_DONE = "done: "


def _weights_line(summary: Mapping[str, Any]) -> str:
    """Which weights a run wrote: the final ones, and the best ones with the split they were chosen on."""
    line = f"final weights {summary['weights']}"
    b, v = summary.get("best"), summary.get("validation")
    if b:
        line += (f"; best weights {b['weights']} (epoch {b['epoch']}, chosen on split {b['split']!r}, "
                 f"{b['center_mode']} centring)")  # fmt: skip
    elif v and not v.get("selects_best"):
        line += f"; no best weights (validation on {v['split']!r} only monitors)"
    return line


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    out = []
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.strip():
            with contextlib.suppress(json.JSONDecodeError):
                out.append(json.loads(line))
    return out


# ------------------------------------------------------------------------------------------------
# The run
# ------------------------------------------------------------------------------------------------


#: How the log lines that the other processes of a DDP run print too begin: warnings and errors,
#: which may concern one process only (a checkpoint only it could not read). Everything else, the
#: progress of the run, is the main process's to print.
_EVERY_PROCESS = ("warning:", "error:")


def _default_log(rank: int) -> Callable[[str], None]:
    """The run's default line printer (stderr): every line on the main process (rank 0); on the
    others only warnings and errors (:data:`_EVERY_PROCESS`), prefixed ``[rank N]`` so that a
    problem of one process is seen and placed. Exceptions are not logged here: they end the
    process that raised them, with its own message (``deepfuse train: error: ...``)."""
    if rank != 0:

        def emit(line: str) -> None:
            if line.startswith(_EVERY_PROCESS):
                stderr_line(f"[rank {rank}] {line}")

        return emit
    return stderr_line


def _stopped_by_ctrl_c(run: _Run, hard: bool) -> KeyboardInterrupt:
    """Checkpoint at the step boundary (a first Ctrl-C) or not (a second one, mid-step)."""
    if hard:
        last = find_latest_checkpoint(run.out)
        # a warning: printed by every process (a second Ctrl-C may reach one process only)
        run.log(f"warning: stopped at once after global step {run.state.global_step}: no checkpoint written"
                f"{f'; a rerun resumes exactly from {last}' if last else ''}")  # fmt: skip
    else:
        p = _checkpoint(run)
        run.log(
            f"interrupted after global step {run.state.global_step}: {p or 'checkpoint'} written; a rerun resumes from it"
        )
        if run.distributed:
            # Every process stopped at this step boundary (agreed): none may exit before the main
            # one has written the checkpoint and said so, since torchrun SIGTERMs the others as
            # soon as one exits with an error code (seen in a CI run: rank 1 exited 130 first,
            # rank 0 got -15). So the main process's line comes before the barrier, not after.
            torch.distributed.barrier()
    return KeyboardInterrupt()


def _leave_process_group(run: _Run | None) -> None:
    """End the process group of a DDP run (nothing in one process), on every way out of
    :func:`train`: ``destroy_process_group``, then the DDP wrapper goes, whose reducer holds the
    group's last reference; the group's backend then ends its communication threads (gloo's:
    each once it has put its last collective away). Otherwise they outlive the run and the
    process exits with them running, or with the group torn down amid the interpreter's
    finalisation: the setting of gloo's C++ abort at exit, "terminate called without an active
    exception". Each collective is waited for before Python goes on, so every one this process
    started has completed by then (or, stopped at once by a second Ctrl-C between starting one
    and waiting for it, is one the other processes are about to join). After an exception the
    wrapper goes with the frames of its traceback, once the caller has handled it."""
    if run is not None:
        run.train_model = None
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()


def train(
    config: str | os.PathLike | Mapping[str, Any] | TrainConfig,
    *,
    overrides: Any = None,
    out_dir: str | os.PathLike | None = None,
    datasets: tuple[Any, Any] | None = None,
    resume: bool | str | os.PathLike = "auto",
    progress: bool | None = None,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Train a model; returns a summary dict.

    config : a :class:`TrainConfig`, path, preset name or dict (see :func:`load_config`);
        overrides : dotted keys (``{"train.epochs": 2}`` or ``["train.epochs=2"]``).
    out_dir : run folder (default ``config.out_dir``, i.e. ``runs/<name>``). It receives
        ``config.json``, ``metrics.jsonl``, ``checkpoints/step_*.pt``, ``model.safetensors``,
        ``best.safetensors``, ``training_curves.png`` and ``summary.json``. A run stopped at
        ``train.max_steps`` whose final validation chose new best weights also keeps the ones they
        replaced in ``checkpoints/best_before_stop.safetensors``, for a resume to put back (the
        best weights to use are ``best.safetensors``); a resume that puts them back, a run that
        finishes its epochs and ``resume=False`` remove it.
    datasets : ``(train, val)`` torch datasets to use instead of ``config.data`` (val may be None).
    resume : ``"auto"`` (continue from the newest readable checkpoint in ``out_dir`` if any), True
        (the same, but there must be one), False (start afresh, clearing the metrics log and old
        checkpoints), or a checkpoint path.
    progress : tqdm bar (default ``train.progress``, rank 0 only). log : line printer (default
        stderr: every line on rank 0; under DDP the other ranks print their warnings, as
        ``[rank N] warning: ...``, and nothing else).

    Under torchrun (``WORLD_SIZE`` > 1) the run joins the default process group (unless one
    exists) and destroys it before it returns or raises, whatever ends it.

    Summary: ``out_dir``, ``weights``, ``best_weights``, ``global_step``, ``epochs_done``,
    ``val`` (last validation), ``val_initial`` (before training, if run), ``history`` (one
    record per validation), ``samples_per_s`` (training throughput), ``seconds``, ``interrupted``,
    ``stopped_at_max_steps``, ``best_before_stop`` (the file above after such a stop, else None).

    Raises :class:`~deepfuse.errors.DeepfuseError` subclasses for bad configs and data
    (:class:`ConfigError`, also for a resume with a changed config; ``FormatError``,
    :class:`CheckpointError`), :class:`RunFolderError` when the run folder is a file or lies
    below one and :class:`~deepfuse.errors.OutputPathError` when no file can be made there
    (both before the data are read),
    :class:`RunFolderNotSharedError` when the processes of a DDP run do not find the same
    checkpoint to resume from (a run folder not on a file system every process sees),
    :class:`OutputWriteError` when a checkpoint or weights file cannot be written,
    ``NonFiniteError`` when training diverges; ``KeyboardInterrupt``
    after Ctrl-C (with a checkpoint at the last finished step, see :class:`_StopRequest`).
    """
    cfg = load_config(config, overrides)
    if out_dir is not None:
        cfg = dataclasses.replace(cfg, out_dir=str(out_dir))
    out = Path(str(cfg.out_dir))
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"{out}: the run folder (--out / out_dir) is a file, not a folder; give another --out")
    below = next((p for p in out.parents if p.exists() and not p.is_dir()), None)
    if below is not None:
        raise RunFolderError(f"{out}: the run folder (--out / out_dir) lies below {below}, a file; give another --out")
    check_writable(out, "the run folder (--out / out_dir)")  # before the data are read, not after
    afresh = resume in (False, None) or (resume == "auto" and not list_checkpoints(out))
    if cfg.train.init_weights and afresh:  # before the data are read (a resume does not read it)
        from .weights import existing_weights_file, read_weights_info

        try:
            with argument_names(_INIT_WEIGHTS):
                if Path(cfg.train.init_weights).suffix == ".pt":  # a whole checkpoint: loaded once, later
                    existing_weights_file(cfg.train.init_weights)
                else:
                    read_weights_info(cfg.train.init_weights)  # the header only
        except FileNotFoundError as exc:
            raise CheckpointNotFoundError(str(exc)) from exc
    rank, _, world = _dist_env()
    run = None
    try:
        run = _setup(cfg, datasets, _Log(log or _default_log(rank)))
        _resume(run, resume)
        _start(run, progress)
        try:
            with run.stop:
                outcome = _fit(run)
        except KeyboardInterrupt:
            raise _stopped_by_ctrl_c(run, hard=True) from None
        finally:
            if run.bar is not None:
                run.bar.close()
            if isinstance(run.log, _Log):
                run.log.bar = None
        if outcome == "interrupted":
            raise _stopped_by_ctrl_c(run, hard=False)
        if outcome == "max_steps":
            _checkpoint(run)
        return _finish(run, outcome)
    finally:
        if world > 1:  # the group _setup joined (or found)
            _leave_process_group(run)


# ------------------------------------------------------------------------------------------------
# CLI
# ------------------------------------------------------------------------------------------------


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``deepfuse train``, defined in :mod:`deepfuse._cli_args` (argparse only, so
    that ``--help`` imports nothing heavy)."""
    from ._cli_args import configure_train

    configure_train(parser)


def _check_resume_option(resume: str) -> None:
    """``--resume`` takes a checkpoint file; a folder (the run folder or its ``checkpoints``) is
    refused with a :class:`CheckpointNotFoundError` that says so and names the newest checkpoint
    in it, if any (the run folder itself is resumed by giving it as ``--out`` without ``--resume``)."""
    folder = Path(resume)
    if not folder.is_dir():
        return
    found = list_checkpoints(folder.parent if folder.name == "checkpoints" else folder)  # highest step first
    hint = f" such as {found[0]} (the newest there)" if found else " (checkpoints/step_*.pt)"
    raise CheckpointNotFoundError(
        f"--resume: {resume} is a folder; --resume takes a checkpoint file{hint}; to continue the newest "
        "checkpoint of a run folder, give the folder as --out and leave --resume out"
    )


def run_cli(args: argparse.Namespace) -> int:
    """``deepfuse train``. Errors end in one line through :func:`deepfuse.cli.main`: exit 2 for a
    bad option or config value (:class:`ConfigError`, :class:`~deepfuse.errors.ArgumentError`:
    an unknown key, a value out of range, a config the data or the checkpoint being resumed do
    not fit), 1 for any other :class:`~deepfuse.errors.DeepfuseError` (bad data, an unreadable
    checkpoint, a diverged run) or ``OSError`` (a missing or unwritable file or folder, a full
    disk; an ``--out`` that is a file, lies below one or takes no file:
    :class:`~deepfuse.errors.OutputPathError`, an ArgumentError and an ``OSError``). ``--fresh`` with ``--resume`` is refused by the parser (exit 2); a ``--resume`` folder
    by :func:`_check_resume_option` (exit 1)."""
    if args.resume is not None:
        _check_resume_option(args.resume)
    overrides = list(args.overrides)
    if args.train_data:
        overrides.append(f"data.train={args.train_data}")
    if args.val_data:
        overrides.append(f"data.val={args.val_data}")
    if args.init_weights:
        overrides.append(f"train.init_weights={args.init_weights}")
    if args.device is not None:
        overrides.append(f"train.device={args.device}")
    cfg = load_config(args.config, overrides)
    if args.out:
        cfg = dataclasses.replace(cfg, out_dir=args.out)
    if args.print_config:
        print(cfg)
        return 0
    resume: Any = False if args.fresh else (args.resume or "auto")
    emit, done = _default_log(_dist_env()[0]), []

    def log(line: str) -> None:  # the run's last line goes to stdout, once, after the run
        if line.startswith(_DONE):
            done.append(line)
        else:
            emit(line)

    summary = train(cfg, resume=resume, progress=False if args.no_progress else None, log=log)
    if done:
        print(done[-1])
    elif summary.get("weights"):
        print(_weights_line(summary))
    return 0
