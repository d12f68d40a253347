"""The generator's driver: subjects x sequences -> a dataset in the real TotalCapture layout.

Layout written under ``out_dir`` (docs/data.md)::

    calibration.cal
    imu/s{N}/s{N}_{seq}_Xsens.sensors
    imu/s{N}/s{N}_{seq}_calib_imu_ref.txt
    imu/s{N}/s{N}_{seq}_calib_imu_bone.txt
    gyro_mag/s{N}/{Seq}_Xsens_AuxFields.sensors           (aux_fields="official" or True; Seq: Acting1)
    imu/s{N}/s{N}_{seq}_Xsens_AuxFields.sensors          (aux_fields="beside", as some copies have it)
    vicon/S{N}/{seq}/gt_skel_gbl_pos.txt
    vicon/S{N}/{seq}/gt_skel_gbl_ori.txt
    mattes/S{N}/{seq}/TC_S{N}_{seq}_cam{K}.mp4            (matte_format="mp4")
    mattes/S{N}/{seq}/TC_S{N}_{seq}_cam{K}/{i:06d}.png    (matte_format="png", i 0-based)
    _synth_truth/generation.json                          (what was generated; no timings)
    _synth_truth/S{N}/{seq}.npz                           (generator truth, canonical world)

Every sequence draws from its own random stream derived from ``(seed, subject, sequence name)``,
so its files do not depend on which other sequences are generated, in which order, or on the
number of worker processes: the same seed gives byte-identical text files.
"""

from __future__ import annotations

import json
import math
import operator
import os
import re
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

# argument_names is not used here: kept importable from here (not public, not in __all__) for the
# in-repo code that imports both from this module (synth.h36m, synth._outdir, tests)
from .._argnames import argument_name, argument_names  # noqa: F401
from .._validate import as_bool, check_int, float_value, int_value, short_repr
from ..errors import ArgumentError, DTypeError
from ..geometry import Camera
from ..skeleton import IMU_JOINT, TC_JOINTS
from . import body as _body
from . import imus as _imus
from . import motion as _motion
from . import render as _render
from . import studio as _studio
from . import writers as _w
from ._rot import make_continuous, matrix_to_quat, qmul, quat_from_rotvec

__all__ = [
    "generate",
    "resolve_jobs",
    "SequenceJob",
    "TRAIN_SEQUENCES",
    "TEST_SEQUENCES",
    "SEEN_SUBJECTS",
    "UNSEEN_SUBJECTS",
    "PRESETS",
    "TRUTH_DIR",
    "MAX_FRAMES",
    "check_frames",
    "check_sequence_name",
    "check_aux_fields",
    "AUX_FIELDS_LAYOUTS",
    "aux_fields_path",
]

#: the TotalCapture split (docs/data.md).
TRAIN_SEQUENCES: tuple[str, ...] = (
    "rom1",
    "rom2",
    "rom3",
    "walking1",
    "walking3",
    "freestyle1",
    "freestyle2",
    "acting1",
    "acting2",
)
#: The TotalCapture test sequences (every subject).
TEST_SEQUENCES: tuple[str, ...] = ("walking2", "freestyle3", "acting3")
#: Subjects with training and test sequences (:data:`deepfuse.skeleton.SEEN_SUBJECTS`).
SEEN_SUBJECTS: tuple[int, ...] = (1, 2, 3)
#: Subjects with test sequences only (:data:`deepfuse.skeleton.UNSEEN_SUBJECTS`).
UNSEEN_SUBJECTS: tuple[int, ...] = (4, 5)
#: Folder of the output holding the generator's truth (relative to the output folder).
TRUTH_DIR = "_synth_truth"
GENERATOR_VERSION = 1
#: Most frames per sequence, for both generators (TotalCapture at 60 Hz, Human3.6M at 50 Hz). The
#: real sequences and trials last minutes (a few thousand frames, well under 10^5); 10^6 frames is
#: 4.6 h at 60 Hz (5.6 h at 50 Hz). A TotalCapture sequence's motion, IMU and capsule arrays,
#: held in memory while it is written, take about 9 kB a frame (measured), so a sequence at the
#: limit needs some 10 GB; what lies beyond it is a typo (``--frames 99999999999`` asked for
#: 745 GiB in one array, after OUT was written to).
MAX_FRAMES = 10**6
#: The TotalCapture form of a sequence name (any case): a motion style and a take number
#: (rom1, walking2, freestyle3, acting1, ...); the style sets the motion (:mod:`.motion`).
_TC_SEQUENCE = re.compile(r"(rom|walking|freestyle|acting)[1-9][0-9]*", re.IGNORECASE | re.ASCII)

#: Sequence presets: training sequences (seen subjects only), test sequences (every subject),
#: default frames per sequence.
PRESETS: dict[str, dict[str, Any]] = {
    "demo": {"train": ("rom1", "walking1", "freestyle1", "acting1"), "test": TEST_SEQUENCES, "frames": 200},
    "full": {"train": TRAIN_SEQUENCES, "test": TEST_SEQUENCES, "frames": 1800},
    "train": {"train": TRAIN_SEQUENCES, "test": (), "frames": 1800},
    "test": {"train": (), "test": TEST_SEQUENCES, "frames": 1800},
}


