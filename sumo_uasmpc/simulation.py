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
from sumo_uasmpc.config import PROJECT_ROOT, ConfigError, RunConfig
from sumo_uasmpc.recorder import EpisodeRecorder, StepRecord, write_json, write_table, write_yaml
from sumo_uasmpc.types import EgoState, Horizon, Observation, Plan, PlannerInput

log = logging.getLogger(__name__)

#: [rad/s] heading-rate limit of the ego actuator (nuPlan's comfort bound is 0.95 rad/s; a car
#: can turn faster in an emergency).
MAX_YAW_RATE = 1.5
#: [m] the ego has arrived when it is this close to the end of its route.
ARRIVAL_TOLERANCE = 2.0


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
    ego: EgoState, control: np.ndarray, step: float, max_accel: float, max_decel: float
) -> tuple[np.ndarray, float, float]:
    """Apply a planned world-frame velocity ``control`` (2,) [m/s] for ``step`` seconds.

    Returns the new centre position (2,) [m], heading [rad] and speed [m/s] after the actuator
    limits: speed change within [-max_decel, max_accel] * step, heading change within
    MAX_YAW_RATE * step. A command pointing backwards (more than 90 degrees off the heading) or
    below 0.1 m/s means "brake": the target speed is 0 and the heading is kept (a car neither
    reverses nor spins in place).
    """
    forward = np.array([math.cos(ego.heading), math.sin(ego.heading)])
    cmd_speed = float(np.hypot(control[0], control[1]))
    moving = cmd_speed > 0.1 and float(control @ forward) > 0.0
    target_speed = cmd_speed if moving else 0.0
    speed = float(np.clip(target_speed, ego.speed - max_decel * step, ego.speed + max_accel * step))
    speed = max(speed, 0.0)
    heading = ego.heading
    if moving:
        target = math.atan2(control[1], control[0])
        turn = (target - heading + math.pi) % (2 * math.pi) - math.pi
        heading = heading + float(np.clip(turn, -MAX_YAW_RATE * step, MAX_YAW_RATE * step))
        heading = (heading + math.pi) % (2 * math.pi) - math.pi
    position = ego.position + speed * step * np.array([math.cos(heading), math.sin(heading)])
    return position, heading, speed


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


