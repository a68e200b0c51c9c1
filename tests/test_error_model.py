"""The explicit error model (``uncertainty="error_model"``): σ² from a regressor of the ensemble's
out-of-bag error, so that it ranks transitions by the error the members share."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from image_data import moving_block_data
from test_calibration import SMALL

from sb3_uambrl import UAMBRLSAC
from sb3_uambrl.models import TransitionData, VectorEnsembleModel
from sb3_uambrl.models.error_model import (
    ERROR_MODEL_DEFAULTS,
    ErrorModel,
    error_model_settings,
    member_errors,
    members_prediction,
    out_of_bag_targets,
)
from sb3_uambrl.models.image_ensemble import ImageEnsembleModel
from sb3_uambrl.uambrl.calibration import calibrate
from sb3_uambrl.uambrl.horizon import uncalibrated_sigma2

BOX, ACTION = spaces.Box(-1, 1, (2,)), spaces.Box(-1, 1, (1,))


def _spearman(a: np.ndarray, b: np.ndarray) -> float:
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def _vector_data(n: int = 64, seed: int = 0) -> TransitionData:
    generator = th.Generator().manual_seed(seed)
    obs = th.rand(n, 2, generator=generator) * 2 - 1
    actions = th.rand(n, 1, generator=generator) * 2 - 1
    return TransitionData(obs, actions, obs + 0.1 * actions, obs[:, 0] * actions[:, 0], th.zeros(n))


def test_settings_fill_defaults_and_refuse_unknown_or_bad_values():
    assert error_model_settings(None) == {**ERROR_MODEL_DEFAULTS, "hidden_sizes": (64, 64)}
    assert error_model_settings({"gradient_steps": 7})["gradient_steps"] == 7
    with pytest.raises(ValueError, match=re.escape("unknown uncertainty_kwargs['error_model'] keys ['steps']")):
        error_model_settings({"steps": 7})
    for key, value in (("gradient_steps", 0), ("batch_size", 2.5), ("max_rows", True), ("learning_rate", -1.0)):
        with pytest.raises(ValueError, match=key):
            error_model_settings({key: value})
    with pytest.raises(ValueError, match="hidden_sizes"):
        ErrorModel(BOX, 1, hidden_sizes=(0,))
    with pytest.raises(ValueError, match="must be a Box, Discrete, MultiDiscrete or MultiBinary space"):
        ErrorModel(spaces.Text(3), 1)
    discrete = ErrorModel(spaces.Discrete(3), 1)  # one-hot, as the ensembles read it
    assert discrete.features(th.tensor([[2], [0]]), th.zeros(2, 1), th.ones(2)).shape == (2, 3 + 1 + 1)


def test_the_agent_refuses_error_model_settings_without_the_error_model():
    with pytest.raises(ValueError, match="only with uncertainty='error_model'"):
        UAMBRLSAC("MlpPolicy", "Pendulum-v1", uncertainty_kwargs={"error_model": {"gradient_steps": 10}})
    with pytest.raises(ValueError, match=re.escape("unknown uncertainty_kwargs['error_model'] keys ['width']")):
        UAMBRLSAC("MlpPolicy", "Pendulum-v1", uncertainty="error_model", uncertainty_kwargs={"error_model": {"width": 10}})


def test_features_pool_images_flatten_vectors_and_append_action_and_log_disagreement():
    space = spaces.Dict({"image": spaces.Box(0, 255, (1, 64, 64), np.uint8), "physical": spaces.Box(-1, 1, (3,))})
    model = ErrorModel(space, 2, pooled_size=8)
    image = th.zeros(4, 1, 64, 64, dtype=th.uint8)
    image[:, :, :, :32] = 255  # left half bright
    physical, actions = th.arange(12.0).reshape(4, 3), th.ones(4, 2)
    features = model.features({"image": image, "physical": physical}, actions, th.full((4,), np.e))
    assert features.shape == (4, 64 + 3 + 2 + 1) == (4, model.normalizer.mean.shape[0])
    pooled = features[:, :64].reshape(4, 8, 8)
    assert th.equal(pooled[:, :, :4], th.ones(4, 8, 4)) and th.equal(pooled[:, :, 4:], th.zeros(4, 8, 4))
    assert th.equal(features[:, 64:67], physical) and th.equal(features[:, 67:69], actions)
    assert th.allclose(features[:, -1], th.ones(4))  # log(e)


def test_a_decoded_float_frame_gets_the_features_of_the_same_uint8_frame():
    """Rollout steps after the first read the image model's decoded frames: float tensors valued 0..255."""
    space = spaces.Dict({"image": spaces.Box(0, 255, (1, 64, 64), np.uint8), "physical": spaces.Box(-1, 1, (3,))})
    model = ErrorModel(space, 1, pooled_size=8)
    image = th.randint(0, 256, (4, 1, 64, 64), generator=th.Generator().manual_seed(0), dtype=th.uint8)
    physical, actions, disagreement = th.zeros(4, 3), th.zeros(4, 1), th.ones(4)
    features = model.features({"image": image, "physical": physical}, actions, disagreement)
    decoded = model.features({"image": image.float(), "physical": physical}, actions, disagreement)
    assert th.allclose(features, decoded) and float(features[:, :64].max()) <= 1.0


