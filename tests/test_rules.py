"""The rules of the road (numpy only): red lights, junction zones, the give-way gate."""

import math

import numpy as np
import pytest

from sumo_uasmpc.planning import rules
from sumo_uasmpc.planning.reference import RoutePath, reference_trajectory
from sumo_uasmpc.types import (AgentState, EgoState, GMMPrediction, Horizon, LinkAhead, Observation, Plan)

SHORT = Horizon(0.3, 10)


def ego_at(x: float, speed: float) -> EgoState:
    return EgoState(position=np.array([x, 0.0]), velocity=np.array([speed, 0.0]), heading=0.0, speed=speed,
                    length=4.8, width=1.8)


def obs(x: float, speed: float, signal=None, link=None) -> Observation:
    return Observation(time=0.0, ego=ego_at(x, speed), signal=signal, link=link, speed_limit=13.89)


# a straight route: approach 0..100 m, junction lanes 100..120 m, exit 120..200 m
LANES = [("A_0", np.array([[0.0, 0.0], [100.0, 0.0]])), (":J_0_0", np.array([[100.0, 0.0], [120.0, 0.0]])),
         ("B_0", np.array([[120.0, 0.0], [200.0, 0.0]]))]
PATH = RoutePath.from_lane_shapes([s for _, s in LANES])
ZONES = rules.junction_zones(PATH, LANES)


def test_junction_zones_are_the_runs_of_internal_lanes():
    (zone,) = ZONES
    assert zone.vias == (":J_0_0",)
    assert zone.entry == pytest.approx(100.0) and zone.exit == pytest.approx(120.0)


@pytest.mark.parametrize("between", [50.0, 300.0, 1200.0])
def test_junction_zones_after_a_long_lane_are_where_the_junction_is(between):
    """Two junctions ``between`` metres apart, on a route that turns back on itself (a U-shape,
    so the nearest point of the whole path is not always the right one): each zone is found at
    its own junction, also when the lane between them is longer than the search window's slack
    (it used to stop at 200 m past the previous junction, short of the next one)."""
    y = 30.0  # the return leg runs 30 m beside the first one
    lanes = [("A_0", np.array([[0.0, 0.0], [100.0, 0.0]])), (":J_0_0", np.array([[100.0, 0.0], [110.0, 0.0]])),
             ("B_0", np.array([[110.0, 0.0], [110.0 + between, 0.0], [110.0 + between, y]])),
             (":K_0_0", np.array([[110.0 + between, y], [100.0 + between, y]])),
             ("C_0", np.array([[100.0 + between, y], [-200.0, y]]))]
    path = RoutePath.from_lane_shapes([s for _, s in lanes], smoothing=0.0)
    first, second = rules.junction_zones(path, lanes)
    assert (first.entry, first.exit) == (pytest.approx(100.0), pytest.approx(110.0))
    assert second.vias == (":K_0_0",)
    at = 110.0 + between + y  # arc length of the second junction's stop line
    assert (second.entry, second.exit) == (pytest.approx(at), pytest.approx(at + 10.0))


def test_red_light_stops_the_front_bumper_before_the_line_and_yellow_only_if_it_can():
    o = obs(50.0, 10.0, signal=(30.0, "r"))
    assert rules.signal_stop(o, 50.0) == pytest.approx(50.0 + 30.0 - rules.STOP_LINE_MARGIN)
    # yellow, 10 m/s, 30 m: 10^2 / (2 * 3) = 16.7 m < 30 m -> stop
    assert rules.signal_stop(obs(50.0, 10.0, signal=(30.0, "y")), 50.0) is not None
    # yellow, 15 m/s, 30 m: 37.5 m needed -> go on
    assert rules.signal_stop(obs(50.0, 15.0, signal=(30.0, "y")), 50.0) is None
    assert rules.signal_stop(obs(50.0, 10.0, signal=(30.0, "G")), 50.0) is None
    # yellow, 12 m/s: 24 m to brake in at 3 m/s^2; the bumper stops STOP_LINE_MARGIN before the
    # line, so a line 24.5 m ahead leaves 23.5 m: go on (it would need 3.06 m/s^2); 25.5 m: stop
    assert rules.signal_stop(obs(50.0, 12.0, signal=(24.5, "y")), 50.0) is None
    assert rules.signal_stop(obs(50.0, 12.0, signal=(25.5, "y")), 50.0) == pytest.approx(50.0 + 24.5)


