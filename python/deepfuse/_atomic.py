"""Durable atomic file writes, owner-tagged temporary names and advisory file locks.

A write goes to a hidden temporary file in the destination folder, is fsynced, renamed over the
final name with ``os.replace`` and the folder is fsynced: a killed or failing writer never
leaves a half-written file under the final name, and the temporary file is removed on any
exception (Ctrl-C included).

Temporary names carry their owner (``.name.tmp-<host>-<pid>-<random>.tmp``) so that cleanup can
tell the temporaries of a killed run (:func:`stale_temps`) from those of a live process, which
are never removed.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import socket
import stat
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

__all__ = [
    "TMP_MARK",
    "check_target",
    "check_folder_target",
    "check_writable",
    "probe_write",
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_write_json",
    "temp_name",
    "temp_owner",
    "temps_of",
    "stale_temps",
    "pid_alive",
    "fsync_dir",
    "file_lock",
    "is_disk_full",
]

#: Marker between a final name and the owner tag of its temporaries.
TMP_MARK = ".tmp-"
#: errno values that mean "no room to write": disk full, quota, file size limit.
_NO_SPACE = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG}
#: how the HDF5 library words them (h5py raises RuntimeError or OSError with this text)
_NO_SPACE_TEXT = ("no space left", "file too large", "disk quota", *(f"errno = {e}," for e in sorted(_NO_SPACE)))


def _host() -> str:
    return socket.gethostname().replace("-", "_")


def temp_name(path: str | os.PathLike) -> Path:
    """A unique hidden temporary name beside ``path``: ``.name.tmp-<host>-<pid>-<random>.tmp``."""
    path = Path(path)
    return path.with_name(f".{path.name}{TMP_MARK}{_host()}-{os.getpid()}-{uuid.uuid4().hex[:8]}.tmp")


def temp_owner(name: str) -> tuple[str, int] | None:
    """(host, pid) of a temporary name made by :func:`temp_name`, None for other names."""
    _, mark, tag = name.rpartition(TMP_MARK)
    if not mark:
        return None
    parts = tag.split("-")
    if len(parts) < 2 or not parts[1].isdigit():
        return None
    return parts[0], int(parts[1])


def pid_alive(pid: int) -> bool:
    """Whether a process with this id exists on this machine."""
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def temps_of(final: str | os.PathLike) -> list[Path]:
    """Existing temporaries of ``final`` made by any process (see :func:`temp_name`)."""
    final = Path(final)
    if not final.parent.is_dir():
        return []
    prefix = f".{final.name}{TMP_MARK}"
    with os.scandir(final.parent) as it:
        return [final.parent / e.name for e in it if e.name.startswith(prefix)]


def stale_temps(folder: str | os.PathLike, prefix: str = ".") -> list[Path]:
    """Temporaries in ``folder`` whose names start with ``prefix`` and whose owner process is
    gone (same host, pid not alive). Temporaries of live processes, or of other hosts (which
    this machine cannot check), are never listed."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    out = []
    host = _host()
    with os.scandir(folder) as it:
        for e in it:
            owner = temp_owner(e.name) if e.name.startswith(prefix) else None
            if owner is not None and owner[0] == host and not pid_alive(owner[1]):
                out.append(folder / e.name)
    return out


