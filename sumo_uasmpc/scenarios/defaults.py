"""Scenario generation: the two default intersections, their traffic, and user networks.

Default scenarios (regenerate with ``python -m sumo_uasmpc.scenarios.defaults [ROOT]``):

* ``four_way_priority``: an unsignalized 4-way priority junction. The major road runs east-west,
  the minor road north-south yields. One lane per direction, 200 m approaches, 13.89 m/s limit.
* ``four_way_signalized``: the same geometry with a static (fixed-time) traffic light, 70 s
  cycle, permissive left turns.

In both, the ego turns LEFT from the south (minor) approach into the west exit, route
``S2C -> C2W``, departing at 30 s. At the priority junction it must yield to both major
streams and to oncoming minor traffic; at the signal it arrives on red, then turns on a
permissive green and must yield to the oncoming (north) queue.

Background traffic is written with ``xml.etree`` as individual vehicles with fixed, seeded
departure times (0-120 s) on all four approaches and all twelve turning movements, at a stated
density (default 200 veh/h per approach lane, written into the route file). The ego is *not*
in the route files: the bridge inserts it from :class:`Scenario` (``ego_route``, ``ego_depart``).

User networks (``--net``): :func:`ego_route_between` finds a passenger-car route between two
edges with sumolib, :func:`generate_traffic` writes random traffic with SUMO's
``randomTrips.py``. Bad input raises :class:`ScenarioError`, and no output file is written.

Generated scenarios (six layouts, manoeuvres, density levels, the standard suite) are built
on this module by ``sumo_uasmpc.scenarios.layouts`` (network builders) and
``sumo_uasmpc.scenarios.suite`` (traffic, scenario folders, suites); see docs/scenarios.md.

This module never imports libsumo (only ``bridge`` does): it uses sumolib and the SUMO
binaries through subprocesses.
"""

from __future__ import annotations

import argparse
import math
import numbers
import random
import re
import sys
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Optional, Sequence

from sumo_uasmpc.files import write_bytes
from sumo_uasmpc.sumo.runtime import add_safety_options, last_error_line, run_tool, sumo_binary, sumo_tool

__all__ = [
    "DEFAULT_SCENARIOS",
    "Scenario",
    "ScenarioError",
    "build_default_scenarios",
    "check_route",
    "default_scenario",
    "ego_route_between",
    "generate_traffic",
    "load_network",
    "netconvert_plain",
    "main",
    "user_scenario",
    "write_default_traffic",
]


class ScenarioError(ValueError):
    """A bad scenario input: the file, the offending field, and what is wrong.

    ``str()`` is one line, ``"<file>: <field>: <message>"``, suitable for a CLI error
    (exit status 2).
    """

    def __init__(self, file: object, field: str, message: str) -> None:
        self.file = str(file)
        self.field = field
        self.message = " ".join(str(message).split())  # one line, whatever the cause text was
        super().__init__(f"{self.file}: {self.field}: {self.message}")


# --------------------------------------------------------------------------------------------
# Atomic, deterministic file output
# --------------------------------------------------------------------------------------------


def _xml_bytes(root: ET.Element) -> bytes:
    """Serialise an element tree deterministically (insertion-ordered attributes, 4-space
    indentation, UTF-8 declaration, trailing newline)."""
    ET.indent(root, space="    ")
    return ET.tostring(root, encoding="UTF-8", xml_declaration=True) + b"\n"


def _fmt(value: float) -> str:
    """Format a number for XML without float noise (two decimals, trailing zeros removed)."""
    text = f"{value:.2f}".rstrip("0").rstrip(".")
    return "0" if text in ("-0", "") else text


# --------------------------------------------------------------------------------------------
# Default networks
# --------------------------------------------------------------------------------------------

APPROACH_LENGTH = 200.0  # [m] node-to-centre distance of every arm
SPEED_LIMIT = 13.89  # [m/s] 50 km/h on every edge
LANES_PER_DIRECTION = 1  # one lane each way: the ego never has to change lanes
LANE_WIDTH = 3.5  # [m] urban arterial lane, room for 2.5 m wide trucks and buses (SUMO default 3.2)
JUNCTION_RADIUS = 8.0  # [m] kerb radius of an urban junction that trucks and buses turn through
MAJOR_PRIORITY = 3  # east-west road
MINOR_PRIORITY = 1  # north-south road (yields at the priority junction)

#: Arm name -> unit vector from the centre (x east, y north).
_ARMS: dict[str, tuple[int, int]] = {"N": (0, 1), "E": (1, 0), "S": (0, -1), "W": (-1, 0)}
_MAJOR_ARMS = ("E", "W")
#: Arm -> (left, straight, right) exit arms for a vehicle entering from that arm (right-hand traffic).
_TURNS: dict[str, dict[str, str]] = {
    "S": {"left": "W", "straight": "N", "right": "E"},
    "N": {"left": "E", "straight": "S", "right": "W"},
    "E": {"left": "S", "straight": "W", "right": "N"},
    "W": {"left": "N", "straight": "E", "right": "S"},
}

