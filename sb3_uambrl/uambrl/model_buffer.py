"""D_M, the bounded buffer of virtual transitions (Table I line 12)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer

if TYPE_CHECKING:
    _BufferBase = ReplayBuffer  # for mypy: the SB3 buffer the mixin is part of
else:
    _BufferBase = object  # at runtime a plain mixin


def to_numpy(array: Any) -> Any:
    """Tensors (or a dict of them, a Dict observation) as NumPy arrays on the CPU."""
    if isinstance(array, dict):
        return {key: to_numpy(value) for key, value in array.items()}
    return array.detach().cpu().numpy() if isinstance(array, th.Tensor) else np.asarray(array)


def stack_observations(observations: list[Any]) -> Any:
    """One observation per element (arrays, or dicts of arrays) stacked into a batch (a dict of batches)."""
    if isinstance(observations[0], dict):
        return {key: np.stack([obs[key] for obs in observations]) for key in observations[0]}
    return np.stack(observations)


def _all_finite(array: Any) -> bool:
    if isinstance(array, dict):
        return all(_all_finite(value) for value in array.values())
    return bool(np.isfinite(array).all())


def _last_rows(array: Any, n: int) -> Any:
    if isinstance(array, dict):
        return {key: value[-n:] for key, value in array.items()}
    return array[-n:]


class _BatchExtend(_BufferBase):
    """``extend()`` for SB3 buffers with one env column: a whole batch of rollout transitions in one
    slice write (SB3's own ``extend`` loops over ``add``), refusing non-finite data so nothing a model
    got wrong is ever sampled. Images are stored in the buffer's own dtype (uint8), like real ones."""

    if TYPE_CHECKING:

        def _write_observations(self, slots: np.ndarray, obs: Any, next_obs: Any) -> None: ...

    def extend(self, obs, next_obs, action, reward, done) -> None:
        """Append ``len(reward)`` transitions (leading batch dimension), overwriting the oldest once full.

        :raises ValueError: if any value is NaN or infinite
        """
        obs, next_obs, action, reward, done = (to_numpy(x) for x in (obs, next_obs, action, reward, done))
        n_new = len(reward)
        if n_new == 0:
            return
        if not all(_all_finite(x) for x in (obs, next_obs, action, reward, done)):
            raise ValueError("refusing non-finite virtual transitions")
        if n_new > self.buffer_size:  # only the newest buffer_size rows survive
            obs, next_obs, action, reward, done = (_last_rows(x, self.buffer_size) for x in (obs, next_obs, action, reward, done))
            n_new = self.buffer_size
        slots = (self.pos + np.arange(n_new)) % self.buffer_size
        self._write_observations(slots, obs, next_obs)
        self.actions[slots, 0] = action.reshape(n_new, self.action_dim)
        self.rewards[slots, 0] = reward.reshape(n_new)
        self.dones[slots, 0] = done.reshape(n_new)
        self.timeouts[slots, 0] = 0.0
        self.full = self.full or self.pos + n_new >= self.buffer_size
        self.pos = int((self.pos + n_new) % self.buffer_size)


def _check_single_env(kwargs: dict) -> dict:
    if kwargs.pop("optimize_memory_usage", False):
        raise ValueError("the model buffer does not support optimize_memory_usage (rollout rows are not consecutive)")
    kwargs.pop("n_envs", None)
    return kwargs


class ModelReplayBuffer(_BatchExtend, ReplayBuffer):
    """D_M for Box observations: an SB3 ``ReplayBuffer`` (``n_envs=1``) with a batched :meth:`extend`.
    Constructor arguments are those of ``ReplayBuffer``."""

    def __init__(
        self, buffer_size: int, observation_space: spaces.Space, action_space: spaces.Space, device="auto", **kwargs
    ) -> None:
        super().__init__(buffer_size, observation_space, action_space, device, n_envs=1, **_check_single_env(kwargs))

    def _write_observations(self, slots: np.ndarray, obs: np.ndarray, next_obs: np.ndarray) -> None:
        self.observations[slots, 0] = obs.reshape(len(slots), *self.obs_shape)
        self.next_observations[slots, 0] = next_obs.reshape(len(slots), *self.obs_shape)


class DictModelReplayBuffer(_BatchExtend, DictReplayBuffer):
    """D_M for Dict observations (image + physical): an SB3 ``DictReplayBuffer`` (``n_envs=1``) with a
    batched :meth:`extend`. Constructor arguments are those of ``DictReplayBuffer``."""

    def __init__(
        self, buffer_size: int, observation_space: spaces.Dict, action_space: spaces.Space, device="auto", **kwargs
    ) -> None:
        super().__init__(buffer_size, observation_space, action_space, device, n_envs=1, **_check_single_env(kwargs))

    def _write_observations(self, slots: np.ndarray, obs: dict, next_obs: dict) -> None:
        for key in self.observations:
            self.observations[key][slots, 0] = obs[key].reshape(len(slots), *self.obs_shape[key])
            self.next_observations[key][slots, 0] = next_obs[key].reshape(len(slots), *self.obs_shape[key])