def _fsync_file(path: str | os.PathLike) -> None:
    """fsync a file or folder by path (errors propagate)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(folder: str | os.PathLike) -> None:
    """fsync a folder so that a rename in it survives a power cut (best effort)."""
    with contextlib.suppress(OSError):
        _fsync_file(folder)


def is_disk_full(exc: BaseException) -> bool:
    """Whether an exception (or one it was raised from) says the disk or a size limit is full."""
    seen = 0
    cur: BaseException | None = exc
    while cur is not None and seen < 8:
        if isinstance(cur, OSError) and cur.errno in _NO_SPACE:
            return True
        text = str(cur).lower()
        if any(m in text for m in _NO_SPACE_TEXT):
            return True
        cur = cur.__cause__ or cur.__context__
        seen += 1
    return False


def probe_write(folder: str | os.PathLike[str], name: str = "") -> None:
    """Create and at once remove an empty hidden file (``.<name>.<random>.check``) in the existing
    ``folder``; the :class:`OSError` of creating it (permission denied, a read-only file system,
    no space, a missing folder) propagates. The one "can a file be made here" test of the
    up-front output checks (:func:`check_writable`, behind :func:`check_target` and
    :func:`check_folder_target` with ``writable=True``; ``deepfuse convert --report``)."""
    import tempfile

    with tempfile.NamedTemporaryFile(dir=folder, prefix=f".{name}.", suffix=".check"):
        pass


def check_writable(path: str | os.PathLike, what: str = "path") -> Path:
    """``Path(path)`` if a file can be made at or below it: the nearest existing folder at or above
    ``path`` (``"."`` when none is) takes a probe file (:func:`probe_write`, made and removed at
    once). Else :class:`~deepfuse.errors.OutputPathError` ``"<what>: X cannot be written (<reason>
    in FOLDER)"`` (permission denied, a read-only file system, no space). Looks at nothing else:
    :func:`check_target` and :func:`check_folder_target` check the kind of entry first."""
    from .errors import OutputPathError

    p = Path(path)
    folder = next((q for q in (p, *p.parents) if q.is_dir()), Path("."))
    try:
        probe_write(folder, p.name)
    except OSError as exc:
        raise OutputPathError(f"{what}: {p} cannot be written ({exc.strerror or exc} in {folder})") from exc
    return p


#: what an existing entry is, by its ``stat.S_IFMT`` bits, for the entries a rename must not replace
_SPECIAL_KINDS = {
    stat.S_IFCHR: "a character device",
    stat.S_IFBLK: "a block device",
    stat.S_IFIFO: "a FIFO (named pipe)",
    stat.S_IFSOCK: "a socket",
}


def _special_file_error(path: Path, what: str | None) -> Exception | None:
    """The :class:`~deepfuse.errors.OutputPathError` for an existing ``path`` that is not a regular
    file nor a folder (a device, a FIFO, a socket; through symbolic links, which are followed):
    the atomic writers rename a new file onto the path, which would replace the special file
    (``--manifest /dev/null`` made /dev/null a regular file). None for a missing path (a dangling
    link included), a regular file or a folder. ``what`` prefixes the message when given."""
    from .errors import OutputPathError

    try:
        mode = os.stat(path).st_mode
    except (OSError, ValueError):  # missing, a dangling link, a link loop: nothing to replace
        return None
    if stat.S_ISREG(mode) or stat.S_ISDIR(mode):
        return None
    kind = _SPECIAL_KINDS.get(stat.S_IFMT(mode), "a special file")
    name = str(path)
    if path.is_symlink():
        name += f" (a link to {path.resolve()})"
    head = f"{what}: " if what else ""
    return OutputPathError(
        f"{head}{name} is {kind}, not a regular file: outputs are written to a temporary file and renamed "
        "onto the path, which would replace it"
    )


def check_target(path: str | os.PathLike, what: str = "path", *, writable: bool = False) -> Path:
    """``Path(path)`` if a file can be written there; else :class:`~deepfuse.errors.OutputPathError`
    ``"<what>: X is a folder, not a file"`` (or ``"X is a file, not a folder"`` for a parent), or
    ``"<what>: X is a character device, not a regular file: ..."`` for an existing X that is a
    device, a FIFO or a socket, or a symbolic link to one (the writers rename a new file onto X,
    which would replace it). For checks before any work, so that the error never names a
    temporary file. An X that is a symbolic link to a regular file is accepted: the rename
    replaces the link with the new file and leaves the file it pointed to as it was.

    Missing parent folders are fine (the atomic writers create them). ``writable=True`` also
    makes a probe file in the nearest existing folder at or above the parent
    (:func:`check_writable`): ``"<what>: X cannot be written (<reason> in FOLDER)"`` when it fails.
    An OutputPathError is an :class:`~deepfuse.errors.ArgumentError` and an ``OSError``: the
    command line exits 1 for it (:func:`deepfuse.cli.exit_status`). A value that is not a path
    (None, a number, bytes) is a :class:`~deepfuse.errors.DTypeError` and a NUL character an
    ArgumentError (exit 2: wrong on any machine), both naming ``what``, as is an empty path."""
    from ._validate import as_path
    from .errors import ArgumentError, OutputPathError

    p = as_path(path, what)
    if not os.fspath(path):  # Path("") is the current folder
        raise ArgumentError(f"{what}: expected a file, got an empty path")
    if p.is_dir():
        raise OutputPathError(f"{what}: {p} is a folder, not a file")
    special = _special_file_error(p, what)
    if special is not None:
        raise special
    for q in p.parents:
        if q.exists() and not q.is_dir():
            raise OutputPathError(f"{what}: {q} is a file, not a folder")
    if writable:
        check_writable(p, what)
    return p


def check_folder_target(path: str | os.PathLike, what: str = "path", *, writable: bool = False) -> Path:
    """``Path(path)`` if a folder can be written there (an existing folder, or one that can be
    made); else :class:`~deepfuse.errors.OutputPathError` ``"<what>: X is a file, not a folder"``,
    X being ``path`` itself or the parent that is a file. ``writable=True`` also probes the
    nearest existing folder at or above ``path`` (:func:`check_writable`). Writes nothing that
    stays; the command line exits 1 for the error, as for :func:`check_target`. An empty path
    (which would mean the current folder) is an :class:`~deepfuse.errors.ArgumentError` (exit 2)."""
    from ._validate import as_path
    from .errors import ArgumentError, OutputPathError

    p = as_path(path, what, "folder")
    if not os.fspath(path):  # Path("") is the current folder: an unset variable, not a choice
        raise ArgumentError(f"{what}: expected a folder, got an empty path")
    for q in (p, *p.parents):
        if q.exists() and not q.is_dir():
            raise OutputPathError(f"{what}: {q} is a file, not a folder")
    if writable:
        check_writable(p, what)
    return p


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, fsync: bool = True) -> Iterator[Path]:
    """Yield a temporary path to write to; on success it is synced and renamed over ``path``.

    For writers that want a file name (``torch.save``, ``safetensors.save_file``, h5py).
    A ``path`` that is a folder raises :class:`IsADirectoryError` naming it before the
    temporary file is made (the rename would fail, naming the temporary file). A ``path`` that is
    a device, a FIFO or a socket (or a symbolic link to one) raises
    :class:`~deepfuse.errors.OutputPathError` ``"X is a character device, not a regular file:
    ..."``, before the temporary file is made and again before the rename (the rename would
    replace it with a regular file); the temporary file is then removed. A symbolic link to a
    regular file is replaced by the new file (the file it pointed to is left as it was).
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(errno.EISDIR, os.strerror(errno.EISDIR), str(path))
    special = _special_file_error(path, None)
    if special is not None:
        raise special
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_name(path)
    try:
        yield tmp
        if fsync:
            _fsync_file(tmp)
        special = _special_file_error(path, None)  # made while the writer wrote
        if special is not None:
            raise special
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    if fsync:
        fsync_dir(path.parent)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically and durably; returns the path."""
    with atomic_path(path) as tmp:
        with open(tmp, "xb") as fh:
            fh.write(data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike, text: str, *, encoding: str = "utf-8") -> Path:
    """Write ``text`` atomically (newlines written as ``\\n`` on every platform)."""
    return atomic_write_bytes(path, text.encode(encoding))


def atomic_write_json(path: str | os.PathLike, obj: Any, **dumps: Any) -> Path:
    """Write ``obj`` as JSON (``json.dumps(obj, **dumps)`` plus a final newline) atomically.

    The text is built before the file is created, so an unserialisable object leaves nothing."""
    return atomic_write_text(path, json.dumps(obj, **dumps) + "\n")


@contextlib.contextmanager
def file_lock(
    path: str | os.PathLike,
    *,
    shared: bool = False,
    blocking: bool = True,
    on_wait: Callable[[str], None] | None = None,
) -> Iterator[bool]:
    """Hold an advisory ``flock`` on ``path`` (created if needed) for the ``with`` block.

    The holder's pid is written into an exclusively locked file for the waiting message.
    blocking=False: yields False at once when the lock is held elsewhere (nothing is locked);
    otherwise, when the lock is busy, ``on_wait(holder)`` is called once and the call waits.
    Yields True while the lock is held. Where flock is unavailable (some network file
    systems) the block runs unlocked. OSError from creating the file propagates.
    """
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            import fcntl
        except ImportError:  # pragma: no cover - Windows
            yield True
            return
        mode = fcntl.LOCK_SH if shared else fcntl.LOCK_EX
        try:
            fcntl.flock(fd, mode | fcntl.LOCK_NB)
        except BlockingIOError:
            if not blocking:
                yield False
                return
            if on_wait is not None:
                with contextlib.suppress(OSError):
                    on_wait(os.pread(fd, 64, 0).decode(errors="replace").strip() or "another process")
            fcntl.flock(fd, mode)
        except OSError as exc:  # pragma: no cover - no flock on this file system
            if exc.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.EINVAL):
                raise
        if not shared:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)
                os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()}\n".encode(), 0)
        yield True
    finally:
        os.close(fd)


def keyed_folder(path: str | os.PathLike, key: str) -> Path:
    """``path`` created, and cleared first when it was made with another settings ``key`` (kept in
    ``path/settings_key.txt``): a resumable step (a training run of the demo or the reproduction)
    continues only what was started with the same settings."""
    import shutil

    path = Path(path)
    kfile = path / "settings_key.txt"
    if path.exists() and (not kfile.is_file() or kfile.read_text().strip() != key):
        shutil.rmtree(path)
    path.mkdir(parents=True, exist_ok=True)
    if not kfile.is_file():
        atomic_write_text(kfile, key + "\n")
    return path
