"""Released weights: the ``.safetensors`` file training writes and inference reads.

A weights file holds the model's tensors and, in its metadata (all JSON strings):

``format``
    ``"deepfuse-weights-1"``.
``deepfuse_config``
    the :class:`~deepfuse.model.DeepFuseConfig` (:meth:`~deepfuse.model.DeepFuseConfig.to_dict`).
``deepfuse_input_spec``
    the :class:`~deepfuse.sample.InputSpec`: how samples were turned into model input
    (voxelisation grid, cameras, joints, matte threshold, centring, pooling, bone directions).
``deepfuse_extra``
    free-form run information (run name, step, validation MPJPE).
``deepfuse_confidence_calibration`` (optional)
    the :class:`~deepfuse.confidence.ConfidenceCalibration` fitted on the run's validation split:
    per joint, the expected error (mm) for a raw heatmap confidence.

:func:`load_weights` also reads a training checkpoint (``.pt``, with ``torch.load(weights_only=True)``)
and files written before the :class:`~deepfuse.sample.InputSpec` existed (their ``deepfuse_input``
dict is converted). Every failure names the file: a missing file raises
:class:`~deepfuse.errors.MissingInputError` (a ``FileNotFoundError``), an empty, truncated or
foreign one :class:`~deepfuse.errors.FormatError`, and so does a file
whose metadata (or checkpoint entries) lack an entry or hold one of the wrong type (a model
config that is no JSON object, ...): the message names the file and the entry.
"""

from __future__ import annotations

import contextlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, overload

import numpy as np

from ._argnames import argument_name
from ._validate import as_path
from .errors import ArgumentError, DTypeError, FormatError, GridError, MissingInputError
from .sample import CENTER_MODES, InputSpec, joint_set_for

__all__ = ["WEIGHTS_FORMAT", "CHECKPOINT_FORMAT", "CALIBRATION_KEY", "WeightsInfo", "save_weights", "load_weights",
           "read_weights_info", "add_calibration", "existing_weights_file"]  # fmt: skip

#: The ``format`` metadata entry of a released weights file.
WEIGHTS_FORMAT = "deepfuse-weights-1"
#: The metadata entry holding the confidence calibration (optional).
CALIBRATION_KEY = "deepfuse_confidence_calibration"
#: The ``format`` entry of a training checkpoint (written by :mod:`deepfuse.train`).
CHECKPOINT_FORMAT = "deepfuse-checkpoint-1"


@dataclass(frozen=True)
class WeightsInfo:
    """What a weights file says about its model.

    spec : the :class:`~deepfuse.sample.InputSpec` the model was trained with.
    config : the model config as a dict (``DeepFuseConfig.from_dict`` rebuilds it).
    extra : run information (may be empty). path : the file it was read from.
    confidence_calibration : the :class:`~deepfuse.confidence.ConfidenceCalibration` stored with the
    weights, or None.
    """

    spec: InputSpec
    config: dict
    extra: dict = field(default_factory=dict)
    path: str = ""
    confidence_calibration: Any = None


def save_weights(model: Any, path: str | os.PathLike, spec: InputSpec, extra: Any = None,
                 calibration: Any = None) -> Path:  # fmt: skip
    """Write ``model``'s tensors and ``spec`` to a ``.safetensors`` file, atomically.

    model : a :class:`~deepfuse.model.DeepFuse` (or a DDP wrapper of one). spec : its
    :class:`~deepfuse.sample.InputSpec`. extra : a JSON-able dict of run information.
    calibration : a :class:`~deepfuse.confidence.ConfidenceCalibration` for the model's joints,
    or None. Returns the path.
    """
    if not isinstance(spec, InputSpec):
        raise DTypeError(f"save_weights: spec must be an InputSpec, got {type(spec).__name__}")
    _check_calibration_type(calibration, "save_weights", optional=True)
    from .model import unwrap

    core = unwrap(model)
    _check_spec(spec, core.config)  # what load_weights checks, so no file is written that it refuses
    tensors = {k: v.detach().cpu().contiguous().clone() for k, v in core.state_dict().items()}
    meta = {
        "format": WEIGHTS_FORMAT,
        "deepfuse_config": json.dumps(core.config.to_dict()),
        "deepfuse_input_spec": spec.to_json(),
        "deepfuse_extra": json.dumps(dict(extra or {}), default=str),
    }
    if calibration is not None:
        if calibration.num_joints != core.config.num_joints:
            raise ArgumentError(f"save_weights: the calibration has {calibration.num_joints} joints, "
                                f"the model {core.config.num_joints}")  # fmt: skip
        meta[CALIBRATION_KEY] = json.dumps(calibration.to_dict())
    return _write_safetensors(tensors, Path(path), meta)


