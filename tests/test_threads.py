"""The kernels release the GIL, honour num_threads, and work in forked DataLoader workers."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time

import numpy as np
import torch

import deepfuse as df
from reference import random_camera


def _workload(seed=0, n=4, res=40):
    rng = np.random.default_rng(seed)
    cams = [random_camera(rng, size=(320, 240), name=str(i)) for i in range(4)]
    mattes = (rng.random((n, 4, 240, 320)) < 0.5).astype(np.uint8) * 255
    grid = df.VoxelGrid(center=(0, 0, 1000), resolution=res, voxel_size=50.0)
    return mattes, cams, grid


def test_gil_is_released_during_voxelisation():
    mattes, cams, grid = _workload(n=6, res=48)
    df.multi_channel_volume_batch(mattes, cams, grid, num_threads=1)  # warm up
    barrier = threading.Barrier(2)
    windows = []

    def work():
        barrier.wait()
        t0 = time.perf_counter()
        df.multi_channel_volume_batch(mattes, cams, grid, num_threads=1)
        windows.append((t0, time.perf_counter()))

    threads = [threading.Thread(target=work) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    (s1, e1), (s2, e2) = windows
    # With the GIL held, the second thread could not even start its call before the first ended.
    assert max(s1, s2) < min(e1, e2), windows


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
