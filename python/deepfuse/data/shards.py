"""Training-ready shards written by ``deepfuse convert`` and the dataset that reads them.

Layout of an output folder::

    OUT/manifest.json            the only index: config + one entry per *complete* shard
    OUT/S1_acting1_0000.h5       one HDF5 file per sequence part (frames_per_shard frames)
    OUT/.S1_acting1_0001.h5.tmp-host-pid-xxxx.tmp   a shard being written (never listed, never read)

Shards keep the *mattes*, not volumes (format version 2): per frame and camera the matte
thresholded, cropped to its silhouette's bounding box plus a margin and bit-packed
(:class:`deepfuse.packed.PackedMatte`), each crop deflate-compressed on its own. Volumes are
made from them on demand (:func:`voxelize_packed`) on any grid, so the grid, the yaw and the
centre are choices of whoever reads the shards. A shard is an HDF5 file with one row per frame
(``n`` frames, ``K`` cameras, ``J`` joints, ``B`` IMU bones):

==================  ====================  ====================================================
dataset             shape, dtype          meaning
==================  ====================  ====================================================
``matte_bits``      (L,) u1               every (frame, camera) crop's packed bits, compressed
                                          (attribute ``matte_codec``: ``"zlib"`` or ``"none"``),
                                          concatenated frame-major, camera-minor
``matte_offset``    (n, K) i8             where the crop's bytes start in ``matte_bits``
``matte_nbytes``    (n, K) i4             how many bytes it has (0 for an absent camera)
``matte_crop``      (n, K, 4) i4          ``x0, y0, w, h`` of the crop in image pixels
                                          (``w = h = 0``: no foreground pixel, or absent)
``camera_present``  (n, K) bool           False where the camera has no matte for the frame
                                          (an absent channel, never a silent empty matte;
                                          Human3.6M S11 "Directions" has no camera 54138969)
``bone_quats``      (n, B, 4) f8          IMU global bone orientations, w-first (if B > 0;
                                          Human3.6M has no IMU: B = 0)
``joints``          (n, J, 3) f8          ground-truth joints, canonical world mm (J = 21
                                          TotalCapture, 17 Human3.6M)
``joints_raw``      (n, 32, 3) f8         Human3.6M only: all 32 joints of the pose files, mm
``joint_quats``     (n, J, 4) f8          ground-truth joint orientations (only if present)
``center``          (n, 3) f8             hull centre (test-time grid centre), world mm
``frame``           (n,) i8               frame index in the aligned sequence (0-based)
``partial``         (n,) bool             some GT joint projects outside some present camera
``joint_visible``   (n, K, J) bool        joint j projects inside camera k's image
``center_ok``       (n,) bool             False where the hull was empty and a fallback used
``center_voxels``   (n,) i4               voxels of the hull the centre came from
==================  ====================  ====================================================

The crop bytes of camera k in frame i are ``matte_bits[o : o + m]`` with ``o = matte_offset[i, k]``
and ``m = matte_nbytes[i, k]``; inflated they are the ``(h, ceil(w / 8))`` rows of
:class:`~deepfuse.packed.PackedMatte` (bit layout in :mod:`deepfuse.packed`); the full image
size is the camera's ``image_size`` in the config. ``matte_bits`` is chunked and resizable;
every other array is stored contiguous and uncompressed (direct per-row reads). The file's
attributes hold the subject, sequence, part, split, seen flag, the matte threshold, margin and
codec, cameras and the config hash.

The checksum of a shard (:func:`shard_checksum`) is a sha256 over, for each array in name
order, its name, dtype, shape and the sha256 of its C-order bytes, then the canonical JSON of
the attributes (except ``sha256`` itself). It depends only on the stored values, so two
conversions of the same data give the same checksum whatever the HDF5 library wrote around it.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import logging
import mmap
import os
import time
import zlib
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._atomic import atomic_write_json, file_lock, fsync_dir, is_disk_full, temp_name
from .._validate import as_index as _as_index
from .._validate import short_repr
from ..errors import ArgumentError, DeepfuseError, DTypeError, FormatError, FrameIndexError, ShapeError
from ..geometry import Camera, VoxelGrid
from ..packed import PackedMatte, unpack_matte
from ..sample import DATASETS, Sample

log = logging.getLogger(__name__)

__all__ = [
    "open_split",
    "shard_keys",
    "split_indices",
    "sequence_lengths",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "MANIFEST_NAME",
    "ShardDataset",
    "ShardInfo",
    "ShardWriter",
    "ThresholdMismatchError",
    "shard_checksum",
    "read_shard_attrs",
    "read_manifest",
    "update_manifest",
    "canonical_json",
    "voxelize_packed",
    "ShardWriteError",
]

#: The ``format`` entry of a shard folder's manifest.
FORMAT_NAME = "deepfuse-shards"
#: 2: packed mattes (volumes made on demand); 1 (precomputed volumes) is no longer read.
FORMAT_VERSION = 2
#: File name of the manifest in a shard folder.
MANIFEST_NAME = "manifest.json"
SHARD_SUFFIX = ".h5"
#: bytes of ``matte_bits`` read at a time when checksumming
_HASH_BYTES = 1 << 24
#: chunk of the resizable ``matte_bits`` dataset (bytes)
_BITS_CHUNK = 1 << 15
#: matte codecs: how each crop's packed bits are stored
MATTE_CODECS = ("zlib", "none")


def canonical_json(obj: Any) -> str:
    """Deterministic JSON (sorted keys, no spaces) used for hashing."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=True)


