"""The runnable scenario: the files and ego of one episode, as the simulation receives them."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from sumo_uasmpc.scenarios.errors import ScenarioError

__all__ = ["Scenario"]


@dataclass(frozen=True)
class Scenario:
    """A runnable scenario.

    name: identifier; net_file: the SUMO network; route_files: background traffic (the ego is
    not in them); ego_route: edge ids the ego drives, in order; ego_depart [s] simulation time
    at which the bridge inserts the ego; time_limit [s]: episode length after ``ego_depart``;
    density_veh_h_lane [veh/h/lane]: the stated background density (on a user network with
    generated traffic, the insertion rate per fringe entry lane: see ``user_scenario``).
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
