"""Termination functions of the MuJoCo tasks, for ``UAMBRLSAC(termination_fn=...)`` (MBPO's known-termination
practice; ours): each marks a virtual next state terminal where the task's env would end the episode.

Named so a YAML entry can reference them (``termination_fn: sb3_uambrl.envs.mujoco_termination.hopper_termination``).
Both read gymnasium's v5 observations with the default ``exclude_current_positions_from_observation=True``.
"""

from __future__ import annotations

from typing import Any

import torch as th

#: gymnasium's Hopper-v5 defaults: ``healthy_state_range``, ``healthy_z_range``, ``healthy_angle_range``
HOPPER_HEALTHY_STATE = (-100.0, 100.0)
HOPPER_HEALTHY_Z = (0.7, float("inf"))
HOPPER_HEALTHY_ANGLE = (-0.2, 0.2)


def hopper_termination(observations: Any, actions: Any, next_observations: th.Tensor) -> th.Tensor:
    """Hopper-v5's ``terminated``: the next state is unhealthy (``HopperEnv.is_healthy``).

    The observation is ``qpos[1:]`` then ``qvel`` clipped to [-10, 10], so ``next_observations[:, 0]`` is the torso
    height z, ``[:, 1]`` its angle and ``[:, 1:]`` the state the env bounds. The env bounds the unclipped
    velocities; a velocity beyond 100 (which the clipped observation cannot show) is the one case they differ.

    :param observations: current states (unused; the ``termination_fn`` signature)
    :param actions: actions (unused)
    :param next_observations: ``(B, 11)`` next observations
    :return: ``(B,)`` bool
    """
    z, angle, state = next_observations[:, 0], next_observations[:, 1], next_observations[:, 1:]
    healthy_state = ((state > HOPPER_HEALTHY_STATE[0]) & (state < HOPPER_HEALTHY_STATE[1])).all(dim=1)
    healthy_z = (z > HOPPER_HEALTHY_Z[0]) & (z < HOPPER_HEALTHY_Z[1])
    healthy_angle = (angle > HOPPER_HEALTHY_ANGLE[0]) & (angle < HOPPER_HEALTHY_ANGLE[1])
    return ~(healthy_state & healthy_z & healthy_angle)


def halfcheetah_termination(observations: Any, actions: Any, next_observations: th.Tensor) -> th.Tensor:
    """HalfCheetah-v5 never terminates (its episodes end by the time limit only): all False.

    :param observations: current states (unused)
    :param actions: actions (unused)
    :param next_observations: ``(B, 17)`` next observations
    :return: ``(B,)`` bool, all False
    """
    return th.zeros(len(next_observations), dtype=th.bool, device=next_observations.device)
