"""Potential-based reward shaping of Sec. V-C, eq. (25), after Ng et al. (the paper's ref. [29]).

Eq. (25) as printed, ``r_P = x_tar,lon - x_ego,lon``, is a raw distance: it is positive, it is
largest at the start and it would reward the agent for staying far from the target. Read as the
paper's own words say ("the potential-based scheme [29]", "the prior knowledge is set as the
distance to the target"), the distance is the *prior* from which a potential is built, and the
shaping term is Ng's

    F(s, s') = gamma * Phi(s') - Phi(s),   Phi(s) = -(x_tar - x_ego) / scale,

which leaves the optimal policy unchanged (Ng, Harada, Russell, ICML 1999).

Terminal states (chosen by measurement, ``benchmarks/reward_ranking.py``, docs/reward_shaping.md).
By default Phi of a terminal state is its real potential, so the discounted sum of F over an
episode is ``gamma^T Phi(s_T) - Phi(s_0)``: a crash at distance d costs ``gamma^T d / scale``,
a success (d ≈ 0) nothing, and the crash step earns the same F as any other step. Ng's strict
invariance needs a constant potential at absorbing states (``zero_terminal_potential=True``, Phi = 0
there); but then every termination collects ``+d / scale`` at once, so the crash step was the best
step of an episode (+1.2 of the +1.27 when driving into the first car) and a learned model had to
predict a jump that depends on x_ego, which the image does not show. On ``truncated`` (time limit)
s' is not absorbing and its real potential is used in both modes.
"""

from __future__ import annotations

import math
from typing import Any, SupportsFloat

import gymnasium as gym

from sb3_uambrl.wrappers.reward_terms import add_reward_term

#: ``info`` key of the driving environments' contract: ``x_tar - x_ego`` in metres.
DISTANCE_KEY = "distance_to_target"


class PotentialShaping(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Add the potential-based shaping term r_P of eq. (25) (read as Ng's F) to the env's reward.

    The reward returned is ``reward + weight * (gamma * Phi(s') - Phi(s))`` with
    ``Phi(s) = -info["distance_to_target"] / scale``. Every step's ``info`` gains
    ``r_potential`` (the weighted term added), ``potential`` (Phi(s')), ``r_objective`` (the
    incoming reward, if no inner wrapper set it; eq. (24) b - J) and ``r_total`` (the reward
    returned); the reset ``info`` gains ``potential`` (Phi(s_0)).

    :param env: environment whose ``info`` carries ``distance_key`` on reset and on every step
        (the driving scenarios of Sec. V-A do).
    :param gamma: discount factor of the shaping term, in (0, 1]. It must equal the agent's
        discount factor for the policy invariance to hold (Table III: gamma = 0.97).
    :param scale: distance in metres that maps to a potential of -1 (``Phi = -d / scale``), > 0.
        The paper gives no scale; 100 m makes the magnitude of F per step comparable to the bias b = 0.1 of
        eq. (24) at driving speeds.
    :param weight: weight of r_P in the total reward of eq. (27) (finite).
    :param zero_terminal_potential: ``False`` (default) keeps the real potential at terminated
        states: ending nearer the target is better (the paper's distance prior of eq. (25)) and a
        crash earns no jump. ``True`` takes Phi = 0 there (Ng's strict invariance), which pays
        ``+d / scale`` on every termination, crashes included.
    :param distance_key: ``info`` key holding ``x_tar - x_ego`` (eq. (25)).
    """

    def __init__(
        self,
        env: gym.Env,
        gamma: float = 0.97,
        scale: float = 100.0,
        weight: float = 1.0,
        zero_terminal_potential: bool = False,
        distance_key: str = DISTANCE_KEY,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self,
            gamma=gamma,
            scale=scale,
            weight=weight,
            zero_terminal_potential=zero_terminal_potential,
            distance_key=distance_key,
        )  # env.spec rebuilds the wrapper
        gym.Wrapper.__init__(self, env)
        gamma, scale, weight = float(gamma), float(scale), float(weight)
        if not (0.0 < gamma <= 1.0):
            raise ValueError(f"PotentialShaping: gamma must lie in (0, 1], got {gamma}")
        if not (math.isfinite(scale) and scale > 0.0):
            raise ValueError(f"PotentialShaping: scale must be a finite number > 0, got {scale}")
        if not math.isfinite(weight):
            raise ValueError(f"PotentialShaping: weight must be finite, got {weight}")
        if not isinstance(distance_key, str) or not distance_key:
            raise ValueError(f"PotentialShaping: distance_key must be a non-empty string, got {distance_key!r}")
        self.gamma = gamma
        self.scale = scale
        self.weight = weight
        self.zero_terminal_potential = bool(zero_terminal_potential)
        self.distance_key = distance_key
        self._last_potential: float | None = None

    def potential(self, info: dict[str, Any]) -> float:
        """Phi(s) = -(x_tar - x_ego) / scale, from the state's ``info`` (eq. (25) as a prior).

        :param info: ``info`` of the state, carrying ``distance_key``.
        :return: the potential.
        """
        if self.distance_key not in info:
            raise KeyError(
                f"PotentialShaping needs info[{self.distance_key!r}] (x_tar - x_ego, metres) on reset "
                f"and on every step; the env's info has keys {sorted(info)}"
            )
        distance = float(info[self.distance_key])
        if not math.isfinite(distance):
            raise ValueError(f"PotentialShaping: info[{self.distance_key!r}] is not finite: {distance}")
        return -distance / self.scale

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._last_potential = self.potential(info)
        info["potential"] = self._last_potential
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._last_potential is None:
            raise RuntimeError("PotentialShaping: call reset() before step()")
        obs, reward, terminated, truncated, info = self.env.step(action)
        # zero_terminal_potential: an absorbing state has potential 0 (module docstring).
        if terminated and self.zero_terminal_potential:
            next_potential = 0.0
        else:
            next_potential = self.potential(info)
        # Ng et al. [29]: F = gamma * Phi(s') - Phi(s), the sound reading of eq. (25).
        shaping = self.weight * (self.gamma * next_potential - self._last_potential)
        self._last_potential = next_potential
        info["potential"] = next_potential
        total = add_reward_term(info, float(reward), "r_potential", shaping)  # eq. (27): ... + r_P
        return obs, total, terminated, truncated, info
