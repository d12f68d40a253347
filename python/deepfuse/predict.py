"""``deepfuse predict``: joint positions from a capture that has no ground truth.

Input: trained weights and a TotalCapture-layout root with ``calibration.cal``, ``imu/`` and
``mattes/`` (``vicon/`` may be missing), or a Human3.6M-layout root (``S<n>/MySegmentsMat``; the
``D3_Positions`` poses may be missing; no IMUs, so a vision-only 4-camera model; 50 Hz). Per
sequence ``S<n>_<seq>`` (spaces of Human3.6M names as ``_``) it writes, into ``--out``:

* ``S<n>_<seq>.npz`` / ``.csv`` / ``.c3d``: stage-2 joints per frame in world mm (+z up), the
  joint names, the frame indices, the grid centre per frame and the per-joint confidence
  (:mod:`deepfuse.outputs`, :func:`deepfuse.confidence.heatmap_confidence` of the stage-2 heatmaps);
* ``S<n>_<seq>.mp4`` with ``--render`` (skeleton over 1-4 cameras' mattes + a 3D view);
* a Rerun recording with ``--rerun OUT.rrd`` (one file per sequence when there are several:
  ``OUT_S<n>_<seq>.rrd``);
* ``summary.json``: what ran (weights, backend, centring, device), frames and files per
  sequence, throughput and the per-stage time table (:mod:`deepfuse.timing`).

``--score`` also compares with the ground truth where the root has it (it is an error on a
capture without ``vicon/``): ``confidence_vs_error.json`` (Spearman and Pearson correlation of
confidence and per-joint error, binned errors) and ``confidence_vs_error.png``; with weights that
carry a confidence calibration also ``expected_vs_error.png`` (expected against actual error).

Centring (``--center``): ``hull`` (each frame's coarse visual hull, frames batched
``--batch-size`` at a time) or ``tracked`` (the last frame's stage-2 root, the hull for the first
frame; inherently frame by frame). Backends (``--backend``): ``torch`` (PyTorch, the device of
``--device``) or ``onnx`` (onnxruntime on the CPU, the whole network including the IMU-bone layer
as one graph from :func:`deepfuse.onnx_export.export_onnx`; ``--onnx FILE`` reuses an export).

Python API::

    from deepfuse.predict import predict_capture
    summary = predict_capture("model.safetensors", "capture_root", "poses/", center="hull")
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import sys
import tempfile
import time
import weakref
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ._argnames import argument_name, argument_names
from ._threads import set_cli_threads
from .errors import ArgumentError, FormatError, MissingInputError
from .timing import StageTimer, staged_forward

__all__ = ["TorchBackend", "OnnxBackend", "make_backend", "run_frames", "predict_sequence", "predict_capture",
           "render_video", "CENTER_MODES", "BACKENDS", "FRAME_RATE"]  # fmt: skip

log = logging.getLogger(__name__)

#: ``--center`` choices of predict and live (``previous`` is accepted as ``tracked``).
CENTER_MODES: tuple[str, ...] = ("tracked", "hull")


def _center_mode(center: str) -> str:
    """``center`` checked against :data:`CENTER_MODES` (``previous``, the Estimator's and the
    evaluation's name for tracking, is taken as ``tracked``)."""
    c = "tracked" if center == "previous" else center
    if c not in CENTER_MODES:
        raise ArgumentError(f"center: expected one of {', '.join(CENTER_MODES)} (or previous), got {center!r}")
    return c


#: The inference backends :func:`make_backend` builds.
BACKENDS: tuple[str, ...] = ("torch", "onnx")
#: TotalCapture's frame rate (mattes, IMU and Vicon), Hz.
FRAME_RATE = 60.0


# ------------------------------------------------------------------------------------------------
# Backends: the network on one ModelInput
# ------------------------------------------------------------------------------------------------


class TorchBackend:
    """The PyTorch network of a :class:`~deepfuse.inference.LoadedModel`, timed per stage
    (``stage1``, ``imu_bones``, ``stage2``); bfloat16 autocast on CUDA unless ``amp=False``."""

    name = "torch"

    def __init__(self, loaded: Any, amp: Any = None) -> None:
        from .inference import amp_dtype

        self.loaded = loaded
        self.amp = amp_dtype(amp, loaded.device)

    def __call__(self, inp: Any, timer: StageTimer) -> dict[str, torch.Tensor]:
        from .inference import autocast

        with torch.inference_mode(), autocast(inp.mcv.device, self.amp):
            return staged_forward(self.loaded.model, inp.mcv, inp.bone_dirs, timer)


class OnnxBackend:
    """An exported graph (:class:`deepfuse.onnx_export.OnnxDeepFuse`, onnxruntime CPU) standing in
    for the PyTorch network; timed as one ``network`` stage. The graph must carry ``heatmaps2``
    (exported without ``--no-heatmaps``) for the per-joint confidence."""

    name = "onnx"

    def __init__(self, runner: Any, loaded: Any, path: Path) -> None:
        if runner.config != loaded.config:
            raise ArgumentError(
                f"{argument_name('onnx', 'onnx')}: {path} holds another network configuration than the weights {loaded.path}"
            )
        if "heatmaps2" not in runner.output_names:
            raise ArgumentError(
                f"{argument_name('onnx', 'onnx')}: {path} has no heatmaps2 output (export it without --no-heatmaps)"
            )
        self.runner, self.loaded, self.path = runner, loaded, Path(path)

    def __call__(self, inp: Any, timer: StageTimer) -> dict[str, torch.Tensor]:
        with timer("network"):
            args = [inp.mcv.detach().float().cpu().numpy()]
            if not self.loaded.config.vision_only:
                args.append(inp.bone_dirs.detach().float().cpu().numpy())
            out = self.runner(*args)
        return {k: torch.from_numpy(np.asarray(v)) for k, v in out.items()}


def _onnx_agrees(backend: OnnxBackend, atol: float = 1e-2) -> float:
    """Max |j2 difference| (mm) between the graph and the weights on one random input."""
    cfg = backend.loaded.config
    g = torch.Generator().manual_seed(0)
    r = cfg.input_resolution
    mcv = (torch.rand(1, cfg.num_cameras, r, r, r, generator=g) < 0.2).float()
    dirs = (
        None if cfg.vision_only else torch.nn.functional.normalize(torch.randn(1, cfg.num_imus, 3, generator=g), dim=-1)
    )
    model = backend.loaded.model
    with torch.inference_mode():
        want = model(mcv.to(backend.loaded.device), None if dirs is None else dirs.to(backend.loaded.device))["j2"]
    args = [mcv.numpy()] + ([] if dirs is None else [dirs.numpy()])
    got = backend.runner(*args)["j2"]
    diff = float(np.abs(got - want.float().cpu().numpy()).max())
    if not diff <= atol:
        raise ArgumentError(
            f"{argument_name('onnx', 'onnx')}: {backend.path} does not reproduce the weights {backend.loaded.path} "
            f"(j2 differs by {diff:.3g} mm on a test input): was it exported from other weights?"
        )
    return diff


def make_backend(loaded: Any, backend: str = "torch", *, onnx: Any = None, workdir: Any = None,
                 threads: int | None = None) -> Any:  # fmt: skip
    """The backend ``"torch"`` or ``"onnx"`` for ``loaded``.

    onnx : an ONNX file exported from these weights (checked: same configuration, same joints on
    a test input within 0.01 mm); None exports one into ``workdir`` (default: a temporary folder,
    removed when the backend is garbage-collected or the process exits, and at once if the
    export or its check fails). threads : onnxruntime intra-op threads (None: its default).
    """
    if backend == "torch":
        return TorchBackend(loaded)
    if backend != "onnx":
        raise ArgumentError(f"backend: expected one of {BACKENDS}, got {backend!r}")
    from .onnx_export import OnnxDeepFuse, export_onnx

    scratch: Path | None = None
    if onnx is None:
        if workdir is None:
            folder = scratch = Path(tempfile.mkdtemp(prefix="deepfuse-onnx-"))
        else:
            folder = Path(workdir)
            folder.mkdir(parents=True, exist_ok=True)
        log.info("exporting %s to ONNX in %s", loaded.path, folder)
    try:
        if onnx is None:
            onnx = export_onnx(loaded.model, folder / "model.onnx")
        path = Path(onnx)
        if not path.is_file():
            raise MissingInputError(f"{argument_name('onnx', 'onnx')}: no ONNX file at {path}")
        runner = OnnxDeepFuse(path, threads=threads)
        runner.session = _session_without_spinning(path, threads)
        b = OnnxBackend(runner, loaded, path)
        _onnx_agrees(b)
    except BaseException:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)
        raise
    if scratch is not None:  # the session holds the graph in memory; the file is only named in messages
        weakref.finalize(b, shutil.rmtree, scratch, ignore_errors=True)
    return b


