"""The study's result tables for ``docs/results.md``, generated from its ``results.parquet``.

``docs/results.md`` is prose written by hand around generated blocks::

    <!-- results:table3 -->
    ...the table, written by :func:`update_doc`...
    <!-- /results -->

:func:`result_blocks` turns a results table (one row per run, as ``sumo-uasmpc sweep``
writes it) and, optionally, the predictors' ECE as a function of alpha (``sumo-uasmpc
evaluate --alphas``: ``{"<horizon>": {"<predictor>": {"<alpha>": ece}}}``) into the blocks;
:func:`update_doc` rewrites them in place (``sumo-uasmpc report DIR --doc FILE``) and
:func:`stale_blocks` says which blocks of a doc differ from a fresh aggregation (the test that
keeps the doc and the committed parquet in step). Every number is a plain aggregation:

* a cell ``m ± se`` is the mean over the ok runs of the cell and pandas' ``sem`` (ddof 1);
* ``Δ [lo, hi]`` is a paired difference over matched (scenario, seed) pairs with its 95 %
  percentile bootstrap interval (``statistics.paired_differences``);
* TTC: the share of episodes with a collision projected within 3 s, and the median minimum
  TTC with "> 3 s" where at least half the episodes projected none (``statistics.ttc_summary``);
* cells of fewer than 2 runs are shown as ``n < 2``, never as a number.

The paper's numbers (its Tables III-V: nuPlan, mean ± standard error) are constants below,
copied from the paper; its TTC row is a mean of minimum TTCs, which ours cannot be (censored).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any, Mapping, Optional, Sequence

import numpy as np
import pandas as pd

from sumo_uasmpc.experiments.report import format_alpha, with_ttc_share
from sumo_uasmpc.experiments.statistics import (
    add_density_columns,
    paired_differences,
    ttc_summary,
    variance_decomposition,
)

__all__ = ["ResultBlock", "normalise", "result_blocks", "stale_blocks", "update_doc", "PAPER_TABLE_III",
           "PAPER_SENSITIVITY"]

PRED, HOR, ALPHA, CAL = "predictor.name", "planner.horizon", "planner.alpha", "predictor.calibration"
PAIRS = ("scenario.dir", "seed")
PREDICTORS = ("trajectron", "haicu", "constant_velocity")
NAMES = {"trajectron": "T++", "haicu": "HAICU", "constant_velocity": "Const."}
HORIZONS = {"short": "Short (3 s)", "long": "Long (8 s)"}
BLOCK = re.compile(r"<!-- results:(?P<slug>[a-z0-9_]+) -->\n(?P<body>.*?)<!-- /results -->", re.S)

#: The paper's Table III (nuPlan closed loop, reactive agents): (horizon, predictor) ->
#: {row: (mean, standard error)}; TTC [s] is its mean minimum TTC.
PAPER_TABLE_III: dict[tuple[str, str], dict[str, tuple[float, float]]] = {
    ("short", "trajectron"): {"progress": (0.85, 0.09), "jerk": (0.16, 0.06), "ttc": (0.89, 0.63), "score": (0.64, 0.04)},
    ("short", "haicu"): {"progress": (0.73, 0.08), "jerk": (0.15, 0.03), "ttc": (1.44, 0.57), "score": (0.72, 0.05)},
    ("short", "constant_velocity"): {"progress": (0.78, 0.08), "jerk": (0.15, 0.05), "ttc": (0.71, 0.36),
                                     "score": (0.70, 0.04)},
    ("long", "trajectron"): {"progress": (0.43, 0.11), "jerk": (0.48, 0.15), "ttc": (1.19, 0.40), "score": (0.55, 0.06)},
    ("long", "haicu"): {"progress": (0.68, 0.08), "jerk": (0.18, 0.04), "ttc": (2.52, 0.65), "score": (0.79, 0.04)},
    ("long", "constant_velocity"): {"progress": (0.77, 0.07), "jerk": (0.17, 0.03), "ttc": (1.69, 0.75),
                                    "score": (0.72, 0.04)},
}
PAPER_ALPHAS = (0.25, 1 / 3, 0.5, 1.0, 2.0, 3.0, 4.0, 5.0)
#: The paper's Tables IV (HAICU) and V (T++): predictor -> row -> one (mean, se) per PAPER_ALPHAS.
PAPER_SENSITIVITY: dict[str, dict[str, tuple[tuple[float, float], ...]]] = {
    "haicu": {
        "progress": ((0.70, 0.10), (0.68, 0.08), (0.62, 0.09), (0.60, 0.09), (0.61, 0.11), (0.57, 0.11),
                     (0.60, 0.11), (0.58, 0.11)),
        "jerk": ((0.17, 0.04), (0.18, 0.04), (0.20, 0.05), (0.28, 0.05), (0.26, 0.08), (0.26, 0.06), (0.20, 0.04),
                 (0.18, 0.04)),
        "ttc": ((2.27, 0.68), (2.35, 0.68), (2.27, 0.86), (3.19, 0.84), (1.83, 0.72), (1.83, 0.72), (2.37, 0.78),
                (2.04, 0.69)),
        "score": ((0.76, 0.04), (0.77, 0.04), (0.71, 0.04), (0.73, 0.03), (0.71, 0.05), (0.64, 0.05), (0.66, 0.05),
                  (0.64, 0.04)),
    },
    "trajectron": {
        "progress": ((0.51, 0.13), (0.41, 0.11), (0.46, 0.11), (0.47, 0.11), (0.49, 0.12), (0.44, 0.11),
                     (0.47, 0.13), (0.49, 0.12)),
        "jerk": ((0.24, 0.06), (0.24, 0.11), (0.25, 0.04), (0.24, 0.05), (0.17, 0.05), (0.40, 0.20), (0.24, 0.04),
                 (0.22, 0.05)),
        "ttc": ((1.33, 0.58), (2.18, 0.85), (2.05, 0.83), (1.29, 0.51), (1.54, 0.88), (1.27, 0.71), (1.41, 0.95),
                (1.33, 0.82)),
        "score": ((0.58, 0.06), (0.58, 0.05), (0.58, 0.06), (0.56, 0.06), (0.52, 0.05), (0.51, 0.06), (0.43, 0.05),
                  (0.47, 0.04)),
    },
}


@dataclass(frozen=True)
class ResultBlock:
    """One generated block of the doc: its ``slug`` (the marker's name) and Markdown ``text``."""

    slug: str
    text: str


# -- the results table ---------------------------------------------------------------------------
def normalise(df: pd.DataFrame) -> pd.DataFrame:
    """The results table with the study's factor columns present under one name each
    (``predictor.name``, ``planner.horizon``, ``planner.alpha``, ``predictor.calibration``
    'none' when not swept, ``seed`` 0 when not swept) and derived columns: ``ttc_under_3s``
    (1 / 0, NaN without a TTC), ``fallback_share`` (steps driven by the fallback / steps),
    ``at_fault`` (1 if any at-fault collision), ``off_road`` (1 if not drivable-compliant)."""
    t = df.copy()
    for name, alt in ((PRED, "predictor"), (HOR, "horizon"), (ALPHA, "alpha")):
        if name not in t.columns:
            if alt not in t.columns:
                raise ValueError(f"results table: no column {name} (or {alt})")
            t[name] = t[alt]
    if CAL not in t.columns:
        t[CAL] = "none"
    t[CAL] = t[CAL].fillna("none")
    if "seed" not in t.columns:
        t["seed"] = 0
    if "scenario.dir" not in t.columns:
        t["scenario.dir"] = t["scenario"] if "scenario" in t.columns else "default"
    t[ALPHA] = t[ALPHA].astype(float)
    t = with_ttc_share(t)
    steps = pd.to_numeric(t.get("steps"), errors="coerce")
    # fallback_steps alone: with `infeasible: fallback` every infeasible ('violation') step is
    # also a fallback step, so adding violation_steps would count it twice
    fb = pd.to_numeric(t.get("fallback_steps"), errors="coerce")
    t["fallback_share"] = (fb / steps).where(steps > 0)
    t["at_fault"] = (pd.to_numeric(t.get("at_fault_collisions"), errors="coerce") > 0).astype(float)
    t["off_road"] = (pd.to_numeric(t.get("drivable_area_compliance"), errors="coerce") == 0).astype(float)
    return add_density_columns(t)


# -- formatting ----------------------------------------------------------------------------------
def _ms(values: pd.Series, digits: int = 2) -> str:
    v = pd.to_numeric(values, errors="coerce").dropna()
    if len(v) < 2:
        return "n < 2"
    return f"{v.mean():.{digits}f} ± {v.sem():.{digits}f}"


def _paper(cell: Optional[tuple[float, float]]) -> str:
    return "-" if cell is None else f"{cell[0]:.2f} ± {cell[1]:.2f}"


def _diff(d) -> str:
    if d.n < 2:
        return "n < 2"
    return f"{d.mean:+.3f} [{d.ci_low:+.3f}, {d.ci_high:+.3f}]"


def _ttc_median(rows: pd.DataFrame) -> str:
    s = ttc_summary(rows.assign(**{"_all": 0}), by=("_all",))
    if not s or s[0].n < 2:
        return "n < 2"
    return "> 3 s" if s[0].median_censored else f"{s[0].median_s:.1f} s"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out) + "\n"


