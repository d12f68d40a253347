"""The training configuration: frozen, validated dataclasses, one per section of a config file.

A config file (JSON or TOML) or a preset in ``deepfuse/configs/`` has the top-level keys ``name``,
``out_dir``, ``seed`` and four sections::

    TrainConfig
      model : ModelSpec    preset ("small" / "paper" / null) + any DeepFuseConfig field
      data  : DataConfig   where the samples come from and how they are augmented
      optim : OptimConfig  optimiser and learning-rate schedule
      train : LoopConfig   epochs, batch size, device, AMP, checkpoints, logging

Every field is checked when the dataclass is built (type and range; the error names the key, e.g.
``train.epochs: expected an integer >= 1, got 'two'``, and for a key set in a file ends with
``(set at FILE:LINE)``), so a config that loads is a config that runs. A numeric field also has a
limit, the most the library runs (a grid of 1024 voxels a side as the Rust kernel, 100000 epochs,
a batch of 65536, lengths up to 1e6 mm, ...: each field's doc in :meth:`TrainConfig.describe`
names its own); a value past it is refused with the whole range, ``train.epochs: expected an
integer in 1..100000, got 1000000 (too large)``, rather than failing an hour later. :meth:`TrainConfig.with_overrides`
takes ``{"train.epochs": 2}`` or ``["train.epochs=2"]`` (the command line's ``--set``): the text
after ``=`` is parsed for the field's type (text that starts with ``[`` or ``"`` must be JSON), an
unknown key is an error that suggests the nearest keys and lists the valid ones. A config file is
UTF-8 JSON, or TOML with the ``.toml`` suffix; an empty file, one that does not parse or (JSON) an
object with a key twice is a ``FormatError`` naming the file and line. An integer field reads a
number written as a float (``1e3``, ``2.0``) exactly from its text, so ``seed = 9007199254740993.0``
is not rounded to a neighbouring float.

This module does not import torch (the ``model`` section imports :mod:`deepfuse.model` only when
a config is built), so reading and printing a config is fast::

    from deepfuse.train_config import load_config
    cfg = load_config("demo_small_fusion", ["train.epochs=2", "optim.lr=1e-4"])
    cfg.train.epochs, cfg.optim.lr          # (2, 0.0001)
    print(cfg)                              # the resolved config as JSON
"""

from __future__ import annotations

import copy
import dataclasses
import decimal
import difflib
import json
import math
import os
import re
import sys
from collections.abc import Iterable, Mapping
from dataclasses import Field, dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar

from ._cli_args import HULL_RESOLUTION_RANGE, HULL_SIDE_RANGE, THREADS_RANGE
from ._validate import short_repr as _short
from .errors import ArgumentError

__all__ = [
    "ConfigError",
    "ConfigNotFoundError",
    "ModelSpec",
    "DataConfig",
    "OptimConfig",
    "LoopConfig",
    "TrainConfig",
    "CONFIG_DIR",
    "list_presets",
    "load_config",
    "apply_overrides",
]

#: Folder of the preset configs shipped with the package.
CONFIG_DIR = Path(__file__).with_name("configs")


class ConfigError(ArgumentError):
    """A training config is invalid; the message names the key (``section.key``) and what was expected.

    ``key`` is that dotted key where the error is about one (None otherwise); for a config read from
    a file the message ends with where the key is set, ``(set at FILE:LINE)``."""

    key: str | None = None


def _config_error(key: str | None, message: str, cls: type[ConfigError] = ConfigError) -> ConfigError:
    exc = cls(message)
    exc.key = key
    return exc


class ConfigNotFoundError(ConfigError, FileNotFoundError):
    """A config file or preset that does not exist (or a folder given as one). A missing file:
    ``deepfuse train`` exits 1 for it, not 2 as for the other ConfigErrors (bad values)
    (:func:`deepfuse.cli.exit_status`)."""


# ------------------------------------------------------------------------------------------------
# Field checks: each field carries one, which validates a value and parses --set text
# ------------------------------------------------------------------------------------------------


class _Number(float):
    """A float read from a config file or ``--set`` text that keeps its literal (``text``), so
    that an integer field reads ``9007199254740993.0`` or ``1e19`` exactly rather than through a
    rounded float. Every check turns it into a plain ``float`` or ``int``: it never leaves this
    module."""

    text: str

    def __new__(cls, text: str) -> _Number:
        obj = super().__new__(cls, text)
        obj.text = text
        return obj

    def __copy__(self) -> _Number:
        return self

    def __deepcopy__(self, memo: Any) -> _Number:
        return self

    def __reduce__(self) -> Any:
        return (_Number, (self.text,))


def _json_or_text(text: str, *, exact: bool = False) -> Any:
    try:
        return json.loads(text, parse_float=_Number) if exact else json.loads(text)
    except (ValueError, RecursionError):  # not JSON (or an integer too long to convert): the text itself
        return text


def _json_text(key: str, text: str) -> Any:
    """``--set`` text that must be JSON (it starts with ``[`` or ``"``), parsed; a
    :class:`ConfigError` naming ``key`` when it is not (an unclosed bracket or quote)."""
    try:
        return json.loads(text, parse_float=_Number)
    except json.JSONDecodeError as exc:
        raise _config_error(key, f"{key}: {_short(text)} is not valid JSON ({exc.msg}, column {exc.colno})") from None
    except (ValueError, RecursionError) as exc:
        raise _config_error(key, f"{key}: {_short(text)} cannot be read ({type(exc).__name__})") from None


class _Spec:
    """How one field is checked (:meth:`check`, returns the normalised value) and parsed from
    the text of ``--set key=text`` (:meth:`parse`)."""

    expected = "a value"

    def __init__(self, *, optional: bool = False) -> None:
        self.optional = optional

    def fail(self, key: str, value: Any, why: str = "", *, expected: str | None = None) -> ConfigError:
        more = " or null" if self.optional else ""
        want = self.expected if expected is None else expected
        return _config_error(key, f"{key}: expected {want}{more}, got {_short(value)}{why}")

    def check(self, key: str, value: Any) -> Any:
        if value is None:
            if self.optional:
                return None
            raise self.fail(key, value)
        value = self.check_value(key, value)
        return float(value) if isinstance(value, _Number) else value

    def check_value(self, key: str, value: Any) -> Any:
        return value

    def parse(self, key: str, text: str) -> Any:
        if self.optional and text.strip().lower() in ("null", "none"):
            return None
        return self.check(key, self.parse_text(key, text.strip()))

    def parse_text(self, key: str, text: str) -> Any:
        return _json_or_text(text, exact=True)


#: Largest magnitude of an integer field without its own maximum (torch takes them as int64).
_INT_LIMIT = 2**63 - 1