def test_a_column_constant_on_the_fitted_rows_does_not_blow_up_a_small_change():
    model = ErrorModel(BOX, 1)
    features = th.cat([th.zeros(32, 1), th.randn(32, 3, generator=th.Generator().manual_seed(0))], dim=1)
    model.normalizer.fit(features)
    moved = features[:1].clone()
    moved[0, 0] = 1.0 / 255.0  # a one-grey-level change where the fitted rows were all the same
    assert float(model.normalizer.normalize(moved)[0, 0]) < 1.0


def test_members_prediction_and_member_errors_are_each_members_own():
    model = VectorEnsembleModel(BOX, ACTION, ensemble_size=3, seed=0, hidden_sizes=(16,), learn_termination=False)
    data = _vector_data()
    model.fit_normalizers(data.observations, data.actions, data.next_observations, data.rewards)
    with th.no_grad():
        prediction = model(data.observations, data.actions)
        errors = member_errors(model, prediction, data)
        target = model.target_normalizer.normalize(model._targets(data.observations, data.next_observations, data.rewards))
    expected = ((prediction.normalized - target) ** 2).mean(dim=-1).T
    assert errors.shape == (64, 3) and th.allclose(errors, expected)
    assert th.equal(members_prediction(prediction, [0, 2]).normalized, prediction.normalized[[0, 2]])


def test_out_of_bag_targets_average_the_members_that_left_a_row_out():
    model = VectorEnsembleModel(BOX, ACTION, ensemble_size=3, seed=0, hidden_sizes=(16,), learn_termination=False)
    data = _vector_data(6)
    model.fit_normalizers(data.observations, data.actions, data.next_observations, data.rewards)
    error_model = ErrorModel(BOX, 1)
    counts = np.array([[0, 1, 1], [0, 0, 1], [1, 1, 1], [0, 0, 0], [2, 0, 1], [1, 2, 1]], dtype=np.uint8)
    features, log_errors = out_of_bag_targets(model, error_model, data, counts, member_variance=1e-4)
    with th.no_grad():
        prediction = model(data.observations, data.actions)
        own = member_errors(model, prediction, data)
    expected = th.stack([own[0, 0], own[1, :2].mean(), own[3].mean(), own[4, 1]])  # rows 2 and 5: no member left them out
    assert th.allclose(log_errors, th.log(expected))
    disagreement = model.uncertainty(prediction, 1e-4)[[0, 1, 3, 4]]
    assert th.equal(features, error_model.features(data.observations[[0, 1, 3, 4]], data.actions[[0, 1, 3, 4]], disagreement))


def test_the_error_model_learns_to_rank_an_input_dependent_error():
    """log error = 3 * x0 (x0 uniform in [-1, 1]) plus noise: after fitting, its predictions rank fresh rows."""
    generator = th.Generator().manual_seed(0)
    x = th.rand(2000, 2, generator=generator) * 2 - 1
    actions = th.rand(2000, 1, generator=generator) * 2 - 1
    log_errors = 3 * x[:, 0] + 0.3 * th.randn(2000, generator=generator)
    th.manual_seed(0)
    model = ErrorModel(BOX, 1)
    features = model.features(x, actions, th.ones(2000))
    optimizer = th.optim.Adam(model.parameters(), lr=1e-3)
    loss = model.fit(optimizer, features[:1500], log_errors[:1500], 1500, 256, np.random.default_rng(0))
    with th.no_grad():
        predicted = model.sigma2(x[1500:], actions[1500:], th.ones(500))
    assert loss < 0.2
    assert _spearman(predicted.numpy(), log_errors[1500:].numpy()) > 0.9