def _cells(ok: pd.DataFrame, where: Mapping[str, Any]) -> pd.DataFrame:
    mask = np.ones(len(ok), dtype=bool)
    for k, v in where.items():
        mask &= (ok[k] == v).to_numpy() if not isinstance(v, float) else np.isclose(ok[k].to_numpy(float), v)
    return ok[mask]


ROWS = (("Ego progress [↑]", "ego_progress"), ("Jerk [m/s³, ↓]", "mean_abs_jerk"),
        ("TTC < 3 s [share, ↓]", "ttc_under_3s"), ("Closed-loop score [↑]", "closed_loop_score"))
EXTRA_ROWS = (("At-fault collision [share, ↓]", "at_fault"), ("Off road [share, ↓]", "off_road"),
              ("Fallback steps [share of steps]", "fallback_share"))


# -- blocks --------------------------------------------------------------------------------------
def _design(t: pd.DataFrame) -> ResultBlock:
    ok = t[t.status == "ok"]
    n_pairs = t.groupby(list(PAIRS)).ngroups
    lines = [f"{len(t)} runs ({len(ok)} ok, {len(t) - len(ok)} failed) on {n_pairs} (scenario, seed) pairs: "
             f"{t['scenario.dir'].nunique()} scenarios x seeds {sorted(int(s) for s in t.seed.unique())}; "
             f"predictors {', '.join(NAMES.get(p, p) for p in PREDICTORS if p in set(t[PRED]))}; "
             f"horizons {', '.join(h for h in HORIZONS if h in set(t[HOR]))}; alpha "
             f"{', '.join(format_alpha(a) for a in sorted(t[ALPHA].unique()))}; calibration "
             f"{', '.join(sorted(t[CAL].unique()))}."]
    if "run_time_s" in t.columns:
        rt = pd.to_numeric(t.run_time_s, errors="coerce")
        per = t.assign(_rt=rt).groupby(PRED)["_rt"].mean()
        lines.append("Mean wall time per run: " + ", ".join(f"{NAMES.get(p, p)} {per[p]:.0f} s" for p in PREDICTORS
                                                            if p in per.index) + f"; {rt.sum() / 3600:.2f} h in total "
                     "(worker time; the wall time of the sweep is in the text).")
    return ResultBlock("design", " ".join(lines) + "\n")


