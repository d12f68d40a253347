"""One exit status for unusable output paths, on every command (python/deepfuse/cli.py, README
"Command line"): 2 when the command line is wrong on any machine (a bad option value), 1 when
the command failed, the file system included. An output path that is the wrong kind of entry (a
folder where a file is wanted, a file where a folder is wanted, a path below a file), a place
where no file can be made, or a non-empty folder a command may not write into, is exit 1, with
one line naming the option and the path, and nothing written.

Before, ``deepfuse doctor --manifest``, ``calibrate --out``, ``export --onnx``, ``predict --out``
/ ``--rerun``, ``live --out``, ``evaluate --out`` and ``synth OUT`` exited 2 for these (an
``ArgumentError``), ``demo``, ``reproduce``, ``convert`` and ``train`` 1; ``predict --rerun`` in
a read-only folder ended in a traceback after the run, ``export --onnx`` there failed after the
export naming a temporary file, and ``train --out`` below a file said only ``Not a directory``.
``convert`` raised its own ConvertError for OUT and ``--report`` (now ``ConvertOutputError``, an
OutputPathError and a ConvertError), did not probe OUT, and said ``--report a_file/sub/r.json``:
"the folder a_file/sub does not exist" where the parent is a file.

Each command runs in-process through :func:`deepfuse.cli.main` on a 4-frame capture and random
tiny weights; every check fails before any real work, so the module takes a few seconds.
"""

from __future__ import annotations

import errno
import json
import os
import re
import stat
from pathlib import Path

import pytest

from deepfuse import _argnames, _atomic, cli
from deepfuse.cli import main as cli_main
from deepfuse.data import convert as cv
from deepfuse.errors import ArgumentError, DeepfuseError, OutputPathError

ROOT_USER = hasattr(os, "geteuid") and os.geteuid() == 0


@pytest.fixture(scope="module")
def inputs(tmp_path_factory, tiny_capture_gt):
    """(capture root with ground truth, tiny weights, a train config), made once."""
    root, weights = tiny_capture_gt
    config = tmp_path_factory.mktemp("exit_paths") / "train.json"
    config.write_text(json.dumps({"name": "exit_paths"}))
    return root, weights, config


#: (id, argv for the inputs I and the output path T, "file" or "folder" (what T must be), how
#: the line names the option). The argv use the fast paths: tiny inputs, no plots. I[3] is an
#: existing empty folder for the other outputs of a command (convert's OUT beside --report,
#: predict's --out beside --rerun).
CASES = [
    ("synth", lambda i, t: ["synth", t, "--subjects", "4", "--sequences", "walking2", "--frames", "2"], "folder", "OUT"),
    ("doctor --manifest", lambda i, t: ["doctor", i[0], "--no-mattes", "--manifest", t], "file", "--manifest"),
    ("convert OUT", lambda i, t: ["convert", i[0], t], "folder", "OUT"),
    ("convert --report", lambda i, t: ["convert", i[0], i[3] / "cv", "--report", t], "file", "--report"),
    ("train --out", lambda i, t: ["train", i[2], "--out", t], "folder", "--out"),
    ("evaluate --out", lambda i, t: ["evaluate", i[1], i[0], "--out", t, "--device", "cpu", "--no-plots"], "folder",
     "--out"),
    ("calibrate --out", lambda i, t: ["calibrate", i[1], i[0], "--out", t, "--device", "cpu"], "file", "--out"),
    ("export --onnx", lambda i, t: ["export", i[1], "--onnx", t], "file", "--onnx"),
    ("predict --out", lambda i, t: ["predict", i[1], i[0], "--out", t, "--device", "cpu"], "folder", "--out"),
    ("predict --rerun", lambda i, t: ["predict", i[1], i[0], "--out", i[3] / "p", "--rerun", t, "--device", "cpu"],
     "file", "--rerun"),
    ("live --out", lambda i, t: ["live", i[0], "--weights", i[1], "--out", t, "--device", "cpu", "--max-frames", "3"],
     "folder", "--out"),
    ("demo --out", lambda i, t: ["demo", "--quick", "--out", t], "folder", "--out"),
    ("reproduce OUT", lambda i, t: ["reproduce", t, "--tiny"], "folder", "OUT"),
]  # fmt: skip
IDS = [c[0] for c in CASES]
#: the file name each file option is given (calibrate takes .safetensors only)
LEAF = {"calibrate --out": "c.safetensors", "export --onnx": "m.onnx", "predict --rerun": "r.rrd"}
#: file options whose folder must exist (the command makes none)
PARENT_MUST_EXIST = {"convert --report", "export --onnx"}
#: the commands that take no --no-progress
NO_PROGRESS = {"doctor --manifest", "export --onnx", "live --out", "reproduce OUT"}


