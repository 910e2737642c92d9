"""Scenario folders and suites: generate, load, check and draw intersection and turn scenarios.

A scenario folder (``generate_scenario``) is self-contained::

    network.nod.xml network.edg.xml [network.con.xml]   plain netconvert sources (kept)
    network.net.xml                                      built from them by netconvert
    traffic.rou.xml                                      background vehicles and pedestrians
    scenario.sumocfg                                     for ``sumo-gui -c`` (safety options)
    scenario.yaml                                        what it is (see ``_describe``)

``load_scenario_dir`` turns it into a runnable :class:`~sumo_uasmpc.scenarios.defaults.Scenario`.
A suite file (``configs/suites/standard.yaml``) lists scenarios with fixed seeds;
``generate_suite`` writes one folder each. The same arguments and seed give byte-identical
folders. Bad input raises ScenarioError (naming the file and field) before anything appears:
each folder is built in a temporary sibling and renamed into place.

Traffic. Densities are vehicles per hour per approach lane (veh/h/lane), named levels in
:data:`DENSITY_LEVELS` (urban and motorway numbers differ) or a number. Every source lane gets
exactly round(density x window / 3600) departures over the insertion window [0, ego depart +
time limit), evenly spaced with a seeded +-30 % jitter. The ego's own approach keeps the same
count but leaves a gap around the ego's departure (so the ego departs on time and meets the
junction first in its lane). Pedestrians (where the network has crossings) walk across one arm
each, at half the vehicle density per crossing [persons/h/crossing].

This module never imports libsumo: it uses sumolib, matplotlib (figures) and the SUMO binaries.
"""

from __future__ import annotations

import math
import numbers
import random
import re
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Optional, Union

import yaml

from sumo_uasmpc.files import write_folder
from sumo_uasmpc.scenarios import layouts as lay
from sumo_uasmpc.config.yamlfile import read_mapping
from sumo_uasmpc.scenarios.defaults import (
    VEHICLE_TYPES,
    Scenario,
    ScenarioError,
    _fmt,
    _weighted_cycle,
    _xml_bytes,
    check_route,
    netconvert_plain,
)
from sumo_uasmpc.sumo.runtime import add_safety_options, last_error_line, run_tool, safety_arguments, sumo_binary, sumo_version

__all__ = [
    "DENSITY_LEVELS",
    "ExpertCheck",
    "ScenarioSpec",
    "SuiteEntry",
    "expert_check",
    "generate_scenario",
    "generate_suite",
    "load_scenario_dir",
    "load_suite",
    "plot_scenario",
    "resolve_density",
]

#: Named density levels [veh/h per approach lane]. Urban: at "high" the minor road of the
#: priority junctions is close to saturation (SUMO's gap acceptance) and the ego waits up to
#: about a minute for a gap; motorway: "high" is about 85 % of the merge section's capacity.
DENSITY_LEVELS: dict[str, dict[str, float]] = {
    "urban": {"low": 100.0, "medium": 200.0, "high": 300.0},
    "motorway": {"low": 600.0, "medium": 1000.0, "high": 1400.0},
}
DENSITY_UNIT = "veh/h/lane"
PEDESTRIAN_RATIO = 0.5  # [persons/h/crossing per veh/h/lane]
PEDESTRIAN_UNIT = "persons/h/crossing"
HEADWAY_JITTER = 0.3  # fraction of the mean headway by which each departure is shifted (uniform)
EGO_LEAD_GAP = 15.0  # [s] no departure on the ego's first edge this long before the ego ...
EGO_CLEAR_WINDOW = 3.0  # [s] ... nor this soon after it
MAX_DENSITY = 2400.0  # [veh/h/lane] above a lane's capacity: refused
SCENARIO_FORMAT = 1

#: Class mixes [share of vehicles]. Heavy vehicles (trucks, buses) only on through movements of
#: the major road (turning 12 m vehicles make SUMO's junction model produce background contacts,
#: see ``scenario.MAJOR_THROUGH_TYPE_SHARES``); no bicycles on the motorway.
MIX_THROUGH = {"car": 0.70, "truck": 0.10, "bus": 0.06, "motorcycle": 0.08, "bicycle": 0.06}
MIX_LIGHT = {"car": 0.86, "motorcycle": 0.08, "bicycle": 0.06}
MIX_MOTORWAY = {"car": 0.80, "truck": 0.13, "bus": 0.03, "motorcycle": 0.04}
MIX_RAMP = {"car": 0.95, "motorcycle": 0.05}
MIXES = {"through": MIX_THROUGH, "light": MIX_LIGHT, "motorway": MIX_MOTORWAY, "ramp": MIX_RAMP}