def _onnx_device(device: Any) -> str:
    """The device of the ONNX backend, always ``"cpu"`` (it runs onnxruntime's CPU provider only).

    ``device`` None, ``"auto"`` or a CPU device is accepted; any other (``--device cuda``,
    whether or not CUDA is available) raises :class:`ArgumentError` naming ``--device``, rather
    than running silently on the CPU.
    """
    if device is None or (isinstance(device, str) and device.strip().lower() in ("auto", "")):
        return "cpu"
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError) as exc:
        raise ArgumentError(
            f"{argument_name('device', 'device')}: expected cpu, cuda or cuda:N, got {device!r}"
        ) from exc
    if dev.type != "cpu":
        raise ArgumentError(
            f"--device {device} cannot be used with --backend onnx, which runs on the CPU only "
            "(onnxruntime's CPUExecutionProvider); leave --device out, or use --backend torch"
        )
    return "cpu"


def _session_without_spinning(path: Path, threads: int | None) -> Any:
    """An onnxruntime CPU session whose idle threads sleep instead of spinning: in a pipeline
    the spinning threads of one run took the cores from the voxeliser and from PyTorch's
    confidence computation between runs (measured: the "output" stage 10x slower on 2 cores)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    if threads is not None:
        opts.intra_op_num_threads = int(threads)
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


# ------------------------------------------------------------------------------------------------
# Frames -> joints
# ------------------------------------------------------------------------------------------------


def run_frames(loaded: Any, backend: Any, cameras: Sequence[Any], mattes: Sequence[Any], bone_quats: Any,
               centers: Any, timer: StageTimer, *, num_threads: int | None = None,
               estimator: Any = None) -> dict[str, np.ndarray]:  # fmt: skip
    """Voxelise ``mattes`` around ``centers``, run ``backend`` and map back to the world.

    mattes : n frames of K mattes; bone_quats : (n, 13, 4) w-first (None for a vision-only
    model); centers : (n, 3) grid centres, mm. Stages timed: ``voxelise`` (MCV + pooling), the
    backend's, and ``output`` (world mm + confidence). Returns ``stage1``, ``stage2`` (n, J, 3)
    float64 world mm, ``centers`` (n, 3), ``confidence`` (n, J) in [0, 1], ``expected_error``
    (n, J) mm (NaN when the weights carry no confidence calibration) and ``mcv``
    (n, K, R, R, R) uint8 on the spec's grid. estimator : a :class:`deepfuse.Estimator` whose
    voxeliser (Rust, or PyTorch on the model's device) makes the volumes; None: the Rust kernel.
    """
    from .inference import confidence_outputs, model_input, voxelise
    from .sample import Sample

    spec, cfg = loaded.spec, loaded.config
    c = np.asarray(centers, dtype=np.float64).reshape(len(mattes), 3)
    use_q = bone_quats is not None and not cfg.vision_only
    with timer("voxelise"):
        cams = tuple(cameras)
        samples = [Sample(0, "predict", t, cameras=cams, mattes=m, center=c[t],
                          bone_quats=np.asarray(bone_quats[t]) if use_q else None) for t, m in enumerate(mattes)]  # fmt: skip
        if estimator is None:
            vol = voxelise(samples, spec, num_threads=num_threads)
        else:
            vol = estimator.make_volumes(samples)
        samples = [s.replace(mcv=v, mattes=None) for s, v in zip(samples, vol)]
        inp = model_input(samples, spec, cfg, loaded.device, num_threads=num_threads)
    out = backend(inp, timer)
    with timer("output"):
        res = {"stage1": inp.to_world(out["j1"]), "stage2": inp.to_world(out["j2"]), "centers": inp.centers,
               **confidence_outputs(loaded, out["heatmaps2"])}  # fmt: skip
    res.setdefault("expected_error", np.full(res["confidence"].shape, np.nan))
    res["mcv"] = vol.cpu().numpy() if isinstance(vol, torch.Tensor) else vol
    return res


def _frames(seq: Any, frames: np.ndarray, timer: StageTimer) -> Iterator[tuple[int, Any]]:
    """``(frame, mattes)`` of the wanted ``frames`` (sorted), decoding the sequence in order."""
    if frames.size == 0:
        return
    wanted = set(frames.tolist())
    it = seq.iter_mattes(0, int(frames[-1]) + 1)
    for f in range(int(frames[-1]) + 1):
        with timer("decode"):
            m = next(it)
        if f in wanted:
            yield f, m


def predict_sequence(loaded: Any, backend: Any, seq: Any, frames: np.ndarray, *, center: str = "hull",
                     batch_size: int = 16, timer: StageTimer | None = None, num_threads: int | None = None,
                     on_batch: Callable[[list[int], list[Any], dict], None] | None = None,
                     voxeliser: str = "auto") -> dict[str, np.ndarray]:  # fmt: skip
    """Predict ``frames`` of a :class:`~deepfuse.data.totalcapture.TCSequence`.

    center : ``hull`` (batches of ``batch_size`` frames, each centred on its hull) or ``tracked``
    (frame by frame through :class:`deepfuse.Estimator`'s tracker). ``on_batch(frames, mattes,
    result)`` sees every batch (Rerun logging, progress). Returns ``frames`` (N,) and the arrays
    of :func:`run_frames` concatenated (without ``mcv``).
    """
    from .inference import Estimator
    from .skeleton import TC_ROOT

    center = _center_mode(center)
    timer = timer or StageTimer(loaded.device)
    cams = seq.matte_cameras
    est = Estimator(loaded, cams, center="previous" if center == "tracked" else "hull", device=loaded.device,
                    num_threads=num_threads, voxeliser=voxeliser)  # fmt: skip
    bq = None if loaded.config.vision_only else np.asarray(seq.bone_quats, dtype=np.float64)
    parts: dict[str, list[np.ndarray]] = {
        k: [] for k in ("stage1", "stage2", "centers", "confidence", "expected_error")
    }
    done: list[int] = []

    def flush(chunk: list[tuple[int, Any]]) -> None:
        fs, ms = [f for f, _ in chunk], [m for _, m in chunk]
        q = None if bq is None else bq[fs]
        if center == "tracked":
            with timer("centre"):
                cs = est.tracker.center(ms[0])[None]
        else:
            with timer("centre"):
                cs = np.stack([r.center for r in est.tracker.centerer.batch(ms)])
        out = run_frames(loaded, backend, cams, ms, q, cs, timer, num_threads=num_threads, estimator=est)
        if center == "tracked":
            est.tracker.update(out["stage2"][0, TC_ROOT])
        for k in parts:
            parts[k].append(out[k])
        done.extend(fs)
        if on_batch is not None:
            on_batch(fs, ms, out)

    step = 1 if center == "tracked" else max(int(batch_size), 1)
    chunk: list[tuple[int, Any]] = []
    for f, m in _frames(seq, np.asarray(frames, dtype=np.int64), timer):
        chunk.append((f, m))
        if len(chunk) == step:
            flush(chunk)
            chunk = []
    if chunk:
        flush(chunk)
    j = loaded.spec.num_joints
    empty = {
        "stage1": (0, j, 3),
        "stage2": (0, j, 3),
        "centers": (0, 3),
        "confidence": (0, j),
        "expected_error": (0, j),
    }
    res = {k: np.concatenate(v) if v else np.zeros(empty[k]) for k, v in parts.items()}
    res["frames"] = np.asarray(done, dtype=np.int64)
    return res


# ------------------------------------------------------------------------------------------------
# A whole capture
# ------------------------------------------------------------------------------------------------


class H36MSequenceView:
    """One Human3.6M trial seen through the interface :func:`predict_sequence` uses (that of
    :class:`~deepfuse.data.totalcapture.TCSequence`): no IMUs, 50 Hz, ground truth optional."""

    frame_rate = 50.0

    def __init__(self, ds: Any, seq: Any) -> None:
        self.ds, self.seq = ds, seq
        self.subject, self.sequence = seq.subject, seq.name.replace(" ", "_")
        calib = ds.calibration[seq.subject]
        self.matte_cameras = [calib[c] for c in ds._channels(seq)]
        self.cameras = self.matte_cameras

    @property
    def num_frames(self) -> int:
        return self.ds.num_frames(self.seq.subject, self.seq.name)

    @property
    def bone_quats(self) -> Any:
        raise ArgumentError(f"{self.seq.label}: Human3.6M has no IMUs; predict it with a vision-only model")

    @property
    def has_ground_truth(self) -> bool:
        return self.seq.pose_path is not None

    @property
    def joints(self) -> np.ndarray:
        """(N, 17, 3) ground truth, mm (FormatError without a pose file)."""
        from .skeleton import H36M_17

        return np.asarray(self.ds.poses(self.seq.subject, self.seq.name))[: self.num_frames][:, list(H36M_17)]

    @property
    def mismatches(self) -> list[str]:
        return [m for m in self.ds.issues if m.startswith(self.seq.label)]

    def iter_mattes(self, start: int = 0, stop: int | None = None) -> Iterator[Any]:
        stop = self.num_frames if stop is None else min(int(stop), self.num_frames)
        for f in range(int(start), stop):
            yield self.ds.record(self.seq.subject, self.seq.name, f).mattes

    def close(self) -> None:
        pass


def is_h36m_root(root: Any) -> bool:
    """True for a Human3.6M-layout folder (``S<n>/MySegmentsMat``), False for TotalCapture's."""
    p = Path(root)
    return p.is_dir() and any(d.is_dir() and (d / "MySegmentsMat").is_dir() for d in p.glob("S*"))


def open_capture(root: Any, *, calibration: Any = None, split: str = "all", subjects: Any = None,
                 sequences: Any = None) -> tuple[list[Any], float, int]:  # fmt: skip
    """The sequences to predict of a TotalCapture- or Human3.6M-layout root (ground truth not
    needed), their frame rate (Hz) and camera count. calibration : Human3.6M only (default: the
    ``camera-parameters.json`` / ``cameras.h5`` in the root)."""
    from .data.totalcapture import TotalCapture

    if is_h36m_root(root):
        from .data.h36m import H36M

        if split not in (None, "all"):  # not silently ignored: the TotalCapture splits mean nothing here
            raise ArgumentError(
                f"{argument_name('split', 'split')}: {split!r} is a TotalCapture split; a Human3.6M root takes none "
                "(the protocols' subjects are convert's p1_*/p2_* splits): select with subjects and sequences"
            )
        ds = H36M(root, calibration, require_poses=False, subjects=subjects)
        want = None if sequences is None else {str(q).lower().replace("_", " ") for q in sequences}
        seqs = [H36MSequenceView(ds, q) for q in ds.sequences if want is None or q.name.lower() in want]
        if not seqs:
            raise FormatError("no Human3.6M sequence with mattes to predict (S<n>/MySegmentsMat/ground_truth_bs)", root)
        return seqs, H36MSequenceView.frame_rate, len(seqs[0].matte_cameras)
    tc = TotalCapture(root, missing_camera="mask")
    pairs = select_sequences(tc, split=split, subjects=subjects, sequences=sequences)
    return [tc.open(s, q) for s, q in pairs], FRAME_RATE, len(tc.cameras)


def skeleton_parents(num_joints: int) -> tuple[int, ...] | None:
    """Parent of each output joint for drawing: None (the TotalCapture default) for 21 joints;
    for Human3.6M's 17, each joint's nearest ancestor among the 17 in the 32-joint tree."""
    from . import skeleton

    if num_joints != len(skeleton.H36M_17):
        return None
    pos = {j: i for i, j in enumerate(skeleton.H36M_17)}
    out = []
    for j in skeleton.H36M_17:
        p = skeleton.H36M_PARENTS32[j]
        while p >= 0 and p not in pos:
            p = skeleton.H36M_PARENTS32[p]
        out.append(pos[p] if p >= 0 else -1)
    return tuple(out)


def joint_names(spec: Any) -> tuple[str, ...]:
    """The joint names of a model's outputs (TotalCapture 21 or Human3.6M 17)."""
    from . import skeleton

    if spec.num_joints == len(skeleton.TC_JOINTS):
        return tuple(skeleton.TC_JOINTS)
    if spec.num_joints == len(skeleton.H36M_17_NAMES):
        return tuple(n.replace(" ", "") for n in skeleton.H36M_17_NAMES)
    return tuple(f"joint{i}" for i in range(spec.num_joints))


def frame_indices(num_frames: int, stride: int = 1, max_frames: int | None = None) -> np.ndarray:
    """Frames ``0, stride, 2 stride, ...`` below ``num_frames``, at most ``max_frames`` of them."""
    if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
        raise ArgumentError(f"{argument_name('stride', 'stride')}: expected a positive integer, got {stride!r}")
    if max_frames is not None and (isinstance(max_frames, bool) or int(max_frames) < 1):
        raise ArgumentError(
            f"{argument_name('max_frames', 'max_frames')}: expected a positive integer, got {max_frames!r}"
        )
    return np.arange(0, int(num_frames), int(stride), dtype=np.int64)[:max_frames]


def select_sequences(tc: Any, *, split: str = "all", subjects: Any = None, sequences: Any = None) -> list:
    """(subject, sequence) pairs of a :class:`~deepfuse.data.TotalCapture` root: ``split``
    (``all`` or a standard split), then only ``subjects`` / ``sequences`` when given."""
    from .data.totalcapture import SPLITS

    if split not in (None, "all", *SPLITS):
        raise ArgumentError(f"split: unknown split {split!r}; expected one of all, {', '.join(SPLITS)}")
    pairs = tc.sequences() if split in (None, "all") else tc.split(split)
    if subjects is not None:
        pairs = [p for p in pairs if p[0] in {int(s) for s in subjects}]
    if sequences is not None:
        pairs = [p for p in pairs if p[1] in {str(q).lower() for q in sequences}]
    if not pairs:
        raise FormatError(
            f"no sequence to predict (split {split}, subjects {subjects or 'all'}, sequences {sequences or 'all'}); "
            "expected imu/ and mattes/ folders in the TotalCapture layout",
            tc.root,
        )
    return pairs


def render_cameras(numbers: Sequence[int] | None, num_cameras: int, *, what: str = "render_cameras") -> list[int]:
    """0-based indices of the cameras to render from 1-based ``numbers`` (default: up to 4
    cameras spread evenly over the K). ArgumentError for a number out of range or not 1-4 of them,
    naming ``what`` (the caller's parameter; ``--render-cameras`` on the command line)."""
    if numbers is None:
        k = min(4, num_cameras)
        return sorted({int(round(x)) for x in np.linspace(0, num_cameras - 1, k)})
    idx = [int(n) - 1 for n in numbers]
    if not 1 <= len(idx) <= 4 or any(not 0 <= i < num_cameras for i in idx) or len(set(idx)) != len(idx):
        raise ArgumentError(
            f"{argument_name('render_cameras', what)}: expected 1-4 distinct camera numbers in 1..{num_cameras}, got {list(numbers)}"
        )
    return idx


class _Recorder:
    """Logs every predicted batch of one sequence to a Rerun recording."""

    def __init__(self, path: Path, loaded: Any, cams: Sequence[Any], fps: float, bq: Any) -> None:
        from .geometry import bone_directions_local
        from .rerun_log import RerunRecorder
        from .weights import bone_table_or_default

        self.rec = RerunRecorder(path, cams, fps=fps, parents=skeleton_parents(loaded.spec.num_joints))
        self.loaded, self.bq = loaded, bq
        self._dirs = lambda q: bone_directions_local(q, 0.0, bone_table_or_default(loaded.spec))

    def __call__(self, frames: list[int], mattes: list[Any], out: dict) -> None:
        spec, cfg = self.loaded.spec, self.loaded.config
        start = list(cfg.imu_bone_start)
        for i, f in enumerate(frames):
            grid = spec.grid(out["centers"][i], 0.0)
            rays = {}
            if self.bq is not None:
                rays = {"bone_starts": out["stage1"][i][start], "bone_dirs": self._dirs(self.bq[f])}
            self.rec.log_frame(f, mattes=mattes[i], grid=grid, mcv=out["mcv"][i], hull=out["mcv"][i].min(axis=0),
                               stage1=out["stage1"][i], stage2=out["stage2"][i], **rays)  # fmt: skip


def _rerun_path(rerun: Any, name: str, several: bool) -> Path:
    p = Path(rerun)
    return p.with_name(f"{p.stem}_{name}{p.suffix or '.rrd'}") if several else p


def render_video(seq: Any, frames: np.ndarray, pred: np.ndarray, path: Path, show: list[int], fps: float,
                 gt: Any = None) -> Path:  # fmt: skip
    """An mp4 of ``pred`` (N, J, 3) world mm (and ``gt``, drawn underneath) over the mattes of
    ``frames`` of ``seq`` (decoded again), cameras ``show`` (0-based) side by side + a 3D view."""
    from .render import render_sequence

    mattes = (m for _, m in _frames(seq, frames, StageTimer()))
    return render_sequence(path, mattes, seq.matte_cameras, pred, gt, cameras_to_show=show, fps=fps,
                           parents=skeleton_parents(np.shape(pred)[1]))  # fmt: skip


def _progress(enabled: bool, total: int) -> Any:
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc="predict", unit="frame", file=sys.stderr, dynamic_ncols=True)


