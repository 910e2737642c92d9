"""The closed loop on real SUMO (libsumo), real IPOPT: episodes, files, faults."""

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from sumo_uasmpc.config import load_config
from sumo_uasmpc.sim.loop import run_episode

pytestmark = pytest.mark.sumo

REQUIRED_SUMMARY_KEYS = {
    "closed_loop_score", "ego_progress", "making_progress", "no_at_fault_collisions",
    "at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
    "speed_limit_compliance", "ego_is_comfortable", "ttc_within_bound", "min_ttc_s",
    "mean_abs_jerk", "solver_failures", "fallback_steps", "plan_time_ms_median",
    "plan_time_ms_p95", "steps", "sim_time_s", "real_time_factor",
}
STEP_COLUMNS = {
    "t", "x", "y", "heading", "speed", "accel", "jerk", "ux", "uy", "plan_ms", "solve_ms", "predict_ms",
    "solver_status", "solver_iterations", "fallback", "min_dist", "ttc", "collision",
}


def _net_config(net, routes, ego_edge: str, depart: float, time_limit: float):
    """A run config on a test network: the ego on one edge, the given route file, no logging extras."""
    return load_config(None, [
        "scenario.name=null", f"scenario.net={net}", f"scenario.routes=[{routes}]",
        f"scenario.ego_route=[{ego_edge}]", f"scenario.ego_depart={depart}", f"scenario.time_limit={time_limit}",
        "logging.progress=false", "logging.predictions=false",
    ])


@pytest.fixture(autouse=True)
def _private_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("SUMO_UASMPC_CACHE", str(tmp_path_factory.getbasetemp() / "cache"))


@pytest.mark.parametrize("scenario", ["four_way_priority", "four_way_signalized"])
def test_default_scenario_arrives_safely_and_writes_files(scenario, tmp_path):
    cfg = load_config(None, [f"scenario.name={scenario}", "logging.progress=false"])
    out = tmp_path / "run"
    result = run_episode(cfg, out)
    s = result.summary
    assert result.termination == "arrived", s
    assert s["at_fault_collisions"] == 0 and s["no_at_fault_collisions"] == 1.0
    assert s["ego_progress"] > 0.5
    assert REQUIRED_SUMMARY_KEYS <= set(s)
    for name in ("steps.parquet", "agents.parquet", "summary.json", "config.yaml",
                 "predictions.parquet", "plans.parquet"):
        assert (out / name).is_file(), name
    steps = pd.read_parquet(out / "steps.parquet")
    assert STEP_COLUMNS <= set(steps.columns)
    assert len(steps) == s["steps"]
    assert json.loads((out / "summary.json").read_text())["steps"] == s["steps"]
    # the solver's share of each step's planning time: positive, never more than the whole
    planned = steps.iloc[:-1]
    assert (planned["solve_ms"] > 0).all() and (planned["solve_ms"] <= planned["plan_ms"]).all()
    assert np.isnan(steps["solve_ms"].iloc[-1])  # the final state has no plan
    # the ego met traffic on the way (the scenario is not empty) and planned around it
    assert steps["n_agents"].max() >= 2
    # the logged per-step TTC is the series the summary's minimum comes from
    assert min(steps["ttc"].min(), 10.0) == pytest.approx(s["min_ttc_s"])


def test_sumo_error_mid_episode_is_recorded_and_the_next_episode_starts(tmp_path):
    import libsumo

    cfg = load_config(None, ["logging.progress=false", "scenario.time_limit=20"])

    def remove_ego(index: int, _t: float) -> None:
        if index == 15:
            libsumo.vehicle.remove("ego")

    result = run_episode(cfg, tmp_path / "broken", on_step=remove_ego)
    assert result.termination.startswith("error"), result.termination
    assert result.summary["steps"] >= 15
    assert (tmp_path / "broken" / "summary.json").is_file()
    # the same process runs the next episode cleanly
    again = run_episode(load_config(None, ["logging.progress=false", "scenario.time_limit=5"]))
    assert again.termination == "time_limit" and again.summary["steps"] > 0


