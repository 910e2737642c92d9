"""The SUMO bridge against real libsumo on tiny generated networks.

Physical behaviour is checked, not call sequences: background traffic must react to the injected
ego (a follower brakes, a crossing vehicle waits), injection must be exact, and SUMO errors must
surface as ``SumoError`` without breaking the next episode in the same process.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from sumo_uasmpc.sumo import angles
from sumo_uasmpc.sumo.classes import VCLASS_TO_CLASS, class_of, one_hot
from sumo_uasmpc.types import CLASSES

from sumo_fixtures import cross_net, grid_net, straight_net, write_routes

DT = 0.1  # [s] the bridge's default step length


# ---------------------------------------------------------------- pure conversions (no SUMO)


def test_angles_known_values_and_round_trip() -> None:
    # east, north, west, south in both conventions
    for heading, nav in [(0.0, 90.0), (math.pi / 2, 0.0), (-math.pi, 270.0), (-math.pi / 2, 180.0)]:
        assert angles.heading_to_sumo_angle(heading) == pytest.approx(nav)
        assert angles.sumo_angle_to_heading(nav) == pytest.approx(heading)
    for h in np.linspace(-math.pi, math.pi, 97)[:-1]:
        back = angles.sumo_angle_to_heading(angles.heading_to_sumo_angle(h))
        assert back == pytest.approx(h, abs=1e-12)
    for a in np.linspace(0.0, 360.0, 97)[:-1]:
        nav = angles.heading_to_sumo_angle(angles.sumo_angle_to_heading(a))
        assert 0.0 <= nav < 360.0 and nav == pytest.approx(a, abs=1e-9)
    # headings outside [-pi, pi) are wrapped
    assert angles.sumo_angle_to_heading(-90.0) == pytest.approx(-math.pi)
    assert angles.heading_to_sumo_angle(2 * math.pi + 0.1) == pytest.approx(90.0 - math.degrees(0.1))


def test_front_centre_round_trip() -> None:
    centre = np.array([3.0, -2.0])
    front = angles.centre_to_front(centre, math.pi / 2, 4.0)  # facing north
    np.testing.assert_allclose(front, [3.0, 0.0])
    np.testing.assert_allclose(angles.front_to_centre(front, math.pi / 2, 4.0), centre)
    h = 2.3
    np.testing.assert_allclose(angles.front_to_centre(angles.centre_to_front(centre, h, 7.1), h, 7.1), centre)


def test_vclass_mapping() -> None:
    expected = {
        "passenger": "car", "private": "car", "taxi": "car", "evehicle": "car", "emergency": "car",
        "delivery": "car", "truck": "truck", "trailer": "truck", "bus": "bus", "coach": "bus",
        "motorcycle": "motorcycle", "moped": "motorcycle", "bicycle": "bicycle",
        "pedestrian": "pedestrian",
    }
    for vclass, cls in expected.items():
        assert class_of(vclass) == cls
    assert set(VCLASS_TO_CLASS.values()) == set(CLASSES)
    with pytest.raises(ValueError, match="ship"):
        class_of("ship")
    vec = one_hot("bus")
    assert vec.sum() == 1.0 and vec[CLASSES.index("bus")] == 1.0


# ---------------------------------------------------------------- real libsumo

libsumo = pytest.importorskip("libsumo")
from sumo_uasmpc.sumo.bridge import EgoSpec, SumoBridge, SumoError, SumoRun  # noqa: E402
from sumo_uasmpc.sumo.runtime import sumo_version  # noqa: E402

pytestmark = pytest.mark.sumo

VTYPES = [
    {"id": "car", "vClass": "passenger", "length": 4.5, "width": 1.8, "speedDev": 0, "sigma": 0},
    {"id": "truck", "vClass": "truck", "length": 12.0, "width": 2.5},
    {"id": "bus", "vClass": "bus", "length": 13.0, "width": 2.55},
    {"id": "moto", "vClass": "motorcycle", "length": 2.2, "width": 0.9},
    {"id": "bike", "vClass": "bicycle", "length": 1.7, "width": 0.65},
]
SIZES = {vt["id"]: (vt["length"], vt["width"]) for vt in VTYPES}


def sumo_centre(kind, agent_id: str, length: float) -> np.ndarray:
    """SUMO's own position (front) minus half the length along SUMO's own angle."""
    heading = math.radians(90.0 - kind.getAngle(agent_id))
    front = np.array(kind.getPosition(agent_id))
    return front - 0.5 * length * np.array([math.cos(heading), math.sin(heading)])


def parked(vid: str, vtype: str, pos: float, lane: int) -> dict:
    """A route-file vehicle on edge AB inserted at t=0 standing still (departSpeed 0)."""
    return {"id": vid, "type": vtype, "depart": 0, "departSpeed": 0, "departPos": pos,
            "departLane": lane, "route": ["AB"]}


def hold(bridge: SumoBridge, steps: int) -> None:
    """Keep the ego where it is (speed 0) for ``steps`` steps."""
    e = bridge.observe().ego
    for _ in range(steps):
        bridge.inject(e.position, e.heading, 0.0)
        bridge.step()


def test_version() -> None:
    assert sumo_version().startswith("1.")


def test_observe_neighbours_class_size_centre_and_history(tmp_path: Path) -> None:
    net = straight_net(tmp_path, lanes=2)
    vehicles = [  # standing still at insertion: (id, vType, front position [m], lane)
        parked(vid, vtype, pos, lane) for vid, vtype, pos, lane in [
            ("car1", "car", 130, 0), ("truck1", "truck", 122, 1), ("bus1", "bus", 80, 1),
            ("moto1", "moto", 141, 1), ("bike1", "bike", 86, 0), ("far", "car", 400, 0)]
    ]
    rou = write_routes(tmp_path / "t.rou.xml", vehicles, VTYPES)
    run = SumoRun(net, (rou,))
    ego = EgoSpec(("AB",), depart_pos="100", depart_lane="0")
    with SumoBridge(run, ego, radius=50.0, a_max=16, history_steps=5) as bridge:
        bridge.start()
        obs = bridge.observe()
        expected = {"car1": "car", "truck1": "truck", "bus1": "bus", "moto1": "motorcycle", "bike1": "bicycle"}
        assert {a.agent_id for a in obs.agents} == set(expected)  # 'far' is out of range
        dists = [np.linalg.norm(a.position - obs.ego.position) for a in obs.agents]
        assert dists == sorted(dists)
        np.testing.assert_allclose(obs.ego.position, sumo_centre(libsumo.vehicle, "ego", 4.8), atol=1e-9)
        for a in obs.agents:
            vtype = libsumo.vehicle.getTypeID(a.agent_id)
            assert a.vclass == expected[a.agent_id]
            assert (a.length, a.width) == pytest.approx(SIZES[vtype])
            np.testing.assert_allclose(a.position, sumo_centre(libsumo.vehicle, a.agent_id, a.length), atol=1e-9)
            np.testing.assert_allclose(a.class_probs, one_hot(a.vclass))
            assert a.history.shape == (6, 2)
            assert a.history_valid.tolist() == [False] * 5 + [True]  # first seen now
            np.testing.assert_allclose(a.history[-1], a.position)
        # history: the rows are the positions observed at the previous steps
        seen = [{a.agent_id: a.position for a in obs.agents}]
        for _ in range(3):
            hold(bridge, 1)
            seen.append({a.agent_id: a.position for a in bridge.observe().agents})
        car = next(a for a in bridge.observe().agents if a.agent_id == "car1")
        assert car.history_valid.tolist() == [False, False, True, True, True, True]
        for k in range(4):
            np.testing.assert_allclose(car.history[2 + k], seen[k]["car1"])
        np.testing.assert_allclose(car.history[0], car.history[2])  # back-filled, finite
        assert car.speed > 0 and car.velocity[0] > 0 and abs(car.velocity[1]) < 1e-9


def test_a_max_keeps_the_nearest(tmp_path: Path) -> None:
    net = straight_net(tmp_path)
    vehicles = [parked(f"v{i}", "car", p, 0) for i, p in enumerate([140.0, 60.0, 125.0, 80.0])]
    rou = write_routes(tmp_path / "t.rou.xml", vehicles, VTYPES)
    with SumoBridge(SumoRun(net, (rou,)), EgoSpec(("AB",), depart_pos="100"), a_max=2) as bridge:
        bridge.start()
        # centre distances from the ego centre (97.6): v3 19.85 m, v2 25.15 m, v1 34.45 m, v0 40.15 m
        assert [a.agent_id for a in bridge.observe().agents] == ["v3", "v2"]


def test_history_stride(tmp_path: Path) -> None:
    net = straight_net(tmp_path)
    rou = write_routes(tmp_path / "t.rou.xml", [parked("v", "car", 120.0, 0)], VTYPES)
    with SumoBridge(SumoRun(net, (rou,)), EgoSpec(("AB",), depart_pos="100"),
                    history_steps=2, history_stride=3) as bridge:
        bridge.start()
        positions = [bridge.observe().agents[0].position]
        for _ in range(6):
            hold(bridge, 1)
            positions.append(bridge.observe().agents[0].position)
        (v,) = bridge.observe().agents
        assert v.history_valid.tolist() == [True, True, True]
        np.testing.assert_allclose(v.history, [positions[0], positions[3], positions[6]])
        assert positions[6][0] > positions[3][0] > positions[0][0]  # it drives off


@pytest.mark.parametrize("stride", [1, 3])
def test_history_rows_with_gaps_are_back_filled_from_the_next_seen_position(stride: int) -> None:
    """An agent out of range for a while (a gap in its rows) or seen only recently: the rows
    it was not seen at are invalid and hold the next later seen position, the others its
    position then (the bridge's history against a step-by-step reference)."""
    from collections import deque

    bridge = SumoBridge(SumoRun(Path("n.net.xml"), ()), EgoSpec(("AB",)), history_steps=5, history_stride=stride)
    now = 40
    bridge._step_index = now
    rng = np.random.default_rng(stride)
    for seen in (range(now - 30, now + 1), range(now - 2, now + 1),
                 [*range(now - 30, now - 11), *range(now - 6, now - 4), now - 1, now]):
        rows = deque(((n, float(rng.normal()), float(rng.normal())) for n in seen), maxlen=bridge._window)
        bridge._history["a"] = rows
        hist, valid = bridge._history_of("a")
        at = {n: (x, y) for n, x, y in rows}
        steps = [now - (5 - k) * stride for k in range(6)]
        assert valid.tolist() == [n in at for n in steps]
        for k, n in enumerate(steps):
            later = next(m for m in steps[k:] if m in at)  # itself when seen
            assert tuple(hist[k]) == at[later]


def test_a_lane_change_is_a_continuous_sideways_motion_not_a_jump(tmp_path: Path) -> None:
    # SUMO's default moves a changing vehicle a whole lane (3.2 m here) within one step
    net = straight_net(tmp_path, lanes=2)
    vtypes = [*VTYPES, {"id": "slow", "vClass": "passenger", "length": 4.5, "width": 1.8, "maxSpeed": 3, "sigma": 0}]
    vehicles = [{"id": "slow1", "type": "slow", "depart": 0, "departSpeed": 3, "departPos": 80, "departLane": 0,
                 "route": ["AB"]},
                {"id": "fast1", "type": "car", "depart": 0, "departSpeed": 12, "departPos": 30, "departLane": 0,
                 "route": ["AB"]}]
    rou = write_routes(tmp_path / "t.rou.xml", vehicles, vtypes)
    with SumoBridge(SumoRun(net, (rou,)), EgoSpec(("AB",), depart_pos="5", depart_lane="1")) as bridge:
        bridge.start()
        lateral = []
        for _ in range(150):
            fast = next(a for a in bridge.all_agents() if a.agent_id == "fast1")
            lateral.append(fast.position[1])
            hold(bridge, 1)
    steps = np.abs(np.diff(lateral))
    assert max(lateral) - min(lateral) > 2.5  # it did change lanes (overtaking the slow car)
    assert steps.max() < 0.3 and np.sum(steps > 0.01) >= 15  # over many steps, never a jump


def test_inject_moves_ego_exactly(tmp_path: Path) -> None:
    net = straight_net(tmp_path, lanes=2, speed=11.0)
    with SumoBridge(SumoRun(net), EgoSpec(("AB",), depart_pos="50", depart_lane="0")) as bridge:
        bridge.start()
        first = bridge.observe()
        assert first.lane_id == "AB_0" and first.speed_limit == pytest.approx(11.0)
        lane_y = libsumo.lane.getShape("AB_0")[0][1]
        pose = np.array([60.0, lane_y + 0.6])  # off the lane centre on purpose
        for k in range(5):
            heading, speed = 0.05 * (k - 2), 8.0 + k
            pose = pose + np.array([0.8, 0.05])
            bridge.inject(pose, heading, speed)
            bridge.step()
            ego = bridge.observe().ego
            np.testing.assert_allclose(ego.position, pose, atol=1e-6)
            assert ego.heading == pytest.approx(heading, abs=1e-9)
            assert ego.speed == pytest.approx(speed)
            np.testing.assert_allclose(ego.velocity, speed * np.array([math.cos(heading), math.sin(heading)]))
            front = np.array(libsumo.vehicle.getPosition("ego"))
            np.testing.assert_allclose(front, angles.centre_to_front(pose, heading, 4.8), atol=1e-6)
        assert ego.acceleration == pytest.approx(1.0 / DT)  # (12 - 11) / dt: SUMO's own difference
        # moving across to the other lane keeps the ego on its route
        bridge.inject(pose + np.array([1.0, 3.2]), 0.0, 5.0)
        bridge.step()
        assert bridge.observe().lane_id == "AB_1"
        assert libsumo.vehicle.getRoute("ego") == ("AB",)
        # a negative speed is clipped: SUMO's setSpeed(-1) would hand control back to SUMO
        bridge.inject(pose + np.array([1.0, 3.2]), 0.0, -0.3)
        bridge.step()
        assert bridge.observe().ego.speed == 0.0


def test_swerve_over_the_centre_line_keeps_the_route(tmp_path: Path) -> None:
    # keepRoute=3: placed on the lane of the opposite direction, the ego keeps its own route
    # (SUMO puts it "off road": no lane until it is back on a route lane); keepRoute=2 would map
    # it onto that edge with a one-edge route, and junction foes would stop seeing it coming.
    net = cross_net(tmp_path)
    with SumoBridge(SumoRun(net), EgoSpec(("WC", "CE"), depart_pos="100")) as bridge:
        bridge.start()
        ego = bridge.observe().ego
        opposite = ego.position + np.array([2.0, 3.2])  # centre of the westbound lane
        bridge.inject(opposite, 0.0, 5.0)
        bridge.step()
        np.testing.assert_allclose(bridge.observe().ego.position, opposite, atol=1e-6)
        assert libsumo.vehicle.getRoute("ego") == ("WC", "CE")
        off = bridge.observe()
        assert off.lane_id == ""
        assert off.speed_limit == pytest.approx(13.89)  # the last known limit
        back = ego.position + np.array([3.0, 0.0])
        bridge.inject(back, 0.0, 5.0)
        bridge.step()
        np.testing.assert_allclose(bridge.observe().ego.position, back, atol=1e-6)
        assert bridge.observe().lane_id == "WC_0"


def test_follower_brakes_when_ego_brakes(tmp_path: Path) -> None:
    net = straight_net(tmp_path, length=600.0)
    rou = write_routes(
        tmp_path / "t.rou.xml",
        [{"id": "follower", "type": "car", "depart": 0, "departPos": 20, "departSpeed": 10, "route": ["AB"]}],
        VTYPES,
    )
    ego_spec = EgoSpec(("AB",), depart_pos="50", depart_speed="10")
    with SumoBridge(SumoRun(net, (rou,)), ego_spec, radius=80.0) as bridge:
        bridge.start()
        ego = bridge.observe().ego
        pos, v = ego.position.copy(), 10.0
        follower_speed, gaps, brake_step = [], [], 50
        for k in range(160):
            if k >= brake_step:
                v = max(0.0, v - 6.0 * DT)  # hard braking at 6 m/s^2 to a standstill
            pos = pos + v * DT * np.array([1.0, 0.0])
            bridge.inject(pos, 0.0, v)
            bridge.step()
            assert not bridge.ego_present() or bridge.observe().sumo_collisions == ()
            obs = bridge.observe()
            f = next(a for a in obs.agents if a.agent_id == "follower")
            follower_speed.append(f.speed)
            gaps.append((obs.ego.position[0] - 2.4) - (f.position[0] + f.length / 2))
        follower_speed = np.array(follower_speed)
        decel = np.diff(follower_speed) / DT
        assert follower_speed[brake_step] > 9.0  # it was driving when the ego braked
        assert decel[brake_step:].min() < -3.0  # and it braked hard in response
        assert follower_speed[-1] < 0.2  # it stopped behind the ego
        assert min(gaps) > 1.0  # without touching it
        assert bridge.teleports() == 0


def _first_time(times: np.ndarray, cond: np.ndarray) -> float:
    return float(times[np.argmax(cond)]) if cond.any() else math.inf


def test_crossing_vehicle_waits_for_injected_ego(tmp_path: Path) -> None:
    net = cross_net(tmp_path)
    # the minor-road car would reach the junction together with the ego
    rou = write_routes(
        tmp_path / "t.rou.xml",
        [{"id": "minor", "type": "car", "depart": 0, "departPos": 50, "departSpeed": "max",
          "route": ["SC", "CN"]}],
        VTYPES,
    )
    with SumoBridge(SumoRun(net, (rou,)), EgoSpec(("WC", "CE"), depart_pos="80", depart_speed="10"),
                    radius=300.0) as bridge:
        bridge.start()
        ego = bridge.observe().ego
        pos, v = ego.position.copy(), 10.0
        times, ego_rear_x, minor_front_y, minor_speed, minor_lane = [], [], [], [], []  # per step
        for _ in range(200):
            pos = pos + v * DT * np.array([1.0, 0.0])
            bridge.inject(pos, 0.0, v)  # constant speed through the junction on the major road
            bridge.step()
            assert not bridge.ego_present() or bridge.observe().sumo_collisions == ()
            times.append(bridge.time)
            ego_rear_x.append(pos[0] - 2.4)
            minor_front_y.append(libsumo.vehicle.getPosition("minor")[1])
            minor_speed.append(libsumo.vehicle.getSpeed("minor"))
            minor_lane.append(libsumo.vehicle.getLaneID("minor"))
            (seen,) = [a for a in bridge.observe().agents if a.agent_id == "minor"]
            np.testing.assert_allclose(seen.position, sumo_centre(libsumo.vehicle, "minor", 4.5), atol=1e-9)
            if minor_lane[-1] == "SC_0":
                assert seen.heading == pytest.approx(math.pi / 2)  # northbound
        assert libsumo.vehicle.getRoute("ego") == ("WC", "CE")  # the route was kept
    times, ego_rear_x, minor_front_y = map(np.array, (times, ego_rear_x, minor_front_y))
    minor_speed = np.array(minor_speed)
    # its front reaches the ego's lane (y from -3.2 to 0) only after the ego's rear has cleared
    # the minor road (x > its eastern edge at +3.2) ...
    t_minor_in_conflict = _first_time(times, minor_front_y > -3.2)
    t_ego_clear = _first_time(times, ego_rear_x > 3.2)
    assert t_ego_clear < t_minor_in_conflict < math.inf
    # ... because it stopped at the junction entry to wait (with the ego elsewhere it crosses
    # at >= 6.4 m/s, 2.5 s earlier)
    assert minor_speed[times < t_minor_in_conflict].min() < 0.5
    assert "SC_0" in minor_lane and ":C_7_0" in minor_lane  # it approached and crossed


def test_expert_drives_route_to_arrival(tmp_path: Path) -> None:
    net = grid_net(tmp_path)
    route = ("A0A1", "A1B1", "B1B2", "B2C2")  # north, right turn, left turn, right turn
    with SumoBridge(SumoRun(net), EgoSpec(route), controlled=False) as bridge:
        bridge.start()
        lanes = bridge.route_lanes()
        assert [l for l in lanes if not l.startswith(":")] == [f"{e}_0" for e in route]
        assert sum(l.startswith(":") for l in lanes) >= 3  # the junction lanes between them
        poly = _route_polyline(bridge)
        assert np.all(np.linalg.norm(np.diff(poly, axis=0), axis=1) > 1e-3)  # no duplicates
        for a, b in zip(lanes[:-1], lanes[1:]):  # consecutive lanes join up
            gap = np.linalg.norm(np.subtract(libsumo.lane.getShape(a)[-1], libsumo.lane.getShape(b)[0]))
            assert gap < 0.05
        centres, edges_seen = [], []
        with pytest.raises(SumoError):
            bridge.inject(np.zeros(2), 0.0, 1.0)  # the expert is not injectable
        while bridge.ego_present() and bridge.time < 120.0:
            centres.append(bridge.observe().ego.position)
            edges_seen.append(libsumo.vehicle.getRoadID("ego"))
            bridge.step()
            assert not bridge.ego_present() or bridge.observe().sumo_collisions == ()
        assert not bridge.ego_present() and "ego" in libsumo.simulation.getArrivedIDList()
        with pytest.raises(SumoError, match="arrived"):
            bridge.observe()
    assert [e for e in dict.fromkeys(edges_seen) if not e.startswith(":")] == list(route)
    # SUMO's own driver follows the polyline: every centre is close to it (the centre cuts
    # corners by a few decimetres: SUMO's position is the front bumper on the lane)
    d = np.array([_dist_to_polyline(c, poly) for c in centres])
    assert d.max() < 0.75 and np.median(d) < 0.05


def _route_polyline(bridge: SumoBridge) -> np.ndarray:
    """The route centreline as the loop builds it: the route's lane shapes joined, duplicates dropped."""
    pts = np.concatenate([shape for _lane, shape, _limit in bridge.route_lane_shapes()])
    keep = np.r_[True, np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-3]
    return pts[keep]


def _dist_to_polyline(p: np.ndarray, poly: np.ndarray) -> float:
    a, b = poly[:-1], poly[1:]
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.einsum("ij,ij->i", ab, ab), 0.0, 1.0)
    return float(np.min(np.linalg.norm(a + t[:, None] * ab - p, axis=1)))


