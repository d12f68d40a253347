"""``deepfuse reproduce OUT``: the paper's tables (and more) as one resumable command.

What runs (docs/reproduce.md)::

    data      --quick: a synthetic studio per seed (deepfuse.synth -> deepfuse convert) in OUT/data/seed<k>/;
              --data ROOT: a TotalCapture-format root converted once into OUT/data/real/shards
    runs      one training run per (configuration, seed) in OUT/runs/<arm>/seed<k>/ (deepfuse.train),
              evaluated on the test split (deepfuse.evaluation), with test-time variations on the
              two main models (cameras shut, IMU dropout / noise / drift, bone radius, grid centre,
              bf16 vs fp32)
    report    OUT/report.md + OUT/report.json: every row as mean and spread over the seeds, beside
              the paper's figure, with which differences exceed the seed spread and which of the
              paper's orderings are reproduced

Rows live in :data:`ROWS` (one :class:`Row` each; :func:`register_row` adds one). Table 2
(Human3.6M protocols 1 and 2) trains presets ``paper_h36m_p1`` / ``paper_h36m_p2`` in
``OUT/runs/h36m_p<p>/seed<k>/`` with :mod:`deepfuse.demo_h36m`'s stages: on a synthetic
Human3.6M archive per seed (synthetic modes, the small network) or, with ``--h36m ROOT``, on that
archive with the presets unchanged. A finished run leaves ``result.json``
(written atomically, last) and is skipped on a rerun with the same settings; an interrupted one
continues from its newest training checkpoint and evaluates again. A run folder made with other
settings is cleared first.

Seeds: with ``--quick`` seed ``k`` generates its own synthetic data set *and* trains with seed
``k`` (data and training spread); with ``--data`` the data is fixed and ``k`` is the training seed.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import difflib
import fnmatch
import functools
import hashlib
import json
import logging
import math
import re
import shutil
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ._argnames import argument_name, argument_names
from ._atomic import atomic_write_json, atomic_write_text, keyed_folder
from .errors import ArgumentError, MissingInputError

__all__ = ["Settings", "Row", "ROWS", "ARMS", "register_row", "select_rows", "table_keys", "reproduce", "run_cli"]

log = logging.getLogger(__name__)

# ------------------------------------------------------------------------------------------------
# Settings
# ------------------------------------------------------------------------------------------------

_TRAIN_SEQS = ["walking1", "freestyle1", "acting1"]
_TEST_SEQS = ["walking2", "freestyle3", "acting3"]


@dataclass(frozen=True)
class Settings:
    """What one reproduction runs. Build with :meth:`quick`, :meth:`real` or :meth:`tiny`.

    mode : ``"quick"`` / ``"tiny"`` (synthetic data per seed) or ``"data"`` (a TotalCapture root).
    preset : the training preset every run starts from; overrides : dotted keys applied to every
    run (then the run's own). seeds : data/training seeds. synth : :func:`deepfuse.synth.generate`
    arguments (synthetic modes). eval_stride : every n-th test frame; variant_stride : every n-th
    test frame for the test-time variations; bf16_frames : at most this many frames per sequence
    for the bf16 comparison.
    """

    mode: str
    preset: str
    seeds: tuple[int, ...]
    overrides: tuple[tuple[str, Any], ...] = ()
    synth: tuple[tuple[str, Any], ...] = ()
    eval_stride: int = 1
    variant_stride: int = 1
    bf16_frames: int | None = None
    batch_size: int = 16
    data_root: str | None = None

    @classmethod
    def quick(cls, seeds: int = 2) -> Settings:
        """The reduced CPU version: the synthetic studio (S1, S2 seen, S4 unseen; 3 training and 3
        test sequences of 200 frames), the small model, 100 training steps per run."""
        seqs = {1: _TRAIN_SEQS + _TEST_SEQS, 2: _TRAIN_SEQS + _TEST_SEQS, 4: _TEST_SEQS}
        synth = {"subjects": [1, 2, 4], "sequences": seqs, "frames": 200, "render_scale": 0.125}
        # one torch thread per process: two oversubscribe a shared 2-core machine (0.5-1.2 samples/s seen at load 12)
        ov = {"train.epochs": 2, "train.max_steps": 100, "optim.lr_step_epochs": 1, "data.val_max_samples": 48,
              "train.checkpoint_every": 50, "train.validate_at_start": False, "train.threads": 1}  # fmt: skip
        return cls("quick", "demo_small_fusion", _seed_range(seeds), tuple(ov.items()), _frozen(synth),
                   eval_stride=4, variant_stride=8, bf16_frames=16)  # fmt: skip

    @classmethod
    def tiny(cls, seeds: int = 1) -> Settings:
        """A smoke version for tests (seconds per run; the numbers mean nothing)."""
        synth = {"subjects": [1, 4], "sequences": {1: ["walking1", "walking2"], 4: ["walking2"]}, "frames": 24,
                 "render_scale": 0.0625}  # fmt: skip
        ov = {"train.epochs": 1, "train.max_steps": 2, "train.batch_size": 4, "data.val_max_samples": 4,
              "train.checkpoint_every": 0, "train.validate_at_start": False, "data.max_shift": 0}  # fmt: skip
        return cls("tiny", "demo_small_fusion", _seed_range(seeds), tuple(ov.items()), _frozen(synth),
                   eval_stride=6, variant_stride=12, bf16_frames=2, batch_size=8)  # fmt: skip

    @classmethod
    def real(cls, root: str, seeds: int = 2) -> Settings:
        """The paper's preset (``paper_totalcapture_shards``) on a real TotalCapture root, unchanged."""
        return cls("data", "paper_totalcapture_shards", _seed_range(seeds), (), (), eval_stride=1,
                   variant_stride=4, bf16_frames=256, batch_size=16, data_root=str(root))  # fmt: skip

    @property
    def synthetic(self) -> bool:
        """True for the synthetic modes (``"quick"``, ``"tiny"``), False for ``"data"`` (a real
        TotalCapture root)."""
        return self.mode != "data"

    def to_dict(self) -> dict[str, Any]:
        """Every field as plain JSON values (passed through ``json`` once: tuples are lists, dict
        keys strings, anything else its ``str``); ``overrides`` and ``synth`` as dicts. The
        ``settings`` of :func:`build_report` and hashed by :meth:`key`; there is no ``from_dict``."""
        d = dataclasses.asdict(self)
        d["overrides"], d["synth"] = dict(self.overrides), _thaw(self.synth)
        return json.loads(json.dumps(d, default=str))

    def key(self, *parts: Any) -> str:
        """A short hash of these settings and ``parts`` (what a folder was made with)."""
        d = self.to_dict()
        d.pop("seeds")
        text = json.dumps([d, [str(p) for p in parts]], sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def _seed_range(n: int) -> tuple[int, ...]:
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise ArgumentError(f"seeds: expected an integer >= 1, got {n!r}")
    return tuple(range(int(n)))


def _frozen(d: Mapping[str, Any]) -> tuple[tuple[str, Any], ...]:
    return tuple((k, json.dumps(v, sort_keys=True)) for k, v in d.items())


def _thaw(t: tuple[tuple[str, Any], ...]) -> dict[str, Any]:
    out = {k: json.loads(v) for k, v in t}
    if isinstance(out.get("sequences"), dict):
        out["sequences"] = {int(k): v for k, v in out["sequences"].items()}
    return out


# ------------------------------------------------------------------------------------------------
# Training configurations ("arms") and report rows
# ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Arm:
    """One training configuration: ``overrides`` (dotted keys) on top of the settings."""

    key: str
    label: str
    overrides: tuple[tuple[str, Any], ...]


def _arm(key: str, label: str, **ov: Any) -> Arm:
    return Arm(key, label, tuple((k.replace("__", "."), v) for k, v in ov.items()))


_V = {"model__vision_only": True}
_F = {"model__vision_only": False}
_RS = {"data__random_shut_p": 0.2}
_NO_RS = {"data__random_shut_p": 0.0}
THETAS = (1.0, 2.0, 3.0, 5.0, 10.0, 100.0)

#: key -> Arm. ``vision`` (soft head, theta 3, Random Shut) is also Table 5's soft head and
#: Table 6's theta 3.
ARMS: dict[str, Arm] = {
    a.key: a
    for a in [
        _arm("vision", "vision-only, Random Shut", **_V, **_RS, model__head="soft", model__theta=3.0),
        _arm("vision_no_rs", "vision-only, no Random Shut", **_V, **_NO_RS),
        _arm("fusion", "fusion, Random Shut", **_F, **_RS, model__head="soft", model__theta=3.0),
        _arm("fusion_no_rs", "fusion, no Random Shut", **_F, **_NO_RS),
        _arm(
            "fusion_gt_err",
            "fusion, trained on GT root + measured hull error",
            **_F,
            **_RS,
            model__head="soft",
            model__theta=3.0,
            data__center_mode="gt_hull_error",
        ),  # fmt: skip
        _arm(
            "vision_pvh",
            "vision-only, probabilistic-visual-hull input",
            **_V,
            **_RS,
            model__head="soft",
            model__theta=3.0,
            data__volume="pvh",
            model__num_cameras=1,
        ),  # fmt: skip
        _arm("vision_hard", "vision-only, hard-argmax head", **_V, **_RS, model__head="hard"),
        _arm("vision_fc", "vision-only, FC head", **_V, **_RS, model__head="fc"),
        *[
            _arm(f"vision_theta{t:g}", f"vision-only, theta {t:g}", **_V, **_RS, model__theta=t)
            for t in THETAS
            if t != 3.0
        ],
    ]
}


def theta_arm(t: float) -> str:
    return "vision" if t == 3.0 else f"vision_theta{t:g}"


@dataclass(frozen=True)
class Row:
    """One line of the report. ``arm`` trains the weights, ``measure`` is a ``/``-separated path into
    each seed's result (``hull/stage2_tc21``, ``radius/0.5/stage2_tc21``...); ``paper`` the paper's mm (None:
    not in the paper). ``status`` rows (``run`` given) report a reason instead of numbers when their
    data is absent: ``run(context) -> {"status": ..., ...}``."""

    table: str
    key: str
    label: str
    arm: str | None = None
    measure: str = "hull/stage2_tc21"
    paper: float | None = None
    run: Callable[[dict[str, Any]], dict[str, Any]] | None = field(default=None, compare=False)


def _h36m_run(p: int) -> Callable[[dict[str, Any]], dict[str, Any]]:
    """The ``run`` of protocol ``p``'s Table 2 row (:func:`_h36m_row`, looked up when it runs)."""
    return lambda ctx: _h36m_row(ctx, p)


def _rows() -> list[Row]:
    h36m = {1: ("PA-MPJPE on S11", 13.4), 2: ("MPJPE on S9 + S11", 37.5)}
    rows = [
        *[
            Row(
                "Table 2",
                f"h36m_p{p}",
                f"Human3.6M protocol {p}: {what}, mean over actions",
                paper=paper,
                run=_h36m_run(p),
            )
            for p, (what, paper) in h36m.items()
        ],
        Row("Table 3", "t3_vision", "vision-only, Random Shut", "vision", paper=32.7),
        Row("Table 3", "t3_vision_no_rs", "vision-only, no Random Shut", "vision_no_rs"),
        Row("Table 3", "t3_fusion", "fusion, Random Shut", "fusion", paper=28.9),
        Row("Table 3", "t3_fusion_no_rs", "fusion, no Random Shut", "fusion_no_rs", paper=32.4),
    ]
    for arm in ("vision", "vision_no_rs", "fusion", "fusion_no_rs"):
        paper = {"fusion": (18.9, 34.5)}.get(arm, (None, None))
        for i, part in enumerate(("full", "partial")):
            rows.append(Row("Table 4", f"t4_{arm}_{part}", f"{ARMS[arm].label}: {part} frames", arm,
                            f"hull/stage2_{part}_tc21", paper[i]))  # fmt: skip
    rows += [Row("Table 5", "t5_hard", "hard-argmax head", "vision_hard", paper=39.7),
             Row("Table 5", "t5_soft", "soft-argmax head", "vision", paper=32.7),
             Row("Table 5", "t5_fc", "FC regression head", "vision_fc", paper=45.2)]  # fmt: skip
    paper6 = {1.0: 33.8, 2.0: 33.4, 3.0: 32.7, 5.0: 34.2, 10.0: 38.9, 100.0: 41.0}
    rows += [Row("Table 6", f"t6_theta{t:g}", f"theta {t:g}", theta_arm(t), paper=paper6[t]) for t in THETAS]
    rows.append(Row("Input", "pvh", "vision-only, probabilistic visual hull instead of the MCV", "vision_pvh"))
    for arm in ("vision", "fusion"):
        rows += [Row("Cameras shut", f"shut{n}_{arm}", f"{arm}: {n} camera(s) shut at test time", arm,
                     f"shut/{n}/stage2_tc21") for n in range(5)]  # fmt: skip
    rows += [Row("IMU at test time", f"imu_{v}", f"fusion: {lab}", "fusion", f"imu/{v}/stage2_tc21")
             for v, lab in _IMU_LABELS.items()]  # fmt: skip
    rows += [Row("Bone radius", f"radius{r:g}", f"fusion: bone radius x{r:g} (test time)", "fusion",
                 f"radius/{r:g}/stage2_tc21") for r in RADII]  # fmt: skip
    for arm in ("vision", "fusion"):
        rows += [Row("Grid centre", f"centre_{c}_{arm}", f"{arm}: {c} centring at test time", arm,
                     f"{c}/stage2_tc21") for c in ("hull", "gt")]  # fmt: skip
    # training-time centring (train as the test is centred?); chosen on validation, never the test. The
    # fusion arm trains on its preset's data.center_mode: hull (demo_small_fusion, --quick) or the GT
    # root (paper_totalcapture_shards, --data, as the paper)
    for arm, lab in (("fusion", "its preset's centre"), ("fusion_gt_err", "GT root + measured hull error")):
        tag = "hull" if arm == "fusion" else "gt_err"
        rows += [Row("Training centring", f"tc_{tag}_val", f"fusion trained on {lab}: validation (final weights)", arm,
                     "val/mpjpe_stage2"),
                 Row("Training centring", f"tc_{tag}_test", f"fusion trained on {lab}: test", arm)]  # fmt: skip
    for arm in ("vision", "fusion"):
        rows += [Row("bf16 vs fp32", f"bf16_{arm}_{m}", f"{arm}: {lab}", arm, f"bf16/{m}")
                 for m, lab in (("fp32_tc21", "MPJPE, fp32"), ("bf16_tc21", "MPJPE, bf16 autocast"),
                                ("mean_shift", "mean joint shift bf16 vs fp32 (mm)"),
                                ("max_shift", "largest joint shift bf16 vs fp32 (mm)"))]  # fmt: skip
    return rows


#: test-time IMU perturbations of the fusion model: key -> label
_IMU_LABELS = {"clean": "clean IMUs", "dropout30": "30 % of IMUs dropped per frame",
               "noise5": "orientation noise 5 deg per frame", "drift2": "heading drift 2 deg/s"}  # fmt: skip
#: test-time bone radius, in heatmap voxels
RADII = (0.5, 1.0, 2.0)

#: Every line of the report, in report order (:class:`Row`).
ROWS: list[Row] = _rows()


def register_row(row: Row, *, replace: bool = True) -> None:
    """Add ``row`` to :data:`ROWS` (replacing a row of the same key unless ``replace`` is False).
    :class:`ArgumentError` for an unknown arm or a row with neither an arm nor a ``run``."""
    idx = next((i for i, r in enumerate(ROWS) if r.key == row.key), None)
    if idx is not None and not replace:
        raise ArgumentError(f"register_row: a row {row.key!r} exists")
    if row.arm is not None and row.arm not in ARMS:
        raise ArgumentError(f"register_row: unknown arm {row.arm!r}; known: {', '.join(ARMS)}")
    if row.arm is None and row.run is None:
        raise ArgumentError(f"register_row: row {row.key!r} needs an arm (whose runs it reads) or a run")
    if idx is None:
        ROWS.append(row)
    else:
        ROWS[idx] = row


# ------------------------------------------------------------------------------------------------
# Data
# ------------------------------------------------------------------------------------------------

#: One folder per split: the shards keep the packed mattes and both centres, so every grid centring
#: (hull for training and the test, gt for the test-time variation) is made from the same folder.
_SHARD_JOBS = (("train", "train", "hull"), ("test", "test", "hull"))


def _convert_all(root: Path, shards: Path) -> None:
    from .data.convert import ConvertConfig, convert

    for name, split, centre in _SHARD_JOBS:
        convert(root, shards / name, ConvertConfig(center=centre), split=split, progress=False)


def _data_counts(shards: Path) -> dict[str, Any]:
    """Frames of the training and test shards; full and partial test frames (all and evaluated)."""
    from .data.shards import ShardDataset

    test = ShardDataset(shards / "test", split="test")
    part = np.asarray(test.column("partial"), dtype=bool)
    frames = np.asarray(test.column("frame"))
    return {"train_frames": len(ShardDataset(shards / "train", split="train")), "test_frames": int(part.size),
            "test_partial": int(part.sum()), "test_partial_share": float(part.mean()) if part.size else 0.0,
            "frames": frames, "partial": part}  # fmt: skip


def prepare_data(s: Settings, out: Path, seed: int, say: Callable[[str], None]) -> dict[str, Any]:
    """The shards of one seed (synthetic) or of the real root: ``{"shards": path, counts...}``."""
    where = out / "data" / (f"seed{seed}" if s.synthetic else "real")
    marker = where / "done.json"
    key = hashlib.sha256(
        json.dumps(
            [s.mode != "data", _thaw(s.synth), s.data_root, seed if s.synthetic else "real", _SHARD_JOBS],
            sort_keys=True,
        ).encode()
    ).hexdigest()[:16]  # the data only, not the training
    if marker.is_file() and json.loads(marker.read_text()).get("key") == key:
        rec = json.loads(marker.read_text())
    else:
        t0 = time.perf_counter()
        if s.synthetic:
            from .synth import generate

            if where.exists():
                shutil.rmtree(where)  # an interrupted or different generation: start it again
            say(f"  data seed {seed}: generating the synthetic studio")
            generate(where / "capture", seed=seed, progress=False, workers=1, **_thaw(s.synth))
            root = where / "capture"
        else:
            root = Path(str(s.data_root))
            say(f"  data: converting {root} (resumable)")
        _convert_all(root, where / "shards")
        c = _data_counts(where / "shards")
        rec = {"key": key, "root": str(root), "seconds": time.perf_counter() - t0,
               **{k: v for k, v in c.items() if k not in ("frames", "partial")}}  # fmt: skip
        atomic_write_json(marker, rec, indent=1)
    c = _data_counts(where / "shards")
    rec["evaluated_frames"] = int((c["frames"] % s.eval_stride == 0).sum())
    rec["evaluated_partial"] = int(c["partial"][c["frames"] % s.eval_stride == 0].sum())
    return {**rec, "shards": str(where / "shards")}


# ------------------------------------------------------------------------------------------------
# Training + evaluation of one arm and seed
# ------------------------------------------------------------------------------------------------


def _train_overrides(s: Settings, arm: Arm, seed: int, shards: Path) -> dict[str, Any]:
    ov = {"seed": seed, "data.train": str(shards / "train"), "data.val": str(shards / "train"),
          "data.train_sequences": "train", "data.val_sequences": "val", "data.test_center_mode": "hull",
          "train.progress": False}  # fmt: skip
    ov.update(dict(s.overrides))
    ov.update(dict(arm.overrides))
    return ov


def _run_folder(s: Settings, out: Path, arm: Arm, seed: int, shards: Path) -> tuple[Path, str]:
    """The run's folder and settings key (the overrides and the resolved config a resume compares,
    :func:`deepfuse.train.config_key`); a folder made with other settings is cleared."""
    from .train import config_key

    ov = _train_overrides(s, arm, seed, shards)
    key = s.key("run", arm.key, seed, sorted(ov.items()), config_key(s.preset, ov))
    return keyed_folder(out / "runs" / arm.key / f"seed{seed}", key), key


def run_arm(s: Settings, out: Path, arm: Arm, seed: int, data: Mapping[str, Any], say: Callable[[str], None],
            groups: Sequence[str] = ()) -> dict[str, Any]:  # fmt: skip
    """Train (resuming) and evaluate one arm for one seed (``result.json`` marks it finished), then
    the test-time variation ``groups`` it is asked for (each cached on its own)."""
    from .train import train

    shards = Path(data["shards"])
    run, key = _run_folder(s, out, arm, seed, shards)
    done = run / "result.json"
    rec = json.loads(done.read_text()) if done.is_file() else None
    if rec is not None and rec.get("key") == key:
        say(f"  {arm.key} seed {seed}: finished before, skipped")
    else:
        say(f"  {arm.key} seed {seed}: training ({s.preset})")
        t0 = time.perf_counter()
        summ = train(s.preset, overrides=_train_overrides(s, arm, seed, shards), out_dir=run / "train",
                     resume="auto", progress=False, log=lambda m: log.info("%s seed %d: %s", arm.key, seed, m))  # fmt: skip
        t_train = time.perf_counter() - t0
        weights, kind = (summ["best_weights"], "best") if summ.get("best_weights") else (summ["weights"], "final")
        t0 = time.perf_counter()
        res = evaluate_arm(s, run, Path(weights), shards)
        rec = {"key": key, "arm": arm.key, "seed": seed, "weights": str(Path(weights).resolve().relative_to(out.resolve())),
               "weights_kind": kind, "train_seconds": t_train, "eval_seconds": time.perf_counter() - t0,
               "steps": summ.get("global_step"), "val": summ.get("val"), "result": res}  # fmt: skip
        atomic_write_json(done, rec, indent=1, default=float)
    if groups:
        v = run_variants(s, run, out / rec["weights"], rec["key"], shards, groups, seed)
        rec = {**rec, "result": {**rec["result"], **v["results"]}, "variant_seconds": v["seconds"]}
    return rec


def _numbers(res: Any) -> dict[str, float | None]:
    """``{stage}_{tc21,tc16}`` and ``{stage}_{full,partial}_tc21`` MPJPE (mm) of an evaluation, for
    stage 1, stage 2 and the grid-centre baseline, plus the frame counts."""
    out: dict[str, Any] = {}
    for st in ("stage1", "stage2", "grid_centre"):
        for js in ("tc21", "tc16"):
            row = res.get(st, js)
            out[f"{st}_{js}"] = None if row is None else row.value
        groups = res.groups("partial", st, "tc21")
        for part in ("full", "partial"):
            row = groups.get(part)
            out[f"{st}_{part}_tc21"] = None if row is None else row.value
            if st == "stage2":
                out[f"frames_{part}"] = 0 if row is None else row.count
    return out


class _Net:
    """Wrappers of a trained network for the test-time variations (built lazily: torch)."""

    @staticmethod
    def wrap(net: Any, *, bf16: bool = False, dropout: float = 0.0, seed: int = 0) -> Any:
        """``net`` at a fixed precision (bf16 autocast, or fp32 even where autocast is on), with
        each IMU's bone direction zeroed (= missing) with probability ``dropout`` per frame."""
        import torch

        class Wrapped(torch.nn.Module):
            def __init__(self) -> None:
                super().__init__()
                self.net = net
                self.gen = torch.Generator().manual_seed(int(seed))

            @property
            def config(self) -> Any:
                return self.net.config

            def forward(self, mcv: Any, bone_dirs: Any = None) -> Any:
                if dropout and bone_dirs is not None:
                    keep = torch.rand(tuple(bone_dirs.shape[:2]), generator=self.gen) >= dropout
                    bone_dirs = bone_dirs * keep.to(bone_dirs)[..., None]
                with torch.autocast(device_type=mcv.device.type, dtype=torch.bfloat16, enabled=bool(bf16)):
                    return self.net(mcv, bone_dirs)

        return Wrapped().eval()

    @staticmethod
    def loaded(base: Any, label: str, **kw: Any) -> Any:
        from .inference import LoadedModel

        return LoadedModel(_Net.wrap(base.model, **kw), base.spec, label, base.path, base.extra)

    @staticmethod
    def radius(base: Any, factor: float) -> Any:
        from .inference import LoadedModel

        net = copy.deepcopy(base.model)
        net.config.bone_radius = float(factor) * net.config.heatmap_voxel_size
        return LoadedModel(_Net.wrap(net), base.spec, f"radius{factor:g}", base.path, base.extra)


class _ImuPerturbed:
    """An evaluation source whose samples' IMU bone orientations are perturbed: ``noise5`` (a
    world-frame rotation per frame and IMU, 5 deg RMS) or ``drift2`` (a heading rotation about +z
    growing by 2 deg per second of the sequence, 60 Hz frames). Deterministic from ``seed``."""

    def __init__(self, src: Any, kind: str, seed: int) -> None:
        self.src, self.kind, self.seed = src, kind, int(seed)
        self.info, self.num_cameras, self.path = src.info, src.num_cameras, src.path

    def _perturb(self, x: Any) -> Any:
        import zlib

        from . import quat

        q = np.asarray(x.bone_quats, dtype=np.float64)
        if self.kind == "noise5":
            rng = np.random.default_rng([self.seed, int(x.subject), zlib.crc32(str(x.sequence).encode()), int(x.frame)])
            rv = rng.normal(0.0, math.radians(5.0) / math.sqrt(3.0), (q.shape[0], 3))
            angle = np.linalg.norm(rv, axis=-1)
            d = quat.from_axis_angle(rv / np.maximum(angle, 1e-12)[:, None], angle)
        else:
            d = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), math.radians(2.0) * int(x.frame) / 60.0)
            d = np.broadcast_to(d, q.shape)
        return x.replace(bone_quats=quat.normalize(quat.multiply(d, q)))

    def __iter__(self) -> Any:
        for samples, mode in self.src:
            yield [self._perturb(x) for x in samples], mode

    def feedback(self, mode: str, roots: np.ndarray) -> None:
        self.src.feedback(mode, roots)


