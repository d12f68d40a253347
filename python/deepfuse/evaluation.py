"""Evaluation: ``deepfuse evaluate CHECKPOINT DATA [DATA ...]`` and the prediction API.

The model predicts joints in the grid-local frame; predictions are mapped back to the world with
the grid's own transform (``p = center + Rz(yaw) local``) and scored against the world ground
truth with :class:`deepfuse.metrics.Evaluator`: MPJPE and PA-MPJPE, per joint, per sequence /
action / subject / seen-unseen, full vs partial frames, joint sets (21/16), frame stride, camera
subsets and grid-centre modes (docs/model.md), for both stages of every model evaluated.

Method names in the results: ``stage1`` / ``stage2`` for a single model; with ``--compare``
``stage1_<label>`` / ``stage2_<label>`` per model (labels default to ``fusion`` / ``vision``
from the model config); plus ``grid_centre`` (every joint predicted at the grid centre, the
trivial baseline) unless ``--no-baseline``.

DATA is a shard folder (``deepfuse convert`` output; the grid-centre mode is the one recorded at
conversion) or a TotalCapture-format root (mattes are voxelised here; ``--grid-centre`` picks
``gt``, ``gt_bbox``, ``hull`` (default) and/or ``previous``, comma-separated to compare). Several
DATA arguments are pooled into one evaluation (e.g. the same frames converted with gt and with
hull centring: the "by grid centre" table compares them).

Outputs in ``--out`` (default ``<checkpoint folder>/eval``): ``metrics.json``, ``metrics.csv``,
``report.md``, ``predictions.npz`` and PNG plots (per-joint bars, per-frame error along test
sequences with partial frames marked, 3D skeletons ground truth / vision / fusion, MCV slices
beside the mattes).

Python API::

    from deepfuse.evaluation import evaluate_checkpoint, predict, predict_mattes, Predictor
    res = evaluate_checkpoint("runs/demo/fusion/model.safetensors", "runs/demo/shards/test_hull",
                              out_dir="runs/demo/eval")
    res["result"]["results"]["stage2"]["tc21"]["mpjpe"]["overall"]["value"]
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from . import skeleton
from .data.torch_data import bone_directions_local, local_to_world, partial_flags, pool_mcv, shard_grid_centre
from .train import load_weights

__all__ = [
    "load_model",
    "ModelEntry",
    "predict",
    "predict_mattes",
    "Predictor",
    "evaluate_checkpoint",
    "configure_parser",
    "run_cli",
]

log = logging.getLogger(__name__)

load_model = load_weights  # (path, device) -> (model, meta)


# ------------------------------------------------------------------------------------------------
# Models and prediction
# ------------------------------------------------------------------------------------------------


@dataclass
class ModelEntry:
    """A loaded model with what inference needs to feed it.

    model : :class:`deepfuse.model.DeepFuse` in eval mode; info : its input description
    (``mcv_resolution``, ``mcv_voxel_size``, ``pooling``, ``bone_directions``, ``threshold``);
    label : name used in reports; path : where it was loaded from.
    """

    model: Any
    info: dict
    label: str
    path: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def config(self):
        return self.model.config

    @property
    def bone_table(self) -> np.ndarray:
        t = self.info.get("bone_directions")
        return np.asarray(skeleton.IMU_BONE_DIRECTION if t is None else t, dtype=np.float64)

    @property
    def mcv_grid(self) -> tuple[int, float]:
        """(resolution, voxel_size mm) of the volumes the model was trained on."""
        cfg = self.model.config
        r = int(self.info.get("mcv_resolution", cfg.input_resolution))
        vs = float(self.info.get("mcv_voxel_size", cfg.voxel_size * cfg.input_resolution / r))
        return r, vs


def _entry(model: Any, label: str | None = None, device: Any = None) -> ModelEntry:
    if isinstance(model, ModelEntry):
        return model
    if isinstance(model, (str, os.PathLike)):
        m, meta = load_weights(model, device or "cpu")
        lab = label or ("vision" if m.config.vision_only else "fusion")
        return ModelEntry(m, dict(meta.get("input") or {}), lab, str(model), dict(meta.get("extra") or {}))
    if isinstance(model, tuple) and len(model) == 2:
        m, meta = model
        return ModelEntry(
            m, dict((meta or {}).get("input", meta or {})), label or ("vision" if m.config.vision_only else "fusion")
        )
    cfg = model.config
    return ModelEntry(
        model,
        {"mcv_resolution": cfg.input_resolution, "mcv_voxel_size": cfg.voxel_size},
        label or ("vision" if cfg.vision_only else "fusion"),
    )


def _device(device: Any, model: Any = None) -> torch.device:
    if device is not None:
        return torch.device(device)
    if model is not None:
        with contextlib.suppress(StopIteration):
            return next(model.parameters()).device
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def _autocast(device: torch.device, amp: bool | None):
    if device.type != "cuda" or amp is False:
        return contextlib.nullcontext()
    return torch.autocast(device_type="cuda", dtype=torch.bfloat16)


@torch.inference_mode()
def _forward_local(
    entry: ModelEntry,
    mcv: Any,
    bone_quats: Any,
    yaws: np.ndarray,
    device: torch.device,
    camera_mask: Any = None,
    amp: bool | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """One batch: (B, K, R, R, R) MCV + (B, 13, 4) bone quats -> (j1, j2) (B, J, 3) local mm."""
    model = entry.model
    cfg = model.config
    x = torch.as_tensor(np.ascontiguousarray(mcv)) if not isinstance(mcv, torch.Tensor) else mcv
    r = int(x.shape[-1])
    if r % cfg.input_resolution:
        raise ValueError(f"{entry.label}: MCV of {r}^3 voxels cannot be pooled to the model's {cfg.input_resolution}^3")
    f = r // cfg.input_resolution
    x = pool_mcv(x.to(device, non_blocking=True), f, str(entry.info.get("pooling", "mean")))
    if camera_mask is not None:
        x = x * torch.as_tensor(np.asarray(camera_mask, dtype=np.float32), device=device).view(1, -1, 1, 1, 1)
    dirs = None
    if not cfg.vision_only:
        d = bone_directions_local(bone_quats, yaws, entry.bone_table)
        dirs = torch.as_tensor(d, dtype=torch.float32, device=device)
    with _autocast(device, amp):
        out = model(x, dirs)
    return out["j1"].double().cpu().numpy(), out["j2"].double().cpu().numpy()


def predict(
    model: Any,
    mcv: Any,
    bone_quats: Any,
    centers: Any,
    yaws: Any = 0.0,
    *,
    device: Any = None,
    batch_size: int = 32,
    camera_mask: Any = None,
    amp: bool | None = None,
) -> dict[str, np.ndarray]:
    """Joints in world mm from pre-computed volumes.

    model : a :class:`ModelEntry`, a weights path, or a :class:`~deepfuse.model.DeepFuse`.
    mcv : (N, K, R, R, R) occupancy (uint8) sampled on grids ``VoxelGrid(centers[n], yaws[n], R, s)``.
    bone_quats : (N, 13, 4) w-first global bone orientations (ignored by vision-only models).
    centers : (N, 3) world mm; yaws : scalar or (N,) radians.
    camera_mask : optional (K,) 0/1 weights, zeroing the channels of cameras left out.
    Returns ``{"stage1": (N, J, 3), "stage2": (N, J, 3)}`` float64 world mm.
    """
    entry = _entry(model, device=device)
    dev = _device(device, entry.model)
    vol = mcv if isinstance(mcv, torch.Tensor) else np.asarray(mcv)
    n = int(vol.shape[0])
    c = np.asarray(centers, dtype=np.float64).reshape(n, 3)
    y = np.broadcast_to(np.asarray(yaws, dtype=np.float64), (n,)).copy()
    q = (
        np.asarray(bone_quats, dtype=np.float64)
        if bone_quats is not None
        else np.tile(np.array([1.0, 0, 0, 0]), (n, 13, 1))
    )
    j1s, j2s = [], []
    for a in range(0, n, int(batch_size)):
        b = min(n, a + int(batch_size))
        j1, j2 = _forward_local(entry, vol[a:b], q[a:b], y[a:b], dev, camera_mask, amp)
        j1s.append(j1)
        j2s.append(j2)
    j1 = np.concatenate(j1s) if j1s else np.zeros((0, entry.config.num_joints, 3))
    j2 = np.concatenate(j2s) if j2s else np.zeros((0, entry.config.num_joints, 3))
    return {"stage1": local_to_world(j1, c, y), "stage2": local_to_world(j2, c, y)}


def predict_mattes(
    model: Any,
    mattes: Any,
    cameras: Sequence[Any],
    bone_quats: Any,
    *,
    centers: Any = None,
    center_mode: str = "hull",
    joints: Any = None,
    device: Any = None,
    batch_size: int = 16,
    num_threads: int | None = None,
    amp: bool | None = None,
) -> dict[str, np.ndarray]:
    """End to end: mattes + IMU orientations -> joints in world mm.

    mattes : (N, K, H, W) or a sequence of N frames (each (K, H, W) or K (H_k, W_k) arrays);
    cameras : the K calibrated cameras; bone_quats : (N, 13, 4).
    centers : (N, 3) grid centres in world mm, or None to compute them with ``center_mode``
    (``"hull"``; ``"gt"``/``"gt_bbox"`` need ``joints`` (N, J, 3); ``"previous"`` tracks: frame t
    is centred on the stage-2 root of frame t-1, frame 0 on its hull).
    The grid is the one the model was trained on (``ModelEntry.mcv_grid``), yaw 0.
    Returns ``{"stage1", "stage2"}`` (N, J, 3) world mm and ``"centers"`` (N, 3).
    """
    from .centering import HullCenterer, grid_centers
    from .geometry import VoxelGrid
    from .volumes import multi_channel_volume_batch

    entry = _entry(model, device=device)
    frames = list(mattes)
    n = len(frames)
    q = np.asarray(bone_quats, dtype=np.float64)
    r, vs = entry.mcv_grid
    thr = float(entry.info.get("threshold", 0.5))
    if centers is None and center_mode == "previous":
        hc = HullCenterer(list(cameras), threshold=thr, num_threads=num_threads)
        c = np.asarray(hc(frames[0]).center, dtype=np.float64) if n else np.zeros(3)
        outs1, outs2, cs = [], [], []
        for t in range(n):
            g = VoxelGrid(tuple(c), 0.0, r, vs)
            mcv = multi_channel_volume_batch([frames[t]], cameras, g, thr, num_threads=num_threads)
            p = predict(entry, mcv, q[t : t + 1], c[None], 0.0, device=device, amp=amp)
            outs1.append(p["stage1"][0])
            outs2.append(p["stage2"][0])
            cs.append(c)
            c = p["stage2"][0, skeleton.TC_ROOT].copy()
        z = np.zeros((0, entry.config.num_joints, 3))
        return {
            "stage1": np.stack(outs1) if n else z,
            "stage2": np.stack(outs2) if n else z,
            "centers": np.stack(cs) if n else np.zeros((0, 3)),
        }
    if centers is None:
        if center_mode in ("gt", "gt_bbox"):
            centers = grid_centers(center_mode, joints=joints)
        else:
            centers = grid_centers(center_mode, mattes=frames, cameras=cameras, threshold=thr)
    c = np.asarray(centers, dtype=np.float64).reshape(n, 3)
    o1, o2 = [], []
    for a in range(0, n, int(batch_size)):
        b = min(n, a + int(batch_size))
        grids = [VoxelGrid(tuple(c[t]), 0.0, r, vs) for t in range(a, b)]
        mcv = multi_channel_volume_batch(frames[a:b], cameras, grids, thr, num_threads=num_threads)
        p = predict(entry, mcv, q[a:b], c[a:b], 0.0, device=device, batch_size=batch_size, amp=amp)
        o1.append(p["stage1"])
        o2.append(p["stage2"])
    z = np.zeros((0, entry.config.num_joints, 3))
    return {"stage1": np.concatenate(o1) if o1 else z, "stage2": np.concatenate(o2) if o2 else z, "centers": c}


class Predictor:
    """Live, frame-by-frame estimation: mattes + IMU in, joints out.

    predictor = Predictor("model.safetensors", cameras, center_mode="previous")
    joints = predictor(mattes, bone_quats)["stage2"]   # (J, 3) world mm

    center_mode : ``"hull"`` (every frame), or ``"previous"`` (track: centre on the last
    stage-2 root, re-detect with the hull when the estimate leaves the capture area or on
    :meth:`reset`). ``device`` defaults to CUDA when available; ``amp`` bfloat16 on CUDA.
    """

    def __init__(
        self,
        model: Any,
        cameras: Sequence[Any],
        *,
        center_mode: str = "previous",
        device: Any = None,
        num_threads: int | None = None,
        amp: bool | None = None,
    ) -> None:
        from .centering import HullCenterer

        self.device = _device(device)
        self.entry = _entry(model, device=self.device)
        self.entry.model.to(self.device).eval()
        self.cameras = list(cameras)
        if center_mode not in ("hull", "previous"):
            raise ValueError(f"center_mode: expected 'hull' or 'previous', got {center_mode!r}")
        self.center_mode = center_mode
        self.num_threads = num_threads
        self.amp = amp
        self.threshold = float(self.entry.info.get("threshold", 0.5))
        self.centerer = HullCenterer(self.cameras, threshold=self.threshold, num_threads=num_threads)
        self._previous: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the tracked centre (the next frame is centred on its hull)."""
        self._previous = None

    def predict_batch(self, mattes: Any, bone_quats: Any, centers: Any = None) -> dict[str, np.ndarray]:
        """N frames at once (throughput): centres from the hull unless given. Returns
        ``{"stage1", "stage2"}`` (N, J, 3) world mm and ``"centers"`` (N, 3)."""
        from .geometry import VoxelGrid
        from .volumes import multi_channel_volume_batch

        frames = list(mattes)
        if centers is None:
            centers = np.stack([r.center for r in self.centerer.batch(frames)])
        c = np.asarray(centers, dtype=np.float64).reshape(len(frames), 3)
        r, vs = self.entry.mcv_grid
        grids = [VoxelGrid(tuple(x), 0.0, r, vs) for x in c]
        mcv = multi_channel_volume_batch(frames, self.cameras, grids, self.threshold, num_threads=self.num_threads)
        out = predict(
            self.entry, mcv, bone_quats, c, 0.0, device=self.device, batch_size=max(1, len(frames)), amp=self.amp
        )
        out["centers"] = c
        return out

    def __call__(self, mattes: Any, bone_quats: Any) -> dict[str, np.ndarray]:
        """One frame: mattes (K, H, W) or K (H_k, W_k) arrays, bone_quats (13, 4). Returns
        ``{"stage1", "stage2"}`` (J, 3) world mm and ``"center"`` (3,)."""
        c = self._previous if (self.center_mode == "previous" and self._previous is not None) else None
        out = self.predict_batch(
            [mattes], np.asarray(bone_quats, dtype=np.float64)[None], None if c is None else c[None]
        )
        root = out["stage2"][0, skeleton.TC_ROOT]
        self._previous = root.copy() if np.all(np.isfinite(root)) else None
        return {"stage1": out["stage1"][0], "stage2": out["stage2"][0], "center": out["centers"][0]}


