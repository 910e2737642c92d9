"""Design-aware sweep statistics against hand computations on small synthetic results tables."""

from __future__ import annotations

import itertools

import numpy as np
import pandas as pd
import pytest

from sumo_uasmpc.experiments.statistics import (
    MOTORWAY_LAYOUTS,
    add_density_columns,
    as_frame,
    bootstrap_ci,
    cell_counts,
    failed_runs,
    family_density,
    paired_differences,
    suppress_small_cells,
    ttc_summary,
    variance_decomposition,
)

SCEN = [f"scenarios/standard/four_way_priority-left-{lv}" for lv in ("low", "medium", "high")] + [
    "scenarios/standard/highway_merge-merge-low", "scenarios/standard/roundabout-right-high"]
DIFFS = {0.5: [0.10, 0.20, 0.30, 0.40, 0.50], 2.0: [-0.05, 0.0, -0.10, 0.05, -0.20]}


def _alpha_table() -> pd.DataFrame:
    """5 scenarios x 3 alphas, one predictor; score(alpha) = base(scenario) + DIFFS[alpha]."""
    rows = []
    for i, s in enumerate(SCEN):
        base = 0.4 + 0.07 * i
        rows.append({"status": "ok", "scenario.dir": s, "planner.alpha": 1.0, "closed_loop_score": base})
        for a, d in DIFFS.items():
            rows.append({"status": "ok", "scenario.dir": s, "planner.alpha": a, "closed_loop_score": base + d[i]})
    return pd.DataFrame(rows)


# -- family_density -----------------------------------------------------------------------------
@pytest.mark.parametrize("name, expected", [
    ("highway_merge-merge-high", ("motorway", "high")),
    ("scenarios/standard/highway_merge-straight-low/", ("motorway", "low")),
    ("four_way_priority-left-low", ("urban", "low")),
    ("/abs/path/roundabout-straight-medium", ("urban", "medium")),
    ("t_junction-left-medium-s120", ("urban", "medium")),  # generated default name
    ("four_way_priority-left-250vph-s3", ("urban", "custom")),
    ("my_crossing", ("urban", "custom")),
    ("highway_merge", ("motorway", "custom")),
    (None, ("urban", "custom")),
])
def test_family_density(name, expected):
    assert family_density(name) == expected


def test_motorway_layouts_match_catalogue():
    from sumo_uasmpc.scenarios.layouts import LAYOUTS

    assert MOTORWAY_LAYOUTS == {k for k, v in LAYOUTS.items() if v.family == "motorway"}


def test_add_density_columns():
    out = add_density_columns(_alpha_table())
    got = dict(zip(out["scenario.dir"], zip(out["density.family"], out["density.level"])))
    assert got[SCEN[3]] == ("motorway", "low") and got[SCEN[1]] == ("urban", "medium")
    assert set(add_density_columns(pd.DataFrame({"x": [1]}))["density.level"]) == {"custom"}


# -- paired differences -------------------------------------------------------------------------
def test_paired_difference_hand_computation():
    res = paired_differences(_alpha_table(), "closed_loop_score", "planner.alpha", 1.0, n_boot=4000, seed=3)
    assert [r.value for r in res] == [0.5, 2.0]
    for r in res:
        d = np.array(DIFFS[r.value])
        assert r.group == () and r.n == 5 and r.n_failed == 0 and r.n_unmatched == 0
        assert r.mean == pytest.approx(d.mean(), abs=1e-12)
        # the documented resampling, done here by hand over the pairs in scenario order
        idx = np.random.default_rng(3).integers(0, 5, size=(4000, 5))
        means = d[idx].mean(axis=1)
        assert (r.ci_low, r.ci_high) == pytest.approx(tuple(np.percentile(means, [2.5, 97.5])), abs=1e-12)
        assert r.ci_low < r.mean < r.ci_high
        assert d.min() <= r.ci_low and r.ci_high <= d.max()
    assert res[0].mean == pytest.approx(0.30)
    assert res[0].ci_low > 0  # every pair improves: the interval excludes 0
    assert res[1].ci_low < 0 < res[1].ci_high


