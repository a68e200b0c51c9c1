"""Bad scenario configuration is refused at the boundary (make, configure, reset) with a ValueError that
names the key, and a rejected config leaves the env as it was."""

from __future__ import annotations

import copy
import re

import gymnasium as gym
import numpy as np
import pytest

import sb3_uambrl  # noqa: F401  (registers the ids)
from sb3_uambrl.envs.driving_env import UrbanDrivingEnv

DEFAULTS = UrbanDrivingEnv.default_config()
#: a value outside each key's range (None: the key has no range beyond its type)
OUT_OF_RANGE = {
    "simulation_frequency": 30,
    "policy_frequency": -20,
    "duration": 0.0,
    "lanes_count": 0,
    "lane_width": -4.0,
    "road_length": 100.0,
    "x_tar": 300.0,
    "ego_x": 170.0,
    "ego_lane": 2,
    "initial_speed": -1.0,
    "steering_max": 2.0,
    "target_speed": 0.0,
    "kp": -1.0,
    "ki": -0.5,
    "max_acceleration": 0.0,
    "stationary_cars": [[45.0, 3]],
    "pedestrians": [{"x": 65.0, "max_speed": -1.0}],
    "pedestrian_sidewalk": -1.0,
    "moving_cars": [{"x": 30.0, "lane": 0, "speed": -2.0}],
    "w_colli": -0.1,
    "w_jerk": -1.0,
    "w_lane": -1.0,
    "reward_bias": None,
    "front_risk_scale": 0.0,
    "side_risk_scale": -1.0,
    "crash_cost": -1.0,
    "success_reward": -5.0,
    "target_lane": 7,
    "image_size": 7,
    "view_scale": 0.0,
    "view_behind": -1.0,
    "image_only": None,
    "render_size": 4,
    "render_scale": -8.0,
    "road_users": -1,
}


def test_every_key_has_an_out_of_range_case():
    assert set(OUT_OF_RANGE) == set(DEFAULTS)


@pytest.mark.parametrize("key", sorted(DEFAULTS))
@pytest.mark.parametrize("kind", ["nan", "inf", "wrong type", "out of range"])
def test_bad_values_raise_a_value_error_naming_the_key(key, kind):
    value = {"nan": float("nan"), "inf": float("inf"), "wrong type": "fast", "out of range": OUT_OF_RANGE[key]}[kind]
    if kind == "out of range" and value is None:
        pytest.skip(f"{key} has no range beyond its type")
    if key == "target_lane" and kind == "wrong type":
        value = "left"
    with pytest.raises(ValueError, match=re.escape(key)):
        gym.make("uambrl/Urban-v0", config={key: value})


@pytest.mark.parametrize(
    "bad",
    [
        {"stationary_cars": [[45.0]]},
        {"stationary_cars": [[float("nan"), 0]]},
        {"stationary_cars": 45.0},
        {"pedestrians": [{"half_length": 3.0}]},
        {"pedestrians": [{"x": 60.0, "speed": 1.0}]},
        {"pedestrians": [{"x": 60.0, "half_length": float("inf")}]},
        {"moving_cars": [{"x": 30.0, "lane": 0}]},
        {"moving_cars": [{"x": 30.0, "lane": 0.5, "speed": 3.0}]},
        {"lanes_count": 2.5},
        {"image_only": "no"},
        {"image_size": True},
        {"initial_speed": None},
        {"road_users": 2.5},
        {"road_users": 4, "image_only": True},
    ],
)
def test_malformed_scene_entries_are_refused(bad):
    key = next(iter(bad))
    with pytest.raises(ValueError, match=re.escape(key)):
        gym.make("uambrl/Urban-v0", config=bad)


def test_a_rejected_config_leaves_the_env_as_it_was():
    env, twin = gym.make("uambrl/Urban-v0"), gym.make("uambrl/Urban-v0")
    env.reset(seed=3)
    twin.reset(seed=3)
    env.step(np.array([0.2]))
    twin.step(np.array([0.2]))
    before = copy.deepcopy(env.unwrapped.config)
    with pytest.raises(ValueError, match="kp"):
        env.reset(options={"config": {"kp": float("nan")}})
    with pytest.raises(ValueError, match="w_colli"):
        env.unwrapped.configure({"w_colli": float("nan")})
    assert env.unwrapped.config == before
    for _ in range(5):  # the episode goes on exactly as the twin's
        a, b = env.step(np.array([0.1])), twin.step(np.array([0.1]))
        np.testing.assert_array_equal(a[0]["image"], b[0]["image"])
        assert a[1] == b[1] and np.isfinite(a[1])


@pytest.mark.parametrize("action", [np.array([np.nan]), np.array([np.inf]), np.array([0.1, 0.2])])
def test_a_non_finite_or_misshaped_action_raises_a_clear_error(action):
    env = gym.make("uambrl/Urban-v0").unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(action)
