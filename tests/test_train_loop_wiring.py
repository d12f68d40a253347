"""Trainer behaviours (python/deepfuse/train.py): the epoch wiring of the loop (per-epoch sample
order and dataset epoch, metrics every ``train.log_every`` steps, steps per epoch of a partial
last batch, a stop at ``max_steps`` on an epoch end), the keys a resume may change (as
docs/model.md lists them), torchrun's environment, the hull-fallback warning threshold and the
evenly spaced validation subset. Tiny networks and data of tests/test_train.py, CPU."""

from __future__ import annotations

import json
import re
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from deepfuse import train as T
from deepfuse.data.torch_data import MemoryShards, ResumableSampler, ShardTorchDataset, base_dataset
from deepfuse.inference import model_input
from deepfuse.train import ConfigError, find_latest_checkpoint, load_checkpoint, load_config, train
from micro import CPU, SPEC, micro_net, micro_samples
from test_splits import _config as _splits_config
from test_splits import _tc_frames
from test_splits import capture as splits_capture  # noqa: F401 (a fixture)
from test_train import micro_config, tiny_capture

DOCS = Path(__file__).resolve().parents[1] / "docs" / "model.md"


@pytest.fixture(scope="module")
def items(tmp_path_factory):
    _, tr, _ = tiny_capture(str(tmp_path_factory.getbasetemp() / "tiny_capture"))
    return tr


def _records(run: Path) -> list[dict]:
    return [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x.strip()]


