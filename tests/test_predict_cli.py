"""The dataset / train / calibrate / evaluate commands end to end on a tiny SUMO dataset, a stopped
training, and bad input."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
import math
from pathlib import Path

import pytest
import torch
import yaml

from sumo_uasmpc.cli import EXIT_BAD_INPUT, main
from sumo_uasmpc.prediction.training import load_checkpoint

ROOT = Path(__file__).resolve().parent.parent
TINY_MODEL = {"latent_k": 4, "node_hidden": 8, "edge_hidden": 8, "future_hidden": 4, "p_hidden": 8, "dec_hidden": 8,
              "dec_input": 4}


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cli") / "data"
    code = main(["dataset", "--scenarios", "four_way_signalized:left", "--seeds", "1000-1002", "--densities", "400",
                 "--duration", "30", "--warmup", "3", "--sample-every", "0.5", "--out", str(out), "--quiet"])
    assert code == 0
    return out


def _config(tmp_path: Path, data: Path, **changes) -> Path:
    cfg = {"predictor": "haicu", "horizon": "short", "data": str(data), "out": str(tmp_path / "m.pt"),
           "max_val_samples": 300, "model": dict(TINY_MODEL),
           "train": {"max_iterations": 60, "eval_every": 20, "batch_size": 64, "lr": 0.005, "kl_crossover": 5,
                     "kl_divisor": 2, "clip_crossover": 5, "clip_divisor": 2}}
    for key, value in changes.items():
        node = cfg
        *parents, last = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = value
    path = tmp_path / "train.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


@pytest.mark.sumo
def test_train_calibrate_then_evaluate_on_a_tiny_dataset(tiny_data, tmp_path, capsys):
    torch.set_num_threads(1)
    cfg = _config(tmp_path, tiny_data)
    assert main(["train", str(cfg), "--quiet"]) == 0
    ck = load_checkpoint(tmp_path / "m.pt")
    assert ck.model_config.class_input == "probs" and ck.model_config.latent_k == 4
    assert ck.val_metrics["count"] > 0 and "nll" in ck.val_metrics and ck.calibration is None
    assert ck.train_config["max_iterations"] == 60
    record = torch.load(tmp_path / "m.pt", weights_only=True)["training"]
    assert record["predictor"] == "haicu" and record["train_seconds"] >= 0 and len(record["history"]) == 3
    assert record["iterations"] == 60 and record["samples_per_second"] > 0
    assert record["history"][-1]["val_nll"] < record["initial_val_nll"]  # it learned something

    cv_file = tmp_path / "cv.json"
    code = main(["calibrate", "--predictors", "constant_velocity,haicu", "--horizon", "3", "--data", str(tiny_data),
                 "--checkpoint", f"haicu={tmp_path / 'm.pt'}", "--cv-calibration", str(cv_file), "--quiet"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "haicu (short): factors" in printed and "constant_velocity (short)" in printed
    cal = load_checkpoint(tmp_path / "m.pt").calibration
    assert len(cal["scales"]) == 10 and cal["fitted_on"]["split"] == "val"
    assert cal["metrics"]["ECE_after"] <= cal["metrics"]["ECE_before"] + 0.01
    assert set(json.loads(cv_file.read_text())) == {"short"}

    out = tmp_path / "eval"
    code = main(["evaluate", "--predictors", "constant_velocity,haicu", "--horizon", "3", "--data", str(tiny_data),
                 "--out", str(out), "--checkpoint", f"haicu={tmp_path / 'm.pt'}", "--ece-samples", "200",
                 "--calibrated", "--cv-calibration", str(cv_file), "--quiet"])
    assert code == 0
    table = (out / "table.md").read_text()
    assert "| constant_velocity |" in table and "| haicu |" in table and "minADE_5" in table and "±" in table
    rows = list(csv.DictReader((out / "table.csv").open()))
    names = ["constant_velocity", "constant_velocity+calibrated", "haicu", "haicu+calibrated"]
    assert [r["predictor"] for r in rows] == names
    for r in rows:
        assert float(r["ECE"]) >= 0 and float(r["minADE_5"]) <= float(r["minFDE_5"]) + 1e-9
        assert int(r["count"]) > 20
    assert float(rows[0]["Entropy"]) == pytest.approx(-1.0742, abs=1e-3)  # ln(2 pi e 0.02)
    results = json.loads((out / "metrics.json").read_text())["results"]
    assert set(results) == set(names)
    for name in ("constant_velocity", "haicu"):  # the calibrated rows: same keys, plus the factors
        assert set(results[name]) | {"scales"} == set(results[f"{name}+calibrated"])
        assert len(results[f"{name}+calibrated"]["NLL"]) == 2 and len(results[f"{name}+calibrated"]["scales"]) == 10
    assert results["haicu+calibrated"]["scales"] == pytest.approx(cal["scales"])
    assert (out / "calibration.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "wrote" in capsys.readouterr().out

    # per speed bin: the record keeps a row per bin and the evaluation applies them
    code = main(["calibrate", "--predictors", "haicu", "--horizon", "3", "--data", str(tiny_data), "--speed-bins",
                 "0.5", "--checkpoint", f"haicu={tmp_path / 'm.pt'}", "--quiet"])
    assert code == 0 and "per speed bin [0, 0.5) m/s:" in capsys.readouterr().out
    cal = load_checkpoint(tmp_path / "m.pt").calibration
    assert cal["speed_edges"] == [0.5] and len(cal["bin_scales"]) == 2 and len(cal["fitted_on"]["bin_samples"]) == 2
    code = main(["evaluate", "--predictors", "haicu", "--horizon", "3", "--data", str(tiny_data), "--split", "val",
                 "--out", str(tmp_path / "eval_bins"), "--checkpoint", f"haicu={tmp_path / 'm.pt'}",
                 "--ece-samples", "200", "--calibrated", "--quiet"])
    assert code == 0
    capsys.readouterr()

    # the level map: written with its chance level, and the evaluation scores its distribution
    code = main(["calibrate", "--predictors", "haicu", "--horizon", "3", "--data", str(tiny_data), "--method", "levels",
                 "--level", "0.9", "--checkpoint", f"haicu={tmp_path / 'm.pt'}", "--samples", "300", "--quiet"])
    assert code == 0 and "haicu (short, level map): factors at p = 0.9" in capsys.readouterr().out
    cal = load_checkpoint(tmp_path / "m.pt").calibration
    assert cal["method"] == "per-step HDR level map" and cal["level"] == 0.9 and len(cal["log_levels"]) == 10
    assert cal["metrics"]["ECE_after"] < cal["metrics"]["ECE_before"]
    code = main(["evaluate", "--predictors", "haicu", "--horizon", "3", "--data", str(tiny_data), "--split", "val",
                 "--out", str(tmp_path / "eval_levels"), "--checkpoint", f"haicu={tmp_path / 'm.pt'}",
                 "--ece-samples", "300", "--calibrated", "--quiet"])
    assert code == 0
    results = json.loads((tmp_path / "eval_levels" / "metrics.json").read_text())["results"]
    assert results["haicu+calibrated"]["method"] == "per-step HDR level map"
    assert results["haicu+calibrated"]["ECE"] < min(0.05, results["haicu"]["ECE"])  # on the split it was fitted on


@pytest.mark.sumo
def test_sigterm_mid_training_exits_143_and_keeps_the_previous_checkpoint(tiny_data, tmp_path):
    old = b"the previous checkpoint\n"
    (tmp_path / "m.pt").write_bytes(old)
    # far more iterations than it gets, and no early stop: only the signal ends it
    cfg = _config(tmp_path, tiny_data, **{"train.max_iterations": 1_000_000, "train.patience": 1_000_000})
    proc = subprocess.Popen([sys.executable, "-m", "sumo_uasmpc", "train", str(cfg), "--quiet"], cwd=ROOT,
                            env=dict(os.environ), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        t0 = time.time()  # stop it once it has written its first (staging) checkpoint
        while not list(tmp_path.glob(".m.pt.part-*")) and time.time() - t0 < 120 and proc.poll() is None:
            time.sleep(0.02)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, stderr
    assert "Traceback" not in stderr and stderr.strip().splitlines()[-1] == "interrupted by SIGTERM: stopped"
    assert (tmp_path / "m.pt").read_bytes() == old
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.pt", "train.yaml"]


@pytest.mark.sumo
def test_train_seed_option_gives_another_model_and_the_same_seed_the_same_one(tiny_data, tmp_path, capsys):
    """`train --seed N` overrides train.seed (weights, batches, the training subset): seed 1
    trains other weights than the config's seed 0, and one seed trained twice gives the same
    weights bit for bit (one torch thread); a seed out of range is exit 2 naming train.seed."""
    torch.set_num_threads(1)
    cfg = _config(tmp_path, tiny_data, **{"train.max_iterations": 20, "train.eval_every": 10,
                                          "max_train_samples": 400})
    weights = {}
    for name, seed in (("a", None), ("b", 1), ("c", 1)):
        argv = ["train", str(cfg), "--out", str(tmp_path / f"{name}.pt"), "--quiet"]
        assert main(argv + ([] if seed is None else ["--seed", str(seed)])) == 0
        record = torch.load(tmp_path / f"{name}.pt", weights_only=True)
        assert record["train_config"]["seed"] == (0 if seed is None else seed)
        weights[name] = record["state_dict"]
    assert all(torch.equal(weights["b"][k], weights["c"][k]) for k in weights["b"])
    assert any(not torch.equal(weights["a"][k], weights["b"][k]) for k in weights["a"])
    capsys.readouterr()
    assert main(["train", str(cfg), "--out", str(tmp_path / "d.pt"), "--seed", "-1"]) == EXIT_BAD_INPUT
    assert capsys.readouterr().err.strip().startswith(f"error: {cfg}: train.seed:")
    assert not (tmp_path / "d.pt").exists()


@pytest.mark.sumo
def test_train_init_fine_tunes_a_checkpoint_and_a_bad_one_exits_2_naming_the_field(tiny_data, tmp_path, capsys):
    """`train.init` starts from a checkpoint's weights (here with a lower covariance floor and
    the loss's clamp above it); a missing checkpoint or the other variant's is exit 2 naming
    train.init, before any training, and leaves no checkpoint."""
    torch.set_num_threads(1)
    short = {"train.max_iterations": 20, "train.eval_every": 10, "max_train_samples": 400}
    first = _config(tmp_path, tiny_data, **short)
    assert main(["train", str(first), "--out", str(tmp_path / "a.pt"), "--quiet"]) == 0
    tuned = _config(tmp_path, tiny_data, **short, **{"train.init": str(tmp_path / "a.pt"), "model.cov_floor": 1e-5,
                                                     "train.log_p_max": 10.0, "model.control_sigma_min": 5e-4})
    assert main(["train", str(tuned), "--out", str(tmp_path / "b.pt"), "--quiet"]) == 0
    ck = load_checkpoint(tmp_path / "b.pt")
    assert ck.model_config.cov_floor == 1e-5 and ck.train_config["log_p_max"] == 10.0
    assert load_checkpoint(tmp_path / "a.pt").model_config.control_sigma_min == 1e-3  # the default
    assert ck.model_config.control_sigma_min == 5e-4  # a fine-tuning may lower the control-noise floor too
    assert ck.train_config["init"] == str(tmp_path / "a.pt")
    from sumo_uasmpc.prediction.training import read_checkpoint_data

    random_start = read_checkpoint_data(tmp_path / "a.pt")["training"]["initial_val_nll"]
    tuned_start = read_checkpoint_data(tmp_path / "b.pt")["training"]["initial_val_nll"]
    # fine-tuning starts where the first training ended, not from random weights
    assert tuned_start < random_start - 0.1, (tuned_start, random_start)
    assert read_checkpoint_data(tmp_path / "b.pt")["training"]["init_training"]["initial_val_nll"] == random_start
    capsys.readouterr()
    for init in (tmp_path / "none.pt", tmp_path / "a.pt"):
        bad = _config(tmp_path, tiny_data, **short, **{"train.init": str(init)},
                      **({"predictor": "trajectron"} if init.exists() else {}))
        assert main(["train", str(bad), "--out", str(tmp_path / "c.pt"), "--quiet"]) == EXIT_BAD_INPUT
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"error: {bad}: train.init: ") and str(init) in err, err
        assert not (tmp_path / "c.pt").exists()


def test_the_training_files_control_noise_bound_is_the_class_limits_smallest_sigma():
    from sumo_uasmpc.config.training import ModelSection
    from sumo_uasmpc.prediction.dynamics import CLASS_LIMITS

    smallest = min(min(c.sigma_omega_max, c.sigma_a_max, c.sigma_v_max) for c in CLASS_LIMITS.values())
    bound = next(m.lt for m in ModelSection.model_fields["control_sigma_min"].metadata if hasattr(m, "lt"))
    assert bound == smallest == 0.25


@pytest.mark.parametrize(
    "change, field",
    [({"model.latnt_k": 3}, "model.latnt_k"), ({"train.lr": -1.0}, "train.lr"), ({"train.epochs": 3}, "train.epochs"),
     ({"predictor": "lstm"}, "predictor"), ({"extra": 1}, "extra"), ({"horizon": "medium"}, "horizon"),
     ({"train.log_p_max": -1.0}, "train.log_p_max"), ({"model.control_sigma_min": 0.0}, "model.control_sigma_min"),
     ({"model.control_sigma_min": 0.3}, "model.control_sigma_min")],
)
def test_bad_training_config_exits_2_naming_file_and_field(tmp_path, capsys, change, field):
    cfg = _config(tmp_path, tmp_path / "nodata", **change)
    assert main(["train", str(cfg)]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: {cfg}: {field}:"), err
    assert not (tmp_path / "m.pt").exists()


def test_training_config_with_missing_data_and_bad_cli_input_exit_2(tmp_path, capsys):
    cfg = _config(tmp_path, tmp_path / "nodata")
    assert main(["train", str(cfg)]) == EXIT_BAD_INPUT
    assert "data" in capsys.readouterr().err
    assert main(["evaluate", "--horizon", "5", "--data", str(tmp_path), "--out", str(tmp_path / "e")]) == EXIT_BAD_INPUT
    assert "--horizon" in capsys.readouterr().err
    assert main(["evaluate", "--predictors", "kalman", "--horizon", "3", "--data", str(tmp_path),
                 "--out", str(tmp_path / "e")]) == EXIT_BAD_INPUT
    assert "kalman" in capsys.readouterr().err
    assert main(["dataset", "--scenarios", "nowhere", "--out", str(tmp_path / "d")]) == EXIT_BAD_INPUT
    assert "nowhere" in capsys.readouterr().err
    assert main(["dataset", "--scenarios", "nowhere:left", "--out", str(tmp_path / "d")]) == EXIT_BAD_INPUT
    assert "nowhere" in capsys.readouterr().err  # an unknown layout, named by the scenario generator
    assert main(["dataset", "--scenarios", "four_way_priority:left", "--seeds", "3-1",
                 "--out", str(tmp_path / "d")]) == EXIT_BAD_INPUT
    assert "--seeds" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


@pytest.mark.parametrize("name", ["trajectron_short", "trajectron_long", "haicu_short", "haicu_long"])
@pytest.mark.parametrize("kind", ["", "_floor", "_sigma"])
def test_committed_training_configs_are_valid(name, kind):
    """The four trainings share one rule, and so do the four fine-tunings to the lower
    covariance floor and the four to the lower control-noise floor, each of which starts from
    and replaces its own checkpoint and changes nothing else of the model."""
    from sumo_uasmpc.config.training import load_train_config

    cfg = load_train_config(ROOT / "configs" / "train" / f"{name}{kind}.yaml")
    assert f"{cfg.predictor}_{cfg.horizon}" == name
    assert cfg.out == Path(f"sumo_uasmpc/prediction/checkpoints/{name}.pt")
    # every setting but predictor, horizon, out and init is the same in all four: one budget rule
    ref = load_train_config(ROOT / "configs" / "train" / f"haicu_short{kind}.yaml")
    assert cfg.model == ref.model and cfg.max_train_samples == ref.max_train_samples
    assert cfg.train.model_copy(update={"init": ""}) == ref.train.model_copy(update={"init": ""})
    assert cfg.train.max_seconds == 0 and cfg.train.patience >= 1
    if kind:
        assert Path(cfg.train.init) == cfg.out and cfg.train.log_p_max > -math.log(2 * math.pi * cfg.model.cov_floor)
        first = load_train_config(ROOT / "configs" / "train" / f"{name}.yaml")
        floors = {"cov_floor": first.model.cov_floor, "control_sigma_min": first.model.control_sigma_min}
        assert cfg.model.model_copy(update=floors) == first.model
    if kind == "_sigma":  # the second fine-tuning keeps the first's covariance floor
        before = load_train_config(ROOT / "configs" / "train" / f"{name}_floor.yaml")
        assert cfg.model.model_copy(update={"control_sigma_min": before.model.control_sigma_min}) == before.model
        assert cfg.model.control_sigma_min < before.model.control_sigma_min == first.model.control_sigma_min
