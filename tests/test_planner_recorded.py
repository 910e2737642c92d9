"""Planner problems recorded from real closed-loop episodes (tests/data/closed_loop_problems.npz,
written by tests/data/make_closed_loop_problems.py with the planner of the commit that added it):
the compiled kernel reproduces that planner's solutions, the evaluators agree, IPOPT and FATROP
agree, and the solver is never rebuilt."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from sumo_uasmpc.planning._nlp import NLPLayout
from sumo_uasmpc.planning.uasmpc import UASMPC, UASMPCConfig
from sumo_uasmpc.types import Horizon

DATA = Path(__file__).parent / "data"
sys.path.insert(0, str(DATA))
from make_closed_loop_problems import chains, unpack  # noqa: E402  (the fixture's own readers)


@pytest.fixture(scope="module")
def data():
    return dict(np.load(DATA / "closed_loop_problems.npz"))


def make(data, **kw) -> UASMPC:
    horizon = Horizon(float(data["ref_info"][0, 0]), data["ref_velocities"].shape[1])
    return UASMPC(UASMPCConfig(horizon=horizon, max_cpu_time=10.0, **kw))


def cold_plans(planner: UASMPC, data, indices=None) -> list:
    out = []
    for i in range(len(data["ego"])) if indices is None else indices:
        planner.reset()
        out.append(planner.plan(unpack(data, i), warm_start=False))
    return out


def test_fixture_covers_feasible_and_infeasible_steps(data):
    sources = {str(s).split(":")[0] for s in data["source"]}
    assert {"constant_velocity", "haicu"} <= {s.split("@")[0] for s in sources}
    assert data["ref_success"].sum() >= 50 and (~data["ref_success"]).sum() >= 20
    assert data["n_agents"].max() == 8


def test_compiled_kernel_reproduces_the_recorded_solutions(data):
    """The paper's hard problem, solved cold with the compiled two-edge kernel, gives the first
    control, cost and iteration count of the planner of the recording (interpreted four-edge SX)
    to 1e-9 on every step it solved within 50 iterations, and on >= 95 % of all it solved (a
    path of 60-90 iterations is sensitive to rounding in the last digit)."""
    # the recording planner's problem and options: hard rows, monotone barrier for cold starts
    planner = make(data, penalty=None, infeasible="fallback", mu_strategy_restart="monotone",
                   lateral_weight=1.0, keepout_frame="current")
    assert planner.kernel.compiled
    plans = cold_plans(planner, data)
    solved = np.flatnonzero(data["ref_success"])
    same = 0
    for i in solved:
        plan = plans[i]
        ok = (plan.status == "solved" and np.max(np.abs(plan.control - data["ref_u0"][i])) < 1e-9
              and plan.cost_terms["total"] == pytest.approx(data["ref_cost"][i], rel=1e-9)
              and plan.iterations == data["ref_iterations"][i])
        same += ok
        if data["ref_iterations"][i] <= 50:
            assert ok, (i, plan.status, plan.control, data["ref_u0"][i])
    assert same >= 0.95 * len(solved)
    assert planner.build_count == 1


def test_interpreted_evaluator_gives_the_same_plans(data):
    """The fallback evaluator (no C compiler) solves the same soft problem to the same plans."""
    subset = list(range(0, len(data["ego"]), 3))
    compiled = cold_plans(make(data), data, subset)
    plain = make(data, evaluator="interpreted")
    assert not plain.kernel.compiled and plain.kernel.origin == "interpreted"
    interpreted = cold_plans(plain, data, subset)
    same = 0
    for a, b in zip(compiled, interpreted):
        if a.status == b.status and np.max(np.abs(a.control - b.control)) < 1e-9:
            same += 1
    assert same >= 0.95 * len(subset)


def test_soft_rows_agree_with_the_hard_problem_where_it_is_feasible(data):
    """With the same solver options (a monotone barrier everywhere, so that both follow the same
    path), wherever the hard problem is solved the soft one gives the same first control on
    >= 90 % of the steps and on every step the hard one solved within 50 iterations (on the long
    paths the soft problem may stop earlier at a local least-violation plan). Where the hard
    problem is infeasible, the soft one still returns a plan instead of a proof, and with the
    default options (adaptive barrier on restarts) it solves at least as many steps and returns
    a plan on >= 90 % of them within 100 iterations, on all within 400."""
    hard = cold_plans(make(data, penalty=None, infeasible="fallback", mu_strategy_restart="monotone"), data)
    soft = cold_plans(make(data, mu_strategy_restart="monotone"), data)
    both = [(h, s) for h, s in zip(hard, soft) if h.status == "solved"]
    assert len(both) >= 55
    agree = 0
    for h, s in both:
        ok = s.status == "solved" and np.max(np.abs(h.control - s.control)) < 1e-3
        agree += ok
        assert ok or h.iterations > 50
    assert agree >= 0.9 * len(both)
    infeasible = [s for h, s in zip(hard, soft) if h.status == "infeasible"]
    assert infeasible and sum(s.status in ("solved", "violation") for s in infeasible) >= 0.8 * len(infeasible)
    default = cold_plans(make(data), data)
    assert sum(p.status == "solved" for p in default) >= len(both)
    # cold starts of infeasible steps are the slowest solves: a few need more than the default
    # 100 iterations to reach their least-violation plan (in closed loop they are warm-started)
    assert sum(p.status in ("solved", "violation") for p in default) >= 0.9 * len(default)
    longer = cold_plans(make(data, max_iter=400), data)
    assert all(p.status in ("solved", "violation") for p in longer)


def test_ipopt_and_fatrop_agree(data):
    """On >= 90 % of the steps both solve, the first control agrees to 1e-3 m/s and the cost to
    1e-4 (relative); where they differ, both plans keep out of every region."""
    ipopt, fatrop = make(data), make(data, solver="fatrop")
    pi, pf = cold_plans(ipopt, data), cold_plans(fatrop, data)
    both = [(a, b) for a, b in zip(pi, pf) if a.status == b.status == "solved"]
    assert len(both) >= 55
    agree = 0
    for a, b in both:
        same = (np.max(np.abs(a.control - b.control)) < 1e-3
                and abs(a.cost_terms["total"] - b.cost_terms["total"]) <= 1e-4 * max(1.0, abs(a.cost_terms["total"])))
        agree += same
        if not same:
            assert a.violation <= ipopt.config.violation_tol and b.violation <= fatrop.config.violation_tol
    assert agree >= 0.9 * len(both)
    # and they classify steps alike: a violation for one is rarely a solved step for the other
    mixed = sum({a.status, b.status} == {"solved", "violation"} for a, b in zip(pi, pf))
    assert mixed <= 0.05 * len(pi)


@pytest.mark.parametrize("solver", ["ipopt", "fatrop"])
def test_warm_started_episodes_never_rebuild(data, solver):
    """The recorded episodes replayed in order: one build, warm starts that cut iterations."""
    planner, cold_planner = make(data, solver=solver), make(data, solver=solver)
    episodes: dict[str, list[tuple[int, int]]] = {}
    for i, src in enumerate(data["source"]):
        name, step = str(src).split(":")
        episodes.setdefault(name, []).append((int(step), i))
    warm = cold = 0
    for items in episodes.values():
        planner.reset()
        window = sorted(items)[:20]  # the consecutive steps of the episode
        for step, i in window:
            plan = planner.plan(unpack(data, i))
            if plan.status == "solved":
                warm += plan.iterations
                cold_planner.reset()
                cold += cold_planner.plan(unpack(data, i), warm_start=False).iterations
    assert planner.build_count == 1 and cold_planner.build_count == 1
    assert warm < cold


@pytest.mark.parametrize("solver", ["ipopt", "fatrop"])
def test_the_solvers_keepout_margins_are_the_plans_own(data, solver):
    """The violation check reads the solver's keep-out row values at its solution (constraint
    value less the slack): on the recorded problems, violated ones included, they equal the
    numpy margins of the returned controls (``keepout_rows_np``) to 1e-6 m on every real row,
    and the plan's ``violation`` is the worst of them."""
    planner = make(data, solver=solver)
    backend, checked, violated = planner._backend, 0, 0
    for i in range(0, len(data["ego"]), 3):
        planner.reset()
        inp = unpack(data, i)
        prob = planner._problem(inp)
        u0, prev, margins = planner._initial_controls(prob, False)
        slacks = planner.config.penalty * np.maximum(0.0, -margins)
        res = backend.solve(prob.step, u0, slacks, prev)
        if res.controls is None or res.status != "solved":
            continue
        real = np.broadcast_to(prob.step.mask[None, :, None] > 0, res.margins.shape)
        numpy_margins = planner._margins(prob, res.controls, signed=True)
        np.testing.assert_allclose(res.margins[real], numpy_margins[real], atol=1e-6, rtol=0)
        assert np.all(res.margins[~real] == 1.0)
        planner.reset()
        plan = planner.plan(inp, warm_start=False)
        assert plan.violation == pytest.approx(max(0.0, -planner._worst(numpy_margins)), abs=1e-6)
        checked += 1
        violated += plan.violation > planner.config.violation_tol
    assert checked >= 20 and violated >= 3


