"""Tiny SUMO networks and route files for the bridge tests, built in ``tmp_path``.

Networks come from plain node/edge XML through ``netconvert`` (or from ``netgenerate``);
traffic is written with ``xml.etree`` (never string templates). Import the helpers directly.
"""

from __future__ import annotations

import os
import subprocess
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Iterable, Optional, Sequence


def sumo_tool(name: str) -> str:
    """Path of a SUMO binary (netconvert, netgenerate, ...) from the eclipse-sumo wheel."""
    import sumo

    return os.path.join(sumo.SUMO_HOME, "bin", name)


def _write(root: ET.Element, path: Path) -> Path:
    ET.indent(root)
    ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)
    return path


def plain_net(
    tmp: Path,
    name: str,
    nodes: dict[str, tuple[float, float, str]],
    edges: Sequence[tuple[str, str, str, int, int, float]],
    sidewalks: bool = False,
    crossings: bool = False,
) -> Path:
    """Build ``<tmp>/<name>.net.xml`` with netconvert.

    nodes: id -> (x [m], y [m], type); edges: (id, from, to, priority, lanes, speed [m/s]);
    sidewalks: let netconvert add a sidewalk (lane index 0, pedestrians only) to every edge;
    crossings: and zebra crossings with walking areas at the junctions.
    """
    nod = ET.Element("nodes")
    for nid, (x, y, typ) in nodes.items():
        ET.SubElement(nod, "node", id=nid, x=str(x), y=str(y), type=typ)
    edg = ET.Element("edges")
    for eid, a, b, prio, lanes, speed in edges:
        ET.SubElement(edg, "edge", {"id": eid, "from": a, "to": b, "priority": str(prio),
                                    "numLanes": str(lanes), "speed": str(speed)})
    nod_file = _write(nod, tmp / f"{name}.nod.xml")
    edg_file = _write(edg, tmp / f"{name}.edg.xml")
    out = tmp / f"{name}.net.xml"
    subprocess.run(
        [sumo_tool("netconvert"), "-n", str(nod_file), "-e", str(edg_file), "-o", str(out),
         "--no-turnarounds", "true", "--offset.disable-normalization", "true"]
        + (["--sidewalks.guess", "true"] if sidewalks else [])
        + (["--crossings.guess", "true", "--walkingareas", "true"] if crossings else []),
        check=True, capture_output=True,
    )
    return out


def straight_net(
    tmp: Path, length: float = 500.0, lanes: int = 1, speed: float = 13.89, sidewalks: bool = False
) -> Path:
    """One straight edge ``AB`` from (0, 0) to (length, 0), heading east."""
    return plain_net(
        tmp, "straight",
        {"A": (0.0, 0.0, "priority"), "B": (length, 0.0, "priority")},
        [("AB", "A", "B", 1, lanes, speed)], sidewalks=sidewalks,
    )


def cross_net(tmp: Path, arm: float = 200.0, speed: float = 13.89, sidewalks: bool = False,
              crossings: bool = False) -> Path:
    """An unsignalised priority cross junction ``C`` at (0, 0).

    Major road west-east (edges WC, CE, EC, CW; priority 3), minor road south-north (SC, CN,
    NC, CS; priority 1), one lane each, arms ``arm`` metres long.
    """
    nodes = {"C": (0.0, 0.0, "priority"), "W": (-arm, 0.0, "priority"), "E": (arm, 0.0, "priority"),
             "S": (0.0, -arm, "priority"), "N": (0.0, arm, "priority")}
    edges = [(a + b, a, b, p, 1, speed) for a, b, p in
             [("W", "C", 3), ("C", "E", 3), ("E", "C", 3), ("C", "W", 3),
              ("S", "C", 1), ("C", "N", 1), ("N", "C", 1), ("C", "S", 1)]]
    return plain_net(tmp, "cross", nodes, edges, sidewalks=sidewalks, crossings=crossings)


def grid_net(tmp: Path, number: int = 3, length: float = 100.0) -> Path:
    """A ``number`` x ``number`` netgenerate grid with priority junctions, one lane per edge;
    nodes A0 (0, 0), A1 (0, 100), B0 (100, 0), ...; edges named ``<from><to>`` (e.g. A0A1)."""
    out = tmp / "grid.net.xml"
    subprocess.run(
        [sumo_tool("netgenerate"), "--grid", "--grid.number", str(number), "--grid.length",
         str(length), "--default.lanenumber", "1", "--no-turnarounds", "true", "-o", str(out)],
        check=True, capture_output=True,
    )
    return out


def write_routes(
    path: Path,
    vehicles: Iterable[dict] = (),
    vtypes: Iterable[dict] = (),
    persons: Iterable[dict] = (),
) -> Path:
    """Write a SUMO route file.

    vtypes: attribute dicts of ``<vType>`` (id, vClass, length, width, ...); vehicles: attribute
    dicts of ``<vehicle>`` plus ``route``: a sequence of edge ids (written as a child
    ``<route edges=...>``) and optional ``stop``: attributes of a ``<stop>`` child; persons:
    attribute dicts of ``<person>`` plus ``walk``: a sequence of edge ids (a ``<walk>`` child)
    and optional ``arrivalPos``. Vehicles and persons are sorted by depart time, as SUMO wants.
    """
    root = ET.Element("routes")
    for vt in vtypes:
        ET.SubElement(root, "vType", {k: str(v) for k, v in vt.items()})
    items = [("vehicle", dict(v)) for v in vehicles] + [("person", dict(p)) for p in persons]
    items.sort(key=lambda it: float(it[1].get("depart", 0)))
    for tag, attrs in items:
        if tag == "vehicle":
            edges = attrs.pop("route")
            stop: Optional[dict] = attrs.pop("stop", None)
            el = ET.SubElement(root, "vehicle", {k: str(v) for k, v in attrs.items()})
            ET.SubElement(el, "route", edges=" ".join(edges))
            if stop is not None:
                ET.SubElement(el, "stop", {k: str(v) for k, v in stop.items()})
        else:
            walk = attrs.pop("walk")
            walk_attrs = {"edges": " ".join(walk)}
            if "arrivalPos" in attrs:
                walk_attrs["arrivalPos"] = str(attrs.pop("arrivalPos"))
            el = ET.SubElement(root, "person", {k: str(v) for k, v in attrs.items()})
            ET.SubElement(el, "walk", walk_attrs)
    return _write(root, path)
