"""The layout catalogue of the scenario generator and one network builder per layout.

:data:`LAYOUTS` says what each layout is before it is built (default geometry, manoeuvres,
density family, geometry limits); :func:`layout_params` checks geometry overrides against it
and :func:`build_layout` builds one. Each builder returns a :class:`Layout`: the plain netconvert sources (node, edge and, where
lanes must be wired exactly, connection XML, all written with ``xml.etree``), the netconvert
options, the traffic sources (entry edges with their turning movements) and the ego route of
every manoeuvre the layout offers. Coordinates in metres, x east, y north, right-hand traffic;
the central junction (or the merge point) is at (0, 0).

Layouts (defaults in brackets; ``lanes``, ``speed`` and ``approach_length`` can be changed):

* ``four_way_priority``: unsignalized cross, major road E-W, minor N-S yields [1 lane per
  approach, 13.89 m/s, 200 m arms]. Ego from the south (minor) arm: left, straight, right.
* ``four_way_signalized``: the same cross with a fixed-time signal (92 s cycle ending in an
  exclusive pedestrian phase, permissive left turns), 2 m sidewalks and zebra crossings on
  all four arms (pedestrians walk across them). Ego as above.
* ``t_junction``: major road W-E, a minor stem from the south that yields [1 lane, 13.89 m/s,
  200 m]. Ego from the stem: left, right (there is no straight on).
* ``roundabout``: single-lane ring (20 m radius, 8.33 m/s), four arms [1 lane, 13.89 m/s,
  200 m from the centre]; entering traffic yields to the ring. Ego from the south arm: right
  (1st exit), straight (2nd), left (3rd).
* ``arterial``: signalized cross of two 2-lane-per-direction roads, each approach widening
  to 3 lanes over its last 60 m: an exclusive left-turn lane (protected left phase), a
  through lane, a through-and-right lane [2 through lanes, 16.67 m/s, 250 m arms]; signal: through green
  30 s with permissive lefts, then a protected 8 s left phase, per direction group. Ego from
  the south: left, straight, right.
* ``highway_merge``: a 2-lane motorway (27.78 m/s, 600 m upstream) with a 1-lane on-ramp
  (300 m, 22.22 m/s) that becomes a 250 m acceleration lane tapering over its last 80 m into a
  zipper merge, then 400 m of 2-lane motorway. Ego: merge (from the ramp) or straight (on the main line).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from typing import Callable, Literal, Mapping, Optional

from sumo_uasmpc.scenarios.errors import FieldError
from sumo_uasmpc.scenarios.xmlfiles import comment_root as _root
from sumo_uasmpc.scenarios.xmlfiles import fmt as _fmt

__all__ = [
    "LAYOUTS",
    "MANEUVERS",
    "Layout",
    "LayoutInfo",
    "LayoutParams",
    "Movement",
    "Source",
    "build_layout",
    "default_params",
    "exclusive_pedestrian_programme",
    "layout_params",
]

MANEUVERS: tuple[str, ...] = ("left", "straight", "right", "merge")


@dataclass(frozen=True)
class LayoutParams:
    """Geometry parameters: lanes per approach (through lanes on the arterial, main-line lanes
    on the motorway), speed limit [m/s] of the approaches, approach length [m] (arm length from
    the junction centre; on the motorway the main-line length upstream of the merge)."""

    lanes: int
    speed: float  # [m/s]
    approach_length: float  # [m]


@dataclass(frozen=True)
class Movement:
    """One background movement from a source: its route edges, the turn label ('straight',
    'left', 'right'), its share of the source's vehicles (0..1), and whether heavy vehicles
    (trucks, buses) may take it (see ``vtypes`` for why not all)."""

    turn: str
    edges: tuple[str, ...]
    share: float
    heavy: bool


@dataclass(frozen=True)
class Source:
    """An approach where background vehicles enter: its first edge, its number of lanes (the
    per-lane density is multiplied by it), its movements, whether it is a motorway (no
    bicycles there), and the fraction of the stated density it carries (1 on major roads,
    MINOR_RATE_FACTOR on the minor road of a priority junction)."""

    edge: str
    lanes: int
    movements: tuple[Movement, ...]
    motorway: bool = False
    rate_factor: float = 1.0  # this approach carries rate_factor x the density (minor roads)


@dataclass(frozen=True)
class Layout:
    """A network to build and the traffic it carries.

    sources_xml: plain-XML file suffix ('nod', 'edg', 'con') -> root element;
    netconvert_options: extra netconvert arguments; sources: background traffic entries;
    ego_routes: manoeuvre -> ego route edges; crossings: (from edge, to edge) sidewalk pairs a
    pedestrian walks between (each crosses one arm on its crossing); ego_depart, time_limit [s];
    signalized: has traffic lights; pedestrian_phase: if set, the signal programme is rebuilt with an exclusive pedestrian
    phase (:func:`exclusive_pedestrian_programme`) and kept as ``network.tll.xml``.
    """

    name: str
    params: LayoutParams
    sources_xml: Mapping[str, ET.Element]
    netconvert_options: tuple[str, ...]
    sources: tuple[Source, ...]
    ego_routes: Mapping[str, tuple[str, ...]]
    crossings: tuple[tuple[str, str], ...]
    ego_depart: float  # [s]
    time_limit: float  # [s]
    signalized: bool
    pedestrian_phase: Optional[tuple[float, float, float]] = None  # [s] (walk, clearance, offset)


# ------------------------------------------------------------------------------------ helpers

LANE_WIDTH = 3.5  # [m] room for 2.5 m wide trucks and buses
SIDEWALK_WIDTH = 2.0  # [m]
JUNCTION_RADIUS = 8.0  # [m] urban kerb radius that trucks and buses turn through
URBAN_DEPART = 30.0  # [s] traffic has reached the junction on every arm by then
URBAN_TIME_LIMIT = 120.0  # [s] ~400 m route (~30 s) plus waiting for gaps, a green, or pedestrians
#: Static signal timing (netconvert builds the phases): green per direction group [s], yellow,
#: all-red clearance. The all-red is 3 s (with 1 s a left turner still clearing the junction
#: met the next group's left turner: a background collision).
TLS_TIMES = ("--tls.green.time", "30", "--tls.yellow.time", "4", "--tls.allred.time", "3")

#: Arm -> unit vector from the centre (x east, y north).
ARMS: dict[str, tuple[int, int]] = {"N": (0, 1), "E": (1, 0), "S": (0, -1), "W": (-1, 0)}
#: Entry arm -> turn -> exit arm (right-hand traffic).
TURNS: dict[str, dict[str, str]] = {
    "S": {"left": "W", "straight": "N", "right": "E"},
    "N": {"left": "E", "straight": "S", "right": "W"},
    "E": {"left": "S", "straight": "W", "right": "N"},
    "W": {"left": "N", "straight": "E", "right": "S"},
}
#: Turning shares at a 4-way junction.
FOUR_WAY_SHARES = {"straight": 0.6, "left": 0.2, "right": 0.2}
MAJOR = ("E", "W")
#: The minor road of an unsignalized priority junction carries this fraction of the stated
#: density: SUMO's gap acceptance gives a minor-road left turn only a few hundred veh/h of
#: capacity against two busy major streams, and at the full density the minor approaches
#: saturate and the (SUMO-driven) ego waits minutes for the queue ahead and beside it.
MINOR_RATE_FACTOR = 0.5


def _node(root: ET.Element, nid: str, x: float, y: float, ntype: str, **extra: str) -> None:
    ET.SubElement(root, "node", {"id": nid, "x": _fmt(x), "y": _fmt(y), "type": ntype, **extra})


def _edge(root: ET.Element, eid: str, a: str, b: str, priority: int, lanes: int, speed: float,
          **extra: str) -> None:
    ET.SubElement(root, "edge", {"id": eid, "from": a, "to": b, "priority": str(priority),
                                 "numLanes": str(lanes), "speed": _fmt(speed),
                                 "width": _fmt(LANE_WIDTH), **extra})  # fmt: skip


def _shape(*points: tuple[float, float]) -> str:
    """An edge ``shape`` attribute from (x, y) points [m]."""
    return " ".join(f"{_fmt(x)},{_fmt(y)}" for x, y in points)


def _connection(root: ET.Element, a: str, b: str, from_lane: int, to_lane: int) -> None:
    ET.SubElement(root, "connection", {"from": a, "to": b, "fromLane": str(from_lane), "toLane": str(to_lane)})


def _in(arm: str) -> str:
    return f"{arm}2C"


def _out(arm: str) -> str:
    return f"C2{arm}"


def _four_way_sources(shares: Mapping[str, float], arms: tuple[str, ...], lanes: int,
                      routes: Callable[[str, str], tuple[str, ...]], turns_of: Mapping[str, Mapping[str, str]],
                      first_edge: Callable[[str], str], heavy_arms: tuple[str, ...] = MAJOR,
                      minor_factor: float = 1.0) -> tuple[Source, ...]:
    """Sources of a junction whose entry arm ``arm`` has movements ``turns_of[arm]``; arms
    outside MAJOR carry ``minor_factor`` x the density."""
    out = []
    for arm in arms:
        moves = tuple(
            Movement(turn, routes(arm, exit_arm), shares[turn], heavy=(turn == "straight" and arm in heavy_arms))
            for turn, exit_arm in turns_of[arm].items()
        )
        out.append(Source(first_edge(arm), lanes, moves, rate_factor=1.0 if arm in MAJOR else minor_factor))
    return tuple(out)


# ------------------------------------------------------------------------------------ layouts


def _four_way(p: LayoutParams, signalized: bool) -> Layout:
    name = "four_way_signalized" if signalized else "four_way_priority"
    nodes = _root("nodes", f"{name}: built by sumo_uasmpc.scenarios.layouts; metres, x east, y north")
    centre = {"radius": _fmt(JUNCTION_RADIUS)}
    if signalized:
        centre["tlType"] = "static"
    _node(nodes, "C", 0, 0, "traffic_light" if signalized else "priority", **centre)
    for arm, (dx, dy) in ARMS.items():
        _node(nodes, arm, dx * p.approach_length, dy * p.approach_length, "priority")
    edges = _root("edges", f"major road E-W (priority 3), minor N-S (priority 1); {p.lanes} lane(s) per "
                           f"approach, {_fmt(p.speed)} m/s" + (f", {_fmt(SIDEWALK_WIDTH)} m sidewalks" if signalized else ""))
    extra = {"sidewalkWidth": _fmt(SIDEWALK_WIDTH)} if signalized else {}
    for arm in ARMS:
        prio = 3 if arm in MAJOR else 1
        _edge(edges, _in(arm), arm, "C", prio, p.lanes, p.speed, **extra)
        _edge(edges, _out(arm), "C", arm, prio, p.lanes, p.speed, **extra)
    options: tuple[str, ...] = ()
    if signalized:
        # crossings on every arm; static plan, pedestrians walk with the parallel vehicle green
        options = ("--crossings.guess", "true", "--tls.default-type", "static", *TLS_TIMES)
    sources = _four_way_sources(FOUR_WAY_SHARES, tuple(ARMS), p.lanes, lambda a, b: (_in(a), _out(b)), TURNS, _in,
                                minor_factor=1.0 if signalized else MINOR_RATE_FACTOR)
    ego = {turn: (_in("S"), _out(exit_arm)) for turn, exit_arm in TURNS["S"].items()}
    crossings = tuple((_in(arm), _out(arm)) for arm in ARMS) if signalized else ()
    return Layout(name, p, {"nod": nodes, "edg": edges}, options, sources, ego, crossings,
                  URBAN_DEPART, URBAN_TIME_LIMIT, signalized,
                  pedestrian_phase=(*PEDESTRIAN_PHASE, SIGNAL_OFFSET) if signalized else None)


#: [s] walk and clearance time of the exclusive pedestrian phase of four_way_signalized.
#: Pedestrians cross only while every vehicle has red: with crossings green beside the
#: vehicle greens, turning vehicles wait for pedestrians inside the junction, and SUMO's
#: junction model then lets a second turning vehicle run into the waiting one (seen as
#: background-background junction collisions at 300 veh/h/lane).
PEDESTRIAN_PHASE = (12.0, 6.0)
#: [s] programme offset of four_way_signalized (92 s cycle: E-W green 30, yellow 4, all-red 3,
#: N-S green 30, yellow 4, all-red 3, pedestrians 12, clearance 6). With it the ego (departing
#: at 30 s from the south) reaches the stop line on red, waits about 14 s, then goes on the
#: N-S green (a left turn then yields to oncoming traffic).
SIGNAL_OFFSET = 20.0


def exclusive_pedestrian_programme(net_xml: bytes, walk: float, clearance: float,
                                   offset: float = 0.0) -> ET.Element:
    """A ``<tlLogic>`` file for every traffic light of ``net_xml`` (a built network) whose
    crossings get green only in an added all-vehicles-red phase.

    The vehicle phases are netconvert's, with every crossing link set to red (consecutive
    phases that become identical are merged); then ``walk`` [s] with all crossings green and
    ``clearance`` [s] with everything red; ``offset`` [s] is the programme offset. Link indices
    are those of ``net_xml``: build the final network from the same sources plus this file.
    """
    net = ET.fromstring(net_xml)
    walking = {e.get("id") for e in net.findall("edge") if e.get("function") == "walkingarea"}
    crossing_links: dict[str, set[int]] = {}
    for c in net.findall("connection"):
        if c.get("tl") is not None and c.get("from") in walking:
            crossing_links.setdefault(c.get("tl"), set()).add(int(c.get("linkIndex")))
    root = _root("tlLogics", "exclusive pedestrian phase: crossings green only while all vehicles have red")
    for tl in net.findall("tlLogic"):
        cross = crossing_links.get(tl.get("id"), set())
        phases: list[list] = []
        for ph in tl.findall("phase"):
            state = "".join("r" if i in cross else ch for i, ch in enumerate(ph.get("state")))
            if phases and phases[-1][1] == state:
                phases[-1][0] += float(ph.get("duration"))
            else:
                phases.append([float(ph.get("duration")), state])
        n = len(phases[0][1]) if phases else 0
        phases.append([walk, "".join("G" if i in cross else "r" for i in range(n))])
        phases.append([clearance, "r" * n])
        out = ET.SubElement(root, "tlLogic", {"id": tl.get("id"), "type": "static",
                                              "programID": tl.get("programID"), "offset": _fmt(offset)})
        for duration, state in phases:
            ET.SubElement(out, "phase", {"duration": _fmt(duration), "state": state})
    return root


def _t_junction(p: LayoutParams) -> Layout:
    nodes = _root("nodes", "t_junction: built by sumo_uasmpc.scenarios.layouts; metres, x east, y north")
    _node(nodes, "C", 0, 0, "priority", radius=_fmt(JUNCTION_RADIUS))
    arms = ("W", "E", "S")
    for arm in arms:
        dx, dy = ARMS[arm]
        _node(nodes, arm, dx * p.approach_length, dy * p.approach_length, "priority")
    edges = _root("edges", f"major road W-E (priority 3), minor stem from the south (priority 1) yields; "
                           f"{p.lanes} lane(s) per approach, {_fmt(p.speed)} m/s")
    for arm in arms:
        prio = 3 if arm in MAJOR else 1
        _edge(edges, _in(arm), arm, "C", prio, p.lanes, p.speed)
        _edge(edges, _out(arm), "C", arm, prio, p.lanes, p.speed)
    turns = {"W": {"straight": "E", "right": "S"}, "E": {"straight": "W", "left": "S"},
             "S": {"left": "W", "right": "E"}}  # fmt: skip
    shares = {"straight": 0.7, "left": 0.5, "right": 0.5}
    sources = []
    for arm, moves in turns.items():
        major = arm in MAJOR
        sources.append(Source(_in(arm), p.lanes, tuple(
            Movement(t, (_in(arm), _out(b)), (shares["straight"] if t == "straight" else 0.3) if major else 0.5,
                     heavy=major and t == "straight")
            for t, b in moves.items()), rate_factor=1.0 if major else MINOR_RATE_FACTOR))
    ego = {t: (_in("S"), _out(b)) for t, b in turns["S"].items()}
    return Layout("t_junction", p, {"nod": nodes, "edg": edges}, (), tuple(sources), ego, (),
                  URBAN_DEPART, URBAN_TIME_LIMIT, False)


RING_RADIUS = 20.0  # [m] ring centreline radius of the roundabout
RING_SPEED = 8.33  # [m/s] 30 km/h on the ring
#: Ring nodes anticlockwise (right-hand traffic): south, east, north, west.
_RING = ("S", "E", "N", "W")


def _arc(a: str, b: str, radius: float, points: int = 6) -> str:
    """Shape of the ring edge from ring node ``a`` to ``b``: a quarter arc, anticlockwise."""
    ang = {"E": 0.0, "N": 90.0, "W": 180.0, "S": 270.0}
    t0, t1 = ang[a], ang[b]
    if t1 <= t0:
        t1 += 360.0
    pts = []
    for k in range(points + 1):
        t = math.radians(t0 + (t1 - t0) * k / points)
        pts.append(f"{_fmt(radius * math.cos(t))},{_fmt(radius * math.sin(t))}")
    return " ".join(pts)


def _roundabout(p: LayoutParams) -> Layout:
    nodes = _root("nodes", "roundabout: built by sumo_uasmpc.scenarios.layouts; metres, x east, y north")
    for arm in _RING:
        dx, dy = ARMS[arm]
        _node(nodes, f"R{arm}", dx * RING_RADIUS, dy * RING_RADIUS, "priority")
        _node(nodes, arm, dx * p.approach_length, dy * p.approach_length, "priority")
    edges = _root("edges", f"single-lane ring r={_fmt(RING_RADIUS)} m at {_fmt(RING_SPEED)} m/s (priority 3); "
                           f"arms {p.lanes} lane(s), {_fmt(p.speed)} m/s (priority 1) yield to the ring")
    ring_edges = []
    for a, b in zip(_RING, _RING[1:] + _RING[:1]):
        eid = f"R{a}R{b}"
        ring_edges.append(eid)
        _edge(edges, eid, f"R{a}", f"R{b}", 3, 1, RING_SPEED, shape=_arc(a, b, RING_RADIUS))
    for arm in _RING:
        _edge(edges, f"{arm}2R", arm, f"R{arm}", 1, p.lanes, p.speed)
        _edge(edges, f"R2{arm}", f"R{arm}", arm, 1, p.lanes, p.speed)
    ET.SubElement(edges, "roundabout", {"nodes": " ".join(f"R{a}" for a in _RING), "edges": " ".join(ring_edges)})

    def route(arm: str, exits: int) -> tuple[str, ...]:
        i = _RING.index(arm)
        ring = [f"R{_RING[(i + k) % 4]}R{_RING[(i + k + 1) % 4]}" for k in range(exits)]
        return (f"{arm}2R", *ring, f"R2{_RING[(i + exits) % 4]}")

    exits = {"right": 1, "straight": 2, "left": 3}
    sources = tuple(
        Source(f"{arm}2R", p.lanes, tuple(
            Movement(t, route(arm, n), FOUR_WAY_SHARES[t], heavy=(t == "straight" and arm in MAJOR))
            for t, n in exits.items()))
        for arm in _RING
    )  # fmt: skip
    ego = {t: route("S", n) for t, n in exits.items()}
    return Layout("roundabout", p, {"nod": nodes, "edg": edges}, (), sources, ego, (),
                  URBAN_DEPART, URBAN_TIME_LIMIT, False)


TURN_LANE_LENGTH = 60.0  # [m] exclusive left-turn lane before the arterial stop line
TAPER_LENGTH = 30.0  # [m] over which the turn lane moves out of the left through lane


def _arterial(p: LayoutParams) -> Layout:
    n = p.lanes
    nodes = _root("nodes", "arterial: built by sumo_uasmpc.scenarios.layouts; metres, x east, y north")
    _node(nodes, "C", 0, 0, "traffic_light", tlType="static", radius=_fmt(JUNCTION_RADIUS))
    for arm, (dx, dy) in ARMS.items():
        _node(nodes, arm, dx * p.approach_length, dy * p.approach_length, "priority")
        d = TURN_LANE_LENGTH + JUNCTION_RADIUS + 2 * LANE_WIDTH  # turn lane starts here (from the centre)
        _node(nodes, f"{arm}t", dx * d, dy * d, "priority")
    edges = _root("edges", f"two crossing arterials, {n} through lanes per direction at {_fmt(p.speed)} m/s; "
                           f"each approach adds an exclusive left-turn lane over its last {_fmt(TURN_LANE_LENGTH)} m")
    cons = _root("connections", "lane use: left lane -> left only; right lane -> straight and right")
    d = TURN_LANE_LENGTH + JUNCTION_RADIUS + 2 * LANE_WIDTH
    for arm, (dx, dy) in ARMS.items():
        prio = 3 if arm in MAJOR else 2
        # The turn lane is added on the LEFT: the 3-lane approach's geometry (its left border,
        # netconvert's default spread) lies one lane width left of the 2-lane one's, so the
        # through lanes run straight on; the outbound lanes keep one lane width of median
        # (their geometry one lane to their right), which the turn lane fills near the
        # junction. (Widening to the right instead shifts the through lanes 3.5 m sideways
        # within the 8 m of the taper junction: an S-bend no car drives at 50 km/h.)
        left_in = (dy * LANE_WIDTH, -dx * LANE_WIDTH)  # the left normal of the inbound direction (-dx, -dy)
        ax, ay = dx * p.approach_length, dy * p.approach_length
        _edge(edges, f"{arm}2{arm}t", arm, f"{arm}t", prio, n, p.speed)
        _edge(edges, _in(arm), f"{arm}t", "C", prio, n + 1, p.speed,
              shape=_shape((dx * d + left_in[0], dy * d + left_in[1]), (left_in[0], left_in[1])))
        # the turn lane leaves the left through lane gradually, over TAPER_LENGTH (a lane change)
        right = (-dy, dx)  # the right normal of the inbound direction (-dx, -dy)

        def at(dist: float, lane: int) -> tuple[float, float]:
            """Centre of lane ``lane`` of the approach, ``dist`` metres from the junction centre."""
            offset = (n - lane - 0.5) * LANE_WIDTH  # right of the road's centre line
            return (dx * dist + right[0] * offset, dy * dist + right[1] * offset)

        stop = JUNCTION_RADIUS + 2 * LANE_WIDTH
        ET.SubElement(edges[-1], "lane", {"index": str(n), "shape": _shape(at(d, n - 1), at(d - TAPER_LENGTH, n),
                                                                           at(stop, n))})
        _edge(edges, _out(arm), "C", arm, prio, n, p.speed,
              shape=_shape((left_in[0], left_in[1]), (ax + left_in[0], ay + left_in[1])))
        for k in range(n):  # the new leftmost lane branches off the leftmost through lane
            _connection(cons, f"{arm}2{arm}t", _in(arm), k, k)
        _connection(cons, f"{arm}2{arm}t", _in(arm), n - 1, n)
        t = TURNS[arm]
        for k in range(n):
            _connection(cons, _in(arm), _out(t["straight"]), k, k)
        _connection(cons, _in(arm), _out(t["right"]), 0, 0)
        _connection(cons, _in(arm), _out(t["left"]), n, n - 1)
    options = ("--tls.default-type", "static", *TLS_TIMES, "--tls.left-green.time", "8")
    sources = _four_way_sources(FOUR_WAY_SHARES, tuple(ARMS), n,
                                lambda a, b: (f"{a}2{a}t", _in(a), _out(b)), TURNS, lambda a: f"{a}2{a}t")
    ego = {t: ("S2St", _in("S"), _out(b)) for t, b in TURNS["S"].items()}
    return Layout("arterial", p, {"nod": nodes, "edg": edges, "con": cons}, options, sources, ego, (),
                  URBAN_DEPART, URBAN_TIME_LIMIT, True)


RAMP_LENGTH = 300.0  # [m]
RAMP_SPEED = 22.22  # [m/s] 80 km/h
ACCEL_LANE_LENGTH = 250.0  # [m]
MERGE_TAPER_LENGTH = 80.0  # [m] over which the acceleration lane moves into the right main lane's line
DOWNSTREAM_LENGTH = 400.0  # [m]
MOTORWAY_CLASSES = "passenger truck bus motorcycle coach trailer delivery evehicle"


def _highway_merge(p: LayoutParams) -> Layout:
    n = p.lanes
    nodes = _root("nodes", "highway_merge: built by sumo_uasmpc.scenarios.layouts; metres, x east, y north")
    _node(nodes, "W", -p.approach_length, 0, "priority")
    _node(nodes, "R", -RAMP_LENGTH, -40.0, "priority")  # the ramp joins at a 7.6 degree angle
    _node(nodes, "M", 0, 0, "priority")
    # the acceleration lane ends in a zipper: ramp vehicles and the right main lane alternate
    _node(nodes, "A", ACCEL_LANE_LENGTH, 0, "zipper")
    _node(nodes, "E", ACCEL_LANE_LENGTH + DOWNSTREAM_LENGTH, 0, "priority")
    edges = _root("edges", f"motorway {n} lanes at {_fmt(p.speed)} m/s; on-ramp 1 lane at {_fmt(RAMP_SPEED)} m/s "
                           f"becomes a {_fmt(ACCEL_LANE_LENGTH)} m acceleration lane; pedestrians and bicycles not allowed")
    allow = {"allow": MOTORWAY_CLASSES}
    _edge(edges, "W2M", "W", "M", 3, n, p.speed, **allow)
    _edge(edges, "R2M", "R", "M", 2, 1, RAMP_SPEED, **allow)
    _edge(edges, "M2A", "M", "A", 3, n + 1, p.speed, **allow)
    # the acceleration lane tapers into the right main lane's line over its last MERGE_TAPER_LENGTH:
    # ending one lane width to the right, netconvert's zipper lane jumped 3.5 m sideways within
    # 8 m, tighter than a car's turning circle, and the ego swung into the left lane there
    y_acc, y_main = -(n + 0.5) * LANE_WIDTH, -(n - 0.5) * LANE_WIDTH
    ET.SubElement(edges[-1], "lane", {"index": "0", "shape": _shape(
        (0.0, y_acc), (ACCEL_LANE_LENGTH - MERGE_TAPER_LENGTH, y_acc), (ACCEL_LANE_LENGTH, y_main))})
    _edge(edges, "A2E", "A", "E", 3, n, p.speed, **allow)
    cons = _root("connections", "ramp -> acceleration lane (lane 0); acceleration lane and the right main lane zip")
    for k in range(n):
        _connection(cons, "W2M", "M2A", k, k + 1)
        _connection(cons, "M2A", "A2E", k + 1, k)
    _connection(cons, "R2M", "M2A", 0, 0)
    _connection(cons, "M2A", "A2E", 0, 0)
    sources = (
        Source("W2M", n, (Movement("straight", ("W2M", "M2A", "A2E"), 1.0, heavy=True),), motorway=True),
        Source("R2M", 1, (Movement("merge", ("R2M", "M2A", "A2E"), 1.0, heavy=False),), motorway=True),
    )
    ego = {"merge": ("R2M", "M2A", "A2E"), "straight": ("W2M", "M2A", "A2E")}
    return Layout("highway_merge", p, {"nod": nodes, "edg": edges, "con": cons}, (), sources, ego, (),
                  30.0, 90.0, False)


#: Parameter ranges [lanes], [m/s], [m] accepted by :func:`layout_params`.
LANES_RANGE = (1, 4)
SPEED_RANGE = (5.0, 40.0)
LENGTH_RANGE = (100.0, 2000.0)


@dataclass(frozen=True)
class LayoutInfo:
    """What the catalogue knows of a layout before building it: its builder, default geometry,
    the manoeuvres it offers (the first is its default), its density family ('urban' or
    'motorway': the named density levels differ), and the shortest approach length [m] its
    geometry fits in."""

    build: Callable[[LayoutParams], Layout]
    defaults: LayoutParams
    maneuvers: tuple[str, ...]
    family: Literal["urban", "motorway"] = "urban"
    min_approach_length: float = LENGTH_RANGE[0]  # [m]


_URBAN = LayoutParams(1, 13.89, 200.0)
_TURNS3 = ("left", "straight", "right")
#: The layout catalogue: name -> what it is.
LAYOUTS: Mapping[str, LayoutInfo] = {
    "four_way_priority": LayoutInfo(lambda p: _four_way(p, False), _URBAN, _TURNS3),
    "four_way_signalized": LayoutInfo(lambda p: _four_way(p, True), _URBAN, _TURNS3),
    "t_junction": LayoutInfo(_t_junction, _URBAN, ("left", "right")),
    "roundabout": LayoutInfo(_roundabout, _URBAN, _TURNS3),
    # the approach holds the turn-lane section twice: the plain road before it, then the section
    "arterial": LayoutInfo(_arterial, LayoutParams(2, 16.67, 250.0), _TURNS3,
                           min_approach_length=2 * (TURN_LANE_LENGTH + JUNCTION_RADIUS + 2 * LANE_WIDTH)),
    # the main line upstream of the merge is longer than the ramp (the ramp's node lies beside it)
    "highway_merge": LayoutInfo(_highway_merge, LayoutParams(2, 27.78, 600.0), ("merge", "straight"),
                                family="motorway", min_approach_length=RAMP_LENGTH + 50.0),
}


def default_params(layout: str) -> LayoutParams:
    """The default geometry of ``layout`` (KeyError if unknown; see :data:`LAYOUTS`)."""
    return LAYOUTS[layout].defaults


def _number_in(field: str, value: object, lo: float, hi: float, unit: str) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not (ok and lo <= value <= hi):  # type: ignore[operator]
        raise FieldError(field, f"must be a number in [{_fmt(lo)}, {_fmt(hi)}] {unit}, got {value!r}")
    return float(value)  # type: ignore[arg-type]


def layout_params(layout: str, lanes: Optional[int] = None, speed: Optional[float] = None,
                  approach_length: Optional[float] = None) -> LayoutParams:
    """The geometry of ``layout`` with optional overrides (None: the layout's default), checked.

    Raises ``FieldError`` naming 'layout', 'lanes', 'speed' or 'approach_length' for an unknown
    layout or a value out of range (:data:`LANES_RANGE`, :data:`SPEED_RANGE`,
    :data:`LENGTH_RANGE` and the layout's ``min_approach_length``).
    """
    if layout not in LAYOUTS:
        raise FieldError("layout", f"unknown layout {layout!r}; choose one of {list(LAYOUTS)}")
    info = LAYOUTS[layout]
    base = info.defaults
    lanes = base.lanes if lanes is None else lanes
    if isinstance(lanes, bool) or not isinstance(lanes, int) or not LANES_RANGE[0] <= lanes <= LANES_RANGE[1]:
        raise FieldError("lanes", f"must be an integer in [{LANES_RANGE[0]}, {LANES_RANGE[1]}], got {lanes!r}")
    return LayoutParams(
        int(lanes),
        _number_in("speed", base.speed if speed is None else speed, *SPEED_RANGE, "m/s"),
        _number_in("approach_length", base.approach_length if approach_length is None else approach_length,
                   max(LENGTH_RANGE[0], info.min_approach_length), LENGTH_RANGE[1], f"m for {layout}"),
    )


def build_layout(layout: str, lanes: Optional[int] = None, speed: Optional[float] = None,
                 approach_length: Optional[float] = None) -> Layout:
    """The :class:`Layout` ``layout`` with optional geometry overrides (None: the default).
    Raises ``FieldError`` as :func:`layout_params` does."""
    params = layout_params(layout, lanes, speed, approach_length)
    return LAYOUTS[layout].build(params)
