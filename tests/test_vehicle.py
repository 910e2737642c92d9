"""The ego vehicle: kinematic bicycle limits, tractrix reference, and the tracker following plans."""

import math

import numpy as np
import pytest

from sumo_uasmpc.planning.reference import RoutePath
from sumo_uasmpc.sim.vehicle import EgoVehicle, KinematicBicycle, VehicleParams, VehicleState, plan_curve

P = VehicleParams()


def test_bicycle_limits_hold_under_any_command():
    """Random, often absurd commands: the steering angle, its rate, the acceleration and the
    speed never leave their limits, and the car never reverses."""
    rng = np.random.default_rng(0)
    bike = KinematicBicycle(P)
    state = VehicleState(0.0, 0.0, 0.3, 5.0)
    dt = 0.1
    for _ in range(2000):
        prev = state
        state = bike.step(state, rng.uniform(-30, 30), rng.uniform(-10, 10), dt)
        assert abs(state.steering) <= P.max_steering_angle + 1e-12
        assert abs(state.steering - prev.steering) <= P.max_steering_rate * dt + 1e-12
        assert -P.max_decel - 1e-12 <= state.accel <= P.max_accel + 1e-12
        assert state.speed >= 0.0
        # the rear axle moves along the (mean) heading, never backwards
        move = np.array([state.x - prev.x, state.y - prev.y])
        mid = prev.heading + 0.5 * ((state.heading - prev.heading + math.pi) % (2 * math.pi) - math.pi)
        assert move @ np.array([math.cos(mid), math.sin(mid)]) >= -1e-9
        assert state.yaw_rate == pytest.approx(state.speed * math.tan(state.steering) / P.wheelbase)


def test_bicycle_with_constant_steering_drives_the_kinematic_circle():
    """Constant speed and steering angle delta: the rear axle runs on a circle of radius
    L / tan(delta) and the yaw rate is v tan(delta) / L."""
    bike = KinematicBicycle(P)
    delta, v = 0.2, 8.0
    state = VehicleState(0.0, 0.0, 0.0, v, 0.0, delta)
    xs = []
    for _ in range(400):
        state = bike.step(state, 0.0, 0.0, 0.1)
        xs.append((state.x, state.y))
    radius = P.wheelbase / math.tan(delta)
    pts = np.array(xs)
    centre = np.array([0.0, radius])  # turning left from the origin heading east
    np.testing.assert_allclose(np.hypot(*(pts - centre).T), radius, rtol=2e-3)
    assert state.yaw_rate == pytest.approx(v * math.tan(delta) / P.wheelbase)
    assert state.speed == pytest.approx(v)


def test_the_footprint_centre_at_full_lock_drives_the_tightest_centre_circle():
    """At the largest steering angle the footprint centre (``rear_axle_to_center`` ahead of
    the rear axle) runs on the circle of curvature ``max_centre_curvature()``: the bound the
    route centreline is held to (times the loop's share)."""
    bike = KinematicBicycle(P)
    state = VehicleState(0.0, 0.0, 0.0, 3.0, 0.0, P.max_steering_angle)
    centres = []
    for _ in range(300):
        state = bike.step(state, 0.0, P.max_steering_angle, 0.1)
        centres.append((state.x + P.rear_axle_to_center * math.cos(state.heading),
                        state.y + P.rear_axle_to_center * math.sin(state.heading)))
    pts = np.array(centres)
    middle = np.array([0.0, P.wheelbase / math.tan(P.max_steering_angle)])  # the turn's centre
    np.testing.assert_allclose(np.hypot(*(pts - middle).T), 1.0 / P.max_centre_curvature(), rtol=2e-3)
    assert P.max_centre_curvature(0.85) == pytest.approx(0.85 * P.max_centre_curvature())
    assert 1.0 / P.max_centre_curvature() == pytest.approx(4.25, abs=0.01)


def test_bicycle_stops_and_stays_stopped_when_braking():
    bike = KinematicBicycle(P)
    state = VehicleState(0.0, 0.0, 0.0, 3.0)
    for _ in range(50):
        state = bike.step(state, -P.max_decel, 0.0, 0.1)
    assert state.speed == 0.0 and state.accel == 0.0
    x_stop = state.x
    state = bike.step(state, -5.0, 0.0, 0.1)
    assert state.x == x_stop


