"""UA-SMPC solve-time benchmark: closed-loop-like sequences of warm-started solves.

    python benchmarks/planner.py                       # table over A, Xi, N (warm and cold)
    python benchmarks/planner.py --agents 8 --modes 3 --steps 10 --json   # one JSON line
    python benchmarks/planner.py --solver ipopt --agents 8 --modes 3 --steps 10 --json
    python benchmarks/planner.py --recorded            # recorded closed-loop problems: infeasible-step cost
    python benchmarks/planner.py --recorded --infeasible fallback --max-iter 20 --at-limit iterate
    python benchmarks/planner.py --recorded --infeasible fallback --at-limit iterate --chain-max-iter 15

Synthetic cells build the planner once (build time and keep-out kernel origin reported), then
run ``--solves`` consecutive plan() calls in a scene where A agents move at constant velocity
around the ego (lead and following cars in three lanes, oncoming traffic, crossing agents) and
the ego applies the first planned control each step. "warm" = warm start from the previous
solution (the default in closed loop); "cold" = the same sequence, each solve started from the
simple initial guesses. Size flags restrict the grid; with --json exactly one cell is run and
printed as one JSON line (warm, plus the same figures for the recorded problems when
``--recorded`` is given).

Times: ``solve`` is the wall time of the solver call (``Plan.solve_time_ms``); ``python`` is
the rest of ``plan()`` (its wall time minus the solver's): packing, margins, warm start, plan.
``--recorded`` replays ``tests/data/closed_loop_problems.npz`` (problems recorded from real
closed-loop episodes, consecutive steps per episode, warm-started in order) and reports the
median solve time and iterations of steps by status: the cost of an infeasible ('violation')
step against a feasible ('solved') one. Run it alone on the machine and note ``uptime``: the
numbers are wall times of single-threaded solves.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sumo_uasmpc.planning.uasmpc import UASMPC, UASMPCConfig  # noqa: E402
from sumo_uasmpc.types import (  # noqa: E402
    AgentState,
    EgoState,
    GMMPrediction,
    Horizon,
    PlannerInput,
    ReferenceTrajectory,
)

DT = 0.3  # [s]
SPEED = 10.0  # [m/s] ego desired speed
RECORDED = ROOT / "tests" / "data" / "closed_loop_problems.npz"


def make_agents(count: int, seed: int) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """Initial (position [m], velocity [m/s], length [m]) of ``count`` agents around the ego."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(count):
        kind = i % 4
        if kind == 0:  # same lane, ahead, slower
            pos, vel = np.array([20.0 + 15.0 * i + rng.uniform(0, 5), 0.0]), np.array([rng.uniform(4, 8), 0.0])
        elif kind == 1:  # neighbour lane, overtaking or being overtaken
            pos = np.array([rng.uniform(-20, 40), 3.5 * rng.choice([-1, 1])])
            vel = np.array([rng.uniform(6, 13), 0.0])
        elif kind == 2:  # oncoming, two lanes over
            pos, vel = np.array([rng.uniform(60, 120), -7.0]), np.array([-rng.uniform(8, 12), 0.0])
        else:  # crossing at a junction ahead
            pos = np.array([rng.uniform(35, 70), -rng.uniform(20, 40)])
            vel = np.array([0.0, rng.uniform(3, 7)])
        out.append((pos, vel, rng.uniform(4.0, 5.5)))
    return out


