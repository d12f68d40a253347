"""What a source distribution carries, and that the three version numbers agree.

``maturin sdist`` (about a second, offline: ``CARGO_NET_OFFLINE=true``, the crates already fetched
for the extension the other tests import) builds the sdist of this checkout into a temporary
folder. It must carry every file git tracks under ``crates/`` and ``python/deepfuse/`` (the
crate, the package with ``_ext.pyi``, ``py.typed`` and the bundled Human3.6M calibration), byte
for byte, and the workspace ``Cargo.toml``, ``Cargo.lock``, ``LICENSE`` and ``README.md``; and
nothing built or local: no compiled extension, ``__pycache__``, ``target/``, ``.venv/``,
``runs/``. Its ``PKG-INFO`` must state what ``pyproject.toml`` declares. Skipped where maturin,
cargo or git is missing (a checkout without the developer tools). Installing the sdist (which
compiles the crate, minutes) is not tested here.
"""

from __future__ import annotations

import email.parser
import os
import shutil
import subprocess
import sys
import tarfile
import tomllib
from pathlib import Path

import pytest

import deepfuse

REPO = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))
CRATE = tomllib.loads((REPO / "crates" / "voxelizer" / "Cargo.toml").read_text(encoding="utf-8"))

#: where an sdist member must not be (path parts) and what it must not end with
FORBIDDEN_PARTS = {"target", ".venv", "runs", "__pycache__", ".git", ".hypothesis", ".pytest_cache", ".mypy_cache"}
FORBIDDEN_SUFFIXES = (".so", ".pyd", ".dylib", ".pyc", ".whl", ".safetensors", ".pt", ".npz")
#: the sdist is about 0.65 MB; far more means data or build output slipped in
MAX_SDIST_BYTES = 3_000_000


def _tool(name: str) -> str | None:
    """``name`` next to the running interpreter (the project's virtual environment), else on PATH."""
    beside = Path(sys.executable).parent / name
    return str(beside) if beside.is_file() else shutil.which(name)


def test_versions_agree():
    version = PYPROJECT["project"]["version"]
    assert CRATE["package"]["version"] == version, "crates/voxelizer/Cargo.toml and pyproject.toml versions differ"
    assert deepfuse.__version__ == version, "deepfuse.__version__ and pyproject.toml's version differ"


@pytest.fixture(scope="module")
def sdist(tmp_path_factory) -> Path:
    maturin = _tool("maturin")
    if maturin is None or shutil.which("cargo") is None:
        pytest.skip("maturin or cargo not installed (pip install '.[dev]' and a Rust toolchain)")
    out = tmp_path_factory.mktemp("sdist")
    env = {**os.environ, "CARGO_NET_OFFLINE": "true"}
    done = subprocess.run(
        [maturin, "sdist", "--out", str(out)], cwd=REPO, env=env, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, f"maturin sdist failed:\n{done.stdout}\n{done.stderr}"
    (path,) = out.glob("*.tar.gz")
    return path


def _tracked(*folders: str) -> list[str]:
    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("not a git checkout")
    done = subprocess.run(
        ["git", "ls-files", "-z", "--", *folders], cwd=REPO, capture_output=True, check=True, timeout=60
    )
    return [p for p in done.stdout.decode().split("\0") if p and (REPO / p).is_file()]


def _members(path: Path) -> dict[str, tarfile.TarInfo]:
    """The sdist's files by their path in the checkout (the ``deepfuse-<version>/`` prefix removed)."""
    prefix = f"{PYPROJECT['project']['name']}-{PYPROJECT['project']['version']}/"
    with tarfile.open(path) as tar:
        members = tar.getmembers()
    outside = [m.name for m in members if not m.name.startswith(prefix)]
    assert not outside, f"sdist members outside {prefix}: {outside}"
    return {m.name[len(prefix) :]: m for m in members if m.isfile()}


def test_sdist_carries_the_sources_byte_for_byte(sdist):
    members = _members(sdist)
    wanted = ["Cargo.toml", "Cargo.lock", "LICENSE", "README.md", "pyproject.toml", *_tracked("crates", "python")]
    assert "python/deepfuse/_ext.pyi" in wanted and "python/deepfuse/py.typed" in wanted
    assert any(p.startswith("python/deepfuse/data/h36m_calibration/") for p in wanted)
    missing = [p for p in wanted if p not in members]
    assert not missing, f"{sdist.name} lacks {missing}"
    with tarfile.open(sdist) as tar:
        for p in wanted:
            data = tar.extractfile(members[p])
            assert data is not None and data.read() == (REPO / p).read_bytes(), f"{p} differs in {sdist.name}"


def test_sdist_carries_nothing_built_or_local(sdist):
    members = _members(sdist)
    bad = [p for p in members if FORBIDDEN_PARTS & set(Path(p).parts) or p.endswith(FORBIDDEN_SUFFIXES)]
    assert not bad, f"{sdist.name} carries build output or local files: {bad}"
    assert sdist.stat().st_size < MAX_SDIST_BYTES, f"{sdist.name} is {sdist.stat().st_size} bytes"
    big = {p: m.size for p, m in members.items() if m.size > 500_000}
    assert not big, f"{sdist.name} carries large files: {big}"


def test_sdist_metadata_is_what_pyproject_declares(sdist):
    project = PYPROJECT["project"]
    prefix = f"{project['name']}-{project['version']}/"
    with tarfile.open(sdist) as tar:
        raw = tar.extractfile(prefix + "PKG-INFO")
        assert raw is not None
        info = email.parser.BytesParser().parse(raw, headersonly=True)
    assert info["Name"] == project["name"] and info["Version"] == project["version"]
    assert info["License-Expression"] == project["license"]
    assert info.get_all("License-File") == project["license-files"]
    assert info["Requires-Python"] == project["requires-python"]
    assert set(info.get_all("Provides-Extra")) == set(project["optional-dependencies"])
    core = [r for r in info.get_all("Requires-Dist") if "extra ==" not in r]
    assert core == project["dependencies"], "the core (no extra) must need exactly what pyproject.toml lists"
