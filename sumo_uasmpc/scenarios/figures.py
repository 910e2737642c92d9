"""Figures of scenario folders: the network drawn from its lane shapes, with the ego route.

matplotlib (Agg backend) and shapely draw lanes as buffered centrelines; sumolib reads the
network. Nothing here runs SUMO.
"""

from __future__ import annotations

from pathlib import Path

from sumo_uasmpc.config.scenario_files import read_scenario_file
from sumo_uasmpc.scenarios.folders import YAML_NAME, load_scenario_dir
from sumo_uasmpc.scenarios.xmlfiles import fmt

__all__ = ["plot_scenario"]



def _route_shape(net, edges: tuple[str, ...]) -> list[tuple[float, float]]:
    """Centreline [m] of a car route through ``net`` (sumolib, internal lanes loaded): each
    edge's lane that connects to the next edge, and the junction-internal lanes between."""
    pts: list[tuple[float, float]] = []
    lane = None
    for a, b in zip(edges, edges[1:]):
        conns = [c for c in net.getEdge(a).getOutgoing()[net.getEdge(b)] if c.getFromLane().allows("passenger")]
        conn = min(conns, key=lambda c: abs(c.getFromLane().getIndex() - (lane.getIndex() if lane else 0)))
        pts += list(conn.getFromLane().getShape())
        via = conn.getViaLaneID()
        while via:  # a junction can split a movement into several internal lanes
            internal = net.getLane(via)
            pts += list(internal.getShape())
            nxt = [c for c in internal.getOutgoing() if c.getViaLaneID()]
            via = nxt[0].getViaLaneID() if nxt else ""
        lane = conn.getToLane()
    last = lane or [ln for ln in net.getEdge(edges[-1]).getLanes() if ln.allows("passenger")][0]
    pts += list(last.getShape())
    return pts


def plot_scenario(folder: Path | str, out_png: Path | str, *, view_radius: float = 70.0,
                  margin: float = 40.0) -> Path:
    """Draw the scenario's network from its lane shapes (roads grey, sidewalks and crossings
    light, junctions dark) with the ego route in red, to ``out_png`` (matplotlib, Agg).
    The view is the square of half-width ``view_radius`` [m] around the junction, or for the
    motorway merge the ego route's bounding box plus ``margin`` [m]."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import sumolib
    from matplotlib.patches import Polygon as MplPolygon
    from shapely import LineString

    sc = load_scenario_dir(folder)
    desc = read_scenario_file(Path(folder) / YAML_NAME)
    net = sumolib.net.readNet(str(sc.net_file), withInternal=True, withPedestrianConnections=True)
    wide = desc.layout == "highway_merge"
    fig, ax = plt.subplots(figsize=(10, 3.4) if wide else (6, 6), dpi=120)

    def draw(shape, width, color, z, hatch=None):
        if len(shape) < 2:
            return
        poly = LineString(shape).buffer(width / 2.0, cap_style="flat", join_style="round")
        for geom in getattr(poly, "geoms", [poly]):
            if not geom.is_empty:
                ax.add_patch(MplPolygon(list(geom.exterior.coords), closed=True, fc=color, zorder=z, hatch=hatch,
                                        ec="#555555" if hatch else "none", lw=0.3))

    for edge in net.getEdges(withInternal=True):
        for lane in edge.getLanes():
            ped_only = lane.allows("pedestrian") and not lane.allows("passenger")
            func = edge.getFunction()
            color = "#d9d9d9" if ped_only else ("#8c8c8c" if func == "internal" else "#6f6f6f")
            if func == "crossing":  # zebra stripes across the road
                draw(lane.getShape(), lane.getWidth(), "white", 3, hatch="---")
                continue
            draw(lane.getShape(), lane.getWidth(), color, 1 if ped_only else 2)
    for node in net.getNodes():
        shape = node.getShape()
        if len(shape) >= 3:
            ax.add_patch(MplPolygon(shape, closed=True, fc="#7a7a7a", ec="none", zorder=0))
    route = _route_shape(net, sc.ego_route)
    xs, ys = zip(*route)
    if wide:  # the whole merge section, in a wide figure
        cx, cy = (min(xs) + max(xs)) / 2.0, (min(ys) + max(ys)) / 2.0
        half = (max(xs) - min(xs)) / 2.0 + margin
        half_y = half * 3.0 / 10.0
    else:  # the junction, where the manoeuvre happens
        cx, cy, half = 0.0, 0.0, view_radius
        half_y = half
    inside = [p for p in route if abs(p[0] - cx) <= half and abs(p[1] - cy) <= half_y] or route
    ax.plot(xs, ys, color="red", lw=2.5, zorder=5, label=f"ego route ({desc.maneuver})")
    ax.annotate("", xy=inside[-1], xytext=inside[-2], zorder=6,
                arrowprops={"arrowstyle": "-|>", "color": "red", "lw": 2.5, "mutation_scale": 22})
    ax.set_xlim(cx - half, cx + half)
    ax.set_ylim(cy - half_y, cy + half_y)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    dens = desc.density
    ax.set_title(f"{desc.layout}: {desc.maneuver}, {dens.level or ''} {fmt(dens.value)} {dens.unit}")
    ax.legend(loc="upper right", fontsize=8)
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, bbox_inches="tight", metadata={"Software": None})
    plt.close(fig)
    return out