#: Where the AuxFields ``.sensors`` files go (``aux_fields``): ``"official"``, as the official
#: archive keeps them, ``gyro_mag/s{N}/{Seq}_Xsens_AuxFields.sensors``; ``"beside"``, next to the
#: plain file, ``imu/s{N}/s{N}_{seq}_Xsens_AuxFields.sensors`` (as some copies have them).
AUX_FIELDS_LAYOUTS: tuple[str, ...] = ("official", "beside")


def check_aux_fields(value: Any, name: str = "aux_fields") -> str | None:
    """``value`` as an AuxFields layout of :data:`AUX_FIELDS_LAYOUTS`, or None for no AuxFields
    files: ``False``/``None`` -> None, ``True`` -> ``"official"`` (what ``aux_fields=True`` meant
    before the layouts existed, now at the official place), a layout name (any case) -> itself;
    anything else (``2``, ``"gyro_mag"``) is an ArgumentError naming ``name``."""
    if value is None:
        return None
    if isinstance(value, str):
        if value.lower() in AUX_FIELDS_LAYOUTS:
            return value.lower()
    else:
        try:
            return "official" if as_bool(value, name) else None
        except ArgumentError:
            pass
    raise ArgumentError(
        f"{name}: expected one of {', '.join(map(repr, AUX_FIELDS_LAYOUTS))}, True (= 'official') or False, "
        f"got {short_repr(value)}"
    )


def _arg(param: str) -> str:
    """:func:`argument_name` of a parameter of :func:`generate` (default ``"generate: <param>"``)."""
    return argument_name(param, f"generate: {param}")


@dataclass(frozen=True)
class SequenceJob:
    """One sequence to generate: subject number, sequence name, its split (``"train"`` or
    ``"test"``) and its number of frames."""

    subject: int
    sequence: str
    split: str
    frames: int


def _split_of(seq: str) -> str:
    return "test" if seq.lower() in TEST_SEQUENCES else "train"


def check_frames(value: Any, name: str, low: int = 1, fps: float = _motion.FPS) -> int:
    """``value`` as a frame count in ``low..``:data:`MAX_FRAMES` (see
    :func:`deepfuse._validate.check_int` for the accepted types); DTypeError / ArgumentError
    naming ``name``, raised before anything is allocated or written. ``fps`` (Hz) only words the
    message."""
    v = check_int(value, name, low)
    if v > MAX_FRAMES:
        raise ArgumentError(
            f"{name}: expected an integer in {low}..{MAX_FRAMES}, got {short_repr(value)} (the most frames a sequence "
            f"may have: {MAX_FRAMES / fps / 3600:.1f} h at {fps:g} Hz)"
        )
    return v


def check_sequence_name(name: str, where: str, presets: bool = True) -> str:
    """``name`` unless it is no TotalCapture sequence name: ArgumentError naming ``where`` for a
    name with a path separator or a space, or one not of the form rom/walking/freestyle/acting
    followed by a take number (any case; ``presets``: the message also offers the presets). Such a
    name (a typo like ``wakling2``, a preset inside a list) was generated as a "freestyle" training
    sequence without a word."""
    if not name or any(c in name for c in "/\\ \t"):
        raise ArgumentError(f"{where}: bad sequence name {name!r}")
    if not _TC_SEQUENCE.fullmatch(name):
        raise ArgumentError(
            f"{where}: {name!r} is no TotalCapture sequence name: expected rom, walking, freestyle or acting "
            f"followed by a take number (e.g. walking2, acting3)"
            + (f", or one preset alone ({', '.join(PRESETS)})" if presets else "")
        )
    return name


def check_subject(value: Any, name: str) -> int:
    """One subject number: an integer (``4``, ``4.0``) or a string ``"4"`` / ``"S4"``."""
    if isinstance(value, str):
        from ..sample import subject_id

        try:
            return subject_id(value)
        except ArgumentError:
            raise ArgumentError(f"{name}: expected a subject number like 4 or 'S4', got {value!r}") from None
    if isinstance(value, (bool, np.bool_)) or float_value(value) is None:
        raise DTypeError(f"{name}: expected a subject number like 4 or 'S4', got {value!r} ({type(value).__name__})")
    v = int_value(value)
    if v is None:
        raise ArgumentError(f"{name}: expected a whole subject number, got {value!r}")
    return v


def subject_list(subjects: Any, name: str = "subjects") -> list[int]:
    """``subjects`` as a list of subject numbers, in the given order: one subject (an integer or a
    string ``"4"`` / ``"S4"``) or an iterable of them. DTypeError / ArgumentError naming ``name``
    (and the index of a bad element)."""
    if isinstance(subjects, str) or float_value(subjects) is not None:
        return [check_subject(subjects, name)]
    if isinstance(subjects, (bytes, Mapping)) or not isinstance(subjects, Iterable):
        raise DTypeError(
            f"{name}: expected a subject number or a list of them, got {subjects!r} ({type(subjects).__name__})"
        )
    return [check_subject(s, f"{name}[{i}]") for i, s in enumerate(subjects)]


def _names(value: Any, name: str) -> list[str]:
    """Sequence names: one ``str`` or an iterable of ``str`` (plain ``str`` copies)."""
    if isinstance(value, str):
        return [str(value)]
    if isinstance(value, (bytes, Mapping)) or not isinstance(value, Iterable):
        raise DTypeError(f"{name}: expected a sequence name or a list of names, got {value!r} ({type(value).__name__})")
    out = []
    for i, q in enumerate(value):
        if not isinstance(q, str):
            raise DTypeError(f"{name}[{i}]: expected a sequence name (str), got {q!r} ({type(q).__name__})")
        out.append(str(q))
    return out


