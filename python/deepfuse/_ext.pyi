"""Type stubs of the Rust extension (private: use the documented wrappers in deepfuse).

The exceptions of the checks these functions run themselves, every one a class of
:mod:`deepfuse.errors` (ShapeError, NonFiniteError, QuaternionError, CameraError, GridError,
ArgumentError, AllocationError, InternalError), carry the attributes ``argument``, ``row``,
``flat_index`` and ``detail`` (see :class:`deepfuse.errors.DeepfuseError`). Two kinds raised
before or around those checks do not: the errors of pyo3's conversion of the arguments
(``TypeError`` for an argument of the wrong type or dtype, ``OverflowError`` for an integer
outside its type, such as a threshold of 256 or ``num_threads=-1``) and the
``KeyboardInterrupt`` of Ctrl-C during a kernel."""

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

__all__ = [
    "mcv_batch",
    "mcv_packed_batch",
    "pvh",
    "bone_cylinders",
    "project_points",
    "quat_multiply",
    "quat_conjugate",
    "quat_normalize",
    "quat_rotate",
    "quat_to_matrix",
    "quat_from_matrix",
    "default_num_threads",
    "supported_kernels",
    "selected_kernel",
    "_panic_for_tests",
    "__version__",
]

__version__: str

def mcv_batch(
    mattes: Sequence[npt.NDArray[np.uint8]],
    thresholds: Sequence[int],
    cameras: npt.NDArray[np.float64],
    grids: npt.NDArray[np.float64],
    num_threads: int | None = None,
    method: str | None = None,
) -> npt.NDArray[np.uint8]:
    """N*K (H, W) uint8 mattes (frame-major), (K, 25) cameras, (N, 6) grids -> (N, K, R, R, R) uint8.
    method: "culled" (default) or "plain" (the reference kernel); bit-identical."""

def mcv_packed_batch(
    bits: Sequence[npt.NDArray[np.uint8]],
    crops: npt.NDArray[np.int64],
    cameras: npt.NDArray[np.float64],
    grids: npt.NDArray[np.float64],
    num_threads: int | None = None,
) -> npt.NDArray[np.uint8]:
    """N*K packed mattes (frame-major): (h, ceil(w/8)) uint8 bits and (N*K, 6) int64 crops
    [x0, y0, w, h, width, height]; (K, 25) cameras, (N, 6) grids -> (N, K, R, R, R) uint8 (culled)."""

def pvh(
    mattes: Sequence[npt.NDArray[np.float32]],
    cameras: npt.NDArray[np.float64],
    grid: npt.NDArray[np.float64],
    num_threads: int | None = None,
    method: str | None = None,
) -> npt.NDArray[np.float32]:
    """K (H, W) float32 mattes in [0, 1], (K, 25) cameras, (6,) grid -> (R, R, R) float32.
    method: "culled" (default) or "plain"; bit-identical."""

def bone_cylinders(
    starts: npt.NDArray[np.float64],
    directions: npt.NDArray[np.float64],
    grid: npt.NDArray[np.float64],
    radius: float,
    max_length: float | None = None,
    num_threads: int | None = None,
) -> npt.NDArray[np.uint8]:
    """(M, 3) starts and directions (mm), (6,) grid -> (M, R, R, R) uint8."""

def project_points(
    camera: npt.NDArray[np.float64], points: npt.NDArray[np.float64], num_threads: int | None = None
) -> npt.NDArray[np.float64]:
    """(25,) camera, (N, 3) world mm -> (N, 2) pixel (u, v); NaN behind the camera."""

def quat_multiply(
    a: npt.NDArray[np.float64], b: npt.NDArray[np.float64], num_threads: int | None = None
) -> npt.NDArray[np.float64]: ...
def quat_conjugate(q: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]: ...
def quat_normalize(q: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]: ...
def quat_rotate(
    q: npt.NDArray[np.float64], v: npt.NDArray[np.float64], num_threads: int | None = None
) -> npt.NDArray[np.float64]: ...
def quat_to_matrix(q: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]: ...
def quat_from_matrix(m: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]: ...
def default_num_threads() -> int:
    """Worker count of a call with num_threads=None (DEEPFUSE_NUM_THREADS, else the cores)."""

def supported_kernels() -> list[str]:
    """Kernel variants this CPU runs, narrowest first: "baseline", then "avx2", "avx512"."""

def selected_kernel() -> str:
    """The variant a call made now runs (DEEPFUSE_KERNEL, else the widest supported)."""

def _panic_for_tests(num_threads: int | None = None) -> None:
    """Panic inside the pool; raises deepfuse.errors.InternalError (for the tests)."""
