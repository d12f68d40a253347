"""Limits of training-config reading (python/deepfuse/train_config.py): junk in config files and in
``--set`` overrides ends in a ``ConfigError`` / ``FormatError`` naming the key and, for a file, the
file and line; valid configs load as they did. No training is run: only configs are loaded."""

from __future__ import annotations

import copy
import json
import pickle
import re
import tempfile
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

import deepfuse as df
from deepfuse import train_config as tc
from deepfuse.errors import FormatError
from deepfuse.train_config import (
    CONFIG_DIR,
    ConfigError,
    ConfigNotFoundError,
    DataConfig,
    LoopConfig,
    OptimConfig,
    TrainConfig,
    list_presets,
    load_config,
)

BASE = "demo_small_fusion"


def _cli(capsys, *argv: str) -> tuple[int, str, str]:
    from deepfuse.cli import main

    rc = main(["train", *argv])
    out, err = capsys.readouterr()
    return rc, out, err


def _plain_types(v: Any) -> bool:
    """Whether a to_dict() value holds only plain JSON types (no float subclass leaks out)."""
    if isinstance(v, dict):
        return all(type(k) is str and _plain_types(x) for k, x in v.items())
    if isinstance(v, list):
        return all(_plain_types(x) for x in v)
    return type(v) in (int, float, str, bool, type(None))


# ------------------------------------------------------------------------------------------------
# The bundled presets: each key a file sets is the loaded value (an independent, plain-json read)
# ------------------------------------------------------------------------------------------------


def _plain_chain(name: str) -> dict[str, Any]:
    """A preset with its ``extends`` chain merged by hand, from plain ``json.load``."""
    data = json.loads((CONFIG_DIR / f"{name}.json").read_text())
    parent = data.pop("extends", None)
    if parent is None:
        return data
    base = _plain_chain(Path(parent).stem)
    for k, v in data.items():
        base[k] = {**base[k], **v} if isinstance(v, dict) and isinstance(base.get(k), dict) else v
    return base


@pytest.mark.parametrize("name", sorted(p.stem for p in CONFIG_DIR.glob("*.json")))
def test_every_bundled_preset_loads_the_values_its_file_sets(name):
    raw = _plain_chain(name)
    cfg = load_config(name)
    assert cfg.name == raw["name"] and cfg.seed == raw.get("seed", 0)
    assert cfg.out_dir == raw.get("out_dir", f"runs/{raw['name']}")
    assert cfg.model.preset == raw["model"]["preset"]
    assert dict(cfg.model.overrides) == {k: v for k, v in raw["model"].items() if k != "preset"}
    for section in ("data", "optim", "train"):
        for key, value in raw.get(section, {}).items():
            got = getattr(getattr(cfg, section), key)
            want = tuple(map(tuple, value)) if isinstance(value, list) else value
            assert got == want and type(got) is type(want), (section, key, got, want)
    assert _plain_types(cfg.to_dict())
    assert TrainConfig.from_dict(json.loads(str(cfg))) == cfg
    pickle.loads(pickle.dumps(cfg.to_dict()))  # plain values: checkpoints store this dict


