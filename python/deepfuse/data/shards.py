"""Training-ready shards written by ``deepfuse convert`` and the dataset that reads them.

Layout of an output folder::

    OUT/manifest.json            the only index: config + one entry per *complete* shard
    OUT/S1_acting1_0000.h5       one HDF5 file per sequence part (frames_per_shard frames)
    OUT/.S1_acting1_0001.h5.tmp-host-pid-xxxx.tmp   a shard being written (never listed, never read)

A shard is an HDF5 file with one row per frame (``n`` frames, ``K`` cameras, grid ``R``^3):

=================  ======================  ====================================================
dataset            shape, dtype            meaning
=================  ======================  ====================================================
``mcv_packed``     (n, K, R, R, R/8) u1    the multi-channel volume, ``np.packbits(mcv,
                                           axis=-1)`` (big bit order: voxel k=0 is the MSB);
                                           chunked one frame per chunk, gzip-compressed
``bone_quats``     (n, 13, 4) f8           IMU global bone orientations, w-first, canonical world
                                           (absent for Human3.6M: no IMUs)
``joints``         (n, J, 3) f8            ground-truth joints, canonical mm (J = 21 TotalCapture,
                                           17 Human3.6M)
``joints_raw``     (n, 32, 3) f8           Human3.6M only: all 32 joints of the pose files
``joint_quats``    (n, 21, 4) f8           ground-truth joint orientations (only if present)
``camera_mask``    (n, K) bool             Human3.6M only: False where the camera has no
                                           recording (its MCV channel is zeros, not a view)
``center``         (n, 3) f8               grid centre, world mm
``yaw``            (n,) f8                 grid yaw, radians (0: conversion does not augment)
``frame``          (n,) i8                 frame index in the aligned sequence (0-based)
``partial``        (n,) bool               some GT joint projects outside some camera's image
``joint_visible``  (n, K, J) bool          joint j projects inside camera k's image
``center_ok``      (n,) bool               False where the hull was empty and a fallback used
``center_voxels``  (n,) i4                 voxels of the hull the centre came from (0 for gt)
=================  ======================  ====================================================

Small arrays are stored contiguous and uncompressed (direct per-row reads); the file's
attributes hold the subject, sequence, part, split, seen flag, grid, cameras and the config hash.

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
import os
import time
import zlib
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._atomic import atomic_write_json, file_lock, fsync_dir, is_disk_full, temp_name
from ..errors import ArgumentError, DeepfuseError, FormatError
from ..geometry import Camera, VoxelGrid
from ..sample import CENTER_MODES, Sample

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "MANIFEST_NAME",
    "ShardDataset",
    "ShardInfo",
    "ShardWriter",
    "shard_checksum",
    "read_shard_attrs",
    "read_manifest",
    "update_manifest",
    "canonical_json",
    "ShardWriteError",
]

FORMAT_NAME = "deepfuse-shards"
FORMAT_VERSION = 1
MANIFEST_NAME = "manifest.json"
SHARD_SUFFIX = ".h5"
#: rows of the MCV read at a time when checksumming
_HASH_BLOCK = 64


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


def update_manifest(folder: str | os.PathLike, update: Any) -> dict:
    """Read-modify-write the manifest under an exclusive lock on ``folder/.manifest.lock``:
    ``update(manifest_or_None) -> manifest``. The new manifest is written atomically and
    durably and returned. ShardWriteError naming the file if it cannot be written."""
    folder = Path(folder)
    target = folder / MANIFEST_NAME
    try:
        with file_lock(folder / MANIFEST_LOCK):
            m = update(read_manifest(folder))
            m["updated"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
            atomic_write_json(target, m, indent=1, sort_keys=True)
    except DeepfuseError:
        raise
    except OSError as exc:
        raise write_error(target, exc) from exc
    return m


# --- writing ------------------------------------------------------------------------------
def _array_specs(
    n: int, k: int, r: int, with_joint_quats: bool, num_joints: int = 21, num_bones: int = 13,
    num_joints_raw: int = 0, with_camera_mask: bool = False,
) -> OrderedDict[str, tuple[tuple[int, ...], np.dtype]]:  # fmt: skip
    specs: OrderedDict[str, tuple[tuple[int, ...], np.dtype]] = OrderedDict()
    specs["mcv_packed"] = ((n, k, r, r, r // 8), np.dtype(np.uint8))
    if num_bones:
        specs["bone_quats"] = ((n, num_bones, 4), np.dtype(np.float64))
    specs["joints"] = ((n, num_joints, 3), np.dtype(np.float64))
    if num_joints_raw:
        specs["joints_raw"] = ((n, num_joints_raw, 3), np.dtype(np.float64))
    if with_camera_mask:
        specs["camera_mask"] = ((n, k), np.dtype(np.bool_))
    if with_joint_quats:
        specs["joint_quats"] = ((n, num_joints, 4), np.dtype(np.float64))
    specs["center"] = ((n, 3), np.dtype(np.float64))
    specs["yaw"] = ((n,), np.dtype(np.float64))
    specs["frame"] = ((n,), np.dtype(np.int64))
    specs["partial"] = ((n,), np.dtype(np.bool_))
    specs["joint_visible"] = ((n, k, num_joints), np.dtype(np.bool_))
    specs["center_ok"] = ((n,), np.dtype(np.bool_))
    specs["center_voxels"] = ((n,), np.dtype(np.int32))
    return specs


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

    final : the shard's path; n : frames; k : cameras; resolution : grid R (a multiple of 8);
    attrs : JSON-serialisable attributes; compression : ``"gzip"`` (level ``compression_level``
    in 0..9), ``"lzf"`` or ``"none"`` (applies to the MCV). num_joints : J of ``joints``;
    num_bones : rows of ``bone_quats`` (0: no such array, a source without IMUs);
    num_joints_raw : rows of ``joints_raw`` (0: none); with_camera_mask : store ``camera_mask``.

    A failing write (disk full, read-only folder) raises :class:`ShardWriteError` naming the
    final file; the temporary file is removed and nothing appears under the final name.
    """

    def __init__(
        self,
        final: str | os.PathLike,
        n: int,
        k: int,
        resolution: int,
        attrs: dict,
        *,
        with_joint_quats: bool = True,
        compression: str = "gzip",
        compression_level: int = 1,
        num_joints: int = 21,
        num_bones: int = 13,
        num_joints_raw: int = 0,
        with_camera_mask: bool = False,
    ) -> None:
        if resolution % 8:
            raise ArgumentError(f"resolution: must be a multiple of 8 for bit packing, got {resolution}")
        self.final = Path(final)
        self.tmp = temp_name(self.final)
        self.n, self.k, self.r = int(n), int(k), int(resolution)
        self.attrs = dict(attrs)
        self.specs = _array_specs(
            self.n, self.k, self.r, with_joint_quats, num_joints, num_bones, num_joints_raw, with_camera_mask
        )
        self._row = 0
        self._committed = False
        self._hash = {name: hashlib.sha256() for name in self.specs}
        comp = _compression_options(compression, compression_level)
        self._f: Any = None
        self._io: _GuardedFile | None = None
        self._ds: dict[str, Any] = {}
        try:
            self._create(comp)
        except BaseException as exc:
            self.abort()
            if isinstance(exc, (OSError, RuntimeError)):
                raise write_error(self.final, exc, "cannot create shard") from exc
            raise

    def _create(self, comp: dict[str, Any]) -> None:
        import h5py

        self.tmp.parent.mkdir(parents=True, exist_ok=True)
        self._io = _GuardedFile(self.tmp)
        self._f = h5py.File(self._io, "w", track_order=True)
        for name, (shape, dt) in self.specs.items():
            if name == "mcv_packed":
                chunks = (1,) + shape[1:] if self.n else None
                self._ds[name] = self._f.create_dataset(
                    name, shape=shape, dtype=dt, chunks=chunks, **(comp if self.n else {})
                )
            else:
                self._ds[name] = self._f.create_dataset(name, shape=shape, dtype=dt)

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, exc_type: Any, *exc: Any) -> None:
        if not self._committed:
            self.abort()

    @property
    def rows_written(self) -> int:
        return self._row

    def _check_block(self, arrays: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], int]:
        if set(arrays) != set(self.specs):
            missing = sorted(set(self.specs) - set(arrays))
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

    def write(self, **arrays: np.ndarray) -> None:
        """Write the next block of rows: every array of the shard, all with the same row count."""
        if self._f is None:
            raise ArgumentError(f"ShardWriter.write: {self.final} is already committed or aborted")
        conv, b = self._check_block(arrays)
        try:
            for name, a in conv.items():
                self._ds[name][self._row : self._row + b] = a
        except (OSError, RuntimeError) as exc:  # h5py reports failed writes as either
            self.abort()
            raise write_error(self.final, exc) from exc
        self._raise_io_error()
        for name, a in conv.items():
            self._hash[name].update(a.tobytes())
        self._row += b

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


