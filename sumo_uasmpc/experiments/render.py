"""Top-down scene figures and animations of a recorded run (like the paper's Figures 1 and 3).

Drawn from a run folder's files (``steps.parquet``, ``agents.parquet``, ``predictions.parquet``,
``plans.parquet``, ``config.yaml``) and its network (read with sumolib, never libsumo):

* lanes (grey, from the lane shapes and widths), the ego's past path;
* the ego (orange) and the observed agents (green; VRUs purple) as oriented footprints;
* each agent's GMM: every mode's mean path (line width by mode probability) and its covariance
  ellipses at the planner's level p, drawn for ``alpha * Sigma`` (what the planner plans with);
* the keep-out regions of the planner's top ``planner.modes`` modes: the ellipse (+) the overlap
  rectangle R (axis-aligned in the ego frame), which the ego centre must stay out of (red);
* the planned ego trajectory of every mode (orange dashed).

Without ``predictions.parquet`` (``logging.predictions: false``) only lanes, footprints and the
path are drawn. Matplotlib runs on the Agg backend; GIFs use ``PillowWriter``.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np
import pandas as pd

log = logging.getLogger(__name__)

#: [m] half-width of the view around the ego.
VIEW_HALF_WIDTH = 45.0
EGO_COLOR, AGENT_COLOR, VRU_COLOR, KEEPOUT_COLOR = "#f28e2b", "#59a14f", "#b07aa1", "#e15759"


class RenderError(ValueError):
    """A run folder that cannot be rendered (missing files, step out of range); one line."""


@dataclass(frozen=True)
class RunLog:
    """A recorded run read back: the tables (see ``sumo_uasmpc.sim.recorder``), the resolved config
    (dict), and the lanes as ``(id, shape (P, 2) [m], width [m], pedestrian_only)``."""

    folder: Path
    steps: pd.DataFrame
    agents: pd.DataFrame
    predictions: Optional[pd.DataFrame]
    plans: Optional[pd.DataFrame]
    config: dict
    lanes: tuple

    @property
    def alpha(self) -> float:
        return float(self.config.get("planner", {}).get("alpha", 1.0))

    @property
    def p(self) -> float:
        return float(self.config.get("planner", {}).get("p", 0.95))

    @property
    def modes(self) -> int:
        return int(self.config.get("planner", {}).get("modes", 3))

    @property
    def keepout_frame(self) -> str:
        return str(self.config.get("planner", {}).get("keepout_frame", "path"))


def _lanes(net_file: Optional[str]) -> tuple:
    if not net_file or not Path(net_file).is_file():
        log.warning("network %s not found: drawing without lanes", net_file)
        return ()
    from sumo_uasmpc.scenarios import load_network

    net = load_network(net_file)
    out = []
    for edge in net.getEdges(withInternal=True):
        for lane in edge.getLanes():
            allowed = set(lane.getPermissions() or ())
            out.append((lane.getID(), np.asarray(lane.getShape(), dtype=float), float(lane.getWidth()),
                        bool(allowed) and allowed <= {"pedestrian"}))
    return tuple(out)


#: Columns ``draw_scene`` reads from a run's tables.
_NEEDED = {"steps.parquet": ("t", "x", "y", "heading", "speed", "length", "width"),
           "agents.parquet": ("t", "agent_id", "x", "y", "heading", "length", "width", "vclass"),
           "predictions.parquet": ("t", "agent_id", "modes", "steps", "dt", "weights", "means", "covs"),
           "plans.parquet": ("t", "modes", "points", "positions")}


def _table(path: Path) -> pd.DataFrame:
    """A run's Parquet table; ``RenderError`` naming the file if it is damaged or lacks a column."""
    try:
        frame = pd.read_parquet(path)
    except Exception as exc:  # noqa: BLE001 - pyarrow raises many types for a damaged file
        raise RenderError(f"{path}: not a readable Parquet table ({type(exc).__name__}: "
                          f"{' '.join(str(exc).split())[:200]})") from None
    missing = [c for c in _NEEDED.get(path.name, ()) if c not in frame.columns]
    if missing:
        raise RenderError(f"{path}: column {missing[0]} missing: not a table written by `run`")
    return frame


def _mapping(path: Path) -> dict:
    """A run's YAML file as a mapping ({} if absent); ``RenderError`` naming it if damaged."""
    from sumo_uasmpc.config.yamlfile import read_mapping

    if not path.is_file():
        return {}
    return read_mapping(path, lambda msg: RenderError(f"{path}: {msg}"))


