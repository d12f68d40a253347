"""Silhouette mattes from gray videos, image folders and MATLAB masks (docs/data.md).

The one place mattes are decoded: the TotalCapture reader and the Human3.6M reader both read
through the sources here. Each camera's mattes of one sequence are a *matte source*:

* a video ``mattes/S{N}/{seq}/TC_S{N}_{seq}_cam{K}.mp4`` (any container PyAV reads: mp4, mkv,
  avi, ...), decoded to gray ``uint8`` (the luma plane), streamed and seekable; or
* an image folder ``mattes/S{N}/{seq}/TC_S{N}_{seq}_cam{K}/`` (also accepted: ``cam{K}/``) of one
  image per frame (PNG, JPEG, BMP, PGM, TIFF), taken in natural sort order of the file names
  (``frame_000001.png``, ``000002.png``, ``img10.png`` after ``img9.png``, ...); or
* a MATLAB v7.3 ``.mat`` file (Human3.6M's ``{Seq}.{camera}.mat``) whose ``Masks`` cell array
  holds one mask per frame (:class:`MatMattes`).

Every frame comes back as an ``(H, W)`` ``uint8`` array (values 0..255; foreground is
``>= 128`` by the library's convention). Sources open their files lazily and are picklable, so a
reader holding them can be handed to PyTorch DataLoader workers; an open decoder is dropped on
pickling and reopened on first use in the worker. A source built with ``expected_shape = (H, W)``
checks every frame's size and raises :class:`~deepfuse.errors.FormatError` naming the file.

Open files are bounded per process, whatever the number of sources: at most
:data:`MAX_OPEN_SOURCES` videos and ``.mat`` files stay open (opening one more closes the least
recently read, which reopens and seeks on its next read), and a video decoder runs
:func:`decoder_threads` threads (at most :data:`MAX_DECODER_THREADS`; one in a DataLoader worker
seeded by :func:`deepfuse.data.torch_data.seed_worker`, which sets :func:`deepfuse.set_num_threads`
to 1). So a training set read at random by DataLoader workers does not keep every camera of every
sequence it touched open, each with a file descriptor, codec threads (one per core) and their
frame buffers.
"""

from __future__ import annotations

import logging
import math
import os
import re
import threading
from collections import OrderedDict
from collections.abc import Iterator
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DeepfuseError, DTypeError, FormatError, FrameIndexError
from ..skeleton import natural_key

__all__ = [
    "VIDEO_EXTENSIONS",
    "IMAGE_EXTENSIONS",
    "MatteSource",
    "VideoMattes",
    "ImageFolderMattes",
    "MatMattes",
    "open_mattes",
    "find_matte_source",
    "count_video_frames",
    "natural_key",
    "frame_to_gray",
    "decoder_threads",
    "MAX_OPEN_SOURCES",
    "MAX_DECODER_THREADS",
]

log = logging.getLogger(__name__)

# Decoders open when the process forks (PyTorch DataLoader workers) must not be used, closed or
# freed in the child: their codec threads do not exist there and any of those would deadlock.
# After a fork the child abandons them (keeps a reference forever, never touches them) and every
# source reopens its file on next use.
_LIVE_VIDEOS: weakref.WeakSet[VideoMattes] = None  # type: ignore[assignment]
_ABANDONED: list = []


def _after_fork_in_child() -> None:
    global _OPEN, _LOCK_INIT
    _OPEN = _OpenSources()  # the parent's entries (and a lock one of its threads may hold) stay behind
    _LOCK_INIT = threading.Lock()
    for v in list(_LIVE_VIDEOS or ()):
        v._abandon()


import weakref  # noqa: E402

_LIVE_VIDEOS = weakref.WeakSet()

#: The most matte files (videos, MATLAB ``.mat`` masks) kept open at once in one process; opening
#: one more closes the least recently read (it reopens, and seeks, on its next read: what a read
#: that is not the next frame does anyway). Eight cameras of eight sequences.
MAX_OPEN_SOURCES = 64
#: The most decoding threads of one open video (:func:`decoder_threads`). Matte videos decode at
#: hundreds of 1080p frames a second on one thread, while every frame thread holds its own frame
#: buffers: with PyAV's automatic count (one per core, up to 16) a 1080p decoder held ~90 MB.
MAX_DECODER_THREADS = 2

_LOCK_INIT = threading.Lock()


def decoder_threads() -> int:
    """Threads of each video decoder opened now: deepfuse's worker count
    (:func:`deepfuse.get_num_threads`: :func:`deepfuse.set_num_threads`, else
    ``DEEPFUSE_NUM_THREADS``, else the cores), at most :data:`MAX_DECODER_THREADS`. An invalid
    ``DEEPFUSE_NUM_THREADS`` raises :class:`~deepfuse.errors.ArgumentError` naming it."""
    from .._threads import get_num_threads

    return max(1, min(int(MAX_DECODER_THREADS), get_num_threads()))


