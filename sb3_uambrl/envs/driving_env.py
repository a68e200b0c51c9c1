"""End-to-end lateral-control driving environment on highway-env (paper Section V).

One class, :class:`UrbanDrivingEnv`, implements the interface of Section V-D; the scenarios of
Fig. 3 (and the straight road of Fig. 8) are configurations of it (:mod:`sb3_uambrl.envs.scenarios`).

* Observation (eq. (28) plus the physical state of Section III):
  ``Dict(image=Box(0, 255, (1, 64, 64), uint8), physical=Box((3,), float32))``; ``physical`` is
  ``[yaw, lateral position, lateral velocity]`` in the right-handed road frame (x forward,
  lateral positive to the left, as in Fig. 8; lateral position measured from the road centreline).
  With ``image_only=True`` the observation is the image Box alone. With ``config["road_users"] = n > 0`` (ours)
  the Dict also holds ``road_users=Box((n, 9), float32)``: the n nearest road users' exact boxes and velocities
  relative to the ego (:data:`~sb3_uambrl.envs.footprint_crash.ROAD_USER_COLUMNS`), which the virtual crash rule reads
  (:class:`~sb3_uambrl.envs.footprint_crash.FootprintCrash`) as a perception stack's object list; the paper's
  policy and the ensemble do not read them.
* Action (eq. (29)): ``Box(-1, 1, (1,))`` scaled to a steering angle δ ∈ [−δ_max, δ_max];
  negative steers left, positive right.
* Longitudinal control: the PI controller of eq. (30) (sign corrected, see
  :mod:`sb3_uambrl.envs.pi_controller`), run at the simulation frequency.
* Reward: ``r = b − J`` (eq. (24)) with ``J`` of eq. (19) (:mod:`sb3_uambrl.envs.objective`).

Configuration: pass ``config={...}`` to ``gym.make`` / the constructor (keys of
:meth:`UrbanDrivingEnv.default_config`; unknown keys raise :class:`ValueError`), or
``reset(options={"config": {...}})``. ``image_only`` may also be passed as a keyword.
"""

from __future__ import annotations

import copy
import os
import sys
from typing import Any, cast

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from highway_env import utils
from highway_env.envs.common.abstract import AbstractEnv

from sb3_uambrl.envs.config_checks import validate_config
from sb3_uambrl.envs.ego import EgoVehicle
from sb3_uambrl.envs.ego_motion_frames import EgoMotionFrames
from sb3_uambrl.envs.footprint_crash import ROAD_USER_COLUMNS, FootprintCrash
from sb3_uambrl.envs.objective import (
    ObjectiveTerms,
    ObjectiveWeights,
    frontal_and_side_clearance,
    objective_terms,
    rectangle,
)
from sb3_uambrl.envs.pedestrian import Pedestrian
from sb3_uambrl.envs.pi_controller import PIController
from sb3_uambrl.envs.road import RoadGeometry, make_road
from sb3_uambrl.envs.semantic_view import COLOUR, GRAY, Camera, SceneObject, SemanticView
from sb3_uambrl.envs.traffic import StationaryCar, TrafficCar

#: the Dict key of the road users' boxes (``config["road_users"] > 0``)
ROAD_USERS_KEY = "road_users"


def observation_config(observation_space: spaces.Space) -> dict[str, Any]:
    """The config keys that give a driving env ``observation_space`` (an agent's): ``image_only`` and
    ``road_users``, for an evaluation env that an agent trained with either can read."""
    if not isinstance(observation_space, spaces.Dict):
        return {"image_only": True}
    users = observation_space.spaces.get(ROAD_USERS_KEY)
    return {"road_users": int(users.shape[0])} if users is not None and users.shape is not None else {}


def missing_display() -> str:
    """Why no window can open here ("" when one can): on Linux and the BSDs, a window needs X11 or
    Wayland, or an SDL video driver the user chose (``SDL_VIDEODRIVER``)."""
    if not sys.platform.startswith(("linux", "freebsd", "openbsd", "netbsd")):
        return ""
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY") or os.environ.get("SDL_VIDEODRIVER"):
        return ""
    return "no display (neither DISPLAY nor WAYLAND_DISPLAY is set)"


