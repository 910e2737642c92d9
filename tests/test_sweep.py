"""Sweeps: grid expansion and validation, faults, SIGKILL and resume, the Ray backend (real SUMO).

Faults are injected from the test side only (the package has no test hook): a grid point whose
ego route names an unknown edge fails inside its worker, a worker is killed by its pid (which
its run folder's lock file holds), and a task whose payload calls ``os._exit(3)`` when the
worker unpickles it dies with an exit code before it can report.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pandas as pd
import pytest
import yaml

from sumo_uasmpc.cli import EXIT_BAD_INPUT, main
from sumo_uasmpc.config import ConfigError, RunConfig
from sumo_uasmpc.experiments.grid import load_sweep
from sumo_uasmpc.experiments.local import run_local
from sumo_uasmpc.experiments.store import ResultStore, results_frame
from sumo_uasmpc.experiments.worker import RunTask

ROOT = Path(__file__).resolve().parent.parent
DEFAULT = str(ROOT / "configs" / "default.yaml")

#: Columns that measure time, not behaviour: they differ between identical runs.
TIMING = {"wall_time_s", "real_time_factor", "plan_time_ms_median", "plan_time_ms_p95",
          "predict_time_ms_median", "run_time_s", "process_time_s", "cpu_time_s", "peak_rss_mb",
          "started_at", "finished_at", "worker"}


@pytest.fixture(autouse=True)
def _private_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("SUMO_UASMPC_CACHE", str(tmp_path_factory.getbasetemp() / "cache"))


def _sweep_file(tmp: Path, grid: dict, name: str = "t", time_limit: float = 6.0, **extra) -> Path:
    spec = {"name": name, "base": DEFAULT,
            "set": {"scenario.time_limit": time_limit, "logging.predictions": False}, "grid": grid, **extra}
    path = tmp / f"{name}.yaml"
    path.write_text(yaml.safe_dump(spec))
    return path


# --- grid expansion and bad sweep files (no SUMO) ---------------------------------------------


def test_grid_expands_to_validated_runs_with_config_hash_ids(tmp_path):
    path = _sweep_file(tmp_path, {"planner.alpha": [0.25, 1, 5], "planner.horizon": ["short", "long"],
                                  "seed": [0, 1]})
    sweep = load_sweep(path)
    assert len(sweep.runs) == 12 and sweep.keys == ("planner.alpha", "planner.horizon", "seed")
    ids = [r.run_id for r in sweep.runs]
    assert len(set(ids)) == 12
    for run in sweep.runs:
        assert isinstance(run.config, RunConfig) and run.run_id == run.config.config_hash()
        p = run.param_dict
        assert run.config.planner.alpha == p["planner.alpha"] and run.config.seed == p["seed"]
        assert run.config.scenario.time_limit == 6.0 and not run.config.logging.predictions
    # the id is a function of the resolved config alone: same file, same ids; the seed matters
    assert [r.run_id for r in load_sweep(path).runs] == ids
    assert sweep.runs[0].param_dict["seed"] == 0 and sweep.runs[1].param_dict["seed"] == 1
    assert sweep.runs[0].run_id != sweep.runs[1].run_id


def test_also_grids_add_their_points_once_and_fill_every_swept_key(tmp_path):
    """The main grid (2 predictors x 2 alphas) plus p = 0.9 at alpha 1 only, plus a grid that
    repeats main points (run once): 6 runs, and every run's params name every swept key (p at
    the base config's value where the main grid does not vary it)."""
    base_p = RunConfig().planner.p
    path = _sweep_file(tmp_path, {"predictor.name": ["constant_velocity", "haicu"], "planner.alpha": [0.5, 1.0]},
                       also=[{"planner.alpha": [1.0], "planner.p": [0.9]}, {"planner.alpha": [0.5]}])
    sweep = load_sweep(path)
    assert sweep.keys == ("planner.alpha", "predictor.name", "planner.p")  # safe_dump sorts keys
    got = [tuple(r.param_dict.values()) for r in sweep.runs]
    assert got == [(0.5, "constant_velocity", base_p), (0.5, "haicu", base_p),
                   (1.0, "constant_velocity", base_p), (1.0, "haicu", base_p),
                   (1.0, "constant_velocity", 0.9), (1.0, "haicu", 0.9)]
    assert len({r.run_id for r in sweep.runs}) == 6
    for r in sweep.runs:
        assert r.config.planner.p == r.param_dict["planner.p"]
        assert r.config.planner.alpha == r.param_dict["planner.alpha"]


