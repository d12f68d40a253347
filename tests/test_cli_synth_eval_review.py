"""Review of ``deepfuse synth`` and ``deepfuse evaluate`` misuse (CLI audit findings 3, 6, 7, 12).

- 3: an absurd ``--frames`` (99999999999) went past every check, wrote OUT/calibration.cal (or the
  Human3.6M tree) and died in numpy asking for 745 GiB; the half-written OUT, holding data without
  a record, was then refused by every later synth, even with ``--overwrite``. Now frames are
  limited to :data:`~deepfuse.synth.pipeline.MAX_FRAMES` before anything is written, and the
  record is written first, so a generation that fails half way leaves a folder synth can finish
  or clear.
- 12: a sequence name without the TotalCapture form (``wakling2``) was generated as a
  "freestyle" training sequence without a word; now an ArgumentError listing the accepted forms.
- 6: ``evaluate W sh sh`` counted every frame twice; now refused, naming the folder.
- 7: ``evaluate --mattes-root nope`` (or a file) ran to rc 0 without the MCV plot; now exit 1
  naming --mattes-root, before any evaluation.

Every test is safe with the old code too: motion generation is replaced by a function that fails
at once wherever a test must never reach it, so no huge array is ever allocated.
"""

from __future__ import annotations

import filecmp
import json
import re
from pathlib import Path

import numpy as np
import pytest

from deepfuse.cli import main as cli_main
from deepfuse.errors import ArgumentError, DeepfuseError, FormatError, MissingInputError
from deepfuse.synth import generate, motion, resolve_jobs
from deepfuse.synth import h36m as sh
from deepfuse.synth.pipeline import MAX_FRAMES
from reference import h36m_calibration_dir

TINY = {"subjects": (4,), "sequences": ["walking2"], "frames": 2, "render_scale": 0.125, "progress": False}
_HAVE_H36M = (h36m_calibration_dir() / "camera-parameters.json").is_file()


class _Reached(Exception):
    """Raised by the stand-in for motion generation: the generator got past its checks."""


@pytest.fixture
def no_motion(monkeypatch):
    """Motion generation fails at once (the old code would have allocated hundreds of GiB)."""

    def refuse(subject, name, num_frames, rng):
        raise _Reached(f"generate_motion({name!r}, {num_frames}) was reached")

    monkeypatch.setattr(motion, "generate_motion", refuse)


