"""``deepfuse demo --dataset h36m``: the Human3.6M chain on the synthetic archive, end to end.

Stages (outputs under ``--out``, default ``runs/demo_h36m``)::

    1. synth     deepfuse.synth.h36m.generate_h36m  -> data/     (the real Human3.6M layout and calibration)
    2. convert   deepfuse.data.convert             -> shards/   (4 cameras, 17 + 32 joints, protocol frames, hull centre)
    3. train     deepfuse.train, presets paper_h36m_p1 / paper_h36m_p2 with the small network
                                                   -> train_p1/, train_p2/   (vision-only, no IMU layer)
    4. evaluate  deepfuse.evaluation               -> eval_p1/, eval_p2/     (protocol 1 PA-MPJPE on S11,
                                                                              protocol 2 MPJPE on S9 + S11)
    5. report                                      -> report.md  (per-action tables of both protocols)

Each protocol trains its own model on its own training subjects (protocol 1: S1, S5-S9;
protocol 2: S1, S5-S8), validates on the held-out end of those subjects' trials and is tested
on every 64th frame of its test subjects, damaged S9 trials included, errors in absolute world
coordinates (:mod:`deepfuse.h36m_protocols`). The synthetic motion is the studio's, not the
actions' (there is no chair, Sitting is not sitting), so per-action differences mean little.

The default run has every subject and action but short trials (33 frames: one test frame, frame
0, per trial) and 40 training steps per protocol (measured on 2 CPU cores shared with one other
job, 2026-12-16, matte shards: 4.7 min in all, synth 3.0 min, convert 28 s, training 35 + 31 s,
evaluation 4 s; protocol 1 PA-MPJPE 102.2 mm over 30 frames, protocol 2 MPJPE 134.3 mm over 60,
against a grid-centre baseline of about 460 mm).
``--quick``: three subjects (S1, S9, S11), two actions, 24 frames per trial, 6 training steps
per protocol: a smoke test of the chain, not a result. Finished stages are skipped when the
demo is run again with the same ``--out`` and settings; ``--fresh`` starts over.
"""

from __future__ import annotations

import functools
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ._atomic import atomic_write_text
from .errors import ArgumentError

__all__ = [
    "H36MDemoSettings",
    "run_h36m_demo",
    "synth_archive",
    "convert_archive",
    "small_overrides",
    "train_protocol",
    "evaluate_protocol",
]


class H36MDemoSettings:
    """What the Human3.6M demo runs (``quick`` or full); everything derives from ``seed``."""

    def __init__(self, quick: bool = False, seed: int = 0) -> None:
        from .synth.pipeline import check_seed

        self.quick, self.seed = bool(quick), check_seed(seed, "seed")
        if quick:
            self.subjects: tuple[int, ...] = (1, 9, 11)
            self.actions: tuple[str, ...] | None = ("Directions", "Walking")
            self.frames, self.render_scale = 24, 0.125
            self.epochs, self.max_steps, self.batch_size = 1, 6, 4
        else:  # sized for a short CPU run: one test frame (frame 0) per trial, 40 steps per protocol
            self.subjects = (1, 5, 6, 7, 8, 9, 11)
            self.actions = None  # all 15
            self.frames, self.render_scale = 33, 0.125
            self.epochs, self.max_steps, self.batch_size = 1, 40, 4
        self.lr = 1e-3  # the short run's rate (the paper's 1e-5 needs the paper's 20 epochs)

    def replace(self, **changes: Any) -> H36MDemoSettings:
        """A copy with some sizes changed (``subjects``, ``actions``, ``frames``, ``max_steps``...)."""
        import copy

        unknown = sorted(set(changes) - set(self.__dict__))
        if unknown:
            raise ArgumentError(
                f"H36MDemoSettings.replace: unknown setting(s) {unknown}; known: {sorted(self.__dict__)}"
            )
        new = copy.copy(self)
        new.__dict__.update({k: tuple(v) if isinstance(v, list) else v for k, v in changes.items()})
        return new

    def to_dict(self) -> dict[str, Any]:
        """Every setting (``quick``, ``seed``, ``subjects``, ``actions``, ``frames``,
        ``render_scale``, ``epochs``, ``max_steps``, ``batch_size``, ``lr``) in a new dict, tuples
        as lists; JSON-ready. There is no ``from_dict`` (``H36MDemoSettings(quick, seed)`` and
        :meth:`replace` rebuild settings)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in self.__dict__.items()}

    def key(self, stage: str) -> str:
        """16 hex characters (SHA-256 of ``stage`` and :meth:`to_dict` as sorted-key JSON): a
        finished stage is resumed only when its recorded key equals this one."""
        import hashlib
        import json

        return hashlib.sha256(json.dumps([stage, self.to_dict()], sort_keys=True).encode()).hexdigest()[:16]


def synth_archive(root: Path, s: H36MDemoSettings, *, progress: bool = False) -> float:
    """Write the synthetic Human3.6M archive of ``s`` into ``root``; returns the seconds taken."""
    from .synth.h36m import generate_h36m

    t0 = time.perf_counter()
    generate_h36m(root, subjects=s.subjects, actions=s.actions, frames=s.frames, seed=s.seed,
                  render_scale=s.render_scale, progress=progress)  # fmt: skip
    return time.perf_counter() - t0


def convert_archive(root: Path, shards: Path, *, progress: bool = False) -> dict[str, Any]:
    """``deepfuse convert`` of a Human3.6M ``root`` into ``shards`` with the protocols' frames
    (every 5th of training subjects, every 64th of test subjects); resumable.
    Returns ``{"frames", "trials", "converted_frames", "seconds"}``."""
    from .data.convert import ConvertConfig, convert

    r = convert(root, shards, ConvertConfig(stride=None), progress=progress)
    return {"frames": int(r["frames"]), "trials": len(r["sequences"]), "converted_frames": int(r["converted_frames"]),
            "seconds": float(r["seconds"])}  # fmt: skip


def small_overrides(s: H36MDemoSettings, shards: Path, *, progress: bool = False) -> dict[str, Any]:
    """Training overrides of the short CPU run: the ``small`` network, ``s``'s steps and rate."""
    return {
        "seed": s.seed, "model.preset": "small", "data.train": str(shards), "data.val": str(shards),
        "data.num_workers": 0, "data.val_max_samples": 64, "optim.lr": s.lr, "optim.lr_step_epochs": 1,
        "train.epochs": s.epochs, "train.batch_size": s.batch_size, "train.max_steps": s.max_steps,
        "train.amp": False, "train.checkpoint_every": 100, "train.log_every": 5, "train.progress": progress,
    }  # fmt: skip


