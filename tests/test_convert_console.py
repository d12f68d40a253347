"""What ``deepfuse convert`` prints while its progress bar is drawn lands above the bar, each
line whole, never inside the bar's line: log records, prints and the unfinished lines of this
process (written through the bar), and what worker processes log or print (sent to the parent
and printed by it the same way). Also the helpers that name a sequence's shard files.

The console is a real terminal (a pty, for ``--workers 2``) or a fake one (a text stream that
says it is a terminal, for a conversion in this process); on both the bar is drawn with
``\\r`` and each message must start right after a ``\\r`` / ``\\n`` and end with its newline.
"""

from __future__ import annotations

import fcntl
import io
import logging
import os
import pty
import re
import select
import struct
import subprocess
import sys
import termios
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from deepfuse import synth
from deepfuse.data import convert as cv
from deepfuse.errors import ArgumentError

BAR = "frame/s"  # in every drawing of the bar (its rate)


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    """S1 acting1 and walking2, 8 frames each, their frame counts differing between the streams
    (the synthetic default), so that opening each sequence logs a warning."""
    r = tmp_path_factory.mktemp("tc_console")
    synth.generate(r, subjects=(1,), sequences=["walking2", "acting1"], frames=8, render_scale=0.125,
                   progress=False, seed=5)  # fmt: skip
    return r


class Terminal(io.StringIO):
    """A console that says it is a terminal (the bar is drawn on it)."""

    def isatty(self) -> bool:
        return True


def on_terminal(monkeypatch) -> Terminal:
    """A :class:`Terminal` that stands in for stdout and stderr, and the one logging handler,
    writing ``LEVEL name: message`` lines to it, until the test ends."""
    term = Terminal()
    for name in ("stdout", "stderr"):
        monkeypatch.setattr(sys, name, term)
    handler = logging.StreamHandler(term)
    handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    monkeypatch.setattr(logging.root, "handlers", [handler])
    return term


def assert_whole_lines(console: str, pattern: str) -> list[str]:
    """Every match of ``pattern`` (a message, up to the end of its line) starts a line of the
    console (after ``\\r`` or ``\\n``: not after the bar's text) and ends with a newline (the
    bar is not drawn over it); returns the messages."""
    found = []
    for m in re.finditer(pattern + r"[^\r\n]*", console):
        before = console[m.start() - 1] if m.start() else "\n"
        assert before in "\r\n", f"glued to what precedes it: {console[max(0, m.start() - 120) : m.end()]!r}"
        assert console.startswith(("\n", "\r\n"), m.end()), f"not ended by a newline: {console[m.start() :]!r}"
        assert BAR not in m.group(), m.group()
        found.append(m.group())
    return found


