"""ONNX export of the two-stage network: onnxruntime reproduces PyTorch (j1, j2 to 1e-3 mm).

Three exports of tiny random-initialised models (module-scoped, ~5-15 s each on a loaded
2-core machine): fusion with the soft head and a dynamic batch; vision-only with the hard head
and no heatmap outputs; fusion with the fc head, soft bones and a fixed batch of 2.
"""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
import torch
import torch.nn.functional as F

from deepfuse.errors import ArgumentError, DeepfuseError, DTypeError, FormatError, MissingInputError, ShapeError
from deepfuse.model import DeepFuse, DeepFuseConfig, FCHead
from deepfuse.onnx_export import OnnxDeepFuse, OnnxExportError, _PooledLinearHead, export_onnx
from micro import MICRO

TINY = dict(num_cameras=2, channels=8, stem_channels=4, channel_increase=4, depth=1)


def tiny_model(seed: int = 0, **kw) -> DeepFuse:
    torch.manual_seed(seed)
    net = DeepFuse(DeepFuseConfig.small(**TINY, **kw))
    # non-trivial BatchNorm statistics, so eval mode (what is exported) differs from train mode
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm3d):
            m.running_mean.uniform_(-0.2, 0.2)
            m.running_var.uniform_(0.5, 2.0)
    return net


