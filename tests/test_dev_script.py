"""scripts/dev.sh's install guards: a network failure of pip is retried, any other failure is not,
and a first install that cannot fit on the disk stops before anything is downloaded.

The functions under test, ``retrying``, ``pip_retrying`` and ``check_disk``, are read out of the
script and run by bash with a fake pip (a shell function standing in for ``PIP``), a ``sleep`` that
only records its argument and a ``df`` that reports a chosen free space.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "dev.sh"

pytestmark = pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")


def _function(name: str) -> str:
    text = SCRIPT.read_text()
    m = re.search(rf"^{name}\(\) \{{\n.*?^\}}\n", text, re.M | re.S)
    assert m, f"{name} not found in {SCRIPT}"
    return m.group(0)


def _run(fake_pip_body: str, tmp_path: Path) -> tuple[int, str, int, list[str]]:
    """Run pip_retrying with a fake pip; returns (exit code, output, pip calls, sleeps)."""
    calls = tmp_path / "calls"
    sleeps = tmp_path / "sleeps"
    calls.write_text("")
    sleeps.write_text("")
    prog = f"""
set -euo pipefail
{_function("retrying")}
{_function("pip_retrying")}
sleep() {{ echo "$1" >> {sleeps}; }}
fake_pip() {{
  echo x >> {calls}
  n=$(wc -l < {calls})
  {fake_pip_body}
}}
PIP=(fake_pip)
pip_retrying -e ".[all,dev]"
"""
    p = subprocess.run(["bash", "-c", prog], capture_output=True, text=True, timeout=60)
    n_calls = len(calls.read_text().split())
    return p.returncode, p.stdout + p.stderr, n_calls, sleeps.read_text().split()


def test_a_cut_off_download_is_tried_again_until_it_succeeds(tmp_path):
    # the failure CI saw: pip's own resume attempts exhausted on a large CUDA wheel
    body = """if [ "$n" -lt 3 ]; then
    echo "WARNING: Connection interrupted while downloading."
    echo "error: incomplete-download"
    return 1
  fi
  echo installed"""
    rc, out, n, sleeps = _run(body, tmp_path)
    assert rc == 0, out
    assert n == 3
    assert sleeps == ["30", "60"]
    assert "installed" in out
    assert out.count("failed on the network") == 2


def test_a_network_failure_that_persists_fails_after_three_attempts(tmp_path):
    body = """echo "ReadTimeoutError: HTTPSConnectionPool(host='files.pythonhosted.org'): Read timed out."
  return 2"""
    rc, out, n, sleeps = _run(body, tmp_path)
    assert rc == 2, out
    assert n == 3
    assert sleeps == ["30", "60"]


@pytest.mark.parametrize(
    "message",
    [
        "ERROR: ResolutionImpossible: for help visit https://pip.pypa.io/",
        "error: failed to run custom build command for `pyo3-build-config`",
        "ERROR: No matching distribution found for torch==99.0",
    ],
)
def test_other_failures_stop_at_once(tmp_path, message):
    rc, out, n, sleeps = _run(f'echo "{message}"; return 1', tmp_path)
    assert rc == 1, out
    assert n == 1
    assert sleeps == []


def test_success_first_time_makes_one_call(tmp_path):
    rc, out, n, sleeps = _run("echo installed", tmp_path)
    assert (rc, n, sleeps) == (0, 1, [])


def _check_disk(tmp_path: Path, free_kib: int, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """Run check_disk on a venv path below ``tmp_path`` with a ``df`` that reports ``free_kib``."""
    prog = f"""
set -euo pipefail
{_function("check_disk")}
df() {{
  echo "Filesystem 1024-blocks Used Available Capacity Mounted on"
  echo "/dev/fake 999999999 1 {free_kib} 1% $2"
}}
check_disk {tmp_path}/not/yet/.venv
"""
    return subprocess.run(
        ["bash", "-c", prog], capture_output=True, text=True, timeout=60, env={**os.environ, **(env or {})}
    )


def test_a_first_install_without_room_stops_before_anything_is_made(tmp_path):
    """A disk with 2.5 GiB free cannot take the 6.8 GiB install: check_disk fails, naming the
    venv, the room needed and the room free, and how to go on; the venv folder is not created."""
    p = _check_disk(tmp_path, int(2.5 * 1024 * 1024))
    assert p.returncode == 1, p.stdout + p.stderr
    assert f"into {tmp_path}/not/yet/.venv needs about 8 GiB free" in p.stderr
    assert "only 2.5 GiB is free there" in p.stderr and "DEEPFUSE_VENV" in p.stderr
    assert not (tmp_path / "not").exists()


@pytest.mark.parametrize(("free_gib", "need", "rc"), [(8, None, 0), (7.9, None, 1), (3, "2", 0), (3, "4", 1)])
def test_check_disk_compares_the_free_room_with_the_need(tmp_path, free_gib, need, rc):
    """8 GiB free pass the default need of 8, 7.9 do not; DEEPFUSE_MIN_FREE_GIB sets another."""
    env = {} if need is None else {"DEEPFUSE_MIN_FREE_GIB": need}
    p = _check_disk(tmp_path, int(free_gib * 1024 * 1024), env)
    assert p.returncode == rc, p.stdout + p.stderr
    assert ("GiB is free there" in p.stderr) == (rc == 1)


def test_check_disk_looks_at_the_disk_of_the_nearest_existing_folder(tmp_path):
    """df is asked about the deepest folder of the venv's path that exists (the venv itself does
    not, before the first install)."""
    (tmp_path / "not").mkdir()
    prog = f"""
set -euo pipefail
{_function("check_disk")}
df() {{ echo "$2" > {tmp_path}/asked; echo header; echo "/dev/fake 1 1 99999999 1% /"; }}
check_disk {tmp_path}/not/yet/.venv
"""
    subprocess.run(["bash", "-c", prog], check=True, timeout=60)
    assert (tmp_path / "asked").read_text().strip() == str(tmp_path / "not")
