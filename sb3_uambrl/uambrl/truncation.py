"""Model-uncertainty-aware rollout horizon (Sec. IV-C, eqs. 17-18); eqs. (15-16) are in
:mod:`sb3_uambrl.models.uncertainty`."""

from __future__ import annotations

import numpy as np
import torch as th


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
