"""The NGU novelty term of virtual transitions (eq. 26): computed from the live wrapper, not predicted.

Eq. (27) is ``r = b - J + r_P + r_NGU``. ``b - J`` (eq. 24) and r_P (eq. 25) are functions of the state
and the action, which an environment model can learn. r_NGU is not: NGU's networks and normaliser keep
learning, so the novelty D_E stored with a state is its novelty at the visit, and the same state earns
less on every later visit. Fitted on the stored total reward, the image model's continuation-reward
holdout error grew over training, 0.49 -> 2.51 and 0.39 -> 1.57 (its own std units) over the 20 refits
of two 20k-step runs on ``uambrl/Urban-v0`` (worse than predicting its mean), and virtual transitions
carried that stale novelty into SAC's batches.

With ``UAMBRLSAC(virtual_data_kwargs={"novelty_reward": "recompute"})`` (the default) the agent records the term each real step
added (``info["r_ngu"]``, :data:`NOVELTY_INFO_KEY`) beside D_E, fits the model on the reward without it,
and gives every virtual next state the novelty the live wrapper assigns it now, without updating the
wrapper: the reward the real env would pay for that state at this moment, as the exact-model ceiling
(:mod:`sb3_uambrl.experiments.exact_model`) does. Without an :class:`~sb3_uambrl.wrappers.NGUReward` in
the env nothing changes.
"""

from __future__ import annotations

import warnings
from typing import Any, cast

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecEnvWrapper, VecTransposeImage

from sb3_uambrl.wrappers.ngu_reward import NGUReward

#: the ``info`` key under which NGUReward reports the term it added (``weight * r_NGU``)
NOVELTY_INFO_KEY = "r_ngu"
#: ``UAMBRLSAC(virtual_data_kwargs={"novelty_reward": ...})``: recompute r_NGU for virtual states, or let the model predict it (Table I as printed)
NOVELTY_REWARD_MODES = ("recompute", "model")


def find_novelty_wrapper(env: gym.Env) -> NGUReward | None:
    """The first :class:`NGUReward` in a gymnasium wrapper chain, or None."""
    while isinstance(env, gym.Wrapper):
        if isinstance(env, NGUReward):
            return env
        env = env.env
    return None


class VirtualNovelty:
    """``next_observations -> weight * r_NGU`` of the live NGU wrapper, for batches in D_E's format.

    :param wrapper: the NGU wrapper of the (first) training env
    :param transposed: the agent sees the env's images through SB3's ``VecTransposeImage`` (channel-first)
    :param device: device of the returned tensor
    """

    def __init__(self, wrapper: NGUReward, transposed: bool, device: th.device | str) -> None:
        self.wrapper = wrapper
        self.transposed = transposed
        self.device = device

    @classmethod
    def from_vec_env(cls, venv: VecEnv, device: th.device | str) -> VirtualNovelty | None:
        """The novelty of ``venv``'s first env, or None if it has no NGU wrapper.

        :raises ValueError: if an NGU wrapper lives in another process (``SubprocVecEnv``)
        """
        transposed = False
        while isinstance(venv, VecEnvWrapper):
            transposed |= isinstance(venv, VecTransposeImage)
            venv = venv.venv
        if isinstance(venv, DummyVecEnv):
            wrapper = find_novelty_wrapper(venv.envs[0])
            if wrapper is None:
                return None
            # VecTransposeImage turns exactly the channel-last image spaces channel-first
            return cls(wrapper, transposed and not wrapper._channels_first, device)
        if any(venv.env_is_wrapped(NGUReward)):
            raise ValueError(
                f"novelty_reward='recompute' needs the NGUReward wrapper in this process, but the env is a "
                f"{type(venv).__name__}: use a DummyVecEnv, or virtual_data_kwargs={{'novelty_reward': 'model'}} to let the model predict the novelty"
            )
        return None

    def __call__(self, next_observations: Any) -> th.Tensor:
        images = next_observations[self.wrapper.image_key] if isinstance(next_observations, dict) else next_observations
        if self.transposed:  # back to the env's channel-last layout
            images = images.movedim(1, -1)
        terms = self.wrapper.reward_terms(images.detach().cpu() if isinstance(images, th.Tensor) else images)
        return th.as_tensor(terms, dtype=th.float32, device=self.device)


def record_novelty(buffer: ReplayBuffer, infos: list[dict[str, Any]]) -> None:
    """Keep the novelty term of the transitions about to be written at ``buffer.pos`` beside D_E
    (``buffer.novelty_rewards``, shaped like ``buffer.rewards``: it is pickled with the buffer)."""
    terms = getattr(buffer, "novelty_rewards", None)
    if terms is None:
        if buffer.size() > 0:
            warnings.warn(
                f"D_E holds {buffer.size()} transitions without a record of their novelty term (a buffer saved by an "
                "older version): the model fits their reward with the stored novelty included",
                stacklevel=3,
            )
        cast(Any, buffer).novelty_rewards = terms = np.zeros_like(buffer.rewards)  # an attribute of our own on SB3's buffer
    terms[buffer.pos] = [float(info.get(NOVELTY_INFO_KEY, 0.0)) for info in infos]


def rewards_without_novelty(buffer: ReplayBuffer) -> np.ndarray:
    """D_E's rewards minus the recorded novelty terms (eq. 24 + 25 of the driving reward)."""
    terms = getattr(buffer, "novelty_rewards", None)
    return buffer.rewards if terms is None else buffer.rewards - terms
