"""Validated run configuration.

A config is YAML data (never import strings). ``load_config`` reads a file, applies
``--set key=value`` overrides with dotted keys, and validates the result with pydantic models
that reject unknown keys and out-of-range values. Every problem becomes one ``ConfigError``
whose message names the file and the dotted field, e.g.::

    configs/default.yaml: planner.p: Input should be less than 1 (got 1.5)
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Literal, Optional

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from sumo_uasmpc.config.yamlfile import read_mapping

#: The repository root: default scenarios, networks and configs are found relative to it.
PROJECT_ROOT = Path(__file__).resolve().parents[2]


class ConfigError(ValueError):
    """A configuration problem; ``str()`` is one line naming the file and field."""

    def __init__(self, source: str, field: str, message: str) -> None:
        self.source, self.field, self.message = source, field, message
        super().__init__(f"{source}: {field}: {message}" if field else f"{source}: {message}")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ScenarioConfig(_Strict):
    """Which network, traffic and ego route to run.

    Either ``name`` (a default scenario shipped in ``networks/`` and ``routes/``; with
    ``density`` [veh/h/lane] its traffic is regenerated at that density), or ``dir`` (a
    scenario folder written by ``sumo-uasmpc generate``), or ``net`` (any SUMO ``.net.xml``)
    with ``ego_from``/``ego_to`` edges (or an explicit ``ego_route``) and either ``routes``
    files or a ``density`` [veh/h] for generated background traffic.
    """

    name: Optional[str] = "four_way_priority"
    dir: Optional[Path] = Field(default=None, description="scenario folder (sumo-uasmpc generate)")
    net: Optional[Path] = None
    routes: tuple[Path, ...] = ()
    density: Optional[float] = Field(default=None, gt=0,
                                     description="[veh/h/lane] with name, [veh/h] with net: generated traffic")
    ego_from: Optional[str] = None
    ego_to: Optional[str] = None
    ego_route: tuple[str, ...] = ()
    ego_depart: Optional[float] = Field(default=None, ge=0, description="[s] ego insertion time")
    time_limit: Optional[float] = Field(default=None, gt=0, description="[s] episode length cap")
    step_length: float = Field(default=0.1, gt=0, le=1.0, description="[s] SUMO step")
    radius: float = Field(default=50.0, gt=0, description="[m] neighbour query radius")

    @model_validator(mode="after")
    def _one_source(self) -> "ScenarioConfig":
        if self.dir is not None:
            if self.net is not None:
                raise ValueError("give either a scenario folder (dir) or a net file, not both")
            if "name" in self.model_fields_set and self.name:
                raise ValueError("give either a default scenario name or a scenario folder (dir), not both")
            if self.routes or self.ego_from or self.ego_to or self.density is not None:
                raise ValueError("a scenario folder (dir) brings its own traffic and ego route; "
                                 "routes, ego_from, ego_to and density are not allowed with it")
            return self
        if self.net is not None:
            if not self.ego_route and not (self.ego_from and self.ego_to):
                raise ValueError("a user network (net) needs ego_route or both ego_from and ego_to")
        elif not self.name:
            raise ValueError("give either a default scenario name or a net file")
        return self


class PredictorConfig(_Strict):
    """Which predictor forecasts the neighbours. ``sigma2`` [m^2] is the constant-velocity
    model's fixed per-step variance (the paper's 0.02). ``calibration: fitted`` multiplies the
    predictor's step-t covariances by the factors ``sumo-uasmpc calibrate`` fitted (before the
    planner's alpha); ``none`` uses them as the predictor gives them."""

    name: Literal["constant_velocity", "trajectron", "haicu"] = "constant_velocity"
    sigma2: float = Field(default=0.02, gt=0)
    checkpoint: Optional[Path] = None
    calibration: Literal["none", "fitted"] = "none"


class PlannerConfig(_Strict):
    """UA-SMPC settings (see ``sumo_uasmpc.planning.uasmpc``).

    horizon: 'short' (3 s at 0.3 s) or 'long' (8 s at 0.8 s); p: per-step chance level;
    alpha: covariance scale (Sigma -> alpha Sigma); policy: 'mode_controls' (fast default, same
    optimum) or 'feedback' (the paper's h + K gains); modes: Xi; a_max: padded neighbour count.
    """

    horizon: Literal["short", "long"] = "short"
    p: float = Field(default=0.95, gt=0, lt=1)
    alpha: float = Field(default=1.0, gt=0)
    policy: Literal["mode_controls", "feedback"] = "mode_controls"
    modes: int = Field(default=3, ge=1, le=10)
    a_max: int = Field(default=8, ge=0, le=64)
    max_cpu_time: float = Field(default=0.2, gt=0, description="[s] IPOPT time limit per solve")