def train_protocol(p: int, run_dir: Path, overrides: dict[str, Any], *, progress: bool = False,
                   log: Callable[[str], None] | None = None) -> dict[str, Any]:  # fmt: skip
    """Train preset ``paper_h36m_p{p}`` with ``overrides`` into ``run_dir`` (resuming a checkpoint
    there). Returns the summary's ``global_step``, ``samples_per_s``, ``seconds``, ``val``,
    ``val_initial``, ``weights`` (final) and ``best_weights`` (None without validation)."""
    from .train import train

    summ = train(f"paper_h36m_p{p}", overrides=overrides, out_dir=run_dir, resume="auto", progress=progress,
                 log=log or (lambda m: None))  # fmt: skip
    keys = ("global_step", "samples_per_s", "seconds", "val", "val_initial", "weights", "best_weights")
    return {k: summ.get(k) for k in keys}


def evaluate_protocol(weights: Path, shards: Path, p: int, *, out_dir: Path | None = None, batch_size: int = 16,
                      progress: bool = False) -> Any:  # fmt: skip
    """Protocol ``p``'s test split (its test subjects, every 64th frame) of ``weights``: a
    :class:`deepfuse.evaluation.EvaluationReport` whose ``protocols["stage2"]["p{p}/h36m17"]`` is
    the per-action table (mm)."""
    from .data.h36m import PROTOCOLS, TEST_STRIDE
    from .evaluation import evaluate_weights

    return evaluate_weights(weights, shards, out_dir=out_dir, split="test", subjects=PROTOCOLS[p].test,
                            stride=TEST_STRIDE, protocols=(p,), plots=False, batch_size=batch_size,
                            progress=progress)  # fmt: skip


def _synth(out: Path, s: H36MDemoSettings, state: Any, progress: bool, say: Callable[[str], None]) -> None:
    if state.done("synth", s.key("synth")) is not None and (out / "data" / "camera-parameters.json").exists():
        say("      (already generated)")
        return
    sec = synth_archive(out / "data", s, progress=progress)
    state.mark("synth", s.key("synth"), seconds=sec)
    say(f"      {len(s.subjects)} subjects, {s.frames} frames per trial x 4 cameras in {sec:.0f} s")


def _convert(out: Path, progress: bool, say: Callable[[str], None]) -> dict[str, Any]:
    r = convert_archive(out / "data", out / "shards", progress=progress)
    say(
        f"      {r['frames']} frames of {r['trials']} trials ({r['converted_frames']} converted) in {r['seconds']:.0f} s"
    )
    return {"frames": r["frames"], "trials": r["trials"]}


def _train(out: Path, s: H36MDemoSettings, state: Any, p: int, progress: bool, say: Callable[[str], None]) -> dict:
    run_dir, key = out / f"train_p{p}", s.key(f"train_p{p}")
    rec = state.done(f"train_p{p}", key)
    if rec is not None and (run_dir / "model.safetensors").exists():
        say(f"      protocol {p}: already trained")
        return rec["summary"]
    say(f"      protocol {p}: preset paper_h36m_p{p}, small network")
    keep = train_protocol(p, run_dir, small_overrides(s, out / "shards", progress=progress), progress=progress,
                          log=lambda m: say("      " + m))  # fmt: skip
    state.mark(f"train_p{p}", key, summary=keep)
    return keep


def _evaluate(out: Path, p: int, progress: bool, say: Callable[[str], None]) -> Any:
    rep = evaluate_protocol(out / f"train_p{p}" / "model.safetensors", out / "shards", p, out_dir=out / f"eval_p{p}",
                            progress=progress)  # fmt: skip
    say(f"      protocol {p}: {rep.num_frames} frames in {rep.seconds:.0f} s")
    return rep


