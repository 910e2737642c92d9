"""UA-SMPC: the uncertainty-aware stochastic MPC of the paper (section III), CasADi + IPOPT.

Problem solved every step (planner frame: centred on the current ego position, x along the
ego heading, y to its left; positions [m], controls = velocities [m/s])::

    min   sum_j p^j sum_{k=0}^{N-1} [ dx_{k+1}' Q dx_{k+1} + du_k' R1 du_k
                                     + (u_k - u_{k-1})' R2 (u_k - u_{k-1}) ]
    s.t.  x_{k+1}^j = x_k^j + dt u_k^j,  x_0 = 0                  (single integrator)
          v_min <= u_k^j <= v_max                                  (component-wise)
          accel_min dt <= u_k^j - u_{k-1}^j <= accel_max dt        (per-step velocity change)
          dist_2(S (x_{k}^j - mu_{k}^{i,j}), S R^i) >= sqrt(beta)   for all i, j, k = 1..N
          u_0^j = u_0 shared by all modes

with dx = x - x_ref, du = u - u_ref (u_ref from finite differences of the reference),
S = (alpha Sigma)^{-1/2} and beta = chi2.ppf(p, 2).

Decisions taken where the paper is silent (all documented in docs/planner.md):

* **u_{-1} is the current ego velocity** (planner frame, clipped into the velocity box). The
  paper's smoothness sum over k = 0..N-1 of (u_{k+1} - u_k) reaches u_N, outside the horizon;
  we index it backwards, (u_k - u_{k-1}) for k = 0..N-1: the same number of terms, and the
  first control is then tied to the current motion by both the cost and the rate bound.
* **Shared mode index**: each agent's modes are sorted by probability and its top-Xi kept
  (``GMMPrediction.top_modes``, renormalised). An agent with fewer than Xi modes repeats its
  most likely mode in the missing slots (it must still be avoided there) and contributes
  probability 0 to them. ``p^j`` = mean over the valid agents of their j-th mode probability
  (a mean of distributions, so it sums to 1). A shared mode that no agent has (p^j = 0, e.g.
  with no agents at all) is replaced by a copy of mode 0 and mode 0's weight is split equally
  over the copies: identical sub-problems have identical solutions, so the optimum is that of
  the problem with fewer modes (with no agents: a single mode), and no variable is left without
  curvature, as masking the mode out would do.
* **Collision constraint**: the closed form of ``collision.py`` written in CasADi, as the
  *signed* distance (negative inside the overlap parallelogram). Outside it equals the paper's
  dist_2 exactly (tested to 1e-6 against ``keepout_margin``); inside, both are negative, so the
  feasible set is the same, but the solver keeps a gradient out of an infeasible region.
* **Padding** to A_max neighbour slots with a mask (rows become the constant 1 >= 0).
  If more than A_max agents are given, the A_max nearest are used; a neighbour keeps its slot
  from one step to the next so that the dual warm start stays meaningful.
* **Overlap rectangle**: ``collision.overlap_half_extents`` with the agent's current heading
  relative to the ego, kept for all steps of the horizon.

Policies (``UASMPCConfig.policy``):

* ``'feedback'``: the paper's u_0 = h_0 + sum_i K^i o^i, u_k^j = h_k^j + sum_i K_k^{i,j} mu_k^{i,j}
  with h, K decision variables (2x2 gains), implemented as linear equalities on lifted controls.
* ``'mode_controls'`` (default): u_0 and u_k^j are the decision variables themselves (= the
  feedback policy with K = 0). Why this loses nothing: the predictions are deterministic
  (f = mu), so every term K mu is a *known* vector at solve time and h + K mu ranges over exactly
  the same set of controls as h alone. The cost and constraints depend on (h, K) only through
  u, and neither h nor K is penalised, so both formulations have the same optimal cost and
  controls, and the gains are not identifiable (any K is optimal with h = u - K mu). The gains
  only add (M (N-1) A + A) * 4 variables with zero curvature. Tests check that both policies
  reach the same cost and first control.

Warm start: the previous solution rotated into the new planner frame and shifted by one step
(last control repeated), with its multipliers shifted likewise (IPOPT ``warm_start_init_point``,
small ``mu_init``). A badly infeasible shift (a cut-in) is replaced by the best of three simple
guesses, solved by a second IPOPT instance of the same NLP with IPOPT's own initialisation.

Fallback (never raises on solver trouble): when IPOPT does not return Solve_Succeeded /
Solved_To_Acceptable_Level (infeasible, iteration or time limit, numerical trouble), when the
returned plan violates a constraint by more than ``violation_tol`` (checked with numpy), the
previous plan shifted by one step is returned (``fallback='shifted'``) if there is one and it has
not been shifted N - 1 times already; otherwise a braking manoeuvre along the reference
(``fallback='brake'``: decelerate at ``brake_decel`` along the reference directions). When the
current ego position lies inside a keep-out region of the first step, the status says so.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from sumo_uasmpc.planning._nlp import BuiltNLP, NLPLayout, build_nlp, sd_aux
from sumo_uasmpc.planning.collision import inv_sqrt_2x2, keepout_margins, overlap_half_extents
from sumo_uasmpc.types import Horizon, Plan, PlannerInput

log = logging.getLogger(__name__)

__all__ = ["UASMPCConfig", "UASMPC", "cost_terms"]

_OK_STATUSES = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
_FAR = 1.0e4  # [m] where padding slots put their (masked) neighbour, to keep arithmetic finite


def _pair(name: str, value, positive: bool = False) -> tuple[float, float]:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (2,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"UASMPCConfig.{name}: expected two finite numbers, got {value!r}")
    if positive and np.any(arr <= 0):
        raise ValueError(f"UASMPCConfig.{name}: weights must be > 0, got {value!r}")
    return (float(arr[0]), float(arr[1]))


@dataclass(frozen=True)
class UASMPCConfig:
    """UA-SMPC settings. Pairs are (longitudinal, lateral) in the planner frame.

    horizon: steps N and dt [s]; must match the predictions and the reference.
    a_max: neighbour slots A_max (the nearest agents are used); modes: Xi shared modes.
    p: per-step coverage level in (0, 1); alpha: covariance scale (Sigma -> alpha Sigma), > 0.
    policy: 'mode_controls' (default, fast) or 'feedback' (paper's h + K gains).
    Q, R1, R2: diagonal weights of tracking (on m^2), control tracking and smoothness (on
    (m/s)^2), all > 0 as in the paper (Q, R1, R2 positive definite).
    v_min, v_max: velocity bounds [m/s]; accel_min, accel_max: bounds on the velocity change
    per step expressed as an acceleration [m/s^2] (multiplied by dt in the NLP).
    brake_decel: deceleration of the braking fallback [m/s^2].
    max_iter, max_cpu_time [s], tol: IPOPT limits (hitting a limit triggers the fallback);
    mu_strategy, mu_init, mu_init_cold: IPOPT barrier strategy and initial barrier parameter
    of warm starts (small: they begin close to the solution) and of cold starts; ipopt_extra: further IPOPT options as
    (name, value) pairs; jit: compile the NLP's C code with gcc -O1 (about 30 % faster solves,
    but a one-off compile of minutes on a 2-core machine; needs a C compiler).
    violation_tol: largest accepted violation of a returned plan's keep-out margin
    [Mahalanobis units] before it is rejected in favour of the fallback.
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
    v_min: tuple[float, float] = (0.0, -8.0)
    v_max: tuple[float, float] = (25.0, 8.0)
    accel_min: tuple[float, float] = (-6.0, -4.0)
    accel_max: tuple[float, float] = (3.0, 4.0)
    brake_decel: float = 3.0
    max_iter: int = 100
    max_cpu_time: float = 1.0
    tol: float = 1e-4
    mu_strategy: str = "monotone"
    mu_init: float = 1e-3
    mu_init_cold: float = 0.1
    ipopt_extra: tuple[tuple[str, object], ...] = ()
    jit: bool = False
    violation_tol: float = 1e-3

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
        if self.policy not in ("mode_controls", "feedback"):
            raise ValueError(f"UASMPCConfig.policy must be 'mode_controls' or 'feedback', got {self.policy!r}")
        for name in ("Q", "R1", "R2"):
            object.__setattr__(self, name, _pair(name, getattr(self, name), positive=True))
        for name in ("v_min", "v_max", "accel_min", "accel_max"):
            object.__setattr__(self, name, _pair(name, getattr(self, name)))
        if np.any(np.asarray(self.v_min) > np.asarray(self.v_max)):
            raise ValueError("UASMPCConfig.v_min must be <= v_max")
        if np.any(np.asarray(self.accel_min) > 0) or np.any(np.asarray(self.accel_max) < 0):
            raise ValueError("UASMPCConfig.accel_min must be <= 0 <= accel_max")
        if not self.brake_decel > 0:
            raise ValueError(f"UASMPCConfig.brake_decel must be > 0, got {self.brake_decel}")
        if not (isinstance(self.max_iter, int) and self.max_iter >= 1):
            raise ValueError(f"UASMPCConfig.max_iter must be an int >= 1, got {self.max_iter!r}")
        if not self.max_cpu_time > 0:
            raise ValueError(f"UASMPCConfig.max_cpu_time must be > 0, got {self.max_cpu_time}")
        if not self.tol > 0:
            raise ValueError(f"UASMPCConfig.tol must be > 0, got {self.tol}")
        if self.mu_strategy not in ("monotone", "adaptive"):
            raise ValueError(f"UASMPCConfig.mu_strategy must be 'monotone' or 'adaptive', got {self.mu_strategy!r}")
        for name in ("mu_init", "mu_init_cold"):
            if not getattr(self, name) > 0:
                raise ValueError(f"UASMPCConfig.{name} must be > 0, got {getattr(self, name)}")
        if not self.violation_tol >= 0:
            raise ValueError(f"UASMPCConfig.violation_tol must be >= 0, got {self.violation_tol}")
        object.__setattr__(self, "ipopt_extra", tuple((str(k), v) for k, v in self.ipopt_extra))


