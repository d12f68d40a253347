"""Input checks of the inference API, the weights readers and ``deepfuse export``.

* A missing input file (weights, calibration data, an ONNX graph) is a
  :class:`~deepfuse.errors.MissingInputError` (still a ``FileNotFoundError``) naming the argument
  (as the command line maps it) and the path.
* :class:`~deepfuse.Estimator` names the mattes as the caller passed them (``mattes``,
  ``mattes[c]``, ``mattes[t][c]``) and the quaternions likewise (``bone_quats[b]``), on every
  centring mode and voxeliser, and a refused frame leaves the tracked centre alone.
* Its constructor refuses an ``amp`` that is none of None / True / False / a 16-bit dtype, and a
  ``voxeliser`` that is no name (or ``"torch"`` with cameras of several image sizes).
* One frame returns its grid centre as ``"center"`` (3,), a batch as ``"centers"`` (N, 3): the
  hull centres of :class:`~deepfuse.centering.HullCenterer` on the same mattes.
* Each frame's matte values are checked and thresholded once per call (a spy counts the checks),
  for the hull and the volume alike, which are those of the public hull and voxeliser on the
  mattes as passed, bit for bit, with the voxeliser's errors.
* ``deepfuse export W --onnx out.txt`` is a usage error (exit 2) before any work.

Expected messages are written out by hand; cameras come from tests/reference.py.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import deepfuse as df
from deepfuse import skeleton
from deepfuse._argnames import argument_names
from deepfuse.cli import main as cli_main
from deepfuse.errors import ArgumentError, DeepfuseError, MissingInputError, QuaternionError, ShapeError
from deepfuse.inference import AMP_DTYPES, amp_dtype, check_amp
from deepfuse.model import DeepFuse, DeepFuseConfig
from deepfuse.sample import InputSpec, Sample
from deepfuse.weights import add_calibration, existing_weights_file, read_weights_info, save_weights
from reference import random_camera

TINY = dict(num_cameras=8, input_resolution=16, voxel_size=140.0, heatmap_resolution=8, stem_channels=4, stem_stride=1,
            channels=8, channel_increase=4, depth=1, num_blocks=1)  # fmt: skip
SPEC = InputSpec(resolution=16, voxel_size=140.0, bone_directions=skeleton.IMU_BONE_DIRECTION.tolist())
W, H = 120, 68  # every camera's image size (W, H)
Q = np.tile([1.0, 0.0, 0.0, 0.0], (13, 1))  # identity bone orientations, w-first


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    torch.manual_seed(0)
    return save_weights(DeepFuse(DeepFuseConfig(**TINY)), tmp_path_factory.mktemp("w") / "w.safetensors", SPEC)


@pytest.fixture(scope="module")
def cams():
    rng = np.random.default_rng(0)
    return [random_camera(rng, size=(W, H), name=f"cam{k}") for k in range(8)]


def _mattes(seed: int = 0) -> np.ndarray:
    """(8, H, W) uint8 mattes: a filled box in the middle of each image (a hull that is not empty)."""
    m = np.zeros((8, H, W), np.uint8)
    m[:, 10 + seed : 58, 40 : 80 + seed] = 255
    return m


# ------------------------------------------------------------------------------------------------
# Missing input files
# ------------------------------------------------------------------------------------------------


def test_a_missing_weights_file_is_a_missing_input_error_naming_the_argument(tmp_path):
    gone = tmp_path / "nope.safetensors"
    for call in (lambda: df.load_model(gone, "cpu"), lambda: read_weights_info(gone),
                 lambda: existing_weights_file(gone)):  # fmt: skip
        with pytest.raises(MissingInputError, match=rf"^weights: {gone}: no such weights file$") as info:
            call()
        assert isinstance(info.value, FileNotFoundError) and isinstance(info.value, DeepfuseError)
    with argument_names({"weights": "WEIGHTS"}):  # a command's name for it
        with pytest.raises(MissingInputError, match=rf"^WEIGHTS: {gone}: no such weights file$"):
            df.load_model(gone, "cpu")
    from deepfuse.confidence import ConfidenceCalibration

    cal = ConfidenceCalibration.fit(np.random.default_rng(0).random((20, 21)), np.ones((20, 21)), bins=2)
    with pytest.raises(MissingInputError, match="no such weights file"):
        add_calibration(gone, cal)
    assert not gone.exists()


def test_load_model_checks_the_device_before_the_file(tmp_path):
    with pytest.raises(ArgumentError, match=r"^device: expected cpu, cuda or cuda:N, got 'mps'"):
        df.load_model(tmp_path / "nope.safetensors", "mps")


def test_calibrate_names_missing_data_as_the_argument(tmp_path, capsys):
    from deepfuse.calibrate import calibrate_weights

    nodata = tmp_path / "nodata"
    with pytest.raises(MissingInputError, match=rf"^data: {nodata}: no such shard folder or TotalCapture root$"):
        calibrate_weights(tmp_path / "w.safetensors", nodata)
    assert cli_main(["calibrate", str(tmp_path / "w.safetensors"), str(nodata), "--no-progress"]) == 1
    err = capsys.readouterr().err.strip()
    assert err == f"deepfuse calibrate: error: DATA: {nodata}: no such shard folder or TotalCapture root"


def test_a_missing_onnx_file_is_a_missing_input_error(tmp_path):
    from deepfuse.onnx_export import OnnxDeepFuse

    gone = tmp_path / "missing.onnx"
    with pytest.raises(MissingInputError, match=rf"^OnnxDeepFuse: path: no ONNX file at {gone}$") as info:
        OnnxDeepFuse(gone)
    assert isinstance(info.value, FileNotFoundError)
    with argument_names({"onnx": "--onnx"}), pytest.raises(MissingInputError, match=r"^--onnx: no ONNX file at "):
        OnnxDeepFuse(gone)


def test_export_names_a_missing_weights_file_as_typed(tmp_path, capsys):
    gone = tmp_path / "none.safetensors"
    assert cli_main(["export", str(gone), "--onnx", str(tmp_path / "o.onnx")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == f"deepfuse export: error: WEIGHTS: {gone}: no such weights file", err
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------------------------
# Estimator: the mattes and quaternions named as passed
# ------------------------------------------------------------------------------------------------

MODES = [("hull", "rust"), ("previous", "rust"), ("hull", "torch"), ("previous", "torch")]


@pytest.mark.parametrize("center, voxeliser", MODES)
def test_one_frame_of_the_wrong_structure_names_the_mattes(weights, cams, center, voxeliser):
    est = df.Estimator(weights, cams, center=center, device="cpu", voxeliser=voxeliser)
    m = _mattes()
    est(m, Q)  # "previous" now tracks: the next frames are not carved by the hull
    cases = [
        (m[:3], r"mattes: 3 mattes for 8 cameras"),
        (list(m[:7]), r"mattes: 7 mattes for 8 cameras"),
        (np.concatenate([m, m[:1]]), r"mattes: 9 mattes for 8 cameras"),
        (m[0], rf"mattes: expected \(K, H, W\) = \(8, H, W\) mattes, got a 2-D array \({H}, {W}\): one matte per camera"),
        (m[None], rf"mattes: expected \(K, H, W\) = \(8, H, W\) mattes, got a 4-D array \(1, 8, {H}, {W}\)"),
        ([*m[:5], m[5, :10], *m[6:]], rf"mattes\[5\]: shape \(10, {W}\) \(H, W\) does not match camera 'cam5'"),
        ([*m[:2], m[2, 0], *m[3:]], rf"mattes\[2\]: expected a 2-D \(H, W\) matte, got shape \({W},\)"),
    ]  # fmt: skip
    for bad, msg in cases:
        with pytest.raises(ShapeError, match=f"^{msg}"):
            est(bad, Q)
    nan = m.astype(np.float32) / 255
    nan[2, 30, 50] = np.nan
    for frame in (nan, list(nan)):
        with pytest.raises(df.NonFiniteError, match=r"^mattes\[2\]: holds NaN or infinity"):
            est(frame, Q)
    # camera 0's matte (the Rust kernel's per-matte check) or the frame's (the torch voxeliser's)
    with pytest.raises(df.DTypeError, match=r"^mattes(\[0\])?: expected a (numeric|real) or bool .*complex"):
        est(m.astype(complex), Q)
    bad = Q.copy()
    bad[4] = 0.0
    with pytest.raises(QuaternionError, match=r"^bone_quats\[4\]: zero quaternion .*\(IMU bone 4\)"):
        est(m, bad)
    assert est(m, Q)["stage2"].shape == (21, 3)  # still usable


@pytest.mark.parametrize("center, voxeliser", MODES)
def test_a_batch_names_frame_t_and_camera_c(weights, cams, center, voxeliser):
    """Tracking runs the frames one by one: an error names frame t of the batch, not ``mattes[0]``."""
    est = df.Estimator(weights, cams, center=center, device="cpu", voxeliser=voxeliser)
    m = _mattes()
    qs = np.stack([Q, Q, Q])
    with pytest.raises(ShapeError, match=r"^mattes\[1\]: 3 mattes for 8 cameras$"):
        est.predict_batch([m, m[:3], m], qs)
    with pytest.raises(ShapeError, match=r"^mattes\[2\]: expected \(K, H, W\) = \(8, H, W\) mattes, got a 2-D array"):
        est.predict_batch([m, m, m[0]], qs)
    with pytest.raises(ShapeError, match=r"^mattes\[0\]: expected \(K, H, W\)"):  # one frame given as a batch
        est.predict_batch(m, np.stack([Q] * 8))
    nan = m.astype(np.float32) / 255
    nan[6, 0, 0] = np.inf
    with pytest.raises(df.NonFiniteError, match=r"^mattes\[2\]\[6\]: holds NaN or infinity"):
        est.predict_batch([m, m, nan], qs)
    bad = qs.copy()
    bad[2, 4] = [np.nan, 0, 0, 1]
    with pytest.raises(QuaternionError, match=r"^bone_quats\[2, 4\]: non-finite quaternion .*IMU bone 4, frame 2"):
        est.predict_batch([m, m, m], bad)


def test_a_refused_frame_leaves_the_tracked_centre_alone(weights, cams):
    """The frame's structure is checked before the tracker looks at it: good, bad, good gives what
    good, good gives."""
    a, b = _mattes(0), _mattes(6)
    want = df.Estimator(weights, cams, center="previous", device="cpu")
    first, second = want(a, Q), want(b, Q)
    est = df.Estimator(weights, cams, center="previous", device="cpu")
    np.testing.assert_array_equal(est(a, Q)["stage2"], first["stage2"])
    for bad in (a[:3], a[0], [*a[:7], a[7, :5]]):
        with pytest.raises(ShapeError):
            est(bad, Q)
    got = est(b, Q)
    np.testing.assert_array_equal(got["center"], second["center"])
    np.testing.assert_array_equal(got["stage2"], second["stage2"])
    np.testing.assert_array_equal(second["center"], first["stage2"][skeleton.TC_ROOT])  # tracked: the last root


def test_sample_refuses_mattes_that_are_not_one_frame():
    cam = random_camera(np.random.default_rng(1), size=(W, H))
    with pytest.raises(ShapeError, match=rf"^Sample\.mattes: expected a \(K, H, W\) array .*2-D array \({H}, {W}\)$"):
        Sample(1, "w", 0, cameras=[cam], mattes=np.zeros((H, W), np.uint8))
    with pytest.raises(ShapeError, match=r"^Sample\.mattes: .*4-D array \(2, 1, 4, 4\)$"):
        Sample(1, "w", 0, mattes=torch.zeros((2, 1, 4, 4)))
    assert Sample(1, "w", 0, cameras=[cam], mattes=[np.zeros((H, W), np.uint8)]).num_cameras == 1


# ------------------------------------------------------------------------------------------------
# Constructor arguments
# ------------------------------------------------------------------------------------------------


def test_amp_is_none_a_bool_or_a_16_bit_dtype(weights, cams):
    loaded = df.load_model(weights, "cpu")
    for bad in ("yes", "bfloat16", 1, 0, 1.0, torch.float32, [True]):
        with pytest.raises(ArgumentError, match=r"^amp: expected None or True \(bfloat16 autocast on CUDA\), False"):
            df.Estimator(loaded, cams, device="cpu", amp=bad)
    for ok, want in ((None, None), (True, True), (False, False), (np.True_, True), (torch.float16, torch.float16)):
        est = df.Estimator(loaded, cams, device="cpu", amp=ok)
        assert est.amp is want or est.amp == want and type(est.amp) is type(want)
    assert AMP_DTYPES == (torch.bfloat16, torch.float16) and check_amp(np.False_) is False
    cuda = torch.device("cuda")  # no CUDA needed: the dtype choice only
    assert [amp_dtype(a, cuda) for a in (None, True, False, torch.float16)] == [
        torch.bfloat16, torch.bfloat16, None, torch.float16]  # fmt: skip
    assert amp_dtype(True, torch.device("cpu")) is None
    with pytest.raises(ArgumentError, match="^amp: "):
        amp_dtype("yes", torch.device("cpu"))  # refused off CUDA too


def test_voxeliser_is_a_name_and_torch_needs_one_image_size(weights, cams):
    loaded = df.load_model(weights, "cpu")
    for bad in (np.array(["rust"]), ["rust"], None, "RUST"):
        with pytest.raises(ArgumentError, match=r"^voxeliser: expected one of \('auto', 'rust', 'torch'\)"):
            df.Estimator(loaded, cams, device="cpu", voxeliser=bad)
    mixed = [*cams[:7], random_camera(np.random.default_rng(2), size=(60, 34), name="small")]
    with pytest.raises(ArgumentError, match=r"^voxeliser: 'torch' needs one image size for all cameras"):
        df.Estimator(loaded, mixed, device="cpu", voxeliser="torch")
    assert df.Estimator(loaded, mixed, device="cpu").voxeliser == "rust"


# ------------------------------------------------------------------------------------------------
# "center" (one frame) and "centers" (a batch)
# ------------------------------------------------------------------------------------------------


def test_one_frame_center_and_batch_centers_are_the_same_grid_centres(weights, cams):
    from deepfuse.centering import HullCenterer

    frames = [_mattes(s) for s in (0, 3, 6)]
    qs = np.stack([Q] * 3)
    est = df.Estimator(weights, cams, center="hull", device="cpu")
    batch = est.predict_batch(frames, qs)
    assert batch["centers"].shape == (3, 3) and batch["stage2"].shape == (3, 21, 3) and "center" not in batch
    hull = HullCenterer(cams, threshold=SPEC.threshold)
    for t, m in enumerate(frames):
        one = est(m, qs[t])
        assert one["center"].shape == (3,) and "centers" not in one and one["center"].dtype == np.float64
        np.testing.assert_array_equal(one["center"], hull(m).center)
        np.testing.assert_array_equal(batch["centers"][t], one["center"])
        np.testing.assert_allclose(batch["stage2"][t], one["stage2"], atol=1e-3)
    fixed = np.array([[0.0, 0.0, 900.0], [10.0, -20.0, 950.0], [5.0, 5.0, 1000.0]])
    np.testing.assert_array_equal(est.predict_batch(frames, qs, fixed)["centers"], fixed)
    tracked = df.Estimator(weights, cams, center="previous", device="cpu").predict_batch(frames, qs)
    np.testing.assert_array_equal(tracked["centers"][1:], tracked["stage2"][:-1, skeleton.TC_ROOT])


# ------------------------------------------------------------------------------------------------
# Each frame's matte values read once: the hull and the volume share them
# ------------------------------------------------------------------------------------------------

KINDS = ["float32", "float64", "float16", "int64", "uint8", "bool", "list", "tensor"]


def _soft_mattes(kind: str, seed: int = 0):
    """One frame of (8, H, W) mattes of ``kind`` (a dtype, ``list``: 8 float32 arrays, ``tensor``: a
    float32 torch tensor) on [0, 1]: a box of values in [0.5, 1] with 0.5 itself, speckles just
    under 0.5 about it (foreground iff compared with >= 0.5 exactly) and background below."""
    rng = np.random.default_rng(seed)
    m = rng.uniform(0.0, 0.4, (8, H, W))
    m[:, 10 + seed : 58, 40 : 80 + seed] = rng.uniform(0.5, 1.0, (8, 48 - seed, 40 + seed))
    m[:, 20:50:3, 45:75:3] = 0.5
    m[:, 5:63:4, 30:90:4] = np.nextafter(np.float16(0.5), np.float16(0))  # just under, in every precision
    if kind in ("uint8", "int64", "bool"):
        m = m >= 0.5
        return (m * (255 if kind == "uint8" else 1)).astype(kind)
    f = m.astype(np.float32 if kind in ("list", "tensor") else kind)
    return list(f) if kind == "list" else torch.from_numpy(f) if kind == "tensor" else f


def _host(m) -> np.ndarray:
    return m.numpy() if isinstance(m, torch.Tensor) else np.asarray(m)


class _Spy:
    """Records the matte value checks and thresholdings (name, shape) the Estimator's call makes,
    wherever they are called from (the hull, the voxeliser or the single read of the frame)."""

    def __init__(self, monkeypatch):
        import deepfuse.centering
        import deepfuse.packed
        import deepfuse.volumes

        self.checks: list[tuple[str, tuple]] = []
        self.thresholds: list[tuple[str, tuple]] = []
        for fn, log in (("check_unit_matte", self.checks), ("check_mask_values", self.checks),
                        ("foreground", self.thresholds)):  # fmt: skip
            spy = self._spy(getattr(deepfuse.packed, fn), log)
            for mod in (deepfuse.packed, deepfuse.centering, deepfuse.volumes):
                if hasattr(mod, fn):
                    monkeypatch.setattr(mod, fn, spy)

    @staticmethod
    def _spy(orig, log):
        def spy(a, *args):
            log.append((args[-1], a.shape))
            return orig(a, *args)

        return spy

    def clear(self) -> None:
        self.checks.clear()
        self.thresholds.clear()


@pytest.mark.parametrize("step", ["auto", 2])  # the hull on the mattes themselves (step 1 here) or decimated
@pytest.mark.parametrize("kind", KINDS)
def test_each_frames_matte_values_are_checked_and_thresholded_once(weights, cams, monkeypatch, kind, step):
    from deepfuse.centering import HullCenterer

    est = df.Estimator(weights, cams, center="hull", device="cpu", voxeliser="rust")
    est.tracker.centerer = hull = HullCenterer(cams, threshold=SPEC.threshold, matte_step=step)
    spy = _Spy(monkeypatch)
    steps = []  # the hull's decimations: once per frame and pass resolution, not once per refine pass
    decimate = HullCenterer._decimate
    monkeypatch.setattr(HullCenterer, "_decimate", lambda self, frame, s: steps.append(s) or decimate(self, frame, s))
    m = _soft_mattes(kind)
    est(m, Q)
    once = 0 if kind in ("uint8", "bool") else 1  # uint8 and bool hold no bad value, and the kernel thresholds uint8
    assert spy.checks == [(f"mattes[{c}]", (H, W)) for c in range(8)] * once
    assert spy.thresholds == spy.checks
    assert hull.refine_iterations == 2 and steps == list(hull.steps)
    spy.clear()
    steps.clear()
    est.predict_batch([m, _soft_mattes(kind, 3)], np.stack([Q, Q]))
    assert spy.checks == [(f"mattes[{t}][{c}]", (H, W)) for t in range(2) for c in range(8)] * once
    assert spy.thresholds == spy.checks
    assert steps == [hull.steps[0]] * 2 + [hull.steps[1]] * 2
    spy.clear()
    tracked = df.Estimator(weights, cams, center="previous", device="cpu", voxeliser="rust")
    tracked.predict_batch([m, m], np.stack([Q, Q]))  # the hull for frame 0 only
    assert spy.checks == [(f"mattes[{t}][{c}]", (H, W)) for t in range(2) for c in range(8)] * once


def _fed_samples(monkeypatch) -> list:
    """The samples (with their volumes) the Estimator hands to the network, call by call."""
    import deepfuse.inference as inf

    fed: list = []
    orig = inf.predict_world

    def spy(loaded, samples, **kw):
        fed.append(list(samples))
        return orig(loaded, samples, **kw)

    monkeypatch.setattr(inf, "predict_world", spy)
    return fed


@pytest.mark.parametrize("step", ["auto", 2])
@pytest.mark.parametrize("kind", KINDS)
def test_the_estimator_gives_the_hull_centre_and_volume_of_the_mattes_passed(weights, cams, monkeypatch, kind, step):
    """Against the public hull and voxeliser on the mattes as passed (which read them themselves),
    and the torch voxeliser's Estimator (the mattes as passed, on the device path)."""
    from deepfuse.centering import HullCenterer

    hull = HullCenterer(cams, threshold=SPEC.threshold, matte_step=step)
    ests = {v: df.Estimator(weights, cams, center="hull", device="cpu", voxeliser=v) for v in ("rust", "torch")}
    for e in ests.values():
        e.tracker.centerer = HullCenterer(cams, threshold=SPEC.threshold, matte_step=step)
    frames = [_soft_mattes(kind, s) for s in (0, 3)]
    fed = _fed_samples(monkeypatch)
    one = ests["rust"](frames[0], Q)
    batch = ests["rust"].predict_batch(frames, np.stack([Q, Q]))
    samples = fed[0] + fed[1]
    for s, m, c in zip(samples, [frames[0], *frames], [one["center"], *batch["centers"]]):
        ref = hull(_host(m)).center
        np.testing.assert_array_equal(c, ref)
        np.testing.assert_array_equal(s.center, ref)
        want = df.multi_channel_volume(_host(m), cams, SPEC.grid(ref, s.yaw), SPEC.threshold)
        assert want.any() and not want.all()
        np.testing.assert_array_equal(s.mcv, want)
    if kind == "float16":
        return  # the torch voxeliser takes no float16 on the CPU
    other = ests["torch"](frames[0], Q)
    for k in ("center", "stage1", "stage2", "confidence"):
        np.testing.assert_array_equal(one[k], other[k])
    np.testing.assert_array_equal(batch["stage2"], ests["torch"].predict_batch(frames, np.stack([Q, Q]))["stage2"])


