"""The reference swings wide where the car's footprint would leave the road (planning/clearance.py)."""

import math

import numpy as np
import pytest
import shapely

from sumo_uasmpc.planning.clearance import TARGET_M, TRIGGER_M, Footprint, clear_of_road_edges, excursions, footprint_corners
from sumo_uasmpc.planning.reference import RoutePath
from sumo_uasmpc.sim.setup import drivable_geometry
from sumo_uasmpc.sim.vehicle import EgoVehicle, VehicleParams, VehicleState

P = VehicleParams()
CAR = Footprint(P.length, P.width, P.rear_axle_to_center)
KAPPA = P.max_centre_curvature()

# netgenerate's grid corner (grid.length 150, one lane each way; SUMO 1.28): the southbound lane
# turns right into the westbound one on a 1.6 m radius, inside a junction whose polygon ends
# at the corner of the block (446.8, 3.2).
SOUTH = np.array([[448.4, 142.8], [448.4, 3.2]])
TURN = np.array([[448.4, 3.2], [448.3, 2.5], [448.0, 2.0], [447.5, 1.7], [446.8, 1.6]])
WEST = np.array([[446.8, 1.6], [307.2, 1.6]])
NORTH = np.array([[451.6, 3.2], [451.6, 142.8]])
EAST = np.array([[307.2, -1.6], [446.8, -1.6]])
NODE = np.array([[446.8, 3.2], [453.2, 3.2], [452.49, -0.36], [451.6, -1.6], [450.36, -2.49], [448.76, -3.02],
                 [446.8, -3.2]])


def _corner():
    lanes = [("s", SOUTH, 3.2), (":t", TURN, 3.2), ("w", WEST, 3.2), ("n", NORTH, 3.2), ("e", EAST, 3.2)]
    points = np.concatenate([SOUTH, TURN, WEST])
    return points, drivable_geometry(lanes, points, junctions=[NODE])


def _build(pts, lim):
    return RoutePath(pts, speed_limits=lim, max_curvature=KAPPA)


def _end(path):
    return path.length


def test_the_steady_state_footprint_turns_about_the_rear_axle():
    """On a circle of radius R the body's heading is perpendicular to the radius through the
    rear axle, which runs on sqrt(R^2 - b^2) (b: rear axle to centre), inside the centre's."""
    r = 10.0
    a = np.linspace(0.0, 2.0 * math.pi, 400)
    path = RoutePath(np.stack([r * np.cos(a), r * np.sin(a)], 1), smoothing=0.0)
    s = np.linspace(20.0, 40.0, 5)
    c = footprint_corners(path, s, CAR)
    fwd = (c[:, 0] + c[:, 1]) / 2 - (c[:, 2] + c[:, 3]) / 2
    fwd /= np.linalg.norm(fwd, axis=1)[:, None]
    centre = c.mean(1)
    rear_axle = centre - CAR.rear_axle_to_center * fwd
    assert np.allclose(np.linalg.norm(rear_axle, axis=1), math.sqrt(r ** 2 - CAR.rear_axle_to_center ** 2), atol=0.02)
    assert np.allclose(np.einsum("ni,ni->n", rear_axle, fwd), 0.0, atol=0.03)
    assert np.allclose(np.linalg.norm(centre, axis=1), r, atol=0.01)


def _tracked_excursion(path: RoutePath, surface, speed: float = 4.0) -> float:
    """The bicycle and its tracker driving ``path`` at ``speed`` as the loop does (plans of 10
    points 0.3 s apart from the ego's projection): the largest distance [m] of a footprint
    corner outside ``surface`` (from 10 m after the start: the body sticks out of the
    first lane's end before that)."""
    ego = EgoVehicle(P, VehicleState.from_center(path.point_at(np.array([10.0]))[0], float(path.heading_at(10.0)), speed, P))
    worst, s_hint = 0.0, None
    while True:
        st = ego.state
        centre = st.center(P)
        s0, _ = path.frenet(centre, s_hint=s_hint, window=20.0)
        s_hint = s0
        h = np.array([math.cos(st.heading), math.sin(st.heading)])
        n = np.array([-h[1], h[0]])
        corners = [centre + i * P.length / 2 * h + j * P.width / 2 * n for i in (1, -1) for j in (1, -1)]
        worst = max(worst, float(shapely.distance(surface, shapely.points(np.array(corners))).max()))
        if s0 > path.length - 20.0:
            return worst
        plan = np.concatenate([centre[None], path.point_at(s0 + speed * 0.3 * np.arange(1, 11))])
        ego.drive(plan, 0.3)


