"""The closed loop: observe -> predict -> plan -> inject -> record, one SUMO step at a time.

``run_episode`` is a plain function with a readable ``while`` loop (nuPlan's simulation core
is the model). The simulation step (0.1 s) is separate from the planner's dt (0.3 s or 0.8 s):
UA-SMPC re-plans every simulation step over its own horizon, and the ego applies the plan's
first control for one simulation step (receding horizon).

Actuation. The planner's first control u_0 is a world-frame velocity [m/s]. The ego realises
it through actuator limits (``EgoConfig.max_accel``/``max_decel`` on the speed, ``MAX_YAW_RATE``
on the heading): the speed moves towards |u_0|, the heading towards the direction of u_0, and the
centre advances by speed * step along the new heading. With the limits inactive this is exactly
the single integrator x <- x + step * u_0 of the paper.

Metrics are computed from the recorded history after the episode, never inside the loop.
"""

from __future__ import annotations

import logging
import math
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import pandas as pd

from sumo_uasmpc import __version__
from sumo_uasmpc.config import RunConfig
from sumo_uasmpc.sim.perception import PerceptionModel
from sumo_uasmpc.planning.reference import is_follower, leader_stop_point, reference_trajectory
from sumo_uasmpc.files import write_json, write_table, write_yaml
from sumo_uasmpc.sim.recorder import EpisodeRecorder, StepRecord
from sumo_uasmpc.types import EgoState, Horizon, Observation, Plan, PlannerInput

log = logging.getLogger(__name__)

#: [rad/s] heading-rate limit of the ego actuator (nuPlan's comfort bound is 0.95 rad/s; a car
#: can turn faster in an emergency).
MAX_YAW_RATE = 1.5
#: [m] smallest turning radius of the ego: a car's heading turns by at most distance / radius,
#: so it cannot rotate on the spot while creeping.
MIN_TURN_RADIUS = 5.0
#: [rad/s^2] how fast the yaw rate may change (nuPlan's comfort bound is 1.93 rad/s^2).
MAX_YAW_ACCEL = 1.5
#: [m] the ego has arrived when its front bumper is this close to the end of its route (it
#: must not drive off the end of the last lane: that would leave the drivable area).
ARRIVAL_TOLERANCE = 0.5
#: [m] the ego's front bumper stops this far before a red light's stop line.
STOP_LINE_MARGIN = 1.0
#: agents observed beyond planner.a_max (followers are observed and scored, not planned around)
OBSERVE_EXTRA = 4
#: [m/s^2] deceleration the reference uses to stop (``reference_trajectory``'s max_decel).
COMFORT_DECEL = 3.0


@dataclass(frozen=True)
class EpisodeResult:
    """What ``run_episode`` returns: the summary metrics, the termination reason and the tables."""

    summary: dict
    steps: pd.DataFrame
    agents: pd.DataFrame
    out_dir: Optional[Path] = None
    termination: str = ""
    extra: dict = field(default_factory=dict)


def actuate(
    ego: EgoState, control: np.ndarray, step: float, max_accel: float, max_decel: float,
    yaw_rate: float = 0.0,
) -> tuple[np.ndarray, float, float, float]:
    """Apply a planned world-frame velocity ``control`` (2,) [m/s] for ``step`` seconds.

    Returns the new centre position (2,) [m], heading [rad], speed [m/s] and yaw rate [rad/s]
    after the actuator limits: speed change within [-max_decel, max_accel] * step; yaw rate
    within MAX_YAW_RATE and distance travelled / MIN_TURN_RADIUS, and changing by at most
    MAX_YAW_ACCEL * step from the previous step's ``yaw_rate`` (a steering wheel turns at a
    finite rate). A command pointing backwards (more than 90 degrees off the heading) or
    below 0.1 m/s means "brake": the target speed is 0 and the heading is kept (a car neither
    reverses nor spins in place).
    """
    forward = np.array([math.cos(ego.heading), math.sin(ego.heading)])
    cmd_speed = float(np.hypot(control[0], control[1]))
    moving = cmd_speed > 0.1 and float(control @ forward) > 0.0
    target_speed = cmd_speed if moving else 0.0
    speed = float(np.clip(target_speed, ego.speed - max_decel * step, ego.speed + max_accel * step))
    speed = max(speed, 0.0)
    wanted = 0.0  # [rad/s] the yaw rate that would point the heading along the command
    if moving:
        target = math.atan2(control[1], control[0])
        wanted = ((target - ego.heading + math.pi) % (2 * math.pi) - math.pi) / step
    rate = float(np.clip(wanted, yaw_rate - MAX_YAW_ACCEL * step, yaw_rate + MAX_YAW_ACCEL * step))
    max_rate = min(MAX_YAW_RATE, speed / MIN_TURN_RADIUS)
    rate = float(np.clip(rate, -max_rate, max_rate))
    heading = (ego.heading + rate * step + math.pi) % (2 * math.pi) - math.pi
    position = ego.position + speed * step * np.array([math.cos(heading), math.sin(heading)])
    return position, heading, speed, rate