def test_a_lane_change_the_route_needs_is_made_along_the_edge_after_the_junction(tmp_path: Path) -> None:
    """On two-lane roads a right turn lands in the right lane and the left turn one block later
    leaves from the left one: the route crosses the first junction on its own junction lanes
    and changes lanes along the block between (``lane_change_span``), instead of jumping across
    the junction from the end of one lane to the start of the other."""
    import subprocess

    from sumo_fixtures import sumo_tool
    from sumo_uasmpc.sumo.bridge import lane_change_span

    net = tmp_path / "grid2.net.xml"
    subprocess.run([sumo_tool("netgenerate"), "--grid", "--grid.number", "3", "--grid.length", "100",
                    "--default.lanenumber", "2", "--no-turnarounds", "true", "-o", str(net)],
                   check=True, capture_output=True)
    route = ("A0A1", "A1B1", "B1B2")  # north, right turn, left turn
    with SumoBridge(SumoRun(net), EgoSpec(route)) as bridge:
        bridge.start()
        lanes = bridge.route_lanes()
        assert [l for l in lanes if not l.startswith(":")] == ["A0A1_0", "A1B1_0", "A1B1_1", "B1B2_1"]
        cut = lanes.index("A1B1_0")
        assert lanes[cut - 1].startswith(":A1_") and lanes[cut + 2].startswith(":B1_")  # both junctions on their lanes
        for a, b in zip(lanes[:-1], lanes[1:]):  # every other lane follows by a SUMO link
            if (a, b) != ("A1B1_0", "A1B1_1"):
                links = libsumo.lane.getLinks(a)
                assert b in {link[0] for link in links} | {link[4] for link in links}, (a, b)
        pieces = {lane: shape for lane, shape, _ in bridge.route_lane_shapes()}
        length = libsumo.lane.getLength("A1B1_1")
        start, end = lane_change_span(length, libsumo.lane.getMaxSpeed("A1B1_1"))
        assert 0.0 < start < end < length
        first, second = pieces["A1B1_0"], pieces["A1B1_1"]
        lane0, lane1 = (np.array(libsumo.lane.getShape(f"A1B1_{i}")) for i in (0, 1))
        np.testing.assert_allclose(first[0], lane0[0], atol=1e-9)  # lane 0 from the junction...
        np.testing.assert_allclose(first[-1], lane0[0] + start * (lane0[-1] - lane0[0]) / np.linalg.norm(lane0[-1] - lane0[0]), atol=1e-6)
        np.testing.assert_allclose(second[0], lane1[0] + end * (lane1[-1] - lane1[0]) / np.linalg.norm(lane1[-1] - lane1[0]), atol=1e-6)
        np.testing.assert_allclose(second[-1], lane1[-1], atol=1e-9)  # ...lane 1 to the next one
        poly = _route_polyline(bridge)
        # never backwards along the block (east), and within the road: between the two lanes
        on_block = poly[(poly[:, 0] > lane0[0][0]) & (poly[:, 0] < lane0[-1][0])]
        assert np.all(np.diff(on_block[:, 0]) > 0)
        lo, hi = sorted((lane0[0][1], lane1[0][1]))
        assert np.all((on_block[:, 1] >= lo - 1e-9) & (on_block[:, 1] <= hi + 1e-9))


