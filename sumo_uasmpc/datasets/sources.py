"""What a predictor dataset is recorded from: sources, the suite's scenarios, the split.

A *source* is one SUMO run: a suite scenario (``LAYOUT:MANEUVER``), a density (a level name of
the suite, ``low`` / ``medium`` / ``high``, or a number of veh/h/lane) and a traffic seed (also
SUMO's seed and the perception model's). The traffic is the suite's own
(``sumo_uasmpc.scenarios.generate_scenario``): the same vTypes and class mix as the closed loop.

Dataset seeds must differ from the seeds of the suite the closed loop is scored on (101-148 in
``configs/suites/standard.yaml``), so that no evaluated episode's traffic was seen in training:
:func:`sources_from_suite` refuses an overlap.

The split is by (scenario, seed) group, never by sample: every density of a (scenario, seed)
lands in the same split (:func:`assign_splits`), and every scenario is in every split.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Union

__all__ = ["SPLITS", "Source", "assign_splits", "parse_scenario", "sources_from_suite"]

SPLITS: tuple[str, ...] = ("train", "val", "test")

Density = Union[str, float]


def parse_scenario(name: str) -> tuple[str, str]:
    """``'LAYOUT:MANEUVER'`` -> (layout, maneuver); ValueError naming the text otherwise."""
    parts = name.split(":")
    if len(parts) != 2 or not all(re.fullmatch(r"[A-Za-z0-9_]+", p) for p in parts):
        raise ValueError(f"scenario {name!r}: expected LAYOUT:MANEUVER, e.g. arterial:left")
    return parts[0], parts[1]


@dataclass(frozen=True)
class Source:
    """One SUMO run of the dataset: scenario ``'LAYOUT:MANEUVER'``, traffic seed, density (a
    suite level name or [veh/h/lane])."""

    scenario: str
    seed: int
    density: Density

    def __post_init__(self) -> None:
        parse_scenario(self.scenario)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"Source.seed must be an integer >= 0, got {self.seed!r}")

    @property
    def layout(self) -> str:
        return parse_scenario(self.scenario)[0]

    @property
    def maneuver(self) -> str:
        return parse_scenario(self.scenario)[1]

    @property
    def name(self) -> str:
        """File-name-safe id ``<layout>-<maneuver>-<density>-s<seed>``."""
        d = self.density if isinstance(self.density, str) else f"{float(self.density):g}vph"
        return re.sub(r"[^A-Za-z0-9_.-]+", "_", f"{self.layout}-{self.maneuver}-{d}-s{self.seed}")

    @property
    def group(self) -> tuple[str, int]:
        """The split unit: (scenario, seed)."""
        return (self.scenario, self.seed)


def sources_from_suite(suite_file: Path, seeds: Sequence[int]) -> list[Source]:
    """Every (layout, manoeuvre, density) entry of a suite file, once per dataset seed.

    Raises ValueError when a dataset seed is one of the suite's own scenario seeds (that
    traffic is what the closed loop is evaluated on) or ``seeds`` is empty."""
    from sumo_uasmpc.scenarios import load_suite

    if not seeds:
        raise ValueError("sources_from_suite: no seeds")
    entries = load_suite(suite_file)
    reused = sorted(set(seeds) & {int(e.spec.seed) for e in entries})
    if reused:
        raise ValueError(f"seeds {reused} are scenario seeds of {suite_file}; use seeds the suite does not "
                         "use (e.g. 1000+) so that no evaluated traffic is in the dataset")
    triples = sorted({(e.spec.layout, e.spec.maneuver, e.spec.density) for e in entries}, key=str)
    return [Source(f"{lay}:{man}", int(s), dens) for lay, man, dens in triples for s in seeds]


def assign_splits(sources: Sequence[Source], val_fraction: float = 0.2, test_fraction: float = 0.2) -> dict[str, str]:
    """Source name -> 'train' | 'val' | 'test', by (scenario, seed) group, never by sample.

    Per scenario its seeds are sorted and rotated by the scenario's index, then the first
    ``round(test_fraction * n)`` (at least 1 if n >= 3) go to test, the next
    ``round(val_fraction * n)`` (at least 1 if n >= 3) to val, the rest to train; so every
    scenario is in every split and all densities of one (scenario, seed) share a split.
    """
    scenarios = sorted({s.scenario for s in sources})
    group_split: dict[tuple[str, int], str] = {}
    for i, scen in enumerate(scenarios):
        seeds = sorted({s.seed for s in sources if s.scenario == scen})
        n = len(seeds)
        rot = i % n
        seeds = seeds[rot:] + seeds[:rot]
        n_test = max(1 if n >= 3 and test_fraction > 0 else 0, int(round(test_fraction * n)))
        n_val = max(1 if n >= 3 and val_fraction > 0 else 0, int(round(val_fraction * n)))
        n_test, n_val = min(n_test, n - 1), min(n_val, max(n - 1 - n_test, 0))
        for j, seed in enumerate(seeds):
            group_split[(scen, seed)] = "test" if j < n_test else "val" if j < n_test + n_val else "train"
    return {s.name: group_split[s.group] for s in sources}
