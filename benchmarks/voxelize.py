"""Benchmark: the Rust multi-channel volume (culled, the default; plain, the reference; packed,
the culled kernel reading bit-packed cropped mattes as shards store them) vs a straightforward
vectorised numpy implementation.

Realistic case (docs/performance.md): the synthetic studio's 8 cameras at 1920x1080, rendered
person silhouettes (``deepfuse.synth``: capsule bodies with ragged edges, holes and false-positive
blobs), a 64^3 grid of 35 mm centred on the person's pelvis (random yaw per frame), and the
cameras voxelised with one radial OpenCV coefficient (as TotalCapture's calibration). Worst case:
the same with uniform 50 % noise mattes, where no block is uniform. All sides run in this one
process on the same machine; ratios use wall-clock frames/s of each. The CPU ms/frame column
(this process's CPU time, all threads) is the work a frame costs, less disturbed by other jobs
on a shared machine than the wall clock. The packed rows voxelise
``deepfuse.packed.pack_matte`` of the same mattes (packing is a conversion-time cost, timed
separately). Also times bone cylinders.

    python benchmarks/voxelize.py [--frames 16] [--threads N] [--seconds 1.0]

``--export-scene DIR`` writes the realistic scene (cameras, grids, packed mattes and the plain
kernel's volumes) to files instead of timing, for the Rust-only timing without Python:
``cargo run --release --manifest-path crates/voxelizer/Cargo.toml --example packed_scene -- DIR``.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np

import deepfuse as df
from _machine import describe
from deepfuse.packed import pack_matte
from deepfuse.synth import body, motion, render, studio
from deepfuse.volumes import multi_channel_volume_packed, multi_channel_volume_packed_batch


def studio_scene(n_frames, rng):
    """Cameras (with a radial coefficient), (N, K, H, W) rendered mattes and N person-centred grids."""
    cams = studio.make_cameras(0)
    subject = body.make_subjects(0, [1])[1]
    mot = motion.generate_motion(subject, "walking1", 60 * n_frames, rng)
    frames = np.arange(0, 60 * n_frames, 60)  # one frame a second: distinct poses and places
    a, b, r = body.capsules(subject, mot.positions[frames], mot.rotations[frames])
    mattes = render.MatteRenderer(cams, rng, render_scale=1.0).render(a, b, r)
    distorted = [
        df.Camera(c.K, c.R, c.t, dist=(-0.02,), dist_model="opencv", image_size=c.image_size, name=c.name) for c in cams
    ]
    grids = [
        df.VoxelGrid(center=mot.positions[f, 0], yaw=y, resolution=64, voxel_size=35.0)
        for f, y in zip(frames, rng.uniform(-math.pi, math.pi, n_frames))
    ]
    return distorted, mattes, grids


def export_scene(out: Path, cams, packed, grids, plain) -> None:
    """The scene as the files crates/voxelizer/examples/packed_scene.rs reads (little-endian):
    ``cams.bin`` K x 25 float64 camera records (``Camera.packed``), ``grids.bin`` N x 6 float64
    (``VoxelGrid.packed``), ``mattes.bin`` per matte, frame-major, 7 uint64 (x0, y0, w, h, width,
    height, number of bytes) then its bits, and ``ref.bin`` the plain kernel's (N, K, R, R, R) uint8."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "cams.bin").write_bytes(np.stack([c.packed() for c in cams]).astype("<f8").tobytes())
    (out / "grids.bin").write_bytes(np.stack([g.packed() for g in grids]).astype("<f8").tobytes())
    with open(out / "mattes.bin", "wb") as f:
        for frame in packed:
            for p in frame:
                bits = np.ascontiguousarray(p.bits, dtype=np.uint8)
                f.write(np.array([p.x0, p.y0, p.w, p.h, p.width, p.height, bits.nbytes], "<u8").tobytes())
                f.write(bits.tobytes())
    (out / "ref.bin").write_bytes(np.ascontiguousarray(plain, dtype=np.uint8).tobytes())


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
    """``(wall, cpu)``: the least wall-clock seconds per call over at least ``min_time`` s and
    ``min_reps`` calls (after one warm-up) -- the minimum, not the mean, so that load from other
    processes on a shared machine (which only ever adds time) disturbs the figures as little as
    possible -- and the median CPU seconds per call of this process (all its threads)."""
    fn()
    times, cpus, t0 = [], [], time.perf_counter()
    while True:
        t, c = time.perf_counter(), time.process_time()
        fn()
        times.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
        if time.perf_counter() - t0 >= min_time and len(times) >= min_reps:
            return min(times), float(np.median(cpus))