class _Int(_Spec):
    """An integer field: ``minimum`` and ``maximum`` bound what the value means (named in every
    message: ``an integer >= 0 and <= 18446744073709551615``); ``limit`` is the most the library
    runs (a value above it failed far from the config, in an overflow, out of memory or in a loop
    of hours), named where a value passes it: ``train.epochs: expected an integer in 1..100000,
    got 1000000 (too large)``, while ``0`` still reads ``expected an integer >= 1, got 0``."""

    def __init__(
        self,
        minimum: int | None = None,
        *,
        maximum: int | None = None,
        limit: int | None = None,
        optional: bool = False,
    ) -> None:
        super().__init__(optional=optional)
        if limit is not None and (maximum is not None or minimum is None):
            raise TypeError("_Int: a limit needs a minimum and no maximum")
        self.minimum, self.maximum = minimum, maximum if limit is None else limit
        self.expected = "an integer" if minimum is None else f"an integer >= {minimum}"
        if maximum is not None:
            self.expected += f"{' and' if minimum is not None else ''} <= {maximum}"
        #: what a value above ``maximum`` is told (the whole range where it is a limit)
        self.too_large = self.expected if limit is None else f"an integer in {minimum}..{limit}"
        self.limited = limit is not None

    def check_value(self, key: str, value: Any) -> Any:
        given = value
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(key, given)
        if isinstance(value, float) and not (math.isfinite(value) and value.is_integer()):
            raise self.fail(key, given)
        if isinstance(value, _Number):  # the literal, exactly (a float rounds past 2**53)
            try:
                exact = decimal.Decimal(value.text)
            except (decimal.InvalidOperation, TypeError, ValueError):
                exact = decimal.Decimal(float(value))
            if exact.adjusted() > 40:
                raise self.fail(key, given, " (too large)", expected=self.too_large if exact > 0 else None)
            if exact != exact.to_integral_value():
                raise self.fail(key, given)
            value = int(exact)
        value = int(value)
        if self.minimum is not None and value < self.minimum:
            raise self.fail(key, given)
        if self.maximum is not None and value > self.maximum:
            raise self.fail(key, given, " (too large)" if self.limited else "", expected=self.too_large)
        if self.maximum is None and abs(value) > _INT_LIMIT:
            raise self.fail(key, given, " (too large: at most 2**63 - 1)")
        return value


class _Float(_Spec):
    """A finite float field: ``minimum`` / ``maximum`` (exclusive with ``above`` / ``below``)
    bound what the value means and are named in every message; ``limit`` (inclusive) is the most
    the library runs, named where a finite value passes it: ``optim.lr: expected a finite number
    > 0 and <= 1e+08, got 1e+300 (too large)`` (see :class:`_Int`)."""

    def __init__(
        self,
        minimum: float | None = None,
        *,
        above: bool = False,
        maximum: float | None = None,
        below: bool = False,
        limit: float | None = None,
        optional: bool = False,
    ) -> None:
        super().__init__(optional=optional)
        if limit is not None and (maximum is not None or minimum is None):
            raise TypeError("_Float: a limit needs a minimum and no maximum")
        self.minimum, self.above, self.maximum, self.below = minimum, above, maximum, below
        parts = ["a finite number"]
        if minimum is not None:
            parts.append(f"{'>' if above else '>='} {minimum:g}")
        if maximum is not None:
            parts.append(f"{'and ' if minimum is not None else ''}{'<' if below else '<='} {maximum:g}")
        self.expected = " ".join(parts)
        #: what a value above ``maximum`` is told (the whole range where it is a limit)
        self.too_large = self.expected if limit is None else f"{self.expected} and <= {limit:g}"
        self.limited = limit is not None
        if limit is not None:
            self.maximum = float(limit)

    def check_value(self, key: str, value: Any) -> Any:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(key, value)
        try:
            number = float(value)
        except OverflowError:  # an integer beyond the float range
            raise self.fail(key, value) from None
        if not math.isfinite(number):
            raise self.fail(key, value)
        value = number
        low, high = self.minimum, self.maximum
        if low is not None and (value <= low if self.above else value < low):
            raise self.fail(key, value)
        if high is not None and (value >= high if self.below else value > high):
            raise self.fail(key, value, " (too large)" if self.limited else "", expected=self.too_large)
        return value


class _Bool(_Spec):
    expected = "true or false"
    words: ClassVar[dict[str, bool]] = {"true": True, "false": False, "yes": True, "no": False, "1": True, "0": False}

    def check_value(self, key: str, value: Any) -> Any:
        if not isinstance(value, bool):
            raise self.fail(key, value)
        return value

    def parse_text(self, key: str, text: str) -> Any:
        return self.words.get(text.lower(), text)


class _Str(_Spec):
    expected = "a string"

    def check_value(self, key: str, value: Any) -> Any:
        if isinstance(value, os.PathLike):
            value = os.fspath(value)
        if not isinstance(value, str) or not value:
            raise self.fail(key, value)
        if "\0" in value:  # names and paths become file names: the OS refuses these
            raise self.fail(key, value, " (a NUL character)")
        try:
            value.encode("utf-8", "surrogateescape")
        except UnicodeEncodeError:
            raise self.fail(key, value, " (a lone surrogate, not text)") from None
        return value

    def parse_text(self, key: str, text: str) -> Any:
        return _json_text(key, text) if text.startswith('"') else text


class _Name(_Str):
    """``name``: a string that, as ``runs/<name>`` (the default run folder), stays inside
    ``runs/`` (``"/"`` made the file system's root the run folder, ``".."`` the working
    folder's parent)."""

    expected = "a run name (a relative path without '..': runs/<name> is the default run folder)"

    def check_value(self, key: str, value: Any) -> Any:
        value = super().check_value(key, value)
        parts = Path(value).parts
        if not parts or Path(value).is_absolute() or ".." in parts:
            raise self.fail(key, value)
        return value


class _Choice(_Spec):
    def __init__(self, *choices: Any, aliases: Mapping[str, str] | None = None, optional: bool = False) -> None:
        super().__init__(optional=optional)
        self.choices, self.aliases = choices, dict(aliases or {})
        self.expected = "one of " + ", ".join(json.dumps(c) for c in choices)

    def check_value(self, key: str, value: Any) -> Any:
        if isinstance(value, str):
            value = self.aliases.get(value.lower(), value.lower())
        if not any(value is c or (type(value) is type(c) and value == c) for c in self.choices):
            raise self.fail(key, value)
        return value


class _Amp(_Spec):
    """``train.amp``: ``"auto"`` or a boolean, the same words in a file as on the command line
    (``true``/``false``, ``yes``/``no``, ``1``/``0``, any case)."""

    expected = '"auto", true or false'

    def check_value(self, key: str, value: Any) -> Any:
        if isinstance(value, bool):
            return value
        if isinstance(value, str):
            word = value.strip().lower()
            if word == "auto":
                return "auto"
            if word in _Bool.words:
                return _Bool.words[word]
        raise self.fail(key, value)

    def parse_text(self, key: str, text: str) -> Any:
        return _json_text(key, text) if text.startswith('"') else text


class _Device(_Spec):
    """``train.device``: what training runs on (CUDA or the CPU; other torch backends are not
    supported by the trainer, so they are refused when the config loads)."""

    expected = '"auto", "cpu", "cuda" or "cuda:N"'
    pattern = re.compile(r"auto|cpu|cuda(:\d+)?")

    def check_value(self, key: str, value: Any) -> Any:
        if not isinstance(value, str) or not self.pattern.fullmatch(value.strip().lower()):
            raise self.fail(key, value)
        return value.strip().lower()

    def parse_text(self, key: str, text: str) -> Any:
        return _json_text(key, text) if text.startswith('"') else text