def _by_subject(sequences: Mapping, subjects: list[int]) -> dict[int, list[str]]:
    """``{subject: [names]}`` from a mapping keyed by subject (``1``, ``"1"`` or ``"S1"``); keys of
    subjects not in ``subjects`` are ignored."""
    keys: dict[int, Any] = {}
    for key in sequences:
        s = check_subject(key, f"generate: sequences key {key!r}")
        if s in keys:
            raise ArgumentError(f"generate: sequences: subject {s} is given twice ({keys[s]!r} and {key!r})")
        keys[s] = key
    return {s: _names(sequences[keys[s]], f"generate: sequences[{keys[s]!r}]") for s in subjects if s in keys}


def resolve_jobs(subjects: Any, sequences: Any = None, frames: Any = None) -> list[SequenceJob]:
    """Expand ``subjects`` x ``sequences`` into jobs.

    subjects : subject numbers (1-based): one (``4`` or ``"S4"``) or an iterable of them
        (integers or ``"S<n>"`` strings), each at most once.
    sequences : ``None`` / ``"demo"`` / ``"full"`` / ``"train"`` / ``"test"`` (presets: training
        sequences only for the seen subjects S1-S3, test sequences for every subject), one
        sequence name, a list of sequence names (for every subject), or a mapping
        ``{subject: [names]}`` (keys ``1``, ``"1"`` or ``"S1"``; keys of other subjects are
        ignored). Names are ``str`` of the TotalCapture form: ``rom``, ``walking``,
        ``freestyle`` or ``acting`` followed by a take number (any case, e.g. ``walking2``;
        :func:`check_sequence_name`), each at most once per subject (case-insensitively).
    frames : ``None`` (the preset's default, 1800 for explicit lists), an int in
        1..:data:`MAX_FRAMES` for every sequence, or a mapping ``{sequence_name: int}`` (sequences
        it does not name get the default; a name that is not one of the generated sequences is an
        ArgumentError).

    Raises DTypeError for a value of the wrong type, ArgumentError for a bad value (both name it).
    """
    subjects_name, sequences_name = _arg("subjects"), _arg("sequences")
    subjects = subject_list(subjects, subjects_name)
    if not subjects:
        raise ArgumentError(f"{subjects_name} is empty")
    for s in subjects:
        if s < 1:
            raise ArgumentError(f"{subjects_name}: subject indices start at 1, got {s}")
    if len(set(subjects)) != len(subjects):
        raise ArgumentError(f"{subjects_name}: duplicate subjects in {subjects}")
    default_frames = 1800
    pairs: list[tuple[int, str]] = []
    if sequences is None or isinstance(sequences, str):
        name = sequences or "demo"
        if name not in PRESETS:
            # a single sequence name
            pairs = [(s, str(name)) for s in subjects]
        else:
            p = PRESETS[name]
            default_frames = p["frames"]
            for s in subjects:
                if s in SEEN_SUBJECTS:
                    pairs += [(s, q) for q in p["train"]]
                pairs += [(s, q) for q in p["test"]]
    elif isinstance(sequences, Mapping):
        per = _by_subject(sequences, subjects)
        pairs = [(s, q) for s in subjects for q in per.get(s, ())]
    else:
        seqs = _names(sequences, sequences_name)
        pairs = [(s, q) for s in subjects for q in seqs]
    if frames is not None and not isinstance(frames, Mapping):
        frames = check_frames(frames, _arg("frames"))
    jobs = []
    seen: set[tuple[int, str]] = set()
    for s, q in pairs:
        if isinstance(sequences, Mapping):
            check_sequence_name(q, f"{sequences_name}[S{s}]", presets=False)
        else:
            check_sequence_name(q, sequences_name)
        if (s, q.lower()) in seen:
            raise ArgumentError(f"{sequences_name}: sequence {q!r} is given twice for S{s}")
        seen.add((s, q.lower()))
        if frames is None:
            n = default_frames
        elif isinstance(frames, Mapping):
            n = check_frames(frames.get(q, default_frames), f"{_arg('frames')}[{q!r}] (S{s} {q})")
        else:
            n = frames
        jobs.append(SequenceJob(s, q, _split_of(q), n))
    if not jobs:
        why = ""
        if (sequences is None or isinstance(sequences, str)) and (sequences or "demo") in PRESETS:
            seen_only = ", ".join(f"S{s}" for s in SEEN_SUBJECTS)
            why = (f": the preset {sequences or 'demo'!r} has sequences only for the seen subjects {seen_only}, "
                   f"and {subjects_name} is {', '.join(map(str, subjects))}")  # fmt: skip
        raise ArgumentError(f"{sequences_name}: no sequences to generate{why}")
    if isinstance(frames, Mapping):
        # A key that names no generated sequence (a typo, a sequence of another preset) would
        # otherwise be ignored without a word.
        names = {q for _, q in pairs}
        unknown = [k for k in frames if k not in names]
        if unknown:
            raise ArgumentError(
                f"{_arg('frames')} names sequences that are not generated: {', '.join(map(repr, unknown))} "
                f"(the sequences are {', '.join(sorted(names))})"
            )
    return jobs