# ------------------------------------------------------------------------------------------------
# Data sources for evaluation
# ------------------------------------------------------------------------------------------------


def _is_shards(path: Path) -> bool:
    return (
        (path.is_dir() and (path / "manifest.json").is_file())
        or (path.is_file() and path.suffix == ".h5")
        or path.name == "manifest.json"
    )


def _subject_label(s: Any) -> str:
    return f"S{int(s)}" if str(s).isdigit() else str(s)


def _iter_shard_batches(path: Path, *, split: str | None, subjects: Any, sequences: Any, stride: int,
                        max_frames: int | None, batch_size: int, grid_centre: str | None):  # fmt: skip
    """Yield (meta dict, batch dict of numpy arrays) over a shard folder."""
    from .data.shards import ShardDataset

    ds = ShardDataset(
        path,
        split=None if split in (None, "all") else split,
        subjects=subjects,
        sequences=sequences,
        float_dtype=np.float64,
    )
    mode = grid_centre or shard_grid_centre(ds) or "unspecified"
    frames = ds.column("frame")
    subj = ds.column("subject")
    seqs = ds.column("sequence")
    keep = np.flatnonzero(frames % stride == 0)
    if max_frames is not None:
        sel, count = [], {}
        for i in keep:
            k = (int(subj[i]), str(seqs[i]))
            if count.get(k, 0) < max_frames:
                count[k] = count.get(k, 0) + 1
                sel.append(i)
        keep = np.asarray(sel, dtype=np.int64)
    info = {"kind": "shards", "path": str(path), "grid_centre": mode, "cameras": ds.cameras, "num_frames": int(keep.size),
            "dataset_root": ds.config.get("dataset_root"), "resolution": ds.resolution, "voxel_size": ds.voxel_size}  # fmt: skip
    yield info, None
    for a in range(0, keep.size, batch_size):
        idx = keep[a : a + batch_size]
        items = [ds[int(i)] for i in idx]
        yield (
            info,
            {
                "mcv": np.stack([it["mcv"] for it in items]),
                "bone_quats": np.stack([it["bone_quats"] for it in items]),
                "joints": np.stack([it["joints"] for it in items]),
                "center": np.stack([it["center"] for it in items]),
                "yaw": np.array([it["yaw"] for it in items], dtype=np.float64),
                "subject": [_subject_label(it["subject"]) for it in items],
                "sequence": [str(it["sequence"]) for it in items],
                "frame": [int(it["frame"]) for it in items],
                "partial": [bool(it["partial"]) for it in items],
                "seen": [bool(it["seen"]) for it in items],
                "grid_centre": [mode] * len(items),
            },
        )


