"""Training: ``deepfuse train CONFIG``.

CONFIG is a JSON or TOML file, or the name of a preset in ``deepfuse/configs/``
(``demo_small_fusion``, ``demo_small_vision``, ``paper_totalcapture``, ``paper_synthetic``,
...). A config may ``"extends"`` another (deep merge). Sections and defaults: :data:`DEFAULTS`.

What a run does (docs/model.md, docs/performance.md):

* loss ``L = sum_j |J1_j - Jgt_j|^2 + sum_j |J2_j - Jgt_j|^2`` in grid-local mm (times the
  model's constant ``loss_scale``: :meth:`deepfuse.model.DeepFuse.loss`);
* RMSProp with step decay (the paper: lr 1e-5, x0.2 every 5 epochs; the authors' public code
  used 5e-5: both are just ``optim.lr``), optional gradient clipping;
* yaw augmentation (exact quarter turns on shards, any yaw when voxelising on the fly) and
  Random Shut (``data.random_shut_p``);
* AMP (bfloat16 autocast by default) on CUDA; DistributedDataParallel when launched by
  ``torchrun`` (``RANK``/``LOCAL_RANK``/``WORLD_SIZE`` from the environment) with a
  DistributedSampler-style partition of a seeded order (:class:`~deepfuse.data.torch_data.ResumableSampler`);
* checkpoints every ``train.checkpoint_every`` steps, at each epoch end and on Ctrl-C, written
  atomically, with everything needed for an *exact* resume (model, optimiser, scheduler, AMP
  scaler, Python/numpy/torch RNG states, epoch and step within the epoch): a resumed run
  reproduces the uninterrupted run's losses. Checkpoints load with ``torch.load(weights_only=True)``;
* validation MPJPE (stage 1 and 2, mm) every epoch, with the error of predicting every joint at
  the grid centre as a baseline;
* metrics as JSON lines (``metrics.jsonl``), plotted at the end (``training_curves.png``);
* released weights as safetensors (``model.safetensors``; ``best.safetensors`` by validation
  MPJPE) with the model config, the input description and the bone-direction table in the
  metadata (:func:`deepfuse.weights.save_weights`, :func:`deepfuse.weights.load_weights`: the run's
  :class:`~deepfuse.sample.InputSpec` from :func:`input_spec`).

Python API::

    from deepfuse.train import train, load_config
    result = train("demo_small_fusion", overrides={"train.epochs": 2})
    result["val"]["mpjpe_stage2"]
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import math
import os
import random
import sys
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from . import skeleton
from ._atomic import atomic_path, atomic_write_text
from .data.torch_data import ResumableSampler, base_dataset, seed_worker
from .data.torch_data import collate as _collate
from .inference import autocast as _autocast
from .inference import model_input
from .model import DeepFuse, DeepFuseConfig
from .sample import InputSpec
from .weights import load_weights, save_weights

__all__ = [
    "DEFAULTS",
    "CONFIG_DIR",
    "list_presets",
    "load_config",
    "apply_overrides",
    "build_model",
    "build_datasets",
    "make_loader",
    "train",
    "train_one_epoch",
    "validate",
    "save_checkpoint",
    "load_checkpoint",
    "find_latest_checkpoint",
    "save_weights",
    "load_weights",
    "input_spec",
    "configure_parser",
    "run_cli",
]

#: Folder of the preset configs shipped with the package.
CONFIG_DIR = Path(__file__).with_name("configs")
CHECKPOINT_FORMAT = "deepfuse-checkpoint-1"
WEIGHTS_FORMAT = "deepfuse-weights-1"

#: Every config key and its default. ``model`` takes ``preset`` (``"paper"`` / ``"small"``)
#: plus any :class:`~deepfuse.model.DeepFuseConfig` field as an override.
DEFAULTS: dict[str, Any] = {
    "name": "run",
    "out_dir": None,  # default runs/<name>
    "seed": 0,
    "model": {"preset": "small"},
    "data": {
        "source": "shards",  # "shards" (deepfuse convert output) or "totalcapture" (voxelise on the fly)
        "train": None,  # shards folder, or TotalCapture root
        "val": None,  # shards folder, or TotalCapture root (default: data.train for totalcapture)
        "train_sequences": "train",  # split name (shards: ShardDataset split filter, null = all) or [[subject, "seq"], ...]
        "val_sequences": "test",
        "frame_stride": 1,  # totalcapture only
        "val_frame_stride": 1,
        "val_max_samples": None,  # evaluate on an evenly spaced subset of the validation set
        "mcv_resolution": 64,  # totalcapture only: the sampling grid (shards carry their own)
        "mcv_voxel_size": 35.0,
        "pooling": "mean",  # stored MCV -> model input when the model's grid is coarser
        "yaw_augmentation": True,  # shards: random quarter turns (exact); totalcapture: yaw in [-pi, pi]
        "random_shut_p": None,  # None: model.random_shut_p (0.2)
        "max_shift": 0,  # shards only: random whole-voxel shift of the grid centre, per axis
        "bone_directions": "default",  # "default" (skeleton.IMU_BONE_DIRECTION), "estimate", or a 13x3 table
        "center_mode": "gt",  # totalcapture only
        "num_workers": 0,
    },
    "optim": {
        "name": "rmsprop",
        "lr": 5e-5,
        "alpha": 0.99,
        "eps": 1e-8,
        "momentum": 0.0,
        "weight_decay": 0.0,
        "lr_decay": 0.2,
        "lr_step_epochs": 5,
        "grad_clip": None,
    },
    "train": {
        "epochs": 10,
        "batch_size": 8,
        "max_steps": None,
        "device": "auto",  # "auto", "cpu", "cuda", "cuda:1"
        "amp": "auto",  # "auto" (on for CUDA), true, false
        "amp_dtype": "bfloat16",  # or "float16" (with a GradScaler)
        "checkpoint_every": 500,
        "keep_checkpoints": 2,
        "log_every": 10,
        "val_every": 1,  # epochs
        "validate_at_start": True,
        "threads": None,  # torch CPU threads
        "progress": True,
        "sync_bn": False,
        "channels_last": False,
    },
}


# ------------------------------------------------------------------------------------------------
# Configs
# ------------------------------------------------------------------------------------------------


def list_presets() -> list[str]:
    """Names of the preset configs in :data:`CONFIG_DIR`."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.json")) + sorted(p.stem for p in CONFIG_DIR.glob("*.toml"))