class _OpenSources:
    """The sources holding an open file in this process, least recently read first; touching
    one beyond :data:`MAX_OPEN_SOURCES` closes the oldest (never one another thread is reading)."""

    def __init__(self) -> None:
        self.lock = threading.RLock()  # re-entrant: a source freed by the GC inside closes itself
        self.order: OrderedDict[int, weakref.ref] = OrderedDict()

    def touch(self, src: MatteSource) -> None:
        """``src`` has an open file and was just read: the most recent; close the oldest beyond the bound."""
        victims = []
        with self.lock:
            key = id(src)
            ref = self.order.get(key)
            if ref is None or ref() is not src:
                self.order[key] = weakref.ref(src)
            self.order.move_to_end(key)
            over = len(self.order) - int(MAX_OPEN_SOURCES)
            if over > 0:
                for k, r in list(self.order.items()):
                    if over <= 0:
                        break
                    obj = r()
                    if obj is src:
                        continue
                    if obj is None:
                        self.order.pop(k, None)
                    else:
                        victims.append(obj)
                    over -= 1
        for v in victims:  # outside the lock: close() forgets itself
            v._evict()

    def forget(self, src: MatteSource) -> None:
        """``src`` closed its file."""
        with self.lock:
            ref = self.order.get(id(src))
            obj = None if ref is None else ref()
            if ref is not None and (obj is None or obj is src):
                self.order.pop(id(src), None)

    def __len__(self) -> int:
        return len(self.order)


_OPEN = _OpenSources()

if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)

#: File extensions read as matte videos (lower case), in order of preference.
VIDEO_EXTENSIONS = (".mp4", ".mkv", ".avi", ".mov", ".webm", ".m4v")
#: File extensions read as matte images in an image folder (lower case).
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".pgm", ".tif", ".tiff")


class MatteSource:
    """One camera's mattes of one sequence. Subclasses: :class:`VideoMattes`, :class:`ImageFolderMattes`.

    Attributes
    ----------
    path : Path
        The video file or image folder.
    num_frames : int
        Number of frames (counted without decoding pixels where the format allows).
    size : (W, H)
        Frame size in pixels.
    expected_shape : (H, W) or None
        When set, every frame read is checked to have this shape (FormatError otherwise).

    ``len(src)``, ``src[i]`` (negative from the end), iteration and :meth:`frames` work on every
    source.
    """

    path: Path
    expected_shape: tuple[int, int] | None = None

    @property
    def num_frames(self) -> int:  # pragma: no cover - abstract
        """Number of frames of the source (what ``len(src)`` returns)."""
        raise NotImplementedError

    @property
    def size(self) -> tuple[int, int]:  # pragma: no cover - abstract
        """``(W, H)``: frame width and height in pixels (note the order: arrays are ``(H, W)``)."""
        raise NotImplementedError

    def read(self, index: int) -> np.ndarray:
        """Frame ``index`` (0-based) as an ``(H, W)`` uint8 array."""
        for frame in self.iter(index, index + 1):
            return frame
        raise FormatError(f"frame {index} is past the end ({self.num_frames} frames)", self.path)

    def iter(self, start: int = 0, stop: int | None = None) -> Iterator[np.ndarray]:  # pragma: no cover
        """Yield frames ``start, start+1, ..., stop-1`` as ``(H, W)`` uint8 arrays."""
        raise NotImplementedError

    def close(self) -> None:
        """Release any open decoder (the source stays usable: it reopens on demand)."""

    def _io_lock(self) -> Any:
        """This process's lock of the source's open file, held while reading and closing it: a
        new one after unpickling or a fork (a lock held by a thread of the parent would never be
        released in the child)."""
        lock, pid = self.__dict__.get("_lock"), os.getpid()
        if lock is None or self.__dict__.get("_lock_pid") != pid:
            with _LOCK_INIT:
                lock = self.__dict__.get("_lock")
                if lock is None or self.__dict__.get("_lock_pid") != pid:
                    lock = self._lock = threading.RLock()
                    self._lock_pid = pid
        return lock

    def _evict(self) -> None:
        """Close the file to keep within :data:`MAX_OPEN_SOURCES`, unless another thread is
        reading it right now (then it stays open)."""
        lock = self._io_lock()
        if lock.acquire(blocking=False):
            try:
                self.close()
            finally:
                lock.release()

    def frames(self, start: int = 0, stop: int | None = None, step: int = 1) -> Iterator[np.ndarray]:
        """Frames ``range(start, stop, step)`` (slice semantics) as ``(H, W)`` uint8 arrays."""
        for i in range(*slice(start, stop, step).indices(len(self))):
            yield self.read(i)

    def __getitem__(self, index: int) -> np.ndarray:
        if isinstance(index, (bool, np.bool_)) or not isinstance(index, (int, np.integer)):
            raise DTypeError(f"{self.path}: frame index must be an int, got {type(index).__name__}")
        n = len(self)
        i = int(index) + n if int(index) < 0 else int(index)
        if not 0 <= i < n:
            raise FrameIndexError(f"{self.path}: frame {index} out of range [0, {n})")
        return self.read(i)

    def __iter__(self) -> Iterator[np.ndarray]:
        return self.iter()

    def _checked(self, frame: np.ndarray, index: int, what: str = "matte") -> np.ndarray:
        """``frame`` after checking its shape against :attr:`expected_shape`."""
        want = self.expected_shape
        if want is not None and frame.shape != want:
            raise FormatError(
                f"frame {index}: {what} is {frame.shape[0]}x{frame.shape[1]} (HxW), expected {want[0]}x{want[1]}",
                self.path,
            )
        return frame

    def __enter__(self) -> MatteSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __len__(self) -> int:
        return self.num_frames

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.path)!r})"


