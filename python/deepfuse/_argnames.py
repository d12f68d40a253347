"""What an error message calls an argument: its Python parameter, or the option a user typed.

Library checks shared by the Python API and the command line name a bad argument through
:func:`argument_name` (``argument_name("out", "out")``); a command's ``run_cli`` wraps its work in
:func:`argument_names` with its own mapping (``{"out": "--out", "weights": "WEIGHTS"}``), so
``predict_capture(out=a_file)`` says ``"out: a_file is a file, not a folder"`` and ``deepfuse
predict W ROOT --out a_file`` says ``"--out: a_file is a file, not a folder"``. Only the messages
change; the checks are the same. The names live in a context variable: they apply in this
thread or task only, and are restored when the block ends, an error included.

No dependencies (imported by argument checks everywhere, the light CLI modules included).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping
from contextvars import ContextVar

__all__ = ["argument_names", "argument_name"]

#: The names the errors give arguments, by Python parameter (set by :func:`argument_names`;
#: a parameter it does not name keeps its Python name).
_ARGUMENT_NAMES: ContextVar[Mapping[str, str] | None] = ContextVar("deepfuse_argument_names", default=None)


@contextlib.contextmanager
def argument_names(names: Mapping[str, str]) -> Iterator[None]:
    """Within the block, an error about one of the arguments named in ``names`` (by Python
    parameter: ``"out"``, ``"onnx"``, ``"out_dir"``, ``"sequences"``, ...) names it by its
    entry instead: how a command line reports a bad value as the option the user typed, e.g.
    ``{"out": "--out"}`` turns ``"out: f is a file, not a folder"`` into ``"--out: f is a file,
    not a folder"``. An inner block replaces the names of an outer one (it does not add to
    them) until it ends. Only the messages change (and only in this thread or task: a context
    variable); the checks are the same."""
    token = _ARGUMENT_NAMES.set(dict(names))
    try:
        yield
    finally:
        _ARGUMENT_NAMES.reset(token)


def argument_name(param: str, default: str) -> str:
    """What an error message calls the argument ``param``: its entry in the
    :func:`argument_names` in force, else ``default`` (the Python API's name for it, such as
    ``"out"`` or ``"generate: out_dir"``)."""
    names = _ARGUMENT_NAMES.get()
    return default if names is None else names.get(param, default)