def _table3(ok: pd.DataFrame) -> ResultBlock:
    base = ok[(ok[ALPHA] == 1.0) & (ok[CAL] == "none")]
    cols = [(h, p) for h in HORIZONS for p in PREDICTORS if len(_cells(base, {HOR: h, PRED: p}))]
    header = ["Metric"] + [f"{HORIZONS[h]}: {NAMES[p]}" for h, p in cols]
    rows = []
    for label, col in ROWS[:3]:
        rows.append([label] + [_ms(_cells(base, {HOR: h, PRED: p})[col]) for h, p in cols])
    rows.append(["TTC median [↑]"] + [_ttc_median(_cells(base, {HOR: h, PRED: p})) for h, p in cols])
    rows.append([ROWS[3][0]] + [_ms(_cells(base, {HOR: h, PRED: p})[ROWS[3][1]]) for h, p in cols])
    for label, col in EXTRA_ROWS:
        rows.append([label] + [_ms(_cells(base, {HOR: h, PRED: p})[col]) for h, p in cols])
    rows.append(["runs"] + [str(len(_cells(base, {HOR: h, PRED: p}))) for h, p in cols])
    paper = [["Paper: " + lab] + [_paper(PAPER_TABLE_III.get((h, p), {}).get(key)) for h, p in cols]
             for lab, key in (("ego progress", "progress"), ("jerk [m/s³]", "jerk"), ("TTC [s] (mean)", "ttc"),
                              ("closed-loop score", "score"))]
    return ResultBlock("table3", _table(header, rows) + "\n" + _table(["nuPlan (paper, Table III)"] + header[1:], paper))


