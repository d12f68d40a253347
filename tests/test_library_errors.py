"""Bad input to the library raises its own errors (:mod:`deepfuse.errors`), never a bare builtin.

The torch datasets, the model's losses, the readers and the synthetic renderer raised plain
``ValueError`` / ``TypeError`` for bad arguments, so ``except deepfuse.DeepfuseError`` missed them;
the torch datasets also took ``1.0`` or ``True`` as a frame index (``int(index)``). The library's
errors subclass the builtins, so code catching ``ValueError`` keeps working.
"""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest
import torch

import deepfuse as df
from deepfuse.data.torch_data import MemoryShards, pool_mcv, shift_voxels
from deepfuse.errors import ArgumentError, DeepfuseError, DTypeError, ShapeError
from deepfuse.model import heatmap_mse_loss, pose_loss
from deepfuse.sample import Sample

PACKAGE = Path(df.__file__).parent

#: raises of a bare builtin that never reach a caller: each is caught a few lines below, in the
#: same function, and turned into a library error or a fallback (file, exception, message start)
INTERNAL = {
    ("onnx_export.py", "TypeError", "expected a JSON object"),  # caught: FormatError naming the file
    ("data/mattes.py", "ValueError", "no frame after seek"),  # caught: decode from the start
    ("data/mattes.py", "ValueError", "seek landed on frame"),  # caught: decode from the start
    ("train_config.py", "TypeError", "_Int: a limit"),  # a programming error in the config table
    ("train_config.py", "TypeError", "_Float: a limit"),  # a programming error in the config table
}


#: raises of a bare ``KeyError`` / ``IndexError`` left as they are: not reachable with user input
#: (file, exception, message start)
INTERNAL_LOOKUPS = {
    # a private helper of the generator, called with the event kinds of its own schedule
    ("synth/motion.py", "KeyError", "kind"),
}


def _bare_raises(builtins: tuple[str, ...] = ("ValueError", "TypeError")) -> set[tuple[str, str, str]]:
    """(file, builtin, message start) of every ``raise ValueError(...)`` / ``raise TypeError(...)``
    (or of the ``builtins`` given)."""
    found = set()
    for path in sorted(PACKAGE.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not (isinstance(node, ast.Raise) and isinstance(node.exc, ast.Call)):
                continue
            func = node.exc.func
            if isinstance(func, ast.Name) and func.id in builtins:
                arg = node.exc.args[0] if node.exc.args else None
                text = ast.unparse(arg) if arg is not None else ""
                found.add((path.relative_to(PACKAGE).as_posix(), func.id, text.strip("f'\"")))
    return found


def test_no_bare_builtin_errors_reach_the_caller():
    left = {
        (f, e, m)
        for f, e, m in _bare_raises()
        if not any(f == a and e == b and m.startswith(c) for a, b, c in INTERNAL)
    }
    assert not left, "raise a deepfuse.errors class instead:\n" + "\n".join(map(str, sorted(left)))
    # the allowance names raises that exist: a stale entry would hide nothing and mean nothing
    for f, e, m in INTERNAL:
        assert any(f == a and e == b and c.startswith(m) for a, b, c in _bare_raises()), (f, e, m)


def test_no_bare_lookup_errors_reach_the_caller():
    """A missing sequence, camera or report raises UnknownKeyError (a KeyError), a frame out of
    range FrameIndexError (an IndexError): library errors that ``except KeyError`` / ``except
    IndexError`` (and iteration by ``__getitem__``) still catch."""
    found = _bare_raises(("KeyError", "IndexError"))
    left = {
        (f, e, m) for f, e, m in found if not any(f == a and e == b and m.startswith(c) for a, b, c in INTERNAL_LOOKUPS)
    }
    assert not left, "raise deepfuse.errors.UnknownKeyError / FrameIndexError instead:\n" + "\n".join(
        map(str, sorted(left))
    )
    for f, e, m in INTERNAL_LOOKUPS:
        assert any(f == a and e == b and c.startswith(m) for a, b, c in found), (f, e, m)


@pytest.mark.parametrize(
    "call, cls, match",
    [
        (lambda: pool_mcv(torch.zeros(1, 1, 4, 4, 4), 2, "median"), ArgumentError, r"^pool_mcv: mode"),
        (lambda: shift_voxels(np.zeros((1, 4, 4, 4), np.uint8), [1, 2], 10.0), ArgumentError, r"^shift: expected 3"),
        (
            lambda: heatmap_mse_loss(torch.zeros(1, 2, 4, 4, 4), torch.zeros(1, 3, 4, 4, 4)),
            ShapeError,
            "shapes differ",
        ),
        (lambda: pose_loss(torch.zeros(1, 2, 3), torch.zeros(1, 3, 3)), ShapeError, "shapes differ"),
        (lambda: MemoryShards(["not a sample"]), DTypeError, r"^MemoryShards: item 0 is a str"),
    ],
)
def test_bad_arguments_raise_library_errors(call, cls, match):
    with pytest.raises(cls, match=match) as e:
        call()
    assert isinstance(e.value, DeepfuseError)


def _memory_shards() -> MemoryShards:
    cams = [df.Camera.from_dict({"name": "c0", "K": [[100, 0, 8], [0, 100, 8], [0, 0, 1]], "R": np.eye(3).tolist(),
                                 "t": [0, 0, 0], "image_size": [16, 16]})]  # fmt: skip
    mcv = np.zeros((1, 4, 4, 4), np.uint8)
    items = [Sample(1, "walking2", f, cameras=cams, mcv=mcv, center=np.zeros(3)) for f in range(3)]
    return MemoryShards(items)


@pytest.mark.parametrize("bad", [1.0, 1.5, True, np.bool_(True), "1", None])
def test_memory_shards_refuse_non_integer_indices(bad):
    ms = _memory_shards()
    with pytest.raises(DTypeError, match=r"^index: expected an integer"):
        ms[bad]  # 1.0 and True were read as frame 1, 1.5 as frame 1


@pytest.mark.parametrize("index", [1, np.int64(1), np.int32(-2)])
def test_memory_shards_take_ints_and_numpy_integers(index):
    assert _memory_shards()[index].frame == 1
