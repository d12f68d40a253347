"""Resources over long runs: open files and decoder threads of matte sources stay bounded, and
the process pool of ``convert`` / ``synth`` neither hangs nor leaves processes or descriptors
behind when a worker fails, dies, or loses its parent."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import deepfuse as df
import deepfuse.data.mattes as dm
from deepfuse._pool import WorkerDiedError, run_tasks
from deepfuse.data.mattes import MatMattes, VideoMattes
from test_h36m import write_v73_masks
from test_totalcapture import bar_frames, bar_index, make_video

pytestmark = pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="counts descriptors in /proc")


def _fds_under(folder: Path) -> int:
    """Open file descriptors of this process on files below ``folder``."""
    n = 0
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:  # the descriptor listdir itself used, closed meanwhile
            continue
        n += target.startswith(str(folder))
    return n


@pytest.fixture(scope="module")
def videos(tmp_path_factory):
    """Six 10-frame bar videos (frame i: bar at columns 2i .. 2i + 7); video k is shifted by k frames."""
    d = tmp_path_factory.mktemp("videos")
    frames = bar_frames(16)
    paths = []
    for k in range(6):
        p = d / f"cam{k}.mp4"
        make_video(p, frames[k : k + 10], gop=4)
        paths.append(p)
    return d, paths


# --- matte sources ----------------------------------------------------------------------------


def test_open_videos_are_bounded_per_process(videos, monkeypatch):
    """Reading six videos in turn kept six decoders (a descriptor, codec threads and frame
    buffers each) open for good; now the least recently read is closed beyond the bound and
    reopens on its next read, with the same frames."""
    d, paths = videos
    monkeypatch.setattr(dm, "MAX_OPEN_SOURCES", 3)
    srcs = [VideoMattes(p) for p in paths]
    try:
        most = 0
        for i in range(10):
            for k, s in enumerate(srcs):
                assert bar_index(s.read(i)) == i + k  # the frame, whichever decoder was reopened
                most = max(most, _fds_under(d))
        assert most <= 3, f"{most} video files open at once, the bound is 3"
        for k, s in enumerate(srcs):  # random access after evictions
            assert bar_index(s.read(7)) == 7 + k and bar_index(s.read(2)) == 2 + k
    finally:
        for s in srcs:
            s.close()
    assert _fds_under(d) == 0


def test_open_mat_files_are_bounded_per_process(tmp_path, monkeypatch):
    monkeypatch.setattr(dm, "MAX_OPEN_SOURCES", 2)
    masks = [np.zeros((6, 8), np.uint8) for _ in range(5)]
    for i, m in enumerate(masks):
        m[:, i] = 1
    paths = []
    for k in range(4):
        paths.append(tmp_path / f"S1_{k}.mat")
        write_v73_masks(paths[-1], masks[k:] + masks[:k])
    srcs = [MatMattes(p) for p in paths]
    most = 0
    for i in range(5):
        for k, s in enumerate(srcs):
            got = s.read(i)
            assert got.shape == (6, 8) and np.flatnonzero(got[0]).tolist() == [(i + k) % 5]
            assert got.max() == 255
            most = max(most, _fds_under(tmp_path))
    assert most <= 2
    for s in srcs:
        s.close()
    assert _fds_under(tmp_path) == 0


def test_decoder_threads_follow_the_thread_setting(videos):
    """PyAV's automatic count opened one decoding thread per core (16 on a 16-core machine, ~90 MB
    of frame buffers for a 1080p decoder); now deepfuse's worker count, at most MAX_DECODER_THREADS
    (1 in a DataLoader worker, which sets it to 1), with the same frames."""
    _, paths = videos
    frames = {}
    try:
        for n, want in ((1, 1), (64, dm.MAX_DECODER_THREADS)):
            df.set_num_threads(n)
            s = VideoMattes(paths[2])
            frames[n] = [s.read(i) for i in range(10)]
            assert s._container.streams.video[0].codec_context.thread_count == want
            s.close()
    finally:
        df.set_num_threads(None)
    assert [bar_index(f) for f in frames[1]] == list(range(2, 12))
    for a, b in zip(frames[1], frames[64]):
        np.testing.assert_array_equal(a, b)


def test_eviction_never_closes_a_video_another_thread_reads(videos, monkeypatch):
    """Two threads reading their own videos with room for one open decoder: each read evicts the
    other's decoder, never in the middle of a decode (a crash or a wrong frame)."""
    _, paths = videos
    monkeypatch.setattr(dm, "MAX_OPEN_SOURCES", 1)
    errors = []

    def scan(p, k):
        try:
            s = VideoMattes(p)
            for _ in range(3):
                for i in range(10):
                    assert bar_index(s.read(i)) == i + k
            s.close()
        except BaseException as exc:  # reported by the main thread
            errors.append(exc)

    threads = [threading.Thread(target=scan, args=(paths[k], k)) for k in (0, 3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors, errors
    assert not any(t.is_alive() for t in threads)


def test_a_fork_while_another_thread_reads_a_video_does_not_deadlock(videos):
    """A DataLoader worker forked while a parent thread holds a source's lock (mid-read) reads that
    source with a lock of its own."""
    import torch

    _, paths = videos
    src = VideoMattes(paths[1])
    src.read(0)

    class Frames(torch.utils.data.Dataset):
        def __len__(self):
            return 3

        def __getitem__(self, i):
            return bar_index(src.read(i))

    lock = src._io_lock()
    held, release = threading.Event(), threading.Event()

    def hold():
        with lock:
            held.set()
            release.wait(60)

    t = threading.Thread(target=hold)
    t.start()
    held.wait(10)
    try:
        loader = torch.utils.data.DataLoader(Frames(), batch_size=3, num_workers=1, multiprocessing_context="fork",
                                             timeout=60)  # fmt: skip
        assert next(iter(loader)).tolist() == [1, 2, 3]
    finally:
        release.set()
        t.join()
        src.close()


# --- the process pool -------------------------------------------------------------------------

JOBS = """
import os, signal, time

def job(task, emit):
    kind, arg = task
    emit("pid", os.getpid())
    if kind == "sleep":
        time.sleep(arg)
        return arg
    if kind == "raise":
        raise ValueError("bad task")
    if kind == "kill":
        os.kill(os.getpid(), signal.SIGKILL)
    if kind == "deaf":  # a worker the SIGTERM never reaches (stuck in native code)
        # ignored process-wide: a mask on this thread alone let the signal reach another thread
        # of the worker now and then, which ended it before the grace (a flaky test)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        emit("deaf", None)
        time.sleep(arg)
        return arg
    if kind == "temp":  # a task that cleans up after itself when stopped
        path = arg
        open(path, "w").close()
        try:
            emit("temp", None)
            time.sleep(120)
        finally:
            os.remove(path)
    if kind == "chatty":
        for i in range(arg):
            emit("progress", i)
        return arg
"""


def _driver(tmp_path: Path, body: str, timeout: float = 90) -> subprocess.CompletedProcess:
    """Run ``body`` in a fresh interpreter (as ``deepfuse convert`` would: a main module that
    spawns the pool), with the job functions of :data:`JOBS` importable by its workers."""
    (tmp_path / "resjobs.py").write_text(JOBS)
    code = "import os, sys, time\nfrom deepfuse._pool import run_tasks, WorkerDiedError\nimport resjobs\n"
    code += "if __name__ == '__main__':\n" + textwrap.indent(textwrap.dedent(body), "    ")
    (tmp_path / "driver.py").write_text(code)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), *sys.path])}
    return subprocess.run([sys.executable, str(tmp_path / "driver.py")], env=env, capture_output=True, text=True,
                          timeout=timeout, cwd=tmp_path)  # fmt: skip


