"""The ``info`` bookkeeping of eq. (27), shared by the shaping wrappers."""

from __future__ import annotations

from typing import Any


def add_reward_term(info: dict[str, Any], reward: float, key: str, term: float) -> float:
    """Add one weighted term of eq. (27) to ``reward``; record it under ``info[key]`` and the sum
    under ``info["r_total"]``.

    ``info["r_objective"]`` keeps eq. (24) ``b - J`` as it reached the first shaping wrapper.

    :return: the new total reward
    """
    info.setdefault("r_objective", float(reward))
    info[key] = term
    info["r_total"] = total = float(reward) + term
    return total
