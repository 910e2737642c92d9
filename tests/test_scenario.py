"""Default scenarios, traffic generation and user-network validation, with the real SUMO binaries.

Every simulation here runs the ``sumo`` binary in a subprocess (never libsumo), with the
project's honest-safety options, and judges it from ``--statistic-output``/FCD output.
"""

from __future__ import annotations

import dataclasses
import math
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

sumo = pytest.importorskip("sumo")
sumolib = pytest.importorskip("sumolib")

from sumo_uasmpc.scenarios import defaults as sc  # noqa: E402
from sumo_uasmpc.scenarios.defaults import (  # noqa: E402
    DEFAULT_SCENARIOS,
    ScenarioError,
    build_default_scenarios,
    check_route,
    default_scenario,
    ego_route_between,
    generate_traffic,
    user_scenario,
    write_default_traffic,
)

pytestmark = pytest.mark.sumo

REPO = Path(__file__).resolve().parents[1]
NAMES = sorted(DEFAULT_SCENARIOS)
CROSS_NET = Path(sumo.SUMO_HOME) / "tools" / "game" / "cross" / "cross.net.xml"
SAFETY = [
    "--step-length", "0.1", "--collision.action", "warn", "--collision.mingap-factor", "0",
    "--collision.check-junctions", "true", "--time-to-teleport", "-1", "--no-step-log", "true",
]  # fmt: skip


# ------------------------------------------------------------------------------------ helpers


def _ego_routes_file(path: Path, edges: tuple[str, ...], depart: float) -> Path:
    """A route file with only the ego, driven by SUMO's own model (the 'expert' case)."""
    root = ET.Element("routes")
    ET.SubElement(root, "vType", {"id": "ego_type", "vClass": "passenger", "length": "5", "width": "1.8"})
    veh = ET.SubElement(root, "vehicle", {"id": "ego", "type": "ego_type", "depart": f"{depart:.1f}",
                                          "departLane": "best", "departSpeed": "max"})
    ET.SubElement(veh, "route", {"edges": " ".join(edges)})
    ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)
    return path


def _run_sumo(tmp: Path, net: Path, routes: list[Path], end: float, seed: int = 1, fcd: bool = False) -> dict:
    """Run ``sumo`` and return {'stderr', 'stats' (Element), 'fcd' (path or None)}."""
    stats = tmp / f"stats-{seed}.xml"
    cmd = [str(sc.sumo_binary("sumo")), "-n", str(net), "-r", ",".join(map(str, routes)),
           "--end", str(end), "--seed", str(seed), "--statistic-output", str(stats), *SAFETY]
    fcd_file = tmp / f"fcd-{seed}.xml" if fcd else None
    if fcd_file:
        cmd += ["--fcd-output", str(fcd_file)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, SUMO_HOME=sumo.SUMO_HOME))
    assert proc.returncode == 0, proc.stderr
    return {"stderr": proc.stderr, "stats": ET.parse(stats).getroot(), "fcd": fcd_file}


def _assert_clean(result: dict) -> None:
    """No SUMO error or warning, no teleport, no collision, every loaded vehicle inserted."""
    assert "Error" not in result["stderr"] and "Warning" not in result["stderr"], result["stderr"]
    st = result["stats"]
    assert st.find("teleports").get("total") == "0"
    assert st.find("safety").get("collisions") == "0"
    veh = st.find("vehicles")
    assert int(veh.get("loaded")) > 1 and veh.get("inserted") == veh.get("loaded"), veh.attrib