def _seed_everything(seed: int) -> None:
    """numpy's and (when loaded) torch's global seeds; SUMO gets ``--seed`` from the bridge and
    the perception model its own seeded generator."""
    import sys

    np.random.seed(seed)
    if "torch" in sys.modules:
        sys.modules["torch"].manual_seed(seed)


def _make_planner(cfg: RunConfig, horizon: Horizon):
    from sumo_uasmpc.planning.uasmpc import UASMPC, UASMPCConfig

    pc = cfg.planner
    return UASMPC(
        UASMPCConfig(
            horizon=horizon,
            a_max=pc.a_max,
            modes=pc.modes,
            p=pc.p,
            alpha=pc.alpha,
            policy=pc.policy,
            max_cpu_time=pc.max_cpu_time,
        )
    )


def _make_predictor(cfg: RunConfig, horizon: Horizon):
    """The configured predictor; a learned predictor's checkpoint must exist (ConfigError
    naming the field otherwise, before anything starts)."""
    from sumo_uasmpc.config import ConfigError
    from sumo_uasmpc.prediction.registry import make_predictor

    pc = cfg.predictor
    if pc.name == "constant_velocity":
        try:
            return make_predictor(pc.name, sigma2=pc.sigma2, calibration=pc.calibration, horizon=horizon)
        except ValueError as exc:  # the calibration file, named in the message
            raise ConfigError("predictor.calibration", "fitted", str(exc)) from None
    from sumo_uasmpc.prediction.learned import default_checkpoint

    checkpoint = pc.checkpoint or default_checkpoint(pc.name, horizon)
    if not Path(checkpoint).is_file():
        raise ConfigError(str(checkpoint), "predictor.checkpoint", "checkpoint file not found")
    import torch

    # A small model runs fastest on one thread; torch's default of one thread per core made
    # each step ~300 ms by contending with SUMO and IPOPT.
    torch.set_num_threads(1)
    try:
        return make_predictor(pc.name, checkpoint=Path(checkpoint), calibration=pc.calibration, horizon=horizon)
    except ValueError as exc:  # corrupt, mismatched or uncalibrated checkpoint
        raise ConfigError(str(checkpoint), "predictor", str(exc).removeprefix(f"{checkpoint}: ")) from None