def _alive(pids) -> list[int]:
    out = []
    for pid in pids:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
        except OSError:
            continue
        if state != "Z":
            out.append(pid)
    return out


def test_a_worker_killed_mid_task_stops_the_run_naming_the_task(tmp_path):
    """A worker killed by SIGKILL (the out-of-memory killer) left multiprocessing.Pool waiting for
    its task's result forever; now the run stops with WorkerDiedError (a DeepfuseError: exit 1
    from the command line) that names the task and the signal."""
    r = _driver(
        tmp_path,
        """
        t0 = time.monotonic()
        try:
            run_tasks(resjobs.job, [("sleep", 0.5), ("kill", 0), ("sleep", 0.5)], workers=2)
        except WorkerDiedError as exc:
            print("DIED", round(time.monotonic() - t0, 1), exc)
    """,
    )
    assert "DIED" in r.stdout, r.stdout + r.stderr
    msg = r.stdout.split("DIED", 1)[1]
    assert "killed by signal SIGKILL" in msg and "while running task 2 of 3" in msg
    assert float(msg.split()[0]) < 30
    assert issubclass(WorkerDiedError, df.DeepfuseError)


def test_a_worker_deaf_to_sigterm_is_killed_after_the_grace(tmp_path):
    """Stopping the pool after a failure waited for every worker to honour SIGTERM (a worker
    whose main thread never sees it, stuck in native code or the signal taken by another thread,
    hung the run for good: seen in ~1 of 20 failed runs of multiprocessing.Pool); now one still
    there TERM_GRACE_S later is killed."""
    r = _driver(
        tmp_path,
        """
        import logging
        import deepfuse._pool as P
        logging.basicConfig(level=logging.WARNING)
        P.TERM_GRACE_S = 1.0
        pids, deaf = [], []
        def on_event(task, kind, payload):
            pids.append(payload) if kind == "pid" else deaf.append(kind)
            if deaf and len(pids) == 2:
                raise KeyboardInterrupt  # Ctrl-C while the deaf task runs
        t0 = time.monotonic()
        try:
            run_tasks(resjobs.job, [("deaf", 300), ("sleep", 300)], workers=2, on_event=on_event)
        except KeyboardInterrupt:
            print("STOPPED", round(time.monotonic() - t0, 1), *pids)
    """,
    )
    assert "STOPPED" in r.stdout, r.stdout + r.stderr
    took, *pids = r.stdout.split("STOPPED", 1)[1].split()
    assert float(took) < 30 and len(pids) == 2
    assert _alive(int(p) for p in pids) == []
    assert "did not stop within 1 s" in r.stderr


