# The paper's experiment (Tables III-V) on the standard scenario suite: every scenario of the
# suite (6 layouts x their manoeuvres x three densities, a fixed seed each: 48 scenarios) x
# three predictors x two horizons x the eight covariance scales alpha = 48 x 3 x 2 x 8 = 2304
# runs (`python benchmarks/sweep.py --paper-sample` projects their wall time on a machine).
#
#   sumo-uasmpc generate --suite configs/suites/standard.yaml --out scenarios/standard
#   sumo-uasmpc sweep configs/sweeps/paper.yaml --out sweeps/paper                # this machine
#   sumo-uasmpc sweep configs/sweeps/paper.yaml --backend ray --address auto \
#       --out sweeps/paper                                                        # a Ray cluster
#   sumo-uasmpc report sweeps/paper
#
# Killed or interrupted? Run the same command again: finished runs are skipped.
# Without the suite, the same study on the two default intersections: replace `scenarios:` by
#   scenario.name: [four_way_priority, four_way_signalized] and scenario.density: [100, 200, 400]
# under `grid:`.
name: paper
base: ../default.yaml
set:
  logging.predictions: false     # keep forecasts out of the 2304 step logs (render needs them)
scenarios:
  - scenarios/standard/*         # folders written by `sumo-uasmpc generate --suite`
grid:
  predictor.name: [trajectron, haicu, constant_velocity]
  planner.horizon: [short, long]
  planner.alpha: [0.25, 0.3333333333333333, 0.5, 1.0, 2.0, 3.0, 4.0, 5.0]