def _check_calibration_type(calibration: Any, where: str, *, optional: bool = False) -> None:
    """Raises :class:`~deepfuse.errors.DTypeError` unless ``calibration`` is a
    :class:`~deepfuse.confidence.ConfidenceCalibration` (or None, where ``optional``)."""
    if calibration is None and optional:
        return
    from .confidence import ConfidenceCalibration

    if not isinstance(calibration, ConfidenceCalibration):
        want = "a ConfidenceCalibration" + (" or None" if optional else "")
        raise DTypeError(f"{where}: calibration must be {want}, got {type(calibration).__name__}")


def _umask() -> int:
    """The process's umask, read without changing it where Linux tells it (``os.umask`` can only
    be read by setting it, which is not thread-safe)."""
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _write_safetensors(tensors: dict, dest: Path, metadata: dict[str, str]) -> Path:
    """``tensors`` + ``metadata`` to ``dest`` atomically, with the permissions of any other new
    file (0666 less the umask; safetensors itself creates its files 0600)."""
    from safetensors.torch import save_file

    from ._atomic import atomic_path

    with atomic_path(dest) as tmp:
        save_file(tensors, str(tmp), metadata=metadata)
        os.chmod(tmp, 0o666 & ~_umask())
    return dest


def _check_spec(spec: InputSpec, config: Any) -> None:
    """Raises :class:`~deepfuse.errors.ArgumentError` when ``spec`` does not describe the input
    of a model of ``config`` (channels, joints, a grid that pools to the model's input)."""
    if spec.input_channels != config.num_cameras:
        raise ArgumentError(f"spec: {spec.input_channels} input channels, the model takes {config.num_cameras} cameras")
    if spec.num_joints != config.num_joints:
        raise ArgumentError(f"spec: {spec.num_joints} joints, the model has {config.num_joints}")
    try:
        spec.pool_factor(config)
    except GridError as exc:
        raise ArgumentError(f"spec: {exc}") from exc


def spec_from_legacy(info: dict, config: dict) -> InputSpec:
    """The :class:`InputSpec` of a file written before it existed (``deepfuse_input`` dict:
    ``mcv_resolution``, ``mcv_voxel_size``, ``pooling``, ``bone_directions``, ``threshold``,
    ``train_center_mode``), completed from the model ``config`` dict."""
    r = int(info.get("mcv_resolution", config["input_resolution"]))
    vs = float(info.get("mcv_voxel_size", float(config["voxel_size"]) * int(config["input_resolution"]) / r))
    nj = int(config["num_joints"])
    centre = info.get("train_center_mode")
    table = info.get("bone_directions")
    if table is None and not config.get("vision_only", False):
        from .skeleton import IMU_BONE_DIRECTION

        table = IMU_BONE_DIRECTION.tolist()
    return InputSpec(
        resolution=r, voxel_size=vs, num_cameras=int(config["num_cameras"]), num_joints=nj,
        joint_set=joint_set_for(nj), threshold=float(info.get("threshold", 0.5)),
        center=centre if centre in CENTER_MODES else "hull",
        pooling=str(info.get("pooling", "mean")), bone_directions=None if table is None else tuple(map(tuple, table)),
    )  # fmt: skip


