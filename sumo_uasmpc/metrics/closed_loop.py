"""Closed-loop metrics computed from an episode log, following nuPlan devkit's definitions.

Every public metric takes an :class:`EpisodeLog` and returns a float (or a list/array
where stated); :data:`CLOSED_LOOP_METRICS` looks them up by name and
:func:`compute_closed_loop_metrics` returns all of them plus the closed-loop score.
Definitions, thresholds and every difference from nuPlan are listed in ``docs/metrics.md``.

Frames and units: world frame [m], headings [rad] (0 = east, CCW), positions are footprint
centres, speeds [m/s], times [s]. Intermediate results (arrays, collisions, the TTC series)
are cached on the log, so computing many metrics of one log does the work once; treat the
log's DataFrames as immutable.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Optional

import numpy as np
import pandas as pd
import shapely
from scipy.signal import savgol_filter
from shapely.geometry.base import BaseGeometry

from sumo_uasmpc.metrics.geometry import (
    REAR_AXLE_TO_CENTER_FRACTION,
    bearing_from,
    footprint,
    footprint_corners,
    footprints,
    project_onto_route,
    rear_axle,
)
from sumo_uasmpc.metrics.score import SCORE_MULTIPLIERS, SCORE_WEIGHTS, closed_loop_score
from sumo_uasmpc.types import CLASSES, VRU_CLASSES

__all__ = [
    "EpisodeLog",
    "footprint",
    "ego_progress",
    "making_progress",
    "ttc_series",
    "contact_is_at_fault",
    "direction_window_steps",
    "min_ttc",
    "ttc_within_bound",
    "collision_events",
    "at_fault_collisions",
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "driving_direction_compliance",
    "speed_limit_compliance",
    "comfort_series",
    "comfort_metrics",
    "ego_is_comfortable",
    "mean_abs_jerk",
    "closed_loop_score",
    "compute_closed_loop_metrics",
    "CLOSED_LOOP_METRICS",
    "COMFORT_BOUNDS",
    "SCORE_WEIGHTS",
    "SCORE_MULTIPLIERS",
]

# --- thresholds (nuPlan's closed-loop challenge configuration) -----------------------------
PROGRESS_MIN_DISTANCE_M = 2.0  # [m] floor of ego and expert progress (score_progress_threshold)
MAKING_PROGRESS_MIN_RATIO = 0.2  # ego_is_making_progress threshold on the progress ratio
TTC_STEP_S = 0.1  # [s] constant-velocity projection step
TTC_HORIZON_S = 3.0  # [s] projection horizon (np.arange(0.1, 3.0, 0.1): 0.1 ... 2.9 s)
TTC_LEAST_MIN_S = 0.95  # [s] TTC must stay strictly above this at every step
#: Reported min TTC when no collision is projected at any step (JSON cannot hold inf). Any
#: finite TTC is < TTC_HORIZON_S, so this value only ever means "none within 3 s".
TTC_NO_COLLISION_S = 10.0
EGO_STOPPED_SPEED = 5e-3  # [m/s] TTC: ego at or below this is stopped (no TTC)
EGO_STOPPED_SPEED_COLLISION = 5e-2  # [m/s] collision classification: stopped ego
TRACK_STOPPED_SPEED = 5e-2  # [m/s] is_track_stopped (nuPlan v1.0-v1.2)
AHEAD_ANGLE_DEG = 30.0  # agent "ahead" if its bearing from the ego rear axle is below this (v1.0-v1.2)
BEHIND_ANGLE_DEG = 150.0  # agent "behind" if its bearing is above this
DRIVABLE_TOLERANCE_M = 0.3  # [m] a corner at least this far outside the drivable area fails
DIRECTION_WINDOW_S = 1.0  # [s]
DIRECTION_COMPLIANT_M = 2.0  # [m] backward progress in the window below this -> 1
DIRECTION_VIOLATION_M = 6.0  # [m] below this -> 0.5, else 0
OVERSPEED_SCALE_MPS = 2.23  # [m/s] max_overspeed_value_threshold
#: (min, max) exclusive bounds of the comfort quantities; units m/s^2, m/s^3, rad/s, rad/s^2.
COMFORT_BOUNDS: dict[str, tuple[float, float]] = {
    "lon_acceleration": (-4.05, 2.40),
    "lat_acceleration": (-4.89, 4.89),
    "jerk": (-8.37, 8.37),
    "lon_jerk": (-4.13, 4.13),
    "yaw_rate": (-0.95, 0.95),
    "yaw_acceleration": (-1.93, 1.93),
}
# nuPlan's collision score: max(0, 1 - n / (allowed + 1)) per category.
_ALLOWED_COLLISIONS = {"vru": 0, "vehicle": 0, "object": 1}

EGO_COLUMNS = ("t", "x", "y", "heading", "speed", "length", "width", "speed_limit", "lane_id")
#: Columns of the ego vehicle's own state (``sim.vehicle``): with them, comfort is computed from
#: the same quantities as in nuPlan's closed loop (the kinematic bicycle's rear-axle state).
VEHICLE_COLUMNS = ("accel", "yaw_rate", "yaw_accel")
#: Comfort inputs: 'nuplan' (the vehicle's rear-axle state, as nuPlan's closed loop; needs
#: VEHICLE_COLUMNS) or 'derived' (derivatives of the logged centre speed and heading, with a
#: centripetal lateral acceleration: stricter, and usable for any trajectory).
COMFORT_SOURCES = ("nuplan", "derived")
AGENT_COLUMNS = ("t", "agent_id", "x", "y", "heading", "speed", "vx", "vy", "length", "width", "vclass")
EXPERT_COLUMNS = ("t", "x", "y", "heading", "speed")


def _require_columns(name: str, df: pd.DataFrame, columns: tuple[str, ...]) -> None:
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise ValueError(f"EpisodeLog.{name}: missing column(s) {missing}")


@dataclass(frozen=True, eq=False)
class EpisodeLog:
    """Everything the closed-loop metrics need from one episode (world frame).

    ego: one row per simulation step, time-ordered, columns ``t`` [s], ``x``, ``y`` [m]
      (footprint centre), ``heading`` [rad], ``speed`` [m/s] (signed along the heading),
      ``length``, ``width`` [m], ``speed_limit`` [m/s] of the current lane, ``lane_id``
      (SUMO lane id, ``''`` when off-lane; ids starting with ``':'`` are junction lanes).
    agents: one row per (step, agent): ``t``, ``agent_id``, ``x``, ``y``, ``heading``,
      ``speed``, ``vx``, ``vy`` [m/s], ``length``, ``width``, ``vclass`` (one of CLASSES).
      Rows whose ``t`` matches no ego step (within dt/2) are ignored. May be empty.
    expert: the expert's ego trajectory (SUMO's driver, same scenario, seed and route):
      ``t``, ``x``, ``y``, ``heading``, ``speed``.
    route: (M, 2) [m] the ego route centreline.
    drivable: union of the lane polygons (lane shapes buffered by half their width).
    dt: [s] simulation step. sumo_collisions: SUMO's own count of collisions involving the
    ego (a cross-check, not used by any metric).
    lanes: optional {lane_id: polygon}. With it the at-fault and TTC rules can tell when
      the ego straddles two lanes of one edge (nuPlan's "in multiple lanes"); without it
      only ``lane_id == ''`` (off-lane) counts as "not in its lane".
    comfort: 'nuplan' (default when the ego log has the vehicle columns ``accel`` [m/s^2],
      ``yaw_rate`` [rad/s], ``yaw_accel`` [rad/s^2]) or 'derived' (see ``COMFORT_SOURCES``).
    rear_axle_to_center: [m] of the ego; None places it at nuPlan's fraction of the length.
    """

    ego: pd.DataFrame
    agents: pd.DataFrame
    expert: pd.DataFrame
    route: np.ndarray
    drivable: BaseGeometry
    dt: float = 0.1
    sumo_collisions: int = 0
    lanes: Optional[Mapping[str, BaseGeometry]] = None
    comfort: Optional[str] = None
    rear_axle_to_center: Optional[float] = None

    def __post_init__(self) -> None:
        has_vehicle = all(c in self.ego.columns for c in VEHICLE_COLUMNS)
        if self.comfort is None:
            object.__setattr__(self, "comfort", "nuplan" if has_vehicle else "derived")
        if self.comfort not in COMFORT_SOURCES:
            raise ValueError(f"EpisodeLog.comfort must be one of {COMFORT_SOURCES}, got {self.comfort!r}")
        if self.comfort == "nuplan" and not has_vehicle:
            raise ValueError(f"EpisodeLog.comfort='nuplan' needs the ego columns {VEHICLE_COLUMNS}")
        _require_columns("ego", self.ego, EGO_COLUMNS)
        _require_columns("expert", self.expert, EXPERT_COLUMNS)
        if len(self.agents):
            _require_columns("agents", self.agents, AGENT_COLUMNS)
            bad = set(self.agents["vclass"]) - set(CLASSES)
            if bad:
                raise ValueError(f"EpisodeLog.agents.vclass: unknown class(es) {sorted(bad)}; expected {CLASSES}")
        if len(self.ego) < 1:
            raise ValueError("EpisodeLog.ego: needs at least one step")
        if len(self.expert) < 1:
            raise ValueError("EpisodeLog.expert: needs at least one step")
        t = self.ego["t"].to_numpy(dtype=float)
        if np.any(np.diff(t) <= 0):
            raise ValueError("EpisodeLog.ego.t: must be strictly increasing")
        route = np.asarray(self.route, dtype=float)
        if route.ndim != 2 or route.shape[1] != 2:
            raise ValueError(f"EpisodeLog.route: expected shape (M, 2), got {route.shape}")
        object.__setattr__(self, "route", route)
        if not self.dt > 0:
            raise ValueError(f"EpisodeLog.dt must be > 0, got {self.dt}")
        if not isinstance(self.drivable, BaseGeometry) or self.drivable.is_empty:
            raise ValueError("EpisodeLog.drivable: needs a non-empty shapely geometry")
        for name in ("x", "y", "heading", "speed", "length", "width"):
            if not np.all(np.isfinite(self.ego[name].to_numpy(dtype=float))):
                raise ValueError(f"EpisodeLog.ego.{name}: contains non-finite values")

    # Cached intermediates (cached_property writes the instance __dict__, so it works on a
    # frozen dataclass); each is computed at most once per log.
    @cached_property
    def _ego(self) -> "_EgoArrays":
        return _EgoArrays.build(self.ego, self.rear_axle_to_center)

    @cached_property
    def _agents(self) -> "_AgentArrays":
        return _AgentArrays.build(self.agents, self._ego.t, self.dt)

    @cached_property
    def _in_lane(self) -> np.ndarray:
        return _ego_in_common_or_connected_lanes(self._ego, self.lanes)

    @cached_property
    def _collisions(self) -> list[dict[str, Any]]:
        return _find_collisions(self._ego, self._agents, self._in_lane)

    @cached_property
    def _ttc(self) -> np.ndarray:
        return _ttc_series(self._ego, self._agents, self._in_lane, self._collisions)

    @cached_property
    def _route_s(self) -> np.ndarray:
        """(N,) [m] arc length of the ego centre along the route."""
        return project_onto_route(np.stack([self._ego.x, self._ego.y], axis=-1), self.route)

    @cached_property
    def _comfort(self) -> dict[str, np.ndarray]:
        if self.comfort == "nuplan":
            vehicle = {c: self.ego[c].to_numpy(dtype=float) for c in VEHICLE_COLUMNS}
            return _comfort_series_nuplan(self._ego, vehicle)
        return _comfort_series(self._ego)


# --- arrays ------------------------------------------------------------------------------


@dataclass(frozen=True)
class _EgoArrays:
    """Ego columns as arrays, N = number of steps; polys (N,) footprints; corners (N, 4, 2)."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    length: np.ndarray
    width: np.ndarray
    speed_limit: np.ndarray
    lane_id: np.ndarray  # (N,) str
    corners: np.ndarray
    polys: np.ndarray
    rear: np.ndarray  # (N, 2) rear-axle positions
    rear_offset: np.ndarray  # (N,) [m] rear axle behind the centre

    @staticmethod
    def build(df: pd.DataFrame, rear_axle_to_center: Optional[float] = None) -> "_EgoArrays":
        col = {c: df[c].to_numpy(dtype=float) for c in EGO_COLUMNS if c != "lane_id"}
        lane = df["lane_id"].fillna("").astype(str).to_numpy()
        corners = footprint_corners(col["x"], col["y"], col["heading"], col["length"], col["width"])
        return _EgoArrays(
            t=col["t"], x=col["x"], y=col["y"], heading=col["heading"], speed=col["speed"],
            length=col["length"], width=col["width"], speed_limit=col["speed_limit"], lane_id=lane,
            corners=corners, polys=shapely.polygons(corners),
            rear=rear_axle(col["x"], col["y"], col["heading"], col["length"], rear_axle_to_center),
            rear_offset=(np.full(len(col["x"]), float(rear_axle_to_center)) if rear_axle_to_center is not None
                         else REAR_AXLE_TO_CENTER_FRACTION * col["length"]),
        )


@dataclass(frozen=True)
class _AgentArrays:
    """Agent rows matched to ego steps and sorted by step; R rows.

    step (R,) ego step index; starts (N + 1,) so that rows of step n are
    ``starts[n]:starts[n+1]``; speed (R,) = |(vx, vy)| [m/s] as nuPlan's velocity magnitude.
    """

    step: np.ndarray
    starts: np.ndarray
    agent_id: np.ndarray
    vclass: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    length: np.ndarray
    width: np.ndarray
    polys: np.ndarray

    @staticmethod
    def build(df: pd.DataFrame, ego_t: np.ndarray, dt: float) -> "_AgentArrays":
        n = len(ego_t)
        if len(df) == 0:
            e = np.empty(0)
            return _AgentArrays(np.empty(0, int), np.zeros(n + 1, int), e.astype(object), e.astype(object),
                                e, e, e, e, e, e, e.astype(object))
        t = df["t"].to_numpy(dtype=float)
        # Nearest ego step by time; rows farther than dt/2 from every step are dropped.
        idx = np.clip(np.searchsorted(ego_t, t), 1, max(n - 1, 1)) if n > 1 else np.zeros(len(t), int)
        if n > 1:
            left = ego_t[idx - 1]
            idx = np.where(np.abs(t - left) <= np.abs(ego_t[idx] - t), idx - 1, idx)
        ok = np.abs(ego_t[idx] - t) <= 0.5 * dt + 1e-9
        order = np.argsort(idx[ok], kind="stable")
        sel = np.flatnonzero(ok)[order]
        step = idx[sel]
        get = lambda c: df[c].to_numpy(dtype=float)[sel]  # noqa: E731
        x, y, h, ln, wd = get("x"), get("y"), get("heading"), get("length"), get("width")
        return _AgentArrays(
            step=step,
            starts=np.searchsorted(step, np.arange(n + 1)),
            agent_id=df["agent_id"].astype(str).to_numpy()[sel],
            vclass=df["vclass"].astype(str).to_numpy()[sel],
            x=x, y=y, heading=h, speed=np.hypot(get("vx"), get("vy")), length=ln, width=wd,
            polys=footprints(x, y, h, ln, wd),
        )


def _edge_of(lane_id: str) -> str:
    """SUMO lane ids are ``<edge>_<index>``."""
    return lane_id.rsplit("_", 1)[0]


def _ego_in_common_or_connected_lanes(ego: _EgoArrays, lanes: Optional[Mapping[str, BaseGeometry]]) -> np.ndarray:
    """(N,) bool: nuPlan's "ego corners are in common or connected lanes" per step.

    False when the ego is off-lane (``lane_id == ''``). With lane polygons, also False when
    a corner is on no lane, or when the corners share no lane and touch two lanes of the
    same SUMO edge (straddling a lane boundary); corners on consecutive lanes (different
    edges, e.g. an edge lane and the junction lane after it) count as connected.
    """
    on_lane = ego.lane_id != ""
    if lanes is None or len(lanes) == 0:
        return on_lane
    ids = list(lanes)
    tree = shapely.STRtree([lanes[i] for i in ids])
    pts = shapely.points(ego.corners.reshape(-1, 2))
    pt_idx, lane_idx = tree.query(pts, predicate="intersects")
    corner_sets: list[set[str]] = [set() for _ in range(len(pts))]
    for p, l in zip(pt_idx, lane_idx):
        corner_sets[p].add(ids[l])
    out = on_lane.copy()
    for n in np.flatnonzero(on_lane):
        sets = corner_sets[4 * n: 4 * n + 4]
        if any(not s for s in sets):
            out[n] = False
        elif not set.intersection(*sets):
            union = set.union(*sets)
            edges = [_edge_of(i) for i in union]
            out[n] = len(edges) == len(set(edges))  # two lanes of one edge -> straddling
    return out


# --- progress ----------------------------------------------------------------------------


def _has_route(log: EpisodeLog) -> bool:
    r = log.route
    return len(r) >= 2 and bool(np.any(np.linalg.norm(np.diff(r, axis=0), axis=1) > 1e-9))


def route_progress(log: EpisodeLog) -> tuple[float, float]:
    """(ego, expert) progress [m] along the route: final minus initial arc length of each
    trajectory's projection onto ``log.route`` (see ``geometry.project_onto_route``)."""
    ego_s = log._route_s
    exp_s = project_onto_route(log.expert[["x", "y"]].to_numpy(float), log.route)
    return float(ego_s[-1] - ego_s[0]), float(exp_s[-1] - exp_s[0])


def ego_progress(log: EpisodeLog) -> float:
    """nuPlan ego_progress_along_expert_route ratio in [0, 1].

    min(1, max(ego, 2 m) / max(expert, 2 m)) with progress along the route; 0 if the ego
    went more than 2 m backwards overall (nuPlan's rule); 1 if there is no route.
    """
    if not _has_route(log):
        return 1.0
    ego, expert = route_progress(log)
    if ego < -PROGRESS_MIN_DISTANCE_M:
        return 0.0
    return min(1.0, max(ego, PROGRESS_MIN_DISTANCE_M) / max(expert, PROGRESS_MIN_DISTANCE_M))


def making_progress(log: EpisodeLog) -> float:
    """1.0 iff the ego progress ratio is at least 0.2 (nuPlan ego_is_making_progress)."""
    return float(ego_progress(log) >= MAKING_PROGRESS_MIN_RATIO)


# --- collisions --------------------------------------------------------------------------


def _collision_type(ego: _EgoArrays, n: int, ag: _AgentArrays, r: int) -> str:
    """nuPlan's classification of a new collision between the ego at step n and agent row r."""
    if abs(ego.speed[n]) <= EGO_STOPPED_SPEED_COLLISION:
        return "stopped_ego"
    if ag.speed[r] <= TRACK_STOPPED_SPEED:
        return "stopped_track"
    bearing = bearing_from(ego.rear[n], ego.heading[n], np.array([ag.x[r], ag.y[r]]))
    if bearing > math.radians(BEHIND_ANGLE_DEG):
        return "active_rear"
    bumper = shapely.linestrings(ego.corners[n, [0, 3]])  # front-left to front-right
    if shapely.intersects(bumper, ag.polys[r]):
        return "active_front"
    return "active_lateral"


def _find_collisions(ego: _EgoArrays, ag: _AgentArrays, in_lane: np.ndarray) -> list[dict[str, Any]]:
    """Every new ego-agent collision (each agent counted once, at its first overlap)."""
    if len(ag.step) == 0:
        return []
    # Cheap centre-distance prefilter, then exact oriented-footprint intersection.
    reach = 0.5 * (np.hypot(ego.length, ego.width)[ag.step] + np.hypot(ag.length, ag.width))
    near = np.hypot(ag.x - ego.x[ag.step], ag.y - ego.y[ag.step]) <= reach + 1e-9
    hit = np.zeros(len(ag.step), bool)
    rows = np.flatnonzero(near)
    hit[rows] = shapely.intersects(ego.polys[ag.step[rows]], ag.polys[rows])
    events: list[dict[str, Any]] = []
    seen: set[str] = set()
    for r in np.flatnonzero(hit):  # rows are sorted by step
        aid = ag.agent_id[r]
        if aid in seen:
            continue
        seen.add(aid)
        n = int(ag.step[r])
        ctype = _collision_type(ego, n, ag, r)
        at_fault = ctype in ("active_front", "stopped_track") or (ctype == "active_lateral" and not in_lane[n])
        ve, va = abs(ego.speed[n]), ag.speed[r]
        # nuPlan's ego delta-v with equal masses: 0.5 * |v_ego - v_agent| by the cosine rule.
        dv = 0.5 * math.sqrt(max(0.0, ve**2 + va**2 - 2 * ve * va * math.cos(ego.heading[n] - ag.heading[r])))
        events.append({
            "t": float(ego.t[n]), "step": n, "agent_id": aid, "vclass": ag.vclass[r],
            "type": ctype, "at_fault": bool(at_fault), "ego_delta_v": dv,
            "ego_in_lane": bool(in_lane[n]),
        })
    return events


def contact_is_at_fault(ego, lane_id: str, agent) -> bool:
    """Whether a contact seen now (``sumo_uasmpc.types`` EgoState and AgentState, the ego's
    lane id) is at fault by the same rules as :func:`at_fault_collisions` (without lane
    polygons: only an off-lane ego counts as "not in its lane"). Used by the loop's optional
    end-on-collision mode."""
    e = pd.DataFrame([{"t": 0.0, "x": ego.position[0], "y": ego.position[1], "heading": ego.heading,
                       "speed": ego.speed, "length": ego.length, "width": ego.width,
                       "speed_limit": np.inf, "lane_id": lane_id}])
    a = pd.DataFrame([{"t": 0.0, "agent_id": agent.agent_id, "x": agent.position[0], "y": agent.position[1],
                       "heading": agent.heading, "speed": agent.speed, "vx": agent.velocity[0],
                       "vy": agent.velocity[1], "length": agent.length, "width": agent.width,
                       "vclass": agent.vclass}])
    ego_arr = _EgoArrays.build(e)
    ag = _AgentArrays.build(a, ego_arr.t, 0.1)
    events = _find_collisions(ego_arr, ag, np.array([lane_id != ""]))
    return any(ev["at_fault"] for ev in events)


def collision_events(log: EpisodeLog) -> list[dict[str, Any]]:
    """All ego collisions, one per agent (its first overlap), as dicts.

    Keys: ``t`` [s], ``step``, ``agent_id``, ``vclass``, ``type`` (``stopped_ego``,
    ``stopped_track``, ``active_front``, ``active_rear``, ``active_lateral``), ``at_fault``,
    ``ego_delta_v`` [m/s] (nuPlan's collision energy), ``ego_in_lane``.
    """
    return [dict(e) for e in log._collisions]


def at_fault_collisions(log: EpisodeLog) -> list[dict[str, Any]]:
    """The at-fault subset of :func:`collision_events`: front collisions, collisions with a
    stopped agent, and lateral collisions while the ego is off its lane or between lanes."""
    return [e for e in collision_events(log) if e["at_fault"]]


def collision_multiplier(n_vru: int, n_vehicle: int, n_object: int = 0) -> float:
    """nuPlan's no_ego_at_fault_collisions score from at-fault collision counts.

    prod over categories of max(0, 1 - n / (allowed + 1)), allowed = 0 for VRUs and
    vehicles (any one gives 0) and 1 for static objects (one gives 0.5, two give 0).
    """
    counts = {"vru": n_vru, "vehicle": n_vehicle, "object": n_object}
    if sum(counts.values()) == 0:
        return 1.0
    out = 1.0
    for k, n in counts.items():
        out *= max(0.0, 1.0 - n / (_ALLOWED_COLLISIONS[k] + 1))
    return out


def no_at_fault_collisions(log: EpisodeLog) -> float:
    """The no-at-fault-collisions multiplier: 1, or 0 after any at-fault collision with a
    vehicle or VRU (``types.VRU_CLASSES``). Static objects are not logged, so the 0.5
    branch of :func:`collision_multiplier` is never reached from a log."""
    ev = at_fault_collisions(log)
    n_vru = sum(e["vclass"] in VRU_CLASSES for e in ev)
    return collision_multiplier(n_vru, len(ev) - n_vru, 0)


# --- time to collision -------------------------------------------------------------------


def _ttc_series(ego: _EgoArrays, ag: _AgentArrays, in_lane: np.ndarray,
                collisions: list[dict[str, Any]]) -> np.ndarray:
    n_steps = len(ego.t)
    ttc = np.full(n_steps, np.inf)
    times = np.arange(TTC_STEP_S, TTC_HORIZON_S, TTC_STEP_S)  # exactly nuPlan's grid
    at_fault_steps = {e["step"] for e in collisions if e["at_fault"]}
    first_hit = {e["agent_id"]: e["step"] for e in collisions}
    # A collided agent is excluded from its first collision step on (nuPlan).
    hit_step = np.array([first_hit.get(a, n_steps) for a in ag.agent_id], dtype=int)
    in_junction = np.char.startswith(ego.lane_id.astype(str), ":")
    lateral_ok = ~in_lane | in_junction
    half_diag_ego = 0.5 * np.hypot(ego.length, ego.width)
    half_diag_ag = 0.5 * np.hypot(ag.length, ag.width)
    ahead, behind = math.radians(AHEAD_ANGLE_DEG), math.radians(BEHIND_ANGLE_DEG)
    for n in range(n_steps):
        if n in at_fault_steps:
            ttc[n] = 0.0
            continue
        v = ego.speed[n]
        lo, hi = ag.starts[n], ag.starts[n + 1]
        if abs(v) <= EGO_STOPPED_SPEED or hi == lo:
            continue
        r = np.arange(lo, hi)
        r = r[hit_step[r] > n]
        if len(r) == 0:
            continue
        bearing = bearing_from(ego.rear[n], ego.heading[n], np.stack([ag.x[r], ag.y[r]], axis=-1))
        rel = (bearing < ahead) | (lateral_ok[n] & (bearing <= behind))
        # Agents that cannot reach the ego within the horizon even head-on are skipped.
        dist = np.hypot(ag.x[r] - ego.x[n], ag.y[r] - ego.y[n])
        rel &= dist <= (abs(v) + ag.speed[r]) * times[-1] + half_diag_ego[n] + half_diag_ag[r] + 1e-6
        r = r[rel]
        if len(r) == 0:
            continue
        # Constant velocity along the current heading for ego and agents (nuPlan).
        ch, sh = math.cos(ego.heading[n]), math.sin(ego.heading[n])
        ego_polys = footprints(ego.x[n] + ch * v * times, ego.y[n] + sh * v * times,
                               ego.heading[n], ego.length[n], ego.width[n])  # (K,)
        ax = ag.x[r] + np.cos(ag.heading[r]) * ag.speed[r] * times[:, None]  # (K, A)
        ay = ag.y[r] + np.sin(ag.heading[r]) * ag.speed[r] * times[:, None]
        ag_polys = footprints(ax, ay, ag.heading[r], ag.length[r], ag.width[r])
        hits = shapely.intersects(ego_polys[:, None], ag_polys).any(axis=1)
        if hits.any():
            ttc[n] = float(times[np.argmax(hits)])
    return ttc


def ttc_series(log: EpisodeLog) -> np.ndarray:
    """(N,) per-step minimum time to collision [s], nuPlan's time_to_collision rules.

    Ego and agent footprints are moved at constant speed along their current headings on
    the grid 0.1, 0.2, ..., 2.9 s; the TTC is the first grid time at which the ego overlaps
    any relevant agent, inf when none does. Relevant: not yet collided with, and ahead of
    the ego (bearing from its rear axle < 30 deg) or, when the ego is not in its lane or is
    in a junction (``lane_id`` starting with ':'), anywhere but behind (bearing <= 150 deg).
    inf while the ego is stopped (|speed| <= 5e-3 m/s); 0 at the step of an at-fault
    collision.
    """
    return log._ttc.copy()


def min_ttc(log: EpisodeLog) -> float:
    """Minimum of :func:`ttc_series` over the episode [s]; inf when no collision is projected."""
    return float(np.min(log._ttc))


def min_ttc_s(log: EpisodeLog) -> float:
    """:func:`min_ttc` with inf replaced by ``TTC_NO_COLLISION_S`` (10 s) for tables/JSON."""
    v = min_ttc(log)
    return TTC_NO_COLLISION_S if not np.isfinite(v) else v


def ttc_within_bound(log: EpisodeLog) -> float:
    """1.0 iff the TTC is strictly greater than 0.95 s at every step (inf passes)."""
    return float(np.all(log._ttc > TTC_LEAST_MIN_S))


# --- map compliance ----------------------------------------------------------------------


def drivable_area_compliance(log: EpisodeLog) -> float:
    """1.0 unless some ego footprint corner is at least 0.3 m outside ``log.drivable``."""
    pts = shapely.points(log._ego.corners.reshape(-1, 2))
    return float(np.all(shapely.distance(log.drivable, pts) < DRIVABLE_TOLERANCE_M))


def direction_progress_over_window(log: EpisodeLog) -> np.ndarray:
    """(N,) progress [m] along the route summed over the trailing 1 s window at each step.

    Per-step progress is the change of the route arc length, counted only while the ego
    stays on the same (non-empty) lane as at the previous step: off-lane there is no
    driving direction, and nuPlan resets the measurement on entering a new lane. The
    window holds ``direction_window_steps`` + 1 per-step values, as in nuPlan.
    """
    ego = log._ego
    n = len(ego.t)
    if n < 2 or not _has_route(log):
        return np.zeros(n)
    s = log._route_s
    same_lane = (ego.lane_id[1:] == ego.lane_id[:-1]) & (ego.lane_id[1:] != "")
    ds = np.concatenate([[0.0], np.where(same_lane, np.diff(s), 0.0)])
    h = direction_window_steps(ego.t)
    c = np.concatenate([[0.0], np.cumsum(ds)])
    i = np.arange(n)
    return c[i + 1] - c[np.maximum(0, i - h)]


def direction_window_steps(t: np.ndarray) -> int:
    """nuPlan's window length in steps: ``int(1e6 / mean step in integer microseconds)``
    (10 at 0.1 s; the window then sums 11 per-step values). Computing it in float seconds
    instead gives ``int(1.0 / 0.10000000000000002) = 9`` for SUMO's rounded times."""
    us = np.round(np.asarray(t, dtype=float) * 1e6).astype(np.int64)
    return int(1e6 / float(np.mean(np.diff(us)))) if len(us) > 1 else 0


def driving_direction_compliance(log: EpisodeLog) -> float:
    """1.0 if the largest backward progress over any 1 s window is < 2 m, 0.5 if < 6 m, else 0."""
    back = max(0.0, -float(np.min(direction_progress_over_window(log))))
    if back < DIRECTION_COMPLIANT_M:
        return 1.0
    return 0.5 if back < DIRECTION_VIOLATION_M else 0.0


def speed_limit_compliance(log: EpisodeLog) -> float:
    """max(0, 1 - sum(overspeed) * mean dt / (2.23 m/s * duration)); 1 without overspeed.

    overspeed = max(0, |speed| - speed_limit) at steps on a lane (``lane_id != ''``) with a
    finite positive limit; duration = last minus first ego time.
    """
    ego = log._ego
    lim = ego.speed_limit
    valid = (ego.lane_id != "") & np.isfinite(lim) & (lim > 0)
    over = np.where(valid, np.maximum(0.0, np.abs(ego.speed) - np.where(valid, lim, 0.0)), 0.0)
    if not np.any(over > 0):
        return 1.0
    duration = ego.t[-1] - ego.t[0]
    if duration <= 0:
        return 1.0
    loss = over.sum() * np.mean(np.diff(ego.t)) / (OVERSPEED_SCALE_MPS * duration)
    return float(max(0.0, 1.0 - loss))


# --- comfort -----------------------------------------------------------------------------


def _savgol(y: np.ndarray, window: int, poly: int, deriv: int, delta: float) -> np.ndarray:
    """Savitzky-Golay filter/derivative with nuPlan's window capping (min(window, len))."""
    w = min(window, len(y))
    if w <= poly:  # too few samples to fit the polynomial: no estimate, report zeros
        return np.zeros_like(y)
    return savgol_filter(y, window_length=w, polyorder=poly, deriv=deriv, delta=delta)


def _comfort_series(ego: _EgoArrays) -> dict[str, np.ndarray]:
    dt = float(np.mean(np.diff(ego.t))) if len(ego.t) > 1 else 1.0
    v = ego.speed
    yaw = np.unwrap(ego.heading)
    # nuPlan logs accelerations as ego states; we derive them from the logged speed and
    # heading with nuPlan's approximate_derivatives (window 5, order 2).
    yaw_rate = _savgol(yaw, 5, 2, 1, dt)
    a_lon_raw = _savgol(v, 5, 2, 1, dt)
    a_lat_raw = v * yaw_rate  # centripetal acceleration of the centre
    # extract_ego_acceleration: smoothing with window 8, order 2.
    a_lon = _savgol(a_lon_raw, 8, 2, 0, dt)
    a_lat = _savgol(a_lat_raw, 8, 2, 0, dt)
    a_mag = _savgol(np.hypot(a_lon_raw, a_lat_raw), 8, 2, 0, dt)
    return {
        "lon_acceleration": a_lon,
        "lat_acceleration": a_lat,
        # extract_ego_jerk: derivative of the smoothed acceleration, window 15, order 2.
        "jerk": _savgol(a_mag, 15, 2, 1, dt),
        "lon_jerk": _savgol(a_lon, 15, 2, 1, dt),
        "yaw_rate": yaw_rate,
        # ego_yaw_acceleration: second derivative of the heading, window 5, order 3.
        "yaw_acceleration": _savgol(yaw, 5, 3, 2, dt),
    }


def _comfort_series_nuplan(ego: _EgoArrays, vehicle: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Comfort from the vehicle's rear-axle state, as nuPlan's closed loop computes it: the
    kinematic bicycle's state gives the rear-axle acceleration (a, 0) and the angular velocity
    and acceleration; nuPlan shifts it to the centre with ``get_acceleration_shifted``
    (displacement (d, 0): a_x = a + d (omega^2 + omega_dot), a_y = 0), smooths it (window 8,
    order 2), and takes the jerk of the acceleration magnitude |a| and of a_x (window 15).
    Yaw rate and yaw acceleration come from the logged headings, as for ``derived``."""
    dt = float(np.mean(np.diff(ego.t))) if len(ego.t) > 1 else 1.0
    yaw = np.unwrap(ego.heading)
    a = vehicle["accel"]
    a_x = a + ego.rear_offset * (vehicle["yaw_rate"] ** 2 + vehicle["yaw_accel"])
    a_lon = _savgol(a_x, 8, 2, 0, dt)
    a_mag = _savgol(np.abs(a), 8, 2, 0, dt)
    return {
        "lon_acceleration": a_lon,
        "lat_acceleration": np.zeros_like(a_lon),
        "jerk": _savgol(a_mag, 15, 2, 1, dt),
        "lon_jerk": _savgol(a_lon, 15, 2, 1, dt),
        "yaw_rate": _savgol(yaw, 5, 2, 1, dt),
        "yaw_acceleration": _savgol(yaw, 5, 3, 2, dt),
    }


def comfort_series(log: EpisodeLog) -> dict[str, np.ndarray]:
    """Per-step comfort quantities, each (N,): ``lon_acceleration``, ``lat_acceleration``
    [m/s^2], ``jerk`` (of the acceleration magnitude), ``lon_jerk`` [m/s^3], ``yaw_rate``
    [rad/s], ``yaw_acceleration`` [rad/s^2]. See ``docs/metrics.md`` for the filters."""
    return {k: a.copy() for k, a in log._comfort.items()}


def comfort_metrics(log: EpisodeLog) -> dict[str, float]:
    """For each comfort quantity q: ``min_q``, ``max_q`` and ``q_within_bounds`` (1.0 iff
    every value lies strictly inside ``COMFORT_BOUNDS[q]``, nuPlan's within-bound rule)."""
    out: dict[str, float] = {}
    for k, a in log._comfort.items():
        lo, hi = COMFORT_BOUNDS[k]
        out[f"min_{k}"] = float(np.min(a))
        out[f"max_{k}"] = float(np.max(a))
        out[f"{k}_within_bounds"] = float(np.all((a > lo) & (a < hi)))
    return out


def ego_is_comfortable(log: EpisodeLog) -> float:
    """1.0 iff all six comfort quantities stay within their bounds (nuPlan ego_is_comfortable)."""
    m = comfort_metrics(log)
    return float(all(m[f"{k}_within_bounds"] == 1.0 for k in COMFORT_BOUNDS))


def mean_abs_jerk(log: EpisodeLog) -> float:
    """Mean absolute jerk [m/s^3] of the acceleration magnitude (the paper's Jerk row)."""
    return float(np.mean(np.abs(log._comfort["jerk"])))


# --- aggregate ---------------------------------------------------------------------------


def _score(log: EpisodeLog) -> float:
    return closed_loop_score({k: CLOSED_LOOP_METRICS[k](log) for k in (*SCORE_MULTIPLIERS, *SCORE_WEIGHTS)})


#: Metrics by name: each maps an EpisodeLog to a float.
CLOSED_LOOP_METRICS: dict[str, Callable[[EpisodeLog], float]] = {
    "ego_progress": ego_progress,
    "making_progress": making_progress,
    "no_at_fault_collisions": no_at_fault_collisions,
    "at_fault_collisions": lambda log: float(len(at_fault_collisions(log))),
    "collisions": lambda log: float(len(log._collisions)),
    "drivable_area_compliance": drivable_area_compliance,
    "driving_direction_compliance": driving_direction_compliance,
    "speed_limit_compliance": speed_limit_compliance,
    "ego_is_comfortable": ego_is_comfortable,
    "ttc_within_bound": ttc_within_bound,
    "min_ttc_s": min_ttc_s,
    "mean_abs_jerk": mean_abs_jerk,
    "sumo_collisions": lambda log: float(log.sumo_collisions),
    "closed_loop_score": _score,
}


def compute_closed_loop_metrics(log: EpisodeLog) -> dict[str, float]:
    """Every metric of :data:`CLOSED_LOOP_METRICS` plus diagnostics, all finite floats.

    Diagnostics: ``ego_progress_m`` and ``expert_progress_m`` [m] along the route,
    ``max_backward_progress_m`` [m] over a 1 s window, and :func:`comfort_metrics`.
    ``min_ttc_s`` reports inf as ``TTC_NO_COLLISION_S`` (10 s).
    """
    out = {name: float(fn(log)) for name, fn in CLOSED_LOOP_METRICS.items()}
    if _has_route(log):
        out["ego_progress_m"], out["expert_progress_m"] = route_progress(log)
    else:
        out["ego_progress_m"] = out["expert_progress_m"] = 0.0
    out["max_backward_progress_m"] = max(0.0, -float(np.min(direction_progress_over_window(log))))
    out.update(comfort_metrics(log))
    return out