def load_run(folder: Path | str) -> RunLog:
    """Read a run folder; raises ``RenderError`` (one line naming the file) if ``steps.parquet``,
    ``agents.parquet`` or ``config.yaml`` is missing, or any file is damaged."""
    folder = Path(folder)
    for name in ("steps.parquet", "agents.parquet", "config.yaml"):
        if not (folder / name).is_file():
            raise RenderError(f"{folder / name}: missing (not a run folder written by `run` or `sweep`)")
    cfg = _mapping(folder / "config.yaml")
    # the resolved scenario: scenario.yaml; folders of earlier versions kept it in config.yaml
    scenario = _mapping(folder / "scenario.yaml") or cfg.get("resolved_scenario") or {}
    preds = folder / "predictions.parquet"
    plans = folder / "plans.parquet"
    if not preds.is_file():
        log.warning("%s: no predictions.parquet (logging.predictions was off): drawing without forecasts", folder)
    steps = _table(folder / "steps.parquet")
    if steps.empty:
        raise RenderError(f"{folder / 'steps.parquet'}: the run recorded no step")
    for section, key in (("planner", "alpha"), ("planner", "p"), ("planner", "modes")):
        try:
            value = cfg.get(section, {}).get(key, 1)
            if not math.isfinite(float(value)):
                raise ValueError(value)
        except (AttributeError, TypeError, ValueError):
            raise RenderError(f"{folder / 'config.yaml'}: {section}.{key}: not a number") from None
    return RunLog(
        folder=folder,
        steps=steps,
        agents=_table(folder / "agents.parquet"),
        predictions=_table(preds) if preds.is_file() else None,
        plans=_table(plans) if plans.is_file() else None,
        config=cfg,
        lanes=_lanes(scenario.get("net_file") if isinstance(scenario, dict) else None),
    )


def ellipse_points(mean: np.ndarray, cov: np.ndarray, radius: float, n: int = 48) -> np.ndarray:
    """(n, 2) [m] boundary of ``{x : (x - mean)' cov^-1 (x - mean) <= radius^2}``; mean (2,), cov (2, 2)."""
    theta = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    chol = np.linalg.cholesky(cov)
    return mean + radius * (np.stack([np.cos(theta), np.sin(theta)], axis=1) @ chol.T)


def keepout_polygon(mean: np.ndarray, cov: np.ndarray, radius: float, half: tuple[float, float],
                    angle: float, n: int = 48) -> np.ndarray:
    """(M, 2) [m] convex boundary of the keep-out region ``E (+) R`` around one predicted agent
    position: E the level-p ellipse (``radius = sqrt(chi2.ppf(p, 2))``), R the overlap rectangle
    of half-extents ``half`` [m] whose axes point at ``angle`` [rad] (``planning.keepout``:
    the reference's heading at that step, or the ego's current one). Both are convex, so the
    Minkowski sum is the convex hull of the pairwise vertex sums."""
    from scipy.spatial import ConvexHull

    ell = ellipse_points(mean, cov, radius, n)
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    corners = np.array([[sx * half[0], sy * half[1]] for sx in (-1, 1) for sy in (-1, 1)]) @ rot.T
    pts = (ell[:, None, :] + corners[None, :, :]).reshape(-1, 2)
    return pts[ConvexHull(pts).vertices]


def _rows_at(frame: Optional[pd.DataFrame], t: float) -> pd.DataFrame:
    if frame is None or frame.empty:
        return pd.DataFrame()
    return frame[np.isclose(frame["t"].to_numpy(), t, atol=1e-6)]