class ShardWriteError(DeepfuseError, OSError):
    """A shard or the manifest could not be written (disk full, read-only folder, ...). The
    message names the file; ``errno`` is the operating system's, ``filename`` the file."""

    def __init__(self, message: str, code: int | None = None, filename: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.errno = code
        self.filename = filename

    def __str__(self) -> str:
        return self.message


def write_error(path: Path, exc: BaseException, what: str = "cannot write") -> ShardWriteError:
    """A :class:`ShardWriteError` naming ``path`` that says plainly when the disk is full."""
    code = getattr(exc, "errno", None)
    if is_disk_full(exc):
        reason = "no space left on the device (disk full, quota or file size limit reached)"
        code = code or errno.ENOSPC
    else:
        reason = getattr(exc, "strerror", None) or f"{type(exc).__name__}: {exc}"
    return ShardWriteError(f"{path}: {what}: {reason}", code, str(path))


# --- manifest -----------------------------------------------------------------------------
def read_manifest(folder: str | os.PathLike) -> dict | None:
    """The manifest of an output folder, or None if there is none. FormatError if unreadable."""
    p = Path(folder) / MANIFEST_NAME
    if not p.is_file():
        return None
    try:
        with open(p, encoding="utf-8") as f:
            m = json.load(f)
    except (OSError, ValueError) as exc:
        raise FormatError(f"cannot read the shard manifest ({exc})", p) from exc
    if not isinstance(m, dict) or m.get("format") != FORMAT_NAME:
        raise FormatError(
            f"not a {FORMAT_NAME} manifest (format={m.get('format') if isinstance(m, dict) else None!r})", p
        )
    if int(m.get("version", 0)) > FORMAT_VERSION:
        raise FormatError(
            f"manifest version {m.get('version')} is newer than this deepfuse reads ({FORMAT_VERSION})", p
        )
    m.setdefault("shards", {})
    return m


#: lock file of the manifest's read-modify-write (several processes may share OUT)
MANIFEST_LOCK = ".manifest.lock"


def update_manifest(folder: str | os.PathLike, update: Any, *, replace_unreadable: bool = False) -> dict:
    """Read-modify-write the manifest under an exclusive lock on ``folder/.manifest.lock``:
    ``update(manifest_or_None) -> manifest``. The new manifest is written atomically and
    durably and returned. ShardWriteError naming the file if it cannot be written; FormatError if
    the existing manifest is unreadable (corrupt, empty, not a manifest), unless
    ``replace_unreadable``: then it counts as absent (a warning names it) and is replaced."""
    folder = Path(folder)
    target = folder / MANIFEST_NAME
    try:
        with file_lock(folder / MANIFEST_LOCK):
            try:
                old = read_manifest(folder)
            except FormatError as exc:
                if not replace_unreadable:
                    raise
                log.warning("%s; replacing it", exc)
                old = None
            m = update(old)
            m["updated"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
            atomic_write_json(target, m, indent=1, sort_keys=True)
    except DeepfuseError:
        raise
    except OSError as exc:
        raise write_error(target, exc) from exc
    return m


# --- writing ------------------------------------------------------------------------------
def _array_specs(
    n: int, k: int, *, num_joints: int, num_bones: int, with_joint_quats: bool, num_joints_raw: int = 0
) -> OrderedDict[str, tuple[tuple[int, ...], np.dtype]]:
    """The per-frame arrays of a shard (``matte_bits`` is not one: it is ragged)."""
    specs: OrderedDict[str, tuple[tuple[int, ...], np.dtype]] = OrderedDict()
    specs["matte_offset"] = ((n, k), np.dtype(np.int64))
    specs["matte_nbytes"] = ((n, k), np.dtype(np.int32))
    specs["matte_crop"] = ((n, k, 4), np.dtype(np.int32))
    specs["camera_present"] = ((n, k), np.dtype(np.bool_))
    if num_bones:
        specs["bone_quats"] = ((n, num_bones, 4), np.dtype(np.float64))
    specs["joints"] = ((n, num_joints, 3), np.dtype(np.float64))
    if num_joints_raw:
        specs["joints_raw"] = ((n, num_joints_raw, 3), np.dtype(np.float64))
    if with_joint_quats:
        specs["joint_quats"] = ((n, num_joints, 4), np.dtype(np.float64))
    specs["center"] = ((n, 3), np.dtype(np.float64))
    specs["frame"] = ((n,), np.dtype(np.int64))
    specs["partial"] = ((n,), np.dtype(np.bool_))
    specs["joint_visible"] = ((n, k, num_joints), np.dtype(np.bool_))
    specs["center_ok"] = ((n,), np.dtype(np.bool_))
    specs["center_voxels"] = ((n,), np.dtype(np.int32))
    return specs


#: the arrays ShardWriter.write derives from its ``mattes`` argument
_MATTE_ARRAYS = ("matte_offset", "matte_nbytes", "matte_crop", "camera_present")


def _combine(digests: dict[str, tuple[str, tuple[int, ...], bytes]], attrs: dict) -> str:
    h = hashlib.sha256()
    h.update(f"{FORMAT_NAME} v{FORMAT_VERSION}\n".encode())
    for name in sorted(digests):
        dt, shape, d = digests[name]
        h.update(f"{name}|{dt}|{','.join(map(str, shape))}\n".encode())
        h.update(d)
    a = {k: v for k, v in attrs.items() if k != "sha256"}
    h.update(b"attrs\n" + canonical_json(a).encode())
    return h.hexdigest()


def encode_mattes(
    mattes: Sequence[Sequence[PackedMatte | None]], k: int, codec: str = "zlib", level: int = 1
) -> tuple[list[bytes], np.ndarray, np.ndarray, np.ndarray]:
    """The stored form of a block of frames' packed mattes.

    mattes : per frame, K :class:`~deepfuse.packed.PackedMatte` (None for an absent camera).
    Returns (blobs in frame-major, camera-minor order; (b, K) int32 byte counts; (b, K, 4) int32
    crops ``x0, y0, w, h``; (b, K) bool presence). ArgumentError for a wrong camera count.
    """
    if codec not in MATTE_CODECS:
        raise ArgumentError(f"codec: expected one of {MATTE_CODECS}, got {codec!r}")
    b = len(mattes)
    nbytes = np.zeros((b, k), np.int32)
    crop = np.zeros((b, k, 4), np.int32)
    present = np.zeros((b, k), np.bool_)
    blobs: list[bytes] = []
    for i, frame in enumerate(mattes):
        if len(frame) != k:
            raise ArgumentError(f"mattes: frame {i} has {len(frame)} cameras, the shard has {k}")
        for c, p in enumerate(frame):
            if p is None:
                continue
            if not isinstance(p, PackedMatte):
                raise ArgumentError(
                    f"mattes: frame {i} camera {c}: expected a PackedMatte or None, got {type(p).__name__}"
                )
            raw = p.bits.tobytes() if p.w and p.h else b""
            blob = zlib.compress(raw, level) if codec == "zlib" and raw else raw
            blobs.append(blob)
            nbytes[i, c] = len(blob)
            crop[i, c] = (p.x0, p.y0, p.w, p.h)
            present[i, c] = True
    return blobs, nbytes, crop, present


class _GuardedFile:
    """The file object a shard is written through (h5py's ``fileobj`` driver): it never lets a
    failed write reach the HDF5 library.

    HDF5 cannot recover from a write that fails while it closes a file (on a full disk the
    process crashes with a segmentation fault), so the first failing write (disk full, quota,
    file size limit, I/O error) is recorded in :attr:`error` and it and every later write are
    kept in memory instead, where later reads find them. The library sees a healthy file, the
    writer stops after the current block and :meth:`ShardWriter.commit` / ``abort`` delete the
    temporary file and raise the recorded error naming the shard.
    """

    def __init__(self, path: Path) -> None:
        self._f = open(path, "x+b", buffering=0)  # noqa: SIM115 - closed in close()
        self._pos = 0
        self._size = 0
        self._spill: list[tuple[int, bytes]] = []  # (offset, data) written after the failure
        self.error: BaseException | None = None

    def seek(self, offset: int, whence: int = 0) -> int:
        self._pos = offset if whence == 0 else self._pos + offset if whence == 1 else self._size + offset
        return self._pos

    def tell(self) -> int:
        return self._pos

    def write(self, data: Any) -> int:
        b = bytes(data)
        if self.error is None:
            try:
                view, pos = memoryview(b), self._pos
                while view:
                    k = os.pwrite(self._f.fileno(), view, pos)
                    if k <= 0:
                        raise OSError(errno.EIO, "short write")
                    view, pos = view[k:], pos + k
            except OSError as exc:
                self.error = exc
        if self.error is not None:
            self._spill.append((self._pos, b))
        self._pos += len(b)
        self._size = max(self._size, self._pos)
        return len(b)

    def readinto(self, buf: Any) -> int:
        n = len(buf)
        got = os.pread(self._f.fileno(), n, self._pos)
        out = bytearray(got.ljust(n, b"\0"))
        for off, data in self._spill:  # later writes win
            lo, hi = max(off, self._pos), min(off + len(data), self._pos + n)
            if lo < hi:
                out[lo - self._pos : hi - self._pos] = data[lo - off : hi - off]
        buf[:n] = out
        self._pos += n
        return n

    def read(self, n: int = -1) -> bytes:
        n = max(0, self._size - self._pos) if n is None or n < 0 else n
        buf = bytearray(n)
        self.readinto(buf)
        return bytes(buf)

    def truncate(self, size: int | None = None) -> int:
        size = self._pos if size is None else int(size)
        if self.error is None:
            try:
                os.ftruncate(self._f.fileno(), size)
            except OSError as exc:
                self.error = exc
        self._size = size
        return size

    def flush(self) -> None:
        pass

    def sync(self) -> None:
        """fsync the data written so far (records a failure like a failed write)."""
        if self.error is None:
            try:
                os.fsync(self._f.fileno())
            except OSError as exc:
                self.error = exc

    def close(self) -> None:
        self._spill = []
        self._f.close()


class ShardWriter:
    """Writes one shard to a hidden temporary file, row block by row block, hashing as it goes;
    :meth:`commit` renames it into place atomically. Use as a context manager: leaving the block
    without :meth:`commit` (an exception, Ctrl-C) deletes the temporary file.

    final : the shard's path; n : frames; k : cameras; attrs : JSON-serialisable attributes
    (the writer adds ``matte_codec``); num_joints, num_bones : J and B (B = 0: no IMU);
    codec : ``"zlib"`` (deflate level ``level`` in 0..9) or ``"none"`` for the matte crops;
    num_joints_raw : rows of ``joints_raw`` (0: no such array; Human3.6M stores its 32).

    A failing write (disk full, read-only folder) raises :class:`ShardWriteError` naming the
    final file; the temporary file is removed and nothing appears under the final name.
    """

    def __init__(
        self,
        final: str | os.PathLike,
        n: int,
        k: int,
        attrs: dict,
        *,
        num_joints: int = 21,
        num_bones: int = 13,
        with_joint_quats: bool = True,
        codec: str = "zlib",
        level: int = 1,
        num_joints_raw: int = 0,
    ) -> None:
        self.codec, self.level = _codec_options(codec, level)
        self.final = Path(final)
        self.tmp = temp_name(self.final)
        self.n, self.k = int(n), int(k)
        self.attrs = dict(attrs, matte_codec=self.codec)
        self.specs = _array_specs(self.n, self.k, num_joints=int(num_joints), num_bones=int(num_bones),
                                  with_joint_quats=with_joint_quats, num_joints_raw=int(num_joints_raw))  # fmt: skip
        self._row = 0
        self._nbits = 0
        self._committed = False
        self._hash = {name: hashlib.sha256() for name in (*self.specs, "matte_bits")}
        self._f: Any = None
        self._io: _GuardedFile | None = None
        self._ds: dict[str, Any] = {}
        try:
            self._create()
        except BaseException as exc:
            self.abort()
            if isinstance(exc, (OSError, RuntimeError)):
                raise write_error(self.final, exc, "cannot create shard") from exc
            raise

    def _create(self) -> None:
        import h5py

        self.tmp.parent.mkdir(parents=True, exist_ok=True)
        self._io = _GuardedFile(self.tmp)
        self._f = h5py.File(self._io, "w", track_order=True)
        self._ds["matte_bits"] = self._f.create_dataset(
            "matte_bits", shape=(0,), maxshape=(None,), dtype=np.uint8, chunks=(_BITS_CHUNK,)
        )
        for name, (shape, dt) in self.specs.items():
            self._ds[name] = self._f.create_dataset(name, shape=shape, dtype=dt)

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, exc_type: Any, *exc: Any) -> None:
        if not self._committed:
            self.abort()

    @property
    def rows_written(self) -> int:
        """Rows (frames) written so far by :meth:`write`, 0..``n``; :meth:`commit` needs all ``n``."""
        return self._row

    def _check_block(self, arrays: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], int]:
        if set(arrays) != set(self.specs):
            missing = sorted(set(self.specs) - set(arrays) - set(_MATTE_ARRAYS))
            extra = sorted(set(arrays) - set(self.specs))
            raise ArgumentError(f"ShardWriter.write: missing arrays {missing}, unexpected {extra}")
        b = None
        conv = {}
        for name, (shape, dt) in self.specs.items():
            a = np.ascontiguousarray(arrays[name], dtype=dt)
            if a.shape[1:] != shape[1:]:
                raise ArgumentError(f"ShardWriter.write: {name} rows have shape {a.shape[1:]}, expected {shape[1:]}")
            if b is None:
                b = a.shape[0]
            elif a.shape[0] != b:
                raise ArgumentError(f"ShardWriter.write: {name} has {a.shape[0]} rows, expected {b}")
            conv[name] = a
        assert b is not None
        if self._row + b > self.n:
            raise ArgumentError(f"ShardWriter.write: {self._row + b} rows exceed the shard's {self.n}")
        return conv, b

    def write(self, mattes: Sequence[Sequence[PackedMatte | None]], **arrays: np.ndarray) -> None:
        """Write the next block of rows.

        mattes : per frame of the block, K :class:`~deepfuse.packed.PackedMatte` (None: the
        camera has no matte for that frame). arrays : every other per-frame array of the shard
        (module docstring), all with ``len(mattes)`` rows.
        """
        if self._f is None:
            raise ArgumentError(f"ShardWriter.write: {self.final} is already committed or aborted")
        blobs, nbytes, crop, present = encode_mattes(mattes, self.k, self.codec, self.level)
        offset = self._nbits + np.concatenate([[0], np.cumsum(nbytes.ravel(), dtype=np.int64)[:-1]])
        arrays = dict(arrays, matte_offset=offset.reshape(nbytes.shape), matte_nbytes=nbytes, matte_crop=crop,
                      camera_present=present)  # fmt: skip
        conv, b = self._check_block(arrays)
        data = np.frombuffer(b"".join(blobs), dtype=np.uint8)
        try:
            if data.size:
                ds = self._ds["matte_bits"]
                ds.resize((self._nbits + data.size,))
                ds[self._nbits :] = data
            for name, a in conv.items():
                self._ds[name][self._row : self._row + b] = a
        except (OSError, RuntimeError) as exc:  # h5py reports failed writes as either
            self.abort()
            raise write_error(self.final, exc) from exc
        self._raise_io_error()
        self._hash["matte_bits"].update(data.tobytes())
        for name, a in conv.items():
            self._hash[name].update(a.tobytes())
        self._row += b
        self._nbits += int(data.size)

    def _raise_io_error(self) -> None:
        """Abort and raise if a write to the temporary file has failed (see _GuardedFile)."""
        exc = self._io.error if self._io is not None else None
        if exc is not None:
            self.abort()
            raise write_error(self.final, exc) from exc

    def commit(self) -> tuple[str, int]:
        """Finish: write attributes, close, fsync, rename into place. Returns (sha256, bytes).

        The HDF5 file is closed exactly once, and every write failure (a full disk included)
        removes the temporary file and raises ShardWriteError naming the shard."""
        if self._row != self.n:
            raise ArgumentError(f"ShardWriter.commit: {self._row} of {self.n} rows written")
        if self._f is None or self._io is None:
            raise ArgumentError(f"ShardWriter.commit: {self.final} is already committed or aborted")
        digests = {name: (dt.str, shape, self._hash[name].digest()) for name, (shape, dt) in self.specs.items()}
        digests["matte_bits"] = (np.dtype(np.uint8).str, (self._nbits,), self._hash["matte_bits"].digest())
        sha = _combine(digests, self.attrs)
        f, self._f = self._f, None
        self._ds = {}
        try:
            try:
                for key, val in self.attrs.items():
                    f.attrs[key] = canonical_json(val)
                f.attrs["sha256"] = canonical_json(sha)
            finally:
                f.close()  # once: h5py must never see this handle again
            self._io.sync()
            self._raise_io_error()
            self._io.close()
            self._io = None
            os.replace(self.tmp, self.final)
        except (OSError, RuntimeError) as exc:  # h5py reports failed writes as either
            self.abort()
            if isinstance(exc, ShardWriteError):
                raise
            raise write_error(self.final, exc) from exc
        except BaseException:
            self.abort()
            raise
        fsync_dir(self.final.parent)
        self._committed = True
        return sha, self.final.stat().st_size

    def abort(self) -> None:
        """Close and delete the temporary file (idempotent; never closes a handle twice)."""
        f, self._f = self._f, None
        io, self._io = self._io, None
        self._ds = {}
        if f is not None:
            with contextlib.suppress(Exception):
                f.close()
        if io is not None:
            with contextlib.suppress(Exception):
                io.close()
        with contextlib.suppress(OSError):
            self.tmp.unlink()