#: Static signal timing of ``four_way_signalized`` [s] (netconvert builds the phases from it).
TLS_GREEN = 30  # [s] green per direction group (E-W, then N-S); left turns are permissive
TLS_YELLOW = 4  # [s]
TLS_ALLRED = 1  # [s] clearance between groups
#: [s] programme offset, as netconvert's ``--tls.quarter-offset`` sets it for the 70 s cycle
#: (a test checks the value). Phase order: E-W green, yellow, all-red, N-S green, yellow,
#: all-red. With it the ego (departing at 30 s) reaches the stop line on red while E-W traffic
#: crosses in front of it, then turns on the permissive N-S green while the oncoming queue
#: discharges: it must stop AND yield.
TLS_OFFSET = 17


def _in_edge(arm: str) -> str:
    return f"{arm}2C"


def _out_edge(arm: str) -> str:
    return f"C2{arm}"


def _nodes_xml(center_type: str) -> ET.Element:
    root = ET.Element("nodes")
    root.append(ET.Comment(" built by sumo_uasmpc.scenarios.defaults; coordinates in metres, x east, y north "))
    attrs = {"id": "C", "x": "0", "y": "0", "type": center_type, "radius": _fmt(JUNCTION_RADIUS)}
    if center_type == "traffic_light":
        attrs["tlType"] = "static"
    ET.SubElement(root, "node", attrs)
    for arm, (dx, dy) in _ARMS.items():
        ET.SubElement(
            root,
            "node",
            {"id": arm, "x": _fmt(dx * APPROACH_LENGTH), "y": _fmt(dy * APPROACH_LENGTH), "type": "priority"},
        )
    return root


def _edges_xml() -> ET.Element:
    root = ET.Element("edges")
    root.append(
        ET.Comment(
            f" major road E-W (priority {MAJOR_PRIORITY}), minor road N-S (priority {MINOR_PRIORITY}); "
            f"{LANES_PER_DIRECTION} lane per direction, {SPEED_LIMIT} m/s "
        )
    )
    for arm in _ARMS:
        prio = MAJOR_PRIORITY if arm in _MAJOR_ARMS else MINOR_PRIORITY
        common = {
            "priority": str(prio),
            "numLanes": str(LANES_PER_DIRECTION),
            "speed": _fmt(SPEED_LIMIT),
            "width": _fmt(LANE_WIDTH),
        }
        ET.SubElement(root, "edge", {"id": _in_edge(arm), "from": arm, "to": "C", **common})
        ET.SubElement(root, "edge", {"id": _out_edge(arm), "from": "C", "to": arm, **common})
    return root


#: netconvert's header comment holds a timestamp and absolute paths: replaced for byte-identical output.
_HEADER_RE = re.compile(rb"<!-- generated on .*?-->\s*", re.DOTALL)


def _netconvert(name: str, nodes: bytes, edges: bytes, signalized: bool) -> bytes:
    """Build ``<name>.net.xml`` of a default scenario from plain node/edge XML (bytes)."""
    options: list[object] = []
    if signalized:
        options = [
            "--tls.default-type", "static",
            "--tls.green.time", TLS_GREEN,
            "--tls.yellow.time", TLS_YELLOW,
            "--tls.allred.time", TLS_ALLRED,
            "--tls.quarter-offset", "C",  # see TLS_OFFSET
        ]  # fmt: skip
    return netconvert_plain(name, {"nod": nodes, "edg": edges}, options)


#: Plain-XML suffix -> the netconvert option that reads it.
_PLAIN_OPTIONS = {"nod": "--node-files", "edg": "--edge-files", "con": "--connection-files", "tll": "--tllogic-files"}