def _compression_options(compression: str, level: Any) -> dict[str, Any]:
    """h5py dataset options of a compression choice (ArgumentError for a bad one)."""
    if compression == "gzip":
        try:
            lv = int(level)
        except (TypeError, ValueError):
            lv = -1
        if not 0 <= lv <= 9 or lv != level:
            raise ArgumentError(f"compression_level: gzip levels are 0..9, got {level!r}")
        return {"compression": "gzip", "compression_opts": lv}
    if compression == "lzf":
        return {"compression": "lzf"}
    if compression != "none":
        raise ArgumentError(f"compression: expected 'gzip', 'lzf' or 'none', got {compression!r}")
    return {}


# --- reading ------------------------------------------------------------------------------
def _open_h5(path: Path):
    import h5py

    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise FormatError(f"cannot open shard ({exc})", path) from exc


def _decode_attrs(f: Any) -> dict:
    out = {}
    for k, v in f.attrs.items():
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
                step = _HASH_BLOCK if name == "mcv_packed" else max(n, 1)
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
    "bone_quats",
    "joints",
    "joints_raw",
    "camera_mask",
    "joint_quats",
    "center",
    "yaw",
    "frame",
    "partial",
    "joint_visible",
    "center_ok",
    "center_voxels",
)
_FLOATS = ("bone_quats", "joints", "joints_raw", "joint_quats", "center")


