# The part of the study (configs/sweeps/study.yaml) that fits in about half an hour on a 2-core
# machine, and what docs/results.md reports: every (layout, manoeuvre) entry of the standard
# suite at medium density (16 scenarios; highway_merge is the motorway one), seed 0, the three
# predictors;
#   long horizon (8 s): alpha 1/3, 1, 3 (the paper's sensitivity shape, Tables IV/V);
#   short horizon (3 s): alpha 1 (Table III);
#   the learned predictors with their fitted calibration (`sumo-uasmpc calibrate`) at alpha 1,
#   both horizons (the "beyond the paper" rows).
# 144 + 48 + 64 = 256 runs. `make study` generates the suite, runs this sweep, evaluates ECE by
# alpha and rewrites docs/results.md's tables.
name: study_core
base: ../default.yaml
set:
  logging.predictions: false
scenarios:
  - scenarios/standard/*-medium     # the 16 (layout, manoeuvre) entries of the suite at medium density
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