# ------------------------------------------------------------------------------------------------
# --set values that were accepted silently or gave raw errors
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("override", "key", "needle"),
    [
        # an unclosed bracket or quote was taken as a split name / a path, failing at data time
        ('data.train_sequences=[[1, "walking1"]', "data.train_sequences", "is not valid JSON"),
        ('data.val_sequences=[[1, "walking1"]]]', "data.val_sequences", "is not valid JSON"),
        ('data.train="runs/x', "data.train", "is not valid JSON"),
        ('name="run', "name", "is not valid JSON"),
        ("data.bone_directions=[[1, 0, 0]", "data.bone_directions", "is not valid JSON"),
        ("model.imu_bone_start=[0, 1", "model.imu_bone_start", "is not valid JSON"),
        # sequence pairs that select nothing
        ('data.train_sequences=[[0, "walking1"]]', "data.train_sequences", "subject number >= 1"),
        ('data.train_sequences=[[1, ""]]', "data.train_sequences", "a sequence name"),
        ('data.train_sequences=[[1, "  "]]', "data.train_sequences", "a sequence name"),
        # a schedule or optimiser that cannot train
        ("optim.lr_decay=5", "optim.lr_decay", "<= 1"),
        ("optim.lr_decay=1.0000001", "optim.lr_decay", "<= 1"),
        ("optim.momentum=1", "optim.momentum", "< 1"),
        ("optim.momentum=3", "optim.momentum", "< 1"),
        ("optim.alpha=1", "optim.alpha", "< 1"),
        # numbers beyond a float or an int64 (an OverflowError, or torch's, before)
        ("optim.lr=1" + "0" * 400, "optim.lr", "expected a finite number > 0"),
        ("data.mcv_voxel_size=1" + "0" * 400, "data.mcv_voxel_size", "expected a finite number > 0"),
        (f"train.epochs={2**63}", "train.epochs", "in 1..100000"),
        ("train.batch_size=1e30", "train.batch_size", "too large"),
        ("data.num_workers=1e300", "data.num_workers", "too large"),
        # a float literal that is not an integer, though the nearest float is one
        ("train.epochs=1.0000000000000001", "train.epochs", "expected an integer >= 1"),
        ("seed=18446744073709551616.0", "seed", "<= 18446744073709551615"),
    ],
)  # fmt: skip
def test_bad_set_values_name_the_key(override, key, needle):
    with pytest.raises(ConfigError, match=rf"^{re.escape(key)}: ") as exc:
        load_config(BASE, [override])
    msg = str(exc.value)
    assert needle in msg and exc.value.key == key and len(msg) < 400, msg
    assert isinstance(exc.value, df.DeepfuseError) and isinstance(exc.value, ValueError)


@pytest.mark.parametrize(
    ("override", "field", "value"),
    [
        ("optim.lr_decay=1", ("optim", "lr_decay"), 1.0),  # the ranges' bounds still load
        ("optim.alpha=0", ("optim", "alpha"), 0.0),
        ("optim.momentum=0.9", ("optim", "momentum"), 0.9),
        ("train.epochs=2.0", ("train", "epochs"), 2),
        ("train.max_steps=1e3", ("train", "max_steps"), 1000),
        ("train.epochs=100000", ("train", "epochs"), 100000),  # the upper limit still loads
        ("seed=18446744073709551615", ("", "seed"), 2**64 - 1),
        ("seed=1e19", ("", "seed"), 10**19),
        # read exactly from the text: the float 9007199254740993.0 is ...992
        ("seed=9007199254740993.0", ("", "seed"), 9007199254740993),
        ("seed=18446744073709551615.0", ("", "seed"), 2**64 - 1),
        ('data.train_sequences=[[1, "walking1"], [2, "acting1"]]', ("data", "train_sequences"),
         ((1, "walking1"), (2, "acting1"))),
        ('data.train="[odd] name"', ("data", "train"), "[odd] name"),
        ("data.train=[odd] name", ("data", "train"), "[odd] name"),  # a path is taken as it is
    ],
)  # fmt: skip
def test_good_set_values_load(override, field, value):
    cfg = load_config(BASE, [override])
    got = getattr(getattr(cfg, field[0]), field[1]) if field[0] else getattr(cfg, field[1])
    assert got == value and type(got) is type(value)


@pytest.mark.parametrize(
    ("value", "key"),
    [
        ({"optim": {"lr": 10**400}}, "optim.lr"),  # OverflowError before
        ({"data": {"center_jitter": -(10**400)}}, "data.center_jitter"),
        ({"seed": 10**5000}, "seed"),  # the message's repr raised ValueError before
        ({"train": {"epochs": 10**5000}}, "train.epochs"),  # was accepted
        ({"name": "a\0b"}, "name"),  # a NUL: the run folder runs/<name> cannot be made
        ({"name": "/"}, "name"),  # runs/<name> was "/": the run wrote into the file system's root
        ({"name": "../.."}, "name"),  # ... or outside runs/
        ({"name": "."}, "name"),  # ... or runs/ itself
        ({"out_dir": "runs/\0"}, "out_dir"),
        ({"data": {"train": "shards\0"}}, "data.train"),
        ({"train": {"init_weights": "w\ud800.safetensors"}}, "train.init_weights"),  # not encodable
        ({"data": {"train_sequences": [[-2, "walking1"]]}}, "data.train_sequences"),
        ({"optim": {"lr_decay": 2.0}}, "optim.lr_decay"),
    ],
)
def test_bad_values_in_a_dict_name_the_key(value, key):
    with pytest.raises(ConfigError, match=rf"^{re.escape(key)}: expected") as exc:
        load_config(value)
    assert len(str(exc.value)) < 400 and exc.value.key == key


