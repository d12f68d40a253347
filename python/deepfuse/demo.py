"""``deepfuse demo``: the whole pipeline on synthetic data, end to end, with a report.

Stages (each prints its progress and timing; outputs under ``--out``, default ``runs/demo``)::

    1. synth     deepfuse.synth.generate      -> data/            (TotalCapture layout, 5 subjects)
    2. doctor    deepfuse.data.doctor         -> data/doctor_manifest.json
    3. convert   deepfuse.data.convert        -> shards/train, shards/test (packed mattes + hull centres)
    4. train     deepfuse.train (small)       -> train_vision/, train_fusion/   (vision-only, fusion)
    5. evaluate  deepfuse.evaluation          -> eval_hull/, eval_gt/            (both models)
    6. report                                 -> report.md  (tables + plots)

Training voxelises the shards' packed mattes on the fly, centred on the stored hull centre (as at
test time) with whole-voxel centre jitter (``data.max_shift``), a random yaw in [-pi, pi] and
Random Shut; evaluation is on the test sequences of all five
subjects (S1-S3 seen, S4-S5 unseen), with the grid centred on the visual hull (the realistic
setting) and, for comparison, on the ground-truth root. The report states every number as it
comes out, next to the error of predicting every joint at the grid centre.

``--dataset h36m`` runs the Human3.6M chain instead (:mod:`deepfuse.demo_h36m`: synthetic archive
in the real layout, conversion, vision-only training for protocols 1 and 2, per-action tables).

``--quick`` runs a tiny version (two subjects, a few dozen frames, a few dozen training steps)
in about a minute: a smoke test of the pipeline, not a result. Re-running with the same
``--out`` and settings resumes (finished stages are skipped); ``--fresh`` starts over.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import platform
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ._atomic import atomic_write_json, atomic_write_text, keyed_folder
from .errors import ArgumentError, OutputPathError

__all__ = ["DemoSettings", "OutFolderError", "check_out_folder", "run_demo", "configure_parser", "run_cli"]

log = logging.getLogger(__name__)


class DemoSettings:
    """What the demo runs. ``full`` (default) or ``quick``; everything derives from ``seed``
    (an integer >= 0, else :class:`~deepfuse.errors.ArgumentError` naming ``seed``)."""

    def __init__(self, quick: bool = False, seed: int = 0) -> None:
        self.quick = bool(quick)
        from .synth.pipeline import check_seed

        self.seed = check_seed(seed, "seed")
        if quick:
            self.subjects: tuple[int, ...] = (1, 4)
            self.sequences: str | dict[int, list[str]] = {1: ["walking1", "acting1", "walking2"], 4: ["walking2"]}
            self.frames = 40
            self.render_scale = 0.125
            self.train_steps: int | None = 24
            self.epochs = 2
            self.eval_stride = 2
            self.val_max_samples = 16
            self.checkpoint_every = 12
        else:
            self.subjects = (1, 2, 3, 4, 5)
            self.sequences = "demo"  # S1-S3: rom1, walking1, freestyle1, acting1 (train) + test; S4-S5: test
            self.frames = 200
            self.render_scale = 0.25
            self.train_steps = None  # epochs decide
            self.epochs = 3
            self.eval_stride = 2
            self.val_max_samples = 160
            self.checkpoint_every = 200

    def to_dict(self) -> dict:
        """Every setting (``quick``, ``seed``, ``subjects``, ``sequences``, ``frames``,
        ``render_scale``, ``train_steps``, ``epochs``, ...) in a new dict, tuples as lists;
        JSON-serialisable (``sequences`` may be a dict keyed by subject int). There is no
        ``from_dict`` (``DemoSettings(quick, seed)`` rebuilds the settings)."""
        return {k: (v if not isinstance(v, tuple) else list(v)) for k, v in self.__dict__.items()}

    def key(self, stage: str) -> str:
        """16 hex characters (SHA-256 of ``stage`` and :meth:`to_dict` as sorted-key JSON): a
        finished stage is resumed only when its recorded key equals this one."""
        return hashlib.sha256(json.dumps([stage, self.to_dict()], sort_keys=True, default=str).encode()).hexdigest()[
            :16
        ]


def _fmt_s(s: float) -> str:
    """A duration: whole seconds below two minutes (as rounded), else minutes to 0.1."""
    return f"{s:.0f} s" if round(s) < 120 else f"{s / 60:.1f} min"


#: the demo's state file in OUT: its presence marks a folder the demo made (:func:`check_out_folder`)
STATE_FILE = "demo_state.json"
#: the key of :data:`STATE_FILE` recording which demo made the folder (no stage has this name)
_MADE_BY = "_made_by"


class OutFolderError(OutputPathError, FileExistsError):
    """The output folder of ``deepfuse demo`` / ``deepfuse reproduce`` cannot be used: it is a
    file (or lies below one), a dangling link, a non-empty folder that the command did not make,
    or a place where no file can be made. Raised before anything is deleted or written. An
    :class:`~deepfuse.errors.OutputPathError` (an ``ArgumentError`` and an ``OSError``) and a
    ``FileExistsError``, as before: the CLI exits 1, as for every unusable output path."""


def _entries(folder: Path, n: int = 5) -> str:
    names = sorted(e.name for e in folder.iterdir())
    return ", ".join(names[:n]) + (", ..." if len(names) > n else "")


def check_out_folder(out: str | os.PathLike, state_file: str, command: str, what: str = "out", hint: str = "") -> Path:
    """``Path(out)`` when ``command`` may write into it; else :class:`OutFolderError` naming
    ``what`` and the path, with ``hint`` appended.

    Allowed: a missing path (below existing folders or missing ones), an empty folder, or a
    folder holding ``state_file`` (a folder that ``command`` made before: it is resumed, or
    deleted by ``--fresh``). Refused: a file, a path below a file, a dangling link, and any other
    non-empty folder (a dataset, someone's files), so that nothing the command did not write is
    ever mixed with its output or deleted. Also refused: a place where no file can be made
    (permission denied, a read-only file system: a probe file, made and removed at once, in the
    nearest existing folder at or above ``out``, :func:`deepfuse._atomic.check_writable`).
    Writes nothing that stays."""
    from ._atomic import check_writable

    out = Path(out)
    for p in out.parents:
        if p.exists() and not p.is_dir():
            raise OutFolderError(f"{what}: {out}: {p} is a file, not a folder; nothing was written or deleted{hint}")
    if out.is_symlink() and not out.exists():
        raise OutFolderError(f"{what}: {out} is a dangling link; nothing was written or deleted{hint}")
    if out.exists() and not out.is_dir():
        raise OutFolderError(
            f"{what}: {out} is a file, not a folder; {command} writes a folder there: nothing was written or "
            f"deleted{hint}"
        )
    if out.is_dir() and not (out / state_file).is_file() and any(out.iterdir()):
        raise OutFolderError(
            f"{what}: {out} is not empty ({_entries(out)}) and holds no {state_file}, so {command} did not make "
            f"it: nothing was written or deleted; choose a new or empty folder{hint}"
        )
    try:
        check_writable(out, what)
    except OutputPathError as exc:
        raise OutFolderError(f"{exc}; nothing was written or deleted") from exc.__cause__
    return out


_FRESH_HINT = " (--fresh deletes only a folder that deepfuse demo made)"


def _check_demo_out(out: str | os.PathLike, dataset: str, fresh: bool, what: str = "out") -> Path:
    """:func:`check_out_folder` for the demo of ``dataset`` (``"totalcapture"`` or ``"h36m"``);
    without ``fresh`` also refuses a folder that the other dataset's demo made (its data would be
    mixed with this one's)."""
    out = check_out_folder(out, STATE_FILE, "deepfuse demo", what, _FRESH_HINT)
    if not fresh and (out / STATE_FILE).is_file():
        made = _State(out / STATE_FILE).data.get(_MADE_BY)
        other = made.get("dataset") if isinstance(made, dict) else None
        if other is not None and other != dataset:
            raise OutFolderError(
                f"{what}: {out} holds the demo of --dataset {other}, not {dataset}: nothing was written or deleted; "
                "choose another folder (or --fresh to replace that demo)"
            )
    return out


class _State:
    """``demo_state.json``: which stages finished with which settings (for resuming), and which
    demo made the folder (key ``_made_by``, written by :meth:`claim` before the first stage)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.data: dict = {}
        if path.exists():
            try:
                self.data = json.loads(path.read_text())
            except json.JSONDecodeError:
                self.data = {}
            if not isinstance(self.data, dict):
                self.data = {}

    def claim(self, dataset: str) -> None:
        """Mark the folder as this demo's (writes the file when it does not record that yet), so
        that a run interrupted before its first stage finished is still resumed."""
        made = {"command": "deepfuse demo", "dataset": dataset}
        if self.data.get(_MADE_BY) != made or not self.path.is_file():
            self.data[_MADE_BY] = made
            atomic_write_json(self.path, self.data, indent=2, default=str)

    def done(self, stage: str, key: str) -> dict | None:
        rec = self.data.get(stage)
        return rec if isinstance(rec, dict) and rec.get("key") == key else None

    def mark(self, stage: str, key: str, **info: Any) -> None:
        self.data[stage] = {"key": key, **info}
        atomic_write_json(self.path, self.data, indent=2, default=str)


def _machine() -> str:
    import torch

    try:
        cpu = next(
            (ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")),
            platform.processor(),
        )
    except OSError:
        cpu = platform.processor() or "unknown CPU"
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    return (
        f"{cpu}, {os.cpu_count()} logical cores, {gpu}; Python {platform.python_version()}, torch {torch.__version__}"
    )


def _frame_errors(pred: np.ndarray, gt: np.ndarray, joints: Any = None) -> np.ndarray:
    sel = slice(None) if joints is None else list(joints)
    from .metrics import joint_distances

    return joint_distances(pred[:, sel], gt[:, sel]).mean(axis=1)


def _ordinal(n: int) -> str:
    """The evaluation stride in words: "every frame", "every 2nd frame", "every 21st frame"."""
    n = int(n)
    if n == 1:
        return "every frame"
    suffix = "th" if n % 100 in (11, 12, 13) else {1: "st", 2: "nd", 3: "rd"}.get(n % 10, "th")
    return f"every {n}{suffix} frame"


def _seen_unseen(s: DemoSettings) -> tuple[list[int], list[int]]:
    """The demo's subjects split into the training subjects (S1-S3) and the unseen ones."""
    return [k for k in s.subjects if k <= 3], [k for k in s.subjects if k > 3]


def _subject_names(ks: list[int]) -> str:
    """Subjects for a heading: "S1-S3" for a consecutive run of two or more, else "S1, S4"."""
    ks = sorted(ks)
    if len(ks) >= 2 and ks == list(range(ks[0], ks[-1] + 1)):
        return f"S{ks[0]}-S{ks[-1]}"
    return ", ".join(f"S{k}" for k in ks)


def _cell(v: float | None) -> str:
    return "-" if v is None or not np.isfinite(v) else f"{v:.1f}"


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] + ["---:"] * (len(header) - 1)) + "|"]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


