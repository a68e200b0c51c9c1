"""Randomly moving pedestrians (paper Section V-A: "two randomly moving pedestrians").

highway-env has no pedestrians and only steps ``road.vehicles``, so a pedestrian is a small
:class:`~highway_env.vehicle.kinematics.Vehicle` with its own motion: a random walk whose heading
and speed are redrawn at random times from the environment's seeded generator. It walks inside a
box that spans the whole road plus the sidewalks, so it can block either lane.
"""

from __future__ import annotations

import numpy as np
from highway_env.road.road import Road
from highway_env.vehicle.kinematics import Vehicle


class Pedestrian(Vehicle):
    """A pedestrian doing a bounded random walk.

    :param road: the road
    :param position: initial (x, y) position, highway-env frame [m]
    :param np_random: the environment's generator (determinism for a seed)
    :param x_range: (x_min, x_max) of the walking box [m]
    :param y_range: (y_min, y_max) of the walking box [m]
    :param max_speed: walking speeds are drawn in [0.3 max_speed, max_speed] [m/s]
    :param mean_turn_time: mean time between two redraws of heading and speed [s]
    """

    LENGTH = 1.0
    WIDTH = 1.0

    def __init__(
        self,
        road: Road,
        position: np.ndarray,
        np_random: np.random.Generator,
        x_range: tuple[float, float],
        y_range: tuple[float, float],
        max_speed: float = 1.5,
        mean_turn_time: float = 1.5,
    ) -> None:
        super().__init__(road, position, heading=0.0, speed=0.0)
        self.np_random = np_random
        self.x_range = (float(x_range[0]), float(x_range[1]))
        self.y_range = (float(y_range[0]), float(y_range[1]))
        self.max_speed = float(max_speed)
        self.mean_turn_time = float(mean_turn_time)
        # Only the ego checks collisions; pedestrians do not push parked cars around.
        self.check_collisions = False
        self._redraw()

    def _redraw(self) -> None:
        self.heading = float(self.np_random.uniform(-np.pi, np.pi))
        self.speed = float(self.np_random.uniform(0.3, 1.0) * self.max_speed)

    def act(self, action: dict | str | None = None) -> None:
        """Pedestrians ignore actions: their motion is the random walk of :meth:`step`."""

    def step(self, dt: float) -> None:
        """Random walk: redraw with probability ``dt / mean_turn_time``, move, reflect at the box."""
        if self.np_random.random() < dt / self.mean_turn_time:
            self._redraw()
        c, s = np.cos(self.heading), np.sin(self.heading)
        x = self.position[0] + self.speed * c * dt
        y = self.position[1] + self.speed * s * dt
        if not self.x_range[0] <= x <= self.x_range[1]:
            c = -c
            x = float(np.clip(x, *self.x_range))
        if not self.y_range[0] <= y <= self.y_range[1]:
            s = -s
            y = float(np.clip(y, *self.y_range))
        self.heading = float(np.arctan2(s, c))
        self.position[0], self.position[1] = x, y
        self.on_state_update()  # highway-env's lane bookkeeping: other vehicles' IDM sees the pedestrian