def _output_folder(out: Any) -> Path:
    """``Path(out)``; :class:`~deepfuse.errors.OutputPathError` naming ``out`` (the command line's
    option, :func:`~deepfuse._argnames.argument_name`) if it or a parent is a file."""
    from ._atomic import check_folder_target

    return check_folder_target(out, argument_name("out", "out"))


def _check_args(center: str, backend: str, batch_size: Any, onnx: Any = None) -> str:
    """Checks the options of :func:`predict_capture`; returns ``center`` as a :data:`CENTER_MODES` name."""
    center = _center_mode(center)
    if backend not in BACKENDS:
        raise ArgumentError(f"backend: expected one of {BACKENDS}, got {backend!r}")
    if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
        raise ArgumentError(
            f"{argument_name('batch_size', 'batch_size')}: expected a positive integer, got {batch_size!r}"
        )
    if onnx is not None and not Path(onnx).is_file():
        raise MissingInputError(f"{argument_name('onnx', 'onnx')}: no ONNX file at {onnx}")
    return center


def _check_targets(out: Path, names: Sequence[str], *, rerun: Any, render: bool, score: bool,
                   export_onnx: bool = False) -> None:  # fmt: skip
    """Every file :func:`predict_capture` will write can be written (none is a folder, no parent
    is a file, the nearest existing folder of ``out`` and of each ``rerun`` recording accepts a
    new file): checked before any frame is predicted, so the error (an
    :class:`~deepfuse.errors.OutputPathError`) names ``--out`` or ``--rerun`` and the file, not a
    temporary file after the whole run. ``export_onnx``: the ONNX backend exports ``model.onnx`` into
    ``out`` (no ``--onnx`` file given)."""
    from ._atomic import check_target
    from .outputs import FORMATS

    scored = ("confidence_vs_error.json", "confidence_vs_error.png", "expected_vs_error.png")
    files = ["summary.json", *(scored if score else ())]
    for name in names:
        files += [f"{name}.{ext}" for ext in (*FORMATS, *(("mp4",) if render else ()))]
    if export_onnx:
        files.append("model.onnx")
    where = argument_name("out", "out")
    for i, f in enumerate(files):
        check_target(out / f, where, writable=i == 0)  # one folder: probed once
    if rerun:
        for name in names:
            check_target(_rerun_path(rerun, name, len(names) > 1), argument_name("rerun", "rerun"), writable=True)


