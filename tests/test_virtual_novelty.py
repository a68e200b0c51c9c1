"""Virtual transitions get NGU's current novelty (eq. 26) from the live wrapper; the model fits the rest
of eq. (27), recorded per D_E row (sb3_uambrl/uambrl/virtual_novelty.py)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

from sb3_uambrl import UAMBRLSAC
from sb3_uambrl.uambrl.horizon import Truncation
from sb3_uambrl.uambrl.rollouts import generate_rollouts
from sb3_uambrl.uambrl.virtual_novelty import find_novelty_wrapper
from sb3_uambrl.wrappers import make_shaped_env

TINY = {
    "learning_starts": 30,
    "buffer_size": 300,
    "batch_size": 8,
    "ensemble_size": 2,
    "n_rollouts": 6,
    "rollout_freq": 10,
    "model_buffer_size": 200,
    "model_train_freq": 40,
    "model_fit_kwargs": {"max_gradient_steps": 2},
}
NGU = {"seed": 0, "train_freq": 1, "learning_starts": 1, "batch_size": 4, "learning_rate": 1e-2}


def shaped_urban() -> gym.Env:
    return make_shaped_env(gym.make("uambrl/Urban-v0"), gamma=0.97, ngu_kwargs=NGU)


class InfoRecorder(BaseCallback):
    """The extrinsic part (eq. 24 + 25) and the NGU term of every real step, in order."""

    def __init__(self) -> None:
        super().__init__()
        self.extrinsic: list[float] = []
        self.novelty: list[float] = []

    def _on_step(self) -> bool:
        info = self.locals["infos"][0]
        self.extrinsic.append(info["r_objective"] + info["r_potential"])
        self.novelty.append(info["r_ngu"])
        return True


@pytest.fixture(scope="module")
def trained():
    model = UAMBRLSAC("CnnPolicy", shaped_urban(), seed=0, **TINY)
    recorder = InfoRecorder()
    model.learn(90, callback=recorder)
    return model, recorder


def test_reward_terms_are_the_wrappers_bonus_without_side_effects():
    env = shaped_urban()
    ngu = find_novelty_wrapper(env)
    obs, _ = env.reset(seed=0)
    images = []
    for _ in range(12):
        obs, *_ = env.step(env.action_space.sample())
        images.append(obs["image"])
    state = (ngu.num_steps, float(ngu.novelty_rms.mean), float(ngu.novelty_rms.var), ngu._memory_fill)
    weights = [p.clone() for p in ngu.predictor_net.parameters()]
    terms = ngu.reward_terms({"image": np.stack(images)})
    expected = [ngu.weight * ngu.bonus(ngu.novelty({"image": image})) for image in images]
    np.testing.assert_allclose(terms, expected, rtol=1e-4, atol=1e-3)
    assert len({round(ngu.novelty({"image": image}), 6) for image in images}) > 1  # the states differ in novelty
    spread = float(ngu.novelty_rms.mean) + np.sqrt(float(ngu.novelty_rms.var)) * np.array([-1.0, 0.5, 2.0, 10.0])
    bonuses = ngu.bonus(spread)  # the array path of eq. (26) is the scalar one, clip included
    np.testing.assert_allclose(bonuses, [ngu.bonus(float(x)) for x in spread])
    np.testing.assert_allclose(bonuses, [1.0, 1.5, 3.0, ngu.L], rtol=1e-4)
    assert state == (ngu.num_steps, float(ngu.novelty_rms.mean), float(ngu.novelty_rms.var), ngu._memory_fill)
    assert all(th.equal(a, b) for a, b in zip(weights, ngu.predictor_net.parameters()))
    with pytest.raises(ValueError, match="batch of"):
        ngu.reward_terms(np.zeros((2, 1, 32, 32), dtype=np.uint8))


def test_the_model_fits_the_reward_without_the_recorded_novelty(trained):
    model, recorder = trained
    n = model.replay_buffer.pos  # buffer_size 300 > 90 steps: no wrap
    assert n == model.num_timesteps
    np.testing.assert_allclose(model.replay_buffer.novelty_rewards[:n, 0], recorder.novelty, rtol=1e-4)
    np.testing.assert_allclose(model.model_rewards()[:n, 0], recorder.extrinsic, rtol=1e-5, atol=1e-5)
    assert np.abs(np.asarray(recorder.novelty)).min() >= 1.0  # eq. (26): r_NGU >= 1, so the split matters
    data, _ = model.real_transitions()
    np.testing.assert_allclose(data.rewards.cpu().numpy().ravel(), recorder.extrinsic, rtol=1e-5, atol=1e-5)


def test_virtual_rewards_add_the_live_novelty_of_the_predicted_state(trained):
    model, _ = trained
    novelty = model.virtual_novelty()
    assert novelty is not None and novelty.wrapper is find_novelty_wrapper(model.env.envs[0])
    starts = model.replay_buffer.sample(8).observations
    truncation = Truncation(3, 5.0, 20.0, 10, float("inf"))

    def rollouts(reward_term):
        th.manual_seed(1)
        return generate_rollouts(
            model.ensemble,
            starts,
            model._rollout_action,
            truncation,
            model.model_noise_std,
            model._observation_bounds,
            None,
            reward_term=reward_term,
        )

    plain, with_novelty = rollouts(None), rollouts(novelty)
    for key in plain.next_observations:
        assert th.equal(plain.next_observations[key], with_novelty.next_observations[key])
    expected = plain.rewards + th.as_tensor(novelty.wrapper.reward_terms(plain.next_observations), dtype=th.float32)
    th.testing.assert_close(with_novelty.rewards, expected)
    model._truncation = truncation  # store every step, whatever sigma^2 says
    model.inject_rollouts()
    assert model.last_rollouts["lengths"].sum() > 0
    assert model.last_rollouts["novelty_term_mean"] >= 1.0  # every stored virtual row got r_NGU >= 1 (eq. 26)
    assert model.last_rollouts["real_novelty_term_mean"] == pytest.approx(
        model.replay_buffer.novelty_rewards[model.replay_buffer.pos - model.rollout_freq : model.replay_buffer.pos].mean()
    )


def test_model_mode_keeps_the_stored_reward():
    model = UAMBRLSAC("CnnPolicy", shaped_urban(), seed=0, virtual_data_kwargs={"novelty_reward": "model"}, **TINY)
    assert model.virtual_novelty() is None
    model.learn(40)
    assert model.model_rewards() is model.replay_buffer.rewards
    model.inject_rollouts()
    assert "novelty_term_mean" not in model.last_rollouts


def test_the_novelty_record_travels_with_the_saved_buffer(tmp_path, trained):
    with pytest.raises(ValueError, match="novelty_reward"):
        UAMBRLSAC("CnnPolicy", shaped_urban(), virtual_data_kwargs={"novelty_reward": "predict"}, **TINY)
    model, _ = trained
    model.save(tmp_path / "agent.zip")
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    loaded = UAMBRLSAC.load(tmp_path / "agent.zip", env=DummyVecEnv([shaped_urban]))
    assert loaded.virtual_novelty() is not None and loaded.virtual_novelty().wrapper is find_novelty_wrapper(loaded.env.envs[0])
    loaded.load_replay_buffer(tmp_path / "buffer.pkl")
    np.testing.assert_array_equal(loaded.model_rewards(), model.model_rewards())
    assert not np.array_equal(loaded.model_rewards(), loaded.replay_buffer.rewards)


def test_an_ngu_wrapper_in_another_process_is_refused_unless_the_model_predicts_it(tmp_path):
    env = SubprocVecEnv([shaped_urban], start_method="fork")
    try:
        with pytest.raises(ValueError, match="DummyVecEnv"):
            UAMBRLSAC("CnnPolicy", env, **TINY)
        model = UAMBRLSAC(
            "CnnPolicy", env, virtual_data_kwargs={"novelty_reward": "model"}, **TINY
        )  # Table I's target needs no wrapper here
        model.save(tmp_path / "agent.zip")
        loaded = UAMBRLSAC.load(tmp_path / "agent.zip", env=env)  # the saved mode, not the default, is checked
        assert loaded.novelty_reward == "model" and loaded.virtual_novelty() is None
        assert loaded.virtual_data_kwargs == {"novelty_reward": "model"}
        with pytest.raises(ValueError, match="DummyVecEnv"):
            UAMBRLSAC.load(tmp_path / "agent.zip", env=env, virtual_data_kwargs={"novelty_reward": "recompute"})
        with pytest.raises(ValueError, match="novelty_reward"):
            UAMBRLSAC.load(tmp_path / "agent.zip", env=env, virtual_data_kwargs={"novelty_reward": "predict"})
    finally:
        env.close()


class ChannelLastImages(gym.Env):
    """Random (64, 64, 1) uint8 frames: a channel-last image env."""

    observation_space = gym.spaces.Box(0, 255, (64, 64, 1), np.uint8)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


def test_reward_terms_read_channel_last_images_and_the_newest_frame_of_a_stack():
    from sb3_uambrl.wrappers import NGUReward

    ngu = NGUReward(ChannelLastImages(), seed=0)
    ngu.reset(seed=0)
    for _ in range(20):
        ngu.step(np.zeros(1, dtype=np.float32))
    images = np.stack([ngu.observation_space.sample() for _ in range(5)])  # (5, 64, 64, 1)
    expected = [ngu.weight * ngu.bonus(ngu.novelty(image)) for image in images]
    np.testing.assert_allclose(ngu.reward_terms(images), expected, rtol=1e-4, atol=1e-3)
    older = np.stack([ngu.observation_space.sample() for _ in range(5)])
    stacked = np.concatenate([older, images], axis=-1)  # VecFrameStack: the newest frame last
    np.testing.assert_allclose(ngu.reward_terms(stacked), expected, rtol=1e-4, atol=1e-3)
    # through SB3's VecTransposeImage the agent sees (5, 1, 64, 64): VirtualNovelty turns it back
    model = UAMBRLSAC("CnnPolicy", NGUReward(ChannelLastImages(), seed=0), **TINY)
    novelty = model.virtual_novelty()
    assert novelty is not None and novelty.transposed
    channel_first = th.as_tensor(images).movedim(-1, 1)
    np.testing.assert_allclose(novelty(channel_first).numpy(), novelty.wrapper.reward_terms(images), rtol=1e-4)