def test_surrogate_escaped_bytes_of_a_path_are_allowed():
    # os.fsdecode of a non-UTF-8 file name gives U+DC80..U+DCFF: a real path, kept
    name = b"shards_\xff".decode("utf-8", "surrogateescape")
    assert load_config({"data": {"train": name}}).data.train == name


# ------------------------------------------------------------------------------------------------
# Unknown keys: suggestions
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("override", "suggestion"),
    [
        ("train.epoch=3", "train.epochs"),
        ("train.Epochs=3", "train.epochs"),
        ("Train.epochs=3", "train.epochs"),
        ("epochs=3", "train.epochs"),
        ("train.lr=1e-3", "optim.lr"),
        ("optimiser.lr=1e-3", "optim.lr"),
        ("trian.epochs=3", "train.epochs"),
        ("train.batchsize=4", "train.batch_size"),
        ("optim.lr_step=3", "optim.lr_step_epochs"),
        ("model.chanels=8", "model.channels"),
        ("model.visiononly=true", "model.vision_only"),
        ("seeds=3", "seed"),
    ],
)
def test_unknown_keys_suggest_the_nearest(override, suggestion):
    key = override.split("=")[0]
    with pytest.raises(ConfigError, match=rf"^unknown key {re.escape(repr(key))} \(did you mean ") as exc:
        load_config(BASE, [override])
    assert f"'{suggestion}'" in str(exc.value).split(";")[0]


def test_unknown_keys_in_files_and_dicts_suggest_and_are_located(tmp_path):
    p = tmp_path / "c.json"
    p.write_text('{\n  "extends": "demo_small_fusion",\n  "trian": {"epochs": 2}\n}\n')
    with pytest.raises(ConfigError, match=r"^unknown key 'trian' \(did you mean 'train'\?\)") as exc:
        load_config(p)
    assert str(exc.value).endswith(f"(set at {p}:3)")
    p.write_text('{"extend": "demo_small_fusion"}')
    with pytest.raises(ConfigError, match=r"^unknown key 'extend' \(did you mean 'extends'\?\)"):
        load_config(p)
    with pytest.raises(ConfigError, match=r"""^unknown key 'train.epochs' \(a dotted key .*"train": \{"epochs\""""):
        load_config({"train.epochs": 2})
    with pytest.raises(ConfigError, match=r"^unknown key 'train.nosuch'; the keys of train are: epochs"):
        load_config({"train": {"nosuch": 1}})  # nothing close: no suggestion


# ------------------------------------------------------------------------------------------------
# Files: encoding, emptiness, syntax, duplicates, folders, extends
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".json", ".toml"])
@pytest.mark.parametrize("text", ["", "   \n\n", "\n"])
def test_an_empty_file_is_a_format_error(tmp_path, suffix, text):
    p = tmp_path / f"c{suffix}"
    p.write_text(text)
    with pytest.raises(FormatError, match=rf"^{re.escape(str(p))}: the config file is empty"):
        load_config(p)


@pytest.mark.parametrize(
    ("raw", "suffix", "line", "col"),
    [
        (b'{\n  "name": "r\xe9sum\xe9"\n}\n', ".json", 2, 13),  # Latin-1: 12 characters before it
        (b'name = "x"\n\n[train]\nepochs = 2 # \xff\n', ".toml", 4, 14),
        ('{"name": "x"}'.encode("utf-16"), ".json", 1, 1),
    ],
)
def test_a_file_that_is_not_utf8_names_the_line(tmp_path, raw, suffix, line, col):
    p = tmp_path / f"c{suffix}"
    p.write_bytes(raw)
    with pytest.raises(FormatError, match=rf"^{re.escape(str(p))}:{line}: config is not UTF-8 text") as exc:
        load_config(p)
    assert f"at column {col}" in str(exc.value)


