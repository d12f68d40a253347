"""deepfuse.synth at its edges: the writers' refusals, the IMU streams (shared heading, gyro from
the true rotation, magnetometer from the reported orientation, correlated noise in seconds), the
synthetic Human3.6M archive (MATLAB masks, lens maps, capture centre, noise sizes), the
pipeline's partial flags, seeds, stream counts and presets, the renderer's capsules, edge noise
and holes, the body's scaling and mounts, and the motion's limits. Each test states the
behaviour it pins; references are hand-computed or independent (h5py, scipy)."""

from __future__ import annotations

import numpy as np
import pytest

from deepfuse.errors import ArgumentError
from deepfuse.geometry import Camera
from deepfuse.skeleton import TC_INDEX
from deepfuse.synth import writers


def _q_acc(n: int = 2):
    q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 13, 1))
    return q, np.zeros((n, 13, 3))


def test_write_sensors_refuses_mag_without_gyro(tmp_path):
    """write_sensors: a magnetometer without gyro is an ArgumentError naming mag (the AuxFields
    columns are gyro, then mag), and no file is written: the mag values must not vanish silently
    into a plain 8-column file."""
    q, acc = _q_acc()
    path = tmp_path / "s1_x_Xsens.sensors"
    with pytest.raises(ArgumentError, match="mag"):
        writers.write_sensors(path, q, acc, mag=np.ones((2, 13, 3)))
    assert not path.exists()


def test_write_calibration_refuses_a_skewed_camera(tmp_path):
    """write_calibration: calibration.cal has no skew field, so a camera with K[0, 1] != 0 is an
    ArgumentError naming the camera (its skew would be dropped without a word); the same camera
    without skew is written."""
    K = np.array([[1000.0, 2.5, 960.0], [0.0, 1000.0, 540.0], [0.0, 0.0, 1.0]])
    cam = Camera(K, np.eye(3), np.array([0.0, 0.0, 3000.0]), image_size=(1920, 1080), name="skewcam")
    path = tmp_path / "calibration.cal"
    with pytest.raises(ArgumentError, match="skewcam"):
        writers.write_calibration(path, [cam])
    assert not path.exists()
    K0 = K.copy()
    K0[0, 1] = 0.0
    writers.write_calibration(path, [Camera(K0, np.eye(3), np.array([0.0, 0.0, 3000.0]), name="ok")])
    assert path.read_text().splitlines()[0] == "1 1"


def test_mat_masks_beyond_26_frames_keep_distinct_matlab_ref_names(tmp_path):
    """MatMaskWriter names its ``#refs#`` members the MATLAB way (a..z, then ba, bb, ...): a trial
    of 30 masks (more than 26, which every real trial has) writes 30 distinct members, the 27th
    named ``ba``, and the ``Masks`` cell dereferences to the masks in order (h5py, the MATLAB
    way: transpose)."""
    h5py = pytest.importorskip("h5py")
    from deepfuse.synth import h36m as sh

    n = 30
    masks = np.zeros((n, 3, 40), dtype=bool)
    for i in range(n):
        masks[i, i % 3, i] = True  # a different pixel per frame
    path = tmp_path / "Walking 1.54138969.mat"
    assert sh.write_mat_masks(path, masks) == n
    with h5py.File(path, "r") as f:
        names = sorted(f["#refs#"].keys())
        assert len(names) == n
        assert "ba" in names and "bd" in names and "be" not in names
        cell = f["Masks"]
        got = np.stack([f[cell[i, 0]][()].T for i in range(n)])
    np.testing.assert_array_equal(got, masks.astype(np.uint8))


def test_mat_mask_writer_refuses_an_empty_trial(tmp_path):
    """write_mat_masks with no mask at all is an ArgumentError (a mask file must hold at least
    one frame) and leaves neither the file nor its temporary file behind."""
    pytest.importorskip("h5py")
    from deepfuse.synth import h36m as sh

    path = tmp_path / "Walking 1.54138969.mat"
    with pytest.raises(ArgumentError, match="at least one mask"):
        sh.write_mat_masks(path, [])
    assert list(tmp_path.iterdir()) == []


