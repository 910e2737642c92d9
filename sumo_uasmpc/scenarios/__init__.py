"""The scenario generator (offline; never imports libsumo): network layouts, background
traffic, self-contained scenario folders, suites of them (the two default scenarios are entries
of ``configs/suites/defaults.yaml``), and user networks.

Modules, one job each: ``layouts`` (the layout catalogue and network builders), ``traffic``
(densities, departures, route files), ``vtypes`` (the one vType table and class mixes),
``xmlfiles`` and ``netconvert`` (deterministic XML and networks), ``folders`` (``ScenarioSpec``,
generating and loading a folder), ``suites`` (suite files, the default scenarios),
``user_networks`` (any SUMO network: ego routes, random traffic), ``scenario`` (the runnable
``Scenario``), ``errors`` (``ScenarioError``), ``checks`` (the expert check) and ``figures``.

The public names are re-exported here and imported on first use, so that importing one
module (say ``errors``, which the file models in ``config`` need) does not import them all.
"""

from __future__ import annotations

import importlib
from typing import Any

#: Public name -> the module that defines it.
_EXPORTS: dict[str, str] = {
    "ScenarioError": "errors",
    "Scenario": "scenario",
    "ScenarioSpec": "folders",
    "generate_scenario": "folders",
    "load_scenario_dir": "folders",
    "write_traffic": "folders",
    "SuiteEntry": "suites",
    "load_suite": "suites",
    "generate_suite": "suites",
    "default_scenario": "suites",
    "default_scenario_dir": "suites",
    "default_scenario_names": "suites",
    "DEFAULTS_SUITE": "suites",
    "check_route": "user_networks",
    "ego_route_between": "user_networks",
    "generate_traffic": "user_networks",
    "load_network": "user_networks",
    "user_scenario": "user_networks",
    "ExpertCheck": "checks",
    "expert_check": "checks",
    "plot_scenario": "figures",
    "DENSITY_LEVELS": "traffic",
    "LAYOUTS": "layouts",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
