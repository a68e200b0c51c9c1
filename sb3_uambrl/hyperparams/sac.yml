# SAC (stable_baselines3.SAC), the model-free baseline of Sec. VI, for rl-zoo3, keyed by env id.
#
#   sb3-uambrl-train --algo sac --env uambrl/Urban-v0
#
# Every entry has the SAC settings of the same entry in uambrl_sac.yml (tests/test_cli.py
# checks it); see that file for where the values come from. An env id without an entry uses
# `default` (SB3's SAC defaults).

default:
  n_timesteps: !!float 1e5
  policy: MlpPolicy

Pendulum-v1:
  n_timesteps: 20000
  policy: MlpPolicy
  learning_rate: !!float 1e-3

# MuJoCo (pip install "gymnasium[mujoco]"): the SAC settings of uambrl_sac.yml's entries (MBPO's), so this is
# the control at UA-MBRL's updates per env step; `driving_jobs mujoco` also runs rl-zoo3's own SAC settings.
Hopper-v5: &mujoco
  n_timesteps: !!float 1e5  # the budget of the MuJoCo comparison (MBPO's Hopper curve ends at 125k)
  policy: MlpPolicy
  learning_starts: 5000  # MBPO's random steps before training (Janner et al. 2019, appendix C)
  gradient_steps: 20  # MBPO's policy updates per env step on Hopper (G)

HalfCheetah-v5:
  <<: *mujoco
  gradient_steps: 40  # MBPO's G on HalfCheetah

# The paper's actor/critic (Appendix Tables II-III), the class UAMBRLSAC's "CnnPolicy" names: SB3's
# SAC refuses the string "CnnPolicy" on the Dict {image, physical} observation, not the class.
uambrl/Urban-v0: &driving
  n_timesteps: !!float 2e5
  policy: sb3_uambrl.uambrl.policies.PaperCnnPolicy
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

uambrl/UrbanShifted-v0:
  <<: *driving

uambrl/UrbanDense-v0:
  <<: *driving

uambrl/Straight-v0:
  <<: *driving
  n_timesteps: !!float 5e4