def _import_torch_compiler_first() -> None:
    """Import torch's compiler stack before SDL starts: its first import after ``pygame.display.init``
    can crash the process (pygame_parachute segfault with torch builds that ship triton)."""
    try:
        import torch._dynamo  # noqa: F401
    except Exception:  # torch is optional for the env alone
        pass


class UrbanDrivingEnv(AbstractEnv):
    """Lateral control of an ego car on a straight urban road with stationary cars, random
    pedestrians and optional moving traffic (paper Section V-A, V-B, V-D).

    Actions outside the action space: gymnasium leaves the choice to the env, and this one clips. A
    finite steering value outside ``[-1, 1]`` is clipped to [-1, 1] (5.0 acts as 1.0, -5.0 as -1.0,
    silently, as SB3's SAC never sends one); a NaN or infinite value, or more than one value, raises
    a ``ValueError`` in :meth:`step`.

    :param config: configuration overrides (see :meth:`default_config`)
    :param render_mode: ``None``, ``"rgb_array"`` (a larger colour frame, drawn with OpenCV) or
        ``"human"`` (that frame in a pygame window, shown at every step)
    :param image_only: observe only the semantic image (overrides ``config["image_only"]``)
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 20}

    def __init__(
        self,
        config: dict | None = None,
        render_mode: str | None = None,
        image_only: bool | None = None,
    ) -> None:
        config = dict(config or {})
        if image_only is not None:
            config["image_only"] = bool(image_only)
        if render_mode not in (None, "rgb_array", "human"):
            raise ValueError(f"render_mode must be None, 'rgb_array' or 'human', got {render_mode!r}")
        self._terms: ObjectiveTerms | None = None
        self._window: Any = None
        super().__init__(config=config, render_mode=render_mode)

    # ------------------------------------------------------------------ configuration
    @classmethod
    def default_config(cls) -> dict:
        """Default configuration (scenario (a), :class:`~sb3_uambrl.envs.scenarios.UrbanEnv`).

        Timing: ``simulation_frequency`` [Hz] (a multiple of ``policy_frequency``), ``policy_frequency``
        [Hz] (20 in the paper), ``duration`` (time limit) [s].
        Road: ``lanes_count``, ``lane_width`` [m], ``road_length`` [m], ``x_tar`` (success when the
        ego's x reaches it) [m].
        Ego: ``ego_x`` [m], ``ego_lane`` (0 = leftmost), ``initial_speed`` [m/s], ``steering_max``
        (δ_max ≤ π/2) [rad].
        PI controller (eq. (30)): ``target_speed`` [m/s], ``kp``, ``ki``, ``max_acceleration`` [m/s²].
        Scene: ``stationary_cars`` (list of ``[x, lane]``), ``pedestrians`` (list of dicts with
        ``x`` centre of the walking box [m], optional ``half_length`` [m], ``max_speed`` [m/s]),
        ``pedestrian_sidewalk`` (how far beside the road pedestrians walk) [m], ``moving_cars``
        (list of dicts ``x``, ``lane``, ``speed``).
        Objective (eqs. (19)-(24)): ``w_colli``, ``w_jerk``, ``w_lane``, ``reward_bias``,
        ``front_risk_scale`` [m], ``side_risk_scale`` [m], ``crash_cost`` (C_colli on a crash),
        ``success_reward`` (added on the step reaching x_tar; paper silent), ``target_lane`` (None: the nearest lane
        centre is the target of eq. (23); an int fixes the lane).
        View: ``image_size`` [px], ``view_scale`` [px/m], ``view_behind`` (road shown behind the ego
        centre) [m], ``image_only``, ``render_size`` [px], ``render_scale`` [px/m].
        Object list (ours): ``road_users`` (how many of the nearest road users' boxes the observation holds; 0: no
        ``road_users`` key).
        """
        return {
            "simulation_frequency": 40,
            "policy_frequency": 20,
            "duration": 30.0,
            "lanes_count": 2,
            "lane_width": 4.0,
            "road_length": 200.0,
            "x_tar": 160.0,
            "ego_x": 10.0,
            "ego_lane": 1,
            "initial_speed": 8.0,
            "steering_max": np.pi / 6,
            "target_speed": 8.0,
            "kp": 2.0,
            "ki": 1.0,
            "max_acceleration": 5.0,
            "stationary_cars": [[45.0, 1], [85.0, 0], [125.0, 1]],
            "pedestrians": [{"x": 65.0}, {"x": 105.0}],
            "pedestrian_sidewalk": 1.5,
            "moving_cars": [],
            "w_colli": 0.04,
            "w_jerk": 0.0005,
            "w_lane": 0.005,
            "reward_bias": 0.1,
            "front_risk_scale": 2.5,
            "side_risk_scale": 0.25,
            "crash_cost": 500.0,
            "success_reward": 5.0,
            "target_lane": None,
            "image_size": 64,
            "view_scale": 2.5,
            "view_behind": 4.0,
            "image_only": False,
            "render_size": 384,
            "render_scale": 8.0,
            "road_users": 0,
        }

    def configure(self, config: dict | None) -> None:
        """Update the configuration (shallow) and validate it.

        :raises ValueError: unknown keys or invalid values
        """
        if not config:
            self._validate(self.config)
            return
        unknown = sorted(set(config) - set(self.default_config()))
        if unknown:
            raise ValueError(
                f"{type(self).__name__}: unknown config keys {unknown}; valid keys are {sorted(self.default_config())}"
            )
        new = dict(self.config)
        new.update(copy.deepcopy(config))
        self._validate(new)
        self.config: dict[str, Any] = new  # highway-env's config (untyped there)

    @staticmethod
    def _validate(c: dict) -> None:
        validate_config(c)  # type, finiteness and range of every key

    @property
    def geometry(self) -> RoadGeometry:
        """The road geometry of the current configuration."""
        c = self.config
        return RoadGeometry(int(c["lanes_count"]), float(c["lane_width"]), float(c["road_length"]))

    # ------------------------------------------------------------------ spaces
    def define_spaces(self) -> None:
        """Observation and action spaces of Section V-D (eqs. (28)-(29))."""
        n = int(self.config["image_size"])
        image = spaces.Box(0, 255, (1, n, n), np.uint8)
        if self.config["image_only"]:
            self.observation_space: spaces.Space = image
        else:
            parts: dict[str, spaces.Space] = {"image": image, "physical": spaces.Box(-np.inf, np.inf, (3,), np.float32)}
            if self.config["road_users"]:
                parts[ROAD_USERS_KEY] = spaces.Box(
                    -np.inf, np.inf, (int(self.config["road_users"]), len(ROAD_USER_COLUMNS)), np.float32
                )
            self.observation_space = spaces.Dict(parts)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    # ------------------------------------------------------------------ scene
    def _reset(self) -> None:
        c = self.config
        g = self._geometry = self.geometry  # the episode's road: a configure() applies from the next reset
        self.road = make_road(g, self.np_random)
        self._dt = 1.0 / c["simulation_frequency"]
        self._control_dt = 1.0 / c["policy_frequency"]
        self._frames = int(c["simulation_frequency"]) // int(c["policy_frequency"])
        self._weights = ObjectiveWeights(
            c["w_colli"],
            c["w_jerk"],
            c["w_lane"],
            c["reward_bias"],
            c["front_risk_scale"],
            c["side_risk_scale"],
            c["crash_cost"],
            c["success_reward"],
        )
        controller = PIController(c["kp"], c["ki"], c["target_speed"], self._dt, c["max_acceleration"])
        ego = EgoVehicle(
            self.road,
            np.array([c["ego_x"], g.lane_y(c["ego_lane"])]),
            0.0,
            float(c["initial_speed"]),
            controller,
        )
        self.road.vehicles.append(ego)
        self.vehicle = ego
        for x, lane in c["stationary_cars"]:
            self.road.objects.append(StationaryCar(self.road, [float(x), g.lane_y(lane)]))
        for m in c["moving_cars"]:
            self.road.vehicles.append(
                TrafficCar(self.road, np.array([float(m["x"]), g.lane_y(m["lane"])]), float(m["speed"]), float(m["speed"]))
            )
        side = float(c["pedestrian_sidewalk"])
        for p in c["pedestrians"]:
            half = float(p.get("half_length", 4.0))
            x_range = (p["x"] - half, p["x"] + half)
            y_range = (g.y_left - side, g.y_right + side)
            start = np.array([self.np_random.uniform(*x_range), self.np_random.uniform(*y_range)])
            self.road.vehicles.append(
                Pedestrian(self.road, start, self.np_random, x_range, y_range, max_speed=float(p.get("max_speed", 1.5)))
            )
        self.view = SemanticView(
            g.y_left,
            g.y_right,
            [(k + 0.5) * g.lane_width for k in range(g.lanes_count - 1)],
            g.length,
        )
        self._yaw = self._yaw_of(ego)
        self._yaw_rate = 0.0
        self._terms = None
        self._crashed = self._off_road = self._success = False

    @staticmethod
    def _yaw_of(vehicle) -> float:
        # road frame: yaw positive to the left (highway-env's heading is positive to the right)
        return -float(utils.wrap_to_pi(vehicle.heading)) + 0.0  # + 0.0: no negative zero

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict]:
        """Start an episode from the fixed spawn state; pedestrians are placed by the seeded RNG."""
        gym.Env.reset(self, seed=seed)
        if options and "config" in options:
            self.configure(options["config"])
            self.define_spaces()
        self.time = 0.0
        self.steps = 0
        self.done = False
        self._reset()
        self._evaluate(yaw_acceleration=0.0)
        obs = self._observe()
        if self.render_mode == "human":
            self.render()
        return obs, self._info(obs)

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict]:
        """Hold δ for one control period, simulate, and return ``r = b − J`` (eq. (24)).

        :param action: one steering value; outside ``[-1, 1]`` it is clipped to [-1, 1] before eq. (29)
        :return: observation, reward, terminated, truncated, info
        :raises ValueError: for a NaN or infinite action, or one with more than one value
        """
        if self.road is None:
            raise RuntimeError("call reset() before step()")
        raw = np.asarray(action, dtype=np.float64).reshape(-1)
        if raw.size != 1 or not np.isfinite(raw[0]):
            raise ValueError(f"action must be one finite steering value in [-1, 1] (eq. 29), got {action!r}")
        a = float(np.clip(raw[0], -1.0, 1.0))
        self.vehicle.steering = a * float(self.config["steering_max"])  # eq. (29): δ = a·δ_max
        for _ in range(self._frames):
            self.road.act()  # the ego's act() runs the PI controller, eq. (30)
            self.road.step(self._dt)
            self.steps += 1
        self.time += self._control_dt
        yaw = self._yaw_of(self.vehicle)
        yaw_rate = float(utils.wrap_to_pi(yaw - self._yaw)) / self._control_dt
        yaw_acceleration = (yaw_rate - self._yaw_rate) / self._control_dt  # eq. (22): dΩ/dt
        self._yaw, self._yaw_rate = yaw, yaw_rate
        self._evaluate(yaw_acceleration)
        obs = self._observe()
        terminated = self._is_terminated()
        truncated = self._is_truncated()
        if self.render_mode == "human":
            self.render()
        return obs, float(cast(ObjectiveTerms, self._terms).reward), terminated, truncated, self._info(obs)  # set by _evaluate

    def _evaluate(self, yaw_acceleration: float) -> None:
        """Crash/off-road/success flags and the cost terms of eqs. (19)-(23)."""
        g = self._geometry
        ego = self.vehicle
        ego_box = rectangle(ego.position, ego.heading, ego.LENGTH, ego.WIDTH)
        others = [
            rectangle(o.position, o.heading, o.LENGTH, o.WIDTH) for o in (*self.road.vehicles, *self.road.objects) if o is not ego
        ]
        front, side = frontal_and_side_clearance(ego_box, others, g.y_left, g.y_right)
        self._off_road = ego_box[:, 1].min() <= g.y_left or ego_box[:, 1].max() >= g.y_right
        self._crashed = bool(ego.crashed) or self._off_road
        self._success = (not self._crashed) and ego.position[0] >= self.config["x_tar"]
        target_lane = self.config["target_lane"]
        if target_lane is None:
            target_lane = g.nearest_lane(ego.position[1])
        offset = g.lateral(ego.position[1]) - g.lateral(g.lane_y(target_lane))
        self._terms = objective_terms(
            self._weights, front, side, self._crashed, self._success, yaw_acceleration, offset, g.lane_width
        )

    def physical_state(self) -> np.ndarray:
        """``[yaw, lateral position, lateral velocity]`` of the ego (road frame, left positive)."""
        ego = self.vehicle
        g = self._geometry
        course = ego.heading + ego.slip_angle  # direction of travel of the bicycle model
        return np.array([self._yaw, g.lateral(ego.position[1]), -ego.speed * np.sin(course)], dtype=np.float32)

    def road_user_boxes(self) -> np.ndarray:
        """``(road_users, 9)`` float32: the nearest road users (by centre distance) as rows of
        :data:`ROAD_USER_COLUMNS`, relative to the ego in the road frame; rows past the last road user are zeros."""
        ego, g = self.vehicle, self._geometry
        users = [o for o in (*self.road.vehicles, *self.road.objects) if o is not ego]
        users.sort(key=lambda o: float(np.linalg.norm(o.position - ego.position)))
        rows = np.zeros((int(self.config["road_users"]), len(ROAD_USER_COLUMNS)), np.float32)
        for row, o in zip(rows, users):
            velocity = o.velocity  # highway-env frame: y to the right
            row[:] = (
                1.0,
                float(isinstance(o, Pedestrian)),
                o.position[0] - ego.position[0],
                g.lateral(o.position[1]) - g.lateral(ego.position[1]),
                self._yaw_of(o),
                o.LENGTH,
                o.WIDTH,
                velocity[0],
                -velocity[1],
            )
        return rows

    def _scene(self) -> list[SceneObject]:
        objs = [SceneObject("vehicle", o.position, o.heading, o.LENGTH, o.WIDTH) for o in self.road.objects]
        for v in self.road.vehicles:
            if v is self.vehicle:
                continue
            cls = "pedestrian" if isinstance(v, Pedestrian) else "vehicle"
            objs.append(SceneObject(cls, v.position, v.heading, v.LENGTH, v.WIDTH))
        ego = self.vehicle
        objs.append(SceneObject("ego", ego.position, ego.heading, ego.LENGTH, ego.WIDTH))
        return objs

    def _anchor(self, size: int, scale: float) -> tuple[float, float]:
        # ego centre on the middle column, `view_behind` metres above the bottom row
        return (size - 1) / 2.0, size - 0.5 - float(self.config["view_behind"]) * scale

    def _camera(self, size: int, scale: float) -> Camera:
        return Camera(self.vehicle.position.copy(), float(self.vehicle.heading), scale, (size, size), self._anchor(size, scale))

    def ego_motion_frames(self) -> EgoMotionFrames:
        """The rule that draws a virtual next frame from a start frame and a predicted ego pose
        (``UAMBRLSAC(virtual_image="ego_motion")``): this view's geometry, and the distance the PI
        controller's target speed covers in one env step."""
        n, scale = int(self.config["image_size"]), float(self.config["view_scale"])
        return EgoMotionFrames(
            scale, self._anchor(n, scale), float(self.config["target_speed"]) / float(self.config["policy_frequency"])
        )

    def footprint_crash(self) -> FootprintCrash:
        """The virtual crash rule of this view and road (``UAMBRLSAC(termination_fn="footprint_crash")``):
        the ego's box at a predicted pose against the road edges and the start's road users: their exact boxes
        where the observation holds them (``config["road_users"] > 0``), else the start frame's pixels."""
        n, scale = int(self.config["image_size"]), float(self.config["view_scale"])
        g = self.geometry
        return FootprintCrash(
            scale,
            self._anchor(n, scale),
            float(self.config["target_speed"]) / float(self.config["policy_frequency"]),
            EgoVehicle.LENGTH,
            EgoVehicle.WIDTH,
            g.lateral(g.y_left),
            g.lateral(g.y_right),
            road_users_key=ROAD_USERS_KEY if self.config["road_users"] else None,
            step_time=1.0 / float(self.config["policy_frequency"]),
        )

    def semantic_image(self) -> np.ndarray:
        """The (1, N, N) uint8 semantic view of eq. (28)."""
        n = int(self.config["image_size"])
        img = self.view.draw(self._camera(n, float(self.config["view_scale"])), self._scene(), GRAY)
        return img[None]

    def _observe(self) -> Any:
        image = self.semantic_image()
        if self.config["image_only"]:
            return image
        obs = {"image": image, "physical": self.physical_state()}
        if self.config["road_users"]:
            obs[ROAD_USERS_KEY] = self.road_user_boxes()
        return obs

    def _info(self, obs: Any = None, action: Any = None) -> dict:
        t = cast(ObjectiveTerms, self._terms)  # set by _evaluate
        ego = self.vehicle
        x = float(ego.position[0])
        return {
            "crashed": bool(self._crashed),
            "off_road": bool(self._off_road),
            "success": bool(self._success),
            "physical": obs["physical"].copy() if isinstance(obs, dict) else self.physical_state(),
            "x_ego": x,
            "distance_to_target": float(self.config["x_tar"]) - x,
            "cost_colli": t.cost_colli,
            "cost_colli_front": t.cost_colli_front,
            "cost_colli_side": t.cost_colli_side,
            "cost_jerk": t.cost_jerk,
            "cost_lane": t.cost_lane,
            "objective": t.objective,
            "speed": float(ego.speed),
            "yaw_rate": float(self._yaw_rate),
            "steering": float(ego.steering),
        }

    def _reward(self, action: Any = None) -> float:
        return float(cast(ObjectiveTerms, self._terms).reward)  # set by _evaluate

    def _is_terminated(self) -> bool:
        """Collision with a vehicle, a pedestrian or the road boundary, or reaching x_tar."""
        return bool(self._crashed or self._success)

    def _is_truncated(self) -> bool:
        """Time limit ``duration``."""
        return self.time >= float(self.config["duration"]) - 1e-9

    def render(self) -> np.ndarray | None:
        """A larger ego-centred colour frame, drawn with OpenCV.

        ``render_mode="rgb_array"`` returns it; ``"human"`` shows it in a pygame window when a
        display is available (and does nothing, after one warning, when it is not).
        """
        if self.render_mode is None:
            gym.logger.warn('render() called without render_mode; use render_mode="rgb_array"')
            return None
        size = int(self.config["render_size"])
        frame = self.view.draw(self._camera(size, float(self.config["render_scale"])), self._scene(), COLOUR)
        if self.render_mode == "rgb_array":
            return frame
        self._show(frame)
        return None

    def _show(self, frame: np.ndarray) -> None:
        if self._window is False:
            return
        if self._window is None:
            missing = missing_display()
            if missing:
                gym.logger.warn(f'render_mode="human" draws nothing: {missing}; use render_mode="rgb_array"')
                self._window = False
                return
            _import_torch_compiler_first()
        import pygame

        try:
            if self._window is None:
                pygame.display.init()
                self._window = pygame.display.set_mode(frame.shape[1::-1])
                pygame.display.set_caption(type(self).__name__)
            pygame.event.pump()
            self._window.blit(pygame.surfarray.make_surface(frame.swapaxes(0, 1)), (0, 0))
            pygame.display.flip()
        except pygame.error as exc:  # no display: headless machine
            gym.logger.warn(f'render_mode="human" needs a display ({exc}); use render_mode="rgb_array"')
            self._window = False

    def close(self) -> None:
        self.done = True
        if self._window not in (None, False):
            import pygame

            pygame.display.quit()
        self._window = None