def _tree(*folders: Path) -> list[str]:
    """Every entry below ``folders`` (hidden ones included), for "nothing was written"."""
    return sorted(str(p) for f in folders for p in f.rglob("*"))


def _beside_inputs(inputs) -> list[Path]:
    """The folders that hold the capture root, the weights and the train config."""
    return sorted({Path(p).parent for p in inputs[:3]})


@pytest.fixture
def work(inputs, tmp_path):
    """The inputs and an empty folder ``tmp_path/elsewhere`` for a command's other outputs."""
    (tmp_path / "elsewhere").mkdir()
    return (*inputs, tmp_path / "elsewhere")


def _run(capsys, case, target: Path, inputs) -> tuple[int, list[str]]:
    name, argv, _, _ = case
    args = [str(a) for a in argv(inputs, target)] + ([] if name in NO_PROGRESS else ["--no-progress"])
    rc = cli_main(args)
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err, cap.err
    return rc, [ln for ln in cap.err.strip().splitlines() if ln.startswith("deepfuse ")]


def _target(tmp_path: Path, case) -> Path:
    return tmp_path / LEAF.get(case[0], "out.json" if case[2] == "file" else "out")


def _fails_with_one_line(capsys, case, target, inputs, tmp_path, *needles) -> str:
    """Run ``case`` on ``target``: exit 1, one error line naming the option and ``needles``, and
    nothing new on disk (in ``tmp_path``, beside the inputs)."""
    beside = _beside_inputs(inputs)
    before = _tree(tmp_path, *beside)
    rc, lines = _run(capsys, case, target, inputs)
    cmd = case[0].split()[0]
    assert rc == 1 and len(lines) == 1, (case[0], rc, lines)
    line = lines[0]
    assert line.startswith(f"deepfuse {cmd}: error: "), line
    assert f"{case[3]}:" in line or f"{case[3]} " in line, (case[3], line)  # the option, as the command names it
    for n in needles:
        assert str(n) in line, (n, line)
    assert _tree(tmp_path, *beside) == before, "something was written"
    return line


#: the options for which an empty value reaches the path check; the others read "" as "not
#: given" (their default: demo's runs/demo, live without --out, predict without --rerun, ...)
_EMPTY_IS_A_PATH = ("synth", "convert OUT", "evaluate --out", "calibrate --out", "export --onnx", "predict --out")


@pytest.mark.parametrize("case", [c for c in CASES if c[0] in _EMPTY_IS_A_PATH], ids=list(_EMPTY_IS_A_PATH))
def test_an_empty_path_is_a_usage_error(work, tmp_path, capsys, monkeypatch, case):
    # "" would be the current folder (an unset shell variable, not a choice): exit 2, one line
    # naming the option, and nothing written, neither here nor in the current folder
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    beside = _beside_inputs(work)
    before = _tree(tmp_path, *beside)
    name, argv, kind, option = case
    args = [str(a) for a in argv(work, Path("x"))]
    args[args.index("x")] = ""
    rc = cli_main(args + ([] if name in NO_PROGRESS else ["--no-progress"]))
    err = capsys.readouterr().err
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("deepfuse ")]
    assert "Traceback" not in err and rc == 2 and len(lines) == 1, (name, rc, err)
    assert lines[0].endswith(f"{option}: expected a {kind}, got an empty path"), lines[0]
    assert _tree(tmp_path, *beside) == before, "something was written"


# --------------------------------------------------------------------------------------------------
# the wrong kind of entry
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_wrong_kind_of_entry_exits_1(work, tmp_path, capsys, case):
    """A file option given a folder, a folder option given a file: exit 1 naming both."""
    target = _target(tmp_path, case)
    if case[2] == "file":
        target.mkdir()
        (target / "keep.txt").write_text("mine")
    else:
        target.write_text("mine")
    line = _fails_with_one_line(capsys, case, target, work, tmp_path, target)
    assert ("folder" if case[2] == "file" else "not a folder") in line, line


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_a_path_below_a_file_exits_1(work, tmp_path, capsys, case):
    a_file = tmp_path / "a_file"
    a_file.write_text("mine")
    target = a_file / "sub" / _target(tmp_path, case).name
    _fails_with_one_line(capsys, case, target, work, tmp_path, a_file)


