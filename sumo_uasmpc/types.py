"""Frozen data types shared by every part of the closed loop.

Frames and units (used everywhere unless a docstring says otherwise):

* **world frame**: SUMO's network coordinates, x east and y north, in metres.
* **heading**: radians, mathematical convention (0 = +x/east, counter-clockwise positive).
  SUMO's navigational degrees are converted in exactly one place, ``sumo_uasmpc.sumo.angles``.
* **planner frame**: centred on the ego position at the current step, x axis along the ego
  heading (longitudinal), y axis to its left (lateral). Only the planner uses it internally;
  every type here is in the world frame.

Arrays are numpy ``float64``; shapes are given in the docstrings as ``(K, T, 2)`` etc.
Construction validates values (finite, positive definite, normalised) and raises
``ValueError`` with a message naming the field, so that bad predictor output is caught
before it reaches the solver.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from collections.abc import Sequence
from typing import Optional

import numpy as np

#: Agent classes of the simulated perception model, in the order of class-probability vectors.
CLASSES: tuple[str, ...] = ("car", "truck", "bus", "motorcycle", "bicycle", "pedestrian")
#: Classes counted as vulnerable road users by the at-fault collision metric.
VRU_CLASSES: frozenset[str] = frozenset({"bicycle", "pedestrian", "motorcycle"})


def _as_array(name: str, value, shape: tuple[Optional[int], ...]) -> np.ndarray:
    """Return ``value`` as a read-only float64 array of the given shape (None = any size)."""
    arr = np.array(value, dtype=float)
    if arr.ndim != len(shape):
        raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")
    for want, got in zip(shape, arr.shape):
        if want is not None and want != got:
            raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")
    if not np.isfinite(arr).all():  # the method, not np.all: this runs for every array of every agent
        raise ValueError(f"{name}: contains non-finite values (NaN or inf)")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class Horizon:
    """Planning/prediction horizon: ``steps`` points spaced ``dt`` seconds apart.

    ``SHORT`` is the paper's 3 s at 0.3 s, ``LONG`` is 8 s at 0.8 s (both N = 10).
    """

    dt: float  # [s]
    steps: int  # N

    def __post_init__(self) -> None:
        if not (self.dt > 0 and np.isfinite(self.dt)):
            raise ValueError(f"Horizon.dt must be > 0, got {self.dt}")
        if self.steps < 1:
            raise ValueError(f"Horizon.steps must be >= 1, got {self.steps}")

    @property
    def duration(self) -> float:
        """Total horizon length [s]."""
        return self.dt * self.steps

    @staticmethod
    def named(name: str) -> "Horizon":
        """``'short'`` -> 3 s at 0.3 s, ``'long'`` -> 8 s at 0.8 s."""
        try:
            return {"short": Horizon(0.3, 10), "long": Horizon(0.8, 10)}[name]
        except KeyError:
            raise ValueError(f"horizon must be 'short' or 'long', got {name!r}") from None


@dataclass(frozen=True)
class EgoState:
    """The ego vehicle at one instant, world frame.

    position: (2,) [m]; velocity: (2,) [m/s]; heading [rad]; speed [m/s] (signed along heading);
    acceleration [m/s^2] along the heading; length, width [m].
    """

    position: np.ndarray
    velocity: np.ndarray
    heading: float
    speed: float
    length: float = 5.0
    width: float = 1.8
    acceleration: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _as_array("EgoState.position", self.position, (2,)))
        object.__setattr__(self, "velocity", _as_array("EgoState.velocity", self.velocity, (2,)))
        for name in ("heading", "speed", "length", "width", "acceleration"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"EgoState.{name} is not finite")
        if self.length <= 0 or self.width <= 0:
            raise ValueError("EgoState.length and width must be > 0")


def _class_probs(pre: str, value) -> np.ndarray:
    """``value`` as read-only class probabilities (C,): non-negative, summing to 1 (1e-6)."""
    probs = _as_array(f"{pre}.class_probs", value, (len(CLASSES),))
    if probs.min() < 0 or abs(probs.sum() - 1.0) > 1e-6:
        raise ValueError(f"{pre}.class_probs must be non-negative and sum to 1")
    return probs


@dataclass(frozen=True)
class AgentState:
    """One neighbouring agent (vehicle, bicycle or person) at one instant, world frame.

    position: (2,) [m]; velocity: (2,) [m/s]; heading [rad]; speed [m/s]; length, width [m];
    vclass: the true class, one of ``CLASSES``; class_probs: (C,) perceived class probabilities
    (C = len(CLASSES)), one-hot when perception noise is off.
    history: (H, 2) past positions [m], oldest first, the last row being ``position``;
    history_valid: (H,) bool, False where the agent was not yet observed.
    """

    agent_id: str
    position: np.ndarray
    velocity: np.ndarray
    heading: float
    speed: float
    length: float
    width: float
    vclass: str = "car"
    class_probs: np.ndarray = field(default_factory=lambda: np.eye(len(CLASSES))[0])
    history: Optional[np.ndarray] = None
    history_valid: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        pre = f"AgentState[{self.agent_id}]"
        object.__setattr__(self, "position", _as_array(f"{pre}.position", self.position, (2,)))
        object.__setattr__(self, "velocity", _as_array(f"{pre}.velocity", self.velocity, (2,)))
        object.__setattr__(self, "class_probs", _class_probs(pre, self.class_probs))
        if self.vclass not in CLASSES:
            raise ValueError(f"{pre}.vclass must be one of {CLASSES}, got {self.vclass!r}")
        for name in ("heading", "speed", "length", "width"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{pre}.{name} is not finite")
        if self.length <= 0 or self.width <= 0:
            raise ValueError(f"{pre}.length and width must be > 0")
        if self.history is not None:
            hist = _as_array(f"{pre}.history", self.history, (None, 2))
            object.__setattr__(self, "history", hist)
            valid = (
                np.ones(len(hist), dtype=bool)
                if self.history_valid is None
                else np.array(self.history_valid, dtype=bool)
            )
            if valid.shape != (len(hist),):
                raise ValueError(f"{pre}.history_valid: expected shape ({len(hist)},)")
            valid.setflags(write=False)
            object.__setattr__(self, "history_valid", valid)

    @classmethod
    def batch(cls, agent_ids: Sequence[str], positions: np.ndarray, velocities: np.ndarray, headings: Sequence[float],
              speeds: Sequence[float], lengths: Sequence[float], widths: Sequence[float], vclasses: Sequence[str],
              class_probs: np.ndarray, histories: Optional[np.ndarray] = None,
              history_valid: Optional[np.ndarray] = None) -> tuple["AgentState", ...]:
        """One agent per row of stacked arrays, checked once for the whole batch (the same
        checks as the constructor, vectorised: the bridge builds every neighbour of every step).

        positions, velocities (B, 2); headings, speeds, lengths, widths, vclasses (B,);
        class_probs (B, C); histories (B, H, 2) with history_valid (B, H) bool (default all
        True), or None for no history. Raises ``ValueError`` as the constructor would, naming
        the batch."""
        b = len(agent_ids)
        pre = "AgentState.batch"
        pos = _as_array(f"{pre}.positions", positions, (b, 2))
        vel = _as_array(f"{pre}.velocities", velocities, (b, 2))
        probs = _as_array(f"{pre}.class_probs", class_probs, (b, len(CLASSES)))
        if b and (probs.min() < 0 or np.abs(probs.sum(axis=1) - 1.0).max() > 1e-6):
            raise ValueError(f"{pre}.class_probs must be non-negative and sum to 1")
        scalars = {name: _as_array(f"{pre}.{name}", v, (b,))
                   for name, v in (("headings", headings), ("speeds", speeds), ("lengths", lengths), ("widths", widths))}
        if b and (scalars["lengths"].min() <= 0 or scalars["widths"].min() <= 0):
            raise ValueError(f"{pre}.lengths and widths must be > 0")
        bad = [c for c in vclasses if c not in CLASSES]
        if len(vclasses) != b or bad:
            raise ValueError(f"{pre}.vclasses must be {b} of {CLASSES}, got {bad or len(vclasses)}")
        hist = valid = None
        if histories is not None:
            hist = _as_array(f"{pre}.histories", histories, (b, None, 2))
            valid = np.ones(hist.shape[:2], bool) if history_valid is None else np.array(history_valid, dtype=bool)
            if valid.shape != hist.shape[:2]:
                raise ValueError(f"{pre}.history_valid: expected shape {hist.shape[:2]}")
            valid.setflags(write=False)
        out = []
        for i, aid in enumerate(agent_ids):
            item = object.__new__(cls)  # validated above, as a whole; rows of read-only arrays
            item.__dict__.update(
                agent_id=aid, position=pos[i], velocity=vel[i], heading=float(scalars["headings"][i]),
                speed=float(scalars["speeds"][i]), length=float(scalars["lengths"][i]),
                width=float(scalars["widths"][i]), vclass=vclasses[i], class_probs=probs[i],
                history=None if hist is None else hist[i], history_valid=None if valid is None else valid[i])
            out.append(item)
        return tuple(out)

    def with_class_probs(self, class_probs) -> "AgentState":
        """This agent with other perceived class probabilities (C,), checked as the constructor
        checks them; the other fields, checked and read-only already, are shared (perception
        does this for every agent of every step, where ``dataclasses.replace`` re-ran every check)."""
        out = object.__new__(type(self))
        out.__dict__.update(self.__dict__)
        object.__setattr__(out, "class_probs", _class_probs(f"AgentState[{self.agent_id}]", class_probs))
        return out

    @property
    def is_vru(self) -> bool:
        """Vulnerable road user (pedestrian, bicycle, motorcycle)."""
        return self.vclass in VRU_CLASSES


#: SUMO link states at which a driver gives way: permissive green, minor road, equal rank, stop
#: sign, all-way stop, blinking signal. (Not a zipper merge, ``Z``: there vehicles take turns
#: and the ego merges by its plan, as on a motorway no one stops at the merge point.)
YIELD_LINK_STATES: frozenset[str] = frozenset("gm=swo")


@dataclass(frozen=True)
class LinkAhead:
    """The next junction link on the ego's route, as SUMO's right-of-way sees it now.

    via: the internal (junction) lane the ego will enter, ``''`` if the link has none; state:
    SUMO's link state character (``G`` green, ``g`` permissive green, ``M`` major road,
    ``m`` minor road, ``=`` equal rank, ``s`` stop sign, ``w`` all-way stop, ``Z`` zipper,
    ``r``/``u`` red, ``y``/``Y`` yellow, ``o`` blinking, ``O`` off). Where the junction lies
    on the route is geometry: ``planning.rules`` finds it from ``via``.
    """

    via: str
    state: str

    @property
    def must_yield(self) -> bool:
        """True where the ego's link is not a priority link (it must give way there)."""
        return self.state in YIELD_LINK_STATES


