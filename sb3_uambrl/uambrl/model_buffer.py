"""D_M, the bounded buffer of virtual transitions (Table I line 12)."""

from __future__ import annotations

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer


def _to_numpy(array: np.ndarray | th.Tensor) -> np.ndarray:
    return array.detach().cpu().numpy() if isinstance(array, th.Tensor) else np.asarray(array)


class ModelReplayBuffer(ReplayBuffer):
    """An SB3 :class:`~stable_baselines3.common.buffers.ReplayBuffer` (one env column) that takes a
    whole batch of rollout transitions per :meth:`extend`, in one slice write instead of SB3's
    per-transition loop. It refuses non-finite data, so nothing a model got wrong is ever sampled.

    Constructor arguments are those of ``ReplayBuffer``; ``n_envs`` is always 1 and
    ``optimize_memory_usage`` is not supported (rollout rows are not consecutive).
    """

    def __init__(self, buffer_size, observation_space, action_space, device="auto", **kwargs) -> None:
        if kwargs.pop("optimize_memory_usage", False):
            raise ValueError("ModelReplayBuffer does not support optimize_memory_usage")
        kwargs.pop("n_envs", None)
        super().__init__(buffer_size, observation_space, action_space, device, n_envs=1, **kwargs)

    def extend(  # type: ignore[override]
        self,
        obs: np.ndarray | th.Tensor,
        next_obs: np.ndarray | th.Tensor,
        action: np.ndarray | th.Tensor,
        reward: np.ndarray | th.Tensor,
        done: np.ndarray | th.Tensor,
    ) -> None:
        """Append ``len(reward)`` transitions (arrays with a leading batch dimension), overwriting
        the oldest ones once full.

        :raises ValueError: if any value is NaN or infinite
        """
        columns = [_to_numpy(x) for x in (obs, next_obs, action, reward, done)]
        n_new = len(columns[3])
        if n_new == 0:
            return
        if not all(np.isfinite(column).all() for column in columns):
            raise ValueError("refusing non-finite virtual transitions")
        if n_new > self.buffer_size:  # only the newest buffer_size rows survive
            columns = [column[-self.buffer_size :] for column in columns]
            n_new = self.buffer_size
        obs, next_obs, action, reward, done = columns
        slots = (self.pos + np.arange(n_new)) % self.buffer_size
        self.observations[slots, 0] = obs.reshape(n_new, *self.obs_shape)
        self.next_observations[slots, 0] = next_obs.reshape(n_new, *self.obs_shape)
        self.actions[slots, 0] = action.reshape(n_new, self.action_dim)
        self.rewards[slots, 0] = reward.reshape(n_new)
        self.dones[slots, 0] = done.reshape(n_new)
        self.timeouts[slots, 0] = 0.0
        self.full = self.full or self.pos + n_new >= self.buffer_size
        self.pos = int((self.pos + n_new) % self.buffer_size)
