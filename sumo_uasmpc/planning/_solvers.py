"""The two solver back ends of UA-SMPC (IPOPT on ``_nlp``, FATROP on ``_ocp``).

A back end turns one step's problem data (``StepData``) and initial controls into a solve and
returns the planned controls with a status of the common vocabulary (``status``). Both start
from the given controls (the previous plan shifted, or a simple guess); IPOPT also restarts from
the previous step's multipliers, shifted by one step (FATROP takes no dual start).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Optional

import numpy as np

from sumo_uasmpc.planning._nlp import NLPLayout, build_nlp
from sumo_uasmpc.planning._ocp import build_ocp
from sumo_uasmpc.planning.config import UASMPCConfig
from sumo_uasmpc.planning.status import SignalGuard, fatrop_status, ipopt_status

__all__ = ["StepData", "SolveResult", "IpoptBackend", "FatropBackend", "make_backend"]


@dataclass(frozen=True)
class StepData:
    """One step's problem in the planner frame (what the back ends pack; A = a_max, M = Xi).

    rows: (M, A, N, 13) keep-out row parameters (``_kernel.ROW_PARAMS``); xref: (N, 2)
    reference positions at steps 1..N [m]; uref: (N, 2) reference velocities [m/s]; w: (M,)
    mode weights; v0: (2,) current velocity u_{-1} [m/s]; obs: (A, 2) observed neighbour
    positions [m]; mask: (A,) 1 for a real neighbour; slots: agent id -> slot of this step.
    """

    rows: np.ndarray
    xref: np.ndarray
    uref: np.ndarray
    w: np.ndarray
    v0: np.ndarray
    obs: np.ndarray
    mask: np.ndarray
    slots: dict


@dataclass(frozen=True)
class SolveResult:
    """controls: (M, N, 2) planner frame [m/s], or None when the solver raised; status: the
    common vocabulary ('solved' means converged: the caller checks the keep-out margins);
    message: the solver's own status; iterations; seconds: wall time of the solver call;
    warm: what the next step's warm start needs (back-end specific), or None."""

    controls: Optional[np.ndarray]
    status: str
    message: str
    iterations: int
    seconds: float
    warm: Optional[dict]


def _timed_call(solver, args: dict, stop_on_signal: bool = True):
    """Call a CasADi solver under a ``SignalGuard``; re-raise what a signal handler raised
    (``SolveInterrupted`` for Ctrl-C). Returns (solution or None, error message, seconds)."""
    t0 = time.perf_counter()
    sol, err = None, ""
    with SignalGuard(stop=stop_on_signal) as guard:
        try:
            sol = solver(**args)
        except RuntimeError as exc:  # CasADi raises on evaluation errors (NaN etc.)
            err = str(exc).strip().splitlines()[-1] if str(exc).strip() else "RuntimeError"
        except KeyboardInterrupt as exc:  # should CasADi pass a Ctrl-C through, it is the same interrupt
            guard.raised = guard.raised or exc
    seconds = time.perf_counter() - t0
    guard.reraise()
    return sol, err, seconds


def _pack(blocks: dict, step: StepData) -> np.ndarray:
    """The parameter vector of a step (blocks of ``_nlp.parameter_spec``, plus the observed
    neighbour positions ``o`` of the feedback policy)."""
    pvec = np.zeros(NLPLayout.size(blocks))
    for name, value in (("rows", step.rows), ("xref", step.xref), ("uref", step.uref), ("w", step.w),
                        ("v0", step.v0), ("o", step.obs)):
        if name in blocks:
            NLPLayout.put(pvec, blocks, name, value)
    return pvec


def _shift(a: np.ndarray, axis: int) -> np.ndarray:
    """Drop the first entry along ``axis`` and repeat the last one (a one-step time shift)."""
    a = np.moveaxis(a, axis, 0)
    return np.moveaxis(np.concatenate([a[1:], a[-1:]], axis=0), 0, axis)


def _follow_slots(old: np.ndarray, prev_slots: dict, slots: dict, axis: int) -> np.ndarray:
    """Per-agent arrays (agent slot along ``axis``) moved to the agents' new slots; agents not
    seen in the previous step get zeros."""
    out = np.zeros_like(old)
    src, dst = np.moveaxis(old, axis, 0), np.moveaxis(out, axis, 0)
    for agent, slot in slots.items():
        if agent in prev_slots:
            dst[slot] = src[prev_slots[agent]]
    return out


