"""Config validation: unknown keys and out-of-range values are rejected with file and field."""

from pathlib import Path

import pytest

from sumo_uasmpc.config import ConfigError, load_config, parse_overrides

ROOT = Path(__file__).resolve().parent.parent


def test_default_config_file_loads():
    cfg = load_config(ROOT / "configs" / "default.yaml")
    assert cfg.scenario.name == "four_way_priority"
    assert cfg.predictor.name == "constant_velocity"
    assert cfg.planner.p == 0.95 and cfg.planner.alpha == 1.0


def test_overrides_are_typed_and_applied():
    cfg = load_config(None, ["planner.alpha=0.25", "planner.horizon=long", "seed=7"])
    assert cfg.planner.alpha == 0.25 and cfg.planner.horizon == "long" and cfg.seed == 7


def test_hash_changes_with_content_only():
    a = load_config(None, ["planner.alpha=2"])
    b = load_config(None, ["planner.alpha=2.0"])
    c = load_config(None, ["planner.alpha=3"])
    assert a.config_hash() == b.config_hash() != c.config_hash()


@pytest.mark.parametrize(
    "override, field",
    [
        ("planner.p=1.5", "planner.p"),
        ("planner.p=0", "planner.p"),
        ("planner.alpha=0", "planner.alpha"),
        ("planner.alpha=-1", "planner.alpha"),
        ("planner.horizon=medium", "planner.horizon"),
        ("planner.typo=3", "planner.typo"),
        ("scenario.density=-5", "scenario.density"),
        ("predictor.name=oracle", "predictor.name"),
        ("seed=-1", "seed"),
    ],
)
def test_bad_values_name_the_field(override, field):
    with pytest.raises(ConfigError) as err:
        load_config(ROOT / "configs" / "default.yaml", [override])
    assert err.value.field == field
    assert str(err.value).startswith(str(ROOT / "configs" / "default.yaml"))


