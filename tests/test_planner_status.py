"""One status vocabulary for both solvers, and interrupts that are never solver failures:
a real SIGINT sent to the process in the middle of a real solve."""

from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np
import pytest

from sumo_uasmpc.planning.status import (
    FATROP_FLAGS,
    SignalGuard,
    SolveInterrupted,
    fatrop_status,
    ipopt_status,
)
from sumo_uasmpc.planning.uasmpc import UASMPC, UASMPCConfig
from sumo_uasmpc.types import (
    PLAN_STATUSES,
    AgentState,
    GMMPrediction,
    Horizon,
    Plan,
    PlannerInput,
    ReferenceTrajectory,
)
from test_uasmpc import _moving_scene, agent, cv_prediction, ego_at, straight_ref


def test_solver_codes_map_onto_the_vocabulary():
    assert ipopt_status("Solve_Succeeded") == ipopt_status("Solved_To_Acceptable_Level") == "solved"
    assert ipopt_status("Maximum_Iterations_Exceeded") == "max_iter"
    assert ipopt_status("Maximum_CpuTime_Exceeded") == "time_limit"
    assert ipopt_status("Infeasible_Problem_Detected") == "infeasible"
    assert ipopt_status("Search_Direction_Becomes_Too_Small") == "stalled"
    for raw in ("Restoration_Failed", "Invalid_Number_Detected", "NonIpopt_Exception_Thrown", "something new"):
        assert ipopt_status(raw) == "numerical_error"
    names = {fatrop_status(i)[1]: fatrop_status(i)[0] for i in range(len(FATROP_FLAGS))}
    assert names["Success"] == names["StopAtAcceptablePoint"] == "solved"
    assert names["MaxIterExceeded"] == "max_iter" and names["LocalInfeasibility"] == "infeasible"
    assert names["StopAtTinyStep"] == "stalled"
    assert names["ErrorInStepComputation"] == "numerical_error"
    assert fatrop_status(-1) == ("numerical_error", "exception (-1)")
    assert set(names.values()) <= set(PLAN_STATUSES)


def test_plan_accepts_only_the_vocabulary():
    kw = dict(control=np.zeros(2), positions=np.zeros((1, 11, 2)), controls=np.zeros((1, 10, 2)),
              mode_weights=np.ones(1), success=True, fallback="none", iterations=3, solve_time_ms=1.0)
    assert Plan(status="solved", **kw).violation == 0.0
    with pytest.raises(ValueError, match="Plan.status"):
        Plan(status="Solve_Succeeded", **kw)
    with pytest.raises(ValueError, match="Plan.violation"):
        Plan(status="violation", violation=-1.0, **kw)


@pytest.mark.parametrize("solver", ["ipopt", "fatrop"])
def test_iteration_limit_is_max_iter_for_both_solvers(solver):
    for at_limit, fallback in (("fallback", "brake"), ("iterate", "none")):
        planner = UASMPC(UASMPCConfig(horizon=Horizon(0.3, 10), a_max=2, modes=2, max_iter=1, solver=solver,
                                      at_limit=at_limit))
        plan = planner.plan(_moving_scene(0, ego_at((0, 0), 0.0, 10.0)), warm_start=False)
        # the scene leaves room: with 'iterate' the last iterate keeps out and is driven (not a success)
        assert plan.status == "max_iter" and plan.fallback == fallback and not plan.success
        assert plan.solver_message.split(";")[0] in ("Maximum_Iterations_Exceeded", "fatrop: MaxIterExceeded")


@pytest.mark.parametrize("solver", ["ipopt", "fatrop"])
def test_many_plans_one_build(solver):
    """A 40-step closed loop around moving agents: built once, every step planned."""
    planner = UASMPC(UASMPCConfig(horizon=Horizon(0.3, 10), a_max=4, modes=2, solver=solver))
    ego = ego_at((0, 0), 0.0, 10.0)
    for step in range(40):
        plan = planner.plan(_moving_scene(step, ego))
        assert plan.status in PLAN_STATUSES and plan.fallback == "none", plan.solver_message
        v = plan.control
        ego = ego_at(ego.position + 0.3 * v, float(np.arctan2(v[1], v[0])), float(np.linalg.norm(v)))
    assert planner.build_count == 1


def slow_problem(solver: str):
    """A planner and an input whose cold solve runs for a quarter of a second or more (tight
    tolerance, 960 keep-out rows), so that a signal sent after 20 ms lands inside the solve."""
    n, dt = 20, 0.3
    planner = UASMPC(UASMPCConfig(horizon=Horizon(dt, n), a_max=12, modes=4, tol=1e-14,
                                  max_iter=200 if solver == "fatrop" else 3000, max_cpu_time=60.0, solver=solver))
    ego = ego_at((0, 0), 0.0, 10.0)
    k = np.arange(1, n + 1)
    agents, preds = [], []
    for i in range(12):
        a = agent(f"a{i}", (12.0 + 9.0 * i, 3.5 * ((i % 3) - 1)), (4.0 + (i % 4), 0.3 * ((i % 5) - 2)))
        vels = [a.velocity, 0.5 * a.velocity, 1.4 * a.velocity, np.array([a.velocity[0], 1.5])]
        means = np.stack([a.position + dt * k[:, None] * v for v in vels])
        covs = np.broadcast_to((0.05 + 0.03 * k)[None, :, None, None] * np.eye(2), (4, n, 2, 2)).copy()
        agents.append(a)
        preds.append(GMMPrediction(a.agent_id, np.array([0.65, 0.2, 0.1, 0.05]), means, covs, dt))
    pos = np.stack([10.0 * dt * np.arange(n + 1), np.zeros(n + 1)], 1)
    ref = ReferenceTrajectory(pos, np.diff(pos, axis=0) / dt, dt, 13.0, 10.0)
    return planner, PlannerInput(ego, tuple(agents), tuple(preds), ref)