def run_episode(
    cfg: RunConfig,
    out_dir: Optional[Path] = None,
    *,
    progress: Optional[bool] = None,
    on_step: Optional[Callable[[int, float], None]] = None,
) -> EpisodeResult:
    """Run one closed-loop episode and (if ``out_dir``) write its files.

    ``on_step(index, time)`` is called after every SUMO step (progress reporting, fault
    injection in tests).

    Bad input (unknown scenario, edges, network) raises ``ConfigError``/``ScenarioError``
    before anything is written. A SUMO failure mid-episode ends the episode with
    ``termination = 'error: ...'``; SUMO is always closed.
    """
    from sumo_uasmpc.sim.setup import drivable_geometry, resolve_scenario
    from sumo_uasmpc.sim.expert import expert_trajectory
    from sumo_uasmpc.metrics.closed_loop import EpisodeLog, ttc_series
    from sumo_uasmpc.planning.reference import RoutePath
    from sumo_uasmpc.sumo.bridge import EgoSpec, SumoBridge, SumoError

    show = cfg.logging.progress if progress is None else progress
    with tempfile.TemporaryDirectory(prefix="sumo_uasmpc_") as work:
        scenario = resolve_scenario(cfg, Path(work))
        horizon = Horizon.named(cfg.planner.horizon)
        predictor = _make_predictor(cfg, horizon)
        planner = _make_planner(cfg, horizon)
        _seed_everything(cfg.seed)  # after the predictor, which may import torch
        ego_spec = EgoSpec(
            route_edges=tuple(scenario.ego_route),
            depart=scenario.ego_depart,
            length=cfg.ego.length,
            width=cfg.ego.width,
            max_speed=cfg.ego.max_speed,
        )
        run = scenario.sumo_run(seed=cfg.seed, step_length=cfg.scenario.step_length)
        expert = expert_trajectory(run, ego_spec, scenario.time_limit, radius=cfg.scenario.radius)

        recorder = EpisodeRecorder(keep_predictions=cfg.logging.predictions)
        termination = "error: SUMO did not start"
        sumo_collisions = 0
        path = lanes = None
        wall0 = time.perf_counter()
        # observe a few more agents than the planner takes: followers are left out of the plan
        bridge = SumoBridge(run, ego_spec, controlled=True, radius=cfg.scenario.radius,
                            a_max=cfg.planner.a_max + OBSERVE_EXTRA)
        planner.reset()
        try:
            bridge.start()
            route = bridge.route_lane_shapes()
            path = RoutePath.from_lane_shapes([r[1] for r in route],
                                              speed_limits=[r[2] for r in route])
            lanes = bridge.lane_shapes()
            perception = PerceptionModel(cfg.perception.noise, cfg.perception.correlation,
                                         cfg.perception.bias_scale, seed=cfg.seed)
            loop = _Loop(cfg, horizon, bridge, path, predictor, planner, perception, recorder,
                         on_step)
            termination = loop.drive(scenario.time_limit, show)
            sumo_collisions = loop.sumo_collisions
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
                drivable=drivable_geometry(lanes, path.points),
                dt=cfg.scenario.step_length, sumo_collisions=sumo_collisions,
            )
            # per-step TTC [s] as the metric sees it (inf: no collision projected within 3 s)
            steps["ttc"] = ttc_series(episode_log)
        elif "ttc" not in steps:
            steps["ttc"] = pd.Series(dtype=float)
        summary = _summary(cfg, steps, episode_log, termination, wall, scenario)
        if out_dir is not None:
            _write_outputs(Path(out_dir), cfg, steps, agents_df, recorder, summary, scenario)
    return EpisodeResult(summary, steps, agents_df, out_dir, termination)


def footprints_touch(obs: Observation) -> bool:
    """True when the ego's oriented footprint touches any observed agent's: the ground-truth
    collision that ends an episode. SUMO's own reports are only a cross-check (counted in
    ``sumo_collisions``): SUMO checks gaps along lanes and reports an ego that passes a car
    laterally offset within the same lane, which is not a contact."""
    if not obs.agents:
        return False
    from sumo_uasmpc.metrics.geometry import footprint, footprints

    e = obs.ego
    ego_fp = footprint(e.position[0], e.position[1], e.heading, e.length, e.width)
    arr = np.array([(a.position[0], a.position[1], a.heading, a.length, a.width) for a in obs.agents])
    others = footprints(arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3], arr[:, 4])
    return bool(any(ego_fp.intersects(o) for o in others))


