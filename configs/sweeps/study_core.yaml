# The part of the study (configs/sweeps/study.yaml) that fits in about an hour on a 2-core
# machine, and what docs/results.md reports: one scenario per layout of the standard suite at
# medium density (six; highway_merge is the motorway one), seed 0, the three predictors;
#   long horizon (8 s): alpha 1/3, 1, 3 (the paper's sensitivity shape, Tables IV/V);
#   short horizon (3 s): alpha 1 (Table III);
#   the learned predictors with their fitted calibration (`sumo-uasmpc calibrate`) at alpha 1,
#   both horizons (the "beyond the paper" rows).
# 54 + 18 + 24 = 96 runs. `make study` generates the suite, runs this sweep, evaluates ECE by
# alpha and rewrites docs/results.md's tables.
name: study_core
base: ../default.yaml
set:
  logging.predictions: false
scenarios:
  - scenarios/standard/four_way_priority-left-medium
  - scenarios/standard/four_way_signalized-left-medium
  - scenarios/standard/t_junction-left-medium
  - scenarios/standard/roundabout-left-medium
  - scenarios/standard/arterial-left-medium
  - scenarios/standard/highway_merge-merge-medium
grid:
  predictor.name: [trajectron, haicu, constant_velocity]
  planner.horizon: [long]
  planner.alpha: [0.3333333333333333, 1.0, 3.0]
also:
  - planner.horizon: [short]
    planner.alpha: [1.0]
  - predictor.name: [trajectron, haicu]
    planner.horizon: [short, long]
    planner.alpha: [1.0]
    predictor.calibration: [fitted]