def test_paired_difference_independent_of_row_order():
    df = _alpha_table()
    a = paired_differences(df, "closed_loop_score", "planner.alpha", 1.0)
    b = paired_differences(df.sample(frac=1.0, random_state=1), "closed_loop_score", "planner.alpha", 1.0)
    assert a == b


def test_bootstrap_matches_exact_enumeration():
    """n = 5: all 5^5 equally likely resamples give the exact bootstrap distribution; the Monte
    Carlo interval lies within +-1 percentage point of its 2.5 % and 97.5 % quantiles."""
    d = np.array([0.3, -0.1, 0.8, 0.05, 0.45])
    means = np.sort([d[list(i)].mean() for i in itertools.product(range(5), repeat=5)])
    q = lambda p: means[int(np.floor(p * (len(means) - 1)))]  # noqa: E731
    lo, hi = bootstrap_ci(d, n_boot=20000, seed=0)
    assert q(0.015) <= lo <= q(0.035)
    assert q(0.965) <= hi <= q(0.985)


def test_bootstrap_width_shrinks_with_more_pairs():
    rng = np.random.default_rng(0)
    x = rng.normal(0.1, 0.2, size=400)
    widths = [np.subtract(*bootstrap_ci(x[:n])[::-1]) for n in (10, 40, 160, 400)]
    assert all(a > b for a, b in zip(widths, widths[1:]))
    # ~ 2 * 1.96 * sd / sqrt(n) for a large sample
    assert widths[-1] == pytest.approx(2 * 1.96 * x.std() / np.sqrt(400), rel=0.15)


def test_bootstrap_degenerate():
    assert np.isnan(bootstrap_ci([1.0])).all() and np.isnan(bootstrap_ci([])).all()
    assert bootstrap_ci([0.2, 0.2, 0.2]) == pytest.approx((0.2, 0.2))


def test_failed_run_drops_its_pair_and_is_counted():
    df = _alpha_table()
    hit = (df["scenario.dir"] == SCEN[4]) & (df["planner.alpha"] == 0.5)
    df.loc[hit, "status"] = "failed"
    df.loc[hit, "closed_loop_score"] = np.nan
    # another scenario's baseline run failed too: that drops its pair for both alphas
    base = (df["scenario.dir"] == SCEN[0]) & (df["planner.alpha"] == 1.0)
    df.loc[base, "status"] = "failed"
    # and one alpha=2 run is missing altogether (not yet run)
    df = df[~((df["scenario.dir"] == SCEN[2]) & (df["planner.alpha"] == 2.0))]
    r05, r2 = paired_differences(df, "closed_loop_score", "planner.alpha", 1.0)
    assert (r05.n, r05.n_failed, r05.n_unmatched) == (3, 2, 0)
    assert r05.mean == pytest.approx(np.mean([0.20, 0.30, 0.40]))
    assert (r2.n, r2.n_failed, r2.n_unmatched) == (3, 1, 1)
    assert r2.mean == pytest.approx(np.mean([0.0, 0.05, -0.20]))


def test_paired_within_cells_and_seeds():
    """Predictor vs constant velocity within horizon and alpha, pairs over (scenario, seed)."""
    rows = []
    for s, seed, hor, alpha in itertools.product(SCEN[:3], (0, 1), ("short", "long"), (1.0, 2.0)):
        base = 0.5 + 0.01 * seed
        for pred, gain in (("constant_velocity", 0.0), ("haicu", 0.1 if hor == "short" else -0.1)):
            rows.append({"status": "ok", "scenario.dir": s, "seed": seed, "predictor.name": pred,
                         "planner.horizon": hor, "planner.alpha": alpha,
                         "closed_loop_score": base + gain * alpha})
    df = pd.DataFrame(rows)
    res = paired_differences(df, "closed_loop_score", "predictor.name", "constant_velocity")
    frame = as_frame(res)
    assert list(frame.columns[:2]) == ["planner.horizon", "planner.alpha"]
    assert len(res) == 4 and all(r.n == 6 and r.value == "haicu" for r in res)
    got = {dict(r.group)["planner.horizon"]: {} for r in res}
    for r in res:
        got[dict(r.group)["planner.horizon"]][dict(r.group)["planner.alpha"]] = r.mean
    assert got == {"short": pytest.approx({1.0: 0.1, 2.0: 0.2}), "long": pytest.approx({1.0: -0.1, 2.0: -0.2})}
    # without a seed column a repeated (scenario, point) is ambiguous: refused, not averaged
    with pytest.raises(ValueError, match="share a grid point"):
        paired_differences(df.drop(columns="seed"), "closed_loop_score", "predictor.name", "constant_velocity")
    with pytest.raises(ValueError, match="no column"):
        paired_differences(df, "closed_loop_score", "planner.nope", 1.0)


