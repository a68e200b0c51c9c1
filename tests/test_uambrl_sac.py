"""UAMBRLSAC end to end on Pendulum-v1: the Dyna loop, mixing, NaN safety, save/load, bad input."""

import math
import re
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize
from stable_baselines3.common.save_util import load_from_zip_file

from sb3_uambrl import UAMBRLSAC
from sb3_uambrl.uambrl.mixed_sampler import MixedSampler

TINY = dict(
    learning_starts=100,
    buffer_size=2_000,
    batch_size=32,
    policy_kwargs=dict(net_arch=[32, 32]),
    model_kwargs=dict(hidden_sizes=(32, 32)),
    model_train_freq=100,
    model_epochs=2,
    n_rollouts=16,
    rollout_freq=5,
    model_buffer_size=1_000,
    uncertainty="disagreement",  # the loop's mechanics: a 2-epoch model must still roll out (calibrated: k* = 0)
    seed=0,
)


@pytest.fixture(scope="module")
def trained():
    model = UAMBRLSAC("MlpPolicy", "Pendulum-v1", **TINY)
    model.learn(300)
    return model


def test_subclasses_sac_and_exposes_ensemble_and_model_buffer(trained):
    assert isinstance(trained, SAC)
    assert isinstance(trained.ensemble, th.nn.Module)
    assert trained.ensemble.ensemble_size == 5
    assert isinstance(trained.model_buffer, ReplayBuffer)


def test_learn_adds_virtual_transitions(trained):
    assert trained.model_fits == 3  # at 100, 200 and 300 steps
    assert trained.model_buffer.size() > 0
    assert trained.counts["virtual_transitions"] >= trained.model_buffer.size()
    n = trained.model_buffer.size()
    assert np.isfinite(trained.model_buffer.observations[:n]).all()
    assert np.isfinite(trained.model_buffer.rewards[:n]).all()
    # virtual states lie in the observation space (predictions are clipped to it)
    obs = trained.model_buffer.next_observations[:n, 0]
    assert np.all(obs <= trained.observation_space.high + 1e-6) and np.all(obs >= trained.observation_space.low - 1e-6)
    logged = trained.logger.name_to_value
    for key in ("uambrl/k_star_mean", "uambrl/model_buffer_size", "model/disagreement", "train/real_fraction"):
        assert key in logged, key
    # D_M outgrows D_E here, so the proportional split is capped at 1 - real_ratio = 0.5 (a binomial draw per batch)
    assert trained.model_buffer.size() > trained.replay_buffer.size()
    assert logged["train/real_fraction"] == pytest.approx(0.5, abs=0.1)


@pytest.mark.parametrize("env_id, policy, model", [
    ("Pendulum-v1", "MlpPolicy", {"model_kwargs": {"hidden_sizes": [16]}}),
    ("uambrl/Urban-v0", "MultiInputPolicy", {"model_batch_size": 8, "model_max_gradient_steps": 2}),  # the image model
])
def test_without_virtual_data_in_its_batches_the_agent_is_sac_draw_for_draw(env_id, policy, model):
    """Refits and rollouts draw from the model's own streams: with ``real_ratio=1`` (D_M filled, never
    sampled) the actor and critics end as SAC's on the same seed, so the two sides of a comparison differ
    only in what virtual data does."""
    import sb3_uambrl.envs  # noqa: F401  (registers the driving ids)

    sac_kwargs = {"learning_starts": 40, "batch_size": 8, "buffer_size": 300, "seed": 3, "train_freq": 1, "gradient_steps": 1,
                  "policy_kwargs": {"net_arch": [32, 32]}}
    sac = SAC(policy, env_id, **sac_kwargs).learn(100)
    agent = UAMBRLSAC(policy, env_id, real_ratio=1.0, ensemble_size=2, model_train_freq=40, rollout_freq=10, n_rollouts=8, rollout_horizon=2,
                      model_buffer_size=200, **model, **sac_kwargs).learn(100)
    assert agent.model_fits >= 2 and agent.model_buffer.size() > 0  # the model fitted and rolled out
    for mine, theirs in zip(agent.policy.state_dict().values(), sac.policy.state_dict().values()):
        assert th.equal(mine, theirs)


