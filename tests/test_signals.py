"""SIGINT and SIGTERM: a signal stops the work with 130 / 143 and one line, never changes a result.

* A signal that lands inside an IPOPT solve: with an ordinary Python handler IPOPT swallows the
  exception and reports ``NonIpopt_Exception_Thrown`` (what the planner would record as a
  solver failure); with ``signals.handled`` the solve is undisturbed and the signal is pending
  for the loop's next check.
* ``run`` stopped mid-episode: exit 130 / 143, no folder (or the previous run intact), nothing
  left behind; a sweep stopped with Ctrl-C (sent to its whole process group, as a terminal does)
  keeps every finished run, leaves no half-built run, and resumes.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent
DEFAULT = str(ROOT / "configs" / "default.yaml")

#: A solve of about a second (IPOPT on a 20000-variable NLP), with SIGINT 50 ms into it.
SOLVE_SCRIPT = textwrap.dedent('''
    import contextlib, json, os, signal, sys, threading
    import casadi as ca
    from sumo_uasmpc import signals

    n = 20000
    x = ca.SX.sym("x", n)
    nlp = {"x": x, "f": ca.sumsqr(x - 1) + ca.sum1(ca.sin(x) ** 4), "g": x[0:n - 1:2] * x[1:n:2]}
    solver = ca.nlpsol("s", "ipopt", nlp, {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes",
                                            "ipopt.tol": 1e-14, "ipopt.max_iter": 3000})

    class Raised(Exception):
        pass

    def raising(signum, frame):
        raise Raised()

    if sys.argv[1] == "plain":
        signal.signal(signal.SIGINT, raising)
    out = {}
    with signals.handled() if sys.argv[1] == "handled" else contextlib.nullcontext():
        threading.Timer(0.05, os.kill, (os.getpid(), signal.SIGINT)).start()
        try:
            solver(x0=0, lbg=-1, ubg=1)
            out["escaped"] = False
        except Raised:
            out["escaped"] = True
        out["status"] = solver.stats()["return_status"]
        out["pending"] = signals.pending()
        try:
            signals.raise_pending()
            out["raised"] = None
        except signals.Interrupted as exc:
            out["raised"] = exc.signum
    print(json.dumps(out))
''')


def _solve(mode: str) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, "-c", SOLVE_SCRIPT, mode], capture_output=True, text=True, env=env,
                          cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_ipopt_swallows_an_interrupt_raised_inside_a_solve():
    """What the issue saw, reproduced: the interrupt vanishes into a solver failure."""
    plain = _solve("plain")
    assert plain == {"escaped": False, "status": "NonIpopt_Exception_Thrown", "pending": None, "raised": None}


def test_a_signal_inside_a_solve_is_deferred_to_the_next_check():
    handled = _solve("handled")
    assert handled["status"] == "Solve_Succeeded" and not handled["escaped"]
    assert handled["pending"] == signal.SIGINT and handled["raised"] == signal.SIGINT


def test_exit_status_and_message_of_the_signals():
    from sumo_uasmpc.signals import Interrupted, exit_status

    assert exit_status(signal.SIGINT) == 130 and exit_status(signal.SIGTERM) == 143
    exc = Interrupted(signal.SIGTERM)
    assert isinstance(exc, KeyboardInterrupt) and not isinstance(exc, Exception) and "SIGTERM" in str(exc)


# --- real episodes, stopped --------------------------------------------------------------------------


def _stop_mid_episode(argv: list[str], sig: int, env: dict, after_sim_s: float = 1.0,
                      total_s: int = 30) -> tuple[int, str]:
    """Start ``run`` (progress bar on), send ``sig`` once the episode has run ``after_sim_s``
    simulated seconds; return (exit status, stderr)."""
    proc = subprocess.Popen([sys.executable, "-m", "sumo_uasmpc", "run", *argv], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    os.set_blocking(proc.stderr.fileno(), False)
    buf = b""
    t0 = time.time()
    try:
        while proc.poll() is None and time.time() - t0 < 240:
            buf += proc.stderr.read() or b""
            done = [float(v) for v in re.findall(rb"\| ([0-9.]+)/%d sim s" % total_s, buf)]
            if done and done[-1] >= after_sim_s:
                proc.send_signal(sig)
                break
            time.sleep(0.01)
        assert proc.poll() is None, "the episode ended before the signal: " + buf.decode(errors="replace")
        proc.wait(120)
    finally:
        if proc.poll() is None:
            proc.kill()
    os.set_blocking(proc.stderr.fileno(), True)
    buf += proc.stderr.read() or b""
    return proc.returncode, buf.decode(errors="replace")


def _last_line(stderr: str) -> str:
    return [ln for ln in re.split(r"[\r\n]", stderr) if ln.strip()][-1]


@pytest.mark.sumo
@pytest.mark.parametrize("after", [0.5, 2.0])
def test_sigint_mid_episode_exits_130_and_writes_nothing(after, tmp_path):
    out = tmp_path / "run"
    env = dict(os.environ, SUMO_UASMPC_CACHE=str(tmp_path / "cache"), TMPDIR=str(tmp_path))
    code, stderr = _stop_mid_episode([DEFAULT, "--set", "scenario.time_limit=30", "--out", str(out)],
                                     signal.SIGINT, env, after_sim_s=after)
    assert code == 130, stderr
    assert "Traceback" not in stderr
    assert _last_line(stderr) == f"interrupted by SIGINT: nothing was written ({out} is as it was)"
    # no folder, no half-built one beside it, no lock, nothing in the temporary folder
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache"]


@pytest.mark.sumo
def test_sigterm_mid_episode_exits_143_and_keeps_the_previous_run(tmp_path):
    out = tmp_path / "run"
    env = dict(os.environ, SUMO_UASMPC_CACHE=str(tmp_path / "cache"))
    first = subprocess.run([sys.executable, "-m", "sumo_uasmpc", "run", DEFAULT, "--set", "scenario.time_limit=2",
                            "--quiet", "--out", str(out)], cwd=ROOT, env=env, capture_output=True, text=True,
                           timeout=300)
    assert first.returncode == 0, first.stderr
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    code, stderr = _stop_mid_episode([DEFAULT, "--set", "scenario.time_limit=30", "--seed", "5", "--force",
                                      "--out", str(out)], signal.SIGTERM, env, after_sim_s=1.0)
    assert code == 143, stderr
    assert "Traceback" not in stderr and _last_line(stderr).startswith("interrupted by SIGTERM: ")
    assert {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache", "run"]


def _records(out: Path) -> dict[str, dict]:
    return {p.parent.name: json.loads(p.read_text()) for p in (out / "runs").glob("*/record.json")}


@pytest.mark.sumo
@pytest.mark.slow
def test_ctrl_c_mid_sweep_keeps_finished_runs_and_resumes(tmp_path):
    spec = {"name": "sig", "base": DEFAULT, "set": {"scenario.time_limit": 6, "logging.predictions": False},
            "grid": {"seed": [0, 1, 2, 3]}}
    path = tmp_path / "sig.yaml"
    path.write_text(yaml.safe_dump(spec))
    out = tmp_path / "out"
    env = dict(os.environ, SUMO_UASMPC_CACHE=str(tmp_path / "cache"))
    cmd = [sys.executable, "-m", "sumo_uasmpc", "sweep", str(path), "--workers", "2", "--out", str(out), "--quiet"]
    # its own session: Ctrl-C in a terminal reaches the whole process group, workers included
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        t0 = time.time()
        while len(_records(out)) < 2 and proc.poll() is None and time.time() - t0 < 300:
            time.sleep(0.05)
        assert proc.poll() is None, proc.communicate()
        finished = _records(out)
        os.killpg(proc.pid, signal.SIGINT)
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr, stderr
    assert _last_line(stderr) == (f"interrupted by SIGINT: every finished run is kept in {out}/; "
                                  "run the same command again to resume")
    kept = _records(out)
    assert 2 <= len(kept) < 4 and all(kept[i] == r for i, r in finished.items())
    assert all(r["status"] == "ok" for r in kept.values()), "a signal never becomes a failed run"
    # no half-built run: every run folder has its record, nothing hidden but the sweep's lock
    assert {p.name for p in (out / "runs").iterdir()} == set(kept)
    assert [p.name for p in out.rglob(".*")] == [".lock"]

    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert f"({len(kept)} already finished, {4 - len(kept)} run now)" in done.stdout
    records = _records(out)
    assert len(records) == 4 and all(records[i] == r for i, r in kept.items())


def _wait_for(predicate, timeout: float, what: str, proc: subprocess.Popen) -> None:
    t0 = time.time()
    while not predicate():
        assert proc.poll() is None, f"ended before {what}: " + proc.communicate()[1]
        assert time.time() - t0 < timeout, f"timed out waiting for {what}"
        time.sleep(0.02)


@pytest.mark.sumo
def test_sigint_mid_dataset_exits_130_and_leaves_no_temporary_files(tmp_path):
    out = tmp_path / "data"
    env = dict(os.environ, TMPDIR=str(tmp_path / "systmp"))
    (tmp_path / "systmp").mkdir()
    proc = subprocess.Popen([sys.executable, "-m", "sumo_uasmpc", "dataset", "--scenarios", "four_way_priority:left",
                             "--seeds", "0-1", "--densities", "400", "--duration", "60", "--quiet", "--out", str(out)],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        # once the first source is being simulated (its temporary folder holds its generated scenario)
        _wait_for(lambda: list(out.glob(".work-*/**/*.rou.xml")), 120, "the first source's traffic", proc)
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr and _last_line(stderr) == "interrupted by SIGINT: stopped"
    assert not list(out.glob(".*")), "no work folder, temporary shard or lock remains"
    assert not list((tmp_path / "systmp").iterdir()), "nothing in the system's temporary folder"


def test_a_signal_inside_a_deferred_block_is_raised_after_it():
    from sumo_uasmpc import signals

    steps = []
    with pytest.raises(signals.Interrupted) as stopped:
        with signals.handled():
            with signals.deferred():  # e.g. the old run moved aside, the new one not yet in place
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(0.05)  # the handler has run by now
                steps.append(signals.pending())
            steps.append("after the block")
            signals.raise_pending()
    assert steps == [signal.SIGTERM, "after the block"] and stopped.value.signum == signal.SIGTERM
