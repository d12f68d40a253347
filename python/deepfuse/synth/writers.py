"""Writers for the real TotalCapture file formats (docs/data.md).

Every text writer is deterministic (``\\n`` line ends; fixed-point ``%.6f``-style numbers, except
the ``.sensors`` files, which are written in the real files' ``%g`` style: at most 6 significant
digits, exponents for small values such as ``-9.55448e-05``) and writes atomically (temporary
file + rename), so a killed run leaves no half-written file.

Unit and frame conversions happen here, from the generator's canonical world (z up, mm):

* Vicon world (y up): ``vicon = (x, z, -y)`` of canonical (``_rot.CANON_TO_VICON``);
* joint positions in **inches** (``mm / 25.4``); camera translations in **metres**;
* quaternions: ``.sensors`` files are w-x-y-z, calibration and ``gt_skel_gbl_ori`` files x-y-z-w
  (the ``gt_skel_gbl_ori`` quaternions with ``w >= 0``).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from .._atomic import atomic_write_text as _atomic_write_text
from ..errors import ArgumentError
from ..geometry import Camera
from ..skeleton import IMU_NAMES, TC_JOINTS
from ._rot import CANON_TO_VICON, Q_CANON_TO_VICON, qmul

__all__ = [
    "MM_PER_INCH",
    "atomic_write_text",
    "write_calibration",
    "write_sensors",
    "write_imu_calib",
    "write_gt_positions",
    "write_gt_orientations",
    "MatteVideoWriter",
    "MattePngWriter",
    "camera_to_vicon",
    "choose_codec",
]

#: Millimetres per inch (Vicon files are in inches).
MM_PER_INCH = 25.4


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` (ASCII, ``\n`` newlines) to ``path`` through a temporary file and a rename."""
    _atomic_write_text(path, text, encoding="ascii")


def _fmt(arr: ArrayLike, prec: int) -> np.ndarray:
    """Element-wise fixed-point strings (same shape as ``arr``); ``-0.000`` normalised to ``0.000``."""
    a = np.round(np.asarray(arr, dtype=np.float64), prec) + 0.0  # +0.0 turns -0.0 into 0.0
    out = np.char.mod(f"%.{prec}f", a)
    zero = "-" + "0." + "0" * prec
    out[out == zero] = zero[1:]
    return out


def _fmt_g(arr: ArrayLike) -> np.ndarray:
    """Element-wise ``%g`` strings (same shape as ``arr``): at most 6 significant digits, an
    exponent below 1e-4 (``-9.55448e-05``), as the real ``.sensors`` files write; ``-0`` is written ``0``."""
    a = np.asarray(arr, dtype=np.float64) + 0.0  # +0.0 turns -0.0 into 0.0
    return np.char.mod("%g", a)


