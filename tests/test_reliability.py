"""Reliability: no input gets a traceback, a run folder is always one whole run, caches verify
what they read.

* ``test_bad_input``: a table of bad inputs across every command; each exits with status 2,
  prints one line naming the file or field, writes nothing and prints no traceback. They fail
  before SUMO starts (a few seconds for the whole table).
* Read-only output folders and caches (a real read-only folder: the mode bits for an ordinary
  user, a read-only bind mount in a private mount namespace for root, whom modes do not stop).
* The expert cache: truncated, wrong-schema, bit-flipped entries, a cache path that is a file.
* Run folders: ``--force`` replaces a run whole, two writers, a run's ``config.yaml`` runs it
  again, leftovers of a run killed with SIGKILL are removed on the next start and nothing is
  ever written outside the run's own folder.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
import yaml

from sumo_uasmpc.cli import EXIT_BAD_INPUT, OUTPUT_OPTIONS, _build_parser, main
from sumo_uasmpc.datasets.recording import DatasetConfig
from sumo_uasmpc.datasets.store import DATASET_FORMAT

ROOT = Path(__file__).resolve().parent.parent
DEFAULT = str(ROOT / "configs" / "default.yaml")
CHECKPOINTS = ROOT / "sumo_uasmpc" / "prediction" / "checkpoints"
SHORT = ["--set", "scenario.time_limit=3"]


def _cross_net() -> Path:
    import sumo

    return Path(sumo.SUMO_HOME) / "tools" / "game" / "cross" / "cross.net.xml"


@pytest.fixture(autouse=True)
def _private_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("SUMO_UASMPC_CACHE", str(tmp_path_factory.getbasetemp() / "cache"))


def _parquet(path: Path, frame: pd.DataFrame) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    frame.to_parquet(path, index=False)


def _run_tables(folder: Path) -> None:
    """A minimal, readable run folder (what ``render`` reads), for the render cases."""
    steps = pd.DataFrame({c: [0.0, 0.1] for c in ("t", "x", "y", "heading", "speed", "length", "width")})
    agents = pd.DataFrame({"t": [0.0], "agent_id": ["a"], "x": [5.0], "y": [0.0], "heading": [0.0],
                           "length": [4.5], "width": [1.8], "vclass": ["car"]})
    _parquet(folder / "steps.parquet", steps)
    _parquet(folder / "agents.parquet", agents)
    (folder / "config.yaml").write_text("planner: {alpha: 1.0, p: 0.95, modes: 3}\n")


@pytest.fixture(scope="module")
def bad(tmp_path_factory) -> Path:
    """A folder of bad inputs (built once; the table checks that no case changes it)."""
    b = tmp_path_factory.mktemp("bad")
    (b / "afile").write_text("a plain file\n")
    (b / "text.yaml").write_text("just: [unclosed\n")
    (b / "list.yaml").write_text("- 1\n- 2\n")
    (b / "old_config.yaml").write_text(yaml.safe_dump({"seed": 0, "resolved_scenario": {"name": "x"}}))
    (b / "train_bad_iterations.yaml").write_text(yaml.safe_dump(
        {"predictor": "haicu", "horizon": "short", "data": str(b), "out": str(b / "c.pt"),
         "train": {"max_iterations": 0}}))
    (b / "train_ok.yaml").write_text(yaml.safe_dump(
        {"predictor": "haicu", "horizon": "short", "data": str(b / "nodata"), "out": str(b / "c.pt")}))
    real = (CHECKPOINTS / "trajectron_short.pt").read_bytes()
    (b / "trunc.pt").write_bytes(real[:1000])
    (b / "empty.pt").write_bytes(b"")
    (b / "text.pt").write_text("not a checkpoint\n")
    flipped = bytearray(real)
    flipped[len(real) // 2] ^= 0x10  # inside the weights: torch itself loads this without a word
    (b / "flip.pt").write_bytes(bytes(flipped))
    import torch

    data = torch.load(CHECKPOINTS / "trajectron_short.pt", map_location="cpu", weights_only=True)
    data.pop("calibration", None)
    torch.save(data, b / "uncalibrated.pt")  # a whole checkpoint without fitted factors
    (b / "broken.net.xml").write_text("<net><edge id='a'")
    (b / "empty.net.xml").write_text("")
    (b / "trunc.rou.xml").write_text('<routes>\n<vehicle id="a" depart="0"><route edges="1fi 2fo"/></vehicle>\n'
                                     '<vehicle id="b" depart="1"><route edg')
    (b / "unknown_edge.rou.xml").write_text('<routes>\n<vehicle id="a" depart="0"><route edges="1fi nowhere"/>'
                                            '</vehicle>\n</routes>\n')
    (b / "unknown_flow.rou.xml").write_text('<routes>\n<flow id="f" begin="0" end="10" number="3" from="nowhere" '
                                            'to="2fo"/>\n</routes>\n')
    # sweep result folders whose table is damaged
    (b / "sw_corrupt").mkdir()
    (b / "sw_corrupt" / "results.parquet").write_bytes(b"PAR1 this is not a parquet file PAR1")
    (b / "sw_empty").mkdir()
    (b / "sw_empty" / "results.parquet").write_bytes(b"")
    (b / "sw_text").mkdir()
    (b / "sw_text" / "results.parquet").write_text("run_id,status\nx,ok\n")
    _parquet(b / "sw_schema" / "results.parquet", pd.DataFrame({"run_id": ["a"], "value": [1.0]}))
    _parquet(b / "sw_failed" / "results.parquet",
             pd.DataFrame({"run_id": ["a", "b"], "status": ["failed", "failed"], "error": ["boom", "boom"]}))
    # run folders for render
    _run_tables(b / "rd_ok")
    _run_tables(b / "rd_corrupt")
    (b / "rd_corrupt" / "steps.parquet").write_bytes(b"PAR1 junk")
    _run_tables(b / "rd_empty_agents")
    (b / "rd_empty_agents" / "agents.parquet").write_bytes(b"")
    _run_tables(b / "rd_bad_yaml")
    (b / "rd_bad_yaml" / "config.yaml").write_text("planner: {alpha: [\n")
    _run_tables(b / "rd_bad_alpha")
    (b / "rd_bad_alpha" / "config.yaml").write_text("planner: {alpha: lots}\n")
    _run_tables(b / "rd_no_column")
    _parquet(b / "rd_no_column" / "steps.parquet", pd.DataFrame({"t": [0.0], "x": [0.0]}))
    _run_tables(b / "rd_bad_pred")  # a forecast whose means do not have the shape it states
    _parquet(b / "rd_bad_pred" / "predictions.parquet", pd.DataFrame(
        {"t": [0.1], "agent_id": ["a"], "modes": [1], "steps": [2], "dt": [0.3], "weights": [[1.0]],
         "means": [[1.0, 2.0]], "covs": [[1.0, 0.0, 0.0, 1.0] * 2]}))
    _run_tables(b / "rd_no_steps")
    (b / "rd_no_steps" / "steps.parquet").unlink()
    _datasets(b)
    _scenario_folders(b)
    (b / "sweep_trunc_ckpt.yaml").write_text(yaml.safe_dump(
        {"base": DEFAULT, "set": {"predictor.name": "trajectron", "predictor.checkpoint": str(b / "trunc.pt")},
         "grid": {"seed": [0]}}))
    # output folders that must not be written into
    (b / "holds_run").mkdir()
    (b / "holds_run" / "summary.json").write_text("{}\n")
    (b / "not_a_run").mkdir()
    (b / "not_a_run" / "notes.txt").write_text("mine\n")
    return b


def _datasets(b: Path) -> None:
    """Dataset folders that ``train`` and ``evaluate`` must refuse, and training configs on them."""
    (b / "ds_text").mkdir()
    (b / "ds_text" / "manifest.json").write_text("{not json")
    (b / "ds_schema").mkdir()
    (b / "ds_schema" / "manifest.json").write_text(json.dumps({"sources": "all of them"}))
    shards = b / "ds_trunc" / "shards"
    shards.mkdir(parents=True)
    entries = [{"source": f"s_{split}", "split": split, "samples": {"short": 5, "long": 5}}
               for split in ("train", "val", "test")]
    (b / "ds_trunc" / "manifest.json").write_text(
        json.dumps({"format": DATASET_FORMAT, "sources": entries, "config": {"feature": {}}}))
    like = b / "ds_like"  # a readable dataset of one (unbuilt) source, for `dataset --like`
    like.mkdir()
    (like / "manifest.json").write_text(json.dumps({
        "format": DATASET_FORMAT, "config": json.loads(json.dumps(dataclasses.asdict(DatasetConfig()))),
        "sources": [{"source": "x", "scenario": "four_way_priority:left", "seed": 1000, "density": "low",
                     "split": "test", "samples": {"short": 1, "long": 1}}]}))
    for e in entries:
        for h in ("short", "long"):
            (shards / f"{e['source']}.{h}.npz").write_bytes(b"PK\x03\x04 truncated")
    base = {"predictor": "haicu", "horizon": "short", "out": str(b / "c.pt")}
    for name, data in (("ds_text", "ds_text"), ("ds_schema", "ds_schema"), ("ds_trunc", "ds_trunc")):
        (b / f"train_{name}.yaml").write_text(yaml.safe_dump({**base, "data": str(b / data)}))
    for name, section in (("iterations", {"train": {"max_iterations": 10**12}}),
                          ("eval_every", {"train": {"eval_every": 10**12}}),
                          ("patience", {"train": {"patience": 10**12}}),
                          ("batch", {"train": {"batch_size": 10**9}}),
                          ("lr", {"train": {"lr": float("inf")}}), ("seed", {"train": {"seed": 2**40}}),
                          ("budget", {"train": {"max_seconds": float("nan")}}),
                          ("samples", {"max_train_samples": 10**12}),
                          ("out_under_file", {"out": str(b / "afile" / "c.pt")})):
        (b / f"train_{name}.yaml").write_text(yaml.safe_dump({**base, "data": str(b / "nodata"), **section}))


def _scenario_folders(b: Path) -> None:
    """A generated scenario folder, and copies of it with a damaged traffic file."""
    assert main(["generate", "four_way_signalized", "--maneuver", "left", "--density", "low",
                 "--out", str(b / "scn_ok")]) == 0
    for name, text in (("scn_trunc", '<routes>\n<vehicle id="a" depart="0"><route edg'),
                       ("scn_edge", '<routes>\n<vehicle id="a" depart="0"><route edges="nowhere"/></vehicle>\n'
                                    '</routes>\n')):
        shutil.copytree(b / "scn_ok", b / name)
        (b / name / "traffic.rou.xml").write_text(text)


def _tree(root: Path) -> dict[str, tuple]:
    """Every path under ``root`` with its size and modification time."""
    out = {}
    for p in sorted(root.rglob("*")):
        st = p.lstat()
        out[str(p.relative_to(root))] = (p.is_dir(), st.st_size, st.st_mtime_ns)
    return out


CROSS = "{cross}"
RUN_NET = ["run", "--net", CROSS, "--ego-from", "1fi", "--ego-to", "2fo"]
SWEEP = "{sweep}"  # a valid sweep file, written per case

#: (argv, needle): the one line names this file or field. ``{bad}``: the bad-input folder,
#: ``{out}``: a fresh output path, ``{cross}``: a SUMO network, ``{sweep}``: a valid sweep file.
CASES: list[tuple[list[str], str]] = [
    # run: config files and keys
    (["run", "{bad}/missing.yaml", "--out", "{out}"], "missing.yaml: config file not found"),
    (["run", "{bad}/text.yaml", "--out", "{out}"], "text.yaml: not valid YAML"),
    (["run", "{bad}/list.yaml", "--out", "{out}"], "list.yaml: top level must be a mapping"),
    (["run", "{bad}/old_config.yaml", "--out", "{out}"], "resolved_scenario: unknown key"),
    (["run", DEFAULT, "--set", "planner.bogus=1", "--out", "{out}"], "planner.bogus: unknown key"),
    (["run", DEFAULT, "--set", "planner", "--out", "{out}"], "--set: planner: expected key=value"),
    (["run", DEFAULT, "--set", "scenario.name=nowhere", "--out", "{out}"], "nowhere"),
    # run: numbers
    (["run", DEFAULT, "--set", "planner.alpha=0", "--out", "{out}"], "planner.alpha"),
    (["run", DEFAULT, "--set", "planner.alpha=1e300", "--out", "{out}"], "planner.alpha"),
    (["run", DEFAULT, "--set", "planner.alpha=.inf", "--out", "{out}"], "planner.alpha"),
    (["run", DEFAULT, "--set", "planner.alpha=.nan", "--out", "{out}"], "planner.alpha"),
    (["run", DEFAULT, "--set", "planner.p=1", "--out", "{out}"], "planner.p"),
    (["run", DEFAULT, "--set", "planner.p=0", "--out", "{out}"], "planner.p"),
    (["run", DEFAULT, "--set", "predictor.sigma2=1e-320", "--out", "{out}"], "predictor.sigma2"),
    (["run", DEFAULT, "--set", "perception.bias_scale=1e300", "--out", "{out}"], "perception.bias_scale"),
    (["run", DEFAULT, "--seed", "-1", "--out", "{out}"], "seed"),
    (["run", DEFAULT, "--seed", str(2**40), "--out", "{out}"], "seed"),
    (["run", DEFAULT, "--set", "scenario.time_limit=1e9", "--out", "{out}"], "scenario.time_limit"),
    (["run", DEFAULT, "--set", "scenario.time_limit=.inf", "--out", "{out}"], "scenario.time_limit"),
    (["run", DEFAULT, "--set", "scenario.ego_depart=1e9", "--out", "{out}"], "scenario.ego_depart"),
    (["run", DEFAULT, "--set", "scenario.step_length=1e-9", "--out", "{out}"], "scenario.step_length"),
    (["run", DEFAULT, "--set", "scenario.density=1e9", "--out", "{out}"], "scenario.density"),
    (["run", DEFAULT, "--set", "scenario.density=3000", "--out", "{out}"], "scenario.density"),
    (["run", DEFAULT, "--set", "planner.modes=1000", "--out", "{out}"], "planner.modes"),
    (RUN_NET + ["--density", "1e9", "--out", "{out}"], "scenario.density"),
    (RUN_NET + ["--density", "nan", "--out", "{out}"], "scenario.density"),
    (RUN_NET + ["--density", "-3", "--out", "{out}"], "scenario.density"),
    # run: output folder
    (["run", DEFAULT, "--out", "{bad}/afile"], "afile: --out: is a file, not a folder"),
    (["run", DEFAULT, "--out", "{bad}/afile/run"], "is a file, not a folder"),
    (["run", DEFAULT, "--out", "{bad}/holds_run"], "holds_run: --out: already holds a run: pass --force"),
    (["run", DEFAULT, "--out", "{bad}/not_a_run"], "not_a_run: --out: is a folder that holds no run"),
    (["run", DEFAULT, "--out", "{bad}/not_a_run", "--force"], "not_a_run: --out: is a folder that holds no run"),
    # run: checkpoints
    (["run", DEFAULT, "--set", "predictor.name=trajectron", "--set", "predictor.checkpoint={bad}/none.pt",
      "--out", "{out}"], "none.pt: predictor.checkpoint: checkpoint file not found"),
    (["run", DEFAULT, "--set", "predictor.name=trajectron", "--set", "predictor.checkpoint={bad}/trunc.pt",
      "--out", "{out}"], "trunc.pt: predictor.checkpoint"),
    (["run", DEFAULT, "--set", "predictor.name=trajectron", "--set", "predictor.checkpoint={bad}/empty.pt",
      "--out", "{out}"], "empty.pt: predictor.checkpoint"),
    (["run", DEFAULT, "--set", "predictor.name=trajectron", "--set", "predictor.checkpoint={bad}/text.pt",
      "--out", "{out}"], "text.pt: predictor.checkpoint"),
    (["run", DEFAULT, "--set", "predictor.name=trajectron", "--set", "predictor.checkpoint={bad}/flip.pt",
      "--out", "{out}"], "flip.pt: predictor.checkpoint: damaged (checksum mismatch"),
    (["run", DEFAULT, "--set", "predictor.name=trajectron", "--set",
      f"predictor.checkpoint={CHECKPOINTS / 'haicu_short.pt'}", "--out", "{out}"], "haicu_short.pt: predictor.checkpoint"),
    (["run", DEFAULT, "--set", "predictor.name=trajectron", "--set", "planner.horizon=long", "--set",
      f"predictor.checkpoint={CHECKPOINTS / 'trajectron_short.pt'}", "--out", "{out}"],
     "trajectron_short.pt: predictor.checkpoint: the model predicts 10 steps at 0.3 s"),
    (["run", DEFAULT, "--set", "predictor.name=trajectron", "--set", "predictor.checkpoint={bad}/uncalibrated.pt",
      "--set", "predictor.calibration=fitted", "--out", "{out}"],
     "uncalibrated.pt: predictor.calibration: has no fitted calibration"),
    # run: networks, routes, flags
    (["run", "--net", "{bad}/broken.net.xml", "--ego-from", "a", "--ego-to", "b", "--out", "{out}"], "broken.net.xml"),
    (["run", "--net", "{bad}/empty.net.xml", "--ego-from", "a", "--ego-to", "b", "--out", "{out}"], "empty.net.xml"),
    (["run", "--net", "{bad}/missing.net.xml", "--ego-from", "a", "--ego-to", "b", "--out", "{out}"], "missing.net.xml"),
    (["run", "--net", CROSS, "--ego-from", "nope", "--ego-to", "2fo", "--out", "{out}"], "from_edge: unknown edge id 'nope'"),
    (RUN_NET + ["--routes", "{bad}/missing.rou.xml", "--out", "{out}"], "missing.rou.xml: scenario.routes"),
    (RUN_NET + ["--routes", "{bad}/trunc.rou.xml", "--out", "{out}"], "trunc.rou.xml: scenario.routes: not valid XML"),
    (RUN_NET + ["--routes", "{bad}/unknown_edge.rou.xml", "--out", "{out}"], "unknown_edge.rou.xml: scenario.routes"),
    (RUN_NET + ["--routes", "{bad}/unknown_flow.rou.xml", "--out", "{out}"], "names edge 'nowhere'"),
    (["run", "--scenario", "{bad}", "--net", CROSS, "--out", "{out}"], "--scenario: cannot be combined with --net"),
    (["run", "--ego-from", "a", "--out", "{out}"], "only valid together with --net"),
    # sweep
    (["sweep", "{bad}/text.yaml", "--out", "{out}"], "text.yaml: not valid YAML"),
    (["sweep", "{bad}/missing.yaml", "--out", "{out}"], "missing.yaml: sweep file not found"),
    (["sweep", SWEEP, "--out", "{bad}/afile"], "afile: --out: is a file, not a folder"),
    (["sweep", SWEEP, "--out", "{bad}/afile/sweep"], "is a file, not a folder"),
    (["sweep", SWEEP, "--out", "{bad}/not_a_run"], "not_a_run: --out: is a folder that holds no sweep"),
    (["sweep", SWEEP, "--workers", "0", "--out", "{out}"], "--workers: must be >= 1"),
    (["sweep", SWEEP, "--workers", "1000000", "--out", "{out}"], "--workers: at most"),
    (["sweep", SWEEP, "--timeout", "nan", "--out", "{out}"], "--timeout"),
    (["sweep", SWEEP, "--timeout", "inf", "--out", "{out}"], "--timeout"),
    (["sweep", SWEEP, "--timeout", "-1", "--out", "{out}"], "--timeout"),
    (["sweep", SWEEP, "--address", "x:1", "--out", "{out}"], "--address: only valid with --backend ray"),
    (["sweep", SWEEP, "--runs-per-worker", "0", "--out", "{out}"], "--runs-per-worker: must be >= 1"),
    (["sweep", SWEEP, "--backend", "ray", "--runs-per-worker", "2", "--out", "{out}"],
     "--runs-per-worker: only valid with --backend local"),
    # report
    (["report", "{bad}/nowhere"], "results.parquet: no results table"),
    (["report", "{bad}/sw_corrupt", "--out", "{out}"], "sw_corrupt/results.parquet: not a readable Parquet table"),
    (["report", "{bad}/sw_empty", "--out", "{out}"], "sw_empty/results.parquet: not a readable Parquet table"),
    (["report", "{bad}/sw_text", "--out", "{out}"], "sw_text/results.parquet: not a readable Parquet table"),
    (["report", "{bad}/sw_schema", "--out", "{out}"], "column status missing"),
    (["report", "{bad}/sw_failed", "--out", "{out}"], "no successful run to report (2 runs, all failed)"),
    (["report", "{bad}/sw_failed", "--out", "{bad}/afile"], "afile: --out: is a file, not a folder"),
    # render
    (["render", "{bad}/nowhere"], "steps.parquet: missing"),
    (["render", "{bad}/rd_no_steps"], "rd_no_steps/steps.parquet: missing"),
    (["render", "{bad}/rd_corrupt"], "rd_corrupt/steps.parquet: not a readable Parquet table"),
    (["render", "{bad}/rd_empty_agents"], "rd_empty_agents/agents.parquet: not a readable Parquet table"),
    (["render", "{bad}/rd_bad_yaml"], "rd_bad_yaml/config.yaml: not valid YAML"),
    (["render", "{bad}/rd_bad_alpha"], "rd_bad_alpha/config.yaml: planner.alpha: not a number"),
    (["render", "{bad}/rd_no_column"], "rd_no_column/steps.parquet: column y missing"),
    (["render", "{bad}/rd_bad_pred"], "rd_bad_pred: its tables do not fit together at step 1"),
    (["render", "{bad}/rd_bad_pred", "--animate", "--stride", "1", "--out", "{out}.gif"], "rd_bad_pred: its tables do not fit"),
    (["render", "{bad}/rd_ok", "--step", "99"], "--step: 99 is out of range"),
    (["render", "{bad}/rd_ok", "--out", "{bad}"], "--out: is a folder, not a file"),
    (["render", "{bad}/rd_ok", "--out", "{bad}/afile/x.png"], "afile is a file, not a folder"),
    (["render", "{bad}/rd_ok", "--animate", "--fps", "nan"], "--fps"),
    (["render", "{bad}/rd_ok", "--animate", "--fps", "0"], "--fps"),
    (["render", "{bad}/rd_ok", "--animate", "--stride", "0"], "--stride"),
    (["render", "{bad}/rd_ok", "--animate", "--out", "{out}.png"], "--animate writes a GIF"),
    # generate
    (["generate", "four_way_priority", "--maneuver", "left", "--density", "100", "--out", "{bad}/afile"],
     "afile: --out: is a file, not a folder"),
    (["generate", "four_way_priority", "--maneuver", "left", "--density", "100", "--out", "{out}",
      "--figure", "{bad}"], "--figure: is a folder, not a file"),
    (["generate", "four_way_priority", "--maneuver", "left", "--density", "100", "--seed", str(2**40),
      "--out", "{out}"], "--seed"),
    (["generate", "four_way_priority", "--maneuver", "left", "--density", "1e9", "--out", "{out}"], "density"),
    (["generate", "four_way_priority", "--maneuver", "left", "--density", "nan", "--out", "{out}"], "density"),
    (["generate", "four_way_priority", "--maneuver", "left", "--density", "100", "--lanes", "1000",
      "--out", "{out}"], "lanes"),
    (["generate", "four_way_priority", "--maneuver", "left", "--density", "100", "--speed", "inf",
      "--out", "{out}"], "speed"),
    (["generate", "four_way_priority", "--maneuver", "left", "--density", "100", "--approach-length", "1e9",
      "--out", "{out}"], "approach_length"),
    (["generate", "four_way_priority", "--maneuver", "left", "--density", "100", "--time-limit", "1e9",
      "--out", "{out}"], "time_limit"),
    (["generate", "four_way_priority", "--maneuver", "left", "--density", "100", "--out", "{bad}/not_a_run",
      "--force"], "not_a_run: out: is a folder that holds no generated scenario"),
    (["generate", "--suite", str(ROOT / "configs" / "suites" / "defaults.yaml"), "--out", "{bad}/not_a_run",
      "--force"], "not_a_run: out: is a folder that holds no generated scenario"),
    (["generate", "four_way_priority", "--maneuver", "left", "--density", "100", "--out", "{bad}/scn_ok"],
     "scn_ok: out: already exists"),
    (["generate", "nowhere_layout", "--maneuver", "left", "--density", "100", "--out", "{out}"], "layout"),
    (["generate", "--suite", "{bad}/text.yaml", "--out", "{out}"], "text.yaml"),
    # dataset, train, evaluate: output paths (checked before the command starts) and inputs
    (["dataset", "--scenarios", "four_way_priority:left", "--seeds", "0", "--out", "{bad}/afile"],
     "afile: --out: is a file, not a folder"),
    (["dataset", "--scenarios", "four_way_priority:left", "--seeds", "0", "--out", "{bad}/afile/ds"],
     "is a file, not a folder"),
    (["train", "{bad}/train_ok.yaml", "--out", "{bad}"], "--out: is a folder, not a file"),
    (["train", "{bad}/train_ok.yaml", "--out", "{bad}/afile/c.pt"], "afile is a file, not a folder"),
    (["train", "{bad}/text.yaml"], "text.yaml: not valid YAML"),
    (["train", "{bad}/missing.yaml"], "missing.yaml: training config file not found"),
    (["train", "{bad}/train_bad_iterations.yaml"], "train.max_iterations"),
    (["evaluate", "--horizon", "3", "--data", "{bad}/nowhere", "--out", "{bad}/afile"],
     "afile: --out: is a file, not a folder"),
    (["evaluate", "--horizon", "3", "--data", "{bad}/nowhere", "--out", "{out}"], "--data: no dataset manifest"),
    # run: scenario folders with damaged traffic, gui flags
    (["run", "--scenario", "{bad}/scn_trunc", "--out", "{out}"], "scn_trunc/traffic.rou.xml: scenario.dir: not valid XML"),
    (["run", "--scenario", "{bad}/scn_edge", "--out", "{out}"], "scn_edge/traffic.rou.xml: scenario.dir"),
    (["run", "--scenario", "{bad}/nowhere", "--out", "{out}"], "nowhere"),
    (["run", DEFAULT, "--gui-screenshots", "{bad}/afile", "--out", "{out}"], "--gui-screenshots: is a file"),
    (["run", DEFAULT, "--gui-delay", "10", "--out", "{out}"], "--gui-delay: only valid together with --gui"),
    # sweep: a damaged checkpoint is found before any run starts
    (["sweep", "{bad}/sweep_trunc_ckpt.yaml", "--out", "{out}"], "trunc.pt: predictor.checkpoint"),
    # dataset: numbers
    (["dataset", "--scenarios", "four_way_priority:left", "--seeds", "0-99999999999", "--out", "{out}"],
     "--seeds: 99999999999 is above the largest allowed value"),
    (["dataset", "--scenarios", "four_way_priority:left", "--seeds", "0-20000", "--out", "{out}"],
     "--seeds: more than 10000 values"),
    (["dataset", "--scenarios", "four_way_priority:left", "--seeds", "0-999", "--densities", "100,200,300,400,500,600,"
      "700,800,900,1000,1100", "--out", "{out}"], "sources, at most 10000"),
    (["dataset", "--scenarios", "four_way_priority:left", "--seeds", "-1", "--out", "{out}"], "--seeds"),
    (["dataset", "--scenarios", "four_way_priority:left", "--densities", "nan", "--out", "{out}"], "--densities"),
    (["dataset", "--scenarios", "four_way_priority:left", "--densities", "inf", "--out", "{out}"], "--densities"),
    (["dataset", "--scenarios", "four_way_priority:left", "--densities", "1e9", "--out", "{out}"], "--densities"),
    (["dataset", "--scenarios", "four_way_priority:left", "--duration", "nan", "--out", "{out}"], "--duration"),
    (["dataset", "--scenarios", "four_way_priority:left", "--duration", "1e9", "--out", "{out}"], "--duration"),
    (["dataset", "--scenarios", "four_way_priority:left", "--warmup", "-1", "--out", "{out}"], "--warmup"),
    (["dataset", "--scenarios", "four_way_priority:left", "--sample-every", "inf", "--out", "{out}"], "--sample-every"),
    (["dataset", "--scenarios", "four_way_priority:left", "--val-fraction", "nan", "--out", "{out}"], "--val-fraction"),
    (["dataset", "--scenarios", "nowhere", "--out", "{out}"], "--scenarios: unknown scenario 'nowhere'"),
    (["dataset", "--scenarios", "four_way_priority", "--out", "{out}"],
     "the default scenario four_way_priority is four_way_priority:left"),
    (["dataset", "--scenarios", "nowhere:left", "--out", "{out}"], "layout: unknown layout 'nowhere'"),
    (["dataset", "--scenarios", "four_way_priority:fly", "--out", "{out}"], "maneuver: unknown manoeuvre 'fly'"),
    (["dataset", "--scenarios", "four_way_priority:left", "--densities", "extreme", "--out", "{out}"],
     "--densities: unknown level 'extreme'"),
    (["dataset", "--scenarios", "four_way_priority:left", "--densities", "0", "--out", "{out}"], "--densities"),
    (["dataset", "--scenarios", "four_way_priority:left", "--perception-noise", "2", "--out", "{out}"],
     "--perception-noise"),
    (["dataset", "--scenarios", "four_way_priority:left", "--perception-noise", "nan", "--out", "{out}"],
     "--perception-noise"),
    (["dataset", "--scenarios", "four_way_priority:left", "--seeds", "1000", "--splits", "test", "--out", "{out}"],
     "--splits: no source is in ['test']"),
    (["dataset", "--scenarios", "four_way_priority:left", "--splits", "test,tset", "--out", "{out}"],
     "--splits: expected"),
    (["dataset", "--suite", str(ROOT / "configs" / "suites" / "standard.yaml"), "--seeds", "101", "--out", "{out}"],
     "--seeds: seeds [101] are scenario seeds"),
    (["dataset", "--suite", str(ROOT / "configs" / "suites" / "standard.yaml"), "--seeds", "1000-1300",
      "--out", "{out}"], "--suite, --seeds: 14448 sources, at most 10000"),
    (["dataset", "--suite", "{bad}/text.yaml", "--out", "{out}"], "text.yaml"),
    (["dataset", "--like", "{bad}/nowhere", "--out", "{out}"], "--like: no dataset manifest"),
    (["dataset", "--like", "{bad}/ds_text", "--out", "{out}"],
     "ds_text/manifest.json: not a readable dataset manifest"),
    (["dataset", "--like", "{bad}/ds_trunc", "--out", "{out}"], "ds_trunc/manifest.json: not a source list"),
    (["dataset", "--like", "{bad}/ds_like", "--splits", "tset", "--out", "{out}"], "--splits: expected"),
    (["dataset", "--like", "{bad}/ds_like", "--splits", "val", "--out", "{out}"], "--splits: no source"),
    (["dataset", "--like", "{bad}/ds_like", "--perception-noise", "-1", "--out", "{out}"], "--perception-noise"),
    (["dataset", "--like", "{bad}/ds_like", "--out", "{bad}/ds_like"], "is the --like dataset itself"),
    # train: numbers, the config's own out, damaged datasets
    (["train", "{bad}/train_iterations.yaml"], "train.max_iterations"),
    (["train", "{bad}/train_eval_every.yaml"], "train.eval_every"),
    (["train", "{bad}/train_patience.yaml"], "train.patience"),
    (["train", "{bad}/train_batch.yaml"], "train.batch_size"),
    (["train", "{bad}/train_lr.yaml"], "train.lr"),
    (["train", "{bad}/train_seed.yaml"], "train.seed"),
    (["train", "{bad}/train_budget.yaml"], "train.max_seconds"),
    (["train", "{bad}/train_samples.yaml"], "max_train_samples"),
    (["train", "{bad}/train_out_under_file.yaml"], "out of"),
    (["train", "{bad}/train_ds_text.yaml"], "ds_text/manifest.json: not a readable dataset manifest"),
    (["train", "{bad}/train_ds_schema.yaml"], "ds_schema/manifest.json: not a dataset manifest"),
    (["train", "{bad}/train_ds_trunc.yaml"], "s_train.short.npz: not a TrajectoryBatch file"),
    # evaluate: numbers, damaged datasets
    (["evaluate", "--horizon", "3", "--data", "{bad}/ds_trunc", "--max-samples", "0", "--out", "{out}"],
     "--max-samples"),
    (["evaluate", "--horizon", "3", "--data", "{bad}/ds_trunc", "--ece-samples", "1000000000", "--out", "{out}"],
     "--ece-samples"),
    (["evaluate", "--horizon", "3", "--data", "{bad}/ds_trunc", "--threads", "0", "--out", "{out}"], "--threads"),
    (["evaluate", "--horizon", "3", "--data", "{bad}/ds_trunc", "--alphas", "0,1", "--out", "{out}"], "--alphas"),
    (["evaluate", "--horizon", "3", "--data", "{bad}/ds_trunc", "--alphas", "1,x", "--out", "{out}"], "--alphas"),
    (["evaluate", "--horizon", "3", "--data", "{bad}/ds_trunc", "--ece-alpha", "{bad}/e.json", "--out", "{out}"],
     "--ece-alpha: needs --alphas"),
    (["evaluate", "--horizon", "3", "--data", "{bad}/ds_trunc", "--seed", "-1", "--out", "{out}"], "--seed"),
    (["evaluate", "--horizon", "5", "--data", "{bad}/ds_trunc", "--out", "{out}"], "--horizon"),
    (["evaluate", "--horizon", "3", "--data", "{bad}/ds_text", "--out", "{out}"], "ds_text/manifest.json"),
    (["evaluate", "--horizon", "3", "--data", "{bad}/ds_schema", "--out", "{out}"], "ds_schema/manifest.json"),
    (["evaluate", "--horizon", "3", "--data", "{bad}/ds_trunc", "--out", "{out}"],
     "s_test.short.npz: not a TrajectoryBatch file"),
    (["evaluate", "--horizon", "3", "--data", "{bad}/ds_trunc", "--checkpoint", "haicu={bad}/trunc.pt",
      "--predictors", "haicu", "--out", "{out}"], "s_test.short.npz"),
    (["evaluate", "--horizon", "3", "--data", "{bad}/ds_trunc", "--mode-rule", "mass=nan", "--out", "{out}"],
     "--mode-rule"),
    (["evaluate", "--horizon", "3", "--data", "{bad}/ds_trunc", "--mode-rule", "max=two", "--out", "{out}"],
     "--mode-rule"),
    # calibrate: numbers, the files it would write, damaged datasets (it has no --out)
    (["calibrate", "--horizon", "3", "--data", "{bad}/ds_trunc", "--samples", "0"], "--samples"),
    (["calibrate", "--horizon", "3", "--data", "{bad}/ds_trunc", "--samples", "1000000000"], "--samples"),
    (["calibrate", "--horizon", "3", "--data", "{bad}/ds_trunc", "--max-samples", "0"], "--max-samples"),
    (["calibrate", "--horizon", "3", "--data", "{bad}/ds_trunc", "--threads", "1000"], "--threads"),
    (["calibrate", "--horizon", "3", "--data", "{bad}/ds_trunc", "--seed", str(2**40)], "--seed"),
    (["calibrate", "--horizon", "3", "--data", "{bad}/ds_trunc", "--objective", "mse"], "--objective"),
    (["calibrate", "--horizon", "3", "--data", "{bad}/ds_trunc", "--method", "isotonic"], "--method"),
    (["calibrate", "--horizon", "3", "--data", "{bad}/ds_trunc", "--method", "levels", "--level", "1"], "--level"),
    (["calibrate", "--horizon", "3", "--data", "{bad}/ds_trunc", "--method", "levels", "--knots", "2"], "--knots"),
    (["calibrate", "--horizon", "3", "--data", "{bad}/ds_trunc", "--speed-bins", "5,0.5"], "--speed-bins"),
    (["calibrate", "--horizon", "3", "--data", "{bad}/ds_trunc", "--speed-bins", "fast"], "--speed-bins"),
    (["calibrate", "--horizon", "3", "--data", "{bad}/ds_trunc", "--speed-bins", "0,1"], "--speed-bins"),
    (["calibrate", "--horizon", "3", "--data", "{bad}/ds_trunc", "--method", "levels", "--speed-bins", "0.5"],
     "--speed-bins: only with --method scale"),
    (["calibrate", "--horizon", "5", "--data", "{bad}/ds_trunc"], "--horizon"),
    (["calibrate", "--horizon", "3", "--data", "{bad}/ds_trunc", "--predictors", "constant_velocity",
      "--cv-calibration", "{bad}"], "--cv-calibration: is a folder, not a file"),
    (["calibrate", "--horizon", "3", "--data", "{bad}/ds_trunc", "--predictors", "haicu",
      "--checkpoint", "haicu={bad}/nowhere.pt"], "nowhere.pt: --checkpoint: checkpoint file not found"),
    (["calibrate", "--horizon", "3", "--data", "{bad}/ds_trunc", "--predictors", "constant_velocity",
      "--cv-calibration", "{out}/cv.json"], "s_val.short.npz: not a TrajectoryBatch file"),
]


def _case_id(case: tuple[list[str], str]) -> str:
    argv, needle = case
    return f"{argv[0]}-{re.sub(r'[^A-Za-z0-9_.=-]+', '_', needle)[:40]}"


def test_the_table_has_enough_cases():
    assert len(CASES) >= 60 and {a[0] for a, _ in CASES} >= set(OUTPUT_OPTIONS)


@pytest.mark.parametrize("argv, needle", CASES, ids=[_case_id(c) for c in CASES])
def test_bad_input(argv, needle, bad, tmp_path, monkeypatch, capsys):
    cwd = tmp_path / "cwd"  # default output folders (runs/, sweeps/, scenarios/) would land here
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    sweep = tmp_path / "sweep.yaml"
    sweep.write_text(yaml.safe_dump({"base": DEFAULT, "grid": {"seed": [0]}}))
    argv = [a.format(bad=bad, out=tmp_path / "out", cross=_cross_net(), sweep=sweep) for a in argv]
    before_bad, before = _tree(bad), _tree(tmp_path)
    code = main(argv)
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.splitlines()
    assert code == EXIT_BAD_INPUT, err
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], err
    assert _tree(tmp_path) == before and _tree(bad) == before_bad, "something was written"


def test_every_output_option_of_every_command_is_checked():
    parser = _build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for name, command in sub.choices.items():
        outputs = {a.dest for a in command._actions
                   if any(o in ("--out", "--figure", "--gui-screenshots") for o in a.option_strings)}
        assert outputs == {dest for dest, _ in OUTPUT_OPTIONS.get(name, ())}, name


# --- read-only folders ---------------------------------------------------------------------------


def _readonly_cli(argv: list[str], ro: Path, env: dict, timeout: float = 300) -> subprocess.CompletedProcess:
    """The CLI in a subprocess that sees ``ro`` read-only (see the module docstring)."""
    cmd = [sys.executable, "-m", "sumo_uasmpc", *argv]
    if os.geteuid() != 0:
        ro.chmod(0o555)
        try:
            return subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT, timeout=timeout)
        finally:
            ro.chmod(0o755)
    if shutil.which("unshare") is None:
        pytest.skip("root without unshare: no way to make a read-only folder")
    script = 'mount --bind "$1" "$1" && mount -o remount,ro,bind "$1" && shift && exec "$@"'
    proc = subprocess.run(["unshare", "-m", "--propagation", "private", "sh", "-c", script, "sh", str(ro), *cmd],
                          capture_output=True, text=True, env=env, cwd=ROOT, timeout=timeout)
    if proc.returncode != 0 and ("unshare:" in proc.stderr or "mount:" in proc.stderr):
        pytest.skip(f"cannot make a read-only mount here: {proc.stderr.strip()}")
    return proc


@pytest.mark.parametrize("argv, needle", [
    (["run", DEFAULT, "--quiet", "--out", "{ro}/run"], "is not writable"),
    (["run", DEFAULT, "--quiet", "--out", "{ro}/deeper/run"], "is not writable"),
    (["train", str(ROOT / "configs" / "train" / "haicu_short.yaml"), "--out", "{ro}/c.pt"], "is not writable"),
    (["report", "{ro}"], "report: --out: cannot be created"),
])
def test_an_unwritable_output_is_refused_before_any_work(argv, needle, tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    before = _tree(ro)
    proc = _readonly_cli([a.format(ro=ro) for a in argv], ro, dict(os.environ), timeout=120)
    assert proc.returncode == EXIT_BAD_INPUT, proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and needle in lines[0] and str(ro) in lines[0], proc.stderr
    assert _tree(ro) == before


@pytest.mark.sumo
def test_a_read_only_cache_falls_back_to_memory(tmp_path):
    cache = tmp_path / "cache"
    cache.mkdir()
    out = tmp_path / "run"
    env = dict(os.environ, SUMO_UASMPC_CACHE=str(cache))
    proc = _readonly_cli(["run", DEFAULT, *SHORT, "--quiet", "--out", str(out)], cache, env)
    assert proc.returncode == 0, proc.stderr
    assert "expert cache" in proc.stderr and "kept in memory only" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert json.loads((out / "summary.json").read_text())["steps"] > 0
    assert not any(cache.iterdir())


# --- the expert cache ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def expert_inputs(tmp_path_factory):
    """The default scenario's SUMO run and ego, as ``run_episode`` builds them (3 s)."""
    from sumo_uasmpc.config import load_config
    from sumo_uasmpc.sim.setup import resolve_scenario
    from sumo_uasmpc.sumo.bridge import EgoSpec

    cfg = load_config(None, ["scenario.time_limit=3"])
    scenario = resolve_scenario(cfg, tmp_path_factory.mktemp("work"))
    ego = EgoSpec(route_edges=tuple(scenario.ego_route), depart=scenario.ego_depart, length=cfg.ego.length,
                  width=cfg.ego.width, max_speed=cfg.ego.max_speed)
    return scenario.sumo_run(seed=0, step_length=0.1), ego, scenario.time_limit


