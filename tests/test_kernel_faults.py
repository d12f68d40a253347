"""Faults inside the Rust kernels end in Python exceptions, never in a dead interpreter.

- an output too large for memory raises ``MemoryError`` (``deepfuse.errors.AllocationError``)
  with the requested size, instead of Rust's abort (exit 134);
- Ctrl-C during a long kernel call raises ``KeyboardInterrupt`` long before the call would end;
- a panic in the core raises ``deepfuse.errors.InternalError``.

The first two run in a child interpreter, so a regression kills the child, not pytest.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

import deepfuse as df
from deepfuse import _ext

PYTHONPATH = os.pathsep.join([str(Path(df.__file__).parents[1]), str(Path(__file__).parent)])


def _child(code: str, **kwargs) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": PYTHONPATH, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(code)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kwargs,
    )


ALLOCATIONS = """
import numpy as np
import deepfuse as df

cam = df.Camera(np.diag([2.0, 2.0, 1.0]), np.eye(3), [0, 0, 1000.0], image_size=(2, 2))
big = df.VoxelGrid(resolution=1024, voxel_size=1.0)
calls = {
    # 200 frames x 3 cameras x 1024^3 voxels = 600 GiB
    "multi_channel_volume_batch": lambda: df.multi_channel_volume_batch(
        np.zeros((200, 3, 2, 2), np.uint8), [cam] * 3, big
    ),
    # 500 bones x 1024^3 = 500 GiB
    "bone_cylinders": lambda: df.bone_cylinders(np.zeros((500, 3)), np.ones((500, 3)), big, 10.0),
}
for name, call in calls.items():
    try:
        call()
        print(name, "RETURNED")
    except MemoryError as exc:
        print(name, type(exc).__name__, isinstance(exc, df.DeepfuseError), "|", exc)
# The interpreter and the kernels still work afterwards.
print("after", df.bone_cylinders([[0, 0, 0]], [[1, 0, 0]], df.VoxelGrid(resolution=3, voxel_size=10.0), 5.0).sum())
"""


def test_too_large_outputs_raise_memory_error():
    child = _child(ALLOCATIONS)
    out, err = child.communicate(timeout=60)
    assert child.returncode == 0, f"the interpreter died (exit {child.returncode}): {err[-2000:]}"
    lines = dict(line.split(" ", 1) for line in out.strip().splitlines())
    for name, size in [("multi_channel_volume_batch", "600.0 GiB"), ("bone_cylinders", "500.0 GiB")]:
        kind, _, message = lines[name].partition(" | ")
        assert kind == "AllocationError True", lines[name]
        assert size in message and "bytes" in message, message
    assert "200 frames x 3 cameras x 1024^3" in lines["multi_channel_volume_batch"]
    assert "500 bones x 1024^3" in lines["bone_cylinders"]
    assert int(lines["after"]) > 0


LONG_CALL = """
import signal, sys, threading
import numpy as np
import deepfuse as df
from reference import random_camera

# Python leaves SIGINT ignored when it starts with it ignored (a background job of a shell without
# job control, as some CI runners start the suite): Ctrl-C must reach this child all the same.
signal.signal(signal.SIGINT, signal.default_int_handler)

kind, method = sys.argv[1], sys.argv[2]
rng = np.random.default_rng(0)
cams = [random_camera(rng, model="opencv", size=(64, 48), name=str(i)) for i in range(32)]
# Noise-like mattes: no block is uniform, so the culled kernel cannot skip the work either.
probs = rng.uniform(0.05, 0.95, (32, 48, 64)).astype(np.float32)
masks = ((rng.random((100, 32, 48, 64)) < 0.5) * 255).astype(np.uint8)

def call(resolution, frames):
    grid = df.VoxelGrid(center=(0, 0, 1000), resolution=resolution, voxel_size=2000.0 / resolution)
    if kind == "pvh":
        return df.probabilistic_visual_hull(probs, cams, grid, num_threads=1, method=method)
    return df.multi_channel_volume_batch(masks[:frames], cams, grid, num_threads=1, method=method)

res, frames = (320, 1) if kind == "pvh" else (64, 100)
# The yardstick: a second thread repeats a call of 1/parts of the long call's work (a 4x coarser
# grid: 1/64 of the voxels; or 2 of the 100 frames) until the long call has ended. Both run at
# num_threads=1 side by side, so however loaded the machine, an uninterrupted long call ends
# about when the yardstick has made `parts` calls.
part, parts = ((res // 4, 1), 64) if kind == "pvh" else ((res, 2), 50)
call(8, 1)  # warm up: the pool and the code
call(*part)
made = [0]
ended = threading.Event()

def yardstick():
    while not ended.is_set():
        call(*part)
        made[0] += 1

helper = threading.Thread(target=yardstick, daemon=True)
helper.start()
print("parts", parts, flush=True)
print("start", flush=True)
try:
    call(res, frames)
    print("finished", made[0], flush=True)
except KeyboardInterrupt:
    print("interrupted", made[0], flush=True)
    ended.set()
    helper.join()
    # The pools still work after the cancelled call.
    print("after", call(8, 1).shape, flush=True)
    sys.exit(3)
"""


@pytest.mark.parametrize("method", ["culled", "plain"])
@pytest.mark.parametrize("kind", ["mcv_batch", "pvh"])
def test_ctrl_c_interrupts_a_long_kernel_call(kind, method):
    """Ctrl-C 0.3 s into a call of several seconds raises KeyboardInterrupt in the child, the
    pools work afterwards, and the call stopped long before its end: a yardstick thread doing
    the same work in 1/parts pieces alongside had made fewer than parts / 2 of them (an
    uninterruptible call, with KeyboardInterrupt raised only once it returns, lets it make about
    parts). A count, not a duration; the only time limit is one that catches a hang."""
    child = _child(LONG_CALL.replace("sys.argv[1], sys.argv[2]", f"{kind!r}, {method!r}"))
    parts = int(child.stdout.readline().split()[1])
    assert child.stdout.readline().strip() == "start"
    time.sleep(0.3)  # into the call (not a measurement: a later start only shortens the count)
    child.send_signal(signal.SIGINT)
    try:
        out, err = child.communicate(timeout=300)
    except subprocess.TimeoutExpired:
        child.kill()
        out, err = child.communicate()
        pytest.fail(f"the child neither ended nor reacted to Ctrl-C in 300 s: {out} {err[-2000:]}")
    assert child.returncode == 3, f"exit {child.returncode}: {out} {err[-2000:]}"
    lines = dict(line.split(" ", 1) for line in out.strip().splitlines())
    assert lines["after"].strip() == ("(8, 8, 8)" if kind == "pvh" else "(1, 32, 8, 8, 8)")
    made = int(lines["interrupted"])
    assert made < parts / 2, f"the yardstick made {made} of {parts} pieces of the call's work before it stopped"


def test_a_panic_in_the_core_is_an_internal_error():
    for threads in (None, 1, 2):
        with pytest.raises(df.errors.InternalError, match="panicked: deliberate panic") as info:
            _ext._panic_for_tests(threads)
        assert isinstance(info.value, df.DeepfuseError) and isinstance(info.value, RuntimeError)
    # The pools survive the panic.
    out = df.bone_cylinders([[0, 0, 0]], [[1, 0, 0]], df.VoxelGrid(resolution=5, voxel_size=10.0), 12.0, num_threads=2)
    assert out.sum() > 0 and np.array_equal(
        out,
        df.bone_cylinders([[0, 0, 0]], [[1, 0, 0]], df.VoxelGrid(resolution=5, voxel_size=10.0), 12.0, num_threads=1),
    )