def _iter_tc_batches(path: Path, *, split: str | None, subjects: Any, sequences: Any, stride: int, max_frames: int | None,
                     batch_size: int, modes: Sequence[str], grid: tuple[int, float], threshold: float,
                     previous_fn: Any = None):  # fmt: skip
    """Yield (meta, batch) voxelising a TotalCapture-format tree (grid yaw 0) per centring mode.

    ``previous`` mode calls ``previous_fn(batch) -> (N, 3)`` root estimates frame by frame."""
    from .centering import HullCenterer, grid_centers
    from .data.totalcapture import SEEN_SUBJECTS, TotalCapture
    from .geometry import VoxelGrid
    from .volumes import multi_channel_volume_batch

    ds = TotalCapture(path)
    pairs = ds.sequences() if split in (None, "all") else ds.split(split)
    if subjects is not None:
        keep_s = {int(str(s).lower().lstrip("s")) for s in subjects}
        pairs = [p for p in pairs if p[0] in keep_s]
    if sequences is not None:
        keep_q = {str(q).lower() for q in sequences}
        pairs = [p for p in pairs if p[1] in keep_q]
    cams = ds.cameras
    r, vs = grid
    info = {"kind": "totalcapture", "path": str(path), "grid_centre": ",".join(modes), "cameras": cams, "dataset_root": str(path),
            "resolution": r, "voxel_size": vs, "pairs": pairs}  # fmt: skip
    yield info, None
    hc = HullCenterer(cams, threshold=threshold) if any(m in ("hull", "previous") for m in modes) else None
    for s, q in pairs:
        seq = ds.open(s, q)
        n = seq.num_frames
        fr = np.arange(0, n, stride)
        if max_frames is not None:
            fr = fr[:max_frames]
        if fr.size == 0:
            continue
        joints_all = np.asarray(seq.joints, dtype=np.float64)
        bq_all = np.asarray(seq.bone_quats, dtype=np.float64)
        part_all = partial_flags(joints_all[fr], cams)
        wanted = set(fr.tolist())
        chunk: list[Any] = []
        chunk_f: list[int] = []
        prev_root: np.ndarray | None = None

        def emit(mattes: list[Any], fidx: list[int]):
            nonlocal prev_root
            f = np.asarray(fidx)
            pos = np.searchsorted(fr, f)
            j = joints_all[f]
            base = {"bone_quats": bq_all[f], "joints": j, "yaw": np.zeros(len(f)), "subject": [f"S{s}"] * len(f),
                    "sequence": [q] * len(f), "frame": f.tolist(), "partial": part_all[pos].tolist(),
                    "seen": [int(s) in SEEN_SUBJECTS] * len(f)}  # fmt: skip
            for mode in modes:
                if mode == "previous":
                    # frame by frame: centre on the previous frame's stage-2 root (hull for the first)
                    for t in range(len(f)):
                        c = prev_root if prev_root is not None else np.asarray(hc(mattes[t]).center)
                        g = VoxelGrid(tuple(c), 0.0, r, vs)
                        mcv = multi_channel_volume_batch([mattes[t]], cams, g, threshold)
                        b = {k: (v[t : t + 1] if isinstance(v, np.ndarray) else v[t : t + 1]) for k, v in base.items()}
                        b.update(mcv=mcv, center=c[None], grid_centre=["previous"])
                        roots = yield_batch(b)
                        prev_root = None if roots is None else roots[0]
                    continue
                if mode in ("gt", "gt_bbox"):
                    cs = grid_centers(mode, joints=j)
                else:
                    cs = np.stack([x.center for x in hc.batch(mattes)])
                grids = [VoxelGrid(tuple(c), 0.0, r, vs) for c in cs]
                mcv = multi_channel_volume_batch(mattes, cams, grids, threshold)
                b = dict(base, mcv=mcv, center=cs, grid_centre=[mode] * len(f))
                yield_batch(b)

        # generator plumbing: collect batches produced by emit()
        out_q: list[dict] = []

        def yield_batch(b: dict):
            out_q.append(b)
            if previous_fn is not None and b["grid_centre"][0] == "previous":
                return previous_fn(b)
            return None

        for i, m in enumerate(seq.iter_mattes(0, int(fr[-1]) + 1)):
            if i in wanted:
                chunk.append(m)
                chunk_f.append(i)
            if len(chunk) == batch_size:
                emit(chunk, chunk_f)
                chunk, chunk_f = [], []
                while out_q:
                    yield info, out_q.pop(0)
        if chunk:
            emit(chunk, chunk_f)
            while out_q:
                yield info, out_q.pop(0)
        seq.close()