# --------------------------------------------------------------------------------------------------
# a place where no file can be made
# --------------------------------------------------------------------------------------------------


def _refuse_probes_in(monkeypatch, folder: Path) -> list[Path]:
    """Make the shared write probe refuse in ``folder`` (EACCES, as a read-only folder does for
    anyone but root); returns the list of refusals."""
    real, refused = _atomic.probe_write, []

    def probe(where, name=""):
        if Path(where) != folder:
            return real(where, name)
        refused.append(Path(where))
        raise PermissionError(errno.EACCES, "Permission denied", str(where))

    monkeypatch.setattr(_atomic, "probe_write", probe)
    return refused


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_a_folder_that_takes_no_file_exits_1(work, tmp_path, capsys, monkeypatch, case):
    """The write probe refusing in the nearest existing folder of the target, as a read-only
    folder does for anyone but root (whom permissions do not stop: the probe is replaced here,
    the real case is the next test). Other folders are probed for real."""
    target = tmp_path / "new" / _target(tmp_path, case).name
    if case[0] in PARENT_MUST_EXIST:
        target.parent.mkdir()
    nearest = target.parent if target.parent.is_dir() else tmp_path
    refused = _refuse_probes_in(monkeypatch, nearest)
    line = _fails_with_one_line(capsys, case, target, work, tmp_path, target, "cannot be written (Permission denied")
    assert refused, "no probe"
    assert f"in {nearest})" in line, line  # where it was refused


@pytest.mark.skipif(ROOT_USER or os.name != "posix", reason="root writes into read-only folders")
@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_a_read_only_folder_exits_1(work, tmp_path, capsys, case):
    ro = tmp_path / "ro"
    ro.mkdir()
    target = ro / _target(tmp_path, case).name
    before = _tree(tmp_path)
    ro.chmod(0o500)
    try:
        rc, lines = _run(capsys, case, target, work)
    finally:
        ro.chmod(0o700)
    assert rc == 1 and len(lines) == 1, (case[0], rc, lines)
    assert str(target) in lines[0] and "Permission denied" in lines[0], lines
    assert ".tmp" not in lines[0], lines  # checked before the work, not a temporary file after it
    assert _tree(tmp_path) == before


# --------------------------------------------------------------------------------------------------
# a special file (device, FIFO) where a file is wanted: refused, never replaced
# --------------------------------------------------------------------------------------------------

#: the rest of the message after "X is <kind>"
_NOT_REGULAR = (", not a regular file: outputs are written to a temporary file and renamed onto the path, which "
                "would replace it")  # fmt: skip
#: (kind of special file, what the message calls it); a character device needs root to be made
SPECIALS = [("fifo", "a FIFO (named pipe)"), ("char device", "a character device"), ("link to a fifo", "a FIFO (named pipe)")]  # fmt: skip


def _make_special(path: Path, kind: str) -> tuple[Path, str]:
    """Make a special file of ``kind`` at ``path``; (the special file itself, how the message
    names ``path``: a link is named with the file it resolves to)."""
    if kind == "char device":
        if not ROOT_USER:
            pytest.skip("making a character device needs root")
        os.mknod(path, 0o600 | stat.S_IFCHR, os.makedev(1, 3))  # what /dev/null is
        return path, str(path)
    if kind == "fifo":
        os.mkfifo(path)
        return path, str(path)
    assert kind == "link to a fifo"
    real = path.with_name("the_fifo")
    os.mkfifo(real)
    path.symlink_to(real)
    return real, f"{path} (a link to {real})"


def _still_special(path: Path, kind: str) -> bool:
    mode = os.lstat(path).st_mode
    return stat.S_ISCHR(mode) if kind == "char device" else stat.S_ISFIFO(mode)


_FILE_CASES = [c for c in CASES if c[2] == "file"]


def test_every_file_option_is_a_case():
    """The file outputs of every command (metavar FILE/PATH/OUT.*: not the inputs --onnx of
    predict/live and --calibration) are the file cases above, so the next test covers them all."""
    assert [c[0] for c in _FILE_CASES] == ["doctor --manifest", "convert --report", "calibrate --out",
                                           "export --onnx", "predict --rerun"]  # fmt: skip


