"""A scripted lane-changing driver with privileged access to the scene.

It is the reference controller of the reward checks (``benchmarks/reward_ranking.py``, whose
committed results it made) and of the pictures of ``docs/scenarios.md``. It keeps a target lane,
switches to the lane whose nearest object ahead is farther, and steers with a two-loop proportional
law on lateral error and heading. The imitation-learning expert is
:class:`~sb3_uambrl.baselines.pi_expert.PIExpert`, which also predicts where pedestrians will be and
may target positions between lane centres (it reaches the target more often on all three scenarios).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, cast

import gymnasium as gym
import numpy as np

from sb3_uambrl.envs.pedestrian import Pedestrian

if TYPE_CHECKING:
    from sb3_uambrl.envs.driving_env import UrbanDrivingEnv


class ScriptedDriver:
    """Lane-changing controller that reads the simulator state of a driving scenario.

    Call :meth:`reset` at every episode start, then ``driver(env)`` for the action of each step.

    :param lookahead: how far ahead [m] an object in a lane counts as blocking it
    :param hysteresis: how much farther [m] the free gap of another lane must be to switch
    :param lateral_gain: heading reference per metre of lateral error [rad/m]
    :param max_heading: bound of the heading reference [rad]
    :param heading_gain: steering angle per radian of heading error
    """

    def __init__(
        self,
        lookahead: float = 25.0,
        hysteresis: float = 3.0,
        lateral_gain: float = 0.25,
        max_heading: float = 0.35,
        heading_gain: float = 2.0,
    ) -> None:
        self.lookahead = float(lookahead)
        self.hysteresis = float(hysteresis)
        self.lateral_gain = float(lateral_gain)
        self.max_heading = float(max_heading)
        self.heading_gain = float(heading_gain)
        self.lane: int | None = None

    def reset(self) -> None:
        """Forget the target lane (call at each episode start)."""
        self.lane = None

    def gap(self, env: gym.Env, lane: int) -> float:
        """Distance from the ego to the nearest object ahead in ``lane`` (inf if none in range)."""
        u = cast("UrbanDrivingEnv", env.unwrapped)
        g = u.geometry
        ego = u.vehicle
        yc = g.lane_y(lane)
        nearest = np.inf
        for o in (*u.road.vehicles, *u.road.objects):
            if o is ego:
                continue
            margin = 1.0 if isinstance(o, Pedestrian) else 0.0
            dx = o.position[0] - ego.position[0]
            if -4.0 < dx < self.lookahead and abs(o.position[1] - yc) < g.lane_width / 2 + margin:
                nearest = min(nearest, dx)
        return nearest

    def __call__(self, env: gym.Env) -> np.ndarray:
        """The normalised steering action of eq. (29) for the env's current state."""
        u = cast("UrbanDrivingEnv", env.unwrapped)
        g = u.geometry
        ego = u.vehicle
        y = ego.position[1]
        if self.lane is None:
            self.lane = g.nearest_lane(y)
        gaps = [self.gap(env, k) for k in range(g.lanes_count)]
        if np.isfinite(gaps[self.lane]):
            best = int(np.argmax(gaps))
            if gaps[best] > gaps[self.lane] + self.hysteresis:
                self.lane = best
        heading_ref = np.clip(self.lateral_gain * (g.lane_y(self.lane) - y), -self.max_heading, self.max_heading)
        delta = self.heading_gain * (heading_ref - ego.heading)
        return np.array([np.clip(delta / u.config["steering_max"], -1.0, 1.0)], dtype=np.float32)
