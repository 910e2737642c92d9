"""The CVAE predictors' features, dynamics, model, training and checkpoints (real torch).

Synthetic data: agents drive straight at the same speeds during their 2 s history whatever
their class, then behave by class (cars accelerate, buses brake, trucks turn right,
motorcycles turn left, ...). The history alone cannot tell which future comes; the perceived
class can. When the class vectors are ambiguous (``make_scene(ambiguous=True)``: the most likely
class is wrong for half of the agents) the vector says more than its argmax, so the
HAICU-style model (probabilities) must beat the Trajectron++-style one (argmax), which must
beat a class-blind one.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from sumo_uasmpc.sim.perception import PerceptionModel
from sumo_uasmpc.prediction.cvae import CVAE, LOG_P_MAX, ModelConfig, batch_to_tensors
from sumo_uasmpc.prediction.features import (
    EGO_ID,
    ObservationBuffer,
    FeatureConfig,
    SceneTracks,
    TrajectoryBatch,
    features_from_observation,
    finite_difference,
    samples_from_tracks,
    tracks_from_observations,
)
from sumo_uasmpc.metrics.prediction import nll_batch
from sumo_uasmpc.prediction.learned import gmm_predictions
from sumo_uasmpc.prediction.training import (
    TrainConfig,
    ema_update,
    evaluate,
    load_checkpoint,
    save_checkpoint,
    train,
)
from sumo_uasmpc.types import CLASSES, AgentState, EgoState, Observation

torch.set_num_threads(1)

#: Per class: (acceleration [m/s^2], yaw rate [rad/s]) after the current step.
BEHAVIOUR = {
    "car": (2.0, 0.0), "truck": (0.0, -0.4), "bus": (-2.0, 0.0),
    "motorcycle": (0.0, 0.4), "bicycle": (-1.5, 0.3), "pedestrian": (-1.0, -0.5),
}
HIST = 20  # current step index of a synthetic scene (2 s of 0.1 s history before it)


def make_scene(seed: int, n_agents: int = 4, future: int = 30, noise: float = 0.3,
               late_agent: bool = False, ambiguous: bool = False) -> SceneTracks:
    """One synthetic scene at 0.1 s: ``HIST + 1 + future`` steps, agents within 30 m.
    ``late_agent``: agent 0 appears only 0.5 s before the current step. ``ambiguous``: instead
    of the ``PerceptionModel``, each agent's vector splits p ~ U(0.1, 0.9) on its class and the
    rest on one other class, so that the argmax is wrong for half of the agents while the
    vector still names both candidates and how likely each is."""
    rng = np.random.default_rng(seed)
    perception = PerceptionModel(noise=noise, seed=seed)
    steps = HIST + 1 + future
    cls = rng.integers(0, len(CLASSES), n_agents)
    pos = np.zeros((n_agents, steps, 2))
    head = np.zeros((n_agents, steps))
    probs = np.zeros((n_agents, steps, len(CLASSES)))
    for i in range(n_agents):
        p_true, other = rng.uniform(0.1, 0.9), (cls[i] + rng.integers(1, len(CLASSES))) % len(CLASSES)
        p, th, v = rng.uniform(-15, 15, 2), rng.uniform(-math.pi, math.pi), rng.uniform(3.0, 7.0)
        acc, om = BEHAVIOUR[CLASSES[cls[i]]]
        acc, om = acc + rng.normal(0, 0.2), om + rng.normal(0, 0.03)
        for k in range(steps):
            pos[i, k], head[i, k] = p, th
            if k >= HIST:
                v, th = max(v + 0.1 * acc, 0.5), th + 0.1 * om
            p = p + 0.1 * v * np.array([math.cos(th), math.sin(th)])
            if ambiguous:
                probs[i, k, cls[i]], probs[i, k, other] = p_true, 1.0 - p_true
            else:
                probs[i, k] = perception.probs(f"a{i}", CLASSES[cls[i]], k)
        pos[i] += rng.normal(0, 0.01, (steps, 2))
    present = np.ones((n_agents, steps), bool)
    if late_agent:
        present[0, : HIST - 5] = False
    return SceneTracks(tuple(f"a{i}" for i in range(n_agents)), pos, head, present, probs, cls, 0.1)


def make_data(seeds, future_dt: float = 0.3, steps: int = 10, ambiguous: bool = False) -> TrajectoryBatch:
    return TrajectoryBatch.concat(
        [samples_from_tracks(make_scene(s, ambiguous=ambiguous), future_dt, steps, steps=[HIST]) for s in seeds]
    )


def observations_from_tracks(tracks: SceneTracks, history_rows: int = 21) -> list[Observation]:
    """What a bridge would report at every step: each present agent with its last
    ``history_rows`` positions (invalid before it was first seen); the ego drives along +x."""
    out = []
    for k in range(tracks.steps):
        ego = EgoState(np.array([-5.0 + 0.5 * k, 2.0]), np.array([5.0, 0.0]), 0.0, 5.0)
        agents = []
        for i in np.flatnonzero(tracks.present[:, k]):
            rows = k - np.arange(history_rows - 1, -1, -1)
            ok = rows >= 0
            rc = np.maximum(rows, 0)
            agents.append(AgentState(
                tracks.agent_ids[i], tracks.positions[i, k], np.zeros(2), tracks.headings[i, k], 5.0,
                4.5, 1.8, vclass=CLASSES[tracks.classes[i]], class_probs=tracks.class_probs[i, k],
                history=tracks.positions[i, rc], history_valid=ok & tracks.present[i, rc],
            ))
        out.append(Observation(0.1 * k, ego, tuple(agents)))
    return out


# ----------------------------------------------------------------------------- features


def test_finite_difference_is_masked_gradient():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(11, 2))
    valid = np.ones(11, bool)
    assert np.allclose(finite_difference(x, valid, 0.2), np.gradient(x, 0.2, axis=0))
    valid[:3] = False  # leading gap: one-sided at the first valid step, zeros before it
    d = finite_difference(x, valid, 0.2)
    assert np.all(d[:3] == 0)
    assert np.allclose(d[3], (x[4] - x[3]) / 0.2)
    assert np.allclose(d[5], (x[6] - x[4]) / 0.4)


def test_online_features_equal_offline_features():
    cfg = FeatureConfig()
    tracks = make_scene(7, n_agents=6, late_agent=True)
    tracks = dataclasses.replace(tracks, positions=tracks.positions.copy())
    tracks.positions[5] += 100.0  # one agent far away: nobody's neighbour
    obs_seq = observations_from_tracks(tracks)
    logged = tracks_from_observations(obs_seq)  # the ego becomes a neighbour-only track
    assert logged.agent_ids[0] == EGO_ID and not logged.node[0] and logged.node[1:].all()
    buffer = ObservationBuffer()
    for s, obs in enumerate(obs_seq):
        buffer.update(obs)
        if s not in (5, HIST, HIST + 10):  # partly before the history window is full, then full
            continue
        online = features_from_observation(obs, buffer, cfg, 0.3, 10)
        # offline samples come in track order (the late agent was logged last)
        online = online.select(np.argsort([logged.agent_ids.index(ag.agent_id) for ag in obs.agents]))
        offline = samples_from_tracks(logged, 0.3, 10, cfg, steps=[s], min_future=0)
        assert len(online) == len(offline) == len(obs.agents)
        for name in ("node_hist", "node_probs", "node_valid", "nbr_hist", "nbr_probs", "nbr_valid",
                     "origin", "heading", "node_class"):
            np.testing.assert_allclose(getattr(online, name), getattr(offline, name), atol=1e-6, err_msg=name)
    # the features carry information: late agent's early steps invalid, far agent has no neighbours
    late, far, near = 5, 4, [0, 1, 2, 3, 5]  # sample rows: a1..a5 in track order, then the late a0
    assert not offline.node_valid[late, 0] and offline.node_valid[late, -1]
    assert not offline.nbr_valid[far].any() and offline.nbr_valid[near, 0, -1].all()
    # the ego is a neighbour (a "car" with a full, moving history) of the agents near it
    ego_slots = (offline.nbr_probs[:, :, -1, 0] == 1.0) & offline.nbr_valid[:, :, 0]
    assert ego_slots.any()
    dist = np.linalg.norm(offline.nbr_hist[:, :, -1, :2], axis=-1)  # neighbours nearest first
    for i in near:
        d = dist[i][offline.nbr_valid[i, :, -1]]
        assert np.all(np.diff(d) >= 0) and np.all(d <= 30.0)
    # agent frame: current position is the origin, heading along +x
    assert np.allclose(offline.node_hist[:, -1, :2], 0)
    moving = offline.node_hist[near, -1]
    assert np.all(moving[:, 2] > 2.0) and np.allclose(moving[:, 3], 0, atol=0.3)


def test_tracks_round_trip_through_observations_and_npz(tmp_path: Path):
    tracks = make_scene(3)
    back = tracks_from_observations(observations_from_tracks(tracks), include_ego=False)
    assert back.agent_ids == tracks.agent_ids
    np.testing.assert_allclose(back.positions, tracks.positions)
    np.testing.assert_array_equal(back.classes, tracks.classes)
    batch = samples_from_tracks(tracks, 0.8, 10, steps=[HIST])
    assert batch.future_valid[:, :3].all() and not batch.future_valid[:, 4:].any()  # 3 s of tracks
    batch.save_npz(tmp_path / "b.npz")
    loaded = TrajectoryBatch.load_npz(tmp_path / "b.npz")
    for name in TrajectoryBatch.ARRAYS:
        np.testing.assert_array_equal(getattr(loaded, name), getattr(batch, name))
    assert (loaded.hist_dt, loaded.future_dt) == (0.2, 0.8)
    (tmp_path / "bad.npz").write_bytes(b"nope")
    with pytest.raises(ValueError, match="bad.npz"):
        TrajectoryBatch.load_npz(tmp_path / "bad.npz")


# ----------------------------------------------------------------------------- model


def _random_model(class_input: str, future_dt: float = 0.3, seed: int = 0) -> CVAE:
    torch.manual_seed(seed)
    model = CVAE(ModelConfig(future_steps=10, future_dt=future_dt, class_input=class_input, latent_k=6))
    with torch.no_grad():  # leave the constant-velocity initialisation of the output layer
        model.dec_out.weight.normal_(0, 0.3)
        model.dec_out.bias.normal_(0, 0.3)
    return model.eval()


@pytest.mark.parametrize("class_input", ["argmax", "probs"])
def test_model_outputs_shapes_spd_and_normalised_weights(class_input: str):
    data = make_data(range(10))
    model = _random_model(class_input)
    w, means, covs = model.predict(batch_to_tensors(data))
    b, k = len(data), model.cfg.latent_k
    assert w.shape == (b, k) and means.shape == (b, k, 10, 2) and covs.shape == (b, k, 10, 2, 2)
    assert torch.allclose(w.sum(-1), torch.ones(b), atol=1e-6)
    assert torch.allclose(covs, covs.transpose(-1, -2))
    eig = torch.linalg.eigvalsh(covs.double())
    assert eig.min() >= 0.9 * model.cfg.cov_floor
    assert torch.isfinite(means).all()
    si = np.isin(data.node_probs[:, -1].argmax(-1), [CLASSES.index("bicycle"), CLASSES.index("pedestrian")])
    assert si.any() and (~si).any()  # both dynamics were exercised


def test_trajectron_sees_the_most_likely_class_and_haicu_the_probabilities():
    """Changing the probabilities but not their argmax changes only the HAICU-style forecast;
    changing the argmax (history steps only, the dynamics choice kept) changes both; the
    class-blind model sees neither."""
    data = make_data(range(5))
    probs = data.node_probs.copy()
    top = probs.argmax(-1)
    same_argmax = np.where(np.eye(len(CLASSES), dtype=bool)[top], probs * 0.0 + 0.9, 0.1 / (len(CLASSES) - 1))
    same_argmax = np.where(data.node_valid[..., None], same_argmax, 0.0).astype(np.float32)
    flipped = probs[:, :, ::-1].copy()
    flipped[:, -1] = probs[:, -1]  # keep the current argmax: the dynamics and limits stay
    for mode, sees_argmax, sees_probs in (("none", False, False), ("argmax", True, False), ("probs", True, True)):
        model = _random_model(mode)
        base = model.predict(batch_to_tensors(data))
        for changed, expect in ((same_argmax, sees_probs), (flipped, sees_argmax)):
            t = batch_to_tensors(dataclasses.replace(data, node_probs=changed))
            out = model.predict(t)
            assert (not torch.allclose(base[1], out[1], atol=1e-6)) == expect, (mode, expect)


# ----------------------------------------------------------------------------- training


SMALL = {"latent_k": 6, "node_hidden": 16, "edge_hidden": 16, "future_hidden": 8, "p_hidden": 16, "dec_hidden": 32}


def _train_config(data, mode: str, **changes) -> TrainConfig:
    """A short training run (the Trajectron++ schedules compressed to a few hundred iterations)."""
    base = dict(batch_size=64, lr=5e-3, kl_max=100.0, kl_crossover=60, kl_divisor=15, clip_crossover=40,
                clip_divisor=8, max_iterations=900, eval_every=50, patience=6, seed=1)
    return TrainConfig(model=ModelConfig.for_data(data, mode, **SMALL), **{**base, **changes})


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """The three class inputs trained by the same rule on the same synthetic data, with
    ambiguous class vectors."""
    train_data = make_data(range(250), ambiguous=True)
    val_data = make_data(range(1000, 1080), ambiguous=True)
    out = tmp_path_factory.mktemp("ckpt")
    results = {name: train(_train_config(train_data, mode), train_data, val_data, out / f"{name}.pt", progress=False)
               for name, mode in (("blind", "none"), ("trajectron", "argmax"), ("haicu", "probs"))}
    return results, val_data


def test_short_training_lowers_validation_nll(trained):
    results, _ = trained
    for name, res in results.items():
        assert res["best_val"] < res["initial_val"]["nll"] - 0.5, name
        assert Path(res["checkpoint"]).is_file()
        assert res["samples_per_second"] > 0 and res["history"][-1]["iteration"] == res["iterations"]


def test_class_information_orders_the_variants(trained):
    """Probabilities > argmax > nothing when the class decides the behaviour and the detector errs."""
    results, _ = trained
    best = {k: v["best_val"] for k, v in results.items()}
    # training is seeded, but its floats follow the CPU's kernels: the argmax gain over the
    # class-blind model was above 0.8 nats on earlier machines and 0.76 on an AMD EPYC without
    # AVX-512 (HAICU's over argmax 0.73 there), so the bounds are the effect's order, not one
    # machine's value
    assert best["haicu"] < best["trajectron"] - 0.05 and best["trajectron"] < best["blind"] - 0.5, best


def test_early_stopping_ends_training_after_patience_validations(tmp_path: Path):
    data = make_data(range(30))
    res = train(_train_config(data, "argmax", lr=1e-9, min_lr=1e-9, max_iterations=10_000, eval_every=5,
                              patience=3), data, data, tmp_path / "s.pt", progress=False)
    # a learning rate of 1e-9 cannot gain min_delta: the first validation is the best, 3 more stop it
    assert res["stopped_by"] == "patience" and res["iterations"] == 4 * 5 and len(res["history"]) == 4
    assert res["best_iteration"] == 5


def test_checkpoint_round_trip_gives_identical_outputs(trained, tmp_path: Path):
    results, val_data = trained
    ck = load_checkpoint(results["haicu"]["checkpoint"])
    assert ck.model_config.class_input == "probs" and ck.val_metrics["nll"] == pytest.approx(results["haicu"]["best_val"])
    assert ck.train_config["max_iterations"] == 900 and ck.calibration is None
    t = batch_to_tensors(val_data.select(slice(0, 20)))
    save_checkpoint(tmp_path / "again.pt", ck.model, TrainConfig(model=ck.model_config), {})
    again = load_checkpoint(tmp_path / "again.pt")
    for a, b in zip(ck.model.predict(t), again.model.predict(t)):
        assert torch.equal(a, b)


def test_bad_checkpoints_give_clear_errors(trained, tmp_path: Path):
    results, _ = trained
    good = Path(results["trajectron"]["checkpoint"])
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_checkpoint(tmp_path / "missing.pt")
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(good.read_bytes()[:300])
    with pytest.raises(ValueError, match="corrupt.pt"):
        load_checkpoint(corrupt)
    data = torch.load(good, weights_only=True)
    for label, change in (
        ("schema", lambda d: d.update(schema_hash="0" * 16)),
        ("version", lambda d: d.update(format_version=99)),
        ("shapes", lambda d: d["model_config"].update(node_hidden=24)),
        ("keys", lambda d: d["state_dict"].pop("dec_out.bias")),
    ):
        bad = {**data, "model_config": dict(data["model_config"]), "state_dict": dict(data["state_dict"])}
        change(bad)
        path = tmp_path / f"{label}.pt"
        torch.save(bad, path)
        with pytest.raises(ValueError, match=f"{label}.pt"):
            load_checkpoint(path)


def test_train_rejects_data_of_another_horizon(tmp_path: Path):
    data = make_data(range(3))
    cfg = TrainConfig(model=dataclasses.replace(ModelConfig.for_data(data, "argmax"), future_dt=0.8), max_iterations=1)
    with pytest.raises(ValueError, match="future_dt"):
        train(cfg, data, data, tmp_path / "x.pt", progress=False)


def test_validation_nll_is_the_metrics_nll_in_the_world_frame(trained):
    """The training-time NLL (agent frame, torch) equals metrics.prediction.nll of the
    world-frame GMMPredictions the predictor returns."""
    results, val_data = trained
    ck = load_checkpoint(results["haicu"]["checkpoint"])
    part = val_data.select(slice(0, 40))
    assert part.future_valid.all()
    preds = gmm_predictions(ck.model, part, [f"s{i}" for i in range(len(part))])
    c, s = np.cos(part.heading)[:, None], np.sin(part.heading)[:, None]
    fx, fy = part.future[..., 0], part.future[..., 1]
    gts = np.stack([c * fx - s * fy, s * fx + c * fy], -1) + part.origin[:, None]
    _, terms = ck.model.losses(batch_to_tensors(part), 1.0)
    np.testing.assert_allclose(nll_batch(preds, list(gts)), terms["nll"].numpy(), atol=2e-3)
    assert evaluate(ck.model, part)["nll"] == pytest.approx(float(terms["nll"].mean()), abs=1e-5)


def test_training_is_seeded(tmp_path: Path):
    data = make_data(range(4))
    cfg = _train_config(data, "probs", batch_size=8, max_iterations=6, eval_every=3, seed=5)

    def history(res):  # without the wall-clock column
        return [{k: v for k, v in row.items() if k != "seconds"} for row in res["history"]]

    runs = [train(cfg, data, data, tmp_path / f"{i}.pt", progress=False) for i in range(2)]
    assert history(runs[0]) == history(runs[1])
    sd = [torch.load(tmp_path / f"{i}.pt", weights_only=True)["state_dict"] for i in range(2)]
    assert all(torch.equal(sd[0][k], sd[1][k]) for k in sd[0])
    other = train(dataclasses.replace(cfg, seed=6), data, data, tmp_path / "o.pt", progress=False)
    assert history(other) != history(runs[0])


def test_buffer_class_probs_repeat_the_latest_record_before_a_gap():
    """Recorded every step, the buffer returns each step's vector; with a gap (the predictor
    not called), the latest record before the time, else the earliest one after it."""
    from sumo_uasmpc.types import AgentState, EgoState, Observation

    def obs_at(t: float, p: np.ndarray) -> Observation:
        ag = AgentState("a", np.zeros(2), np.zeros(2), 0.0, 0.0, 4.5, 1.8, "car", p)
        return Observation(time=t, ego=EgoState(np.zeros(2), np.zeros(2), 0.0, 0.0), agents=(ag,))

    vec = lambda i: np.eye(len(CLASSES))[i % len(CLASSES)]  # noqa: E731
    buffer = ObservationBuffer()
    for k in (0, 1, 2, 5, 6):  # steps 3 and 4 never recorded
        buffer.update(obs_at(0.1 * k, vec(k)))
    every = buffer.class_probs("a", np.array([0.0, 0.1, 0.2]))
    np.testing.assert_array_equal(every, np.stack([vec(0), vec(1), vec(2)]))
    gaps = buffer.class_probs("a", np.array([-0.2, 0.3, 0.4, 0.5, 0.6]))
    np.testing.assert_array_equal(gaps, np.stack([vec(0), vec(2), vec(2), vec(5), vec(6)]))


def test_ema_update_is_the_exponential_average_with_its_warm_up():
    average, model = _random_model("probs", seed=0), _random_model("probs", seed=1)
    before = [p.detach().clone() for p in average.parameters()]
    current = [p.detach().clone() for p in model.parameters()]
    assert ema_update(average, model, 0.999, iteration=0) == pytest.approx(0.1)  # (1 + 0) / (10 + 0)
    for a, b0, w in zip(average.parameters(), before, current):
        assert torch.allclose(a, 0.1 * b0 + 0.9 * w, atol=1e-7)
    again = [p.detach().clone() for p in average.parameters()]
    assert ema_update(average, model, 0.99, iteration=10_000) == 0.99  # past the warm-up: the decay
    for a, b0, w in zip(average.parameters(), again, current):
        assert torch.allclose(a, 0.99 * b0 + 0.01 * w, atol=1e-7)


def test_training_with_a_weight_average_validates_and_keeps_the_average(tmp_path: Path):
    data = make_data(range(30))
    val = make_data(range(1000, 1010))
    plain = train(_train_config(data, "probs", max_iterations=40, eval_every=20), data, val, tmp_path / "p.pt",
                  progress=False)
    ema = train(_train_config(data, "probs", max_iterations=40, eval_every=20, ema_decay=0.95), data, val,
                tmp_path / "e.pt", progress=False)
    # the average does not change the optimisation (same seed): only what is scored and kept
    assert [r["train_loss"] for r in ema["history"]] == [r["train_loss"] for r in plain["history"]]
    assert [r["val_nll"] for r in ema["history"]] != [r["val_nll"] for r in plain["history"]]
    kept = load_checkpoint(tmp_path / "e.pt")
    assert evaluate(kept.model, val, 100.0)["nll"] == pytest.approx(ema["best_val"], abs=1e-5)
    assert kept.train_config["ema_decay"] == 0.95
    with pytest.raises(ValueError, match="ema_decay"):
        _train_config(data, "probs", ema_decay=0.5)


def test_fine_tuning_starts_from_the_checkpoint_and_may_change_only_the_floors_and_dropout(trained, tmp_path: Path):
    results, val_data = trained
    start = load_checkpoint(results["haicu"]["checkpoint"])
    data = make_data(range(30), ambiguous=True)
    lower = dataclasses.replace(start.model_config, cov_floor=start.model_config.cov_floor / 10,
                                control_sigma_min=start.model_config.control_sigma_min / 2)
    # the same weights with the lower floor: the initial validation is that model's, not a random one's
    reference = CVAE(lower)
    reference.load_state_dict(start.model.state_dict())
    cfg = _train_config(data, "probs", max_iterations=20, eval_every=10, init=str(results["haicu"]["checkpoint"]))
    res = train(dataclasses.replace(cfg, model=lower), data, val_data, tmp_path / "f.pt", progress=False)
    assert res["initial_val"]["nll"] == pytest.approx(evaluate(reference, val_data, 100.0)["nll"], abs=1e-9)
    assert res["initial_val"]["nll"] < results["haicu"]["initial_val"]["nll"] - 0.5  # trained, not random
    assert load_checkpoint(tmp_path / "f.pt").train_config["init"] == str(results["haicu"]["checkpoint"])
    # the other variant's checkpoint (another class input) cannot start this model: named in the error
    other = dataclasses.replace(cfg, init=str(results["trajectron"]["checkpoint"]), model=lower)
    with pytest.raises(ValueError, match=r"trajectron\.pt.*class_input"):
        train(other, data, val_data, tmp_path / "g.pt", progress=False)
    assert not (tmp_path / "g.pt").exists()


@torch.no_grad()
def test_the_log_likelihood_clamp_caps_each_step_and_leaves_the_validation_nll():
    """``log_p_max`` caps each step's log-likelihood: below it the loss is the same, above it a
    sharper forecast gains nothing (Trajectron++'s clamp), so the clamp must sit above the
    floor's largest density for the floor to be reachable."""
    model = _random_model("probs")
    t = batch_to_tensors(make_data(range(8)))
    loose, terms = model.losses(t, 1.0, log_p_max=1e6)
    tight, tight_terms = model.losses(t, 1.0, log_p_max=-1e6)
    assert torch.equal(terms["nll"], tight_terms["nll"])  # the validation NLL never clamps above
    steps = t["future_valid"].float().sum(-1)
    # at -1e6 every step is clamped: the reconstruction is -1e6 per valid step
    assert torch.allclose(tight_terms["recon"], -1e6 * steps)
    assert float(tight) > float(loose)
    # a clamp between the steps' log-likelihoods: the steps above it count as the clamp
    ll = terms["recon"]  # unclamped sums per sample (1e6 never binds)
    mid = float(ll.median() / steps.median())
    _, mid_terms = model.losses(t, 1.0, log_p_max=mid)
    assert torch.all(mid_terms["recon"] <= ll + 1e-9) and torch.all(mid_terms["recon"] <= mid * steps + 1e-9)
    assert float(model.losses(t, 1.0)[0]) == float(model.losses(t, 1.0, log_p_max=LOG_P_MAX)[0])
    assert LOG_P_MAX > -math.log(2 * math.pi * model.cfg.cov_floor)  # the default floor is reachable


def test_set_cov_floor_changes_every_covariance_by_the_floor_difference_and_drops_the_calibration(trained, tmp_path):
    from sumo_uasmpc.prediction.training import read_checkpoint_data, set_cov_floor, update_checkpoint

    results, val_data = trained
    path = tmp_path / "h.pt"
    path.write_bytes(Path(results["haicu"]["checkpoint"]).read_bytes())
    update_checkpoint(path, calibration={"method": "per-step covariance scale"})
    before = load_checkpoint(path)
    t = batch_to_tensors(val_data.select(slice(0, 16)))
    old = before.model_config.cov_floor
    assert set_cov_floor(path, 1e-5) == old
    after = load_checkpoint(path)
    assert after.model_config.cov_floor == 1e-5 and after.calibration is None
    assert read_checkpoint_data(path)["edits"] == [{"cov_floor": [old, 1e-5]}]
    (lw0, m0, c0), (lw1, m1, c1) = before.model.predict(t), after.model.predict(t)
    assert torch.equal(lw0, lw1) and torch.equal(m0, m1)
    assert torch.allclose(c0 - c1, (old - 1e-5) * torch.eye(2).expand_as(c0), rtol=0, atol=1e-6)  # float32
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="h.pt"):
            set_cov_floor(path, bad)
    assert load_checkpoint(path).model_config.cov_floor == 1e-5


