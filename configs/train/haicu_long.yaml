# Default haicu-style predictor, long horizon (committed checkpoint
# sumo_uasmpc/prediction/checkpoints/haicu_long.pt). Train with
#   python -m sumo_uasmpc train configs/train/haicu_long.yaml --data DIR
# where DIR is built by `sumo-uasmpc dataset --suite configs/suites/standard.yaml`
# (docs/learned_predictors.md). All four configs differ only in predictor and horizon:
# the same architecture, data budget and stopping rule for both variants.
predictor: haicu
horizon: long
data: data/predict            # relative to the working directory; --data overrides
out: sumo_uasmpc/prediction/checkpoints/haicu_long.pt
max_train_samples: 400000     # seeded random subset of the train split, drawn shard by shard
max_val_samples: 6000         # the early-stopping set (a seeded subset of the val split)
threads: 1                    # one torch thread: the machine is shared with closed-loop runs
model:
  latent_k: 25                # Trajectron++'s K
  node_hidden: 32             # Trajectron++'s encoder widths
  edge_hidden: 32
  future_hidden: 32
  p_hidden: 32
  dec_hidden: 32              # Trajectron++: 128 (scaled down for a 2-core CPU)
  dec_input: 16               # per-step decoder input: an embedding of [x, z]
  cov_floor: 0.0005           # [m^2]
  control_sigma_min: 0.01     # [rad/s, m/s^2] the bound of this first training (now 1e-3: "The control-noise floor")
  rnn_dropout: 0.25           # Trajectron++: keep probability 0.75
  mlp_dropout: 0.1            # Trajectron++: keep probability 0.9
train:
  batch_size: 256             # Trajectron++'s
  lr: 0.003
  lr_decay: 0.9999            # per iteration (Trajectron++)
  min_lr: 0.00001
  grad_clip: 1.0
  kl_start: 0.0               # Trajectron++: KL weight 0 -> 100, sigmoid around iteration 400
  kl_max: 100.0
  kl_crossover: 400
  kl_divisor: 100             # [iterations] per unit of the sigmoid (Trajectron++: 400 / 4)
  kl_min: 0.07                # [nats] free bits (Trajectron++)
  mi_weight: 1.0              # I_p(x; z) (Trajectron++)
  clip_start: 0.05            # latent logit clip 0.05 -> 5 (Trajectron++)
  clip_final: 5.0
  clip_crossover: 300
  clip_divisor: 60
  max_iterations: 16000       # the same cap for every model
  eval_every: 500             # [iterations] between validations
  patience: 6                 # stop after 6 validations (3000 iterations) without ...
  min_delta: 0.005            # ... a gain of this much validation NLL [nats]
  seed: 0
  max_seconds: 0              # no wall-time budget: the stopping rule above decides
