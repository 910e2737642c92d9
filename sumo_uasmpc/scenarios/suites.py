"""Suites: files listing scenarios with fixed seeds, generated into one folder each.

``load_suite`` reads a suite file (``config.scenario_files.SuiteFile``: every entry checked
against its layout, folder names unique) into :class:`SuiteEntry` objects; ``generate_suite``
writes ``<out>/<name>/`` for every entry plus ``<out>/suite.yaml`` (the list of folders), all or
nothing, each network built once.

The two default scenarios are entries of the suite ``configs/suites/defaults.yaml``, generated
into the shipped folders ``networks/<name>/`` by::

    python -m sumo_uasmpc generate --suite configs/suites/defaults.yaml --out networks --force

A run's ``scenario.name`` is the name of one of them (:func:`default_scenario_dir`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import yaml

from sumo_uasmpc.config.run import PROJECT_ROOT
from sumo_uasmpc.config.scenario_files import read_suite_file
from sumo_uasmpc.scenarios.errors import ScenarioError
from sumo_uasmpc.scenarios.folders import (ScenarioSpec, check_replaceable, load_scenario_dir, scenario_folder_files,
                                           write_scenario_tree)
from sumo_uasmpc.scenarios.scenario import Scenario

__all__ = [
    "DEFAULTS_FOLDER",
    "DEFAULTS_SUITE",
    "SuiteEntry",
    "default_scenario",
    "default_scenario_dir",
    "default_scenario_names",
    "generate_suite",
    "load_suite",
]

#: The suite of the default scenarios and the folder they are shipped in.
DEFAULTS_SUITE = PROJECT_ROOT / "configs" / "suites" / "defaults.yaml"
DEFAULTS_FOLDER = PROJECT_ROOT / "networks"
#: The index ``generate_suite`` writes beside the scenario folders.
INDEX_NAME = "suite.yaml"


@dataclass(frozen=True)
class SuiteEntry:
    """One suite scenario: its folder name and what to generate."""

    name: str
    spec: ScenarioSpec


def load_suite(path: Path | str) -> tuple[SuiteEntry, ...]:
    """The entries of a suite file, in file order. ScenarioError naming the file and the field
    (``scenarios[i].maneuver``) for any problem."""
    suite = read_suite_file(path)
    return tuple(SuiteEntry(e.folder_name(), ScenarioSpec(**e.model_dump(exclude={"name"}))) for e in suite.scenarios)


def generate_suite(suite_file: Path | str, out: Path | str, *, overwrite: bool = False,
                   progress: bool = False) -> tuple[Path, ...]:
    """Generate every scenario of a suite into ``out/<name>/`` (and ``out/suite.yaml``, the
    list of folders). All-or-nothing: the whole tree is built first, then renamed into place
    (an existing ``out`` is replaced whole only with ``overwrite``). Returns the folders."""
    entries = load_suite(suite_file)
    check_replaceable(out, overwrite)  # before the minutes of netconvert
    files: dict[str, bytes] = {}
    cache: dict = {}
    iterator: Iterable[SuiteEntry] = entries
    if progress:
        from tqdm import tqdm

        iterator = tqdm(entries, desc="generating", unit="scenario")
    for entry in iterator:
        folder = scenario_folder_files(entry.spec, entry.name, file=suite_file, net_cache=cache)
        files.update({f"{entry.name}/{k}": v for k, v in folder.items()})
    index = {"suite": Path(suite_file).name, "scenarios": [e.name for e in entries]}
    files[INDEX_NAME] = yaml.safe_dump(index, sort_keys=False).encode()
    write_scenario_tree(Path(out), files, overwrite)
    return tuple(Path(out) / e.name for e in entries)


def default_scenario_names() -> tuple[str, ...]:
    """The names of the default scenarios (the entries of :data:`DEFAULTS_SUITE`)."""
    return tuple(e.name for e in load_suite(DEFAULTS_SUITE))


def default_scenario_dir(name: str) -> Path:
    """The shipped folder of default scenario ``name``. ScenarioError(DEFAULTS_SUITE,
    'scenario.name', ...) for a name that is not an entry of the defaults suite."""
    names = default_scenario_names()
    if name not in names:
        raise ScenarioError(DEFAULTS_SUITE, "scenario.name", f"unknown default scenario {name!r}; choose one of "
                                                             f"{list(names)} (or give scenario.dir or scenario.net)")
    return DEFAULTS_FOLDER / name


def default_scenario(name: str) -> Scenario:
    """Default scenario ``name`` as a runnable Scenario, from its shipped folder."""
    return load_scenario_dir(default_scenario_dir(name))
