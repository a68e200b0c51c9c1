"""The driving reward ranks driving as a driver would (eqs. (19)-(27)): success above progress
above a crash, smooth above twitchy; the crash step is never the best step."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import sb3_uambrl  # noqa: F401  (registers the ids)
from sb3_uambrl.envs import ENV_IDS
from sb3_uambrl.envs.objective import clearance, frontal_and_side_clearance, rectangle
from sb3_uambrl.experiments.reward_ranking import ranking_violations, run_episode
from sb3_uambrl.wrappers import make_shaped_env

ZERO = np.zeros(1, np.float32)


@pytest.mark.parametrize("env_id", list(ENV_IDS))
def test_reference_drives_are_ranked(env_id):
    """A fixed set of seeds: the benchmark's check finds no violation, and is not vacuous."""
    seeds = {
        "uambrl/Urban-v0": (0, 2),
        "uambrl/UrbanShifted-v0": (0,),
        "uambrl/UrbanDense-v0": (0, 2),
        "uambrl/Straight-v0": (0,),
    }[env_id]
    episodes = [run_episode(env_id, "scripted", s) for s in seeds]
    episodes += [run_episode(env_id, "scripted_noise", s) for s in seeds]
    episodes += [run_episode(env_id, p, 0) for p in ("zero", "left", "right")]
    assert ranking_violations(episodes) == []
    assert any(e.crashed for e in episodes)
    if env_id != "uambrl/Straight-v0":  # Straight has no reachable target
        assert any(e.success for e in episodes)
    for e in episodes:  # a drive that does not crash earns about [0, b] per step
        rewards = e.objective_rewards[:-1] if e.crashed or e.success else e.objective_rewards
        assert rewards.min() > -0.01 and rewards.max() <= 0.1 + 1e-9


def test_ranking_check_catches_a_crash_that_outscores_a_success():
    """The check fails when crashing is made cheap again (the previous weights)."""
    old = {"w_colli": 1.0, "w_jerk": 0.002, "w_lane": 0.02, "crash_cost": 2.0, "success_reward": 0.0}
    episodes = [run_episode("uambrl/UrbanDense-v0", "scripted", s, config=old) for s in (0, 2)]
    episodes += [run_episode("uambrl/UrbanDense-v0", "left", 0, config=old)]
    assert any("success" in v for v in ranking_violations(episodes))


def test_crash_step_earns_less_than_the_step_before_under_make_shaped_env():
    env = make_shaped_env(gym.make("uambrl/Urban-v0"), ngu_kwargs={"seed": 0})
    env.reset(seed=0)
    rewards, infos = [], []
    while True:
        _, reward, terminated, truncated, info = env.step(ZERO)  # straight into the first car
        rewards.append(reward)
        infos.append(info)
        if terminated or truncated:
            break
    assert infos[-1]["crashed"]
    assert rewards[-1] < rewards[-2] - 10.0
    assert infos[-1]["r_potential"] <= infos[-2]["r_potential"] + 1e-3  # no terminal jump of Φ


def test_config_weights_change_the_reward_as_documented():
    env = gym.make("uambrl/Urban-v0", config={"crash_cost": 100.0, "w_colli": 0.1, "reward_bias": 0.2})
    env.reset(seed=0)
    while True:
        _, reward, terminated, _, info = env.step(ZERO)
        if terminated:
            break
    assert info["crashed"] and info["cost_colli"] == 100.0
    jerk_lane = 0.0005 * info["cost_jerk"] + 0.005 * info["cost_lane"]
    assert reward == pytest.approx(0.2 - 0.1 * 100.0 - jerk_lane)  # eq. (24) with C_colli = crash_cost
    env = gym.make("uambrl/Straight-v0", config={"x_tar": 30.0, "success_reward": 7.0})
    env.reset(seed=0)
    while True:
        _, reward, terminated, _, info = env.step(ZERO)
        if terminated:
            break
    assert info["success"]
    assert reward == pytest.approx(0.1 - info["objective"] + 7.0)


def test_clearance_of_rotated_footprints():
    a = rectangle(np.array([0.0, 0.0]), 0.0, 5.0, 2.0)
    b = rectangle(np.array([7.0, 0.0]), 0.0, 5.0, 2.0)
    assert clearance(a, b) == pytest.approx(2.0)
    c = rectangle(np.array([0.0, 3.0]), 0.0, 5.0, 2.0)
    assert clearance(a, c) == pytest.approx(1.0)
    assert clearance(a, rectangle(np.array([1.0, 0.5]), 0.7, 1.0, 1.0)) == 0.0
    # a car turned by 0.33 rad passing a parked car 2.07 m to its side does not touch it (its
    # axis-aligned box, 0.8 m wider, did), so the side risk is finite and not contact
    ego = rectangle(np.array([0.0, 0.0]), 0.33, 5.0, 2.0)
    parked = rectangle(np.array([5.14, -2.07]), 0.0, 5.0, 2.0)
    assert clearance(ego, parked) > 0.0
    front, side = frontal_and_side_clearance(ego, [parked], -10.0, 10.0)
    assert 0.0 < min(front, side) < 1.0
