"""The closed loop: observe -> predict -> plan -> drive -> record, one SUMO step at a time.

``run_episode`` sets an episode up and runs ``_drive``, a plain ``while`` loop (nuPlan's
simulation core is the model). The simulation step (0.1 s) is separate from the planner's dt
(0.3 s or 0.8 s): UA-SMPC re-plans every simulation step over its own horizon, and the ego
vehicle (``sim.vehicle``: a tracking controller driving a kinematic bicycle) follows the
plan's most likely mode for one simulation step (receding horizon). The vehicle's state is
injected into SUMO, whose drivers react to it.

An episode ends on arrival, at the time limit, or on a SUMO error; a collision is recorded and
the episode goes on, as in nuPlan (``scenario.end_on_at_fault_collision`` stops at the first
at-fault one instead). Metrics are computed from the recorded history after the episode.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import pandas as pd

from sumo_uasmpc import __version__
from sumo_uasmpc.config import RunConfig
from sumo_uasmpc.files import write_json, write_table, write_yaml
from sumo_uasmpc.planning import rules
from sumo_uasmpc.planning.clearance import Footprint, clear_of_road_edges
from sumo_uasmpc.planning.reference import RoutePath, lane_shape_points, reference_trajectory
from sumo_uasmpc.sim.outputs import RunFolder, run_folder
from sumo_uasmpc.sim.perception import PerceptionModel
from sumo_uasmpc.sim.recorder import EpisodeRecorder, StepRecord
from sumo_uasmpc.sim.vehicle import EgoVehicle, VehicleParams, VehicleState
from sumo_uasmpc.types import EgoState, Horizon, Observation, Plan, PlannerInput

log = logging.getLogger(__name__)

#: [m] the ego has arrived when its front bumper is this close to the end of its route, or would
#: pass it within the next step (it must not drive off the end of the last lane).
ARRIVAL_TOLERANCE = 0.5
#: [m] straight run-out appended to the route's end (see ``_route_path``)
RUNOUT = 60.0
#: agents observed beyond planner.a_max (followers are observed and scored, not planned around)
OBSERVE_EXTRA = 4
#: while held at a gate and standing, the "go" plan is tried every this many steps (0.3 s: a
#: driver's decision period; it saves a second solve on the other steps)
GATE_PROBE_EVERY = 3
#: [m/s] below this the ego counts as standing (for the gate's probing period)
STANDING_SPEED = 0.1


@dataclass(frozen=True)
class EpisodeResult:
    """What ``run_episode`` returns: the summary metrics, the termination reason and the tables."""

    summary: dict
    steps: pd.DataFrame
    agents: pd.DataFrame
    out_dir: Optional[Path] = None
    termination: str = ""
    extra: dict = field(default_factory=dict)


def vehicle_params(cfg: RunConfig) -> VehicleParams:
    """The ego vehicle of a run config."""
    e = cfg.ego
    return VehicleParams(length=e.length, width=e.width, wheelbase=e.wheelbase,
                         rear_axle_to_center=e.rear_axle_to_center, max_steering_angle=e.max_steering_angle,
                         max_steering_rate=e.max_steering_rate, max_accel=e.max_accel, max_decel=e.max_decel)


def _seed_everything(seed: int) -> None:
    """numpy's and (when loaded) torch's global seeds; SUMO gets ``--seed`` from the bridge and
    the perception model its own seeded generator."""
    from sumo_uasmpc.prediction import torch_runtime

    np.random.seed(seed)
    torch_runtime.seed(seed)


def _make_planner(cfg: RunConfig, horizon: Horizon):
    from sumo_uasmpc.config.run import planner_weights
    from sumo_uasmpc.planning.uasmpc import UASMPC, UASMPCConfig

    pc = cfg.planner
    q, r1, r2 = planner_weights(pc, horizon.dt)
    return UASMPC(UASMPCConfig(horizon=horizon, a_max=pc.a_max, modes=pc.modes, p=pc.p, alpha=pc.alpha,
                               policy=pc.policy, solver=pc.solver, infeasible=pc.infeasible, penalty=pc.penalty,
                               max_iter=pc.max_iter, chain_max_iter=pc.chain_max_iter, at_limit=pc.at_limit,
                               max_cpu_time=pc.max_cpu_time,
                               lateral_weight=pc.lateral_weight, keepout_frame=pc.keepout_frame,
                               rescue=None if pc.rescue == "none" else pc.rescue,
                               replan_period=min(cfg.scenario.step_length, horizon.dt) if pc.warm_shift == "replan" else None,
                               Q=(q, q), R1=(r1, r1), R2=(r2, r2)))


def _make_predictor(cfg: RunConfig, horizon: Horizon):
    """The configured predictor; a learned predictor's checkpoint must exist (ConfigError
    naming the field otherwise, before anything starts)."""
    from sumo_uasmpc.config import ConfigError
    from sumo_uasmpc.prediction.registry import LEARNED_PREDICTORS, make_predictor

    pc = cfg.predictor
    if pc.name == "constant_velocity":
        try:
            return make_predictor(pc.name, sigma2=pc.sigma2, calibration=pc.calibration, horizon=horizon,
                                  chance_level=cfg.planner.p)
        except ValueError as exc:  # the calibration file, named in the message
            raise ConfigError("predictor.calibration", "fitted", str(exc)) from None
    if pc.name not in LEARNED_PREDICTORS:  # registered by the user: it takes what it declares
        kwargs: dict = {"checkpoint": Path(pc.checkpoint)} if pc.checkpoint else {}
        if pc.calibration != "none":  # never dropped silently: a factory without it is refused
            kwargs["calibration"] = pc.calibration
        if pc.mode_rule != "default":
            kwargs["mode_rule"] = pc.mode_rule_object()
        try:
            return make_predictor(pc.name, **kwargs)
        except ValueError as exc:
            raise ConfigError("<config>", "predictor", str(exc)) from None
    from sumo_uasmpc.prediction.learned import default_checkpoint

    checkpoint = pc.checkpoint or default_checkpoint(pc.name, horizon)
    if not Path(checkpoint).is_file():
        raise ConfigError(str(checkpoint), "predictor.checkpoint", "checkpoint file not found")
    from sumo_uasmpc.prediction import torch_runtime

    torch_runtime.one_thread()
    try:
        return make_predictor(pc.name, checkpoint=Path(checkpoint), calibration=pc.calibration, horizon=horizon,
                              mode_rule=pc.mode_rule_object(), chance_level=cfg.planner.p)
    except ValueError as exc:  # corrupt, mismatched or uncalibrated checkpoint
        raise ConfigError(str(checkpoint), "predictor", str(exc).removeprefix(f"{checkpoint}: ")) from None


def run_episode(
    cfg: RunConfig,
    out_dir: Optional[Path] = None,
    *,
    progress: Optional[bool] = None,
    on_step: Optional[Callable[[int, float], None]] = None,
    replace: bool = False,
    gui=None,
) -> EpisodeResult:
    """Run one closed-loop episode and (if ``out_dir``) write its files.

    ``out_dir`` receives one whole run or is left as it was (``sim.outputs.run_folder``): it is
    checked before anything starts, built aside and renamed into place at the end; a folder
    that already holds a run is replaced only with ``replace``.

    ``on_step(index, time)`` is called after every SUMO step (progress reporting, fault
    injection in tests). ``gui`` (``sumo.gui.GuiOptions``): run in sumo-gui with the planner's
    layers drawn; closing its window ends the episode with ``termination = 'closed'``.

    Bad input (unknown scenario, edges, network) raises ``ConfigError``/``ScenarioError``
    before anything is written. A SUMO failure mid-episode ends the episode with
    ``termination = 'error: ...'``; SUMO is always closed.
    """
    from sumo_uasmpc.metrics.closed_loop import EpisodeLog, ttc_series
    from sumo_uasmpc.sim.expert import expert_trajectory
    from sumo_uasmpc.sim.setup import drivable_geometry, grade_separated_edges, lane_polygons, resolve_scenario
    from sumo_uasmpc.sumo.bridge import EgoSpec, GuiClosed, SumoBridge, SumoError

    show = cfg.logging.progress if progress is None else progress
    with run_folder(out_dir, replace=replace) as folder:
        scenario = resolve_scenario(cfg, folder.work)
        horizon = Horizon.named(cfg.planner.horizon)
        predictor = _make_predictor(cfg, horizon)
        planner = _make_planner(cfg, horizon)
        _seed_everything(cfg.seed)  # after the predictor, which may import torch
        ego_spec = EgoSpec(route_edges=tuple(scenario.ego_route), depart=scenario.ego_depart,
                           length=cfg.ego.length, width=cfg.ego.width, max_speed=cfg.ego.max_speed)
        run = scenario.sumo_run(seed=cfg.seed, step_length=cfg.scenario.step_length)
        expert = expert_trajectory(run, ego_spec, scenario.time_limit, radius=cfg.scenario.radius)

        recorder = EpisodeRecorder(keep_predictions=cfg.logging.predictions)
        termination = "error: SUMO did not start"
        path = lanes = lane_polys = None
        junctions: list = []
        walkingareas: list = []
        teleports = 0
        wall0 = time.perf_counter()
        # observe a few more agents than the planner takes: followers are left out of the plan
        bridge = SumoBridge(run, ego_spec, controlled=True, radius=cfg.scenario.radius,
                            a_max=cfg.planner.a_max + OBSERVE_EXTRA, gui=gui)
        try:
            bridge.start()
            route = bridge.route_lane_shapes()
            lanes = bridge.lane_shapes()
            junctions, walkingareas = bridge.road_surfaces()
            raw_route, _ = lane_shape_points([r[1] for r in route])
            drivable = drivable_geometry(lanes, raw_route, junctions=junctions, walkingareas=walkingareas)
            car = vehicle_params(cfg)
            path, route_end = _route_path(route, car.max_centre_curvature(), drivable,
                                          Footprint(car.length, car.width, car.rear_axle_to_center))
            lane_polys = lane_polygons(lanes, path.points)
            # roads crossing the route on a bridge (no junction): their vehicles are not neighbours
            bridge.other_level_edges = grade_separated_edges(lane_polys, [r[0] for r in route], junctions,
                                                             bridge.edge_junctions())
            if bridge.other_level_edges:
                log.info("not observed, on another level than the route: edges %s",
                         ", ".join(sorted(bridge.other_level_edges)))
            loop = _Loop(cfg, horizon, bridge, path, route_end,
                         rules.junction_zones(path, [(r[0], r[1]) for r in route]), predictor, planner, recorder,
                         on_step)
            termination = loop.drive(scenario.time_limit, show)
            teleports = bridge.teleports()
        except GuiClosed:  # the user closed the sumo-gui window: a clean end, files are written
            termination, teleports = "closed", bridge.teleports()
        except SumoError as exc:
            termination = f"error: {exc}"
            log.warning("episode ended by a SUMO error: %s", exc)
        finally:
            bridge.close()
        wall = time.perf_counter() - wall0

        steps = recorder.steps_frame()
        agents_df = recorder.agents_frame()
        steps = _add_derived_columns(steps, agents_df, cfg.scenario.step_length)
        episode_log = None
        if len(steps) and path is not None:
            episode_log = EpisodeLog(
                ego=steps, agents=agents_df, expert=expert, route=path.points,
                drivable=drivable,
                dt=cfg.scenario.step_length,
                sumo_collisions=int(steps["sumo_collision"].sum()),
                lanes=lane_polys, rear_axle_to_center=cfg.ego.rear_axle_to_center,
            )
            # per-step TTC [s] as the metric sees it (inf: no collision projected within 3 s)
            steps["ttc"] = ttc_series(episode_log)
        elif "ttc" not in steps:
            steps["ttc"] = pd.Series(dtype=float)
        summary = _summary(cfg, steps, episode_log, termination, wall, scenario)
        summary["sumo_teleports"] = int(teleports)
        if out_dir is not None:
            _write_outputs(folder, cfg, steps, agents_df, recorder, summary, scenario)
            folder.commit()
    return EpisodeResult(summary, steps, agents_df, out_dir, termination)


def _route_path(route: list[tuple[str, np.ndarray, float]],
                max_curvature: Optional[float] = None, surface=None,
                car: Optional[Footprint] = None) -> tuple[RoutePath, float]:
    """The route centreline (lane shapes in driving order) with a straight run-out of
    ``RUNOUT`` metres past the route's end, and the arc length [m] of the real end. The
    episode ends on arrival at the real end, so the reference has no reason to stop there
    (the SUMO expert does not stop either); the run-out keeps its positions defined.
    ``max_curvature`` [1/m]: turns of the smoothed centreline tighter than this are spread out
    (``RoutePath.max_curvature``; the loop passes the ego's tightest turn). With ``surface`` (the
    drivable area, shapely) and ``car``, the path swings wide where the car's footprint would
    leave the road (``clearance.clear_of_road_edges``)."""
    shapes = [r[1] for r in route]
    limits = [r[2] for r in route]
    last = np.asarray(shapes[-1], dtype=float)
    seg = last[-1] - last[-2] if len(last) > 1 else np.array([1.0, 0.0])
    direction = seg / max(float(np.hypot(*seg)), 1e-9)
    points, point_limits = lane_shape_points([*shapes, np.stack([last[-1], last[-1] + RUNOUT * direction])],
                                             [*limits, limits[-1]])

    def build(pts: np.ndarray, lim: Optional[np.ndarray]) -> RoutePath:
        return RoutePath(pts, speed_limits=lim, max_curvature=max_curvature)

    def end_of(path: RoutePath) -> float:
        return float(path.project(last[-1], s_hint=path.length - RUNOUT, window=5.0))

    if surface is None or car is None:
        path = build(points, point_limits)
    else:
        path, bumps = clear_of_road_edges(points, point_limits, build, surface, car, end_of)
        for b in bumps:
            log.info("reference swung %.2f m %s over route metres %.0f-%.0f: the footprint left the road there",
                     abs(b.shift), "left" if b.shift > 0 else "right", b.lo, b.hi)
    return path, end_of(path)


def footprint_contacts(obs: Observation) -> list[int]:
    """Indices of the observed agents whose oriented footprint touches the ego's: the ground
    truth of a collision. SUMO's own reports are only a cross-check (``sumo_collision``):
    SUMO checks gaps along lanes and reports an ego that passes a car laterally offset within
    the same lane, which is not a contact."""
    if not obs.agents:
        return []
    from sumo_uasmpc.metrics.geometry import footprint, footprints

    e = obs.ego
    arr = np.array([(a.position[0], a.position[1], a.heading, a.length, a.width) for a in obs.agents])
    # two rectangles can touch only if their circumscribed circles do: polygons for those alone
    reach = 0.5 * (math.hypot(e.length, e.width) + np.hypot(arr[:, 3], arr[:, 4])) + 1e-6
    near = np.flatnonzero(np.hypot(arr[:, 0] - e.position[0], arr[:, 1] - e.position[1]) <= reach)
    if len(near) == 0:
        return []
    ego_fp = footprint(e.position[0], e.position[1], e.heading, e.length, e.width)
    sub = arr[near]
    others = footprints(sub[:, 0], sub[:, 1], sub[:, 2], sub[:, 3], sub[:, 4])
    return [int(i) for i, o in zip(near, others) if ego_fp.intersects(o)]


@dataclass
class _Decision:
    """What the planning part of a step produced (for the record)."""

    plan: Plan
    planned: int
    gate: str
    predictions: tuple
    predict_ms: float
    plan_ms: float
    solve_ms: float  # the solver calls of the step's plans (both where the gate planned twice)


class _Loop:
    """The closed loop of one episode over a started bridge (a class only to share the
    episode's fixed parts between ``drive`` and its steps)."""

    def __init__(self, cfg: RunConfig, horizon: Horizon, bridge, path: RoutePath, route_end: float, zones,
                 predictor, planner, recorder: EpisodeRecorder, on_step) -> None:
        self.cfg, self.horizon, self.bridge, self.path, self.zones = cfg, horizon, bridge, path, zones
        self.route_end = route_end
        self.predictor, self.planner, self.recorder, self.on_step = predictor, planner, recorder, on_step
        self.hold_planner = None  # a second planner instance (own warm start) for gate holds
        self.perception = PerceptionModel(cfg.perception.noise, cfg.perception.correlation,
                                          cfg.perception.bias_scale, seed=cfg.seed)
        # a predictor that never reads class probabilities (constant velocity) needs no detector
        self.perceive = bool(getattr(predictor, "uses_class_probs", True))
        self.gate = rules.JunctionGate(cfg.ego.length)
        self.params = vehicle_params(cfg)
        self.vehicle: Optional[EgoVehicle] = None
        self.s_hint: Optional[float] = None
        self.held_steps = 0
        self.contacted: set[str] = set()

    # ------------------------------------------------------------------ the loop
    def drive(self, time_limit: float, show: bool) -> str:
        """Run until arrival, the time limit [s] after departure, or (optionally) an at-fault
        collision; returns the termination reason. The last row is the final state (no plan)."""
        t_start = self.bridge.time
        self.planner.reset()
        bar = _progress_bar(show, time_limit)
        try:
            while True:
                t_obs = time.perf_counter()
                obs = self.observe()
                s_now, d_now = self.path.frenet(obs.ego.position, s_hint=self.s_hint)
                self.s_hint = s_now
                contacts = footprint_contacts(obs)
                termination = self.termination(obs, s_now, contacts, t_start, time_limit)
                if termination:
                    self.record(obs, s_now, d_now, None, (t_obs, time.perf_counter()), contacts)
                    return termination
                t_pred = time.perf_counter()
                decision = self.decide(obs, s_now)
                t_plan = time.perf_counter()
                self.actuate(decision.plan)
                t_sumo = time.perf_counter()
                if self.on_step is not None:
                    self.on_step(len(self.recorder.steps), self.bridge.time)
                self.record(obs, s_now, d_now, decision, (t_obs, t_pred, t_plan, t_sumo), contacts)
                bar.update(self.cfg.scenario.step_length)
        finally:
            bar.close()

    def observe(self) -> Observation:
        """SUMO's observation with perceived class probabilities (for a predictor that reads
        them, see ``Predictor``) and the vehicle's own state as the ego (SUMO reports the pose
        it was given; accelerations are the vehicle's)."""
        obs = self.bridge.observe()
        if self.perceive:
            obs = self.perception.apply(obs, len(self.recorder.steps))
        if self.vehicle is None:  # the ego as SUMO inserted it: at rest on its lane
            self.vehicle = EgoVehicle(self.params, VehicleState.from_center(
                obs.ego.position, obs.ego.heading, obs.ego.speed, self.params), dt=self.cfg.scenario.step_length)
        st = self.vehicle.state
        ego = EgoState(position=st.center(self.params), velocity=st.center_velocity(self.params),
                       heading=st.heading, speed=st.speed, length=self.params.length, width=self.params.width,
                       acceleration=st.accel)
        return dataclasses.replace(obs, ego=ego)

    def termination(self, obs: Observation, s_now: float, contacts: list[int], t_start: float,
                    time_limit: float) -> str:
        # arrived once the front bumper would pass the route's end within the next step (the
        # last lane ends there: one more step at speed would put the front off the road)
        step = max(obs.ego.speed, 0.0) * self.cfg.scenario.step_length
        if s_now + obs.ego.length / 2 + step >= self.route_end - ARRIVAL_TOLERANCE:
            return "arrived"
        if obs.time - t_start >= time_limit:
            return "time_limit"
        if self.cfg.scenario.end_on_at_fault_collision and contacts:
            from sumo_uasmpc.metrics.closed_loop import contact_is_at_fault

            new = [i for i in contacts if obs.agents[i].agent_id not in self.contacted]
            self.contacted.update(obs.agents[i].agent_id for i in contacts)
            if any(contact_is_at_fault(obs.ego, obs.lane_id, obs.agents[i]) for i in new):
                return "collision"
        return ""

    def decide(self, obs: Observation, s_now: float) -> _Decision:
        """Predict, apply the rules of the road, plan (twice where a junction gate holds)."""
        cfg = self.cfg
        t0 = time.perf_counter()
        predictions = self.predictor.predict(obs, self.horizon)
        t1 = time.perf_counter()
        behind = rules.followers(self.path, s_now, obs.ego, obs.agents)
        past = rules.past_route_end(self.path, self.route_end, s_now, obs.agents, predictions)
        keep = [i for i, (follows, gone) in enumerate(zip(behind, past)) if not (follows or gone)][: cfg.planner.a_max]
        agents = tuple(obs.agents[i] for i in keep)
        kept = tuple(predictions[i] for i in keep)
        signal = rules.signal_stop(obs, s_now)
        stops = [p for p in (signal, rules.leader_stop_point(self.path, s_now, obs.ego, agents, self.horizon))
                 if p is not None]
        stop = min(stops) if stops else None
        pending = self.gate.pending(obs, s_now, self.zones, self.horizon)
        gate, plan, solve_ms = "none", None, 0.0
        if pending is not None:
            hold = pending.hold_at if stop is None else min(stop, pending.hold_at)
            standing = obs.ego.speed < STANDING_SPEED
            probe = pending.decide and not (self.held_steps and standing and self.held_steps % GATE_PROBE_EVERY)
            if not pending.decide:  # approaching: able to stop at the line, not deciding yet
                gate, stop = "approach", hold
            elif probe:
                ref = self.reference(obs, s_now, stop, pending.speed_caps, signal)
                plan = self.planner.plan(PlannerInput(obs.ego, agents, kept, ref))
                solve_ms += plan.solve_time_ms
                clear = rules.plan_is_clear(plan, ref, self.path, pending.zone, s_now, cfg.ego.length) and \
                    not rules.passage_conflict(ref, self.path, pending.zone, s_now, obs.ego, agents, kept,
                                               self.horizon)
                gate = "go" if clear else "hold"
            else:
                gate = "hold"
            if gate == "hold":  # the second planner keeps the hold plan's own warm start
                ref = self.reference(obs, s_now, hold, pending.speed_caps, signal)
                plan = self._hold_planner().plan(PlannerInput(obs.ego, agents, kept, ref))
                solve_ms += plan.solve_time_ms
            self.held_steps = 0 if gate == "go" else self.held_steps + 1
        else:
            self.held_steps = 0
        if plan is None:
            ref = self.reference(obs, s_now, stop, pending.speed_caps if pending is not None else (), signal)
            plan = self.planner.plan(PlannerInput(obs.ego, agents, kept, ref))
            solve_ms += plan.solve_time_ms
        decision = _Decision(plan, len(agents), gate, predictions, 1e3 * (t1 - t0), 1e3 * (time.perf_counter() - t1),
                             solve_ms)
        self.bridge.show_plan(obs, agents, kept, plan, cfg.planner)  # sumo-gui only
        return decision

    def reference(self, obs: Observation, s_now: float, stop: Optional[float], caps=(),
                  signal: Optional[float] = None):
        """The reference to ``stop`` [m] (or none); ``signal`` [m]: this step's red-light stop
        point, approached gently when it is the binding stop (a leader's moves with the leader)."""
        ego_cfg, limit = self.cfg.ego, obs.speed_limit
        at_signal = stop is not None and signal is not None and stop == signal
        return reference_trajectory(
            self.path, obs.ego, self.horizon,
            desired_speed=ego_cfg.desired_speed or ego_cfg.desired_speed_ratio * limit,
            speed_limit=limit, max_accel=ego_cfg.max_accel, max_decel=ego_cfg.comfort_decel,
            s_hint=s_now, stop_at=stop, speed_caps=caps,
            stop_decel=rules.SIGNAL_APPROACH_DECEL if at_signal else None,
        )

    def _hold_planner(self):
        if self.hold_planner is None:
            self.hold_planner = _make_planner(self.cfg, self.horizon)
        return self.hold_planner

    def actuate(self, plan: Plan) -> None:
        """Drive the vehicle along the plan's most likely mode for one step, inject it, step SUMO."""
        mode = int(np.argmax(plan.mode_weights))
        st = self.vehicle.drive(plan.positions[mode], self.horizon.dt, plan.controls[mode])
        self.bridge.inject(st.center(self.params), st.heading, st.speed)
        self.bridge.step()

    # ------------------------------------------------------------------ history
    def record(self, obs: Observation, s_now: float, d_now: float, decision: Optional[_Decision],
               times: tuple[float, ...], contacts: list[int]) -> None:
        """One row of the history. Without a decision (the final state) the plan fields are NaN."""
        nan = float("nan")
        ms = [1e3 * (b - a) for a, b in zip(times[:-1], times[1:])] + [nan] * (5 - len(times))
        ego, st = obs.ego, self.vehicle.state
        plan = decision.plan if decision is not None else None
        self.recorder.add(
            StepRecord(
                t=obs.time, x=float(ego.position[0]), y=float(ego.position[1]), heading=ego.heading,
                speed=ego.speed, length=ego.length, width=ego.width, accel=st.accel, steering=st.steering,
                yaw_rate=st.yaw_rate, yaw_accel=st.yaw_accel,
                ux=float(plan.control[0]) if plan else nan, uy=float(plan.control[1]) if plan else nan,
                route_s=s_now, route_d=d_now, lane_id=obs.lane_id, speed_limit=obs.speed_limit,
                observe_ms=ms[0], predict_ms=decision.predict_ms if decision else nan,
                plan_ms=decision.plan_ms if decision else nan, solve_ms=decision.solve_ms if decision else nan,
                sumo_ms=ms[2] if decision else nan,
                solver_status=plan.status if plan else "final_state",
                solver_message=plan.solver_message if plan else "",
                solver_iterations=plan.iterations if plan else 0,
                solver_success=plan.success if plan else True,
                fallback=plan.fallback if plan else "none",
                violation=float(getattr(plan, "violation", 0.0)) if plan else 0.0,
                gate=decision.gate if decision else "none",
                n_agents=len(obs.agents), n_planned=decision.planned if decision else 0,
                collision=bool(contacts), sumo_collision=bool(obs.sumo_collisions),
            ),
            obs, decision.predictions if decision else (), plan,
        )


class _NoBar:
    """The progress bar of an episode that shows none. (A disabled tqdm still makes tqdm's
    multiprocessing lock, a named semaphore that a sweep worker killed mid-run would leak.)"""

    def update(self, n: float) -> None:
        pass

    def close(self) -> None:
        pass


def _progress_bar(show: bool, total: float):
    if not show:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=round(total, 1), unit="sim s", leave=False,
                bar_format="{l_bar}{bar}| {n:.1f}/{total:.0f} sim s [{elapsed}<{remaining}]")


