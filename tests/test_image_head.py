"""``ImageEnsembleModel(image_head=False)``: members without Table I's decoder, for ego-motion rollouts."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from image_data import moving_block_data
from test_ego_motion_frames import TINY_URBAN, assert_stored_frames_are_moved_start_frames

import sb3_uambrl  # noqa: F401  (registers the driving ids)
from sb3_uambrl import UAMBRLSAC
from sb3_uambrl.models.image_ensemble import ImageEnsembleModel


@pytest.fixture(scope="module")
def urban():
    return gym.make("uambrl/Urban-v0")


def pair(urban, **kwargs):
    """A full ensemble and a decoder-free one holding the full one's shared parameters."""
    full = ImageEnsembleModel(urban.observation_space, urban.action_space, ensemble_size=3, **kwargs)
    lean = ImageEnsembleModel(urban.observation_space, urban.action_space, ensemble_size=3, image_head=False, **kwargs)
    shared = {name: value for name, value in full.state_dict().items() if name in lean.state_dict()}
    assert set(lean.state_dict()) == set(shared)  # nothing of its own
    lean.load_state_dict(shared)
    return full, lean


def test_no_decoder_is_built(urban):
    full, lean = pair(urban)
    assert any("decoder" in name for name in full.member_parameters)
    assert not any("decoder" in name for name in lean.member_parameters)
    assert sum(p.numel() for p in lean.parameters()) < 0.7 * sum(p.numel() for p in full.parameters())  # 1.30M against 2.17M
    assert lean.group_names() == ["physical", "reward"] and lean.uncertainty_groups == ("physical", "reward")
    assert lean.n_pixels == 0


def test_without_the_decoder_the_other_outputs_and_losses_are_the_full_models(urban):
    full, lean = pair(urban, learn_variance=True)
    data = moving_block_data(n=16)
    for model in (full, lean):
        model.fit_normalizers(*data)
    with th.no_grad():
        whole, part = full(data.observations, data.actions), lean(data.observations, data.actions)
    th.testing.assert_close(part.normalized, whole.normalized[..., full.n_pixels :])
    th.testing.assert_close(part.terminal_logits, whole.terminal_logits)
    th.testing.assert_close(part.log_variances, whole.log_variances[..., 1:])  # the image column is gone
    args = (data.observations, data.next_observations, data.rewards)
    th.testing.assert_close(
        lean.prediction_error(part, *args, by_group=True), full.prediction_error(whole, *args, by_group=True)[1:]
    )
    full.uncertainty_groups = ("physical", "reward")
    th.testing.assert_close(lean.uncertainty(part), full.uncertainty(whole))
    batch = data.select(th.arange(len(data)).expand(3, -1))
    total, parts = lean.loss(*batch)
    full_total, full_parts = full.loss(*batch)
    assert "image_mse" not in parts and "image_mse" in full_parts
    for name in ("state_mse", "reward_mse", "terminal_bce", "terminal_reward_mse"):
        th.testing.assert_close(parts[name], full_parts[name])
    th.testing.assert_close(parts["eq4_loss"], full_parts["eq4_loss"] - full_parts["image_mse"] / full.image_loss_scale**2)
    total.sum().backward()
    assert all(p.grad is not None and th.isfinite(p.grad).all() for p in lean.parameters() if p.requires_grad)


def test_without_the_decoder_the_normalisers_skip_the_pixel_statistics_and_draw_as_the_full_models(urban):
    full, lean = pair(urban)
    data = moving_block_data(n=16)
    after = []
    for model in (full, lean):
        th.manual_seed(3)
        model.fit_normalizers(*data)
        after.append(th.rand(4))  # the same row draw: a run's random streams do not depend on the decoder
    th.testing.assert_close(after[0], after[1])
    assert float(lean.image_scale) == float(lean.image_loss_scale) == 1.0  # unused without a decoder: not computed
    assert float(full.image_scale) != 1.0
    th.testing.assert_close(lean.physical_normalizer.mean, full.physical_normalizer.mean)
    th.testing.assert_close(lean.target_normalizer.std, full.target_normalizer.std)


def test_decoded_frames_are_held_and_the_vector_keys_predicted(urban):
    _, lean = pair(urban)
    data = moving_block_data(n=8)
    lean.fit_normalizers(*data)
    with th.no_grad():
        prediction = lean(data.observations, data.actions)
        next_obs, reward = lean.decode(data.observations, prediction.normalized[0])
    assert th.equal(next_obs["image"], data.observations["image"].to(next_obs["image"].dtype))
    change = lean.target_normalizer.denormalize(prediction.normalized[0])
    th.testing.assert_close(next_obs["physical"], data.observations["physical"].float() + change[:, :-1])
    th.testing.assert_close(reward, change[:, -1])


def test_bad_image_head_settings_are_refused(urban):
    space, actions = urban.observation_space, urban.action_space
    with pytest.raises(ValueError, match="image_head"):
        ImageEnsembleModel(space, actions, ensemble_size=2, image_head="no")
    with pytest.raises(ValueError, match="residual_image"):
        ImageEnsembleModel(space, actions, ensemble_size=2, image_head=False, residual_image=True)
    with pytest.raises(ValueError, match="uncertainty_groups"):
        ImageEnsembleModel(space, actions, ensemble_size=2, image_head=False, uncertainty_groups=["image"])
    with pytest.raises(ValueError, match="vector"):  # nothing left to predict but the reward
        ImageEnsembleModel(space["image"], actions, ensemble_size=2, image_head=False)


def test_only_ego_motion_rollouts_run_without_a_decoder():
    for virtual_image in ("predicted", "held"):
        with pytest.raises(ValueError, match="image_head"):
            UAMBRLSAC(
                "MultiInputPolicy",
                gym.make("uambrl/Urban-v0"),
                virtual_image=virtual_image,
                model_kwargs={"image_head": False},
                **TINY_URBAN,
            )


@pytest.fixture(scope="module")
def lean_agent():
    model = UAMBRLSAC(
        "MultiInputPolicy",
        gym.make("uambrl/Urban-v0"),
        virtual_image="ego_motion",
        model_kwargs={"image_head": False},
        **TINY_URBAN,
    )
    model.learn(80)
    return model


def test_a_decoder_free_agent_fills_d_m_with_moved_frames_and_round_trips(lean_agent, tmp_path):
    model = lean_agent
    assert_stored_frames_are_moved_start_frames(model)
    model.save(tmp_path / "model")
    loaded = UAMBRLSAC.load(tmp_path / "model")
    assert not loaded.ensemble.image_head
    for name, value in model.ensemble.state_dict().items():
        assert th.equal(value, loaded.ensemble.state_dict()[name])


def test_fig4_strips_show_the_frames_rollouts_store(lean_agent):
    """The decoder-free model holds frames; the strips show the moved ones that D_M holds."""
    from sb3_uambrl.experiments.driving_jobs import decode_frames, rollout_strips

    for side in rollout_strips(lean_agent).values():
        predicted = decode_frames(side["predicted"])
        assert predicted.shape == (6, 64, 64)
        assert any(not np.array_equal(frame, predicted[0]) for frame in predicted[1:])
