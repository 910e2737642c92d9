"""UA-SMPC with the real IPOPT: physical behaviour, fallbacks, equivalences, the NLP's constraint."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from sumo_uasmpc.planning._kernel import NQ, keepout_row_sx, row_params
from sumo_uasmpc.planning._nlp import NLPLayout
from sumo_uasmpc.planning.base import Planner
from sumo_uasmpc.planning.collision import in_collision, keepout_margins, overlap_half_extents, signed_keepout_margins
from sumo_uasmpc.planning.uasmpc import UASMPC, UASMPCConfig, cost_terms
from sumo_uasmpc.types import AgentState, EgoState, GMMPrediction, Horizon, PlannerInput, ReferenceTrajectory

H = Horizon(0.3, 10)
N, DT = H.steps, H.dt


# ---------------------------------------------------------------------------- helpers
def rot(th: float) -> np.ndarray:
    return np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])


def straight_ref(origin, heading, speed, lateral=0.0, curvature=0.0) -> ReferenceTrajectory:
    """Reference from ``origin`` along ``heading`` at ``speed`` (optionally curving) [world]."""
    s = speed * DT * np.arange(N + 1)
    if curvature:
        local = np.stack([np.sin(curvature * s) / curvature, (1 - np.cos(curvature * s)) / curvature], 1)
    else:
        local = np.stack([s, np.zeros_like(s)], 1)
    local[:, 1] += lateral
    pos = np.asarray(origin) + local @ rot(heading).T
    return ReferenceTrajectory(pos, np.diff(pos, axis=0) / DT, DT, speed + 3, speed)


def ego_at(pos, heading, speed, length=5.0, width=1.8) -> EgoState:
    return EgoState(np.asarray(pos, float), speed * np.array([np.cos(heading), np.sin(heading)]), heading, speed, length, width)


def agent(aid, pos, vel, length=4.5, width=1.8) -> AgentState:
    vel = np.asarray(vel, float)
    heading = float(np.arctan2(vel[1], vel[0])) if np.linalg.norm(vel) > 1e-9 else 0.0
    return AgentState(aid, np.asarray(pos, float), vel, heading, float(np.linalg.norm(vel)), length, width)


def cv_prediction(a: AgentState, var0=0.02, growth=0.0, extra_modes=()) -> GMMPrediction:
    """Constant-velocity mode (plus ``extra_modes``: (weight, velocity) pairs), covariance
    var0 + growth * k on the diagonal."""
    vels = [a.velocity] + [np.asarray(v, float) for _, v in extra_modes]
    w = np.array([1.0 - sum(p for p, _ in extra_modes)] + [p for p, _ in extra_modes])
    k = np.arange(1, N + 1)
    means = np.stack([a.position + DT * k[:, None] * v for v in vels])
    covs = np.broadcast_to((var0 + growth * k)[None, :, None, None] * np.eye(2), (len(vels), N, 2, 2))
    return GMMPrediction(a.agent_id, w, means, covs.copy(), DT)


def in_rectangle_frame(pos, mu, cov, angle):
    """Positions relative to the means and covariances seen in the overlap rectangles' frames
    (rotated by ``angle``): pos, mu (..., 2), cov (..., 2, 2), angle (...). The closed forms
    of ``collision`` (axis-aligned rectangles) then apply with mean 0."""
    c, s = np.cos(angle), np.sin(angle)
    r = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (..., 2, 2) frame -> planner
    d = np.einsum("...ba,...b->...a", r, np.asarray(pos) - mu)
    return d, np.einsum("...ba,...bc,...cd->...ad", r, cov, r)


def margins_of(prob, pos, i, p, fn=keepout_margins):
    """Closed-form margins (M, N) of positions pos (M, N, 2) against agent slot i, in the
    rectangles' own frames (an independent reference for the kernel's rotation)."""
    d, cov = in_rectangle_frame(pos, prob.mu[:, i], prob.cov[:, i], prob.angle[:, i])
    return fn(d, np.zeros(2), cov, prob.half[:, i], p)


def plan_margins(planner: UASMPC, plan, inp: PlannerInput) -> np.ndarray:
    """Keep-out margins (numpy reference) of every planned point against every agent and the
    mode it is planned for (planner frame, alpha applied), shape (M, A, N)."""
    prob = planner._problem(inp)  # same frame conversion as plan(); recomputed independently below
    pos = (plan.positions[:, 1:] - inp.ego.position) @ rot(inp.ego.heading)
    m = np.stack([margins_of(prob, pos, i, planner.config.p) for i in range(len(prob.mask))], axis=1)
    return np.where(prob.mask[None, :, None] > 0, m, np.inf)


def step_ego(ego: EgoState, plan) -> EgoState:
    """Apply the first control for one step (the ego heading follows its velocity)."""
    v = plan.control
    sp = float(np.linalg.norm(v))
    heading = float(np.arctan2(v[1], v[0])) if sp > 0.2 else ego.heading
    return EgoState(ego.position + DT * v, v, heading, sp, ego.length, ego.width)


# ---------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def small() -> UASMPC:
    return UASMPC(UASMPCConfig(horizon=H, a_max=3, modes=2))


@pytest.fixture(scope="module")
def small_fallback() -> UASMPC:
    """``small`` with the fallback (shifted plan, else braking) for steps that stay infeasible."""
    return UASMPC(UASMPCConfig(horizon=H, a_max=3, modes=2, infeasible="fallback"))


@pytest.fixture(scope="module")
def lane_keeping() -> UASMPC:
    """Lateral motion limited, so that obstacles on the lane must be handled by braking."""
    return UASMPC(UASMPCConfig(horizon=H, a_max=2, modes=1, v_min=(0.0, -0.3), v_max=(25.0, 0.3)))


# ---------------------------------------------------------------------------- config & input
@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(p=0.0), "p"),
        (dict(p=1.0), "p"),
        (dict(alpha=0.0), "alpha"),
        (dict(alpha=-1.0), "alpha"),
        (dict(policy="gains"), "policy"),
        (dict(modes=0), "modes"),
        (dict(a_max=-1), "a_max"),
        (dict(Q=(1.0, 0.0)), "Q"),
        (dict(R2=(1.0,)), "R2"),
        (dict(v_min=(5.0, 0.0), v_max=(1.0, 1.0)), "v_min"),
        (dict(accel_min=(1.0, -1.0)), "accel_min"),
        (dict(max_iter=0), "max_iter"),
        (dict(at_limit="best"), "at_limit"),
        (dict(tol=0.0), "tol"),
        (dict(solver="snopt"), "solver"),
        (dict(solver="fatrop", policy="feedback"), "solver"),
        (dict(infeasible="brake"), "infeasible"),
        (dict(penalty=None), "infeasible"),
        (dict(penalty=-1.0), "penalty"),
        (dict(penalty=float("inf")), "penalty"),
        (dict(evaluator="jit"), "evaluator"),
        (dict(violation_tol=-1.0), "violation_tol"),
        (dict(replan_period=0.0), "replan_period"),
        (dict(replan_period=0.31), "replan_period"),
    ],
)
def test_config_validation_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=rf"UASMPCConfig\.{field}"):
        UASMPCConfig(**kwargs)


def test_input_steps_and_dt_must_match_horizon(small):
    ego = ego_at((0, 0), 0.0, 10.0)
    a = agent("a", (20, 3), (10, 0))
    bad = GMMPrediction("a", np.ones(1), np.zeros((1, N - 1, 2)), np.broadcast_to(np.eye(2), (1, N - 1, 2, 2)), DT)
    with pytest.raises(ValueError, match="prediction 'a'"):
        small.plan(PlannerInput(ego, (a,), (bad,), straight_ref((0, 0), 0.0, 10.0)))
    bad_dt = GMMPrediction("a", np.ones(1), np.zeros((1, N, 2)), np.broadcast_to(np.eye(2), (1, N, 2, 2)), 0.1)
    with pytest.raises(ValueError, match="dt"):
        small.plan(PlannerInput(ego, (a,), (bad_dt,), straight_ref((0, 0), 0.0, 10.0)))
    pos = np.zeros((6, 2))
    short_ref = ReferenceTrajectory(pos, np.zeros((5, 2)), DT, 10, 10)
    with pytest.raises(ValueError, match="reference"):
        small.plan(PlannerInput(ego, (), (), short_ref))


def test_implements_planner_protocol(small):
    assert isinstance(small, Planner)


# ---------------------------------------------------------------------------- behaviour
@pytest.mark.parametrize("heading, curvature", [(0.0, 0.0), (2.3, 0.0), (-0.8, 0.02)])
def test_no_neighbours_tracks_reference(small, heading, curvature):
    small.reset()
    origin = np.array([100.0, -40.0])
    ref = straight_ref(origin, heading, 10.0, curvature=curvature)
    plan = small.plan(PlannerInput(ego_at(origin, heading, 10.0), (), (), ref))
    assert plan.success and plan.fallback == "none"
    assert plan.positions.shape == (2, N + 1, 2) and plan.controls.shape == (2, N, 2)
    # a curving reference is tracked up to the smoothness trade-off (R2 penalises turning)
    tol = 0.05 if curvature == 0 else 0.5
    for j in range(2):
        assert np.allclose(plan.positions[j], ref.positions, atol=tol)
    assert np.allclose(plan.control, ref.velocities[0], atol=tol)
    assert plan.cost_terms["total"] == pytest.approx(
        plan.cost_terms["tracking"] + plan.cost_terms["control"] + plan.cost_terms["smoothness"]
    )
    # never worse than following the reference exactly (whose only cost is its own smoothness)
    prob = small._problem(PlannerInput(ego_at(origin, heading, 10.0), (), (), ref))
    ref_cost = cost_terms(np.broadcast_to(prob.uref, (2, N, 2)), prob.xref, prob.uref, prob.v0, prob.w, small.config, prob.nref)
    assert plan.cost_terms["total"] <= ref_cost["total"] + 1e-6
    if curvature == 0:
        assert plan.cost_terms["total"] < 1e-3


def test_stops_short_of_a_stopped_vehicle(lane_keeping):
    planner = lane_keeping
    planner.reset()
    heading = 0.4
    ego = ego_at((0, 0), heading, 12.0)
    stopped = agent("stopped", 35.0 * np.array([np.cos(heading), np.sin(heading)]), (0, 0))
    stopped = AgentState("stopped", stopped.position, np.zeros(2), heading, 0.0, 4.5, 1.8)
    pred = cv_prediction(stopped, var0=0.05)
    half = overlap_half_extents(ego.length, ego.width, 4.5, 1.8, 0.0)
    for _ in range(30):
        ref = straight_ref(ego.position, heading, 12.0)
        inp = PlannerInput(ego, (stopped,), (pred,), ref)
        plan = planner.plan(inp)
        assert plan.success, plan.status
        assert plan_margins(planner, plan, inp).min() > -1e-3
        ego = step_ego(ego, plan)
        gap = (stopped.position - ego.position) @ np.array([np.cos(heading), np.sin(heading)])
        assert gap > half[0]  # never in contact
    assert np.linalg.norm(ego.velocity) < 0.3  # it has stopped ...
    assert half[0] < gap < half[0] + 3.0  # ... short of the car, not far back
    assert planner.build_count == 1


def test_crossing_agent_is_avoided(small):
    small.reset()
    ego = ego_at((0, 0), 0.0, 10.0)
    # crossing from the right, arriving at the ego's path when the ego would be there
    cross = agent("x", (30.0, -24.0), (0.0, 8.0))
    ego_half = overlap_half_extents(5.0, 1.8, 4.5, 1.8, np.pi / 2)
    min_sep = np.inf
    for step in range(25):
        ref = straight_ref(ego.position, 0.0, 10.0)
        inp = PlannerInput(ego, (cross,), (cv_prediction(cross, 0.05, 0.02),), ref)
        plan = small.plan(inp)
        assert plan.fallback == "none", plan.status
        assert plan_margins(small, plan, inp).min() > -1e-3
        ego = step_ego(ego, plan)
        cross = agent("x", cross.position + DT * cross.velocity, cross.velocity)
        assert not in_collision(ego.position, cross.position, ego_half)
        min_sep = min(min_sep, float(np.max(np.abs(ego.position - cross.position) - np.array(ego_half))))
    assert min_sep > 0
    # the scene is a real conflict: following the reference would have hit the agent at t = 3 s
    t = DT * np.arange(26)
    nominal = np.stack([10.0 * t, 0 * t], 1)
    crosser = np.array([30.0, -24.0]) + t[:, None] * np.array([0.0, 8.0])
    assert in_collision(nominal, crosser, ego_half).any()


def test_larger_alpha_is_more_conservative(lane_keeping):
    """Stopped car ahead with a longitudinal variance of 0.5 m^2: the planned stopping point moves
    back by about sqrt(beta) * (sqrt(alpha) - 1) * sigma."""
    stops = {}
    for alpha in (1.0, 4.0):
        cfg = UASMPCConfig(horizon=H, a_max=1, modes=1, alpha=alpha, v_min=(0.0, -0.3), v_max=(25.0, 0.3))
        planner = UASMPC(cfg)
        ego = ego_at((0, 0), 0.0, 5.0)
        car = AgentState("c", np.array([20.0, 0.0]), np.zeros(2), 0.0, 0.0, 4.5, 1.8)
        covs = np.broadcast_to(np.diag([0.5, 0.05]), (1, N, 2, 2)).copy()
        pred = GMMPrediction("c", np.ones(1), np.tile(car.position, (1, N, 1)), covs, DT)
        plan = planner.plan(PlannerInput(ego, (car,), (pred,), straight_ref((0, 0), 0.0, 10.0)))
        assert plan.success, plan.status
        stops[alpha] = plan.positions[0, -1, 0]
    expected = np.sqrt(-2 * np.log(0.05)) * (2.0 - 1.0) * np.sqrt(0.5)
    assert stops[1.0] - stops[4.0] == pytest.approx(expected, abs=0.1)


def test_two_mode_prediction_is_safe_under_both_modes():
    planner = UASMPC(UASMPCConfig(horizon=H, a_max=2, modes=2))
    ego = ego_at((0, 0), 0.0, 10.0)
    # an agent in the left lane ahead: goes straight (0.6) or cuts into the ego lane (0.4)
    other = agent("o", (15.0, 3.5), (6.0, 0.0))
    pred = cv_prediction(other, 0.05, 0.01, extra_modes=[(0.4, (5.0, -1.6))])
    inp = PlannerInput(ego, (other,), (pred,), straight_ref((0, 0), 0.0, 10.0))
    plan = planner.plan(inp)
    assert plan.success, plan.status
    assert np.allclose(plan.mode_weights, [0.6, 0.4])
    m = plan_margins(planner, plan, inp)
    assert m.min() > -1e-3  # each mode's plan is safe against that mode's prediction
    assert np.allclose(plan.controls[0, 0], plan.controls[1, 0])  # shared first control
    # in the cut-in mode the ego falls further behind than in the straight mode
    assert plan.positions[1, -1, 0] < plan.positions[0, -1, 0] - 1.0
    # and the straight-mode plan would be unsafe in the cut-in mode (the modes really differ)
    prob = planner._problem(inp)
    pos0 = np.broadcast_to(plan.positions[0, 1:], prob.mu[:, 0].shape)  # the straight mode's plan, both modes
    assert margins_of(prob, pos0, 0, 0.95)[1].min() < 0


def test_infeasible_start_falls_back_without_raising(small_fallback):
    small = small_fallback
    small.reset()
    ego = ego_at((0, 0), 0.0, 8.0)
    blocker = AgentState("b", np.array([2.0, 0.0]), np.zeros(2), 0.0, 0.0, 4.5, 1.8)  # overlapping now
    inp = PlannerInput(ego, (blocker,), (cv_prediction(blocker, 0.05),), straight_ref((0, 0), 0.0, 8.0))
    plan = small.plan(inp)
    assert not plan.success and plan.fallback == "brake"
    assert plan.status == "violation"  # the solver converged, but to a plan inside the keep-out region
    assert "start inside keep-out of agent 'b'" in plan.solver_message
    speeds = np.linalg.norm(plan.controls[0], axis=1)
    assert np.all(np.diff(speeds) <= 1e-9) and speeds[0] < 8.0  # decelerating along the reference
    assert np.allclose(plan.controls[0][:, 1], 0.0)
    assert plan.violation == pytest.approx(np.sqrt(-2 * np.log(0.05)))  # the braking plan overlaps the car

    # after a successful plan, a failure returns that plan shifted by one step where it leaves
    # the region no later than braking would (a car overlapping the ego's rear: driving on escapes)
    small.reset()
    free = PlannerInput(ego, (), (), straight_ref((0, 0), 0.0, 8.0))
    good = small.plan(free)
    assert good.success and good.status == "solved" and good.violation == 0.0
    moved = EgoState(good.positions[0, 1], good.controls[0, 0], 0.0, 8.0)
    behind = AgentState("b", moved.position - np.array([1.0, 0.0]), np.zeros(2), 0.0, 0.0, 4.5, 1.8)
    inp2 = PlannerInput(moved, (behind,), (cv_prediction(behind, 0.05),), straight_ref(moved.position, 0.0, 8.0))
    shifted = small.plan(inp2)
    assert shifted.fallback == "shifted" and not shifted.success
    assert np.allclose(shifted.controls[:, :-1], good.controls[:, 1:])
    assert np.allclose(shifted.positions[:, 0], moved.position)


def test_a_failed_step_brakes_rather_than_drive_the_shifted_plan_into_a_stopped_car(small_fallback):
    """The shifted previous plan (8 m/s on) would run through a car stopped 14 m ahead; braking
    at brake_decel (3 m/s^2, 10.7 m) stops short of its centre: when the solve fails there
    (here: a solver failure handed to the fallback directly), the fallback brakes; with the
    car out of reach of both, it keeps the shifted plan."""
    from sumo_uasmpc.planning._solvers import SolveResult

    small = small_fallback
    ego = ego_at((0, 0), 0.0, 8.0)
    failed = SolveResult(None, "max_iter", "test: no solution", 1, 0.0, None)
    for gap, expect in ((14.0, "brake"), (60.0, "shifted")):
        small.reset()
        good = small.plan(PlannerInput(ego, (), (), straight_ref((0, 0), 0.0, 8.0)))
        assert good.success
        moved = EgoState(good.positions[0, 1], good.controls[0, 0], 0.0, 8.0)
        car = AgentState("c", moved.position + np.array([gap, 0.0]), np.zeros(2), 0.0, 0.0, 4.5, 1.8)
        inp = PlannerInput(moved, (car,), (cv_prediction(car, 0.05),), straight_ref(moved.position, 0.0, 8.0))
        plan = small._fallback(inp, small._problem(inp), "max_iter", "test", failed)
        assert plan.fallback == expect and not plan.success, gap
        # the violation logged is the driven plan's own (paper's margins, re-evaluated here)
        assert plan.violation == pytest.approx(max(0.0, -plan_margins(small, plan, inp).min()), abs=1e-9)
        assert (plan.violation > 0) == (expect == "brake")  # braking ends inside the region's tail
        if expect == "brake":
            speeds = np.linalg.norm(plan.controls[0], axis=1)
            assert np.all(np.diff(speeds) <= 0) and speeds[-1] == 0.0  # braking to a stop
            front = plan.positions[0, -1, 0] + 2.5  # the ego's front bumper at the end of the plan
            assert front < car.position[0]  # stopped short of the car's centre, not through it


def test_infeasible_start_returns_least_violation_plan(small):
    """The default: the same blocked start gives the solver's plan of least violation (it
    swerves and brakes at the limits), marked 'violation' with its size, instead of braking."""
    small.reset()
    ego = ego_at((0, 0), 0.0, 8.0)
    blocker = AgentState("b", np.array([2.0, 0.0]), np.zeros(2), 0.0, 0.0, 4.5, 1.8)
    inp = PlannerInput(ego, (blocker,), (cv_prediction(blocker, 0.05),), straight_ref((0, 0), 0.0, 8.0))
    plan = small.plan(inp)
    assert plan.status == "violation" and plan.success and plan.fallback == "none"
    assert "start inside keep-out of agent 'b'" not in plan.solver_message
    m = plan_margins(small, plan, inp)
    assert plan.violation == pytest.approx(max(0.0, -m.min()))
    assert plan.violation > 1.0  # the first steps cannot leave the region
    assert m[:, :, -1].min() > m[:, :, 0].min()  # ... but the plan gets out of it
    # it leaves the region sooner than the braking fallback would: less violation in total
    brake = UASMPC(UASMPCConfig(horizon=H, a_max=3, modes=2, infeasible="fallback")).plan(inp)
    assert brake.fallback == "brake"

    def total(p):
        return float(np.sum(np.maximum(0.0, -plan_margins(small, p, inp))))

    assert total(plan) < total(brake) - 1.0


def _moving_scene(step: int, ego: EgoState):
    """Four agents moving around the ego (for the warm-start and rebuild checks)."""
    t = step * DT
    agents = (
        agent("lead", (25.0 + 7.0 * t, 0.0), (7.0, 0.0)),
        agent("left", (5.0 + 11.0 * t, 3.5), (11.0, 0.0)),
        agent("oncoming", (80.0 - 9.0 * t, -3.5), (-9.0, 0.0)),
        agent("cross", (45.0, -30.0 + 4.0 * t), (0.0, 4.0)),
    )
    preds = tuple(cv_prediction(a, 0.05, 0.02, extra_modes=[(0.3, a.velocity * 0.6)]) for a in agents)
    return PlannerInput(ego, agents, preds, straight_ref(ego.position, 0.0, 10.0))


def test_not_rebuilt_and_warm_start_cuts_iterations():
    cfg = UASMPCConfig(horizon=H, a_max=4, modes=2)
    warm, cold = UASMPC(cfg), UASMPC(cfg)
    ego = ego_at((0, 0), 0.0, 10.0)
    it_warm = it_cold = 0
    for step in range(20):
        inp = _moving_scene(step, ego)
        pw = warm.plan(inp)
        pc = cold.plan(inp, warm_start=False)
        assert pw.success and pc.success, (pw.status, pc.status)
        assert plan_margins(warm, pw, inp).min() > -1e-3
        it_warm += pw.iterations
        it_cold += pc.iterations
        ego = step_ego(ego, pw)
    assert warm.build_count == 1 and cold.build_count == 1
    assert it_warm < 0.8 * it_cold, (it_warm, it_cold)


# ---------------------------------------------------------------------------- mode weights
def test_mode_weights_and_missing_modes(small):
    small.reset()
    ego = ego_at((0, 0), 0.0, 10.0)
    a = agent("a", (30, 3.5), (8, 0))
    b = agent("b", (-20, -3.5), (8, 0))
    far = agent("far", (300, 0), (8, 0))
    near_far = agent("far2", (250, 0), (8, 0))
    preds = (cv_prediction(a, extra_modes=[(0.3, (8, -1))]), cv_prediction(b), cv_prediction(far), cv_prediction(near_far))
    inp = PlannerInput(ego, (a, b, far, near_far), preds, straight_ref((0, 0), 0.0, 10.0))
    prob = small._problem(inp)
    assert np.allclose(prob.w, [0.9, 0.1])  # mean over agents of (0.7, 0.3), (1, 0), (1, 0)
    assert prob.mask.sum() == 3 and "far" not in prob.ids  # a_max = 3 nearest
    slot_b = prob.ids.index("b")
    assert np.allclose(prob.mu[1, slot_b], prob.mu[0, slot_b])  # b repeats its only mode
    # no agents: the copies of the single mode share its weight and give identical plans
    small.reset()
    plan = small.plan(PlannerInput(ego, (), (), straight_ref((0, 0), 0.0, 10.0)))
    assert np.allclose(plan.mode_weights, [0.5, 0.5])
    assert np.allclose(plan.positions[0], plan.positions[1])


# ---------------------------------------------------------------------------- equivalences
def test_nlp_constraint_equals_closed_form():
    """The keep-out rows of the built NLP, evaluated at random positions and random agents,
    equal keepout_margin (outside the overlap rectangle) and the signed margin (everywhere)."""
    planner = UASMPC(UASMPCConfig(horizon=H, a_max=3, modes=2, alpha=2.0, p=0.9))
    oracle = planner._backend.built.solver.oracle()
    lay = planner._backend.layout
    rng = np.random.default_rng(0)
    checked_out = checked_in = 0
    for trial in range(15):
        ego = ego_at(rng.normal(0, 50, 2), rng.uniform(-np.pi, np.pi), 10.0)
        agents, preds = [], []
        for i in range(int(rng.integers(1, 4))):
            a = agent(f"a{i}", ego.position + rng.normal(0, 6, 2), rng.normal(0, 5, 2), rng.uniform(1, 6), rng.uniform(0.5, 2.5))
            k = int(rng.integers(1, 3))
            means = a.position + rng.normal(0, 5, (k, N, 2))
            th = rng.uniform(0, np.pi, (k, N))
            lam = 10 ** rng.uniform(-3, 0.5, (k, N, 2))
            rots = np.stack([np.stack([np.cos(th), -np.sin(th)], -1), np.stack([np.sin(th), np.cos(th)], -1)], -2)
            covs = np.einsum("knab,knb,kncb->knac", rots, lam, rots)
            w = rng.dirichlet(np.ones(k))
            agents.append(a)
            preds.append(GMMPrediction(a.agent_id, w, means, covs, DT))
        inp = PlannerInput(ego, tuple(agents), tuple(preds), straight_ref(ego.position, ego.heading, 10.0, curvature=0.08))
        prob = planner._problem(inp)
        pvec = planner._pack(prob)
        xs = np.zeros(NLPLayout.size(lay.x))  # slacks S = 0: the rows are the margins themselves
        # positions near the predicted means, so that many rows are near or inside keep-outs
        pos = prob.mu[:, 0] + rng.normal(0, 3, (2, N, 2))
        NLPLayout.put(xs, lay.x, "X", pos)
        g = np.asarray(oracle(x=xs, p=pvec)["g"]).ravel()
        coll = NLPLayout.get(g, lay.g, "coll")  # (M, A, N)
        for i in range(3):
            if prob.mask[i] == 0:
                assert np.allclose(coll[:, i], 1.0)
                continue
            ref = margins_of(prob, pos, i, 0.9)
            sref = margins_of(prob, pos, i, 0.9, signed_keepout_margins)
            d, _ = in_rectangle_frame(pos, prob.mu[:, i], prob.cov[:, i], prob.angle[:, i])
            outside = ~in_collision(d, np.zeros(2), prob.half[:, i])
            assert np.allclose(coll[:, i][outside], ref[outside], atol=1e-6, rtol=0)
            assert np.allclose(coll[:, i], sref, atol=1e-6, rtol=0)
            assert np.all((coll[:, i] >= 0) == (ref >= 0))
            checked_out += outside.sum()
            checked_in += (~outside).sum()
    assert checked_out > 300 and checked_in > 10


def test_signed_distance_has_escape_gradient_at_rectangle_centre():
    x, q = ca.SX.sym("x", 2), ca.SX.sym("q", NQ)
    grad = ca.Function("g", [x, q], [ca.gradient(keepout_row_sx(x, q), x)])
    s3 = np.array([3.0, 0.5, 2.0])  # (s11, s12, s22) of an SPD Sigma^-1/2
    params = row_params(np.zeros(2), s3, np.array([4.0, 2.0]), np.array(1.0), 2.45)
    assert np.linalg.norm(np.asarray(grad([0, 0], params))) > 0.1


@pytest.mark.parametrize("seed", [2, 3, 5, 7])
def test_feedback_policy_reaches_the_same_optimum(seed):
    """Random small problems (agents on the ego's path, two modes), both policies solved cold
    from the same initial guess; seeds chosen so that keep-out constraints are active."""
    rng = np.random.default_rng(seed)
    kw = dict(horizon=Horizon(0.3, 6), a_max=2, modes=2, tol=1e-8, max_iter=300)
    fast = UASMPC(UASMPCConfig(policy="mode_controls", **kw))
    paper = UASMPC(UASMPCConfig(policy="feedback", **kw))
    n = 6
    ego = ego_at((0, 0), 0.0, 9.0)
    agents, preds = [], []
    for i in range(2):
        a = agent(f"a{i}", (rng.uniform(12, 30), rng.uniform(-2, 2)), (rng.uniform(0, 6), rng.uniform(-2, 2)))
        k = np.arange(1, n + 1)
        vel2 = a.velocity + rng.normal(0, 2, 2)
        means = np.stack([a.position + 0.3 * k[:, None] * a.velocity, a.position + 0.3 * k[:, None] * vel2])
        covs = np.broadcast_to(0.1 * np.eye(2), (2, n, 2, 2)).copy()
        agents.append(a)
        preds.append(GMMPrediction(a.agent_id, np.array([0.6, 0.4]), means, covs, 0.3))
    pos = 9.0 * 0.3 * np.arange(n + 1)[:, None] * np.array([1.0, 0.0])
    ref = ReferenceTrajectory(pos, np.diff(pos, axis=0) / 0.3, 0.3, 12, 9)
    inp = PlannerInput(ego, tuple(agents), tuple(preds), ref)
    pf, pp = fast.plan(inp, warm_start=False), paper.plan(inp, warm_start=False)
    assert pf.success and pp.success, (pf.status, pp.status)
    prob = fast._problem(inp)
    assert (fast._margins(prob, pf.controls @ prob.rot) < 1e-4).any()  # the constraints matter here
    assert pp.cost_terms["total"] == pytest.approx(pf.cost_terms["total"], rel=1e-4, abs=1e-6)
    assert np.allclose(pp.control, pf.control, atol=1e-3)
    assert np.allclose(pp.controls, pf.controls, atol=1e-2)


def test_iteration_limit_falls_back():
    """An iteration limit is a solver failure: the braking fallback (no previous plan), status
    'max_iter' with IPOPT's own message, no exception (the default ``at_limit='fallback'``)."""
    planner = UASMPC(UASMPCConfig(horizon=H, a_max=2, modes=2, max_iter=1))
    inp = _moving_scene(0, ego_at((0, 0), 0.0, 10.0))
    plan = planner.plan(inp, warm_start=False)
    assert plan.fallback == "brake" and not plan.success
    assert plan.status == "max_iter"
    assert plan.solver_message.startswith("Maximum_Iterations_Exceeded")
    assert plan.iterations == 1


def test_iteration_limit_drives_a_feasible_iterate():
    """With ``at_limit='iterate'`` an iteration limit is still not a convergence (success False,
    status 'max_iter' with IPOPT's own message), but the last iterate, which keeps out of every
    region here, is driven (no fallback) rather than the brake; the recorded-problem tests cover
    the violating case."""
    planner = UASMPC(UASMPCConfig(horizon=H, a_max=2, modes=2, max_iter=1, at_limit="iterate"))
    inp = _moving_scene(0, ego_at((0, 0), 0.0, 10.0))
    plan = planner.plan(inp, warm_start=False)
    assert plan.status == "max_iter" and not plan.success
    assert plan.solver_message.startswith("Maximum_Iterations_Exceeded")
    assert plan.iterations == 1
    prob = planner._problem(inp)
    assert planner._worst_margin(prob, plan.controls @ prob.rot) >= -planner.config.violation_tol
    assert plan.fallback == "none" and plan.violation <= planner.config.violation_tol
    # not the braking fallback's speed profile
    brake = 10.0 - planner.config.brake_decel * H.dt * np.arange(1, H.steps + 1)
    assert not np.allclose(np.linalg.norm(plan.controls[0], axis=1), brake, atol=1e-3)
    assert plan.cost_terms["total"] > 0 and np.isfinite(plan.solve_time_ms)


def test_warm_start_is_moved_into_the_velocity_box_and_rate_bound_step_by_step(small):
    """``_within_bounds`` equals the scalar rule applied step by step from v0 (each control
    clipped into [prev + accel_min dt, prev + accel_max dt], then into the velocity box), for
    every mode and component, on random plans far outside both."""
    cfg = small.config
    dt = cfg.horizon.dt
    rng = np.random.default_rng(4)
    for _ in range(20):
        u = rng.normal(0.0, 15.0, size=(cfg.modes, cfg.horizon.steps, 2))
        v0 = rng.normal(0.0, 10.0, size=2)
        got = small._within_bounds(u, v0)
        ref = u.copy()
        for c in range(2):
            for j in range(cfg.modes):
                prev = float(v0[c])
                for k in range(cfg.horizon.steps):
                    step = min(max(float(u[j, k, c]), prev + cfg.accel_min[c] * dt), prev + cfg.accel_max[c] * dt)
                    prev = min(max(step, cfg.v_min[c]), cfg.v_max[c])
                    ref[j, k, c] = prev
        np.testing.assert_array_equal(got, ref)
        assert np.all(got >= np.asarray(cfg.v_min)) and np.all(got <= np.asarray(cfg.v_max))


# ---------------------------------------------------------------------------- warm start shift
def _following(ego_x: float, ego_v: float, t: float) -> PlannerInput:
    """Long horizon (10 x 0.8 s): the ego on y = 0 wants 12 m/s behind a car doing 7 m/s that
    was 30 m ahead at t = 0 (one mode, variance growing along the horizon)."""
    lead_x = 30.0 + 7.0 * t
    car = agent("c", (lead_x, 0.0), (7.0, 0.0))
    k = np.arange(1, 11)
    means = np.stack([lead_x + 7.0 * 0.8 * k, np.zeros(10)], 1)[None]
    covs = np.broadcast_to((0.05 + 0.05 * k)[None, :, None, None] * np.eye(2), (1, 10, 2, 2)).copy()
    xs = ego_x + 12.0 * 0.8 * np.arange(11)
    pos = np.stack([xs, np.zeros(11)], 1)
    ref = ReferenceTrajectory(pos, np.diff(pos, axis=0) / 0.8, 0.8, 14.0, 12.0)
    return PlannerInput(ego_at((ego_x, 0.0), 0.0, ego_v), (car,), (GMMPrediction("c", np.ones(1), means, covs, 0.8),), ref)


def _iterations_following(solver: str, replan_period) -> tuple[int, list]:
    """Warm-started iterations over 60 re-plans 0.1 s apart (the first, cold, left out), the ego
    driving each plan's first control for 0.1 s; and the plans' first controls."""
    planner = UASMPC(UASMPCConfig(horizon=Horizon(0.8, 10), a_max=1, modes=1, solver=solver,
                                  replan_period=replan_period, infeasible="fallback"))
    x, v, total, controls = 0.0, 10.0, 0, []
    for step in range(60):
        plan = planner.plan(_following(x, v, 0.1 * step))
        assert plan.status == "solved"
        total += plan.iterations if step else 0
        controls.append(plan.control)
        v = float(plan.control[0])
        x += 0.1 * v
    return total, controls


@pytest.mark.parametrize("solver", ["fatrop", "ipopt"])
def test_a_warm_start_shifted_by_the_replan_period_converges_in_fewer_iterations(solver):
    """Re-planned every 0.1 s on 0.8 s steps, the previous plan moved on by 1/8 of a step, not
    by a whole one: the same car following takes at least a fifth fewer iterations (FATROP 310
    against 510, IPOPT 229 against 400 when measured) and drives the same (first controls
    within 0.05 m/s: both converge to the optimum to the solver's tolerance). A replan period
    of dt is the default shift exactly. Counted, never timed."""
    step, step_controls = _iterations_following(solver, None)
    replan, replan_controls = _iterations_following(solver, 0.1)
    assert replan <= 0.8 * step, (replan, step)
    np.testing.assert_allclose(np.array(replan_controls), np.array(step_controls), atol=0.05)
    same, same_controls = _iterations_following(solver, 0.8)
    assert same == step
    np.testing.assert_array_equal(np.array(same_controls), np.array(step_controls))


def test_top_modes_batched_equals_one_prediction_at_a_time():
    """The planner's batched mode selection (one batch per mode count) gives, per prediction,
    its M most probable modes in stable order (the top one repeated when it has fewer) and
    their renormalised weights, 0 for the repeats: mixed counts, ties and K < M."""
    from sumo_uasmpc.planning.uasmpc import _top_modes

    rng = np.random.default_rng(2)
    M, N = 3, 4
    preds = []
    for i, k in enumerate([1, 6, 2, 6, 3, 1, 6]):
        w = rng.uniform(0.1, 1.0, k)
        if k == 6:
            w[2] = w[4]  # a tie: the earlier mode first
        mus = rng.normal(size=(k, N, 2))
        covs = np.broadcast_to(np.eye(2), (k, N, 2, 2)) * rng.uniform(0.5, 2.0, (k, 1, 1, 1))
        preds.append(GMMPrediction(f"a{i}", w / w.sum(), mus, covs, 0.3))
    means, covs, probs = _top_modes(preds, M)
    for i, p in enumerate(preds):
        top = np.argsort(-p.weights, kind="stable")[:M]
        take = np.concatenate([top, np.repeat(top[:1], M - len(top))])
        np.testing.assert_array_equal(means[i], p.means[take])
        np.testing.assert_array_equal(covs[i], p.covs[take])
        want = np.zeros(M)
        want[:len(top)] = p.weights[top] / p.weights[top].sum()
        np.testing.assert_array_equal(probs[i], want)
