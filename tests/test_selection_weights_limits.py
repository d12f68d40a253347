"""Junk and edge cases of :class:`deepfuse.evaluation.Selection` and of :mod:`deepfuse.weights`.

Each case is one that gave a raw builtin exception (``TypeError``, ``ValueError``, ``KeyError``,
``AttributeError``) or a silently wrong value: a single sequence name read as its letters, a
checkpoint without ``model_config``, metadata of the wrong JSON type, a joint-count mismatch as a
plain ``ValueError``. References are hand-written values; valid input gives what it gave before.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from deepfuse.cli import main as cli_main
from deepfuse.confidence import ConfidenceCalibration
from deepfuse.errors import ArgumentError, DeepfuseError, DTypeError, FormatError
from deepfuse.evaluation import Selection
from deepfuse.model import DeepFuse, DeepFuseConfig
from deepfuse.sample import InputSpec
from deepfuse.skeleton import IMU_BONE_DIRECTION
from deepfuse.weights import (
    CHECKPOINT_FORMAT,
    add_calibration,
    existing_weights_file,
    load_weights,
    read_weights_info,
    save_weights,
)

# ------------------------------------------------------------------------------------------------
# Selection
# ------------------------------------------------------------------------------------------------


def test_a_single_sequence_string_is_one_name():
    """Was ``('w', 'a', 'l', 'k', 'i', 'n', 'g', '1')``: a str was iterated letter by letter."""
    assert Selection(sequences="walking1").sequences == ("walking1",)
    assert Selection(sequences="Walking1, acting3,").sequences == ("walking1", "acting3")  # as the CLI splits it
    assert Selection(sequences="").sequences == ()  # what --sequences "" gave through parse_csv_list
    # iterables as before: lower-cased names, in order
    assert Selection(sequences=["Walking1", "acting3"]).sequences == ("walking1", "acting3")
    assert Selection(sequences=("Directions 1",)).sequences == ("directions 1",)
    assert Selection(sequences=np.array(["FS1"])).sequences == ("fs1",)
    assert Selection().sequences is None and Selection().subjects is None


def test_a_single_subject_is_one_subject():
    """``subjects="S1"`` was "subject: expected an integer or 'S<n>', got 'S'", ``subjects=3`` a
    raw ``TypeError: 'int' object is not iterable``."""
    assert Selection(subjects="S1").subjects == (1,)
    assert Selection(subjects=3).subjects == (3,)
    assert Selection(subjects=np.int64(4)).subjects == (4,)
    assert Selection(subjects="S1, s2,3").subjects == (1, 2, 3)
    assert Selection(subjects=[1, "S2", np.int32(5)]).subjects == (1, 2, 5)
    assert Selection(subjects=(x for x in (4, 5))).subjects == (4, 5)
    assert all(type(s) is int for s in Selection(subjects=np.array([1, 2])).subjects)


@pytest.mark.parametrize(
    "kw, msg",
    [
        (dict(subjects=1.5), r"^subjects: expected subject ids .*got float$"),
        (dict(subjects=None, sequences=3), r"^sequences: expected sequence names .*got int$"),
        (dict(subjects=b"S1"), r"^subjects: expected subject ids .*got bytes$"),
        (dict(subjects=np.array(3)), r"^subjects: expected subject ids .*got ndarray$"),
        (dict(subjects=[1.5]), r"^subjects: expected an integer or 'S<n>', got float 1\.5$"),
        (dict(subjects=[None]), r"^subjects: expected an integer or 'S<n>', got NoneType None$"),
        (dict(sequences=[1]), r"^sequences: expected sequence names \(str\), got int 1$"),
        (dict(sequences=["walking1", None]), r"^sequences: expected sequence names \(str\), got NoneType None$"),
    ],
)
def test_subjects_and_sequences_of_the_wrong_type(kw, msg):
    with pytest.raises(DTypeError, match=msg):
        Selection(**kw)


@pytest.mark.parametrize("subjects", ["S", ["x1"], [-1], True])
def test_subject_values_that_are_no_subject(subjects):
    with pytest.raises(ArgumentError, match=r"^subjects: "):
        Selection(subjects=subjects)


@pytest.mark.parametrize("name", ["stride", "batch_size", "max_frames"])
@pytest.mark.parametrize("bad", [None, "x", "3", [3], 1j, True])
def test_counts_of_the_wrong_type(name, bad):
    """``stride=None`` / ``batch_size="x"`` raised a raw TypeError / ValueError from ``int()``."""
    if name == "max_frames" and bad is None:
        return  # max_frames=None: no cap
    field = name.replace("_", "-")
    with pytest.raises(DTypeError) as exc:
        Selection(**{name: bad})
    assert str(exc.value) == f"{field}: must be a positive integer, got {bad!r}"


@pytest.mark.parametrize("name", ["stride", "batch_size", "max_frames"])
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf"), 0, -1, 2.5])
def test_counts_of_a_bad_value(name, bad):
    """``max_frames=nan`` raised a raw ValueError, ``inf`` an OverflowError."""
    field = name.replace("_", "-")
    with pytest.raises(ArgumentError, match=rf"^{field}: must be a positive integer, got {bad!r}$"):
        Selection(**{name: bad})


def test_counts_are_python_ints():
    """An integral float was kept as a float (``range(0, n, 2.0)`` downstream is a TypeError)."""
    s = Selection(stride=2.0, batch_size=np.int64(8), max_frames=np.float32(3))
    assert (s.stride, s.batch_size, s.max_frames) == (2, 8, 3)
    assert all(type(v) is int for v in (s.stride, s.batch_size, s.max_frames))
    assert Selection() == Selection(split="test", stride=1, max_frames=None, batch_size=16)


def test_split_of_the_wrong_type():
    with pytest.raises(DTypeError, match=r"^split: expected a split name \(str\) or None, got int$"):
        Selection(split=3)
    with pytest.raises(ArgumentError, match=r"^split: unknown split 'nope'"):
        Selection(split="nope")
    assert Selection(split=" ALL ").split == "all" and Selection(split=None).split is None


# ------------------------------------------------------------------------------------------------
# Weights files and checkpoints
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    net = DeepFuse(DeepFuseConfig.small(num_cameras=2, channels=4, stem_channels=4, channel_increase=2, depth=1))
    cfg = net.config
    spec = InputSpec(resolution=cfg.input_resolution, voxel_size=cfg.voxel_size, num_cameras=cfg.num_cameras,
                     bone_directions=IMU_BONE_DIRECTION.tolist())  # fmt: skip
    return net, spec


def _checkpoint(net, spec, **change):
    """A checkpoint with the entries :func:`deepfuse.weights.load_weights` reads (None: left out)."""
    ck = {"format": CHECKPOINT_FORMAT, "model": net.state_dict(), "model_config": net.config.to_dict(),
          "input": spec.to_dict(), "config": {"name": "run"}, "state": {"global_step": 7}}  # fmt: skip
    ck.update(change)
    return {k: v for k, v in ck.items() if v is not None}


def test_a_valid_checkpoint_loads_as_before(tiny, tmp_path):
    net, spec = tiny
    torch.save(_checkpoint(net, spec), tmp_path / "ck.pt")
    model, info = load_weights(tmp_path / "ck.pt")
    assert info.spec == spec and info.config == net.config.to_dict()
    assert info.extra == {"name": "run", "global_step": 7}
    assert all(torch.equal(v, net.state_dict()[k]) for k, v in model.state_dict().items())
    torch.save(_checkpoint(net, spec, config=None, state=None), tmp_path / "bare.pt")
    assert read_weights_info(tmp_path / "bare.pt").extra == {"name": None, "global_step": None}


def test_a_checkpoint_without_model_config_is_a_format_error(tiny, tmp_path, capsys):
    """Was a raw ``KeyError: 'model_config'`` from read_weights_info, load_weights and export."""
    net, spec = tiny
    path = tmp_path / "ck.pt"
    torch.save(_checkpoint(net, spec, model_config=None, input=None, config=None, state=None), path)
    want = f"{path}: training checkpoint without a 'model_config' entry (the model config); its entries: format, model"
    for read in (read_weights_info, load_weights):
        with pytest.raises(FormatError) as exc:
            read(path)
        assert str(exc.value) == want
    assert cli_main(["export", str(path), "--onnx", str(tmp_path / "o.onnx")]) == 1
    assert capsys.readouterr().err.strip() == f"deepfuse export: error: {want}"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck.pt"]


@pytest.mark.parametrize(
    "change, msg",
    [
        (dict(model=None), r"without a 'model' entry \(the network's tensors\); its entries: format, model_config"),
        (dict(model=[1]), r"entry 'model' \(the network's tensors\) is a list, expected a dict"),
        (dict(model_config=[1]), r"entry 'model_config' \(the model config\) is a list, expected a dict"),
        (dict(input=[1, 2]), r"entry 'input' \(the input description\) is a list, expected a dict"),
        (dict(config=[1]), r"entry 'config' \(the run config\) is a list, expected a dict"),
        (dict(state=3), r"entry 'state' \(the training state\) is a int, expected a dict"),
        (dict(model_config={"num_joints": 21}, input={}), r"invalid input description in the checkpoint "
                                                          r"\(the model config has no 'input_resolution' entry\)"),
        (dict(model_config={"bogus": 1}), r"invalid model config in the checkpoint .*unknown keys \['bogus'\]"),
    ],
)  # fmt: skip
def test_checkpoint_entries_missing_or_of_the_wrong_type(tiny, tmp_path, change, msg):
    """``input`` / ``config`` / ``state`` of the wrong type were raw AttributeErrors, a missing
    ``model`` a raw KeyError."""
    net, spec = tiny
    path = tmp_path / "ck.pt"
    torch.save(_checkpoint(net, spec, **change), path)
    with pytest.raises(FormatError, match=rf"^{path}: (training checkpoint )?{msg}"):
        load_weights(path)


@pytest.mark.parametrize(
    "obj, msg",
    [
        ("state_dict", "it looks like a bare PyTorch state dict of 2 tensors, with no 'format' entry"),
        ([1, 2], "it holds a list, not a dict"),
        ({"format": "other-1"}, f"format 'other-1', expected '{CHECKPOINT_FORMAT}'"),
        ({"a": 1, "b": torch.zeros(1)}, "no 'format' entry; entries: a, b"),
    ],
)
def test_a_pt_file_that_is_no_checkpoint_says_what_it_looks_like(tmp_path, obj, msg):
    path = tmp_path / "x.pt"
    torch.save(torch.nn.Linear(3, 2).state_dict() if obj == "state_dict" else obj, path)
    with pytest.raises(FormatError) as exc:
        read_weights_info(path)
    assert str(exc.value) == f"{path}: not a deepfuse training checkpoint ({msg})"


def _with_metadata(src, dest, **change):
    """A copy of the weights file ``src`` at ``dest`` with metadata entries replaced (None: removed)."""
    with safe_open(str(src), framework="pt") as f:
        md = dict(f.metadata())
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    md.update(change)
    save_file(tensors, str(dest), metadata={k: v for k, v in md.items() if v is not None})
    return dest


@pytest.fixture(scope="module")
def released(tiny, tmp_path_factory):
    net, spec = tiny
    return save_weights(net, tmp_path_factory.mktemp("w") / "w.safetensors", spec, extra={"step": 3})


def _calibration(joints: int) -> ConfidenceCalibration:
    return ConfidenceCalibration(knots=((0.2, 0.8),) * joints, errors=((30.0, 10.0),) * joints, pairs=4)


@pytest.mark.parametrize(
    "change, msg",
    [
        (dict(deepfuse_config="[1]"), "metadata 'deepfuse_config' is not a JSON object (got a JSON array)"),
        (dict(deepfuse_extra='"run"'), "metadata 'deepfuse_extra' is not a JSON object (got a JSON string)"),
        (dict(deepfuse_input_spec=None, deepfuse_input="3"),
         "metadata 'deepfuse_input' is not a JSON object (got a JSON number)"),
        (dict(deepfuse_input_spec=None, deepfuse_config='{"num_joints": 21}'),
         "invalid input description in the metadata (the model config has no 'input_resolution' entry)"),
        (dict(deepfuse_confidence_calibration=json.dumps(_calibration(17).to_dict())),
         "the confidence calibration in the metadata has 17 joints, the model 21"),
    ],
)  # fmt: skip
def test_metadata_entries_of_the_wrong_type(released, tmp_path, change, msg):
    """A JSON array as the model config was accepted by read_weights_info (a list as
    ``WeightsInfo.config``); an array as ``deepfuse_extra`` made ``info.extra.get`` fail later; a
    legacy ``deepfuse_input`` array was a raw AttributeError."""
    path = _with_metadata(released, tmp_path / "w.safetensors", **change)
    for read in (read_weights_info, load_weights):
        with pytest.raises(FormatError) as exc:
            read(path)
        assert str(exc.value) == f"{path}: {msg}"


def test_valid_weights_read_as_before(tiny, released):
    net, spec = tiny
    info = read_weights_info(released)
    assert info.spec == spec and info.config == net.config.to_dict() and info.extra == {"step": 3}
    assert info.confidence_calibration is None


def test_add_calibration_joint_mismatch_is_an_argument_error(released, tmp_path):
    """Was a plain ValueError; save_weights raises ArgumentError for the same mismatch."""
    with pytest.raises(ArgumentError, match=r"^add_calibration: the calibration has 17 joints, the model 21$"):
        add_calibration(released, _calibration(17), tmp_path / "c.safetensors")
    with pytest.raises(DTypeError, match=r"^add_calibration: calibration must be a ConfidenceCalibration, got dict$"):
        add_calibration(released, _calibration(21).to_dict(), tmp_path / "c.safetensors")  # was an AttributeError
    assert not (tmp_path / "c.safetensors").exists()
    out = add_calibration(released, _calibration(21), tmp_path / "c.safetensors")
    assert read_weights_info(out).confidence_calibration == _calibration(21)


def test_add_calibration_reads_the_joint_count_as_load_weights_does(tiny, released, tmp_path):
    """``info.config["num_joints"]`` was a raw KeyError for a config leaving it at its default (21,
    which load_weights builds), a raw ValueError for ``"x"``."""
    cfg = tiny[0].config.to_dict()
    del cfg["num_joints"]
    src = _with_metadata(released, tmp_path / "default.safetensors", deepfuse_config=json.dumps(cfg))
    assert load_weights(src)[0].config.num_joints == 21
    out = add_calibration(src, _calibration(21), tmp_path / "c.safetensors")
    assert read_weights_info(out).confidence_calibration == _calibration(21)
    src = _with_metadata(released, tmp_path / "x.safetensors", deepfuse_config=json.dumps({**cfg, "num_joints": "x"}))
    with pytest.raises(FormatError, match=rf"^{src}: invalid model config in the metadata"):
        add_calibration(src, _calibration(21), tmp_path / "d.safetensors")
    assert not (tmp_path / "d.safetensors").exists()


def test_save_weights_argument_types(tiny, tmp_path):
    net, spec = tiny
    with pytest.raises(DTypeError, match=r"^save_weights: spec must be an InputSpec, got dict$"):
        save_weights(net, tmp_path / "w.safetensors", spec.to_dict())
    with pytest.raises(
        DTypeError, match=r"^save_weights: calibration must be a ConfidenceCalibration or None, got int$"
    ):
        save_weights(net, tmp_path / "w.safetensors", spec, calibration=3)  # was an AttributeError
    assert list(tmp_path.iterdir()) == []


def test_a_weights_path_that_is_no_path():
    """``load_weights(None)`` was a raw TypeError from ``Path(None)``, a NUL a raw ValueError."""
    for read in (existing_weights_file, read_weights_info, load_weights):
        with pytest.raises(DTypeError, match=r"^weights: expected a file path \(str or os.PathLike\), got NoneType$"):
            read(None)
        with pytest.raises(ArgumentError, match=r"^weights: a file path cannot hold a NUL character"):
            read("w\x00.safetensors")
    with pytest.raises(DeepfuseError):
        existing_weights_file(3)


@pytest.mark.parametrize("name", ["stride", "batch_size", "max_frames"])
def test_counts_have_an_upper_bound(name):
    """``stride=10**20`` reached ``frames % stride`` on int64 frame columns: an OverflowError."""
    from deepfuse._cli_args import INT_OPTION_MAX

    field = name.replace("_", "-")
    for bad in (10**20, INT_OPTION_MAX + 1, 2.0**70):
        with pytest.raises(ArgumentError, match=rf"^{field}: must be a positive integer <= 2147483647, got "):
            Selection(**{name: bad})
    assert getattr(Selection(**{name: INT_OPTION_MAX}), name) == INT_OPTION_MAX


@pytest.mark.parametrize("command", ["evaluate", "calibrate"])
@pytest.mark.parametrize("value", ["99999999999999999999", "2147483648"])
def test_stride_beyond_the_limit_is_a_usage_error(tmp_path, capsys, command, value):
    """``deepfuse evaluate W DATA --stride 99999999999999999999`` died with an OverflowError traceback."""
    assert cli_main([command, str(tmp_path / "w.safetensors"), str(tmp_path), "--stride", value]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == f"deepfuse {command}: error: argument --stride: expected an integer 1..2147483647, got {value}"


def test_legacy_spec_defaults():
    """A weights file from before the input spec: what is missing is completed from the model
    config. The grid keeps the network's side (16 voxels of 140 mm read at 32^3 are 70 mm voxels),
    the matte threshold is 0.5, a fusion model gets the IMU bone table and a vision-only one none,
    and an unknown centre mode falls back to the hull."""
    from deepfuse.skeleton import IMU_BONE_DIRECTION
    from deepfuse.weights import spec_from_legacy

    cfg = {"input_resolution": 16, "voxel_size": 140.0, "num_cameras": 8, "num_joints": 21}
    spec = spec_from_legacy({"mcv_resolution": 32, "train_center_mode": "nonsense"}, cfg)
    assert (spec.resolution, spec.voxel_size, spec.threshold, spec.center) == (32, 70.0, 0.5, "hull")
    assert spec.bone_directions == tuple(map(tuple, IMU_BONE_DIRECTION.tolist()))
    assert spec_from_legacy({}, {**cfg, "vision_only": True}).bone_directions is None
    kept = spec_from_legacy({"mcv_voxel_size": 35.0, "threshold": 0.25, "train_center_mode": "gt"}, cfg)
    assert (kept.resolution, kept.voxel_size, kept.threshold, kept.center) == (16, 35.0, 0.25, "gt")
