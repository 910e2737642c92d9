"""The constant-velocity baseline predictor and the predictor registry."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from sumo_uasmpc.prediction.base import Predictor
from sumo_uasmpc.prediction.constant_velocity import ConstantVelocityPredictor, gaussian_entropy_2d
from sumo_uasmpc.prediction.registry import PREDICTORS, make_predictor, register_predictor
from sumo_uasmpc.types import AgentState, EgoState, Horizon, Observation

#: ln(2 pi e 0.02): the paper's "approx -1.07" for sigma^2 = 0.02.
EXACT_ENTROPY = -1.0741459390


def agent(agent_id: str, pos, vel) -> AgentState:
    return AgentState(agent_id, np.array(pos, float), np.array(vel, float), heading=0.0,
                      speed=float(np.hypot(*vel)), length=4.5, width=1.8)


def obs_with(*agents: AgentState) -> Observation:
    ego = EgoState(position=np.zeros(2), velocity=np.array([5.0, 0.0]), heading=0.0, speed=5.0)
    return Observation(time=12.3, ego=ego, agents=agents)


def test_satisfies_the_predictor_protocol():
    p = ConstantVelocityPredictor()
    assert isinstance(p, Predictor)
    assert p.name == "constant_velocity" and p.sigma2 == 0.02


@pytest.mark.parametrize("horizon", [Horizon.named("short"), Horizon.named("long"), Horizon(0.1, 3)])
def test_shapes_and_order(horizon):
    agents = (agent("b", [1, 2], [3, 0]), agent("a", [-4, 0], [0, -1]), agent("c", [0, 0], [0, 0]))
    preds = ConstantVelocityPredictor().predict(obs_with(*agents), horizon)
    assert [p.agent_id for p in preds] == ["b", "a", "c"]
    for p in preds:
        assert p.weights.shape == (1,) and p.weights[0] == 1.0
        assert p.means.shape == (1, horizon.steps, 2)
        assert p.covs.shape == (1, horizon.steps, 2, 2)
        assert p.dt == horizon.dt


def test_no_agents_gives_no_predictions():
    assert ConstantVelocityPredictor().predict(obs_with(), Horizon.named("short")) == ()


def test_means_extrapolate_on_a_straight_line():
    h = Horizon.named("long")  # 0.8 s steps
    preds = ConstantVelocityPredictor().predict(obs_with(agent("x", [10, -2], [3, 4])), h)
    k = np.arange(1, 11)[:, None]
    np.testing.assert_allclose(preds[0].means[0], [10, -2] + np.array([3, 4]) * 0.8 * k)
    np.testing.assert_allclose(preds[0].means[0, 0], [12.4, 1.2])  # first step is dt ahead, not 0
    np.testing.assert_allclose(preds[0].means[0, -1], [34.0, 30.0])
    steps = np.diff(np.vstack([[10, -2], preds[0].means[0]]), axis=0)
    np.testing.assert_allclose(np.linalg.norm(steps, axis=1), 5.0 * 0.8)  # constant speed


@pytest.mark.parametrize("sigma2", [0.02, 0.5])
def test_covariance_is_sigma2_identity_at_every_step(sigma2):
    h = Horizon.named("short")
    preds = ConstantVelocityPredictor(sigma2).predict(obs_with(agent("x", [0, 0], [9, 1])), h)
    np.testing.assert_array_equal(preds[0].covs, np.broadcast_to(sigma2 * np.eye(2), (1, 10, 2, 2)))


def test_entropy_is_the_paper_constant():
    p = ConstantVelocityPredictor()
    assert p.entropy == pytest.approx(EXACT_ENTROPY, abs=1e-9)
    assert round(p.entropy, 2) == -1.07
    preds = p.predict(obs_with(agent("x", [0, 0], [9, 1])), Horizon.named("long"))
    np.testing.assert_allclose(gaussian_entropy_2d(preds[0].covs), EXACT_ENTROPY, atol=1e-9)
    assert multivariate_normal(np.zeros(2), preds[0].covs[0, 3]).entropy() == pytest.approx(EXACT_ENTROPY)
    assert ConstantVelocityPredictor(0.5).entropy == pytest.approx(math.log(math.pi * math.e))


def test_predict_ego():
    ego = EgoState(position=np.array([1.0, 1.0]), velocity=np.array([0.0, 2.0]), heading=math.pi / 2, speed=2.0)
    p = ConstantVelocityPredictor().predict_ego(ego, Horizon(0.5, 4))
    assert p.agent_id == "ego"
    np.testing.assert_allclose(p.means[0], [[1, 2], [1, 3], [1, 4], [1, 5]])


@pytest.mark.parametrize("sigma2", [0.0, -0.02, math.nan, math.inf])
def test_sigma2_is_validated(sigma2):
    with pytest.raises(ValueError, match="sigma2"):
        ConstantVelocityPredictor(sigma2)


def test_registry_builds_by_name():
    assert "constant_velocity" in PREDICTORS
    p = make_predictor("constant_velocity", sigma2=0.1)
    assert isinstance(p, ConstantVelocityPredictor) and p.sigma2 == 0.1
    assert make_predictor("constant_velocity").sigma2 == 0.02


def test_registry_rejects_unknown_names_listing_the_known_ones():
    with pytest.raises(ValueError, match=r"unknown predictor 'trajectorn'.*constant_velocity"):
        make_predictor("trajectorn")


def test_registry_rejects_unknown_arguments():
    with pytest.raises(ValueError, match=r"'constant_velocity'.*sigma_2.*accepted arguments: sigma2"):
        make_predictor("constant_velocity", sigma_2=0.1)
    with pytest.raises(ValueError, match="sigma2"):  # the constructor's own validation
        make_predictor("constant_velocity", sigma2=-1.0)


def test_register_predictor():
    register_predictor("cv_wide", lambda: ConstantVelocityPredictor(1.0))
    try:
        assert make_predictor("cv_wide").sigma2 == 1.0
        with pytest.raises(ValueError, match="already registered"):
            register_predictor("cv_wide", ConstantVelocityPredictor)
        register_predictor("cv_wide", ConstantVelocityPredictor, overwrite=True)
        assert make_predictor("cv_wide").sigma2 == 0.02
    finally:
        PREDICTORS.pop("cv_wide", None)
    assert "cv_wide" not in PREDICTORS
