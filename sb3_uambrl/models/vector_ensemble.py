"""Action-conditioned ensemble environment model for vector observations (Sec. III, eqs. 1-5).

Every member maps ``(s_t, a_t)`` to ``(s_{t+1}, r_t)`` (eq. 1) and, optionally, to the logit of
"s_{t+1} is terminal". Members predict the standardised state *change* ``s_{t+1} - s_t`` and the
standardised reward; the means of those targets are what eq. (4) regresses and what eq. (16)
compares across members.

With ``learn_variance`` each member also has a learned variance sigma_n^2 of its outputs (the paper
fixes it, Sec. III-B), fitted by its own network to the member's residuals. Members that share an
error (a bias all of them make, as on Pendulum's reward: docs/research/uncertainty_calibration.md, "Learned member variances") agree
with each other, so eq. (16)'s disagreement cannot see it; their residuals can.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple, cast

import numpy as np
import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from torch import nn

from sb3_uambrl.models.batched_mlp import BatchedMLP
from sb3_uambrl.models.normalizer import Normalizer
from sb3_uambrl.models.observation_codec import ObservationCodec
from sb3_uambrl.models.uncertainty import bounded_log_variance, checked_variance_rows, ensemble_uncertainty, variance_nll


class EnsemblePrediction(NamedTuple):
    """What all N members predict for one batch, in one call.

    :param normalized: member means of the standardised targets, ``(N, B, D)``; eqs. (15-16)
        are computed on these, so the uncertainty is scale-free
    :param terminal_logits: member logits of "next state is terminal", ``(N, B)``, or ``None``
    :param terminal_rewards: member predictions of the reward of a *terminal* transition, in reward
        units ``(N, B)``, used where a virtual step ends (``None``: the reward in ``normalized`` is used
        for every step; see :class:`~sb3_uambrl.models.ImageEnsembleModel`)
    :param log_variances: member log-variances of the standardised targets where they are learned
        (``learn_variance``): per output ``(N, B, D)`` for :class:`VectorEnsembleModel`, per output group
        ``(N, B, G)`` for :class:`~sb3_uambrl.models.ImageEnsembleModel`; else ``None`` (the fixed
        variance of eqs. 2-3)
    """

    normalized: th.Tensor
    terminal_logits: th.Tensor | None
    terminal_rewards: th.Tensor | None = None
    log_variances: th.Tensor | None = None


class VectorEnsembleModel(nn.Module):
    """N MLP members evaluated as one batched module (no Python loop over members).

    :param observation_space: a ``Box`` (flattened if not 1-D), a ``Discrete``, ``MultiDiscrete`` or ``MultiBinary``
        space, or a ``Dict`` of them (SB3's ``MultiInputPolicy`` on vectors): discrete values are read and
        predicted as one-hot categories (:mod:`~sb3_uambrl.models.observation_codec`)
    :param action_space: a ``Box`` action space; actions are the policy's [-1, 1] actions
    :param ensemble_size: number of members N (eq. 5; the paper uses 5)
    :param seed: member ``n`` is initialised from its own seed derived from this one (Sec. III-B)
    :param hidden_sizes: hidden widths of each member MLP
    :param learn_termination: add a termination head trained with binary cross-entropy on the
        real terminal flags (the paper does not describe termination inside rollouts); it predicts
        once D_E holds a terminal transition (before that, rollouts would only draw round-off ends)
    :param learn_variance: learn each member's variance sigma_n^2 of eq. (16) per input and output
        dimension (ours; the paper fixes it, Sec. III-B) with a second batched MLP of
        ``variance_hidden_sizes``, trained by the Gaussian negative log-likelihood of the member's
        *detached* residual. The means are then fitted by eq. (4) exactly as without it (the same
        weights, bit for bit), and :meth:`uncertainty` uses the learned variances in place of the
        fixed one. Rollouts still sample with the fixed ``uncertainty_kwargs["noise_std"]`` (eqs. 2-3)
    :param variance_hidden_sizes: hidden widths of the variance network (``learn_variance``)
    :param variance_rows: which residuals fit a member's variance (``learn_variance``; ours):
        ``"in_bag"``, those of its own training batches; ``"out_of_bag"``, those of rows its bootstrap
        left out (Poisson count 0), which its mean never trained on, so the variance learns the error
        on unseen inputs rather than the fit's in-sample error; :func:`~sb3_uambrl.models.fit_ensemble`
        draws them (a training loop of your own must call :meth:`variance_loss` on them)
    """

    terminals_seen: th.Tensor  # a buffer (register_buffer)

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        ensemble_size: int = 5,
        seed: int = 0,
        hidden_sizes: Sequence[int] = (200, 200, 200),
        learn_termination: bool = True,
        learn_variance: bool = False,
        variance_hidden_sizes: Sequence[int] = (64, 64),
        variance_rows: str = "in_bag",
    ) -> None:
        super().__init__()
        if not isinstance(action_space, spaces.Box):
            raise ValueError(f"VectorEnsembleModel needs a Box action space, got {action_space}")
        self.codec = ObservationCodec(observation_space)  # a ValueError naming any key it cannot read
        if not isinstance(learn_variance, bool):
            raise ValueError(f"learn_variance must be True or False, got {learn_variance!r}")
        variance_rows = checked_variance_rows(variance_rows)  # checked even where no variance is learned
        self.variance_rows = variance_rows if learn_variance else None
        self.ensemble_size = ensemble_size
        self.obs_dim = self.codec.dim
        self.action_dim = int(np.prod(action_space.shape))
        self.learn_termination = learn_termination
        self.target_dim = self.obs_dim + 1  # eq. (1): next state and reward
        self.input_normalizer = Normalizer(self.obs_dim + self.action_dim)
        self.target_normalizer = Normalizer(self.target_dim)
        self.register_buffer("terminals_seen", th.zeros((), dtype=th.bool))  # D_E held a terminal transition
        self.network = BatchedMLP(
            ensemble_size,
            self.obs_dim + self.action_dim,
            self.target_dim + int(learn_termination),
            hidden_sizes=hidden_sizes,
            seed=seed,
        )
        # its own seeds (BatchedLinear draws from private generators): the mean network is unchanged
        self.variance_network = (
            BatchedMLP(
                ensemble_size,
                self.obs_dim + self.action_dim,
                self.target_dim,
                hidden_sizes=variance_hidden_sizes,
                seed=seed + 500,
            )
            if learn_variance
            else None
        )

    def _inputs(self, obs, actions: th.Tensor) -> th.Tensor:
        return self.input_normalizer.normalize(th.cat([self.codec.encode(obs), actions.float()], dim=-1))

    def _targets(self, obs, next_obs, rewards: th.Tensor) -> th.Tensor:
        delta = self.codec.encode(next_obs) - self.codec.encode(obs)  # a category's change: the one-hot difference
        return th.cat([delta, rewards.float().reshape(*delta.shape[:-1], 1)], dim=-1)

    @th.no_grad()
    def fit_normalizers(
        self, obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor, rewards: th.Tensor, terminals: th.Tensor | None = None
    ) -> None:
        """Standardise inputs and targets by the statistics of the real data (batch ``(B, ...)``);
        ``terminals``: whether the termination head predicts (class docstring)."""
        self.input_normalizer.fit(th.cat([self.codec.encode(obs), actions.float()], dim=-1))
        self.target_normalizer.fit(self._targets(obs, next_obs, rewards))
        self.terminals_seen.fill_(terminals is not None and bool((terminals > 0.5).any()))

    def _log_variances(self, inputs: th.Tensor) -> th.Tensor | None:
        if self.variance_network is None:
            return None
        return bounded_log_variance(self.variance_network(inputs))

    def _split(self, outputs: th.Tensor, log_variances: th.Tensor | None) -> EnsemblePrediction:
        if self.learn_termination:
            return EnsemblePrediction(
                outputs[..., :-1], outputs[..., -1] if self.terminals_seen else None, log_variances=log_variances
            )
        return EnsemblePrediction(outputs, None, log_variances=log_variances)

    def forward(self, obs: th.Tensor, actions: th.Tensor) -> EnsemblePrediction:
        """:param obs: ``(B, *obs_shape)`` (same batch for all members) or ``(N, B, *obs_shape)``
        :param actions: ``(B, act_dim)`` or ``(N, B, act_dim)``"""
        inputs = self._inputs(obs, actions)
        return self._split(self.network(inputs), self._log_variances(inputs))

    def uncertainty(self, prediction: EnsemblePrediction, member_variance: float = 0.0) -> th.Tensor:
        """sigma^2 of eq. (16) per row, on the standardised state change and reward (``(B,)``); with
        learned variances (``learn_variance``) they replace the fixed ``member_variance``."""
        if prediction.log_variances is not None:
            return ensemble_uncertainty(prediction.normalized, prediction.log_variances.exp())
        return ensemble_uncertainty(prediction.normalized, member_variance)

    def prediction_error(
        self,
        prediction: EnsemblePrediction,
        obs: th.Tensor,
        next_obs: th.Tensor,
        rewards: th.Tensor,
        terminals: th.Tensor | None = None,
    ) -> th.Tensor:
        """Squared error of the ensemble mean (eq. 15) per row, in the units of :meth:`uncertainty` (``(B,)``;
        ``terminals`` unused: one reward head for all rows)."""
        target = self.target_normalizer.normalize(self._targets(obs, next_obs, rewards))
        return ((prediction.normalized.mean(dim=0) - target) ** 2).mean(dim=-1)

    def decode(self, obs, normalized: th.Tensor) -> tuple[th.Tensor | dict[str, th.Tensor], th.Tensor]:
        """Turn one standardised prediction per row ``(B, D)`` into ``(next_obs, reward)``; a discrete key's
        next value is its best-scoring category."""
        raw = self.target_normalizer.denormalize(normalized)
        next_obs = self.codec.decode(self.codec.encode(obs) + raw[:, : self.obs_dim])
        return next_obs, raw[:, self.obs_dim]

    def loss(
        self,
        obs: th.Tensor,
        actions: th.Tensor,
        next_obs: th.Tensor,
        rewards: th.Tensor,
        terminals: th.Tensor,
    ) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """Eq. (4) per member on member-specific batches of shape ``(N, B, ...)``.

        :return: the per-member training loss ``(N,)`` (MSE on standardised state and reward,
            plus the termination BCE and, with ``learn_variance`` and ``variance_rows="in_bag"``, the variance
            NLL on the same rows) and its parts, each ``(N,)``; out-of-bag variances train in
            :func:`~sb3_uambrl.models.fit_ensemble` through :meth:`variance_loss`
        """
        inputs = self._inputs(obs, actions)
        outputs = self.network(inputs)
        target = self.target_normalizer.normalize(self._targets(obs, next_obs, rewards))
        squared_error = (outputs[..., : self.target_dim] - target) ** 2
        parts = {
            "state_mse": squared_error[..., : self.obs_dim].mean(dim=(1, 2)),
            "reward_mse": squared_error[..., self.obs_dim].mean(dim=1),
        }
        total = squared_error.mean(dim=(1, 2))  # eq. (4)
        if self.learn_termination:
            parts["terminal_bce"] = F.binary_cross_entropy_with_logits(
                outputs[..., -1], terminals.float(), reduction="none"
            ).mean(dim=1)
            total = total + parts["terminal_bce"]
        if self.variance_network is not None:
            parts["eq4_loss"] = total  # what early stopping reads (evaluate_loss)
            if self.variance_rows == "in_bag":
                parts["variance_nll"] = variance_nll(cast(th.Tensor, self._log_variances(inputs)), squared_error).mean(dim=(1, 2))
                total = total + parts["variance_nll"]
        return total, parts

    def variance_loss(
        self, obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor, rewards: th.Tensor, terminals: th.Tensor
    ) -> th.Tensor:
        """The variance network's Gaussian NLL of the members' (detached) residuals on ``(N, B, ...)``
        rows, per member ``(N,)``: with ``variance_rows="out_of_bag"``, rows each member never trained on."""
        inputs = self._inputs(obs, actions)
        with th.no_grad():
            outputs = self.network(inputs)[..., : self.target_dim]
        target = self.target_normalizer.normalize(self._targets(obs, next_obs, rewards))
        return variance_nll(cast(th.Tensor, self._log_variances(inputs)), (outputs - target) ** 2).mean(
            dim=(1, 2)
        )  # a variance network