class _Sequences(_Spec):
    """A split name (a string) or explicit ``[[subject, "sequence"], ...]`` pairs."""

    expected = 'a split name or a list of [subject, "sequence"] pairs'

    def check_value(self, key: str, value: Any) -> Any:
        if isinstance(value, str):
            if not value:
                raise self.fail(key, value)
            return value
        if not isinstance(value, (list, tuple)) or not value:
            raise self.fail(key, value)
        out = []
        for pair in value:
            ok = isinstance(pair, (list, tuple)) and len(pair) == 2
            if not ok or isinstance(pair[0], bool) or not isinstance(pair[0], int) or not isinstance(pair[1], str):
                raise _config_error(
                    key, f"{key}: expected [subject, 'sequence'] pairs (an integer and a string), got {_short(pair)}"
                )
            if pair[0] < 1 or not pair[1].strip():
                raise _config_error(
                    key,
                    f"{key}: expected [subject, 'sequence'] pairs with a subject number >= 1 and a sequence name, "
                    f"got {_short(pair)}",
                )
            out.append((int(pair[0]), str(pair[1])))
        return tuple(out)

    def parse_text(self, key: str, text: str) -> Any:
        return _json_text(key, text) if text[:1] in ("[", '"') else text


#: Length range of a ``data.bone_directions`` vector: each is divided by its length, which
#: (computed as the sum of squares) overflows past about 1e154 and is 0 under about 1e-154.
_BONE_LENGTH = (1e-6, 1e6)


class _BoneTable(_Spec):
    """``"default"`` (skeleton.IMU_BONE_DIRECTION), ``"estimate"`` or a 13x3 table of directions."""

    expected = '"default", "estimate" or a 13x3 table of non-zero direction vectors'

    def check_value(self, key: str, value: Any) -> Any:
        if isinstance(value, str):
            if value not in ("default", "estimate"):
                raise self.fail(key, value)
            return value
        rows = list(value) if isinstance(value, (list, tuple)) else None
        if rows is None or len(rows) != 13:
            raise self.fail(key, value)
        out = []
        for row in rows:
            if not isinstance(row, (list, tuple)) or len(row) != 3:
                raise self.fail(key, value)
            vec = tuple(_Float().check(key, x) for x in row)
            if not any(vec):
                raise self.fail(key, value)
            length = math.fsum(x * x for x in vec)  # what the normalisation divides by, squared
            if not _BONE_LENGTH[0] ** 2 <= length <= _BONE_LENGTH[1] ** 2:  # 0 or inf in float64
                raise self.fail(
                    key, value, f" (a vector of length {math.hypot(*vec):g}: each needs a length in 1e-06..1e+06)"
                )
            out.append(vec)
        return tuple(out)

    def parse_text(self, key: str, text: str) -> Any:
        return _json_text(key, text) if text[:1] in ("[", '"') else text


class _IntTuple(_Spec):
    def __init__(self, minimum: int | None = None, *, optional: bool = False) -> None:
        super().__init__(optional=optional)
        self.minimum = minimum
        self.expected = "a list of integers" if minimum is None else f"a list of integers >= {minimum}"

    def check_value(self, key: str, value: Any) -> Any:
        if not isinstance(value, (list, tuple)):
            raise self.fail(key, value)
        return tuple(_Int(self.minimum).check(key, v) for v in value)

    def parse_text(self, key: str, text: str) -> Any:
        return _json_text(key, text) if text[:1] == "[" else _json_or_text(text, exact=True)


#: The most the library runs, per kind of field (each field's doc names its limit). Past these a
#: value failed far from the config line: an overflow, memory running out, a loop of hours.
#: Epochs (and epoch intervals) of a run: 100000 epochs of even 100 samples are 10^7 steps.
_MAX_EPOCHS = 100_000
#: Samples per step: :data:`deepfuse.onnx_export.MAX_BATCH`, the most an exported network takes.
_MAX_BATCH = 1 << 16
#: Counts of steps or samples (steps between checkpoints or records, samples validated): 10^9.
_MAX_STEPS = 10**9
#: Frames skipped between two used ones: beyond a sequence's length (TotalCapture's and
#: Human3.6M's are under 10^5 frames) a stride keeps only its first frame.
_MAX_STRIDE = 100_000
#: Voxels per side of a grid: :class:`deepfuse.geometry.VoxelGrid` and the Rust kernel's
#: ``MAX_RESOLUTION`` (``deepfuse convert --hull-resolution`` takes 2..1024).
_MAX_GRID = HULL_RESOLUTION_RANGE[1]
#: Lengths in mm (voxel sizes, offsets, radii): the largest capture-area side ``deepfuse convert
#: --hull-side`` takes, 1e6 mm (1 km; a person is under 3e3 mm).
_MAX_MM = HULL_SIDE_RANGE[1]
#: Threads and worker processes: the Rust thread pool's (and :mod:`deepfuse._threads`') 1024.
_MAX_THREADS = THREADS_RANGE[1]
#: Cameras, joints, IMUs of a network (each a channel or a head output).
_MAX_COUNT = 1024
#: Feature channels of a network layer (the paper's widest is 160).
_MAX_WIDTH = 4096

#: The most each numeric :class:`~deepfuse.model.DeepFuseConfig` field takes, the one table of
#: both the config's own check and the training config's ``model.<field>`` ranges: grids of at
#: most 1024 voxels per side (``input_resolution``, ``heatmap_resolution``, ``fc_pool``;
#: ``depth`` <= 9 leaves 2 voxels of a 1024 grid), at most 1024 cameras, joints, IMUs, 4096
#: channels a layer, 256 residual blocks, lengths up to 1e6 mm, and ``theta`` / ``loss_scale``
#: up to 1e6 (both scale float32 tensors; 1e300 made them inf).
MODEL_FIELD_LIMITS: dict[str, int | float] = {
    **dict.fromkeys(("num_cameras", "num_joints", "num_imus"), _MAX_COUNT),
    **dict.fromkeys(("input_resolution", "heatmap_resolution", "fc_pool"), _MAX_GRID),
    **dict.fromkeys(("stem_channels", "channels", "channel_increase"), _MAX_WIDTH),
    "depth": 9,
    "num_blocks": 256,
    **dict.fromkeys(("voxel_size", "heatmap_sigma", "bone_radius", "bone_max_length", "bone_temperature"), _MAX_MM),
    "theta": 1e6,
    "loss_scale": 1e6,
}


def _f(default: Any, spec: _Spec, doc: str) -> Any:
    """A dataclass field (immutable default) with its check and a one-line description."""
    return field(default=default, metadata={"spec": spec, "doc": doc})


# ------------------------------------------------------------------------------------------------
# Sections
# ------------------------------------------------------------------------------------------------


class _Section:
    """Shared behaviour of the flat sections: validation of every field in ``__post_init__``,
    ``from_dict`` with unknown keys as errors, ``to_dict`` as plain JSON values."""

    section: ClassVar[str] = ""
    #: Set on every subclass by ``@dataclass`` (declared here for type checkers: ``fields(self)``).
    __dataclass_fields__: ClassVar[dict[str, Field[Any]]]

    def __post_init__(self) -> None:
        for f in fields(self):
            value = f.metadata["spec"].check(self.key(f.name), getattr(self, f.name))
            object.__setattr__(self, f.name, value)

    @classmethod
    def key(cls, name: str) -> str:
        return f"{cls.section}.{name}" if cls.section else name

    @classmethod
    def keys(cls) -> list[str]:
        """The section's key names, in declaration order."""
        return [f.name for f in fields(cls)]

    @classmethod
    def spec(cls, name: str) -> _Spec:
        """The check (type, range, limit) of key ``name`` of this section."""
        return next(f.metadata["spec"] for f in fields(cls) if f.name == name)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Any:
        """The section from a ``{key: value}`` mapping: missing keys take their defaults, an
        unknown key or a bad value is a :class:`ConfigError` naming it."""
        if not isinstance(d, Mapping):
            raise _config_error(cls.section, f"{cls.section}: expected an object (a table of keys), got {_short(d)}")
        unknown = [k for k in d if k not in cls.keys()]
        if unknown:
            raise _config_error(cls.key(unknown[0]), _unknown_message(cls.key(unknown[0]), cls.section, cls.keys()))
        return cls(**d)

    def to_dict(self) -> dict[str, Any]:
        """``{key: value}`` of plain JSON values (tuples as lists); :meth:`from_dict` reads it back."""
        return {f.name: _plain(getattr(self, f.name)) for f in fields(self)}


