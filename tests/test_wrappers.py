"""Tests of the reward shaping wrappers of Sec. V-C (eqs. 24-27): sb3_uambrl/wrappers/."""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
import yaml
from gymnasium import spaces
from rl_zoo3.utils import get_wrapper_class
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_uambrl.wrappers import NGUEmbeddingNet, NGUReward, ObjectiveReward, PotentialShaping, make_shaped_env

torch.set_num_threads(1)

GAMMA = 0.97
SCALE = 100.0
N_PATTERNS = 5


class FakeDrivingEnv(gym.Env):
    """Small deterministic env honouring the driving scenarios' contract (sb3_uambrl/envs).

    The ego drives 2 m per step towards ``x_tar``; the image is one of ``N_PATTERNS`` fixed random
    images picked by the action (``round((a + 1) / 2 * (N_PATTERNS - 1))``), so a constant action
    revisits one image. Reward is eq. (24): ``b - J`` with a made-up ``J``.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        image_only: bool = False,
        x_tar: float = 60.0,
        max_steps: int = 200,
        crash_step: int | None = None,
        channels_last: bool = False,
        reset_distance: bool = True,
    ) -> None:
        self.image_only = image_only
        self.x_tar = x_tar
        self.max_steps = max_steps
        self.crash_step = crash_step
        self.channels_last = channels_last
        self.reset_distance = reset_distance
        shape = (64, 64, 1) if channels_last else (1, 64, 64)
        image_space = spaces.Box(0, 255, shape, np.uint8)
        physical_space = spaces.Box(-np.inf, np.inf, (3,), np.float32)
        self.observation_space = image_space if image_only else spaces.Dict({"image": image_space, "physical": physical_space})
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        patterns = np.random.default_rng(12345).integers(0, 256, (N_PATTERNS, 1, 64, 64), dtype=np.uint8)
        self._patterns = np.transpose(patterns, (0, 2, 3, 1)) if channels_last else patterns
        self._pattern = 0
        self._x = 0.0
        self._t = 0

    def _obs(self) -> Any:
        image = self._patterns[self._pattern].copy()
        physical = np.array([self._x, 10.0, 0.0], np.float32)
        return image if self.image_only else {"image": image, "physical": physical}

    def _info(self, action: float = 0.0) -> dict[str, Any]:
        info: dict[str, Any] = {
            "crashed": self.crash_step is not None and self._t >= self.crash_step,
            "success": self._x >= self.x_tar,
            "physical": np.array([self._x, 10.0, 0.0], np.float32),
            "x_ego": self._x,
            "cost_colli": 0.0,
            "cost_jerk": 0.01 * abs(action),
            "cost_lane": 0.02 * action**2,
            "speed": 10.0,
        }
        info["objective"] = info["cost_colli"] + info["cost_jerk"] + info["cost_lane"]
        if self._t > 0 or self.reset_distance:
            info["distance_to_target"] = self.x_tar - self._x
        return info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        super().reset(seed=seed)
        self._x = float(self.np_random.uniform(0.0, 5.0))
        self._t = 0
        self._pattern = 0
        return self._obs(), self._info()

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        a = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -1.0, 1.0))
        self._pattern = int(round((a + 1.0) / 2.0 * (N_PATTERNS - 1)))
        self._x += 2.0
        self._t += 1
        info = self._info(a)
        terminated = bool(info["crashed"] or info["success"])
        truncated = self._t >= self.max_steps
        return self._obs(), 0.1 - info["objective"], terminated, truncated, info


def action_for(pattern: int) -> np.ndarray:
    """The action that shows image ``pattern`` in FakeDrivingEnv."""
    return np.array([2.0 * pattern / (N_PATTERNS - 1) - 1.0], np.float32)


def run_episode(env: gym.Env, seed: int, rng: np.random.Generator) -> tuple[dict, list, bool]:
    _, reset_info = env.reset(seed=seed)
    infos, terminated, truncated = [], False, False
    while not (terminated or truncated):
        _, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, 1))
        info["reward"] = reward
        infos.append(info)
    return reset_info, infos, terminated


def small_ngu(env: gym.Env, **kwargs: Any) -> NGUReward:
    """An NGU wrapper that learns fast enough for a test of a few hundred steps."""
    params: dict[str, Any] = dict(learning_rate=1e-3, batch_size=16, memory_size=256, train_freq=1, seed=0)
    params.update(kwargs)
    return NGUReward(env, **params)


# ---------------------------------------------------------------- potential shaping, eq. (25)
@pytest.mark.parametrize(
    "env_kwargs, ends_terminated",
    [({"x_tar": 60.0}, True), ({"x_tar": 1e4, "max_steps": 37}, False), ({"x_tar": 1e4, "crash_step": 11}, True)],
    ids=["success", "time-limit", "crash"],
)
def test_potential_shaping_telescopes(env_kwargs: dict, ends_terminated: bool) -> None:
    env = PotentialShaping(FakeDrivingEnv(**env_kwargs), gamma=GAMMA, scale=SCALE, zero_terminal_potential=True)
    reset_info, infos, terminated = run_episode(env, seed=3, rng=np.random.default_rng(0))
    assert terminated is ends_terminated
    phi_0 = -reset_info["distance_to_target"] / SCALE
    assert reset_info["potential"] == pytest.approx(phi_0, abs=1e-15)
    # absorbing states have potential 0; a time-limit state keeps its own
    phi_T = 0.0 if terminated else -infos[-1]["distance_to_target"] / SCALE
    discounted = sum(GAMMA**t * info["r_potential"] for t, info in enumerate(infos))
    T = len(infos)
    assert discounted == pytest.approx(GAMMA**T * phi_T - phi_0, rel=1e-12, abs=1e-12)
    for info in infos:
        assert info["reward"] == pytest.approx(info["r_objective"] + info["r_potential"], abs=1e-12)
        assert info["r_total"] == info["reward"]


def test_potential_shaping_per_step_value() -> None:
    env = PotentialShaping(FakeDrivingEnv(), gamma=0.9, scale=50.0, weight=2.0)
    _, reset_info = env.reset(seed=0)
    _, _, _, _, info = env.step(action_for(2))
    d0, d1 = reset_info["distance_to_target"], info["distance_to_target"]
    assert info["r_potential"] == pytest.approx(2.0 * (0.9 * (-d1 / 50.0) - (-d0 / 50.0)), abs=1e-12)
    # getting closer to the target earns a positive shaping term (eq. (25) as printed would punish it)
    assert info["r_potential"] > 0


def test_potential_shaping_raw_terminal_potential_does_not_telescope_to_zero() -> None:
    env = PotentialShaping(FakeDrivingEnv(x_tar=1e4, crash_step=5), gamma=GAMMA, scale=SCALE)  # the default
    assert env.zero_terminal_potential is False
    reset_info, infos, terminated = run_episode(env, seed=1, rng=np.random.default_rng(0))
    assert terminated
    phi_0 = -reset_info["distance_to_target"] / SCALE
    discounted = sum(GAMMA**t * info["r_potential"] for t, info in enumerate(infos))
    assert discounted != pytest.approx(-phi_0, abs=1e-6)  # the zero-terminal identity fails here
    assert discounted == pytest.approx(GAMMA ** len(infos) * infos[-1]["potential"] - phi_0, abs=1e-12)


def test_potential_shaping_needs_distance_on_reset() -> None:
    env = PotentialShaping(FakeDrivingEnv(reset_distance=False))
    with pytest.raises(KeyError, match="distance_to_target"):
        env.reset(seed=0)


# ---------------------------------------------------------------- NGU, eq. (26), Table II
def test_ngu_network_matches_table_ii() -> None:
    net = NGUEmbeddingNet()
    convs = [m for m in net.cnn if isinstance(m, torch.nn.Conv2d)]
    assert [c.out_channels for c in convs] == [8, 16]
    assert all(c.kernel_size == (5, 5) and c.stride == (2, 2) for c in convs)
    assert net.linear.in_features == 16 * 13 * 13 and net.linear.out_features == 128
    assert net(torch.zeros(2, 1, 64, 64)).shape == (2, 128)


@pytest.mark.parametrize("image_only", [False, True], ids=["dict", "box"])
def test_ngu_novelty_falls_on_revisited_state(image_only: bool) -> None:
    env = small_ngu(FakeDrivingEnv(image_only=image_only, x_tar=1e4, max_steps=10_000))
    obs_a, _ = env.reset(seed=0)
    env.unwrapped._pattern = 3  # noqa: SLF001 - build the unseen image B without visiting it
    obs_b = env.unwrapped._obs()  # noqa: SLF001
    novelty_a0 = env.novelty(obs_a)
    bonuses = []
    for _ in range(200):  # revisit image A
        _, _, _, _, info = env.step(action_for(0))
        bonuses.append(info["ngu_bonus"])
    novelty_a1, novelty_b1 = env.novelty(obs_a), env.novelty(obs_b)
    assert novelty_a1 < 0.3 * novelty_a0  # revisited: learnt
    assert novelty_b1 > 2.0 * novelty_a1  # unseen: still novel
    # the normalised reward: an unseen state earns more than the last revisit
    _, _, _, _, info_b = env.step(action_for(3))
    assert info_b["ngu_bonus"] > bonuses[-1]
    assert info_b["ngu_bonus"] > 1.0


def test_ngu_bonus_formula_and_clip() -> None:
    env = small_ngu(FakeDrivingEnv(), L=3.0)
    env.novelty_rms.mean, env.novelty_rms.var = np.float64(2.0), np.float64(4.0)
    assert env.bonus(2.0 + 2.0 * 1.5) == pytest.approx(2.5)  # z = 1.5 -> [z]^+ + 1
    assert env.bonus(-10.0) == 1.0  # [z]^+ = 0
    assert env.bonus(1e6) == 3.0  # min(., L)
    centered = small_ngu(FakeDrivingEnv(), L=3.0, centered=True)
    centered.novelty_rms.mean, centered.novelty_rms.var = np.float64(2.0), np.float64(4.0)
    assert centered.bonus(1e6) == 2.0 and centered.bonus(-1.0) == 0.0


def test_ngu_clip_holds_in_rollout() -> None:
    L = 1.5
    env = small_ngu(FakeDrivingEnv(image_only=True, x_tar=1e4, max_steps=10_000), L=L, weight=0.5)
    env.reset(seed=0)
    bonuses = []
    for t in range(160):  # a long stay on image 0, then the unseen images: their z exceeds L - 1
        pattern = 0 if t < 150 else 1 + (t - 150) % (N_PATTERNS - 1)
        _, reward, _, _, info = env.step(action_for(pattern))
        bonuses.append(info["ngu_bonus"])
        assert info["r_ngu"] == pytest.approx(0.5 * info["ngu_bonus"])
        assert reward == pytest.approx(info["r_objective"] + info["r_ngu"])
    assert max(bonuses) == L  # the clip is reached ...
    assert all(1.0 <= b <= L for b in bonuses)  # ... and never exceeded


def rollout_rewards(env: gym.Env, n: int, seed: int = 0) -> list[float]:
    env.reset(seed=seed)
    rng = np.random.default_rng(7)
    rewards = []
    for _ in range(n):
        _, reward, terminated, truncated, _ = env.step(action_for(int(rng.integers(N_PATTERNS))))
        rewards.append(float(reward))
        if terminated or truncated:
            env.reset()
    return rewards


def test_ngu_deterministic_for_a_seed() -> None:
    make = lambda seed: small_ngu(FakeDrivingEnv(x_tar=1e4, max_steps=10_000), seed=seed)  # noqa: E731
    first, second, other = rollout_rewards(make(5), 80), rollout_rewards(make(5), 80), rollout_rewards(make(6), 80)
    assert first == second
    assert first != other


def test_ngu_seed_none_follows_torch_global_seed() -> None:
    torch.manual_seed(11)
    a = NGUReward(FakeDrivingEnv())
    torch.manual_seed(11)
    b = NGUReward(FakeDrivingEnv())
    assert a.seed == b.seed
    assert all(torch.equal(p, q) for p, q in zip(a.target_net.parameters(), b.target_net.parameters()))
    # the two networks of eq. (26) are initialised independently (identical ones would never learn)
    assert not torch.equal(a.target_net.linear.weight, a.predictor_net.linear.weight)


@pytest.mark.parametrize(
    "env_kwargs",
    [{"image_only": False}, {"image_only": True}, {"image_only": True, "channels_last": True}],
    ids=["dict", "box", "box-channels-last"],
)
def test_ngu_works_on_box_and_dict(env_kwargs: dict) -> None:
    env = small_ngu(FakeDrivingEnv(x_tar=1e4, max_steps=10_000, **env_kwargs))
    assert env.observation_space == env.unwrapped.observation_space
    rewards = rollout_rewards(env, 40)
    assert all(math.isfinite(r) for r in rewards)
    assert env.num_steps == 40 and math.isfinite(env.last_loss)  # f(.) was trained


def test_ngu_training_off_freezes_state() -> None:
    env = small_ngu(FakeDrivingEnv(x_tar=1e4, max_steps=10_000))
    rollout_rewards(env, 30)
    before = {k: v.clone() for k, v in env.predictor_net.state_dict().items()}
    mean, steps = float(env.novelty_rms.mean), env.num_steps
    memory, fill, pos = env._memory.clone(), env._memory_fill, env._memory_pos  # noqa: SLF001
    env.training = False
    rollout_rewards(env, 30)
    assert all(torch.equal(before[k], v) for k, v in env.predictor_net.state_dict().items())
    assert float(env.novelty_rms.mean) == mean and env.num_steps == steps
    assert torch.equal(env._memory, memory) and (env._memory_fill, env._memory_pos) == (fill, pos)  # noqa: SLF001


def test_ngu_save_restore_round_trips(tmp_path) -> None:
    make = lambda seed: small_ngu(FakeDrivingEnv(x_tar=1e4, max_steps=10_000), seed=seed, train_freq=2)  # noqa: E731
    original = make(0)
    rollout_rewards(original, 41)
    path = tmp_path / "ngu_state.pt"
    original.save_state(path)
    restored = make(99)  # other seed: everything must come from the file
    restored.load_state(path)
    state_a, state_b = original.state_dict(), restored.state_dict()
    assert state_a["memory_size"] == state_b["memory_size"] == 256
    assert torch.equal(state_a["memory"], state_b["memory"]) and state_a["memory"].shape[0] == 42
    assert state_a["novelty_rms"] == state_b["novelty_rms"]
    for key in ("target_net", "predictor_net"):
        assert all(torch.equal(state_a[key][k], state_b[key][k]) for k in state_a[key])
    # continuing both gives identical rewards (the env's own state plays no part in r_NGU here)
    rng = np.random.default_rng(3)
    for _ in range(25):
        action = action_for(int(rng.integers(N_PATTERNS)))
        _, _, _, _, info_a = original.step(action)
        _, _, _, _, info_b = restored.step(action)
        assert info_a["r_ngu"] == info_b["r_ngu"] and info_a["ngu_novelty"] == info_b["ngu_novelty"]
    with pytest.raises(ValueError, match="memory_size"):
        small_ngu(FakeDrivingEnv(), memory_size=128).load_state(path)


# ---------------------------------------------------------------- eq. (27), composition
def test_make_shaped_env_sums_weighted_terms() -> None:
    env = make_shaped_env(
        FakeDrivingEnv(x_tar=80.0),
        objective_weight=2.0,
        potential_weight=0.5,
        ngu_weight=0.25,
        gamma=GAMMA,
        scale=SCALE,
        ngu_kwargs={"seed": 0, "batch_size": 8, "memory_size": 64},
    )
    assert isinstance(env, NGUReward) and isinstance(env.env, PotentialShaping)
    assert isinstance(env.env.env, ObjectiveReward)
    _, reset_info = env.reset(seed=2)
    previous = -reset_info["distance_to_target"] / SCALE
    for t in range(20):
        _, reward, terminated, _, info = env.step(action_for(t % N_PATTERNS))
        env_reward = 0.1 - info["objective"]  # eq. (24) from the contract's info
        assert info["r_objective"] == pytest.approx(2.0 * env_reward)
        phi = 0.0 if terminated else -info["distance_to_target"] / SCALE
        assert info["r_potential"] == pytest.approx(0.5 * (GAMMA * phi - previous))
        previous = phi
        assert info["r_ngu"] == pytest.approx(0.25 * info["ngu_bonus"])
        assert reward == info["r_total"] == pytest.approx(info["r_objective"] + info["r_potential"] + info["r_ngu"])
        if terminated:
            break


def test_make_shaped_env_leaves_out_zero_weight_terms() -> None:
    env = make_shaped_env(FakeDrivingEnv(), potential_weight=0.0, ngu_weight=0.0)
    assert isinstance(env, ObjectiveReward)
    env.reset(seed=0)
    _, reward, _, _, info = env.step(action_for(1))
    assert info["r_potential"] == 0.0 and info["r_ngu"] == 0.0 and reward == info["r_objective"]


def test_shaping_order_does_not_change_the_total() -> None:
    ngu_kwargs = {"seed": 4, "batch_size": 8, "memory_size": 64}
    outer_ngu = NGUReward(PotentialShaping(FakeDrivingEnv()), **ngu_kwargs)
    outer_pot = PotentialShaping(NGUReward(FakeDrivingEnv(), **ngu_kwargs))
    assert rollout_rewards(outer_ngu, 50) == pytest.approx(rollout_rewards(outer_pot, 50), abs=1e-12)


def test_rewards_always_finite_on_constant_images() -> None:
    # one image over and over: the novelty's variance is ~0, the normaliser must not blow up
    ngu_kwargs = {"seed": 0, "batch_size": 4, "memory_size": 32}
    env = make_shaped_env(FakeDrivingEnv(x_tar=1e4, max_steps=10_000), ngu_kwargs=ngu_kwargs)
    env.reset(seed=0)
    for _ in range(60):
        _, reward, _, _, info = env.step(action_for(0))
        assert all(math.isfinite(info[k]) for k in ("r_objective", "r_potential", "r_ngu", "r_total"))
        assert math.isfinite(reward)


def test_inside_monitor_and_dummy_vec_env(tmp_path) -> None:
    def make() -> gym.Env:  # rl-zoo3/make_vec_env order: Monitor inside, shaping outside
        ngu_kwargs = {"seed": 0, "batch_size": 8, "memory_size": 64}
        return make_shaped_env(Monitor(FakeDrivingEnv(x_tar=40.0)), ngu_kwargs=ngu_kwargs)

    def make_outer() -> gym.Env:  # Monitor outside: it records the shaped return
        return Monitor(make())

    for factory, key in ((make, "r_objective"), (make_outer, "r_total")):
        vec_env = DummyVecEnv([factory, factory])
        vec_env.seed(0)
        vec_env.reset()
        sums, episodes = np.zeros(2), []
        for _ in range(45):
            _, rewards, dones, infos = vec_env.step(np.stack([action_for(1), action_for(2)]))
            assert np.all(np.isfinite(rewards))
            for i, info in enumerate(infos):
                assert {"r_objective", "r_potential", "r_ngu", "r_total"} <= set(info)
                assert rewards[i] == pytest.approx(info["r_total"], rel=1e-6)
                sums[i] += info[key]
                if dones[i]:
                    episodes.append((info["episode"]["r"], sums[i]))
                    sums[i] = 0.0
        assert len(episodes) >= 2
        for monitored, summed in episodes:
            assert monitored == pytest.approx(summed, abs=1e-4)
        path = tmp_path / f"ngu_{key}.pt"
        vec_env.env_method("save_state", path, indices=[0])  # reachable through the wrapper chain
        assert path.exists()
        vec_env.env_method("set_wrapper_attr", "training", False)  # e.g. for an evaluation env
        assert vec_env.env_method("get_wrapper_attr", "training") == [False, False]
        steps = vec_env.env_method("get_wrapper_attr", "num_steps")
        vec_env.step(np.stack([action_for(3), action_for(4)]))
        assert vec_env.env_method("get_wrapper_attr", "num_steps") == steps
        vec_env.close()


# ---------------------------------------------------------------- rl-zoo3
ZOO_YAML = """
env_wrapper:
  - sb3_uambrl.wrappers.PotentialShaping:
      gamma: 0.9
      scale: 50.0
  - sb3_uambrl.wrappers.NGUReward:
      L: 3.0
      batch_size: 8
      memory_size: 64
      seed: 1
