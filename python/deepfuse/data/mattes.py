"""Silhouette mattes from gray videos or image folders (TotalCapture layout, docs/data.md).

Each camera's mattes of one sequence are a *matte source*:

* a video ``mattes/S{N}/{seq}/TC_S{N}_{seq}_cam{K}.mp4`` (any container PyAV reads: mp4, mkv,
  avi, ...), decoded to gray ``uint8`` (the luma plane), streamed and seekable; or
* an image folder ``mattes/S{N}/{seq}/TC_S{N}_{seq}_cam{K}/`` (also accepted: ``cam{K}/``) of one
  image per frame (PNG, JPEG, BMP, PGM, TIFF), taken in natural sort order of the file names
  (``frame_000001.png``, ``000002.png``, ``img10.png`` after ``img9.png``, ...).

Every frame comes back as an ``(H, W)`` ``uint8`` array (values 0..255; foreground is
``>= 128`` by the library's convention). Sources open their files lazily and are picklable, so a
reader holding them can be handed to PyTorch DataLoader workers; an open decoder is dropped on
pickling and reopened on first use in the worker.
"""

from __future__ import annotations

import logging
import math
import os
import re
from collections.abc import Iterator
from fractions import Fraction
from pathlib import Path

import numpy as np

from ..errors import FormatError

__all__ = [
    "VIDEO_EXTENSIONS",
    "IMAGE_EXTENSIONS",
    "MatteSource",
    "VideoMattes",
    "ImageFolderMattes",
    "open_mattes",
    "find_matte_source",
    "count_video_frames",
    "natural_key",
    "frame_to_gray",
]

log = logging.getLogger(__name__)

# Decoders open when the process forks (PyTorch DataLoader workers) must not be used, closed or
# freed in the child: their codec threads do not exist there and any of those would deadlock.
# After a fork the child abandons them (keeps a reference forever, never touches them) and every
# source reopens its file on next use.
_LIVE_VIDEOS: weakref.WeakSet[VideoMattes] = None  # type: ignore[assignment]
_ABANDONED: list = []


def _after_fork_in_child() -> None:
    for v in list(_LIVE_VIDEOS or ()):
        v._abandon()


import weakref  # noqa: E402

_LIVE_VIDEOS = weakref.WeakSet()
if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)

VIDEO_EXTENSIONS = (".mp4", ".mkv", ".avi", ".mov", ".webm", ".m4v")
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".pgm", ".tif", ".tiff")


def natural_key(name: str) -> tuple:
    """Sort key that orders embedded integers numerically (``img9`` before ``img10``)."""
    return tuple(int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name))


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
    """

    path: Path

    @property
    def num_frames(self) -> int:  # pragma: no cover - abstract
        raise NotImplementedError

    @property
    def size(self) -> tuple[int, int]:  # pragma: no cover - abstract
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
        raise IndexError(f"{src.path}: start frame must be >= 0, got {start}")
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
    exact_count : bool
        Count frames by demuxing instead of trusting the container's frame count.
    """

    def __init__(self, path: str | os.PathLike, *, exact_count: bool = False) -> None:
        self.path = Path(path)
        self.exact_count = bool(exact_count)
        if not self.path.is_file():
            raise FormatError("matte video not found", self.path)
        self._num_frames: int | None = None
        self._size: tuple[int, int] | None = None
        self._first_pts: int | None = None
        self._reset_decoder()

    # --- pickling: never carry an open container into a worker ---------------------------
    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        for k in ("_container", "_frames", "_next", "_pid"):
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
        if getattr(self, "_pid", os.getpid()) != os.getpid():  # inherited through fork
            self._abandon()
            return
        if self._container is not None:
            try:
                self._container.close()
            except Exception:  # pragma: no cover
                pass
        self._container = None
        self._frames = None
        self._next = -1

    def __del__(self) -> None:  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass

    # --- metadata --------------------------------------------------------------------------
    def _open(self):
        import av

        try:
            container = av.open(str(self.path))
        except Exception as exc:
            raise FormatError(f"cannot open video ({type(exc).__name__}: {exc})", self.path) from exc
        if not container.streams.video:
            container.close()
            raise FormatError("no video stream", self.path)
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        return container, stream

    @property
    def num_frames(self) -> int:
        if self._num_frames is None:
            self._num_frames = count_video_frames(self.path, exact=self.exact_count)
        return self._num_frames

    @property
    def size(self) -> tuple[int, int]:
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
        """Open the decoder positioned so that the next yielded frame is ``index``."""
        self.close()
        container, stream = self._open()
        self._container = container
        frames = container.decode(stream)
        skip = index
        if index > 0:
            dur = self._frame_duration(stream)
            if self._first_pts is None:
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
        for _ in range(skip):
            if next(frames, None) is None:
                break
        self._frames = frames
        self._next = index

    def _next_frame(self) -> np.ndarray | None:
        assert self._frames is not None
        try:
            frame = next(self._frames, None)
        except Exception as exc:
            self.close()
            raise FormatError(f"cannot decode frame {self._next} ({type(exc).__name__}: {exc})", self.path) from exc
        if frame is None:
            self.close()
            return None
        self._next += 1
        return self._gray(frame)

    def read(self, index: int) -> np.ndarray:
        index = int(index)
        if index < 0 or index >= self.num_frames:
            raise IndexError(f"{self.path}: frame {index} out of range [0, {self.num_frames})")
        if self._pid != os.getpid():  # forked without the at-fork hook (defensive)
            self._abandon()
        if self._frames is None or self._next != index:
            self._start_at(index)
        arr = self._next_frame()
        if arr is None:
            raise FormatError(f"video ends before frame {index} (container claims {self.num_frames} frames)", self.path)
        return arr

    def iter(self, start: int = 0, stop: int | None = None) -> Iterator[np.ndarray]:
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


