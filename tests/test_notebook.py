"""examples/quickstart.ipynb runs from top to bottom (nbclient, a real IPython kernel), so it never rots.

The notebook makes its own tiny synthetic capture; the test passes tiny untrained weights through
``DEEPFUSE_QUICKSTART_WEIGHTS`` so that it does not depend on a demo run. Any cell that raises
fails the test (nbclient raises ``CellExecutionError``).
"""

from __future__ import annotations

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient
from nbclient.exceptions import CellExecutionError

from test_predict import tiny_weights

NOTEBOOK = Path(__file__).resolve().parents[1] / "examples" / "quickstart.ipynb"


def _run(nb, cwd):
    NotebookClient(nb, timeout=120, kernel_name="python3", resources={"metadata": {"path": str(cwd)}}).execute()
    return nb


def test_quickstart_notebook_runs(tmp_path, monkeypatch):
    monkeypatch.setenv("DEEPFUSE_QUICKSTART_WEIGHTS", str(tiny_weights(tmp_path / "w.safetensors")))
    scratch = tmp_path / "tmp"  # the notebook's tempfile.mkdtemp work folder, kept out of the system's
    scratch.mkdir()
    monkeypatch.setenv("TMPDIR", str(scratch))
    nb = _run(nbformat.read(NOTEBOOK, as_version=4), tmp_path)
    assert [p.name[:20] for p in scratch.iterdir()] == ["deepfuse-quickstart-"]
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and all(c.get("execution_count") for c in code)  # every cell ran
    assert not [o for c in code for o in c.outputs if o.output_type == "error"]
    text = "\n".join(o.get("text", "") for c in code for o in c.outputs if o.output_type == "stream")
    assert "8 cameras" in text and "MPJPE" in text and "(8, 21, 3)" in text
    images = [o for c in code for o in c.outputs if "image/png" in o.get("data", {})]
    assert len(images) >= 3  # MCV slices, skeletons, error per joint


def test_a_failing_cell_fails_the_run(tmp_path):
    """The check above can fail: a notebook whose cell raises does not execute quietly."""
    nb = nbformat.v4.new_notebook()
    nb.cells = [nbformat.v4.new_code_cell("x = 1"), nbformat.v4.new_code_cell("raise ValueError('broken cell')")]
    with pytest.raises(CellExecutionError, match="broken cell"):
        _run(nb, tmp_path)
