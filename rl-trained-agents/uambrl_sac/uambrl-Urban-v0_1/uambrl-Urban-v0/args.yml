algo: uambrl_sac
env: uambrl/Urban-v0
env_kwargs:
  config:
    road_users: 4
seed: 3