#: Further vehicle types (SUMO Krauss): sizes [m], accel/decel [m/s^2], maxSpeed [m/s].
EXTRA_VEHICLE_TYPES: tuple[dict[str, str], ...] = (
    {"id": "motorcycle", "vClass": "motorcycle", "length": "2.2", "width": "0.9", "minGap": "2",
     "accel": "4", "decel": "7", "emergencyDecel": "10", "maxSpeed": "40", "sigma": "0.5",
     "guiShape": "motorcycle", "color": "red"},
    {"id": "bicycle", "vClass": "bicycle", "length": "1.8", "width": "0.65", "minGap": "0.5",
     "accel": "1.2", "decel": "3", "emergencyDecel": "7", "maxSpeed": "5.5", "sigma": "0.5",
     "guiShape": "bicycle", "color": "magenta"},
)  # fmt: skip
#: Person type: a walking adult's footprint [m], walking speed [m/s].
PEDESTRIAN_TYPE = {"id": "pedestrian", "vClass": "pedestrian", "length": "0.3", "width": "0.5",
                   "minGap": "0.25", "maxSpeed": "1.3", "color": "cyan"}  # fmt: skip
PED_OFFSET = 25.0  # [m] pedestrians start and end this far from the junction end of their sidewalk

NET_NAME = "network"
ROUTES_NAME = "traffic.rou.xml"
YAML_NAME = "scenario.yaml"

Density = Union[str, float, int]


def _error(file: object, field: str, message: str) -> ScenarioError:
    return ScenarioError(file, field, message)


def resolve_density(density: object, layout: str, file: object = "<generate>") -> tuple[float, Optional[str]]:
    """(value [veh/h/lane], level name or None) for a level name or a number.

    Raises ScenarioError(file, 'density', ...) for an unknown level, a non-number, a value
    <= 0 or above MAX_DENSITY.
    """
    family = "motorway" if layout in lay.LAYOUTS and lay.build_layout(layout).motorway else "urban"
    levels = DENSITY_LEVELS[family]
    if isinstance(density, str):
        if density in levels:
            return levels[density], density
        try:
            density = float(density)
        except ValueError:
            raise _error(file, "density", f"unknown level {density!r}; choose one of {list(levels)} "
                                          f"or a number of {DENSITY_UNIT}") from None
    ok = isinstance(density, numbers.Real) and not isinstance(density, bool)
    if not (ok and math.isfinite(density) and 0 < density <= MAX_DENSITY):  # type: ignore[operator]
        raise _error(file, "density", f"must be a level {list(levels)} or a number in (0, {_fmt(MAX_DENSITY)}] "
                                      f"{DENSITY_UNIT}, got {density!r}")
    return float(density), None  # type: ignore[arg-type]


@dataclass(frozen=True)
class ScenarioSpec:
    """What to generate: layout, ego manoeuvre, density (level name or veh/h/lane), traffic seed,
    optional geometry overrides (lanes, speed [m/s], approach_length [m]) and time limit [s]."""

    layout: str
    maneuver: str
    density: Density = "medium"
    seed: int = 0
    lanes: Optional[int] = None
    speed: Optional[float] = None
    approach_length: Optional[float] = None
    time_limit: Optional[float] = None

    def default_name(self) -> str:
        """``<layout>-<maneuver>-<level or N vph>-s<seed>``."""
        d = self.density if isinstance(self.density, str) else f"{_fmt(float(self.density))}vph"
        return f"{self.layout}-{self.maneuver}-{d}-s{self.seed}"


@dataclass(frozen=True)
class _Resolved:
    spec: ScenarioSpec
    layout: lay.Layout
    density: float  # [veh/h/lane]
    level: Optional[str]
    time_limit: float  # [s]


