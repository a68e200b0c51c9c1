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