def _tree(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


def _one_error_line(capsys, *needles: str) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    for n in needles:
        assert n in err, (n, err)
    return err


# --- finding 3: an upper limit on frames --------------------------------------------------------
def test_max_frames_is_a_generous_fixed_limit():
    # 10^6 frames: 4.6 h at 60 Hz, far beyond any real TotalCapture / Human3.6M sequence (minutes)
    assert MAX_FRAMES == 1_000_000
    assert [j.frames for j in resolve_jobs(1, ["walking2"], 1_000_000)] == [1_000_000]  # the limit itself is fine
    assert [j.frames for j in resolve_jobs(1, ["walking2"], {"walking2": 1_000_000})] == [1_000_000]


@pytest.mark.parametrize(
    "frames, match",
    [
        (1_000_001, r"generate: frames: expected an integer in 1\.\.1000000, got 1000001 \(.*4\.6 h at 60 Hz\)"),
        (99999999999, r"generate: frames: expected an integer in 1\.\.1000000, got 99999999999"),
        (np.int64(10**12), r"generate: frames: expected an integer in 1\.\.1000000"),
        (1e12, r"generate: frames: expected an integer in 1\.\.1000000, got 1000000000000\.0"),
        ({"walking2": 10**11}, r"generate: frames\['walking2'\] \(S1 walking2\): expected an integer in 1\.\.1000000"),
    ],
)
def test_resolve_jobs_refuses_frames_above_the_limit(frames, match):
    with pytest.raises(ArgumentError, match=match):
        resolve_jobs((1,), ["walking2"], frames)


def test_generate_refuses_huge_frames_before_writing(tmp_path, no_motion):
    out = tmp_path / "big"
    with pytest.raises(ArgumentError, match="frames: expected an integer in 1..1000000, got 99999999999"):
        generate(out, **{**TINY, "frames": 99999999999})
    assert not out.exists()  # was OUT/calibration.cal, then the 745 GiB ArrayMemoryError


def test_generate_h36m_refuses_huge_frames_before_writing(tmp_path, no_motion):
    out = tmp_path / "big"
    with pytest.raises(ArgumentError, match=r"frames: expected an integer in 2\.\.1000000, got 999999999999 \(.*50 Hz"):
        sh.generate_h36m(out, subjects=(1,), actions=("Directions",), frames=999999999999, render_scale=0.05,
                         progress=False)  # fmt: skip
    assert not out.exists()
    assert sh._check_args((1,), 1_000_000, 0.5)[1] == 1_000_000


@pytest.mark.parametrize(
    "extra, low",
    [
        (["--subjects", "1", "--sequences", "walking2", "--frames", "99999999999"], 1),
        (["--dataset", "h36m", "--subjects", "1", "--frames", "999999999999"], 2),
    ],
)
def test_cli_huge_frames_is_a_usage_error_and_writes_nothing(tmp_path, capsys, no_motion, extra, low):
    out = tmp_path / "s_big"
    assert (
        cli_main(["synth", str(out), *extra, "--render-scale", "0.125" if low == 1 else "0.05", "--no-progress"]) == 2
    )
    _one_error_line(capsys, "deepfuse synth: error: --frames: ", f"expected an integer in {low}..1000000")
    assert not out.exists()


def test_a_generation_that_fails_half_way_can_be_rerun_and_overwritten(tmp_path, monkeypatch):
    """Out of memory (or Ctrl-C) after OUT was written to: the rerun of the same request completes
    the folder, byte for byte as a fresh one, and another request with overwrite=True replaces it
    (both were refused: "holds calibration.cal but no record of deepfuse synth")."""
    real = motion.generate_motion
    out, fresh = tmp_path / "half", tmp_path / "fresh"

    def oom(*args, **kw):
        raise MemoryError("Unable to allocate 745. GiB")

    monkeypatch.setattr(motion, "generate_motion", oom)
    with pytest.raises(MemoryError):
        generate(out, **TINY)
    assert (out / "calibration.cal").is_file()  # the generator had started writing
    monkeypatch.setattr(motion, "generate_motion", real)

    generate(out, **TINY, overwrite=False)  # the same request: finished in place
    generate(fresh, **TINY)
    assert _tree(out) == _tree(fresh) and len(_tree(out)) > 20
    for rel in _tree(fresh):
        if (fresh / rel).is_file() and not rel.endswith(".npz"):
            assert filecmp.cmp(out / rel, fresh / rel, shallow=False), rel
    assert "complete" not in json.loads((out / "_synth_truth/generation.json").read_text())

    monkeypatch.setattr(motion, "generate_motion", oom)
    with pytest.raises(MemoryError):
        generate(out, **{**TINY, "frames": 3}, overwrite=True)
    monkeypatch.setattr(motion, "generate_motion", real)
    with pytest.raises(ArgumentError, match="already holds another generated dataset"):
        generate(out, **TINY, overwrite=False)  # the half-written request is recorded, and it is another one
    generate(out, **{**TINY, "sequences": ["acting3"]}, overwrite=True)
    assert sorted(p.name for p in (out / "vicon" / "S4").iterdir()) == ["acting3"]


@pytest.mark.skipif(not _HAVE_H36M, reason="real H36M cameras not found")
def test_a_h36m_generation_that_fails_half_way_can_be_rerun(tmp_path, monkeypatch):
    real = motion.generate_motion
    out = tmp_path / "h"
    kw = {"subjects": (1,), "actions": ("Directions",), "frames": 2, "render_scale": 0.05, "progress": False,
          "calibration": h36m_calibration_dir()}  # fmt: skip

    def oom(*args, **kw):
        raise MemoryError("Unable to allocate")

    monkeypatch.setattr(motion, "generate_motion", oom)
    with pytest.raises(MemoryError):
        sh.generate_h36m(out, **kw)
    assert (out / "camera-parameters.json").is_file()
    monkeypatch.setattr(motion, "generate_motion", real)
    root = sh.generate_h36m(out, **kw, overwrite=True)
    truth = json.loads((root / sh.TRUTH_FILE).read_text())
    assert sorted(r["name"] for r in truth["sequences"]) == ["Directions", "Directions 1"]


# --- finding 12: sequence names without the TotalCapture form -----------------------------------
@pytest.mark.parametrize("name", ["nosuchseq", "wakling2", "walking", "walking0", "walking02", "walk2", "acting_3",
                                  "freestyle1x", "demo"])  # fmt: skip
def test_a_name_without_the_totalcapture_form_is_an_error(name):
    with pytest.raises(ArgumentError, match=rf"generate: sequences: '{name}' is no TotalCapture sequence name: "
                       r"expected rom, walking, freestyle or acting followed by a take number") as info:  # fmt: skip
        resolve_jobs((1,), ["walking2", name], 2)
    assert "demo, full, train, test" in str(info.value)  # a preset is fine alone
    with pytest.raises(ArgumentError, match=rf"sequences\[S4\]: '{name}' is no TotalCapture") as info:
        resolve_jobs((4,), {4: [name]}, 2)
    assert "preset" not in str(info.value)


def test_names_of_the_totalcapture_form_in_any_case_still_work():
    got = [
        (j.sequence, j.split) for j in resolve_jobs(1, ["Walking2", "ROM1", "acting12", "FreeStyle3", "walking10"], 2)
    ]
    assert got == [("Walking2", "test"), ("ROM1", "train"), ("acting12", "train"), ("FreeStyle3", "test"),
                   ("walking10", "train")]  # fmt: skip
    assert len(resolve_jobs((1, 4), "demo")) == 4 + 3 + 3  # S1: 4 training + 3 test, S4: 3 test
    with pytest.raises(ArgumentError, match="bad sequence name"):
        resolve_jobs(1, ["walking2/x"], 2)


def test_cli_misspelt_sequence_is_a_usage_error_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "s"
    rc = cli_main(["synth", str(out), "--subjects", "1", "--sequences", "wakling2", "--frames", "2",
                   "--render-scale", "0.125", "--no-progress"])  # fmt: skip
    assert rc == 2  # was 0, with S1 "wakling2" a freestyle training sequence
    _one_error_line(capsys, "deepfuse synth: error: --sequences: 'wakling2' is no TotalCapture sequence name",
                    "rom, walking, freestyle or acting")  # fmt: skip
    assert not out.exists()
    # a preset inside a list is a name too (it made a sequence called "demo")
    assert cli_main(["synth", str(out), "--sequences", "walking2,demo", "--frames", "2", "--no-progress"]) == 2
    _one_error_line(capsys, "--sequences: 'demo' is no TotalCapture sequence name", "or one preset alone")
    assert not out.exists()


def test_a_misspelt_sequence_is_refused_before_anything_is_generated(tmp_path, no_motion):
    with pytest.raises(ArgumentError, match="'wakling2' is no TotalCapture sequence name"):
        generate(tmp_path / "s", **{**TINY, "sequences": ["wakling2"]})
    assert not (tmp_path / "s").exists()


# --- evaluate: findings 6 and 7 -----------------------------------------------------------------
@pytest.fixture(scope="module")
def eval_inputs(tmp_path_factory):
    """(TotalCapture root: S4 walking2, 4 frames at 1/8 scale; untrained tiny fusion weights)."""
    import torch

    from deepfuse.inference import as_loaded
    from deepfuse.model import DeepFuse, DeepFuseConfig
    from deepfuse.weights import save_weights

    base = tmp_path_factory.mktemp("eval_review")
    generate(base / "tc", seed=2, **{**TINY, "frames": 4})
    torch.manual_seed(0)
    model = DeepFuse(DeepFuseConfig(num_cameras=8, input_resolution=16, voxel_size=140.0, heatmap_resolution=8,
                                    stem_channels=8, channels=16, channel_increase=8, depth=1))  # fmt: skip
    weights = save_weights(model, base / "w.safetensors", as_loaded(model).spec)
    return base / "tc", weights


def test_evaluate_refuses_the_same_folder_twice(eval_inputs, tmp_path, capsys):
    from deepfuse.evaluation import evaluate_weights

    root, weights = eval_inputs
    out = tmp_path / "f10"
    twice = f"data: '{root}' is given twice; every frame of it would be evaluated and counted twice"
    with pytest.raises(ArgumentError, match=re.escape(twice)):
        evaluate_weights(weights, [root, root], out_dir=out, device="cpu", plots=False)
    # however spelled: another spelling, a link to it
    (tmp_path / "link").symlink_to(root)
    for other in (root.parent / ".." / root.parent.name / "tc", tmp_path / "link"):
        with pytest.raises(ArgumentError, match=re.escape(f"data: '{root}' and '{other}' are the same folder")):
            evaluate_weights(weights, [str(root), other], out_dir=out, device="cpu", plots=False)
    assert not out.exists()
    assert cli_main(["evaluate", str(weights), str(root), str(root), "--out", str(out), "--no-progress"]) == 2
    _one_error_line(capsys, "deepfuse evaluate: error: data: ", f"'{root}' is given twice")
    assert not out.exists()


@pytest.mark.parametrize("kind", ["missing", "file", "empty folder"])
def test_evaluate_refuses_a_bad_mattes_root_before_evaluating(eval_inputs, tmp_path, capsys, kind):
    from deepfuse.evaluation import evaluate_weights

    root, weights = eval_inputs
    bad = tmp_path / "nope"
    if kind == "file":
        bad.write_text("x")
    elif kind == "empty folder":
        bad.mkdir()
    want = {"missing": "no such folder", "file": "a file, not a folder",
            "empty folder": "not a TotalCapture root (no calibration.cal or mattes/)"}[kind]  # fmt: skip
    out = tmp_path / "f7"
    assert cli_main(["evaluate", str(weights), str(root), "--out", str(out), "--mattes-root", str(bad),
                     "--no-progress", "--device", "cpu"]) == 1  # fmt: skip
    _one_error_line(capsys, f"deepfuse evaluate: error: --mattes-root {bad}: {want}")
    # the documented classes (evaluation._check_mattes_root): MissingInputError (a
    # FileNotFoundError) for a missing root, FormatError for a file or a folder without the layout
    error = MissingInputError if kind == "missing" else FormatError
    with pytest.raises(error, match=re.escape(f"--mattes-root {bad}: {want}")) as info:
        evaluate_weights(weights, root, out_dir=out, device="cpu", mattes_root=bad)
    assert type(info.value) is error and isinstance(info.value, DeepfuseError)
    assert not out.exists()  # nothing evaluated, no report written


def test_evaluate_with_a_good_mattes_root_still_runs(eval_inputs, tmp_path):
    from deepfuse.evaluation import evaluate_weights

    root, weights = eval_inputs
    rep = evaluate_weights(weights, root, out_dir=tmp_path / "ok", device="cpu", mattes_root=str(root), plots=False)
    assert rep.num_frames > 0 and (tmp_path / "ok" / "metrics.json").is_file()
    assert not any(k.endswith("_error") for k in rep.files), rep.files
