"""Record planner problems from real closed-loop episodes into ``closed_loop_problems.npz``.

    python tests/data/make_closed_loop_problems.py            # rewrites the .npz next to it

Runs the default scenario with the constant-velocity and the HAICU-style predictor, each with the
scenario's own traffic and with dense traffic (900 veh/h/lane), wraps
``UASMPC.plan`` to capture every ``PlannerInput``, and keeps, per episode, the 20 consecutive
steps with the most planned neighbours plus up to 8 other steps on which the planner of the time
fell back. Predictions are stored as their top ``modes`` components (what the planner uses), in
float32. The reference results (first control, cost, status of a cold solve after ``reset``)
are computed afterwards *from the reloaded arrays* with the planner of the commit that wrote the
file, so that later planners can be compared with it on identical inputs.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from sumo_uasmpc.types import (  # noqa: E402
    AgentState,
    EgoState,
    GMMPrediction,
    PlannerInput,
    ReferenceTrajectory,
)

OUT = Path(__file__).with_name("closed_loop_problems.npz")
WINDOW = 20  # consecutive steps kept per episode
EXTRA = 8  # at most this many further fallback steps per episode (evenly spaced)
MODES = 3  # predictions are stored as their top-MODES components
A_STORE = 8  # agents stored per problem (the planner's a_max)
#: (predictor, background density [veh/h/lane] or None for the scenario's own traffic)
EPISODES = (("constant_velocity", None), ("haicu", None), ("constant_velocity", 900.0), ("haicu", 900.0))


def pack(inputs: list[PlannerInput], sources: list[str]) -> dict[str, np.ndarray]:
    """Arrays of a list of planner inputs (padded to A_STORE agents and MODES modes)."""
    P, N = len(inputs), inputs[0].reference.steps
    out = {
        "source": np.array(sources),
        "ego": np.zeros((P, 9)),
        "n_agents": np.zeros(P, np.int64),
        "agent_ids": np.full((P, A_STORE), "", dtype="<U32"),
        "agents": np.zeros((P, A_STORE, 8)),
        "n_modes": np.zeros((P, A_STORE), np.int64),
        "weights": np.zeros((P, A_STORE, MODES)),
        "means": np.zeros((P, A_STORE, MODES, N, 2), np.float32),
        "covs": np.zeros((P, A_STORE, MODES, N, 3), np.float32),
        "pred_dt": np.zeros(P),
        "ref_positions": np.zeros((P, N + 1, 2)),
        "ref_velocities": np.zeros((P, N, 2)),
        "ref_info": np.zeros((P, 3)),  # dt, speed_limit, desired_speed
    }
    for i, inp in enumerate(inputs):
        e = inp.ego
        out["ego"][i] = [*e.position, *e.velocity, e.heading, e.speed, e.length, e.width, e.acceleration]
        out["n_agents"][i] = len(inp.agents)
        for a_idx, (ag, pred) in enumerate(zip(inp.agents[:A_STORE], inp.predictions[:A_STORE])):
            out["agent_ids"][i, a_idx] = ag.agent_id
            out["agents"][i, a_idx] = [*ag.position, *ag.velocity, ag.heading, ag.speed, ag.length, ag.width]
            top = pred.top_modes(MODES)
            k = top.num_modes
            out["n_modes"][i, a_idx] = k
            out["weights"][i, a_idx, :k] = top.weights
            out["means"][i, a_idx, :k] = top.means
            out["covs"][i, a_idx, :k] = np.stack(
                [top.covs[..., 0, 0], top.covs[..., 0, 1], top.covs[..., 1, 1]], -1
            )
            out["pred_dt"][i] = pred.dt
        r = inp.reference
        out["ref_positions"][i], out["ref_velocities"][i] = r.positions, r.velocities
        out["ref_info"][i] = [r.dt, r.speed_limit, r.desired_speed]
        out["n_agents"][i] = min(len(inp.agents), A_STORE)
    return out


def unpack(data, i: int, dt: float | None = None) -> PlannerInput:
    """The ``i``-th stored problem as a ``PlannerInput`` (float64, as the planner sees it)."""
    e = data["ego"][i]
    ego = EgoState(e[0:2], e[2:4], float(e[4]), float(e[5]), float(e[6]), float(e[7]), float(e[8]))
    agents, preds = [], []
    info = data["ref_info"][i]
    for a_idx in range(int(data["n_agents"][i])):
        s = data["agents"][i, a_idx]
        aid = str(data["agent_ids"][i, a_idx])
        agents.append(AgentState(aid, s[0:2], s[2:4], float(s[4]), float(s[5]), float(s[6]), float(s[7])))
        k = int(data["n_modes"][i, a_idx])
        w = data["weights"][i, a_idx, :k]
        c3 = data["covs"][i, a_idx, :k].astype(float)
        covs = np.stack([np.stack([c3[..., 0], c3[..., 1]], -1), np.stack([c3[..., 1], c3[..., 2]], -1)], -2)
        preds.append(GMMPrediction(aid, w / w.sum(), data["means"][i, a_idx, :k].astype(float), covs,
                                   float(data["pred_dt"][i]) if dt is None else dt))
    ref = ReferenceTrajectory(data["ref_positions"][i], data["ref_velocities"][i], float(info[0]),
                              float(info[1]), float(info[2]))
    return PlannerInput(ego, tuple(agents), tuple(preds), ref)


def chains(data) -> list[list[int]]:
    """The problems' indices as runs of consecutive steps of one episode, in step order (what a
    warm-started replay walks; a gap in an episode's steps starts a new chain)."""
    out: list[list[int]] = []
    last: dict[str, int] = {}
    for i, src in sorted(enumerate(data["source"]), key=lambda t: (str(t[1]).split(":")[0], int(str(t[1]).split(":")[1]))):
        name, step = str(src).split(":")
        if last.get(name) != int(step) - 1:
            out.append([])
        out[-1].append(i)
        last[name] = int(step)
    return out


