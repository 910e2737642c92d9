"""Local backend: spawned worker processes, at most ``workers`` at a time, each running up to
``runs_per_worker`` runs one after the other.

Why worker processes: libsumo keeps its one simulation in process-global state and is not
thread-safe. A run closes its simulation when it ends, so the next run of the same process
starts from a clean libsumo; what a process keeps between runs is only its imports and caches
(the compiled keep-out kernels, the spline weights of the tracker), none of which changes a
result (a test runs the same task in a fresh and in a used worker and compares every step).
Reusing a process saves its start-up, about 1.3 s of imports per run (3 s with torch), a fifth
of a constant-velocity run. A run that *fails* may leave libsumo's, CasADi's or torch's state
dirty, so its worker is retired and the next run gets a fresh process; so is a worker that has
run ``runs_per_worker`` runs (bounding any slow growth of its memory). ``runs_per_worker=1``
is a fresh process per run. Spawn, not fork: a forked child would inherit whatever the parent
imported or started.

A worker reports each record through its pipe. A worker that dies before reporting (a crash,
the OOM killer, SIGKILL) is recorded as failed with its exit code or signal; a run longer than
``timeout`` is killed with its worker and recorded as failed. Nothing is retried. Workers die
with the sweep process (``PR_SET_PDEATHSIG`` on Linux, a parent watchdog elsewhere), so a sweep
killed with SIGKILL leaves no orphan that could finish a run behind the back of the restarted
sweep.

Signals: workers ignore SIGINT (they are born with it blocked, then ignore it), so a Ctrl-C in
the terminal, which reaches the whole process group, stops only the sweep process; it kills the
workers, records nothing for their runs and removes their half-built run folders.

This module imports only the standard library at module level: the spawned child imports it
first, before pinning the numeric libraries to one thread.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from typing import Any, Callable, Iterator, Optional, Sequence

from sumo_uasmpc.experiments.worker import THREAD_ENV, RunTask, failed_record
from sumo_uasmpc.signals import block_interrupts

log = logging.getLogger(__name__)

#: Runs a worker process does before it is replaced by a fresh one (see the module docstring).
DEFAULT_RUNS_PER_WORKER = 20


def default_workers() -> int:
    """The usable cores (the affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - macOS
        return max(1, os.cpu_count() or 1)


def _die_with_parent(parent_pid: int) -> None:
    """Make this process exit when the sweep process dies."""
    if sys.platform.startswith("linux"):
        import ctypes

        try:
            libc = ctypes.CDLL("libc.so.6", use_errno=True)
            libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        except OSError:  # pragma: no cover - exotic libc
            pass
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)

    def watch() -> None:  # also covers platforms without prctl
        while True:
            time.sleep(1.0)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=watch, daemon=True, name="parent-watchdog").start()


def _child(conn: Connection, parent_pid: int) -> None:
    """Entry point of a worker process: run each task the sweep sends and send back its
    record, until it sends None (or goes away)."""
    from sumo_uasmpc.signals import ignore_interrupts

    ignore_interrupts()
    _die_with_parent(parent_pid)
    from sumo_uasmpc.experiments.worker import execute_run

    while True:
        try:
            task = conn.recv()
        except EOFError:
            return
        if task is None:
            return
        conn.send(execute_run(task))


@contextlib.contextmanager
def _thread_env() -> Iterator[None]:
    """Spawned children inherit the environment at start: pin their threads from birth."""
    saved = {k: os.environ.get(k) for k in THREAD_ENV}
    os.environ.update(THREAD_ENV)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@dataclass
class _Worker:
    """A worker process, its end of the pipe, how many runs it has been given, and the run it
    is doing now (None: idle)."""

    proc: Any
    conn: Connection
    runs: int = 0
    task: Optional[RunTask] = None
    started: str = ""
    t0: float = 0.0


def _spawn(ctx) -> _Worker:
    mine, theirs = ctx.Pipe(duplex=True)
    proc = ctx.Process(target=_child, args=(theirs, os.getpid()), name="sumo-uasmpc-worker", daemon=True)
    with _thread_env(), block_interrupts():  # see ignore_interrupts
        proc.start()
    theirs.close()  # the child holds the only other end: EOF means it died
    return _Worker(proc, mine)


def _dismiss(worker: _Worker) -> Any:
    """Ask an idle, healthy worker to leave (it exits once it reads the request); returns its
    process, to be joined later so that the sweep does not wait for it now."""
    with contextlib.suppress(OSError):
        worker.conn.send(None)
    worker.conn.close()
    return worker.proc