def netconvert_plain(name: str, sources: dict[str, bytes], options: Sequence[object] = ()) -> bytes:
    """Build a network with netconvert from plain XML and return the ``.net.xml`` bytes.

    sources: suffix ('nod', 'edg', 'con', 'tll') -> file content, written as
    ``<name>.<suffix>.xml``; options: further netconvert arguments. Always: no U-turns, the
    coordinates kept as given (no offset normalisation), corner detail 5. Runs in a private
    temporary folder with relative file names and replaces netconvert's timestamped header,
    so that the output is byte-identical for the same input. RuntimeError if netconvert fails.
    """
    unknown = set(sources) - set(_PLAIN_OPTIONS)
    if unknown:
        raise ValueError(f"unknown plain-XML kinds {sorted(unknown)}; known: {sorted(_PLAIN_OPTIONS)}")
    with tempfile.TemporaryDirectory(prefix="uasmpc-netconvert-") as tmp:
        directory = Path(tmp)
        cmd: list[object] = [sumo_binary("netconvert")]
        for suffix in _PLAIN_OPTIONS:  # fixed order: the command line is part of the reproducibility
            if suffix in sources:
                (directory / f"{name}.{suffix}.xml").write_bytes(sources[suffix])
                cmd += [_PLAIN_OPTIONS[suffix], f"{name}.{suffix}.xml"]
        out = directory / f"{name}.net.xml"
        cmd += [
            "--output-file", out,
            "--no-turnarounds", "true",  # no U-turns: every background route is a real movement
            "--offset.disable-normalization", "true",  # keep the junction centre at (0, 0)
            "--junctions.corner-detail", "5",
            "--no-warnings", "true",
            *options,
        ]  # fmt: skip
        proc = run_tool(cmd, cwd=directory)
        if proc.returncode != 0 or not out.exists():
            raise RuntimeError(f"netconvert failed for {name}: {last_error_line(proc)}")
        data = out.read_bytes()
    files = " and ".join(f"{name}.{s}.xml" for s in _PLAIN_OPTIONS if s in sources)
    comment = f"<!-- built by sumo_uasmpc.scenarios.defaults from {files} with netconvert -->\n"
    data, count = _HEADER_RE.subn(comment.encode(), data, count=1)
    if count != 1:  # a future SUMO changed the header: better fail than write non-reproducible files
        raise RuntimeError("netconvert output header not recognised; cannot make it reproducible")
    return data


# --------------------------------------------------------------------------------------------
# Default traffic
# --------------------------------------------------------------------------------------------

#: Background vehicle types (SUMO Krauss model). Sizes [m], accel/decel [m/s^2], maxSpeed [m/s].
VEHICLE_TYPES: tuple[dict[str, str], ...] = (
    {"id": "car", "vClass": "passenger", "length": "4.5", "width": "1.8", "minGap": "2.5",
     "accel": "2.6", "decel": "4.5", "emergencyDecel": "9", "maxSpeed": "50", "sigma": "0.5",
     "color": "yellow"},
    {"id": "truck", "vClass": "truck", "length": "12", "width": "2.5", "minGap": "3",
     "accel": "1.3", "decel": "4", "emergencyDecel": "7", "maxSpeed": "25", "sigma": "0.5",
     "guiShape": "truck", "color": "blue"},
    {"id": "bus", "vClass": "bus", "length": "12", "width": "2.5", "minGap": "3",
     "accel": "1.2", "decel": "4", "emergencyDecel": "7", "maxSpeed": "22", "sigma": "0.5",
     "guiShape": "bus", "color": "green"},
)  # fmt: skip
TURN_SHARES: dict[str, float] = {"straight": 0.6, "left": 0.2, "right": 0.2}
#: Type shares of the major road's THROUGH movements; every other movement is a car. Heavy
#: vehicles are through traffic on the arterial (a bus line, trucks): long vehicles turning or
#: crossing from the minor road make SUMO's junction model produce background-background
#: contacts (a turning 12 m vehicle's tail is still in the conflict area when the foe enters;
#: cf. eclipse-sumo/sumo#8952) and minor-road gridlock, which would pollute the ego's metrics.
MAJOR_THROUGH_TYPE_SHARES: dict[str, float] = {"car": 0.6, "truck": 0.25, "bus": 0.15}

#: [veh/h/lane] on every approach lane. At 200 the ego must find gaps in 400 veh/h of crossing
#: major-road traffic; at 250-300 SUMO's gap acceptance saturates the minor road and the ego
#: (first in its lane) waits 20-90 s depending on the SUMO seed, which makes episodes long.
DEFAULT_DENSITY = 200.0
TRAFFIC_BEGIN = 0.0  # [s] first background departure window start
TRAFFIC_END = 120.0  # [s] no background departures at or after this time
TRAFFIC_SEED = 20240611  # fixed: the default traffic is part of the benchmark
HEADWAY_JITTER = 0.3  # fraction of the mean headway by which each departure is shifted (uniform)
#: Approach -> departure phase offset as a fraction of the mean headway, so arms do not depart in sync.
_ARM_PHASE: dict[str, float] = {"W": 0.0, "E": 0.5, "S": 0.25, "N": 0.75}

EGO_FROM_ARM = "S"
EGO_TURN = "left"
EGO_ROUTE: tuple[str, ...] = (_in_edge(EGO_FROM_ARM), _out_edge(_TURNS[EGO_FROM_ARM][EGO_TURN]))  # S2C, C2W
EGO_DEPART = 30.0  # [s] traffic is established on every arm by then
EGO_TIME_LIMIT = 80.0  # [s] episode length after the ego departs (398 m route, ~30 s, plus waiting)
EGO_CLEAR_WINDOW = 3.0  # [s] no background departure on the ego's first edge this soon after EGO_DEPART
#: [s] nor this long before it, so that the ego reaches the junction first in its lane and makes
#: its own gap decision against the major road (followers behind it still react to it).
EGO_LEAD_GAP = 15.0


