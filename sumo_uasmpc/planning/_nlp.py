"""Construction of the UA-SMPC nonlinear program (CasADi SX -> IPOPT), built once per config.

Everything that changes between steps is a *parameter* of the NLP, so the structure (and the
compiled derivative code) is reused every step. Sizes: A = a_max neighbour slots, M = Xi modes,
N = horizon steps. All quantities are in the planner frame (centred on the current ego
position, x along the ego heading, y to its left), metres and m/s.

Parameter vector (in this order, see ``NLPLayout.p_slices``)::

    mu    (M, A, N, 2)  predicted neighbour means at steps 1..N [m]
    S     (M, A, N, 3)  entries (s11, s12, s22) of (alpha Sigma)^{-1/2} [1/m]
    aux   (M, A, N, 4)  parameter-only terms of the distance (``sd_aux``)
    half  (A, 2)        overlap half-extents (R_1, R_2) [m]
    mask  (A,)          1 for a real neighbour, 0 for a padding slot
    xref  (N, 2)        reference positions at steps 1..N [m]
    uref  (N, 2)        reference velocities at steps 0..N-1 [m/s]
    w     (M,)          mode weights p^j of the expected cost
    v0    (2,)          current ego velocity u_{-1} [m/s]
    o     (A, 2)        observed neighbour positions (used by the feedback policy only) [m]

Decision vector: ``u0`` (2,) shared first control, ``U`` (M, N-1, 2) mode controls for
k = 1..N-1, ``X`` (M, N, 2) positions x_1..x_N (x_0 = 0), and for ``policy='feedback'`` additionally ``h0`` (2,), ``K0`` (A, 2, 2),
``H`` (M, N-1, 2), ``KK`` (M, N-1, A, 2, 2). The feedback policy is *lifted*: the controls stay
variables and ``u = h + sum_i K mu`` enters as linear equality constraints, so the Hessian of
the Lagrangian lives only in the control space (the gains appear only in a constant Jacobian).

Constraint vector: ``acc0`` (2,) = u0 - v0; ``accU`` (M, N-1, 2) = u_k - u_{k-1};
``dyn`` (M, N, 2) = x_{k+1} - x_k - dt u_k (= 0); ``coll`` (M, A, N) the masked signed keep-out margin; for the feedback policy ``feq0`` (2,) and
``feqU`` (M, N-1, 2), the policy equalities.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from sumo_uasmpc.planning.collision import chi2_radius

if TYPE_CHECKING:  # pragma: no cover
    from sumo_uasmpc.planning.uasmpc import UASMPCConfig

_SQRT_EPS = 1e-12  # inside sqrt(.) so that derivatives stay finite at distance 0 (shift < 1e-6 m)


def signed_distance_sx(d: ca.SX, s: ca.SX, half: ca.SX, aux: ca.SX | None = None) -> ca.SX:
    """Signed Euclidean distance from z = S d to the parallelogram B = S R (closed form).

    d: (2,) x - mu [m]; s: (3,) (s11, s12, s22) of the symmetric S = Sigma^{-1/2}; half: (2,)
    (R_1, R_2); aux: optional (4,) parameter-only quantities ``sd_aux(s, half)`` precomputed
    in numpy (saves divisions and square roots in every derivative evaluation).
    Outside B this is the paper's dist_2(z, B): the minimum over the four edges of the
    distance to a segment (a clipped projection; corners are segment ends). Inside B it is
    minus the distance to the boundary (the larger of the two scaled line distances), which
    keeps a non-zero gradient for iterates inside the keep-out region. Same formulas as
    ``collision.signed_keepout_margins``.
    """
    s11, s12, s22 = s[0], s[1], s[2]
    z = ca.vertcat(s11 * d[0] + s12 * d[1], s12 * d[0] + s22 * d[1])
    v1 = ca.vertcat(s11, s12) * half[0]
    v2 = ca.vertcat(s12, s22) * half[1]
    if aux is None:
        det_v = ca.fabs(v1[0] * v2[1] - v1[1] * v2[0])
        aux = ca.vertcat(1 / ca.dot(v1, v1), 1 / ca.dot(v2, v2), det_v / ca.norm_2(v1), det_v / ca.norm_2(v2))
    inv_v1, inv_v2, dv1, dv2 = aux[0], aux[1], aux[2], aux[3]

    def seg2(w, v, inv_vv):
        t = ca.fmin(ca.fmax(ca.dot(w, v) * inv_vv, -1.0), 1.0)
        r = w - t * v
        return ca.dot(r, r)

    d2 = ca.fmin(
        ca.fmin(seg2(z - v1, v2, inv_v2), seg2(z + v1, v2, inv_v2)),
        ca.fmin(seg2(z - v2, v1, inv_v1), seg2(z + v2, v1, inv_v1)),
    )
    outside = ca.sqrt(d2 + _SQRT_EPS)
    # |V^-1 z| via if_else rather than fabs: fabs has a zero derivative at 0, which would make the
    # centre of the rectangle a stationary point of the infeasibility; this breaks the tie
    s1, s2 = d[0] / half[0], d[1] / half[1]
    a1, a2 = ca.if_else(s1 >= 0, s1, -s1), ca.if_else(s2 >= 0, s2, -s2)
    # distance from z to the line s_1 = +-1 is (|s_1| - 1) |det V| / |v_2| (negative inside)
    depth = ca.fmax((a1 - 1.0) * dv2, (a2 - 1.0) * dv1)
    return ca.if_else(ca.fmax(a1, a2) <= 1.0, depth, outside, False)


def sd_aux(s: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Parameter-only quantities of ``signed_distance_sx``: s (..., 3), half (..., 2) ->
    (..., 4) = (1/|v1|^2, 1/|v2|^2, |det V|/|v1|, |det V|/|v2|)."""
    v1 = np.stack([s[..., 0], s[..., 1]], -1) * half[..., 0:1]
    v2 = np.stack([s[..., 1], s[..., 2]], -1) * half[..., 1:2]
    det_v = np.abs(v1[..., 0] * v2[..., 1] - v1[..., 1] * v2[..., 0])
    n1, n2 = np.linalg.norm(v1, axis=-1), np.linalg.norm(v2, axis=-1)
    return np.stack([1 / n1**2, 1 / n2**2, det_v / n1, det_v / n2], -1)