def _error_model_agent(**kwargs) -> UAMBRLSAC:
    settings = {**SMALL, "uncertainty": "error_model", "uncertainty_kwargs": {"error_model": {"gradient_steps": 50}}, **kwargs}
    return UAMBRLSAC("MlpPolicy", "Pendulum-v1", **settings)


def test_an_error_model_agent_starts_like_a_calibrated_one():
    """The error model's weights come from a generator of their own: SAC's networks and the ensemble
    are those of the same seed without it."""
    plain, with_model = UAMBRLSAC("MlpPolicy", "Pendulum-v1", **SMALL), _error_model_agent()
    for a, b in zip(plain.policy.parameters(), with_model.policy.parameters()):
        assert th.equal(a, b)
    for a, b in zip(plain.ensemble.parameters(), with_model.ensemble.parameters()):
        assert th.equal(a, b)
    assert plain.error_model is None and with_model._truncation.error_model is with_model.error_model


def test_a_refit_trains_the_error_model_and_calibrates_its_prediction(tmp_path):
    agent = _error_model_agent()
    agent.learn(400)  # random actions into D_E, no fit (learning_starts)
    agent.model_epochs, agent.model_max_gradient_steps = 2, None
    before = [p.detach().clone() for p in agent.error_model.parameters()]
    agent.fit_model()
    assert any(not th.equal(a, b) for a, b in zip(before, agent.error_model.parameters()))
    assert agent.logger.name_to_value["model/error_model_rows"] > 0
    # the factor maps the error model's mean prediction on the holdout rows to their mean error
    data, slots = agent.real_transitions()
    holdout = data.select(th.as_tensor(np.flatnonzero(agent._holdout_slots[slots])))
    result = calibrate(agent.ensemble, holdout, agent.model_noise_std**2, error_model=agent.error_model)
    assert agent.uncertainty_calibration == pytest.approx(result.factor)
    assert result.factor * result.disagreement == pytest.approx(result.error)
    # truncation reads the error model's sigma^2, times that factor
    obs, actions = holdout.observations[:8], holdout.actions[:8]
    with th.no_grad():
        prediction = agent.ensemble(obs, actions)
        expected = agent.uncertainty_calibration * agent.error_model.sigma2(
            obs, actions, agent.ensemble.uncertainty(prediction, 1e-4)
        )
        assert th.allclose(agent._truncation.sigma2(agent.ensemble, prediction, agent.model_noise_std, obs, actions), expected)
        assert th.allclose(
            uncalibrated_sigma2(agent.ensemble, prediction, obs, actions, 1e-4), agent.ensemble.uncertainty(prediction, 1e-4)
        )
    # save/load round-trips the error model, its optimiser and the factor exactly
    agent.save(tmp_path / "agent")
    loaded = UAMBRLSAC.load(tmp_path / "agent")
    assert loaded.uncertainty == "error_model" and loaded.error_model_kwargs == {"gradient_steps": 50}
    assert loaded.uncertainty_kwargs == {"error_model": {"gradient_steps": 50}}
    for a, b in zip(agent.error_model.state_dict().values(), loaded.error_model.state_dict().values()):
        assert th.equal(a, b)
    saved_state, loaded_state = (
        agent.error_model_optimizer.state_dict()["state"],
        loaded.error_model_optimizer.state_dict()["state"],
    )
    assert saved_state.keys() == loaded_state.keys() and len(saved_state) > 0
    for index, moments in saved_state.items():
        assert all(th.equal(moments[name], loaded_state[index][name]) for name in ("exp_avg", "exp_avg_sq"))
    assert loaded._truncation.error_model is loaded.error_model and loaded._truncation.scale == agent.uncertainty_calibration
    with th.no_grad():
        assert th.equal(
            loaded._truncation.sigma2(loaded.ensemble, loaded.ensemble(obs, actions), loaded.model_noise_std, obs, actions),
            agent._truncation.sigma2(agent.ensemble, prediction, agent.model_noise_std, obs, actions),
        )


