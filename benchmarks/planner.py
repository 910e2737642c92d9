"""UA-SMPC solve-time benchmark: closed-loop-like sequences of warm-started solves.

    python benchmarks/planner.py                       # table over A, Xi, N (warm and cold)
    python benchmarks/planner.py --agents 8 --modes 3 --steps 10 --json   # one JSON line
    python benchmarks/planner.py --policy feedback --agents 8 --modes 3 --steps 10

Each cell builds the NLP once (build time reported), then runs ``--solves`` consecutive plan()
calls in a scene where A agents move at constant velocity around the ego (lead and following
cars in three lanes, oncoming traffic, crossing agents) and the ego applies the first planned
control each step. "warm" = warm start from the previous solution (the default in closed loop);
"cold" = the same sequence, each solve started from the simple initial guesses. Size flags
restrict the grid; with --json exactly one cell is run and printed as one JSON line.
Run it alone on the machine: the numbers are wall times of single-threaded solves.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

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


def run_cell(agents: int, modes: int, steps: int, policy: str, solves: int, warm: bool, seed: int = 0) -> dict:
    """Build once, then ``solves`` consecutive closed-loop solves; returns timing statistics."""
    t0 = time.perf_counter()
    planner = UASMPC(UASMPCConfig(horizon=Horizon(DT, steps), a_max=max(agents, 1), modes=modes, policy=policy))
    build_s = time.perf_counter() - t0
    init = make_agents(agents, seed)
    ego = EgoState(np.zeros(2), np.array([SPEED, 0.0]), 0.0, SPEED)
    times, iters, fallbacks = [], [], 0
    for step in range(solves):
        t = step * DT
        states = tuple(
            AgentState(f"a{i}", p + t * v, v, float(np.arctan2(v[1], v[0])), float(np.linalg.norm(v)), L, 1.8)
            for i, (p, v, L) in enumerate(init)
        )
        preds = tuple(prediction(a.agent_id, a.position, a.velocity, modes, steps) for a in states)
        plan = planner.plan(PlannerInput(ego, states, preds, reference(ego.position, steps)), warm_start=warm)
        times.append(plan.solve_time_ms)
        iters.append(plan.iterations)
        fallbacks += plan.fallback != "none"
        v = plan.control
        sp = float(np.linalg.norm(v))
        heading = float(np.arctan2(v[1], v[0])) if sp > 0.2 else ego.heading
        ego = EgoState(ego.position + DT * v, v, heading, sp)
    assert planner.build_count == 1
    return {
        "agents": agents,
        "modes": modes,
        "steps": steps,
        "policy": policy,
        "warm": warm,
        "solves": solves,
        "median_ms": float(np.median(times)),
        "p95_ms": float(np.percentile(times, 95)),
        "median_iterations": float(np.median(iters)),
        "fallbacks": fallbacks,
        "build_s": build_s,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--agents", type=int, help="neighbours A (default: grid 0, 2, 4, 8, 16)")
    ap.add_argument("--modes", type=int, help="modes Xi (default: grid 1, 3, 5)")
    ap.add_argument("--steps", type=int, help="horizon steps N (default: grid 10, 20)")
    ap.add_argument("--policy", default="mode_controls", choices=["mode_controls", "feedback"])
    ap.add_argument("--solves", type=int, default=30, help="consecutive solves per cell (>= 30)")
    ap.add_argument("--json", action="store_true", help="one cell, one JSON line (warm start)")
    ap.add_argument("--cold", action="store_true", help="with --json: cold instead of warm starts")
    args = ap.parse_args(argv)
    grid_a = [args.agents] if args.agents is not None else [0, 2, 4, 8, 16]
    grid_m = [args.modes] if args.modes is not None else [1, 3, 5]
    grid_n = [args.steps] if args.steps is not None else [10, 20]
    if args.json:
        if len(grid_a) * len(grid_m) * len(grid_n) != 1:
            ap.error("--json needs --agents, --modes and --steps")
        print(json.dumps(run_cell(grid_a[0], grid_m[0], grid_n[0], args.policy, args.solves, not args.cold)))
        return 0
    print(f"UA-SMPC solve time [ms], policy={args.policy}, {args.solves} consecutive closed-loop solves per cell")
    print(f"{'A':>3} {'Xi':>3} {'N':>3} | {'warm med':>8} {'p95':>7} {'it':>4} | {'cold med':>8} {'p95':>7} {'it':>4} | {'fb':>3} {'build s':>7}")
    for n in grid_n:
        for m in grid_m:
            for a in grid_a:
                w = run_cell(a, m, n, args.policy, args.solves, True)
                c = run_cell(a, m, n, args.policy, args.solves, False)
                print(
                    f"{a:>3} {m:>3} {n:>3} | {w['median_ms']:>8.1f} {w['p95_ms']:>7.1f} {w['median_iterations']:>4.0f} | "
                    f"{c['median_ms']:>8.1f} {c['p95_ms']:>7.1f} {c['median_iterations']:>4.0f} | "
                    f"{w['fallbacks'] + c['fallbacks']:>3} {w['build_s']:>7.2f}",
                    flush=True,
                )
    return 0


if __name__ == "__main__":
    sys.exit(main())