def _tree_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _listing(path: Path) -> list[str]:
    return sorted(str(p.relative_to(path)) for p in path.rglob("*")) if path.exists() else []


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    """The defaults built once through the module entry point, as a user would."""
    root = tmp_path_factory.mktemp("defaults")
    proc = subprocess.run([sys.executable, "-m", "sumo_uasmpc.scenarios.defaults", str(root)],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    return root


# ------------------------------------------------------------------------------ default scenarios


def test_defaults_regenerate_byte_identically_and_match_the_shipped_files(built, tmp_path):
    second = tmp_path / "again"
    build_default_scenarios(second)
    first_files = _tree_bytes(built)
    assert first_files == _tree_bytes(second)
    build_default_scenarios(second)  # rerun in place: unchanged
    assert first_files == _tree_bytes(second)
    expected = {f"networks/{n}/{n}.{ext}" for n in NAMES for ext in ("nod.xml", "edg.xml", "net.xml", "sumocfg")}
    expected |= {f"routes/{n}.rou.xml" for n in NAMES}
    assert set(first_files) == expected
    for rel, data in first_files.items():  # the repository copies are up to date
        assert (REPO / rel).read_bytes() == data, f"{rel} is stale: run python -m sumo_uasmpc.scenarios.defaults"


@pytest.mark.parametrize("name", NAMES)
def test_default_network_layout(name):
    s = default_scenario(name)
    net = sumolib.net.readNet(str(s.net_file), withInternal=True)
    centre = net.getNode("C")
    assert centre.getCoord() == pytest.approx((0.0, 0.0))
    assert centre.getType() == ("priority" if name == "four_way_priority" else "traffic_light")
    for arm in "NESW":
        for eid in (f"{arm}2C", f"C2{arm}"):
            edge = net.getEdge(eid)
            assert edge.getLaneNumber() == 1
            assert edge.getSpeed() == pytest.approx(13.89)
            assert 180.0 < edge.getLength() <= 200.0  # 200 m arm minus the junction
    major, minor = net.getEdge("E2C").getPriority(), net.getEdge("S2C").getPriority()
    assert major > minor


@pytest.mark.parametrize("name", NAMES)
def test_ego_route_is_a_connected_left_turn_that_must_yield(name):
    s = default_scenario(name)
    assert s.ego_route == ("S2C", "C2W")
    assert check_route(s.net_file, s.ego_route) == s.ego_route
    assert ego_route_between(s.net_file, s.ego_route[0], s.ego_route[-1]) == s.ego_route
    net = sumolib.net.readNet(str(s.net_file), withPrograms=True)
    (conn,) = net.getEdge("S2C").getOutgoing()[net.getEdge("C2W")]
    assert conn.getDirection() == "l"
    if name == "four_way_priority":
        assert conn.getState() == "m"  # a minor link: the ego yields to the major road
    else:
        programme = net.getTLS("C").getPrograms()["0"]
        states = [p.state[conn.getTLLinkIndex()] for p in programme.getPhases()]
        assert "g" in states and "G" not in states  # permissive left only: yields to oncoming traffic
        assert {p.duration for p in programme.getPhases()} == {sc.TLS_GREEN, sc.TLS_YELLOW, sc.TLS_ALLRED}
        tl = ET.parse(s.net_file).getroot().find("tlLogic")
        assert tl.get("type") == "static" and int(tl.get("offset")) == sc.TLS_OFFSET
    assert 0 < s.ego_depart < s.end_time and s.density_veh_h_lane == sc.DEFAULT_DENSITY


@pytest.mark.parametrize("name", NAMES)
def test_default_routes_state_density_and_cover_every_movement(name):
    s = default_scenario(name)
    text = s.route_files[0].read_text()
    assert f"{sc._fmt(sc.DEFAULT_DENSITY)} veh/h/lane" in text
    root = ET.parse(s.route_files[0]).getroot()
    routes = {r.get("id"): r.get("edges") for r in root.findall("route")}
    vehicles = root.findall("vehicle")
    assert {v.get("route") for v in vehicles} == set(routes)  # all 12 movements are driven
    assert len(routes) == 12
    departs = [float(v.get("depart")) for v in vehicles]
    assert departs == sorted(departs) and 0 <= departs[0] and departs[-1] < sc.TRAFFIC_END
    per_arm = {arm: sum(v.get("route").startswith(arm + "_") for v in vehicles) for arm in "NESW"}
    nominal = sc.DEFAULT_DENSITY * sc.TRAFFIC_END / 3600.0  # vehicles per approach lane
    for arm, count in per_arm.items():
        cleared = (sc.EGO_LEAD_GAP + sc.EGO_CLEAR_WINDOW) * sc.DEFAULT_DENSITY / 3600.0 if arm == "S" else 0
        assert abs(count - (nominal - cleared)) <= 1.5, (arm, count)
    assert {v.get("type") for v in vehicles} == {"car", "truck", "bus"}
    # ego's insertion point is kept clear
    s_departs = [float(v.get("depart")) for v in vehicles if v.get("route").startswith("S_")]
    assert not any(s.ego_depart - sc.EGO_LEAD_GAP < t < s.ego_depart + sc.EGO_CLEAR_WINDOW for t in s_departs)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("seed", [1, 3])
def test_default_scenario_runs_300s_clean_and_traffic_meets_the_ego(name, seed, built, tmp_path):
    s = default_scenario(name, built)  # == the shipped files (checked above)
    ego = _ego_routes_file(tmp_path / "ego.rou.xml", s.ego_route, s.ego_depart)
    res = _run_sumo(tmp_path, s.net_file, [*s.route_files, ego], end=300, seed=seed, fcd=True)
    _assert_clean(res)
    assert res["stats"].find("vehicles").get("running") == "0"  # everyone (ego included) arrived

    ego_times, conflicts, follower, stopped = [], [], False, False
    for ts in ET.parse(res["fcd"]).getroot().iter("timestep"):
        vehs = {v.get("id"): v for v in ts.iter("vehicle")}
        e = vehs.pop("ego", None)
        if e is None:
            continue
        ex, ey = float(e.get("x")), float(e.get("y"))
        if math.hypot(ex, ey) < 25.0:  # ego at or on the junction
            ego_times.append(float(ts.get("time")))
            for v in vehs.values():
                x, y = float(v.get("x")), float(v.get("y"))
                if math.hypot(x - ex, y - ey) < 30.0 and float(v.get("speed")) > 1.0:
                    conflicts.append(v.get("id"))
        if e.get("lane") == "S2C_0":
            stopped |= float(e.get("speed")) < 0.1
            follower |= any(v.get("lane") == "S2C_0" and float(v.get("pos")) < float(e.get("pos"))
                            for v in vehs.values())
    assert ego_times and ego_times[-1] < s.end_time  # the ego gets through within the time limit
    # the streams the ego must yield to: the major road at the priority junction, oncoming
    # traffic (north approach) on the permissive green of the signal
    foes = ("E.", "W.") if name == "four_way_priority" else ("N.",)
    assert any(v.startswith(foes) for v in conflicts), f"no moving {foes} vehicle near the ego at the junction"
    assert follower, "no background vehicle followed the ego on its approach"
    if name == "four_way_signalized":
        assert stopped, "the ego should reach the stop line on red"


# ----------------------------------------------------------------------------- user networks


def test_ego_route_between_on_a_sumo_network():
    assert ego_route_between(CROSS_NET, "1fi", "2fo") == ("1fi", "1si", "2o", "2fo")
    assert ego_route_between(CROSS_NET, "1fi", "1fi") == ("1fi",)


def test_generate_traffic_loads_with_the_ego_and_is_seeded(tmp_path):
    out = generate_traffic(CROSS_NET, tmp_path / "a" / "traffic.rou.xml", density_veh_h=720, seed=7, end=200)
    root = ET.parse(out).getroot()
    vehicles = root.findall("vehicle")
    assert abs(len(vehicles) - 720 * 200 / 3600) <= 2  # period derived from veh/h
    assert {v.get("type") for v in vehicles} <= {"car", "truck"} and {t.get("id") for t in root.findall("vType")} == {"car", "truck"}
    assert "720 veh/h" in out.read_text()
    again = generate_traffic(CROSS_NET, tmp_path / "b.rou.xml", density_veh_h=720, seed=7, end=200)
    other = generate_traffic(CROSS_NET, tmp_path / "c.rou.xml", density_veh_h=720, seed=8, end=200)
    assert again.read_bytes() == out.read_bytes()
    assert other.read_bytes() != out.read_bytes()
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["a", "b.rou.xml", "c.rou.xml", "traffic.rou.xml"]

    route = ego_route_between(CROSS_NET, "1fi", "2fo")
    ego = _ego_routes_file(tmp_path / "ego.rou.xml", route, 30.0)
    res = _run_sumo(tmp_path, CROSS_NET, [out, ego], end=300)
    assert "Error" not in res["stderr"]
    assert res["stats"].find("teleports").get("total") == "0"
    veh = res["stats"].find("vehicles")
    assert veh.get("inserted") == veh.get("loaded") == str(len(vehicles) + 1)


def test_osm_network_from_the_wheel_routes_and_loads(tmp_path):
    """An OSM-derived network (tools/game/A10KW): a multi-edge ego route and traffic that load."""
    net = Path(sumo.SUMO_HOME) / "tools" / "game" / "A10KW" / "osm.net.xml"
    start, goal = "-164719876", "151495016#0"
    if not net.is_file() or not sumolib.net.readNet(str(net)).hasEdge(start):
        pytest.skip("A10KW network not in this SUMO wheel")
    route = ego_route_between(net, start, goal)
    assert route[0] == start and route[-1] == goal and len(route) > 2
    assert check_route(net, route) == route
    out = generate_traffic(net, tmp_path / "osm.rou.xml", density_veh_h=1200, seed=3, end=150)
    res = _run_sumo(tmp_path, net, [out, _ego_routes_file(tmp_path / "ego.rou.xml", route, 30.0)], end=200)
    assert "Error" not in res["stderr"] and res["stats"].find("teleports").get("total") == "0"
    veh = res["stats"].find("vehicles")
    assert int(veh.get("loaded")) > 30 and veh.get("inserted") == veh.get("loaded")


def test_user_scenario_is_runnable(tmp_path):
    s = user_scenario(CROSS_NET, "1fi", "2fo", tmp_path / "t.rou.xml", density_veh_h=600, seed=1,
                      ego_depart=20.0, time_limit=60.0)
    assert s.ego_route == ("1fi", "1si", "2o", "2fo") and s.route_files == (tmp_path / "t.rou.xml",)
    assert s.end_time == 80.0 and 0 < s.density_veh_h_lane < 600
    departs = [float(v.get("depart")) for v in ET.parse(s.route_files[0]).getroot().findall("vehicle")]
    assert max(departs) < s.end_time


def test_write_default_traffic_scales_with_density(tmp_path):
    low = write_default_traffic("four_way_priority", tmp_path / "low.rou.xml", 100)
    high = write_default_traffic("four_way_priority", tmp_path / "high.rou.xml", 400)
    n_low = len(ET.parse(low).getroot().findall("vehicle"))
    n_high = len(ET.parse(high).getroot().findall("vehicle"))
    assert 3.0 < n_high / n_low < 5.0
    replaced = dataclasses.replace(default_scenario("four_way_priority"), route_files=(high,), density_veh_h_lane=400)
    assert replaced.route_files == (high,)


# ------------------------------------------------------------------------------- bad input


def _bad_files(tmp: Path) -> dict[str, Path]:
    garbage = tmp / "garbage.net.xml"
    garbage.write_text("<net><edge id='a'")  # truncated XML
    not_a_net = tmp / "routes.net.xml"
    ET.ElementTree(ET.Element("routes")).write(not_a_net)  # well-formed, but no network
    return {"missing": tmp / "nope.net.xml", "garbage": garbage, "not_a_net": not_a_net}


def _assert_error(exc: pytest.ExceptionInfo, file: Path, field: str) -> None:
    err = exc.value
    assert err.field == field and err.file == str(file)
    text = str(err)
    assert "\n" not in text and text.startswith(f"{file}: {field}: ") and len(text) > len(f"{file}: {field}: ")


@pytest.mark.parametrize("kind", ["missing", "garbage", "not_a_net"])
def test_bad_network_file(kind, tmp_path):
    net = _bad_files(tmp_path)[kind]
    outdir = tmp_path / "out"
    with pytest.raises(ScenarioError) as exc:
        ego_route_between(net, "a", "b")
    _assert_error(exc, net, "net_file")
    with pytest.raises(ScenarioError) as exc:
        generate_traffic(net, outdir / "t.rou.xml", density_veh_h=100, seed=1)
    _assert_error(exc, net, "net_file")
    assert not outdir.exists()


@pytest.mark.parametrize(
    "from_edge,to_edge,field",
    [("nope", "2fo", "from_edge"), ("1fi", "nope", "to_edge"), ("1fi", ":0_0", "to_edge"),
     ("1fo", "2fo", "to_edge"), ("2fo", "1fi", "to_edge")],
)  # fmt: skip
def test_bad_ego_route_edges(from_edge, to_edge, field, tmp_path):
    out = tmp_path / "t.rou.xml"
    with pytest.raises(ScenarioError) as exc:
        user_scenario(CROSS_NET, from_edge, to_edge, out, density_veh_h=100, seed=1)
    _assert_error(exc, CROSS_NET, field)
    assert (to_edge in str(exc.value)) or (from_edge in str(exc.value))
    assert _listing(tmp_path) == []


@pytest.mark.parametrize("route", [("1fi", "2o"), ("1fi", "1si", "nope"), ()])
def test_check_route_rejects_disconnected_or_unknown_edges(route):
    with pytest.raises(ScenarioError) as exc:
        check_route(CROSS_NET, route)
    _assert_error(exc, CROSS_NET, "ego_route")


@pytest.mark.parametrize("density", [0, -50.0, float("nan"), float("inf"), "300", True])
def test_bad_density_writes_nothing(density, tmp_path):
    out = tmp_path / "sub" / "t.rou.xml"
    with pytest.raises(ScenarioError) as exc:
        generate_traffic(CROSS_NET, out, density_veh_h=density, seed=1)
    _assert_error(exc, CROSS_NET, "density_veh_h")
    with pytest.raises(ScenarioError) as exc:
        write_default_traffic("four_way_priority", out, density)
    _assert_error(exc, out, "density_veh_h_lane")
    with pytest.raises(ScenarioError) as exc:
        build_default_scenarios(tmp_path / "root", density=density)
    _assert_error(exc, tmp_path / "root", "density_veh_h_lane")
    assert _listing(tmp_path) == []


@pytest.mark.parametrize(
    "kwargs,field",
    [({"begin": 50, "end": 10}, "end"), ({"begin": -1}, "begin"), ({"seed": -3}, "seed"),
     ({"seed": 1.5}, "seed"), ({"fringe_factor": 0.5}, "fringe_factor")],
)  # fmt: skip
def test_failed_generation_keeps_an_existing_output(kwargs, field, tmp_path):
    out = tmp_path / "t.rou.xml"
    out.write_text("previous")
    with pytest.raises(ScenarioError) as exc:
        generate_traffic(CROSS_NET, out, **{"density_veh_h": 100, "seed": 1, **kwargs})
    _assert_error(exc, CROSS_NET, field)
    assert out.read_text() == "previous" and _listing(tmp_path) == ["t.rou.xml"]


def test_unknown_or_unbuilt_default_scenario(tmp_path):
    with pytest.raises(ScenarioError) as exc:
        default_scenario("roundabout")
    assert exc.value.field == "scenario" and "roundabout" in str(exc.value)
    with pytest.raises(ScenarioError) as exc:
        default_scenario("four_way_priority", tmp_path)
    _assert_error(exc, tmp_path / "networks" / "four_way_priority" / "four_way_priority.net.xml", "net_file")


def test_module_does_not_import_libsumo():
    code = "import sys, sumo_uasmpc.scenarios.defaults as s; s.default_scenario('four_way_priority'); print('libsumo' in sys.modules)"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stdout.strip() == "False", proc.stderr


@pytest.mark.parametrize(
    "changes,field",
    [({"ego_route": ()}, "ego_route"), ({"ego_depart": -1.0}, "ego_depart"),
     ({"time_limit": 0.0}, "time_limit"), ({"density_veh_h_lane": float("nan")}, "density_veh_h_lane")],
)  # fmt: skip
def test_scenario_rejects_bad_fields(changes, field):
    base = default_scenario("four_way_priority")
    with pytest.raises(ScenarioError) as exc:
        dataclasses.replace(base, **changes)
    _assert_error(exc, base.net_file, field)


def test_scenario_error_is_one_line():
    err = ScenarioError("a.net.xml", "net_file", "bad\n  thing\n")
    assert str(err) == "a.net.xml: net_file: bad thing" and isinstance(err, ValueError)
