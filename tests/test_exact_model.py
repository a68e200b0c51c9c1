"""The exact-model ceiling of the driving comparison: its virtual transitions are the real env's for
the same state and action, its snapshots are a uniform reservoir, and the runner runs it."""

from __future__ import annotations

import copy
import json

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_uambrl.envs.semantic_crash import semantic_crash
from sb3_uambrl.experiments.driving_jobs import algorithm_kwargs, job_name, run_job
from sb3_uambrl.experiments.exact_model import ExactModelUAMBRLSAC, SimulatorSnapshots, _below_novelty
from sb3_uambrl.uambrl.rollouts import HeldFrames, SampledStep
from sb3_uambrl.wrappers import make_shaped_env

TINY = {
    "learning_starts": 20,
    "buffer_size": 200,
    "batch_size": 8,
    "ensemble_size": 2,
    "n_rollouts": 4,
    "rollout_freq": 10,
    "model_buffer_size": 100,
    "model_train_freq": 1000,
    "snapshot_capacity": 30,
}


@pytest.fixture(scope="module")
def trained():
    env = make_shaped_env(gym.make("uambrl/Urban-v0"), gamma=0.97)
    model = ExactModelUAMBRLSAC("CnnPolicy", env, seed=0, **TINY)
    model.learn(60)
    return model


def test_virtual_transitions_equal_the_real_envs(trained):
    model = trained
    live = model._live_env()
    below, novelty = _below_novelty(live)
    assert novelty is not None
    novelty.training = False  # the comparison steps the live env: keep its novelty term fixed
    observation = {key: value[0] for key, value in model._last_obs.items()}
    virtual = model.simulate([copy.deepcopy((below, observation))], np.array([4]))
    n = int(virtual["lengths"][0])
    assert n >= 1
    for t in range(n):
        for key in observation:
            np.testing.assert_array_equal(virtual["obs"][key][t], observation[key])
        next_obs, reward, terminated, _, _ = live.step(model.policy.unscale_action(virtual["actions"][t]))
        for key in next_obs:
            np.testing.assert_array_equal(virtual["next_obs"][key][t], next_obs[key])
        assert virtual["rewards"][t] == pytest.approx(float(reward), abs=1e-6)
        assert virtual["dones"][t] == float(terminated)
        observation = next_obs


def test_frozen_image_keeps_the_start_frame_and_the_exact_physical_state(trained):
    model = trained
    below, novelty = _below_novelty(model._live_env())
    novelty.training = False
    start = {key: value[0] for key, value in model._last_obs.items()}
    model.frozen_image = True
    try:
        frozen = model.simulate([copy.deepcopy((below, start))], np.array([4]))
    finally:
        model.frozen_image = False
    exact = model.simulate([copy.deepcopy((below, start))], np.array([4]))
    n = int(frozen["lengths"][0])
    assert n >= 2
    for t in range(n):
        np.testing.assert_array_equal(frozen["obs"]["image"][t], start["image"])
        np.testing.assert_array_equal(frozen["next_obs"]["image"][t], start["image"])
    # the stochastic actor acts on other frames, so compare the first step, whose action both drew
    # from the same start observation: the simulator's physical state does not depend on the frame
    env = copy.deepcopy(below)
    next_obs, _, terminated, _, _ = env.step(model.policy.unscale_action(frozen["actions"][0]))
    np.testing.assert_array_equal(frozen["next_obs"]["physical"][0], next_obs["physical"])
    assert frozen["dones"][0] == float(terminated)
    last = int(exact["lengths"][0]) - 1
    assert not np.array_equal(exact["next_obs"]["image"][last], start["image"])  # the real frame moves


@pytest.fixture(scope="module")
def part_swap():
    env = make_shaped_env(gym.make("uambrl/Urban-v0"), gamma=0.97)
    params = {**TINY, "model_train_freq": 30, "model_fit_kwargs": {"max_gradient_steps": 2}, "k_base": 4}
    model = ExactModelUAMBRLSAC("CnnPolicy", env, seed=0, learned_parts=("reward", "crash"), **params)
    model.learn(60)
    return model