@pytest.mark.skipif(os.name != "posix", reason="FIFOs and device files are POSIX")
@pytest.mark.parametrize("kind", [k for k, _ in SPECIALS])
@pytest.mark.parametrize("case", _FILE_CASES, ids=[c[0] for c in _FILE_CASES])
def test_a_special_file_is_refused_and_kept(work, tmp_path, capsys, case, kind):
    """Before, ``doctor --manifest /dev/null`` (as root) and ``convert --report`` renamed a regular
    file over the device or FIFO. Now: exit 1 before any work, the line naming the option, the path
    and what it is, the special file still there as it was, nothing else written."""
    target = _target(tmp_path, case)
    special, name = _make_special(target, kind)
    what = dict(SPECIALS)[kind]
    _fails_with_one_line(capsys, case, target, work, tmp_path, f"{name} is {what}{_NOT_REGULAR}")
    assert _still_special(special, kind), os.lstat(special)
    if kind == "link to a fifo":
        assert target.is_symlink() and target.resolve() == special


@pytest.mark.skipif(os.name != "posix", reason="FIFOs and device files are POSIX")
@pytest.mark.parametrize("kind", [k for k, _ in SPECIALS])
def test_check_target_and_the_writers_refuse_a_special_file(tmp_path, kind):
    target = tmp_path / "out.json"
    special, name = _make_special(target, kind)
    what = dict(SPECIALS)[kind]
    before = _tree(tmp_path)
    message = f"{name} is {what}{_NOT_REGULAR}"
    with pytest.raises(OutputPathError) as exc:
        _atomic.check_target(target, "--manifest", writable=True)
    assert str(exc.value) == f"--manifest: {message}"
    with pytest.raises(OutputPathError) as exc:
        _atomic.atomic_write_json(target, {"a": 1})
    assert str(exc.value) == message
    with pytest.raises(OutputPathError) as exc, _atomic.atomic_path(target):
        pytest.fail("the temporary file was made")
    assert str(exc.value) == message
    assert _tree(tmp_path) == before and _still_special(special, kind)  # no temporary file left


@pytest.mark.skipif(os.name != "posix", reason="FIFOs are POSIX")
def test_atomic_path_checks_again_before_the_rename(tmp_path):
    """A FIFO made at the path while the writer wrote: refused at the rename, the temporary file
    removed, the FIFO kept."""
    target = tmp_path / "r.json"
    with pytest.raises(
        OutputPathError, match=f"^{re.escape(str(target))} is a FIFO \\(named pipe\\), not a regular file: "
    ):
        with _atomic.atomic_path(target) as tmp:
            tmp.write_text("{}")
            os.mkfifo(target)
    assert _tree(tmp_path) == [str(target)] and stat.S_ISFIFO(os.lstat(target).st_mode)


def test_a_link_to_a_regular_file_is_replaced_not_followed(tmp_path):
    """Unchanged behaviour (check_target's docstring): a symbolic link to a regular file is accepted
    and the rename replaces the link itself; the file it pointed to keeps its content."""
    real = tmp_path / "real.json"
    real.write_text("mine")
    link = tmp_path / "out.json"
    link.symlink_to(real)
    assert _atomic.check_target(link, "--manifest", writable=True) == link
    _atomic.atomic_write_json(link, {"a": 1})
    assert not link.is_symlink() and json.loads(link.read_text()) == {"a": 1}
    assert real.read_text() == "mine"


# --------------------------------------------------------------------------------------------------
# a non-empty folder without --overwrite
# --------------------------------------------------------------------------------------------------

_SOMEONES = {"synth": "calibration.cal", "demo --out": "notes.txt", "reproduce OUT": "notes.txt"}


@pytest.mark.parametrize("case", [c for c in CASES if c[0] in _SOMEONES], ids=list(_SOMEONES))
def test_a_folder_the_command_did_not_make_exits_1(work, tmp_path, capsys, case):
    """A folder holding someone's files (for synth: an entry it writes, but no record of it)."""
    target = tmp_path / "out"
    target.mkdir()
    (target / _SOMEONES[case[0]]).write_text("mine")
    line = _fails_with_one_line(capsys, case, target, work, tmp_path, target)
    assert "nothing was written or deleted" in line, line