def test_same_config_and_seed_give_the_same_episode():
    cfg = load_config(None, ["logging.progress=false", "scenario.time_limit=6",
                             "logging.predictions=false"])
    a = run_episode(cfg).steps
    b = run_episode(cfg).steps
    cols = ["t", "x", "y", "speed", "ux", "uy", "n_agents"]
    pd.testing.assert_frame_equal(a[cols], b[cols])


def test_ego_stops_before_a_stalled_car_and_a_follower_waits_behind(tmp_path):
    """A car stands still in the ego's lane (a stop of 1000 s); the ego stops behind it without
    contact, and a SUMO car following the ego stops behind the ego (background traffic reacts)."""
    from sumo_fixtures import straight_net, write_routes

    net = straight_net(tmp_path, length=400.0)
    routes = write_routes(
        tmp_path / "stalled.rou.xml",
        vtypes=[{"id": "car", "vClass": "passenger", "length": 4.5, "width": 1.8}],
        vehicles=[
            {"id": "stalled", "type": "car", "depart": 0, "departPos": 150, "route": ["AB"],
             "stop": {"lane": "AB_0", "endPos": 150, "duration": 1000}},
            {"id": "follower", "type": "car", "depart": 4, "departSpeed": "max", "route": ["AB"]},
        ],
    )
    cfg = _net_config(net, routes, "AB", depart=1, time_limit=30)
    result = run_episode(cfg)
    steps = result.steps
    assert result.termination == "time_limit", result.termination
    assert not steps["collision"].any() and result.summary["at_fault_collisions"] == 0
    final = steps.iloc[-1]
    # stopped behind the stalled car: its rear is at 150 - 4.5 = 145.5 m; ego centre 2.4 m behind its front
    assert final["speed"] < 0.1
    assert 145.5 - 8.0 < final["x"] + 2.4 < 145.5
    agents = result.agents
    last = agents[np.isclose(agents["t"], final["t"])].set_index("agent_id")
    # the follower came up behind the ego and waits there, without touching it
    assert last.loc["follower", "speed"] < 0.1
    assert last.loc["follower", "x"] < final["x"] - (4.8 + 4.5) / 2


def test_an_episode_goes_on_after_a_rear_end_contact_and_counts_it(tmp_path):
    """As in nuPlan, a collision does not end the episode: the ego waits behind a stalled car, a
    SUMO car behind it is made to ignore every safety rule and runs into it; the contact is
    recorded and classified (rear-ended while stopped: not at fault), the episode goes on to
    its time limit, and SUMO neither removes nor teleports either vehicle."""
    import libsumo
    from sumo_fixtures import straight_net, write_routes

    net = straight_net(tmp_path, length=400.0)
    routes = write_routes(
        tmp_path / "ram.rou.xml",
        vtypes=[{"id": "car", "vClass": "passenger", "length": 4.5, "width": 1.8}],
        vehicles=[
            {"id": "stalled", "type": "car", "depart": 0, "departPos": 150, "route": ["AB"],
             "stop": {"lane": "AB_0", "endPos": 150, "duration": 1000}},
            {"id": "rammer", "type": "car", "depart": 4, "departSpeed": "max", "route": ["AB"]},
        ],
    )
    cfg = _net_config(net, routes, "AB", depart=1, time_limit=40)

    def ram(index: int, _t: float) -> None:
        if index == 250:  # the ego has been standing behind the stalled car for a while
            libsumo.vehicle.setSpeedMode("rammer", 0)
            libsumo.vehicle.setSpeed("rammer", 8.0)

    result = run_episode(cfg, on_step=ram)
    s, steps, agents = result.summary, result.steps, result.agents
    assert result.termination == "time_limit"
    contact = np.flatnonzero(steps["collision"].to_numpy())
    assert len(contact) > 0 and contact[0] < len(steps) - 20  # the episode went on after it
    assert s["collisions"] >= 1 and s["at_fault_collisions"] == 0 and s["no_at_fault_collisions"] == 1.0
    assert s["sumo_teleports"] == 0
    after = agents[agents["t"] > steps["t"].iloc[contact[0]] + 1.0]
    assert "rammer" in set(after["agent_id"])  # still in the simulation, not removed