def _resolve_spec(spec: ScenarioSpec, file: object) -> _Resolved:
    """Validate ``spec`` (ScenarioError naming the field) and build its layout description."""
    if not isinstance(spec.layout, str) or spec.layout not in lay.LAYOUTS:
        raise _error(file, "layout", f"unknown layout {spec.layout!r}; choose one of {list(lay.LAYOUTS)}")
    offered = lay.LAYOUTS[spec.layout][2]
    if spec.maneuver not in offered:
        what = "unknown manoeuvre" if spec.maneuver not in lay.MANEUVERS else "manoeuvre not offered by this layout:"
        raise _error(file, "maneuver", f"{what} {spec.maneuver!r}; {spec.layout} offers {list(offered)}")
    if isinstance(spec.seed, bool) or not isinstance(spec.seed, numbers.Integral) or spec.seed < 0:
        raise _error(file, "seed", f"must be an integer >= 0, got {spec.seed!r}")
    try:
        layout = lay.build_layout(spec.layout, spec.lanes, spec.speed, spec.approach_length)
    except ValueError as exc:
        field_name, _, message = str(exc).partition(": ")
        raise _error(file, field_name, message) from None
    density, level = resolve_density(spec.density, spec.layout, file)
    limit = layout.time_limit if spec.time_limit is None else spec.time_limit
    ok = isinstance(limit, numbers.Real) and not isinstance(limit, bool)
    if not (ok and math.isfinite(limit) and 0 < limit <= 3600):  # type: ignore[operator]
        raise _error(file, "time_limit", f"must be a number in (0, 3600] s, got {limit!r}")
    return _Resolved(spec, layout, density, level, float(limit))


# ------------------------------------------------------------------------------------ traffic


def _departures(count: int, begin: float, end: float, phase: float, rng: random.Random,
                gap: Optional[tuple[float, float]] = None) -> list[float]:
    """``count`` departure times [s] in [begin, end), evenly spaced with a seeded jitter.

    gap: an interval (a, b) kept free; the ``count`` departures are spread over the rest of the
    window instead (so the count over the window is unchanged)."""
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


def _mix_for(source: lay.Source, move: lay.Movement) -> str:
    """Name of the class mix (in MIXES) of a movement."""
    if source.motorway:
        return "motorway" if move.heavy else "ramp"
    return "through" if move.heavy else "light"


def _vehicle_counts(r: _Resolved, window: float) -> dict[str, int]:
    """Source edge -> number of vehicles over the window (density x lanes x window)."""
    return {s.edge: int(round(r.density * s.rate_factor * s.lanes * window / 3600.0)) for s in r.layout.sources}


def _traffic_xml(r: _Resolved, edge_lengths: Mapping[str, float]) -> tuple[ET.Element, dict[str, Any]]:
    """The ``<routes>`` of the background traffic and a summary (counts by class)."""
    lo = r.layout
    rng = random.Random(f"{lo.name}|{r.spec.maneuver}|{r.density!r}|{r.spec.seed}")
    ego_route = lo.ego_routes[r.spec.maneuver]
    depart = lo.ego_depart
    window = depart + r.time_limit  # [s] departures in [0, window)
    counts = _vehicle_counts(r, window)
    ped_rate = PEDESTRIAN_RATIO * r.density if lo.crossings else 0.0

    minor = sorted(s.edge for s in lo.sources if s.rate_factor != 1.0)
    scaled = ""
    if minor:
        factor = next(s.rate_factor for s in lo.sources if s.rate_factor != 1.0)
        scaled = f" (minor approaches {' '.join(minor)}: {_fmt(factor)} x that)"
    root = ET.Element("routes")
    root.append(ET.Comment(
        f" {lo.name}: background traffic {_fmt(r.density)} {DENSITY_UNIT} on every approach lane{scaled}, departures in "
        f"[0, {_fmt(window)}) s, seed {r.spec.seed}; pedestrians {_fmt(ped_rate)} {PEDESTRIAN_UNIT}. "
        f"Ego (added by the bridge, not in this file): {r.spec.maneuver}, route {' '.join(ego_route)}, "
        f"depart {_fmt(depart)} s. "))
    for vtype in (*VEHICLE_TYPES, *EXTRA_VEHICLE_TYPES):
        ET.SubElement(root, "vType", vtype)
    if lo.crossings:
        ET.SubElement(root, "vType", PEDESTRIAN_TYPE)
    for source in lo.sources:
        for move in source.movements:
            ET.SubElement(root, "route", {"id": f"{source.edge}.{move.turn}", "edges": " ".join(move.edges)})

    items: list[tuple[float, int, str, ET.Element]] = []  # (depart, kind order, id, element)
    slots: list[tuple[float, str, str, str]] = []  # (depart, vehicle id, route id, mix name)
    for i, source in enumerate(lo.sources):
        gap = (depart - EGO_LEAD_GAP, depart + EGO_CLEAR_WINDOW) if source.edge == ego_route[0] else None
        times = _departures(counts[source.edge], 0.0, window, (i * 0.37) % 1.0, rng, gap)
        turns = _weighted_cycle({m.turn: m.share for m in source.movements}, len(times), rng)
        moves = {m.turn: m for m in source.movements}
        for k, (t, turn) in enumerate(zip(times, turns)):
            slots.append((t, f"{source.edge}.{k}", f"{source.edge}.{turn}", _mix_for(source, moves[turn])))
    # classes with exact shares per mix over the whole scenario (per movement, the small counts
    # would round the rare classes away), in a seeded order
    types: dict[str, str] = {}
    for mix_name in sorted({m for *_, m in slots}):
        ids = [vid for _t, vid, _r, m in slots if m == mix_name]
        types.update(zip(ids, _weighted_cycle(MIXES[mix_name], len(ids), rng)))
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
            times = _departures(per_crossing, 0.0, window, (i * 0.29 + 0.5) % 1.0, rng)
            for k, t in enumerate(times):
                # alternate the walking direction: from the in-edge's sidewalk or from the out-edge's
                src, dst = (a, b) if k % 2 == 0 else (b, a)
                dep = edge_lengths[src] - PED_OFFSET if src == a else PED_OFFSET
                arr = PED_OFFSET if dst == b else edge_lengths[dst] - PED_OFFSET
                pid = f"ped.{a}.{k}"
                el = ET.Element("person", {"id": pid, "type": "pedestrian", "depart": f"{t:.1f}",
                                           "departPos": _fmt(dep)})
                ET.SubElement(el, "walk", {"from": src, "to": dst, "arrivalPos": _fmt(arr)})
                items.append((t, 1, pid, el))
                n_persons += 1
    for _t, _kind, _id, el in sorted(items, key=lambda x: (x[0], x[1], x[2])):
        root.append(el)  # SUMO wants departures sorted
    summary = {"window_s": [0.0, window], "vehicles": sum(by_class.values()),
               "vehicles_by_class": dict(sorted(by_class.items())), "persons": n_persons,
               "vehicles_by_source": dict(counts)}
    return root, summary


