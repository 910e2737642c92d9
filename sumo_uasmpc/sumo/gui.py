"""The live view: an episode in sumo-gui, with the planner's layers drawn through TraCI.

This is the only module that knows sumo-gui. ``SumoBridge(..., gui=GuiOptions(...))`` starts
``sumo-gui`` (``LiveView.launch``) instead of libsumo and drives it through the ``traci``
package, whose API is libsumo's; everything else in the bridge stays as it is. Per loop step
``LiveView.draw`` shows what the planner planned with:

* each planned agent's GMM: every mode's mean path (line width by mode probability) and, for
  the planner's top ``planner.modes`` modes, its ellipses at level p drawn for ``alpha Sigma``
  (green, as in the offline renderer ``experiments.render``);
* the keep-out regions of those modes, ellipse (+) overlap rectangle, from the renderer's
  ``keepout_polygon`` with the planner's rectangles (``planning.keepout``; translucent red);
* the ego's planned trajectory, one line per mode (blue; the most likely mode wider);
* the ego itself in orange with a highlight ring, the view tracking it.

sumo-gui facts this module is built around (SUMO 1.28):

* Polygons and POIs are scene decoration: adding, moving and removing them changes nothing in
  the simulation (tested: the summary metrics of a GUI run equal the headless ones exactly).
  Ids are kept in pools per layer and reused with ``polygon.setShape``; ids a step no longer
  needs are removed, so the scene never grows.
* ``gui.screenshot`` is taken during the *next* ``simulationStep`` (the file exists when the
  step returns): it shows the state after that step with the layers drawn before it. It is
  written under a hidden ``.png`` name and renamed once complete, so a folder never holds a
  half-written PNG. It must be taken at the view's own size: at another size sumo-gui rescales
  the view but still draws only what lies within the visible part, and the image is cut.
* sumo-gui's own ``--delay`` (its delay spinner) is per *simulated second* and counts the
  time the TraCI client takes between steps; it would also slow down the warm-up before the
  ego departs. ``GuiOptions.delay_ms`` is therefore applied here, per loop step: ``draw``
  waits until ``delay_ms`` have passed since the previous step's. sumo-gui starts with its
  delay at 0; the spinner can slow the run down further while watching.
* Closing the window ends sumo-gui with exit status 0; the next TraCI call then fails with
  ``FatalTraCIError`` (connection closed) or a socket error. ``window_closed`` tells that
  apart from a crash (non-zero exit status), and the bridge turns it into ``GuiClosed``.
* Without a reachable X display sumo-gui exits at once; ``display_problem`` checks the display
  first (``XOpenDisplay`` through ctypes) so that the user gets one line naming ``DISPLAY`` and
  ``xvfb-run``, not a TraCI connection error.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import io
import logging
import math
import os
import subprocess
import tempfile
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

log = logging.getLogger(__name__)

#: sumo-gui's first (and here only) view.
VIEW = "View #0"
#: RGBA colours of the layers: the renderer's palette; the plan in blue so that it stands out
#: against the orange ego (and so that a test can find each layer in a screenshot).
EGO_RGBA = (242, 142, 43, 255)
AGENT_RGBA = (89, 161, 79, 255)
KEEPOUT_RGBA = (225, 87, 89, 90)
PLAN_RGBA = (31, 90, 200, 255)
ROAD_RGB, SIDEWALK_RGB = "200,200,200", "230,230,230"
#: polygon layers: sumo-gui draws each object at depth = its layer, lanes at 3, lane arrows at
#: 190, vehicles at 340 (``GUIGlObjectTypes.h``): keep-out regions, forecasts and the plan go
#: above the road and below the vehicles, which stay visible.
KEEPOUT_LAYER, FORECAST_LAYER, PLAN_LAYER = 192, 194, 196
#: [m] line widths
MEAN_PATH_WIDTH = (0.1, 0.35)  # at mode probability 0 and 1
ELLIPSE_WIDTH = 0.08
PLAN_WIDTH = (0.25, 0.5)  # other modes, most likely mode
#: [m] radius of the ring around the ego
HIGHLIGHT_RADIUS = 4.0
#: [s] how long a closing sumo-gui may take before it is killed
CLOSE_TIMEOUT = 10.0
#: [s] how long sumo-gui may take to open its TraCI port (it loads the network first)
CONNECT_TIMEOUT = 60

HEADLESS_HINT = "on a headless machine run it under Xvfb: xvfb-run -a sumo-uasmpc run ... --gui"


@dataclass(frozen=True)
class GuiOptions:
    """How the live view runs.

    delay_ms [ms]: at least this long per loop step (0.1 s of simulation), for watching at a
    human pace (0: as fast as the loop runs; the warm-up before the ego departs never waits);
    screenshots: folder for PNG screenshots (None: none), one every ``screenshot_every``
    loop steps, named ``step_<index>.png`` (index = loop step, 0 = the first planned step);
    window: sumo-gui's window size [px], fixed so that screenshots (the view inside the
    window, without menus and toolbars: 890 x 685 px for 900 x 900 here) have a fixed size;
    view_width [m]: the width of the world shown around the ego.
    """

    delay_ms: float = 0.0
    screenshots: Optional[Path] = None
    screenshot_every: int = 10
    window: tuple[int, int] = (900, 900)
    view_width: float = 90.0

    def __post_init__(self) -> None:
        if self.screenshots is not None:
            object.__setattr__(self, "screenshots", Path(self.screenshots))
        if not (self.delay_ms >= 0 and math.isfinite(self.delay_ms)):
            raise ValueError(f"GuiOptions.delay_ms must be >= 0, got {self.delay_ms}")
        if self.screenshot_every < 1:
            raise ValueError(f"GuiOptions.screenshot_every must be >= 1, got {self.screenshot_every}")
        if min(self.window) < 200:
            raise ValueError(f"GuiOptions.window must be at least 200x200 px, got {self.window}")
        if not self.view_width > 0:
            raise ValueError(f"GuiOptions.view_width must be > 0, got {self.view_width}")


def display_problem(display: Optional[str] = None) -> Optional[str]:
    """None if sumo-gui can open the X display ``display`` (default: ``$DISPLAY``), else one
    line saying why, naming DISPLAY and xvfb-run."""
    display = os.environ.get("DISPLAY", "") if display is None else display
    if not display:
        return f"--gui: no X display: DISPLAY is not set; {HEADLESS_HINT}"
    lib = ctypes.util.find_library("X11")
    if lib is None:
        return f"--gui: libX11 is not installed (sumo-gui needs it); {HEADLESS_HINT}"
    x11 = ctypes.CDLL(lib)
    x11.XOpenDisplay.restype = ctypes.c_void_p
    x11.XOpenDisplay.argtypes = [ctypes.c_char_p]
    x11.XCloseDisplay.argtypes = [ctypes.c_void_p]
    handle = x11.XOpenDisplay(display.encode())
    if not handle:
        return f"--gui: cannot open the X display DISPLAY={display!r}; {HEADLESS_HINT}"
    x11.XCloseDisplay(handle)
    return None


class _Pool:
    """Polygon ids of one layer, reused from step to step (``polygon.setShape``); ids not
    needed in a step are removed at its end, so the scene holds at most one step's layers."""

    def __init__(self, kind: str, color: tuple[int, int, int, int], fill: bool, layer: int) -> None:
        self.kind, self.color, self.fill, self.layer = kind, color, fill, layer
        self.alive = 0  # ids f"uasmpc.{kind}.{0..alive-1}" exist in sumo-gui
        self.used = 0  # ids used in the current step

    def put(self, ls: Any, shape: np.ndarray, width: float) -> None:
        pid = f"uasmpc.{self.kind}.{self.used}"
        pts = [(float(x), float(y)) for x, y in shape]
        if self.used < self.alive:
            ls.polygon.setShape(pid, pts)
            if not self.fill:
                ls.polygon.setLineWidth(pid, width)
        else:
            ls.polygon.add(pid, pts, self.color, fill=self.fill, layer=self.layer, lineWidth=width)
            self.alive += 1
        self.used += 1

    def finish(self, ls: Any) -> None:
        for i in range(self.used, self.alive):
            ls.polygon.remove(f"uasmpc.{self.kind}.{i}")
        self.alive, self.used = self.used, 0


