"""The batched ensemble (eq. 5), its bootstraps and its training (eq. 4)."""

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_uambrl.models import BatchedMLP, TransitionData, VectorEnsembleModel, fit_ensemble
from sb3_uambrl.models.batched_mlp import ROWS_PER_CHUNK
from sb3_uambrl.models.ensemble_training import draw_bootstrap_counts, member_batch_indices


def test_batched_ensemble_equals_loop_over_members():
    network = BatchedMLP(5, 6, 4, hidden_sizes=(32, 16), seed=3)
    x = th.randn(5, 11, 6)
    batched = network(x)
    looped = th.stack([network.member(n)(x[n]) for n in range(5)])
    assert th.allclose(batched, looped, atol=1e-6)
    shared = network(x[0])  # one batch fed to every member
    assert th.allclose(shared, th.stack([network.member(n)(x[0]) for n in range(5)]), atol=1e-6)


def test_a_gradient_free_forward_in_row_chunks_gives_one_pass_numbers(monkeypatch):
    """Rollouts and holdout errors run the rows in chunks (``ROWS_PER_CHUNK``): one pass's numbers, to float rounding."""
    network = BatchedMLP(5, 14, 24, hidden_sizes=(200, 200), seed=0)
    rows = 2 * ROWS_PER_CHUNK + 1  # two whole chunks and a one-row remainder
    passes = []
    layers = network._layers
    monkeypatch.setattr(network, "_layers", lambda x: (passes.append(x.shape[1]), layers(x))[1])
    for x in (th.randn(rows, 14), th.randn(5, rows, 14)):  # one batch for every member, and one per member
        passes.clear()
        whole = network(x).detach()  # with gradients: one pass
        with th.no_grad():
            chunked = network(x)
        assert passes == [rows, ROWS_PER_CHUNK, ROWS_PER_CHUNK, 1]
        assert th.allclose(chunked, whole, rtol=1e-5, atol=1e-6)


def test_members_start_different_and_are_reproducible():
    a, b = BatchedMLP(5, 3, 2, seed=1), BatchedMLP(5, 3, 2, seed=1)
    weight = a.layers[0].weight
    for n in range(1, 5):
        assert not th.allclose(weight[0], weight[n])
    assert all(th.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))


def test_bootstraps_give_members_different_data():
    np.random.seed(0)
    counts = draw_bootstrap_counts(np.random.default_rng(0), 1000, 5)
    # Poisson(1) resampling leaves ~37% of rows out of each member, and different rows for each
    left_out = (counts == 0).mean(axis=0)
    assert np.all((left_out > 0.3) & (left_out < 0.45))
    assert all(not np.array_equal(counts[:, 0], counts[:, n]) for n in range(1, 5))
    indices = member_batch_indices(counts, n_batches=200, batch_size=64)
    for n in range(5):
        drawn = np.unique(indices[:, n])
        assert np.all(counts[drawn, n] > 0)  # a member only ever sees its own bootstrap
    assert not np.array_equal(indices[:, 0], indices[:, 1])


def _synthetic_data(n=2000, seed=0):
    generator = th.Generator().manual_seed(seed)
    obs = th.rand(n, 3, generator=generator) * 2 - 1
    actions = th.rand(n, 1, generator=generator) * 2 - 1
    next_obs = obs + 0.1 * th.cat([th.sin(3 * obs[:, :1]) + actions, obs[:, 1:2] * actions, obs[:, 2:] ** 2], dim=1)
    rewards = -(obs**2).sum(dim=1) - 0.1 * actions[:, 0] ** 2
    terminals = (obs[:, 0] > 0.9).float()
    return TransitionData(obs, actions, next_obs, rewards, terminals)


def test_training_reduces_loss_and_members_stay_distinct():
    th.manual_seed(0)
    np.random.seed(0)
    box = spaces.Box(-1, 1, (3,))
    model = VectorEnsembleModel(box, spaces.Box(-1, 1, (1,)), ensemble_size=5, seed=0, hidden_sizes=(64, 64))
    data = _synthetic_data()
    model.fit_normalizers(data.observations, data.actions, data.next_observations, data.rewards)
    holdout = np.zeros(len(data), dtype=bool)
    holdout[:200] = True
    counts = draw_bootstrap_counts(np.random.default_rng(0), len(data), 5)
    optimizer = th.optim.Adam(model.parameters(), lr=1e-3)
    before = fit_ensemble(model, optimizer, data, counts, holdout, batch_size=128, epochs=1, patience=5)
    after = fit_ensemble(model, optimizer, data, counts, holdout, batch_size=128, epochs=20, patience=5)
    assert after.holdout_loss < 0.5 * before.holdout_loss
    assert after.train_parts["state_mse"] < before.train_parts["state_mse"]
    assert after.train_parts["reward_mse"] < before.train_parts["reward_mse"]
    assert after.train_parts["terminal_bce"] < before.train_parts["terminal_bce"]
    with th.no_grad():
        outputs = model(data.observations[:100], data.actions[:100]).normalized
    assert outputs.shape == (5, 100, 4)


def test_each_member_fits_its_own_bootstrap():
    """Members trained on their own bootstraps fit their in-bag rows better than the rows their
    bootstrap left out, and the left-out rows differ between members: the bootstraps keep them apart."""
    th.manual_seed(0)
    np.random.seed(0)
    box = spaces.Box(-1, 1, (3,))
    model = VectorEnsembleModel(box, spaces.Box(-1, 1, (1,)), ensemble_size=5, seed=0, hidden_sizes=(64, 64))
    data = _synthetic_data(n=150)
    model.fit_normalizers(data.observations, data.actions, data.next_observations, data.rewards)
    counts = draw_bootstrap_counts(np.random.default_rng(1), len(data), 5)
    optimizer = th.optim.Adam(model.parameters(), lr=3e-3)
    no_holdout = np.zeros(len(data), dtype=bool)
    fit_ensemble(model, optimizer, data, counts, no_holdout, batch_size=32, epochs=300, patience=5)
    with th.no_grad():
        prediction = model(data.observations, data.actions).normalized
        target = model.target_normalizer.normalize(model._targets(data.observations, data.next_observations, data.rewards))
        error = ((prediction - target) ** 2).mean(dim=-1).numpy()  # (members, rows)
    for n in range(5):
        in_bag, out_of_bag = counts[:, n] > 0, counts[:, n] == 0
        assert error[n, out_of_bag].mean() > 2.0 * error[n, in_bag].mean()


def test_decode_inverts_the_target_standardisation():
    box = spaces.Box(-1, 1, (3,))
    model = VectorEnsembleModel(box, spaces.Box(-1, 1, (1,)), ensemble_size=2, seed=0)
    data = _synthetic_data(200)
    model.fit_normalizers(data.observations, data.actions, data.next_observations, data.rewards)
    target = model.target_normalizer.normalize(model._targets(data.observations, data.next_observations, data.rewards))
    next_obs, rewards = model.decode(data.observations, target)
    assert th.allclose(next_obs, data.next_observations, atol=1e-5)
    assert th.allclose(rewards, data.rewards, atol=1e-5)