def _spy_on_learned_steps(model, monkeypatch, break_first_row: bool = False) -> list[SampledStep]:
    """Record every learned step ``simulate`` takes (optionally making each step's first row non-finite)."""
    steps: list[SampledStep] = []
    learned_step = model._learned_step

    def spy(observations, actions):
        step = learned_step(observations, actions)
        if break_first_row:
            step = step._replace(finite=step.finite.clone().index_fill_(0, th.tensor([0]), False))
        steps.append(step)
        return step

    monkeypatch.setattr(model, "_learned_step", spy)
    return steps


@pytest.mark.parametrize("parts", [("reward", "crash"), ("image", "physical")])
def test_part_swap_takes_each_learned_part_from_the_model_and_the_rest_from_the_simulator(part_swap, monkeypatch, parts):
    model = part_swap
    assert model._model_fitted and model.model_fits >= 1  # the ensemble is fitted, unlike the ceiling's
    monkeypatch.setattr(model, "learned_parts", parts)
    below, novelty = _below_novelty(model._live_env())
    novelty.training = False
    start = {key: value[0] for key, value in model._last_obs.items()}
    steps = _spy_on_learned_steps(model, monkeypatch)
    virtual = model.simulate([copy.deepcopy((below, start))], np.array([4]))
    n = int(virtual["lengths"][0])
    assert n >= 1 and len(steps) == n
    env = copy.deepcopy(below)  # the simulator's state depends on the actions alone
    observation = start
    for t, learned in enumerate(steps):
        for key in start:
            np.testing.assert_array_equal(virtual["obs"][key][t], observation[key])  # the chain is the stored one
        exact_obs, exact_reward, terminated, _, _ = env.step(model.policy.unscale_action(virtual["actions"][t]))
        for key in ("image", "physical"):
            expected = learned.next_observations[key][0].numpy() if key in parts else exact_obs[key]
            np.testing.assert_array_equal(virtual["next_obs"][key][t], expected.astype(exact_obs[key].dtype))
        done = bool(learned.dones[0]) if "crash" in parts else terminated
        assert virtual["dones"][t] == float(done)
        novelty_term = novelty.weight * novelty.bonus(novelty.novelty({k: v[t] for k, v in virtual["next_obs"].items()}))
        if "reward" in parts:
            expected_reward = float((learned.terminal_rewards if done else learned.rewards)[0])
        else:
            expected_reward = float(exact_reward)
        assert virtual["rewards"][t] - novelty_term == pytest.approx(expected_reward, abs=1e-4)
        observation = {k: v[t] for k, v in virtual["next_obs"].items()}
        if t < n - 1:
            assert not (done or terminated)


def test_part_swap_drops_a_non_finite_prediction(part_swap, monkeypatch):
    model = part_swap
    below, _ = _below_novelty(model._live_env())
    start = {key: value[0] for key, value in model._last_obs.items()}
    _spy_on_learned_steps(model, monkeypatch, break_first_row=True)
    dropped = model.counts["nonfinite_dropped"]
    virtual = model.simulate([copy.deepcopy((below, start)), copy.deepcopy((below, start))], np.array([3, 1]))
    assert virtual["lengths"][0] == 0 and virtual["lengths"][1] == 1
    assert model.counts["nonfinite_dropped"] == dropped + 1 and np.isfinite(virtual["rewards"]).all()
    nothing = model.simulate([copy.deepcopy((below, start))], np.array([2]))  # the only row non-finite
    assert nothing["lengths"][0] == 0 and len(nothing["rewards"]) == 0 and nothing["actions"].shape == (0, 1)