def _plain(v: Any) -> Any:
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    return v


def _unknown_message(key: Any, section: str, valid: Iterable[str]) -> str:
    """``unknown key 'train.epoch' (did you mean 'train.epochs'?); the keys of train are: ...``"""
    valid = list(valid)
    where = f"the keys of {section} are" if section else "valid keys are"
    text = str(key)
    guess = _suggest(text, [f"{section}.{v}" if section else v for v in valid])
    hint = f" (did you mean {' or '.join(repr(g) for g in guess)}?)" if guess else ""
    top, dot, name = text.partition(".")
    if not section and dot and top in _SECTIONS and text not in valid:
        hint = f' (a dotted key in a file or dict: write it nested, {{"{top}": {{"{name}": ...}}}})'
    return f"unknown key {_short(key)}{hint}; {where}: {', '.join(valid)}"


def _suggest(key: str, candidates: list[str]) -> list[str]:
    """Up to three keys ``key`` may be a misspelling of: the key in another case, the same name in
    another section (``train.lr`` -> ``optim.lr``, ``epochs`` -> ``train.epochs``), else the
    closest spellings of its name among ``candidates`` (one section's keys), or of the whole key
    among every key."""
    try:
        every = list(dict.fromkeys([*candidates, *TrainConfig.all_keys(), "extends"]))
    except ImportError:  # a hint only: never let it hide the error itself
        every = list(candidates)
    low = key.lower()
    name = low.rsplit(".", 1)[-1]
    out = [k for k in every if k.lower() == low]
    out += [k for k in every if "." in k and k.rsplit(".", 1)[-1].lower() == name]
    section, _, rest = low.rpartition(".")
    if section and candidates and all(c.lower().startswith(section + ".") for c in candidates):
        by_name = {c.rsplit(".", 1)[-1].lower(): c for c in candidates}
        out += [c for n, c in by_name.items() if len(rest) >= 3 and n.startswith(rest)]
        out += [by_name[m] for m in difflib.get_close_matches(rest, list(by_name), n=3, cutoff=0.7)]
    else:
        by_lower = {k.lower(): k for k in every}
        out += [by_lower[m] for m in difflib.get_close_matches(low, list(by_lower), n=3, cutoff=0.8)]
    return [k for k in dict.fromkeys(out) if k != key][:3]


@dataclass(frozen=True)
class DataConfig(_Section):
    """Section ``data``: where the samples come from and how they are augmented."""

    section: ClassVar[str] = "data"
    source: str = _f(
        "shards", _Choice("shards", "totalcapture"), "'shards' (convert output) or 'totalcapture' (voxelise on the fly)"
    )
    train: str | None = _f(None, _Str(optional=True), "shards folder or TotalCapture root of the training data")
    val: str | None = _f(None, _Str(optional=True), "validation data (totalcapture default: data.train)")
    train_sequences: Any = _f("train", _Sequences(optional=True), "split name or [[subject, 'seq'], ...] (null: all)")
    val_sequences: Any = _f(
        "val", _Sequences(optional=True), "validation split ('val': held out of the training sequences) or pairs"
    )
    allow_test_validation: bool = _f(
        False, _Bool(), "allow val_sequences on the test split: monitoring only, no best.safetensors is chosen"
    )
    frame_stride: int = _f(
        1, _Int(1, limit=_MAX_STRIDE), f"totalcapture: use every n-th training frame, 1..{_MAX_STRIDE}"
    )
    val_frame_stride: int = _f(
        1, _Int(1, limit=_MAX_STRIDE), f"totalcapture: use every n-th validation frame, 1..{_MAX_STRIDE}"
    )
    val_max_samples: int | None = _f(
        None,
        _Int(1, limit=_MAX_STEPS, optional=True),
        f"validate on an evenly spaced subset of this size, 1..{_MAX_STEPS}",
    )
    mcv_resolution: int = _f(
        64,
        _Int(1, limit=_MAX_GRID),
        f"voxels per side of the sampling grid (volumes are made on the fly), 1..{_MAX_GRID} (the Rust kernel's most)",
    )
    mcv_voxel_size: float = _f(
        35.0, _Float(0.0, above=True, limit=_MAX_MM), f"voxel size of the sampling grid, mm, (0, {_MAX_MM:g}]"
    )
    threshold: float | None = _f(
        None,
        _Float(0.0, above=True, maximum=1.0, optional=True),
        "matte threshold on [0, 1] (null: the shards' packing threshold; shards refuse any other)",
    )
    pooling: str = _f("mean", _Choice("mean", "max"), "stored MCV -> model input when the model's grid is coarser")
    volume: str = _f(
        "mcv",
        _Choice("mcv", "pvh"),
        "model input: 'mcv' (one channel per camera, the paper) or 'pvh' (one channel, the probabilistic visual "
        "hull of the thresholded mattes over the cameras present; needs model.num_cameras=1)",
    )
    yaw_augmentation: bool = _f(True, _Bool(), "random grid yaw, uniform in [-pi, pi] (exact: the grid rotates)")
    random_shut_p: float | None = _f(
        None, _Float(0.0, maximum=1.0, optional=True), "Random Shut probability (null: the model's)"
    )
    max_shift: int = _f(
        0,
        _Int(0, limit=_MAX_GRID),
        f"shards: random whole-voxel shift of the training grid centre per grid axis, 0..{_MAX_GRID} (a grid's most)",
    )
    center_jitter: float = _f(
        0.0,
        _Float(0.0, limit=_MAX_MM),
        f"shards: random continuous offset of the training grid centre, uniform per axis, +-mm, [0, {_MAX_MM:g}]",
    )
    bone_directions: Any = _f("default", _BoneTable(), "'default', 'estimate' or a 13x3 table")
    center_mode: str = _f(
        "hull",
        _Choice("hull", "gt_hull_error", "gt", "gt_bbox"),
        "training centring: 'hull' (as at test time), 'gt_hull_error' (shards: GT root + a measured hull error), "
        "'gt' / 'gt_bbox' (reproduction only)",
    )
    test_center_mode: str = _f(
        "hull", _Choice("gt", "gt_bbox", "hull"), "grid centring at test time; validation is centred so"
    )
    num_workers: int = _f(0, _Int(0, limit=_MAX_THREADS), f"DataLoader worker processes, 0..{_MAX_THREADS}")

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_held_out(self)
        _check_source_options(self)


