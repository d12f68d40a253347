"""Junk and edge cases of :class:`deepfuse.model.DeepFuseConfig`.

Each bad case gave a plain ``ValueError``, a raw builtin error (``TypeError`` from ``int(None)``,
``ValueError`` from ``float("x")``, ``OverflowError``), a silently wrong value (``0.5`` read as
joint 0, ``True`` as stride 1, an infinite ``theta``) or a hang (``depth=10**18`` computed
``2**depth``). Now a wrong type raises :class:`~deepfuse.errors.DTypeError` and a bad value
:class:`~deepfuse.errors.ArgumentError`, naming the field; the expected messages are written by
hand for the default config (64^3 input, 32^3 heatmaps of 70 mm, 21 joints, 13 IMUs).
"""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from deepfuse.errors import ArgumentError, DeepfuseError, DTypeError, FormatError
from deepfuse.model import DeepFuseConfig
from deepfuse.train_config import load_config
from deepfuse.weights import _model_config

CONFIGS = sorted((Path(__file__).resolve().parents[1] / "python" / "deepfuse" / "configs").glob("*.json"))
TC_START = (6, 4, 0, 12, 8, 13, 9, 18, 15, 19, 16, 20, 17)  # skeleton.IMU_BONE_START, written out
HEADS = "('soft', 'hard', 'fc')"


def _raises(exc_type, message, **kw):
    with pytest.raises(exc_type, match=f"^{re.escape(message)}$") as exc:
        DeepFuseConfig(**kw)
    assert isinstance(exc.value, DeepfuseError)
    return exc.value


# ------------------------------------------------------------------------------------------------
# Wrong types: DTypeError (a TypeError), naming the field
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        (dict(num_joints=None), "DeepFuseConfig.num_joints: must be a positive integer, got None"),  # int(None)
        (dict(channels="8"), "DeepFuseConfig.channels: must be a positive integer, got '8'"),
        (dict(num_cameras=True), "DeepFuseConfig.num_cameras: must be a positive integer, got True"),
        (dict(num_imus=[13]), "DeepFuseConfig.num_imus: must be a non-negative integer, got [13]"),
        (dict(fc_pool=np.bool_(True)), "DeepFuseConfig.fc_pool: must be a positive integer, got np.True_"),
        (dict(input_resolution="64"), "DeepFuseConfig.input_resolution: must be a positive integer, got '64'"),
        (dict(heatmap_resolution=None), "DeepFuseConfig.heatmap_resolution: must be a positive integer, got None"),
        (dict(stem_channels=b"1"), "DeepFuseConfig.stem_channels: must be a positive integer, got b'1'"),
        (dict(depth=None), "DeepFuseConfig.depth: must be a non-negative integer, got None"),
        (dict(num_blocks="1"), "DeepFuseConfig.num_blocks: must be a non-negative integer, got '1'"),
        (dict(channel_increase=None), "DeepFuseConfig.channel_increase: must be a non-negative integer, got None"),
        (dict(stem_stride=None), "DeepFuseConfig.stem_stride: must be 1 or 2 (and <= 2), got None"),
        (dict(stem_stride=True), "DeepFuseConfig.stem_stride: must be 1 or 2 (and <= 2), got True"),  # was stride 1
        (dict(head=3), f"DeepFuseConfig.head: expected one of {HEADS}, got 3"),
        (dict(head=None), f"DeepFuseConfig.head: expected one of {HEADS}, got None"),
        (dict(theta="3"), "DeepFuseConfig.theta: must be a finite number > 0, got '3'"),
        (dict(theta=True), "DeepFuseConfig.theta: must be a finite number > 0, got True"),
        (dict(voxel_size=None), "DeepFuseConfig.voxel_size: must be a finite number > 0, got None"),
        (dict(heatmap_sigma="x"), "DeepFuseConfig.heatmap_sigma: must be a finite number > 0 (or None: one heatmap voxel), got 'x'"),
        (dict(bone_radius="70"), "DeepFuseConfig.bone_radius: must be a finite number >= 0 (or None: one heatmap voxel), got '70'"),
        (dict(bone_temperature=[1.0]), "DeepFuseConfig.bone_temperature: must be a finite number > 0 (or None: a quarter heatmap voxel), got [1.0]"),
        (dict(bone_max_length="1"), "DeepFuseConfig.bone_max_length: must be a finite number > 0 (or None: half-lines), got '1'"),
        (dict(random_shut_p="0.2"), "DeepFuseConfig.random_shut_p: must be in [0, 1], got '0.2'"),
        (dict(loss_scale=None), "DeepFuseConfig.loss_scale: must be a finite number > 0, got None"),
        (dict(vision_only="no"), "DeepFuseConfig.vision_only: must be True or False, got 'no'"),  # was truthy
        (dict(soft_bones=1), "DeepFuseConfig.soft_bones: must be True or False, got 1"),
        (dict(stage2_features=None), "DeepFuseConfig.stage2_features: must be True or False, got None"),
        (dict(imu_bone_start=3), "DeepFuseConfig.imu_bone_start: must be a sequence of joint indices (or None), got 3"),
        (dict(imu_bone_start="0123456789abc"), "DeepFuseConfig.imu_bone_start: must be a sequence of joint indices (or None), got '0123456789abc'"),
        (dict(imu_bone_start=np.array(3)), "DeepFuseConfig.imu_bone_start: must be a sequence of joint indices (or None), got array(3)"),
        (dict(imu_bone_start=[None] * 13), "DeepFuseConfig.imu_bone_start: indices must be integers, got " + repr((None,) * 13)),
        (dict(imu_bone_start=[True] + [0] * 12), "DeepFuseConfig.imu_bone_start: indices must be integers, got " + repr((True,) + (0,) * 12)),
    ],
)  # fmt: skip
def test_a_wrong_type_raises_dtype_error_naming_the_field(kw, message):
    assert isinstance(_raises(DTypeError, message, **kw), TypeError)


