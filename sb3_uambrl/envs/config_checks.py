"""Checks of a driving scenario's configuration: every key's type, finiteness and range.

:meth:`UrbanDrivingEnv.configure` runs :func:`validate_config` on the merged configuration before it
replaces the current one, so a rejected config raises a :class:`ValueError` that names the key and
leaves the env as it was (at ``make``, ``configure`` and ``reset(options={"config": ...})``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def _is_integer(value: Any) -> bool:
    return _is_number(value) and math.isfinite(value) and int(value) == value


def _fail(key: str, requirement: str, value: Any) -> None:
    raise ValueError(f"config[{key!r}] must be {requirement}, got {value!r}")


def _number(key: str, value: Any, low: float | None = None, strict: bool = False, high: float | None = None) -> None:
    bounds = ""
    if low is not None:
        bounds = f" {'>' if strict else '>='} {low:g}"
    if high is not None:
        bounds += f"{' and' if bounds else ''} <= {high:g}"
    requirement = f"a finite number{bounds}"
    if not _is_number(value) or not math.isfinite(value):
        _fail(key, requirement, value)
    if low is not None and (value <= low if strict else value < low):
        _fail(key, requirement, value)
    if high is not None and value > high:
        _fail(key, requirement, value)


def _integer(key: str, value: Any, low: int) -> None:
    if not _is_integer(value) or value < low:
        _fail(key, f"an integer >= {low}", value)


def _lane(key: str, value: Any, lanes_count: int) -> None:
    if not _is_integer(value) or not 0 <= value < lanes_count:
        _fail(key, f"a lane index in 0..{lanes_count - 1}", value)


def _records(key: str, value: Any, fields: dict[str, Callable[[str, Any], None]], required: set[str]) -> None:
    """A list of dicts with known fields (pedestrians, moving cars)."""
    if not isinstance(value, (list, tuple)):
        _fail(key, "a list", value)
    for index, record in enumerate(value):
        if not isinstance(record, dict) or not required <= set(record) or set(record) - set(fields):
            _fail(f"{key}[{index}]", f"a dict with keys {sorted(required)} (optional: {sorted(set(fields) - required)})", record)
        for field, check in fields.items():
            if field in record:
                check(f"{key}[{index}][{field!r}]", record[field])


#: keys that must be finite numbers: (low, strict, high); None = unbounded
NUMBERS: dict[str, tuple[float | None, bool, float | None]] = {
    "simulation_frequency": (0, True, None),
    "policy_frequency": (0, True, None),
    "duration": (0, True, None),
    "lane_width": (0, True, None),
    "road_length": (0, True, None),
    "x_tar": (0, True, None),
    "ego_x": (0, False, None),
    "initial_speed": (0, False, None),
    "steering_max": (0, True, math.pi / 2),
    "target_speed": (0, True, None),
    "kp": (0, False, None),
    "ki": (0, False, None),
    "max_acceleration": (0, True, None),
    "pedestrian_sidewalk": (0, False, None),
    "w_colli": (0, False, None),
    "w_jerk": (0, False, None),
    "w_lane": (0, False, None),
    "reward_bias": (None, False, None),
    "front_risk_scale": (0, True, None),
    "side_risk_scale": (0, True, None),
    "crash_cost": (0, False, None),
    "success_reward": (0, False, None),
    "view_scale": (0, True, None),
    "view_behind": (0, False, None),
    "render_scale": (0, True, None),
}
#: keys that must be integers >= the bound
INTEGERS = {"lanes_count": 1, "image_size": 8, "render_size": 8, "road_users": 0}


def validate_config(c: dict[str, Any]) -> None:
    """Raise :class:`ValueError` naming the first key of ``c`` whose value is invalid.

    :param c: a complete configuration (``default_config()`` merged with the user's keys)
    """
    for key, (low, strict, high) in NUMBERS.items():
        _number(key, c[key], low, strict, high)
    for key, low in INTEGERS.items():
        _integer(key, c[key], low)
    sim, pol = c["simulation_frequency"], c["policy_frequency"]
    if not (_is_integer(sim) and _is_integer(pol) and int(sim) % int(pol) == 0):
        _fail("simulation_frequency", f"an integer multiple of policy_frequency ({pol!r})", sim)
    if not c["ego_x"] < c["x_tar"] <= c["road_length"]:
        _fail("x_tar", f"in (ego_x, road_length] = ({c['ego_x']!r}, {c['road_length']!r}]", c["x_tar"])
    if not isinstance(c["image_only"], (bool, np.bool_)):
        _fail("image_only", "True or False", c["image_only"])
    if c["image_only"] and c["road_users"]:
        _fail("road_users", "0 with image_only=True (the road users' boxes are a key of the Dict observation)", c["road_users"])
    lanes = int(c["lanes_count"])
    _lane("ego_lane", c["ego_lane"], lanes)
    if c["target_lane"] is not None:
        _lane("target_lane", c["target_lane"], lanes)
    cars = c["stationary_cars"]
    if not isinstance(cars, (list, tuple)):
        _fail("stationary_cars", "a list of [x, lane] pairs", cars)
    for index, car in enumerate(cars):
        if not isinstance(car, (list, tuple)) or len(car) != 2:
            _fail(f"stationary_cars[{index}]", "an [x, lane] pair", car)
        _number(f"stationary_cars[{index}] x", car[0])
        _lane(f"stationary_cars[{index}] lane", car[1], lanes)
    _records(
        "pedestrians",
        c["pedestrians"],
        {
            "x": lambda k, v: _number(k, v),
            "half_length": lambda k, v: _number(k, v, 0, strict=True),
            "max_speed": lambda k, v: _number(k, v, 0, strict=True),
        },
        required={"x"},
    )
    _records(
        "moving_cars",
        c["moving_cars"],
        {
            "x": lambda k, v: _number(k, v),
            "lane": lambda k, v: _lane(k, v, lanes),
            "speed": lambda k, v: _number(k, v, 0),
        },
        required={"x", "lane", "speed"},
    )
