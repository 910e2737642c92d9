"""The statistics section of a sweep report (``experiments.statistics`` rendered as Markdown and
CSV): paired differences against alpha = 1 and against constant velocity, the variance
decomposition of the closed-loop score, TTC with its censoring explicit, density as
(urban | motorway) x level, and the runs per cell (failed ones counted, cells of n < 2 listed
apart, never shown as a mean).

Columns are the results table's short names (``predictor``, ``horizon``, ``alpha``, ``seed``)
plus ``scenario.dir``; a key the sweep did not vary is one constant value.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import pandas as pd

from sumo_uasmpc.experiments import statistics as st

__all__ = ["PAIRED_METRICS", "StatisticsSection", "markdown_to_html", "statistics_section", "write_tables"]

#: Metrics compared pairwise: (results column, label).
PAIRED_METRICS: tuple[tuple[str, str], ...] = (
    ("closed_loop_score", "closed-loop score"),
    ("ego_progress", "progress"),
    ("at_fault_collisions", "at-fault collisions"),
)
PAIRS = ("scenario.dir", "seed")
FACTORS = ("predictor", "horizon", "alpha")


@dataclass(frozen=True)
class StatisticsSection:
    """Markdown lines of the section and its tables as (file stem, DataFrame) for CSV."""

    markdown: tuple[str, ...]
    tables: tuple[tuple[str, pd.DataFrame], ...]


def _num(x: float, digits: int = 3) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def _value(v) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header), *("| " + " | ".join(r) + " |" for r in rows)]


def _paired(df: pd.DataFrame, factor: str, baseline, label: str) -> tuple[list[str], list[tuple[str, pd.DataFrame]]]:
    within = [c for c in (*FACTORS, "density") if c != factor and c in df.columns and df[c].nunique() > 1]
    lines, tables = [f"### Paired differences against {label}", ""], []
    rows = []
    for metric, name in PAIRED_METRICS:
        if metric not in df.columns:
            continue
        try:
            found = st.paired_differences(df, metric, factor, baseline, PAIRS, within)
        except ValueError as exc:  # runs that no key tells apart: no pairing to report
            return lines + [f"Not available: {exc}.", ""], []
        frame = st.as_frame(found)
        if frame.empty:
            continue
        tables.append((f"paired_{re.sub(r'[^a-z]', '_', factor)}_{metric}", frame))
        for d in found:
            cell = ", ".join(f"{k} {_value(v)}" for k, v in d.group)
            ci = "-" if d.n < 2 else f"[{_num(d.ci_low)}, {_num(d.ci_high)}]"
            rows.append([name, cell or "all", f"{factor} {_value(d.value)}", str(d.n), _num(d.mean), ci,
                         str(d.n_failed)])
    if not rows:
        return [], []
    lines += ["Mean over matched (scenario, seed) pairs of metric(value) − metric(baseline), with a 95 % "
              "percentile bootstrap interval over the pairs (2000 resamples); pairs with a failed run are "
              "dropped and counted.", ""]
    lines += _table(["metric", "cell", "value", "pairs", "mean difference", "95 % CI", "failed pairs"], rows)
    return lines + [""], tables


def _variance(df: pd.DataFrame) -> tuple[list[str], list[tuple[str, pd.DataFrame]]]:
    factors = [c for c in ("scenario.dir", *FACTORS, "seed") if c in df.columns and df[c].nunique() > 1]
    pair = ("scenario.dir", "predictor") if {"scenario.dir", "predictor"} <= set(factors) else None
    shares = st.variance_decomposition(df, "closed_loop_score", factors, pair)
    frame = st.as_frame(shares)
    rows = [[s.term.replace("scenario.dir", "scenario"), str(s.levels), str(s.n), _num(s.eta2)] for s in shares]
    lines = ["### Variance decomposition of the closed-loop score", "",
             "eta² = share of the score's variance (ok runs) explained by each factor's group means alone; "
             "the scenario x predictor row is the share explained by those cells' means.", ""]
    return lines + _table(["factor", "levels", "runs", "eta²"], rows) + [""], [("variance_score", frame)]


def _ttc(df: pd.DataFrame) -> tuple[list[str], list[tuple[str, pd.DataFrame]]]:
    by = [c for c in ("horizon", "predictor", "alpha") if c in df.columns]
    found = st.ttc_summary(df, by)
    rows = []
    for t in found:
        median = "> 3 s (none)" if t.median_censored else _num(t.median_s, 2)
        rows.append([", ".join(f"{k} {_value(v)}" for k, v in t.group), str(t.n), _num(t.share_within, 2), median,
                     str(t.n_finite), _num(t.mean_finite_s, 2), str(t.n_failed)])
    lines = ["### Time to collision", "",
             "Minimum TTC per episode over a 3 s projection; an episode with none projected is censored "
             "(the table's 10 s sentinel is never averaged). Share: episodes with a projected collision "
             "within 3 s; median over episodes (censored ones count as > 3 s); mean over the finite "
             "values only, with their count.", ""]
    lines += _table(["cell", "episodes", "share ≤ 3 s", "median [s]", "finite", "mean of finite [s]", "failed"], rows)
    return lines + [""], [("ttc", st.as_frame(found))]


def _density(df: pd.DataFrame) -> tuple[list[str], list[tuple[str, pd.DataFrame]]]:
    d = st.add_density_columns(df)
    by = ["density.family", "density.level"] + [c for c in ("horizon", "predictor") if c in d.columns]
    ok = d[d["status"] == "ok"]
    agg = (ok.groupby(by, dropna=False)["closed_loop_score"].agg(["mean", "sem", "count"])
           .rename(columns={"count": "n"}).reset_index())
    cells = st.suppress_small_cells(agg, "n")
    rows = [[*(str(r[c]) for c in by), _num(r["mean"]), _num(r["sem"]), str(int(r["n"]))]
            for _, r in cells.kept.iterrows()]
    lines = ["### Closed-loop score by density", "",
             "Density as (urban | motorway) x (low | medium | high): 200 veh/h/lane in town and on a motorway "
             "are different traffic. Mean ± standard error over ok runs.", ""]
    lines += _table([*(c.replace("density.", "") for c in by), "score", "s.e.", "n"], rows)
    if len(cells.suppressed):
        lines += ["", f"Cells with fewer than {cells.min_n} runs, not shown as means: "
                  + "; ".join(", ".join(str(r[c]) for c in by) + f" (n = {int(r['n'])})"
                              for _, r in cells.suppressed.iterrows())]
    return lines + [""], [("density_score", agg)]


def _counts(df: pd.DataFrame) -> tuple[list[str], list[tuple[str, pd.DataFrame]]]:
    by = [c for c in FACTORS if c in df.columns and df[c].nunique() > 1]
    counts = st.cell_counts(df, by)
    rows = [[", ".join(f"{k} {_value(v)}" for k, v in c.group) or "all", str(c.n_ok), str(c.n_failed)] for c in counts]
    lines = ["### Runs per cell", ""] + _table(["cell", "ok", "failed"], rows)
    failed = st.failed_runs(df)
    if failed:
        lines += ["", "Failed runs (counted, not dropped silently): "
                  + "; ".join(f"{', '.join(f'{k} {_value(v)}' for k, v in f.group)}: {f.n_failed} of {f.n_runs}"
                              for f in failed)]
    return lines + [""], [("cells", st.as_frame(counts))]


def statistics_section(df: pd.DataFrame) -> StatisticsSection:
    """The section for results table ``df`` (all runs, failed ones included)."""
    parts: list[Callable[[], tuple[list[str], list]]] = [lambda: _counts(df)]
    if "alpha" in df.columns and (df["alpha"] == 1.0).any() and df["alpha"].nunique() > 1:
        parts.append(lambda: _paired(df, "alpha", 1.0, "alpha = 1"))
    if "predictor" in df.columns and (df["predictor"] == "constant_velocity").any() and df["predictor"].nunique() > 1:
        parts.append(lambda: _paired(df, "predictor", "constant_velocity", "constant velocity"))
    if "closed_loop_score" in df.columns:
        parts += [lambda: _variance(df), lambda: _density(df)]
    if "min_ttc_s" in df.columns:
        parts.append(lambda: _ttc(df))
    md, tables = ["## Statistics", ""], []
    for part in parts:
        lines, tabs = part()
        md += lines
        tables += tabs
    return StatisticsSection(tuple(md), tuple(tables))


def write_tables(section: StatisticsSection, folder: Path, write: Callable[[Path, pd.DataFrame], None]) -> list[Path]:
    """Write each table of ``section`` as ``folder/stats_<stem>.csv`` with ``write``."""
    paths = []
    for stem, frame in section.tables:
        path = folder / f"stats_{stem}.csv"
        write(path, frame)
        paths.append(path)
    return paths


def markdown_to_html(lines: Sequence[str]) -> str:
    """The section's Markdown (headings, paragraphs, pipe tables) as HTML."""
    import html

    out, table = [], []

    def flush() -> None:
        if table:
            rows = [[c.strip() for c in r.strip().strip("|").split("|")] for r in table if not set(r) <= set("|-")]
            head, body = rows[0], rows[1:]
            out.append("<table><tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in head) + "</tr>"
                       + "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in body)
                       + "</table>")
            table.clear()

    for line in lines:
        if line.startswith("|"):
            table.append(line)
            continue
        flush()
        if line.startswith("### "):
            out.append(f"<h3>{html.escape(line[4:])}</h3>")
        elif line.startswith("## "):
            out.append(f"<h2>{html.escape(line[3:])}</h2>")
        elif line.strip():
            out.append(f"<p>{html.escape(line)}</p>")
    flush()
    return "\n".join(out)
