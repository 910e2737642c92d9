"""Command line: ``sumo-uasmpc COMMAND ...`` (also ``python -m sumo_uasmpc``).

One module per command group, each with a ``register(subparsers)`` that adds its parsers and
sets ``handler=fn(args) -> int``: ``run`` (episodes), ``generate`` (scenarios), ``predict``
(datasets, training, evaluation), ``experiments`` (sweeps, reports, renderings). Command
modules import nothing heavy at module level (no libsumo, torch or CasADi).

Bad input (config, network, edges, values out of range) prints one line naming the file and
field and exits with status 2 before anything is written: handlers raise ``ConfigError``,
``ScenarioError`` or ``BadInput`` and ``main`` turns them into that line.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from typing import Optional, Sequence

EXIT_BAD_INPUT = 2

#: Command-group modules (``register(subparsers)``), in the order of ``--help``.
COMMAND_MODULES: tuple[str, ...] = (
    "sumo_uasmpc.cli.run", "sumo_uasmpc.cli.experiments", "sumo_uasmpc.cli.generate", "sumo_uasmpc.cli.predict",
)


class BadInput(Exception):
    """Bad command-line input that is not a config or scenario error; ``str()`` is the line."""


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sumo-uasmpc", description=__doc__.split("\n")[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point; returns the exit status."""
    from sumo_uasmpc.config import ConfigError
    from sumo_uasmpc.scenarios import ScenarioError

    args = _build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.handler(args))
    except (ConfigError, ScenarioError, BadInput) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
