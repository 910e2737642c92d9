"""Reference route and reference trajectory: geometry, the paper's waypoints, the speed profile."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sumo_uasmpc.planning.reference import RoutePath, reference_trajectory, speed_profile, waypoints
from sumo_uasmpc.types import EgoState, Horizon

SHORT, LONG = Horizon.named("short"), Horizon.named("long")


def straight(length: float = 500.0) -> RoutePath:
    return RoutePath(np.array([[0.0, 0.0], [length, 0.0]]))


def l_shape() -> RoutePath:
    """East 100 m, then north 100 m, with SUMO-style duplicated junction points."""
    return RoutePath.from_lane_shapes([
        np.array([[0.0, 0.0], [50.0, 0.0], [100.0, 0.0]]),
        np.array([[100.0, 0.0], [100.0, 0.0002], [100.0, 100.0]]),
    ])


def ego_at(x: float, y: float, speed: float, heading: float = 0.0) -> EgoState:
    v = speed * np.array([math.cos(heading), math.sin(heading)])
    return EgoState(position=np.array([x, y]), velocity=v, heading=heading, speed=speed)


def on_path(path: RoutePath, pts: np.ndarray, tol: float = 1e-9) -> bool:
    return all(abs(path.frenet(p)[1]) < tol and math.dist(path.point_at(path.project(p)), p) < tol for p in pts)


# --- RoutePath ------------------------------------------------------------------------------

def test_cleaning_removes_duplicates_and_tiny_segments():
    path = l_shape()
    np.testing.assert_allclose(path.points, [[0, 0], [50, 0], [100, 0], [100, 100]])
    assert path.length == pytest.approx(200.0)
    np.testing.assert_allclose(path.s, [0, 50, 100, 200])
    assert np.all(np.diff(path.s) > 0)


def test_cleaning_keeps_the_last_point():
    path = RoutePath(np.array([[0.0, 0.0], [10.0, 0.0], [10.0005, 0.0]]))
    np.testing.assert_allclose(path.points[-1], [10.0005, 0.0])
    assert len(path.points) == 2


@pytest.mark.parametrize("pts", [[[0.0, 0.0]], [[1.0, 1.0], [1.0, 1.0], [1.0, 1.0005]],
                                 [[0.0, 0.0], [np.nan, 1.0]], [[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]])
def test_bad_polylines_are_rejected(pts):
    with pytest.raises(ValueError, match="RoutePath"):
        RoutePath(np.array(pts))


def test_projection_on_l_shaped_route():
    path = l_shape()
    assert path.project(np.array([30.0, 4.0])) == pytest.approx(30.0)
    assert path.project(np.array([103.0, 40.0])) == pytest.approx(140.0)
    assert path.project(np.array([110.0, -10.0])) == pytest.approx(100.0)  # outside the corner
    assert path.project(np.array([-5.0, 1.0])) == pytest.approx(0.0)  # before the start
    assert path.project(np.array([100.0, 150.0])) == pytest.approx(200.0)  # past the end
    s, d = path.frenet(np.array([30.0, 4.0]))
    assert (s, d) == pytest.approx((30.0, 4.0))  # left of an eastbound path is +y
    s, d = path.frenet(np.array([103.0, 40.0]))
    assert (s, d) == pytest.approx((140.0, -3.0))  # right of a northbound path is +x


def test_point_at_and_heading_at_on_l_shaped_route():
    path = l_shape()
    np.testing.assert_allclose(path.point_at(np.array([0.0, 75.0, 100.0, 150.0, 200.0])),
                               [[0, 0], [75, 0], [100, 0], [100, 50], [100, 100]])
    np.testing.assert_allclose(path.point_at(-3.0), [0, 0])
    np.testing.assert_allclose(path.point_at(1e6), [100, 100])
    np.testing.assert_allclose(path.heading_at(np.array([10.0, 99.9, 100.0, 200.0])),
                               [0, 0, math.pi / 2, math.pi / 2])  # a vertex takes the next segment
    assert isinstance(path.heading_at(10.0), float)
    assert path.point_at(np.zeros((3, 4))).shape == (3, 4, 2)


def test_projection_with_hint_does_not_snap_to_the_other_pass():
    # Out east along y = 0, U-turn, back west along y = 1: both passes are close to y = 0.4.
    path = RoutePath(np.array([[0.0, 0.0], [200.0, 0.0], [200.0, 1.0], [0.0, 1.0]]))
    p = np.array([50.0, 0.6])  # nearer the return pass (s = 351) than the outward one (s = 50)
    assert path.project(p) == pytest.approx(351.0)
    assert path.project(p, s_hint=48.0) == pytest.approx(50.0)
    assert path.project(p, s_hint=349.0) == pytest.approx(351.0)
    assert path.project(p, s_hint=-100.0, window=60.0) == pytest.approx(50.0)  # hint clamped


def test_projection_agrees_with_brute_force_on_a_curve():
    theta = np.linspace(0, math.pi, 400)
    path = RoutePath(np.c_[50 * np.cos(theta), 50 * np.sin(theta)])
    dense = path.point_at(np.linspace(0, path.length, 200001))
    rng = np.random.default_rng(0)
    for p in rng.uniform(-60, 60, size=(20, 2)):
        s = path.project(p)
        best = np.min(np.linalg.norm(dense - p, axis=1))
        assert np.linalg.norm(path.point_at(s) - p) <= best + 1e-6


# --- waypoints ------------------------------------------------------------------------------

def test_waypoints_on_a_long_route_are_the_paper_1000_points_100_m_ahead():
    path = l_shape()
    wp = waypoints(path, 60.0)
    assert wp.shape == (1000, 2)
    np.testing.assert_allclose(np.cumsum(np.r_[0.0, np.full(999, 0.1)]) + 60.0,
                               [path.project(p, s_hint=60.0 + 0.1 * i) for i, p in enumerate(wp)], atol=1e-9)
    np.testing.assert_allclose(wp[0], [60.0, 0.0])
    np.testing.assert_allclose(wp[-1], [100.0, 59.9], atol=1e-9)
    straight_gaps = np.linalg.norm(np.diff(wp[:400], axis=0), axis=1)
    np.testing.assert_allclose(straight_gaps, 0.1, atol=1e-9)
    assert on_path(path, wp[::50])


def test_waypoints_near_the_end_return_the_points_that_exist():
    path = straight(37.5)
    wp = waypoints(path, 10.0)
    assert wp.shape == (276, 2)  # s = 10.0, 10.1, ..., 37.5
    np.testing.assert_allclose(wp[-1], [37.5, 0.0], atol=1e-9)
    np.testing.assert_allclose(np.diff(wp[:, 0]), 0.1, atol=1e-9)
    assert waypoints(path, 37.5).shape == (1, 2)
    assert waypoints(path, 99.0).shape == (1, 2)  # past the end: clamped to the last point
    assert waypoints(straight(50.0), 0.0).shape == (501, 2)


def test_waypoints_arguments_are_validated():
    with pytest.raises(ValueError, match="count"):
        waypoints(straight(), 0.0, count=0)
    with pytest.raises(ValueError, match="spacing"):
        waypoints(straight(), 0.0, spacing=0.0)


# --- reference_trajectory -------------------------------------------------------------------

def test_reference_accelerates_at_the_bounded_rate_to_the_desired_speed():
    ref = reference_trajectory(straight(), ego_at(10.0, 0.5, 5.0), LONG, desired_speed=12.0,
                               speed_limit=13.89, max_accel=2.0)
    assert ref.positions.shape == (11, 2) and ref.velocities.shape == (10, 2)
    np.testing.assert_allclose(ref.positions[0], [10.0, 0.0])  # projection of the ego
    speeds = np.linalg.norm(ref.velocities, axis=1)
    expected = np.minimum(5.0 + 2.0 * 0.8 * np.arange(1, 11), 12.0)  # 6.6, 8.2, ..., 12
    np.testing.assert_allclose(speeds, expected, atol=1e-9)
    assert np.all(np.diff(speeds) <= 2.0 * 0.8 + 1e-9)
    assert ref.desired_speed == 12.0 and ref.speed_limit == 13.89 and ref.dt == 0.8
    assert ref.path.shape == (1000, 2)


def test_reference_never_exceeds_the_speed_limit():
    path = l_shape()
    # Desired above the limit: the target is the limit.
    ref = reference_trajectory(path, ego_at(5.0, 0.0, 8.0), SHORT, desired_speed=30.0, speed_limit=10.0)
    speeds = np.linalg.norm(ref.velocities, axis=1)
    assert np.all(speeds <= 10.0 + 1e-9)
    assert speeds[-1] == pytest.approx(10.0)
    # Ego already above the limit: capped at once.
    ref = reference_trajectory(path, ego_at(5.0, 0.0, 20.0), SHORT, desired_speed=30.0, speed_limit=10.0)
    np.testing.assert_allclose(np.linalg.norm(ref.velocities, axis=1), 10.0, atol=1e-9)
    # Around the corner: chords are shorter than arcs, still within the limit.
    ref = reference_trajectory(path, ego_at(95.0, 0.0, 10.0), SHORT, desired_speed=10.0, speed_limit=10.0)
    assert np.all(np.linalg.norm(ref.velocities, axis=1) <= 10.0 + 1e-9)


def test_reference_slows_down_at_the_bounded_rate_when_desired_is_lower():
    ref = reference_trajectory(straight(), ego_at(0.0, 0.0, 15.0), SHORT, desired_speed=10.0,
                               speed_limit=20.0, max_decel=3.0)
    speeds = np.linalg.norm(ref.velocities, axis=1)
    np.testing.assert_allclose(speeds, np.maximum(15.0 - 0.9 * np.arange(1, 11), 10.0), atol=1e-9)


def test_reference_is_on_the_path_around_a_corner():
    path = l_shape()
    ref = reference_trajectory(path, ego_at(80.0, -1.0, 10.0), LONG, desired_speed=10.0, speed_limit=13.0)
    assert on_path(path, ref.positions)
    s = np.array([path.project(p, s_hint=80.0 + 8.0 * k, window=5.0) for k, p in enumerate(ref.positions)])
    np.testing.assert_allclose(np.diff(s), 8.0, atol=1e-9)  # constant 10 m/s along the arc
    assert ref.positions[-1] == pytest.approx([100.0, 60.0])
    assert on_path(path, ref.path[::100])


def test_reference_velocities_are_the_finite_differences():
    path = l_shape()
    for ego in (ego_at(80.0, -1.0, 10.0), ego_at(190.0, 0.0, 10.0)):
        ref = reference_trajectory(path, ego, SHORT, desired_speed=12.0, speed_limit=13.0)
        np.testing.assert_allclose(ref.velocities, np.diff(ref.positions, axis=0) / SHORT.dt, atol=1e-12)


def test_reference_stops_at_the_route_end_feasibly():
    path = straight(60.0)
    ref = reference_trajectory(path, ego_at(30.0, 0.0, 10.0), LONG, desired_speed=10.0,
                               speed_limit=13.0, max_decel=3.0)
    speeds = np.linalg.norm(ref.velocities, axis=1)
    assert np.all(ref.positions[:, 0] <= 60.0 + 1e-9)
    assert ref.positions[-1] == pytest.approx([60.0, 0.0])  # reaches the end and stays there
    assert speeds[-1] == 0.0 and speeds[0] > 0.0
    assert np.all(np.diff(speeds) >= -3.0 * 0.8 - 1e-9)  # never brakes harder than max_decel
    assert np.all(np.diff(ref.positions[:, 0]) >= 0.0)
    stopped = np.flatnonzero(speeds == 0.0)
    assert np.all(speeds[stopped[0]:] == 0.0)


def test_reference_at_the_route_end_is_stationary():
    path = straight(60.0)
    ref = reference_trajectory(path, ego_at(70.0, 0.0, 10.0), SHORT, desired_speed=10.0, speed_limit=13.0)
    np.testing.assert_allclose(ref.positions, np.tile([60.0, 0.0], (11, 1)))
    np.testing.assert_allclose(ref.velocities, 0.0)
    assert ref.path.shape == (1, 2)


def test_reference_uses_the_speed_along_the_path_and_never_reverses():
    path = straight()
    # Heading 60 deg off the path: the constant-velocity prediction advances at v cos(60 deg).
    ref = reference_trajectory(path, ego_at(10.0, 0.0, 10.0, heading=math.pi / 3), SHORT,
                               desired_speed=5.0, speed_limit=13.0, max_accel=1.0)
    assert np.linalg.norm(ref.velocities[0]) == pytest.approx(5.0)
    # Driving backwards: the reference starts from rest and accelerates forward.
    ref = reference_trajectory(path, ego_at(10.0, 0.0, 3.0, heading=math.pi), SHORT,
                               desired_speed=5.0, speed_limit=13.0, max_accel=1.0)
    assert ref.velocities[0, 0] == pytest.approx(0.3) and np.all(ref.velocities[:, 0] > 0)


def test_reference_with_hint_follows_the_right_pass():
    path = RoutePath(np.array([[0.0, 0.0], [200.0, 0.0], [200.0, 1.0], [0.0, 1.0]]))
    ego = ego_at(50.0, 0.6, 10.0)  # eastbound on the outward pass
    ref = reference_trajectory(path, ego, SHORT, desired_speed=10.0, speed_limit=13.0, s_hint=49.0)
    np.testing.assert_allclose(ref.positions[0], [50.0, 0.0])
    assert ref.positions[-1][0] == pytest.approx(80.0)


@pytest.mark.parametrize("kwargs", [dict(desired_speed=-1.0), dict(speed_limit=0.0),
                                    dict(max_accel=0.0), dict(max_decel=-1.0), dict(speed_limit=math.inf)])
def test_reference_arguments_are_validated(kwargs):
    args = dict(desired_speed=10.0, speed_limit=13.0) | kwargs
    with pytest.raises(ValueError, match="reference_trajectory"):
        reference_trajectory(straight(), ego_at(0.0, 0.0, 5.0), SHORT, **args)


@pytest.mark.parametrize("remaining", [0.0, 0.05, 1.0, 7.3, 20.0, 55.0, 100.0, 400.0])
@pytest.mark.parametrize("v0", [0.0, 4.0, 13.0])
def test_speed_profile_respects_every_bound(remaining, v0):
    h = Horizon(0.3, 40)
    v = speed_profile(v0, remaining, h, target=12.0, speed_limit=13.0, max_accel=2.0, max_decel=3.0)
    assert v.shape == (40,) and np.all(v >= 0) and np.all(v <= 13.0 + 1e-12)
    assert v.sum() * h.dt <= remaining + 1e-9
    prev = np.r_[v0, v[:-1]]
    assert np.all(v - prev <= 2.0 * 0.3 + 1e-9)
    # Braking is bounded except, unavoidably, on the first step when the end is too close.
    assert np.all(np.diff(v) >= -3.0 * 0.3 - 1e-9)
    if remaining >= 400.0:  # far from the end (> 12 s * 13 m/s + braking) the profile is free
        np.testing.assert_allclose(v, np.clip(v0 + np.sign(12.0 - v0) * np.arange(1, 41) *
                                              np.where(v0 < 12.0, 0.6, 0.9), min(v0, 12.0), max(v0, 12.0)))
    if remaining <= 55.0:  # the horizon (12 s) is long enough to arrive and stop
        assert v[-1] == 0.0 and v.sum() * h.dt == pytest.approx(remaining)