#: canonical (z up) -> Vicon (y up): vicon = (x, z, -y), written out by hand
M_C2V = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def test_imu_alignment_is_a_shared_heading_with_a_few_degrees_per_sensor():
    """make_calibration: q_ref = q_(canonical->Vicon) ⊗ Rz(heading) with one shared heading plus a
    per-sensor deviation of about 3 degrees (std): M_C2V^T R(q_ref) is a rotation about z for
    every sensor, and the 13 headings lie within 15 degrees (5 sigma) of their circular mean."""
    from scipy.spatial.transform import Rotation

    from deepfuse.synth import imus

    for seed in range(5):
        cal = imus.make_calibration(np.random.default_rng(seed))
        R = M_C2V.T @ Rotation.from_quat(cal.q_ref[:, [1, 2, 3, 0]]).as_matrix()  # (13, 3, 3)
        np.testing.assert_allclose(R[:, 2, 2], 1.0, atol=1e-9)
        head = np.arctan2(R[:, 1, 0], R[:, 0, 0])
        mean = np.angle(np.exp(1j * head).mean())
        dev = np.degrees(np.abs(np.angle(np.exp(1j * (head - mean)))))
        assert dev.max() < 15.0, (seed, dev.round(1))


def test_h36m_lens_undistortion_inverts_the_reference_distortion():
    """_undistort_normalized inverts the ``"h36m"`` model (k1, k2, k3, p1, p2) as tests/reference.py
    writes it (radial, tangential ``p1 y + p2 x`` and the ``p2 r^2`` / ``p1 r^2`` terms): the
    undistorted points, distorted again by that independent formula, land on the input grid
    (|x|, |y| <= 0.55, the corners of a Human3.6M image) to 1e-9. Distortion values of the real
    camera 54138969's size, with p1 != p2 so that swapping them shows."""
    from deepfuse.synth import h36m as sh

    k1, k2, k3, p1, p2 = -0.207, 0.247, -0.0031, -0.00097, -0.00143
    xd, yd = np.meshgrid(np.linspace(-0.55, 0.55, 23), np.linspace(-0.55, 0.55, 23))
    x, y = sh._undistort_normalized(xd, yd, np.array([k1, k2, k3, p1, p2]))
    r2 = x**2 + y**2
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    tan = p1 * y + p2 * x
    np.testing.assert_allclose(x * (radial + tan) + p2 * r2, xd, atol=1e-9)
    np.testing.assert_allclose(y * (radial + tan) + p1 * r2, yd, atol=1e-9)
    assert np.abs(x - xd).max() > 0.01  # the distortion is not negligible here


def test_gyro_of_a_two_frame_sequence_is_the_turn_rate():
    """simulate_imus on a sequence of only 2 frames (the shortest with a time derivative): a body
    turning at 1.2 rad/s about the vertical reads R(q_imu)^T (0, 0, 1.2) rad/s in both frames (the
    one-sided difference is exact to O(dt^2) for a constant rate), not zeros; a single frame has
    no rate and reads zero."""
    from scipy.spatial.transform import Rotation

    from deepfuse.synth import _rot, body, imus, make_subjects, motion

    s = make_subjects(0)[1]
    w = 1.2
    for n in (2, 1):
        yaw = _rot.rz(w * np.arange(n) / motion.FPS)
        loc = np.broadcast_to(np.eye(3), (n, 21, 3, 3)).copy()
        pos, rot = body.forward_kinematics(s, np.tile([0.0, 0.0, 1000.0], (n, 1)), yaw @ body.REST_FRAME, loc)
        cal = imus.make_calibration(np.random.default_rng(2))
        d = imus.simulate_imus(s, pos, rot, cal, np.random.default_rng(1), imus.ImuNoise.none())
        want = Rotation.from_quat(d.q_imu.reshape(-1, 4)[:, [1, 2, 3, 0]]).inv().apply([0.0, 0.0, w])
        np.testing.assert_allclose(d.gyro.reshape(-1, 3), want if n == 2 else 0.0 * want, atol=2e-3)


def _still_imus(n: int, seed: int, **noise):
    """The calibration and the IMU data of subject S2 (make_subjects(0)[1]) standing still in the
    rest pose for ``n`` frames, the given noise terms the only error (alignment seed 0, noise
    seed ``seed``)."""
    import dataclasses

    from deepfuse.synth import body, imus, make_subjects

    s = make_subjects(0)[1]
    loc = np.broadcast_to(np.eye(3), (n, 21, 3, 3)).copy()
    pos, rot = body.forward_kinematics(s, np.tile([0.0, 0.0, 1000.0], (n, 1)), np.tile(body.REST_FRAME, (n, 1, 1)), loc)
    cal = imus.make_calibration(np.random.default_rng(0))
    nz = dataclasses.replace(imus.ImuNoise.none(), **noise)
    return cal, imus.simulate_imus(s, pos, rot, cal, np.random.default_rng(seed), nz)


