"""Paper-style report of a sweep: Markdown + HTML tables and PNG plots from ``results.parquet``.

Every number is ``mean ± standard error`` over the runs with ``status == 'ok'`` of a group,
exactly what plain pandas gives::

    df = pd.read_parquet("DIR/results.parquet")
    ok = df[df.status == "ok"].assign(ttc_under_3s=lambda d: (d.min_ttc_s < 3).astype(float))
    ok.groupby(["horizon", "predictor"])[["ego_progress", "mean_abs_jerk", "ttc_under_3s",
                                          "closed_loop_score"]].agg(["mean", "sem", "count"])

(``sem`` is pandas' standard error, ddof = 1; a group of one run has none, shown as '-').

Contents:

* Closed-loop table (the paper's Table III shape): rows progress, jerk, TTC (as the share of
  episodes with a collision projected within 3 s: minimum TTCs are censored), closed-loop score;
  columns predictor within horizon; the best value of each row within a horizon in bold.
* Sensitivity tables (Tables IV and V shape): per predictor (and horizon, when the sweep has
  several), columns alpha; again per density class when the sweep has several: (urban |
  motorway) x (low | medium | high) from the scenario folder names (``density_classes``).
* Density tables: per predictor (and horizon), columns density class.
* Statistics (``report_statistics``): runs per cell, paired differences against alpha = 1 and
  against constant velocity with bootstrap intervals, eta^2 of the score per factor, the score
  by density family and level, TTC with its censoring explicit.
* Plots: each metric against alpha per predictor with error bars, one panel per density (rows:
  horizons); the progress-safety trade-off (progress against the TTC share, one point per predictor,
  horizon and alpha).

Each table is also written as CSV (long format: group keys, metric, mean, sem, n) under
``tables/``, which the tests compare with a direct pandas aggregation.
"""

from __future__ import annotations

import html
import logging
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import pandas as pd

from sumo_uasmpc.experiments.report_statistics import markdown_to_html, statistics_section, write_tables
from sumo_uasmpc.experiments.statistics import LEVELS, TTC_WITHIN_S, family_density
from sumo_uasmpc.files import atomic_write

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Metric:
    """A reported metric: results column, display name, unit, and whether higher is better."""

    column: str
    name: str
    higher_is_better: bool

    @property
    def label(self) -> str:
        return f"{self.name} [{'↑' if self.higher_is_better else '↓'}]"


#: Derived column: 1 if the episode's minimum TTC is below ``TTC_WITHIN_S`` (a collision was
#: projected within 3 s at some step), else 0. The paper's TTC row averages minimum TTCs; ours
#: are censored at the 10 s sentinel ("none within 3 s"), so a mean over them is not a time.
#: The share is a mean of an indicator (its standard error is exact); the censored medians are
#: in the Statistics section (``statistics.ttc_summary``).
TTC_SHARE = "ttc_under_3s"

#: The paper's closed-loop rows, with TTC as the share of episodes with a projected collision.
METRICS: tuple[Metric, ...] = (
    Metric("ego_progress", "Ego progress", True),
    Metric("mean_abs_jerk", "Jerk [m/s^3]", False),
    Metric(TTC_SHARE, "TTC < 3 s [share of episodes]", False),
    Metric("closed_loop_score", "Closed-loop score", True),
)
#: Display names and the paper's column order of the predictors.
PREDICTOR_NAMES = {"trajectron": "T++", "haicu": "HAICU", "constant_velocity": "Const."}
#: Swept predictor settings that make a run's predictor another one in the tables: column ->
#: (the value that adds nothing, the label suffix of any other value). Pooling calibrated with
#: uncalibrated runs (or two mode rules) into one mean would mix two predictors.
PREDICTOR_VARIANTS: dict[str, tuple[str, str]] = {"predictor.calibration": ("none", "+{}"),
                                                  "predictor.mode_rule": ("default", "[{}]")}


