"""The paper's networks: CnnPolicy (Tables II-III) and the image + physical ensemble (Table I, Fig. 2)."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from image_data import draw_edge, moving_block_data
from stable_baselines3.common.logger import KVWriter, Logger
from torch import nn

import sb3_uambrl  # noqa: F401  (registers the driving ids)
from sb3_uambrl import UAMBRLSAC
from sb3_uambrl.models import EnsemblePrediction, TransitionData, fit_ensemble
from sb3_uambrl.models.ensemble_training import draw_bootstrap_counts
from sb3_uambrl.models.image_ensemble import ImageEnsembleModel
from sb3_uambrl.uambrl.horizon import Truncation
from sb3_uambrl.uambrl.policies import PaperCnnExtractor, PaperCnnPolicy
from sb3_uambrl.uambrl.rollouts import generate_rollouts


def layers(module, kind):
    return [m for m in module.modules() if isinstance(m, kind)]


@pytest.fixture(scope="module")
def urban():
    return gym.make("uambrl/Urban-v0")


def test_policy_layers_match_tables_ii_and_iii(urban):
    model = UAMBRLSAC("CnnPolicy", urban, buffer_size=100, seed=0)
    assert isinstance(model.policy, PaperCnnPolicy)
    for extractor in (model.actor.features_extractor, model.critic.features_extractor):
        assert isinstance(extractor, PaperCnnExtractor)
        convs = layers(extractor.cnn, nn.Conv2d)
        assert [c.out_channels for c in convs] == [8, 16, 32]
        assert all(c.kernel_size == (6, 6) and c.stride == (2, 2) for c in convs)
        assert extractor.linear[0].out_features == 256
    assert model.actor.features_extractor is not model.critic.features_extractor  # separate CNNs
    # Table III: dense [256, 64, 1] -> 256 features, then 64, then the Gaussian over the 1-D action
    assert [layer.out_features for layer in layers(model.actor.latent_pi, nn.Linear)] == [64]
    assert model.actor.mu.out_features == 1
    # Table II: 256 features ++ 64-unit action embedding -> 64 -> 64 -> 1, twin critics
    assert len(model.critic.q_networks) == 2
    for q in model.critic.q_networks:
        assert q.action_embedding[0].in_features == 1 and q.action_embedding[0].out_features == 64
        assert [(layer.in_features, layer.out_features) for layer in layers(q.head, nn.Linear)] == [(320, 64), (64, 64), (64, 1)]
    assert type(model.critic_target) is type(model.critic)


def test_image_member_layers_match_table_i(urban):
    model = ImageEnsembleModel(urban.observation_space, urban.action_space, ensemble_size=2)
    member = model.member(0)
    convs = layers(member.encoders[0], nn.Conv2d)
    assert [c.out_channels for c in convs] == [8, 16, 32, 64]
    assert [c.kernel_size for c in convs] == [(5, 5)] * 4 and [c.stride[0] for c in convs] == [2, 2, 2, 1]
    deconvs = layers(member.decoders[0], nn.ConvTranspose2d)
    assert [d.out_channels for d in deconvs] == [64, 32, 16, 8]
    assert [d.kernel_size[0] for d in deconvs] == [4, 5, 6, 6] and [d.stride[0] for d in deconvs] == [1, 2, 2, 2]
    assert member.physical_embedding[0].out_features == 512 and member.action_embedding[0].out_features == 512
    assert member.next_physical.out_features == 3
    assert [layer.out_features for layer in layers(member.reward_head, nn.Linear)] == [512, 128, 1]
    assert [c.padding for c in convs] == [(0, 0)] * 4 and member.seed_shapes == [(2, 2)] and member.crops == [(0, 0)]
    (image_logits,), physical, reward, terminal, terminal_reward, _ = member(
        [th.zeros(2, 1, 64, 64)], th.zeros(2, 3), th.zeros(2, 1)
    )
    assert image_logits.shape == (2, 1, 64, 64) and physical.shape == (2, 3) and reward.shape == (2,)
    assert terminal.shape == terminal_reward.shape == (2,) and member.termination_head.out_features == 2


def test_batched_image_members_equal_looped_members(urban):
    model = ImageEnsembleModel(urban.observation_space, urban.action_space, ensemble_size=3, seed=1)
    generator = th.Generator().manual_seed(0)
    obs = {
        "image": th.randint(0, 256, (4, 1, 64, 64), generator=generator).float(),
        "physical": th.randn(4, 3, generator=generator),
    }
    actions = th.rand(4, 1, generator=generator) * 2 - 1
    batched = model(obs, actions).normalized
    for n in range(3):
        member = model.member(n)
        image_logits, physical, reward, *_ = member(
            [obs["image"] / 255.0], model.physical_normalizer.normalize(obs["physical"]), actions
        )
        looped = model._normalized(image_logits, physical, reward)
        assert th.allclose(batched[n], looped, atol=1e-5)
    assert not th.allclose(batched[0], batched[1])  # members start from different seeds


def test_member_specific_batches_and_gradients_equal_looped_members(urban):
    """Training feeds each member its own rows ``(N, B, ...)``; outputs and gradients match a loop."""
    model = ImageEnsembleModel(urban.observation_space, urban.action_space, ensemble_size=3, seed=2)
    generator = th.Generator().manual_seed(1)
    obs = {
        "image": th.randint(0, 256, (3, 2, 1, 64, 64), generator=generator).float(),
        "physical": th.randn(3, 2, 3, generator=generator),
    }
    actions = th.rand(3, 2, 1, generator=generator) * 2 - 1
    image_logits, physical, reward, terminal, terminal_reward, _ = model._raw_outputs(obs, actions)
    batched_outputs = (image_logits[0], physical, reward, terminal, terminal_reward)
    sum(output.square().mean() for output in batched_outputs).backward()
    for n in range(3):
        member = model.member(n)
        outputs = member([obs["image"][n] / 255.0], model.physical_normalizer.normalize(obs["physical"][n]), actions[n])
        outputs = (outputs[0][0], *outputs[1:5])
        for batched_output, looped_output in zip(batched_outputs, outputs, strict=True):
            assert th.allclose(batched_output[n], looped_output, atol=1e-5)
        sum(output.square().mean() / 3 for output in outputs).backward()
        for name, parameter in member.named_parameters():
            batched_grad = model.member_parameters[name.replace(".", ":")].grad[n]
            assert th.allclose(batched_grad, parameter.grad, atol=1e-5, rtol=1e-4), name


@pytest.fixture(scope="module")
def block_model(urban):
    """An ensemble trained on the moving-block data, with its first and last fit reports."""
    th.manual_seed(0)
    np.random.seed(0)
    model = ImageEnsembleModel(urban.observation_space, urban.action_space, ensemble_size=2, seed=0)
    data = moving_block_data(n=96)
    model.fit_normalizers(data.observations, data.actions, data.next_observations, data.rewards)
    optimizer = th.optim.Adam(model.parameters(), lr=2e-3)
    counts = draw_bootstrap_counts(np.random.default_rng(0), len(data), 2)
    no_holdout = np.zeros(len(data), dtype=bool)
    first = fit_ensemble(model, optimizer, data, counts, no_holdout, batch_size=16, epochs=1, patience=1)
    last = fit_ensemble(model, optimizer, data, counts, no_holdout, batch_size=16, epochs=14, patience=1)
    model.eval()
    return model, first, last


def test_training_reduces_image_physical_and_reward_error(block_model):
    _, first, last = block_model
    for part in ("image_mse", "state_mse", "reward_mse"):
        assert last.train_parts[part] < 0.7 * first.train_parts[part], part


def edge_column(images):
    """Where the edge is, read from the image: the bright fraction of each image times its width."""
    return images.reshape(len(images), -1).mean(axis=1) / 255.0 * 64


def test_fig4c_left_and_right_rollouts_differ(block_model, tmp_path):
    """Fig. 4(c): from one state, 5 steps under constant left and constant right steering."""
    model, _, _ = block_model
    start = {"image": th.as_tensor(draw_edge([32])), "physical": th.tensor([[32.0, 32.0, 0.0]])}
    five_steps = Truncation(5, 0.0, 0.0, 5, float("inf"))
    sequences = {}
    for name, steer in (("left", -1.0), ("right", 1.0)):
        rollouts = generate_rollouts(
            model, start, lambda obs, s=steer: th.full((len(obs["image"]), 1), s), five_steps, noise_std=0.0
        )
        sequences[name] = rollouts.next_observations["image"][:, 0].numpy()
    assert sequences["left"].shape == sequences["right"].shape == (5, 64, 64)
    left, right = edge_column(sequences["left"]), edge_column(sequences["right"])
    assert left[0] < 31 < 33 < right[0]  # one step already moves the edge the right way
    assert left[-1] < left[0] - 4 and right[-1] > right[0] + 4  # and it keeps going
    strip = np.concatenate([np.concatenate(list(sequences[name]), axis=1) for name in ("left", "right")], axis=0)
    import cv2

    path = tmp_path / "fig4c_strip.png"
    assert cv2.imwrite(str(path), strip.astype(np.uint8)) and path.stat().st_size > 0


@pytest.fixture(scope="module")
def trained_on_urban(urban):
    """UAMBRLSAC on the real Urban-v0 with a tiny budget (mechanics, not learning quality)."""
    model = UAMBRLSAC(
        "CnnPolicy",
        urban,
        seed=0,
        buffer_size=500,
        learning_starts=60,
        batch_size=8,
        model_fit_kwargs={"batch_size": 16, "max_gradient_steps": 4},
        model_train_freq=60,
        n_rollouts=8,
        rollout_freq=20,
        omega=2.0,  # an ensemble this young disagrees (sigma^2 ~ 0.3): keep k* > 0 for the test
        uncertainty="disagreement",  # mechanics: a 4-step model must roll out (calibrated it gets k* = 0)
        model_buffer_size=300,
    )
    model.set_logger(Logger(folder=None, output_formats=[KeyRecorder()]))
    model.learn(160)
    return model


class KeyRecorder(KVWriter):
    """Keeps every key the logger ever wrote (name_to_value is cleared at each dump)."""

    def __init__(self) -> None:
        self.keys: set[str] = set()

    def write(self, key_values, key_excluded, step=0) -> None:
        self.keys |= set(key_values)


def test_learn_on_urban_adds_uint8_virtual_images(trained_on_urban):
    model = trained_on_urban
    assert isinstance(model.ensemble, ImageEnsembleModel)
    n = model.model_buffer.size()
    assert n > 0 and model.counts["virtual_transitions"] > 0
    images = model.model_buffer.next_observations["image"][:n]
    real_space = model.observation_space["image"]
    assert images.dtype == np.uint8 == real_space.dtype and images.shape[2:] == real_space.shape
    assert images.max() > 0  # not blank
    assert np.isfinite(model.model_buffer.next_observations["physical"][:n]).all()
    written = model.logger.output_formats[0].keys | set(model.logger.name_to_value)
    assert {"model/image_mse", "model/k_step_error_1", "uambrl/zero_horizon"} <= written


def test_cnn_save_load_round_trip(trained_on_urban, urban, tmp_path):
    model = trained_on_urban
    model.save(tmp_path / "cnn.zip")
    loaded = UAMBRLSAC.load(tmp_path / "cnn.zip", env=urban)
    obs, _ = urban.reset(seed=3)
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    for (name, a), b in zip(model.ensemble.state_dict().items(), loaded.ensemble.state_dict().values()):
        assert th.equal(a, b), name
    model.policy.save(tmp_path / "policy.pt")  # standalone policy round trip
    policy = PaperCnnPolicy.load(tmp_path / "policy.pt")
    assert policy.action_embedding_dim == 64 and policy.share_features_extractor is False
    np.testing.assert_array_equal(policy.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    loaded.learn(40, reset_num_timesteps=False)
    assert loaded.num_timesteps == model.num_timesteps + 40


def test_dict_without_image_key_is_a_clear_error():
    space = gym.spaces.Dict({"position": gym.spaces.Box(-1, 1, (3,)), "goal": gym.spaces.Box(-1, 1, (3,))})
    with pytest.raises(ValueError, match="image"):
        ImageEnsembleModel(space, gym.spaces.Box(-1, 1, (1,)))


def test_cnn_policy_on_image_box():
    env = gym.make("uambrl/Urban-v0", image_only=True)
    model = UAMBRLSAC(
        "CnnPolicy",
        env,
        buffer_size=100,
        learning_starts=20,
        batch_size=8,
        model_fit_kwargs={"batch_size": 8, "max_gradient_steps": 1},
        model_train_freq=20,
        n_rollouts=4,
        rollout_freq=10,
        rollout_horizon=1,
        seed=0,
    )
    model.learn(40)
    assert isinstance(model.ensemble, ImageEnsembleModel) and not model.ensemble.is_dict
    assert model.model_buffer.size() > 0 and model.model_buffer.observations.dtype == np.uint8


def test_virtual_images_are_pixels_that_resemble_the_real_next_image(block_model):
    """decode() turns a prediction into a valid uint8-valued image close to the real next frame."""
    model, _, _ = block_model
    data = moving_block_data(n=32, seed=1)  # unseen rows
    with th.no_grad():
        prediction = model(data.observations, data.actions)
        next_obs, _ = model.decode(data.observations, prediction.normalized.mean(dim=0))
    image = next_obs["image"].numpy()
    assert image.min() >= 0 and image.max() <= 255 and np.array_equal(image, np.round(image))
    real = data.next_observations["image"].numpy()
    error = np.abs(image - real).mean()
    assert error < 0.25 * np.abs(real - real.mean()).mean()  # far better than the mean frame
    assert np.abs(edge_column(image) - edge_column(real)).mean() < 3.0  # the edge is where it moved to


def test_residual_image_starts_from_the_current_frame(urban):
    """residual_image=True: an untrained member predicts about the current frame (no change), so its
    error on real driving transitions is far below the paper decoder's gray first guess."""
    frames = []
    obs, _ = urban.reset(seed=0)
    for _ in range(17):
        next_obs, reward, *_ = urban.step(np.zeros(1, np.float32))
        frames.append((obs, next_obs, reward))
        obs = next_obs
    batch = {k: th.as_tensor(np.stack([f[0][k] for f in frames])) for k in ("image", "physical")}
    next_batch = {k: th.as_tensor(np.stack([f[1][k] for f in frames])) for k in ("image", "physical")}
    data = TransitionData(
        batch, th.zeros(len(frames), 1), next_batch, th.as_tensor([f[2] for f in frames], dtype=th.float32), th.zeros(len(frames))
    )
    errors = {}
    for residual in (False, True):
        model = ImageEnsembleModel(urban.observation_space, urban.action_space, ensemble_size=2, seed=0, residual_image=residual)
        model.fit_normalizers(data.observations, data.actions, data.next_observations, data.rewards)
        with th.no_grad():
            prediction = model(data.observations, data.actions)
            image, _ = model.decode(data.observations, prediction.normalized[0])
        errors[residual] = np.abs(image["image"].numpy() - next_batch["image"].numpy()).mean()
        if residual:
            assert np.abs(image["image"].numpy() - batch["image"].numpy()).mean() < 8.0  # about the current frame
    assert errors[True] < 0.25 * errors[False]


