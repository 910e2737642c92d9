"""The exact penalty: soft keep-out rows reach the hard problem's optimum when it is feasible,
and the plan of least violation (status 'violation') in bounded iterations when it is not."""

from __future__ import annotations

import numpy as np
import pytest

from sumo_uasmpc.planning._nlp import NLPLayout
from sumo_uasmpc.planning.uasmpc import UASMPC, UASMPCConfig
from sumo_uasmpc.types import AgentState, GMMPrediction, Horizon, PlannerInput, ReferenceTrajectory
from test_uasmpc import agent, cv_prediction, ego_at, plan_margins, straight_ref

DT, N = 0.3, 10
H = Horizon(DT, N)


def random_problem(seed: int) -> PlannerInput:
    """1-3 agents ahead of the ego with two modes each, mixed covariances and speeds."""
    rng = np.random.default_rng(seed)
    ego = ego_at((0, 0), 0.0, rng.uniform(5, 12))
    agents, preds = [], []
    k = np.arange(1, N + 1)
    for i in range(int(rng.integers(1, 4))):
        a = agent(f"a{i}", (rng.uniform(8, 35), rng.uniform(-3, 3)), (rng.uniform(0, 8), rng.uniform(-2, 2)))
        vel2 = a.velocity + rng.normal(0, 2, 2)
        means = np.stack([a.position + DT * k[:, None] * a.velocity, a.position + DT * k[:, None] * vel2])
        covs = np.broadcast_to((rng.uniform(0.02, 0.3) + 0.02 * k)[None, :, None, None] * np.eye(2), (2, N, 2, 2))
        w = rng.uniform(0.5, 0.9)
        agents.append(a)
        preds.append(GMMPrediction(a.agent_id, np.array([w, 1 - w]), means, covs.copy(), DT))
    speed = rng.uniform(6, 12)
    pos = speed * DT * np.arange(N + 1)[:, None] * np.array([1.0, 0.0])
    return PlannerInput(ego, tuple(agents), tuple(preds), ReferenceTrajectory(pos, np.diff(pos, axis=0) / DT, DT, 14, speed))


@pytest.fixture(scope="module")
def planners():
    kw = dict(horizon=H, a_max=3, modes=2, max_iter=500, max_cpu_time=10.0)
    same = dict(tol=1e-8, mu_strategy_restart="monotone")  # the same solver path for hard and soft
    return {
        "hard": UASMPC(UASMPCConfig(penalty=None, infeasible="fallback", **same, **kw)),
        "soft": UASMPC(UASMPCConfig(**same, **kw)),
        "ipopt": UASMPC(UASMPCConfig(tol=1e-8, **kw)),
        "fatrop": UASMPC(UASMPCConfig(solver="fatrop", tol=1e-6, **kw)),
    }


def test_soft_rows_reach_the_hard_optimum_on_feasible_problems(planners):
    """25 random problems: wherever the hard problem is solved, the soft one with the same solver
    options returns the same cost (rel. 1e-6) and first control, and the hard keep-out
    multipliers stay far below rho, the condition of exactness. With the default options (IPOPT
    with an adaptive barrier on cold starts) and with FATROP the soft problem reaches the same
    optimum on >= 90 % of them; where it reaches another one, that point is a local optimum
    (the hard problem's IPOPT started there stays there)."""
    hard = planners["hard"]
    rho = planners["soft"].config.penalty
    compared = active = 0
    same = {"ipopt": 0, "fatrop": 0}
    for seed in range(25):
        inp = random_problem(seed)
        ph = hard.plan(inp, warm_start=False)
        if ph.status != "solved":
            continue
        lam = -NLPLayout.get(hard._prev_sol["warm"]["lam_g"], hard._backend.layout.g, "coll")
        assert lam.max() < rho / 100
        active += lam.max() > 1e-3
        ps = planners["soft"].plan(inp, warm_start=False)
        assert ps.status == "solved" and ps.violation <= planners["soft"].config.violation_tol, seed
        assert ps.cost_terms["total"] == pytest.approx(ph.cost_terms["total"], rel=1e-6, abs=1e-9), seed
        assert np.allclose(ps.control, ph.control, atol=1e-5), seed
        for name in same:
            p = planners[name].plan(inp, warm_start=False)
            assert p.status == "solved" and p.violation <= planners[name].config.violation_tol, (seed, name)
            rel = (p.cost_terms["total"] - ph.cost_terms["total"]) / max(1.0, ph.cost_terms["total"])
            if abs(rel) <= 1e-6 and np.allclose(p.control, ph.control, atol=1e-4):
                same[name] += 1
            else:  # another local optimum: a solve of the hard problem started there stays
                prob = hard._problem(inp)
                res = hard._backend.solve(prob.step, p.controls @ prob.rot, None, None)
                again = hard._outcome(inp, prob, res)
                assert again.status == "solved", (seed, name)
                assert again.cost_terms["total"] == pytest.approx(p.cost_terms["total"], rel=1e-5), (seed, name)
        compared += 1
    assert compared >= 20 and active >= 10  # feasible problems, most with active keep-out rows
    assert min(same.values()) >= 0.9 * compared


