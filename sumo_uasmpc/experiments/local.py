"""Local backend: one fresh *spawned* worker process per run, at most ``workers`` at a time.

Why a fresh process per run: libsumo keeps its one simulation in process-global state and is
not thread-safe, and a run may leave that state (or CasADi's, torch's) dirty when it fails; a
new process per run costs about a second of imports and rules all of that out. Spawn, not fork:
a forked child would inherit whatever the parent imported or started.

A worker reports its record through a pipe. A worker that dies before reporting (a crash, the
OOM killer, SIGKILL) is recorded as failed with its exit code or signal; a run longer than
``timeout`` is killed and recorded as failed. Nothing is retried. Workers die with the sweep
process (``PR_SET_PDEATHSIG`` on Linux, a parent watchdog elsewhere), so a sweep killed with
SIGKILL leaves no orphan that could finish a run behind the back of the restarted sweep.

Signals: workers ignore SIGINT (they are born with it blocked, then ignore it), so a Ctrl-C in
the terminal, which reaches the whole process group, stops only the sweep process; it kills the
workers, records nothing for them and removes their half-built run folders.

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

log = logging.getLogger(__name__)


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


def _child(task: RunTask, conn: Connection, parent_pid: int) -> None:
    """Entry point of a worker process."""
    from sumo_uasmpc.signals import ignore_interrupts

    ignore_interrupts()
    _die_with_parent(parent_pid)
    from sumo_uasmpc.experiments.worker import execute_run

    record = execute_run(task)
    conn.send(record)
    conn.close()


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
class _Running:
    proc: Any
    conn: Connection
    task: RunTask
    started: str
    t0: float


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
) -> None:
    """Run ``tasks`` in spawned worker processes, ``workers`` (default: the cores) at a time,
    calling ``on_record(record)`` in this process as each finishes (ok or failed).
    ``timeout`` [s] per run (None: no limit). On KeyboardInterrupt the workers are terminated
    and the interrupt propagates (finished runs are already recorded)."""
    from sumo_uasmpc.experiments.worker import _now
    from sumo_uasmpc.signals import block_interrupts
    from sumo_uasmpc.sim.outputs import remove_leftovers

    workers = workers or default_workers()
    ctx = mp.get_context("spawn")
    queue = deque(tasks)
    running: dict[int, _Running] = {}
    try:
        while queue or running:
            while queue and len(running) < workers:
                task = queue.popleft()
                recv, send = ctx.Pipe(duplex=False)
                proc = ctx.Process(target=_child, args=(task, send, os.getpid()),
                                   name=f"sumo-uasmpc-run-{task.run_id}", daemon=True)
                with _thread_env(), block_interrupts():  # see ignore_interrupts
                    proc.start()
                send.close()  # the child holds the only write end: EOF means it died
                running[proc.sentinel] = _Running(proc, recv, task, _now(), time.perf_counter())
            ready = wait([r.conn for r in running.values()] + list(running), timeout=1.0)
            now = time.perf_counter()
            for key, run in list(running.items()):
                record = None
                if run.conn in ready or key in ready:
                    try:
                        if run.conn.poll():
                            record = run.conn.recv()
                    except (EOFError, OSError):
                        record = None
                    if record is None:
                        run.proc.join(5.0)
                        if run.proc.is_alive():  # pipe closed but still alive: not done yet
                            continue
                        record = failed_record(run.task, _death_reason(run.proc.exitcode),
                                               run.started, now - run.t0)
                elif timeout is not None and now - run.t0 > timeout:
                    run.proc.kill()
                    record = failed_record(run.task, f"timed out after {timeout:g} s (worker killed)",
                                           run.started, now - run.t0)
                else:
                    continue
                run.proc.join(5.0)
                if run.proc.is_alive():
                    run.proc.kill()
                    run.proc.join(5.0)
                remove_leftovers(run.task.out_dir, lock=True)  # a worker that died mid-run left them
                run.conn.close()
                del running[key]
                record.setdefault("timings", {})["process_time_s"] = now - run.t0
                on_record(record)
    finally:
        for run in running.values():  # interrupted: no worker outlives the sweep, no half-built run stays
            run.proc.kill()
            run.proc.join(5.0)
            remove_leftovers(run.task.out_dir, lock=True)