def test_the_ego_drives_a_route_that_needs_a_lane_change_and_arrives_in_the_lane_it_needs(
        tmp_path: Path, monkeypatch) -> None:
    """SUMO end to end on the two-lane grid above (right turn, then left turn a block later, no
    other traffic): the ego arrives on the drivable area, comfortable, crossed the first
    junction on its right-turn lane and the second from the left lane of the block between."""
    import subprocess

    from sumo_fixtures import sumo_tool
    from sumo_uasmpc.config import load_config
    from sumo_uasmpc.sim.loop import run_episode

    monkeypatch.setenv("SUMO_UASMPC_CACHE", str(tmp_path / "cache"))
    net = tmp_path / "grid2.net.xml"
    subprocess.run([sumo_tool("netgenerate"), "--grid", "--grid.number", "3", "--grid.length", "100",
                    "--default.lanenumber", "2", "--no-turnarounds", "true", "-o", str(net)],
                   check=True, capture_output=True)
    routes = write_routes(tmp_path / "empty.rou.xml", [])
    cfg = load_config(None, [
        "scenario.name=null", f"scenario.net={net}", f"scenario.routes=[{routes}]",
        "scenario.ego_route=[A0A1, A1B1, B1B2]", "scenario.ego_depart=0", "scenario.time_limit=60",
        "logging.progress=false", "logging.predictions=false",
    ])
    result = run_episode(cfg)
    s, lanes = result.summary, list(result.steps["lane_id"])
    assert s["termination"] == "arrived" and s["drivable_area_compliance"] == 1.0
    assert s["ego_is_comfortable"] == 1.0
    on_block = [lane for lane in lanes if lane.startswith("A1B1_")]
    assert on_block[0] == "A1B1_0" and on_block[-1] == "A1B1_1"  # in right, out left
    assert any(lane.startswith(":A1_") for lane in lanes) and "B1B2_1" in lanes