@dataclass(frozen=True)
class Observation:
    """What the ego controller sees at one simulation step, all read at the same state.

    time [s] (simulation time); ego; agents: the nearest neighbours, nearest first, at most
    the bridge's ``a_max`` of them (the planner pads to its own A_max with a mask).
    lane_id: the ego's SUMO lane (``''`` off every lane; ``':'``-prefixed ids are junction
    lanes); speed_limit [m/s] of that lane (the last known limit while off-lane);
    signal: (distance [m] from the front bumper to the stop line, SUMO signal state character)
    of the next traffic light on the route, or None; link: the next junction link
    (``LinkAhead``) or None; sumo_collisions: ids of the vehicles SUMO reported in collision
    with the ego during the step that led to this state (a cross-check of the ground truth).
    """

    time: float
    ego: EgoState
    agents: tuple[AgentState, ...] = ()
    lane_id: str = ""
    speed_limit: float = float("inf")
    signal: Optional[tuple[float, str]] = None
    link: Optional[LinkAhead] = None
    sumo_collisions: tuple[str, ...] = ()


def _check_spd(name: str, covs: np.ndarray) -> None:
    """Raise unless every (2, 2) matrix in ``covs`` (..., 2, 2) is symmetric positive definite.

    Symmetric: the off-diagonal entries agree as ``np.allclose(S, S')`` (atol 1e-9, rtol 1e-7)
    would have them, written on the off-diagonal alone (allclose was most of a step's checks);
    the tests are phrased so that NaN fails them."""
    a, b, c, d = covs[..., 0, 0], covs[..., 0, 1], covs[..., 1, 0], covs[..., 1, 1]
    if not (np.abs(b - c) <= 1e-9 + 1e-7 * np.minimum(np.abs(b), np.abs(c))).all():
        raise ValueError(f"{name}: covariances are not symmetric")
    if not ((a > 0).all() and (a * d - b * b > 0).all()):
        raise ValueError(f"{name}: covariances are not positive definite")


