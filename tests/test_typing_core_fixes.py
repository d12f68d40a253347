"""Regressions of the type-checking pass over the core modules (``python -m mypy``).

Two real defects it found: a ``MatteVideoWriter`` codec that is no video encoder crashed with a
bare ``AttributeError``, and ``evaluate_protocols`` took ``shards`` that are no path (bytes,
None) to the slow model load and then failed in ``pathlib`` with a plain ``TypeError``. The other
tests pin the behaviour of code restructured so that it type-checks, against hand-computed values.
"""

from __future__ import annotations

import errno
import zipfile

import numpy as np
import pytest

from deepfuse import metrics
from deepfuse._atomic import is_disk_full
from deepfuse._pool import run_tasks
from deepfuse.confidence import CALIBRATION_FORMAT, ConfidenceCalibration, collect_confidence
from deepfuse.errors import ArgumentError, DTypeError
from deepfuse.geometry import Camera
from deepfuse.metrics import ResultRow, Results, procrustes_align

# ------------------------------------------------------------------------------------------------
# real defects
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("codec", "kind"), [("aac", "audio"), ("mov_text", "subtitle")])
def test_matte_video_writer_rejects_a_codec_that_is_no_video_encoder(tmp_path, codec, kind):
    av = pytest.importorskip("av")
    from deepfuse.synth.writers import MatteVideoWriter

    try:
        av.codec.Codec(codec, "w")
    except Exception:
        pytest.skip(f"this PyAV build has no {codec} encoder")
    out = tmp_path / "m.mp4"
    with pytest.raises(ArgumentError, match=rf"^codec: '{codec}' is not a video encoder \({kind} codec\)$") as ei:
        MatteVideoWriter(out, 16, 16, codec=codec, pix_fmt="gray")
    assert isinstance(ei.value, ValueError)
    assert list(tmp_path.iterdir()) == []  # nothing written, no temporary left


def test_matte_video_writer_names_an_unknown_codec(tmp_path):
    """PyAV's UnknownCodecError (a bare ValueError carrying only the name) became an ArgumentError
    naming the argument; nothing is left on disk."""
    pytest.importorskip("av")
    from deepfuse.synth.writers import MatteVideoWriter

    with pytest.raises(ArgumentError, match=r"^codec: 'no_such_codec' is not an encoder this PyAV/FFmpeg build has$"):
        MatteVideoWriter(tmp_path / "m.mp4", 16, 16, codec="no_such_codec", pix_fmt="gray")
    assert list(tmp_path.iterdir()) == []


def test_write_calibration_refuses_distorted_cameras_with_an_argument_error(tmp_path):
    from deepfuse.geometry import Camera
    from deepfuse.synth.writers import write_calibration

    k = np.array([[500.0, 0.0, 32.0], [0.0, 500.0, 24.0], [0.0, 0.0, 1.0]])
    cam = Camera(k, np.eye(3), [0.0, 0.0, 3000.0], dist=(0.1,), dist_model="opencv", image_size=(64, 48), name="c1")
    with pytest.raises(ArgumentError, match=r"^write_calibration: camera c1 must be distortion- and skew-free$"):
        write_calibration(tmp_path / "calibration.cal", [cam])
    assert not (tmp_path / "calibration.cal").exists()


def test_evaluate_protocols_rejects_shards_that_are_no_path_before_the_model_load():
    from deepfuse.h36m_protocols import evaluate_protocols

    # the weights do not exist: reaching the model load would be a FileNotFoundError
    with pytest.raises(DTypeError, match=r"^shards: expected a folder path \(str or os.PathLike\), got bytes$") as ei:
        evaluate_protocols("no-such-weights.safetensors", b"shards")
    assert isinstance(ei.value, TypeError)
    with pytest.raises(DTypeError, match=r"^shards\[1\]: expected a folder path \(str or os.PathLike\), got NoneType"):
        evaluate_protocols("no-such-weights.safetensors", ["a", None])
    with pytest.raises(FileNotFoundError):  # valid shard paths still get to the model load
        evaluate_protocols("no-such-weights.safetensors", ["a", "b"])


# ------------------------------------------------------------------------------------------------
# behaviour of restructured code
# ------------------------------------------------------------------------------------------------


def test_procrustes_align_return_forms():
    pred = np.array([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])
    gt = 2.0 * pred + np.array([10.0, 20.0, 30.0])  # scale 2, no rotation, a shift
    aligned = procrustes_align(pred, gt)
    assert isinstance(aligned, np.ndarray) and aligned.shape == (1, 3, 3)
    np.testing.assert_allclose(aligned, gt, atol=1e-12)
    al, s, rot, t = procrustes_align(pred, gt, return_transform=True)
    np.testing.assert_allclose(al, gt, atol=1e-12)
    np.testing.assert_allclose(s, [2.0], atol=1e-12)
    np.testing.assert_allclose(rot, np.eye(3)[None], atol=1e-12)
    np.testing.assert_allclose(t, [[10.0, 20.0, 30.0]], atol=1e-12)


