"""UAMBRLSAC end to end on Pendulum-v1: the Dyna loop, mixing, NaN safety, save/load, bad input."""

import json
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
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.vec_env import VecNormalize

from sb3_uambrl import UAMBRLSAC
from sb3_uambrl.uambrl.arguments import GROUP_DEFAULTS, RENAMED, migrate_arguments
from sb3_uambrl.uambrl.mixed_sampler import MixedSampler

TINY = dict(
    learning_starts=100,
    buffer_size=2_000,
    batch_size=32,
    policy_kwargs=dict(net_arch=[32, 32]),
    model_kwargs=dict(hidden_sizes=(32, 32)),
    model_train_freq=100,
    model_fit_kwargs=dict(epochs=2),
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


@pytest.mark.parametrize(
    "env_id, policy, model",
    [
        ("Pendulum-v1", "MlpPolicy", {"model_kwargs": {"hidden_sizes": [16]}}),
        (
            "uambrl/Urban-v0",
            "MultiInputPolicy",
            {"model_fit_kwargs": {"batch_size": 8, "max_gradient_steps": 2}},
        ),  # the image model
    ],
)
def test_without_virtual_data_in_its_batches_the_agent_is_sac_draw_for_draw(env_id, policy, model):
    """Refits and rollouts draw from the model's own streams: with ``real_ratio=1`` (D_M filled, never
    sampled) the actor and critics end as SAC's on the same seed, so the two sides of a comparison differ
    only in what virtual data does."""
    import sb3_uambrl.envs  # noqa: F401  (registers the driving ids)

    sac_kwargs = {
        "learning_starts": 40,
        "batch_size": 8,
        "buffer_size": 300,
        "seed": 3,
        "train_freq": 1,
        "gradient_steps": 1,
        "policy_kwargs": {"net_arch": [32, 32]},
    }
    sac = SAC(policy, env_id, **sac_kwargs).learn(100)
    agent = UAMBRLSAC(
        policy,
        env_id,
        real_ratio=1.0,
        ensemble_size=2,
        model_train_freq=40,
        rollout_freq=10,
        n_rollouts=8,
        rollout_horizon=2,
        model_buffer_size=200,
        **model,
        **sac_kwargs,
    ).learn(100)
    assert agent.model_fits >= 2 and agent.model_buffer.size() > 0  # the model fitted and rolled out
    for mine, theirs in zip(agent.policy.state_dict().values(), sac.policy.state_dict().values()):
        assert th.equal(mine, theirs)


def test_model_seed_redraws_the_model_and_nothing_of_sacs_own_draws():
    """``model_kwargs["seed"]`` seeds the model's streams apart from ``seed``: with ``real_ratio=1`` the policy stays
    SAC's draw for draw whatever the model's seed, while the ensemble and D_M differ; by default it is ``seed``."""
    kwargs = {
        "learning_starts": 40,
        "batch_size": 8,
        "buffer_size": 300,
        "seed": 3,
        "real_ratio": 1.0,
        "ensemble_size": 2,
        "model_train_freq": 40,
        "rollout_freq": 10,
        "n_rollouts": 8,
        "rollout_horizon": 2,
        "model_buffer_size": 200,
        "model_kwargs": {"hidden_sizes": [16]},
        "policy_kwargs": {"net_arch": [32, 32]},
    }
    default, same, other = (
        UAMBRLSAC("MlpPolicy", "Pendulum-v1", **{**kwargs, "model_kwargs": {**kwargs["model_kwargs"], **extra}}).learn(100)
        for extra in ({}, {"seed": 3}, {"seed": 4})
    )
    assert (default.model_seed, same.model_seed, other.model_seed) == (None, 3, 4)  # the attribute keeps 0.1's name
    for agent in (same, other):
        for mine, theirs in zip(agent.policy.state_dict().values(), default.policy.state_dict().values()):
            assert th.equal(mine, theirs)
    size = default.model_buffer.size()
    assert same.model_buffer.size() == size and np.array_equal(
        same.model_buffer.rewards[:size], default.model_buffer.rewards[:size]
    )
    assert not np.array_equal(other.model_buffer.rewards[:size], default.model_buffer.rewards[:size])
    assert not all(th.equal(a, b) for a, b in zip(other.ensemble.state_dict().values(), default.ensemble.state_dict().values()))
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match=re.escape("model_kwargs['seed']")):
            UAMBRLSAC("MlpPolicy", "Pendulum-v1", model_kwargs={"seed": bad})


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
    assert MixedSampler(real, virtual, 0.5).virtual_share() == 0.5 and MixedSampler(
        real, virtual, 0.8
    ).virtual_share() == pytest.approx(0.2)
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
    """model_fit_kwargs["max_gradient_steps"]="auto": as many model steps per refit as SAC updates between refits."""
    env = make_vec_env("Pendulum-v1", n_envs=n_envs, seed=0)
    model = UAMBRLSAC("MlpPolicy", env, train_freq=train_freq, gradient_steps=gradient_steps, model_train_freq=50)
    assert model.model_gradient_step_cap() == expected
    assert UAMBRLSAC("MlpPolicy", env, model_fit_kwargs={"max_gradient_steps": 7}).model_gradient_step_cap() == 7


