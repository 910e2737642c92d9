"""Frozen data types reject bad values before anything reaches the solver."""

import numpy as np
import pytest

from sumo_uasmpc.types import AgentState, GMMPrediction, Horizon, PlannerInput, ReferenceTrajectory, EgoState


def _gmm(**over):
    k, t = 2, 3
    args = dict(agent_id="a", weights=np.array([0.7, 0.3]), means=np.zeros((k, t, 2)),
                covs=np.tile(np.eye(2) * 0.1, (k, t, 1, 1)), dt=0.3)
    args.update(over)
    return GMMPrediction(**args)


def test_valid_prediction_is_read_only_and_sorted_top_modes():
    g = _gmm(weights=np.array([0.3, 0.7]))
    with pytest.raises(ValueError):
        g.means[0, 0, 0] = 1.0  # read-only arrays
    top = g.top_modes(1)
    assert top.num_modes == 1 and top.weights[0] == 1.0


@pytest.mark.parametrize("over, needle", [
    ({"means": np.full((2, 3, 2), np.nan)}, "non-finite"),
    ({"weights": np.array([0.5, 0.4])}, "sum to 1"),
    ({"weights": np.array([1.2, -0.2])}, "non-negative"),
    ({"covs": np.tile(np.array([[1.0, 2.0], [2.0, 1.0]]), (2, 3, 1, 1))}, "positive definite"),
    ({"covs": np.tile(np.array([[1.0, 0.5], [0.0, 1.0]]), (2, 3, 1, 1))}, "symmetric"),
    ({"covs": np.tile(np.eye(2), (2, 4, 1, 1))}, "shape"),
    ({"means": np.zeros((2, 3, 3))}, "shape"),
])
def test_bad_predictions_are_rejected_with_the_field(over, needle):
    with pytest.raises(ValueError, match=needle):
        _gmm(**over)


def test_agent_and_horizon_validation():
    with pytest.raises(ValueError, match="vclass"):
        AgentState("x", np.zeros(2), np.zeros(2), 0.0, 0.0, 4.0, 2.0, vclass="tank")
    with pytest.raises(ValueError, match="class_probs"):
        AgentState("x", np.zeros(2), np.zeros(2), 0.0, 0.0, 4.0, 2.0, class_probs=np.full(6, 0.5))
    with pytest.raises(ValueError, match="length and width"):
        AgentState("x", np.zeros(2), np.zeros(2), 0.0, 0.0, 0.0, 2.0)
    assert Horizon.named("long").duration == pytest.approx(8.0)
    with pytest.raises(ValueError, match="short"):
        Horizon.named("medium")


def test_planner_input_pairs_agents_with_their_predictions():
    ego = EgoState(np.zeros(2), np.zeros(2), 0.0, 0.0)
    ref = ReferenceTrajectory(np.zeros((4, 2)), np.zeros((3, 2)), 0.3, 10.0, 10.0)
    agent = AgentState("b", np.zeros(2), np.zeros(2), 0.0, 0.0, 4.0, 2.0)
    with pytest.raises(ValueError, match="given for agent"):
        PlannerInput(ego, (agent,), (_gmm(),), ref)
    with pytest.raises(ValueError, match="1 agents but 0"):
        PlannerInput(ego, (agent,), (), ref)
