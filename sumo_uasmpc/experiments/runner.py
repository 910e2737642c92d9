"""Run a sweep: skip finished runs, hand the rest to a backend, record every result.

``run_sweep`` is the API behind ``sumo-uasmpc sweep``::

    from sumo_uasmpc.experiments import load_sweep, run_sweep
    outcome = run_sweep(load_sweep("configs/sweeps/smoke.yaml"), "sweeps/smoke", workers=2)
    outcome.table   # the results table (also DIR/results.parquet)
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

import pandas as pd

from sumo_uasmpc.experiments.grid import Sweep
from sumo_uasmpc.experiments.store import ResultStore
from sumo_uasmpc.experiments.worker import RunTask, sweep_provenance

log = logging.getLogger(__name__)

#: [s] results.parquet is rebuilt at most this often while runs finish (and always at the end).
RESULTS_EVERY = 5.0


@dataclass(frozen=True)
class SweepOutcome:
    """What a sweep did: ``total`` grid points, ``skipped`` (already finished before this
    start), ``ran`` now, of which ``failed``; ``table`` the full results table; ``out`` the
    folder; ``elapsed_s`` [s] wall time of this start."""

    total: int
    skipped: int
    ran: int
    failed: int
    table: pd.DataFrame
    out: Path
    elapsed_s: float

    @property
    def failed_total(self) -> int:
        return int((self.table["status"] != "ok").sum()) if len(self.table) else 0


def run_sweep(
    sweep: Sweep,
    out: Path | str,
    *,
    backend: Literal["local", "ray"] = "local",
    workers: Optional[int] = None,
    address: Optional[str] = None,
    retry_failed: bool = False,
    timeout: Optional[float] = None,
    progress: bool = True,
    runs_per_worker: Optional[int] = None,
) -> SweepOutcome:
    """Run every unfinished run of ``sweep`` into ``out`` (see ``store`` for the layout).

    Finished runs (a ``record.json`` exists) are skipped; failed ones too unless
    ``retry_failed``. ``workers``: parallel runs (default: the cores; for Ray without
    ``address``, the CPUs of the local Ray). ``timeout`` [s] per run. ``runs_per_worker``
    (local backend): runs a worker process does before a fresh one replaces it (default
    ``local.DEFAULT_RUNS_PER_WORKER``; 1: a fresh process per run). Raises ``StoreLocked`` if
    another sweep writes into ``out``, ``RayUnavailable`` if Ray is missing or unreachable (both
    before anything is written). A ``KeyboardInterrupt`` (SIGINT, SIGTERM) stops the workers and
    propagates; every run recorded until then is kept, and the same call resumes.
    """
    import contextlib

    t_start = time.perf_counter()
    with contextlib.ExitStack() as stack:
        if backend == "ray":  # reach Ray before the folder is touched: an unreachable cluster is bad input
            from sumo_uasmpc.experiments.ray_backend import ray_session

            stack.enter_context(ray_session(address, workers))
        elif backend != "local":
            raise ValueError(f"unknown backend {backend!r}")
        return _run(sweep, out, backend, workers, retry_failed, timeout, progress, t_start, runs_per_worker)


def _run(sweep: Sweep, out: Path | str, backend: str, workers: Optional[int], retry_failed: bool,
         timeout: Optional[float], progress: bool, t_start: float, runs_per_worker: Optional[int]) -> SweepOutcome:
    """``run_sweep`` once the backend is reachable."""
    from tqdm import tqdm

    store = ResultStore(out)
    store.lock()
    try:
        store.remove_stale_temp_files()
        old = store.read_manifest()
        if old is not None and set(r["run_id"] for r in old.get("runs", [])) != {r.run_id for r in sweep.runs}:
            log.info("%s held a different sweep (%s); finished runs shared with it are reused",
                     store.root, old.get("name"))
        store.write_manifest(sweep.manifest())
        records: dict[str, dict] = {}
        todo = []
        for run in sweep.runs:
            rec = store.read_record(run.run_id)
            if rec is not None and (rec.get("status") == "ok" or not retry_failed):
                records[run.run_id] = rec
            else:
                todo.append(run)
        skipped = len(records)
        log.info("sweep %s: %d runs, %d finished before, %d to run", sweep.name, len(sweep.runs), skipped, len(todo))
        provenance = sweep_provenance()
        tasks = []
        for run in todo:
            folder = store.prepare_run_dir(run.run_id)
            tasks.append(RunTask(run.run_id, run.param_dict, run.config, str(folder), provenance))
        keys = list(sweep.keys)
        order = [r.run_id for r in sweep.runs]
        state = {"failed": 0, "written": time.perf_counter()}
        bar = tqdm(total=len(tasks), unit="run", disable=not progress, dynamic_ncols=True,
                   desc=f"sweep {sweep.name}", postfix={"failed": 0})

        def flush() -> pd.DataFrame:
            return store.write_results([records[i] for i in order if i in records], keys)

        def on_record(record: dict, files: Optional[dict[str, bytes]] = None) -> None:
            if files:
                store.write_files(record["run_id"], files)
            store.write_record(record)  # last: the run now counts as finished
            records[record["run_id"]] = record
            if record["status"] != "ok":
                state["failed"] += 1
                log.warning("run %s failed: %s", record["run_id"], record["error"])
            bar.set_postfix(failed=state["failed"])
            bar.update(1)
            if time.perf_counter() - state["written"] > RESULTS_EVERY:
                flush()
                state["written"] = time.perf_counter()

        try:
            if tasks and backend == "local":
                from sumo_uasmpc.experiments.local import DEFAULT_RUNS_PER_WORKER, run_local

                run_local(tasks, on_record, workers=workers, timeout=timeout,
                          runs_per_worker=runs_per_worker or DEFAULT_RUNS_PER_WORKER)
            elif tasks:
                from sumo_uasmpc.experiments.ray_backend import run_ray

                run_ray(tasks, on_record, timeout=timeout)
        finally:
            bar.close()
            table = flush()
        return SweepOutcome(len(sweep.runs), skipped, len(tasks), state["failed"], table,
                            store.root, time.perf_counter() - t_start)
    finally:
        store.unlock()