def _write_track(out: Path, name: str, names: tuple[str, ...], res: dict, fps: float) -> dict[str, str]:
    from .outputs import PoseTrack, write_outputs

    x = res.get("expected_error")
    x = None if x is None or np.isnan(x).all() else x
    track = PoseTrack(res["stage2"], names, res["frames"], res["centers"], np.clip(res["confidence"], 0.0, 1.0), x)
    return {k: str(v) for k, v in write_outputs(out, name, track, frame_rate=fps).items()}


def _score(out: Path, conf: list[np.ndarray], err: list[np.ndarray], expected: list[np.ndarray] | None = None,
           bins: int = 10) -> dict[str, Any]:  # fmt: skip
    """confidence_vs_error.json and .png over every predicted (frame, joint); with ``expected``
    (the calibration's expected errors) also ``expected_vs_error.png`` and the ``expected_error``
    entry of the statistics."""
    from . import confidence as cf
    from ._atomic import atomic_write_json

    c, e = np.concatenate(conf), np.concatenate(err)
    stats: dict[str, Any] = cf.confidence_error_correlation(c, e)  # + the bins and expected_error entries
    stats["mpjpe_mm"] = float(e.mean())
    stats["bins"] = cf.binned_errors(c, e, bins)
    shape = f"{c.shape[0]} frames x {c.shape[1]} joints"
    res: dict[str, Any] = {"stats": stats, "json": str(out / "confidence_vs_error.json")}
    x = None if not expected else np.concatenate(expected)
    if x is not None and not np.isnan(x).all():
        stats["expected_error"] = cf.expected_error_stats(x, e)
        res["expected_png"] = str(cf.plot_expected_error(x, e, out / "expected_vs_error.png",
                                                      title=f"stage-2 joint error vs expected error ({shape})"))  # fmt: skip
    atomic_write_json(out / "confidence_vs_error.json", stats)
    res["png"] = str(cf.plot_confidence_vs_error(c, e, out / "confidence_vs_error.png", bins=bins,
                                              title=f"stage-2 joint error vs confidence ({shape})"))  # fmt: skip
    return res