def test_out_of_bag_targets_a_fit_and_sigma2_run_with_the_image_model():
    data = moving_block_data(96)
    space = spaces.Dict({"image": spaces.Box(0, 255, (1, 64, 64), np.uint8), "physical": spaces.Box(-100, 100, (3,))})
    model = ImageEnsembleModel(space, ACTION, ensemble_size=2, seed=0, residual_image=True)
    model.fit_normalizers(data.observations, data.actions, data.next_observations, data.rewards, data.terminals)
    error_model = ErrorModel(space, 1, pooled_size=8)
    counts = np.zeros((96, 2), dtype=np.uint8)
    counts[::2, 0] = 1  # member 0 trained on the even rows, member 1 on none
    features, log_errors = out_of_bag_targets(model, error_model, data, counts, member_variance=1e-4)
    assert features.shape == (96, 64 + 3 + 1 + 1) and th.isfinite(log_errors).all()
    optimizer = th.optim.Adam(error_model.parameters(), lr=1e-3)
    error_model.fit(optimizer, features, log_errors, 20, 32, np.random.default_rng(0))
    with th.no_grad():
        sigma2 = uncalibrated_sigma2(
            model, model(data.observations, data.actions), data.observations, data.actions, 1e-4, error_model
        )
    assert sigma2.shape == (96,) and bool((sigma2 > 0).all())


def test_the_driving_runner_records_the_error_models_prediction_per_refit():
    from sb3_uambrl.experiments.driving_jobs import holdout_diagnostics

    agent = _error_model_agent(model_fit_kwargs={"holdout_ratio": 0.3})
    agent.learn(200)
    agent.model_epochs, agent.model_max_gradient_steps = 1, None
    assert "predicted_error" not in holdout_diagnostics(UAMBRLSAC("MlpPolicy", "Pendulum-v1", **SMALL).learn(200))
    agent.fit_model()
    record = holdout_diagnostics(agent)
    assert record["predicted_error"] > 0 and record["calibration_factor"] == agent.uncertainty_calibration
    assert record["predicted_error"] * agent.uncertainty_calibration == pytest.approx(
        record["error"], rel=1e-4
    )  # the same holdout rows


def test_a_non_finite_member_error_never_becomes_a_target_and_sigma2_stays_finite():
    model = VectorEnsembleModel(BOX, ACTION, ensemble_size=3, seed=0, hidden_sizes=(16,), learn_termination=False)
    data = _vector_data(8)
    model.fit_normalizers(data.observations, data.actions, data.next_observations, data.rewards)
    with th.no_grad():
        model.network.layers[-1].bias[1] = float("nan")  # member 1 diverged: NaN for every row
    counts = np.ones((8, 3), dtype=np.uint8)
    counts[:4, 1] = 0  # rows 0-3: only member 1 left them out
    counts[4:, 0] = 0  # rows 4-7: only member 0
    error_model = ErrorModel(BOX, 1)
    features, log_errors = out_of_bag_targets(model, error_model, data, counts, member_variance=1e-4)
    assert len(log_errors) == 0  # member 1's rows have NaN targets, and its NaN enters every row's eq. (16) feature
    with th.no_grad():
        error_model.network[-1].bias.fill_(1e6)  # an exploding error model
        sigma2 = error_model.sigma2(data.observations, data.actions, th.ones(8))
    assert th.isfinite(sigma2).all() and float(sigma2.max()) <= np.exp(4.0) + 1e-3


def test_a_k_step_error_model_fits_its_known_steps_and_its_first_output_is_sigma2():
    generator = th.Generator().manual_seed(0)
    x, actions = th.rand(1000, 2, generator=generator) * 2 - 1, th.zeros(1000, 1)
    steps = th.arange(1, 4).float()
    log_errors = x[:, :1] * steps - 3.0  # step k's log error: k * x0 - 3
    log_errors[::2, 2] = float("nan")  # half the rows' episodes ended before step 3
    th.manual_seed(0)
    model = ErrorModel(BOX, 1, horizon=3)
    features = model.features(x, actions, th.ones(1000))
    loss = model.fit(th.optim.Adam(model.parameters(), lr=1e-3), features, log_errors, 1500, 256, np.random.default_rng(0))
    assert np.isfinite(loss) and loss < 0.05
    with th.no_grad():
        step_sigma2 = model.step_sigma2(x, actions, th.ones(1000))
        assert step_sigma2.shape == (1000, 3)
        assert th.equal(model.sigma2(x, actions, th.ones(1000)), step_sigma2[:, 0])
        assert float((step_sigma2.log() - th.nan_to_num(log_errors, nan=0.0))[1::2].abs().mean()) < 0.2
    with pytest.raises(ValueError, match="horizon"):
        ErrorModel(BOX, 1, horizon=0)


