"""One sweep run inside a worker process: run the episode, return its record.

Both backends call :func:`execute_run` in a process of their own (a spawned worker process
for the local backend, which runs several runs one after the other and is replaced after a
failed one; a Ray worker with ``max_calls=1`` for Ray): libsumo holds one simulation per
process in global state, so two runs never share a process at the same time.

A record is a JSON-able dict: ``run_id``, ``status`` ('ok' | 'failed'), ``error`` (the reason,
'' when ok), ``params`` (the swept values), ``summary`` (the episode's ``summary.json``, empty
when the run raised), ``density`` (of the resolved scenario), ``timings`` and ``provenance``.

A signal is not a failure: ``Interrupted`` is a ``KeyboardInterrupt`` and passes through
``execute_run`` unrecorded (the local backend's workers ignore SIGINT altogether and are stopped
by the sweep process, which records nothing for them).
"""

from __future__ import annotations

import datetime as _dt
import logging
import os
import platform
import socket
import subprocess
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

log = logging.getLogger(__name__)

#: Variables that pin the numeric libraries to one thread per worker (set before they load).
THREAD_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


@dataclass(frozen=True)
class RunTask:
    """Everything a worker needs for one run. ``config`` is a ``RunConfig``; ``out_dir`` the run
    folder (the episode files go there; it must not hold a run); ``provenance`` what the sweep
    process knows (package version, git commit)."""

    run_id: str
    params: dict
    config: Any
    out_dir: str
    provenance: dict = field(default_factory=dict)


def git_commit() -> Optional[str]:
    """The project's git commit (``+dirty`` with uncommitted changes to tracked files), or None."""
    from sumo_uasmpc.config import PROJECT_ROOT

    try:
        head = subprocess.run(["git", "-C", str(PROJECT_ROOT), "rev-parse", "HEAD"],
                              capture_output=True, text=True, timeout=10)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "-C", str(PROJECT_ROOT), "status", "--porcelain",
                                "--untracked-files=no"], capture_output=True, text=True, timeout=10)
        return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


def sweep_provenance() -> dict[str, Any]:
    """Provenance known in the sweep process (the workers add the SUMO version they use)."""
    from sumo_uasmpc import __version__

    return {"package_version": __version__, "git_commit": git_commit(),
            "python_version": platform.python_version()}


def pin_threads() -> None:
    """One thread per worker: numeric libraries must not oversubscribe the cores (the
    learned predictors set torch's own thread count when they are made: ``sim.loop``)."""
    os.environ.update(THREAD_ENV)


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _peak_rss_mb() -> Optional[float]:
    """Peak resident memory of this worker process so far [MB] (libsumo runs in-process, so
    SUMO is in it; a worker that ran earlier runs includes their peaks)."""
    try:
        import resource

        kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux, bytes on macOS
        return kb / 1024.0 if sys.platform != "darwin" else kb / 2**20
    except (ImportError, OSError):  # pragma: no cover - Windows
        return None


def _cpu_time_s() -> Optional[float]:
    """CPU time [s] (user + system) of this worker process so far (a run's record has the
    difference over the run: with one thread per worker, cpu/wall well below 1 means the
    cores are shared with other work)."""
    try:
        import resource

        ru = resource.getrusage(resource.RUSAGE_SELF)
        return ru.ru_utime + ru.ru_stime
    except (ImportError, OSError):  # pragma: no cover - Windows
        return None


def _density(out_dir: Path) -> Optional[float]:
    import yaml

    try:
        value = yaml.safe_load((out_dir / "scenario.yaml").read_text()).get("density")
        return float(value) if value is not None else None
    except (OSError, AttributeError, TypeError, ValueError, yaml.YAMLError):
        return None


def execute_run(task: RunTask) -> dict[str, Any]:
    """Run one episode into ``task.out_dir`` and return its record (never raises for a failed
    run: the exception type and message become ``error``, the traceback ``error.txt``)."""
    pin_threads()
    cfg = task.config
    from sumo_uasmpc.sim.loop import run_episode
    from sumo_uasmpc.sumo.runtime import sumo_version

    out = Path(task.out_dir)
    started, t0, cpu0 = _now(), time.perf_counter(), _cpu_time_s()
    status, error, summary = "ok", "", {}
    try:
        result = run_episode(cfg, out, progress=False)
        summary = dict(result.summary)
        if str(result.termination).startswith("error"):
            status, error = "failed", str(result.termination)
    except Exception as exc:  # noqa: BLE001 - any failure of a run is recorded, the sweep goes on
        from sumo_uasmpc.files import write_text

        status, error = "failed", f"{type(exc).__name__}: {' '.join(str(exc).split())}"
        write_text(out / "error.txt", traceback.format_exc())
        log.warning("run %s failed: %s", task.run_id, error)
    try:
        sumo = sumo_version()
    except Exception:  # noqa: BLE001 - provenance must not turn an ok run into a failure
        sumo = None
    provenance = dict(task.provenance, sumo_version=sumo, config_hash=cfg.config_hash())
    return {
        "run_id": task.run_id,
        "status": status,
        "error": error,
        "params": task.params,
        "summary": summary,
        "density": _density(out),
        "timings": {"started_at": started, "finished_at": _now(),
                    "run_time_s": time.perf_counter() - t0, "peak_rss_mb": _peak_rss_mb(),
                    "cpu_time_s": None if cpu0 is None else _cpu_time_s() - cpu0},
        "worker": f"{socket.gethostname()}:{os.getpid()}",
        "provenance": provenance,
    }


def failed_record(task: RunTask, error: str, started: str, run_time_s: float) -> dict[str, Any]:
    """The record of a run whose worker process died before it could report."""
    return {
        "run_id": task.run_id, "status": "failed", "error": error, "params": task.params,
        "summary": {}, "density": None,
        "timings": {"started_at": started, "finished_at": _now(), "run_time_s": run_time_s},
        "worker": "", "provenance": dict(task.provenance, sumo_version=None,
                                         config_hash=task.config.config_hash()),
    }
