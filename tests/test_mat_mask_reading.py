"""How ``MatMattes`` reads MATLAB v7.3 masks (Human3.6M): which scale a mask is on, out-of-range
and negative values, the shape of ``Masks`` and of each mask (in ``read`` and in ``size``), and
the file handle kept open within a process but never shared across a fork.

The rules are those of docs/data.md ("TotalCapture reader", the bullet on matte images) and the
docstrings of ``MatMattes``: an integer mask holding only 0 and 1 is a 0/1 mask (foreground 255), other
integer masks must hold values in 0..255 (a negative one included: a FormatError naming the file
and the frame, never wrapped around by a cast to uint8); a float mask whose maximum is at most 1
is on the 0..1 scale (times 255), otherwise on the 0..255 scale (rounded, clipped). Expected
values are hand-computed.
"""

from __future__ import annotations

import os
import sys

import h5py
import numpy as np
import pytest

from deepfuse.data.mattes import MatMattes
from deepfuse.errors import FormatError
from test_h36m import write_v73_masks


def _write_masks(path, masks, dtype, matlab_class=None):
    """``Masks``: a (N, 1) cell array referencing each (H, W) mask stored transposed, as MATLAB
    does; ``MATLAB_class`` the dtype's name unless given."""
    cls = np.dtype(dtype).name.encode() if matlab_class is None else matlab_class
    with h5py.File(path, "w", userblock_size=512) as f:
        cell = f.create_dataset("Masks", shape=(len(masks), 1), dtype=h5py.ref_dtype)
        for k, m in enumerate(masks):
            ds = f.create_dataset(f"#refs#/r{k}", data=np.ascontiguousarray(np.asarray(m, dtype=dtype).T))
            ds.attrs["MATLAB_class"] = np.bytes_(cls)
            cell[k, 0] = ds.ref


# -- scales and ranges ----------------------------------------------------------------------------
def test_an_integer_mask_with_a_2_is_not_a_zero_one_mask(tmp_path):
    """0/1 only: foreground 255; a mask holding a 2 is on the 0..255 scale and kept as it is."""
    p = tmp_path / "u8.mat"
    _write_masks(p, [[[0, 1], [1, 0]], [[0, 1], [2, 0]]], np.uint8)
    src = MatMattes(p)
    assert src[0].tolist() == [[0, 255], [255, 0]]
    assert src[1].tolist() == [[0, 1], [2, 0]]


def test_a_float_mask_with_a_maximum_above_1_is_not_rescaled(tmp_path):
    """Maximum 1.0: 0..1 scale (0.5 * 255 = 127.5 -> 128); maximum 2.0 or 1.6: 0..255 scale,
    only rounded (1.2 -> 1, 1.6 -> 2)."""
    p = tmp_path / "double.mat"
    _write_masks(
        p, [[[0.0, 0.5], [1.0, 0.0]], [[0.0, 1.0], [2.0, 0.0]], [[0.0, 1.2], [1.6, 0.0]]], np.float64, b"double"
    )
    src = MatMattes(p)
    assert src[0].tolist() == [[0, 128], [255, 0]]
    assert src[1].tolist() == [[0, 1], [2, 0]]
    assert src[2].tolist() == [[0, 1], [2, 0]]


def test_float_values_beyond_0_255_are_clipped_not_wrapped(tmp_path):
    """-3, 300, 255, 511 -> 0, 255, 255, 255 (a cast without clipping would give 253, 44, ...)."""
    p = tmp_path / "wide.mat"
    _write_masks(p, [[[-3.0, 300.0], [255.0, 511.0]]], np.float64, b"double")
    assert MatMattes(p)[0].tolist() == [[0, 255], [255, 255]]


def test_integer_values_above_255_are_a_format_error(tmp_path):
    """A uint16 mask with 255 is kept; one with 300 (a cast would read 44) is refused."""
    p = tmp_path / "wide.mat"
    _write_masks(p, [[[0, 2], [255, 0]], [[0, 2], [300, 0]]], np.uint16)
    src = MatMattes(p)
    assert src.read(0).tolist() == [[0, 2], [255, 0]]
    with pytest.raises(FormatError, match=r"wide\.mat.*frame 1.*0\.\.300"):
        src.read(1)