"""


def test_rl_zoo3_get_wrapper_class_builds_the_chain() -> None:
    hyperparams = yaml.safe_load(ZOO_YAML)
    wrap = get_wrapper_class(hyperparams)
    env = wrap(FakeDrivingEnv())
    assert isinstance(env, NGUReward) and env.L == 3.0 and env.memory_size == 64
    assert isinstance(env.env, PotentialShaping) and env.env.gamma == 0.9 and env.env.scale == 50.0
    # the brief's form: a bare name after one with kwargs
    chain = [{"sb3_uambrl.wrappers.PotentialShaping": {"gamma": 0.97, "scale": 100.0}}, "sb3_uambrl.wrappers.NGUReward"]
    wrap = get_wrapper_class({"env_wrapper": chain})
    env = wrap(FakeDrivingEnv())
    assert isinstance(env, NGUReward) and isinstance(env.env, PotentialShaping) and env.env.gamma == 0.97
    # the helper can be named too; and exp_manager passes the callable to make_vec_env like this
    ngu_kwargs = {"seed": 0, "batch_size": 8, "memory_size": 64}
    helper = {"sb3_uambrl.wrappers.make_shaped_env": {"ngu_weight": 0.5, "ngu_kwargs": ngu_kwargs}}
    wrap = get_wrapper_class({"env_wrapper": helper})
    vec_env = make_vec_env(FakeDrivingEnv, n_envs=2, seed=0, wrapper_class=wrap)
    vec_env.reset()
    _, rewards, _, infos = vec_env.step(np.stack([action_for(0), action_for(4)]))
    assert infos[0]["r_ngu"] == pytest.approx(0.5 * infos[0]["ngu_bonus"])
    assert rewards[1] == pytest.approx(infos[1]["r_total"], rel=1e-6)
    vec_env.close()


# ---------------------------------------------------------------- argument checks
@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"gamma": 0.0}, "gamma"),
        ({"gamma": 1.01}, "gamma"),
        ({"gamma": -0.5}, "gamma"),
        ({"scale": 0.0}, "scale"),
        ({"scale": -3.0}, "scale"),
        ({"scale": float("inf")}, "scale"),
        ({"weight": float("nan")}, "weight"),
        ({"distance_key": ""}, "distance_key"),
    ],
)
def test_potential_shaping_bad_arguments(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        PotentialShaping(FakeDrivingEnv(), **kwargs)


def test_potential_shaping_gamma_one_is_allowed() -> None:
    assert PotentialShaping(FakeDrivingEnv(), gamma=1.0).gamma == 1.0


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"L": 0.99}, "L"),
        ({"L": float("nan")}, "L"),
        ({"image_key": "camera"}, "image_key"),
        ({"learning_rate": 0.0}, "learning_rate"),
        ({"batch_size": 0}, "batch_size"),
        ({"batch_size": 2.5}, "batch_size"),
        ({"memory_size": 8, "batch_size": 16}, "memory_size"),
        ({"train_freq": 0}, "train_freq"),
        ({"gradient_steps": -1}, "gradient_steps"),
        ({"learning_starts": 1000, "memory_size": 100}, "learning_starts"),
        ({"weight": float("inf")}, "weight"),
    ],
)
def test_ngu_bad_arguments(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        NGUReward(FakeDrivingEnv(), **kwargs)


def test_ngu_needs_an_image() -> None:
    with pytest.raises(ValueError, match="image"):
        NGUReward(gym.make("CartPole-v1"))
    assert NGUReward(FakeDrivingEnv(), L=1.0).L == 1.0


def test_objective_reward_bad_weight() -> None:
    with pytest.raises(ValueError, match="weight"):
        ObjectiveReward(FakeDrivingEnv(), weight=float("nan"))


# ---------------------------------------------------------------- the real driving scenarios (sb3_uambrl/envs)
def make_urban(**kwargs: Any) -> gym.Env:
    import sb3_uambrl.envs as driving_envs

    driving_envs.register_envs()  # idempotent; ``import sb3_uambrl`` does it too
    return gym.make("uambrl/Urban-v0", **kwargs)


@pytest.mark.parametrize("image_only", [False, True], ids=["dict", "box"])
def test_on_urban_scenario(image_only: bool) -> None:
    L = 4.0
    env = make_shaped_env(
        make_urban(image_only=image_only),
        gamma=GAMMA,
        scale=SCALE,
        ngu_kwargs={"L": L, "seed": 0, "batch_size": 16, "memory_size": 512},
    )
    assert isinstance(env.observation_space, spaces.Box) is image_only
    rng = np.random.default_rng(0)
    for episode in range(2):
        _, reset_info = env.reset(seed=episode)
        phi_0 = -reset_info["distance_to_target"] / SCALE
        discounted, t, terminated, truncated = 0.0, 0, False, False
        while not (terminated or truncated):
            _, reward, terminated, truncated, info = env.step(rng.uniform(-0.3, 0.3, 1).astype(np.float32))
            assert math.isfinite(reward) and 1.0 <= info["ngu_bonus"] <= L
            assert reward == pytest.approx(info["r_objective"] + info["r_potential"] + info["r_ngu"], abs=1e-9)
            discounted += GAMMA**t * info["r_potential"]
            t += 1
        phi_T = -info["distance_to_target"] / SCALE  # the real terminal potential (the default)
        assert discounted == pytest.approx(GAMMA**t * phi_T - phi_0, abs=1e-10)
    assert env.num_steps > 0 and math.isfinite(env.last_loss)
    env.close()


def test_urban_scenario_through_rl_zoo3_wrapper_and_vec_env() -> None:
    wrap = get_wrapper_class(yaml.safe_load(ZOO_YAML))
    vec_env = make_vec_env(lambda **kw: make_urban(image_only=True, **kw), n_envs=2, seed=0, wrapper_class=wrap)
    vec_env.reset()
    rng = np.random.default_rng(1)
    sums, episodes = np.zeros(2), []
    for _ in range(150):
        _, rewards, dones, infos = vec_env.step(rng.uniform(-1.0, 1.0, (2, 1)).astype(np.float32))
        assert np.all(np.isfinite(rewards))
        for i, info in enumerate(infos):
            assert rewards[i] == pytest.approx(info["r_total"], rel=1e-6)
            sums[i] += info["r_objective"]
            if dones[i]:  # Monitor sits inside the shaping (make_vec_env's order): it saw b - J only
                episodes.append((info["episode"]["r"], sums[i]))
                sums[i] = 0.0
        if len(episodes) >= 2:
            break
    assert len(episodes) >= 2
    assert all(monitored == pytest.approx(summed, abs=1e-4) for monitored, summed in episodes)
    vec_env.close()