class IpoptBackend:
    """IPOPT on the NLP of ``_nlp`` (two instances: warm and cold start)."""

    name = "ipopt"

    def __init__(self, cfg: UASMPCConfig) -> None:
        self.cfg = cfg
        self.built = build_nlp(cfg)
        self.layout: NLPLayout = self.built.layout

    @property
    def kernel(self):
        return self.built.kernel

    def pack(self, step: StepData) -> np.ndarray:
        return _pack(self.layout.p, step)

    def primal(self, u: np.ndarray, slacks: Optional[np.ndarray]) -> np.ndarray:
        """Decision vector of controls u (M, N, 2) and scaled slacks (M, A, N) (feedback: h = u, K = 0)."""
        lay, cfg = self.layout, self.cfg
        xs = np.zeros(NLPLayout.size(lay.x))
        NLPLayout.put(xs, lay.x, "u0", u[0, 0])
        NLPLayout.put(xs, lay.x, "U", u[:, 1:])
        NLPLayout.put(xs, lay.x, "X", cfg.horizon.dt * np.cumsum(u, axis=1))
        if "S" in lay.x and slacks is not None:
            NLPLayout.put(xs, lay.x, "S", slacks)
        if "h0" in lay.x:
            NLPLayout.put(xs, lay.x, "h0", u[0, 0])
            NLPLayout.put(xs, lay.x, "H", u[:, 1:])
        return xs

    def controls(self, xs: np.ndarray) -> np.ndarray:
        lay = self.layout
        u0, U = NLPLayout.get(xs, lay.x, "u0"), NLPLayout.get(xs, lay.x, "U")
        return np.concatenate([np.broadcast_to(u0, (U.shape[0], 1, 2)), U], axis=1)

    def _duals(self, prev: dict, step: StepData) -> tuple[np.ndarray, np.ndarray]:
        """The previous multipliers shifted by one step; a neighbour's keep-out multipliers
        follow it to its new slot."""
        lay, M = self.layout, self.cfg.modes
        lam_x = np.zeros(NLPLayout.size(lay.x))
        full = _shift(self.controls(prev["lam_x"]), 1)
        NLPLayout.put(lam_x, lay.x, "u0", full[0, 0])
        NLPLayout.put(lam_x, lay.x, "U", full[:, 1:])
        if "S" in lay.x:
            old = NLPLayout.get(prev["lam_x"], lay.x, "S")
            NLPLayout.put(lam_x, lay.x, "S", _shift(_follow_slots(old, prev["slots"], step.slots, 1), 2))
        lam_g = np.zeros(NLPLayout.size(lay.g))
        old = prev["lam_g"]
        pairs = [("acc0", "accU")] + ([("feq0", "feqU")] if "feq0" in lay.g else [])
        for first, rest in pairs:
            r = NLPLayout.get(old, lay.g, rest)
            f = _shift(np.concatenate([np.broadcast_to(NLPLayout.get(old, lay.g, first), (M, 1, 2)), r], axis=1), 1)
            NLPLayout.put(lam_g, lay.g, first, f[0, 0])
            NLPLayout.put(lam_g, lay.g, rest, f[:, 1:])
        NLPLayout.put(lam_g, lay.g, "dyn", _shift(NLPLayout.get(old, lay.g, "dyn"), 1))
        coll = _follow_slots(NLPLayout.get(old, lay.g, "coll"), prev["slots"], step.slots, 1)
        NLPLayout.put(lam_g, lay.g, "coll", _shift(coll, 2))
        return lam_x, lam_g

    def _bounds(self, step: StepData) -> tuple[np.ndarray, np.ndarray]:
        lbx, ubx = self.built.lbx, self.built.ubx
        if "K0" not in self.layout.x:
            return lbx, ubx
        # gains of padding slots are fixed to 0 (IPOPT removes fixed variables)
        lay, A = self.layout, self.cfg.a_max
        lbx, ubx = lbx.copy(), ubx.copy()
        keep0 = np.broadcast_to(step.mask[:, None, None], (A, 2, 2)).astype(bool)
        keep = np.broadcast_to(step.mask[None, None, :, None, None], lay.x["KK"][1]).astype(bool)
        for name, k in (("K0", keep0), ("KK", keep)):
            lo, hi = NLPLayout.get(lbx, lay.x, name).copy(), NLPLayout.get(ubx, lay.x, name).copy()
            lo[~k], hi[~k] = 0.0, 0.0
            NLPLayout.put(lbx, lay.x, name, lo)
            NLPLayout.put(ubx, lay.x, name, hi)
        return lbx, ubx

    def solve(self, step: StepData, u: np.ndarray, slacks: Optional[np.ndarray], prev: Optional[dict]) -> SolveResult:
        """Solve from controls ``u`` (M, N, 2) and ``slacks`` (M, A, N); warm (with ``prev``'s
        shifted multipliers) when ``prev`` holds them, else cold. ``prev['violated']`` (the
        previous step returned a least-violation plan) selects the restart instance."""
        built = self.built
        lbx, ubx = self._bounds(step)
        args = dict(x0=self.primal(u, slacks), p=self.pack(step), lbx=lbx, ubx=ubx, lbg=built.lbg, ubg=built.ubg)
        solver = built.cold_solver
        if prev is not None and prev.get("lam_x") is not None:
            args["lam_x0"], args["lam_g0"] = self._duals(prev, step)
            solver = built.restart_solver if prev.get("violated") else built.solver
        sol, err, seconds = _timed_call(solver, args)
        if sol is None:
            return SolveResult(None, "numerical_error", err, -1, seconds, None)
        stats = solver.stats()
        raw = str(stats.get("return_status", "unknown"))
        xs = np.asarray(sol["x"]).ravel()
        warm = {"lam_x": np.asarray(sol["lam_x"]).ravel(), "lam_g": np.asarray(sol["lam_g"]).ravel(),
                "slots": dict(step.slots)}
        return SolveResult(self.controls(xs), ipopt_status(raw), raw, int(stats.get("iter_count", -1)), seconds, warm)

    def keepout_multipliers(self, lam_g: np.ndarray) -> np.ndarray:
        """(M, A, N) multipliers of the keep-out rows (>= 0) from an IPOPT ``lam_g``."""
        return -NLPLayout.get(lam_g, self.layout.g, "coll")


