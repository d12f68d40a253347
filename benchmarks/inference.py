"""Benchmark: end-to-end inference, mattes + IMU in, joints out (voxelise + model), and its stages.

Input: a short synthetic capture (8 cameras, 1920x1080 uint8 mattes unless ``--render-scale``,
13 IMUs). Weights are random (speed does not depend on training) unless ``--weights`` gives a
file for the small configuration.

1. Throughput, frames in memory (decoding video is not part of these rows), in frames/s:
   ``voxelise`` (hull centring + MCV, CPU), ``model`` (network forward only, batch B),
   ``end-to-end, batch B`` (:meth:`deepfuse.Estimator.predict_batch`) and ``end-to-end, frame by
   frame`` (:class:`deepfuse.Estimator` per frame, tracking centring), and the Estimator per
   frame with hull centring on the same mattes as uint8 and as float32 on [0, 1] (what float
   mattes cost). ``small`` on the CPU always; ``paper`` and ``small`` on CUDA when available
   (bfloat16 autocast).
2. Per-stage latency, the table ``deepfuse live`` prints (the same code: :func:`deepfuse.live.replay`
   and :mod:`deepfuse.timing`): the capture's sequence replayed frame by frame from its mp4
   files without throttling, tracked centring; percentiles of decode, centre, voxelise, stage 1,
   IMU-bone layer, stage 2 and output. Rows: ``small`` and ``paper`` with PyTorch on the CPU
   (``paper`` over ``--paper-frames`` frames: seconds each on a laptop-class CPU), ``small`` with
   onnxruntime on the CPU (the whole network one ONNX graph, exported here; ``--no-onnx`` skips
   it; ``--onnx-paper`` adds ``paper``), and both configurations on CUDA when available.

    python benchmarks/inference.py [--frames 32] [--batch 16] [--threads N] [--paper-frames 3]
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

import deepfuse as df  # noqa: E402
from _machine import describe  # noqa: E402


def make_capture(folder: Path, frames: int, render_scale: float, seed: int = 0):
    """(mattes list of (K, H, W) uint8, bone_quats (N, 13, 4), joints (N, 21, 3), cameras, the open
    sequence (close it when done))."""
    from deepfuse.synth import generate

    generate(
        folder,
        subjects=(4,),
        sequences=["walking2"],
        frames=frames,
        seed=seed,
        render_scale=render_scale,
        progress=False,
    )
    logging.getLogger("deepfuse").setLevel(logging.ERROR)
    from deepfuse.data import TotalCapture

    tc = TotalCapture(folder)
    seq = tc.open(4, "walking2")
    n = min(frames, seq.num_frames)
    mattes = list(seq.iter_mattes(0, n))
    return mattes, np.asarray(seq.bone_quats[:n]), np.asarray(seq.joints[:n]), tc.cameras, seq


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _rate(fn, n_items: int, repeats: int, device: torch.device) -> float:
    """Best-of-``repeats`` items per second of ``fn()`` (one warm-up call first)."""
    fn()
    _sync(device)
    best = math.inf
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        _sync(device)
        best = min(best, time.perf_counter() - t)
    return n_items / best


def load(name: str, device: torch.device, weights: str | None = None):
    """A LoadedModel: ``weights``, or random weights of the named configuration on a 64^3 x 35 mm grid."""
    from deepfuse.inference import as_loaded
    from deepfuse.model import DeepFuse, DeepFuseConfig

    torch.manual_seed(0)
    if weights:
        loaded = df.load_model(weights, device)
    else:
        spec = df.InputSpec(resolution=64, voxel_size=35.0, bone_directions=df.skeleton.IMU_BONE_DIRECTION.tolist())
        loaded = as_loaded(DeepFuse(getattr(DeepFuseConfig, name)()), spec=spec, label=name)
    return loaded.to(device)


def stage_table(name: str, seq, device: torch.device, frames: int, backend: str = "torch", weights=None,
                workdir=None) -> dict:  # fmt: skip
    """Per-stage latency of ``deepfuse live --no-throttle`` on ``seq`` (one warm-up frame)."""
    from deepfuse.live import replay
    from deepfuse.predict import make_backend

    loaded = load(name, device, weights)
    t = time.perf_counter()
    be = make_backend(loaded, backend, workdir=workdir)
    setup_s = time.perf_counter() - t
    res = replay(loaded, be, seq, num_frames=frames + 1, throttle=False, warmup=1)
    diff = same_input_difference(loaded, be, seq, res["centers"][:4]) if backend == "onnx" else None
    dev = str(device) + (f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else "")
    return {"config": name, "backend": "ONNX Runtime" if backend == "onnx" else "PyTorch", "device": dev,
            "res": res, "setup_s": setup_s, "diff_mm": diff}  # fmt: skip


def same_input_difference(loaded, backend, seq, centers) -> float:
    """Max |j1, j2 difference| (mm) of ``backend`` against PyTorch on the same volumes (the first
    frames of ``seq`` around ``centers``): the replays themselves drift apart through tracking."""
    from deepfuse.predict import TorchBackend, run_frames
    from deepfuse.timing import StageTimer

    n = len(centers)
    mattes, bq = list(seq.iter_mattes(0, n)), seq.bone_quats[:n]
    a = run_frames(loaded, TorchBackend(loaded), seq.matte_cameras, mattes, bq, centers, StageTimer())
    b = run_frames(loaded, backend, seq.matte_cameras, mattes, bq, centers, StageTimer())
    return float(max(np.abs(a[k] - b[k]).max() for k in ("stage1", "stage2")))


def bench_config(
    name: str, mattes, bq, joints, cams, device: torch.device, batch: int, repeats: int, weights: str | None = None
) -> dict:
    from deepfuse.centering import HullCenterer
    from deepfuse.inference import Estimator

    loaded = load(name, device, weights)
    model = loaded.model
    n = len(mattes)
    b = min(batch, n)
    pred = Estimator(loaded, cams, center="previous", device=device)
    hc = HullCenterer(cams)
    r, vs = loaded.spec.resolution, loaded.spec.voxel_size

    def voxelise():
        cs = [x.center for x in hc.batch(mattes[:b])]
        grids = [df.VoxelGrid(tuple(c), 0.0, r, vs) for c in cs]
        return df.multi_channel_volume_batch(mattes[:b], cams, grids)

    # the same volumes made by PyTorch on the device from mattes already there (the live CUDA path)
    from deepfuse.torch_volumes import multi_channel_volume_batch_torch

    cs0 = [x.center for x in hc.batch(mattes[:b])]
    grids0 = [df.VoxelGrid(tuple(c), 0.0, r, vs) for c in cs0]
    on_dev = torch.stack([torch.as_tensor(np.stack(m)) for m in mattes[:b]]).to(device)

    def voxelise_torch():
        return multi_channel_volume_batch_torch(on_dev, cams, grids0)

    def voxelise_rust_only():
        return df.multi_channel_volume_batch(mattes[:b], cams, grids0)

    vol = torch.as_tensor(voxelise()).to(device)
    assert torch.equal(voxelise_torch().cpu(), torch.as_tensor(voxelise_rust_only())), "torch voxeliser differs"
    f = r // model.config.input_resolution
    from deepfuse.data.torch_data import pool_mcv

    dirs = torch.nn.functional.normalize(torch.randn(b, 13, 3, device=device), dim=-1)
    amp = device.type == "cuda"

    def model_only():
        with torch.inference_mode(), torch.autocast("cuda", dtype=torch.bfloat16, enabled=amp):
            x = pool_mcv(vol, f)
            return model(x, dirs)["j2"]

    def e2e_batch():
        return pred.predict_batch(mattes[:b], bq[:b])

    def e2e_frames():
        pred.reset()
        for t in range(n):
            pred(mattes[t], bq[t])

    # one frame with hull centring (every frame's hull, as the first frame of a live run), with
    # the mattes as uint8 and as float32 on [0, 1] (checked and thresholded once per call)
    hull_pred = Estimator(loaded, cams, center="hull", device=device)
    floats = [np.stack(m).astype(np.float32) / np.float32(255.0) for m in mattes[:b]]

    def hull_frames(frames):
        def run():
            for t, m in enumerate(frames):
                hull_pred(m, bq[t])

        return run

    out = {
        "config": name,
        "params_M": model.num_parameters() / 1e6,
        "device": str(device)
        + (
            f" ({torch.cuda.get_device_name(device)})"
            if device.type == "cuda"
            else f" ({torch.get_num_threads()} threads)"
        ),
        "batch": b,
        "voxelise_hz": _rate(voxelise, b, repeats, device),
        "mcv_rust_hz": _rate(voxelise_rust_only, b, repeats, device),
        "mcv_torch_hz": _rate(voxelise_torch, b, repeats, device),
        "estimator_voxeliser": "",
        "model_hz": _rate(model_only, b, repeats, device),
        "e2e_batch_hz": _rate(e2e_batch, b, repeats, device),
        "e2e_frame_hz": _rate(e2e_frames, n, max(1, repeats // 2), device),
        "hull_uint8_hz": _rate(hull_frames(mattes[:b]), b, repeats, device),
        "hull_float_hz": _rate(hull_frames(floats), b, repeats, device),
    }
    p = pred.predict_batch(mattes[:b], bq[:b])
    out["estimator_voxeliser"] = pred.voxeliser
    out["mpjpe_mm"] = float(np.linalg.norm(p["stage2"] - joints[:b], axis=-1).mean())
    return out


def print_stage_tables(tables: list[dict]) -> None:
    from deepfuse.live import format_replay

    for t in tables:
        print()
        print(format_replay(t["res"], label=f"{t['config']}, {t['backend']}, {t['device']}: "))
    print()
    print("summary (latency per frame, frame by frame, tracked centring, no throttle):")
    print(f"{'config':7} {'backend':13} {'device':28} {'Hz':>7} {'network ms':>11} {'total p50':>10} {'total p99':>10} "
          f"{'max |dj| vs PyTorch':>21}")  # fmt: skip
    for t in tables:
        st = t["res"]["stages"]
        net = sum(st[k]["mean_ms"] for k in ("stage1", "imu_bones", "stage2", "network") if k in st)
        diff = "-" if t["diff_mm"] is None else f"{t['diff_mm']:.2e} mm"
        print(f"{t['config']:7} {t['backend']:13} {t['device'][:28]:28} {t['res']['hz']:7.1f} {net:11.2f} "
              f"{st['total']['p50_ms']:10.2f} {st['total']['p99_ms']:10.2f} {diff:>21}")  # fmt: skip
    print(
        "network ms = mean of stage 1 + IMU-bone layer + stage 2 (PyTorch) or of the one ONNX graph; "
        "max |dj| = largest joint difference (stage 1 and 2) from PyTorch on the same volumes"
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=32, help="frames in the test capture (default 32)")
    ap.add_argument("--batch", type=int, default=16, help="batch for the throughput numbers (default 16)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument(
        "--render-scale", type=float, default=1.0, help="matte resolution relative to 1920x1080 (default 1)"
    )
    ap.add_argument("--threads", type=int, default=None, help="torch and voxeliser threads (default: all cores)")
    ap.add_argument("--paper-frames", type=int, default=3, help="timed frames of paper on the CPU (0: skip; default 3)")
    ap.add_argument("--no-onnx", action="store_true", help="skip the onnxruntime rows")
    ap.add_argument("--onnx-paper", action="store_true", help="also export and time paper with onnxruntime (slow)")
    ap.add_argument("--weights", default=None, help="trained weights for the small config (optional)")
    ap.add_argument("--device", default=None, help="device for the CUDA rows (default cuda if available)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
        df.set_num_threads(args.threads)
    print(f"machine: {describe()}")
    cuda = torch.cuda.is_available()
    print(
        f"torch threads {torch.get_num_threads()}, CUDA: {torch.cuda.get_device_name(0) if cuda else 'not available'}"
    )
    cpu = torch.device("cpu")
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        mattes, bq, joints, cams, seq = make_capture(Path(tmp) / "cap", args.frames, args.render_scale)
        w, h = cams[0].image_size
        print(f"input: {len(mattes)} frames, {len(cams)} cameras, {w}x{h} uint8 mattes, 13 IMUs "
              f"(synthetic, made in {time.perf_counter() - t:.1f} s); grid 64^3 x 35 mm, hull centring")  # fmt: skip
        rows = [bench_config("small", mattes, bq, joints, cams, cpu, args.batch, args.repeats, args.weights)]
        dev = torch.device(args.device) if args.device else (torch.device("cuda") if cuda else None)
        if dev is not None:
            rows.append(bench_config("paper", mattes, bq, joints, cams, dev, args.batch, args.repeats))
            rows.append(bench_config("small", mattes, bq, joints, cams, dev, args.batch, args.repeats, args.weights))
        n = len(mattes) - 1
        tables = [stage_table("small", seq, cpu, n, weights=args.weights)]
        if not args.no_onnx:
            tables.append(stage_table("small", seq, cpu, n, "onnx", args.weights, Path(tmp) / "onnx_small"))
        if args.paper_frames > 0:
            tables.append(stage_table("paper", seq, cpu, min(args.paper_frames, n)))
            if args.onnx_paper:
                tables.append(stage_table("paper", seq, cpu, min(args.paper_frames, n), "onnx", None, Path(tmp) / "op"))
        if dev is not None:
            tables += [stage_table("paper", seq, dev, n), stage_table("small", seq, dev, n, weights=args.weights)]
        seq.close()
    print()
    print(
        f"{'config':7} {'params':>7} {'device':34} {'batch':>5} {'voxelise':>9} {'model':>9} {'e2e batch':>10} {'e2e 1-by-1':>11}   (frames/s)"
    )
    for r in rows:
        print(f"{r['config']:7} {r['params_M']:6.2f}M {r['device'][:34]:34} {r['batch']:5d} {r['voxelise_hz']:9.1f} {r['model_hz']:9.1f} "
              f"{r['e2e_batch_hz']:10.1f} {r['e2e_frame_hz']:11.1f}")  # fmt: skip
    print(
        "MCV alone (64^3 of the batch, hull centres given), frames/s: Rust kernel vs PyTorch on the device; "
        "the Estimator's auto choice"
    )
    for r in rows:
        print(f"  {r['config']:7} {r['device'][:34]:34} rust {r['mcv_rust_hz']:9.1f}  torch {r['mcv_torch_hz']:9.1f}  "
              f"estimator: {r['estimator_voxeliser']}")  # fmt: skip
    print("Estimator per frame with hull centring, mattes as uint8 vs float32 on [0, 1], frames/s:")
    for r in rows:
        print(f"  {r['config']:7} {r['device'][:34]:34} uint8 {r['hull_uint8_hz']:8.1f}  float32 {r['hull_float_hz']:8.1f}  "
              f"(float32 costs {1e3 / r['hull_float_hz'] - 1e3 / r['hull_uint8_hz']:+.1f} ms per frame)")  # fmt: skip
    target = 250.0
    for r in rows:
        if r["config"] == "paper" and "cuda" in r["device"]:
            ok = r["e2e_batch_hz"] >= target
            print(f"paper config end to end on {r['device']}: {r['e2e_batch_hz']:.0f} Hz batched, {r['e2e_frame_hz']:.0f} Hz frame by frame "
                  f"(target >= {target:.0f} Hz: {'met' if ok else 'NOT met'}; the paper ran 25 Hz on a GTX 1080Ti)")  # fmt: skip
    if dev is None:
        print("no CUDA device: no GPU rows (paper/small on CUDA are measured only where a GPU is present)")
    for r in rows:
        print(f"{r['config']} on {r['device']}: stage-2 MPJPE on these frames {r['mpjpe_mm']:.1f} mm"
              + ("" if args.weights and r["config"] == "small" else " (random weights: not meaningful)"))  # fmt: skip
    print(
        "voxelise = hull centring + 64^3 MCV; e2e 1-by-1 = Estimator per frame with tracking centring (no hull after the first frame)"
    )
    print_stage_tables(tables)
    return 0


if __name__ == "__main__":
    sys.exit(main())
