"""The default scenarios (entries of configs/suites/defaults.yaml, shipped in networks/),
their traffic at other densities, user networks and bad input, with the real SUMO binaries.

Every simulation here runs the ``sumo`` binary in a subprocess (never libsumo), with the
project's honest-safety options, and judges it from ``--statistic-output``/FCD output.
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import yaml

sumo = pytest.importorskip("sumo")
sumolib = pytest.importorskip("sumolib")

from sumo_uasmpc.cli import EXIT_BAD_INPUT, main  # noqa: E402
from sumo_uasmpc.config import ConfigError, load_config  # noqa: E402
from sumo_uasmpc.scenarios import (  # noqa: E402
    DEFAULTS_SUITE,
    ScenarioError,
    check_route,
    default_scenario,
    default_scenario_dir,
    default_scenario_names,
    ego_route_between,
    generate_suite,
    generate_traffic,
    load_scenario_dir,
    load_suite,
    user_scenario,
    write_traffic,
)
from sumo_uasmpc.scenarios import layouts as lay  # noqa: E402
from sumo_uasmpc.scenarios import traffic as tr  # noqa: E402
from sumo_uasmpc.scenarios.vtypes import VEHICLE_CLASSES  # noqa: E402
from sumo_uasmpc.sim.setup import resolve_scenario  # noqa: E402
from sumo_uasmpc.sumo.runtime import safety_arguments, sumo_binary  # noqa: E402

pytestmark = pytest.mark.sumo

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "networks"
NAMES = sorted(default_scenario_names())
MEDIUM = tr.DENSITY_LEVELS["urban"]["medium"]  # [veh/h/lane] the defaults' density
CROSS_NET = Path(sumo.SUMO_HOME) / "tools" / "game" / "cross" / "cross.net.xml"
SAFETY = ["--step-length", "0.1", *safety_arguments(), "--no-step-log", "true"]  # the project's options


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
    cmd = [str(sumo_binary("sumo")), "-n", str(net), "-r", ",".join(map(str, routes)),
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
    """The defaults generated once with the command that regenerates the shipped folders."""
    out = tmp_path_factory.mktemp("defaults") / "networks"
    assert main(["generate", "--suite", str(DEFAULTS_SUITE), "--out", str(out), "--force"]) == 0
    return out


def _net(name: str, **kw):
    return sumolib.net.readNet(str(default_scenario(name).net_file), **kw)


# ------------------------------------------------------------------------------ default scenarios


def test_defaults_are_suite_entries_regenerated_byte_identically_as_the_shipped_files(built, tmp_path):
    entries = load_suite(DEFAULTS_SUITE)
    assert [e.name for e in entries] == NAMES == ["four_way_priority", "four_way_signalized"]
    for e in entries:  # a left turn from the minor (south) arm at medium density
        assert (e.spec.layout, e.spec.maneuver, e.spec.density) == (e.name, "left", "medium")
    second = tmp_path / "again"
    generate_suite(DEFAULTS_SUITE, second)
    first_files = _tree_bytes(built)
    assert first_files == _tree_bytes(second)
    generate_suite(DEFAULTS_SUITE, second, overwrite=True)  # regenerated in place: unchanged
    assert first_files == _tree_bytes(second)
    expected = {f"{n}/{f}" for n in NAMES for f in ("network.nod.xml", "network.edg.xml", "network.net.xml",
                                                     "traffic.rou.xml", "scenario.sumocfg", "scenario.yaml")}
    expected |= {"four_way_signalized/network.tll.xml", "suite.yaml"}  # the signal's programme; the index
    assert set(first_files) == expected
    assert first_files == _tree_bytes(SHIPPED), (
        "networks/ is stale: run python -m sumo_uasmpc generate --suite configs/suites/defaults.yaml "
        "--out networks --force")


@pytest.mark.parametrize("name", NAMES)
def test_default_network_layout(name):
    net = _net(name, withInternal=True)
    centre = net.getNode("C")
    assert centre.getCoord() == pytest.approx((0.0, 0.0))
    assert centre.getType() == ("priority" if name == "four_way_priority" else "traffic_light")
    for arm in "NESW":
        for eid in (f"{arm}2C", f"C2{arm}"):
            edge = net.getEdge(eid)
            car_lanes = [ln for ln in edge.getLanes() if ln.allows("passenger")]
            assert len(car_lanes) == 1
            # the signalized junction has sidewalks (lane 0, pedestrians only) for its crossings
            assert edge.getLaneNumber() == (2 if name == "four_way_signalized" else 1)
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
        # green 30 s, yellow 4 s, all-red 3 s per direction group, then the exclusive pedestrian phase
        assert {p.duration for p in programme.getPhases()} == {30, 4, 3, *lay.PEDESTRIAN_PHASE}
        tl = ET.parse(s.net_file).getroot().find("tlLogic")
        assert tl.get("type") == "static" and float(tl.get("offset")) == lay.SIGNAL_OFFSET
    assert 0 < s.ego_depart < s.end_time and s.density_veh_h_lane == MEDIUM


@pytest.mark.parametrize("name", NAMES)
def test_default_routes_state_density_and_cover_every_movement(name):
    s = default_scenario(name)
    desc = yaml.safe_load((default_scenario_dir(name) / "scenario.yaml").read_text())
    text = s.route_files[0].read_text()
    assert "200 veh/h/lane" in text
    root = ET.parse(s.route_files[0]).getroot()
    routes = {r.get("id"): r.get("edges") for r in root.findall("route")}
    vehicles = root.findall("vehicle")
    assert {v.get("route") for v in vehicles} == set(routes)  # all 12 movements are driven
    assert len(routes) == 12
    departs = [float(v.get("depart")) for v in vehicles]
    window = desc["traffic"]["window_s"][1]
    assert window == s.end_time  # departures until the ego's time limit
    assert departs == sorted(departs) and 0 <= departs[0] and departs[-1] < window
    per_arm = {arm: sum(v.get("route").startswith(f"{arm}2C.") for v in vehicles) for arm in "NESW"}
    for arm, count in per_arm.items():  # exact counts; the minor road of the priority junction carries half
        factor = lay.MINOR_RATE_FACTOR if name == "four_way_priority" and arm in "NS" else 1.0
        assert count == round(MEDIUM * factor * window / 3600.0), (arm, count)
    types = {v.get("type") for v in vehicles}
    assert "car" in types and types & {"truck", "bus"} and types <= set(VEHICLE_CLASSES)
    for v in vehicles:  # heavy vehicles only go straight on the major road
        if v.get("type") in ("truck", "bus"):
            assert v.get("route") in ("E2C.straight", "W2C.straight"), v.attrib
    assert bool(root.findall("person")) == (name == "four_way_signalized")  # pedestrians on the crossings
    # ego's insertion point is kept clear
    s_departs = [float(v.get("depart")) for v in vehicles if v.get("route").startswith("S2C.")]
    assert not any(s.ego_depart - tr.EGO_LEAD_GAP < t < s.ego_depart + tr.EGO_CLEAR_WINDOW for t in s_departs)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("seed", [1, 3])
def test_default_scenario_runs_300s_clean_and_traffic_meets_the_ego(name, seed, built, tmp_path):
    s = load_scenario_dir(built / name)  # == the shipped files (checked above)
    ego = _ego_routes_file(tmp_path / "ego.rou.xml", s.ego_route, s.ego_depart)
    res = _run_sumo(tmp_path, s.net_file, [*s.route_files, ego], end=300, seed=seed, fcd=True)
    _assert_clean(res)
    assert res["stats"].find("vehicles").get("running") == "0"  # everyone (ego included) arrived

    lane = "S2C_1" if name == "four_way_signalized" else "S2C_0"  # the car lane (beside the sidewalk)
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
        if e.get("lane") == lane:
            stopped |= float(e.get("speed")) < 0.1
            follower |= any(v.get("lane") == lane and float(v.get("pos")) < float(e.get("pos"))
                            for v in vehs.values())
    assert ego_times and ego_times[-1] < s.end_time  # the ego gets through within the time limit
    # the streams the ego must yield to: the major road at the priority junction, oncoming
    # traffic (north approach) on the permissive green of the signal
    foes = ("E2C.", "W2C.") if name == "four_way_priority" else ("N2C.",)
    assert any(v.startswith(foes) for v in conflicts), f"no moving {foes} vehicle near the ego at the junction"
    assert follower, "no background vehicle followed the ego on its approach"
    if name == "four_way_signalized":
        assert stopped, "the ego should reach the stop line on red"


@pytest.mark.parametrize("name", NAMES)
def test_scenario_name_resolves_to_the_shipped_folder(name, tmp_path):
    res = resolve_scenario(load_config(None, [f"scenario.name={name}"]), tmp_path)
    folder = (SHIPPED / name).resolve()
    assert res.net_file == folder / "network.net.xml" and res.route_files == (folder / "traffic.rou.xml",)
    desc = yaml.safe_load((folder / "scenario.yaml").read_text())
    assert (res.ego_route, res.ego_depart, res.time_limit) == (tuple(desc["ego"]["route"]), desc["ego"]["depart_s"],
                                                               desc["ego"]["time_limit_s"])
    assert (res.density, res.density_unit) == (MEDIUM, "veh/h/lane")
    assert _listing(tmp_path) == []  # nothing generated


def test_density_override_regenerates_the_traffic_in_the_work_folder(tmp_path):
    name = "four_way_signalized"
    res = resolve_scenario(load_config(None, [f"scenario.name={name}", "scenario.density=300", "seed=7"]), tmp_path)
    (routes,) = res.route_files
    assert routes.parent == tmp_path and res.net_file == (SHIPPED / name / "network.net.xml").resolve()
    assert res.density == 300 and "300 veh/h/lane" in routes.read_text()
    # the same as the folder's traffic written again with the run's seed ...
    again = write_traffic(SHIPPED / name, tmp_path / "again.rou.xml", 300, seed=7)
    assert again.read_bytes() == routes.read_bytes()
    shipped = ET.parse(SHIPPED / name / "traffic.rou.xml").getroot()
    new = ET.parse(routes).getroot()
    # ... with 1.5 x the vehicles and pedestrians of the shipped 200 veh/h/lane, and the same routes
    for tag in ("vehicle", "person"):
        assert 1.3 < len(new.findall(tag)) / len(shipped.findall(tag)) < 1.7, tag
    assert [r.attrib for r in new.findall("route")] == [r.attrib for r in shipped.findall("route")]
    with pytest.raises(ScenarioError) as exc:  # above a lane's capacity
        resolve_scenario(load_config(None, ["scenario.density=5000"]), tmp_path / "x")
    assert exc.value.field == "scenario.density" and not (tmp_path / "x").exists()


# ----------------------------------------------------------------------------- user networks


def test_ego_route_between_on_a_sumo_network():
    assert ego_route_between(CROSS_NET, "1fi", "2fo") == ("1fi", "1si", "2o", "2fo")
    assert ego_route_between(CROSS_NET, "1fi", "1fi") == ("1fi",)


def test_ego_route_between_takes_no_u_turn_in_a_left_hand_network(tmp_path):
    # netgenerate's left-hand grids offer a U-turn at every junction, with SUMO direction 'T'
    # (right-hand networks say 't'); the shortest route from A0A1 to A1A0 is that U-turn
    import subprocess

    from sumo_fixtures import sumo_tool

    net = tmp_path / "lefthand.net.xml"
    subprocess.run([sumo_tool("netgenerate"), "--grid", "--grid.number", "3", "--grid.length", "100",
                    "--default.lanenumber", "1", "--lefthand", "-o", str(net)], check=True, capture_output=True)
    assert 'dir="T"' in net.read_text()
    route = ego_route_between(net, "A0A1", "A1A0")
    assert route[0] == "A0A1" and route[-1] == "A1A0" and len(route) > 2
    for a, b in zip(route, route[1:]):  # never back along the edge it came on
        assert (a[:2], a[2:]) != (b[2:], b[:2]), route
    check_route(net, route)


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
    # from -164719876 the way to the goal starts with a U-turn (onto 164719876), which ego routes
    # never take: the route starts on the edge after it
    start, goal = "164719876", "151495016#0"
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


def test_write_traffic_scales_with_density(tmp_path):
    folder = default_scenario_dir("four_way_priority")
    low = write_traffic(folder, tmp_path / "low.rou.xml", 100, seed=0)
    high = write_traffic(folder, tmp_path / "high.rou.xml", 400, seed=0)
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


@pytest.mark.parametrize("density", [0, -50.0, float("nan"), float("inf"), "300", True, 5000.0])
def test_bad_density_writes_nothing(density, tmp_path):
    out = tmp_path / "sub" / "t.rou.xml"
    if density != 5000.0:  # [veh/h] on a user network: no upper bound but the network's
        with pytest.raises(ScenarioError) as exc:
            generate_traffic(CROSS_NET, out, density_veh_h=density, seed=1)
        _assert_error(exc, CROSS_NET, "density_veh_h")
    if density != "300":  # a number in text is that number for a generated scenario
        with pytest.raises(ScenarioError) as exc:
            write_traffic(default_scenario_dir("four_way_priority"), out, density, seed=1)
        _assert_error(exc, default_scenario_dir("four_way_priority") / "scenario.yaml", "density")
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
    assert exc.value.field == "scenario.name" and "roundabout" in str(exc.value)
    assert exc.value.file == str(DEFAULTS_SUITE)
    with pytest.raises(ScenarioError) as exc:  # a shipped folder that was never generated
        load_scenario_dir(tmp_path)
    _assert_error(exc, tmp_path / "scenario.yaml", "scenario.dir")


def test_modules_import_in_any_order_without_libsumo():
    """The file models first (they import the layout catalogue), then every scenario module:
    no import cycle, and libsumo stays out (only sumo/bridge.py may load it)."""
    modules = ["sumo_uasmpc.config.scenario_files"] + [
        f"sumo_uasmpc.scenarios.{p.stem}" for p in sorted((REPO / "sumo_uasmpc" / "scenarios").glob("*.py"))]
    code = ("import importlib, sys\n"
            f"for m in {modules!r}: importlib.import_module(m)\n"
            "import sumo_uasmpc.scenarios as s; s.default_scenario('four_way_priority')\n"
            "print('libsumo' in sys.modules)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
    assert proc.returncode == 0 and proc.stdout.strip() == "False", proc.stderr


def _yaml_edit(path: Path, edit) -> None:
    data = yaml.safe_load(path.read_text())
    edit(data)
    path.write_text(yaml.safe_dump(data, sort_keys=False))


@pytest.mark.parametrize(
    "edit,field",
    [(lambda d: d.update(colour="red"), "colour: unknown key"),
     (lambda d: d["ego"].update(depart_s="soon"), "ego.depart_s: "),
     (lambda d: d["files"].pop("net"), "files.net: "),
     (lambda d: d.update(maneuver="u_turn"), "maneuver: "),
     (lambda d: d["density"].update(value=350.0), "density.value: "),
     (lambda d: d.update(format=2), "format: ")],
)  # fmt: skip
def test_bad_scenario_yaml_is_one_line_naming_file_and_field(edit, field, tmp_path, capsys):
    folder = tmp_path / "fwp"
    shutil.copytree(SHIPPED / "four_way_priority", folder)
    _yaml_edit(folder / "scenario.yaml", edit)
    with pytest.raises(ScenarioError):
        load_scenario_dir(folder)
    out = tmp_path / "run"
    assert main(["run", "--scenario", str(folder), "--out", str(out), "--quiet"]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{folder / 'scenario.yaml'}: {field}" in err, err
    assert not out.exists()


@pytest.mark.parametrize(
    "edit,field",
    [(lambda d: d.update(colour="red"), "colour: unknown key"),
     (lambda d: d["scenarios"][1].update(colour="red"), "scenarios[1].colour: unknown key"),
     (lambda d: d["scenarios"][0].update(seed=True), "scenarios[0].seed: "),
     (lambda d: d["scenarios"][1].update(density="rush_hour"), "scenarios[1].density: unknown level"),
     (lambda d: d["scenarios"][1].update(name="four_way_priority"), "scenarios[1].name: "),
     (lambda d: d["scenarios"][0].update(lanes=9), "scenarios[0].lanes: "),
     (lambda d: d.update(scenarios=[]), "scenarios: ")],
)  # fmt: skip
def test_bad_suite_file_is_one_line_naming_file_and_field(edit, field, tmp_path, capsys):
    suite = tmp_path / "suite.yaml"
    shutil.copy(DEFAULTS_SUITE, suite)
    _yaml_edit(suite, edit)
    with pytest.raises(ScenarioError) as exc:
        load_suite(suite)
    assert isinstance(exc.value, ConfigError) and str(exc.value).startswith(f"{suite}: {field}")
    assert main(["generate", "--suite", str(suite), "--out", str(tmp_path / "o")]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{suite}: {field}" in err, err
    assert not (tmp_path / "o").exists()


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
    assert str(err) == "a.net.xml: net_file: bad thing" and isinstance(err, ConfigError)
