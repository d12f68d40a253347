"""``deepfuse live``: replay a recorded sequence as if it were live, and measure it.

Frame ``i`` "arrives" at ``t0 + i / fps`` (the capture's 60 Hz unless ``--fps``, which must be
0.001 Hz, a frame every 1000 s, to 1e9 Hz; checked before anything is loaded); it is read
(decoded from the matte videos), centred (tracked: the last stage-2 root, the hull for the first
frame), voxelised and run through the network, one frame at a time, through the tracker and model
of a :class:`deepfuse.Estimator`. With ``--no-throttle`` frames are taken as fast as they can be
processed. Reported: achieved Hz (timed frames / wall time) and per-stage latency percentiles
(:mod:`deepfuse.timing`: decode, centre, voxelise, stage 1, IMU-bone layer, stage 2, output;
the ONNX backend runs the network as one ``network`` stage). The first ``--warmup`` frames are
predicted but not timed; a ``--warmup`` not below the frames replayed (``--max-frames``, or the
sequence's length) is an error, since no frame would be left to time. With ``--out``, every file
the run will write there is checked before the replay starts (none may be a folder or lie below a
file, and the folder must accept new files), as ``deepfuse predict`` does; the track files are
``deepfuse predict``'s (:func:`deepfuse.outputs.write_outputs`), so weights that carry a confidence
calibration give the expected error of every joint there too (``expected_error_mm`` (N, J) mm in the
npz, ``<joint>_err_mm`` in the csv), with either backend. ``--backend onnx`` without ``--onnx``
first exports the network to ONNX (about 20 s) and says so on stderr, as ``deepfuse export`` does.

Python API (what ``benchmarks/inference.py`` uses too)::

    from deepfuse.live import replay
    result = replay(loaded, backend, seq, num_frames=100, throttle=False)
    result["hz"], result["stages"]["stage1"]["p50_ms"]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from ._argnames import argument_name, argument_names
from ._threads import set_cli_threads
from ._words import count as _count
from .errors import ArgumentError
from .timing import StageTimer, format_stage_table

__all__ = ["replay", "open_sequence", "format_replay", "run_cli", "MIN_FPS", "MAX_FPS"]

#: The replay rates accepted (Hz): a frame interval of 1 ns to 1000 s. Below, the arrival times
#: overflow ``time.sleep`` or amount to years of waiting.
MIN_FPS, MAX_FPS = 1e-3, 1e9


def _check_fps(fps: Any) -> float:
    """``fps`` as a float within :data:`MIN_FPS` .. :data:`MAX_FPS`, else :class:`ArgumentError`
    naming ``fps`` (``--fps`` on the command line, :func:`~deepfuse._argnames.argument_name`)."""
    try:
        rate = float(fps)
    except (TypeError, ValueError, OverflowError):
        rate = float("nan")
    if isinstance(fps, bool) or not MIN_FPS <= rate <= MAX_FPS:
        raise ArgumentError(
            f"{argument_name('fps', 'fps')}: expected a rate of {MIN_FPS:g} to {MAX_FPS:g} Hz (a frame interval of 1 ns to "
            f"{1 / MIN_FPS:g} s), got {fps!r}"
        )
    return rate


def open_sequence(root: Any, subject: int | None = None, sequence: str | None = None) -> Any:
    """The sequence to replay (TotalCapture or Human3.6M layout, :func:`deepfuse.predict.open_capture`):
    ``subject``/``sequence``, or the first one present (of the subject, when only it is given)."""
    from .predict import open_capture

    seqs, _, _ = open_capture(root, subjects=None if subject is None else [subject],
                              sequences=None if sequence is None else [sequence])  # fmt: skip
    return seqs[0]


def _frames_to_replay(total: int, num_frames: int | None, warmup: int) -> tuple[int, int]:
    """``(n, warm)``: the frames to replay of a sequence of ``total`` (``num_frames``, None: all)
    and the warm-up frames among them. :class:`ArgumentError` when there is no frame to replay,
    for a negative ``warmup``, and when ``warmup >= n`` (no frame would be left to time; the
    message gives both numbers)."""
    n = total if num_frames is None else min(int(num_frames), total)
    if n < 1:
        raise ArgumentError(
            f"{argument_name('num_frames', 'num_frames')}: the sequence has {_count(total, 'frame')}, nothing to replay"
        )
    try:
        warm = int(warmup)
    except (TypeError, ValueError):
        warm = -1
    if isinstance(warmup, bool) or warm != warmup or warm < 0:
        raise ArgumentError(f"{argument_name('warmup', 'warmup')}: expected a number of frames >= 0, got {warmup!r}")
    if warm >= n:
        frames = argument_name("num_frames", "num_frames")
        why = f"{frames} {num_frames}" if num_frames is not None and n == int(num_frames) else "the whole sequence"
        raise ArgumentError(
            f"{argument_name('warmup', 'warmup')}: {warm} must be less than the {_count(n, 'frame')} replayed ({why}): "
            "warm-up frames are not timed, so no frame would be left to time"
        )
    return n, warm


def replay(loaded: Any, backend: Any, seq: Any, *, num_frames: int | None = None, fps: float | None = None,
           throttle: bool = True, warmup: int = 2, center: str = "tracked", num_threads: int | None = None,
           voxeliser: str = "auto") -> dict:  # fmt: skip
    """Run frames ``0 .. num_frames-1`` of ``seq`` one by one as they would arrive live.

    backend : :func:`deepfuse.predict.make_backend`. fps : arrival rate (default the capture's:
    60 Hz TotalCapture, 50 Hz Human3.6M), :data:`MIN_FPS` to :data:`MAX_FPS` Hz (else
    :class:`ArgumentError`).
    throttle : wait for each frame's arrival time (False: as fast as possible). warmup : frames
    at the start that are predicted but not timed (JIT, caches); it must be less than the frames
    replayed (else :class:`ArgumentError`, so a cold frame is never reported as the rate).
    center : ``tracked`` or ``hull``.
    voxeliser : ``auto``, ``rust`` or ``torch`` (:class:`deepfuse.Estimator`).
    Returns ``{"hz", "fps", "capture_fps", "throttled", "frames", "timed_frames", "late_frames",
    "stages", "stage2", "stage1", "centers", "confidence", "expected_error", "frame_indices"}``:
    ``expected_error`` (n, J) mm is the weights' calibrated expected error of each joint (NaN when
    the weights carry no confidence calibration), as :func:`deepfuse.predict.run_frames` gives
    it; ``fps`` is the
    replay (arrival) rate, ``capture_fps`` the sequence's own, which the written track files and
    video keep whatever ``fps`` was (frame ``i`` is at ``i / capture_fps`` s); ``stages`` is
    :meth:`StageTimer.summary` of the timed frames; ``late_frames`` counts timed frames that
    finished after the next frame had arrived.
    """
    from .inference import Estimator
    from .predict import FRAME_RATE, run_frames
    from .skeleton import TC_ROOT

    capture = float(getattr(seq, "frame_rate", FRAME_RATE))
    rate = capture if fps is None else _check_fps(fps)
    n, warm = _frames_to_replay(seq.num_frames, num_frames, warmup)
    cams = seq.matte_cameras
    est = Estimator(loaded, cams, center="previous" if center == "tracked" else "hull", device=loaded.device,
                    num_threads=num_threads, voxeliser=voxeliser)  # fmt: skip
    bq = None if loaded.config.vision_only else np.asarray(seq.bone_quats, dtype=np.float64)
    timer, scratch = StageTimer(loaded.device), StageTimer(loaded.device)
    keep: dict[str, list[np.ndarray]] = {k: [] for k in ("stage1", "stage2", "centers", "confidence", "expected_error")}
    late, it, t0 = 0, seq.iter_mattes(0, n), None
    for i in range(n):
        tm = timer if i >= warm else scratch
        if i == warm:
            t0 = time.perf_counter()
        if throttle and t0 is not None:
            wait = t0 + (i - warm) / rate - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
        tm.start_frame()
        with tm("decode"):
            m = next(it)
        with tm("centre"):
            c = est.tracker.center(m)
        out = run_frames(loaded, backend, cams, [m], None if bq is None else bq[i : i + 1], c[None], tm,
                         num_threads=num_threads, estimator=est)  # fmt: skip
        est.tracker.update(out["stage2"][0, TC_ROOT])
        tm.end_frame()
        if t0 is not None and time.perf_counter() > t0 + (i - warm + 1) / rate:
            late += 1
        for k in keep:
            keep[k].append(out[k])
    wall = time.perf_counter() - t0 if t0 is not None else 0.0
    timed = n - warm
    res: dict[str, Any] = {k: np.concatenate(v) for k, v in keep.items()}
    res.update(hz=timed / wall if wall > 0 else float("nan"), fps=rate, capture_fps=capture, throttled=bool(throttle), frames=n,
               timed_frames=timed, late_frames=late, stages=timer.summary(), frame_indices=np.arange(n),
               voxeliser=est.voxeliser)  # fmt: skip
    return res


def format_replay(res: dict, *, label: str = "") -> str:
    """The live report: achieved Hz, the processing capacity, and the per-stage table."""
    total = res["stages"].get("total", {})
    cap = 1e3 / total["mean_ms"] if total.get("mean_ms") else float("nan")
    mode = f"throttled to {res['fps']:.0f} Hz" if res["throttled"] else "no throttle"
    head = (f"{label}achieved {res['hz']:.1f} Hz over {_count(res['timed_frames'], 'timed frame')} ({mode}; "
            f"{_count(res['frames'] - res['timed_frames'], 'warm-up frame')} not timed); capacity {cap:.1f} Hz "
            f"(1 / mean latency); {_count(res['late_frames'], 'frame')} finished after the next one arrived")  # fmt: skip
    return head + "\n" + format_stage_table(res["stages"], "latency per frame, ms")


def _json_ready(res: dict) -> dict:
    return {k: v for k, v in res.items() if not isinstance(v, np.ndarray)}


def _track_name(seq: Any) -> str:
    """The stem of a sequence's output files: ``S<subject>_<sequence>``."""
    return f"S{seq.subject}_{seq.sequence}"