def signed_distance_function() -> ca.Function:
    """``Function('sd', [d(2), s(3), half(2)], [sd])`` of ``signed_distance_sx`` (for tests)."""
    d, s, half = ca.SX.sym("d", 2), ca.SX.sym("s", 3), ca.SX.sym("half", 2)
    return ca.Function("sd", [d, s, half], [signed_distance_sx(d, s, half)])


def _blocks(spec: list[tuple[str, tuple[int, ...]]]) -> dict[str, tuple[slice, tuple[int, ...]]]:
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
        return max(s.stop for s, _ in blocks.values())

    @staticmethod
    def get(vec: np.ndarray, blocks: dict, name: str) -> np.ndarray:
        sl, shape = blocks[name]
        return np.asarray(vec[sl]).reshape(shape)

    @staticmethod
    def put(vec: np.ndarray, blocks: dict, name: str, value) -> None:
        sl, shape = blocks[name]
        vec[sl] = np.broadcast_to(np.asarray(value, float), shape).reshape(-1)


@dataclass
class BuiltNLP:
    """The solvers and their layout, plus the bound vectors that do not change between steps."""

    solver: ca.Function  # warm-start instance
    cold_solver: ca.Function  # the same NLP with IPOPT's default initialisation
    layout: NLPLayout
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    build_time_s: float


def _sym_blocks(vec: ca.SX, blocks: dict) -> dict[str, ca.SX]:
    """Row-major views of an SX vector as lists of SX entries, keyed by block name."""
    return {name: vec[sl] for name, (sl, _shape) in blocks.items()}