def _check_source_options(d: DataConfig) -> None:
    """The shard-only augmentations are refused for ``source='totalcapture'``, which voxelises on
    the fly without them: set, they were ignored without a word."""
    if d.source != "totalcapture":
        return
    for key, value in (("max_shift", d.max_shift), ("center_jitter", d.center_jitter)):
        if value:
            raise _config_error(
                f"data.{key}",
                f"data.{key}: {value!r} applies to data.source='shards' only; data.source='totalcapture' voxelises "
                "on the fly without it (set it to 0, or convert the data to shards)",
            )


def _check_held_out(d: DataConfig) -> None:
    """Validation must be held out of both the test split and the training frames (docs/model.md)."""
    from .data.totalcapture import SPLITS, TEST_SPLITS

    va, tr = d.val_sequences, d.train_sequences
    if va is None:
        return
    if isinstance(va, str):
        from .h36m_protocols import is_test_split

        on_test = va.lower() in TEST_SPLITS or is_test_split(va)
    else:
        subjects, seqs = SPLITS["test"]
        on_test = any(s in subjects and q.lower() in seqs for s, q in va)
    if on_test and not d.allow_test_validation:
        raise _config_error(
            "data.val_sequences",
            f"data.val_sequences: {_plain(va)!r} holds test-split frames, and choosing best.safetensors on them "
            "selects the model on the test set; use 'val' (the held-out end of each training sequence), or set "
            "data.allow_test_validation=true to only monitor on them (then no best.safetensors is written)",
        )
    overlap = (isinstance(va, str) and va.lower() in ("train", "train_all")) or (
        isinstance(tr, str) and tr.lower() == "train_all" and isinstance(va, str) and va.lower() == "val"
    )
    if not isinstance(va, str) and not isinstance(tr, str) and tr is not None:
        overlap = bool({(s, q.lower()) for s, q in va} & {(s, q.lower()) for s, q in tr})
    if overlap:
        raise _config_error(
            "data.val_sequences",
            f"data.val_sequences: {_plain(va)!r} overlaps the training frames of data.train_sequences={_plain(tr)!r}; "
            "use 'val' with train_sequences 'train' (disjoint by construction)",
        )


@dataclass(frozen=True)
class OptimConfig(_Section):
    """Section ``optim``: the optimiser and its step-decay schedule (lr x ``lr_decay`` every
    ``lr_step_epochs`` epochs)."""

    section: ClassVar[str] = "optim"
    name: str = _f("rmsprop", _Choice("rmsprop", "adam", "adamw"), "optimiser")
    lr: float = _f(
        5e-5,
        _Float(0.0, above=True, limit=1e8),
        "learning rate, (0, 1e+08] (1e8 still runs: a divergence on purpose; the presets use 1e-5..1e-3)",
    )
    alpha: float = _f(
        0.99, _Float(0.0, maximum=1.0, below=True), "RMSProp smoothing constant, [0, 1) (1 would never update)"
    )
    eps: float = _f(1e-8, _Float(0.0, above=True, limit=1.0), "denominator epsilon, (0, 1]")
    momentum: float = _f(0.0, _Float(0.0, maximum=1.0, below=True), "RMSProp momentum, [0, 1)")
    weight_decay: float = _f(
        0.0, _Float(0.0, limit=10.0), "L2 weight decay, [0, 10] (adamw: above 1 / lr it flips the weights' sign)"
    )
    lr_decay: float = _f(
        0.2, _Float(0.0, above=True, maximum=1.0), "learning-rate factor at each step of the schedule, (0, 1]"
    )
    lr_step_epochs: int = _f(5, _Int(1, limit=_MAX_EPOCHS), f"epochs between learning-rate steps, 1..{_MAX_EPOCHS}")
    grad_clip: float | None = _f(
        None, _Float(0.0, above=True, limit=1e6, optional=True), "gradient-norm clipping, (0, 1e+06] (null: off)"
    )


@dataclass(frozen=True)
class LoopConfig(_Section):
    """Section ``train``: length of the run, device and precision, checkpoints and logging."""

    section: ClassVar[str] = "train"
    epochs: int = _f(10, _Int(1, limit=_MAX_EPOCHS), f"passes over the training set, 1..{_MAX_EPOCHS}")
    batch_size: int = _f(
        8,
        _Int(1, limit=_MAX_BATCH),
        f"samples per step and replica, 1..{_MAX_BATCH} (the most an exported network takes)",
    )
    max_steps: int | None = _f(
        None,
        _Int(1, limit=_MAX_STEPS, optional=True),
        f"stop after this many steps, 1..{_MAX_STEPS} (null: no limit)",
    )
    init_weights: str | None = _f(
        None,
        _Str(optional=True),
        "fine-tuning: weights file (.safetensors) or checkpoint (.pt) the model starts from, with a fresh "
        "optimiser and schedule (null: random initialisation); its model architecture must be this config's",
    )
    device: str = _f("auto", _Device(), "'auto', 'cpu', 'cuda', 'cuda:N'")
    amp: Any = _f("auto", _Amp(), "mixed precision: 'auto' (on for CUDA), true, false")
    amp_dtype: str = _f(
        "bfloat16",
        _Choice("bfloat16", "float16", aliases={"bf16": "bfloat16", "fp16": "float16", "half": "float16"}),
        "autocast dtype (float16 uses a GradScaler)",
    )
    checkpoint_every: int = _f(
        500, _Int(0, limit=_MAX_STEPS), f"steps between checkpoints, 0..{_MAX_STEPS} (0: epoch ends only)"
    )
    keep_checkpoints: int = _f(
        2, _Int(1, limit=_MAX_EPOCHS), f"checkpoints kept in out_dir/checkpoints, 1..{_MAX_EPOCHS}"
    )
    log_every: int = _f(10, _Int(1, limit=_MAX_STEPS), f"steps between metrics records, 1..{_MAX_STEPS}")
    val_every: int = _f(1, _Int(1, limit=_MAX_EPOCHS), f"epochs between validations, 1..{_MAX_EPOCHS}")
    validate_at_start: bool = _f(True, _Bool(), "validate the untrained model first")
    calibrate_confidence: bool = _f(
        True, _Bool(), "fit the per-joint confidence calibration on the validation split and store it with the weights"
    )
    threads: int | None = _f(
        None,
        _Int(1, limit=_MAX_THREADS, optional=True),
        f"torch CPU threads, 1..{_MAX_THREADS} (null: torch's default)",
    )
    progress: bool = _f(True, _Bool(), "progress bar on stderr")
    sync_bn: bool = _f(False, _Bool(), "SyncBatchNorm under DDP")
    channels_last: bool = _f(False, _Bool(), "channels-last 3D memory format")


#: DeepFuseConfig field annotation -> check of a ``model.<field>`` override.
_MODEL_SPECS: dict[str, _Spec] = {
    "int": _Int(),
    "float": _Float(),
    "bool": _Bool(),
    "str": _Str(),
    "float | None": _Float(optional=True),
    "tuple[int, ...]": _IntTuple(),
    "tuple[int, ...] | None": _IntTuple(optional=True),
}