def _json_entry(md: dict, key: str, path: Path, default: str | None = None) -> Any:
    text = md.get(key, default)
    if text is None:
        raise FormatError(f"not a deepfuse weights file (no {key!r} in the safetensors metadata)", path)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise FormatError(f"metadata {key!r} is not valid JSON ({exc})", path) from exc


def _json_object(md: dict, key: str, path: Path, default: str | None = None) -> dict:
    """The metadata entry ``key`` (see :func:`_json_entry`), which must be a JSON object."""
    value = _json_entry(md, key, path, default)
    if not isinstance(value, dict):
        raise FormatError(f"metadata {key!r} is not a JSON object (got a JSON {_json_kind(value)})", path)
    return value


def _json_kind(value: Any) -> str:
    """The JSON name of a decoded value's type (``list`` -> ``array``, ...)."""
    names = {list: "array", str: "string", bool: "boolean", int: "number", float: "number", type(None): "null"}
    return names.get(type(value), type(value).__name__)


def _why(exc: Exception) -> str:
    """An error from reading an input description, for a message. A ``KeyError`` (its own
    ``str()`` is only the quoted key) comes from :func:`spec_from_legacy` reading the model
    config: it reads ``the model config has no 'key' entry``."""
    if type(exc) is KeyError and len(exc.args) == 1:
        return f"the model config has no {exc.args[0]!r} entry"
    return str(exc)


def _safetensors_info(path: Path) -> WeightsInfo:
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            md = f.metadata() or {}
    except Exception as exc:  # SafetensorError and friends: header too small, invalid JSON header...
        raise FormatError(f"not a readable safetensors file ({type(exc).__name__}: {exc})", path) from exc
    cfg = _json_object(md, "deepfuse_config", path)
    extra = _json_object(md, "deepfuse_extra", path, "{}")
    legacy = None if "deepfuse_input_spec" in md else _json_object(md, "deepfuse_input", path, "{}")
    try:
        if legacy is None:
            spec = InputSpec.from_json(md["deepfuse_input_spec"])
        else:
            spec = spec_from_legacy(legacy, cfg)
    except (ValueError, KeyError, TypeError) as exc:
        raise FormatError(f"invalid input description in the metadata ({_why(exc)})", path) from exc
    calibration = None
    if CALIBRATION_KEY in md:
        from .confidence import ConfidenceCalibration

        try:
            calibration = ConfidenceCalibration.from_dict(_json_entry(md, CALIBRATION_KEY, path))
        except (ValueError, KeyError, TypeError) as exc:
            raise FormatError(f"invalid confidence calibration in the metadata ({exc})", path) from exc
        if calibration.num_joints != spec.num_joints:  # save_weights and add_calibration never write one
            raise FormatError(f"the confidence calibration in the metadata has {calibration.num_joints} joints, "
                              f"the model {spec.num_joints}", path)  # fmt: skip
    return WeightsInfo(spec, cfg, extra, str(path), calibration)


def add_calibration(path: str | os.PathLike, calibration: Any, out: str | os.PathLike | None = None) -> Path:
    """Store ``calibration`` (a :class:`~deepfuse.confidence.ConfidenceCalibration`) with the
    released weights at ``path`` (a ``.safetensors`` file), replacing any stored one: written to
    ``out`` (default: ``path`` itself, atomically). The tensors are copied unchanged.

    Raises :class:`~deepfuse.errors.DTypeError` when ``calibration`` is no
    ``ConfidenceCalibration``, :class:`~deepfuse.errors.ArgumentError` when its joint count is not
    the model's, :class:`~deepfuse.errors.MissingInputError` (a ``FileNotFoundError``) for a
    missing file and :class:`~deepfuse.errors.FormatError` (naming the file) for a file that is
    not released weights or whose model config is invalid."""
    from safetensors import safe_open

    _check_calibration_type(calibration, "add_calibration")
    p = existing_weights_file(path)
    info = _safetensors_info(p)
    nj = _model_config(info.config, p, "metadata").num_joints  # what load_weights builds the model with
    if calibration.num_joints != nj:
        raise ArgumentError(f"add_calibration: the calibration has {calibration.num_joints} joints, the model {nj}")
    with safe_open(str(p), framework="pt") as f:
        md = dict(f.metadata() or {})
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    md[CALIBRATION_KEY] = json.dumps(calibration.to_dict())
    return _write_safetensors(tensors, Path(out) if out is not None else p, md)


