"""``deepfuse convert ROOT OUT``: a TotalCapture-format dataset -> training-ready shards.

Per sequence and frame: decode the mattes, find the grid centre (``--center gt|gt_bbox|hull``,
see :mod:`deepfuse.centering`), voxelise the multi-channel volume (K x 64^3 of 35 mm,
:func:`deepfuse.multi_channel_volume_batch` in batches of frames, rayon threads inside), bit-pack
it, and store it with the IMU bone orientations, the ground-truth joints, the grid centre and
yaw and per-frame metadata in HDF5 shards (format: :mod:`deepfuse.data.shards`).

Work is split into shards of at most ``frames_per_shard`` consecutive selected frames of one
sequence (``S{subject}_{sequence}_{part:04d}.h5``). Reliability:

* each shard is written under a hidden temporary name and renamed into place when complete; the
  manifest (``OUT/manifest.json``, written atomically under a lock) lists only complete shards,
  with their sha256 checksums; readers only ever see listed shards;
* a restarted run skips shards that the manifest lists and whose checksum still matches
  (``verify="checksum"``; ``"size"`` only compares the file size), adopts complete shards that a
  kill left unlisted (their stored checksum is recomputed and must match), deletes stale
  temporaries, and redoes the rest; results are identical to an uninterrupted run;
* Ctrl-C or SIGTERM stops workers and deletes their temporaries; a SIGKILL can leave a hidden
  temporary, which the next run deletes;
* a malformed input file raises :class:`~deepfuse.errors.FormatError` naming the file (before
  anything of that sequence is written where the IMU / ground-truth files are at fault);
* the output folder remembers its configuration: converting into it with another
  configuration is refused (``overwrite=True`` starts over).

Parallelism: ``workers`` processes across sequences (spawned, so safe with threads and HDF5),
``threads`` rayon threads each; ``shard=(i, n)`` keeps every n-th selected sequence starting at
i, for cluster array jobs sharing one OUT (all jobs must use the same selection options).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import logging
import math
import os
import queue as _queue
import signal
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..centering import CaptureArea, HullCenterer, gt_center
from ..errors import ArgumentError, DeepfuseError, FormatError
from ..geometry import Camera, VoxelGrid
from . import shards as _sh
from .totalcapture import SEEN_SUBJECTS, SPLITS, TotalCapture

__all__ = [
    "ConvertConfig",
    "ConvertError",
    "convert",
    "select_sequences",
    "sequence_split",
    "configure_parser",
    "run_cli",
]

log = logging.getLogger(__name__)

#: Upper bound on the matte bytes decoded per batch (the batch shrinks for large images).
MATTE_BATCH_BYTES = 256 * 2**20
#: Strides at least this large read frames by seeking instead of decoding every frame.
SEEK_STRIDE = 16

# test hooks (in-process runs only): called after each batch written / each shard committed
_after_batch_hook: Callable[[str, int], None] | None = None
_after_shard_hook: Callable[[dict], None] | None = None


class ConvertError(DeepfuseError, ValueError):
    """The conversion cannot proceed (incompatible existing output, empty selection, ...)."""


@dataclass
class ConvertConfig:
    """Settings that determine the shards' contents (all recorded in the manifest).

    resolution, voxel_size : the MCV grid (R^3 voxels of ``voxel_size`` mm; R a multiple of 8).
    center : ``"hull"`` (default), ``"gt"`` (root joint Hips) or ``"gt_bbox"``.
    threshold : matte foreground threshold on [0, 1] (uint8: 128).
    stride, max_frames : take frames 0, stride, 2*stride, ... of each sequence, at most
        ``max_frames`` of them (None: all).
    frames_per_shard : selected frames per shard file (the unit of resumption).
    cameras : 1-based camera numbers to use (None: all of the calibration).
    distortion : ``"apply"`` or ``"ignore"`` the calibration's radial distortion.
    compression, compression_level : of the MCV (``gzip`` level, ``lzf``, ``none``).
    batch : frames voxelised per call (shrunk so the decoded mattes stay under 256 MiB).
    hull_* : :class:`~deepfuse.centering.HullCenterer` settings (``hull_side`` mm of the coarse
        area, None: from the camera layout).
    """

    resolution: int = 64
    voxel_size: float = 35.0
    center: str = "hull"
    threshold: float = 0.5
    stride: int = 1
    max_frames: int | None = None
    frames_per_shard: int = 2048
    cameras: tuple[int, ...] | None = None
    distortion: str = "apply"
    compression: str = "gzip"
    compression_level: int = 1
    batch: int = 16
    hull_resolution: int = 48
    hull_side: float | None = None
    hull_min_views: int = 3
    hull_miss_tolerance: int = 1
    hull_refine: bool = True
    hull_statistic: str = "centroid"
    hull_floor: float | None = 0.0

    def validate(self) -> ConvertConfig:
        c = self
        c.center = str(c.center).lower().replace("-", "_")
        if c.center not in ("hull", "gt", "gt_bbox"):
            raise ArgumentError(f"center: expected 'hull', 'gt' or 'gt_bbox', got {c.center!r}")
        if int(c.resolution) <= 0 or int(c.resolution) % 8:
            raise ArgumentError(f"resolution: must be a positive multiple of 8 (bit packing), got {c.resolution}")
        if not (float(c.voxel_size) > 0 and math.isfinite(float(c.voxel_size))):
            raise ArgumentError(f"voxel_size: must be positive, got {c.voxel_size}")
        if not 0.0 <= float(c.threshold) <= 1.0:
            raise ArgumentError(f"threshold: must be in [0, 1], got {c.threshold}")
        if int(c.stride) < 1:
            raise ArgumentError(f"stride: must be >= 1, got {c.stride}")
        if c.max_frames is not None and int(c.max_frames) < 1:
            raise ArgumentError(f"max_frames: must be >= 1, got {c.max_frames}")
        if int(c.frames_per_shard) < 1:
            raise ArgumentError(f"frames_per_shard: must be >= 1, got {c.frames_per_shard}")
        if int(c.batch) < 1:
            raise ArgumentError(f"batch: must be >= 1, got {c.batch}")
        if c.distortion not in ("apply", "ignore"):
            raise ArgumentError(f"distortion: expected 'apply' or 'ignore', got {c.distortion!r}")
        if c.hull_statistic not in ("centroid", "bbox"):
            raise ArgumentError(f"hull_statistic: expected 'centroid' or 'bbox', got {c.hull_statistic!r}")
        if int(c.hull_resolution) < 2:
            raise ArgumentError(f"hull_resolution: must be >= 2, got {c.hull_resolution}")
        if c.compression not in ("gzip", "lzf", "none"):
            raise ArgumentError(f"compression: expected 'gzip', 'lzf' or 'none', got {c.compression!r}")
        c.resolution, c.stride, c.frames_per_shard, c.batch = (
            int(c.resolution),
            int(c.stride),
            int(c.frames_per_shard),
            int(c.batch),
        )
        c.voxel_size, c.threshold = float(c.voxel_size), float(c.threshold)
        c.max_frames = None if c.max_frames is None else int(c.max_frames)
        c.hull_floor = None if c.hull_floor is None else float(c.hull_floor)
        c.cameras = None if c.cameras is None else tuple(int(k) for k in c.cameras)
        return c

    def content(self) -> dict:
        """The settings that affect shard contents (``batch`` does not)."""
        d = asdict(self)
        d.pop("batch")
        d["cameras"] = None if self.cameras is None else list(self.cameras)
        return d


# --- selection ----------------------------------------------------------------------------
def sequence_split(subject: int, sequence: str) -> str:
    """``"train"``, ``"test"`` or ``"other"``: the standard TotalCapture split of a sequence."""
    for name in ("train", "test"):
        subjects, seqs = SPLITS[name]
        if int(subject) in subjects and str(sequence).lower() in seqs:
            return name
    return "other"


def _parse_list(value: Any, kind: type) -> list | None:
    if value is None:
        return None
    if isinstance(value, str):
        items = [v.strip() for v in value.replace(";", ",").split(",") if v.strip()]
    elif isinstance(value, (int, np.integer)):
        items = [value]
    else:
        items = list(value)
    out = []
    for v in items:
        if kind is int:
            s = str(v).strip().lower().lstrip("s")
            try:
                out.append(int(s))
            except ValueError:
                raise ArgumentError(f"expected subject numbers like 1,2 or S1,S2, got {v!r}") from None
        else:
            out.append(str(v).strip().lower())
    return out


def select_sequences(
    available: Sequence[tuple[int, str]],
    split: str = "all",
    subjects: Any = None,
    sequences: Any = None,
    shard: tuple[int, int] = (0, 1),
) -> list[tuple[int, str]]:
    """The (subject, sequence) pairs a run converts: present on disk, in ``split`` (``all``,
    ``train``, ``test``, ``test_seen``, ``test_unseen``), in ``subjects`` / ``sequences`` if given,
    then every n-th of the sorted list starting at i for ``shard=(i, n)``."""
    pairs = sorted({(int(s), str(q).lower()) for s, q in available})
    sp = str(split).lower()
    if sp != "all":
        if sp not in SPLITS:
            raise ArgumentError(f"split: expected all or one of {sorted(SPLITS)}, got {split!r}")
        subj, seqs = SPLITS[sp]
        pairs = [p for p in pairs if p[0] in subj and p[1] in seqs]
    su = _parse_list(subjects, int)
    if su is not None:
        pairs = [p for p in pairs if p[0] in set(su)]
    sq = _parse_list(sequences, str)
    if sq is not None:
        pairs = [p for p in pairs if p[1] in set(sq)]
    i, n = int(shard[0]), int(shard[1])
    if n < 1 or not 0 <= i < n:
        raise ArgumentError(f"shard: expected i/n with 0 <= i < n, got {i}/{n}")
    return pairs[i::n]


def _parse_shard(text: str) -> tuple[int, int]:
    try:
        a, b = str(text).split("/")
        i, n = int(a), int(b)
    except ValueError:
        raise ArgumentError(f"--shard: expected i/n (e.g. 0/4), got {text!r}") from None
    if n < 1 or not 0 <= i < n:
        raise ArgumentError(f"--shard: expected 0 <= i < n, got {text!r}")
    return i, n


# --- per-process state ------------------------------------------------------------------------
_CENTERERS: dict[str, HullCenterer] = {}


def _centerer(cams: list[Camera], cfg: ConvertConfig, threads: int | None) -> HullCenterer:
    key = hashlib.sha256(_sh.canonical_json([[c.to_dict() for c in cams], cfg.content(), threads]).encode()).hexdigest()
    hc = _CENTERERS.get(key)
    if hc is None:
        area = CaptureArea.from_cameras(cams, cfg.hull_resolution, cfg.hull_side)
        hc = HullCenterer(
            cams,
            area,
            threshold=cfg.threshold,
            min_views=cfg.hull_min_views,
            miss_tolerance=cfg.hull_miss_tolerance,
            refine=cfg.hull_refine,
            statistic=cfg.hull_statistic,
            floor=cfg.hull_floor,
            num_threads=threads,
        )
        _CENTERERS[key] = hc
    return hc


def _shard_name(subject: int, sequence: str, part: int) -> str:
    return f"S{subject}_{sequence}_{part:04d}{_sh.SHARD_SUFFIX}"


def _shard_prefix(subject: int, sequence: str) -> str:
    return f"S{subject}_{sequence}_"


def _cameras_of(ds: TotalCapture, cfg: ConvertConfig) -> tuple[list[Camera], list[int]]:
    cams = ds.cameras
    if cfg.cameras is None:
        return cams, list(range(1, len(cams) + 1))
    for k in cfg.cameras:
        if not 1 <= k <= len(cams):
            raise ArgumentError(f"cameras: camera {k} does not exist (the calibration has {len(cams)})")
    return [cams[k - 1] for k in cfg.cameras], list(cfg.cameras)


def _iter_mattes(seq: Any, cam_numbers: list[int], frames: np.ndarray, stride: int) -> Iterator[Any]:
    """Yield the mattes of the given (sorted, evenly spaced) frames: (K, H, W) uint8 or a list."""
    if frames.size == 0:
        return
    sources = [seq.matte_source(c) for c in cam_numbers]

    def stack(fs: list[np.ndarray]) -> Any:
        return np.stack(fs) if len({f.shape for f in fs}) == 1 else fs

    if stride >= SEEK_STRIDE:
        for i in frames:
            yield stack([s.read(int(i)) for s in sources])
        return
    start, stop = int(frames[0]), int(frames[-1]) + 1
    iters = [s.iter(start, stop) for s in sources]
    want = set(int(i) for i in frames)
    for i in range(start, stop):
        try:
            fs = [next(it) for it in iters]
        except StopIteration:
            raise FormatError(
                f"S{seq.subject} {seq.sequence}: mattes end before frame {i}", seq.paths.get("mattes_dir")
            ) from None
        if i in want:
            yield stack(fs)


def _visibility(cams: list[Camera], joints: np.ndarray) -> np.ndarray:
    """(n, K, J) bool: joint inside camera k's image (in front of it)."""
    if joints.shape[0] == 0:
        return np.zeros((0, len(cams), joints.shape[1]), dtype=bool)
    return np.stack([c.pixels(joints)[1] for c in cams], axis=1)


