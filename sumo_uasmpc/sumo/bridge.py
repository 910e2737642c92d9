"""The SUMO bridge: the only module that imports libsumo.

One ``SumoBridge`` runs one headless SUMO simulation in this process: it inserts the ego,
observes its neighbours, moves the ego where the planner says (``inject``) and steps SUMO, whose
drivers react to the ego like to any other vehicle. Given ``gui=GuiOptions(...)`` it runs the same
simulation in sumo-gui instead, driven through ``traci`` (the same API), and ``show_plan``
draws the planner's layers there (``sumo.gui``, the only module with sumo-gui specifics).

libsumo facts this module is built around (SUMO 1.28):

* **One simulation per process, not thread-safe.** libsumo is imported lazily (in ``start``),
  a module-level guard refuses a second simulation while one is running, and a new simulation
  can be started in the same process after ``close()`` (tested). Parallel runs need processes.
* **Exact injection with keepRoute=3.** ``vehicle.moveToXY(..., keepRoute=3)`` places the front
  bumper exactly at (x, y) with the given angle (bit 1: exact position, also laterally) while
  mapping the ego onto its own route (bit 0). keepRoute=2 maps onto *any* edge and then replaces
  the route by that single edge: junction foes would no longer see the ego coming and the ego
  would vanish at the end of that edge. keepRoute=3 fails only farther than 100 m from the route.
* **Speed.** Without ``setSpeed`` SUMO sets a moved vehicle's speed to the distance moved per
  step along its lane. ``inject`` calls ``setSpeed`` (persists until changed; speed mode 0 so
  SUMO does not clamp it), so after the step the ego reports exactly the commanded speed, and
  followers and junction foes plan with it in the next step, just as they plan with any SUMO
  leader's previous-step speed. ``setPreviousSpeed`` is not used: it would make followers react
  one step earlier than to SUMO's own vehicles and would corrupt SUMO's ego acceleration.
* **Context subscriptions.** The vehicle-domain and the person-domain context subscriptions
  around the ego both land in ``vehicle.getContextSubscriptionResults(ego)`` (merged by object
  id, the ego included). Person type variables (length, width, vClass) subscribed in the person
  domain are filed under the *type* id, so persons are subscribed with their type id only and
  their sizes are read from ``vehicletype`` (cached). Persons are told from vehicles by the
  variables present, so a person must not share its id with a vehicle.
* **The ego removed from outside** (``vehicle.remove``) makes every later ``simulationStep``
  raise (its context subscription dangles); a normal arrival does not. ``step`` turns this into
  ``SumoError``; ``close`` still works.
* Positions of vehicles *and persons* are their front bumper / nose; converted in ``angles``.
* importing libsumo prints a pyarrow-version warning to stdout (our pyarrow is newer than the
  one libsumo was built against); it is captured and logged at debug level. Writing Parquet
  with pandas while libsumo is loaded works (checked).
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import re
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator, Optional

import numpy as np

from sumo_uasmpc.sumo.angles import (
    centre_to_front,
    front_to_centre,
    heading_to_sumo_angle,
    sumo_angle_to_heading,
    unit_vector,
)
from sumo_uasmpc.sumo.classes import class_of, one_hot
from sumo_uasmpc.sumo.runtime import safety_arguments, sumo_binary
from sumo_uasmpc.types import AgentState, EgoState, LinkAhead, Observation

if TYPE_CHECKING:
    from sumo_uasmpc.sumo.gui import GuiOptions, LiveView

log = logging.getLogger(__name__)

EGO_TYPE = "ego_type"
EGO_ROUTE_ID = "ego_route"
#: SUMO's name of a walking area's lane: ":<node>_w<index>_0"
WALKINGAREA_LANE = re.compile(r"^:.+_w\d+_0$")

#: The bridge whose simulation is running in this process (libsumo allows only one).
_ACTIVE: Optional["SumoBridge"] = None


class SumoError(RuntimeError):
    """SUMO failed or the episode cannot go on (bad input, a libsumo error, the ego vanished).

    ``reason`` is a one-line description suitable for a results table.
    """

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class GuiClosed(SumoError):
    """The user closed the sumo-gui window: the episode ends (termination ``closed``)."""


def _libsumo() -> Any:
    """Import libsumo on first use, swallowing the pyarrow warning it prints to stdout."""
    buf = io.StringIO()
    try:
        with contextlib.redirect_stdout(buf):
            import libsumo  # noqa: PLC0415 - lazily on purpose: never at package import
    except ImportError as exc:  # the wheels are a dependency, but fail with a clear reason
        raise SumoError(f"libsumo is not installed ({exc}); pip install eclipse-sumo libsumo") from exc
    if buf.getvalue().strip():
        log.debug("libsumo import: %s", buf.getvalue().strip())
    return libsumo


@dataclass(frozen=True)
class EgoSpec:
    """The ego vehicle the bridge inserts (vType ``ego_type``, vClass passenger).

    route_edges: the ego's full route (kept whole: junction foes only notice a vehicle whose
    route continues beyond the junction); depart [s] insertion time; depart_lane / depart_pos /
    depart_speed: SUMO's insertion attributes (strings, as in route files); length, width [m];
    max_speed [m/s]; vehicle_id: the SUMO id.
    """

    route_edges: tuple[str, ...]
    depart: float = 0.0
    depart_lane: str = "best"
    depart_pos: str = "base"
    depart_speed: str = "0"
    length: float = 4.8
    width: float = 1.8
    max_speed: float = 20.0
    vehicle_id: str = "ego"

    def __post_init__(self) -> None:
        object.__setattr__(self, "route_edges", tuple(self.route_edges))
        if not self.route_edges:
            raise ValueError("EgoSpec.route_edges must name at least one edge")
        if not (self.length > 0 and self.width > 0 and self.max_speed > 0):
            raise ValueError("EgoSpec.length, width and max_speed must be > 0")
        if not (math.isfinite(self.depart) and self.depart >= 0):
            raise ValueError(f"EgoSpec.depart must be >= 0, got {self.depart}")


@dataclass(frozen=True)
class SumoRun:
    """What SUMO loads: network, route and additional files, seed, step length [s], and any
    further SUMO options (``extra_args``, e.g. ``('--no-warnings',)``)."""

    net_file: Path
    route_files: tuple[Path, ...] = ()
    additional_files: tuple[Path, ...] = ()
    seed: int = 0
    step_length: float = 0.1
    extra_args: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "net_file", Path(self.net_file))
        object.__setattr__(self, "route_files", tuple(Path(p) for p in self.route_files))
        object.__setattr__(self, "additional_files", tuple(Path(p) for p in self.additional_files))
        object.__setattr__(self, "extra_args", tuple(str(a) for a in self.extra_args))
        if not (self.step_length > 0 and math.isfinite(self.step_length)):
            raise ValueError(f"SumoRun.step_length must be > 0, got {self.step_length}")

    def command(self) -> list[str]:
        """The SUMO command line: headless, with ``runtime.SAFETY_OPTIONS``."""
        cmd = [str(sumo_binary("sumo")), "--net-file", str(self.net_file)]
        if self.route_files:
            cmd += ["--route-files", ",".join(str(p) for p in self.route_files)]
        if self.additional_files:
            cmd += ["--additional-files", ",".join(str(p) for p in self.additional_files)]
        cmd += [
            "--step-length", repr(float(self.step_length)),
            "--seed", str(int(self.seed)),
            *safety_arguments(),  # honest safety figures: report collisions, never teleport
            "--no-step-log", "true",
            "--duration-log.disable", "true",
        ]
        return cmd + list(self.extra_args)


@dataclass
class _Seen:
    """One agent's state at the current step (internal, mutable cache)."""

    agent_id: str
    centre: np.ndarray  # (2,) [m]
    heading: float  # [rad]
    speed: float  # [m/s]
    length: float  # [m]
    width: float  # [m]
    cls: str
    road: str = ""  # SUMO edge id (vehicles)