# ------------------------------------------------------------------------------- folders


def _sumocfg() -> ET.Element:
    """``scenario.sumocfg`` (paths relative to the folder) with the project's safety options."""
    root = ET.Element("configuration")
    inp = ET.SubElement(root, "input")
    ET.SubElement(inp, "net-file", {"value": f"{NET_NAME}.net.xml"})
    ET.SubElement(inp, "route-files", {"value": ROUTES_NAME})
    proc = ET.SubElement(root, "processing")
    add_safety_options(proc)
    ET.SubElement(ET.SubElement(root, "time"), "step-length", {"value": "0.1"})
    return root


def _edge_lengths(net_bytes: bytes) -> dict[str, float]:
    """Normal edge id -> length [m] of its first lane, from net XML."""
    root = ET.fromstring(net_bytes)
    return {e.get("id"): float(e.find("lane").get("length"))
            for e in root.findall("edge") if e.get("function") is None}  # fmt: skip


def _build_files(r: _Resolved, name: str, net_cache: Optional[dict] = None) -> tuple[dict[str, bytes], dict]:
    """All files of a scenario folder (name -> bytes) and its scenario.yaml data."""
    lo = r.layout
    sources = {k: _xml_bytes(v) for k, v in lo.sources_xml.items()}
    key = (lo.name, lo.params, lo.netconvert_options)
    if net_cache is None or key not in net_cache:
        net = netconvert_plain(NET_NAME, sources, lo.netconvert_options)
        if lo.pedestrian_phase is not None:  # rebuild with the signal programme of the crossings
            tll = _xml_bytes(lay.exclusive_pedestrian_programme(net, *lo.pedestrian_phase))
            net = netconvert_plain(NET_NAME, {**sources, "tll": tll}, lo.netconvert_options)
            sources["tll"] = tll
        if net_cache is not None:
            net_cache[key] = (net, sources)
    if net_cache is not None:
        net, sources = net_cache[key]
    traffic, summary = _traffic_xml(r, _edge_lengths(net))
    files = {f"{NET_NAME}.{k}.xml": v for k, v in sources.items()}
    files[f"{NET_NAME}.net.xml"] = net
    files[ROUTES_NAME] = _xml_bytes(traffic)
    files["scenario.sumocfg"] = _xml_bytes(_sumocfg())
    ego = lo.ego_routes[r.spec.maneuver]
    desc = {
        "format": SCENARIO_FORMAT,
        "name": name,
        "layout": lo.name,
        "maneuver": r.spec.maneuver,
        "geometry": {"lanes": lo.params.lanes, "speed_m_s": lo.params.speed,
                     "approach_length_m": lo.params.approach_length, "signalized": lo.signalized,
                     "pedestrian_crossings": bool(lo.crossings)},
        "density": {"level": r.level, "value": r.density, "unit": DENSITY_UNIT},
        "pedestrians": {"value": PEDESTRIAN_RATIO * r.density if lo.crossings else 0.0, "unit": PEDESTRIAN_UNIT},
        "seed": int(r.spec.seed),
        "ego": {"route": list(ego), "depart_s": lo.ego_depart, "time_limit_s": r.time_limit},
        "traffic": summary,
        "files": {"net": f"{NET_NAME}.net.xml", "routes": [ROUTES_NAME],
                  "sources": sorted(f"{NET_NAME}.{k}.xml" for k in sources)},
        "sumo_version": sumo_version(),
    }
    files[YAML_NAME] = yaml.safe_dump(desc, sort_keys=False, default_flow_style=None, width=100).encode()
    return files, desc


