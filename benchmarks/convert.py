"""Conversion throughput: ``deepfuse convert`` end to end (decode + centre + pack +
write) on a synthetic TotalCapture-format dataset (or a given one), with the share of time per
stage, and the read rate of the resulting :class:`~deepfuse.data.shards.ShardDataset`.

Usage::

    python benchmarks/convert.py                        # 2 subjects x 2 sequences x 120 frames, 480x270
    python benchmarks/convert.py --render-scale 1.0     # full 1920x1080 mattes (like the real data)
    python benchmarks/convert.py --root /data/TotalCapture --max-frames 500 --subjects 1
    python benchmarks/convert.py --center gt hull --workers 1 2

Prints the machine, the configuration and, per run, frames/s and seconds per stage, the CPU
time per frame (this process and its workers) and the projected time to convert a dataset of
``--project-frames`` frames (default: all of TotalCapture, about 236 k frames x 8 cameras) on
this machine and on ``--project-cores`` cores (CPU time / cores: perfect scaling over workers,
an optimistic bound that ignores disk and memory bandwidth).
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from _machine import describe

STAGES = ("meta", "decode", "center", "pack", "write", "commit")


def machine() -> str:
    import deepfuse

    return describe(f"deepfuse {deepfuse.__version__}, voxeliser threads default {deepfuse.get_num_threads()}")


def cpu_seconds() -> float:
    """CPU seconds (user + system) of this process and of its waited-for children."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--root", default=None, help="existing TotalCapture-format dataset (default: generate a synthetic one)"
    )
    p.add_argument("--subjects", default=None, help="subjects to convert from --root (e.g. 1,2)")
    p.add_argument("--sequences", default=None, help="sequences to convert from --root")
    p.add_argument("--max-frames", type=int, default=None, help="frames per sequence (from --root)")
    p.add_argument("--frames", type=int, default=120, help="synthetic frames per sequence (default 120)")
    p.add_argument("--render-scale", type=float, default=0.25, help="synthetic matte scale of 1920x1080 (default 0.25)")
    p.add_argument("--matte-format", default="mp4", choices=["mp4", "png"])
    p.add_argument("--center", nargs="+", default=["gt", "hull"], help="centre modes to time (default gt hull)")
    p.add_argument("--workers", nargs="+", type=int, default=[1], help="worker counts to time (default 1)")
    p.add_argument("--threads", type=int, default=None, help="voxeliser threads per worker")
    p.add_argument("--compression", default="gzip", choices=["gzip", "none"])
    p.add_argument("--read-items", type=int, default=300, help="random items read from the shards (0: skip)")
    p.add_argument("--keep", default=None, help="keep the outputs in this folder")
    p.add_argument("--project-frames", type=int, default=236_000, help="frames of the projection (TotalCapture)")
    p.add_argument("--project-cores", type=int, default=16, help="cores of the second projection")
    args, unknown = p.parse_known_args(argv)
    if unknown:
        print(f"benchmarks/convert.py: ignoring arguments {unknown}", file=sys.stderr)

    import logging

    logging.basicConfig(level=logging.ERROR)
    from deepfuse.data import convert as cv
    from deepfuse.data.shards import ShardDataset

    print(f"machine: {machine()}")
    tmp = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="deepfuse_bench_convert_"))
    tmp.mkdir(parents=True, exist_ok=True)
    try:
        if args.root:
            root = Path(args.root)
            sel = dict(subjects=args.subjects, sequences=args.sequences)
            print(f"dataset: {root}")
        else:
            from deepfuse.synth import generate

            root = tmp / "synth"
            t = time.perf_counter()
            generate(root, subjects=(1, 2), sequences=["walking2", "acting1"], frames=args.frames,
                     render_scale=args.render_scale, matte_format=args.matte_format, progress=False, seed=0)  # fmt: skip
            print(f"dataset: synthetic, 2 subjects x 2 sequences x {args.frames} frames, mattes "
                  f"{round(1920 * args.render_scale)}x{round(1080 * args.render_scale)} {args.matte_format}, "
                  f"generated in {time.perf_counter() - t:.1f} s")  # fmt: skip
            sel = {}
        from deepfuse.data.totalcapture import TotalCapture

        cams = TotalCapture(root).cameras
        print(f"cameras: {len(cams)} x {cams[0].image_size[0]}x{cams[0].image_size[1]}; packed mattes; "
              f"compression {args.compression}; threshold 0.5")  # fmt: skip
        raw = sum(c.width * c.height for c in cams) / 8 / 1024
        here_cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        print()
        hdr = (
            f"{'centre':>6} {'workers':>7} {'threads':>7} {'frames':>7} {'wall s':>7} {'frames/s':>9}  "
            + " ".join(f"{s:>8}" for s in STAGES)
            + "   (share of summed stage time)"
        )
        print(hdr)
        last_out = None
        for center in args.center:
            for w in args.workers:
                out = tmp / f"out_{center}_{w}"
                shutil.rmtree(out, ignore_errors=True)
                cfg = cv.ConvertConfig(center=center, max_frames=args.max_frames, compression=args.compression)
                c0 = cpu_seconds()
                rep = cv.convert(root, out, cfg, workers=w, threads=args.threads, progress=False, **sel)
                cpu = (cpu_seconds() - c0) / max(rep["converted_frames"], 1)
                tm = rep["timings"]
                tot = sum(tm.get(s, 0.0) for s in STAGES) or 1.0
                shares = " ".join(f"{100 * tm.get(s, 0.0) / tot:7.1f}%" for s in STAGES)
                print(f"{center:>6} {w:>7} {rep['threads']:>7} {rep['converted_frames']:>7} {rep['seconds']:>7.2f} "
                      f"{rep['frames_per_s']:>9.1f}  {shares}")  # fmt: skip
                per = " ".join(f"{1e3 * tm.get(s, 0.0) / max(rep['converted_frames'], 1):7.2f}ms" for s in STAGES)
                print(f"{'':>6} {'':>7} {'':>7} {'':>7} {'':>7} {'per frame':>9}  {per}")
                size = sum(f.stat().st_size for f in out.glob("*.h5"))
                print(f"{'':>6} shards {len(list(out.glob('*.h5')))}, {size / 2**20:.1f} MiB "
                      f"({size / max(rep['converted_frames'], 1) / 1024:.1f} KiB/frame; uncropped bits {raw:.0f} KiB/frame), "
                      f"hull fallbacks {rep['center_fallbacks']}, partial frames {rep['partial_frames']}")  # fmt: skip
                wall = args.project_frames / max(rep["frames_per_s"], 1e-9) / 3600
                ideal = [args.project_frames * cpu / n / 3600 for n in (here_cores, args.project_cores)]
                print(f"{'':>6} CPU {1e3 * cpu:.1f} ms/frame; {args.project_frames} frames: {wall:.1f} h at this run's "
                      f"{rep['frames_per_s']:.1f} frames/s; CPU time / cores: {ideal[0]:.1f} h on {here_cores} cores, "
                      f"{ideal[1]:.1f} h on {args.project_cores}")  # fmt: skip
                last_out = out
        if args.read_items and last_out is not None:
            print()
            ds = ShardDataset(last_out)
            rng = np.random.default_rng(0)
            idx = rng.integers(0, len(ds), args.read_items)
            ds.packed(int(idx[0]))
            t = time.perf_counter()
            for i in idx:
                ds.packed(int(i))
            dt = time.perf_counter() - t
            print(f"ShardDataset random reads of the packed mattes: {args.read_items / dt:.0f} items/s "
                  f"({1e3 * dt / args.read_items:.2f} ms/item, one process; benchmarks/shard_loading.py voxelises)")  # fmt: skip
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
