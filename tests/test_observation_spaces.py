"""UAMBRLSAC on the observation spaces SB3's SAC accepts: image sizes, channels, channel-last images,
frame stacks, Dicts with any keys, SB3's MultiInputPolicy, VecNormalize — learning, virtual data and
save/load, with the same calls as for SAC."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecFrameStack, VecNormalize

from sb3_uambrl import UAMBRLSAC
from sb3_uambrl.models import VectorEnsembleModel
from sb3_uambrl.models.image_ensemble import ImageEnsembleModel

TINY = {
    "buffer_size": 120,
    "learning_starts": 20,
    "batch_size": 8,
    "ensemble_size": 2,
    "model_fit_kwargs": {"batch_size": 8, "max_gradient_steps": 1},
    "model_train_freq": 20,
    "n_rollouts": 4,
    "rollout_freq": 10,
    "rollout_horizon": 2,
    "model_buffer_size": 60,
    "seed": 0,
}


class DotEnv(gym.Env):
    """A bright dot that the action moves sideways, drawn into every image key; reward = -|dot - centre|.

    :param images: key -> (C, H, W) channel-first shape, or (H, W, C) with ``channel_last``
    :param vectors: key -> vector length
    """

    def __init__(self, images: dict[str, tuple], vectors: dict[str, int] | None = None, channel_last: bool = False) -> None:
        self.images, self.vectors, self.channel_last = images, vectors or {}, channel_last
        boxes = {key: spaces.Box(0, 255, shape, np.uint8) for key, shape in images.items()}
        boxes.update({key: spaces.Box(-1.0, 1.0, (n,), np.float32) for key, n in self.vectors.items()})
        self.observation_space = boxes[None] if list(boxes) == [None] else spaces.Dict(boxes)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.position, self.steps = 0.5, 0

    def _observation(self):
        out = {}
        for key, shape in self.images.items():
            height, width, channels = shape if self.channel_last else (shape[1], shape[2], shape[0])
            image = np.zeros((height, width, channels), np.uint8)
            column = int(self.position * (width - 4))
            image[height // 2 - 2 : height // 2 + 2, column : column + 4] = 255
            out[key] = image if self.channel_last else image.transpose(2, 0, 1)
        for key, n in self.vectors.items():
            out[key] = np.full(n, 2 * self.position - 1, np.float32)
        return out[None] if list(out) == [None] else out

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.position, self.steps = float(self.np_random.uniform(0.2, 0.8)), 0
        return self._observation(), {}

    def step(self, action):
        self.position = float(np.clip(self.position + 0.1 * float(action[0]), 0.0, 1.0))
        self.steps += 1
        return self._observation(), -abs(self.position - 0.5), False, self.steps >= 25, {}


def check_virtual_data(model: UAMBRLSAC) -> None:
    """D_M holds finite transitions of the real buffer's dtypes, images in [0, 255]."""
    buffer, real = model.model_buffer, model.replay_buffer
    n = buffer.size()
    assert n > 0
    pairs = [(buffer.observations, real.observations), (buffer.next_observations, real.next_observations)]
    for virtual, actual in pairs:
        for key in virtual if isinstance(virtual, dict) else [None]:
            v = virtual[key] if key is not None else virtual
            a = actual[key] if key is not None else actual
            assert v.dtype == a.dtype and v.shape[1:] == a.shape[1:] and np.isfinite(v[:n].astype(np.float64)).all()
    assert np.isfinite(buffer.rewards[:n]).all()


def round_trip(model: UAMBRLSAC, env, tmp_path) -> None:
    model.save(tmp_path / "model")
    loaded = UAMBRLSAC.load(tmp_path / "model", env=env)
    for (name, a), (_, b) in zip(model.ensemble.state_dict().items(), loaded.ensemble.state_dict().items()):
        assert th.equal(a, b), name
    loaded.learn(10, reset_num_timesteps=False)


@pytest.mark.parametrize("shape", [(1, 36, 36), (2, 40, 40)])
def test_cnn_policy_on_other_image_sizes_and_channels(shape, tmp_path):
    env = DotEnv({None: shape})
    model = UAMBRLSAC("CnnPolicy", env, **TINY)
    model.learn(60)
    assert isinstance(model.ensemble, ImageEnsembleModel) and model.ensemble.predicted_shapes == [shape]
    check_virtual_data(model)
    round_trip(model, env, tmp_path)


