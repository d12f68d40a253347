"""Shared pytest configuration.

Hypothesis profiles are chosen by the ``HYPOTHESIS_PROFILE`` environment variable: ``dev`` (quick,
the default on a developer's machine), ``ci`` (more examples, no deadline; the default under CI,
``CI`` set as CI services do, see ``running_in_ci``) and ``thorough``. The variable, where set,
wins in both places.

The Human3.6M tests read the real camera calibration from ``$DEEPFUSE_H36M_CALIBRATION``, else from
the copy bundled in the package (tests/reference.py). Where it is missing they are skipped on a
developer's machine, and they fail under CI (``CI`` set, as CI services do) or when
``DEEPFUSE_H36M_CALIBRATION`` names a folder without the files. The header of every run says which.
"""

from __future__ import annotations

import os
from contextlib import contextmanager
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

from reference import H36M_CALIBRATION_FILES, h36m_calibration_dir, running_in_ci

settings.register_profile("dev", max_examples=40, deadline=None)
settings.register_profile("ci", max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("thorough", max_examples=1000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
HYPOTHESIS_PROFILE = os.environ.get("HYPOTHESIS_PROFILE") or ("ci" if running_in_ci() else "dev")
settings.load_profile(HYPOTHESIS_PROFILE)


def pytest_report_header(config) -> list[str]:
    source = "$HYPOTHESIS_PROFILE" if os.environ.get("HYPOTHESIS_PROFILE") else "CI" if running_in_ci() else "default"
    return [f"hypothesis profile: {HYPOTHESIS_PROFILE} ({source})", _calibration_header()]


def _calibration_header() -> str:
    try:
        folder = h36m_calibration_dir()
    except FileNotFoundError as exc:
        return f"h36m calibration: {exc} (the tests that need it fail)"
    found = all((folder / name).is_file() for name in H36M_CALIBRATION_FILES)
    policy = "fail under CI" if running_in_ci() else "skipped when missing (they fail under CI)"
    return f"h36m calibration: {folder} ({'found' if found else 'missing'}; {policy})"


@pytest.fixture
def figures(monkeypatch):
    """The matplotlib figures :mod:`deepfuse.plots` saves during a test, in order (each drawn by
    its save, so the boxes of its artists are final)."""
    from deepfuse import plots

    kept = []
    save = plots._save

    def keep(fig, path, dpi):
        out = save(fig, path, dpi)
        kept.append(fig)
        return out

    monkeypatch.setattr(plots, "_save", keep)
    return kept


@pytest.fixture
def tc_mini(tmp_path) -> Path:
    """A writable copy of the miniature TotalCapture tree ``tests/fixtures/tc_mini``."""
    import shutil

    dst = tmp_path / "tc"
    shutil.copytree(Path(__file__).parent / "fixtures" / "tc_mini", dst)
    return dst


def _snapshot(*paths) -> dict[str, tuple[int, int]]:
    """``{path: (size, mtime_ns)}`` of every file at or below ``paths``; ``(-1, 0)`` for a folder."""
    entries = [q for p in map(Path, paths) for q in [p, *sorted(p.rglob("*"))]]
    return {str(q): (q.stat().st_size, q.stat().st_mtime_ns) if q.is_file() else (-1, 0) for q in entries}


@contextmanager
def _unchanged(*paths):
    """Fail at teardown when a test changed, added or removed a file of a shared input."""
    before = _snapshot(*paths)
    yield
    after = _snapshot(*paths)
    changed = sorted(k for k in before.keys() | after.keys() if before.get(k) != after.get(k))
    assert not changed, f"a test changed the shared inputs: {changed[:5]}"


@pytest.fixture(scope="session")
def tiny_weights_file(tmp_path_factory):
    """Random weights of the tiny 8-camera network (16^3 grid, 140 mm voxels, IMU inputs), saved
    once per run as a safetensors file. Shared by every module that asks: tests must not change it."""
    from test_predict import tiny_weights

    path = tiny_weights(tmp_path_factory.mktemp("tiny_weights") / "w.safetensors")
    with _unchanged(path):
        yield path


@pytest.fixture(scope="session")
def tiny_capture(tmp_path_factory, tiny_weights_file):
    """``(root, weights)``: a 4-frame TotalCapture-layout capture of S4 walking2 without ``vicon/``
    (nothing to score against) and :func:`tiny_weights_file`. Made once per run; tests must write
    only under their own ``tmp_path``."""
    from test_predict import tiny_root

    root = tiny_root(tmp_path_factory.mktemp("tiny_capture"), frames=4)
    with _unchanged(root):
        yield root, tiny_weights_file


@pytest.fixture(scope="session")
def tiny_capture_gt(tmp_path_factory, tiny_weights_file):
    """``(root, weights)`` as :func:`tiny_capture`, with the ground truth (``vicon/``) kept."""
    from test_predict import tiny_root

    root = tiny_root(tmp_path_factory.mktemp("tiny_capture_gt"), frames=4, keep_vicon=True)
    with _unchanged(root):
        yield root, tiny_weights_file
