"""The k-step error of kept rollouts: sub-trajectories stay inside one episode and behind the write
position, an exact model has zero error over its whole horizon, and UAMBRLSAC logs it per refit."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch as th
from pendulum_equations import PendulumOracleEnsemble
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_uambrl import UAMBRLSAC
from sb3_uambrl.uambrl.horizon import Truncation
from sb3_uambrl.uambrl.multistep_error import multistep_error, sample_subtrajectories


def filled_buffer(size: int, n_added: int, episode_length: int) -> ReplayBuffer:
    space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)
    buffer = ReplayBuffer(size, space, gym.spaces.Box(-1, 1, (1,), np.float32), n_envs=1)
    for t in range(n_added):
        done = (t + 1) % episode_length == 0
        buffer.add(
            np.array([[t]], np.float32),
            np.array([[t + 1]], np.float32),
            np.zeros((1, 1), np.float32),
            np.zeros(1),
            np.array([done]),
            [{}],
        )
    return buffer


def _pendulum_buffer(n: int = 300):
    env = gym.make("Pendulum-v1")
    buffer = ReplayBuffer(500, env.observation_space, env.action_space, n_envs=1)
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(n):
        action = rng.uniform(-1, 1, 1).astype(np.float32)
        next_obs, reward, terminated, truncated, _ = env.step(2.0 * action)
        buffer.add(
            obs[None],
            next_obs[None],
            action[None],
            np.array([reward]),
            np.array([terminated or truncated]),
            [{"TimeLimit.truncated": truncated and not terminated}],
        )
        obs = next_obs if not (terminated or truncated) else env.reset()[0]
    return env, buffer


def test_subtrajectories_stay_in_one_episode_and_behind_the_write_position():
    buffer = filled_buffer(size=50, n_added=137, episode_length=9)  # wrapped: rows hold t = 87..136
    rows, envs = sample_subtrajectories(buffer, length=4, n=200, rng=np.random.default_rng(0))
    t = buffer.observations[rows, envs[:, None], 0]
    assert len(rows) > 10 and (envs == 0).all()
    assert (np.diff(t, axis=1) == 1).all()  # consecutive transitions: no wrap past the write position
    assert ((t[:, :-1] + 1) % 9 != 0).all()  # no episode ends before the last transition
    assert sample_subtrajectories(filled_buffer(50, 3, 9), length=4, n=5, rng=np.random.default_rng(0)) is None


def test_an_exact_model_has_no_error_over_its_horizon():
    env, buffer = _pendulum_buffer()
    oracle = PendulumOracleEnsemble(env.observation_space, env.action_space, ensemble_size=3)
    truncation = Truncation("adaptive", k_base=5, omega=20, k_max=10, threshold=0.225)
    result = multistep_error(oracle, buffer, truncation, noise_std=0.0, n=32, rng=np.random.default_rng(1))
    assert result.kept == [1.0] * 5 + [0.0] * 5  # sigma^2 = 0: k* = k_base
    assert result.error[:5] == [0.0] * 5 and all(np.isnan(result.error[5:]))


def test_uambrl_logs_the_k_step_error_of_kept_rollouts_per_refit():
    model = UAMBRLSAC(
        "MlpPolicy",
        "Pendulum-v1",
        learning_starts=200,
        batch_size=16,
        model_fit_kwargs={"max_gradient_steps": 5},
        uncertainty="disagreement",
        seed=0,
    )
    model.learn(210)
    result = model.last_multistep
    assert result is not None and len(result.error) == len(result.kept) == 10
    assert all(1.0 >= a >= b >= 0.0 for a, b in zip(result.kept, result.kept[1:]))  # kept only shrinks
    assert model.logger.name_to_value["model/k_step_kept_1"] == result.kept[0]
    assert np.isfinite(result.error[0]) and result.error[0] > 0


def test_runs_mask_the_steps_after_an_episode_end_and_past_the_write_position():
    from sb3_uambrl.uambrl.multistep_error import run_rows

    buffer = filled_buffer(size=50, n_added=137, episode_length=9)  # rows hold t = 87..136, oldest at row 37
    rows, valid = run_rows(buffer, np.array([38, 35, 40]), np.zeros(3, dtype=np.int64), length=4)
    # t = 88: the episode ends at t = 89; t = 135: t = 136 is the newest; t = 90: a whole run
    assert valid.tolist() == [[True, True, False, False], [True, True, False, False], [True] * 4]
    assert rows[1].tolist() == [35, 36, 37, 38]
    _, valid = run_rows(filled_buffer(size=50, n_added=20, episode_length=100), np.array([18]), np.zeros(1, dtype=np.int64), 4)
    assert valid.tolist() == [[True, True, False, False]]  # not full: rows 0..19 written


def test_an_exact_models_open_loop_errors_are_zero_and_nan_past_an_episode_end():
    from sb3_uambrl.uambrl.multistep_error import open_loop_errors, real_runs

    env, buffer = _pendulum_buffer()
    oracle = PendulumOracleEnsemble(env.observation_space, env.action_space, ensemble_size=3)
    runs = real_runs(buffer, np.array([10, 197, 250]), length=5)  # the first episode's time limit ends at row 199
    errors = open_loop_errors(oracle, runs)
    assert runs.valid.tolist() == [[True] * 5, [True, True, True, False, False], [True] * 5]
    assert th.equal(th.isnan(errors), ~runs.valid) and float(errors[runs.valid].abs().max()) < 1e-10
    assert runs.terminals.sum() == 0  # a time limit is no terminal


def test_the_weighted_prediction_is_the_chosen_members_mean_and_ignores_the_others():
    from sb3_uambrl.models import VectorEnsembleModel
    from sb3_uambrl.uambrl.multistep_error import weighted_prediction

    space = gym.spaces.Box(-1, 1, (2,), np.float32)
    model = VectorEnsembleModel(space, gym.spaces.Box(-1, 1, (1,), np.float32), ensemble_size=3, seed=0, hidden_sizes=(8,))
    obs, actions = th.rand(4, 2), th.rand(4, 1)
    with th.no_grad():
        prediction = model(obs, actions)
    broken = prediction._replace(normalized=prediction.normalized.clone())
    broken.normalized[2] = float("nan")  # member 2 diverged
    weights = th.tensor([[1.0, 0, 0], [0, 1, 0], [1, 1, 0], [1, 1, 0]])
    mean = weighted_prediction(broken, weights)
    assert mean.normalized.shape == (1, 4, prediction.normalized.shape[-1])
    assert th.allclose(mean.normalized[0, 0], prediction.normalized[0, 0])
    assert th.allclose(mean.normalized[0, 1], prediction.normalized[1, 1])
    assert th.allclose(mean.normalized[0, 2:], prediction.normalized[:2, 2:].mean(dim=0))
