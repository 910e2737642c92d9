"""Validated models of the scenario generator's files: suite files and ``scenario.yaml``.

A suite file (``configs/suites/*.yaml``) lists scenarios to generate::

    name: standard                  # optional
    description: ...                # optional
    scenarios:
      - {name: roundabout-left-low, layout: roundabout, maneuver: left, density: low, seed: 125}
      # optional per entry: lanes, speed [m/s], approach_length [m], time_limit [s]

A ``scenario.yaml`` describes one generated scenario folder; the generator writes it from
:class:`ScenarioFile` and ``load_scenario_dir`` reads it back through the same model.

Both are read strictly, like the run config: unknown keys, wrong types, out-of-range values
and entries that do not fit their layout (a manoeuvre the layout does not offer, a density level
of the other family, geometry the layout cannot hold) are each one ``ScenarioError`` naming the
file and the field (``scenarios[3].maneuver``, ``files.net``). The defaults of a scenario
(density, seed, the layout's geometry) live in ``ScenarioSpec`` and the layout catalogue, not
here: a suite entry states its density and seed, and an omitted geometry value means the
layout's default.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal, Mapping, Optional

from pydantic import BaseModel, Field, StrictBool, StrictStr, ValidationError, field_validator, model_validator

from sumo_uasmpc.config.base import Strict
from sumo_uasmpc.config.base import first_problem
from sumo_uasmpc.config.yamlfile import read_mapping
from sumo_uasmpc.scenarios.errors import FieldError, ScenarioError
from sumo_uasmpc.scenarios.layouts import LAYOUTS, MANEUVERS, layout_params
from sumo_uasmpc.scenarios.traffic import DENSITY_UNIT, PEDESTRIAN_UNIT, density_value
from sumo_uasmpc.scenarios.xmlfiles import fmt

__all__ = [
    "SCENARIO_FORMAT",
    "ScenarioFields",
    "ScenarioFile",
    "SuiteFile",
    "SuiteScenario",
    "check_scenario_fields",
    "default_scenario_name",
    "read_scenario_file",
    "read_suite_file",
    "validation_error",
]

#: Version of the ``scenario.yaml`` layout (``format:``).
SCENARIO_FORMAT = 1
#: What a scenario folder may be called (it is a folder name inside the output folder).
FOLDER_NAME = r"^[A-Za-z0-9_.-]+$"

Count = Annotated[int, Field(strict=True, ge=0)]
Real = Annotated[float, Field(strict=True, allow_inf_nan=False)]  # ints allowed, bools and strings not


def validation_error(exc: ValidationError, file: object) -> ScenarioError:
    """The first problem of a pydantic ``ValidationError`` as one ``ScenarioError`` line naming
    ``file`` and the field."""
    field, message = first_problem(exc)
    return ScenarioError(file, field or "<file>", message)


def default_scenario_name(layout: str, maneuver: str, density: object, seed: int) -> str:
    """The folder name of a scenario that has none: ``<layout>-<maneuver>-<level or N vph>-s<seed>``."""
    d = density if isinstance(density, str) else f"{fmt(float(density))}vph"  # type: ignore[arg-type]
    return f"{layout}-{maneuver}-{d}-s{seed}"


class ScenarioFields(Strict):
    """What to generate: layout, ego manoeuvre, density (a level name of the layout's family or
    a number [veh/h/lane]), traffic seed, optional geometry overrides (lanes; speed [m/s];
    approach_length [m]) and time limit [s] after the ego's departure."""

    layout: StrictStr
    maneuver: StrictStr
    density: Any  # level name or number: which levels exist depends on the layout (checked below)
    seed: Count
    lanes: Optional[Annotated[int, Field(strict=True)]] = None
    speed: Optional[Real] = None
    approach_length: Optional[Real] = None
    time_limit: Optional[Real] = Field(default=None, gt=0, le=3600)

    @field_validator("density", mode="before")
    @classmethod
    def _number_text(cls, value: Any) -> Any:
        """A number given as text ('450', e.g. from the command line) is that number."""
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                return value  # a level name, checked against the layout
        return value

    @model_validator(mode="after")
    def _fits_the_layout(self) -> "ScenarioFields":
        if self.layout not in LAYOUTS:
            raise FieldError("layout", f"unknown layout {self.layout!r}; choose one of {list(LAYOUTS)}")
        info = LAYOUTS[self.layout]
        if self.maneuver not in info.maneuvers:
            what = "unknown manoeuvre" if self.maneuver not in MANEUVERS else "manoeuvre not offered by this layout:"
            raise FieldError("maneuver", f"{what} {self.maneuver!r}; {self.layout} offers {list(info.maneuvers)}")
        layout_params(self.layout, self.lanes, self.speed, self.approach_length)
        density_value(self.density, info.family)
        return self

    def density_value(self) -> tuple[float, Optional[str]]:
        """(density [veh/h/lane], level name or None)."""
        return density_value(self.density, LAYOUTS[self.layout].family)


def check_scenario_fields(fields: Mapping[str, Any], file: object) -> ScenarioFields:
    """Validate the fields of one scenario (``ScenarioSpec`` as a mapping); ScenarioError
    naming ``file`` and the field otherwise."""
    try:
        return ScenarioFields.model_validate(dict(fields))
    except ValidationError as exc:
        raise validation_error(exc, file) from None