def test_inline_base_and_scenario_folders(tmp_path):
    folders = [tmp_path / "suite" / n for n in ("a", "b")]
    for f in folders:
        f.mkdir(parents=True)
    spec = {"base": {"planner": {"p": 0.9}}, "grid": {"seed": [3]}, "scenarios": ["suite/*"]}
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(spec))
    from sumo_uasmpc.config import ScenarioConfig

    if "dir" not in ScenarioConfig.model_fields:  # a colleague adds ScenarioConfig.dir
        with pytest.raises(ConfigError, match="scenario.dir: unknown key"):
            load_sweep(path)
        pytest.skip("ScenarioConfig.dir does not exist yet: scenario folders cannot be validated")
    sweep = load_sweep(path)
    assert [r.param_dict["scenario.dir"] for r in sweep.runs] == [str(f.resolve()) for f in folders]
    assert all(r.config.planner.p == 0.9 for r in sweep.runs)


@pytest.mark.parametrize(
    "spec, needle",
    [
        ({"base": DEFAULT, "grid": {"planner.bogus": [1, 2]}}, "grid.planner.bogus: unknown key"),
        ({"base": DEFAULT, "grid": {}}, "grid: empty grid"),
        ({"base": DEFAULT}, "grid: empty grid"),
        ({"base": DEFAULT, "grid": {"seed": []}}, "grid.seed: empty list"),
        ({"base": DEFAULT, "grid": {"planner.alpha": [0.5, 0]}}, "grid.planner.alpha"),
        ({"base": DEFAULT, "grid": {"planner.alpha": [-1]}}, "greater than or equal to 0.001"),
        ({"base": DEFAULT, "grid": {"planner.alpha": [1e9]}}, "grid.planner.alpha"),
        ({"base": DEFAULT, "grid": {"seed": [2**40]}}, "grid.seed"),
        ({"base": DEFAULT, "set": {"scenario.time_limit": float("inf")}, "grid": {"seed": [0]}},
         "set.scenario.time_limit"),
        ({"base": DEFAULT, "set": {"planner.alpha": 0}, "grid": {"seed": [0]}}, "set.planner.alpha"),
        ({"base": DEFAULT, "grid": {"seed": 3}}, "grid.seed: must be a list"),
        ({"base": DEFAULT, "grids": {"seed": [0]}}, "grids: unknown key"),
        ({"base": "nowhere.yaml", "grid": {"seed": [0]}}, "base: run config not found"),
        ({"base": DEFAULT, "grid": {"seed": [0, 0]}}, "grid: duplicate grid points"),
        ({"base": DEFAULT, "grid": {"seed": [0]}, "scenarios": ["no/such/folder"]}, "scenarios[0]"),
        ({"base": DEFAULT, "grid": {"seed": [0]}, "also": {"seed": [1]}}, "also: must be a list"),
        ({"base": DEFAULT, "grid": {"seed": [0]}, "also": [{"planner.alpha": [0]}]}, "also[0].planner.alpha"),
        ({"base": DEFAULT, "grid": {"seed": [0]}, "also": [{"seed": []}]}, "also[0].seed: empty list"),
    ],
)
def test_bad_sweep_file_exits_2_and_writes_nothing(spec, needle, tmp_path, capsys):
    path = tmp_path / "bad_sweep.yaml"
    path.write_text(yaml.safe_dump(spec))
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out), "--quiet"]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "bad_sweep.yaml" in err and needle in err and err.count("\n") == 1, err
    assert not out.exists()