def test_the_no_change_baseline_is_the_pixel_mse_of_the_current_frame(urban):
    model = ImageEnsembleModel(urban.observation_space, urban.action_space, ensemble_size=2)
    data = moving_block_data(n=8)
    expected = (
        ((data.observations["image"].float() - data.next_observations["image"].float()) / 255.0).pow(2).flatten(1).mean(dim=1)
    )
    assert float(expected.min()) > 0  # the block moves
    assert th.allclose(model.no_change_image_mse(data.observations, data.next_observations), expected)
    assert float(model.no_change_image_mse(data.observations, data.observations).abs().max()) == 0.0


def test_predicting_the_mean_image_scores_one_in_the_image_group(urban):
    """The image group's unit: the data's mean frame has a squared error of 1, as the mean does for
    the physical and reward groups (so calibrated sigma^2 = 1 means "no better than the mean")."""
    model = ImageEnsembleModel(urban.observation_space, urban.action_space, ensemble_size=2)
    data = moving_block_data(n=64)
    model.fit_normalizers(*data)
    mean_frame = data.next_observations["image"].float().flatten(1).mean(dim=0) / 255.0
    n_rows = len(data)
    normalized = th.cat([(mean_frame / model.image_scale).expand(n_rows, -1), th.zeros(n_rows, 4)], dim=1)
    prediction = EnsemblePrediction(normalized.expand(2, -1, -1), None)
    image, physical, reward = model.prediction_error(
        prediction, data.observations, data.next_observations, data.rewards, by_group=True
    )
    assert float(image.mean()) == pytest.approx(1.0, rel=1e-4)
    assert float(physical.mean()) == pytest.approx(2 / 3, rel=1e-4)  # the third physical state is constant (std floor)
    assert float(reward.mean()) == pytest.approx(1.0, rel=1e-4)


