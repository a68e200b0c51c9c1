"""Rollout generation (Table I lines 7-12): eq. (18) horizons, per-step cut, NaN handling, terminals."""

import math

import numpy as np
import torch as th

from sb3_uambrl.models import EnsemblePrediction
from sb3_uambrl.models.uncertainty import ensemble_uncertainty
from sb3_uambrl.uambrl.horizon import Truncation
from sb3_uambrl.uambrl.model_buffer import ModelReplayBuffer
from sb3_uambrl.uambrl.rollouts import generate_rollouts


class SpreadModel(th.nn.Module):
    """Members disagree by +-obs[0], so sigma^2 = obs[0]^2; each step adds 1 to the state."""

    ensemble_size = 4

    def __init__(self, nan_rows=None):
        super().__init__()
        self.nan_rows = nan_rows

    def forward(self, obs, actions):
        signs = th.tensor([-1.0, 1.0, -1.0, 1.0]).reshape(4, 1, 1)
        return EnsemblePrediction(signs * obs[:, :1].unsqueeze(0).expand(4, -1, 2), None)

    def uncertainty(self, prediction, member_variance):
        return ensemble_uncertainty(prediction.normalized, member_variance)

    def decode(self, obs, normalized):
        next_obs = obs + 1.0
        if self.nan_rows is not None:
            next_obs = th.where(self.nan_rows(obs)[:, None], th.full_like(next_obs, math.nan), next_obs)
        return next_obs, th.zeros(len(obs))


def zero_policy(obs):
    return th.zeros(len(obs), 1)


def test_horizon_from_start_state_and_per_step_threshold():
    truncation = Truncation("adaptive", k_base=5.0, omega=4.0, k_max=10, threshold=5.0 / 4.0)
    start = th.tensor([[0.1], [0.5], [2.0]])
    rollouts = generate_rollouts(SpreadModel(), start, zero_policy, truncation, noise_std=0.0)
    # eq. (18): sigma^2 = 0.01, 0.25, 4.0 -> k* = 5, 4, 0
    assert rollouts.start_horizons.tolist() == [5, 4, 0]
    np.testing.assert_allclose(rollouts.start_sigma2, [0.01, 0.25, 4.0], rtol=1e-6)
    # sigma^2 along row 0: 0.01, 1.21, 4.41 (> 1.25: cut); row 1: 0.25, 2.25 (cut)
    assert rollouts.lengths.tolist() == [2, 1, 0]
    assert rollouts.n_uncertain == 2
    assert len(rollouts.rewards) == 3


def test_fixed_horizon_ignores_uncertainty():
    truncation = Truncation(3, k_base=0.0, omega=0.0, k_max=0, threshold=math.inf)
    rollouts = generate_rollouts(SpreadModel(), th.tensor([[0.1], [5.0]]), zero_policy, truncation, noise_std=0.0)
    assert rollouts.start_horizons.tolist() == [3, 3]
    assert rollouts.lengths.tolist() == [3, 3]
    assert th.equal(rollouts.next_observations[-2:], th.tensor([[3.1], [8.0]]))


def test_nonfinite_predictions_are_dropped_and_counted():
    model = SpreadModel(nan_rows=lambda obs: (obs[:, 0] > 0.15) & (obs[:, 0] < 0.35))
    truncation = Truncation(4, k_base=0.0, omega=0.0, k_max=0, threshold=math.inf)
    rollouts = generate_rollouts(model, th.tensor([[0.1], [0.2], [0.3]]), zero_policy, truncation, noise_std=0.0)
    assert rollouts.n_nonfinite == 2
    assert rollouts.lengths.tolist() == [4, 0, 0]
    assert th.isfinite(rollouts.next_observations).all()
    buffer = ModelReplayBuffer(100, *_spaces())
    buffer.extend(*(rollouts[i] for i in (0, 2, 1, 3, 4)))
    assert buffer.size() == 4


def test_termination_fn_ends_rollouts():
    truncation = Truncation(5, k_base=0.0, omega=0.0, k_max=0, threshold=math.inf)
    ends_above_one = lambda obs, act, next_obs: next_obs[:, 0] > 1.0  # noqa: E731
    rollouts = generate_rollouts(
        SpreadModel(), th.tensor([[0.5], [-2.5]]), zero_policy, truncation, 0.0, termination_fn=ends_above_one
    )
    assert rollouts.lengths.tolist() == [1, 4]
    assert rollouts.n_terminal == 2
    assert rollouts.dones.sum().item() == 2


def test_reward_term_is_added_and_kept_for_the_stored_rows():
    truncation = Truncation(3, k_base=0.0, omega=0.0, k_max=0, threshold=math.inf)
    ends_above_two = lambda obs, act, next_obs: next_obs[:, 0] > 2.0  # noqa: E731
    term = lambda next_obs: 10.0 * next_obs[:, 0]  # noqa: E731
    start = th.tensor([[0.5], [1.5], [-3.0], [0.2]])
    nan_at = lambda obs: (obs[:, 0] > 0.15) & (obs[:, 0] < 0.25)  # noqa: E731  (row 3's first step is dropped)
    rollouts = generate_rollouts(
        SpreadModel(nan_at), start, zero_policy, truncation, 0.0, termination_fn=ends_above_two, reward_term=term
    )
    assert rollouts.lengths.tolist() == [2, 1, 3, 0]  # row 1 ends at 2.5, row 0 at 2.5 a step later
    assert th.equal(rollouts.reward_terms, term(rollouts.next_observations))  # the stored rows' terms alone
    assert th.equal(rollouts.rewards, rollouts.reward_terms)  # SpreadModel's own reward is 0
    assert generate_rollouts(SpreadModel(), start, zero_policy, truncation, 0.0).reward_terms is None
    nothing = generate_rollouts(SpreadModel(lambda obs: obs[:, 0] < 9), start, zero_policy, truncation, 0.0, reward_term=term)
    assert nothing.reward_terms.shape == (0,) and len(nothing.rewards) == 0


def _spaces():
    from gymnasium import spaces

    return spaces.Box(-np.inf, np.inf, (1,)), spaces.Box(-1, 1, (1,))


def test_model_buffer_extend_wraps_and_refuses_nan():
    buffer = ModelReplayBuffer(5, *_spaces())
    rows = lambda n, start: [np.arange(start, start + n, dtype=np.float32).reshape(n, 1)] * 3 + [np.zeros(n)] * 2  # noqa: E731
    buffer.extend(*rows(3, 0))
    assert buffer.size() == 3 and buffer.pos == 3
    buffer.extend(*rows(4, 3))  # wraps: slots 3, 4, 0, 1
    assert buffer.full and buffer.pos == 2
    assert sorted(buffer.observations[:, 0, 0].tolist()) == [2, 3, 4, 5, 6]
    buffer.extend(*rows(12, 100))  # larger than the buffer: newest five survive
    assert sorted(buffer.observations[:, 0, 0].tolist()) == [107, 108, 109, 110, 111]
    bad = rows(2, 0)
    bad[3] = np.array([0.0, np.nan])
    try:
        buffer.extend(*bad)
    except ValueError:
        pass
    else:
        raise AssertionError("NaN accepted")
    assert np.isfinite(buffer.rewards).all()
