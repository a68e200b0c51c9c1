"""Objective terms of the optimisation problem (paper Section V-B, eqs. (19)-(23)) and eq. (24).

* eq. (19): ``J = ω1·C_colli + ω2·C_jerk + ω3·C_lane``; eq. (24): ``r = b − J``.
* eqs. (20)-(21): ``C_colli = C_colli,f + C_colli,s``. As printed, eqs. (21a-b) grow with the
  distance to the obstacle, which would reward driving into it. They are implemented as
  potential-field risks that *fall* with the clearance ``d ≥ 0`` between the ego's footprint and the
  obstacle's: ``risk(d) = 2·sig(−d/σ)`` (sigmoid-normalised, 1 at contact, → 0 far away).
  The frontal term takes the nearest object ahead in the ego's lateral corridor; the side term
  takes the minimum clearance over the side objects j (left/right road boundaries, vehicles and
  pedestrians beside the ego), i.e. the maximum risk.
* Crash (the paper: collision "should serve as a hard constraint", so ω1 ≫ ω2, ω3): on the step
  of a collision or of leaving the road ``C_colli = crash_cost`` (500 by default, so that step's
  J is ω1·500 = 20). The paper gives no value; with a crash costing only the contact risk (≤ 2,
  one terminal step) an early crash outscored a long successful drive.
* Weights (paper: only b = 0.1 and ω1 ≫ ω2, ω3): ω1 = 0.04, ω2 = 0.0005, ω3 = 0.005. With the
  risk ≤ 2 off a crash, ``ω1·C_colli ≤ 0.08 < b``, and jerk and lane add ≈ 0.01 at most on the
  reference drives, so a step that does not crash earns ``r ≈ [0, b]``: driving on is never worse
  than crashing, a later crash scores above an earlier one, and risk, jerk and lane offset still
  rank drives that do not crash. ``benchmarks/reward_ranking.py`` checks this ranking on all four
  scenarios (docs/scenarios.md quotes it).
* Success (paper silent): the step that reaches ``x_tar`` earns ``success_reward`` on top of
  eq. (24), ``r = b − J + success_reward`` (5 by default, above ``b/(1−γ) ≈ 3.3``, the value of
  driving on forever at the bias): without it, ending an episode at the target forfeits the
  bias the agent would collect by driving on, so success would rank below delaying it.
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


def rectangle(position: np.ndarray, heading: float, length: float, width: float) -> np.ndarray:
    """The four corners (4, 2) of a vehicle's footprint in the highway-env road frame."""
    c, s = np.cos(heading), np.sin(heading)
    along, across = np.array([c, s]) * 0.5 * length, np.array([-s, c]) * 0.5 * width
    return np.array(position, dtype=float) + np.array([along + across, along - across, -along - across, -along + across])


def _overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test of two convex quadrilaterals (corner arrays)."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([-edges[:, 1], edges[:, 0]], axis=1)
        pa, pb = a @ normals.T, b @ normals.T
        if np.any((pa.max(0) < pb.min(0)) | (pb.max(0) < pa.min(0))):
            return False
    return True


def _points_to_edges(points: np.ndarray, poly: np.ndarray) -> float:
    """Smallest distance from any of ``points`` to any edge of ``poly``."""
    start = poly
    edge = np.roll(poly, -1, axis=0) - poly
    rel = points[:, None, :] - start[None]
    t = np.clip(np.einsum("pek,ek->pe", rel, edge) / np.einsum("ek,ek->e", edge, edge), 0.0, 1.0)
    return float(np.sqrt(((rel - t[..., None] * edge[None]) ** 2).sum(-1)).min())


def clearance(a: np.ndarray, b: np.ndarray) -> float:
    """Gap between two footprints (corner arrays): 0 when they touch or overlap."""
    if _overlap(a, b):
        return 0.0
    return min(_points_to_edges(a, b), _points_to_edges(b, a))


def frontal_and_side_clearance(ego: np.ndarray, others: list[np.ndarray], y_left: float, y_right: float) -> tuple[float, float]:
    """Clearances used by eqs. (21a) and (21b), from the exact (rotated) footprints.

    An object is *frontal* when its lateral extent overlaps the ego's (its corridor) and it lies
    ahead; it is a *side* object when its longitudinal extent overlaps the ego's. The gaps are
    exact distances between the rotated rectangles: an axis-aligned box of a car turned by
    0.33 rad is 0.8 m wider than the car, which counted lane changes past a parked car as contact.

    :param ego: corners of the ego footprint (:func:`rectangle`)
    :param others: corners of the vehicles' and pedestrians' footprints
    :param y_left: highway-env y of the left road boundary
    :param y_right: highway-env y of the right road boundary
    :return: (gap to the nearest object ahead in the ego's corridor (inf if none),
        minimum gap to the side objects: boundaries and objects beside the ego)
    """
    ex0, ey0 = ego.min(0)
    ex1, ey1 = ego.max(0)
    front = np.inf
    side = min(ey0 - y_left, y_right - ey1)  # road boundaries
    for o in others:
        ox0, oy0 = o.min(0)
        ox1, oy1 = o.max(0)
        lateral_overlap = oy0 < ey1 and oy1 > ey0
        longitudinal_overlap = ox0 < ex1 and ox1 > ex0
        if not (lateral_overlap or longitudinal_overlap):
            continue
        gap = clearance(ego, o)
        if gap == 0.0:
            return 0.0, 0.0  # contact
        if lateral_overlap and ox0 >= ex1 - 1e-9:
            front = min(front, gap)
        elif longitudinal_overlap or lateral_overlap:
            side = min(side, gap)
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
    :param crash_cost: C_colli on a crash step (collision or leaving the road)
    :param success_reward: added to ``b − J`` on the step that reaches x_tar (paper silent)
    """

    w_colli: float = 0.04
    w_jerk: float = 0.0005
    w_lane: float = 0.005
    bias: float = 0.1
    front_scale: float = 2.5
    side_scale: float = 0.25
    crash_cost: float = 500.0
    success_reward: float = 5.0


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
    success: bool,
    yaw_acceleration: float,
    lateral_offset: float,
    lane_width: float,
) -> ObjectiveTerms:
    """Evaluate eqs. (19)-(24) for one control step.

    :param weights: ω1..ω3, b and the risk scales
    :param front_clearance: gap to the nearest obstacle ahead [m]
    :param side_clearance: minimum gap to side obstacles and road boundaries [m]
    :param crashed: whether the ego collided or left the road
    :param success: whether the ego reached x_tar on this step
    :param yaw_acceleration: dΩ/dt [rad/s²]
    :param lateral_offset: x_ego,lat − x_tar,lat [m]
    :param lane_width: lane width [m] (normalises eq. (23))
    """
    c_f = collision_risk(front_clearance, weights.front_scale) if np.isfinite(front_clearance) else 0.0  # (21a)
    c_s = collision_risk(side_clearance, weights.side_scale)  # eq. (21b)
    c_colli = c_f + c_s  # eq. (20)
    if crashed:
        c_colli = weights.crash_cost  # the near-hard constraint of Sec. V-B
    c_jerk = abs(float(yaw_acceleration))  # eq. (22): jerk = dΩ/dt
    c_lane = float((lateral_offset / (0.5 * lane_width)) ** 2)  # eq. (23)
    j = weights.w_colli * c_colli + weights.w_jerk * c_jerk + weights.w_lane * c_lane  # eq. (19)
    reward = weights.bias - j + (weights.success_reward if success else 0.0)  # eq. (24) + success
    return ObjectiveTerms(c_f, c_s, c_colli, c_jerk, c_lane, j, reward)