@dataclass(frozen=True)
class GMMPrediction:
    """A Gaussian-mixture forecast of one agent's future positions, world frame.

    weights: (K,) mode probabilities summing to 1; means: (K, T, 2) [m] at times
    ``dt, 2 dt, ..., T dt`` after the current step; covs: (K, T, 2, 2) [m^2], symmetric
    positive definite. ``agent_id`` names the agent the forecast is for.
    """

    agent_id: str
    weights: np.ndarray
    means: np.ndarray
    covs: np.ndarray
    dt: float

    def __post_init__(self) -> None:
        pre = f"GMMPrediction[{self.agent_id}]"
        w = _as_array(f"{pre}.weights", self.weights, (None,))
        k = len(w)
        if k == 0:
            raise ValueError(f"{pre}.weights: at least one mode is needed")
        if np.any(w < 0) or abs(w.sum() - 1.0) > 1e-6:
            raise ValueError(f"{pre}.weights must be non-negative and sum to 1 (sum={w.sum():.6g})")
        means = _as_array(f"{pre}.means", self.means, (k, None, 2))
        covs = _as_array(f"{pre}.covs", self.covs, (k, means.shape[1], 2, 2))
        _check_spd(f"{pre}.covs", covs)
        if not self.dt > 0:
            raise ValueError(f"{pre}.dt must be > 0")
        object.__setattr__(self, "weights", w)
        object.__setattr__(self, "means", means)
        object.__setattr__(self, "covs", covs)

    @classmethod
    def batch(cls, agent_ids: Sequence[str], weights: np.ndarray, means: np.ndarray, covs: np.ndarray, dt: float,
              keep: Optional[np.ndarray] = None) -> tuple["GMMPrediction", ...]:
        """One forecast per row of stacked arrays, checked once for the whole batch (the same
        checks as the constructor, vectorised: a predictor's per-step hot path).

        weights (B, K) (each row's kept entries are renormalised to sum to 1), means
        (B, K, T, 2) [m], covs (B, K, T, 2, 2) [m^2]; keep (B, K) bool: the modes each
        forecast keeps, in the given order (default: all). Raises ``ValueError`` as the
        constructor would, naming the batch.
        """
        w = _as_array("GMMPrediction.batch.weights", weights, (len(agent_ids), None))
        b, k = w.shape
        m = _as_array("GMMPrediction.batch.means", means, (b, k, None, 2))
        c = _as_array("GMMPrediction.batch.covs", covs, (b, k, m.shape[2], 2, 2))
        kp = np.ones((b, k), bool) if keep is None else np.asarray(keep, bool)
        if kp.shape != (b, k) or (b and not np.all(kp.any(-1))):
            raise ValueError(f"GMMPrediction.batch.keep: expected shape {(b, k)} with a kept mode per row")
        if np.any(w < 0):
            raise ValueError("GMMPrediction.batch.weights must be non-negative")
        wk = np.where(kp, w, 0.0)
        total = wk.sum(-1, keepdims=True)
        if np.any(total <= 0):
            raise ValueError("GMMPrediction.batch.weights: a forecast keeps only modes of weight 0")
        wk = wk / total
        _check_spd("GMMPrediction.batch.covs", c[kp])
        if not dt > 0:
            raise ValueError("GMMPrediction.batch.dt must be > 0")
        wk.setflags(write=False)  # m and c are read-only already: so are the rows below
        out = []
        for i, aid in enumerate(agent_ids):
            if keep is None:
                parts = wk[i], m[i], c[i]
            else:
                sel = np.flatnonzero(kp[i])
                parts = wk[i, sel], m[i, sel], c[i, sel]  # fancy-indexed copies
                for arr in parts:
                    arr.setflags(write=False)
            item = object.__new__(cls)  # validated above, as a whole
            item.__dict__.update(agent_id=aid, weights=parts[0], means=parts[1], covs=parts[2], dt=dt)
            out.append(item)
        return tuple(out)

    @property
    def num_modes(self) -> int:
        return len(self.weights)

    @property
    def steps(self) -> int:
        return self.means.shape[1]

    def top_modes(self, count: int) -> "GMMPrediction":
        """The ``count`` most probable modes (fewer if the mixture has fewer), renormalised,
        sorted by decreasing probability."""
        order = np.argsort(-self.weights, kind="stable")[:count]
        w = self.weights[order]
        return GMMPrediction(self.agent_id, w / w.sum(), self.means[order], self.covs[order], self.dt)


