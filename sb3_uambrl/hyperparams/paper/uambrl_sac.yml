# The paper's Table III, verbatim where it gives a usable value, for UA-MBRL on the driving ids.
#
#   sb3-uambrl-train --algo uambrl_sac --env uambrl/Urban-v0 -conf paper
#
# Table III: model batch 128, model learning rate 5e-4, RL batch 64, RL learning rate 1e-4,
# temperature alpha 0.005 (fixed), gamma 0.97, tau 0.005, N_epoch 500 episodes; buffers "2e15"
# (not a usable size: 100k). Ensemble of N = 5 (Sec. III). Reward: eq. (27).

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
  # sized for the image ensemble's cost on a CPU (docs/research/ensemble_throughput.md): a refit of at most 50 steps per 1000 env steps, 64 rollouts every
  # 25 steps; not in the paper, and not tuned for learning
  model_train_freq: 1000
  n_rollouts: 64
  rollout_freq: 25
  model_buffer_size: 50000

uambrl/UrbanShifted-v0:
  <<: *paper

uambrl/UrbanDense-v0:
  <<: *paper

uambrl/Straight-v0:
  <<: *paper
  n_timesteps: !!float 5e4
