"""The road of every scenario: a straight one-way multi-lane urban road (paper Section V-A, Fig. 3).

The road runs along the world x axis. highway-env's y axis points to the *right* of the driving
direction (screen coordinates), so lane 0 is the leftmost lane and a positive steering angle turns
right, matching the sign convention of eq. (29). :class:`RoadGeometry` converts to the
right-handed road frame used for the physical state (x forward, lateral positive to the *left*,
as in Fig. 8).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import LineType, StraightLane
from highway_env.road.road import Road, RoadNetwork


@dataclass(frozen=True)
class RoadGeometry:
    """Geometry of a straight road of ``lanes_count`` parallel lanes.

    :param lanes_count: number of lanes (2 in the paper's scenarios)
    :param lane_width: width of one lane [m]
    :param length: road length [m]; the road starts at x = 0
    """

    lanes_count: int = 2
    lane_width: float = 4.0
    length: float = 200.0

    @property
    def y_left(self) -> float:
        """highway-env y of the left road boundary [m]."""
        return -self.lane_width / 2.0

    @property
    def y_right(self) -> float:
        """highway-env y of the right road boundary [m]."""
        return (self.lanes_count - 0.5) * self.lane_width

    @property
    def y_center(self) -> float:
        """highway-env y of the road centreline [m]."""
        return 0.5 * (self.y_left + self.y_right)

    def lane_y(self, lane: int) -> float:
        """highway-env y of the centre of lane ``lane`` (0 = leftmost) [m]."""
        if not 0 <= lane < self.lanes_count:
            raise ValueError(f"lane {lane} outside 0..{self.lanes_count - 1}")
        return lane * self.lane_width

    def lateral(self, y: float) -> float:
        """Lateral position in the road frame: leftward offset from the centreline [m]."""
        return self.y_center - y

    def nearest_lane(self, y: float) -> int:
        """Index of the lane whose centre is closest to highway-env ``y``."""
        return int(np.clip(np.rint(y / self.lane_width), 0, self.lanes_count - 1))


def make_road(geometry: RoadGeometry, np_random: np.random.Generator) -> Road:
    """Build the highway-env :class:`Road` of a scenario.

    Outer edges are continuous lines (road boundaries), lines between lanes are striped.

    :param geometry: the road geometry
    :param np_random: the environment's random generator (shared with the road)
    :return: an empty road (no vehicles)
    """
    network = RoadNetwork()
    n = geometry.lanes_count
    for lane in range(n):
        left = LineType.CONTINUOUS_LINE if lane == 0 else LineType.STRIPED
        right = LineType.CONTINUOUS_LINE if lane == n - 1 else LineType.NONE
        y = geometry.lane_y(lane)
        network.add_lane(
            "start",
            "end",
            StraightLane(
                [0.0, y],
                [geometry.length, y],
                width=geometry.lane_width,
                line_types=(left, right),
                speed_limit=15.0,
            ),
        )
    return Road(network=network, np_random=np_random, record_history=False)