def _codec_options(codec: str, level: Any) -> tuple[str, int]:
    """(codec, level) of a matte codec choice (ArgumentError for a bad one)."""
    if codec not in MATTE_CODECS:
        raise ArgumentError(f"codec: expected one of {MATTE_CODECS}, got {codec!r}")
    try:
        lv = int(level)
    except (TypeError, ValueError):
        lv = -1
    if not 0 <= lv <= 9 or lv != level:
        raise ArgumentError(f"compression_level: deflate levels are 0..9, got {level!r}")
    return codec, lv


def _compression_options(compression: str, level: Any) -> tuple[str, int]:
    """The matte codec of a conversion's ``compression`` choice: ``"gzip"`` -> deflate (zlib
    stream per crop) at ``level``, ``"none"`` -> raw packed bits; ``"lzf"`` is refused (the
    crops are compressed one by one, and deflate is the codec available everywhere)."""
    if compression == "gzip":
        return _codec_options("zlib", level)
    if compression == "none":
        return _codec_options("none", 0 if level is None else level)
    if compression == "lzf":
        raise ArgumentError("compression: 'lzf' is not available for matte shards; use 'gzip' or 'none'")
    raise ArgumentError(f"compression: expected 'gzip' or 'none', got {compression!r}")


# --- reading ------------------------------------------------------------------------------
def _open_h5(path: Path):
    import h5py

    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise FormatError(f"cannot open shard ({exc})", path) from exc