def test_learned_parts_are_checked():
    with pytest.raises(ValueError, match="learned_parts must be distinct names"):
        ExactModelUAMBRLSAC("MlpPolicy", "Pendulum-v1", learned_parts=("wheels",), **TINY)
    with pytest.raises(ValueError, match="learned_parts must be distinct names"):
        ExactModelUAMBRLSAC("MlpPolicy", "Pendulum-v1", learned_parts=("reward", "reward"), **TINY)
    with pytest.raises(ValueError, match="choose one"):
        ExactModelUAMBRLSAC("MlpPolicy", "Pendulum-v1", learned_parts=("image",), frozen_image=True, **TINY)
    with pytest.raises(ValueError, match=r"learned_parts \['physical'\] need a Dict observation"):
        ExactModelUAMBRLSAC("MlpPolicy", "Pendulum-v1", learned_parts=("physical",), **TINY)


def test_frozen_image_needs_an_image_key():
    with pytest.raises(ValueError, match="frozen_image needs a Dict observation"):
        ExactModelUAMBRLSAC("MlpPolicy", "Pendulum-v1", frozen_image=True, **TINY)


def test_held_virtual_images_are_the_simulators_frozen_frames():
    with pytest.raises(ValueError, match="choose one"):  # virtual_image="held" sets frozen_image
        ExactModelUAMBRLSAC("MlpPolicy", "Pendulum-v1", learned_parts=("image",), virtual_image="held", **TINY)


def test_ego_motion_frames_move_the_start_frame_by_the_simulators_pose():
    """virtual_image="ego_motion": each virtual frame is the start frame seen from the simulator's next pose."""
    env = make_shaped_env(gym.make("uambrl/Urban-v0"), gamma=0.97)
    model = ExactModelUAMBRLSAC("CnnPolicy", env, seed=0, virtual_image="ego_motion", **TINY)
    model.learn(30)
    assert model.model_buffer.size() > 0 and model.virtual_frames is model.ego_motion_frames
    below, novelty = _below_novelty(model._live_env())
    novelty.training = False
    start = {key: value[0] for key, value in model._last_obs.items()}
    moved = model.simulate([copy.deepcopy((below, start))], np.array([4]))
    n = int(moved["lengths"][0])
    assert n >= 2
    batch = lambda obs: {key: th.as_tensor(value)[None] for key, value in obs.items()}  # noqa: E731
    for t in range(n):
        current = start if t == 0 else {key: moved["next_obs"][key][t - 1] for key in start}
        np.testing.assert_array_equal(moved["obs"]["image"][t], current["image"])  # the policy acted on the moved frame
        next_obs = {key: moved["next_obs"][key][t] for key in start}
        expected = model.ego_motion_frames(None, batch(start), batch(current), batch(next_obs), t + 1)["image"][0].numpy()
        np.testing.assert_array_equal(next_obs["image"], expected)
    assert not np.array_equal(moved["next_obs"]["image"][n - 1], start["image"])  # the frame moves
    copy_env = copy.deepcopy(below)  # the pose and the end are the simulator's
    next_obs, _, terminated, _, _ = copy_env.step(model.policy.unscale_action(moved["actions"][0]))
    np.testing.assert_array_equal(moved["next_obs"]["physical"][0], next_obs["physical"])
    assert moved["dones"][0] == float(terminated)


@pytest.mark.parametrize("extra", [{"frozen_image": True}, {"learned_parts": ("image",)}])
def test_ego_motion_frames_exclude_other_frame_sources(extra):
    with pytest.raises(ValueError, match="sets the virtual frame from the step's pose"):
        ExactModelUAMBRLSAC("CnnPolicy", "uambrl/Urban-v0", virtual_image="ego_motion", **extra, **TINY)


