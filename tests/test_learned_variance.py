"""Learned member variances (``VectorEnsembleModel(learn_variance=True)``): eq. (16)'s sigma_n^2 fitted
to each member's residuals instead of fixed, so sigma^2 sees the error all members share."""

import math

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from image_data import moving_block_data

from sb3_uambrl import UAMBRLSAC
from sb3_uambrl.models import TransitionData, VectorEnsembleModel, fit_ensemble
from sb3_uambrl.models.ensemble_training import draw_bootstrap_counts
from sb3_uambrl.models.image_ensemble import ImageEnsembleModel
from sb3_uambrl.models.uncertainty import MAX_LOG_VARIANCE, MIN_LOG_VARIANCE

BOX, ACTION = spaces.Box(-1, 1, (2,)), spaces.Box(-1, 1, (1,))


def _noisy_half(n=3000, seed=0):
    """Smooth dynamics; the reward carries noise of std 0.5 where obs[0] > 0 and none elsewhere."""
    generator = th.Generator().manual_seed(seed)
    obs = th.rand(n, 2, generator=generator) * 2 - 1
    actions = th.rand(n, 1, generator=generator) * 2 - 1
    next_obs = obs + 0.1 * th.cat([actions, obs[:, :1] * actions], dim=1)
    noise = 0.5 * th.randn(n, generator=generator) * (obs[:, 0] > 0).float()
    rewards = obs[:, 1] + noise
    return TransitionData(obs, actions, next_obs, rewards, th.zeros(n))


def _fit(
    learn_variance: bool, data: TransitionData, epochs: int = 30, patience: int = 1000, report: list | None = None
) -> VectorEnsembleModel:
    th.manual_seed(0)
    np.random.seed(0)
    model = VectorEnsembleModel(
        BOX, ACTION, ensemble_size=5, seed=0, hidden_sizes=(64, 64), learn_termination=False, learn_variance=learn_variance
    )
    model.fit_normalizers(data.observations, data.actions, data.next_observations, data.rewards)
    counts = draw_bootstrap_counts(np.random.default_rng(0), len(data), 5)
    holdout = np.zeros(len(data), dtype=bool)
    holdout[:300] = True
    optimizer = th.optim.Adam(model.parameters(), lr=1e-3)
    fitted = fit_ensemble(model, optimizer, data, counts, holdout, batch_size=128, epochs=epochs, patience=patience)
    if report is not None:
        report.append(fitted)
    return model


def test_the_variance_net_leaves_the_mean_fit_of_eq4_unchanged():
    """The variance is fitted on the detached residual by its own network: the member means are
    those of the model without it, to the bit, so only sigma^2 changes."""
    data = _noisy_half(800)
    with_variance, without = _fit(True, data, epochs=5), _fit(False, data, epochs=5)
    with th.no_grad():
        a = with_variance(data.observations, data.actions)
        b = without(data.observations, data.actions)
    assert th.equal(a.normalized, b.normalized)
    assert a.log_variances is not None and a.log_variances.shape == a.normalized.shape
    assert b.log_variances is None


def test_early_stopping_reads_eq4_not_the_variance_nll():
    """With patience 1 the fit stops on eq. (4)'s holdout loss alone: same epoch, same loss, same means."""
    data = _noisy_half(800)
    reports: list = []
    with_variance = _fit(True, data, epochs=40, patience=1, report=reports)
    without = _fit(False, data, epochs=40, patience=1, report=reports)
    assert reports[0].epochs == reports[1].epochs < 40  # it did stop early
    assert reports[0].holdout_loss == reports[1].holdout_loss
    assert th.equal(
        with_variance(data.observations, data.actions).normalized, without(data.observations, data.actions).normalized
    )


def test_learned_variance_finds_the_noise_the_members_agree_on():
    data = _noisy_half()
    model = _fit(True, data)
    test = _noisy_half(1000, seed=1)
    noisy = test.observations[:, 0] > 0
    with th.no_grad():
        prediction = model(test.observations, test.actions)
        sigma2 = model.uncertainty(prediction)
        reward_variance = prediction.log_variances.exp().mean(dim=0)[:, -1]
    # the reward's noise variance in the model's standardised units
    expected = 0.25 / float(model.target_normalizer.std[-1]) ** 2
    assert 0.5 * expected < float(reward_variance[noisy].mean()) < 2.0 * expected
    assert float(reward_variance[~noisy].mean()) < 0.1 * expected
    assert float(sigma2[noisy].mean()) > 5 * float(sigma2[~noisy].mean())


