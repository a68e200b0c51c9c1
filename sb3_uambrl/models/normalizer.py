"""Per-dimension standardisation fitted on the real buffer D_E.

The ensemble sees standardised inputs and predicts standardised targets, so the loss of
eq. (4) and the variance of eq. (16) are in units of the real data's spread (scale-free).
"""

from __future__ import annotations

import torch as th
from torch import nn


class Normalizer(nn.Module):
    """Mean/std of a feature vector, stored as buffers so ``state_dict`` saves them.

    :param size: number of features
    :param min_std: floor on the std, so constant features do not divide by zero
    """

    mean: th.Tensor  # buffers (register_buffer)
    std: th.Tensor

    def __init__(self, size: int, min_std: float = 1e-6) -> None:
        super().__init__()
        self.min_std = min_std
        self.register_buffer("mean", th.zeros(size))
        self.register_buffer("std", th.ones(size))

    @th.no_grad()
    def fit(self, data: th.Tensor) -> None:
        """Set the statistics from ``data`` of shape ``(B, size)``."""
        self.mean.copy_(data.mean(dim=0))
        self.std.copy_(data.std(dim=0, unbiased=False).clamp_min(self.min_std))

    def normalize(self, x: th.Tensor) -> th.Tensor:
        return (x - self.mean) / self.std

    def denormalize(self, x: th.Tensor) -> th.Tensor:
        return x * self.std + self.mean