def _check_targets(out: Path, name: str, *, render: bool, export_onnx: bool) -> None:
    """Every file :func:`run_cli` writes into ``out`` can be written (none is a folder, no parent
    is a file, the nearest existing folder accepts a new file): checked before the replay, as
    ``deepfuse predict`` does, so the error names ``--out`` and the file rather than a temporary
    file after the whole replay. :class:`~deepfuse.errors.OutputPathError` otherwise (exit 1)."""
    from ._atomic import check_target
    from .outputs import FORMATS

    files = [f"{name}.{ext}" for ext in (*FORMATS, *(("mp4",) if render else ()))] + ["live.json"]
    if export_onnx:  # make_backend exports the graph into out
        files.append("model.onnx")
    where = argument_name("out", "out")  # "--out" (run_cli's CLI_NAMES)
    for i, f in enumerate(files):
        check_target(out / f, where, writable=i == 0)  # one folder: probed once


def _write_out(out: Path, res: dict, seq: Any, loaded: Any, args: argparse.Namespace) -> dict[str, str]:
    from ._atomic import atomic_write_json
    from .predict import _write_track, joint_names, render_cameras, render_video

    name = _track_name(seq)
    track = {"stage2": res["stage2"], "frames": res["frame_indices"], "centers": res["centers"],
             "confidence": res["confidence"], "expected_error": res.get("expected_error")}  # fmt: skip
    rate = res["capture_fps"]  # the capture's time line, not the replay's (--fps)
    files = _write_track(out, name, joint_names(loaded.spec), track, rate)
    if args.render:
        show = render_cameras(args.render_cameras, len(seq.matte_cameras))
        files["mp4"] = str(render_video(seq, res["frame_indices"], res["stage2"], out / f"{name}.mp4", show, rate))
    atomic_write_json(out / "live.json", {**_json_ready(res), "sequence": name, "files": files})
    return files


