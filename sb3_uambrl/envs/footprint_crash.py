"""A virtual crash from geometry: the ego's footprint at its predicted pose against the rollout's start (ours).

The scenarios end an episode when the ego's box touches another road user or a road edge
(:class:`~sb3_uambrl.envs.driving_env.DrivingEnv`). A virtual step knows the rollout's real start frame
(eq. (28)'s view, where every obstacle is visible because the ego is not yet touching it) and the
predicted ego pose ``[yaw, lateral position]`` after ``steps`` steps, at the PI controller's speed
(eq. (30)). :class:`FootprintCrash` places the ego's rectangle at that pose in the start frame's pixel
coordinates and tests it, exactly (separating axes), against every vehicle and pedestrian pixel taken as
a square of the pixel's size: a pixel is painted where its centre lies inside an object, so the square
is the object's extent to within half a pixel either way. The road edges are straight lines of the
scenario, so leaving the road is tested on the footprint's corners in the road frame, as the env does.

Where the observation holds the road users' exact boxes (the env's ``road_users`` key, ``config["road_users"] > 0``),
the footprint is tested against those boxes instead (separating axes of two rectangles), each moved along its start
velocity for the rollout's elapsed time, so a walking pedestrian is where it will be. The view's 0.4 m pixels place
an edge to within 0.2 m, and trained drivers pass parked cars closer than that (docs/driving_efficiency.md); the boxes
are exact. A driving stack's perception gives such an object list; the policy and the ensemble do not read it.

Reading the newest frame instead (:func:`~sb3_uambrl.envs.semantic_crash.semantic_crash`) cannot see a
contact: the ego is painted over whatever it overlaps, so a gap under one pixel and an overlap look the
same. Without the boxes, moving road users are where the start frame shows them (a few steps of a pedestrian's
walk).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch as th

from sb3_uambrl.envs.semantic_view import GRAY

#: the kinds of contact that end an episode, as :meth:`FootprintCrash.contacts` names them
CONTACT_CLASSES = ("off_road", "vehicle", "pedestrian")
#: one row of the env's ``road_users`` key, in the road frame relative to the ego's centre (forward, lateral left
#: positive): present (1; 0 pads a row), pedestrian (1) or vehicle (0), centre [m], yaw [rad], length and width [m],
#: velocity [m/s]
ROAD_USER_COLUMNS = (
    "present",
    "pedestrian",
    "forward",
    "lateral",
    "yaw",
    "length",
    "width",
    "forward_velocity",
    "lateral_velocity",
)
_OBSTACLE_GRAYS = {"vehicle": GRAY["vehicle"], "pedestrian": GRAY["pedestrian"]}


@dataclass(frozen=True)
class FootprintCrash:
    """``termination_fn`` of the driving scenarios (``termination_fn="footprint_crash"``, the env's
    :meth:`~sb3_uambrl.envs.driving_env.DrivingEnv.footprint_crash`).

    :param scale: pixels per metre of the semantic view (``view_scale``)
    :param anchor: ``(column, row)`` pixel of the ego's centre
    :param forward_step: metres the ego advances along the road per env step
    :param ego_length: the ego's length [m]
    :param ego_width: the ego's width [m]
    :param road_left: lateral position of the left road edge (road frame, left positive) [m]
    :param road_right: lateral position of the right road edge [m]
    :param image_key: the frame's key in the Dict observation
    :param physical_key: the physical state's key; its newest ``physical_size`` entries are
        ``[yaw, lateral position, ...]``
    :param physical_size: entries of one physical state (a frame stack concatenates them)
    :param margin: metres added around the ego's box on every side against road users (not the road edges)
    :param road_users_key: the key of the road users' boxes (rows of
        :data:`ROAD_USER_COLUMNS`); None tests the start frame's pixels
    :param step_time: seconds per env step, over which the road users move at their start velocity
    """

    scale: float
    anchor: tuple[float, float]
    forward_step: float
    ego_length: float
    ego_width: float
    road_left: float
    road_right: float
    image_key: str = "image"
    physical_key: str = "physical"
    physical_size: int = 3
    margin: float = 0.0
    road_users_key: str | None = None
    step_time: float = 0.05

    #: rollouts pass the rollout's real start states and the steps since them (``start=``, ``steps=``)
    reads_rollout_start = True

    def __call__(self, observations: Any, actions: Any, next_observations: Any, start: Any = None, steps: int = 1) -> th.Tensor:
        """``(B,)`` bool: the ego at ``next_observations``' pose touches a road user or a road edge.

        :param observations: current states; the start frame when ``start`` is None (one step)
        :param actions: actions (unused; the ``termination_fn`` signature)
        :param next_observations: (predicted) next states, whose physical state sets the pose
        :param start: the rollout's real start states, ``steps`` steps before ``next_observations``
        :param steps: env steps from ``start`` to ``next_observations``
        """
        contacts = self.contacts(observations if start is None else start, next_observations, steps)
        return contacts["off_road"] | contacts["vehicle"] | contacts["pedestrian"]

    @property
    def carried_keys(self) -> tuple[str, ...]:
        """Observation keys the rule reads at the rollout's start and no model predicts: a virtual state carries
        the start's value (:class:`~sb3_uambrl.models.ImageEnsembleModel`'s ``carried_keys``)."""
        return (self.road_users_key,) if self.road_users_key else ()

    def _pose(self, observations: Any, n: int) -> tuple[th.Tensor, th.Tensor]:
        physical = observations[self.physical_key].reshape(n, -1)[:, -self.physical_size :].float()
        return physical[:, 0], physical[:, 1]

    def contacts(self, start: Any, next_observations: Any, steps: int) -> dict[str, th.Tensor]:
        """Per kind of contact (:data:`CONTACT_CLASSES`), ``(B,)`` bool."""
        n = len(start[self.physical_key])
        yaw0, lateral0 = self._pose(start, n)
        yaw1, lateral1 = self._pose(next_observations, n)
        half_length, half_width = 0.5 * self.ego_length, 0.5 * self.ego_width
        # leaving the road: the footprint's corners in the road frame, as the env tests its box
        reach = half_length * th.sin(yaw1).abs() + half_width * th.cos(yaw1).abs()
        half_length, half_width = half_length + self.margin, half_width + self.margin
        off_road = (lateral1 + reach >= self.road_left) | (lateral1 - reach <= self.road_right)
        forward, lateral = steps * self.forward_step, lateral1 - lateral0
        if self.road_users_key is not None:
            touching = self._box_contacts(
                start[self.road_users_key].float(), forward, lateral, yaw1, half_length, half_width, steps
            )
            return {"off_road": off_road, **touching}
        # the ego's centre and axes at the new pose, in the start frame's pixels (column, row)
        frames = start[self.image_key][:, -1].float()  # (B, H, W), the newest start frame
        height, width = frames.shape[1:]
        c0, s0 = th.cos(yaw0), th.sin(yaw0)
        centre_col = self.anchor[0] + self.scale * (forward * s0 - lateral * c0)
        centre_row = self.anchor[1] - self.scale * (forward * c0 + lateral * s0)
        turn = yaw1 - yaw0
        ahead = th.stack([-th.sin(turn), -th.cos(turn)], dim=-1)  # (B, 2): the ego's forward axis in pixels
        right = th.stack([th.cos(turn), -th.sin(turn)], dim=-1)
        a, b, h = self.scale * half_length, self.scale * half_width, 0.5  # half extents in pixels
        cols = th.arange(width, dtype=th.float32, device=frames.device).view(1, 1, width)
        rows = th.arange(height, dtype=th.float32, device=frames.device).view(1, height, 1)
        d_col = cols - centre_col.view(n, 1, 1)
        d_row = rows - centre_row.view(n, 1, 1)

        def axis(vector: th.Tensor, i: int) -> th.Tensor:
            return vector[:, i].view(n, 1, 1)

        # separating axes of a rotated rectangle and an axis-aligned square: the two image axes, the ego's two
        overlap = (
            (d_col.abs() <= h + a * axis(ahead, 0).abs() + b * axis(right, 0).abs())
            & (d_row.abs() <= h + a * axis(ahead, 1).abs() + b * axis(right, 1).abs())
            & ((d_col * axis(ahead, 0) + d_row * axis(ahead, 1)).abs() <= a + h * (axis(ahead, 0).abs() + axis(ahead, 1).abs()))
            & ((d_col * axis(right, 0) + d_row * axis(right, 1)).abs() <= b + h * (axis(right, 0).abs() + axis(right, 1).abs()))
        )
        out = {"off_road": off_road}
        for name, gray in _OBSTACLE_GRAYS.items():
            out[name] = (overlap & ((frames - gray).abs() < 16)).flatten(1).any(dim=1)
        return out

    def _box_contacts(
        self,
        users: th.Tensor,
        forward: float,
        lateral: th.Tensor,
        yaw: th.Tensor,
        half_length: float,
        half_width: float,
        steps: int,
    ) -> dict[str, th.Tensor]:
        """Vehicle and pedestrian contacts of the ego's box at ``(forward, lateral, yaw)`` (road frame, from the
        start's centre) against the start's road-user rows ``(B, n, 9)``, moved ``steps`` env steps along their
        velocities: separating axes of two rectangles (touching counts)."""
        users = users[..., -len(ROAD_USER_COLUMNS) :]  # a frame stack appends each step's columns: the newest
        elapsed = steps * self.step_time
        ego_centre = th.stack([th.full_like(lateral, forward), lateral], -1)[:, None]  # (B, 1, 2)
        offset = users[..., 2:4] + elapsed * users[..., 7:9] - ego_centre  # (B, n, 2): the other's centre from the ego's

        def axes(angle: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
            along = th.stack([th.cos(angle), th.sin(angle)], -1)
            return along, th.stack([-along[..., 1], along[..., 0]], -1)

        ego_along, ego_across = axes(yaw[:, None])  # (B, 1, 2)
        other_along, other_across = axes(users[..., 4])  # (B, n, 2)
        other_length, other_width = 0.5 * users[..., 5], 0.5 * users[..., 6]

        def dot(a: th.Tensor, b: th.Tensor) -> th.Tensor:
            return (a * b).sum(-1)

        separated = th.zeros(offset.shape[:2], dtype=th.bool, device=offset.device)
        for axis in (ego_along, ego_across, other_along, other_across):  # separating axes: both boxes' edges
            reach = (
                half_length * dot(ego_along, axis).abs()
                + half_width * dot(ego_across, axis).abs()
                + other_length * dot(other_along, axis).abs()
                + other_width * dot(other_across, axis).abs()
            )
            separated |= dot(offset, axis).abs() > reach
        touching = ~separated & (users[..., 0] > 0.5)  # padding rows have present = 0
        pedestrian = users[..., 1] > 0.5
        return {"vehicle": (touching & ~pedestrian).any(1), "pedestrian": (touching & pedestrian).any(1)}
