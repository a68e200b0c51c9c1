"""Calibrated uncertainty for eqs. (17-18): the members' disagreement scaled to the model's error.

Eq. (16)'s disagreement is not error: members that start from small random output weights agree
while all being wrong (an untrained Pendulum-v1 model: docs/research/uncertainty_calibration.md), so raw
disagreement gives the worst model the longest rollouts. After every refit the factor

    c = mean squared error of the ensemble mean / mean disagreement σ²,

both measured on the held-out real transitions of D_E (never trained on), rescales σ² so that
its mean matches the error the model actually makes there. Eq. (18) then reads the horizon off a
quantity in units of squared error: k* is 0 for a model that predicts no better than the data's
mean (error ≈ 1) and reaches k_base as the error vanishes. The ranking of transitions is the
disagreement's own (a global factor does not change it).

With ``uncertainty="error_model"`` the same factor scales the error model's predicted error
(:mod:`sb3_uambrl.models.error_model`), which ranks transitions by their error rather than by
disagreement; the factor then only corrects its magnitude.

Only *continuing* holdout transitions count (all of them if there is no other): a rollout goes on
only through continuing steps, and on eq. (27)'s driving reward the few crash rows, whose reward
is a different head's (:class:`~sb3_uambrl.models.ImageEnsembleModel`), set most of an all-rows
factor and over-stated the continuing rows' error (docs/research/uncertainty_calibration.md).
"""

from __future__ import annotations

from typing import NamedTuple

import torch as th

from sb3_uambrl.models.ensemble_training import TransitionData
from sb3_uambrl.models.error_model import ErrorModel
from sb3_uambrl.uambrl.horizon import uncalibrated_sigma2

MAX_FACTOR = 1e6


class Calibration(NamedTuple):
    """Holdout error, disagreement and their ratio (the factor applied to σ²)."""

    factor: float
    error: float
    disagreement: float


@th.no_grad()
def sigma2_and_error(
    ensemble, data: TransitionData, member_variance: float, chunk_size: int = 256, error_model: ErrorModel | None = None
) -> tuple[th.Tensor, th.Tensor]:
    """Per row of ``data``: uncalibrated σ² (eq. 16, or the error model's) and the squared error of the
    ensemble mean (eq. 15), in the same units.

    :param ensemble: an ensemble model (``forward``, ``uncertainty``, ``prediction_error``)
    :param data: real transitions
    :param member_variance: the members' fixed variance (the aleatoric term of eq. 16; a model with
        learned variances uses its own)
    :param chunk_size: rows per forward pass
    :param error_model: σ² from this error model instead of eq. (16) (:func:`uncalibrated_sigma2`)
    :return: ``(sigma2, error)``, each ``(len(data),)``
    """
    sigma2, error = [], []
    for start in range(0, len(data), chunk_size):
        rows = th.arange(start, min(start + chunk_size, len(data)), device=data.rewards.device)
        batch = data.select(rows)
        prediction = ensemble(batch.observations, batch.actions)
        sigma2.append(uncalibrated_sigma2(ensemble, prediction, batch.observations, batch.actions, member_variance, error_model))
        error.append(ensemble.prediction_error(prediction, batch.observations, batch.next_observations, batch.rewards))
    if not sigma2:
        return data.rewards.new_zeros(0), data.rewards.new_zeros(0)
    return th.cat(sigma2), th.cat(error)


def calibrate(
    ensemble, data: TransitionData, member_variance: float, chunk_size: int = 256, error_model: ErrorModel | None = None
) -> Calibration:
    """Mean prediction error and mean σ² (eq. 16, or the error model's) of ``ensemble`` on ``data``, and their
    ratio, over the rows where both are finite (none: the largest factor, so no rollout starts).

    :param ensemble: an ensemble model (``forward``, ``uncertainty``, ``prediction_error``)
    :param data: held-out real transitions (the terminal ones are left out, module docstring)
    :param member_variance: the members' fixed variance (the aleatoric term of eq. 16; a model with
        learned variances uses its own)
    :param chunk_size: rows per forward pass
    :param error_model: calibrate the error model's σ² instead of eq. (16)'s
    """
    continuing = th.nonzero(data.terminals.reshape(-1) < 0.5).squeeze(1)
    if 0 < len(continuing) < len(data):
        data = data.select(continuing)
    sigma2, errors = sigma2_and_error(ensemble, data, member_variance, chunk_size, error_model)
    finite = th.isfinite(sigma2) & th.isfinite(errors)  # a diverged row must not poison the factor
    if len(errors) and not bool(finite.any()):  # nothing finite to calibrate on: no rollout (k* = 0)
        return Calibration(MAX_FACTOR, float("nan"), float("nan"))
    n = int(finite.sum())
    error, disagreement = float(errors[finite].sum()) / max(n, 1), float(sigma2[finite].sum()) / max(n, 1)
    return Calibration(calibration_factor(error, disagreement), error, disagreement)


def calibration_factor(error: float, sigma2: float) -> float:
    """Mean error / mean σ², at most :data:`MAX_FACTOR` (σ² = 0: the largest factor if there is an error)."""
    return min(error / sigma2, MAX_FACTOR) if sigma2 > 0 else (MAX_FACTOR if error > 0 else 1.0)