@dataclass
class _Run:
    """What every sequence of one :func:`predict_capture` call shares."""

    loaded: Any
    backend: Any
    out: Path
    center: str
    batch_size: int
    timer: StageTimer
    bar: Any
    fps: float
    rerun: Any
    show: list[int] | None
    several: bool
    num_threads: int | None
    voxeliser: str = "auto"


def _predict_one(run: _Run, seq: Any, fr: np.ndarray) -> tuple[str, dict, dict[str, str]]:
    """Predict one sequence and write its files: ``(name, result, {kind: path})``."""
    name = f"S{seq.subject}_{seq.sequence}"
    bq = None if run.loaded.config.vision_only else np.asarray(seq.bone_quats)
    rec = None
    if run.rerun is not None:
        rec = _Recorder(_rerun_path(run.rerun, name, run.several), run.loaded, seq.matte_cameras, run.fps, bq)

    def on_batch(fs: list[int], ms: list[Any], o: dict) -> None:
        if rec is not None:
            rec(fs, ms, o)
        if run.bar is not None:
            run.bar.update(len(fs))

    try:
        res = predict_sequence(run.loaded, run.backend, seq, fr, center=run.center, batch_size=run.batch_size,
                               timer=run.timer, num_threads=run.num_threads, on_batch=on_batch,
                               voxeliser=run.voxeliser)  # fmt: skip
    except BaseException:
        if rec is not None:
            rec.rec.abort()
        raise
    files = _write_track(run.out, name, joint_names(run.loaded.spec), res, run.fps) if len(fr) else {}
    if rec is not None:
        files["rrd"] = str(rec.rec.close())
    if run.show is not None and len(fr):
        files["mp4"] = str(render_video(seq, res["frames"], res["stage2"], run.out / f"{name}.mp4", run.show, run.fps))
    return name, res, files


