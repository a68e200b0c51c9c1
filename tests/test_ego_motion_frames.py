"""Ego-motion virtual frames (``virtual_image="ego_motion"``): geometry, crash visibility, agent wiring."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th

import sb3_uambrl  # noqa: F401  (registers the driving ids)
from sb3_uambrl import UAMBRLSAC
from sb3_uambrl.envs.ego_motion_frames import EgoMotionFrames
from sb3_uambrl.envs.semantic_crash import semantic_crash
from sb3_uambrl.envs.semantic_view import GRAY

RULE = EgoMotionFrames(scale=2.5, anchor=(31.5, 53.5), forward_step=0.4)  # the scenarios' defaults
ZERO = th.zeros(1)


def scene(car_rows: slice) -> th.Tensor:
    """A (1, 64, 64) road with the ego at its fixed place and a parked car straight ahead at ``car_rows``."""
    frame = th.full((1, 64, 64), float(GRAY["road"]))
    frame[:, :, :12] = GRAY["off_road"]
    frame[:, 50:57, 30:34] = GRAY["ego"]
    frame[:, car_rows, 29:35] = GRAY["vehicle"]
    return frame


def test_one_step_straight_ahead_moves_the_world_down_one_pixel_and_keeps_the_ego():
    frame = scene(slice(20, 30))
    moved = RULE.warp(frame, ZERO, ZERO, ZERO, ZERO, RULE.forward_step)  # 0.4 m at 2.5 px/m
    ego = frame == GRAY["ego"]
    assert th.equal(moved[ego], frame[ego])
    np.testing.assert_array_equal(moved[0, 21:31, 29:35].numpy(), GRAY["vehicle"])  # the car, one row nearer
    assert (moved[0, 20, 29:35] == GRAY["road"]).all()
    np.testing.assert_array_equal(moved[0, :, :12].numpy(), GRAY["off_road"])  # straight road edges stay


def test_a_lateral_move_left_shifts_the_world_right():
    frame = scene(slice(20, 30))
    moved = RULE.warp(frame, ZERO, ZERO, ZERO, th.tensor([0.8]), 0.0)  # 0.8 m left = 2 px
    np.testing.assert_array_equal(moved[0, 20:30, 31:37].numpy(), GRAY["vehicle"])
    np.testing.assert_array_equal(moved[0, :, :14].numpy(), GRAY["off_road"])


def test_driving_into_a_parked_car_shows_the_contact_that_a_held_frame_hides():  # held: the start frame
    start = {"image": scene(slice(40, 48))[None], "physical": th.zeros(1, 3)}  # 2 px gap to the ego's front
    assert not semantic_crash(None, None, start)
    for steps, crashed in [(1, False), (2, True)]:  # the ego's front touches the car after 0.8 m
        moved = RULE(None, start, start, {"image": start["image"].clone(), "physical": th.zeros(1, 3)}, steps)
        assert bool(semantic_crash(None, None, moved)) == crashed
        assert moved["image"].shape == start["image"].shape


def test_real_next_frames_are_matched_better_than_by_holding_the_start_frame():
    env = gym.make("uambrl/Urban-v0")
    rule = env.unwrapped.ego_motion_frames()
    assert rule == RULE
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    starts, nexts = [], []
    for _ in range(80):
        action = np.clip(rng.normal(0.0, 0.4, 1), -1, 1).astype(np.float32)
        next_obs, _, terminated, truncated, _ = env.step(action)
        starts.append(obs)
        nexts.append(next_obs)
        obs = next_obs if not (terminated or truncated) else env.reset()[0]
    start = {key: th.as_tensor(np.stack([o[key] for o in starts])).float() for key in ("image", "physical")}
    real = {key: th.as_tensor(np.stack([o[key] for o in nexts])).float() for key in ("image", "physical")}
    moved = rule(None, start, start, {"image": start["image"].clone(), "physical": real["physical"]}, 1)
    mismatch_moved = (moved["image"] != real["image"]).float().mean(dim=(1, 2, 3))
    mismatch_held = (start["image"] != real["image"]).float().mean(dim=(1, 2, 3))
    assert mismatch_moved.mean() < 0.8 * mismatch_held.mean()  # measured: 2.7% against 3.9% (docs/scenarios.md)
    assert (mismatch_moved <= mismatch_held + 0.01).float().mean() > 0.9


TINY_URBAN = {
    "seed": 0,
    "buffer_size": 300,
    "learning_starts": 40,
    "batch_size": 8,
    "model_fit_kwargs": {"batch_size": 8, "max_gradient_steps": 2},
    "model_train_freq": 40,
    "n_rollouts": 8,
    "rollout_freq": 10,
    "model_buffer_size": 200,
    "rollout_horizon": 1,
    "uncertainty": "disagreement",
    "termination_fn": "sb3_uambrl.envs.semantic_crash.semantic_crash",
}


@pytest.fixture(scope="module")
def ego_motion_agent():
    model = UAMBRLSAC("MultiInputPolicy", gym.make("uambrl/Urban-v0"), virtual_image="ego_motion", **TINY_URBAN)
    model.learn(80)
    return model


def assert_stored_frames_are_moved_start_frames(model) -> None:
    """Every frame in D_M is its row's start frame moved by the stored (predicted) pose."""
    n = model.model_buffer.size()
    assert n > 0
    obs, next_obs = model.model_buffer.observations, model.model_buffer.next_observations
    start = {key: th.as_tensor(obs[key][:n, 0]).float() for key in ("image", "physical")}
    predicted = {"image": th.as_tensor(next_obs["image"][:n, 0]).float(), "physical": th.as_tensor(next_obs["physical"][:n, 0])}
    expected = model.ego_motion_frames(None, start, start, predicted, 1)["image"]  # horizon 1: one step from a real start
    th.testing.assert_close(predicted["image"], expected)
    assert not th.equal(predicted["physical"], start["physical"])  # the pose is the model's


