"""The synthetic AuxFields ``.sensors`` files (``deepfuse synth --aux-fields``): where the official
archive keeps them (``gyro_mag/s{N}/{Seq}_Xsens_AuxFields.sensors``) or beside the plain file,
read back by the TotalCapture reader, and a magnetometer that is the Earth's field seen through
the written orientation (checked with scipy on the file's own quaternions, parsed here)."""

from __future__ import annotations

import argparse
import filecmp
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from deepfuse import skeleton
from deepfuse.data import doctor
from deepfuse.data import totalcapture as tc
from deepfuse.errors import ArgumentError
from deepfuse.synth import generate
from deepfuse.synth.pipeline import check_aux_fields

FRAMES = 40
#: the Earth's field the generator documents, written out here: unit norm, 66.5 degrees below the
#: horizontal, horizontal part along Xsens +x (magnetic north), z up
M_WORLD = np.array([math.cos(math.radians(66.5)), 0.0, -math.sin(math.radians(66.5))])
TINY = dict(subjects=(1,), sequences=["walking2"], frames=3, seed=4, render_scale=0.1, matte_format="png",
            progress=False, workers=1, frame_mismatch=False)  # fmt: skip


def parse_aux(path: Path) -> np.ndarray:
    """-> (N, 13, 13) qw qx qy qz ax ay az gx gy gz mx my mz, IMU_NAMES order (own parser)."""
    lines = path.read_text().split("\n")
    ns, nf = (int(v) for v in lines[0].split("\t"))
    assert ns == 13 and lines[-1] == ""
    out = np.zeros((nf, ns, 13))
    i = 1
    for f in range(nf):
        assert lines[i] == str(f + 1)
        for s in range(ns):
            tok = lines[i + 1 + s].split("\t")
            assert tok[0] == skeleton.IMU_NAMES[s] and len(tok) == 14
            out[f, s] = [float(v) for v in tok[1:]]
        i += 1 + ns
    assert i == len(lines) - 1
    return out


@pytest.fixture(scope="module")
def official(tmp_path_factory) -> Path:
    """One noisy sequence with AuxFields at the default (official) place."""
    out = tmp_path_factory.mktemp("aux") / "tc"
    generate(out, subjects=(1,), sequences=["acting1"], frames=FRAMES, seed=5, render_scale=0.1, matte_format="png",
             progress=False, workers=1, aux_fields=True)  # fmt: skip
    return out


def test_official_place_and_reader(official: Path):
    path = official / "gyro_mag/s1/Acting1_Xsens_AuxFields.sensors"
    assert path.is_file()
    assert not list((official / "imu/s1").glob("*AuxFields*"))  # not beside the plain file as well
    ds = tc.TotalCapture(official, prefer_aux=True)
    assert ds.sequences() == [(1, "acting1")]
    aux = ds.open(1, "acting1")
    assert aux.paths["sensors"] == path
    rows = parse_aux(path)
    raw = aux.imu_raw
    assert raw.gyro is not None and raw.mag is not None
    np.testing.assert_array_equal(raw.gyro, rows[..., 7:10])
    np.testing.assert_array_equal(raw.mag, rows[..., 10:13])
    assert np.abs(raw.gyro).max() > 0.1  # the performer moves
    plain = tc.TotalCapture(official).open(1, "acting1")  # the plain file still wins by default
    assert plain.paths["sensors"] == official / "imu/s1/s1_acting1_Xsens.sensors"
    assert plain.imu_raw.gyro is None
    np.testing.assert_array_equal(raw.q_imu, plain.imu_raw.q_imu)
    np.testing.assert_array_equal(raw.acc, plain.imu_raw.acc)


def test_magnetometer_is_the_earth_field_in_the_sensor_frame(official: Path):
    rows = parse_aux(official / "gyro_mag/s1/Acting1_Xsens_AuxFields.sensors")
    n = rows.shape[0]
    q = rows[..., :4].reshape(-1, 4)
    r = Rotation.from_quat(q[:, [1, 2, 3, 0]])  # sensor -> Xsens world (scipy is x-y-z-w)
    want = r.inv().apply(M_WORLD).reshape(n, 13, 3)  # R(q)^T m_world
    mag = rows[..., 10:13]
    res = mag - want
    rms = float(np.sqrt(np.mean(res**2)))
    # documented noise: 0.005 white + 0.02 slow disturbance per axis (about 0.02 in all)
    assert 0.005 < rms < 0.05, rms
    assert np.abs(res).max() < 0.12
    # the wrong way round (R m instead of R^T m) is far off: the check can tell
    assert np.sqrt(np.mean((mag - r.apply(M_WORLD).reshape(n, 13, 3)) ** 2)) > 0.3
    norm = np.linalg.norm(mag, axis=-1)
    assert abs(float(norm.mean()) - 1.0) < 0.03 and float(norm.std()) < 0.05
    # the disturbance is slow: consecutive frames differ by much less than the residual itself
    assert np.sqrt(np.mean(np.diff(res, axis=0) ** 2)) < 0.6 * rms
    # gravity and field keep the dip angle: the accelerometer's up (specific force at ~rest) and
    # the field make 90 + 66.5 degrees on average (motion and noise blur single frames)
    acc = rows[..., 4:7]
    cos = np.sum(acc * mag, axis=-1) / (np.linalg.norm(acc, axis=-1) * norm)
    assert abs(float(np.degrees(np.arccos(np.median(cos)))) - 156.5) < 6.0