def test_route_polyline_left_turn_with_sidewalks(tmp_path: Path) -> None:
    net = cross_net(tmp_path, sidewalks=True)  # lane 0 of every edge is a sidewalk
    with SumoBridge(SumoRun(net), EgoSpec(("WC", "CN"), depart_pos="20")) as bridge:
        bridge.start()
        lanes = bridge.route_lanes()
        assert lanes[0] == "WC_1" and lanes[-1] == "CN_1"  # the road lanes, not the sidewalks
        assert len(lanes) >= 3 and all(l.startswith(":C_") for l in lanes[1:-1])
        poly = _route_polyline(bridge)
        np.testing.assert_allclose(poly[0], libsumo.lane.getShape("WC_1")[0])
        np.testing.assert_allclose(poly[-1], libsumo.lane.getShape("CN_1")[-1])
        shapes = {lane: (shape, width) for lane, shape, width in bridge.lane_shapes()}
        everything = {lane for lane, _, _ in bridge.lane_shapes(vclass=None)}
        assert set(lanes) <= set(shapes)
        assert "WC_0" not in shapes and "WC_0" in everything  # the sidewalk is not drivable
        assert any(lane.startswith(":") for lane in shapes)
        shape, width = shapes["WC_1"]
        assert shape.shape[1] == 2 and width == pytest.approx(libsumo.lane.getWidth("WC_1"))


