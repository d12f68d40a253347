"""The Rust core reads no environment variable with the GIL released.

``os.environ[...] = ...`` calls ``setenv`` with the GIL held, and adding a variable may move (and
free) the array a concurrent ``getenv`` walks. The kernels used to look up
``DEEPFUSE_NUM_THREADS`` (a call with ``num_threads=None``) after releasing the GIL: two threads
calling ``deepfuse._ext.quat_multiply`` while the main thread kept setting variables crashed
(SIGSEGV, in ``getenv`` under ``std::env::var``) in 2 of 6 runs of 15 s. The bindings now resolve
the thread count (and the kernel variant) before releasing the GIL, and start their pools with an
explicit stack size, so Rust's ``RUST_MIN_STACK`` lookup does not happen there either.

The race is timing-dependent: a run of a few seconds does not crash every time on the old code,
but it must never crash on the new one. It runs in a subprocess, so that a crash fails this test
instead of killing pytest.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import numpy as np
import pytest

from deepfuse import _ext
from deepfuse.errors import DeepfuseError, ShapeError

# Two threads call the public API with num_threads=None (a pool call and a watched volume call),
# while the main thread adds and removes environment variables for DURATION seconds. The
# environment grows by 16 new names and shrinks again, over and over, so that glibc reallocates
# (and frees) the `environ` array again and again; the subprocess starts with a small environment
# (see _small_env), which keeps that array small enough for a freed copy to be overwritten at once.
SCRIPT = r"""
import os, sys, threading, time
import numpy as np
import deepfuse as df
from deepfuse import quat

duration = float(sys.argv[1])
sys.setswitchinterval(1e-4)  # hand the GIL over often: more calls, more races per second
q = np.tile([0.5, 0.5, 0.5, 0.5], (8, 1))
cam = df.Camera([[40.0, 0, 15.5], [0, 40.0, 11.5], [0, 0, 1]], np.eye(3), [0, 0, 3000.0],
                image_size=(32, 24))
matte = np.full((24, 32), 255, np.uint8)
grid = df.VoxelGrid(center=(0, 0, 0), resolution=4, voxel_size=100.0)
expected = df.multi_channel_volume([matte], [cam], grid)
assert expected.shape == (1, 4, 4, 4) and expected.all(), expected  # every voxel seen, in front
stop = threading.Event()
calls = {"multiply": 0, "volume": 0}
failures = []

def loop(name, call, check):
    try:
        while not stop.is_set():
            check(call())
            calls[name] += 1
    except BaseException as exc:  # reported by the main thread
        failures.append(f"{name}: {exc!r}")

def check_product(p):
    assert np.array_equal(p, np.tile([-0.5, 0.5, 0.5, 0.5], (8, 1))), p

def check_volume(v):
    assert np.array_equal(v, expected)

threads = [
    threading.Thread(target=loop, args=("multiply", lambda: quat.multiply(q, q), check_product)),
    threading.Thread(
        target=loop, args=("volume", lambda: df.multi_channel_volume([matte], [cam], grid), check_volume)
    ),
]
for t in threads:
    t.start()
end = time.monotonic() + duration
rounds = 0
while time.monotonic() < end and not failures:
    for i in range(16):
        os.environ[f"DEEPFUSE_TEST_ENV_{i}"] = str(rounds)
    for i in range(16):
        del os.environ[f"DEEPFUSE_TEST_ENV_{i}"]
    rounds += 1
stop.set()
for t in threads:
    t.join()
assert not failures, failures
print("calls", calls["multiply"], calls["volume"], "rounds", rounds)
"""

DURATION_S = 4.0


def _small_env() -> dict[str, str]:
    """The variables a Python subprocess needs (and the kernel selection of this run), nothing
    else: DEEPFUSE_NUM_THREADS unset, so every call takes the default path that reads it."""
    keep = "PATH HOME LANG LC_ALL TMPDIR SYSTEMROOT PYTHONPATH PYTHONHOME VIRTUAL_ENV LD_LIBRARY_PATH DEEPFUSE_KERNEL"
    return {k: os.environ[k] for k in keep.split() if k in os.environ}


def test_setting_os_environ_while_kernels_run_does_not_crash():
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(DURATION_S)],
        env=_small_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    if proc.returncode < 0:
        name = signal.Signals(-proc.returncode).name
        pytest.fail(f"the subprocess died of {name} (a getenv racing setenv?)\n{proc.stderr[-3000:]}")
    assert proc.returncode == 0, proc.stdout + proc.stderr[-3000:]
    words = proc.stdout.split()
    assert words[0] == "calls" and words[3] == "rounds", proc.stdout
    multiply, volume, rounds = int(words[1]), int(words[2]), int(words[4])
    # the calls really overlapped the environment writes (a loop that never ran would pass)
    assert multiply > 0 and volume > 0 and rounds > 0, proc.stdout


def test_which_exceptions_carry_the_structured_attributes():
    """What the stub's docstring (python/deepfuse/_ext.pyi) promises: the core's and the
    bindings' own errors carry ``argument`` (and ``row``, ``flat_index``, ``detail``); pyo3's
    conversion errors, raised before any of deepfuse's checks run, do not."""
    q = np.tile([1.0, 0.0, 0.0, 0.0], (2, 1))
    with pytest.raises(ShapeError) as shape:
        _ext.quat_multiply(q, np.zeros((2, 3)))
    assert isinstance(shape.value, DeepfuseError)
    assert (shape.value.argument, shape.value.row, shape.value.flat_index) == ("b", None, None)
    assert shape.value.detail == "expected shape (..., 4), got [2, 3]"
    with pytest.raises(DeepfuseError) as zero:
        _ext.quat_multiply(q, np.zeros((2, 4)))
    assert (zero.value.argument, zero.value.row) == ("b", 0)

    cams = np.zeros((1, 25))
    grids = np.zeros((1, 6))
    matte = np.zeros((2, 2), np.uint8)
    conversions = [
        (OverflowError, lambda: _ext.mcv_batch([matte], [256], cams, grids)),  # u8 threshold
        (OverflowError, lambda: _ext.quat_multiply(q, q, -1)),  # usize num_threads
        (TypeError, lambda: _ext.quat_multiply(q.astype(np.float32), q)),  # dtype
        (TypeError, lambda: _ext.quat_multiply("q", q)),
    ]
    for cls, call in conversions:
        with pytest.raises(cls) as info:
            call()
        assert not isinstance(info.value, DeepfuseError)
        assert not hasattr(info.value, "argument"), info.value
