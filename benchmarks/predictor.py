"""Inference time of the learned predictors: one ``predict`` call for 8 agents per step, CPU.

    python benchmarks/predictor.py [--agents 8] [--steps 300] [--threads 1] [--json]

For each of trajectron and haicu (committed default checkpoints) and each horizon, drives the
predictor through ``steps`` consecutive 0.1 s observations of ``agents`` agents moving along
straight and curved paths (full 2 s histories, noisy class probabilities), as the closed loop
calls it, and reports the median and p95 wall time [ms] of ``predict`` (feature building, one
forward pass, conversion to world-frame GMMs), after 20 warm-up calls. Target: median <= 10 ms.
Not a test: wall time on a shared machine is noisy.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from sumo_uasmpc.types import CLASSES, AgentState, EgoState, Horizon, Observation  # noqa: E402


def _observation(step: int, agents: int, rng_probs: np.ndarray) -> Observation:
    """Observation at ``step`` (0.1 s): agent i on a circle-arc or line, 21 history rows."""
    t_now = 0.1 * step
    ts = t_now - 0.1 * np.arange(20, -1, -1)  # (21,) history times
    out = []
    for i in range(agents):
        speed = 1.0 + 1.5 * i
        r = 20.0 + 5 * i
        ang = speed * ts / r + i
        hist = np.stack([r * np.cos(ang), r * np.sin(ang)], -1) if i % 2 else \
            np.stack([speed * ts - 30 + 3 * i, np.full_like(ts, 4.0 * i - 15)], -1)
        d = hist[-1] - hist[-2]
        heading = float(np.arctan2(d[1], d[0]))
        cls = CLASSES[i % len(CLASSES)]
        out.append(AgentState(f"a{i}", hist[-1], d / 0.1, heading, float(np.hypot(*d) / 0.1), 4.5, 1.8, cls,
                              rng_probs[(step + i) % len(rng_probs)], hist, np.ones(21, bool)))
    ego = EgoState(np.array([0.0, -5.0]), np.array([5.0, 0.0]), 0.0, 5.0)
    return Observation(time=t_now, ego=ego, agents=tuple(out))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--agents", type=int, default=8)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", action="store_true", help="one JSON line")
    args = parser.parse_args()

    import torch

    from sumo_uasmpc.prediction.registry import make_predictor

    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    probs = rng.dirichlet(np.full(len(CLASSES), 0.3), size=64)
    results = {}
    for name in ("trajectron", "haicu"):
        for hname in ("short", "long"):
            pred = make_predictor(name)
            horizon = Horizon.named(hname)
            times = []
            for k in range(args.steps + 20):
                obs = _observation(30 + k, args.agents, probs)
                t0 = time.perf_counter()
                out = pred.predict(obs, horizon)
                dt = (time.perf_counter() - t0) * 1000.0
                assert len(out) == args.agents
                if k >= 20:
                    times.append(dt)
            results[f"{name}_{hname}"] = {"median_ms": float(np.median(times)),
                                          "p95_ms": float(np.percentile(times, 95)), "calls": len(times)}
    if args.json:
        print(json.dumps({"agents": args.agents, "threads": args.threads, "results": results}))
        return
    print(f"predict() for {args.agents} agents per step, {args.threads} torch thread(s), {args.steps} steps")
    for key, r in results.items():
        flag = "ok" if r["median_ms"] <= 10.0 else "SLOW"
        print(f"  {key:<18} median {r['median_ms']:6.2f} ms   p95 {r['p95_ms']:6.2f} ms   [{flag}]")


if __name__ == "__main__":
    main()
