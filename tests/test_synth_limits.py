"""Junk and edge cases at the entry points of the synthetic generators: ``deepfuse.synth.generate``
/ ``resolve_jobs`` (TotalCapture layout), ``generate_h36m`` (Human3.6M layout) and ``deepfuse
synth``.

Each case is one that gave a raw builtin exception, a silently truncated or reinterpreted value
(``frames=1.5`` -> 1 frame, ``subjects="12"`` -> S1 and S2) or an error from deep inside the
encoder after files were written. Bad values must raise a :class:`~deepfuse.errors.DeepfuseError`
(DTypeError for a wrong type, ArgumentError for a bad value) naming the argument, before anything
is written. Valid spellings of the same request (``4`` / ``"S4"`` / ``(4,)``, ``2`` / ``2.0``, any
case of an x264 preset) must give the same bytes. Generations are tiny (2 frames, 1/8 scale).

Frames are limited to :data:`~deepfuse.synth.pipeline.MAX_FRAMES` (an absurd count would
allocate hundreds of GiB, so motion generation is replaced by a function that fails at once
wherever a test must never reach it); a sequence name must have the TotalCapture form (a
misspelling is not a freestyle sequence); and a generation that fails half way leaves a folder
that a rerun of the same request completes byte for byte, or that ``overwrite=True`` replaces.
"""

from __future__ import annotations

import filecmp
import json
import math
from pathlib import Path

import numpy as np
import pytest

from console import one_error_line
from deepfuse.cli import main as cli_main
from deepfuse.errors import ArgumentError, DeepfuseError, DTypeError
from deepfuse.synth import generate, motion, resolve_jobs
from deepfuse.synth import h36m as sh
from deepfuse.synth.pipeline import MAX_CHUNK, MAX_FRAMES, X264_PRESETS, _check_preset
from reference import h36m_calibration_dir

TINY = {"subjects": (4,), "sequences": ["walking2"], "frames": 2, "render_scale": 0.125, "progress": False}
_HAVE_H36M = (h36m_calibration_dir() / "camera-parameters.json").is_file()


def jobs(*args, **kw) -> list[tuple[int, str, int]]:
    return [(j.subject, j.sequence, j.frames) for j in resolve_jobs(*args, **kw)]