@pytest.mark.parametrize("solver", ["ipopt", "fatrop"])
def test_each_solve_equals_a_plain_call_with_its_arguments(data, solver):
    """FATROP runs on numpy arrays bound with CasADi's Function.buffer, IPOPT through plain
    calls: along a recorded episode's consecutive steps, warm-started as in closed loop (IPOPT
    uses its warm and cold instances), every solve's solution, keep-out margins (constraint
    values less slacks) and iteration count are exactly those of a plain call of the solver
    with the arguments ``arguments`` gives."""
    planner = make(data, solver=solver)
    backend = planner._backend
    chain = [i for i, src in enumerate(data["source"]) if str(src).startswith(str(data["source"][0]).split(":")[0] + ":")]
    planner.reset()
    used = set()
    for i in chain[:20]:
        inp = unpack(data, i)
        prob = planner._problem(inp)
        u0, prev, margins = planner._initial_controls(prob, True)
        slacks = planner.config.penalty * np.maximum(0.0, -margins)
        fn, args = backend.arguments(prob.step, u0, slacks, prev)
        res = backend.solve(prob.step, u0, slacks, prev)
        ref = fn(**args)
        np.testing.assert_array_equal(res.controls, backend.controls(ref["x"].full().ravel()))
        g, xs = ref["g"].full().ravel(), ref["x"].full().ravel()
        lay = backend.layout
        if solver == "ipopt":
            coll, scaled = NLPLayout.get(g, lay.g, "coll"), NLPLayout.get(xs, lay.x, "S")
        else:
            coll, scaled = g[lay.coll], xs[lay.S]
        np.testing.assert_array_equal(res.margins, coll - scaled / planner.config.penalty)
        assert res.iterations == fn.stats()["iter_count"]
        used.add(id(fn))
        planner._last_solver_s = res.seconds
        planner._outcome(inp, prob, res)  # records the warm start of the next step as plan() does
    assert len(used) >= (2 if solver == "ipopt" else 1)