class _ShardReader:
    """Open shard: small per-frame arrays memory-mapped straight from the file (they are stored
    contiguous and uncompressed, so the OS page cache is shared between DataLoader workers), the
    MCV read one chunk at a time (gzip chunks inflated with zlib, bypassing h5py's selection
    machinery)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.f = _open_h5(path)
        self.small: dict[str, np.ndarray] = {}
        for name in _SMALL:
            if name not in self.f:
                continue
            ds = self.f[name]
            off = ds.id.get_offset() if ds.chunks is None and ds.compression is None else None
            if off is None or ds.size == 0:
                self.small[name] = ds[()]  # tiny or unusual layout: load it
                continue
            dt = ds.dtype
            raw = np.dtype(np.uint8) if dt == np.bool_ else dt
            mm = np.memmap(path, dtype=raw, mode="r", offset=int(off), shape=ds.shape)
            self.small[name] = mm.view(np.bool_) if dt == np.bool_ else mm
        self.mcv = self.f["mcv_packed"]
        comp = self.mcv.compression
        self.fast = (
            self.mcv.chunks is not None
            and self.mcv.chunks[0] == 1
            and tuple(self.mcv.chunks[1:]) == tuple(self.mcv.shape[1:])
            and comp in ("gzip", None)
            and not self.mcv.shuffle
            and not self.mcv.fletcher32
            and self.mcv.scaleoffset is None
        )
        self.inflate = comp == "gzip"

    def mcv_row(self, row: int) -> np.ndarray:
        shape = self.mcv.shape[1:]
        if self.fast:
            try:
                mask, data = self.mcv.id.read_direct_chunk((row,) + (0,) * len(shape))
            except Exception:  # pragma: no cover - never-written chunk and the like
                mask, data = 1, None
            if mask == 0 and data is not None:
                buf = zlib.decompress(data) if self.inflate else data
                if len(buf) == int(np.prod(shape)):
                    return np.frombuffer(buf, dtype=np.uint8).reshape(shape)
        return self.mcv[row]

    def close(self) -> None:
        self.small = {}
        with contextlib.suppress(Exception):
            self.f.close()


class ShardDataset:
    """Indexable, torch-free dataset over converted shards (one item per frame).

    Parameters
    ----------
    path : an output folder of ``deepfuse convert`` (its ``manifest.json`` lists the complete
        shards), the manifest file itself, or one shard ``.h5`` file.
    split : ``None`` / ``"all"``, ``"train"``, ``"test"``, ``"test_seen"``, ``"test_unseen"``,
        ``"other"`` (sequences of neither standard split), ``"seen"``, ``"unseen"``.
    unpack : return the MCV unpacked, ``mcv`` (K, R, R, R) uint8 in {0, 1}; with False the
        packed bytes, ``mcv_packed`` (K, R, R, R/8) uint8.
    subjects, sequences : further filters (ints; names, case-insensitive).
    float_dtype : dtype of ``bone_quats``, ``joints``, ``joint_quats``, ``center`` (stored float64).

    ``ds[i]`` is a :class:`~deepfuse.sample.Sample` (the volume always unpacked); ``ds.row(i)``
    the stored arrays as a dict (``unpack`` applies to it).

    Files are opened lazily, per process (a forked DataLoader worker reopens its own handles),
    and the object pickles without them. Nothing is read at construction beyond the manifest.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        split: str | None = None,
        unpack: bool = True,
        *,
        subjects: Any = None,
        sequences: Any = None,
        float_dtype: Any = np.float32,
        max_open_files: int = 64,
    ) -> None:
        p = Path(path)
        self.unpack = bool(unpack)
        self.float_dtype = np.dtype(float_dtype)
        self.max_open_files = int(max_open_files)
        if p.is_file() and p.name == MANIFEST_NAME:
            p = p.parent
        if p.is_dir():
            m = read_manifest(p)
            if m is None:
                raise FormatError(
                    f"no {MANIFEST_NAME} in the folder (not a converted dataset, or no shard finished yet)",
                    p / MANIFEST_NAME,
                )
            self.root = p
            self.manifest = m
            self.config: dict = m.get("config", {})
            shards = [_info_from_entry(p, name, e) for name, e in sorted(m["shards"].items())]
        elif p.is_file():
            attrs = read_shard_attrs(p)
            if attrs.get("format") != FORMAT_NAME:
                raise FormatError(f"not a {FORMAT_NAME} shard", p)
            with _open_h5(p) as f:
                n = int(f["frame"].shape[0])
            self.root = p.parent
            self.manifest = None
            self.config = attrs.get("config", {})
            shards = [
                ShardInfo(p.name, p, n, int(attrs["subject"]), str(attrs["sequence"]), int(attrs.get("part", 0)),
                          str(attrs.get("split", "other")), bool(attrs.get("seen", False)), attrs.get("sha256"))
            ]  # fmt: skip
        else:
            raise FormatError("no such shard folder or file", p)
        key = "all" if split is None else str(split).lower()
        if key not in _SPLIT_FILTERS:
            raise ArgumentError(f"split: expected one of {sorted(_SPLIT_FILTERS)} or None, got {split!r}")
        self.split = key
        shards = [s for s in shards if _SPLIT_FILTERS[key](s)]
        if subjects is not None:
            subj = {int(s) for s in ([subjects] if isinstance(subjects, (int, np.integer)) else subjects)}
            shards = [s for s in shards if s.subject in subj]
        if sequences is not None:
            seqs = {str(q).lower() for q in ([sequences] if isinstance(sequences, str) else sequences)}
            shards = [s for s in shards if s.sequence.lower() in seqs]
        shards.sort(key=lambda s: (s.subject, s.sequence, s.part))
        self.shards: list[ShardInfo] = shards
        self._offsets = np.concatenate([[0], np.cumsum([s.frames for s in shards], dtype=np.int64)])
        self._files: OrderedDict[int, Any] = OrderedDict()
        self._pid = os.getpid()

    # --- sizes and metadata ------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self._offsets[-1])

    def __repr__(self) -> str:
        return f"ShardDataset({str(self.root)!r}, split={self.split!r}, shards={len(self.shards)}, frames={len(self)})"

    @property
    def cameras(self) -> list[Camera]:
        """The cameras the volumes were computed with (from the config)."""
        return [Camera.from_dict(d) for d in self.config.get("cameras", [])]

    @property
    def center_mode(self) -> str | None:
        """The grid-centre mode the shards were made with (``"hull"``, ``"gt"``, ``"gt_bbox"``)."""
        v = self.config.get("center_mode", self.config.get("center"))
        return v if isinstance(v, str) else None

    @property
    def num_cameras(self) -> int:
        """K, the number of volume channels (cameras)."""
        return len(self.config.get("cameras", [])) or len(self.config.get("camera_numbers", []))

    @property
    def resolution(self) -> int:
        return int(self.config.get("grid", {}).get("resolution", 64))

    @property
    def voxel_size(self) -> float:
        return float(self.config.get("grid", {}).get("voxel_size", 35.0))

    def _shard_index(self, index: int) -> tuple[int, int]:
        n = len(self)
        i = int(index)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"ShardDataset index {index} out of range [0, {n})")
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
    def row(self, index: int) -> dict:
        """Everything stored for frame ``index``, as a dict (the file's own layout).

        ``mcv`` (K, R, R, R) uint8 in {0, 1} (or ``mcv_packed`` (K, R, R, R/8) uint8 with
        ``unpack=False``), ``bone_quats`` (13, 4) w-first (not for Human3.6M), ``joints`` (J, 3) mm,
        ``joint_quats`` (21, 4) (if stored), ``joints_raw`` (32, 3) and ``camera_mask`` (K,) bool
        (Human3.6M), ``center`` (3,) mm, ``yaw`` float (rad),
        ``subject`` int, ``sequence`` str, ``frame`` int, ``partial`` bool, ``seen`` bool,
        ``split`` str, ``center_ok`` bool, ``center_voxels`` int, ``joint_visible`` (K, 21)
        bool, ``index`` int.
        """
        if isinstance(index, slice):
            raise TypeError("ShardDataset indices must be integers (use range(...) for several)")
        s, row = self._shard_index(index)
        info = self.shards[s]
        f = self._file(s)
        try:
            packed = f.mcv_row(row)
            item: dict[str, Any] = {}
            if self.unpack:
                item["mcv"] = np.unpackbits(packed, axis=-1, count=packed.shape[-1] * 8)
            else:
                item["mcv_packed"] = np.array(packed)
            for name, arr in f.small.items():
                v = arr[row]
                item[name] = np.array(v, dtype=self.float_dtype) if name in _FLOATS else np.array(v)
        except Exception as exc:
            raise FormatError(f"cannot read frame row {row} ({type(exc).__name__}: {exc})", info.path) from exc
        item["yaw"] = float(item["yaw"])
        item["frame"] = int(item["frame"])
        item["partial"] = bool(item["partial"])
        item["center_ok"] = bool(item["center_ok"])
        item["center_voxels"] = int(item["center_voxels"])
        item["subject"] = info.subject
        item["sequence"] = info.sequence
        item["seen"] = info.seen
        item["split"] = info.split
        item["index"] = int(index) % len(self)
        return item

    def __getitem__(self, index: int) -> Sample:
        """Frame ``index`` as a :class:`~deepfuse.sample.Sample`: ``mcv`` (K, R, R, R) uint8 on
        :meth:`grid` (unpacked whatever ``unpack`` says), ``bone_quats``, ``joints``,
        ``joint_quats`` (if stored), ``center``, ``yaw``, ``center_mode``, ``partial``, ``seen``,
        the cameras. :meth:`row` has every stored array."""
        item = self.row(index)
        mcv = item.get("mcv")
        if mcv is None:
            packed = item["mcv_packed"]
            mcv = np.unpackbits(packed, axis=-1, count=packed.shape[-1] * 8)
        mode = self.center_mode
        from ..skeleton import action_of

        return Sample(
            item["subject"], item["sequence"], item["frame"], dataset=self.dataset,
            action=action_of(item["sequence"], self.dataset), cameras=self._cameras(item["subject"]),
            mcv=mcv, bone_quats=item.get("bone_quats"), joints=item["joints"], joint_quats=item.get("joint_quats"),
            joints_raw=item.get("joints_raw"), camera_mask=item.get("camera_mask"),
            center=item["center"], yaw=item["yaw"], center_mode=mode if mode in CENTER_MODES else None,
            partial=item["partial"], seen=item["seen"],
        )  # fmt: skip

    @property
    def dataset(self) -> str:
        """``"totalcapture"`` or ``"h36m"``: the dataset the shards were converted from."""
        return "h36m" if self.config.get("dataset") == "h36m" else "totalcapture"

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

    def grid(self, index: int) -> VoxelGrid:
        """The :class:`~deepfuse.VoxelGrid` frame ``index``'s volume was sampled on."""
        s, row = self._shard_index(index)
        f = self._file(s)
        return VoxelGrid(
            tuple(float(v) for v in f.small["center"][row]),
            float(f.small["yaw"][row]),
            self.resolution,
            self.voxel_size,
        )

    def column(self, name: str) -> np.ndarray:
        """One per-frame array over the whole dataset, concatenated in index order (e.g.
        ``"joints"`` (N, 21, 3), ``"partial"`` (N,)); ``"subject"`` / ``"sequence"`` / ``"seen"``
        are expanded from the shard metadata. Not for ``mcv_packed`` (use indexing)."""
        if name in ("subject", "sequence", "seen", "split"):
            vals = [getattr(s, name) for s in self.shards]
            return np.concatenate([np.full(s.frames, v) for s, v in zip(self.shards, vals)]) if vals else np.zeros(0)
        if name == "mcv_packed":
            raise ArgumentError("column: read mcv_packed per item, it is too large to concatenate")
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
