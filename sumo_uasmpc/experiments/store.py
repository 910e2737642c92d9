"""The resumable result store of a sweep.

Layout of a sweep folder ``DIR``::

    DIR/sweep.json               the sweep's runs and swept keys (rewritten when a sweep starts)
    DIR/runs/<run_id>/           the episode's files (steps.parquet, summary.json, ...)
    DIR/runs/<run_id>/record.json    written last: the run is finished (ok or failed)
    DIR/results.parquet          one row per finished run of the sweep, rebuilt from the records
    DIR/.lock                    held (flock) while a sweep writes into DIR

Every file goes through a temporary file and ``os.replace``, so a sweep killed at any moment
leaves only whole files. A run is finished iff its ``record.json`` exists; only the sweep
process writes records, so a run whose worker died is recorded once, by the sweep. Starting
the same sweep again skips finished runs; results.parquet is always derived from the records,
never appended to, so no row can be lost or duplicated.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import shutil
from pathlib import Path
from typing import Any, Iterable, Optional

import pandas as pd

from sumo_uasmpc.files import write_json, write_table

log = logging.getLogger(__name__)

RECORD = "record.json"
RESULTS = "results.parquet"
MANIFEST = "sweep.json"
#: First columns of the results table, in order; then the swept parameters, density, metrics.
LEAD_COLUMNS = ("run_id", "status", "error")
TIMING_COLUMNS = ("started_at", "finished_at", "run_time_s", "process_time_s", "cpu_time_s",
                  "peak_rss_mb", "worker")
PROVENANCE_COLUMNS = ("package_version", "sumo_version", "git_commit", "python_version", "config_hash")


class StoreLocked(RuntimeError):
    """Another sweep is writing into the same folder."""


def holds_sweep(folder: Path | str) -> bool:
    """Whether ``folder`` is (the beginning of) a sweep's result folder."""
    folder = Path(folder)
    return (folder / MANIFEST).exists() or (folder / RESULTS).exists() or (folder / "runs").is_dir()


def check_sweep_out(out: Path | str, option: str = "--out") -> Path:
    """Raise ``OutputPathError`` (one line) unless ``out`` can be a sweep's result folder: new,
    empty (hidden files aside), or a sweep's folder (which is resumed). Creates nothing."""
    from sumo_uasmpc.files import OutputPathError, check_output_dir

    out = check_output_dir(out, option)
    if out.is_dir() and not holds_sweep(out) and any(not p.name.startswith(".") for p in out.iterdir()):
        raise OutputPathError(out, option, "is a folder that holds no sweep: give a new or empty folder, "
                                           "or a sweep's folder to resume it")
    return out


