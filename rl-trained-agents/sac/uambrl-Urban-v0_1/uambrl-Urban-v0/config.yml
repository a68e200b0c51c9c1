batch_size: 64
buffer_size: 100000
ent_coef: 0.005
env_wrapper:
- sb3_uambrl.wrappers.make_shaped_env:
    gamma: 0.97
gamma: 0.97
learning_rate: 0.0003
learning_starts: 1000
n_timesteps: 200000.0
policy: sb3_uambrl.uambrl.policies.PaperCnnPolicy
tau: 0.005