class ImageFolderMattes(MatteSource):
    """Mattes stored as one image per frame in a folder, in natural sort order of the names."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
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
            self._files = sorted(names, key=natural_key)
        return self._files

    @property
    def num_frames(self) -> int:
        return len(self.files)

    @property
    def size(self) -> tuple[int, int]:
        if self._size is None:
            if not self.files:
                raise FormatError("matte image folder holds no images", self.path)
            from PIL import Image

            with Image.open(self.path / self.files[0]) as im:
                self._size = (int(im.width), int(im.height))
        return self._size

    def read(self, index: int) -> np.ndarray:
        from PIL import Image

        index = int(index)
        if index < 0 or index >= self.num_frames:
            raise IndexError(f"{self.path}: frame {index} out of range [0, {self.num_frames})")
        p = self.path / self.files[index]
        try:
            with Image.open(p) as im:
                if im.mode in ("I;16", "I;16B", "I;16L", "I"):
                    arr = np.asarray(im, dtype=np.float64)
                    top = 65535.0 if im.mode.startswith("I;16") else max(float(arr.max()), 1.0)
                    return np.ascontiguousarray(np.round(arr * (255.0 / top)), dtype=np.uint8)
                if im.mode == "1":
                    return np.ascontiguousarray(np.asarray(im, dtype=np.uint8) * 255)
                return np.ascontiguousarray(np.asarray(im.convert("L"), dtype=np.uint8))
        except FormatError:
            raise
        except Exception as exc:
            raise FormatError(f"cannot read matte image ({type(exc).__name__}: {exc})", p) from exc

    def iter(self, start: int = 0, stop: int | None = None) -> Iterator[np.ndarray]:
        start, stop = _check_range(self, start, stop)
        for i in range(start, stop):
            yield self.read(i)


# ------------------------------------------------------------------------------------------
# discovery
# ------------------------------------------------------------------------------------------


def open_mattes(path: str | os.PathLike, *, exact_count: bool = False) -> MatteSource:
    """A :class:`MatteSource` for a video file or an image folder."""
    p = Path(path)
    if p.is_dir():
        return ImageFolderMattes(p)
    if p.is_file():
        return VideoMattes(p, exact_count=exact_count)
    raise FormatError("matte video or image folder not found", p)


def find_matte_source(seq_dir: str | os.PathLike | None, subject: int, seq: str, camera: int) -> Path | None:
    """Find camera ``camera``'s (1-based) mattes in ``seq_dir`` (``mattes/S{N}/{seq}``).

    Names are matched case-insensitively: ``TC_S{N}_{seq}_cam{K}`` with a video extension, or a
    folder of that name, or a folder ``cam{K}``. A video wins over a folder. Returns None if none.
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
        return sorted(videos, key=lambda p: VIDEO_EXTENSIONS.index(p.suffix.lower()))[0]
    if folders:
        return sorted(folders, key=lambda p: (p.name.lower() != stem, p.name))[0]
    return None