#: report rows: (label, method in the evaluation)
_ROWS = (
    ("grid centre (baseline: every joint at the grid centre)", "grid_centre"),
    ("stage 1, vision-only model", "stage1_vision"),
    ("stage 2, vision-only model", "stage2_vision"),
    ("stage 1, fusion model", "stage1_fusion"),
    ("stage 2, fusion model (vision + IMU)", "stage2_fusion"),
)


def _tables(npz: dict[str, np.ndarray], title_centre: str) -> dict[str, Any]:
    """Numbers for the report from one evaluation's predictions.npz (MPJPE, mm, 21 joints)."""
    from .data.totalcapture import SEEN_SUBJECTS
    from .metrics import pa_mpjpe
    from .sample import subject_id
    from .skeleton import TC_EVAL16

    gt = npz["gt"]
    subj = np.array([subject_id(s) for s in npz["subject"]])
    unseen = ~np.isin(subj, SEEN_SUBJECTS)
    partial = npz["partial"].astype(bool)
    out: dict[str, Any] = {"n": int(gt.shape[0]), "n_unseen": int(unseen.sum()), "n_seen": int((~unseen).sum()),
                           "n_unseen_partial": int((unseen & partial).sum()), "n_unseen_full": int((unseen & ~partial).sum()),
                           "methods": {}}  # fmt: skip
    for _, m in _ROWS:
        key = f"pred_{m}"
        if key not in npz:
            continue
        p = npz[key]
        e21 = _frame_errors(p, gt)
        e16 = _frame_errors(p, gt, TC_EVAL16)
        pa = pa_mpjpe(p[unseen], gt[unseen]).mean(axis=1) if unseen.any() else np.zeros(0)

        def mean(x: np.ndarray, mask: np.ndarray) -> float | None:
            return float(x[mask].mean()) if mask.any() else None

        out["methods"][m] = {
            "unseen_21": mean(e21, unseen), "unseen_16": mean(e16, unseen), "unseen_pa_21": float(pa.mean()) if pa.size else None,
            "seen_21": mean(e21, ~unseen), "all_21": float(e21.mean()),
            "unseen_full_21": mean(e21, unseen & ~partial), "unseen_partial_21": mean(e21, unseen & partial),
            "all_full_21": mean(e21, ~partial), "all_partial_21": mean(e21, partial),
        }  # fmt: skip
    return out


