"""deepfuse.quat: errors of :func:`deepfuse.quat.from_matrix` name the bad matrix
by its index in the caller's array."""

from __future__ import annotations

import numpy as np
import pytest

from deepfuse import quat
from deepfuse.errors import ArgumentError, NonFiniteError


def test_from_matrix_names_the_bad_matrix_of_a_stack_by_its_index():
    """Of four matrices, identities but for a reflection ``diag(1, 1, -1)`` at index 3 (orthogonal,
    ``|M M^T - I| = 0``, det -1), the error names ``m[3]`` (row 3 of the (4,) stack; not an index
    within a row of three); a NaN at ``m[2, 0, 0]`` names ``m[2]`` and its element [0, 0]."""
    m = np.tile(np.eye(3), (4, 1, 1))
    m[3] = np.diag([1.0, 1.0, -1.0])
    with pytest.raises(ArgumentError, match=r"^m\[3\]: is not a rotation matrix .*det = -1\.0+\)$"):
        quat.from_matrix(m)
    m = np.tile(np.eye(3), (2, 2, 1, 1))
    m[1, 1] = np.diag([-1.0, 1.0, 1.0])
    with pytest.raises(ArgumentError, match=r"^m\[1, 1\]: is not a rotation matrix"):
        quat.from_matrix(m)
    m = np.tile(np.eye(3), (4, 1, 1))
    m[2, 0, 0] = np.nan
    with pytest.raises(NonFiniteError, match=r"^m\[2\]: holds a non-finite value \(element \[0, 0\] is nan\)$"):
        quat.from_matrix(m)