def with_predictor_variants(ok: pd.DataFrame) -> pd.DataFrame:
    """``ok`` with its ``predictor`` label extended by each ``PREDICTOR_VARIANTS`` column that
    takes more than one value among the rows ('haicu' and 'haicu+fitted'); unchanged otherwise
    (a missing value counts as the plain one)."""
    label = ok["predictor"].astype(str)
    changed = False
    for col, (plain, fmt) in PREDICTOR_VARIANTS.items():
        if col not in ok.columns:
            continue
        values = ok[col].astype(object).where(ok[col].notna(), plain).astype(str)
        if values.nunique() > 1:
            label = label + values.map(lambda v, plain=plain, fmt=fmt: "" if v == plain else fmt.format(v))
            changed = True
    return ok.assign(predictor=label) if changed else ok


def _predictor_base(label) -> str:
    """The registered predictor name of a label ('haicu+fitted' -> 'haicu')."""
    return re.split(r"[+\[]", str(label), maxsplit=1)[0]


def predictor_name(label: str) -> str:
    """Display name of a predictor label: 'haicu+fitted' -> 'HAICU (fitted)',
    'trajectron[max=3]' -> 'T++ [max=3]'."""
    base = _predictor_base(label)
    suffix = re.sub(r"\+([^+\[]+)", r" (\1)", str(label)[len(base):]).replace("[", " [")
    return PREDICTOR_NAMES.get(base, base) + suffix
HORIZON_NAMES = {"short": "Short horizon (3 s)", "long": "Long horizon (8 s)"}
DECIMALS = 3


class ReportError(ValueError):
    """The folder holds no usable results; ``str()`` is one line."""


@dataclass(frozen=True)
class Table:
    """One report table: ``title``, the group keys fixed for it (``fixed``), the column key
    ``by`` and its values in order, and the long-format numbers ``data`` (columns: by, metric,
    mean, sem, n). ``groups`` optionally splits columns into super-columns (Table III)."""

    title: str
    slug: str
    by: tuple[str, ...]
    columns: tuple[tuple, ...]
    data: pd.DataFrame
    group_of: Optional[str] = None


@dataclass(frozen=True)
class ReportPaths:
    """Files written by ``write_report``."""

    markdown: Path
    html: Path
    figures: tuple[Path, ...]
    tables: tuple[Path, ...]


def density_classes(ok: pd.DataFrame) -> pd.Series:
    """Each run's density as a class label: '<urban|motorway> <low|medium|high>' from its
    scenario folder name (``statistics.family_density``: 200 veh/h/lane in town and on a
    motorway are different traffic), else its numeric density 'N veh/h/lane', else 'n/a'."""
    def label(row) -> str:
        family, level = family_density(row.get("scenario.dir"))
        if level != "custom":
            return f"{family} {level}"
        d = row.get("density")
        return "n/a" if d is None or (isinstance(d, float) and math.isnan(d)) else f"{float(d):g} veh/h/lane"
    return pd.Series([label(r) for _, r in ok.iterrows()], index=ok.index, dtype=object)


_DENSITY_RANK = {f"{f} {lv}": i for i, (f, lv) in enumerate((f, lv) for f in ("urban", "motorway") for lv in LEVELS)}


def _order(values: Sequence, key: str) -> list:
    vals = list(dict.fromkeys(values))
    if key == "density":
        return sorted(vals, key=lambda v: (_DENSITY_RANK.get(v, len(_DENSITY_RANK)), str(v)))
    if key == "predictor":
        rank = {k: i for i, k in enumerate(PREDICTOR_NAMES)}
        return sorted(vals, key=lambda v: (rank.get(_predictor_base(v), len(rank)), _predictor_base(v),
                                           str(v) != _predictor_base(v), str(v)))
    if key == "horizon":
        return sorted(vals, key=lambda v: ({"short": 0, "long": 1}.get(v, 2), str(v)))
    try:
        return sorted(vals, key=float)
    except (TypeError, ValueError):
        return sorted(vals, key=str)