def test_plan_curve_is_the_rear_axle_tractrix():
    """On a straight plan the curve is straight at the current heading; on a circular plan of
    centre radius R the rear axle's curvature is 1 / sqrt(R^2 - d^2)."""
    state = VehicleState.from_center(np.array([0.0, 0.0]), 0.0, 10.0, P)
    line = np.stack([10.0 * 0.3 * np.arange(11), np.zeros(11)], axis=1)
    curve = plan_curve(line, 0.3, state, P)
    np.testing.assert_allclose(curve.heading, 0.0, atol=1e-9)
    np.testing.assert_allclose(curve.xy[0], state.rear_axle(), atol=1e-12)
    np.testing.assert_allclose(curve.speed[5:-5], 10.0, rtol=1e-3)
    radius = 20.0
    ang = 10.0 / radius * 0.3 * np.arange(11)
    circle = np.stack([radius * np.sin(ang), radius * (1 - np.cos(ang))], axis=1)
    # a car already on the circle: heading along it, steering for its rear-axle radius
    rear_radius = math.sqrt(radius ** 2 - P.rear_axle_to_center ** 2)
    beta = math.asin(P.rear_axle_to_center / radius)
    c = np.array([0.0, 0.0])
    st = VehicleState(c[0] - P.rear_axle_to_center * math.cos(-beta), c[1] - P.rear_axle_to_center * math.sin(-beta),
                      -beta, 10.0 * rear_radius / radius, 0.0, math.atan(P.wheelbase / rear_radius))
    st = VehicleState(st.x, st.y, st.heading, st.speed, 0.0, st.steering, st.speed / rear_radius)
    curve = plan_curve(circle, 0.3, st, P)
    inner = slice(10, len(curve.t) - 20)  # away from the free end of the spline
    np.testing.assert_allclose(curve.curvature[inner], 1.0 / rear_radius, rtol=0.03)


def test_plan_curve_spline_and_window_equal_a_direct_fit():
    """The cached linear-weights spline equals scipy's clamped cubic spline fitted directly to
    the plan (to rounding), and a curve sampled over its first ``duration`` seconds has every
    sample of the whole curve but the last (random curved plans, both horizons' dt)."""
    from scipy.interpolate import CubicSpline

    from sumo_uasmpc.sim.vehicle import CURVE_SAMPLE

    rng = np.random.default_rng(3)
    for plan_dt in (0.3, 0.8):
        for _ in range(5):
            v = rng.uniform(0.0, 15.0, size=(10, 2)) * np.array([1.0, 0.3])
            pos = np.vstack([[0.0, 0.0], np.cumsum(v * plan_dt, axis=0)])
            state = VehicleState.from_center(pos[0], float(rng.uniform(-0.2, 0.2)), float(rng.uniform(0, 15)), P)
            state = VehicleState(state.x, state.y, state.heading, state.speed, 0.0, 0.1, state.speed * 0.1 / 2.8)
            whole = plan_curve(pos, plan_dt, state, P, v)
            t = np.arange(0.0, 10 * plan_dt + 1e-9, CURVE_SAMPLE)
            direct = CubicSpline(plan_dt * np.arange(11), pos, axis=0,
                                 bc_type=((1, state.center_velocity(P)), (2, np.zeros(2))))(t)
            d = P.rear_axle_to_center
            np.testing.assert_allclose(whole.t, t)
            # the centre, d ahead of the rear axle along the heading, is the direct spline's
            centre = whole.xy + d * np.stack([np.cos(whole.heading), np.sin(whole.heading)], axis=1)
            np.testing.assert_allclose(centre[1:], direct[1:], atol=1e-9)
            part = plan_curve(pos, plan_dt, state, P, v, duration=1.2)
            n = len(part.t)
            assert n == 25
            for field in ("t", "xy", "heading", "speed", "s"):
                np.testing.assert_allclose(getattr(part, field), getattr(whole, field)[:n], atol=1e-12, err_msg=field)
            # the last sample's forward difference is cut off (what the window's end is for)
            np.testing.assert_allclose(part.curvature[:-1], whole.curvature[:n - 1], atol=1e-12)
            np.testing.assert_allclose(part.accel[:-1], whole.accel[:n - 1], atol=1e-9)


def lqr_steering_rates_reference(e0, speeds, kappas, dt, wheelbase, q, r):
    """Brute force: the stacked errors e_1..e_H of z_{k+1} = A_k z_k + B u_k + c_k simulated
    step by step (once with no input, once per unit input), then the weighted least squares
    min sum_k e_k' diag(q) e_k + r |U|^2 solved by lstsq. Returns all H steering rates."""
    h = len(speeds)

    def rollout(u):
        z, out = np.array(e0, float), []
        for k in range(h):
            v = speeds[k]
            a = np.array([[1.0, v * dt, 0.0], [0.0, 1.0, v * dt / wheelbase], [0.0, 0.0, 1.0]])
            z = a @ z + np.array([0.0, -v * kappas[k] * dt, dt * u[k]])
            out.append(z)
        return np.concatenate(out)

    free = rollout(np.zeros(h))
    g = np.stack([rollout(np.eye(h)[j]) - free for j in range(h)], axis=1)  # (3H, H)
    sw = np.sqrt(np.tile(q, h))
    lhs = np.vstack([sw[:, None] * g, math.sqrt(r) * np.eye(h)])
    rhs = np.concatenate([-sw * free, np.zeros(h)])
    return np.linalg.lstsq(lhs, rhs, rcond=None)[0]