def test_unknown_top_level_key_in_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("seed: 1\nplaner:\n  p: 0.9\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: planer: unknown key"):
        load_config(bad)


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.yaml")
    broken = tmp_path / "broken.yaml"
    broken.write_text("seed: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(broken)


def test_user_network_needs_an_ego_route():
    with pytest.raises(ConfigError, match="ego_route or both ego_from and ego_to"):
        load_config(None, ["scenario.net=foo.net.xml", "scenario.name=null"])


def test_override_syntax_errors():
    with pytest.raises(ConfigError):
        parse_overrides(["planner.p"])
    with pytest.raises(ConfigError):
        load_config(None, ["planner..p=1"])


def test_a_registered_predictor_can_be_named_in_a_config_and_is_built_by_the_loop():
    from sumo_uasmpc.prediction.constant_velocity import ConstantVelocityPredictor
    from sumo_uasmpc.prediction.registry import PREDICTORS, register_predictor
    from sumo_uasmpc.sim.loop import _make_predictor
    from sumo_uasmpc.types import Horizon

    default = ROOT / "configs" / "default.yaml"
    with pytest.raises(ConfigError, match=r"predictor.name: unknown predictor 'cv_wide'; registered: .*haicu"):
        load_config(default, ["predictor.name=cv_wide"])
    register_predictor("cv_wide", lambda: ConstantVelocityPredictor(0.5))
    try:
        cfg = load_config(default, ["predictor.name=cv_wide"])
        predictor = _make_predictor(cfg, Horizon.named("short"))
        assert isinstance(predictor, ConstantVelocityPredictor) and predictor.sigma2 == 0.5
    finally:
        PREDICTORS.pop("cv_wide", None)


def test_the_feedback_policy_takes_ipopt_and_refuses_fatrop():
    default = ROOT / "configs" / "default.yaml"
    assert load_config(default).planner.solver == "fatrop"
    assert load_config(default, ["planner.policy=feedback"]).planner.solver == "ipopt"
    with pytest.raises(ConfigError) as err:
        load_config(default, ["planner.policy=feedback", "planner.solver=fatrop"])
    assert err.value.field == "planner.solver"


def test_the_rescue_solver_is_the_other_one_and_reaches_the_planner():
    from sumo_uasmpc.sim.loop import _make_planner
    from sumo_uasmpc.types import Horizon

    default = ROOT / "configs" / "default.yaml"
    assert load_config(default).planner.rescue == "none"
    cfg = load_config(default, ["planner.rescue=ipopt"])
    assert _make_planner(cfg, Horizon.named("short")).config.rescue == "ipopt"
    for sets in (["planner.rescue=fatrop"], ["planner.solver=ipopt", "planner.rescue=ipopt"],
                 ["planner.policy=feedback", "planner.rescue=fatrop"]):
        with pytest.raises(ConfigError) as err:
            load_config(default, sets)
        assert err.value.field == "planner.rescue", sets


def test_the_warm_shift_reaches_the_planner_as_the_replan_period():
    from sumo_uasmpc.sim.loop import _make_planner
    from sumo_uasmpc.types import Horizon

    default = ROOT / "configs" / "default.yaml"
    assert load_config(default).planner.warm_shift == "step"
    assert _make_planner(load_config(default), Horizon.named("long")).config.replan_period is None
    cfg = load_config(default, ["planner.warm_shift=replan"])
    assert _make_planner(cfg, Horizon.named("long")).config.replan_period == pytest.approx(0.1)
    slow = load_config(default, ["planner.warm_shift=replan", "scenario.step_length=0.5"])
    assert _make_planner(slow, Horizon.named("short")).config.replan_period == pytest.approx(0.3)  # at most dt
    with pytest.raises(ConfigError) as err:
        load_config(default, ["planner.warm_shift=half"])
    assert err.value.field == "planner.warm_shift"


def test_the_mode_rule_is_configurable_checked_and_reaches_the_learned_predictor():
    from sumo_uasmpc.prediction.learned import DEFAULT_MODE_RULE
    from sumo_uasmpc.prediction.modes import ModeRule
    from sumo_uasmpc.sim.loop import _make_predictor
    from sumo_uasmpc.types import Horizon

    default = ROOT / "configs" / "default.yaml"
    long = Horizon.named("long")
    base = ["predictor.name=haicu", "planner.horizon=long"]
    assert _make_predictor(load_config(default, base), long).mode_rule == DEFAULT_MODE_RULE
    cfg = load_config(default, [*base, "predictor.mode_rule=max=3"])
    assert _make_predictor(cfg, long).mode_rule == ModeRule(max_modes=3)
    assert _make_predictor(load_config(default, [*base, "predictor.mode_rule=all"]), long).mode_rule.keeps_all
    with pytest.raises(ConfigError) as err:
        load_config(default, [*base, "predictor.mode_rule=max=x"])
    assert err.value.field == "predictor.mode_rule"
    # the shipped calibration was fitted under the default rule: another rule with it is refused
    cfg = load_config(default, [*base, "predictor.mode_rule=max=3", "predictor.calibration=fitted"])
    with pytest.raises(ConfigError, match="mode rule"):
        _make_predictor(cfg, long)


def test_the_iteration_limit_policy_reaches_the_planner_and_is_checked():
    from sumo_uasmpc.sim.loop import _make_planner
    from sumo_uasmpc.types import Horizon

    default = ROOT / "configs" / "default.yaml"
    cfg = load_config(default)
    assert (cfg.planner.max_iter, cfg.planner.at_limit) == (100, "iterate")
    planner = _make_planner(load_config(default, ["planner.max_iter=20", "planner.at_limit=fallback"]),
                            Horizon.named("short"))
    assert (planner.config.max_iter, planner.config.at_limit) == (20, "fallback")
    with pytest.raises(ConfigError) as err:
        load_config(default, ["planner.at_limit=best"])
    assert err.value.field == "planner.at_limit"


def test_the_chain_limit_reaches_the_planner_and_is_checked():
    from sumo_uasmpc.sim.loop import _make_planner
    from sumo_uasmpc.types import Horizon

    default = ROOT / "configs" / "default.yaml"
    planner = _make_planner(load_config(default, ["planner.chain_max_iter=12"]), Horizon.named("long"))
    assert load_config(default).planner.chain_max_iter is None
    assert _make_planner(load_config(default), Horizon.named("long")).config.chain_max_iter is None
    assert (planner.config.chain_max_iter, planner.config.max_iter) == (12, 100)
    with pytest.raises(ConfigError) as err:
        load_config(default, ["planner.max_iter=20", "planner.chain_max_iter=30"])
    assert err.value.field == "planner.chain_max_iter"