@pytest.mark.parametrize("sigma_min", [1e-2, 1e-3])
def test_a_standing_cars_spread_is_the_control_noise_floors(sigma_min):
    """With every control at zero mean and the smallest noise, a standing car's forecast is the
    double integrator of independent per-step accelerations of sd ``control_sigma_min``: along
    its heading var(x_n) = sigma^2 dt^4 sum_{m<n} (m + 1/2)^2 (1.6 mm at 3 s for 1e-3, 16 mm
    for 0.01: the floor sets how sharp a stopped road user's forecast can be)."""
    data = make_data(range(3))
    hist = data.node_hist.copy()
    hist[:, -1, 2:4] = 0.0  # standing now
    data = dataclasses.replace(data, node_hist=hist)
    cfg = ModelConfig(future_steps=10, future_dt=0.3, class_input="argmax", latent_k=4, cov_floor=1e-12,
                      control_sigma_min=sigma_min)
    model = CVAE(cfg).eval()
    with torch.no_grad():  # omega = a = 0, both sigmas saturated at the floor, no correlation
        model.dec_out.weight.zero_()
        model.dec_out.bias.copy_(torch.tensor([0.0, 0.0, -40.0, -40.0, 0.0]))
    _, means, covs = model.predict(batch_to_tensors(data))
    cars = np.flatnonzero(data.node_probs[:, -1].argmax(-1) == CLASSES.index("car"))
    assert len(cars)
    n = np.arange(1, 11)
    expect = sigma_min ** 2 * 0.3 ** 4 * (n ** 3 / 3.0 - n / 12.0)  # sum_{m<n} (m + 1/2)^2
    for i in cars:
        phi = math.atan2(data.node_hist[i, -1, 6], data.node_hist[i, -1, 7])
        e = np.array([math.cos(phi), math.sin(phi)])
        c = covs[i].double().numpy()  # (K, T, 2, 2)
        along = np.einsum("i,ktij,j->kt", e, c, e)
        across = np.einsum("i,ktij,j->kt", np.array([-e[1], e[0]]), c, np.array([-e[1], e[0]]))
        assert np.allclose(along, expect, rtol=1e-3)
        assert np.all(across < 1e-3 * along + 1e-11)
        assert np.abs(means[i].double().numpy()).max() < 1e-6