def _entry(cache: Path) -> Path:
    (entry,) = list((cache / "expert").glob("*.parquet"))
    return entry


@pytest.mark.sumo
def test_expert_cache_verifies_what_it_reads(expert_inputs, tmp_path, monkeypatch, caplog):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from sumo_uasmpc.sim.expert import expert_trajectory

    monkeypatch.setenv("SUMO_UASMPC_CACHE", str(tmp_path / "cache"))
    run, ego, limit = expert_inputs
    first = expert_trajectory(run, ego, limit)
    entry = _entry(tmp_path / "cache")
    assert len(first) > 10 and not caplog.records
    stamp = entry.stat().st_mtime_ns
    pd.testing.assert_frame_equal(expert_trajectory(run, ego, limit), first)  # a hit: read, not rewritten
    assert entry.stat().st_mtime_ns == stamp and not caplog.records

    good = entry.read_bytes()
    table = pq.read_table(entry)
    x = table.column("x").to_numpy().copy()
    x[3] += 1e-6  # a changed value that still decodes, under the old checksum
    flipped = table.set_column(table.schema.get_field_index("x"), "x", pa.array(x))
    damaged = {
        "truncated": lambda: entry.write_bytes(good[: len(good) // 2]),
        "empty": lambda: entry.write_bytes(b""),
        "wrong schema": lambda: pd.DataFrame({"t": [0.0], "z": [1.0]}).to_parquet(entry, index=False),
        "bit flip": lambda: pq.write_table(flipped, entry),
    }
    for what, damage in damaged.items():
        caplog.clear()
        damage()
        with caplog.at_level(logging.WARNING, logger="sumo_uasmpc.sim.expert"):
            again = expert_trajectory(run, ego, limit)
        pd.testing.assert_frame_equal(again, first)
        warnings = [r.getMessage() for r in caplog.records]
        assert len(warnings) == 1 and str(entry) in warnings[0] and "recomputing" in warnings[0], (what, warnings)
        assert entry.read_bytes() == good, f"{what}: the entry is replaced by a whole one"


@pytest.mark.sumo
def test_expert_cache_path_that_is_a_file_falls_back_to_memory(expert_inputs, tmp_path, monkeypatch, caplog):
    from sumo_uasmpc.sim.expert import expert_trajectory

    blocker = tmp_path / "cache"
    blocker.write_text("a file where the cache folder should be\n")
    monkeypatch.setenv("SUMO_UASMPC_CACHE", str(blocker))
    run, ego, limit = expert_inputs
    with caplog.at_level(logging.WARNING, logger="sumo_uasmpc.sim.expert"):
        frame = expert_trajectory(run, ego, limit)
    assert len(frame) > 10
    warnings = [r.getMessage() for r in caplog.records]
    assert len(warnings) == 1 and "kept in memory only" in warnings[0] and str(blocker) in warnings[0]
    assert blocker.read_text().startswith("a file")


# --- run folders -----------------------------------------------------------------------------------


def _summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def _modes(root: Path) -> set[tuple[bool, int]]:
    return {(p.is_dir(), p.stat().st_mode & 0o777) for p in [root, *root.rglob("*")]}


@pytest.mark.sumo
def test_force_replaces_a_run_whole_and_nothing_else_remains(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", DEFAULT, *SHORT, "--seed", "1", "--quiet", "--out", str(out)]) == 0
    assert (out / "plans.parquet").is_file() and _summary(out)["seed"] == 1
    first = _tree(out)
    # without --force a second run is refused and the first stays as it was
    no_plans = ["--set", "logging.predictions=false"]
    assert main(["run", DEFAULT, *SHORT, *no_plans, "--seed", "2", "--quiet", "--out", str(out)]) == EXIT_BAD_INPUT
    assert "already holds a run" in capsys.readouterr().err and _tree(out) == first
    # with --force the folder is the second run alone: no stale plans of the first
    assert main(["run", DEFAULT, *SHORT, *no_plans, "--seed", "2", "--quiet", "--out", str(out), "--force"]) == 0
    assert _summary(out)["seed"] == 2
    assert not (out / "plans.parquet").exists() and not (out / "predictions.parquet").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"], "no staging folder or lock remains"
    # shared project files, like generate's: 0644 files, 0755 folders
    assert _modes(out) <= {(False, 0o644), (True, 0o755)}


@pytest.mark.sumo
def test_a_runs_config_yaml_runs_it_again(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    # a density override generates traffic: kept with the run, named relative to it
    assert main(["run", DEFAULT, *SHORT, "--set", "scenario.density=300", "--quiet", "--out", str(a)]) == 0
    scenario = yaml.safe_load((a / "scenario.yaml").read_text())
    assert scenario["route_files"] == ["routes/four_way_priority-300.rou.xml"]
    assert (a / scenario["route_files"][0]).is_file()
    assert "resolved_scenario" not in yaml.safe_load((a / "config.yaml").read_text())
    assert main(["run", str(a / "config.yaml"), "--quiet", "--out", str(b)]) == 0
    sa, sb = _summary(a), _summary(b)
    assert sa["config_hash"] == sb["config_hash"]
    timing = {"wall_time_s", "real_time_factor", "plan_time_ms_median", "plan_time_ms_p95", "predict_time_ms_median"}
    assert {k: v for k, v in sa.items() if k not in timing} == {k: v for k, v in sb.items() if k not in timing}
    assert (a / scenario["route_files"][0]).read_bytes() == (b / scenario["route_files"][0]).read_bytes()


def _wait_for(predicate, timeout: float, what: str) -> None:
    t0 = time.time()
    while not predicate():
        if time.time() - t0 > timeout:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


@pytest.mark.sumo
def test_two_writers_into_one_folder(tmp_path, capsys):
    out = tmp_path / "run"
    lock = tmp_path / ".run.lock"
    first = subprocess.Popen([sys.executable, "-m", "sumo_uasmpc", "run", DEFAULT, "--set", "scenario.time_limit=8",
                              "--seed", "1", "--quiet", "--out", str(out)], cwd=ROOT, env=dict(os.environ),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(lambda: lock.is_file() and lock.read_text().strip() == str(first.pid), 120, "the first run's lock")
        for force in ([], ["--force"]):
            code = main(["run", DEFAULT, *SHORT, "--seed", "2", "--quiet", "--out", str(out), *force])
            err = capsys.readouterr().err
            assert code == EXIT_BAD_INPUT and f"another run (pid {first.pid}) is writing into this folder" in err, err
        _, stderr = first.communicate(timeout=300)
    finally:
        if first.poll() is None:
            first.kill()
    assert first.returncode == 0, stderr
    assert _summary(out)["seed"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


@pytest.mark.sumo
def test_leftovers_of_a_killed_run_are_removed_on_the_next_start(tmp_path):
    out = tmp_path / "run"
    systmp = tmp_path / "systmp"  # the system's temporary folder for the run: must stay empty
    systmp.mkdir()
    env = dict(os.environ, TMPDIR=str(systmp))
    argv = ["run", DEFAULT, "--set", "scenario.time_limit=20", "--set", "scenario.density=300", "--out", str(out)]
    proc = subprocess.Popen([sys.executable, "-m", "sumo_uasmpc", *argv], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        # kill it mid-episode: once its generated traffic exists and its progress bar has moved
        _wait_for(lambda: list(tmp_path.glob(".run.part-*/work/*.rou.xml")), 120, "the generated traffic")
        buf = b""
        os.set_blocking(proc.stderr.fileno(), False)

        def moved() -> bool:
            nonlocal buf
            buf += proc.stderr.read() or b""
            return re.search(rb"\| [1-9][0-9.]*/20 sim s", buf) is not None

        _wait_for(moved, 120, "the episode to run")
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not out.exists()
    left = sorted(p.name for p in tmp_path.iterdir() if p.name != "systmp")
    assert left[0] == ".run.lock" and left[1].startswith(".run.part-") and len(left) == 2, left
    assert not list(systmp.iterdir()), "a temporary file outside the run's own folder"

    done = subprocess.run([sys.executable, "-m", "sumo_uasmpc", *argv, "--set", "scenario.time_limit=3", "--quiet"],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run", "systmp"]
    assert not list(systmp.iterdir()) and not list(out.rglob(".*")) and not (out / "work").exists()
    assert _summary(out)["steps"] > 0


@pytest.mark.sumo
def test_an_ego_that_sees_no_agent_is_warned_about(tmp_path, caplog):
    # 100 veh/h over the whole network and a 2 m view: nothing within reach in 5 s
    with caplog.at_level(logging.WARNING, logger="sumo_uasmpc.cli.run"):
        code = main(["run", "--net", str(_cross_net()), "--ego-from", "1fi", "--ego-to", "2fo", "--density", "100",
                     "--set", "scenario.time_limit=5", "--set", "scenario.radius=2", "--quiet",
                     "--out", str(tmp_path / "run")])
    assert code == 0
    warnings = [r.getMessage() for r in caplog.records]
    assert any("observed no agent in the whole episode" in w and "--density is for the whole network" in w
               for w in warnings), warnings


def test_two_dataset_builds_into_one_folder(tmp_path, capsys):
    from sumo_uasmpc.files import release_lock, take_lock

    out = tmp_path / "data"
    out.mkdir()
    fd = take_lock(out / ".lock")  # a build in progress (this process holds its lock)
    try:
        code = main(["dataset", "--scenarios", "four_way_priority:left", "--seeds", "0", "--quiet", "--out", str(out)])
    finally:
        release_lock(fd, out / ".lock")
    err = capsys.readouterr().err
    assert code == EXIT_BAD_INPUT and err.count("\n") == 1
    assert f"another `dataset` build (pid {os.getpid()}) is writing into this folder" in err
    assert not any(out.iterdir())
