"""Pendulum-v1's own equations as an "ensemble" whose members all predict the exact next state: a test double.

Tests of the machinery that reads an ensemble (MVE-SAC's value expansion, the k-step error measurement) use it
where the answer for a perfect model is known. The measured exact-model ceiling is not this: it is
:class:`~sb3_uambrl.experiments.exact_model.ExactModelUAMBRLSAC`, which steps copies of the simulator on any task
(``driving_jobs run --algo uambrl_sac_exact``); ``test_pendulum_equations.py`` checks the two agree on Pendulum.
"""

from __future__ import annotations

import math

import torch as th
from gymnasium import spaces
from torch import nn

from sb3_uambrl.models.vector_ensemble import EnsemblePrediction

GRAVITY, MASS, LENGTH, DT, MAX_SPEED, MAX_TORQUE = 10.0, 1.0, 1.0, 0.05, 8.0, 2.0  # gymnasium Pendulum-v1


class PendulumOracleEnsemble(nn.Module):
    """Same interface as :class:`~sb3_uambrl.models.VectorEnsembleModel`; predictions are exact."""

    def __init__(
        self, observation_space: spaces.Box, action_space: spaces.Box, ensemble_size: int = 5, seed: int = 0, **_: object
    ) -> None:
        super().__init__()
        self.ensemble_size = ensemble_size
        self.unused = nn.Parameter(th.zeros(1))  # the agent builds an optimizer over the parameters

    def forward(self, obs: th.Tensor, actions: th.Tensor) -> EnsemblePrediction:
        cos, sin, speed = obs[:, 0], obs[:, 1], obs[:, 2]
        angle = th.atan2(sin, cos)
        torque = MAX_TORQUE * actions[:, 0].clamp(-1, 1)  # policy actions are in [-1, 1]
        normalized_angle = (angle + math.pi) % (2 * math.pi) - math.pi
        reward = -(normalized_angle**2 + 0.1 * speed**2 + 0.001 * torque**2)
        new_speed = (speed + (3 * GRAVITY / (2 * LENGTH) * sin + 3.0 / (MASS * LENGTH**2) * torque) * DT).clamp(
            -MAX_SPEED, MAX_SPEED
        )
        new_angle = angle + new_speed * DT
        next_obs = th.stack([th.cos(new_angle), th.sin(new_angle), new_speed], dim=-1)
        target = th.cat([next_obs - obs, reward[:, None]], dim=-1)
        return EnsemblePrediction(target.expand(self.ensemble_size, -1, -1), None)

    def uncertainty(self, prediction: EnsemblePrediction, member_variance: float = 0.0) -> th.Tensor:
        return th.zeros(prediction.normalized.shape[1], device=prediction.normalized.device)

    def prediction_error(
        self,
        prediction: EnsemblePrediction,
        obs: th.Tensor,
        next_obs: th.Tensor,
        rewards: th.Tensor,
        terminals: th.Tensor | None = None,
    ) -> th.Tensor:
        return th.zeros(len(obs), device=obs.device)  # exact

    def decode(self, obs: th.Tensor, normalized: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        return obs + normalized[:, :3], normalized[:, 3]