def _weighted_cycle(shares: dict[str, float], count: int, rng: random.Random) -> list[str]:
    """``count`` labels with exactly the given shares (largest-remainder rounding), shuffled."""
    raw = {k: v * count for k, v in shares.items()}
    counts = {k: int(math.floor(v)) for k, v in raw.items()}
    for k in sorted(raw, key=lambda k: (counts[k] - raw[k], k))[: count - sum(counts.values())]:
        counts[k] += 1
    labels = [k for k in shares for _ in range(counts[k])]
    rng.shuffle(labels)
    return labels


def _routes_xml(name: str, density: float, seed: int) -> ET.Element:
    """Background traffic of a default scenario as a ``<routes>`` element.

    Per approach lane ``density`` [veh/h/lane] gives a mean headway of 3600/density s;
    departures are at phase-shifted multiples of it with a seeded uniform jitter, in
    [TRAFFIC_BEGIN, TRAFFIC_END). Turning movements (TURN_SHARES) and the types of the major
    road's through vehicles (MAJOR_THROUGH_TYPE_SHARES) are assigned with exact shares in a
    seeded order; all other vehicles are cars. The ego's approach is kept clear from
    EGO_DEPART - EGO_LEAD_GAP to EGO_DEPART + EGO_CLEAR_WINDOW.
    """
    rng = random.Random(seed)
    root = ET.Element("routes")
    root.append(
        ET.Comment(
            f" scenario {name}: background traffic {_fmt(density)} veh/h/lane on every approach lane "
            f"({LANES_PER_DIRECTION} lane per approach, 4 approaches), departures in "
            f"[{_fmt(TRAFFIC_BEGIN)}, {_fmt(TRAFFIC_END)}) s, seed {seed}; turning shares {TURN_SHARES}; "
            f"vehicle types: cars, and on E-W through movements {MAJOR_THROUGH_TYPE_SHARES}. "
            f"Ego (added by the bridge, not in this file): route {' '.join(EGO_ROUTE)}, depart {_fmt(EGO_DEPART)} s. "
        )
    )
    for vtype in VEHICLE_TYPES:
        ET.SubElement(root, "vType", vtype)
    for arm in _ARMS:
        for turn in ("straight", "left", "right"):
            edges = f"{_in_edge(arm)} {_out_edge(_TURNS[arm][turn])}"
            ET.SubElement(root, "route", {"id": f"{arm}_{turn}", "edges": edges})

    vehicles: list[tuple[float, str, str, str]] = []  # (depart, id, type, route)
    for arm in _ARMS:
        headway = 3600.0 / density  # [s] mean departure interval on this approach lane
        times: list[float] = []
        k = 0
        while True:
            t = TRAFFIC_BEGIN + (k + _ARM_PHASE[arm]) * headway
            if t >= TRAFFIC_END:
                break
            t += rng.uniform(-HEADWAY_JITTER, HEADWAY_JITTER) * headway
            t = min(max(round(t, 1), TRAFFIC_BEGIN), TRAFFIC_END - 0.1)
            k += 1
            # keep the ego's insertion point free so that it departs exactly at EGO_DEPART
            if arm == EGO_FROM_ARM and EGO_DEPART - EGO_LEAD_GAP < t < EGO_DEPART + EGO_CLEAR_WINDOW:
                continue
            times.append(t)
        turns = _weighted_cycle(TURN_SHARES, len(times), rng)
        through = [i for i, turn in enumerate(turns) if turn == "straight"]
        types = ["car"] * len(times)
        if arm in _MAJOR_ARMS:
            for i, vtype in zip(through, _weighted_cycle(MAJOR_THROUGH_TYPE_SHARES, len(through), rng)):
                types[i] = vtype
        for i, (t, turn, vtype) in enumerate(zip(sorted(times), turns, types)):
            vehicles.append((t, f"{arm}.{i}", vtype, f"{arm}_{turn}"))

    for t, vid, vtype, route in sorted(vehicles):  # SUMO wants route files sorted by departure
        ET.SubElement(
            root,
            "vehicle",
            {"id": vid, "type": vtype, "route": route, "depart": f"{t:.1f}",
             "departLane": "best", "departSpeed": "max"},
        )  # fmt: skip
    return root