def run_on_pty(argv: list[str], timeout: float = 300.0) -> tuple[int, str]:
    """``python -m deepfuse ARGV`` with stdin, stdout and stderr on one 120-column pty: its exit
    status and everything it drew there."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 30, 120, 0, 0))
    proc = subprocess.Popen([sys.executable, "-m", "deepfuse", *argv], stdin=slave, stdout=slave, stderr=slave)
    os.close(slave)
    raw, deadline = b"", time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            if not select.select([master], [], [], 1.0)[0]:
                continue
            try:
                chunk = os.read(master, 65536)
            except OSError:  # EIO: every process holding the pty has ended
                break
            if not chunk:
                break
            raw += chunk
    finally:
        os.close(master)
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=60)
    return proc.returncode, raw.decode(errors="replace")


# --- worker processes -------------------------------------------------------------------------
def test_what_workers_log_is_printed_above_the_bar(root, tmp_path):
    """``--workers 2`` on a terminal: the sequences' warnings (logged in the workers: each
    sequence's frame-count mismatch, and the unreadable file in place of its first shard) are
    printed by the parent above the bar, each line whole."""
    out = tmp_path / "out"
    out.mkdir()
    for seq in ("acting1", "walking2"):
        (out / f"S1_{seq}_0000.h5").write_bytes(b"not a shard")  # found and converted again, with a warning
    rc, console = run_on_pty(["convert", str(root), str(out), "--center", "gt", "--frames-per-shard", "4",
                              "--workers", "2", "--threads", "1"])  # fmt: skip
    assert rc == 0, console
    assert BAR in console, console  # the bar was drawn
    warnings = assert_whole_lines(console, r"WARNING deepfuse\.")
    redone = [w for w in warnings if "existing shard does not match the manifest" in w]
    assert sorted(redone) == sorted(
        f"WARNING deepfuse.data.convert: {out / f'S1_{seq}_0000.h5'}: existing shard does not match the manifest; "
        "converting it again"
        for seq in ("acting1", "walking2")
    ), console
    assert sum("frame counts differ" in w for w in warnings) == 2, console
    assert "2 sequences (2 converted, 0 already done, 0 failed)" in console, console


def test_a_workers_records_and_lines_reach_the_parent(tmp_path, monkeypatch):
    """The worker side (:func:`_console_to_parent`) turns log records and printed lines into
    events, and restores the process's handlers and streams; the parent's recorder hands the
    records to its own loggers (at their levels) and prints the lines, whole, above its bar."""
    events: list[tuple] = []
    handlers, stdout, stderr = logging.root.handlers, sys.stdout, sys.stderr
    with cv._console_to_parent(lambda kind, payload: events.append((kind, payload))):
        logging.getLogger("deepfuse.data.convert").warning("sequence %s: %d frames", "S1 acting1", 8)
        print("one\ntwo", file=sys.stderr)
        sys.stdout.write("unfinished")
        assert logging.root.handlers != handlers and sys.stderr is not stderr
    assert logging.root.handlers == handlers and sys.stdout is stdout and sys.stderr is stderr
    assert events[0][0] == "log" and {k for k, _ in events[1:]} == {"output"}, events
    record = events[0][1]
    assert (record["name"], record["levelname"], record["msg"]) == (
        "deepfuse.data.convert", "WARNING", "sequence S1 acting1: 8 frames")  # fmt: skip
    outputs = [payload for _, payload in events[1:]]
    assert all(text.endswith("\n") for _, text in outputs), outputs  # whole lines only
    assert "".join(text for stream, text in outputs if stream == "stderr") == "one\ntwo\n"
    assert outputs[-1] == ("stdout", "unfinished\n")  # the unfinished line, ended on the way out

    term = on_terminal(monkeypatch)
    rec = cv._Recorder(SimpleNamespace(pairs=[(1, "acting1")], out=tmp_path), lambda m: m, True, False)
    rec.event(None, "planned", 8)
    for kind, payload in events:
        rec.event(None, kind, payload)
    logger = logging.getLogger("deepfuse.data.convert")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        rec.event(None, "log", dict(record, msg="below the level"))  # the parent's level applies
    finally:
        logger.setLevel(level)
    rec.close()
    console = term.getvalue()
    assert sys.stderr is term and BAR in console, console
    assert assert_whole_lines(console, "WARNING ") == ["WARNING deepfuse.data.convert: sequence S1 acting1: 8 frames"]
    assert [assert_whole_lines(console, w) for w in ("one", "two", "unfinished")] == [["one"], ["two"], ["unfinished"]]
    assert "below the level" not in console


# --- this process ---------------------------------------------------------------------------------
def test_what_a_run_in_this_process_prints_goes_above_the_bar(root, tmp_path, monkeypatch):
    """One worker (the conversion in this process), stdout and stderr on one terminal: prints
    to either, a line written in two pieces, and log records, made while the bar is drawn, each
    land on a line of their own above it; the streams are restored afterwards."""
    term = on_terminal(monkeypatch)

    def hook(name: str, rows: int) -> None:
        print(f"printed at {name}")
        print(f"to stderr at {name}", file=sys.stderr)
        sys.stderr.write("in two pieces, ")
        sys.stderr.write(f"ended at {name}\n")
        cv.log.warning("logged at %s", name)

    monkeypatch.setattr(cv, "_after_batch_hook", hook)
    cfg = cv.ConvertConfig(frames_per_shard=4, batch=4, center="gt")
    rep = cv.convert(root, tmp_path / "o", cfg, sequences="acting1", progress=True)
    assert sys.stdout is term and sys.stderr is term
    assert rep["converted_frames"] == 8
    console = term.getvalue()
    assert BAR in console, console
    shards = ["S1_acting1_0000.h5", "S1_acting1_0001.h5"]
    for pattern in (
        "printed at ",
        "to stderr at ",
        "in two pieces, ended at ",
        "WARNING deepfuse.data.convert: logged at ",
    ):
        found = assert_whole_lines(console, pattern)
        assert found == [pattern + s for s in shards], (pattern, console)


# --- the helpers behind the file names and the choices --------------------------------------------
@pytest.mark.parametrize(
    ("name", "subject", "sequence", "part"),
    [
        ("S1_walking2_0003.h5", 1, "walking2", 3),
        ("S1_walking2_0000.h5", 1, "walking2", 0),
        ("S1_walking2_extra_0000.h5", 1, "walking2", None),  # another sequence's
        ("S11_walking2_0000.h5", 1, "walking2", None),
        ("S1_walking2_0003.h5.tmp", 1, "walking2", None),
        ("S1_walking2_.h5", 1, "walking2", None),
        ("S1_Directions-1_0002.h5", 1, "Directions 1", 2),  # Human3.6M: the space is a '-'
        ("S1_Directions-1_0002.h5", 1, "Directions", None),
    ],
)
def test_part_of_a_shard_name(name, subject, sequence, part):
    assert cv._part_of(name, subject, sequence) == part
    if part is not None:
        assert cv._shard_name(subject, sequence, part) == name


def test_the_entries_of_a_sequence():
    shards = {
        "S1_walking2_0000.h5": 0,
        "S1_walking2_0001.h5": 1,
        "S1_walking2_extra_0000.h5": 2,
        "S2_walking2_0000.h5": 3,
    }
    assert cv._entries_of(shards, 1, "walking2") == {"S1_walking2_0000.h5": 0, "S1_walking2_0001.h5": 1}


def test_a_choice_outside_its_values_names_them():
    with pytest.raises(ArgumentError, match=r"^center: expected 'hull', 'gt' or 'gt_bbox', got 'grid'$"):
        cv.ConvertConfig(center="grid").validate()
    with pytest.raises(ArgumentError, match=r"^distortion: expected 'apply' or 'ignore', got 'none'$"):
        cv.ConvertConfig(distortion="none").validate()
    with pytest.raises(ArgumentError, match=r"^max_frames: must be >= 1, got 0$"):
        cv.ConvertConfig(max_frames=0).validate()
    assert cv.ConvertConfig(max_frames=None, stride=None).validate().max_frames is None
