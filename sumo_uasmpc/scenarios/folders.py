"""Scenario folders: what to generate (``ScenarioSpec``), generating one, loading one.

A scenario folder (``generate_scenario``) is self-contained::

    network.nod.xml network.edg.xml [network.con.xml] [network.tll.xml]   netconvert sources (kept)
    network.net.xml                                      built from them by netconvert
    traffic.rou.xml                                      background vehicles and pedestrians
    scenario.sumocfg                                     for ``sumo-gui -c`` (safety options)
    scenario.yaml                                        what it is (``config.scenario_files.ScenarioFile``)

The same spec and seed give byte-identical folders. Bad input raises ScenarioError (naming the
file and the field) before anything appears: a folder is built in a temporary sibling and
renamed into place. ``load_scenario_dir`` turns a folder into a runnable
:class:`~sumo_uasmpc.scenarios.scenario.Scenario`; ``write_traffic`` writes a folder's traffic
again at another density or seed (the network and the ego stay).
"""

from __future__ import annotations

import dataclasses
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, MutableMapping, Optional, Union

import yaml

from sumo_uasmpc.config.scenario_files import (
    SCENARIO_FORMAT,
    DensityInfo,
    EgoInfo,
    FilesInfo,
    Geometry,
    PedestrianInfo,
    ScenarioFile,
    TrafficInfo,
    check_scenario_fields,
    default_scenario_name,
    read_scenario_file,
)
from sumo_uasmpc.files import write_bytes, write_folder
from sumo_uasmpc.scenarios.errors import ScenarioError
from sumo_uasmpc.scenarios.layouts import Layout, build_layout, exclusive_pedestrian_programme
from sumo_uasmpc.scenarios.netconvert import netconvert_plain
from sumo_uasmpc.scenarios.scenario import Scenario
from sumo_uasmpc.scenarios.traffic import DENSITY_UNIT, PEDESTRIAN_RATIO, PEDESTRIAN_UNIT, traffic_xml
from sumo_uasmpc.scenarios.user_networks import check_route
from sumo_uasmpc.scenarios.xmlfiles import xml_bytes
from sumo_uasmpc.sumo.runtime import add_safety_options, sumo_version

__all__ = [
    "NET_NAME",
    "ROUTES_NAME",
    "YAML_NAME",
    "ScenarioSpec",
    "generate_scenario",
    "load_scenario_dir",
    "scenario_folder_files",
    "write_scenario_tree",
    "write_traffic",
]

NET_NAME = "network"  # network.<suffix>.xml
ROUTES_NAME = "traffic.rou.xml"
YAML_NAME = "scenario.yaml"
SUMOCFG_NAME = "scenario.sumocfg"

Density = Union[str, float, int]


@dataclass(frozen=True)
class ScenarioSpec:
    """What to generate: layout, ego manoeuvre, density (level name or veh/h/lane), traffic seed,
    optional geometry overrides (lanes, speed [m/s], approach_length [m]; None: the layout's
    default) and time limit [s] after the ego's departure (None: the layout's). Checked when
    it is generated (``config.scenario_files.ScenarioFields``)."""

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
        return default_scenario_name(self.layout, self.maneuver, self.density, self.seed)


@dataclass(frozen=True)
class _Resolved:
    spec: ScenarioSpec
    layout: Layout
    density: float  # [veh/h/lane]
    level: Optional[str]
    time_limit: float  # [s]


def _resolve(spec: ScenarioSpec, file: object) -> _Resolved:
    """Check ``spec`` (ScenarioError naming ``file`` and the field) and build its layout."""
    fields = check_scenario_fields(dataclasses.asdict(spec), file)
    layout = build_layout(fields.layout, fields.lanes, fields.speed, fields.approach_length)
    density, level = fields.density_value()
    limit = layout.time_limit if fields.time_limit is None else fields.time_limit
    return _Resolved(spec, layout, density, level, float(limit))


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