def test_model_seed_redraws_the_model_and_nothing_of_sacs_own_draws():
    """``model_seed`` seeds the model's streams apart from ``seed``: with ``real_ratio=1`` the policy stays SAC's
    draw for draw whatever the model's seed, while the ensemble and D_M differ; by default it is ``seed``."""
    kwargs = {"learning_starts": 40, "batch_size": 8, "buffer_size": 300, "seed": 3, "real_ratio": 1.0, "ensemble_size": 2,
              "model_train_freq": 40, "rollout_freq": 10, "n_rollouts": 8, "rollout_horizon": 2, "model_buffer_size": 200,
              "model_kwargs": {"hidden_sizes": [16]}, "policy_kwargs": {"net_arch": [32, 32]}}
    default, same, other = (UAMBRLSAC("MlpPolicy", "Pendulum-v1", **kwargs, **extra).learn(100)
                            for extra in ({}, {"model_seed": 3}, {"model_seed": 4}))
    for agent in (same, other):
        for mine, theirs in zip(agent.policy.state_dict().values(), default.policy.state_dict().values()):
            assert th.equal(mine, theirs)
    size = default.model_buffer.size()
    assert same.model_buffer.size() == size and np.array_equal(same.model_buffer.rewards[:size], default.model_buffer.rewards[:size])
    assert not np.array_equal(other.model_buffer.rewards[:size], default.model_buffer.rewards[:size])
    assert not all(th.equal(a, b) for a, b in zip(other.ensemble.state_dict().values(), default.ensemble.state_dict().values()))
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="model_seed"):
            UAMBRLSAC("MlpPolicy", "Pendulum-v1", model_seed=bad)


def test_mixing_honours_real_ratio():
    space = gym.spaces.Box(-1, 1, (1,))
    real, virtual = ReplayBuffer(100, space, space), ReplayBuffer(100, space, space)
    for buffer, marker in ((real, 0.0), (virtual, 1.0)):
        for _ in range(20):
            buffer.add(np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 1)), np.array([marker]), np.array([False]), [{}])
    for ratio, expected_real in ((0.25, 16), (0.0, 0), (1.0, 64), (0.5, 32)):
        batch = MixedSampler(real, virtual, ratio, mixing="fixed").sample(64)
        assert batch.rewards.shape == (64, 1)
        assert int((batch.rewards == 0).sum()) == expected_real
    empty = ReplayBuffer(100, space, space)
    for mixing in ("fixed", "proportional"):
        assert int((MixedSampler(real, empty, 0.1, mixing).sample(64).rewards == 0).sum()) == 64  # nothing virtual yet


def test_proportional_mixing_never_replays_a_small_model_buffer_more_than_real_data():
    space = gym.spaces.Box(-1, 1, (1,))
    real, virtual = ReplayBuffer(2000, space, space), ReplayBuffer(2000, space, space)
    for buffer, marker, n in ((real, 0.0, 1000), (virtual, 1.0, 10)):
        for _ in range(n):
            buffer.add(np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 1)), np.array([marker]), np.array([False]), [{}])
    sampler = MixedSampler(real, virtual, 0.5, rng=np.random.default_rng(0))
    assert sampler.virtual_share() == pytest.approx(10 / 1010)
    virtual_rows = sum(int((sampler.sample(64).rewards == 1).sum()) for _ in range(500))
    assert virtual_rows / (500 * 64) == pytest.approx(10 / 1010, rel=0.15)  # as one pool: ~1% virtual
    for _ in range(1990):  # a large D_M: capped at 1 - real_ratio
        virtual.add(np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 1)), np.array([1.0]), np.array([False]), [{}])
    assert MixedSampler(real, virtual, 0.5).virtual_share() == 0.5 and MixedSampler(real, virtual, 0.8).virtual_share() == pytest.approx(0.2)
    with pytest.raises(ValueError, match="mixing"):
        MixedSampler(real, virtual, 0.5, mixing="half")


def test_a_nan_member_never_reaches_the_model_buffer():
    model = UAMBRLSAC("MlpPolicy", "Pendulum-v1", **TINY)
    model.learn(120)
    assert model.model_buffer.size() > 0
    with th.no_grad():
        model.ensemble.network.layers[-1].bias[2].fill_(math.nan)  # member 2 now predicts NaN
    size, dropped = model.model_buffer.size(), model.counts["nonfinite_dropped"]
    model.inject_rollouts()
    assert model.counts["nonfinite_dropped"] - dropped == model.n_rollouts
    assert model.model_buffer.size() == size  # nothing stored
    assert np.isfinite(model.model_buffer.observations).all() and np.isfinite(model.model_buffer.rewards).all()
    assert model.logger.name_to_value["uambrl/nonfinite_dropped"] >= model.n_rollouts