def test_traffic_crossing_past_the_route_end_does_not_brake_the_ego(tmp_path):
    """The ego's route ends where the minor road enters a priority junction; a car crosses the
    junction on the major road every 1.5 s. Past the route's end the reference runs straight on
    (the run-out) through the crossing traffic, which the episode never reaches: the ego arrives
    without braking for it (before ``rules.past_route_end`` it braked at -4.0 m/s^2)."""
    from sumo_fixtures import cross_net, write_routes

    net = cross_net(tmp_path, arm=150.0)
    routes = write_routes(
        tmp_path / "crossing.rou.xml",
        vtypes=[{"id": "car", "vClass": "passenger", "length": 4.5, "width": 1.8}],
        vehicles=[{"id": f"x{i}", "type": "car", "depart": 1.5 * i, "departSpeed": "max", "route": ["WC", "CE"]}
                  for i in range(30)],
    )
    cfg = _net_config(net, routes, "SC", depart=2, time_limit=40)
    result = run_episode(cfg)
    steps = result.steps
    assert result.termination == "arrived", result.termination
    assert (steps["n_agents"] > 0).any()  # the crossing cars were observed
    assert steps["accel"].min() > -0.5, steps["accel"].min()
    assert result.summary["ego_is_comfortable"] == 1.0


def test_a_lane_shift_tighter_than_the_car_stays_on_the_road(tmp_path):
    """SUMO's sumolib example network (a netconvert 0.13 grid, written by nobody here): where
    ``0/1_to_1/1`` widens to two lanes, the route's lane shifts 3.3 m sideways within 3 m (a
    kink SUMO's drivers follow exactly). Smoothed as other routes, the centreline asked for a
    3.2 m turning radius there, the car's is 4.25 m, and the ego's front corner left the road by
    0.5 m; the bounded-curvature centreline spreads the shift out and the ego stays on it."""
    import sumo

    from sumo_fixtures import write_routes

    net = Path(sumo.SUMO_HOME) / "tools" / "sumolib" / "scenario" / "scenarios" / "net.net.xml"
    if not net.is_file():
        pytest.skip("sumolib's example network is not in this SUMO wheel")
    routes = write_routes(tmp_path / "empty.rou.xml", vtypes=[], vehicles=[])
    cfg = load_config(None, [
        "scenario.name=null", f"scenario.net={net}", f"scenario.routes=[{routes}]",
        "scenario.ego_route=[0/1_to_1/1, 0/1_to_1/1.-100]", "scenario.ego_depart=0", "scenario.time_limit=60",
        "planner.horizon=long", "logging.progress=false", "logging.predictions=false",
    ])
    result = run_episode(cfg)
    s = result.summary
    assert result.termination == "arrived", result.termination
    assert s["drivable_area_compliance"] == 1.0 and s["ego_is_comfortable"] == 1.0, s
    assert s["max_route_offset_m"] < 1.0