def _entry(
    attrs: dict,
    sha: str,
    nbytes: int,
    partial: int,
    fallbacks: int,
    mismatches: list[str],
    seconds: float,
    timings: dict,
    status: str,
) -> dict:
    return {
        "subject": attrs["subject"],
        "sequence": attrs["sequence"],
        "part": attrs["part"],
        "num_parts": attrs["num_parts"],
        "frames": attrs["frames"],
        "first_frame": attrs["first_frame"],
        "last_frame": attrs["last_frame"],
        "stride": attrs["stride"],
        "split": attrs["split"],
        "seen": attrs["seen"],
        "sha256": sha,
        "bytes": int(nbytes),
        "partial_frames": int(partial),
        "center_fallbacks": int(fallbacks),
        "mismatches": list(mismatches),
        "seconds": round(float(seconds), 4),
        "timings": {k: round(float(v), 5) for k, v in timings.items()},
        "status": status,
    }


def _adopt(path: Path, config_hash: str, mismatches: list[str]) -> dict | None:
    """Manifest entry of a complete shard a killed run left unlisted, if it checks out."""
    try:
        attrs = _sh.read_shard_attrs(path)
        if attrs.get("config_hash") != config_hash or not attrs.get("sha256"):
            return None
        sha = _sh.shard_checksum(path)
        if sha != attrs["sha256"]:
            return None
        import h5py

        with h5py.File(path, "r") as f:
            partial = int(np.count_nonzero(f["partial"][()]))
            fallbacks = int(np.count_nonzero(~f["center_ok"][()]))
    except (FormatError, OSError, KeyError):
        return None
    return _entry(attrs, sha, path.stat().st_size, partial, fallbacks, mismatches, 0.0, {}, "adopted")


