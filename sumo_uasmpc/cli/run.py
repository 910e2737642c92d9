"""``sumo-uasmpc run``: one closed-loop episode from a config, a scenario folder or a user network."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Optional

from sumo_uasmpc.cli import BadInput

if TYPE_CHECKING:
    from sumo_uasmpc.sumo.gui import GuiOptions

#: [steps] default of --gui-screenshot-every (one screenshot per simulated second)
GUI_SCREENSHOT_EVERY = 10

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
    ("violation_steps", "least-violation steps"),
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
    gui = run.add_argument_group("live view in sumo-gui (needs an X display; headless: xvfb-run -a)")
    gui.add_argument("--gui", action="store_true",
                     help="run the episode in sumo-gui with forecasts, keep-out regions and the plan drawn")
    gui.add_argument("--gui-delay", type=float, metavar="MS",
                     help="[ms] at least MS per 0.1 s step, to watch at a human pace (100: real time)")
    gui.add_argument("--gui-screenshots", type=Path, metavar="DIR", help="write sumo-gui screenshots (PNG) to DIR")
    gui.add_argument("--gui-screenshot-every", type=int, metavar="K",
                     help=f"one screenshot every K steps (default {GUI_SCREENSHOT_EVERY})")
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


def _gui_options(args: argparse.Namespace) -> Optional[GuiOptions]:
    """The ``GuiOptions`` of ``--gui`` and its flags (None without ``--gui``); BadInput for
    flags without ``--gui``, bad values, or no X display (before anything runs)."""
    flags = {"--gui-delay": args.gui_delay, "--gui-screenshots": args.gui_screenshots,
             "--gui-screenshot-every": args.gui_screenshot_every}
    if not args.gui:
        given = [name for name, value in flags.items() if value is not None]
        if given:
            raise BadInput(f"{given[0]}: only valid together with --gui")
        return None
    from sumo_uasmpc.sumo.gui import GuiOptions, display_problem

    if args.gui_delay is not None and not (args.gui_delay >= 0 and math.isfinite(args.gui_delay)):
        raise BadInput(f"--gui-delay: must be a number of milliseconds >= 0 (got {args.gui_delay})")
    every = GUI_SCREENSHOT_EVERY if args.gui_screenshot_every is None else args.gui_screenshot_every
    if every < 1:
        raise BadInput(f"--gui-screenshot-every: must be >= 1 (got {every})")
    if args.gui_screenshots is not None and args.gui_screenshots.exists() and not args.gui_screenshots.is_dir():
        raise BadInput(f"--gui-screenshots: {args.gui_screenshots} exists and is not a folder")
    problem = display_problem()
    if problem is not None:
        raise BadInput(problem)
    return GuiOptions(delay_ms=args.gui_delay or 0.0, screenshots=args.gui_screenshots, screenshot_every=every)


def _cmd_run(args: argparse.Namespace) -> int:
    from sumo_uasmpc.config import load_config
    from sumo_uasmpc.sim.loop import run_episode

    cfg = load_config(args.config, _run_overrides(args))
    gui = _gui_options(args)
    if args.quiet:
        cfg = cfg.model_copy(update={"logging": cfg.logging.model_copy(update={"progress": False})})
    name = cfg.scenario.name or (cfg.scenario.net.name.split(".")[0] if cfg.scenario.net else
                                 cfg.scenario.dir.name if cfg.scenario.dir else "run")
    out = args.out or Path("runs") / f"{name}-{cfg.config_hash()[:8]}"
    result = run_episode(cfg, out, gui=gui)
    print(format_summary(result.summary))
    print(f"\nwrote {out}/ (steps.parquet, agents.parquet, summary.json, config.yaml)")
    if gui is not None and gui.screenshots is not None:
        shots = sorted(gui.screenshots.glob("step_*.png"))
        print(f"wrote {len(shots)} screenshots to {gui.screenshots}/")
    return 0