def _sensitivity(ok: pd.DataFrame, t: pd.DataFrame, predictor: str, horizon: str) -> Optional[ResultBlock]:
    sel = ok[(ok[PRED] == predictor) & (ok[HOR] == horizon) & (ok[CAL] == "none")]
    if sel[ALPHA].nunique() < 2:  # one alpha: nothing to compare (Table III has it)
        return None
    alphas = sorted(sel[ALPHA].unique())
    header = ["Metric"] + [f"α={format_alpha(a)}" for a in alphas]
    rows = [[label] + [_ms(_cells(sel, {ALPHA: a})[col]) for a in alphas] for label, col in ROWS + EXTRA_ROWS]
    rows.insert(3, ["TTC median [↑]"] + [_ttc_median(_cells(sel, {ALPHA: a})) for a in alphas])
    every = t[(t[PRED] == predictor) & (t[HOR] == horizon) & (t[CAL] == "none")]
    diffs = {d.value: d for d in paired_differences(every, "closed_loop_score", ALPHA, 1.0, pair_keys=PAIRS,
                                                     within=[])} if 1.0 in alphas else {}
    rows.append(["Δ score vs α=1 [95 % CI]"] + ["0 (baseline)" if a == 1.0 else
                                                   (_diff(diffs[a]) if a in diffs else "-") for a in alphas])
    rows.append(["runs"] + [str(len(_cells(sel, {ALPHA: a}))) for a in alphas])
    text = _table(header, rows)
    if predictor in PAPER_SENSITIVITY:
        paper = PAPER_SENSITIVITY[predictor]
        idx = [next((i for i, pa in enumerate(PAPER_ALPHAS) if abs(pa - a) < 1e-9), None) for a in alphas]
        prow = [["Paper: " + lab] + [_paper(paper[key][i]) if i is not None else "-" for i in idx]
                for lab, key in (("progress", "progress"), ("jerk [m/s³]", "jerk"), ("TTC [s] (mean)", "ttc"),
                                 ("CL score", "score"))]
        table_no = "IV" if predictor == "haicu" else "V"
        text += "\n" + _table([f"nuPlan (paper, Table {table_no})"] + header[1:], prow)
    return ResultBlock(f"alpha_{predictor}_{horizon}", text)


