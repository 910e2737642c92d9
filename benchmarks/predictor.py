"""Inference time of the learned predictors: one ``predict`` call for 8 agents per step, CPU.

    python benchmarks/predictor.py [--agents 8] [--steps 300] [--threads 1] [--calibration fitted] [--json]

For each of trajectron and haicu (committed default checkpoints) and each horizon, drives the
predictor through ``steps`` consecutive 0.1 s observations of ``agents`` agents moving along
straight and curved paths (full 2 s histories, noisy class probabilities), as the closed loop
calls it, and reports the median and p95 wall time [ms] of ``predict`` (feature building, one
forward pass that decodes only the modes the mode rule keeps, conversion to world-frame GMMs,
calibration), and the median CPU time of the process (less sensitive to other processes on a
shared machine), after 20 warm-up calls. Target: median <= 3 ms. Not a test: wall time on a
shared machine is noisy.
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
    parser.add_argument("--calibration", default="none", choices=("none", "fitted"))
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
            horizon = Horizon.named(hname)
            pred = make_predictor(name, calibration=args.calibration, horizon=horizon)
            times, cpu = [], []
            for k in range(args.steps + 20):
                obs = _observation(30 + k, args.agents, probs)
                t0, c0 = time.perf_counter(), time.process_time()
                out = pred.predict(obs, horizon)
                dt, dc = (time.perf_counter() - t0) * 1000.0, (time.process_time() - c0) * 1000.0
                assert len(out) == args.agents
                if k >= 20:
                    times.append(dt)
                    cpu.append(dc)
            results[f"{name}_{hname}"] = {"median_ms": float(np.median(times)), "p95_ms": float(np.percentile(times, 95)),
                                          "cpu_median_ms": float(np.median(cpu)), "calls": len(times),
                                          "modes": float(np.mean([p.num_modes for p in out]))}
    if args.json:
        print(json.dumps({"agents": args.agents, "threads": args.threads, "results": results}))
        return
    print(f"predict() for {args.agents} agents per step, {args.threads} torch thread(s), {args.steps} steps, "
          f"calibration {args.calibration}")
    for key, r in results.items():
        flag = "ok" if r["median_ms"] <= 3.0 else "SLOW"
        print(f"  {key:<18} median {r['median_ms']:6.2f} ms   p95 {r['p95_ms']:6.2f} ms   "
              f"cpu median {r['cpu_median_ms']:6.2f} ms   modes {r['modes']:.1f}   [{flag}]")


if __name__ == "__main__":
    main()