def test_refits_respect_the_gradient_step_cap():
    model = UAMBRLSAC(
        "MlpPolicy",
        "Pendulum-v1",
        learning_starts=200,
        model_train_freq=20,
        model_fit_kwargs={"epochs": 50, "patience": 50, "batch_size": 16},
        n_rollouts=4,
        batch_size=32,
        seed=0,
    )
    model.learn(221)  # one fit at 200 steps (180 training rows: 12 steps per epoch), one at 220
    assert model.model_fits == 2
    assert model.logger.name_to_value["model/gradient_steps"] <= 20  # the auto cap: 20 SAC updates per refit
    assert model.logger.name_to_value["model/gradient_steps"] > 0


def test_the_first_refit_takes_the_warmup_cap(monkeypatch):
    import sb3_uambrl.uambrl.model_fitting as module

    caps, fit = [], module.fit_ensemble

    def recording_fit(*args, **kwargs):
        caps.append(kwargs["max_gradient_steps"])
        return fit(*args, **kwargs)

    monkeypatch.setattr(module, "fit_ensemble", recording_fit)
    model = UAMBRLSAC(
        "MlpPolicy",
        "Pendulum-v1",
        learning_starts=200,
        model_train_freq=20,
        n_rollouts=4,
        batch_size=32,
        model_fit_kwargs={"epochs": 50, "patience": 50, "batch_size": 16, "max_gradient_steps": 3, "warmup_gradient_steps": 30},
        seed=0,
    )
    assert model.model_gradient_step_cap(first_refit=True) == 30 and model.model_gradient_step_cap() == 3
    model.learn(241)  # refits at 200, 220 and 240
    assert caps == [30, 3, 3]
    assert model.logger.name_to_value["model/gradient_steps"] == 3
    assert (
        UAMBRLSAC("MlpPolicy", "Pendulum-v1", model_fit_kwargs={"max_gradient_steps": 7}).model_gradient_step_cap(
            first_refit=True
        )
        == 7
    )
    for bad in (0, 2.5, "many"):
        with pytest.raises(ValueError, match=re.escape("model_fit_kwargs['warmup_gradient_steps'] must be None or an int >= 1")):
            UAMBRLSAC("MlpPolicy", "Pendulum-v1", model_fit_kwargs={"warmup_gradient_steps": bad})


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
        dict(uncertainty_kwargs={"k_max": -1}),
        dict(uncertainty_kwargs={"k_max": 0}),
        dict(rollout_horizon=0),
        dict(model_fit_kwargs={"max_gradient_steps": 0}),
        dict(model_fit_kwargs={"max_gradient_steps": "fast"}),
        dict(k_base=float("nan")),
        dict(rollout_horizon="long"),
        dict(rollout_horizon=-2),
        dict(model_fit_kwargs={"learning_rate": 0.0}),
        dict(model_fit_kwargs={"batch_size": 0}),
        dict(n_rollouts=0),
        dict(model_fit_kwargs={"holdout_ratio": 1.0}),
        dict(uncertainty_kwargs={"noise_std": float("nan")}),
        dict(uncertainty_kwargs={"threshold": -1.0}),
        dict(n_steps=3),
        dict(rollout_start_window=0),
        dict(rollout_start_window=2.5),
        dict(rollout_start_window=True),
    ],
)
def test_bad_arguments_raise_value_error(kwargs):
    # a bad entry of a grouped dict is named as group['key'] (not refused as an unknown key)
    named = [f"{group}[{key!r}]" for group, entries in kwargs.items() if group in GROUP_DEFAULTS for key in entries]
    with pytest.raises(ValueError, match=re.escape(named[0]) if named else None):
        UAMBRLSAC("MlpPolicy", "Pendulum-v1", **kwargs)


