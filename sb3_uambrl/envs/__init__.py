"""Driving scenarios of the paper (Section V-A, Fig. 3) as gymnasium environments on highway-env.

``import sb3_uambrl`` calls :func:`register_envs`, which registers

* ``uambrl/Urban-v0``: scenario (a), training (:class:`UrbanEnv`)
* ``uambrl/UrbanShifted-v0``: scenario (b), test (:class:`UrbanShiftedEnv`)
* ``uambrl/UrbanDense-v0``: scenario (c), test (:class:`UrbanDenseEnv`)
* ``uambrl/Straight-v0``: straight empty road for the smoothness test of Fig. 8 (:class:`StraightEnv`)
"""

from __future__ import annotations

import gymnasium as gym

from sb3_uambrl.envs.driving_env import UrbanDrivingEnv
from sb3_uambrl.envs.scenarios import StraightEnv, UrbanDenseEnv, UrbanEnv, UrbanShiftedEnv

#: env id -> entry point
ENV_IDS: dict[str, str] = {
    "uambrl/Urban-v0": "sb3_uambrl.envs.scenarios:UrbanEnv",
    "uambrl/UrbanShifted-v0": "sb3_uambrl.envs.scenarios:UrbanShiftedEnv",
    "uambrl/UrbanDense-v0": "sb3_uambrl.envs.scenarios:UrbanDenseEnv",
    "uambrl/Straight-v0": "sb3_uambrl.envs.scenarios:StraightEnv",
}


def register_envs() -> None:
    """Register the scenario ids with gymnasium; ids already registered are skipped (idempotent).

    The time limit is part of each env (``config["duration"]``), so no ``TimeLimit`` wrapper
    is added.
    """
    for env_id, entry_point in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry_point)


__all__ = [
    "ENV_IDS",
    "StraightEnv",
    "UrbanDenseEnv",
    "UrbanDrivingEnv",
    "UrbanEnv",
    "UrbanShiftedEnv",
    "register_envs",
]
