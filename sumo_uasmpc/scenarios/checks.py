"""The expert check: a scenario folder run with SUMO's own driver as the ego.

``expert_check`` runs the ``sumo`` binary (a subprocess, never libsumo) with the project's
safety options until the end of the ego's time limit, the ego driven by SUMO along its route
(as the closed loop's expert is), and reports whether the ego arrived in time, teleports,
collisions among all agents, insertions, and which agents came near the ego. Tests use it to
show that every scenario of a suite can be finished safely and that it has traffic to meet.
"""

from __future__ import annotations

import math
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

from sumo_uasmpc.scenarios.folders import load_scenario_dir
from sumo_uasmpc.scenarios.xmlfiles import fmt, xml_bytes
from sumo_uasmpc.sumo.runtime import last_error_line, run_tool, safety_arguments, sumo_binary

__all__ = ["MEET_RADIUS", "ExpertCheck", "expert_check"]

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
        ET.SubElement(root, "vType", {"id": "ego_type", "vClass": "passenger", "length": fmt(ego_length),
                                      "width": fmt(ego_width), "maxSpeed": fmt(ego_max_speed),
                                      "speedFactor": "1", "speedDev": "0"})
        veh = ET.SubElement(root, "vehicle", {"id": "ego", "type": "ego_type", "depart": fmt(sc.ego_depart),
                                              "departLane": "best", "departSpeed": "0"})
        ET.SubElement(veh, "route", {"edges": " ".join(sc.ego_route)})
        (d / "ego.rou.xml").write_bytes(xml_bytes(root))
        cmd = [sumo_binary("sumo"), "-n", sc.net_file, "-r", ",".join(str(p) for p in (*sc.route_files, d / "ego.rou.xml")),
               "--end", fmt(sc.end_time), "--seed", str(seed), "--statistic-output", d / "stats.xml",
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
