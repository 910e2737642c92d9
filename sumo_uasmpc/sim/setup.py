"""Turn a validated ``RunConfig`` into the concrete files and ego route of one episode.

Three sources: a default scenario shipped with the project (``scenario.name``: an entry of
``configs/suites/defaults.yaml``, generated into ``networks/<name>/``; with ``scenario.density``
its traffic is generated again at that density, seeded by ``cfg.seed``), a scenario folder
written by ``sumo-uasmpc generate`` (``scenario.dir``), or any user network (``scenario.net``)
with the ego route computed between two edges and background traffic from route files or
generated at a density. All checks (files exist, edges exist and connect) run here, before SUMO
starts and before anything but the generated traffic in ``work`` is written.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from sumo_uasmpc.config import RunConfig


@dataclass(frozen=True)
class ResolvedScenario:
    """The files and ego route of one episode. ego_depart, time_limit [s]; density:
    [veh/h/lane] for default scenarios and folders, [veh/h] (whole network) for generated
    traffic on a user network (``density_unit`` says which)."""

    name: str
    net_file: Path
    route_files: tuple[Path, ...]
    ego_route: tuple[str, ...]
    ego_depart: float
    time_limit: float
    density: Optional[float]
    density_unit: str

    def sumo_run(self, seed: int, step_length: float):
        from sumo_uasmpc.sumo.bridge import SumoRun

        # SUMO's own warnings (e.g. about the teleport-free moveToXY jumps) would flood the
        # terminal; collisions and teleports are measured by the bridge and the metrics.
        return SumoRun(net_file=self.net_file, route_files=self.route_files, seed=seed,
                       step_length=step_length, extra_args=("--no-warnings",))

    def describe(self) -> dict:
        return {
            "name": self.name,
            "net_file": str(self.net_file),
            "route_files": [str(p) for p in self.route_files],
            "ego_route": list(self.ego_route),
            "ego_depart": self.ego_depart,
            "time_limit": self.time_limit,
            "density": self.density,
            "density_unit": self.density_unit,
        }


def resolve_scenario(cfg: RunConfig, work: Path) -> ResolvedScenario:
    """Resolve ``cfg.scenario``; generated traffic goes to ``work`` (a temporary folder).

    Raises ``ScenarioError``/``ConfigError`` naming the file and field on bad input.
    """
    from sumo_uasmpc import scenarios

    s = cfg.scenario
    if s.net is not None:
        return _user_network(cfg, work)
    folder = Path(s.dir) if s.dir is not None else scenarios.default_scenario_dir(s.name)
    base = scenarios.load_scenario_dir(folder)
    route_files, density = base.route_files, base.density_veh_h_lane
    if s.density is not None:  # the folder's traffic at another density (the config allows it with name only)
        out = Path(work) / f"{base.name}-{s.density:g}.rou.xml"
        try:
            route_files = (scenarios.write_traffic(folder, out, s.density, seed=cfg.seed),)
        except scenarios.ScenarioError as exc:
            raise scenarios.ScenarioError(folder, f"scenario.{exc.field}", exc.message) from None
        density = float(s.density)
    ego_route = scenarios.check_route(base.net_file, tuple(s.ego_route)) if s.ego_route else base.ego_route
    return ResolvedScenario(
        name=base.name,
        net_file=base.net_file,
        route_files=route_files,
        ego_route=ego_route,
        ego_depart=s.ego_depart if s.ego_depart is not None else base.ego_depart,
        time_limit=s.time_limit if s.time_limit is not None else base.time_limit,
        density=density,
        density_unit="veh/h/lane",
    )


def _user_network(cfg: RunConfig, work: Path) -> ResolvedScenario:
    """``scenario.net``: the ego route between two edges (or as given) and the given route files,
    else random traffic at ``scenario.density`` [veh/h] (``user_networks`` defaults)."""
    from sumo_uasmpc.scenarios import ScenarioError
    from sumo_uasmpc.scenarios import user_networks as un

    s = cfg.scenario
    net = Path(s.net)
    route = un.check_route(net, tuple(s.ego_route)) if s.ego_route else un.ego_route_between(net, s.ego_from, s.ego_to)
    for r in s.routes:
        if not Path(r).is_file():
            raise ScenarioError(str(r), "scenario.routes", "route file not found")
    routes = tuple(Path(r) for r in s.routes)
    density = None
    if not routes:
        density = s.density if s.density is not None else un.USER_NET_DENSITY
        out = Path(work) / "traffic.rou.xml"
        un.generate_traffic(net, out, density_veh_h=density, seed=cfg.seed)
        routes = (out,)
    return ResolvedScenario(
        name=net.name.split(".")[0],
        net_file=net,
        route_files=routes,
        ego_route=tuple(route),
        ego_depart=s.ego_depart if s.ego_depart is not None else (un.USER_NET_DEPART if density else 0.0),
        time_limit=s.time_limit if s.time_limit is not None else un.USER_NET_TIME_LIMIT,
        density=density,
        density_unit="veh/h",
    )


def drivable_geometry(lanes: list[tuple[str, np.ndarray, float]], route: np.ndarray,
                      margin: float = 60.0, junctions: Sequence[np.ndarray] = (),
                      walkingareas: Sequence[np.ndarray] = ()):
    """The road surface near the route: the union of the lane polygons (centreline buffered by
    half the lane width, flat caps) of every lane within ``margin`` [m] of the route's bounding
    box, and of the ``junctions``' polygons ((P, 2) [m] outlines, SUMO's node shapes) less the
    ``walkingareas`` (the pedestrians' corners inside them). nuPlan's drivable area holds the
    intersections whole; their internal lanes alone leave out the corners a car swinging wide
    through a tight turn uses (an OSM right turn of 2.4 m radius, which the car's 4 m turning
    circle cannot follow). The 0.3 m tolerance of the metric absorbs the seams."""
    from shapely import LineString, Polygon, box, make_valid, unary_union

    lo, hi = route.min(axis=0) - margin, route.max(axis=0) + margin
    area = box(lo[0], lo[1], hi[0], hi[1])
    polys = []
    for _, shape, width in lanes:
        line = LineString(shape) if len(shape) > 1 else None
        if line is None or not line.intersects(area):
            continue
        polys.append(line.buffer(width / 2.0, cap_style="flat", join_style="round"))

    def near(shapes: Sequence[np.ndarray]) -> list:
        out = [make_valid(Polygon(s)) for s in shapes if len(s) >= 3]
        return [p for p in out if p.intersects(area)]

    nodes = near(junctions)
    if nodes:
        walks = near(walkingareas)
        surface = unary_union(nodes)
        polys.append(surface.difference(unary_union(walks)) if walks else surface)
    return unary_union(polys)


#: [m^2] overlap of another road's lane with the route's lanes, outside every junction, above
#: which the two cross on different levels (a bridge); touching lane ends and round joins
#: between roads that meet stay far below it
LEVEL_OVERLAP_M2 = 1.0


def grade_separated_edges(lane_polys: dict, route_lanes: Sequence[str], junctions: Sequence[np.ndarray],
                          edge_junctions: dict[str, tuple[str, str]]) -> frozenset[str]:
    """Edges that cross the ego's route on another level: one of their lanes overlaps a lane of
    the route by more than ``LEVEL_OVERLAP_M2`` outside every junction polygon (roads that meet
    at grade overlap only inside a junction), and the edge shares no junction with the route
    (so no vehicle on it joins or crosses the route at grade from it). Networks imported
    without elevations (OSM motorways, ramps over them) have such crossings, where SUMO's
    vehicles pass through each other; their vehicles are no neighbours of the ego.

    lane_polys: {lane id: polygon} near the route (``lane_polygons``); route_lanes: the lane
    ids the route uses (internal ones included); junctions: (P, 2) junction outlines [m];
    edge_junctions: {edge: (from junction, to junction)}."""
    from shapely import Polygon, STRtree, make_valid, unary_union

    def edge_of(lane: str) -> str:
        return lane.rsplit("_", 1)[0]

    normal = {lane: p for lane, p in lane_polys.items() if not lane.startswith(":")}
    on_route = set(route_lanes)
    route_edges = {edge_of(lane) for lane in on_route if not lane.startswith(":")}
    route_nodes = {n for e in route_edges for n in edge_junctions.get(e, ())}
    mine = [p for lane, p in normal.items() if lane in on_route]
    others = [(edge_of(lane), p) for lane, p in normal.items()
              if edge_of(lane) not in route_edges and not (set(edge_junctions.get(edge_of(lane), ())) & route_nodes)]
    if not mine or not others:
        return frozenset()
    surface = unary_union(mine)
    nodes = [make_valid(Polygon(j)) for j in junctions if len(j) >= 3]
    node_tree = STRtree(nodes) if nodes else None
    out = set()
    hits = STRtree([p for _, p in others]).query(surface, predicate="intersects")
    for k in sorted(int(i) for i in hits):
        edge, p = others[k]
        if edge in out:
            continue
        overlap = p.intersection(surface)
        if node_tree is not None:
            near = [nodes[k] for k in node_tree.query(overlap)]
            if near:
                overlap = overlap.difference(unary_union(near))
        if overlap.area > LEVEL_OVERLAP_M2:
            out.add(edge)
    return frozenset(out)


def lane_polygons(lanes: list[tuple[str, np.ndarray, float]], route: np.ndarray, margin: float = 60.0) -> dict:
    """{lane id: polygon} of the lanes within ``margin`` [m] of the route's bounding box (the
    centreline buffered by half the lane width, flat caps): what the metrics' "ego in its lane
    / in multiple lanes" rule (nuPlan's at-fault lateral collisions and TTC) looks at."""
    from shapely import LineString, box

    lo, hi = route.min(axis=0) - margin, route.max(axis=0) + margin
    area = box(lo[0], lo[1], hi[0], hi[1])
    out = {}
    for lane, shape, width in lanes:
        if len(shape) < 2:
            continue
        line = LineString(shape)
        if line.intersects(area):
            out[lane] = line.buffer(width / 2.0, cap_style="flat", join_style="round")
    return out