class SumoBridge:
    """Runs one SUMO simulation with an ego vehicle (see the module docstring for libsumo facts).

    controlled=True: the ego is moved by ``inject`` every step (speed mode 0, lane-change mode
    0); controlled=False: SUMO's own driver model drives it along the same route and vType (the
    expert run). radius [m]: the neighbourhood observed around the ego; a_max: at most this many
    agents in an ``Observation`` (nearest first); history_steps: each agent's history holds the
    last ``history_steps + 1`` centre positions, ``history_stride`` simulation steps apart
    (history is recorded every step for every agent within ``radius``).

    gui: run in sumo-gui through TraCI (``sumo.gui.GuiOptions``) instead of headless libsumo.

    Use as a context manager; ``__enter__`` does not start SUMO, ``__exit__`` always closes it.
    """

    def __init__(
        self,
        run: SumoRun,
        ego: EgoSpec,
        *,
        controlled: bool = True,
        radius: float = 50.0,
        a_max: int = 16,
        history_steps: int = 20,
        history_stride: int = 1,
        gui: Optional["GuiOptions"] = None,
    ) -> None:
        if not radius > 0:
            raise ValueError(f"radius must be > 0, got {radius}")
        if a_max < 0 or history_steps < 0 or history_stride < 1:
            raise ValueError("a_max and history_steps must be >= 0, history_stride >= 1")
        self.run = run
        self.ego_spec = ego
        self.controlled = controlled
        self.radius = float(radius)
        self.a_max = int(a_max)
        self.history_steps = int(history_steps)
        self.history_stride = int(history_stride)
        self._ls: Any = None
        self._started = False
        self._closed = False
        self._time = 0.0
        self._step_index = 0
        self._ego_in = False  # the ego has been inserted
        self._ego_arrived = False
        self._teleports = 0
        self._collisions: list[dict] = []
        self._agents: dict[str, _Seen] = {}  # agents around the ego at the current step
        self._other_level: frozenset[str] = frozenset()
        window = self.history_steps * self.history_stride + 1
        self._window = window
        self._history: dict[str, deque[tuple[int, float, float]]] = {}
        self._last_seen: dict[str, int] = {}
        self._type_size: dict[str, tuple[float, float, str]] = {}
        self._lane_cache: Optional[list[tuple[str, np.ndarray, float]]] = None
        self._last_speed_limit = float("nan")
        self._first_lane_index = 0
        self._view: Optional["LiveView"] = None
        if gui is not None:
            from sumo_uasmpc.sumo.gui import LiveView

            self._view = LiveView(gui)

    # ------------------------------------------------------------------ lifecycle

    def __enter__(self) -> "SumoBridge":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @contextlib.contextmanager
    def _call(self, what: str) -> Iterator[None]:
        """Turn any libsumo exception inside the block into ``SumoError``."""
        try:
            yield
        except SumoError:
            raise
        except Exception as exc:  # libsumo raises TraCIException, FatalTraCIError, RuntimeError
            if self._view is not None and self._view.window_closed(exc):
                raise GuiClosed(f"the sumo-gui window was closed at t={self._time:.2f} s") from exc
            raise SumoError(f"{what} failed at t={self._time:.2f} s: {exc}") from exc

    def start(self) -> None:
        """Start SUMO, insert the ego and advance until it is in the network.

        Raises ``SumoError`` (and leaves nothing running) on a missing file, an unknown or
        disconnected route edge, an ego that cannot be inserted within 600 s of its depart
        time, or when another simulation runs in this process.
        """
        global _ACTIVE
        if self._started:
            raise SumoError("this bridge is already started")
        if self._closed:
            raise SumoError("this bridge was closed; create a new SumoBridge for a new episode")
        if _ACTIVE is not None:
            raise SumoError(
                "libsumo runs one simulation per process and one is still running; "
                "close() it first or use a worker process"
            )
        for path in (self.run.net_file, *self.run.route_files, *self.run.additional_files):
            if not Path(path).is_file():
                raise SumoError(f"SUMO input file not found: {path}")
        if self._view is None:
            self._ls = _libsumo()
            with self._call("starting SUMO"):
                self._ls.start(self.run.command())
        else:
            try:
                self._ls = self._view.launch(self.run.command())
            except RuntimeError as exc:
                raise SumoError(str(exc)) from exc
        _ACTIVE = self
        self._started = True
        try:
            self._time = float(self._ls.simulation.getTime())
            self._insert_ego()
        except BaseException:
            self.close()
            raise

    def _insert_ego(self) -> None:
        ls, spec = self._ls, self.ego_spec
        known = set(ls.edge.getIDList())
        missing = [e for e in spec.route_edges if e not in known]
        if missing:
            raise SumoError(f"ego route edges not in network {self.run.net_file}: {missing}")
        with self._call("checking the ego route"):
            for a, b in zip(spec.route_edges[:-1], spec.route_edges[1:]):
                lanes = [f"{a}_{i}" for i in range(ls.edge.getLaneNumber(a))]
                targets = {ls.lane.getEdgeID(link[0]) for lane in lanes for link in ls.lane.getLinks(lane)}
                if b not in targets:
                    raise SumoError(f"ego route is not connected: no lane of edge {a!r} leads to {b!r}")
        with self._call("adding the ego"):
            ls.vehicletype.copy("DEFAULT_VEHTYPE", EGO_TYPE)
            ls.vehicletype.setVehicleClass(EGO_TYPE, "passenger")
            ls.vehicletype.setLength(EGO_TYPE, spec.length)
            ls.vehicletype.setWidth(EGO_TYPE, spec.width)
            ls.vehicletype.setMaxSpeed(EGO_TYPE, spec.max_speed)
            # speedFactor exactly 1: the expert drives at the limit, not at a random 0.9-1.1 of it
            ls.vehicletype.setSpeedDeviation(EGO_TYPE, 0.0)
            ls.vehicletype.setSpeedFactor(EGO_TYPE, 1.0)
            ls.route.add(EGO_ROUTE_ID, list(spec.route_edges))
            ls.vehicle.add(
                spec.vehicle_id, EGO_ROUTE_ID, typeID=EGO_TYPE,
                depart=repr(max(spec.depart, self._time)), departLane=spec.depart_lane,
                departPos=spec.depart_pos, departSpeed=spec.depart_speed,
            )
        deadline = max(spec.depart, self._time) + 600.0
        while not self._ego_in:
            if self._time > deadline:
                raise SumoError(
                    f"ego could not be inserted on {spec.route_edges[0]!r} by t={self._time:.1f} s "
                    "(departure lane blocked?)"
                )
            self.step()
        vid = spec.vehicle_id
        with self._call("configuring the ego"):
            if self.controlled:
                ls.vehicle.setSpeedMode(vid, 0)  # our speed is applied unchecked
                ls.vehicle.setLaneChangeMode(vid, 0)  # SUMO must not move the ego sideways
            tc = ls.constants
            ls.vehicle.subscribeContext(
                vid, tc.CMD_GET_VEHICLE_VARIABLE, self.radius,
                [tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_SPEED, tc.VAR_LENGTH, tc.VAR_WIDTH,
                 tc.VAR_VEHICLECLASS, tc.VAR_ROAD_ID],
            )
            ls.vehicle.subscribeContext(
                vid, tc.CMD_GET_PERSON_VARIABLE, self.radius,
                [tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_SPEED, tc.VAR_TYPE, tc.VAR_VEHICLE],
            )
            self._first_lane_index = int(ls.vehicle.getLaneIndex(vid))
            self._last_speed_limit = float(ls.lane.getMaxSpeed(ls.vehicle.getLaneID(vid)))
            if self._view is not None:
                self._view.follow(ls, vid)
        # populate the neighbours of the insertion step without advancing time
        self._refresh_agents()

    def close(self) -> None:
        """Stop SUMO. Always safe, idempotent, also after a SumoError."""
        global _ACTIVE
        if self._started:
            try:
                if self._view is not None:
                    self._view.close(self._ls)
                else:
                    self._ls.close()
            except Exception as exc:  # a dead simulation may refuse to close; it is gone anyway
                log.debug("libsumo.close(): %s", exc)
            self._started = False
            self._closed = True
        if _ACTIVE is self:
            _ACTIVE = None

    # ------------------------------------------------------------------ stepping

    @property
    def time(self) -> float:
        """Current simulation time [s]."""
        return self._time

    def _require(self) -> None:
        if not self._started:
            raise SumoError("SUMO is not running (start() not called, or closed)")

    def step(self) -> None:
        """Advance SUMO by one step (``run.step_length``) and record the neighbours' states.

        Raises ``SumoError`` if libsumo fails, e.g. when the ego was removed from outside.
        """
        self._require()
        ls, vid = self._ls, self.ego_spec.vehicle_id
        try:
            with self._call("simulation step"):
                ls.simulationStep()
        except SumoError as exc:
            try:
                gone = self._ego_in and not self._ego_arrived and vid not in ls.vehicle.getIDList()
            except Exception:  # noqa: BLE001 - the original error is the one to report
                gone = False
            if gone:
                raise SumoError(
                    f"ego {vid!r} left the simulation without arriving (removed from outside?) "
                    f"at t={self._time:.2f} s"
                ) from exc
            raise
        with self._call("reading the step results"):
            self._time = float(ls.simulation.getTime())
            self._step_index += 1
            self._teleports += int(ls.simulation.getStartingTeleportNumber())
            if not self._ego_in and vid in ls.simulation.getDepartedIDList():
                self._ego_in = True
            if self._ego_in and vid in ls.simulation.getArrivedIDList():
                self._ego_arrived = True
            self._collisions = [
                _collision_dict(c) for c in ls.simulation.getCollisions()
                if vid in (c.collider, c.victim)
            ]
            if self._view is not None:
                self._view.stepped()
        if self._ego_in and not self._ego_arrived:
            self._refresh_agents()

    def _refresh_agents(self) -> None:
        """Read the context subscription: current agents and their history rows."""
        ls, vid = self._ls, self.ego_spec.vehicle_id
        tc = ls.constants
        with self._call("reading the ego's neighbourhood"):
            results = ls.vehicle.getContextSubscriptionResults(vid)
            agents: dict[str, _Seen] = {}
            for aid, var in results.items():
                if aid == vid or tc.VAR_POSITION not in var:
                    continue
                heading = sumo_angle_to_heading(var[tc.VAR_ANGLE])
                if tc.VAR_VEHICLECLASS in var:  # a vehicle
                    if var.get(tc.VAR_ROAD_ID) in self._other_level:  # on a bridge over/under the route
                        continue
                    length, width = float(var[tc.VAR_LENGTH]), float(var[tc.VAR_WIDTH])
                    cls = class_of(var[tc.VAR_VEHICLECLASS])
                elif tc.VAR_TYPE in var:  # a person
                    if var.get(tc.VAR_VEHICLE):  # riding inside a vehicle: not on the road
                        continue
                    length, width, vclass = self._person_type(var[tc.VAR_TYPE])
                    cls = class_of(vclass)
                else:
                    continue
                centre = front_to_centre(np.array(var[tc.VAR_POSITION][:2]), heading, length)
                agents[aid] = _Seen(aid, centre, heading, float(var[tc.VAR_SPEED]), length, width, cls,
                                    str(var.get(tc.VAR_ROAD_ID, "")))
        self._agents = agents
        n = self._step_index
        for aid, a in agents.items():
            hist = self._history.get(aid)
            if hist is None:
                hist = self._history[aid] = deque(maxlen=self._window)
            if hist and hist[-1][0] == n:  # re-read within the same step (at insertion)
                hist.pop()
            hist.append((n, float(a.centre[0]), float(a.centre[1])))
            self._last_seen[aid] = n
        # forget agents whose history window has passed entirely
        stale = [aid for aid, last in self._last_seen.items() if n - last >= self._window]
        for aid in stale:
            del self._last_seen[aid]
            del self._history[aid]

    def _person_type(self, type_id: str) -> tuple[float, float, str]:
        """(length [m], width [m], vClass) of a person type, cached."""
        if type_id not in self._type_size:
            vt = self._ls.vehicletype
            self._type_size[type_id] = (
                float(vt.getLength(type_id)), float(vt.getWidth(type_id)), vt.getVehicleClass(type_id)
            )
        return self._type_size[type_id]

    # ------------------------------------------------------------------ observation

    def ego_present(self) -> bool:
        """True while the ego is in the network (inserted and not yet arrived)."""
        return self._started and self._ego_in and not self._ego_arrived

    def _require_ego(self) -> None:
        self._require()
        if not self.ego_present():
            state = "has arrived" if self._ego_arrived else "is not in the network"
            raise SumoError(f"ego {self.ego_spec.vehicle_id!r} {state} (t={self._time:.2f} s)")

    def ego_state(self) -> EgoState:
        """The ego's current state (centre position, world frame)."""
        self._require_ego()
        ls, vid, spec = self._ls, self.ego_spec.vehicle_id, self.ego_spec
        with self._call("reading the ego"):
            heading = sumo_angle_to_heading(ls.vehicle.getAngle(vid))
            front = np.array(ls.vehicle.getPosition(vid))
            speed = float(ls.vehicle.getSpeed(vid))
            acc = float(ls.vehicle.getAcceleration(vid))
        return EgoState(
            position=front_to_centre(front, heading, spec.length),
            velocity=speed * unit_vector(heading), heading=heading, speed=speed,
            length=spec.length, width=spec.width, acceleration=acc,
        )

    def observe(self) -> Observation:
        """Everything the loop needs from SUMO at the current state, read once: the ego, its
        nearest ``a_max`` agents within ``radius`` (nearest first, by centre-to-centre
        distance; true classes, one-hot ``class_probs``), the ego's lane and its speed limit,
        the next traffic light and junction link on the route, and SUMO's collision reports
        of the last step.

        Each agent's ``history`` is (history_steps + 1, 2) centre positions [m], oldest first,
        rows ``history_stride`` steps apart, last row = current position; rows before the agent
        was first seen (or while it was out of range) are ``history_valid`` False and filled with
        the nearest later valid position so that the array stays finite.
        """
        ego = self.ego_state()
        lane, limit, signal, link = self._road_context()
        collided = tuple(sorted({c["victim"] if c["collider"] == self.ego_spec.vehicle_id else c["collider"]
                                 for c in self._collisions}))
        return Observation(time=self._time, ego=ego, agents=self._nearest_agents(ego), lane_id=lane,
                           speed_limit=limit, signal=signal, link=link, sumo_collisions=collided)

    def _nearest_agents(self, ego: EgoState) -> tuple[AgentState, ...]:
        if not self._agents or self.a_max == 0:
            return ()
        ids = list(self._agents)
        centres = np.array([self._agents[a].centre for a in ids])
        rel = centres - ego.position
        dist = np.hypot(rel[:, 0], rel[:, 1])
        order = [i for i in np.argsort(dist, kind="stable").tolist() if dist[i] <= self.radius][: self.a_max]
        if not order:
            return ()
        seen = [self._agents[ids[i]] for i in order]
        hists = [self._history_of(a.agent_id) for a in seen]
        # math.cos/sin as ``unit_vector`` (numpy's vectorised ones may differ in the last bit)
        velocities = [(a.speed * math.cos(a.heading), a.speed * math.sin(a.heading)) for a in seen]
        return AgentState.batch(
            [a.agent_id for a in seen], centres[order], velocities, [a.heading for a in seen],
            [a.speed for a in seen], [a.length for a in seen], [a.width for a in seen], [a.cls for a in seen],
            np.stack([one_hot(a.cls) for a in seen]), np.stack([h for h, _ in hists]),
            np.stack([v for _, v in hists]))

    def _road_context(self) -> tuple[str, float, Optional[tuple[float, str]], Optional[LinkAhead]]:
        """(lane id, speed limit [m/s], next traffic light, next junction link) of the ego now."""
        ls, vid = self._ls, self.ego_spec.vehicle_id
        with self._call("reading the ego's road context"):
            lane = str(ls.vehicle.getLaneID(vid))
            if lane:
                self._last_speed_limit = float(ls.lane.getMaxSpeed(lane))
            tls = ls.vehicle.getNextTLS(vid)
            links = ls.vehicle.getNextLinks(vid)
        signal = (float(tls[0][2]), str(tls[0][3])) if tls else None
        # getNextLinks: (lane, hasPrio, isOpen, hasFoe, via, state, direction, length), route order
        link = LinkAhead(via=str(links[0][4]), state=str(links[0][5])) if links else None
        return lane, self._last_speed_limit, signal, link

    def all_agents(self) -> tuple[AgentState, ...]:
        """Every vehicle (the ego excluded) and every walking person in the network now, in
        SUMO's id order: centre position [m], heading [rad], speed [m/s], size [m], true class,
        one-hot ``class_probs``, no history (for offline datasets, whatever the radius).

        Works whether or not the ego is still in the network. Persons riding in a vehicle are
        skipped; a vehicle of an unmapped vClass raises ``ValueError`` (``classes.class_of``).
        """
        self._require()
        ls, ego = self._ls, self.ego_spec.vehicle_id
        out: list[AgentState] = []
        with self._call("reading all agents"):
            for domain, ids in ((ls.vehicle, ls.vehicle.getIDList()), (ls.person, ls.person.getIDList())):
                for aid in ids:
                    if aid == ego or (domain is ls.person and ls.person.getVehicle(aid)):
                        continue  # the ego, or a person riding inside a vehicle
                    heading = sumo_angle_to_heading(domain.getAngle(aid))
                    length, width, vclass = self._person_type(domain.getTypeID(aid))  # cached vType sizes
                    speed = float(domain.getSpeed(aid))
                    cls = class_of(vclass)
                    centre = front_to_centre(np.array(domain.getPosition(aid)[:2], dtype=float), heading, length)
                    out.append(AgentState(
                        agent_id=aid, position=centre, velocity=speed * unit_vector(heading), heading=heading,
                        speed=speed, length=length, width=width, vclass=cls, class_probs=one_hot(cls),
                    ))
        return tuple(out)

    def _history_of(self, aid: str) -> tuple[np.ndarray, np.ndarray]:
        """(H, 2) positions and (H,) validity, H = history_steps + 1, oldest first."""
        rows = self._history.get(aid, ())
        h, n, stride = self.history_steps + 1, self._step_index, self.history_stride
        steps = [n - (h - 1 - k) * stride for k in range(h)]
        first = rows[0][0]
        if rows[-1][0] - first == len(rows) - 1:  # seen at every step since ``first`` (the usual case)
            found = [rows[st - first] if st >= first else None for st in steps]
        else:  # gaps (out of range for a while): look the steps up
            by_step = {row[0]: row for row in rows}
            found = [by_step.get(st) for st in steps]
        valid = np.array([f is not None for f in found])
        hist = np.empty((h, 2))
        nxt = found[-1]  # the agent is seen now
        for k in range(h - 1, -1, -1):  # back-fill gaps with the next valid position
            if found[k] is not None:
                nxt = found[k]
            hist[k] = nxt[1], nxt[2]
        return hist, valid

    # ------------------------------------------------------------------ actuation

    def inject(self, position: np.ndarray, heading: float, speed: float) -> None:
        """Move the ego to centre ``position`` (2,) [m] with ``heading`` [rad] and ``speed``
        [m/s] (>= 0; SUMO cannot reverse, negative values are clipped to 0). Takes effect in
        the next ``step()``: after it the ego is exactly there (``moveToXY``, keepRoute=3, see
        the module docstring) and reports ``speed``.
        """
        self._require_ego()
        if not self.controlled:
            raise SumoError("inject() on an uncontrolled (expert) bridge")
        pos = np.asarray(position, dtype=float)
        if pos.shape != (2,) or not np.all(np.isfinite(pos)) or not math.isfinite(heading) \
                or not math.isfinite(speed):
            raise ValueError(f"inject: non-finite or malformed pose {position}, {heading}, {speed}")
        # setSpeed(-1) would hand control back to SUMO: never send a negative speed
        speed = max(0.0, float(speed))
        front = centre_to_front(pos, heading, self.ego_spec.length)
        vid = self.ego_spec.vehicle_id
        with self._call("moving the ego"):
            self._ls.vehicle.setSpeed(vid, speed)
            self._ls.vehicle.moveToXY(
                vid, "", -1, float(front[0]), float(front[1]), heading_to_sumo_angle(heading),
                keepRoute=3,
            )

    def show_plan(self, obs: Observation, agents: tuple[AgentState, ...], predictions: tuple,
                  plan: Any, planner: Any) -> None:
        """Draw one step's forecasts, keep-out regions and plan in sumo-gui (``sumo.gui``);
        nothing headless. ``agents`` and ``predictions`` are the ones the planner planned
        with, ``planner`` carries its ``p``, ``alpha`` and ``modes``. Takes effect at the next
        ``step()``, which is what sumo-gui displays (and screenshots)."""
        if self._view is None:
            return
        self._require()
        with self._call("drawing in sumo-gui"):
            self._view.draw(self._ls, obs, agents, predictions, plan, planner)

    # ------------------------------------------------------------------ road geometry

    def lane_shapes(self, vclass: Optional[str] = "passenger") -> list[tuple[str, np.ndarray, float]]:
        """(lane id, shape (P, 2) [m], width [m]) of every lane of the network, internal
        (junction) lanes included, that permits ``vclass`` (None: every lane, sidewalks and
        walking areas included)."""
        self._require()
        if self._lane_cache is None:
            ls = self._ls
            with self._call("reading lane shapes"):
                self._lane_cache = [
                    (lane, np.array(ls.lane.getShape(lane), dtype=float)[:, :2],
                     float(ls.lane.getWidth(lane)))
                    for lane in ls.lane.getIDList()
                ]
        if vclass is None:
            return list(self._lane_cache)
        return [s for s in self._lane_cache if self._permits(s[0], vclass)]

    def road_surfaces(self) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """(junction polygons, walking-area polygons), each (P, 2) [m]: the outline of every
        junction of the network (SUMO's node shape: the road surface between its stop lines,
        including the corners its internal lanes do not cover) and of every walking area (the
        pedestrians' corners, which a node's shape also covers where there are sidewalks).
        Internal junctions (ids starting with ':') and shapes of fewer than 3 points are left out."""
        self._require()
        ls = self._ls
        with self._call("reading junction shapes"):
            nodes = [np.array(ls.junction.getShape(j), dtype=float)[:, :2]
                     for j in ls.junction.getIDList() if not j.startswith(":")]
        walks = [shape for lane, shape, _ in self.lane_shapes(vclass=None) if WALKINGAREA_LANE.match(lane)]
        return [n for n in nodes if len(n) >= 3], [w for w in walks if len(w) >= 3]

    @property
    def other_level_edges(self) -> frozenset[str]:
        """Edges on another level than the ego's route (``sim.setup.grade_separated_edges``):
        vehicles on them are not observed (a road on a bridge over or under the route, with no
        junction between them, where SUMO lets vehicles pass through each other)."""
        return self._other_level

    @other_level_edges.setter
    def other_level_edges(self, edges) -> None:
        self._other_level = frozenset(edges)
        self._agents = {a: v for a, v in self._agents.items() if v.road not in self._other_level}

    def edge_junctions(self) -> dict[str, tuple[str, str]]:
        """{edge id: (from junction, to junction)} of every normal (non-internal) edge."""
        self._require()
        ls = self._ls
        with self._call("reading the edges' junctions"):
            return {e: (str(ls.edge.getFromJunction(e)), str(ls.edge.getToJunction(e)))
                    for e in ls.edge.getIDList() if not e.startswith(":")}

    def _permits(self, lane: str, vclass: str) -> bool:
        ls = self._ls
        allowed = ls.lane.getAllowed(lane)
        return (not allowed or vclass in allowed) and vclass not in ls.lane.getDisallowed(lane)

    def route_lanes(self) -> list[str]:
        """The lanes (normal and internal) the ego's route uses, in driving order.

        Per edge the lane is chosen so that it connects directly to the next edge's lane
        (no lane change needed), starting from the ego's insertion lane if possible. Where the
        route needs a lane change (no link of the current lane leads to a lane from which the
        rest of the route is drivable: a right turn followed by a left turn one block later on
        two-lane roads), the ego takes the link into the next edge whose lane is nearest to
        such a lane, through its junction lanes, and changes lanes along that edge: the edge
        then appears twice in a row, landing lane first (``route_lane_shapes`` joins the two
        with a lane change, ``lane_change_span``). Only without any link into the next edge
        does the list jump to its nearest usable lane.
        """
        self._require()
        ls = self._ls
        with self._call("reading the ego route"):
            if self.ego_present():
                edges = tuple(ls.vehicle.getRoute(self.ego_spec.vehicle_id))
            else:
                edges = tuple(self.ego_spec.route_edges)
            lanes = {e: [f"{e}_{i}" for i in range(ls.edge.getLaneNumber(e))] for e in edges}
            # only lanes a car may use (not sidewalks), unless the edge has none
            lanes = {e: [l for l in ll if self._permits(l, "passenger")] or ll for e, ll in lanes.items()}
            links = {
                l: [(t, via) for t, _p, _o, _f, via, *_ in ls.lane.getLinks(l)]
                for e in edges for l in lanes[e]
            }
            # backward pass: lanes from which the rest of the route is drivable without changes
            feasible: list[set[str]] = [set() for _ in edges]
            feasible[-1] = set(lanes[edges[-1]])
            for i in range(len(edges) - 2, -1, -1):
                after = feasible[i + 1]
                feasible[i] = {l for l in lanes[edges[i]] if any(t in after for t, _ in links[l])}
                if not feasible[i]:
                    nxt = set(lanes[edges[i + 1]])
                    feasible[i] = {l for l in lanes[edges[i]] if any(t in nxt for t, _ in links[l])}
                if not feasible[i]:
                    feasible[i] = set(lanes[edges[i]])
            cur = _closest_index(feasible[0], self._first_lane_index)
            seq = [cur]
            for i in range(1, len(edges)):
                cands = [(t, via) for t, via in links[cur] if t in feasible[i]]
                if cands:
                    target, via = min(cands, key=lambda c: abs(_lane_index(c[0]) - _lane_index(cur)))
                    seq += self._via_chain(via)
                else:  # the route needs a lane change
                    into = [(t, via) for t, via in links[cur] if t in lanes[edges[i]]]
                    if into:  # enter the edge through a junction lane, then change lanes on it
                        land, via = min(into, key=lambda c: (
                            min(abs(_lane_index(c[0]) - _lane_index(f)) for f in feasible[i]), _lane_index(c[0])))
                        seq += self._via_chain(via)
                        seq.append(land)
                    target = _closest_index(feasible[i], _lane_index(land if into else cur))
                seq.append(target)
                cur = target
        return seq

    def _via_chain(self, via: str) -> list[str]:
        """The internal lanes starting with ``via`` up to the next normal lane."""
        chain: list[str] = []
        while via and len(chain) < 16:  # a junction has at most a few internal segments
            chain.append(via)
            nxt = self._ls.lane.getLinks(via)
            via = nxt[0][4] if nxt else ""
        return chain

    def route_lane_shapes(self) -> list[tuple[str, np.ndarray, float]]:
        """(lane id, shape (P, 2) [m], speed limit [m/s]) of each lane of ``route_lanes()``, in
        driving order: internal junction lanes carry SUMO's turn speeds, so a reference built
        from them slows down for the turn."""
        self._require()
        out = []
        with self._call("reading route lane shapes"):
            for lane in self.route_lanes():
                shape = np.array(self._ls.lane.getShape(lane), dtype=float)[:, :2]
                out.append((lane, shape, float(self._ls.lane.getMaxSpeed(lane))))
        return join_lane_changes(out)

    # ------------------------------------------------------------------ safety reports

    def teleports(self) -> int:
        """Number of vehicles that started a teleport so far (0 with --time-to-teleport -1
        unless SUMO had to teleport, e.g. for a disconnected route)."""
        return self._teleports


