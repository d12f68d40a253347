"""Model and inference edges, the shared integer checker, and the synth messages a command line
sees (helper H4):

- ``DeepFuse`` on an empty batch (B = 0) failed inside ``soft_argmax_3d`` / ``hard_argmax_3d``
  with torch's "cannot reshape tensor of 0 elements into shape [0, 21, -1]"; it now returns
  outputs of the documented shapes with B = 0.
- ``model_input`` given a collated batch without an ``mcv`` key raised a bare ``KeyError: 'mcv'``.
- One integer checker (``deepfuse._validate.check_int``) behind ``DeepFuseConfig``'s integer
  fields, ``synth.pipeline`` (frames, workers, crf, chunk) and ``as_int``: bools refused (a 0-d
  bool array was taken as 1), numpy integers and 0-d integer arrays accepted everywhere, and a
  huge integer no longer breaks the message (``repr`` of one past 4300 digits raised ValueError).
- ``synth.argument_names``: the generators' errors name the option the user typed (``OUT``,
  ``--sequences``, ``--overwrite``, ...) instead of the Python parameter.
- The public torch helpers of ``deepfuse.model`` check their inputs (fuzz audit): a ``theta`` of
  None, a complex or huge one, bool / complex / empty heatmaps, ``resolution=2**70`` and numpy
  arrays given to the losses raised torch's own TypeError / RuntimeError / IndexError (or asked
  for terabytes); they raise the library's errors naming the argument, and valid input gives
  the results it gave.
"""

from __future__ import annotations

import json
import math
from fractions import Fraction

import numpy as np
import pytest
import torch

from deepfuse import skeleton
from deepfuse._validate import as_bool, as_int, check_int
from deepfuse.errors import ArgumentError, DeepfuseError, DTypeError, FormatError, ShapeError, UnknownKeyError
from deepfuse.inference import model_input
from deepfuse.model import (
    DeepFuse,
    DeepFuseConfig,
    bone_volumes,
    gaussian_heatmaps,
    hard_argmax_3d,
    heatmap_mse_loss,
    pose_loss,
    soft_argmax_3d,
)
from deepfuse.sample import InputSpec
from deepfuse.synth import h36m as sh
from deepfuse.synth.cli import CLI_NAMES
from deepfuse.synth.pipeline import argument_name, argument_names, check_frames, generate, resolve_jobs

TINY = dict(num_cameras=2, input_resolution=8, voxel_size=100.0, heatmap_resolution=4, stem_channels=4, stem_stride=1,
            channels=4, channel_increase=2, depth=1, num_blocks=1)  # fmt: skip
SYNTH = {"subjects": (4,), "sequences": ["walking2"], "frames": 2, "render_scale": 0.125, "progress": False}


# ------------------------------------------------------------------------------------------------
# 1. DeepFuse on an empty batch
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kw", [dict(head="soft"), dict(head="hard"), dict(head="fc"), dict(vision_only=True),
                                dict(soft_bones=True)])  # fmt: skip
@pytest.mark.parametrize("training", [False, True])
def test_forward_of_an_empty_batch_gives_empty_outputs(kw, training):
    torch.manual_seed(0)
    cfg = DeepFuseConfig(**TINY, **kw)
    net = DeepFuse(cfg).train(training)
    out = net(torch.zeros(0, 2, 8, 8, 8, dtype=torch.uint8), torch.zeros(0, 13, 3))
    shapes = {k: tuple(v.shape) for k, v in out.items()}
    assert shapes == {"j1": (0, 21, 3), "j2": (0, 21, 3), "heatmaps1": (0, 21, 4, 4, 4),
                      "heatmaps2": (0, 21, 4, 4, 4), "bones": (0, 13, 4, 4, 4)}  # fmt: skip
    assert all(v.dtype == torch.float32 for v in out.values())
    # the same network on one sample still works (nothing was left in a bad state)
    one = net.eval()(torch.ones(1, 2, 8, 8, 8, dtype=torch.uint8), torch.tensor([[[0.0, 0.0, 1.0]] * 13]))
    assert one["j2"].shape == (1, 21, 3) and bool(torch.isfinite(one["j2"]).all())