def test_uncertainty_uses_the_learned_variances_in_place_of_the_fixed_one():
    model = VectorEnsembleModel(
        BOX, ACTION, ensemble_size=3, seed=0, hidden_sizes=(8,), learn_termination=False, learn_variance=True
    )
    with th.no_grad():
        prediction = model(th.zeros(4, 2), th.zeros(4, 1))
        member_variance = prediction.log_variances.exp()
        expected = member_variance.mean(dim=0) + prediction.normalized.var(dim=0, unbiased=False)
        assert th.allclose(model.uncertainty(prediction, member_variance=123.0), expected.mean(dim=-1), atol=1e-6)


def test_log_variance_stays_inside_its_bounds():
    model = VectorEnsembleModel(
        BOX, ACTION, ensemble_size=2, seed=0, hidden_sizes=(8,), learn_termination=False, learn_variance=True
    )
    with th.no_grad():
        for layer in model.variance_network.layers:
            layer.weight.mul_(1e4)
        log_variances = model(th.randn(256, 2), th.randn(256, 1)).log_variances
    assert float(log_variances.min()) >= MIN_LOG_VARIANCE - 1e-4
    assert float(log_variances.max()) <= MAX_LOG_VARIANCE + 1e-4


def test_uambrl_sac_trains_and_round_trips_a_learned_variance_ensemble(tmp_path):
    agent = UAMBRLSAC(
        "MlpPolicy",
        "Pendulum-v1",
        learning_starts=50,
        model_train_freq=50,
        rollout_freq=25,
        n_rollouts=8,
        model_kwargs={"hidden_sizes": (32, 32), "learn_variance": True},
        seed=0,
    )
    untrained = VectorEnsembleModel(
        agent.observation_space,
        agent.action_space,
        seed=agent._model_seed,
        hidden_sizes=(32, 32),
        learn_variance=True,
        learn_termination=agent.ensemble.learn_termination,
    )
    agent.learn(120)
    assert agent.model_fits >= 1
    assert not th.equal(agent.ensemble.variance_network.layers[0].weight, untrained.variance_network.layers[0].weight)
    obs = th.as_tensor(agent.replay_buffer.observations[:16, 0])
    actions = th.as_tensor(agent.replay_buffer.actions[:16, 0])
    agent.save(tmp_path / "agent")
    loaded = UAMBRLSAC.load(tmp_path / "agent")
    with th.no_grad():
        before, after = agent.ensemble(obs, actions), loaded.ensemble(obs, actions)
    assert th.equal(before.log_variances, after.log_variances)
    assert th.equal(agent.ensemble.uncertainty(before), loaded.ensemble.uncertainty(after))


def test_learn_variance_needs_a_boolean():
    with pytest.raises(ValueError, match="learn_variance"):
        VectorEnsembleModel(BOX, ACTION, learn_variance="yes")


@pytest.mark.parametrize("model_class, space", [(VectorEnsembleModel, BOX), (ImageEnsembleModel, None)])
def test_variance_rows_must_be_known(model_class, space):
    space = space or IMAGE_SPACE
    with pytest.raises(ValueError, match="variance_rows"):
        model_class(space, ACTION, ensemble_size=2, learn_variance=True, variance_rows="holdout")
    with pytest.raises(ValueError, match="variance_rows"):  # checked even where no variance is learned
        model_class(space, ACTION, ensemble_size=2, variance_rows="out-of-bag")
    assert model_class(space, ACTION, ensemble_size=2, variance_rows="out_of_bag").variance_rows is None  # none learned


