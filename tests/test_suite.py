"""The scenario generator and the standard suite, with the real SUMO binaries (and libsumo for
the bridge's view of the agents and the closed loop).

Expert-only checks run the ``sumo`` binary in a subprocess (fast); the closed-loop runs are
marked slow but run by default.
"""

from __future__ import annotations

import math
import shutil
import subprocess
import xml.etree.ElementTree as ET
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import yaml

sumo = pytest.importorskip("sumo")
sumolib = pytest.importorskip("sumolib")

from sumo_uasmpc.cli import EXIT_BAD_INPUT, main  # noqa: E402
from sumo_uasmpc import scenarios as su  # noqa: E402
from sumo_uasmpc.scenarios import ScenarioError, check_route  # noqa: E402
from sumo_uasmpc.scenarios import layouts as lay  # noqa: E402
from sumo_uasmpc.sumo.runtime import sumo_binary  # noqa: E402

pytestmark = pytest.mark.sumo

REPO = Path(__file__).resolve().parents[1]
STANDARD = REPO / "configs" / "suites" / "standard.yaml"
LAYOUTS = list(lay.LAYOUTS)
CASES = [(layout, m) for layout in LAYOUTS for m in lay.LAYOUTS[layout].maneuvers]
#: The turn SUMO assigns to the junction link of each manoeuvre ('s' straight, 'l' left, 'r'
#: right; a roundabout's ring links are all 'r'/'l' so only the exit arm is checked there).
DIRECTION = {"left": "l", "right": "r", "straight": "s"}


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _listing(path: Path) -> list[str]:
    return sorted(str(p.relative_to(path)) for p in path.rglob("*")) if path.exists() else []


@pytest.fixture(autouse=True)
def _private_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("SUMO_UASMPC_CACHE", str(tmp_path_factory.getbasetemp() / "cache"))


