"""``UASMPCConfig``: every UA-SMPC setting, validated (imports nothing else of the planner)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from sumo_uasmpc.types import Horizon

__all__ = ["UASMPCConfig", "SOLVERS", "INFEASIBLE_POLICIES", "AT_LIMIT_POLICIES", "EVALUATORS", "KEEPOUT_FRAMES"]

SOLVERS = ("ipopt", "fatrop")
KEEPOUT_FRAMES = ("path", "current")
INFEASIBLE_POLICIES = ("least_violation", "fallback")
AT_LIMIT_POLICIES = ("fallback", "iterate")
EVALUATORS = ("compiled", "interpreted")


def _pair(name: str, value, positive: bool = False) -> tuple[float, float]:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (2,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"UASMPCConfig.{name}: expected two finite numbers, got {value!r}")
    if positive and np.any(arr <= 0):
        raise ValueError(f"UASMPCConfig.{name}: weights must be > 0, got {value!r}")
    return (float(arr[0]), float(arr[1]))


def _choice(name: str, value, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ValueError(f"UASMPCConfig.{name} must be one of {'|'.join(allowed)}, got {value!r}")


@dataclass(frozen=True)
class UASMPCConfig:
    """UA-SMPC settings. Pairs are (longitudinal, lateral) in the planner frame.

    Problem:
      horizon: N steps of dt [s]; must match the predictions and the reference.
      a_max: neighbour slots A_max (the nearest agents are used); modes: Xi shared modes.
      p: per-step coverage level in (0, 1); alpha: covariance scale (Sigma -> alpha Sigma), > 0.
      policy: 'mode_controls' (default, fast) or 'feedback' (the paper's h + K gains; IPOPT only).
      Q, R1, R2: diagonal weights of tracking (on m^2), control tracking and smoothness (on
      (m/s)^2), all > 0 as in the paper.
      lateral_weight: lambda >= 1, the tracking weight across the reference path is lambda Q[1]
      (an extra (lambda - 1) Q[1] (n_k'(x_k - xref_k))^2 per step and mode, n_k the path's
      normal at step k); 1 is the paper's cost.
      keepout_frame: 'path' (the overlap rectangle of step k follows the reference's and the
      agent's predicted headings at step k) or 'current' (the paper's: current headings for
      every step); see ``planning.keepout``.
      v_min, v_max: velocity bounds [m/s]; accel_min, accel_max: bounds on the velocity change
      per step expressed as an acceleration [m/s^2] (multiplied by dt in the NLP).
    Infeasible steps:
      penalty: exact-penalty weight rho on the keep-out slacks [cost per Mahalanobis unit];
      the soft problem has the hard problem's optimum whenever every keep-out multiplier is
      below rho (docs/planner.md). None: hard keep-out rows (the paper's problem; an infeasible
      step then ends in the solver's infeasibility detection, which is slow).
      infeasible: what a step whose best plan still violates a keep-out row by more than
      ``violation_tol`` returns: 'least_violation' (that plan, status 'violation'; needs a
      penalty) or 'fallback' (the previous plan shifted, else braking at ``brake_decel``).
      at_limit: what a step drives whose solver stopped unconverged, at ``max_iter`` (or IPOPT's
      time limit) or stalled (status 'stalled': its steps became too small to progress):
      'fallback' (the previous plan shifted, else braking) or 'iterate' (the solver's last
      iterate when it keeps out of every region within ``violation_tol``, else the fallback;
      with a low ``max_iter`` this bounds a step's time; measured in docs/closed_loop.md).
      violation_tol: keep-out violation [Mahalanobis units] above which a plan counts as violating.
      brake_decel: deceleration of the braking fallback [m/s^2].
    Solver:
      solver: 'ipopt' (MUMPS) or 'fatrop' (structure-exploiting, stage-wise formulation).
      evaluator: 'compiled' (the keep-out rows as one C kernel, cached on disk; falls back to
      'interpreted' without a C compiler) or 'interpreted' (CasADi's SX virtual machine).
      max_iter, tol: iteration limit and tolerance of either solver; max_cpu_time [s]: IPOPT's
      time limit (FATROP has none: its iterations are bounded by max_iter).
      chain_max_iter: None, or the iteration limit of a solve that follows a step without a
      feasible plan (its solver converged to a violating plan, or stopped at this limit with a
      violating iterate). Such steps come in chains and are mostly infeasible too, and an
      infeasible step's least-violation solve takes several times a feasible one's iterations;
      a chain step whose solve reaches this limit with a violating iterate falls back (and the
      next solve starts from that iterate), one that finds a plan keeping out of every region
      drives it (as ``at_limit='iterate'``) and ends the chain. A second solver instance is
      built with this limit (measured in docs/closed_loop.md, "Infeasible chains").
      mu_strategy: IPOPT's barrier strategy of cold starts and of warm starts from a feasible
      plan; mu_strategy_restart: of warm starts from a least-violation plan, whose successors'
      solutions are often vertices of the control box ('adaptive' reaches them in fewer
      iterations);
      mu_init, mu_init_cold: initial barrier parameter of warm starts (small: they begin close to
      the solution) and of cold starts.
      ipopt_extra, fatrop_extra: further solver options as (name, value) pairs.
      replan_period: [s] time between two ``plan`` calls, by which the warm start shifts the
      previous plan (its controls blended with the next step's, weight replan_period / dt);
      None: one planner step dt, the textbook receding-horizon shift (what a caller that applies
      each plan for dt gets). The closed loop re-plans every SUMO step (0.1 s): with
      ``planner.warm_shift: replan`` it passes that (docs/planner.md). IPOPT's multipliers keep
      the one-step shift.
      rescue: None, or the other solver ('ipopt' | 'fatrop'), which re-solves a step the first
      one stopped at its iteration or time limit or failed on numerically, from the same start
      (cold, primal only); its plan is taken when it converged. Built with the first; a rescued
      step costs both solves (measured in docs/closed_loop.md, "Rescuing a failed solve").
    """

    horizon: Horizon = field(default_factory=lambda: Horizon(0.3, 10))
    a_max: int = 8
    modes: int = 3
    p: float = 0.95
    alpha: float = 1.0
    policy: str = "mode_controls"
    Q: tuple[float, float] = (1.0, 1.0)
    R1: tuple[float, float] = (0.5, 0.5)
    R2: tuple[float, float] = (2.0, 2.0)
    lateral_weight: float = 10.0
    keepout_frame: str = "path"
    v_min: tuple[float, float] = (0.0, -8.0)
    v_max: tuple[float, float] = (25.0, 8.0)
    accel_min: tuple[float, float] = (-6.0, -4.0)
    accel_max: tuple[float, float] = (3.0, 4.0)
    penalty: Optional[float] = 1.0e5
    infeasible: str = "least_violation"
    at_limit: str = "fallback"
    violation_tol: float = 1e-3
    brake_decel: float = 3.0
    solver: str = "ipopt"
    evaluator: str = "compiled"
    max_iter: int = 100
    chain_max_iter: Optional[int] = None
    max_cpu_time: float = 1.0
    tol: float = 1e-4
    mu_strategy: str = "monotone"
    mu_strategy_restart: str = "adaptive"
    mu_init: float = 1e-3
    mu_init_cold: float = 0.1
    ipopt_extra: tuple[tuple[str, object], ...] = ()
    fatrop_extra: tuple[tuple[str, object], ...] = ()
    rescue: Optional[str] = None
    replan_period: Optional[float] = None

    def __post_init__(self) -> None:
        if not isinstance(self.horizon, Horizon):
            raise ValueError("UASMPCConfig.horizon must be a Horizon")
        if self.horizon.steps < 2:
            raise ValueError("UASMPCConfig.horizon: at least 2 steps are needed")
        if not (isinstance(self.a_max, int) and self.a_max >= 0):
            raise ValueError(f"UASMPCConfig.a_max must be an int >= 0, got {self.a_max!r}")
        if not (isinstance(self.modes, int) and self.modes >= 1):
            raise ValueError(f"UASMPCConfig.modes must be an int >= 1, got {self.modes!r}")
        if not (0.0 < self.p < 1.0):
            raise ValueError(f"UASMPCConfig.p must be in (0, 1), got {self.p}")
        if not (self.alpha > 0 and np.isfinite(self.alpha)):
            raise ValueError(f"UASMPCConfig.alpha must be > 0, got {self.alpha}")
        _choice("policy", self.policy, ("mode_controls", "feedback"))
        for name in ("Q", "R1", "R2"):
            object.__setattr__(self, name, _pair(name, getattr(self, name), positive=True))
        if not (math.isfinite(self.lateral_weight) and self.lateral_weight >= 1.0):
            raise ValueError(f"UASMPCConfig.lateral_weight must be a finite number >= 1, got {self.lateral_weight}")
        _choice("keepout_frame", self.keepout_frame, KEEPOUT_FRAMES)
        for name in ("v_min", "v_max", "accel_min", "accel_max"):
            object.__setattr__(self, name, _pair(name, getattr(self, name)))
        if np.any(np.asarray(self.v_min) > np.asarray(self.v_max)):
            raise ValueError("UASMPCConfig.v_min must be <= v_max")
        if np.any(np.asarray(self.accel_min) > 0) or np.any(np.asarray(self.accel_max) < 0):
            raise ValueError("UASMPCConfig.accel_min must be <= 0 <= accel_max")
        if self.penalty is not None and not (math.isfinite(self.penalty) and self.penalty > 0):
            raise ValueError(f"UASMPCConfig.penalty must be a finite number > 0 or None, got {self.penalty}")
        _choice("infeasible", self.infeasible, INFEASIBLE_POLICIES)
        _choice("at_limit", self.at_limit, AT_LIMIT_POLICIES)
        if self.infeasible == "least_violation" and self.penalty is None:
            raise ValueError("UASMPCConfig.infeasible='least_violation' needs a penalty (the soft keep-out rows)")
        if not self.violation_tol >= 0:
            raise ValueError(f"UASMPCConfig.violation_tol must be >= 0, got {self.violation_tol}")
        if not self.brake_decel > 0:
            raise ValueError(f"UASMPCConfig.brake_decel must be > 0, got {self.brake_decel}")
        _choice("solver", self.solver, SOLVERS)
        if self.solver == "fatrop" and self.policy != "mode_controls":
            raise ValueError("UASMPCConfig.solver='fatrop' supports policy='mode_controls' only")
        _choice("evaluator", self.evaluator, EVALUATORS)
        if not (isinstance(self.max_iter, int) and self.max_iter >= 1):
            raise ValueError(f"UASMPCConfig.max_iter must be an int >= 1, got {self.max_iter!r}")
        if self.chain_max_iter is not None and not (
                isinstance(self.chain_max_iter, int) and 1 <= self.chain_max_iter <= self.max_iter):
            raise ValueError(f"UASMPCConfig.chain_max_iter must be None or an int in [1, max_iter], "
                             f"got {self.chain_max_iter!r}")
        if self.chain_max_iter is not None and not self.soft:
            raise ValueError("UASMPCConfig.chain_max_iter needs a penalty (the soft keep-out rows)")
        if not self.max_cpu_time > 0:
            raise ValueError(f"UASMPCConfig.max_cpu_time must be > 0, got {self.max_cpu_time}")
        if not self.tol > 0:
            raise ValueError(f"UASMPCConfig.tol must be > 0, got {self.tol}")
        _choice("mu_strategy", self.mu_strategy, ("monotone", "adaptive"))
        _choice("mu_strategy_restart", self.mu_strategy_restart, ("monotone", "adaptive"))
        for name in ("mu_init", "mu_init_cold"):
            if not getattr(self, name) > 0:
                raise ValueError(f"UASMPCConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.rescue is not None:
            _choice("rescue", self.rescue, SOLVERS)
            if self.rescue == self.solver:
                raise ValueError(f"UASMPCConfig.rescue must be the other solver than {self.solver!r}, or None")
            if self.rescue == "fatrop" and self.policy != "mode_controls":
                raise ValueError("UASMPCConfig.rescue='fatrop' supports policy='mode_controls' only")
        if self.replan_period is not None and not (0.0 < self.replan_period <= self.horizon.dt + 1e-12):
            raise ValueError(f"UASMPCConfig.replan_period must be in (0, dt = {self.horizon.dt}] s or None, "
                             f"got {self.replan_period!r}")
        for name in ("ipopt_extra", "fatrop_extra"):
            object.__setattr__(self, name, tuple((str(k), v) for k, v in getattr(self, name)))

    @property
    def soft(self) -> bool:
        """True when the keep-out rows carry exact-penalty slacks."""
        return self.penalty is not None