def _collect(models: Sequence[Any], path: Path, sel: Any, wrap: Callable[[Any], Any] | None = None,
             subsets: Any = None, center: str | None = None) -> tuple[Any, Any]:  # fmt: skip
    """(Predictions, Results) of ``models`` on one shard folder (``wrap``: a source wrapper;
    ``center``: the grid centring, default the folder's, hull)."""
    from .evaluation import collect_predictions, open_source, score

    src = open_source(path, sel, models, [center] if center else [])
    preds = collect_predictions(models, [wrap(src) if wrap else src], camera_subsets=subsets)
    return preds, score(preds, stride=sel.stride)


def _shut_subsets(k: int) -> dict[str, Any]:
    """``{"n": camera numbers left on}`` for n = 0..4 cameras shut, spread around the studio (8
    cameras: 1, then 5, 3, 7)."""
    order = list(dict.fromkeys([0, k // 2, k // 4, k // 2 + k // 4, *range(k)]))
    return {str(n): [c + 1 for c in range(k) if c not in order[:n]] for n in range(min(5, k))}


def _bf16(base: Any, shards: Path, sel: Any) -> dict[str, float]:
    """MPJPE in fp32 and under bf16 autocast, and the joint shift between them (mm), same frames."""
    from .metrics import mpjpe

    p32, r32 = _collect([_Net.loaded(base, "fp32")], shards / "test", sel)
    p16, r16 = _collect([_Net.loaded(base, "bf16", bf16=True)], shards / "test", sel)
    shift = mpjpe(np.concatenate(p16.pred["stage2"]), np.concatenate(p32.pred["stage2"]))  # finite: scored
    return {"fp32_tc21": r32.value("stage2", "tc21"), "bf16_tc21": r16.value("stage2", "tc21"),
            "mean_shift": float(shift.mean()), "max_shift": float(shift.max()), "frames": int(shift.shape[0])}  # fmt: skip


def _v_gt(s: Settings, base: Any, shards: Path, sel: Any, seed: int) -> dict[str, Any]:
    """Ground-truth (root joint) centring at test time, on the frames of the main evaluation."""
    fp32 = _Net.loaded(base, base.label)
    return _numbers(_collect([fp32], shards / "test", dataclasses.replace(sel, stride=s.eval_stride), center="gt")[1])


def _v_shut(s: Settings, base: Any, shards: Path, sel: Any, seed: int) -> dict[str, Any]:
    """0-4 cameras shut (their channels zeroed) at test time."""
    subsets = _shut_subsets(base.spec.num_cameras)
    _, res = _collect([_Net.loaded(base, base.label)], shards / "test", sel, subsets=subsets)
    return {n: {"stage2_tc21": r.value} for n, r in res.groups("camera_subset", "stage2", "tc21").items()}


def _v_imu(s: Settings, base: Any, shards: Path, sel: Any, seed: int) -> dict[str, Any]:
    """Clean IMUs, 30 % dropped per frame, 5 deg RMS orientation noise, 2 deg/s heading drift."""
    fp32, hull = _Net.loaded(base, base.label), shards / "test"
    out = {"clean": _collect([fp32], hull, sel)[1],
           "dropout30": _collect([_Net.loaded(base, base.label, dropout=0.3, seed=seed)], hull, sel)[1]}  # fmt: skip
    for kind in ("noise5", "drift2"):
        out[kind] = _collect([fp32], hull, sel, functools.partial(_ImuPerturbed, kind=kind, seed=seed))[1]
    return {k: _numbers(r) for k, r in out.items()}


def _v_radius(s: Settings, base: Any, shards: Path, sel: Any, seed: int) -> dict[str, Any]:
    """The IMU-bone layer's radius changed at test time (x0.5, x1, x2 one heatmap voxel)."""
    return {f"{f:g}": _numbers(_collect([_Net.radius(base, f)], shards / "test", sel)[1]) for f in RADII}


def _v_bf16(s: Settings, base: Any, shards: Path, sel: Any, seed: int) -> dict[str, Any]:
    return _bf16(base, shards, dataclasses.replace(sel, max_frames=s.bf16_frames))


#: test-time variation group -> (function, needs IMUs)
VARIANTS: dict[str, tuple[Callable[..., dict[str, Any]], bool]] = {
    "gt": (_v_gt, False), "shut": (_v_shut, False), "imu": (_v_imu, True), "radius": (_v_radius, True),
    "bf16": (_v_bf16, False),
}  # fmt: skip


def evaluate_arm(s: Settings, run: Path, weights: Path, shards: Path) -> dict[str, Any]:
    """The test split (hull centring, fp32) of one run's weights. The evaluation's files go to
    ``run/eval_hull/`` (metrics.json, .csv, report.md, predictions.npz)."""
    from .evaluation import evaluate_weights
    from .inference import load_model

    base = load_model(weights, device=None)
    rep = evaluate_weights(_Net.loaded(base, base.label), shards / "test", out_dir=run / "eval_hull",
                           split="test", stride=s.eval_stride, batch_size=s.batch_size, plots=False)  # fmt: skip
    return {"hull": _numbers(rep.results), "frames": rep.num_frames}


def run_variants(s: Settings, run: Path, weights: Path, key: str, shards: Path, groups: Sequence[str],
                 seed: int) -> dict[str, Any]:  # fmt: skip
    """The test-time variation ``groups`` of a finished run; each is kept in ``run/variants/<group>.json``
    and skipped when there. Returns ``{"results": {group: ...}, "seconds": {group: s}}``."""
    from .evaluation import Selection
    from .inference import load_model

    res, sec, base = {}, {}, None
    sel = Selection(split="test", stride=s.variant_stride, batch_size=s.batch_size)
    for g in groups:
        path = run / "variants" / f"{g}.json"
        if path.is_file() and json.loads(path.read_text()).get("key") == key:
            got = json.loads(path.read_text())
        else:
            base = base or load_model(weights, device=None)
            if VARIANTS[g][1] and base.config.vision_only:
                continue
            t0 = time.perf_counter()
            got = {"key": key, "value": VARIANTS[g][0](s, base, shards, sel, seed)}
            got["seconds"] = time.perf_counter() - t0
            atomic_write_json(path, got, indent=1, default=float)
        res[g], sec[g] = got["value"], got["seconds"]
    return {"results": res, "seconds": sec}


# ------------------------------------------------------------------------------------------------
# Table 2: Human3.6M, protocols 1 and 2 (deepfuse.demo_h36m's stages)
# ------------------------------------------------------------------------------------------------

#: sizes of the synthetic Human3.6M part per mode (:meth:`deepfuse.demo_h36m.H36MDemoSettings.replace`):
#: S1 (trains both protocols), S9 (trains protocol 1, tested in 2), S11 (tested in both); one test
#: frame (frame 0) per trial, since test frames are every 64th
H36M_SIZES: dict[str, dict[str, Any]] = {
    "quick": {"subjects": (1, 9, 11), "actions": ("Directions", "Photo", "Walking"), "frames": 24, "epochs": 4,
              "max_steps": 30, "batch_size": 4},
    "tiny": {"subjects": (1, 9, 11), "actions": ("Directions", "Walking"), "frames": 24, "max_steps": 2,
             "batch_size": 2},
}  # fmt: skip


def _h36m_synth_settings(s: Settings, seed: int) -> Any:
    from .demo_h36m import H36MDemoSettings

    return H36MDemoSettings(quick=True, seed=seed).replace(**H36M_SIZES[s.mode])


def prepare_h36m(s: Settings, out: Path, seed: int, root: str | None, say: Callable[[str], None]) -> dict[str, Any]:
    """Human3.6M shards: of the archive ``root`` (converted once into ``OUT/data/h36m/``), else of
    seed ``seed``'s synthetic archive (``OUT/data/h36m_seed<k>/``). ``{"shards", "frames", ...}``."""
    from .demo_h36m import convert_archive, synth_archive

    synth = root is None
    hs = _h36m_synth_settings(s, seed) if synth else None
    desc = [hs.subjects, hs.actions, hs.frames, hs.render_scale, seed] if hs else str(Path(str(root)).resolve())
    where = out / "data" / (f"h36m_seed{seed}" if synth else "h36m")
    key = hashlib.sha256(json.dumps(["h36m", desc], sort_keys=True).encode()).hexdigest()[:16]
    marker = where / "done.json"
    if marker.is_file() and json.loads(marker.read_text()).get("key") == key:
        return {**json.loads(marker.read_text()), "shards": str(where / "shards")}
    t0 = time.perf_counter()
    if hs is not None:  # synthetic
        if where.exists():
            shutil.rmtree(where)  # an interrupted or different generation: start it again
        say(f"  Human3.6M data seed {seed}: generating the synthetic archive")
        synth_archive(where / "archive", hs)
    else:
        say(f"  Human3.6M data: converting {root} (resumable)")
    conv = convert_archive(where / "archive" if synth else Path(str(root)), where / "shards")
    rec = {"key": key, "root": "synthetic" if synth else str(root), "frames": conv["frames"],
           "trials": conv["trials"], "seconds": time.perf_counter() - t0}  # fmt: skip
    atomic_write_json(marker, rec, indent=1)
    return {**rec, "shards": str(where / "shards")}


def _h36m_overrides(s: Settings, seed: int, shards: Path, synth: bool) -> dict[str, Any]:
    """Synthetic: the demo's short run (small network; the rate decays only after the last
    epoch); a real root: the paper preset unchanged (only the seed and the shard folder)."""
    from .demo_h36m import small_overrides

    if synth:
        hs = _h36m_synth_settings(s, seed)
        return {**small_overrides(hs, shards), "optim.lr_step_epochs": hs.epochs, "train.log_every": 1000}
    return {"seed": seed, "data.train": str(shards), "data.val": str(shards), "train.progress": False}


def run_h36m(s: Settings, out: Path, p: int, seed: int, data: Mapping[str, Any], synth: bool,
             say: Callable[[str], None]) -> dict[str, Any]:  # fmt: skip
    """Train preset ``paper_h36m_p{p}`` (resuming) and evaluate protocol ``p`` in
    ``OUT/runs/h36m_p<p>/seed<k>/``; ``result.json`` (written last) marks it finished."""
    from .demo_h36m import evaluate_protocol, train_protocol

    shards = Path(data["shards"])
    ov = _h36m_overrides(s, seed, shards, synth)
    from .train import config_key

    text = json.dumps(["h36m", p, seed, data["key"], sorted(ov.items()), s.batch_size,
                       config_key(f"paper_h36m_p{p}", ov)], default=str)  # fmt: skip
    key = hashlib.sha256(text.encode()).hexdigest()[:16]  # the Human3.6M part only, not the TotalCapture settings
    run = keyed_folder(out / "runs" / f"h36m_p{p}" / f"seed{seed}", key)
    done = run / "result.json"
    rec = json.loads(done.read_text()) if done.is_file() else None
    if rec is not None and rec.get("key") == key:
        say(f"  h36m_p{p} seed {seed}: finished before, skipped")
        return rec
    say(f"  h36m_p{p} seed {seed}: training (paper_h36m_p{p}{', small network' if synth else ''})")
    t0 = time.perf_counter()
    summ = train_protocol(p, run / "train", ov, log=lambda m: log.info("h36m_p%d seed %d: %s", p, seed, m))
    t_train = time.perf_counter() - t0
    weights, kind = (summ["best_weights"], "best") if summ.get("best_weights") else (summ["weights"], "final")
    t0 = time.perf_counter()
    rep = evaluate_protocol(Path(weights), shards, p, out_dir=run / "eval", batch_size=s.batch_size)
    table = rep.protocols["stage2"][f"p{p}/h36m17"].to_dict()
    rec = {"key": key, "protocol": p, "seed": seed, "weights": str(Path(weights).resolve().relative_to(out.resolve())),
           "weights_kind": kind, "train_seconds": t_train, "eval_seconds": time.perf_counter() - t0,
           "steps": summ.get("global_step"), "val": summ.get("val"), "preset": f"paper_h36m_p{p}",
           "config": {k: v for k, v in ov.items() if not k.startswith("data.") and k != "seed"}, "table": table}  # fmt: skip
    atomic_write_json(done, rec, indent=1, default=float)
    return rec


def _h36m_part(s: Settings, out: Path, root: str | None, say: Callable[[str], None],
               after: Callable[[dict[str, Any]], Any]) -> dict[str, Any]:  # fmt: skip
    """Every (protocol, seed) of Table 2: ``{"runs": {p: {seed: rec}}, "data": {...}, "source"}``,
    or ``{"status": "not run: ..."}`` where nothing can run. ``after(part so far)`` follows each run."""
    synth = root is None
    if synth and not s.synthetic:
        return {"status": "not run: needs a Human3.6M archive (pass --h36m ROOT)"}
    if synth:
        from .errors import FormatError
        from .synth.h36m import find_calibration_dir

        try:
            find_calibration_dir()
        except FormatError as e:
            return {"status": f"not run: the synthetic archive needs the real calibration ({e})"}
    part: dict[str, Any] = {"runs": {1: {}, 2: {}}, "data": {}, "source": "synthetic" if synth else str(root)}
    data = None
    for seed in s.seeds:
        if synth or data is None:
            data = prepare_h36m(s, out, seed, root, say)
            part["data"][f"seed{seed}" if synth else "real"] = {k: v for k, v in data.items() if k != "shards"}
        for p in (1, 2):
            part["runs"][p][seed] = run_h36m(s, out, p, seed, data, synth, say)
            after(part)
    return part


def _h36m_row(ctx: Mapping[str, Any], p: int) -> dict[str, Any]:
    """A Table 2 row: protocol ``p``'s mean over actions (stage 2, 17 joints) per seed, aggregated."""
    part = ctx.get("h36m") or {"status": "not run"}
    recs = [part["runs"][p][k] for k in sorted(part.get("runs", {}).get(p, {}))]
    if not recs:
        return {"status": part.get("status", "not run")}
    vals = [r["table"]["mean_of_actions"] for r in recs]
    return {"status": "run", "measure": f"stage2 p{p}/h36m17 mean of actions", **_seed_stats(recs, vals),
            "seconds": float(sum(r["train_seconds"] + r["eval_seconds"] for r in recs)),
            "config": {"preset": recs[0]["preset"], **recs[0]["config"]}}  # fmt: skip


def _h36m_actions(part: Mapping[str, Any]) -> dict[str, Any]:
    """Per protocol: per action the mean, spread and per-seed values over seeds, and the frames."""
    from .skeleton import H36M_ACTIONS

    out: dict[str, Any] = {}
    for p, runs in part.get("runs", {}).items():
        recs = [runs[k] for k in sorted(runs)]
        if not recs:
            continue
        acts = {}
        for a in H36M_ACTIONS:
            got = [(r["seed"], r["table"]["actions"][a]) for r in recs if a in r["table"]["actions"]]
            if got:
                v = [float(x["value"]) for _, x in got]
                acts[a] = {"mean": float(np.mean(v)), "spread": float(np.ptp(v)), "seeds": [k for k, _ in got],
                           "per_seed": v, "frames": [int(x["count"]) for _, x in got]}  # fmt: skip
        t = recs[0]["table"]
        out[f"p{p}"] = {"protocol": int(p), "metric": t["metric"], "subjects": t["subjects"], "actions": acts,
                        "root_relative": t["root_relative"], "exclude_damaged": t["exclude_damaged"]}  # fmt: skip
    return out


# ------------------------------------------------------------------------------------------------
# Report
# ------------------------------------------------------------------------------------------------


def _dig(d: Any, path: str) -> Any:
    for part in path.split("/"):
        if not isinstance(d, Mapping) or part not in d:
            return None
        d = d[part]
    return d


def _row_seconds(row: Row, recs: Sequence[Mapping[str, Any]]) -> float:
    """Wall time behind a row: training + test evaluation for a table row, the variation's own
    evaluation for a test-time row (summed over seeds)."""
    head = row.measure.split("/")[0]
    if head in ("hull", "val"):
        return float(sum(r["train_seconds"] + r["eval_seconds"] for r in recs))
    return float(sum((r.get("variant_seconds") or {}).get(head, 0.0) for r in recs))


def _aggregate(row: Row, runs: Mapping[str, Mapping[int, Mapping[str, Any]]], ctx: dict[str, Any]) -> dict[str, Any]:
    """One report row: per-seed values, mean, spread (max - min), std, weights, wall time, config."""
    base = {"table": row.table, "key": row.key, "label": row.label, "paper": row.paper, "arm": row.arm}
    if row.run is not None:
        return {**base, **row.run(ctx)}
    assert row.arm is not None  # a row without ``run`` reads an arm's runs (register_row)
    recs = [runs[row.arm][k] for k in sorted(runs.get(row.arm, {}))]
    # "val/..." reads the run's own validation (a training output), anything else its test results
    vals = [_dig(r, row.measure if row.measure.startswith("val/") else "result/" + row.measure) for r in recs]
    st = _seed_stats(recs, vals)
    return {**base, "status": "run" if st["mean"] is not None else "no value", "measure": row.measure, **st,
            "seconds": _row_seconds(row, recs), "config": dict(ARMS[row.arm].overrides)}  # fmt: skip


def _seed_stats(recs: Sequence[Mapping[str, Any]], vals: Sequence[Any]) -> dict[str, Any]:
    """Per-seed values (mm) of one row and their mean, spread (max - min), std; weights and steps."""
    ok = [float(v) for v in vals if v is not None and math.isfinite(float(v))]
    return {"seeds": [r["seed"] for r in recs], "per_seed": list(vals),
            "mean": float(np.mean(ok)) if ok else None, "spread": float(np.ptp(ok)) if ok else None,
            "std": float(np.std(ok, ddof=1)) if len(ok) > 1 else None,
            "weights": sorted({r["weights_kind"] for r in recs}), "weights_files": [r["weights"] for r in recs],
            "steps": [r.get("steps") for r in recs]}  # fmt: skip


def _less(rows: Mapping[str, Mapping[str, Any]], a: str, b: str) -> dict[str, Any] | None:
    """Is row ``a`` below row ``b``, and by more than the larger seed spread of the two?"""
    ra, rb = rows.get(a), rows.get(b)
    if not ra or not rb or ra.get("mean") is None or rb.get("mean") is None:
        return None
    diff = rb["mean"] - ra["mean"]
    spread = max(ra["spread"] or 0.0, rb["spread"] or 0.0)
    seeds = min(len(ra["seeds"]), len(rb["seeds"]))
    beyond = abs(diff) > spread if seeds > 1 else None  # one seed: no spread to compare with
    return {"a": a, "b": b, "diff": diff, "spread": spread, "holds": diff > 0, "beyond_spread": beyond, "seeds": seeds}


#: the paper's orderings: (claim, [(lower row, higher row), ...])
ORDERINGS: tuple[tuple[str, tuple[tuple[str, str], ...]], ...] = (
    ("fusion < vision-only (Table 3)", (("t3_fusion", "t3_vision"),)),
    ("Random Shut helps (Table 3, fusion)", (("t3_fusion", "t3_fusion_no_rs"),)),
    ("Random Shut helps partial frames (Table 4)", (("t4_fusion_partial", "t4_fusion_no_rs_partial"),
                                                    ("t4_vision_partial", "t4_vision_no_rs_partial"))),
    ("full frames < partial frames (Table 4)", (("t4_fusion_full", "t4_fusion_partial"),)),
    ("soft < hard < FC (Table 5)", (("t5_soft", "t5_hard"), ("t5_hard", "t5_fc"))),
    ("theta curve: down from 1 to 3, up from 3 to 100 (Table 6)",
     (("t6_theta2", "t6_theta1"), ("t6_theta3", "t6_theta2"), ("t6_theta3", "t6_theta5"),
      ("t6_theta5", "t6_theta10"), ("t6_theta10", "t6_theta100"))),
)  # fmt: skip

#: beyond-the-paper comparisons (lower, higher as expected)
COMPARISONS: tuple[tuple[str, str], ...] = (
    ("shut0_vision", "shut4_vision"), ("shut0_fusion", "shut4_fusion"), ("shut4_fusion", "shut4_vision"),
    ("imu_clean", "imu_dropout30"), ("imu_clean", "imu_noise5"), ("imu_clean", "imu_drift2"),
    ("centre_gt_vision", "centre_hull_vision"), ("centre_gt_fusion", "centre_hull_fusion"),
    ("radius1", "radius0.5"), ("radius1", "radius2"), ("tc_hull_val", "tc_gt_err_val"),
    ("tc_hull_test", "tc_gt_err_test"), ("t3_vision", "pvh"),
)  # fmt: skip


def _orderings(rows: Mapping[str, Mapping[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for claim, pairs in ORDERINGS:
        checks = [c for c in (_less(rows, a, b) for a, b in pairs) if c is not None]
        if not checks:
            continue
        beyond = (
            None
            if any(c["beyond_spread"] is None for c in checks)
            else all(c["holds"] and c["beyond_spread"] for c in checks)
        )
        out.append({"claim": claim, "checks": checks, "reproduced": all(c["holds"] for c in checks),
                    "beyond_spread": beyond})  # fmt: skip
    return out


def build_report(s: Settings, rows: Sequence[Row], runs: Mapping[str, Any], data: Mapping[int, Any],
                 ctx: dict[str, Any], seconds: float) -> dict[str, Any]:  # fmt: skip
    """The report.json content."""
    from .demo import _machine

    agg = [_aggregate(r, runs, ctx) for r in rows]
    by_key = {r["key"]: r for r in agg}
    comps = [c for c in (_less(by_key, a, b) for a, b in COMPARISONS) if c is not None]
    for t in ("Table 3", "Table 5", "Table 6"):
        keys = [r["key"] for r in agg if r["table"] == t and r.get("mean") is not None]
        comps += [c for c in (_less(by_key, a, b) for i, a in enumerate(keys) for b in keys[i + 1 :]) if c]
    part = ctx.get("h36m") or {}
    h36m = None
    if any(r.table == "Table 2" for r in rows):
        h36m = {"source": part.get("source"), "status": part.get("status", "run"), "data": part.get("data", {}),
                "protocols": _h36m_actions(part)}  # fmt: skip
    return {"settings": s.to_dict(), "machine": _machine(), "seconds": seconds, "data": {str(k): v for k, v in data.items()},
            "h36m": h36m, "rows": agg, "orderings": _orderings(by_key), "comparisons": comps,
            "precision": "fp32 (autocast off) for every row except the bf16 rows",
            "centring": "hull at test time (the gt rows say otherwise); training grids centred on the hull too (data.center_mode), with continuous yaw and whole-voxel shifts",
            "metric": "stage-2 MPJPE, mm, 21 TotalCapture joints, test split (seen and unseen subjects)"}  # fmt: skip


def _mm(v: Any) -> str:
    return "-" if v is None or not math.isfinite(float(v)) else f"{float(v):.1f}"


def _fmt_s(s: float) -> str:
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.1f} min"


def _ordinal(n: int) -> str:
    return "every" if n == 1 else "every " + {2: "2nd", 3: "3rd"}.get(int(n), f"{int(n)}th")


def _spread_cell(spread: Any, per_seed: Sequence[Any]) -> str:
    """A spread for the tables: ``-`` unless at least two seeds gave a value (one seed has none)."""
    values = [v for v in per_seed if v is not None and math.isfinite(float(v))]
    return _mm(spread) if len(values) > 1 else "-"


def _md_rows(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    head = "| row | paper | ours: mean | spread (max-min) | per seed | weights | wall | config |"
    out = [head, "|---|---:|---:|---:|---|---|---:|---|"]
    for r in rows:
        if "mean" not in r:
            out.append(f"| {r['label']} | {_mm(r.get('paper'))} | {r['status']} | | | | | |")
            continue
        cfg = ", ".join(f"{k}={json.dumps(v)}" for k, v in r["config"].items())
        seeds = ", ".join(f"s{k}: {_mm(v)}" for k, v in zip(r["seeds"], r["per_seed"]))
        out.append(f"| {r['label']} | {_mm(r['paper'])} | {_mm(r['mean'])} | {_spread_cell(r['spread'], r['per_seed'])} | "
                   f"{seeds} | {'/'.join(r['weights'])} | {_fmt_s(r['seconds'])} | {cfg} |")  # fmt: skip
    return out


def _md_checks(rep: Mapping[str, Any]) -> list[str]:
    """The orderings and differences sections; each left out when the rows run give it nothing
    to compare (e.g. Table 2 alone)."""
    lines: list[str] = []
    if rep["orderings"]:
        lines += ["## The paper's orderings", "",
                  "A check `a < b` holds when the seed mean of `a` is below that of `b`; it is beyond the seed spread "
                  "when the gap exceeds the larger max-min spread of the two rows.", ""]  # fmt: skip
    for o in rep["orderings"]:
        verdict = "reproduced" if o["reproduced"] else "not reproduced"
        if o["beyond_spread"] is None:
            verdict += " (one seed: no spread to compare with)"
        elif o["reproduced"]:
            verdict += ", beyond the seed spread" if o["beyond_spread"] else ", but within the seed spread"
        parts = "; ".join(f"{c['a']} < {c['b']}: gap {c['diff']:+.1f} mm"
                          + (f" vs spread {c['spread']:.1f}" if c["seeds"] > 1 else "") for c in o["checks"])  # fmt: skip
        lines.append(f"- **{o['claim']}**: {verdict} ({parts})")
    if not rep["comparisons"]:
        return lines
    lines += ["", "## Differences against the seed spread", "",
              "Beyond-the-paper pairs (expected lower first), then every pair of rows within Tables 3, 5 and 6.", "",
              "| a | b | b - a (mm) | seed spread (mm) | a < b | beyond spread |",
              "|---|---|---:|---:|---|---|"]  # fmt: skip
    for c in rep["comparisons"]:
        beyond = {True: "yes", False: "no", None: "n/a (one seed)"}[c["beyond_spread"]]
        spread = f"{c['spread']:.1f}" if c["seeds"] > 1 else "-"
        lines.append(f"| {c['a']} | {c['b']} | {c['diff']:+.1f} | {spread} | {'yes' if c['holds'] else 'no'} | "
                     f"{beyond} |")  # fmt: skip
    return lines


def _md_data(rep: Mapping[str, Any]) -> list[str]:
    if not rep["data"]:
        return []  # no TotalCapture row selected
    lines = ["## Data", "", "| data | training frames | test frames | partial test frames | evaluated (partial) | made in |",
             "|---|---:|---:|---:|---:|---:|"]  # fmt: skip
    for k, d in rep["data"].items():
        lines.append(f"| {k} | {d['train_frames']} | {d['test_frames']} | {d['test_partial']} "
                     f"({100 * d['test_partial_share']:.0f} %) | {d['evaluated_frames']} ({d['evaluated_partial']}) | "
                     f"{_fmt_s(d.get('seconds', 0.0))} |")  # fmt: skip
    return lines + ["", "Partial: some joint projects outside some camera's image (or lies behind it).", ""]


def _md_h36m(h: Mapping[str, Any]) -> list[str]:
    """Table 2's data and per-action table (mean over seeds, stage 2, 17 joints)."""
    protos = h.get("protocols") or {}
    if not protos:
        return []
    src = "the synthetic Human3.6M archive (a new one per seed; the studio's motion, not the actions')" if (
        h["source"] == "synthetic") else f"the Human3.6M archive `{h['source']}`"  # fmt: skip
    lines = [f"Human3.6M: {src}, converted with the protocols' frames (every 5th of training subjects, every 64th of "
             "test subjects); each protocol trains its own model (preset `paper_h36m_p1` / `paper_h36m_p2`, vision-only, "
             "4 cameras, 17 joints) and is tested on its test subjects, damaged S9 trials included, absolute world "
             "positions. The paper gives only the averages here (13.4 / 37.5 mm); its per-action figures are not "
             "listed in docs/, so the paper column of the per-action table is empty.", "",
             "| data | frames | trials | made in |", "|---|---:|---:|---:|"]  # fmt: skip
    for k, d in h.get("data", {}).items():
        lines.append(f"| {k} | {d['frames']} | {d['trials']} | {_fmt_s(d.get('seconds', 0.0))} |")
    cols = [protos[k] for k in sorted(protos)]
    head = " | ".join(f"P{c['protocol']} {c['metric'].replace('_', '-').upper()} ({' + '.join(c['subjects'])}): "
                      "mean | spread | per seed" for c in cols)  # fmt: skip
    lines += ["", f"| action | paper | {head} |", "|---|---:|" + "---:|---:|---|" * len(cols)]
    from .skeleton import H36M_ACTIONS

    for a in H36M_ACTIONS:
        if not any(a in c["actions"] for c in cols):
            continue
        cells = []
        for c in cols:
            v = c["actions"].get(a)
            cells += ["-", "-", "-"] if v is None else [_mm(v["mean"]), _spread_cell(v["spread"], v["per_seed"]),
                                                         ", ".join(f"s{k}: {_mm(x)}" for k, x in zip(v["seeds"], v["per_seed"]))]  # fmt: skip
        lines.append(f"| {a} | - | " + " | ".join(cells) + " |")
    return lines + ["", "Each action pools its test frames (both sub-actions; both subjects in protocol 2); spread = "
                        "max - min over seeds.", ""]  # fmt: skip


def format_report(rep: Mapping[str, Any]) -> str:
    """report.md from the report.json content."""
    s = rep["settings"]
    intro = {"quick": "reduced run on the synthetic studio (small model, few steps): orderings on synthetic data, "
                      "not the paper's numbers", "tiny": "smoke run (the numbers mean nothing)",
             "data": "the paper's preset on a TotalCapture root"}[s["mode"]]  # fmt: skip
    status = "" if rep.get("complete", True) else " -- IN PROGRESS (rows so far; some seeds missing)"
    # what the header describes: the TotalCapture rows (trained from the settings' preset) and/or
    # Table 2 (Human3.6M, its own presets, described in its section)
    tc = any(r.get("arm") is not None for r in rep["rows"])
    h36m = [r for r in rep["rows"] if r["table"] == "Table 2"]
    lines = [f"# deepfuse reproduce ({s['mode']}){status}", "",
             f"{intro}. Seeds {s['seeds']} ({'data and training' if s['mode'] != 'data' else 'training'}). "
             f"Machine: {rep['machine']}. Wall time of this invocation {_fmt_s(rep['seconds'])} (rows finished "
             "earlier and reused are not counted again; each row's own time is in its wall column).", ""]  # fmt: skip
    if tc:
        lines += [f"TotalCapture rows: preset `{s['preset']}`. Metric: {rep['metric']}; {_ordinal(s['eval_stride'])} "
                  f"test frame (test-time variations: {_ordinal(s['variant_stride'])}). Grid centre: {rep['centring']}. "
                  f"Precision: {rep['precision']}.", ""]  # fmt: skip
    if h36m:
        presets = sorted({str(r["config"]["preset"]) for r in h36m if isinstance(r.get("config"), Mapping)
                          and "preset" in r["config"]})  # fmt: skip
        named = f" (presets {' / '.join(f'`{p}`' for p in presets)})" if presets else ""
        lines += [f"Table 2 rows: Human3.6M{named}. Metric: the protocols' stage-2 error over 17 joints, mm, mean over "
                  "actions (protocol 1: PA-MPJPE on S11; protocol 2: MPJPE on S9 + S11); the data and the runs are "
                  "described under Table 2.", ""]  # fmt: skip
    lines += [
        "Weights: `best` = chosen on the validation frames held out of the training sequences (never the test "
        "split), `final` = the last step.",
        "",
    ]
    lines += _md_data(rep)
    for table in dict.fromkeys(r["table"] for r in rep["rows"]):
        lines += [f"## {table}", "", *_md_rows([r for r in rep["rows"] if r["table"] == table]), ""]
        if table == "Table 2" and rep.get("h36m"):
            lines += _md_h36m(rep["h36m"])
    return "\n".join(lines + _md_checks(rep)) + "\n"


# ------------------------------------------------------------------------------------------------
# Driver and CLI
# ------------------------------------------------------------------------------------------------


def table_key(table: str) -> str:
    """How ``rows`` (``deepfuse reproduce --rows``) spells a table of :data:`ROWS`: ``"Table 3"``
    -> ``"table3"``, ``"Cameras shut"`` -> ``"cameras_shut"``, ``"bf16 vs fp32"`` ->
    ``"bf16_vs_fp32"`` (lower case, words joined by ``_``, ``table`` and its number by nothing)."""
    t = re.sub(r"^table[\s_-]*(\d+)$", r"table\1", str(table).strip().lower())
    return re.sub(r"[\s-]+", "_", t)


def table_keys() -> list[str]:
    """The tables of :data:`ROWS` as ``rows`` spells them (:func:`table_key`), in report order."""
    return list(dict.fromkeys(table_key(r.table) for r in ROWS))


def _loose(name: str) -> str:
    """A table name with case, spaces, ``_`` and ``-`` ignored (``Cameras shut`` = ``cameras_shut``
    = ``camerasshut``): how ``rows`` compares tables."""
    return name.lower().replace(" ", "").replace("_", "").replace("-", "")


def _matches(row: Row, name: str) -> bool:
    return fnmatch.fnmatchcase(row.key, name) or _loose(row.table) == _loose(name)


def select_rows(names: Sequence[str] | None) -> list[Row]:
    """Rows whose key matches a name (``t3_fusion``, shell patterns such as ``imu_*``) or whose table
    (``table3``, ``cameras_shut``...: :func:`table_keys`; case, spaces and underscores ignored) is
    one, in report order; None: every row.

    Every name must select something: an unknown name (a typo: ``cameras_shutt``, ``nope``) raises
    :class:`ArgumentError` naming it and listing the tables and row keys (the closest ones
    first), as does an empty sequence (or one of empty names only). The messages name the argument
    ``rows`` (``--rows`` within :func:`run_cli`)."""
    if names is None:
        return list(ROWS)
    where = argument_name("rows", "rows")
    names = [str(n).strip() for n in names if str(n).strip()]
    if not names:
        raise ArgumentError(
            f"{where}: an empty list; give row keys or tables (t3_fusion,imu_*,table6...), or None for all"
        )
    unknown = [n for n in names if not any(_matches(r, n) for r in ROWS)]
    if unknown:
        tables, keys = table_keys(), [r.key for r in ROWS]
        close = list(dict.fromkeys(c for n in unknown for c in difflib.get_close_matches(n.lower(), tables + keys, 3)))
        hint = f" (did you mean {' or '.join(close)}?)" if close else ""
        what = "row key or table" if len(unknown) == 1 else "row keys or tables"
        raise ArgumentError(
            f"{where}: unknown {what} {', '.join(map(repr, unknown))}{hint}; tables: {', '.join(tables)}; "
            f"row keys (shell patterns such as imu_* match them): {', '.join(keys)}"
        )
    return [r for r in ROWS if any(_matches(r, n) for n in names)]


#: written into OUT before anything else: its presence marks a folder the reproduction made
STATE_FILE = "reproduce_state.json"


def _made_by_reproduce(out: Path) -> bool:
    """Whether ``out`` is a reproduction's folder: it holds :data:`STATE_FILE`, or (made before
    that file existed) a ``report.json`` with the report's ``settings`` and ``rows``."""
    if (out / STATE_FILE).is_file():
        return True
    try:
        rep = json.loads((out / "report.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(rep, dict) and "settings" in rep and "rows" in rep


def check_out(out: str | Path, what: str = "out") -> Path:
    """``Path(out)`` when the reproduction may write into it: missing, an empty folder, or a
    folder a reproduction made (:func:`_made_by_reproduce`; it is resumed). Anything else (a
    file, a dataset, a demo's folder, someone's files) raises
    :class:`deepfuse.demo.OutFolderError` naming ``what``; writes nothing. A reproduction
    clears its own sub-folders made with other settings (``data/seed<k>``, ``runs/<arm>/seed<k>``),
    so a folder it did not make is never written into."""
    from .demo import check_out_folder

    out = Path(out)
    if out.is_dir() and _made_by_reproduce(out):
        return out
    return check_out_folder(out, STATE_FILE, "deepfuse reproduce", what)


def reproduce(out: str | Path, settings: Settings, *, rows: Sequence[str] | None = None, h36m: Any = None,
              print_fn: Callable[[str], None] | None = None) -> dict[str, Any]:  # fmt: skip
    """Run the selected rows (default all) and write ``report.json`` and ``report.md`` in ``out``;
    returns the report dict (with ``report_md`` / ``report_json`` paths).

    ``out`` must be missing, an empty folder or one a reproduction made (resumed); else
    :class:`deepfuse.demo.OutFolderError` (:func:`check_out`), and an empty ``rows``
    :class:`ArgumentError`, both before anything is written."""
    say = print_fn or (lambda m: print(m, flush=True))
    picked = select_rows(rows)
    check_out(out)
    out = Path(out).resolve()  # run keys hold data paths: one spelling of OUT ("runs/r", "./runs/r/", absolute)
    out.mkdir(parents=True, exist_ok=True)
    if not (out / STATE_FILE).is_file():
        atomic_write_json(out / STATE_FILE, {"command": "deepfuse reproduce"}, indent=1)
    arms = list(dict.fromkeys(r.arm for r in picked if r.arm is not None))
    groups = {a: list(dict.fromkeys(r.measure.split("/")[0] for r in picked if r.arm == a and r.measure.split("/")[0]
                                    in VARIANTS)) for a in arms}  # fmt: skip
    t0 = time.perf_counter()
    say(f"deepfuse reproduce ({settings.mode}): {len(picked)} rows, {len(arms)} training configurations x "
        f"{len(settings.seeds)} seeds, output in {out}")  # fmt: skip
    data: dict[Any, Any] = {}
    runs: dict[str, dict[int, Any]] = {a: {} for a in arms}
    md, js = out / "report.md", out / "report.json"
    ctx: dict[str, Any] = {"h36m": None}

    def write(complete: bool) -> dict[str, Any]:
        rep = build_report(settings, picked, runs, data, ctx, time.perf_counter() - t0)
        rep["complete"] = complete
        atomic_write_json(js, rep, indent=1, default=float)
        atomic_write_text(md, format_report(rep))
        return rep

    for seed in settings.seeds:
        if arms and (settings.synthetic or not data):
            d = prepare_data(settings, out, seed, say)
            data[f"seed{seed}" if settings.synthetic else "real"] = d
        for a in arms:
            runs[a][seed] = run_arm(settings, out, ARMS[a], seed, d, say, groups[a])
            write(False)  # the report so far (a long run can be read while it goes on)
    if any(r.table == "Table 2" for r in picked):
        ctx["h36m"] = _h36m_part(settings, out, None if h36m is None else str(h36m), say,
                                 lambda part: (ctx.update(h36m=part), write(False)))  # fmt: skip
    rep = write(True)
    say(f"report: {md} ({_fmt_s(rep['seconds'])})")
    return {**rep, "report_md": str(md), "report_json": str(js)}


#: :func:`reproduce`'s arguments by the names a ``deepfuse reproduce`` user typed them (the
#: errors of :func:`run_cli`'s checks name these: ``--rows: unknown row key or table 'nope'``)
CLI_NAMES = {"rows": "--rows"}


def run_cli(args: argparse.Namespace) -> int:
    """``deepfuse reproduce OUT [--quick | --data ROOT] [--seeds N] [--rows ...] [--h36m ROOT]``.

    Usage errors (an empty ``--rows``, an unknown row key or table: every name must select a
    row, :func:`select_rows`) raise :class:`ArgumentError` (exit 2) naming ``--rows``; a
    missing ``--data`` / ``--h36m`` folder :class:`~deepfuse.errors.MissingInputError` and an
    unusable OUT :class:`deepfuse.demo.OutFolderError` (exit 1, as for every file-system
    problem), before anything is written."""
    with argument_names(CLI_NAMES):
        s = _checked_args(args)
    logging.getLogger("deepfuse").setLevel(logging.ERROR)
    reproduce(args.out, s, rows=args.rows, h36m=args.h36m)
    return 0


def _checked_args(args: argparse.Namespace) -> Settings:
    """:func:`run_cli`'s checks, in that order (usage errors first), and the settings to run."""
    if args.rows is not None and not args.rows:
        raise ArgumentError(
            "--rows: an empty list; give comma-separated row keys or tables (t3_fusion,imu_*,table6...), or leave "
            "--rows out for every row"
        )
    select_rows(args.rows)  # an unknown row is a usage error (exit 2), reported before anything else
    if args.data is not None and not Path(args.data).is_dir():
        raise MissingInputError(f"--data: {args.data} is not a folder (a TotalCapture-format root)")
    if args.h36m is not None and not Path(args.h36m).is_dir():
        raise MissingInputError(f"--h36m: {args.h36m} is not a folder (a Human3.6M archive root)")
    if args.tiny:
        s = Settings.tiny(args.seeds or 1)
    elif args.data is not None:
        s = Settings.real(args.data, args.seeds or 2)
    else:
        s = Settings.quick(args.seeds or 2)
    check_out(args.out, "OUT")
    return s


if __name__ == "__main__":  # pragma: no cover
    from .cli import main

    sys.exit(main(["reproduce", *sys.argv[1:]]))
