"""Surrounding cars: stationary cars (Fig. 3 "SC") and lane-keeping moving traffic (scenario (c))."""

from __future__ import annotations

from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.objects import Obstacle


class StationaryCar(Obstacle):
    """A parked/stopped car: a car-sized highway-env :class:`Obstacle` (never stepped, never moves)."""

    LENGTH = 5.0
    WIDTH = 2.0

    def __init__(self, road: Road, position, heading: float = 0.0) -> None:
        super().__init__(road, position, heading, speed=0.0)
        self.check_collisions = False  # the ego checks its own collisions


class TrafficCar(IDMVehicle):
    """Moving traffic: highway-env's IDM car-following model, lane changes disabled.

    It brakes for whatever is ahead in its lane (the ego, pedestrians, stationary cars).
    """

    speed: float  # highway-env's (untyped) vehicle state

    def __init__(self, road: Road, position, speed: float, target_speed: float) -> None:
        super().__init__(  # target lane: highway-env's default, the lane the car starts in
            road,
            position,
            heading=0.0,
            speed=speed,
            target_speed=target_speed,
            enable_lane_change=False,
        )
        self.check_collisions = False  # the ego checks its own collisions

    def step(self, dt: float) -> None:
        """IDM step; the speed is clamped at 0 (highway-env's IDM braking would otherwise reverse)."""
        super().step(dt)
        self.speed = max(self.speed, 0.0)