def _check_range(src: MatteSource, start: int, stop: int | None) -> tuple[int, int]:
    n = src.num_frames
    start = int(start)
    if start < 0:
        raise FrameIndexError(f"{src.path}: start frame must be >= 0, got {start}")
    stop = n if stop is None else min(int(stop), n)
    return start, stop


# ------------------------------------------------------------------------------------------
# video
# ------------------------------------------------------------------------------------------


def count_video_frames(path: str | os.PathLike, *, exact: bool = False) -> int:
    """Number of video frames in ``path`` without decoding pixels.

    With ``exact=False`` the container's frame count is used where it records one (mp4/mov do),
    else the packets are counted. With ``exact=True`` the packets are always counted (demuxing
    only: fast, and correct for a file whose index disagrees with its content).
    """
    import av

    path = Path(path)
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise FormatError("no video stream", path)
            stream = container.streams.video[0]
            if not exact and stream.frames and stream.frames > 0:
                return int(stream.frames)
            return sum(1 for pkt in container.demux(stream) if pkt.size and pkt.pts is not None)
    except FormatError:
        raise
    except Exception as exc:  # av.error.InvalidDataError, FileNotFoundError, ...
        raise FormatError(f"cannot read video ({type(exc).__name__}: {exc})", path) from exc


class VideoMattes(MatteSource):
    """Mattes decoded from a gray (or colour: its luma is used) video with PyAV.

    Frames are streamed; :meth:`iter` with ``start > 0`` seeks to the key frame before ``start``
    and decodes forward, and consecutive :meth:`read` calls continue the open decoder, so a
    sequential scan never re-seeks.

    Parameters
    ----------
    path : video file
    expected_shape : (H, W) every frame must have, or None
    exact_count : bool
        Count frames by demuxing instead of trusting the container's frame count.

    The frames are counted when the source is made, so a file that is not a video fails at once
    (FormatError naming it).
    """

    #: forward gaps up to this many frames are decoded through instead of seeking
    SEEK_THRESHOLD = 32

    def __init__(
        self, path: str | os.PathLike, expected_shape: tuple[int, int] | None = None, *, exact_count: bool = False
    ) -> None:
        self.path = Path(path)
        self.exact_count = bool(exact_count)
        self.expected_shape = None if expected_shape is None else (int(expected_shape[0]), int(expected_shape[1]))
        if not self.path.is_file():
            raise FormatError("matte video not found", self.path)
        self._num_frames: int | None = None
        self._size: tuple[int, int] | None = None
        self._first_pts: int | None = None
        self._reset_decoder()
        self.num_frames  # noqa: B018 - count now: a broken file fails here, naming itself

    # --- pickling: never carry an open container into a worker ---------------------------
    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        for k in ("_container", "_frames", "_next", "_pid", "_lock", "_lock_pid"):
            state.pop(k, None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._reset_decoder()

    def _reset_decoder(self) -> None:
        self._pid = os.getpid()
        _LIVE_VIDEOS.add(self)
        self._container = None
        self._frames: Iterator | None = None
        self._next = -1  # index of the frame the open decoder yields next (-1: none open)

    def _abandon(self) -> None:
        """Forget an open decoder inherited through fork without touching it."""
        if self._container is not None or self._frames is not None:
            _ABANDONED.append((self._container, self._frames))
        self._container = None
        self._frames = None
        self._next = -1
        self._pid = os.getpid()

    def close(self) -> None:
        """Close the open decoder, if any; the source stays usable (the next read reopens the
        file and seeks). A decoder inherited through ``fork`` is abandoned, never touched."""
        if getattr(self, "_pid", os.getpid()) != os.getpid():  # inherited through fork
            self._abandon()
            return
        with self._io_lock():
            if self._container is not None:
                try:
                    self._container.close()
                except Exception:  # pragma: no cover
                    pass
            self._container = None
            self._frames = None
            self._next = -1
        _OPEN.forget(self)

    def __del__(self) -> None:  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass

    # --- metadata --------------------------------------------------------------------------
    def _open(self):
        import av

        threads = decoder_threads()  # an invalid DEEPFUSE_NUM_THREADS: ArgumentError naming it
        try:
            container = av.open(str(self.path))
        except Exception as exc:
            raise FormatError(f"cannot open video ({type(exc).__name__}: {exc})", self.path) from exc
        if not container.streams.video:
            container.close()
            raise FormatError("no video stream", self.path)
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        stream.thread_count = threads  # PyAV's automatic count is one thread per core
        return container, stream

    @property
    def num_frames(self) -> int:
        """Number of video frames, counted once without decoding pixels
        (:func:`count_video_frames`, ``exact=exact_count``); FormatError for an unreadable file."""
        if self._num_frames is None:
            self._num_frames = count_video_frames(self.path, exact=self.exact_count)
        return self._num_frames

    @property
    def size(self) -> tuple[int, int]:
        """``(W, H)`` in pixels of the video stream (read from its codec, once); FormatError when
        the file does not open or has no video stream."""
        if self._size is None:
            container, stream = self._open()
            try:
                self._size = (int(stream.codec_context.width), int(stream.codec_context.height))
            finally:
                container.close()
        return self._size

    # --- decoding --------------------------------------------------------------------------
    @staticmethod
    def _gray(frame) -> np.ndarray:
        return frame_to_gray(frame)

    def _frame_duration(self, stream) -> float:
        rate = stream.average_rate or stream.guessed_rate or stream.base_rate
        if not rate:
            return 0.0
        return float(1 / (Fraction(rate) * Fraction(stream.time_base)))

    def _start_at(self, index: int) -> None:
        """Open the decoder positioned so that the next yielded frame is ``index``; a decoding
        error on the way is a FormatError naming the file and the frame that failed."""
        at = [-1]  # the frame being decoded (-1: none yet)
        try:
            self._seek_to(index, at)
        except DeepfuseError:  # FormatError naming the file, ArgumentError naming DEEPFUSE_NUM_THREADS
            raise
        except Exception as exc:  # av.error.InvalidDataError, ...
            self.close()
            where = f"frame {at[0]}" if at[0] >= 0 else "the video while opening it"
            raise FormatError(
                f"cannot decode {where} (seeking to frame {index}; {type(exc).__name__}: {exc})", self.path
            ) from exc

    def _seek_to(self, index: int, at: list[int]) -> None:
        """The body of :meth:`_start_at`; ``at[0]`` follows the frame being decoded."""
        self.close()
        container, stream = self._open()
        self._container = container
        frames = container.decode(stream)
        skip = index
        if index > 0:
            dur = self._frame_duration(stream)
            if self._first_pts is None:
                at[0] = 0
                first = next(frames, None)
                self._first_pts = 0 if first is None or first.pts is None else int(first.pts)
            if dur > 0 and stream.time_base is not None:
                target = self._first_pts + index * dur
                try:
                    container.seek(int(math.floor(target - dur / 2)), stream=stream, backward=True, any_frame=False)
                    frames = container.decode(stream)
                    first = next(frames, None)
                    if first is None or first.pts is None:
                        raise ValueError("no frame after seek")
                    got = int(round((int(first.pts) - self._first_pts) / dur))
                    if got > index:
                        raise ValueError(f"seek landed on frame {got} > {index}")
                    skip = index - got - 1
                    if skip < 0:  # the first decoded frame is the one wanted
                        self._frames = _prepend(first, frames)
                        self._next = index
                        return
                except Exception as exc:  # fall back to decoding from the start
                    log.debug("%s: seek to frame %d failed (%s); decoding from the start", self.path, index, exc)
                    self.close()
                    container, stream = self._open()
                    self._container = container
                    frames = container.decode(stream)
                    skip = index
            else:  # pragma: no cover - unknown rate: decode from the start
                self.close()
                container, stream = self._open()
                self._container = container
                frames = container.decode(stream)
                skip = index
        for n in range(skip):
            at[0] = index - skip + n
            if next(frames, None) is None:
                break
        self._frames = frames
        self._next = index

    def _decode(self) -> Any:
        """The next raw frame of the open decoder (None at the end of the stream, which closes it)."""
        assert self._frames is not None
        at = self._next  # before close() forgets it
        try:
            frame = next(self._frames, None)
        except Exception as exc:
            self.close()
            where = f"frame {at}" if at >= 0 else "the video while opening it"
            raise FormatError(f"cannot decode {where} ({type(exc).__name__}: {exc})", self.path) from exc
        if frame is None:
            self.close()
        else:
            self._next += 1
        return frame

    def _next_frame(self) -> np.ndarray | None:
        frame = self._decode()
        return None if frame is None else self._gray(frame)

    def _skip_to(self, index: int) -> None:
        """Decode (without converting) through the open decoder up to frame ``index``."""
        while self._frames is not None and self._next < index:
            if self._decode() is None:
                return

    def read(self, index: int) -> np.ndarray:
        """Frame ``index`` (0-based) as an ``(H, W)`` uint8 gray array (the luma, full range).

        Continues the open decoder when ``index`` is the next frame or at most
        :attr:`SEEK_THRESHOLD` ahead, else seeks. FrameIndexError (an IndexError) outside
        ``[0, num_frames)``; FormatError naming the file for a decoding error, a video shorter than
        its count, or a frame whose shape is not ``expected_shape``."""
        index = int(index)
        if index < 0 or index >= self.num_frames:
            raise FrameIndexError(f"{self.path}: frame {index} out of range [0, {self.num_frames})")
        if self._pid != os.getpid():  # forked without the at-fork hook (defensive)
            self._abandon()
        with self._io_lock():  # not closed under us to keep within MAX_OPEN_SOURCES
            if self._frames is not None and 0 <= self._next < index <= self._next + self.SEEK_THRESHOLD:
                self._skip_to(index)  # a short forward gap (strided reads): decode through, no seek
            if self._frames is None or self._next != index:
                self._start_at(index)
            arr = self._next_frame()
            if self._container is not None:  # still open (not at the end of the stream)
                _OPEN.touch(self)
        if arr is None:
            raise FormatError(f"video ends before frame {index} (container claims {self.num_frames} frames)", self.path)
        return self._checked(arr, index, "video frame")

    def iter(self, start: int = 0, stop: int | None = None) -> Iterator[np.ndarray]:
        """Yield frames ``start, start+1, ..., stop-1`` as ``(H, W)`` uint8 arrays; ``stop`` (None:
        the end) is clipped to :attr:`num_frames`, a negative ``start`` raises FrameIndexError (an
        IndexError). At most one seek (to ``start``), then sequential decoding; errors as
        :meth:`read`."""
        start, stop = _check_range(self, start, stop)
        i = start
        while i < stop:
            yield self.read(i)
            i += 1


#: 8-bit formats whose first plane is the luma, stored row by row.
_LUMA_FORMATS = {
    "gray", "yuv420p", "yuvj420p", "yuv422p", "yuvj422p", "yuv444p", "yuvj444p", "yuv440p",
    "yuvj440p", "yuv411p", "yuv410p", "nv12", "nv21", "nv16", "yuva420p", "yuva444p",
}  # fmt: skip
#: Limited-range ("MPEG", 16..235) luma to full range 0..255, as swscale converts to gray.
_LIMITED_TO_FULL = np.clip(np.round((np.arange(256) - 16) * (255.0 / 219.0)), 0, 255).astype(np.uint8)
_RGB_FORMATS = {
    "rgb24": (0, 1, 2),
    "bgr24": (2, 1, 0),
    "rgba": (0, 1, 2),
    "bgra": (2, 1, 0),
    "argb": (1, 2, 3),
    "abgr": (3, 2, 1),
}


def frame_to_gray(frame) -> np.ndarray:
    """A decoded PyAV video frame -> (H, W) uint8 gray, full range (0 = black, 255 = white).

    For YUV and gray frames the luma plane is read directly (limited-range video expanded to
    0..255 exactly as ``to_ndarray(format="gray")`` does); this avoids libswscale, whose worker
    threads do not survive ``fork`` (a swscale context created before a DataLoader forks would
    deadlock the workers) and is faster. RGB frames use BT.601 luma; other formats fall back to
    PyAV's conversion.
    """
    name = frame.format.name
    if name in _LUMA_FORMATS:
        plane = frame.planes[0]
        h, w = frame.height, frame.width
        y = np.frombuffer(plane, dtype=np.uint8).reshape(-1, plane.line_size)[:h, :w]
        full = name == "gray" or name.startswith("yuvj") or int(getattr(frame, "color_range", 0) or 0) == 2
        return np.ascontiguousarray(y) if full else _LIMITED_TO_FULL[y]
    if name in _RGB_FORMATS:
        arr = frame.to_ndarray()
        r, g, b = (arr[..., i].astype(np.float32) for i in _RGB_FORMATS[name])
        return np.clip(np.round(0.299 * r + 0.587 * g + 0.114 * b), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(frame.to_ndarray(format="gray"), dtype=np.uint8)


def _prepend(first, rest):
    yield first
    yield from rest


# ------------------------------------------------------------------------------------------
# image folders
# ------------------------------------------------------------------------------------------


_NUMBERED = re.compile(r"^(.*?)(\d+)(\D*)$")


def _image_error(exc: Exception, p: Path) -> FormatError:
    """The FormatError for an image file that Pillow cannot open or decode."""
    return FormatError(f"cannot read matte image ({type(exc).__name__}: {exc})", p)


def _check_numbering(names: list[str], folder: Path) -> None:
    """FormatError naming ``folder`` where numbered frame images (``000000.png``, ``img_12.png``:
    one common prefix and extension) skip or repeat a number: the images are taken in order, so a
    missing one would silently shift every later frame of the camera. Names without one common
    numbering pattern are not checked."""
    found = [_NUMBERED.match(n) for n in names]
    parts = [m for m in found if m is not None]
    if len(names) < 2 or len(parts) != len(names):
        return
    if len({(m.group(1).lower(), m.group(3).lower()) for m in parts}) != 1:
        return
    nums = [int(m.group(2)) for m in parts]
    seen: dict[int, str] = {}
    for n, name in zip(nums, names):
        if n in seen:
            raise FormatError(f"matte images {seen[n]} and {name} have the same frame number {n}", folder)
        seen[n] = name
    missing = sorted(set(range(min(nums), max(nums) + 1)) - set(nums))
    if missing:
        width = len(parts[0].group(2))
        pre, ext = parts[0].group(1), parts[0].group(3)
        shown = ", ".join(f"{pre}{k:0{width}d}{ext}" for k in missing[:8]) + (", ..." if len(missing) > 8 else "")
        raise FormatError(
            f"matte image folder lacks {len(missing)} numbered frame image(s) between {names[0]} and "
            f"{names[-1]}: frame number(s) {', '.join(str(k) for k in missing[:8])}"
            f"{', ...' if len(missing) > 8 else ''} ({shown}); the images are taken in order, so every "
            "later frame of this camera would be shifted: restore the missing file(s)",
            folder,
        )


class ImageFolderMattes(MatteSource):
    """Mattes stored as one image per frame in a folder, in natural sort order of the names."""

    def __init__(self, path: str | os.PathLike, expected_shape: tuple[int, int] | None = None) -> None:
        self.path = Path(path)
        self.expected_shape = None if expected_shape is None else (int(expected_shape[0]), int(expected_shape[1]))
        if not self.path.is_dir():
            raise FormatError("matte image folder not found", self.path)
        self._files: list[str] | None = None
        self._size: tuple[int, int] | None = None

    @property
    def files(self) -> list[str]:
        """Sorted image file names (not full paths)."""
        if self._files is None:
            names = [
                e.name
                for e in os.scandir(self.path)
                if e.is_file() and os.path.splitext(e.name)[1].lower() in IMAGE_EXTENSIONS
            ]
            names = sorted(names, key=natural_key)
            _check_numbering(names, self.path)
            self._files = names
        return self._files

    @property
    def num_frames(self) -> int:
        """Number of image files (:attr:`files`; FormatError when numbered frames are missing or
        repeated)."""
        return len(self.files)

    @property
    def size(self) -> tuple[int, int]:
        """``(W, H)`` in pixels of the first image (read once); FormatError when the folder holds
        no images."""
        if self._size is None:
            if not self.files:
                raise FormatError("matte image folder holds no images", self.path)
            from PIL import Image

            p = self.path / self.files[0]
            try:
                with Image.open(p) as im:
                    self._size = (int(im.width), int(im.height))
            except Exception as exc:
                raise _image_error(exc, p) from exc
        return self._size

    def read(self, index: int) -> np.ndarray:
        """Frame ``index`` (0-based, the ``index``-th file of :attr:`files`) as an ``(H, W)``
        uint8 array: 16-bit images (and 32-bit integer ones, such as Pillow makes of a 16-bit PGM,
        whose values must lie in 0..65535) scaled from 0..65535 to 0..255 unless they hold only 0
        and 1 (a 0/1 mask, foreground 255, as for integer ``.mat`` masks), 1-bit ones to 0/255,
        floating-point ones as float masks are (values in [0, 1] scaled by 255, others clipped to
        0..255), colour converted to luma. FrameIndexError (an IndexError) outside
        ``[0, num_frames)``; FormatError naming the file when it does not decode, its values are
        out of range or its shape is not ``expected_shape``."""
        index = int(index)
        if index < 0 or index >= self.num_frames:
            raise FrameIndexError(f"{self.path}: frame {index} out of range [0, {self.num_frames})")
        p = self.path / self.files[index]
        return self._checked(self._load(p, index), index)

    @staticmethod
    def _load(p: Path, index: int) -> np.ndarray:
        """One image file -> (H, W) uint8 (see :meth:`read`)."""
        from PIL import Image

        try:
            with Image.open(p) as im:
                if im.mode in ("I;16", "I;16B", "I;16L", "I"):
                    arr = np.asarray(im, dtype=np.float64)
                    lo, hi = (float(arr.min()), float(arr.max())) if arr.size else (0.0, 0.0)
                    if lo < 0 or hi > 65535:
                        raise FormatError(
                            f"frame {index}: matte values {lo:.0f}..{hi:.0f} outside 0..65535 "
                            f"(integer images are read as 16-bit)",
                            p,
                        )
                    if hi <= 1:  # a 0/1 mask (or all 0), as for integer .mat masks
                        return np.ascontiguousarray(arr, dtype=np.uint8) * np.uint8(255)
                    return np.ascontiguousarray(np.round(arr * (255.0 / 65535.0)), dtype=np.uint8)
                if im.mode == "1":
                    return np.ascontiguousarray(np.asarray(im, dtype=np.uint8) * 255)
                if im.mode == "F":
                    return _to_matte_uint8(np.asarray(im, dtype=np.float64), False, p, index)
                return np.ascontiguousarray(np.asarray(im.convert("L"), dtype=np.uint8))
        except FormatError:
            raise
        except Exception as exc:
            raise _image_error(exc, p) from exc

    def iter(self, start: int = 0, stop: int | None = None) -> Iterator[np.ndarray]:
        """Yield frames ``start, start+1, ..., stop-1`` as ``(H, W)`` uint8 arrays; ``stop`` (None:
        the end) is clipped to :attr:`num_frames`, a negative ``start`` raises FrameIndexError (an
        IndexError). Errors as :meth:`read`."""
        start, stop = _check_range(self, start, stop)
        for i in range(start, stop):
            yield self.read(i)


# ------------------------------------------------------------------------------------------
# MATLAB v7.3 masks (Human3.6M)
# ------------------------------------------------------------------------------------------


def _to_matte_uint8(arr: np.ndarray, logical: bool, path: Path, index: int) -> np.ndarray:
    """(H, W) mask of any supported dtype -> uint8 with foreground 255 (0/1 and bool masks scaled)."""
    if arr.dtype == np.bool_:
        return arr.astype(np.uint8) * np.uint8(255)
    if np.issubdtype(arr.dtype, np.floating):
        if not np.all(np.isfinite(arr)):
            raise FormatError(f"frame {index}: matte holds non-finite values", path)
        hi = float(arr.max()) if arr.size else 0.0
        scale = 255.0 if hi <= 1.0 else 1.0
        return np.clip(np.rint(arr * scale), 0, 255).astype(np.uint8)
    if np.issubdtype(arr.dtype, np.integer):
        hi = int(arr.max()) if arr.size else 0
        lo = int(arr.min()) if arr.size else 0
        if logical:  # MATLAB logical, stored as 0/1
            return (arr != 0).astype(np.uint8) * np.uint8(255)
        if lo < 0 or hi > 255:  # before the 0/1 rule: a -1 is not foreground
            raise FormatError(f"frame {index}: matte values {lo}..{hi} outside 0..255", path)
        if hi <= 1:  # a 0/1 mask
            return (arr != 0).astype(np.uint8) * np.uint8(255)
        return arr.astype(np.uint8)
    raise FormatError(f"frame {index}: matte has unsupported dtype {arr.dtype}", path)


def _matlab_class(obj: Any) -> str:
    c = obj.attrs.get("MATLAB_class", b"")
    return c.decode("ascii", "replace") if isinstance(c, bytes) else str(c)


class MatMattes(MatteSource):
    """Masks of one camera of one sequence from a MATLAB v7.3 ``.mat`` (HDF5, 512-byte userblock).

    The file holds a dataset ``Masks`` of HDF5 object references, one per frame (MATLAB cell array,
    shape (N, 1) or (1, N)); each referenced array is the (H, W) mask stored transposed, i.e. with
    HDF5 shape (W, H), as MATLAB writes column-major data. A plain numeric ``Masks`` of HDF5 shape
    (N, W, H) (an H x W x N MATLAB array) is accepted too. Frames come back (H, W) uint8 with
    foreground 255 (MATLAB ``logical`` 0/1 masks are scaled by 255).

    The HDF5 file stays open between reads; it is reopened after pickling and after a fork (a
    handle is never shared with a child process).
    """

    def __init__(self, path: str | os.PathLike, expected_shape: tuple[int, int] | None = None) -> None:
        self.path = Path(path)
        self.expected_shape = None if expected_shape is None else (int(expected_shape[0]), int(expected_shape[1]))
        self._handle: Any = None
        self._pid = os.getpid()
        self._refs: np.ndarray | None = None  # HDF5 references: valid for the open handle only
        self._numeric = False
        self._n = 0
        self._size: tuple[int, int] | None = None
        self._open()

    def _check_file(self) -> None:
        import h5py

        if not self.path.is_file():
            raise FormatError("matte file not found", self.path)
        if not h5py.is_hdf5(str(self.path)):
            with open(self.path, "rb") as fh:
                head = fh.read(20)
            kind = " (a MATLAB v5 MAT-file; save with -v7.3)" if head.startswith(b"MATLAB 5.0") else ""
            raise FormatError(f"not a MATLAB v7.3 (HDF5) file{kind}", self.path)

    def _open(self) -> Any:
        import h5py

        if self._handle is not None and self._pid == os.getpid():
            _OPEN.touch(self)  # the most recently read
            return self._handle
        self._handle = None  # after a fork, never reuse the parent's HDF5 handle
        self._check_file()
        try:
            f = h5py.File(self.path, "r")
        except OSError as exc:
            raise FormatError(f"cannot open as HDF5 ({exc})", self.path) from exc
        try:
            self._index_masks(f)
        except FormatError:
            f.close()
            raise
        self._handle = f
        self._pid = os.getpid()
        _OPEN.touch(self)
        return f

    def _index_masks(self, f: Any) -> None:
        """Find the per-frame masks of an open file (references or a numeric array)."""
        import h5py

        if "Masks" not in f or not isinstance(f["Masks"], h5py.Dataset):
            raise FormatError(f"no dataset 'Masks' (file has {list(f.keys())})", self.path)
        ds = f["Masks"]
        if h5py.check_dtype(ref=ds.dtype) is h5py.Reference:
            refs = ds[()]
            if refs.ndim > 2 or (refs.ndim == 2 and 1 not in refs.shape):
                raise FormatError(
                    f"'Masks': expected a (N, 1) cell array of references, got shape {refs.shape}", self.path
                )
            self._refs, self._numeric, self._n = refs.reshape(-1), False, int(refs.size)
        elif ds.ndim == 3 and (np.issubdtype(ds.dtype, np.number) or ds.dtype == np.bool_):
            self._refs, self._numeric, self._n = None, True, int(ds.shape[0])
        else:
            raise FormatError(
                f"'Masks': expected object references (one per frame), got dtype {ds.dtype} shape {ds.shape}",
                self.path,
            )

    def close(self) -> None:
        """Close the HDF5 file (not one inherited through ``fork``); the source stays usable:
        the next read reopens it."""
        with self._io_lock():
            h, self._handle = self._handle, None
            if h is not None and self._pid == os.getpid():
                try:
                    h.close()
                except Exception:  # pragma: no cover - closing a broken handle
                    pass
        _OPEN.forget(self)

    def __del__(self) -> None:  # pragma: no cover - interpreter shutdown order
        try:
            self.close()
        except Exception:
            pass

    @property
    def num_frames(self) -> int:
        """Number of masks in ``Masks`` (found when the file was opened)."""
        return self._n

    @property
    def size(self) -> tuple[int, int]:
        """``(W, H)`` in pixels of the first mask (read once, after undoing MATLAB's transpose);
        FormatError when ``Masks`` holds no frames or the first one does not read."""
        if self._size is None:
            if self._n == 0:
                raise FormatError("'Masks' holds no frames", self.path)
            with self._io_lock():
                raw = self._raw2d(0)[0]
            w, h = raw.shape  # stored (W, H): MATLAB is column-major
            self._size = (int(w), int(h))
        return self._size

    def _raw2d(self, index: int) -> tuple[np.ndarray, bool]:
        """:meth:`_raw`, with FormatError unless the stored array is 2-D."""
        raw, logical = self._raw(index)
        if raw.ndim != 2:
            raise FormatError(f"'Masks'[{index}]: expected a 2-D mask, got shape {raw.shape}", self.path)
        return raw, logical

    def _raw(self, index: int) -> tuple[np.ndarray, bool]:
        """The stored (W, H) array of frame ``index`` and whether it is a MATLAB logical."""
        import h5py

        f = self._open()
        try:
            if self._numeric:
                ds = f["Masks"]
                return np.asarray(ds[index]), _matlab_class(ds) == "logical"
            assert self._refs is not None  # _open indexed the references of a non-numeric 'Masks'
            ref = self._refs[index]
            if not ref:
                raise FormatError(f"'Masks'[{index}]: null object reference", self.path)
            obj = f[ref]
            if not isinstance(obj, h5py.Dataset):
                raise FormatError(
                    f"'Masks'[{index}]: reference points to a {type(obj).__name__}, not an array", self.path
                )
            if obj.attrs.get("MATLAB_empty", 0):
                raise FormatError(f"'Masks'[{index}]: empty array", self.path)
            return np.asarray(obj[()]), _matlab_class(obj) == "logical"
        except FormatError:
            raise
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise FormatError(f"'Masks'[{index}]: cannot read ({exc})", self.path) from exc

    def read(self, index: int) -> np.ndarray:
        """Frame ``index`` (0-based) as (H, W) uint8, foreground 255."""
        index = int(index)
        if index < 0 or index >= self._n:
            raise FrameIndexError(f"{self.path}: frame {index} out of range [0, {self._n})")
        with self._io_lock():  # not closed under us to keep within MAX_OPEN_SOURCES
            raw, logical = self._raw2d(index)
        mask = np.ascontiguousarray(raw.T)  # MATLAB column-major: HDF5 (W, H) -> (H, W)
        want = self.expected_shape
        if want is not None and mask.shape != want:
            raise FormatError(
                f"'Masks'[{index}]: mask is {mask.shape[0]}x{mask.shape[1]} (HxW) after transposing the stored "
                f"{raw.shape}, expected {want[0]}x{want[1]}",
                self.path,
            )
        return _to_matte_uint8(mask, logical, self.path, index)

    def iter(self, start: int = 0, stop: int | None = None) -> Iterator[np.ndarray]:
        """Yield frames ``start, start+1, ..., stop-1`` as ``(H, W)`` uint8 arrays; ``stop`` (None:
        the end) is clipped to :attr:`num_frames`, a negative ``start`` raises FrameIndexError (an
        IndexError). Errors as :meth:`read`."""
        start, stop = _check_range(self, start, stop)
        for i in range(start, stop):
            yield self.read(i)

    def __getstate__(self) -> dict:
        d = self.__dict__.copy()
        d["_handle"] = None
        d["_refs"] = None  # h5py references do not pickle; re-read on reopening
        d.pop("_lock", None)
        d.pop("_lock_pid", None)
        return d

    def __setstate__(self, d: dict) -> None:
        self.__dict__.update(d)
        self._pid = -1  # forces a reopen on first use

    def __repr__(self) -> str:
        return f"MatMattes({str(self.path)!r}, num_frames={self.num_frames})"


# ------------------------------------------------------------------------------------------
# discovery
# ------------------------------------------------------------------------------------------


def open_mattes(
    path: str | os.PathLike, expected_shape: tuple[int, int] | None = None, *, exact_count: bool = False
) -> MatteSource:
    """A :class:`MatteSource` for an image folder, a ``.mat`` file (:class:`MatMattes`) or a video.

    expected_shape : (H, W) every frame must have (checked on read), or None.
    exact_count : count video frames by demuxing (see :class:`VideoMattes`).
    """
    p = Path(path)
    if p.is_dir():
        return ImageFolderMattes(p, expected_shape)
    if p.suffix.lower() == ".mat":
        return MatMattes(p, expected_shape)
    if p.is_file():
        return VideoMattes(p, expected_shape, exact_count=exact_count)
    raise FormatError("matte video or image folder not found", p)


def find_matte_source(seq_dir: str | os.PathLike | None, subject: int, seq: str, camera: int) -> Path | None:
    """Find camera ``camera``'s (1-based) mattes in ``seq_dir`` (``mattes/S{N}/{seq}``).

    Names are matched case-insensitively: ``TC_S{N}_{seq}_cam{K}`` with a video extension, or a
    folder of that name, or a folder ``cam{K}``. A video wins over a folder (with a warning
    naming both: one of them is likely stale). Returns None if none.
    """
    if seq_dir is None:
        return None
    d = Path(seq_dir)
    if not d.is_dir():
        return None
    stem = f"tc_s{int(subject)}_{seq}_cam{int(camera)}".lower()
    videos, folders = [], []
    for e in os.scandir(d):
        name = e.name.lower()
        base, ext = os.path.splitext(name)
        if e.is_file() and ext in VIDEO_EXTENSIONS and base == stem:
            videos.append(Path(e.path))
        elif e.is_dir() and name in (stem, f"cam{int(camera)}"):
            folders.append(Path(e.path))
    if videos:
        video = sorted(videos, key=lambda p: VIDEO_EXTENSIONS.index(p.suffix.lower()))[0]
        if folders or len(videos) > 1:
            others = sorted(str(p) for p in [*videos, *folders] if p != video)
            log.warning(
                "%s: camera %d has several matte sources (%s); reading the video %s (delete the others if "
                "they are stale, e.g. left by an earlier deepfuse synth into the same folder)",
                d, int(camera), ", ".join(others), video.name,
            )  # fmt: skip
        return video
    if folders:
        return sorted(folders, key=lambda p: (p.name.lower() != stem, p.name))[0]
    return None