# --------------------------------------------------------------------------------------------
# Scenario description
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Scenario:
    """A runnable scenario.

    name: identifier; net_file: the SUMO network; route_files: background traffic (the ego is
    not in them); ego_route: edge ids the ego drives, in order; ego_depart [s] simulation time
    at which the bridge inserts the ego; time_limit [s]: episode length after ``ego_depart``;
    density_veh_h_lane [veh/h/lane]: the stated background density (on a user network with
    generated traffic, the insertion rate per fringe entry lane: see :func:`user_scenario`).
    """

    name: str
    net_file: Path
    route_files: tuple[Path, ...]
    ego_route: tuple[str, ...]
    ego_depart: float  # [s]
    time_limit: float  # [s]
    density_veh_h_lane: float  # [veh/h/lane]

    def __post_init__(self) -> None:
        object.__setattr__(self, "net_file", Path(self.net_file))
        object.__setattr__(self, "route_files", tuple(Path(p) for p in self.route_files))
        object.__setattr__(self, "ego_route", tuple(self.ego_route))
        if not self.ego_route:
            raise ScenarioError(self.net_file, "ego_route", "must contain at least one edge")
        if not (math.isfinite(self.ego_depart) and self.ego_depart >= 0):
            raise ScenarioError(self.net_file, "ego_depart", f"must be >= 0 s, got {self.ego_depart}")
        if not (math.isfinite(self.time_limit) and self.time_limit > 0):
            raise ScenarioError(self.net_file, "time_limit", f"must be > 0 s, got {self.time_limit}")
        if not (math.isfinite(self.density_veh_h_lane) and self.density_veh_h_lane > 0):
            raise ScenarioError(
                self.net_file, "density_veh_h_lane", f"must be > 0 veh/h/lane, got {self.density_veh_h_lane}"
            )

    @property
    def end_time(self) -> float:
        """Simulation time at which the episode ends [s]."""
        return self.ego_depart + self.time_limit


#: Default scenario name -> center junction type.
DEFAULT_SCENARIOS: dict[str, str] = {
    "four_way_priority": "priority",
    "four_way_signalized": "traffic_light",
}


def default_root() -> Path:
    """The repository root (holding ``networks/`` and ``routes/``)."""
    return Path(__file__).resolve().parents[2]


def default_scenario(name: str, root: Optional[Path] = None) -> Scenario:
    """The default scenario ``name`` ('four_way_priority' or 'four_way_signalized') under ``root``
    (default: the repository root). Raises ScenarioError if its files are missing (build them
    with :func:`build_default_scenarios`)."""
    root = default_root() if root is None else Path(root)
    if name not in DEFAULT_SCENARIOS:
        raise ScenarioError("<default scenarios>", "scenario", f"unknown scenario {name!r}; choose one of {sorted(DEFAULT_SCENARIOS)}")
    net = root / "networks" / name / f"{name}.net.xml"
    rou = root / "routes" / f"{name}.rou.xml"
    for path, field in ((net, "net_file"), (rou, "route_files")):
        if not path.is_file():
            raise ScenarioError(path, field, "missing; run `python -m sumo_uasmpc.scenarios.defaults` to build it")
    return Scenario(
        name=name,
        net_file=net,
        route_files=(rou,),
        ego_route=EGO_ROUTE,
        ego_depart=EGO_DEPART,
        time_limit=EGO_TIME_LIMIT,
        density_veh_h_lane=DEFAULT_DENSITY,
    )


def _sumocfg_xml(name: str) -> ET.Element:
    """A ``.sumocfg`` beside the net (paths relative to it) for viewing: ``sumo-gui -c ...``."""
    root = ET.Element("configuration")
    inp = ET.SubElement(root, "input")
    ET.SubElement(inp, "net-file", {"value": f"{name}.net.xml"})
    ET.SubElement(inp, "route-files", {"value": f"../../routes/{name}.rou.xml"})
    proc = ET.SubElement(root, "processing")
    add_safety_options(proc)
    time = ET.SubElement(root, "time")
    ET.SubElement(time, "step-length", {"value": "0.1"})
    return root


def _check_density(file: object, density: object, field: str = "density_veh_h_lane", unit: str = "veh/h/lane") -> None:
    """Raise ScenarioError unless ``density`` is a finite real number > 0 (bools and strings rejected)."""
    ok = isinstance(density, numbers.Real) and not isinstance(density, bool)
    if not (ok and math.isfinite(density) and density > 0):  # type: ignore[arg-type]
        raise ScenarioError(file, field, f"must be a number > 0 {unit}, got {density!r}")


def write_default_traffic(
    name: str, out_file: Path | str, density_veh_h_lane: float, seed: int = TRAFFIC_SEED
) -> Path:
    """Write the background traffic of default scenario ``name`` at another density (for
    density sweeps): ``density_veh_h_lane`` [veh/h/lane] on every approach lane, departure
    jitter, movements and types drawn with ``seed``. Atomic; returns ``out_file``. Use it with
    ``dataclasses.replace(default_scenario(name), route_files=(out,), density_veh_h_lane=d)``."""
    if name not in DEFAULT_SCENARIOS:
        raise ScenarioError(out_file, "scenario", f"unknown scenario {name!r}; choose one of {sorted(DEFAULT_SCENARIOS)}")
    _check_density(out_file, density_veh_h_lane)
    out = Path(out_file)
    write_bytes(out, _xml_bytes(_routes_xml(name, float(density_veh_h_lane), int(seed))))
    return out


