"""Checks of the training config (python/deepfuse/train_config.py): non-finite floats, the
spelling of ``train.amp``, ``train.device`` and the choice keys, the ranges of
``model.imu_bone_start``, ``data.threshold`` and ``model.stem_stride``, validation overlapping
the training frames, empty paths, ``--set`` parsing. Config only, no torch run."""

from __future__ import annotations

import json
import math
import re

import pytest

from deepfuse.train_config import ConfigError, load_config

#: float keys of the training config, each with a valid value (NaN must be refused for all)
FLOAT_KEYS = {
    "optim.lr": 1e-3, "optim.eps": 1e-8, "optim.weight_decay": 0.0, "optim.alpha": 0.9, "optim.momentum": 0.0,
    "optim.lr_decay": 0.5, "optim.grad_clip": 1.0, "data.random_shut_p": 0.1, "data.center_jitter": 0.0,
    "data.mcv_voxel_size": 35.0, "data.threshold": 0.5,
}  # fmt: skip


def _nested(key: str, value):
    section, name = key.split(".")
    return {section: {name: value}}


@pytest.mark.parametrize("key", sorted(FLOAT_KEYS))
def test_nan_is_refused_for_every_float_key_in_a_dict_and_on_the_command_line(key):
    """NaN is no number of any range: every comparison with a bound is False, so only the
    finiteness check stops it. A dict value and ``--set KEY=NaN`` (JSON's NaN token) are both
    refused naming the key; the valid value of each key still loads."""
    assert getattr(getattr(load_config(_nested(key, FLOAT_KEYS[key])), key.split(".")[0]), key.split(".")[1]) == (
        pytest.approx(FLOAT_KEYS[key])
    )
    with pytest.raises(ConfigError, match=rf"^{key}: expected a finite number") as exc:
        load_config(_nested(key, math.nan))
    assert exc.value.key == key
    with pytest.raises(ConfigError, match=rf"^{key}: expected a finite number"):
        load_config({}, [f"{key}=NaN"])


@pytest.mark.parametrize(("text", "value"), [(" yes ", True), ("\tNo\n", False), (" AUTO ", "auto"), (" 1", True)])
def test_amp_words_in_a_file_may_carry_spaces_as_on_the_command_line(text, value):
    """``train.amp`` reads the same words in a file (a dict here) as ``--set`` does, where the
    text is stripped: surrounding white space and case do not matter."""
    assert load_config({"train": {"amp": text}}).train.amp == value
    assert load_config({}, [f"train.amp={text}"]).train.amp == value


@pytest.mark.parametrize(("text", "device"), [("cuda:10", "cuda:10"), (" CUDA:123 ", "cuda:123"), ("cuda:0", "cuda:0")])
def test_cuda_device_indices_of_several_digits_load(text, device):
    """``train.device`` takes ``cuda:N`` for any device index N (nodes with 16 GPUs exist); the
    value is stored stripped and lower-cased. (Loading a config needs no GPU.)"""
    assert load_config({"train": {"device": text}}).train.device == device


def test_negative_imu_bone_start_entries_are_refused_naming_the_training_key():
    """``model.imu_bone_start`` entries are joint indices (>= 0): a negative one is refused by
    the training config itself, naming ``model.imu_bone_start`` and its range, not by the
    network config later under the bare key ``model``."""
    default = list(load_config({}).network().imu_bone_start)
    assert load_config({"model": {"imu_bone_start": default}}).network().imu_bone_start == tuple(default)
    with pytest.raises(ConfigError) as exc:
        load_config({"model": {"imu_bone_start": [-1]}})
    assert exc.value.key == "model.imu_bone_start"
    assert str(exc.value).startswith("model.imu_bone_start: expected an integer >= 0, got -1")


@pytest.mark.parametrize("value", [0.0, -0.0])
def test_a_matte_threshold_of_zero_is_refused(value):
    """``data.threshold`` lies in (0, 1]: a threshold of 0 would count every pixel as silhouette
    (a pixel is foreground where its matte value >= the threshold), so it is refused naming the range; the smallest
    positive value and 1 load."""
    with pytest.raises(ConfigError, match=r"^data\.threshold: expected a finite number > 0 and <= 1 or null"):
        load_config({"data": {"threshold": value}})
    assert load_config({"data": {"threshold": 1e-9}}).data.threshold == 1e-9
    assert load_config({"data": {"threshold": 1.0}}).data.threshold == 1.0


