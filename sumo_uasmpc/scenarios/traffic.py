"""Background traffic of a generated scenario: densities, departures, class mix, the route file.

Densities are vehicles per hour per approach lane (veh/h/lane): a named level of
:data:`DENSITY_LEVELS` (urban and motorway numbers differ) or a number. Every source lane gets
exactly round(density x rate factor x window / 3600) departures over the insertion window
[0, ego depart + time limit), evenly spaced with a seeded +-30 % jitter (the minor approaches of
a priority junction have rate factor 0.5, see ``layouts.MINOR_RATE_FACTOR``). The ego's own
approach keeps the same count but leaves a gap around the ego's departure, so that the ego
departs on time and meets the junction first in its lane. Movements follow the layout's
turning shares and classes the mixes of ``vtypes``, both exact over the scenario
(largest-remainder rounding) in a seeded order. Pedestrians (where the network has crossings)
walk across one arm each, at :data:`PEDESTRIAN_RATIO` x the vehicle density per crossing.
The ego is not in the route file: the bridge inserts it.
"""

from __future__ import annotations

import math
import numbers
import random
import xml.etree.ElementTree as ET
from typing import Any, Mapping, Optional

from sumo_uasmpc.scenarios.errors import FieldError
from sumo_uasmpc.scenarios.layouts import Layout, Movement, Source
from sumo_uasmpc.scenarios.vtypes import MIXES, VEHICLE_CLASSES, add_vtypes
from sumo_uasmpc.scenarios.xmlfiles import fmt

__all__ = [
    "DENSITY_LEVELS",
    "DENSITY_UNIT",
    "MAX_DENSITY",
    "PEDESTRIAN_UNIT",
    "density_value",
    "departures",
    "traffic_xml",
    "weighted_cycle",
]

#: Named density levels [veh/h per approach lane]. Urban: at "high" the minor road of the
#: priority junctions is close to saturation (SUMO's gap acceptance) and the ego waits up to
#: about a minute for a gap; motorway: "high" is about 85 % of the merge section's capacity.
DENSITY_LEVELS: Mapping[str, Mapping[str, float]] = {
    "urban": {"low": 100.0, "medium": 200.0, "high": 300.0},
    "motorway": {"low": 600.0, "medium": 1000.0, "high": 1400.0},
}
DENSITY_UNIT = "veh/h/lane"
MAX_DENSITY = 2400.0  # [veh/h/lane] above a lane's capacity: refused
PEDESTRIAN_RATIO = 0.5  # [persons/h/crossing per veh/h/lane]
PEDESTRIAN_UNIT = "persons/h/crossing"
PED_OFFSET = 25.0  # [m] pedestrians start and end this far from the junction end of their sidewalk
HEADWAY_JITTER = 0.3  # fraction of the mean headway by which each departure is shifted (uniform)
EGO_LEAD_GAP = 15.0  # [s] no departure on the ego's first edge this long before the ego ...
EGO_CLEAR_WINDOW = 3.0  # [s] ... nor this soon after it


def density_value(density: object, family: str) -> tuple[float, Optional[str]]:
    """(value [veh/h/lane], level name or None) of a level name of ``family`` ('urban' or
    'motorway') or a number (also as a string). FieldError('density', ...) for an unknown level,
    a non-number, a value <= 0 or above :data:`MAX_DENSITY`."""
    levels = DENSITY_LEVELS[family]
    if isinstance(density, str):
        if density in levels:
            return levels[density], density
        try:
            density = float(density)
        except ValueError:
            raise FieldError("density", f"unknown level {density!r}; choose one of {list(levels)} "
                                        f"or a number of {DENSITY_UNIT}") from None
    ok = isinstance(density, numbers.Real) and not isinstance(density, bool)
    if not (ok and math.isfinite(density) and 0 < density <= MAX_DENSITY):  # type: ignore[operator]
        raise FieldError("density", f"must be a level {list(levels)} or a number in (0, {fmt(MAX_DENSITY)}] "
                                    f"{DENSITY_UNIT}, got {density!r}")
    return float(density), None  # type: ignore[arg-type]


def weighted_cycle(shares: Mapping[str, float], count: int, rng: random.Random) -> list[str]:
    """``count`` labels with exactly the given shares (largest-remainder rounding), shuffled."""
    raw = {k: v * count for k, v in shares.items()}
    counts = {k: int(math.floor(v)) for k, v in raw.items()}
    for k in sorted(raw, key=lambda k: (counts[k] - raw[k], k))[: count - sum(counts.values())]:
        counts[k] += 1
    labels = [k for k in shares for _ in range(counts[k])]
    rng.shuffle(labels)
    return labels


def departures(count: int, begin: float, end: float, phase: float, rng: random.Random,
               gap: Optional[tuple[float, float]] = None) -> list[float]:
    """``count`` departure times [s] in [begin, end), evenly spaced with a seeded jitter, sorted,
    rounded to the 0.1 s step.

    phase: offset of the first departure as a fraction of the mean headway (so sources do not
    depart in sync); gap: an interval (a, b) [s] kept free: the ``count`` departures are spread
    over the rest of the window instead (so the count over the window is unchanged)."""
    if count <= 0:
        return []
    lost = 0.0 if gap is None else max(0.0, min(gap[1], end) - max(gap[0], begin))
    span = (end - begin) - lost
    headway = span / count
    out = []
    for k in range(count):
        u = (k + phase) * headway + rng.uniform(-HEADWAY_JITTER, HEADWAY_JITTER) * headway
        u = min(max(u, 0.0), span - 0.1)
        t = begin + u
        if gap is not None and t >= gap[0]:
            t += lost
        out.append(round(min(t, end - 0.1), 1))
    return sorted(out)