def _report_intro(s: DemoSettings, timings: dict[str, float], info: dict[str, Any]) -> list[str]:
    hull = info["tables"]["hull"]
    d = info["data"]
    seen, unseen = ([f"S{k}" for k in ks] for ks in _seen_unseen(s))
    return [
        "# deepfuse demo report" + (" (quick smoke run: tiny data, not a result)" if s.quick else ""),
        "",
        f"Synthetic data only (generated by `deepfuse.synth`, seed {s.seed}); small CPU model (`DeepFuseConfig.small`: "
        "32^3 input of 70 mm pooled from 64^3 of 35 mm, 16^3 heatmaps), short training. Numbers are what this run measured; "
        "they are not comparable with the paper's real-TotalCapture results (28.9 mm fusion / 32.7 mm vision-only).",
        "",
        f"Machine: {info['machine']}. Total time: {_fmt_s(sum(timings.values()))} "
        f"({', '.join(f'{k} {_fmt_s(v)}' for k, v in timings.items())}).",
        "",
        f"Data: {d['frames']} frames at 60 Hz, {d['subjects']} subjects, 8 cameras at {d['image']} px "
        f"(doctor: {d['doctor_errors']} errors, {d['doctor_warnings']} warnings). Training: {d['train_frames']} frames "
        f"({', '.join(seen)}: training sequences); test: {d['test_frames']} frames (test sequences of "
        f"{', '.join(seen + unseen)}; {_ordinal(s.eval_stride)} evaluated: {hull['n']} frames, {hull['n_unseen']} of "
        f"the unseen subjects {', '.join(unseen)}).",
        "",
    ]


