"""Validated run configuration.

A config is YAML data (never import strings). ``load_config`` reads a file, applies
``--set key=value`` overrides with dotted keys, and validates the result with pydantic models
that reject unknown keys and out-of-range values. Every problem becomes one ``ConfigError``
whose message names the file and the dotted field, e.g.::

    configs/default.yaml: planner.p: Input should be less than 1 (got 1.5)

Every number is finite (``.inf`` and ``.nan`` are refused) and bounded where it could exhaust
the machine or overflow downstream: the limits are the module constants below (seed, density,
durations, step length, the covariance scales alpha and sigma2).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Annotated, Any, Literal, Optional

import yaml
from pydantic import BeforeValidator, Field, ValidationError, field_validator, model_validator

from sumo_uasmpc.config.base import FieldProblem, Strict, first_problem
from sumo_uasmpc.config.yamlfile import read_mapping

#: The repository root: default scenarios, networks and configs are found relative to it.
PROJECT_ROOT = Path(__file__).resolve().parents[2]

#: Largest seed: SUMO reads ``--seed`` as a C int (numpy's legacy seed would take 2**32 - 1).
SEED_MAX = 2**31 - 1
#: [veh/h] generated traffic on a user network (whole network): 28 insertions per second; 1e9
#: made randomTrips take 6 GB. Default scenarios bound their own densities [veh/h/lane].
USER_DENSITY_MAX = 1e5
#: [s] longest episode (time limit) and latest ego departure: one hour of simulated time.
DURATION_MAX = 3600.0
#: [s] shortest SUMO step: finer steps only multiply the log (one row per step) and the time.
STEP_MIN = 0.05
#: Covariance scale bounds: alpha * Sigma and its inverse square root, which the planner's
#: keep-out rows use, stay far from overflow and underflow for any predictor's Sigma.
ALPHA_MIN, ALPHA_MAX = 1e-3, 1e3
#: [m^2] bounds of the constant-velocity model's per-step variance (the paper's 0.02).
SIGMA2_MIN, SIGMA2_MAX = 1e-6, 1e4


class ConfigError(ValueError):
    """A configuration problem; ``str()`` is one line naming the file and field."""

    def __init__(self, source: str, field: str, message: str) -> None:
        self.source, self.field, self.message = source, field, message
        super().__init__(f"{source}: {field}: {message}" if field else f"{source}: {message}")


def _edge_id(value: Any) -> Any:
    """SUMO edge ids are strings, but OSM-derived ones look like numbers (``-164719876``):
    ``--set`` parses values as YAML, so integers are taken back as the id they spell."""
    return str(value) if isinstance(value, int) and not isinstance(value, bool) else value


EdgeId = Annotated[str, BeforeValidator(_edge_id)]


class ScenarioConfig(Strict):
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
    density: Optional[float] = Field(default=None, gt=0, le=USER_DENSITY_MAX,
                                     description="[veh/h/lane] with name, [veh/h] over the whole network "
                                                 "with net: generated traffic")
    ego_from: Optional[EdgeId] = None
    ego_to: Optional[EdgeId] = None
    ego_route: tuple[EdgeId, ...] = ()
    ego_depart: Optional[float] = Field(default=None, ge=0, le=DURATION_MAX, description="[s] ego insertion time")
    time_limit: Optional[float] = Field(default=None, gt=0, le=DURATION_MAX, description="[s] episode length cap")
    step_length: float = Field(default=0.1, ge=STEP_MIN, le=1.0, description="[s] SUMO step")
    radius: float = Field(default=100.0, gt=0, le=500,
                          description="[m] neighbour query radius (yielding to 50 km/h traffic needs 6 s of view)")
    end_on_at_fault_collision: bool = Field(
        default=False, description="end the episode at the first at-fault collision (nuPlan goes on)")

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


class PredictorConfig(Strict):
    """Which predictor forecasts the neighbours: ``name`` is any name registered in
    ``prediction.registry`` (the shipped 'constant_velocity', 'trajectron', 'haicu', or one
    added with ``register_predictor``); ``sigma2`` [m^2] is the constant-velocity model's fixed
    per-step variance (the paper's 0.02); ``checkpoint`` a learned model's file (None: the
    shipped default of the horizon); ``calibration: fitted`` multiplies the predictor's step-t
    covariances by the factors ``sumo-uasmpc calibrate`` fitted (before the planner's alpha;
    for a level map the factors of the planner's chance level ``planner.p``),
    ``none`` uses them as the predictor gives them; ``mode_rule``: which of a learned
    predictor's modes reach the planner, ``default`` (at most 3, none below 0.05, the shipped
    models' rule), ``all``, or ``mass=F,max=N,min=F`` (``prediction.modes.ModeRule.parse``;
    constant velocity has one mode, so the rule does not change it)."""

    name: str = "constant_velocity"
    sigma2: float = Field(default=0.02, ge=SIGMA2_MIN, le=SIGMA2_MAX)
    checkpoint: Optional[Path] = None
    calibration: Literal["none", "fitted"] = "none"
    mode_rule: str = "default"

    @field_validator("mode_rule")
    @classmethod
    def _mode_rule(cls, value: str) -> str:
        from sumo_uasmpc.prediction.modes import ModeRule  # numpy only: no torch

        if value.strip() != "default":
            ModeRule.parse(value)  # ValueError names the accepted forms
        return value.strip()

    def mode_rule_object(self):
        """The ``ModeRule`` of ``mode_rule``, or None for ``default`` (the predictor's own)."""
        from sumo_uasmpc.prediction.modes import ModeRule

        return None if self.mode_rule == "default" else ModeRule.parse(self.mode_rule)

    @field_validator("name")
    @classmethod
    def _registered(cls, value: str) -> str:
        from sumo_uasmpc.prediction.registry import PREDICTORS  # numpy only: no torch

        if value not in PREDICTORS:
            raise ValueError(f"unknown predictor {value!r}; registered: {', '.join(sorted(PREDICTORS))}")
        return value


class PlannerConfig(Strict):
    """UA-SMPC settings (see ``sumo_uasmpc.planning.uasmpc``).

    horizon: 'short' (3 s at 0.3 s) or 'long' (8 s at 0.8 s); p: per-step chance level;
    alpha: covariance scale (Sigma -> alpha Sigma); policy: 'mode_controls' (fast default, same
    optimum) or 'feedback' (the paper's h + K gains); modes: Xi; a_max: padded neighbour count.
    solver: 'fatrop' (default) or 'ipopt', both exact (``planning.config.UASMPCConfig``).
    Chosen by measurement on the 96 constant-velocity suite runs, FATROP / IPOPT: at-fault runs
    3 / 3, fallback steps 0.40 / 0.73 %, least-violation steps 0.30 / 0.67 %, progress 0.999 /
    0.999, score 0.888 / 0.892, plan time median 6.1 / 9.7 ms; infeasible:
    what a step with no feasible plan drives: 'fallback' (default: the previous plan shifted,
    else braking) or 'least_violation' (the exact-penalty plan of least keep-out violation,
    status 'violation'). Chosen by measurement: on the 96 constant-velocity suite runs both
    arrive in all 96 with 2-3 at-fault runs and the same progress, but with the HAICU-style
    predictor (alpha 1, long, the six medium scenarios) the least-violation plan swerved around
    the wide forecasts into at-fault contacts in 6 of 6 runs (score 0), braking in 0 of 6
    (docs/closed_loop.md). The planner library's own default stays 'least_violation' (a caller
    gets the plan); penalty: the exact penalty's weight; max_iter: the iteration limit, which
    is what bounds a solve (a time limit would make results depend on the machine's load:
    max_cpu_time is only a safety net); at_limit: what a step drives whose solver stopped
    unconverged (at that limit, or stalled: FATROP's tiny steps), 'iterate' (default: the last
    iterate when it keeps out of every region, the same test a converged plan passes, else the
    fallback) or 'fallback'. Chosen by measurement (HAICU-style, alpha 1, long, the six medium
    scenarios, seeds 0-5: fallback steps 6.9 % -> 5.1 %, score 0.55 -> 0.70; docs/closed_loop.md,
    "The iteration limit"). chain_max_iter: the iteration limit of a solve that follows a step
    without a feasible plan (null by default: max_iter): infeasible steps come in chains, and 15
    (about twice a feasible solve's iterations) bounds one to about twice a feasible step (8x
    without), at 1-1.5 points more fallback steps with the learned predictors
    (docs/closed_loop.md, "Infeasible chains"), which is why it is not the default; a global
    ``max_iter: 20`` bounds it too, at two to four times the fallback steps. rescue: 'none'
    (default) or the other solver, which re-solves a step the first stopped at its iteration
    limit (or failed on numerically) from the same start; its plan drives when it converged (docs/closed_loop.md,
    "Rescuing a failed solve").
    lateral_weight: the tracking weight across the reference path is ``lateral_weight`` x q
    (1: the paper's isotropic Q; 10 by default: with an isotropic Q the expected cost trades a
    metre off the lane for a metre of progress, and the plan left the road to pass stopped cars
    and cut turns, measured); keepout_frame: 'path' (default) or 'current' (the paper's overlap
    rectangles; ``planning.keepout``).
    q, r1, r2: the cost weights Q, R1, R2 (diagonal, equal on both axes). The paper gives no
    values. R2 penalises the change of velocity per step, so with one number for both horizons
    the long horizon's 0.8 s steps would penalise the turning itself (v omega dt per step)
    (0.8 / 0.3)^2 = 7x more than the short one's, and the plan cuts curves (measured: 0.8 m
    inside a 20 m roundabout with no other vehicle). ``r2`` is therefore the weight at
    dt = 0.3 s and is scaled by (0.3 s / dt)^2 (``planner_weights``), which keeps the
    trade-off between tracking and acceleration the same on both horizons.
    """

    horizon: Literal["short", "long"] = "short"
    p: float = Field(default=0.95, gt=0, lt=1)
    alpha: float = Field(default=1.0, ge=ALPHA_MIN, le=ALPHA_MAX)
    policy: Literal["mode_controls", "feedback"] = "mode_controls"
    modes: int = Field(default=3, ge=1, le=10)
    a_max: int = Field(default=8, ge=0, le=64)
    solver: Literal["ipopt", "fatrop"] = "fatrop"
    infeasible: Literal["least_violation", "fallback"] = "fallback"
    penalty: float = Field(default=1.0e5, gt=0, le=1e9, description="exact-penalty weight of the keep-out slacks")
    max_iter: int = Field(default=100, ge=1, le=10000, description="solver iteration limit per solve")
    chain_max_iter: Optional[int] = Field(
        default=None, ge=1, le=10000,
        description="iteration limit of a solve that follows a step without a feasible plan (an infeasible "
                    "chain); null (default): max_iter")
    at_limit: Literal["fallback", "iterate"] = Field(
        default="iterate", description="what a step whose solver stopped unconverged (iteration limit, stall) "
                                       "drives: the solver's last iterate when it keeps out of every region, "
                                       "or the fallback")
    rescue: Literal["none", "ipopt", "fatrop"] = Field(
        default="none", description="the other solver, which re-solves a step the first stopped at its iteration "
                                    "limit or failed on numerically ('none': the fallback drives)")
    max_cpu_time: float = Field(default=5.0, gt=0, le=60,
                                description="[s] IPOPT time limit per solve (a safety net: max_iter decides)")
    q: float = Field(default=1.0, gt=0, le=1e4, description="tracking weight Q (both axes) [1/m^2]")
    r1: float = Field(default=0.5, gt=0, le=1e4, description="control-tracking weight R1 [s^2/m^2]")
    r2: float = Field(default=2.0, gt=0, le=1e4,
                      description="smoothness weight R2 at dt = 0.3 s [s^2/m^2]; scaled by (0.3 s / dt)^2")
    lateral_weight: float = Field(default=10.0, ge=1, le=1e4,
                                  description="tracking weight across the reference path, as a multiple of q "
                                              "(1: the paper's isotropic cost)")
    keepout_frame: Literal["path", "current"] = Field(
        default="path", description="overlap rectangles follow the reference and predicted headings ('path') "
                                    "or use the current headings for the whole horizon ('current', the paper)")
    warm_shift: Literal["step", "replan"] = Field(
        default="step", description="the warm start shifts the previous plan by one planner step dt ('step') or "
                                    "by the re-planning period scenario.step_length ('replan': fewer iterations "
                                    "on the long horizon, measured in docs/planner.md)")

    @model_validator(mode="before")
    @classmethod
    def _solver_for_policy(cls, data):
        """FATROP solves the stage-wise form, which has no feedback gains: the paper's
        'feedback' policy takes IPOPT unless a solver is named (naming 'fatrop' with it is an
        error naming planner.solver)."""
        if isinstance(data, dict) and data.get("policy") == "feedback":
            if "solver" not in data:
                data = {**data, "solver": "ipopt"}
            if data["solver"] == "fatrop":
                raise FieldProblem("solver", "'fatrop' solves policy 'mode_controls' only; use 'ipopt' for 'feedback'")
            if data.get("rescue") == "fatrop":
                raise FieldProblem("rescue", "'fatrop' solves policy 'mode_controls' only")
        if isinstance(data, dict) and data.get("rescue") not in (None, "none") and \
                data.get("rescue") == data.get("solver", cls.model_fields["solver"].default):
            raise FieldProblem("rescue", f"must be the other solver than planner.solver ({data['rescue']!r}), or 'none'")
        return data

    @model_validator(mode="after")
    def _chain_limit(self) -> "PlannerConfig":
        if self.chain_max_iter is not None and self.chain_max_iter > self.max_iter:
            raise FieldProblem("chain_max_iter", f"must not exceed planner.max_iter ({self.max_iter})")
        return self


#: [s] the planner step at which ``PlannerConfig.r2`` is given (the short horizon's dt).
R2_REFERENCE_DT = 0.3


def planner_weights(planner: "PlannerConfig", dt: float) -> tuple[float, float, float]:
    """(Q, R1, R2) of the NLP for a horizon step of ``dt`` [s] (see ``PlannerConfig``)."""
    return planner.q, planner.r1, planner.r2 * (R2_REFERENCE_DT / dt) ** 2


class EgoConfig(Strict):
    """The ego vehicle (``sim.vehicle``: a tracking controller driving a kinematic bicycle).

    Footprint [m]; wheelbase and rear_axle_to_center [m]; max_steering_angle [rad] (road
    wheels; 0.61 = 35 deg) and max_steering_rate [rad/s]; max_accel / max_decel [m/s^2] of the
    vehicle (the reference accelerates at max_accel too: 1.5 m/s^2 keeps nuPlan's 2.4 m/s^2
    comfort bound also while steering, where nuPlan adds d (omega^2 + omega_dot) to it);
    comfort_decel [m/s^2]: the reference's stopping deceleration (red lights, gates, route
    end, leaders), with max_decel left for emergencies; the reference's desired speed: ``desired_speed`` [m/s] when given, else
    ``desired_speed_ratio`` x the current lane's limit (so that urban roads and motorways both
    get a speed just below their limit), capped by the limit either way; ``max_speed`` [m/s] of
    the ego's SUMO vType (what the SUMO-driven expert may reach)."""

    length: float = Field(default=4.8, gt=0, le=20)
    width: float = Field(default=1.8, gt=0, le=5)
    wheelbase: float = Field(default=2.8, gt=0, le=10)
    rear_axle_to_center: float = Field(default=1.4, ge=0, le=5)
    max_steering_angle: float = Field(default=0.61, gt=0, lt=1.5)
    max_steering_rate: float = Field(default=0.7, gt=0, le=10)
    desired_speed: Optional[float] = Field(default=None, gt=0, le=70)
    desired_speed_ratio: float = Field(default=0.9, gt=0, le=1)
    max_speed: float = Field(default=40.0, gt=0, le=70)
    max_accel: float = Field(default=1.5, gt=0, le=10)
    max_decel: float = Field(default=8.0, gt=0, le=15)
    comfort_decel: float = Field(default=3.0, gt=0, le=10)

    @model_validator(mode="after")
    def _geometry(self) -> "EgoConfig":
        if self.rear_axle_to_center > self.length / 2:
            raise ValueError("rear_axle_to_center must lie within the footprint (<= length / 2)")
        if self.comfort_decel > self.max_decel:
            raise ValueError("comfort_decel must not exceed max_decel")

        return self


class PerceptionConfig(Strict):
    """The simulated detector that turns each agent's true class into class probabilities
    (``sumo_uasmpc.sim.perception.PerceptionModel``): noise 0 gives one-hot vectors; correlation is
    the per-step AR(1) coefficient of its errors; bias_scale the per-agent bias. Seeded with
    the run's seed."""

    noise: float = Field(default=0.5, ge=0, le=1)
    correlation: float = Field(default=0.9, ge=0, lt=1)
    bias_scale: float = Field(default=0.5, ge=0, le=10)


class LoggingConfig(Strict):
    """What the per-step log keeps. ``predictions`` stores each step's GMM means/covariances and
    the planned trajectory (needed by ``render``; costs disk)."""

    predictions: bool = True
    progress: bool = True


class RunConfig(Strict):
    """One closed-loop episode: scenario x predictor x planner x seed."""

    seed: int = Field(default=0, ge=0, le=SEED_MAX)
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


def validate_config(data: dict[str, Any], source: str) -> RunConfig:
    """Validate a config dict; raise ``ConfigError`` naming ``source`` and the first bad field."""
    try:
        return RunConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(source, *first_problem(exc)) from None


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
