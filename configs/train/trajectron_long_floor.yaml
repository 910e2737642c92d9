# Fine-tuning of the trajectron-style long-horizon checkpoint to a covariance floor of 1e-5 m^2
# (docs/learned_predictors.md, "The covariance floor"). Starts from the checkpoint trained with
# configs/train/trajectron_long.yaml and replaces it:
#   python -m sumo_uasmpc train configs/train/trajectron_long_floor.yaml --data DIR
# All four fine-tunings use the same rule (seed 0).
predictor: trajectron
horizon: long
data: data/predict            # relative to the working directory; --data overrides
out: sumo_uasmpc/prediction/checkpoints/trajectron_long.pt
max_train_samples: 400000     # as the first training
max_val_samples: 6000
threads: 1
model:                        # the first training's architecture (must match: train.init)
  latent_k: 25
  node_hidden: 32
  edge_hidden: 32
  future_hidden: 32
  p_hidden: 32
  dec_hidden: 32
  dec_input: 16
  cov_floor: 0.00001          # [m^2] (sigma 3.2 mm per axis; was 5e-4: 22 mm, 4x the median 0.3 s error)
  control_sigma_min: 0.01     # as the first training (the next fine-tuning, *_sigma.yaml, lowers it)
  rnn_dropout: 0.25
  mlp_dropout: 0.1
train:
  init: sumo_uasmpc/prediction/checkpoints/trajectron_long.pt
  log_p_max: 10.0             # [nats] above the floor's largest density, 9.68: the clamp never binds
  batch_size: 256
  lr: 0.0003                  # half the first training's rate at its end (6e-4 at 16 000 iterations)
  lr_decay: 0.9999
  min_lr: 0.00001
  grad_clip: 1.0
  kl_start: 100.0             # the schedules as they ended: KL weight 100, logit clip 5
  kl_max: 100.0
  kl_min: 0.07
  mi_weight: 1.0
  clip_start: 5.0
  clip_final: 5.0
  max_iterations: 4000        # the same cap for every fine-tuning
  eval_every: 500
  patience: 4                 # stop after 4 validations (2000 iterations) without ...
  min_delta: 0.005            # ... a gain of this much validation NLL [nats]
  seed: 0
  max_seconds: 0