def test_argmax_heads_of_an_empty_batch():
    h = torch.zeros(0, 3, 4, 5, 6)
    assert soft_argmax_3d(h).shape == (0, 3, 3) and soft_argmax_3d(h).dtype == torch.float32
    assert soft_argmax_3d(h.double()).dtype == torch.float64
    assert hard_argmax_3d(h).shape == (0, 3, 3) and hard_argmax_3d(h).dtype == torch.float32


def test_argmax_heads_unchanged_for_a_batch():
    """Against a plain numpy soft-argmax (softmax over all voxels, expected index per axis) and a
    hand-placed maximum, on a non-cubic grid so that the axes cannot be mixed up."""
    rng = np.random.default_rng(3)
    h = rng.normal(size=(2, 3, 4, 5, 6))
    w = np.exp(2.0 * (h - h.max(axis=(2, 3, 4), keepdims=True)))
    w /= w.sum(axis=(2, 3, 4), keepdims=True)
    i, j, k = np.meshgrid(np.arange(4), np.arange(5), np.arange(6), indexing="ij")
    want = np.stack([(w * g).sum(axis=(2, 3, 4)) for g in (i, j, k)], axis=-1)
    np.testing.assert_allclose(soft_argmax_3d(torch.from_numpy(h), theta=2.0).numpy(), want, rtol=0, atol=1e-12)
    peak = torch.zeros(1, 2, 4, 5, 6)
    peak[0, 0, 3, 1, 5] = 1.0
    peak[0, 1, 0, 4, 2] = 1.0
    assert hard_argmax_3d(peak).tolist() == [[[3.0, 1.0, 5.0], [0.0, 4.0, 2.0]]]


# ------------------------------------------------------------------------------------------------
# 2. model_input: a collated batch without "mcv"
# ------------------------------------------------------------------------------------------------

SPEC = InputSpec(resolution=8, voxel_size=100.0, num_cameras=2, bone_directions=skeleton.IMU_BONE_DIRECTION.tolist())


def test_model_input_names_a_missing_mcv_key():
    cfg = DeepFuseConfig(**TINY)
    batch = {"bone_dirs": torch.zeros(1, 13, 3), "center": np.zeros((1, 3)), "yaw": np.zeros(1)}
    with pytest.raises(UnknownKeyError) as exc:
        model_input(batch, SPEC, cfg, "cpu")
    assert str(exc.value) == (
        "model_input: the batch has no 'mcv' key (the volumes, (B, K, R, R, R)); its keys are "
        "['bone_dirs', 'center', 'yaw']"
    )
    assert isinstance(exc.value, KeyError) and isinstance(exc.value, DeepfuseError)  # except KeyError still works
    with pytest.raises(DTypeError, match=r"^model_input: mcv: expected a tensor or numeric array, got NoneType$"):
        model_input({**batch, "mcv": None}, SPEC, cfg, "cpu")


def test_model_input_of_a_collated_numpy_batch_is_unchanged():
    """A numpy ``mcv`` (not a tensor) gives the same input as before: float32 volumes, the mean of
    each 2^3 block when the spec's grid is twice the model's (computed here in numpy)."""
    cfg = DeepFuseConfig(
        **{**TINY, "input_resolution": 4, "heatmap_resolution": 2, "depth": 0, "fc_pool": 1, "voxel_size": 200.0}
    )
    vol = (np.random.default_rng(1).random((1, 2, 8, 8, 8)) > 0.5).astype(np.uint8)
    inp = model_input({"mcv": vol, "bone_dirs": np.zeros((1, 13, 3))}, SPEC, cfg, "cpu")
    want = vol.reshape(1, 2, 4, 2, 4, 2, 4, 2).astype(np.float64).mean(axis=(3, 5, 7))
    assert inp.mcv.dtype == torch.float32
    np.testing.assert_allclose(inp.mcv.numpy(), want, rtol=0, atol=1e-7)