def _write_dir_atomically(out: Path, files: Mapping[str, bytes], overwrite: bool) -> None:
    """``files.write_folder`` with the generator's errors (naming the folder and ``out``)."""
    try:
        write_folder(out, files, replace=overwrite)
    except FileExistsError:
        raise _error(out, "out", "already exists; remove it or pass overwrite (--force)") from None
    except NotADirectoryError:
        raise _error(out, "out", "exists and is not a folder") from None


def generate_scenario(spec: ScenarioSpec, out: Path | str, *, name: Optional[str] = None,
                      overwrite: bool = False) -> Scenario:
    """Generate the scenario folder ``out`` for ``spec`` and return it as a Scenario.

    Raises ScenarioError naming the field (layout, maneuver, density, seed, lanes, speed,
    approach_length, time_limit, out) before anything is written; nothing appears on failure.
    """
    r = _resolve_spec(spec, "<generate>")
    files, _ = _build_files(r, name or spec.default_name())
    _write_dir_atomically(Path(out), files, overwrite)
    return load_scenario_dir(out)


# --------------------------------------------------------------------------------- loading


def _get(data: Mapping, path: str, kind: type | tuple, file: object) -> Any:
    node: Any = data
    for part in path.split("."):
        if not isinstance(node, Mapping) or part not in node:
            raise _error(file, path, "missing")
        node = node[part]
    if not isinstance(node, kind) or isinstance(node, bool) and kind is not bool:
        raise _error(file, path, f"must be {getattr(kind, '__name__', kind)}, got {node!r}")
    return node


def load_scenario_dir(path: Path | str) -> Scenario:
    """A generated scenario folder as a runnable Scenario (absolute file paths).

    Checks that scenario.yaml is readable and complete, the network and route files exist and
    the ego route is connected; ScenarioError(file, field, ...) otherwise."""
    folder = Path(path)
    desc_file = folder / YAML_NAME
    if not folder.is_dir():
        raise _error(folder, "scenario.dir", "is not a folder")
    if not desc_file.is_file():
        raise _error(desc_file, "scenario.dir", "no scenario.yaml: not a generated scenario folder")
    desc = read_mapping(desc_file, lambda msg: _error(desc_file, "scenario.yaml", msg))
    net = folder / _get(desc, "files.net", str, desc_file)
    routes = tuple(folder / r for r in _get(desc, "files.routes", list, desc_file))
    for p, fld in ((net, "files.net"), *((r, "files.routes") for r in routes)):
        if not p.is_file():
            raise _error(desc_file, fld, f"{p.name} missing in {folder}")
    route = tuple(_get(desc, "ego.route", list, desc_file))
    check_route(net, route)
    return Scenario(
        name=_get(desc, "name", str, desc_file),
        net_file=net.resolve(),
        route_files=tuple(r.resolve() for r in routes),
        ego_route=route,
        ego_depart=float(_get(desc, "ego.depart_s", (int, float), desc_file)),
        time_limit=float(_get(desc, "ego.time_limit_s", (int, float), desc_file)),
        density_veh_h_lane=float(_get(desc, "density.value", (int, float), desc_file)),
    )