def _decode_attrs(f: Any) -> dict:
    """The attributes of an open shard, each a JSON string as :class:`ShardWriter` stores them
    (decoded; a string that is no JSON is kept as it is). A number or array where a string
    belongs (a damaged or foreign file) raises FormatError naming the file and attribute."""
    out = {}
    for k, v in f.attrs.items():
        if not isinstance(v, (str, bytes)):
            shown = short_repr(v.tolist() if isinstance(v, (np.ndarray, np.generic)) else v)
            raise FormatError(f"attribute {k!r}: expected a JSON string, got {type(v).__name__} {shown}", f.filename)
        if isinstance(v, bytes):
            v = v.decode()
        try:
            out[k] = json.loads(v)
        except (TypeError, ValueError):
            out[k] = v
    return out


def read_shard_attrs(path: str | os.PathLike) -> dict:
    """The decoded attributes of a shard file (subject, sequence, config_hash, sha256, ...)."""
    with _open_h5(Path(path)) as f:
        return _decode_attrs(f)


def shard_checksum(path: str | os.PathLike) -> str:
    """Recompute the checksum of a shard from its stored arrays and attributes (see the module
    docstring). FormatError if the file cannot be read."""
    path = Path(path)
    try:
        with _open_h5(path) as f:
            attrs = _decode_attrs(f)
            digests = {}
            for name in f.keys():
                ds = f[name]
                h = hashlib.sha256()
                n = ds.shape[0] if ds.ndim else 0
                step = _HASH_BYTES if name == "matte_bits" else max(n, 1)
                for a in range(0, n, step):
                    h.update(np.ascontiguousarray(ds[a : a + step]).tobytes())
                digests[name] = (ds.dtype.str, tuple(ds.shape), h.digest())
    except FormatError:
        raise
    except Exception as exc:  # corrupt chunks, truncated files
        raise FormatError(f"cannot read shard ({type(exc).__name__}: {exc})", path) from exc
    return _combine(digests, attrs)


@dataclass(frozen=True)
class ShardInfo:
    """One shard of a :class:`ShardDataset`: file, frame count and per-shard metadata."""

    name: str
    path: Path
    frames: int
    subject: int
    sequence: str
    part: int
    split: str
    seen: bool
    sha256: str | None = None
    #: the shard's own cameras (camera dicts) where they differ from the configuration's: mattes
    #: stored at another resolution than the calibration (None: the configuration's)
    cameras: tuple | None = field(default=None, compare=False)


