# UA-MBRL (sb3_uambrl.UAMBRLSAC) hyperparameters for rl-zoo3, keyed by env id.
#
#   sb3-uambrl-train --algo uambrl_sac --env uambrl/Urban-v0
#
# The SAC part of every entry is the same as in sac.yml (the model-free baseline); only the
# UA-MBRL keys (ensemble_size, model_*, and what the library defaults) are extra. An env id
# without an entry uses `default` (the algorithm's own defaults). Table III of the paper:
# RL batch 64, learning rate 1e-4, alpha 0.005, gamma 0.97, tau 0.005, model batch 128, model
# learning rate 5e-4, buffers "2e15" (not a usable size: 100k here). The driving entries keep
# Table III except the learning rate: 3e-4 instead of 1e-4, chosen by measurement
# (benchmarks/driving_defaults.py, see docs/cli.md); `-conf paper` gives Table III verbatim.

default:
  n_timesteps: !!float 1e5
  policy: MlpPolicy

# rl-zoo3's tuned SAC values for Pendulum-v1 (learning rate 1e-3), UA-MBRL library defaults
Pendulum-v1:
  n_timesteps: 20000
  policy: MlpPolicy
  learning_rate: !!float 1e-3

# MuJoCo (pip install "gymnasium[mujoco]"); MBPO's budget scale, 5k random steps first
Hopper-v5:
  n_timesteps: !!float 3e5
  policy: MlpPolicy
  learning_starts: 5000

# Scenario (a) of Fig. 3, the training scenario. Reward: eq. (27) = objective (24) + potential
# shaping (25) + NGU novelty (26), see docs/reward_shaping.md. `-params env_wrapper:None` trains
# on the objective alone.
uambrl/Urban-v0: &driving
  n_timesteps: !!float 2e5  # ~500 episodes (Table III: N_epoch = 500) of up to 600 steps
  policy: CnnPolicy
  learning_rate: !!float 3e-4  # measured: Table III's 1e-4 stalled (docs/cli.md)
  ent_coef: 0.005  # Table III's fixed alpha
  batch_size: 64
  gamma: 0.97
  tau: 0.005
  buffer_size: 100000
  learning_starts: 1000
  env_wrapper:
    - sb3_uambrl.wrappers.make_shaped_env:
        gamma: 0.97
  ensemble_size: 5
  model_learning_rate: !!float 5e-4
  model_batch_size: 128
  # The model (ours, measured in README "UA-MBRL vs SAC on scenario (a)"): the ensemble predicts the
  # physical state, reward and termination, and a virtual frame is the rollout's start frame seen from
  # the predicted pose (`virtual_image: ego_motion`, no decoder: `image_head: false`); refits every 250
  # env steps (at most 50 batched gradient steps each) follow the first policy's actions out of the
  # collapse after learning_starts. Table I's decoder: `-conf paper`.
  # Rollouts (ours, since 2026-12-22): 5 steps each (`rollout_horizon: 5`, Fig. 10's fixed-horizon
  # ablation), started from the last 1000 real states (`rollout_start_window: 1000`; Table I line 8 draws
  # from all of D_E). On scenario (a) this reached SAC's final progress level in 1.32x fewer episodes
  # (median of five seeds: 1.36 / 1.16 / 2.19 / 0.99 / 1.32) at 1.51x SAC's CPU per step, where eq. (18)
  # with the calibrated sigma^2 (the library default and the previous driving default: 1.22 on the same
  # five seeds, 1.22 / 1.39 / 0.81 / 0.99 / 1.65) withheld virtual data while the early model's error was
  # large (k* 0-2 until ~750 steps after learning_starts). Same-seed ratios 1.11 and 1.12: the median's
  # gain is seed 3's; neither reaches the paper's 1.43. In env steps to that level the fixed horizon is
  # level with SAC (0.99; eq. (18) 1.19): it crashes less on the way. Also measured with eq. (18) (README): the paper's
  # raw eq. (16) (`uncertainty: disagreement`) 1.32 over four seeds, omega: 5 1.15 over four,
  # `uncertainty: error_model` 1.05 over two; recent starts alone 0.83 on seeds 3-4.
  model_train_freq: 250
  model_max_gradient_steps: 50
  virtual_image: ego_motion
  model_kwargs:
    image_head: false
  # a virtual step ends where the ego's box at its predicted pose touches a road user of the rollout's
  # start frame or a road edge (the env's footprint_crash(); ours, docs/driving_efficiency.md)
  termination_fn: footprint_crash
  n_rollouts: 64
  rollout_freq: 25
  model_buffer_size: 50000
  rollout_horizon: 5
  rollout_start_window: 1000

# Scenarios (b) and (c) are test scenarios in the paper; training on them uses the same settings.
uambrl/UrbanShifted-v0:
  <<: *driving

uambrl/UrbanDense-v0:
  <<: *driving

# Straight empty road of Fig. 8 (smoothness)
uambrl/Straight-v0:
  <<: *driving
  n_timesteps: !!float 5e4
