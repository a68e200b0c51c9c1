"""A crash read from the semantic frame: the driving scenarios' termination, as a ``termination_fn``.

The scenarios end an episode when the ego's box touches another road user or leaves the road
(:class:`~sb3_uambrl.envs.driving_env.DrivingEnv`). The semantic view (eq. 28) draws the ego last, at a
fixed place, so a contact shows as an off-road, vehicle or pedestrian pixel right next to the ego's
pixels. :func:`semantic_crash` checks exactly that on the newest frame of a (virtual) next state,
the way MBPO hands its models each task's known termination function.

How often it flags real and predicted crashes and other steps, against the learned termination head:
docs/research/termination.md (``benchmarks/termination_detection.py``).

The gray values of the pedestrian and vehicle classes lie between road and ego, so a blurred ego edge
reads as contact: a blurrier model ends more virtual steps than it should (a pessimistic error). The
residual decoder keeps the ego crisp: its false-positive rate is below the rule's on real frames.

It sees crashes only: a successful arrival (x >= x_tar) is not in the frame, so a virtual rollout
does not end there (rollouts are a few steps long; real episodes still do).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch as th
import torch.nn.functional as F

from sb3_uambrl.envs.semantic_view import GRAY

#: classes whose contact with the ego ends an episode
CONTACT_CLASSES = ("off_road", "vehicle", "pedestrian")
_GRAYS = sorted(GRAY.values())  # class index = position in this list
_EGO = _GRAYS.index(GRAY["ego"])
_CLASS_INDEX = {name: _GRAYS.index(GRAY[name]) for name in CONTACT_CLASSES}


def _nearest_class(frames: th.Tensor) -> th.Tensor:
    """Index (into :data:`_GRAYS`) of each pixel's nearest semantic class."""
    grays = th.tensor(_GRAYS, dtype=th.float32, device=frames.device)
    return (frames.float().unsqueeze(-1) - grays).abs().argmin(dim=-1)


def semantic_crash(
    observations: Any,
    actions: th.Tensor,
    next_observations: Any,
    image_key: str = "image",
    contact_classes: Sequence[str] = CONTACT_CLASSES,
) -> th.Tensor:
    """``termination_fn`` of the driving scenarios: True where the newest frame of ``next_observations``
    shows an off-road, vehicle or pedestrian pixel in the 8-neighbourhood of the ego's pixels.

    :param observations: current states (unused; the ``termination_fn`` signature)
    :param actions: actions (unused)
    :param next_observations: ``(B, C, 64, 64)`` uint8-valued semantic frames (newest last) or a Dict
        batch holding them under ``image_key``
    :param image_key: the image's key in a Dict observation
    :param contact_classes: the classes whose contact counts (default all three; one of them scores
        the rule per kind of crash, ``benchmarks/termination_detection.py``)
    :return: ``(B,)`` bool tensor; a frame without ego pixels is not a crash
    """
    unknown = set(contact_classes) - set(CONTACT_CLASSES)
    if unknown or not contact_classes:
        raise ValueError(f"contact_classes must be a non-empty subset of {CONTACT_CLASSES}, got {contact_classes!r}")
    frames = next_observations[image_key] if isinstance(next_observations, dict) else next_observations
    classes = _nearest_class(frames[:, -1])  # (B, H, W), the newest frame
    ego = classes == _EGO
    contact = th.isin(classes, th.tensor([_CLASS_INDEX[name] for name in contact_classes], device=classes.device))
    near_ego = F.max_pool2d(ego.float().unsqueeze(1), kernel_size=3, stride=1, padding=1).squeeze(1) > 0
    return (near_ego & ~ego & contact).flatten(1).any(dim=1)
