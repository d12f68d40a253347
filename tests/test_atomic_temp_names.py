"""deepfuse._atomic: owner-tagged temporary names and the up-front output
checks, on hand-made file trees."""

from __future__ import annotations

import errno
import os
import socket

import pytest

from deepfuse._atomic import (
    atomic_write_json,
    file_lock,
    is_disk_full,
    pid_alive,
    stale_temps,
    temp_name,
    temp_owner,
    temps_of,
)


def test_temp_owner_reads_host_and_pid_and_ignores_other_names():
    """``.name.tmp-<host>-<pid>-<random>.tmp`` gives ``(host, pid)``; a name whose pid field is no
    number (another program's ``.tmp-`` file) is None, never a crash, and so is skipped by
    :func:`stale_temps` (which must not fail on a folder holding such a file)."""
    assert temp_owner(".a.json.tmp-myhost-4242-ab12cd34.tmp") == ("myhost", 4242)
    assert temp_owner(".a.json.tmp-myhost-notapid-ab12cd34.tmp") is None
    assert temp_owner("a.json") is None
    mine = temp_name("/x/a.json").name
    assert temp_owner(mine)[1] == os.getpid()


def test_stale_temps_skips_foreign_tmp_names(tmp_path):
    """A folder holding a ``.tmp-`` file not made by :func:`temp_name` lists no stale temporary
    (and raises nothing)."""
    (tmp_path / ".a.json.tmp-host-notapid-1.tmp").write_text("")
    assert stale_temps(tmp_path) == []


def test_temps_of_lists_only_the_temporaries_of_that_name(tmp_path):
    """The temporaries of ``a`` are ``.a.tmp-...``: those of ``a.json`` or ``ab`` (whose names also
    start with ``.a``) belong to other files and are not listed."""
    names = [".a.tmp-h-1-x.tmp", ".a.json.tmp-h-1-x.tmp", ".ab.tmp-h-1-x.tmp", "a"]
    for n in names:
        (tmp_path / n).write_text("")
    assert temps_of(tmp_path / "a") == [tmp_path / ".a.tmp-h-1-x.tmp"]


def _raised(make):
    try:
        make()
    except BaseException as exc:  # noqa: BLE001 - the exception is the value under test
        return exc
    raise AssertionError("nothing raised")


def test_is_disk_full_follows_the_implicit_context_too():
    """A "disk full" OSError that was being handled when another error was raised (``__context__``,
    no ``raise ... from``) still makes the later error a disk-full one; an unrelated chain does not."""

    def inner():
        try:
            raise OSError(errno.ENOSPC, "write failed")
        except OSError:
            raise RuntimeError("could not save the shard")  # noqa: B904 - implicit context on purpose

    exc = _raised(inner)
    assert exc.__cause__ is None and isinstance(exc.__context__, OSError)
    assert is_disk_full(exc)
    assert not is_disk_full(RuntimeError("could not save the shard"))


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EDQUOT, errno.EFBIG])
def test_is_disk_full_by_errno_alone(code):
    """ENOSPC, EDQUOT (quota) and EFBIG (file size limit) are disk-full errors by their errno,
    whatever the message says ("write failed" names none of them)."""
    assert is_disk_full(OSError(code, "write failed"))
    assert not is_disk_full(OSError(errno.EACCES, "write failed"))


def test_atomic_write_json_ends_with_a_newline(tmp_path):
    """The JSON text is ``json.dumps(obj, **dumps)`` plus one final newline (a text file ends with
    one; ``cat`` and diffs show it cleanly), with the keyword arguments passed through."""
    p = atomic_write_json(tmp_path / "sub" / "x.json", {"b": 1, "a": [1, 2]}, sort_keys=True)
    assert p.read_bytes() == b'{"a": [1, 2], "b": 1}\n'
    assert temps_of(p) == []


def test_an_exclusive_lock_names_its_holder_and_a_shared_one_writes_nothing(tmp_path):
    """While an exclusive :func:`file_lock` is held the lock file reads ``pid <pid> on <host>``
    (what a waiting process shows), a second non-blocking try gets False; a shared lock leaves the
    file's text as it was."""
    p = tmp_path / "run.lock"
    with file_lock(p) as held:
        assert held is True
        assert p.read_text() == f"pid {os.getpid()} on {socket.gethostname()}\n"
        with file_lock(p, blocking=False) as again:  # a second open file: flock conflicts with it
            assert again is False
    p.write_text("previous text\n")
    with file_lock(p, shared=True) as held:
        assert held is True
        assert p.read_text() == "previous text\n"


def test_pid_alive_takes_a_process_of_another_user_for_alive(monkeypatch):
    """``kill(pid, 0)`` failing with EPERM means the process exists but belongs to another user:
    alive, so its temporaries are never removed as stale; ESRCH (no such process) is dead."""
    import deepfuse._atomic as atomic

    def kill(pid, sig, exc):
        raise exc

    monkeypatch.setattr(atomic.os, "kill", lambda pid, sig: kill(pid, sig, PermissionError(errno.EPERM, "no")))
    assert pid_alive(12345) is True
    monkeypatch.setattr(atomic.os, "kill", lambda pid, sig: kill(pid, sig, ProcessLookupError(errno.ESRCH, "no")))
    assert pid_alive(12345) is False