# ----------------------------------------------------------------------------------- suites


@dataclass(frozen=True)
class SuiteEntry:
    """One suite scenario: its folder name and what to generate."""

    name: str
    spec: ScenarioSpec


_SPEC_KEYS = {"name", "layout", "maneuver", "density", "seed", "lanes", "speed", "approach_length", "time_limit"}


def load_suite(path: Path | str) -> tuple[SuiteEntry, ...]:
    """Read a suite file: ``scenarios:`` a list of mappings with name, layout, maneuver,
    density, seed (and optional lanes, speed, approach_length, time_limit). Every entry is
    validated (ScenarioError naming ``scenarios[i].field``); names must be unique."""
    file = Path(path)
    if not file.is_file():
        raise _error(file, "suite", "file not found")
    data = read_mapping(file, lambda msg: _error(file, "suite", msg))
    if not isinstance(data.get("scenarios"), list) or not data["scenarios"]:
        raise _error(file, "scenarios", "must be a non-empty list")
    extra = set(data) - {"name", "description", "scenarios"}
    if extra:
        raise _error(file, sorted(extra)[0], "unknown key")
    out, seen = [], set()
    for i, item in enumerate(data["scenarios"]):
        where = f"scenarios[{i}]"
        if not isinstance(item, dict):
            raise _error(file, where, "must be a mapping")
        unknown = set(item) - _SPEC_KEYS
        if unknown:
            raise _error(file, f"{where}.{sorted(unknown)[0]}", "unknown key")
        for key in ("layout", "maneuver", "density", "seed"):
            if key not in item:
                raise _error(file, f"{where}.{key}", "missing")
        spec = ScenarioSpec(**{k: v for k, v in item.items() if k != "name"})
        try:
            _resolve_spec(spec, file)
        except ScenarioError as exc:
            raise _error(file, f"{where}.{exc.field}", exc.message) from None
        name = item.get("name") or spec.default_name()
        if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9_.-]+", name) or name in seen:
            raise _error(file, f"{where}.name", f"must be a unique folder name, got {name!r}")
        seen.add(name)
        out.append(SuiteEntry(name, spec))
    return tuple(out)


def generate_suite(suite_file: Path | str, out: Path | str, *, overwrite: bool = False,
                   progress: bool = False) -> tuple[Path, ...]:
    """Generate every scenario of a suite into ``out/<name>/`` (and ``out/suite.yaml``, the
    list of folders). All-or-nothing: the whole tree is built first, then renamed into place."""
    entries = load_suite(suite_file)
    files: dict[str, bytes] = {}
    cache: dict = {}
    iterator: Iterable[SuiteEntry] = entries
    if progress:
        from tqdm import tqdm

        iterator = tqdm(entries, desc="generating", unit="scenario")
    for entry in iterator:
        sfiles, _ = _build_files(_resolve_spec(entry.spec, suite_file), entry.name, cache)
        files.update({f"{entry.name}/{k}": v for k, v in sfiles.items()})
    index = {"suite": Path(suite_file).name, "scenarios": [e.name for e in entries]}
    files["suite.yaml"] = yaml.safe_dump(index, sort_keys=False).encode()
    _write_dir_atomically(Path(out), files, overwrite)
    return tuple(Path(out) / e.name for e in entries)


# ------------------------------------------------------------------------------ expert check

#: The expert check runs the ``sumo`` binary with the project's safety options.
SAFETY_OPTIONS = ("--step-length", "0.1", *safety_arguments(), "--no-step-log", "true")


MEET_RADIUS = 30.0  # [m] an agent this close to the ego (centre distance of front points) "met" it


@dataclass(frozen=True)
class ExpertCheck:
    """Result of running a scenario with SUMO's own driver as the ego (the ``sumo`` binary).

    arrived: the ego reached the end of its route within the time limit; travel_time [s] (nan
    if not); teleports, collisions: totals over all agents; loaded/inserted: vehicles (ego
    included) in the window; persons: persons loaded; errors: SUMO error lines;
    collision_report: one line per collision from SUMO's collision output; met: ids of the
    vehicles and persons that came within MEET_RADIUS of the driving ego (sorted)."""

    arrived: bool
    travel_time: float  # [s]
    teleports: int
    collisions: int
    loaded: int
    inserted: int
    persons: int
    errors: tuple[str, ...] = field(default_factory=tuple)
    collision_report: tuple[str, ...] = field(default_factory=tuple)  # 'time collider victim type lane'
    met: tuple[str, ...] = field(default_factory=tuple)  # agents within MEET_RADIUS of the ego

    @property
    def ok(self) -> bool:
        """The ego arrived, no teleport, no collision, no error."""
        return self.arrived and self.teleports == 0 and self.collisions == 0 and not self.errors