def measure(label, mattes, packed, cams, grids, frames, threads, seconds, with_numpy):
    """Print every implementation's frames/s, wall ms/frame (least) and CPU ms/frame (median) on
    one scene; returns {name: wall seconds per frame}."""

    # "hot": the same frame again and again (its mattes stay in cache); "cold": every frame in
    # turn, one call each, as when converting a dataset (the frames' mattes do not fit in the
    # caches). A cold measurement is one pass over all frames, divided by their number, so the
    # minimum over passes does not pick the cheapest frame.
    def cycling(fn):
        def call():
            for f in range(frames):
                fn(f)

        return call

    rows = []

    def add(name, fn, per=1):
        wall, cpu = timeit(fn, seconds)
        rows.append((name, wall / per, cpu / per))

    if with_numpy:
        add("numpy vectorised, one frame (hot)", lambda: numpy_mcv(mattes[0], cams, grids[0]))
        add("numpy vectorised, distinct frames (cold)", cycling(lambda f: numpy_mcv(mattes[f], cams, grids[f])), frames)
    for method in ("plain", "culled", "packed"):
        if method == "packed":
            one = lambda f, n=threads: multi_channel_volume_packed(packed[f], cams, grids[f], num_threads=n)  # noqa: E731
            batch = lambda: multi_channel_volume_packed_batch(packed, cams, grids, num_threads=threads)  # noqa: E731
        else:
            one = lambda f, n=threads, m=method: df.multi_channel_volume(  # noqa: E731
                mattes[f], cams, grids[f], num_threads=n, method=m
            )
            batch = lambda m=method: df.multi_channel_volume_batch(mattes, cams, grids, num_threads=threads, method=m)  # noqa: E731
        add(f"Rust {method}, one frame (hot), {threads} threads", lambda o=one: o(0))
        add(f"Rust {method}, one frame (hot), 1 thread", lambda o=one: o(0, 1))
        add(f"Rust {method}, distinct frames (cold), {threads} threads", cycling(one), frames)
        add(f"Rust {method}, batch of {frames} distinct frames, {threads} threads", batch, frames)
    print(f"\n{label}")
    print(f"{'implementation':60s} {'frames/s':>10s} {'ms/frame':>10s} {'CPU ms/frame':>13s}")
    for name, t, cpu in rows:
        print(f"{name:60s} {1 / t:10.1f} {t * 1e3:10.3f} {cpu * 1e3:13.3f}")
    return {name: t for name, t, _ in rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=16, help="distinct frames (batch size of the batched runs)")
    ap.add_argument("--threads", type=int, default=None, help="Rust worker threads (default: all cores)")
    ap.add_argument("--seconds", type=float, default=1.0, help="minimum time per measurement")
    ap.add_argument("--export-scene", metavar="DIR", type=Path, default=None,
                    help="write the realistic scene to DIR for crates/voxelizer/examples/packed_scene.rs, no timing")  # fmt: skip
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    cams, mattes, grids = studio_scene(args.frames, rng)
    threads = args.threads or df.get_num_threads()
    print(f"machine: {describe()}")
    print(
        f"config : 8 cameras 1920x1080 uint8 rendered person mattes ({time.perf_counter() - t0:.1f} s to render), "
        f"grid 64^3 x 35 mm on the pelvis, opencv k1 = -0.02, Rust threads = {threads}, frames = {args.frames}"
    )

    # correctness first: culled == packed == plain bit for bit; numpy agrees away from pixel boundaries
    t0 = time.perf_counter()
    packed = [[pack_matte(m) for m in frame] for frame in mattes]
    t_pack = (time.perf_counter() - t0) / args.frames
    plain = df.multi_channel_volume_batch(mattes, cams, grids, num_threads=threads, method="plain")
    culled = df.multi_channel_volume_batch(mattes, cams, grids, num_threads=threads)
    assert np.array_equal(plain, culled), "culled and plain kernels differ"
    assert np.array_equal(plain, multi_channel_volume_packed_batch(packed, cams, grids)), "packed and plain differ"
    b = numpy_mcv(mattes[0], cams, grids[0])
    crop = np.mean([[p.w * p.h / (p.width * p.height) for p in f] for f in packed]) * 100
    nbytes = np.mean([sum(p.nbytes for p in f) for f in packed])
    print(
        f"agreement: culled == packed == plain on all {plain.size} voxel-channels; numpy "
        f"{(plain[0] == b).mean() * 100:.4f}% identical; occupancy {plain.mean() * 100:.2f}%"
    )
    print(
        f"packed mattes: crops {crop:.1f}% of the image, {nbytes / 1024:.0f} KiB of bits per frame "
        f"(8 uint8 mattes: {mattes[0].nbytes / 1024:.0f} KiB); pack_matte {t_pack * 1e3:.1f} ms/frame (numpy, at conversion)"
    )
    if args.export_scene is not None:
        export_scene(args.export_scene, cams, packed, grids, plain)
        print(f"scene written to {args.export_scene} ({args.frames} frames)")
        return
    r = measure("realistic: rendered people", mattes, packed, cams, grids, args.frames, threads, args.seconds, True)
    np_hot, np_cold = r["numpy vectorised, one frame (hot)"], r["numpy vectorised, distinct frames (cold)"]
    for method in ("plain", "culled", "packed"):
        hot = r[f"Rust {method}, one frame (hot), {threads} threads"]
        cold = r[f"Rust {method}, distinct frames (cold), {threads} threads"]
        bat = r[f"Rust {method}, batch of {args.frames} distinct frames, {threads} threads"]
        print(
            f"Rust {method}/numpy: hot {np_hot / hot:.1f}x, cold {np_cold / cold:.1f}x, batch vs cold numpy "
            f"{np_cold / bat:.1f}x; {1 / hot:.0f} frames/s hot, {1 / bat:.0f} batched (targets >= 50x, >= 1000 frames/s)"
        )

    nn = min(4, args.frames)
    noise = rng.integers(0, 2, (nn,) + mattes.shape[1:], dtype=np.uint8) * np.uint8(255)
    noise_packed = [[pack_matte(m) for m in frame] for frame in noise]
    w = measure(
        "worst case: 50 % noise mattes", noise, noise_packed, cams, grids[:nn], nn, threads, args.seconds, False
    )
    hot = {m: w[f"Rust {m}, one frame (hot), {threads} threads"] for m in ("plain", "culled", "packed")}
    print(
        f"on noise, plain/culled {hot['plain'] / hot['culled']:.2f}x, plain/packed {hot['plain'] / hot['packed']:.2f}x"
    )

    # bone cylinders, 13 x 32^3 per frame
    hm = grids[0].downsample(2)
    starts = rng.normal(hm.center, 300, (args.frames, 13, 3))
    dirs = rng.normal(size=(args.frames, 13, 3))
    t_b = timeit(lambda: df.bone_cylinders(starts, dirs, hm, 70.0, num_threads=threads), args.seconds)[0] / args.frames
    print(f"\nbone cylinders 13 x 32^3: {1 / t_b:.0f} frames/s ({t_b * 1e3:.3f} ms/frame)")


if __name__ == "__main__":
    main()
