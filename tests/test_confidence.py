"""Heatmap confidence against a loop-over-voxels numpy reference and hand cases; correlation helper; plot."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from deepfuse import confidence as cf
from deepfuse.errors import ArgumentError, DTypeError, ShapeError
from deepfuse.model import soft_argmax_3d


def _reference(h: np.ndarray, theta: float, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Straightforward numpy: per (b, j) softmax, mean index, mass within radius and RMS spread."""
    b, j = h.shape[:2]
    conf = np.zeros((b, j))
    spread = np.zeros((b, j))
    for bi, ji in itertools.product(range(b), range(j)):
        x = theta * h[bi, ji].astype(np.float64)
        p = np.exp(x - x.max())
        p /= p.sum()
        idx = np.stack(np.meshgrid(*[np.arange(n) for n in p.shape], indexing="ij"), axis=-1)
        mu = (p[..., None] * idx).sum(axis=(0, 1, 2))
        d2 = ((idx - mu) ** 2).sum(axis=-1)
        conf[bi, ji] = p[d2 <= radius**2].sum()
        spread[bi, ji] = np.sqrt((p * d2).sum())
    return conf, spread


@given(
    st.integers(1, 2), st.integers(1, 3), st.tuples(st.integers(1, 6), st.integers(1, 6), st.integers(1, 6)),
    st.floats(0.5, 6.0), st.floats(0.3, 2.5), st.integers(0, 2**31 - 1),
)  # fmt: skip
def test_matches_the_numpy_reference(b, j, dims, theta, radius, seed):
    rng = np.random.default_rng(seed)
    h = rng.normal(0, 2.0, (b, j, *dims))
    h[..., 0, 0, 0] += rng.uniform(0, 5)  # sometimes a clear peak, sometimes not
    want_c, want_s = _reference(h, theta, radius)
    got_c = cf.heatmap_confidence(torch.from_numpy(h), theta, radius)
    got_s = cf.heatmap_spread(torch.from_numpy(h), theta)
    assert got_c.shape == (b, j) and got_c.dtype == torch.float64
    np.testing.assert_allclose(got_c.numpy(), want_c, atol=1e-10)
    np.testing.assert_allclose(got_s.numpy(), want_s, atol=1e-9)
    c32 = cf.heatmap_confidence(torch.from_numpy(h).float(), theta, radius)
    assert c32.dtype == torch.float32
    assert ((c32 >= 0) & (c32 <= 1)).all()


def test_hand_cases_delta_and_flat():
    d = 8
    h = torch.zeros(1, 3, d, d, d)
    h[0, 0, 2, 5, 1] = 100.0  # a delta: all the mass on one voxel
    h[0, 2, 4, 4, 4] = 2.0  # a weak bump on a flat background
    c = cf.heatmap_confidence(h)
    s = cf.heatmap_spread(h)
    assert c[0, 0].item() == pytest.approx(1.0, abs=1e-6)
    assert s[0, 0].item() == pytest.approx(0.0, abs=1e-3)
    # flat, even size: the mean is (3.5, 3.5, 3.5); the 8 voxels around it lie at sqrt(3)/2 < 1
    assert c[0, 1].item() == pytest.approx(8 / d**3, abs=1e-7)
    # uniform index over 0..7 has variance (64 - 1) / 12 per axis
    assert s[0, 1].item() == pytest.approx(np.sqrt(3 * 63 / 12), rel=1e-6)
    assert c[0, 1] < c[0, 2] < c[0, 0]
    odd = cf.heatmap_confidence(torch.zeros(1, 1, 5, 5, 5))  # mean on voxel (2,2,2): it and 6 neighbours
    assert odd.item() == pytest.approx(7 / 125, abs=1e-7)