@pytest.mark.parametrize("suffix", [".json", ".toml"])
def test_a_utf8_byte_order_mark_is_read_as_the_same_config(tmp_path, suffix):
    text = ('{"extends": "demo_small_fusion", "train": {"epochs": 4}}' if suffix == ".json"
            else 'extends = "demo_small_fusion"\n[train]\nepochs = 4\n')  # fmt: skip
    plain, bom = tmp_path / f"a{suffix}", tmp_path / f"b{suffix}"
    plain.write_text(text, encoding="utf-8")
    bom.write_text(text, encoding="utf-8-sig")
    assert bom.read_bytes()[:3] == b"\xef\xbb\xbf"
    assert load_config(bom) == load_config(plain) and load_config(plain).train.epochs == 4


@pytest.mark.parametrize(
    ("text", "suffix", "line", "needle"),
    [
        ('{\n  "name": "x",\n  "train": {"epochs": 2,}\n}\n', ".json", 3, "Expecting property name"),
        ('{\n  "name": "x"\n  "seed": 1\n}\n', ".json", 3, "Expecting ',' delimiter"),
        ("name: x\ntrain:\n  epochs: 2\n", ".yaml", 1, "a config is JSON, or TOML with the .toml suffix"),
        ('name = "x"\n[train]\nepochs = \n', ".toml", 3, "Invalid value"),
        ('name = "x"\nname = "y"\n', ".toml", 2, "Cannot overwrite a value"),
        ('[train]\nepochs = 2\n[train]\nbatch_size = 4\n', ".toml", 3, "Cannot declare"),
    ],
)  # fmt: skip
def test_a_syntax_error_names_the_file_and_line(tmp_path, text, suffix, line, needle):
    p = tmp_path / f"c{suffix}"
    p.write_text(text)
    with pytest.raises(FormatError, match=rf"^{re.escape(str(p))}:{line}: config is not valid") as exc:
        load_config(p)
    assert needle in str(exc.value) and "\n" not in str(exc.value)


@pytest.mark.parametrize(
    ("text", "key", "first", "line"),
    [
        ('{\n  "train": {\n    "epochs": 2,\n    "batch_size": 4,\n    "epochs": 3\n  }\n}\n', "train.epochs", 3, 5),
        ('{"name": "a",\n "name": "b"}', "name", 1, 2),
        ('{\n "train": {"epochs": 2},\n "data": {"train": "x"},\n "train": {"batch_size": 4}\n}', "train", 2, 4),
        ('{"model": {"preset": "small",\n  "channels": 8, "channels": 16}}', "model.channels", 2, 2),
    ],
)
def test_a_json_key_given_twice_is_a_format_error(tmp_path, text, key, first, line):
    # json keeps the last silently: {"epochs": 2, ..., "epochs": 3} trained 3 epochs
    p = tmp_path / "c.json"
    p.write_text(text)
    with pytest.raises(FormatError, match=rf"^{re.escape(str(p))}:{line}: the key '{re.escape(key)}' is given twice"):
        load_config(p)
    with pytest.raises(FormatError, match=rf"\(also at line {first}\)"):
        load_config(p)


def test_the_same_name_in_different_objects_is_not_a_duplicate(tmp_path):
    p = tmp_path / "c.json"
    p.write_text('{"name": "train", "data": {"train": "x", "val": "x"}, "train": {"epochs": 2}, '
                 '"optim": {"name": "adam"}}')  # fmt: skip
    c = load_config(p)
    assert (c.name, c.data.train, c.data.val, c.train.epochs, c.optim.name) == ("train", "x", "x", 2, "adam")


@pytest.mark.parametrize(
    ("text", "suffix"),
    [
        ("[" * 100_000 + "]" * 100_000, ".json"),  # RecursionError before
        ('{"seed": 1' + "0" * 5000 + "}", ".json"),  # ValueError (int string conversion) before
        ("a = " + "[" * 5000 + "]" * 5000 + "\n", ".toml"),
        ("seed = 1" + "0" * 5000 + "\n", ".toml"),
    ],
)
def test_pathological_files_are_format_errors(tmp_path, text, suffix):
    p = tmp_path / f"c{suffix}"
    p.write_text(text)
    with pytest.raises(FormatError, match=rf"^{re.escape(str(p))}") as exc:
        load_config(p)
    assert len(str(exc.value)) < 300 and "set_int_max_str_digits" not in str(exc.value)


def test_a_folder_is_not_a_config(tmp_path, monkeypatch):
    with pytest.raises(ConfigNotFoundError, match=r": a folder, not a config file$"):
        load_config(tmp_path)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "demo_small_fusion").mkdir()  # a folder named like a preset does not hide it
    assert load_config("demo_small_fusion") == load_config(CONFIG_DIR / "demo_small_fusion.json")