def test_control_sigma_min_must_lie_below_every_class_bound():
    for bad in (0.0, -1e-3, 0.3):  # 0.3 is above the truck's and bus's yaw-rate noise bound, 0.25
        with pytest.raises(ValueError, match="control_sigma_min"):
            ModelConfig(future_steps=10, future_dt=0.3, control_sigma_min=bad)


def test_a_checkpoint_from_before_control_sigma_min_loads_with_the_bound_it_was_trained_with(trained, tmp_path):
    from sumo_uasmpc.prediction.dynamics import LEGACY_SIGMA_MIN
    from sumo_uasmpc.prediction.training import LEGACY_SCHEMAS, schema_hash

    results, val_data = trained
    data = torch.load(results["haicu"]["checkpoint"], weights_only=True)
    assert data["model_config"]["control_sigma_min"] == 1e-3 and data["schema_hash"] == schema_hash()
    old = {**data, "model_config": {k: v for k, v in data["model_config"].items() if k != "control_sigma_min"},
           "schema_hash": next(iter(LEGACY_SCHEMAS))}
    torch.save(old, tmp_path / "old.pt")
    ck = load_checkpoint(tmp_path / "old.pt")
    assert ck.model_config.control_sigma_min == LEGACY_SIGMA_MIN == 0.01
    # the same weights under the old bound: identical forecasts, and wider than under 1e-3
    same = CVAE(ModelConfig(**{**data["model_config"], "control_sigma_min": 0.01})).eval()
    same.load_state_dict(ck.model.state_dict())
    t = batch_to_tensors(val_data.select(slice(0, 20)))
    for a, b in zip(ck.model.predict(t), same.predict(t)):
        assert torch.equal(a, b)
    new = load_checkpoint(results["haicu"]["checkpoint"])
    assert ck.model.predict(t)[2].diagonal(dim1=-2, dim2=-1).sum() > new.model.predict(t)[2].diagonal(dim1=-2, dim2=-1).sum()