@dataclass(frozen=True)
class ReferenceTrajectory:
    """The ego reference over the planning horizon, world frame.

    positions: (N + 1, 2) [m], row 0 being the current ego position projected on the path;
    velocities: (N, 2) [m/s], the finite differences ``(positions[k+1] - positions[k]) / dt``;
    dt [s]; speed_limit [m/s] of the current lane; desired_speed [m/s] used to build it.
    path: (M, 2) [m] the route waypoints ahead (0.1 m apart), kept for plotting and metrics.
    """

    positions: np.ndarray
    velocities: np.ndarray
    dt: float
    speed_limit: float
    desired_speed: float
    path: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        pos = _as_array("ReferenceTrajectory.positions", self.positions, (None, 2))
        vel = _as_array("ReferenceTrajectory.velocities", self.velocities, (len(pos) - 1, 2))
        object.__setattr__(self, "positions", pos)
        object.__setattr__(self, "velocities", vel)
        if self.path is not None:
            object.__setattr__(self, "path", _as_array("ReferenceTrajectory.path", self.path, (None, 2)))

    @property
    def steps(self) -> int:
        return len(self.velocities)


@dataclass(frozen=True)
class PlannerInput:
    """Everything the planner needs at one step (frozen, as in nuPlan's planner input).

    ego: current ego state; agents: observed neighbours; predictions: one GMMPrediction per
    agent, same order, with ``steps`` equal to the planner horizon; reference: the ego reference.
    """

    ego: EgoState
    agents: tuple[AgentState, ...]
    predictions: tuple[GMMPrediction, ...]
    reference: ReferenceTrajectory

    def __post_init__(self) -> None:
        if len(self.agents) != len(self.predictions):
            raise ValueError(
                f"PlannerInput: {len(self.agents)} agents but {len(self.predictions)} predictions"
            )
        for a, p in zip(self.agents, self.predictions):
            if a.agent_id != p.agent_id:
                raise ValueError(f"PlannerInput: prediction {p.agent_id!r} given for agent {a.agent_id!r}")


