"""D_E's rows as the model reads them, with SB3's ``optimize_memory_usage`` too.

A memory-optimised ``ReplayBuffer`` keeps no ``next_observations``: row i's next observation is row
i + 1's observation. Two kinds of row then have lost it: a row that ended an episode (the next
episode's reset observation overwrote its terminal one) and, once the buffer wrapped, the row at the
write position (its observation is the newest row's next one). Those rows are left out of the model's
fits and k-step runs; SAC samples D_E as SB3 has it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from stable_baselines3.common.buffers import ReplayBuffer


def next_observations(buffer: ReplayBuffer) -> Any:
    """``(buffer_size, n_envs, ...)`` next observations of every row (a copy under ``optimize_memory_usage``)."""
    if not getattr(buffer, "optimize_memory_usage", False):
        return buffer.next_observations
    return np.roll(buffer.observations, -1, axis=0)


def rows_with_next_observation(buffer: ReplayBuffer) -> np.ndarray | None:
    """``(buffer_size, n_envs)`` bool: rows whose next observation the buffer still holds (None: all of them)."""
    if not getattr(buffer, "optimize_memory_usage", False):
        return None
    valid = buffer.dones == 0
    if buffer.full:
        valid[buffer.pos] = False
    return valid