def prediction(aid: str, pos: np.ndarray, vel: np.ndarray, modes: int, steps: int) -> GMMPrediction:
    """Mode 0 constant velocity; further modes alternately faster/slower and veering by
    +-0.05 rad per mode (what a learned predictor's modes typically look like); variance
    growing with k."""
    k = np.arange(1, steps + 1)
    means, weights = [], []
    for m in range(modes):
        sign, size = (-1) ** m, (m + 1) // 2
        ang = 0.05 * size * sign
        c, s = np.cos(ang), np.sin(ang)
        v = (1.0 + 0.2 * size * sign) * np.array([c * vel[0] - s * vel[1], s * vel[0] + c * vel[1]])
        means.append(pos + DT * k[:, None] * v)
        weights.append(0.5**m)
    covs = np.broadcast_to((0.05 + 0.03 * k)[None, :, None, None] * np.eye(2), (modes, steps, 2, 2)).copy()
    w = np.array(weights)
    return GMMPrediction(aid, w / w.sum(), np.stack(means), covs, DT)


def reference(ego_pos: np.ndarray, steps: int) -> ReferenceTrajectory:
    """Straight lane y = 0 at SPEED, starting at the ego's projection on it."""
    xs = ego_pos[0] + SPEED * DT * np.arange(steps + 1)
    pos = np.stack([xs, np.zeros_like(xs)], 1)
    return ReferenceTrajectory(pos, np.diff(pos, axis=0) / DT, DT, SPEED + 3, SPEED)


def _timed_plan(planner: UASMPC, inp: PlannerInput, warm: bool) -> tuple:
    """(plan, solver wall [ms], Python share [ms]) of one plan() call."""
    t0 = time.perf_counter()
    plan = planner.plan(inp, warm_start=warm)
    wall = time.perf_counter() - t0
    return plan, plan.solve_time_ms, 1e3 * (wall - planner.last_solver_seconds)


def _stats(times: list[float], iters: list[int], python: list[float]) -> dict:
    return {
        "median_ms": float(np.median(times)) if times else float("nan"),
        "p95_ms": float(np.percentile(times, 95)) if times else float("nan"),
        "median_iterations": float(np.median(iters)) if iters else float("nan"),
        "python_ms": float(np.median(python)) if python else float("nan"),
        "count": len(times),
    }


def run_cell(agents: int, modes: int, steps: int, policy: str, solves: int, warm: bool, seed: int = 0,
             solver: str = "fatrop") -> dict:
    """Build once, then ``solves`` consecutive closed-loop solves; returns timing statistics."""
    t0 = time.perf_counter()
    planner = UASMPC(UASMPCConfig(horizon=Horizon(DT, steps), a_max=max(agents, 1), modes=modes, policy=policy,
                                  solver=solver))
    build_s = time.perf_counter() - t0
    init = make_agents(agents, seed)
    ego = EgoState(np.zeros(2), np.array([SPEED, 0.0]), 0.0, SPEED)
    times, iters, python, statuses = [], [], [], []
    fallbacks = 0
    for step in range(solves):
        t = step * DT
        states = tuple(
            AgentState(f"a{i}", p + t * v, v, float(np.arctan2(v[1], v[0])), float(np.linalg.norm(v)), L, 1.8)
            for i, (p, v, L) in enumerate(init)
        )
        preds = tuple(prediction(a.agent_id, a.position, a.velocity, modes, steps) for a in states)
        plan, ms, py = _timed_plan(planner, PlannerInput(ego, states, preds, reference(ego.position, steps)), warm)
        times.append(ms)
        iters.append(plan.iterations)
        python.append(py)
        statuses.append(plan.status)
        fallbacks += plan.fallback != "none"
        v = plan.control
        sp = float(np.linalg.norm(v))
        heading = float(np.arctan2(v[1], v[0])) if sp > 0.2 else ego.heading
        ego = EgoState(ego.position + DT * v, v, heading, sp)
    assert planner.build_count == 1
    kernel = planner.kernel
    out = {"agents": agents, "modes": modes, "steps": steps, "policy": policy, "solver": solver, "warm": warm,
           "solves": solves}
    out.update(_stats(times, iters, python))
    out.update({
        "violations": statuses.count("violation"),
        "fallbacks": fallbacks,
        "build_s": build_s,
        "kernel": kernel.origin if kernel else "none",
        "kernel_s": kernel.seconds if kernel else 0.0,
    })
    return out