def _make_predictor(cfg: RunConfig):
    from sumo_uasmpc.prediction.registry import make_predictor

    pc = cfg.predictor
    if pc.name == "constant_velocity":
        return make_predictor(pc.name, sigma2=pc.sigma2)
    kwargs = {"checkpoint": pc.checkpoint} if pc.checkpoint else {}
    return make_predictor(pc.name, **kwargs)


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
    from sumo_uasmpc.episode_setup import drivable_geometry, resolve_scenario
    from sumo_uasmpc.expert import expert_trajectory
    from sumo_uasmpc.metrics.closed_loop import EpisodeLog
    from sumo_uasmpc.planning.reference import RoutePath, reference_trajectory
    from sumo_uasmpc.sumo.bridge import EgoSpec, SumoBridge, SumoError

    show = cfg.logging.progress if progress is None else progress
    with tempfile.TemporaryDirectory(prefix="sumo_uasmpc_") as work:
        scenario = resolve_scenario(cfg, Path(work))
        horizon = Horizon.named(cfg.planner.horizon)
        predictor = _make_predictor(cfg)
        planner = _make_planner(cfg, horizon)
        ego_spec = EgoSpec(
            route_edges=tuple(scenario.ego_route),
            depart=scenario.ego_depart,
            length=cfg.ego.length,
            width=cfg.ego.width,
        )
        run = scenario.sumo_run(seed=cfg.seed, step_length=cfg.scenario.step_length)
        expert = expert_trajectory(run, ego_spec, scenario.time_limit, radius=cfg.scenario.radius)

        recorder = EpisodeRecorder(keep_predictions=cfg.logging.predictions)
        termination = "time_limit"
        sumo_collisions = 0
        wall0 = time.perf_counter()
        bridge = SumoBridge(run, ego_spec, controlled=True, radius=cfg.scenario.radius,
                            a_max=max(cfg.planner.a_max, 1))
        planner.reset()
        try:
            bridge.start()
            path = RoutePath(bridge.route_polyline())
            lanes = bridge.lane_shapes()
            t_start = bridge.time
            s_hint: Optional[float] = None
            bar = _progress_bar(show, scenario.time_limit)
            while True:
                t_obs = time.perf_counter()
                obs: Observation = bridge.observe()
                s_now = path.project(obs.ego.position, s_hint=s_hint)
                s_hint = s_now
                if s_now >= path.length - ARRIVAL_TOLERANCE:
                    termination = "arrived"
                    break
                if obs.time - t_start >= scenario.time_limit:
                    termination = "time_limit"
                    break

                t0 = time.perf_counter()
                agents = obs.agents[: cfg.planner.a_max]
                predictions = predictor.predict(Observation(obs.time, obs.ego, agents), horizon)
                t1 = time.perf_counter()
                limit = bridge.speed_limit()
                reference = reference_trajectory(
                    path, obs.ego, horizon, desired_speed=cfg.ego.desired_speed,
                    speed_limit=limit, s_hint=s_now,
                )
                plan: Plan = planner.plan(PlannerInput(obs.ego, agents, predictions, reference))
                t2 = time.perf_counter()

                position, heading, speed = actuate(
                    obs.ego, plan.control, cfg.scenario.step_length,
                    cfg.ego.max_accel, cfg.ego.max_decel,
                )
                bridge.inject(position, heading, speed)
                bridge.step()
                t3 = time.perf_counter()
                if on_step is not None:
                    on_step(len(recorder.steps), bridge.time)
                collisions = bridge.ego_collisions()
                sumo_collisions += len(collisions)
                recorder.add(
                    StepRecord(
                        t=obs.time, x=float(obs.ego.position[0]), y=float(obs.ego.position[1]),
                        heading=obs.ego.heading, speed=obs.ego.speed, length=obs.ego.length,
                        width=obs.ego.width, ux=float(plan.control[0]), uy=float(plan.control[1]),
                        applied_speed=speed, route_s=s_now, lane_id=bridge.ego_lane(),
                        speed_limit=limit, observe_ms=1e3 * (t0 - t_obs),
                        predict_ms=1e3 * (t1 - t0), plan_ms=1e3 * (t2 - t1),
                        sumo_ms=1e3 * (t3 - t2), solver_status=plan.status,
                        solver_iterations=plan.iterations, solver_success=plan.success,
                        fallback=plan.fallback, n_agents=len(agents), collision=bool(collisions),
                    ),
                    obs, predictions, plan,
                )
                bar.update(cfg.scenario.step_length)
                if collisions:
                    termination = "collision"
                    break
            bar.close()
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
        if len(steps):
            episode_log = EpisodeLog(
                ego=steps, agents=agents_df, expert=expert, route=path.points,
                drivable=drivable_geometry(lanes, path.points),
                dt=cfg.scenario.step_length, sumo_collisions=sumo_collisions,
            )
        summary = _summary(cfg, steps, episode_log, termination, wall, scenario)
        if out_dir is not None:
            _write_outputs(Path(out_dir), cfg, steps, agents_df, recorder, summary, scenario)
    return EpisodeResult(summary, steps, agents_df, out_dir, termination)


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
    from sumo_uasmpc.sumo.bridge import sumo_version

    n = len(steps)
    metrics = compute_closed_loop_metrics(episode_log) if episode_log is not None else {}
    sim_time = n * cfg.scenario.step_length
    plan_ms = steps["plan_ms"].to_numpy() if n else np.array([np.nan])
    summary = dict(metrics)
    summary.update(
        termination=termination,
        arrived=termination == "arrived",
        solver_failures=int((~steps["solver_success"]).sum()) if n else 0,
        fallback_steps=int((steps["fallback"] != "none").sum()) if n else 0,
        plan_time_ms_median=float(np.median(plan_ms)),
        plan_time_ms_p95=float(np.percentile(plan_ms, 95)),
        predict_time_ms_median=float(np.median(steps["predict_ms"])) if n else float("nan"),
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
