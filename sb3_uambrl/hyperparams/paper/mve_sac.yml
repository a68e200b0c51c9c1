# MVE-SAC (sb3_uambrl.MVESAC), the value-expansion baseline of Sec. VI (Fig. 5), for rl-zoo3.
#
#   sb3-uambrl-train --algo mve_sac --env uambrl/Urban-v0 -conf paper
#
# Every entry is the same entry of uambrl_sac.yml (SAC settings, ensemble and its fits) without
# the Dyna keys (rollouts, D_M) and with the expansion depth H; tests/test_cli.py checks it.

default:
  n_timesteps: !!float 1e5
  policy: MlpPolicy

uambrl/Urban-v0: &paper
  n_timesteps: !!float 2e5  # ~500 episodes of up to 600 steps
  policy: CnnPolicy
  learning_rate: !!float 1e-4
  ent_coef: 0.005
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
  model_train_freq: 1000
  mve_horizon: 10  # Fig. 5: MVE-SAC with a 10-step prediction

uambrl/UrbanShifted-v0:
  <<: *paper

uambrl/UrbanDense-v0:
  <<: *paper

uambrl/Straight-v0:
  <<: *paper
  n_timesteps: !!float 5e4