@pytest.mark.parametrize("name", sorted(RENAMED))
def test_a_0_1_argument_raises_a_type_error_naming_its_new_home(name):
    group, key = RENAMED[name]
    with pytest.raises(TypeError, match=re.escape(f"{name} -> {group}={{'{key}': ...}}")):
        UAMBRLSAC("MlpPolicy", "Pendulum-v1", **{name: RENAMED_EXAMPLE[name]})


def test_an_unknown_argument_is_still_a_type_error():
    with pytest.raises(TypeError, match="unexpected keyword arguments.*model_lr"):
        UAMBRLSAC("MlpPolicy", "Pendulum-v1", model_lr=1e-3)


#: a usable value of each 0.1 argument (none of them the default), and where it lives in 0.2
RENAMED_EXAMPLE = {
    "model_learning_rate": 1e-3,
    "model_batch_size": 16,
    "model_epochs": 3,
    "model_holdout_ratio": 0.2,
    "model_patience": 2,
    "model_max_gradient_steps": 4,
    "model_warmup_gradient_steps": 8,
    "model_noise_std": 0.02,
    "k_max": 6,
    "uncertainty_threshold": 0.5,
    "error_model_kwargs": {"gradient_steps": 5},
    "mixing": "fixed",
    "novelty_reward": "model",
    "model_seed": 7,
}
GROUPED_EXAMPLE = {
    "model_fit_kwargs": {
        "learning_rate": 1e-3,
        "batch_size": 16,
        "epochs": 3,
        "holdout_ratio": 0.2,
        "patience": 2,
        "max_gradient_steps": 4,
        "warmup_gradient_steps": 8,
    },
    "uncertainty_kwargs": {"noise_std": 0.02, "k_max": 6, "threshold": 0.5, "error_model": {"gradient_steps": 5}},
    "virtual_data_kwargs": {"mixing": "fixed", "novelty_reward": "model"},
}


def test_migrate_arguments_turns_a_0_1_dict_into_the_0_2_one():
    """A 0.1 dict (a YAML entry, a result file's settings) migrated gives the model the 0.2 form gives."""
    assert set(RENAMED_EXAMPLE) == set(RENAMED)
    common = {"uncertainty": "error_model", "k_base": 4.0, "learning_starts": 50, "seed": 0}
    old = {**common, **RENAMED_EXAMPLE, "model_kwargs": {"hidden_sizes": [16]}}
    new = {**common, **GROUPED_EXAMPLE, "model_kwargs": {"hidden_sizes": [16], "seed": 7}}
    migrated = migrate_arguments(old)
    assert migrated == new and old["model_kwargs"] == {"hidden_sizes": [16]}  # the given dicts are left as they were
    # an explicit 0.2 key wins over the 0.1 name
    assert migrate_arguments({"model_batch_size": 16, "model_fit_kwargs": {"batch_size": 32}}) == {
        "model_fit_kwargs": {"batch_size": 32}
    }
    assert migrate_arguments(new) == new  # a 0.2 dict passes unchanged
    from_old, from_new = (UAMBRLSAC("MlpPolicy", "Pendulum-v1", **kwargs) for kwargs in (migrated, new))
    for name in RENAMED:  # the resolved attributes keep their 0.1 names
        assert getattr(from_old, name) == getattr(from_new, name) == RENAMED_EXAMPLE[name], name
    for group in GROUP_DEFAULTS:
        assert getattr(from_old, group) == getattr(from_new, group) == GROUPED_EXAMPLE[group]
    assert from_old._model_seed == from_new._model_seed == 7 and from_old.k_base == 4.0
    assert from_old._truncation.k_max == 6 and from_old._truncation.threshold == 0.5
    assert from_old.model_optimizer.param_groups[0]["lr"] == 1e-3 and from_old.error_model is not None
    assert from_old.model_gradient_step_cap(first_refit=True) == 8 and from_old.model_gradient_step_cap() == 4
    for a, b in zip(from_old.ensemble.state_dict().values(), from_new.ensemble.state_dict().values()):
        assert th.equal(a, b)  # the same model seed: the same members