#: [s] a lane change along an edge takes this long at the lane's speed limit (SUMO's
#: ``lanechange.duration`` in these runs is 3 s too)
LANE_CHANGE_TIME = 3.0
#: [m] bounds of a lane change's length along the edge
LANE_CHANGE_MIN, LANE_CHANGE_MAX = 15.0, 60.0
#: [m] a lane change starts this far into its edge (the car has left the junction and
#: straightened out) and ends this far before the edge's end (before the next stop line),
#: each at most a fifth of the edge
LANE_CHANGE_AFTER, LANE_CHANGE_BEFORE = 10.0, 15.0


def lane_change_span(edge_length: float, speed_limit: float) -> tuple[float, float]:
    """(start, end) [m] along an edge of ``edge_length`` [m] of a lane change whose lanes have
    ``speed_limit`` [m/s]: ``LANE_CHANGE_TIME`` at the limit, within [``LANE_CHANGE_MIN``,
    ``LANE_CHANGE_MAX``] m, starting ``LANE_CHANGE_AFTER`` m into the edge and ending at least
    ``LANE_CHANGE_BEFORE`` m before its end (each at most a fifth of the edge); on an edge too
    short for that the change spans the middle three fifths."""
    length = max(float(edge_length), 0.0)
    start = min(LANE_CHANGE_AFTER, 0.2 * length)
    stop_by = length - min(LANE_CHANGE_BEFORE, 0.2 * length)
    want = min(max(LANE_CHANGE_TIME * float(speed_limit), LANE_CHANGE_MIN), LANE_CHANGE_MAX)
    return start, max(min(start + want, stop_by), start)


