"""The imitation-learning expert (Sec. VI: "a PI controller with prior knowledge").

:class:`PIExpert` reads the simulator (privileged knowledge the learned policies do not have): the
lane geometry, the parked and moving cars and the pedestrians with their velocities. It chooses a
lateral target and tracks it with a PI law:

- **target**: candidate lateral positions every ``candidate_step`` metres across the drivable width
  (lane centres included). A candidate's free distance is how far the ego gets before the first
  object whose position *at the time the ego reaches it* (constant-velocity prediction: pedestrians
  walk, slow cars drive) is closer laterally than the two half-widths plus ``margin``. The expert
  keeps its target unless another candidate is free for ``hysteresis`` metres more; among equally
  free candidates it prefers lane centres, then the one nearest the ego.
- **tracking**: heading reference ``theta_ref = K_P e + K_I ∫ e dt`` on the lateral error e (clipped
  to ``max_heading``, integrator clamped, reset when the target changes), and a steering angle
  proportional to the heading error, as in the sign-corrected speed law of eq. (30).

The longitudinal speed is the env's own PI controller (eq. 30); the expert only steers (eq. 29).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, cast

import gymnasium as gym
import numpy as np

from sb3_uambrl.envs.pedestrian import Pedestrian

if TYPE_CHECKING:
    from sb3_uambrl.envs.driving_env import UrbanDrivingEnv


class PIExpert:
    """Privileged lateral PI controller for the driving scenarios; ``expert(env)`` is the action.

    Call :meth:`reset` at every episode start.

    :param lookahead: objects farther ahead than this [m] are ignored
    :param margin: lateral clearance kept to every object [m], beyond both half-widths
    :param hysteresis: how much farther [m] another target must be free to switch to it
    :param candidate_step: spacing of the candidate lateral targets [m]
    :param edge_offset: how far beyond the outer lane centres a target may lie [m] (a car body of
        2 m at a small heading angle leaves the 4 m lane, and the road, at about 0.8 m)
    :param kp: K_P, heading reference per metre of lateral error [rad/m]
    :param ki: K_I, heading reference per metre-second of integrated error [rad/(m s)]
    :param max_heading: bound of the heading reference [rad]
    :param heading_gain: steering angle per radian of heading error
    """

    def __init__(
        self,
        lookahead: float = 30.0,
        margin: float = 0.6,
        hysteresis: float = 3.0,
        candidate_step: float = 0.5,
        edge_offset: float = 0.5,
        kp: float = 0.25,
        ki: float = 0.02,
        max_heading: float = 0.35,
        heading_gain: float = 2.0,
    ) -> None:
        if lookahead <= 0 or candidate_step <= 0 or margin < 0 or hysteresis < 0:
            raise ValueError("lookahead and candidate_step must be > 0, margin and hysteresis >= 0")
        self.lookahead = float(lookahead)
        self.margin = float(margin)
        self.hysteresis = float(hysteresis)
        self.candidate_step = float(candidate_step)
        self.edge_offset = float(edge_offset)
        self.kp = float(kp)
        self.ki = float(ki)
        self.max_heading = float(max_heading)
        self.heading_gain = float(heading_gain)
        self.target: float | None = None
        self.integral = 0.0

    def reset(self) -> None:
        """Forget the target and the integrator (call at each episode start)."""
        self.target, self.integral = None, 0.0

    def candidates(self, env: gym.Env) -> np.ndarray:
        """Candidate lateral targets from ``edge_offset`` outside the outer lane centres inwards, lane centres included."""
        g = cast("UrbanDrivingEnv", env.unwrapped).geometry
        low, high = g.lane_y(0) - self.edge_offset, g.lane_y(g.lanes_count - 1) + self.edge_offset
        grid = np.arange(low, high + 1e-9, self.candidate_step)
        return np.unique(np.round(np.concatenate([grid, [g.lane_y(k) for k in range(g.lanes_count)]]), 6))

    def free_distance(self, env: gym.Env, y: float) -> float:
        """How far ahead [m] the ego can drive at lateral position ``y`` before it would meet an object."""
        u = cast("UrbanDrivingEnv", env.unwrapped)
        ego = u.vehicle
        speed = max(float(ego.speed), 1.0)
        nearest = np.inf
        for o in (*u.road.vehicles, *u.road.objects):
            if o is ego:
                continue
            dx = o.position[0] - ego.position[0]
            if not -ego.LENGTH < dx < self.lookahead:
                continue
            velocity = o.speed * np.array([np.cos(o.heading), np.sin(o.heading)]) if o.speed else np.zeros(2)
            closing = max(speed - velocity[0], 0.5)
            t = max(dx, 0.0) / closing  # when the ego reaches it
            y_then = o.position[1] + velocity[1] * t
            if isinstance(o, Pedestrian):
                y_then = float(np.clip(y_then, *o.y_range))
                ys = (o.position[1], y_then)  # a walker may be anywhere between now and then
            else:
                ys = (y_then, y_then)
            clearance = (ego.WIDTH + getattr(o, "WIDTH", 2.0)) / 2 + self.margin
            if min(ys) - clearance < y < max(ys) + clearance:
                nearest = min(nearest, max(dx, 0.0))
        return nearest

    def choose_target(self, env: gym.Env) -> float:
        """The lateral target (see the module docstring)."""
        u = cast("UrbanDrivingEnv", env.unwrapped)
        g, y_ego = u.geometry, float(u.vehicle.position[1])
        candidates = self.candidates(env)
        free = np.array([min(self.free_distance(env, y), self.lookahead) for y in candidates])
        centres = np.array([g.lane_y(k) for k in range(g.lanes_count)])
        off_centre = np.min(np.abs(candidates[:, None] - centres[None, :]), axis=1)
        order = np.lexsort((np.abs(candidates - y_ego), off_centre, -free))  # freest, then centred, then nearest
        best = float(candidates[order[0]])
        if self.target is None:
            return best
        current = min(self.free_distance(env, self.target), self.lookahead)
        return best if free[order[0]] > current + self.hysteresis else self.target

    def __call__(self, env: gym.Env) -> np.ndarray:
        """The normalised steering action of eq. (29) for the env's current state."""
        u = cast("UrbanDrivingEnv", env.unwrapped)
        ego, dt = u.vehicle, 1.0 / u.config["policy_frequency"]
        target = self.choose_target(env)
        if target != self.target:
            self.target, self.integral = target, 0.0
        error = self.target - float(ego.position[1])
        integral = self.integral + error * dt
        heading_ref = self.kp * error + self.ki * integral
        if abs(heading_ref) < self.max_heading:
            self.integral = integral  # anti wind-up: integrate only while not saturated
        heading_ref = float(np.clip(heading_ref, -self.max_heading, self.max_heading))
        delta = self.heading_gain * (heading_ref - ego.heading)
        return np.array([np.clip(delta / u.config["steering_max"], -1.0, 1.0)], dtype=np.float32)