# ------------------------------------------------------------------------------------------------
# 3. One integer checker
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("value", [3, np.int64(3), np.uint8(3), np.int32(3), 3.0, np.float32(3.0), np.array(3),
                                   np.array(3.0), Fraction(6, 2)])  # fmt: skip
def test_check_int_accepts_integers_and_integral_numbers(value):
    got = check_int(value, "n", 1, 5)
    assert got == 3 and type(got) is int


@pytest.mark.parametrize("value", [True, False, np.True_, np.False_, np.array(True), None, "3", b"3", 3j, [3],
                                   np.array([3]), object()])  # fmt: skip
def test_check_int_refuses_bools_and_non_numbers_as_dtype_errors(value):
    with pytest.raises(DTypeError, match=r"^n: expected an integer >= 0, got "):
        check_int(value, "n", 0)


@pytest.mark.parametrize("value", [2.5, math.nan, math.inf, -math.inf, -1, 6, np.int64(6), 6.0])
def test_check_int_refuses_fractions_and_out_of_range_values(value):
    with pytest.raises(ArgumentError, match=r"^n: expected an integer in 0\.\.5, got "):
        check_int(value, "n", 0, 5)


def test_check_int_messages():
    with pytest.raises(ArgumentError, match=r"^n: expected an integer, got 0\.5$"):
        check_int(0.5, "n")
    with pytest.raises(ArgumentError, match=r"^n: expected an integer <= 4, got 5$"):
        check_int(5, "n", high=4)
    with pytest.raises(ArgumentError, match=r"^x: must be a positive integer, got 0$"):
        check_int(0, "x", 1, requirement="must be a positive integer")
    with pytest.raises(DTypeError, match=r"^all of it$"):
        check_int(None, "x", message="all of it")
    # a huge integer is fine where there is no upper bound, and named by its size where refused
    assert check_int(10**5000, "n", 1) == 10**5000
    with pytest.raises(ArgumentError, match=r"^n: expected an integer in 1\.\.5, got an integer of about 5001 digits$"):
        check_int(10**5000, "n", 1, 5)


def test_as_int_keeps_its_single_error_class_and_refuses_0d_bool_arrays():
    assert as_int(np.array(4), "k", minimum=1) == 4
    for bad in ("4", None, True, np.array(True)):  # np.array(True) was taken as 1
        with pytest.raises(ArgumentError, match=r"^k: expected an integer >= 1, got "):
            as_int(bad, "k", minimum=1)
    assert as_bool(np.array(True), "flag") is True and as_bool(np.array(False), "flag") is False  # still bools


@pytest.mark.parametrize("field", ["num_cameras", "channels", "fc_pool", "depth"])
def test_config_integer_fields_take_numpy_integers_and_refuse_bools(field):
    base = DeepFuseConfig(**TINY)
    value = getattr(base, field)
    for given in (np.int64(value), np.array(value), float(value)):  # np.array(...) was a DTypeError
        got = getattr(DeepFuseConfig(**{**TINY, field: given}), field)
        assert got == value and type(got) is int
    for bad in (np.True_, np.array(True)):
        with pytest.raises(DTypeError, match=rf"^DeepFuseConfig\.{field}: must be a "):
            DeepFuseConfig(**{**TINY, field: bad})


def test_synth_integers_take_numpy_integers_and_refuse_bools(tmp_path):
    assert check_frames(np.int16(7), "frames") == 7 and check_frames(np.array(7), "frames") == 7
    with pytest.raises(DTypeError, match=r"^frames: expected an integer >= 1, got array\(True\)$"):
        check_frames(np.array(True), "frames")
    out = tmp_path / "never"
    for name, bad in (("workers", True), ("crf", np.True_), ("chunk", np.array(True))):
        with pytest.raises(DTypeError, match=rf"^generate: {name}: expected an integer"):
            generate(out, **SYNTH, **{name: bad})
    assert not out.exists()  # refused before anything was written