def test_the_ball_is_centred_on_the_models_soft_argmax():
    h = torch.zeros(1, 1, 6, 6, 6)
    h[0, 0, 1, 1, 1] = 3.0
    h[0, 0, 4, 4, 4] = 3.0  # two equal peaks: the mean is between them, where there is no mass
    mu = soft_argmax_3d(h, 3.0)
    assert torch.allclose(mu, torch.full((1, 1, 3), 2.5))
    assert cf.heatmap_confidence(h, 3.0).item() < 0.1


def test_fp32_under_autocast_and_no_gradient():
    torch.manual_seed(0)
    h = (torch.randn(2, 4, 6, 6, 6) * 3).bfloat16().requires_grad_()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        c = cf.heatmap_confidence(h)
        s = cf.heatmap_spread(h)
    assert c.dtype == torch.float32 and s.dtype == torch.float32 and not c.requires_grad
    want, _ = _reference(h.detach().float().numpy(), 3.0, 1.0)
    np.testing.assert_allclose(c.numpy(), want, atol=1e-5)


def test_confidence_tracks_error_on_synthetic_heatmaps():
    """Gaussian heatmaps whose width grows with the peak's offset from the truth: confidence must
    fall as the error grows."""
    rng = np.random.default_rng(1)
    d, n = 12, 60
    ax = torch.arange(d, dtype=torch.float64)
    sig = rng.uniform(0.3, 3.0, n)
    truth = np.full(3, 5.5)
    peaks = truth + rng.normal(0, 1, (n, 3)) * sig[:, None]
    hm = torch.zeros(n, 1, d, d, d, dtype=torch.float64)
    for i in range(n):
        g = [torch.exp(-((ax - peaks[i, k]) ** 2) / (2 * sig[i] ** 2)) for k in range(3)]
        hm[i, 0] = 4 * g[0][:, None, None] * g[1][None, :, None] * g[2][None, None, :]
    conf = cf.heatmap_confidence(hm, theta=3.0)[:, 0].numpy()
    err = np.linalg.norm(soft_argmax_3d(hm, 3.0)[:, 0].numpy() - truth, axis=-1)
    stats = cf.confidence_error_correlation(conf, err)
    assert stats["spearman"] < -0.4
    assert stats["mean_error_top"] < stats["mean_error_bottom"]


def test_correlation_against_numpy():
    rng = np.random.default_rng(2)
    c = rng.uniform(0, 1, (40, 5))
    e = 50 - 30 * c + rng.normal(0, 5, c.shape)
    e[3, 2] = np.nan  # dropped
    got = cf.confidence_error_correlation(c, e)
    keep = np.isfinite(e.reshape(-1))
    cc, ee = c.reshape(-1)[keep], e.reshape(-1)[keep]
    ranks = lambda x: np.argsort(np.argsort(x)).astype(float)  # noqa: E731 (no ties in continuous data)
    assert got["n"] == 199
    assert got["pearson"] == pytest.approx(np.corrcoef(cc, ee)[0, 1], abs=1e-12)
    assert got["spearman"] == pytest.approx(np.corrcoef(ranks(cc), ranks(ee))[0, 1], abs=1e-12)
    order = np.argsort(cc)
    assert got["mean_error_top"] == pytest.approx(ee[order[-49:]].mean())
    assert got["mean_error_bottom"] == pytest.approx(ee[order[:49]].mean())
    assert np.isnan(cf.confidence_error_correlation(np.ones(5), np.arange(5.0))["spearman"])


def test_plot_is_a_png_of_the_requested_size(tmp_path):
    from matplotlib.image import imread

    rng = np.random.default_rng(3)
    c = rng.uniform(0, 1, 500)
    p = cf.plot_confidence_vs_error(c, 80 * (1 - c) + rng.normal(0, 5, 500), tmp_path / "sub" / "conf.png",
                                    figsize=(5, 4), dpi=80)  # fmt: skip
    img = imread(p)
    assert img.shape[:2] == (320, 400)
    assert img[..., :3].std() > 0.05  # something is drawn
    assert [q.name for q in (tmp_path / "sub").iterdir()] == ["conf.png"]


