# The default episode: unsignalized priority 4-way intersection, left-turning ego, reactive
# mixed traffic, constant-velocity predictor, UA-SMPC short horizon (3 s at 0.3 s).
seed: 0
scenario:
  name: four_way_priority      # or four_way_signalized; or `net:` for any SUMO network
  step_length: 0.1             # [s] SUMO step; the planner re-plans every step
  radius: 100.0                # [m] neighbour query radius
predictor:
  name: constant_velocity
  sigma2: 0.02                 # [m^2] fixed per-step variance (the paper's value)
planner:
  horizon: short               # short: 3 s at 0.3 s; long: 8 s at 0.8 s (N = 10 both)
  p: 0.95                      # per-step chance level of the collision constraint
  alpha: 1.0                   # covariance scale, Sigma -> alpha * Sigma
  policy: mode_controls        # or feedback (the paper's h + K gains; same optimum, slower; solved by IPOPT)
  infeasible: fallback         # brake when no plan keeps out (or least_violation: drive that plan)
  modes: 3                     # Xi, shared mode index across agents
  a_max: 8                     # neighbours planned around (nearest first, padded + masked)
ego:
  desired_speed_ratio: 0.9     # desired speed = 0.9 x the lane's limit (or set desired_speed [m/s])
logging:
  predictions: true            # keep forecasts and plans per step (for render)
