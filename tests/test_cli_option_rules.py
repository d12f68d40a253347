"""Rules the command line applies to option values and combinations, before any work starts.

* every ``--threads`` (convert, predict, live) is range-checked while parsing (exit 2, nothing
  written, ``torch.set_num_threads`` never called), so that a count such as 65536 never reaches
  torch; the help text states the range, which is the one deepfuse._threads and the Rust pool
  accept;
* ``train --fresh --resume CKPT`` is a usage error naming both;
* ``train --resume FOLDER`` says that it is a folder and which checkpoint file to give;
* ``reproduce --rows ,`` (or an empty value) is an empty list, a usage error like ``--subjects ,``,
  never a run of every row;
* options that apply only with another one are refused rather than ignored: ``--onnx`` without
  ``--backend onnx`` and ``--render-cameras`` without ``--render`` (predict, live), ``live --fps``
  with ``--no-throttle``, ``predict --calibration`` on a root that is not a Human3.6M one.

Expected messages are written out in full. No test starts a thread pool above 1024 threads:
out-of-range counts are refused by the parser, and ``torch.set_num_threads`` is replaced by a
recorder wherever a run could reach it.
"""

from __future__ import annotations

import pytest
import torch

from deepfuse import _ext, _threads
from deepfuse._cli_args import THREADS_RANGE
from deepfuse.cli import command_parser
from deepfuse.cli import main as cli_main
from deepfuse.errors import ArgumentError