def test_person_observed_as_pedestrian(tmp_path: Path) -> None:
    net = straight_net(tmp_path, sidewalks=True)
    rou = write_routes(tmp_path / "t.rou.xml", persons=[
        {"id": "walker", "depart": 0, "departPos": 110, "walk": ["AB"], "arrivalPos": 300}])
    with SumoBridge(SumoRun(net, (rou,)), EgoSpec(("AB",), depart_pos="100")) as bridge:
        bridge.start()
        hold(bridge, 5)
        (p,) = [a for a in bridge.observe().agents if a.agent_id == "walker"]
        assert p.vclass == "pedestrian" and p.is_vru
        assert p.length == pytest.approx(libsumo.person.getLength("walker"))
        assert p.width == pytest.approx(libsumo.person.getWidth("walker"))
        np.testing.assert_allclose(p.position, sumo_centre(libsumo.person, "walker", p.length), atol=1e-9)
        assert p.speed > 0.5 and p.velocity[0] > 0.5  # walking east
        assert p.history_valid.sum() == 6  # seen at insertion and at the 5 steps since


def test_collision_reported_when_ego_injected_onto_stopped_car(tmp_path: Path) -> None:
    net = straight_net(tmp_path)
    rou = write_routes(tmp_path / "t.rou.xml", [
        {"id": "parked", "type": "car", "depart": 0, "departPos": 200, "route": ["AB"],
         "stop": {"lane": "AB_0", "endPos": 200, "duration": 1000}}], VTYPES)
    with SumoBridge(SumoRun(net, (rou,)), EgoSpec(("AB",), depart_pos="100")) as bridge:
        bridge.start()
        hold(bridge, 20)  # the other car reaches its stop
        assert libsumo.vehicle.getSpeed("parked") == 0.0 and bridge.observe().sumo_collisions == ()
        parked = sumo_centre(libsumo.vehicle, "parked", 4.5)
        bridge.inject(parked - np.array([3.0, 0.0]), 0.0, 2.0)  # 1.6 m of overlap
        bridge.step()
        assert bridge.observe().sumo_collisions == ("parked",)


