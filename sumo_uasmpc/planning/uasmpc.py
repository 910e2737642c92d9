"""UA-SMPC: the uncertainty-aware stochastic MPC of the paper (section III), CasADi + IPOPT/FATROP.

Problem solved every step (planner frame: centred on the current ego position, x along the
ego heading, y to its left; positions [m], controls = velocities [m/s])::

    min   sum_j p^j sum_{k=0}^{N-1} [ dx_{k+1}' Q dx_{k+1} + (lambda - 1) Q_2 (n_{k+1}' dx_{k+1})^2
                                     + du_k' R1 du_k + (u_k - u_{k-1})' R2 (u_k - u_{k-1}) ]
          +  rho sum s
    s.t.  x_{k+1}^j = x_k^j + dt u_k^j,  x_0 = 0                  (single integrator)
          v_min <= u_k^j <= v_max                                  (component-wise)
          accel_min dt <= u_k^j - u_{k-1}^j <= accel_max dt        (per-step velocity change)
          dist_2(S (x_{k}^j - mu_{k}^{i,j}), S R^i) - sqrt(beta) + s_{k}^{i,j} >= 0,  s >= 0
          u_0^j = u_0 shared by all modes

with dx = x - x_ref, du = u - u_ref (u_ref from finite differences of the reference), n_k the
reference's unit normal at step k, lambda = ``lateral_weight`` (1: the paper's cost),
S = (alpha Sigma)^{-1/2} with Sigma seen in the overlap rectangle's frame, mu in that frame
too, beta = chi2.ppf(p, 2) = -2 log(1 - p). The slacks s make the problem
an exact penalty of the paper's: whenever the hard problem has a local optimum whose keep-out
multipliers are all below rho, that point (with s = 0) is an optimum of this one, and when no
feasible plan exists the solver returns the plan of least (l1) violation instead of spending its
time limit proving infeasibility (docs/planner.md). ``penalty=None`` drops the slacks.

Decisions taken where the paper is silent (all documented in docs/planner.md):

* **u_{-1} is the current ego velocity** (planner frame, clipped into the velocity box); the
  smoothness sum is indexed backwards, (u_k - u_{k-1}) for k = 0..N-1.
* **Shared mode index**: each agent's modes are sorted by probability and its top-Xi kept
  (renormalised); an agent with fewer modes repeats its most likely one (probability 0 there);
  ``p^j`` = mean over the valid agents of their j-th mode probability. A shared mode no agent
  has (p^j = 0) is a copy of mode 0 and mode 0's weight is split over the copies.
* **Collision constraint**: the closed form written as a *signed* distance (negative inside
  the overlap parallelogram), evaluated by the compiled kernel of ``_kernel`` (two edges suffice
  outside, see there). Equal to ``collision.keepout_margin`` outside; the same feasible set.
* **Padding** to A_max neighbour slots with a mask (rows become the constant 1 >= 0); more
  agents than A_max: the nearest are used; a neighbour keeps its slot from step to step.
* **Overlap rectangle** (``keepout``): ``keepout_frame='path'`` (default) aligns the rectangle
  of step k with the reference's heading at step k and sizes it with the agent's predicted
  heading (mean motion), or with the agent's predicted heading where that box is smaller
  (a long agent at a small angle); ``'current'`` is the paper's, from both current headings,
  axis-aligned in the planner frame for every step.
* **Lateral weight**: ``lateral_weight`` multiplies the tracking weight across the reference
  (the normal n_k) for every step; 1 is the paper's cost. With Q isotropic (the default) the
  tracking term is then Q_1 along the path and lambda Q_2 across it: turns are followed
  instead of cut (docs/closed_loop.md).

Policies (``UASMPCConfig.policy``): ``'mode_controls'`` (default: u_0 and u_k^j are the decisions)
and ``'feedback'`` (the paper's h + K gains, lifted; IPOPT only). With deterministic predictions
the gains only multiply known vectors, so both reach the same optimal controls and cost (tested).

Warm start: the previous solution rotated into the new planner frame and shifted by one step
(last control repeated); IPOPT also gets its multipliers shifted likewise. After a step whose
converged plan violated a region and was replaced by the fallback (``infeasible='fallback'``),
the previous solution is that least-violation plan, not the fallback driven; after any other
fallback it is the fallback plan (primal only). A badly infeasible shift (a cut-in) is replaced
by the best of three simple guesses, solved cold.

Outcome of a step (``Plan.status`` / ``fallback``; ``plan`` never raises on solver trouble):
the solver converged and the plan keeps out of every region: 'solved'. It converged but the
plan violates a keep-out row by more than ``violation_tol``: 'violation', and with
``infeasible='least_violation'`` that plan is returned (success, its ``violation`` logged),
with ``'fallback'`` the fallback is. The solver stopped unconverged, at its iteration or time
limit or stalled (steps too small to progress), and ``at_limit='iterate'``: its last iterate is
driven if it keeps out of every region (status 'max_iter' / 'time_limit' / 'stalled', not a
success, no fallback), else the fallback. The solver failed
otherwise (a limit under ``at_limit='fallback'``, numerical trouble, reported infeasibility):
the fallback, i.e. the previous plan shifted by one step if there is one, it has
not been shifted N - 1 times already and it keeps out of the regions or goes no deeper into
them than braking (smallest signed margin), else braking along the reference at ``brake_decel``. A
signal during a solve raises ``SolveInterrupted`` (a ``KeyboardInterrupt``) instead.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass, replace
from typing import Optional

import numpy as np

from sumo_uasmpc.planning._kernel import keepout_rows_np, row_params
from sumo_uasmpc.planning._solvers import SolveResult, StepData, make_backend
from sumo_uasmpc.planning.collision import chi2_radius, inv_sqrt_2x2
from sumo_uasmpc.planning.config import UASMPCConfig
from sumo_uasmpc.planning.keepout import ego_headings, overlap_geometry, reference_headings
from sumo_uasmpc.planning.status import SolveInterrupted
from sumo_uasmpc.types import Plan, PlannerInput

#: statuses whose last iterate may be driven when it is feasible (``at_limit='iterate'``)
_LIMITS = ("max_iter", "time_limit", "stalled")  # unconverged stops: ``at_limit`` decides
#: statuses after which ``UASMPCConfig.rescue``'s solver tries the step again
_RESCUED = _LIMITS + ("numerical_error",)

log = logging.getLogger(__name__)

__all__ = ["UASMPCConfig", "UASMPC", "SolveInterrupted", "cost_terms"]

_FAR = 1.0e4  # [m] where padding slots put their (masked) neighbour, to keep arithmetic finite
_RESTART_MARGIN = -1.0  # a shifted plan violating a region by more than this is not warm-started


def cost_terms(
    u: np.ndarray, xref: np.ndarray, uref: np.ndarray, v0: np.ndarray, w: np.ndarray, cfg: UASMPCConfig,
    nref: np.ndarray,
) -> dict[str, float]:
    """The expected cost split into its terms, numpy (same formula as the NLP, without the
    penalty).

    u: (M, N, 2) planner-frame controls [m/s]; xref: (N, 2) reference positions at steps 1..N
    [m]; uref: (N, 2) reference velocities [m/s]; v0: (2,) current ego velocity (u_{-1});
    w: (M,) mode weights; nref: (N, 2) unit normals of the reference at steps 1..N (the
    lateral weight's direction). Returns {'tracking', 'control', 'smoothness', 'total'};
    'tracking' includes the extra lateral term (lateral_weight - 1) Q[1] (n_k'(x_k - xref_k))^2.
    """
    dt = cfg.horizon.dt
    pos = dt * np.cumsum(u, axis=1)
    dx, du = pos - xref, u - uref
    dd = np.empty_like(u)  # u_k - u_{k-1} with u_{-1} = v0 (np.diff with prepend: 4x slower)
    dd[:, 0] = u[:, 0] - v0
    dd[:, 1:] = u[:, 1:] - u[:, :-1]
    lateral = np.sum(dx * nref, axis=-1)  # (M, N)

    def weighted(d: np.ndarray, diag) -> np.ndarray:  # (M,) sum_k d_k' diag(diag) d_k
        return ((d * d) @ np.asarray(diag, float)).sum(axis=1)

    terms = {
        "tracking": float(w @ (weighted(dx, cfg.Q)
                               + (cfg.lateral_weight - 1.0) * cfg.Q[1] * np.sum(lateral * lateral, axis=1))),
        "control": float(w @ weighted(du, cfg.R1)),
        "smoothness": float(w @ weighted(dd, cfg.R2)),
    }
    terms["total"] = terms["tracking"] + terms["control"] + terms["smoothness"]
    return terms


@functools.lru_cache(maxsize=8)
def _identity_covs(M: int, A: int, N: int) -> np.ndarray:
    """(M, A, N, 2, 2) identity covariances, read-only: the padding slots' (masked) regions."""
    out = np.broadcast_to(np.eye(2), (M, A, N, 2, 2)).copy()
    out.flags.writeable = False
    return out


def _top_modes(preds: list, M: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The M most probable modes of each prediction, most probable first (stable order on
    ties; a prediction with fewer modes repeats its most probable one): means (n, M, N, 2),
    covs (n, M, N, 2, 2) and the kept weights renormalised (n, M), 0 for repeated modes.
    Selected in one batch per number of modes (a learned predictor gives pedestrians and
    vehicles different counts)."""
    groups: dict[int, list[int]] = {}
    for i, p in enumerate(preds):
        groups.setdefault(len(p.weights), []).append(i)
    if len(groups) == 1:
        return _top_modes_of_equal(preds, M)
    steps = preds[0].means.shape[-2]
    means, covs = np.empty((len(preds), M, steps, 2)), np.empty((len(preds), M, steps, 2, 2))
    probs = np.empty((len(preds), M))
    for idx in groups.values():
        means[idx], covs[idx], probs[idx] = _top_modes_of_equal([preds[i] for i in idx], M)
    return means, covs, probs


def _top_modes_of_equal(preds: list, M: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``_top_modes`` of predictions that all have the same number of modes K."""
    weights = np.stack([p.weights for p in preds])  # (n, K)
    top = np.argsort(-weights, axis=1, kind="stable")[:, :M]
    k = top.shape[1]
    rows = np.arange(len(preds))[:, None]
    if weights.shape[1] == 1:  # one mode each (constant velocity): repeated, no gather
        means = np.repeat(np.stack([p.means for p in preds]), M, axis=1)
        covs = np.repeat(np.stack([p.covs for p in preds]), M, axis=1)
    else:
        take = top if k == M else np.concatenate([top, np.repeat(top[:, :1], M - k, axis=1)], axis=1)
        means = np.stack([p.means for p in preds])[rows, take]
        covs = np.stack([p.covs for p in preds])[rows, take]
    wk = weights[rows, top]
    probs = np.zeros((len(preds), M))
    probs[:, :k] = wk / wk.sum(axis=1, keepdims=True)
    return means, covs, probs


@dataclass(frozen=True)
class _Problem:
    """One step's problem data in the planner frame (what ``plan`` packs into the solver).
    A = a_max slots, M = Xi modes, N steps; alpha is already applied to ``cov``."""

    rot: np.ndarray  # (2, 2) planner -> world rotation
    origin: np.ndarray  # (2,) ego position, world [m]
    mu: np.ndarray  # (M, A, N, 2) [m]
    cov: np.ndarray  # (M, A, N, 2, 2) [m^2]
    half: np.ndarray  # (M, A, N, 2) overlap rectangles' half-extents [m]
    angle: np.ndarray  # (M, A, N) their axes' angle [rad]
    mask: np.ndarray  # (A,)
    obs: np.ndarray  # (A, 2) observed neighbour positions [m]
    ids: tuple  # (A,) agent ids or None
    xref: np.ndarray  # (N, 2) [m]
    uref: np.ndarray  # (N, 2) [m/s]
    nref: np.ndarray  # (N, 2) unit normals (left) of the reference at steps 1..N
    ref_heading: np.ndarray  # (N,) the rectangles' ego headings at steps 1..N (keepout.ego_headings), world [rad]
    w: np.ndarray  # (M,)
    v0: np.ndarray  # (2,) [m/s]
    step: StepData  # the same, as the back ends take it


class UASMPC:
    """The UA-SMPC planner (``Planner`` protocol). The solver is built once in the constructor
    (``build_count`` counts builds, ``build_time_s`` the last one; ``kernel`` tells how the
    keep-out rows are evaluated) and solved every ``plan`` call with a warm start from the
    previous solution shifted by one step."""

    def __init__(self, config: Optional[UASMPCConfig] = None) -> None:
        self.config = config or UASMPCConfig()
        self.build_count = 0
        self._radius = chi2_radius(self.config.p)
        self._backend = self._build()
        self._rescue = None
        if self.config.rescue is not None:
            self._rescue = make_backend(replace(self.config, solver=self.config.rescue, rescue=None))
        self._chain_backend = None  # the solver of steps in an infeasible chain (``chain_max_iter``)
        if self.config.chain_max_iter is not None and self.config.chain_max_iter < self.config.max_iter:
            self._chain_backend = make_backend(replace(self.config, max_iter=self.config.chain_max_iter))
        self.reset()

    # ------------------------------------------------------------------ public API
    @property
    def build_time_s(self) -> float:
        """Wall time of the last build [s] (kernel load or compile included)."""
        return self._backend.built.build_time_s

    @property
    def kernel(self):
        """The keep-out kernel (``_kernel.Kernel``: compiled or interpreted, built or loaded from
        the cache, and how long that took), or None without neighbour slots."""
        return self._backend.kernel

    @property
    def last_solver_seconds(self) -> float:
        """Wall time of the last solver call [s] (``plan()`` wall time minus this is the Python
        share of a step)."""
        return self._last_solver_s

    def reset(self) -> None:
        """Forget the warm start, neighbour slots and previous plan (start of an episode)."""
        self._prev_plan: Optional[Plan] = None
        self._prev_sol: Optional[dict] = None  # world-frame controls + the back end's warm data
        self._slots: dict[str, int] = {}
        self._shifts = 0
        self._last_solver_s = 0.0
        self._in_chain = False  # the last step had no feasible plan (see ``chain_max_iter``)

    def plan(self, inp: PlannerInput, warm_start: bool = True) -> Plan:
        """Plan one step. World frame in and out (see ``Plan``). ``warm_start=False`` solves
        from the simple guesses (cold) but still records the solution. Raises ``ValueError``
        for inconsistent input (prediction/reference steps or dt not matching the horizon) and
        ``SolveInterrupted`` when a signal interrupts the solve; never on solver trouble."""
        self._check(inp)
        prob = self._problem(inp)
        u0, prev, margins = self._initial_controls(prob, warm_start)
        slacks = self.config.penalty * np.maximum(0.0, -margins) if self.config.soft else None
        chain = self._in_chain and self._chain_backend is not None
        if chain:
            res = self._chain_backend.solve(prob.step, u0, slacks, prev)
            res = replace(res, message=f"{res.message}; chain limit {self.config.chain_max_iter}")
        else:
            res = self._backend.solve(prob.step, u0, slacks, prev)
            if self._rescue is not None and res.status in _RESCUED:
                res = self._rescued(prob, u0, slacks, res)
        self._last_solver_s = res.seconds
        plan = self._outcome(inp, prob, res)
        self._after_solve(prob, res, plan, chain)
        return plan

    # ------------------------------------------------------------------ internals
    def _build(self):
        self.build_count += 1
        backend = make_backend(self.config)
        log.debug("UA-SMPC %s built in %.2f s (keep-out kernel: %s)", backend.name, backend.built.build_time_s,
                  backend.kernel.origin if backend.kernel else "none")
        return backend

    def _check(self, inp: PlannerInput) -> None:
        N, dt = self.config.horizon.steps, self.config.horizon.dt

        def close(a: float) -> bool:  # np.isclose(a, dt, rtol=1e-6, atol=1e-9), without its overhead
            return abs(a - dt) <= 1e-9 + 1e-6 * abs(dt)

        for pred in inp.predictions:
            if pred.steps != N or not close(pred.dt):
                raise ValueError(
                    f"prediction {pred.agent_id!r}: {pred.steps} steps at dt={pred.dt} do not match the "
                    f"planner horizon ({N} steps at dt={dt})"
                )
        ref = inp.reference
        if ref.steps != N or not close(ref.dt):
            raise ValueError(
                f"reference: {ref.steps} steps at dt={ref.dt} do not match the planner horizon ({N} steps at dt={dt})"
            )

    def _assign_slots(self, ids: list[str]) -> list[int]:
        """Slot per selected agent: agents seen last step keep theirs, new ones take free slots."""
        keep = {a: s for a, s in self._slots.items() if a in ids}
        used = set(keep.values())
        free = [s for s in range(self.config.a_max) if s not in used]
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

        # the A_max nearest agents, nearest first
        if inp.agents:
            positions = np.array([a.position for a in inp.agents])
            rel = positions - origin
            dists = np.hypot(rel[:, 0], rel[:, 1])
            order = [int(n) for n in np.argsort(dists, kind="stable")[:A]]
        else:
            order = []
        slots = self._assign_slots([inp.agents[n].agent_id for n in order])

        # the selected agents' top-M modes, gathered once, then put into their slots
        mu = np.zeros((M, A, N, 2))
        mu[..., 0] = _FAR
        cov = _identity_covs(M, A, N).copy()
        dims = np.ones((A, 2))  # agent (length, width) [m]
        head = np.zeros(A)  # agent heading, planner frame [rad]
        mask = np.zeros(A)
        obs = np.zeros((A, 2))
        ids: list = [None] * A
        w = np.eye(M)[0]  # no neighbour: all weight on the first (padding) mode
        if order:
            chosen = [inp.agents[n] for n in order]
            means, covs, probs = _top_modes([inp.predictions[n] for n in order], M)
            slot_idx = np.asarray(slots)
            mask[slot_idx] = 1.0
            dims[slot_idx] = [(a.length, a.width) for a in chosen]
            head[slot_idx] = [a.heading - ego.heading for a in chosen]
            for a, slot in zip(chosen, slots):
                ids[slot] = a.agent_id
            # planner frame: p_planner = rot' (p - origin); Sigma_planner = rot' Sigma rot, times alpha
            mu[:, slot_idx] = np.swapaxes((means - origin) @ rot, 0, 1)
            cov[:, slot_idx] = np.swapaxes(cfg.alpha * (rot.T @ covs @ rot), 0, 1)
            obs[slot_idx] = (positions[order] - origin) @ rot
            w = probs.mean(axis=0)
        w = w / w.sum()
        unused = w <= 1e-12
        if unused.any():  # copies of mode 0 share its weight (same optimum, no flat directions)
            mu[unused], cov[unused] = mu[0], cov[0]
            share = w[0] / (1 + unused.sum())
            w[0], w[unused] = share, share

        ref = inp.reference
        xref = (ref.positions[1:] - origin) @ rot
        uref = ref.velocities @ rot
        v0 = np.clip(ego.velocity @ rot, cfg.v_min, cfg.v_max)
        # the reference's heading at steps 1..N, planner frame: the lateral cost's normals and
        # (keepout_frame 'path') the overlap rectangles' axes
        path_world = reference_headings(ref.positions, ref.path, ego.heading)  # (N,)
        path_heading = path_world - ego.heading
        nref = np.stack([-np.sin(path_heading), np.cos(path_heading)], axis=-1)
        # the rectangles follow the ego's expected heading: the reference's, reached as it moves
        box_world = ego_headings(path_world, ref.positions, ego.heading)
        half, angle = overlap_geometry(cfg.keepout_frame, ego.length, ego.width, 0.0, box_world - ego.heading,
                                       dims[:, 0], dims[:, 1], head, obs, mu, cfg.horizon.dt)
        inv_sqrt = inv_sqrt_2x2(cov)
        s3 = np.stack([inv_sqrt[..., 0, 0], inv_sqrt[..., 0, 1], inv_sqrt[..., 1, 1]], axis=-1)
        rows = row_params(mu, s3, half, np.broadcast_to(mask[None, :, None], (M, A, N)), self._radius,
                          np.stack([np.cos(angle), np.sin(angle)], axis=-1))
        step = StepData(rows, xref, uref, w, v0, obs, mask, dict(self._slots), nref)
        return _Problem(rot, origin, mu, cov, half, angle, mask, obs, tuple(ids), xref, uref, nref,
                        box_world, w, v0, step)

    def _pack(self, prob: _Problem) -> np.ndarray:
        """The solver's parameter vector of a step."""
        return self._backend.pack(prob.step)

    def _margins(self, prob: _Problem, u: np.ndarray, signed: bool = False) -> np.ndarray:
        """(M, A, N) keep-out margins of the positions planned by controls u (M, N, 2), padding
        slots +inf (``keepout_rows_np``; equal to ``collision.keepout_margins``, or with
        ``signed`` to ``collision.signed_keepout_margins``)."""
        pos = self.config.horizon.dt * np.cumsum(u, axis=1)  # (M, N, 2)
        return keepout_rows_np(pos[:, None], prob.step.rows, signed)

    def _worst(self, signed_margins: np.ndarray) -> float:
        """Worst margin of the paper's (unsigned) kind from signed ones: inside the overlap
        rectangle the signed margin is below -sqrt(beta) and the unsigned one equals it."""
        return self._unsigned(float(signed_margins.min())) if signed_margins.size else np.inf

    def _unsigned(self, signed_margin: float) -> float:
        """The paper's (unsigned) margin of a signed one (clamped at -sqrt(beta))."""
        return max(signed_margin, -self._radius)

    def _worst_margin(self, prob: _Problem, u: np.ndarray) -> float:
        return self._worst(self._margins(prob, u, signed=True))

    def _deepest(self, prob: _Problem, u: np.ndarray) -> float:
        """The smallest signed keep-out margin of plan u (M, N, 2) over every row: >= 0 keeps
        out, and unlike :meth:`_worst_margin` it keeps falling inside the overlap rectangle
        (towards the agent's mean position), so it tells how deep into a region a plan goes."""
        m = self._margins(prob, u, signed=True)
        return float(m.min()) if m.size else np.inf

    def _initial_controls(self, prob: _Problem, warm: bool) -> tuple[np.ndarray, Optional[dict], np.ndarray]:
        """Starting controls (M, N, 2), the previous solve's warm data (None: cold start) and the
        start's signed margins (M, A, N): the previous solution shifted one step, else the best
        simple guess."""
        prev = self._prev_sol if warm else None
        if prev is None:
            return self._cold_start(prob)
        u_prev = np.einsum("ba,mkb->mka", prob.rot, prev["u_world"])  # world -> current planner frame
        u = np.concatenate([u_prev[:, 1:], u_prev[:, -1:]], axis=1)  # shifted by one step dt
        if self.config.replan_period is not None and self.config.replan_period < self.config.horizon.dt:
            # re-planned after replan_period < dt: the plan's piecewise-constant controls moved
            # on by that fraction of a step, blended (0.1 s of a 0.8 s step: 1/8 of the next one)
            f = self.config.replan_period / self.config.horizon.dt
            u = (1.0 - f) * u_prev + f * u
        u[:, 0] = u[0, 0]  # the new shared first control: the most likely mode's
        u = self._within_bounds(u, prob.v0)
        margins = self._margins(prob, u, signed=True)
        # only a badly infeasible shift is replaced (a cut-in, a new agent): small violations
        # (e.g. the repeated last control in car following) are what the multipliers fix quickly
        worst = self._worst(margins)
        if worst < _RESTART_MARGIN:
            best, best_margins = self._best_simple_guess(prob)
            if self._worst(best_margins) > worst:
                return best, None, best_margins
        return u, prev["warm"], margins

    def _within_bounds(self, u: np.ndarray, v0: np.ndarray) -> np.ndarray:
        """Controls u (M, N, 2) moved into the velocity box and the rate bound, step by step from
        u_{-1} = v0 (the nearest such plan for each step given the previous one). A shifted plan
        breaks the rate bound where the modes' next controls differ from the most likely mode's
        new shared first one; starting the solver there costs IPOPT a restoration phase."""
        cfg = self.config
        dt = cfg.horizon.dt
        out = np.array(u, dtype=float)  # (M, N, 2)
        # sequential in k: plain floats per mode and component (60 small numpy calls otherwise)
        for c in range(2):
            lo, hi = float(cfg.accel_min[c]) * dt, float(cfg.accel_max[c]) * dt
            vmin, vmax = float(cfg.v_min[c]), float(cfg.v_max[c])
            for m, row in enumerate(out[:, :, c].tolist()):
                prev = float(v0[c])  # every mode from v0
                for k, value in enumerate(row):
                    prev = min(max(min(max(value, prev + lo), prev + hi), vmin), vmax)
                    row[k] = prev
                out[m, :, c] = row
        return out

    def _cold_start(self, prob: _Problem) -> tuple[np.ndarray, None, np.ndarray]:
        best, margins = self._best_simple_guess(prob)
        return best, None, margins

    def _best_simple_guess(self, prob: _Problem) -> tuple[np.ndarray, np.ndarray]:
        """(M, N, 2) cold-start controls and their signed margins: the first feasible of
        (reference velocities, current velocity held, braking at ``brake_decel``), else the one
        with the largest worst margin. Starting the interior-point method outside the keep-out
        regions avoids most local infeasibility reports (e.g. a reference running straight
        through a stopped car)."""
        cfg = self.config
        M, N, dt = cfg.modes, cfg.horizon.steps, cfg.horizon.dt
        speed = max(0.0, float(prob.v0[0]))
        brake = np.maximum(0.0, speed - cfg.brake_decel * dt * np.arange(1, N + 1))[:, None] * np.array([1.0, 0.0])
        cands = np.stack([np.clip(prob.uref, cfg.v_min, cfg.v_max), np.broadcast_to(prob.v0, (N, 2)), brake])
        # the three candidates (the same for every mode) in one evaluation: (3, M, A, N)
        pos = dt * np.cumsum(cands, axis=1)  # (3, N, 2)
        margins = keepout_rows_np(pos[:, None, None], prob.step.rows, signed=True)
        best, best_worst = None, -np.inf
        for c, m in zip(cands, margins):
            worst = self._worst(m)
            if worst >= 0:
                return np.broadcast_to(c, (M, N, 2)).copy(), m
            if worst > best_worst:
                best, best_worst = (np.broadcast_to(c, (M, N, 2)).copy(), m), worst
        return best

    def _rescued(self, prob: _Problem, u0: np.ndarray, slacks: Optional[np.ndarray], first: SolveResult) -> SolveResult:
        """The rescue solver's result for a step the first solver did not converge on, from the
        same start (no duals: the first solver's are not the second's), when it converged; else
        the first result. Either way the step's time and iterations are both solves'."""
        second = self._rescue.solve(prob.step, u0, slacks, None)
        both = dict(seconds=first.seconds + second.seconds, iterations=first.iterations + max(0, second.iterations))
        if second.status == "solved" and second.controls is not None:
            log.debug("UA-SMPC %s rescued a %s step", self._rescue.name, first.status)
            return replace(second, message=f"{first.message}; rescued by {self._rescue.name}: {second.message}", **both)
        return replace(first, message=f"{first.message}; rescue failed: {second.message}", **both)

    def _outcome(self, inp: PlannerInput, prob: _Problem, res: SolveResult) -> Plan:
        """The plan of a solve: the solver's, or the fallback (see the module docstring)."""
        cfg = self.config
        status, message = res.status, res.message
        if res.controls is not None and status == "solved":
            # the solver's own row values at its solution (the same closed form as
            # ``keepout_rows_np``, to rounding), so the solution is not evaluated twice
            worst = self._worst(res.margins) if res.margins is not None else self._worst_margin(prob, res.controls)
            violation = max(0.0, -worst)
            if violation > cfg.violation_tol:
                status = "violation"
            if status == "solved" or cfg.infeasible == "least_violation":
                return self._adopt(self._make_plan(prob, res.controls, status, True, "none", res, message, violation),
                                   res, status == "violation")
            message = f"{message}; keep-out violated by {violation:.3g}"
            plan = self._fallback(inp, prob, status, message, res)
            # the fallback drives, but the next solve starts from this step's least-violation
            # optimum (the next problem is mostly this one 0.1 s later): from the fallback plan
            # FATROP ran into its iteration limit on most such chains (docs/planner.md)
            self._keep_warm(res.controls @ prob.rot.T, res, True)
            return plan
        elif res.controls is not None and status in _LIMITS and cfg.at_limit == "iterate":
            plan = self._feasible_iterate(prob, res, status, message)
            if plan is not None:
                return plan
        return self._fallback(inp, prob, status, message, res)

    def _after_solve(self, prob: _Problem, res: SolveResult, plan: Plan, chain: bool) -> None:
        """Track infeasible chains (``chain_max_iter``): a step without a feasible plan (its solver
        converged to a violating plan, or a chain solve stopped at the chain limit with a
        violating iterate) makes the next solve a chain solve; a plan that keeps out ends the
        chain. After a chain solve at its limit the next one starts from its iterate, not from
        the fallback driven: that iterate is the least-violation solve part done, and the next
        problem is mostly this one 0.1 s later."""
        if self._chain_backend is None:
            return
        at_chain_limit = chain and res.status in _LIMITS and plan.fallback != "none"
        self._in_chain = plan.status == "violation" or at_chain_limit
        if at_chain_limit and res.controls is not None:
            self._keep_warm(self._within_bounds(res.controls, prob.v0) @ prob.rot.T, res, True)

    def _feasible_iterate(self, prob: _Problem, res: SolveResult, status: str, message: str) -> Optional[Plan]:
        """The solver's last iterate at its iteration or time limit, as the plan to drive, when it
        keeps out of every region (within ``violation_tol``) once moved into the control bounds;
        else None. Such a plan is safe by the same test as a converged one, only not optimal; the
        next step starts from it and goes on converging. So a low ``max_iter`` bounds a step's
        time and only the slow solves whose iterate still violates become fallbacks (measured
        in docs/closed_loop.md, "The iteration limit")."""
        cfg = self.config
        u = self._within_bounds(res.controls, prob.v0)  # an interior-point iterate may lie a hair outside
        violation = max(0.0, -self._worst_margin(prob, u))
        if violation > cfg.violation_tol:
            return None
        return self._adopt(self._make_plan(prob, u, status, False, "none", res,
                                           f"{message}; feasible iterate driven", violation), res, False)

    def _adopt(self, plan: Plan, res: SolveResult, violated: bool) -> Plan:
        """Record a plan of the solver's as the one driven: the next step is warm-started from
        it (with the solve's warm data; ``violated`` picks IPOPT's restart instance) and a later
        fallback shifts it."""
        self._keep_warm(plan.controls, res, violated)
        self._prev_plan, self._shifts = plan, 0
        return plan

    def _keep_warm(self, u_world: np.ndarray, res: SolveResult, violated: bool) -> None:
        """Warm-start the next solve from controls ``u_world`` (M, N, 2), world frame, with the
        solve's warm data (``violated`` picks IPOPT's restart instance)."""
        warm = None if res.warm is None else {**res.warm, "violated": violated}
        self._prev_sol = {"u_world": u_world, "warm": warm}

    def _make_plan(self, prob: _Problem, u: np.ndarray, status: str, success: bool, fallback: str,
                   res: SolveResult, message: str, violation: Optional[float] = None) -> Plan:
        cfg = self.config
        pos = np.concatenate([np.zeros((u.shape[0], 1, 2)), cfg.horizon.dt * np.cumsum(u, axis=1)], axis=1)
        pos_w = prob.origin + pos @ prob.rot.T
        u_w = u @ prob.rot.T
        if violation is None:
            violation = max(0.0, -self._worst_margin(prob, u))
        return Plan(
            control=u_w[0, 0].copy(),
            positions=pos_w,
            controls=u_w,
            mode_weights=prob.w.copy(),
            status=status,
            success=success,
            fallback=fallback,
            iterations=res.iterations,
            solve_time_ms=1e3 * res.seconds,
            cost_terms=cost_terms(u, prob.xref, prob.uref, prob.v0, prob.w, cfg, prob.nref),
            violation=float(violation),
            solver_message=message,
            reference_headings=prob.ref_heading.copy(),
        )

    def _fallback(self, inp: PlannerInput, prob: _Problem, status: str, message: str, res: SolveResult) -> Plan:
        cfg = self.config
        M, N, dt = cfg.modes, cfg.horizon.steps, cfg.horizon.dt
        # does the start lie inside a keep-out region of the first predicted step?
        first = keepout_rows_np(np.zeros(2), prob.step.rows[:, :, 0])
        if first.size and first.min() < 0:
            slot = int(np.unravel_index(np.argmin(first), first.shape)[1])
            message = f"{message}; start inside keep-out of agent {prob.ids[slot]!r}"
        speed = max(0.0, float(inp.ego.velocity @ prob.rot[:, 0]))
        dirs = prob.uref / np.maximum(np.linalg.norm(prob.uref, axis=1, keepdims=True), 1e-9)
        dirs[np.linalg.norm(prob.uref, axis=1) < 1e-6] = (1.0, 0.0)
        speeds = np.maximum(0.0, speed - cfg.brake_decel * dt * np.arange(1, N + 1))
        u_brake = np.broadcast_to(speeds[:, None] * dirs, (M, N, 2)).copy()
        u, kind, deepest = u_brake, "brake", None
        if self._prev_plan is not None and self._shifts < N - 1:
            prev = self._prev_plan.controls @ prob.rot  # world -> planner
            u_shift = np.concatenate([prev[:, 1:], prev[:, -1:]], axis=1)
            # the shifted plan continues a manoeuvre (an evasive swerve, say), but only while it
            # keeps out of the regions or goes no deeper into them than braking: it must never
            # carry the ego into a stopped road user that braking would spare
            shift_deepest, deepest = self._deepest(prob, u_shift), self._deepest(prob, u_brake)
            if shift_deepest >= min(0.0, deepest):
                u, kind, deepest = u_shift, "shifted", shift_deepest
        if kind == "shifted":
            self._shifts += 1
        else:
            self._shifts = N  # nothing left to shift until the next successful solve
        log.info("UA-SMPC fallback %s (%s): %s", kind, status, message)
        # the violation of the plan driven, from the margins already computed when there are
        violation = None if deepest is None else max(0.0, -self._unsigned(deepest))
        plan = self._make_plan(prob, u, status, False, kind, res, message, violation)
        self._prev_plan = plan
        # the next solve starts from this plan (primal only: the old multipliers are stale)
        self._prev_sol = {"u_world": plan.controls, "warm": None}
        return plan