def interrupt_after(delay: float, sig: int, handler, call):
    """Run ``call()`` with ``handler`` installed for ``sig`` and the signal sent to the process
    ``delay`` seconds in; returns (exception raised by call or None, seconds until it returned).
    The timer is always joined before the old handler is restored, so no signal leaks out."""
    old = signal.signal(sig, handler)
    timer = threading.Timer(delay, os.kill, (os.getpid(), sig))
    raised, t0 = None, time.perf_counter()
    try:
        timer.start()
        try:
            call()
        except BaseException as exc:  # noqa: BLE001 - returned to the test for its assertions
            raised = exc
        elapsed = time.perf_counter() - t0
        timer.join()
        time.sleep(0.01)  # a late signal is handled here, by the test's handler
    finally:
        signal.signal(sig, old)
    return raised, elapsed


@pytest.mark.parametrize("solver", ["ipopt", "fatrop"])
def test_sigint_during_a_solve_raises_solve_interrupted(solver):
    """SIGINT from another thread 20 ms into a solve: plan() raises SolveInterrupted (a
    KeyboardInterrupt); IPOPT stops at once, FATROP finishes its solve first. The planner is
    intact afterwards."""
    planner, inp = slow_problem(solver)
    hits = []

    def handler(signum, frame):  # what Python's default handler does, counted
        hits.append(signum)
        raise KeyboardInterrupt

    old = signal.getsignal(signal.SIGINT)
    raised, elapsed = interrupt_after(0.02, signal.SIGINT, handler, lambda: planner.plan(inp, warm_start=False))
    assert isinstance(raised, SolveInterrupted), raised
    assert hits == [signal.SIGINT]
    assert isinstance(raised, KeyboardInterrupt) and isinstance(raised.__cause__, KeyboardInterrupt)
    assert signal.getsignal(signal.SIGINT) is old
    # nothing was recorded as a failed step: no previous plan, no warm start from it
    assert planner._prev_plan is None and planner._prev_sol is None and planner.build_count == 1
    if solver == "ipopt":  # stopped inside the solve, not at its end (counted, not timed)
        done = planner._backend.built.cold_solver.stats()["iter_count"]
        assert done < planner.plan(inp, warm_start=False).iterations
    small = UASMPC(UASMPCConfig(horizon=Horizon(0.3, 10), a_max=2, modes=2, solver=solver))
    assert small.plan(_moving_scene(0, ego_at((0, 0), 0.0, 10.0))).status == "solved"


def test_other_handler_exceptions_propagate_unchanged():
    """A SIGTERM handler that raises (e.g. to exit with 143) is re-raised as is after the solve."""

    class Terminate(Exception):
        pass

    def handler(signum, frame):
        raise Terminate("SIGTERM")

    planner, inp = slow_problem("ipopt")
    raised, _ = interrupt_after(0.02, signal.SIGTERM, handler, lambda: planner.plan(inp, warm_start=False))
    assert isinstance(raised, Terminate)
    assert planner._backend.built.cold_solver.stats()["return_status"] == "NonIpopt_Exception_Thrown"


def test_signal_guard_restores_handlers_and_ignores_quiet_handlers():
    seen = []

    def quiet(signum, frame):  # a handler that only records (does not raise): the solve goes on
        seen.append(signum)

    old = signal.signal(signal.SIGINT, quiet)
    try:
        with SignalGuard() as guard:
            assert signal.getsignal(signal.SIGINT) is not quiet
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.01)
        assert signal.getsignal(signal.SIGINT) is quiet
        assert seen == [signal.SIGINT] and guard.raised is None
        guard.reraise()  # nothing to raise
    finally:
        signal.signal(signal.SIGINT, old)


def test_start_inside_a_region_is_reported_in_the_message():
    planner = UASMPC(UASMPCConfig(horizon=Horizon(0.3, 10), a_max=1, modes=1, infeasible="fallback"))
    ego = ego_at((0, 0), 0.0, 8.0)
    blocker = AgentState("b", np.array([2.0, 0.0]), np.zeros(2), 0.0, 0.0, 4.5, 1.8)
    plan = planner.plan(PlannerInput(ego, (blocker,), (cv_prediction(blocker, 0.05),), straight_ref((0, 0), 0.0, 8.0)))
    assert plan.status == "violation" and plan.fallback == "brake"
    assert plan.solver_message.startswith("Solve_Succeeded; keep-out violated by")
    assert plan.solver_message.endswith("start inside keep-out of agent 'b'")


