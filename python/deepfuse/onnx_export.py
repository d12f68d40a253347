"""ONNX export of the whole two-stage DeepFuse network, and an onnxruntime runner for it.

The exported graph is the network of :class:`deepfuse.model.DeepFuse` in eval mode, both
stages and the IMU-bone layer between them (bone volumes are built inside the graph from the
stage-1 joints), in float32 on the CPU:

========== ============================ ==================================================
name       shape, dtype                 meaning
========== ============================ ==================================================
mcv        (B, K, R, R, R) float32      multi-channel volume at the model's
                                        ``input_resolution`` R, occupancy 0/1 (or [0, 1])
bone_dirs  (B, num_imus, 3) float32     unit bone directions in the grid-local frame; a
                                        zero row marks a missing IMU. Absent from a
                                        ``vision_only`` model's graph.
j1, j2     (B, J, 3) float32            stage-1 / stage-2 joints, grid-local mm
heatmaps1, (B, J, D, D, D) float32      unnormalised heatmap scores (``heatmaps=True``,
heatmaps2                               the default), e.g. for
                                        :func:`deepfuse.confidence.heatmap_confidence`
========== ============================ ==================================================

``B`` is a dynamic axis named ``batch`` unless ``dynamic_batch=False``. The model's
configuration (:meth:`DeepFuseConfig.to_dict`, JSON) is stored in the file's metadata under
``deepfuse.config``, so :class:`OnnxDeepFuse` knows the grid without the weights file.
Grid-local millimetres, heatmap grid and frames are those of docs/model.md.

By default :func:`export_onnx` checks the file with onnxruntime against PyTorch on random inputs
(two batch sizes when the batch is dynamic) before it takes the final name, so a file at
``path`` always reproduces the network (``j1``/``j2`` within ``atol`` mm).

Needs ``onnx``, ``onnxscript`` (torch's exporter) and ``onnxruntime`` (the check, the runner).
Usage::

    import numpy as np
    from deepfuse.model import DeepFuse, DeepFuseConfig
    from deepfuse.onnx_export import OnnxDeepFuse, export_onnx

    net = DeepFuse(DeepFuseConfig.small(num_cameras=8)).eval()
    export_onnx(net, "deepfuse_small.onnx")
    runner = OnnxDeepFuse("deepfuse_small.onnx")
    mcv = np.zeros((1, 8, 32, 32, 32), np.float32)
    dirs = np.tile(np.array([0.0, 0.0, -1.0], np.float32), (1, 13, 1))
    out = runner(mcv, dirs)            # dict of numpy arrays
    out["j2"].shape                    # (1, 21, 3), grid-local mm
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import logging
import os
import sys
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from ._argnames import argument_name, argument_names
from ._atomic import atomic_path, check_target, check_writable
from ._validate import as_path, float_value
from .errors import (
    AllocationError,
    ArgumentError,
    DeepfuseError,
    DTypeError,
    FormatError,
    MissingInputError,
    NonFiniteError,
    OutputPathError,
    ShapeError,
)
from .model import DeepFuse, DeepFuseConfig, FCHead

__all__ = [
    "export_onnx",
    "OnnxDeepFuse",
    "OnnxExportError",
    "SUPPORTED_HEADS",
    "MIN_OPSET",
    "DEFAULT_OPSET",
    "MAX_BATCH",
]

#: Heads :func:`export_onnx` can express in ONNX ("hard" as ArgMax, "fc" with a fixed-window pool).
SUPPORTED_HEADS = ("soft", "hard", "fc")
#: torch's ONNX exporter implements every op from opset 18 on; older opsets need a lossy conversion.
MIN_OPSET = 18
#: The ONNX opset :func:`export_onnx` writes unless told otherwise.
DEFAULT_OPSET = 18
#: The largest batch :func:`export_onnx` takes (the upper bound of the dynamic batch axis).
MAX_BATCH = 1 << 16
#: The check's tolerance, mm (:func:`export_onnx` ``atol``): float32 on random occupancy noise, the
#: numerical worst case, stays well within it.
DEFAULT_ATOL = 1e-2
_CONFIG_KEY = "deepfuse.config"
_OUTPUTS = ("j1", "j2", "heatmaps1", "heatmaps2")


class OnnxExportError(DeepfuseError, RuntimeError):
    """The exporter failed, or the exported graph does not reproduce the PyTorch network."""


class _PooledLinearHead(FCHead):
    """The "fc" head with ``adaptive_avg_pool3d`` written as a fixed-window ``avg_pool3d``.

    Identical for ``fc_pool`` dividing the heatmap side (the config guarantees it); torch's
    ONNX exporter has no translation for the adaptive op. An :class:`FCHead` (it takes the
    original's place in the exportable copy) sharing the original's ``linear``.
    """

    def __init__(self, head: FCHead, resolution: int) -> None:
        nn.Module.__init__(self)  # not FCHead's, which would make a new ``linear``
        self.pool = head.pool
        self.linear = head.linear
        self.kernel = resolution // head.pool
        self.num_joints = head.num_joints
        self.scale = head.scale

    def forward(self, heatmaps: torch.Tensor) -> torch.Tensor:
        x = F.avg_pool3d(heatmaps, self.kernel).flatten(1)
        return self.linear(x).float().reshape(-1, self.num_joints, 3) * self.scale


class _Graph(nn.Module):
    """DeepFuse -> the exported signature: positional inputs, a tuple of outputs."""

    def __init__(self, model: DeepFuse, outputs: tuple[str, ...]) -> None:
        super().__init__()
        self.model = model
        self.outputs = outputs

    def forward(self, mcv: torch.Tensor, bone_dirs: torch.Tensor | None = None) -> tuple[torch.Tensor, ...]:
        out = self.model(mcv, bone_dirs)
        return tuple(out[k] for k in self.outputs)


def _exportable_copy(model: DeepFuse) -> tuple[DeepFuse, DeepFuse]:
    """(reference, exportable): float32 CPU eval copies; the second has ONNX-friendly heads."""
    ref = copy.deepcopy(model).to(device="cpu", dtype=torch.float32).eval()
    exp = copy.deepcopy(ref)
    if exp.config.head == "fc":
        d = exp.config.heatmap_resolution
        exp.fc1, exp.fc2 = _PooledLinearHead(exp.fc1, d), _PooledLinearHead(exp.fc2, d)
    return ref, exp


def _example_inputs(cfg: DeepFuseConfig, batch: int, seed: int) -> tuple[torch.Tensor, ...]:
    """Random occupancy MCV (B, K, R, R, R) and unit bone directions (B, num_imus, 3), the
    last IMU of the first sample missing (zero row); only the MCV for vision-only models.
    :class:`AllocationError` naming the batch size when they do not fit in memory."""
    g = torch.Generator().manual_seed(seed)
    r = cfg.input_resolution
    try:
        mcv = (torch.rand(batch, cfg.num_cameras, r, r, r, generator=g) < 0.3).float()
    except (RuntimeError, MemoryError) as exc:  # torch's CPU allocator raises RuntimeError
        if not _out_of_memory(exc):
            raise
        need = batch * cfg.num_cameras * r**3 * 4
        raise AllocationError(
            f"export_onnx: batch_size: example inputs of batch {batch} (MCV {need} bytes) do not fit in memory "
            f"({str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__})"
        ) from exc
    if cfg.vision_only:
        return (mcv,)
    dirs = F.normalize(torch.randn(batch, cfg.num_imus, 3, generator=g), dim=-1)
    dirs[0, -1] = 0.0
    return mcv, dirs


def _out_of_memory(exc: BaseException) -> bool:
    """Whether ``exc`` is an allocation failure (``MemoryError``, torch's out-of-memory errors)."""
    return isinstance(exc, (MemoryError, torch.OutOfMemoryError)) or "allocate" in str(exc).lower()


def _check_args(model: Any, batch_size: Any, opset: Any, atol: Any, flags: dict[str, Any]) -> tuple[int, int, float]:
    """The checked ``(batch_size, opset, atol)``; raises before any export work."""
    if not isinstance(model, DeepFuse):
        raise DTypeError(f"export_onnx: model must be a deepfuse.model.DeepFuse, got {type(model).__name__}")
    head = model.config.head
    if head not in SUPPORTED_HEADS:
        raise ArgumentError(
            f"export_onnx: model.config.head {head!r} cannot be exported to ONNX: this exporter "
            f"implements only the heads {SUPPORTED_HEADS} (each needs its own ONNX form)"
        )
    b = _strict_int(batch_size)
    if b is None or not 1 <= b <= MAX_BATCH:
        raise ArgumentError(f"export_onnx: batch_size must be a positive integer <= {MAX_BATCH}, got {batch_size!r}")
    o = _strict_int(opset)
    if o is None or o < MIN_OPSET:
        raise ArgumentError(f"export_onnx: opset must be an integer >= {MIN_OPSET}, got {opset!r}")
    a = None if isinstance(atol, (bool, np.bool_)) else float_value(atol)
    if a is None or not (a > 0 and np.isfinite(a)):
        raise ArgumentError(f"export_onnx: atol must be a positive finite number of mm, got {atol!r}")
    for name, v in flags.items():
        if not isinstance(v, (bool, np.bool_)):
            raise ArgumentError(f"export_onnx: {name} must be True or False, got {v!r}")
    for name, t in [*model.named_parameters(), *model.named_buffers()]:
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise NonFiniteError(f"export_onnx: model tensor {name!r} holds NaN or infinity (a diverged training run?)")
    return b, o, a


def _strict_int(x: Any) -> int | None:
    """``x`` as an int if it is a Python or numpy integer (not a bool, not a float), else None."""
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, np.integer)):
        return None
    return int(x)


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """Silence the exporter's progress prints, warnings and log lines (errors still raise)."""
    loggers = [logging.getLogger(n) for n in ("torch.onnx", "torch.export", "torch._dynamo", "onnxscript")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            yield
    finally:
        for lg, lv in zip(loggers, levels):
            lg.setLevel(lv)


def _lift_tiny_scalars(program: torch.export.ExportedProgram) -> int:
    """Replace ``clamp_min`` bounds that float32 cannot hold (``0 < |v| <`` float32 tiny, e.g. the
    ``1e-300`` guard of :func:`deepfuse.model.bone_volumes`) by +-float32 tiny, in place.

    torch's exporter stores scalar bounds as float32 constants, so 1e-300 would become 0 and a
    missing IMU's ``0 / 0`` a NaN (visible with ``soft_bones``). In float64 the two bounds give
    the same result for every direction whose norm is 0 or >= 1.2e-38. Returns the count.
    """
    tiny = float(np.finfo(np.float32).tiny)
    count = 0
    for node in program.graph_module.graph.nodes:
        if node.op == "call_function" and node.target == torch.ops.aten.clamp_min.default:
            v = node.args[1]
            if isinstance(v, float) and 0 < abs(v) < tiny:
                node.args = (node.args[0], float(np.copysign(tiny, v)))
                count += 1
    if count:
        program.graph_module.recompile()
    return count


def _torch_export(graph: _Graph, args: tuple, names: list[str], dynamic: bool, opset: int, head: str):
    """torch.export + torch.onnx (dynamo) export of ``graph``; OnnxExportError naming the head."""
    dyn = None
    if dynamic:
        batch = torch.export.Dim("batch", min=1, max=1 << 16)
        dyn = tuple({0: batch} for _ in args)
    try:
        with _quiet(), torch.no_grad():
            program = torch.export.export(graph, args, dynamic_shapes=dyn, strict=False)
            _lift_tiny_scalars(program)
            return torch.onnx.export(
                program, args, dynamo=True, opset_version=opset,
                input_names=names, output_names=list(graph.outputs), verbose=False,
            )  # fmt: skip
    except Exception as exc:  # the exporter raises many unrelated types
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise OnnxExportError(
            f"export_onnx: torch.onnx could not export this DeepFuse model (head {head!r}, "
            f"vision_only={graph.model.config.vision_only}): {first}"
        ) from exc


def _name_batch_axis(model: Any) -> None:
    """Call the symbolic batch axis of the inputs (``s<n>`` from torch.export) ``batch``, in
    every value of the graph (an onnx_ir model) whose axis is exactly that symbol."""
    import onnx_ir as ir

    first = model.graph.inputs[0].shape[0]
    if not isinstance(first, ir.SymbolicDim) or not isinstance(first.value, str):
        return
    old = first.value
    values = [*model.graph.inputs, *model.graph.outputs]
    values += [v for node in model.graph.all_nodes() for v in node.outputs]
    for v in values:
        if v.shape is not None and any(isinstance(d, ir.SymbolicDim) and d.value == old for d in v.shape):
            v.shape = ir.Shape(["batch" if isinstance(d, ir.SymbolicDim) and d.value == old else d for d in v.shape])


def export_onnx(
    model: DeepFuse,
    path: str | os.PathLike,
    *,
    batch_size: int = 1,
    dynamic_batch: bool = True,
    opset: int = DEFAULT_OPSET,
    heatmaps: bool = True,
    verify: bool = True,
    atol: float = DEFAULT_ATOL,
) -> Path:
    """Export ``model`` (both stages and the IMU-bone layer) to an ONNX file at ``path``.

    model : a :class:`DeepFuse` on any device/dtype; it is copied to float32 on the CPU in eval
        mode (the model itself is left as it is).
    batch_size : the batch of the graph when ``dynamic_batch=False``; with a dynamic batch the
        graph takes any B >= 1 (it is traced at ``max(batch_size, 2)``).
    opset : ONNX opset, >= :data:`MIN_OPSET`. heatmaps : also output ``heatmaps1``/``heatmaps2``.
    verify : run the file with onnxruntime on random inputs (two batch sizes when dynamic) and
        require ``j1``/``j2`` within ``atol`` mm of PyTorch (and the heatmaps within ``atol``)
        before it is written. atol : mm; the default 0.01 mm allows for float32 on random
        occupancy noise, a worst case (trained weights on it reached 1.07e-3 mm); on real
        volumes the graph agrees to well under 1e-3 mm (tests/test_predict.py, benchmarks/inference.py).
    The file is written atomically: a failed export or check leaves no file (and an older
    file at ``path`` untouched). Inputs and outputs are described in the module docstring.
    Returns ``Path(path)``. Raises :class:`ArgumentError` for an unsupported head, bad
    arguments (``batch_size`` 1 to :data:`MAX_BATCH`, the flags ``True``/``False``) or a ``path``
    that is a folder (or lies below a file), :class:`DTypeError` for a ``path`` that is not a
    path, :class:`NonFiniteError` for a model with NaN/infinite weights, all before any export
    work; :class:`AllocationError` when the example inputs of ``batch_size`` do not fit in memory
    and :class:`OnnxExportError` when the exporter fails or the check disagrees.
    """
    return _export(model, path, batch_size=batch_size, dynamic_batch=dynamic_batch, opset=opset, heatmaps=heatmaps,
                   verify=verify, atol=atol)[0]  # fmt: skip


def _export(model: DeepFuse, path: Any, *, batch_size: Any, dynamic_batch: Any, opset: Any, heatmaps: Any,
            verify: Any, atol: Any) -> tuple[Path, dict[str, float]]:  # fmt: skip
    """:func:`export_onnx`, also returning the check's largest ``|onnxruntime - PyTorch|`` per
    output over the batches checked (``{}`` without ``verify``): ``j1`` / ``j2`` in mm, the
    heatmaps in their own (probability) units."""
    batch_size, opset, atol = _check_args(
        model, batch_size, opset, atol, {"dynamic_batch": dynamic_batch, "heatmaps": heatmaps, "verify": verify}
    )
    _check_path(path, "export_onnx: path")
    ref, exp = _exportable_copy(model)
    cfg = ref.config
    outputs = _OUTPUTS if heatmaps else _OUTPUTS[:2]
    names = ["mcv"] if cfg.vision_only else ["mcv", "bone_dirs"]
    trace_batch = max(batch_size, 2) if dynamic_batch else batch_size
    program = _torch_export(
        _Graph(exp, outputs).eval(), _example_inputs(cfg, trace_batch, 0), names, dynamic_batch, opset, cfg.head
    )
    if dynamic_batch:
        _name_batch_axis(program.model)
    program.model.metadata_props[_CONFIG_KEY] = json.dumps(cfg.to_dict())
    program.model.metadata_props["deepfuse.outputs"] = ",".join(outputs)
    path = Path(path)
    diffs: dict[str, float] = {}
    with atomic_path(path) as tmp:
        program.save(tmp, external_data=False)
        if verify:
            batches = (batch_size, batch_size + 2) if dynamic_batch else (batch_size,)
            diffs = _verify(ref, tmp, outputs, batches, atol)
    return path, diffs


def _check_path(path: Any, what: str) -> Path:
    """``path`` checked as a file to write (:func:`deepfuse._atomic.check_target`); a value that is
    not a path (None, a number, bytes) is a :class:`DTypeError` naming ``what``."""
    return check_target(path, what)


def _verify(
    ref: DeepFuse, file: Path, outputs: tuple[str, ...], batches: tuple[int, ...], atol: float
) -> dict[str, float]:
    """Compare onnxruntime on ``file`` with ``ref`` on random inputs; OnnxExportError if off.
    Returns the largest ``|difference|`` of each output over the batches."""
    runner = OnnxDeepFuse(file, threads=None)
    worst = dict.fromkeys(outputs, 0.0)
    for i, b in enumerate(batches):
        args = _example_inputs(ref.config, b, 1 + i)
        try:
            with torch.no_grad():
                want = ref(*args)
        except (RuntimeError, MemoryError) as exc:
            if not _out_of_memory(exc):
                raise
            raise AllocationError(f"export_onnx: the check's forward pass at batch {b} does not fit in memory") from exc
        for k in outputs:
            if not bool(torch.isfinite(want[k]).all()):
                raise OnnxExportError(
                    f"export_onnx: the PyTorch network itself gives a non-finite {k!r} on the check's random "
                    f"input at batch {b}, so the graph cannot be checked (no file written)"
                )
        got = runner(*(a.numpy() for a in args))
        for k in outputs:
            diff = float(np.abs(got[k] - want[k].numpy()).max())
            if not diff <= atol:  # NaN fails too
                raise OnnxExportError(
                    f"export_onnx: the exported graph disagrees with PyTorch on {k!r} at batch {b}: "
                    f"max |difference| {diff:.3g} > atol {atol:g} (no file written)"
                )
            worst[k] = max(worst[k], diff)
    return worst


class OnnxDeepFuse:
    """Run an ONNX file written by :func:`export_onnx` with onnxruntime (CPU by default).

    path : the .onnx file. threads : intra-op threads (None: onnxruntime's default, all cores).
    providers : onnxruntime execution providers (default ``["CPUExecutionProvider"]``).
    Raises :class:`~deepfuse.errors.MissingInputError` (a ``FileNotFoundError``) when ``path``
    does not exist, :class:`~deepfuse.errors.FormatError` naming it for a folder or a file that
    is not a graph written by :func:`export_onnx`, :class:`ArgumentError` for bad ``threads``
    or ``providers``.
    Attributes: ``config`` (:class:`DeepFuseConfig` from the file's metadata), ``input_names``,
    ``output_names``, ``batch`` (the fixed batch, or None when dynamic).
    """

    def __init__(self, path: str | os.PathLike, *, threads: int | None = None, providers: list | None = None) -> None:
        import onnxruntime as ort

        path = as_path(path, "OnnxDeepFuse: path")
        if path.is_dir():
            raise FormatError("expected an ONNX file, got a folder", path)
        if not path.is_file():
            raise MissingInputError(f"{argument_name('onnx', 'OnnxDeepFuse: path')}: no ONNX file at {path}")
        if threads is not None and (_strict_int(threads) is None or threads < 1):
            raise ArgumentError(f"OnnxDeepFuse: threads must be None or a positive integer, got {threads!r}")
        if threads is not None:
            threads = int(threads)
        providers = _check_providers(providers, ort.get_available_providers())
        opts = ort.SessionOptions()
        opts.log_severity_level = 3
        if threads is not None:
            opts.intra_op_num_threads = threads
        try:
            self.session = ort.InferenceSession(
                str(path), sess_options=opts, providers=providers or ["CPUExecutionProvider"]
            )
        except Exception as exc:
            raise FormatError(f"not a loadable ONNX model ({str(exc).strip().splitlines()[0]})", path) from exc
        meta = self.session.get_modelmeta().custom_metadata_map
        if _CONFIG_KEY not in meta:
            raise FormatError(f"ONNX file has no {_CONFIG_KEY!r} metadata: not written by export_onnx", path)
        try:
            cfg = json.loads(meta[_CONFIG_KEY])
            if not isinstance(cfg, dict):
                raise TypeError(f"expected a JSON object, got {type(cfg).__name__}")
            self.config = DeepFuseConfig.from_dict(cfg)
        except (ValueError, TypeError, KeyError) as exc:  # JSONDecodeError is a ValueError
            raise FormatError(f"invalid {_CONFIG_KEY!r} metadata ({type(exc).__name__}: {exc})", path) from exc
        self.input_names = [i.name for i in self.session.get_inputs()]
        self.output_names = [o.name for o in self.session.get_outputs()]
        _check_signature(self.session, self.config, path)
        b = self.session.get_inputs()[0].shape[0]
        self.batch = b if isinstance(b, int) else None

    def __call__(self, mcv: Any, bone_dirs: Any = None) -> dict[str, np.ndarray]:
        """mcv : (B, K, R, R, R) array or tensor (uint8/bool occupancy, clipped to 0/1, or float
        in [0, 1]). bone_dirs : (B, num_imus, 3) grid-local unit vectors (ignored for a vision-only
        model). Returns {output name: float32 numpy array}, ``j1``/``j2`` (B, J, 3) grid-local mm.
        Raises :class:`DTypeError` for a non-numeric array (strings, complex, objects),
        :class:`ShapeError` for another shape or no frames (B = 0), :class:`NonFiniteError` for
        NaN or infinity in either input."""
        cfg = self.config
        x = _as_numpy(mcv)
        _check_numeric(x, "mcv")
        r = cfg.input_resolution
        if x.ndim != 5 or x.shape[1:] != (cfg.num_cameras, r, r, r):
            raise ShapeError(f"mcv: expected shape (B, {cfg.num_cameras}, {r}, {r}, {r}), got {x.shape}")
        if x.shape[0] == 0:
            raise ShapeError(f"mcv: expected at least one frame (B >= 1), got shape {x.shape}")
        _check_finite(x, "mcv")
        if self.batch is not None and x.shape[0] != self.batch:
            raise ShapeError(f"mcv: this ONNX graph has a fixed batch of {self.batch}, got {x.shape[0]}")
        if x.dtype == np.bool_:
            x = x.astype(np.float32)
        elif not np.issubdtype(x.dtype, np.floating):
            x = np.clip(x, 0, 1)
        feeds = {"mcv": np.ascontiguousarray(x, dtype=np.float32)}
        if not cfg.vision_only:
            if bone_dirs is None:
                raise ArgumentError("bone_dirs: required (B, num_imus, 3) for a model that is not vision_only")
            d = _as_numpy(bone_dirs)
            _check_numeric(d, "bone_dirs")
            if d.shape != (x.shape[0], cfg.num_imus, 3):
                raise ShapeError(f"bone_dirs: expected shape ({x.shape[0]}, {cfg.num_imus}, 3), got {d.shape}")
            _check_finite(d, "bone_dirs")
            feeds["bone_dirs"] = np.ascontiguousarray(d, dtype=np.float32)
        return dict(zip(self.output_names, self.session.run(None, feeds)))


def _as_numpy(a: Any) -> np.ndarray:
    if isinstance(a, torch.Tensor):
        if a.dtype == torch.bfloat16:  # numpy has no bfloat16
            a = a.float()
        return a.detach().cpu().numpy()
    try:
        return np.asarray(a)
    except (ValueError, TypeError) as exc:  # ragged lists
        raise DTypeError(f"cannot be converted to a numeric array ({exc})") from exc


def _check_numeric(a: np.ndarray, name: str) -> None:
    """:class:`DTypeError` unless ``a`` is a bool, integer or real floating-point array."""
    if a.dtype.kind not in "biuf":
        raise DTypeError(f"{name}: expected a real numeric array (bool, integer or float), got dtype {a.dtype}")


def _check_finite(a: np.ndarray, name: str) -> None:
    """:class:`NonFiniteError` naming the index of the first NaN or infinity of a float ``a``."""
    if a.dtype.kind != "f":
        return
    with np.errstate(over="ignore", invalid="ignore"):
        if np.isfinite(a.sum(dtype=np.float64)):  # one cheap pass: a NaN or an infinity makes it non-finite
            return
    bad = ~np.isfinite(a)
    if bad.any():
        at = tuple(int(i) for i in np.argwhere(bad)[0])
        raise NonFiniteError(f"{name}: holds a non-finite value ({float(a[at])}) at index {at}")


def _check_providers(providers: Any, available: list[str]) -> list:
    """onnxruntime providers: None or [] for the CPU, else a list of available provider names
    (or ``(name, options dict)`` pairs); :class:`ArgumentError` naming the unknown one (onnxruntime
    itself only prints a warning and falls back to the CPU)."""
    if providers is None:
        return ["CPUExecutionProvider"]
    if isinstance(providers, (str, bytes)) or not isinstance(providers, (list, tuple)):
        raise ArgumentError(f"OnnxDeepFuse: providers must be a list of provider names, got {providers!r}")
    for p in providers:
        name = p[0] if isinstance(p, tuple) and len(p) == 2 and isinstance(p[1], dict) else p
        if not isinstance(name, str) or name not in available:
            raise ArgumentError(
                f"OnnxDeepFuse: providers: {p!r} is not an available onnxruntime provider "
                f"(available: {', '.join(available)})"
            )
    return list(providers) or ["CPUExecutionProvider"]


def _check_signature(session: Any, cfg: DeepFuseConfig, path: Path) -> None:
    """:class:`FormatError` when the graph's inputs are not those :func:`export_onnx` writes for the
    configuration in its metadata (input names, channels, resolution, IMUs)."""
    r = cfg.input_resolution
    want = {"mcv": (cfg.num_cameras, r, r, r)} if cfg.vision_only else {
        "mcv": (cfg.num_cameras, r, r, r), "bone_dirs": (cfg.num_imus, 3)}  # fmt: skip
    got = {i.name: tuple(i.shape[1:]) for i in session.get_inputs()}
    if got != want:
        raise FormatError(
            f"the graph's inputs {got} (beyond the batch) do not match its {_CONFIG_KEY!r} metadata, which "
            f"describes {want}: not a graph written by export_onnx, or its metadata was changed",
            path,
        )


#: :func:`run_cli`'s arguments by the names a ``deepfuse export`` user typed them (the shared
#: checks' errors name these: ``WEIGHTS: w.safetensors: no such weights file``).
CLI_NAMES = {"weights": "WEIGHTS", "onnx": "--onnx"}


def run_cli(args: Any) -> int:
    """``deepfuse export WEIGHTS --onnx OUT.onnx``: load the weights, export, print the result.

    Refused before the weights load: an ``--onnx`` that is a folder (or lies below a file), in a
    folder that does not exist (the command makes no folders) or that takes no file (permission
    denied, a read-only file system) with an :class:`~deepfuse.errors.OutputPathError` (exit 1:
    the file system does not take it); an ``--onnx`` that is the weights file itself, one whose
    name does not end in ``.onnx`` (``--onnx: expected an ONNX file (.onnx), got 'out.txt'``) and
    a ``--batch-size`` above :data:`MAX_BATCH` with an :class:`ArgumentError` (exit 2). A missing
    WEIGHTS file is a :class:`~deepfuse.errors.MissingInputError` (exit 1). Says when
    it starts (the export and its check take a while: about 20 s for the demo's small network on
    2 cores), on stderr; the final line gives the check's largest difference to PyTorch. The
    errors name the options as typed (``--onnx: X is a folder, not a file``, :data:`CLI_NAMES`)."""
    with argument_names(CLI_NAMES):
        return _run_cli(args)


def _run_cli(args: Any) -> int:
    from .weights import load_weights

    target = check_target(args.onnx, "--onnx")
    if not target.parent.is_dir():
        raise OutputPathError(f"--onnx: {args.onnx}: the folder {target.parent} does not exist (create it first)")
    if target.resolve() == Path(args.weights).resolve():
        raise ArgumentError(f"--onnx: {args.onnx} is the weights file itself (it would be overwritten)")
    if target.suffix != ".onnx":  # as calibrate refuses an --out that is no .safetensors file
        raise ArgumentError(f"--onnx: expected an ONNX file (.onnx), got {target.name!r}")
    if args.batch_size > MAX_BATCH:
        raise ArgumentError(f"--batch-size: expected an integer 1..{MAX_BATCH}, got {args.batch_size}")
    check_writable(target, "--onnx")  # before the export (20 s), not after it naming a temporary file
    model, info = load_weights(args.weights)
    print(f"deepfuse export: exporting {info.path} to {args.onnx}, then checking the graph against PyTorch "
          "(onnxruntime on random volumes)", file=sys.stderr, flush=True)  # fmt: skip
    out, diffs = _export(model, args.onnx, batch_size=args.batch_size, dynamic_batch=not args.static_batch,
                         heatmaps=not args.no_heatmaps, opset=DEFAULT_OPSET, verify=True, atol=DEFAULT_ATOL)  # fmt: skip
    kind = "vision-only" if model.config.vision_only else "fusion"
    joints = max(diffs.get("j1", 0.0), diffs.get("j2", 0.0))
    heat = [v for k, v in diffs.items() if k.startswith("heatmaps")]
    check = f"max |difference| to PyTorch {joints:.2g} mm on the joints" + (
        f", {max(heat):.2g} on the heatmaps" if heat else "")  # fmt: skip
    print(f"wrote {out} ({kind}, {model.config.num_joints} joints, from {info.path}; checked: {check})")
    return 0