# ---------------------------------------------------------------- out-of-bag variances
def _noisy_rewards(n: int, seed: int) -> TransitionData:
    """Smooth dynamics, a reward of noise std 0.5 everywhere: a small net memorises its training rows."""
    generator = th.Generator().manual_seed(seed)
    obs = th.rand(n, 2, generator=generator) * 2 - 1
    actions = th.rand(n, 1, generator=generator) * 2 - 1
    next_obs = obs + 0.1 * th.cat([actions, obs[:, :1] * actions], dim=1)
    return TransitionData(obs, actions, next_obs, obs[:, 1] + 0.5 * th.randn(n, generator=generator), th.zeros(n))


def _fit_rows(
    variance_rows: str | None, data: TransitionData, epochs: int, counts: np.ndarray, holdout: np.ndarray
) -> VectorEnsembleModel:
    th.manual_seed(0)
    np.random.seed(0)
    model = VectorEnsembleModel(
        BOX,
        ACTION,
        ensemble_size=counts.shape[1],
        seed=0,
        hidden_sizes=(64, 64),
        learn_termination=False,
        learn_variance=variance_rows is not None,
        variance_rows=variance_rows or "in_bag",
    )
    model.fit_normalizers(data.observations, data.actions, data.next_observations, data.rewards)
    optimizer = th.optim.Adam(model.parameters(), lr=3e-3)
    fit_ensemble(model, optimizer, data, counts, holdout, batch_size=32, epochs=epochs, patience=1000)
    return model


def test_out_of_bag_variances_learn_the_error_on_unseen_rows_not_the_in_sample_one():
    """200 noisy rows, 150 epochs: a member's error on its own rows falls below its error on new ones.
    Fitted on its training residuals the variance learns the in-sample error and under-states the
    error on new inputs; fitted on its out-of-bag rows it learns the error on rows its mean never saw."""
    data, test = _noisy_rewards(200, seed=0), _noisy_rewards(1000, seed=1)
    counts = draw_bootstrap_counts(np.random.default_rng(0), len(data), 3)
    no_holdout = np.zeros(len(data), dtype=bool)
    learned = {}
    for rows in ("in_bag", "out_of_bag"):
        model = _fit_rows(rows, data, 150, counts, no_holdout)
        with th.no_grad():
            prediction = model(test.observations, test.actions)
            target = model.target_normalizer.normalize(model._targets(test.observations, test.next_observations, test.rewards))
            member_error = float(((prediction.normalized[..., -1] - target[:, -1]) ** 2).mean())  # the same for both
            learned[rows] = float(prediction.log_variances.exp()[..., -1].mean())
    assert learned["in_bag"] < 0.75 * member_error
    assert 0.75 * member_error < learned["out_of_bag"] < 2.0 * member_error
    assert learned["out_of_bag"] > 1.5 * learned["in_bag"]


def test_out_of_bag_variances_see_only_rows_outside_the_members_bootstrap_and_leave_the_means_alone():
    data = _noisy_rewards(300, seed=2)
    data = TransitionData(th.cat([data.observations[:, :1], th.arange(300.0).unsqueeze(1) / 300], dim=1), *data[1:])  # row ids
    counts = draw_bootstrap_counts(np.random.default_rng(1), len(data), 3)
    holdout = np.zeros(len(data), dtype=bool)
    holdout[::10] = True
    model = _fit_rows("out_of_bag", data, 3, counts, holdout)
    seen: list[th.Tensor] = []
    fit_variances = model.variance_loss

    def spy(obs, *rest):
        seen.append(th.round(obs[..., 1] * 300).long())  # (N, B) row ids
        return fit_variances(obs, *rest)

    model.variance_loss = spy
    optimizer = th.optim.Adam(model.parameters(), lr=3e-3)
    fit_ensemble(model, optimizer, data, counts, holdout, batch_size=32, epochs=2, patience=1000)
    assert len(seen) == 2 * math.ceil(270 / 32)  # one variance batch per mean step
    rows = th.cat(seen, dim=1)  # (N, steps * B)
    for member in range(3):
        assert (counts[rows[member].numpy(), member] == 0).all()  # never in the member's bootstrap
    assert not holdout[rows.numpy()].any()  # the holdout stays for early stopping and calibration
    # the variance batches come from their own generator: the means train as without a variance
    without, fresh = _fit_rows(None, data, 3, counts, holdout), _fit_rows("out_of_bag", data, 3, counts, holdout)
    with th.no_grad():
        assert th.equal(fresh(data.observations, data.actions).normalized, without(data.observations, data.actions).normalized)