@pytest.mark.parametrize("group", sorted(GROUP_DEFAULTS))
def test_an_unknown_key_in_a_group_raises_value_error_naming_the_known_keys(group):
    with pytest.raises(ValueError, match=re.escape(group)) as raised:
        UAMBRLSAC("MlpPolicy", "Pendulum-v1", **{group: {"lr": 1}})
    message = str(raised.value)
    assert "'lr'" in message and all(repr(key) in message for key in GROUP_DEFAULTS[group]), message


def test_save_load_round_trips_the_grouped_dicts_and_load_applies_new_ones(tmp_path):
    model = UAMBRLSAC(
        "MlpPolicy",
        "Pendulum-v1",
        model_kwargs={"hidden_sizes": [16], "seed": 7},
        learning_starts=50,
        uncertainty="error_model",
        seed=0,
        **GROUPED_EXAMPLE,
    )
    resolved = {name: getattr(model, name) for name in RENAMED}
    model.save(tmp_path / "agent.zip")
    loaded = UAMBRLSAC.load(tmp_path / "agent.zip")
    for group in (*GROUP_DEFAULTS, "model_kwargs"):
        assert getattr(loaded, group) == getattr(model, group), group
    assert {name: getattr(loaded, name) for name in RENAMED} == resolved
    assert loaded._model_seed == 7 and loaded._truncation.k_max == 6 and loaded._truncation.threshold == 0.5
    assert loaded.model_gradient_step_cap(first_refit=True) == 8 and loaded.model_gradient_step_cap() == 4
    # rl-zoo3's -i passes the YAML entry's keys to load(): a new dict replaces the saved one and is resolved
    fit = {"batch_size": 32, "epochs": 5, "max_gradient_steps": 9}
    reloaded = UAMBRLSAC.load(
        tmp_path / "agent.zip", model_fit_kwargs=fit, virtual_data_kwargs={"mixing": "proportional", "novelty_reward": "model"}
    )
    assert reloaded.model_fit_kwargs == fit
    assert (reloaded.model_batch_size, reloaded.model_epochs, reloaded.model_max_gradient_steps) == (32, 5, 9)
    assert reloaded.model_gradient_step_cap() == 9 and reloaded.mixing == "proportional"
    assert reloaded.k_max == 6 and reloaded.error_model_kwargs == {"gradient_steps": 5}  # the groups not given stay as saved
    with pytest.raises(ValueError, match=re.escape("model_fit_kwargs['batch_size']")):
        UAMBRLSAC.load(tmp_path / "agent.zip", model_fit_kwargs={"batch_size": 0})