class _Recording(ShardTorchDataset):
    """A ShardTorchDataset that records each ``set_epoch`` and, per epoch, the indices read."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.epochs: list[int] = []
        self.seen: dict[int, list[int]] = {}

    def set_epoch(self, epoch: int) -> None:
        super().set_epoch(epoch)
        self.epochs.append(int(epoch))
        self.seen[int(epoch)] = []

    def __getitem__(self, index: int) -> dict:
        if self.epochs:  # the loop's reads, not the setup's look at sample 0
            self.seen[self.epochs[-1]].append(int(index))
        return super().__getitem__(index)


def test_each_epoch_reads_its_own_shuffled_order_and_metrics_follow_log_every(items, tmp_path):
    """2 epochs of 16 samples at batch 4 (8 steps): the dataset is told epoch 0, then 1 (its
    augmentation is drawn per epoch); each epoch reads every sample once, in the order of the
    run's seeded sampler for that epoch (ResumableSampler(16, seed).set_epoch(e)), and the two
    orders differ; with train.log_every=3 the step records are those of steps 3 and 6."""
    ds = _Recording(MemoryShards(items.items[:16], items.meta))
    cfg = micro_config(epochs=2, max_steps=None, log_every=3, checkpoint_every=0)
    s = train(cfg, out_dir=tmp_path / "r", datasets=(ds, None), resume=False)
    assert s["global_step"] == 8 and s["epochs_done"] == 2
    assert ds.epochs == [0, 1]
    for e in (0, 1):
        ref = ResumableSampler(16, shuffle=True, seed=cfg["seed"])
        ref.set_epoch(e)
        assert ds.seen[e] == [int(i) for i in ref], e
        assert sorted(ds.seen[e]) == list(range(16))
    assert ds.seen[0] != ds.seen[1]
    assert [r["step"] for r in _records(tmp_path / "r") if "loss" in r] == [3, 6]


@pytest.mark.parametrize(("max_steps", "epochs_done", "step_in_epoch"), [(5, 1, 0), (4, 0, 4)])
def test_a_partial_last_batch_is_a_step_and_a_stop_on_the_epoch_end_closes_the_epoch(
    items, tmp_path, max_steps, epochs_done, step_in_epoch
):
    """18 samples at batch 4 are 5 steps an epoch (the last of 2 samples). A run stopped at
    train.max_steps=5 stops on the epoch's end: that epoch is finished (its epoch record written,
    epochs_done 1, the checkpoint at the start of epoch 2); stopped at 4 it is one step short of
    the end: still epoch 1, 4 steps in, no epoch record."""
    ds = ShardTorchDataset(MemoryShards(items.items[:18], items.meta))
    lines: list[str] = []
    out = tmp_path / "r"
    s = train(micro_config(epochs=3, max_steps=max_steps, checkpoint_every=0), out_dir=out, datasets=(ds, None),
              resume=False, log=lines.append)  # fmt: skip
    assert any("5 steps/epoch" in x for x in lines), lines
    assert s["global_step"] == max_steps and s["epochs_done"] == epochs_done and s["stopped_at_max_steps"]
    st = load_checkpoint(find_latest_checkpoint(out))["state"]
    assert (st["global_step"], st["epoch"], st["step_in_epoch"]) == (max_steps, epochs_done, step_in_epoch)
    ends = [(r["step"], r["epoch"]) for r in _records(out) if "train_loss_epoch" in r]
    assert ends == ([(5, 1)] if epochs_done else [])


def _documented_may_change() -> list[str]:
    """The keys docs/model.md says a resume may change (the list before RESUME_MAY_CHANGE's name)."""
    text = " ".join(DOCS.read_text(encoding="utf-8").split())
    m = re.search(r"These keys may differ.*?:(.*?)\(`deepfuse\.train\.RESUME_MAY_CHANGE`\)", text)
    assert m, "docs/model.md: the list of keys a resume may change is not found"
    return re.findall(r"`([a-z_.]+)`", m.group(1))


#: another valid value for each key a resume may change (the base is micro_config())
CHANGED = {
    "name": "other", "out_dir": "elsewhere", "train.epochs": 7, "train.max_steps": 9, "train.progress": True,
    "train.log_every": 3, "train.checkpoint_every": 7, "train.keep_checkpoints": 5, "train.validate_at_start": True,
    "train.calibrate_confidence": False, "train.device": "auto", "train.threads": 2, "data.num_workers": 3,
}  # fmt: skip


def _resume_check(then: dict, changes: dict) -> None:
    cfg_then = load_config(then)
    now = load_config(then, changes)
    ck = {"config": cfg_then.to_dict(), "model_config": cfg_then.network().to_dict()}
    T._check_resume_config(SimpleNamespace(cfg=now), Path("step_00000005.pt"), ck)


def test_a_resume_accepts_each_documented_key_changed_and_refuses_another():
    """Each key docs/model.md lists as one a resume may change is accepted changed (one at a
    time, against the checkpoint's config); a key not listed (optim.lr, data.max_shift) is refused
    naming it with both values."""
    keys = _documented_may_change()
    assert len(keys) == 13 and set(keys) == set(CHANGED)
    base = micro_config(device="cpu")
    for key in keys:
        assert load_config(base, {key: CHANGED[key]}) != load_config(base), key  # really a change
        _resume_check(base, {key: CHANGED[key]})
    with pytest.raises(ConfigError, match=r"optim\.lr: 0\.002 in the checkpoint, 0\.5 now"):
        _resume_check(base, {"optim.lr": 0.5})
    with pytest.raises(ConfigError, match=r"data\.max_shift: 0 in the checkpoint, 1 now"):
        _resume_check(base, {"data.max_shift": 1})


@pytest.fixture
def clean_env(monkeypatch):
    for k in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        monkeypatch.delenv(k, raising=False)
    return monkeypatch


def test_dist_env_local_rank_defaults_to_the_rank_and_must_not_be_negative(clean_env):
    """torchrun's environment: none set is one process (0, 0, 1); LOCAL_RANK unset takes RANK
    (a single-node world, where the local rank is the rank); a negative LOCAL_RANK is refused
    naming the variables (it would select no device)."""
    assert T._dist_env() == (0, 0, 1)
    for k, v in {"WORLD_SIZE": "4", "RANK": "3", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": "29500"}.items():
        clean_env.setenv(k, v)
    assert T._dist_env() == (3, 3, 4)
    clean_env.setenv("LOCAL_RANK", "1")
    assert T._dist_env() == (3, 1, 4)
    clean_env.setenv("LOCAL_RANK", "-1")
    with pytest.raises(ConfigError, match=r"LOCAL_RANK=-1.*LOCAL_RANK >= 0"):
        T._dist_env()


class _Centres:
    def __init__(self, ok):
        self.ok = np.asarray(ok, dtype=bool)

    def column(self, name):
        assert name == "center_ok"
        return self.ok


@pytest.mark.parametrize(("bad", "warns"), [(0, False), (1, False), (2, True), (10, True)])
def test_the_hull_fallback_warning_starts_above_a_tenth_of_the_frames(bad, warns):
    """HULL_FALLBACK_WARN = 0.1: 1 fallback in 10 frames (exactly a tenth) is no warning, 2 are
    (20 %), and the warning counts them; frames outside ``idx`` do not count."""
    ok = [False] * bad + [True] * (10 - bad) + [False] * 5  # the last 5 are not selected
    got = T._hull_fallbacks(_Centres(ok), np.arange(10), "data.train", "shards")
    assert (got is not None) == warns
    if warns:
        assert got.startswith(f"data.train (shards): {bad} of 10 frames ({10 * bad} %)")


def test_the_validation_subset_is_evenly_spaced_to_the_nearest_sample():
    """data.val_max_samples=4 of 11 samples: positions 0, 10/3, 20/3, 10 rounded to the nearest
    index, [0, 3, 7, 10] (first and last kept); a subset as large as the data is the data."""
    data = list(range(11))
    assert T._subset(data, 4).indices == [0, 3, 7, 10]
    assert T._subset(data, 11) is data and T._subset(data, None) is data


# --- the per-step and validation numbers (micro network, milliseconds) ----------------------------


def _errors(out: dict, target: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """(stage 1, stage 2) per-frame mean joint distances (mm) of a forward's output."""
    t = target.double()
    return tuple((out[k].detach().double() - t).norm(dim=-1).mean(dim=-1).numpy() for k in ("j1", "j2"))


def test_each_step_reports_its_batch_mean_stage_1_and_stage_2_errors():
    """on_step gets the batch's mean joint error of each stage from that step's forward (the
    output before the update: recorded by a forward hook), mm; the epoch's loss_mean is the mean
    of the steps' losses and samples counts frames."""
    net = micro_net()
    outs: list[dict] = []
    net.register_forward_hook(lambda m, a, out: outs.append({k: v.detach().clone() for k, v in out.items()}))
    infos: list[dict] = []
    s = micro_samples(5)
    batches = [s[:2], s[2:]]
    opt = torch.optim.SGD(net.parameters(), lr=1e-3)
    res = T.train_one_epoch(net, batches, opt, device=CPU, spec=SPEC, on_step=infos.append)
    assert len(outs) == len(infos) == 2 and (res["steps"], res["samples"]) == (2, 5)
    for batch, out, info in zip(batches, outs, infos):
        target = model_input(batch, SPEC, net.config, CPU).target
        e1, e2 = _errors(out, target)
        assert info["batch_size"] == len(batch)
        assert info["mpjpe1"] == pytest.approx(e1.mean(), rel=1e-5)
        assert info["mpjpe2"] == pytest.approx(e2.mean(), rel=1e-5)
        assert abs(e1.mean() - e2.mean()) > 1e-3 * e1.mean()  # the stages differ: the check tells them apart
    assert res["loss_mean"] == pytest.approx((infos[0]["loss"] + infos[1]["loss"]) / 2, rel=1e-12)


def test_validation_errors_are_means_over_frames_whatever_the_batches_and_the_mode_comes_back():
    """validate: each stage's MPJPE is the mean over all frames of the per-frame mean joint
    distance (mm), the same for batches of 1 and 3 frames as for one eval-mode forward of the 4
    (BatchNorm uses its running statistics); num_samples counts frames; a model in eval mode
    stays in eval mode (one in training mode goes back to it)."""
    net = micro_net()
    s = micro_samples(4)
    net.eval()
    inp = model_input(s, SPEC, net.config, CPU)
    with torch.no_grad():
        e1, e2 = _errors(net(inp.mcv, inp.bone_dirs), inp.target)
    res = T.validate(net, [s[:1], s[1:]], device=CPU, spec=SPEC)
    assert not net.training
    assert res["num_samples"] == 4
    assert res["mpjpe_stage1"] == pytest.approx(e1.mean(), rel=1e-5)
    assert res["mpjpe_stage2"] == pytest.approx(e2.mean(), rel=1e-5)
    net.train()
    T.validate(net, [s], device=CPU, spec=SPEC)
    assert net.training


@pytest.mark.parametrize(
    ("spec", "on_test"),
    [("p1_test", True), ("p2_test", True), ("test", True), ("Test_Unseen", True), ("all", True), ("val", False),
     ("p1_train", False), (None, False), ([(1, "acting1"), (2, "Walking2")], True), ([(1, "acting1")], False),
     ([(6, "walking2")], False)],
)  # fmt: skip
def test_validation_on_any_test_frame_only_monitors(spec, on_test):
    """best.safetensors is never chosen on test frames: a TotalCapture test split, a Human3.6M
    protocol test split (p1_test, p2_test) or explicit pairs of which any one is a test sequence
    (S1-S5 walking2/freestyle3/acting3, any case) make the validation monitoring only."""
    assert T._on_test(spec) is on_test


def test_totalcapture_pairs_are_read_in_any_case():
    """Explicit [subject, sequence] pairs name TotalCapture sequences in any case (the readers'
    files are lower-case): the pairs the dataset gets are lower-cased, no frame-level split."""
    assert T._tc_pairs(None, "train_sequences", ((1, "Acting1"), (4, "WALKING2"))) == (
        [(1, "acting1"), (4, "walking2")],
        None,
    )


def test_validation_takes_its_own_frame_stride(splits_capture):  # noqa: F811
    """data.val_frame_stride thins the validation frames, data.frame_stride the training
    frames, each on its own: stride 3 for training and 2 for validation on 40-frame sequences
    give training frames that are multiples of 3 and the held-out last 4 frames 36..39 thinned
    to the even ones, 36 and 38."""
    cfg = load_config(_splits_config(source="totalcapture", train=splits_capture, train_sequences="train",
                                     val_sequences="val", frame_stride=3, val_frame_stride=2))  # fmt: skip
    d = T.build_run_data(cfg)
    tr, va = _tc_frames(d.train), _tc_frames(d.val)
    assert tr and all(f % 3 == 0 for _, _, f in tr)
    assert {f for _, _, f in va} == {36, 38}


@pytest.mark.parametrize(("data_p", "model_p", "want"), [(0.25, 0.5, 0.25), (0.0, 0.5, 0.0), (None, 0.5, 0.5)])
def test_data_random_shut_p_overrides_the_models(splits_capture, data_p, model_p, want):  # noqa: F811
    """The training dataset's Random Shut probability is data.random_shut_p where set (0 turns
    it off), else the model's random_shut_p."""
    raw = _splits_config(source="totalcapture", train=splits_capture, train_sequences="train", val_sequences="val",
                         random_shut_p=data_p)  # fmt: skip
    raw["model"] = {**raw["model"], "random_shut_p": model_p}
    d = T.build_run_data(load_config(raw))
    assert base_dataset(d.train).random_shut_p == want


def test_a_configured_bone_direction_table_is_normalised_row_by_row():
    """data.bone_directions given as a 13x3 table: each row is a direction, scaled to unit
    length (a row (0, 0, 2) is (0, 0, 1), (3, 4, 0) is (0.6, 0.8, 0)); "default" is the
    skeleton's table and "estimate" is left to the estimator."""
    from deepfuse import skeleton

    rows = [[0.0, 0.0, 2.0], [3.0, 4.0, 0.0]] + [[0.0, -5.0, 0.0]] * 11
    t = T._bone_table(load_config({"data": {"bone_directions": rows}}).data.bone_directions)
    np.testing.assert_allclose(t[0], [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(t[1], [0.6, 0.8, 0], atol=1e-15)
    np.testing.assert_allclose(t[2:], [[0, -1, 0]] * 11, atol=1e-15)
    np.testing.assert_array_equal(T._bone_table("default"), skeleton.IMU_BONE_DIRECTION)
    assert T._bone_table("estimate") == "estimate"
