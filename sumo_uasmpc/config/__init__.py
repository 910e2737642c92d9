"""Validated configuration: the run config (``run``), training files (``training``) and the one
YAML-mapping reader (``yamlfile``). Every file the tool reads is validated here with pydantic
models that reject unknown keys; runtime code receives frozen objects."""

from sumo_uasmpc.config.run import (
    PROJECT_ROOT,
    ConfigError,
    EgoConfig,
    LoggingConfig,
    PerceptionConfig,
    PlannerConfig,
    PredictorConfig,
    RunConfig,
    ScenarioConfig,
    load_config,
    parse_overrides,
    resolve_paths,
    set_dotted,
    validate_config,
)

__all__ = [
    "PROJECT_ROOT", "ConfigError", "EgoConfig", "LoggingConfig", "PerceptionConfig", "PlannerConfig",
    "PredictorConfig", "RunConfig", "ScenarioConfig", "load_config", "parse_overrides", "resolve_paths",
    "set_dotted", "validate_config",
]