class FatropBackend:
    """FATROP on the stage-wise problem of ``_ocp`` (primal warm starts only)."""

    name = "fatrop"

    def __init__(self, cfg: UASMPCConfig) -> None:
        self.cfg = cfg
        self.built = build_ocp(cfg)
        self.layout = self.built.layout

    @property
    def kernel(self):
        return self.built.kernel

    def pack(self, step: StepData) -> np.ndarray:
        return _pack(self.layout.p_blocks, step)

    def primal(self, u: np.ndarray, slacks: Optional[np.ndarray]) -> np.ndarray:
        """Stage-ordered decision vector of controls u (M, N, 2) (u_0 = u[0, 0]) and scaled slacks (M, A, N)."""
        lay = self.layout
        xs = np.zeros(lay.size_x)
        u = u.copy()
        u[:, 0] = u[0, 0]
        xs[lay.u] = u
        xs[lay.p] = self.cfg.horizon.dt * np.cumsum(u, axis=1)
        xs[lay.q] = u[:, :-1]
        xs[lay.c] = u[0, 0]
        if slacks is not None and lay.S.size:
            xs[lay.S] = slacks
        return xs

    def controls(self, xs: np.ndarray) -> np.ndarray:
        return xs[self.layout.u]

    def solve(self, step: StepData, u: np.ndarray, slacks: Optional[np.ndarray], prev: Optional[dict]) -> SolveResult:
        cfg, built, lay = self.cfg, self.built, self.layout
        dt = cfg.horizon.dt
        lbx, ubx = built.lbx.copy(), built.ubx.copy()
        # u_0's rate bound against v0, folded into its velocity box (the same feasible set)
        lbx[lay.u[0, 0]] = np.maximum(cfg.v_min, step.v0 + np.asarray(cfg.accel_min) * dt)
        ubx[lay.u[0, 0]] = np.minimum(cfg.v_max, step.v0 + np.asarray(cfg.accel_max) * dt)
        x0 = np.clip(self.primal(u, slacks), lbx, ubx)
        args = dict(x0=x0, p=self.pack(step), lbx=lbx, ubx=ubx, lbg=built.lbg, ubg=built.ubg)
        sol, err, seconds = _timed_call(built.solver, args, stop_on_signal=False)
        if sol is None:
            return SolveResult(None, "numerical_error", err, -1, seconds, None)
        stats = built.solver.stats()
        flag = int(stats.get("fatrop", {}).get("return_flag", -1)) if stats.get("return_status") != -1 else -1
        status, name = fatrop_status(flag)
        xs = np.asarray(sol["x"]).ravel()
        return SolveResult(self.controls(xs), status, f"fatrop: {name}", int(stats.get("iter_count", -1)), seconds,
                           {"lam_x": None, "slots": dict(step.slots)})


def make_backend(cfg: UASMPCConfig):
    """The back end of ``cfg.solver``."""
    return FatropBackend(cfg) if cfg.solver == "fatrop" else IpoptBackend(cfg)