def _deep_merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(dict(base))
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _read_config_file(spec: str | os.PathLike) -> tuple[dict[str, Any], Path | None]:
    p = Path(spec)
    if not p.exists():
        for cand in (CONFIG_DIR / f"{spec}.json", CONFIG_DIR / f"{spec}.toml", CONFIG_DIR / str(spec)):
            if cand.is_file():
                p = cand
                break
        else:
            raise FileNotFoundError(
                f"config {spec!r}: no such file and no preset of that name (presets: {', '.join(list_presets())})"
            )
    text = p.read_text(encoding="utf-8")
    if p.suffix.lower() == ".toml":
        import tomllib

        data = tomllib.loads(text)
    else:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            from .errors import FormatError

            raise FormatError(f"config is not valid JSON ({exc.msg})", p, exc.lineno) from exc
    if not isinstance(data, dict):
        raise ValueError(f"config {p}: expected a JSON/TOML object at the top level")
    return data, p


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def apply_overrides(cfg: Mapping[str, Any], overrides: Mapping[str, Any] | Iterable[str] | None) -> dict[str, Any]:
    """Set dotted keys: ``{"train.epochs": 2}`` or ``["train.epochs=2", "optim.lr=1e-4"]``
    (values of the string form are parsed as JSON where they can be)."""
    out = copy.deepcopy(dict(cfg))
    if not overrides:
        return out
    items = overrides.items() if isinstance(overrides, Mapping) else []
    if not isinstance(overrides, Mapping):
        parsed = []
        for s in overrides:
            key, sep, val = str(s).partition("=")
            if not sep:
                raise ValueError(f"override {s!r}: expected KEY=VALUE (e.g. train.epochs=2)")
            parsed.append((key.strip(), _parse_value(val.strip())))
        items = parsed
    for key, val in items:
        parts = str(key).split(".")
        d = out
        for p in parts[:-1]:
            if not isinstance(d.get(p), dict):
                d[p] = {}
            d = d[p]
        d[parts[-1]] = val
    return out


def load_config(spec: str | os.PathLike | Mapping[str, Any], overrides: Any = None) -> dict[str, Any]:
    """Resolve a config: a file path, a preset name or a dict; ``extends`` chains are followed
    (each level deep-merged over its parent), then :data:`DEFAULTS` fill the gaps, then
    ``overrides`` (see :func:`apply_overrides`). Unknown sections or keys raise ``ValueError``."""
    chain: list[dict[str, Any]] = []
    seen: set[str] = set()
    cur: Any = spec
    while cur is not None:
        if isinstance(cur, Mapping):
            data = dict(cur)
            here = None
        else:
            data, here = _read_config_file(cur)
            key = str(here.resolve()) if here else str(cur)
            if key in seen:
                raise ValueError(f"config {cur}: 'extends' forms a cycle")
            seen.add(key)
        chain.append(data)
        parent = data.get("extends")
        if parent is not None and here is not None and not Path(parent).is_absolute():
            rel = here.parent / str(parent)
            cur = rel if rel.exists() else parent
        else:
            cur = parent
    merged: dict[str, Any] = copy.deepcopy(DEFAULTS)
    for data in reversed(chain):
        merged = _deep_merge(merged, {k: v for k, v in data.items() if k != "extends"})
    merged = apply_overrides(merged, overrides)
    _validate_config(merged)
    if merged.get("out_dir") is None:
        merged["out_dir"] = str(Path("runs") / str(merged["name"]))
    return merged


