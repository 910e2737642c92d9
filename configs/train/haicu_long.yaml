# Default haicu-style predictor, long horizon (committed checkpoint
# sumo_uasmpc/prediction/checkpoints/haicu_long.pt). Train with
#   sumo-uasmpc train configs/train/haicu_long.yaml --data DIR
# where DIR is built by `sumo-uasmpc dataset` (see docs/learned_predictors.md).
predictor: haicu
horizon: long
data: data/predict            # relative to the working directory; --data overrides
out: sumo_uasmpc/prediction/checkpoints/haicu_long.pt
max_train_samples: 60000      # seeded random subset of the train split
max_val_samples: 4000
threads: 1                    # two trainings fit side by side on a 2-core CPU
model:
  latent_k: 6
  node_hidden: 32
  edge_hidden: 32
  future_hidden: 16
  dec_hidden: 64
  cov_floor: 0.0005           # [m^2]
train:
  epochs: 40                  # upper bound; max_seconds ends training first on 2 cores
  batch_size: 128
  lr: 0.003
  lr_decay: 0.9999            # per iteration
  grad_clip: 1.0
  kl_start: 0.0
  kl_max: 1.0
  kl_crossover: 400           # [iterations] Trajectron++ sigmoid KL annealing
  kl_divisor: 40
  mi_weight: 0.0
  seed: 0
  max_seconds: 420            # [s] wall-time budget of the optimisation
