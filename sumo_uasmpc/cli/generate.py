"""``sumo-uasmpc generate``: write scenario folders (one, or a whole suite).

::

    sumo-uasmpc generate LAYOUT --maneuver M --density D [--seed S] [--out DIR] [--figure PNG]
    sumo-uasmpc generate --suite configs/suites/standard.yaml --out DIR
    sumo-uasmpc generate --suite configs/suites/defaults.yaml --out networks --force   # the shipped defaults

Bad parameters raise ScenarioError / BadInput (exit status 2) before any folder exists.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``generate`` parser."""
    p = subparsers.add_parser(
        "generate", help="generate an intersection/turn scenario folder or a suite of them",
        description="Generate a self-contained scenario folder (network sources, .net.xml, traffic, "
                    "scenario.yaml), or every scenario of a suite file.")
    p.add_argument("layout", nargs="?", help="four_way_priority, four_way_signalized, t_junction, roundabout, "
                                             "arterial or highway_merge")
    p.add_argument("--maneuver", "--manoeuvre", dest="maneuver", help="left, straight, right or merge")
    p.add_argument("--density", help="low, medium, high or a number [veh/h per approach lane]")
    p.add_argument("--seed", type=int, default=0, help="traffic seed (default 0)")
    p.add_argument("--lanes", type=int, help="lanes per approach (through lanes on the arterial)")
    p.add_argument("--speed", type=float, help="[m/s] approach speed limit")
    p.add_argument("--approach-length", type=float, help="[m] approach length")
    p.add_argument("--time-limit", type=float, help="[s] episode length after the ego departs")
    p.add_argument("--suite", type=Path, help="suite file: generate every scenario it lists into --out")
    p.add_argument("--out", type=Path, help="output folder (default: scenarios/<name>, or scenarios/<suite>)")
    p.add_argument("--force", action="store_true", help="replace an existing output folder")
    p.add_argument("--figure", type=Path, help="also draw the layout with the ego route to this PNG")
    p.set_defaults(handler=_cmd_generate)


def _cmd_generate(args: argparse.Namespace) -> int:
    from sumo_uasmpc import scenarios
    from sumo_uasmpc.cli import BadInput
    from sumo_uasmpc.files import check_output_dir

    if args.suite is not None:
        single = [f for f, v in (("LAYOUT", args.layout), ("--maneuver", args.maneuver), ("--density", args.density),
                                 ("--lanes", args.lanes), ("--speed", args.speed),
                                 ("--approach-length", args.approach_length), ("--time-limit", args.time_limit),
                                 ("--figure", args.figure)) if v is not None]  # fmt: skip
        if single:
            raise BadInput(f"--suite: cannot be combined with {', '.join(single)}")
        out = args.out or Path("scenarios") / args.suite.name.split(".")[0]
        check_output_dir(out)  # also the default (``--out`` itself was checked before the command)
        folders = scenarios.generate_suite(args.suite, out, overwrite=args.force, progress=True)
        print(f"wrote {len(folders)} scenarios to {out}/")
        return 0
    missing = [f for f, v in (("LAYOUT", args.layout), ("--maneuver", args.maneuver), ("--density", args.density))
               if v is None]
    if missing:
        raise BadInput(f"generate: {', '.join(missing)} required (or --suite FILE)")
    from sumo_uasmpc.config.run import SEED_MAX

    if not 0 <= args.seed <= SEED_MAX:  # the scenario's seed is the traffic's and, by convention, the run's
        raise BadInput(f"--seed: must be an integer in [0, {SEED_MAX}] (got {args.seed})")
    density: object = args.density
    try:
        density = float(args.density)
    except ValueError:
        pass  # a level name; validated by the generator
    spec = scenarios.ScenarioSpec(layout=args.layout, maneuver=args.maneuver, density=density, seed=args.seed,
                              lanes=args.lanes, speed=args.speed, approach_length=args.approach_length,
                              time_limit=args.time_limit)
    out = args.out or Path("scenarios") / spec.default_name()
    check_output_dir(out)
    sc = scenarios.generate_scenario(spec, out, overwrite=args.force)
    print(f"wrote {out}/: {sc.name}, ego {' -> '.join(sc.ego_route)}, depart {sc.ego_depart:g} s, "
          f"time limit {sc.time_limit:g} s, {sc.density_veh_h_lane:g} veh/h/lane")
    if args.figure is not None:
        scenarios.plot_scenario(out, args.figure)
        print(f"wrote {args.figure}")
    return 0