# ------------------------------------------------------------------------------------------------
# Bad values: ArgumentError (a ValueError), naming the field
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        (dict(num_joints=0), "DeepFuseConfig.num_joints: must be a positive integer, got 0"),
        (dict(num_joints=21.5), "DeepFuseConfig.num_joints: must be a positive integer, got 21.5"),
        (dict(channels=math.nan), "DeepFuseConfig.channels: must be a positive integer, got nan"),  # int(nan)
        (dict(channels=math.inf), "DeepFuseConfig.channels: must be a positive integer, got inf"),  # OverflowError
        (dict(num_imus=-1), "DeepFuseConfig.num_imus: must be a non-negative integer, got -1"),
        (dict(num_blocks=-1), "DeepFuseConfig.num_blocks: must be a non-negative integer, got -1"),
        (dict(channel_increase=1.5), "DeepFuseConfig.channel_increase: must be a non-negative integer, got 1.5"),
        (dict(depth=-1), "DeepFuseConfig.depth: must be a non-negative integer, got -1"),
        (dict(depth=5), "DeepFuseConfig.depth: heatmap_resolution 32 must be divisible by 2**depth with at least 2 voxels left at the bottom, got depth=5"),
        (dict(heatmap_resolution=24), "DeepFuseConfig: input_resolution / heatmap_resolution must be a power of two, got 64 / 24"),
        (dict(stem_stride=3), "DeepFuseConfig.stem_stride: must be 1 or 2 (and <= 2), got 3"),
        (dict(stem_stride=1.5), "DeepFuseConfig.stem_stride: must be 1 or 2 (and <= 2), got 1.5"),
        (dict(stem_stride=2, heatmap_resolution=64), "DeepFuseConfig.stem_stride: must be 1 or 2 (and <= 1), got 2"),
        (dict(head="argmax"), f"DeepFuseConfig.head: expected one of {HEADS}, got 'argmax'"),
        (dict(theta=0), "DeepFuseConfig.theta: must be a finite number > 0, got 0"),
        (dict(theta=math.nan), "DeepFuseConfig.theta: must be a finite number > 0, got nan"),
        (dict(theta=math.inf), "DeepFuseConfig.theta: must be a finite number > 0, got inf"),  # was accepted
        (dict(fc_pool=3), "DeepFuseConfig.fc_pool: must divide heatmap_resolution 32, got 3"),
        (dict(imu_bone_start=[0.5] + [0] * 12), "DeepFuseConfig.imu_bone_start: indices must be integers, got " + repr((0.5,) + (0,) * 12)),  # was joint 0
        (dict(imu_bone_start=[math.nan] * 13), "DeepFuseConfig.imu_bone_start: indices must be integers, got " + repr((math.nan,) * 13)),
        (dict(imu_bone_start=(0, 1)), "DeepFuseConfig.imu_bone_start: needs num_imus=13 entries, got 2"),
        (dict(imu_bone_start=(21,) * 13), "DeepFuseConfig.imu_bone_start: indices must be in [0, 21), got " + repr((21,) * 13)),
        (dict(num_joints=17), "DeepFuseConfig.imu_bone_start: no default start joints for num_joints=17 with num_imus=13; give one start joint per IMU, or num_imus=0 (no IMU-bone layer)"),
        (dict(random_shut_p=1.5), "DeepFuseConfig.random_shut_p: must be in [0, 1], got 1.5"),
        (dict(loss_scale=0.0), "DeepFuseConfig.loss_scale: must be a finite number > 0, got 0.0"),
        (dict(loss_scale=10**400), "DeepFuseConfig.loss_scale: must be a finite number > 0, got an integer of about 401 digits"),  # OverflowError
        (dict(bone_max_length=0.0), "DeepFuseConfig.bone_max_length: must be a finite number > 0 (or None: half-lines), got 0.0"),
        (dict(voxel_size=-35.0), "DeepFuseConfig.voxel_size: must be a finite number > 0, got -35.0"),
        (dict(voxel_size=1e308), "DeepFuseConfig.voxel_size: the heatmap voxel size voxel_size * input_resolution / heatmap_resolution must be a finite number > 0, got inf"),
        (dict(heatmap_sigma=0), "DeepFuseConfig.heatmap_sigma: must be a finite number > 0 (or None: one heatmap voxel), got 0"),
        (dict(bone_radius=-1), "DeepFuseConfig.bone_radius: must be a finite number >= 0 (or None: one heatmap voxel), got -1"),
        (dict(bone_temperature=0.0), "DeepFuseConfig.bone_temperature: must be a finite number > 0 (or None: a quarter heatmap voxel), got 0.0"),
    ],
)  # fmt: skip
def test_a_bad_value_raises_argument_error_naming_the_field(kw, message):
    assert isinstance(_raises(ArgumentError, message, **kw), ValueError)