def test_convert_into_shards_of_another_configuration_exits_1(inputs, tmp_path, capsys):
    root = inputs[0]
    out = tmp_path / "shards"
    assert cli_main(["convert", str(root), str(out), "--no-progress", "--hull-resolution", "16"]) == 0
    capsys.readouterr()
    before = _tree(tmp_path)
    assert cli_main(["convert", str(root), str(out), "--no-progress", "--hull-resolution", "20"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith(f"deepfuse convert: error: OUT: {out} holds shards converted with another configuration")
    assert "hull_resolution: 16 -> 20" in err[-1] and err[-1].endswith("or pass --overwrite to start over"), err[-1]
    assert "overwrite=True" not in err[-1]
    assert _tree(tmp_path) == before
    # the Python API names its parameters: out, and overwrite=True in the advice
    with pytest.raises(cv.ConvertOutputError, match=f"^out: {out} holds shards converted with another") as exc:
        cv.convert(root, out, cv.ConvertConfig(hull_resolution=20), progress=False)
    assert isinstance(exc.value, OutputPathError) and isinstance(exc.value, cv.ConvertError)
    assert "hull_resolution: 16 -> 20" in str(exc.value) and "--overwrite" not in str(exc.value)
    assert str(exc.value).endswith("convert into a new folder or pass overwrite=True to start over"), exc.value
    assert _tree(tmp_path) == before


def test_convert_with_an_unreadable_manifest_names_the_argument_and_the_option(inputs, tmp_path, capsys):
    """The way out of an unreadable manifest: ``out``'s manifest and ``overwrite=True`` from
    Python, ``OUT``'s manifest and ``--overwrite`` on the command line (exit 1); nothing changes."""
    root = inputs[0]
    out = tmp_path / "shards"
    assert cli_main(["convert", str(root), str(out), "--no-progress", "--hull-resolution", "16"]) == 0
    (out / "manifest.json").write_text("{not json")
    capsys.readouterr()
    before = _tree(tmp_path)
    tail = "to start over (complete shards of this configuration are checked and kept), or delete the file"
    with pytest.raises(cv.ConvertError) as exc:
        cv.convert(root, out, cv.ConvertConfig(hull_resolution=16), progress=False)
    message = str(exc.value)
    assert message.startswith(f"{out / 'manifest.json'}: ") and "--overwrite" not in message, message
    assert message.endswith(f"; out's manifest is unusable: rerun with overwrite=True {tail}"), message
    assert _tree(tmp_path) == before
    assert cli_main(["convert", str(root), str(out), "--no-progress", "--hull-resolution", "16"]) == 1
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith(f"deepfuse convert: error: {out / 'manifest.json'}: "), last
    assert last.endswith(f"; OUT's manifest is unusable: rerun with --overwrite {tail}"), last
    assert _tree(tmp_path) == before


# --------------------------------------------------------------------------------------------------
# deepfuse convert: each unusable OUT and --report, through the library and the command line
# --------------------------------------------------------------------------------------------------


def _out_case(kind: str, tmp: Path, monkeypatch) -> tuple[Path, str]:
    """(OUT, the message expected after the argument's name) for one kind of unusable OUT, set up
    below ``tmp``."""
    if kind == "a file":
        out = tmp / "out"
        out.write_text("mine")
        return out, f"{out} is a file, not a folder"
    if kind == "below a file":
        (tmp / "a_file").write_text("mine")
        return tmp / "a_file" / "sub" / "out", f"{tmp / 'a_file'} is a file, not a folder"
    if kind == "a new folder that cannot be made":
        _refuse_probes_in(monkeypatch, tmp)
        out = tmp / "new" / "out"
        return out, f"{out} cannot be written (Permission denied in {tmp})"
    if kind == "a folder that takes no file":
        out = tmp / "out"
        out.mkdir()
        (out / "keep.txt").write_text("mine")
        _refuse_probes_in(monkeypatch, out)
        return out, f"{out} cannot be written (Permission denied in {out})"
    assert kind == "its manifest a folder"
    out = tmp / "out"
    (out / "manifest.json").mkdir(parents=True)
    (out / "manifest.json" / "keep.txt").write_text("mine")
    return out, f"{out / 'manifest.json'} is a folder, not a file"


OUT_KINDS = ["a file", "below a file", "a new folder that cannot be made", "a folder that takes no file",
             "its manifest a folder"]  # fmt: skip


@pytest.mark.parametrize("kind", OUT_KINDS)
def test_convert_refuses_an_unusable_out(inputs, tmp_path, capsys, monkeypatch, kind):
    """convert() raises ConvertOutputError (an OutputPathError and a ConvertError) with the message
    naming the parameter ``out`` and the entry at fault; the command exits 1 with that line naming
    ``OUT`` instead; nothing is created or removed (no manifest, lock file or shard: the listing,
    hidden entries included, is unchanged)."""
    root = inputs[0]
    out, rest = _out_case(kind, tmp_path, monkeypatch)
    before = _tree(tmp_path)
    with pytest.raises(cv.ConvertOutputError) as exc:
        cv.convert(root, out, progress=False)
    assert str(exc.value) == f"out: {rest}"
    assert all(isinstance(exc.value, c) for c in (OutputPathError, cv.ConvertError, ArgumentError, OSError))
    assert _tree(tmp_path) == before
    assert cli_main(["convert", str(root), str(out), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.strip().splitlines() == [f"deepfuse convert: error: OUT: {rest}"], err
    assert _tree(tmp_path) == before


def _report_case(kind: str, tmp: Path, monkeypatch) -> tuple[Path, str]:
    """(--report path, the message expected after the argument's name) for one kind of unusable
    report path."""
    if kind == "a folder":
        report = tmp / "r.json"
        report.mkdir()
        (report / "keep.txt").write_text("mine")
        return report, f"{report} is a folder, not a file"
    if kind == "below a file":
        (tmp / "a_file").write_text("mine")
        return tmp / "a_file" / "sub" / "r.json", f"{tmp / 'a_file'} is a file, not a folder"
    if kind == "in a missing folder":
        report = tmp / "nope" / "r.json"
        return report, f"{report}: the folder {tmp / 'nope'} does not exist (create it first)"
    assert kind == "in a folder that takes no file"
    _refuse_probes_in(monkeypatch, tmp)
    report = tmp / "r.json"
    return report, f"{report} cannot be written (Permission denied in {tmp})"


@pytest.mark.parametrize("kind", ["a folder", "below a file", "in a missing folder", "in a folder that takes no file"])
def test_convert_refuses_an_unusable_report_path_before_converting(inputs, tmp_path, capsys, monkeypatch, kind):
    """``--report`` is checked before anything is converted: exit 1, the one line naming --report
    and the entry at fault (a parent that is a file is named as such, not as a missing folder),
    no OUT made, nothing else written."""
    report, rest = _report_case(kind, tmp_path, monkeypatch)
    before = _tree(tmp_path)
    out = tmp_path / "shards"
    assert cli_main(["convert", str(inputs[0]), str(out), "--no-progress", "--report", str(report)]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.strip().splitlines() == [f"deepfuse convert: error: --report: {rest}"], err
    assert _tree(tmp_path) == before and not out.exists()
    # the check on its own: the same class, naming the argument "report" outside the command line
    with pytest.raises(cv.ConvertOutputError) as exc:
        cv._check_report_target(report)
    assert str(exc.value) == f"report: {rest}"
    with _argnames.argument_names(cv.CLI_NAMES), pytest.raises(cv.ConvertOutputError) as exc:
        cv._check_report_target(report)
    assert str(exc.value) == f"--report: {rest}"
    assert _tree(tmp_path) == before


# --------------------------------------------------------------------------------------------------
# what stays 2: a command line wrong on any machine
# --------------------------------------------------------------------------------------------------


def test_bad_values_of_output_options_stay_usage_errors(inputs, tmp_path, capsys):
    root, weights, _ = inputs
    cases = [
        (["calibrate", weights, root, "--out", tmp_path / "c.txt"], "--out: expected released weights (.safetensors)"),
        (["export", weights, "--onnx", weights], "is the weights file itself"),
        (["synth", ""], "OUT: expected a folder, got an empty path"),
    ]
    for argv, needle in cases:
        assert cli_main([str(a) for a in argv]) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], err
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------------------------------
# the classes behind the rule
# --------------------------------------------------------------------------------------------------


def test_one_error_class_for_unusable_output_paths():
    """OutputPathError is an ArgumentError (``except ArgumentError`` / ``ValueError`` keep working)
    and an OSError (exit 1); the folder errors of demo/reproduce and train are OutputPathErrors
    and keep their own builtin."""
    from deepfuse.demo import OutFolderError
    from deepfuse.train import RunFolderError

    for cls, builtin in ((OutputPathError, OSError), (OutFolderError, FileExistsError),
                         (RunFolderError, NotADirectoryError), (cv.ConvertOutputError, cv.ConvertError)):  # fmt: skip
        exc = cls("out: x is a file, not a folder")
        assert all(isinstance(exc, c) for c in (ArgumentError, DeepfuseError, ValueError, OSError, builtin)), cls
        assert str(exc) == "out: x is a file, not a folder" and exc.errno is None
        assert cli.exit_status(exc) == 1, cls
    assert issubclass(OutFolderError, OutputPathError) and issubclass(RunFolderError, OutputPathError)
    assert issubclass(cv.ConvertOutputError, OutputPathError) and issubclass(cv.ConvertOutputError, cv.ConvertError)
    assert cli.exit_status(cv.ConvertError("x: holds an unreadable manifest")) == 1  # not a path case: still 1
    assert cli.exit_status(ArgumentError("out: expected released weights")) == 2
    with pytest.raises(ArgumentError):  # an existing caller's except clause still catches it
        _atomic.check_target(Path(__file__).parent, "out")


def test_check_folder_target(tmp_path):
    a_file = tmp_path / "f"
    a_file.write_text("x")
    assert _atomic.check_folder_target(tmp_path / "a" / "b", "out", writable=True) == tmp_path / "a" / "b"
    assert _atomic.check_folder_target(tmp_path, "out") == tmp_path
    with pytest.raises(OutputPathError, match=f"^out: {a_file} is a file, not a folder$"):
        _atomic.check_folder_target(a_file, "out")
    with pytest.raises(OutputPathError, match=f"^out: {a_file} is a file, not a folder$"):
        _atomic.check_folder_target(a_file / "sub", "out")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f"]  # the probe left nothing


@pytest.mark.parametrize("exc", [KeyboardInterrupt, SystemExit, RuntimeError])
def test_an_interrupted_atomic_write_leaves_nothing(tmp_path, exc):
    """Ctrl-C (or a SystemExit) while a writer writes is no ordinary exception, yet it must leave
    what any failure leaves: the old file untouched and no temporary file beside it."""
    target = tmp_path / "out.json"
    target.write_text("old")
    with pytest.raises(exc), _atomic.atomic_path(target) as tmp:
        tmp.write_text("half of the new")
        raise exc
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]


def test_atomic_writes_sync_the_file_before_the_rename_and_the_folder_after(tmp_path, monkeypatch):
    """Durability order (a power cut leaves the old or the new file, never an empty one): the new
    file's data is fsynced before it is renamed over the target, and the folder is fsynced after
    the rename; ``fsync=False`` syncs nothing."""
    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append(("fsync", os.path.realpath(f"/proc/self/fd/{fd}")))
        real_fsync(fd)

    def replace(src, dst):
        events.append(("rename", str(dst)))
        real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    target = tmp_path / "out.txt"
    _atomic.atomic_write_text(target, "new")
    assert [e[0] for e in events] == ["fsync", "rename", "fsync"]
    assert events[0][1] != str(target) and Path(events[0][1]).parent == tmp_path  # the temporary file
    assert events[1][1] == str(target) and events[2][1] == str(tmp_path)
    events.clear()
    with _atomic.atomic_path(tmp_path / "b.txt", fsync=False) as tmp:
        tmp.write_text("x")
    assert events == [("rename", str(tmp_path / "b.txt"))]


def test_stale_temporaries_are_only_this_hosts_dead_ones(tmp_path):
    """A temporary whose process is gone on this host is stale; one of a live process, or of
    another host (a shared folder: this machine cannot see that process), never is."""
    host = _atomic._host()
    dead_pid = 2**22 + 12345  # above Linux's pid_max: no such process
    assert not _atomic.pid_alive(dead_pid)
    names = {
        "dead": f".out.h5{_atomic.TMP_MARK}{host}-{dead_pid}-abcd1234.tmp",
        "live": f".out.h5{_atomic.TMP_MARK}{host}-{os.getpid()}-abcd1234.tmp",
        "other_host": f".out.h5{_atomic.TMP_MARK}{host}x-{dead_pid}-abcd1234.tmp",
    }
    for n in names.values():
        (tmp_path / n).write_bytes(b"")
    assert _atomic.stale_temps(tmp_path) == [tmp_path / names["dead"]]
