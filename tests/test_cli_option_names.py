"""Command-line errors name the option the user typed, the Python API its parameter.

``deepfuse export W --onnx some/folder`` said ``onnx: some/folder is a folder, not a file`` and
``deepfuse predict W ROOT --out a_file`` said ``out: a_file is a file, not a folder``: the Python
parameter (``onnx``, ``out``, ``batch-size``, ``rerun``, ``device``) instead of the option
(``--onnx``, ``--out``, ``--batch-size``, ``--rerun``, ``--device``). Checks that live in
CLI-only code (``onnx_export.run_cli``) name the option directly; checks shared with the Python
API name the argument through :func:`deepfuse._argnames.argument_name`, and each command's
``run_cli`` sets its own names with :func:`deepfuse._argnames.argument_names` (as ``deepfuse
synth`` did first, tests/test_model_edges.py). ``deepfuse convert`` went the other way: its
library said ``OUT: ...``, ``--report: ...`` and ``pass overwrite=True (--overwrite)`` to Python
callers too; now ``convert(out=a_file)`` says ``out: ...`` and the command ``OUT: ...``.

Each command runs in-process through :func:`deepfuse.cli.main` on a 4-frame capture and random
tiny weights; every case fails before any real work (a few seconds for the module).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from deepfuse import _argnames
from deepfuse.cli import main as cli_main
from deepfuse.errors import ArgumentError, MissingInputError, OutputPathError


@pytest.fixture(scope="module")
def inputs(tmp_path_factory, tiny_capture_gt):
    """(capture root with ground truth, tiny weights, a scratch folder with ``a_file``, a
    non-empty folder ``a_folder`` and a folder named ``d.safetensors``), made once."""
    root, weights = tiny_capture_gt
    scratch = tmp_path_factory.mktemp("option_names") / "scratch"
    (scratch / "a_folder").mkdir(parents=True)
    (scratch / "a_folder" / "keep.txt").write_text("mine")
    (scratch / "d.safetensors").mkdir()
    (scratch / "a_file").write_text("mine")
    return root, weights, scratch


def _argv(r: Path, w: Path, s: Path, t: Path) -> dict[str, list]:
    """The command line of each case: ``r`` root, ``w`` weights, ``s`` scratch, ``t`` a fresh
    output path (tmp_path)."""
    pred = ["predict", w, r, "--no-progress"]
    live = ["live", r, "--weights", w, "--max-frames", "3", "--warmup", "0"]
    calib = ["calibrate", w, r, "--no-progress"]
    ev = ["evaluate", w, r, "--no-plots", "--no-progress"]
    conv = ["convert", r, t / "cv", "--no-progress"]
    cpu = ["--device", "cpu"]
    return {
        "export --onnx folder": ["export", w, "--onnx", s / "a_folder"],
        "export --onnx below a file": ["export", w, "--onnx", s / "a_file" / "m.onnx"],
        "export --onnx the weights": ["export", w, "--onnx", w],
        "export --batch-size": ["export", w, "--onnx", t / "m.onnx", "--batch-size", "70000"],
        "predict --out": [*pred, *cpu, "--out", s / "a_file"],
        "predict --rerun": [*pred, *cpu, "--out", t / "p", "--rerun", s / "a_folder"],
        "predict --onnx": [*pred, "--out", t / "p", "--backend", "onnx", "--onnx", t / "absent.onnx"],
        "predict --device": [*pred, "--out", t / "p", "--device", "bogus"],
        "predict --render-cameras": [*pred, *cpu, "--out", t / "p", "--render", "--render-cameras", "9"],
        "live --out": [*live, *cpu, "--out", s / "a_file"],
        "live --onnx": [*live, "--backend", "onnx", "--onnx", t / "absent.onnx"],
        "live --device": [*live, "--device", "bogus"],
        "live --render-cameras": [*live, *cpu, "--out", t / "l", "--render", "--render-cameras", "9"],
        "live --fps": [*live, *cpu, "--fps", "1e12"],
        "calibrate --out": [*calib, *cpu, "--out", s / "a_folder"],
        "calibrate --out suffix": [*calib, *cpu, "--out", t / "c.pt"],
        "calibrate WEIGHTS suffix": ["calibrate", t / "w.pt", r, "--no-progress"],
        "calibrate WEIGHTS folder": ["calibrate", s / "d.safetensors", r, "--no-progress"],
        "calibrate --device": [*calib, "--device", "bogus", "--out", t / "c.safetensors"],
        "evaluate --out": [*ev, *cpu, "--out", s / "a_file"],
        "evaluate --device": [*ev, "--device", "bogus", "--out", t / "e"],
        "evaluate --render-cameras": [*ev, *cpu, "--out", t / "e", "--render", "--render-cameras", "9"],
        "evaluate --camera-subset": [*ev, *cpu, "--out", t / "e", "--camera-subset", "a=9"],
        "live --warmup": [*live[:-2], *cpu, "--warmup", "3"],
        "convert OUT": ["convert", r, s / "a_file", "--no-progress"],
        "convert OUT below a file": ["convert", r, s / "a_file" / "sub", "--no-progress"],
        "convert --report": [*conv, "--report", s / "a_folder"],
        "convert --calibration": [*conv, "--calibration", t / "cameras.h5"],
        "convert --cameras": [*conv, "--cameras", "9"],
        "predict WEIGHTS missing": ["predict", t / "no.safetensors", r, "--no-progress", *cpu, "--out", t / "p"],
        "evaluate CHECKPOINT missing": ["evaluate", t / "no.safetensors", r, "--no-plots", *cpu, "--out", t / "e"],
        "live --weights missing": ["live", r, "--weights", t / "no.safetensors", *cpu],
        "export WEIGHTS missing": ["export", t / "no.safetensors", "--onnx", t / "m.onnx"],
        "export --onnx suffix": ["export", w, "--onnx", t / "m.txt"],
    }


#: (case, the name the line gives, exit status, what follows the name)
CASES = [
    ("export --onnx folder", "--onnx", 1, "a_folder is a folder, not a file"),
    ("export --onnx below a file", "--onnx", 1, "a_file is a file, not a folder"),
    ("export --onnx the weights", "--onnx", 2, "w.safetensors is the weights file itself"),
    ("export --batch-size", "--batch-size", 2, "expected an integer 1..65536, got 70000"),
    ("predict --out", "--out", 1, "a_file is a file, not a folder"),
    ("predict --rerun", "--rerun", 1, "a_folder is a folder, not a file"),
    ("predict --onnx", "--onnx", 1, "no ONNX file at"),
    ("predict --device", "--device", 2, "expected cpu, cuda or cuda:N, got 'bogus'"),
    ("predict --render-cameras", "--render-cameras", 2, "expected 1-4 distinct camera numbers in 1..8, got [9]"),
    ("live --out", "--out", 1, "a_file is a file, not a folder"),
    ("live --onnx", "--onnx", 1, "no ONNX file at"),
    ("live --device", "--device", 2, "expected cpu, cuda or cuda:N, got 'bogus'"),
    ("live --render-cameras", "--render-cameras", 2, "expected 1-4 distinct camera numbers in 1..8, got [9]"),
    ("live --fps", "--fps", 2, "expected a rate of 0.001 to 1e+09 Hz"),
    ("calibrate --out", "--out", 1, "a_folder is a folder, not a file"),
    ("calibrate --out suffix", "--out", 2, "expected released weights (.safetensors), got 'c.pt'"),
    ("calibrate WEIGHTS suffix", "WEIGHTS", 2, "expected released weights (.safetensors), got 'w.pt'"),
    ("calibrate WEIGHTS folder", "WEIGHTS", 1, "d.safetensors is a folder, not a file"),
    ("calibrate --device", "--device", 2, "expected cpu, cuda or cuda:N, got 'bogus'"),
    ("evaluate --out", "--out", 1, "a_file is a file, not a folder"),
    ("evaluate --device", "--device", 2, "expected cpu, cuda or cuda:N, got 'bogus'"),
    ("evaluate --render-cameras", "--render-cameras", 2, "expected 1-4 distinct camera numbers in 1..8, got [9]"),
    ("evaluate --camera-subset", "--camera-subset", 2, "subset 'a': camera numbers must be in 1..8, got [9]"),
    ("live --warmup", "--warmup", 2, "3 must be less than the 3 frames replayed (--max-frames 3)"),
    ("convert OUT", "OUT", 1, "a_file is a file, not a folder"),
    ("convert OUT below a file", "OUT", 1, "a_file is a file, not a folder"),
    ("convert --report", "--report", 1, "a_folder is a folder, not a file"),
    ("convert --calibration", "--calibration", 2, "only applies to a Human3.6M root (TotalCapture has"),
    ("convert --cameras", "--cameras", 2, "camera 9 does not exist (the calibration has 8)"),
    ("predict WEIGHTS missing", "WEIGHTS", 1, "no.safetensors: no such weights file"),
    ("evaluate CHECKPOINT missing", "CHECKPOINT", 1, "no.safetensors: no such weights file"),
    ("live --weights missing", "--weights", 1, "no.safetensors: no such weights file"),
    ("export WEIGHTS missing", "WEIGHTS", 1, "no.safetensors: no such weights file"),
    ("export --onnx suffix", "--onnx", 2, "expected an ONNX file (.onnx), got 'm.txt'"),
]


@pytest.mark.parametrize(("case", "name", "status", "rest"), CASES, ids=[c[0] for c in CASES])
def test_the_command_line_names_the_option(inputs, tmp_path, capsys, case, name, status, rest):
    argv = [str(a) for a in _argv(*inputs, tmp_path)[case]]
    rc = cli_main(argv)
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    last = err.strip().splitlines()[-1]
    assert last.startswith(f"deepfuse {argv[0]}: error: {name}: "), last
    assert rest in last and rc == status, (rc, last)
    assert list(tmp_path.iterdir()) == [], "something was written"


def test_the_python_api_names_its_parameters(inputs, tmp_path):
    """The same checks called from Python name the parameter, inside no argument_names block
    (and after a command ran: the names do not outlive its run_cli)."""
    import deepfuse as df
    from deepfuse.calibrate import calibrate_weights
    from deepfuse.data import TotalCapture
    from deepfuse.evaluation import evaluate_weights
    from deepfuse.live import replay
    from deepfuse.predict import make_backend, predict_capture, render_cameras

    root, weights, scratch = inputs
    assert cli_main(["predict", str(weights), str(root), "--out", str(scratch / "a_file"), "--device", "cpu"]) == 1
    a_file, a_folder = scratch / "a_file", scratch / "a_folder"
    with pytest.raises(OutputPathError, match=rf"^out: {a_file} is a file, not a folder$"):
        predict_capture(weights, root, a_file, device="cpu")
    with pytest.raises(OutputPathError, match=rf"^rerun: {a_folder} is a folder, not a file$"):
        predict_capture(weights, root, tmp_path / "p", device="cpu", rerun=a_folder)
    with pytest.raises(MissingInputError, match=r"^onnx: no ONNX file at "):
        predict_capture(weights, root, tmp_path / "p", backend="onnx", onnx=tmp_path / "absent.onnx")
    with pytest.raises(ArgumentError, match=r"^device: expected cpu, cuda or cuda:N, got 'bogus'$"):
        predict_capture(weights, root, tmp_path / "p", device="bogus")
    with pytest.raises(ArgumentError, match=r"^render_cameras: expected 1-4 distinct camera numbers in 1\.\.8"):
        render_cameras([9], 8)
    loaded = df.load_model(weights, "cpu")
    seq = TotalCapture(root).open(4, "walking2")
    with pytest.raises(ArgumentError, match=r"^fps: expected a rate of 0\.001 to 1e\+09 Hz"):
        replay(loaded, make_backend(loaded), seq, num_frames=2, fps=1e12, warmup=0)
    seq.close()
    with pytest.raises(OutputPathError, match=rf"^out: {a_folder} is a folder, not a file$"):
        calibrate_weights(weights, root, out=a_folder, device="cpu")
    with pytest.raises(ArgumentError, match=r"^weights: expected released weights \(\.safetensors\), got 'w\.pt'$"):
        calibrate_weights(tmp_path / "w.pt", root)
    with pytest.raises(OutputPathError, match=rf"^weights: {scratch / 'd.safetensors'} is a folder, not a file$"):
        calibrate_weights(scratch / "d.safetensors", root)
    with pytest.raises(OutputPathError, match=rf"^out: {a_file} is a file, not a folder$"):
        evaluate_weights(weights, root, out_dir=a_file, device="cpu", plots=False)
    with pytest.raises(
        ArgumentError, match=r"^camera_subsets: subset 'a': camera numbers must be in 1\.\.8, got \[9\]$"
    ):
        evaluate_weights(weights, root, out_dir=tmp_path / "e", device="cpu", plots=False, camera_subsets=["a=9"])
    assert list(tmp_path.iterdir()) == []


def test_convert_from_python_names_its_parameters(inputs, tmp_path):
    """convert() names ``out``, ``calibration``, ``cameras`` and, in its advice, ``hull_min_views``
    and ``center='gt'``; the report check (CLI-only: convert() returns the report) names
    ``report``. Inside no argument_names block, after ``deepfuse convert`` ran; nothing written."""
    from deepfuse.data import convert as cv

    root, _, scratch = inputs
    a_file, a_folder = scratch / "a_file", scratch / "a_folder"
    assert cli_main(["convert", str(root), str(a_file), "--no-progress"]) == 1
    with pytest.raises(cv.ConvertOutputError, match=rf"^out: {a_file} is a file, not a folder$"):
        cv.convert(root, a_file, progress=False)
    with pytest.raises(cv.ConvertOutputError, match=rf"^out: {a_file} is a file, not a folder$"):
        cv.convert(root, a_file / "sub", progress=False)
    with pytest.raises(ArgumentError, match=r"^calibration: only applies to a Human3\.6M root \(TotalCapture has"):
        cv.convert(root, tmp_path / "cv", calibration=tmp_path / "cameras.h5", progress=False)
    with pytest.raises(ArgumentError, match=r"^cameras: camera 9 does not exist \(the calibration has 8\)$"):
        cv.convert(root, tmp_path / "cv", cv.ConvertConfig(cameras=(9,)), progress=False)
    with pytest.raises(ArgumentError, match=r"^hull_min_views: 9 is more than the 8 cameras converted") as exc:
        cv.convert(root, tmp_path / "cv", cv.ConvertConfig(hull_min_views=9), progress=False)
    want = "(cameras): no voxel could ever be in the hull; lower hull_min_views or convert with center='gt'"
    assert str(exc.value).endswith(want) and "--" not in str(exc.value), exc.value
    with pytest.raises(cv.ConvertOutputError, match=rf"^report: {a_folder} is a folder, not a file$"):
        cv._check_report_target(a_folder)
    assert list(tmp_path.iterdir()) == []


def test_convert_advice_names_the_options_on_the_command_line(inputs, tmp_path, capsys):
    """The hull_min_views check names the options typed, its lead included (``--hull-min-views:``,
    as :data:`deepfuse.data.convert.CLI_NAMES` maps it)."""
    root = inputs[0]
    assert cli_main(["convert", str(root), str(tmp_path / "cv"), "--no-progress", "--hull-min-views", "9"]) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last == (
        "deepfuse convert: error: --hull-min-views: 9 is more than the 8 cameras converted (--cameras): no voxel "
        "could ever be in the hull; lower --hull-min-views or convert with --center gt"
    ), last
    assert list(tmp_path.iterdir()) == []


def test_argument_names_is_shared_with_synth():
    """synth's names come from the same context variable (its old import path still works), and
    one command's names replace another's only within its block."""
    from deepfuse.synth import pipeline

    assert pipeline.argument_names is _argnames.argument_names and pipeline.argument_name is _argnames.argument_name
    with _argnames.argument_names({"out": "--out"}):
        assert _argnames.argument_name("out", "out") == "--out"
        assert pipeline.argument_name("out_dir", "generate: out_dir") == "generate: out_dir"
        with pipeline.argument_names({"out_dir": "OUT"}):
            assert _argnames.argument_name("out", "out") == "out"
            assert _argnames.argument_name("out_dir", "out_dir") == "OUT"
        assert _argnames.argument_name("out", "out") == "--out"
    assert _argnames.argument_name("out", "out") == "out"
