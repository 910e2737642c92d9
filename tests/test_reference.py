"""Reference route and reference trajectory: geometry, the paper's waypoints, the speed profile."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sumo_uasmpc.planning.reference import (DEFAULT_SMOOTHING, WIDEN_TO, RoutePath, reference_trajectory,
                                            speed_profile, waypoints)
from sumo_uasmpc.types import EgoState, Horizon

SHORT, LONG = Horizon.named("short"), Horizon.named("long")


def straight(length: float = 500.0) -> RoutePath:
    return RoutePath(np.array([[0.0, 0.0], [length, 0.0]]))


def l_shape(smoothing: float = 0.0) -> RoutePath:
    """East 100 m, then north 100 m, with SUMO-style duplicated junction points.

    Unsmoothed by default (smoothing is on by default in RoutePath): the geometry tests below
    check exact arc lengths, vertices and piecewise-constant headings of the raw polyline."""
    return RoutePath.from_lane_shapes([
        np.array([[0.0, 0.0], [50.0, 0.0], [100.0, 0.0]]),
        np.array([[100.0, 0.0], [100.0, 0.0002], [100.0, 100.0]]),
    ], smoothing=smoothing)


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
    # The cleaning is checked on raw_points (points is the smoothed, resampled polyline now);
    # smoothing keeps both end points exactly.
    np.testing.assert_allclose(path.raw_points[-1], [10.0005, 0.0])
    assert len(path.raw_points) == 2
    np.testing.assert_allclose(path.points[[0, -1]], [[0.0, 0.0], [10.0005, 0.0]], atol=1e-12)
    assert len(RoutePath(path.raw_points, smoothing=0.0).points) == 2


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
    # Unsmoothed: the expected arc lengths are those of the raw hairpin (smoothing shortens it).
    path = RoutePath(np.array([[0.0, 0.0], [200.0, 0.0], [200.0, 1.0], [0.0, 1.0]]), smoothing=0.0)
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


def test_project_many_equals_one_projection_per_point():
    """The vectorised searches give exactly the arc lengths (and Frenet offsets) of one
    ``project`` (``frenet``) per point, with
    and without a hint (the hairpin: the hint decides the pass), and rejects bad input."""
    path = RoutePath(np.array([[0.0, 0.0], [200.0, 0.0], [200.0, 1.0], [0.0, 1.0]]), smoothing=0.0)
    rng = np.random.default_rng(1)
    pts = np.c_[rng.uniform(-10, 210, 40), rng.uniform(-3, 4, 40)]
    for hint, window in ((None, 30.0), (48.0, 30.0), (349.0, 80.0), (-100.0, 60.0)):
        np.testing.assert_array_equal(path.project_many(pts, s_hint=hint, window=window),
                                      [path.project(p, s_hint=hint, window=window) for p in pts])
        s, d = path.frenet_many(pts, s_hint=hint, window=window)
        np.testing.assert_array_equal(np.c_[s, d], [path.frenet(p, s_hint=hint, window=window) for p in pts])
    assert path.project_many(np.zeros((0, 2))).shape == (0,)
    assert all(a.shape == (0,) for a in path.frenet_many(np.zeros((0, 2))))
    for bad in (np.zeros(2), np.zeros((3, 3)), np.array([[0.0, np.nan]])):
        with pytest.raises(ValueError, match="project_many"):
            path.project_many(bad)
        with pytest.raises(ValueError, match="frenet_many"):
            path.frenet_many(bad)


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
    expected = np.minimum(5.0 + 2.0 * 0.8 * (np.arange(1, 11) - 0.5), 12.0)  # 5.8, 7.4, ..., 12 (interval means)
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
    np.testing.assert_allclose(speeds, np.maximum(15.0 - 0.9 * (np.arange(1, 11) - 0.5), 10.0), atol=1e-9)


def test_reference_is_on_the_path_around_a_corner():
    path = l_shape()
    # Curvature cap off: this checks the projection mechanics at a constant 10 m/s through the
    # (sharp, unsmoothed) corner; slowing down for curves is tested below.
    ref = reference_trajectory(path, ego_at(80.0, -1.0, 10.0), LONG, desired_speed=10.0, speed_limit=13.0,
                               max_lateral_accel=math.inf)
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
    assert ref.velocities[0, 0] == pytest.approx(0.15) and np.all(ref.velocities[:, 0] > 0)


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
    assert v[0] - v0 <= 2.0 * 0.3 / 2 + 1e-9  # the first interval's mean speed: half a step
    # Braking is bounded except, unavoidably, on the first step when the end is too close.
    assert np.all(np.diff(v) >= -3.0 * 0.3 - 1e-9)
    if remaining >= 400.0:  # far from the end (> 12 s * 13 m/s + braking) the profile is free
        np.testing.assert_allclose(v, np.clip(v0 + np.sign(12.0 - v0) * (np.arange(1, 41) - 0.5) *
                                              np.where(v0 < 12.0, 0.6, 0.9), min(v0, 12.0), max(v0, 12.0)))
    if remaining <= 55.0:  # the horizon (12 s) is long enough to arrive and stop
        assert v[-1] == 0.0 and v.sum() * h.dt == pytest.approx(remaining)


# --- smoothing, curvature, speed caps -------------------------------------------------------

A_LAT, DECEL = 2.5, 3.0


def curve_shapes(points_on_arc: int, radius: float = 10.0) -> list[np.ndarray]:
    """Lane shapes of an L-shaped route: east 100 m, a left turn of ``radius`` [m] (centre
    (100, radius)) given by ``points_on_arc`` points, then north 100 m; consecutive shapes
    repeat their junction point as SUMO's do. 91 points: a smooth arc; 5 points: like SUMO's
    internal junction lanes (default internal-link-detail 5), coarse chords with 11-22 deg
    heading jumps at their vertices."""
    th = np.linspace(-math.pi / 2, 0.0, points_on_arc)
    arc = np.c_[100.0 + radius * np.cos(th), radius + radius * np.sin(th)]
    return [np.array([[0.0, 0.0], [50.0, 0.0], [100.0, 0.0]]), arc,
            np.array([[100.0 + radius, radius], [100.0 + radius, 60.0], [100.0 + radius, 110.0]])]


ARC_START, ARC_END = 100.0, 100.0 + math.pi * 5.0  # raw arc lengths of the 10 m arc
BLEND = DEFAULT_SMOOTHING + 0.25  # the smoothing blends the curvature within this of the arc ends


def raw_distance(path: RoutePath, pts: np.ndarray) -> np.ndarray:
    raw = RoutePath(path.raw_points, smoothing=0.0)
    return np.array([abs(raw.frenet(p)[1]) for p in pts])


def max_heading_step(path: RoutePath, step: float = 0.1) -> float:
    h = np.unwrap(path.heading_at(np.arange(0.0, path.length, step)))
    return float(np.max(np.abs(np.diff(h))))


def ego_on(path: RoutePath, s: float, speed: float) -> EgoState:
    return ego_at(*path.point_at(s), speed, heading=path.heading_at(s))


def chord_lateral_accel(ref) -> np.ndarray:
    """|v_k x v_{k+1}| / (|v_mid| dt): the lateral acceleration of the reference's chords."""
    v = ref.velocities
    vm = 0.5 * (v[1:] + v[:-1])
    n = np.linalg.norm(vm, axis=1)
    cross = v[:-1, 0] * v[1:, 1] - v[:-1, 1] * v[1:, 0]
    return np.abs(cross[n > 1e-6]) / (n[n > 1e-6] * ref.dt)


