"""The rules of the road: everything the closed loop adds to the paper's planner, in one place.

UA-SMPC itself only tracks a reference and avoids the predicted agents (paper, section III).
What a driver also does lives here, as inputs to the reference or to the planner's agent list,
never as changes to the optimisation problem (numpy only, no SUMO):

* **traffic lights** (``signal_stop``): on red (and red-yellow) stop the front bumper
  ``STOP_LINE_MARGIN`` before the stop line; on yellow stop if the line can still be reached at
  the reference's comfortable deceleration (``COMFORT_DECEL``), else go on;
* **leaders** (``leader_stop_point``): an agent ahead in the ego's lane moving its way sets a
  Gipps-style safe stop point behind it;
* **followers** (``followers``, ``is_follower``) are not given to the planner as obstacles;
* **past the route's end** (``past_route_end``): an agent that is, and is predicted to stay,
  entirely beyond the end of the ego's route is not given to the planner either: the episode
  ends on arrival there, so the straight run-out that keeps the reference defined past the end
  is never driven, and traffic crossing it (a route that ends at a junction) is no obstacle;
* **junction gate** (``JunctionGate``): where the ego must give way (a minor road, a
  permissive green, a roundabout entry: ``LinkAhead.must_yield``), it enters the
  junction only when the planner's plan into it is *clear*: solved without violation or
  fallback, reaching ``ENTER_DEPTH`` past the stop line, and not slowing below half the
  reference speed inside the junction in any mode (``plan_is_clear``). Otherwise the
  reference holds the ego at the stop line. The gate also checks the ego's intended passage
  against the predicted agents, continued past a horizon that ends before the ego has crossed
  (``passage_conflict``: gap acceptance on the predictions). So the ego approaches a give-way
  junction at a
  speed from which it can stop until its plan through it is clear, and crosses the line at
  no more than ``YIELD_SPEED``. Once the
  front bumper has passed the stop line, or the ego can no longer stop before it at
  ``GATE_COMMIT_DECEL``, the ego is committed and the gate no longer applies: it never decides
  to stop inside the box. This is what keeps the ego from entering against crossing traffic
  and freezing in its path, and it is still the predictor that decides: the same
  chance-constrained plan, with the predictor's covariances, opens the gate.

Arc lengths ``s`` [m] are along the ego's ``RoutePath`` (of the footprint centre).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from sumo_uasmpc.planning.reference import RoutePath
from sumo_uasmpc.types import AgentState, EgoState, GMMPrediction, Horizon, Observation, Plan, ReferenceTrajectory

__all__ = [
    "COMFORT_DECEL",
    "SIGNAL_APPROACH_DECEL",
    "STOP_LINE_MARGIN",
    "JunctionGate",
    "JunctionZone",
    "followers",
    "is_follower",
    "junction_zones",
    "leader_stop_point",
    "past_route_end",
    "plan_is_clear",
    "passage_conflict",
    "signal_stop",
]

#: [m] the ego's front bumper stops this far before a stop line (red light or closed gate).
STOP_LINE_MARGIN = 1.0
#: [m/s^2] the deceleration the reference uses to stop (``reference_trajectory``'s max_decel)
#: and to decide whether a yellow light's stop line can still be reached comfortably.
COMFORT_DECEL = 3.0
#: [m/s^2] a gate still holds the ego if it can stop before the line braking at most this hard;
#: past that point the ego is committed (a late change of mind would brake harder than a
#: comfortable stop, and the planner itself still avoids whatever it then meets)
GATE_COMMIT_DECEL = COMFORT_DECEL
#: a plan is not clear if, inside the junction, it is slower than this share of the reference.
CLEAR_SPEED_RATIO = 0.5
#: [m] a plan must take the front bumper at least this far past the stop line to be clear.
ENTER_DEPTH = 3.0
#: [m/s] while a gate is pending the ego crosses the stop line at most this fast (a driver
#: approaching a give-way line slows down to look)
YIELD_SPEED = 4.0
#: [m/s^2] the gentle deceleration of a give-way approach (``approach_caps``)
GATE_APPROACH_DECEL = 1.5
#: [m/s^2] the deceleration the reference approaches a red light's stop line with when it can
#: (``reference_trajectory``'s ``stop_decel``): braking at ``COMFORT_DECEL`` at the last moment
#: after accelerating towards the line jerked harder than nuPlan's comfort bound
SIGNAL_APPROACH_DECEL = 1.5
#: [m] cell length of the approach caps
APPROACH_CELL = 2.0
#: [m] slack of the window in which ``junction_zones`` looks for the next junction, beyond the
#: length of the lanes driven since the previous one
ZONE_WINDOW = 200.0
#: [s] after the ego has left the junction, the agents' predictions must still be clear of it
CLEARANCE_MARGIN = 1.0
#: [m] the overlap rectangle is grown by this much for the continued predictions
CLEARANCE_BUFFER = 1.0
#: [s] time step of the continuation
CLEARANCE_STEP = 0.1
#: [s] the smallest post-encroachment time the gate accepts (see ``passage_conflict``)
GATE_PET = 2.0
#: [m/s] agents slower than this, and predicted to stay so, are not part of the gap acceptance:
#: what stands still is an obstacle for the plan, not a gap to time
GATE_MOVING_SPEED = 0.5
#: modes below this weight are not continued (the most likely mode always is)
GATE_MIN_MODE_WEIGHT = 0.1
#: [s] the gate tries the "go" plan only this close (in time at the current speed) to the last
#: point where the ego can still stop before the line ...
DECISION_TIME = 1.0
#: [m] ... or this close in distance (at low speed, near the line)
DECISION_DISTANCE = 5.0


def signal_stop(obs: Observation, s_now: float) -> Optional[float]:
    """Arc length [m] where the ego's centre must stop for the next traffic light, or None.

    Red (and red-yellow) means stop; yellow means stop if the line can be reached at
    ``COMFORT_DECEL``, else go on (as a driver would); green goes. ``obs.signal`` gives the
    distance from the front bumper to the stop line, so the centre stops that distance minus
    the margin ahead of ``s_now``.
    """
    if obs.signal is None:
        return None
    dist, state = obs.signal
    speed = obs.ego.speed
    # the front bumper stops STOP_LINE_MARGIN before the line: that is the distance to brake in
    can_stop = dist - STOP_LINE_MARGIN >= speed * speed / (2.0 * COMFORT_DECEL)
    if state in "rRu" or (state in "yY" and can_stop):
        return s_now + dist - STOP_LINE_MARGIN
    return None


#: [m] standstill gap the reference keeps behind a leader on the path (bumper to bumper).
LEADER_GAP = 2.0
#: [rad] an agent counts as a leader only if it moves along the path (heading within this).
LEADER_MAX_HEADING_ERROR = math.pi / 4
#: [m/s] below this a leader counts by its whole rectangle's reach towards the path, above by
#: its width (``leader_stop_point``)
LEADER_STANDING_SPEED = 0.5
#: [m/s^2] the deceleration a leader is assumed able to brake at (SUMO's car: 4.5).
LEADER_BRAKE = 4.5


def leader_stop_point(
    path: RoutePath,
    s_now: float,
    ego: EgoState,
    agents: Sequence[AgentState],
    horizon: Horizon,
    lookahead: float = 80.0,
    gap: float = LEADER_GAP,
) -> Optional[float]:
    """Arc length [m] where the ego's centre must be able to stand still to stay behind the
    nearest leader on its path at the end of the horizon, or None without a leader.

    A leader is an agent ahead on the path (0 < s_a - s_now <= lookahead [m]) whose centre is
    laterally within (ego width + agent width) / 2 of the path or, standing (speed below
    ``LEADER_STANDING_SPEED``), whose rectangle reaches within ego width / 2 of it (its centre
    within ego width / 2 + (length |sin e| + width |cos e|) / 2, e its heading relative to the
    path's), and whose heading is within 45 degrees of the path's:
    cars in the ego's lane, not crossing or oncoming traffic (UA-SMPC's
    collision constraint handles those). With the leader's speed along the path v_a >= 0, the
    point is where the leader would stand still after braking at ``LEADER_BRAKE``, less both
    half lengths and ``gap``: ``s_a + v_a^2 / (2 LEADER_BRAKE) - (L_ego + L_a) / 2 - gap`` (Gipps'
    safe-distance idea: since the reference itself stops there at a gentler deceleration, it
    keeps a following distance that stays safe if the leader brakes hard, and stops ``gap``
    behind a stopped one). Pass it to ``reference_trajectory(stop_at=...)``.

    Without this, the reference runs through a queue at a red light, and the tracking cost
    makes the planner squeeze past the queue in the oncoming lane.
    """
    best: Optional[float] = None
    for a, found in zip(agents, _in_lane(path, s_now, ego, agents, lookahead)):
        if found is None or found[0] <= 0.0:
            continue
        ahead, v_along = found
        point = s_now + ahead + v_along * v_along / (2.0 * LEADER_BRAKE) - (ego.length + a.length) / 2 - gap
        best = point if best is None else min(best, point)
    return best


def _in_lane(path: RoutePath, s_now: float, ego: EgoState, agents: Sequence[AgentState],
             reach: float) -> list[Optional[tuple[float, float]]]:
    """Per agent: (signed distance along the path from the ego [m], speed along the path
    [m/s, >= 0]) of an agent in the ego's lane and moving its way (laterally as in
    ``leader_stop_point``; heading within 45 degrees of the path's, within
    ``reach`` [m] ahead or behind), else None. One vectorised projection for all agents."""
    if not agents:
        return []
    s_a, d_a = path.frenet_many(np.array([a.position for a in agents]), s_hint=s_now, window=reach + 1.0)
    heads = path.heading_at(s_a)
    out: list[Optional[tuple[float, float]]] = []
    for agent, s, d, h in zip(agents, s_a.tolist(), d_a.tolist(), heads.tolist()):
        along = s - s_now
        off = (agent.heading - h + math.pi) % (2 * math.pi) - math.pi
        # a standing agent's rectangle reaches |d| - reach_d towards the path: a car standing at
        # an angle half out of its lane still blocks the ego's (its centre 1.8 m off, 38 deg).
        # A moving one counts by its width alone: cars merging or circulating at an angle are
        # the planner's to avoid (counting their rectangles made learned runs at a roundabout
        # stop for circulating cars and leave the road, docs/closed_loop.md)
        reach_d = 0.5 * agent.width
        if agent.speed < LEADER_STANDING_SPEED:
            reach_d = 0.5 * (agent.length * abs(math.sin(off)) + agent.width * abs(math.cos(off)))
        if abs(along) > reach or abs(d) > ego.width / 2 + reach_d or abs(off) > LEADER_MAX_HEADING_ERROR:
            out.append(None)
            continue
        out.append((along, max(0.0, float(agent.velocity @ np.array([math.cos(h), math.sin(h)])))))
    return out


def followers(path: RoutePath, s_now: float, ego: EgoState, agents: Sequence[AgentState],
              reach: float = 50.0) -> list[bool]:
    """Per agent: True for an agent behind the ego in its lane, moving its way (see
    ``leader_stop_point``).

    The closed loop does not give followers to the planner as obstacles: a follower is
    responsible for keeping its distance (nuPlan counts rear collisions as not at fault), and a
    constant-velocity forecast of a follower that will brake sweeps its keep-out region over a
    waiting ego, which would push the ego sideways out of its lane.
    """
    return [found is not None and found[0] < 0.0 for found in _in_lane(path, s_now, ego, agents, reach)]


def is_follower(path: RoutePath, s_now: float, ego: EgoState, agent: AgentState,
                reach: float = 50.0) -> bool:
    """:func:`followers` of one agent."""
    return followers(path, s_now, ego, [agent], reach)[0]


def past_route_end(path: RoutePath, route_end: float, s_now: float, agents: Sequence[AgentState],
                   predictions: Sequence[GMMPrediction], reach: float = 100.0) -> list[bool]:
    """Per agent: True for an agent whose footprint lies past the route's end, at arc length
    ``route_end`` [m] of ``path`` (the route with its run-out), now and at every predicted step
    of every mode (``predictions[i]`` is agent i's forecast).

    The ego's front bumper never passes ``route_end`` (the episode ends on arrival), so such an
    agent cannot meet it; but the run-out past the end is part of the planner's reference, and a
    keep-out region on it (a car crossing the junction where the route ends) made the plan brake
    hard for a conflict that is never reached. An agent counts as past the end when every point
    (position and forecast means) projects, on the whole path, at least its footprint's
    half-diagonal beyond ``route_end``; one that the forecast brings back before the end (an
    oncoming car) stays an obstacle. Nothing is computed while the route's end is more than
    ``reach`` [m] ahead of the ego at ``s_now`` [m] (all False); the projection searches the
    path from ``reach`` before the end on, which holds all the ego has still to drive (a point
    nearer an earlier part of the route than to that is no obstacle on it either).
    """
    if not agents or route_end - s_now > reach:
        return [False] * len(agents)
    pts = [np.vstack([a.position[None], p.means.reshape(-1, 2)]) for a, p in zip(agents, predictions)]
    window = max(reach, path.length - route_end)
    s = np.split(path.project_many(np.vstack(pts), s_hint=route_end, window=window),
                 np.cumsum([len(x) for x in pts])[:-1])
    return [bool(float(si.min()) - 0.5 * math.hypot(a.length, a.width) > route_end) for a, si in zip(agents, s)]


@dataclass(frozen=True)
class JunctionZone:
    """One junction passage of the route: the internal lanes ``vias`` (in driving order) from
    the stop line at arc length ``entry`` [m] to the junction's exit at ``exit`` [m]."""

    vias: tuple[str, ...]
    entry: float
    exit: float


def junction_zones(path: RoutePath, route_lanes: Sequence[tuple[str, np.ndarray]]) -> tuple[JunctionZone, ...]:
    """The junction passages of a route: runs of consecutive internal lanes (SUMO ids starting
    with ``':'``) of ``route_lanes`` ((lane id, shape (P, 2) [m]) in driving order), located on
    ``path`` by projecting each run's first and last shape point."""
    zones: list[JunctionZone] = []
    run: list[tuple[str, np.ndarray]] = []
    s_hint: Optional[float] = None
    since = 0.0  # [m] length of the normal lanes driven since the previous junction
    for lane, shape in list(route_lanes) + [("", np.zeros((1, 2)))]:
        shape = np.asarray(shape, float)
        if lane.startswith(":"):
            run.append((lane, shape))
            continue
        if run:
            # the window covers what was driven since the hint: a lane longer than a fixed
            # window would stop the search at the window's end, short of the junction
            entry = path.project(run[0][1][0], s_hint=s_hint, window=ZONE_WINDOW + since)
            inside = sum(_polyline_length(sh) for _, sh in run)
            exit_ = path.project(run[-1][1][-1], s_hint=entry, window=ZONE_WINDOW + inside)
            zones.append(JunctionZone(tuple(v for v, _ in run), float(entry), float(max(exit_, entry))))
            s_hint, since = exit_, 0.0
            run = []
        since += _polyline_length(shape)
    return tuple(zones)


def _polyline_length(shape: np.ndarray) -> float:
    """Length [m] of a polyline (P, 2)."""
    return float(np.hypot(*np.diff(shape, axis=0).T).sum()) if len(shape) > 1 else 0.0


def plan_is_clear(plan: Plan, reference: ReferenceTrajectory, path: RoutePath, zone: JunctionZone,
                  s_now: float, ego_length: float) -> bool:
    """True if ``plan`` drives into ``zone`` without hesitating: solved without violation or
    fallback; its most likely mode's front bumper gets at least ``ENTER_DEPTH`` past the stop
    line within the horizon (a plan that does not reach the junction says nothing about it:
    the ego then approaches as if it had to stop); and in every mode each planned step at
    which the footprint overlaps the junction keeps at least
    ``CLEAR_SPEED_RATIO`` of the reference speed of that step."""
    if plan.status != "solved" or plan.fallback != "none":
        return False
    need = CLEAR_SPEED_RATIO * np.hypot(*reference.velocities.T)  # (N,) [m/s]
    likely = int(np.argmax(plan.mode_weights))
    for j, mode in enumerate(plan.positions):
        speeds = np.hypot(*np.diff(mode, axis=0).T) / reference.dt  # (N,) planned speed per step
        s = path.project_many(mode[1:], s_hint=s_now, window=80.0)
        if j == likely and s[-1] + ego_length / 2.0 < zone.entry + ENTER_DEPTH:
            return False
        inside = (s + ego_length / 2.0 > zone.entry) & (s - ego_length / 2.0 < zone.exit)  # footprint in it
        if np.any(inside & (speeds < need)):
            return False
    return True


def passage_conflict(reference: ReferenceTrajectory, path: RoutePath, zone: JunctionZone, s_now: float,
                     ego: EgoState, agents: Sequence[AgentState], predictions, horizon: Horizon) -> bool:
    """True if a predicted agent would meet the ego while it passes through the junction.

    The gate's gap acceptance: the ego's intended passage is its reference (the speed profile
    it would drive with no one else around) continued past the horizon at its final speed (at
    least ``YIELD_SPEED``) until its rear has left the junction plus ``CLEARANCE_MARGIN``; each
    agent's predicted mode means (modes of weight at least ``GATE_MIN_MODE_WEIGHT``) are
    continued past the horizon at their last predicted velocity. A conflict is an overlap of
    the centre-to-centre rectangle (both footprints, oriented as the ego and the agent move)
    grown by ``CLEARANCE_BUFFER``, between the ego at a time its footprint is in the junction
    and the agent less than ``GATE_PET`` earlier or later (a post-encroachment time below it). This
    matters most where the horizon is short (3 s) and a plan can be feasible by entering the
    junction and waiting inside it, in the path of a car with priority.
    """
    t_h = horizon.duration
    dt = reference.dt
    ref_s = path.project_many(reference.positions, s_hint=s_now, window=120.0)  # (N+1,)
    v_end = max(float(np.hypot(*reference.velocities[-1])), YIELD_SPEED)
    s_clear = zone.exit + ego.length / 2.0  # the rear bumper has left the junction
    t_end = t_h + max(s_clear - ref_s[-1], 0.0) / v_end + CLEARANCE_MARGIN
    times = np.arange(0.0, t_end + 1e-9, CLEARANCE_STEP)  # (T,)
    knots = dt * np.arange(len(ref_s))
    s_ego = np.where(times <= t_h, np.interp(times, knots, ref_s), ref_s[-1] + v_end * (times - t_h))
    s_ego = np.minimum(s_ego, path.length)
    in_zone = (s_ego + ego.length / 2.0 > zone.entry) & (s_ego - ego.length / 2.0 < zone.exit)
    if not np.any(in_zone):
        return False
    times_a = times  # the agents over the whole window, the ego while it is in the junction
    times, s_ego = times[in_zone], s_ego[in_zone]
    ego_xy = path.point_at(s_ego)  # (T, 2)
    ego_head = np.asarray(path.heading_at(s_ego))  # (T,)
    c, sn = np.cos(ego_head), np.sin(ego_head)
    for agent, pred in zip(agents, predictions):
        keep = pred.weights >= GATE_MIN_MODE_WEIGHT
        if not np.any(keep):
            keep = pred.weights == pred.weights.max()
        for mean in pred.means[keep]:  # (N, 2) at dt, 2 dt, ...
            pts = np.concatenate([agent.position[None], mean])  # (N+1, 2) from now
            if agent.speed < GATE_MOVING_SPEED and np.hypot(*(pts[-1] - pts[0])) < GATE_MOVING_SPEED * t_h:
                continue  # standing (a pedestrian waiting at the kerb): the plan's keep-out decides
            vel = (pts[-1] - pts[-2]) / pred.dt
            knots_a = pred.dt * np.arange(len(pts))
            xy = np.stack([np.interp(times_a, knots_a, pts[:, 0]), np.interp(times_a, knots_a, pts[:, 1])], axis=1)
            late = times_a > knots_a[-1]
            xy[late] = pts[-1] + vel * (times_a[late] - knots_a[-1])[:, None]
            step_vel = np.gradient(xy, axis=0) if len(xy) > 1 else np.zeros_like(xy)
            moving = np.hypot(*step_vel.T) > 1e-3
            head_a = np.where(moving, np.arctan2(step_vel[:, 1], step_vel[:, 0]), agent.heading)
            # every (ego time i, agent time j) pair less than GATE_PET apart: the post-encroachment
            # time (how long after one of them leaves a spot the other reaches it) must be at least
            # GATE_PET, else SUMO's drivers, who react to an ego in the junction, brake for it and
            # both end up waiting in each other's way
            close = np.abs(times[:, None] - times_a[None, :]) < GATE_PET  # (T, Ta)
            d = xy[None, :, :] - ego_xy[:, None, :]  # (T, Ta, 2)
            lon = d[..., 0] * c[:, None] + d[..., 1] * sn[:, None]
            lat = -d[..., 0] * sn[:, None] + d[..., 1] * c[:, None]
            rel = head_a[None, :] - ego_head[:, None]
            ac, as_ = np.abs(np.cos(rel)), np.abs(np.sin(rel))
            half_lon = 0.5 * ego.length + 0.5 * (ac * agent.length + as_ * agent.width) + CLEARANCE_BUFFER
            half_lat = 0.5 * ego.width + 0.5 * (as_ * agent.length + ac * agent.width) + CLEARANCE_BUFFER
            if np.any(close & (np.abs(lon) <= half_lon) & (np.abs(lat) <= half_lat)):
                return True
    return False


@dataclass
class JunctionGate:
    """The gate of the next give-way junction on the route (see the module docstring).

    ``pending(obs, s_now, zones, horizon)`` returns, while the ego must give way at the next
    junction, has not passed its stop line and can still stop before it at
    ``GATE_COMMIT_DECEL``, a ``GateState``. Else None (no gate, or committed). The ego decides as late as it can: only within ``DECISION_TIME`` of its last
    point to stop is the "go" plan tried (``plan_is_clear``), so it decides with the most
    recent view of the crossing traffic; before that it approaches on the hold reference,
    i.e. at a speed from which it can stop at the line.
    """

    ego_length: float

    def pending(self, obs: Observation, s_now: float, zones: Sequence[JunctionZone],
                horizon: Horizon) -> Optional["GateState"]:
        link = obs.link
        if link is None or not link.must_yield:
            return None
        zone = next((z for z in zones if z.vias and z.vias[0] == link.via), None)
        if zone is None:
            return None
        to_line = zone.entry - (s_now + self.ego_length / 2.0)  # [m] front bumper to the stop line
        speed = max(obs.ego.speed, 0.0)
        last_stop = speed * speed / (2.0 * GATE_COMMIT_DECEL)  # [m] the shortest stop still allowed
        if to_line <= 0.0 or to_line < last_stop:
            return None  # passed the line, or too late to stop: committed
        decide = to_line <= last_stop + max(DECISION_DISTANCE, speed * DECISION_TIME)
        hold_at = zone.entry - self.ego_length / 2.0 - STOP_LINE_MARGIN
        caps = approach_caps(hold_at, obs.speed_limit)
        return GateState(zone, hold_at, decide, caps)


def approach_caps(line: float, limit: float) -> tuple[tuple[float, float, float], ...]:
    """Speed caps (start, end, cap) of a give-way approach: ``YIELD_SPEED`` over the
    ``APPROACH_CELL`` after ``line`` [m] (centre arc length where the ego would stop; inside
    the junction only its curves slow it down), and before it a staircase of 2 m cells following
    sqrt(YIELD_SPEED^2 + 2 GATE_APPROACH_DECEL d) at distance d before the line, up to the
    speed ``limit`` [m/s]: the ego slows down gently on the approach instead of braking at
    the last moment for the stop line."""
    caps = [(line, line + APPROACH_CELL, YIELD_SPEED)]
    d = APPROACH_CELL
    while True:
        cap = math.sqrt(YIELD_SPEED ** 2 + 2.0 * GATE_APPROACH_DECEL * d)
        if not math.isfinite(limit) or cap >= limit:
            break
        caps.append((line - d, line - d + APPROACH_CELL, cap))
        d += APPROACH_CELL
    return tuple(caps)


@dataclass(frozen=True)
class GateState:
    """A pending gate: the junction ``zone``; ``hold_at`` [m], the centre arc length where the
    ego stands ``STOP_LINE_MARGIN`` before the line; ``decide``: try the "go" plan this step;
    ``speed_caps``: (start, end, cap) arc-length speed caps of the approach (down to
    ``YIELD_SPEED`` at the stop line, ``approach_caps``), for both the go and the hold
    reference."""

    zone: JunctionZone
    hold_at: float
    decide: bool
    speed_caps: tuple[tuple[float, float, float], ...]