def _validate_config(cfg: Mapping[str, Any]) -> None:
    for k in cfg:
        if k not in DEFAULTS and k != "extends":
            raise ValueError(f"config: unknown key {k!r} (known: {', '.join(DEFAULTS)})")
    for section in ("data", "optim", "train"):
        if not isinstance(cfg[section], Mapping):
            raise ValueError(f"config.{section}: expected an object")
        for k in cfg[section]:
            if k not in DEFAULTS[section]:
                raise ValueError(f"config.{section}: unknown key {k!r} (known: {', '.join(DEFAULTS[section])})")
    m = dict(cfg["model"])
    preset = m.pop("preset", "small")
    if preset not in ("small", "paper", None):
        raise ValueError(f"config.model.preset: expected 'small', 'paper' or null, got {preset!r}")
    if cfg["data"]["source"] not in ("shards", "totalcapture"):
        raise ValueError(f"config.data.source: expected 'shards' or 'totalcapture', got {cfg['data']['source']!r}")
    if cfg["optim"]["name"].lower() not in ("rmsprop", "adam", "adamw"):
        raise ValueError(f"config.optim.name: expected 'rmsprop', 'adam' or 'adamw', got {cfg['optim']['name']!r}")
    if int(cfg["train"]["batch_size"]) < 1:
        raise ValueError("config.train.batch_size: must be >= 1")


def model_config(cfg: Mapping[str, Any]) -> DeepFuseConfig:
    """The :class:`DeepFuseConfig` of a resolved run config (``model.preset`` + overrides)."""
    m = dict(cfg["model"])
    preset = m.pop("preset", "small")
    if preset is None:
        return DeepFuseConfig(**m)
    return getattr(DeepFuseConfig, preset)(**m)


def build_model(cfg: Mapping[str, Any]) -> DeepFuse:
    """A freshly initialised :class:`DeepFuse` for the run config (uses torch's global RNG)."""
    return DeepFuse(model_config(cfg))


# ------------------------------------------------------------------------------------------------
# Data
# ------------------------------------------------------------------------------------------------


def _bone_table(spec: Any, train_ds: Any = None) -> Any:
    if spec in (None, "default"):
        return np.asarray(skeleton.IMU_BONE_DIRECTION, dtype=np.float64)
    if isinstance(spec, str):
        if spec != "estimate":
            raise ValueError(f"data.bone_directions: expected 'default', 'estimate' or a 13x3 table, got {spec!r}")
        return "estimate"
    t = np.asarray(spec, dtype=np.float64)
    if t.shape != (13, 3):
        raise ValueError(f"data.bone_directions: expected a 13x3 table, got shape {t.shape}")
    return t / np.linalg.norm(t, axis=-1, keepdims=True)


def _pairs(spec: Any) -> Any:
    if spec is None or isinstance(spec, str):
        return spec
    return [(int(s), str(q)) for s, q in spec]


def build_datasets(cfg: Mapping[str, Any]) -> tuple[Any, Any]:
    """(train, val) torch datasets of a resolved run config (val may be None)."""
    from .data.torch_data import ShardTorchDataset, TotalCaptureTorchDataset

    d = cfg["data"]
    seed = int(cfg["seed"])
    mc = model_config(cfg)
    shut = mc.random_shut_p if d["random_shut_p"] is None else float(d["random_shut_p"])
    table = _bone_table(d["bone_directions"])
    if d["train"] is None:
        raise ValueError("config.data.train: the training data path is not set")
    if d["source"] == "shards":
        tr_split = d["train_sequences"] if isinstance(d["train_sequences"], str) else None
        va_split = d["val_sequences"] if isinstance(d["val_sequences"], str) else None
        if isinstance(table, str):
            table = _estimate_from_shards(d["train"], tr_split)
        tr = ShardTorchDataset(
            d["train"], split=tr_split, train=True, quarter_turns="random" if d["yaw_augmentation"] else "none",
            random_shut_p=shut, max_shift=int(d["max_shift"]), bone_directions=table, seed=seed,
        )  # fmt: skip
        va = None
        if d["val"] is not None:
            va = ShardTorchDataset(d["val"], split=va_split, train=False, bone_directions=table, seed=seed)
            va = _subset(va, d["val_max_samples"])
        return tr, va
    tr = TotalCaptureTorchDataset(
        d["train"], _pairs(d["train_sequences"]), frame_stride=int(d["frame_stride"]),
        resolution=int(d["mcv_resolution"]), voxel_size=float(d["mcv_voxel_size"]), train=True,
        yaw_range=math.pi if d["yaw_augmentation"] else 0.0, random_shut_p=shut,
        center_mode=d["center_mode"], bone_directions=table, seed=seed,
    )  # fmt: skip
    va = None
    if d["val_sequences"] is not None:
        va = TotalCaptureTorchDataset(
            d["val"] or d["train"], _pairs(d["val_sequences"]), frame_stride=int(d["val_frame_stride"]),
            resolution=int(d["mcv_resolution"]), voxel_size=float(d["mcv_voxel_size"]), train=False,
            center_mode=d["center_mode"], bone_directions=tr.bone_table, seed=seed,
        )  # fmt: skip
        va = _subset(va, d["val_max_samples"])
    return tr, va


