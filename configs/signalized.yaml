# The signalized 4-way intersection with the left-turning ego; otherwise the defaults.
seed: 0
scenario:
  name: four_way_signalized
predictor:
  name: constant_velocity
planner:
  horizon: short