def _open_inputs(loaded: Any, root: Any, calibration: Any, split: str, subjects: Any, sequences: Any, stride: int,
                 max_frames: int | None, score: bool) -> tuple[list[Any], float, int, list[np.ndarray]]:  # fmt: skip
    """The sequences, frame rate, camera count and frame lists of a capture, checked against the
    model (cameras, IMUs) and, with ``score``, for ground truth."""
    seqs, rate, k = open_capture(root, calibration=calibration, split=split, subjects=subjects, sequences=sequences)
    if k != loaded.spec.num_cameras:
        raise ArgumentError(f"{root}: {k} cameras, the model takes {loaded.spec.num_cameras}")
    if not loaded.config.vision_only and isinstance(seqs[0], H36MSequenceView):
        raise ArgumentError(f"{root}: Human3.6M has no IMUs; the weights {loaded.path} are a fusion model")
    frames = [frame_indices(seq.num_frames, stride, max_frames) for seq in seqs]
    missing = [seq for seq in seqs if not seq.has_ground_truth]
    if score and missing:
        try:
            missing[0].joints  # noqa: B018 -- raises the reader's FormatError naming the missing file
        except FormatError as exc:
            raise FormatError(f"--score needs ground truth: {exc}") from exc
    return seqs, rate, k, frames