def test_extends_errors_name_the_file_that_extends(tmp_path):
    p = tmp_path / "c.json"
    p.write_text('{\n  "extends": "no_such_parent",\n  "name": "x"\n}\n')
    with pytest.raises(ConfigNotFoundError, match=rf"^{re.escape(str(p))}: extends: config 'no_such_parent': no such"):
        load_config(p)
    p.write_text('{\n  "name": "x",\n  "extends": ""\n}\n')  # was: 'config <the folder>: no such file'
    with pytest.raises(
        ConfigError, match=rf"^extends: expected a file or preset name, got '' \(set at {re.escape(str(p))}:3\)"
    ):
        load_config(p)
    with pytest.raises(ConfigError, match=r"^extends: expected a file or preset name, got 3$"):
        load_config({"extends": 3})


# ------------------------------------------------------------------------------------------------
# Bad values in files name the file and line of the key
# ------------------------------------------------------------------------------------------------


def test_a_bad_value_in_a_json_file_names_its_line(tmp_path):
    p = tmp_path / "user.json"
    p.write_text('{\n  "extends": "demo_small_fusion",\n  "train": {\n    "batch_size": 4,\n'
                 '    "epochs": 2.5\n  }\n}\n')  # fmt: skip
    with pytest.raises(ConfigError, match=r"^train\.epochs: expected an integer >= 1, got 2\.5") as exc:
        load_config(p)
    assert str(exc.value).endswith(f"(set at {p}:5)")


def test_a_bad_value_in_a_toml_file_names_its_line(tmp_path):
    p = tmp_path / "user.toml"
    p.write_text('extends = "demo_small_fusion"\n# a comment\n[optim]\nlr = 1e-4\n\n[train]\nepochs = 2\n'
                 "batch_size = 0\n")  # fmt: skip
    with pytest.raises(ConfigError, match=r"^train\.batch_size: expected an integer >= 1, got 0") as exc:
        load_config(p)
    assert str(exc.value).endswith(f"(set at {p}:8)")
    p.write_text('name = "x"\ntrain.epochs = "two"\n')  # a dotted key at the top
    with pytest.raises(ConfigError, match=rf"^train\.epochs: .*\(set at {re.escape(str(p))}:2\)$"):
        load_config(p)
    p.write_text('name = "x"\ntrain = {epochs = 2, batch_size = -1}\n')  # an inline table: its line
    with pytest.raises(ConfigError, match=rf"^train\.batch_size: .*\(set at {re.escape(str(p))}:2\)$"):
        load_config(p)


def test_the_file_of_an_extends_chain_that_sets_the_key_is_named(tmp_path):
    parent = tmp_path / "parent.json"
    parent.write_text('{\n  "extends": "demo_small_fusion",\n  "optim": {\n    "lr": -1\n  }\n}\n')
    child = tmp_path / "child.json"
    child.write_text('{\n  "extends": "parent.json",\n  "name": "child"\n}\n')
    with pytest.raises(ConfigError, match=r"^optim\.lr: expected a finite number > 0, got -1") as exc:
        load_config(child)
    assert str(exc.value).endswith(f"(set at {parent}:4)")
    child.write_text('{\n  "extends": "parent.json",\n  "optim": {"lr": "fast"}\n}\n')  # the child's wins
    with pytest.raises(ConfigError, match=r"got 'fast'") as exc:
        load_config(child)
    assert str(exc.value).endswith(f"(set at {child}:3)")
    # a held-out error on a key the bundled preset sets, made wrong by the user's file
    child.write_text('{"extends": "demo_small_fusion", "data": {"train_sequences": "train_all"}}')
    with pytest.raises(ConfigError, match=r"^data\.val_sequences: 'val' overlaps") as exc:
        load_config(child)
    assert str(exc.value).endswith(f"(set at {CONFIG_DIR / 'demo_small_fusion.json'}:11)")


def test_errors_of_dicts_and_overrides_carry_no_file(tmp_path):
    with pytest.raises(ConfigError, match=r"^train\.epochs: expected an integer >= 1, got 0$"):
        load_config({"train": {"epochs": 0}})
    with pytest.raises(ConfigError, match=r"^train\.epochs: expected an integer >= 1, got 0$"):
        load_config(BASE, ["train.epochs=0"])


