"""The MuJoCo tasks' termination functions agree with the env's own ``terminated`` on recorded transitions."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_uambrl.envs.mujoco_termination import halfcheetah_termination, hopper_termination
from sb3_uambrl.uambrl.arguments import resolve_termination_fn

pytest.importorskip("mujoco")


def recorded(env_id: str, steps: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(obs, action, next obs, terminated) of a random driver, episodes reset at their end."""
    env = gym.make(env_id)
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    rows = []
    for _ in range(steps):
        action = env.action_space.sample()
        next_obs, _, terminated, truncated, _ = env.step(action)
        rows.append((obs, action, next_obs, terminated))
        obs = env.reset()[0] if terminated or truncated else next_obs
    return tuple(np.stack(column) for column in zip(*rows))


@pytest.mark.parametrize(
    "env_id, function, min_terminations", [("Hopper-v5", hopper_termination, 20), ("HalfCheetah-v5", halfcheetah_termination, 0)]
)
def test_the_termination_function_agrees_with_the_env(env_id, function, min_terminations):
    obs, actions, next_obs, terminated = recorded(env_id, 1500, seed=0)
    flags = function(th.as_tensor(obs), th.as_tensor(actions), th.as_tensor(next_obs)).numpy()
    assert flags.dtype == bool and flags.shape == terminated.shape
    assert terminated.sum() >= min_terminations  # the comparison covers terminal steps
    np.testing.assert_array_equal(flags, terminated)


def test_a_yaml_names_them_by_import_path():
    assert resolve_termination_fn("sb3_uambrl.envs.mujoco_termination.hopper_termination") is hopper_termination
