"""Command line: ``sumo-uasmpc COMMAND ...`` (also ``python -m sumo_uasmpc``).

One module per command group, each with a ``register(subparsers)`` that adds its parsers and
sets ``handler=fn(args) -> int``: ``run`` (episodes), ``generate`` (scenarios), ``predict``
(datasets, training, calibration, evaluation), ``experiments`` (sweeps, reports, renderings). Command
modules import nothing heavy at module level (no libsumo, torch or CasADi).

What every command gets from ``main``:

* Bad input (config, network, edges, values out of range, a corrupt input file, an output path
  that cannot be written) prints one line naming the file and field and exits with status 2
  before anything is written: handlers raise ``ConfigError``, ``ScenarioError``,
  ``OutputPathError`` or ``BadInput`` and ``main`` turns them into that line.
* The output paths given on the command line (``OUTPUT_OPTIONS``) are checked before the
  command starts (creatable, writable, not a file where a folder is wanted and the reverse);
  an output folder the command created is removed again if it fails with bad input or is
  stopped and the folder is still empty.
* SIGINT and SIGTERM stop the command with one line and exit status 130 / 143
  (``sumo_uasmpc.signals``: a signal never ends up as a recorded result). A handler may set
  ``args.interrupt_note`` to say what was kept.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import signal
import sys
from pathlib import Path
from typing import Optional, Sequence

EXIT_BAD_INPUT = 2

#: Command-group modules (``register(subparsers)``), in the order of ``--help``.
COMMAND_MODULES: tuple[str, ...] = (
    "sumo_uasmpc.cli.run", "sumo_uasmpc.cli.experiments", "sumo_uasmpc.cli.generate", "sumo_uasmpc.cli.predict",
)

#: Every output path option of every command: command -> ((argparse dest, 'dir' | 'file'), ...).
#: Checked before the command starts; a test keeps it complete.
OUTPUT_OPTIONS: dict[str, tuple[tuple[str, str], ...]] = {
    "run": (("out", "dir"), ("gui_screenshots", "dir")),
    "sweep": (("out", "dir"),),
    "report": (("out", "dir"),),
    "render": (("out", "file"),),
    "generate": (("out", "dir"), ("figure", "file")),
    "dataset": (("out", "dir"),),
    "train": (("out", "file"),),
    "evaluate": (("out", "dir"),),
}


class BadInput(Exception):
    """Bad command-line input that is not a config or scenario error; ``str()`` is the line."""


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sumo-uasmpc", description=__doc__.split("\n")[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def _check_outputs(args: argparse.Namespace) -> list[Path]:
    """Check the output paths given on the command line; return the folders among them that
    do not exist yet (removed again if the command fails with bad input and leaves them empty)."""
    from sumo_uasmpc.files import check_output_dir, check_output_file

    new = []
    for dest, kind in OUTPUT_OPTIONS.get(args.command, ()):
        value = getattr(args, dest, None)
        if value is None:
            continue
        option = "--" + dest.replace("_", "-")
        if kind == "dir":
            path = check_output_dir(value, option)
            if not os.path.lexists(path):
                new.append(path)
        else:
            check_output_file(value, option)
    return new


def _remove_if_empty(folders: list[Path]) -> None:
    for folder in folders:
        try:
            folder.rmdir()  # only an empty folder: never what the command did keep
        except OSError:
            pass


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


def _interrupted(args: argparse.Namespace, signum: int) -> int:
    from sumo_uasmpc.signals import exit_status

    note = getattr(args, "interrupt_note", "") or "stopped"
    print(f"interrupted by {signal.Signals(signum).name}: {note}", file=sys.stderr)
    return exit_status(signum)


#: options whose value is a SUMO edge id, which may start with a dash (OSM imports name the
#: reverse direction of way 123 "-123#0"); argparse would take such a value for an option
EDGE_OPTIONS = ("--ego-from", "--ego-to")


def _edge_values_attached(argv: Sequence[str]) -> list[str]:
    """``--ego-from -123#0`` as ``--ego-from=-123#0``: a value after an edge option that starts
    with a single dash is the edge id (a missing value followed by a ``--`` option still fails)."""
    out: list[str] = []
    it = iter(argv)
    for tok in it:
        if tok in EDGE_OPTIONS:
            nxt = next(it, None)
            if nxt is not None and nxt.startswith("-") and not nxt.startswith("--") and len(nxt) > 1:
                out.append(f"{tok}={nxt}")
                continue
            out.append(tok)
            if nxt is not None:
                out.append(nxt)
            continue
        out.append(tok)
    return out


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point; returns the exit status."""
    from sumo_uasmpc import signals

    argv = _edge_values_attached(sys.argv[1:] if argv is None else argv)

    args = argparse.Namespace()
    new: list[Path] = []
    with signals.handled():  # first: a Ctrl-C during the imports below is a clean stop too
        try:
            from sumo_uasmpc.config import ConfigError
            from sumo_uasmpc.files import OutputPathError

            args = _build_parser().parse_args(argv)
            logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                                format="%(levelname)s %(name)s: %(message)s")
            try:
                new = _check_outputs(args)
                code = int(args.handler(args))
                signals.raise_pending()  # a deferred signal that no check saw: still a stop
                return code
            except (ConfigError, BadInput, OutputPathError) as exc:  # ScenarioError is a ConfigError
                print(f"error: {_one_line(exc)}", file=sys.stderr)
                _remove_if_empty(new)
                return EXIT_BAD_INPUT
            except Exception:
                if signals.pending() is None:
                    raise
                # a C extension turned the interrupt into its own error: it is still the signal
                raise signals.Interrupted(signals.pending()) from None
        except KeyboardInterrupt as exc:
            _remove_if_empty(new)
            return _interrupted(args, getattr(exc, "signum", None) or signals.pending() or signal.SIGINT)
