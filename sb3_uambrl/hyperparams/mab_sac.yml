# MAB-SAC (sb3_uambrl.MABSAC), the model-assisted bootstrapped baseline of Sec. VI (Fig. 5), for rl-zoo3.
#
#   sb3-uambrl-train --algo mab_sac --env uambrl/Urban-v0
#   sb3-uambrl-train --algo mab_sac --env uambrl/Urban-v0 -params rollout_horizon:10   # Fig. 5's MAB-SAC (2)
#
# Every entry is the same entry of uambrl_sac.yml (SAC settings, ensemble and its fits) without
# UA-MBRL's Dyna keys, and with MAB's: fixed depth D, B rollouts from the current state per step
# (Kalweit & Boedecker's Algorithm 1; B and the heads are this package's choice, see MABSAC's
# docstring); tests/test_cli.py checks it.

default:
  n_timesteps: !!float 1e5
  policy: MlpPolicy

# rl-zoo3's tuned SAC values for Pendulum-v1 (learning rate 1e-3), MAB-SAC library defaults (D = 5)
Pendulum-v1:
  n_timesteps: 20000
  policy: MlpPolicy
  learning_rate: !!float 1e-3

# MuJoCo (pip install "gymnasium[mujoco]"): uambrl_sac.yml's entries without the Dyna keys
Hopper-v5: &mujoco
  n_timesteps: !!float 1e5  # the budget of the MuJoCo comparison (MBPO's Hopper curve ends at 125k)
  policy: MlpPolicy
  learning_starts: 5000  # MBPO's random steps before training (Janner et al. 2019, appendix C)
  gradient_steps: 20  # MBPO's policy updates per env step on Hopper (G)
  termination_fn: sb3_uambrl.envs.mujoco_termination.hopper_termination  # as uambrl_sac.yml
  model_kwargs:
    hidden_sizes: [200, 200, 200, 200]  # as uambrl_sac.yml
  model_train_freq: 250  # as uambrl_sac.yml

HalfCheetah-v5:
  <<: *mujoco
  gradient_steps: 40  # MBPO's G on HalfCheetah
  termination_fn: sb3_uambrl.envs.mujoco_termination.halfcheetah_termination  # as uambrl_sac.yml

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
  model_fit_kwargs:  # Table III: model learning rate 5e-4, batch 128; at most 50 gradient steps per refit
    learning_rate: !!float 5e-4
    batch_size: 128
    max_gradient_steps: 50
    diagnostics_freq: 4  # calibration and k-step errors every 4th refit (every refit calibrates where eq. (18) reads sigma^2)
  model_train_freq: 500  # as uambrl_sac.yml: no decoder, ego-motion virtual frames, refits every 500 steps
  virtual_image: ego_motion
  model_kwargs:
    image_head: false
  termination_fn: footprint_crash  # as uambrl_sac.yml
  env_kwargs:  # as uambrl_sac.yml
    config:
      road_users: 4
  # Fig. 5: MAB-SAC (1) with 5-step rollouts (2: -params rollout_horizon:10); 4 rollouts from the
  # current state every step (~20 image-model predictions per step)
  rollout_horizon: 5
  n_rollouts: 4
  rollout_freq: 1
  model_buffer_size: 50000

# Scenarios (b) and (c) are test scenarios in the paper; training on them uses the same settings.
uambrl/UrbanShifted-v0:
  <<: *driving

uambrl/UrbanDense-v0:
  <<: *driving

# Straight empty road of Fig. 8 (smoothness)
uambrl/Straight-v0:
  <<: *driving
  n_timesteps: !!float 5e4