def test_image_model_out_of_bag_variances_leave_the_means_unchanged():
    data = _block_data(64, seed=0)
    in_bag = _fit_image(True, data, epochs=2)
    th.manual_seed(0)
    np.random.seed(0)
    model = ImageEnsembleModel(IMAGE_SPACE, ACTION, ensemble_size=2, seed=0, learn_variance=True, variance_rows="out_of_bag")
    model.fit_normalizers(data.observations, data.actions, data.next_observations, data.rewards)
    head = [p.detach().clone() for name, p in model.member_parameters.items() if name.startswith("variance_head")]
    counts = draw_bootstrap_counts(np.random.default_rng(0), len(data), 2)
    batch = data.select(th.arange(8).unsqueeze(0).expand(2, -1))
    assert "variance_nll" not in model.loss(*batch)[1]  # the out-of-bag rows fit it, in fit_ensemble
    _, parts = _fit_parts(model, data, counts)
    assert np.isfinite(parts["variance_nll"])
    with th.no_grad():
        a, b = model.eval()(data.observations, data.actions), in_bag(data.observations, data.actions)
    assert th.equal(a.normalized, b.normalized)
    after = {name: p for name, p in model.member_parameters.items() if name.startswith("variance_head")}
    assert all(not th.equal(x, y) for x, y in zip(head, after.values()))  # the head did train
    in_bag_head = {name: p for name, p in in_bag.member_parameters.items() if name.startswith("variance_head")}
    assert not all(th.equal(after[name], in_bag_head[name]) for name in after)  # on other rows than the in-bag fit


def test_a_member_with_no_out_of_bag_row_fits_no_variance():
    data = _noisy_rewards(40, seed=3)
    counts = np.ones((40, 2), dtype=np.uint8)
    counts[:10, 1] = 0  # member 0's bootstrap holds every row, member 1 left ten out
    model = _fit_rows("out_of_bag", data, 1, counts, np.zeros(40, dtype=bool))
    untrained = VectorEnsembleModel(
        BOX, ACTION, ensemble_size=2, seed=0, hidden_sizes=(64, 64), learn_termination=False, learn_variance=True
    )
    trained, initial = model.variance_network.layers[0].weight, untrained.variance_network.layers[0].weight
    assert th.equal(trained[0], initial[0]) and not th.equal(trained[1], initial[1])


def _fit_parts(model, data: TransitionData, counts: np.ndarray):
    optimizer = th.optim.Adam(model.parameters(), lr=2e-3)
    report = fit_ensemble(model, optimizer, data, counts, np.zeros(len(data), dtype=bool), batch_size=32, epochs=2, patience=1000)
    return report, report.train_parts


# ---------------------------------------------------------------- the image model (Fig. 2 members)
def _block_data(n: int, seed: int) -> TransitionData:
    """test_paper_networks' moving edge; the reward carries noise of std 0.5 where the edge starts right of centre."""
    data = moving_block_data(n=n, seed=seed)
    generator = th.Generator().manual_seed(seed)
    noisy = data.observations["physical"][:, 0] > 32
    rewards = data.rewards + 0.5 * th.randn(n, generator=generator) * noisy.float()
    return TransitionData(data.observations, data.actions, data.next_observations, rewards, data.terminals)


IMAGE_SPACE = spaces.Dict({"image": spaces.Box(0, 255, (1, 64, 64), np.uint8), "physical": spaces.Box(-np.inf, np.inf, (3,))})


def _fit_image(learn_variance: bool, data: TransitionData, epochs: int) -> ImageEnsembleModel:
    th.manual_seed(0)
    np.random.seed(0)
    model = ImageEnsembleModel(IMAGE_SPACE, ACTION, ensemble_size=2, seed=0, learn_variance=learn_variance)
    model.fit_normalizers(data.observations, data.actions, data.next_observations, data.rewards)
    optimizer = th.optim.Adam(model.parameters(), lr=2e-3)
    counts = draw_bootstrap_counts(np.random.default_rng(0), len(data), 2)
    fit_ensemble(model, optimizer, data, counts, np.zeros(len(data), dtype=bool), batch_size=32, epochs=epochs, patience=1000)
    return model.eval()


