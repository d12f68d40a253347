"""Exception hierarchy of deepfuse.

Every error the library raises on bad input is a subclass of :class:`DeepfuseError` and also of
the matching builtin (``ValueError`` or ``TypeError``), so ``except ValueError`` keeps working.
A lookup by an unknown name (a method, joint set or metric that a result table does not hold, a
sequence or camera a dataset does not have) raises :class:`UnknownKeyError`, which is also a
``KeyError``; a frame number outside a sequence, matte source or dataset raises
:class:`FrameIndexError`, also an ``IndexError``. An output path that this file system does not
take (a folder where a file is wanted, a file where a folder is wanted, a place that cannot be
written) raises :class:`OutputPathError`, an :class:`ArgumentError` that is also
an ``OSError``: the command line exits 1 for it (the command failed), 2 only for an argument that
is wrong on any machine (:func:`deepfuse.cli.exit_status`).
The Rust core raises these same classes (looked up here by name), so a caller never sees a raw
Rust error or a panic: an output too large for memory raises :class:`AllocationError` (a
``MemoryError``), a panic inside the core :class:`InternalError` (a ``RuntimeError``), and Ctrl-C
during a long kernel call the usual ``KeyboardInterrupt``.
"""

from __future__ import annotations

__all__ = [
    "DeepfuseError",
    "ShapeError",
    "DTypeError",
    "NonFiniteError",
    "QuaternionError",
    "CameraError",
    "GridError",
    "ArgumentError",
    "FormatError",
    "EmptySelectionError",
    "MissingInputError",
    "OutputPathError",
    "UnknownKeyError",
    "FrameIndexError",
    "AllocationError",
    "InternalError",
]


class DeepfuseError(Exception):
    """Base class of every error raised by deepfuse on bad input.

    An error raised by the Rust core (``deepfuse._ext``) carries what it is about as data, so
    that code never has to parse its message:

    * ``argument`` (``str`` or ``None``): the name of the offending argument as the core calls
      it (``"q"``, ``"cameras[2]"``, ``"num_threads"``); ``None`` for an error about no argument
      (an allocation, the thread pool, a panic);
    * ``row`` (``int`` or ``None``): the row at fault of the flat ``(n, k)`` array the core was
      given (the zero quaternion ``q[7]``, the matrix ``m[3]`` that is no rotation);
    * ``flat_index`` (``int`` or ``None``): for a :class:`NonFiniteError`, the index of the NaN
      or infinity in that argument's data, flattened in C order;
    * ``detail`` (``str``): the message without the argument and row it starts with
      (``"is a zero quaternion"`` of ``"q[7]: is a zero quaternion"``).

    The public wrappers turn ``row`` and ``flat_index`` into an index into the caller's array
    for their messages (:mod:`deepfuse.quat` names ``q[1, 3]``) and keep the attributes. Errors
    raised by the Python layer itself do not have them; use ``getattr(exc, "row", None)``.
    """


class ShapeError(DeepfuseError, ValueError):
    """An array has the wrong number of dimensions or the wrong size along one."""


class DTypeError(DeepfuseError, TypeError):
    """An array has a dtype that cannot be used (complex, object, string, ...)."""


class NonFiniteError(DeepfuseError, ValueError):
    """An array that must be finite holds NaN or infinity."""


class QuaternionError(DeepfuseError, ValueError):
    """A quaternion is zero, non-finite or (where a unit quaternion is required) not unit norm."""


class CameraError(DeepfuseError, ValueError):
    """A camera is unusable: singular intrinsics, a non-rotation R, an unknown distortion model or
    coefficients given to the model "none"."""


class GridError(DeepfuseError, ValueError):
    """A voxel grid is invalid: non-positive resolution or voxel size, non-finite centre."""


class ArgumentError(DeepfuseError, ValueError):
    """Any other invalid argument value (negative radius, bad threshold, bad thread count...)."""


class FormatError(DeepfuseError, ValueError):
    """A dataset file is malformed. The message names the file and, where known, the line."""

    def __init__(self, message: str, path: object | None = None, line: int | None = None):
        where = ""
        if path is not None:
            where = f"{path}"
            if line is not None:
                where += f":{line}"
            where += ": "
        super().__init__(where + message)
        self.path = path
        self.line = line


class EmptySelectionError(DeepfuseError, ValueError):
    """The selection (split, subjects, sequences, stride, max frames) leaves no frame of the
    data, or fewer than the step needs: every value is valid, the data do not hold what they
    select. A ``ValueError``, not an :class:`ArgumentError`, so the command line exits 1 (the
    command failed), not 2 (a bad option value)."""


class MissingInputError(DeepfuseError, FileNotFoundError):
    """An input file or folder named by an argument does not exist (or is not the kind of
    entry the argument names). Also a ``FileNotFoundError``; the command line exits 1."""


class OutputPathError(ArgumentError, OSError):
    """An output file or folder named by an argument cannot be used: a folder where a file is
    wanted, a file where a folder is wanted (the path itself or one of its parents), a place where
    no file can be made (permission denied, a read-only file system), a device, FIFO or socket
    (a file is written beside the path and renamed onto it, which would replace it), or a
    non-empty folder that the command may not write into. Raised before anything is written;
    the message names the argument and the path.

    An :class:`ArgumentError` (so ``except ArgumentError`` and ``except ValueError`` keep catching
    it) and an ``OSError``: the value is fine on another machine, this file system does not take
    it, so the command line exits 1 (the command failed), not 2 (a bad option value), as for a
    missing input file (:func:`deepfuse.cli.exit_status`)."""


class UnknownKeyError(DeepfuseError, KeyError):
    """A lookup by a key that does not exist (an unknown method, joint set, metric, breakdown or
    group of a result table; a sequence, camera or sequence report a dataset or doctor report
    does not have). The message names what was looked up and, for a result table, lists the keys
    that do exist.

    Also a ``KeyError``, so ``except KeyError`` keeps working; unlike a plain ``KeyError`` its
    ``str()`` is the message itself, not the message in quotes.
    """

    def __str__(self) -> str:
        return str(self.args[0]) if len(self.args) == 1 else super().__str__()


class FrameIndexError(DeepfuseError, IndexError):
    """A frame number (or start frame) outside the frames a sequence, matte source or dataset
    holds. The message names the source and the valid range (``frame 12 out of range [0, 10)``).

    Also an ``IndexError``, so ``except IndexError`` and iteration by ``__getitem__`` until an
    ``IndexError`` keep working.
    """


class AllocationError(DeepfuseError, MemoryError):
    """An output buffer does not fit in memory. The message gives the requested size in bytes
    (and the memory available, where the system reports it)."""


class InternalError(DeepfuseError, RuntimeError):
    """The Rust core failed in a way valid or invalid input never should (a panic: a bug in
    deepfuse), or its worker threads could not be started."""


def one_line(exc: BaseException) -> str:
    """An exception's message on one line (whitespace runs folded), or its type name if empty:
    what the command-line tools print after ``error:``. A plain ``OSError`` reads ``FILE: what``
    (without ``[Errno N]``)."""
    if isinstance(exc, OSError) and not isinstance(exc, DeepfuseError) and exc.strerror and exc.filename:
        return f"{exc.filename}: {exc.strerror}"
    return " ".join(str(exc).split()) or type(exc).__name__
