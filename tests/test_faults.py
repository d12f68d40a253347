"""Fault injection for convert, doctor and the CLI: every probe of the reliability sweep ends in a
clean error naming the file or argument (exit status 1 or 2, never a traceback) or in a result
identical by checksum to an uninterrupted run.

A full disk is simulated without mounting anything: ``RLIMIT_FSIZE`` in a subprocess (writes past
the limit fail with EFBIG, as they fail with ENOSPC on a full disk), or a ``pwrite`` wrapper that
fails with ENOSPC after N bytes. A read-only folder is simulated by refusing writes under it with
EROFS (what a read-only mount returns; permission bits do not stop root).
"""

from __future__ import annotations

import builtins
import errno
import json
import os
import resource
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from deepfuse._atomic import is_disk_full
from deepfuse.cli import main
from deepfuse.data import convert as cv
from deepfuse.data import shards as sh
from deepfuse.data.shards import MANIFEST_NAME, ShardDataset, ShardWriteError, shard_checksum
from deepfuse.errors import ArgumentError
from test_convert import SEQS, cfg, hidden, make_reference, make_root, sums

REPO = Path(__file__).resolve().parents[1]
SMALL = ["--frames-per-shard", "4", "--batch", "3", "--no-progress"]


def run_cli(*argv: str, preexec=None, timeout: float = 120) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1")
    return subprocess.run(
        [sys.executable, "-m", "deepfuse", *argv],
        cwd=REPO, capture_output=True, text=True, timeout=timeout, env=env, preexec_fn=preexec,
    )  # fmt: skip


def clean_error(p: subprocess.CompletedProcess | str, code: int, *needles: str) -> str:
    """The one-line error of a failed command: exit status ``code``, no traceback, names ``needles``."""
    err = p if isinstance(p, str) else p.stderr
    if not isinstance(p, str):
        assert p.returncode == code, (p.returncode, p.stderr)
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if "error" in ln.lower()]
    assert lines, err
    for n in needles:
        assert n in lines[-1], (n, lines[-1])
    return lines[-1]


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    return make_root(tmp_path_factory)


@pytest.fixture(scope="module")
def reference(root, tmp_path_factory) -> Path:
    """An uninterrupted conversion of subject 1 (the probes convert only S1 to stay fast)."""
    return make_reference(root, tmp_path_factory, subjects=1)


def only_complete_shards(out: Path) -> None:
    """Every shard file in OUT is listed and verifies; nothing half-written under a final name."""
    listed = sums(out) if (out / MANIFEST_NAME).exists() else {}
    assert sorted(p.name for p in out.glob("*.h5")) == sorted(listed)
    for name, sha in listed.items():
        assert shard_checksum(out / name) == sha
    assert hidden(out) == []


@pytest.fixture
def read_only(monkeypatch):
    """``read_only(folder)``: writes under ``folder`` fail with EROFS (Python-level opens)."""
    real_open, real_os_open, real_mkdir = builtins.open, os.open, os.mkdir

    def install(folder: Path) -> None:
        folder = Path(folder).resolve()

        def under(p) -> bool:
            try:
                return Path(os.fspath(p)).resolve().is_relative_to(folder)
            except TypeError:  # a file descriptor
                return False

        def deny(p):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), os.fspath(p))

        def guarded_open(file, mode="r", *a, **kw):
            if any(c in mode for c in "wxa+") and under(file):
                deny(file)
            return real_open(file, mode, *a, **kw)

        def guarded_os_open(path, flags, *a, **kw):
            if flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT) and under(path):
                deny(path)
            return real_os_open(path, flags, *a, **kw)

        def guarded_mkdir(path, *a, **kw):
            if under(path):
                deny(path)
            return real_mkdir(path, *a, **kw)

        monkeypatch.setattr(builtins, "open", guarded_open)
        monkeypatch.setattr(os, "open", guarded_os_open)
        monkeypatch.setattr(os, "mkdir", guarded_mkdir)

    return install


# --- issue item 1: a full disk --------------------------------------------------------------------
def _fsize_limit(nbytes: int):
    def limit() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # fail the write (EFBIG) instead of killing
        resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, nbytes))

    return limit


def test_full_disk_is_a_clean_error_and_the_rerun_completes(root, reference, tmp_path):
    out = tmp_path / "full"
    # the limit lets the manifest through but not a shard (~50-150 kB here)
    p = run_cli("convert", str(root), str(out), "--subjects", "1", *SMALL, preexec=_fsize_limit(40_000))
    line = clean_error(p, 1, "no space left", ".h5")
    assert str(out) in line
    assert not out.exists()  # no shard fitted: the run leaves no OUT behind
    # room again: the rerun gives exactly the shards of an uninterrupted run
    assert main(["convert", str(root), str(out), "--subjects", "1", *SMALL]) == 0
    assert sums(out) == sums(reference)
    only_complete_shards(out)