def build_default_scenarios(root: Path, density: float = DEFAULT_DENSITY, seed: int = TRAFFIC_SEED) -> None:
    """(Re)build both default scenarios under ``root``, deterministically.

    Writes ``networks/<name>/<name>.nod.xml``, ``.edg.xml``, ``.net.xml``, ``.sumocfg`` and
    ``routes/<name>.rou.xml`` for each name in DEFAULT_SCENARIOS; a rerun gives byte-identical
    files (netconvert's timestamped header is replaced). density [veh/h/lane] on every
    approach lane; seed for departure jitter, movement and type order.
    """
    root = Path(root)
    _check_density(root, density)
    files: dict[Path, bytes] = {}  # everything is built first, so a failure writes nothing
    for name, center_type in DEFAULT_SCENARIOS.items():
        netdir = root / "networks" / name
        nodes, edges = _xml_bytes(_nodes_xml(center_type)), _xml_bytes(_edges_xml())
        files[netdir / f"{name}.nod.xml"] = nodes
        files[netdir / f"{name}.edg.xml"] = edges
        files[netdir / f"{name}.net.xml"] = _netconvert(name, nodes, edges, center_type == "traffic_light")
        files[netdir / f"{name}.sumocfg"] = _xml_bytes(_sumocfg_xml(name))
        files[root / "routes" / f"{name}.rou.xml"] = _xml_bytes(_routes_xml(name, float(density), int(seed)))
    for path, data in files.items():
        write_bytes(path, data, skip_unchanged=True)


# --------------------------------------------------------------------------------------------
# User networks (--net)
# --------------------------------------------------------------------------------------------


def load_network(net_file: Path | str):
    """Read a SUMO network with sumolib (internal junction lanes included).

    Raises ScenarioError(net_file, 'net_file', ...) if the file is missing, not XML, not a SUMO
    network, or has no edges.
    """
    import sumolib  # pure python; imported here so that importing this module stays cheap

    path = Path(net_file)
    if not path.is_file():
        raise ScenarioError(path, "net_file", "file does not exist")
    try:
        net = sumolib.net.readNet(str(path), withInternal=True)
    except Exception as exc:  # sumolib raises SAX errors, KeyError, ValueError ... on bad files
        raise ScenarioError(path, "net_file", f"not a valid SUMO network ({type(exc).__name__}: {exc})") from None
    if not net.getEdges(withInternal=False):
        raise ScenarioError(path, "net_file", "not a valid SUMO network (no edges)")
    return net


def ego_route_between(net_file: Path | str, from_edge: str, to_edge: str, vclass: str = "passenger") -> tuple[str, ...]:
    """Shortest (by length) route from ``from_edge`` to ``to_edge`` usable by ``vclass``, with
    no U-turn (``_shortest_route``).

    Returns the edge ids in driving order, both ends included. Raises ScenarioError naming the
    net file and the field ('net_file', 'from_edge', 'to_edge') when the network is bad, an edge
    id is unknown or closed to ``vclass``, or ``to_edge`` is not reachable from ``from_edge``.
    """
    net = load_network(net_file)
    edges = {}
    for field, edge_id in (("from_edge", from_edge), ("to_edge", to_edge)):
        if not net.hasEdge(edge_id) or net.getEdge(edge_id).getFunction() == "internal":
            raise ScenarioError(net_file, field, f"unknown edge id {edge_id!r}")
        edge = net.getEdge(edge_id)
        if not edge.allows(vclass):
            raise ScenarioError(net_file, field, f"edge {edge_id!r} does not allow vClass {vclass!r}")
        edges[field] = edge
    path = _shortest_route(edges["from_edge"], edges["to_edge"], vclass)
    if not path:
        raise ScenarioError(net_file, "to_edge", f"edge {to_edge!r} is not reachable from {from_edge!r} "
                                                 f"for vClass {vclass!r} without a U-turn")
    return tuple(e.getID() for e in path)


def _shortest_route(start, goal, vclass: str) -> list:
    """Dijkstra over sumolib edges (by length) through connections usable by ``vclass`` that
    are not turnarounds (SUMO direction ``t``): a car cannot drive the metre-radius U-turns that
    networks (OSM ones above all) offer at dead ends and junctions, and a shortest path that
    takes one is not a route to plan along."""
    import heapq

    best = {start.getID(): start.getLength()}
    prev: dict[str, object] = {}
    queue = [(start.getLength(), start.getID(), start)]
    while queue:
        cost, eid, edge = heapq.heappop(queue)
        if edge is goal:
            out = [edge]
            while out[-1].getID() in prev:
                out.append(prev[out[-1].getID()])
            return out[::-1]
        if cost > best.get(eid, float("inf")):
            continue
        for nxt, conns in edge.getOutgoing().items():
            if not nxt.allows(vclass) or nxt.getFunction() == "internal":
                continue
            if not any(c.getDirection() != "t" and c.getFromLane().allows(vclass) and c.getToLane().allows(vclass)
                       for c in conns):
                continue
            c2 = cost + nxt.getLength()
            if c2 < best.get(nxt.getID(), float("inf")):
                best[nxt.getID()] = c2
                prev[nxt.getID()] = edge
                heapq.heappush(queue, (c2, nxt.getID(), nxt))
    return []


