batch_size: 64
buffer_size: 100000
ensemble_size: 5
ent_coef: 0.005
env_kwargs:
  config:
    road_users: 4
env_wrapper:
- sb3_uambrl.wrappers.make_shaped_env:
    gamma: 0.97
gamma: 0.97
learning_rate: 0.0003
learning_starts: 1000
model_buffer_size: 50000
model_fit_kwargs:
  batch_size: 128
  diagnostics_freq: 4
  learning_rate: 0.0005
  max_gradient_steps: 50
model_kwargs:
  image_head: false
model_train_freq: 500
n_rollouts: 64
n_timesteps: 200000.0
policy: CnnPolicy
rollout_freq: 25
rollout_horizon: 5
rollout_start_window: 1000
tau: 0.005
termination_fn: footprint_crash
virtual_image: ego_motion