def test_orientation_noise_has_the_documented_std_and_is_correlated_over_a_tenth_of_a_second():
    """ImuNoise.orientation_deg is the per-axis std (degrees) of an orientation noise correlated
    over 0.1 s: with it as the only error on a still body, the rotation from the true sensor
    orientation conj(q_ref) ⊗ q_bone_vicon ⊗ q_bone_calib to q_imu has a rotation vector of
    per-axis std 2.0 deg (within 20 %), and consecutive frames (1/60 s apart) are nearly equal
    (lag-1 autocorrelation above 0.9; white noise would give about 0)."""
    from scipy.spatial.transform import Rotation

    def sp(q):
        return Rotation.from_quat(np.asarray(q).reshape(-1, 4)[:, [1, 2, 3, 0]])

    n = 600
    cal, d = _still_imus(n, 4, orientation_deg=2.0)
    ref = sp(np.repeat(cal.q_ref[None], n, 0))
    calib = sp(np.repeat(cal.q_bone_calib[None], n, 0))
    true = ref.inv() * sp(d.q_bone_true_vicon) * calib
    e = np.degrees((true.inv() * sp(d.q_imu)).as_rotvec()).reshape(n, 13, 3)
    assert 1.6 < e.std() < 2.4, e.std()
    e0 = e - e.mean(axis=0)
    lag1 = (e0[1:] * e0[:-1]).sum() / (e0 * e0).sum()
    assert lag1 > 0.9, lag1


def test_lens_map_of_a_distortion_free_camera_at_full_scale_is_the_identity():
    """LensMap at scale 1 of a camera without distortion: the smallest canvas is the image itself
    (same size, same K) and every image pixel shows the canvas pixel at its own place (index =
    row * W + column), so apply() returns the canvas images unchanged; a canvas one column
    narrower is refused."""
    from deepfuse.synth import h36m as sh

    K = np.array([[1145.0, 0.0, 512.5], [0.0, 1144.0, 515.5], [0.0, 0.0, 1.0]])
    cam = Camera(K, np.eye(3), np.zeros(3), image_size=(1000, 1002), name="c")
    lens = sh.LensMap(cam, 1.0)
    assert lens.canvas_size == (1000, 1002)
    np.testing.assert_allclose(lens.canvas.K, K, atol=1e-9)
    np.testing.assert_array_equal(lens.index, np.arange(1000 * 1002).reshape(1002, 1000))
    imgs = np.random.default_rng(0).integers(0, 256, (2, 1002, 1000), dtype=np.uint8)
    np.testing.assert_array_equal(lens.apply(imgs), imgs)
    with pytest.raises(ArgumentError, match="canvas_size"):
        sh.LensMap(cam, 1.0, (999, 1002))


def test_magnetometer_follows_the_reported_orientation_with_its_drift():
    """The magnetometer is the Earth field seen through the sensor's *reported* orientation
    (imus module docstring): with a large heading drift as the only error, R(q_imu) m equals
    EARTH_FIELD_XSENS in every frame, although q_imu has drifted away from the true orientation."""

    from scipy.spatial.transform import Rotation

    from deepfuse.synth import imus

    n = 120
    _, d = _still_imus(n, 7, drift_deg=20.0, drift_timescale_s=0.3)
    world = Rotation.from_quat(d.q_imu.reshape(-1, 4)[:, [1, 2, 3, 0]]).apply(d.mag.reshape(-1, 3))
    np.testing.assert_allclose(world, np.tile(imus.EARTH_FIELD_XSENS, (n * 13, 1)), atol=1e-9)
    np.testing.assert_allclose(imus.EARTH_FIELD_XSENS, [0.39875, 0.0, -0.91706], atol=1e-5)  # cos, sin 66.5 deg


def test_gyro_reads_the_true_rotation_not_the_orientation_noise():
    """The gyro is the angular velocity of the *true* sensor frame (imus module docstring): on a
    still body with a large orientation noise (5 deg) as the only error, the reported orientation
    wobbles but the noise-free gyro reads zero."""
    n = 60
    _, d = _still_imus(n, 4, orientation_deg=5.0)
    assert np.abs(np.diff(d.q_imu, axis=0)).max() > 1e-3  # the reported orientation moves
    np.testing.assert_allclose(d.gyro, 0.0, atol=1e-9)