def _estimate_from_shards(path: Any, split: Any = None) -> np.ndarray:
    """o_b table from the ground truth stored in shards (needs their ``joint_quats``)."""
    from .data.shards import ShardDataset

    ds = ShardDataset(path, split=split, float_dtype=np.float64)
    try:
        jq = ds.column("joint_quats")
    except Exception as exc:
        raise ValueError(
            f"data.bone_directions='estimate': the shards in {path} hold no joint orientations ({exc}); "
            "put a 13x3 table in the config or use data.source='totalcapture'"
        ) from exc
    return skeleton.estimate_bone_directions(ds.column("joints"), jq)


def _subset(ds: Any, max_samples: Any) -> Any:
    if ds is None or max_samples is None or len(ds) <= int(max_samples):
        return ds
    from torch.utils.data import Subset

    idx = np.unique(np.linspace(0, len(ds) - 1, int(max_samples)).round().astype(int))
    return Subset(ds, idx.tolist())


def input_spec(cfg: Mapping[str, Any], mc: DeepFuseConfig, train_ds: Any) -> InputSpec:
    """The :class:`~deepfuse.sample.InputSpec` of a run: the training dataset's grid, cameras,
    centring and bone table, the config's pooling, the model's joints; written into the weights.
    Raises :class:`~deepfuse.errors.GridError` when the volumes do not pool to the model's input."""
    base = base_dataset(train_ds)
    if not hasattr(base, "input_spec"):
        raise TypeError(f"training dataset {type(base).__name__}: needs an input_spec() (see deepfuse.data.torch_data)")
    spec = base.input_spec(num_joints=mc.num_joints, pooling=str(cfg["data"]["pooling"]))
    spec.pool_factor(mc)
    return spec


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
        collate_fn=_collate, worker_init_fn=seed_worker, generator=g, pin_memory=pin_memory,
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
    run's :class:`~deepfuse.sample.InputSpec`), then forward under autocast (``amp_dtype``, CUDA only), ``loss_fn(out, target)`` (default the model's
    :meth:`~deepfuse.model.DeepFuse.loss`), backward (through ``scaler`` for float16), optional
    gradient-norm clipping, one optimiser step. ``on_step`` gets a dict with ``loss`` (float),
    ``mpjpe1``/``mpjpe2`` (batch mean joint errors, mm), ``batch_size`` and ``seconds``.

    Returns ``{"steps", "samples", "loss_mean", "mpjpe2_mean", "seconds", "stopped"}``.
    """
    model.train()
    core = model.module if hasattr(model, "module") else model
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
    core = model.module if hasattr(model, "module") else model
    was_training = core.training
    core.eval()
    sums = torch.zeros(4, dtype=torch.float64)
    for batch in loader:
        inp = model_input(batch, spec, core.config, device, channels_last=channels_last)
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


def _atomic_save(obj: Any, path: Path) -> Path:
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)
    return path


def _atomic_text(path: Path, text: str) -> Path:
    return atomic_write_text(path, text)


def _rng_state() -> dict[str, Any]:
    np_state = np.random.get_state()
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
    config: Mapping[str, Any],
    info: Mapping[str, Any],
) -> Path:
    """Write a resumable training checkpoint atomically (temp file + rename).

    Holds ``model``/``optimizer``/``scheduler``/``scaler`` state dicts, ``state`` (``epoch``,
    ``step_in_epoch``, ``global_step``, running sums), ``rng`` (Python, numpy, torch, CUDA),
    the run ``config``, the ``model_config`` and the ``input`` description. Only plain containers,
    numbers, strings and tensors: loadable with ``torch.load(weights_only=True)``.
    """
    core = model.module if hasattr(model, "module") else model
    obj = {
        "format": CHECKPOINT_FORMAT,
        "model": core.state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict() if scheduler is not None else None,
        "scaler": scaler.state_dict() if scaler is not None else None,
        "state": dict(state),
        "rng": _rng_state(),
        "config": json.loads(json.dumps(config)),
        "model_config": core.config.to_dict(),
        "input": json.loads(json.dumps(info)),
    }
    return _atomic_save(obj, Path(path))


def load_checkpoint(path: str | os.PathLike, map_location: Any = "cpu") -> dict[str, Any]:
    """Read a checkpoint with ``torch.load(weights_only=True)`` (no arbitrary code runs)."""
    obj = torch.load(Path(path), map_location=map_location, weights_only=True)
    if not isinstance(obj, dict) or obj.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a deepfuse training checkpoint")
    return obj


def find_latest_checkpoint(out_dir: str | os.PathLike) -> Path | None:
    """The checkpoint of the highest step in ``out_dir/checkpoints`` (None if there is none)."""
    d = Path(out_dir) / "checkpoints"
    if not d.is_dir():
        return None
    best: tuple[int, Path] | None = None
    for p in d.glob("step_*.pt"):
        try:
            s = int(p.stem.split("_", 1)[1])
        except ValueError:
            continue
        if best is None or s > best[0]:
            best = (s, p)
    return None if best is None else best[1]


# ------------------------------------------------------------------------------------------------
# Distributed setup
# ------------------------------------------------------------------------------------------------


def _dist_env() -> tuple[int, int, int]:
    try:
        world = int(os.environ.get("WORLD_SIZE", "1"))
        rank = int(os.environ.get("RANK", "0"))
        local = int(os.environ.get("LOCAL_RANK", str(rank)))
    except ValueError as exc:
        raise RuntimeError(f"RANK/LOCAL_RANK/WORLD_SIZE: not integers ({exc})") from exc
    return rank, local, world


def _resolve_device(spec: str, local_rank: int) -> torch.device:
    if spec == "auto":
        spec = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(spec)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise RuntimeError("train.device: CUDA requested but not available")
        if dev.index is None:
            dev = torch.device("cuda", local_rank % max(torch.cuda.device_count(), 1))
        torch.cuda.set_device(dev)
    return dev


# ------------------------------------------------------------------------------------------------
# The run
# ------------------------------------------------------------------------------------------------


class _JsonlLog:
    """Append-only JSON-lines metrics log (rank 0); truncated to a step on resume."""

    def __init__(self, path: Path, enabled: bool) -> None:
        self.path = path
        self.enabled = enabled

    def truncate_after(self, step: int) -> None:
        if not self.enabled or not self.path.exists():
            return
        keep = []
        for line in self.path.read_text(encoding="utf-8").splitlines():
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if int(rec.get("step", 0)) <= step:
                keep.append(line)
        _atomic_text(self.path, "".join(x + "\n" for x in keep))

    def reset(self) -> None:
        if self.enabled and self.path.exists():
            self.path.unlink()

    def write(self, rec: Mapping[str, Any]) -> None:
        if not self.enabled:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "a", encoding="utf-8") as fh:
            fh.write(json.dumps(rec, allow_nan=True) + "\n")


def _make_optimizer(params: Iterable[torch.nn.Parameter], o: Mapping[str, Any]) -> torch.optim.Optimizer:
    name = str(o["name"]).lower()
    if name == "rmsprop":
        return torch.optim.RMSprop(params, lr=float(o["lr"]), alpha=float(o["alpha"]), eps=float(o["eps"]),
                                   momentum=float(o["momentum"]), weight_decay=float(o["weight_decay"]))  # fmt: skip
    if name == "adam":
        return torch.optim.Adam(params, lr=float(o["lr"]), eps=float(o["eps"]), weight_decay=float(o["weight_decay"]))
    return torch.optim.AdamW(params, lr=float(o["lr"]), eps=float(o["eps"]), weight_decay=float(o["weight_decay"]))


def _amp_dtype(t: Mapping[str, Any], device: torch.device) -> torch.dtype | None:
    amp = t["amp"]
    on = (device.type == "cuda") if amp == "auto" else bool(amp)
    if not on or device.type != "cuda":
        return None
    name = str(t["amp_dtype"]).lower()
    if name in ("bfloat16", "bf16"):
        return torch.bfloat16
    if name in ("float16", "fp16", "half"):
        return torch.float16
    raise ValueError(f"train.amp_dtype: expected 'bfloat16' or 'float16', got {t['amp_dtype']!r}")


def train(
    config: str | os.PathLike | Mapping[str, Any],
    *,
    overrides: Any = None,
    out_dir: str | os.PathLike | None = None,
    datasets: tuple[Any, Any] | None = None,
    resume: bool | str | os.PathLike = "auto",
    progress: bool | None = None,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Train a model; returns a summary dict.

    config : path, preset name or dict (see :func:`load_config`); overrides : dotted keys.
    out_dir : run folder (default ``config.out_dir``, i.e. ``runs/<name>``). It receives
        ``config.json``, ``metrics.jsonl``, ``checkpoints/step_*.pt``, ``model.safetensors``,
        ``best.safetensors``, ``training_curves.png`` and ``summary.json``.
    datasets : ``(train, val)`` torch datasets to use instead of ``config.data`` (val may be None).
    resume : ``"auto"`` (continue from the latest checkpoint in ``out_dir`` if any), True (the
        same, but it is an error if there is none), False (start afresh, clearing the metrics
        log), or a checkpoint path.
    progress : tqdm bar (default ``train.progress``, rank 0 only). log : line printer (default
        stderr on rank 0).

    Summary: ``out_dir``, ``weights``, ``best_weights``, ``global_step``, ``epochs_done``,
    ``val`` (last validation), ``val_initial`` (before training, if run), ``history`` (one
    record per validation), ``samples_per_s`` (training throughput), ``seconds``, ``interrupted``,
    ``stopped_at_max_steps``.
    """
    cfg = load_config(config, overrides)
    if out_dir is not None:
        cfg["out_dir"] = str(out_dir)
    out = Path(cfg["out_dir"])
    t_cfg, o_cfg, d_cfg = cfg["train"], cfg["optim"], cfg["data"]
    rank, local_rank, world = _dist_env()
    distributed = world > 1
    is_main = rank == 0
    if log is None:
        log = (lambda s: print(s, file=sys.stderr, flush=True)) if is_main else (lambda s: None)
    if t_cfg["threads"]:
        torch.set_num_threads(int(t_cfg["threads"]))
    device = _resolve_device(str(t_cfg["device"]), local_rank)
    if distributed and not torch.distributed.is_initialized():
        torch.distributed.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    seed = int(cfg["seed"])
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)

    train_ds, val_ds = datasets if datasets is not None else build_datasets(cfg)
    mc = model_config(cfg)
    model = DeepFuse(mc)
    info = input_spec(cfg, mc, train_ds)
    model.to(device)
    if t_cfg["channels_last"]:
        model = model.to(memory_format=torch.channels_last_3d)
    if distributed and t_cfg["sync_bn"]:
        model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
    optimizer = _make_optimizer(model.parameters(), o_cfg)
    scheduler = torch.optim.lr_scheduler.StepLR(
        optimizer, step_size=max(1, int(o_cfg["lr_step_epochs"])), gamma=float(o_cfg["lr_decay"])
    )
    amp_dtype = _amp_dtype(t_cfg, device)
    scaler = torch.amp.GradScaler("cuda") if amp_dtype == torch.float16 else None

    batch = int(t_cfg["batch_size"])
    sampler = ResumableSampler(len(train_ds), shuffle=True, seed=seed, num_replicas=world, rank=rank)
    steps_per_epoch = math.ceil(len(sampler) / batch)
    epochs = int(t_cfg["epochs"])
    max_steps = t_cfg["max_steps"]
    max_steps = None if max_steps is None else int(max_steps)
    total_steps = steps_per_epoch * epochs if max_steps is None else min(max_steps, steps_per_epoch * epochs)

    metrics = _JsonlLog(out / "metrics.jsonl", is_main)
    state: dict[str, Any] = {"epoch": 0, "step_in_epoch": 0, "global_step": 0, "epoch_loss_sum": 0.0,
                             "epoch_loss_count": 0, "best_val": None, "val_initial": None}  # fmt: skip
    ckpt_path: Path | None = None
    if resume not in (False, None, "auto", True):
        ckpt_path = Path(resume)
    elif resume in ("auto", True):
        ckpt_path = find_latest_checkpoint(out)
        if ckpt_path is None and resume is True:
            raise FileNotFoundError(f"resume: no checkpoint in {out / 'checkpoints'}")
    if ckpt_path is not None:
        ck = load_checkpoint(ckpt_path, map_location=device)
        model.load_state_dict(ck["model"])
        optimizer.load_state_dict(ck["optimizer"])
        if ck.get("scheduler") is not None:
            scheduler.load_state_dict(ck["scheduler"])
        if scaler is not None and ck.get("scaler") is not None:
            scaler.load_state_dict(ck["scaler"])
        state.update(ck["state"])
        _set_rng_state(ck["rng"])
        metrics.truncate_after(int(state["global_step"]))
        log(
            f"resumed from {ckpt_path} (epoch {state['epoch']}, step {state['step_in_epoch']} of {steps_per_epoch}, global step {state['global_step']})"
        )
    else:
        metrics.reset()
        if is_main and resume is False:  # a fresh start: older checkpoints must not be resumed from later
            for old in (out / "checkpoints").glob("step_*.pt"):
                with contextlib.suppress(OSError):
                    old.unlink()
    if is_main:
        _atomic_text(out / "config.json", json.dumps(cfg, indent=2) + "\n")

    train_model: torch.nn.Module = model
    if distributed:
        train_model = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None
        )

    val_loader = None
    if val_ds is not None:
        val_sampler = (
            ResumableSampler(len(val_ds), shuffle=False, num_replicas=world, rank=rank) if distributed else None
        )
        val_loader = make_loader(val_ds, batch_size=batch, sampler=val_sampler, num_workers=int(d_cfg["num_workers"]),
                                 seed=seed, pin_memory=device.type == "cuda")  # fmt: skip

    cl = bool(t_cfg["channels_last"])

    def run_val() -> dict[str, float] | None:
        if val_loader is None:
            return None
        return validate(train_model, val_loader, device=device, spec=info, amp_dtype=amp_dtype, channels_last=cl,
                        distributed=distributed)  # fmt: skip

    history: list[dict[str, Any]] = []
    t_start = time.perf_counter()
    n_params = model.num_parameters()
    log(
        f"train {cfg['name']}: {n_params / 1e6:.2f} M parameters, {len(train_ds)} training samples"
        f"{'' if val_ds is None else f', {len(val_ds)} validation'}, batch {batch} x {world} replica(s), "
        f"{steps_per_epoch} steps/epoch, device {device}{', AMP ' + str(amp_dtype).split('.')[-1] if amp_dtype else ''}; out {out}"
    )
    if (
        state["global_step"] == 0
        and state["step_in_epoch"] == 0
        and t_cfg["validate_at_start"]
        and val_loader is not None
    ):
        v0 = run_val()
        state["val_initial"] = v0
        rec = {"step": 0, "epoch": 0, **{f"val_{k}": v for k, v in v0.items() if k != "num_samples"}}
        metrics.write(rec)
        history.append(rec)
        log(
            f"before training: val MPJPE stage 1 {v0['mpjpe_stage1']:.1f} mm, stage 2 {v0['mpjpe_stage2']:.1f} mm; grid-centre baseline {v0['baseline_grid_centre']:.1f} mm"
        )

    bar = None
    show = t_cfg["progress"] if progress is None else progress
    if show and is_main:
        from tqdm import tqdm

        bar = tqdm(total=total_steps, initial=min(int(state["global_step"]), total_steps), desc=f"train {cfg['name']}",
                   unit="step", file=sys.stderr, dynamic_ncols=True, leave=True)  # fmt: skip

    ckpt_every = int(t_cfg["checkpoint_every"] or 0)
    log_every = max(1, int(t_cfg["log_every"]))
    keep = max(1, int(t_cfg["keep_checkpoints"]))
    train_samples = 0
    train_seconds = 0.0

    def checkpoint() -> Path | None:
        if not is_main:
            return None
        p = save_checkpoint(out / "checkpoints" / f"step_{int(state['global_step']):08d}.pt", model=model,
                            optimizer=optimizer, scheduler=scheduler, scaler=scaler, state=state, config=cfg, info=info.to_dict())  # fmt: skip
        olds = sorted((out / "checkpoints").glob("step_*.pt"))
        for old in olds[:-keep]:
            with contextlib.suppress(OSError):
                old.unlink()
        return p

    interrupted = stopped_max = False
    last_val: dict[str, Any] | None = None
    try:
        while state["epoch"] < epochs:
            epoch = int(state["epoch"])
            if max_steps is not None and state["global_step"] >= max_steps:
                stopped_max = True
                break
            base = base_dataset(train_ds)
            if hasattr(base, "set_epoch"):
                base.set_epoch(epoch)
            sampler.set_epoch(epoch)
            sampler.set_start(int(state["step_in_epoch"]) * batch)
            loader = make_loader(train_ds, batch_size=batch, sampler=sampler, num_workers=int(d_cfg["num_workers"]),
                                 seed=seed, epoch=epoch, pin_memory=device.type == "cuda")  # fmt: skip

            def on_step(s: dict[str, Any]) -> bool:
                nonlocal train_samples, train_seconds
                state["step_in_epoch"] += 1
                state["global_step"] += 1
                state["epoch_loss_sum"] += s["loss"]
                state["epoch_loss_count"] += 1
                train_samples += s["batch_size"] * world
                train_seconds += s["seconds"]
                g = int(state["global_step"])
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{s['loss']:.4g}", mpjpe=f"{s['mpjpe2']:.0f}mm", ep=epoch, refresh=False)
                if g % log_every == 0:
                    metrics.write({
                        "step": g, "epoch": epoch, "loss": s["loss"], "train_mpjpe_stage1": s["mpjpe1"],
                        "train_mpjpe_stage2": s["mpjpe2"], "lr": optimizer.param_groups[0]["lr"],
                        "samples_per_s": s["batch_size"] * world / max(s["seconds"], 1e-9),
                    })  # fmt: skip
                if ckpt_every and g % ckpt_every == 0:
                    checkpoint()
                return max_steps is not None and g >= max_steps

            res = train_one_epoch(
                train_model, loader, optimizer, device=device, spec=info, amp_dtype=amp_dtype,
                scaler=scaler, grad_clip=o_cfg["grad_clip"], channels_last=cl, on_step=on_step,
            )  # fmt: skip
            if res["stopped"] and state["step_in_epoch"] < steps_per_epoch:
                stopped_max = True
                break
            # epoch finished
            ep_loss = state["epoch_loss_sum"] / max(state["epoch_loss_count"], 1)
            scheduler.step()
            state.update(epoch=epoch + 1, step_in_epoch=0, epoch_loss_sum=0.0, epoch_loss_count=0)
            rec: dict[str, Any] = {"step": int(state["global_step"]), "epoch": epoch + 1, "train_loss_epoch": ep_loss}
            if val_loader is not None and ((epoch + 1) % max(1, int(t_cfg["val_every"])) == 0 or epoch + 1 == epochs):
                v = run_val()
                assert v is not None
                last_val = v
                rec.update({f"val_{k}": x for k, x in v.items() if k != "num_samples"})
                if state["best_val"] is None or v["mpjpe_stage2"] < state["best_val"]:
                    state["best_val"] = v["mpjpe_stage2"]
                    if is_main:
                        save_weights(model, out / "best.safetensors", info,
                                           extra={"name": cfg["name"], "epoch": epoch + 1, "global_step": int(state["global_step"]), "val": v})  # fmt: skip
                log(f"epoch {epoch + 1}/{epochs}: train loss {ep_loss:.4g}; val MPJPE stage 1 {v['mpjpe_stage1']:.1f} mm, "
                    f"stage 2 {v['mpjpe_stage2']:.1f} mm (grid-centre baseline {v['baseline_grid_centre']:.1f} mm)")  # fmt: skip
            metrics.write(rec)
            history.append(rec)
            checkpoint()
            if max_steps is not None and state["global_step"] >= max_steps:
                stopped_max = state["epoch"] < epochs
                break
    except KeyboardInterrupt:
        interrupted = True
        log(f"interrupted at global step {state['global_step']}: writing a checkpoint to resume from")
    finally:
        if bar is not None:
            bar.close()
    if (interrupted or stopped_max) and is_main:
        checkpoint()
    if interrupted:
        if distributed:
            torch.distributed.destroy_process_group()
        raise KeyboardInterrupt
    if val_loader is not None and (
        not history or history[-1].get("step") != int(state["global_step"]) or "val_mpjpe_stage2" not in history[-1]
    ):
        v = run_val()  # the final weights are always validated
        assert v is not None
        last_val = v
        rec = {
            "step": int(state["global_step"]),
            "epoch": int(state["epoch"]),
            **{f"val_{k}": x for k, x in v.items() if k != "num_samples"},
        }
        metrics.write(rec)
        history.append(rec)
        log(
            f"final: val MPJPE stage 1 {v['mpjpe_stage1']:.1f} mm, stage 2 {v['mpjpe_stage2']:.1f} mm (grid-centre baseline {v['baseline_grid_centre']:.1f} mm)"
        )
    elif last_val is None and history and "val_mpjpe_stage2" in history[-1]:
        last_val = {k[4:]: x for k, x in history[-1].items() if k.startswith("val_")}

    summary: dict[str, Any] = {
        "name": cfg["name"],
        "out_dir": str(out),
        "global_step": int(state["global_step"]),
        "epochs_done": int(state["epoch"]),
        "val": last_val,
        "val_initial": state.get("val_initial"),
        "history": history,
        "samples_per_s": train_samples / train_seconds if train_seconds > 0 else None,
        "train_seconds": train_seconds,
        "seconds": time.perf_counter() - t_start,
        "num_parameters": n_params,
        "device": str(device),
        "world_size": world,
        "interrupted": False,
        "stopped_at_max_steps": bool(stopped_max),
        "weights": None,
        "best_weights": str(out / "best.safetensors") if (out / "best.safetensors").exists() else None,
    }
    if is_main:
        summary["weights"] = str(save_weights(model, out / "model.safetensors", info, extra={
            "name": cfg["name"], "epoch": int(state["epoch"]), "global_step": int(state["global_step"]), "val": last_val}))  # fmt: skip
        try:
            from .plots import plot_training_curves

            recs = [r for r in _read_jsonl(out / "metrics.jsonl")]
            if recs:
                keys = [k for k in ("loss", "train_mpjpe_stage2", "val_mpjpe_stage1", "val_mpjpe_stage2", "lr", "samples_per_s")
                        if any(k in r for r in recs)]  # fmt: skip
                plot_training_curves(recs, out / "training_curves.png", keys=keys, title=f"training {cfg['name']}")
                summary["curves"] = str(out / "training_curves.png")
        except Exception as exc:  # plotting must never lose a finished run
            log(f"could not plot the training curves: {type(exc).__name__}: {exc}")
        _atomic_text(out / "summary.json", json.dumps(summary, indent=2, default=str) + "\n")
        if last_val:
            log(f"done: {summary['global_step']} steps in {summary['seconds']:.0f} s "
                f"({summary['samples_per_s'] or 0:.1f} samples/s); val MPJPE stage 2 {last_val['mpjpe_stage2']:.1f} mm; weights {summary['weights']}")  # fmt: skip
    if distributed:
        torch.distributed.barrier()
        torch.distributed.destroy_process_group()
    return summary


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
# CLI
# ------------------------------------------------------------------------------------------------


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "config",
        metavar="CONFIG",
        help=f"JSON/TOML config file or preset name ({', '.join(list_presets()) or 'none found'})",
    )
    parser.add_argument("--out", metavar="DIR", default=None, help="run folder (default from the config: runs/<name>)")
    parser.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                        help="override a config key, e.g. --set train.epochs=2 --set optim.lr=1e-4 (repeatable)")  # fmt: skip
    parser.add_argument("--train-data", metavar="PATH", default=None, help="shorthand for --set data.train=PATH")
    parser.add_argument("--val-data", metavar="PATH", default=None, help="shorthand for --set data.val=PATH")
    parser.add_argument(
        "--fresh", action="store_true", help="ignore existing checkpoints in the run folder and start afresh"
    )
    parser.add_argument("--resume", metavar="CKPT", default=None, help="resume from this checkpoint")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--print-config", action="store_true", help="print the resolved config and exit")


def run_cli(args: argparse.Namespace) -> int:
    overrides = list(args.overrides)
    if args.train_data:
        overrides.append(f"data.train={json.dumps(args.train_data)}")
    if args.val_data:
        overrides.append(f"data.val={json.dumps(args.val_data)}")
    try:
        cfg = load_config(args.config, overrides)
    except (FileNotFoundError, ValueError) as exc:
        print(f"deepfuse train: {exc}", file=sys.stderr)
        return 2
    if args.out:
        cfg["out_dir"] = args.out
    if args.print_config:
        print(json.dumps(cfg, indent=2))
        return 0
    resume: Any = False if args.fresh else (args.resume or "auto")
    summary = train(cfg, resume=resume, progress=False if args.no_progress else None)
    v = summary.get("val")
    if summary.get("weights"):
        line = f"weights: {summary['weights']}"
        if v:
            line += f"  (val MPJPE stage 1 {v['mpjpe_stage1']:.1f} mm, stage 2 {v['mpjpe_stage2']:.1f} mm; grid-centre baseline {v['baseline_grid_centre']:.1f} mm)"
        print(line)
    return 0
