"""Environment models (Sec. III): batched ensembles, their normalisation and their training.

An ensemble model used by :class:`sb3_uambrl.UAMBRLSAC` provides:

- ``ensemble_size``;
- ``fit_normalizers(obs, actions, next_obs, rewards, terminals)`` on real data;
- ``forward(obs, actions) -> EnsemblePrediction`` for all members in one call;
- ``uncertainty(prediction, member_variance) -> (B,)``, the standardised sigma^2 of eq. (16);
- ``prediction_error(prediction, obs, next_obs, rewards, terminals=None) -> (B,)``, the squared error of the
  ensemble mean in the same units (what calibrates sigma^2, :mod:`sb3_uambrl.uambrl.calibration`);
- ``decode(obs, normalized) -> (next_obs, reward)`` for one chosen prediction per row;
- ``loss(obs, actions, next_obs, rewards, terminals) -> (per-member loss, parts)`` on
  member-specific ``(N, B, ...)`` batches (eq. 4).

:class:`ErrorModel` predicts such a model's error per transition (``uncertainty="error_model"``).
"""

from sb3_uambrl.models.batched_mlp import BatchedLinear, BatchedMLP
from sb3_uambrl.models.ensemble_training import FitReport, TransitionData, fit_ensemble
from sb3_uambrl.models.error_model import ErrorModel
from sb3_uambrl.models.normalizer import Normalizer
from sb3_uambrl.models.vector_ensemble import EnsemblePrediction, VectorEnsembleModel

__all__ = [
    "BatchedLinear",
    "BatchedMLP",
    "EnsemblePrediction",
    "ErrorModel",
    "FitReport",
    "Normalizer",
    "TransitionData",
    "VectorEnsembleModel",
    "fit_ensemble",
]