def expert_check(folder: Path | str, seed: int = 1, ego_length: float = 4.8, ego_width: float = 1.8,
                 ego_max_speed: float = 20.0) -> ExpertCheck:
    """Run scenario ``folder`` with the ``sumo`` binary until the end of the ego's time limit,
    the ego driven by SUMO (vClass passenger, ``ego_length`` x ``ego_width`` [m],
    ``ego_max_speed`` [m/s], speed factor 1: as the bridge's expert), with the project's
    safety options."""
    sc = load_scenario_dir(folder)
    with tempfile.TemporaryDirectory(prefix="uasmpc-expert-") as tmp:
        d = Path(tmp)
        root = ET.Element("routes")
        ET.SubElement(root, "vType", {"id": "ego_type", "vClass": "passenger", "length": _fmt(ego_length),
                                      "width": _fmt(ego_width), "maxSpeed": _fmt(ego_max_speed),
                                      "speedFactor": "1", "speedDev": "0"})
        veh = ET.SubElement(root, "vehicle", {"id": "ego", "type": "ego_type", "depart": _fmt(sc.ego_depart),
                                              "departLane": "best", "departSpeed": "0"})
        ET.SubElement(veh, "route", {"edges": " ".join(sc.ego_route)})
        (d / "ego.rou.xml").write_bytes(_xml_bytes(root))
        cmd = [sumo_binary("sumo"), "-n", sc.net_file, "-r", ",".join(str(p) for p in (*sc.route_files, d / "ego.rou.xml")),
               "--end", _fmt(sc.end_time), "--seed", str(seed), "--statistic-output", d / "stats.xml",
               "--tripinfo-output", d / "trips.xml", "--collision-output", d / "coll.xml", "--fcd-output", d / "fcd.xml", "--no-warnings", "true", *SAFETY_OPTIONS]
        proc = run_tool(cmd)
        if proc.returncode != 0:
            raise RuntimeError(f"sumo failed on {folder}: {last_error_line(proc)}")
        st = ET.parse(d / "stats.xml").getroot()
        ego = ET.parse(d / "trips.xml").getroot().find("tripinfo[@id='ego']")
        met = _met(d / "fcd.xml")
        report = tuple(f"{c.get('time')} {c.get('collider')} {c.get('victim')} {c.get('type')} {c.get('lane')}"
                       for c in ET.parse(d / "coll.xml").getroot().iter("collision"))
    errors = tuple(ln for ln in proc.stderr.splitlines() if "error" in ln.lower())
    veh = st.find("vehicles")
    return ExpertCheck(
        arrived=ego is not None,
        travel_time=float(ego.get("duration")) if ego is not None else float("nan"),
        teleports=int(st.find("teleports").get("total")),
        collisions=int(st.find("safety").get("collisions")),
        loaded=int(veh.get("loaded")),
        inserted=int(veh.get("inserted")),
        persons=int(st.find("persons").get("loaded")) if st.find("persons") is not None else 0,
        errors=errors,
        collision_report=report,
        met=met,
    )


def _met(fcd: Path) -> tuple[str, ...]:
    """Agents within MEET_RADIUS [m] of the ego in an FCD file (streamed: files can be large)."""
    met: set[str] = set()
    for _event, ts in ET.iterparse(fcd):
        if ts.tag != "timestep":
            continue
        pos = {a.get("id"): (float(a.get("x")), float(a.get("y"))) for a in ts}
        ego = pos.pop("ego", None)
        if ego is not None:
            met.update(a for a, (x, y) in pos.items() if math.hypot(x - ego[0], y - ego[1]) < MEET_RADIUS)
        ts.clear()
    return tuple(sorted(met))


# ----------------------------------------------------------------------------------- figures


