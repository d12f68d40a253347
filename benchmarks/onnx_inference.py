"""Benchmark: the network's forward on the CPU, PyTorch vs onnxruntime, in one run.

For each configuration (random weights: speed does not depend on training) the model is
exported with :func:`deepfuse.onnx_export.export_onnx` (dynamic batch), then both backends run
the same random inputs (occupancy MCV at the model's input resolution, unit bone directions)
with the same number of threads. Reported per backend: median and best ms per forward at
batch B and frames/s, plus the largest |difference| of j1/j2 in mm between the two.

    python benchmarks/onnx_inference.py [--configs small paper] [--batch 1] [--iters 20] [--threads N]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _machine import describe  # noqa: E402
from deepfuse.model import DeepFuse, DeepFuseConfig  # noqa: E402
from deepfuse.onnx_export import OnnxDeepFuse, export_onnx  # noqa: E402


def _times(fn, iters: int) -> list[float]:
    """Seconds per call of ``fn()`` over ``iters`` calls, after two warm-up calls."""
    fn()
    fn()
    out = []
    for _ in range(iters):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def bench(name: str, batch: int, iters: int, threads: int, folder: Path) -> dict:
    torch.manual_seed(0)
    cfg = getattr(DeepFuseConfig, name)()
    net = DeepFuse(cfg).eval()
    t = time.perf_counter()
    path = export_onnx(net, folder / f"{name}.onnx")
    export_s = time.perf_counter() - t
    runner = OnnxDeepFuse(path, threads=threads)
    g = torch.Generator().manual_seed(1)
    r = cfg.input_resolution
    mcv = (torch.rand(batch, cfg.num_cameras, r, r, r, generator=g) < 0.1).float()
    dirs = torch.nn.functional.normalize(torch.randn(batch, cfg.num_imus, 3, generator=g), dim=-1)
    mcv_np, dirs_np = mcv.numpy(), dirs.numpy()

    def torch_fwd():
        with torch.inference_mode():
            return net(mcv, dirs)

    def ort_fwd():
        return runner(mcv_np, dirs_np)

    # interleave the two so that load from other processes hits both alike
    tt, to = [], []
    for _ in range(2):
        tt += _times(torch_fwd, max(1, iters // 2))
        to += _times(ort_fwd, max(1, iters // 2))
    want, got = torch_fwd(), ort_fwd()
    diff = max(float(np.abs(got[k] - want[k].numpy()).max()) for k in ("j1", "j2"))
    return {
        "config": name,
        "params_M": net.num_parameters() / 1e6,
        "grid": f"{r}^3 -> {cfg.heatmap_resolution}^3",
        "batch": batch,
        "export_s": export_s,
        "torch_ms": (statistics.median(tt) * 1e3, min(tt) * 1e3),
        "ort_ms": (statistics.median(to) * 1e3, min(to) * 1e3),
        "diff_mm": diff,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--configs", nargs="+", default=["small"], choices=["small", "paper"])
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--iters", type=int, default=20, help="timed forwards per backend (default 20)")
    ap.add_argument("--threads", type=int, default=None, help="threads for both backends (default: torch's)")
    args = ap.parse_args(argv)
    threads = args.threads or torch.get_num_threads()
    torch.set_num_threads(threads)
    import onnxruntime

    print(f"machine: {describe(f'onnxruntime {onnxruntime.__version__}')}")
    print(f"both backends: CPU, float32, {threads} threads, batch {args.batch}, random weights")
    with tempfile.TemporaryDirectory() as tmp:
        rows = [bench(c, args.batch, args.iters, threads, Path(tmp)) for c in args.configs]
    print()
    print(f"{'config':7} {'params':>7} {'grid':>14} {'PyTorch ms (median/best)':>25} {'onnxruntime ms':>17} "
          f"{'speed-up':>8} {'max |dj| mm':>11} {'export s':>8}")  # fmt: skip
    for r in rows:
        (tm, tb), (om, ob) = r["torch_ms"], r["ort_ms"]
        print(f"{r['config']:7} {r['params_M']:6.2f}M {r['grid']:>14} {tm:15.1f} / {tb:7.1f} {om:8.1f} / {ob:6.1f} "
              f"{tm / om:7.2f}x {r['diff_mm']:11.2e} {r['export_s']:8.1f}")  # fmt: skip
    print("frames/s at median: " + ", ".join(
        f"{r['config']} PyTorch {1e3 * r['batch'] / r['torch_ms'][0]:.1f}, onnxruntime {1e3 * r['batch'] / r['ort_ms'][0]:.1f}"
        for r in rows))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
