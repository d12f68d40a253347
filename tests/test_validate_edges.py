"""deepfuse._validate: the shared argument checks behind the library's clear
errors, each pinned on a hand-made input with the answer worked out by hand."""

from __future__ import annotations

import re

import numpy as np
import pytest

import deepfuse as df
from deepfuse._validate import (
    as_index,
    as_int_array,
    check_finite,
    check_int,
    existing_file,
    float_vector,
    short_repr,
    stable_norm,
)
from deepfuse.errors import ArgumentError, DTypeError, NonFiniteError, ShapeError


def test_check_finite_names_the_first_bad_value_in_c_order():
    """Of a (2, 3) array with an infinity at (1, 0) and a NaN at (0, 2), the message names (0, 2):
    the first non-finite value in C order (row 0 comes before row 1), not the last."""
    a = np.zeros((2, 3))
    a[1, 0] = np.inf
    a[0, 2] = np.nan
    with pytest.raises(NonFiniteError, match=r"^x: holds a non-finite value at index \(0, 2\)$"):
        check_finite(a, "x")


def test_float_vector_wants_exactly_shape_n():
    """``float_vector(x, 3, ...)`` takes a (3,) vector only: a (1, 3) or (3, 1) array, which holds
    three numbers too, is a ShapeError naming the argument and the shape; so is a grid centre
    given as one row."""
    assert float_vector([1, 2, 3], 3, "c").tolist() == [1.0, 2.0, 3.0]
    for bad in (np.zeros((1, 3)), np.zeros((3, 1))):
        with pytest.raises(ShapeError, match=re.escape(f"c: expected shape (3,), got {bad.shape}")):
            float_vector(bad, 3, "c")
    with pytest.raises(ShapeError, match=r"VoxelGrid.center: expected shape \(3,\)"):
        df.VoxelGrid(center=[[0.0, 0.0, 0.0]], voxel_size=10.0, resolution=4)


@pytest.mark.parametrize("x", [True, False, np.bool_(True), np.array(True)])
def test_check_int_refuses_every_bool_as_a_wrong_type(x):
    """``True`` is no count: every bool (Python, numpy, a 0-d bool array) is a DTypeError (a
    ``TypeError``), not an ArgumentError (a ``ValueError``), even inside the accepted range."""
    with pytest.raises(DTypeError, match=r"^n: expected an integer in 0\.\.5, got "):
        check_int(x, "n", 0, 5)


def test_short_repr_of_a_long_integer_gives_its_number_of_digits():
    """An integer of more than 400 bits is described by its size, not printed: 10**200 has 665
    bits and int(665 * log10(2)) + 1 = int(200.18) + 1 = 201 digits."""
    assert (10**200).bit_length() == 665
    assert short_repr(10**200) == "an integer of about 201 digits"
    assert short_repr(2**400 - 1) == repr(2**400 - 1)[:115] + "[...]"  # 400 bits, 121 characters: printed


def test_existing_file_refuses_an_empty_path_as_an_argument_error(tmp_path, monkeypatch):
    """An empty path (an unset variable) is an ArgumentError naming the argument, not taken for
    the current folder (``Path("")`` is ``.``) and reported as a MissingInputError "a folder"."""
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ArgumentError, match=r"^path: expected a results file path, got an empty string$"):
        existing_file("", "results file")


def test_as_int_array_takes_the_least_int64_given_as_a_float():
    """-2**63 is an int64 value (the least), exactly representable as a float64: a float array
    holding it is taken; one below the int64 range (-2**64) is refused with ArgumentError."""
    out = as_int_array(np.array([-(2.0**63), 5.0]), "x", minimum=-(2**63))
    assert out.dtype == np.int64 and out.tolist() == [-(2**63), 5]
    with pytest.raises(ArgumentError, match=r"^x: values beyond the int64 range"):
        as_int_array(np.array([-(2.0**64)]), "x", minimum=-(2**63))


def test_stable_norm_of_a_row_with_an_infinity_is_infinity():
    """As ``np.linalg.norm``: a row holding an infinity (and no NaN) has norm inf, one holding a
    NaN has norm NaN; an ordinary row in the same array keeps its exact norm (3-4-5)."""
    x = np.array([[np.inf, 1.0, 0.0], [np.nan, 1.0, 0.0], [3.0, 4.0, 0.0], [0.0, -np.inf, 2.0]])
    n = stable_norm(x)
    assert n[0] == np.inf and np.isnan(n[1]) and n[2] == 5.0 and n[3] == np.inf


@pytest.mark.parametrize("x", [True, False, np.bool_(True)])
def test_as_index_refuses_a_bool(x):
    """A bool is no index (``operator.index(True)`` is 1): DTypeError naming the argument."""
    with pytest.raises(DTypeError, match=r"^frame: expected an integer \(int or numpy integer\), got "):
        as_index(x, "frame")
    assert as_index(np.int16(3), "frame") == 3


def test_check_int_words_the_bound_that_was_given():
    """The default requirement names the bounds given: ``>= low`` with only a lower bound,
    ``<= high`` with only an upper one, ``in low..high`` with both (never a bound of None)."""
    with pytest.raises(ArgumentError, match=r"^n: expected an integer >= 0, got -1$"):
        check_int(-1, "n", 0)
    with pytest.raises(ArgumentError, match=r"^n: expected an integer <= 5, got 9$"):
        check_int(9, "n", None, 5)
    with pytest.raises(ArgumentError, match=r"^n: expected an integer in 1\.\.5, got 0$"):
        check_int(0, "n", 1, 5)