@pytest.mark.parametrize("shapes,bound", [(curve_shapes(91), 0.03), (curve_shapes(5), 0.06),
                                          ([np.array([[0.0, 0.0], [100.0, 0.0]]),
                                            np.array([[100.0, 0.0], [100.0, 100.0]])], 0.3)],
                         ids=["arc", "sumo_like", "sharp_corner"])
def test_smoothing_stays_close_keeps_the_ends_and_makes_headings_continuous(shapes, bound):
    path = RoutePath.from_lane_shapes(shapes)
    raw = RoutePath.from_lane_shapes(shapes, smoothing=0.0)
    # <= 0.3 m on arcs and SUMO-like corners; about W / 6 = 0.46 m on a sharp 90 deg vertex.
    assert np.max(raw_distance(path, path.points)) <= (0.3 if len(shapes) == 3 else DEFAULT_SMOOTHING / 6 + 0.01)
    np.testing.assert_allclose(path.points[[0, -1]], raw.points[[0, -1]], atol=1e-12)
    assert path.length == pytest.approx(raw.length, abs=1.0)  # corners are cut
    assert np.all(np.diff(path.s) > 0)
    # Heading change per 0.1 m: small (the 10 m arc turns 0.01 rad per 0.1 m), where the raw
    # SUMO-like and sharp corners jump by 0.2-1.6 rad at their vertices.
    assert max_heading_step(path) <= bound
    if len(shapes) == 2 or len(shapes[1]) == 5:
        assert max_heading_step(raw) > 0.35
    # Far from the corner the smoothed path is the raw one.
    for p in raw.point_at(np.array([30.0, raw.length - 30.0])):
        assert path.frenet(p)[1] == pytest.approx(0.0, abs=1e-9)