def test_a_turn_tighter_than_the_body_is_driven_wide_and_stays_on_the_road():
    points, surface = _corner()
    plain = _build(points, None)
    _, out, _ = excursions(plain, surface, CAR)
    assert out.max() > 0.3  # the lane's own path cuts the inner rear corner over the block
    assert _tracked_excursion(plain, surface) > 0.3
    path, bumps = clear_of_road_edges(points, None, _build, surface, CAR, _end)
    assert len(bumps) == 1 and bumps[0].shift > 0  # away from the right-hand (inner) side: left
    _, out, _ = excursions(path, surface, CAR)
    assert out.max() <= TARGET_M
    assert _tracked_excursion(path, surface) < 0.3  # the metric's tolerance
    assert path.curvature(np.linspace(0.0, path.length, 2000)).max() <= KAPPA * 1.05
    # far from the turn the path is the lane's centreline
    far = path.point_at(np.array([20.0, path.length - 20.0]))
    assert np.allclose(far[:, 0][0], 448.4, atol=1e-6) and np.allclose(far[1, 1], 1.6, atol=1e-6)


def test_a_route_whose_footprint_stays_on_the_road_keeps_its_path_point_for_point():
    a = np.linspace(-math.pi / 2, 0.0, 40)
    shape = np.concatenate([np.stack([np.linspace(-80, 0, 20), np.full(20, -20.0)], 1),
                            np.stack([20 * np.cos(a), 20 * np.sin(a)], 1)[1:],
                            np.stack([np.full(20, 20.0), np.linspace(0, 80, 20)], 1)[1:]])
    surface = drivable_geometry([("a", shape, 3.5)], shape)
    limits = np.full(len(shape), 13.9)
    path, bumps = clear_of_road_edges(shape, limits, _build, surface, CAR, _end)
    ref = _build(shape, limits)
    assert bumps == []
    assert np.array_equal(path.points, ref.points)


def test_a_road_too_narrow_for_any_shift_returns_the_least_bad_path():
    """A 1.5 m lane (narrower than the car): every shift leaves the road on one side, the
    function stops at its limit and returns a path no worse than the unshifted one."""
    shape = np.array([[0.0, 0.0], [100.0, 0.0]])
    surface = drivable_geometry([("a", shape, 1.5)], shape)
    plain = _build(shape, None)
    path, _ = clear_of_road_edges(shape, None, _build, surface, CAR, _end)
    assert excursions(path, surface, CAR)[1].max() <= excursions(plain, surface, CAR)[1].max() + 1e-12


@pytest.mark.sumo
def test_a_netgenerate_grid_corner_is_driven_on_the_road(tmp_path, monkeypatch):
    """SUMO end to end: a 3 x 3 netgenerate grid, the ego down the east column and right at
    the corner (C1 -> C0 -> B0) with no other traffic: on the drivable area, arrived."""
    from sumo_fixtures import grid_net, write_routes

    from sumo_uasmpc.config import load_config
    from sumo_uasmpc.sim.loop import run_episode

    monkeypatch.setenv("SUMO_UASMPC_CACHE", str(tmp_path / "cache"))
    net = grid_net(tmp_path)
    routes = write_routes(tmp_path / "empty.rou.xml", [])
    cfg = load_config(None, [
        "scenario.name=null", f"scenario.net={net}", f"scenario.routes=[{routes}]",
        "scenario.ego_route=[C2C1, C1C0, C0B0]", "scenario.ego_depart=0", "scenario.time_limit=60",
        "logging.progress=false", "logging.predictions=false",
    ])
    s = run_episode(cfg).summary
    assert s["termination"] == "arrived"
    assert s["drivable_area_compliance"] == 1.0


def test_a_body_leaving_the_road_on_both_sides_a_few_metres_apart_gets_an_s_shaped_swing():
    """A straight 3.4 m corridor with the right edge pushed in over x 40-44 m and the left over
    x 54-58 m (each 0.3 m into the car's steady-state footprint): the two stretches are 5 m
    apart, within one bump's ramps. The search gives each side its own bump (left, then right)
    and the footprint stays on the road; with one bump for both the requests cancelled and the
    path stayed 0.3 m out (a random netgenerate network's corner at 8 s, docs/reference.md)."""
    road = shapely.box(-10.0, -1.7, 110.0, 1.7)
    road = road.difference(shapely.box(40.0, -1.8, 44.0, -0.6)).difference(shapely.box(54.0, 0.6, 58.0, 1.8))
    pts = np.array([[0.0, 0.0], [100.0, 0.0]])
    build = lambda p, lim: RoutePath(p, speed_limits=lim, max_curvature=1.0 / 4.25)  # noqa: E731
    plain = build(pts, None)
    assert excursions(plain, road, CAR, plain.length)[1].max() == pytest.approx(0.3, abs=1e-6)
    path, bumps = clear_of_road_edges(pts, None, build, road, CAR, lambda p: p.length)
    assert excursions(path, road, CAR, path.length)[1].max() <= TARGET_M
    left = [b for b in bumps if b.shift > 0]
    right = [b for b in bumps if b.shift < 0]
    assert left and right and max(b.hi for b in left) < min(b.lo for b in right)  # left first, then right
