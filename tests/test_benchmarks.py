"""benchmarks/gpu_check.py, the first script to run when a GPU is lent, runs as a whole on the
CPU (``--quick``), and without a GPU its full mode stops at once with exit status 2.

It had failed at its training step in every mode (validation on the test shards without saying
so) and again at its inference step (a 5-tuple unpacked into 4), unnoticed because nothing ran it. So the other benchmarks run here too, at their smallest sizes.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
GPU_CHECK = ROOT / "benchmarks" / "gpu_check.py"


def _run(*args: str, timeout: float = 900) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(GPU_CHECK), *args], capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT)  # fmt: skip


@pytest.mark.skipif(torch.cuda.is_available(), reason="the full check would run on the GPU")
def test_gpu_check_without_a_gpu_says_so_and_exits_2():
    r = _run()
    assert r.returncode == 2, r.stdout + r.stderr
    assert "no CUDA GPU present" in r.stdout and "--quick" in r.stdout


def test_gpu_check_quick_runs_every_step(tmp_path):
    r = _run("--quick", "--model", "small", "--out", str(tmp_path / "out"))
    out = r.stdout
    assert r.returncode == 0, out + r.stderr
    for line in ("machine:", "[1] ", "[2] shards:", "[3] training:", "val MPJPE (hull-centred test frames)",
                 "[4] inference input:", "end to end", "done in"):  # fmt: skip
        assert line in out, (line, out)
    assert (tmp_path / "out" / "train" / "model.safetensors").is_file()


def test_voxelize_exports_the_scene_the_rust_example_reads(tmp_path):
    # benchmarks/voxelize.py --export-scene writes what crates/voxelizer/examples/packed_scene.rs
    # reads; read it back here with numpy and recompute the volumes from it
    import numpy as np

    import deepfuse as df
    from deepfuse.packed import PackedMatte
    from deepfuse.volumes import multi_channel_volume_packed_batch

    out = tmp_path / "scene"
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "voxelize.py"), "--frames", "1", "--export-scene",
                        str(out)], capture_output=True, text=True, timeout=600, cwd=ROOT / "benchmarks")  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    assert "scene written to" in r.stdout
    cams = np.frombuffer((out / "cams.bin").read_bytes(), "<f8").reshape(-1, 25)
    grids = np.frombuffer((out / "grids.bin").read_bytes(), "<f8").reshape(-1, 6)
    assert cams.shape == (8, 25) and grids.shape == (1, 6)
    blob, off, packed = (out / "mattes.bin").read_bytes(), 0, []
    while off < len(blob):
        x0, y0, w, h, width, height, n = (int(v) for v in np.frombuffer(blob[off : off + 56], "<u8"))
        bits = np.frombuffer(blob[off + 56 : off + 56 + n], np.uint8).reshape(h, -1)
        packed.append(PackedMatte(bits, x0, y0, w, h, width, height))
        off += 56 + n
    assert len(packed) == 8 and off == len(blob)
    ref = np.frombuffer((out / "ref.bin").read_bytes(), np.uint8).reshape(1, 8, 64, 64, 64)
    assert ref.any()
    # the benchmark's cameras: the synthetic studio's, voxelised with one radial coefficient
    from deepfuse.synth import studio

    cameras = [df.Camera(c.K, c.R, c.t, dist=(-0.02,), dist_model="opencv", image_size=c.image_size, name=c.name)
               for c in studio.make_cameras(0)]  # fmt: skip
    assert np.array_equal(cams, np.stack([c.packed() for c in cameras]))
    grid = df.VoxelGrid(center=grids[0, :3], yaw=grids[0, 3], voxel_size=grids[0, 4], resolution=int(grids[0, 5]))
    assert np.array_equal(grids[0], grid.packed())
    assert np.array_equal(multi_channel_volume_packed_batch([packed], cameras, [grid]), ref)


#: Every other benchmark at its smallest size: (script, arguments, lines its output must hold).
#: The figures are meaningless at these sizes; what is tested is that each still runs against the
#: current API and prints the machine, the configuration and both sides of its comparisons.
SMOKE = [
    ("voxelize.py", ["--frames", "1", "--seconds", "0.02"], ["machine:", "numpy", "Rust packed", "bone cylinders"]),
    ("synth.py", ["--frames", "4", "--subjects", "1", "--sequences", "walking2", "--workers", "1"],
     ["machine:", "config:", "renderer alone:", "workers 1:"]),
    ("convert.py", ["--frames", "6"], ["machine:", "dataset:", "frames/s", "ShardDataset random reads"]),
    ("shard_loading.py", ["--frames", "2", "--frames-hd", "1", "--seconds", "0.05"],
     ["machine:", "config:", "bytes per frame on disk", "small model on this CPU"]),
    ("inference.py", ["--frames", "2", "--repeats", "1", "--batch", "2", "--paper-frames", "1"],
     ["machine:", "input:", "MCV alone", "uint8 vs float32", "ONNX Runtime"]),
    ("onnx_inference.py", ["--iters", "1"], ["machine:", "both backends:", "speed-up", "onnxruntime"]),
]  # fmt: skip


@pytest.mark.parametrize(("script", "args", "lines"), SMOKE, ids=[s[0] for s in SMOKE])
def test_every_benchmark_runs_at_its_smallest_size(tmp_path, script, args, lines):
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), *args], capture_output=True, text=True,
                       timeout=900, cwd=tmp_path)  # fmt: skip
    out = r.stdout + r.stderr
    assert r.returncode == 0, out[-3000:]
    assert "Traceback" not in out, out[-3000:]
    for line in lines:
        assert line in out, (line, out[-3000:])