def _last_line(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    return err.strip().splitlines()[-1]


@pytest.fixture
def torch_threads(monkeypatch):
    """``torch.set_num_threads`` replaced by a recorder (a count out of range never reaches torch)."""
    calls: list[int] = []
    monkeypatch.setattr(torch, "set_num_threads", calls.append)
    yield calls
    _threads.set_num_threads(None)  # whatever a run set as the deepfuse default


# --------------------------------------------------------------------------------------------------
# --threads
# --------------------------------------------------------------------------------------------------


def test_threads_range_is_the_library_limit(monkeypatch):
    """The range in the help text is exactly what deepfuse._threads and the Rust pool accept."""
    assert THREADS_RANGE == (1, 1024)
    lo, hi = THREADS_RANGE
    try:
        _threads.set_num_threads(hi)
        assert _threads.get_num_threads() == 1024
        for bad in (lo - 1, hi + 1):
            with pytest.raises(ArgumentError, match="num_threads"):
                _threads.set_num_threads(bad)
    finally:
        _threads.set_num_threads(None)
    monkeypatch.setenv("DEEPFUSE_NUM_THREADS", str(hi))
    assert _ext.default_num_threads() == 1024
    monkeypatch.setenv("DEEPFUSE_NUM_THREADS", str(hi + 1))
    with pytest.raises(ArgumentError, match="1024"):
        _ext.default_num_threads()


def _threads_argv(command: str, root, weights, out) -> list[str]:
    return {
        "convert": ["convert", str(root), str(out), "--no-progress"],
        "predict": ["predict", str(weights), str(root), "--out", str(out), "--no-progress"],
        "live": ["live", str(root), "--weights", str(weights), "--out", str(out), "--no-throttle", "--warmup", "0"],
    }[command]


@pytest.mark.parametrize("command", ["convert", "predict", "live"])
@pytest.mark.parametrize("value", ["1025", "65536", "100000"])
def test_threads_above_the_limit_is_a_usage_error_before_anything(tiny_capture, tmp_path, capsys, torch_threads,
                                                                 command, value):  # fmt: skip
    root, weights = tiny_capture
    out = tmp_path / "out"
    assert cli_main([*_threads_argv(command, root, weights, out), "--threads", value]) == 2
    line = _last_line(capsys)
    assert line == f"deepfuse {command}: error: argument --threads: expected an integer 1..1024, got {value}", line
    assert torch_threads == [] and not out.exists()  # convert wrote manifest.json and lock files


@pytest.mark.parametrize("command", ["convert", "predict", "live"])
def test_threads_in_range_and_the_help_text(command):
    parser = command_parser(command)
    argv = _threads_argv(command, "r", "w", "o")[1:]
    assert parser.parse_args([*argv, "--threads", "1"]).threads == 1
    assert parser.parse_args([*argv, "--threads", "1024"]).threads == 1024
    assert parser.parse_args(argv).threads is None
    (action,) = [a for a in parser._actions if "--threads" in a.option_strings]
    assert "1..1024" in action.help, action.help
    for bad in ("0", "-3", "x", "2.5"):
        with pytest.raises(SystemExit) as exc:
            parser.parse_args([*argv, "--threads", bad])
        assert exc.value.code == 2


@pytest.mark.parametrize("module", ["predict", "live"])
def test_run_cli_checks_the_count_before_torch_sees_it(torch_threads, module):
    """A Namespace built without the parser: deepfuse's check runs before torch.set_num_threads."""
    import importlib

    ns = command_parser(module).parse_args(_threads_argv(module, "r", "w", "o")[1:])
    ns.threads = 100000
    with pytest.raises(ArgumentError, match="num_threads"):
        importlib.import_module(f"deepfuse.{module}").run_cli(ns)
    assert torch_threads == []


# --------------------------------------------------------------------------------------------------
# train --fresh / --resume
# --------------------------------------------------------------------------------------------------


def test_train_fresh_and_resume_conflict(tmp_path, capsys):
    ckpt = tmp_path / "step_00000002.pt"
    ckpt.write_bytes(b"")
    out = tmp_path / "r"
    argv = ["train", "demo_small_fusion", "--out", str(out), "--no-progress"]
    assert cli_main([*argv, "--fresh", "--resume", str(ckpt)]) == 2
    line = _last_line(capsys)
    assert "--fresh" in line and "--resume" in line, line
    assert not out.exists()
    parser = command_parser("train")
    assert parser.parse_args(["c", "--fresh"]).fresh and parser.parse_args(["c", "--fresh"]).resume is None
    ns = parser.parse_args(["c", "--resume", str(ckpt)])
    assert ns.resume == str(ckpt) and not ns.fresh


@pytest.mark.parametrize("given", ["checkpoints", "run"])
def test_train_resume_folder_says_it_is_a_folder(tmp_path, capsys, given):
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    for step in (2, 10, 9):  # 10 is the newest (by number, as list_checkpoints orders them)
        (run / "checkpoints" / f"step_{step:08d}.pt").write_bytes(b"")
    folder = run / "checkpoints" if given == "checkpoints" else run
    out = tmp_path / "r"
    assert cli_main(["train", "demo_small_fusion", "--out", str(out), "--resume", str(folder)]) == 1
    line = _last_line(capsys)
    assert line == (
        f"deepfuse train: error: --resume: {folder} is a folder; --resume takes a checkpoint file such as "
        f"{run / 'checkpoints' / 'step_00000010.pt'} (the newest there); to continue the newest checkpoint of a "
        "run folder, give the folder as --out and leave --resume out"
    ), line
    assert not out.exists()


def test_train_resume_folder_without_checkpoints(tmp_path, capsys):
    assert cli_main(["train", "demo_small_fusion", "--out", str(tmp_path / "r"), "--resume", str(tmp_path)]) == 1
    line = _last_line(capsys)
    assert f"--resume: {tmp_path} is a folder; --resume takes a checkpoint file (checkpoints/step_*.pt)" in line


def test_train_resume_file_paths_are_left_to_the_checkpoint_reader(tmp_path):
    """A file or a missing path passes the folder check (load_checkpoint reports those, as before)."""
    from deepfuse.train import _check_resume_option

    ckpt = tmp_path / "step_00000001.pt"
    ckpt.write_bytes(b"")
    assert _check_resume_option(str(ckpt)) is None
    assert _check_resume_option(str(tmp_path / "none.pt")) is None


# --------------------------------------------------------------------------------------------------
# reproduce --rows
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("value", [",", "", " , ,"])
def test_reproduce_empty_rows_is_a_usage_error(tmp_path, capsys, monkeypatch, value):
    import deepfuse.reproduce

    started = []
    monkeypatch.setattr(deepfuse.reproduce, "reproduce", lambda *a, **k: started.append(k))  # never all rows
    out = tmp_path / "rp"
    assert cli_main(["reproduce", str(out), "--tiny", "--rows", value]) == 2
    line = _last_line(capsys)
    assert line == f"deepfuse reproduce: error: argument --rows: expected a comma-separated list, got {value!r}"
    assert started == [] and not out.exists()
    # the same as every other list option
    assert cli_main(["convert", "r", str(tmp_path / "o"), "--subjects", value]) == 2
    assert _last_line(capsys).endswith(f"argument --subjects: expected a comma-separated list, got {value!r}")


def test_reproduce_rows_values_are_unchanged():
    parser = command_parser("reproduce")
    assert parser.parse_args(["o"]).rows is None
    assert parser.parse_args(["o", "--rows", "t3_fusion"]).rows == ["t3_fusion"]
    assert parser.parse_args(["o", "--rows", " table2 , h36m_*,,t3_fusion "]).rows == ["table2", "h36m_*", "t3_fusion"]


# --------------------------------------------------------------------------------------------------
# options that apply only with another one
# --------------------------------------------------------------------------------------------------


def test_predict_onnx_needs_the_onnx_backend(tiny_capture, tmp_path, capsys):
    root, weights = tiny_capture
    graph = tmp_path / "m.onnx"
    graph.write_bytes(b"not read")
    out = tmp_path / "q"
    assert cli_main(["predict", str(weights), str(root), "--out", str(out), "--onnx", str(graph), "--no-progress"]) == 2
    assert _last_line(capsys) == (
        "deepfuse predict: error: --onnx needs --backend onnx (the torch backend reads no ONNX graph)"
    )
    assert not out.exists()


def test_predict_render_cameras_needs_render(tiny_capture, tmp_path, capsys):
    root, weights = tiny_capture
    out = tmp_path / "q"
    argv = ["predict", str(weights), str(root), "--out", str(out), "--render-cameras", "1,2", "--no-progress"]
    assert cli_main(argv) == 2
    assert _last_line(capsys) == (
        "deepfuse predict: error: --render-cameras needs --render (it picks the cameras of the mp4)"
    )
    assert not out.exists()


def test_predict_calibration_only_on_a_human36m_root(tiny_capture, tmp_path, capsys):
    root, weights = tiny_capture
    out = tmp_path / "q"
    argv = ["predict", str(weights), str(root), "--out", str(out), "--calibration", str(tmp_path / "cameras.h5")]
    assert cli_main([*argv, "--no-progress"]) == 2
    line = _last_line(capsys)
    assert line.startswith("deepfuse predict: error: --calibration only applies to a Human3.6M root")
    assert f"{root} is not one" in line, line
    assert not out.exists()


def test_predict_calibration_is_not_refused_on_a_human36m_root(tmp_path, capsys):
    """The check leaves Human3.6M roots (S<n>/MySegmentsMat) and missing roots to predict."""
    h36m = tmp_path / "h36m"
    (h36m / "S9" / "MySegmentsMat").mkdir(parents=True)
    for root in (h36m, tmp_path / "absent"):
        argv = ["predict", str(tmp_path / "absent.safetensors"), str(root), "--out", str(tmp_path / "q"),
                "--calibration", str(tmp_path / "cameras.h5"), "--no-progress"]  # fmt: skip
        assert cli_main(argv) == 1
        assert "--calibration only applies" not in _last_line(capsys)


class _Replayed(KeyboardInterrupt):
    """Raised by the replay stand-in: the command stops there (exit 130)."""


@pytest.fixture
def replay_args(monkeypatch):
    """deepfuse.live.replay replaced: records its keyword arguments, then stops the command."""
    import deepfuse.live

    calls: list[dict] = []

    def fake(*a, **k):
        calls.append(k)
        raise _Replayed

    monkeypatch.setattr(deepfuse.live, "replay", fake)
    return calls


def _live(root, weights, *extra) -> int:
    return cli_main(["live", str(root), "--weights", str(weights), "--warmup", "0", *extra])


def test_live_fps_with_no_throttle_is_refused(tiny_capture, capsys, replay_args):
    root, weights = tiny_capture
    assert _live(root, weights, "--no-throttle", "--fps", "5") == 2
    assert _last_line(capsys) == (
        "deepfuse live: error: --fps sets the replay rate and --no-throttle replays as fast as possible: "
        "give one of them"
    )
    assert replay_args == []


@pytest.mark.parametrize(
    ("extra", "fps", "throttle"),
    [([], None, True), (["--fps", "5"], 5.0, True), (["--no-throttle"], None, False)],
)
def test_live_fps_and_throttle_alone_are_passed_on(tiny_capture, capsys, replay_args, extra, fps, throttle):
    root, weights = tiny_capture
    assert _live(root, weights, *extra) == 130
    assert [(k["fps"], k["throttle"]) for k in replay_args] == [(fps, throttle)]


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--onnx", "GRAPH"], "--onnx needs --backend onnx (the torch backend reads no ONNX graph)"),
        (
            ["--render-cameras", "1"],
            "--render-cameras needs --render (it picks the cameras of the mp4)",
        ),
    ],
)
def test_live_options_that_need_another(tiny_capture, tmp_path, capsys, replay_args, extra, message):
    root, weights = tiny_capture
    graph = tmp_path / "m.onnx"
    graph.write_bytes(b"not read")
    out = tmp_path / "o"
    extra = [str(graph) if e == "GRAPH" else e for e in extra]
    assert _live(root, weights, "--no-throttle", "--out", str(out), *extra) == 2
    assert _last_line(capsys) == f"deepfuse live: error: {message}"
    assert replay_args == [] and not out.exists()
