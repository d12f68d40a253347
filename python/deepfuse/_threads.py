"""Thread-count defaults for the parallel Rust kernels.

Every parallel function takes ``num_threads=None``. ``None`` means the process default: the
value given to :func:`set_num_threads`, else the ``DEEPFUSE_NUM_THREADS`` environment variable,
else the number of cores (an ``DEEPFUSE_NUM_THREADS`` that is not an integer in 1..1024 raises
:class:`~deepfuse.errors.ArgumentError` naming the variable). Each call borrows a worker pool of
its size that no concurrent call shares (two Python threads at ``num_threads=1`` run on two
cores); pools are reused between calls and rebuilt in a forked child, so DataLoader workers are
safe.
"""

from __future__ import annotations

import numpy as np

from ._cli_args import THREADS_RANGE
from .errors import ArgumentError

_default: int | None = None


def set_num_threads(n: int | None) -> None:
    """Set the default worker count of this process: what every ``num_threads=None`` call uses.

    n : an integer in 1..1024 (a Python or numpy integer; not a bool or a float), or None to
        restore the environment default (``DEEPFUSE_NUM_THREADS``, else the number of cores).
    Raises :class:`~deepfuse.errors.ArgumentError` ``"num_threads: expected an integer in
        1..1024 or None, got ..."`` for anything else (the default is then unchanged).
    """
    global _default
    _default = None if n is None else _check(n)


def get_num_threads() -> int:
    """The worker count a call with ``num_threads=None`` uses.

    Raises :class:`~deepfuse.errors.ArgumentError` if ``DEEPFUSE_NUM_THREADS`` is invalid.
    """
    from . import _ext

    return _default if _default is not None else int(_ext.default_num_threads())


def _check(n: object) -> int:
    # numpy integers count (a count read from an array or a config); bools and floats do not
    lo, hi = THREADS_RANGE
    if isinstance(n, (bool, np.bool_)) or not isinstance(n, (int, np.integer)) or not lo <= n <= hi:
        raise ArgumentError(f"num_threads: expected an integer in {lo}..{hi} or None, got {n!r}")
    return int(n)


def resolve(num_threads: int | None) -> int | None:
    """The value handed to the Rust core (``None`` lets it read the environment)."""
    if num_threads is None:
        return _default
    return _check(num_threads)


def set_cli_threads(threads: int | None) -> None:
    """A command's ``--threads N``: the deepfuse default first (:func:`set_num_threads` checks
    the range, an :class:`~deepfuse.errors.ArgumentError` otherwise), then PyTorch's intra-op
    threads (when torch is installed), which must never see a count out of that range (tens of
    thousands crash the process). None: both keep their defaults."""
    if threads:
        set_num_threads(threads)
        try:
            import torch
        except ModuleNotFoundError:  # the numpy-only core: nothing else to set
            return
        torch.set_num_threads(threads)