def test_a_json_float_in_an_integer_field_is_read_exactly(tmp_path):
    p = tmp_path / "c.json"
    p.write_text('{"seed": 9007199254740993.0, "train": {"epochs": 3.0, "max_steps": 1.5e3}, "optim": {"lr": 1e-4}}')
    c = load_config(p)
    assert c.seed == 9007199254740993 and c.train.epochs == 3 and c.train.max_steps == 1500
    assert type(c.optim.lr) is float and c.optim.lr == 1e-4
    assert _plain_types(c.to_dict()) and _plain_types(load_config(BASE, ["optim.lr=0.5"]).to_dict())
    p = tmp_path / "c.toml"
    p.write_text("seed = 9007199254740993.0\n[optim]\nlr = 1e-4\n")
    c = load_config(p)
    assert c.seed == 9007199254740993 and type(c.optim.lr) is float and _plain_types(c.to_dict())


# ------------------------------------------------------------------------------------------------
# The command line: one line, exit 1 for an unreadable file, 2 for a bad value
# ------------------------------------------------------------------------------------------------


def test_cli_reports_config_file_errors_in_one_line(capsys, tmp_path):
    dup = tmp_path / "dup.json"
    dup.write_text('{"extends": "demo_small_fusion",\n "train": {"epochs": 2, "epochs": 3}}')
    bad = tmp_path / "bad.toml"
    bad.write_text('extends = "demo_small_fusion"\n[optim]\nlr_decay = 5\n')
    latin = tmp_path / "latin.json"
    latin.write_bytes(b'{"name": "caf\xe9"}')
    cases = [
        ([str(dup)], 1, f"{dup}:2: the key 'train.epochs' is given twice"),
        ([str(latin)], 1, f"{latin}:1: config is not UTF-8 text"),
        ([str(bad)], 2, f"optim.lr_decay: expected a finite number > 0 and <= 1, got 5.0 (set at {bad}:3)"),
        ([BASE, "--set", 'data.train_sequences=[[1, "walking1"]'], 2, "data.train_sequences: "),
        ([BASE, "--set", "train.epoch=3"], 2, "unknown key 'train.epoch' (did you mean 'train.epochs'?)"),
    ]
    for argv, code, needle in cases:
        rc, out, err = _cli(capsys, *argv, "--print-config")
        assert rc == code and out == "" and err.count("\n") == 1, (argv, err)
        assert err.startswith("deepfuse train: error: ") and needle in err and "Traceback" not in err, (argv, err)


# ------------------------------------------------------------------------------------------------
# Hypothesis: random valid values round trip; one corrupted field names its key and line
# ------------------------------------------------------------------------------------------------

_SECTION_CLASSES = {"data": DataConfig, "optim": OptimConfig, "train": LoopConfig}
_TOP = {f: TrainConfig.spec(f) for f in TrainConfig.top_keys()}
_TEXT = st.text(alphabet="abcdefghijklmnopqrstuvwxyz0123456789_-./", min_size=1, max_size=12)
_TRAIN_PAIRS = st.lists(
    st.tuples(st.integers(1, 3), st.sampled_from(["walking1", "acting1", "freestyle1", "rom2"])), min_size=1, max_size=3
)


def _value_strategy(key: str, spec: Any) -> st.SearchStrategy:
    """Valid values of one field, from its check (ranges included)."""
    if key == "data.train_sequences":  # the held-out checks relate these two
        base = st.one_of(st.just("train"), _TRAIN_PAIRS.map(lambda ps: [list(p) for p in ps]))
    elif key == "data.val_sequences":
        base = st.just("val")
    elif key == "data.bone_directions":
        base = st.sampled_from(["default", "estimate"])
    elif isinstance(spec, tc._Int):
        low = spec.minimum if spec.minimum is not None else -(10**6)
        base = st.integers(low, spec.maximum if spec.maximum is not None else low + 10**12)
    elif isinstance(spec, tc._Float):
        base = st.floats(
            min_value=spec.minimum if spec.minimum is not None else -1e6,
            max_value=spec.maximum if spec.maximum is not None else 1e6,
            exclude_min=spec.above, exclude_max=spec.below, allow_nan=False, allow_infinity=False,
        )  # fmt: skip
    elif isinstance(spec, tc._Bool):
        base = st.booleans()
    elif isinstance(spec, tc._Choice):
        base = st.sampled_from(list(spec.choices))
    elif isinstance(spec, tc._Amp):
        base = st.sampled_from(["auto", True, False])
    elif isinstance(spec, tc._Device):
        base = st.sampled_from(["auto", "cpu", "cuda", "cuda:0", "cuda:3"])
    elif isinstance(spec, tc._Name):  # stays inside runs/
        base = _TEXT.filter(lambda t: Path(t).parts and not Path(t).is_absolute() and ".." not in Path(t).parts)
    elif isinstance(spec, tc._Str):
        base = _TEXT
    else:
        raise AssertionError(f"no strategy for {key} ({type(spec).__name__}): add one")
    return st.one_of(st.none(), base) if spec.optional and key != "data.val_sequences" else base


