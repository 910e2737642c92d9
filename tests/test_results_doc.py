"""docs/results.md: its generated tables equal a fresh aggregation of the committed study
results, and the aggregation itself equals hand computations on a small synthetic table."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from sumo_uasmpc.cli import EXIT_BAD_INPUT, main
from sumo_uasmpc.experiments.results_doc import (
    best_alpha_interval,
    normalise,
    result_blocks,
    stale_blocks,
    update_doc,
)

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "results.md"
RESULTS = ROOT / "docs" / "results"


def _synthetic() -> pd.DataFrame:
    """4 urban scenarios x 2 seeds + 1 motorway scenario x 1 seed; HAICU and Const. at
    alpha 1/3, 1, 3 (short horizon) and HAICU fitted at alpha 1. HAICU's score is 0.1 higher at
    alpha 1/3 on every pair; fitted adds 0.05 + a pair-dependent term; TTC of HAICU all
    censored (10 s)."""
    rng = np.random.default_rng(11)
    rows = []
    pairs = [(f"/s/four_way_priority-left-{lv}", seed) for lv in ("low", "medium") for seed in (0, 1)]
    pairs += [(f"/s/roundabout-left-high", seed) for seed in (0, 1)] + [("/s/highway_merge-merge-high", 0)]
    for k, (scen, seed) in enumerate(pairs):
        base = 0.4 + 0.05 * k
        for pred in ("haicu", "constant_velocity"):
            for alpha in (1 / 3, 1.0, 3.0):
                score = base + (0.1 if (pred == "haicu" and alpha < 1) else 0.0) + rng.normal(0, 0.01)
                rows.append({"predictor.name": pred, "planner.horizon": "short", "planner.alpha": alpha,
                             "predictor.calibration": "none", "scenario.dir": scen, "seed": seed,
                             "closed_loop_score": score, "min_ttc_s": 10.0 if pred == "haicu" else 1.0 + 0.1 * k})
        rows.append({"predictor.name": "haicu", "planner.horizon": "short", "planner.alpha": 1.0,
                     "predictor.calibration": "fitted", "scenario.dir": scen, "seed": seed,
                     "closed_loop_score": base + 0.05 + 0.01 * k, "min_ttc_s": 2.0})
    df = pd.DataFrame(rows)
    df["status"], df["error"] = "ok", ""
    df["ego_progress"], df["mean_abs_jerk"] = 0.9, 0.2
    df["steps"], df["fallback_steps"], df["violation_steps"] = 100, 5, 5
    df["at_fault_collisions"], df["drivable_area_compliance"] = 0.0, 1.0
    df["run_id"] = [f"{i:016x}" for i in range(len(df))]
    df["predictor"], df["horizon"], df["alpha"] = df["predictor.name"], df["planner.horizon"], df["planner.alpha"]
    return df


def _block(blocks, slug: str) -> str:
    return next(b.text for b in blocks if b.slug == slug)


def _row(text: str, label: str) -> list[str]:
    """The cells after the label cells of the row starting with ``label`` ('A | B' = two)."""
    line = next(ln for ln in text.splitlines() if ln.startswith(f"| {label}"))
    return [c.strip() for c in line.strip("|").split("|")][label.count("|") + 1:]


def test_paired_differences_best_alpha_and_calibration_equal_hand_computations():
    df = _synthetic()
    blocks = result_blocks(df)
    t = normalise(df)
    # alpha sensitivity of HAICU: the paired difference vs alpha = 1 over the 7 pairs
    sel = t[(t["predictor.name"] == "haicu") & (t["predictor.calibration"] == "none")]
    wide = sel.pivot_table(index=["scenario.dir", "seed"], columns="planner.alpha", values="closed_loop_score")
    d = (wide[1 / 3] - wide[1.0]).to_numpy()
    cell = _row(_block(blocks, "alpha_haicu_short"), "Δ score vs α=1")[0]
    assert cell.startswith(f"{d.mean():+.3f} [")
    lo, hi = (float(x) for x in re.findall(r"[+-]\d\.\d{3}", cell)[1:])
    assert lo <= d.mean() <= hi and hi - lo < 0.05  # noise 0.01: a tight interval
    # the score row is mean ± sem (ddof 1) of the runs, TTC censored: median "> 3 s", share 0
    scores = sel[sel["planner.alpha"] == 1.0].closed_loop_score
    assert _row(_block(blocks, "alpha_haicu_short"), "Closed-loop score")[1] == f"{scores.mean():.2f} ± {scores.sem():.2f}"
    assert _row(_block(blocks, "alpha_haicu_short"), "TTC median")[1] == "> 3 s"
    assert _row(_block(blocks, "alpha_haicu_short"), "TTC < 3 s")[1] == "0.00 ± 0.00"
    # fallback share = fallback_steps / steps (a violation step under `fallback` is one of them)
    assert _row(_block(blocks, "alpha_haicu_short"), "Fallback steps")[1] == "0.05 ± 0.00"
    # best alpha: 1/3 on every bootstrap resample
    best, lo, hi, n = best_alpha_interval(sel)
    assert (best, lo, hi, n) == (pytest.approx(1 / 3), pytest.approx(1 / 3), pytest.approx(1 / 3), 7)
    assert _row(_block(blocks, "best_alpha"), "Short (3 s) | HAICU")[0] == "1/3 [1/3, 1/3]"
    # calibration: fitted - none at alpha 1, paired
    cal = t[t["planner.alpha"] == 1.0]
    w = cal[cal["predictor.name"] == "haicu"].pivot_table(index=["scenario.dir", "seed"],
                                                          columns="predictor.calibration", values="closed_loop_score")
    diff = (w["fitted"] - w["none"]).mean()
    assert _row(_block(blocks, "calibration"), "Short (3 s) | HAICU")[2].startswith(f"{diff:+.3f} [")
    # no number for a cell of one run: the single motorway scenario
    dens = _block(blocks, "density")
    assert _row(dens, "motorway high (score)") == ["n < 2", "n < 2"]
    assert _row(dens, "motorway high (runs)") == ["1", "1"]


def test_best_alpha_interval_spans_alphas_when_the_pairs_disagree():
    """Two pairs prefer alpha 1/3 by 0.3, two prefer 3 by 0.2: the mean picks 1/3, resamples
    pick either, so the interval is [1/3, 3]."""
    rows = []
    for k, best in enumerate((1 / 3, 1 / 3, 3.0, 3.0)):
        for a in (1 / 3, 1.0, 3.0):
            gain = (0.3 if best < 1 else 0.2) if a == best else 0.0
            rows.append({"scenario.dir": f"s{k}", "seed": 0, "planner.alpha": a, "status": "ok",
                         "closed_loop_score": 0.5 + gain})
    best, lo, hi, n = best_alpha_interval(pd.DataFrame(rows))
    assert best == pytest.approx(1 / 3) and lo == pytest.approx(1 / 3) and hi == 3.0 and n == 4


def test_update_doc_rewrites_only_the_marked_blocks_and_stale_blocks_sees_any_change():
    blocks = result_blocks(_synthetic())
    doc = "# Results\n\nProse stays.\n\n<!-- results:table3 -->\nold\n<!-- /results -->\n\nMore prose.\n"
    new = update_doc(doc, blocks)
    assert "Prose stays." in new and "More prose." in new and "\nold\n" not in new
    assert stale_blocks(new, blocks) == []
    assert "## More tables" in new  # blocks without a marker are appended, not dropped
    broken = new.replace(_row(_block(blocks, "table3"), "Closed-loop score")[0], "0.99 ± 0.01", 1)
    assert stale_blocks(broken, blocks) == ["table3"]


def test_report_doc_option_rejects_a_bad_ece_file(tmp_path, capsys):
    _synthetic().to_parquet(tmp_path / "results.parquet", index=False)
    doc = tmp_path / "results.md"
    doc.write_text("<!-- results:table3 -->\n<!-- /results -->\n")
    (tmp_path / "ece.json").write_text("[1, 2")
    code = main(["report", str(tmp_path), "--out", str(tmp_path / "r"), "--doc", str(doc), "--ece",
                 str(tmp_path / "ece.json")])
    assert code == EXIT_BAD_INPUT and "ece.json" in capsys.readouterr().err
    assert doc.read_text() == "<!-- results:table3 -->\n<!-- /results -->\n"
    assert main(["report", str(tmp_path), "--out", str(tmp_path / "r"), "--doc", str(doc)]) == 0
    assert "| Closed-loop score" in doc.read_text()


def test_docs_results_md_equals_a_fresh_aggregation_of_the_committed_parquet():
    """Every generated table of docs/results.md (the study's) from docs/results/results.parquet
    and docs/results/ece_alpha.json: rerun `make results-doc` after changing either."""
    df = pd.read_parquet(RESULTS / "results.parquet")
    ece = json.loads((RESULTS / "ece_alpha.json").read_text())
    blocks = result_blocks(df, ece)
    assert stale_blocks(DOC.read_text(), blocks) == []