def test_bad_input():
    with pytest.raises(DTypeError, match="heatmaps"):
        cf.heatmap_confidence(np.zeros((1, 1, 2, 2, 2)))
    with pytest.raises(ShapeError, match="heatmaps"):
        cf.heatmap_confidence(torch.zeros(1, 2, 2, 2))
    with pytest.raises(DTypeError, match="floating"):
        cf.heatmap_spread(torch.zeros(1, 1, 2, 2, 2, dtype=torch.int64))
    with pytest.raises(ArgumentError, match="radius"):
        cf.heatmap_confidence(torch.zeros(1, 1, 2, 2, 2), radius=0)
    with pytest.raises(ArgumentError, match="theta"):
        cf.heatmap_confidence(torch.zeros(1, 1, 2, 2, 2), theta=-1)
    with pytest.raises(ShapeError, match="shapes differ"):
        cf.confidence_error_correlation(np.zeros(4), np.zeros(5))
    with pytest.raises(ArgumentError, match="at least 3"):
        cf.confidence_error_correlation([0.1, np.nan, 0.3], [1.0, 2.0, np.inf])


def test_per_joint_statistics_are_the_median_of_three_different_rhos():
    """Three joints whose own rank correlations differ and are skewed (median != mean): the
    ``spearman_per_joint`` of both statistics is scipy's median of the three, exactly; the
    within-joint coefficient is scipy's on the per-joint ranks (rank / frames)."""
    from scipy import stats

    rng = np.random.default_rng(5)
    n = 40
    conf = rng.uniform(0.0, 1.0, (n, 3))
    noise = rng.normal(size=(n, 3))
    err = np.stack([50.0 - 40.0 * conf[:, 0] + 0.5 * noise[:, 0],  # nearly -1
                    50.0 - 40.0 * conf[:, 1] + 12.0 * noise[:, 1],  # clearly negative, weaker
                    10.0 + 30.0 * conf[:, 2] + 3.0 * noise[:, 2]], axis=1)  # positive  # fmt: skip
    rhos = [float(stats.spearmanr(conf[:, j], err[:, j]).statistic) for j in range(3)]
    assert rhos[0] < -0.95 and -0.9 < rhos[1] < -0.3 and rhos[2] > 0.5, rhos
    median = float(np.median(rhos))
    assert median == rhos[1] and abs(median - float(np.mean(rhos))) > 0.2  # the mean is far from it
    got = cf.confidence_error_correlation(conf, err)
    assert got["spearman_per_joint"] == median
    ranks = np.stack([stats.rankdata(conf[:, j]) / n for j in range(3)], axis=1)
    assert got["spearman_within_joint"] == pytest.approx(
        stats.spearmanr(ranks.ravel(), err.ravel()).statistic, abs=1e-12
    )
    assert got["spearman"] == pytest.approx(stats.spearmanr(conf.ravel(), err.ravel()).statistic, abs=1e-12)
    # expected_error_stats: the same median, of expected error against error
    assert cf.expected_error_stats(conf, err)["spearman_per_joint"] == median


def test_per_joint_statistics_see_a_score_whose_level_differs_by_joint():
    """Joint 0 scores 0.0-0.1 and joint 1 0.9-1.0, each perfectly anti-ranked with its own error,
    but joint 0's errors are the smaller: pooled, the correlation is positive; per joint it is -1."""
    n = 50
    u = np.linspace(0.0, 1.0, n)
    conf = np.stack([0.1 * u, 0.9 + 0.1 * u], axis=1)
    err = np.stack([20.0 - 10.0 * u, 120.0 - 10.0 * u], axis=1)
    st = cf.confidence_error_correlation(conf, err)
    assert st["spearman"] > 0.5
    assert st["spearman_per_joint"] == pytest.approx(-1.0)
    assert st["spearman_within_joint"] < -0.4
    assert "spearman_per_joint" not in cf.confidence_error_correlation(conf.ravel(), err.ravel())