def _mix_for(source: Source, move: Movement) -> str:
    """Name of the class mix (in ``vtypes.MIXES``) of a movement."""
    if source.motorway:
        return "motorway" if move.heavy else "ramp"
    return "through" if move.heavy else "light"


def traffic_xml(layout: Layout, maneuver: str, density: float, seed: int, time_limit: float,
                edge_lengths: Mapping[str, float]) -> tuple[ET.Element, dict[str, Any]]:
    """The ``<routes>`` of the background traffic and its summary (the counts that
    ``scenario.yaml`` states).

    layout: the built layout; maneuver: the ego's (its first edge gets the departure gap);
    density [veh/h/lane]; seed: departures, movements and classes; time_limit [s] after the
    ego's departure (the window is [0, depart + time_limit)); edge_lengths [m] of the built
    network (where pedestrians start and stop on their sidewalks).
    """
    lo = layout
    rng = random.Random(f"{lo.name}|{maneuver}|{density!r}|{seed}")
    ego_route = lo.ego_routes[maneuver]
    depart = lo.ego_depart
    window = depart + time_limit  # [s] departures in [0, window)
    counts = {s.edge: int(round(density * s.rate_factor * s.lanes * window / 3600.0)) for s in lo.sources}
    ped_rate = PEDESTRIAN_RATIO * density if lo.crossings else 0.0

    minor = sorted(s.edge for s in lo.sources if s.rate_factor != 1.0)
    scaled = ""
    if minor:
        factor = next(s.rate_factor for s in lo.sources if s.rate_factor != 1.0)
        scaled = f" (minor approaches {' '.join(minor)}: {fmt(factor)} x that)"
    root = ET.Element("routes")
    root.append(ET.Comment(
        f" {lo.name}: background traffic {fmt(density)} {DENSITY_UNIT} on every approach lane{scaled}, departures in "
        f"[0, {fmt(window)}) s, seed {seed}; pedestrians {fmt(ped_rate)} {PEDESTRIAN_UNIT}. "
        f"Ego (added by the bridge, not in this file): {maneuver}, route {' '.join(ego_route)}, "
        f"depart {fmt(depart)} s. "))
    add_vtypes(root, (*VEHICLE_CLASSES, "pedestrian") if lo.crossings else VEHICLE_CLASSES)
    for source in lo.sources:
        for move in source.movements:
            ET.SubElement(root, "route", {"id": f"{source.edge}.{move.turn}", "edges": " ".join(move.edges)})

    items: list[tuple[float, int, str, ET.Element]] = []  # (depart, kind order, id, element)
    slots: list[tuple[float, str, str, str]] = []  # (depart, vehicle id, route id, mix name)
    for i, source in enumerate(lo.sources):
        gap = (depart - EGO_LEAD_GAP, depart + EGO_CLEAR_WINDOW) if source.edge == ego_route[0] else None
        times = departures(counts[source.edge], 0.0, window, (i * 0.37) % 1.0, rng, gap)
        turns = weighted_cycle({m.turn: m.share for m in source.movements}, len(times), rng)
        moves = {m.turn: m for m in source.movements}
        for k, (t, turn) in enumerate(zip(times, turns)):
            slots.append((t, f"{source.edge}.{k}", f"{source.edge}.{turn}", _mix_for(source, moves[turn])))
    # classes with exact shares per mix over the whole scenario (per movement, the small counts
    # would round the rare classes away), in a seeded order
    types: dict[str, str] = {}
    for mix_name in sorted({m for *_, m in slots}):
        ids = [vid for _t, vid, _r, m in slots if m == mix_name]
        types.update(zip(ids, weighted_cycle(MIXES[mix_name], len(ids), rng)))
    by_class: dict[str, int] = {}
    for t, vid, route, _mix in slots:
        el = ET.Element("vehicle", {"id": vid, "type": types[vid], "route": route, "depart": f"{t:.1f}",
                                    "departLane": "best", "departSpeed": "max"})
        items.append((t, 0, vid, el))
        by_class[types[vid]] = by_class.get(types[vid], 0) + 1
    n_persons = 0
    if lo.crossings:
        per_crossing = int(round(ped_rate * window / 3600.0))
        for i, (a, b) in enumerate(lo.crossings):
            times = departures(per_crossing, 0.0, window, (i * 0.29 + 0.5) % 1.0, rng)
            for k, t in enumerate(times):
                # alternate the walking direction: from the in-edge's sidewalk or from the out-edge's
                src, dst = (a, b) if k % 2 == 0 else (b, a)
                dep = edge_lengths[src] - PED_OFFSET if src == a else PED_OFFSET
                arr = PED_OFFSET if dst == b else edge_lengths[dst] - PED_OFFSET
                pid = f"ped.{a}.{k}"
                el = ET.Element("person", {"id": pid, "type": "pedestrian", "depart": f"{t:.1f}",
                                           "departPos": fmt(dep)})
                ET.SubElement(el, "walk", {"from": src, "to": dst, "arrivalPos": fmt(arr)})
                items.append((t, 1, pid, el))
                n_persons += 1
    for _t, _kind, _id, el in sorted(items, key=lambda x: (x[0], x[1], x[2])):
        root.append(el)  # SUMO wants departures sorted
    summary = {"window_s": [0.0, window], "vehicles": sum(by_class.values()),
               "vehicles_by_class": dict(sorted(by_class.items())), "persons": n_persons,
               "vehicles_by_source": dict(counts)}
    return root, summary