def test_enospc_after_n_bytes_leaves_only_complete_shards(root, reference, tmp_path, monkeypatch):
    """A writer that fails with ENOSPC after 300 kB: two shards fit, the third does not."""
    real = os.pwrite
    budget = {"left": 300_000}

    def pwrite(fd, data, offset):
        n = len(data)
        if budget["left"] < n:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        budget["left"] -= n
        return real(fd, data, offset)

    monkeypatch.setattr(sh.os, "pwrite", pwrite)
    out = tmp_path / "enospc"
    with pytest.raises(ShardWriteError, match="no space left") as ei:
        cv.convert(root, out, cfg(), subjects=1, progress=False)
    assert ei.value.errno == errno.ENOSPC and ei.value.filename.endswith(".h5")
    assert 1 <= len(sums(out)) < len(sums(reference))  # some shards were committed before
    only_complete_shards(out)
    monkeypatch.setattr(sh.os, "pwrite", real)
    cv.convert(root, out, cfg(), subjects=1, progress=False)
    assert sums(out) == sums(reference)


def test_writer_failing_at_close_never_closes_twice(tmp_path, monkeypatch):
    """commit(): a failure while closing must not leave the h5py handle set for abort()."""
    import numpy as np

    from deepfuse.packed import pack_matte

    w = sh.ShardWriter(tmp_path / "a.h5", 1, 1, {"x": 1}, with_joint_quats=False)
    row = {
        name: np.zeros((1,) + shape[1:], dt) for name, (shape, dt) in w.specs.items() if name not in sh._MATTE_ARRAYS
    }
    w.write(mattes=[[pack_matte(np.eye(16, dtype=bool))]], **row)
    calls = []
    real_close = w._f.close

    def failing_close():
        calls.append(1)
        real_close()
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(w._f, "close", failing_close)
    with pytest.raises(ShardWriteError, match="a.h5: cannot write: no space left"):
        w.commit()
    w.abort()
    assert calls == [1] and w._f is None
    assert list(tmp_path.iterdir()) == []


# --- item 6: two converts on one output folder ----------------------------------------------------
def test_two_converts_on_one_folder_both_succeed(root, reference, tmp_path):
    out = tmp_path / "both"
    script = textwrap.dedent(
        f"""
        import time
        from deepfuse.data import convert as cv
        cv._after_batch_hook = lambda name, rows: time.sleep(0.2)   # keep the two runs overlapping
        cv.convert({str(root)!r}, {str(out)!r}, cv.ConvertConfig(frames_per_shard=4, batch=3), subjects=1,
                   progress=False)
        """
    )
    procs = [
        subprocess.Popen([sys.executable, "-c", script], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for _ in range(2)
    ]  # fmt: skip
    results = [p.communicate(timeout=180) for p in procs]
    for p, (_, err) in zip(procs, results):
        assert p.returncode == 0, err
    assert any("waiting for it" in err for _, err in results)  # one run waited for the other
    assert sums(out) == sums(reference)
    only_complete_shards(out)


def test_temporaries_of_live_processes_are_kept(root, tmp_path):
    out = tmp_path / "tmps"
    out.mkdir()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    host = socket.gethostname().replace("-", "_")  # the owner tag of deepfuse._atomic.temp_name
    live_tmp = out / f".S1_walking2_0000.h5.tmp-{host}-{os.getpid()}-00000000.tmp"
    dead_tmp = out / f".S1_walking2_0001.h5.tmp-{host}-{int(dead.stdout)}-00000000.tmp"
    live_tmp.write_bytes(b"being written")
    dead_tmp.write_bytes(b"left by a killed run")
    cv.convert(root, out, cfg(center="gt"), subjects=1, sequences="walking2", progress=False)
    assert live_tmp.exists() and not dead_tmp.exists()


# --- item 7: unusable OUT and bad option values ---------------------------------------------------
def test_out_is_a_file_or_under_a_file(root, tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("not a folder")
    assert main(["convert", str(root), str(f), *SMALL]) == 1
    clean_error(capsys.readouterr().err, 1, str(f), "not a folder")
    assert main(["convert", str(root), str(f / "sub" / "out"), *SMALL]) == 1
    clean_error(capsys.readouterr().err, 1, str(f), "is a file")
    assert f.read_text() == "not a folder"


def test_out_on_a_read_only_folder(root, tmp_path, capsys, read_only):
    ro = tmp_path / "ro"
    ro.mkdir()
    read_only(ro)
    assert main(["convert", str(root), str(ro / "out"), *SMALL]) == 1
    clean_error(capsys.readouterr().err, 1, str(ro / "out"), "cannot be")
    assert list(ro.iterdir()) == []


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--compression-level", "99"], "--compression-level"),
        (["--cameras", "1,1"], "listed twice"),
        (["--cameras", "0"], "--cameras"),
        (["--subjects", "x"], "--subjects"),
        (["--shard", "3/2"], "--shard"),
        (["--center", "middle"], "--center"),
        (["--batch", "0"], "--batch"),
    ],
)
def test_bad_convert_options_are_usage_errors(root, tmp_path, args, needle):
    p = run_cli("convert", str(root), str(tmp_path / "o"), *SMALL, *args)
    assert p.returncode == 2 and "Traceback" not in p.stderr and needle in p.stderr, p.stderr
    assert not (tmp_path / "o").exists()