def _method_rows(tables: dict[str, Any], *cells: Callable[[dict], float | None]) -> list[list[str]]:
    """One row per report method present in ``tables``: its label, then each cell function's value."""
    return [[lab] + [_cell(f(tables["methods"][m])) for f in cells] for lab, m in _ROWS if m in tables["methods"]]


def _report_results(s: DemoSettings, info: dict[str, Any]) -> list[str]:
    hull, gt = info["tables"]["hull"], info["tables"]["gt"]
    seen, unseen = (_subject_names(ks) for ks in _seen_unseen(s))
    L = [f"## MPJPE on unseen subjects ({unseen}), grid centred on the visual hull", "",
         f"Mean per-joint position error in mm, world frame, over {hull['n_unseen']} frames; 21 and 16 joints; PA = after "
         "per-frame similarity alignment (Procrustes) to the ground truth.", "",
         _table(["method", "MPJPE 21", "MPJPE 16", "PA-MPJPE 21"],
                _method_rows(hull, lambda r: r["unseen_21"], lambda r: r["unseen_16"], lambda r: r["unseen_pa_21"])), "",
         "## Full vs partial frames (unseen subjects, hull centring)", "",
         f"Partial: some joint projects outside some camera's image ({hull['n_unseen_partial']} partial, "
         f"{hull['n_unseen_full']} full frames). MPJPE 21 joints, mm.", "",
         _table(["method", "full frames", "partial frames"],
                _method_rows(hull, lambda r: r["unseen_full_21"], lambda r: r["unseen_partial_21"])), ""]  # fmt: skip
    if hull["n_unseen_partial"] < 50:
        L += [f"Only {hull['n_unseen_partial']} partial frames: too few for a reliable comparison (the synthetic performers "
              "rarely leave a camera's view; the paper's real-data gap, 18.9 vs 34.5 mm, is not tested here).", ""]  # fmt: skip
    gt_of = {lab: gt["methods"].get(m, {}).get("unseen_21") for lab, m in _ROWS}
    rows = [r + [_cell(gt_of[r[0]])] for r in _method_rows(hull, lambda r: r["unseen_21"])]
    L += ["## Grid centre: visual hull vs ground-truth root (unseen subjects)", "",
          "`hull`: centroid of a coarse visual hull carved from the mattes (usable live). `gt`: the ground-truth Hips joint "
          "(what the authors' code did; needs ground truth, for reproduction only). MPJPE 21 joints, mm.", "",
          _table(["method", "hull centring", "gt centring"], rows), "",
          "## Seen vs unseen subjects (hull centring)", "",
          _table(["method", f"seen {seen} ({hull['n_seen']} frames)", f"unseen {unseen} ({hull['n_unseen']} frames)"],
                 _method_rows(hull, lambda r: r["seen_21"], lambda r: r["unseen_21"])), ""]  # fmt: skip
    return L