class ResultStore:
    """A sweep folder (see the module docstring). ``lock()`` before writing."""

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root)
        self._lock_fd: Optional[int] = None

    # -- locking ------------------------------------------------------------------------------
    def lock(self) -> None:
        """Take the folder's exclusive lock (released by ``unlock`` or when the process dies)."""
        self.root.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.root / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise StoreLocked(f"{self.root}: another sweep is writing into this folder") from None
        self._lock_fd = fd

    def remove_stale_temp_files(self) -> None:
        """Delete what a killed sweep left half-written (call with the lock held: the workers of
        a dead sweep died with it): temporary files of the table and manifest, and under
        ``runs/`` the staging folders, lock files and temporary records of unfinished runs."""
        for name in (RESULTS, MANIFEST):
            for tmp in self.root.glob(f".{name}.*"):
                tmp.unlink(missing_ok=True)
        for left in [*self.root.glob("runs/.*"), *self.root.glob(f"runs/*/.{RECORD}.*")]:
            if left.is_dir():
                shutil.rmtree(left, ignore_errors=True)
            else:
                left.unlink(missing_ok=True)

    def unlock(self) -> None:
        if self._lock_fd is not None:
            fcntl.flock(self._lock_fd, fcntl.LOCK_UN)
            os.close(self._lock_fd)
            self._lock_fd = None

    # -- paths ---------------------------------------------------------------------------------
    def run_dir(self, run_id: str) -> Path:
        return self.root / "runs" / run_id

    @property
    def results_path(self) -> Path:
        return self.root / RESULTS

    # -- records -------------------------------------------------------------------------------
    def read_record(self, run_id: str) -> Optional[dict[str, Any]]:
        """The run's record, or None if the run has not finished (or its record is unreadable,
        which atomic writes rule out except for outside tampering)."""
        path = self.run_dir(run_id) / RECORD
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            return None
        except (OSError, ValueError) as exc:  # ValueError: bad JSON or bad UTF-8
            log.warning("ignoring unreadable record %s (the run is run again): %s", path, exc)
            return None
        if not isinstance(data, dict) or data.get("run_id") != run_id or data.get("status") not in ("ok", "failed"):
            log.warning("ignoring record %s: not a record of run %s (the run is run again)", path, run_id)
            return None
        return data

    def write_record(self, record: dict[str, Any]) -> None:
        write_json(self.run_dir(record["run_id"]) / RECORD, record)

    def prepare_run_dir(self, run_id: str) -> Path:
        """The folder of a run about to start, removed with whatever an earlier attempt left
        (the run builds it aside and renames it into place: ``sim.outputs``)."""
        path = self.run_dir(run_id)
        if path.exists():
            shutil.rmtree(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        return path

    def write_files(self, run_id: str, files: dict[str, bytes]) -> None:
        """Write a run's episode files (as returned by a remote worker) atomically."""
        from sumo_uasmpc.files import write_bytes

        folder = self.run_dir(run_id)
        for name, data in files.items():
            write_bytes(folder / name, data)

    # -- manifest and table --------------------------------------------------------------------
    def write_manifest(self, manifest: dict[str, Any]) -> None:
        write_json(self.root / MANIFEST, manifest)

    def read_manifest(self) -> Optional[dict[str, Any]]:
        """The manifest of the sweep that wrote here last, None if absent or unreadable (it is
        only informative: the records are the state, and the manifest is rewritten)."""
        path = self.root / MANIFEST
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            return None
        except (OSError, ValueError) as exc:
            log.warning("ignoring unreadable %s: %s", path, exc)
            return None
        return data if isinstance(data, dict) else None

    def write_results(self, records: Iterable[dict[str, Any]], keys: Iterable[str]) -> pd.DataFrame:
        """Rebuild ``results.parquet`` from ``records`` (one row each) and return the table."""
        frame = results_frame(records, list(keys))
        write_table(self.results_path, frame)
        return frame


def record_row(record: dict[str, Any], keys: list[str]) -> dict[str, Any]:
    """Flatten a record into one results row (columns: see ``results_frame``)."""
    row: dict[str, Any] = {c: record.get(c, "") for c in LEAD_COLUMNS}
    params = record.get("params", {})
    for key in keys:
        value = params.get(key)
        row[key] = json.dumps(value) if isinstance(value, (list, dict)) else value
    row["density"] = record.get("density")
    summary = record.get("summary") or {}
    for key, value in summary.items():
        if key not in row and key not in PROVENANCE_COLUMNS:
            row[key] = value
    timings = record.get("timings") or {}
    for key in TIMING_COLUMNS:
        row[key] = timings.get(key, record.get(key))
    prov = record.get("provenance") or {}
    for key in PROVENANCE_COLUMNS:
        row[key] = prov.get(key, summary.get(key))
    return row


def _is_number_or_missing(value: Any) -> bool:
    return value is None or (isinstance(value, (int, float)) and not isinstance(value, bool))


def results_frame(records: Iterable[dict[str, Any]], keys: list[str]) -> pd.DataFrame:
    """The results table: ``run_id, status, error``, the swept keys (dotted names), ``density``,
    every summary metric (union over runs; NaN/None where a run has none, e.g. a failed run),
    timings (``started_at``, ``finished_at`` ISO UTC; ``run_time_s`` episode, ``process_time_s``
    the run in its worker, from dispatch to record (a fresh worker's start-up included),
    ``cpu_time_s`` the worker's CPU over the run [s]; ``peak_rss_mb`` [MB] the worker's peak
    memory so far; ``worker`` host:pid) and provenance (package, SUMO, git, Python, config hash).
    Rows are sorted by ``run_id``."""
    rows = [record_row(r, keys) for r in records]
    if not rows:
        return pd.DataFrame(columns=[*LEAD_COLUMNS, *keys, "density", *TIMING_COLUMNS, *PROVENANCE_COLUMNS])
    front = [*LEAD_COLUMNS, *keys, "density"]
    tail = [*TIMING_COLUMNS, *PROVENANCE_COLUMNS]
    metrics: list[str] = []
    for row in rows:
        metrics += [k for k in row if k not in front and k not in tail and k not in metrics]
    frame = pd.DataFrame(rows, columns=[*front, *metrics, *tail])
    for col in metrics + ["density", "run_time_s", "process_time_s", "cpu_time_s", "peak_rss_mb"]:
        # a failed run has None where others have numbers: keep the column numeric
        if frame[col].map(_is_number_or_missing).all():
            frame[col] = pd.to_numeric(frame[col], errors="coerce")
    return frame.sort_values("run_id", kind="stable").reset_index(drop=True)
