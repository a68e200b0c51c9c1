"""Objective terms of the optimisation problem (paper Section V-B, eqs. (19)-(23)) and eq. (24).

* eq. (19): ``J = ω1·C_colli + ω2·C_jerk + ω3·C_lane``; eq. (24): ``r = b − J``.
* eqs. (20)-(21): ``C_colli = C_colli,f + C_colli,s``. As printed, eqs. (21a-b) grow with the
  distance to the obstacle, which would reward driving into it. They are implemented as
  potential-field risks that *fall* with the clearance ``d ≥ 0`` between the ego's footprint and the
  obstacle's: ``risk(d) = 2·sig(−d/σ)`` (sigmoid-normalised, 1 at contact, → 0 far away).
  The frontal term takes the nearest object ahead in the ego's lateral corridor; the side term
  takes the minimum clearance over the side objects j (left/right road boundaries, vehicles and
  pedestrians beside the ego), i.e. the maximum risk. On a crash ``C_colli ≥ 1``.
* eq. (22): ``C_jerk = |dΩ/dt|``, the magnitude of the time derivative of the yaw rate Ω
  (the printed term is signed; a cost must not reward one turning direction).
* eq. (23): ``C_lane = ((x_ego,lat − x_tar,lat) / (w/2))²``, the squared lateral offset from the
  target lane centre, normalised by half a lane width ``w`` so it is 1 on a lane line.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def collision_risk(clearance: float, scale: float) -> float:
    """Potential-field risk of eq. (21), falling with distance: ``2·sig(−d/σ)``, 1 at contact.

    :param clearance: gap d between the two footprints [m] (negative values count as contact)
    :param scale: decay length σ [m]
    """
    d = max(float(clearance), 0.0)
    return float(2.0 / (1.0 + np.exp(min(d / scale, 50.0))))


@dataclass
class Box:
    """Axis-aligned footprint in the highway-env road frame (x along the road, y to the right)."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float


def footprint(position: np.ndarray, heading: float, length: float, width: float) -> Box:
    """Axis-aligned bounding box of a rotated rectangle."""
    c, s = abs(np.cos(heading)), abs(np.sin(heading))
    hx = 0.5 * (length * c + width * s)
    hy = 0.5 * (length * s + width * c)
    return Box(position[0] - hx, position[0] + hx, position[1] - hy, position[1] + hy)


def frontal_and_side_clearance(
    ego: Box, others: list[Box], y_left: float, y_right: float
) -> tuple[float, float]:
    """Clearances used by eqs. (21a) and (21b).

    :param ego: the ego footprint
    :param others: footprints of vehicles and pedestrians
    :param y_left: highway-env y of the left road boundary
    :param y_right: highway-env y of the right road boundary
    :return: (gap to the nearest object ahead in the ego's corridor (inf if none),
        minimum lateral gap to the side objects: boundaries and objects beside the ego)
    """
    front = np.inf
    side = min(ego.y_min - y_left, y_right - ego.y_max)  # road boundaries
    for o in others:
        lateral_overlap = o.y_min < ego.y_max and o.y_max > ego.y_min
        longitudinal_overlap = o.x_min < ego.x_max and o.x_max > ego.x_min
        if lateral_overlap and longitudinal_overlap:
            return 0.0, 0.0  # contact
        if lateral_overlap and o.x_min >= ego.x_max:
            front = min(front, o.x_min - ego.x_max)
        elif longitudinal_overlap:
            side = min(side, max(o.y_min - ego.y_max, ego.y_min - o.y_max))
    return float(front), float(side)


@dataclass
class ObjectiveWeights:
    """Weights of eq. (19) and bias of eq. (24).

    :param w_colli: ω1, much larger than ω2 and ω3 (Section V-B)
    :param w_jerk: ω2 [per rad/s²]
    :param w_lane: ω3
    :param bias: b of eq. (24) (0.1 in the paper)
    :param front_scale: σ of the frontal risk [m]
    :param side_scale: σ of the side risk [m]
    """

    w_colli: float = 1.0
    w_jerk: float = 0.002
    w_lane: float = 0.02
    bias: float = 0.1
    front_scale: float = 2.5
    side_scale: float = 0.25


@dataclass
class ObjectiveTerms:
    """Cost terms of one control step (all reported in ``info``)."""

    cost_colli_front: float
    cost_colli_side: float
    cost_colli: float
    cost_jerk: float
    cost_lane: float
    objective: float
    reward: float


def objective_terms(
    weights: ObjectiveWeights,
    front_clearance: float,
    side_clearance: float,
    crashed: bool,
    yaw_acceleration: float,
    lateral_offset: float,
    lane_width: float,
) -> ObjectiveTerms:
    """Evaluate eqs. (19)-(24) for one control step.

    :param weights: ω1..ω3, b and the risk scales
    :param front_clearance: gap to the nearest obstacle ahead [m]
    :param side_clearance: minimum gap to side obstacles and road boundaries [m]
    :param crashed: whether the ego collided or left the road
    :param yaw_acceleration: dΩ/dt [rad/s²]
    :param lateral_offset: x_ego,lat − x_tar,lat [m]
    :param lane_width: lane width [m] (normalises eq. (23))
    """
    c_f = collision_risk(front_clearance, weights.front_scale) if np.isfinite(front_clearance) else 0.0  # (21a)
    c_s = collision_risk(side_clearance, weights.side_scale)  # eq. (21b)
    c_colli = c_f + c_s  # eq. (20)
    if crashed:
        c_colli = max(c_colli, 1.0)
    c_jerk = abs(float(yaw_acceleration))  # eq. (22): jerk = dΩ/dt
    c_lane = float((lateral_offset / (0.5 * lane_width)) ** 2)  # eq. (23)
    j = weights.w_colli * c_colli + weights.w_jerk * c_jerk + weights.w_lane * c_lane  # eq. (19)
    return ObjectiveTerms(c_f, c_s, c_colli, c_jerk, c_lane, j, weights.bias - j)  # eq. (24)
