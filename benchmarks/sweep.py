"""Sweep throughput: runs per hour with 1 and 2 worker processes, and peak memory per worker.

    python benchmarks/sweep.py [SWEEP.yaml] [--workers 1 2] [--json]

Runs the grid (default: configs/sweeps/smoke.yaml) once untimed so that the expert
trajectories are cached (a real sweep pays for them once per scenario and seed), then once per
worker count into a fresh folder, and prints runs/hour, the speed-up over one worker and the
peak resident memory per worker [MB] (each worker's own ``getrusage`` peak, SUMO included as
libsumo runs in-process; and the largest child seen by this process). Goals (DESIGN.md
section 6): 2 workers >= 1.8x one worker, <= 1.5 GB per worker. Not a test: wall time on a
shared machine is noisy, the load average is printed with the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from sumo_uasmpc.experiments import load_sweep, run_sweep  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("sweep", nargs="?", type=Path, default=ROOT / "configs" / "sweeps" / "smoke.yaml")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--no-warmup", action="store_true", help="skip the untimed expert-caching pass")
    parser.add_argument("--json", action="store_true", help="one JSON line")
    args = parser.parse_args()

    sweep = load_sweep(args.sweep)
    n = len(sweep.runs)
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_sweep_") as tmp:
        if not args.no_warmup:
            run_sweep(sweep, Path(tmp) / "warmup", workers=max(args.workers), progress=False)
        for w in args.workers:
            load0 = os.getloadavg()[0]
            out = run_sweep(sweep, Path(tmp) / f"w{w}", workers=w, progress=False)
            table = out.table
            rows.append({
                "workers": w,
                "runs": n,
                "failed": int((table["status"] != "ok").sum()),
                "elapsed_s": out.elapsed_s,
                "runs_per_hour": 3600.0 * n / out.elapsed_s,
                "median_run_s": float(table["process_time_s"].median()),
                # one thread per worker: CPU/wall < 1 means the cores were shared with other work
                "cpu_per_wall": float(table["cpu_time_s"].sum() / table["process_time_s"].sum()),
                "peak_rss_mb_max": float(table["peak_rss_mb"].max()),
                "peak_rss_mb_median": float(table["peak_rss_mb"].median()),
                "load_before": load0,
            })
    base = rows[0]["runs_per_hour"]
    for r in rows:
        r["speedup"] = r["runs_per_hour"] / base
    children_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    if args.json:
        print(json.dumps({"sweep": sweep.name, "rows": rows, "largest_child_mb": children_mb}))
        return
    print(f"sweep {sweep.name}: {n} runs per pass ({args.sweep})")
    print(f"{'workers':>7} {'runs/h':>8} {'speed-up':>8} {'elapsed s':>9} {'run s med':>9} "
          f"{'CPU/wall':>8} {'RSS MB max':>10} {'RSS MB med':>10} {'failed':>6} {'load':>5}")
    for r in rows:
        print(f"{r['workers']:>7} {r['runs_per_hour']:>8.0f} {r['speedup']:>8.2f} {r['elapsed_s']:>9.1f} "
              f"{r['median_run_s']:>9.1f} {r['cpu_per_wall']:>8.2f} {r['peak_rss_mb_max']:>10.0f} "
              f"{r['peak_rss_mb_median']:>10.0f} {r['failed']:>6} {r['load_before']:>5.1f}")
    print(f"largest worker process seen by getrusage(RUSAGE_CHILDREN): {children_mb:.0f} MB")


if __name__ == "__main__":
    main()
