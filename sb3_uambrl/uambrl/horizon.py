"""The rollout horizon (Sec. IV-C, eqs. 16-18, and our options): how long a rollout runs.

* σ² (eq. 16) is the ensemble's disagreement on standardised outputs, the mixture variance each model
  computes (:mod:`sb3_uambrl.models.uncertainty`, eqs. 15-16), or with ``uncertainty="error_model"`` the error
  model's prediction; :func:`uncalibrated_sigma2`.
  It is measured on standardised outputs: each predicted state change and the reward divided by its std in
  D_E, then averaged over outputs.
* Raw disagreement is not error (untrained members agree while all being wrong), so by default
  (``uncertainty="calibrated"``) σ² is multiplied by the calibration factor of the last refit, holdout error /
  holdout σ² (:mod:`sb3_uambrl.uambrl.calibration`). Its mean is then the model's squared error in data-std
  units: k* is 0 for a model no better than the data's mean and reaches ``k_base`` as the error vanishes, with
  the same ``k_base`` and ``omega`` on every task. ``uncertainty="disagreement"`` keeps the factor at 1 (the
  paper's raw eq. 16). A global factor cannot change which transitions look uncertain, and the disagreement
  ranks the error poorly (most of the error is shared by the members); ``uncertainty="error_model"`` predicts
  the error itself with a small MLP fitted to out-of-bag errors (:mod:`sb3_uambrl.models.error_model`),
  calibrated the same way.
* Eq. (18) turns σ² at a rollout's start state into its horizon k* (:func:`adaptive_horizon`); a fixed
  ``rollout_horizon`` replaces it (Fig. 10's ablation); a k-step error model counts the leading steps whose
  predicted error stays within the threshold (:func:`step_error_horizon`, ours).
* A running rollout stops before the first step whose σ² exceeds the threshold (the conclusion's "truncates
  the prediction when encountering high uncertainty"); by default the σ² above which eq. (18) starts no
  rollout (:func:`default_threshold`).

:class:`Truncation` holds the rule for the rollouts (:mod:`sb3_uambrl.uambrl.rollouts`) and the k-step
measurements (:mod:`sb3_uambrl.uambrl.multistep_error`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th

if TYPE_CHECKING:
    from sb3_uambrl.models.error_model import ErrorModel


def default_threshold(rollout_horizon: str | int, k_base: float, omega: float) -> float:
    """The per-step threshold when none is given: eq. (18) rounds k* to 0 above (k_base - 0.5) / omega, so a
    running rollout stops where a new one would not start; a fixed horizon (or omega = 0) cuts nothing."""
    adaptive = rollout_horizon == "adaptive" and omega > 0
    return max(k_base - 0.5, 0.0) / omega if adaptive else math.inf


def uncalibrated_sigma2(
    ensemble, prediction, observations, actions: th.Tensor, member_variance: float, error_model: ErrorModel | None = None
) -> th.Tensor:
    """σ² per row before the calibration factor: eq. (16), or the error model's prediction (which reads it).

    :param prediction: ``ensemble(observations, actions)``
    :param member_variance: the members' fixed variance (the aleatoric term of eq. 16; a model with
        learned variances uses its own)
    :param error_model: an :class:`~sb3_uambrl.models.error_model.ErrorModel` (``uncertainty="error_model"``)
    """
    disagreement = ensemble.uncertainty(prediction, member_variance)
    if error_model is None:
        return disagreement
    return error_model.sigma2(observations, actions, disagreement)


def adaptive_horizon(sigma2: np.ndarray | th.Tensor, k_base: float, omega: float, k_max: int) -> np.ndarray:
    """Eq. (18): k* = -omega * sigma^2 + k_base, rounded half up and clipped to [0, k_max]."""
    sigma2 = sigma2.detach().cpu().numpy() if isinstance(sigma2, th.Tensor) else np.asarray(sigma2)
    k_star = np.floor(-omega * sigma2.astype(np.float64) + k_base + 0.5)
    return np.clip(np.nan_to_num(k_star, nan=0.0), 0, k_max).astype(np.int64)  # NaN uncertainty: no rollout


def step_error_horizon(step_sigma2: np.ndarray | th.Tensor, threshold: float, k_cap: int) -> np.ndarray:
    """k* from a k-step error model (ours): the number of leading open-loop steps whose calibrated
    predicted error stays within ``threshold`` (eq. 18's per-step budget), at most ``k_cap``; a NaN
    prediction ends the count."""
    step_sigma2 = step_sigma2.detach().cpu().numpy() if isinstance(step_sigma2, th.Tensor) else np.asarray(step_sigma2)
    within = np.nan_to_num(step_sigma2[:, :k_cap].astype(np.float64), nan=np.inf) <= threshold
    return np.cumprod(within, axis=1).sum(axis=1).astype(np.int64)


@dataclass(frozen=True)
class Truncation:
    """How long rollouts run.

    :param horizon: ``"adaptive"`` for eq. (18), or a fixed number of steps (Fig. 10's ablation)
    :param k_base: eq. (18) baseline horizon
    :param omega: eq. (18) slope
    :param k_max: eq. (18) upper clip (and the step cap of adaptive rollouts)
    :param threshold: a rollout stops before the first step whose sigma^2 exceeds this
    :param scale: calibration factor applied to the ensemble's sigma^2 before eq. (18) and the
        threshold (1: the paper's raw disagreement; see :mod:`sb3_uambrl.uambrl.calibration`)
    :param error_model: an :class:`~sb3_uambrl.models.error_model.ErrorModel` whose predicted error
        replaces eq. (16)'s disagreement (``uncertainty="error_model"``), or ``None``
    :param step_scales: with an error model of ``horizon`` K > 1, the calibration factor of each of its
        K open-loop steps; the adaptive horizon is then the number of leading steps whose calibrated
        predicted error stays within ``threshold``, at most min(K, ``k_max``, round(``k_base``)), in place
        of eq. (18)'s linear rule (ours; :func:`~sb3_uambrl.uambrl.horizon.step_error_horizon`)
    """

    horizon: str | int
    k_base: float
    omega: float
    k_max: int
    threshold: float
    scale: float = 1.0
    error_model: ErrorModel | None = None
    step_scales: tuple[float, ...] | None = None

    def sigma2(self, model, prediction, noise_std: float, observations: Any, actions: th.Tensor) -> th.Tensor:
        """The sigma^2 the rule acts on: eq. (16) with the members' fixed variance (their learned ones
        where the model has them, ``learn_variance``), or the error model's prediction, times ``scale``."""
        return self.scale * uncalibrated_sigma2(model, prediction, observations, actions, noise_std**2, self.error_model)

    @property
    def reads_sigma2(self) -> bool:
        """Whether rollouts' lengths depend on sigma^2 (eq. 18, or a finite per-step threshold)."""
        return self.horizon == "adaptive" or math.isfinite(self.threshold)

    @property
    def max_steps(self) -> int:
        return self.k_max if self.horizon == "adaptive" else int(self.horizon)

    @property
    def reads_step_errors(self) -> bool:
        """Whether the adaptive horizon comes from a k-step error model's predictions (``step_scales``)."""
        return self.horizon == "adaptive" and self.error_model is not None and self.error_model.horizon > 1

    def _calibrated_steps(self, step_sigma2: th.Tensor) -> th.Tensor:
        assert self.error_model is not None  # its callers read the k-step error model's steps
        scales = self.step_scales or (self.scale,) * self.error_model.horizon
        return th.as_tensor(scales, device=step_sigma2.device) * step_sigma2

    def step_sigma2(self, model, prediction, noise_std: float, observations: Any, actions: th.Tensor) -> th.Tensor:
        """``(B, K)``: the k-step error model's predicted error of open-loop steps 1..K, each times its factor."""
        disagreement = model.uncertainty(prediction, noise_std**2)
        assert self.error_model is not None  # a rule with a k-step error model (reads_step_errors)
        return self._calibrated_steps(self.error_model.step_sigma2(observations, actions, disagreement))

    def start_horizons(self, sigma2: th.Tensor, step_sigma2: th.Tensor | None = None) -> np.ndarray:
        """k* per start state: eq. (18) from ``sigma2``, from ``step_sigma2`` where the rule reads step
        errors (:attr:`reads_step_errors`), or the fixed horizon."""
        if self.horizon == "adaptive":
            if step_sigma2 is not None:
                k_cap = min(step_sigma2.shape[1], self.k_max, int(np.floor(self.k_base + 0.5)))
                return step_error_horizon(step_sigma2, self.threshold, k_cap)
            return adaptive_horizon(sigma2, self.k_base, self.omega, self.k_max)
        return np.full(len(sigma2), int(self.horizon), dtype=np.int64)

    def at_start(
        self, model, prediction, noise_std: float, observations: Any, actions: th.Tensor
    ) -> tuple[th.Tensor, np.ndarray]:
        """sigma^2 (:meth:`sigma2`) and k* at start states, the error model evaluated once."""
        if not self.reads_step_errors:
            sigma2 = self.sigma2(model, prediction, noise_std, observations, actions)
            return sigma2, self.start_horizons(sigma2)
        assert self.error_model is not None  # reads_step_errors
        steps = self.error_model.step_sigma2(observations, actions, model.uncertainty(prediction, noise_std**2))
        sigma2 = self.scale * steps[:, 0]  # what sigma2() gives: the first output
        return sigma2, self.start_horizons(sigma2, self._calibrated_steps(steps))