def _density(ok: pd.DataFrame) -> ResultBlock:
    base = ok[(ok[ALPHA] == 1.0) & (ok[CAL] == "none")]
    classes = [(f, lv) for f in ("urban", "motorway") for lv in ("low", "medium", "high", "custom")
               if ((base["density.family"] == f) & (base["density.level"] == lv)).any()]
    cols = [(h, p) for h in HORIZONS for p in PREDICTORS if len(_cells(base, {HOR: h, PRED: p}))]
    header = ["Density"] + [f"{HORIZONS[h]}: {NAMES[p]}" for h, p in cols]
    rows = []
    for f, lv in classes:
        sub = base[(base["density.family"] == f) & (base["density.level"] == lv)]
        rows.append([f"{f} {lv} (score)"] + [_ms(_cells(sub, {HOR: h, PRED: p}).closed_loop_score) for h, p in cols])
        rows.append([f"{f} {lv} (runs)"] + [str(len(_cells(sub, {HOR: h, PRED: p}))) for h, p in cols])
    return ResultBlock("density", _table(header, rows))


def _calibration(ok: pd.DataFrame, t: pd.DataFrame) -> Optional[ResultBlock]:
    if "fitted" not in set(t[CAL]):
        return None
    at1 = t[t[ALPHA] == 1.0]
    diffs = {(dict(d.group)[HOR], dict(d.group)[PRED]): d
             for d in paired_differences(at1, "closed_loop_score", CAL, "none", pair_keys=PAIRS, within=[HOR, PRED])}
    header = ["Horizon", "Predictor", "score, none", "score, fitted", "Δ fitted − none [95 % CI]",
              "TTC < 3 s none / fitted", "fallback share none / fitted", "pairs"]
    rows = []
    for h in HORIZONS:
        for p in PREDICTORS:
            if (h, p) not in diffs:
                continue
            a = _cells(ok, {HOR: h, PRED: p, ALPHA: 1.0, CAL: "none"})
            b = _cells(ok, {HOR: h, PRED: p, ALPHA: 1.0, CAL: "fitted"})
            d = diffs[(h, p)]
            rows.append([HORIZONS[h], NAMES[p], _ms(a.closed_loop_score), _ms(b.closed_loop_score), _diff(d),
                         f"{_ms(a.ttc_under_3s)} / {_ms(b.ttc_under_3s)}",
                         f"{_ms(a.fallback_share)} / {_ms(b.fallback_share)}", str(d.n)])
    return ResultBlock("calibration", _table(header, rows))


def best_alpha_interval(t: pd.DataFrame, n_boot: int = 2000, seed: int = 0) -> tuple[float, float, float, int]:
    """The alpha with the highest mean score over the (scenario, seed) pairs that have an ok run
    at every alpha of ``t`` (one predictor, horizon, calibration), and the 2.5 / 97.5 %
    percentiles of that argmax over ``n_boot`` bootstrap resamples of the pairs (numpy's
    ``default_rng(seed)``, pairs sorted); returns (best, low, high, pairs)."""
    ok = t[t.status == "ok"]
    wide = ok.pivot_table(index=list(PAIRS), columns=ALPHA, values="closed_loop_score", aggfunc="first")
    wide = wide.dropna().sort_index()
    alphas = np.array(sorted(wide.columns), dtype=float)
    if len(wide) < 2 or len(alphas) < 2:
        return float("nan"), float("nan"), float("nan"), int(len(wide))
    y = wide[alphas].to_numpy(float)  # (pairs, alphas)
    best = float(alphas[int(np.argmax(y.mean(axis=0)))])
    idx = np.random.default_rng(seed).integers(0, len(y), size=(n_boot, len(y)))
    picks = alphas[np.argmax(y[idx].mean(axis=1), axis=1)]
    lo, hi = np.quantile(picks, [0.025, 0.975], method="inverted_cdf")
    return best, float(lo), float(hi), int(len(y))