def test_fixed_horizon_ablation():
    model = UAMBRLSAC("MlpPolicy", "Pendulum-v1", rollout_horizon=2, **TINY)
    model.learn(110)
    assert model.logger.name_to_value["uambrl/k_star_min"] == 2 == model.logger.name_to_value["uambrl/k_star_max"]
    assert model.counts["truncated_uncertainty"] == 0


def test_user_termination_fn():
    model = UAMBRLSAC("MlpPolicy", "Pendulum-v1", termination_fn=lambda o, a, n: th.ones(len(o), dtype=th.bool), **TINY)
    model.learn(110)
    n = model.model_buffer.size()
    assert n == model.counts["rollouts"]  # every rollout ends after one step
    assert np.all(model.model_buffer.dones[:n] == 1.0)
    assert model.ensemble.learn_termination is False


def test_save_load_round_trip(trained, tmp_path):
    path = tmp_path / "uambrl.zip"
    trained.save(path)
    data, params, _ = load_from_zip_file(path)
    assert "model_buffer" not in data and "ensemble" in params and "model_optimizer" in params
    loaded = UAMBRLSAC.load(path, env=make_vec_env("Pendulum-v1", n_envs=1, seed=1))
    obs = np.random.default_rng(0).uniform(-1, 1, size=(8, 3)).astype(np.float32)
    np.testing.assert_array_equal(trained.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    for (name, a), (_, b) in zip(trained.ensemble.state_dict().items(), loaded.ensemble.state_dict().items()):
        assert th.equal(a, b), name  # weights and normalisation statistics
    x, u = th.as_tensor(obs), th.zeros(8, 1)
    assert th.equal(trained.ensemble(x, u).normalized, loaded.ensemble(x, u).normalized)
    assert loaded.model_optimizer.state_dict()["state"].keys() == trained.model_optimizer.state_dict()["state"].keys()
    assert np.array_equal(loaded._bootstrap_counts, trained._bootstrap_counts)
    fits, steps = loaded.model_fits, loaded.num_timesteps
    loaded.learn(200, reset_num_timesteps=False)
    assert loaded.num_timesteps == steps + 200 and loaded.model_fits == fits + 2
    assert loaded.model_buffer.size() > 0


def test_model_buffer_save_load(trained, tmp_path):
    trained.save_model_buffer(tmp_path / "dm.pkl")
    fresh = UAMBRLSAC("MlpPolicy", "Pendulum-v1", **TINY)
    fresh.load_model_buffer(tmp_path / "dm.pkl")
    assert fresh.model_buffer.size() == trained.model_buffer.size()
    np.testing.assert_array_equal(fresh.model_buffer.observations, trained.model_buffer.observations)


def test_vec_env_with_several_envs_and_progress_bar():
    env = make_vec_env("Pendulum-v1", n_envs=2, seed=0)
    model = UAMBRLSAC("MlpPolicy", env, **TINY)
    model.learn(300, progress_bar=True)
    assert model.num_timesteps == 300
    assert model.model_fits >= 2 and model.model_buffer.size() > 0
    data, slots = model.real_transitions()
    assert len(data) == 300 and len(np.unique(slots)) == 300


@pytest.mark.parametrize(
    ("n_envs", "train_freq", "gradient_steps", "expected"),
    [(1, 1, 1, 50), (1, 1, 10, 500), (2, 1, 1, 25), (1, 4, 1, 13), (1, 1, -1, 50), (1, (1, "episode"), 5, 50)],
)
def test_auto_refit_cap_matches_sac_updates(n_envs, train_freq, gradient_steps, expected):
    """model_max_gradient_steps="auto": as many model steps per refit as SAC updates between refits."""
    env = make_vec_env("Pendulum-v1", n_envs=n_envs, seed=0)
    model = UAMBRLSAC("MlpPolicy", env, train_freq=train_freq, gradient_steps=gradient_steps, model_train_freq=50)
    assert model.model_gradient_step_cap() == expected
    assert UAMBRLSAC("MlpPolicy", env, model_max_gradient_steps=7).model_gradient_step_cap() == 7


def test_refits_respect_the_gradient_step_cap():
    model = UAMBRLSAC("MlpPolicy", "Pendulum-v1", learning_starts=200, model_train_freq=20, model_epochs=50, model_patience=50,
                      model_batch_size=16, n_rollouts=4, batch_size=32, seed=0)
    model.learn(221)  # one fit at 200 steps (180 training rows: 12 steps per epoch), one at 220
    assert model.model_fits == 2
    assert model.logger.name_to_value["model/gradient_steps"] <= 20  # the auto cap: 20 SAC updates per refit
    assert model.logger.name_to_value["model/gradient_steps"] > 0


def test_the_first_refit_takes_the_warmup_cap(monkeypatch):
    import sb3_uambrl.uambrl.uambrl_sac as module

    caps, fit = [], module.fit_ensemble

    def recording_fit(*args, **kwargs):
        caps.append(kwargs["max_gradient_steps"])
        return fit(*args, **kwargs)

    monkeypatch.setattr(module, "fit_ensemble", recording_fit)
    model = UAMBRLSAC("MlpPolicy", "Pendulum-v1", learning_starts=200, model_train_freq=20, model_epochs=50, model_patience=50,
                      model_batch_size=16, n_rollouts=4, batch_size=32, model_max_gradient_steps=3,
                      model_warmup_gradient_steps=30, seed=0)
    assert model.model_gradient_step_cap(first_refit=True) == 30 and model.model_gradient_step_cap() == 3
    model.learn(241)  # refits at 200, 220 and 240
    assert caps == [30, 3, 3]
    assert model.logger.name_to_value["model/gradient_steps"] == 3
    assert UAMBRLSAC("MlpPolicy", "Pendulum-v1", model_max_gradient_steps=7).model_gradient_step_cap(first_refit=True) == 7
    for bad in (0, 2.5, "many"):
        with pytest.raises(ValueError, match="model_warmup_gradient_steps must be None or an int >= 1"):
            UAMBRLSAC("MlpPolicy", "Pendulum-v1", model_warmup_gradient_steps=bad)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(ensemble_size=1),
        dict(ensemble_size=2.5),
        dict(real_ratio=1.5),
        dict(real_ratio=-0.1),
        dict(real_ratio=float("nan")),
        dict(k_base=-1.0),
        dict(omega=-0.5),
        dict(omega=float("inf")),
        dict(k_max=-1),
        dict(k_max=0),
        dict(rollout_horizon=0),
        dict(model_max_gradient_steps=0),
        dict(model_max_gradient_steps="fast"),
        dict(k_base=float("nan")),
        dict(rollout_horizon="long"),
        dict(rollout_horizon=-2),
        dict(model_learning_rate=0.0),
        dict(model_batch_size=0),
        dict(n_rollouts=0),
        dict(model_holdout_ratio=1.0),
        dict(model_noise_std=float("nan")),
        dict(uncertainty_threshold=-1.0),
        dict(n_steps=3),
        dict(rollout_start_window=0),
        dict(rollout_start_window=2.5),
        dict(rollout_start_window=True),
    ],
)
def test_bad_arguments_raise_value_error(kwargs):
    with pytest.raises(ValueError):
        UAMBRLSAC("MlpPolicy", "Pendulum-v1", **kwargs)