def test_a_hull_of_another_threshold_carves_the_mattes_as_passed(weights, cams, monkeypatch):
    """A centerer swapped in with its own threshold sees the values, not the spec's foreground."""
    from deepfuse.centering import HullCenterer

    m = _mattes().astype(np.float32) / 255
    m[:, 10:30, 5:30] = 0.4  # foreground at 0.3 only: it moves the hull's centre
    low = HullCenterer(cams, threshold=0.3)
    assert not np.array_equal(low(m).center, HullCenterer(cams, threshold=SPEC.threshold)(m).center)
    est = df.Estimator(weights, cams, center="hull", device="cpu", voxeliser="rust")
    est.tracker.centerer = low
    fed = _fed_samples(monkeypatch)
    c = est(m, Q)["center"]
    np.testing.assert_array_equal(c, low(m).center)
    np.testing.assert_array_equal(fed[0][0].mcv, df.multi_channel_volume(m, cams, SPEC.grid(c, 0.0), SPEC.threshold))


@pytest.mark.parametrize("center", ["hull", "previous"])
def test_bad_matte_values_are_the_voxelisers_errors_naming_the_matte(weights, cams, center):
    """The messages of the public voxeliser on the same matte (``mattes[c]``, ``mattes[t][c]``)."""
    est = df.Estimator(weights, cams, center=center, device="cpu", voxeliser="rust")
    good = _soft_mattes("float32")
    est(good, Q)  # "previous" tracks from here: no hull for the frames below
    grid = SPEC.grid((0.0, 0.0, 900.0), 0.0)
    nan, big, mask, cplx = good.copy(), good.copy(), _soft_mattes("int64"), good.astype(np.complex64)
    nan[3, 7, 9], big[5, 1, 2], mask[1, 0, 0] = np.nan, 1.5, 2
    for bad, error in ((nan, df.NonFiniteError), (big, ArgumentError), (mask, ArgumentError), (cplx, df.DTypeError)):
        with pytest.raises(error) as want:
            df.multi_channel_volume(bad, cams, grid)
        with pytest.raises(error) as got:
            est(bad, Q)
        assert str(got.value) == str(want.value) and str(got.value).startswith("mattes[")
        with pytest.raises(error) as want:
            df.multi_channel_volume_batch([good, bad], cams, grid)
        with pytest.raises(error) as got:
            est.predict_batch([good, bad], np.stack([Q, Q]))
        assert str(got.value) == str(want.value) and str(got.value).startswith("mattes[1][")