#: The range of each numeric ``model.<field>`` (checked when the config loads, naming the key;
#: :class:`~deepfuse.model.DeepFuseConfig` checks the same limits, :data:`MODEL_FIELD_LIMITS`,
#: and the relations between fields).
_L = MODEL_FIELD_LIMITS
_MODEL_RANGES: dict[str, _Spec] = {
    **{
        k: _Int(1, limit=int(_L[k]))
        for k in (
            "num_cameras",
            "num_joints",
            "input_resolution",
            "heatmap_resolution",
            "fc_pool",
            "stem_channels",
            "channels",
        )
    },
    **{k: _Int(0, limit=int(_L[k])) for k in ("channel_increase", "depth", "num_blocks", "num_imus")},
    "stem_stride": _Int(1, maximum=2),  # 1 or 2, read like every integer field (2.0 is 2)
    "voxel_size": _Float(0.0, above=True, limit=_L["voxel_size"]),
    "theta": _Float(0.0, above=True, limit=_L["theta"]),
    "heatmap_sigma": _Float(0.0, above=True, limit=_L["heatmap_sigma"], optional=True),
    "bone_radius": _Float(0.0, limit=_L["bone_radius"], optional=True),
    "bone_max_length": _Float(0.0, above=True, limit=_L["bone_max_length"], optional=True),
    "bone_temperature": _Float(0.0, above=True, limit=_L["bone_temperature"], optional=True),
    "random_shut_p": _Float(0.0, maximum=1.0),
    "loss_scale": _Float(0.0, above=True, limit=_L["loss_scale"]),
    "imu_bone_start": _IntTuple(0, optional=True),
}


@dataclass(frozen=True)
class ModelSpec:
    """Section ``model``: ``preset`` (``"small"``, ``"paper"`` or None for the
    :class:`~deepfuse.model.DeepFuseConfig` defaults) and ``overrides`` of any DeepFuseConfig
    field, as ``(name, value)`` pairs. :meth:`network` builds (and so validates) the network config."""

    preset: str | None = "small"
    overrides: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        preset = _Choice("small", "paper", optional=True).check("model.preset", self.preset)
        object.__setattr__(self, "preset", preset)
        specs = self.field_specs()
        checked = []
        for name, value in dict(self.overrides).items():
            if name not in specs:
                raise _config_error(f"model.{name}", _unknown_message(f"model.{name}", "model", ["preset", *specs]))
            checked.append((name, specs[name].check(f"model.{name}", value)))
        object.__setattr__(self, "overrides", tuple(checked))
        self.network()

    @staticmethod
    def field_specs() -> dict[str, _Spec]:
        """DeepFuseConfig field name -> its check (from the field's annotation)."""
        from .model import HEADS, DeepFuseConfig

        specs = {f.name: _MODEL_RANGES.get(f.name) or _MODEL_SPECS.get(str(f.type), _Spec())
                 for f in fields(DeepFuseConfig)}  # fmt: skip
        if "head" in specs:
            specs["head"] = _Choice(*HEADS)
        return specs

    def network(self) -> Any:
        """The :class:`~deepfuse.model.DeepFuseConfig` this section describes."""
        from .model import DeepFuseConfig

        kw = dict(self.overrides)
        try:
            return DeepFuseConfig(**kw) if self.preset is None else getattr(DeepFuseConfig, self.preset)(**kw)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"model: {exc}") from exc

    @classmethod
    def keys(cls) -> list[str]:
        """``"preset"`` and every :class:`~deepfuse.model.DeepFuseConfig` field name."""
        return ["preset", *cls.field_specs()]

    @classmethod
    def spec(cls, name: str) -> _Spec:
        """The check of key ``name`` (``"preset"`` or a DeepFuseConfig field) of section ``model``."""
        if name == "preset":
            return _Choice("small", "paper", optional=True)
        return cls.field_specs()[name]

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ModelSpec:
        """Section ``model`` from ``{"preset": ..., field: value, ...}`` (``preset`` defaults to
        ``"small"``); every other key is an override, checked as :class:`ModelSpec` does."""
        if not isinstance(d, Mapping):
            raise _config_error("model", f"model: expected an object (a table of keys), got {_short(d)}")
        d = dict(d)
        return cls(preset=d.pop("preset", "small"), overrides=tuple(d.items()))

    def to_dict(self) -> dict[str, Any]:
        """``{"preset": ..., override: value, ...}`` of plain JSON values; :meth:`from_dict` reads it back."""
        return {"preset": self.preset, **{k: _plain(v) for k, v in self.overrides}}


_SECTIONS: dict[str, Any] = {"model": ModelSpec, "data": DataConfig, "optim": OptimConfig, "train": LoopConfig}


@dataclass(frozen=True)
class TrainConfig(_Section):
    """A whole training run: ``name``, ``out_dir`` (None: ``runs/<name>``, resolved by
    :func:`load_config`), ``seed`` and the sections ``model``, ``data``, ``optim``, ``train``.

    ``str(cfg)`` is the config as JSON (what ``deepfuse train --print-config`` prints and what a
    run saves as ``config.json``); ``TrainConfig.from_dict(cfg.to_dict()) == cfg``.
    """

    name: str = _f("run", _Name(), "run name")
    out_dir: str | None = _f(None, _Str(optional=True), "run folder (null: runs/<name>)")
    seed: int = _f(0, _Int(0, maximum=2**64 - 1), "seed of every random choice of the run")
    model: ModelSpec = field(default_factory=ModelSpec)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: LoopConfig = field(default_factory=LoopConfig)

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name in _SECTIONS:
                if not isinstance(getattr(self, f.name), _SECTIONS[f.name]):
                    raise _config_error(f.name, f"{f.name}: expected a {_SECTIONS[f.name].__name__}")
            else:
                object.__setattr__(self, f.name, f.metadata["spec"].check(f.name, getattr(self, f.name)))

    @classmethod
    def top_keys(cls) -> list[str]:
        """The top-level keys that are not sections (``name``, ``out_dir``, ``seed``)."""
        return [f.name for f in fields(cls) if f.name not in _SECTIONS]

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrainConfig:
        """Build from a nested dict; missing keys take their defaults, unknown keys are errors."""
        if not isinstance(d, Mapping):
            raise ConfigError(f"config: expected an object at the top level, got {type(d).__name__}")
        unknown = [k for k in d if k not in cls.keys()]
        if unknown:
            raise _config_error(str(unknown[0]), _unknown_message(unknown[0], "", cls.keys()))
        kw = {k: (_SECTIONS[k].from_dict(v) if k in _SECTIONS else v) for k, v in d.items()}
        return cls(**kw)

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict of JSON values (tuples as lists)."""
        return {f.name: (getattr(self, f.name).to_dict() if f.name in _SECTIONS else getattr(self, f.name))
                for f in fields(self)}  # fmt: skip

    def __str__(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    def network(self) -> Any:
        """The :class:`~deepfuse.model.DeepFuseConfig` of the ``model`` section."""
        return self.model.network()

    def describe(self) -> str:
        """One line per key, ``key = value  # what it is`` (values as JSON), for people to read."""
        rows = [(f.name, getattr(self, f.name), f.metadata["doc"]) for f in fields(self) if f.name not in _SECTIONS]
        rows.append(
            ("model.preset", self.model.preset, "network preset: 'small', 'paper' or null (DeepFuseConfig defaults)")
        )
        rows += [(f"model.{k}", v, "DeepFuseConfig field") for k, v in self.model.overrides]
        for name in ("data", "optim", "train"):
            sec = getattr(self, name)
            rows += [(f"{name}.{f.name}", getattr(sec, f.name), f.metadata["doc"]) for f in fields(sec)]
        return "\n".join(f"{k} = {json.dumps(_plain(v))}  # {doc}" for k, v, doc in rows)

    @classmethod
    def all_keys(cls) -> list[str]:
        """Every settable dotted key (``seed``, ``train.epochs``, ``model.vision_only``, ...)."""
        return cls.top_keys() + [f"{s}.{k}" for s, sec in _SECTIONS.items() for k in sec.keys()]

    def with_overrides(self, overrides: Mapping[str, Any] | Iterable[str] | None) -> TrainConfig:
        """A copy with dotted keys set: ``{"train.epochs": 2}`` (values as they are) or
        ``["train.epochs=2", "optim.lr=1e-4"]`` (each text parsed for its field's type: numbers,
        ``true``/``false``, ``null``, JSON lists, plain strings)."""
        if not overrides:
            return self
        d = self.to_dict()
        for key, value in _override_items(overrides):
            section, name = _split_key(key)
            if isinstance(value, _Text):
                value = (_SECTIONS[section] if section else TrainConfig).spec(name).parse(key, value.text)
            if section:
                d[section][name] = value
            else:
                d[name] = value
        return TrainConfig.from_dict(d)