def with_ttc_share(df: pd.DataFrame) -> pd.DataFrame:
    """``df`` with the ``TTC_SHARE`` column (NaN where ``min_ttc_s`` is missing)."""
    if "min_ttc_s" not in df.columns:
        return df.assign(**{TTC_SHARE: np.nan})
    ttc = pd.to_numeric(df["min_ttc_s"], errors="coerce")
    return df.assign(**{TTC_SHARE: (ttc < TTC_WITHIN_S).astype(float).where(ttc.notna())})


def aggregate(ok: pd.DataFrame, by: Sequence[str]) -> pd.DataFrame:
    """Long format ``by..., metric, mean, sem, n`` over the metric columns (ok runs only;
    ``TTC_SHARE`` is derived here when absent)."""
    if TTC_SHARE not in ok.columns:
        ok = with_ttc_share(ok)
    cols = [m.column for m in METRICS if m.column in ok.columns]
    grouped = ok.groupby(list(by), dropna=False)[cols].agg(["mean", "sem", "count"])
    rows = []
    for key, row in grouped.iterrows():
        key = key if isinstance(key, tuple) else (key,)
        for c in cols:
            rows.append((*key, c, float(row[(c, "mean")]), float(row[(c, "sem")]), int(row[(c, "count")])))
    return pd.DataFrame(rows, columns=[*by, "metric", "mean", "sem", "n"])


def format_alpha(a: float) -> str:
    """Alpha as the paper writes it: '1/3', '1/4', else '%g' ('1', '3')."""
    for den in (2, 3, 4, 5, 8):
        if abs(a * den - round(a * den)) < 1e-3 and a < 1:
            return f"{round(a * den)}/{den}"
    return f"{a:g}"


def _col_name(key: str, value) -> str:
    if key == "predictor":
        return predictor_name(value)
    if key == "horizon":
        return HORIZON_NAMES.get(value, str(value))
    if key == "alpha":
        return f"α={format_alpha(float(value))}"
    if key == "density":
        return f"density {value}"
    return str(value)


def _cell(mean: float, sem: float) -> str:
    if not math.isfinite(mean):
        return "-"
    err = f"{sem:.{DECIMALS}f}" if math.isfinite(sem) else "-"
    return f"{mean:.{DECIMALS}f} ± {err}"


def _rows(table: Table) -> tuple[list[str], list[list[tuple[str, bool]]]]:
    """Header names and, per metric, (cell text, bold) per column."""
    header = [" / ".join(_col_name(k, v) for k, v in zip(table.by, col)) if table.group_of is None
              else _col_name(table.by[-1], col[-1]) for col in table.columns]
    d = table.data
    body = []
    for m in METRICS:
        sub = d[d["metric"] == m.column]
        cells: list[tuple[str, float, Optional[object]]] = []
        for col in table.columns:
            mask = np.ones(len(sub), dtype=bool)
            for k, v in zip(table.by, col):
                mask &= (sub[k].isna() if v is None or (isinstance(v, float) and math.isnan(v))
                         else sub[k] == v).to_numpy()
            hit = sub[mask]
            if len(hit):
                mean, sem = float(hit["mean"].iloc[0]), float(hit["sem"].iloc[0])
            else:
                mean, sem = float("nan"), float("nan")
            group = col[table.by.index(table.group_of)] if table.group_of else None
            cells.append((_cell(mean, sem), round(mean, DECIMALS) if math.isfinite(mean) else None, group))
        marked = []
        for text, value, group in cells:
            peers = [v for _, v, g in cells if g == group and v is not None]
            best = (max(peers) if m.higher_is_better else min(peers)) if peers else None
            marked.append((text, value is not None and len(peers) > 1 and value == best))
        body.append(marked)
    return header, body


def _markdown(table: Table) -> str:
    header, body = _rows(table)
    lines = [f"### {table.title}", ""]
    if table.group_of:
        groups = [_col_name(table.group_of, c[table.by.index(table.group_of)]) for c in table.columns]
        header = [f"{g}: {h}" for g, h in zip(groups, header)]
    lines.append("| Metric | " + " | ".join(header) + " |")
    lines.append("|---|" + "---|" * len(header))
    for m, cells in zip(METRICS, body):
        lines.append(f"| {m.label} | " + " | ".join(f"**{t}**" if b else t for t, b in cells) + " |")
    n = table.data.groupby(list(table.by), dropna=False)["n"].max()
    counts = []
    for col in table.columns:
        try:
            counts.append(str(int(n.loc[col if len(col) > 1 else col[0]])))
        except KeyError:
            counts.append("0")
    lines.append("| runs | " + " | ".join(counts) + " |")
    return "\n".join(lines) + "\n"


