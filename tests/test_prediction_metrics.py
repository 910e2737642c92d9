"""Prediction metrics (minADE/minFDE, NLL, entropy, ECE) against closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2, multivariate_normal

from sumo_uasmpc.metrics import prediction as pm
from sumo_uasmpc.types import GMMPrediction

COV = np.array([[1.0, 0.3], [0.3, 0.5]])


def single(mean, cov=COV, t: int | None = None) -> GMMPrediction:
    """One-mode prediction with the given mean (T, 2) and a constant covariance."""
    mean = np.atleast_2d(np.asarray(mean, float))
    t = len(mean) if t is None else t
    return GMMPrediction("a", [1.0], mean[None], np.broadcast_to(cov, (1, t, 2, 2)), 0.1)


def calibrated_set(rng, n: int, scale: float = 1.0):
    """n one-step Gaussian predictions with random means/covariances, and ground truths drawn
    from the true distributions; the predictions' covariances are the truth's times ``scale``."""
    preds, gts = [], []
    for i in range(n):
        mu = rng.normal(size=2) * 5
        l = rng.normal(size=(2, 2))
        cov = l @ l.T + 0.1 * np.eye(2)
        preds.append(GMMPrediction(str(i), [1.0], mu[None, None], (scale * cov)[None, None], 0.1))
        gts.append(rng.multivariate_normal(mu, cov)[None])
    return preds, gts


# ------------------------------------------------------------------------ minADE / minFDE


def test_min_ade_fde_pick_the_best_of_the_top_k_means():
    t = np.arange(1, 5)[:, None] * np.array([1.0, 0.0])  # (4, 2) straight line along x
    gt = t.copy()
    offsets = np.array([3.0, 1.0, 2.0, 0.5, 4.0, 0.0])  # mode 5 is exact but least probable
    means = np.stack([t + [0.0, o] for o in offsets])
    w = np.array([0.3, 0.2, 0.2, 0.15, 0.1, 0.05])
    p = GMMPrediction("a", w, means, np.broadcast_to(np.eye(2), (6, 4, 2, 2)), 0.1)
    assert pm.min_ade(p, gt, k=5) == pytest.approx(0.5)  # mode 3, not the exact mode 5
    assert pm.min_fde(p, gt, k=5) == pytest.approx(0.5)
    assert pm.min_ade(p, gt, k=6) == pytest.approx(0.0)
    assert pm.min_ade(p, gt, k=1) == pytest.approx(3.0)
    assert pm.min_ade(p, gt, k=3) == pytest.approx(1.0)


def test_min_ade_averages_and_min_fde_uses_the_final_step_independently():
    gt = np.zeros((2, 2))
    # mode 0: errors 0 then 4 (ADE 2, FDE 4); mode 1: errors 3 then 3 (ADE 3, FDE 3)
    means = np.array([[[0.0, 0.0], [4.0, 0.0]], [[3.0, 0.0], [0.0, 3.0]]])
    p = GMMPrediction("a", [0.5, 0.5], means, np.broadcast_to(np.eye(2), (2, 2, 2, 2)), 0.1)
    assert pm.min_ade(p, gt) == pytest.approx(2.0)
    assert pm.min_fde(p, gt) == pytest.approx(3.0)


def test_bad_ground_truth_and_k_are_rejected():
    p = single(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="shape"):
        pm.min_ade(p, np.zeros((2, 2)))
    with pytest.raises(ValueError, match="non-finite"):
        pm.nll(p, np.full((3, 2), np.nan))
    with pytest.raises(ValueError, match="k must be"):
        pm.min_fde(p, np.zeros((3, 2)), k=0)
    with pytest.raises(ValueError, match="predictions but"):
        pm.min_ade_batch([p], [])


# ------------------------------------------------------------------------ NLL


def test_nll_of_a_single_gaussian_is_the_closed_form():
    rng = np.random.default_rng(0)
    mean = rng.normal(size=(5, 2))
    gt = mean + rng.normal(size=(5, 2))
    expected = -np.mean([multivariate_normal(m, COV).logpdf(g) for m, g in zip(mean, gt)])
    assert pm.nll(single(mean), gt) == pytest.approx(expected, rel=1e-10)


def test_nll_of_a_mixture_uses_the_per_step_mixture_density():
    gt = np.array([[0.5, 0.0]])
    means = np.array([[[0.0, 0.0]], [[2.0, 1.0]]])
    covs = np.array([[COV], [np.eye(2) * 0.3]])
    p = GMMPrediction("a", [0.7, 0.3], means, covs, 0.1)
    dens = 0.7 * multivariate_normal(means[0, 0], COV).pdf(gt[0]) + 0.3 * multivariate_normal(
        means[1, 0], covs[1, 0]
    ).pdf(gt[0])
    assert pm.nll(p, gt) == pytest.approx(-math.log(dens), rel=1e-10)


def test_nll_clamps_each_step_log_density_from_below():
    mean = np.zeros((2, 2))
    gt = np.array([[0.0, 0.0], [100.0, 0.0]])  # step 1 is a hopeless outlier
    lp0 = multivariate_normal(mean[0], COV).logpdf(gt[0])
    assert multivariate_normal(mean[1], COV).logpdf(gt[1]) < -1000
    assert pm.nll(single(mean), gt) == pytest.approx(-(lp0 - 20.0) / 2)
    assert pm.nll(single(mean), gt, clamp=-5.0) == pytest.approx(-(lp0 - 5.0) / 2)
    assert pm.nll(single(mean), gt, clamp=None) > 1000
    assert pm.nll(single(np.zeros((1, 2))), [[1e4, 0.0]]) == pytest.approx(20.0)


# ------------------------------------------------------------------------ entropy


def test_entropy_is_the_closed_form():
    expected = 0.5 * math.log((2 * math.pi * math.e) ** 2 * np.linalg.det(COV))
    assert pm.entropy(single(np.zeros((4, 2)))) == pytest.approx(expected, rel=1e-12)
    assert pm.entropy(single(np.zeros((4, 2)))) == pytest.approx(
        multivariate_normal(np.zeros(2), COV).entropy(), rel=1e-12
    )


def test_entropy_of_the_constant_velocity_covariance():
    h = pm.entropy(single(np.zeros((10, 2)), cov=0.02 * np.eye(2)))
    assert h == pytest.approx(math.log(2 * math.pi * math.e * 0.02), rel=1e-12)
    assert h == pytest.approx(-1.0741459390, abs=1e-9)  # the paper's "approx -1.07"


def test_entropy_weights_components_by_mode_probability():
    covs = np.array([[np.eye(2)], [np.eye(2) * 4.0]])  # entropies h0 and h0 + ln 4
    p = GMMPrediction("a", [0.9, 0.1], np.zeros((2, 1, 2)), covs, 0.1)
    h0 = math.log(2 * math.pi * math.e)
    assert pm.entropy(p) == pytest.approx(h0 + 0.1 * math.log(4.0))
    assert pm.entropy(p, weighted=False) == pytest.approx(h0 + 0.5 * math.log(4.0))


# ------------------------------------------------------------------------ ECE


def test_exact_level_is_the_mass_outside_the_ellipse():
    rng = np.random.default_rng(1)
    mean = rng.normal(size=(6, 2))
    gt = mean + rng.normal(size=(6, 2))
    d = gt - mean
    d2 = np.einsum("ti,ij,tj->t", d, np.linalg.inv(COV), d)
    levels = pm.hdr_levels(single(mean), gt)
    np.testing.assert_allclose(levels, 1.0 - chi2(2).cdf(d2), rtol=1e-10)


def test_sampled_level_agrees_with_the_closed_form_for_one_component():
    rng = np.random.default_rng(2)
    mean = rng.normal(size=(8, 2))
    gt = mean + rng.normal(size=(8, 2)) * 0.8
    p = single(mean)
    exact = pm.hdr_levels(p, gt, method="exact")
    sampled = pm.hdr_levels(p, gt, samples=20_000, rng=np.random.default_rng(3), method="sample")
    np.testing.assert_allclose(sampled, exact, atol=0.015)  # 4.5 sigma of the MC error


def test_sampled_level_of_a_mixture_matches_numerical_integration():
    # two well-separated modes: the level at a point near mode 0 = mass where density < its own
    means = np.array([[[0.0, 0.0]], [[10.0, 0.0]]])
    covs = np.array([[np.eye(2)], [np.eye(2)]])
    p = GMMPrediction("a", [0.5, 0.5], means, covs, 0.1)
    gt = np.array([[1.0, 0.0]])
    # separated modes: each contributes 0.5 * exp(-r^2/2) where its own density is below the point's
    expected = math.exp(-0.5)  # both modes' masses outside the r=1 circle, equal weights
    lv = pm.hdr_levels(p, gt, samples=20_000, rng=np.random.default_rng(4))
    assert lv[0] == pytest.approx(expected, abs=0.015)


def test_ece_is_near_zero_for_calibrated_gaussians():
    preds, gts = calibrated_set(np.random.default_rng(5), 3000)
    assert pm.ece(preds, gts) < 0.03


def test_ece_of_overconfident_predictions_is_large():
    # covariances shrunk 4x: level = U^4, y = 1 - tau^(1/4), ECE = (4/5 - 1/2) / sqrt(2)
    preds, gts = calibrated_set(np.random.default_rng(5), 3000, scale=0.25)
    value = pm.ece(preds, gts)
    assert value > 0.1
    assert value == pytest.approx(0.3 / math.sqrt(2), abs=0.02)


def test_ece_of_a_calibrated_mixture_is_near_zero_with_sampled_levels():
    rng = np.random.default_rng(6)
    preds, gts = [], []
    w = np.array([0.6, 0.4])
    means = np.array([[[0.0, 0.0], [1.0, 0.0]], [[1.5, 1.0], [2.0, 2.0]]])  # (2, 2, 2)
    covs = np.broadcast_to(np.array([[[0.5, 0.1], [0.1, 0.4]]]), (2, 2, 2, 2))
    for i in range(400):
        p = GMMPrediction(str(i), w, means, covs, 0.1)
        k = rng.choice(2, size=2, p=w)
        gt = [rng.multivariate_normal(means[k[t], t], covs[k[t], t]) for t in range(2)]
        gts.append(np.array(gt))
        preds.append(p)
    assert pm.ece(preds, gts, samples=500) < 0.04
    tau, y = pm.calibration_curve(preds, gts, samples=500)
    assert tau.shape == y.shape == (101,)
    assert y[0] == 1.0 and np.all(np.diff(y) <= 0)


def test_ece_from_levels_extremes():
    assert pm.ece_from_levels(np.linspace(0, 1, 100_001))[0] < 1e-4  # uniform levels
    assert pm.ece_from_levels(np.zeros(10))[0] == pytest.approx(0.5 / math.sqrt(2), abs=0.01)
    assert pm.ece_from_levels(np.ones(10))[0] == pytest.approx(0.5 / math.sqrt(2), abs=0.01)
    with pytest.raises(ValueError):
        pm.ece_from_levels([])


def test_ece_is_deterministic_for_a_seed():
    means = np.array([[[0.0, 0.0]], [[1.0, 1.0]]])
    covs = np.broadcast_to(np.eye(2), (2, 1, 2, 2))
    preds = [GMMPrediction("a", [0.5, 0.5], means, covs, 0.1)] * 20
    gts = [np.array([[0.3 * i, 0.0]]) for i in range(20)]
    assert pm.ece(preds, gts, samples=200, seed=1) == pm.ece(preds, gts, samples=200, seed=1)


# ------------------------------------------------------------------------ batches and summary


def test_summarise_gives_mean_and_standard_error():
    mean, se = pm.summarise([1.0, 2.0, 3.0, 4.0])
    assert mean == 2.5
    assert se == pytest.approx(np.std([1, 2, 3, 4], ddof=1) / 2)
    assert math.isnan(pm.summarise([3.0])[1])
    with pytest.raises(ValueError):
        pm.summarise([])


def test_evaluate_predictions_returns_every_table_metric():
    preds, gts = calibrated_set(np.random.default_rng(7), 50)
    out = pm.evaluate_predictions(preds, gts)
    assert set(out) == {"minADE_5", "minFDE_5", "NLL", "Entropy", "ECE", "count"}
    assert out["count"] == 50
    np.testing.assert_allclose(pm.nll_batch(preds, gts).mean(), out["NLL"][0])
    assert pm.min_ade_batch(preds, gts).shape == (50,)
    assert pm.entropy_batch(preds).shape == (50,)
    assert out["minADE_5"][0] == pytest.approx(out["minFDE_5"][0])  # T = 1