def test_frames_far_beyond_the_limit_name_the_argument():
    """``repr`` of an integer past 4300 digits raises ValueError: the message raised that instead."""
    with pytest.raises(ArgumentError, match=r"^generate: frames: expected an integer in 1\.\.1000000, got an integer"):
        resolve_jobs(1, ["walking2"], 10**5000)


# ------------------------------------------------------------------------------------------------
# 4. Messages through a command line: argument_names
# ------------------------------------------------------------------------------------------------


def test_argument_names_is_scoped():
    assert argument_name("out_dir", "generate: out_dir") == "generate: out_dir"
    with argument_names({"out_dir": "OUT"}):
        assert argument_name("out_dir", "generate: out_dir") == "OUT"
        assert argument_name("crf", "generate: crf") == "generate: crf"  # not named: the Python name
        with argument_names({"crf": "--crf"}):
            assert argument_name("crf", "generate: crf") == "--crf"
            assert argument_name("out_dir", "x") == "x"  # an inner block replaces the names
        assert argument_name("out_dir", "x") == "OUT"
    with pytest.raises(RuntimeError), argument_names({"out_dir": "OUT"}):
        raise RuntimeError
    assert argument_name("out_dir", "generate: out_dir") == "generate: out_dir"  # reset after an error too


def test_out_dir_is_named_as_the_caller_names_it(tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("")
    with pytest.raises(ArgumentError, match=rf"^generate: out_dir: {afile} is a file, not a folder"):
        generate(afile, **SYNTH)
    with argument_names(CLI_NAMES), pytest.raises(ArgumentError, match=rf"^OUT: {afile} is a file, not a folder"):
        generate(afile, **SYNTH)
    with argument_names(CLI_NAMES), pytest.raises(ArgumentError, match=rf"^OUT: {afile} is a file, not a folder"):
        sh.generate_h36m(afile, subjects=(1,), actions=("Directions",), frames=2, progress=False)


def test_sequence_errors_name_the_option():
    with argument_names(CLI_NAMES):
        with pytest.raises(ArgumentError, match=r"^--sequences: sequence 'walking2' is given twice for S1$"):
            resolve_jobs([1], ["walking2", "walking2"], 2)
        with pytest.raises(
            ArgumentError,
            match=r"^--sequences: no sequences to generate: the preset 'train' has sequences only for the seen "
            r"subjects S1, S2, S3, and --subjects is 4, 5$",
        ):
            resolve_jobs([4, 5], "train", 2)
    # the Python API keeps its names
    with pytest.raises(ArgumentError, match=r"^generate: sequences: sequence 'walking2' is given twice for S1$"):
        resolve_jobs([1], ["walking2", "walking2"], 2)
    with pytest.raises(ArgumentError, match=r"^generate: sequences: no sequences to generate: the preset 'train'"):
        resolve_jobs([4], "train", 2)


def test_h36m_errors_name_the_options():
    with argument_names(CLI_NAMES):
        with pytest.raises(ArgumentError, match=r"^--subjects: expected some of \[1, 5, 6, 7, 8, 9, 11\]"):
            sh._check_args([2], 2, 0.5)
        with pytest.raises(ArgumentError, match=r"^--sequences: unknown Human3\.6M action 'foo'"):
            sh.sequence_names(1, ["foo"])
    with pytest.raises(ArgumentError, match=r"^actions: unknown Human3\.6M action 'foo'"):
        sh.sequence_names(1, ["foo"])


def test_calibration_hint_names_the_option(tmp_path):
    with pytest.raises(FormatError, match=r"\(pass calibration=<folder with the real Human3\.6M"):
        sh.find_calibration_dir(tmp_path)
    with argument_names(CLI_NAMES), pytest.raises(FormatError, match=r"\(pass --calibration <folder with the real"):
        sh.find_calibration_dir(tmp_path)


def test_another_dataset_in_out_names_the_overwrite_option(tmp_path):
    out = tmp_path / "out"
    (out / "_synth_truth").mkdir(parents=True)
    (out / "_synth_truth" / "generation.json").write_text(json.dumps({"request": {"other": 1}}))
    (out / "calibration.cal").write_text("")
    with pytest.raises(ArgumentError, match=r"\(the Python API's overwrite=True does that, and deletes nothing else\)"):
        generate(out, **SYNTH, overwrite=False)
    with argument_names(CLI_NAMES), pytest.raises(ArgumentError, match=r"\(--overwrite does that, and deletes"):
        generate(out, **SYNTH, overwrite=False)
    assert sorted(p.name for p in out.iterdir()) == ["_synth_truth", "calibration.cal"]  # nothing touched


def test_the_cli_with_argument_names_prints_the_option(tmp_path, capsys):
    """What ``deepfuse synth`` prints: its run_cli wraps the generators in argument_names."""
    from deepfuse.cli import main as cli_main

    afile = tmp_path / "afile"
    afile.write_text("")
    assert cli_main(["synth", str(afile), "--sequences", "walking2", "--frames", "2", "--no-progress"]) == 1
    assert capsys.readouterr().err == (
        f"deepfuse synth: error: OUT: {afile} is a file, not a folder; choose a folder to write into\n"
    )
    assert cli_main(["synth", str(tmp_path / "o"), "--sequences", "walking2,walking2", "--no-progress"]) == 2
    assert capsys.readouterr().err == (
        "deepfuse synth: error: --sequences: sequence 'walking2' is given twice for S1\n"
    )
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------------------------------------
# 5. The public torch helpers check their inputs
# ------------------------------------------------------------------------------------------------

HM = torch.zeros(1, 2, 3, 4, 5)


@pytest.mark.parametrize(
    "call, cls, message",
    [
        (lambda: soft_argmax_3d(HM, None), ArgumentError, "soft_argmax_3d: theta must be a finite number in (0, 1e6], got None"),
        (lambda: soft_argmax_3d(HM, 1 + 1j), ArgumentError, "soft_argmax_3d: theta must be a finite number in (0, 1e6], got (1+1j)"),
        (lambda: soft_argmax_3d(HM, 2**70), ArgumentError, f"soft_argmax_3d: theta must be a finite number in (0, 1e6], got {2**70}"),
        (lambda: soft_argmax_3d(HM, math.nan), ArgumentError, "soft_argmax_3d: theta must be a finite number in (0, 1e6], got nan"),
        (lambda: soft_argmax_3d(HM, 0.0), ArgumentError, "soft_argmax_3d: theta must be a finite number in (0, 1e6], got 0.0"),
        (lambda: soft_argmax_3d(HM, True), ArgumentError, "soft_argmax_3d: theta must be a finite number in (0, 1e6], got True"),
        (lambda: soft_argmax_3d(HM.numpy()), DTypeError, "soft_argmax_3d: heatmaps: expected a torch.Tensor, got ndarray"),
        (lambda: soft_argmax_3d(HM.to(torch.complex64)), DTypeError, "soft_argmax_3d: heatmaps: expected a real tensor, got torch.complex64"),
        (lambda: soft_argmax_3d(HM > 0), DTypeError, "soft_argmax_3d: heatmaps: expected a floating-point tensor, got torch.bool"),
        (lambda: soft_argmax_3d(HM[0]), ShapeError, "soft_argmax_3d: heatmaps: expected shape (B, J, D, D, D), got (2, 3, 4, 5)"),
        (lambda: soft_argmax_3d(HM[..., :0]), ShapeError, "soft_argmax_3d: heatmaps: expected a non-empty grid (B, J, D, D, D) with every D >= 1, got (1, 2, 3, 4, 0)"),
        (lambda: hard_argmax_3d(HM > 0), DTypeError, "hard_argmax_3d: heatmaps: expected an integer or floating-point tensor, got torch.bool"),
        (lambda: hard_argmax_3d(HM.to(torch.complex64)), DTypeError, "hard_argmax_3d: heatmaps: expected a real tensor, got torch.complex64"),
        (lambda: hard_argmax_3d(HM[:, :, :0]), ShapeError, "hard_argmax_3d: heatmaps: expected a non-empty grid (B, J, D, D, D) with every D >= 1, got (1, 2, 0, 4, 5)"),
        (lambda: bone_volumes(torch.zeros(1, 3), torch.ones(1, 3), 2**70, 10.0, 5.0), ArgumentError, f"bone_volumes: resolution must be an integer in 1..1024, got {2**70}"),
        # no starts: without the check this made an empty (0, 1025, 1025, 1025) volume, no memory asked
        (lambda: bone_volumes(torch.zeros(0, 3), torch.ones(0, 3), 1025, 10.0, 5.0), ArgumentError, "bone_volumes: resolution must be an integer in 1..1024, got 1025"),
        (lambda: bone_volumes(torch.zeros(1, 3), torch.ones(1, 3), 4, 10.0, math.inf), ArgumentError, "bone_volumes: radius must be a finite number >= 0 mm, got inf"),
        (lambda: bone_volumes(torch.zeros(1, 3), torch.ones(1, 3), 4, 10.0, 5.0, math.inf), ArgumentError, "bone_volumes: max_length must be None or a finite number >= 0 mm, got inf"),
        (lambda: bone_volumes(torch.zeros(1, 3), torch.ones(1, 3), 4, 10.0, 5.0, soft=True, temperature=math.inf), ArgumentError, "bone_volumes: temperature must be a finite number > 0 mm, got inf"),
        (lambda: bone_volumes(torch.zeros(1, 3), torch.ones(1, 3), 4, 10.0, 5.0, soft="yes"), DTypeError, "bone_volumes: soft must be True or False, got 'yes'"),
        (lambda: gaussian_heatmaps(torch.zeros(1, 2, 3), 2**70, 10.0, 5.0), ArgumentError, f"gaussian_heatmaps: resolution must be an integer in 1..1024, got {2**70}"),
        (lambda: gaussian_heatmaps(torch.zeros(1, 2, 3), np.uint64(2**64 - 1), 10.0, 5.0), ArgumentError, "gaussian_heatmaps: resolution must be an integer in 1..1024, got np.uint64(18446744073709551615)"),
        (lambda: gaussian_heatmaps(torch.zeros(2, 3), 4, 10.0, 5.0), ShapeError, "gaussian_heatmaps: targets_local must be (B, J, 3), got (2, 3)"),
        (lambda: heatmap_mse_loss(HM.numpy(), HM), DTypeError, "heatmap_mse_loss: pred: expected a torch.Tensor, got ndarray"),
        (lambda: heatmap_mse_loss(HM, HM.tolist()), DTypeError, "heatmap_mse_loss: target: expected a torch.Tensor, got list"),
        (lambda: heatmap_mse_loss(HM, HM.to(torch.complex64)), DTypeError, "heatmap_mse_loss: target: expected a real tensor, got torch.complex64"),
        (lambda: heatmap_mse_loss(HM[0], HM[0]), ShapeError, "heatmap_mse_loss: pred, target: expected shape (B, J, D, D, D), got (2, 3, 4, 5)"),
        (lambda: heatmap_mse_loss(HM[..., :0], HM[..., :0]), ShapeError, "heatmap_mse_loss: pred, target: expected a non-empty grid (B, J, D, D, D) with every D >= 1, got (1, 2, 3, 4, 0)"),
        (lambda: heatmap_mse_loss(HM, HM[:, :1]), ShapeError, "heatmap_mse_loss: shapes differ: (1, 2, 3, 4, 5) vs (1, 1, 3, 4, 5)"),
        (lambda: pose_loss(np.zeros((1, 2, 3)), torch.zeros(1, 2, 3)), DTypeError, "pose_loss: pred: expected a torch.Tensor, got ndarray"),
        (lambda: pose_loss(torch.zeros(1, 2, 3), np.zeros((1, 2, 3))), DTypeError, "pose_loss: target: expected a torch.Tensor, got ndarray"),
        (lambda: pose_loss(torch.zeros(2, 3), torch.zeros(2, 3)), ShapeError, "pose_loss: pred, target: expected shape (B, J, 3), got (2, 3)"),
        (lambda: pose_loss(torch.zeros(1, 2, 4), torch.zeros(1, 2, 4)), ShapeError, "pose_loss: pred, target: expected shape (B, J, 3), got (1, 2, 4)"),
    ],
)  # fmt: skip
def test_torch_helpers_refuse_junk_with_library_errors(call, cls, message):
    with pytest.raises(cls) as info:
        call()
    assert str(info.value) == message
    assert isinstance(info.value, DeepfuseError)


def test_torch_helpers_give_the_same_results_on_valid_input():
    """Hand-computed values and plain references, also for the numbers that used to crash: numpy
    scalars as sizes, a radius whose square overflows a float."""
    # soft-argmax: a uniform heatmap decodes to the grid centre, with any real theta type
    for theta in (3.0, 3, np.float32(3.0), np.int64(3)):
        torch.testing.assert_close(soft_argmax_3d(HM, theta), torch.tensor([[[1.0, 1.5, 2.0]] * 2]), rtol=0, atol=1e-6)
    # hard argmax of integer scores: the first maximum
    scores = torch.zeros(1, 1, 3, 4, 5, dtype=torch.int64)
    scores[0, 0, 2, 1, 4] = 7
    assert hard_argmax_3d(scores).tolist() == [[[2.0, 1.0, 4.0]]]
    # bone volumes: a radius of 1e200 mm (1e400 overflowed in radius ** 2) covers every voxel
    start, direction = torch.zeros(1, 3), torch.tensor([[1.0, 0.0, 0.0]])
    assert bone_volumes(start, direction, 3, 1.0, 1e200).sum().item() == 27.0
    # a numpy voxel size (np.uint64 failed in numpy - tensor) gives the float one's volume
    want = np.zeros((3, 3, 3))
    want[1:, 1, 1] = 1.0  # the voxel centres at x = 0 and 10 mm lie on the half-line
    for vs in (10.0, np.uint64(10), np.float32(10.0)):
        np.testing.assert_array_equal(bone_volumes(start, direction, np.uint64(3), vs, 5.0)[0].numpy(), want)
    # Gaussian targets: exp(-d^2 / (2 sigma^2)) at the voxel centres (v - 1.5) * 10 mm of a 4^3 grid
    g = gaussian_heatmaps(torch.tensor([[[-5.0, 5.0, 15.0]]]), np.uint64(4), np.uint64(10), 10)[0, 0]
    c = (np.arange(4) - 1.5) * 10.0
    d2 = (c[:, None, None] + 5.0) ** 2 + (c[None, :, None] - 5.0) ** 2 + (c[None, None, :] - 15.0) ** 2
    np.testing.assert_allclose(g.numpy(), np.exp(-d2 / 200.0), rtol=1e-6, atol=0)
    # losses against numpy, also for integer / bool targets (real tensors are taken)
    rng = np.random.default_rng(7)
    p, t = rng.normal(size=(2, 3, 2, 2, 2)), rng.integers(0, 3, size=(2, 3, 2, 2, 2))
    want_mse = ((p - t) ** 2).mean(axis=(2, 3, 4)).sum(axis=1).mean()
    np.testing.assert_allclose(heatmap_mse_loss(torch.from_numpy(p), torch.from_numpy(t)).item(), want_mse, rtol=1e-12)
    q, u = rng.normal(size=(2, 3, 3)), rng.normal(size=(2, 3, 3)) > 0
    want_pose = ((q - u) ** 2).sum(axis=(1, 2)).mean()
    np.testing.assert_allclose(pose_loss(torch.from_numpy(q), torch.from_numpy(u)).item(), want_pose, rtol=1e-12)