class _Loop:
    """The closed loop of one episode over a started bridge (kept as a class only to share
    the episode's fixed parts between ``drive`` and ``_step``)."""

    def __init__(self, cfg: RunConfig, horizon: Horizon, bridge, path, predictor, planner,
                 perception, recorder: EpisodeRecorder, on_step) -> None:
        self.cfg, self.horizon, self.bridge, self.path = cfg, horizon, bridge, path
        self.predictor, self.planner, self.recorder, self.on_step = predictor, planner, recorder, on_step
        self.perception = perception
        self.sumo_collisions = 0
        self.yaw_rate = 0.0  # [rad/s] the actuator's state

    def drive(self, time_limit: float, show: bool) -> str:
        """Run until arrival, collision or ``time_limit`` [s] after the ego's departure;
        returns the termination reason. The last recorded row is the final state (no plan)."""
        bridge, path = self.bridge, self.path
        t_start = bridge.time
        s_hint: Optional[float] = None
        bar = _progress_bar(show, time_limit)
        try:
            while True:
                t_obs = time.perf_counter()
                # perceived class probabilities replace the bridge's one-hot true classes
                obs = self.perception.apply(bridge.observe(), len(self.recorder.steps))
                s_now = path.project(obs.ego.position, s_hint=s_hint)
                s_hint = s_now
                contact = footprints_touch(obs)
                termination = (
                    "collision" if contact
                    else "arrived" if s_now + obs.ego.length / 2 >= path.length - ARRIVAL_TOLERANCE
                    else "time_limit" if obs.time - t_start >= time_limit
                    else ""
                )
                if termination:
                    self._record(obs, s_now, t_obs, None, None, (), None, contact, False)
                    return termination
                self._step(obs, s_now, t_obs, contact)
                bar.update(self.cfg.scenario.step_length)
        finally:
            bar.close()

    def _step(self, obs: Observation, s_now: float, t_obs: float, contact: bool) -> None:
        """Predict, plan, inject, step SUMO, record."""
        cfg, bridge = self.cfg, self.bridge
        t0 = time.perf_counter()
        predictions = self.predictor.predict(obs, self.horizon)
        t1 = time.perf_counter()
        # the planner gets the nearest A_max agents that are not followers in the ego's lane
        keep = [i for i, a in enumerate(obs.agents)
                if not is_follower(self.path, s_now, obs.ego, a)][: cfg.planner.a_max]
        agents = tuple(obs.agents[i] for i in keep)
        limit = bridge.speed_limit()
        stops = [p for p in (self._stop_line(s_now, obs.ego.speed),
                             leader_stop_point(self.path, s_now, obs.ego, agents, self.horizon))
                 if p is not None]
        reference = reference_trajectory(
            self.path, obs.ego, self.horizon,
            desired_speed=cfg.ego.desired_speed or cfg.ego.desired_speed_ratio * limit,
            speed_limit=limit, s_hint=s_now, stop_at=min(stops) if stops else None,
        )
        plan: Plan = self.planner.plan(PlannerInput(
            obs.ego, agents, tuple(predictions[i] for i in keep), reference
        ))
        t2 = time.perf_counter()
        position, heading, speed, self.yaw_rate = actuate(
            obs.ego, plan.control, cfg.scenario.step_length, cfg.ego.max_accel, cfg.ego.max_decel,
            self.yaw_rate,
        )
        bridge.inject(position, heading, speed)
        bridge.step()
        t3 = time.perf_counter()
        if self.on_step is not None:
            self.on_step(len(self.recorder.steps), bridge.time)
        collisions = bridge.ego_collisions()
        self.sumo_collisions += len(collisions)
        timing = (t0 - t_obs, t1 - t0, t2 - t1, t3 - t2)
        self._record(obs, s_now, t_obs, plan, speed, predictions, timing, contact,
                     bool(collisions), limit, planned=len(agents))

    def _stop_line(self, s_now: float, speed: float) -> Optional[float]:
        """Arc length [m] where the ego's centre must stop for the next traffic light, or None.

        Red (and red-yellow) means stop; yellow means stop if the line can be reached at the
        reference's comfortable deceleration, else go on (as a driver would); green goes.
        """
        signal = self.bridge.next_signal()
        if signal is None:
            return None
        dist, state = signal  # [m] from the front bumper to the stop line
        can_stop = dist >= speed * speed / (2.0 * COMFORT_DECEL)
        if state in "rRu" or (state in "yY" and can_stop):
            return s_now + dist - STOP_LINE_MARGIN
        return None

    def _record(self, obs: Observation, s_now: float, t_obs: float, plan: Optional[Plan],
                applied: Optional[float], predictions, timing, contact: bool,
                sumo_collision: bool, limit: Optional[float] = None, planned: int = 0) -> None:
        """One row of the history. Without a plan (the final state) the plan fields are NaN."""
        nan = float("nan")
        observe_ms, predict_ms, plan_ms, sumo_ms = (
            (1e3 * (time.perf_counter() - t_obs), nan, nan, nan) if timing is None
            else tuple(1e3 * x for x in timing)
        )
        ego = obs.ego
        self.recorder.add(
            StepRecord(
                t=obs.time, x=float(ego.position[0]), y=float(ego.position[1]),
                heading=ego.heading, speed=ego.speed, length=ego.length, width=ego.width,
                ux=float(plan.control[0]) if plan else nan,
                uy=float(plan.control[1]) if plan else nan,
                applied_speed=applied if applied is not None else nan,
                route_s=s_now, lane_id=self.bridge.ego_lane(),
                speed_limit=limit if limit is not None else self.bridge.speed_limit(),
                observe_ms=observe_ms, predict_ms=predict_ms, plan_ms=plan_ms, sumo_ms=sumo_ms,
                solver_status=plan.status if plan else "final_state",
                solver_iterations=plan.iterations if plan else 0,
                solver_success=plan.success if plan else True,
                fallback=plan.fallback if plan else "none",
                n_agents=len(obs.agents), n_planned=planned, collision=contact,
                sumo_collision=sumo_collision,
            ),
            obs, predictions, plan,
        )


