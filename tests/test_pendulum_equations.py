"""The Pendulum test double reproduces Pendulum-v1 step for step, and the measured exact-model ceiling
(``ExactModelUAMBRLSAC``, copies of the simulator) runs on Pendulum and stores what the equations give."""

import gymnasium as gym
import numpy as np
import torch as th
from pendulum_equations import PendulumOracleEnsemble

from sb3_uambrl.experiments.driving_jobs import algorithm_kwargs, load_results, run_job
from sb3_uambrl.experiments.exact_model import ExactModelUAMBRLSAC


def test_oracle_matches_the_simulator():
    env = gym.make("Pendulum-v1")
    model = PendulumOracleEnsemble(env.observation_space, env.action_space, ensemble_size=3)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    for _ in range(250):
        action = rng.uniform(-1, 1, size=1).astype(np.float32)  # policy space; the env takes 2x
        next_obs, reward, terminated, truncated, _ = env.step(2.0 * action)
        prediction = model(th.as_tensor(obs)[None], th.as_tensor(action)[None])
        assert prediction.normalized.shape == (3, 1, 4)
        assert float(model.uncertainty(prediction)[0]) == 0.0
        predicted_obs, predicted_reward = model.decode(th.as_tensor(obs)[None], prediction.normalized[1])
        np.testing.assert_allclose(predicted_obs[0].numpy(), next_obs, atol=1e-4)
        assert abs(float(predicted_reward[0]) - reward) < 1e-4
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()


def test_the_snapshot_ceiling_on_pendulum_stores_the_equations_transitions():
    model = ExactModelUAMBRLSAC(
        "MlpPolicy", "Pendulum-v1", learning_starts=50, n_rollouts=8, rollout_freq=5, batch_size=32, snapshot_capacity=40, seed=0
    )
    model.learn(80)
    buffer = model.model_buffer
    n = buffer.size()
    assert n > 0 and model.counts["virtual_transitions"] == n
    equations = PendulumOracleEnsemble(model.observation_space, model.action_space, ensemble_size=1)
    obs, actions = th.as_tensor(buffer.observations[:n, 0]), th.as_tensor(buffer.actions[:n, 0])
    expected_obs, expected_reward = equations.decode(obs, equations(obs, actions).normalized[0])
    np.testing.assert_allclose(buffer.next_observations[:n, 0], expected_obs.numpy(), atol=1e-4)
    np.testing.assert_allclose(buffer.rewards[:n, 0], expected_reward.numpy(), atol=1e-4)
    assert model.last_rollouts["k_star"].tolist() == [model.k_base] * 8  # sigma^2 = 0: eq. (18) gives k_base


def test_the_runner_gives_the_ceiling_the_driving_settings_only_on_driving_tasks(tmp_path):
    pendulum, _ = algorithm_kwargs("uambrl_sac_exact", "Pendulum-v1", 0, None)
    urban, _ = algorithm_kwargs("uambrl_sac_exact", "uambrl/Urban-v0", 0, None)
    assert "virtual_image" not in pendulum and urban["virtual_image"] == "predicted"
    path = run_job(
        "uambrl_sac_exact",
        "Pendulum-v1",
        0,
        120,
        tmp_path,
        overrides={"learning_starts": 60, "n_rollouts": 4, "rollout_freq": 20, "batch_size": 16},
        eval_freq=60,
        eval_episodes=1,
        checkpoint_freq=0,
    )
    (result,) = load_results(tmp_path)
    assert path.name == result["file"] and [e["step"] for e in result["evals"]] == [60, 120]
    assert result["cpu_s"]["snapshots"] > 0 and result["model"]["injections"]
