"""Statistics that fit the sweep design: paired differences with bootstrap intervals, a variance
decomposition, TTC with its censoring explicit, cell counts and failed runs.

Every alpha, predictor and horizon of a sweep runs on the same (scenario, seed) pairs, so a
comparison is a *paired* difference over those pairs, far tighter than two independent means.
Input is the ``results.parquet`` table (one row per run; ``status`` 'ok' or anything else =
failed). The functions take the factor columns as arguments; a column the table does not have
(a key the sweep did not vary) is one constant value, e.g. ``seed`` absent = seed 0.

Results are tuples of frozen dataclasses; each has ``group``, the fixed ``(column, value)``
pairs of its cell, and :func:`as_frame` turns them into a DataFrame (one column per group key)
for tables and CSV. Pure pandas/numpy: no SUMO, no plotting.

``min_ttc_s`` is the episode's minimum TTC [s] on a 0.1 ... 2.9 s projection grid, with 10 s
(``TTC_SENTINEL_S``) meaning "no collision projected within 3 s": it is a censored value, never
averaged as a time (:func:`ttc_summary`).
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass
from pathlib import PurePath
from typing import Any, Iterable, Iterator, Optional, Sequence

import numpy as np
import pandas as pd

__all__ = [
    "CellCount",
    "FailedRuns",
    "GRID_FACTORS",
    "LEVELS",
    "MOTORWAY_LAYOUTS",
    "PAIR_KEYS",
    "PairedDifference",
    "SmallCells",
    "TTC_SENTINEL_S",
    "TtcSummary",
    "VARIANCE_FACTORS",
    "VarianceShare",
    "add_density_columns",
    "as_frame",
    "bootstrap_ci",
    "cell_counts",
    "failed_runs",
    "family_density",
    "paired_differences",
    "suppress_small_cells",
    "ttc_summary",
    "variance_decomposition",
]

Group = tuple[tuple[str, Any], ...]

OK = "ok"
TTC_SENTINEL_S = 10.0  # [s] min_ttc_s when no collision is projected within 3 s
TTC_WITHIN_S = 3.0  # [s] the TTC projection horizon
#: (scenario, seed) identifies the traffic every grid point of a sweep is run on.
PAIR_KEYS = ("scenario.dir", "seed")
#: The planner/predictor grid of the paper's study (columns of the results table).
GRID_FACTORS = ("predictor.name", "predictor.calibration", "planner.horizon", "planner.alpha")
#: What the variance decomposition asks about by default.
VARIANCE_FACTORS = ("scenario.dir", "predictor.name", "planner.horizon", "planner.alpha", "seed")
#: Layouts of the motorway density family (the catalogue's ``LayoutInfo.family``; a test keeps
#: this in step with ``sumo_uasmpc.scenarios.layouts.LAYOUTS`` without importing it here).
MOTORWAY_LAYOUTS = frozenset({"highway_merge"})
LEVELS = ("low", "medium", "high")
_SEED_PART = re.compile(r"s\d+")


# -- density ----------------------------------------------------------------------------------
def family_density(scenario_dir: Any) -> tuple[str, str]:
    """``(family, level)`` of a scenario folder path or name: family 'motorway' for a
    motorway layout (``highway_merge``), else 'urban'; level the name's density part
    (low | medium | high) or 'custom' if it has none (a custom name, a ``N vph`` density, a
    missing path). Names are ``<layout>-<manoeuvre>-<level>`` (suite) or
    ``<layout>-<manoeuvre>-<level>-s<seed>`` (generated default)."""
    if scenario_dir is None or (isinstance(scenario_dir, float) and np.isnan(scenario_dir)):
        return "urban", "custom"
    name = PurePath(str(scenario_dir).replace("\\", "/")).name
    parts = name.split("-")
    family = "motorway" if parts[0] in MOTORWAY_LAYOUTS else "urban"
    tail = parts[1:]
    if len(tail) > 1 and _SEED_PART.fullmatch(tail[-1]):
        tail = tail[:-1]
    level = tail[-1] if tail and tail[-1] in LEVELS else "custom"
    return family, level


def add_density_columns(df: pd.DataFrame, column: str = "scenario.dir") -> pd.DataFrame:
    """A copy of ``df`` with ``density.family`` and ``density.level`` (see
    :func:`family_density`) from ``column`` (absent: every row 'urban', 'custom')."""
    out = df.copy()
    names = out[column] if column in out.columns else pd.Series([None] * len(out), index=out.index)
    fd = [family_density(v) for v in names]
    out["density.family"] = [f for f, _ in fd]
    out["density.level"] = [lv for _, lv in fd]
    return out


# -- shared helpers -----------------------------------------------------------------------------
def _with_columns(df: pd.DataFrame, columns: Iterable[str]) -> pd.DataFrame:
    """``df`` with every absent column of ``columns`` added as one constant (not varied): 0."""
    missing = [c for c in dict.fromkeys(columns) if c not in df.columns]
    if not missing:
        return df
    return df.assign(**{c: 0 for c in missing})


def _is_ok(df: pd.DataFrame) -> pd.Series:
    return df["status"] == OK


def _sort_key(values: Iterable[Any]) -> list[Any]:
    vals = list(dict.fromkeys(values))
    try:
        return sorted(vals, key=float)
    except (TypeError, ValueError):
        return sorted(vals, key=str)


def _groups(df: pd.DataFrame, by: Sequence[str]) -> Iterator[tuple[Group, pd.DataFrame]]:
    """``(group, rows)`` per cell of ``by`` (NaN is a cell of its own); one cell if ``by`` is
    empty."""
    by = list(by)
    if not by:
        yield (), df
        return
    for key, rows in df.groupby(by, dropna=False, sort=True):
        key = key if isinstance(key, tuple) else (key,)
        yield tuple(zip(by, (_plain(k) for k in key))), rows


def _plain(value: Any) -> Any:
    """numpy scalars as Python ones, so groups compare and print plainly."""
    return value.item() if isinstance(value, np.generic) else value


def as_frame(rows: Sequence[Any]) -> pd.DataFrame:
    """A DataFrame of result rows (any of this module's dataclasses): the ``group`` pairs as
    leading columns, then the other fields."""
    records = []
    for row in rows:
        fields = dataclasses.asdict(row)
        group = dict(fields.pop("group"))
        records.append({**group, **fields})
    return pd.DataFrame(records)


# -- paired differences ---------------------------------------------------------------------------
def bootstrap_ci(values: Sequence[float], n_boot: int = 2000, seed: int = 0,
                 confidence: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of ``values`` (shape (n,)): ``n_boot``
    resamples of n values with replacement, drawn as
    ``np.random.default_rng(seed).integers(0, n, size=(n_boot, n))``, and the
    ``(1 - confidence) / 2`` and ``(1 + confidence) / 2`` quantiles of their means (numpy's
    default linear interpolation). ``(nan, nan)`` for fewer than 2 values."""
    x = np.asarray(values, dtype=float)
    if x.size < 2:
        return float("nan"), float("nan")
    idx = np.random.default_rng(seed).integers(0, x.size, size=(n_boot, x.size))
    means = x[idx].mean(axis=1)
    tail = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(means, [tail, 1.0 - tail])
    return float(lo), float(hi)


@dataclass(frozen=True)
class PairedDifference:
    """``metric(value) - metric(baseline)`` of ``factor`` over matched (scenario, seed) pairs
    within one cell ``group`` of the ``within`` columns (metric units).

    n: pairs with both runs ok and a value of the metric on both; mean: their mean difference;
    ci_low, ci_high: its percentile bootstrap interval (``confidence``; nan if n < 2);
    n_failed: pairs dropped because one or both runs failed; n_unmatched: pairs dropped because
    one side has no run (or an ok run without a value of the metric)."""

    group: Group
    metric: str
    factor: str
    baseline: Any
    value: Any
    n: int
    mean: float
    ci_low: float
    ci_high: float
    confidence: float
    n_failed: int
    n_unmatched: int


def paired_differences(df: pd.DataFrame, metric: str, factor: str, baseline: Any,
                       pair_keys: Sequence[str] = PAIR_KEYS, within: Optional[Sequence[str]] = None,
                       n_boot: int = 2000, seed: int = 0, confidence: float = 0.95) -> tuple[PairedDifference, ...]:
    """Paired differences of ``metric`` between every value of ``factor`` other than
    ``baseline`` and ``baseline`` (e.g. ``planner.alpha`` against 1.0, ``predictor.name``
    against 'constant_velocity'), one row per (cell of ``within``, value), cells and values in
    sorted order.

    within: the columns held fixed while comparing (default: the other :data:`GRID_FACTORS`
    present in ``df``). Every bootstrap uses ``np.random.default_rng(seed)`` afresh over the
    pairs sorted by ``pair_keys``, so a row does not depend on row order or on other cells.
    Raises ValueError if ``factor`` is not a column, or if two runs share a (within, pair,
    factor) point: a key that varies but is neither in ``within`` nor in ``pair_keys`` would
    otherwise be averaged silently."""
    if factor not in df.columns:
        raise ValueError(f"paired_differences: no column {factor!r} in the results table")
    if within is None:
        within = [c for c in GRID_FACTORS if c in df.columns and c != factor]
    within = [c for c in within if c in df.columns and c != factor and c not in pair_keys]
    t = _with_columns(df, pair_keys)
    point = [*within, *pair_keys, factor]
    dup = t.duplicated(point, keep=False)
    if dup.any():
        first = t.loc[dup, point].iloc[0].to_dict()
        raise ValueError(f"paired_differences: {int(dup.sum())} runs share a grid point, e.g. {first}; "
                         "add the column that tells them apart to `within`")
    values = t[metric] if metric in t.columns else pd.Series(np.nan, index=t.index)
    t = t.assign(_ok=_is_ok(t), _y=pd.to_numeric(values, errors="coerce"))
    keys = list(pair_keys)
    out = []
    for group, cell in _groups(t, within):
        base = cell.loc[cell[factor] == baseline, [*keys, "_ok", "_y"]]
        for value in _sort_key(cell[factor]):
            if value == baseline:
                continue
            other = cell.loc[cell[factor] == value, [*keys, "_ok", "_y"]]
            m = base.merge(other, on=keys, how="outer", suffixes=("_b", "_v"), indicator=True)
            both = m["_merge"] == "both"
            failed = both & ~(m["_ok_b"].astype(bool) & m["_ok_v"].astype(bool))
            good = both & ~failed & m["_y_b"].notna() & m["_y_v"].notna()
            pairs = m[good].sort_values(keys, kind="stable")
            d = (pairs["_y_v"] - pairs["_y_b"]).to_numpy(dtype=float)
            lo, hi = bootstrap_ci(d, n_boot=n_boot, seed=seed, confidence=confidence)
            out.append(PairedDifference(group, metric, factor, baseline, _plain(value), int(d.size),
                                        float(d.mean()) if d.size else float("nan"), lo, hi, confidence,
                                        int(failed.sum()), int(len(m) - good.sum() - failed.sum())))
    return tuple(out)


# -- variance decomposition ---------------------------------------------------------------------
@dataclass(frozen=True)
class VarianceShare:
    """eta^2 of ``term``: the share (0 ... 1) of ``metric``'s total sum of squares over the n ok
    runs explained by the means of ``term``'s ``levels`` cells alone (between-group SS / total
    SS); nan when the metric is constant. ``group`` is always empty (for :func:`as_frame`)."""

    group: Group
    metric: str
    term: str
    levels: int
    n: int
    eta2: float


def variance_decomposition(df: pd.DataFrame, metric: str = "closed_loop_score",
                           factors: Sequence[str] = VARIANCE_FACTORS,
                           interaction: Optional[tuple[str, str]] = ("scenario.dir", "predictor.name"),
                           ) -> tuple[VarianceShare, ...]:
    """eta^2 of each of ``factors`` alone on the ok runs with a value of ``metric``; a factor
    absent from the table is one level (eta^2 = 0). With ``interaction`` = (a, b), both in
    ``factors`` and columns of the table, one more row ``'a x b'``: eta^2 of the a x b cells,
    i.e. both main effects plus their interaction (in a balanced design the interaction's own
    share is that minus the two main eta^2). The shares of correlated factors need not add to 1."""
    t = _with_columns(df[_is_ok(df)], factors)
    y = pd.to_numeric(t[metric], errors="coerce") if metric in t.columns else pd.Series(dtype=float)
    keep = y.notna()
    t, y = t[keep], y[keep].astype(float)
    total = float(((y - y.mean()) ** 2).sum())
    terms: list[tuple[str, list[str]]] = [(f, [f]) for f in factors]
    if interaction and all(c in factors and c in df.columns for c in interaction):
        terms.append((" x ".join(interaction), list(interaction)))
    out = []
    for name, cols in terms:
        if len(y):
            fitted = y.groupby([t[c] for c in cols], dropna=False).transform("mean")
            between = float(((fitted - y.mean()) ** 2).sum())
            levels = int(t.groupby(cols, dropna=False).ngroups)
        else:
            between, levels = 0.0, 0
        eta2 = between / total if total > 0 else float("nan")
        out.append(VarianceShare((), metric, name, levels, int(len(y)), eta2))
    return tuple(out)


# -- TTC ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TtcSummary:
    """Minimum TTC of one cell ``group`` with the censoring explicit.

    n: ok episodes with a min TTC; n_failed: failed runs of the cell (not in n);
    n_within / share_within: episodes with a projected collision within ``within_s`` (min TTC
    < within_s; the sentinel counts as none) and their share of n;
    median_s [s]: median over the n episodes with "none" ranked above every finite TTC;
    median_censored: at least half the episodes (even n: exactly half included) have none, so
    the median is only "> within_s" and median_s holds the sentinel (display it as such);
    n_finite / mean_finite_s [s]: count and mean of the finite (non-sentinel) TTCs (nan if none)."""

    group: Group
    n: int
    n_failed: int
    n_within: int
    share_within: float
    median_s: float
    median_censored: bool
    n_finite: int
    mean_finite_s: float


def ttc_summary(df: pd.DataFrame, by: Sequence[str] = ("planner.horizon", "predictor.name"),
                sentinel: float = TTC_SENTINEL_S, within_s: float = TTC_WITHIN_S,
                column: str = "min_ttc_s") -> tuple[TtcSummary, ...]:
    """One :class:`TtcSummary` per cell of ``by`` (columns absent from the table are left out
    of the key). A value >= ``sentinel`` (or inf) is "no collision projected"; no mean is ever
    taken over such values."""
    by = [c for c in by if c in df.columns]
    t = df.assign(_ok=_is_ok(df), _ttc=pd.to_numeric(df[column], errors="coerce"))
    out = []
    for group, cell in _groups(t, by):
        v = cell.loc[cell["_ok"] & cell["_ttc"].notna(), "_ttc"].to_numpy(dtype=float)
        none = v >= sentinel  # inf included
        finite = v[~none]
        within = int((v < within_s).sum())
        # ranking "none" as +inf keeps the median exact: it is inf iff a middle value is censored
        med = float(np.median(np.where(none, np.inf, v))) if v.size else float("nan")
        censored = bool(np.isinf(med))
        out.append(TtcSummary(group, int(v.size), int((~cell["_ok"]).sum()), within,
                              within / v.size if v.size else float("nan"),
                              float(sentinel) if censored else med, censored,
                              int(finite.size), float(finite.mean()) if finite.size else float("nan")))
    return tuple(out)


# -- counts -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CellCount:
    """Runs of one cell ``group``: n_ok succeeded, n_failed failed; n = n_ok (what a table of
    the cell averages over)."""

    group: Group
    n_ok: int
    n_failed: int

    @property
    def n(self) -> int:
        return self.n_ok


def cell_counts(df: pd.DataFrame, by: Sequence[str]) -> tuple[CellCount, ...]:
    """n ok and n failed per cell of ``by`` (columns absent from the table left out)."""
    by = [c for c in by if c in df.columns]
    t = df.assign(_ok=_is_ok(df))
    return tuple(CellCount(g, int(c["_ok"].sum()), int((~c["_ok"]).sum())) for g, c in _groups(t, by))


@dataclass(frozen=True)
class SmallCells:
    """The rows of a table with ``n >= min_n`` (kept) and those suppressed (n < min_n)."""

    kept: pd.DataFrame
    suppressed: pd.DataFrame
    min_n: int


def suppress_small_cells(table: pd.DataFrame | Sequence[Any], n: str = "n", min_n: int = 2) -> SmallCells:
    """Split a table (a DataFrame with a count column ``n``, or result rows, turned into one by
    :func:`as_frame`) into the cells a report may show (n >= min_n) and those it must not, so
    that no table shows an n = 1 cell and the suppressed ones can still be listed."""
    frame = table if isinstance(table, pd.DataFrame) else as_frame(table)
    if frame.empty:
        return SmallCells(frame, frame, min_n)
    counts = frame[n] if n in frame.columns else pd.Series([getattr(r, n) for r in table], index=frame.index)
    small = counts < min_n
    return SmallCells(frame[~small].reset_index(drop=True), frame[small].reset_index(drop=True), min_n)


@dataclass(frozen=True)
class FailedRuns:
    """Failed runs of one factor cell ``group``: n_failed of n_runs, and the distinct first
    lines of their ``error`` messages (sorted)."""

    group: Group
    n_failed: int
    n_runs: int
    errors: tuple[str, ...]


def failed_runs(df: pd.DataFrame, by: Optional[Sequence[str]] = None) -> tuple[FailedRuns, ...]:
    """The cells of ``by`` (default: the :data:`GRID_FACTORS` and ``scenario.dir`` present)
    with at least one failed run, so that failures are counted in the report rather than
    silently dropped from the means."""
    if by is None:
        by = [*GRID_FACTORS, "scenario.dir"]
    by = [c for c in by if c in df.columns]
    t = df.assign(_ok=_is_ok(df))
    out = []
    for group, cell in _groups(t, by):
        bad = cell[~cell["_ok"]]
        if bad.empty:
            continue
        msgs = bad["error"] if "error" in bad.columns else pd.Series([], dtype=object)
        errors = sorted({str(m).strip().splitlines()[0] for m in msgs if isinstance(m, str) and m.strip()})
        out.append(FailedRuns(group, int(len(bad)), int(len(cell)), tuple(errors)))
    return tuple(out)
