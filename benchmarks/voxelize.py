"""Benchmark: Rust multi-channel volume vs a straightforward vectorised numpy implementation.

Configuration (docs/performance.md): 8 cameras around a 4 m studio, 1920x1080 uint8 mattes with a
person-sized foreground, 64^3 grid of 35 mm, OpenCV distortion with one radial coefficient (as
TotalCapture's calibration). Both sides run in this one process on the same machine; the
ratio uses wall-clock frames/s of each. Also times bone cylinders (13 x 32^3) per frame.

    python benchmarks/voxelize.py [--frames 64] [--threads N]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

import deepfuse as df
from _machine import describe


def studio_cameras(n=8, size=(1920, 1080)):
    cams = []
    for k in range(n):
        a = 2 * math.pi * k / n
        pos = np.array([4000 * math.cos(a), 4000 * math.sin(a), 2500.0])
        f = np.array([0.0, 0.0, 1000.0]) - pos
        f /= np.linalg.norm(f)
        r = np.cross(f, [0, 0, 1.0])
        r /= np.linalg.norm(r)
        R = np.stack([r, np.cross(f, r), f])
        K = [[1100.0, 0, (size[0] - 1) / 2], [0, 1100.0, (size[1] - 1) / 2], [0, 0, 1]]
        cams.append(df.Camera(K, R, -R @ pos, dist=(-0.02,), dist_model="opencv", image_size=size, name=f"cam{k + 1}"))
    return cams


def person_mattes(cams, rng, n_frames):
    """(N, K, H, W) uint8: a projected 1.8 m tall point cloud body, dilated, plus speckle noise."""
    out = np.zeros((n_frames, len(cams), cams[0].height, cams[0].width), np.uint8)
    for f in range(n_frames):
        pts = rng.normal([0, 0, 1000], [180, 120, 450], (4000, 3)) + rng.normal(0, 100, 3)
        for c, cam in enumerate(cams):
            px, vis = cam.pixels(pts)
            m = out[f, c]
            for dx in range(-6, 7, 3):
                for dy in range(-6, 7, 3):
                    x = np.clip(px[vis, 0] + dx, 0, cam.width - 1)
                    y = np.clip(px[vis, 1] + dy, 0, cam.height - 1)
                    m[y, x] = 255
            m[rng.random(m.shape) < 0.001] = 255
    return out


def numpy_mcv(mattes, cams, grid, threshold=0.5):
    """Straightforward vectorised numpy: project every voxel centre through every camera."""
    centers = grid.centers().reshape(-1, 3)
    r = grid.resolution
    out = np.zeros((len(cams), r, r, r), np.uint8)
    thr = math.ceil(threshold * 255 - 1e-9)
    for c, cam in enumerate(cams):
        xc = centers @ cam.R.T + cam.t
        z = xc[:, 2]
        x, y = xc[:, 0] / z, xc[:, 1] / z
        k1, k2, p1, p2, k3 = cam.dist
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        u = np.floor(cam.K[0, 0] * xd + cam.K[0, 1] * yd + cam.K[0, 2] + 0.5)
        v = np.floor(cam.K[1, 1] * yd + cam.K[1, 2] + 0.5)
        ok = (z > 0) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        vals = np.zeros(centers.shape[0], np.uint8)
        vals[ok] = mattes[c][v[ok].astype(np.int64), u[ok].astype(np.int64)] >= thr
        out[c] = vals.reshape(r, r, r)
    return out


def timeit(fn, min_time=2.0, min_reps=3):
    fn()
    reps, t0 = 0, time.perf_counter()
    while True:
        fn()
        reps += 1
        dt = time.perf_counter() - t0
        if dt >= min_time and reps >= min_reps:
            return dt / reps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=32, help="batch size of the batched runs")
    ap.add_argument("--threads", type=int, default=None, help="Rust worker threads (default: all cores)")
    ap.add_argument("--seconds", type=float, default=2.0, help="minimum time per measurement")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    cams = studio_cameras()
    mattes = person_mattes(cams, rng, args.frames)
    grid = df.VoxelGrid(center=(0.0, 0.0, 1000.0), yaw=0.3, resolution=64, voxel_size=35.0)
    grids = [grid.with_yaw(y) for y in rng.uniform(-math.pi, math.pi, args.frames)]
    threads = args.threads or df.get_num_threads()
    print(f"machine: {describe()}")
    print(
        f"config : 8 cameras 1920x1080 uint8, grid 64^3 x 35 mm, opencv distortion, Rust threads = {threads}, batch = {args.frames}"
    )

    # correctness first: both sides agree away from pixel boundaries
    a = df.multi_channel_volume(mattes[0], cams, grid, num_threads=threads)
    b = numpy_mcv(mattes[0], cams, grid)
    print(f"agreement: {(a == b).mean() * 100:.4f}% of voxels identical, occupancy {a.mean() * 100:.2f}%")

    # "hot": the same frame again and again (its mattes stay in cache); "cold": a different frame
    # each call, as when converting a dataset (the batch's mattes do not fit in the caches).
    def cycling(fn):
        state = {"f": 0}

        def call():
            f = state["f"] = (state["f"] + 1) % args.frames
            fn(f)

        return call

    t_np = timeit(lambda: numpy_mcv(mattes[0], cams, grid), args.seconds)
    t_np_cold = timeit(cycling(lambda f: numpy_mcv(mattes[f], cams, grids[f])), args.seconds)
    t_rs1 = timeit(lambda: df.multi_channel_volume(mattes[0], cams, grid, num_threads=threads), args.seconds)
    t_rs1_1t = timeit(lambda: df.multi_channel_volume(mattes[0], cams, grid, num_threads=1), args.seconds)
    t_rs_cold = timeit(
        cycling(lambda f: df.multi_channel_volume(mattes[f], cams, grids[f], num_threads=threads)), args.seconds
    )
    t_rsb = (
        timeit(lambda: df.multi_channel_volume_batch(mattes, cams, grids, num_threads=threads), args.seconds)
        / args.frames
    )
    print()
    print(f"{'implementation':52s} {'frames/s':>10s} {'ms/frame':>10s}")
    rows = [
        ("numpy vectorised, one frame (hot)", t_np),
        ("numpy vectorised, distinct frames (cold)", t_np_cold),
        (f"Rust, one frame (hot), {threads} threads", t_rs1),
        ("Rust, one frame (hot), 1 thread", t_rs1_1t),
        (f"Rust, distinct frames (cold), {threads} threads", t_rs_cold),
        (f"Rust, batch of {args.frames} distinct frames, {threads} threads", t_rsb),
    ]
    for name, t in rows:
        print(f"{name:52s} {1 / t:10.1f} {t * 1e3:10.2f}")
    print(
        f"\nratio Rust/numpy: hot {t_np / t_rs1:.1f}x, cold {t_np_cold / t_rs_cold:.1f}x, batch vs cold numpy {t_np_cold / t_rsb:.1f}x (target >= 50x)"
    )
    print(f"Rust throughput: {1 / t_rs1:.0f} frames/s hot, {1 / t_rsb:.0f} frames/s batched (target >= 1000 frames/s)")

    # bone cylinders, 13 x 32^3 per frame
    hm = grid.downsample(2)
    starts = rng.normal(grid.center, 300, (args.frames, 13, 3))
    dirs = rng.normal(size=(args.frames, 13, 3))
    t_b = timeit(lambda: df.bone_cylinders(starts, dirs, hm, 70.0, num_threads=threads), args.seconds) / args.frames
    print(f"bone cylinders 13 x 32^3: {1 / t_b:.0f} frames/s ({t_b * 1e3:.3f} ms/frame)")


if __name__ == "__main__":
    main()