def test_gate_is_pending_only_where_the_ego_must_yield_and_can_still_stop():
    gate = rules.JunctionGate(ego_length=4.8)
    yield_link = LinkAhead(via=":J_0_0", state="m")
    far = gate.pending(obs(20.0, 8.0, link=yield_link), 20.0, ZONES, SHORT)
    assert far is not None and not far.decide  # far away: approach, do not decide yet
    assert far.hold_at == pytest.approx(100.0 - 2.4 - rules.STOP_LINE_MARGIN)
    near = gate.pending(obs(92.0, 5.0, link=yield_link), 92.0, ZONES, SHORT)
    assert near is not None and near.decide  # 5.6 m to the line: within the decision distance
    # priority link: no gate; passed the line: none; too fast to stop before it: committed
    assert gate.pending(obs(85.0, 5.0, link=LinkAhead(":J_0_0", "M")), 85.0, ZONES, SHORT) is None
    assert gate.pending(obs(99.0, 5.0, link=yield_link), 99.0, ZONES, SHORT) is None
    assert gate.pending(obs(90.0, 12.0, link=yield_link), 90.0, ZONES, SHORT) is None  # 18 m at 4 m/s^2 > 7.6 m


def test_approach_caps_slow_down_gently_to_the_yield_speed_at_the_line():
    caps = rules.approach_caps(100.0, 13.89)
    starts = np.array([c[0] for c in caps])
    values = np.array([c[2] for c in caps])
    assert values[0] == rules.YIELD_SPEED and starts[0] == 100.0
    d = 100.0 - starts[1:]
    np.testing.assert_allclose(values[1:], np.sqrt(rules.YIELD_SPEED ** 2 + 2 * rules.GATE_APPROACH_DECEL * d))
    assert np.all(values < 13.89)
    # a reference approaching with these caps crosses the line's cell at the yield speed
    ref = reference_trajectory(PATH, ego_at(60.0, 12.0), Horizon(0.8, 10), desired_speed=12.0, speed_limit=13.89,
                               speed_caps=caps)
    s = np.array([PATH.project(p) for p in ref.positions])
    v = np.hypot(*ref.velocities.T)
    over_line = (s[1:] >= 100.0) & (s[:-1] <= 100.0 + rules.APPROACH_CELL)
    assert over_line.any() and np.all(v[over_line] <= rules.YIELD_SPEED + 1e-6)
    assert np.all(np.diff(v[s[1:] < 100.0]) <= 0.0)  # slowing down on the approach


def _plan(positions: np.ndarray, status: str = "solved", success: bool = True) -> Plan:
    controls = np.diff(positions, axis=1) / SHORT.dt
    return Plan(control=controls[0, 0], positions=positions, controls=controls,
                mode_weights=np.full(len(positions), 1.0 / len(positions)), status=status, success=success,
                fallback="none" if success else "brake", iterations=5, solve_time_ms=1.0)


def test_a_plan_is_clear_only_if_it_drives_into_the_junction_without_hesitating():
    ego = ego_at(92.0, 5.0)
    ref = reference_trajectory(PATH, ego, SHORT, desired_speed=5.0, speed_limit=13.89)
    straight = np.stack([92.0 + 5.0 * SHORT.dt * np.arange(11), np.zeros(11)], axis=1)[None]
    (zone,) = ZONES
    assert rules.plan_is_clear(_plan(straight), ref, PATH, zone, 92.0, 4.8)
    # one mode stops inside the junction: not clear
    stopping = straight.copy()
    stopping[0, 6:, 0] = stopping[0, 5, 0]
    assert not rules.plan_is_clear(_plan(np.concatenate([straight, stopping])), ref, PATH, zone, 92.0, 4.8)
    # does not reach the junction within the horizon: not clear either
    slow = np.stack([92.0 + 0.2 * SHORT.dt * np.arange(11), np.zeros(11)], axis=1)[None]
    assert not rules.plan_is_clear(_plan(slow), ref, PATH, zone, 92.0, 4.8)
    # a failed solve is never clear, nor is a least-violation plan
    assert not rules.plan_is_clear(_plan(straight, "violation", True), ref, PATH, zone, 92.0, 4.8)
    assert not rules.plan_is_clear(_plan(straight, "infeasible", False), ref, PATH, zone, 92.0, 4.8)