def test_rollout_start_window_draws_starts_from_the_newest_real_transitions():
    """rollout_start_window=N: every start state is one of D_E's last N observations, also after the
    buffer wraps; the default draws from all of D_E."""
    model = UAMBRLSAC("MlpPolicy", "Pendulum-v1", **{**TINY, "buffer_size": 250}, rollout_start_window=20)
    model.learn(300)  # 300 steps into 250 rows: the buffer has wrapped
    buffer = model.replay_buffer
    assert buffer.full
    newest = buffer.observations[(buffer.pos - np.arange(1, 21)) % buffer.buffer_size, 0]
    older = buffer.observations[(buffer.pos - np.arange(21, 251)) % buffer.buffer_size, 0]
    np.random.seed(0)
    starts = model.rollout_start_states().cpu().numpy()
    assert len(starts) == TINY["n_rollouts"]
    assert all(np.isclose(newest, start).all(axis=1).any() for start in starts)
    model.rollout_start_window = None  # Table I line 8: uniform over D_E, so older rows appear
    np.random.seed(0)
    uniform = np.concatenate([model.rollout_start_states().cpu().numpy() for _ in range(10)])
    assert any(np.isclose(older, start).all(axis=1).any() for start in uniform)


def test_sac_checks_still_apply():
    with pytest.raises(AssertionError):  # SB3's own check: SAC needs continuous actions
        UAMBRLSAC("MlpPolicy", "CartPole-v1")


def test_vec_normalize_keeps_raw_states_and_normalizes_for_the_actor():
    """Both buffers hold raw states (the model predicts raw dynamics); the actor sees normalised ones."""
    env = VecNormalize(make_vec_env("Pendulum-v1", n_envs=1, seed=0), norm_reward=False)
    model = UAMBRLSAC("MlpPolicy", env, **TINY)
    model.learn(200)
    virtual = model.model_buffer.observations[: model.model_buffer.size(), 0]
    assert len(virtual) > 0
    assert np.abs(virtual[:, :2]).max() <= 1.0 + 1e-6  # cos, sin: raw, not standardised
    raw = th.as_tensor(virtual[:8])
    normalized = th.as_tensor(env.normalize_obs(virtual[:8]))
    assert not th.allclose(raw, normalized)
    th.manual_seed(0)
    actions = model._rollout_action(raw)
    th.manual_seed(0)
    assert th.allclose(actions, model.actor(normalized, deterministic=False))


