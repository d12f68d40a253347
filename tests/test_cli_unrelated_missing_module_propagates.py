"""A missing module that is not one of the optional extras (python/deepfuse/cli.py, ``_run``):
a command whose import fails on such a module (a packaging bug, not a missing extra) is not
turned into an install hint or an exit status; the ModuleNotFoundError propagates unchanged. A
missing extra of the same command is still the one-line hint with exit 1 (the contrast case).
The command module is a stand-in (as in tests/test_cli_dispatch.py).
"""

from __future__ import annotations

import sys
import types

import pytest

from deepfuse import cli


@pytest.fixture()
def doctor_raising(monkeypatch):
    raised: list[BaseException] = []

    def run_cli(args):
        raise raised[0]

    mod = types.ModuleType("deepfuse_fake_doctor_mnf")
    mod.run_cli = run_cli
    monkeypatch.setitem(sys.modules, "deepfuse_fake_doctor_mnf", mod)
    _, configure, help_ = cli.COMMANDS["doctor"]
    monkeypatch.setitem(cli.COMMANDS, "doctor", ("deepfuse_fake_doctor_mnf", configure, help_))
    return raised


def test_a_missing_module_that_is_no_extra_propagates(doctor_raising, tmp_path, capsys):
    doctor_raising.append(ModuleNotFoundError("No module named 'numpyx'", name="numpyx"))
    with pytest.raises(ModuleNotFoundError, match="numpyx"):
        cli.main(["doctor", str(tmp_path)])
    assert capsys.readouterr().err == ""


def test_a_missing_extra_is_the_install_hint_and_exit_1(doctor_raising, tmp_path, capsys):
    doctor_raising.append(ModuleNotFoundError("No module named 'av'", name="av"))
    assert cli.main(["doctor", str(tmp_path)]) == 1
    err = capsys.readouterr().err.strip()
    assert err == "deepfuse doctor needs PyAV (video decoding), which is not installed: pip install 'deepfuse[data]'"