def draw_scene(ax: Any, run: RunLog, step: int) -> list:
    """Draw step ``step`` (row index of ``steps``) of ``run`` on ``ax``; returns the artists
    that depend on the step (lanes are drawn once per axes by ``_draw_lanes``)."""
    from matplotlib.patches import Ellipse, Polygon as MplPolygon

    from sumo_uasmpc.metrics.geometry import footprint_corners
    from sumo_uasmpc.planning.collision import chi2_radius
    from sumo_uasmpc.planning.keepout import overlap_geometry

    ego = run.steps.iloc[step]
    t = float(ego["t"])
    artists: list = []
    past = run.steps.iloc[: step + 1]
    artists += ax.plot(past["x"], past["y"], color=EGO_COLOR, lw=1.0, alpha=0.6, zorder=3)
    agents = _rows_at(run.agents, t)
    radius = chi2_radius(run.p)

    preds = _rows_at(run.predictions, t)
    by_agent = {a.agent_id: a for a in agents.itertuples()}
    plan = _rows_at(run.plans, t)
    ego_heading = float(ego["heading"])
    ref_headings = None
    if not plan.empty and "reference_headings" in plan.columns and len(plan.iloc[0]["reference_headings"]):
        ref_headings = np.asarray(plan.iloc[0]["reference_headings"], dtype=float)
    for row in preds.itertuples():
        k, n = int(row.modes), int(row.steps)
        w = np.asarray(row.weights, dtype=float)
        means = np.asarray(row.means, dtype=float).reshape(k, n, 2)
        covs = run.alpha * np.asarray(row.covs, dtype=float).reshape(k, n, 2, 2)
        agent = by_agent.get(row.agent_id)
        top = set(np.argsort(-w, kind="stable")[: run.modes].tolist())
        if agent is not None:  # the planner's overlap rectangles (planning.keepout), world frame
            frame = run.keepout_frame if ref_headings is not None and len(ref_headings) == n else "current"
            half, rect_angle = overlap_geometry(frame, float(ego["length"]), float(ego["width"]), ego_heading,
                                           ref_headings, agent.length, agent.width, agent.heading,
                                           np.array([agent.x, agent.y]), means, float(row.dt))
        for j in range(k):
            start = np.array([[agent.x, agent.y]]) if agent is not None else means[j, :1]
            path = np.vstack([start, means[j]])
            artists += ax.plot(path[:, 0], path[:, 1], color=AGENT_COLOR, lw=0.6 + 2.4 * w[j],
                               alpha=0.9, zorder=4)
            for kk in range(n):
                vals, vecs = np.linalg.eigh(covs[j, kk])
                angle = math.degrees(math.atan2(vecs[1, 1], vecs[0, 1]))
                e = Ellipse(means[j, kk], 2 * radius * math.sqrt(vals[1]), 2 * radius * math.sqrt(vals[0]),
                            angle=angle, fill=False, ec=AGENT_COLOR, lw=0.6, alpha=0.7, zorder=4)
                ax.add_patch(e)
                artists.append(e)
                if j in top and agent is not None:
                    poly = keepout_polygon(means[j, kk], covs[j, kk], radius, half[j, kk], float(rect_angle[j, kk]))
                    patch = MplPolygon(poly, closed=True, fc=KEEPOUT_COLOR, ec="none", alpha=0.07, zorder=2)
                    ax.add_patch(patch)
                    artists.append(patch)

    for a in agents.itertuples():
        corners = footprint_corners(a.x, a.y, a.heading, a.length, a.width)
        color = VRU_COLOR if a.vclass in ("pedestrian", "bicycle", "motorcycle") else AGENT_COLOR
        patch = MplPolygon(corners, closed=True, fc=color, ec="k", lw=0.6, zorder=5)
        ax.add_patch(patch)
        artists.append(patch)

    for row in plan.itertuples():
        pos = np.asarray(row.positions, dtype=float).reshape(int(row.modes), int(row.points), 2)
        for j in range(pos.shape[0]):
            artists += ax.plot(pos[j, :, 0], pos[j, :, 1], ls="--", marker=".", ms=3, color=EGO_COLOR,
                               lw=1.2, zorder=6)
    corners = footprint_corners(ego["x"], ego["y"], ego["heading"], ego["length"], ego["width"])
    patch = MplPolygon(corners, closed=True, fc=EGO_COLOR, ec="k", lw=0.8, zorder=7)
    ax.add_patch(patch)
    artists.append(patch)

    cx, cy = float(ego["x"]), float(ego["y"])
    ax.set_xlim(cx - VIEW_HALF_WIDTH, cx + VIEW_HALF_WIDTH)
    ax.set_ylim(cy - VIEW_HALF_WIDTH, cy + VIEW_HALF_WIDTH)
    pred_name = run.config.get("predictor", {}).get("name", "?")
    horizon = run.config.get("planner", {}).get("horizon", "?")
    title = ax.set_title(f"t = {t:.1f} s (step {step}), {pred_name}, {horizon} horizon, "
                         f"alpha = {run.alpha:g}, p = {run.p:g}, speed {float(ego['speed']):.1f} m/s", fontsize=9)
    artists.append(title)
    return artists