def lane_keeping(**kw) -> UASMPC:
    """Lateral speed within +-0.3 m/s: an obstacle on the lane must be braked for."""
    return UASMPC(UASMPCConfig(horizon=H, a_max=1, modes=1, v_min=(0.0, -0.3), v_max=(25.0, 0.3),
                               max_cpu_time=10.0, **kw))


def blocked(gap: float) -> PlannerInput:
    """Ego at 12 m/s, a stopped car ``gap`` metres ahead on its lane."""
    ego = ego_at((0, 0), 0.0, 12.0)
    car = AgentState("c", np.array([gap, 0.0]), np.zeros(2), 0.0, 0.0, 4.5, 1.8)
    return PlannerInput(ego, (car,), (cv_prediction(car, 0.05),), straight_ref((0, 0), 0.0, 12.0))


def total_violation(planner: UASMPC, inp: PlannerInput, u_planner: np.ndarray) -> float:
    """What the penalty minimises: sum over rows of max(0, -signed margin), numpy."""
    prob = planner._problem(inp)
    return float(np.sum(np.maximum(0.0, -planner._margins(prob, u_planner, signed=True))))


def grid_of_plans(cfg: UASMPCConfig) -> list[np.ndarray]:
    """Constant longitudinal accelerations over the whole rate range times constant lateral
    speeds over the whole box: (1, N, 2) planner-frame controls within every bound."""
    plans = []
    for a in np.linspace(cfg.accel_min[0], cfg.accel_max[0], 61):
        vx = np.clip(12.0 + a * DT * np.arange(1, N + 1), cfg.v_min[0], cfg.v_max[0])
        for c in np.linspace(cfg.v_min[1], cfg.v_max[1], 13):
            plans.append(np.stack([vx, np.full(N, c)], -1)[None])
    return plans


@pytest.mark.parametrize("gap", [10.0, 14.0])
def test_infeasible_step_returns_the_least_violation_plan(gap):
    """A stopped car too close to stop for: the hard problem is infeasible, the soft one returns
    status 'violation' with a plan whose total violation is no worse than the best of a grid of
    ~800 plans over the whole control range, and both solvers agree on it."""
    inp = blocked(gap)
    ipopt, fatrop = lane_keeping(), lane_keeping(solver="fatrop")
    hard = lane_keeping(penalty=None, infeasible="fallback").plan(inp, warm_start=False)
    assert hard.status == "infeasible" and hard.fallback == "brake"
    grid = [total_violation(ipopt, inp, u) for u in grid_of_plans(ipopt.config)]
    assert min(grid) > 1.0  # no plan of the grid is feasible either
    totals = {}
    for name, planner in (("ipopt", ipopt), ("fatrop", fatrop)):
        plan = planner.plan(inp, warm_start=False)
        assert plan.status == "violation" and plan.success and plan.fallback == "none", plan.solver_message
        assert plan.violation == pytest.approx(max(0.0, -plan_margins(planner, plan, inp).min()))
        assert plan.violation > planner.config.violation_tol
        prob = planner._problem(inp)
        totals[name] = total_violation(planner, inp, plan.controls @ prob.rot)
        assert totals[name] <= min(grid) + 1e-6
        # the documented caveat: fewest violated steps means driving through the stopped car's
        # region (two steps inside it) rather than braking into it for the rest of the horizon
        assert plan.positions[0, -1, 0] > gap and plan.control[0] > 10.0
        assert int((plan_margins(planner, plan, inp) < -planner.config.violation_tol).sum()) == 2
    assert totals["fatrop"] == pytest.approx(totals["ipopt"], rel=1e-4)
    # rho is in the exact regime for the violation too: 100 x rho gives the same plan
    stiff = lane_keeping(penalty=100 * ipopt.config.penalty).plan(inp, warm_start=False)
    assert np.allclose(stiff.control, ipopt.plan(inp, warm_start=False).control, atol=1e-3)