def _bad_values(key: str, spec: Any) -> list[Any]:
    """Values no field of this check takes (JSON-writable)."""
    if isinstance(spec, tc._Int):
        out = ["two", 2.5, True, [1], {"a": 1}]
        out += [spec.minimum - 1] if spec.minimum is not None else []
        return out + ([spec.maximum + 1] if spec.maximum is not None else [2**63])
    if isinstance(spec, tc._Float):
        out = ["fast", True, [0.5], float("nan"), float("inf")]
        out += [spec.minimum if spec.above else spec.minimum - 1] if spec.minimum is not None else []
        return out + ([spec.maximum if spec.below else spec.maximum + 1] if spec.maximum is not None else [])
    if isinstance(spec, tc._Bool):
        return [1, 0, "maybe", 0.5, [True]]
    if isinstance(spec, tc._Choice):
        return ["nosuch", 3, ["mean"]]
    if isinstance(spec, tc._Amp):
        return ["maybe", 2, [True]]
    if isinstance(spec, tc._Device):
        return ["mps", "cuda:x", 3]
    if isinstance(spec, tc._Sequences):
        return ["", [], [[0, "walking1"]], [[1]], [[1, ""]], 5]
    if isinstance(spec, tc._BoneTable):
        return ["foo", [[0, 0, 0]], 3]
    if isinstance(spec, tc._Name):
        return ["", 5, ["a"], "a\0b", "/", "/abs/run", "..", "a/../..", "."]
    if isinstance(spec, tc._Str):
        return ["", 5, ["a"], "a\0b"]
    raise AssertionError(f"no bad values for {key}")


_FIELDS: dict[str, Any] = {**_TOP}
for _name, _cls in _SECTION_CLASSES.items():
    _FIELDS.update({f"{_name}.{k}": _cls.spec(k) for k in _cls.keys()})


@st.composite
def _configs(draw) -> dict[str, Any]:
    """A partial config: a random subset of the fields, each a random valid value."""
    keys = draw(st.lists(st.sampled_from(sorted(_FIELDS)), min_size=1, max_size=12, unique=True))
    flat = {k: draw(_value_strategy(k, _FIELDS[k])) for k in keys}
    if flat.get("data.source") == "totalcapture":  # that source refuses the shard-only augmentations
        for k in ("data.max_shift", "data.center_jitter"):
            if flat.get(k):
                flat[k] = 0.0 if isinstance(_FIELDS[k], tc._Float) else 0
    return flat


