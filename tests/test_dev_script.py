"""scripts/dev.sh's install retries: a network failure of pip is retried, any other failure is not.

The functions under test, ``retrying`` and ``pip_retrying``, are read out of the script and run by
bash with a fake pip (a shell function standing in for ``PIP``) and a ``sleep`` that only records
its argument.
"""

from __future__ import annotations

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