def predict_capture(
    weights: Any,
    root: str | os.PathLike,
    out: str | os.PathLike,
    *,
    center: str = "hull",
    backend: str = "torch",
    onnx: Any = None,
    device: Any = None,
    batch_size: int = 16,
    split: str = "all",
    subjects: Any = None,
    sequences: Any = None,
    stride: int = 1,
    max_frames: int | None = None,
    render: bool = False,
    cameras_to_render: Sequence[int] | None = None,
    rerun: Any = None,
    score: bool = False,
    progress: bool = False,
    num_threads: int | None = None,
    calibration: Any = None,
    voxeliser: str = "auto",
) -> dict[str, Any]:
    """Predict every selected sequence of a TotalCapture- or Human3.6M-layout root and write the
    outputs of the module docstring into ``out``. Returns the summary (also ``out/summary.json``).

    weights : path or :class:`~deepfuse.inference.LoadedModel`; backend ``onnx`` runs on the CPU
    (a ``device`` other than None, ``"auto"`` or ``"cpu"`` with it is an :class:`ArgumentError`).
    cameras_to_render : 1-based camera numbers for ``render`` (default: 4 spread evenly).
    calibration : Human3.6M only, ``camera-parameters.json`` / ``cameras.h5`` (default: in the
    root). Human3.6M has no IMUs: it needs a vision-only model; ``split`` applies to TotalCapture.
    voxeliser : ``auto``, ``rust`` or ``torch`` (:class:`deepfuse.Estimator`).
    Bad arguments, a root without the files, ``score`` on a capture without ground truth and an
    output file (``out``'s files, ``rerun``'s recordings) that cannot be written because it is a
    folder, below a file or in a folder that takes no file raise
    :class:`~deepfuse.errors.DeepfuseError` subclasses before any frame is predicted (the last
    three an :class:`~deepfuse.errors.OutputPathError`: exit 1 on the command line).
    """
    from ._atomic import atomic_write_json
    from .inference import as_loaded
    from .metrics import joint_distances

    t0 = time.perf_counter()
    center = _check_args(center, backend, batch_size, onnx)
    out = _output_folder(out)
    loaded = as_loaded(weights, device=_onnx_device(device) if backend == "onnx" else device)
    seqs, rate, k, frames = _open_inputs(loaded, root, calibration, split, subjects, sequences, stride, max_frames,
                                         score)  # fmt: skip
    show = render_cameras(cameras_to_render, k, what="cameras_to_render") if render else None
    _check_targets(out, [f"S{seq.subject}_{seq.sequence}" for seq in seqs], rerun=rerun, render=render, score=score,
                   export_onnx=backend == "onnx" and onnx is None)  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    be = make_backend(loaded, backend, onnx=onnx, workdir=out, threads=num_threads)
    timer = StageTimer(loaded.device)
    bar = _progress(progress, int(sum(len(f) for f in frames)))
    fps = rate / int(stride)
    summary: dict[str, Any] = {"weights": str(loaded.path), "root": str(root), "backend": be.name, "center": center,
                               "device": str(loaded.device), "batch_size": int(batch_size) if center == "hull" else 1,
                               "stride": int(stride), "frame_rate": fps, "sequences": {}}  # fmt: skip
    run = _Run(loaded, be, out, center, int(batch_size), timer, bar, fps, rerun if rerun else None, show,
               len(seqs) > 1, num_threads, voxeliser)  # fmt: skip
    conf, err, expected = [], [], []
    for seq, fr in zip(seqs, frames):
        name, res, files = _predict_one(run, seq, fr)
        if score and len(fr):
            conf.append(res["confidence"])
            expected.append(res["expected_error"])
            err.append(joint_distances(res["stage2"], seq.joints[res["frames"]]))
        summary["sequences"][name] = {"frames": int(len(fr)), "files": files, "mismatches": seq.mismatches,
                                      "has_ground_truth": seq.has_ground_truth}  # fmt: skip
        seq.close()
    if bar is not None:
        bar.close()
    if score:
        summary["score"] = _score(out, conf, err, expected)
    n = int(sum(len(f) for f in frames))
    summary["seconds"] = time.perf_counter() - t0
    summary["num_frames"] = n
    summary["stages"] = timer.summary()
    atomic_write_json(out / "summary.json", summary)
    return summary