def _report_training(out: Path, s: DemoSettings, info: dict[str, Any]) -> list[str]:
    rows = []
    for lab in ("vision", "fusion"):
        t = info["train"][lab]
        v0, v1 = t.get("val_initial") or {}, t.get("val") or {}
        rows.append([lab, str(t["global_step"]), f"{t['samples_per_s'] or 0:.1f}", _fmt_s(t["seconds"]),
                     _cell(v0.get("mpjpe_stage2")), _cell(v1.get("mpjpe_stage1")), _cell(v1.get("mpjpe_stage2")),
                     _cell(v1.get("baseline_grid_centre"))])  # fmt: skip
    header = ["model", "steps", "samples/s", "time", "val MPJPE before", "val stage 1 after", "val stage 2 after",
              "grid-centre baseline"]  # fmt: skip
    L = ["## Training", "",
         f"Validation during training: up to {s.val_max_samples} frames held out of the training sequences (the last "
         "10 % of each, after a gap), hull centring as at test time; the final weights are evaluated here.", "",
         _table(header, rows), ""]  # fmt: skip
    for lab in ("vision", "fusion"):
        p = info["train"][lab].get("curves")
        if p:
            L += [f"![training curves, {lab}]({os.path.relpath(p, out)})", ""]
    return L


def _report_confidence(out: Path, info: dict[str, Any]) -> list[str]:
    """How each model's per-joint confidence (and its calibration) goes with the error."""
    conf = info.get("confidence") or {}
    if not conf:
        return []
    rows = []
    for lab in ("vision", "fusion"):
        st = conf.get(lab)
        if st is None:
            continue
        x = st.get("expected_error") or {}
        rows.append([lab, f"{st['spearman']:.3f}", f"{st.get('spearman_within_joint', float('nan')):.3f}",
                     f"{x['spearman']:.3f}" if x else "-", f"{x['spearman_joint_level']:.3f}" if x else "-",
                     f"{x['mean_abs_diff_mm']:.1f}" if x else "-"])  # fmt: skip
    L = ["## Per-joint confidence (test frames, hull centring)", "",
         "Rank correlation (Spearman) with the stage-2 joint error over every (frame, joint): the raw heatmap confidence "
         "(negative is good), the same with each joint's scores ranked within that joint, and the expected error of the "
         "confidence calibration that training fitted on its validation split (positive is good), beside an oracle that "
         "knows only each joint's mean test error.", "",
         _table(["model", "confidence", "confidence, within joint", "expected error", "joint mean only",
                 "mean abs(expected - actual), mm"], rows), ""]  # fmt: skip
    p = (info.get("eval_files") or {}).get("expected_vs_error_fusion")
    if p:
        L += [f"![error vs expected error, fusion]({os.path.relpath(p, out)})", ""]
    return L


