"""GPU check: train the ``paper`` configuration on synthetic data for a few minutes, then time
end-to-end inference. One script, one run; it also runs (tiny and quick) on a CPU so it can be
tested anywhere.

Steps (all timed and printed):

1. synthetic capture (``deepfuse.synth.generate``) in the TotalCapture layout;
2. conversion to shards (``deepfuse.data.convert``): training split with ground-truth centring,
   test split with visual-hull centring;
3. training with the ``paper_synthetic`` preset (paper network, RMSProp, bfloat16 AMP on CUDA,
   Random Shut, quarter-turn yaw, DataLoader workers) for ``--minutes`` of wall time
   (``train.max_steps`` from a measured step rate): prints throughput (samples/s), the loss curve
   and validation MPJPE before/after against the grid-centre baseline;
4. inference Hz, end to end (mattes + IMU in, joints out: hull centring + 64^3 MCV + network)
   at full 1920x1080 resolution, batched and frame by frame (``benchmarks/inference.py``);
   target >= 250 Hz batched on one H100 (the paper: 25 Hz on a GTX 1080Ti).

    python benchmarks/gpu_check.py                 # CUDA: ~3 min of training, full data
    python benchmarks/gpu_check.py --quick         # tiny, for a CPU (about a minute or two)
    python benchmarks/gpu_check.py --out DIR       # keep the outputs (default: a temp folder)

Exit status: 0 when every step ran (and, on CUDA with the paper model, the 250 Hz target was
met); 1 when the target was not met; 2 without a CUDA GPU unless ``--quick`` (the full run is
sized for a GPU and would take hours on a CPU).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _machine import describe  # noqa: E402


def _say(msg: str) -> None:
    print(msg, flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=3.0, help="training wall time (default 3)")
    ap.add_argument("--quick", action="store_true", help="tiny data, a few steps, small frames (CPU smoke run)")
    ap.add_argument("--out", default=None, help="output folder (default: a temporary folder)")
    ap.add_argument("--batch", type=int, default=None, help="training batch (default: preset 16; quick 2)")
    ap.add_argument("--workers", type=int, default=None, help="DataLoader workers (default: min(8, cores - 1))")
    ap.add_argument(
        "--gen-workers", type=int, default=None, help="processes for data generation (default: cores, max 8)"
    )
    ap.add_argument(
        "--model", default="paper", choices=["paper", "small"], help="network preset to train (default paper)"
    )
    args = ap.parse_args(argv)
    logging.getLogger("deepfuse").setLevel(logging.ERROR)
    cuda = torch.cuda.is_available()
    dev = torch.device("cuda" if cuda else "cpu")
    cores = os.cpu_count() or 1
    _say(f"machine: {describe()}")
    _say(
        f"device: {torch.cuda.get_device_name(0) if cuda else 'CPU (no CUDA)'}; mode: {'quick' if args.quick else 'full'}"
    )
    if not cuda and not args.quick:
        _say("no CUDA GPU present: the full check is sized for a GPU; use --quick for a CPU smoke run")
        return 2
    if cuda:
        torch.backends.cudnn.benchmark = True
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
    tmp = None
    if args.out is None:
        tmp = tempfile.TemporaryDirectory(prefix="deepfuse_gpu_check_")
        out = Path(tmp.name)
    else:
        out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    try:
        # 1. data ---------------------------------------------------------------------------------
        from deepfuse.synth import generate

        t0 = time.perf_counter()
        gw = args.gen_workers or max(1, min(8, cores))
        if args.quick:
            g = generate(out / "data", subjects=(1, 4), sequences={1: ["walking1", "acting1", "walking2"], 4: ["walking2"]},
                         frames=24, seed=0, render_scale=0.125, progress=False, workers=1)  # fmt: skip
        else:
            g = generate(out / "data", subjects=(1, 2, 3, 4, 5), sequences="demo", frames=400, seed=0, render_scale=0.25,
                         progress=False, workers=gw)  # fmt: skip
        _say(f"[1] synthetic capture: {g['frames']} frames x 8 cameras in {time.perf_counter() - t0:.0f} s")

        # 2. shards -------------------------------------------------------------------------------
        from deepfuse.data.convert import ConvertConfig, convert

        t0 = time.perf_counter()
        cw = 1 if args.quick else max(1, min(8, cores // 2))
        r1 = convert(
            out / "data",
            out / "shards" / "train_gt",
            ConvertConfig(center="gt"),
            split="train",
            progress=False,
            workers=cw,
        )
        r2 = convert(
            out / "data",
            out / "shards" / "test_hull",
            ConvertConfig(center="hull"),
            split="test",
            progress=False,
            workers=cw,
        )
        _say(
            f"[2] shards: train {r1['frames']} frames (gt centring), test {r2['frames']} frames (hull centring) in {time.perf_counter() - t0:.0f} s"
        )

        # 3. training -----------------------------------------------------------------------------
        from deepfuse.train import load_config, train

        batch = args.batch or (2 if args.quick else 16)
        workers = args.workers if args.workers is not None else (0 if args.quick else max(1, min(8, cores - 1)))
        ov = {
            "data.train": str(out / "shards" / "train_gt"), "data.val": str(out / "shards" / "test_hull"),
            # validation on the hull-centred test shards (this check reports, it selects nothing)
            "data.val_sequences": "test", "data.allow_test_validation": True,
            "data.num_workers": workers, "data.val_max_samples": 16 if args.quick else 512, "train.batch_size": batch,
            "train.checkpoint_every": 0, "train.log_every": 1 if args.quick else 10, "train.progress": False,
            "model.preset": args.model,
        }  # fmt: skip
        if args.quick:
            ov.update({"train.max_steps": 6, "train.epochs": 1})
        else:
            # measure the step rate on a short run, then size the real run to --minutes
            probe = train("paper_synthetic", overrides={**ov, "train.max_steps": 30, "train.validate_at_start": False,
                                                        "data.val_max_samples": 16}, out_dir=out / "probe", resume=False, log=lambda m: None)  # fmt: skip
            rate = probe["samples_per_s"] or 1.0
            steps = max(50, int(args.minutes * 60 * rate / batch))
            ov["train.max_steps"] = steps
            cfg = load_config("paper_synthetic", ov)
            spe = math.ceil(r1["frames"] / batch)
            ov["train.epochs"] = max(1, math.ceil(steps / spe))
            ov["optim.lr_step_epochs"] = max(1, math.ceil(ov["train.epochs"] / 3))
            _say(
                f"[3] probe: {rate:.0f} samples/s at batch {batch} -> {steps} steps ({ov['train.epochs']} epochs of {spe}) for ~{args.minutes:g} min"
            )
            del cfg
        t0 = time.perf_counter()
        s = train("paper_synthetic", overrides=ov, out_dir=out / "train", resume=False, log=lambda m: _say("    " + m))
        _say(f"[3] training: {s['global_step']} steps, {s['samples_per_s'] or 0:.1f} samples/s (training steps only), "
             f"{time.perf_counter() - t0:.0f} s wall, {s['num_parameters'] / 1e6:.2f} M parameters, device {s['device']}")  # fmt: skip
        recs = [json.loads(x) for x in (out / "train" / "metrics.jsonl").read_text().splitlines() if x.strip()]
        curve = [(r["step"], r["loss"]) for r in recs if "loss" in r]
        stride = max(1, len(curve) // 15)
        _say(
            "    loss curve (step: loss): "
            + ", ".join(
                f"{st}: {lv:.3g}"
                for st, lv in curve[::stride] + ([curve[-1]] if curve and (len(curve) - 1) % stride else [])
            )
        )
        v0, v1 = s.get("val_initial") or {}, s.get("val") or {}
        if v1:
            _say(f"    val MPJPE (hull-centred test frames): stage 2 {v0.get('mpjpe_stage2', float('nan')):.1f} mm before -> "
                 f"{v1['mpjpe_stage2']:.1f} mm after (stage 1 {v1['mpjpe_stage1']:.1f} mm); grid-centre baseline {v1['baseline_grid_centre']:.1f} mm")  # fmt: skip

        # 4. inference ----------------------------------------------------------------------------
        import inference

        t0 = time.perf_counter()
        frames = 8 if args.quick else 64
        mattes, bq, joints, cams, seq = inference.make_capture(out / "cap_full", frames, 0.125 if args.quick else 1.0)
        seq.close()
        w, h = cams[0].image_size
        _say(
            f"[4] inference input: {len(mattes)} frames, 8 cameras, {w}x{h} mattes (made in {time.perf_counter() - t0:.0f} s)"
        )
        rows = []
        b = 4 if args.quick else 32
        rows.append(
            inference.bench_config(args.model, mattes, bq, joints, cams, dev, b, 1 if args.quick else 3, s["weights"])
        )
        if cuda:
            rows.append(inference.bench_config("small", mattes, bq, joints, cams, dev, b, 3))
        for r in rows:
            _say(f"    {r['config']} on {r['device']}: voxelise {r['voxelise_hz']:.0f} Hz, model {r['model_hz']:.0f} Hz (batch {r['batch']}), "
                 f"end to end {r['e2e_batch_hz']:.0f} Hz batched, {r['e2e_frame_hz']:.0f} Hz frame by frame; "
                 f"MPJPE on these frames {r['mpjpe_mm']:.0f} mm")  # fmt: skip
        paper = rows[0]
        status = 0
        if cuda and args.model == "paper":
            ok = paper["e2e_batch_hz"] >= 250
            status = 0 if ok else 1
            _say(
                f"    target >= 250 Hz end to end (batched) on the GPU: {'MET' if ok else 'NOT MET'} ({paper['e2e_batch_hz']:.0f} Hz)"
            )
        _say(f"done in {time.perf_counter() - t_all:.0f} s")
    finally:
        if tmp is not None:
            tmp.cleanup()
    return status


if __name__ == "__main__":
    sys.exit(main())