# -- variance decomposition ---------------------------------------------------------------------
def _grid(score) -> pd.DataFrame:
    rows = [{"status": "ok", "scenario.dir": s, "predictor.name": p, "planner.alpha": a,
             "closed_loop_score": score(i, j, a)}
            for i, s in enumerate(SCEN[:3]) for j, p in enumerate(("a", "b")) for a in (0.5, 1.0)]
    return pd.DataFrame(rows)


def test_eta2_one_factor_explains_all():
    shares = {v.term: v for v in variance_decomposition(_grid(lambda i, j, a: 0.2 * i))}
    assert shares["scenario.dir"].eta2 == pytest.approx(1.0)
    assert shares["predictor.name"].eta2 == pytest.approx(0.0)
    assert shares["planner.alpha"].eta2 == pytest.approx(0.0)
    assert shares["scenario.dir x predictor.name"].eta2 == pytest.approx(1.0)
    # absent columns are one level (not varied)
    assert (shares["seed"].levels, shares["seed"].eta2) == (1, 0.0)
    assert (shares["planner.horizon"].levels, shares["scenario.dir"].levels, shares["scenario.dir"].n) == (1, 3, 12)


def test_eta2_hand_computed():
    # y = i (scenario 0,1,2) + 3 j (predictor 0,1): SS_scen = 4*(1+0+1) = 8, SS_pred = 6*1.5^2*2 = 27
    df = _grid(lambda i, j, a: i + 3 * j)
    df.loc[len(df)] = {"status": "failed", "scenario.dir": SCEN[0], "predictor.name": "a",
                       "planner.alpha": 2.0, "closed_loop_score": 100.0}  # failed: not counted
    shares = {v.term: v.eta2 for v in variance_decomposition(df)}
    assert shares["scenario.dir"] == pytest.approx(8 / 35)
    assert shares["predictor.name"] == pytest.approx(27 / 35)
    assert shares["planner.alpha"] == pytest.approx(0.0)
    assert shares["scenario.dir x predictor.name"] == pytest.approx(1.0)
    const = variance_decomposition(_grid(lambda i, j, a: 0.5), factors=("planner.alpha",))
    assert len(const) == 1 and np.isnan(const[0].eta2)


