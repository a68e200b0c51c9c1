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

# MuJoCo (pip install "gymnasium[mujoco]"): MBPO's settings (Janner et al. 2019, appendix C) as the start
# (docs/mujoco.md); `driving_jobs mujoco` runs them beside SB3's SAC.
Hopper-v5: &mujoco
  n_timesteps: !!float 1e5  # the budget of the MuJoCo comparison (MBPO's Hopper curve ends at 125k)
  policy: MlpPolicy
  learning_starts: 5000  # MBPO's random steps before training (Janner et al. 2019, appendix C)
  gradient_steps: 20  # MBPO's policy updates per env step on Hopper (G)
  termination_fn: sb3_uambrl.envs.mujoco_termination.hopper_termination  # the env's healthy range (MBPO's practice)
  model_kwargs:
    hidden_sizes: [200, 200, 200, 200]  # MBPO's members: 4 hidden layers of 200
  model_train_freq: 250  # MBPO's refit cadence
  real_ratio: 0.05  # MBPO's share of real rows in a batch
  n_rollouts: 100000  # MBPO's rollout batch, from states of D_E ...
  rollout_freq: 250  # ... at every refit
  model_buffer_size: 1000000  # a few injections' worth of virtual rows (MBPO keeps one epoch's)

HalfCheetah-v5:
  <<: *mujoco
  gradient_steps: 40  # MBPO's G on HalfCheetah
  termination_fn: sb3_uambrl.envs.mujoco_termination.halfcheetah_termination  # it never terminates


# Scenario (a) of Fig. 3, the training scenario. Reward: eq. (27) = objective (24) + potential
# shaping (25) + NGU novelty (26), see docs/reward_shaping.md. `-params env_wrapper:None` trains
# on the objective alone.
uambrl/Urban-v0: &driving
  n_timesteps: !!float 2e5  # ~500 episodes (Table III: N_epoch = 500) of up to 600 steps
  policy: CnnPolicy
  learning_rate: !!float 3e-4  # Table III's 1e-4 stalled on scenario (a) (docs/cli.md)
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
  model_fit_kwargs:  # Table III: model learning rate 5e-4, batch 128; at most 50 gradient steps per refit
    learning_rate: !!float 5e-4
    batch_size: 128
    max_gradient_steps: 50
    diagnostics_freq: 4  # calibration and k-step errors every 4th refit (every refit calibrates where eq. (18) reads sigma^2)
  # Ours (docs/driving_efficiency.md): the ensemble predicts the physical state, reward and termination;
  # a virtual frame is the rollout's start frame seen from the predicted pose, so no decoder is needed;
  # a virtual step ends where the ego's box at its predicted pose touches a road user's box (the env's
  # object list, moved by its velocity) or a road edge;
  # rollouts run 5 steps (Fig. 10's fixed horizon) from the last 1000 real states; the model is refitted
  # every 500 env steps (half the fits of every 250, measured to learn as well). Table I: -conf paper.
  model_train_freq: 500
  virtual_image: ego_motion
  model_kwargs:
    image_head: false
  termination_fn: footprint_crash
  env_kwargs:  # the observation also holds the 4 nearest road users' boxes, read by the crash rule alone
    config:
      road_users: 4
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
