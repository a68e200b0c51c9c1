"""Training the ensemble on the real buffer D_E (Table I line 3, eq. 4).

Bootstraps are *persistent*: every slot of D_E carries a Poisson(1) count per member, drawn once
(online bagging). Member ``n`` samples its mini-batches from the slots in proportion to its counts,
so each member keeps its own resample of the data across refits; re-drawing bootstraps at every
refit would let every member see every transition over time and make the members identical.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Protocol

import numpy as np
import torch as th


def select_rows(field, index):
    """``field[index]`` for a tensor or array, or for every entry of a Dict observation."""
    if isinstance(field, dict):
        return {key: value[index] for key, value in field.items()}
    return field[index]


class TransitionData(NamedTuple):
    """Flat real transitions, one row per transition (already on the model's device)."""

    observations: th.Tensor
    actions: th.Tensor
    next_observations: th.Tensor
    rewards: th.Tensor
    terminals: th.Tensor

    def select(self, index: th.Tensor) -> TransitionData:
        """Rows by an index tensor of any shape (e.g. ``(N, B)`` for member-specific batches)."""
        return TransitionData(*(select_rows(field, index) for field in self))

    def __len__(self) -> int:
        return len(self.rewards)


class TrainableEnsemble(Protocol):
    ensemble_size: int

    def loss(self, *batch) -> tuple[th.Tensor, dict[str, th.Tensor]]: ...

    def variance_loss(self, *batch) -> th.Tensor: ...  # only where variance_rows == "out_of_bag"

    def parameters(self): ...


class FitReport(NamedTuple):
    """What one call of :func:`fit_ensemble` did, for the logger."""

    epochs: int
    gradient_steps: int
    train_parts: dict[str, float]
    holdout_loss: float


def draw_bootstrap_counts(rng: np.random.Generator, n_slots: int, ensemble_size: int) -> np.ndarray:
    """Poisson(1) resampling counts, ``(n_slots, ensemble_size)`` uint8: one bootstrap per member."""
    return np.minimum(rng.poisson(1.0, size=(n_slots, ensemble_size)), 255).astype(np.uint8)


def member_batch_indices(
    counts: np.ndarray, n_batches: int, batch_size: int, rng: np.random.Generator | None = None
) -> np.ndarray:
    """For each member, ``n_batches * batch_size`` rows drawn from its bootstrap.

    Drawing uniformly from the multiset in which row ``i`` appears ``counts[i, n]`` times.

    :param counts: ``(M, N)`` bootstrap counts of the candidate rows
    :param rng: where the draws come from (default: NumPy's global generator)
    :return: ``(n_batches, N, batch_size)`` row indices
    """
    randint = np.random.randint if rng is None else rng.integers
    n_rows, ensemble_size = counts.shape
    cumulative = counts.astype(np.int64).cumsum(axis=0)
    indices = np.empty((n_batches, ensemble_size, batch_size), dtype=np.int64)
    for member in range(ensemble_size):  # index bookkeeping only; the model itself is never looped
        total = int(cumulative[-1, member])
        if total == 0:  # a tiny data set where the counts select nothing: fall back to all rows
            indices[:, member] = randint(0, n_rows, size=(n_batches, batch_size))
        else:
            draws = randint(0, total, size=(n_batches, batch_size))
            indices[:, member] = np.searchsorted(cumulative[:, member], draws, side="right")
    return indices


@th.no_grad()
def evaluate_loss(model: TrainableEnsemble, data: TransitionData, chunk_size: int = 1024) -> float:
    """Mean eq. (4) loss of all members on the same rows (the holdout set). A model that learns its
    variances (``learn_variance``) reports its eq. (4) part as ``parts["eq4_loss"]``: early stopping
    reads that, so the means stop where they would without the variances."""
    total, count = 0.0, 0
    for start in range(0, len(data), chunk_size):
        rows = th.arange(start, min(start + chunk_size, len(data)), device=data.rewards.device)
        batch = data.select(rows.unsqueeze(0).expand(model.ensemble_size, -1))
        loss, parts = model.loss(*batch)
        loss = parts.get("eq4_loss", loss)
        total += float(loss.mean()) * len(rows)
        count += len(rows)
    return total / max(count, 1)


def fit_ensemble(
    model: TrainableEnsemble,
    optimizer: th.optim.Optimizer,
    data: TransitionData,
    bootstrap_counts: np.ndarray,
    holdout_mask: np.ndarray,
    batch_size: int,
    epochs: int,
    patience: int,
    max_gradient_steps: int | None = None,
    out_of_bag_rng: np.random.Generator | None = None,
) -> FitReport:
    """Train every member on its own bootstrap of the training rows with eq. (4).

    One epoch is ``ceil(n_train / batch_size)`` batched gradient steps (all members at once).
    With a non-empty holdout set (measured on at most ``4 * batch_size`` of its rows, drawn anew at each
    call), training stops once the holdout loss has not improved for
    ``patience`` epochs; ``max_gradient_steps`` caps the whole call (image models on large buffers).

    :param bootstrap_counts: ``(len(data), N)`` persistent counts of each row (see module doc)
    :param holdout_mask: ``(len(data),)`` True for rows never trained on
    :param out_of_bag_rng: where a model with ``variance_rows == "out_of_bag"`` draws the rows that fit
        its variances: each member's own out-of-bag training rows (bootstrap count 0), as many per step
        as its mean trains on. A generator of their own, so the mean batches are those without them
        (default: ``np.random.default_rng(0)``). A member with no out-of-bag row fits no variance
    """
    device = data.rewards.device
    train_rows = np.flatnonzero(~holdout_mask)
    holdout_rows = np.flatnonzero(holdout_mask)
    if len(train_rows) == 0:  # too little data for a split: train on everything
        train_rows, holdout_rows = np.arange(len(data)), np.array([], dtype=np.int64)
    # the holdout loss is a stopping signal: a few batches' worth of rows measure it well enough
    holdout_rows = np.random.permutation(holdout_rows)[: 4 * batch_size]
    holdout = data.select(th.as_tensor(holdout_rows, device=device)) if len(holdout_rows) else None
    steps_per_epoch = max(1, math.ceil(len(train_rows) / batch_size))
    if max_gradient_steps is not None:
        steps_per_epoch = min(steps_per_epoch, max_gradient_steps)
        epochs = min(epochs, max(1, max_gradient_steps // steps_per_epoch))

    out_of_bag = getattr(model, "variance_rows", None) == "out_of_bag"
    if out_of_bag:
        out_of_bag_rng = np.random.default_rng(0) if out_of_bag_rng is None else out_of_bag_rng
        out_of_bag_counts = (bootstrap_counts[train_rows] == 0).astype(np.uint8)
        # a member whose bootstrap left no row out (tiny data) fits no variance: the fallback rows are in-bag
        has_out_of_bag = th.as_tensor(out_of_bag_counts.any(axis=0), dtype=th.float32, device=device)

    best_holdout, epochs_without_improvement = math.inf, 0
    holdout_loss = math.nan
    parts_sum: dict[str, float] = {}
    epoch = 0
    for epoch in range(1, epochs + 1):  # noqa: B007 (the count is reported after the loop)
        local = member_batch_indices(bootstrap_counts[train_rows], steps_per_epoch, batch_size)
        batches = th.as_tensor(train_rows[local], device=device)
        if out_of_bag:
            variance_batches = th.as_tensor(
                train_rows[member_batch_indices(out_of_bag_counts, steps_per_epoch, batch_size, out_of_bag_rng)], device=device
            )
        parts_sum = {}
        for step in range(steps_per_epoch):
            loss, parts = model.loss(*data.select(batches[step]))
            if out_of_bag:  # the variances learn the error on rows the member's mean never saw
                parts["variance_nll"] = model.variance_loss(*data.select(variance_batches[step])) * has_out_of_bag
                loss = loss + parts["variance_nll"]
            optimizer.zero_grad()
            loss.sum().backward()  # members are independent: the sum trains each on its own loss
            optimizer.step()
            for name, value in parts.items():
                parts_sum[name] = parts_sum.get(name, 0.0) + float(value.detach().mean())
        if holdout is None:
            continue
        holdout_loss = evaluate_loss(model, holdout)
        if holdout_loss < best_holdout * (1 - 1e-3):
            best_holdout, epochs_without_improvement = holdout_loss, 0
        else:
            epochs_without_improvement += 1
            if epochs_without_improvement >= patience:
                break
    train_parts = {name: value / steps_per_epoch for name, value in parts_sum.items()}
    return FitReport(epoch, epoch * steps_per_epoch, train_parts, holdout_loss)
