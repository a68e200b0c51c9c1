"""The ego vehicle: highway-env's kinematic bicycle model with lateral control by the agent and
longitudinal control by the PI speed controller (paper Section V-D, eqs. (29)-(30))."""

from __future__ import annotations

import numpy as np
from highway_env.road.road import Road
from highway_env.vehicle.kinematics import Vehicle

from sb3_uambrl.envs.pi_controller import PIController


class EgoVehicle(Vehicle):
    """Ego car: steering angle δ from the agent, acceleration from a :class:`PIController`.

    ``road.act()`` calls :meth:`act` at every simulation step, so the PI loop runs at the
    simulation frequency while the steering is held for one control period.

    :param road: the road
    :param position: initial position, highway-env frame [m]
    :param heading: initial heading [rad] (highway-env: positive turns right)
    :param speed: initial speed [m/s]
    :param controller: the longitudinal controller (eq. (30))
    """

    def __init__(
        self,
        road: Road,
        position: np.ndarray,
        heading: float,
        speed: float,
        controller: PIController,
    ) -> None:
        super().__init__(road, position, heading, speed)
        self.controller = controller
        self.steering = 0.0

    def act(self, action: dict | str | None = None) -> None:
        """Combine the held steering angle with the PI acceleration (eq. (30))."""
        self.action = {"steering": self.steering, "acceleration": self.controller(self.speed)}

    @property
    def slip_angle(self) -> float:
        """Slip angle β of the bicycle model [rad]."""
        return float(np.arctan(0.5 * np.tan(self.steering)))
