"""Every reward wrapper passes gymnasium's check_env, can be rebuilt from ``env.spec``, and seeded resets
give identical rewards (NGU's novelty learning restarts on a seeded reset)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium.utils.env_checker import check_env

import sb3_uambrl  # noqa: F401
from sb3_uambrl.wrappers import NGUReward, ObjectiveReward, PotentialShaping, make_shaped_env

ACTIONS = [np.array([a], dtype=np.float32) for a in (0.1, -0.3, 0.5, 0.0, 0.2, -0.1)]


def rewards(env: gym.Env, seed: int) -> list[float]:
    env.reset(seed=seed)
    return [float(env.step(a)[1]) for a in ACTIONS]


@pytest.mark.parametrize("env_id", ["uambrl/Urban-v0", "uambrl/Straight-v0"])
def test_check_env_passes_on_the_shaped_env(env_id):
    check_env(make_shaped_env(gym.make(env_id)), skip_render_check=True)


@pytest.mark.parametrize(
    "wrap",
    [
        lambda env: ObjectiveReward(env, weight=0.5),
        lambda env: PotentialShaping(env, gamma=0.9, scale=50.0),
        lambda env: NGUReward(env, weight=0.3, seed=4, train_freq=1),
        lambda env: make_shaped_env(env, ngu_weight=0.5),
    ],
)
def test_a_wrapper_rebuilt_from_its_spec_gives_the_same_rewards(wrap):
    env = wrap(gym.make("uambrl/Urban-v0"))
    rebuilt = gym.make(env.spec)
    assert [type(w) for w in _chain(rebuilt)] == [type(w) for w in _chain(env)]
    assert rewards(rebuilt, 7) == rewards(env, 7)


def _chain(env: gym.Env) -> list[gym.Env]:
    out = []
    while isinstance(env, gym.Wrapper):
        out.append(env)
        env = env.env
    return out


def test_seeded_resets_give_identical_rewards_and_unseeded_ones_keep_learning():
    env = make_shaped_env(gym.make("uambrl/Urban-v0"), ngu_kwargs={"train_freq": 1, "learning_starts": 1, "batch_size": 1})
    first = rewards(env, 3)
    with pytest.warns(UserWarning, match="discards 6 steps"):
        again = rewards(env, 3)
    assert again == first  # the novelty learning restarted
    ngu = env
    assert isinstance(ngu, NGUReward) and ngu.num_steps == len(ACTIONS)
    env.reset()
    for a in ACTIONS:
        env.step(a)
    assert ngu.num_steps == 2 * len(ACTIONS)  # an unseeded reset keeps what was learned


def test_a_seeded_reset_after_load_state_returns_to_the_loaded_state(tmp_path):
    trained = make_shaped_env(gym.make("uambrl/Urban-v0"), ngu_kwargs={"train_freq": 1, "learning_starts": 1, "batch_size": 1})
    trained.reset(seed=0)
    for a in ACTIONS * 3:
        trained.step(a)
    trained.save_state(tmp_path / "ngu.pt")
    loaded = make_shaped_env(gym.make("uambrl/Urban-v0"), ngu_kwargs={"train_freq": 1, "learning_starts": 1, "batch_size": 1})
    loaded.load_state(tmp_path / "ngu.pt")
    twin = make_shaped_env(gym.make("uambrl/Urban-v0"), ngu_kwargs={"train_freq": 1, "learning_starts": 1, "batch_size": 1})
    twin.load_state(tmp_path / "ngu.pt")
    expected = rewards(twin, 1)
    assert loaded.num_steps == 3 * len(ACTIONS)
    assert rewards(loaded, 1) == expected and rewards(loaded, 1) == expected
    assert loaded.num_steps == 3 * len(ACTIONS) + len(ACTIONS)


def test_a_seeded_reset_returns_to_the_state_at_load_even_if_its_source_trains_on():
    kwargs = {"train_freq": 1, "learning_starts": 1, "batch_size": 1}
    source = make_shaped_env(gym.make("uambrl/Urban-v0"), ngu_kwargs=kwargs)
    source.reset(seed=0)
    for a in ACTIONS:
        source.step(a)
    copy_ = make_shaped_env(gym.make("uambrl/Urban-v0"), ngu_kwargs=kwargs)
    copy_.load_state_dict(source.state_dict())  # live tensors of `source`
    at_load = {k: v.clone() for k, v in copy_.predictor_net.state_dict().items()}
    for a in ACTIONS * 3:  # the source trains on; its tensors change in place
        source.step(a)
    copy_.reset(seed=1)
    assert all(th.equal(at_load[k], v) for k, v in copy_.predictor_net.state_dict().items())