def build_nlp(cfg: "UASMPCConfig") -> BuiltNLP:
    """Build the UA-SMPC NLP and its two IPOPT solver instances (warm / cold start) for ``cfg``
    (one-off: 0.8 s at A = 8, Xi = 3, N = 10; 6 s at A = 16, Xi = 5, N = 20)."""
    import time

    t0 = time.perf_counter()
    A, M, N, dt = cfg.a_max, cfg.modes, cfg.horizon.steps, cfg.horizon.dt
    feedback = cfg.policy == "feedback"
    pb = _blocks(
        [
            ("mu", (M, A, N, 2)),
            ("S", (M, A, N, 3)),
            ("aux", (M, A, N, 4)),
            ("half", (A, 2)),
            ("mask", (A,)),
            ("xref", (N, 2)),
            ("uref", (N, 2)),
            ("w", (M,)),
            ("v0", (2,)),
            ("o", (A, 2)),
        ]
    )
    xspec = [("u0", (2,)), ("U", (M, N - 1, 2)), ("X", (M, N, 2))]
    if feedback:
        xspec += [("h0", (2,)), ("K0", (A, 2, 2)), ("H", (M, N - 1, 2)), ("KK", (M, N - 1, A, 2, 2))]
    xb = _blocks(xspec)
    gspec = [("acc0", (2,)), ("accU", (M, N - 1, 2)), ("dyn", (M, N, 2)), ("coll", (M, A, N))]
    if feedback:
        gspec += [("feq0", (2,)), ("feqU", (M, N - 1, 2))]
    gb = _blocks(gspec)

    P = ca.SX.sym("p", NLPLayout.size(pb))
    X = ca.SX.sym("x", NLPLayout.size(xb))
    p = _sym_blocks(P, pb)
    x = _sym_blocks(X, xb)

    def at(block: ca.SX, shape: tuple[int, ...], *idx: int) -> ca.SX:
        """Entry/row of a row-major block: trailing dimension returned as a column vector."""
        flat = int(np.ravel_multi_index(idx + (0,), shape))
        return block[flat : flat + shape[-1]]

    u0 = x["u0"]
    Q, R1, R2 = (ca.DM(np.asarray(v, float)) for v in (cfg.Q, cfg.R1, cfg.R2))
    v0 = p["v0"]
    radius = chi2_radius(cfg.p)

    # controls u[j][k] and positions pos[j][k] (= x_{k+1}). The positions are decision variables
    # tied by the dynamics rows (rather than substituted): each keep-out row then depends on one
    # 2-D position, so its Jacobian row has 2 entries and the Hessian is block-diagonal.
    u = [[u0] + [at(x["U"], (M, N - 1, 2), j, k - 1) for k in range(1, N)] for j in range(M)]
    pos = [[at(x["X"], (M, N, 2), j, k) for k in range(N)] for j in range(M)]

    tracking = control = smooth = 0
    for j in range(M):
        tj = cj = sj = 0
        prev = v0
        for k in range(N):
            dx = pos[j][k] - at(p["xref"], (N, 2), k)
            du = u[j][k] - at(p["uref"], (N, 2), k)
            dd = u[j][k] - prev
            tj += ca.dot(Q * dx, dx)
            cj += ca.dot(R1 * du, du)
            sj += ca.dot(R2 * dd, dd)
            prev = u[j][k]
        tracking += p["w"][j] * tj
        control += p["w"][j] * cj
        smooth += p["w"][j] * sj
    f = tracking + control + smooth

    g = {"acc0": u0 - v0}
    g["accU"] = ca.vertcat(*[u[j][k] - u[j][k - 1] for j in range(M) for k in range(1, N)])
    g["dyn"] = ca.vertcat(
        *[pos[j][k] - (pos[j][k - 1] if k else 0) - dt * u[j][k] for j in range(M) for k in range(N)]
    )
    coll = []
    for j in range(M):
        for i in range(A):
            half = at(p["half"], (A, 2), i)
            mask = p["mask"][i]
            for k in range(N):
                d = pos[j][k] - at(p["mu"], (M, A, N, 2), j, i, k)
                sd = signed_distance_sx(
                    d, at(p["S"], (M, A, N, 3), j, i, k), half, at(p["aux"], (M, A, N, 4), j, i, k)
                )
                # padding slots: a constant 1 >= 0 (a strictly feasible, gradient-free row)
                coll.append(mask * (sd - radius) + (1 - mask))
    g["coll"] = ca.vertcat(*coll)
    if feedback:
        fb0 = x["h0"]
        for i in range(A):
            k0, k1 = at(x["K0"], (A, 2, 2), i, 0), at(x["K0"], (A, 2, 2), i, 1)
            oi = at(p["o"], (A, 2), i)
            fb0 = fb0 + ca.vertcat(ca.dot(k0, oi), ca.dot(k1, oi))
        g["feq0"] = u0 - fb0
        rows = []
        for j in range(M):
            for k in range(1, N):
                fb = at(x["H"], (M, N - 1, 2), j, k - 1)
                for i in range(A):
                    r0 = at(x["KK"], (M, N - 1, A, 2, 2), j, k - 1, i, 0)
                    r1 = at(x["KK"], (M, N - 1, A, 2, 2), j, k - 1, i, 1)
                    mu = at(p["mu"], (M, A, N, 2), j, i, k)
                    fb = fb + ca.vertcat(ca.dot(r0, mu), ca.dot(r1, mu))
                rows.append(u[j][k] - fb)
        g["feqU"] = ca.vertcat(*rows)
    G = ca.vertcat(*[g[name] for name, _ in gspec])

    # bounds: velocities on the controls, per-step velocity change on acc rows
    nx, ng = NLPLayout.size(xb), NLPLayout.size(gb)
    lbx, ubx = np.full(nx, -np.inf), np.full(nx, np.inf)
    vmin, vmax = np.asarray(cfg.v_min, float), np.asarray(cfg.v_max, float)
    for name in ("u0", "U"):
        NLPLayout.put(lbx, xb, name, vmin)
        NLPLayout.put(ubx, xb, name, vmax)
    lbg, ubg = np.zeros(ng), np.zeros(ng)
    dmin, dmax = np.asarray(cfg.accel_min, float) * dt, np.asarray(cfg.accel_max, float) * dt
    for name in ("acc0", "accU"):
        NLPLayout.put(lbg, gb, name, dmin)
        NLPLayout.put(ubg, gb, name, dmax)
    NLPLayout.put(lbg, gb, "coll", 0.0)
    NLPLayout.put(ubg, gb, "coll", np.inf)

    def ipopt_options(warm: bool) -> dict:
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
            "mu_strategy": cfg.mu_strategy,
        }
        if warm:  # start from the given multipliers with a small barrier parameter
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

    def solver(name: str, warm: bool) -> ca.Function:
        opts: dict = {"ipopt": ipopt_options(warm), "print_time": False, "expand": True, "error_on_fail": False}
        if cfg.jit:
            opts.update({"jit": True, "compiler": "shell", "jit_options": {"flags": ["-O1"], "verbose": False}})
        return ca.nlpsol(name, "ipopt", {"x": X, "p": P, "f": f, "g": G}, opts)

    # IPOPT options are fixed per solver instance, hence two instances of the same NLP: one for
    # warm starts (primal + dual), one for cold starts.
    warm_solver, cold_solver = solver("uasmpc_warm", True), solver("uasmpc_cold", False)
    return BuiltNLP(
        solver=warm_solver,
        cold_solver=cold_solver,
        layout=NLPLayout(p=pb, x=xb, g=gb),
        lbx=lbx,
        ubx=ubx,
        lbg=lbg,
        ubg=ubg,
        build_time_s=time.perf_counter() - t0,
    )