@pytest.fixture(scope="module")
def standard(tmp_path_factory) -> Path:
    """The standard suite generated once with the command a user types."""
    out = tmp_path_factory.mktemp("suite") / "standard"
    assert main(["generate", "--suite", str(STANDARD), "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def medium(tmp_path_factory) -> dict[tuple[str, str], Path]:
    """Every layout x manoeuvre at medium density (seed 5)."""
    root = tmp_path_factory.mktemp("medium")
    return {(layout, m): _gen(root / f"{layout}-{m}", layout, m, "medium", 5) for layout, m in CASES}


def _gen(out: Path, layout: str, maneuver: str, density, seed: int, **kw) -> Path:
    su.generate_scenario(su.ScenarioSpec(layout, maneuver, density, seed, **kw), out)
    return out


# ------------------------------------------------------------------------------ layouts


@pytest.mark.parametrize("layout,maneuver", CASES)
def test_each_layout_builds_and_the_ego_route_is_the_manoeuvre(layout, maneuver, medium):
    folder = medium[(layout, maneuver)]
    sc = su.load_scenario_dir(folder)
    desc = yaml.safe_load((folder / "scenario.yaml").read_text())
    assert check_route(sc.net_file, sc.ego_route) == sc.ego_route == tuple(desc["ego"]["route"])
    for f in desc["files"]["sources"]:  # the netconvert sources are kept beside the network
        assert (folder / f).is_file()
    net = sumolib.net.readNet(str(sc.net_file), withPrograms=True)
    edges = [net.getEdge(e) for e in sc.ego_route]
    links = [c for a, b in zip(edges, edges[1:]) for c in a.getOutgoing()[b]]
    car_links = [c for c in links if c.getFromLane().allows("passenger")]
    assert car_links, "no car connection along the ego route"
    if maneuver == "merge":
        assert sc.ego_route[0] == "R2M" and net.getEdge("M2A").getLaneNumber() == net.getEdge("A2E").getLaneNumber() + 1
        assert net.getNode("A").getType() == "zipper"
    elif layout == "roundabout":
        n_ring = len(sc.ego_route) - 2  # right: 1 ring edge ... left: 3
        assert n_ring == {"right": 1, "straight": 2, "left": 3}[maneuver]
    elif layout != "highway_merge":
        junction_links = [c for c in car_links if c.getJunction().getID() == "C"]
        assert {c.getDirection() for c in junction_links} == {DIRECTION[maneuver]}
    # desc is complete
    for key in ("layout", "maneuver", "density", "seed", "ego", "sumo_version"):
        assert key in desc
    assert desc["density"]["unit"] == "veh/h/lane" and desc["density"]["level"] == "medium"
    assert desc["sumo_version"].startswith("1.")
    assert desc["ego"]["depart_s"] > 0 and desc["ego"]["time_limit_s"] > 0


def test_layout_features(medium):
    def net(layout, m):
        return sumolib.net.readNet(str(medium[(layout, m)] / "network.net.xml"), withPrograms=True,
                                   withInternal=True, withPedestrianConnections=True)

    pri = net("four_way_priority", "left")
    (left,) = pri.getEdge("S2C").getOutgoing()[pri.getEdge("C2W")]
    assert pri.getNode("C").getType() == "priority" and left.getState() == "m"  # the minor road yields
    sig = net("four_way_signalized", "left")
    assert sig.getNode("C").getType() == "traffic_light"
    crossings = [e for e in sig.getEdges(withInternal=True) if e.getFunction() == "crossing"]
    assert len(crossings) == 4
    phases = sig.getTLS("C").getPrograms()["0"].getPhases()
    n_cross = 4
    # crossings are green only in the exclusive pedestrian phase, with every vehicle red
    for ph in phases:
        cars, peds = ph.state[:-n_cross], ph.state[-n_cross:]
        assert "G" not in peds or set(cars) == {"r"}
    assert any(ph.state.endswith("G" * n_cross) for ph in phases)
    tj = net("t_junction", "left")
    assert not tj.hasEdge("C2N") and tj.getNode("C").getType() == "priority"
    rb = ET.parse(medium[("roundabout", "left")] / "network.net.xml").getroot()
    assert rb.find("roundabout") is not None
    art = net("arterial", "left")
    approach = art.getEdge("S2C")
    assert approach.getLaneNumber() == 3 and art.getEdge("S2St").getLaneNumber() == 2
    by_lane = {i: {c.getDirection() for c in approach.getLanes()[i].getOutgoing()} for i in range(3)}
    assert by_lane[2] == {"l"} and "l" not in by_lane[0] | by_lane[1]  # an exclusive left-turn lane
    assert approach.getSpeed() == pytest.approx(16.67)
    hw = net("highway_merge", "merge")
    assert hw.getEdge("W2M").getSpeed() == pytest.approx(27.78) and not hw.getEdge("W2M").allows("bicycle")
    # the acceleration lane tapers into the main lane's line: the zipper's internal lane runs
    # (nearly) straight, not 3.5 m sideways within 8 m, which no car's turning circle follows
    accel = hw.getEdge("M2A").getLanes()[0]
    (zipper,) = [c for c in accel.getOutgoing() if c.getViaLaneID()]
    shape = np.array(hw.getLane(zipper.getViaLaneID()).getShape())
    heading = np.arctan2(np.diff(shape[:, 1]), np.diff(shape[:, 0]))
    assert abs(shape[-1, 1] - shape[0, 1]) < 0.5 and np.abs(heading).max() < 0.1


def test_geometry_parameters_change_the_network(tmp_path):
    out = _gen(tmp_path / "wide", "four_way_priority", "left", "low", 1, lanes=2, speed=16.67, approach_length=300)
    net = sumolib.net.readNet(str(out / "network.net.xml"))
    edge = net.getEdge("S2C")
    assert edge.getLaneNumber() == 2 and edge.getSpeed() == pytest.approx(16.67)
    assert 280 < edge.getLength() < 300
    desc = yaml.safe_load((out / "scenario.yaml").read_text())
    assert desc["geometry"]["lanes"] == 2 and desc["geometry"]["approach_length_m"] == 300


# ------------------------------------------------------------------------------ traffic


def _measured_rates(folder: Path, tmp: Path) -> tuple[dict, float, int, Counter]:
    """(scenario.yaml, window end [s], vehicles SUMO inserted before it, route-file vehicles
    per source edge), running the folder's sumocfg with the ``sumo`` binary (no ego)."""
    desc = yaml.safe_load((folder / "scenario.yaml").read_text())
    end = desc["traffic"]["window_s"][1]
    trips = tmp / "trips.xml"
    proc = subprocess.run([str(sumo_binary("sumo")), "-c", str(folder / "scenario.sumocfg"), "--end", str(end + 300),
                           "--tripinfo-output", str(trips), "--no-step-log", "true", "--seed", "1"],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    departs = [float(t.get("depart")) for t in ET.parse(trips).getroot().iter("tripinfo")]
    inserted = sum(d < end for d in departs)
    routes = ET.parse(folder / "traffic.rou.xml").getroot()
    per_source = Counter(v.get("route").split(".")[0] for v in routes.iter("vehicle"))
    return desc, end, inserted, per_source


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("density", ["medium", 450])
def test_inserted_traffic_matches_the_requested_density(layout, density, tmp_path):
    maneuver = lay.LAYOUTS[layout].maneuvers[0]
    folder = _gen(tmp_path / "s", layout, maneuver, density, 3)
    desc, window, inserted, per_source = _measured_rates(folder, tmp_path)
    value = desc["density"]["value"]
    assert value == (su.DENSITY_LEVELS["motorway" if layout == "highway_merge" else "urban"]["medium"]
                     if density == "medium" else 450)
    lo = lay.build_layout(layout)
    requested_total = 0.0
    for source in lo.sources:
        requested = value * source.rate_factor * source.lanes * window / 3600.0  # [veh] over the window
        requested_total += requested
        assert abs(per_source[source.edge] - requested) <= max(1.0, 0.1 * requested), source.edge
    # what SUMO actually inserted within the window, per hour, against the request
    rate, want = inserted * 3600.0 / window, requested_total * 3600.0 / window
    assert abs(rate - want) <= 0.1 * want, (rate, want)


def test_class_mix_vtypes_and_pedestrians(medium):
    routes = ET.parse(medium[("four_way_signalized", "left")] / "traffic.rou.xml").getroot()
    vtypes = {t.get("id"): t for t in routes.iter("vType")}
    sizes = {k: (float(t.get("length")), float(t.get("width"))) for k, t in vtypes.items()}
    assert {t.get("vClass") for t in vtypes.values()} == {"passenger", "truck", "bus", "motorcycle", "bicycle", "pedestrian"}
    assert sizes["car"] == (4.5, 1.8) and sizes["truck"][0] >= 10 and sizes["bus"][0] >= 10
    assert sizes["motorcycle"][0] < 2.5 and sizes["bicycle"][1] < 1.0 and sizes["pedestrian"][0] < 0.5
    assert float(vtypes["bicycle"].get("maxSpeed")) < 8 and float(vtypes["pedestrian"].get("maxSpeed")) < 2
    persons = routes.findall("person")
    assert persons and all(p.find("walk") is not None for p in persons)
    # over the whole suite's medium set every class appears; heavy vehicles only go straight
    used: Counter = Counter()
    for folder in medium.values():
        root = ET.parse(folder / "traffic.rou.xml").getroot()
        for v in root.iter("vehicle"):
            used[v.get("type")] += 1
            if v.get("type") in ("truck", "bus"):
                assert v.get("route").endswith(".straight"), v.attrib
        if "highway_merge" in folder.name:
            assert not any(v.get("type") == "bicycle" for v in root.iter("vehicle"))
    assert set(used) == {"car", "truck", "bus", "motorcycle", "bicycle"}
    assert 0.6 < used["car"] / sum(used.values()) < 0.9


def test_bridge_sees_every_class_with_its_true_class(medium):
    """The SUMO-driven ego through the signalized junction: the neighbour query returns the
    crossing pedestrians and the vehicles, each with the class of its vType."""
    from sumo_uasmpc.sumo.bridge import EgoSpec, SumoBridge, SumoRun

    folder = medium[("four_way_signalized", "right")]
    sc = su.load_scenario_dir(folder)
    vclass = {t.get("id"): t.get("vClass") for t in ET.parse(sc.route_files[0]).getroot().iter("vType")}
    type_of = {v.get("id"): v.get("type") for v in ET.parse(sc.route_files[0]).getroot()
               if v.tag in ("vehicle", "person")}
    seen: dict[str, str] = {}
    run = SumoRun(net_file=sc.net_file, route_files=sc.route_files, seed=1, extra_args=("--no-warnings",))
    with SumoBridge(run, EgoSpec(sc.ego_route, depart=sc.ego_depart), controlled=False, radius=60.0, a_max=64) as b:
        b.start()
        while b.ego_present() and b.time < sc.end_time:
            for a in b.observe().agents:
                seen[a.agent_id] = a.vclass
            b.step()
    assert "pedestrian" in seen.values()
    expected = {"passenger": "car", "truck": "truck", "bus": "bus", "motorcycle": "motorcycle",
                "bicycle": "bicycle", "pedestrian": "pedestrian"}
    for aid, cls in seen.items():
        assert cls == expected[vclass[type_of[aid]]], aid


# ------------------------------------------------------------------------------ determinism and bad input


def test_same_arguments_and_seed_give_byte_identical_folders(tmp_path):
    a = _gen(tmp_path / "a", "four_way_signalized", "left", "high", 9)
    b = _gen(tmp_path / "b", "four_way_signalized", "left", "high", 9)
    c = _gen(tmp_path / "c", "four_way_signalized", "left", "high", 10)
    ta, tb, tc = _tree(a), _tree(b), _tree(c)
    assert ta == tb
    assert ta["traffic.rou.xml"] != tc["traffic.rou.xml"] and ta["network.net.xml"] == tc["network.net.xml"]
    assert str(tmp_path) not in ta["network.net.xml"].decode()  # no absolute paths leak into files
    # the CLI writes the same folder
    assert main(["generate", "four_way_signalized", "--maneuver", "left", "--density", "high", "--seed", "9",
                 "--out", str(tmp_path / "cli")]) == 0
    assert _tree(tmp_path / "cli") == ta


@pytest.mark.parametrize(
    "argv,field",
    [(["nowhere", "--maneuver", "left", "--density", "low"], "layout"),
     (["t_junction", "--maneuver", "straight", "--density", "low"], "maneuver"),
     (["four_way_priority", "--maneuver", "merge", "--density", "low"], "maneuver"),
     (["roundabout", "--maneuver", "u_turn", "--density", "low"], "maneuver"),
     (["highway_merge", "--maneuver", "left", "--density", "low"], "maneuver"),
     (["arterial", "--maneuver", "left", "--density", "-100"], "density"),
     (["arterial", "--maneuver", "left", "--density", "0"], "density"),
     (["arterial", "--maneuver", "left", "--density", "nan"], "density"),
     (["arterial", "--maneuver", "left", "--density", "rush_hour"], "density"),
     (["arterial", "--maneuver", "left", "--density", "low", "--seed", "-1"], "seed"),
     (["arterial", "--maneuver", "left", "--density", "low", "--lanes", "0"], "lanes"),
     (["arterial", "--maneuver", "left", "--density", "low", "--speed", "-3"], "speed"),
     (["roundabout", "--maneuver", "left", "--density", "low", "--approach-length", "5"], "approach_length"),
     (["roundabout", "--maneuver", "left", "--density", "low", "--time-limit", "0"], "time_limit"),
     (["roundabout", "--density", "low"], "--maneuver")],
)  # fmt: skip
def test_bad_parameters_exit_2_and_leave_no_folder(argv, field, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["generate", *argv, "--out", str(out)]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{field}" in err, err
    assert _listing(tmp_path) == []


def test_bad_parameters_name_the_field_and_offered_manoeuvres(tmp_path):
    with pytest.raises(ScenarioError) as exc:
        su.generate_scenario(su.ScenarioSpec("t_junction", "straight", "low"), tmp_path / "x")
    assert exc.value.field == "maneuver" and "['left', 'right']" in str(exc.value)
    with pytest.raises(ScenarioError) as exc:
        su.generate_scenario(su.ScenarioSpec("highway_merge", "merge", -5.0), tmp_path / "x")
    assert exc.value.field == "density"
    assert _listing(tmp_path) == []


def test_existing_folder_is_kept_unless_forced(tmp_path):
    out = tmp_path / "s"
    out.mkdir()
    (out / "mine.txt").write_text("keep")
    with pytest.raises(ScenarioError) as exc:
        su.generate_scenario(su.ScenarioSpec("t_junction", "left", "low"), out)
    assert exc.value.field == "out" and (out / "mine.txt").read_text() == "keep"
    # a folder that is not a generated one is never replaced, not even with overwrite
    with pytest.raises(ScenarioError, match="holds no generated scenario"):
        su.generate_scenario(su.ScenarioSpec("t_junction", "left", "low"), out, overwrite=True)
    assert (out / "mine.txt").read_text() == "keep"
    shutil.rmtree(out)
    su.generate_scenario(su.ScenarioSpec("t_junction", "left", "low"), out)
    (out / "stale.txt").write_text("from an older generation")
    su.generate_scenario(su.ScenarioSpec("t_junction", "left", "low"), out, overwrite=True)  # replaced whole
    assert not (out / "stale.txt").exists() and (out / "scenario.yaml").is_file()
    assert _listing(tmp_path) == ["s"] + [f"s/{p}" for p in _listing(out)]  # no temporary leftovers


def test_load_scenario_dir_rejects_broken_folders(tmp_path, medium):
    with pytest.raises(ScenarioError) as exc:
        su.load_scenario_dir(tmp_path)
    assert exc.value.field == "scenario.dir"
    broken = tmp_path / "broken"
    broken.mkdir()
    src = medium[("t_junction", "left")]
    (broken / "scenario.yaml").write_bytes((src / "scenario.yaml").read_bytes())
    with pytest.raises(ScenarioError) as exc:
        su.load_scenario_dir(broken)
    assert exc.value.field == "files.net"
    assert main(["run", "--scenario", str(broken), "--out", str(tmp_path / "run"), "--quiet"]) == EXIT_BAD_INPUT
    assert not (tmp_path / "run").exists()


# ------------------------------------------------------------------------------ the standard suite


def test_standard_suite_covers_every_layout_manoeuvre_and_level():
    entries = su.load_suite(STANDARD)
    assert len(entries) >= 24
    combos = {(e.spec.layout, e.spec.maneuver, e.spec.density) for e in entries}
    assert combos == {(layout, m, d) for layout, m in CASES for d in ("low", "medium", "high")}
    assert len({e.spec.seed for e in entries}) == len(entries)  # a fixed seed each


def test_suite_file_errors_name_the_entry(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"scenarios": [{"layout": "t_junction", "maneuver": "left", "density": "low", "seed": 1},
                                                 {"layout": "t_junction", "maneuver": "straight", "density": "low", "seed": 2}]}))
    with pytest.raises(ScenarioError) as exc:
        su.load_suite(bad)
    assert exc.value.field == "scenarios[1].maneuver"
    bad.write_text(yaml.safe_dump({"scenarios": [{"layout": "t_junction", "maneuver": "left", "density": "low",
                                                  "seed": 1, "colour": "red"}]}))
    with pytest.raises(ScenarioError) as exc:
        su.load_suite(bad)
    assert exc.value.field == "scenarios[0].colour"
    assert main(["generate", "--suite", str(bad), "--out", str(tmp_path / "o")]) == EXIT_BAD_INPUT
    assert not (tmp_path / "o").exists()


def test_suite_folders_equal_single_generation(standard, tmp_path):
    entries = su.load_suite(STANDARD)
    assert yaml.safe_load((standard / "suite.yaml").read_text())["scenarios"] == [e.name for e in entries]
    e = entries[7]
    su.generate_scenario(e.spec, tmp_path / "one", name=e.name)
    assert _tree(tmp_path / "one") == _tree(standard / e.name)


def test_every_standard_scenario_is_finished_by_the_expert_safely(standard):
    """SUMO's own driver as the ego: arrives within the time limit, no teleport, no collision
    (among all agents), every vehicle inserted, pedestrians walking where there are crossings,
    and the ego meets traffic from another approach than its own."""
    failures = []
    for e in su.load_suite(STANDARD):
        sc = su.load_scenario_dir(standard / e.name)
        r = su.expert_check(standard / e.name, seed=1)
        if not r.ok or r.inserted != r.loaded or not r.travel_time < sc.time_limit:
            failures.append((e.name, r))
        others = {m for m in r.met if not m.startswith(f"{sc.ego_route[0]}.")}
        assert others, f"{e.name}: the ego met no traffic from another approach"
        if e.spec.layout == "four_way_signalized":
            assert r.persons > 0 and any(m.startswith("ped.") for m in r.met), e.name
    assert not failures, failures


def test_the_signal_stops_the_ego_and_a_priority_junction_makes_it_yield(standard):
    """The expert stops at the red light of four_way_signalized (its free-flow trip is ~32 s)
    and, over the priority-junction scenarios, meets major-road (E/W) traffic."""
    r = su.expert_check(standard / "four_way_signalized-straight-low", seed=1)
    assert r.travel_time > 40.0
    met = set()
    for d in ("low", "medium", "high"):
        met |= set(su.expert_check(standard / f"four_way_priority-left-{d}", seed=1).met)
    assert any(m.startswith(("E2C.", "W2C.")) for m in met)


# ------------------------------------------------------------------------------ closed loop


CLOSED_LOOP = [("four_way_priority", "left"), ("four_way_signalized", "straight"), ("t_junction", "right"),
               ("roundabout", "straight"), ("arterial", "left"), ("highway_merge", "merge")]  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("layout,maneuver", CLOSED_LOOP)
def test_each_layout_runs_in_the_closed_loop_to_arrival(layout, maneuver, standard, tmp_path):
    from sumo_uasmpc.config import load_config
    from sumo_uasmpc.sim.loop import run_episode

    folder = standard / f"{layout}-{maneuver}-low"
    cfg = load_config(None, ["scenario.name=null", f"scenario.dir={folder}", "predictor.name=constant_velocity",
                             "logging.progress=false", "logging.predictions=false"])
    result = run_episode(cfg, tmp_path / "run")
    assert result.termination == "arrived", result.summary
    assert result.summary["at_fault_collisions"] == 0


def test_default_scenario_density_regenerates_its_traffic(tmp_path):
    from sumo_uasmpc.config import load_config
    from sumo_uasmpc.sim.setup import resolve_scenario

    cfg = load_config(None, ["scenario.density=400", "seed=4"])
    res = resolve_scenario(cfg, tmp_path)
    assert res.density == 400 and res.density_unit == "veh/h/lane"
    (routes,) = res.route_files
    assert routes.parent == tmp_path and "400 veh/h/lane" in routes.read_text()
    n = len(ET.parse(routes).getroot().findall("vehicle"))
    n_default = len(ET.parse(REPO / "networks" / "four_way_priority" / "traffic.rou.xml").getroot().findall("vehicle"))
    assert 1.6 < n / n_default < 2.4  # 400 against the shipped 200 veh/h/lane
    (tmp_path / "b").mkdir()
    other = resolve_scenario(load_config(None, ["scenario.density=400", "seed=5"]), tmp_path / "b")
    assert other.route_files[0].read_bytes() != routes.read_bytes()  # seeded by cfg.seed


def test_scenario_dir_in_config(tmp_path, medium):
    from sumo_uasmpc.config import ConfigError, load_config
    from sumo_uasmpc.sim.setup import resolve_scenario

    folder = medium[("roundabout", "left")]
    cfg = load_config(None, ["scenario.name=null", f"scenario.dir={folder}"])
    res = resolve_scenario(cfg, tmp_path)
    sc = su.load_scenario_dir(folder)
    assert (res.net_file, res.ego_route, res.ego_depart, res.time_limit) == (sc.net_file, sc.ego_route, sc.ego_depart, sc.time_limit)
    assert res.density == su.DENSITY_LEVELS["urban"]["medium"]
    bad = (["scenario.name=null", "scenario.net=x.net.xml"], ["scenario.name=four_way_priority"],
           ["scenario.name=null", "scenario.density=100"])
    for extra in bad:
        with pytest.raises(ConfigError) as exc:
            load_config(None, [f"scenario.dir={folder}", *extra])
        assert "scenario" in str(exc.value) and "dir" in str(exc.value)


def test_plot_scenario_draws_the_ego_route(medium, tmp_path):
    png = su.plot_scenario(medium[("arterial", "left")], tmp_path / "fig.png")
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    import matplotlib.image as mpimg

    img = mpimg.imread(png)
    red = (img[..., 0] > 0.9) & (img[..., 1] < 0.2) & (img[..., 2] < 0.2)
    assert red.sum() > 200  # the ego route is drawn
    assert math.isfinite(float(img.mean()))