def test_h36m_capture_centre_is_where_the_optical_axes_meet():
    """_capture_centre: for four cameras on a ring all looking at the world point (300, -200,
    1100) mm, the point closest to every optical axis is that point: its (x, y) is returned."""
    from deepfuse.synth import h36m as sh
    from reference import look_at

    target = np.array([300.0, -200.0, 1100.0])
    cams = []
    for k, ang in enumerate(np.radians([20.0, 110.0, 200.0, 290.0])):
        pos = target + np.array([4000.0 * np.cos(ang), 4000.0 * np.sin(ang), 700.0 + 300.0 * k])
        R, t = look_at(pos, target)
        cams.append(Camera([[1000.0, 0.0, 500.0], [0.0, 1000.0, 500.0], [0.0, 0.0, 1.0]], R, t))
    np.testing.assert_allclose(sh._capture_centre(cams), target[:2], atol=1e-6)


def test_partial_flags_and_fraction_of_a_generated_sequence(tmp_path):
    """generate's truth ``partial`` flags a frame where any joint leaves any camera's image (one
    joint in one camera is enough), as the library's own deepfuse.sample.partial_flags computes
    it from the truth joints and the written cameras; ``joints_out`` counts those joints per
    camera; the summary's ``partial_fraction`` is the mean over the requested ``frames`` only
    (not the deliberate extra frames of the mismatch)."""
    import json

    from deepfuse.sample import partial_flags
    from deepfuse.synth import generate

    frames = 150
    res = generate(tmp_path / "tc", subjects=(1,), sequences=["walking2"], frames=frames, seed=0,
                   render_scale=0.0625, matte_format="png", progress=False, matte_noise=None,
                   imu_noise=None)  # fmt: skip
    with np.load(tmp_path / "tc" / "_synth_truth" / "S1" / "walking2.npz") as d:
        partial, joints_out, joints = d["partial"], d["joints_out"], d["joints"]
        cams = [Camera.from_dict(c) for c in json.loads(str(d["cameras"]))]
    want = partial_flags(joints, cams)
    assert want.any() and not want.all()
    np.testing.assert_array_equal(partial, want)
    np.testing.assert_array_equal(joints_out.sum(axis=1) > 0, want)
    assert partial.shape[0] > frames  # seed 0 draws extra frames for this sequence
    assert res["sequences"][0]["partial_fraction"] == round(float(want[:frames].mean()), 4)


def test_h36m_trial_is_centred_on_the_hips_mean_not_the_first_frame():
    """_clip puts the Hips' *mean* xy over the trial on the capture centre (its docstring), so a
    walking trial is centred in the capture volume: the mean of joint 0 (Hip) equals the centre to
    1e-6 mm while the first frame's Hip is elsewhere (the subject walks); the height is untouched."""
    from deepfuse.synth import h36m as sh

    subj = sh._body.make_subjects(0, [1])[1]
    centre = np.array([250.0, -400.0])
    j32, a, b, r = sh._clip(subj, "Walking", 1, "Walking 1", 40, 0, centre)
    np.testing.assert_allclose(j32[:, 0, :2].mean(axis=0), centre, atol=1e-6)
    assert np.linalg.norm(j32[0, 0, :2] - centre) > 20.0
    assert 700.0 < j32[:, 0, 2].mean() < 1300.0  # Hip height in mm, not shifted


def test_h36m_matte_noise_sizes_scale_from_1920_wide_pixels_to_the_canvas(monkeypatch):
    """_render_views: the studio's matte-noise sizes are given in 1920-wide pixels, so the
    renderer of a canvas at ``scale`` times a 1000-pixel-wide camera gets render_scale
    scale * 1000 / 1920 (0.5 -> 0.2604...), not the canvas scale itself."""
    from deepfuse.synth import h36m as sh

    seen = []

    class Recording(sh.MatteRenderer):
        def __init__(self, cameras, rng, noise=None, render_scale=0.25):
            seen.append(render_scale)
            super().__init__(cameras, rng, noise, render_scale)

    monkeypatch.setattr(sh, "MatteRenderer", Recording)
    K = np.array([[1145.0, 0.0, 512.5], [0.0, 1144.0, 515.5], [0.0, 0.0, 1.0]])
    cam = Camera(K, np.eye(3), np.array([0.0, 0.0, 4000.0]), image_size=(1000, 1002), name="c")
    lens = sh.LensMap(cam, 0.5)
    a = b = np.zeros((1, 1, 3))
    views = list(sh._render_views([lens], [cam], a, b, np.array([[100.0, 100.0]]), np.random.default_rng(0),
                                  sh.MatteNoise.none()))  # fmt: skip
    assert len(views) == 1 and views[0][0].shape == (1002, 1000)
    assert seen == [pytest.approx(0.5 * 1000 / 1920)]