LANE_SHIFT = [np.array([[0.0, 0.0], [100.0, 0.0]]), np.array([[100.0, 0.0], [103.0, -3.3]]),
              np.array([[103.0, -3.3], [200.0, -3.3]])]  # a lane shift of 3.3 m in 3 m, as in old SUMO nets


@pytest.mark.parametrize("shapes,radius", [(curve_shapes(5, radius=2.5), 2.5), (LANE_SHIFT, None),
                                           ([np.array([[0.0, 0.0], [100.0, 0.0]]),
                                             np.array([[100.0, 0.0], [100.0, 100.0]])], 0.0)],
                         ids=["tight_corner", "lane_shift", "sharp_vertex"])
def test_turns_tighter_than_the_car_are_spread_out_and_the_rest_is_unchanged(shapes, radius):
    """With ``max_curvature``, a corner of 2.5 m radius, a 90 deg vertex and a 3.3 m lane shift
    in 3 m (each far tighter than a car's 4.25 m turning circle after the default smoothing)
    become paths the car can drive, while everything beyond the wider kernels' reach is the
    default path point for point."""
    limit = 0.2  # [1/m] (the closed loop passes the default car's 1 / 4.25 m)
    base = RoutePath.from_lane_shapes(shapes)
    wide = RoutePath.from_lane_shapes(shapes, max_curvature=limit)
    fine = np.arange(0.0, wide.length, 0.05)
    assert np.max(base.curvature(np.arange(0.0, base.length, 0.05))) > 1.3 * limit
    assert np.max(wide.curvature(fine)) <= WIDEN_TO * limit * 1.05
    assert max_heading_step(wide) <= 1.1 * limit * 0.25  # no jumps: at most kappa x the 0.25 m spacing
    np.testing.assert_allclose(wide.points[[0, -1]], base.points[[0, -1]], atol=1e-12)
    # beyond 2 x 16.75 m of the kink (reach and ramp of the widest kernel) nothing moved
    for x in (10.0, 40.0):
        assert wide.frenet(base.point_at(x))[1] == pytest.approx(0.0, abs=1e-9)
        assert wide.frenet(base.point_at(base.length - x))[1] == pytest.approx(0.0, abs=1e-9)
    # The moving average cuts a corner inwards: at a 90 deg vertex any path of curvature
    # <= 0.2 /m passes at least 5 (sqrt 2 - 1) = 2.07 m from the vertex, at the 2.5 m corner
    # 1.04 m; this one 2.5 and 2.3 m. The lane shift is spread out within 0.6 m of the lanes.
    assert np.max(raw_distance(wide, wide.point_at(fine[::5]))) < (0.7 if radius is None else 2.6)


def test_a_bound_the_route_meets_changes_nothing():
    """Turns of 10 m and 5.5 m radius (0.1 and 0.18 /m) under a 0.2 /m bound: the very same
    polyline (a turn the car can drive is not widened)."""
    for shapes in (curve_shapes(91), curve_shapes(5), curve_shapes(91, radius=5.5)):
        base = RoutePath.from_lane_shapes(shapes)
        same = RoutePath.from_lane_shapes(shapes, max_curvature=0.2)
        assert np.array_equal(base.points, same.points) and np.array_equal(base.s, same.s)
    with pytest.raises(ValueError, match="max_curvature"):
        RoutePath.from_lane_shapes(curve_shapes(5), max_curvature=0.0)


