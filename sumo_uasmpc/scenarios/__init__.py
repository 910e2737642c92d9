"""Scenario generation and loading (offline; never imports libsumo): network layouts,
background traffic, self-contained scenario folders, suites of them, and user networks.

The stable entry points are re-exported here: ``ScenarioSpec``, ``generate_scenario``,
``load_scenario_dir``, ``load_suite``, ``generate_suite``, ``ScenarioError``.
"""

from sumo_uasmpc.scenarios.defaults import Scenario, ScenarioError
from sumo_uasmpc.scenarios.suite import (
    ScenarioSpec,
    SuiteEntry,
    generate_scenario,
    generate_suite,
    load_scenario_dir,
    load_suite,
)

__all__ = ["Scenario", "ScenarioError", "ScenarioSpec", "SuiteEntry", "generate_scenario", "generate_suite",
           "load_scenario_dir", "load_suite"]