def _kill(proc: Any) -> None:
    if proc.is_alive():
        proc.kill()
    proc.join(5.0)


def _death_reason(exitcode: Optional[int]) -> str:
    if exitcode is not None and exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        return f"worker process died (killed by {name})"
    return f"worker process died (exit code {exitcode}) before reporting a result"


def run_local(
    tasks: Sequence[RunTask],
    on_record: Callable[[dict], None],
    workers: Optional[int] = None,
    timeout: Optional[float] = None,
    runs_per_worker: int = DEFAULT_RUNS_PER_WORKER,
) -> None:
    """Run ``tasks`` in spawned worker processes, ``workers`` (default: the cores) at a time,
    calling ``on_record(record)`` in this process as each finishes (ok or failed).
    ``timeout`` [s] per run (None: no limit). A worker runs up to ``runs_per_worker`` runs and
    is replaced after a failed one (see the module docstring). On KeyboardInterrupt the
    workers are killed and the interrupt propagates (finished runs are already recorded)."""
    from sumo_uasmpc.experiments.worker import _now
    from sumo_uasmpc.sim.outputs import remove_leftovers

    if runs_per_worker < 1:
        raise ValueError(f"runs_per_worker must be >= 1, got {runs_per_worker}")
    workers = workers or default_workers()
    ctx = mp.get_context("spawn")
    queue = deque(tasks)
    pool: list[_Worker] = []
    leaving: list[Any] = []  # dismissed workers' processes, exiting on their own
    try:
        while queue or any(w.task is not None for w in pool):
            while queue:  # give every idle worker a run, starting workers up to the limit
                for gone in [w for w in pool if w.task is None and not w.proc.is_alive()]:
                    _kill(gone.proc)  # died while idle (killed from outside): replace it
                    gone.conn.close()
                    pool.remove(gone)
                worker = next((w for w in pool if w.task is None), None)
                if worker is None and len(pool) < workers:
                    worker = _spawn(ctx)
                    pool.append(worker)
                if worker is None:
                    break
                task = queue.popleft()
                worker.task, worker.started, worker.t0 = task, _now(), time.perf_counter()
                worker.runs += 1
                try:
                    worker.conn.send(task)
                except OSError:  # it died while idle: its run is recorded as a death below
                    pass
            busy = [w for w in pool if w.task is not None]
            ready = wait([w.conn for w in busy] + [w.proc.sentinel for w in busy], timeout=1.0)
            now = time.perf_counter()
            for worker in busy:
                record, dead = None, False
                if worker.conn in ready or worker.proc.sentinel in ready:
                    try:
                        if worker.conn.poll():
                            record = worker.conn.recv()
                    except (EOFError, OSError):
                        record = None
                    if record is None:
                        worker.proc.join(5.0)
                        if worker.proc.is_alive():  # not done yet
                            continue
                        record, dead = failed_record(worker.task, _death_reason(worker.proc.exitcode),
                                                     worker.started, now - worker.t0), True
                elif timeout is not None and now - worker.t0 > timeout:
                    worker.proc.kill()
                    record, dead = failed_record(worker.task, f"timed out after {timeout:g} s (worker killed)",
                                                 worker.started, now - worker.t0), True
                else:
                    continue
                task, worker.task = worker.task, None
                # a failed run may have left the process's state dirty: a fresh one takes over
                retire = dead or record.get("status") != "ok" or worker.runs >= runs_per_worker
                if dead:
                    _kill(worker.proc)
                    worker.conn.close()
                    remove_leftovers(task.out_dir, lock=True)  # a worker that died mid-run left them
                elif retire:
                    leaving.append(_dismiss(worker))
                if retire:
                    pool.remove(worker)
                record.setdefault("timings", {})["process_time_s"] = now - worker.t0
                on_record(record)
            leaving = [p for p in leaving if p.is_alive()]
        leaving += [_dismiss(w) for w in pool]  # all done: every worker is idle
        pool.clear()
        for proc in leaving:
            proc.join(10.0)
    finally:
        for worker in pool:  # interrupted: no worker outlives the sweep, no half-built run stays
            _kill(worker.proc)
            if worker.task is not None:
                remove_leftovers(worker.task.out_dir, lock=True)
        for proc in leaving:
            _kill(proc)