@pytest.mark.parametrize("horizon, q_steering", [(20, 0.0), (7, 2.0), (1, 0.0), (2, 0.5)])
def test_tracker_lqr_equals_the_step_by_step_least_squares(horizon, q_steering):
    """The tracker's closed-form (running-sum) LQR gives the steering rate of the brute-force
    step-by-step problem on random errors, speeds (including standing) and curvatures."""
    from sumo_uasmpc.sim.vehicle import Tracker, TrackerParams

    tp = TrackerParams(horizon=horizon, q_steering=q_steering)
    tracker = Tracker(P, tp, dt=0.1)
    rng = np.random.default_rng(horizon)
    for _ in range(50):
        e0 = rng.normal(size=3) * np.array([1.0, 0.3, 0.2])
        speeds = rng.uniform(0.0, 25.0, horizon) * (rng.uniform(size=horizon) > 0.1)
        kappas = rng.normal(size=horizon) * 0.1
        want = lqr_steering_rates_reference(e0, speeds, kappas, 0.1, P.wheelbase,
                                            (tp.q_lateral, tp.q_heading, tp.q_steering), tp.r_steering_rate)[0]
        assert tracker._steering_rate(e0, speeds, kappas) == pytest.approx(want, rel=1e-9, abs=1e-12)


def _ring(radius: float) -> np.ndarray:
    lead = np.stack([np.linspace(-60.0, 0.0, 30), np.full(30, -radius)], axis=1)
    a = np.linspace(-math.pi / 2, 1.5 * math.pi, 200)[1:]
    return np.concatenate([lead, np.stack([radius * np.cos(a), radius * np.sin(a)], axis=1)])


def _turn(radius: float) -> np.ndarray:
    lead = np.stack([np.linspace(-80.0, 0.0, 40), np.full(40, -radius)], axis=1)
    a = np.linspace(-math.pi / 2, 0.0, 40)[1:]
    arc = np.stack([radius * np.cos(a), radius * np.sin(a)], axis=1)
    out = np.stack([np.full(40, radius), np.linspace(0.0, 80.0, 40)], axis=1)[1:]
    return np.concatenate([lead, arc, out])


def _follow(points: np.ndarray, speed: float, plan_dt: float) -> float:
    """Receding horizon as in the loop: every 0.1 s a plan of 10 points plan_dt apart along
    the path from the ego's projection at constant speed (what UA-SMPC returns with no other
    agent), driven by the tracker and the bicycle. Returns the largest distance [m] of the
    footprint centre from the path."""
    path = RoutePath(points, smoothing=0)
    start = path.point_at(np.array([0.0]))[0]
    ego = EgoVehicle(P, VehicleState.from_center(start, float(path.heading_at(0.0)), speed, P))
    worst, s_hint = 0.0, None
    while True:
        centre = ego.state.center(P)
        s0, d = path.frenet(centre, s_hint=s_hint, window=20.0)
        s_hint = s0
        worst = max(worst, abs(d))
        if s0 > path.length - 40.0:
            return worst
        plan = np.concatenate([centre[None], path.point_at(s0 + speed * plan_dt * np.arange(1, 11))])
        ego.drive(plan, plan_dt)


@pytest.mark.parametrize("plan_dt", [0.3, 0.8])
@pytest.mark.parametrize("shape", ["ring", "turn"])
def test_tracker_follows_a_20_m_ring_and_a_90_degree_turn_at_10_m_s(shape, plan_dt):
    """The first wave's actuator steered along the plan's first chord (0.8 s long on the long
    horizon) and cut every curve; the tracker stays within 0.3 m of the centreline."""
    points = _ring(20.0) if shape == "ring" else _turn(20.0)
    assert _follow(points, 10.0, plan_dt) <= 0.3


