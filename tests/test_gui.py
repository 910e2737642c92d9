"""The live view: episodes in sumo-gui under a private Xvfb, its layers found in its own
screenshots, the same metrics as headless, a closed window, no display."""

from __future__ import annotations

import ctypes
import ctypes.util
import json
import math
import os
import select
import shutil
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from sumo_uasmpc.cli import EXIT_BAD_INPUT, main
from sumo_uasmpc.config import load_config
from sumo_uasmpc.sim.loop import run_episode
from sumo_uasmpc.sumo import gui as live

pytestmark = pytest.mark.sumo

ROOT = Path(__file__).resolve().parent.parent
#: 65 planned steps of the default scenario (6.5 s at 0.1 s) and the final state: the oncoming
#: car is planned around until it passes the ego at step 60
STEPS = ["scenario.time_limit=6.5", "logging.progress=false"]
#: summary entries that are wall-clock measurements, not simulation results
WALL_CLOCK = {"wall_time_s", "real_time_factor", "plan_time_ms_median", "plan_time_ms_p95",
              "predict_time_ms_median"}


# ---------------------------------------------------------------------------- X server


@pytest.fixture(scope="module")
def xvfb():
    """A private Xvfb on a display number it picks itself (``-displayfd``); killed at the end.

    Without Xvfb the tests skip, except where ``SUMO_UASMPC_REQUIRE_XVFB`` is set (``.ci/run``
    sets it after installing Xvfb: CI never skips them)."""
    exe = shutil.which("Xvfb")
    if exe is None:
        if os.environ.get("SUMO_UASMPC_REQUIRE_XVFB"):
            pytest.fail("Xvfb is not installed (apt-get install xvfb) but SUMO_UASMPC_REQUIRE_XVFB is set")
        pytest.skip("Xvfb is not installed (apt-get install xvfb)")
    read, write = os.pipe()
    proc = subprocess.Popen([exe, "-displayfd", str(write), "-screen", "0", "1280x1024x24", "-nolisten", "tcp"],
                            pass_fds=(write,), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.close(write)
    try:
        number = b""
        deadline = time.monotonic() + 30
        while not number.endswith(b"\n"):
            ready, _, _ = select.select([read], [], [], max(0.0, deadline - time.monotonic()))
            chunk = os.read(read, 16) if ready else b""
            if not chunk:
                pytest.fail("Xvfb did not report its display number within 30 s")
            number += chunk
        yield f":{int(number)}"
    finally:
        os.close(read)
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="module")
def env(xvfb, tmp_path_factory):
    """DISPLAY on the private Xvfb and a private expert cache, for the whole module."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DISPLAY", xvfb)
        mp.setenv("SUMO_UASMPC_CACHE", str(tmp_path_factory.mktemp("cache")))
        yield xvfb


class _ClientMessage(ctypes.Structure):
    _fields_ = [("type", ctypes.c_int), ("serial", ctypes.c_ulong), ("send_event", ctypes.c_int),
                ("display", ctypes.c_void_p), ("window", ctypes.c_ulong), ("message_type", ctypes.c_ulong),
                ("format", ctypes.c_int), ("data", ctypes.c_long * 5)]


class _XEvent(ctypes.Union):
    _fields_ = [("xclient", _ClientMessage), ("pad", ctypes.c_long * 24)]  # XEvent is 24 longs


def close_sumo_windows(display: str) -> int:
    """Do what a window manager does when the user clicks the close button of sumo-gui's
    window: send it WM_DELETE_WINDOW. Returns the number of windows asked to close."""
    x = ctypes.CDLL(ctypes.util.find_library("X11"))
    x.XOpenDisplay.restype = ctypes.c_void_p
    x.XOpenDisplay.argtypes = [ctypes.c_char_p]
    x.XDefaultRootWindow.restype = ctypes.c_ulong
    x.XDefaultRootWindow.argtypes = [ctypes.c_void_p]
    x.XInternAtom.restype = ctypes.c_ulong
    x.XInternAtom.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_int]
    ulong_p = ctypes.POINTER(ctypes.c_ulong)
    x.XQueryTree.argtypes = [ctypes.c_void_p, ctypes.c_ulong, ulong_p, ulong_p, ctypes.POINTER(ulong_p),
                             ctypes.POINTER(ctypes.c_uint)]
    x.XFetchName.argtypes = [ctypes.c_void_p, ctypes.c_ulong, ctypes.POINTER(ctypes.c_char_p)]
    x.XSendEvent.argtypes = [ctypes.c_void_p, ctypes.c_ulong, ctypes.c_int, ctypes.c_long, ctypes.POINTER(_XEvent)]
    x.XFlush.argtypes = [ctypes.c_void_p]
    x.XCloseDisplay.argtypes = [ctypes.c_void_p]
    d = x.XOpenDisplay(display.encode())
    assert d, f"cannot open {display}"
    root, parent, children, n = ctypes.c_ulong(), ctypes.c_ulong(), ulong_p(), ctypes.c_uint()
    x.XQueryTree(d, x.XDefaultRootWindow(d), ctypes.byref(root), ctypes.byref(parent), ctypes.byref(children),
                 ctypes.byref(n))
    protocols, delete = x.XInternAtom(d, b"WM_PROTOCOLS", 0), x.XInternAtom(d, b"WM_DELETE_WINDOW", 0)
    sent = 0
    for i in range(n.value):
        name = ctypes.c_char_p()
        if x.XFetchName(d, children[i], ctypes.byref(name)) and name.value and b"SUMO" in name.value:
            ev = _XEvent()
            ev.xclient.type, ev.xclient.window, ev.xclient.format = 33, children[i], 32  # 33: ClientMessage
            ev.xclient.message_type, ev.xclient.data[0] = protocols, delete
            x.XSendEvent(d, children[i], 0, 0, ctypes.byref(ev))
            sent += 1
    x.XFlush(d)
    x.XCloseDisplay(d)
    return sent


# ---------------------------------------------------------------------------- one GUI episode


@pytest.fixture(scope="module")
def gui_run(env, tmp_path_factory):
    """65 steps of the default scenario in sumo-gui, a screenshot every 20 steps, and the
    number of our polygons in the scene after every step (read through TraCI)."""
    import traci

    tmp = tmp_path_factory.mktemp("gui")
    polygons: list[int] = []
    others: list[int] = []

    def count(_index: int, _time: float) -> None:
        ids = traci.polygon.getIDList()
        polygons.append(sum(i.startswith("uasmpc.") for i in ids))
        others.append(sum(not i.startswith("uasmpc.") for i in ids))

    cfg = load_config(None, STEPS)
    t0 = time.perf_counter()
    result = run_episode(cfg, tmp / "run",
                         gui=live.GuiOptions(screenshots=tmp / "shots", screenshot_every=20), on_step=count)
    return dict(cfg=cfg, result=result, shots=tmp / "shots", polygons=polygons, others=others,
                seconds=time.perf_counter() - t0)


def _pixels(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB")).astype(int)


def _near(img: np.ndarray, rgba: tuple[int, ...], tol: int = 10) -> np.ndarray:
    return np.all(np.abs(img - np.array(rgba[:3])) <= tol, axis=-1)


def test_screenshots_show_the_ego_its_plan_and_the_keepout_regions(gui_run):
    assert gui_run["result"].termination == "time_limit"
    shots = sorted(p.name for p in gui_run["shots"].iterdir())
    assert shots == ["step_00000.png", "step_00020.png", "step_00040.png", "step_00060.png"]  # none partial
    img = _pixels(gui_run["shots"] / "step_00020.png")
    h, w, _ = img.shape
    ego, plan = _near(img, live.EGO_RGBA), _near(img, live.PLAN_RGBA)
    # translucent red over the grey road or the white ground: red above green = blue
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    keepout = (r - g > 20) & (np.abs(g - b) <= 6) & (g >= 100)
    counts = {name: int(m.sum()) for name, m in (("ego", ego), ("plan", plan), ("keepout", keepout))}
    assert counts["ego"] > 100 and counts["plan"] > 100 and counts["keepout"] > 1000, counts
    rows, cols = np.nonzero(ego)
    ego_row, ego_col = rows.mean(), cols.mean()
    # the view follows the ego; it drives north (up), the oncoming car's lane is on its left
    assert abs(ego_col - w / 2) < 0.1 * w and abs(ego_row - h / 2) < 0.1 * h, (ego_row, ego_col, h, w)
    rows, cols = np.nonzero(plan)
    assert rows.mean() < ego_row and abs(cols.mean() - ego_col) < 10
    rows, cols = np.nonzero(keepout)
    assert rows.mean() < ego_row and cols.mean() < ego_col - 10


def test_polygons_are_reused_and_removed_every_step(gui_run):
    """One mean path, N ellipses and N keep-out regions per planned agent (the constant-
    velocity forecast has one mode) and one line per plan mode: exactly that many polygons
    are in the scene after each step, however many there were before."""
    result, cfg = gui_run["result"], gui_run["cfg"]
    from sumo_uasmpc.types import Horizon

    n = Horizon.named(cfg.planner.horizon).steps
    planned = result.steps["n_planned"].to_numpy()[: len(gui_run["polygons"])]
    expected = planned * (1 + 2 * n) + cfg.planner.modes
    assert len(gui_run["polygons"]) == 65
    assert gui_run["polygons"] == expected.tolist()
    assert planned[0] == 1 and planned[-1] == 0  # the oncoming car's layers were removed
    assert max(gui_run["others"]) <= 1  # the ego's highlight ring, nothing else


def test_the_gui_run_has_the_headless_metrics(gui_run):
    cfg, gui = gui_run["cfg"], gui_run["result"]
    headless = run_episode(cfg, None)
    keys = set(gui.summary) | set(headless.summary)
    differ = {k: (gui.summary.get(k), headless.summary.get(k)) for k in sorted(keys - WALL_CLOCK)
              if not _same(gui.summary.get(k), headless.summary.get(k))}
    assert not differ
    cols = [c for c in gui.steps.columns if not c.endswith("_ms")]
    assert gui.steps[cols].equals(headless.steps[cols])
    assert gui.agents.equals(headless.agents)
    assert len(gui.steps) == 66 and gui_run["seconds"] < 60


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


# ---------------------------------------------------------------------------- the command line


def test_closing_the_window_ends_a_scenario_folder_run_cleanly(env, tmp_path, capsys):
    """``run --scenario DIR --gui``; the window is closed once the first screenshot exists:
    the episode ends with termination ``closed`` and all its files are complete."""
    shots, out = tmp_path / "shots", tmp_path / "run"
    sent: list[int] = []

    def close_when_drawn() -> None:
        deadline = time.monotonic() + 50
        while time.monotonic() < deadline and not (shots / "step_00005.png").exists():
            time.sleep(0.05)
        sent.append(close_sumo_windows(env))

    closer = threading.Thread(target=close_when_drawn)
    closer.start()
    code = main(["run", "--scenario", str(ROOT / "networks" / "four_way_priority"), "--gui", "--gui-delay", "100",
                 "--gui-screenshots", str(shots), "--gui-screenshot-every", "5", "--set", "scenario.time_limit=10",
                 "--out", str(out), "--quiet"])
    closer.join()
    assert code == 0 and sent == [1]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["termination"] == "closed"
    assert 6 <= summary["steps"] < 101, summary["steps"]
    printed = [line.split() for line in capsys.readouterr().out.splitlines()]
    assert ["termination", "closed"] in printed
    import pandas as pd

    assert len(pd.read_parquet(out / "steps.parquet")) == summary["steps"]
    # --gui-delay 100: five steps between the first two screenshots take at least 0.5 s
    first, second = ((shots / f"step_{i:05d}.png").stat().st_mtime for i in (0, 5))
    assert second - first >= 0.45, second - first
    hidden = [p.name for p in (*out.iterdir(), *shots.iterdir()) if p.name.startswith(".")]
    assert not hidden  # no temporary or partial file left behind


@pytest.mark.parametrize("display", ["", ":987"])
def test_no_display_is_one_line_naming_display_and_xvfb_run(display, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("DISPLAY", display)
    out = tmp_path / "out"
    assert main(["run", "--gui", "--out", str(out), "--quiet"]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "DISPLAY" in err and "xvfb-run" in err, err
    assert not out.exists()


@pytest.mark.parametrize("argv, needle", [
    (["--gui-delay", "50"], "--gui-delay: only valid together with --gui"),
    (["--gui-screenshots", "shots"], "--gui-screenshots: only valid together with --gui"),
    (["--gui", "--gui-delay", "-5"], "--gui-delay"),
    (["--gui", "--gui-screenshot-every", "0"], "--gui-screenshot-every"),
])
def test_bad_gui_flags_exit_2(argv, needle, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["run", *argv, "--out", str(out), "--quiet"]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1, err
    assert not out.exists()
