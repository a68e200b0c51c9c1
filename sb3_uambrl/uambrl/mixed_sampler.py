"""Mini-batches drawn from D_E and D_M at a fixed real ratio (Table I line 13)."""

from __future__ import annotations

from typing import Any

import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import DictReplayBufferSamples, ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize


def _concatenate(first: Any, second: Any) -> Any:
    if isinstance(first, dict):
        return {key: th.cat([first[key], second[key]]) for key in first}
    return th.cat([first, second])


class MixedSampler:
    """Stands in for the replay buffer inside SAC's ``train()``: every ``sample(batch_size)`` holds
    ``round(real_ratio * batch_size)`` real rows from D_E and the rest from D_M (all real while D_M is
    empty). Everything else is delegated to the real buffer.

    :param real_buffer: D_E
    :param model_buffer: D_M
    :param real_ratio: fraction of real transitions per batch, in [0, 1]
    """

    def __init__(self, real_buffer: ReplayBuffer, model_buffer: ReplayBuffer, real_ratio: float) -> None:
        self.real_buffer = real_buffer
        self.model_buffer = model_buffer
        self.real_ratio = real_ratio
        self.real_rows = 0
        self.virtual_rows = 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self.real_buffer, name)

    def split(self, batch_size: int) -> tuple[int, int]:
        """(real rows, virtual rows) of one batch."""
        if self.model_buffer.size() == 0:
            return batch_size, 0
        n_real = int(round(self.real_ratio * batch_size))
        if n_real == 0 and self.real_buffer.size() == 0:
            return 0, batch_size
        return n_real, batch_size - n_real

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
