"""MAB-SAC: bootstrapped critic heads learn only from their masked rows, imagined batches follow the
heads' normalised variance (none at zero variance), rollouts start from the current real state, and the
agent trains, logs and round-trips through save/load."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_uambrl import MABSAC

TINY = dict(
    learning_starts=64,
    batch_size=16,
    model_train_freq=64,
    model_fit_kwargs={"max_gradient_steps": 3},
    ensemble_size=2,
    model_buffer_size=500,
    n_heads=3,
    seed=0,
    policy_kwargs=dict(net_arch=[32, 32]),
)  # small nets: the mechanics, not the fit


def make(**kwargs) -> MABSAC:
    return MABSAC("MlpPolicy", "Pendulum-v1", **{**TINY, **kwargs})


def head_parameters(agent: MABSAC, head: int) -> list[th.Tensor]:
    return [p.detach().clone() for p in agent.critic.q_networks[head].parameters()]


def test_a_head_whose_mask_is_empty_never_moves():
    agent = make()
    agent.learn(70)  # D_E filled, a few updates done
    agent._head_masks[:, 0] = False
    agent._head_masks[:, 1:] = True
    frozen, moving = head_parameters(agent, 0), head_parameters(agent, 1)
    agent.critic.optimizer.state.clear()  # Adam moments from earlier masked-in rows would still move it
    agent.train(gradient_steps=5, batch_size=16)
    assert all(th.equal(a, b) for a, b in zip(frozen, head_parameters(agent, 0)))
    assert not all(th.equal(a, b) for a, b in zip(moving, head_parameters(agent, 1)))


def test_identical_heads_have_zero_variance_and_never_draw_imagined_batches():
    agent = make(mask_probability=1.0)
    for net in agent.critic.q_networks[1:]:  # every head equal: no disagreement, so no imagination
        net.load_state_dict(agent.critic.q_networks[0].state_dict())
    agent.critic_target.load_state_dict(agent.critic.state_dict())
    agent.learn(260)  # one Pendulum episode (200 steps) and then some; D_M filled by rollouts
    assert agent.max_episode_variance == 0.0 and agent.imagination_probability == 0.0
    assert agent.model_buffer.size() > 0
    assert agent.updates["imagined"] == 0 and agent.updates["imagined_skipped"] > 0


def test_imagined_batches_follow_the_normalised_head_variance():
    agent = make()
    agent.learn(70)
    assert agent.model_buffer.size() > 0
    agent.updates = {"real": 0, "imagined": 0, "imagined_skipped": 0}
    agent.last_episode_variance, agent.max_episode_variance = 0.25, 1.0
    assert agent.imagination_probability == 0.25
    agent.imagined_gradient_steps = 400
    agent.train(gradient_steps=1, batch_size=8)
    fraction = agent.updates["imagined"] / 400
    assert 0.18 < fraction < 0.32  # Binomial(400, 0.25): +-3.5 sigma
    agent.last_episode_variance = 1.0  # the most uncertain episode so far: every imagined update is taken
    agent.train(gradient_steps=1, batch_size=8)
    assert agent.updates["imagined"] - int(fraction * 400) == 400


def test_episode_variance_is_the_mean_head_variance_of_the_episode():
    agent = make(learning_starts=1000)
    agent.learn(200)  # exactly one Pendulum episode, random actions, no updates
    buffer = agent.replay_buffer
    variance = agent.head_variance(th.as_tensor(buffer.observations[:200, 0]), th.as_tensor(buffer.actions[:200, 0]))
    assert agent.last_episode_variance == pytest.approx(float(variance.mean()), rel=1e-5)
    assert agent.max_episode_variance == agent.last_episode_variance > 0
    assert agent.imagination_probability == 1.0


def test_rollouts_start_from_the_current_real_state_with_the_fixed_depth():
    agent = make(n_rollouts=6, rollout_horizon=3)
    agent.learn(70)
    starts = agent.rollout_start_states()
    assert starts.shape == (6, 3)
    np.testing.assert_allclose(starts.numpy(), np.repeat(agent._last_obs, 6, axis=0))
    assert agent.last_rollouts["lengths"].max() == 3 and (agent.last_rollouts["k_star"] == 3).all()
    assert agent.last_rollouts["cut_by_uncertainty"] == 0  # a fixed depth: no uncertainty cut


def test_mab_sac_logs_saves_and_loads(tmp_path):
    agent = make()
    agent.learn(120)
    logged = agent.logger.name_to_value
    assert {"mab/head_variance", "mab/imagination_probability", "mab/imagined_batch_fraction"} <= set(logged)
    agent.save(tmp_path / "mab")
    loaded = MABSAC.load(tmp_path / "mab", env=gym.make("Pendulum-v1"))
    assert (loaded.n_heads, loaded.mask_probability, loaded.rollout_horizon) == (3, 0.5, 5)
    assert len(loaded.critic.q_networks) == 3
    np.testing.assert_array_equal(loaded._head_masks, agent._head_masks)  # redrawn from the saved seed
    assert loaded.max_episode_variance == agent.max_episode_variance
    for a, b in zip(agent.policy.state_dict().values(), loaded.policy.state_dict().values()):
        assert th.equal(a, b)
    for a, b in zip(agent.ensemble.state_dict().values(), loaded.ensemble.state_dict().values()):
        assert th.equal(a, b)
    loaded.learn(30, reset_num_timesteps=False)


@pytest.mark.parametrize(
    "bad",
    [
        dict(n_heads=1),
        dict(mask_probability=0.0),
        dict(mask_probability=1.5),
        dict(imagined_gradient_steps=-1),
        dict(rollout_horizon="adaptive"),
        dict(policy_kwargs=dict(n_critics=2)),
    ],
)
def test_bad_arguments_raise(bad):
    with pytest.raises(ValueError):
        make(**bad)


def test_mab_sac_learns_a_few_steps_on_urban():
    env = gym.make("uambrl/Urban-v0")
    agent = MABSAC(
        "CnnPolicy",
        env,
        learning_starts=40,
        batch_size=8,
        buffer_size=200,
        model_train_freq=40,
        model_fit_kwargs={"max_gradient_steps": 1, "batch_size": 8},
        n_rollouts=2,
        rollout_horizon=2,
        rollout_freq=5,
        model_buffer_size=100,
        ensemble_size=2,
        n_heads=2,
        seed=0,
    )
    agent.learn(60)
    assert agent.model_buffer.size() > 0
    virtual = agent.model_buffer.sample(4)
    assert virtual.observations["image"].dtype == th.uint8
    assert all(bool(th.isfinite(p).all()) for p in agent.policy.parameters())