def test_missing_sweep_file_exits_2(tmp_path, capsys):
    assert main(["sweep", str(tmp_path / "gone.yaml"), "--out", str(tmp_path / "o")]) == EXIT_BAD_INPUT
    assert "gone.yaml" in capsys.readouterr().err and not (tmp_path / "o").exists()


def test_results_table_from_records_keeps_failed_rows_numeric():
    ok = {"run_id": "b", "status": "ok", "error": "", "params": {"seed": 1}, "density": 200.0,
          "summary": {"ego_progress": 0.5, "arrived": True, "seed": 1}, "timings": {"run_time_s": 2.0},
          "provenance": {"package_version": "0.1.0", "sumo_version": "1.2", "config_hash": "b"}}
    bad = {"run_id": "a", "status": "failed", "error": "boom", "params": {"seed": 0}, "summary": {},
           "timings": {}, "provenance": {"config_hash": "a"}}
    df = results_frame([ok, bad], ["seed"])
    assert list(df["run_id"]) == ["a", "b"] and list(df.columns[:4]) == ["run_id", "status", "error", "seed"]
    assert df["ego_progress"].dtype.kind == "f" and pd.isna(df.loc[0, "ego_progress"])
    assert df.loc[1, "sumo_version"] == "1.2" and df.loc[0, "error"] == "boom"


# --- real SUMO ----------------------------------------------------------------------------------


def _records(out: Path) -> dict[str, dict]:
    return {p.parent.name: json.loads(p.read_text()) for p in (out / "runs").glob("*/record.json")}


class _ExitWhenLoaded:
    """A task payload whose unpickling in the worker process calls ``os._exit(3)``."""

    def __reduce__(self):
        return (os._exit, (3,))

    def config_hash(self) -> str:
        return "exit3"


def test_a_worker_that_exits_before_reporting_is_recorded_with_its_exit_code(tmp_path):
    task = RunTask("exit3", {"seed": 0}, _ExitWhenLoaded(), str(tmp_path / "runs" / "exit3"))
    records: list[dict] = []
    run_local([task], records.append, workers=1)
    assert [r["run_id"] for r in records] == ["exit3"]
    assert records[0]["status"] == "failed"
    assert records[0]["error"] == "worker process died (exit code 3) before reporting a result"


def _kill_when_started(runs: Path, run_id: str, done: threading.Event) -> threading.Thread:
    """Kill the worker of ``run_id`` with SIGKILL as soon as its run folder's lock names it."""

    def watch() -> None:
        lock = runs / f".{run_id}.lock"
        while not done.is_set():
            try:
                pid = int(lock.read_text().strip())
            except (OSError, ValueError):
                time.sleep(0.01)
                continue
            os.kill(pid, signal.SIGKILL)
            return

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    return thread


@pytest.mark.sumo
@pytest.mark.slow
def test_failing_runs_are_recorded_and_the_others_finish(tmp_path, capsys):
    # two grid points fail inside their workers (an ego route through an unknown edge passes the
    # sweep's validation, which checks values, and fails when the run resolves its scenario)
    path = _sweep_file(tmp_path, {"scenario.ego_route": [[], ["no_such_edge"]], "seed": [0, 1]})
    runs = load_sweep(path).runs
    ok_id, kill_id, raise_ids = runs[0].run_id, runs[1].run_id, [r.run_id for r in runs[2:]]
    assert [r.param_dict["scenario.ego_route"] for r in runs] == [[], [], ["no_such_edge"], ["no_such_edge"]]
    out = tmp_path / "out"
    done = threading.Event()
    killer = _kill_when_started(out / "runs", kill_id, done)
    try:
        assert main(["sweep", str(path), "--workers", "2", "--out", str(out), "--quiet"]) == 1
    finally:
        done.set()
        killer.join(5)
    df = pd.read_parquet(out / "results.parquet").set_index("run_id")
    assert sorted(df.index) == sorted(r.run_id for r in runs)
    assert df.loc[ok_id, "status"] == "ok" and df.loc[ok_id, "error"] == ""
    for raise_id in raise_ids:
        assert df.loc[raise_id, "status"] == "failed"
        assert df.loc[raise_id, "error"].startswith("ScenarioError: ")
        assert "ego_route: unknown edge id 'no_such_edge'" in df.loc[raise_id, "error"]
        assert "Traceback" in (out / "runs" / raise_id / "error.txt").read_text()
    assert df.loc[kill_id, "status"] == "failed" and "killed by SIGKILL" in df.loc[kill_id, "error"]
    assert pd.isna(df.loc[kill_id, "closed_loop_score"]) and df.loc[ok_id, "closed_loop_score"] >= 0
    assert df.loc[kill_id, "config_hash"] == kill_id
    assert not list((out / "runs").glob(".*")), "the killed worker's half-built run folder and lock are removed"
    printed = capsys.readouterr().out
    assert "3 failed" in printed and kill_id in printed

    # nothing is retried silently: the same command runs nothing
    before = _records(out)
    assert main(["sweep", str(path), "--out", str(out), "--quiet"]) == 1
    assert _records(out) == before and "(4 already finished, 0 run now)" in capsys.readouterr().out
    # ... unless asked to: the killed run now finishes, the bad grid points fail again
    assert main(["sweep", str(path), "--workers", "2", "--out", str(out), "--quiet", "--retry-failed"]) == 1
    after = _records(out)
    assert after[ok_id] == before[ok_id]
    assert after[kill_id]["status"] == "ok"
    assert all(after[i]["status"] == "failed" for i in raise_ids)


