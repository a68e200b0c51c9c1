"""An explicit model of the ensemble's error: a σ² for eqs. (17-18) that ranks transitions (ours).

Eq. (16)'s disagreement is the part of the error that the members do *not* share. On held-out real
transitions most of the error is shared: the other members' error ranks one member's at 0.6-0.99,
while the disagreement ranks it at −0.3 to 0.5 (``benchmarks/uncertainty_calibration.py``). The error
model learns the shared part directly: a small MLP regresses the log squared error the ensemble
makes on transitions it never trained on.

Where the targets come from: bootstraps are persistent Poisson(1) counts
(:mod:`~sb3_uambrl.models.ensemble_training`), so a row of D_E is left out (count 0) by about 37% of
the members. Those members predict it as they would an unseen transition; the mean of their own
squared errors (in the units of :meth:`prediction_error`, the units of σ²) is the row's target.
D_E's holdout rows are not fitted (unless D_E holds no other row yet): they calibrate the magnitude (:mod:`sb3_uambrl.uambrl.calibration`),
so only the error model's ranking matters.

Features: the observation (uint8 parts divided by 255, images average-pooled to ``pooled_size`` squared,
every other part flattened), the action, and log σ² of eq. (16); standardised on each refit's rows.

With ``horizon`` K > 1 (ours, not the paper's) the network has K outputs, the log squared error of
step k = 1..K of an open-loop rollout from the state along real actions: the out-of-bag members' mean
is rolled along the run of D_E that starts at the row (:func:`~sb3_uambrl.uambrl.multistep_error.out_of_bag_run_targets`; a step the
episode did not reach has no target). Eq. (18)'s horizon is then read from those K predictions
(:class:`~sb3_uambrl.uambrl.horizon.Truncation`): the one-step σ² ranks the k-step error poorly
(Spearman −0.05 to 0.61 on Pendulum, docs/research/uncertainty_calibration.md, "An explicit error model"). Only the start state is out of
the members' bootstraps; the later real rows of a run may be in them (a slightly optimistic target,
which the per-step holdout calibration corrects in magnitude).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from torch import nn

from sb3_uambrl.models.ensemble_training import TransitionData
from sb3_uambrl.models.normalizer import Normalizer
from sb3_uambrl.models.observation_codec import ObservationCodec
from sb3_uambrl.models.uncertainty import bounded_log_variance

#: floor inside the logs of the targets and of the disagreement feature
LOG_FLOOR = 1e-10
#: floor on each feature's std (features: pixels in [0, 1], actions in [-1, 1], log σ², the vector parts)
FEATURE_MIN_STD = 1e-2
#: ``uncertainty_kwargs['error_model']`` of :class:`~sb3_uambrl.UAMBRLSAC`: the network, and how each refit trains it
ERROR_MODEL_DEFAULTS: dict[str, Any] = {
    "hidden_sizes": (64, 64),
    "pooled_size": 16,
    "gradient_steps": 500,
    "batch_size": 256,
    "learning_rate": 1e-3,
    "max_rows": 2048,
    "horizon": 1,
}


def error_model_settings(kwargs: dict[str, Any] | None) -> dict[str, Any]:
    """:data:`ERROR_MODEL_DEFAULTS` updated by ``kwargs``; a ``ValueError`` for an unknown key or a bad value."""
    kwargs = dict(kwargs or {})
    unknown = sorted(set(kwargs) - set(ERROR_MODEL_DEFAULTS))
    if unknown:
        raise ValueError(f"unknown uncertainty_kwargs['error_model'] keys {unknown}; known: {sorted(ERROR_MODEL_DEFAULTS)}")
    settings = {**ERROR_MODEL_DEFAULTS, **kwargs}
    for name in ("gradient_steps", "batch_size", "max_rows", "horizon"):
        value = settings[name]
        if not (isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= 1):
            raise ValueError(f"uncertainty_kwargs['error_model'][{name!r}] must be an int >= 1, got {value!r}")
    rate = settings["learning_rate"]
    if not (isinstance(rate, (int, float)) and np.isfinite(rate) and rate > 0):
        raise ValueError(f"uncertainty_kwargs['error_model']['learning_rate'] must be a number > 0, got {rate!r}")
    settings["hidden_sizes"] = tuple(settings["hidden_sizes"])
    return settings


def members_prediction(prediction: Any, members: list[int]) -> Any:
    """The part of an ``EnsemblePrediction`` made by ``members`` (every per-member field indexed along its first axis)."""
    return prediction._replace(
        **{name: value[members] for name, value in prediction._asdict().items() if isinstance(value, th.Tensor)}
    )


def member_errors(ensemble, prediction: Any, data: TransitionData) -> th.Tensor:
    """Each member's own squared error per row, ``(B, N)``, in the units of the ensemble's
    ``prediction_error`` (the units of σ²)."""
    return th.stack(
        [
            ensemble.prediction_error(
                members_prediction(prediction, [m]),
                data.observations,
                data.next_observations,
                data.rewards,
                terminals=data.terminals,
            )
            for m in range(prediction.normalized.shape[0])
        ],
        dim=1,
    )


def _is_image(space: spaces.Space) -> bool:
    return isinstance(space, spaces.Box) and len(space.shape) == 3


class ErrorModel(nn.Module):
    """Predicts the log squared error per transition: the mean of the out-of-bag members' own errors,
    which the holdout calibration turns into the ensemble mean's error (module docstring).

    :param observation_space: the env's observation space (a Box, a discrete space, or a Dict of them; 3-d Boxes are images)
    :param action_dim: size of the (flat) action
    :param hidden_sizes: widths of the MLP's hidden layers
    :param pooled_size: images are average-pooled to ``pooled_size x pooled_size`` per channel
    :param horizon: outputs, the log error of open-loop steps 1..horizon (module docstring)
    :param ignored_keys: Dict keys it does not read (the ensemble's ``carried_keys``: a virtual state holds its
        rollout's start value there, which no real state at that pose has)
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_dim: int,
        hidden_sizes: tuple[int, ...] = (64, 64),
        pooled_size: int = 16,
        horizon: int = 1,
        ignored_keys: tuple[str, ...] = (),
    ) -> None:
        super().__init__()
        parts: dict[Any, Any] = (
            dict(observation_space.spaces) if isinstance(observation_space, spaces.Dict) else {None: observation_space}
        )
        parts = {key: space for key, space in parts.items() if key not in ignored_keys}
        # non-image keys as the ensembles read them (discrete ones one-hot); a key it cannot read raises there
        self.codecs = {
            key: ObservationCodec(observation_space, None if key is None else [key])
            for key, space in parts.items()
            if not _is_image(space)
        }
        if not (isinstance(pooled_size, int) and pooled_size >= 1):
            raise ValueError(f"pooled_size must be an int >= 1, got {pooled_size!r}")
        if not (len(hidden_sizes) >= 1 and all(isinstance(h, int) and h >= 1 for h in hidden_sizes)):
            raise ValueError(f"hidden_sizes must be ints >= 1, got {hidden_sizes!r}")
        if not (isinstance(horizon, int) and horizon >= 1):
            raise ValueError(f"horizon must be an int >= 1, got {horizon!r}")
        self.horizon = horizon
        self.keys = list(parts)
        self.pooled_size = pooled_size
        self.image_keys = {key for key, space in parts.items() if _is_image(space)}
        # scaled by the space, not the tensor: the image model's decode gives float frames valued 0..255
        self.uint8_keys = {key for key, space in parts.items() if space.dtype == np.uint8}
        sizes = [
            space.shape[0] * min(pooled_size, space.shape[1]) * min(pooled_size, space.shape[2])
            if key in self.image_keys
            else self.codecs[key].dim
            for key, space in parts.items()
        ]
        feature_dim = sum(sizes) + action_dim + 1  # + log sigma^2 of eq. (16)
        # a column constant on the fitted rows (a static pooled patch) must not turn a rollout's
        # one-grey-level change into hundreds of stds: its std is floored at 0.01
        self.normalizer = Normalizer(feature_dim, min_std=FEATURE_MIN_STD)
        layers: list[nn.Module] = []
        for width_in, width_out in zip([feature_dim, *hidden_sizes], hidden_sizes):
            layers += [nn.Linear(width_in, width_out), nn.SiLU()]
        self.network = nn.Sequential(*layers, nn.Linear(hidden_sizes[-1], horizon))

    def features(self, observations: Any, actions: th.Tensor, disagreement: th.Tensor) -> th.Tensor:
        """``(B, feature_dim)``: pooled images, flattened vectors, the action and log σ² (eq. 16)."""
        columns = []
        for key in self.keys:
            if key not in self.image_keys:
                value = self.codecs[key].encode(observations)
                columns.append(value / 255.0 if key in self.uint8_keys else value)
                continue
            value = observations if key is None else observations[key]
            value = value.float() / 255.0 if key in self.uint8_keys else value.float()
            size = (min(self.pooled_size, value.shape[-2]), min(self.pooled_size, value.shape[-1]))
            columns.append(F.adaptive_avg_pool2d(value, size).reshape(len(value), -1))
        columns += [actions.reshape(len(actions), -1).float(), th.log(disagreement.float().clamp_min(LOG_FLOOR)).unsqueeze(-1)]
        return th.cat(columns, dim=-1)

    def forward(self, features: th.Tensor) -> th.Tensor:
        """Predicted log squared error ``(B, horizon)`` (steps 1..horizon) from :meth:`features`, softly bounded
        to [-20, 4] (σ² up to e⁴ ≈ 55 data variances: far past eq. (18)'s k* = 0, and ``exp`` cannot overflow)."""
        return bounded_log_variance(self.network(self.normalizer.normalize(features)))

    def sigma2(self, observations: Any, actions: th.Tensor, disagreement: th.Tensor) -> th.Tensor:
        """The predicted one-step squared error ``(B,)`` (uncalibrated)."""
        return self.step_sigma2(observations, actions, disagreement)[:, 0]

    def step_sigma2(self, observations: Any, actions: th.Tensor, disagreement: th.Tensor) -> th.Tensor:
        """The predicted squared error of open-loop steps 1..horizon ``(B, horizon)`` (uncalibrated)."""
        return self(self.features(observations, actions, disagreement)).exp()

    def fit(
        self,
        optimizer: th.optim.Optimizer,
        features: th.Tensor,
        log_errors: th.Tensor,
        gradient_steps: int,
        batch_size: int,
        rng: np.random.Generator,
    ) -> float:
        """Refit the normaliser on ``features`` and take ``gradient_steps`` Adam steps of MSE on ``log_errors``
        (``(B,)`` or ``(B, horizon)``; a NaN is a step without a target and is left out), warm-started: the
        network keeps what earlier refits learned.

        :return: the mean training loss of the last 10% of the steps
        """
        self.normalizer.fit(features)
        log_errors = log_errors.reshape(len(log_errors), -1)
        known = th.isfinite(log_errors)
        log_errors = th.where(known, log_errors, 0.0)
        losses = []
        for _ in range(gradient_steps):
            rows = th.as_tensor(rng.integers(0, len(features), size=min(batch_size, len(features))), device=features.device)
            squared = (self(features[rows]) - log_errors[rows]) ** 2
            loss = squared[known[rows]].mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            losses.append(float(loss.detach()))
        tail = losses[-max(1, len(losses) // 10) :]
        return float(np.mean(tail)) if tail else float("nan")


@th.no_grad()
def out_of_bag_targets(
    ensemble, error_model: ErrorModel, data: TransitionData, counts: np.ndarray, member_variance: float, chunk_size: int = 256
) -> tuple[th.Tensor, th.Tensor]:
    """Features and log targets of the rows of ``data`` that some member left out of its bootstrap.

    :param data: training rows of D_E (no holdout row: those calibrate)
    :param counts: ``(len(data), N)`` their bootstrap counts
    :param member_variance: the members' fixed variance of eq. (16) (the disagreement feature)
    :return: ``(features, log errors)``, one row per row with a count-0 member (and finite values)
    """
    left_out = np.flatnonzero((counts == 0).any(axis=1))
    features, targets = [], []
    for start in range(0, len(left_out), chunk_size):
        rows = th.as_tensor(left_out[start : start + chunk_size], device=data.rewards.device)
        batch = data.select(rows)
        prediction = ensemble(batch.observations, batch.actions)
        out_of_bag = th.as_tensor(counts[left_out[start : start + chunk_size]] == 0, device=rows.device)
        own = th.where(out_of_bag, member_errors(ensemble, prediction, batch), 0.0)  # an in-bag member's inf stays out
        error = own.sum(dim=1) / out_of_bag.sum(dim=1)
        row_features = error_model.features(batch.observations, batch.actions, ensemble.uncertainty(prediction, member_variance))
        finite = th.isfinite(error) & th.isfinite(row_features).all(dim=1)  # a diverged member's row teaches nothing
        features.append(row_features[finite])
        targets.append(th.log(error[finite].clamp_min(LOG_FLOOR)))
    if not features:
        return data.rewards.new_zeros((0, error_model.normalizer.mean.shape[0])), data.rewards.new_zeros(0)
    return th.cat(features), th.cat(targets)