def _seq_seed(seed: int, subject: int, seq: str) -> np.random.SeedSequence:
    return np.random.SeedSequence([int(seed), 0x7C, int(subject), _body.name_hash(seq.lower())])


def _session_calibration(seed: int, subject: int, seq: str) -> _imus.ImuCalibration:
    """Per-subject wear offsets and alignment, re-estimated per sequence (perturbed by ~1 degree)."""
    base = _imus.make_calibration(np.random.default_rng(np.random.SeedSequence([int(seed), 0x1A1, int(subject)])))
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x1A2, int(subject), _body.name_hash(seq.lower())]))
    d1 = quat_from_rotvec(rng.normal(0, 1.0 * math.pi / 180, (base.q_ref.shape[0], 3)) * np.array([0.2, 0.2, 1.0]))
    d2 = quat_from_rotvec(rng.normal(0, 1.0 * math.pi / 180, (base.q_ref.shape[0], 3)))
    q_ref = qmul(base.q_ref, d1)
    q_cal = qmul(base.q_bone_calib, d2)
    q_ref /= np.linalg.norm(q_ref, axis=1, keepdims=True)
    q_cal /= np.linalg.norm(q_cal, axis=1, keepdims=True)
    return _imus.ImuCalibration(q_ref=q_ref, q_bone_calib=q_cal)


def _partial(cameras: list[Camera], joints: np.ndarray) -> np.ndarray:
    """(N, K) number of joints that do not land in camera k's image (behind it or outside)."""
    uv, z = _render.project_points(cameras, joints)  # (K, N, 21, 2), (K, N, 21)
    out = np.zeros(uv.shape[:3], dtype=bool)
    for k, cam in enumerate(cameras):
        w, h = cam.image_size
        ok = (z[k] > 0) & np.all(np.isfinite(uv[k]), axis=-1)
        px = np.floor(np.where(ok[..., None], uv[k], -1.0) + 0.5)
        ok &= (px[..., 0] >= 0) & (px[..., 0] < w) & (px[..., 1] >= 0) & (px[..., 1] < h)
        out[k] = ~ok
    return out.sum(axis=-1).T.astype(np.int16)


def _stream_counts(job: SequenceJob, frame_mismatch: bool, rng: np.random.Generator) -> dict[str, int]:
    """Per-stream frame counts: aligned at the start, a few frames apart (like the real data)."""
    if frame_mismatch:
        extra = {"vicon": int(rng.integers(0, 3)), "imu": int(rng.integers(0, 4)), "mattes": int(rng.integers(0, 3))}
    else:
        extra = {"vicon": 0, "imu": 0, "mattes": 0}
    return {k: job.frames + v for k, v in extra.items()}


def _job_counts(args: dict) -> dict[str, int]:
    """The per-stream frame counts :func:`_run_job` draws for ``args["job"]`` (the same seeded
    generator), known before it runs: the progress bar's total counts the matte frames written."""
    job: SequenceJob = args["job"]
    s_counts = np.random.default_rng(_seq_seed(args["seed"], job.subject, job.sequence).spawn(4)[3])
    return _stream_counts(job, args["frame_mismatch"], s_counts)


def _write_text_files(out: Path, job: SequenceJob, imu: Any, calib: Any, pos: np.ndarray, q_joint: np.ndarray,
                      counts: dict[str, int], aux_fields: str | None) -> None:  # fmt: skip
    """The IMU (.sensors, calibration) and Vicon ground-truth text files of one sequence;
    ``aux_fields``: None or where the AuxFields file goes (:data:`AUX_FIELDS_LAYOUTS`)."""
    sl, sv = f"s{job.subject}", f"S{job.subject}"
    imu_dir = out / "imu" / sl
    ni = counts["imu"]
    _w.write_sensors(imu_dir / f"{sl}_{job.sequence}_Xsens.sensors", imu.q_imu[:ni], imu.acc[:ni])
    if aux_fields is not None:
        _w.write_sensors(aux_fields_path(out, job.subject, job.sequence, aux_fields), imu.q_imu[:ni], imu.acc[:ni],
                         imu.gyro[:ni], imu.mag[:ni])  # fmt: skip
    _w.write_imu_calib(imu_dir / f"{sl}_{job.sequence}_calib_imu_ref.txt", calib.q_ref)
    _w.write_imu_calib(imu_dir / f"{sl}_{job.sequence}_calib_imu_bone.txt", calib.q_bone_calib)
    vdir = out / "vicon" / sv / job.sequence
    nv = counts["vicon"]
    _w.write_gt_positions(vdir / "gt_skel_gbl_pos.txt", pos[:nv])
    _w.write_gt_orientations(vdir / "gt_skel_gbl_ori.txt", q_joint[:nv])


def aux_fields_path(out: Path, subject: int, sequence: str, layout: str) -> Path:
    """Where :func:`generate` writes a sequence's AuxFields file for ``layout``
    (:data:`AUX_FIELDS_LAYOUTS`): ``"official"`` -> ``out/gyro_mag/s1/Acting1_Xsens_AuxFields.sensors``
    (the sequence name capitalised, as in the official archive), ``"beside"`` ->
    ``out/imu/s1/s1_acting1_Xsens_AuxFields.sensors``."""
    if layout == "official":
        return out / "gyro_mag" / f"s{subject}" / f"{sequence.capitalize()}_Xsens_AuxFields.sensors"
    return out / "imu" / f"s{subject}" / f"s{subject}_{sequence}_Xsens_AuxFields.sensors"