def test_removed_ego_raises_and_next_episode_starts(tmp_path: Path) -> None:
    net = straight_net(tmp_path)
    run, ego = SumoRun(net), EgoSpec(("AB",), depart_pos="100")
    bridge = SumoBridge(run, ego)
    try:
        bridge.start()
        other = SumoBridge(run, ego)
        with pytest.raises(SumoError, match="one simulation per process"):
            other.start()  # libsumo cannot run two simulations at once
        hold(bridge, 3)
        libsumo.vehicle.remove("ego")
        with pytest.raises(SumoError, match="left the simulation without arriving"):
            bridge.step()
    finally:
        bridge.close()
    bridge.close()  # idempotent
    with pytest.raises(SumoError):
        bridge.observe()
    for episode in range(2):  # two clean episodes in the same process
        with SumoBridge(run, ego) as again:
            again.start()
            assert again.time == pytest.approx(DT)
            hold(again, 3)
            assert again.observe().ego.position[0] == pytest.approx(100.0 - 2.4)


def test_start_errors_are_clear_and_leave_nothing_running(tmp_path: Path) -> None:
    net = straight_net(tmp_path)
    with pytest.raises(SumoError, match="missing.net.xml"):
        SumoBridge(SumoRun(tmp_path / "missing.net.xml"), EgoSpec(("AB",))).start()
    with pytest.raises(SumoError, match="nowhere"):
        SumoBridge(SumoRun(net), EgoSpec(("AB", "nowhere"))).start()
    with pytest.raises(SumoError, match="not connected: no lane of edge 'WC' leads to 'NC'"):
        SumoBridge(SumoRun(cross_net(tmp_path)), EgoSpec(("WC", "NC"))).start()
    broken = tmp_path / "broken.net.xml"
    broken.write_text("this is not a SUMO network")
    with pytest.raises(SumoError, match="starting SUMO"):
        SumoBridge(SumoRun(broken), EgoSpec(("AB",))).start()
    bridge = SumoBridge(SumoRun(net), EgoSpec(("AB",)))
    try:  # the failed starts released libsumo
        bridge.start()
        assert bridge.ego_present()
    finally:
        bridge.close()


