"""The driving scenarios of the paper (Fig. 3 (a)-(c)) and the straight road of Fig. 8.

All share the road of :mod:`sb3_uambrl.envs.road` (one-way, two 4 m lanes, lane 0 on the left)
and the interface of :class:`~sb3_uambrl.envs.driving_env.UrbanDrivingEnv`; they differ only in
their default configuration. The ego always spawns in the right lane (lane 1) at x = 10 m with the
target speed, so the spawn state is the same in every episode (Fig. 9). ``steering_max`` is the
same (π/6) in every scenario so a policy trained on (a) means the same steering on (b), (c) and the
straight road. See ``docs/scenarios.md`` for pictures.
"""

from __future__ import annotations

from sb3_uambrl.envs.driving_env import UrbanDrivingEnv


class UrbanEnv(UrbanDrivingEnv):
    """Scenario (a), training: three stationary cars (right, left, right lane: the ego changes
    lanes left, right, left) and two random pedestrians between them; x_tar = 160 m."""


class UrbanShiftedEnv(UrbanDrivingEnv):
    """Scenario (b), test only: the same road, an unseen arrangement: a pedestrian comes first
    (38 m), then cars at 60 m (right lane), 98 m and 140 m (both in the left lane, so the ego stays
    right for two cars), and a pedestrian at 122 m between them; x_tar = 170 m."""

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update(
            {
                "stationary_cars": [[60.0, 1], [98.0, 0], [140.0, 0]],
                "pedestrians": [{"x": 38.0}, {"x": 122.0}],
                "x_tar": 170.0,
            }
        )
        return config


class UrbanDenseEnv(UrbanDrivingEnv):
    """Scenario (c), test only: five stationary cars (a double blockage of the left lane), three
    pedestrians and one slow moving car (IDM, 3 m/s) in the right lane that the ego must
    overtake on the left between two stationary cars."""

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update(
            {
                "road_length": 220.0,
                "duration": 35.0,
                "stationary_cars": [[40.0, 1], [75.0, 0], [82.0, 0], [120.0, 0], [185.0, 0]],
                "pedestrians": [
                    {"x": 60.0},
                    {"x": 92.0},
                    {"x": 172.0},
                ],
                "moving_cars": [{"x": 100.0, "lane": 1, "speed": 3.0}],
                "x_tar": 200.0,
            }
        )
        return config


class StraightEnv(UrbanDrivingEnv):
    """Smoothness test (Fig. 8): a flat straight road with no surrounding objects. The target is
    beyond the reach of the time limit, so an episode without crash lasts ``duration`` (20 s)."""

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update(
            {
                "road_length": 400.0,
                "x_tar": 390.0,
                "duration": 20.0,
                "stationary_cars": [],
                "pedestrians": [],
                "moving_cars": [],
            }
        )
        return config