def _checkpoint(path: Path) -> dict:
    import torch

    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated zip, pickle error, foreign object
        raise FormatError(f"not a readable training checkpoint ({type(exc).__name__}: {exc})", path) from exc
    if not isinstance(obj, dict) or obj.get("format") != CHECKPOINT_FORMAT:
        raise FormatError(f"not a deepfuse training checkpoint ({_looks_like(obj)})", path)
    return obj


def _model_config(config: dict, path: Path, where: str) -> Any:
    """The :class:`~deepfuse.model.DeepFuseConfig` of a stored config dict; an invalid one (an
    unknown key, a value of the wrong type or out of range) raises
    :class:`~deepfuse.errors.FormatError` naming the file."""
    from .model import DeepFuseConfig

    try:
        return DeepFuseConfig.from_dict(config)
    except (TypeError, ValueError, KeyError, AttributeError) as exc:
        raise FormatError(f"invalid model config in the {where} ({exc})", path) from exc


def _entry_list(obj: dict, most: int = 8) -> str:
    """The first ``most`` keys of ``obj``, comma-separated, for a message."""
    names = [repr(k) if not isinstance(k, str) else k for k in list(obj)[:most]]
    return ", ".join(names) + (", ..." if len(obj) > most else "") if names else "none"


def _looks_like(obj: Any) -> str:
    """What a loaded ``.pt`` object that is no deepfuse checkpoint looks like, for a message."""
    import torch

    if not isinstance(obj, dict):
        return f"it holds a {type(obj).__name__}, not a dict"
    if "format" in obj:
        return f"format {obj['format']!r}, expected {CHECKPOINT_FORMAT!r}"
    if obj and all(isinstance(v, torch.Tensor) for v in obj.values()):
        return f"it looks like a bare PyTorch state dict of {len(obj)} tensors, with no 'format' entry"
    return f"no 'format' entry; entries: {_entry_list(obj)}"


@overload
def _ck_entry(ck: dict, key: str, what: str, path: Path, *, required: Literal[True] = ...) -> dict: ...
@overload
def _ck_entry(ck: dict, key: str, what: str, path: Path, *, required: bool) -> dict | None: ...
def _ck_entry(ck: dict, key: str, what: str, path: Path, *, required: bool = True) -> dict | None:
    """The checkpoint entry ``key``, which must be a dict (None where it is not ``required`` and
    missing or None); else :class:`~deepfuse.errors.FormatError` naming the entry."""
    value = ck.get(key)
    if value is None:
        if not required:
            return None
        raise FormatError(f"training checkpoint without a {key!r} entry ({what}); "
                          f"its entries: {_entry_list(ck)}", path)  # fmt: skip
    if not isinstance(value, dict):
        raise FormatError(f"training checkpoint entry {key!r} ({what}) is a {type(value).__name__}, "
                          "expected a dict", path)  # fmt: skip
    return value