@pytest.mark.parametrize("offset", [1.0, -1.0])
def test_follower_waits_behind_an_ego_stopped_off_centre_inside_a_junction(tmp_path: Path, offset: float) -> None:
    """The ego turns left at a junction and stops inside it, 1 m off its lane's centre (either
    side); a SUMO car on the same route behind it stops behind it without touching it: SUMO
    keeps the moved ego on its route lane (keepRoute=3) and followers see it as their leader."""
    net = cross_net(tmp_path)
    rou = write_routes(tmp_path / "t.rou.xml", [
        {"id": "follower", "type": "car", "depart": 3, "departPos": 20, "departSpeed": 10,
         "route": ["WC", "CN"]}], VTYPES)
    with SumoBridge(SumoRun(net, (rou,)), EgoSpec(("WC", "CN"), depart_pos="150")) as bridge:
        bridge.start()
        internal = next(l for l in bridge.route_lanes() if l.startswith(":"))
        shape = np.array(libsumo.lane.getShape(internal))
        # a point 40 % along the junction lane, heading along it, shifted sideways by `offset`
        seg = np.diff(shape, axis=0)
        cum = np.r_[0.0, np.cumsum(np.hypot(*seg.T))]
        k = int(np.searchsorted(cum, 0.4 * cum[-1])) - 1
        t = (0.4 * cum[-1] - cum[k]) / np.hypot(*seg[k])
        front = shape[k] + t * seg[k]
        heading = math.atan2(seg[k][1], seg[k][0])
        normal = np.array([-math.sin(heading), math.cos(heading)])
        centre = front - 2.4 * np.array([math.cos(heading), math.sin(heading)]) + offset * normal
        gaps = []
        for _ in range(300):
            bridge.inject(centre, heading, 0.0)
            bridge.step()
            obs = bridge.observe()
            assert obs.lane_id.startswith(":C_"), obs.lane_id  # mapped onto its junction lane
            assert obs.sumo_collisions == ()
            f = next((a for a in obs.agents if a.agent_id == "follower"), None)
            if f is not None:
                from sumo_uasmpc.metrics.geometry import footprint

                ego_fp = footprint(centre[0], centre[1], heading, 4.8, 1.8)
                gaps.append(ego_fp.distance(footprint(f.position[0], f.position[1], f.heading, f.length, f.width)))
        assert libsumo.vehicle.getSpeed("follower") < 0.1  # it came up and stopped
        assert len(gaps) > 100 and min(gaps) > 0.5  # never touched the ego
        assert gaps[-1] < 15.0  # and waits close behind it


def test_road_surfaces_are_the_junction_shapes_and_the_walking_areas(tmp_path: Path) -> None:
    """The junction polygons come from SUMO's node shapes (internal junctions left out), the
    walking areas from the lanes SUMO names ':<node>_w<i>_0' (four corners at a cross junction
    with crossings); most of each corner lies inside the node's shape, which is why the
    drivable area takes them out of it."""
    from shapely import Polygon

    net = cross_net(tmp_path, sidewalks=True, crossings=True)
    with SumoBridge(SumoRun(net), EgoSpec(("WC", "CE"), depart_pos="20")) as bridge:
        bridge.start()
        nodes, walks = bridge.road_surfaces()
        centre = np.array(libsumo.junction.getShape("C"))[:, :2]
    assert any(n.shape == centre.shape and np.allclose(n, centre) for n in nodes)
    assert len(nodes) == 5  # C and the four dead ends; no internal junction
    corners = [w for w in walks if Polygon(w).centroid.distance(Polygon(centre).centroid) < 15.0]
    assert len(corners) == 4
    assert all(Polygon(w).intersection(Polygon(centre)).area > 0.5 * Polygon(w).area for w in corners)