def test_channel_last_rgb_through_vec_transpose_image(tmp_path):
    env = DotEnv({None: (96, 96, 3)}, channel_last=True)
    model = UAMBRLSAC("CnnPolicy", env, **TINY)  # SB3 wraps VecTransposeImage
    model.learn(40)
    assert model.observation_space.shape == (3, 96, 96) and model.ensemble.predicted_shapes == [(3, 96, 96)]
    check_virtual_data(model)
    round_trip(model, env, tmp_path)


def test_frame_stack_predicts_the_newest_frame_and_shifts_the_stack(tmp_path):
    env = VecFrameStack(make_vec_env(lambda: DotEnv({None: (1, 84, 84)}), n_envs=1, seed=0), n_stack=4, channels_order="first")
    model = UAMBRLSAC("CnnPolicy", env, **TINY)
    model.learn(40)
    assert model.frame_stack == 4 and model.ensemble.predicted_shapes == [(1, 84, 84)]
    check_virtual_data(model)
    n = model.model_buffer.size()
    obs, next_obs = model.model_buffer.observations[:n, 0], model.model_buffer.next_observations[:n, 0]
    np.testing.assert_array_equal(next_obs[:, :3], obs[:, 1:])  # the stack shifted by one frame
    round_trip(model, env, tmp_path)
    assert UAMBRLSAC.load(tmp_path / "model").ensemble.frame_stack == 4  # saved with the model, no env needed


@pytest.mark.parametrize(
    "images, vectors",
    [
        ({"img": (1, 40, 40)}, {"vec": 2}),
        ({"front": (1, 40, 40), "rear": (3, 36, 48)}, {"speed": 1}),
    ],
)
def test_dicts_with_any_keys_and_sb3_multi_input_policy(images, vectors, tmp_path):
    env = DotEnv(images, vectors)
    model = UAMBRLSAC("MultiInputPolicy", env, policy_kwargs=dict(features_extractor_kwargs=dict(cnn_output_dim=32)), **TINY)
    model.learn(60)
    assert type(model.policy).__name__ == "MultiInputPolicy"
    assert model.ensemble.image_keys == list(images) and model.ensemble.vector_keys == list(vectors)
    check_virtual_data(model)
    n = model.model_buffer.size()
    for key in vectors:
        assert np.abs(model.model_buffer.next_observations[key][:n]).max() <= 1.0  # clipped to the Box
    round_trip(model, env, tmp_path)


def test_vec_normalize_on_a_dict_env(tmp_path):
    env = VecNormalize(make_vec_env(lambda: DotEnv({"img": (1, 40, 40)}, {"vec": 2}), n_envs=1, seed=0), norm_obs_keys=["vec"])
    model = UAMBRLSAC("MultiInputPolicy", env, **TINY)
    model.learn(60)
    check_virtual_data(model)
    n = model.model_buffer.size()
    assert np.abs(model.model_buffer.observations["vec"][:n]).max() <= 1.0  # D_M holds raw states, like D_E


def test_cnn_policy_refuses_what_it_cannot_read():
    with pytest.raises(ValueError, match="MlpPolicy"):
        UAMBRLSAC("CnnPolicy", "Pendulum-v1")
    with pytest.raises(ValueError, match="MultiInputPolicy"):
        UAMBRLSAC("CnnPolicy", DotEnv({"img": (1, 40, 40)}, {"vec": 2}))


@pytest.mark.parametrize(
    "images, use",
    [
        ({"img": (1, 40, 40)}, r"use \"MultiInputPolicy\""),
        ({"image": (1, 40, 40)}, r"use \"MultiInputPolicy\".* or \"CnnPolicy\""),
    ],
)
def test_mlp_policy_on_a_dict_is_refused_at_construction_naming_the_policy_to_use(images, use):
    env = DotEnv(images, {"vec": 2})  # SB3's SAC refuses it too, before learning_starts is reached
    with pytest.raises(ValueError, match=rf"\"MlpPolicy\" cannot read a Dict observation space.*{use}"):
        UAMBRLSAC("MlpPolicy", env, ensemble_size=2, buffer_size=10)
    assert type(UAMBRLSAC("MultiInputPolicy", env, ensemble_size=2, buffer_size=10).policy).__name__ == "MultiInputPolicy"
    if "image" in images:
        assert type(UAMBRLSAC("CnnPolicy", env, ensemble_size=2, buffer_size=10).policy).__name__ == "PaperCnnPolicy"