@pytest.mark.sumo
@pytest.mark.slow
def test_a_worker_runs_several_runs_gives_their_results_and_is_replaced_after_a_failure(tmp_path):
    """One worker, up to 10 runs each: the two good runs and the first failing one share a
    process, the failure retires it and the second failing run gets a fresh one; the run done
    by a used worker is step for step the run a fresh process per run gives."""
    path = _sweep_file(tmp_path, {"scenario.ego_route": [[], ["no_such_edge"]], "seed": [0, 1]})
    runs = [r.run_id for r in load_sweep(path).runs]  # ok seed 0, ok seed 1, bad seed 0, bad seed 1
    used, fresh = tmp_path / "used", tmp_path / "fresh"
    assert main(["sweep", str(path), "--workers", "1", "--runs-per-worker", "10", "--out", str(used), "--quiet"]) == 1
    assert main(["sweep", str(path), "--workers", "1", "--runs-per-worker", "1", "--out", str(fresh), "--quiet"]) == 1
    rec_used, rec_fresh = _records(used), _records(fresh)
    pid = {i: rec_used[i]["worker"] for i in runs}
    assert [rec_used[i]["status"] for i in runs] == ["ok", "ok", "failed", "failed"]
    assert pid[runs[0]] == pid[runs[1]] == pid[runs[2]] != pid[runs[3]]
    assert len({rec_fresh[i]["worker"] for i in runs}) == 4  # a fresh process per run
    timing = ["observe_ms", "predict_ms", "plan_ms", "solve_ms", "sumo_ms"]
    for i in runs[:2]:
        a = pd.read_parquet(used / "runs" / i / "steps.parquet").drop(columns=timing)
        b = pd.read_parquet(fresh / "runs" / i / "steps.parquet").drop(columns=timing)
        pd.testing.assert_frame_equal(a, b)
        sa, sb = rec_used[i]["summary"], rec_fresh[i]["summary"]
        clocks = {"wall_time_s", "real_time_factor", "plan_time_ms_median", "plan_time_ms_p95",
                  "predict_time_ms_median"}
        assert {k: v for k, v in sa.items() if k not in clocks} == {k: v for k, v in sb.items() if k not in clocks}
    assert rec_used[runs[3]]["error"] == rec_fresh[runs[3]]["error"]


