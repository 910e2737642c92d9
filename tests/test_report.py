"""The sweep report: its numbers are a plain pandas aggregation of results.parquet; the smoke
sweep end to end with 2 workers (real SUMO)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from sumo_uasmpc.cli import EXIT_BAD_INPUT, main
from sumo_uasmpc.experiments.grid import load_sweep
from sumo_uasmpc.experiments.report import METRICS, TTC_SHARE, with_ttc_share

ROOT = Path(__file__).resolve().parent.parent
SMOKE = ROOT / "configs" / "sweeps" / "smoke.yaml"
COLS = [m.column for m in METRICS]
CELL = re.compile(r"(\*\*)?(-?\d+\.\d{3}) ± (\d+\.\d{3}|-)(\*\*)?")


@pytest.fixture(autouse=True)
def _private_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("SUMO_UASMPC_CACHE", str(tmp_path_factory.getbasetemp() / "cache"))


def _synthetic(tmp: Path) -> pd.DataFrame:
    rng = np.random.default_rng(7)
    rows = []
    i = 0
    for pred in ("constant_velocity", "trajectron", "haicu"):
        for hor in ("short", "long"):
            for alpha in (0.25, 1 / 3, 1.0, 4.0):
                for dens in (100.0, 400.0):
                    for seed in range(3):
                        rows.append(dict(run_id=f"{i:016x}", status="ok", error="", predictor=pred, horizon=hor,
                                         alpha=alpha, density=dens, seed=seed,
                                         ego_progress=rng.uniform(0.3, 1), mean_abs_jerk=rng.uniform(0.1, 0.6),
                                         min_ttc_s=rng.uniform(0.5, 4), closed_loop_score=rng.uniform(0.4, 0.9)))
                        i += 1
    rows.append(dict(run_id="f" * 16, status="failed", error="boom", predictor="haicu", horizon="long",
                     alpha=1.0, density=100.0, seed=9, ego_progress=np.nan, mean_abs_jerk=np.nan,
                     min_ttc_s=np.nan, closed_loop_score=np.nan))
    df = pd.DataFrame(rows)
    df.to_parquet(tmp / "results.parquet", index=False)
    return df


def _md_table(md: str, title_start: str) -> list[list[str]]:
    block = md.split(f"### {title_start}", 1)[1].split("\n\n", 1)[1].split("\n\n", 1)[0]
    return [[c.strip() for c in line.strip("|").split("|")] for line in block.strip().splitlines()]


def _check_against_pandas(df: pd.DataFrame, report_dir: Path) -> None:
    """Every closed-loop and alpha table equals a direct groupby of the ok rows."""
    ok = df[df["status"] == "ok"].assign(**{TTC_SHARE: lambda d: (d.min_ttc_s < 3.0).astype(float)})
    direct = ok.groupby(["horizon", "predictor"])[COLS].agg(["mean", "sem", "count"])
    csv = pd.read_csv(report_dir / "tables" / "closed_loop.csv")
    assert len(csv) == len(direct) * len(COLS)
    for r in csv.itertuples():
        row = direct.loc[(r.horizon, r.predictor)]
        assert r.mean == pytest.approx(row[(r.metric, "mean")], rel=1e-12)
        assert (np.isnan(r.sem) and np.isnan(row[(r.metric, "sem")])) or r.sem == pytest.approx(row[(r.metric, "sem")])
        assert r.n == row[(r.metric, "count")]
    md = (report_dir / "report.md").read_text()
    html = (report_dir / "report.html").read_text()
    table = _md_table(md, "Closed-loop planning")
    header, body = table[0], table[2:]
    for m, line in zip(METRICS, body):
        assert line[0].startswith(m.name)
        for col, cell in zip(header[1:], line[1:]):
            hor = "short" if col.startswith("Short") else "long"
            pred = {"T++": "trajectron", "HAICU": "haicu", "Const.": "constant_velocity"}[col.split(": ")[1]]
            got = CELL.fullmatch(cell)
            assert got, cell
            assert float(got.group(2)) == pytest.approx(round(direct.loc[(hor, pred), (m.column, "mean")], 3), abs=1e-9)
            sem = direct.loc[(hor, pred), (m.column, "sem")]
            assert got.group(3) == ("-" if np.isnan(sem) else f"{sem:.3f}")
            # bold = best of the row within its horizon
            peers = direct.xs(hor, level="horizon")[(m.column, "mean")].round(3)
            best = peers.max() if m.higher_is_better else peers.min()
            assert bool(got.group(1)) == (len(peers) > 1 and round(direct.loc[(hor, pred), (m.column, "mean")], 3) == best), cell
            assert cell.strip("*") in html
    for pred in ok["predictor"].unique():
        for hor in ok["horizon"].unique():
            sel = ok[(ok["predictor"] == pred) & (ok["horizon"] == hor)]
            d = sel.groupby("alpha")[COLS].agg(["mean", "sem"])
            csv = pd.read_csv(report_dir / "tables" / f"alpha_{pred}_{hor}.csv")
            for r in csv.itertuples():
                assert r.mean == pytest.approx(d.loc[r.alpha, (r.metric, "mean")], rel=1e-9)
    for png in report_dir.glob("*.png"):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_report_numbers_equal_a_pandas_aggregation(tmp_path, capsys):
    df = _synthetic(tmp_path)
    assert main(["report", str(tmp_path)]) == 0
    report = tmp_path / "report"
    _check_against_pandas(df, report)
    md = (report / "report.md").read_text()
    assert "| Metric | Short horizon (3 s): T++ | Short horizon (3 s): HAICU | Short horizon (3 s): Const." in md
    # per-density sensitivity and density tables, one alpha plot per metric, the trade-off plot
    ok = df[df["status"] == "ok"]
    sel = ok[(ok.predictor == "haicu") & (ok.horizon == "long") & (ok.density == 400.0)]
    # without suite folder names the density class is the numeric density
    csv = pd.read_csv(report / "tables" / "alpha_haicu_long_density_400_veh_h_lane.csv")
    d = (sel.min_ttc_s < 3.0).astype(float).groupby(sel.alpha).agg(["mean", "sem"])
    ttc = csv[csv.metric == TTC_SHARE].set_index("alpha")
    assert np.allclose(ttc["mean"], d["mean"]) and np.allclose(ttc["sem"], d["sem"])
    dens = pd.read_csv(report / "tables" / "density_trajectron_short.csv")
    d = ok[(ok.predictor == "trajectron") & (ok.horizon == "short")].groupby("density")["ego_progress"].mean()
    d.index = [f"{x:g} veh/h/lane" for x in d.index]
    assert np.allclose(dens[dens.metric == "ego_progress"].set_index("density")["mean"].loc[d.index], d)
    names = {p.name for p in report.glob("*.png")}
    assert names == {f"alpha_{c}.png" for c in COLS} | {"tradeoff_progress_ttc.png"}
    assert "## Failed runs" in md and "boom" in md
    alpha_table = _md_table(md, "Sensitivity to alpha: T++, short horizon (3 s) (Tables")
    assert alpha_table[0][1:] == ["α=1/4", "α=1/3", "α=1", "α=4"]


def test_report_of_a_folder_without_results_exits_2(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == EXIT_BAD_INPUT
    assert "results.parquet" in capsys.readouterr().err
    assert not (tmp_path / "report").exists()


@pytest.mark.sumo
@pytest.mark.slow
def test_smoke_sweep_end_to_end_with_two_workers(tmp_path, capsys):
    out = tmp_path / "smoke"
    assert main(["sweep", str(SMOKE), "--workers", "2", "--out", str(out), "--quiet"]) == 0
    sweep = load_sweep(SMOKE)
    df = pd.read_parquet(out / "results.parquet")
    assert len(df) == len(sweep.runs) == 8
    assert sorted(df["run_id"]) == sorted(r.run_id for r in sweep.runs)
    assert (df["status"] == "ok").all() and (df["error"] == "").all()
    by_id = df.set_index("run_id")
    for run in sweep.runs:  # every swept parameter is a column with the run's value
        for key, value in run.params:
            assert by_id.loc[run.run_id, key] == value
        assert by_id.loc[run.run_id, "config_hash"] == run.run_id
        assert (out / "runs" / run.run_id / "steps.parquet").is_file()
    for col in ("package_version", "sumo_version", "python_version", "wall_time_s", "run_time_s",
                "process_time_s", "started_at", "density", "min_ttc_s", *(c for c in COLS if c != TTC_SHARE)):
        assert df[col].notna().all(), col
    assert df["worker"].nunique() == 2  # two worker processes, each doing runs one after the other
    assert main(["report", str(out)]) == 0
    _check_against_pandas(df, out / "report")


def test_statistics_section_pairs_runs_and_keeps_ttc_censored(tmp_path):
    """Suite-named scenarios, two alphas and two predictors on the same (scenario, seed) pairs:
    the paired alpha differences equal a hand computation, densities are (family, level)
    classes, failed runs are counted, and the TTC table never averages the 10 s sentinel."""
    rows, rng = [], np.random.default_rng(3)
    scenarios = ["four_way_priority-left-low", "roundabout-right-low", "t_junction-left-high",
                 "highway_merge-merge-high", "arterial-straight-high"]
    for k, scen in enumerate(scenarios):
        for pred in ("constant_velocity", "haicu"):
            for alpha in (1.0, 3.0):
                score = 0.5 + 0.1 * k + (0.05 if alpha == 3.0 else 0.0) + rng.normal(0, 0.01)
                ttc = 10.0 if k % 2 else 1.0 + 0.1 * k
                rows.append(dict(run_id=f"{len(rows):016x}", status="ok", error="", predictor=pred, horizon="short",
                                 alpha=alpha, density=200.0, seed=0, **{"scenario.dir": f"/s/{scen}"},
                                 ego_progress=0.9, mean_abs_jerk=0.2, min_ttc_s=ttc, closed_loop_score=score,
                                 at_fault_collisions=0.0))
    rows[-1].update(status="failed", error="boom", closed_loop_score=np.nan)  # haicu, alpha 3, last scenario
    df = pd.DataFrame(rows)
    df.to_parquet(tmp_path / "results.parquet", index=False)
    assert main(["report", str(tmp_path)]) == 0
    tables = tmp_path / "report" / "tables"
    paired = pd.read_csv(tables / "stats_paired_alpha_closed_loop_score.csv")
    ok = df[df.status == "ok"]
    for pred, n in (("constant_velocity", 5), ("haicu", 4)):
        wide = ok[ok.predictor == pred].pivot(index="scenario.dir", columns="alpha", values="closed_loop_score").dropna()
        row = paired[paired.predictor == pred].iloc[0]
        assert row["n"] == n == len(wide) and row["mean"] == pytest.approx((wide[3.0] - wide[1.0]).mean())
        assert row["ci_low"] <= row["mean"] <= row["ci_high"]
    assert int(paired[paired.predictor == "haicu"].iloc[0]["n_failed"]) == 1
    md = (tmp_path / "report" / "report.md").read_text()
    assert "## Statistics" in md and "motorway high" in md and "urban low" in md
    ttc = pd.read_csv(tables / "stats_ttc.csv")
    finite = ok[ok.min_ttc_s < 10.0].groupby(["predictor", "alpha"]).min_ttc_s.mean()
    assert len(ttc) == 4
    for _, r in ttc.iterrows():
        assert r["mean_finite_s"] == pytest.approx(finite[(r["predictor"], r["alpha"])]) and r["mean_finite_s"] < 3.0


def test_ttc_row_is_the_share_of_episodes_with_a_collision_projected_within_3_s():
    """The sentinel (10 s: none projected) and 3.0 s count as none, 2.99 s as one; a run with no
    TTC stays missing, so it is not counted as safe."""
    df = pd.DataFrame({"min_ttc_s": [10.0, 2.99, 3.0, 0.4, np.nan]})
    got = with_ttc_share(df)[TTC_SHARE].to_numpy()
    assert np.array_equal(got[:4], [0.0, 1.0, 0.0, 1.0]) and np.isnan(got[4])


def test_calibrated_runs_are_their_own_predictor_in_the_tables(tmp_path):
    """A sweep with predictor.calibration none and fitted (the study's `also:` rows): the report
    keeps them apart ('HAICU' and 'HAICU+fitted' columns, each the mean of its own runs), and a
    single calibration value adds no suffix."""
    from sumo_uasmpc.experiments.report import write_report

    rng = np.random.default_rng(3)
    rows = []
    for i, (cal, base) in enumerate([(c, b) for c, b in ((np.nan, 0.4), ("fitted", 0.8)) for _ in range(6)]):
        rows.append(dict(run_id=f"{i:016x}", status="ok", error="", predictor="haicu", horizon="long", alpha=1.0,
                         density=100.0, seed=i % 6, **{"predictor.calibration": cal},
                         ego_progress=1.0, mean_abs_jerk=0.3, min_ttc_s=5.0,
                         closed_loop_score=base + 0.01 * rng.standard_normal()))
    df = pd.DataFrame(rows)
    df.to_parquet(tmp_path / "results.parquet", index=False)
    write_report(tmp_path)
    csv = pd.read_csv(tmp_path / "report" / "tables" / "closed_loop.csv")
    score = csv[csv.metric == "closed_loop_score"].set_index("predictor")
    assert set(score.index) == {"haicu", "haicu+fitted"}
    assert score.loc["haicu", "mean"] == pytest.approx(df[df["predictor.calibration"].isna()].closed_loop_score.mean())
    assert score.loc["haicu+fitted", "mean"] == pytest.approx(df[df["predictor.calibration"] == "fitted"].closed_loop_score.mean())
    assert (score["n"] == 6).all()
    md = (tmp_path / "report" / "report.md").read_text()
    assert "Long horizon (8 s): HAICU (fitted)" in md

    one = df[df["predictor.calibration"] == "fitted"]
    (tmp_path / "one").mkdir()
    one.to_parquet(tmp_path / "one" / "results.parquet", index=False)
    write_report(tmp_path / "one")
    csv = pd.read_csv(tmp_path / "one" / "report" / "tables" / "closed_loop.csv")
    assert set(csv.predictor) == {"haicu"}
