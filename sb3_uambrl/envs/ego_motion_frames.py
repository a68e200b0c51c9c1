"""Virtual frames drawn from the start frame and the predicted ego motion (ours, ``virtual_image="ego_motion"``).

The semantic view (eq. 28) is a camera fixed to the ego: the ego's pixels never move, the world moves
under it. Over a rollout of a few steps the parked cars, the road and its edges do not move in the world,
so the next frame is the start frame seen from the ego's next pose: shifted by the distance driven and
turned by the yaw change. :class:`EgoMotionFrames` draws exactly that from the rollout's (real) start
frame and the model's predicted physical state ``[yaw, lateral position, lateral velocity]``:

* forward: ``steps * forward_step`` along the road (the PI controller of eq. (30) holds the target speed,
  so ``forward_step = target_speed / policy_frequency``; 1 px per step at the scenarios' defaults);
* lateral and yaw: the predicted physical state against the start state's;
* each output pixel takes the start pixel it sees (nearest, so the classes stay exact), with the ego's
  own pixels taken out first and drawn back at their fixed place; rows that come into view repeat the
  edge row (the road goes on).

It is warped from the rollout's start, not step by step, so sub-pixel motion adds up instead of being
rounded away at every step. What it cannot know: moving road users (a pedestrian stays where it stood)
and things beyond the start frame. The termination rule (:func:`~sb3_uambrl.envs.semantic_crash.semantic_crash`)
reads these frames, so a virtual step into a parked car shows the contact, where a held frame hides it
and a decoded frame blurs it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch as th
import torch.nn.functional as F

from sb3_uambrl.envs.semantic_view import GRAY


@dataclass(frozen=True)
class EgoMotionFrames:
    """The ego-motion frame rule of a driving env (:meth:`UrbanDrivingEnv.ego_motion_frames`).

    :param scale: pixels per metre of the semantic view (``view_scale``)
    :param anchor: ``(column, row)`` pixel of the ego's centre
    :param forward_step: metres the ego advances along the road per env step
    :param image_key: the frame's key in the Dict observation
    :param physical_key: the physical state's key; its newest ``physical_size`` entries are
        ``[yaw, lateral position, ...]`` (road frame, left positive)
    :param physical_size: entries of one physical state (a frame stack concatenates them)
    """

    scale: float
    anchor: tuple[float, float]
    forward_step: float
    image_key: str = "image"
    physical_key: str = "physical"
    physical_size: int = 3

    #: the termination rule reads these frames (they show a contact sharply)
    termination_reads_them = True

    def check_space(self, observation_space: Any) -> None:
        """Raise :class:`ValueError` unless the observation is a Dict with this rule's two keys."""
        keys = getattr(observation_space, "spaces", {})
        if self.image_key not in keys or self.physical_key not in keys:
            raise ValueError(
                f"virtual_image='ego_motion' needs a Dict observation with {self.image_key!r} and "
                f"{self.physical_key!r} keys (the driving envs'), got {observation_space}"
            )

    def __call__(
        self,
        model: Any,
        start: dict[str, th.Tensor],
        observations: dict[str, th.Tensor],
        next_observations: dict[str, th.Tensor],
        steps: int,
    ) -> dict[str, th.Tensor]:
        """``next_observations`` with its newest frame the start frame seen from its predicted pose.

        :param model: the ensemble (unused; the frame-rule signature)
        :param start: the rollout's real start states (a Dict batch), ``steps`` steps before ``next_observations``
        :param observations: the current states (a frame stack shifts from them)
        :param next_observations: predicted next states, whose physical state sets the pose
        :param steps: env steps from ``start`` to ``next_observations``
        """
        frames = start[self.image_key]
        newest = frames[:, -1].float()  # (B, H, W)
        pose0 = start[self.physical_key].reshape(len(newest), -1)[:, -self.physical_size :].float()
        pose1 = next_observations[self.physical_key].reshape(len(newest), -1)[:, -self.physical_size :].float()
        warped = self.warp(newest, pose0[:, 0], pose0[:, 1], pose1[:, 0], pose1[:, 1], steps * self.forward_step)
        current = observations[self.image_key]
        moved = dict(next_observations)
        moved[self.image_key] = th.cat([current[:, 1:].float(), warped[:, None]], dim=1).to(
            next_observations[self.image_key].dtype
        )
        return moved

    def warp(
        self, frames: th.Tensor, yaw0: th.Tensor, lateral0: th.Tensor, yaw1: th.Tensor, lateral1: th.Tensor, forward: float
    ) -> th.Tensor:
        """``(B, H, W)`` frames seen from the pose ``(forward, lateral1, yaw1)`` instead of ``(0, lateral0, yaw0)``."""
        n, height, width = frames.shape
        ego = frames > (GRAY["pedestrian"] + GRAY["ego"]) / 2  # the ego's fixed pixels
        world = th.where(ego, th.full_like(frames, GRAY["road"]), frames)
        rows = th.arange(height, dtype=th.float32, device=frames.device).view(1, height, 1)
        cols = th.arange(width, dtype=th.float32, device=frames.device).view(1, 1, width)
        ahead = (self.anchor[1] - rows) / self.scale  # camera frame of the new pose [m]
        right = (cols - self.anchor[0]) / self.scale
        c1, s1 = th.cos(yaw1).view(n, 1, 1), th.sin(yaw1).view(n, 1, 1)
        c0, s0 = th.cos(yaw0).view(n, 1, 1), th.sin(yaw0).view(n, 1, 1)
        # road frame (x forward, l left): ego forward = (cos yaw, sin yaw), ego right = (sin yaw, -cos yaw)
        x = forward + ahead * c1 + right * s1
        lateral = (lateral1 - lateral0).view(n, 1, 1) + ahead * s1 - right * c1
        col0 = self.anchor[0] + self.scale * (x * s0 - lateral * c0)
        row0 = self.anchor[1] - self.scale * (x * c0 + lateral * s0)
        grid = th.stack([2 * col0 / (width - 1) - 1, 2 * row0 / (height - 1) - 1], dim=-1)
        seen = F.grid_sample(world[:, None], grid, mode="nearest", padding_mode="border", align_corners=True)[:, 0]
        return th.where(ego, th.full_like(frames, GRAY["ego"]), seen)