def test_mlp_policy_on_a_dict_of_vectors_points_to_multi_input_policy_and_flatten_observation():
    with pytest.raises(
        ValueError, match=r"\"MlpPolicy\" cannot read a Dict.*use \"MultiInputPolicy\".*FlattenObservation and keep \"MlpPolicy\""
    ):
        UAMBRLSAC("MlpPolicy", DotEnv({}, {"vec": 2, "speed": 1}), ensemble_size=2, buffer_size=10)


def test_cnn_policy_on_the_driving_dict_still_builds():
    model = UAMBRLSAC("CnnPolicy", gym.make("uambrl/Urban-v0"), ensemble_size=2, buffer_size=10)
    assert type(model.policy).__name__ == "PaperCnnPolicy" and isinstance(model.observation_space, spaces.Dict)


def test_image_model_on_a_dict_of_vectors_points_to_the_vector_model():
    space = spaces.Dict({"a": spaces.Box(-1, 1, (2,)), "b": spaces.Box(-1, 1, (3,))})
    with pytest.raises(ValueError, match="FlattenObservation"):
        ImageEnsembleModel(space, spaces.Box(-1, 1, (1,)))


def test_frame_stacked_dict_shifts_its_vector_keys_too():
    env = VecFrameStack(make_vec_env(lambda: DotEnv({"img": (1, 40, 40)}, {"vec": 2}), n_envs=1, seed=0), n_stack=3)
    model = UAMBRLSAC("MultiInputPolicy", env, **TINY)
    model.learn(40)
    assert model.frame_stack == 3 and model.ensemble.predicted_shapes == [(1, 40, 40)]
    buffer = model.model_buffer
    n = buffer.size()
    assert n > 0
    np.testing.assert_array_equal(buffer.next_observations["img"][:n, 0, :2], buffer.observations["img"][:n, 0, 1:])
    np.testing.assert_array_equal(buffer.next_observations["vec"][:n, 0, :4], buffer.observations["vec"][:n, 0, 2:])


def test_a_dict_model_buffer_saves_and_loads(tmp_path):
    env = make_vec_env(lambda: DotEnv({"img": (1, 40, 40)}, {"vec": 2}), n_envs=1, seed=0)
    model = UAMBRLSAC("MultiInputPolicy", env, **TINY)
    model.learn(40)
    assert model.model_buffer.size() > 0
    model.save_model_buffer(tmp_path / "dm.pkl")
    fresh = UAMBRLSAC("MultiInputPolicy", env, **TINY)
    fresh.load_model_buffer(tmp_path / "dm.pkl")
    assert fresh.model_buffer.size() == model.model_buffer.size()
    for key in ("img", "vec"):
        np.testing.assert_array_equal(fresh.model_buffer.next_observations[key], model.model_buffer.next_observations[key])


def test_a_model_factory_is_still_a_model_class():
    def factory(observation_space, action_space, **kwargs):
        return ImageEnsembleModel(observation_space, action_space, **kwargs)

    model = UAMBRLSAC("CnnPolicy", DotEnv({None: (1, 36, 36)}), model_class=factory, **TINY)
    model.learn(30)
    assert isinstance(model.ensemble, ImageEnsembleModel)


def test_cnn_policy_on_float_images_with_normalize_images_false(tmp_path):
    space = spaces.Box(0.0, 1.0, (1, 36, 36), np.float32)

    class FloatDots(DotEnv):
        def __init__(self):
            super().__init__({None: (1, 36, 36)})
            self.observation_space = space

        def _observation(self):
            return super()._observation().astype(np.float32) / 255.0

    model = UAMBRLSAC(
        "CnnPolicy", FloatDots(), policy_kwargs=dict(normalize_images=False), model_class=None, **{**TINY, "rollout_horizon": 1}
    )
    model.learn(30)
    assert model.policy.actor.features_extractor.cnn is not None  # the paper's CNN reads the float image
    # a float Box is not an SB3 image: the vector model predicts it, clipped to the Box like any vector
    assert isinstance(model.ensemble, VectorEnsembleModel)
    n = model.model_buffer.size()
    virtual = model.model_buffer.next_observations[:n]
    assert n > 0 and virtual.dtype == np.float32 and virtual.min() >= 0.0 and virtual.max() <= 1.0
    round_trip(model, FloatDots(), tmp_path)