def test_presets_give_subjects_beyond_s5_test_sequences_only():
    """resolve_jobs under a preset: S1-S3 are the seen subjects (training and test sequences);
    S4, S5 *and any other subject* (here S6, S7) are unseen and get the test sequences only
    (generate's docstring)."""
    from deepfuse.synth import pipeline

    jobs = pipeline.resolve_jobs([2, 6, 7], "demo")
    by = {s: [j.sequence for j in jobs if j.subject == s] for s in (2, 6, 7)}
    assert by[2] == ["rom1", "walking1", "freestyle1", "acting1", "walking2", "freestyle3", "acting3"]
    assert by[6] == by[7] == ["walking2", "freestyle3", "acting3"]
    assert {j.split for j in jobs if j.subject != 2} == {"test"}


def _tc_small(out, sequences, **kw):
    from deepfuse.synth import generate

    return generate(out, subjects=(4,), sequences=sequences, frames=4, seed=3, render_scale=0.0625,
                    matte_format="png", progress=False, matte_noise=None, **kw)  # fmt: skip


def test_sequence_name_case_does_not_change_the_generated_data(tmp_path):
    """Sequence names are taken in any case (resolve_jobs): ``Walking2`` is the sequence
    ``walking2``, with the same random streams, so its Vicon and IMU files hold the same numbers
    (only the folder and file names keep the given spelling)."""
    _tc_small(tmp_path / "a", ["walking2"])
    _tc_small(tmp_path / "b", ["Walking2"])
    for rel_a, rel_b in (
        ("vicon/S4/walking2/gt_skel_gbl_pos.txt", "vicon/S4/Walking2/gt_skel_gbl_pos.txt"),
        ("imu/s4/s4_walking2_Xsens.sensors", "imu/s4/s4_Walking2_Xsens.sensors"),
        ("imu/s4/s4_walking2_calib_imu_ref.txt", "imu/s4/s4_Walking2_calib_imu_ref.txt"),
    ):
        assert (tmp_path / "a" / rel_a).read_text() == (tmp_path / "b" / rel_b).read_text(), rel_a


def test_predicted_stream_counts_are_the_written_ones(tmp_path):
    """_job_counts (what the progress bar's total is built from) predicts the per-stream frame
    counts that generate then writes (the deliberate mismatch drawn from the same stream), for
    several sequences: the prediction is the summary's num_frames and the truth's num_frames,
    and the summary's ``frames`` is the number of matte frames written, extra ones included."""
    from deepfuse.synth import pipeline

    seqs = ["walking2", "acting3", "freestyle3", "rom1"]
    res = _tc_small(tmp_path / "tc", seqs, imu_noise=None)
    for r in res["sequences"]:
        job = pipeline.SequenceJob(4, r["sequence"], r["split"], 4)
        want = pipeline._job_counts({"job": job, "seed": 3, "frame_mismatch": True})
        assert r["num_frames"] == want, r["sequence"]
        with np.load(tmp_path / "tc" / "_synth_truth" / "S4" / f"{r['sequence']}.npz") as d:
            assert d["num_frames"].tolist() == [want["vicon"], want["imu"], want["mattes"]]
    assert any(max(r["num_frames"].values()) > 4 for r in res["sequences"])  # some mismatch drawn
    # the summary counts the matte frames written (extra ones included), 8 images each
    assert res["frames"] == sum(r["num_frames"]["mattes"] for r in res["sequences"]) > 4 * len(seqs)
    assert res["images"] == 8 * res["frames"]


def test_render_scale_must_keep_one_pixel_on_the_short_side():
    """check_render_scale: the scaled 1920 x 1080 mattes need at least one pixel a side, and the
    1080 rows run out first: 0.0004 gives 1 x 0 pixels (round(0.768), round(0.432)) and is an
    ArgumentError naming the argument; 0.0005 gives 1 x 1 and is accepted."""
    from deepfuse.synth import pipeline

    with pytest.raises(ArgumentError, match="render_scale"):
        pipeline.check_render_scale(0.0004)
    assert pipeline.check_render_scale(0.0005) == 0.0005