def cost_terms(
    u: np.ndarray, xref: np.ndarray, uref: np.ndarray, v0: np.ndarray, w: np.ndarray, cfg: UASMPCConfig
) -> dict[str, float]:
    """The expected cost split into its terms, numpy (same formula as the NLP).

    u: (M, N, 2) planner-frame controls [m/s]; xref: (N, 2) reference positions at steps 1..N
    [m]; uref: (N, 2) reference velocities [m/s]; v0: (2,) current ego velocity (u_{-1});
    w: (M,) mode weights. Returns {'tracking', 'control', 'smoothness', 'total'}.
    """
    dt = cfg.horizon.dt
    pos = dt * np.cumsum(u, axis=1)
    dx, du = pos - xref, u - uref
    dd = np.diff(np.concatenate([np.broadcast_to(v0, (u.shape[0], 1, 2)), u], axis=1), axis=1)
    terms = {
        "tracking": float(w @ np.einsum("mkc,c,mkc->m", dx, np.asarray(cfg.Q), dx)),
        "control": float(w @ np.einsum("mkc,c,mkc->m", du, np.asarray(cfg.R1), du)),
        "smoothness": float(w @ np.einsum("mkc,c,mkc->m", dd, np.asarray(cfg.R2), dd)),
    }
    terms["total"] = terms["tracking"] + terms["control"] + terms["smoothness"]
    return terms