def test_warm_start_multipliers_shift_one_step_and_follow_their_agent():
    """IPOPT's dual warm start: step k of the new plan takes step k + 1 of the old one (the last
    repeated), a neighbour's keep-out multipliers move with it to its new slot, a new
    neighbour starts at zero."""
    from sumo_uasmpc.planning._nlp import NLPLayout
    from sumo_uasmpc.planning._solvers import IpoptBackend, StepData

    cfg = UASMPCConfig(horizon=Horizon(0.3, 6), a_max=3, modes=2)
    backend = IpoptBackend(cfg)
    lay = backend.layout
    rng = np.random.default_rng(1)
    prev = {"lam_x": rng.normal(size=NLPLayout.size(lay.x)), "lam_g": rng.normal(size=NLPLayout.size(lay.g)),
            "slots": {"a": 0, "b": 1, "c": 2}}
    step = StepData(None, None, None, None, None, None, None, {"b": 0, "c": 2, "d": 1}, None)
    lam_x, lam_g = backend._duals(prev, step)
    old_coll, new_coll = NLPLayout.get(prev["lam_g"], lay.g, "coll"), NLPLayout.get(lam_g, lay.g, "coll")
    assert np.array_equal(new_coll[:, 0, :-1], old_coll[:, 1, 1:])  # b: slot 1 -> 0, one step on
    assert np.array_equal(new_coll[:, 0, -1], old_coll[:, 1, -1])  # the last step repeated
    assert np.array_equal(new_coll[:, 2, :-1], old_coll[:, 2, 1:])  # c kept its slot
    assert np.all(new_coll[:, 1] == 0)  # d is new
    old_s, new_s = NLPLayout.get(prev["lam_x"], lay.x, "S"), NLPLayout.get(lam_x, lay.x, "S")
    assert np.array_equal(new_s[:, 0, :-1], old_s[:, 1, 1:]) and np.all(new_s[:, 1] == 0)
    old_u, new_u = NLPLayout.get(prev["lam_x"], lay.x, "U"), NLPLayout.get(lam_x, lay.x, "U")
    assert np.array_equal(NLPLayout.get(lam_x, lay.x, "u0"), old_u[0, 0])  # new u_0 <- old u_1 of mode 0
    assert np.array_equal(new_u[:, :-1], old_u[:, 1:]) and np.array_equal(new_u[:, -1], old_u[:, -1])
    old_dyn, new_dyn = NLPLayout.get(prev["lam_g"], lay.g, "dyn"), NLPLayout.get(lam_g, lay.g, "dyn")
    assert np.array_equal(new_dyn[:, :-1], old_dyn[:, 1:])
    old_acc = NLPLayout.get(prev["lam_g"], lay.g, "accU")
    assert np.array_equal(NLPLayout.get(lam_g, lay.g, "acc0"), old_acc[0, 0])
    assert np.array_equal(NLPLayout.get(lam_g, lay.g, "accU")[:, :-1], old_acc[:, 1:])


@pytest.mark.parametrize("solver, rescue, extra", [("fatrop", "ipopt", "fatrop_extra"), ("ipopt", "fatrop", "ipopt_extra")])
def test_the_rescue_solver_plans_a_step_the_first_stopped_on(solver, rescue, extra):
    """The first solver is held to 2 iterations (its own options), the rescue solver is not:
    without a rescue the step brakes; with one it is solved, and its plan is exactly the rescue
    solver's own cold solve from the same start (the first solver's time and iterations are
    added); where both fail the first solver's status stands."""
    base = dict(horizon=Horizon(0.3, 10), a_max=2, modes=2, solver=solver, **{extra: (("max_iter", 2),)})
    inp = _moving_scene(0, ego_at((0, 0), 0.0, 10.0))
    alone = UASMPC(UASMPCConfig(**base)).plan(inp, warm_start=False)
    assert alone.status == "max_iter" and alone.fallback == "brake"
    rescued = UASMPC(UASMPCConfig(**base, rescue=rescue)).plan(inp, warm_start=False)
    reference = UASMPC(UASMPCConfig(horizon=base["horizon"], a_max=2, modes=2, solver=rescue)).plan(inp, warm_start=False)
    assert rescued.status == reference.status == "solved" and rescued.fallback == "none" and rescued.success
    np.testing.assert_allclose(rescued.controls, reference.controls, atol=1e-9)
    assert rescued.iterations == reference.iterations + alone.iterations and "rescued by " + rescue in rescued.solver_message
    both_fail = UASMPC(UASMPCConfig(**{**base, "max_iter": 1}, rescue=rescue)).plan(inp, warm_start=False)
    assert both_fail.status == "max_iter" and both_fail.fallback == "brake" and "rescue failed" in both_fail.solver_message


def test_rescue_must_be_the_other_solver():
    with pytest.raises(ValueError, match="rescue"):
        UASMPCConfig(solver="fatrop", rescue="fatrop")
    with pytest.raises(ValueError, match="rescue"):
        UASMPCConfig(solver="ipopt", rescue="newton")
