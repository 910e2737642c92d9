"""Per-step covariance recalibration, the mode rule, and how both reach the planner."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from sumo_uasmpc.metrics.prediction import ece, nll_batch
from sumo_uasmpc.prediction.calibration import (
    ATOM_WIDTH,
    LEVELS,
    Calibration,
    MixtureArrays,
    fit_binned_scales,
    fit_level_map,
    fit_step_scales,
    level_map_nll,
    mixture_levels,
    mixture_log_levels,
    scale_prediction,
    step_nll,
)
from sumo_uasmpc.prediction.constant_velocity import ConstantVelocityPredictor
from sumo_uasmpc.prediction.cvae import CVAE, ModelConfig
from sumo_uasmpc.prediction.learned import DEFAULT_MODE_RULE, LearnedPredictor
from sumo_uasmpc.prediction.modes import ModeRule
from sumo_uasmpc.prediction.training import TrainConfig, save_checkpoint, update_checkpoint
from sumo_uasmpc.types import CLASSES, AgentState, EgoState, GMMPrediction, Horizon, Observation

torch.set_num_threads(1)
T = 10
#: The factor by which each step's forecast covariance is too small (> 1: over-confident).
TRUE_FACTOR = np.array([0.4, 0.5, 0.7, 1.0, 1.3, 1.8, 2.4, 3.0, 3.5, 4.0])


def _synthetic(n: int, seed: int, two_modes: bool, factor: np.ndarray = TRUE_FACTOR):
    """Forecasts whose step-t covariance is the truth divided by factor[t] (default
    TRUE_FACTOR), and ground truth drawn from the true distribution (a single Gaussian or two
    separated modes)."""
    rng = np.random.default_rng(seed)
    preds, gts = [], []
    for i in range(n):
        k = 2 if two_modes else 1
        w = np.array([0.7, 0.3]) if two_modes else np.ones(1)
        base = rng.uniform(-50, 50, 2)
        means = base + np.stack([np.outer(np.arange(1, T + 1), rng.normal(0, 3, 2)) for _ in range(k)])
        if two_modes:
            means[1] += np.outer(np.arange(1, T + 1), [0.0, 4.0])  # the second mode turns away
        a = rng.uniform(0.2, 2.0, (k, T))
        b = rng.uniform(0.2, 2.0, (k, T))
        th = rng.uniform(0, math.pi, (k, T))
        rot = np.stack([np.stack([np.cos(th), -np.sin(th)], -1), np.stack([np.sin(th), np.cos(th)], -1)], -2)
        true_cov = rot @ (np.stack([a, b], -1)[..., None] * np.eye(2)) @ np.swapaxes(rot, -1, -2)
        comp = rng.choice(k, p=w)
        gt = np.array([rng.multivariate_normal(means[comp, t], true_cov[comp, t]) for t in range(T)])
        preds.append(GMMPrediction(f"s{i}", w, means, true_cov / np.asarray(factor)[None, :, None, None], 0.3))
        gts.append(gt)
    return preds, np.stack(gts)


@pytest.mark.parametrize("two_modes", [False, True])
@pytest.mark.parametrize("objective", ["ece", "nll"])
def test_fitted_factors_recover_a_known_miscalibration_and_lower_held_out_ece(two_modes, objective):
    fit_preds, fit_gt = _synthetic(1500, seed=1, two_modes=two_modes)
    scales, info = fit_step_scales(MixtureArrays.from_predictions(fit_preds), fit_gt, objective, samples=200)
    np.testing.assert_allclose(scales, TRUE_FACTOR, rtol=0.10)
    assert np.all(np.array(info["after"]) <= np.array(info["before"]) + 1e-12)
    test_preds, test_gt = _synthetic(800, seed=2, two_modes=two_modes)
    fixed = [scale_prediction(p, scales) for p in test_preds]
    before = ece(test_preds, list(test_gt), samples=300)
    after = ece(fixed, list(test_gt), samples=300)
    assert before > 0.05 and after < 0.03, (before, after)
    assert nll_batch(fixed, list(test_gt)).mean() < nll_batch(test_preds, list(test_gt)).mean()


def test_vectorised_levels_agree_with_the_metrics_definition():
    from sumo_uasmpc.metrics.prediction import hdr_levels

    preds, gt = _synthetic(60, seed=3, two_modes=True)
    mix = MixtureArrays.from_predictions(preds)
    fast = mixture_levels(mix, gt, np.ones(T), samples=4000, seed=0)
    ref = np.stack([hdr_levels(p, g, 4000, np.random.default_rng(1)) for p, g in zip(preds, gt)])
    assert np.abs(fast - ref).max() < 0.05  # two independent 4000-draw estimates
    single, gt1 = _synthetic(20, seed=4, two_modes=False)
    exact = np.stack([hdr_levels(p, g, method="exact") for p, g in zip(single, gt1)])
    np.testing.assert_allclose(mixture_levels(MixtureArrays.from_predictions(single), gt1, np.ones(T)), exact)


def test_calibration_record_round_trip_and_bad_records():
    cal = Calibration(tuple(TRUE_FACTOR), T, 0.3, "ece", DEFAULT_MODE_RULE.to_dict(), None, {"split": "val"}, {})
    again = Calibration.from_dict(json.loads(json.dumps(cal.to_dict())))
    assert again == cal and again.matches(10, 0.3) and not again.matches(10, 0.8)
    with pytest.raises(ValueError, match="ckpt.pt: not a valid calibration record"):
        Calibration.from_dict({"version": 1, "scales": [1.0] * 3, "steps": 10, "dt": 0.3, "objective": "ece"}, "ckpt.pt")
    with pytest.raises(ValueError, match="positive"):
        Calibration((1.0,) * 9 + (-1.0,), T, 0.3)


# ----------------------------------------------------------------------------- speed bins

#: A standing agent's forecast far too wide (the truth has 1/200 of its covariance), a moving
#: one's too narrow (TRUE_FACTOR): no single factor per step fits both.
STANDING_FACTOR = np.full(T, 1 / 200)


def _two_speeds(n: int, seed: int):
    """Half the samples standing (speed 0.1 m/s, STANDING_FACTOR), half moving (8 m/s,
    TRUE_FACTOR): (forecasts, ground truth (n, T, 2), speeds (n,))."""
    a, ga = _synthetic(n // 2, seed, False, STANDING_FACTOR)
    b, gb = _synthetic(n - n // 2, seed + 100, False)
    return a + b, np.concatenate([ga, gb]), np.r_[np.full(n // 2, 0.1), np.full(n - n // 2, 8.0)]


def test_speed_bins_recover_each_bins_factor_where_one_pooled_factor_cannot():
    preds, gt, speeds = _two_speeds(3000, seed=11)
    mix = MixtureArrays.from_predictions(preds)
    rows, counts = fit_binned_scales(mix, gt, speeds, (0.5,), "ece", samples=200)
    assert counts == [1500, 1500]
    np.testing.assert_allclose(rows[0], STANDING_FACTOR, rtol=0.10)
    np.testing.assert_allclose(rows[1], TRUE_FACTOR, rtol=0.10)
    pooled, _ = fit_step_scales(mix, gt, "ece", samples=200)
    test, test_gt, test_speeds = _two_speeds(1000, seed=12)
    cal = Calibration(tuple(pooled), T, 0.3, speed_edges=(0.5,), bin_scales=tuple(map(tuple, rows)))
    binned = [scale_prediction(p, f) for p, f in zip(test, cal.factors(test_speeds))]
    one = [scale_prediction(p, pooled) for p in test]
    e_binned, e_pooled = ece(binned, list(test_gt), samples=300), ece(one, list(test_gt), samples=300)
    assert e_binned < 0.03 and e_pooled > 0.05, (e_binned, e_pooled)
    # a bin with too few samples falls back to the pooled factors
    few, few_counts = fit_binned_scales(mix, gt, np.r_[speeds[:-50], np.full(50, 30.0)], (0.5, 20.0), "ece",
                                        samples=200, pooled=pooled)
    assert few_counts == [1500, 1450, 50] and np.array_equal(few[2], pooled)


def test_speed_bin_records_round_trip_and_bad_ones():
    rows = (tuple(STANDING_FACTOR), tuple(TRUE_FACTOR))
    cal = Calibration((1.0,) * T, T, 0.3, speed_edges=(0.5,), bin_scales=rows)
    again = Calibration.from_dict(json.loads(json.dumps(cal.to_dict())))
    assert again == cal
    np.testing.assert_array_equal(cal.factors([0.0, 0.49, 0.5, 12.0]),
                                  np.stack([STANDING_FACTOR, STANDING_FACTOR, TRUE_FACTOR, TRUE_FACTOR]))
    plain = Calibration(tuple(TRUE_FACTOR), T, 0.3)
    np.testing.assert_array_equal(plain.factors([0.0, 9.0]), np.stack([TRUE_FACTOR, TRUE_FACTOR]))
    with pytest.raises(ValueError, match="strictly increasing positive"):
        Calibration((1.0,) * T, T, 0.3, speed_edges=(5.0, 0.5), bin_scales=rows + rows[:1])
    with pytest.raises(ValueError, match="expected 2 rows of 10 positive"):
        Calibration((1.0,) * T, T, 0.3, speed_edges=(0.5,), bin_scales=rows[:1])
    with pytest.raises(ValueError, match="expected 1 rows"):
        Calibration((1.0,) * T, T, 0.3, bin_scales=rows[:1])
    knots = np.tile(np.linspace(-5.0, 0.0, 5), (T, 1))
    with pytest.raises(ValueError, match="per-step covariance scale only"):
        Calibration((1.0,) * T, T, 0.3, method=LEVELS, log_levels=knots, level=0.95, speed_edges=(0.5,),
                    bin_scales=rows)


def test_speed_bins_scale_each_agent_the_planner_sees_by_its_own_bins_factors(checkpoint, tmp_path):
    """The three agents of ``_observation`` move at 8, 1.2 and 5 m/s: with bin edges 2 and 6 m/s
    each gets a different row, for the learned predictor and for constant velocity alike."""
    rows = (tuple(STANDING_FACTOR * 40), tuple(TRUE_FACTOR), tuple(TRUE_FACTOR[::-1]))
    want = [rows[2], rows[0], rows[1]]  # agent speeds 8, 1.2, 5 -> bins 2, 0, 1
    cal = Calibration((1.0,) * T, T, 0.3, "ece", DEFAULT_MODE_RULE.to_dict(), speed_edges=(2.0, 6.0),
                      bin_scales=rows)
    path = tmp_path / "binned.pt"
    path.write_bytes(checkpoint.read_bytes())
    update_checkpoint(path, calibration=cal.to_dict())
    short = Horizon.named("short")
    raw = LearnedPredictor(path, "haicu").predict(_observation(), short)
    fitted = LearnedPredictor(path, "haicu", calibration="fitted", horizon=short).predict(_observation(), short)
    for a, b, f in zip(raw, fitted, want):
        np.testing.assert_array_equal(a.means, b.means)
        np.testing.assert_allclose(b.covs, a.covs * np.asarray(f)[None, :, None, None], rtol=1e-12)
    cv_file = tmp_path / "cv.json"
    cv_file.write_text(json.dumps({"short": Calibration((1.0,) * T, T, 0.3, "ece", {}, 0.02, speed_edges=(2.0, 6.0),
                                                         bin_scales=rows).to_dict()}))
    cv_raw = ConstantVelocityPredictor().predict(_observation(), short)
    cv_fit = ConstantVelocityPredictor(calibration="fitted", calibration_file=cv_file).predict(_observation(), short)
    for a, b, f in zip(cv_raw, cv_fit, want):
        np.testing.assert_allclose(b.covs, a.covs * np.asarray(f)[None, :, None, None], rtol=1e-12)


# ----------------------------------------------------------------------------- level map


def _level_map(preds, gt) -> Calibration:
    mix = MixtureArrays.from_predictions(preds)
    knots = fit_level_map(mixture_log_levels(mix, gt, samples=1000, seed=0))
    return Calibration(np.ones(T), T, 0.3, "ece", {}, method=LEVELS, log_levels=knots, level=0.95)


def _shape_miscalibrated(n: int, seed: int):
    """Single-Gaussian forecasts whose truth is a scale mixture (cov x 0.1 or x 10, even odds):
    too wide in the core, too narrow in the tail, which no single factor fixes."""
    rng = np.random.default_rng(seed)
    preds, gts = [], []
    for i in range(n):
        mean = np.cumsum(rng.normal(1.0, 0.3, size=(T, 2)), axis=0)
        cov = np.stack([np.diag([s, 0.6 * s]) for s in rng.uniform(0.3, 2.0, T)])
        k = np.where(rng.random(T) < 0.5, 0.1, 10.0)
        gts.append(np.stack([rng.multivariate_normal(mean[t], k[t] * cov[t]) for t in range(T)]))
        preds.append(GMMPrediction(f"s{i}", np.ones(1), mean[None], cov[None], 0.3))
    return preds, np.stack(gts)


def test_level_map_recovers_a_known_factor_at_every_level_and_calibrates_held_out_forecasts():
    preds, gt = _synthetic(1500, seed=1, two_modes=False)
    cal = _level_map(preds, gt)
    for p in (0.5, 0.9, 0.95):  # for a scale error the factor is the same at every chance level
        np.testing.assert_allclose(cal.scales_at(p), TRUE_FACTOR, rtol=0.10)
    test_preds, test_gt = _synthetic(800, seed=2, two_modes=False)
    mix = MixtureArrays.from_predictions(test_preds)
    log_levels = mixture_log_levels(mix, test_gt)
    from sumo_uasmpc.metrics.prediction import ece_from_levels

    assert ece_from_levels(np.exp(log_levels))[0] > 0.05
    assert ece_from_levels(cal.map_levels(log_levels))[0] < 0.03
    assert level_map_nll(mix, test_gt, cal, log_levels).mean() < step_nll(mix, test_gt, np.ones(T)).mean()


@pytest.mark.parametrize("two_modes", [False, True])
def test_level_map_fixes_a_miscalibration_of_shape_that_no_scale_fixes(two_modes):
    from sumo_uasmpc.metrics.prediction import ece_from_levels

    make = (lambda n, seed: _synthetic(n, seed, True)) if two_modes else _shape_miscalibrated
    preds, gt = make(1500, 1)
    if not two_modes:
        scales, _ = fit_step_scales(MixtureArrays.from_predictions(preds), gt, "ece", samples=200)
        test_preds, test_gt = make(800, 2)
        best_scale = ece([scale_prediction(p, scales) for p in test_preds], list(test_gt), samples=300)
        assert best_scale > 0.06, best_scale  # the shape is wrong: the best factors leave this much
    cal = _level_map(preds, gt)
    test_preds, test_gt = make(800, 2)
    mix = MixtureArrays.from_predictions(test_preds)
    log_levels = mixture_log_levels(mix, test_gt, samples=1000, seed=3)
    assert ece_from_levels(cal.map_levels(log_levels))[0] < 0.03


def test_log_levels_are_exact_for_one_gaussian_and_resolve_a_mixture_tail():
    single, gt1 = _synthetic(40, seed=4, two_modes=False)
    mix1 = MixtureArrays.from_predictions(single)
    gap = np.log(mixture_levels(mix1, gt1, np.ones(T))) - mixture_log_levels(mix1, gt1)
    assert np.all(gap >= 0) and np.all(gap <= ATOM_WIDTH)  # exact, then randomised within ATOM_WIDTH
    # an atom (ground truth exactly at the mean, level 1) is spread over its share of [0, 1]
    atom = [GMMPrediction(f"z{i}", np.ones(1), np.zeros((1, T, 2)), np.broadcast_to(np.eye(2), (1, T, 2, 2)), 0.3)
            for i in range(2000)]
    gt_atom = np.zeros((2000, T, 2))
    gt_atom[1000:] = np.random.default_rng(0).standard_normal((1000, T, 2)) * 2.0  # half far out, half at the mean
    mixa = MixtureArrays.from_predictions(atom)
    cal = Calibration(np.ones(T), T, 0.3, method=LEVELS, level=0.95,
                      log_levels=fit_level_map(mixture_log_levels(mixa, gt_atom, seed=1)))
    mapped = cal.map_levels(mixture_log_levels(mixa, gt_atom, seed=2))[:1000]
    assert 0.45 < mapped.min() and mapped.max() <= 1.0 and abs(np.median(mapped) - 0.75) < 0.03
    # two separated modes, points in the far tail of one of them: the analytic tail against a
    # 400,000-draw Monte Carlo level of the same points
    rng = np.random.default_rng(9)
    w = np.array([0.7, 0.3])
    means = np.zeros((2, T, 2))
    means[1, :, 1] = 30.0
    covs = np.broadcast_to(np.diag([2.0, 1.0]), (2, T, 2, 2)).copy()
    pred = GMMPrediction("m", w, means, covs, 0.3)
    r = np.sqrt(-2 * np.log(np.array([3e-3, 1e-3, 3e-4])))  # per-mode tail levels of the probes
    probes = [np.tile([np.sqrt(2.0) * ri * 0.8, -ri * 0.6], (T, 1)) for ri in r]
    mix = MixtureArrays.from_predictions([pred] * len(probes))
    fast = np.exp(mixture_log_levels(mix, np.stack(probes), samples=200, seed=0))[:, 0]
    z = rng.standard_normal((400_000, 2))
    comp = rng.random(400_000) < w[1]
    x = z * np.sqrt([2.0, 1.0]) + np.where(comp[:, None], [0.0, 30.0], [0.0, 0.0])

    def dens(pts):
        e0 = np.exp(-0.5 * (pts[..., 0] ** 2 / 2 + pts[..., 1] ** 2))
        e1 = np.exp(-0.5 * (pts[..., 0] ** 2 / 2 + (pts[..., 1] - 30.0) ** 2))
        return w[0] * e0 + w[1] * e1

    ref = np.array([(dens(x) < dens(pr[0])).mean() for pr in probes])
    np.testing.assert_allclose(fast, ref, rtol=0.15)


def test_level_map_density_integrates_to_one_and_records_round_trip():
    preds, gt = _synthetic(600, seed=6, two_modes=False)
    cal = _level_map(preds, gt)
    u = np.random.default_rng(0).random((200_000, T))  # raw levels are uniform under the raw forecast
    gain = np.exp(cal.log_density_gain(np.log(u)))
    np.testing.assert_allclose(gain.mean(0), 1.0, atol=0.02)  # E_p[g'(l(X))] = 1: a distribution
    again = Calibration.from_dict(json.loads(json.dumps(cal.to_dict())), "ck.pt")
    assert again == cal and again.method == LEVELS
    np.testing.assert_array_equal(again.scales_at(0.9), cal.scales_at(0.9))
    bad = cal.to_dict()
    bad["log_levels"][3][5] = bad["log_levels"][3][4]  # not strictly increasing
    with pytest.raises(ValueError, match="ck.pt: not a valid calibration record"):
        Calibration.from_dict(bad, "ck.pt")
    with pytest.raises(ValueError, match="chance level"):
        Calibration(np.ones(T), T, 0.3, method=LEVELS, log_levels=cal.log_levels)


# ----------------------------------------------------------------------------- mode rule


def test_mode_rule_keeps_the_smallest_covering_set_caps_and_drops_light_modes():
    w = np.array([[0.05, 0.6, 0.25, 0.1], [0.97, 0.01, 0.01, 0.01], [0.25, 0.25, 0.25, 0.25]])
    np.testing.assert_array_equal(ModeRule(mass=0.8).mask(w),
                                  [[False, True, True, False], [True, False, False, False], [True, True, True, True]])
    np.testing.assert_array_equal(ModeRule(max_modes=2).mask(w)[0], [False, True, True, False])
    np.testing.assert_array_equal(ModeRule(min_weight=0.2).mask(w)[1], [True, False, False, False])
    kept = ModeRule(max_modes=3, min_weight=0.08).apply(w)
    np.testing.assert_allclose(kept.sum(-1), 1.0)
    np.testing.assert_allclose(kept[0], np.array([0.0, 0.6, 0.25, 0.1]) / 0.95)
    assert ModeRule().keeps_all and (ModeRule().mask(w)).all()
    with pytest.raises(ValueError):
        ModeRule(mass=0.0)
    assert ModeRule.from_dict(DEFAULT_MODE_RULE.to_dict()) == DEFAULT_MODE_RULE
    for rule in (ModeRule(), DEFAULT_MODE_RULE, ModeRule(mass=0.9, max_modes=2)):
        assert ModeRule.parse(rule.label()) == rule
    with pytest.raises(ValueError, match="expected 'all'"):
        ModeRule.parse("top=3")


# ----------------------------------------------------------------------------- what the planner sees


def _observation() -> Observation:
    agents = []
    for i, (cls, speed) in enumerate((("car", 8.0), ("pedestrian", 1.2), ("truck", 5.0))):
        heading = 0.4 * i
        d = np.array([math.cos(heading), math.sin(heading)])
        hist = np.array([3.0 * i, -2.0 * i]) + speed * 0.1 * np.arange(21)[:, None] * d
        agents.append(AgentState(f"a{i}", hist[-1], speed * d, heading, speed, 4.5, 1.8, vclass=cls,
                                 class_probs=np.eye(len(CLASSES))[CLASSES.index(cls)], history=hist,
                                 history_valid=np.ones(21, bool)))
    return Observation(10.0, EgoState(np.array([2.0, -3.0]), np.array([6.0, 0.0]), 0.0, 6.0), tuple(agents))


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    torch.manual_seed(2)
    cfg = ModelConfig(future_steps=10, future_dt=0.3, class_input="probs", latent_k=8, dec_hidden=16)
    model = CVAE(cfg)
    with torch.no_grad():
        model.dec_out.weight.normal_(0, 0.3)
        model.dec_out.bias.normal_(0, 0.3)
    path = tmp_path_factory.mktemp("cal") / "haicu.pt"
    save_checkpoint(path, model, TrainConfig(model=cfg), {"nll": 0.0})
    return path


def test_fitted_calibration_scales_what_the_planner_sees_by_exactly_the_factors(checkpoint, tmp_path):
    path = tmp_path / "calibrated.pt"
    path.write_bytes(checkpoint.read_bytes())
    cal = Calibration(tuple(TRUE_FACTOR), T, 0.3, "ece", DEFAULT_MODE_RULE.to_dict())
    update_checkpoint(path, calibration=cal.to_dict())
    short = Horizon.named("short")
    raw = LearnedPredictor(path, "haicu").predict(_observation(), short)
    fitted = LearnedPredictor(path, "haicu", calibration="fitted", horizon=short).predict(_observation(), short)
    for a, b in zip(raw, fitted):
        assert a.num_modes <= DEFAULT_MODE_RULE.max_modes
        np.testing.assert_array_equal(a.weights, b.weights)
        np.testing.assert_array_equal(a.means, b.means)
        np.testing.assert_allclose(b.covs, a.covs * TRUE_FACTOR[None, :, None, None], rtol=1e-12)
    # through the closed loop's own factory
    from sumo_uasmpc.config import load_config
    from sumo_uasmpc.sim.loop import _make_predictor

    cfg = load_config(None, ["predictor.name=haicu", f"predictor.checkpoint={path}", "predictor.calibration=fitted"])
    loop_pred = _make_predictor(cfg, short)
    for a, b in zip(fitted, loop_pred.predict(_observation(), short)):
        np.testing.assert_array_equal(a.covs, b.covs)


def test_a_level_map_reaches_the_planner_as_the_factors_of_its_chance_level(checkpoint, tmp_path):
    preds, gt = _synthetic(600, seed=6, two_modes=False)
    knots = fit_level_map(mixture_log_levels(MixtureArrays.from_predictions(preds), gt))
    cal = Calibration(np.ones(T), T, 0.3, "ece", DEFAULT_MODE_RULE.to_dict(), method=LEVELS, log_levels=knots,
                      level=0.95)
    cal = Calibration(tuple(cal.scales_at(0.95)), T, 0.3, "ece", DEFAULT_MODE_RULE.to_dict(), method=LEVELS,
                      log_levels=knots, level=0.95)
    path = tmp_path / "levels.pt"
    path.write_bytes(checkpoint.read_bytes())
    update_checkpoint(path, calibration=cal.to_dict())
    short = Horizon.named("short")
    raw = LearnedPredictor(path, "haicu").predict(_observation(), short)
    s90 = cal.scales_at(0.9)
    assert not np.allclose(s90, cal.scales_at(0.95))
    from sumo_uasmpc.config import load_config
    from sumo_uasmpc.sim.loop import _make_predictor

    cfg = load_config(None, ["predictor.name=haicu", f"predictor.checkpoint={path}", "predictor.calibration=fitted",
                             "planner.p=0.9"])
    for a, b in zip(raw, _make_predictor(cfg, short).predict(_observation(), short)):
        np.testing.assert_array_equal(a.means, b.means)
        np.testing.assert_allclose(b.covs, a.covs * s90[None, :, None, None], rtol=1e-12)


def test_fitted_without_a_calibration_is_a_clear_error_naming_the_file(checkpoint, tmp_path, capsys):
    short = Horizon.named("short")
    with pytest.raises(ValueError, match=rf"{checkpoint.name}: has no fitted calibration"):
        LearnedPredictor(checkpoint, "haicu", calibration="fitted", horizon=short)
    other_rule = tmp_path / "other_rule.pt"
    other_rule.write_bytes(checkpoint.read_bytes())
    update_checkpoint(other_rule, calibration=Calibration((1.0,) * T, T, 0.3, "ece", ModeRule().to_dict()).to_dict())
    with pytest.raises(ValueError, match="other_rule.pt: its calibration was fitted with mode rule"):
        LearnedPredictor(other_rule, "haicu", calibration="fitted", horizon=short)
    # the run command: one line naming the file, exit status 2, before SUMO starts
    from sumo_uasmpc.cli import EXIT_BAD_INPUT, main

    code = main(["run", "--set", "predictor.name=haicu", "--set", f"predictor.checkpoint={checkpoint}",
                 "--set", "predictor.calibration=fitted", "--out", str(tmp_path / "run"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == EXIT_BAD_INPUT and len(err.splitlines()) == 1 and checkpoint.name in err, err
    assert not (tmp_path / "run").exists()
    # a corrupt checkpoint, too
    bad = tmp_path / "corrupt.pt"
    bad.write_bytes(b"not a checkpoint")
    code = main(["run", "--set", "predictor.name=haicu", "--set", f"predictor.checkpoint={bad}",
                 "--out", str(tmp_path / "run2"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == EXIT_BAD_INPUT and "corrupt.pt" in err and len(err.splitlines()) == 1, err


def test_constant_velocity_calibration_from_its_file(tmp_path):
    short, long = Horizon.named("short"), Horizon.named("long")
    path = tmp_path / "cv.json"
    cal = Calibration(tuple(TRUE_FACTOR), T, 0.3, "ece", {}, 0.02)
    path.write_text(json.dumps({"short": cal.to_dict()}))
    obs = _observation()
    raw = ConstantVelocityPredictor().predict(obs, short)
    fitted = ConstantVelocityPredictor(calibration="fitted", calibration_file=path, horizon=short).predict(obs, short)
    for a, b in zip(raw, fitted):
        np.testing.assert_allclose(b.covs, a.covs * TRUE_FACTOR[None, :, None, None], rtol=1e-12)
        np.testing.assert_array_equal(a.means, b.means)
    with pytest.raises(ValueError, match="cv.json: no constant-velocity calibration for 10 x 0.8 s"):
        ConstantVelocityPredictor(calibration="fitted", calibration_file=path, horizon=long)
    with pytest.raises(ValueError, match="fitted for sigma2 = 0.02"):
        ConstantVelocityPredictor(sigma2=0.05, calibration="fitted", calibration_file=path)
    with pytest.raises(ValueError, match="missing.json: no constant-velocity calibration file"):
        ConstantVelocityPredictor(calibration="fitted", calibration_file=tmp_path / "missing.json")


def test_shipped_constant_velocity_calibration_covers_both_horizons():
    for name in ("short", "long"):
        pred = ConstantVelocityPredictor(calibration="fitted", horizon=Horizon.named(name))
        scales = pred.scales_for(Horizon.named(name))
        assert scales.shape == (10,) and np.all(scales > 0)


def test_ece_by_alpha_is_lowest_at_the_factor_the_covariances_are_too_small_by():
    """Forecasts whose covariances are half the truth's at every step: scaling them by 2 makes
    them calibrated, so the ECE curve over alpha is lowest at 2 and is near 0 there (the
    single-mode levels are exact); the curve does not depend on the order of the alphas."""
    from sumo_uasmpc.prediction.evaluation import ece_by_alpha

    rng = np.random.default_rng(5)
    preds, gts = [], []
    for i in range(800):
        mean = np.cumsum(rng.normal(1.0, 0.2, size=(T, 2)), axis=0)
        a = rng.uniform(0.2, 1.5, size=T)
        true = np.stack([np.diag([s, 0.5 * s]) for s in a])  # (T, 2, 2)
        gts.append(np.stack([rng.multivariate_normal(mean[t], true[t]) for t in range(T)]))
        preds.append(GMMPrediction(f"a{i}", np.ones(1), mean[None], (true / 2.0)[None], 0.3))
    curve = ece_by_alpha(preds, gts, [0.5, 1.0, 2.0, 4.0])
    assert min(curve, key=curve.get) == 2.0 and curve[2.0] < 0.03
    assert curve[1.0] > 0.08 and curve[4.0] > 0.05
    assert ece_by_alpha(preds, gts, [4.0, 2.0]) == {4.0: curve[4.0], 2.0: curve[2.0]}