def record(predictor: str, density: float | None) -> tuple[list[PlannerInput], list[str]]:
    """Run one default episode with ``predictor`` (and background traffic at ``density``
    veh/h/lane when given); return the kept inputs and their labels."""
    from sumo_uasmpc.config import load_config
    from sumo_uasmpc.planning.uasmpc import UASMPC
    from sumo_uasmpc.simulation import run_episode

    seen: list[tuple[PlannerInput, str]] = []
    original = UASMPC.plan

    def plan(self, inp, warm_start=True):
        result = original(self, inp, warm_start)
        seen.append((inp, result.fallback))
        return result

    UASMPC.plan = plan
    try:
        sets = [f"predictor.name={predictor}", "logging.progress=false", "logging.predictions=false"]
        sets += [f"scenario.density={density}"] if density else []
        cfg = load_config(ROOT / "configs" / "default.yaml", sets)
        result = run_episode(cfg)
    finally:
        UASMPC.plan = original
    print(f"{predictor}: {len(seen)} planner calls, termination {result.termination}", flush=True)
    counts = np.array([len(inp.agents) for inp, _ in seen])
    sums = np.convolve(counts, np.ones(WINDOW), mode="valid")
    start = int(np.argmax(sums))
    keep = list(range(start, start + WINDOW))
    extra = [i for i, (_, fb) in enumerate(seen) if fb != "none" and i not in keep]
    keep += [extra[j] for j in np.unique(np.linspace(0, len(extra) - 1, EXTRA).round().astype(int))] if extra else []
    label = predictor + (f"@{density:g}" if density else "")
    return [seen[i][0] for i in keep], [f"{label}:{i}" for i in keep]


def reference_results(data) -> dict[str, np.ndarray]:
    """Cold solve (after reset) of every stored problem with the current planner."""
    from sumo_uasmpc.planning.uasmpc import UASMPC, UASMPCConfig
    from sumo_uasmpc.types import Horizon

    P = len(data["ego"])
    info = data["ref_info"]
    planner = UASMPC(UASMPCConfig(horizon=Horizon(float(info[0, 0]), data["ref_velocities"].shape[1]),
                                  max_cpu_time=10.0))
    u0, cost, iters = np.zeros((P, 2)), np.zeros(P), np.zeros(P, np.int64)
    status, success = [], np.zeros(P, bool)
    for i in range(P):
        planner.reset()
        plan = planner.plan(unpack(data, i), warm_start=False)
        u0[i], cost[i], iters[i], success[i] = plan.control, plan.cost_terms["total"], plan.iterations, plan.success
        status.append(plan.status)
    return {"ref_u0": u0, "ref_cost": cost, "ref_iterations": iters, "ref_success": success,
            "ref_status": np.array(status)}


def main() -> int:
    inputs, sources = [], []
    for predictor, density in EPISODES:
        i, s = record(predictor, density)
        inputs += i
        sources += s
    data = pack(inputs, sources)
    np.savez_compressed(OUT, **data)
    data = dict(np.load(OUT))
    data.update(reference_results(data))
    np.savez_compressed(OUT, **data)
    print(f"{OUT}: {len(sources)} problems, {OUT.stat().st_size / 1e3:.0f} kB; "
          f"{int((~data['ref_success']).sum())} not solved by the reference planner")
    return 0


if __name__ == "__main__":
    sys.exit(main())