def _nest(flat: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in flat.items():
        section, dot, name = k.partition(".")
        if dot:
            out.setdefault(section, {})[name] = v
        else:
            out[k] = v
    return out


def _json_lines(flat: dict[str, Any]) -> tuple[str, dict[str, int]]:
    """A JSON config of ``flat``, one key a line, and the line each key is on (an independent
    reference for the messages' ``FILE:LINE``)."""
    nested = _nest(flat)
    lines, where = ["{"], {}
    items = list(nested.items())
    for i, (k, v) in enumerate(items):
        comma = "," if i < len(items) - 1 else ""
        if k in _SECTION_CLASSES:
            lines.append(f"  {json.dumps(k)}: {{")
            sub = list(v.items())
            for j, (name, x) in enumerate(sub):
                where[f"{k}.{name}"] = len(lines) + 1
                lines.append(f"    {json.dumps(name)}: {json.dumps(x)}{',' if j < len(sub) - 1 else ''}")
            lines.append("  }" + comma)
        else:
            where[k] = len(lines) + 1
            lines.append(f"  {json.dumps(k)}: {json.dumps(v)}{comma}")
    lines.append("}")
    return "\n".join(lines) + "\n", where


def _expected(key: str, spec: Any, value: Any) -> Any:
    """The loaded value of a valid ``value`` (how each check normalises)."""
    if value is None:
        return None
    if isinstance(spec, tc._Int):
        return int(value)
    if isinstance(spec, tc._Float):
        return float(value)
    if isinstance(spec, tc._Sequences) and isinstance(value, list):
        return tuple(tuple(p) for p in value)
    if isinstance(spec, (tc._Choice, tc._Device)) and isinstance(value, str):
        return value.lower()
    return value


def _is_small_int(key: str, value: Any) -> bool:
    return isinstance(_FIELDS[key], tc._Int) and value is not None and abs(value) < 2**53


def _get(cfg: TrainConfig, key: str) -> Any:
    section, dot, name = key.partition(".")
    return getattr(getattr(cfg, section), name) if dot else getattr(cfg, key)


@given(flat=_configs())
def test_random_valid_configs_round_trip(flat):
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "user.json"
        text, _ = _json_lines(flat)
        p.write_text(text)
        cfg = load_config(p)
    for key, value in flat.items():
        if key == "out_dir" and value is None:
            continue  # null: runs/<name>, below
        got, want = _get(cfg, key), _expected(key, _FIELDS[key], value)
        assert got == want and type(got) is type(want), (key, value, got)
    if flat.get("out_dir") is None:
        assert cfg.out_dir == str(Path("runs") / cfg.name)  # "0/" gives runs/0
    assert load_config(_nest(flat)) == cfg  # a dict: the same
    assert TrainConfig.from_dict(json.loads(str(cfg))) == cfg and _plain_types(cfg.to_dict())
    # the command line: every key as --set KEY=JSON over the defaults gives the same config
    overrides = [f"{k}={json.dumps(v)}" for k, v in flat.items()]
    assert load_config({}, overrides) == cfg
    # and an integer written as a float (``2.0``, ``1e+16``) reads as that integer
    as_float = [f"{k}={json.dumps(float(v)) if _is_small_int(k, v) else json.dumps(v)}" for k, v in flat.items()]
    assert load_config({}, as_float) == cfg


@given(flat=_configs(), data=st.data())
def test_one_corrupted_field_names_its_key_and_line(flat, data):
    key = data.draw(st.sampled_from(sorted(flat)))
    bad = data.draw(st.sampled_from(_bad_values(key, _FIELDS[key])))
    broken = copy.deepcopy(flat)
    broken[key] = bad
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "user.json"
        text, where = _json_lines(broken)
        p.write_text(text)
        with pytest.raises(ConfigError) as exc:
            load_config(p)
    msg = str(exc.value)
    assert msg.startswith(f"{key}: expected") and exc.value.key == key, (key, bad, msg)
    assert msg.endswith(f"(set at {p}:{where[key]})"), (msg, where[key])
    assert "\n" not in msg and len(msg) < 500
    with pytest.raises(ConfigError, match=rf"^{re.escape(key)}: expected") as exc:
        load_config(_nest(broken))  # a dict: the same, without a file
    assert "(set at" not in str(exc.value)


def test_every_field_has_a_strategy_and_bad_values():
    # a field added later without a strategy here fails this test, not silently the hypothesis ones
    for key, spec in _FIELDS.items():
        _value_strategy(key, spec)
        assert _bad_values(key, spec), key
    assert set(list_presets()) == {p.stem for p in CONFIG_DIR.glob("*.json")}  # the presets tested above


@pytest.mark.parametrize("key, value", [("max_shift", 2), ("center_jitter", 30.0)])
def test_shard_only_augmentations_are_refused_for_the_totalcapture_source(key, value):
    """data.source='totalcapture' voxelises on the fly without these: set, they were ignored."""
    with pytest.raises(ConfigError, match=rf"^data\.{key}: .* applies to data\.source='shards' only"):
        load_config("paper_totalcapture", [f"data.{key}={value}"])
    assert getattr(load_config("paper_totalcapture_shards", [f"data.{key}={value}"]).data, key) == value
    assert load_config("paper_totalcapture", [f"data.{key}=0"]).data.source == "totalcapture"