#: The arguments of the library calls by the names a ``deepfuse live`` user typed them (its errors
#: name these: ``--out: f is a file, not a folder``; the Python API keeps ``out: ...``)
CLI_NAMES = {"out": "--out", "onnx": "--onnx", "device": "--device", "render_cameras": "--render-cameras",
             "fps": "--fps", "warmup": "--warmup", "num_frames": "--max-frames", "weights": "--weights"}  # fmt: skip


def run_cli(args: argparse.Namespace) -> int:
    """``deepfuse live``: replay ``args.subject``/``args.sequence`` of ``args.root`` through
    ``args.weights`` (:func:`replay`) and print the rate and per-stage latencies (``--json``: one
    JSON line); with ``--out``, also write the track, ``live.json`` and (``--render``) an mp4.
    Returns 0. Option values that can be checked alone (``--render`` without ``--out``,
    ``--render-cameras`` without ``--render``, ``--onnx`` without ``--backend onnx``, ``--fps``,
    also with ``--no-throttle``, ``--max-frames`` against ``--warmup``) raise
    :class:`~deepfuse.errors.ArgumentError` before anything is loaded (exit 2 from the ``deepfuse``
    command); missing or bad data raise a :class:`~deepfuse.errors.DeepfuseError` or OSError (exit 1).
    Errors about an argument name the option (:data:`CLI_NAMES`: ``--out``), not the Python parameter."""
    with argument_names(CLI_NAMES):
        return _run_cli(args)