def _point_at(cam: Camera, u: float, v: float, depth: float = 3000.0) -> np.ndarray:
    """World point (mm) that ``cam`` (no distortion) projects to pixel coordinates (u, v)."""
    ray = np.linalg.solve(cam.K, [u, v, 1.0])
    return cam.R.T @ (depth * ray - cam.t)


def test_renderer_draws_a_tapered_capsule_with_each_end_s_radius():
    """MatteRenderer: a clean capsule from a (radius 12 px) to b (radius 4 px), both 3 m away and 60
    px apart on one row, is 2 * 12 + 1 rows tall next to a and about 2 * 4.7 + 1 next to b
    (the radius is interpolated along the axis: 12 - 8 * 55 / 60 = 4.67 px at 55 px from a)."""
    from deepfuse.synth import MatteNoise, make_cameras, render

    cam = make_cameras(0, 1)[0].scaled(0.25)
    w, h = cam.image_size
    depth = 3000.0
    u0, v0 = 200.0, h / 2.0
    rend = render.MatteRenderer([cam], np.random.default_rng(0), MatteNoise.none(), 0.25)
    fm = 0.5 * (cam.K[0, 0] + cam.K[1, 1])
    r = np.array([[12.0 * depth / fm, 4.0 * depth / fm]])
    a = _point_at(cam, u0, v0, depth)[None, None]
    b = _point_at(cam, u0 + 60.0, v0, depth)[None, None]
    img = rend.render(a, b, r)[0, 0] > 0
    assert img[:, int(u0)].sum() == 25
    assert 8 <= img[:, int(u0) + 55].sum() <= 11


def test_edge_noise_may_push_the_outline_beyond_the_clean_bounding_box():
    """MatteRenderer: the edge noise moves the outline by ``edge_px`` (std, here 4 px at render
    scale 1), so pixels up to a few noise amplitudes outside the clean disc are drawn: over five
    frames of a 10 px disc some foreground pixel lies more than 12.5 px from the centre along a
    row or a column (the drawing box keeps a 2.5-amplitude margin for it)."""
    from deepfuse.synth import MatteNoise, make_cameras, render

    cam = make_cameras(0, 1)[0].scaled(0.25)
    w, h = cam.image_size
    noise = MatteNoise(edge_px=4.0, edge_scale_px=8.0, hole_fraction=0.0, blob_rate=0.0, drift_px=3.0)
    rend = render.MatteRenderer([cam], np.random.default_rng(1), noise, 1.0)
    depth = 3000.0
    p = np.repeat(_point_at(cam, w / 2.0, h / 2.0, depth)[None, None], 5, axis=0)
    r = np.array([[10.0 * depth / cam.K[0, 0]] * 2])
    imgs = rend.render(p, p, r)[:, 0] > 0
    _, vv, uu = np.nonzero(imgs)
    reach = np.maximum(np.abs(uu - int(w / 2.0)), np.abs(vv - int(h / 2.0))).max()
    assert reach > 12.5, reach


def test_renderer_does_not_wrap_a_disc_at_the_right_edge_into_the_next_row():
    """MatteRenderer: a clean disc centred on the last pixel column is clipped at the image's
    right edge; nothing of it reappears in the first columns (the flat image buffer's next row)."""
    from deepfuse.synth import MatteNoise, make_cameras, render

    cam = make_cameras(0, 1)[0].scaled(0.25)
    w, h = cam.image_size
    rend = render.MatteRenderer([cam], np.random.default_rng(0), MatteNoise.none(), 0.25)
    depth = 4000.0
    p = _point_at(cam, w - 1.0, h / 2.0, depth)[None, None, :]
    img = rend.render(p, p, np.array([[6.0 * depth / cam.K[0, 0]] * 2]))[0, 0]
    assert img[int(h / 2.0), w - 1] == 255
    assert img[:, :20].max() == 0