def test_a_learned_crash_on_ego_motion_frames_is_the_termination_rule_on_the_moved_frame(monkeypatch):
    """UA-MBRL's own rollouts end where ``termination_fn`` flags the moved frame: the part swap does the same."""
    env = make_shaped_env(gym.make("uambrl/Urban-v0"), gamma=0.97)
    params = {
        **TINY,
        "model_train_freq": 30,
        "model_fit_kwargs": {"max_gradient_steps": 1},
        "model_kwargs": {"image_head": False},
    }
    model = ExactModelUAMBRLSAC(
        "CnnPolicy", env, seed=0, virtual_image="ego_motion", learned_parts=("crash",), termination_fn=semantic_crash, **params
    )
    model.learn(40)
    seen: list[np.ndarray] = []

    def ends_at_the_second_stored_frame(observations, actions, next_observations):
        seen.append(next_observations["image"][0].cpu().numpy())
        return th.tensor([len(seen) == 2])

    monkeypatch.setattr(model, "termination_fn", ends_at_the_second_stored_frame)
    below, novelty = _below_novelty(model._live_env())
    novelty.training = False
    start = {key: value[0] for key, value in model._last_obs.items()}
    virtual = model.simulate([copy.deepcopy((below, start))], np.array([4]))
    assert int(virtual["lengths"][0]) == 2 and virtual["dones"].tolist() == [0.0, 1.0]
    assert len(seen) == 2  # one call per stored step, none on the decoder's frames
    for t, frame in enumerate(seen):  # the rule read the stored (moved) frames
        np.testing.assert_array_equal(frame, virtual["next_obs"]["image"][t])
    assert not np.array_equal(virtual["next_obs"]["image"][1], start["image"])


def test_frozen_frames_are_measured_as_held_frames(part_swap):
    model = part_swap
    assert model.virtual_frames is None
    model.frozen_image = True  # the learned parts' k-step measurements then hold frames too
    try:
        assert isinstance(model.virtual_frames, HeldFrames)
    finally:
        model.frozen_image = False


def test_rollouts_fill_the_model_buffer_at_k_base(trained):
    model = trained
    assert model.snapshots.seen == model.num_timesteps and len(model.snapshots.snapshots) == 30
    n = model.model_buffer.size()
    assert n > 0 and model.counts["virtual_transitions"] == n
    assert (model.last_rollouts["k_star"] == 5).all()  # sigma^2 = 0: eq. (18) gives k_base
    assert model.last_rollouts["lengths"].max() <= 5
    assert model.model_buffer.observations["image"].dtype == np.uint8


def test_snapshots_are_a_uniform_reservoir_of_independent_copies():
    snapshots = SimulatorSnapshots(capacity=200, seed=0)
    for i in range(4000):
        snapshots.offer([i], i)
    kept = np.array([obs for _, obs in snapshots.snapshots])
    assert len(kept) == 200 and snapshots.seen == 4000
    # uniform over the 4000 offered states: mean ~2000 (sd of the mean ~82), all quarters present
    assert abs(kept.mean() - 2000) < 400
    assert all(((kept >= q * 1000) & (kept < (q + 1) * 1000)).any() for q in range(4))
    env, obs = snapshots.sample(1)[0]
    env.append("changed")
    assert all(len(stored) == 1 for stored, _ in snapshots.snapshots)  # a sample is a copy
    with pytest.raises(ValueError, match="capacity"):
        SimulatorSnapshots(capacity=0)
    with pytest.raises(RuntimeError, match="no snapshot"):
        SimulatorSnapshots(capacity=1).sample(1)


def test_recent_snapshots_keep_the_newest_states_and_follow_the_rollout_start_window():
    snapshots = SimulatorSnapshots(capacity=5, seed=0, recent=True)
    for i in range(12):
        snapshots.offer([i], i)
    assert sorted(obs for _, obs in snapshots.snapshots) == [7, 8, 9, 10, 11] and snapshots.seen == 12
    assert {obs for _, obs in snapshots.sample(50)} == {7, 8, 9, 10, 11}
    env = make_shaped_env(gym.make("uambrl/Urban-v0"), gamma=0.97)
    model = ExactModelUAMBRLSAC("CnnPolicy", env, seed=0, **TINY, rollout_start_window=8)
    model.learn(30)
    assert model.snapshots.recent and len(model.snapshots.snapshots) == 8 and model.snapshots.seen == 30