@pytest.mark.parametrize(("train", "val"), [("train", "train"), ("train", "train_all"), ("train", "TRAIN_ALL"),
                                            ("train_all", "val"), (None, "train_all")])  # fmt: skip
def test_validation_on_training_frames_is_refused(train, val):
    """'train_all' is every frame of the training sequences and 'train' their frames before the
    held-out end: validating on either picks best.safetensors on frames the model trained on
    (whatever data.train_sequences is), as does 'val' when training takes 'train_all'. Refused
    naming data.val_sequences; the disjoint default pair (train, val) loads."""
    with pytest.raises(ConfigError, match=r"^data\.val_sequences: .* overlaps the training frames") as exc:
        load_config({"data": {"train_sequences": train, "val_sequences": val}})
    assert exc.value.key == "data.val_sequences"
    assert load_config({"data": {"train_sequences": "train", "val_sequences": "val"}}).data.val_sequences == "val"


def test_explicit_validation_pairs_that_are_training_pairs_in_another_case_are_refused():
    """Sequence names are case-insensitive (the readers lower-case them): [1, "Acting1"] as
    validation and [1, "acting1"] in training are the same frames, an overlap naming
    data.val_sequences; a pair not trained on loads."""
    with pytest.raises(ConfigError, match=r"^data\.val_sequences: .* overlaps the training frames"):
        load_config({"data": {"train_sequences": [[1, "acting1"], [2, "walking1"]], "val_sequences": [[1, "Acting1"]]}})
    cfg = load_config({"data": {"train_sequences": [[1, "acting1"]], "val_sequences": [[2, "Walking1"]]}})
    assert cfg.data.val_sequences == ((2, "Walking1"),)


def test_the_line_of_a_bad_value_is_found_after_strings_with_escaped_quotes(tmp_path):
    """The "(set at FILE:LINE)" of a JSON config is found by a scan of the text that must step over
    escaped quotes inside strings: a name with \\" before the bad key still names its line."""
    p = tmp_path / "quoted.json"
    p.write_text(
        '{\n  "name": "a \\"quoted\\" {name}",\n  "out_dir": "x\\\\",\n  "train": {\n    "epochs": 0\n  }\n}\n'
    )
    assert json.loads(p.read_text())["name"] == 'a "quoted" {name}'
    with pytest.raises(ConfigError, match=r"^train\.epochs: expected an integer >= 1, got 0") as exc:
        load_config(p)
    assert str(exc.value).endswith(f"(set at {p}:5)")


@pytest.mark.parametrize(("key", "text", "value"), [("optim.name", "RMSProp", "rmsprop"), ("train.amp_dtype", "BF16", "bfloat16"),
                                                    ("train.amp_dtype", "Half", "float16"), ("data.source", "TotalCapture", "totalcapture"),
                                                    ("data.pooling", "MAX", "max")])  # fmt: skip
def test_choice_values_and_aliases_are_read_in_any_case(key, text, value):
    """A choice key takes its words in any case, aliases included (``BF16`` is ``bfloat16``,
    ``Half`` is ``float16``), stored lower-case: in a dict and through ``--set``."""
    section, name = key.split(".")
    assert getattr(getattr(load_config({section: {name: text}}), section), name) == value
    assert getattr(getattr(load_config({}, [f"{key}={text}"]), section), name) == value


@pytest.mark.parametrize("key", ["data.train", "data.val", "out_dir", "train.init_weights"])
def test_an_empty_path_is_refused_naming_the_key(key):
    """An empty string is no path (``Path("")`` is the working folder: a run would read or write
    there): refused naming the key, in a dict; ``--set KEY=`` (no text) is refused too."""
    section, _, name = key.rpartition(".")
    with pytest.raises(ConfigError, match=rf"^{re.escape(key)}: expected a string") as exc:
        load_config({section: {name: ""}} if section else {name: ""})
    assert exc.value.key == key
    with pytest.raises(ConfigError, match=rf"^{re.escape(key)}: expected a string"):
        load_config({}, [f"{key}="])


