"""Per-step time split of the closed loop on a scenario (default: configs/default.yaml).

    python benchmarks/closed_loop.py [CONFIG] [--set key=value ...] [--json]

Prints median and p95 [ms] of each part of a step (observation, prediction, planning with the
reference, SUMO inject + step), their sum, the mean whole step from the episode's wall time
(which also includes logging), the neighbour counts and the real-time factor (0.1 s steps).
Not a test: wall time on a shared 2-core machine is noisy; run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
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
    parser.add_argument("--json", action="store_true", help="one JSON line")
    args = parser.parse_args()

    cfg = load_config(args.config, args.overrides + ["logging.progress=false"])
    # run once so the expert is cached and its time is not in the figures
    result = run_episode(cfg)
    steps = result.steps.iloc[:-1]  # the last row is the final state, without a plan
    parts = {
        "observe": steps["observe_ms"], "predict": steps["predict_ms"],
        "plan": steps["plan_ms"], "sumo": steps["sumo_ms"],
    }
    parts["sum"] = sum(parts.values())
    mean_step = 1e3 * result.summary["wall_time_s"] / max(len(steps), 1)
    row = {k: (float(np.median(v)), float(np.percentile(v, 95))) for k, v in parts.items()}
    out = {
        "steps": len(steps),
        "termination": result.termination,
        "agents_median": float(steps["n_agents"].median()),
        "agents_max": int(steps["n_agents"].max()),
        "step_mean_ms_incl_logging": mean_step,
        "real_time_factor": result.summary["real_time_factor"],
        **{f"{k}_median_ms": v[0] for k, v in row.items()},
        **{f"{k}_p95_ms": v[1] for k, v in row.items()},
    }
    # steps with a full neighbour set, the size DESIGN.md's target is stated at
    full = steps["n_agents"] >= 8
    if full.any():
        out["sum_median_ms_at_8_agents"] = float(np.median(parts["sum"][full]))
    if args.json:
        print(json.dumps(out))
        return
    print(f"{len(steps)} steps ({result.termination}), neighbours median {out['agents_median']:.0f}"
          f" max {out['agents_max']}")
    print(f"{'part':<10}{'median ms':>12}{'p95 ms':>10}")
    for k, (med, p95) in row.items():
        print(f"{k:<10}{med:>12.2f}{p95:>10.2f}")
    print(f"mean whole step incl. logging: {mean_step:.2f} ms; real-time factor "
          f"{out['real_time_factor']:.2f}x")
    if "sum_median_ms_at_8_agents" in out:
        print(f"median step with >= 8 neighbours: {out['sum_median_ms_at_8_agents']:.2f} ms")


if __name__ == "__main__":
    main()