def test_bad_config_values_are_rejected_by_the_api():
    with pytest.raises(ArgumentError, match="compression_level"):
        cv.ConvertConfig(compression_level=99).validate()
    with pytest.raises(ArgumentError, match="camera 1 given twice"):
        cv.ConvertConfig(cameras=(1, 1)).validate()


@pytest.mark.parametrize("subset", ["x=", "=1,2", "x=1,1", "x=a"])
def test_bad_camera_subset_is_a_usage_error(tmp_path, subset):
    p = run_cli("evaluate", str(tmp_path / "w.safetensors"), str(tmp_path), "--camera-subset", subset)
    assert p.returncode == 2 and "--camera-subset" in p.stderr and "Traceback" not in p.stderr, p.stderr


# --- item 8: leftovers of a failed run, doctor's manifest, damaged videos -----------------------
def test_failed_run_without_shards_does_not_block_the_corrected_rerun(root, tmp_path, monkeypatch):
    out = tmp_path / "retry"

    def boom(name, rows):
        raise KeyboardInterrupt

    monkeypatch.setattr(cv, "_after_batch_hook", boom)
    with pytest.raises(KeyboardInterrupt):
        cv.convert(root, out, cfg(), subjects=1, sequences="walking2", progress=False)
    assert not out.exists()  # interrupted before its first shard: nothing is left
    monkeypatch.setattr(cv, "_after_batch_hook", None)
    rep = cv.convert(root, out, cfg(center="gt"), subjects=1, sequences="walking2", progress=False)
    assert rep["converted_frames"] == rep["frames"] > 0
    assert ShardDataset(out).center_mode == "gt"
    # a folder that holds shards of another configuration is still protected
    with pytest.raises(cv.ConvertError, match="another configuration"):
        cv.convert(root, out, cfg(), subjects=1, sequences="walking2", progress=False)


def test_doctor_on_a_read_only_root_writes_nothing_elsewhere(root, tmp_path, monkeypatch, capsys, read_only):
    ro = tmp_path / "ro_root"
    shutil.copytree(root, ro)
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    read_only(ro)
    assert (
        main(["doctor", str(ro), "--no-mattes"]) == 1
    )  # the file system refuses: the command failed (exit 1), not a bad option value
    err = capsys.readouterr().err
    assert str(ro / "doctor_manifest.json") in err and "--manifest" in err and "Traceback" not in err
    assert list(cwd.iterdir()) == []
    # where asked, it is written
    assert main(["doctor", str(ro), "--no-mattes", "--manifest", str(cwd / "m.json")]) in (0, 1)
    assert json.loads((cwd / "m.json").read_text())["format"] == "deepfuse-doctor-manifest"


def test_damaged_mp4_is_named_by_convert_and_doctor(root, tmp_path, capsys):
    bad = tmp_path / "bad"
    shutil.copytree(root, bad)
    video = next((bad / "mattes" / "S1" / "walking2").glob("*cam3.mp4"))
    data = bytearray(video.read_bytes())
    start = data.find(b"mdat") + 64
    data[start : start + 4096] = bytes(len(data[start : start + 4096]))  # 4 kB of the frames zeroed
    video.write_bytes(bytes(data))
    out = tmp_path / "o"
    assert main(["convert", str(bad), str(out), "--subjects", "1", "--sequences", "walking2", *SMALL]) == 1
    clean_error(capsys.readouterr().err, 1, video.name)
    assert not out.exists()  # the only sequence failed: no shard, no OUT
    assert main(["doctor", str(bad), "--sequences", "walking2", "--subjects", "1", "--manifest", "-"]) == 1
    assert video.name in capsys.readouterr().out


def test_ctrl_c_exits_130_and_leaves_no_partial_shard(root, tmp_path, monkeypatch, capsys):
    calls = []

    def hook(name, rows):
        calls.append(name)
        if len(calls) == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(cv, "_after_batch_hook", hook)
    out = tmp_path / "ctrlc"
    assert main(["convert", str(root), str(out), "--sequences", SEQS[1], *SMALL]) == 130
    assert "interrupted" in capsys.readouterr().err
    assert not out.exists()  # interrupted inside the first shard: nothing is left