def check_route(net_file: Path | str, edges: Sequence[str], vclass: str = "passenger") -> tuple[str, ...]:
    """Validate an explicit ego route: every edge exists and allows ``vclass``, and each edge
    has a lane connection usable by ``vclass`` to the next. Returns the route as a tuple.
    Raises ScenarioError(net_file, 'ego_route', ...) naming the first bad edge or link."""
    net = load_network(net_file)
    route = tuple(edges)
    if not route:
        raise ScenarioError(net_file, "ego_route", "is empty")
    for edge_id in route:
        if not net.hasEdge(edge_id) or net.getEdge(edge_id).getFunction() == "internal":
            raise ScenarioError(net_file, "ego_route", f"unknown edge id {edge_id!r}")
        if not net.getEdge(edge_id).allows(vclass):
            raise ScenarioError(net_file, "ego_route", f"edge {edge_id!r} does not allow vClass {vclass!r}")
    for a, b in zip(route, route[1:]):
        links = net.getEdge(a).getOutgoing().get(net.getEdge(b), [])
        if not any(c.getFromLane().allows(vclass) and c.getToLane().allows(vclass) for c in links):
            raise ScenarioError(net_file, "ego_route", f"edge {b!r} does not follow {a!r} (no connection for vClass {vclass!r})")
    return route


#: Vehicle-type distribution of generated traffic: type id -> probability.
TRAFFIC_MIX: dict[str, float] = {"car": 0.9, "truck": 0.1}


def _mix_additional() -> ET.Element:
    """The ``<vTypeDistribution id="uasmpc_mix">`` given to randomTrips/duarouter."""
    root = ET.Element("additional")
    dist = ET.SubElement(root, "vTypeDistribution", {"id": "uasmpc_mix"})
    for vtype in VEHICLE_TYPES:
        if vtype["id"] in TRAFFIC_MIX:
            ET.SubElement(dist, "vType", {**vtype, "probability": _fmt(TRAFFIC_MIX[vtype["id"]])})
    return root


def generate_traffic(
    net_file: Path | str,
    out_file: Path | str,
    density_veh_h: float,
    seed: int,
    end: float = 600.0,
    begin: float = 0.0,
    fringe_factor: float = 5.0,
) -> Path:
    """Random reactive traffic for a user network, written to ``out_file`` (.rou.xml).

    density_veh_h [veh/h]: vehicles inserted per hour into the whole network (randomTrips
    ``--period 3600/density``, departures evenly spaced); seed: randomTrips and duarouter seed;
    begin, end [s]: departure window; fringe_factor: how much more likely trips start and end
    at the network boundary (realistic through traffic). Types: TRAFFIC_MIX (car/truck) as a
    vTypeDistribution. Trips are validated (routed with duarouter; unroutable ones dropped).

    Raises ScenarioError for a bad network, density <= 0, or an empty window, and if no vehicle
    could be routed; in every failure case nothing is written. Returns ``out_file``.
    """
    out = Path(out_file)
    _check_density(net_file, density_veh_h, "density_veh_h", "veh/h")
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise ScenarioError(net_file, "seed", f"must be an integer >= 0, got {seed!r}")
    if not (math.isfinite(begin) and begin >= 0):
        raise ScenarioError(net_file, "begin", f"must be >= 0 s, got {begin}")
    if not (math.isfinite(end) and end > begin):
        raise ScenarioError(net_file, "end", f"must be > begin ({begin} s), got {end}")
    if not (math.isfinite(fringe_factor) and fringe_factor >= 1):
        raise ScenarioError(net_file, "fringe_factor", f"must be >= 1, got {fringe_factor}")
    net_path = Path(net_file)
    load_network(net_path)  # fail early with a clear message instead of a randomTrips traceback
    if out.is_dir():
        raise ScenarioError(out, "out_file", "is a directory")

    period = 3600.0 / float(density_veh_h)  # [s] between departures
    # intermediates go to the system temp dir; only the finished file is moved into place
    with tempfile.TemporaryDirectory(prefix="uasmpc-traffic-") as tmp:
        tmpdir = Path(tmp)
        add = tmpdir / "mix.add.xml"
        add.write_bytes(_xml_bytes(_mix_additional()))
        routes = tmpdir / "traffic.rou.xml"
        cmd = [
            sys.executable, sumo_tool("randomTrips.py"),
            "--net-file", net_path.resolve(),
            "--output-trip-file", tmpdir / "traffic.trips.xml",
            "--route-file", routes,
            "--additional-files", add,
            "--trip-attributes", 'type="uasmpc_mix" departLane="best" departSpeed="max"',
            "--edge-permission", "passenger",  # trips only between edges cars may use
            "--begin", _fmt(begin), "--end", _fmt(end),
            "--period", repr(period),
            "--seed", str(int(seed)),
            "--fringe-factor", _fmt(fringe_factor),
            "--remove-loops",
            "--validate",
            "--prefix", "bg",
        ]  # fmt: skip
        proc = run_tool(cmd, cwd=tmpdir)
        if proc.returncode != 0 or not routes.exists():
            raise ScenarioError(net_path, "net_file", f"randomTrips.py failed: {last_error_line(proc)}")
        try:
            tree = ET.parse(routes)
        except ET.ParseError as exc:
            raise ScenarioError(net_path, "net_file", f"randomTrips.py wrote an unreadable route file: {exc}") from None
        tree_root = tree.getroot()
        n_vehicles = len(tree_root.findall("vehicle")) + len(tree_root.findall("trip"))
        if n_vehicles == 0:
            raise ScenarioError(
                net_path, "density_veh_h", f"no routable vehicle generated in [{begin}, {end}) s at {density_veh_h} veh/h"
            )
        tree_root.insert(
            0,
            ET.Comment(
                f" random traffic for {net_path.name}: {_fmt(float(density_veh_h))} veh/h inserted over the network "
                f"(period {period:.3f} s), departures [{_fmt(begin)}, {_fmt(end)}) s, seed {int(seed)}, "
                f"type mix {TRAFFIC_MIX}, {n_vehicles} vehicles "
            ),
        )
        write_bytes(out, _xml_bytes(tree_root))
    return out


