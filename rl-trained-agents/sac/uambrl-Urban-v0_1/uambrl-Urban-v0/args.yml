algo: sac
env: uambrl/Urban-v0
env_kwargs: null
seed: 3