def test_loading_a_plain_sac_zip_says_what_is_missing_and_the_recipe_works(tmp_path):
    sac = SAC("MlpPolicy", "Pendulum-v1", learning_starts=10, batch_size=8, seed=0)
    sac.learn(20)
    sac.save(tmp_path / "sac")
    with pytest.raises(ValueError, match=r"not saved by UAMBRLSAC.*ensemble\.pth.*load_state_dict"):
        UAMBRLSAC.load(tmp_path / "sac")
    # the message's recipe: a new UAMBRLSAC that starts from the SAC policy
    sac = SAC.load(tmp_path / "sac")
    model = UAMBRLSAC(type(sac.policy), "Pendulum-v1", policy_kwargs=sac.policy_kwargs)
    model.policy.load_state_dict(sac.policy.state_dict())
    obs = np.zeros((1, 3), dtype=np.float32)
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], sac.predict(obs, deterministic=True)[0])


@pytest.mark.parametrize("content", ["garbage", "truncated"])
def test_loading_a_broken_zip_names_the_file(content, tmp_path):
    path = tmp_path / "agent.zip"
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("data", "{}")
        archive.writestr("ensemble.pth", b"0" * 4000)
    data = path.read_bytes()
    path.write_bytes(b"not a zip at all" if content == "garbage" else data[: len(data) // 2])
    with pytest.raises(ValueError, match=rf"{re.escape(str(path))} is not a readable zip") as caught:
        UAMBRLSAC.load(path)
    assert isinstance(caught.value.__cause__, zipfile.BadZipFile)


def test_loading_a_missing_file_reports_the_path_the_user_gave(tmp_path):
    with pytest.raises(FileNotFoundError, match=rf"no such file: {re.escape(str(tmp_path / 'nope.zip'))}$"):
        UAMBRLSAC.load(str(tmp_path / "nope.zip"))  # not 'nope.zip.zip'
    with pytest.raises(FileNotFoundError, match=rf"{re.escape(str(tmp_path / 'nope'))} \(nor .*nope\.zip\)"):
        UAMBRLSAC.load(tmp_path / "nope")


def test_the_policy_of_a_uambrl_zip_is_an_sb3_policy_on_its_own(tmp_path):
    model = UAMBRLSAC("MlpPolicy", "Pendulum-v1", learning_starts=10, batch_size=8, model_max_gradient_steps=2, seed=0)
    model.learn(20)
    model.policy.save(tmp_path / "policy.zip")
    policy = type(model.policy).load(tmp_path / "policy.zip")
    obs = np.ones((1, 3), dtype=np.float32)
    np.testing.assert_array_equal(policy.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])


class _NaNObservations(gym.ObservationWrapper):
    """Replaces every observation with NaN with probability ``p`` (a faulty sensor)."""

    def __init__(self, env: gym.Env, p: float, seed: int) -> None:
        super().__init__(env)
        self.p, self.rng = p, np.random.default_rng(seed)

    def observation(self, observation):
        return np.full_like(observation, np.nan) if self.rng.random() < self.p else observation


def test_non_finite_real_rows_are_kept_out_of_the_model_and_counted():
    env = _NaNObservations(gym.make("Pendulum-v1"), p=0.03, seed=0)
    model = UAMBRLSAC("MlpPolicy", env, learning_starts=10_000, model_max_gradient_steps=5, seed=0)
    model.learn(400)  # random actions only: nothing trains before learning_starts
    data, _ = UAMBRLSAC.real_transitions(model)
    model.fit_model()
    expected = int((~np.isfinite(model.replay_buffer.observations[:400]).all(axis=-1)
                    | ~np.isfinite(model.replay_buffer.next_observations[:400]).all(axis=-1)).sum())
    assert expected > 0 and model.nonfinite_rows == expected
    assert model.logger.name_to_value["model/nonfinite_rows"] == expected
    assert len(data) == 400 - expected and bool(th.isfinite(data.observations).all())
    assert all(bool(th.isfinite(p).all()) for p in model.ensemble.parameters())
    assert all(bool(th.isfinite(b).all()) for b in model.ensemble.buffers())