# ------------------------------------------------------------------------------------------------
# Evaluation
# ------------------------------------------------------------------------------------------------


def _parse_subsets(spec: Any, k: int) -> dict[str, np.ndarray | None]:
    """Camera subsets: {name: (K,) mask or None for all}."""
    if not spec:
        return {"all": None}
    out: dict[str, np.ndarray | None] = {}
    items = spec.items() if isinstance(spec, Mapping) else [str(s).partition("=")[::2] for s in spec]
    for name, cams in items:
        if cams in (None, "", "all"):
            out[str(name)] = None
            continue
        nums = [int(c) for c in (cams.split(",") if isinstance(cams, str) else cams)]
        if any(not 1 <= c <= k for c in nums):
            raise ValueError(f"camera subset {name!r}: camera numbers must be in 1..{k}, got {nums}")
        m = np.zeros(k, dtype=np.float32)
        m[[c - 1 for c in nums]] = 1.0
        out[str(name)] = m
    return out


def evaluate_checkpoint(
    checkpoint: Any,
    data: str | os.PathLike | Sequence[str | os.PathLike],
    *,
    out_dir: str | os.PathLike | None = None,
    label: str | None = None,
    compare: Mapping[str, Any] | None = None,
    split: str | None = "test",
    subjects: Any = None,
    sequences: Any = None,
    grid_centre: str | Sequence[str] | None = None,
    stride: int = 1,
    max_frames: int | None = None,
    camera_subsets: Any = None,
    batch_size: int = 16,
    device: Any = None,
    baseline: bool = True,
    plots: bool = True,
    mattes_root: str | os.PathLike | None = None,
    progress: bool = False,
    max_sequence_plots: int = 3,
) -> dict[str, Any]:
    """Evaluate one or more models on one or more datasets; write the report files.

    checkpoint : weights (``.safetensors``) or training checkpoint (``.pt``) path, or a
        :class:`ModelEntry`. label : its name (default ``fusion``/``vision`` from its config).
    compare : more models, ``{label: path}``, evaluated on the same frames.
    data : shard folder(s) and/or TotalCapture root(s).
    split : ``"test"`` (default), ``"test_seen"``, ``"test_unseen"``, ``"train"``, ``"all"``/None.
    subjects, sequences : further filters. grid_centre : TotalCapture roots: the centring
        mode(s) (default ``"hull"``); shards: overrides the recorded mode label only.
    stride : evaluate frames whose index is a multiple of ``stride``; max_frames : per sequence.
    camera_subsets : ``{name: [camera numbers]}`` (or ``["name=1,2,3", ...]``); frames are
        evaluated once per subset with the other cameras' channels zeroed. Default: all cameras.
    Returns ``{"result": Evaluator result dict, "files": {name: path}, "methods": [...],
    "seconds": float, "frames_per_s": float}``.
    """
    from .metrics import Evaluator, format_table, write_csv, write_json

    t0 = time.perf_counter()
    dev = _device(device)
    entries = [_entry(checkpoint, label, dev)]
    for lab, path in (compare or {}).items():
        entries.append(_entry(path, lab, dev))
    labels = [e.label for e in entries]
    if len(set(labels)) != len(labels):
        raise ValueError(f"model labels must be distinct, got {labels}")
    for e in entries:
        e.model.to(dev).eval()
    single = len(entries) == 1

    def names(e: ModelEntry) -> tuple[str, str]:
        return ("stage1", "stage2") if single else (f"stage1_{e.label}", f"stage2_{e.label}")

    paths = [Path(data)] if isinstance(data, (str, os.PathLike)) else [Path(p) for p in data]
    modes = [grid_centre] if isinstance(grid_centre, str) else list(grid_centre or [])
    modes = [m.strip() for mm in modes for m in mm.split(",") if m.strip()]
    ev = Evaluator(dataset="totalcapture" if entries[0].config.num_joints == 21 else None, stride=int(stride))
    store: dict[str, list] = {
        k: []
        for k in (
            "gt",
            "center",
            "yaw",
            "subject",
            "sequence",
            "frame",
            "partial",
            "grid_centre",
            "camera_subset",
            "source",
        )
    }
    preds_store: dict[str, list] = {}
    first_mcv: dict[str, Any] = {}
    n_frames = 0
    data_info: list[dict] = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(desc="evaluate", unit="frame", file=sys.stderr, dynamic_ncols=True)
    subsets = None
    for path in paths:
        if _is_shards(path):
            it = _iter_shard_batches(path, split=split, subjects=subjects, sequences=sequences, stride=int(stride),
                                     max_frames=max_frames, batch_size=int(batch_size), grid_centre=modes[0] if len(modes) == 1 else None)  # fmt: skip
        elif path.is_dir():
            grid = entries[0].mcv_grid
            for e in entries[1:]:
                if e.mcv_grid != grid:
                    raise ValueError(
                        f"models {entries[0].label!r} and {e.label!r} were trained on different grids ({grid} vs {e.mcv_grid}); evaluate them separately on TotalCapture roots"
                    )

            def prev_fn(b: dict) -> np.ndarray:
                p = predict(entries[0], b["mcv"], b["bone_quats"], b["center"], b["yaw"], device=dev)
                return p["stage2"][:, skeleton.TC_ROOT]

            it = _iter_tc_batches(path, split=split, subjects=subjects, sequences=sequences, stride=int(stride), max_frames=max_frames,
                                  batch_size=int(batch_size), modes=modes or ["hull"], grid=grid,
                                  threshold=float(entries[0].info.get("threshold", 0.5)), previous_fn=prev_fn)  # fmt: skip
        else:
            raise FileNotFoundError(f"{path}: neither a shard folder nor a TotalCapture-format root")
        for info, b in it:
            if b is None:
                data_info.append({k: v for k, v in info.items() if k != "cameras"})
                if subsets is None:
                    subsets = _parse_subsets(camera_subsets, len(info["cameras"]) or entries[0].config.num_cameras)
                if bar is not None and info.get("num_frames"):
                    bar.total = (bar.total or 0) + info["num_frames"]
                continue
            nb = len(b["frame"])
            assert subsets is not None
            for sname, mask in subsets.items():
                preds: dict[str, np.ndarray] = {}
                for e in entries:
                    p = predict(
                        e,
                        b["mcv"],
                        b["bone_quats"],
                        b["center"],
                        b["yaw"],
                        device=dev,
                        batch_size=batch_size,
                        camera_mask=mask,
                    )
                    n1, n2 = names(e)
                    preds[n1], preds[n2] = p["stage1"], p["stage2"]
                if baseline:
                    preds["grid_centre"] = np.repeat(
                        np.asarray(b["center"], dtype=np.float64)[:, None, :], b["joints"].shape[1], axis=1
                    )
                meta = {"subject": b["subject"], "sequence": b["sequence"], "frame": b["frame"], "partial": b["partial"],
                        "seen": b["seen"], "grid_centre": b["grid_centre"], "camera_subset": [sname] * nb}  # fmt: skip
                ev.add(preds, b["joints"], meta)
                for k, v in preds.items():
                    preds_store.setdefault(k, []).append(v)
                store["gt"].append(b["joints"])
                store["center"].append(np.asarray(b["center"]))
                store["yaw"].append(np.asarray(b["yaw"]))
                for k in ("subject", "sequence", "frame", "partial", "grid_centre"):
                    store[k].extend(b[k])
                store["camera_subset"].extend([sname] * nb)
                store["source"].extend([str(path)] * nb)
            if not first_mcv and nb:
                first_mcv = {"mcv": b["mcv"][0], "subject": b["subject"][0], "sequence": b["sequence"][0], "frame": b["frame"][0],
                             "root": info.get("dataset_root"), "center": np.asarray(b["center"][0])}  # fmt: skip
            n_frames += nb
            if bar is not None:
                bar.update(nb)
    if bar is not None:
        bar.close()
    if n_frames == 0:
        raise ValueError(
            f"no frames to evaluate in {', '.join(map(str, paths))} (split={split!r}, subjects={subjects}, sequences={sequences})"
        )
    result = ev.result()
    result["meta"]["models"] = {e.label: {"path": e.path, "vision_only": bool(e.config.vision_only), "methods": list(names(e)),
                                          "config": e.config.to_dict(), "training": e.extra} for e in entries}  # fmt: skip
    result["meta"]["data"] = data_info
    result["meta"]["grid_centre_note"] = (
        "the grid centre used for every frame is in the grid_centre breakdown; 'gt' uses ground truth (reproduction only)"
    )
    seconds = time.perf_counter() - t0
    result["meta"]["seconds"] = seconds
    files: dict[str, str] = {}
    if out_dir is None:
        base = Path(entries[0].path).parent if entries[0].path else Path("runs")
        out_dir = base / "eval"
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files["json"] = str(write_json(result, out / "metrics.json"))
    files["csv"] = str(write_csv(result, out / "metrics.csv"))
    table = format_table(result, per_joint=False)
    (out / "report.md").write_text(f"# Evaluation\n\nModels: {', '.join(f'{e.label} ({e.path})' for e in entries)}\n\nData: "
                                   f"{', '.join(map(str, paths))}\n\n{table}", encoding="utf-8")  # fmt: skip
    files["report"] = str(out / "report.md")
    arrays = {"gt": np.concatenate(store["gt"]), "center": np.concatenate(store["center"]), "yaw": np.concatenate(store["yaw"]),
              "frame": np.asarray(store["frame"]), "partial": np.asarray(store["partial"]),
              "subject": np.asarray(store["subject"]), "sequence": np.asarray(store["sequence"]),
              "grid_centre": np.asarray(store["grid_centre"]), "camera_subset": np.asarray(store["camera_subset"])}  # fmt: skip
    for k, v in preds_store.items():
        arrays[f"pred_{k}"] = np.concatenate(v)
    np.savez_compressed(out / "predictions.npz", **arrays)
    files["predictions"] = str(out / "predictions.npz")
    if plots:
        try:
            files.update(_plots(result, ev, arrays, entries, names, out, first_mcv, mattes_root, max_sequence_plots))
        except Exception as exc:  # a plot must never lose the numbers
            log.warning("evaluation plots failed: %s: %s", type(exc).__name__, exc)
            files["plots_error"] = f"{type(exc).__name__}: {exc}"
    return {
        "result": result,
        "files": files,
        "methods": list(result["meta"]["methods"]),
        "seconds": seconds,
        "frames_per_s": n_frames / seconds if seconds > 0 else None,
        "num_frames": n_frames,
    }