# ------------------------------------------------------------------------------------------------
# deepfuse export --onnx: the suffix
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["out.txt", "model.ONNX", "model", "model.onnx.bak"])
def test_export_refuses_an_output_that_is_no_onnx_file_before_any_work(tmp_path, capsys, monkeypatch, name):
    import deepfuse.onnx_export as ox
    import deepfuse.weights

    def no_work(*a, **k):
        raise AssertionError("the export ran")

    monkeypatch.setattr(ox, "_torch_export", no_work)
    monkeypatch.setattr(deepfuse.weights, "load_weights", no_work)
    assert cli_main(["export", str(tmp_path / "w.safetensors"), "--onnx", str(tmp_path / name)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == f"deepfuse export: error: --onnx: expected an ONNX file (.onnx), got {name!r}", err
    assert list(tmp_path.iterdir()) == []


def test_a_device_index_past_int64_is_an_argument_error(weights, cams):
    """torch.device(2**70) raises a ValueError ("Overflow when unpacking long long"), which came
    out as it was from load_model and Estimator."""
    from deepfuse.inference import resolve_device

    for bad, shown in ((2**70, "1180591620717411303424"), (10**5000, "an integer of about 5001 digits")):
        for call in (lambda b=bad: resolve_device(b), lambda b=bad: df.load_model(weights, device=b),
                     lambda b=bad: df.Estimator(weights, cams, device=b)):  # fmt: skip
            with pytest.raises(ArgumentError) as info:
                call()
            assert str(info.value) == f"device: expected cpu, cuda or cuda:N, got {shown}"
    assert resolve_device("cpu") == torch.device("cpu")