def test_every_body_length_scales_with_the_subject_scale():
    """Subject.scale multiplies every length (Subject docstring), the ankle's height above the
    sole included: with all proportion factors 1, a subject at scale 1.2 has 1.2 times the
    nominal standing height, and its sole points in the rest pose lie 1.2 times as far from the
    ankles (heel and toe, ``sole_points``)."""
    from deepfuse.synth import body

    def subj(scale):
        return body.Subject(index=1, scale=scale, torso_ratio=1.0, arm_ratio=1.0, leg_ratio=1.0, width=1.0,
                            stride=1.0, arm_swing=1.0, speed=1.0)  # fmt: skip

    def rest(s):
        loc = np.broadcast_to(np.eye(3), (1, 21, 3, 3)).copy()
        return body.forward_kinematics(s, np.array([[0.0, 0.0, 1000.0]]), body.REST_FRAME[None], loc)

    nominal, big = subj(1.0), subj(1.2)
    assert body.standing_height(big) == pytest.approx(1.2 * body.standing_height(nominal), rel=1e-12)
    feet = [TC_INDEX["RightFoot"], TC_INDEX["LeftFoot"]]
    d = []
    for s in (nominal, big):
        pos, rot = rest(s)
        soles = body.sole_points(s, pos, rot)[0]  # (4, 3): right heel, right toe, left heel, left toe
        d.append(soles - np.repeat(pos[0, feet], 2, axis=0))
    np.testing.assert_allclose(d[1], 1.2 * d[0], atol=1e-9)


def _rest_subject(width: float = 1.0):
    from deepfuse.synth import body

    return body.Subject(index=1, scale=1.0, torso_ratio=1.0, arm_ratio=1.0, leg_ratio=1.0, width=width,
                        stride=1.0, arm_swing=1.0, speed=1.0)  # fmt: skip


def test_capsule_body_turns_rigidly_with_the_skeleton():
    """capsules: every capsule end is fixed in its joint's frame, those of the one-joint capsules
    (pelvis, shoulders, head, hands, feet) included: the body turned by 90 degrees about the
    vertical through the Hips has every end point turned by the same rotation about the Hips."""
    from deepfuse.synth import _rot, body

    s = _rest_subject()
    loc = np.broadcast_to(np.eye(3), (2, 21, 3, 3)).copy()
    root = np.array([[100.0, 200.0, 1000.0]] * 2)
    turn = _rot.rz(np.array([0.0, np.pi / 2]))
    pos, rot = body.forward_kinematics(s, root, turn @ body.REST_FRAME, loc)
    a, b, _ = body.capsules(s, pos, rot)
    Rz90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    for ends in (a, b):
        np.testing.assert_allclose((ends[1] - root[1]), (ends[0] - root[0]) @ Rz90.T, atol=1e-9)


def test_sensor_mount_depth_scales_with_the_root_of_the_width():
    """sensor_mounts: a sensor's offset from the bone grows with the body's thickness (the front
    / back axis y, times sqrt(width)), not its left-right axis: the pelvis sensor, 110 mm behind
    the Hips and 30 mm up in the nominal subject, sits at (0, 110 * 1.2, -30) mm for width 1.44."""
    from deepfuse.skeleton import IMU_NAMES
    from deepfuse.synth import body

    m = body.sensor_mounts(_rest_subject(width=1.44))
    np.testing.assert_allclose(m[IMU_NAMES.index("Pelvis")], [0.0, 132.0, -30.0], atol=1e-9)
    np.testing.assert_allclose(body.sensor_mounts(_rest_subject())[IMU_NAMES.index("Pelvis")], [0.0, 110.0, -30.0])


def test_matte_noise_drift_is_in_full_resolution_pixels():
    """MatteNoise pixel sizes are full-resolution (1920-wide) pixels and scale with the render
    resolution: at render_scale 0.25 a drift of 4 px per frame moves the noise fields 1 render
    pixel per frame, in a random direction per camera."""
    from deepfuse.synth import MatteNoise, make_cameras, render

    cams = [c.scaled(0.25) for c in make_cameras(0, 3)]
    rend = render.MatteRenderer(cams, np.random.default_rng(0), MatteNoise(drift_px=4.0), 0.25)
    np.testing.assert_allclose(np.linalg.norm(rend.tex_vel, axis=1), 1.0, atol=1e-12)


@pytest.mark.parametrize("subject,seed", [(1, 0), (2, 1)])
def test_walkers_speed_up_and_slow_down_gently(subject, seed):
    """generate_motion: the walker's forward speed changes by at most 1.5 m/s^2 as commanded (a
    person does not reach walking pace in a frame): the reported (smoothed) hips speed of a 15 s
    walking sequence never changes faster than 2.5 m/s^2, starts from rest and reaches a walking
    pace above 1 m/s."""
    from deepfuse.synth import body, motion

    s = body.make_subjects(0, [subject])[subject]
    m = motion.generate_motion(s, "walking1", 900, np.random.default_rng(seed))
    accel = np.abs(np.diff(m.speed)) * motion.FPS
    assert accel.max() < 2.5, accel.max()
    assert m.speed[0] < 0.1 and m.speed.max() > 1.0


