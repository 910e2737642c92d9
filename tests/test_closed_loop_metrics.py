"""Closed-loop metrics on synthetic episode logs with known answers.

The road is straight along +x: route y = 0 from x = -50 to 550 m, drivable area
|y| <= 5 m. The ego and agents are 5 m x 2 m unless a test says otherwise.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
from shapely.geometry import box

from sumo_uasmpc.metrics import closed_loop as cl
from sumo_uasmpc.metrics.closed_loop import (
    CLOSED_LOOP_METRICS,
    EpisodeLog,
    at_fault_collisions,
    closed_loop_score,
    collision_events,
    comfort_metrics,
    comfort_series,
    compute_closed_loop_metrics,
    drivable_area_compliance,
    driving_direction_compliance,
    ego_is_comfortable,
    ego_progress,
    footprint,
    making_progress,
    mean_abs_jerk,
    min_ttc,
    no_at_fault_collisions,
    speed_limit_compliance,
    ttc_series,
    ttc_within_bound,
)
from sumo_uasmpc.metrics.geometry import project_onto_route

DT = 0.1
ROUTE = np.array([[-50.0, 0.0], [550.0, 0.0]])
DRIVABLE = box(-50.0, -5.0, 550.0, 5.0)


# --- builders ------------------------------------------------------------------------------


def ego_df(x, y=0.0, heading=0.0, speed=0.0, *, lane_id="e_0", speed_limit=20.0,
           length=5.0, width=2.0) -> pd.DataFrame:
    """Ego log from per-step arrays (scalars broadcast); t = 0, 0.1, 0.2, ... s."""
    x = np.atleast_1d(np.asarray(x, dtype=float))
    n = len(x)
    b = lambda v: np.broadcast_to(np.asarray(v), (n,)).copy()  # noqa: E731
    return pd.DataFrame({
        "t": np.arange(n) * DT, "x": x, "y": b(float(0) + np.asarray(y, float)),
        "heading": b(heading), "speed": b(speed), "length": b(length), "width": b(width),
        "speed_limit": b(speed_limit), "lane_id": b(lane_id).astype(object),
    })


def constant_speed_ego(n: int, v: float, x0: float = 0.0, **kw) -> pd.DataFrame:
    return ego_df(x0 + v * DT * np.arange(n), speed=v, **kw)


def agent_df(agent_id: str, x, y, heading=0.0, speed=0.0, *, vx=None, vy=None, t=None,
             length=5.0, width=2.0, vclass="car") -> pd.DataFrame:
    x = np.atleast_1d(np.asarray(x, dtype=float))
    n = len(x)
    b = lambda v: np.broadcast_to(np.asarray(v, dtype=float), (n,)).copy()  # noqa: E731
    h, s = b(heading), b(speed)
    return pd.DataFrame({
        "t": np.arange(n) * DT if t is None else t, "agent_id": agent_id, "x": x, "y": b(y),
        "heading": h, "speed": s,
        "vx": s * np.cos(h) if vx is None else b(vx), "vy": s * np.sin(h) if vy is None else b(vy),
        "length": b(length), "width": b(width), "vclass": vclass,
    })


def no_agents() -> pd.DataFrame:
    return pd.DataFrame(columns=list(cl.AGENT_COLUMNS))


def make_log(ego: pd.DataFrame, agents: pd.DataFrame | None = None, expert: pd.DataFrame | None = None,
             **kw) -> EpisodeLog:
    if expert is None:
        expert = ego[["t", "x", "y", "heading", "speed"]]
    return EpisodeLog(ego=ego, agents=no_agents() if agents is None else agents, expert=expert,
                      route=kw.pop("route", ROUTE), drivable=kw.pop("drivable", DRIVABLE), dt=DT, **kw)


# --- geometry ------------------------------------------------------------------------------


def test_footprint_is_oriented_with_nuplan_corner_order():
    p = footprint(10.0, 5.0, math.pi / 2, 4.0, 2.0)  # pointing north
    assert p.bounds == pytest.approx((9.0, 3.0, 11.0, 7.0))
    assert p.area == pytest.approx(8.0)
    fl = p.exterior.coords[0]  # front-left of a north-facing car is north-west
    assert fl == pytest.approx((9.0, 7.0))


def test_route_projection_does_not_jump_to_a_nearby_return_leg():
    # U-turn route: east along y = 0, back west along y = 4. The trajectory stays on the
    # outbound leg but drifts to y = 2.1, closer to the return leg.
    route = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 4.0], [0.0, 4.0]])
    x = np.linspace(1.0, 80.0, 80)
    y = np.minimum(2.1, 0.1 * np.arange(80))
    s = project_onto_route(np.stack([x, y], axis=1), route)
    assert s == pytest.approx(x, abs=1e-9)


# --- progress ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "ego_m, expert_m, ratio",
    [
        (50.0, 100.0, 0.5),  # plain ratio
        (120.0, 100.0, 1.0),  # capped at 1
        (1.0, 1.5, 1.0),  # both below the 2 m floor
        (1.0, 10.0, 0.2),  # ego floored at 2 m
        (0.5, 20.0, 0.1),
        (-1.0, 20.0, 0.1),  # small backward drift is floored too
        (-5.0, 20.0, 0.0),  # more than 2 m backwards: 0 (nuPlan)
    ],
)
def test_ego_progress_ratio(ego_m, expert_m, ratio):
    n = 51
    ego = ego_df(np.linspace(0.0, ego_m, n), speed=ego_m / 5.0)
    expert = ego_df(np.linspace(0.0, expert_m, n), speed=expert_m / 5.0)
    log = make_log(ego, expert=expert)
    assert ego_progress(log) == pytest.approx(ratio)
    assert making_progress(log) == float(ratio >= 0.2)


def test_progress_is_measured_along_a_curved_route():
    # L-shaped route; ego goes 30 m east then 20 m north (50 m), expert 100 m: ratio 0.5.
    route = np.array([[0.0, 0.0], [30.0, 0.0], [30.0, 200.0]])
    ego = ego_df(np.r_[np.linspace(0, 30, 31), np.full(20, 30.0)], np.r_[np.zeros(31), np.arange(1, 21)])
    expert = ego_df(np.r_[np.linspace(0, 30, 31), np.full(70, 30.0)], np.r_[np.zeros(31), np.arange(1, 71)])
    log = make_log(ego, expert=expert, route=route, drivable=box(-10, -10, 40, 210))
    assert ego_progress(log) == pytest.approx(0.5)


# --- time to collision ---------------------------------------------------------------------


def test_head_on_ttc_equals_the_analytic_value_on_the_0p1s_grid():
    n = 5
    gap = 35.9  # [m] between the two front bumpers at t = 0; closing speed 20 m/s
    ego = constant_speed_ego(n, 10.0)
    xa = gap + 5.0 - 10.0 * DT * np.arange(n)  # centre-to-centre = gap + length
    agents = agent_df("a", xa, 0.0, heading=math.pi, speed=10.0)
    ttc = ttc_series(make_log(ego, agents))
    analytic = (gap - 20.0 * DT * np.arange(n)) / 20.0  # 1.795, 1.695, ...
    expected = np.ceil(analytic / 0.1 - 1e-9) * 0.1  # first grid time with overlap
    assert ttc == pytest.approx(expected, abs=1e-9)
    assert ttc_within_bound(make_log(ego, agents)) == 1.0


def test_follower_approaching_a_stopped_car_gets_ttc_below_bound():
    n = 10
    ego = constant_speed_ego(n, 15.0)
    agents = agent_df("stopped", np.full(n, 20.0), 0.0)  # 15 m bumper gap -> 1.0 s
    log = make_log(ego, agents)
    ttc = ttc_series(log)
    assert ttc[0] == pytest.approx(1.0)
    assert ttc[1] == pytest.approx(0.9)
    assert min_ttc(log) < 0.95
    assert ttc_within_bound(log) == 0.0
    # Contact 2.95 s ahead is beyond nuPlan's last grid time (2.9 s): no TTC.
    far = make_log(constant_speed_ego(1, 15.0), agent_df("far", [5.0 + 15.0 * 2.95], 0.0))
    assert np.isinf(ttc_series(far)[0])
    near = make_log(constant_speed_ego(1, 15.0), agent_df("near", [5.0 + 15.0 * 2.85], 0.0))
    assert ttc_series(near)[0] == pytest.approx(2.9)


def test_ttc_ignores_agents_behind_and_a_stopped_ego():
    n = 10
    fast_behind = agent_df("behind", -20.0 + 25.0 * DT * np.arange(n), 0.0, speed=25.0)
    assert np.all(np.isinf(ttc_series(make_log(constant_speed_ego(n, 10.0), fast_behind))))
    stopped_ego = ego_df(np.zeros(n), speed=0.0)
    oncoming = agent_df("oncoming", 20.0 - 10.0 * DT * np.arange(n), 0.0, heading=math.pi, speed=10.0)
    assert np.all(np.isinf(ttc_series(make_log(stopped_ego, oncoming))))


@pytest.mark.parametrize("lane_id, expected", [("e_0", np.inf), (":J0_0_0", 1.7), ("", 1.7)])
def test_crossing_agent_counts_only_in_a_junction_or_off_lane(lane_id, expected):
    # Agent approaching from the right at 45 deg bearing, not "ahead" (< 20 deg). Boxes first
    # overlap at t = 1.65 s -> grid 1.7 s.
    ego = constant_speed_ego(1, 10.0, lane_id=lane_id)
    agents = agent_df("x", [20.0], -20.0, heading=math.pi / 2, speed=10.0)
    drivable = box(-50, -50, 550, 50)
    assert ttc_series(make_log(ego, agents, drivable=drivable))[0] == pytest.approx(expected)


# --- collisions ----------------------------------------------------------------------------


def test_rear_end_into_a_stopped_car_is_at_fault_and_counted_once():
    n = 40  # ego passes "through" the car: overlapping for many steps, one collision
    ego = constant_speed_ego(n, 10.0)
    agents = agent_df("parked", np.full(n, 30.0), 0.0)
    log = make_log(ego, agents)
    events = collision_events(log)
    assert len(events) == 1
    assert events[0]["type"] == "stopped_track" and events[0]["at_fault"]
    assert events[0]["t"] == pytest.approx(2.5)  # contact when the centres are 5 m apart
    assert events[0]["ego_delta_v"] == pytest.approx(5.0)
    assert no_at_fault_collisions(log) == 0.0
    assert ttc_series(log)[events[0]["step"]] == 0.0
    m = compute_closed_loop_metrics(log)
    assert m["at_fault_collisions"] == 1.0 and m["closed_loop_score"] == 0.0


def test_stopped_ego_rear_ended_is_not_at_fault():
    n = 40
    ego = ego_df(np.full(n, 30.0), speed=0.0)
    agents = agent_df("follower", 10.0 * DT * np.arange(n), 0.0, speed=10.0)
    log = make_log(ego, agents)
    (event,) = collision_events(log)
    assert event["type"] == "stopped_ego" and not event["at_fault"]
    assert at_fault_collisions(log) == []
    assert no_at_fault_collisions(log) == 1.0
    assert ttc_within_bound(log) == 1.0


def test_active_front_and_active_rear_collisions():
    n = 40
    front = make_log(constant_speed_ego(n, 15.0), agent_df("slow", 30.0 + 0.5 * np.arange(n), 0.0, speed=5.0))
    (ev,) = collision_events(front)
    assert ev["type"] == "active_front" and ev["at_fault"]
    rear = make_log(constant_speed_ego(n, 5.0, x0=30.0), agent_df("fast", 1.5 * np.arange(n), 0.0, speed=15.0))
    (ev,) = collision_events(rear)
    assert ev["type"] == "active_rear" and not ev["at_fault"]
    assert no_at_fault_collisions(rear) == 1.0


def _side_swipe(ego_y: float = 0.0, lane_id: str = "e_0", lanes=None) -> EpisodeLog:
    """An agent alongside (centre 1 m behind the ego's) drifting into the ego from the left."""
    n = 20
    ego = constant_speed_ego(n, 10.0, lane_id=lane_id)
    ego["y"] = ego_y
    agents = agent_df("side", ego["x"].to_numpy() - 1.0, ego_y + 3.05 - 0.1 * np.arange(n),
                      heading=0.0, speed=10.0, vx=10.0, vy=-1.0)
    return make_log(ego, agents, lanes=lanes)


def test_lateral_collision_is_at_fault_only_when_ego_is_off_or_between_lanes():
    (ev,) = collision_events(_side_swipe())
    assert ev["type"] == "active_lateral" and not ev["at_fault"]
    (ev,) = collision_events(_side_swipe(lane_id=""))
    assert ev["type"] == "active_lateral" and ev["at_fault"]
    lanes = {"e_0": box(-50, -1.6, 550, 1.6), "e_1": box(-50, 1.6, 550, 4.8)}
    (ev,) = collision_events(_side_swipe(ego_y=0.0, lanes=lanes))
    assert ev["ego_in_lane"] and not ev["at_fault"]
    (ev,) = collision_events(_side_swipe(ego_y=1.6, lanes=lanes))  # straddling e_0 / e_1
    assert not ev["ego_in_lane"] and ev["at_fault"]


def test_at_fault_collision_with_a_vru_zeroes_the_multiplier():
    n = 40
    ped = agent_df("ped", np.full(n, 30.0), 0.0, length=0.5, width=0.5, vclass="pedestrian")
    log = make_log(constant_speed_ego(n, 10.0), ped)
    (ev,) = at_fault_collisions(log)
    assert ev["vclass"] == "pedestrian"
    assert no_at_fault_collisions(log) == 0.0
    assert cl.collision_multiplier(0, 0, 1) == 0.5  # nuPlan: one object collision halves
    assert cl.collision_multiplier(0, 0, 2) == 0.0


# --- comfort -------------------------------------------------------------------------------


def test_jerk_of_a_quadratic_speed_profile():
    # v = 5 + 0.5 t + 0.15 t^2 -> a = 0.5 + 0.3 t, jerk = 0.3 m/s^3 exactly.
    t = np.arange(100) * DT
    v = 5.0 + 0.5 * t + 0.15 * t**2
    x = 5.0 * t + 0.25 * t**2 + 0.05 * t**3
    log = make_log(ego_df(x, speed=v))
    s = comfort_series(log)
    # nuPlan's even smoothing window (8) evaluates half a sample (0.05 s) ahead.
    assert s["lon_acceleration"][4:-4] == pytest.approx(0.5 + 0.3 * (t[4:-4] + 0.05), abs=1e-9)
    # Away from the ends (the 15-sample jerk window) the jerk is exact; at the ends the
    # shifted interior meets unshifted edge fits, a small nuPlan artefact.
    assert s["lon_jerk"][11:-11] == pytest.approx(np.full(78, 0.3), abs=1e-9)
    assert s["jerk"][11:-11] == pytest.approx(np.full(78, 0.3), abs=1e-9)
    assert mean_abs_jerk(log) == pytest.approx(0.3, abs=0.01)
    m = comfort_metrics(log)
    assert m["jerk_within_bounds"] == 1.0 and m["lon_jerk_within_bounds"] == 1.0
    assert m["lon_acceleration_within_bounds"] == 0.0  # a reaches 3.47 > 2.40 m/s^2


def test_hard_brake_violates_the_longitudinal_acceleration_bound():
    t = np.arange(60) * DT
    v = np.maximum(0.0, 15.0 - 6.0 * t)  # -6 m/s^2 until stopped
    x = np.concatenate([[0.0], np.cumsum(v[:-1] * DT)])
    log = make_log(ego_df(x, speed=v))
    m = comfort_metrics(log)
    assert m["min_lon_acceleration"] < -4.05
    assert m["lon_acceleration_within_bounds"] == 0.0
    assert ego_is_comfortable(log) == 0.0


def test_tight_turn_violates_yaw_rate_and_lateral_acceleration():
    t = np.arange(50) * DT
    r, w = 10.0, 1.0  # 10 m radius at 10 m/s: yaw rate 1 rad/s, lateral 10 m/s^2
    log = make_log(ego_df(r * np.sin(w * t), r - r * np.cos(w * t), w * t, 10.0), drivable=box(-50, -50, 50, 50))
    m = comfort_metrics(log)
    assert m["max_yaw_rate"] == pytest.approx(1.0, abs=1e-6)
    assert m["max_lat_acceleration"] == pytest.approx(10.0, abs=1e-6)
    assert m["yaw_rate_within_bounds"] == 0.0 and m["lat_acceleration_within_bounds"] == 0.0


# --- map and rules -------------------------------------------------------------------------


def test_speed_limit_compliance_for_a_known_overspeed():
    n = 101  # 10 s
    v = np.where(np.arange(n) <= 50, 12.0, 10.0)  # 2 m/s over a 10 m/s limit for 51 steps
    log = make_log(ego_df(np.cumsum(v) * DT, speed=v, speed_limit=10.0))
    expected = 1.0 - (2.0 * 51 * DT) / (2.23 * 10.0)
    assert speed_limit_compliance(log) == pytest.approx(expected)
    # Off-lane steps carry no speed limit (nuPlan).
    off = make_log(ego_df(np.cumsum(v) * DT, speed=v, speed_limit=10.0, lane_id=""))
    assert speed_limit_compliance(off) == 1.0


@pytest.mark.parametrize("reverse_speed, score", [(1.0, 1.0), (4.0, 0.5), (8.0, 0.0)])
def test_driving_direction_with_reversing(reverse_speed, score):
    n_fwd, n_rev = 20, 30
    x = np.r_[5.0 * DT * np.arange(n_fwd), 5.0 * DT * (n_fwd - 1) - reverse_speed * DT * np.arange(1, n_rev + 1)]
    speed = np.r_[np.full(n_fwd, 5.0), np.full(n_rev, -reverse_speed)]
    log = make_log(ego_df(x, speed=speed))
    assert driving_direction_compliance(log) == score


def test_drivable_area_with_tolerance():
    n = 5
    inside = make_log(ego_df(np.zeros(n), 4.2))  # left corners 0.2 m outside: tolerated
    assert drivable_area_compliance(inside) == 1.0
    outside = make_log(ego_df(np.zeros(n), 4.4))  # 0.4 m outside
    assert drivable_area_compliance(outside) == 0.0
    off_road = make_log(ego_df(np.arange(n), np.linspace(0.0, 10.0, n), lane_id=""))
    assert drivable_area_compliance(off_road) == 0.0


# --- score and aggregate -------------------------------------------------------------------


def _perfect() -> dict[str, float]:
    return {k: 1.0 for k in (*cl.SCORE_MULTIPLIERS, *cl.SCORE_WEIGHTS)}


def test_score_formula_with_multipliers():
    assert closed_loop_score(_perfect()) == 1.0
    m = _perfect() | {"ego_progress": 0.5, "ttc_within_bound": 0.0, "speed_limit_compliance": 0.75}
    weighted = (5 * 0.5 + 5 * 0.0 + 4 * 0.75 + 2 * 1.0) / 16
    assert closed_loop_score(m) == pytest.approx(weighted)
    assert closed_loop_score(m | {"driving_direction_compliance": 0.5}) == pytest.approx(0.5 * weighted)
    for k in cl.SCORE_MULTIPLIERS:
        assert closed_loop_score(_perfect() | {k: 0.0}) == 0.0
    with pytest.raises(KeyError, match="making_progress"):
        closed_loop_score({k: v for k, v in _perfect().items() if k != "making_progress"})
    with pytest.raises(ValueError, match="ego_progress"):
        closed_loop_score(_perfect() | {"ego_progress": 1.5})


def _busy_log(n: int = 600, n_agents: int = 16) -> EpisodeLog:
    rng = np.random.default_rng(0)
    ego = constant_speed_ego(n, 8.0)
    frames = []
    for i in range(n_agents):
        lane_y = (-3.2, 0.0, 3.2)[i % 3]
        v = rng.uniform(5.0, 12.0)
        heading = 0.0 if i % 4 else math.pi
        x0 = rng.uniform(-50.0, 500.0)
        x = x0 + math.cos(heading) * v * DT * np.arange(n)
        frames.append(agent_df(f"a{i}", x, lane_y, heading=heading, speed=v,
                               vclass=("car", "truck", "bicycle")[i % 3]))
    return make_log(ego, pd.concat(frames, ignore_index=True), expert=constant_speed_ego(n, 9.0))


def test_all_metrics_on_a_busy_log_are_finite_json_and_match_the_registry():
    log = _busy_log()
    m = compute_closed_loop_metrics(log)
    json.dumps(m, allow_nan=False)  # no inf/NaN anywhere
    for name, fn in CLOSED_LOOP_METRICS.items():
        assert fn(log) == pytest.approx(m[name]), name
    assert len(ttc_series(log)) == 600
    assert m["ego_progress"] == pytest.approx(8.0 / 9.0)
    # The ego (8 m/s, y = 0) runs into a slower same-lane truck and an oncoming one.
    events = collision_events(log)
    assert len(events) == m["collisions"] == m["at_fault_collisions"] == 2
    assert all(e["type"] == "active_front" for e in events)
    assert m["closed_loop_score"] == pytest.approx(closed_loop_score(m))


def test_clean_drive_scores_one_and_reports_no_ttc_as_sentinel():
    log = make_log(constant_speed_ego(100, 10.0))
    m = compute_closed_loop_metrics(log)
    assert m["closed_loop_score"] == pytest.approx(1.0)
    assert m["min_ttc_s"] == cl.TTC_NO_COLLISION_S
    assert m["mean_abs_jerk"] == pytest.approx(0.0, abs=1e-9)


def test_agent_rows_are_matched_to_the_nearest_ego_step_and_outside_rows_dropped():
    n = 40
    ego = constant_speed_ego(n, 10.0)
    jittered = agent_df("parked", np.full(n, 30.0), 0.0, t=np.arange(n) * DT + 0.03)
    (ev,) = collision_events(make_log(ego, jittered))
    assert ev["step"] == 25
    late = agent_df("parked", np.full(n, 30.0), 0.0, t=np.arange(n) * DT + n * DT)
    assert collision_events(make_log(ego, late)) == []


def test_bad_logs_are_rejected_with_the_field_named():
    ego = constant_speed_ego(5, 1.0)
    with pytest.raises(ValueError, match="speed_limit"):
        make_log(ego.drop(columns="speed_limit"))
    with pytest.raises(ValueError, match="vclass"):
        make_log(ego, agent_df("u", np.zeros(5), 0.0, vclass="tram"))
    with pytest.raises(ValueError, match="route"):
        make_log(ego, route=np.zeros(4))
    with pytest.raises(ValueError, match="strictly increasing"):
        make_log(ego.iloc[::-1].reset_index(drop=True))


# --- nuPlan devkit v1.0-v1.2 constants: one known answer each -------------------------------


def test_an_agent_25_deg_off_the_heading_is_ahead_as_in_nuplan_v1():
    """is_agent_ahead uses 30 deg in nuPlan v1.0-v1.2 (v0.3: 20 deg): an agent at a 25 deg
    bearing from the rear axle, closing in, gives a finite TTC while the ego is in its lane."""
    ego = constant_speed_ego(1, 10.0)
    rear_x = 0.0 - cl.REAR_AXLE_TO_CENTER_FRACTION * 5.0
    d = 15.0
    ax, ay = rear_x + d * math.cos(math.radians(25.0)), d * math.sin(math.radians(25.0))
    agents = agent_df("a", [ax], ay, heading=-math.pi / 2, speed=3.0)  # drifting into the ego's path
    ttc = ttc_series(make_log(ego, agents, drivable=box(-50, -50, 550, 50)))[0]
    assert cl.AHEAD_ANGLE_DEG == 30.0 and np.isfinite(ttc)


@pytest.mark.parametrize("agent_speed, expected", [(0.04, "stopped_track"), (0.06, "active_front")])
def test_a_track_below_0_05_m_s_is_stopped_as_in_nuplan_v1(agent_speed, expected):
    n = 40
    log = make_log(constant_speed_ego(n, 10.0),
                   agent_df("slow", 30.0 + agent_speed * DT * np.arange(n), 0.0, speed=agent_speed))
    (ev,) = collision_events(log)
    assert cl.TRACK_STOPPED_SPEED == 0.05 and ev["type"] == expected and ev["at_fault"]


def test_driving_direction_window_is_ten_steps_summing_eleven_values():
    """nuPlan: int(1e6 / mean step in integer microseconds) = 10 at 0.1 s, and the window sums
    11 per-step values. SUMO's rounded times make the float computation int(1 / 0.1000...02) = 9."""
    t = np.round(45.3 + 0.1 * np.arange(50), 1)  # times as SUMO reports them
    assert int(1.0 / np.mean(np.diff(t))) == 9  # the trap: mean step 0.10000000000000012
    assert cl.direction_window_steps(t) == 10
    # backwards at 0.5 m per step: a window of 11 per-step values holds 5.5 m (10 values: 5 m)
    x = 100.0 - 0.5 * np.arange(50)
    ego = ego_df(x, speed=-5.0)
    ego["t"] = t
    back = -cl.direction_progress_over_window(make_log(ego))
    assert back.max() == pytest.approx(5.5)
    assert driving_direction_compliance(make_log(ego)) == 0.5  # 5.5 m: >= 2 m, < 6 m


def test_comfort_from_the_vehicle_state_uses_nuplans_rear_axle_shift():
    """With the vehicle's columns, comfort is computed as in nuPlan's closed loop: the
    longitudinal acceleration is a + d (omega^2 + omega_dot) (nuPlan's get_acceleration_shifted
    with displacement (d, 0)), the lateral one 0, the jerk that of |a|."""
    n = 60
    ego = constant_speed_ego(n, 8.0)
    ego["accel"], ego["yaw_rate"], ego["yaw_accel"] = 1.0, 0.5, 0.2
    d = 1.4
    log = EpisodeLog(ego=ego, agents=agent_df("far", [1e4], 1e4).iloc[:0], expert=ego[["t", "x", "y", "heading", "speed"]],
                     route=ROUTE, drivable=DRIVABLE, rear_axle_to_center=d)
    assert log.comfort == "nuplan"
    s = comfort_series(log)
    np.testing.assert_allclose(s["lon_acceleration"], 1.0 + d * (0.25 + 0.2), atol=1e-9)
    np.testing.assert_allclose(s["lat_acceleration"], 0.0)
    np.testing.assert_allclose(s["jerk"], 0.0, atol=1e-9)
    derived = EpisodeLog(ego=ego, agents=log.agents, expert=log.expert, route=ROUTE, drivable=DRIVABLE,
                         comfort="derived")
    np.testing.assert_allclose(comfort_series(derived)["lon_acceleration"], 0.0, atol=1e-9)  # constant speed


def test_the_drivable_area_holds_the_junction_surface_but_not_its_walking_areas():
    """A right-angle corner: lane A along +x to x = 0, lane B along -y from y = 0 (3.2 m wide),
    a junction polygon covering the square corner between them, and a walking area at its
    outer tip. A car swinging wide through the corner is on the road surface (nuPlan's
    drivable area holds intersections whole), but not where pedestrians walk, and without the
    junction's shape the corner would be off the road."""
    from shapely import Point

    from sumo_uasmpc.sim.setup import drivable_geometry

    lanes = [("A_0", np.array([[-50.0, 0.0], [-3.0, 0.0]]), 3.2), ("B_0", np.array([[0.0, -3.0], [0.0, -50.0]]), 3.2)]
    route = np.array([[-50.0, 0.0], [0.0, 0.0], [0.0, -50.0]])
    node = np.array([[-3.0, -1.6], [-3.0, 1.6], [1.6, 1.6], [1.6, -3.0], [-1.6, -3.0]])
    walk = np.array([[0.6, 0.6], [1.6, 0.6], [1.6, 1.6], [0.6, 1.6]])
    with_node = drivable_geometry(lanes, route, junctions=[node], walkingareas=[walk])
    lanes_only = drivable_geometry(lanes, route)
    wide = Point(0.0, 0.0)  # the corner's middle: 3 m from both lanes' ends, inside the node
    assert with_node.distance(wide) == 0.0 and lanes_only.distance(wide) > cl.DRIVABLE_TOLERANCE_M
    assert with_node.distance(Point(1.4, 1.4)) > 0.0  # the walking area is not road
    assert with_node.distance(Point(-20.0, 0.0)) == 0.0 and with_node.distance(Point(-20.0, 5.0)) > 3.0
