"""The UA-SMPC problem written stage by stage for FATROP (same feasible set and cost as ``_nlp``).

FATROP solves optimal control problems by a Riccati recursion over stages: every constraint
involves one stage's variables, or the dynamics linking a stage to the next. Its cost per
iteration grows with the number of stages but with the cube of a stage's size, so the modes are
not stacked side by side in one stage: they are **chained one after another**, and the shared
first control u_0 is carried along the chain as a state. The rate bound and the smoothness
cost couple u_k and u_{k-1}, so the previous control is lifted into the state too (A = a_max
neighbours, N steps, M = Xi modes)::

    stage 0                  state  -                 control  u_0 (2,)
    stage (j, k), k < N      state  (p, q, c) (6,)    control  (u_k^j (2,), S (A,))
    stage (j, N)             state  (p, c) (4,)       control  S (A,)

for j = 0..M-1, k = 1..N, in that order (1 + M N stages). p = x_k^j is the position [m],
q = u_{k-1}^j the previous control [m/s], c = u_0 the carried first control [m/s], S the
keep-out slacks of p against the A neighbours, scaled by rho (S = rho s; only with soft rows).
Dynamics: (j, k) -> (j, k + 1): p + dt u_k, q = u_k, c = c; stage 0 and (j, N) start the next
mode: p = dt c, q = c, c = c (c = u_0 from stage 0). Path constraints of (j, k): the rate rows
u_k - q within [accel_min, accel_max] dt (k < N) and the keep-out rows
``margin + S / rho >= 0`` of p; u_0's rate bound against v0 is folded into its bounds (the
velocity box intersected with v0 + [accel_min, accel_max] dt: the same set). Cost: each stage's
share of the expected tracking, control-tracking and smoothness terms (u_0's in stage 0), plus
the penalty on S: the cost and feasible set of ``_nlp``.

x and g are stage-ordered (per stage: state, then controls; g: the dynamics into the next stage,
then the stage's path rows). The parameter vector has the blocks of ``_nlp`` with ``rows``
ordered (M, A, N, 15) as there.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Optional

import casadi as ca
import numpy as np

from sumo_uasmpc.planning._kernel import NQ, Kernel, load_kernel
from sumo_uasmpc.planning._nlp import blocks, lateral_part_mx, parameter_spec, smooth_part_mx
from sumo_uasmpc.planning.config import UASMPCConfig

__all__ = ["OCPLayout", "BuiltOCP", "build_ocp", "fatrop_options"]


@dataclass(frozen=True)
class OCPLayout:
    """Stage sizes and index maps of the stage-ordered vectors.

    nx, nu, ng: per-stage sizes (1 + M N stages). In x: ``u`` (M, N, 2) of u_k^j (k = 0 is u_0,
    the same index for every mode); ``p`` (M, N, 2) of x_{k+1}^j; ``q`` (M, N-1, 2) of
    q_{k+1}^j = u_k^j; ``c`` (M, N, 2) of the carried u_0 at stage (j, k+1); ``S`` (M, A, N) of
    the slacks (size 0 without). In g: ``rate`` (M, N-1, 2), ``coll`` (M, A, N), ``dyn`` (all
    dynamics rows, in order). ``p_blocks``: the parameter blocks (as ``_nlp.NLPLayout.p``).
    """

    nx: tuple[int, ...]
    nu: tuple[int, ...]
    ng: tuple[int, ...]
    u: np.ndarray
    p: np.ndarray
    q: np.ndarray
    c: np.ndarray
    S: np.ndarray
    rate: np.ndarray
    coll: np.ndarray
    dyn: np.ndarray
    p_blocks: dict
    size_x: int
    size_g: int


@dataclass(frozen=True)
class BuiltOCP:
    """The FATROP instance, its layout, the constant bounds (u_0's rate bound is set per step)
    and the kernel used."""

    solver: ca.Function
    layout: OCPLayout
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    kernel: Optional[Kernel]  # None without neighbour slots
    build_time_s: float


def layout_for(cfg: UASMPCConfig) -> OCPLayout:
    """Stage sizes and index maps of ``cfg`` (see the module docstring)."""
    A, M, N = cfg.a_max, cfg.modes, cfg.horizon.steps
    ns = A if cfg.soft else 0
    nx, nu, ng = [0], [2], [0]
    u, p = np.zeros((M, N, 2), int), np.zeros((M, N, 2), int)
    q, c = np.zeros((M, N - 1, 2), int), np.zeros((M, N, 2), int)
    S, rate, coll = np.zeros((M, A, N), int), np.zeros((M, N - 1, 2), int), np.zeros((M, A, N), int)
    u[:, 0] = [0, 1]
    ix = 2
    for j in range(M):
        for k in range(1, N + 1):
            last = k == N
            p[j, k - 1] = ix + np.arange(2)
            if not last:
                q[j, k - 1] = ix + 2 + np.arange(2)
            c[j, k - 1] = ix + (2 if last else 4) + np.arange(2)
            nx.append(4 if last else 6)
            ix += nx[-1]
            if not last:
                u[j, k] = ix + np.arange(2)
                ix += 2
            if ns:
                S[j, :, k - 1] = ix + np.arange(ns)
            ix += ns
            nu.append((0 if last else 2) + ns)
            ng.append((0 if last else 2) + A)
    # g, stage by stage: the dynamics into the next stage, then the path rows (rate, keep-out)
    dyn, ig = [], 0
    stages = [(None, 0)] + [(j, k) for j in range(M) for k in range(1, N + 1)]
    for t, (j, k) in enumerate(stages):
        if t + 1 < len(stages):
            dyn += range(ig, ig + nx[t + 1])
            ig += nx[t + 1]
        if j is not None:
            if k < N:
                rate[j, k - 1] = ig + np.arange(2)
                ig += 2
            coll[j, :, k - 1] = ig + np.arange(A)
            ig += A
    return OCPLayout(tuple(nx), tuple(nu), tuple(ng), u, p, q, c, S if ns else np.zeros((M, A, 0), int),
                     rate, coll, np.array(dyn, int), blocks(parameter_spec(cfg)), ix, ig)


def _smooth_part(lay: OCPLayout, cfg: UASMPCConfig) -> tuple[ca.SX, np.ndarray, np.ndarray, ca.SX, list[int], ca.SX, ca.SX]:
    """The cost as weighted squares (residuals r, weights d, modes: cost = sum_i p^{mode_i}
    d_i r_i^2, as ``_nlp._residuals``), the linear rows (dynamics and rate constraints), the g
    rows those go to, and the SX symbols (x, p) all are written in."""
    M, N, dt = cfg.modes, cfg.horizon.steps, cfg.horizon.dt
    Q, R1, R2 = (np.asarray(v, float) for v in (cfg.Q, cfg.R1, cfg.R2))
    blocks = lay.p_blocks
    x = ca.SX.sym("x", lay.size_x)
    P = ca.SX.sym("p", max(s.stop for s, _ in blocks.values()))
    xref = ca.reshape(P[blocks["xref"][0]], 2, N)
    uref = ca.reshape(P[blocks["uref"][0]], 2, N)
    v0 = P[blocks["v0"][0]]

    def at(idx: np.ndarray) -> ca.SX:
        return x[[int(i) for i in np.ravel(idx)]]

    res, weights, modes = [], [], []

    def square(r: ca.SX, d: np.ndarray, j: int) -> None:
        res.append(r)
        weights.append(d)
        modes.extend([j, j])

    u0 = at(lay.u[0, 0])
    for j in range(M):  # the shared u_0 weighs in every mode, as in the NLP of _nlp
        square(u0 - uref[:, 0], R1, j)
        square(u0 - v0, R2, j)
    rows, where = [], []
    dyn = iter(lay.dyn.tolist())

    def start_mode(j: int, carried: ca.SX) -> None:
        """Dynamics into (j, 1): p = dt c, q = c, c = c (the next state's order)."""
        rows.extend([at(lay.p[j, 0]) - dt * carried, at(lay.q[j, 0]) - carried, at(lay.c[j, 0]) - carried])
        where.extend(next(dyn) for _ in range(6))

    start_mode(0, u0)
    for j in range(M):
        for k in range(1, N + 1):
            pk = at(lay.p[j, k - 1])
            square(pk - xref[:, k - 1], Q, j)
            if k < N:
                uk, qk = at(lay.u[j, k]), at(lay.q[j, k - 1])
                square(uk - uref[:, k], R1, j)
                square(uk - qk, R2, j)
                nxt = [at(lay.p[j, k]) - (pk + dt * uk)]
                if k + 1 < N:
                    nxt.append(at(lay.q[j, k]) - uk)
                nxt.append(at(lay.c[j, k]) - at(lay.c[j, k - 1]))
                rows.extend(nxt)
                where.extend(next(dyn) for _ in range(2 * len(nxt)))
                rows.append(uk - qk)
                where.extend(int(i) for i in lay.rate[j, k - 1])
            elif j + 1 < M:
                start_mode(j + 1, at(lay.c[j, k - 1]))
    return ca.vertcat(*res), np.concatenate(weights), np.asarray(modes), ca.vertcat(*rows), where, x, P


def _stage_problem(x: ca.MX, P: ca.MX, lay: OCPLayout, kernel: Kernel, cfg: UASMPCConfig) -> tuple[ca.MX, ca.MX]:
    """Cost and constraint vector (in ``lay`` order) as MX expressions of x and P: the smooth
    part as sparse matrix products, one call of the keep-out kernel, one permutation into stage
    order."""
    A, M, N = cfg.a_max, cfg.modes, cfg.horizon.steps
    residuals, weights, modes, rows_sx, where, xs, ps = _smooth_part(lay, cfg)
    f, lin = smooth_part_mx(residuals, weights, modes, rows_sx, xs, ps, x, P, lay.p_blocks["w"][0])
    if cfg.lateral_weight != 1.0:
        f = f + lateral_part_mx(ca.reshape(x[[int(i) for i in lay.p.ravel()]], 2, M * N), P, lay.p_blocks, cfg)
    parts = [lin]
    if A > 0:
        pos_idx = [int(i) for j in range(M) for _ in range(A) for k in range(N) for i in lay.p[j, k]]
        positions = ca.reshape(x[pos_idx], 2, M * A * N)
        rows = kernel.rows(positions, ca.reshape(P[lay.p_blocks["rows"][0]], NQ, M * A * N)).T
        if cfg.soft:
            slacks = x[[int(i) for i in lay.S.ravel()]]
            rows = rows + slacks / cfg.penalty
            f = f + ca.sum1(slacks)  # = rho sum s, with S = rho s
        parts.append(rows)
        where = where + [int(i) for i in lay.coll.ravel()]
    order = np.empty(lay.size_g, int)
    order[np.asarray(where, int)] = np.arange(len(where))
    if len(where) != lay.size_g or len(set(where)) != lay.size_g:
        raise AssertionError("stage layout: every constraint row must be written exactly once")
    return f, ca.vertcat(*parts)[order.tolist()]


def _bounds(lay: OCPLayout, cfg: UASMPCConfig) -> tuple[np.ndarray, ...]:
    """Velocity box on every control (u_0's rate bound is added per step), slacks >= 0,
    rate rows within [accel_min, accel_max] dt, dynamics = 0, keep-out rows >= 0."""
    dt = cfg.horizon.dt
    lbx, ubx = np.full(lay.size_x, -np.inf), np.full(lay.size_x, np.inf)
    lbx[lay.u], ubx[lay.u] = np.asarray(cfg.v_min), np.asarray(cfg.v_max)
    lbx[lay.S] = 0.0
    lbg, ubg = np.zeros(lay.size_g), np.zeros(lay.size_g)
    lbg[lay.rate], ubg[lay.rate] = np.asarray(cfg.accel_min) * dt, np.asarray(cfg.accel_max) * dt
    ubg[lay.coll] = np.inf
    return lbx, ubx, lbg, ubg


def fatrop_options(cfg: UASMPCConfig) -> dict:
    """FATROP options (iteration limit and tolerance of the config, silent)."""
    opts = {"print_level": 0, "max_iter": cfg.max_iter, "tol": cfg.tol, "tol_acceptable": 10 * cfg.tol,
            "acceptable_iter": 5}
    opts.update(dict(cfg.fatrop_extra))
    return opts


def build_ocp(cfg: UASMPCConfig) -> BuiltOCP:
    """Build the stage-wise problem of ``cfg`` and its FATROP instance."""
    t0 = time.perf_counter()
    A, M, N = cfg.a_max, cfg.modes, cfg.horizon.steps
    lay = layout_for(cfg)
    kernel = load_kernel(M * A * N, cfg.evaluator) if A > 0 else None
    x = ca.MX.sym("x", lay.size_x)
    P = ca.MX.sym("p", max(s.stop for s, _ in lay.p_blocks.values()))
    f, G = _stage_problem(x, P, lay, kernel, cfg)
    opts = {
        "structure_detection": "manual", "N": len(lay.nx) - 1, "nx": list(lay.nx), "nu": list(lay.nu),
        "ng": list(lay.ng), "fatrop": fatrop_options(cfg), "print_time": False, "error_on_fail": False,
        "calc_lam_p": False, "expand": kernel is None or not kernel.compiled,
    }
    solver = ca.nlpsol("uasmpc_fatrop", "fatrop", {"x": x, "p": P, "f": f, "g": G}, opts)
    lbx, ubx, lbg, ubg = _bounds(lay, cfg)
    return BuiltOCP(solver, lay, lbx, ubx, lbg, ubg, kernel, time.perf_counter() - t0)
