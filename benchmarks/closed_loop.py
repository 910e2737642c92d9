"""Per-step time split of the closed loop on a scenario (default: configs/default.yaml).

    python benchmarks/closed_loop.py [CONFIG] [--set key=value ...] [--dense [LAYOUT-MANEUVER]] [--json]

Prints median and p95 [ms] of each part of a step (observation, prediction, planning with the
reference, SUMO inject + step), their sum, planning split into the solver calls and the Python
around them (``plan_solver``, ``plan_python``), the mean whole step from the episode's wall time
(which also includes logging), the neighbour counts and the real-time factor (0.1 s steps).
``--dense`` runs the same config on a standard-suite layout generated at high density instead
(default ``highway_merge-merge``: a 1-lane ramp onto a 2-lane motorway, the only suite layout
whose high-density episode gives the planner at least 6 neighbours on average, the number the
project's speed targets are stated for; the output reports it as ``planned_mean``.
``arterial-left``, two lanes each way with turn lanes, has more neighbours in view but plans
around 5.3-5.9 of them).
Not a test: wall time on a shared 2-core machine is noisy; run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from sumo_uasmpc.config import load_config  # noqa: E402
from sumo_uasmpc.sim.loop import run_episode  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("config", nargs="?", type=Path, default=ROOT / "configs" / "default.yaml")
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    parser.add_argument("--dense", nargs="?", const="highway_merge-merge", default=None,
                        metavar="LAYOUT-MANEUVER", help="a suite layout at high density (default highway_merge-merge)")
    parser.add_argument("--seed", type=int, default=0, help="traffic seed of the --dense scenario")
    parser.add_argument("--json", action="store_true", help="one JSON line")
    args = parser.parse_args()

    overrides = args.overrides + ["logging.progress=false"]
    with tempfile.TemporaryDirectory(prefix="bench_cl_") as tmp:
        if args.dense:
            from sumo_uasmpc.scenarios import ScenarioSpec, generate_scenario

            layout, _, maneuver = args.dense.partition("-")
            folder = Path(tmp) / f"{layout}-{maneuver}-high"
            generate_scenario(ScenarioSpec(layout, maneuver, "high", args.seed), folder)
            overrides += ["scenario.name=null", f"scenario.dir={folder}"]
        cfg = load_config(args.config, overrides)
        _report(cfg, args)


def _report(cfg, args) -> None:
    # run once so the expert is cached and its time is not in the figures
    result = run_episode(cfg)
    steps = result.steps.iloc[:-1]  # the last row is the final state, without a plan
    parts = {
        "observe": steps["observe_ms"], "predict": steps["predict_ms"],
        "plan": steps["plan_ms"], "sumo": steps["sumo_ms"],
    }
    parts["sum"] = sum(parts.values())
    # inside "plan": the solver calls, and the Python around them (rules, reference, set-up)
    parts["plan_solver"] = steps["solve_ms"]
    parts["plan_python"] = steps["plan_ms"] - steps["solve_ms"]
    mean_step = 1e3 * result.summary["wall_time_s"] / max(len(steps), 1)
    row = {k: (float(np.median(v)), float(np.percentile(v, 95))) for k, v in parts.items()}
    out = {
        "steps": len(steps),
        "termination": result.termination,
        "agents_median": float(steps["n_agents"].median()),
        "agents_max": int(steps["n_agents"].max()),
        "planned_mean": float(steps["n_planned"].mean()),
        "scenario": cfg.scenario.dir.name if cfg.scenario.dir else (cfg.scenario.name or "net"),
        "step_mean_ms_incl_logging": mean_step,
        "real_time_factor": result.summary["real_time_factor"],
        **{f"{k}_median_ms": v[0] for k, v in row.items()},
        **{f"{k}_p95_ms": v[1] for k, v in row.items()},
    }
    # steps with a full neighbour set, the size the speed target is stated at
    full = steps["n_agents"] >= 8
    if full.any():
        out["sum_median_ms_at_8_agents"] = float(np.median(parts["sum"][full]))
    if args.json:
        print(json.dumps(out))
        return
    print(f"{out['scenario']}: {len(steps)} steps ({result.termination}), neighbours median "
          f"{out['agents_median']:.0f} max {out['agents_max']}, planned mean {out['planned_mean']:.1f}")
    print(f"{'part':<10}{'median ms':>12}{'p95 ms':>10}")
    for k, (med, p95) in row.items():
        print(f"{k:<10}{med:>12.2f}{p95:>10.2f}")
    print(f"mean whole step incl. logging: {mean_step:.2f} ms; real-time factor "
          f"{out['real_time_factor']:.2f}x")
    if "sum_median_ms_at_8_agents" in out:
        print(f"median step with >= 8 neighbours: {out['sum_median_ms_at_8_agents']:.2f} ms")


if __name__ == "__main__":
    main()