def _info_from_entry(folder: Path, name: str, e: dict) -> ShardInfo:
    return ShardInfo(
        name=name,
        path=folder / name,
        frames=int(e["frames"]),
        subject=int(e["subject"]),
        sequence=str(e["sequence"]),
        part=int(e.get("part", 0)),
        split=str(e.get("split", "other")),
        seen=bool(e.get("seen", False)),
        sha256=e.get("sha256"),
        cameras=tuple(e["cameras"]) if e.get("cameras") else None,
    )


#: split filters of ShardDataset: name -> (predicate on ShardInfo)
_SPLIT_FILTERS = {
    "all": lambda s: True,
    "train": lambda s: s.split == "train",
    "test": lambda s: s.split == "test",
    "other": lambda s: s.split == "other",
    "test_seen": lambda s: s.split == "test" and s.seen,
    "test_unseen": lambda s: s.split == "test" and not s.seen,
    "seen": lambda s: s.seen,
    "unseen": lambda s: not s.seen,
}

_SMALL = (
    "matte_offset",
    "matte_nbytes",
    "matte_crop",
    "camera_present",
    "bone_quats",
    "joints",
    "joints_raw",
    "joint_quats",
    "center",
    "frame",
    "partial",
    "joint_visible",
    "center_ok",
    "center_voxels",
)
_FLOATS = ("bone_quats", "joints", "joints_raw", "joint_quats", "center")
#: (ndim, last dimension, as the message words it) of the stored per-frame points and quaternions,
#: checked on open
_ROW_SHAPES = {
    "center": (2, 3, "(N, 3)"),
    "joints": (3, 3, "(N, J, 3)"),
    "joints_raw": (3, 3, "(N, J, 3)"),
    "bone_quats": (3, 4, "(N, B, 4)"),
    "joint_quats": (3, 4, "(N, J, 4)"),
}


class ThresholdMismatchError(DeepfuseError, ValueError):
    """Mattes packed at one threshold were asked for at another: a packed matte keeps only the
    pixels at or above its threshold, so no other threshold can be recovered from it."""


def check_threshold(stored: float, wanted: float | None, source: Any) -> float:
    """``stored`` if ``wanted`` is None or equal to it (1e-9), else :class:`ThresholdMismatchError`
    naming ``source``. Thresholds on the [0, 1] scale."""
    if wanted is None or abs(float(wanted) - float(stored)) <= 1e-9:
        return float(stored)
    raise ThresholdMismatchError(
        f"{source}: the mattes were packed at threshold {float(stored):g}; they cannot be used at threshold "
        f"{float(wanted):g} (convert again with --threshold {float(wanted):g}, or train at {float(stored):g})"
    )


def voxelize_packed(
    packed: Sequence[PackedMatte],
    cameras: Sequence[Camera],
    grid: VoxelGrid,
    threshold: float = 0.5,
    *,
    num_threads: int | None = None,
) -> np.ndarray:
    """The multi-channel volume of one frame's packed mattes: (K, R, R, R) uint8 in {0, 1}.

    The one function every volume made from shards goes through (training, validation,
    evaluation). packed : K :class:`~deepfuse.packed.PackedMatte` (an absent camera is an empty
    one: its channel is all zero); cameras : the K cameras (``image_size`` must be the mattes'
    full size); grid : any :class:`~deepfuse.VoxelGrid` (centre in mm, yaw in radians);
    threshold : on [0, 1], as :func:`deepfuse.multi_channel_volume` (the packed mattes are
    already thresholded, so any value in (0, 1] gives the same volume). Identical to
    :func:`deepfuse.multi_channel_volume` on the original mattes at the packing threshold.
    """
    from ..volumes import multi_channel_volume_packed

    if len(packed) != len(cameras):
        raise ShapeError(f"packed: {len(packed)} mattes for {len(cameras)} cameras")
    if not 0.0 < float(threshold) <= 1.0:
        raise ArgumentError(f"threshold: packed mattes are already thresholded; expected (0, 1], got {threshold!r}")
    # The Rust kernel reads the crops as they are (outside a crop is background); it checks each
    # matte's type and image size against its camera and names packed[k] when they differ.
    return multi_channel_volume_packed(packed, cameras, grid, num_threads=num_threads)


