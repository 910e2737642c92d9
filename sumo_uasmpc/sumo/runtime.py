"""SUMO's binaries, tools, version and the project's safety options (no libsumo import here).

The eclipse-sumo wheel ships the binaries (``sumo``, ``sumo-gui``, ``netconvert``,
``netgenerate``, ``duarouter``) and the python tools (``randomTrips.py``) under
``sumo.SUMO_HOME``; a ``SUMO_HOME`` from the environment is only a fallback. Nothing here runs at
import time, so importing the package never fails without SUMO.

``SAFETY_OPTIONS`` are the options every simulation of the project runs with, for honest safety
figures (SUMO's ``Simulation/Safety.md``): collisions are reported and the vehicles stay
(``--collision.action warn``, never the default teleport that hides them), only physical contact
counts (``--collision.mingap-factor 0``), junctions are checked, nothing is teleported for being
stuck (``--time-to-teleport -1``), and a lane change moves a vehicle sideways over 3 s
(``--lanechange.duration 3``): by default SUMO moves it a whole lane (3.5 m here) within one
0.1 s step, a cut-in no predictor can see coming and no planner can answer. The bridge,
scenario ``.sumocfg`` files, the dataset recordings and the expert check all take them from here.
"""

from __future__ import annotations

import functools
import os
import re
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Optional, Sequence

__all__ = [
    "SAFETY_OPTIONS",
    "add_safety_options",
    "last_error_line",
    "run_tool",
    "safety_arguments",
    "sumo_binary",
    "sumo_home",
    "sumo_tool",
    "sumo_version",
]

#: (option, value) pairs every simulation runs with (see the module docstring).
SAFETY_OPTIONS: tuple[tuple[str, str], ...] = (
    ("collision.action", "warn"),
    ("collision.mingap-factor", "0"),
    ("collision.check-junctions", "true"),
    ("time-to-teleport", "-1"),
    ("lanechange.duration", "3"),  # [s] continuous lane changes (see the module docstring)
)


def safety_arguments() -> list[str]:
    """``SAFETY_OPTIONS`` as command-line arguments (``--collision.action warn ...``)."""
    return [arg for key, value in SAFETY_OPTIONS for arg in (f"--{key}", value)]


def add_safety_options(processing: ET.Element) -> None:
    """Append ``SAFETY_OPTIONS`` to the ``<processing>`` element of a ``.sumocfg``."""
    for key, value in SAFETY_OPTIONS:
        ET.SubElement(processing, key, {"value": value})


def sumo_home() -> Path:
    """SUMO_HOME of the eclipse-sumo wheel, else of the environment (imported lazily)."""
    try:
        import sumo  # the eclipse-sumo wheel

        return Path(sumo.SUMO_HOME)
    except (ImportError, AttributeError):
        env = os.environ.get("SUMO_HOME")
        if env:
            return Path(env)
        raise RuntimeError("SUMO not found: install the 'eclipse-sumo' wheel or set SUMO_HOME") from None


def sumo_binary(name: str = "sumo") -> Path:
    """Path of a SUMO executable, e.g. ``sumo_binary('netconvert')``; RuntimeError if missing."""
    path = sumo_home() / "bin" / name
    if not path.exists():
        raise RuntimeError(f"SUMO binary {name!r} not found at {path}")
    return path


def sumo_tool(relpath: str) -> Path:
    """Path of a SUMO python tool, e.g. ``sumo_tool('randomTrips.py')``; RuntimeError if missing."""
    path = sumo_home() / "tools" / relpath
    if not path.exists():
        raise RuntimeError(f"SUMO tool {relpath!r} not found at {path}")
    return path


def run_tool(cmd: Sequence[object], cwd: Optional[Path] = None) -> subprocess.CompletedProcess:
    """Run a SUMO binary or tool, capturing its output (the caller reports a failure).

    SUMO_HOME is set to the wheel's, so that the binaries validate XML against the bundled
    schemas and the tools find sumolib, whatever the user's environment says.
    """
    env = dict(os.environ, SUMO_HOME=str(sumo_home()))
    return subprocess.run([str(c) for c in cmd], cwd=None if cwd is None else str(cwd),
                          capture_output=True, text=True, env=env)


def last_error_line(proc: subprocess.CompletedProcess) -> str:
    """The last line of a tool's output that mentions an error (else its last line)."""
    lines = [ln.strip() for ln in (proc.stderr + "\n" + proc.stdout).splitlines() if ln.strip()]
    errors = [ln for ln in lines if "error" in ln.lower()]
    return (errors or lines or [f"exit status {proc.returncode}"])[-1]


@functools.lru_cache(maxsize=1)
def sumo_version() -> str:
    """Version of the SUMO in use, e.g. ``'1.28.0'``: libsumo's when it is loaded in this
    process (the simulation that ran), else the ``sumo`` binary's (cached per process)."""
    libsumo = sys.modules.get("libsumo")
    if libsumo is not None:
        return str(libsumo.getVersion()[1]).removeprefix("SUMO ").strip()
    proc = run_tool([sumo_binary("sumo"), "--version"])
    first = (proc.stdout.splitlines() or [""])[0]
    match = re.search(r"(\d+\.\d+\.\d+\S*)", first)
    return match.group(1) if match else first.strip()
