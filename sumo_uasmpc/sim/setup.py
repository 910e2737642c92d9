"""Turn a validated ``RunConfig`` into the concrete files and ego route of one episode.

Three sources: a default scenario shipped with the project (``scenario.name``; with
``scenario.density`` its traffic is regenerated at that density, seeded by ``cfg.seed``), a
scenario folder written by ``sumo-uasmpc generate`` (``scenario.dir``), or any user network
(``scenario.net``) with the ego route computed between two edges and background traffic from
route files or generated at a density. All checks (files exist, edges exist
and connect) run here, before SUMO starts and before anything is written.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from sumo_uasmpc.config import PROJECT_ROOT, RunConfig

#: [s] ego insertion time on a user network with generated traffic: lets traffic fill in first.
USER_NET_DEPART = 20.0
#: [s] episode length cap on a user network when the config gives none.
USER_NET_TIME_LIMIT = 120.0
#: [veh/h] generated traffic on a user network when neither routes nor density are given.
USER_NET_DENSITY = 600.0


@dataclass(frozen=True)
class ResolvedScenario:
    """The files and ego route of one episode. density: [veh/h/lane] for default scenarios,
    [veh/h] (whole network) for generated traffic on a user network."""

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
    from sumo_uasmpc.scenarios import defaults as sc

    s = cfg.scenario
    if s.dir is not None or s.net is None:
        if s.dir is not None:
            from sumo_uasmpc.scenarios.suite import load_scenario_dir

            base = load_scenario_dir(s.dir)
        else:
            base = sc.default_scenario(s.name, PROJECT_ROOT)
        route_files = tuple(Path(p) for p in base.route_files)
        density = base.density_veh_h_lane
        if s.dir is None and s.density is not None:  # the default scenario's traffic at another density
            out = work / f"{base.name}-{s.density:g}.rou.xml"
            route_files = (sc.write_default_traffic(base.name, out, s.density, seed=cfg.seed),)
            density = float(s.density)
        ego_route = sc.check_route(base.net_file, tuple(s.ego_route)) if s.ego_route else tuple(base.ego_route)
        return ResolvedScenario(
            name=base.name,
            net_file=Path(base.net_file),
            route_files=route_files,
            ego_route=ego_route,
            ego_depart=s.ego_depart if s.ego_depart is not None else base.ego_depart,
            time_limit=s.time_limit if s.time_limit is not None else base.time_limit,
            density=density,
            density_unit="veh/h/lane",
        )

    net = Path(s.net)
    if s.ego_route:
        route = sc.check_route(net, tuple(s.ego_route))
    else:
        route = sc.ego_route_between(net, s.ego_from, s.ego_to)
    for r in s.routes:
        if not Path(r).is_file():
            raise sc.ScenarioError(str(r), "scenario.routes", "route file not found")
    routes = tuple(Path(r) for r in s.routes)
    density = None
    if not routes:
        density = s.density if s.density is not None else USER_NET_DENSITY
        out = work / "traffic.rou.xml"
        sc.generate_traffic(net, out, density_veh_h=density, seed=cfg.seed)
        routes = (out,)
    return ResolvedScenario(
        name=net.name.split(".")[0],
        net_file=net,
        route_files=routes,
        ego_route=tuple(route),
        ego_depart=s.ego_depart if s.ego_depart is not None else (USER_NET_DEPART if density else 0.0),
        time_limit=s.time_limit if s.time_limit is not None else USER_NET_TIME_LIMIT,
        density=density,
        density_unit="veh/h",
    )


def drivable_geometry(lanes: list[tuple[str, np.ndarray, float]], route: np.ndarray,
                      margin: float = 60.0):
    """Union of the lane polygons (centreline buffered by half the lane width, flat caps) of
    every lane within ``margin`` [m] of the route's bounding box. Junction interiors are covered
    by the internal lanes; the 0.3 m tolerance of the metric absorbs the seams."""
    from shapely import LineString, box, unary_union

    lo, hi = route.min(axis=0) - margin, route.max(axis=0) + margin
    area = box(lo[0], lo[1], hi[0], hi[1])
    polys = []
    for _, shape, width in lanes:
        line = LineString(shape) if len(shape) > 1 else None
        if line is None or not line.intersects(area):
            continue
        polys.append(line.buffer(width / 2.0, cap_style="flat", join_style="round"))
    return unary_union(polys)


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