@pytest.mark.parametrize("radius, speed, bound", [(4.0, 2.0, 0.35), (4.0, 3.0, 0.35), (6.0, 3.0, 0.15)])
def test_tracker_follows_a_junction_turn_at_the_cars_own_turning_circle(radius, speed, bound):
    """A 90-degree turn of 4 m radius (the bicycle's circle at 35 degrees) or 6 m at junction
    speeds: the wheels turn at 0.7 rad/s at most, so the turn must be begun and unwound early.
    With the 1 s LQR horizon (nuPlan's) the car ran 1.0-1.7 m wide and then overshot to the
    other side (0.35 m at 6 m); the 2 s horizon keeps it within ``bound``."""
    assert _follow(_turn(radius), speed, 0.3) <= bound


def _pull_away_through_turn(tracker) -> tuple[list[float], float]:
    """From a stop 6 m before a 10 m-radius 90-degree turn, plans that accelerate at 1.5 m/s^2
    towards 10 m/s along it (what the reference asks after a stop line). Returns the centre's
    longitudinal acceleration a + d (omega^2 + omega_dot) of every step and the final speed."""
    from sumo_uasmpc.sim.vehicle import TrackerParams

    points = _turn(10.0)
    path = RoutePath(points, smoothing=0)
    s_start = 80.0 - 6.0
    ego = EgoVehicle(P, VehicleState.from_center(path.point_at(np.array([s_start]))[0], 0.0, 0.0, P),
                     tracker=TrackerParams(**tracker))
    out, s_hint, s0 = [], None, s_start
    for _ in range(80):
        centre = ego.state.center(P)
        s0, _ = path.frenet(centre, s_hint=s_hint, window=20.0)
        s_hint = s0
        v0 = ego.state.speed
        t = 0.3 * np.arange(1, 11)
        dist = np.cumsum(0.3 * np.minimum(v0 + 1.5 * t, 10.0))
        plan = np.concatenate([centre[None], path.point_at(s0 + dist)])
        st = ego.drive(plan, 0.3)
        out.append(st.accel + P.rear_axle_to_center * (st.yaw_rate ** 2 + st.yaw_accel))
    return out, ego.state.speed


def test_tracker_keeps_the_centre_acceleration_comfortable_when_pulling_away_through_a_turn():
    """nuPlan's comfort metric bounds the centre's longitudinal acceleration, a + d (omega^2 +
    omega_dot), at 2.40 m/s^2; steering while accelerating adds to the rear axle's 1.5. The
    tracker lowers its positive command to keep it at comfort_accel; without that cap the same
    drive exceeds the bound. It never brakes for it: the car still gets up to speed."""
    from sumo_uasmpc.sim.vehicle import TrackerParams

    capped, v_end = _pull_away_through_turn({})
    uncapped, _ = _pull_away_through_turn({"comfort_accel": math.inf})
    assert max(uncapped) > 2.4
    assert max(capped) <= TrackerParams().comfort_accel + 1e-6 < 2.4
    assert v_end > 8.0


def _straight_plan(x0: float, v0: float, accel: float, plan_dt: float = 0.3, n: int = 10) -> np.ndarray:
    """(n + 1, 2) centre positions along the x axis from x0 at speed v0 [m/s] under a constant
    acceleration [m/s^2] that stops at rest (no reversing)."""
    t = plan_dt * np.arange(n + 1)
    if accel < 0:
        t = np.minimum(t, v0 / -accel)
    return np.stack([x0 + v0 * t + 0.5 * accel * t * t, np.zeros(n + 1)], axis=1)


def test_tracker_pulls_away_at_once_after_braking_to_a_stop():
    """Anti-windup: when the car comes to rest its realised acceleration is 0 while the braking
    command is still about -3 m/s^2. A plan that says go right then must not spend most of a
    second ramping that command back up through values that change nothing: the car moves within
    two steps, and the command still changes by at most comfort_jerk per second from there."""
    from sumo_uasmpc.sim.vehicle import TrackerParams

    tp = TrackerParams()
    ego = EgoVehicle(P, VehicleState.from_center(np.zeros(2), 0.0, 6.0, P))
    for _ in range(60):  # brake at 3 m/s^2 until the car stands
        ego.drive(_straight_plan(ego.state.center(P)[0], ego.state.speed, -3.0), 0.3)
        if ego.state.speed == 0.0:
            break
    assert ego.state.speed == 0.0 and ego.tracker._last_accel < -2.0
    commands, speeds = [], []
    for _ in range(10):
        ego.drive(_straight_plan(ego.state.center(P)[0], ego.state.speed, 1.5), 0.3)
        commands.append(ego.tracker._last_accel)
        speeds.append(ego.state.speed)
    assert speeds[1] > 0.0
    assert 0.0 < commands[0] <= tp.comfort_jerk * 0.1 + 1e-12
    assert np.all(np.abs(np.diff(commands)) <= tp.comfort_jerk * 0.1 + 1e-12)