def _best_alpha(t: pd.DataFrame, ece: Optional[Mapping[str, Any]]) -> ResultBlock:
    header = ["Horizon", "Predictor", "best-score α [95 % CI]", "pairs", "lowest-ECE α of the swept grid (test split)",
              "ECE at α=1 / at its best α", "same α?"]
    rows = []
    for h in HORIZONS:
        for p in PREDICTORS:
            sel = t[(t[PRED] == p) & (t[HOR] == h) & (t[CAL] == "none")]
            if sel[ALPHA].nunique() < 2:
                continue
            best, lo, hi, n = best_alpha_interval(sel)
            curve = {float(a): float(v) for a, v in ((ece or {}).get(h, {}).get(p, {}) or {}).items()}
            grid = sorted(sel[ALPHA].unique())
            on_grid = {a: v for a, v in curve.items() if any(abs(a - g) < 1e-9 for g in grid)}
            if on_grid:
                a_ece = min(on_grid, key=on_grid.get)
                e1 = next((v for a, v in on_grid.items() if abs(a - 1.0) < 1e-9), math.nan)
                ece_txt, e_txt = format_alpha(a_ece), f"{e1:.3f} / {on_grid[a_ece]:.3f}"
                inside = (not math.isnan(lo)) and lo - 1e-9 <= a_ece <= hi + 1e-9
                same = "yes" if abs(a_ece - best) < 1e-9 else ("within the CI" if inside else "no")
            else:
                ece_txt, e_txt, same = "-", "-", "-"
            ci = "n < 2" if math.isnan(best) else f"{format_alpha(best)} [{format_alpha(lo)}, {format_alpha(hi)}]"
            rows.append([HORIZONS[h], NAMES[p], ci, str(n), ece_txt, e_txt, same])
    return ResultBlock("best_alpha", _table(header, rows))


def _variance(t: pd.DataFrame) -> ResultBlock:
    main = t[t[CAL] == "none"]
    shares = variance_decomposition(main, factors=("scenario.dir", PRED, HOR, ALPHA, "seed"))
    names = {"scenario.dir": "scenario", PRED: "predictor", HOR: "horizon", ALPHA: "alpha", "seed": "seed",
             f"scenario.dir x {PRED}": "scenario x predictor"}
    rows = [[names.get(s.term, s.term), str(s.levels), f"{s.eta2:.3f}"] for s in shares]
    return ResultBlock("variance", _table(["Factor", "levels", "η² of the closed-loop score"], rows))


def result_blocks(df: pd.DataFrame, ece: Optional[Mapping[str, Any]] = None) -> list[ResultBlock]:
    """Every generated block of ``docs/results.md`` from a sweep's results table (see the module
    docstring); ``ece`` is the ECE-by-alpha record or None."""
    t = normalise(df)
    ok = t[t.status == "ok"]
    blocks = [_design(t), _table3(ok)]
    for p in PREDICTORS:
        for h in HORIZONS:
            b = _sensitivity(ok, t, p, h)
            if b is not None:
                blocks.append(b)
    blocks.append(_density(ok))
    cal = _calibration(ok, t)
    if cal is not None:
        blocks.append(cal)
    blocks += [_best_alpha(t, ece), _variance(t)]
    return blocks


# -- the doc ---------------------------------------------------------------------------------------
def stale_blocks(doc: str, blocks: Sequence[ResultBlock]) -> list[str]:
    """Slugs whose block in ``doc`` differs from ``blocks`` (or is missing from the doc), and
    slugs the doc has that ``blocks`` lacks."""
    have = {m["slug"]: m["body"] for m in BLOCK.finditer(doc)}
    want = {b.slug: b.text for b in blocks}
    return sorted({s for s in want if have.get(s) != want[s]} | (set(have) - set(want)))


def update_doc(doc: str, blocks: Sequence[ResultBlock]) -> str:
    """``doc`` with each marked block replaced by the fresh one; blocks the doc has no marker for
    are appended under a heading (so that nothing generated is silently dropped)."""
    want = {b.slug: b.text for b in blocks}
    seen: set[str] = set()

    def repl(m: re.Match) -> str:
        seen.add(m["slug"])
        body = want.get(m["slug"], "(no data for this block in the results table)\n")
        return f"<!-- results:{m['slug']} -->\n{body}<!-- /results -->"

    out = BLOCK.sub(repl, doc)
    extra = [b for b in blocks if b.slug not in seen]
    if extra:
        out = out.rstrip("\n") + "\n\n## More tables\n"
        for b in extra:
            out += f"\n<!-- results:{b.slug} -->\n{b.text}<!-- /results -->\n"
    return out