@dataclass(frozen=True)
class _Text:
    """The unparsed text of a ``KEY=TEXT`` override."""

    text: str


def _override_items(overrides: Mapping[str, Any] | Iterable[str]) -> list[tuple[str, Any]]:
    if isinstance(overrides, Mapping):
        return [(str(k), v) for k, v in overrides.items()]
    if isinstance(overrides, str):
        overrides = [overrides]
    items = []
    for s in overrides:
        key, sep, text = str(s).partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"override {_short(s)}: expected KEY=VALUE (e.g. train.epochs=2)")
        items.append((key.strip(), _Text(text)))
    return items


def _split_key(key: str) -> tuple[str, str]:
    section, dot, name = key.partition(".")
    if not dot:
        if key not in TrainConfig.top_keys():
            raise _config_error(key, _unknown_message(key, "", TrainConfig.all_keys()))
        return "", key
    if section not in _SECTIONS:
        raise _config_error(key, _unknown_message(key, "", TrainConfig.all_keys()))
    if name not in _SECTIONS[section].keys():
        raise _config_error(key, _unknown_message(key, section, _SECTIONS[section].keys()))
    return section, name


# ------------------------------------------------------------------------------------------------
# Files, presets, extends
# ------------------------------------------------------------------------------------------------


def list_presets() -> list[str]:
    """Names of the preset configs in :data:`CONFIG_DIR`."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.json")) + sorted(p.stem for p in CONFIG_DIR.glob("*.toml"))


def _deep_merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(dict(base))
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _find_config_file(spec: str | os.PathLike) -> Path:
    p = Path(spec)
    if p.is_file():
        return p
    for cand in (CONFIG_DIR / f"{spec}.json", CONFIG_DIR / f"{spec}.toml", CONFIG_DIR / str(spec)):
        if cand.is_file():
            return cand
    if p.is_dir():
        raise ConfigNotFoundError(f"config {os.fspath(spec)!r}: a folder, not a config file")
    raise ConfigNotFoundError(
        f"config {os.fspath(spec)!r}: no such file and no preset of that name (presets: {', '.join(list_presets())})"
    )


class _DuplicateKey(Exception):
    """A JSON object with a key twice (raised by :func:`_no_duplicates` while parsing)."""


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out = dict(pairs)
    if len(out) != len(pairs):
        raise _DuplicateKey(next(k for i, (k, _) in enumerate(pairs) if any(k == q for q, _ in pairs[:i])))
    return out


def _json_key_lines(text: str) -> tuple[dict[tuple[str, ...], int], list[tuple[tuple[str, ...], int, int]]]:
    """``(lines, duplicates)`` of a JSON text: the line of each object key by its path from the
    top (the last occurrence: the one ``json`` keeps) and each ``(path, first line, line)`` of a
    key repeated in its object, in document order. A plain scan (arrays add nothing to a path),
    for messages only: it assumes the text parses."""
    lines: dict[tuple[str, ...], int] = {}
    dups: list[tuple[tuple[str, ...], int, int]] = []
    stack: list[list[Any]] = []  # [bracket, current key, {key: first line}]
    i, n, line = 0, len(text), 1
    while i < n:
        c = text[i]
        if c == "\n":
            line += 1
        elif c == '"':
            j = i + 1
            while j < n and text[j] != '"':
                j += 2 if text[j] == "\\" else 1
            k = j + 1
            while k < n and text[k] in " \t\r\n":
                k += 1
            if stack and stack[-1][0] == "{" and k < n and text[k] == ":":
                try:
                    key = json.loads(text[i : j + 1])
                except ValueError:
                    key = text[i + 1 : j]
                top = stack[-1]
                top[1] = key
                path = tuple(e[1] for e in stack if e[0] == "{")
                if key in top[2]:
                    dups.append((path, top[2][key], line))
                else:
                    top[2][key] = line
                lines[path] = line
            i = j
        elif c in "{[":
            stack.append([c, None, {}])
        elif c in "}]" and stack:
            stack.pop()
        i += 1
    return lines, dups


_TOML_KEY = r"""(?:[A-Za-z0-9_-]+|"(?:[^"\\]|\\.)*"|'[^']*')"""
_TOML_DOTTED = rf"{_TOML_KEY}(?:\s*\.\s*{_TOML_KEY})*"
_TOML_TABLE = re.compile(rf"\[\[?\s*({_TOML_DOTTED})\s*\]\]?\s*(?:#.*)?")
_TOML_ASSIGN = re.compile(rf"({_TOML_DOTTED})\s*=")


def _toml_key_parts(dotted: str) -> tuple[str, ...]:
    parts = re.findall(_TOML_KEY, dotted)
    return tuple(json.loads(q) if q.startswith('"') else q.strip("'") for q in parts)


def _toml_key_lines(text: str) -> dict[tuple[str, ...], int]:
    """The line of each ``[table]`` header and ``key = value`` of a TOML text by its key path
    (keys inside inline tables and multi-line values are not seen), for messages only."""
    lines: dict[tuple[str, ...], int] = {}
    table: tuple[str, ...] = ()
    for number, raw in enumerate(text.splitlines(), 1):
        s = raw.strip()
        try:
            m = _TOML_TABLE.fullmatch(s)
            if m:
                table = _toml_key_parts(m.group(1))
                lines.setdefault(table, number)
            elif m := _TOML_ASSIGN.match(s):
                lines[table + _toml_key_parts(m.group(1))] = number
        except ValueError:  # a quoted key json cannot read: no line for it
            continue
    return lines


def _key_line(path: Path, text: str, key: tuple[str, ...]) -> int | None:
    """Line of ``key`` in the config text of ``path``, else of the nearest table holding it (a
    TOML inline table), None where it cannot be told."""
    lines = _toml_key_lines(text) if path.suffix.lower() == ".toml" else _json_key_lines(text)[0]
    for n in range(len(key), 0, -1):
        if key[:n] in lines:
            return lines[key[:n]]
    return None


