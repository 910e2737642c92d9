"""The 'trajectron' and 'haicu' Predictor adapters on hand-built Observations (real torch)."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from sumo_uasmpc.prediction.base import Predictor
from sumo_uasmpc.prediction.cvae import CVAE, ModelConfig
from sumo_uasmpc.prediction.learned import DEFAULT_MODE_RULE, LearnedPredictor, default_checkpoint, gmm_arrays
from sumo_uasmpc.prediction.modes import ModeRule
from sumo_uasmpc.prediction.registry import make_predictor
from sumo_uasmpc.prediction.training import TrainConfig, save_checkpoint
from sumo_uasmpc.types import CLASSES, AgentState, EgoState, GMMPrediction, Horizon, Observation

torch.set_num_threads(1)
SHORT = Horizon.named("short")


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> dict[str, Path]:
    """Untrained models with random (non-trivial) output layers, both variants, short horizon."""
    out = tmp_path_factory.mktemp("learned")
    paths = {}
    for name, mode in (("trajectron", "argmax"), ("haicu", "probs")):
        torch.manual_seed(3)
        cfg = ModelConfig(future_steps=10, future_dt=0.3, class_input=mode)
        model = CVAE(cfg)
        with torch.no_grad():
            model.dec_out.weight.normal_(0, 0.3)
            model.dec_out.bias.normal_(0, 0.3)
        paths[name] = out / f"{name}.pt"
        save_checkpoint(paths[name], model, TrainConfig(model=cfg), {"nll": 0.0})
    return paths


def _agent(aid: str, start, heading: float, speed: float, vclass: str, rows: int = 21,
           valid_rows: int | None = None, probs=None) -> AgentState:
    """An agent driving straight at ``speed`` along ``heading``; its history has ``rows`` rows
    at 0.1 s, the first ``rows - valid_rows`` of them not observed."""
    d = np.array([math.cos(heading), math.sin(heading)])
    hist = np.asarray(start, float) + speed * 0.1 * np.arange(rows)[:, None] * d
    valid = np.ones(rows, bool)
    if valid_rows is not None:
        valid[: rows - valid_rows] = False
    probs = np.eye(len(CLASSES))[CLASSES.index(vclass)] if probs is None else probs
    return AgentState(aid, hist[-1], speed * d, heading, speed, 4.5, 1.8, vclass=vclass,
                      class_probs=probs, history=hist, history_valid=valid)


def _observation(time: float = 10.0) -> Observation:
    agents = (
        _agent("car", (0.0, 0.0), 0.3, 8.0, "car"),
        _agent("ped", (5.0, 4.0), 2.0, 1.2, "pedestrian", valid_rows=6),
        _agent("truck", (-10.0, 3.0), -1.2, 5.0, "truck", rows=7),  # short history
        dataclasses.replace(_agent("bus", (12.0, -6.0), 1.0, 0.0, "bus"), history=None, history_valid=None),
    )
    ego = EgoState(np.array([2.0, -3.0]), np.array([6.0, 0.0]), 0.1, 6.0)  # near: a neighbour of all
    return Observation(time, ego, agents)


@pytest.mark.parametrize("name", ["trajectron", "haicu"])
def test_predictions_are_valid_gmms_for_a_hand_built_observation(checkpoints, name: str):
    pred = make_predictor(name, checkpoint=checkpoints[name])
    assert isinstance(pred, Predictor) and pred.name == name
    obs = _observation()
    out = pred.predict(obs, SHORT)
    assert [p.agent_id for p in out] == [a.agent_id for a in obs.agents]
    rule = DEFAULT_MODE_RULE
    for p, ag in zip(out, obs.agents):
        assert isinstance(p, GMMPrediction)  # its constructor checks SPD and normalisation
        assert 1 <= p.num_modes <= rule.max_modes and p.steps == SHORT.steps and p.dt == SHORT.dt
        assert np.all(np.diff(p.weights) <= 0)  # most likely first
        assert np.linalg.eigvalsh(p.covs).min() > 0
        assert np.isclose(p.weights.sum(), 1.0)
        # world frame: forecasts start near the agent, not near the world origin
        assert np.linalg.norm(p.means[:, 0] - ag.position, axis=-1).max() < 10.0
    assert pred.predict(Observation(10.1, obs.ego, ()), SHORT) == ()


def test_world_frame_transform_is_equivariant(checkpoints):
    """Rotating and translating the whole scene rotates and translates the forecasts."""
    obs = _observation()
    ang, shift = 0.7, np.array([30.0, -12.0])
    r = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])

    def move(a: AgentState) -> AgentState:
        hist = None if a.history is None else a.history @ r.T + shift
        return dataclasses.replace(a, position=r @ a.position + shift, velocity=r @ a.velocity,
                                   heading=a.heading + ang, history=hist)

    ego = dataclasses.replace(obs.ego, position=r @ obs.ego.position + shift, heading=obs.ego.heading + ang)
    moved = dataclasses.replace(obs, ego=ego, agents=tuple(move(a) for a in obs.agents))
    p1 = LearnedPredictor(checkpoints["haicu"], "haicu").predict(obs, SHORT)
    p2 = LearnedPredictor(checkpoints["haicu"], "haicu").predict(moved, SHORT)
    for a, b in zip(p1, p2):
        np.testing.assert_allclose(b.weights, a.weights, atol=1e-5)
        np.testing.assert_allclose(b.means, a.means @ r.T + shift, atol=1e-3)
        np.testing.assert_allclose(b.covs, r @ a.covs @ r.T, atol=1e-4, rtol=1e-4)


def test_haicu_reads_the_class_probability_history(checkpoints):
    """The predictor buffers class probabilities: an agent perceived for the last second with
    another vector gets another forecast, even with the same current vector. Trajectron-style
    reads only the most likely class: a vector with the same argmax changes nothing for it."""
    eye = np.eye(len(CLASSES))
    sure_car = eye[0]
    unsure_car = 0.55 * eye[0] + 0.45 * eye[1]  # still a car by argmax
    truck = eye[1]
    results = {}
    for name in ("trajectron", "haicu"):
        for label, earlier in (("car", sure_car), ("unsure", unsure_car), ("truck", truck)):
            pred = LearnedPredictor(checkpoints[name], name, mode_rule=ModeRule())
            for k in range(11):  # 1 s of steps: earlier vector, then the current one
                obs = _observation(9.0 + 0.1 * k)
                probs = sure_car if k == 10 else earlier
                agents = (dataclasses.replace(obs.agents[0], class_probs=probs),) + obs.agents[1:]
                out = pred.predict(dataclasses.replace(obs, agents=agents), SHORT)
            results[name, label] = out[0].means
    assert np.allclose(results["trajectron", "car"], results["trajectron", "unsure"])
    assert not np.allclose(results["trajectron", "car"], results["trajectron", "truck"], atol=1e-4)
    assert not np.allclose(results["haicu", "car"], results["haicu", "unsure"], atol=1e-4)


def test_decoding_only_the_kept_modes_gives_exactly_their_full_decoding(checkpoints):
    from sumo_uasmpc.prediction.features import ObservationBuffer, features_from_observation

    obs = _observation()
    pred = LearnedPredictor(checkpoints["haicu"], "haicu")
    ck = pred.checkpoint_for(SHORT)
    buffer = ObservationBuffer()
    buffer.update(obs)
    batch = features_from_observation(obs, buffer, ck.feature_config, 0.3, 10)
    w_all, idx_all, m_all, c_all = gmm_arrays(ck.model, batch)
    w, idx, m, c = gmm_arrays(ck.model, batch, top=3)
    assert idx.shape == (len(batch), 3) and np.array_equal(w, w_all)
    for i in range(len(batch)):
        assert np.all(np.diff(w[i, idx[i]]) <= 0)
        np.testing.assert_allclose(m[i], m_all[i, idx[i]], atol=1e-5)
        np.testing.assert_allclose(c[i], c_all[i, idx[i]], rtol=1e-5, atol=1e-7)


def test_mismatches_and_missing_files_give_clear_errors(checkpoints, tmp_path: Path):
    pred = LearnedPredictor(checkpoints["trajectron"], "trajectron")
    with pytest.raises(ValueError, match=r"10 steps at 0\.3 s.*10 steps at 0\.8 s"):
        pred.predict(_observation(), Horizon.named("long"))
    with pytest.raises(ValueError, match="trajectron-style checkpoint, not haicu"):
        make_predictor("haicu", checkpoint=checkpoints["trajectron"])
    with pytest.raises(FileNotFoundError, match="nothing_here.pt"):
        make_predictor("haicu", checkpoint=tmp_path / "nothing_here.pt")
    with pytest.raises(ValueError, match="accepted arguments"):
        make_predictor("trajectron", checkpont=checkpoints["trajectron"])
    # defaults are per horizon and named after the predictor
    assert default_checkpoint("haicu", Horizon.named("long")).name == "haicu_long.pt"
    with pytest.raises(ValueError, match="no default"):
        default_checkpoint("haicu", Horizon(0.5, 4))


def test_registry_import_does_not_import_torch():
    code = "import sys, sumo_uasmpc.prediction.registry as r; assert 'torch' not in sys.modules; print(sorted(r.PREDICTORS))"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert "haicu" in res.stdout and "trajectron" in res.stdout


def test_predict_batch_matches_predict(checkpoints):
    """The evaluation path (dataset batches) gives the same forecasts as the closed-loop path."""
    from sumo_uasmpc.prediction.features import ObservationBuffer, features_from_observation

    obs = _observation()
    pred = LearnedPredictor(checkpoints["haicu"], "haicu")
    online = pred.predict(obs, SHORT)
    buffer = ObservationBuffer()
    buffer.update(obs)
    batch = features_from_observation(obs, buffer, pred.checkpoint_for(SHORT).feature_config, 0.3, 10)
    offline = pred.predict_batch(batch, [a.agent_id for a in obs.agents])
    for a, b in zip(online, offline):
        assert a.agent_id == b.agent_id
        np.testing.assert_allclose(a.means, b.means)
        np.testing.assert_allclose(a.covs, b.covs)
    with pytest.raises(ValueError, match="0.8 s"):
        pred.predict_batch(dataclasses.replace(batch, future_dt=0.8))


# ----------------------------------------------------------------------------- committed checkpoints

COMMITTED = ("trajectron_short", "trajectron_long", "haicu_short", "haicu_long")


@pytest.mark.parametrize("name", COMMITTED)
def test_committed_checkpoint_is_small_and_documents_its_training(name):
    from sumo_uasmpc.prediction.learned import DEFAULT_CHECKPOINT_DIR
    from sumo_uasmpc.prediction.training import load_checkpoint

    path = DEFAULT_CHECKPOINT_DIR / f"{name}.pt"
    assert path.is_file() and path.stat().st_size < 1_000_000
    ck = load_checkpoint(path)
    variant, hname = name.split("_")
    assert ck.model_config.class_input == {"trajectron": "argmax", "haicu": "probs"}[variant]
    h = Horizon.named(hname)
    assert (ck.model_config.future_steps, ck.model_config.future_dt) == (h.steps, h.dt)
    assert math.isfinite(ck.val_metrics["nll"]) and ck.val_metrics["count"] > 1000
    record = torch.load(path, weights_only=True)["training"]
    assert record["predictor"] == variant and record["horizon"] == hname
    assert record["stopped_by"] in ("patience", "max_iterations") and record["train_samples"] >= 100_000
    first = record  # a fine-tuned checkpoint keeps the record it started from, back to the first training
    while "init_training" in first:
        first = first["init_training"]
    assert first["stopped_by"] in ("patience", "max_iterations") and first["train_samples"] >= 100_000
    history = first["history"]
    assert min(h["val_nll"] for h in history) < first["initial_val_nll"] - 1.0  # training helped a lot
    if "init_training" in record:  # and the fine-tuning helped too, from where it started
        assert ck.val_metrics["nll"] < record["initial_val_nll"] and ck.train_config["init"]
    # the same stopping rule for both variants of a horizon
    other = DEFAULT_CHECKPOINT_DIR / f"{'haicu' if variant == 'trajectron' else 'trajectron'}_{hname}.pt"
    rule = ("max_iterations", "eval_every", "patience", "min_delta", "batch_size")
    assert {k: ck.train_config[k] for k in rule} == {k: load_checkpoint(other).train_config[k] for k in rule}
    # and a fitted calibration under the predictors' mode rule
    assert ck.calibration is not None and ModeRule.from_dict(ck.calibration["mode_rule"]) == DEFAULT_MODE_RULE


@pytest.fixture(scope="module")
def held_out(tmp_path_factory) -> dict:
    """A small test split simulated here: two standard-suite scenarios with their own seeds,
    which the dataset (seeds 1000+) never used; perception as in the closed loop."""
    from sumo_uasmpc.datasets.recording import DatasetConfig, Source, build_source
    from sumo_uasmpc.prediction.evaluation import complete_futures
    from sumo_uasmpc.prediction.features import TrajectoryBatch

    out = tmp_path_factory.mktemp("held_out")
    cfg = DatasetConfig(duration=90.0, warmup=10.0, sample_every=1.0)
    sources = [Source("four_way_signalized:left", 110, "high"), Source("arterial:straight", 137, "high")]
    for src in sources:
        build_source(src, out, cfg)
    return {h: complete_futures(TrajectoryBatch.concat(
        [TrajectoryBatch.load_npz(out / "shards" / f"{s.name}.{h}.npz") for s in sources]), 2500, seed=0)
        for h in ("short", "long")}


def _nlls(batch) -> dict[str, np.ndarray]:
    from sumo_uasmpc.metrics.prediction import nll_batch
    from sumo_uasmpc.prediction.evaluation import constant_velocity_predictions, world_futures

    gts = list(world_futures(batch))
    out = {"constant_velocity": nll_batch(constant_velocity_predictions(batch), gts)}
    for name in ("trajectron", "haicu"):
        out[name] = nll_batch(LearnedPredictor(None, name).predict_batch(batch), gts)
    return out


@pytest.mark.sumo
@pytest.mark.parametrize("hname", ["short", "long"])
def test_paper_ordering_on_held_out_traffic(held_out, hname):
    """At 8 s HAICU-style NLL < Trajectron-style NLL (class probabilities are informative); at
    both horizons the constant-velocity NLL is far worse than both, on the committed checkpoints.
    At 3 s the retrained T++-style model, which gets the argmax class, matches HAICU-style
    (held-out: T++ better by 0.07 ± 0.03 nats; test split: HAICU better by 0.01): no ordering
    is asserted there (docs/learned_predictors.md)."""
    batch = held_out[hname]
    assert len(batch) > 500
    assert len(np.unique(batch.node_class)) >= 5  # pedestrians, bicycles and vehicles
    nll = _nlls(batch)
    diff = nll["trajectron"] - nll["haicu"]  # paired over the same samples
    se = diff.std(ddof=1) / math.sqrt(len(diff))
    if hname == "long":
        assert diff.mean() > 2 * se, (nll["trajectron"].mean(), nll["haicu"].mean(), se)
    # "far worse": > 1.5 nats per step above the worse learned model (a likelihood ratio > 4.5
    # at every step on average), and significant sample by sample
    for name in ("trajectron", "haicu"):
        d = nll["constant_velocity"] - nll[name]
        assert d.mean() > 1.5 and d.mean() > 5 * d.std(ddof=1) / math.sqrt(len(d)), (name, d.mean())


@pytest.mark.sumo
@pytest.mark.parametrize("name", ["trajectron", "haicu"])
def test_learned_predictor_drives_the_closed_loop(name, tmp_path, tmp_path_factory, monkeypatch):
    """run_episode with the committed checkpoint on a default scenario: no error, valid plans."""
    import pandas as pd

    from sumo_uasmpc.config import load_config
    from sumo_uasmpc.sim.loop import run_episode

    monkeypatch.setenv("SUMO_UASMPC_CACHE", str(tmp_path_factory.getbasetemp() / "cache"))
    cfg = load_config(None, [f"predictor.name={name}", "scenario.time_limit=8", "logging.progress=false"])
    result = run_episode(cfg, tmp_path / "run")
    assert result.termination == "time_limit", result.termination
    steps = result.steps.iloc[:-1]  # the last row is the final state
    assert len(steps) >= 70 and steps["n_agents"].max() >= 1
    assert np.isfinite(steps[["ux", "uy", "predict_ms", "plan_ms"]].to_numpy()).all()
    # the solver converges (a plan that keeps out, or the least-violation plan the default
    # closed loop then replaces by braking) on > 90 % of the steps
    assert steps["solver_status"].isin(["solved", "violation"]).mean() > 0.9
    assert result.summary["at_fault_collisions"] == 0
    preds = pd.read_parquet(tmp_path / "run" / "predictions.parquet")
    assert len(preds) > 0 and preds["modes"].between(1, DEFAULT_MODE_RULE.max_modes).all()  # the mode rule's