# --- calibration.cal ---------------------------------------------------------------------------
def camera_to_vicon(cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """A canonical camera (``x_cam = R X + t``, X mm, z up) -> ``(R_v, t_m)`` with
    ``x_cam[m] = R_v @ p_vicon[m] + t_m``, ``p_vicon = (x, z, -y)`` of canonical."""
    R_v = cam.R @ CANON_TO_VICON.T
    t_m = cam.t / 1000.0
    return R_v, t_m


def write_calibration(path: Path, cameras: list[Camera], distortion: float = 0.0) -> None:
    """``calibration.cal``: line 1 ``<num_cameras> 1``; per camera the bounds
    ``min_row max_row min_col max_col`` (inclusive pixel indices), ``fx fy cx cy``, the one radial
    distortion value, 3 lines of R (row-major) and t in metres (Vicon world)."""
    lines = [f"{len(cameras)} 1"]
    for cam in cameras:
        if cam.dist_model != "none" or abs(cam.K[0, 1]) > 0:
            raise ArgumentError(f"write_calibration: camera {cam.name} must be distortion- and skew-free")
        w, h = cam.image_size
        lines.append(f"0 {h - 1} 0 {w - 1}")
        K = cam.K
        lines.append(" ".join(_fmt([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], 6)))
        lines.append(" ".join(_fmt([distortion], 8)))
        R_v, t_m = camera_to_vicon(cam)
        for row in R_v:
            lines.append(" ".join(_fmt(row, 10)))
        lines.append(" ".join(_fmt(t_m, 8)))
    atomic_write_text(path, "\n".join(lines) + "\n")


# --- IMU files -----------------------------------------------------------------------------------
def write_sensors(
    path: Path, q_imu: np.ndarray, acc: np.ndarray, gyro: np.ndarray | None = None, mag: np.ndarray | None = None
) -> None:
    """``s{N}_{seq}_Xsens.sensors``: header ``<num_sensors> <num_frames>``; per frame a line with the
    1-based frame number, then one line per sensor ``Name\\tqw\\tqx\\tqy\\tqz\\tax\\tay\\taz`` (tab
    separated; the AuxFields variant, written when ``gyro`` is given, appends ``gx gy gz mx my
    mz``). Numbers in the real files' ``%g`` style (:func:`_fmt_g`).

    q_imu : (N, 13, 4) w-first sensor-to-Xsens-world; acc : (N, 13, 3) m/s^2 sensor frame.
    gyro : (N, 13, 3) rad/s sensor frame, or None (the plain file). mag : (N, 13, 3) magnetometer
    in the sensor frame (``imus.EARTH_FIELD_XSENS`` units), only with ``gyro``; None writes zeros.
    A ``gyro`` / ``mag`` of another shape than ``acc``, or ``mag`` without ``gyro``, is an
    :class:`~deepfuse.errors.ArgumentError`.
    """
    n, s = q_imu.shape[:2]
    for name, extra in (("gyro", gyro), ("mag", mag)):
        if extra is not None and np.shape(extra) != np.shape(acc):
            raise ArgumentError(
                f"write_sensors: {name} has shape {np.shape(extra)}, acc {np.shape(acc)}: expected the same"
            )
    if mag is not None and gyro is None:
        raise ArgumentError("write_sensors: mag given without gyro (the AuxFields columns are gyro, then mag)")
    cols = [_fmt_g(q_imu), _fmt_g(acc)]
    if gyro is not None:
        cols.append(_fmt_g(gyro))
        cols.append(_fmt_g(mag if mag is not None else np.zeros_like(gyro)))
    vals = np.concatenate(cols, axis=-1)  # (N, S, F) strings
    names = np.asarray(IMU_NAMES[:s])
    parts = [f"{s}\t{n}\n"]
    for i in range(n):
        parts.append(f"{i + 1}\n")
        for j in range(s):
            parts.append(names[j] + "\t" + "\t".join(vals[i, j]) + "\n")
    atomic_write_text(path, "".join(parts))


def write_imu_calib(path: Path, quats_wxyz: np.ndarray) -> None:
    """``..._calib_imu_ref.txt`` / ``..._calib_imu_bone.txt``: first line the sensor count, then
    ``Name x y z w`` per sensor (**x-y-z-w**). quats_wxyz : (13, 4) w-first."""
    q = np.asarray(quats_wxyz, dtype=np.float64)
    xyzw = q[:, [1, 2, 3, 0]]
    vals = _fmt(xyzw, 8)
    lines = [str(q.shape[0])]
    for name, row in zip(IMU_NAMES, vals):
        lines.append(name + " " + " ".join(row))
    atomic_write_text(path, "\n".join(lines) + "\n")


# --- Vicon ground truth ------------------------------------------------------------------------------
def _gt_table(fields: np.ndarray) -> str:
    """fields : (N, 21, F) strings -> header + one line per frame of tab-separated ``"a b c"``."""
    header = "\t".join(TC_JOINTS) + "\t\n"
    joined = [" ".join(f) for f in fields.reshape(-1, fields.shape[-1])]
    n, j = fields.shape[:2]
    rows = ["\t".join(joined[i * j : (i + 1) * j]) + "\t\n" for i in range(n)]
    return header + "".join(rows)


def write_gt_positions(path: Path, joints_mm: np.ndarray) -> None:
    """``gt_skel_gbl_pos.txt``: joints_mm (N, 21, 3) canonical mm -> Vicon world inches."""
    v = np.asarray(joints_mm, dtype=np.float64) @ CANON_TO_VICON.T / MM_PER_INCH
    atomic_write_text(path, _gt_table(_fmt(v, 6)))


def write_gt_orientations(path: Path, joint_quats: np.ndarray) -> None:
    """``gt_skel_gbl_ori.txt``: joint_quats (N, 21, 4) w-first joint-local-to-canonical ->
    joint-local-to-Vicon, written ``x y z w`` with ``w >= 0`` (the same rotation either sign)."""
    qv = qmul(Q_CANON_TO_VICON, np.asarray(joint_quats, dtype=np.float64))
    qv[qv[..., 0] < 0] *= -1.0  # w-first here: w >= 0 (not needed by readers; keeps the files tidy)
    atomic_write_text(path, _gt_table(_fmt(qv[..., [1, 2, 3, 0]], 8)))


# --- mattes ---------------------------------------------------------------------------------------------
def choose_codec() -> tuple[str, str]:
    """(codec, pix_fmt) for lossy gray video, the first this PyAV build supports of
    libx264/gray (H.264 4:0:0, no chroma to convert), libx264/yuv420p, mpeg4/yuv420p."""
    import av

    for codec, pix in (("libx264", "gray"), ("libx264", "yuv420p"), ("mpeg4", "yuv420p")):
        try:
            c = av.codec.Codec(codec, "w")
        except Exception:
            continue
        fmts = [f.name for f in (c.video_formats or [])]
        if pix in fmts or not fmts:
            return codec, pix
    raise RuntimeError("no usable video encoder (libx264 or mpeg4) in this PyAV build")


class MatteVideoWriter:
    """Write (H, W) uint8 mattes to a lossy gray video (``.mp4``), atomically on :meth:`close`.

    codec/pix_fmt : see :func:`choose_codec` (a codec that is no video encoder, e.g. ``"aac"``, is
    an :class:`~deepfuse.errors.ArgumentError`). crf : x264 quality (higher = lossier).
    """

    def __init__(self, path: Path, width: int, height: int, fps: float = 60.0, codec: str | None = None,
                 pix_fmt: str | None = None, crf: int = 23, preset: str = "superfast", threads: int = 1):  # fmt: skip
        import av
        from av.video.stream import VideoStream

        if codec is None:
            codec, pix_fmt = choose_codec()
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name("." + self.path.name + ".tmp.mp4")
        self._c = av.open(str(self._tmp), "w", format="mp4")
        try:
            st = self._c.add_stream(codec, rate=int(round(fps)))
        except ValueError as exc:  # av.codec.codec.UnknownCodecError: no such encoder in this FFmpeg build
            self._c.close()
            raise ArgumentError(f"codec: {codec!r} is not an encoder this PyAV/FFmpeg build has") from exc
        if not isinstance(st, VideoStream):
            self._c.close()
            raise ArgumentError(f"codec: {codec!r} is not a video encoder ({st.type} codec)")
        st.width, st.height = int(width), int(height)
        st.pix_fmt = pix_fmt or "yuv420p"
        if codec == "libx264":
            st.options = {"crf": str(crf), "preset": preset}
        else:
            st.bit_rate = 1_500_000
        st.thread_count = int(threads)
        self._st = st
        self._pix = st.pix_fmt
        self._av = av
        self.frames = 0

    def write(self, matte: np.ndarray) -> None:
        """Encode the next frame: an (H, W) matte of the writer's ``height`` x ``width`` pixels,
        0..255 (cast to uint8), converted to the stream's pixel format if that is not gray; counts
        :attr:`frames`."""
        frame = self._av.VideoFrame.from_ndarray(np.ascontiguousarray(matte, dtype=np.uint8), format="gray")
        if self._pix != "gray":
            frame = frame.reformat(format=self._pix)
        for pkt in self._st.encode(frame):
            self._c.mux(pkt)
        self.frames += 1

    def close(self) -> None:
        """Flush the encoder, close the temporary file and rename it to :attr:`path` (replacing
        any file there)."""
        for pkt in self._st.encode():
            self._c.mux(pkt)
        self._c.close()
        os.replace(self._tmp, self.path)

    def abort(self) -> None:
        """Close and delete the temporary file; nothing is written under :attr:`path`."""
        try:
            self._c.close()
        finally:
            if self._tmp.exists():
                self._tmp.unlink()


class MattePngWriter:
    """Image-folder alternative: one 8-bit gray PNG per frame, ``{folder}/{index:06d}.png``
    (0-based frame index), written to a temporary folder and renamed on :meth:`close`."""

    def __init__(self, folder: Path, compress_level: int = 1):
        self.path = Path(folder)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name("." + self.path.name + ".tmp")
        if self._tmp.exists():
            for f in self._tmp.iterdir():
                f.unlink()
        self._tmp.mkdir(exist_ok=True)
        self.level = int(compress_level)
        self.frames = 0

    def write(self, matte: np.ndarray) -> None:
        """Save the next frame, an (H, W) matte 0..255 (cast to uint8), as
        ``{frames:06d}.png`` in the temporary folder (lossless); counts :attr:`frames`."""
        from PIL import Image

        Image.fromarray(np.ascontiguousarray(matte, dtype=np.uint8)).save(
            self._tmp / f"{self.frames:06d}.png", compress_level=self.level
        )
        self.frames += 1

    def close(self) -> None:
        """Rename the temporary folder to :attr:`path`, deleting a folder already there first."""
        if self.path.exists():
            import shutil

            shutil.rmtree(self.path)
        os.replace(self._tmp, self.path)

    def abort(self) -> None:
        """Delete the temporary folder and what it holds; :attr:`path` is left as it was."""
        import shutil

        shutil.rmtree(self._tmp, ignore_errors=True)