def _checkpoint_info(path: Path, ck: dict) -> WeightsInfo:
    cfg = _ck_entry(ck, "model_config", "the model config", path)
    info = _ck_entry(ck, "input", "the input description", path, required=False) or {}
    try:
        spec = InputSpec.from_dict(info) if "resolution" in info else spec_from_legacy(info, cfg)
    except (ValueError, KeyError, TypeError) as exc:
        raise FormatError(f"invalid input description in the checkpoint ({_why(exc)})", path) from exc
    run = _ck_entry(ck, "config", "the run config", path, required=False) or {}
    state = _ck_entry(ck, "state", "the training state", path, required=False) or {}
    extra = {"name": run.get("name"), "global_step": state.get("global_step")}
    return WeightsInfo(spec, cfg, extra, str(path))


def existing_weights_file(path: str | os.PathLike) -> Path:
    """``path`` as a :class:`~pathlib.Path` once it names an existing file: the check every reader
    of weights files and training checkpoints (``.safetensors``, ``.pt``) runs before opening one.

    Raises :class:`~deepfuse.errors.MissingInputError` (a ``FileNotFoundError``: ``"weights:
    <path>: no such weights file"``, the argument named as a command maps it, ``WEIGHTS: ...``)
    when nothing is there, :class:`~deepfuse.errors.FormatError` naming the path when it is a
    folder. The file's content is not read. A value that is no path is a
    :class:`~deepfuse.errors.DTypeError`, a path with a NUL character an
    :class:`~deepfuse.errors.ArgumentError`."""
    p = as_path(path, "weights")
    if not p.exists():
        raise MissingInputError(f"{argument_name('weights', 'weights')}: {p}: no such weights file")
    if not p.is_file():
        raise FormatError("expected a weights file (.safetensors) or a training checkpoint (.pt), got a folder", p)
    return p


def read_weights_info(path: str | os.PathLike) -> WeightsInfo:
    """The :class:`WeightsInfo` of a weights file or checkpoint, without building the model."""
    p = existing_weights_file(path)
    if p.suffix == ".pt":
        return _checkpoint_info(p, _checkpoint(p))
    return _safetensors_info(p)


def load_weights(path: str | os.PathLike, device: Any = "cpu") -> tuple[Any, WeightsInfo]:
    """A model in eval mode on ``device`` and its :class:`WeightsInfo`, from released weights
    (``.safetensors``) or a training checkpoint (``.pt``, read with ``weights_only=True``).

    Raises :class:`~deepfuse.errors.MissingInputError` (a ``FileNotFoundError``) when ``path``
    does not exist and :class:`~deepfuse.errors.FormatError` naming the file when it is a
    folder, unreadable, foreign, or its tensors or input description do not fit its model
    config (:func:`existing_weights_file`)."""
    from .model import DeepFuse

    p = existing_weights_file(path)
    if p.suffix == ".pt":
        ck = _checkpoint(p)
        info, state = _checkpoint_info(p, ck), _ck_entry(ck, "model", "the network's tensors", p)
    else:
        from safetensors.torch import load_file

        info = _safetensors_info(p)
        try:
            state = load_file(str(p))
        except Exception as exc:
            raise FormatError(f"cannot read the tensors ({type(exc).__name__}: {exc})", p) from exc
    config = _model_config(info.config, p, "checkpoint" if p.suffix == ".pt" else "metadata")
    try:
        model = DeepFuse(config)
        model.load_state_dict(state)
    except (TypeError, ValueError, RuntimeError, KeyError) as exc:
        raise FormatError(f"the tensors do not fit the model config stored with them ({exc})", p) from exc
    try:
        _check_spec(info.spec, model.config)
    except ArgumentError as exc:
        raise FormatError(f"the input description disagrees with the model config ({exc})", p) from exc
    model.to(device).eval()
    return model, info


def bone_table_or_default(spec: InputSpec) -> np.ndarray:
    """``spec.bone_table``, or the default TotalCapture table when the spec carries none."""
    if spec.bone_table is not None:
        return spec.bone_table
    from .skeleton import IMU_BONE_DIRECTION

    return np.asarray(IMU_BONE_DIRECTION, dtype=np.float64)