def inputs(cfg: DeepFuseConfig, batch: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    r = cfg.input_resolution
    mcv = (torch.rand(batch, cfg.num_cameras, r, r, r, generator=g) < 0.4).float()
    dirs = F.normalize(torch.randn(batch, cfg.num_imus, 3, generator=g), dim=-1)
    dirs[-1, 3] = 0.0  # a missing IMU
    return mcv, dirs


def torch_forward(net: DeepFuse, mcv, dirs):
    with torch.no_grad():
        return {k: v.numpy() for k, v in net.eval()(mcv, None if net.config.vision_only else dirs).items()}


@pytest.fixture(scope="module")
def fusion(tmp_path_factory):
    net = tiny_model(0)
    net.train()
    before = {k: v.clone() for k, v in net.state_dict().items()}
    path = export_onnx(net, tmp_path_factory.mktemp("onnx") / "fusion.onnx")
    assert net.training, "export_onnx must leave the model's mode alone"
    assert all(torch.equal(before[k], v) for k, v in net.state_dict().items())
    return net, path


@pytest.fixture(scope="module")
def vision(tmp_path_factory):
    net = tiny_model(1, vision_only=True, head="hard")
    return net, export_onnx(net, tmp_path_factory.mktemp("onnx") / "vision.onnx", heatmaps=False)


@pytest.fixture(scope="module")
def fc_fixed(tmp_path_factory):
    net = tiny_model(2, head="fc", fc_pool=2, soft_bones=True)
    path = export_onnx(net, tmp_path_factory.mktemp("onnx") / "fc.onnx", batch_size=2, dynamic_batch=False)
    return net, path


def assert_agrees(net, runner, batch, seed, keys=("j1", "j2", "heatmaps1", "heatmaps2")):
    mcv, dirs = inputs(net.config, batch, seed)
    want = torch_forward(net, mcv, dirs)
    got = runner(mcv.numpy(), dirs.numpy())
    assert sorted(got) == sorted(keys)
    for k in keys:
        assert got[k].shape == want[k].shape, k
        assert np.isfinite(got[k]).all(), k
        np.testing.assert_allclose(got[k], want[k], rtol=0, atol=1e-3, err_msg=k)
    # the joints are not degenerate (a constant graph would also "agree" on a constant output)
    assert np.ptp(want["j2"]) > 1.0
    return got


@pytest.mark.parametrize("batch", [1, 3])
def test_fusion_dynamic_batch_matches_pytorch(fusion, batch):
    net, path = fusion
    runner = OnnxDeepFuse(path, threads=1)
    assert runner.input_names == ["mcv", "bone_dirs"] and runner.batch is None
    assert_agrees(net, runner, batch, seed=10 + batch)


def test_fusion_graph_uses_bone_dirs_and_mcv(fusion):
    """j2 follows the IMU input (the bone layer is in the graph, not folded from the trace);
    j1 (stage 1, vision only) does not."""
    net, path = fusion
    runner = OnnxDeepFuse(path)
    mcv, dirs = inputs(net.config, 2, 5)
    a = runner(mcv, dirs)
    b = runner(mcv, -dirs)
    np.testing.assert_array_equal(a["j1"], b["j1"])
    assert np.abs(a["j2"] - b["j2"]).max() > 1e-2
    np.testing.assert_allclose(b["j2"], torch_forward(net, mcv, -dirs)["j2"], rtol=0, atol=1e-3)


def test_graph_signature_and_metadata(fusion):
    net, path = fusion
    model = onnx.load(str(path))
    onnx.checker.check_model(model)
    cfg = net.config
    r, d = cfg.input_resolution, cfg.heatmap_resolution

    def dims(v):
        return [x.dim_param or x.dim_value for x in v.type.tensor_type.shape.dim]

    ins = {v.name: dims(v) for v in model.graph.input}
    outs = {v.name: dims(v) for v in model.graph.output}
    assert ins == {"mcv": ["batch", 2, r, r, r], "bone_dirs": ["batch", 13, 3]}
    assert outs == {"j1": ["batch", 21, 3], "j2": ["batch", 21, 3],
                    "heatmaps1": ["batch", 21, d, d, d], "heatmaps2": ["batch", 21, d, d, d]}  # fmt: skip
    assert all(v.type.tensor_type.elem_type == onnx.TensorProto.FLOAT for v in model.graph.input)
    meta = {p.key: p.value for p in model.metadata_props}
    assert DeepFuseConfig.from_dict(json.loads(meta["deepfuse.config"])) == cfg
    assert OnnxDeepFuse(path).config == cfg


def test_vision_only_has_no_bone_input(vision):
    net, path = vision
    runner = OnnxDeepFuse(path)
    assert runner.input_names == ["mcv"]
    assert runner.output_names == ["j1", "j2"]
    for batch in (1, 3):
        mcv, _ = inputs(net.config, batch, 20 + batch)
        got = runner(mcv)
        want = torch_forward(net, mcv, None)
        for k in ("j1", "j2"):
            np.testing.assert_allclose(got[k], want[k], rtol=0, atol=1e-3, err_msg=k)
        # the hard head's joints are voxel centres: (i - 7.5) * 140 mm on the 16^3 heatmap grid
        idx = got["j2"] / net.config.heatmap_voxel_size + 7.5
        np.testing.assert_allclose(idx, np.round(idx), atol=1e-5)


def test_fc_head_soft_bones_fixed_batch(fc_fixed):
    net, path = fc_fixed
    runner = OnnxDeepFuse(path)
    assert runner.batch == 2
    assert_agrees(net, runner, 2, seed=30)  # includes a missing IMU: no NaN from 0/0
    mcv, dirs = inputs(net.config, 1, 31)
    with pytest.raises(ShapeError, match="fixed batch of 2"):
        runner(mcv, dirs)


def test_runner_accepts_uint8_and_tensors(fusion):
    net, path = fusion
    runner = OnnxDeepFuse(path)
    mcv, dirs = inputs(net.config, 1, 40)
    occ = (mcv * 3).to(torch.uint8)  # values 0 / 3: clipped to 1 like DeepFuse.forward
    got = runner(occ, dirs)
    np.testing.assert_allclose(got["j2"], runner(mcv.numpy(), dirs.numpy())["j2"], atol=0)
    with pytest.raises(ShapeError, match="mcv"):
        runner(mcv[:, :1], dirs)
    with pytest.raises(ShapeError, match="bone_dirs"):
        runner(mcv, dirs[:, :5])
    with pytest.raises(ArgumentError, match="bone_dirs"):
        runner(mcv)


def test_bad_arguments_are_clear_errors(tmp_path):
    net = tiny_model(3)
    out = tmp_path / "x.onnx"
    with pytest.raises(DTypeError, match="DeepFuse"):
        export_onnx(torch.nn.Linear(2, 2), out)
    for kw, msg in [(dict(batch_size=0), "batch_size"), (dict(opset=11), "opset"), (dict(atol=0), "atol")]:
        with pytest.raises(ArgumentError, match=msg):
            export_onnx(net, out, **kw)
    net.config.head = "gaussian-mixture"  # a head this exporter does not know
    with pytest.raises(ArgumentError, match="'gaussian-mixture' cannot be exported") as exc:
        export_onnx(net, out)
    assert isinstance(exc.value, DeepfuseError) and "soft" in str(exc.value)
    assert not out.exists()
    # the documented classes: MissingInputError (a FileNotFoundError) for no file,
    # FormatError naming the file for one that is not a model
    with pytest.raises(MissingInputError, match="missing.onnx"):
        OnnxDeepFuse(tmp_path / "missing.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(FormatError, match="junk.onnx") as junk:
        OnnxDeepFuse(tmp_path / "junk.onnx")
    assert "not a loadable ONNX model" in str(junk.value)


def test_exporter_failure_leaves_old_file(tmp_path, monkeypatch):
    out = tmp_path / "m.onnx"
    out.write_bytes(b"old")

    def broken(*a, **k):
        raise RuntimeError("unsupported operator aten::frobnicate\nmore detail")

    monkeypatch.setattr(torch.export, "export", broken)
    with pytest.raises(OnnxExportError, match="head 'soft'.*frobnicate"):
        export_onnx(tiny_model(4), out)
    assert out.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.onnx"]


def test_failed_check_writes_no_file(tmp_path, monkeypatch):
    """A graph that disagrees with PyTorch (simulated: 0.05 mm added to j2) never takes the name."""
    import deepfuse.onnx_export as ox

    out = tmp_path / "m.onnx"
    out.write_bytes(b"old")
    real = ox.OnnxDeepFuse.__call__

    def off_by_a_bit(self, *a, **k):
        res = real(self, *a, **k)
        res["j2"] = res["j2"] + 0.05
        return res

    monkeypatch.setattr(ox.OnnxDeepFuse, "__call__", off_by_a_bit)
    net = tiny_model(5, vision_only=True)
    with pytest.raises(OnnxExportError, match=r"'j2' at batch 1: max \|difference\| 0.05\d* > atol 0.01"):
        export_onnx(net, out, dynamic_batch=False, heatmaps=False)
    assert out.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.onnx"]


def tiny_weights(path, seed: int = 3):
    """(net, path): :func:`tiny_model` saved as released weights with its input spec."""
    from deepfuse.sample import InputSpec
    from deepfuse.skeleton import IMU_BONE_DIRECTION
    from deepfuse.weights import save_weights

    net = tiny_model(seed)
    cfg = net.config
    spec = InputSpec(resolution=cfg.input_resolution, voxel_size=cfg.voxel_size, num_cameras=cfg.num_cameras,
                     bone_directions=IMU_BONE_DIRECTION.tolist())  # fmt: skip
    return net, save_weights(net, path, spec)


def test_export_command_writes_a_graph_equal_to_the_weights(tmp_path, capsys):
    from deepfuse.cli import main

    net, weights = tiny_weights(tmp_path / "model.safetensors")
    cfg = net.config
    out = tmp_path / "model.onnx"
    assert main(["export", str(weights), "--onnx", str(out), "--no-heatmaps"]) == 0
    assert "fusion" in capsys.readouterr().out
    mcv, dirs = inputs(cfg, 2, seed=5)
    got = OnnxDeepFuse(out)(mcv.numpy(), dirs.numpy())
    want = torch_forward(net, mcv, dirs)
    assert "heatmaps2" not in got
    for k in ("j1", "j2"):
        np.testing.assert_allclose(got[k], want[k], atol=1e-3, rtol=0)


def test_export_command_names_a_bad_weights_file(tmp_path, capsys):
    from deepfuse.cli import main

    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not weights")
    assert main(["export", str(junk), "--onnx", str(tmp_path / "x.onnx")]) != 0
    err = capsys.readouterr().err
    assert "junk.safetensors" in err and "Traceback" not in err
    assert not (tmp_path / "x.onnx").exists()


def test_export_to_a_folder_is_refused_before_any_work(tmp_path, capsys, monkeypatch):
    """An existing folder as the output used to be found only at the final rename, after the
    whole export, as "[Errno 21] Is a directory: '.o1.tmp-...' -> 'o1'"; it is now refused up
    front in one line that names the folder and no temporary file."""
    import deepfuse.onnx_export as ox
    import deepfuse.weights
    from deepfuse.cli import main

    def no_work(*a, **k):
        raise AssertionError("the export ran")

    monkeypatch.setattr(ox, "_torch_export", no_work)
    monkeypatch.setattr(deepfuse.weights, "load_weights", no_work)
    folder = tmp_path / "o1"
    folder.mkdir()
    with pytest.raises(ArgumentError, match="o1 is a folder, not a file"):
        export_onnx(tiny_model(6), folder)
    (tmp_path / "f").write_text("x")
    with pytest.raises(ArgumentError, match="f is a file, not a folder"):
        export_onnx(tiny_model(6), tmp_path / "f" / "m.onnx")
    assert main(["export", str(tmp_path / "w.safetensors"), "--onnx", str(folder)]) == 1  # an unusable output path
    err = capsys.readouterr().err
    assert err.strip().splitlines()[-1] == f"deepfuse export: error: --onnx: {folder} is a folder, not a file", err
    assert ".tmp-" not in err and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f", "o1"] and list(folder.iterdir()) == []


# --- the exportable fc head: a fixed pooling window -----------------------------------------------


def test_pooled_linear_head_is_the_fc_head_with_a_fixed_window():
    cfg = DeepFuseConfig(**{**MICRO, "head": "fc", "fc_pool": 2})
    torch.manual_seed(0)
    head = FCHead(cfg).eval()
    pooled = _PooledLinearHead(head, cfg.heatmap_resolution)
    assert isinstance(pooled, FCHead) and pooled.linear is head.linear
    assert [k for k, _ in pooled.named_parameters()] == ["linear.weight", "linear.bias"]
    h = torch.randn(3, cfg.num_joints, 4, 4, 4)
    # reference: the mean of each 2^3 block, by hand, through the same linear layer
    blocks = h.reshape(3, cfg.num_joints, 2, 2, 2, 2, 2, 2).mean(dim=(3, 5, 7)).flatten(1)
    want = F.linear(blocks, head.linear.weight, head.linear.bias).reshape(-1, cfg.num_joints, 3) * head.scale
    torch.testing.assert_close(pooled(h), want, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(pooled(h), head(h), rtol=1e-5, atol=1e-4)