def test_joint_indices_are_ints_and_the_first_bad_one_is_named():
    assert metrics._indices([1, 2.0, np.int64(3)], "js") == (1, 2, 3)
    assert all(type(i) is int for i in metrics._indices([np.int32(4), 5.0], "js"))
    with pytest.raises(ArgumentError, match=r"^js: indices\[1\]: expected an integer joint index, got 2.5$"):
        metrics._indices([0, 2.5, "x"], "js")


def test_results_lookup_index_is_no_argument_nor_in_repr():
    rows = (ResultRow("s2", "tc21", "mpjpe", "overall", "all", 12.5, 3),)
    res = Results(rows, {"a": 1})
    assert res.get("s2") is rows[0] and res.value("s2") == 12.5
    assert res.get("s2", "tc16") is None
    assert Results(()).get("s2") is None  # no rows: no joint set to default to
    assert "_index" not in repr(res)
    with pytest.raises(TypeError):
        Results(rows, {}, {})  # _index is not an argument
    again = Results.from_dict(res.to_dict())
    assert again == res and again.get("s2") == rows[0]


def test_calibration_rows_are_float_tuples_and_a_bad_row_is_named():
    fmt = CALIBRATION_FORMAT
    cal = ConfidenceCalibration.from_dict(
        {"format": fmt, "knots": [[0.1, np.float32(0.5), 1]], "errors": [(50, 20.0, 5)]}
    )
    assert cal.knots == ((0.1, 0.5, 1.0),) and all(type(v) is float for v in cal.knots[0])
    assert cal.errors == ((50.0, 20.0, 5.0),)
    for bad in ([[0.1, 0.5], [0.2, None]], [[0.1, 0.5], "ab"], [[0.1, 0.5], 3]):
        with pytest.raises(ArgumentError, match=r"^calibration: knots: joint 1: expected a sequence of numbers"):
            ConfidenceCalibration.from_dict({"format": fmt, "knots": bad, "errors": [[1.0, 2.0], [1.0, 2.0]]})


@pytest.mark.parametrize("bad", [-1, 2.5, "3", True])
def test_collect_confidence_max_batches_is_checked_first(bad):
    with pytest.raises(ArgumentError, match=r"^max_batches: expected None or an integer >= 0"):
        collect_confidence(None, [], None, "cpu", max_batches=bad)


def test_is_disk_full_follows_the_cause_chain():
    full = OSError(errno.ENOSPC, "No space left on device")
    try:
        try:
            raise full
        except OSError as exc:
            raise RuntimeError("writing shard 3 failed") from exc
    except RuntimeError as outer:
        assert is_disk_full(outer)
    assert not is_disk_full(RuntimeError("something else"))
    assert is_disk_full(ValueError("File too large"))  # errno-less text match


def test_run_tasks_in_process_emits_per_task():
    got: list[tuple] = []

    def job(task, emit):  # workers=1 runs in this process, so a local function is fine
        emit("start", task)
        emit("end", task * 10)
        return task + 100

    run_tasks(job, [1, 2], workers=1, on_event=lambda t, k, p: got.append((t, k, p)),
              on_result=lambda t, r: got.append((t, "result", r)))  # fmt: skip
    assert got == [(1, "start", 1), (1, "end", 10), (1, "result", 101),
                   (2, "start", 2), (2, "end", 20), (2, "result", 102)]  # fmt: skip


@pytest.mark.parametrize("dist", [None, np.array([0.1, -0.05]), [0.1, -0.05]])
def test_camera_takes_array_like_or_none_distortion(dist):
    cam = Camera(np.diag([500.0, 500.0, 1.0]), np.eye(3), [0.0, 0.0, 1000.0], dist,
                 "opencv", (64, 48))  # fmt: skip
    want = [0.0] * 5 if dist is None else [0.1, -0.05, 0.0, 0.0, 0.0]
    assert cam.dist.tolist() == want


def test_write_npz_optional_expected_error_entry(tmp_path):
    from deepfuse.outputs import PoseTrack, write_npz

    joints = np.arange(2 * 3 * 3, dtype=np.float64).reshape(2, 3, 3)
    base = dict(names=("a", "b", "c"), frames=np.array([0, 1]), joints=joints,
                centers=np.zeros((2, 3)), confidence=np.ones((2, 3)))  # fmt: skip
    plain, with_err = PoseTrack(**base), PoseTrack(**base, expected_error=np.full((2, 3), 7.0))
    for track, keys in ((plain, []), (with_err, ["expected_error_mm"])):
        p = write_npz(tmp_path / f"t{len(keys)}.npz", track)
        with zipfile.ZipFile(p) as z:
            names = [n.removesuffix(".npy") for n in z.namelist()]
        assert names == ["names", "frames", "joints", "centers", "confidence", *keys]
        with np.load(p) as f:
            np.testing.assert_array_equal(f["joints"], joints)
            if keys:
                np.testing.assert_array_equal(f["expected_error_mm"], np.full((2, 3), 7.0))