def test_curvature_of_an_arc_and_of_straights():
    path = RoutePath.from_lane_shapes(curve_shapes(91))
    inner = np.linspace(ARC_START + BLEND, ARC_END - BLEND, 50)
    np.testing.assert_allclose(path.curvature(inner), 0.1, rtol=0.02)
    np.testing.assert_allclose(path.curvature(np.r_[0.0, 50.0, 95.0, ARC_END + 5.0, path.length]), 0.0, atol=1e-9)
    # The cap is sqrt(a_lat / kappa) on the arc, from before the full curvature is reached
    # (conservative), and inf-like on straights.
    cap = path.speed_cap(np.r_[ARC_START + BLEND - 0.5, inner, 50.0], max_lateral_accel=A_LAT)
    assert np.all(cap[:-1] <= math.sqrt(A_LAT / 0.1) * 1.01) and cap[-1] > 100.0
    assert path.speed_cap(ARC_START + 5.0, max_lateral_accel=math.inf) == math.inf
    # Short segments (here a 1 mm-spaced run) do not inflate the curvature: turns add up.
    fine = RoutePath(np.r_[[[0.0, 0.0]], np.c_[np.linspace(10, 10.01, 11), np.zeros(11)], [[20.0, 0.0]]],
                     smoothing=0.0)
    assert np.max(fine.curvature(np.linspace(0, 20, 201))) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("points_on_arc", [91, 5])
@pytest.mark.parametrize("horizon", [SHORT, LONG], ids=["short", "long"])
def test_closed_loop_slows_down_before_the_curve(points_on_arc, horizon):
    """Receding horizon: from 13 m/s, the ego moves one step along its reference each time."""
    path = RoutePath.from_lane_shapes(curve_shapes(points_on_arc))
    s, v, log = 0.0, 13.0, []
    while s < ARC_END + 20.0:
        ref = reference_trajectory(path, ego_on(path, s, v), horizon, desired_speed=13.0, speed_limit=13.89,
                                   s_hint=s, max_decel=DECEL, max_lateral_accel=A_LAT)
        assert np.all(chord_lateral_accel(ref) <= 1.1 * A_LAT)
        s_next = path.project(ref.positions[1], s_hint=s)
        v_step = (s_next - s) / horizon.dt
        # Every step at or below the cap over its whole interval (the cap grid is 0.5 m).
        seg = np.linspace(s, s_next, 20)
        assert v_step <= np.min(path.speed_cap(seg, A_LAT)) + 1e-6
        log.append((s, v, v_step))
        s, v = s_next, v_step
    log = np.array(log)
    assert np.all(np.diff(log[:, 1]) >= -DECEL * horizon.dt - 1e-9)  # braking bounded throughout
    # Steps overlapping the arc's inner part (where the smoothed curvature is the full 0.1/m;
    # nearer the arc ends the smoothing blends it with the straights').
    on_arc = (log[:, 0] + log[:, 2] * horizon.dt > ARC_START + BLEND) & (log[:, 0] < ARC_END - BLEND)
    assert on_arc.sum() >= 2 and np.all(log[on_arc, 2] <= math.sqrt(A_LAT / 0.1) * 1.03)
    before = log[:, 0] + log[:, 2] * horizon.dt < ARC_START - 1.0
    assert log[before, 2].min() < 13.0 - DECEL * horizon.dt  # the slowing down starts before the arc
    assert log[-1, 2] > log[on_arc, 2].max()  # ...and it speeds up again after it


def test_a_single_reference_anticipates_the_curve():
    path = RoutePath.from_lane_shapes(curve_shapes(91))
    ref = reference_trajectory(path, ego_on(path, 60.0, 13.0), LONG, desired_speed=13.0, speed_limit=13.89)
    s = [60.0]
    for p in ref.positions[1:]:
        s.append(path.project(p, s_hint=s[-1], window=12.0))
    s = np.array(s)
    v = np.diff(s) / LONG.dt
    assert np.all(np.diff(np.r_[13.0, v]) >= -3.0 * 0.8 - 1e-6)  # default max_decel
    # Steps overlapping the arc's inner part (where the smoothed curvature is the full 0.1/m).
    in_arc = (s[1:] > ARC_START + BLEND) & (s[:-1] < ARC_END - BLEND)
    assert in_arc.any() and np.all(v[in_arc] <= math.sqrt(2.5 / 0.1) * 1.01)  # default max_lateral_accel
    assert v[1] < 13.0 and s[2] < ARC_START - 10.0  # braking well before the arc
    # Without the cap (the old behaviour) it drives through at 13 m/s.
    ref = reference_trajectory(path, ego_on(path, 60.0, 13.0), LONG, desired_speed=13.0, speed_limit=13.89,
                               max_lateral_accel=math.inf)
    np.testing.assert_allclose(np.linalg.norm(ref.velocities[:3], axis=1), 13.0)


