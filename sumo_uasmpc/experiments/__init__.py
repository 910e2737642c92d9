"""Sweeps, batch evaluation and reports.

* ``grid``: sweep files -> validated runs with ids from a hash of the resolved config;
* ``store``: the resumable result folder (atomic per-run records, ``results.parquet``);
* ``worker``: one run in a worker process;
* ``local`` / ``ray_backend``: the process-pool and Ray backends;
* ``runner``: ``run_sweep``; ``report``: Markdown/HTML tables and plots from the table.

Importing this package is cheap (no libsumo, CasADi, torch, Ray or matplotlib).
"""

from sumo_uasmpc.experiments.grid import RunSpec, Sweep, load_sweep
from sumo_uasmpc.experiments.runner import SweepOutcome, run_sweep

__all__ = ["RunSpec", "Sweep", "SweepOutcome", "load_sweep", "run_sweep"]