def _network(lo: Layout) -> tuple[bytes, dict[str, bytes]]:
    """(``network.net.xml``, the plain sources by suffix) of a layout."""
    sources = {k: xml_bytes(v) for k, v in lo.sources_xml.items()}
    net = netconvert_plain(NET_NAME, sources, lo.netconvert_options)
    if lo.pedestrian_phase is not None:  # rebuild with the signal programme of the crossings
        sources["tll"] = xml_bytes(exclusive_pedestrian_programme(net, *lo.pedestrian_phase))
        net = netconvert_plain(NET_NAME, sources, lo.netconvert_options)
    return net, sources


def _description(r: _Resolved, name: str, summary: dict, sources: Mapping[str, bytes]) -> ScenarioFile:
    lo = r.layout
    return ScenarioFile(
        format=SCENARIO_FORMAT,
        name=name,
        layout=lo.name,
        maneuver=r.spec.maneuver,
        geometry=Geometry(lanes=lo.params.lanes, speed_m_s=lo.params.speed, approach_length_m=lo.params.approach_length,
                          signalized=lo.signalized, pedestrian_crossings=bool(lo.crossings)),
        density=DensityInfo(level=r.level, value=r.density, unit=DENSITY_UNIT),
        pedestrians=PedestrianInfo(value=PEDESTRIAN_RATIO * r.density if lo.crossings else 0.0, unit=PEDESTRIAN_UNIT),
        seed=int(r.spec.seed),
        ego=EgoInfo(route=list(lo.ego_routes[r.spec.maneuver]), depart_s=lo.ego_depart, time_limit_s=r.time_limit),
        traffic=TrafficInfo(**summary),
        files=FilesInfo(net=f"{NET_NAME}.net.xml", routes=[ROUTES_NAME],
                        sources=sorted(f"{NET_NAME}.{k}.xml" for k in sources)),
        sumo_version=sumo_version(),
    )


def scenario_folder_files(spec: ScenarioSpec, name: str, *, file: object = "<generate>",
                          net_cache: Optional[MutableMapping] = None) -> dict[str, bytes]:
    """Every file of the scenario folder of ``spec`` called ``name`` (file name -> bytes).

    file: what a ScenarioError names (the suite file, or ``<generate>``); net_cache: networks
    built so far, keyed by layout and geometry (a suite builds each network once)."""
    r = _resolve(spec, file)
    lo = r.layout
    key = (lo.name, lo.params, lo.netconvert_options)
    if net_cache is None or key not in net_cache:
        built = _network(lo)
        if net_cache is not None:
            net_cache[key] = built
    else:
        built = net_cache[key]
    net, sources = built
    traffic, summary = traffic_xml(lo, spec.maneuver, r.density, int(spec.seed), r.time_limit, _edge_lengths(net))
    files = {f"{NET_NAME}.{k}.xml": v for k, v in sources.items()}
    files[f"{NET_NAME}.net.xml"] = net
    files[ROUTES_NAME] = xml_bytes(traffic)
    files[SUMOCFG_NAME] = xml_bytes(_sumocfg())
    desc = _description(r, name, summary, sources)
    files[YAML_NAME] = yaml.safe_dump(desc.model_dump(mode="json"), sort_keys=False, default_flow_style=None,
                                      width=100).encode()
    return files


#: Files that only the generator writes: a folder holding one is a scenario or suite folder.
GENERATED_MARKERS = (YAML_NAME, "suite.yaml")


