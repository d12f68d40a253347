"""Upper limits of the numeric training-config fields (python/deepfuse/train_config.py).

Absurd finite values (``optim.lr=1e300``, ``train.epochs=10**18``, a 10**12 batch, a 4096-voxel
grid, 1e200 mm voxels) used to load and fail much later, far from the config line (an overflow,
memory running out, an hour-long loop). Each field now has a limit, the most the library runs: the
limit itself loads, the next value is a ``ConfigError`` naming the key and the whole range, with
``(set at FILE:LINE)`` for a value set in a file. The limits are written out here by hand (an
independent reference); only configs are loaded, nothing is trained.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

import deepfuse as df
from deepfuse.train_config import ConfigError, list_presets, load_config

BASE = "demo_small_fusion"

#: key -> (least, most, optional): the integer fields and their ranges
INT_LIMITS = {
    "train.epochs": (1, 100_000, False),
    "train.batch_size": (1, 65_536, False),
    "train.max_steps": (1, 10**9, True),
    "train.checkpoint_every": (0, 10**9, False),
    "train.keep_checkpoints": (1, 100_000, False),
    "train.log_every": (1, 10**9, False),
    "train.val_every": (1, 100_000, False),
    "train.threads": (1, 1024, True),
    "data.frame_stride": (1, 100_000, False),
    "data.val_frame_stride": (1, 100_000, False),
    "data.val_max_samples": (1, 10**9, True),
    "data.mcv_resolution": (1, 1024, False),
    "data.max_shift": (0, 1024, False),
    "data.num_workers": (0, 1024, False),
    "optim.lr_step_epochs": (1, 100_000, False),
    "model.num_cameras": (1, 1024, False),
    "model.num_joints": (1, 1024, False),
    "model.input_resolution": (1, 1024, False),
    "model.heatmap_resolution": (1, 1024, False),
    "model.fc_pool": (1, 1024, False),
    "model.stem_channels": (1, 4096, False),
    "model.channels": (1, 4096, False),
    "model.channel_increase": (0, 4096, False),
    "model.depth": (0, 9, False),
    "model.num_blocks": (0, 256, False),
    "model.num_imus": (0, 1024, False),
}

#: key -> (lower-bound text, most, optional): the float fields and their ranges
FLOAT_LIMITS = {
    "optim.lr": ("> 0", 1e8, False),
    "optim.eps": ("> 0", 1.0, False),
    "optim.weight_decay": (">= 0", 10.0, False),
    "optim.grad_clip": ("> 0", 1e6, True),
    "data.mcv_voxel_size": ("> 0", 1e6, False),
    "data.center_jitter": (">= 0", 1e6, False),
    "model.voxel_size": ("> 0", 1e6, False),
    "model.theta": ("> 0", 1e6, False),
    "model.heatmap_sigma": ("> 0", 1e6, True),
    "model.bone_radius": (">= 0", 1e6, True),
    "model.bone_max_length": ("> 0", 1e6, True),
    "model.bone_temperature": ("> 0", 1e6, True),
    "model.loss_scale": ("> 0", 1e6, False),
}


def _get(cfg, key: str):
    section, _, name = key.partition(".")
    if section == "model":
        return getattr(cfg.network(), name)
    return getattr(getattr(cfg, section), name)


def _int_message(key: str, value: int) -> str:
    lo, hi, optional = INT_LIMITS[key]
    return f"{key}: expected an integer in {lo}..{hi}{' or null' if optional else ''}, got {value} (too large)"


def _float_message(key: str, value: float) -> str:
    low, hi, optional = FLOAT_LIMITS[key]
    null = " or null" if optional else ""
    return f"{key}: expected a finite number {low} and <= {hi:g}{null}, got {value!r} (too large)"


# ------------------------------------------------------------------------------------------------
# Past the limit: refused at once, naming the key and the range
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("key", sorted(INT_LIMITS))
def test_an_integer_past_its_limit_is_refused_with_the_range(key):
    hi = INT_LIMITS[key][1]
    for value in (hi + 1, 10**18):  # 10**18: what loaded before (any int64 did)
        for overrides in ([f"{key}={value}"], {key: value}):
            with pytest.raises(ConfigError) as exc:
                load_config(BASE, overrides)
            assert str(exc.value) == _int_message(key, value) and exc.value.key == key
            assert isinstance(exc.value, df.DeepfuseError) and isinstance(exc.value, ValueError)


@pytest.mark.parametrize("key", sorted(FLOAT_LIMITS))
def test_a_float_past_its_limit_is_refused_with_the_range(key):
    hi = FLOAT_LIMITS[key][1]
    for value in (math.nextafter(hi, math.inf), 1e300):  # 1e300: what loaded before (any finite did)
        for overrides in ([f"{key}={value!r}"], {key: value}):
            with pytest.raises(ConfigError) as exc:
                load_config(BASE, overrides)
            assert str(exc.value) == _float_message(key, value) and exc.value.key == key


def test_the_defects_of_the_report_are_refused():
    cases = {
        "optim.lr=1e300": "optim.lr: expected a finite number > 0 and <= 1e+08, got 1e+300 (too large)",
        "train.epochs=1000000000000000000": (
            "train.epochs: expected an integer in 1..100000, got 1000000000000000000 (too large)"
        ),
        "train.batch_size=1000000000000": (
            "train.batch_size: expected an integer in 1..65536, got 1000000000000 (too large)"
        ),
        "train.batch_size=1e12": "train.batch_size: expected an integer in 1..65536, got 1000000000000.0 (too large)",
        "data.mcv_resolution=4096": "data.mcv_resolution: expected an integer in 1..1024, got 4096 (too large)",
        "data.mcv_voxel_size=1e200": (
            "data.mcv_voxel_size: expected a finite number > 0 and <= 1e+06, got 1e+200 (too large)"
        ),
        # a literal of more than 40 digits keeps its short form
        "train.epochs=1e50": "train.epochs: expected an integer in 1..100000, got 1e+50 (too large)",
    }
    for override, message in cases.items():
        with pytest.raises(ConfigError) as exc:
            load_config(BASE, [override])
        assert str(exc.value) == message


def test_a_value_past_its_limit_in_a_file_names_the_file_and_line(tmp_path):
    p = tmp_path / "user.json"
    p.write_text('{\n  "extends": "demo_small_fusion",\n  "train": {\n    "epochs": 1000000000000000000\n  }\n}\n')
    with pytest.raises(ConfigError) as exc:
        load_config(p)
    want = f"train.epochs: expected an integer in 1..100000, got 1000000000000000000 (too large) (set at {p}:4)"
    assert str(exc.value) == want and exc.value.key == "train.epochs"
    t = tmp_path / "user.toml"
    t.write_text('extends = "demo_small_fusion"\n# a comment\n[optim]\nlr = 1e300\n')
    with pytest.raises(ConfigError) as exc:
        load_config(t)
    assert (
        str(exc.value) == f"optim.lr: expected a finite number > 0 and <= 1e+08, got 1e+300 (too large) (set at {t}:4)"
    )
    t.write_text('extends = "demo_small_fusion"\n[data]\nmcv_resolution = 2048\n')
    with pytest.raises(ConfigError) as exc:
        load_config(t)
    assert str(exc.value) == f"data.mcv_resolution: expected an integer in 1..1024, got 2048 (too large) (set at {t}:3)"
    m = tmp_path / "model.json"
    m.write_text('{"extends": "demo_small_fusion",\n "model": {"preset": "small",\n  "depth": 64}}\n')
    with pytest.raises(ConfigError) as exc:
        load_config(m)
    assert str(exc.value) == f"model.depth: expected an integer in 0..9, got 64 (too large) (set at {m}:3)"


def test_the_cli_refuses_a_value_past_its_limit_in_one_line(capsys):
    from deepfuse.cli import main

    rc = main(["train", BASE, "--set", "train.epochs=1000000000000000000", "--print-config"])
    out, err = capsys.readouterr()
    assert rc == 2 and out == "" and err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith("deepfuse train: error: train.epochs: expected an integer in 1..100000, got ")


# ------------------------------------------------------------------------------------------------
# Up to the limit: every value still loads, as before
# ------------------------------------------------------------------------------------------------

#: model overrides a limit needs to build a network (the relations DeepFuseConfig checks)
_FULL_GRID = {"model.input_resolution": 1024, "model.heatmap_resolution": 1024, "model.stem_stride": 1}
_MODEL_CONTEXT = {
    "model.num_joints": {"model.vision_only": True},  # no default IMU-bone start joints for 1024
    "model.heatmap_resolution": _FULL_GRID,
    "model.fc_pool": _FULL_GRID,
    "model.depth": _FULL_GRID,  # 1024 / 2**9: the 2 voxels an hourglass needs at its bottom
    "model.num_imus": {"model.num_joints": 1024, "model.imu_bone_start": [0] * 1024},
}


@pytest.mark.parametrize("key", sorted(INT_LIMITS))
def test_an_integer_at_its_limit_loads(key):
    lo, hi, _ = INT_LIMITS[key]
    for value in (hi,) if key.startswith("model.") else (lo, hi):  # a model's least needs other fields
        cfg = load_config(BASE, {**_MODEL_CONTEXT.get(key, {}), key: value})
        got = _get(cfg, key)
        assert got == value and type(got) is int


@pytest.mark.parametrize("key", sorted(FLOAT_LIMITS))
def test_a_float_at_its_limit_loads(key):
    hi = FLOAT_LIMITS[key][1]
    cfg = load_config(BASE, [f"{key}={hi!r}"])
    got = _get(cfg, key)
    assert got == hi and type(got) is float


def test_lower_bound_messages_are_unchanged():
    for override, message in {
        "train.epochs=0": "train.epochs: expected an integer >= 1, got 0",
        "train.epochs=two": "train.epochs: expected an integer >= 1, got 'two'",
        "train.max_steps=0": "train.max_steps: expected an integer >= 1 or null, got 0",
        "optim.lr=0": "optim.lr: expected a finite number > 0, got 0.0",
        "optim.lr=inf": "optim.lr: expected a finite number > 0, got 'inf'",
        "optim.lr_decay=5": "optim.lr_decay: expected a finite number > 0 and <= 1, got 5.0",  # a range, not a limit
    }.items():
        with pytest.raises(ConfigError) as exc:
            load_config(BASE, [override])
        assert str(exc.value) == message


def test_the_presets_and_the_values_of_other_tests_load():
    for name in list_presets():
        load_config(name)
    cfg = load_config(BASE, ["optim.lr=1e8", "train.max_steps=6"])  # test_train_resume_and_failures.py's divergence
    assert cfg.optim.lr == 1e8 and cfg.train.max_steps == 6
    micro = {"preset": None, "num_cameras": 8, "input_resolution": 8, "voxel_size": 280.0, "heatmap_resolution": 4,
             "stem_channels": 4, "stem_stride": 1, "channels": 8, "channel_increase": 4, "depth": 1, "num_blocks": 1}  # fmt: skip
    cfg = load_config({"extends": BASE, "model": micro})  # tests/test_train.py's MICRO network
    assert cfg.network().voxel_size == 280.0 and cfg.network().depth == 1


def test_each_field_documents_its_limit():
    text = load_config(BASE).describe()
    for line in (
        "train.epochs = 3  # passes over the training set, 1..100000",
        "train.batch_size = 8  # samples per step and replica, 1..65536",
        "data.mcv_resolution = 64  # voxels per side of the sampling grid",
        "optim.lr = 0.001  # learning rate, (0, 1e+08]",
    ):
        assert line in text, line
    rows = [r for r in text.splitlines() if r.split(" = ")[0] in {*INT_LIMITS, *FLOAT_LIMITS}]
    for row in rows:
        key = row.split(" = ")[0]
        hi = INT_LIMITS[key][1] if key in INT_LIMITS else FLOAT_LIMITS[key][1]
        assert re.search(rf"\b{re.escape(str(hi) if key in INT_LIMITS else f'{hi:g}')}\b", row), row


# ------------------------------------------------------------------------------------------------
# The limits are the library's: the same numbers as the CLI, the grid and the thread pool
# ------------------------------------------------------------------------------------------------


def test_the_limits_are_those_of_the_grid_the_cli_and_the_thread_pool():
    from deepfuse._cli_args import HULL_RESOLUTION_RANGE, HULL_SIDE_RANGE
    from deepfuse._threads import set_num_threads
    from deepfuse.errors import GridError
    from deepfuse.geometry import VoxelGrid

    assert INT_LIMITS["data.mcv_resolution"][1] == HULL_RESOLUTION_RANGE[1] == 1024
    assert FLOAT_LIMITS["data.mcv_voxel_size"][1] == HULL_SIDE_RANGE[1]
    VoxelGrid(resolution=1024)
    with pytest.raises(GridError):
        VoxelGrid(resolution=1025)  # the grid (and the Rust kernel) refuses what the config now does
    set_num_threads(1024)
    set_num_threads(None)
    with pytest.raises(df.ArgumentError):
        set_num_threads(1025)


def test_bone_direction_vectors_whose_length_overflows_are_refused():
    ok = [[0.0, 0.0, -1.0]] * 13
    for bad in ([1e200, 1e200, 0.0], [1e-200, 0.0, 0.0]):  # loaded before
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):  # what training did with them
            direction = np.asarray(bad) / np.linalg.norm(bad)
        assert not (np.isfinite(direction).all() and np.any(direction))  # 0 or NaN, not a direction
    for bad in ([1e200, 1e200, 0.0], [1e-200, 0.0, 0.0], [2e6, 0.0, 0.0], [0.0, 0.0, 9e-7]):
        table = [*ok[:12], bad]
        with pytest.raises(ConfigError, match=r"^data\.bone_directions: .*each needs a length in 1e-06\.\.1e\+06\)$"):
            load_config(BASE, {"data.bone_directions": table})
    for fine in ([1e-6, 0.0, 0.0], [0.0, -450.0, 0.0], [1e6, 0.0, 0.0]):  # lengths the limit keeps
        cfg = load_config(BASE, {"data.bone_directions": [*ok[:12], fine]})
        assert cfg.data.bone_directions[12] == tuple(fine)
