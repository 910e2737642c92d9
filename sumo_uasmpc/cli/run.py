"""``sumo-uasmpc run``: one closed-loop episode from a config, a scenario folder or a user network.

The output folder holds one whole run or is left as it was (``sim.outputs``): it is checked
before anything starts, a folder that already holds a run is replaced (whole) only with
``--force``, and a second ``run`` into the same folder is refused while the first one writes.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
from pathlib import Path
from typing import TYPE_CHECKING, Optional

from sumo_uasmpc.cli import BadInput

log = logging.getLogger(__name__)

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
    run.add_argument("--force", action="store_true", help="replace an output folder that holds a run")
    run.add_argument("--net", type=Path, help="any SUMO .net.xml (user network)")
    run.add_argument("--scenario", type=Path, metavar="DIR",
                     help="a scenario folder written by `sumo-uasmpc generate`")
    run.add_argument("--ego-from", help="ego start edge on --net")
    run.add_argument("--ego-to", help="ego destination edge on --net")
    run.add_argument("--routes", type=Path, action="append", default=[],
                     help="background traffic route file(s) for --net")
    run.add_argument("--density", type=float,
                     help="[veh/h] generated traffic for --net, inserted over the whole network "
                          "(not per lane: a large network needs more)")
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


def _checkpoint_damage(path: Path) -> str | None:
    """Why the checkpoint file is damaged (None if its archive is whole). torch writes a zip
    archive with a CRC-32 per member but never checks them: a flipped bit in the weights loads
    silently and changes every result, so the CRCs are checked here."""
    import zipfile

    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as exc:
        return f"not a readable checkpoint ({type(exc).__name__}: {exc})"
    return f"damaged (checksum mismatch in {bad})" if bad else None


def check_predictor(cfg) -> None:
    """Load a shipped learned predictor's checkpoint before anything starts: a missing,
    truncated, empty, bit-flipped, foreign or other-horizon file is one line naming it
    (``ConfigError``), not a traceback mid-setup or a silently changed model. With
    ``predictor.calibration: fitted`` its fitted factors (constant velocity: its calibration
    file) must be there too."""
    from sumo_uasmpc.config import ConfigError
    from sumo_uasmpc.prediction.registry import LEARNED_PREDICTORS, make_predictor
    from sumo_uasmpc.types import Horizon

    pc = cfg.predictor
    horizon = Horizon.named(cfg.planner.horizon)
    if pc.name == "constant_velocity" and pc.calibration == "fitted":
        try:
            make_predictor(pc.name, sigma2=pc.sigma2, calibration=pc.calibration, horizon=horizon,
                           chance_level=cfg.planner.p)
        except ValueError as exc:  # the calibration file, named in the message
            raise ConfigError("<config>", "predictor.calibration", str(exc)) from None
    if pc.name not in LEARNED_PREDICTORS:  # constant velocity, or a user's: its factory checks its input
        return
    from sumo_uasmpc.prediction import torch_runtime
    from sumo_uasmpc.prediction.learned import default_checkpoint

    try:
        path = Path(pc.checkpoint or default_checkpoint(pc.name, horizon))
    except ValueError as exc:
        raise ConfigError("<config>", "predictor.checkpoint", str(exc)) from None
    if not path.is_file():
        raise ConfigError(str(path), "predictor.checkpoint", "checkpoint file not found")
    damage = _checkpoint_damage(path)
    if damage is not None:
        raise ConfigError(str(path), "predictor.checkpoint", damage)
    torch_runtime.one_thread()
    try:
        make_predictor(pc.name, checkpoint=path, horizon=horizon)
    except (ValueError, OSError) as exc:
        message = str(exc).removeprefix(f"{path}: ")
        raise ConfigError(str(path), "predictor.checkpoint", message) from None
    if pc.calibration == "fitted":
        try:
            make_predictor(pc.name, checkpoint=path, calibration=pc.calibration, horizon=horizon,
                           mode_rule=pc.mode_rule_object(), chance_level=cfg.planner.p)
        except ValueError as exc:  # no fitted factors, or fitted for another mode rule
            raise ConfigError(str(path), "predictor.calibration", str(exc).removeprefix(f"{path}: ")) from None


def _check_route_files(cfg) -> None:
    """The route files a user gave (``--routes``, or a scenario folder's, which may have been
    edited by hand) parse and name only edges of their network, before anything starts."""
    from sumo_uasmpc.scenarios.user_networks import check_route_files

    if cfg.scenario.net is not None and cfg.scenario.routes:
        check_route_files(cfg.scenario.net, cfg.scenario.routes)
    elif cfg.scenario.dir is not None:
        from sumo_uasmpc.scenarios import load_scenario_dir

        scenario = load_scenario_dir(cfg.scenario.dir)
        check_route_files(scenario.net_file, scenario.route_files, field="scenario.dir")


def _after_step(_index: int, _t: float) -> None:
    from sumo_uasmpc.signals import raise_pending

    raise_pending()  # a signal deferred (or swallowed) during the step's solve stops the run here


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
    from sumo_uasmpc.sim.outputs import check_run_out

    cfg = load_config(args.config, _run_overrides(args))
    gui = _gui_options(args)
    if args.quiet:
        cfg = cfg.model_copy(update={"logging": cfg.logging.model_copy(update={"progress": False})})
    name = cfg.scenario.name or (cfg.scenario.net.name.split(".")[0] if cfg.scenario.net else
                                 cfg.scenario.dir.name if cfg.scenario.dir else "run")
    out = args.out or Path("runs") / f"{name}-{cfg.config_hash()[:8]}"
    check_run_out(out, replace=args.force)
    _check_route_files(cfg)
    check_predictor(cfg)
    args.interrupt_note = f"nothing was written ({out} is as it was)"
    result = run_episode(cfg, out, replace=args.force, on_step=_after_step, gui=gui)
    args.interrupt_note = f"the run had finished and is kept in {out}"  # a signal during the final rename
    if len(result.steps) and int(result.steps["n_agents"].max()) == 0:
        hint = (" (--density is for the whole network: a large network needs more, or give --routes)"
                if cfg.scenario.net is not None and not cfg.scenario.routes else "")
        log.warning("the ego observed no agent in the whole episode%s", hint)
    print(format_summary(result.summary))
    print(f"\nwrote {out}/ (steps.parquet, agents.parquet, summary.json, config.yaml, scenario.yaml)")
    if gui is not None and gui.screenshots is not None:
        shots = sorted(gui.screenshots.glob("step_*.png"))
        print(f"wrote {len(shots)} screenshots to {gui.screenshots}/")
    return 0