def run_recorded(solver: str, path: Path = RECORDED, infeasible: str = "least_violation", max_iter: int = 100,
                 at_limit: str = "fallback", chain_max_iter: int | None = None) -> dict:
    """Replay the recorded closed-loop problems: ``warm`` = each episode's consecutive steps in
    order, warm-started as in closed loop (the first step of each chain is left out, it starts
    cold); ``cold`` = every problem after a reset. Solve time, iterations and Python share by
    status, and the median cost of an infeasible ('violation') step over a feasible one.
    ``infeasible``, ``max_iter``, ``at_limit`` and ``chain_max_iter`` as ``UASMPCConfig``'s; with
    'fallback' the steps are also grouped by outcome ('driven': the solver's plan, 'fallback': shifted or brake) and
    ``fallback_over_solved`` is the median cost of a fallback step over a solved one."""
    sys.path.insert(0, str(path.parent))
    from make_closed_loop_problems import chains as episode_chains, unpack  # the fixture's own readers

    data = dict(np.load(path))
    info = data["ref_info"]
    planner = UASMPC(UASMPCConfig(horizon=Horizon(float(info[0, 0]), data["ref_velocities"].shape[1]),
                                  solver=solver, infeasible=infeasible, max_iter=max_iter,
                                  at_limit=at_limit, chain_max_iter=chain_max_iter))
    chains = episode_chains(data)
    out = {"solver": solver, "infeasible": infeasible, "max_iter": max_iter, "at_limit": at_limit,
           "chain_max_iter": chain_max_iter, "problems": int(len(data["ego"]))}
    for mode in ("warm", "cold"):
        by_status: dict[str, tuple[list, list, list]] = {}
        by_outcome: dict[str, tuple[list, list, list]] = {}
        for chain in chains:
            planner.reset()
            for n, i in enumerate(chain):
                if mode == "cold":
                    planner.reset()
                plan, ms, py = _timed_plan(planner, unpack(data, i), mode == "warm")
                if mode == "warm" and n == 0:
                    continue
                outcome = "driven" if plan.fallback == "none" else "fallback"
                for lists in (by_status.setdefault(plan.status, ([], [], [])),
                              by_outcome.setdefault(outcome, ([], [], []))):
                    for target, value in zip(lists, (ms, plan.iterations, py)):
                        target.append(value)
        res = {status: _stats(*lists) for status, lists in sorted(by_status.items())}
        res["by_outcome"] = {k: _stats(*lists) for k, lists in sorted(by_outcome.items())}
        if "solved" in res and "fallback" in res["by_outcome"]:
            res["fallback_over_solved"] = res["by_outcome"]["fallback"]["median_ms"] / res["solved"]["median_ms"]
        if "solved" in res and "violation" in res:
            res["violation_over_solved"] = res["violation"]["median_ms"] / res["solved"]["median_ms"]
            res["violation_over_solved_iterations"] = (res["violation"]["median_iterations"]
                                                       / res["solved"]["median_iterations"])
        out[mode] = res
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--agents", type=int, help="neighbours A (default: grid 0, 2, 4, 8, 16)")
    ap.add_argument("--modes", type=int, help="modes Xi (default: grid 1, 3, 5)")
    ap.add_argument("--steps", type=int, help="horizon steps N (default: grid 10, 20)")
    ap.add_argument("--policy", default="mode_controls", choices=["mode_controls", "feedback"])
    ap.add_argument("--solver", default="fatrop", choices=["ipopt", "fatrop"],
                    help="default: fatrop, the closed loop's default (planner.solver)")
    ap.add_argument("--solves", type=int, default=30, help="consecutive solves per cell (>= 30)")
    ap.add_argument("--json", action="store_true", help="one cell, one JSON line (warm start)")
    ap.add_argument("--cold", action="store_true", help="with --json: cold instead of warm starts")
    ap.add_argument("--recorded", action="store_true",
                    help="replay the recorded closed-loop problems (cost of infeasible steps)")
    ap.add_argument("--infeasible", default="least_violation", choices=["least_violation", "fallback"],
                    help="with --recorded: the planner's infeasible policy (the closed loop's is fallback)")
    ap.add_argument("--max-iter", type=int, default=100, help="with --recorded: the solver's iteration limit")
    ap.add_argument("--at-limit", default="fallback", choices=["fallback", "iterate"],
                    help="with --recorded: what a step at the iteration limit drives")
    ap.add_argument("--chain-max-iter", type=int, default=None,
                    help="with --recorded: the iteration limit of a solve after a step without a feasible plan")
    args = ap.parse_args(argv)
    if args.max_iter < 1:
        ap.error("--max-iter must be >= 1")
    if args.chain_max_iter is not None and not 1 <= args.chain_max_iter <= args.max_iter:
        ap.error("--chain-max-iter must be in [1, --max-iter]")
    if args.recorded and not args.json and args.agents is None:
        print(json.dumps(run_recorded(args.solver, infeasible=args.infeasible, max_iter=args.max_iter,
                                         at_limit=args.at_limit, chain_max_iter=args.chain_max_iter)))
        return 0
    grid_a = [args.agents] if args.agents is not None else [0, 2, 4, 8, 16]
    grid_m = [args.modes] if args.modes is not None else [1, 3, 5]
    grid_n = [args.steps] if args.steps is not None else [10, 20]
    if args.json:
        if len(grid_a) * len(grid_m) * len(grid_n) != 1:
            ap.error("--json needs --agents, --modes and --steps")
        out = run_cell(grid_a[0], grid_m[0], grid_n[0], args.policy, args.solves, not args.cold, solver=args.solver)
        if args.recorded:
            out["recorded"] = run_recorded(args.solver, infeasible=args.infeasible, max_iter=args.max_iter,
                                           at_limit=args.at_limit, chain_max_iter=args.chain_max_iter)
        print(json.dumps(out))
        return 0
    print(f"UA-SMPC solve time [ms], solver={args.solver}, policy={args.policy}, "
          f"{args.solves} consecutive closed-loop solves per cell; py = Python share of plan() [ms]")
    print(f"{'A':>3} {'Xi':>3} {'N':>3} | {'warm med':>8} {'p95':>7} {'it':>4} {'py':>5} | "
          f"{'cold med':>8} {'p95':>7} {'it':>4} | {'viol':>4} {'fb':>3} {'build s':>7}")
    for n in grid_n:
        for m in grid_m:
            for a in grid_a:
                w = run_cell(a, m, n, args.policy, args.solves, True, solver=args.solver)
                c = run_cell(a, m, n, args.policy, args.solves, False, solver=args.solver)
                print(
                    f"{a:>3} {m:>3} {n:>3} | {w['median_ms']:>8.1f} {w['p95_ms']:>7.1f} {w['median_iterations']:>4.0f} "
                    f"{w['python_ms']:>5.2f} | {c['median_ms']:>8.1f} {c['p95_ms']:>7.1f} {c['median_iterations']:>4.0f} | "
                    f"{w['violations'] + c['violations']:>4} {w['fallbacks'] + c['fallbacks']:>3} {w['build_s']:>7.2f}",
                    flush=True,
                )
    rec = run_recorded(args.solver)["warm"]
    if "solved" in rec and "violation" in rec:
        print(f"infeasible-step cost, recorded closed-loop problems warm-started: violation "
              f"{rec['violation']['median_ms']:.1f} ms ({rec['violation']['median_iterations']:.0f} it, "
              f"n={rec['violation']['count']}) vs solved {rec['solved']['median_ms']:.1f} ms "
              f"({rec['solved']['median_iterations']:.0f} it, n={rec['solved']['count']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
