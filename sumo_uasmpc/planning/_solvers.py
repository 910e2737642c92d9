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

    rows: (M, A, N, 15) keep-out row parameters (``_kernel.ROW_PARAMS``); xref: (N, 2)
    reference positions at steps 1..N [m]; uref: (N, 2) reference velocities [m/s]; w: (M,)
    mode weights; v0: (2,) current velocity u_{-1} [m/s]; obs: (A, 2) observed neighbour
    positions [m]; mask: (A,) 1 for a real neighbour; slots: agent id -> slot of this step;
    nref: (N, 2) unit normals of the reference at steps 1..N (the lateral weight's direction).
    """

    rows: np.ndarray
    xref: np.ndarray
    uref: np.ndarray
    w: np.ndarray
    v0: np.ndarray
    obs: np.ndarray
    mask: np.ndarray
    slots: dict
    nref: np.ndarray


@dataclass(frozen=True)
class SolveResult:
    """controls: (M, N, 2) planner frame [m/s], or None when the solver raised; status: the
    common vocabulary ('solved' means converged: the caller checks the keep-out margins);
    message: the solver's own status; iterations; seconds: wall time of the solver call;
    warm: what the next step's warm start needs (back-end specific), or None; margins: the
    signed keep-out margins (M, A, N) [-] of the solution as the solver evaluated its rows
    (the keep-out constraint values less the slacks; padding rows 1), or None."""

    controls: Optional[np.ndarray]
    status: str
    message: str
    iterations: int
    seconds: float
    warm: Optional[dict]
    margins: Optional[np.ndarray] = None


def _margins(g: np.ndarray, slacks: Optional[np.ndarray], cfg: UASMPCConfig) -> np.ndarray:
    """Signed keep-out margins (M, A, N) from the keep-out constraint values g (M, A, N) at a
    solution (``margin + S / rho`` with soft rows) and the scaled slacks S (M, A, N)."""
    return g - slacks / cfg.penalty if slacks is not None and slacks.size else g


def _timed_call(solve, stop_on_signal: bool = True):
    """Run ``solve()`` (a CasADi solver call) under a ``SignalGuard``; re-raise what a signal
    handler raised (``SolveInterrupted`` for Ctrl-C). Returns (its result or None, error
    message, seconds)."""
    t0 = time.perf_counter()
    sol, err = None, ""
    with SignalGuard(stop=stop_on_signal) as guard:
        try:
            sol = solve()
        except RuntimeError as exc:  # CasADi raises on evaluation errors (NaN etc.)
            err = str(exc).strip().splitlines()[-1] if str(exc).strip() else "RuntimeError"
        except KeyboardInterrupt as exc:  # should CasADi pass a Ctrl-C through, it is the same interrupt
            guard.raised = guard.raised or exc
    seconds = time.perf_counter() - t0
    guard.reraise()
    return sol, err, seconds


class _Bound:
    """A CasADi solver bound to numpy arrays through its zero-copy ``Function.buffer``.

    A plain call converts every numpy argument into a DM and every result back (about 7,000
    numbers a step at A = 8, Xi = 3, N = 10 for FATROP; measured 0.2-0.25 ms of CPU per solve);
    the buffer reads and writes these arrays in place. Used for FATROP, which finishes its solve
    on a signal; IPOPT, which stops inside it, keeps plain calls (see ``IpoptBackend.solve``).
    ``constant``: arguments written once (the constant constraint bounds); an argument a call
    leaves out gets the solver's own default, as in a plain call. ``outputs``: the results
    kept (copied out after each solve)."""

    def __init__(self, solver, outputs: tuple[str, ...], constant: Optional[dict] = None) -> None:
        self.solver = solver
        self._buf, self._run = solver.buffer()
        names = solver.name_in()
        self._inputs = {name: np.zeros(solver.size1_in(i)) for i, name in enumerate(names)}
        self._defaults = {name: float(solver.default_in(i)) for i, name in enumerate(names)}
        self._outputs = {name: np.zeros(solver.size1_out(i)) for i, name in enumerate(solver.name_out())
                         if name in outputs}
        for i, name in enumerate(names):
            self._buf.set_arg(i, memoryview(self._inputs[name]))
        for i, name in enumerate(solver.name_out()):
            if name in self._outputs:
                self._buf.set_res(i, memoryview(self._outputs[name]))
        self._constant = dict(constant or {})
        for name, value in self._constant.items():
            self._inputs[name][:] = value

    def __call__(self, args: dict) -> dict:
        """Solve with ``args`` (numpy, by input name); copies of the kept outputs."""
        for name, arr in self._inputs.items():
            if name not in self._constant:
                arr[:] = args[name] if name in args else self._defaults[name]
        self._run()
        return {name: value.copy() for name, value in self._outputs.items()}

    def stats(self) -> dict:
        """The solver's statistics of the last solve through this buffer."""
        return self._buf.stats()


def _pack(blocks: dict, step: StepData) -> np.ndarray:
    """The parameter vector of a step (blocks of ``_nlp.parameter_spec``, plus the observed
    neighbour positions ``o`` of the feedback policy)."""
    pvec = np.zeros(NLPLayout.size(blocks))
    for name, value in (("rows", step.rows), ("xref", step.xref), ("uref", step.uref), ("nref", step.nref),
                        ("w", step.w), ("v0", step.v0), ("o", step.obs)):
        if name in blocks:
            NLPLayout.put(pvec, blocks, name, value)
    return pvec


class IpoptBackend:
    """IPOPT on the NLP of ``_nlp`` (two instances: warm and cold start)."""

    name = "ipopt"

    def __init__(self, cfg: UASMPCConfig) -> None:
        self.cfg = cfg
        self.built = build_nlp(cfg)
        self.layout: NLPLayout = self.built.layout
        self._maps()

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
        """The previous multipliers shifted by one step (the last repeated); a neighbour's
        keep-out multipliers follow it to its new slot (none for a new neighbour)."""
        (dst_x, src_x), (dst_g, src_g) = self._shift_maps
        lam_x, lam_g = np.zeros(NLPLayout.size(self.layout.x)), np.zeros(NLPLayout.size(self.layout.g))
        lam_x[dst_x] = prev["lam_x"][src_x]
        lam_g[dst_g] = prev["lam_g"][src_g]
        # per-agent blocks: new slot <- old slot of the same agent
        src_slot = np.full(self.cfg.a_max, -1)
        for agent, slot in step.slots.items():
            src_slot[slot] = prev["slots"].get(agent, -1)
        for vec, old, (dst, src) in ((lam_x, prev["lam_x"], self._agent_map_x), (lam_g, prev["lam_g"], self._agent_map_g)):
            if dst is None:
                continue
            keep = src_slot >= 0  # (A,)
            vec[dst[:, keep]] = old[src[:, np.maximum(src_slot, 0)][:, keep]]
        return lam_x, lam_g

    def _maps(self):
        """Index maps of the one-step shift: static (dst, src) pairs for the controls and the
        acc, dyn and policy rows, and per-agent (M, A, N) maps (dst by new slot, src by old slot)
        for the slacks and the keep-out rows."""
        lay, M, A, N = self.layout, self.cfg.modes, self.cfg.a_max, self.cfg.horizon.steps
        kk = np.minimum(np.arange(N) + 1, N - 1)  # step k of the new plan was step k + 1

        def idx(blocks, name):
            sl, shape = blocks[name]
            return sl.start + np.arange(int(np.prod(shape))).reshape(shape)

        def first_rest(blocks, first, rest):
            """u_0 / acc_0 shared, then per mode k = 1..N-1: new (k) <- old (k + 1), last repeated."""
            f, r = idx(blocks, first), idx(blocks, rest)  # (2,), (M, N-1, 2)
            full = np.concatenate([np.broadcast_to(f, (M, 1, 2)), r], axis=1)  # (M, N, 2)
            shifted = full[:, kk]
            return np.concatenate([f, r.ravel()]), np.concatenate([shifted[0, 0], shifted[:, 1:].ravel()])

        dx, sx = first_rest(lay.x, "u0", "U")
        pairs = [first_rest(lay.g, "acc0", "accU")]
        if "feq0" in lay.g:
            pairs.append(first_rest(lay.g, "feq0", "feqU"))
        dyn = idx(lay.g, "dyn")
        pairs.append((dyn.ravel(), dyn[:, kk].ravel()))
        dg, sg = (np.concatenate(parts) for parts in zip(*pairs))
        self._shift_maps = ((dx, sx), (dg, sg))

        def per_agent(blocks, name):
            if name not in blocks or A == 0:
                return None, None
            block = idx(blocks, name)  # (M, A, N)
            dst = np.moveaxis(block, 1, 0).reshape(A, -1).T  # (M N, A): by new slot
            src = np.moveaxis(block[:, :, kk], 1, 0).reshape(A, -1).T  # by old slot, shifted
            return dst, src

        self._agent_map_x = per_agent(lay.x, "S")
        self._agent_map_g = per_agent(lay.g, "coll")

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

    def arguments(self, step: StepData, u: np.ndarray, slacks: Optional[np.ndarray],
                  prev: Optional[dict]) -> tuple:
        """(the IPOPT instance, its numeric arguments) of a solve (see :meth:`solve`)."""
        built = self.built
        lbx, ubx = self._bounds(step)
        args = dict(x0=self.primal(u, slacks), p=self.pack(step), lbx=lbx, ubx=ubx, lbg=built.lbg, ubg=built.ubg)
        solver = built.cold_solver
        if prev is not None and prev.get("lam_x") is not None:
            args["lam_x0"], args["lam_g0"] = self._duals(prev, step)
            solver = built.restart_solver if prev.get("violated") else built.solver
        return solver, args

    def solve(self, step: StepData, u: np.ndarray, slacks: Optional[np.ndarray], prev: Optional[dict]) -> SolveResult:
        """Solve from controls ``u`` (M, N, 2) and ``slacks`` (M, A, N); warm (with ``prev``'s
        shifted multipliers) when ``prev`` holds them, else cold. ``prev['violated']`` (the
        previous step returned a least-violation plan) selects the restart instance."""
        solver, args = self.arguments(step, u, slacks, prev)
        # a plain call, not a zero-copy buffer (``_Bound``): a Ctrl-C that stops IPOPT inside the
        # solve comes out of CasADi's buffer evaluation as a SystemError, not as the interrupt
        sol, err, seconds = _timed_call(lambda: solver(**args))
        if sol is None:
            return SolveResult(None, "numerical_error", err, -1, seconds, None)
        stats = solver.stats()
        raw = str(stats.get("return_status", "unknown"))
        xs, g = sol["x"].full().ravel(), sol["g"].full().ravel()
        warm = {"lam_x": sol["lam_x"].full().ravel(), "lam_g": sol["lam_g"].full().ravel(),
                "slots": dict(step.slots)}
        lay = self.layout
        margins = None
        if "coll" in lay.g:
            margins = _margins(NLPLayout.get(g, lay.g, "coll"), NLPLayout.get(xs, lay.x, "S") if "S" in lay.x else None,
                               self.cfg)
        return SolveResult(self.controls(xs), ipopt_status(raw), raw, int(stats.get("iter_count", -1)), seconds, warm,
                           margins)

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
        self._bound = _Bound(self.built.solver, ("x", "g"), {"lbg": self.built.lbg, "ubg": self.built.ubg})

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

    def arguments(self, step: StepData, u: np.ndarray, slacks: Optional[np.ndarray],
                  prev: Optional[dict] = None) -> tuple:
        """(the solver, its numeric arguments x0, p, lbx, ubx, lbg, ubg) of a solve from controls
        u (M, N, 2) and scaled slacks (M, A, N) (FATROP takes no dual start: ``prev`` unused)."""
        cfg, built, lay = self.cfg, self.built, self.layout
        dt = cfg.horizon.dt
        lbx, ubx = built.lbx.copy(), built.ubx.copy()
        # u_0's rate bound against v0, folded into its velocity box (the same feasible set)
        lbx[lay.u[0, 0]] = np.maximum(cfg.v_min, step.v0 + np.asarray(cfg.accel_min) * dt)
        ubx[lay.u[0, 0]] = np.minimum(cfg.v_max, step.v0 + np.asarray(cfg.accel_max) * dt)
        return built.solver, dict(x0=np.clip(self.primal(u, slacks), lbx, ubx), p=self.pack(step), lbx=lbx,
                                  ubx=ubx, lbg=built.lbg, ubg=built.ubg)

    def solve(self, step: StepData, u: np.ndarray, slacks: Optional[np.ndarray], prev: Optional[dict]) -> SolveResult:
        cfg, lay = self.cfg, self.layout
        _, args = self.arguments(step, u, slacks)
        if not (np.isfinite(args["p"]).all() and np.isfinite(args["x0"]).all()):
            # FATROP does not stop when its evaluations return NaN (it was seen spinning for
            # minutes past max_iter); IPOPT reports an error instead
            return SolveResult(None, "numerical_error", "fatrop: not solved, non-finite problem data", -1, 0.0, None)
        sol, err, seconds = _timed_call(lambda: self._bound(args), stop_on_signal=False)
        if sol is None:
            return SolveResult(None, "numerical_error", err, -1, seconds, None)
        stats = self._bound.stats()
        flag = int(stats.get("fatrop", {}).get("return_flag", -1)) if stats.get("return_status") != -1 else -1
        status, name = fatrop_status(flag)
        xs, g = sol["x"], sol["g"]
        margins = _margins(g[lay.coll], xs[lay.S] if lay.S.size else None, cfg) if lay.coll.size else None
        return SolveResult(self.controls(xs), status, f"fatrop: {name}", int(stats.get("iter_count", -1)), seconds,
                           {"lam_x": None, "slots": dict(step.slots)}, margins)


def make_backend(cfg: UASMPCConfig):
    """The back end of ``cfg.solver``."""
    return FatropBackend(cfg) if cfg.solver == "fatrop" else IpoptBackend(cfg)
