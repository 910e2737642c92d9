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


@pytest.mark.parametrize("gap, ok", [(0.0, True), (5e-8, True), (1.5e-9, True), (1e-6, False), (-1e-6, False)])
def test_symmetry_is_checked_as_allclose_would(gap, ok):
    """Off-diagonal entries 0.5 and 0.5 + gap: accepted exactly when np.allclose(S, S') holds
    (atol 1e-9, rtol 1e-7), the rule the check had before it was written for speed."""
    cov = np.array([[1.0, 0.5], [0.5 + gap, 1.0]])
    assert np.allclose(cov, cov.T, atol=1e-9, rtol=1e-7) == ok
    covs = np.tile(cov, (2, 3, 1, 1))
    if ok:
        _gmm(covs=covs)
    else:
        with pytest.raises(ValueError, match="symmetric"):
            _gmm(covs=covs)


def test_batch_equals_the_constructor_and_keeps_the_chosen_modes():
    rng = np.random.default_rng(3)
    b, k, t = 4, 3, 5
    w = rng.dirichlet(np.ones(k), size=b)
    means = rng.normal(size=(b, k, t, 2))
    l = rng.normal(size=(b, k, t, 2, 2))
    covs = l @ np.swapaxes(l, -1, -2) + 0.1 * np.eye(2)
    keep = np.array([[1, 1, 1], [1, 0, 1], [0, 1, 0], [1, 1, 0]], bool)
    got = GMMPrediction.batch([f"a{i}" for i in range(b)], w, means, covs, 0.3, keep)
    for i, g in enumerate(got):
        sel = np.flatnonzero(keep[i])
        ref = GMMPrediction(f"a{i}", w[i, sel] / w[i, sel].sum(), means[i, sel], covs[i, sel], 0.3)
        assert (g.agent_id, g.dt) == (ref.agent_id, ref.dt)
        for name in ("weights", "means", "covs"):
            np.testing.assert_array_equal(getattr(g, name), getattr(ref, name))
            assert not getattr(g, name).flags.writeable
    full = GMMPrediction.batch(["x"] * b, w, means, covs, 0.3)
    assert [g.num_modes for g in full] == [k] * b


@pytest.mark.parametrize("over, needle", [
    ({"covs": np.tile(np.array([[1.0, 2.0], [2.0, 1.0]]), (2, 2, 3, 1, 1))}, "positive definite"),
    ({"covs": np.tile(np.array([[1.0, 0.5], [0.0, 1.0]]), (2, 2, 3, 1, 1))}, "symmetric"),
    ({"means": np.full((2, 2, 3, 2), np.inf)}, "non-finite"),
    ({"weights": np.array([[0.5, 0.5], [1.5, -0.5]])}, "non-negative"),
    ({"keep": np.array([[True, False], [False, False]])}, "kept mode"),
])
def test_batch_rejects_what_the_constructor_rejects(over, needle):
    args = dict(agent_ids=["a", "b"], weights=np.full((2, 2), 0.5), means=np.zeros((2, 2, 3, 2)),
                covs=np.tile(np.eye(2), (2, 2, 3, 1, 1)), dt=0.3)
    args.update(over)
    with pytest.raises(ValueError, match=needle):
        GMMPrediction.batch(**args)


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


def test_with_class_probs_checks_the_new_probabilities_and_keeps_the_rest():
    hist = np.array([[0.0, 0.0], [1.0, 0.0]])
    a = AgentState("a", hist[-1], np.array([10.0, 0.0]), 0.0, 10.0, 4.5, 1.8, "car", history=hist)
    probs = np.array([0.5, 0.5, 0.0, 0.0, 0.0, 0.0])
    b = a.with_class_probs(probs)
    np.testing.assert_array_equal(b.class_probs, probs)
    assert not b.class_probs.flags.writeable and b.class_probs is not probs
    np.testing.assert_array_equal(a.class_probs, np.eye(6)[0])  # the original is unchanged
    for name in ("agent_id", "position", "velocity", "heading", "speed", "length", "width", "vclass",
                 "history", "history_valid"):
        assert np.array_equal(getattr(b, name), getattr(a, name)), name
    for bad, needle in ((np.array([0.6, 0.6, 0, 0, 0, 0.0]), "sum to 1"), (np.array([1.5, -0.5, 0, 0, 0, 0.0]), "non-negative"),
                        (np.full(6, np.nan), "non-finite"), (np.ones(5) / 5, "shape")):
        with pytest.raises(ValueError, match=needle):
            a.with_class_probs(bad)


def test_agent_state_batch_equals_the_constructor_and_checks_as_it_does():
    """``AgentState.batch`` (the bridge's per-step path) builds the same agents as the
    constructor, read-only, and rejects what the constructor rejects, naming the batch."""
    rng = np.random.default_rng(0)
    b, h = 4, 6
    ids = [f"v{i}" for i in range(b)]
    pos, vel = rng.normal(size=(b, 2)) * 20, rng.normal(size=(b, 2)) * 5
    head, speed = rng.uniform(-3, 3, b), rng.uniform(0, 15, b)
    length, width = rng.uniform(0.5, 12, b), rng.uniform(0.5, 2.5, b)
    classes = ["car", "bus", "pedestrian", "bicycle"]
    probs = np.eye(6)[[0, 2, 5, 4]]
    hist = rng.normal(size=(b, h, 2))
    valid = rng.uniform(size=(b, h)) > 0.3
    got = AgentState.batch(ids, pos, vel, head, speed, length, width, classes, probs, hist, valid)
    for i, a in enumerate(got):
        want = AgentState(ids[i], pos[i], vel[i], float(head[i]), float(speed[i]), float(length[i]), float(width[i]),
                          classes[i], probs[i], hist[i], valid[i])
        for name in ("agent_id", "position", "velocity", "heading", "speed", "length", "width", "vclass",
                     "class_probs", "history", "history_valid"):
            assert np.array_equal(getattr(a, name), getattr(want, name)), name
        for name in ("position", "velocity", "class_probs", "history", "history_valid"):
            assert not getattr(a, name).flags.writeable, name
    assert all(a.history is None for a in AgentState.batch(ids, pos, vel, head, speed, length, width, classes, probs))
    args = dict(agent_ids=ids, positions=pos, velocities=vel, headings=head, speeds=speed, lengths=length,
                widths=width, vclasses=classes, class_probs=probs, histories=hist, history_valid=valid)
    nan_pos = pos.copy()
    nan_pos[2, 1] = np.nan
    bad_probs = probs.copy()
    bad_probs[1] = 0.5
    for change, needle in ((dict(positions=nan_pos), "positions: contains non-finite"),
                           (dict(class_probs=bad_probs), "class_probs must be non-negative and sum to 1"),
                           (dict(lengths=np.r_[length[:3], 0.0]), "lengths and widths must be > 0"),
                           (dict(vclasses=["car", "tank", "car", "car"]), "vclasses"),
                           (dict(speeds=speed[:3]), "speeds: expected shape"),
                           (dict(history_valid=valid[:, :3]), "history_valid: expected shape")):
        with pytest.raises(ValueError, match=f"AgentState.batch.{needle}"):
            AgentState.batch(**{**args, **change})
