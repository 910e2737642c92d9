"""Sweep files: a base run config and a grid over config fields, expanded into validated runs.

A sweep file is YAML::

    name: smoke                      # optional, default: the file's stem
    base: ../default.yaml            # a run config file (relative to this file), or a mapping
    set:                             # optional fixed overrides for every run (dotted keys)
      scenario.time_limit: 15
    grid:                            # dotted config keys -> lists of values (cartesian product)
      planner.alpha: [0.5, 2]
      seed: [0, 1]
    scenarios: [suite/*]             # optional: scenario folders (scenario.dir), globs allowed
    also:                            # optional: more grids, each a mapping like grid: whose
      - planner.alpha: [1.0]         #  axes replace (or add to) the main grid's axes; e.g.
        predictor.calibration: [fitted]  # the fitted covariances at alpha 1 only

The runs are the main grid's cartesian product followed by each ``also`` grid's, a point that
two grids share run once. Every run's ``params`` hold every swept key of every grid: a key a
grid does not vary takes the run's resolved config value there (e.g. ``predictor.calibration``
'none' in the main grid above), so the results table has no holes.

Every grid point is validated with :func:`sumo_uasmpc.config.validate_config` before anything
runs; a bad point raises ``ConfigError`` naming the sweep file and the field (``grid.<key>``,
``set.<key>``, ``base.<key>`` or ``scenarios[i]``). Each run's id is the hash of its fully
resolved config (seed included), so the same run always has the same id and folder.
"""

from __future__ import annotations

import copy
import glob
import itertools
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional


from sumo_uasmpc.config import PROJECT_ROOT, ConfigError, RunConfig, set_dotted, validate_config
from sumo_uasmpc.config.yamlfile import read_mapping

#: Top-level keys a sweep file may have.
SWEEP_KEYS = ("name", "base", "set", "grid", "scenarios", "also")
#: The grid axis that ``scenarios:`` adds.
SCENARIO_DIR_KEY = "scenario.dir"


@dataclass(frozen=True)
class RunSpec:
    """One grid point: ``run_id`` (16 hex digits, ``config.config_hash()``), the swept values
    ``params`` as ``((dotted_key, value), ...)`` in grid order, and the resolved config."""

    run_id: str
    params: tuple[tuple[str, Any], ...]
    config: RunConfig

    @property
    def param_dict(self) -> dict[str, Any]:
        return dict(self.params)


@dataclass(frozen=True)
class Sweep:
    """A validated sweep: its ``name``, the ``source`` file, the swept keys in order and the runs
    (one per grid point, in cartesian-product order, ids unique)."""

    name: str
    source: str
    keys: tuple[str, ...]
    runs: tuple[RunSpec, ...]

    def manifest(self) -> dict[str, Any]:
        """JSON-able description written into the result folder (``sweep.json``)."""
        return {
            "name": self.name,
            "source": self.source,
            "keys": list(self.keys),
            "runs": [{"run_id": r.run_id, "params": _plain(r.param_dict)} for r in self.runs],
        }


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value


def _find(path: str, roots: tuple[Path, ...]) -> Optional[Path]:
    p = Path(path).expanduser()
    if p.is_absolute():
        return p if p.exists() else None
    for root in roots:
        if (root / p).exists():
            return (root / p).resolve()
    return None


def _read_yaml(path: Path, source: str, field: str) -> dict[str, Any]:
    return read_mapping(path, lambda msg: ConfigError(source, field, msg))


def _scenario_dirs(entries: Any, source: str, roots: tuple[Path, ...]) -> list[str]:
    if not isinstance(entries, list) or not entries:
        raise ConfigError(source, "scenarios", "must be a non-empty list of scenario folders")
    out: list[str] = []
    for i, entry in enumerate(entries):
        if not isinstance(entry, str):
            raise ConfigError(source, f"scenarios[{i}]", f"must be a folder path (got {entry!r})")
        if any(c in entry for c in "*?["):
            matches: list[str] = []
            for root in roots:
                pattern = entry if Path(entry).is_absolute() else str(root / entry)
                matches = sorted(m for m in glob.glob(pattern) if Path(m).is_dir())
                if matches:
                    break
            if not matches:
                raise ConfigError(source, f"scenarios[{i}]", f"no folder matches {entry!r}")
            out += [str(Path(m).resolve()) for m in matches]
        else:
            found = _find(entry, roots)
            if found is None or not found.is_dir():
                raise ConfigError(source, f"scenarios[{i}]", f"scenario folder not found: {entry}")
            out.append(str(found))
    return out


def _axes(grid: dict, where: str, source: str, has_scenarios: bool) -> dict[str, list[Any]]:
    """A grid mapping's axes (dotted key -> non-empty list), errors naming ``where.<key>``."""
    axes: dict[str, list[Any]] = {}
    for key, values in grid.items():
        key = str(key)
        if not isinstance(values, list):
            raise ConfigError(source, f"{where}.{key}", f"must be a list of values (got {values!r})")
        if not values:
            raise ConfigError(source, f"{where}.{key}", "empty list: the grid has no points")
        if key == SCENARIO_DIR_KEY and has_scenarios:
            raise ConfigError(source, f"{where}.{key}", "given both here and as scenarios:")
        axes[key] = values
    return axes