def test_stored_virtual_frames_are_the_start_frame_moved_by_the_predicted_pose(ego_motion_agent):
    assert_stored_frames_are_moved_start_frames(ego_motion_agent)


def test_the_termination_rule_reads_the_moved_frame(ego_motion_agent):
    from sb3_uambrl.uambrl.rollouts import sample_transition

    model = ego_motion_agent
    start = {"image": scene(slice(40, 48))[None].repeat(4, 1, 1, 1), "physical": th.zeros(4, 3)}
    seen = {}

    def termination(o, a, next_o):
        seen["frame"] = next_o["image"].clone()
        return semantic_crash(o, a, next_o)

    with th.no_grad():
        actions = th.zeros(4, 1)
        prediction = model.ensemble(start, actions)
        next_obs, _, dones, _ = sample_transition(
            model.ensemble, prediction, start, actions, 0.0, termination_fn=termination, frames=model.virtual_frames
        )
    th.testing.assert_close(seen["frame"], next_obs["image"])  # the rule saw what is stored
    moved = RULE(None, start, start, next_obs, 1)["image"]
    th.testing.assert_close(next_obs["image"], moved)
    assert th.equal(dones, semantic_crash(None, None, {"image": moved}))


def test_ego_motion_round_trips_without_an_env(ego_motion_agent, tmp_path):
    ego_motion_agent.save(tmp_path / "model")
    loaded = UAMBRLSAC.load(tmp_path / "model")
    assert loaded.virtual_image == "ego_motion" and loaded.ego_motion_frames == RULE
    assert loaded.ensemble.uncertainty_groups == ("physical", "reward")


def test_sigma2_leaves_out_the_decoded_frame_that_ego_motion_discards(ego_motion_agent):
    assert ego_motion_agent.ensemble.uncertainty_groups == ("physical", "reward")
    all_groups = UAMBRLSAC(
        "MultiInputPolicy",
        gym.make("uambrl/Urban-v0"),
        virtual_image="ego_motion",
        model_kwargs={"uncertainty_groups": ["image", "physical", "reward"]},
        **TINY_URBAN,
    )
    assert all_groups.ensemble.uncertainty_groups == ("image", "physical", "reward")  # model_kwargs win
    predicted = UAMBRLSAC("MultiInputPolicy", gym.make("uambrl/Urban-v0"), **TINY_URBAN)
    assert predicted.ensemble.uncertainty_groups == ("image", "physical", "reward")


def test_ego_motion_needs_an_env_that_draws_them():
    with pytest.raises(ValueError, match="ego_motion_frames"):
        UAMBRLSAC("MlpPolicy", "Pendulum-v1", virtual_image="ego_motion", learning_starts=10)


def test_later_rollout_steps_move_the_start_frame_not_the_previous_virtual_one(ego_motion_agent):
    from sb3_uambrl.uambrl.horizon import Truncation
    from sb3_uambrl.uambrl.rollouts import generate_rollouts

    model = ego_motion_agent
    starts = model.rollout_start_states()
    calls = []

    def recording_rule(ensemble, start, observations, next_observations, steps):
        calls.append((start, observations, steps))
        return model.ego_motion_frames(ensemble, start, observations, next_observations, steps)

    recording_rule.termination_reads_them = True
    never = lambda o, a, next_o: th.zeros(len(a), dtype=th.bool)  # noqa: E731  (every rollout runs 2 steps)
    rollouts = generate_rollouts(
        model.ensemble,
        starts,
        model._rollout_action,
        Truncation(2, 2.0, 1.0, 2, float("inf")),
        model.model_noise_std,
        model._observation_bounds,
        never,
        frames=recording_rule,
    )
    assert (rollouts.lengths == 2).all() and [steps for _, _, steps in calls] == [1, 2]
    for start, _, _ in calls:  # sub-pixel motion adds up from the real start frame
        assert th.equal(start["image"], starts["image"])
    assert not th.equal(calls[1][1]["physical"], starts["physical"])  # the second step starts from a virtual state


def test_the_k_step_open_loop_moves_the_start_frame_too(ego_motion_agent):
    from sb3_uambrl.uambrl.multistep_error import open_loop, real_runs

    model = ego_motion_agent
    runs = real_runs(model.replay_buffer, np.arange(4), 3, model.device)
    calls = []

    def recording_rule(ensemble, start, observations, next_observations, steps):
        calls.append((start, steps))
        return model.ego_motion_frames(ensemble, start, observations, next_observations, steps)

    states = [obs for obs, _, _ in open_loop(model.ensemble, runs, frames=recording_rule)]
    assert [steps for _, steps in calls] == [1, 2, 3] and all(start is runs.observations for start, _ in calls)
    ego = runs.observations["image"] == GRAY["ego"]
    for obs in states[1:]:
        assert th.equal(obs["image"][ego].float(), runs.observations["image"][ego].float())  # the ego stays put