#: The planner's per-step statuses (``Plan.status``); ``sumo_uasmpc.planning.status`` maps each
#: solver's own codes onto them.
PLAN_STATUSES: tuple[str, ...] = ("solved", "violation", "max_iter", "time_limit", "stalled", "infeasible",
                                  "numerical_error")


@dataclass(frozen=True)
class Plan:
    """The planner's output at one step, world frame.

    control: (2,) [m/s] the first control u_0 (world-frame velocity to apply over the next dt);
    positions: (Xi, N + 1, 2) [m] planned ego positions per mode (row 0 = current position);
    controls: (Xi, N, 2) [m/s] planned velocities per mode (identical first row);
    mode_weights: (Xi,) cost weights p^j used for the expectation;
    status: one of ``PLAN_STATUSES``: 'solved'; 'violation' (the solver converged, but its best
    plan violates a keep-out row: the least-violation plan of an infeasible step); 'max_iter',
    'time_limit', 'stalled' (the solver stopped unconverged: at its limit, or its steps became
    too small), 'infeasible', 'numerical_error' (the solver failed; see ``fallback``);
    success: True when the solver converged and its plan is the one returned;
    fallback: ``'none'``, ``'shifted'`` (previous plan shifted by one step) or ``'brake'``
    (``'none'`` with success False: the solver's last iterate at its limit or stall, driven
    because it keeps out of every region, under ``UASMPCConfig.at_limit='iterate'``);
    iterations: solver iterations; solve_time_ms: wall time of the solve [ms];
    cost_terms: {'tracking', 'control', 'smoothness', 'total'} of the returned plan;
    violation: the returned plan's largest keep-out violation, max over agents, modes and steps
    of max(0, -margin) [Mahalanobis units] (0 for a plan that keeps out of every region);
    solver_message: the solver's own status (e.g. ``Solve_Succeeded``) and notes;
    reference_headings: (N,) [rad] the ego heading the 'path' keep-out rectangles of steps
    1..N are aligned with (the reference's heading plus the ego's current heading error,
    settling as it moves: ``planning.keepout.ego_headings``), or None.
    """

    control: np.ndarray
    positions: np.ndarray
    controls: np.ndarray
    mode_weights: np.ndarray
    status: str
    success: bool
    fallback: str
    iterations: int
    solve_time_ms: float
    cost_terms: dict = field(default_factory=dict)
    violation: float = 0.0
    solver_message: str = ""
    reference_headings: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        if self.fallback not in ("none", "shifted", "brake"):
            raise ValueError(f"Plan.fallback must be none|shifted|brake, got {self.fallback!r}")
        if self.status not in PLAN_STATUSES:
            raise ValueError(f"Plan.status must be one of {'|'.join(PLAN_STATUSES)}, got {self.status!r}")
        if not (np.isfinite(self.violation) and self.violation >= 0):
            raise ValueError(f"Plan.violation must be finite and >= 0, got {self.violation}")