class EgoConfig(_Strict):
    """The ego vehicle: footprint [m]; the reference's desired speed: ``desired_speed`` [m/s]
    when given, else ``desired_speed_ratio`` x the current lane's limit (so that urban roads and
    motorways both get a speed just below their limit), capped by the limit either way; the
    actuator limits [m/s^2] that turn the planned velocity into the applied one each step;
    ``max_speed`` [m/s] of the ego's SUMO vType (what the SUMO-driven expert may reach)."""

    length: float = Field(default=4.8, gt=0)
    width: float = Field(default=1.8, gt=0)
    desired_speed: Optional[float] = Field(default=None, gt=0)
    desired_speed_ratio: float = Field(default=0.9, gt=0, le=1)
    max_speed: float = Field(default=40.0, gt=0)
    max_accel: float = Field(default=2.0, gt=0)
    max_decel: float = Field(default=8.0, gt=0)


class PerceptionConfig(_Strict):
    """The simulated detector that turns each agent's true class into class probabilities
    (``sumo_uasmpc.sim.perception.PerceptionModel``): noise 0 gives one-hot vectors; correlation is
    the per-step AR(1) coefficient of its errors; bias_scale the per-agent bias. Seeded with
    the run's seed."""

    noise: float = Field(default=0.5, ge=0, le=1)
    correlation: float = Field(default=0.9, ge=0, lt=1)
    bias_scale: float = Field(default=0.5, ge=0)


class LoggingConfig(_Strict):
    """What the per-step log keeps. ``predictions`` stores each step's GMM means/covariances and
    the planned trajectory (needed by ``render``; costs disk)."""

    predictions: bool = True
    progress: bool = True


class RunConfig(_Strict):
    """One closed-loop episode: scenario x predictor x planner x seed."""

    seed: int = Field(default=0, ge=0)
    scenario: ScenarioConfig = ScenarioConfig()
    predictor: PredictorConfig = PredictorConfig()
    planner: PlannerConfig = PlannerConfig()
    ego: EgoConfig = EgoConfig()
    perception: PerceptionConfig = PerceptionConfig()
    logging: LoggingConfig = LoggingConfig()

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (paths as strings)."""
        return json.loads(self.model_dump_json())

    def config_hash(self) -> str:
        """Short stable hash of the resolved config (run ids, caches)."""
        blob = json.dumps(self.to_dict(), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


def set_dotted(data: dict[str, Any], key: str, value: Any, source: str = "--set") -> None:
    """Set ``data['a']['b'] = value`` for ``key='a.b'``, creating levels as needed."""
    parts = key.split(".")
    if not all(parts):
        raise ConfigError(source, key, "malformed dotted key")
    node = data
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(source, key, f"{part!r} is not a section")
        node = child
    node[parts[-1]] = value


def parse_overrides(items: list[str]) -> list[tuple[str, Any]]:
    """``['planner.p=0.9', ...]`` -> ``[('planner.p', 0.9), ...]`` (values parsed as YAML)."""
    out = []
    for item in items:
        if "=" not in item:
            raise ConfigError("--set", item, "expected key=value")
        key, raw = item.split("=", 1)
        try:
            value = yaml.safe_load(raw) if raw.strip() else ""
        except yaml.YAMLError as exc:
            raise ConfigError("--set", key, f"cannot parse value {raw!r}: {exc}") from None
        out.append((key.strip(), value))
    return out


def _format_loc(loc: tuple) -> str:
    return ".".join(str(p) for p in loc)


def validate_config(data: dict[str, Any], source: str) -> RunConfig:
    """Validate a config dict; raise ``ConfigError`` naming ``source`` and the first bad field."""
    try:
        return RunConfig.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        field = _format_loc(err["loc"])
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown key"
        elif "input" in err and not isinstance(err["input"], dict):
            msg = f"{msg} (got {err['input']!r})"
        raise ConfigError(source, field, msg) from None


def load_config(path: Optional[Path], overrides: list[str] | None = None) -> RunConfig:
    """Read a YAML config (or the defaults when ``path`` is None), apply ``key=value``
    overrides, validate. Relative paths inside the file resolve against the project root when
    they exist there, else against the file's folder."""
    source = str(path) if path else "<defaults>"
    data: dict[str, Any] = {}
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(source, "", "config file not found")
        data = read_mapping(path, lambda msg: ConfigError(source, "", msg))
    for key, value in parse_overrides(overrides or []):
        set_dotted(data, key, value)
    cfg = validate_config(data, source)
    base = path.parent if path is not None else Path.cwd()
    return resolve_paths(cfg, base)


def _resolve(p: Optional[Path], base: Path) -> Optional[Path]:
    if p is None or p.is_absolute():
        return p
    for root in (Path.cwd(), PROJECT_ROOT, base):
        if (root / p).exists():
            return (root / p).resolve()
    return (Path.cwd() / p).resolve()


def resolve_paths(cfg: RunConfig, base: Path) -> RunConfig:
    """Resolve relative paths in ``cfg`` (scenario files, checkpoint) as ``load_config`` does:
    against the working directory, the project root, then ``base`` (the config's folder)."""
    sc = cfg.scenario
    sc = sc.model_copy(
        update={"net": _resolve(sc.net, base), "dir": _resolve(sc.dir, base),
                "routes": tuple(_resolve(r, base) for r in sc.routes)}
    )
    pred = cfg.predictor.model_copy(update={"checkpoint": _resolve(cfg.predictor.checkpoint, base)})
    return cfg.model_copy(update={"scenario": sc, "predictor": pred})