# ------------------------------------------------------------------------------------------------
# CLI
# ------------------------------------------------------------------------------------------------


def _print_summary(s: dict[str, Any]) -> None:
    from .timing import format_stage_table

    for name, rec in s["sequences"].items():
        kinds = ", ".join(sorted(rec["files"])) or "no frames"
        print(f"{name}: {rec['frames']} frames -> {kinds}")
    rate = s["num_frames"] / s["seconds"] if s["seconds"] > 0 else float("nan")
    print(f"{s['num_frames']} frames in {s['seconds']:.1f} s ({rate:.1f} frames/s end to end, backend {s['backend']}, "
          f"centre {s['center']}, device {s['device']})")  # fmt: skip
    print(format_stage_table(s["stages"], "time per call (a call is one batch, except decode: one frame)"))
    if "score" in s:
        st = s["score"]["stats"]
        print(f"confidence vs error over {st['n']} joints: Spearman {st['spearman']:.3f}, Pearson {st['pearson']:.3f}; "
              f"mean error of the most / least confident quarter {st['mean_error_top']:.1f} / "
              f"{st['mean_error_bottom']:.1f} mm")  # fmt: skip
        if "spearman_within_joint" in st:
            print(f"  each joint on its own: median Spearman {st['spearman_per_joint']:.3f}; scores ranked within "
                  f"each joint: Spearman {st['spearman_within_joint']:.3f}")  # fmt: skip
        if "expected_error" in st:
            x = st["expected_error"]
            print(f"  expected error (the weights' calibration) vs error: Spearman {x['spearman']:.3f}, "
                  f"Pearson {x['pearson']:.3f}, mean |expected - actual| {x['mean_abs_diff_mm']:.1f} mm; each joint's own "
                  f"mean error alone: Spearman {x.get('spearman_joint_level', float('nan')):.3f}")  # fmt: skip


def _check_cli_options(args: argparse.Namespace) -> None:
    """Options of ``deepfuse predict`` and ``deepfuse live`` that only apply with another one
    (``--onnx`` with ``--backend onnx``, ``--render-cameras`` with ``--render``; ``live``:
    ``--render`` with ``--out``, ``--fps`` without ``--no-throttle``): refused with an
    :class:`ArgumentError` naming each option once (exit 2) rather than silently ignored."""
    from ._cli_args import option_needs

    if args.onnx is not None and args.backend != "onnx":
        raise ArgumentError(option_needs("--onnx", "--backend onnx", f"the {args.backend} backend reads no ONNX graph"))
    if args.render_cameras is not None and not args.render:
        raise ArgumentError(option_needs("--render-cameras", "--render", "it picks the cameras of the mp4"))
    if args.render and not getattr(args, "out", True):  # live: --out is optional
        raise ArgumentError(option_needs("--render", "--out DIR", "the folder of the mp4"))
    if getattr(args, "no_throttle", False) and getattr(args, "fps", None) is not None:
        raise ArgumentError(
            "--fps sets the replay rate and --no-throttle replays as fast as possible: give one of them"
        )


#: :func:`predict_capture`'s arguments by the names a ``deepfuse predict`` user typed them (its
#: errors name these: ``--out: f is a file, not a folder``; the Python API keeps ``out: ...``)
CLI_NAMES = {"out": "--out", "rerun": "--rerun", "onnx": "--onnx", "device": "--device",
             "render_cameras": "--render-cameras", "batch_size": "--batch-size",
             "stride": "--stride", "max_frames": "--max-frames", "split": "--split",
             "weights": "WEIGHTS"}  # fmt: skip


def run_cli(args: argparse.Namespace) -> int:
    """``deepfuse predict``: :func:`predict_capture` with the options of ``args``, then the summary.
    Options that do not apply (:func:`_check_cli_options`; ``--calibration`` on a root that is not
    a Human3.6M one) raise :class:`ArgumentError` (exit 2) before anything is read. Errors about
    an argument name the option (:data:`CLI_NAMES`: ``--out``), not the Python parameter."""
    with argument_names(CLI_NAMES):
        return _run_cli(args)


def _run_cli(args: argparse.Namespace) -> int:
    _check_cli_options(args)
    if args.calibration is not None and Path(args.root).is_dir() and not is_h36m_root(args.root):
        raise ArgumentError(f"--calibration only applies to a Human3.6M root (S<n>/MySegmentsMat); "
                            f"{args.root} is not one (a TotalCapture root's cameras are in its calibration.cal)")  # fmt: skip
    set_cli_threads(args.threads)
    s = predict_capture(
        args.weights, args.root, args.out, center=args.center, backend=args.backend, onnx=args.onnx,
        device=args.device, batch_size=args.batch_size, split=args.split, subjects=args.subjects,
        sequences=args.sequences, stride=args.stride, max_frames=args.max_frames, render=args.render,
        cameras_to_render=args.render_cameras, rerun=args.rerun, score=args.score,
        progress=not args.no_progress and sys.stderr.isatty(), num_threads=args.threads,
        calibration=args.calibration, voxeliser=args.voxeliser,
    )  # fmt: skip
    _print_summary(s)
    print(f"outputs in {args.out}")
    return 0