NON_FINITE_MESSAGES = {
    "voxel_size": "must be a finite number > 0",
    "theta": "must be a finite number > 0",
    "heatmap_sigma": "must be a finite number > 0 (or None: one heatmap voxel)",
    "bone_radius": "must be a finite number >= 0 (or None: one heatmap voxel)",
    "bone_temperature": "must be a finite number > 0 (or None: a quarter heatmap voxel)",
    "bone_max_length": "must be a finite number > 0 (or None: half-lines)",
    "loss_scale": "must be a finite number > 0",
    "random_shut_p": "must be in [0, 1]",
}


@pytest.mark.parametrize("field", sorted(NON_FINITE_MESSAGES))
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_a_non_finite_float_is_refused(field, value):
    """inf voxel_size / theta / heatmap_sigma / bone_radius / bone_temperature / bone_max_length
    loaded before (they only had to be > 0)."""
    _raises(ArgumentError, f"DeepFuseConfig.{field}: {NON_FINITE_MESSAGES[field]}, got {value!r}", **{field: value})


def test_a_huge_depth_is_refused_at_once():
    """``depth=10**18`` computed ``2**depth`` (no end, memory growing without bound). Run in a
    child process with a memory cap and a deadline so the unfixed code fails rather than hangs:
    the cap turns the growth into a MemoryError (not the refusal the test wants), and the
    deadline (minutes, for what takes milliseconds) catches a computation that never ends."""
    code = (
        "import resource\n"
        "from deepfuse.model import DeepFuseConfig\n"
        "with open('/proc/self/statm') as f: pages = int(f.read().split()[0])\n"
        "cap = pages * resource.getpagesize() + 2**31\n"
        "resource.setrlimit(resource.RLIMIT_AS, (cap, resource.getrlimit(resource.RLIMIT_AS)[1]))\n"
        "for depth in (10**18, 2**4000, 10**5000):\n"
        "    try:\n"
        "        DeepFuseConfig(depth=depth)\n"
        "        print('accepted', depth.bit_length())\n"
        "    except BaseException as exc:\n"
        "        print(type(exc).__name__, exc)\n"
        "print('done')\n"
    )
    if not Path("/proc/self/statm").exists():
        pytest.skip("needs /proc (Linux) to cap the child's memory")
    try:
        run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    except subprocess.TimeoutExpired as exc:
        pytest.fail(f"DeepFuseConfig(depth=<huge>) did not return within 300 s: {exc.stdout!r}")
    assert run.returncode == 0, run.stderr
    head = "ArgumentError DeepFuseConfig.depth: must be at most 9 (the most the library runs), got "
    assert run.stdout.splitlines() == [head + "1000000000000000000", head + "an integer of about 1205 digits",
                                       head + "an integer of about 5001 digits", "done"]  # fmt: skip