def _plots(result: dict, ev: Any, arrays: dict, entries: list[ModelEntry], names: Any, out: Path, first: dict,
           mattes_root: Any, max_seq: int) -> dict[str, str]:  # fmt: skip
    from .plots import plot_mcv_slices, plot_per_joint_errors, plot_sequence_errors, plot_skeletons

    files: dict[str, str] = {}
    methods = [m for e in entries for m in names(e)]
    stage2 = [names(e)[1] for e in entries]
    for js in result["meta"]["joint_sets"]:
        files[f"per_joint_{js}"] = str(
            plot_per_joint_errors(result, out / f"per_joint_{js}.png", joint_set=js, methods=methods)
        )
    # per-frame error along test sequences (one grid-centre mode / camera subset: the first)
    meta = ev.frame_meta()
    key0 = (meta["grid_centre"][0], meta["camera_subset"][0])
    sel_mode = (meta["grid_centre"] == key0[0]) & (meta["camera_subset"] == key0[1])
    seqs: list[tuple[str, str]] = []
    for s, q in zip(meta["subject"][sel_mode], meta["sequence"][sel_mode]):
        if (s, q) not in seqs:
            seqs.append((s, q))
    part = meta["partial"].astype(bool)

    def nparts(sq: tuple[str, str]) -> int:
        m = sel_mode & (meta["subject"] == sq[0]) & (meta["sequence"] == sq[1])
        return int(part[m].sum())

    seqs.sort(key=lambda sq: -nparts(sq))
    series_methods = methods[:1] + stage2 if len(entries) > 1 else methods
    for s, q in seqs[:max_seq]:
        m = sel_mode & (meta["subject"] == s) & (meta["sequence"] == q)
        order = np.argsort(meta["frame"][m].astype(int))
        errs = {k: ev.frame_errors(k)[m][order] for k in series_methods}
        name = f"sequence_{s}_{q}.png"
        files[f"sequence_{s}_{q}"] = str(plot_sequence_errors(errs, out / name, partial=part[m][order],
                                                             frames=meta["frame"][m][order].astype(float),
                                                             title=f"{s} {q}: MPJPE per frame (grid centre {key0[0]}, cameras {key0[1]})"))  # fmt: skip
    # 3D skeletons: ground truth vs each model's stage 2 (vision / fusion), on the sequence plotted first
    if seqs:
        s, q = seqs[0]
        am = (
            (arrays["subject"] == s)
            & (arrays["sequence"] == q)
            & (arrays["grid_centre"] == key0[0])
            & (arrays["camera_subset"] == key0[1])
        )
        idx = np.flatnonzero(am)
        idx = idx[np.argsort(arrays["frame"][idx])]
        pick = idx[np.unique(np.linspace(0, idx.size - 1, min(4, idx.size)).round().astype(int))]
        preds = {(e.label if len(entries) > 1 else "stage 2"): arrays[f"pred_{names(e)[1]}"][pick] for e in entries}
        if len(entries) == 1:
            preds = {"stage 1": arrays[f"pred_{names(entries[0])[0]}"][pick], **preds}
        files["skeletons"] = str(plot_skeletons(arrays["gt"][pick], preds, out / "skeletons.png",
                                                titles=[f"{s} {q} frame {int(f)}" for f in arrays["frame"][pick]]))  # fmt: skip
    # MCV slices beside the mattes of the first evaluated frame
    if first:
        root = mattes_root or first.get("root")
        if root and Path(root).is_dir():
            from .data.totalcapture import TotalCapture

            tc = TotalCapture(root)
            subj = int(str(first["subject"]).lstrip("Ss"))
            seq = tc.open(subj, first["sequence"])
            mats = seq.mattes(int(first["frame"]))
            seq.close()
            vol = np.asarray(first["mcv"])
            hull = vol.min(axis=0)
            files["mcv_slices"] = str(plot_mcv_slices(mats, vol, out / "mcv_slices.png", hull=hull,
                                                      camera_names=[f"cam{k + 1}" for k in range(vol.shape[0])]))  # fmt: skip
        else:
            log.info("no mattes for the MCV slice plot (pass mattes_root)")
    return files