def test_held_frames_keep_the_start_frame_and_predict_the_vectors(tmp_path):
    env = DotEnv({"img": (1, 40, 40)}, {"vec": 2})
    model = UAMBRLSAC("MultiInputPolicy", env, virtual_image="held", **TINY)
    assert model.ensemble.uncertainty_groups == ("image", "physical", "reward")  # the crash rule reads the decoded frame
    model.learn(60)
    check_virtual_data(model)
    n = model.model_buffer.size()
    obs, next_obs = model.model_buffer.observations, model.model_buffer.next_observations
    np.testing.assert_array_equal(next_obs["img"][:n], obs["img"][:n])
    assert not np.array_equal(next_obs["vec"][:n], obs["vec"][:n])  # the vector keys are the model's
    round_trip(model, env, tmp_path)
    assert UAMBRLSAC.load(tmp_path / "model").virtual_image == "held"


def test_held_frames_shift_a_stack_and_repeat_its_newest_frame():
    env = VecFrameStack(make_vec_env(lambda: DotEnv({"img": (1, 40, 40)}, {"vec": 1}), n_envs=1, seed=0), n_stack=2)
    model = UAMBRLSAC("MultiInputPolicy", env, virtual_image="held", **TINY)
    model.learn(60)
    n = model.model_buffer.size()
    obs, next_obs = model.model_buffer.observations["img"][:n, 0], model.model_buffer.next_observations["img"][:n, 0]
    np.testing.assert_array_equal(next_obs[:, 0], obs[:, 1])
    np.testing.assert_array_equal(next_obs[:, 1], obs[:, 1])


def test_held_frames_end_a_step_where_the_predicted_frame_says_so():
    from sb3_uambrl.uambrl.rollouts import HeldFrames, sample_transition

    env = DotEnv({"img": (1, 40, 40)}, {"vec": 2})
    model = UAMBRLSAC("MultiInputPolicy", env, virtual_image="held", **TINY)
    space = model.observation_space
    obs = {key: th.as_tensor(np.stack([space[key].sample() for _ in range(6)])).float() for key in space.spaces}
    actions = th.zeros(6, 1)
    seen = {}

    def termination(o, a, next_o):
        seen["frame"] = next_o["img"].clone()
        return (next_o["img"] != o["img"]).flatten(1).any(dim=1)  # ends where the frame it reads changed

    with th.no_grad():
        prediction = model.ensemble(obs, actions)
        next_obs, _, dones, _ = sample_transition(
            model.ensemble, prediction, obs, actions, 0.0, termination_fn=termination, frames=HeldFrames()
        )
    assert dones.all()
    th.testing.assert_close(next_obs["img"], obs["img"])  # stored: the held frame
    assert not th.equal(seen["frame"], obs["img"])  # read by the rule: the decoder's frame


@pytest.mark.parametrize(
    "env, policy", [(DotEnv({None: (1, 40, 40)}), "CnnPolicy"), (DotEnv({"img": (1, 40, 40)}), "MultiInputPolicy")]
)
def test_held_frames_need_a_vector_key(env, policy):
    with pytest.raises(ValueError, match="virtual_image='held' needs a Dict"):
        UAMBRLSAC(policy, env, virtual_image="held", **TINY)


def test_an_unknown_virtual_image_is_refused():
    with pytest.raises(ValueError, match="virtual_image must be one of"):
        UAMBRLSAC("MultiInputPolicy", DotEnv({"img": (1, 40, 40)}, {"vec": 2}), virtual_image="decoded", **TINY)