def _entry_lanes(net, vclass: str = "passenger") -> int:
    """Number of lanes open to ``vclass`` on the network's fringe entry edges (where
    randomTrips with a fringe factor starts most trips); all such lanes if there is no fringe."""
    edges = [e for e in net.getEdges(withInternal=False) if e.allows(vclass)]
    fringe = [e for e in edges if e.is_fringe(e.getIncoming())]
    return max(1, sum(sum(1 for lane in e.getLanes() if lane.allows(vclass)) for e in (fringe or edges)))


def user_scenario(
    net_file: Path | str,
    from_edge: str,
    to_edge: str,
    out_routes: Path | str,
    density_veh_h: float,
    seed: int,
    ego_depart: float = 30.0,
    time_limit: float = 120.0,
    name: Optional[str] = None,
) -> Scenario:
    """A runnable Scenario on a user network (the CLI's ``--net`` path).

    The ego drives the shortest passenger route ``from_edge`` -> ``to_edge``
    (:func:`ego_route_between`); background traffic is random (:func:`generate_traffic`,
    ``density_veh_h`` [veh/h] over the whole network, departures until ego_depart + time_limit)
    written to ``out_routes``. The Scenario's ``density_veh_h_lane`` is density_veh_h divided by
    the number of fringe entry lanes, an approximate per-lane figure. ego_depart, time_limit [s].
    Raises ScenarioError (nothing written) on any bad input.
    """
    ego_route = ego_route_between(net_file, from_edge, to_edge)
    if not (math.isfinite(ego_depart) and ego_depart >= 0):
        raise ScenarioError(net_file, "ego_depart", f"must be >= 0 s, got {ego_depart}")
    if not (math.isfinite(time_limit) and time_limit > 0):
        raise ScenarioError(net_file, "time_limit", f"must be > 0 s, got {time_limit}")
    routes = generate_traffic(net_file, out_routes, density_veh_h, seed, end=ego_depart + time_limit)
    lanes = _entry_lanes(load_network(net_file))
    return Scenario(
        name=name or Path(net_file).name.removesuffix(".net.xml"),
        net_file=Path(net_file),
        route_files=(routes,),
        ego_route=ego_route,
        ego_depart=ego_depart,
        time_limit=time_limit,
        density_veh_h_lane=float(density_veh_h) / lanes,
    )


# --------------------------------------------------------------------------------------------
# Entry point
# --------------------------------------------------------------------------------------------


def main(argv: Optional[Iterable[str]] = None) -> int:
    """``python -m sumo_uasmpc.scenarios.defaults [ROOT]``: rebuild the default scenarios under ROOT
    (default: the repository root). Exit status 2 on a ScenarioError."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("root", nargs="?", type=Path, default=default_root(), help="folder holding networks/ and routes/")
    args = parser.parse_args(None if argv is None else list(argv))
    try:
        build_default_scenarios(args.root)
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for name in DEFAULT_SCENARIOS:
        sc = default_scenario(name, args.root)
        print(f"{name}: {sc.net_file} ({', '.join(map(str, sc.route_files))}), ego {' -> '.join(sc.ego_route)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