def _existing_ok(path: Path, entry: dict, verify: str) -> bool:
    if not path.is_file():
        return False
    if verify == "size":
        return path.stat().st_size == int(entry.get("bytes", -1))
    try:
        return _sh.shard_checksum(path) == entry.get("sha256")
    except FormatError:
        return False


# --- the per-sequence worker -------------------------------------------------------------------
def _convert_sequence(task: dict, emit: Callable[[str, Any], None]) -> list[dict]:
    """Convert (or skip / adopt) every shard of one sequence. Returns the shard entries."""
    t_open = time.perf_counter()
    cfg = ConvertConfig(**task["config"]).validate()
    out = Path(task["out"])
    threads = task["threads"]
    subject, sequence = int(task["subject"]), str(task["sequence"])
    ds = TotalCapture(task["root"], distortion=cfg.distortion)
    cams, cam_numbers = _cameras_of(ds, cfg)
    seq = ds.open(subject, sequence)
    try:
        n_all = seq.num_frames  # parses IMU + ground truth, counts mattes: FormatError names the file
        mismatches = seq.mismatches
        frames = np.arange(0, n_all, cfg.stride, dtype=np.int64)
        if cfg.max_frames is not None:
            frames = frames[: cfg.max_frames]
        fps = cfg.frames_per_shard
        num_parts = max(1, math.ceil(frames.size / fps)) if frames.size else 0
        split = sequence_split(subject, sequence)
        seen = subject in SEEN_SUBJECTS
        config_hash = task["config_hash"]
        done: dict = task["done"]
        emit("planned", int(frames.size))
        entries = []
        todo = []
        for part in range(num_parts):
            name = _shard_name(subject, sequence, part)
            final = out / name
            for t in _sh.temp_paths_of(final):  # left by a killed run of this job
                with contextlib.suppress(OSError):
                    t.unlink()
            pf = frames[part * fps : (part + 1) * fps]
            if name in done and _existing_ok(final, done[name], task["verify"]):
                e = dict(done[name], status="skipped")
                entries.append(e)
                emit("shard", (name, e))
                emit("progress", (int(pf.size), "skipped"))
                continue
            if name not in done and final.is_file():
                e = _adopt(final, config_hash, mismatches)
                if e is not None:
                    entries.append(e)
                    emit("shard", (name, e))
                    emit("progress", (int(pf.size), "skipped"))
                    continue
            if final.exists():
                log.warning("%s: existing shard does not match the manifest; converting it again", final)
                final.unlink()
            todo.append((part, name, pf))
        if not todo:
            return entries
        for c in cam_numbers:  # a missing camera fails here, before any file is written
            seq.matte_source(c)
        joints_all = seq.joints
        bone_all = seq.bone_quats
        jq_all = seq.joint_quats
        meta_s = time.perf_counter() - t_open
        hc = _centerer(cams, cfg, threads) if cfg.center == "hull" else None
        frame_bytes = sum(c.width * c.height for c in cams)
        batch = max(1, min(cfg.batch, MATTE_BATCH_BYTES // max(frame_bytes, 1)))
        r = cfg.resolution
        for part, name, pf in todo:
            t0 = time.perf_counter()
            tm = {
                "meta": meta_s,
                "decode": 0.0,
                "center": 0.0,
                "voxelize": 0.0,
                "pack": 0.0,
                "write": 0.0,
                "commit": 0.0,
            }
            meta_s = 0.0
            joints = np.ascontiguousarray(joints_all[pf])
            bone = np.ascontiguousarray(bone_all[pf])
            jq = None if jq_all is None else np.ascontiguousarray(jq_all[pf])
            vis = _visibility(cams, joints)
            partial = ~vis.reshape(vis.shape[0], -1).all(axis=1)
            attrs = {
                "format": _sh.FORMAT_NAME,
                "version": _sh.FORMAT_VERSION,
                "subject": subject,
                "sequence": sequence,
                "part": part,
                "num_parts": num_parts,
                "frames": int(pf.size),
                "first_frame": int(pf[0]),
                "last_frame": int(pf[-1]),
                "stride": cfg.stride,
                "split": split,
                "seen": bool(seen),
                "config_hash": config_hash,
                "config": task["content"],
            }
            fallbacks = 0
            prev_center = None
            with _sh.ShardWriter(
                out / name, pf.size, len(cams), r, attrs, with_joint_quats=jq is not None,
                compression=cfg.compression, compression_level=cfg.compression_level,
            ) as w:  # fmt: skip
                it = _iter_mattes(seq, cam_numbers, pf, cfg.stride)
                for a in range(0, pf.size, batch):
                    b = min(pf.size, a + batch)
                    ts = time.perf_counter()
                    mattes = [next(it) for _ in range(a, b)]
                    tm["decode"] += time.perf_counter() - ts
                    ts = time.perf_counter()
                    if hc is not None:
                        res = hc.batch(mattes, previous=prev_center)
                        centers = np.stack([x.center for x in res])
                        ok = np.array([x.ok for x in res])
                        nvox = np.array([x.num_voxels for x in res], dtype=np.int32)
                        prev_center = centers[-1]
                    else:
                        centers = gt_center(joints[a:b], "root" if cfg.center == "gt" else "bbox")
                        ok = np.ones(b - a, dtype=bool)
                        nvox = np.zeros(b - a, dtype=np.int32)
                    fallbacks += int(np.count_nonzero(~ok))
                    tm["center"] += time.perf_counter() - ts
                    ts = time.perf_counter()
                    from ..volumes import multi_channel_volume_batch

                    grids = [VoxelGrid(tuple(c), 0.0, r, cfg.voxel_size) for c in centers]
                    mcv = multi_channel_volume_batch(mattes, cams, grids, cfg.threshold, num_threads=threads)
                    tm["voxelize"] += time.perf_counter() - ts
                    ts = time.perf_counter()
                    packed = np.packbits(mcv, axis=-1)
                    tm["pack"] += time.perf_counter() - ts
                    ts = time.perf_counter()
                    arrays = {
                        "mcv_packed": packed,
                        "bone_quats": bone[a:b],
                        "joints": joints[a:b],
                        "center": centers,
                        "yaw": np.zeros(b - a),
                        "frame": pf[a:b],
                        "partial": partial[a:b],
                        "joint_visible": vis[a:b],
                        "center_ok": ok,
                        "center_voxels": nvox,
                    }
                    if jq is not None:
                        arrays["joint_quats"] = jq[a:b]
                    w.write(**arrays)
                    tm["write"] += time.perf_counter() - ts
                    emit("progress", (b - a, "converted"))
                    if _after_batch_hook is not None:
                        _after_batch_hook(name, b)
                ts = time.perf_counter()
                sha, nbytes = w.commit()
                tm["commit"] += time.perf_counter() - ts
            e = _entry(
                attrs, sha, nbytes, int(partial.sum()), fallbacks, mismatches, time.perf_counter() - t0, tm, "converted"
            )
            entries.append(e)
            emit("shard", (name, e))
        return entries
    finally:
        seq.close()


# --- worker processes ------------------------------------------------------------------------
_QUEUE: Any = None


def _worker_init(q: Any, level: int) -> None:
    global _QUEUE
    _QUEUE = q
    logging.basicConfig(level=level)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and terminates us

    def _term(signum: int, frame: Any) -> None:
        raise SystemExit(128 + signum)  # unwinds: ShardWriter deletes its temporary file

    signal.signal(signal.SIGTERM, _term)


def _worker_run(task: dict) -> list[dict]:
    key = (task["subject"], task["sequence"])

    def emit(kind: str, payload: Any) -> None:
        _QUEUE.put((key, kind, payload))

    return _convert_sequence(task, emit)


# --- the driver ------------------------------------------------------------------------------
def _config_diff(a: dict, b: dict) -> list[str]:
    keys = sorted(set(a) | set(b))
    return [f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in keys if a.get(k) != b.get(k)]


def convert(
    root: str | os.PathLike,
    out: str | os.PathLike,
    config: ConvertConfig | None = None,
    *,
    split: str = "all",
    subjects: Any = None,
    sequences: Any = None,
    shard: tuple[int, int] = (0, 1),
    workers: int = 1,
    threads: int | None = None,
    overwrite: bool = False,
    verify: str = "checksum",
    progress: bool = True,
    keep_going: bool = False,
) -> dict:
    """Convert the selected sequences of a TotalCapture-format tree at ``root`` into shards in
    ``out`` (see the module docstring). Returns a report dict:

    ``out``, ``sequences`` (list of ``S{n} seq``), ``shards`` (entries of this run, each with a
    ``status`` of converted / skipped / adopted), ``frames`` (selected), ``converted_frames``,
    ``skipped_frames``, ``seconds``, ``frames_per_s`` (converted frames / wall time),
    ``timings`` (seconds per stage summed over shards: meta, decode, center, voxelize, pack,
    write, commit), ``partial_frames``, ``center_fallbacks``, ``failures`` (with
    ``keep_going``), ``config``.
    """
    t_start = time.perf_counter()
    cfg = (config or ConvertConfig()).validate()
    if verify not in ("checksum", "size"):
        raise ArgumentError(f"verify: expected 'checksum' or 'size', got {verify!r}")
    workers = int(workers)
    if workers < 1:
        raise ArgumentError(f"workers: must be >= 1, got {workers}")
    root = Path(root).resolve()
    out = Path(out)
    ds = TotalCapture(root, distortion=cfg.distortion)
    cams, cam_numbers = _cameras_of(ds, cfg)
    pairs = select_sequences(ds.sequences(), split, subjects, sequences, shard)
    content = cfg.content()
    content["cameras"] = [c.to_dict() for c in cams]
    content["camera_numbers"] = cam_numbers
    content["grid"] = {"resolution": cfg.resolution, "voxel_size": cfg.voxel_size}
    content["mcv_packing"] = "np.packbits(mcv, axis=-1, bitorder='big')"
    content["format_version"] = _sh.FORMAT_VERSION
    config_hash = hashlib.sha256(_sh.canonical_json(content).encode()).hexdigest()
    full_config = dict(content, dataset_root=str(root), center_mode=cfg.center)
    from .. import __version__

    full_config["deepfuse_version"] = __version__
    out.mkdir(parents=True, exist_ok=True)

    def init(m: dict | None) -> dict:
        if m is not None and m.get("config_hash") != config_hash:
            if not overwrite:
                diff = _config_diff(m.get("config", {}), full_config)
                diff = [d for d in diff if not d.startswith(("dataset_root", "deepfuse_version"))]
                raise ConvertError(
                    f"{out}: holds shards converted with another configuration ({'; '.join(diff[:6]) or 'config hash differs'}); "
                    "convert into a new folder or pass overwrite=True (--overwrite) to start over"
                )
            for name in list(m.get("shards", {})):
                with contextlib.suppress(OSError):
                    (out / name).unlink()
            m = None
        if m is None:
            m = {
                "format": _sh.FORMAT_NAME,
                "version": _sh.FORMAT_VERSION,
                "config": full_config,
                "config_hash": config_hash,
                "shards": {},
            }
        elif m["config"].get("dataset_root") != str(root):
            log.warning(
                "%s: converting %s into shards made from %s (same configuration)",
                out,
                root,
                m["config"].get("dataset_root"),
            )
        return m

    manifest = _sh.update_manifest(out, init)
    report: dict[str, Any] = {
        "out": str(out),
        "root": str(root),
        "sequences": [f"S{s} {q}" for s, q in pairs],
        "shards": [],
        "frames": 0,
        "converted_frames": 0,
        "skipped_frames": 0,
        "failures": [],
        "config": full_config,
    }
    if not pairs:
        report.update(
            seconds=time.perf_counter() - t_start, frames_per_s=0.0, timings={}, partial_frames=0, center_fallbacks=0
        )
        return report
    if threads is None:
        threads = max(1, (os.cpu_count() or 1) // min(workers, len(pairs)))
    tasks = []
    for s, q in pairs:
        prefix = _shard_prefix(s, q)
        done = {
            k: v
            for k, v in manifest["shards"].items()
            if k.startswith(prefix) and k[len(prefix) :].split(".")[0].isdigit()
        }
        tasks.append(
            {"root": str(root), "out": str(out), "subject": s, "sequence": q, "config": asdict(cfg),
             "content": content, "config_hash": config_hash, "done": done, "verify": verify, "threads": threads}
        )  # fmt: skip

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=0, unit="frame", desc="convert", dynamic_ncols=True, smoothing=0.1, file=sys.stderr)
    recorded: dict[str, str] = {}

    def on_event(kind: str, payload: Any) -> None:
        if kind == "planned":
            report["frames"] += int(payload)
            if bar is not None:
                bar.total += int(payload)
                bar.refresh()
        elif kind == "progress":
            n, how = payload
            report["converted_frames" if how == "converted" else "skipped_frames"] += int(n)
            if bar is not None:
                bar.update(int(n))
        elif kind == "shard":
            name, e = payload
            if recorded.get(name) == e["sha256"]:
                return
            recorded[name] = e["sha256"]
            report["shards"].append(dict(e, name=name))
            if e["status"] != "skipped":

                def add(m: dict | None) -> dict:
                    m = init(m)
                    m["shards"][name] = {k: v for k, v in e.items() if k != "status"}
                    return m

                _sh.update_manifest(out, add)
                if _after_shard_hook is not None:
                    _after_shard_hook(dict(e, name=name))

    def sweep() -> None:
        for s, q in pairs:
            prefix = f".{_shard_prefix(s, q)}"
            with contextlib.suppress(OSError):
                for e in os.scandir(out):
                    if e.name.startswith(prefix) and _sh._TMP_MARK in e.name:
                        with contextlib.suppress(OSError):
                            os.unlink(e.path)

    def fail(task: dict, exc: BaseException) -> None:
        msg = f"S{task['subject']} {task['sequence']}: {type(exc).__name__}: {exc}"
        if not keep_going:
            raise exc
        log.error("%s", msg)
        report["failures"].append(msg)

    try:
        if workers == 1 or len(tasks) == 1:
            for task in tasks:
                try:
                    _convert_sequence(task, on_event)
                except (DeepfuseError, OSError, ValueError) as exc:
                    fail(task, exc)
        else:
            import multiprocessing as mp

            ctx = mp.get_context("spawn")
            q = ctx.Queue()
            pool = ctx.Pool(min(workers, len(tasks)), initializer=_worker_init, initargs=(q, log.getEffectiveLevel()))
            try:
                pending = [(t, pool.apply_async(_worker_run, (t,))) for t in tasks]

                def drain(timeout: float) -> None:
                    try:
                        key, kind, payload = q.get(timeout=timeout)
                    except _queue.Empty:
                        return
                    on_event(kind, payload)
                    while True:
                        try:
                            key, kind, payload = q.get_nowait()
                        except _queue.Empty:
                            return
                        on_event(kind, payload)

                while pending:
                    drain(0.1)
                    still = []
                    for t, res in pending:
                        if not res.ready():
                            still.append((t, res))
                            continue
                        try:
                            for e in res.get():
                                on_event("shard", (_shard_name(e["subject"], e["sequence"], e["part"]), e))
                        except (DeepfuseError, OSError, ValueError) as exc:
                            fail(t, exc)
                    pending = still
                drain(0.05)
                pool.close()
                pool.join()
            except BaseException:
                pool.terminate()
                pool.join()
                raise
    except BaseException:
        sweep()
        raise
    finally:
        if bar is not None:
            bar.close()
    elapsed = time.perf_counter() - t_start
    timings: dict[str, float] = {}
    for e in report["shards"]:
        for k, v in e.get("timings", {}).items():
            timings[k] = timings.get(k, 0.0) + v
    # authoritative counts from the shard entries (progress events only drive the bar)
    report["converted_frames"] = sum(e["frames"] for e in report["shards"] if e["status"] == "converted")
    report["skipped_frames"] = sum(e["frames"] for e in report["shards"] if e["status"] != "converted")
    report["frames"] = report["converted_frames"] + report["skipped_frames"]
    report["seconds"] = elapsed
    report["frames_per_s"] = report["converted_frames"] / elapsed if elapsed > 0 else 0.0
    report["timings"] = timings
    report["partial_frames"] = sum(e["partial_frames"] for e in report["shards"])
    report["center_fallbacks"] = sum(e["center_fallbacks"] for e in report["shards"])
    report["workers"] = workers
    report["threads"] = threads
    return report


# --- CLI -------------------------------------------------------------------------------------
def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``deepfuse convert``."""
    d = ConvertConfig()
    p = parser
    p.add_argument(
        "root", metavar="ROOT", help="TotalCapture-format dataset folder (calibration.cal, imu/, vicon/, mattes/)"
    )
    p.add_argument("out", metavar="OUT", help="output folder (shards + manifest.json); resumes if it exists")
    g = p.add_argument_group("selection")
    g.add_argument(
        "--split",
        default="all",
        choices=["all", "train", "test", "test_seen", "test_unseen"],
        help="standard split to convert (default all)",
    )
    g.add_argument("--subjects", default=None, help="comma-separated subject numbers, e.g. 1,2,3")
    g.add_argument("--sequences", default=None, help="comma-separated sequence names, e.g. walking2,acting3")
    g.add_argument("--max-frames", type=int, default=None, help="at most this many (strided) frames per sequence")
    g.add_argument("--stride", type=int, default=d.stride, help="take every n-th frame (default 1)")
    g.add_argument(
        "--shard", default="0/1", metavar="I/N", help="take every N-th selected sequence starting at I (array jobs)"
    )
    g.add_argument("--cameras", default=None, help="comma-separated 1-based camera numbers (default all)")
    v = p.add_argument_group("volumes")
    v.add_argument(
        "--center", default=d.center, choices=["hull", "gt", "gt_bbox", "gt-bbox"], help="grid centre (default hull)"
    )
    v.add_argument("--resolution", type=int, default=d.resolution, help="grid voxels per side (default 64)")
    v.add_argument("--voxel-size", type=float, default=d.voxel_size, help="voxel size in mm (default 35)")
    v.add_argument(
        "--threshold", type=float, default=d.threshold, help="matte foreground threshold on [0,1] (default 0.5)"
    )
    v.add_argument(
        "--distortion", default=d.distortion, choices=["apply", "ignore"], help="use the calibration's distortion"
    )
    v.add_argument(
        "--hull-side", type=float, default=None, help="side of the coarse hull area in mm (default from the cameras)"
    )
    v.add_argument(
        "--hull-resolution",
        type=int,
        default=d.hull_resolution,
        help="voxels per side of the coarse hull grid (default 48)",
    )
    v.add_argument(
        "--hull-floor", default="0", help="floor height in mm below which the hull is cut ('none': no cut; default 0)"
    )
    v.add_argument(
        "--hull-statistic", default=d.hull_statistic, choices=["centroid", "bbox"], help="hull centre statistic"
    )
    v.add_argument("--hull-min-views", type=int, default=d.hull_min_views)
    v.add_argument("--hull-miss-tolerance", type=int, default=d.hull_miss_tolerance)
    v.add_argument("--no-hull-refine", action="store_true", help="skip the finer second hull pass")
    o = p.add_argument_group("output and execution")
    o.add_argument(
        "--frames-per-shard", type=int, default=d.frames_per_shard, help="frames per shard file (default 2048)"
    )
    o.add_argument("--compression", default=d.compression, choices=["gzip", "lzf", "none"])
    o.add_argument("--compression-level", type=int, default=d.compression_level)
    o.add_argument("--batch", type=int, default=d.batch, help="frames voxelised per call (default 16)")
    o.add_argument("--workers", type=int, default=1, help="processes across sequences (default 1)")
    o.add_argument("--threads", type=int, default=None, help="voxeliser threads per process (default cores / workers)")
    o.add_argument("--overwrite", action="store_true", help="discard shards of another configuration in OUT")
    o.add_argument(
        "--verify", default="checksum", choices=["checksum", "size"], help="how complete shards are verified on resume"
    )
    o.add_argument("--keep-going", action="store_true", help="report a failing sequence and continue with the others")
    o.add_argument("--no-progress", action="store_true", help="no progress bar")
    o.add_argument("--report", default=None, metavar="FILE", help="also write the run report as JSON")


def run_cli(args: argparse.Namespace) -> int:
    """Run ``deepfuse convert`` from parsed arguments; returns the exit status."""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        cfg = ConvertConfig(
            resolution=args.resolution,
            voxel_size=args.voxel_size,
            center=args.center,
            threshold=args.threshold,
            stride=args.stride,
            max_frames=args.max_frames,
            frames_per_shard=args.frames_per_shard,
            cameras=None if args.cameras is None else tuple(_parse_list(args.cameras, int) or ()),
            distortion=args.distortion,
            compression=args.compression,
            compression_level=args.compression_level,
            batch=args.batch,
            hull_side=args.hull_side,
            hull_resolution=args.hull_resolution,
            hull_statistic=args.hull_statistic,
            hull_floor=None if str(args.hull_floor).lower() == "none" else float(args.hull_floor),
            hull_min_views=args.hull_min_views,
            hull_miss_tolerance=args.hull_miss_tolerance,
            hull_refine=not args.no_hull_refine,
        )
        shard = _parse_shard(args.shard)
        cfg.validate()
    except (DeepfuseError, ValueError) as exc:
        print(f"deepfuse convert: {exc}", file=sys.stderr)
        return 2
    old = signal.getsignal(signal.SIGTERM)

    def _term(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    with contextlib.suppress(ValueError):  # not in the main thread
        signal.signal(signal.SIGTERM, _term)
    try:
        rep = convert(
            args.root,
            args.out,
            cfg,
            split=args.split,
            subjects=args.subjects,
            sequences=args.sequences,
            shard=shard,
            workers=args.workers,
            threads=args.threads,
            overwrite=args.overwrite,
            verify=args.verify,
            progress=not args.no_progress,
            keep_going=args.keep_going,
        )
    except DeepfuseError as exc:
        print(f"deepfuse convert: error: {exc}", file=sys.stderr)
        return 1
    finally:
        with contextlib.suppress(ValueError, TypeError):
            signal.signal(signal.SIGTERM, old)
    if not rep["sequences"]:
        print("deepfuse convert: no sequence matches the selection", file=sys.stderr)
        return 1
    if args.report:
        _sh.atomic_write_json(args.report, rep)
    n_conv = sum(1 for e in rep["shards"] if e["status"] == "converted")
    n_skip = len(rep["shards"]) - n_conv
    print(
        f"deepfuse convert: {len(rep['sequences'])} sequences, {rep['frames']} frames -> {args.out} "
        f"({n_conv} shards converted, {n_skip} already complete; {rep['converted_frames']} frames in "
        f"{rep['seconds']:.1f} s = {rep['frames_per_s']:.1f} frames/s; centre {cfg.center}, "
        f"{rep['center_fallbacks']} hull fallbacks, {rep['partial_frames']} partial frames)"
    )
    if rep["failures"]:
        for f in rep["failures"]:
            print(f"deepfuse convert: failed: {f}", file=sys.stderr)
        return 1
    return 0