def test_the_k_step_measurements_roll_out_with_held_frames_too(monkeypatch):
    import sys

    from sb3_uambrl.uambrl import multistep_error
    from sb3_uambrl.uambrl.multistep_error import open_loop, real_runs
    from sb3_uambrl.uambrl.rollouts import HeldFrames

    calls = []

    def recording_open_loop(model, runs, weights=None, observation_bounds=None, frames=None):
        calls.append((sys._getframe(1).f_code.co_name, frames))
        return open_loop(model, runs, weights, observation_bounds, frames)

    monkeypatch.setattr(multistep_error, "open_loop", recording_open_loop)
    env = DotEnv({"img": (1, 40, 40)}, {"vec": 2})
    model = UAMBRLSAC(
        "MultiInputPolicy",
        env,
        virtual_image="held",
        uncertainty="error_model",
        uncertainty_kwargs={"error_model": {"horizon": 2, "gradient_steps": 2}},
        **{**TINY, "rollout_horizon": "adaptive"},
    )
    model.learn(60)  # the k-step error model's targets and factors come from held-frame open loops
    assert model.step_uncertainty_calibration is not None and len(model.step_uncertainty_calibration) == 2
    assert {"multistep_error", "out_of_bag_run_targets", "step_calibration"} <= {caller for caller, _ in calls}
    assert all(isinstance(frames, HeldFrames) for _, frames in calls)
    runs = real_runs(model.replay_buffer, np.arange(4), 3, model.device)
    states = [obs for obs, _, _ in open_loop(model.ensemble, runs, frames=HeldFrames())]
    for obs in states[1:]:
        th.testing.assert_close(obs["img"], runs.observations["img"].float())
        assert not th.equal(obs["vec"], runs.observations["vec"])


class CategoryDotEnv(DotEnv):
    """:class:`DotEnv` with discrete keys read off the dot: which quarter it is in (Discrete), that and the
    step's parity (MultiDiscrete), and three bits (MultiBinary); ``single`` makes one of them the whole space."""

    SPACES = {"quarter": spaces.Discrete(4), "codes": spaces.MultiDiscrete([4, 2]), "bits": spaces.MultiBinary(3)}

    def __init__(
        self,
        images: dict[str, tuple],
        vectors: dict[str, int] | None = None,
        keys=("quarter", "codes", "bits"),
        single: str | None = None,
    ) -> None:
        super().__init__(images, vectors)
        self.keys, self.single = list(keys), single
        if single is not None:
            self.observation_space = self.SPACES[single]
        else:
            self.observation_space = spaces.Dict(
                {**self.observation_space.spaces, **{key: self.SPACES[key] for key in self.keys}}
            )

    def _categories(self) -> dict:
        quarter = min(int(self.position * 4), 3)
        return {
            "quarter": quarter,
            "codes": np.array([quarter, self.steps % 2], np.int64),
            "bits": np.array([self.position > 0.5, self.steps % 2, 1], np.int8),
        }

    def _observation(self):
        if self.single is not None:
            return self._categories()[self.single]
        return {**super()._observation(), **{key: self._categories()[key] for key in self.keys}}


def check_categories(model: UAMBRLSAC, keys) -> None:
    """D_M's discrete values are categories of their spaces, stored in D_E's dtypes."""
    buffer, space = model.model_buffer, model.observation_space
    n = buffer.size()
    assert n > 0
    for key in keys:
        subspace = space[key] if key is not None else space
        for field in (buffer.observations, buffer.next_observations):
            values = (field[key] if key is not None else field)[:n, 0]
            real = model.replay_buffer.observations[key] if key is not None else model.replay_buffer.observations
            assert values.dtype == real.dtype
            for value in values:
                assert subspace.contains(value.reshape(()) if isinstance(subspace, spaces.Discrete) else value), (key, value)


@pytest.mark.parametrize("images, vectors", [({"img": (1, 36, 36)}, {}), ({"img": (1, 36, 36)}, {"vec": 2}), ({}, {"vec": 2})])
def test_dicts_with_discrete_keys_learn_predict_and_round_trip(images, vectors, tmp_path):
    env = CategoryDotEnv(images, vectors)
    model = UAMBRLSAC(
        "MultiInputPolicy", env, policy_kwargs=dict(features_extractor_kwargs=dict(cnn_output_dim=32)) if images else None, **TINY
    )
    model.learn(60)
    assert isinstance(model.ensemble, ImageEnsembleModel if images else VectorEnsembleModel)  # a Dict of vectors: the MLP members
    check_virtual_data(model)
    check_categories(model, ["quarter", "codes", "bits"])
    round_trip(model, env, tmp_path)


@pytest.mark.parametrize("single", ["quarter", "codes", "bits"])
def test_discrete_observation_spaces_with_mlp_policy(single, tmp_path):
    env = CategoryDotEnv({}, single=single)
    model = UAMBRLSAC("MlpPolicy", env, **TINY)
    model.learn(60)
    assert isinstance(model.ensemble, VectorEnsembleModel)
    check_categories(model, [None])
    round_trip(model, env, tmp_path)