def _html_table(table: Table) -> str:
    header, body = _rows(table)
    out = [f"<h3>{html.escape(table.title)}</h3>", "<table>", "<thead>"]
    if table.group_of:
        spans: list[list] = []
        for col in table.columns:
            g = _col_name(table.group_of, col[table.by.index(table.group_of)])
            if spans and spans[-1][0] == g:
                spans[-1][1] += 1
            else:
                spans.append([g, 1])
        out.append("<tr><th></th>" + "".join(f'<th colspan="{n}">{html.escape(g)}</th>' for g, n in spans) + "</tr>")
    out.append("<tr><th>Metric</th>" + "".join(f"<th>{html.escape(h)}</th>" for h in header) + "</tr>")
    out.append("</thead><tbody>")
    for m, cells in zip(METRICS, body):
        tds = "".join(f"<td><b>{html.escape(t)}</b></td>" if b else f"<td>{html.escape(t)}</td>" for t, b in cells)
        out.append(f"<tr><th>{html.escape(m.label)}</th>{tds}</tr>")
    out.append("</tbody></table>")
    return "\n".join(out)


def build_tables(ok: pd.DataFrame) -> list[Table]:
    """All report tables of the ok runs (see the module docstring)."""
    tables: list[Table] = []
    ok = ok.assign(density=density_classes(ok))
    horizons = _order(ok["horizon"], "horizon")
    predictors = _order(ok["predictor"], "predictor")
    densities = [d for d in _order(ok["density"], "density") if d != "n/a"]
    data = aggregate(ok, ["horizon", "predictor"])
    cols = tuple((h, p) for h in horizons for p in predictors
                 if ((data["horizon"] == h) & (data["predictor"] == p)).any())
    tables.append(Table("Closed-loop planning per horizon and predictor (Table III shape)",
                        "closed_loop", ("horizon", "predictor"), cols, data, group_of="horizon"))
    for p in predictors:
        for h in horizons:
            sel = ok[(ok["predictor"] == p) & (ok["horizon"] == h)]
            if sel.empty:
                continue
            where = predictor_name(p) + (f", {HORIZON_NAMES.get(h, h).lower()}" if len(horizons) > 1 else "")
            slug = f"{p}_{h}"
            data = aggregate(sel, ["alpha"])
            tables.append(Table(f"Sensitivity to alpha: {where} (Tables IV/V shape)", f"alpha_{slug}",
                                ("alpha",), tuple((a,) for a in _order(sel["alpha"], "alpha")), data))
            if len(densities) > 1:
                for d in densities:
                    sub = sel[sel["density"] == d]
                    if sub.empty:
                        continue
                    data = aggregate(sub, ["alpha"])
                    tables.append(Table(f"Sensitivity to alpha: {where}, density {d}",
                                        f"alpha_{slug}_density_{re.sub(r'[^A-Za-z0-9]+', '_', d)}", ("alpha",),
                                        tuple((a,) for a in _order(sub["alpha"], "alpha")), data))
                data = aggregate(sel[sel["density"] != "n/a"], ["density"])
                tables.append(Table(f"Per density: {where}", f"density_{slug}", ("density",),
                                    tuple((d,) for d in densities if (data["density"] == d).any()), data))
    return tables