def test_doctor_has_no_warnings_on_an_auxfields_tree(official: Path):
    rep = doctor.diagnose(official)
    bad = [i for i in rep.all_issues() if i.severity != "info"]
    assert not bad, doctor.format_report(rep, verbose=True)
    assert [(s.subject, s.sequence) for s in rep.sequences] == [(1, "acting1")]


def test_beside_layout_and_same_content(tmp_path: Path):
    """ "beside" puts the same bytes next to the plain file; the magnetometer draws do not change
    the other files (a run without AuxFields writes the same plain .sensors)."""
    off, bes, none = tmp_path / "off", tmp_path / "bes", tmp_path / "none"
    generate(off, **TINY, aux_fields="official")
    generate(bes, **TINY, aux_fields="beside")
    generate(none, **TINY)
    path = bes / "imu/s1/s1_walking2_Xsens_AuxFields.sensors"
    assert path.is_file() and not (bes / "gyro_mag").exists() and not (none / "gyro_mag").exists()
    assert filecmp.cmp(path, off / "gyro_mag/s1/Walking2_Xsens_AuxFields.sensors", shallow=False)
    plain = "imu/s1/s1_walking2_Xsens.sensors"
    assert filecmp.cmp(bes / plain, none / plain, shallow=False)
    assert filecmp.cmp(off / plain, none / plain, shallow=False)
    seq = tc.TotalCapture(bes, prefer_aux=True).open(1, "walking2")
    assert seq.paths["sensors"] == path
    np.testing.assert_array_equal(seq.imu_raw.mag, parse_aux(path)[..., 10:13])


def test_overwrite_deletes_the_gyro_mag_folder(tmp_path: Path):
    out = tmp_path / "o"
    generate(out, **TINY, aux_fields=True)
    assert (out / "gyro_mag/s1").is_dir()
    generate(out, **TINY, overwrite=True)  # another request: what synth wrote is deleted first
    assert not (out / "gyro_mag").exists() and (out / "imu/s1/s1_walking2_Xsens.sensors").is_file()


@pytest.mark.parametrize(
    "value, want",
    [(True, "official"), (1, "official"), (False, None), (None, None), ("official", "official"),
     ("Beside", "beside")],
)  # fmt: skip
def test_check_aux_fields(value, want):
    assert check_aux_fields(value) == want


@pytest.mark.parametrize("value", ["gyro_mag", "", 2, ["official"]])
def test_bad_aux_fields_value_writes_nothing(tmp_path: Path, value):
    out = tmp_path / "x"
    with pytest.raises(ArgumentError, match=r"generate: aux_fields: expected one of 'official', 'beside'"):
        generate(out, **TINY, aux_fields=value)
    assert not out.exists()


def _parser() -> argparse.ArgumentParser:
    from deepfuse.synth import cli

    p = argparse.ArgumentParser()
    cli.configure_parser(p)
    return p


def test_cli_option_values(capsys):
    p = _parser()
    assert p.parse_args(["OUT"]).aux_fields is False
    args = p.parse_args(["--aux-fields", "OUT"])  # a plain flag: its place does not matter
    assert args.aux_fields is True and args.aux_fields_layout is None and args.out == "OUT"
    assert p.parse_args(["OUT", "--aux-fields", "--aux-fields-layout", "beside"]).aux_fields_layout == "beside"
    with pytest.raises(SystemExit) as info:
        p.parse_args(["OUT", "--aux-fields", "--aux-fields-layout", "gyro_mag"])
    assert info.value.code == 2
    assert "--aux-fields-layout: invalid choice: 'gyro_mag'" in capsys.readouterr().err


def test_cli_writes_the_chosen_layout(tmp_path: Path):
    from deepfuse.cli import main

    common = ["--subjects", "1", "--sequences", "walking2", "--frames", "3", "--render-scale", "0.1", "--format",
              "png", "--no-progress", "--workers", "1"]  # fmt: skip
    assert main(["synth", "--aux-fields", str(tmp_path / "a"), *common]) == 0
    assert (tmp_path / "a/gyro_mag/s1/Walking2_Xsens_AuxFields.sensors").is_file()
    assert main(["synth", str(tmp_path / "b"), *common, "--aux-fields", "--aux-fields-layout", "beside"]) == 0
    assert (tmp_path / "b/imu/s1/s1_walking2_Xsens_AuxFields.sensors").is_file()
    assert not (tmp_path / "b/gyro_mag").exists()
    assert main(["synth", str(tmp_path / "c"), *common, "--aux-fields-layout", "beside"]) == 2  # needs --aux-fields
    assert not (tmp_path / "c").exists()