def test_the_vector_model_predicts_a_discrete_key_as_its_best_scoring_category():
    from sb3_uambrl.models.observation_codec import ObservationCodec

    space = spaces.Dict(
        {
            "quarter": spaces.Discrete(4, start=1),
            "codes": spaces.MultiDiscrete([3, 2]),
            "bits": spaces.MultiBinary(2),
            "speed": spaces.Box(-1, 1, (1,)),
        }
    )
    codec = ObservationCodec(space)
    obs = {
        "quarter": th.tensor([[2], [4]]),
        "codes": th.tensor([[0, 1], [2, 0]]),
        "bits": th.tensor([[1, 0], [0, 1]], dtype=th.int8),
        "speed": th.tensor([[0.5], [-0.25]]),
    }
    flat = codec.encode(obs)
    assert codec.keys == ["bits", "codes", "quarter", "speed"] and flat.shape == (
        2,
        2 + 3 + 2 + 4 + 1,
    )  # gymnasium sorts the keys
    quarter, codes, bits = slice(7, 11), slice(2, 5), 1
    th.testing.assert_close(flat[0, quarter], th.tensor([0.0, 1.0, 0.0, 0.0]))  # category 2 of {1, .., 4}
    decoded = codec.decode(flat)
    for key in obs:
        th.testing.assert_close(decoded[key], obs[key].float())
    scores = flat.clone()
    scores[0, quarter] = th.tensor([0.1, 0.2, 0.3, 0.25])  # no one-hot: the best score wins, not a rounded mean
    scores[1, codes] = th.tensor([0.6, 0.45, 0.7])
    scores[1, bits] = 0.4
    decoded = codec.decode(scores)
    assert decoded["quarter"][0, 0] == 3 and decoded["codes"][1, 0] == 2 and decoded["bits"][1, 1] == 0
    scores[0, 8] = th.nan  # a diverged score stays non-finite: the rollout drops the row
    assert th.isnan(codec.decode(scores)["quarter"][0, 0]) and not th.isnan(codec.decode(scores)["quarter"][1, 0])


def test_a_dict_of_vectors_with_multi_input_policy_gets_the_vector_model(tmp_path):
    env = DotEnv({}, {"vec": 2, "speed": 1})
    model = UAMBRLSAC("MultiInputPolicy", env, **TINY)
    model.learn(60)
    assert isinstance(model.ensemble, VectorEnsembleModel) and model.ensemble.codec.keys == ["speed", "vec"]
    check_virtual_data(model)
    round_trip(model, env, tmp_path)


class StepEnv(gym.Env):
    """A counter that the action nudges; episodes of 7 steps end terminated: the next state is known exactly."""

    observation_space = spaces.Box(-100.0, 100.0, (1,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.value, self.steps = float(self.np_random.integers(0, 5)) * 10.0, 0
        return np.array([self.value], np.float32), {}

    def step(self, action):
        self.value += 1.0 + 0.1 * float(action[0])
        self.steps += 1
        return np.array([self.value], np.float32), 0.0, self.steps >= 7, False, {}


def test_optimize_memory_usage_leaves_rows_whose_next_observation_is_gone_out_of_the_fits(tmp_path):
    model = UAMBRLSAC(
        "MlpPolicy",
        StepEnv(),
        optimize_memory_usage=True,
        replay_buffer_kwargs={"handle_timeout_termination": False},
        **{**TINY, "buffer_size": 50},
    )
    model.learn(80)  # the buffer wrapped: its oldest row is overwritten too
    buffer = model.replay_buffer
    assert buffer.optimize_memory_usage and buffer.full
    data, slots = model.real_transitions()
    observations, next_observations = data.observations.numpy()[:, 0], data.next_observations.numpy()[:, 0]
    steps = next_observations - observations
    assert len(slots) == 50 - int(buffer.dones.sum()) - 1  # episode ends and the row at the write position
    assert buffer.pos not in slots and not buffer.dones[slots, 0].any()
    np.testing.assert_allclose(steps, 1.0 + 0.1 * data.actions.numpy()[:, 0], atol=1e-5)  # every kept row: a real step
    n = model.model_buffer.size()
    assert n > 0 and np.isfinite(model.model_buffer.next_observations[:n]).all()
    assert model.replay_buffer.sample(4).next_observations.shape == (4, 1)  # SAC reads D_E as SB3 has it
    model.save(tmp_path / "model")
    UAMBRLSAC.load(tmp_path / "model", env=StepEnv()).learn(10, reset_num_timesteps=False)
