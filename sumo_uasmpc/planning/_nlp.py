"""The UA-SMPC nonlinear program for IPOPT, built once per config.

Everything that changes between steps is a *parameter*, so the structure (and the derivative
code) is reused every step. Sizes: A = a_max neighbour slots, M = Xi modes, N = horizon steps,
n = M A N keep-out rows. All quantities are in the planner frame (centred on the current ego
position, x along the ego heading, y to its left), metres and m/s.

Parameter vector (blocks stored row-major, see ``NLPLayout``)::

    rows  (M, A, N, 15)  keep-out row parameters (``_kernel.ROW_PARAMS``) of agent i, mode j,
                         step k = 1..N: predicted mean, (alpha Sigma)^{-1/2}, overlap half-extents ...
    xref  (N, 2)         reference positions at steps 1..N [m]
    uref  (N, 2)         reference velocities at steps 0..N-1 [m/s]
    nref  (N, 2)         unit normals of the reference at steps 1..N (lateral weight)
    w     (M,)           mode weights p^j of the expected cost
    v0    (2,)           current ego velocity u_{-1} [m/s]
    o     (A, 2)         observed neighbour positions [m] (policy 'feedback' only)

Decision vector: ``u0`` (2,) shared first control [m/s]; ``U`` (M, N-1, 2) mode controls for
k = 1..N-1; ``X`` (M, N, 2) positions x_1..x_N [m] (x_0 = 0); with slacks (``cfg.soft``) ``S``
(M, A, N) the keep-out slacks scaled by rho (``S = rho s``, >= 0); for ``policy='feedback'``
``h0`` (2,), ``K0`` (A, 2, 2), ``H`` (M, N-1, 2), ``KK`` (M, N-1, A, 2, 2): the policy is lifted
(the controls stay variables and ``u = h + sum_i K mu`` enters as linear equalities), so the
Hessian lives in the control space only.

Constraint vector: ``acc0`` (2,) = u0 - v0; ``accU`` (M, N-1, 2) = u_k - u_{k-1} (both within
[accel_min, accel_max] dt); ``dyn`` (M, N, 2) = x_{k+1} - x_k - dt u_k (= 0); ``coll`` (M, A, N)
the keep-out rows, ``margin + S / rho >= 0``; for the feedback policy ``feq0`` (2,) and
``feqU`` (M, N-1, 2), the policy equalities (= 0).

The keep-out rows are one call of the batched kernel (``_kernel``); the rest of the problem
(linear constraints, quadratic cost) is a small SX function. With the compiled kernel the NLP is
an MX graph of these two calls; with the interpreted one it is expanded to SX.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Optional

import casadi as ca
import numpy as np

from sumo_uasmpc.planning._kernel import NQ, Kernel, load_kernel
from sumo_uasmpc.planning.config import UASMPCConfig

__all__ = ["NLPLayout", "BuiltNLP", "build_nlp", "ipopt_options", "blocks", "parameter_spec"]


def blocks(spec: list[tuple[str, tuple[int, ...]]]) -> dict[str, tuple[slice, tuple[int, ...]]]:
    """``name -> (slice, shape)`` of consecutive row-major blocks of the given shapes."""
    out, i = {}, 0
    for name, shape in spec:
        n = int(np.prod(shape))
        out[name] = (slice(i, i + n), shape)
        i += n
    return out


@dataclass(frozen=True)
class NLPLayout:
    """Where each named block lives in the parameter (p), decision (x) and constraint (g)
    vectors: ``name -> (slice, shape)``; blocks are stored row-major (numpy ``reshape``)."""

    p: dict
    x: dict
    g: dict

    @staticmethod
    def size(blocks: dict) -> int:
        return max((s.stop for s, _ in blocks.values()), default=0)

    @staticmethod
    def get(vec: np.ndarray, blocks: dict, name: str) -> np.ndarray:
        sl, shape = blocks[name]
        return np.asarray(vec[sl]).reshape(shape)

    @staticmethod
    def put(vec: np.ndarray, blocks: dict, name: str, value) -> None:
        sl, shape = blocks[name]
        arr = np.asarray(value, float)
        vec[sl] = (arr if arr.shape == shape else np.broadcast_to(arr, shape)).reshape(-1)


@dataclass(frozen=True)
class BuiltNLP:
    """The IPOPT instances of one NLP (IPOPT's options are fixed per instance): ``solver`` for
    warm starts from a feasible plan, ``restart_solver`` for warm starts from a least-violation
    plan (``mu_strategy_restart``), ``cold_solver`` for cold starts; their layout, the constant
    bounds and the kernel used."""

    solver: ca.Function
    restart_solver: ca.Function
    cold_solver: ca.Function
    layout: NLPLayout
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    kernel: Optional[Kernel]  # None without neighbour slots
    build_time_s: float


def parameter_spec(cfg: UASMPCConfig) -> list[tuple[str, tuple[int, ...]]]:
    """The parameter blocks both formulations share (see the module docstring)."""
    A, M, N = cfg.a_max, cfg.modes, cfg.horizon.steps
    return [("rows", (M, A, N, NQ)), ("xref", (N, 2)), ("uref", (N, 2)), ("nref", (N, 2)), ("w", (M,)), ("v0", (2,))]


def layout_for(cfg: UASMPCConfig) -> NLPLayout:
    """The parameter, decision and constraint blocks of ``cfg`` (see the module docstring)."""
    A, M, N = cfg.a_max, cfg.modes, cfg.horizon.steps
    feedback = cfg.policy == "feedback"
    p = parameter_spec(cfg)
    x = [("u0", (2,)), ("U", (M, N - 1, 2)), ("X", (M, N, 2))]
    g = [("acc0", (2,)), ("accU", (M, N - 1, 2)), ("dyn", (M, N, 2)), ("coll", (M, A, N))]
    if cfg.soft:
        x.append(("S", (M, A, N)))
    if feedback:
        p.append(("o", (A, 2)))
        x += [("h0", (2,)), ("K0", (A, 2, 2)), ("H", (M, N - 1, 2)), ("KK", (M, N - 1, A, 2, 2))]
        g += [("feq0", (2,)), ("feqU", (M, N - 1, 2))]
    return NLPLayout(p=blocks(p), x=blocks(x), g=blocks(g))


def _entry(vec: ca.SX, blocks: dict, name: str, *idx: int) -> ca.SX:
    """Entry / trailing row of a row-major block as a column vector."""
    sl, shape = blocks[name]
    flat = sl.start + int(np.ravel_multi_index(idx + (0,), shape))
    return vec[flat : flat + shape[-1]]


def _controls_and_positions(x: ca.SX, lay: NLPLayout, M: int, N: int) -> tuple[list, list]:
    """u[j][k] (k = 0..N-1, u[j][0] = u0 for every mode) and pos[j][k] = x_{k+1} of mode j."""
    u0 = x[lay.x["u0"][0]]
    u = [[u0] + [_entry(x, lay.x, "U", j, k - 1) for k in range(1, N)] for j in range(M)]
    pos = [[_entry(x, lay.x, "X", j, k) for k in range(N)] for j in range(M)]
    return u, pos


def _residuals(u: list, pos: list, p: ca.SX, lay: NLPLayout, cfg: UASMPCConfig) -> tuple[ca.SX, np.ndarray, np.ndarray]:
    """The expected cost over modes as weighted squares: tracking (Q), control tracking (R1),
    smoothness (R2), with u_{-1} = v0 (the paper's eq. cost_fn, smoothness indexed backwards;
    docs/planner.md). Returns (r, d, mode): residuals r (n,) affine in (x, p), their constant
    weights d (n,) and modes (n,), so that cost = sum_i p^{mode_i} d_i r_i^2."""
    Q, R1, R2 = (np.asarray(v, float) for v in (cfg.Q, cfg.R1, cfg.R2))
    v0 = p[lay.p["v0"][0]]
    res, weights, modes = [], [], []
    for j in range(len(u)):
        prev = v0
        for k in range(len(u[j])):
            for r, d in ((pos[j][k] - _entry(p, lay.p, "xref", k), Q), (u[j][k] - _entry(p, lay.p, "uref", k), R1),
                         (u[j][k] - prev, R2)):
                res.append(r)
                weights.append(d)
                modes += [j, j]
            prev = u[j][k]
    return ca.vertcat(*res), np.concatenate(weights), np.asarray(modes)


def _affine(expr: ca.SX, z: ca.SX) -> tuple[ca.DM, ca.DM]:
    """(L, l0) with ``expr = L z + l0`` for an SX expression affine in z (else ``evalf`` raises:
    symbols would remain in the Jacobian)."""
    return ca.evalf(ca.jacobian(expr, z)), ca.evalf(ca.substitute(expr, z, ca.DM.zeros(z.sparsity())))


def smooth_part_mx(residuals, weights: np.ndarray, modes: np.ndarray, rows: ca.SX, xs: ca.SX, ps: ca.SX,
                   X: ca.MX, P: ca.MX, w_block: slice) -> tuple[ca.MX, ca.MX]:
    """The quadratic cost and the linear rows as sparse matrix expressions of (X, P): cost
    ``sum_i w[mode_i] d_i (L z + l)_i^2`` and rows ``G z + g`` with z = (x, p). CasADi then
    differentiates two sparse products instead of walking an SX graph of ~15,000 instructions
    per Hessian (the Hessian of this part does not even depend on x)."""
    z_sx, z = ca.vertcat(xs, ps), ca.vertcat(X, P)
    L, l0 = _affine(residuals, z_sx)
    r = ca.mtimes(L, z) + l0
    w = P[w_block]
    wd = ca.DM(weights) * ca.vec(w[[int(m) for m in modes]])
    cost = ca.dot(wd, r * r)
    if rows.numel() == 0:
        return cost, ca.MX(0, 1)
    G, g0 = _affine(rows, z_sx)
    return cost, ca.mtimes(G, z) + g0


def lateral_part_mx(positions: ca.MX, P: ca.MX, blocks: dict, cfg: UASMPCConfig) -> ca.MX:
    """The lateral weight's extra cost ``(lambda - 1) Q[1] sum_j w_j sum_k (n_k'(x_k^j -
    xref_k))^2`` as one call of a small SX function; ``positions`` (2, M N) [m], column
    j N + k holding x_{k+1}^j. Bilinear in (x, p) (n_k is a parameter), so it is not part of
    the affine residuals of ``smooth_part_mx``; its Hessian in x is still constant per step."""
    M, N = cfg.modes, cfg.horizon.steps
    x = ca.SX.sym("x", 2, M * N)
    xref, nref, w = ca.SX.sym("xref", 2, N), ca.SX.sym("nref", 2, N), ca.SX.sym("w", M)
    lat = ca.sum1((x - ca.repmat(xref, 1, M)) * ca.repmat(nref, 1, M))  # (1, M N)
    weights = ca.vec(ca.repmat(w.T, N, 1)).T  # w_j at column j N + k
    cost = (cfg.lateral_weight - 1.0) * cfg.Q[1] * ca.dot(weights, lat * lat)
    fn = ca.Function("uasmpc_lateral", [x, xref, nref, w], [cost])
    return fn(positions, ca.reshape(P[blocks["xref"][0]], 2, N), ca.reshape(P[blocks["nref"][0]], 2, N),
              P[blocks["w"][0]])


def _linear_constraints(u: list, pos: list, x: ca.SX, p: ca.SX, lay: NLPLayout, cfg: UASMPCConfig) -> dict:
    """acc0, accU, dyn and (feedback) feq0, feqU as SX column vectors."""
    A, M, N, dt = cfg.a_max, cfg.modes, cfg.horizon.steps, cfg.horizon.dt
    g = {"acc0": u[0][0] - p[lay.p["v0"][0]]}
    g["accU"] = ca.vertcat(*[u[j][k] - u[j][k - 1] for j in range(M) for k in range(1, N)])
    g["dyn"] = ca.vertcat(
        *[pos[j][k] - (pos[j][k - 1] if k else 0) - dt * u[j][k] for j in range(M) for k in range(N)]
    )
    if cfg.policy == "feedback":
        fb0 = x[lay.x["h0"][0]]
        for i in range(A):
            k0, k1 = _entry(x, lay.x, "K0", i, 0), _entry(x, lay.x, "K0", i, 1)
            oi = _entry(p, lay.p, "o", i)
            fb0 = fb0 + ca.vertcat(ca.dot(k0, oi), ca.dot(k1, oi))
        g["feq0"] = u[0][0] - fb0
        rows = []
        for j in range(M):
            for k in range(1, N):
                fb = _entry(x, lay.x, "H", j, k - 1)
                for i in range(A):
                    r0 = _entry(x, lay.x, "KK", j, k - 1, i, 0)
                    r1 = _entry(x, lay.x, "KK", j, k - 1, i, 1)
                    mu = _entry(p, lay.p, "rows", j, i, k)[0:2]
                    fb = fb + ca.vertcat(ca.dot(r0, mu), ca.dot(r1, mu))
                rows.append(u[j][k] - fb)
        g["feqU"] = ca.vertcat(*rows)
    return g


def _keepout_rows(X: ca.MX, P: ca.MX, lay: NLPLayout, kernel: Kernel, cfg: UASMPCConfig) -> ca.MX:
    """(n, 1) keep-out rows in block order (j, i, k): the kernel at x_{k+1}^j for agent i, plus
    the scaled slack S / rho when the rows are soft."""
    A, M, N = cfg.a_max, cfg.modes, cfg.horizon.steps
    n = M * A * N
    positions = ca.reshape(X[lay.x["X"][0]], 2, M * N)  # column j N + k = x_{k+1}^j
    rows = kernel.rows(positions[:, [j * N + k for j in range(M) for _ in range(A) for k in range(N)]],
                       ca.reshape(P[lay.p["rows"][0]], NQ, n)).T
    if cfg.soft:
        rows = rows + X[lay.x["S"][0]] / cfg.penalty
    return rows


def _bounds(lay: NLPLayout, cfg: UASMPCConfig) -> tuple[np.ndarray, ...]:
    """lbx, ubx (velocity box on the controls, slacks >= 0) and lbg, ubg (velocity change per
    step on the acc rows, equalities, keep-out rows >= 0)."""
    dt = cfg.horizon.dt
    nx, ng = NLPLayout.size(lay.x), NLPLayout.size(lay.g)
    lbx, ubx = np.full(nx, -np.inf), np.full(nx, np.inf)
    for name in ("u0", "U"):
        NLPLayout.put(lbx, lay.x, name, cfg.v_min)
        NLPLayout.put(ubx, lay.x, name, cfg.v_max)
    if cfg.soft:
        NLPLayout.put(lbx, lay.x, "S", 0.0)
    lbg, ubg = np.zeros(ng), np.zeros(ng)
    for name in ("acc0", "accU"):
        NLPLayout.put(lbg, lay.g, name, np.asarray(cfg.accel_min) * dt)
        NLPLayout.put(ubg, lay.g, name, np.asarray(cfg.accel_max) * dt)
    NLPLayout.put(ubg, lay.g, "coll", np.inf)
    return lbx, ubx, lbg, ubg


def ipopt_options(cfg: UASMPCConfig, warm: bool, restart: bool = False) -> dict:
    """IPOPT options: MUMPS and NLP scaling off (measured faster on these problems), exact
    Hessian; warm starts begin at the given multipliers with a small barrier parameter.
    ``restart``: the barrier strategy of warm starts from a least-violation plan
    (``cfg.mu_strategy_restart``)."""
    opts = {
        "print_level": 0,
        "sb": "yes",
        "max_iter": cfg.max_iter,
        "max_cpu_time": cfg.max_cpu_time,
        "tol": cfg.tol,
        "acceptable_tol": 10 * cfg.tol,
        "acceptable_iter": 5,
        "linear_solver": "mumps",
        "mumps_permuting_scaling": 0,
        "mumps_scaling": 0,
        "nlp_scaling_method": "none",
        "hessian_approximation": "exact",
        "mu_strategy": cfg.mu_strategy_restart if restart else cfg.mu_strategy,
    }
    if warm:
        opts.update(
            warm_start_init_point="yes",
            warm_start_bound_push=1e-6,
            warm_start_slack_bound_push=1e-6,
            warm_start_mult_bound_push=1e-6,
            mu_init=cfg.mu_init,
        )
    else:  # IPOPT's own initialisation: zero multipliers pushed to 1e-6 would stall it
        opts.update(mu_init=cfg.mu_init_cold)
    opts.update(dict(cfg.ipopt_extra))
    return opts


def build_nlp(cfg: UASMPCConfig) -> BuiltNLP:
    """Build the NLP of ``cfg`` and its three IPOPT instances (warm, restart, cold); loads (or
    compiles) the keep-out kernel. About 0.1 s at A = 8, Xi = 3, N = 10 with a cached kernel."""
    t0 = time.perf_counter()
    A, M, N = cfg.a_max, cfg.modes, cfg.horizon.steps
    lay = layout_for(cfg)
    kernel = load_kernel(M * A * N, cfg.evaluator) if A > 0 else None

    xs, ps = ca.SX.sym("x", NLPLayout.size(lay.x)), ca.SX.sym("p", NLPLayout.size(lay.p))
    u, pos = _controls_and_positions(xs, lay, M, N)
    lin = _linear_constraints(u, pos, xs, ps, lay, cfg)
    X, P = ca.MX.sym("x", xs.numel()), ca.MX.sym("p", ps.numel())
    residuals, weights, modes = _residuals(u, pos, ps, lay, cfg)
    # the feedback policy's rows u = h + K mu are bilinear in (x, p): those stay an SX function
    affine = {name: expr for name, expr in lin.items() if not name.startswith("feq")}
    f, lin_mx = smooth_part_mx(residuals, weights, modes, ca.vertcat(*affine.values()), xs, ps, X, P, lay.p["w"][0])
    g, offset = {}, 0
    for name, expr in affine.items():
        g[name] = lin_mx[offset : offset + expr.numel()]
        offset += expr.numel()
    if len(affine) < len(lin):
        policy = {name: expr for name, expr in lin.items() if name not in affine}
        outputs = ca.Function("uasmpc_policy_rows", [xs, ps], list(policy.values()))(X, P)
        g.update(zip(policy, outputs if isinstance(outputs, (list, tuple)) else [outputs]))
    if cfg.lateral_weight != 1.0:
        f = f + lateral_part_mx(ca.reshape(X[lay.x["X"][0]], 2, M * N), P, lay.p, cfg)
    if A > 0:
        g["coll"] = _keepout_rows(X, P, lay, kernel, cfg)
        if cfg.soft:
            f = f + ca.sum1(X[lay.x["S"][0]])  # = rho sum s, with S = rho s
    else:
        g["coll"] = ca.MX(0, 1)
    G = ca.vertcat(*[g[name] for name in lay.g])
    lbx, ubx, lbg, ubg = _bounds(lay, cfg)

    expand = kernel is None or not kernel.compiled
    nlp = {"x": X, "p": P, "f": f, "g": G}

    def instance(name: str, warm: bool, restart: bool) -> ca.Function:
        opts = {"ipopt": ipopt_options(cfg, warm, restart), "print_time": False, "expand": expand,
                "error_on_fail": False, "calc_lam_p": False}
        return ca.nlpsol(name, "ipopt", nlp, opts)

    warm = instance("uasmpc_warm", True, False)
    restart = instance("uasmpc_restart", True, True)
    cold = instance("uasmpc_cold", False, False)
    return BuiltNLP(warm, restart, cold, lay, lbx, ubx, lbg, ubg, kernel, time.perf_counter() - t0)
