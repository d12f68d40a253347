"""deepfuse.cli: dispatch, exit statuses, the install hints and the log level of one command,
with a stand-in command module."""

from __future__ import annotations

import logging
import sys
import types

import pytest

from deepfuse import cli


@pytest.fixture()
def fake_doctor(monkeypatch):
    """``deepfuse doctor`` dispatched to a stand-in module whose ``run_cli`` does what
    ``behaviour`` (a list holding one callable) says; returns that list."""
    behaviour: list = [lambda args: 0]
    mod = types.ModuleType("deepfuse_fake_doctor")
    mod.run_cli = lambda args: behaviour[0](args)
    monkeypatch.setitem(sys.modules, "deepfuse_fake_doctor", mod)
    _, configure, help_ = cli.COMMANDS["doctor"]
    monkeypatch.setitem(cli.COMMANDS, "doctor", ("deepfuse_fake_doctor", configure, help_))
    return behaviour


def test_a_command_returning_none_exits_0(fake_doctor, tmp_path):
    """run_cli returning None (nothing to report) is success, exit 0; an int is passed through."""
    fake_doctor[0] = lambda args: None
    assert cli.main(["doctor", str(tmp_path)]) == 0
    fake_doctor[0] = lambda args: 3
    assert cli.main(["doctor", str(tmp_path)]) == 3


def test_ctrl_c_exits_130_with_one_line(fake_doctor, tmp_path, capsys):
    def interrupted(args):
        raise KeyboardInterrupt

    fake_doctor[0] = interrupted
    assert cli.main(["doctor", str(tmp_path)]) == 130
    assert capsys.readouterr().err.strip() == "deepfuse doctor: interrupted"


def test_a_plain_os_error_is_exit_1_in_one_line(fake_doctor, tmp_path, capsys):
    """An OSError that is no DeepfuseError (a permission denied deep in a library) is exit 1 with
    one stderr line naming the command, not a traceback."""

    def denied(args):
        raise PermissionError(13, "Permission denied", "/nowhere/x")

    fake_doctor[0] = denied
    assert cli.main(["doctor", str(tmp_path)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("deepfuse doctor: error: ") and "Permission denied" in err and "\n" not in err


def test_the_log_level_is_warning_by_default_and_restored(fake_doctor, tmp_path):
    """A command runs with the deepfuse logger at --log-level (default warning); the level before
    the command is restored after it."""
    logger = logging.getLogger("deepfuse")
    seen = []
    fake_doctor[0] = lambda args: seen.append(logger.level) or 0
    old = logger.level
    try:
        logger.setLevel(logging.CRITICAL)
        assert cli.main(["doctor", str(tmp_path)]) == 0
        assert logger.level == logging.CRITICAL
        assert cli.main(["doctor", str(tmp_path), "--log-level", "debug"]) == 0
        assert logger.level == logging.CRITICAL
    finally:
        logger.setLevel(old)
    assert seen == [logging.WARNING, logging.DEBUG]


def test_help_of_a_command_exits_0(capsys):
    assert cli.main(["doctor", "--help"]) == 0
    assert "usage: deepfuse doctor" in capsys.readouterr().out


@pytest.mark.parametrize(("command", "module", "extra"), [
    ("evaluate", "torch", "train"),
    ("export", "onnx", "train,onnx"),  # the command's extra, not the module's
    ("export", "torch", "train,onnx"),
    ("predict", "c3d", "predict"),
    ("convert", "av.container", "data"),  # a submodule of an extra's module
])  # fmt: skip
def test_install_hint_names_the_commands_extra(command, module, extra):
    hint = cli.missing_extra_message(command, ModuleNotFoundError(f"No module named {module!r}", name=module))
    assert hint is not None and hint.endswith(f"pip install 'deepfuse[{extra}]'")


def test_install_hint_is_none_for_another_module():
    assert cli.missing_extra_message("evaluate", ModuleNotFoundError("x", name="numpyx")) is None


def test_only_demo_and_reproduce_check_every_extra_up_front(monkeypatch):
    """_check_installed: the commands of CHECKED_UP_FRONT name every missing optional module;
    any other command is not checked (it needs only some of them)."""
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda m, *a: None if m in ("av", "h5py") else real(m, *a))
    assert cli._check_installed("doctor") is None
    assert cli._check_installed("train") is None
    for command in ("demo", "reproduce"):
        hint = cli._check_installed(command)
        assert hint == (f"deepfuse {command} needs PyAV (video decoding), h5py (HDF5 shards), which are not "
                        "installed: pip install 'deepfuse[all]'")  # fmt: skip