def _read_config_file(spec: str | os.PathLike) -> tuple[dict[str, Any], Path, str]:
    """``(data, path, text)`` of a config file or preset: UTF-8 (a byte-order mark is allowed),
    JSON or, with the ``.toml`` suffix, TOML; a ``FormatError`` naming the file and line for
    text that is not UTF-8, empty, not valid JSON/TOML, or (JSON) has a key twice in one object."""
    from .errors import FormatError

    p = _find_config_file(spec)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise FormatError(f"cannot read the config ({exc.strerror or exc})", p) from exc
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        col = exc.start - (raw.rfind(b"\n", 0, exc.start) + 1) + 1
        byte = raw[exc.start : exc.start + 1].hex()
        raise FormatError(
            f"config is not UTF-8 text (byte 0x{byte} at column {col}); save it as UTF-8", p, line
        ) from None
    text = text.replace("\r\n", "\n").replace("\r", "\n")  # universal newlines, as read_text() reads
    if not text.strip():
        raise FormatError("the config file is empty (a config is a JSON object or a TOML table of keys)", p)
    toml = p.suffix.lower() == ".toml"
    try:
        if toml:
            import tomllib

            data = tomllib.loads(text, parse_float=_Number)
        else:
            data = json.loads(text, parse_float=_Number, object_pairs_hook=_no_duplicates)
    except json.JSONDecodeError as exc:
        hint = "" if p.suffix.lower() == ".json" else "; a config is JSON, or TOML with the .toml suffix"
        raise FormatError(f"config is not valid JSON ({exc.msg}, column {exc.colno}){hint}", p, exc.lineno) from None
    except _DuplicateKey as exc:
        _, dups = _json_key_lines(text)
        if not dups:
            raise FormatError(f"the key {_short(exc.args[0])} is given twice in one object", p) from None
        key, first, line = dups[0]
        raise FormatError(
            f"the key {'.'.join(key)!r} is given twice (also at line {first}); keep one", p, line
        ) from None
    except RecursionError:
        raise FormatError("config is nested too deeply to read", p) from None
    except ValueError as exc:  # a TOMLDecodeError, or an integer too long to convert
        msg = " ".join(str(exc).split())
        m = re.search(r"\(at line (\d+), column (\d+)\)", msg)
        if toml and m:
            msg = f"{msg[: m.start()].rstrip()}, column {m.group(2)}{msg[m.end() :]}"
        if "integer string conversion" in msg:
            msg = f"a number of more than {sys.get_int_max_str_digits()} digits"
        what = "TOML" if toml else "JSON"
        raise FormatError(f"config is not valid {what} ({msg})", p, int(m.group(1)) if m else None) from None
    if not isinstance(data, dict):
        raise FormatError("expected a JSON/TOML object at the top level", p)
    return data, p, text


#: One level of an ``extends`` chain: (file or None for a dict, its text or None, its raw data).
_Source = tuple[Path | None, str | None, dict[str, Any]]


def _resolve_chain(spec: str | os.PathLike | Mapping[str, Any]) -> tuple[dict[str, Any], list[_Source]]:
    """The raw config dict of ``spec`` with its ``extends`` chain merged (parents first), and
    the chain itself (``spec`` first) for :func:`_where`."""
    chain: list[_Source] = []
    seen: set[str] = set()
    cur: Any = spec
    while cur is not None:
        here: Path | None = None
        text: str | None = None
        if isinstance(cur, Mapping):
            data = dict(cur)
        else:
            try:
                data, here, text = _read_config_file(cur)
            except ConfigNotFoundError as exc:
                if not chain:
                    raise
                child = chain[-1][0]
                where = f"{child}: " if child is not None else ""
                raise _config_error("extends", f"{where}extends: {exc}", ConfigNotFoundError) from None
            if str(here.resolve()) in seen:
                raise ConfigError(f"config {here}: 'extends' forms a cycle")
            seen.add(str(here.resolve()))
        chain.append((here, text, data))
        parent = data.get("extends")
        if parent is not None and (not isinstance(parent, (str, os.PathLike)) or not os.fspath(parent).strip()):
            set_at = _where(chain[-1:], "extends")
            raise _config_error(
                "extends",
                f"extends: expected a file or preset name, got {_short(parent)}"
                + (f" (set at {set_at})" if set_at else ""),
            )
        if parent is not None and here is not None and not Path(parent).is_absolute():
            rel = here.parent / str(parent)
            cur = rel if rel.exists() else parent
        else:
            cur = parent
    merged: dict[str, Any] = {}
    for _, _, data in reversed(chain):
        merged = _deep_merge(merged, {k: v for k, v in data.items() if k != "extends"})
    return merged, chain


def _where(chain: list[_Source], key: str) -> str | None:
    """``FILE:LINE`` (or ``FILE``) of the level of ``chain`` that sets the dotted ``key`` last,
    None where it is not set in a file (a dict, a default)."""
    path = tuple(key.split("."))
    for file, text, data in chain:
        node: Any = data
        for part in path:
            if not isinstance(node, Mapping) or part not in node:
                break
            node = node[part]
        else:
            if file is None or text is None:
                return None
            line = _key_line(file, text, path)
            return f"{file}:{line}" if line is not None else str(file)
    return None


def load_config(
    spec: str | os.PathLike | Mapping[str, Any] | TrainConfig,
    overrides: Mapping[str, Any] | Iterable[str] | None = None,
) -> TrainConfig:
    """Resolve a config: a :class:`TrainConfig`, a dict, a file path or a preset name.

    ``extends`` chains are followed (each level deep-merged over its parent), missing keys take
    the dataclass defaults, then ``overrides`` are applied (:meth:`TrainConfig.with_overrides`)
    and a missing ``out_dir`` becomes ``runs/<name>``. Raises :class:`ConfigError` (a
    ``ValueError``) naming the key for any unknown key or bad value (for a key set in a file,
    ending with ``(set at FILE:LINE)``), :class:`ConfigNotFoundError` (a ``FileNotFoundError``)
    for a missing file, ``FormatError`` for an unreadable one (not UTF-8, empty, not valid
    JSON/TOML, a JSON key given twice in one object), naming the file and line.
    """
    if isinstance(spec, TrainConfig):
        cfg = spec
    else:
        merged, chain = _resolve_chain(spec)
        try:
            cfg = TrainConfig.from_dict(merged)
        except ConfigError as exc:
            where = _where(chain, exc.key) if exc.key else None
            if where is None:
                raise
            raise _config_error(exc.key, f"{exc} (set at {where})", type(exc)) from None
    cfg = cfg.with_overrides(overrides)
    if cfg.out_dir is None:
        cfg = dataclasses.replace(cfg, out_dir=str(Path("runs") / cfg.name))
    return cfg


def apply_overrides(
    cfg: TrainConfig | Mapping[str, Any], overrides: Mapping[str, Any] | Iterable[str] | None
) -> TrainConfig | dict[str, Any]:
    """Set dotted keys (``{"train.epochs": 2}`` or ``["train.epochs=2"]``).

    On a :class:`TrainConfig`: :meth:`TrainConfig.with_overrides` (parsed, checked, a new
    TrainConfig). On a plain (possibly partial) dict: a copy with the keys set, the text of the
    ``KEY=TEXT`` form parsed as JSON where it can be; the dict is checked when it is loaded.
    """
    if isinstance(cfg, TrainConfig):
        return cfg.with_overrides(overrides)
    out = copy.deepcopy(dict(cfg))
    for key, value in _override_items(overrides or {}):
        if isinstance(value, _Text):
            value = _json_or_text(value.text.strip())
        parts = key.split(".")
        d = out
        for p in parts[:-1]:
            if not isinstance(d.get(p), dict):
                d[p] = {}
            d = d[p]
        d[parts[-1]] = value
    return out
