# The study's full design (issue 15): the paper's alpha grid on the standard suite, sized so
# that every Table III cell (predictor x horizon at alpha = 1) has a closed-loop score standard
# error <= 0.03 and the paired alpha differences resolve about 0.05.
#
# Size: 48 suite scenarios x 5 seeds = 240 (scenario, seed) pairs; the same pairs for every
# grid point. SE = SD / sqrt(240) <= 0.03 holds for a per-cell score SD up to 0.46; the SDs
# measured in docs/results.md (study_core) are 0.12-0.45. Runs: 240 x 3 predictors x 2 horizons
# x 8 alphas = 11,520, plus the fitted calibration at alpha 1 (240 x 3 x 2 = 1,440): 12,960.
# Wall time on the 2-core machine of docs/results.md (measured there: 9 s per constant-velocity
# run, 17 s per learned run): about 52 worker-hours, 26 h with 2 workers. It does NOT fit in
# 2 h here; configs/sweeps/study_core.yaml is the part that does, and `make study` runs that one.
# On a Ray cluster:
#
#   sumo-uasmpc generate --suite configs/suites/standard.yaml --out scenarios/standard
#   sumo-uasmpc sweep configs/sweeps/study.yaml --backend ray --address auto --out sweeps/study
#   sumo-uasmpc report sweeps/study
#
# Killed or interrupted? Run the same command again: finished runs are skipped.
name: study
base: ../default.yaml
set:
  logging.predictions: false
scenarios:
  - scenarios/standard/*
grid:
  predictor.name: [trajectron, haicu, constant_velocity]
  planner.horizon: [short, long]
  planner.alpha: [0.25, 0.3333333333333333, 0.5, 1.0, 2.0, 3.0, 4.0, 5.0]
  seed: [0, 1, 2, 3, 4]
also:
  - planner.alpha: [1.0]
    predictor.calibration: [fitted]