def _report_plots(out: Path, files: dict[str, str]) -> list[str]:
    L = ["## Plots (hull centring)", ""]
    for key, cap in (("per_joint_tc21", "per-joint error, 21 joints"), ("skeletons", "3D skeletons: ground truth (black), vision-only and fusion"),
                     ("mcv_slices", "MCV slices beside the mattes")):  # fmt: skip
        if files.get(key):
            L += [f"![{cap}]({os.path.relpath(files[key], out)})", ""]
    for key, p in files.items():
        if key.startswith("sequence_"):
            L += [
                f"![per-frame error along {key[9:].replace('_', ' ')} (partial frames shaded)]({os.path.relpath(p, out)})",
                "",
            ]
    L += ["## Files", "",
          "- full evaluation (every breakdown, PA-MPJPE, per joint, per sequence/action/subject): `eval_hull/report.md`, "
          "`eval_hull/metrics.json`, `eval_hull/metrics.csv` (and `eval_gt/` for ground-truth centring)",
          "- weights: `train_fusion/model.safetensors`, `train_vision/model.safetensors` (config in the safetensors metadata)",
          "- data: `data/` (TotalCapture layout), `data/doctor_manifest.json`, shards in `shards/`", ""]  # fmt: skip
    return L


def _write_report(out: Path, s: DemoSettings, timings: dict[str, float], info: dict[str, Any]) -> Path:
    """``report.md``: intro, result tables, training, plots and files."""
    lines = _report_intro(s, timings, info) + _report_results(s, info) + _report_training(out, s, info)
    lines += _report_confidence(out, info)
    lines += _report_plots(out, info["eval_files"])
    return atomic_write_text(out / "report.md", "\n".join(lines) + "\n")


class _Run:
    """One demo run: settings, output folder, resume state, timings and what the report needs."""

    def __init__(
        self, out: Path, s: DemoSettings, progress: bool, workers: int | None, say: Callable[[str], None]
    ) -> None:
        self.out, self.s, self.progress, self.workers, self.say = out, s, progress, workers, say
        self.state = _State(out / STATE_FILE)
        self.timings: dict[str, float] = {}
        self.info: dict[str, Any] = {"machine": _machine(), "settings": s.to_dict()}
        self.t_all = time.perf_counter()
        self.data, self.shards = out / "data", out / "shards"

    def stage(self, name: str, n: int, text: str, fn: Callable[[], None]) -> None:
        self.say(f"[{n}/6] {text}  (elapsed {_fmt_s(time.perf_counter() - self.t_all)})")
        t0 = time.perf_counter()
        fn()
        self.timings[name] = time.perf_counter() - t0


def _synth(run: _Run) -> None:
    s, key = run.s, run.s.key("synth")
    if run.state.done("synth", key) is not None and (run.data / "calibration.cal").exists():
        run.say("      (already generated)")
        return
    from .synth import generate

    g = generate(run.data, subjects=s.subjects, sequences=s.sequences, frames=s.frames, seed=s.seed,
                 render_scale=s.render_scale, progress=run.progress, workers=run.workers or 1)  # fmt: skip
    run.state.mark("synth", key, frames=int(g["frames"]), seconds=float(g["seconds"]))
    run.say(f"      {g['frames']} frames x 8 cameras in {g['seconds']:.0f} s")


def _doctor(run: _Run) -> None:
    from .data.doctor import diagnose, write_manifest

    manifest = run.data / "doctor_manifest.json"
    rep = diagnose(run.data, sample_frames=4, progress=run.progress)
    write_manifest(rep, manifest)
    n_err, n_warn = rep.count("error"), rep.count("warning")
    run.info["doctor"] = (n_err, n_warn)
    run.say(f"      {len(rep.sequences)} sequences: {n_err} errors, {n_warn} warnings (manifest: {manifest})")
    if n_err:
        for i in rep.all_issues():
            if i.severity == "error":
                run.say(f"      error: {i.message}")
        raise RuntimeError(f"deepfuse demo: the doctor found {n_err} errors in the generated data; see {manifest}")


def _convert(run: _Run) -> None:
    from .data.convert import ConvertConfig, convert

    run.info["convert"] = {}
    # the shards keep the mattes: one folder per split serves every grid centring (hull and gt)
    for name, split, centre in (("train", "train", "hull"), ("test", "test", "hull")):
        r = convert(run.data, run.shards / name, ConvertConfig(center=centre), split=split, progress=run.progress)
        run.info["convert"][name] = int(r["frames"])
        run.say(f"      {name}: {r['frames']} frames ({r['converted_frames']} converted, {r['skipped_frames']} already "
                f"done) in {r['seconds']:.0f} s")  # fmt: skip


