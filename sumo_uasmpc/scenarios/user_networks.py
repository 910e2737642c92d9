"""User networks (``scenario.net`` / ``--net``): any SUMO network, an ego route on it, random traffic.

:func:`load_network` reads a ``.net.xml`` (also an OSM-derived one) with sumolib;
:func:`ego_route_between` finds a passenger-car route between two edges without U-turns;
:func:`check_route` validates an explicit route; :func:`generate_traffic` writes random
reactive traffic with SUMO's ``randomTrips.py`` (types from ``vtypes``, mix
``USER_NETWORK_MIX``); :func:`user_scenario` puts them together into a runnable
:class:`~sumo_uasmpc.scenarios.scenario.Scenario`. Bad input raises ScenarioError naming the
file and the field, and no output file is written.
"""

from __future__ import annotations

import math
import numbers
import sys
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Optional, Sequence

from sumo_uasmpc.config.run import USER_DENSITY_MAX
from sumo_uasmpc.files import write_bytes
from sumo_uasmpc.scenarios.errors import ScenarioError
from sumo_uasmpc.scenarios.scenario import Scenario
from sumo_uasmpc.scenarios.vtypes import USER_NETWORK_MIX, vtype_attributes
from sumo_uasmpc.scenarios.xmlfiles import fmt, xml_bytes
from sumo_uasmpc.sumo.runtime import last_error_line, run_tool, sumo_tool

__all__ = [
    "USER_NET_DENSITY",
    "USER_NET_DEPART",
    "USER_NET_TIME_LIMIT",
    "check_route",
    "check_route_files",
    "ego_route_between",
    "generate_traffic",
    "load_network",
    "user_scenario",
]

#: [s] ego insertion time on a user network with generated traffic: lets traffic fill in first.
USER_NET_DEPART = 20.0
#: [s] episode length after the ego's departure on a user network when none is given.
USER_NET_TIME_LIMIT = 120.0
#: [veh/h] generated traffic on a user network (whole network) when no density is given.
USER_NET_DENSITY = 600.0


def _check_density(file: object, density: object, field: str, unit: str) -> None:
    """Raise ScenarioError unless ``density`` is a finite real number in (0, USER_DENSITY_MAX]
    (bools and strings rejected): randomTrips' memory and time grow with it (1e9 veh/h took
    6 GB)."""
    ok = isinstance(density, numbers.Real) and not isinstance(density, bool)
    if not (ok and math.isfinite(density) and 0 < density <= USER_DENSITY_MAX):  # type: ignore[arg-type]
        raise ScenarioError(file, field, f"must be a number in (0, {USER_DENSITY_MAX:g}] {unit}, got {density!r}")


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


#: SUMO's link directions of a U-turn: 't' (right-hand networks) and 'T' (left-hand ones)
TURNAROUNDS = ("t", "T")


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
    are not turnarounds (``TURNAROUNDS``): a car cannot drive the metre-radius U-turns that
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
            if not any(c.getDirection() not in TURNAROUNDS and c.getFromLane().allows(vclass) and c.getToLane().allows(vclass)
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


#: Route-file elements whose ``from``/``to`` attributes are edge ids (elsewhere they are not).
_EDGE_ENDPOINT_TAGS = frozenset({"trip", "flow", "walk", "personTrip", "ride", "tranship", "transport"})


def check_route_files(net_file: Path | str, route_files: Sequence[Path | str], field: str = "scenario.routes") -> None:
    """Check background-traffic route files before SUMO reads them: each parses as XML and
    names only edges of the network (``edges`` and ``via`` lists, and ``from``/``to`` of trips,
    flows and person stages). Raises ScenarioError naming the route file, the element and the
    edge (SUMO's own message at start-up names the first problem only after minutes of set-up
    and in 40 lines). What this does not model (e.g. vClass permissions) SUMO still checks."""
    net = load_network(net_file)
    for path in map(Path, route_files):
        try:
            for _, el in ET.iterparse(path):
                names = [*el.get("edges", "").split(), *el.get("via", "").split()]
                if el.tag in _EDGE_ENDPOINT_TAGS:
                    names += [el.get(a) for a in ("from", "to") if el.get(a)]
                unknown = next((e for e in names if not net.hasEdge(e)), None)
                if unknown is not None:
                    where = f"<{el.tag} id={el.get('id')!r}>" if el.get("id") else f"<{el.tag}>"
                    raise ScenarioError(path, field, f"{where} names edge {unknown!r}, which is not in {net_file}")
                el.clear()
        except ET.ParseError as exc:
            raise ScenarioError(path, field, f"not valid XML ({exc})") from None
        except OSError as exc:
            raise ScenarioError(path, field, f"cannot read: {exc.strerror or exc}") from None


def _mix_additional() -> ET.Element:
    """The ``<vTypeDistribution id="uasmpc_mix">`` given to randomTrips/duarouter."""
    root = ET.Element("additional")
    dist = ET.SubElement(root, "vTypeDistribution", {"id": "uasmpc_mix"})
    for cls, share in USER_NETWORK_MIX.items():
        ET.SubElement(dist, "vType", {**vtype_attributes(cls), "probability": fmt(share)})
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
    ``--period 3600/density``, departures evenly spaced), not per lane: the same figure gives
    a large network far fewer vehicles per lane than a small one (``user_scenario`` records the
    per-entry-lane figure); seed: randomTrips and duarouter seed;
    begin, end [s]: departure window; fringe_factor: how much more likely trips start and end
    at the network boundary (realistic through traffic). Types: USER_NETWORK_MIX (car/truck) as a
    vTypeDistribution. Trips are validated (routed with duarouter; unroutable ones dropped).

    Raises ScenarioError for a bad network, a density outside (0, USER_DENSITY_MAX], or an
    empty window, and if no vehicle could be routed; in every failure case nothing is written.
    randomTrips' intermediate files live in a temporary folder beside ``out_file`` (a run's own
    work folder), removed when it ends, also on Ctrl-C (``subprocess.run`` kills the tool).
    Returns ``out_file``.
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
    # intermediates beside the output (the run's work folder), never in the system's temp folder
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=f".{out.name}.", dir=out.parent) as tmp:
        tmpdir = Path(tmp)
        add = tmpdir / "mix.add.xml"
        add.write_bytes(xml_bytes(_mix_additional()))
        routes = tmpdir / "traffic.rou.xml"
        cmd = [
            sys.executable, sumo_tool("randomTrips.py"),
            "--net-file", net_path.resolve(),
            "--output-trip-file", tmpdir / "traffic.trips.xml",
            "--route-file", routes,
            "--additional-files", add,
            "--trip-attributes", 'type="uasmpc_mix" departLane="best" departSpeed="max"',
            "--edge-permission", "passenger",  # trips only between edges cars may use
            "--begin", fmt(begin), "--end", fmt(end),
            "--period", repr(period),
            "--seed", str(int(seed)),
            "--fringe-factor", fmt(fringe_factor),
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
                f" random traffic for {net_path.name}: {fmt(float(density_veh_h))} veh/h inserted over the network "
                f"(period {period:.3f} s), departures [{fmt(begin)}, {fmt(end)}) s, seed {int(seed)}, "
                f"type mix {dict(USER_NETWORK_MIX)}, {n_vehicles} vehicles "
            ),
        )
        write_bytes(out, xml_bytes(tree_root))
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
    ego_depart: float = USER_NET_DEPART,
    time_limit: float = USER_NET_TIME_LIMIT,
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
