"""Sweep throughput: runs per hour with 1 and 2 worker processes, and peak memory per worker.

    python benchmarks/sweep.py [SWEEP.yaml] [--workers 1 2] [--json]
    python benchmarks/sweep.py --paper-sample [--workers 1 2]
    python benchmarks/sweep.py --paper-sample --workers 2 --set planner.max_iter=20 --set planner.at_limit=iterate
    python benchmarks/sweep.py --workers 2 --runs-per-worker 1      # a fresh process per run

``--paper-sample`` times a stratified 48-run sample of the paper grid
(``configs/sweeps/paper.yaml`` on the standard suite, generated into a temporary folder): one
run per suite scenario (every layout, manoeuvre and density), the 12 combinations of
predictor x horizon x {lowest, highest alpha} each given to 4 scenarios drawn at random (seed
0), and prints the projected wall time of the whole paper grid for each worker count.
``--set KEY=VALUE`` (repeatable) adds a config override to every run of the sample.
``--runs-per-worker N`` sets how many runs a worker process does before a fresh one replaces it
(the sweep's default, or 1 for a process per run: the cost of the workers' start-up).

Runs the grid (default: configs/sweeps/smoke.yaml) once untimed so that the expert
trajectories are cached (a real sweep pays for them once per scenario and seed), then once per
worker count into a fresh folder, and prints runs/hour, the speed-up over one worker and the
peak resident memory per worker [MB] (each worker's own ``getrusage`` peak, SUMO included as
libsumo runs in-process; and the largest child seen by this process). Goals (the project's
performance targets): 2 workers >= 1.8x one worker, <= 1.5 GB per worker, the paper grid in
<= 2 h with 2 workers. Not a test: wall time on a
shared machine is noisy, the load average is printed with the figures.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import random
import os
import resource
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import yaml  # noqa: E402

from sumo_uasmpc.experiments import load_sweep, run_sweep  # noqa: E402

PAPER = ROOT / "configs" / "sweeps" / "paper.yaml"
SUITE = ROOT / "configs" / "suites" / "standard.yaml"


def paper_sample(tmp: Path, seed: int = 0, overrides: tuple[str, ...] = ()):
    """(the stratified sample of the paper grid, the whole grid's run count); see the docstring.
    ``overrides``: 'key=value' config overrides added to the sweep's ``set``."""
    from sumo_uasmpc.config import parse_overrides
    from sumo_uasmpc.scenarios import generate_suite

    spec = yaml.safe_load(PAPER.read_text())
    spec["set"] = {**(spec.get("set") or {}), **dict(parse_overrides(list(overrides)))}
    suite_dir = tmp / "standard"
    generate_suite(SUITE, suite_dir)
    spec.update(name="paper-sample", base=str(ROOT / "configs" / "default.yaml"),
                scenarios=[str(suite_dir / "*")])
    sweep_file = tmp / "paper.yaml"
    sweep_file.write_text(yaml.safe_dump(spec))
    full = load_sweep(sweep_file)
    alphas = spec["grid"]["planner.alpha"]
    combos = [(p, h, a) for p in spec["grid"]["predictor.name"] for h in spec["grid"]["planner.horizon"]
              for a in (min(alphas), max(alphas))]
    scenarios = sorted({r.param_dict["scenario.dir"] for r in full.runs})
    random.Random(seed).shuffle(scenarios)
    wanted = {(d, *combos[i % len(combos)]) for i, d in enumerate(scenarios)}
    runs = tuple(r for r in full.runs if (r.param_dict["scenario.dir"], r.param_dict["predictor.name"],
                                          r.param_dict["planner.horizon"], r.param_dict["planner.alpha"]) in wanted)
    return dataclasses.replace(full, runs=runs), len(full.runs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("sweep", nargs="?", type=Path, default=ROOT / "configs" / "sweeps" / "smoke.yaml")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--no-warmup", action="store_true", help="skip the untimed expert-caching pass")
    parser.add_argument("--paper-sample", action="store_true",
                        help="a stratified 48-run sample of configs/sweeps/paper.yaml; project the whole grid")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="with --paper-sample: a config override for every run (repeatable)")
    parser.add_argument("--runs-per-worker", type=int, default=None, metavar="N",
                        help="runs per worker process before a fresh one (default: the sweep's; 1: a process per run)")
    parser.add_argument("--json", action="store_true", help="one JSON line")
    args = parser.parse_args()
    if args.overrides and not args.paper_sample:
        parser.error("--set needs --paper-sample (put overrides of a sweep file in its 'set')")

    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_sweep_") as tmp:
        if args.paper_sample:
            sweep, grid_runs = paper_sample(Path(tmp), overrides=tuple(args.overrides))
        else:
            sweep, grid_runs = load_sweep(args.sweep), None
        n = len(sweep.runs)
        if not args.no_warmup:
            run_sweep(sweep, Path(tmp) / "warmup", workers=max(args.workers), progress=False)
        for w in args.workers:
            load0 = os.getloadavg()[0]
            out = run_sweep(sweep, Path(tmp) / f"w{w}", workers=w, progress=False,
                            runs_per_worker=args.runs_per_worker)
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
            if grid_runs:
                rows[-1]["projected_grid_h"] = grid_runs / rows[-1]["runs_per_hour"]
    base = rows[0]["runs_per_hour"]
    for r in rows:
        r["speedup"] = r["runs_per_hour"] / base
    children_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    if args.json:
        print(json.dumps({"sweep": sweep.name, "rows": rows, "largest_child_mb": children_mb,
                          "grid_runs": grid_runs}))
        return
    print(f"sweep {sweep.name}: {n} runs per pass ({PAPER if args.paper_sample else args.sweep})")
    print(f"{'workers':>7} {'runs/h':>8} {'speed-up':>8} {'elapsed s':>9} {'run s med':>9} "
          f"{'CPU/wall':>8} {'RSS MB max':>10} {'RSS MB med':>10} {'failed':>6} {'load':>5}")
    for r in rows:
        print(f"{r['workers']:>7} {r['runs_per_hour']:>8.0f} {r['speedup']:>8.2f} {r['elapsed_s']:>9.1f} "
              f"{r['median_run_s']:>9.1f} {r['cpu_per_wall']:>8.2f} {r['peak_rss_mb_max']:>10.0f} "
              f"{r['peak_rss_mb_median']:>10.0f} {r['failed']:>6} {r['load_before']:>5.1f}")
    print(f"largest worker process seen by getrusage(RUSAGE_CHILDREN): {children_mb:.0f} MB")
    for r in rows:
        if "projected_grid_h" in r:
            print(f"paper grid ({grid_runs} runs) with {r['workers']} worker(s): {r['projected_grid_h']:.1f} h projected")


if __name__ == "__main__":
    main()
