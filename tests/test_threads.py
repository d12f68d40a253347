"""The kernels release the GIL, honour num_threads, and work in forked DataLoader workers."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import torch

import deepfuse as df
from deepfuse import _ext
from reference import random_camera


def _workload(seed=0, n=4, res=40):
    rng = np.random.default_rng(seed)
    cams = [random_camera(rng, size=(320, 240), name=str(i)) for i in range(4)]
    mattes = (rng.random((n, 4, 240, 320)) < 0.5).astype(np.uint8) * 255
    grid = df.VoxelGrid(center=(0, 0, 1000), resolution=res, voxel_size=50.0)
    return mattes, cams, grid


def _mcv_args(n, res, seed=0):
    """The binding's arguments for ``n`` frames at ``res``^3, one worker (``_ext.mcv_batch``),
    prepared up front so that a call is the native call and nothing else."""
    mattes, cams, grid = _workload(seed=seed, n=n, res=res)
    flat = [np.ascontiguousarray(m) for frame in mattes for m in frame]
    return (flat, [128] * len(flat), df.volumes.pack_cameras(cams), np.stack([grid.packed()] * n), 1)


def _short_call_returns_inside_long_call(long_call, short_call) -> bool:
    """Whether ``short_call``, made by a second thread once the first is making ``long_call``
    (both started together behind a barrier), returns before ``long_call`` does: an ordering of
    the two threads' records, no durations.

    The switch interval is raised to 100 s meanwhile: a thread holding the GIL then keeps it
    until it lets go itself (a blocking wait, the end of the thread, or a kernel that releases
    it), never because another thread asked. So when ``long_call`` holds the GIL the second
    thread runs no Python before the first has returned and recorded it, on any machine under
    any load; when it releases the GIL the second thread makes its call meanwhile. The same
    ordering results if both calls are queued on one worker: the short call waits for the long one.
    """
    order: list[str] = []
    barrier = threading.Barrier(2)
    calling = threading.Event()

    def first():
        barrier.wait()
        calling.set()  # from here on this thread keeps the GIL until long_call lets go of it
        long_call()
        order.append("long")

    def second():
        barrier.wait()
        calling.wait()
        short_call()
        order.append("short")

    before = sys.getswitchinterval()
    sys.setswitchinterval(100.0)
    try:
        threads = [threading.Thread(target=first), threading.Thread(target=second)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        sys.setswitchinterval(before)
    assert sorted(order) == ["long", "short"]
    return order == ["short", "long"]


def test_gil_is_released_during_voxelisation():
    """While one thread is inside a num_threads=1 kernel call (a few tenths of a second), a
    second thread makes its own small call (1/192 of the voxels) and it returns first.

    With the GIL held during the call (or both calls queued on one shared worker) the small
    call can only start once the long one has returned, whatever the machine. Only the correct
    order needs the second thread to be scheduled at all during the long call, which a loaded
    machine can delay: so up to three tries, any one showing the order passes.
    """
    long_args = _mcv_args(n=24, res=80)
    short_args = _mcv_args(n=1, res=40, seed=1)
    _ext.mcv_batch(*short_args)  # warm up (pools, page faults)

    def long_call():
        _ext.mcv_batch(*long_args)

    def short_call():
        _ext.mcv_batch(*short_args)

    for _ in range(3):
        if _short_call_returns_inside_long_call(long_call, short_call):
            return
    pytest.fail("three times, a small kernel call in a second thread returned only after a long call in the "
                "first: the long call holds the GIL, or both calls ran on one worker")  # fmt: skip


def test_python_threads_run_during_a_kernel_call():
    """While one thread is inside a kernel call, another keeps executing Python bytecode.

    This holds on any number of cores and under any load (the OS time-slices the kernel's worker
    and the Python thread). No rate or duration is compared: the switch interval is raised far
    above the call's length, so the interpreter never takes the GIL from the main thread between
    its two reads of the count (just before and just after the call), and the counting thread
    hands the GIL back after every increment (``time.sleep(0)``). A call that held the GIL leaves
    the count exactly where it was (0: measured with a pure-Python stand-in); one that releases it
    lets the counter run for ~0.4 s (~4,000 turns on an idle core, each a GIL hand-over).
    """
    mattes, cams, grid = _workload(n=24, res=80)  # ~0.4 s: long against a few switch intervals
    # The binding's arguments, prepared outside the measured window (the Python layer's own
    # argument handling holds the GIL, as it must).
    flat = [np.ascontiguousarray(m) for frame in mattes for m in frame]
    args = (flat, [128] * len(flat), df.volumes.pack_cameras(cams), np.stack([grid.packed()] * len(mattes)), 1)
    _ext.mcv_batch(*args)  # warm up
    count = [0]
    running = threading.Event()
    stop = threading.Event()

    def spin():
        running.set()
        while not stop.is_set():
            count[0] += 1
            time.sleep(0)  # releases the GIL: the main thread gets it back at once after the call

    spinner = threading.Thread(target=spin)
    interval = sys.getswitchinterval()
    spinner.start()
    try:
        running.wait()
        sys.setswitchinterval(30.0)  # no forced GIL hand-over within a call
        advances = []
        for _ in range(3):
            c0 = count[0]
            _ext.mcv_batch(*args)
            advances.append(count[0] - c0)
            if advances[-1] > 10:
                break
    finally:
        sys.setswitchinterval(interval)
        stop.set()
        spinner.join()
    assert max(advances) > 10, f"the Python thread counted only {advances} during the calls: GIL held?"


def test_num_threads_does_not_change_results():
    mattes, cams, grid = _workload(n=2, res=16)
    a = df.multi_channel_volume_batch(mattes, cams, grid, num_threads=1)
    b = df.multi_channel_volume_batch(mattes, cams, grid, num_threads=2)
    np.testing.assert_array_equal(a, b)
    df.set_num_threads(1)
    try:
        assert df.get_num_threads() == 1
        np.testing.assert_array_equal(a, df.multi_channel_volume_batch(mattes, cams, grid))
    finally:
        df.set_num_threads(None)


def test_environment_variable_sets_default():
    code = "import deepfuse as df; print(df.get_num_threads())"
    out = subprocess.run(
        [sys.executable, "-c", code],
        env={**os.environ, "DEEPFUSE_NUM_THREADS": "3"},
        capture_output=True,
        text=True,
        check=True,
    )
    assert out.stdout.strip() == "3"


@pytest.mark.parametrize("value", ["abc", "99999", "0", "-2", "1.5"])
def test_invalid_environment_variable_names_it(value, monkeypatch):
    """The core reads DEEPFUSE_NUM_THREADS at every call with num_threads=None."""
    mattes, cams, grid = _workload(n=1, res=4)
    monkeypatch.setenv("DEEPFUSE_NUM_THREADS", value)
    for call in (
        df.get_num_threads,
        lambda: df.multi_channel_volume_batch(mattes, cams, grid),
        lambda: cams[0].project([[0.0, 0.0, 1000.0]]),
        lambda: df.quat.rotate([1.0, 0, 0, 0], [1.0, 0, 0]),
    ):
        with pytest.raises(df.ArgumentError, match="DEEPFUSE_NUM_THREADS") as info:
            call()
        assert value in str(info.value)
    # An explicit count does not consult the variable.
    assert df.multi_channel_volume_batch(mattes, cams, grid, num_threads=1).shape == (1, 4, 4, 4, 4)


def test_empty_environment_variable_means_unset(monkeypatch):
    monkeypatch.delenv("DEEPFUSE_NUM_THREADS", raising=False)
    unset = df.get_num_threads()
    assert 1 <= unset <= (os.cpu_count() or 1)  # the cores this process may use
    for value in ("", "  "):
        monkeypatch.setenv("DEEPFUSE_NUM_THREADS", value)
        assert df.get_num_threads() == unset
    monkeypatch.setenv("DEEPFUSE_NUM_THREADS", " 3 ")
    assert df.get_num_threads() == 3


@pytest.mark.parametrize("bad", [0, -1, 1025, 1.5, True, "2"])
def test_every_parallel_call_rejects_bad_thread_counts(bad):
    mattes, cams, grid = _workload(n=1, res=4)
    calls = {
        "multi_channel_volume_batch": lambda: df.multi_channel_volume_batch(mattes, cams, grid, num_threads=bad),
        "multi_channel_volume": lambda: df.multi_channel_volume(mattes[0], cams, grid, num_threads=bad),
        "probabilistic_visual_hull": lambda: df.probabilistic_visual_hull(mattes[0], cams, grid, num_threads=bad),
        "bone_cylinders": lambda: df.bone_cylinders([[0, 0, 0]], [[1, 0, 0]], grid, 10.0, num_threads=bad),
        "Camera.project": lambda: cams[0].project([[0.0, 0.0, 1000.0]], num_threads=bad),
        "quat.multiply": lambda: df.quat.multiply([1.0, 0, 0, 0], [1.0, 0, 0, 0], num_threads=bad),
        "quat.rotate": lambda: df.quat.rotate([1.0, 0, 0, 0], [1.0, 0, 0], num_threads=bad),
    }
    for name, call in calls.items():
        with pytest.raises(df.ArgumentError, match="num_threads"):
            call()
            pytest.fail(f"{name} accepted num_threads={bad!r}")


def test_raw_bindings_reject_zero_threads():
    with pytest.raises(df.ArgumentError, match="num_threads"):
        _ext.project_points(_workload(n=1, res=2)[1][0].packed(), np.zeros((1, 3)), 0)


class _VoxelDataset(torch.utils.data.Dataset):
    def __init__(self):
        self.mattes, self.cams, self.grid = _workload(n=4, res=12)

    def __len__(self):
        return 4

    def __getitem__(self, i):
        return torch.from_numpy(df.multi_channel_volume(self.mattes[i], self.cams, self.grid, num_threads=2))


def test_dataloader_workers_after_parent_used_the_pool():
    ds = _VoxelDataset()
    expect = torch.stack([ds[i] for i in range(len(ds))])  # parent starts its rayon pools first
    loader = torch.utils.data.DataLoader(ds, batch_size=2, num_workers=2, multiprocessing_context="fork", timeout=120)
    got = torch.cat(list(loader))
    assert torch.equal(got, expect)
