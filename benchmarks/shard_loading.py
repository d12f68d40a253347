"""Matte shards: bytes per frame on disk, the per-sample cost of voxelising them in a DataLoader
worker, and whether training would wait for data.

Usage::

    python benchmarks/shard_loading.py                    # 1920x1080 and 480x270, 64^3 x 35 mm, 8 cameras
    python benchmarks/shard_loading.py --seconds 3 --frames 24

Both sides are measured in one run: (1) a synthetic capture (``deepfuse.synth``) at each matte
size is converted (``deepfuse convert``, gzip level 1) and the shard bytes per frame are reported
(file bytes, and the compressed matte payload alone, which does not depend on the shard length);
(2) one worker's cost per training sample (read + inflate, unpack, voxelise with the Rust kernel
on one thread, targets) of ``MatteShardTorchDataset`` at random yaw and centre offset; (3) the
``small`` model's training step (forward + backward + RMSProp) on this machine's CPU threads, and
the ``paper`` model's forward FLOPs, from which its GPU step time is estimated at an assumed
effective throughput (``--gpu-tflops``; printed). It prints the machine and the configuration.
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

from _machine import describe


def _timed(fn, seconds: float) -> float:
    """Mean seconds per call of ``fn()`` over at least ``seconds`` (after one warm-up call)."""
    fn()
    n, t0 = 0, time.perf_counter()
    while True:
        fn()
        n += 1
        dt = time.perf_counter() - t0
        if dt >= seconds and n >= 3:
            return dt / n


def _shards(tmp: Path, scale: float, frames: int) -> tuple[Path, dict]:
    from deepfuse.data import convert as cv
    from deepfuse.data.shards import ShardDataset
    from deepfuse.synth import generate

    root, out = tmp / f"synth_{scale}", tmp / f"shards_{scale}"
    generate(root, subjects=(1,), sequences=["walking2"], frames=frames, render_scale=scale, progress=False, seed=0)
    rep = cv.convert(root, out, cv.ConvertConfig(), progress=False)
    ds = ShardDataset(out)
    n = len(ds)
    file_bytes = sum(p.stat().st_size for p in out.glob("*.h5"))
    payload = int(ds.column("matte_nbytes").sum())
    raw = sum(p.nbytes for i in range(n) for p in ds.packed(i))
    size = ds.cameras[0].image_size
    return out, {"frames": n, "file": file_bytes / n, "payload": payload / n, "raw": raw / n, "size": size,
                 "convert_fps": rep["frames_per_s"]}  # fmt: skip


def _worker_cost(out: Path, seconds: float) -> dict:
    """Seconds per sample of one worker (1 Rust thread), total and by part."""
    import deepfuse
    from deepfuse.data.shards import voxelize_packed
    from deepfuse.data.torch_data import MatteShardTorchDataset
    from deepfuse.packed import unpack_matte
    from deepfuse.volumes import multi_channel_volume

    deepfuse.set_num_threads(1)
    ds = MatteShardTorchDataset(out, resolution=64, voxel_size=35.0, center_jitter=100.0, random_shut_p=0.2, seed=0)
    sd, cams = ds.shards, ds.shards.cameras
    n = len(ds)
    state = {"i": 0}

    def nxt() -> int:
        state["i"] = (state["i"] * 7 + 3) % n
        return state["i"]

    total = _timed(lambda: ds[nxt()], seconds)
    read = _timed(lambda: sd.packed(nxt()), seconds / 2)
    packed = sd.packed(0)
    grid = ds.grid(0)
    unpack = _timed(lambda: [unpack_matte(p) for p in packed], seconds / 2)
    full = [unpack_matte(p) for p in packed]
    vox = _timed(lambda: multi_channel_volume(full, cams, grid, 0.5, num_threads=1), seconds / 2)
    whole = _timed(lambda: voxelize_packed(packed, cams, grid, 0.5, num_threads=1), seconds / 2)
    occ = float(voxelize_packed(packed, cams, grid, 0.5).mean())
    return {"total": total, "read": read, "unpack": unpack, "voxelise": vox, "voxelize_packed": whole, "occupancy": occ}


def _small_step(batch: int, seconds: float) -> float:
    import torch

    from deepfuse.model import DeepFuse, DeepFuseConfig

    torch.manual_seed(0)
    cfg = DeepFuseConfig.small()
    model = DeepFuse(cfg)
    opt = torch.optim.RMSprop(model.parameters(), lr=1e-4)
    r = cfg.input_resolution
    x = (torch.rand(batch, cfg.num_cameras, r, r, r) < 0.1).float()
    dirs = torch.nn.functional.normalize(torch.randn(batch, 13, 3), dim=-1)
    target = torch.randn(batch, cfg.num_joints, 3) * 300

    def step() -> None:
        opt.zero_grad(set_to_none=True)
        model.loss(model(x, dirs), target).backward()
        opt.step()

    return _timed(step, seconds)


def _paper_flops() -> float:
    """Forward FLOPs of the ``paper`` model for one sample (torch's FLOP counter)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from deepfuse.model import DeepFuse, DeepFuseConfig

    cfg = DeepFuseConfig.paper()
    model = DeepFuse(cfg).eval()
    r = cfg.input_resolution
    x = (torch.rand(1, cfg.num_cameras, r, r, r) < 0.1).float()
    dirs = torch.nn.functional.normalize(torch.randn(1, 13, 3), dim=-1)
    with torch.no_grad(), FlopCounterMode(display=False) as fc:
        model(x, dirs)
    return float(fc.get_total_flops())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=12, help="synthetic frames of the 480x270 capture (default 12)")
    p.add_argument("--frames-hd", type=int, default=8, help="synthetic frames of the 1920x1080 capture (default 8)")
    p.add_argument("--seconds", type=float, default=1.5, help="timing window per measurement (default 1.5)")
    p.add_argument("--batch", type=int, default=8, help="small-model batch on this CPU (default 8)")
    p.add_argument("--paper-batch", type=int, default=16, help="paper-model batch on the GPU (default 16)")
    p.add_argument("--gpu-workers", type=int, default=15, help="DataLoader workers on the 16-core GPU machine")
    p.add_argument("--gpu-tflops", type=float, default=100.0,
                   help="assumed effective bf16 TFLOP/s of the paper model's 3D convolutions on the GPU")  # fmt: skip
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    import torch

    import deepfuse

    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"machine: {describe(f'deepfuse {deepfuse.__version__}, torch threads {torch.get_num_threads()}')}")
    print(f"load average at start: {load} (a shared machine slows every figure alike)")
    print(f"config: 8 cameras, synthetic S1 walking2 x {args.frames_hd} (1920x1080) / {args.frames} (480x270) frames, gzip level 1, margin 8 px, "
          f"threshold 0.5; samples 64^3 x 35 mm, random yaw, +-100 mm centre jitter, Random Shut 0.2")  # fmt: skip
    tmp = Path(tempfile.mkdtemp(prefix="deepfuse_bench_shards_"))
    try:
        outs = {}
        print("\nbytes per frame on disk (8 cameras):")
        for scale in (1.0, 0.25):
            out, b = _shards(tmp, scale, args.frames_hd if scale == 1.0 else args.frames)
            outs[scale] = out
            w, h = b["size"]
            print(f"  {w}x{h}: {b['file'] / 1024:.1f} KiB/frame in {b['frames']}-frame shards; compressed mattes "
                  f"{b['payload'] / 1024:.1f} KiB/frame (packed crops {b['raw'] / 1024:.1f} KiB, full uint8 mattes "
                  f"{8 * w * h / 1024:.0f} KiB); convert {b['convert_fps']:.1f} frames/s")  # fmt: skip
        print("\nper-sample cost in one worker (1 thread), 64^3 x 35 mm, 8 cameras:")
        cost = {}
        for scale in (1.0, 0.25):
            c = _worker_cost(outs[scale], args.seconds)
            cost[scale] = c
            print(f"  mattes {'1920x1080' if scale == 1.0 else '480x270'}: {1e3 * c['total']:.2f} ms/sample "
                  f"(read+inflate {1e3 * c['read']:.2f}, unpack {1e3 * c['unpack']:.2f}, voxelise "
                  f"{1e3 * c['voxelise']:.2f}, voxelize_packed {1e3 * c['voxelize_packed']:.2f} ms); "
                  f"occupancy {100 * c['occupancy']:.1f} %")  # fmt: skip
        per = cost[1.0]["total"]
        step = _small_step(args.batch, args.seconds)
        cores = len(os.sched_getaffinity(0))
        print(f"\nsmall model on this CPU ({cores} cores), batch {args.batch}: {1e3 * step:.0f} ms/step "
              f"({args.batch / step:.1f} samples/s); data for one batch: {1e3 * per * args.batch:.0f} ms of one "
              f"worker (1920x1080) -> one worker feeds {1 / per:.0f} samples/s, "
              f"{'ahead of' if per * args.batch < step else 'behind'} the model (ratio "
              f"{step / (per * args.batch):.1f}x); on shared cores the worker's CPU share is "
              f"{100 * per * args.batch / (per * args.batch + step):.0f} % of each step")  # fmt: skip
        flops = _paper_flops()
        gstep = 3.0 * flops * args.paper_batch / (args.gpu_tflops * 1e12)
        need = per * args.paper_batch / gstep
        print(f"\npaper model: {flops / 1e9:.1f} GFLOP forward/sample; assumed GPU step (3x forward, "
              f"{args.gpu_tflops:g} TFLOP/s effective) at batch {args.paper_batch}: {1e3 * gstep:.1f} ms; data with "
              f"{args.gpu_workers} workers: {1e3 * per * args.paper_batch / args.gpu_workers:.1f} ms/batch "
              f"(1920x1080, this CPU's per-sample cost) -> {need:.1f} workers needed, "
              f"{'never waits' if need <= args.gpu_workers else 'WAITS for data'}; break-even at "
              f"{args.gpu_workers * gstep / (per * args.paper_batch) * args.gpu_tflops:.0f} TFLOP/s")  # fmt: skip
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