def _draw_lanes(ax: Any, run: RunLog) -> None:
    from matplotlib.collections import PolyCollection
    from shapely import LineString

    polys, lines = [], []
    for _, shape, width, ped in run.lanes:
        if len(shape) < 2:
            continue
        geom = LineString(shape).buffer(width / 2.0, cap_style="flat", join_style="round")
        if geom.geom_type != "Polygon":
            continue
        polys.append((np.asarray(geom.exterior.coords), "#e6e6e6" if ped else "#c8c8c8"))
        if not ped:
            lines.append(shape)
    if polys:
        ax.add_collection(PolyCollection([p for p, _ in polys], facecolors=[c for _, c in polys],
                                         edgecolors="none", zorder=0))
    for shape in lines:
        ax.plot(shape[:, 0], shape[:, 1], color="white", lw=0.5, ls=(0, (4, 4)), zorder=1)


def _legend(ax: Any) -> None:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles = [Patch(fc=EGO_COLOR, ec="k", label="ego"), Patch(fc=AGENT_COLOR, ec="k", label="agent"),
               Line2D([], [], color=AGENT_COLOR, label="GMM means, ellipses at p (alpha Sigma)"),
               Patch(fc=KEEPOUT_COLOR, alpha=0.3, label="keep-out regions"),
               Line2D([], [], color=EGO_COLOR, ls="--", label="planned ego trajectory")]
    ax.legend(handles=handles, loc="upper right", fontsize=7, framealpha=0.8)


def _figure(run: RunLog):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 7))
    ax.set_aspect("equal")
    ax.set_facecolor("#f7f7f7")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    _draw_lanes(ax, run)
    _legend(ax)
    return fig, ax


def _check_step(run: RunLog, step: Optional[int]) -> int:
    n = len(run.steps)
    step = n // 2 if step is None else step
    if not -n <= step < n:
        raise RenderError(f"--step: {step} is out of range (the run has {n} steps, 0..{n - 1})")
    return step % n


def _draw_checked(ax: Any, run: RunLog, step: int) -> list:
    """``draw_scene``, with tables that do not fit together (a damaged or edited run folder:
    array lengths that do not match their shapes, missing values) as one ``RenderError``."""
    try:
        return draw_scene(ax, run, step)
    except (ValueError, KeyError, IndexError, TypeError) as exc:
        raise RenderError(f"{run.folder}: its tables do not fit together at step {step} "
                          f"({type(exc).__name__}: {' '.join(str(exc).split())[:200]})") from None


def render_run(folder: Path | str, step: Optional[int] = None, out: Optional[Path | str] = None) -> Path:
    """Write a PNG of step ``step`` (default: the middle; negative counts from the end) to
    ``out`` (default ``FOLDER/render/step_<step>.png``) and return its path."""
    from sumo_uasmpc.files import atomic_write, check_output_file

    run = load_run(folder)
    step = _check_step(run, step)
    out = Path(out) if out is not None else run.folder / "render" / f"step_{step:05d}.png"
    check_output_file(out)
    fig, ax = _figure(run)
    _draw_checked(ax, run, step)
    fig.tight_layout()
    atomic_write(out, lambda tmp: fig.savefig(tmp, dpi=120, format="png"))
    import matplotlib.pyplot as plt

    plt.close(fig)
    return out


def animate_run(folder: Path | str, out: Optional[Path | str] = None, stride: int = 2,
                fps: float = 10.0) -> Path:
    """Write a GIF of the episode (every ``stride``-th step at ``fps`` frames per second) to
    ``out`` (default ``FOLDER/render/episode.gif``) and return its path."""
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter

    from sumo_uasmpc.files import check_output_file

    run = load_run(folder)
    out = Path(out) if out is not None else run.folder / "render" / "episode.gif"
    if out.suffix.lower() != ".gif":
        raise RenderError(f"{out}: --animate writes a GIF (give a .gif file)")
    check_output_file(out)
    frames = list(range(0, len(run.steps), stride))
    fig, ax = _figure(run)
    fig.tight_layout()
    current: list = []

    def update(step: int) -> list:
        for artist in current:
            artist.remove()
        current[:] = [a for a in _draw_checked(ax, run, step) if a is not ax.title]
        return current

    anim = FuncAnimation(fig, update, frames=frames, blit=False)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}.partial.gif")  # PIL picks the format from the suffix
    try:
        anim.save(tmp, writer=PillowWriter(fps=fps), dpi=80)
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
        plt.close(fig)
    return out