def test_speed_limits_along_the_path_are_anticipated():
    shapes = [np.array([[0.0, 0.0], [100.0, 0.0]]), np.array([[100.0, 0.0], [300.0, 0.0]])]
    path = RoutePath.from_lane_shapes(shapes, speed_limits=[13.89, 8.33])
    assert path.speed_cap(50.0) == pytest.approx(13.89) and path.speed_cap(150.0) == pytest.approx(8.33)
    same = RoutePath(np.concatenate(shapes), speed_limits=np.r_[13.89, 13.89, 8.33, 8.33])
    assert same.speed_cap(150.0) == pytest.approx(8.33)
    s, v = 20.0, 13.89
    for _ in range(30):
        ref = reference_trajectory(path, ego_at(s, 0.0, v), SHORT, desired_speed=20.0, speed_limit=13.89)
        v_new = (ref.positions[1, 0] - s) / SHORT.dt
        assert v_new >= v - 3.0 * 0.3 - 1e-9
        if s + v_new * SHORT.dt > 100.0 - 0.5:  # the step reaches the slower lane (cap cells 0.5 m)
            assert v_new <= 8.33 + 1e-9
        s, v = s + v_new * SHORT.dt, v_new
    assert s > 100.0 and v == pytest.approx(8.33)


@pytest.mark.parametrize("kwargs", [dict(speed_limits=[10.0, 10.0]), dict(speed_limits=[10.0, 0.0, 10.0]),
                                    dict(smoothing=-1.0), dict(smoothing=math.nan)])
def test_bad_speed_limits_and_smoothing_are_rejected(kwargs):
    with pytest.raises(ValueError, match="RoutePath"):
        RoutePath(np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]]), **kwargs)
    with pytest.raises(ValueError, match="reference_trajectory"):
        reference_trajectory(straight(), ego_at(0.0, 0.0, 5.0), SHORT, desired_speed=10.0, speed_limit=13.0,
                             max_lateral_accel=0.0)


def test_old_call_forms_still_work():
    path = RoutePath(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]), 1e-3)  # positional min_segment
    assert path.min_segment == 1e-3 and path.smoothing > 0
    ref = reference_trajectory(path, ego_at(0.0, 0.0, 1.0), SHORT, 2.0, 5.0)
    assert ref.positions.shape == (11, 2)
    assert speed_profile(5.0, 100.0, SHORT, 10.0, 13.0, 2.0, 3.0).shape == (10,)


@pytest.mark.parametrize("dt,dv", [(0.3, 0.9), (0.8, 2.4), (0.1, 0.2)])
def test_max_speed_for_cap_is_the_exact_staircase_bound(dt, dv):
    from sumo_uasmpc.planning.reference import _max_speed_for_cap

    rng = np.random.default_rng(1)
    d, c = rng.uniform(0, 80, 300), np.r_[np.zeros(100), rng.uniform(0, 15, 200)]
    d[:10] = 0.0
    v = _max_speed_for_cap(d, c, dt, dv)

    def fast_distance(v0, cap):  # distance covered by the steps faster than the cap
        k = np.arange(0, int(v0 / dv) + 2)
        steps = v0 - k * dv
        return dt * steps[steps > cap + 1e-12].sum()

    assert np.all(v >= c)
    for vi, di, ci in zip(v, d, c):
        assert fast_distance(vi, ci) <= di + 1e-9  # feasible
        assert fast_distance(vi + 1e-6, ci) > di  # and the largest
    # cap = 0 is the route-end stop of the original closed form.
    r = d[:100]
    m = np.floor((np.sqrt(1.0 + 8.0 * r / (dt * dv)) - 1.0) / 2.0)
    np.testing.assert_allclose(v[:100], r / (dt * (m + 1.0)) + dv * m / 2.0, atol=1e-9)