def _progress_bar(show: bool, total: float):
    from tqdm import tqdm

    return tqdm(total=round(total, 1), unit="sim s", disable=not show, leave=False,
                bar_format="{l_bar}{bar}| {n:.1f}/{total:.0f} sim s [{elapsed}<{remaining}]")


def _add_derived_columns(steps: pd.DataFrame, agents: pd.DataFrame, dt: float) -> pd.DataFrame:
    """Acceleration [m/s^2], jerk [m/s^3] (finite differences of the logged speed), the
    footprint distance to the nearest agent [m] and the per-step TTC [s]."""
    from sumo_uasmpc.metrics.geometry import min_distance_series

    steps = steps.copy()
    if steps.empty:
        for c in ("accel", "jerk", "min_dist"):
            steps[c] = pd.Series(dtype=float)
        return steps
    speed = steps["speed"].to_numpy()
    accel = np.gradient(speed, dt) if len(speed) > 1 else np.zeros_like(speed)
    jerk = np.gradient(accel, dt) if len(speed) > 1 else np.zeros_like(speed)
    steps["accel"] = accel
    steps["jerk"] = jerk
    steps["min_dist"] = min_distance_series(steps, agents)
    return steps


def _summary(cfg: RunConfig, steps: pd.DataFrame, episode_log, termination: str, wall: float,
             scenario) -> dict:
    from sumo_uasmpc.metrics.closed_loop import compute_closed_loop_metrics
    from sumo_uasmpc.sumo.runtime import sumo_version

    n = len(steps)
    metrics = compute_closed_loop_metrics(episode_log) if episode_log is not None else {}
    sim_time = n * cfg.scenario.step_length
    plan_ms = steps["plan_ms"].dropna().to_numpy() if n else np.array([])
    plan_ms = plan_ms if len(plan_ms) else np.array([np.nan])
    summary = dict(metrics)
    summary.update(
        termination=termination,
        arrived=termination == "arrived",
        solver_failures=int((~steps["solver_success"]).sum()) if n else 0,
        fallback_steps=int((steps["fallback"] != "none").sum()) if n else 0,
        plan_time_ms_median=float(np.median(plan_ms)),
        plan_time_ms_p95=float(np.percentile(plan_ms, 95)),
        predict_time_ms_median=float(np.nanmedian(steps["predict_ms"])) if n > 1 else float("nan"),
        steps=n,
        sim_time_s=sim_time,
        wall_time_s=wall,
        real_time_factor=sim_time / wall if wall > 0 else float("nan"),
        min_distance_m=float(steps["min_dist"].min()) if n else float("nan"),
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


def _write_outputs(out: Path, cfg: RunConfig, steps: pd.DataFrame, agents: pd.DataFrame,
                   recorder: EpisodeRecorder, summary: dict, scenario) -> None:
    out.mkdir(parents=True, exist_ok=True)
    write_table(out / "steps.parquet", steps)
    write_table(out / "agents.parquet", agents)
    if recorder.keep_predictions:
        write_table(out / "predictions.parquet", recorder.predictions_frame())
        write_table(out / "plans.parquet", recorder.plans_frame())
    resolved = cfg.to_dict()
    resolved["resolved_scenario"] = scenario.describe()
    write_yaml(out / "config.yaml", resolved)
    write_json(out / "summary.json", summary)