_TRAIN_SUMMARY = ("global_step", "samples_per_s", "seconds", "train_seconds", "val", "val_initial", "weights", "curves")


def _train(run: _Run) -> None:
    from .train import config_key, train

    s = run.s
    run.info["train"] = {}
    for lab in ("vision", "fusion"):
        ov: dict[str, Any] = {
            "seed": s.seed, "data.train": str(run.shards / "train"), "data.val": str(run.shards / "train"),
            "data.val_sequences": "val", "data.val_max_samples": s.val_max_samples, "train.epochs": s.epochs,
            "train.checkpoint_every": s.checkpoint_every, "train.progress": run.progress,
        }  # fmt: skip
        if s.quick:
            ov.update({"train.max_steps": s.train_steps, "optim.lr_step_epochs": 1})
        run_dir, key = run.out / f"train_{lab}", s.key(f"train_{lab}")
        rec = run.state.done(f"train_{lab}", key)
        if rec is not None and (run_dir / "model.safetensors").exists():
            run.say(f"      {lab}: already trained")
            run.info["train"][lab] = rec["summary"]
            continue
        run.say(f"      {lab}: preset demo_small_{lab}")
        # resume only a run this one may resume (its settings and resolved config)
        keyed_folder(run_dir, f"{key}-{config_key(f'demo_small_{lab}', ov)}")
        summ = train(f"demo_small_{lab}", overrides=ov, out_dir=run_dir, resume="auto", progress=run.progress,
                     log=lambda m: run.say("      " + m))  # fmt: skip
        keep = {k: summ.get(k) for k in _TRAIN_SUMMARY}
        run.info["train"][lab] = keep
        run.state.mark(f"train_{lab}", key, summary=keep)


def _evaluate(run: _Run) -> None:
    from .evaluation import evaluate_weights

    run.info["tables"] = {}
    for centre in ("hull", "gt"):
        rep = evaluate_weights(run.out / "train_fusion" / "model.safetensors", run.shards / "test", center=centre,
                               out_dir=run.out / f"eval_{centre}", label="fusion",
                               compare={"vision": run.out / "train_vision" / "model.safetensors"}, split="test",
                               stride=run.s.eval_stride, plots=(centre == "hull"), progress=run.progress,
                               mattes_root=run.data)  # fmt: skip
        run.info["tables"][centre] = _tables(dict(np.load(rep.files["predictions"])), centre)
        if centre == "hull":
            run.info["eval_files"] = rep.files
            run.info["confidence"] = rep.confidence or {}
        run.say(f"      {centre}: {rep.num_frames} frames in {rep.seconds:.0f} s")


def _report(run: _Run) -> None:
    from .data.totalcapture import TotalCapture

    cams = TotalCapture(run.data).cameras
    n_err, n_warn = run.info.pop("doctor")
    conv = run.info.pop("convert")
    run.info["data"] = {"frames": int((run.state.done("synth", run.s.key("synth")) or {}).get("frames", 0)),
                        "subjects": len(run.s.subjects), "image": f"{cams[0].width}x{cams[0].height}",
                        "doctor_errors": n_err, "doctor_warnings": n_warn, "train_frames": conv["train"],
                        "test_frames": conv["test"]}  # fmt: skip