def test_infeasible_steps_cost_bounded_iterations():
    """The least-violation solve of the blocked starts takes fewer iterations than the hard
    problem needs to declare infeasibility, and at most twice those of the feasible starts of
    the same scene with more room (counted, never timed)."""
    soft, hard = lane_keeping(), lane_keeping(penalty=None, infeasible="fallback")
    feasible = [soft.plan(blocked(gap), warm_start=False) for gap in (26.0, 30.0, 35.0, 40.0)]
    assert all(p.status == "solved" for p in feasible)
    budget = 2 * max(p.iterations for p in feasible)
    for gap in (10.0, 14.0):
        p_soft, p_hard = soft.plan(blocked(gap), warm_start=False), hard.plan(blocked(gap), warm_start=False)
        assert p_soft.status == "violation" and p_hard.status == "infeasible"
        assert p_soft.iterations < p_hard.iterations
        assert p_soft.iterations <= budget, (gap, p_soft.iterations, budget)


def test_fallback_policy_brakes_on_a_violating_plan():
    """``infeasible='fallback'`` solves the same soft problem (bounded cost) but returns the
    braking fallback when its best plan still violates a keep-out row."""
    planner = lane_keeping(infeasible="fallback")
    plan = planner.plan(blocked(10.0), warm_start=False)
    assert plan.status == "violation" and not plan.success and plan.fallback == "brake"
    assert "keep-out violated by" in plan.solver_message
    assert plan.violation > 0 and np.all(np.diff(np.linalg.norm(plan.controls[0], axis=1)) <= 1e-9)


@pytest.mark.parametrize("solver", ["fatrop", "ipopt"])
def test_after_a_violating_plan_the_next_solve_starts_from_it_not_from_the_fallback(solver):
    """The fallback drives, but the solver's least-violation plan is what the next step is
    warm-started from: solving the same blocked scene again finds the same plan (the same
    violation, the same fallback) in about the iterations of the first, cold solve (12 / 16
    here), where starting from the braking fallback took 27 / 28."""
    planner = lane_keeping(infeasible="fallback", solver=solver)
    first = planner.plan(blocked(10.0), warm_start=False)
    assert first.status == "violation" and first.fallback == "brake"
    for _ in range(2):
        again = planner.plan(blocked(10.0))
        assert again.status == "violation" and again.fallback == "brake"
        assert again.violation == pytest.approx(first.violation, rel=1e-6)
        assert again.iterations <= 1.25 * first.iterations, (again.iterations, first.iterations)


@pytest.mark.parametrize("solver", ["fatrop", "ipopt"])
def test_infeasible_chain_solves_stop_at_the_chain_limit_until_a_plan_keeps_out(solver):
    """``chain_max_iter``: after a step without a feasible plan, the next solves stop at the
    chain limit (and fall back while their iterate violates) where the full budget takes 11-18
    iterations on the same scene; a scene with room ends the chain, and the blocked scene after
    it gets the full budget again (the closed loop's ``at_limit='iterate'``)."""
    limit = 3
    full = lane_keeping(infeasible="fallback", solver=solver)
    reference = full.plan(blocked(10.0), warm_start=False)
    repeated = [full.plan(blocked(10.0)) for _ in range(3)]
    assert reference.status == "violation" and min(p.iterations for p in repeated) > 2 * limit
    planner = lane_keeping(infeasible="fallback", solver=solver, chain_max_iter=limit, at_limit="iterate")
    first = planner.plan(blocked(10.0), warm_start=False)  # not in a chain: the full budget
    assert first.status == "violation" and first.iterations == reference.iterations
    chain = [planner.plan(blocked(10.0)) for _ in range(5)]
    for p in chain:  # FATROP counts the iteration that stops at the limit (101 at max_iter 100)
        assert p.status == "max_iter" and p.iterations <= limit + 1, (p.status, p.iterations)
        assert p.fallback in ("brake", "shifted") and "chain limit 3" in p.solver_message
        assert p.violation == pytest.approx(first.violation, rel=1e-6)  # the same braking plan
    free = planner.plan(blocked(200.0))  # room ahead: its safe iterate drives and ends the chain
    assert free.fallback == "none" and free.violation <= planner.config.violation_tol
    again = planner.plan(blocked(10.0), warm_start=False)
    assert again.status == "violation" and again.iterations == reference.iterations


def test_chain_limit_is_checked():
    with pytest.raises(ValueError, match="chain_max_iter"):
        UASMPCConfig(horizon=H, max_iter=20, chain_max_iter=30)
    with pytest.raises(ValueError, match="chain_max_iter"):
        UASMPCConfig(horizon=H, penalty=None, infeasible="fallback", chain_max_iter=10)
