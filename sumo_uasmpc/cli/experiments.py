"""``sweep``, ``report`` and ``render``: the experiment commands of ``sumo-uasmpc``.

Registered through ``sumo_uasmpc.cli.COMMAND_MODULES``; imports nothing heavy at module level.

Exit status: 0 done; 1 a sweep finished but some runs failed (recorded in the table);
2 bad input (sweep file, folder, step, a corrupt table), nothing written; 130 / 143 stopped by
SIGINT / SIGTERM (a sweep keeps every finished run: rerun to resume).
"""

from __future__ import annotations

import argparse
import importlib.util
import logging
import math
from pathlib import Path

log = logging.getLogger(__name__)

#: Local workers per core at most: each needs a core and up to 1.5 GB (the project's memory target per worker).
WORKERS_PER_CORE_MAX = 4
#: Workers of a Ray sweep at most (the CPUs of a local Ray; a cluster brings its own).
RAY_WORKERS_MAX = 1024
#: [frames/s] of an animation at most.
FPS_MAX = 100.0


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``sweep``, ``report`` and ``render`` parsers."""
    from sumo_uasmpc.experiments.local import DEFAULT_RUNS_PER_WORKER  # standard library only

    sweep = sub.add_parser("sweep", help="run a grid of episodes (resumable)",
                           description="Run every grid point of a sweep file; finished runs are skipped.")
    sweep.add_argument("sweep_file", type=Path, help="sweep YAML (base config + grid)")
    sweep.add_argument("--workers", type=int, help="parallel runs (default: the cores)")
    sweep.add_argument("--backend", choices=("local", "ray"), default="local",
                       help="local worker processes (default) or Ray tasks")
    sweep.add_argument("--address", help="Ray cluster address (e.g. auto, ray://head:10001); "
                                         "default: a local Ray instance")
    sweep.add_argument("--out", type=Path, help="result folder (default: sweeps/<sweep name>)")
    sweep.add_argument("--retry-failed", action="store_true", help="run failed runs again")
    sweep.add_argument("--timeout", type=float, help="[s] kill a run after this long")
    sweep.add_argument("--runs-per-worker", type=int, metavar="N",
                       help="local backend: runs a worker process does before a fresh one replaces it "
                            f"(default {DEFAULT_RUNS_PER_WORKER}; 1: a fresh process per run; a failed run "
                            "always retires its worker)")
    sweep.add_argument("--quiet", action="store_true", help="no progress bar")
    sweep.set_defaults(handler=_cmd_sweep)

    report = sub.add_parser("report", help="Markdown/HTML tables and plots of a sweep")
    report.add_argument("sweep_dir", type=Path, help="a sweep's result folder (with results.parquet)")
    report.add_argument("--out", type=Path, help="report folder (default: SWEEP_DIR/report)")
    report.add_argument("--doc", type=Path, help="also rewrite the generated tables of this Markdown file "
                                                 "in place (docs/results.md: <!-- results:NAME --> blocks)")
    report.add_argument("--ece", type=Path, help="with --doc: ECE by alpha (JSON from `evaluate --alphas`)")
    report.set_defaults(handler=_cmd_report)

    render = sub.add_parser("render", help="top-down figure (or GIF) of a recorded run")
    render.add_argument("run_dir", type=Path, help="a run folder (steps.parquet, predictions.parquet, ...)")
    render.add_argument("--step", type=int, help="step index to draw (default: the middle of the episode)")
    render.add_argument("--animate", action="store_true", help="write a GIF of the whole episode")
    render.add_argument("--stride", type=int, default=2, help="with --animate: draw every Nth step")
    render.add_argument("--fps", type=float, default=10.0, help="with --animate: frames per second")
    render.add_argument("--out", type=Path, help="output file (.png, or .gif with --animate)")
    render.set_defaults(handler=_cmd_render)


def _cmd_sweep(args: argparse.Namespace) -> int:
    from sumo_uasmpc.cli import BadInput
    from sumo_uasmpc.experiments.grid import load_sweep
    from sumo_uasmpc.experiments.local import default_workers
    from sumo_uasmpc.experiments.ray_backend import RayUnavailable
    from sumo_uasmpc.experiments.runner import run_sweep
    from sumo_uasmpc.experiments.store import StoreLocked, check_sweep_out

    sweep = load_sweep(args.sweep_file)  # validates every grid point before anything is written
    cores = default_workers()
    if args.workers is not None and args.workers < 1:
        raise BadInput(f"--workers: must be >= 1 (got {args.workers})")
    limit = WORKERS_PER_CORE_MAX * cores if args.backend == "local" else RAY_WORKERS_MAX
    if args.workers is not None and args.workers > limit:
        raise BadInput(f"--workers: at most {limit} with --backend {args.backend} (got {args.workers})")
    if args.workers is not None and args.workers > cores and args.backend == "local":
        log.warning("--workers %d exceeds the %d cores: runs will slow each other down", args.workers, cores)
    if args.address and args.backend != "ray":
        raise BadInput("--address: only valid with --backend ray")
    if args.timeout is not None and not (math.isfinite(args.timeout) and args.timeout > 0):
        raise BadInput(f"--timeout: must be a finite number > 0 s (got {args.timeout})")
    if args.runs_per_worker is not None and args.runs_per_worker < 1:
        raise BadInput(f"--runs-per-worker: must be >= 1 (got {args.runs_per_worker})")
    if args.runs_per_worker is not None and args.backend != "local":
        raise BadInput("--runs-per-worker: only valid with --backend local (Ray starts a process per run)")
    if args.backend == "ray" and importlib.util.find_spec("ray") is None:
        raise BadInput("--backend ray: Ray is not installed (pip install 'sumo-uasmpc[ray]')")
    out = args.out or Path("sweeps") / sweep.name
    check_sweep_out(out)
    _check_checkpoints(sweep)
    args.interrupt_note = f"every finished run is kept in {out}/; run the same command again to resume"
    try:
        outcome = run_sweep(sweep, out, backend=args.backend, workers=args.workers, address=args.address,
                            retry_failed=args.retry_failed, timeout=args.timeout, progress=not args.quiet,
                            runs_per_worker=args.runs_per_worker)
    except (StoreLocked, RayUnavailable) as exc:
        raise BadInput(str(exc)) from None
    failed = outcome.failed_total
    print(f"sweep {sweep.name}: {outcome.total} runs ({outcome.skipped} already finished, "
          f"{outcome.ran} run now), {outcome.total - failed} ok, {failed} failed, "
          f"{outcome.elapsed_s:.0f} s")
    print(f"wrote {outcome.out / 'results.parquet'}")
    if failed:
        for _, row in outcome.table[outcome.table["status"] != "ok"].iterrows():
            print(f"  failed {row['run_id']}: {row['error']}")
    return 1 if failed else 0


def _check_checkpoints(sweep) -> None:
    """Every learned predictor's checkpoint of the grid, once each, before any run starts (a
    damaged one would otherwise fail, or silently change, every run that uses it)."""
    from sumo_uasmpc.cli.run import check_predictor

    from sumo_uasmpc.prediction.registry import LEARNED_PREDICTORS

    seen = set()
    for run in sweep.runs:
        pc = run.config.predictor
        key = (pc.name, pc.checkpoint, run.config.planner.horizon)
        if pc.name in LEARNED_PREDICTORS and key not in seen:
            seen.add(key)
            check_predictor(run.config)


def _cmd_report(args: argparse.Namespace) -> int:
    from sumo_uasmpc.cli import BadInput
    from sumo_uasmpc.experiments.report import ReportError, write_report
    from sumo_uasmpc.files import check_output_dir

    check_output_dir(args.out if args.out is not None else args.sweep_dir / "report")
    ece = _read_ece(args) if args.doc is not None else None  # bad input before anything is written
    try:
        paths = write_report(args.sweep_dir, args.out)
    except ReportError as exc:
        raise BadInput(str(exc)) from None
    print(f"wrote {paths.markdown}\nwrote {paths.html}\n" + "\n".join(f"wrote {p}" for p in paths.figures))
    if args.doc is not None:
        _update_results_doc(args, ece)
    return 0


def _read_ece(args: argparse.Namespace):
    """``--doc`` must exist; ``--ece`` (optional) must be the ECE-by-alpha JSON mapping."""
    import json

    from sumo_uasmpc.cli import BadInput

    if not args.doc.is_file():
        raise BadInput(f"--doc: {args.doc}: file not found (write its prose with <!-- results:NAME --> blocks first)")
    ece = None
    if args.ece is not None:
        try:
            ece = json.loads(args.ece.read_text())
        except (OSError, ValueError) as exc:
            raise BadInput(f"--ece: {args.ece}: not a readable JSON file ({exc})") from None
        if not isinstance(ece, dict):
            raise BadInput(f"--ece: {args.ece}: expected {{horizon: {{predictor: {{alpha: ece}}}}}}")
    return ece


def _update_results_doc(args: argparse.Namespace, ece) -> None:
    """Rewrite the generated blocks of ``--doc`` from the sweep's results (atomically)."""
    import pandas as pd

    from sumo_uasmpc.cli import BadInput
    from sumo_uasmpc.experiments.results_doc import result_blocks, stale_blocks, update_doc
    from sumo_uasmpc.files import write_text

    try:
        blocks = result_blocks(pd.read_parquet(args.sweep_dir / "results.parquet"), ece)
    except ValueError as exc:
        raise BadInput(f"{args.sweep_dir / 'results.parquet'}: {exc}") from None
    doc = args.doc.read_text()
    changed = stale_blocks(doc, blocks)
    write_text(args.doc, update_doc(doc, blocks))
    print(f"wrote {args.doc} ({len(changed)} of {len(blocks)} generated blocks changed)")


def _cmd_render(args: argparse.Namespace) -> int:
    from sumo_uasmpc.cli import BadInput
    from sumo_uasmpc.experiments.render import RenderError, animate_run, render_run

    try:
        if args.animate:
            if args.stride < 1:
                raise RenderError(f"--stride: must be >= 1 (got {args.stride})")
            if not (math.isfinite(args.fps) and 0 < args.fps <= FPS_MAX):
                raise RenderError(f"--fps: must be a number in (0, {FPS_MAX:g}] (got {args.fps})")
            path = animate_run(args.run_dir, out=args.out, stride=args.stride, fps=args.fps)
        else:
            path = render_run(args.run_dir, step=args.step, out=args.out)
    except RenderError as exc:
        raise BadInput(str(exc)) from None
    print(f"wrote {path}")
    return 0