def _crossing(arrival: float, speed: float = 10.0) -> tuple[AgentState, GMMPrediction]:
    """A car driving north across the junction at x = 110 m, reaching y = 0 at ``arrival`` s."""
    y0 = -speed * arrival
    agent = AgentState("c", np.array([110.0, y0]), np.array([0.0, speed]), math.pi / 2, speed, 4.5, 1.8)
    k = np.arange(1, 11)
    means = np.stack([np.full(10, 110.0), y0 + speed * SHORT.dt * k], axis=1)[None]
    return agent, GMMPrediction("c", np.ones(1), means, np.tile(0.02 * np.eye(2), (1, 10, 1, 1)), SHORT.dt)


def test_gap_acceptance_continues_the_predictions_past_a_short_horizon():
    """A car 5 s away is beyond the 3 s horizon, but arrives while the ego (at 5 m/s, 13 m from
    the junction) is still inside it: a conflict. A car 12 s away is not; nor is one that
    passes before the ego gets there."""
    ego = ego_at(87.0, 5.0)
    ref = reference_trajectory(PATH, ego, SHORT, desired_speed=5.0, speed_limit=5.0)
    (zone,) = ZONES
    soon = _crossing(arrival=5.0)
    late = _crossing(arrival=12.0)
    assert rules.passage_conflict(ref, PATH, zone, 87.0, ego, [soon[0]], [soon[1]], SHORT)
    assert not rules.passage_conflict(ref, PATH, zone, 87.0, ego, [late[0]], [late[1]], SHORT)
    early = _crossing(arrival=0.5)
    assert not rules.passage_conflict(ref, PATH, zone, 87.0, ego, [early[0]], [early[1]], SHORT)


def _moving(agent_id: str, x: float, y: float, vx: float, vy: float, length: float = 4.5):
    """An agent at (x, y) [m] with a constant-velocity forecast over SHORT, and the forecast."""
    k = np.arange(1, SHORT.steps + 1)[:, None] * SHORT.dt
    means = (np.array([x, y]) + k * np.array([vx, vy]))[None]
    agent = AgentState(agent_id, np.array([x, y]), np.array([vx, vy]), math.atan2(vy, vx) if vx or vy else 0.0,
                       math.hypot(vx, vy), length, 1.8)
    return agent, GMMPrediction(agent_id, np.ones(1), means, np.tile(0.02 * np.eye(2), (1, SHORT.steps, 1, 1)),
                                SHORT.dt)


def test_only_agents_that_stay_past_the_route_end_are_dropped():
    """The route ends at 100 m of a path that runs straight on to 200 m (the run-out). A car
    crossing the run-out 10 m past the end is past it; a leader standing before the end, a car
    whose footprint still reaches back over the end, and an oncoming car predicted to pass the
    end towards the ego are not. With the end beyond ``reach``, nothing is dropped."""
    path = RoutePath.from_lane_shapes([np.array([[0.0, 0.0], [100.0, 0.0]]), np.array([[100.0, 0.0], [200.0, 0.0]])])
    cases = {
        "crossing": (_moving("crossing", 110.0, -20.0, 0.0, 10.0), True),
        "leader": (_moving("leader", 95.0, 0.0, 0.0, 0.0), False),
        "straddling": (_moving("straddling", 102.0, 0.0, 0.0, 0.0), False),
        "oncoming": (_moving("oncoming", 115.0, 1.6, -10.0, 0.0), False),
        "gone_ahead": (_moving("gone_ahead", 103.0, 0.0, 10.0, 0.0), True),
    }
    agents = [c[0][0] for c in cases.values()]
    preds = [c[0][1] for c in cases.values()]
    got = rules.past_route_end(path, 100.0, 60.0, agents, preds)
    assert dict(zip(cases, got)) == {name: c[1] for name, c in cases.items()}
    assert rules.past_route_end(path, 100.0, 60.0, agents, preds, reach=30.0) == [False] * len(agents)
    assert rules.past_route_end(path, 100.0, 60.0, [], []) == []
