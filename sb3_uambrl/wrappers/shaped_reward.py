"""The total reward of eq. (27), ``r = b - J + r_P + r_NGU``, as a chain of wrappers.

The driving scenarios already return eq. (24), ``b - J``. :class:`ObjectiveReward` weights it,
:class:`~sb3_uambrl.wrappers.PotentialShaping` adds r_P (eq. (25)) and
:class:`~sb3_uambrl.wrappers.NGUReward` adds r_NGU (eq. (26)); each adds its weighted term to the
reward it receives, so the order of the two shaping wrappers does not change the sum. Every step's
``info`` then holds ``r_objective``, ``r_potential``, ``r_ngu`` and ``r_total`` (their sum, the
reward returned).
"""

from __future__ import annotations

import math
from typing import Any, SupportsFloat

import gymnasium as gym

from sb3_uambrl.wrappers.ngu_reward import NGUReward
from sb3_uambrl.wrappers.potential_shaping import PotentialShaping


class ObjectiveReward(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Weight the env's own reward, eq. (24) ``b - J``, and report it as ``info["r_objective"]``.

    :param env: environment whose reward is eq. (24).
    :param weight: weight of ``b - J`` in eq. (27) (finite; the paper uses 1).
    """

    def __init__(self, env: gym.Env, weight: float = 1.0) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, weight=weight)  # env.spec rebuilds the wrapper
        gym.Wrapper.__init__(self, env)
        weight = float(weight)
        if not math.isfinite(weight):
            raise ValueError(f"ObjectiveReward: weight must be finite, got {weight}")
        self.weight = weight

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        objective = self.weight * float(reward)  # eq. (24): r = b - J, weighted
        info["r_objective"] = objective
        info["r_total"] = objective
        info.setdefault("r_potential", 0.0)  # overwritten by an outer PotentialShaping
        info.setdefault("r_ngu", 0.0)  # overwritten by an outer NGUReward
        return obs, objective, terminated, truncated, info


def make_shaped_env(
    env: gym.Env,
    objective_weight: float = 1.0,
    potential_weight: float = 1.0,
    ngu_weight: float = 1.0,
    gamma: float = 0.97,
    scale: float = 100.0,
    potential_kwargs: dict[str, Any] | None = None,
    ngu_kwargs: dict[str, Any] | None = None,
) -> gym.Env:
    """Wrap ``env`` so that its reward is eq. (27): ``w_o (b - J) + w_P r_P + w_NGU r_NGU``.

    Order (inner to outer): ``ObjectiveReward -> PotentialShaping -> NGUReward``. A term with
    weight 0 is left out (no NGU networks are built then); its ``info`` key then reads 0. The
    outermost wrapper is the NGU one when present, so ``env.save_state(path)`` works on the
    result. Usable as an rl-zoo3 ``env_wrapper``
    (``{sb3_uambrl.wrappers.make_shaped_env: {ngu_weight: 0.5}}``).

    :param env: a driving scenario (Sec. V-A) or any env honouring its ``info`` contract.
    :param objective_weight: weight of ``b - J`` (eq. (24)).
    :param potential_weight: weight of r_P (eq. (25), as Ng's ``gamma Phi(s') - Phi(s)``).
    :param ngu_weight: weight of r_NGU (eq. (26)).
    :param gamma: discount factor of the potential shaping; use the agent's (Table III: 0.97).
    :param scale: metres of distance per unit of potential (``Phi = -d / scale``).
    :param potential_kwargs: further arguments of :class:`PotentialShaping`.
    :param ngu_kwargs: further arguments of :class:`NGUReward` (``L``, ``learning_rate``, ...).
    :return: the wrapped env.
    """
    env = ObjectiveReward(env, weight=objective_weight)
    if float(potential_weight) != 0.0:
        env = PotentialShaping(env, gamma=gamma, scale=scale, weight=potential_weight, **(potential_kwargs or {}))
    if float(ngu_weight) != 0.0:
        env = NGUReward(env, weight=ngu_weight, **(ngu_kwargs or {}))
    return env