def tree(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


class _Reached(Exception):
    """Raised by the stand-in for motion generation: the generator got past its checks."""


@pytest.fixture
def no_motion(monkeypatch):
    """Motion generation fails at once: a test that reaches it would allocate hundreds of GiB."""

    def refuse(subject, name, num_frames, rng):
        raise _Reached(f"generate_motion({name!r}, {num_frames}) was reached")

    monkeypatch.setattr(motion, "generate_motion", refuse)


# --- resolve_jobs: subjects ----------------------------------------------------------------------
def test_one_subject_is_one_subject_not_its_digits():
    # a string was iterated: "12" meant S1 and S2, "4" worked only by accident
    assert jobs("12", "walking2", 3) == [(12, "walking2", 3)]
    assert jobs("S4", "walking2", 3) == jobs("4", "walking2", 3) == jobs(4, "walking2", 3) == [(4, "walking2", 3)]
    assert jobs(np.int64(5), "walking2", 3) == [(5, "walking2", 3)]
    # lists of integers or "S<n>" strings, integral floats as before
    assert jobs([np.int32(2), "s5", 4.0], "walking2", 3) == [(2, "walking2", 3), (5, "walking2", 3), (4, "walking2", 3)]


@pytest.mark.parametrize(
    "subjects, error, match",
    [
        ([4.7], ArgumentError, r"subjects\[0\]: expected a whole subject number, got 4.7"),  # was int() -> 4
        (4.5, ArgumentError, "expected a whole subject number"),
        ([None], DTypeError, r"subjects\[0\]: expected a subject number"),  # raw TypeError
        ([1, True], DTypeError, r"subjects\[1\]"),
        (None, DTypeError, "subjects: expected a subject number or a list"),
        ("S4x", ArgumentError, "subjects: expected a subject number like 4 or 'S4', got 'S4x'"),
        (["1,2"], ArgumentError, r"subjects\[0\]"),
        ({1: 2}, DTypeError, "subjects"),
        ([math.nan], ArgumentError, r"subjects\[0\]"),
        ([0], ArgumentError, "subject indices start at 1, got 0"),
        ([], ArgumentError, "subjects is empty"),
        ((1, "S1"), ArgumentError, r"duplicate subjects in \[1, 1\]"),
    ],
)
def test_bad_subjects(subjects, error, match):
    with pytest.raises(error, match=match):
        resolve_jobs(subjects, "walking2", 2)


# --- resolve_jobs: frames ------------------------------------------------------------------------
def test_frames_integral_values_and_mapping_default():
    assert jobs(1, ["walking2"], 2.0) == jobs(1, ["walking2"], np.int16(2)) == [(1, "walking2", 2)]
    # a mapping: named sequences get theirs, the others the default (1800 for explicit lists)
    assert jobs(1, ["walking2", "acting3"], {"walking2": 3}) == [(1, "walking2", 3), (1, "acting3", 1800)]
    assert [j[2] for j in jobs(4, "demo")] == [200, 200, 200]  # the preset's default


def test_frames_mapping_keys_must_name_generated_sequences():
    # a typo ("walkin2") or another preset's sequence was ignored: every sequence got the default
    with pytest.raises(
        ArgumentError,
        match=r"frames names sequences that are not generated: 'walkin2' "
        r"\(the sequences are acting3, walking2\)",
    ):
        resolve_jobs((1,), ["walking2", "acting3"], {"walkin2": 3})
    with pytest.raises(ArgumentError, match=r"not generated: 'Walking2', 7"):
        resolve_jobs((1,), ["walking2"], {"walking2": 3, "Walking2": 3, 7: 2})
    # a sequence of the preset named in the mapping is set for every subject that has it
    got = jobs((1, 4), "demo", {"walking2": 5})
    assert [j for j in got if j[1] == "walking2"] == [(1, "walking2", 5), (4, "walking2", 5)]
    assert {j[2] for j in got if j[1] != "walking2"} == {200}


@pytest.mark.parametrize(
    "frames, error, match",
    [
        (1.5, ArgumentError, "frames: expected an integer >= 1, got 1.5"),  # was silently 1 frame
        (0, ArgumentError, "frames: expected an integer >= 1, got 0"),
        (-1, ArgumentError, "got -1"),
        (math.nan, ArgumentError, "got nan"),  # raw "cannot convert float NaN"
        (math.inf, ArgumentError, "got inf"),  # raw OverflowError
        ("x", DTypeError, "frames: expected an integer >= 1, got 'x'"),  # raw int() ValueError
        ("2", DTypeError, "got '2'"),
        (True, DTypeError, "got True"),  # was 1 frame
        ({"walking2": None}, DTypeError, r"frames\['walking2'\] \(S1 walking2\): expected an integer"),  # raw TypeError
        ({"walking2": 2.5}, ArgumentError, r"frames\['walking2'\]"),
    ],
)
def test_bad_frames(frames, error, match):
    with pytest.raises(error, match=match) as info:
        resolve_jobs((1,), ["walking2"], frames)
    assert isinstance(info.value, DeepfuseError)


# --- resolve_jobs: sequences ---------------------------------------------------------------------
def test_sequence_mapping_values_and_keys():
    # a single name as a mapping value is one sequence (it was split into one-letter sequences)
    assert jobs((1, 4), {1: "walking2", 4: ["acting3"]}, 2) == [(1, "walking2", 2), (4, "acting3", 2)]
    # keys 1, "1" and "S1" name S1; keys of other subjects are ignored, as before
    for key in (1, "1", "S1", np.int64(1)):
        assert jobs((1,), {key: ["walking2"], 9: ["rom1"]}, 2) == [(1, "walking2", 2)]


@pytest.mark.parametrize(
    "sequences, error, match",
    [
        (5, DTypeError, "sequences: expected a sequence name or a list of names, got 5"),  # raw TypeError
        ([1], DTypeError, r"sequences\[0\]: expected a sequence name \(str\), got 1"),  # was the sequence "1"
        (["walking2", None], DTypeError, r"sequences\[1\]"),
        (b"walking2", DTypeError, "sequences"),  # was the sequences "119", "97", ...
        ({1: [2]}, DTypeError, r"sequences\[1\]\[0\]"),
        ({1: 7}, DTypeError, r"sequences\[1\]: expected a sequence name"),
        ({"x": ["walking2"]}, ArgumentError, "sequences key 'x'"),
        ({1: ["walking2"], "1": ["rom1"]}, ArgumentError, "subject 1 is given twice"),
        (["walking2", "Walking2"], ArgumentError, "sequence 'Walking2' is given twice for S1"),
        (["bad/name"], ArgumentError, "bad sequence name"),
        ([], ArgumentError, "no sequences to generate"),
    ],
)
def test_bad_sequences(sequences, error, match):
    with pytest.raises(error, match=match):
        resolve_jobs((1,), sequences, 2)


# --- generate: every other argument, checked before anything is written --------------------------
@pytest.mark.parametrize(
    "kw, error, match",
    [
        ({"workers": 0}, ArgumentError, "workers: expected an integer >= 1, got 0"),  # was clamped to 1
        ({"workers": -2}, ArgumentError, "workers"),
        ({"workers": "x"}, DTypeError, "workers"),  # raw int() ValueError
        ({"workers": 1.5}, ArgumentError, "workers"),
        ({"crf": 52}, ArgumentError, r"crf: expected an integer in 0\.\.51, got 52"),  # was accepted
        ({"crf": -1}, ArgumentError, "crf"),
        ({"crf": 23.5}, ArgumentError, "crf"),  # was truncated to 23
        ({"crf": None}, DTypeError, "crf"),
        ({"preset": "bogus"}, ArgumentError, "preset: expected one of ultrafast, .*placebo, got 'bogus'"),
        ({"preset": 3}, DTypeError, "preset"),
        ({"chunk": 0}, ArgumentError, "chunk"),  # was clamped to 1
        ({"chunk": MAX_CHUNK + 1}, ArgumentError, f"chunk: expected an integer in 1..{MAX_CHUNK}"),
        ({"chunk": "x"}, DTypeError, "chunk"),
        ({"matte_format": ["png"]}, DTypeError, "matte_format"),
        ({"matte_format": "avi"}, ArgumentError, "matte_format must be 'mp4' or 'png'"),
        (
            {"matte_noise": "none"},
            DTypeError,
            r"matte_noise: expected a noise model \(MatteNoise\) or None",
        ),  # raw AttributeError
        ({"imu_noise": {}}, DTypeError, r"imu_noise: expected a noise model \(ImuNoise\)"),
        ({"frame_mismatch": "no"}, ArgumentError, "frame_mismatch: expected True or False"),  # was True
        ({"aux_fields": 2}, ArgumentError, "aux_fields"),
        ({"overwrite": "yes"}, ArgumentError, "overwrite"),
        ({"render_scale": "0.25"}, DTypeError, "render_scale must be a number"),  # was float("0.25")
        ({"render_scale": True}, DTypeError, "render_scale"),  # was 1.0
        ({"render_scale": math.nan}, ArgumentError, "render_scale must be in"),
    ],
)
def test_generate_bad_arguments_write_nothing(tmp_path, kw, error, match):
    out = tmp_path / "out"
    with pytest.raises(error, match=match) as info:
        generate(out, **{**TINY, "matte_format": "mp4", **kw})
    assert isinstance(info.value, DeepfuseError)
    assert not out.exists()


def test_generate_out_dir_that_is_no_folder(tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("keep")
    # was a raw FileExistsError from mkdir (after the checks), or a raw TypeError
    with pytest.raises(ArgumentError, match=f"out_dir: {afile} is a file, not a folder"):
        generate(afile, **TINY)
    with pytest.raises(ArgumentError, match=f"out_dir: {afile / 'sub'}: {afile} is a file"):
        generate(afile / "sub", **TINY)  # was a raw NotADirectoryError
    (tmp_path / "link").symlink_to(tmp_path / "nowhere")
    with pytest.raises(ArgumentError, match="is a dangling link"):
        generate(tmp_path / "link", **TINY)
    with pytest.raises(DTypeError, match="out_dir: expected a folder path"):
        generate(None, **TINY)
    with pytest.raises(DTypeError, match="out_dir"):
        generate(5, **TINY)
    with pytest.raises(ArgumentError, match="out_dir: expected a folder, got an empty path"):
        generate("", **TINY)  # was the current folder
    assert afile.read_text() == "keep" and sorted(p.name for p in tmp_path.iterdir()) == ["afile", "link"]


def test_valid_spellings_give_the_same_bytes(tmp_path):
    """The canonical call and one with every argument spelled differently (but meaning the same)
    write the same files, byte for byte (mp4 included; the record differs only in the preset's
    spelling)."""
    a, b = tmp_path / "a", tmp_path / "b"
    generate(a, **{**TINY, "matte_format": "mp4"}, preset="ultrafast", crf=30, chunk=64, workers=1)
    generate(str(b), subjects="S4", sequences={"S4": "walking2"}, frames=np.int64(2), render_scale=0.125,
             progress=np.False_, matte_format="mp4", preset="UltraFast", crf=30.0, chunk=np.int64(64), workers=np.int8(1))  # fmt: skip
    assert tree(a) == tree(b) and len(tree(a)) > 20
    record = "_synth_truth/generation.json"
    for rel in tree(a):
        if (a / rel).is_file() and rel != record and not rel.endswith(".npz"):
            assert filecmp.cmp(a / rel, b / rel, shallow=False), rel
    ra, rb = (json.loads((d / record).read_text()) for d in (a, b))
    assert rb["request"].pop("preset") == "UltraFast" and ra["request"].pop("preset") == "ultrafast"
    assert ra == rb
    ta, tb = np.load(a / "_synth_truth/S4/walking2.npz"), np.load(b / "_synth_truth/S4/walking2.npz")
    assert ta.files == tb.files and all(np.array_equal(ta[k], tb[k]) for k in ta.files)


def test_every_x264_preset_is_accepted_in_any_case():
    # x264's own list (x264.h, x264_preset_names), fastest first; x264 compares them ignoring case
    want = ("ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow", "slower", "veryslow", "placebo")
    assert X264_PRESETS == want
    for name in (*want, "Medium", "VERYSLOW"):
        _check_preset(name)  # no error
    with pytest.raises(ArgumentError, match="preset"):
        _check_preset(" medium")  # x264 refuses it (avcodec_open2 returned 22)


# --- generate_h36m -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kw, error, match",
    [
        ({"subjects": 2}, ArgumentError, r"subjects: expected some of \[1, 5, 6, 7, 8, 9, 11\].*got 2"),
        ({"subjects": "12"}, ArgumentError, "got '12'"),  # not S1 and S2
        ({"subjects": [None]}, DTypeError, r"subjects\[0\]"),
        ({"subjects": None}, DTypeError, "subjects"),  # raw TypeError
        ({"frames": 1}, ArgumentError, "frames: expected an integer >= 2, got 1"),
        ({"frames": 2.5}, ArgumentError, "frames"),
        ({"frames": "8"}, DTypeError, "frames"),
        ({"actions": 5}, DTypeError, "actions: expected an action name or a list"),  # raw TypeError
        ({"actions": [1]}, DTypeError, r"actions\[0\]: expected a Human3.6M action name \(str\), got 1"),
        ({"actions": []}, ArgumentError, "actions: expected at least one"),  # wrote an archive without trials
        ({"noise": "x"}, DTypeError, r"noise: expected a noise model \(MatteNoise\)"),  # raw AttributeError
        ({"calibration": 5}, DTypeError, "calibration: expected a folder path"),  # raw TypeError
        ({"render_scale": "0.5"}, DTypeError, "render_scale: expected a number"),
        ({"progress": "no"}, ArgumentError, "progress"),
    ],
)
def test_generate_h36m_bad_arguments_write_nothing(tmp_path, kw, error, match):
    out = tmp_path / "out"
    args = {"subjects": (1,), "actions": ("Directions",), "frames": 2, "render_scale": 0.05, "progress": False, **kw}
    with pytest.raises(error, match=match):
        sh.generate_h36m(out, **args)
    assert not out.exists()


def test_generate_h36m_out_dir_and_sequence_names(tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("keep")
    with pytest.raises(ArgumentError, match=f"out_dir: {afile} is a file"):
        sh.generate_h36m(afile, subjects=(1,), frames=2, progress=False)
    with pytest.raises(DTypeError, match="out_dir"):
        sh.generate_h36m(None, subjects=(1,), frames=2, progress=False)
    assert afile.read_text() == "keep"
    # one subject, in any spelling; "11" is S11 (it was S1: the digits "1", "1")
    assert sh._check_args("11", 2, 0.5)[0] == [11] and sh._check_args(9, 2, 0.5)[0] == [9]
    assert sh._check_args(["S1", 11.0, np.int64(5)], 2.0, 0.5) == ([1, 5, 11], 2, 0.5)
    # sequence_names: int() truncated 1.5 to S1, raw ValueError for "S9"
    assert sh.sequence_names("S9", "Photo") == sh.sequence_names(9, ["Photo"]) == [
        ("TakingPhoto", 1, "Photo 1"), ("TakingPhoto", 2, "Photo")]  # fmt: skip
    with pytest.raises(ArgumentError, match="subject"):
        sh.sequence_names(1.5)
    with pytest.raises(DTypeError, match="subject"):
        sh.sequence_names(None)


@pytest.mark.skipif(not _HAVE_H36M, reason="real H36M cameras not found")
def test_generate_h36m_reads_an_actions_iterator_once_for_every_subject(tmp_path):
    root = sh.generate_h36m(tmp_path / "h", subjects=("S1", 11), actions=iter(["Directions"]), frames=2.0,
                            render_scale=0.05, calibration=h36m_calibration_dir(), progress=False)  # fmt: skip
    truth = json.loads((root / sh.TRUTH_FILE).read_text())
    # by hand: both sub-actions of Directions for S1 and S11 (an iterator gave S11 none)
    names = sorted((r["subject"], r["name"]) for r in truth["sequences"])
    assert names == [(1, "Directions"), (1, "Directions 1"), (11, "Directions"), (11, "Directions 1")]
    assert truth["frames"] == 2 and truth["request"]["frames"] == 2


# --- deepfuse synth ------------------------------------------------------------------------------
def test_cli_h36m_frames_zero_is_an_error_not_the_default(tmp_path, capsys):
    out = tmp_path / "h"
    # "--frames 0" became 8 frames (args.frames or 8) and wrote a whole archive
    assert cli_main(["synth", str(out), "--dataset", "h36m", "--subjects", "1", "--frames", "0", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "frames: expected an integer >= 2, got 0" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1 and not out.exists()


def test_cli_out_is_a_file(tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("keep")
    # was "afile: File exists" (exit 1) from mkdir, after the checks; exit 1 (an unusable output path)
    assert cli_main(["synth", str(afile), "--subjects", "4", "--sequences", "walking2", "--frames", "2",
                     "--no-progress"]) == 1  # fmt: skip
    err = capsys.readouterr().err
    assert f"deepfuse synth: error: OUT: {afile} is a file, not a folder" in err
    assert len(err.strip().splitlines()) == 1 and afile.read_text() == "keep"


def test_chunk_is_part_of_the_request(tmp_path):
    """The matte noise is drawn per batch of ``chunk`` frames, so another chunk gives other mattes:
    a rerun with another chunk is another dataset (refused with overwrite=False), the same one is
    still a rerun."""
    out = tmp_path / "cap"
    generate(out, chunk=1, **TINY)
    rec = json.loads((out / "_synth_truth" / "generation.json").read_text())
    assert rec["request"]["chunk"] == 1
    generate(out, chunk=1, overwrite=False, **TINY)  # same request: fine
    with pytest.raises(ArgumentError, match="another"):
        generate(out, chunk=2, overwrite=False, **TINY)


# --- frames: an upper limit, checked before anything is written ----------------------------------
def test_max_frames_is_a_generous_fixed_limit():
    # 10^6 frames: 4.6 h at 60 Hz, far beyond any real TotalCapture / Human3.6M sequence (minutes)
    assert MAX_FRAMES == 1_000_000
    assert [j.frames for j in resolve_jobs(1, ["walking2"], 1_000_000)] == [1_000_000]  # the limit itself is fine
    assert [j.frames for j in resolve_jobs(1, ["walking2"], {"walking2": 1_000_000})] == [1_000_000]


@pytest.mark.parametrize(
    "frames, match",
    [
        (1_000_001, r"generate: frames: expected an integer in 1\.\.1000000, got 1000001 \(.*4\.6 h at 60 Hz\)"),
        (99999999999, r"generate: frames: expected an integer in 1\.\.1000000, got 99999999999"),
        (np.int64(10**12), r"generate: frames: expected an integer in 1\.\.1000000"),
        (1e12, r"generate: frames: expected an integer in 1\.\.1000000, got 1000000000000\.0"),
        ({"walking2": 10**11}, r"generate: frames\['walking2'\] \(S1 walking2\): expected an integer in 1\.\.1000000"),
    ],
)
def test_resolve_jobs_refuses_frames_above_the_limit(frames, match):
    with pytest.raises(ArgumentError, match=match):
        resolve_jobs((1,), ["walking2"], frames)


def test_generate_refuses_huge_frames_before_writing(tmp_path, no_motion):
    out = tmp_path / "big"
    with pytest.raises(ArgumentError, match="frames: expected an integer in 1..1000000, got 99999999999"):
        generate(out, **{**TINY, "frames": 99999999999})
    assert not out.exists()  # not even OUT/calibration.cal


def test_generate_h36m_refuses_huge_frames_before_writing(tmp_path, no_motion):
    out = tmp_path / "big"
    with pytest.raises(ArgumentError, match=r"frames: expected an integer in 2\.\.1000000, got 999999999999 \(.*50 Hz"):
        sh.generate_h36m(out, subjects=(1,), actions=("Directions",), frames=999999999999, render_scale=0.05,
                         progress=False)  # fmt: skip
    assert not out.exists()
    assert sh._check_args((1,), 1_000_000, 0.5)[1] == 1_000_000


@pytest.mark.parametrize(
    "extra, low",
    [
        (["--subjects", "1", "--sequences", "walking2", "--frames", "99999999999"], 1),
        (["--dataset", "h36m", "--subjects", "1", "--frames", "999999999999"], 2),
    ],
)
def test_cli_huge_frames_is_a_usage_error_and_writes_nothing(tmp_path, capsys, no_motion, extra, low):
    out = tmp_path / "s_big"
    assert (
        cli_main(["synth", str(out), *extra, "--render-scale", "0.125" if low == 1 else "0.05", "--no-progress"]) == 2
    )
    one_error_line(capsys, "deepfuse synth: error: --frames: ", f"expected an integer in {low}..1000000")
    assert not out.exists()


# --- a generation that fails half way ------------------------------------------------------------
def test_a_generation_that_fails_half_way_can_be_rerun_and_overwritten(tmp_path, monkeypatch):
    """Out of memory (or Ctrl-C) after OUT was written to: the rerun of the same request completes
    the folder, byte for byte as a fresh one, and another request with overwrite=True replaces it
    (both were refused: "holds calibration.cal but no record of deepfuse synth")."""
    real = motion.generate_motion
    out, fresh = tmp_path / "half", tmp_path / "fresh"

    def oom(*args, **kw):
        raise MemoryError("Unable to allocate 745. GiB")

    monkeypatch.setattr(motion, "generate_motion", oom)
    with pytest.raises(MemoryError):
        generate(out, **TINY)
    assert (out / "calibration.cal").is_file()  # the generator had started writing
    monkeypatch.setattr(motion, "generate_motion", real)

    generate(out, **TINY, overwrite=False)  # the same request: finished in place
    generate(fresh, **TINY)
    assert tree(out) == tree(fresh) and len(tree(out)) > 20
    for rel in tree(fresh):
        if (fresh / rel).is_file() and not rel.endswith(".npz"):
            assert filecmp.cmp(out / rel, fresh / rel, shallow=False), rel
    assert "complete" not in json.loads((out / "_synth_truth/generation.json").read_text())

    monkeypatch.setattr(motion, "generate_motion", oom)
    with pytest.raises(MemoryError):
        generate(out, **{**TINY, "frames": 3}, overwrite=True)
    monkeypatch.setattr(motion, "generate_motion", real)
    with pytest.raises(ArgumentError, match="already holds another generated dataset"):
        generate(out, **TINY, overwrite=False)  # the half-written request is recorded, and it is another one
    generate(out, **{**TINY, "sequences": ["acting3"]}, overwrite=True)
    assert sorted(p.name for p in (out / "vicon" / "S4").iterdir()) == ["acting3"]


@pytest.mark.skipif(not _HAVE_H36M, reason="real H36M cameras not found")
def test_a_h36m_generation_that_fails_half_way_can_be_rerun(tmp_path, monkeypatch):
    real = motion.generate_motion
    out = tmp_path / "h"
    kw = {"subjects": (1,), "actions": ("Directions",), "frames": 2, "render_scale": 0.05, "progress": False,
          "calibration": h36m_calibration_dir()}  # fmt: skip

    def oom(*args, **kw):
        raise MemoryError("Unable to allocate")

    monkeypatch.setattr(motion, "generate_motion", oom)
    with pytest.raises(MemoryError):
        sh.generate_h36m(out, **kw)
    assert (out / "camera-parameters.json").is_file()
    monkeypatch.setattr(motion, "generate_motion", real)
    root = sh.generate_h36m(out, **kw, overwrite=True)
    truth = json.loads((root / sh.TRUTH_FILE).read_text())
    assert sorted(r["name"] for r in truth["sequences"]) == ["Directions", "Directions 1"]


# --- sequences: names of the TotalCapture form ---------------------------------------------------
@pytest.mark.parametrize("name", ["nosuchseq", "wakling2", "walking", "walking0", "walking02", "walk2", "acting_3",
                                  "freestyle1x", "demo"])  # fmt: skip
def test_a_name_without_the_totalcapture_form_is_an_error(name):
    with pytest.raises(ArgumentError, match=rf"generate: sequences: '{name}' is no TotalCapture sequence name: "
                       r"expected rom, walking, freestyle or acting followed by a take number") as info:  # fmt: skip
        resolve_jobs((1,), ["walking2", name], 2)
    assert "demo, full, train, test" in str(info.value)  # a preset is fine alone
    with pytest.raises(ArgumentError, match=rf"sequences\[S4\]: '{name}' is no TotalCapture") as info:
        resolve_jobs((4,), {4: [name]}, 2)
    assert "preset" not in str(info.value)


def test_names_of_the_totalcapture_form_in_any_case_still_work():
    got = [
        (j.sequence, j.split) for j in resolve_jobs(1, ["Walking2", "ROM1", "acting12", "FreeStyle3", "walking10"], 2)
    ]
    assert got == [("Walking2", "test"), ("ROM1", "train"), ("acting12", "train"), ("FreeStyle3", "test"),
                   ("walking10", "train")]  # fmt: skip
    assert len(resolve_jobs((1, 4), "demo")) == 4 + 3 + 3  # S1: 4 training + 3 test, S4: 3 test
    with pytest.raises(ArgumentError, match="bad sequence name"):
        resolve_jobs(1, ["walking2/x"], 2)


def test_cli_misspelt_sequence_is_a_usage_error_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "s"
    rc = cli_main(["synth", str(out), "--subjects", "1", "--sequences", "wakling2", "--frames", "2",
                   "--render-scale", "0.125", "--no-progress"])  # fmt: skip
    assert rc == 2  # not a freestyle training sequence "wakling2"
    one_error_line(capsys, "deepfuse synth: error: --sequences: 'wakling2' is no TotalCapture sequence name",
                    "rom, walking, freestyle or acting")  # fmt: skip
    assert not out.exists()
    # a preset inside a list is a name too (it made a sequence called "demo")
    assert cli_main(["synth", str(out), "--sequences", "walking2,demo", "--frames", "2", "--no-progress"]) == 2
    one_error_line(capsys, "--sequences: 'demo' is no TotalCapture sequence name", "or one preset alone")
    assert not out.exists()


def test_a_misspelt_sequence_is_refused_before_anything_is_generated(tmp_path, no_motion):
    with pytest.raises(ArgumentError, match="'wakling2' is no TotalCapture sequence name"):
        generate(tmp_path / "s", **{**TINY, "sequences": ["wakling2"]})
    assert not (tmp_path / "s").exists()


# --- the matte video writer's codec (deepfuse.synth.writers.MatteVideoWriter) ---------------------


@pytest.mark.parametrize(("codec", "kind"), [("aac", "audio"), ("mov_text", "subtitle")])
def test_matte_video_writer_rejects_a_codec_that_is_no_video_encoder(tmp_path, codec, kind):
    av = pytest.importorskip("av")
    from deepfuse.synth.writers import MatteVideoWriter

    try:
        av.codec.Codec(codec, "w")
    except Exception:
        pytest.skip(f"this PyAV build has no {codec} encoder")
    out = tmp_path / "m.mp4"
    with pytest.raises(ArgumentError, match=rf"^codec: '{codec}' is not a video encoder \({kind} codec\)$") as ei:
        MatteVideoWriter(out, 16, 16, codec=codec, pix_fmt="gray")
    assert isinstance(ei.value, ValueError)
    assert list(tmp_path.iterdir()) == []  # nothing written, no temporary left


def test_matte_video_writer_names_an_unknown_codec(tmp_path):
    """An unknown codec (PyAV's UnknownCodecError is a bare ValueError carrying only the name) is
    an ArgumentError naming the argument; nothing is left on disk."""
    pytest.importorskip("av")
    from deepfuse.synth.writers import MatteVideoWriter

    with pytest.raises(ArgumentError, match=r"^codec: 'no_such_codec' is not an encoder this PyAV/FFmpeg build has$"):
        MatteVideoWriter(tmp_path / "m.mp4", 16, 16, codec="no_such_codec", pix_fmt="gray")
    assert list(tmp_path.iterdir()) == []