def test_cars_on_a_bridge_over_the_route_are_not_neighbours(tmp_path):
    """A road crossing the ego's route with no junction (a bridge: the two edges cross in the
    plane, as in OSM imports without elevations; SUMO lets their vehicles pass through each
    other). Its edge is found as another level and its cars are never observed (without the
    rule up to 9 are, planned around and scored for contact); a road that shares a junction with
    the route is not another level."""
    from sumo_fixtures import plain_net, write_routes

    from sumo_uasmpc.sim.setup import grade_separated_edges, lane_polygons

    nodes = {"W": (-200.0, 0.0, "priority"), "E": (200.0, 0.0, "priority"),
             "S": (0.0, -200.0, "priority"), "N": (0.0, 200.0, "priority")}
    net = plain_net(tmp_path, "bridge", nodes, [("WE", "W", "E", 3, 1, 13.89), ("SN", "S", "N", 1, 1, 13.89)])
    routes = write_routes(
        tmp_path / "over.rou.xml",
        vtypes=[{"id": "car", "vClass": "passenger", "length": 4.5, "width": 1.8}],
        vehicles=[{"id": f"b{i}", "type": "car", "depart": 1.0 * i, "departSpeed": "max", "route": ["SN"]}
                  for i in range(40)],
    )
    lane = lambda e: (f"{e}_0", np.array([nodes[e[0]][:2], nodes[e[1]][:2]]), 3.2)  # noqa: E731
    polys = lane_polygons([lane("WE"), lane("SN")], np.array([nodes["W"][:2], nodes["E"][:2]]))
    assert grade_separated_edges(polys, ["WE_0"], [], {"WE": ("W", "E"), "SN": ("S", "N")}) == frozenset({"SN"})
    # a road that meets the route at a junction is at grade
    assert grade_separated_edges(polys, ["WE_0"], [], {"WE": ("W", "E"), "SN": ("S", "E")}) == frozenset()
    cfg = _net_config(net, routes, "WE", depart=1, time_limit=45)
    result = run_episode(cfg)
    steps = result.steps
    assert result.termination == "arrived", result.termination
    assert steps["n_agents"].max() == 0  # a car every second passed under the ego's road
    assert not steps["collision"].any() and result.summary["collisions"] == 0
    assert steps["accel"].min() > -0.5


def test_the_detector_runs_for_predictors_that_read_class_probabilities_only(monkeypatch):
    """Constant velocity never reads class probabilities, so the loop skips the simulated
    detector for it (its agents carry SUMO's one-hot class); a predictor that reads them (any
    predictor without ``uses_class_probs = False``) gets the detector's noisy vectors, and the
    forecasts, hence the episode, are the same either way for constant velocity."""
    from dataclasses import dataclass

    from sumo_uasmpc.prediction.constant_velocity import ConstantVelocityPredictor
    from sumo_uasmpc.prediction.registry import PREDICTORS, register_predictor
    from sumo_uasmpc.sim.perception import PerceptionModel

    seen = []  # the class probabilities the reading predictor was given

    @dataclass(frozen=True)
    class Reading(ConstantVelocityPredictor):  # constant velocity that says it reads the classes
        uses_class_probs = True

        def predict(self, obs, horizon):
            seen.extend(a.class_probs for a in obs.agents)
            return super().predict(obs, horizon)

    calls = []  # the steps the detector ran at
    apply = PerceptionModel.apply

    def counted(self, obs, step):
        calls.append(step)
        return apply(self, obs, step)

    monkeypatch.setattr(PerceptionModel, "apply", counted)
    base = ["logging.progress=false", "logging.predictions=false", "scenario.time_limit=12",
            "perception.noise=0.8"]
    register_predictor("cv_reading", lambda **kw: Reading(**kw))
    try:
        skipped = run_episode(load_config(None, base)).steps
        assert calls == []  # constant velocity: no detector
        detected = run_episode(load_config(None, base + ["predictor.name=cv_reading"])).steps
        assert len(calls) == len(detected)  # every observation, the final one too
    finally:
        PREDICTORS.pop("cv_reading", None)
    probs = np.array(seen)
    assert len(probs) > 20
    assert (probs.max(axis=1) < 1.0 - 1e-9).mean() > 0.9  # noisy vectors, not one-hot
    cols = ["t", "x", "y", "speed", "ux", "uy", "n_agents", "solver_status"]
    pd.testing.assert_frame_equal(skipped[cols], detected[cols])