def test_image_model_variance_head_leaves_the_means_unchanged():
    data = _block_data(64, seed=0)
    with_variance, without = _fit_image(True, data, epochs=2), _fit_image(False, data, epochs=2)
    with th.no_grad():
        a = with_variance(data.observations, data.actions)
        b = without(data.observations, data.actions)
    assert th.equal(a.normalized, b.normalized) and b.log_variances is None
    assert a.log_variances.shape == (2, 64, 3)  # image, physical, reward
    th.manual_seed(5)
    ImageEnsembleModel(IMAGE_SPACE, ACTION, ensemble_size=2, seed=0, learn_variance=True)
    after_with = th.rand(3)
    th.manual_seed(5)
    ImageEnsembleModel(IMAGE_SPACE, ACTION, ensemble_size=2, seed=0)
    assert th.equal(after_with, th.rand(3))  # the head leaves the global generator as it found it


def test_image_variance_head_batched_equals_member_and_round_trips():
    model = ImageEnsembleModel(IMAGE_SPACE, ACTION, ensemble_size=2, seed=3, learn_variance=True)
    data = _block_data(8, seed=2)
    model.fit_normalizers(data.observations, data.actions, data.next_observations, data.rewards)
    with th.no_grad():
        batched = model._variance_head(model._raw_outputs(data.observations, data.actions)[-1])  # (N, B, 3) raw log-variances
        for n in range(2):
            member = model.member(n)
            looped = member(
                [data.observations["image"] / 255.0],
                model.physical_normalizer.normalize(data.observations["physical"]),
                data.actions,
            )[-1]
            assert th.allclose(batched[n], looped, atol=1e-5)
        copy = ImageEnsembleModel(IMAGE_SPACE, ACTION, ensemble_size=2, seed=9, learn_variance=True)
        copy.load_state_dict(model.state_dict())
        assert th.equal(copy(data.observations, data.actions).log_variances, model(data.observations, data.actions).log_variances)


def test_image_variance_nll_leaves_terminal_rewards_out():
    """A crash's reward is the terminal head's business: the reward group's variance fits continuing rows only."""
    model = ImageEnsembleModel(IMAGE_SPACE, ACTION, ensemble_size=2, seed=0, learn_variance=True)
    data = _block_data(16, seed=3)
    terminals = (th.arange(16) % 4 == 0).float()
    model.fit_normalizers(data.observations, data.actions, data.next_observations, data.rewards, terminals)
    batch = [
        field.unsqueeze(0).expand(2, *field.shape)
        if isinstance(field, th.Tensor)
        else {k: v.unsqueeze(0).expand(2, *v.shape) for k, v in field.items()}
        for field in data
    ]
    crash_rewards = th.where(terminals > 0.5, th.full_like(data.rewards, -20.0), data.rewards).expand(2, -1)
    with th.no_grad():
        _, parts = model.loss(batch[0], batch[1], batch[2], data.rewards.expand(2, -1), terminals.expand(2, -1))
        _, crash_parts = model.loss(batch[0], batch[1], batch[2], crash_rewards, terminals.expand(2, -1))
    assert th.allclose(parts["variance_nll"], crash_parts["variance_nll"])
    assert not th.allclose(parts["terminal_reward_mse"], crash_parts["terminal_reward_mse"])  # the terminal head does see them


def test_image_model_variance_head_finds_the_noise():
    model = _fit_image(True, _block_data(256, seed=0), epochs=8)
    test = _block_data(256, seed=1)
    with th.no_grad():
        prediction = model(test.observations, test.actions)
        sigma2 = model.uncertainty(prediction)
        disagreement = model._group_means(prediction.normalized.var(dim=0, unbiased=False))  # (G, B)
    assert th.allclose(sigma2, (disagreement + prediction.log_variances.exp().mean(dim=0).T).mean(dim=0), atol=1e-6)
    noisy = test.observations["physical"][:, 0] > 32
    reward_variance = prediction.log_variances.exp().mean(dim=0)[:, 2]
    assert float(reward_variance[noisy].mean()) > 3 * float(reward_variance[~noisy].mean())
