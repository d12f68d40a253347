"""Per-stage latency of inference: one timer, one staged forward pass, one table.

``deepfuse live``, ``deepfuse predict`` and ``benchmarks/inference.py`` all time frames with
:class:`StageTimer` and print :func:`format_stage_table`, so their numbers mean the same thing.

Stages of one frame (:data:`STAGES`)::

    decode     reading the frame's mattes from the capture (video decoding)
    centre     the grid centre (tracked: last estimate; hull: coarse visual hull of the mattes)
    voxelise   the multi-channel volume (Rust kernel) and its pooling to the network's input
    stage1     stage-1 hourglass + soft-argmax (PyTorch backend)
    imu_bones  the IMU-bone layer: bone volumes from the stage-1 joints and the IMU directions
    stage2     stage-2 hourglass + soft-argmax
    network    the whole network in one ONNX graph (the ONNX backend cannot be split)
    output     grid-local joints to world mm, per-joint confidence from the stage-2 heatmaps

On CUDA every stage boundary calls ``torch.cuda.synchronize()``, so a stage's time is the time
its kernels ran, not the time it took to queue them. Times are wall-clock seconds
(``time.perf_counter``); tables print milliseconds.

Usage::

    timer = StageTimer(device)
    for frame in frames:
        timer.start_frame()
        with timer("decode"):
            ...
        timer.end_frame()
    print(format_stage_table(timer.summary()))
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch

from .errors import ArgumentError

__all__ = ["STAGES", "STAGE_LABELS", "StageTimer", "staged_forward", "format_stage_table"]

#: Stage names in pipeline order (``network`` replaces ``stage1``/``imu_bones``/``stage2`` on ONNX).
STAGES: tuple[str, ...] = ("decode", "centre", "voxelise", "stage1", "imu_bones", "stage2", "network", "output")
#: How the table names each stage.
STAGE_LABELS: dict[str, str] = {
    "decode": "decode",
    "centre": "centre",
    "voxelise": "voxelise",
    "stage1": "stage 1",
    "imu_bones": "IMU-bone layer",
    "stage2": "stage 2",
    "network": "network (ONNX graph)",
    "output": "world mm + confidence",
    "total": "total per frame",
}
PERCENTILES: tuple[int, ...] = (50, 90, 99)


class StageTimer:
    """Collects the seconds of each named stage, one entry per call, and the total per frame.

    device : the torch device the work runs on (CUDA: synchronised at each boundary), or None.
    ``samples[name]`` is the list of seconds of stage ``name``; ``samples["total"]`` the wall
    time from :meth:`start_frame` to :meth:`end_frame` of every frame.
    """

    def __init__(self, device: Any = None) -> None:
        self.cuda = device is not None and torch.device(device).type == "cuda"
        self.samples: dict[str, list[float]] = {}
        self._frame_start: float | None = None

    def _sync(self) -> None:
        if self.cuda:
            torch.cuda.synchronize()

    @contextlib.contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        """Time the block as stage ``name`` (one sample; blocks of the same name add samples)."""
        self._sync()
        t = time.perf_counter()
        try:
            yield
        finally:
            self._sync()
            self.add(name, time.perf_counter() - t)

    def add(self, name: str, seconds: float) -> None:
        """Record ``seconds`` for stage ``name``."""
        self.samples.setdefault(str(name), []).append(float(seconds))

    def start_frame(self) -> None:
        """Start timing a frame (after a CUDA synchronise when on CUDA); :meth:`end_frame` records
        its wall time. Calling it again before :meth:`end_frame` restarts the frame."""
        self._sync()
        self._frame_start = time.perf_counter()

    def end_frame(self) -> None:
        """Close the frame opened by :meth:`start_frame` (its wall time goes to ``total``)."""
        if self._frame_start is None:
            raise ArgumentError("StageTimer.end_frame: no frame started (call start_frame first)")
        self._sync()
        self.add("total", time.perf_counter() - self._frame_start)
        self._frame_start = None

    def summary(self) -> dict[str, dict[str, float]]:
        """``{stage: {"n", "mean_ms", "p50_ms", "p90_ms", "p99_ms"}}`` in pipeline order, ``total`` last."""
        order = [s for s in STAGES if s in self.samples]
        order += [s for s in self.samples if s not in order and s != "total"]
        order += ["total"] if "total" in self.samples else []
        out = {}
        for name in order:
            ms = np.asarray(self.samples[name]) * 1e3
            row = {"n": int(ms.size), "mean_ms": float(ms.mean())}
            row.update({f"p{p}_ms": float(np.percentile(ms, p)) for p in PERCENTILES})
            out[name] = row
        return out


def format_stage_table(summary: dict[str, dict[str, float]], title: str | None = None) -> str:
    """A fixed-width text table of :meth:`StageTimer.summary`: one row per stage, columns
    n, mean, p50, p90, p99 (ms)."""
    lines = [title] if title else []
    lines.append(f"{'stage':22} {'n':>5} {'mean ms':>9} {'p50 ms':>9} {'p90 ms':>9} {'p99 ms':>9}")
    for name, r in summary.items():
        lines.append(
            f"{STAGE_LABELS.get(name, name):22} {r['n']:5d} {r['mean_ms']:9.2f} {r['p50_ms']:9.2f} "
            f"{r['p90_ms']:9.2f} {r['p99_ms']:9.2f}"
        )
    return "\n".join(lines)


def staged_forward(model: Any, mcv: torch.Tensor, bone_dirs: torch.Tensor | None, timer: StageTimer) -> dict:
    """:meth:`deepfuse.model.DeepFuse.forward` split into the timed stages ``stage1``,
    ``imu_bones`` and ``stage2`` (same operations in the same order, so the same outputs).

    mcv : (B, K, R, R, R) network input; bone_dirs : (B, num_imus, 3) grid-local unit directions
    (None for a vision-only model). Returns the dict of ``forward`` (``j1``, ``j2`` grid-local mm,
    ``heatmaps1``, ``heatmaps2``, ``bones``).
    """
    import torch.nn.functional as F

    from .model import bone_volumes

    cfg = model.config
    model._check_inputs(mcv, bone_dirs)
    dtype = next(model.parameters()).dtype
    d, hv = cfg.heatmap_resolution, cfg.heatmap_voxel_size
    with timer("stage1"):
        x = mcv.to(dtype)
        if not mcv.is_floating_point():
            x = x.clamp(0, 1)
        feat1, h1 = model.stage1(model.stem1(x))
        j1 = model._decode(h1, getattr(model, "fc1", None))
    with timer("imu_bones"):
        b = mcv.shape[0]
        if cfg.vision_only:
            bones = x.new_zeros(b, cfg.num_imus, d, d, d)
        else:
            starts = j1[:, model.bone_start]
            dirs = torch.as_tensor(bone_dirs, device=x.device).to(dtype)
            if not cfg.soft_bones:
                starts = starts.detach()
            bones = bone_volumes(starts, dirs, d, hv, cfg.bone_radius, cfg.bone_max_length, soft=cfg.soft_bones,
                                 temperature=cfg.bone_temperature)  # fmt: skip
    with timer("stage2"):
        pooled = F.max_pool3d(x, model.pool_factor) if model.pool_factor > 1 else x
        y = model.stem2(torch.cat([pooled, h1, bones], dim=1))
        if model.features2 is not None:
            y = y + model.features2(feat1)
        _, h2 = model.stage2(y)
        j2 = model._decode(h2, getattr(model, "fc2", None))
    return {"j1": j1, "j2": j2, "heatmaps1": h1, "heatmaps2": h2, "bones": bones}
