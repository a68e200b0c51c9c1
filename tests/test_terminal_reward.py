"""Terminal transitions in the models: the image model's terminal-aware reward (continuing and terminal
rewards from separate outputs) and when a learned termination is drawn."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th

import sb3_uambrl  # noqa: F401  (registers the driving ids)
from sb3_uambrl.models import EnsemblePrediction, TransitionData, VectorEnsembleModel, fit_ensemble
from sb3_uambrl.models.ensemble_training import draw_bootstrap_counts
from sb3_uambrl.models.image_ensemble import ImageEnsembleModel
from sb3_uambrl.uambrl.calibration import calibrate
from sb3_uambrl.uambrl.rollouts import sample_transition

CRASH_REWARD = -20.0


@pytest.fixture(scope="module")
def spaces():
    env = gym.make("uambrl/Urban-v0")
    yield env.observation_space, env.action_space
    env.close()


def crash_data(n=96, seed=0):
    """A bright area whose edge moves with the action; an edge pushed past column 52 is a crash
    (terminal, reward -20), every other step earns 0.5-1 by how central the edge is."""
    rng = np.random.default_rng(seed)
    position = rng.integers(8, 57, size=n)
    action = rng.uniform(-1, 1, size=(n, 1)).astype(np.float32)
    next_position = np.clip(position + np.round(6 * action[:, 0]).astype(int), 4, 62)
    terminal = next_position > 52

    def draw(columns):
        images = np.zeros((len(columns), 1, 64, 64), dtype=np.float32)
        for i, c in enumerate(columns):
            images[i, 0, :, :c] = 255.0
        return th.as_tensor(images)

    def physical(columns):
        return th.as_tensor(np.stack([columns, columns, 0 * columns], 1), dtype=th.float32)

    reward = np.where(terminal, CRASH_REWARD, 1.0 - np.abs(next_position - 32) / 64.0)
    return TransitionData(
        {"image": draw(position), "physical": physical(position)},
        th.as_tensor(action),
        {"image": draw(next_position), "physical": physical(next_position)},
        th.as_tensor(reward, dtype=th.float32),
        th.as_tensor(terminal, dtype=th.float32),
    )


def test_normalizers_split_continuing_and_terminal_rewards(spaces):
    model = ImageEnsembleModel(*spaces, ensemble_size=2)
    data = crash_data()
    terminal = data.terminals > 0
    assert 0 < int(terminal.sum()) < len(data)
    model.fit_normalizers(*data)
    continuing = data.rewards[~terminal]
    assert float(model.target_normalizer.mean[-1]) == pytest.approx(float(continuing.mean()), abs=1e-5)
    assert float(model.target_normalizer.std[-1]) == pytest.approx(float(continuing.std(unbiased=False)), abs=1e-5)
    assert float(model.terminal_reward_normalizer.mean) == pytest.approx(CRASH_REWARD, abs=1e-5)
    assert float(model.terminal_reward_normalizer.std) == pytest.approx(float(data.rewards.std(unbiased=False)), abs=1e-5)
    # without a termination head the one reward head covers every row
    plain = ImageEnsembleModel(*spaces, ensemble_size=2, learn_termination=False)
    plain.fit_normalizers(*data)
    assert float(plain.target_normalizer.mean[-1]) == pytest.approx(float(data.rewards.mean()), abs=1e-5)


def test_continuation_loss_ignores_terminal_rewards_and_terminal_loss_ignores_the_rest(spaces):
    model = ImageEnsembleModel(*spaces, ensemble_size=2)
    data = crash_data()
    model.fit_normalizers(*data)
    batch = data.select(th.arange(len(data)).expand(2, -1))
    terminal = batch.terminals > 0
    _, parts = model.loss(*batch)
    with_rewards = lambda rewards: (batch.observations, batch.actions, batch.next_observations, rewards, batch.terminals)  # noqa: E731
    _, changed = model.loss(*with_rewards(th.where(terminal, batch.rewards - 5.0, batch.rewards)))  # crashes cost more
    assert th.equal(parts["reward_mse"], changed["reward_mse"])
    assert not th.allclose(parts["terminal_reward_mse"], changed["terminal_reward_mse"])
    _, changed = model.loss(*with_rewards(th.where(terminal, batch.rewards, batch.rewards + 0.3)))  # steps earn more
    assert th.equal(parts["terminal_reward_mse"], changed["terminal_reward_mse"])
    assert not th.allclose(parts["reward_mse"], changed["reward_mse"])


def test_trained_model_prices_crashes_like_the_real_ones(spaces):
    th.manual_seed(0)
    np.random.seed(0)
    model = ImageEnsembleModel(*spaces, ensemble_size=2, residual_image=True)
    data = crash_data()
    model.fit_normalizers(*data)
    optimizer = th.optim.Adam(model.parameters(), lr=2e-3)
    counts = draw_bootstrap_counts(np.random.default_rng(0), len(data), 2)
    fit_ensemble(model, optimizer, data, counts, np.zeros(len(data), dtype=bool), batch_size=16, epochs=12, patience=1)
    model.eval()
    with th.no_grad():
        prediction = model(data.observations, data.actions)
        _, continuation = model.decode(data.observations, prediction.normalized.mean(dim=0))
    terminal = data.terminals > 0
    predicted_crash = prediction.terminal_rewards.mean(dim=0)[terminal]
    assert th.all((predicted_crash - CRASH_REWARD).abs() < 3.0), predicted_crash
    assert float((continuation[~terminal] - data.rewards[~terminal]).abs().mean()) < 0.2
    assert float(th.sigmoid(prediction.terminal_logits.mean(dim=0)[terminal]).mean()) > 0.5
    # the error scores each row's reward against its own output: terminal rows are not 10^4 outliers
    error = model.prediction_error(prediction, data.observations, data.next_observations, data.rewards, terminals=data.terminals)
    naive = model.prediction_error(prediction, data.observations, data.next_observations, data.rewards)
    assert float(error[terminal].mean()) < 0.1 * float(naive[terminal].mean())
    assert th.equal(error[~terminal], naive[~terminal])


def test_virtual_terminal_steps_take_the_terminal_reward():
    class Decoder:
        ensemble_size = 3

        def decode(self, obs, normalized):
            return obs + normalized[:, :1], normalized[:, 1]

    rows = 6
    normalized = th.zeros(3, rows, 2)
    normalized[..., 1] = 1.0  # every member's continuation reward: 1
    logits = th.tensor([40.0, -40.0] * 3).expand(3, -1)  # rows 0, 2, 4 end (probability 1 in float32)
    terminal_rewards = th.full((3, rows), CRASH_REWARD)
    prediction = EnsemblePrediction(normalized, logits, terminal_rewards)
    _, rewards, dones, finite = sample_transition(Decoder(), prediction, th.zeros(rows, 1), th.zeros(rows, 1), noise_std=0.0)
    assert dones.tolist() == [True, False] * 3 and finite.all()
    assert rewards.tolist() == [CRASH_REWARD, 1.0] * 3
    # a non-finite terminal reward drops the row, as any other non-finite prediction
    terminal_rewards[:, 0] = float("nan")
    _, _, _, finite = sample_transition(Decoder(), prediction, th.zeros(rows, 1), th.zeros(rows, 1), noise_std=0.0)
    assert finite.tolist() == [False] + [True] * 5


def test_learned_termination_is_drawn_with_its_probability():
    class Decoder:
        ensemble_size = 2

        def decode(self, obs, normalized):
            return obs, normalized[:, 0]

    rows = 4000
    probability = th.tensor([1e-4, 0.1, 0.5, 0.9999]).repeat(rows // 4)
    logits = th.logit(probability).expand(2, -1)
    prediction = EnsemblePrediction(th.zeros(2, rows, 1), logits)
    th.manual_seed(0)
    _, _, dones, _ = sample_transition(Decoder(), prediction, th.zeros(rows, 1), th.zeros(rows, 1), noise_std=0.0)
    frequency = dones.float().reshape(-1, 4).mean(dim=0)
    assert frequency[0] == 0.0 and frequency[3] == 1.0
    assert abs(float(frequency[1]) - 0.1) < 0.03 and abs(float(frequency[2]) - 0.5) < 0.05


def test_calibration_counts_only_continuing_transitions(spaces):
    model = ImageEnsembleModel(*spaces, ensemble_size=3)
    data = crash_data()
    model.fit_normalizers(*data)
    continuing = data.select(th.nonzero(data.terminals == 0).squeeze(1))
    assert calibrate(model, data, 0.01) == calibrate(model, continuing, 0.01)
    all_terminal = data.select(th.nonzero(data.terminals > 0).squeeze(1))
    assert calibrate(model, all_terminal, 0.01).error > 0  # no continuing row: all rows count


def test_a_model_predicts_termination_only_once_real_data_held_a_terminal(spaces):
    box = gym.spaces.Box(-1.0, 1.0, (3,))
    vector = VectorEnsembleModel(box, box, ensemble_size=2)
    obs, actions = th.zeros(8, 3), th.zeros(8, 3)
    never, once = th.zeros(8), th.tensor([0.0] * 7 + [1.0])
    for model, data in (
        (vector, (obs, actions, obs, th.zeros(8))),
        (ImageEnsembleModel(*spaces, ensemble_size=2), tuple(crash_data()[:4])),
    ):
        n_rows = len(data[3])
        model.fit_normalizers(*data, never[:1].expand(n_rows))  # a task that never ended (Pendulum)
        prediction = model(data[0], data[1])
        assert prediction.terminal_logits is None and prediction.terminal_rewards is None
        # a first real crash after that fit is scored like any other row (one reward output so far)
        first_crash = once.repeat(n_rows // 8 + 1)[:n_rows]
        assert th.equal(
            model.prediction_error(prediction, data[0], data[2], data[3], terminals=first_crash),
            model.prediction_error(prediction, data[0], data[2], data[3]),
        )
        model.fit_normalizers(*data, once.repeat(n_rows // 8 + 1)[:n_rows])
        assert model(data[0], data[1]).terminal_logits is not None
        _, parts = model.loss(*TransitionData(*data, never[:1].expand(n_rows)).select(th.arange(n_rows).expand(2, -1)))
        assert "terminal_bce" in parts  # the head trains from the start either way