# -- TTC ----------------------------------------------------------------------------------------
def test_ttc_summary_never_averages_sentinels():
    ttc = {"haicu": [0.5, 1.0, 2.1, 10.0, 10.0, 10.0, 10.0], "constant_velocity": [0.4, 0.8, 10.0],
           "trajectron": [1.0, 2.0, 10.0, 10.0], "t_even": [1.0, 2.0, 2.5, 10.0]}
    rows = [{"status": "ok", "predictor.name": p, "min_ttc_s": v} for p, vs in ttc.items() for v in vs]
    rows.append({"status": "failed", "predictor.name": "haicu", "min_ttc_s": np.nan})
    res = {dict(r.group)["predictor.name"]: r for r in ttc_summary(pd.DataFrame(rows), by=("predictor.name",))}
    h = res["haicu"]
    assert (h.n, h.n_failed, h.n_within, h.n_finite) == (7, 1, 3, 3)
    assert h.share_within == pytest.approx(3 / 7)
    assert h.median_censored and h.median_s == 10.0
    assert h.mean_finite_s == pytest.approx((0.5 + 1.0 + 2.1) / 3)  # not (3.6 + 40) / 7
    c = res["constant_velocity"]
    assert (c.median_s, c.median_censored, c.share_within) == (0.8, False, pytest.approx(2 / 3))
    assert c.mean_finite_s == pytest.approx(0.6)
    # half the episodes without a projected collision: np.median would say 6 s; it is censored
    assert res["trajectron"].median_censored and res["trajectron"].median_s == 10.0
    assert res["t_even"].median_s == pytest.approx(2.25) and not res["t_even"].median_censored
    # a tighter bound counts fewer episodes as "within"; the finite TTCs stay the same
    (h1,) = [r for r in ttc_summary(pd.DataFrame(rows), by=("predictor.name",), within_s=1.0)
             if dict(r.group)["predictor.name"] == "haicu"]
    assert (h1.n_within, h1.n_finite, h1.mean_finite_s) == (1, 3, pytest.approx(3.6 / 3))


def test_ttc_summary_all_none_and_within_bound():
    df = pd.DataFrame({"status": ["ok"] * 3, "min_ttc_s": [10.0, np.inf, 2.95]})
    (r,) = ttc_summary(df, by=("predictor.name",))  # absent column: one cell
    assert r.group == () and r.n == 3 and r.n_within == 1 and r.n_finite == 1
    assert r.mean_finite_s == pytest.approx(2.95) and r.median_censored
    (r,) = ttc_summary(df.iloc[:2], by=())
    assert r.n_finite == 0 and np.isnan(r.mean_finite_s) and r.share_within == 0.0


# -- counts -------------------------------------------------------------------------------------
def _counts_table() -> pd.DataFrame:
    rows = [("haicu", "short", "ok"), ("haicu", "short", "ok"), ("haicu", "short", "failed"),
            ("haicu", "long", "ok"), ("constant_velocity", "long", "failed"), ("constant_velocity", "short", "ok"),
            ("constant_velocity", "short", "ok")]
    return pd.DataFrame(rows, columns=["predictor.name", "planner.horizon", "status"]).assign(
        error=lambda d: np.where(d.status == "failed", "planner: infeasible\ntraceback ...", ""))


def test_cell_counts_and_suppression():
    counts = cell_counts(_counts_table(), ("planner.horizon", "predictor.name", "planner.alpha"))
    got = {tuple(v for _, v in c.group): (c.n_ok, c.n_failed) for c in counts}
    assert got == {("long", "constant_velocity"): (0, 1), ("long", "haicu"): (1, 0),
                   ("short", "constant_velocity"): (2, 0), ("short", "haicu"): (2, 1)}
    split = suppress_small_cells(counts)
    assert set(split.kept["planner.horizon"] + "/" + split.kept["predictor.name"]) == {
        "short/constant_velocity", "short/haicu"}
    assert set(split.suppressed["planner.horizon"] + "/" + split.suppressed["predictor.name"]) == {
        "long/constant_velocity", "long/haicu"}
    table = pd.DataFrame({"predictor": ["a", "b", "c"], "mean": [0.1, 0.2, 0.3], "n": [5, 1, 2]})
    split = suppress_small_cells(table)
    assert list(split.kept["predictor"]) == ["a", "c"] and list(split.suppressed["predictor"]) == ["b"]
    assert list(suppress_small_cells(table, min_n=3).kept["predictor"]) == ["a"]


def test_failed_runs_counted_per_combination():
    res = failed_runs(_counts_table())
    got = {tuple(v for _, v in r.group): (r.n_failed, r.n_runs, r.errors) for r in res}
    assert got == {("constant_velocity", "long"): (1, 1, ("planner: infeasible",)),
                   ("haicu", "short"): (1, 3, ("planner: infeasible",))}
    assert failed_runs(_counts_table().assign(status="ok")) == ()