def test_huge_integers_are_named_without_printing_them():
    """``repr`` of an integer past ``sys.get_int_max_str_digits()`` digits raises ValueError."""
    _raises(
        ArgumentError,
        "DeepFuseConfig.num_joints: must be at most 1024 (the most the library runs), got an integer of about 5001 "
        "digits",
        num_joints=10**5000,
    )
    _raises(
        ArgumentError,  # float * 2**2000 raised OverflowError
        "DeepFuseConfig.input_resolution: must be at most 1024 (the most the library runs), got an integer of about "
        "603 digits",
        input_resolution=2**2000,
        heatmap_resolution=2**2000,
        depth=0,
        fc_pool=1,
    )


# ------------------------------------------------------------------------------------------------
# from_dict and the callers that catch ValueError / TypeError
# ------------------------------------------------------------------------------------------------


def test_from_dict_errors():
    with pytest.raises(ArgumentError, match=r"^DeepFuseConfig\.from_dict: unknown keys \['bogus'\]$"):
        DeepFuseConfig.from_dict({"bogus": 1})
    with pytest.raises(ArgumentError, match=r"^DeepFuseConfig\.from_dict: unknown keys \[1, 'x'\]$"):
        DeepFuseConfig.from_dict({1: 2, "x": 3})  # sorted() of mixed keys raised TypeError
    with pytest.raises(DTypeError, match=r"^DeepFuseConfig\.from_dict: expected a dict, got list$"):
        DeepFuseConfig.from_dict([("num_joints", 21)])
    with pytest.raises(DTypeError, match=r"^DeepFuseConfig\.num_joints: must be a positive integer, got None$"):
        DeepFuseConfig.from_dict({"num_joints": None})


def test_stored_configs_still_raise_format_error():
    """weights.py turns an invalid stored config (``except (TypeError, ValueError)``) into a
    FormatError naming the file; the new classes are subclasses of those builtins."""
    for bad, inner in (({"num_joints": None}, "DeepFuseConfig.num_joints: must be a positive integer, got None"),
                       ({"theta": math.inf}, "DeepFuseConfig.theta: must be a finite number > 0, got inf")):  # fmt: skip
        with pytest.raises(FormatError) as exc:
            _model_config(bad, Path("m.pt"), "checkpoint")
        assert str(exc.value) == f"m.pt: invalid model config in the checkpoint ({inner})"


# ------------------------------------------------------------------------------------------------
# Valid input: the same field values as before
# ------------------------------------------------------------------------------------------------

DEFAULT = dict(
    num_cameras=8, num_joints=21, input_resolution=64, voxel_size=35.0, heatmap_resolution=32,
    stem_channels=32, stem_stride=1, channels=64, channel_increase=32, depth=3, num_blocks=1,
    stage2_features=True, head="soft", theta=3.0, heatmap_sigma=70.0, fc_pool=4, vision_only=False,
    num_imus=13, imu_bone_start=TC_START, bone_radius=70.0, bone_max_length=None, soft_bones=False,
    bone_temperature=17.5, random_shut_p=0.2, loss_scale=1e-6,
)  # fmt: skip
SMALL = dict(
    DEFAULT, input_resolution=32, voxel_size=70.0, heatmap_resolution=16, stem_channels=16, stem_stride=2,
    channels=32, channel_increase=16, depth=2, heatmap_sigma=140.0, bone_radius=140.0, bone_temperature=35.0,
)  # fmt: skip


def _fields(cfg: DeepFuseConfig) -> dict:
    return {k: getattr(cfg, k) for k in DEFAULT}


def _types(d: dict) -> dict:
    return {k: type(v).__name__ for k, v in d.items()}


@pytest.mark.parametrize(
    ("cfg", "expected"),
    [
        (DeepFuseConfig(), DEFAULT),
        (DeepFuseConfig.paper(), DEFAULT),
        (DeepFuseConfig.small(), SMALL),
        (DeepFuseConfig.small(num_joints=17, vision_only=True), dict(SMALL, num_joints=17, vision_only=True, num_imus=0, imu_bone_start=())),
        (DeepFuseConfig(theta=3, loss_scale=1, random_shut_p=0, bone_radius=0, bone_max_length=300), dict(DEFAULT, theta=3, loss_scale=1, random_shut_p=0, bone_radius=0.0, bone_max_length=300)),
    ],
)  # fmt: skip
def test_valid_configs_keep_their_values(cfg, expected):
    assert _fields(cfg) == expected
    assert _types(_fields(cfg)) == _types(expected)  # 3 stays the int 3: to_dict writes what it did


