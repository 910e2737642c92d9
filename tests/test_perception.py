"""The simulated perception model: structure, determinism, noise level, temporal correlation."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from sumo_uasmpc.sim.perception import CONFUSABILITY, CONFUSION_GROUPS, PerceptionModel
from sumo_uasmpc.types import CLASSES, AgentState, EgoState, Observation

IDX = {c: i for i, c in enumerate(CLASSES)}


def series(model: PerceptionModel, agent_id: str, cls: str, steps: int) -> np.ndarray:
    return np.array([model.probs(agent_id, cls, t) for t in range(steps)])


def lag1_autocorr(x: np.ndarray) -> float:
    x = x - x.mean()
    return float(x[1:] @ x[:-1] / (x @ x))


def test_noise_zero_is_exactly_one_hot():
    m = PerceptionModel(noise=0.0, seed=3)
    for t in range(5):
        for i, c in enumerate(CLASSES):
            np.testing.assert_array_equal(m.probs(f"v{i}", c, t), np.eye(len(CLASSES))[i])


def test_outputs_are_valid_distributions():
    m = PerceptionModel(noise=1.0, correlation=0.5, bias_scale=1.0, seed=1)
    ps = np.concatenate([series(m, f"a{c}", c, 50) for c in CLASSES])
    assert ps.shape == (50 * len(CLASSES), len(CLASSES))
    assert np.all(ps >= 0) and np.all(np.isfinite(ps))
    np.testing.assert_allclose(ps.sum(axis=1), 1.0, atol=1e-12)
    assert ps.max(axis=1).min() < 0.999  # actually noisy


def test_deterministic_per_seed_agent_and_steps():
    a = series(PerceptionModel(0.6, 0.9, seed=7), "veh.1", "truck", 30)
    b = series(PerceptionModel(0.6, 0.9, seed=7), "veh.1", "truck", 30)
    np.testing.assert_array_equal(a, b)
    c = series(PerceptionModel(0.6, 0.9, seed=8), "veh.1", "truck", 30)
    d = series(PerceptionModel(0.6, 0.9, seed=7), "veh.2", "truck", 30)
    assert not np.allclose(a, c) and not np.allclose(a, d)


def test_independent_of_other_agents_and_of_skipped_steps():
    ref = series(PerceptionModel(0.6, 0.9, seed=7), "veh.1", "car", 21)[20]
    m = PerceptionModel(0.6, 0.9, seed=7)
    m.probs("ped.3", "pedestrian", 0)  # another agent first
    m.probs("veh.1", "car", 4)
    np.testing.assert_allclose(m.probs("veh.1", "car", 20), ref, rtol=1e-9)
    np.testing.assert_array_equal(m.probs("veh.1", "car", 20), m.probs("veh.1", "car", 20))
    with pytest.raises(ValueError, match="before"):
        m.probs("veh.1", "car", 19)


def test_same_output_in_another_process_with_another_hash_seed():
    # Python's hash() of a str changes with PYTHONHASHSEED; the per-agent stream must not
    code = (
        "import json; from sumo_uasmpc.sim.perception import PerceptionModel;"
        "p = PerceptionModel(0.5, 0.9, seed=0).probs('veh.1', 'car', 3);"
        "print(json.dumps(p.tolist()))"
    )
    outs = {
        subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                       env={**os.environ, "PYTHONHASHSEED": h}).stdout
        for h in ("1", "2")
    }
    assert len(outs) == 1
    here = PerceptionModel(0.5, 0.9, seed=0).probs("veh.1", "car", 3)
    np.testing.assert_array_equal(np.array(json.loads(outs.pop())), here)


def test_higher_noise_lowers_the_true_class_probability():
    means = []
    for noise in (0.1, 0.4, 0.7, 1.0):
        m = PerceptionModel(noise=noise, correlation=0.5, seed=2)
        ps = [series(m, f"a{i}", CLASSES[i % 6], 40)[:, i % 6] for i in range(24)]
        means.append(np.mean(ps))
    assert means[0] > 0.99
    assert all(a > b for a, b in zip(means, means[1:]))
    assert means[-1] < 0.85


def test_true_class_is_usually_the_most_probable():
    m = PerceptionModel(noise=0.5, correlation=0.9, seed=4)
    correct = [series(m, f"a{i}", CLASSES[i % 6], 60).argmax(axis=1) == i % 6 for i in range(24)]
    assert 0.8 < np.mean(correct) < 1.0  # mostly right, not always


def test_temporal_correlation_follows_the_ar1_coefficient():
    corr = PerceptionModel(noise=0.8, correlation=0.9, bias_scale=0.0, seed=5)
    white = PerceptionModel(noise=0.8, correlation=0.0, bias_scale=0.0, seed=5)
    r_corr = lag1_autocorr(series(corr, "a", "car", 1500)[:, IDX["car"]])
    r_white = lag1_autocorr(series(white, "a", "car", 1500)[:, IDX["car"]])
    assert r_corr > 0.6
    assert abs(r_white) < 0.1


def test_confusions_stay_mostly_within_the_confusable_groups():
    m = PerceptionModel(noise=1.0, correlation=0.5, bias_scale=0.5, seed=6)
    group = {c: g for g in CONFUSION_GROUPS for c in g}
    wrong_in, wrong_out, mass_in, mass_out = 0, 0, 0.0, 0.0
    for i in range(36):
        cls = CLASSES[i % 6]
        ps = series(m, f"a{i}", cls, 40)
        same = np.array([group[c] is group[cls] for c in CLASSES])
        same[IDX[cls]] = False
        top = ps.argmax(axis=1)
        wrong = top != IDX[cls]
        wrong_in += int(np.sum(wrong & same[top]))
        wrong_out += int(np.sum(wrong & ~same[top]))
        mass_in += ps[:, same].sum()
        mass_out += ps[:, ~same & (np.arange(6) != IDX[cls])].sum()
    assert wrong_in > 20  # there are confusions at this noise level...
    assert wrong_out <= 0.05 * (wrong_in + wrong_out)  # ...almost all within the group
    assert mass_out < 0.1 * mass_in


def test_confusability_matrix_structure():
    a = CONFUSABILITY
    np.testing.assert_array_equal(np.diag(a), 1.0)
    car = a[IDX["car"]]
    assert car[IDX["truck"]] > car[IDX["bus"]] > car[IDX["pedestrian"]]
    assert a[IDX["bicycle"], IDX["motorcycle"]] > 10 * a[IDX["bicycle"], IDX["truck"]]


def test_parameters_are_validated():
    for kwargs in ({"noise": -0.1}, {"noise": 1.5}, {"correlation": 1.0}, {"bias_scale": -1.0}):
        with pytest.raises(ValueError):
            PerceptionModel(**kwargs)
    m = PerceptionModel()
    with pytest.raises(ValueError, match="true_class"):
        m.probs("a", "tank", 0)
    with pytest.raises(ValueError, match="step"):
        m.probs("a", "car", -1)
    with pytest.raises(ValueError, match="step"):
        m.probs("a", "car", 1.5)


def test_apply_replaces_class_probs_and_keeps_everything_else():
    ego = EgoState(position=np.zeros(2), velocity=np.array([5.0, 0.0]), heading=0.0, speed=5.0)
    agents = (
        AgentState("veh.1", np.array([10.0, 0.0]), np.zeros(2), 0.0, 0.0, 4.5, 1.8, vclass="bus"),
        AgentState("ped.1", np.array([5.0, 3.0]), np.zeros(2), 0.0, 0.0, 0.5, 0.5,
                   vclass="pedestrian", class_probs=np.eye(6)[5]),
    )
    obs = Observation(time=1.5, ego=ego, agents=agents)
    m = PerceptionModel(noise=0.7, seed=9)
    out = m.apply(obs, step=15)
    assert out is not obs and out.time == obs.time and out.ego is obs.ego
    ref = PerceptionModel(noise=0.7, seed=9)
    for a, b in zip(obs.agents, out.agents):
        assert b.agent_id == a.agent_id and b.vclass == a.vclass
        np.testing.assert_array_equal(b.position, a.position)
        np.testing.assert_allclose(b.class_probs, ref.probs(a.agent_id, a.vclass, 15))
    np.testing.assert_array_equal(obs.agents[0].class_probs, np.eye(6)[0])  # original kept
    np.testing.assert_array_equal(
        PerceptionModel(noise=0.0).apply(obs, 0).agents[0].class_probs, np.eye(6)[IDX["bus"]]
    )


def test_forget_and_reset_restart_an_agent():
    m = PerceptionModel(0.6, 0.9, seed=1)
    first = m.probs("a", "car", 0)
    m.probs("a", "car", 10)
    m.forget("a")
    np.testing.assert_array_equal(m.probs("a", "car", 0), first)
    m.reset()
    np.testing.assert_array_equal(m.probs("a", "car", 0), first)
