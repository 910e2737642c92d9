"""The keep-out kernel: two-edge distance against the four-edge closed form, compiled against
interpreted evaluation (values and derivatives), and the on-disk cache (fresh process, corrupt
file, no compiler)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from sumo_uasmpc.planning._kernel import (
    NQ,
    batched_functions,
    keepout_row_sx,
    keepout_rows_np,
    load_kernel,
    row_function,
    row_params,
)
from sumo_uasmpc.planning.collision import (
    chi2_radius,
    in_collision,
    inv_sqrt_2x2,
    keepout_margins,
    signed_keepout_margins,
)

ROOT = Path(__file__).resolve().parents[1]


def random_rows(rng: np.random.Generator, n: int, kind: str):
    """n random (x, mu, cov, half) with very anisotropic rotated covariances; ``kind`` places x
    far, near, inside, on an edge of, or just outside a corner of the overlap rectangle."""
    th = rng.uniform(0, np.pi, n)
    lam1 = 10 ** rng.uniform(-2, 1, n)
    lam2 = lam1 / 10 ** rng.uniform(0, 4, n)
    c, s = np.cos(th), np.sin(th)
    cov = np.empty((n, 2, 2))
    cov[:, 0, 0] = c * c * lam1 + s * s * lam2
    cov[:, 1, 1] = s * s * lam1 + c * c * lam2
    cov[:, 0, 1] = cov[:, 1, 0] = c * s * (lam1 - lam2)
    half = rng.uniform(0.3, 5.0, (n, 2))
    mu = rng.normal(0, 3, (n, 2))
    if kind == "far":
        x = mu + rng.normal(0, 10, (n, 2))
    elif kind == "near":
        x = mu + half * rng.uniform(-1.5, 1.5, (n, 2))
    elif kind == "inside":
        x = mu + half * rng.uniform(-1, 1, (n, 2))
    elif kind == "edge":
        r = rng.uniform(-1, 1, (n, 2))
        r[np.arange(n), rng.integers(0, 2, n)] = rng.choice([-1.0, 1.0], n)
        x = mu + half * r
    else:  # corner
        x = mu + half * rng.choice([-1.0, 1.0], (n, 2)) * (1 + 10 ** rng.uniform(-6, -1, (n, 2)))
    return x, mu, cov, half


def params_of(mu, cov, half, p=0.95, mask=1.0):
    sm = inv_sqrt_2x2(cov)
    s3 = np.stack([sm[..., 0, 0], sm[..., 0, 1], sm[..., 1, 1]], -1)
    return row_params(mu, s3, half, np.broadcast_to(mask, mu.shape[:-1]), chi2_radius(p))


def four_edge_distance(x, mu, cov, half):
    """min over the four edges of the parallelogram of the distance to a segment, numpy (the
    paper's construction, written out independently of ``collision``)."""
    sm = inv_sqrt_2x2(cov)
    z = np.einsum("nab,nb->na", sm, x - mu)
    v1, v2 = sm[:, :, 0] * half[:, :1], sm[:, :, 1] * half[:, 1:]

    def seg(w, v):
        t = np.clip(np.sum(w * v, -1) / np.sum(v * v, -1), -1, 1)
        return np.linalg.norm(w - t[:, None] * v, axis=-1)

    return np.minimum.reduce([seg(z - v1, v2), seg(z + v1, v2), seg(z - v2, v1), seg(z + v2, v1)])


@pytest.mark.parametrize("kind", ["far", "near", "corner"])
def test_two_edges_are_the_nearest_outside(kind):
    """Outside the rectangle, the two edges s_1 = sign(s_1) and s_2 = sign(s_2) (s = V^-1 z)
    hold the nearest point: their minimum is the four-edge distance."""
    rng = np.random.default_rng(abs(hash(kind)) % 2**32)
    x, mu, cov, half = random_rows(rng, 5000, kind)
    outside = ~in_collision(x, mu, half)
    assert outside.sum() > 1000
    sm = inv_sqrt_2x2(cov)
    z = np.einsum("nab,nb->na", sm, x - mu)
    v1, v2 = sm[:, :, 0] * half[:, :1], sm[:, :, 1] * half[:, 1:]
    s = (x - mu) / half
    g1, g2 = np.where(s[:, :1] >= 0, 1.0, -1.0), np.where(s[:, 1:] >= 0, 1.0, -1.0)

    def seg(w, v):
        t = np.clip(np.sum(w * v, -1) / np.sum(v * v, -1), -1, 1)
        return np.linalg.norm(w - t[:, None] * v, axis=-1)

    two = np.minimum(seg(z - g1 * v1, v2), seg(z - g2 * v2, v1))
    four = four_edge_distance(x, mu, cov, half)
    scale = np.maximum(1.0, four)
    assert np.max(np.abs(two - four)[outside] / scale[outside]) < 1e-12
    # and the opposite edges are never strictly nearer
    far_pair = np.minimum(seg(z + g1 * v1, v2), seg(z + g2 * v2, v1))
    assert np.all(far_pair[outside] >= two[outside] - 1e-12 * scale[outside])


@pytest.mark.parametrize("kind", ["far", "near", "inside", "edge", "corner"])
def test_kernel_equals_four_edge_closed_form(kind):
    """The numpy twin and the CasADi row (the NLP's) against ``collision``'s closed form."""
    rng = np.random.default_rng(7 + len(kind))
    n = 3000
    x, mu, cov, half = random_rows(rng, n, kind)
    q = params_of(mu, cov, half)
    ref = keepout_margins(x, mu, cov, half, 0.95)
    sref = signed_keepout_margins(x, mu, cov, half, 0.95)
    tol = 1e-9 * np.maximum(1.0, np.abs(sref))
    assert np.all(np.abs(keepout_rows_np(x, q) - ref) <= tol)
    assert np.all(np.abs(keepout_rows_np(x, q, signed=True) - sref) <= tol)
    sx = np.asarray(row_function().map(n)(x.T, q.T)).ravel()
    # the NLP row has 1e-12 under its square root: at most 1e-6 off where the distance is 0
    assert np.all(np.abs(sx - sref) <= 1e-6 + tol)
    assert np.all((sx >= 0) == (ref >= 0))


def test_padding_rows_are_constant_and_masked():
    rng = np.random.default_rng(3)
    x, mu, cov, half = random_rows(rng, 50, "near")
    q = params_of(mu, cov, half, mask=0.0)
    assert np.all(np.isinf(keepout_rows_np(x, q)))
    assert np.allclose(np.asarray(row_function().map(50)(x.T, q.T)), 1.0)


def test_compiled_kernel_matches_interpreted_values_and_derivatives():
    """The C kernel's value, Jacobian and Hessian functions (what IPOPT and FATROP call)
    against CasADi's own derivatives of the interpreted row, including padding rows."""
    kernel = load_kernel(64)
    if not kernel.compiled:
        pytest.skip("no C compiler on this machine")
    rng = np.random.default_rng(11)
    x, mu, cov, half = random_rows(rng, 64, "near")
    mask = (np.arange(64) % 5 != 0).astype(float)
    q = params_of(mu, cov, half, mask=mask)
    X, Q, lam = x.T.copy(), q.T.copy(), rng.normal(size=(1, 64))
    # reference: automatic differentiation of the per-row SX expression, row by row
    xs, qs = ca.SX.sym("x", 2), ca.SX.sym("q", NQ)
    g = keepout_row_sx(xs, qs)
    grad = ca.Function("grad", [xs, qs], [ca.gradient(g, xs)])
    hess = ca.Function("row_hessian", [xs, qs], [ca.hessian(g, xs)[0]])
    value = np.asarray(kernel.rows(X, Q)).ravel()
    jac = np.asarray(ca.DM(kernel.rows.jacobian()(X, Q, 0)[0]).full())
    hl = np.asarray(ca.DM(kernel.rows.reverse(1).jacobian()(X, Q, 0, lam, 0, 0)[0]).full())
    for r in range(64):
        assert value[r] == pytest.approx(float(row_function()(x[r], q[r])), abs=1e-13)
        assert np.allclose(jac[r, 2 * r : 2 * r + 2], np.asarray(grad(x[r], q[r])).ravel(), atol=1e-10)
        assert np.allclose(hl[2 * r : 2 * r + 2, 2 * r : 2 * r + 2], lam[0, r] * np.asarray(hess(x[r], q[r])),
                           rtol=1e-9, atol=1e-9)
    # each row depends on its own position only: the Jacobian is block diagonal
    off = jac.copy()
    for r in range(64):
        off[r, 2 * r : 2 * r + 2] = 0
    assert np.all(off == 0)
    # and the batched reference functions (what the cache check evaluates) agree
    ref = batched_functions(64, "ref")
    assert np.allclose(np.asarray(ref[0](X, Q)).ravel(), value, atol=1e-13)


def _in_fresh_process(code: str, env: dict) -> dict:
    """Run ``code`` (which prints one JSON line last) in a new interpreter from the repository root."""
    full_env = {**os.environ, **env, "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=full_env, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


_PLAN_CODE = """
import json, numpy as np
from sumo_uasmpc.planning.uasmpc import UASMPC, UASMPCConfig
from sumo_uasmpc.types import AgentState, EgoState, GMMPrediction, Horizon, PlannerInput, ReferenceTrajectory
N, DT = 10, 0.3
planner = UASMPC(UASMPCConfig(horizon=Horizon(DT, N), a_max=2, modes=2))
ego = EgoState(np.zeros(2), np.array([10.0, 0.0]), 0.0, 10.0)
car = AgentState("c", np.array([25.0, 0.5]), np.array([3.0, 0.0]), 0.0, 3.0, 4.5, 1.8)
k = np.arange(1, N + 1)
means = np.stack([car.position + DT * k[:, None] * car.velocity, car.position + DT * k[:, None] * np.array([1.0, -0.5])])
pred = GMMPrediction("c", np.array([0.7, 0.3]), means, np.broadcast_to(0.05 * np.eye(2), (2, N, 2, 2)).copy(), DT)
pos = np.stack([10.0 * DT * np.arange(N + 1), np.zeros(N + 1)], 1)
plan = planner.plan(PlannerInput(ego, (car,), (pred,), ReferenceTrajectory(pos, np.diff(pos, axis=0) / DT, DT, 13, 10)))
k = planner.kernel
print(json.dumps({"origin": k.origin, "compiled": k.compiled, "path": str(k.path), "status": plan.status,
                  "u0": plan.control.tolist(), "cost": plan.cost_terms["total"], "iterations": plan.iterations}))
"""


@pytest.fixture(scope="module")
def built_cache(tmp_path_factory):
    """A fresh cache folder in which a first process has compiled the kernel."""
    cache = tmp_path_factory.mktemp("cache")
    first = _in_fresh_process(_PLAN_CODE, {"SUMO_UASMPC_CACHE": str(cache)})
    if not first["compiled"]:
        pytest.skip("no C compiler on this machine")
    return cache, first


def test_fresh_process_loads_the_cached_kernel(built_cache):
    cache, first = built_cache
    assert first["origin"] == "built" and Path(first["path"]).parent == cache / "kernels"
    library = Path(first["path"])
    stamp = library.stat().st_mtime_ns
    second = _in_fresh_process(_PLAN_CODE, {"SUMO_UASMPC_CACHE": str(cache)})
    assert second["origin"] == "cache" and second["path"] == first["path"]
    assert library.stat().st_mtime_ns == stamp  # not rewritten: nothing was compiled
    assert not list((cache / "kernels").glob(".build-*"))
    assert second["u0"] == first["u0"] and second["cost"] == first["cost"]


def test_corrupt_cached_kernel_is_rebuilt(built_cache):
    cache, first = built_cache
    library = Path(first["path"])
    good = library.read_bytes()
    library.write_bytes(good[: len(good) // 2] + b"\0garbage")  # truncated and overwritten
    again = _in_fresh_process(_PLAN_CODE, {"SUMO_UASMPC_CACHE": str(cache)})
    assert again["origin"] == "built"
    assert library.read_bytes() != good[: len(good) // 2] + b"\0garbage"
    assert again["u0"] == first["u0"] and again["cost"] == first["cost"]
    assert _in_fresh_process(_PLAN_CODE, {"SUMO_UASMPC_CACHE": str(cache)})["origin"] == "cache"


def test_without_a_compiler_the_interpreted_evaluator_gives_the_same_plan(built_cache, tmp_path):
    _, first = built_cache
    plain = _in_fresh_process(_PLAN_CODE, {"SUMO_UASMPC_CACHE": str(tmp_path), "CC": "/nonexistent/cc"})
    assert plain["origin"] == "interpreted" and not plain["compiled"]
    assert not (tmp_path / "kernels").exists() or not list((tmp_path / "kernels").glob("*.so"))
    assert plain["status"] == first["status"] == "solved"
    assert np.allclose(plain["u0"], first["u0"], atol=1e-9)
    assert plain["cost"] == pytest.approx(first["cost"], rel=1e-9)