class _ShardReader:
    """Open shard: per-frame arrays memory-mapped straight from the file (they are stored
    contiguous and uncompressed, so the OS page cache is shared between DataLoader workers), the
    matte bytes of a frame read as one slice of ``matte_bits``."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.f = _open_h5(path)
        self.small: dict[str, np.ndarray] = {}
        # One read-only map of the whole file serves every per-frame array (a map per array, as
        # np.memmap makes, holds a file descriptor each: 13 per shard, ~900 for 64 open shards,
        # near the usual limit of 1024). The map is released with the last array viewing it.
        whole: mmap.mmap | None = None
        for name in _SMALL:
            if name not in self.f:
                continue
            ds = self.f[name]
            off = ds.id.get_offset() if ds.chunks is None and ds.compression is None else None
            if off is None or ds.size == 0:
                self.small[name] = ds[()]  # tiny or unusual layout: load it
                continue
            if whole is None:
                with open(path, "rb") as fh:
                    whole = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
            dt = ds.dtype
            raw = np.dtype(np.uint8) if dt == np.bool_ else dt
            if int(off) + int(ds.size) * raw.itemsize > len(whole):
                raise FormatError(f"{name}: ends past the end of the file (truncated shard?)", path)
            a = np.frombuffer(whole, dtype=raw, count=int(ds.size), offset=int(off)).reshape(ds.shape)
            self.small[name] = a.view(np.bool_) if dt == np.bool_ else a
        if "matte_bits" not in self.f or "matte_offset" not in self.small:
            raise FormatError("not a matte shard (no matte_bits / matte_offset)", path)
        for name, (ndim, last, want) in _ROW_SHAPES.items():  # per-frame values read as points and quaternions
            arr = self.small.get(name)
            if arr is not None and (arr.ndim != ndim or arr.shape[-1] != last):
                raise FormatError(f"dataset {name!r}: expected shape {want}, got {arr.shape}", path)
        self.bits = self.f["matte_bits"]
        self.codec = _decode_attrs(self.f).get("matte_codec", "zlib")
        if self.codec not in MATTE_CODECS:
            raise FormatError(f"unknown matte codec {self.codec!r}", path)

    def packed(self, row: int, sizes: Sequence[tuple[int, int]]) -> list[PackedMatte]:
        """The K packed mattes of a frame (absent cameras: empty ones of the camera's size)."""
        off, nb = self.small["matte_offset"][row], self.small["matte_nbytes"][row]
        crop, present = self.small["matte_crop"][row], self.small["camera_present"][row]
        lo = int(off[0])
        hi = int(off[-1]) + int(nb[-1])
        buf = self.bits[lo:hi].tobytes() if hi > lo else b""
        out = []
        for k, (w_img, h_img) in enumerate(sizes):
            x0, y0, w, h = (int(v) for v in crop[k])
            if not present[k] or not (w and h):
                out.append(PackedMatte(np.zeros((0, 0), np.uint8), 0, 0, 0, 0, int(w_img), int(h_img)))
                continue
            a = int(off[k]) - lo
            raw = buf[a : a + int(nb[k])]
            if self.codec == "zlib":
                raw = zlib.decompress(raw)
            bits = np.frombuffer(raw, dtype=np.uint8).reshape(h, (w + 7) // 8)
            out.append(PackedMatte(bits, x0, y0, w, h, int(w_img), int(h_img)))
        return out

    def close(self) -> None:
        self.small = {}
        with contextlib.suppress(Exception):
            self.f.close()


def _check_version(version: Any, where: Path) -> None:
    v = int(version or 0)
    if v < FORMAT_VERSION:
        raise FormatError(
            f"shards of format version {v} hold precomputed volumes, which this deepfuse no longer reads "
            f"(version {FORMAT_VERSION} keeps the mattes); convert the dataset again",
            where,
        )


class ShardDataset:
    """Indexable, torch-free dataset over converted shards (one item per frame).

    Parameters
    ----------
    path : an output folder of ``deepfuse convert`` (its ``manifest.json`` lists the complete
        shards), the manifest file itself, or one shard ``.h5`` file.
    split : ``None`` / ``"all"``, ``"train"``, ``"test"``, ``"test_seen"``, ``"test_unseen"``,
        ``"other"`` (sequences of neither standard split), ``"seen"``, ``"unseen"``.
    subjects, sequences : further filters (ints; names, case-insensitive).
    float_dtype : dtype of ``bone_quats``, ``joints``, ``joint_quats``, ``center`` (stored float64).
    center_mode : grid centre of :meth:`__getitem__`'s samples: ``"hull"`` (the stored hull
        centre), ``"gt"`` (root joint) or ``"gt_bbox"``; None: the shards' default, the
        conversion's ``--center`` (``hull`` unless chosen otherwise).

    ``ds[i]`` is a :class:`~deepfuse.sample.Sample` with the mattes unpacked (bool arrays),
    ``camera_mask`` and a grid ``center``; ``ds.packed(i)`` the K packed mattes; ``ds.row(i)`` every
    stored array as a dict; ``ds.volume(i, grid)`` the multi-channel volume on any grid
    (:func:`voxelize_packed`). Every method taking a frame index ``i`` (also :meth:`locate`,
    :meth:`cameras_at`) takes an int or numpy integer, negative from the end; a bool, float or
    string raises :class:`~deepfuse.errors.DTypeError` (a ``TypeError``), one out of range
    :class:`~deepfuse.errors.FrameIndexError` (an ``IndexError``).

    Files are opened lazily, per process (a forked DataLoader worker reopens its own handles),
    and the object pickles without them. Nothing is read at construction beyond the manifest.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        split: str | None = None,
        *,
        subjects: Any = None,
        sequences: Any = None,
        float_dtype: Any = np.float32,
        center_mode: str | None = None,
        max_open_files: int = 64,
    ) -> None:
        p = Path(path)
        self.float_dtype = np.dtype(float_dtype)
        self.max_open_files = int(max_open_files)
        self.manifest: dict | None  # None when opened on one shard file
        if p.is_file() and p.name == MANIFEST_NAME:
            p = p.parent
        if p.is_dir():
            m = read_manifest(p)
            if m is None:
                raise FormatError(
                    f"no {MANIFEST_NAME} in the folder (not a converted dataset, or no shard finished yet)",
                    p / MANIFEST_NAME,
                )
            _check_version(m.get("version"), p / MANIFEST_NAME)
            self.root, self.manifest = p, m
            self.config: dict = m.get("config", {})
            shards = [_info_from_entry(p, name, e) for name, e in sorted(m["shards"].items())]
        elif p.is_file():
            attrs = read_shard_attrs(p)
            if attrs.get("format") != FORMAT_NAME:
                raise FormatError(f"not a {FORMAT_NAME} shard", p)
            _check_version(attrs.get("version"), p)
            with _open_h5(p) as f:
                n = int(f["frame"].shape[0])
            self.root, self.manifest = p.parent, None
            self.config = attrs.get("config", {})
            shards = [
                ShardInfo(p.name, p, n, int(attrs["subject"]), str(attrs["sequence"]), int(attrs.get("part", 0)),
                          str(attrs.get("split", "other")), bool(attrs.get("seen", False)), attrs.get("sha256"),
                          tuple(attrs["cameras"]) if attrs.get("cameras") else None)
            ]  # fmt: skip
        else:
            raise FormatError("no such shard folder or file", p)
        mode = self.config.get("center", "hull") if center_mode is None else center_mode
        if mode not in ("hull", "gt", "gt_bbox"):
            raise ArgumentError(f"center_mode: expected 'hull', 'gt' or 'gt_bbox', got {mode!r}")
        self.center_mode: str = mode
        self.split = self._key(split)
        self.shards: list[ShardInfo] = _filtered(shards, self.split, subjects, sequences)
        self._offsets = np.concatenate([[0], np.cumsum([s.frames for s in self.shards], dtype=np.int64)])
        self._files: OrderedDict[int, Any] = OrderedDict()
        self._pid = os.getpid()

    @staticmethod
    def _key(split: str | None) -> str:
        key = "all" if split is None else str(split).lower()
        if key not in _SPLIT_FILTERS:
            raise ArgumentError(f"split: expected one of {sorted(_SPLIT_FILTERS)} or None, got {split!r}")
        return key

    # --- sizes and metadata ------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self._offsets[-1])

    def __repr__(self) -> str:
        return f"ShardDataset({str(self.root)!r}, split={self.split!r}, shards={len(self.shards)}, frames={len(self)})"

    @property
    def cameras(self) -> list[Camera]:
        """The K cameras, in channel order (from the config)."""
        return [Camera.from_dict(d) for d in self.config.get("cameras", [])]

    @property
    def num_cameras(self) -> int:
        """K, the number of cameras (volume channels)."""
        return len(self.config.get("cameras", [])) or len(self.config.get("camera_numbers", []))

    @property
    def threshold(self) -> float:
        """The threshold on [0, 1] the mattes were packed at (foreground iff value >= it)."""
        return float(self.config.get("threshold", 0.5))

    @property
    def dataset(self) -> str:
        """``"totalcapture"`` or ``"h36m"`` (the source the shards were converted from)."""
        d = self.config.get("dataset", "totalcapture")
        return d if d in DATASETS else "totalcapture"

    def check_threshold(self, threshold: float | None) -> float:
        """The packing threshold, after checking ``threshold`` (None: any) against it
        (:class:`ThresholdMismatchError` naming the shards otherwise)."""
        return check_threshold(self.threshold, threshold, self.root)

    def _shard_index(self, index: int) -> tuple[int, int]:
        """(shard, row) of a dataset index: an int or numpy integer (negative from the end), as
        :meth:`deepfuse.data.totalcapture.TCSequence.frame` takes; a bool, float, string or other
        value is a :class:`~deepfuse.errors.DTypeError` (a ``TypeError``) naming ``index``, one
        out of range a :class:`~deepfuse.errors.FrameIndexError` (an ``IndexError``)."""
        n = len(self)
        i = _as_index(index)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise FrameIndexError(f"ShardDataset index {index} out of range [0, {n})")
        s = int(np.searchsorted(self._offsets, i, side="right") - 1)
        return s, i - int(self._offsets[s])

    def locate(self, index: int) -> tuple[ShardInfo, int]:
        """(shard, row) of a dataset index (negative indices count from the end)."""
        s, row = self._shard_index(index)
        return self.shards[s], row

    # --- file handles ------------------------------------------------------------------------
    def _file(self, s: int) -> Any:
        if os.getpid() != self._pid:  # forked: never touch the parent's HDF5 handles
            self._files = OrderedDict()
            self._pid = os.getpid()
        f = self._files.get(s)
        if f is None:
            f = _ShardReader(self.shards[s].path)
            self._files[s] = f
            while len(self._files) > self.max_open_files:
                _, old = self._files.popitem(last=False)
                with contextlib.suppress(Exception):
                    old.close()
        else:
            self._files.move_to_end(s)
        return f

    def close(self) -> None:
        """Close open shard files (the dataset stays usable)."""
        if os.getpid() == self._pid:
            for f in self._files.values():
                with contextlib.suppress(Exception):
                    f.close()
        self._files = OrderedDict()

    def __getstate__(self) -> dict:
        s = self.__dict__.copy()
        s["_files"] = OrderedDict()
        return s

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._files = OrderedDict()
        self._pid = os.getpid()

    def __del__(self) -> None:  # pragma: no cover - best effort
        with contextlib.suppress(Exception):
            self.close()

    # --- items -------------------------------------------------------------------------------
    def packed(self, index: int) -> list[PackedMatte]:
        """The K :class:`~deepfuse.packed.PackedMatte` of frame ``index`` (an absent camera's is
        empty; :meth:`row`'s ``camera_present`` tells them apart from empty mattes)."""
        s, row = self._shard_index(index)
        try:
            return self._file(s).packed(row, [tuple(int(v) for v in c.image_size) for c in self._shard_cameras(s)])
        except FormatError:
            raise
        except Exception as exc:
            raise FormatError(f"cannot read the mattes of row {row} ({type(exc).__name__}: {exc})",
                              self.shards[s].path) from exc  # fmt: skip

    def row(self, index: int) -> dict:
        """Everything stored for frame ``index``, as a dict (the file's own layout).

        ``mattes`` (K PackedMatte), ``camera_present`` (K,) bool, ``matte_crop`` (K, 4),
        ``bone_quats`` (B, 4) w-first (if stored), ``joints`` (J, 3) mm, ``joint_quats`` (J, 4)
        (if stored), ``joints_raw`` (32, 3) mm (Human3.6M), ``center`` (3,) hull centre mm,
        ``subject`` int, ``sequence`` str, ``frame`` int, ``partial`` bool, ``seen`` bool, ``split`` str, ``center_ok`` bool,
        ``center_voxels`` int, ``joint_visible`` (K, J) bool, ``index`` int.
        """
        if isinstance(index, slice):
            raise DTypeError(f"index: expected an integer, got a slice {index!r} (use range(...) for several)")
        s, row = self._shard_index(index)
        info = self.shards[s]
        f = self._file(s)
        item: dict[str, Any] = {"mattes": self.packed(index)}
        try:
            for name, arr in f.small.items():
                if name in ("matte_offset", "matte_nbytes"):
                    continue
                v = arr[row]
                item[name] = np.array(v, dtype=self.float_dtype) if name in _FLOATS else np.array(v)
        except Exception as exc:
            raise FormatError(f"cannot read frame row {row} ({type(exc).__name__}: {exc})", info.path) from exc
        for name, kind in (("frame", int), ("partial", bool), ("center_ok", bool), ("center_voxels", int)):
            item[name] = kind(item[name])
        item.update(subject=info.subject, sequence=info.sequence, seen=info.seen, split=info.split,
                    index=int(index) % len(self))  # fmt: skip
        return item

    def grid_center(self, item: dict, mode: str | None = None) -> np.ndarray:
        """(3,) float64 mm: the grid centre of a :meth:`row` in ``mode`` (default
        :attr:`center_mode`): the stored hull centre, or the ground-truth root / bounding box."""
        from ..centering import gt_center

        mode = self.center_mode if mode is None else mode
        if mode == "hull":
            return np.asarray(item["center"], dtype=np.float64)
        if mode in ("gt", "gt_bbox"):
            return gt_center(np.asarray(item["joints"], dtype=np.float64), "root" if mode == "gt" else "bbox")
        raise ArgumentError(f"center_mode: expected 'hull', 'gt' or 'gt_bbox', got {mode!r}")

    def volume(self, index: int, grid: VoxelGrid, threshold: float | None = None) -> np.ndarray:
        """(K, R, R, R) uint8 volume of frame ``index`` on ``grid`` (:func:`voxelize_packed`),
        through the cameras its mattes were packed for (:meth:`cameras_at`); an absent camera's
        channel is all zero. ``threshold`` must be the packing threshold if given."""
        t = self.check_threshold(threshold)
        s, _ = self._shard_index(index)
        return voxelize_packed(self.packed(index), self._shard_cameras(s), grid, t)

    def __getitem__(self, index: int) -> Sample:
        """Frame ``index`` as a :class:`~deepfuse.sample.Sample`: ``mattes`` (K bool (H, W)
        arrays, foreground True), ``camera_mask``, ``bone_quats``, ``joints``, ``joint_quats`` (if
        stored), ``center`` (:meth:`grid_center`), yaw 0, ``center_mode``, ``partial``, ``seen``,
        the cameras. :meth:`row` has every stored array."""
        item = self.row(index)
        s, _ = self._shard_index(index)
        from ..skeleton import action_of

        return Sample(
            item["subject"], item["sequence"], item["frame"], dataset=self.dataset,
            action=action_of(item["sequence"], self.dataset), cameras=self._shard_cameras(s),
            mattes=tuple(unpack_matte(p) for p in item["mattes"]), camera_mask=item["camera_present"],
            bone_quats=item.get("bone_quats"), joints=item["joints"], joint_quats=item.get("joint_quats"),
            joints_raw=item.get("joints_raw"), center=self.grid_center(item), yaw=0.0,
            center_mode=self.center_mode, partial=item["partial"], seen=item["seen"],
        )  # fmt: skip

    @property
    def has_imus(self) -> bool:
        """Whether the shards store IMU bone orientations (Human3.6M shards do not)."""
        return int(self.config.get("num_imus", 13)) > 0

    def cameras_of(self, subject: int) -> list[Camera]:
        """The cameras of a subject's frames: Human3.6M's differ per subject (the config's
        ``cameras_by_subject``); TotalCapture's are :attr:`cameras`."""
        by = self.config.get("cameras_by_subject")
        if by:
            key = f"S{int(subject)}"
            if key not in by:
                raise FormatError(f"no cameras recorded for subject {key}", self.root / MANIFEST_NAME)
            return [Camera.from_dict(d) for d in by[key]]
        return self.cameras

    def _cameras(self, subject: int) -> tuple[Camera, ...]:
        cache = self.__dict__.setdefault("_camera_cache", {})
        key = int(subject) if self.config.get("cameras_by_subject") else None
        cams = cache.get(key)
        if cams is None:
            cams = tuple(self.cameras_of(subject))
            cache[key] = cams
        return cams

    def cameras_at(self, index: int) -> tuple[Camera, ...]:
        """The K cameras of frame ``index``, the ones its mattes were packed for: the shard's own
        where its mattes are stored at another resolution than the calibration's, else its
        subject's (:meth:`cameras_of`)."""
        return self._shard_cameras(self._shard_index(index)[0])

    def _shard_cameras(self, s: int) -> tuple[Camera, ...]:
        """The cameras of shard ``s``'s frames: its own where it records them (mattes stored at
        another resolution than the calibration's), else its subject's (:meth:`cameras_of`)."""
        info = self.shards[s]
        if info.cameras is None:
            return self._cameras(info.subject)
        cache = self.__dict__.setdefault("_camera_cache", {})
        key = ("shard", info.name)
        cams = cache.get(key)
        if cams is None:
            cams = tuple(Camera.from_dict(d) for d in info.cameras)
            cache[key] = cams
        return cams

    def column(self, name: str) -> np.ndarray:
        """One per-frame array over the whole dataset, concatenated in index order (e.g.
        ``"joints"`` (N, J, 3), ``"partial"`` (N,), ``"camera_present"`` (N, K)); ``"subject"`` /
        ``"sequence"`` / ``"seen"`` / ``"split"`` are expanded from the shard metadata."""
        if name in ("subject", "sequence", "seen", "split"):
            vals = [getattr(s, name) for s in self.shards]
            return np.concatenate([np.full(s.frames, v) for s, v in zip(self.shards, vals)]) if vals else np.zeros(0)
        if name in ("matte_bits", "mattes"):
            raise ArgumentError(f"column: read {name} per item (packed())")
        parts = []
        for s in range(len(self.shards)):
            f = self._file(s)
            if name not in f.small:
                raise ArgumentError(f"column: shard {self.shards[s].name} has no array {name!r}")
            parts.append(np.array(f.small[name]))
        if not parts:
            return np.zeros(0)
        out = np.concatenate(parts)
        return out.astype(self.float_dtype) if name in _FLOATS else out

    def verify(self) -> list[str]:
        """Recompute every shard's checksum; returns the names whose checksum differs from the
        manifest's (or that cannot be read). Slow: reads everything."""
        bad = []
        for s in self.shards:
            try:
                ok = s.sha256 is not None and shard_checksum(s.path) == s.sha256
            except FormatError:
                ok = False
            if not ok:
                bad.append(s.name)
        return bad


def _filtered(shards: list[ShardInfo], split: str, subjects: Any, sequences: Any) -> list[ShardInfo]:
    """The shards of a split and subject / sequence filters, sorted by subject, sequence, part."""
    shards = [s for s in shards if _SPLIT_FILTERS[split](s)]
    if subjects is not None:
        subj = {int(s) for s in ([subjects] if isinstance(subjects, (int, np.integer)) else subjects)}
        shards = [s for s in shards if s.subject in subj]
    if sequences is not None:
        seqs = {str(q).lower() for q in ([sequences] if isinstance(sequences, str) else sequences)}
        shards = [s for s in shards if s.sequence.lower() in seqs]
    return sorted(shards, key=lambda s: (s.subject, s.sequence, s.part))


# ------------------------------------------------------------------------------------------------
# Frame-level splits of shard folders (training's validation split, evaluation, calibration)
# ------------------------------------------------------------------------------------------------


def open_split(path: Any, split: str | None) -> Any:
    """A :class:`ShardDataset` of the shards a split draws from: a frame-level split of
    :data:`deepfuse.data.totalcapture.FRAME_SPLITS` (``train``, ``val``, ``train_all``...; its
    sequence-level split here, then :func:`split_indices`), a Human3.6M protocol split (every
    shard here), or a shard split."""
    from ..h36m_protocols import is_split
    from .totalcapture import FRAME_SPLITS

    name = None if split is None else split.lower()
    if is_split(name):  # Human3.6M protocol splits select by subject and frame (split_indices)
        return ShardDataset(path, float_dtype=np.float64)
    return ShardDataset(path, split=FRAME_SPLITS[name][0] if name in FRAME_SPLITS else name, float_dtype=np.float64)


def shard_keys(ds: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-frame (subject, sequence, frame) of a ShardDataset."""
    if len(ds) == 0:
        return np.zeros(0, np.int64), np.zeros(0, str), np.zeros(0, np.int64)
    seq = np.char.lower(ds.column("sequence").astype(str))
    return ds.column("subject").astype(np.int64), seq, ds.column("frame").astype(np.int64)


def split_indices(keys: tuple, split: str | None, lengths: dict[tuple[int, str], int]) -> np.ndarray:
    """Indices of a ShardDataset's frames in a frame-level split (all of them for other splits)."""
    from ..h36m_protocols import is_split
    from ..h36m_protocols import split_frame_mask as h36m_mask
    from .totalcapture import FRAME_SPLITS, split_frame_mask

    subj, seq, frame = keys
    if split is not None and is_split(split):
        n = np.array([lengths[(int(s), str(q))] for s, q in zip(subj, seq)], dtype=np.int64)
        return np.flatnonzero(h36m_mask(split, subj, frame, n))
    if split is None or split.lower() not in FRAME_SPLITS:
        return np.arange(frame.size)
    keep = np.zeros(frame.size, dtype=bool)
    for s, q in {(int(a), str(b)) for a, b in zip(subj, seq)}:
        m = (subj == s) & (seq == q)
        keep[m] = split_frame_mask(split.lower(), frame[m], lengths[(s, q)])
    return np.flatnonzero(keep)


def sequence_lengths(*keys: tuple) -> dict[tuple[int, str], int]:
    """Frames per sequence as the shards know them: the highest stored frame + 1, over every
    folder of the run (the train and the validation folders agree on the split that way)."""
    out: dict[tuple[int, str], int] = {}
    for subj, seq, frame in keys:
        for s, q, f in zip(subj.tolist(), seq.tolist(), frame.tolist()):
            out[(s, q)] = max(out.get((s, q), 0), f + 1)
    return out