def test_fatrop_is_not_started_on_non_finite_problem_data(tmp_path):
    """FATROP keeps iterating when its evaluations return NaN (past max_iter, for minutes), so
    the backend refuses non-finite parameters and reports 'numerical_error' without solving;
    the next, finite, step solves normally. Run in a subprocess with a time limit, so that a
    regression fails instead of hanging the suite."""
    import subprocess
    import textwrap

    script = textwrap.dedent(f"""
        import dataclasses
        import sys
        import numpy as np
        sys.path.insert(0, {str(DATA)!r})
        from make_closed_loop_problems import unpack
        from sumo_uasmpc.planning.uasmpc import UASMPC, UASMPCConfig
        from sumo_uasmpc.types import Horizon
        data = dict(np.load({str(DATA / "closed_loop_problems.npz")!r}))
        planner = UASMPC(UASMPCConfig(horizon=Horizon(float(data["ref_info"][0, 0]), data["ref_velocities"].shape[1]),
                                      solver="fatrop"))
        prob = planner._problem(unpack(data, 0))
        u0, _, margins = planner._initial_controls(prob, False)
        slacks = planner.config.penalty * np.maximum(0.0, -margins)
        rows = prob.step.rows.copy()
        rows[0, 0, 0, 0] = np.nan
        res = planner._backend.solve(dataclasses.replace(prob.step, rows=rows), u0, slacks, None)
        assert res.status == "numerical_error" and res.controls is None and res.iterations == -1, res
        good = planner._backend.solve(prob.step, u0, slacks, None)
        assert good.controls is not None and good.iterations > 0
        print("ok")
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr[-2000:]


@pytest.mark.parametrize("solver", ["ipopt", "fatrop"])
def test_a_feasible_iterate_at_the_iteration_limit_is_driven_and_a_violating_one_falls_back(data, solver):
    """With ``at_limit='iterate'``, at ``max_iter`` the solver's last iterate is driven when it
    keeps out of every region (status 'max_iter', not a success, no fallback), else the
    fallback drives. On the recorded problems, solved cold at a limit of 6 iterations: every
    driven iterate keeps out (margins of the returned controls >= -violation_tol) and respects
    the velocity box and the per-step change from the current velocity; every limit step that
    falls back had a violating iterate; no solve runs past the limit; both cases occur."""
    limit = 6
    planner = make(data, solver=solver, infeasible="fallback", max_iter=limit, at_limit="iterate")
    cfg, dt = planner.config, planner.config.horizon.dt
    driven = fell_back = 0
    for i in range(len(data["ego"])):
        planner.reset()
        inp = unpack(data, i)
        plan = planner.plan(inp, warm_start=False)
        assert plan.iterations <= limit + 1  # FATROP counts the initial point as an iteration
        if plan.status != "max_iter":
            continue
        assert not plan.success
        prob = planner._problem(inp)
        if plan.fallback == "none":
            driven += 1
            u = plan.controls @ prob.rot  # world -> planner frame, (M, N, 2)
            assert planner._worst_margin(prob, u) >= -cfg.violation_tol
            assert plan.violation <= cfg.violation_tol
            assert np.all(u >= np.asarray(cfg.v_min) - 1e-9) and np.all(u <= np.asarray(cfg.v_max) + 1e-9)
            du = np.diff(np.concatenate([np.broadcast_to(prob.v0, (u.shape[0], 1, 2)), u], axis=1), axis=1)
            assert np.all(du >= np.asarray(cfg.accel_min) * dt - 1e-9)
            assert np.all(du <= np.asarray(cfg.accel_max) * dt + 1e-9)
            np.testing.assert_allclose(plan.controls[:, 0], plan.controls[:1, 0].repeat(u.shape[0], 0), atol=1e-12)
        else:
            fell_back += 1
            prob_iter = planner._backend.solve(prob.step, *_cold_arguments(planner, prob))
            assert prob_iter.status == "max_iter"
            assert planner._worst_margin(prob, planner._within_bounds(prob_iter.controls, prob.v0)) < -cfg.violation_tol
    assert driven >= 5 and fell_back >= 3, (driven, fell_back)


def test_a_stalled_fatrop_solve_is_an_unconverged_stop_and_its_feasible_iterate_is_driven(data):
    """FATROP's StopAtTinyStep is status 'stalled', handled like an iteration limit: replaying
    the recorded episodes warm (the closed loop's way) a step stalls; with ``at_limit='iterate'``
    its last iterate keeps out of every region and is driven (not a success, no fallback), with
    'fallback' the same step, from the same warm start, falls back. The two replays agree up to
    that step."""
    found = 0
    for chain in chains(data):
        replays = {}
        for at_limit in ("iterate", "fallback"):
            planner = make(data, solver="fatrop", infeasible="fallback", at_limit=at_limit)
            plans = []
            for i in chain:
                plans.append(planner.plan(unpack(data, i)))
                if plans[-1].status == "stalled":
                    break
            replays[at_limit] = (planner, plans)
        (it_planner, it_plans), (_, fb_plans) = replays["iterate"], replays["fallback"]
        if it_plans[-1].status != "stalled":
            continue
        found += 1
        assert [p.status for p in fb_plans] == [p.status for p in it_plans]
        stalled, other = it_plans[-1], fb_plans[-1]
        assert stalled.solver_message.startswith("fatrop: StopAtTinyStep") and not stalled.success
        assert stalled.fallback == "none" and stalled.violation <= it_planner.config.violation_tol
        assert other.fallback in ("shifted", "brake") and not other.success
    assert found >= 1


def _cold_arguments(planner: UASMPC, prob) -> tuple:
    """The arguments of a cold solve after ``reset`` (as ``plan(warm_start=False)`` passes them)."""
    u0, prev, margins = planner._initial_controls(prob, False)
    return u0, planner.config.penalty * np.maximum(0.0, -margins), prev


@pytest.mark.parametrize("solver", ["fatrop", "ipopt"])
def test_under_the_fallback_policy_infeasible_chains_restart_from_the_least_violation_plan(data, solver):
    """With ``infeasible='fallback'`` (the closed loop's default) a step whose converged plan
    violates a region drives the fallback, and the next step is warm-started from that
    least-violation plan rather than from the fallback: on the recorded warm-started chains
    the infeasible steps converge instead of running into the iteration limit (at most 2 at
    the limit; 6 with FATROP, 4 with IPOPT when the fallback was the warm start) and take at
    most 45 iterations at the median (55 / 59.5 then). Counted, never timed."""
    planner = make(data, solver=solver, infeasible="fallback")
    statuses, iterations = [], []
    for chain in chains(data):
        planner.reset()
        for i in chain:
            plan = planner.plan(unpack(data, i))
            statuses.append(plan.status)
            iterations.append(plan.iterations)
            if plan.status == "violation":
                assert plan.fallback in ("shifted", "brake") and not plan.success
                # what the next step starts from: the solver's plan, not the one driven
                assert not np.allclose(planner._prev_sol["u_world"], plan.controls)
    statuses, iterations = np.array(statuses), np.array(iterations)
    infeasible = statuses != "solved"
    assert infeasible.sum() >= 20
    assert (statuses == "max_iter").sum() <= 2, dict(zip(*np.unique(statuses, return_counts=True)))
    assert np.median(iterations[infeasible]) <= 45, np.median(iterations[infeasible])