def test_numbers_that_hold_integers_are_normalised():
    """An integral float made the network fail (``torch.empty`` of float sizes); NumPy integers
    and a NumPy index array are accepted and stored as plain ``int`` (JSON-safe ``to_dict``)."""
    cfg = DeepFuseConfig(num_joints=21.0, channels=np.int64(64), depth=np.int32(3), stem_stride=1.0,
                         imu_bone_start=np.array(TC_START), vision_only=np.bool_(False))  # fmt: skip
    assert _fields(cfg) == DEFAULT and _types(_fields(cfg)) == _types(DEFAULT)
    assert type(cfg.imu_bone_start[0]) is int
    json.dumps(cfg.to_dict())  # np.int64 is not JSON serialisable


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_bundled_configs_give_plain_field_types(path):
    """Every bundled run config builds a network config of the canonical field types."""
    cfg = load_config(path).network()
    want = {k: type(v) for k, v in DEFAULT.items() if v is not None}
    for k, t in want.items():
        assert type(getattr(cfg, k)) is t, (k, getattr(cfg, k))
    assert all(type(i) is int for i in cfg.imu_bone_start)
    assert DeepFuseConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


# ------------------------------------------------------------------------------------------------
# Upper limits: the most the library runs, the same table as the training config's model ranges
# ------------------------------------------------------------------------------------------------

#: Written out by hand (the limits stated in docs/model.md); the code's table must hold exactly these.
LIMITS = {"num_cameras": 1024, "num_joints": 1024, "num_imus": 1024, "input_resolution": 1024,
          "heatmap_resolution": 1024, "fc_pool": 1024, "stem_channels": 4096, "channels": 4096,
          "channel_increase": 4096, "depth": 9, "num_blocks": 256, "voxel_size": 1e6, "heatmap_sigma": 1e6,
          "bone_radius": 1e6, "bone_max_length": 1e6, "bone_temperature": 1e6, "theta": 1e6,
          "loss_scale": 1e6}  # fmt: skip


def test_the_limits_table_is_the_documented_one_and_the_training_config_uses_it():
    from deepfuse.train_config import _MODEL_RANGES, MODEL_FIELD_LIMITS

    assert MODEL_FIELD_LIMITS == LIMITS
    for name, most in LIMITS.items():
        assert _MODEL_RANGES[name].limited and _MODEL_RANGES[name].maximum == most, name


@pytest.mark.parametrize(
    "kw, message",
    [
        # was accepted: DeepFuse() then asked torch for 5000 x 5000 x 27 weights per layer
        (dict(channels=5000), "DeepFuseConfig.channels: must be at most 4096 (the most the library runs), got 5000"),
        (dict(num_cameras=1025), "DeepFuseConfig.num_cameras: must be at most 1024 (the most the library runs), got 1025"),
        (dict(num_blocks=257), "DeepFuseConfig.num_blocks: must be at most 256 (the most the library runs), got 257"),
        (dict(theta=10**7), "DeepFuseConfig.theta: must be at most 1e6 (the most the library runs), got 10000000"),
        (dict(voxel_size=2e6), "DeepFuseConfig.voxel_size: must be at most 1e6 (the most the library runs), got 2000000.0"),
        (dict(bone_max_length=1.5e6),
         "DeepFuseConfig.bone_max_length: must be at most 1e6 (the most the library runs), got 1500000.0"),
        (dict(heatmap_sigma=1e7), "DeepFuseConfig.heatmap_sigma: must be at most 1e6 (the most the library runs), got 10000000.0"),
    ],
)  # fmt: skip
def test_values_above_the_limits_are_refused(kw, message):
    _raises(ArgumentError, message, **kw)


def test_the_limits_themselves_are_accepted_and_defaults_derived_from_them_are_not_limited():
    c = DeepFuseConfig(channels=4096, stem_channels=4096, channel_increase=4096, num_blocks=256, theta=1e6,
                       loss_scale=1e6, bone_max_length=1e6, voxel_size=1e6)  # fmt: skip
    assert (c.channels, c.num_blocks, c.theta, c.voxel_size) == (4096, 256, 1e6, 1e6)
    # the default heatmap sigma is one heatmap voxel: 1e6 mm x 64 / 32, past the limit of a given one
    assert c.heatmap_sigma == 2e6 and c.bone_radius == 2e6 and c.bone_temperature == 5e5