def test_overwrite_refuses_while_another_run_is_live(root, tmp_path):
    import fcntl

    out = tmp_path / "ow"
    cv.convert(root, out, cfg(center="gt"), subjects=1, sequences="walking2", progress=False)
    before = sums(out)
    fd = os.open(out / cv.RUN_LOCK, os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_SH)  # as a live convert holds it
        with pytest.raises(cv.ConvertError, match="another deepfuse convert is running"):
            cv.convert(root, out, cfg(), subjects=1, sequences="walking2", progress=False, overwrite=True)
        assert sums(out) == before  # nothing was deleted
    finally:
        os.close(fd)
    rep = cv.convert(root, out, cfg(), subjects=1, sequences="walking2", progress=False, overwrite=True)
    assert rep["converted_frames"] == rep["frames"] > 0 and sums(out) != before


def test_damaged_mp4_names_the_file_and_the_frame(tmp_path):
    """A decoding error names the file and the frame being decoded (it said "frame -1", and a
    seek's decoding raised PyAV's bare InvalidDataError)."""
    import numpy as np

    from deepfuse.data.mattes import VideoMattes
    from deepfuse.errors import FormatError
    from deepfuse.synth.writers import MatteVideoWriter

    rng = np.random.default_rng(0)
    clean = tmp_path / "clean.mp4"
    w = MatteVideoWriter(clean, 96, 64)
    for i in range(40):
        m = np.zeros((64, 96), np.uint8)
        m[10:50, 20 + i : 40 + i] = 255
        m[rng.random(m.shape) < 0.05] ^= 255  # incompressible: the frames fill the file
        w.write(m)
    w.close()
    data = clean.read_bytes()
    for where in ("start", "middle"):
        bad = tmp_path / f"damaged_{where}.mp4"
        start = data.find(b"mdat") + 64 if where == "start" else len(data) // 2
        bad.write_bytes(data[:start] + bytes(4096) + data[start + 4096 :])
        v = VideoMattes(bad)
        with pytest.raises(FormatError) as seq:
            for i in range(v.num_frames):
                v.read(i)
        msg = str(seq.value)
        assert bad.name in msg and "frame -1" not in msg, msg
        failed = int(msg.split("cannot decode frame ")[1].split()[0])
        assert (failed == 0) if where == "start" else (0 < failed < 40), msg
        with pytest.raises(FormatError) as rnd:  # random access: the seek decodes through the damage
            VideoMattes(bad).read(39)
        assert bad.name in str(rnd.value) and "seeking to frame 39" in str(rnd.value), rnd.value


def test_a_bad_thread_variable_fails_before_anything_is_written(root, tmp_path, monkeypatch):
    monkeypatch.setenv("DEEPFUSE_NUM_THREADS", "abc")
    out = tmp_path / "o"
    with pytest.raises(ArgumentError, match="DEEPFUSE_NUM_THREADS"):
        cv.convert(root, out, cv.ConvertConfig(), subjects=[1], progress=False)
    assert not out.exists()


def test_keyed_folder_keeps_a_run_of_the_same_settings_and_clears_another(tmp_path):
    """The demo and the reproduction resume a training folder only when it was started with the
    same settings key; another key clears it first (training refuses to resume a changed config)."""
    from deepfuse._atomic import keyed_folder

    run = keyed_folder(tmp_path / "train_fusion", "key-a")
    (run / "checkpoints").mkdir()
    (run / "checkpoints" / "step_00000003.pt").write_bytes(b"x")
    assert keyed_folder(run, "key-a") == run and (run / "checkpoints" / "step_00000003.pt").is_file()
    keyed_folder(run, "key-b")
    assert sorted(p.name for p in run.iterdir()) == ["settings_key.txt"]
    assert (run / "settings_key.txt").read_text() == "key-b\n"
    old = tmp_path / "from_before"  # a folder without a key (an older version's run) is cleared
    old.mkdir()
    (old / "model.safetensors").write_bytes(b"x")
    keyed_folder(old, "key-a")
    assert sorted(p.name for p in old.iterdir()) == ["settings_key.txt"]


# --- a full disk behind a wrapped error: deepfuse._atomic.is_disk_full ----------------------------


def test_is_disk_full_follows_the_cause_chain():
    full = OSError(errno.ENOSPC, "No space left on device")
    try:
        try:
            raise full
        except OSError as exc:
            raise RuntimeError("writing shard 3 failed") from exc
    except RuntimeError as outer:
        assert is_disk_full(outer)
    assert not is_disk_full(RuntimeError("something else"))
    assert is_disk_full(ValueError("File too large"))  # errno-less text match