# ------------------------------------------------------------------------------------------------
# CLI
# ------------------------------------------------------------------------------------------------


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``deepfuse evaluate``, defined in :mod:`deepfuse._cli_args` (argparse only, so
    that ``--help`` imports nothing heavy)."""
    from ._cli_args import configure_evaluate

    configure_evaluate(parser)


def run_cli(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.ERROR, format="%(levelname)s %(name)s: %(message)s")
    compare = {}
    for item in args.compare:
        lab, sep, path = item.partition("=")
        if not sep or not lab or not path:
            print(f"deepfuse evaluate: --compare expects LABEL=CHECKPOINT, got {item!r}", file=sys.stderr)
            return 2
        compare[lab] = path
    subsets = None
    if args.camera_subset:
        subsets = ["all="] + list(args.camera_subset)
    try:
        res = evaluate_checkpoint(
            args.checkpoint, args.data, out_dir=args.out, label=args.label, compare=compare, split=args.split,
            subjects=None if args.subjects is None else [s.strip() for s in args.subjects.split(",") if s.strip()],
            sequences=None if args.sequences is None else [s.strip() for s in args.sequences.split(",") if s.strip()],
            grid_centre=args.grid_centre, stride=args.stride, max_frames=args.max_frames, camera_subsets=subsets,
            batch_size=args.batch_size, device=args.device, baseline=not args.no_baseline, plots=not args.no_plots,
            mattes_root=args.mattes_root, progress=not args.no_progress and sys.stderr.isatty(),
        )  # fmt: skip
    except (FileNotFoundError, ValueError) as exc:
        print(f"deepfuse evaluate: {exc}", file=sys.stderr)
        return 2
    from .metrics import format_table

    print(format_table(res["result"], groups=False))
    print(f"{res['num_frames']} frames in {res['seconds']:.1f} s; files in {Path(res['files']['json']).parent}")
    return 0