#: a 100-step runner job of the ceiling: tiny buffers, batches and rollouts
TINY_EXACT = {
    "learning_starts": 40,
    "buffer_size": 300,
    "batch_size": 8,
    "ensemble_size": 2,
    "n_rollouts": 4,
    "rollout_freq": 20,
    "model_buffer_size": 100,
    "snapshot_capacity": 20,
}


def test_runner_runs_the_exact_model_ceiling(tmp_path):
    params = TINY_EXACT
    path = run_job(
        "uambrl_sac_exact", "uambrl/Urban-v0", 0, 100, tmp_path, overrides=params, eval_freq=0, eval_episodes=1, final_episodes=0
    )
    assert path.name == job_name("uambrl_sac_exact", "uambrl/Urban-v0", 0, 100) + ".json"
    result = json.loads(path.read_text())
    injections = result["model"]["injections"]
    assert injections and all(sum(i["k_star_counts"]) == 4 and i["k_star_counts"][5] == 4 for i in injections)
    assert result["model"]["refits"] == [] and result["model"]["spawn"] == []
    assert result["cpu_s"]["rollouts"] > 0 and result["cpu_s"]["snapshots"] > 0


def test_runner_records_the_refits_of_a_part_swap(tmp_path):
    params = {
        **TINY_EXACT,
        "model_train_freq": 50,
        "model_fit_kwargs": {"max_gradient_steps": 1},
        "learned_parts": ["crash"],
    }
    path = run_job(
        "uambrl_sac_exact",
        "uambrl/Urban-v0",
        0,
        100,
        tmp_path,
        overrides=params,
        tag="swap",
        eval_freq=0,
        eval_episodes=1,
        final_episodes=0,
    )
    result = json.loads(path.read_text())
    refits = result["model"]["refits"]
    assert len(refits) >= 1 and all(np.isfinite(r["holdout_image_mse"]) for r in refits)
    # the ceiling keeps the simulator's frames and a decoder, whatever frames the driving YAML gives UA-MBRL
    assert result["hyperparams"]["virtual_image"] == "predicted"


def test_the_ceiling_takes_the_simulators_frames_unless_told_otherwise():
    ceiling = algorithm_kwargs("uambrl_sac_exact", "uambrl/Urban-v0", 0, None)[0]
    learned = algorithm_kwargs("uambrl_sac", "uambrl/Urban-v0", 0, None)[0]
    assert learned["virtual_image"] == "ego_motion" and ceiling["virtual_image"] == "predicted"
    assert learned["rollout_start_window"] == 1000 and ceiling["rollout_start_window"] is None  # the committed ceiling runs
    assert ceiling["model_kwargs"] == {"residual_image": True}
    own = ("virtual_image", "model_kwargs", "rollout_start_window")
    assert {k: v for k, v in ceiling.items() if k not in own} == {k: v for k, v in learned.items() if k not in own}
    ego = algorithm_kwargs("uambrl_sac_exact", "uambrl/Urban-v0", 0, {"virtual_image": "ego_motion"})[0]
    assert ego["virtual_image"] == "ego_motion"


def test_saved_exact_model_loads_with_and_without_an_env(trained, tmp_path):
    trained.save(tmp_path / "exact")
    alone = ExactModelUAMBRLSAC.load(tmp_path / "exact")
    assert alone.snapshot_capacity == 30 and alone.snapshots.capacity == 30 and alone.snapshots.seen == 0
    env = make_shaped_env(gym.make("uambrl/Urban-v0"), gamma=0.97)
    again = ExactModelUAMBRLSAC.load(tmp_path / "exact", env=env)
    assert again.snapshots.capacity == 30
    again.learn(15, reset_num_timesteps=False)
    assert again.snapshots.seen == 15