def _agent_buffer(agent: UAMBRLSAC):
    """(slots, counts) of D_E's continuing training rows, as fit_error_model reads them."""
    data, slots = agent.real_transitions()
    rows = np.flatnonzero(~agent._holdout_slots[slots] & (data.terminals.numpy().reshape(-1) < 0.5))
    return slots[rows], agent._bootstrap_counts[slots][rows]


def test_k_step_targets_are_the_left_out_members_open_loop_errors():
    from sb3_uambrl.uambrl.multistep_error import open_loop_errors, out_of_bag_run_targets, real_runs

    agent = _error_model_agent(uncertainty_kwargs={"error_model": {"horizon": 3}})
    agent.learn(400)
    slots, counts = _agent_buffer(agent)
    counts = np.ones_like(counts)
    counts[:, 1] = 0  # member 1 alone left every row out
    counts[:5] = 1  # and no member the first five
    features, log_errors = out_of_bag_run_targets(
        agent.ensemble, agent.error_model, agent.replay_buffer, slots, counts, agent.model_noise_std**2, agent.model_rewards()
    )
    assert log_errors.shape == (len(slots) - 5, 3) and features.shape[0] == len(slots) - 5
    runs = real_runs(agent.replay_buffer, slots[5:], 3, rewards=agent.model_rewards())
    member_1 = th.zeros(len(slots) - 5, agent.ensemble_size)
    member_1[:, 1] = 1.0
    expected = open_loop_errors(agent.ensemble, runs, member_1)
    assert th.allclose(log_errors, th.log(expected), equal_nan=True)
    # step 1 of member 1's rollout is member 1's own one-step error
    data = TransitionData(
        runs.observations, runs.actions[:, 0], runs.next_observations[:, 0], runs.rewards[:, 0], runs.terminals[:, 0]
    )
    with th.no_grad():
        own = member_errors(agent.ensemble, agent.ensemble(data.observations, data.actions), data)[:, 1]
    assert th.allclose(log_errors[:, 0], th.log(own))


def test_a_k_step_error_model_sets_the_horizon_and_round_trips(tmp_path):
    agent = _error_model_agent(uncertainty_kwargs={"error_model": {"gradient_steps": 50, "horizon": 3}}, k_base=5)
    agent.learn(400)
    agent.model_epochs, agent.model_max_gradient_steps = 2, None
    agent.fit_model()
    factors = agent.step_uncertainty_calibration
    assert len(factors) == 3 and all(np.isfinite(f) and f > 0 for f in factors)
    assert agent._truncation.step_scales == tuple(factors) and agent._truncation.reads_step_errors
    assert agent.logger.name_to_value["model/step_calibration_factor_3"] == factors[2]
    data, slots = agent.real_transitions()
    obs, actions = data.observations[:64], data.actions[:64]
    with th.no_grad():
        prediction = agent.ensemble(obs, actions)
        step_sigma2 = agent._truncation.step_sigma2(agent.ensemble, prediction, agent.model_noise_std, obs, actions)
        expected = th.as_tensor(factors) * agent.error_model.step_sigma2(
            obs, actions, agent.ensemble.uncertainty(prediction, 1e-4)
        )
        assert th.allclose(step_sigma2, expected)
        sigma2, horizons = agent._truncation.at_start(agent.ensemble, prediction, agent.model_noise_std, obs, actions)
        assert th.equal(sigma2, agent._truncation.sigma2(agent.ensemble, prediction, agent.model_noise_std, obs, actions))
    threshold = agent._truncation.threshold
    within = (step_sigma2 <= threshold).numpy()
    assert horizons.max() <= 3 and (horizons == np.cumprod(within, axis=1).sum(axis=1)).all()  # at most K = 3 < k_base
    agent.inject_rollouts()
    assert agent.last_rollouts["k_star"].max() <= 3 and agent.last_rollouts["lengths"].max() <= 3
    agent.save(tmp_path / "agent")
    loaded = UAMBRLSAC.load(tmp_path / "agent")
    assert loaded.error_model.horizon == 3 and loaded._truncation.step_scales == tuple(factors)
    with th.no_grad():
        assert th.equal(
            loaded._truncation.step_sigma2(loaded.ensemble, prediction, loaded.model_noise_std, obs, actions), step_sigma2
        )


def test_a_k_step_error_model_needs_the_adaptive_horizon():
    with pytest.raises(ValueError, match="rollout_horizon='adaptive'"):
        _error_model_agent(uncertainty_kwargs={"error_model": {"horizon": 3}}, rollout_horizon=3)