def _report(out: Path, s: H36MDemoSettings, info: dict[str, Any]) -> Path:
    from .demo import _fmt_s
    from .h36m_protocols import format_tables

    lines = [
        "# deepfuse demo report, Human3.6M" + (" (quick smoke run: tiny data, not a result)" if s.quick else ""),
        "",
        f"Synthetic Human3.6M archive (`deepfuse synth --dataset h36m`, seed {s.seed}: {len(s.subjects)} subjects, "
        f"{'all 15' if s.actions is None else len(s.actions)} actions with both sub-actions, {s.frames} frames per trial, "
        "the real calibration and file formats); small CPU network (`DeepFuseConfig.small`, vision-only, no IMU layer), "
        f"{s.epochs} epoch(s) at lr {s.lr:g}. Not comparable with the paper's Table 2 (real data: 13.4 mm protocol 1, "
        "37.5 mm protocol 2).",
        "",
        f"Machine: {info['machine']}. Time: " + ", ".join(f"{k} {_fmt_s(v)}" for k, v in info["timings"].items()) + ".",
        "",
        f"Shards: {info['convert']['frames']} frames of {info['convert']['trials']} trials (every 5th frame of training "
        "subjects, every 64th of test subjects), grid centred on the visual hull.",
        "",
    ]
    for p in (1, 2):
        t = info["train"][p]
        v = t.get("val") or {}
        lines += [f"## Protocol {p}", "",
                  f"Training: {t.get('global_step')} steps, {float(t.get('samples_per_s') or 0):.1f} samples/s; validation "
                  f"stage 2 MPJPE {float(v.get('mpjpe_stage2', float('nan'))):.1f} mm (grid-centre baseline "
                  f"{float(v.get('baseline_grid_centre', float('nan'))):.1f} mm).", "",
                  format_tables(info["tables"][p], "h36m17"), f"Files: `eval_p{p}/protocols.md`, `eval_p{p}/report.md`.",
                  ""]  # fmt: skip
    return atomic_write_text(out / "report.md", "\n".join(lines) + "\n")


def run_h36m_demo(
    out: str | os.PathLike = "runs/demo_h36m",
    *,
    quick: bool = False,
    seed: int = 0,
    fresh: bool = False,
    progress: bool = True,
    say: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Run the Human3.6M demo (see the module docstring); returns ``{"report": path, "timings":
    {...}, "tables": {1: {...}, 2: {...}}}`` (tables: :func:`deepfuse.h36m_protocols.protocol_tables`).

    ``out`` must be missing, an empty folder or a folder this demo made (it holds
    ``demo_state.json``): that one is resumed, or with ``fresh`` deleted first. Anything else (a
    file, a dataset, someone's files, the TotalCapture demo's folder without ``fresh``) raises
    :class:`deepfuse.demo.OutFolderError`, and a ``seed`` below 0
    :class:`~deepfuse.errors.ArgumentError`, both before anything is deleted or written."""
    import logging

    from .demo import STATE_FILE, _check_demo_out, _machine, _State

    s = H36MDemoSettings(quick, seed)  # a bad seed is refused before --fresh deletes anything
    out = _check_demo_out(out, "h36m", fresh)
    logging.getLogger("deepfuse").setLevel(logging.ERROR)
    if fresh and out.exists():
        import shutil

        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    state = _State(out / STATE_FILE)
    state.claim("h36m")
    info: dict[str, Any] = {"machine": _machine(), "timings": {}, "train": {}, "tables": {}}
    t_all = time.perf_counter()

    def stage(name: str, n: int, text: str, fn: Callable[[], Any]) -> Any:
        say(f"[{n}/5] {text}  (elapsed {time.perf_counter() - t_all:.0f} s)")
        t0 = time.perf_counter()
        r = fn()
        info["timings"][name] = time.perf_counter() - t0
        return r

    stage("synth", 1, "generating a synthetic Human3.6M archive", lambda: _synth(out, s, state, progress, say))
    info["convert"] = stage(
        "convert", 2, "converting to shards (protocol frames)", lambda: _convert(out, progress, say)
    )
    for p in (1, 2):
        info["train"][p] = stage(f"train_p{p}", 3, f"training for protocol {p}",
                                 functools.partial(_train, out, s, state, p, progress, say))  # fmt: skip
    for p in (1, 2):
        rep = stage(
            f"evaluate_p{p}", 4, f"evaluating protocol {p}", functools.partial(_evaluate, out, p, progress, say)
        )
        info["tables"][p] = {"stage2": rep.protocols["stage2"]}
    path = stage("report", 5, "writing the report", lambda: _report(out, s, info))
    for p in (1, 2):
        t = info["tables"][p]["stage2"][f"p{p}/h36m17"]
        say(f"protocol {p} ({t.metric}), mean over actions: {t.mean_of_actions:.1f} mm over {t.num_frames} frames")
    say(f"report: {path}")
    return {"report": str(path), "timings": info["timings"], "tables": info["tables"]}