def test_workers_unwind_when_the_parent_is_killed(tmp_path):
    """Workers of a parent killed with SIGKILL (or SIGTERM without a handler: deepfuse synth) ran
    their task to its end as orphans; now they unwind (finally blocks: temporaries removed) and
    exit within seconds."""
    temp = tmp_path / "partial.tmp"
    pids: list[int] = []
    (tmp_path / "resjobs.py").write_text(JOBS)
    code = textwrap.dedent(f"""
        import sys
        from deepfuse._pool import run_tasks
        import resjobs
        if __name__ == "__main__":
            def on_event(task, kind, payload):
                print(kind, payload, flush=True)
            run_tasks(resjobs.job, [("temp", {str(temp)!r}), ("sleep", 120)], workers=2, on_event=on_event)
    """)
    (tmp_path / "parent.py").write_text(code)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), *sys.path])}
    proc = subprocess.Popen([sys.executable, str(tmp_path / "parent.py")], env=env, stdout=subprocess.PIPE, text=True,
                            cwd=tmp_path)  # fmt: skip
    try:
        seen_temp = False
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (seen_temp and len(pids) == 2):
            line = proc.stdout.readline()
            if line.startswith("pid "):
                pids.append(int(line.split()[1]))
            seen_temp |= line.startswith("temp ")
        assert seen_temp and len(pids) == 2 and temp.exists()
        proc.kill()
        proc.wait(10)
        deadline = time.monotonic() + 15
        while _alive(pids) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert _alive(pids) == [], "workers outlived their parent"
        assert not temp.exists(), "the killed parent's worker did not unwind its task"
    finally:
        if proc.poll() is None:
            proc.kill()
        for pid in _alive(pids):  # only this test's workers
            os.kill(pid, 9)