def _children(pid: int) -> set[int]:
    out = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.add(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.sumo
@pytest.mark.slow
def test_sigkill_mid_sweep_then_resume_runs_each_run_once(tmp_path):
    path = _sweep_file(tmp_path, {"planner.alpha": [0.5, 1.0, 2.0], "seed": [0, 1]}, time_limit=8.0)
    ids = {r.run_id for r in load_sweep(path).runs}
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "sumo_uasmpc", "sweep", str(path), "--workers", "2", "--out", str(out), "--quiet"]
    env = dict(os.environ)
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 240
    while len(_records(out)) < 2 and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    workers = _children(proc.pid)
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    finished = _records(out)
    assert 2 <= len(finished) < len(ids), "the kill must land mid-sweep"
    # the workers die with the sweep: no orphan finishes a run behind the restarted sweep's back
    t0 = time.time()
    while any(_alive(w) for w in workers) and time.time() - t0 < 10:
        time.sleep(0.1)
    assert not any(_alive(w) for w in workers)

    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert f"({len(finished)} already finished, {len(ids) - len(finished)} run now)" in done.stdout
    records = _records(out)
    for run_id, rec in finished.items():  # finished runs were not run again
        assert records[run_id] == rec
    df = pd.read_parquet(out / "results.parquet")
    assert len(df) == len(ids) and set(df["run_id"]) == ids and df["run_id"].is_unique
    assert (df["status"] == "ok").all()
    assert not list(out.rglob(".*.tmp*")) and not [p for p in out.rglob(".*") if p.name != ".lock"]


@pytest.mark.sumo
@pytest.mark.slow
def test_ray_backend_gives_the_local_table(tmp_path):
    pytest.importorskip("ray", reason="Ray is not installed (pip install 'sumo-uasmpc[ray]')")
    # two grid points fail inside their Ray tasks (an unknown ego-route edge): recorded as well
    path = _sweep_file(tmp_path, {"scenario.ego_route": [[], ["no_such_edge"]], "planner.alpha": [0.5, 3.0]})
    ids = [r.run_id for r in load_sweep(path).runs]
    assert main(["sweep", str(path), "--workers", "2", "--out", str(tmp_path / "local"), "--quiet"]) == 1
    code = main(["sweep", str(path), "--backend", "ray", "--workers", "2", "--out", str(tmp_path / "ray"), "--quiet"])
    assert code == 1
    local = pd.read_parquet(tmp_path / "local" / "results.parquet").set_index("run_id")
    ray_df = pd.read_parquet(tmp_path / "ray" / "results.parquet").set_index("run_id")
    assert sorted(ray_df.index) == sorted(local.index) == sorted(ids)
    bad = [i for i in ids if local.loc[i, "status"] != "ok"]
    assert len(bad) == 2 and (ray_df.loc[bad, "error"] == local.loc[bad, "error"]).all()
    same = [i for i in ids if i not in bad]
    assert (ray_df.loc[same, "status"] == "ok").all()
    metrics = [c for c in local.columns if c not in TIMING]
    pd.testing.assert_frame_equal(ray_df.loc[same, metrics], local.loc[same, metrics], check_dtype=False)
    # the Ray task ships the episode files back: each run folder is complete
    for run_id in same:
        assert (tmp_path / "ray" / "runs" / run_id / "steps.parquet").is_file()


def test_unknown_ray_address_is_bad_input(tmp_path, capsys):
    path = _sweep_file(tmp_path, {"seed": [0]})
    assert main(["sweep", str(path), "--address", "x:1", "--out", str(tmp_path / "o")]) == EXIT_BAD_INPUT
    assert "--address" in capsys.readouterr().err


def test_store_lock_refuses_a_second_writer(tmp_path):
    a, b = ResultStore(tmp_path), ResultStore(tmp_path)
    a.lock()
    try:
        with pytest.raises(RuntimeError, match="another sweep"):
            b.lock()
    finally:
        a.unlock()
    b.lock()
    b.unlock()


@pytest.mark.sumo
def test_a_run_over_the_timeout_is_killed_and_recorded(tmp_path, capsys):
    path = _sweep_file(tmp_path, {"seed": [0]}, time_limit=60.0)
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--workers", "1", "--timeout", "1", "--out", str(out), "--quiet"]) == 1
    df = pd.read_parquet(out / "results.parquet")
    assert list(df["status"]) == ["failed"] and df["error"][0] == "timed out after 1 s (worker killed)"