@pytest.mark.parametrize(("values", "span"), [([[-5, 0], [7, 200]], r"-5\.\.200"), ([[-1, 0], [1, 0]], r"-1\.\.1")])
def test_negative_integer_values_are_a_format_error(tmp_path, values, span):
    """A negative value is out of range even when the maximum is 1: -1, 0, 1 is not a 0/1 mask
    (the -1 must not read as foreground 255)."""
    p = tmp_path / "signed.mat"
    _write_masks(p, [values], np.int16)
    with pytest.raises(FormatError, match=rf"signed\.mat.*frame 0.*{span}"):
        MatMattes(p).read(0)


# -- shapes ---------------------------------------------------------------------------------------
def _write_one_reference(path, data):
    """A v7.3-style file whose (1, 1) cell array ``Masks`` references ``data``."""
    with h5py.File(path, "w", userblock_size=512) as f:
        ref = f.create_dataset("#refs#/r0", data=data).ref
        cell = f.create_dataset("Masks", shape=(1, 1), dtype=h5py.ref_dtype)
        cell[0, 0] = ref


@pytest.mark.parametrize("shape", [(2, 3, 4), (5,)])
def test_a_first_mask_that_is_not_2d_is_a_format_error_in_read_and_size(tmp_path, shape):
    """``size`` reads the first mask: one that is not 2-D is a FormatError naming the file there
    too (its docstring: "FormatError when ... the first one does not read"), as in ``read(0)``;
    not a bare ValueError from unpacking its shape."""
    p = tmp_path / "bad.mat"
    _write_one_reference(p, np.zeros(shape, np.uint8))
    with pytest.raises(FormatError, match=r"bad\.mat.*expected a 2-D mask"):
        MatMattes(p).read(0)
    with pytest.raises(FormatError, match=r"bad\.mat.*expected a 2-D mask"):
        _ = MatMattes(p).size


def test_size_is_width_by_height_of_the_first_mask(tmp_path):
    """A stored (W, H) = (3, 2) array is a 2 x 3 (H x W) mask: size (W, H) = (3, 2)."""
    p = tmp_path / "m.mat"
    _write_masks(p, [np.zeros((2, 3))], np.uint8)
    src = MatMattes(p)
    assert src.size == (3, 2) and src.read(0).shape == (2, 3)


def test_a_cell_array_of_references_with_three_dimensions_is_refused(tmp_path):
    """``Masks`` must be an (N, 1) or (1, N) cell array: a (2, 1, 2) one is a FormatError naming
    the file and the shape, not four frames read in some order."""
    p = tmp_path / "cube.mat"
    with h5py.File(p, "w", userblock_size=512) as f:
        refs = [f.create_dataset(f"#refs#/r{k}", data=np.zeros((3, 2), np.uint8)).ref for k in range(4)]
        cell = f.create_dataset("Masks", shape=(2, 1, 2), dtype=h5py.ref_dtype)
        for k, r in enumerate(refs):
            cell[k // 2, 0, k % 2] = r
    with pytest.raises(FormatError, match=r"cube\.mat.*\(N, 1\) cell array.*\(2, 1, 2\)"):
        MatMattes(p)


# -- the file handle ------------------------------------------------------------------------------
def _one_hot_masks():
    out = []
    for k in range(3):
        m = np.zeros((2, 3), np.uint8)
        m[1, k] = 1
        out.append(m)
    return out


@pytest.mark.skipif(not hasattr(os, "fork") or sys.platform == "darwin", reason="needs fork")
def test_reads_reuse_the_open_file_and_a_forked_child_opens_its_own(tmp_path):
    """(docs of ``MatMattes``) "The HDF5 file stays open between reads; it is reopened after
    pickling and after a fork": reads in one process reuse the handle; a forked child reading
    the same source opens its own, reads the right mask, and leaves the parent's handle working."""
    p = tmp_path / "m.mat"
    masks = _one_hot_masks()
    write_v73_masks(p, masks)
    src = MatMattes(p)
    assert src.read(0).tolist() == (masks[0] * 255).tolist()
    handle = src._handle
    assert handle is not None
    assert src.read(1).tolist() == (masks[1] * 255).tolist()
    assert src._handle is handle
    pid = os.fork()
    if pid == 0:  # child: must not touch the parent's handle
        try:
            ok = src.read(2).tolist() == (masks[2] * 255).tolist() and src._handle is not handle
        except BaseException:
            ok = False
        os._exit(0 if ok else 1)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0
    assert src.read(2).tolist() == (masks[2] * 255).tolist()
    assert src._handle is handle
