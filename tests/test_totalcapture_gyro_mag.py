"""The TotalCapture reader finds the official archive's ``gyro_mag/s{N}/{Seq}_Xsens_AuxFields.sensors``."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from deepfuse.data import totalcapture as tc

FIXTURE = Path(__file__).parent / "fixtures" / "tc_mini"
HEAD = tc.skeleton.IMU_NAMES.index("Head")


@pytest.fixture()
def tree(tc_mini: Path) -> Path:
    dst = tc_mini  # conftest: a writable copy of tests/fixtures/tc_mini
    src = dst / "imu/S1/s1_Acting1_Xsens.sensors"
    lines = []
    for ln in src.read_text().splitlines():  # the AuxFields layout: gyro and magnetometer after acc
        lines.append(ln + ("\t0.1\t0.2\t0.3\t40\t-3\t12" if len(ln.split("\t")) == 8 else ""))
    gm = dst / "gyro_mag" / "s1"
    gm.mkdir(parents=True)
    (gm / "Acting1_Xsens_AuxFields.sensors").write_text("\n".join(lines) + "\n")
    return dst


def test_gyro_mag_folder_is_searched(tree: Path):
    seq = tc.TotalCapture(tree).open(1, "acting1")
    assert seq.paths["sensors"].name == "s1_Acting1_Xsens.sensors"  # the plain file wins by default
    assert seq.imu_raw.gyro is None
    aux = tc.TotalCapture(tree, prefer_aux=True).open(1, "acting1")
    assert aux.paths["sensors"] == tree / "gyro_mag/s1/Acting1_Xsens_AuxFields.sensors"
    np.testing.assert_allclose(aux.imu_raw.gyro[0, 0], [0.1, 0.2, 0.3])
    # the same orientations either way
    np.testing.assert_array_equal(aux.imu_raw.q_imu, seq.imu_raw.q_imu)


def test_only_the_official_aux_file(tree: Path):
    (tree / "imu/S1/s1_Acting1_Xsens.sensors").unlink()
    ds = tc.TotalCapture(tree)
    assert (1, "acting1") in ds.sequences()
    imu = ds.open(1, "Acting1").imu_raw
    np.testing.assert_allclose(imu.gyro[2, 12], [0.1, 0.2, 0.3])
    np.testing.assert_allclose(imu.mag[2, 12], [40, -3, 12])
    np.testing.assert_allclose(imu.q_imu[1, HEAD], [0.5, 0.5, 0.5, 0.5])


def test_gyro_mag_alone_still_lists_the_sequence(tree: Path):
    assert (1, "acting1") in tc.TotalCapture(tree).sequences()
    for d in ("imu", "vicon"):  # nothing else names the sequence now
        shutil.rmtree(tree / d)
    assert tc.TotalCapture(tree).sequences() == [(1, "acting1")]