def _clip_polyline(shape: np.ndarray, s0: float, s1: float) -> np.ndarray:
    """The part of polyline ``shape`` (P, 2) [m] between arc lengths s0 <= s1 [m] (clipped to
    the polyline), end points interpolated."""
    seg = np.linalg.norm(np.diff(shape, axis=0), axis=1)
    s = np.concatenate(([0.0], np.cumsum(seg)))
    s0, s1 = (min(max(v, 0.0), s[-1]) for v in (s0, s1))
    inner = shape[(s > s0) & (s < s1)]
    at = lambda v: np.array([np.interp(v, s, shape[:, 0]), np.interp(v, s, shape[:, 1])])
    return np.vstack([at(s0), inner, at(s1)])


def join_lane_changes(route: list[tuple[str, np.ndarray, float]]) -> list[tuple[str, np.ndarray, float]]:
    """Route lanes (lane id, shape (P, 2) [m], limit [m/s]) in driving order with every lane
    change along an edge (two normal lanes of the same edge in a row, see ``route_lanes``) made
    a drivable line: the first lane's shape up to the change's start, the second's from its end
    (``lane_change_span``), so the joined polyline runs diagonally across between them (the
    reference's smoothing rounds the corners) instead of along the first lane to its end and
    back. Other lanes are returned unchanged."""
    out = [(lane, np.asarray(shape, dtype=float), limit) for lane, shape, limit in route]
    for i in range(len(out) - 1):
        (a, sa, va), (b, sb, vb) = out[i], out[i + 1]
        if a.startswith(":") or b.startswith(":") or a.rsplit("_", 1)[0] != b.rsplit("_", 1)[0]:
            continue
        length = float(np.linalg.norm(np.diff(sb, axis=0), axis=1).sum())
        start, end = lane_change_span(length, min(va, vb))
        out[i] = (a, _clip_polyline(sa, 0.0, start), va)
        out[i + 1] = (b, _clip_polyline(sb, end, np.inf), vb)
    return out


def _collision_dict(c: Any) -> dict:
    return {
        "collider": c.collider, "victim": c.victim, "collider_type": c.colliderType,
        "victim_type": c.victimType, "collider_speed": float(c.colliderSpeed),
        "victim_speed": float(c.victimSpeed), "type": c.type, "lane": c.lane, "pos": float(c.pos),
    }


def _lane_index(lane: str) -> int:
    """Index of a normal lane from its id ``<edge>_<index>``."""
    return int(lane.rsplit("_", 1)[1])


def _closest_index(lanes: set[str], index: int) -> str:
    """The lane of ``lanes`` whose index is closest to ``index`` (ties: the lower index)."""
    return min(sorted(lanes), key=lambda l: (abs(_lane_index(l) - index), _lane_index(l)))
