"""Per-step episode history and the files an episode writes.

The runner appends one frozen ``StepRecord`` per simulation step; ``EpisodeRecorder`` turns
the history into tables after the episode (metrics are computed from those tables, never
inside the loop, as in nuPlan's simulation history):

* ``steps.parquet``: one row per step, the ego and the planner (columns in ``StepRecord``);
* ``agents.parquet``: one row per (step, observed agent);
* ``predictions.parquet`` (optional): per (step, agent) the GMM weights/means/covariances and,
  per step, the planned trajectory, for ``render``;
* ``summary.json`` and ``config.yaml``.

Files are written with ``sumo_uasmpc.files`` (atomically).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import pandas as pd

from sumo_uasmpc.types import GMMPrediction, Observation, Plan


@dataclass(frozen=True)
class StepRecord:
    """One simulation step of the closed loop (world frame, SI units), all at the observed state.

    t [s] simulation time; x, y [m] ego footprint centre; heading [rad]; speed [m/s] (rear
    axle, along the heading); length, width [m]; the ego vehicle's state (``sim.vehicle``):
    accel [m/s^2] (realised longitudinal acceleration), steering [rad], yaw_rate [rad/s],
    yaw_accel [rad/s^2]; ux, uy [m/s] the planner's first control u_0; route_s [m] arc length
    and route_d [m] signed lateral offset (left positive) of the centre from the route
    centreline; lane_id / speed_limit [m/s] of the ego's lane; observe_ms (observation, route
    projection) / predict_ms / plan_ms (rules, reference and solves) / sumo_ms (tracking,
    injection, SUMO step) [ms] wall times, solve_ms [ms] the part of plan_ms inside the solver
    calls (the rest is Python: rules, reference, the planner's set-up and checks);
    solver_status (``Plan.status``), solver_message (the solver's own words), solver_iterations,
    solver_success, fallback ('none' | 'shifted' | 'brake'), violation (the plan's largest
    keep-out violation, Mahalanobis units, 0 when feasible); gate: the junction gate at this
    step ('none': no give-way junction pending, 'approach': approaching it, able to stop,
    'go': its plan was clear, 'hold': held at the stop line, ``planning.rules``); n_agents observed, n_planned of them given to the planner; collision: the ego's
    footprint touches an agent's (ground truth); sumo_collision: SUMO reported an ego collision
    in the step that led to this state (cross-check). The last row is the final state, without
    a plan. Columns derived after the episode (``jerk``, ``min_dist``, ``ttc``) are added by
    the loop.
    """

    t: float
    x: float
    y: float
    heading: float
    speed: float
    length: float
    width: float
    accel: float
    steering: float
    yaw_rate: float
    yaw_accel: float
    ux: float
    uy: float
    route_s: float
    route_d: float
    lane_id: str
    speed_limit: float
    observe_ms: float
    predict_ms: float
    plan_ms: float
    solve_ms: float
    sumo_ms: float
    solver_status: str
    solver_message: str
    solver_iterations: int
    solver_success: bool
    fallback: str
    violation: float
    gate: str
    n_agents: int
    n_planned: int
    collision: bool
    sumo_collision: bool


class EpisodeRecorder:
    """Collects the history of one episode. ``keep_predictions`` also stores forecasts and plans."""

    def __init__(self, keep_predictions: bool = True) -> None:
        self.keep_predictions = keep_predictions
        self.steps: list[StepRecord] = []
        self._agents: list[tuple] = []
        self._preds: list[tuple] = []
        self._plans: list[tuple] = []

    def add(
        self,
        record: StepRecord,
        obs: Observation,
        predictions: tuple[GMMPrediction, ...] = (),
        plan: Optional[Plan] = None,
    ) -> None:
        """Append one step: the record, the observed agents, and optionally forecasts/plan."""
        self.steps.append(record)
        for a in obs.agents:
            self._agents.append(
                (record.t, a.agent_id, float(a.position[0]), float(a.position[1]), a.heading,
                 a.speed, float(a.velocity[0]), float(a.velocity[1]), a.length, a.width, a.vclass)
            )
        if self.keep_predictions:
            for p in predictions:
                self._preds.append(
                    (record.t, p.agent_id, p.dt, p.weights.tolist(), p.means.ravel().tolist(),
                     p.covs.ravel().tolist(), p.num_modes, p.steps)
                )
            if plan is not None:
                self._plans.append(
                    (record.t, plan.positions.ravel().tolist(), plan.positions.shape[0],
                     plan.positions.shape[1], plan.fallback,
                     [] if plan.reference_headings is None else plan.reference_headings.tolist())
                )

    def steps_frame(self) -> pd.DataFrame:
        cols = list(StepRecord.__dataclass_fields__)
        # the fields are scalars and strings: the instance dict is the record (asdict deep-copies)
        return pd.DataFrame.from_records([vars(s) for s in self.steps], columns=cols)

    def agents_frame(self) -> pd.DataFrame:
        cols = ["t", "agent_id", "x", "y", "heading", "speed", "vx", "vy", "length", "width", "vclass"]
        return pd.DataFrame(self._agents, columns=cols)

    def predictions_frame(self) -> pd.DataFrame:
        cols = ["t", "agent_id", "dt", "weights", "means", "covs", "modes", "steps"]
        return pd.DataFrame(self._preds, columns=cols)

    def plans_frame(self) -> pd.DataFrame:
        cols = ["t", "positions", "modes", "points", "fallback", "reference_headings"]
        return pd.DataFrame(self._plans, columns=cols)