@dataclass(frozen=True)
class _Problem:
    """One step's problem data in the planner frame (what ``plan`` packs into the NLP)."""

    rot: np.ndarray  # (2, 2) planner -> world rotation
    origin: np.ndarray  # (2,) ego position, world [m]
    mu: np.ndarray  # (M, A, N, 2)
    cov: np.ndarray  # (M, A, N, 2, 2) alpha already applied
    half: np.ndarray  # (A, 2)
    mask: np.ndarray  # (A,)
    obs: np.ndarray  # (A, 2) observed neighbour positions
    ids: tuple  # (A,) agent ids or None
    xref: np.ndarray  # (N, 2)
    uref: np.ndarray  # (N, 2)
    w: np.ndarray  # (M,)
    v0: np.ndarray  # (2,)


class UASMPC:
    """The UA-SMPC planner (``Planner`` protocol). The NLP is built once in the constructor
    (``build_count`` counts builds, ``build_time_s`` the last one) and solved every ``plan``
    call with a warm start from the previous solution shifted by one step."""

    def __init__(self, config: Optional[UASMPCConfig] = None) -> None:
        self.config = config or UASMPCConfig()
        self.build_count = 0
        self._nlp: BuiltNLP = self._build()
        self.reset()

    # ------------------------------------------------------------------ public API
    @property
    def build_time_s(self) -> float:
        """Wall time of the last NLP build [s]."""
        return self._nlp.build_time_s

    def reset(self) -> None:
        """Forget the warm start, neighbour slots and previous plan (start of an episode)."""
        self._prev_plan: Optional[Plan] = None
        self._prev_sol: Optional[dict] = None  # world-frame controls + duals of the last solve
        self._slots: dict[str, int] = {}
        self._shifts = 0

    def plan(self, inp: PlannerInput, warm_start: bool = True) -> Plan:
        """Plan one step. World frame in and out (see ``Plan``). ``warm_start=False`` solves
        from the reference (cold) but still records the solution. Raises ``ValueError`` only
        for inconsistent input (prediction/reference steps or dt not matching the horizon)."""
        self._check(inp)
        prob = self._problem(inp)
        nlp, lay, cfg = self._nlp, self._nlp.layout, self.config
        pvec = self._pack(prob)
        x0, lam_x0, lam_g0 = self._initial_guess(prob, warm_start)
        lbx, ubx = nlp.lbx.copy(), nlp.ubx.copy()
        if cfg.policy == "feedback":  # gains of padding slots are fixed to 0 (removed by IPOPT)
            k0 = np.broadcast_to(prob.mask[:, None, None], (cfg.a_max, 2, 2)).astype(bool)
            kk = np.broadcast_to(prob.mask[None, None, :, None, None], lay.x["KK"][1]).astype(bool)
            for name, keep in (("K0", k0), ("KK", kk)):
                lo, hi = NLPLayout.get(lbx, lay.x, name).copy(), NLPLayout.get(ubx, lay.x, name).copy()
                lo[~keep], hi[~keep] = 0.0, 0.0
                NLPLayout.put(lbx, lay.x, name, lo)
                NLPLayout.put(ubx, lay.x, name, hi)
        args = dict(x0=x0, p=pvec, lbx=lbx, ubx=ubx, lbg=nlp.lbg, ubg=nlp.ubg)
        solver = nlp.cold_solver
        if lam_g0 is not None:
            args.update(lam_x0=lam_x0, lam_g0=lam_g0)
            solver = nlp.solver
        t0 = time.perf_counter()
        try:
            sol = solver(**args)
            stats = solver.stats()
            status, iters = str(stats.get("return_status", "unknown")), int(stats.get("iter_count", -1))
        except RuntimeError as err:  # CasADi raises on evaluation errors (NaN etc.)
            sol, status, iters = None, f"solver_error: {err}", -1
        ms = 1e3 * (time.perf_counter() - t0)

        if sol is not None and status in _OK_STATUSES:
            xs = np.asarray(sol["x"]).ravel()
            u = self._controls(xs)
            worst = self._worst_margin(prob, u)
            if worst >= -cfg.violation_tol:
                plan = self._make_plan(prob, u, status, True, "none", iters, ms)
                self._prev_sol = {
                    "u_world": np.einsum("ab,mkb->mka", prob.rot, u),
                    "lam_x": np.asarray(sol["lam_x"]).ravel(),
                    "lam_g": np.asarray(sol["lam_g"]).ravel(),
                    "slots": dict(self._slots),
                }
                self._prev_plan, self._shifts = plan, 0
                return plan
            status = f"{status}; constraint violated by {-worst:.3g}"
        return self._fallback(inp, prob, status, iters, ms)

    # ------------------------------------------------------------------ internals
    def _build(self) -> BuiltNLP:
        self.build_count += 1
        nlp = build_nlp(self.config)
        log.debug("UA-SMPC NLP built in %.2f s", nlp.build_time_s)
        return nlp

    def _check(self, inp: PlannerInput) -> None:
        N, dt = self.config.horizon.steps, self.config.horizon.dt
        for pred in inp.predictions:
            if pred.steps != N or not np.isclose(pred.dt, dt, rtol=1e-6, atol=1e-9):
                raise ValueError(
                    f"prediction {pred.agent_id!r}: {pred.steps} steps at dt={pred.dt} do not match the "
                    f"planner horizon ({N} steps at dt={dt})"
                )
        ref = inp.reference
        if ref.steps != N or not np.isclose(ref.dt, dt, rtol=1e-6, atol=1e-9):
            raise ValueError(
                f"reference: {ref.steps} steps at dt={ref.dt} do not match the planner horizon ({N} steps at dt={dt})"
            )

    def _assign_slots(self, ids: list[str]) -> list[int]:
        """Slot per selected agent: agents seen last step keep theirs, new ones take free slots."""
        keep = {a: s for a, s in self._slots.items() if a in ids}
        free = [s for s in range(self.config.a_max) if s not in keep.values()]
        slots = [keep[a] if a in keep else free.pop(0) for a in ids]
        self._slots = dict(zip(ids, slots))
        return slots

    def _problem(self, inp: PlannerInput) -> _Problem:
        cfg = self.config
        A, M, N = cfg.a_max, cfg.modes, cfg.horizon.steps
        ego = inp.ego
        c, s = np.cos(ego.heading), np.sin(ego.heading)
        rot = np.array([[c, -s], [s, c]])  # planner -> world
        origin = ego.position

        def to_planner(pts: np.ndarray) -> np.ndarray:
            return (np.asarray(pts) - origin) @ rot  # = rot.T @ (p - origin), row-wise

        # the A_max nearest agents, nearest first
        dists = [float(np.linalg.norm(a.position - origin)) for a in inp.agents]
        order = sorted(range(len(inp.agents)), key=lambda n: dists[n])[:A]
        slots = self._assign_slots([inp.agents[n].agent_id for n in order])

        mu = np.zeros((M, A, N, 2))
        mu[..., 0] = _FAR
        cov = np.broadcast_to(np.eye(2), (M, A, N, 2, 2)).copy()
        half = np.ones((A, 2))
        mask = np.zeros(A)
        obs = np.zeros((A, 2))
        ids: list = [None] * A
        probs = np.zeros((len(order), M))
        for row, (n, slot) in enumerate(zip(order, slots)):
            agent, pred = inp.agents[n], inp.predictions[n].top_modes(M)
            k = pred.num_modes
            take = np.where(np.arange(M) < k, np.arange(M), 0)  # missing modes repeat the top one
            mu[:, slot] = to_planner(pred.means[take])
            # Sigma_planner = rot' Sigma_world rot, then alpha scaling
            cov[:, slot] = cfg.alpha * np.einsum("ba,mkbc,cd->mkad", rot, pred.covs[take], rot)
            half[slot] = overlap_half_extents(
                ego.length, ego.width, agent.length, agent.width, agent.heading - ego.heading
            )
            mask[slot] = 1.0
            obs[slot] = to_planner(agent.position)
            ids[slot] = agent.agent_id
            probs[row, :k] = pred.weights
        w = probs.mean(axis=0) if len(order) else np.eye(M)[0]
        w = w / w.sum()
        unused = w <= 1e-12
        if np.any(unused):  # copies of mode 0 share its weight (same optimum, no flat directions)
            mu[unused], cov[unused] = mu[0], cov[0]
            share = w[0] / (1 + unused.sum())
            w[0], w[unused] = share, share

        ref = inp.reference
        xref = to_planner(ref.positions[1:])
        uref = ref.velocities @ rot
        v0 = np.clip(ego.velocity @ rot, cfg.v_min, cfg.v_max)
        return _Problem(rot, origin, mu, cov, half, mask, obs, tuple(ids), xref, uref, w, v0)

    def _pack(self, prob: _Problem) -> np.ndarray:
        lay = self._nlp.layout
        pvec = np.zeros(NLPLayout.size(lay.p))
        sm = inv_sqrt_2x2(prob.cov)
        NLPLayout.put(pvec, lay.p, "mu", prob.mu)
        s3 = np.stack([sm[..., 0, 0], sm[..., 0, 1], sm[..., 1, 1]], axis=-1)
        NLPLayout.put(pvec, lay.p, "S", s3)
        NLPLayout.put(pvec, lay.p, "aux", sd_aux(s3, np.broadcast_to(prob.half[None, :, None], s3.shape[:-1] + (2,))))
        for name in ("half", "mask", "xref", "uref", "w", "v0"):
            NLPLayout.put(pvec, lay.p, name, getattr(prob, name))
        NLPLayout.put(pvec, lay.p, "o", prob.obs)
        return pvec

    def _controls(self, xs: np.ndarray) -> np.ndarray:
        """(M, N, 2) planner-frame controls from a decision vector."""
        lay = self._nlp.layout
        u0, U = NLPLayout.get(xs, lay.x, "u0"), NLPLayout.get(xs, lay.x, "U")
        return np.concatenate([np.broadcast_to(u0, (U.shape[0], 1, 2)), U], axis=1)

    def _pack_controls(self, u: np.ndarray, xs: np.ndarray) -> None:
        """Write (M, N, 2) controls into a decision vector (feedback: h = u, K = 0)."""
        lay = self._nlp.layout
        NLPLayout.put(xs, lay.x, "u0", u[0, 0])
        NLPLayout.put(xs, lay.x, "U", u[:, 1:])
        NLPLayout.put(xs, lay.x, "X", self.config.horizon.dt * np.cumsum(u, axis=1))
        if self.config.policy == "feedback":
            NLPLayout.put(xs, lay.x, "h0", u[0, 0])
            NLPLayout.put(xs, lay.x, "H", u[:, 1:])

    def _initial_guess(self, prob: _Problem, warm: bool):
        """Primal (and dual) starting point: the previous solution shifted one step, else the best
        simple guess. Returns (x0, lam_x0, lam_g0); the multipliers are None for a cold start."""
        cfg, lay = self.config, self._nlp.layout
        M = cfg.modes
        xs = np.zeros(NLPLayout.size(lay.x))
        prev = self._prev_sol if warm else None
        if prev is not None:
            u_prev = np.einsum("ba,mkb->mka", prob.rot, prev["u_world"])  # world -> current planner frame
            u = np.concatenate([u_prev[:, 1:], u_prev[:, -1:]], axis=1)
            u[:, 0] = u[0, 0]  # the new shared first control: the most likely mode's
            u = np.clip(u, cfg.v_min, cfg.v_max)
            # only a badly infeasible shift is replaced (a cut-in, a new agent): small violations
            # (e.g. the repeated last control in car following) are what the duals fix quickly
            if self._worst_margin(prob, u) < -1.0:
                best = self._best_simple_guess(prob)
                if self._worst_margin(prob, best) > self._worst_margin(prob, u):
                    u, prev = best, None
        else:
            u = self._best_simple_guess(prob)
        self._pack_controls(u, xs)
        if prev is None or prev["lam_x"] is None:
            return xs, None, None

        lam_x = np.zeros_like(xs)
        full = self._controls(prev["lam_x"])
        full = np.concatenate([full[:, 1:], full[:, -1:]], axis=1)
        NLPLayout.put(lam_x, lay.x, "u0", full[0, 0])
        NLPLayout.put(lam_x, lay.x, "U", full[:, 1:])

        lam_g = np.zeros(NLPLayout.size(lay.g))
        old = prev["lam_g"]
        pairs = [("acc0", "accU")] + ([("feq0", "feqU")] if cfg.policy == "feedback" else [])
        for first, rest in pairs:
            r = NLPLayout.get(old, lay.g, rest)
            f = np.concatenate([np.broadcast_to(NLPLayout.get(old, lay.g, first), (M, 1, 2)), r], axis=1)
            f = np.concatenate([f[:, 1:], f[:, -1:]], axis=1)
            NLPLayout.put(lam_g, lay.g, first, f[0, 0])
            NLPLayout.put(lam_g, lay.g, rest, f[:, 1:])
        dyn = NLPLayout.get(old, lay.g, "dyn")
        NLPLayout.put(lam_g, lay.g, "dyn", np.concatenate([dyn[:, 1:], dyn[:, -1:]], axis=1))
        coll_old = NLPLayout.get(old, lay.g, "coll")
        coll = np.zeros_like(coll_old)
        for agent, slot in self._slots.items():  # a neighbour's multipliers follow it, shifted in k
            if agent in prev["slots"]:
                c = coll_old[:, prev["slots"][agent]]
                coll[:, slot] = np.concatenate([c[:, 1:], c[:, -1:]], axis=1)
        NLPLayout.put(lam_g, lay.g, "coll", coll)
        return xs, lam_x, lam_g

    def _best_simple_guess(self, prob: _Problem) -> np.ndarray:
        """(M, N, 2) cold-start controls: the first feasible of (reference velocities, current
        velocity held, braking at ``brake_decel``), else the one with the largest worst margin.
        Starting the interior-point method outside the keep-out regions avoids most local
        infeasibility reports (e.g. a reference running straight through a stopped car)."""
        cfg = self.config
        M, N, dt = cfg.modes, cfg.horizon.steps, cfg.horizon.dt
        speed = max(0.0, float(prob.v0[0]))
        brake = np.maximum(0.0, speed - cfg.brake_decel * dt * np.arange(1, N + 1))[:, None] * np.array([1.0, 0.0])
        cands = [np.clip(prob.uref, cfg.v_min, cfg.v_max), np.broadcast_to(prob.v0, (N, 2)), brake]
        cands = [np.broadcast_to(c, (M, N, 2)).copy() for c in cands]
        worst = [self._worst_margin(prob, c) for c in cands]
        for c, m in zip(cands, worst):
            if m >= 0:
                return c
        return cands[int(np.argmax(worst))]

    def _margins(self, prob: _Problem, u: np.ndarray) -> np.ndarray:
        """(M, A, N) keep-out margins of planned positions (numpy reference, masked = +inf)."""
        pos = self.config.horizon.dt * np.cumsum(u, axis=1)  # (M, N, 2)
        m = keepout_margins(
            pos[:, None], prob.mu, prob.cov, prob.half[None, :, None, :], self.config.p
        )
        return np.where(prob.mask[None, :, None] > 0, m, np.inf)

    def _worst_margin(self, prob: _Problem, u: np.ndarray) -> float:
        m = self._margins(prob, u)
        return float(m.min()) if m.size else np.inf

    def _make_plan(self, prob, u, status, success, fallback, iters, ms) -> Plan:
        cfg = self.config
        pos = np.concatenate([np.zeros((u.shape[0], 1, 2)), cfg.horizon.dt * np.cumsum(u, axis=1)], axis=1)
        pos_w = prob.origin + pos @ prob.rot.T
        u_w = u @ prob.rot.T
        return Plan(
            control=u_w[0, 0].copy(),
            positions=pos_w,
            controls=u_w,
            mode_weights=prob.w.copy(),
            status=status,
            success=success,
            fallback=fallback,
            iterations=iters,
            solve_time_ms=ms,
            cost_terms=cost_terms(u, prob.xref, prob.uref, prob.v0, prob.w, cfg),
        )

    def _fallback(self, inp: PlannerInput, prob: _Problem, status: str, iters: int, ms: float) -> Plan:
        cfg = self.config
        M, N, dt = cfg.modes, cfg.horizon.steps, cfg.horizon.dt
        # does the start lie inside a keep-out region of the first predicted step?
        first = keepout_margins(np.zeros(2), prob.mu[:, :, 0], prob.cov[:, :, 0], prob.half[None], cfg.p)
        first = np.where(prob.mask[None] > 0, first, np.inf)
        if first.size and first.min() < 0:
            slot = int(np.unravel_index(np.argmin(first), first.shape)[1])
            status = f"{status}; start inside keep-out of agent {prob.ids[slot]!r}"
        if self._prev_plan is not None and self._shifts < N - 1:
            prev = self._prev_plan.controls @ prob.rot  # world -> planner
            u = np.concatenate([prev[:, 1:], prev[:, -1:]], axis=1)
            kind = "shifted"
            self._shifts += 1
        else:
            speed = max(0.0, float(inp.ego.velocity @ prob.rot[:, 0]))
            dirs = prob.uref / np.maximum(np.linalg.norm(prob.uref, axis=1, keepdims=True), 1e-9)
            dirs[np.linalg.norm(prob.uref, axis=1) < 1e-6] = (1.0, 0.0)
            speeds = np.maximum(0.0, speed - cfg.brake_decel * dt * np.arange(1, N + 1))
            u = np.broadcast_to(speeds[:, None] * dirs, (M, N, 2)).copy()
            kind = "brake"
            self._shifts = N  # nothing left to shift until the next successful solve
        log.info("UA-SMPC fallback %s: %s", kind, status)
        plan = self._make_plan(prob, u, status, False, kind, iters, ms)
        self._prev_plan = plan
        # the next solve starts from this plan (primal only: the old duals are one step stale)
        self._prev_sol = {"u_world": plan.controls, "lam_x": None, "lam_g": None, "slots": dict(self._slots)}
        return plan