@pytest.mark.parametrize("subject,seed", [(1, 0), (2, 1), (3, 2)])
def test_gait_cycle_length_follows_the_subject_stride(subject, seed):
    """_gait: one gait cycle (the feet passing each other twice) per 1.35 * stride * scale *
    leg_ratio metres walked: over a 15 s walking sequence, the number of times the right foot
    passes the left one along the facing direction, halved, is the distance walked (speed above
    0.6 m/s) over that cycle length, within 1.5 cycles."""
    from deepfuse.synth import body, motion

    s = body.make_subjects(0, [subject])[subject]
    m = motion.generate_motion(s, "walking1", 900, np.random.default_rng(seed))
    fwd = np.stack([-np.sin(m.root_yaw), np.cos(m.root_yaw)], axis=1)  # facing (-sin, cos)
    lead = ((m.positions[:, TC_INDEX["RightFoot"], :2] - m.positions[:, TC_INDEX["LeftFoot"], :2]) * fwd).sum(axis=1)
    walking = m.speed > 0.6
    sign = np.sign(lead)
    cycles = ((sign[1:] != sign[:-1]) & walking[1:]).sum() / 2
    metres = (m.speed[walking] / motion.FPS).sum()
    want = metres / (1.35 * s.stride * s.scale * s.leg_ratio)
    assert want > 8
    assert abs(cycles - want) <= 1.5, (cycles, want)


def test_holes_are_dropped_from_the_body_only_not_from_false_positive_blobs():
    """MatteNoise.hole_fraction drops *body* pixels: the false-positive blobs are drawn solid. With
    no body in view (the capsule is behind the camera), mattes rendered with hole_fraction 0.5
    equal those with no holes, frame by frame (same seed: the same blobs), and they do hold blobs."""
    from deepfuse.synth import MatteNoise, make_cameras, render

    cam = make_cameras(0, 1)[0].scaled(0.25)
    behind = cam.R.T @ (np.array([0.0, 0.0, -1000.0]) - cam.t)  # 1 m behind the camera
    a = np.repeat(behind[None, None], 6, axis=0)
    r = np.array([[50.0, 50.0]])
    out = []
    for holes in (0.0, 0.5):
        noise = MatteNoise(edge_px=0.0, hole_fraction=holes, blob_rate=3.0, blob_radius_px=(20.0, 30.0))
        out.append(render.MatteRenderer([cam], np.random.default_rng(5), noise, 0.25).render(a, a, r))
    assert out[0].max() == 255
    np.testing.assert_array_equal(out[1], out[0])


@pytest.mark.parametrize("seq,subject,seed", [("freestyle1", 1, 0), ("acting1", 1, 0), ("rom1", 2, 1)])
def test_feet_stay_on_the_floor_and_elbows_do_not_hyperextend(seq, subject, seed):
    """generate_motion: the body is lifted so that its lowest sole point is on the floor (a soft
    minimum over heels and toes, never below it: at most 5 mm under it after the smoothing, and
    within 25 mm above it in the median frame), and the elbows only flex (the forearm's rotation
    relative to the upper arm about its z axis is >= 0: rz(-e) right, rz(e) left, e >= 0)."""
    from deepfuse.synth import body, motion

    s = body.make_subjects(0, [subject])[subject]
    m = motion.generate_motion(s, seq, 900, np.random.default_rng(seed))
    low = body.sole_points(s, m.positions, m.rotations)[..., 2].min(axis=1)
    assert low.min() > -5.0, low.min()
    assert np.median(low) < 25.0
    for arm, fore, sign in (("RightArm", "RightForeArm", -1.0), ("LeftArm", "LeftForeArm", 1.0)):
        rel = np.einsum("nji,njk->nik", m.rotations[:, TC_INDEX[arm]], m.rotations[:, TC_INDEX[fore]])
        np.testing.assert_allclose(rel[:, 2, 2], 1.0, atol=1e-9)  # a rotation about z only
        flex = sign * np.arctan2(rel[:, 1, 0], rel[:, 0, 0])
        assert flex.min() > -1e-9, (arm, np.degrees(flex.min()))