def check_replaceable(out: Path | str, overwrite: bool) -> None:
    """ScenarioError unless ``out`` may be written: ``overwrite`` replaces only a generated
    scenario or suite folder (or an empty one), never a folder of the user's that happens to be
    named. Called before any work and again when writing."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ScenarioError(out, "out", "exists and is not a folder")
    if out.exists() and not overwrite:
        raise ScenarioError(out, "out", "already exists; remove it or pass overwrite (--force)")
    if overwrite and out.is_dir() and any(out.iterdir()) and not any((out / m).is_file() for m in GENERATED_MARKERS):
        raise ScenarioError(out, "out", "is a folder that holds no generated scenario: --force replaces only "
                                        "a scenario or suite folder written by `generate`")


def write_scenario_tree(out: Path, files: Mapping[str, bytes], overwrite: bool) -> None:
    """``files.write_folder`` with the generator's errors (naming ``out``; see
    :func:`check_replaceable`)."""
    check_replaceable(out, overwrite)
    try:
        write_folder(out, files, replace=overwrite)
    except FileExistsError:
        raise ScenarioError(out, "out", "already exists; remove it or pass overwrite (--force)") from None
    except NotADirectoryError:
        raise ScenarioError(out, "out", "exists and is not a folder") from None


def generate_scenario(spec: ScenarioSpec, out: Path | str, *, name: Optional[str] = None,
                      overwrite: bool = False) -> Scenario:
    """Generate the scenario folder ``out`` for ``spec`` and return it as a Scenario.

    Raises ScenarioError naming the field (layout, maneuver, density, seed, lanes, speed,
    approach_length, time_limit, out) before anything is written; nothing appears on failure.
    """
    check_replaceable(out, overwrite)
    files = scenario_folder_files(spec, name or spec.default_name())
    write_scenario_tree(Path(out), files, overwrite)
    return load_scenario_dir(out)


def _description_of(folder: Path) -> tuple[Path, ScenarioFile]:
    desc_file = folder / YAML_NAME
    if not folder.is_dir():
        raise ScenarioError(folder, "scenario.dir", "is not a folder")
    if not desc_file.is_file():
        raise ScenarioError(desc_file, "scenario.dir", "no scenario.yaml: not a generated scenario folder")
    return desc_file, read_scenario_file(desc_file)


def load_scenario_dir(path: Path | str) -> Scenario:
    """A generated scenario folder as a runnable Scenario (absolute file paths).

    Checks that scenario.yaml is valid, the network and route files exist and the ego route is
    connected; ScenarioError(file, field, ...) otherwise."""
    folder = Path(path)
    desc_file, desc = _description_of(folder)
    net = folder / desc.files.net
    routes = tuple(folder / r for r in desc.files.routes)
    for p, fld in ((net, "files.net"), *((r, "files.routes") for r in routes)):
        if not p.is_file():
            raise ScenarioError(desc_file, fld, f"{p.name} missing in {folder}")
    route = check_route(net, desc.ego.route)
    return Scenario(
        name=desc.name,
        net_file=net.resolve(),
        route_files=tuple(r.resolve() for r in routes),
        ego_route=route,
        ego_depart=float(desc.ego.depart_s),
        time_limit=float(desc.ego.time_limit_s),
        density_veh_h_lane=float(desc.density.value),
    )


def write_traffic(folder: Path | str, out_file: Path | str, density: Density, seed: int) -> Path:
    """The background traffic of scenario ``folder`` generated again with another ``density``
    (level name or veh/h/lane) and ``seed``, written atomically to ``out_file`` (the network,
    ego route and time limit stay the folder's). ScenarioError naming the folder's
    scenario.yaml and the field ('density', 'seed') for a bad value; nothing is written then."""
    desc_file, desc = _description_of(Path(folder))
    spec = ScenarioSpec(**{**desc.spec_fields(), "density": density, "seed": seed})
    r = _resolve(spec, desc_file)
    net = Path(folder) / desc.files.net
    if not net.is_file():
        raise ScenarioError(desc_file, "files.net", f"{net.name} missing in {folder}")
    traffic, _ = traffic_xml(r.layout, spec.maneuver, r.density, int(spec.seed), r.time_limit,
                             _edge_lengths(net.read_bytes()))
    write_bytes(Path(out_file), xml_bytes(traffic))
    return Path(out_file)
