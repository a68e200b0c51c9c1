"""Mini-batches drawn from D_E and D_M at a fixed real ratio (Table I line 13)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import DictReplayBufferSamples, ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize


def _concatenate(first: Any, second: Any) -> Any:
    if isinstance(first, dict):
        return {key: th.cat([first[key], second[key]]) for key in first}
    return th.cat([first, second])


#: how a batch is split between D_E and D_M
MIXING_RULES = ("proportional", "fixed")


class MixedSampler:
    """Stands in for the replay buffer inside SAC's ``train()``: every ``sample(batch_size)`` mixes
    real rows from D_E and virtual rows from D_M (all real while D_M is empty). Everything else is
    delegated to the real buffer.

    Table I line 13 trains on "the data in D_M and D_E" and gives no proportion. ``"fixed"`` takes
    ``round((1 - real_ratio) * batch_size)`` virtual rows whatever D_M holds, so a D_M of a few
    transitions (truncation keeps little from a poor model) fills half of every batch with the same
    rows. ``"proportional"`` (the default) samples D_E and D_M as one pool, capped: each batch holds
    Binomial(batch_size, p) virtual rows with p = min(1 - real_ratio, size(D_M) / (size(D_E) + size(D_M))), so no
    virtual transition is drawn more often than a real one, and at least ``real_ratio`` of a batch is
    real on average.

    :param real_buffer: D_E
    :param model_buffer: D_M
    :param real_ratio: the (minimum, with ``"proportional"``) fraction of real transitions per batch, in [0, 1]
    :param mixing: ``"proportional"`` or ``"fixed"``
    :param rng: generator of the binomial draws (``"proportional"``)
    """

    def __init__(
        self,
        real_buffer: ReplayBuffer,
        model_buffer: ReplayBuffer,
        real_ratio: float,
        mixing: str = "proportional",
        rng: np.random.Generator | None = None,
    ) -> None:
        if mixing not in MIXING_RULES:
            raise ValueError(f"mixing must be one of {MIXING_RULES}, got {mixing!r}")
        self.real_buffer = real_buffer
        self.model_buffer = model_buffer
        self.real_ratio = real_ratio
        self.mixing = mixing
        self.rng = rng or np.random.default_rng()
        self.real_rows = 0
        self.virtual_rows = 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self.real_buffer, name)

    def virtual_share(self) -> float:
        """The expected fraction of virtual rows in a batch."""
        n_virtual = self.model_buffer.size() * self.model_buffer.n_envs
        n_real = self.real_buffer.size() * self.real_buffer.n_envs
        if n_virtual == 0:
            return 0.0
        if self.mixing == "fixed" or n_real == 0:
            return 1.0 - self.real_ratio if n_real else 1.0
        return min(1.0 - self.real_ratio, n_virtual / (n_virtual + n_real))

    def split(self, batch_size: int) -> tuple[int, int]:
        """(real rows, virtual rows) of one batch."""
        share = self.virtual_share()
        if self.mixing == "fixed" or share in (0.0, 1.0):
            n_virtual = batch_size - int(round((1.0 - share) * batch_size))
        else:
            n_virtual = int(self.rng.binomial(batch_size, share))
        return batch_size - n_virtual, n_virtual

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> ReplayBufferSamples | DictReplayBufferSamples:
        n_real, n_virtual = self.split(batch_size)
        self.real_rows += n_real
        self.virtual_rows += n_virtual
        if n_virtual == 0:
            return self.real_buffer.sample(n_real, env=env)
        virtual = self.model_buffer.sample(n_virtual, env=env)
        if n_real == 0:
            return virtual
        real = self.real_buffer.sample(n_real, env=env)
        return type(real)(*(_concatenate(a, b) for a, b in zip(real[:5], virtual[:5])))