def run_demo(
    out: str | os.PathLike = "runs/demo",
    *,
    quick: bool = False,
    seed: int = 0,
    fresh: bool = False,
    progress: bool = True,
    workers: int | None = None,
    print_fn: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run the demo; returns ``{"report": path, "timings": {...}, "tables": {...}, ...}``.

    ``out`` must be missing, an empty folder or a folder this demo made (it holds
    ``demo_state.json``): that one is resumed, or with ``fresh`` deleted first. Anything else (a
    file, a dataset, someone's files, the Human3.6M demo's folder without ``fresh``) raises
    :class:`OutFolderError`, and a ``seed`` below 0 :class:`~deepfuse.errors.ArgumentError`,
    both before anything is deleted or written."""
    say = print_fn or (lambda m: print(m, flush=True))
    settings = DemoSettings(quick, seed)  # a bad seed is refused before --fresh deletes anything
    out = _check_demo_out(out, "totalcapture", fresh)
    if fresh and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    _State(out / STATE_FILE).claim("totalcapture")
    run = _Run(out, settings, progress, workers, say)
    logging.getLogger("deepfuse").setLevel(logging.ERROR)
    say(f"deepfuse demo{' --quick' if quick else ''}: output in {out} (seed {seed})")
    run.stage("synth", 1, "generating a synthetic capture in the TotalCapture layout", lambda: _synth(run))
    run.stage("doctor", 2, "checking the dataset (deepfuse doctor)", lambda: _doctor(run))
    run.stage("convert", 3, "converting to shards: training split, test split (mattes packed, hull centres stored)",
              lambda: _convert(run))  # fmt: skip
    run.stage("train", 4, "training the small model, vision-only and fusion", lambda: _train(run))
    run.stage(
        "evaluate", 5, "evaluating both models on the test sequences (hull and gt centring)", lambda: _evaluate(run)
    )
    run.stage("report", 6, "writing the report", lambda: _report(run))
    info, timings = run.info, run.timings
    path = _write_report(out, run.s, timings, info)
    atomic_write_text(out / "demo_summary.json", json.dumps({"timings": timings, **info}, indent=2, default=str))
    total = time.perf_counter() - run.t_all
    h = info["tables"]["hull"]["methods"]
    say(f"\nunseen subjects, hull centring, MPJPE (21 joints): grid centre {_cell(h.get('grid_centre', {}).get('unseen_21'))} mm, "
        f"stage 2 vision-only {_cell(h.get('stage2_vision', {}).get('unseen_21'))} mm, "
        f"stage 2 fusion {_cell(h.get('stage2_fusion', {}).get('unseen_21'))} mm")  # fmt: skip
    say(f"report: {path}  (total {_fmt_s(total)})")
    return {"report": str(path), "timings": timings, "total_seconds": total, "tables": info["tables"],
            "train": info["train"]}  # fmt: skip


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``deepfuse demo``, defined in :mod:`deepfuse._cli_args` (argparse only, so
    that ``--help`` imports nothing heavy)."""
    from ._cli_args import configure_demo

    configure_demo(parser)


def run_cli(args: argparse.Namespace) -> int:
    """``deepfuse demo``: run :func:`run_demo` (or, with ``--dataset h36m``,
    :func:`deepfuse.demo_h36m.run_h36m_demo`) with the options parsed by :func:`configure_parser`
    (``out``, ``quick``, ``seed``, ``fresh``, ``no_progress``, ``workers``). Returns the exit
    status: 0 when it finished, 1 after printing a RuntimeError's message to stderr.

    Before anything runs: ``--workers`` with ``--dataset h36m`` (whose generator has no worker
    processes) raises :class:`~deepfuse.errors.ArgumentError` (exit 2), an unusable ``--out``
    :class:`OutFolderError` (exit 1, one line)."""
    dataset = getattr(args, "dataset", "totalcapture")
    if dataset == "h36m" and args.workers is not None:
        raise ArgumentError(
            "--workers: applies to --dataset totalcapture only (the Human3.6M archive is generated in one process)"
        )
    _check_demo_out(args.out or ("runs/demo_h36m" if dataset == "h36m" else "runs/demo"), dataset, args.fresh, "--out")
    if dataset == "h36m":
        from .demo_h36m import run_h36m_demo

        try:
            run_h36m_demo(args.out or "runs/demo_h36m", quick=args.quick, seed=args.seed, fresh=args.fresh,
                          progress=not args.no_progress, say=lambda m: print(m, flush=True))  # fmt: skip
        except RuntimeError as exc:
            print(str(exc), file=sys.stderr)
            return 1
        return 0
    try:
        run_demo(
            args.out or "runs/demo",
            quick=args.quick,
            seed=args.seed,
            fresh=args.fresh,
            progress=not args.no_progress,
            workers=args.workers,
        )
    except RuntimeError as exc:
        print(str(exc), file=sys.stderr)
        return 1
    return 0