def _dotted(cfg: RunConfig, key: str) -> Any:
    """The resolved config's value at a dotted key (``planner.alpha``)."""
    value: Any = cfg
    for part in key.split("."):
        value = getattr(value, part)
    return value


def _field_origin(field: str, grid_keys: list[str], set_keys: list[str], grid_name: str = "grid") -> str:
    """Name the sweep-file section an invalid field came from (``grid.``/``also[i].``/``set.``/``base.``)."""
    for prefix, keys in ((grid_name, grid_keys), ("set", set_keys)):
        for key in keys:
            if field == key or field.startswith(key + ".") or key.startswith(field + "."):
                return f"{prefix}.{field}"
    return f"base.{field}" if field else "base"


def load_sweep(path: Path | str) -> Sweep:
    """Read, expand and validate a sweep file (see the module docstring).

    Raises ``ConfigError`` (one line: the sweep file and the field) on any problem: a missing
    or malformed file, an unknown top-level key, an empty grid or empty value list, an unknown
    config key, a value out of range (e.g. ``planner.alpha <= 0``), duplicate grid points.
    """
    from sumo_uasmpc.config import resolve_paths  # the same path rules as `run`

    path = Path(path)
    source = str(path)
    if not path.is_file():
        raise ConfigError(source, "", "sweep file not found")
    spec = _read_yaml(path, source, "")
    unknown = [k for k in spec if k not in SWEEP_KEYS]
    if unknown:
        raise ConfigError(source, str(unknown[0]), f"unknown key (expected one of {', '.join(SWEEP_KEYS)})")
    roots = (path.parent.resolve(), Path.cwd(), PROJECT_ROOT)

    base = spec.get("base", {})
    base_dir = path.parent.resolve()
    if isinstance(base, str):
        found = _find(base, roots)
        if found is None or not found.is_file():
            raise ConfigError(source, "base", f"run config not found: {base}")
        base_data = _read_yaml(found, source, "base")
        base_dir = found.parent
    elif isinstance(base, dict):
        base_data = copy.deepcopy(base)
    else:
        raise ConfigError(source, "base", "must be a config file path or a mapping")

    fixed = spec.get("set") or {}
    if not isinstance(fixed, dict):
        raise ConfigError(source, "set", "must be a mapping of dotted keys to values")
    grid = spec.get("grid") or {}
    if not isinstance(grid, dict):
        raise ConfigError(source, "grid", "must be a mapping of dotted keys to lists of values")
    axes: dict[str, list[Any]] = {}
    if "scenarios" in spec:
        axes[SCENARIO_DIR_KEY] = _scenario_dirs(spec["scenarios"], source, roots)
    axes.update(_axes(grid, "grid", source, has_scenarios=SCENARIO_DIR_KEY in axes))
    if not axes:
        raise ConfigError(source, "grid", "empty grid: give at least one key with a list of values")
    also = spec.get("also") or []
    if not isinstance(also, list) or not all(isinstance(g, dict) and g for g in also):
        raise ConfigError(source, "also", "must be a list of non-empty grid mappings")
    grids = [(axes, "grid")] + [({**axes, **_axes(g, f"also[{i}]", source, has_scenarios=False)}, f"also[{i}]")
                                for i, g in enumerate(also)]
    keys = list(dict.fromkeys(k for g, _ in grids for k in g))

    runs: list[RunSpec] = []
    seen: dict[str, tuple] = {}
    for g_axes, where in grids:
        g_keys = list(g_axes)
        mine: set[str] = set()
        for values in itertools.product(*g_axes.values()):
            data = copy.deepcopy(base_data)
            for key, value in fixed.items():
                set_dotted(data, str(key), copy.deepcopy(value), source)
            point = tuple(zip(g_keys, values))
            for key, value in point:
                if key == SCENARIO_DIR_KEY:
                    set_dotted(data, "scenario.name", None, source)  # a folder replaces the default
                set_dotted(data, key, copy.deepcopy(value), source)
            # per-episode progress bars are never shown in a sweep; keep the flag out of the run id
            set_dotted(data, "logging.progress", False, source)
            try:
                cfg = validate_config(data, source)
            except ConfigError as exc:
                field = _field_origin(exc.field, g_keys, [str(k) for k in fixed], where)
                raise ConfigError(source, field, exc.message) from None
            cfg = resolve_paths(cfg, base_dir)
            run_id = cfg.config_hash()
            if run_id in mine:
                raise ConfigError(source, where, f"duplicate grid points {dict(seen[run_id])} and {dict(point)}")
            mine.add(run_id)
            if run_id in seen:  # the same run from an earlier grid: run once
                continue
            given = dict(point)
            full = tuple((k, given[k] if k in given else _plain(_dotted(cfg, k))) for k in keys)
            seen[run_id] = point
            runs.append(RunSpec(run_id, full, cfg))
    name = str(spec.get("name") or path.stem)
    return Sweep(name=name, source=str(path.resolve()), keys=tuple(keys), runs=tuple(runs))