def test_uncertainty_groups_leave_the_image_out_of_sigma2_and_the_error(urban):
    """``uncertainty_groups``: sigma^2 and the prediction error average over the named groups only."""
    data = moving_block_data(n=16)
    full = ImageEnsembleModel(urban.observation_space, urban.action_space, ensemble_size=3)
    vectors = ImageEnsembleModel(
        urban.observation_space, urban.action_space, ensemble_size=3, uncertainty_groups=["reward", "physical"]
    )
    assert full.uncertainty_groups == ("image", "physical", "reward") and vectors.uncertainty_groups == ("physical", "reward")
    for model in (full, vectors):
        model.fit_normalizers(*data)
    normalized = th.zeros(3, len(data), full.n_pixels + 4)
    normalized[:, :, : full.n_pixels] = th.arange(3.0).view(3, 1, 1)  # the members disagree on the image only
    prediction = EnsemblePrediction(normalized, None)
    assert float(full.uncertainty(prediction).min()) > 0.2
    assert float(vectors.uncertainty(prediction).abs().max()) == 0.0
    th.testing.assert_close(vectors.uncertainty(prediction, member_variance=0.3), th.full((len(data),), 0.3))
    args = (prediction, data.observations, data.next_observations, data.rewards)
    by_group = full.prediction_error(*args, by_group=True)
    th.testing.assert_close(full.prediction_error(*args), by_group.mean(dim=0))
    th.testing.assert_close(vectors.prediction_error(*args), by_group[1:].mean(dim=0))
    for bad in (["image", "speed"], [], "physical"):
        with pytest.raises(ValueError, match="uncertainty_groups"):
            ImageEnsembleModel(urban.observation_space, urban.action_space, ensemble_size=2, uncertainty_groups=bad)


def test_training_loss_weighs_pixels_by_their_mean_std(urban):
    """Eq. (4) keeps the pixel MSE in units of the mean per-pixel std (the decoder learned half as much
    in the variance unit of sigma^2); the two scales differ on sparse frames."""
    model = ImageEnsembleModel(urban.observation_space, urban.action_space, ensemble_size=2, learn_termination=False)
    data = moving_block_data(n=64)
    model.fit_normalizers(*data)
    pixels = data.next_observations["image"].float().flatten(1) / 255.0
    assert float(model.image_loss_scale) == pytest.approx(float(pixels.std(dim=0, unbiased=False).mean()), rel=1e-5)
    assert float(model.image_scale) == pytest.approx(float(pixels.var(dim=0, unbiased=False).mean().sqrt()), rel=1e-5)
    assert float(model.image_scale) > 1.05 * float(model.image_loss_scale)
    total, parts = model.loss(*data.select(th.arange(len(data)).expand(2, -1)))
    expected = parts["image_mse"] / model.image_loss_scale**2 + parts["reward_mse"] + parts["state_mse"]
    assert th.allclose(total, expected)