def _matte_writers(args: dict, cams: list[Camera], job: SequenceJob) -> list[Any]:
    mdir = Path(args["out_dir"]) / "mattes" / f"S{job.subject}" / job.sequence
    stem = f"TC_S{job.subject}_{job.sequence}"
    w, h = cams[0].image_size
    writers: list[Any] = []
    try:
        for k in range(len(cams)):
            if args["matte_format"] == "png":
                writers.append(_w.MattePngWriter(mdir / f"{stem}_cam{k + 1}"))
            else:
                writers.append(_w.MatteVideoWriter(mdir / f"{stem}_cam{k + 1}.mp4", w, h, _motion.FPS, args["codec"],
                                                   args["pix_fmt"], args["crf"], args["preset"]))  # fmt: skip
    except BaseException:
        _abort_all(writers)
        raise
    return writers


def _abort_all(writers: list[Any]) -> None:
    for wr in writers:
        try:
            wr.abort()
        except Exception:
            pass


def _write_mattes(args: dict, cams: list[Camera], job: SequenceJob, capsules: tuple, num: int,
                  rng: np.random.Generator, times: dict, emit: Any) -> None:  # fmt: skip
    """Render and encode ``num`` frames of mattes for every camera, ``args["chunk"]`` at a time;
    emits ("progress", frames) per chunk: every frame written, those beyond ``job.frames`` (the
    deliberate frame-count mismatch) included, as the summary counts them."""
    mnoise = _render.MatteNoise(**args["matte_noise"]) if args["matte_noise"] is not None else _render.MatteNoise.none()
    renderer = _render.MatteRenderer(cams, rng, mnoise, args["render_scale"])
    a, b, r = capsules
    writers = _matte_writers(args, cams, job)
    try:
        chunk = max(1, int(args["chunk"]))
        for s in range(0, num, chunk):
            e = min(s + chunk, num)
            t0 = time.perf_counter()
            mattes = renderer.render(a[s:e], b[s:e], r, frame0=s)
            times["render"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            for fi in range(e - s):
                for k, wr in enumerate(writers):
                    wr.write(mattes[fi, k])
            times["encode"] += time.perf_counter() - t0
            emit("progress", e - s)
        t0 = time.perf_counter()
        for wr in writers:
            wr.close()
        times["encode"] += time.perf_counter() - t0
    except BaseException:
        _abort_all(writers)
        raise


def _write_truth(args: dict, job: SequenceJob, cams: list[Camera], subject: Any, mot: Any, q_joint: np.ndarray,
                 imu: Any, calib: Any, counts: dict[str, int]) -> np.ndarray:  # fmt: skip
    """The generator-truth sidecar ``_synth_truth/S{N}/{seq}.npz``; returns the per-frame partial flags."""
    pos = mot.positions
    joints_out = _partial(cams, pos)
    partial = joints_out.sum(axis=1) > 0
    tdir = Path(args["out_dir"]) / TRUTH_DIR / f"S{job.subject}"
    tdir.mkdir(parents=True, exist_ok=True)
    tmp = tdir / f".{job.sequence}.tmp.npz"
    np.savez_compressed(
        tmp,
        joints=pos,
        joint_quats=q_joint,
        bone_quats=imu.q_bone_true,
        bone_quats_vicon=imu.q_bone_true_vicon,
        q_ref=calib.q_ref,
        q_bone_calib=calib.q_bone_calib,
        partial=partial,
        joints_out=joints_out,
        root_yaw=mot.root_yaw,
        speed=mot.speed,
        num_frames=np.array([counts["vicon"], counts["imu"], counts["mattes"]]),
        num_frames_names=np.array(["vicon", "imu", "mattes"]),
        imu_joints=np.asarray(IMU_JOINT),
        joint_names=np.asarray(TC_JOINTS),
        cameras=np.array(json.dumps(args["cameras"])),
        subject=np.array(json.dumps(subject.to_dict())),
        fps=np.array(_motion.FPS),
    )
    os.replace(tmp, tdir / f"{job.sequence}.npz")
    return partial


def _run_job(args: dict, emit: Any = None) -> dict:
    """Generate and write one sequence (``args``: the common settings plus ``job``). Runs in a
    worker process or in-process; ``emit("progress", frames)`` reports rendered frames."""
    emit = emit if emit is not None else (lambda kind, payload: None)
    job: SequenceJob = args["job"]
    out = Path(args["out_dir"])
    seed = args["seed"]
    cams = [Camera.from_dict(d) for d in args["cameras"]]
    subject = _body.make_subjects(seed, [job.subject])[job.subject]
    ss = _seq_seed(seed, job.subject, job.sequence)
    s_motion, s_imu, s_render, s_counts = (np.random.default_rng(x) for x in ss.spawn(4))
    times = {"motion": 0.0, "imu": 0.0, "render": 0.0, "encode": 0.0, "text": 0.0}
    counts = _stream_counts(job, args["frame_mismatch"], s_counts)  # what _job_counts predicts

    t0 = time.perf_counter()
    mot = _motion.generate_motion(subject, job.sequence, max(counts.values()), s_motion)
    pos, rot = mot.positions, mot.rotations
    q_joint = make_continuous(matrix_to_quat(rot), axis=0)
    times["motion"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    calib = _session_calibration(seed, job.subject, job.sequence)
    noise = _imus.ImuNoise(**args["imu_noise"]) if args["imu_noise"] is not None else _imus.ImuNoise.none()
    imu = _imus.simulate_imus(subject, pos, rot, calib, s_imu, noise)
    times["imu"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    _write_text_files(out, job, imu, calib, pos, q_joint, counts, args["aux_fields"] or None)
    times["text"] = time.perf_counter() - t0

    nm = counts["mattes"]
    _write_mattes(args, cams, job, _body.capsules(subject, pos[:nm], rot[:nm]), nm, s_render, times, emit)

    t0 = time.perf_counter()
    partial = _write_truth(args, job, cams, subject, mot, q_joint, imu, calib, counts)
    times["text"] += time.perf_counter() - t0
    return {
        "subject": job.subject,
        "sequence": job.sequence,
        "split": job.split,
        "kind": mot.kind,
        "frames": job.frames,
        "num_frames": counts,
        "partial_fraction": round(float(partial[: job.frames].mean()), 4),
        "times": times,
        "images": nm * len(cams),
    }


def _camera_table_json(cams: list[Camera]) -> list[dict]:
    out = []
    for c in cams:
        d = c.to_dict()
        d["K"] = [[round(v, 9) for v in row] for row in d["K"]]
        out.append(d)
    return out


#: default noise models (frozen dataclasses, shared safely as defaults)
_DEFAULT_MATTE_NOISE = _render.MatteNoise()
_DEFAULT_IMU_NOISE = _imus.ImuNoise()


def check_seed(seed: Any, name: str = "seed") -> int:
    """``seed`` as a non-negative int (numpy's seed sequences take no negative or fractional
    seeds), ArgumentError naming ``name`` otherwise."""
    if not isinstance(seed, (bool, np.bool_)):
        try:
            v = operator.index(seed)
        except TypeError:
            pass
        else:
            if v >= 0:
                return v
    raise ArgumentError(f"{name}: expected a non-negative integer, got {seed!r}")


def check_render_scale(value: Any, name: str = "render_scale") -> float:
    """``value`` as a TotalCapture render scale: in (0, 1] and large enough that the scaled
    1920x1080 mattes keep at least one pixel a side; ArgumentError naming ``name`` otherwise
    (DTypeError for a value that is no number: a string, None, a bool)."""
    rs = float_value(value)
    if rs is None or isinstance(value, (bool, np.bool_)):
        raise DTypeError(f"{name} must be a number in (0, 1], got {value!r} ({type(value).__name__})")
    if not (0 < rs <= 1):
        raise ArgumentError(f"{name} must be in (0, 1], got {value!r}")
    w, h = (int(round(n * rs)) for n in _studio.FULL_SIZE)
    if min(w, h) < 1:
        raise ArgumentError(
            f"{name} {value!r} gives {w} x {h} pixel mattes: expected at least "
            f"{1 / min(_studio.FULL_SIZE):.3g} (one pixel of the {_studio.FULL_SIZE[1]} rows)"
        )
    return rs


#: x264's quality range (``crf``), as ``deepfuse synth --crf`` takes it
CRF_RANGE = (0, 51)
#: x264's presets, fastest first (``preset``; x264 takes them in any case)
X264_PRESETS = ("ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow", "slower", "veryslow",
                "placebo")  # fmt: skip
#: most frames rendered per batch (``chunk``): a batch holds chunk x 8 cameras x H x W bytes of mattes
MAX_CHUNK = 4096


def _check_preset(preset: Any) -> None:
    """DTypeError / ArgumentError unless ``preset`` is one of :data:`X264_PRESETS` (any case)."""
    if not isinstance(preset, str):
        raise DTypeError(f"{_arg('preset')}: expected one of {', '.join(X264_PRESETS)}, got {preset!r}")
    if preset.lower() not in X264_PRESETS:
        raise ArgumentError(f"{_arg('preset')}: expected one of {', '.join(X264_PRESETS)}, got {preset!r}")


def check_noise(noise: Any, cls: type, name: str) -> None:
    """DTypeError unless ``noise`` is None or a ``cls`` (a noise model of :mod:`render` / :mod:`imus`)."""
    if noise is not None and not isinstance(noise, cls):
        raise DTypeError(
            f"{name}: expected a noise model ({cls.__name__}) or None, got {noise!r} ({type(noise).__name__})"
        )


def generate(
    out_dir: str | os.PathLike,
    subjects: Sequence[int] = (1, 2, 3, 4, 5),
    sequences: Any = None,
    frames: Any = None,
    seed: int = 0,
    render_scale: float = 0.25,
    matte_format: str = "mp4",
    progress: bool = True,
    *,
    workers: int | None = 1,
    matte_noise: _render.MatteNoise | None = _DEFAULT_MATTE_NOISE,
    imu_noise: _imus.ImuNoise | None = _DEFAULT_IMU_NOISE,
    frame_mismatch: bool = True,
    aux_fields: bool | str | None = False,
    crf: int = 23,
    preset: str = "superfast",
    chunk: int = 64,
    overwrite: bool | None = None,
) -> dict:
    """Generate a synthetic capture in the real TotalCapture layout (see the module docstring).

    Parameters
    ----------
    out_dir : folder to write into (created, with its parents; existing files of the same names
        are replaced). A ``str`` or ``os.PathLike``; it must not name an existing file.
    subjects : subject numbers (1-based): one (``4`` or ``"S4"``) or several, each at most once.
        S1-S3 are "seen" (train + test sequences), S4, S5 and any others "unseen" (test
        sequences only, under the presets).
    sequences : preset name (``"demo"`` (default), ``"full"``, ``"train"``, ``"test"``), one
        sequence name or a list of them for every subject, or ``{subject: [names]}``. Names have
        the TotalCapture form, whose style sets the motion: ``rom<n>``, ``walking<n>``,
        ``freestyle<n>``, ``acting<n>`` (any other name is an ArgumentError).
    frames : frames per sequence at 60 Hz: ``None`` (preset default), an int in
        1..:data:`MAX_FRAMES`, or ``{sequence: int}``. With ``frame_mismatch`` the streams get extra
        frames: 0-2 for the Vicon and matte streams, 0-3 for the IMU stream.
    seed : everything derives from it; same seed -> byte-identical text files.
    render_scale : matte resolution relative to 1920x1080 (0.25 -> 480x270). The written
        ``calibration.cal`` holds the scaled intrinsics and image bounds.
    matte_format : ``"mp4"`` (lossy gray video, libx264 or mpeg4) or ``"png"`` (a folder of PNGs).
    progress : show a tqdm progress bar (frames rendered).
    workers : worker processes, >= 1 (``None``: one per CPU; at most one per sequence is started).
    matte_noise, imu_noise : noise models; ``None`` for clean data.
    frame_mismatch : give vicon / IMU / matte streams slightly different lengths (as the real
        dataset has), aligned at the start.
    aux_fields : also write the AuxFields ``.sensors`` files (the plain columns, then gyro in rad/s
        and magnetometer, both in the sensor frame; see :mod:`.imus`), where
        :data:`AUX_FIELDS_LAYOUTS` says: ``"official"`` (or ``True``) under
        ``gyro_mag/s{N}/{Seq}_Xsens_AuxFields.sensors``, ``"beside"`` as
        ``imu/s{N}/s{N}_{seq}_Xsens_AuxFields.sensors``; ``False`` (default) or ``None``: none.
    crf, preset : x264 settings: quality 0..51 (higher is lossier) and one of
        :data:`X264_PRESETS`; checked whatever the format and codec. chunk : frames rendered per
        batch, 1..:data:`MAX_CHUNK` (the matte noise is drawn per batch, so the mattes depend on it:
        it is part of the request, and a rerun with another ``chunk`` is another dataset).
    overwrite : what to do when ``out_dir`` already holds another generated dataset (other
        subjects, sequences, frames, format, ... than this call's; a rerun of the same call is
        always fine): ``False`` raises ArgumentError, ``True`` first deletes what synth writes
        (calibration.cal, imu/, gyro_mag/, vicon/, mattes/, _synth_truth/, the Human3.6M files;
        nothing else), ``None`` (default) logs a warning and replaces files of the same names.

    Every argument is checked before anything is written: DTypeError for a value of the wrong
    type (``frames="x"``, ``subjects=[None]``, ``out_dir=None``), ArgumentError for a bad value
    (``frames=1.5``, ``crf=60``, ``preset="fastest"``, an ``out_dir`` that is a file), each
    naming the argument.

    Returns a summary dict: ``out_dir``, ``sequences`` (per-sequence results), ``frames``,
    ``images``, ``seconds``, ``frames_per_s``, ``times`` (motion, imu, render, encode, text: summed
    over sequences, seconds of worker time).
    """
    t_start = time.perf_counter()
    from ._outdir import check_out_dir, prepare, record_start

    out = check_out_dir(out_dir, _arg("out_dir"))
    if not isinstance(matte_format, str):
        raise DTypeError(f"{_arg('matte_format')} must be 'mp4' or 'png', got {matte_format!r}")
    if matte_format not in ("mp4", "png"):
        raise ArgumentError(f"{_arg('matte_format')} must be 'mp4' or 'png', got {matte_format!r}")
    rs = check_render_scale(render_scale, _arg("render_scale"))
    seed = check_seed(seed, _arg("seed"))
    jobs = resolve_jobs(subjects, sequences, frames)
    workers = None if workers is None else check_int(workers, _arg("workers"), 1)
    crf = check_int(crf, _arg("crf"), *CRF_RANGE)
    _check_preset(preset)
    chunk = check_int(chunk, _arg("chunk"), 1, MAX_CHUNK)
    check_noise(matte_noise, _render.MatteNoise, _arg("matte_noise"))
    check_noise(imu_noise, _imus.ImuNoise, _arg("imu_noise"))
    progress, frame_mismatch = (
        as_bool(v, _arg(n)) for v, n in ((progress, "progress"), (frame_mismatch, "frame_mismatch"))
    )
    aux = check_aux_fields(aux_fields, _arg("aux_fields"))
    overwrite = None if overwrite is None else as_bool(overwrite, _arg("overwrite"))

    request = {
        "jobs": [[j.subject, j.sequence, j.frames] for j in jobs], "seed": int(seed), "render_scale": rs,
        "matte_format": matte_format, "frame_mismatch": bool(frame_mismatch), "aux_fields": aux or False,
        "crf": int(crf), "preset": str(preset), "chunk": int(chunk),
        "matte_noise": matte_noise.to_dict() if matte_noise is not None else None,
        "imu_noise": imu_noise.to_dict() if imu_noise is not None else None,
    }  # fmt: skip
    prepare(out, request, f"{TRUTH_DIR}/generation.json", overwrite)
    out.mkdir(parents=True, exist_ok=True)
    record_start(out, request, f"{TRUTH_DIR}/generation.json")  # a failure half way leaves a folder synth can clear

    cams_full = _studio.make_cameras(seed)
    cams = [c.scaled(rs) for c in cams_full]
    _w.write_calibration(out / "calibration.cal", cams)
    codec, pix_fmt = _w.choose_codec() if matte_format == "mp4" else ("png", "gray")
    common = {
        "out_dir": str(out), "seed": int(seed), "cameras": _camera_table_json(cams), "render_scale": rs,
        "matte_format": matte_format, "codec": codec, "pix_fmt": pix_fmt, "crf": int(crf), "preset": str(preset),
        "chunk": int(chunk), "frame_mismatch": bool(frame_mismatch), "aux_fields": aux or False,
        "matte_noise": matte_noise.to_dict() if matte_noise is not None else None,
        "imu_noise": imu_noise.to_dict() if imu_noise is not None else None,
    }  # fmt: skip
    nworkers = (os.cpu_count() or 1) if workers is None else workers
    nworkers = max(1, min(nworkers, len(jobs)))
    results = _run_jobs([dict(common, job=job) for job in jobs], nworkers, progress)
    info = dict(_generation_info(common, seed, rs, cams, cams_full, jobs, results), request=request)
    _w.atomic_write_text(out / TRUTH_DIR / "generation.json", json.dumps(info, indent=1, sort_keys=True) + "\n")

    return _summary(out, results, time.perf_counter() - t_start, nworkers, codec)


def _summary(out: Path, results: list[dict], seconds: float, workers: int, codec: str) -> dict:
    """The dict :func:`generate` returns."""
    times = {k: sum(r["times"][k] for r in results) for k in ("motion", "imu", "render", "encode", "text")}
    frames_done = sum(r["num_frames"]["mattes"] for r in results)
    return {
        "out_dir": str(out),
        "sequences": results,
        "frames": frames_done,
        "images": sum(r["images"] for r in results),
        "seconds": seconds,
        "frames_per_s": frames_done / seconds if seconds > 0 else float("inf"),
        "workers": workers,
        "times": times,
        "codec": codec,
    }


def _run_jobs(tasks: list[dict], workers: int, progress: bool) -> list[dict]:
    """Run the sequence jobs (in this process or ``workers`` spawned ones); results in job order."""
    from .._pool import run_tasks

    bar = None
    if progress:
        from tqdm.auto import tqdm

        # the matte frames written (the deliberate mismatch's extra ones included), as the summary counts
        total = sum(_job_counts(t)["mattes"] for t in tasks)
        bar = tqdm(total=total, unit="frame", desc="deepfuse synth", dynamic_ncols=True)
    results: dict[int, dict] = {}
    order = {id(t): i for i, t in enumerate(tasks)}

    def on_event(task: dict, kind: str, payload: Any) -> None:
        if kind == "progress" and bar is not None:
            bar.update(int(payload))

    def on_result(task: dict, res: dict) -> None:
        results[order[id(task)]] = res

    try:
        run_tasks(_run_job, tasks, workers=workers, on_event=on_event, on_result=on_result)
    finally:
        if bar is not None:
            bar.close()
    return [results[i] for i in range(len(tasks))]


def _generation_info(common: dict, seed: int, rs: float, cams: list[Camera], cams_full: list[Camera],
                     jobs: list[SequenceJob], results: list[dict]) -> dict:  # fmt: skip
    """The content of ``_synth_truth/generation.json`` (no timings: identical for a seed)."""
    subj = _body.make_subjects(seed, sorted({j.subject for j in jobs}))
    mp4 = common["matte_format"] == "mp4"
    return {
        "generator": "deepfuse.synth",
        "version": GENERATOR_VERSION,
        "seed": int(seed),
        "fps": _motion.FPS,
        "render_scale": rs,
        "image_size": list(cams[0].image_size),
        "full_image_size": list(cams_full[0].image_size),
        "matte_format": common["matte_format"],
        "codec": common["codec"],
        "pix_fmt": common["pix_fmt"],
        "crf": common["crf"] if mp4 else None,
        "frame_mismatch": common["frame_mismatch"],
        "world": "Vicon files: y up, inches (positions), metres (camera t); truth npz: canonical z up, mm",
        "split": {
            "train_sequences": list(TRAIN_SEQUENCES),
            "test_sequences": list(TEST_SEQUENCES),
            "seen_subjects": list(SEEN_SUBJECTS),
            "unseen_subjects": list(UNSEEN_SUBJECTS),
        },
        "subjects": {s.name: s.to_dict() for s in subj.values()},
        "sequences": [{k: v for k, v in r.items() if k not in ("times", "images")} for r in results],
        "cameras": common["cameras"],
        "cameras_full_resolution": _camera_table_json(cams_full),
        "matte_noise": common["matte_noise"],
        "imu_noise": common["imu_noise"],
    }