class SuiteScenario(ScenarioFields):
    """One suite entry: :class:`ScenarioFields` plus the folder ``name`` (default:
    :func:`default_scenario_name`)."""

    name: Optional[Annotated[str, Field(strict=True, pattern=FOLDER_NAME)]] = None

    def folder_name(self) -> str:
        return self.name or default_scenario_name(self.layout, self.maneuver, self.density, self.seed)


class SuiteFile(Strict):
    """A suite file (see the module docstring); folder names are unique."""

    name: Optional[StrictStr] = None
    description: Optional[StrictStr] = None
    scenarios: list[SuiteScenario] = Field(min_length=1)

    @model_validator(mode="after")
    def _unique_names(self) -> "SuiteFile":
        seen: set[str] = set()
        for i, entry in enumerate(self.scenarios):
            name = entry.folder_name()
            if name in seen:
                raise FieldError(f"scenarios[{i}].name", f"must be a unique folder name, {name!r} is taken")
            seen.add(name)
        return self


class Geometry(Strict):
    """The geometry a scenario was built with (the layout's default or the overrides)."""

    lanes: Annotated[int, Field(strict=True, ge=1)]
    speed_m_s: Real = Field(gt=0)
    approach_length_m: Real = Field(gt=0)
    signalized: StrictBool
    pedestrian_crossings: StrictBool


class DensityInfo(Strict):
    """The stated background density: the level it came from (or None) and its value."""

    level: Optional[StrictStr]
    value: Real = Field(gt=0)
    unit: Literal[DENSITY_UNIT]  # type: ignore[valid-type]


class PedestrianInfo(Strict):
    value: Real = Field(ge=0)
    unit: Literal[PEDESTRIAN_UNIT]  # type: ignore[valid-type]


class EgoInfo(Strict):
    """The ego's route (edge ids), departure [s] and time limit [s] after it."""

    route: list[StrictStr] = Field(min_length=1)
    depart_s: Real = Field(ge=0)
    time_limit_s: Real = Field(gt=0)


class TrafficInfo(Strict):
    """What the route file holds: departure window [s], vehicle counts, persons."""

    window_s: tuple[Real, Real]
    vehicles: Count
    vehicles_by_class: dict[str, Count]
    persons: Count
    vehicles_by_source: dict[str, Count]


class FilesInfo(Strict):
    """File names inside the folder: the network, the route files, the netconvert sources."""

    net: StrictStr
    routes: list[StrictStr] = Field(min_length=1)
    sources: list[StrictStr]


class ScenarioFile(Strict):
    """``scenario.yaml``: what a generated folder is, enough to regenerate its traffic."""

    format: Literal[SCENARIO_FORMAT]  # type: ignore[valid-type]
    name: StrictStr
    layout: StrictStr
    maneuver: StrictStr
    geometry: Geometry
    density: DensityInfo
    pedestrians: PedestrianInfo
    seed: Count
    ego: EgoInfo
    traffic: TrafficInfo
    files: FilesInfo
    sumo_version: StrictStr

    @model_validator(mode="after")
    def _describes_a_scenario(self) -> "ScenarioFile":
        # the scenario it states must be one the generator can build again (write_traffic does)
        where = {"lanes": "geometry.lanes", "speed": "geometry.speed_m_s",
                 "approach_length": "geometry.approach_length_m", "density": "density.value",
                 "time_limit": "ego.time_limit_s"}
        try:
            ScenarioFields.model_validate(self.spec_fields())
        except ValidationError as exc:
            field, message = first_problem(exc)
            raise FieldError(where.get(field, field), message) from None
        if self.density.level is not None and self.density_value() != (self.density.value, self.density.level):
            raise FieldError("density.value", f"{self.density.value} is not the value of level {self.density.level!r}")
        return self

    def spec_fields(self) -> dict[str, Any]:
        """The ``ScenarioSpec`` fields this folder was generated from (explicit geometry)."""
        g = self.geometry
        return {"layout": self.layout, "maneuver": self.maneuver, "density": self.density.level or self.density.value,
                "seed": self.seed, "lanes": g.lanes, "speed": g.speed_m_s, "approach_length": g.approach_length_m,
                "time_limit": self.ego.time_limit_s}

    def density_value(self) -> tuple[float, Optional[str]]:
        return density_value(self.density.level or self.density.value, LAYOUTS[self.layout].family)


def _read(path: Path | str, model: type[BaseModel], whole_file_field: str) -> Any:
    file = Path(path)
    if not file.is_file():
        raise ScenarioError(file, whole_file_field, "file not found")
    data = read_mapping(file, lambda msg: ScenarioError(file, whole_file_field, msg))
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise validation_error(exc, file) from None


def read_suite_file(path: Path | str) -> SuiteFile:
    """Read and validate a suite file; ScenarioError(file, field, message) on any problem
    (field 'suite' when the file is missing or not a YAML mapping)."""
    return _read(path, SuiteFile, "suite")


def read_scenario_file(path: Path | str) -> ScenarioFile:
    """Read and validate a ``scenario.yaml``; ScenarioError(file, field, message) on any problem
    (field 'scenario.yaml' when the file is missing or not a YAML mapping)."""
    return _read(path, ScenarioFile, "scenario.yaml")