def _route_shape(net, edges: tuple[str, ...]) -> list[tuple[float, float]]:
    """Centreline [m] of a car route through ``net`` (sumolib, internal lanes loaded): each
    edge's lane that connects to the next edge, and the junction-internal lanes between."""
    pts: list[tuple[float, float]] = []
    lane = None
    for a, b in zip(edges, edges[1:]):
        conns = [c for c in net.getEdge(a).getOutgoing()[net.getEdge(b)] if c.getFromLane().allows("passenger")]
        conn = min(conns, key=lambda c: abs(c.getFromLane().getIndex() - (lane.getIndex() if lane else 0)))
        pts += list(conn.getFromLane().getShape())
        via = conn.getViaLaneID()
        while via:  # a junction can split a movement into several internal lanes
            internal = net.getLane(via)
            pts += list(internal.getShape())
            nxt = [c for c in internal.getOutgoing() if c.getViaLaneID()]
            via = nxt[0].getViaLaneID() if nxt else ""
        lane = conn.getToLane()
    last = lane or [ln for ln in net.getEdge(edges[-1]).getLanes() if ln.allows("passenger")][0]
    pts += list(last.getShape())
    return pts


def plot_scenario(folder: Path | str, out_png: Path | str, *, view_radius: float = 70.0,
                  margin: float = 40.0) -> Path:
    """Draw the scenario's network from its lane shapes (roads grey, sidewalks and crossings
    light, junctions dark) with the ego route in red, to ``out_png`` (matplotlib, Agg).
    The view is the square of half-width ``view_radius`` [m] around the junction, or for the
    motorway merge the ego route's bounding box plus ``margin`` [m]."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import sumolib
    from matplotlib.patches import Polygon as MplPolygon
    from shapely import LineString

    sc = load_scenario_dir(folder)
    desc = yaml.safe_load((Path(folder) / YAML_NAME).read_text())
    net = sumolib.net.readNet(str(sc.net_file), withInternal=True, withPedestrianConnections=True)
    wide = desc["layout"] == "highway_merge"
    fig, ax = plt.subplots(figsize=(10, 3.4) if wide else (6, 6), dpi=120)

    def draw(shape, width, color, z, hatch=None):
        if len(shape) < 2:
            return
        poly = LineString(shape).buffer(width / 2.0, cap_style="flat", join_style="round")
        for geom in getattr(poly, "geoms", [poly]):
            if not geom.is_empty:
                ax.add_patch(MplPolygon(list(geom.exterior.coords), closed=True, fc=color, zorder=z, hatch=hatch,
                                        ec="#555555" if hatch else "none", lw=0.3))

    for edge in net.getEdges(withInternal=True):
        for lane in edge.getLanes():
            ped_only = lane.allows("pedestrian") and not lane.allows("passenger")
            func = edge.getFunction()
            color = "#d9d9d9" if ped_only else ("#8c8c8c" if func == "internal" else "#6f6f6f")
            if func == "crossing":  # zebra stripes across the road
                draw(lane.getShape(), lane.getWidth(), "white", 3, hatch="---")
                continue
            draw(lane.getShape(), lane.getWidth(), color, 1 if ped_only else 2)
    for node in net.getNodes():
        shape = node.getShape()
        if len(shape) >= 3:
            ax.add_patch(MplPolygon(shape, closed=True, fc="#7a7a7a", ec="none", zorder=0))
    route = _route_shape(net, sc.ego_route)
    xs, ys = zip(*route)
    if wide:  # the whole merge section, in a wide figure
        cx, cy = (min(xs) + max(xs)) / 2.0, (min(ys) + max(ys)) / 2.0
        half = (max(xs) - min(xs)) / 2.0 + margin
        half_y = half * 3.0 / 10.0
    else:  # the junction, where the manoeuvre happens
        cx, cy, half = 0.0, 0.0, view_radius
        half_y = half
    inside = [p for p in route if abs(p[0] - cx) <= half and abs(p[1] - cy) <= half_y] or route
    ax.plot(xs, ys, color="red", lw=2.5, zorder=5, label=f"ego route ({desc['maneuver']})")
    ax.annotate("", xy=inside[-1], xytext=inside[-2], zorder=6,
                arrowprops={"arrowstyle": "-|>", "color": "red", "lw": 2.5, "mutation_scale": 22})
    ax.set_xlim(cx - half, cx + half)
    ax.set_ylim(cy - half_y, cy + half_y)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    dens = desc["density"]
    ax.set_title(f"{desc['layout']}: {desc['maneuver']}, {dens.get('level') or ''} {_fmt(dens['value'])} {dens['unit']}")
    ax.legend(loc="upper right", fontsize=8)
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, bbox_inches="tight", metadata={"Software": None})
    plt.close(fig)
    return out