def _run_cli(args: argparse.Namespace) -> int:
    from .inference import load_model
    from .predict import (
        _check_cli_options,
        _onnx_device,
        _output_folder,
        make_backend,
        render_cameras,
    )

    # option dependencies (--onnx, --render-cameras, --render without --out, --fps with --no-throttle)
    _check_cli_options(args)
    if args.fps is not None:
        _check_fps(args.fps)  # before anything is loaded
    set_cli_threads(args.threads)
    out = _output_folder(args.out) if args.out else None
    if args.max_frames is not None:
        _frames_to_replay(args.max_frames, args.max_frames, args.warmup)  # before anything is loaded
    loaded = load_model(args.weights, _onnx_device(args.device) if args.backend == "onnx" else args.device)
    seq = open_sequence(args.root, args.subject, args.sequence)
    _frames_to_replay(seq.num_frames, args.max_frames, args.warmup)  # before the backend (an ONNX export) is made
    if len(seq.cameras) != loaded.spec.num_cameras:
        raise ArgumentError(f"{args.root}: {len(seq.cameras)} cameras, the model takes {loaded.spec.num_cameras}")
    if args.render:
        render_cameras(args.render_cameras, len(seq.cameras))  # checked before the replay
    if out is not None:
        _check_targets(out, _track_name(seq), render=args.render, export_onnx=args.backend == "onnx" and not args.onnx)
        out.mkdir(parents=True, exist_ok=True)
    if args.backend == "onnx" and not args.onnx:  # as deepfuse export says: the export is long and silent
        where = out / "model.onnx" if out is not None else "a temporary folder"
        print(f"deepfuse live: exporting the network to ONNX first (about 20 s), into {where} ...", file=sys.stderr,
              flush=True)  # fmt: skip
    backend = make_backend(loaded, args.backend, onnx=args.onnx, workdir=out, threads=args.threads)
    res = replay(loaded, backend, seq, num_frames=args.max_frames, fps=args.fps, throttle=not args.no_throttle,
                 warmup=args.warmup, center=args.center, num_threads=args.threads, voxeliser=args.voxeliser)  # fmt: skip
    label = (f"S{seq.subject} {seq.sequence}, backend {backend.name}, device {loaded.device}, centre {args.center}, "
             f"voxeliser {res['voxeliser']}: ")  # fmt: skip
    if args.json:
        print(json.dumps({**_json_ready(res), "sequence": _track_name(seq), "backend": backend.name}))
    else:
        print(format_replay(res, label=label))
    if out is not None:
        files = _write_out(out, res, seq, loaded, args)
        print(f"outputs in {out}: {', '.join(sorted(files))}, live.json", file=sys.stderr if args.json else sys.stdout)
    seq.close()
    return 0