def test_events_come_before_their_tasks_result(tmp_path):
    """Events went through a queue with a background feeder thread and results through the pool's
    own pipe: of 40 tasks of ~200 events, thousands arrived after their task's result. Now one
    pipe, in order."""
    r = _driver(
        tmp_path,
        """
        finished, late, last = set(), [], {}
        def on_event(task, kind, payload):  # cheap: a parent slower than its workers hid the race
            if task in finished:
                late.append(payload)
            last[task] = payload
        run_tasks(resjobs.job, [("chatty", 200 + i) for i in range(40)], workers=2, on_event=on_event,
                  on_result=lambda task, res: finished.add(task))
        print("LATE", len(late), sorted(last.values()))
    """,
    )
    assert "LATE" in r.stdout, r.stdout + r.stderr
    late, rest = r.stdout.split("LATE", 1)[1].split(None, 1)
    assert int(late) == 0
    assert rest.strip() == str(list(range(199, 239)))


def test_failed_runs_leave_no_descriptors_or_processes(tmp_path):
    """Every run that failed kept 12 descriptors (the pool's pipes, held through a reference
    cycle of the exception) until the garbage collector ran; the recoverable failure goes to
    on_error and the run goes on."""
    r = _driver(
        tmp_path,
        """
        import gc
        gc.disable()
        def nfd():
            return len(os.listdir("/proc/self/fd"))
        errors = []  # first (and its resource tracker's pipe counted): a recoverable failure goes on
        run_tasks(resjobs.job, [("raise", 0), ("sleep", 0.1)], workers=2, recoverable=(ValueError,),
                  on_error=lambda t, e: errors.append(str(e)), on_result=lambda t, r: errors.append(r))
        base = nfd()
        for _ in range(2):
            try:
                run_tasks(resjobs.job, [("sleep", 0.3), ("raise", 0)], workers=2)
            except ValueError:
                pass
        import multiprocessing as mp
        print("FDS", base, nfd(), len(mp.active_children()), sorted(map(str, errors)))
    """,
    )
    assert "FDS" in r.stdout, r.stdout + r.stderr
    base, after, children, *errors = r.stdout.split("FDS", 1)[1].split(None, 3)
    assert int(after) == int(base) and int(children) == 0
    assert errors[0].strip() == "['0.1', 'bad task']"


def test_the_dead_worker_message_names_the_task_as_described():
    from types import SimpleNamespace

    from deepfuse._pool import _Pool

    pool = _Pool(None, [{"subject": 1, "sequence": "walking2"}, {"subject": 3, "sequence": "acting1"}], 2, 0,
                 describe=lambda t: f"S{t['subject']} {t['sequence']}")  # fmt: skip
    killed = SimpleNamespace(process=SimpleNamespace(exitcode=-9, pid=11), task=1, ran=[1], ready=True)
    ended = SimpleNamespace(process=SimpleNamespace(exitcode=143, pid=12), task=None, ran=[0], ready=True)
    failed = SimpleNamespace(process=SimpleNamespace(exitcode=1, pid=13), task=0, ran=[0], ready=False)
    msg = str(pool._died([killed, ended, failed], 2))
    assert msg == (
        "worker process 11 was killed by signal SIGKILL (out of memory?) while running S3 acting1; worker process 12 "
        "exited with status 143 (SIGTERM) between tasks; worker process 13 exited with status 1 while starting (see "
        "the messages above): the run was stopped with 2 task(s) unfinished"
    )


# --- the pool's events and results in one process (workers=1) -------------------------------------


def test_run_tasks_in_process_emits_per_task():
    got: list[tuple] = []

    def job(task, emit):  # workers=1 runs in this process, so a local function is fine
        emit("start", task)
        emit("end", task * 10)
        return task + 100

    run_tasks(job, [1, 2], workers=1, on_event=lambda t, k, p: got.append((t, k, p)),
              on_result=lambda t, r: got.append((t, "result", r)))  # fmt: skip
    assert got == [(1, "start", 1), (1, "end", 10), (1, "result", 101),
                   (2, "start", 2), (2, "end", 20), (2, "result", 102)]  # fmt: skip
