"""Throughput of the synthetic TotalCapture generator (deepfuse.synth).

Prints the machine, the configuration, end-to-end frames/s (one frame = 8 mattes + IMU + GT),
and where the time goes (motion, IMU, render, video encode, text files), plus the renderer alone
in images/s.

    python benchmarks/synth.py                      # demo preset subset, 1 and 2 workers
    python benchmarks/synth.py --preset demo --workers 2
    python benchmarks/synth.py --frames 600 --sequences walking1 freestyle1 --subjects 1 2
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time

import numpy as np

from _machine import describe


def machine() -> str:
    import av

    return describe(f"PyAV {av.__version__}")


def bench_renderer(frames: int = 240, scale: float = 0.25) -> dict:
    from deepfuse.synth import body, make_cameras, make_subjects, motion, render

    s = make_subjects(0)[1]
    m = motion.generate_motion(s, "freestyle1", frames, np.random.default_rng(0))
    a, b, r = body.capsules(s, m.positions, m.rotations)
    cams = [c.scaled(scale) for c in make_cameras(0)]
    rend = render.MatteRenderer(cams, np.random.default_rng(1), render.MatteNoise(), scale)
    t = time.perf_counter()
    for i in range(0, frames, 64):
        rend.render(a[i : i + 64], b[i : i + 64], r, frame0=i)
    dt = time.perf_counter() - t
    return {"images": frames * len(cams), "seconds": dt, "images_per_s": frames * len(cams) / dt}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default=None, help="sequence preset (demo, full, ...); default: an explicit subset")
    p.add_argument("--subjects", type=int, nargs="+", default=[1, 2, 4])
    p.add_argument("--sequences", nargs="+", default=["walking1", "freestyle3", "acting3"])
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--render-scale", type=float, default=0.25)
    p.add_argument("--format", default="mp4", choices=("mp4", "png"))
    p.add_argument("--keep", default=None, help="write here and keep the output (default: a temp folder, deleted)")
    args, unknown = p.parse_known_args()  # `just bench ARGS` hands every benchmark the same ARGS
    if unknown:
        print(f"(ignoring arguments meant for other benchmarks: {' '.join(unknown)})")

    from deepfuse.synth import generate

    print("machine:", machine())
    seqs = args.preset if args.preset else args.sequences
    frames = None if args.preset and args.frames == 300 else args.frames
    print(f"config: subjects {args.subjects}, sequences {seqs}, frames/seq {frames or 'preset'}, render_scale {args.render_scale} "
          f"(480x270 at 0.25), format {args.format}, 8 cameras")  # fmt: skip
    rb = bench_renderer(scale=args.render_scale)
    print(
        f"renderer alone: {rb['images_per_s']:.0f} images/s ({rb['images']} images in {rb['seconds']:.2f} s, 1 process)"
    )
    for w in args.workers:
        out = args.keep or tempfile.mkdtemp(prefix="df_synth_bench_")
        try:
            s = generate(out, subjects=args.subjects, sequences=seqs, frames=frames, seed=0, render_scale=args.render_scale,
                         matte_format=args.format, progress=False, workers=w)  # fmt: skip
        finally:
            if not args.keep:
                shutil.rmtree(out, ignore_errors=True)
        t = s["times"]
        busy = sum(t.values())
        print(
            f"workers {w}: {len(s['sequences'])} sequences, {s['frames']} frames ({s['images']} mattes, codec {s['codec']}) "
            f"in {s['seconds']:.1f} s wall = {s['frames_per_s']:.0f} frames/s = {s['images'] / s['seconds']:.0f} mattes/s"
        )
        print(
            "   worker time split: "
            + ", ".join(f"{k} {v:.1f} s ({100 * v / busy:.0f}%)" for k, v in t.items())
            + f"; render {s['images'] / max(t['render'], 1e-9):.0f} img/s, encode {s['images'] / max(t['encode'], 1e-9):.0f} img/s"
        )
        partial = np.mean([r["partial_fraction"] for r in s["sequences"]])
        print(f"   partial frames (some joint outside some view): {100 * partial:.1f}% of frames on average")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
