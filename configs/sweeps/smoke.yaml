# A tiny sweep that finishes in well under a minute on 2 cores: 2 alphas x 2 horizons x 2 seeds
# on the default priority intersection, 25 s episodes (the ego reaches the junction), no
# per-step forecasts (keeps the run folders small; turn them on to `render` a run).
#   sumo-uasmpc sweep configs/sweeps/smoke.yaml --workers 2 --out sweeps/smoke
#   sumo-uasmpc report sweeps/smoke
name: smoke
base: ../default.yaml
set:
  scenario.time_limit: 25        # [s] after the ego departs
  logging.predictions: false
grid:
  planner.alpha: [0.5, 2.0]
  planner.horizon: [short, long]
  seed: [0, 1]