def _add_derived_columns(steps: pd.DataFrame, agents: pd.DataFrame, dt: float) -> pd.DataFrame:
    """Jerk [m/s^3] (finite difference of the vehicle's acceleration) and the footprint
    distance to the nearest agent [m]."""
    from sumo_uasmpc.metrics.geometry import min_distance_series

    steps = steps.copy()
    if steps.empty:
        for c in ("jerk", "min_dist"):
            steps[c] = pd.Series(dtype=float)
        return steps
    accel = steps["accel"].to_numpy()
    steps["jerk"] = np.gradient(accel, dt) if len(accel) > 1 else np.zeros_like(accel)
    steps["min_dist"] = min_distance_series(steps, agents)
    return steps


def _summary(cfg: RunConfig, steps: pd.DataFrame, episode_log, termination: str, wall: float,
             scenario) -> dict:
    from sumo_uasmpc.metrics.closed_loop import compute_closed_loop_metrics
    from sumo_uasmpc.sumo.runtime import sumo_version

    n = len(steps)
    metrics = compute_closed_loop_metrics(episode_log) if episode_log is not None else {}
    sim_time = n * cfg.scenario.step_length
    planned = steps[steps["solver_status"] != "final_state"] if n else steps
    plan_ms = planned["plan_ms"].dropna().to_numpy() if n else np.array([])
    plan_ms = plan_ms if len(plan_ms) else np.array([np.nan])
    summary = dict(metrics)
    summary.update(
        termination=termination,
        arrived=termination == "arrived",
        solver_failures=int((~planned["solver_success"].astype(bool)).sum()) if n else 0,
        fallback_steps=int((planned["fallback"] != "none").sum()) if n else 0,
        violation_steps=int((planned["solver_status"] == "violation").sum()) if n else 0,
        max_violation=float(planned["violation"].max()) if len(planned) else 0.0,
        gate_hold_steps=int((planned["gate"] == "hold").sum()) if n else 0,
        gate_approach_steps=int((planned["gate"] == "approach").sum()) if n else 0,
        plan_time_ms_median=float(np.median(plan_ms)),
        plan_time_ms_p95=float(np.percentile(plan_ms, 95)),
        predict_time_ms_median=float(np.nanmedian(steps["predict_ms"])) if n > 1 else float("nan"),
        steps=n,
        sim_time_s=sim_time,
        wall_time_s=wall,
        real_time_factor=sim_time / wall if wall > 0 else float("nan"),
        min_distance_m=float(steps["min_dist"].min()) if n else float("nan"),
        max_route_offset_m=float(steps["route_d"].abs().max()) if n else float("nan"),
        scenario=scenario.name,
        predictor=cfg.predictor.name,
        horizon=cfg.planner.horizon,
        alpha=cfg.planner.alpha,
        p=cfg.planner.p,
        seed=cfg.seed,
        config_hash=cfg.config_hash(),
        package_version=__version__,
        sumo_version=sumo_version(),
    )
    return summary


def _write_outputs(folder: RunFolder, cfg: RunConfig, steps: pd.DataFrame, agents: pd.DataFrame,
                   recorder: EpisodeRecorder, summary: dict, scenario) -> None:
    """The run's files into the staging folder (``folder.commit`` moves them into place).
    ``config.yaml`` is the config alone, so that ``sumo-uasmpc run DIR/config.yaml`` runs the
    run again; the resolved scenario is ``scenario.yaml``, with generated traffic kept in the
    run folder (``routes/``) instead of naming a deleted temporary file."""
    out = folder.files
    write_table(out / "steps.parquet", steps)
    write_table(out / "agents.parquet", agents)
    if recorder.keep_predictions:
        write_table(out / "predictions.parquet", recorder.predictions_frame())
        write_table(out / "plans.parquet", recorder.plans_frame())
    write_yaml(out / "config.yaml", cfg.to_dict())
    resolved = scenario.describe()
    resolved["route_files"] = [folder.keep(p) for p in resolved["route_files"]]
    write_yaml(out / "scenario.yaml", resolved)
    write_json(out / "summary.json", summary)