def test_stop_at_brings_the_reference_to_a_standstill_before_the_stop_line():
    """A red light's stop line 40 m ahead: the reference stops there, like at the route end."""
    pts = np.array([[0.0, 0.0], [300.0, 0.0]])
    path = RoutePath(pts, smoothing=0.0)
    ego = EgoState(position=np.array([10.0, 0.0]), velocity=np.array([10.0, 0.0]), heading=0.0, speed=10.0)
    hz = Horizon(0.8, 10)
    free = reference_trajectory(path, ego, hz, desired_speed=10.0, speed_limit=13.9)
    stop = reference_trajectory(path, ego, hz, desired_speed=10.0, speed_limit=13.9, stop_at=50.0)
    assert free.positions[-1, 0] > 80.0
    assert stop.positions[:, 0].max() <= 50.0 + 1e-9
    np.testing.assert_allclose(stop.velocities[-1], 0.0, atol=1e-9)
    # braking no harder than the default 3 m/s^2 (the line is beyond the braking distance)
    speeds = np.linalg.norm(stop.velocities, axis=1)
    assert np.all(np.diff(np.concatenate(([10.0], speeds))) >= -3.0 * hz.dt - 1e-9)
    # a stop line behind the ego (already passed) does not move the reference backwards
    passed = reference_trajectory(path, ego, hz, desired_speed=10.0, speed_limit=13.9, stop_at=5.0)
    assert np.all(np.diff(passed.positions[:, 0]) >= 0)


def test_a_red_light_is_approached_gently_not_at_the_last_moment():
    """``stop_decel``: the reference stops at the line braking at d = max(stop_decel, v^2 / 2D)
    instead of gaining or holding speed and braking at max_decel late. From 2.6 m/s, 20.5 m
    before the line, the default profile accelerates to 6.6 m/s and brakes at 3 m/s^2 (what
    jerked past nuPlan's comfort bound at netgenerate's signalised grids); with stop_decel 1.5
    it tops out lower and brakes at 1.5. From 12 m/s, 40 m before the line (v^2 / 2D = 1.8), it
    brakes at once at that constant rate."""
    path = RoutePath(np.array([[0.0, 0.0], [300.0, 0.0]]), smoothing=0.0)
    hz = Horizon(0.8, 10)

    def profile(v0, stop, **kw):
        ego = EgoState(position=np.array([10.0, 0.0]), velocity=np.array([v0, 0.0]), heading=0.0, speed=v0)
        ref = reference_trajectory(path, ego, hz, desired_speed=13.9, speed_limit=13.9, stop_at=stop, **kw)
        speeds = np.linalg.norm(ref.velocities, axis=1)
        return ref, speeds, np.diff(speeds) / hz.dt

    ref, late, dv_late = profile(2.6, 30.5)
    assert late.max() > 6.5 and dv_late.min() == pytest.approx(-3.0)
    ref, gentle, dv = profile(2.6, 30.5, stop_decel=1.5)
    assert gentle.max() < 6.0 and dv.min() >= -1.5 - 1e-9  # lower top speed, gentle braking
    assert ref.positions[-1, 0] == pytest.approx(30.5) and gentle[-1] == 0.0  # still stops at the line
    ref, fast, dv = profile(12.0, 50.0, stop_decel=1.5)
    assert np.all(dv[:7] == pytest.approx(-1.8, abs=0.01))  # 12^2 / (2 * 40) from the first step
    assert ref.positions[-1, 0] == pytest.approx(50.0) and fast[0] < 12.0
    _, held, _ = profile(12.0, 50.0)
    assert held[0] > 12.0  # the default first gains speed towards the limit
    # stop_decel at or above max_decel changes nothing; without stop_at it is ignored
    base, _, _ = profile(8.0, 60.0)
    np.testing.assert_array_equal(profile(8.0, 60.0, stop_decel=3.0)[0].positions, base.positions)
    np.testing.assert_array_equal(profile(8.0, None, stop_decel=1.5)[0].positions, profile(8.0, None)[0].positions)


def _agent(aid, x, y, heading=0.0, speed=0.0, length=4.5, width=1.8):
    from sumo_uasmpc.types import AgentState

    v = speed * np.array([math.cos(heading), math.sin(heading)])
    return AgentState(aid, np.array([x, y]), v, heading=heading, speed=speed, length=length, width=width)