def test_a_model_section_without_a_preset_builds_on_the_small_preset():
    """``model.preset`` defaults to "small" also when the section sets other fields: the
    network is DeepFuseConfig.small with those fields replaced (not the bare DeepFuseConfig
    defaults); ``"preset": null`` asks for the defaults."""
    from deepfuse.model import DeepFuseConfig

    cfg = load_config({"model": {"theta": 2.0}})
    assert cfg.model.preset == "small"
    assert cfg.network() == DeepFuseConfig.small(theta=2.0)
    assert DeepFuseConfig.small(theta=2.0) != DeepFuseConfig(theta=2.0)  # the check tells them apart
    assert load_config({"model": {"preset": None, "theta": 2.0}}).network() == DeepFuseConfig(theta=2.0)


@pytest.mark.parametrize("word", ["null", "none", "None", " NULL "])
def test_null_and_none_clear_an_optional_key_on_the_command_line(word):
    """``--set KEY=null`` or ``=none`` (any case) sets an optional key to null: an integer
    (train.max_steps), a float (optim.grad_clip), a split (data.val_sequences), a path (data.val)."""
    cfg = load_config({"train": {"max_steps": 5}, "optim": {"grad_clip": 1.0}, "data": {"val": "v"}},
                      [f"train.max_steps={word}", f"optim.grad_clip={word}", f"data.val_sequences={word}",
                       f"data.val={word}"])  # fmt: skip
    assert (cfg.train.max_steps, cfg.optim.grad_clip, cfg.data.val_sequences, cfg.data.val) == (None,) * 4


def test_apply_overrides_on_a_dict_parses_the_text_as_json_where_it_can():
    """On a plain dict, ``KEY=TEXT`` sets the nested key to the JSON value of the text (white
    space around it ignored), or to the text itself where it is not JSON; the input is not
    changed, and the result loads as a config."""
    from deepfuse.train_config import apply_overrides

    base = {"train": {"epochs": 1}}
    out = apply_overrides(base, ["train.epochs= 2 ", "optim.lr=1e-4", "data.val_sequences=null", "name=run7",
                                 "data.train_sequences=[[1, \"acting1\"]]"])  # fmt: skip
    assert out == {"train": {"epochs": 2}, "optim": {"lr": 1e-4}, "data": {"val_sequences": None,
                   "train_sequences": [[1, "acting1"]]}, "name": "run7"}  # fmt: skip
    assert base == {"train": {"epochs": 1}}
    cfg = load_config(out)
    assert (cfg.train.epochs, cfg.optim.lr, cfg.name) == (2, 1e-4, "run7")


@pytest.mark.parametrize(("text", "value"), [("True", True), ("FALSE", False), ("Yes", True), ("nO", False)])
def test_boolean_words_on_the_command_line_are_read_in_any_case(text, value):
    """``--set train.progress=True`` (Python's spelling) or ``=NO``: the words true/false/yes/no
    are read in any case (train.progress defaults to true, train.sync_bn to false: each word
    changes one of them)."""
    cfg = load_config({}, [f"train.progress={text}", f"train.sync_bn={text}"]).train
    assert cfg.progress is value and cfg.sync_bn is value


@pytest.mark.parametrize("rows", [12, 14])
def test_a_bone_direction_table_needs_exactly_13_rows(rows):
    """``data.bone_directions`` is one direction per IMU bone, 13 rows: 12 or 14 are refused
    naming the key; 13 load, each normalised later."""
    with pytest.raises(ConfigError, match=r"^data\.bone_directions: expected .*13x3 table"):
        load_config({"data": {"bone_directions": [[0.0, 0.0, 1.0]] * rows}})
    assert len(load_config({"data": {"bone_directions": [[0.0, 0.0, 1.0]] * 13}}).data.bone_directions) == 13


@pytest.mark.parametrize(("value", "want"), [(1, 1), (2, 2), (2.0, 2), ("2.0", 2), ("1e0", 1)])
def test_stem_stride_reads_like_every_integer_field(value, want):
    """``model.stem_stride`` (1 or 2) takes a whole number written as a float, as
    ``model.num_blocks`` does (``2.0`` is 2), in a dict and through ``--set``; 0, 3, 1.5 and true
    are refused naming the key."""
    if isinstance(value, str):
        assert load_config({}, [f"model.stem_stride={value}"]).network().stem_stride == want
    else:
        assert load_config({"model": {"stem_stride": value}}).network().stem_stride == want
    for bad in (0, 3, 1.5, True):
        with pytest.raises(ConfigError, match=r"^model\.stem_stride: expected an integer >= 1 and <= 2") as exc:
            load_config({"model": {"stem_stride": bad}})
        assert exc.value.key == "model.stem_stride"