def _plots(ok: pd.DataFrame, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figures: list[Path] = []
    ok = with_ttc_share(ok)
    horizons = _order(ok["horizon"], "horizon")
    predictors = _order(ok["predictor"], "predictor")
    dens = density_classes(ok)
    densities = _order(dens, "density")
    colors = dict(zip(predictors, plt.rcParams["axes.prop_cycle"].by_key()["color"]))
    for m in METRICS:
        fig, axes = plt.subplots(len(horizons), len(densities), squeeze=False, sharex=True,
                                 figsize=(4.2 * len(densities), 3.2 * len(horizons)))
        for i, h in enumerate(horizons):
            for j, d in enumerate(densities):
                ax = axes[i][j]
                for p in predictors:
                    sel = ok[(ok["horizon"] == h) & (ok["predictor"] == p) & (dens == d)]
                    if sel.empty:
                        continue
                    agg = sel.groupby("alpha")[m.column].agg(["mean", "sem"]).sort_index()
                    ax.errorbar(agg.index, agg["mean"], yerr=agg["sem"].fillna(0.0), marker="o",
                                capsize=3, color=colors[p], label=predictor_name(p))
                ax.set_xscale("log")
                alphas = _order(ok["alpha"], "alpha")
                ax.set_xticks(alphas, [format_alpha(a) for a in alphas])
                ax.minorticks_off()
                ax.set_title(f"{HORIZON_NAMES.get(h, h)}, density {d}", fontsize=9)
                ax.set_xlabel("alpha (covariance scale)")
                ax.set_ylabel(m.name)
                ax.grid(alpha=0.3)
        axes[0][0].legend(fontsize=8)
        fig.tight_layout()
        path = out / f"alpha_{m.column}.png"
        _save(fig, path)
        plt.close(fig)
        figures.append(path)

    fig, ax = plt.subplots(figsize=(6, 4.5))
    markers = dict(zip(horizons, "os^Dv"))
    for p in predictors:
        for h in horizons:
            sel = ok[(ok["horizon"] == h) & (ok["predictor"] == p)]
            if sel.empty:
                continue
            agg = sel.groupby("alpha")[[TTC_SHARE, "ego_progress"]].agg(["mean", "sem"]).sort_index()
            ax.errorbar(agg[(TTC_SHARE, "mean")], agg[("ego_progress", "mean")],
                        xerr=agg[(TTC_SHARE, "sem")].fillna(0.0), yerr=agg[("ego_progress", "sem")].fillna(0.0),
                        marker=markers[h], linestyle="-", capsize=2, color=colors[p],
                        label=f"{predictor_name(p)}, {h}")
            for a, x, y in zip(agg.index, agg[(TTC_SHARE, "mean")], agg[("ego_progress", "mean")]):
                ax.annotate(format_alpha(a), (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
    ax.set_xlabel("share of episodes with a collision projected within 3 s (lower is safer)")
    ax.set_ylabel("Ego progress")
    ax.set_title("Progress-safety trade-off (labels: alpha)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = out / "tradeoff_progress_ttc.png"
    _save(fig, path)
    plt.close(fig)
    figures.append(path)
    return figures


def _save(fig, path: Path) -> None:
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))


def _write_text(path: Path, text: str) -> None:
    atomic_write(path, lambda tmp: tmp.write_text(text))


_CSS = ("body{font-family:sans-serif;max-width:1200px;margin:2em auto;padding:0 1em}"
        "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:4px 8px;"
        "text-align:center}img{max-width:100%}")


#: Swept keys the tables split by (everything else swept is pooled into the means).
_SPLIT_KEYS = {"planner.alpha", "planner.horizon", "predictor.name", "scenario.density"}


def _pooled_keys(sweep_dir: Path) -> list[str]:
    import json

    try:
        keys = json.loads((sweep_dir / "sweep.json").read_text()).get("keys", [])
    except (OSError, ValueError):
        return []
    return [k for k in keys if k not in _SPLIT_KEYS and k not in PREDICTOR_VARIANTS]


def write_report(sweep_dir: Path | str, out: Optional[Path | str] = None) -> ReportPaths:
    """Write ``report.md``, ``report.html``, PNG plots and ``tables/*.csv`` into ``out``
    (default ``SWEEP_DIR/report``). Raises ``ReportError`` if there is no results table or no
    successful run."""
    sweep_dir = Path(sweep_dir)
    path = sweep_dir / "results.parquet"
    if not path.is_file():
        raise ReportError(f"{path}: no results table (run `sumo-uasmpc sweep` into this folder first)")
    try:
        df = pd.read_parquet(path)
    except Exception as exc:  # noqa: BLE001 - pyarrow raises many types for a damaged file
        raise ReportError(f"{path}: not a readable Parquet table ({type(exc).__name__}: "
                          f"{' '.join(str(exc).split())[:200]})") from None
    if "status" not in df.columns:
        raise ReportError(f"{path}: column status missing: not a sweep results table")
    ok = df[df["status"] == "ok"]
    if ok.empty:  # before the metric columns: the rows of failed runs have none
        raise ReportError(f"{path}: no successful run to report ({len(df)} runs, all failed)")
    missing = [c for c in ("horizon", "predictor", "alpha") if c not in df.columns]
    if missing:
        raise ReportError(f"{path}: column {missing[0]} missing: not a sweep results table")
    if "density" not in df.columns:
        df["density"] = np.nan
        ok = df[df["status"] == "ok"]
    out = Path(out) if out is not None else sweep_dir / "report"
    (out / "tables").mkdir(parents=True, exist_ok=True)
    ok = with_predictor_variants(ok)  # calibrated / other-rule runs are other predictors in the tables
    tables = build_tables(ok)
    figures = _plots(ok, out)
    csvs = []
    for t in tables:
        csv = out / "tables" / f"{re.sub(r'[^A-Za-z0-9_.-]', '_', t.slug)}.csv"
        atomic_write(csv, lambda tmp, t=t: t.data.to_csv(tmp, index=False))
        csvs.append(csv)

    failed = df[df["status"] != "ok"]
    pooled = _pooled_keys(sweep_dir)
    head = [f"# Sweep report: {sweep_dir.name}", "",
            f"{len(df)} runs: {len(ok)} ok, {len(failed)} failed. Values: mean ± standard error over "
            "the ok runs (pandas `sem`, ddof 1); bold: best of the row (within a horizon in the "
            "first table). TTC < 3 s: share of episodes whose minimum time-to-collision fell below "
            "3 s (the censored medians are under Statistics). Numbers as CSV in `tables/`."
            + (f" Pooled over the swept keys {', '.join(pooled)}." if pooled else ""), ""]
    stats = statistics_section(df)
    csvs += write_tables(stats, out / "tables", lambda path, frame: atomic_write(path, lambda tmp: frame.to_csv(tmp, index=False)))
    md = head + [_markdown(t) for t in tables] + list(stats.markdown) + ["## Plots", ""]
    md += [f"![{p.stem}]({p.name})" for p in figures]
    if len(failed):
        md += ["", "## Failed runs", "", "| run_id | error |", "|---|---|"]
        md += [f"| {r.run_id} | {str(r.error).replace('|', '/')} |" for r in failed.itertuples()]
    md_path = out / "report.md"
    _write_text(md_path, "\n".join(md) + "\n")

    body = [f"<h1>Sweep report: {html.escape(sweep_dir.name)}</h1>", f"<p>{html.escape(head[2])}</p>"]
    body += [_html_table(t) for t in tables]
    body += [markdown_to_html(stats.markdown)]
    body += ["<h2>Plots</h2>"] + [f'<p><img src="{p.name}" alt="{p.stem}"></p>' for p in figures]
    if len(failed):
        body += ["<h2>Failed runs</h2><table><tr><th>run_id</th><th>error</th></tr>"]
        body += [f"<tr><td>{r.run_id}</td><td>{html.escape(str(r.error))}</td></tr>" for r in failed.itertuples()]
        body += ["</table>"]
    page = (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>Sweep report {html.escape(sweep_dir.name)}"
            f"</title><style>{_CSS}</style></head><body>\n" + "\n".join(body) + "\n</body></html>\n")
    html_path = out / "report.html"
    _write_text(html_path, page)
    return ReportPaths(md_path, html_path, tuple(figures), tuple(csvs))
