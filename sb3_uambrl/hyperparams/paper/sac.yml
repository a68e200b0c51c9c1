# The paper's Table III for the SAC baseline on the driving ids (the SAC settings of
# paper/uambrl_sac.yml; the same policy class as ../sac.yml).
#
#   sb3-uambrl-train --algo sac --env uambrl/Urban-v0 -conf paper

default:
  n_timesteps: !!float 1e5
  policy: MlpPolicy

uambrl/Urban-v0: &paper
  n_timesteps: !!float 2e5
  policy: sb3_uambrl.uambrl.policies.PaperCnnPolicy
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

uambrl/UrbanShifted-v0:
  <<: *paper

uambrl/UrbanDense-v0:
  <<: *paper

uambrl/Straight-v0:
  <<: *paper
  n_timesteps: !!float 5e4
