"""deepfuse._threads: what :func:`deepfuse.set_num_threads` takes."""

from __future__ import annotations

import numpy as np
import pytest

import deepfuse as df
from deepfuse import _threads
from deepfuse.errors import ArgumentError


@pytest.mark.parametrize("bad", [True, False, np.bool_(True), 2.0, "2"])
def test_set_num_threads_refuses_a_bool_or_a_non_integer(bad, monkeypatch):
    """A bool is no thread count (``True`` would be 1, an int subclass): ArgumentError naming
    ``num_threads``, as for a float or a string, and the default stays as it was (here 3)."""
    monkeypatch.setattr(_threads, "_default", 3)
    with pytest.raises(ArgumentError, match=r"^num_threads: expected an integer in 1\.\.1024 or None, got "):
        df.set_num_threads(bad)
    assert df.get_num_threads() == 3
    with pytest.raises(ArgumentError, match=r"^num_threads: "):
        _threads.resolve(bad)


def test_the_process_default_is_what_a_none_call_hands_the_core(monkeypatch):
    """After ``set_num_threads(2)`` a call with ``num_threads=None`` hands the core 2 (not None,
    which would let it read the environment); with no default set it hands None."""
    monkeypatch.setattr(_threads, "_default", None)
    df.set_num_threads(2)
    assert _threads.resolve(None) == 2 and df.get_num_threads() == 2
    df.set_num_threads(None)
    assert _threads.resolve(None) is None
    assert _threads.resolve(5) == 5


def test_cli_threads_also_set_torch_intra_op_threads(monkeypatch):
    """``--threads 2`` (:func:`set_cli_threads`) sets the deepfuse default and PyTorch's intra-op
    thread count to 2; ``None`` leaves both as they were."""
    torch = pytest.importorskip("torch")
    before = torch.get_num_threads()
    monkeypatch.setattr(_threads, "_default", None)
    want = 2 if before != 2 else 1
    try:
        _threads.set_cli_threads(want)
        assert torch.get_num_threads() == want and df.get_num_threads() == want
        _threads.set_cli_threads(None)
        assert torch.get_num_threads() == want
    finally:
        torch.set_num_threads(before)
