"""``sumo-uasmpc run``: one closed-loop episode from a config, a scenario folder or a user network."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from sumo_uasmpc.cli import BadInput

#: Summary metrics printed after a run, in this order, with their display names.
TABLE_ROWS = [
    ("closed_loop_score", "closed-loop score"),
    ("ego_progress", "ego progress"),
    ("making_progress", "making progress"),
    ("no_at_fault_collisions", "no at-fault collisions"),
    ("at_fault_collisions", "at-fault collisions"),
    ("drivable_area_compliance", "drivable area"),
    ("driving_direction_compliance", "driving direction"),
    ("speed_limit_compliance", "speed limit"),
    ("ego_is_comfortable", "comfortable"),
    ("ttc_within_bound", "TTC within bound"),
    ("min_ttc_s", "min TTC [s]"),
    ("mean_abs_jerk", "mean |jerk| [m/s^3]"),
    ("min_distance_m", "min distance [m]"),
    ("solver_failures", "solver failures"),
    ("fallback_steps", "fallback steps"),
    ("plan_time_ms_median", "plan time median [ms]"),
    ("plan_time_ms_p95", "plan time p95 [ms]"),
    ("steps", "steps"),
    ("sim_time_s", "sim time [s]"),
    ("real_time_factor", "real-time factor"),
    ("termination", "termination"),
]


def format_summary(summary: dict) -> str:
    """The summary as a two-column text table."""
    lines = []
    width = max(len(name) for _, name in TABLE_ROWS)
    for key, name in TABLE_ROWS:
        if key not in summary:
            continue
        value = summary[key]
        if isinstance(value, float):
            text = f"{value:.3f}" if abs(value) < 1e4 else f"{value:.3g}"
        else:
            text = str(value)
        lines.append(f"{name:<{width}}  {text}")
    return "\n".join(lines)


def register(sub: argparse._SubParsersAction) -> None:
    run = sub.add_parser("run", help="run one closed-loop episode")
    run.add_argument("config", nargs="?", type=Path, help="YAML config (default: built-in defaults)")
    run.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                     help="override a config field, e.g. planner.alpha=2 (repeatable)")
    run.add_argument("--out", type=Path, help="output folder (default: runs/<scenario>-<hash>)")
    run.add_argument("--net", type=Path, help="any SUMO .net.xml (user network)")
    run.add_argument("--scenario", type=Path, metavar="DIR",
                     help="a scenario folder written by `sumo-uasmpc generate`")
    run.add_argument("--ego-from", help="ego start edge on --net")
    run.add_argument("--ego-to", help="ego destination edge on --net")
    run.add_argument("--routes", type=Path, action="append", default=[],
                     help="background traffic route file(s) for --net")
    run.add_argument("--density", type=float, help="[veh/h] generated traffic for --net")
    run.add_argument("--seed", type=int, help="random seed (SUMO, numpy, torch)")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    run.set_defaults(handler=_cmd_run)


def _run_overrides(args: argparse.Namespace) -> list[str]:
    """Translate --scenario and the --net family of flags into config overrides."""
    out = list(args.overrides)
    if args.scenario is not None:
        if args.net is not None:
            raise BadInput("--scenario: cannot be combined with --net")
        out += ["scenario.name=null", f"scenario.dir={args.scenario}"]
    if args.net is not None:
        out += ["scenario.name=null", f"scenario.net={args.net}"]
        # edge ids are strings even where they look like numbers (OSM): quote them for YAML
        if args.ego_from:
            out.append(f"scenario.ego_from={json.dumps(args.ego_from)}")
        if args.ego_to:
            out.append(f"scenario.ego_to={json.dumps(args.ego_to)}")
        if args.routes:
            out.append("scenario.routes=[" + ",".join(str(r) for r in args.routes) + "]")
        if args.density is not None:
            out.append(f"scenario.density={args.density}")
    elif args.ego_from or args.ego_to or args.routes or args.density is not None:
        out_flag = "--ego-from/--ego-to/--routes/--density"
        raise BadInput(f"{out_flag}: only valid together with --net")
    if args.seed is not None:
        out.append(f"seed={args.seed}")
    return out


def _cmd_run(args: argparse.Namespace) -> int:
    from sumo_uasmpc.config import load_config
    from sumo_uasmpc.sim.loop import run_episode

    cfg = load_config(args.config, _run_overrides(args))
    if args.quiet:
        cfg = cfg.model_copy(update={"logging": cfg.logging.model_copy(update={"progress": False})})
    name = cfg.scenario.name or (cfg.scenario.net.name.split(".")[0] if cfg.scenario.net else
                                 cfg.scenario.dir.name if cfg.scenario.dir else "run")
    out = args.out or Path("runs") / f"{name}-{cfg.config_hash()[:8]}"
    result = run_episode(cfg, out)
    print(format_summary(result.summary))
    print(f"\nwrote {out}/ (steps.parquet, agents.parquet, summary.json, config.yaml)")
    return 0