def test_a_learning_rate_given_to_load_reaches_the_model_optimizer(tmp_path):
    """``load(path, model_fit_kwargs={"learning_rate": ...})``: the ensemble's Adam steps at the new rate, not the saved one."""
    model = UAMBRLSAC("MlpPolicy", "Pendulum-v1", model_kwargs={"hidden_sizes": [16]}, seed=0)
    model.save(tmp_path / "agent.zip")
    loaded = UAMBRLSAC.load(tmp_path / "agent.zip", model_fit_kwargs={"learning_rate": 1e-3})
    assert loaded.model_learning_rate == 1e-3
    assert loaded.model_optimizer.param_groups[0]["lr"] == 1e-3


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
    model = UAMBRLSAC(
        "MlpPolicy", "Pendulum-v1", learning_starts=10, batch_size=8, model_fit_kwargs={"max_gradient_steps": 2}, seed=0
    )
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
    model = UAMBRLSAC("MlpPolicy", env, learning_starts=10_000, model_fit_kwargs={"max_gradient_steps": 5}, seed=0)
    model.learn(400)  # random actions only: nothing trains before learning_starts
    data, _ = UAMBRLSAC.real_transitions(model)
    model.fit_model()
    expected = int(
        (
            ~np.isfinite(model.replay_buffer.observations[:400]).all(axis=-1)
            | ~np.isfinite(model.replay_buffer.next_observations[:400]).all(axis=-1)
        ).sum()
    )
    assert expected > 0 and model.nonfinite_rows == expected
    assert model.logger.name_to_value["model/nonfinite_rows"] == expected
    assert len(data) == 400 - expected and bool(th.isfinite(data.observations).all())
    assert all(bool(th.isfinite(p).all()) for p in model.ensemble.parameters())
    assert all(bool(th.isfinite(b).all()) for b in model.ensemble.buffers())


def test_a_zip_saved_by_0_1_keeps_its_flat_model_settings(tmp_path):
    """A 0.1 zip holds flat attributes (model_epochs, mixing, ...) and no grouped dicts: load() rebuilds the dicts."""
    model = UAMBRLSAC(
        "MlpPolicy",
        "Pendulum-v1",
        model_fit_kwargs={"epochs": 3, "batch_size": 16},
        virtual_data_kwargs={"mixing": "fixed"},
        uncertainty_kwargs={"k_max": 4},
    )
    model.save(tmp_path / "new.zip")
    with zipfile.ZipFile(tmp_path / "new.zip") as archive:
        files = {name: archive.read(name) for name in archive.namelist()}
    data = json.loads(files["data"])
    for group in ("model_fit_kwargs", "uncertainty_kwargs", "virtual_data_kwargs"):
        del data[group]
    files["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(tmp_path / "old.zip", "w") as archive:
        for name, content in files.items():
            archive.writestr(name, content)
    loaded = UAMBRLSAC.load(tmp_path / "old.zip")
    assert (loaded.model_epochs, loaded.model_batch_size, loaded.mixing, loaded.k_max) == (3, 16, "fixed", 4)


@pytest.mark.parametrize("horizon, calibrated_every_refit", [(3, False), ("adaptive", True)])
def test_diagnostics_run_every_nth_refit_and_the_calibration_wherever_the_horizon_reads_sigma2(horizon, calibrated_every_refit):
    """model_fit_kwargs diagnostics_freq=2: the k-step diagnostics at refits 1, 3, ...; a fixed horizon without a
    threshold reads no sigma^2, so its calibration runs with them, eq. (18) needs it at every refit."""
    model = UAMBRLSAC(
        "MlpPolicy",
        "Pendulum-v1",
        **{
            **TINY,
            "model_fit_kwargs": {**TINY["model_fit_kwargs"], "diagnostics_freq": 2},
            "rollout_horizon": horizon,
            "model_train_freq": 20,
        },
    )
    calibrations, diagnosed, measured = [], [], []
    calibrate = model.calibrate_uncertainty

    def counted(*args, **kwargs):
        calibrations.append(model.model_fits)
        return calibrate(*args, **kwargs)

    model.calibrate_uncertainty = counted
    fit = model.fit_model

    def fit_and_record():
        before = model.last_multistep
        fit()
        diagnosed.append(model.last_refit_diagnosed)
        measured.append(model.last_multistep is not before)

    model.fit_model = fit_and_record
    model.learn(180)  # refits at 100, 120, ..., 180
    assert diagnosed == [True, False, True, False, True] and measured == diagnosed
    assert calibrations == ([0, 1, 2, 3, 4] if calibrated_every_refit else [0, 2, 4])
