"""Ray backend: the same runs as Ray tasks, on a running cluster (``address``) or a local Ray.

Each run is a task with ``num_cpus=1``, ``max_calls=1`` (a fresh worker process per run, as
libsumo wants) and ``max_retries=0`` (nothing is retried silently). The task runs the episode
into a temporary folder on the worker node and returns the record *and the episode files*;
the sweep process writes them into its result folder, so the cluster needs no shared file
system. What the nodes do need: this package installed (same version) and the scenario files
at the paths in the configs (the default scenarios ship inside the repository checkout).

Ray is optional (``pip install 'sumo-uasmpc[ray]'``) and imported only when this backend runs.
"""

from __future__ import annotations

import contextlib
import logging
import tempfile
import time
from pathlib import Path
from typing import Callable, Iterator, Optional, Sequence

from sumo_uasmpc.experiments.worker import THREAD_ENV, RunTask, failed_record

log = logging.getLogger(__name__)


class RayUnavailable(RuntimeError):
    """Ray is not installed, or the cluster cannot be reached."""


def _remote_run(task: RunTask) -> tuple[dict, dict[str, bytes]]:
    """Body of the Ray task: run into a temporary folder, return (record, {file: bytes})."""
    from dataclasses import replace

    from sumo_uasmpc.experiments.worker import execute_run

    with tempfile.TemporaryDirectory(prefix="sumo_uasmpc_ray_") as tmp:
        out = Path(tmp) / task.run_id
        record = execute_run(replace(task, out_dir=str(out)))
        files = {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()} \
            if out.is_dir() else {}
    return record, files


def _first_line(exc: BaseException) -> str:
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    text = lines[0] if lines else ""
    return f"{type(exc).__name__}: {text}"[:500]


@contextlib.contextmanager
def ray_session(address: Optional[str] = None, workers: Optional[int] = None) -> Iterator[None]:
    """Ray, connected: ``address`` a cluster (e.g. ``ray://head:10001`` or ``auto``); None starts
    a local Ray with ``workers`` CPUs (default: the cores). Shut down on exit if started here.
    Raises ``RayUnavailable`` if Ray is missing or cannot be reached."""
    try:
        import ray
    except ImportError as exc:
        raise RayUnavailable(f"the ray backend needs Ray: pip install 'sumo-uasmpc[ray]' ({exc})") from None
    started_here = not ray.is_initialized()
    if started_here:
        kwargs = dict(runtime_env={"env_vars": dict(THREAD_ENV)}, log_to_driver=False, include_dashboard=False,
                      configure_logging=False)
        try:
            if address:
                ray.init(address=address, **kwargs)
            else:
                from sumo_uasmpc.experiments.local import default_workers

                ray.init(num_cpus=workers or default_workers(), **kwargs)
        except Exception as exc:  # noqa: BLE001 - any connection failure is the same to the user
            raise RayUnavailable(f"cannot start or reach Ray at {address or 'local'}: {_first_line(exc)}") from None
    try:
        yield
    finally:
        if started_here:
            ray.shutdown()


def run_ray(
    tasks: Sequence[RunTask],
    on_record: Callable[[dict, dict[str, bytes]], None],
    timeout: Optional[float] = None,
) -> None:
    """Run ``tasks`` as Ray tasks inside a ``ray_session``; ``on_record(record, files)`` is
    called in this process as each finishes. ``timeout`` [s] per run (measured from
    submission when the cluster is saturated; None: no limit)."""
    import ray

    from sumo_uasmpc.experiments.worker import _now

    remote = ray.remote(num_cpus=1, max_calls=1, max_retries=0)(_remote_run)
    pending = {}
    try:
        for task in tasks:
            pending[remote.remote(task)] = (task, _now(), time.perf_counter())
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
            now = time.perf_counter()
            if not done and timeout is not None:
                done = [r for r, (_, _, t0) in pending.items() if now - t0 > timeout]
                for ref in done:
                    ray.cancel(ref, force=True)
            for ref in done:
                task, started, t0 = pending.pop(ref)
                files: dict[str, bytes] = {}
                try:
                    record, files = ray.get(ref)
                except Exception as exc:  # noqa: BLE001 - a dead worker, a cancelled task, ...
                    reason = _first_line(exc)
                    if timeout is not None and now - t0 > timeout:
                        reason = f"timed out after {timeout:g} s (task cancelled)"
                    record = failed_record(task, reason, started, now - t0)
                record.setdefault("timings", {})["process_time_s"] = now - t0
                on_record(record, files)
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