def test_leader_stop_point_follows_in_lane_agents_only():
    from sumo_uasmpc.planning.rules import LEADER_BRAKE, LEADER_GAP, followers, is_follower, leader_stop_point

    path = RoutePath(np.array([[0.0, 0.0], [300.0, 0.0]]), smoothing=0.0)
    ego = EgoState(position=np.array([50.0, 0.0]), velocity=np.array([10.0, 0.0]), heading=0.0, speed=10.0)
    hz = Horizon(0.3, 10)
    stopped = _agent("stopped", 80.0, 0.3)
    moving = _agent("moving", 70.0, -0.2, speed=8.0)
    oncoming = _agent("oncoming", 60.0, -3.5, heading=math.pi, speed=10.0)   # other lane
    crossing = _agent("crossing", 65.0, 0.0, heading=math.pi / 2, speed=5.0)  # not a leader
    behind = _agent("behind", 40.0, 0.1, speed=12.0)
    half = (ego.length + 4.5) / 2
    # a stopped leader: stand LEADER_GAP behind it
    assert leader_stop_point(path, 50.0, ego, [stopped], hz) == pytest.approx(80.0 - half - LEADER_GAP)
    # a moving leader: its braking point, so the nearer stop of the two wins here
    expect = 70.0 + 8.0 ** 2 / (2 * LEADER_BRAKE) - half - LEADER_GAP
    assert leader_stop_point(path, 50.0, ego, [stopped, moving], hz) == pytest.approx(expect)
    assert leader_stop_point(path, 50.0, ego, [oncoming, crossing, behind], hz) is None
    assert is_follower(path, 50.0, ego, behind)
    assert not any(is_follower(path, 50.0, ego, a) for a in (stopped, moving, oncoming, crossing))
    everyone = [stopped, moving, oncoming, crossing, behind]
    assert followers(path, 50.0, ego, everyone) == [False, False, False, False, True]
    assert followers(path, 50.0, ego, []) == []


def test_a_car_standing_at_an_angle_half_out_of_its_lane_is_a_leader():
    """A car standing in a signal queue at 38 degrees to the ego's lane, its centre 1.82 m to
    the side (netgenerate's spider network): its rectangle reaches across the ego's path, so
    the reference stops behind it (the constant-velocity ego at 8 s ran into it when only the
    keep-out constraint, checked every 0.8 s, stood in the way). The same car aligned with the
    lane at 1.82 m is beside the ego's lane, not in it; at 38 degrees and 3.1 m it is clear;
    moving, it counts by its width only."""
    from sumo_uasmpc.planning.rules import LEADER_GAP, leader_stop_point

    path = RoutePath(np.array([[0.0, 0.0], [300.0, 0.0]]), smoothing=0.0)
    ego = EgoState(position=np.array([50.0, 0.0]), velocity=np.array([8.0, 0.0]), heading=0.0, speed=8.0)
    hz = Horizon(0.8, 10)
    half = (ego.length + 4.5) / 2
    angled = _agent("angled", 80.0, -1.82, heading=-0.66)
    assert leader_stop_point(path, 50.0, ego, [angled], hz) == pytest.approx(80.0 - half - LEADER_GAP)
    assert leader_stop_point(path, 50.0, ego, [_agent("aligned", 80.0, -1.82)], hz) is None
    # reach towards the path at 38 deg: (4.5 sin + 1.8 cos) / 2 = 2.09 m, plus the ego's 0.9
    assert leader_stop_point(path, 50.0, ego, [_agent("near", 80.0, -2.9, heading=-0.66)], hz) is not None
    assert leader_stop_point(path, 50.0, ego, [_agent("clear", 80.0, -3.1, heading=-0.66)], hz) is None
    # moving at that angle (merging, circulating) it is the planner's to avoid, as before
    assert leader_stop_point(path, 50.0, ego, [_agent("merging", 80.0, -1.82, heading=-0.66, speed=5.0)], hz) is None


def test_the_envelope_in_plain_floats_equals_the_vectorised_one():
    """``speed_profile``'s step-by-step envelope (plain floats, a few caps) is ``_envelope``
    at one distance, to the bit: random caps (some passed, some of 0), both horizons' dt."""
    from sumo_uasmpc.planning.reference import _envelope, _envelope_at

    rng = np.random.default_rng(5)
    for _ in range(3000):
        k = int(rng.integers(0, 13))
        lo = np.sort(rng.uniform(0.0, 80.0, k))
        hi = lo + rng.uniform(0.0, 20.0, k)
        cap = rng.uniform(0.0, 15.0, k) * (rng.uniform(size=k) > 0.2)
        dt = float(rng.choice([0.3, 0.8]))
        dv = float(rng.uniform(0.5, 3.0)) * dt
        x = float(rng.uniform(-5.0, 100.0))
        want = float(_envelope(np.array([x]), (lo, hi, cap), dt, dv)[0])
        got = _envelope_at(x, list(zip(lo.tolist(), hi.tolist(), cap.tolist())), dt, dv)
        assert got == want or (math.isinf(got) and math.isinf(want))