@dataclass
class _Shot:
    """A screenshot requested from sumo-gui: written to ``tmp``, renamed to ``final``."""

    tmp: Path
    final: Path


class LiveView:
    """One sumo-gui window for one episode (see the module docstring).

    Used by ``SumoBridge`` only: ``launch`` starts sumo-gui and connects TraCI, ``follow``
    styles and tracks the ego once it is inserted, ``draw`` shows one loop step's layers,
    ``stepped`` finishes screenshots after each simulation step, ``close`` ends sumo-gui.
    """

    def __init__(self, options: GuiOptions) -> None:
        self.options = options
        self._proc: Optional[subprocess.Popen] = None
        self._log: Optional[Any] = None  # sumo-gui's stderr (a temporary file)
        self._pools = {
            "keepout": _Pool("keepout", KEEPOUT_RGBA, True, KEEPOUT_LAYER),
            "ellipse": _Pool("ellipse", AGENT_RGBA, False, FORECAST_LAYER),
            "mean": _Pool("mean", AGENT_RGBA, False, FORECAST_LAYER),
            "plan": _Pool("plan", PLAN_RGBA, False, PLAN_LAYER),
        }
        self._tmp: Optional[tempfile.TemporaryDirectory] = None  # the view settings file
        self._draws = 0  # loop steps drawn
        self._drawn_at: Optional[float] = None  # [s] time.monotonic() at the previous step's draw
        self._shots: list[_Shot] = []

    # ------------------------------------------------------------------ process

    def command(self, sumo_command: Sequence[str]) -> list[str]:
        """``sumo_command`` (``SumoRun.command()``: the ``sumo`` binary and the project's
        options) with sumo-gui as the binary and its window options added."""
        from sumo_uasmpc.sumo.runtime import sumo_binary

        w, h = self.options.window
        return [str(sumo_binary("sumo-gui")), *sumo_command[1:],
                "--start", "true", "--quit-on-end", "true",  # run at once, close when TraCI closes
                "--window-size", f"{w},{h}", "--window-pos", "0,0",
                "--delay", "0",  # the pace is kept by draw (see the module docstring)
                "--gui-settings-file", str(self._settings_file())]

    def _settings_file(self) -> Path:
        """sumo-gui's view settings (written once per view into a temporary folder): a white
        background with light grey roads as in the offline renderer, on which the layers'
        colours stand out, and vehicles drawn as car shapes."""
        if self._tmp is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="sumo_uasmpc_gui_")
        path = Path(self._tmp.name) / "view.xml"
        root = ET.Element("viewsettings")
        scheme = ET.SubElement(root, "scheme", name="sumo-uasmpc")
        ET.SubElement(scheme, "background", backgroundColor="white", showGrid="0")
        roads = ET.SubElement(ET.SubElement(scheme, "edges", laneEdgeMode="0"), "colorScheme", name="uniform")
        # the entries of sumo-gui's "uniform" lane scheme, by name; only the road colours change
        for name, color in (("road", ROAD_RGB), ("sidewalk", SIDEWALK_RGB), ("bike lane", "192,66,44"),
                            ("green verge", "0,0,0,0"), ("waterway", "150,200,200"),
                            ("no passenger", "92,92,92"), ("closed", "red"), ("connector", "green")):
            ET.SubElement(roads, "entry", color=color, name=name)
        junctions = ET.SubElement(ET.SubElement(scheme, "junctions", junctionMode="0"), "colorScheme",
                                  name="uniform")
        for name, color in (("", ROAD_RGB), ("waterway", "150,200,200"), ("railway", "0,0,0,0")):
            ET.SubElement(junctions, "entry", color=color, **({"name": name} if name else {}))
        ET.SubElement(scheme, "vehicles", vehicleQuality="2")  # simple shapes, not triangles
        ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)
        return path

    def launch(self, sumo_command: Sequence[str]) -> Any:
        """Start sumo-gui, connect TraCI to it and return the ``traci`` module (its default
        connection is this sumo-gui). Raises ``RuntimeError`` with one line on failure."""
        problem = display_problem()
        if problem is not None:
            raise RuntimeError(problem)
        import traci  # only here: headless runs use libsumo
        from sumolib.miscutils import getFreeSocketPort

        from sumo_uasmpc.sumo.runtime import sumo_home

        port = getFreeSocketPort()
        cmd = self.command(sumo_command) + ["--remote-port", str(port)]
        self._log = tempfile.TemporaryFile(mode="w+", prefix="sumo-gui-")
        env = dict(os.environ, SUMO_HOME=str(sumo_home()))
        self._proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=self._log, env=env)
        try:
            # one process: traci.start would launch a new sumo-gui for every failed attempt
            with contextlib.redirect_stdout(io.StringIO()):  # traci prints each retry
                traci.init(port, numRetries=CONNECT_TIMEOUT, label="default", proc=self._proc)
        except Exception as exc:
            self._kill()
            reason = self._last_error() or exc
            self._cleanup()
            raise RuntimeError(f"sumo-gui did not start: {reason}") from exc
        return traci

    def window_closed(self, exc: BaseException) -> bool:
        """True if ``exc`` (raised by a TraCI call) means the user closed the window: the
        connection is gone and sumo-gui ended with status 0."""
        from traci.exceptions import FatalTraCIError

        if not isinstance(exc, (FatalTraCIError, ConnectionError)) or self._proc is None:
            return False
        try:
            return self._proc.wait(timeout=CLOSE_TIMEOUT) == 0
        except subprocess.TimeoutExpired:
            return False

    def close(self, ls: Any) -> None:
        """Close TraCI and end sumo-gui (killed if it does not quit within CLOSE_TIMEOUT)."""
        try:
            ls.close(wait=False)
        except Exception as exc:  # the window may be gone already
            log.debug("traci.close(): %s", exc)
        if self._proc is not None:
            try:
                self._proc.wait(timeout=CLOSE_TIMEOUT)
            except subprocess.TimeoutExpired:
                log.warning("sumo-gui did not quit within %.0f s: killed", CLOSE_TIMEOUT)
                self._kill()
        self._cleanup()

    def _cleanup(self) -> None:
        """Finish or drop the pending screenshots, log sumo-gui's messages, remove the
        temporary files (sumo-gui has ended)."""
        self._finish_shots()
        for shot in self._shots:  # requested for a step that never ran
            shot.tmp.unlink(missing_ok=True)
        self._shots = []
        if self._log is not None:
            self._log.seek(0)
            text = self._log.read().strip()
            if text:
                log.debug("sumo-gui: %s", text)
            self._log.close()
            self._log = None
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def _kill(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            self._proc.kill()
            self._proc.wait()

    def _last_error(self) -> str:
        """The last error line sumo-gui wrote to stderr ("" if none: it shows most errors in
        its own message window, which is gone with it)."""
        if self._log is None:
            return ""
        self._log.seek(0)
        errors = [ln.strip() for ln in self._log.read().splitlines() if "error" in ln.lower()]
        return errors[-1] if errors else ""

    # ------------------------------------------------------------------ drawing

    def follow(self, ls: Any, ego_id: str) -> None:
        """Colour and highlight the ego, track it and zoom to ``view_width`` (once, after
        the ego is inserted)."""
        ls.vehicle.setColor(ego_id, EGO_RGBA)
        # a translucent ring that moves with the ego (sumo-gui keeps it until the run ends)
        ls.vehicle.highlight(ego_id, EGO_RGBA[:3] + (110,), HIGHLIGHT_RADIUS)
        ls.gui.trackVehicle(VIEW, ego_id)
        # the visible width is inversely proportional to the zoom [%]; what 100 % shows depends
        # on the network's extent and the window's aspect ratio, so it is measured
        ls.gui.setZoom(VIEW, 100.0)
        (x0, _), (x1, _) = ls.gui.getBoundary(VIEW)
        ls.gui.setZoom(VIEW, 100.0 * (x1 - x0) / self.options.view_width)

    def draw(self, ls: Any, obs: Any, agents: Sequence[Any], predictions: Sequence[Any], plan: Any,
             planner: Any) -> None:
        """Show one loop step: ``agents`` (AgentState) are the agents the planner planned
        around and ``predictions`` (GMMPrediction) theirs, ``plan`` the Plan, ``planner`` has
        the planner's ``p``, ``alpha`` and ``modes`` (e.g. ``config.PlannerConfig``)."""
        from sumo_uasmpc.experiments.render import ellipse_points, keepout_polygon
        from sumo_uasmpc.planning.collision import chi2_radius
        from sumo_uasmpc.planning.keepout import overlap_geometry

        pools = self._pools
        radius = chi2_radius(planner.p)
        ego = obs.ego
        for agent, pred in zip(agents, predictions):
            w0, w1 = MEAN_PATH_WIDTH
            for j in range(pred.num_modes):
                path = np.vstack([agent.position[None, :], pred.means[j]])
                pools["mean"].put(ls, path, w0 + (w1 - w0) * float(pred.weights[j]))
            top = pred.top_modes(planner.modes)
            # the planner's overlap rectangles (planning.keepout), in the world frame
            ref_h = plan.reference_headings
            frame = planner.keepout_frame if ref_h is not None and len(ref_h) == top.steps else "current"
            half, angle = overlap_geometry(frame, ego.length, ego.width, ego.heading, ref_h, agent.length,
                                           agent.width, agent.heading, agent.position, top.means, top.dt)
            covs = planner.alpha * top.covs
            for j in range(top.num_modes):
                for k in range(top.steps):
                    ell = ellipse_points(top.means[j, k], covs[j, k], radius)
                    pools["ellipse"].put(ls, np.vstack([ell, ell[:1]]), ELLIPSE_WIDTH)
                    pools["keepout"].put(ls, keepout_polygon(top.means[j, k], covs[j, k], radius, half[j, k],
                                                             float(angle[j, k])), 0.0)
        best = int(np.argmax(plan.mode_weights))
        for j in range(plan.positions.shape[0]):  # the most likely mode last: drawn on top
            if j != best:
                pools["plan"].put(ls, plan.positions[j], PLAN_WIDTH[0])
        pools["plan"].put(ls, plan.positions[best], PLAN_WIDTH[1])
        for pool in pools.values():
            pool.finish(ls)
        self._request_shot(ls)
        self._draws += 1
        self._keep_pace()

    def _keep_pace(self) -> None:
        """Wait until ``delay_ms`` have passed since the previous step was drawn."""
        if self.options.delay_ms > 0 and self._drawn_at is not None:
            wait = self._drawn_at + 1e-3 * self.options.delay_ms - time.monotonic()
            if wait > 0:
                time.sleep(wait)
        self._drawn_at = time.monotonic()

    # ------------------------------------------------------------------ screenshots

    def _request_shot(self, ls: Any) -> None:
        opts = self.options
        if opts.screenshots is None or self._draws % opts.screenshot_every:
            return
        opts.screenshots.mkdir(parents=True, exist_ok=True)
        name = f"step_{self._draws:05d}.png"
        # sumo-gui picks the format from the suffix: the temporary name must end in .png
        tmp = opts.screenshots / f".{name[:-4]}.partial.png"
        ls.gui.screenshot(VIEW, str(tmp))  # at the view's own size (see the module docstring)
        self._shots.append(_Shot(tmp, opts.screenshots / name))

    def stepped(self) -> None:
        """After a simulation step: move the screenshots sumo-gui has written into place."""
        if self._shots:
            self._finish_shots()

    def _finish_shots(self) -> None:
        pending = []
        for shot in self._shots:
            if _complete_png(shot.tmp):
                os.replace(shot.tmp, shot.final)
            else:
                pending.append(shot)
        self._shots = pending


def _complete_png(path: Path) -> bool:
    """True if ``path`` is a PNG file that ends with its IEND chunk (fully written)."""
    try:
        with open(path, "rb") as f:
            head = f.read(8)
            f.seek(-12, os.SEEK_END)
            tail = f.read(12)
    except OSError:
        return False
    return head == b"\x89PNG\r\n\x1a\n" and tail[4:8] == b"IEND"
