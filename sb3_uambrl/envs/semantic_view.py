"""Semantic bird's-eye view of the ego's surroundings (paper Section V-D, eq. (28); Fig. 4c).

The paper feeds a 64×64 8-bit semantic image. Here it is rasterised directly with OpenCV polygon
fills in the ego frame (headless by construction, no pygame): the ego sits at the bottom middle,
the view is aligned with the ego's heading (a car-mounted camera), so the road ahead points up.
Each class has its own gray value (:data:`GRAY`); a colour palette (:data:`COLOUR`) renders the
same scene larger for videos.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

#: Gray value of each semantic class in the observation.
GRAY: dict[str, int] = {
    "off_road": 0,
    "road": 64,
    "lane_marking": 112,
    "boundary": 144,
    "vehicle": 176,
    "pedestrian": 208,
    "ego": 255,
}

#: RGB colour of each class in ``render_mode="rgb_array"`` frames.
COLOUR: dict[str, tuple[int, int, int]] = {
    "off_road": (96, 140, 80),
    "road": (90, 90, 95),
    "lane_marking": (240, 240, 240),
    "boundary": (250, 200, 40),
    "vehicle": (60, 110, 230),
    "pedestrian": (235, 60, 50),
    "ego": (60, 200, 80),
}

_SHIFT = 4  # sub-pixel bits of cv2 polygon coordinates
_ONE = 1 << _SHIFT


@dataclass
class Camera:
    """Top-down camera: maps world points (highway-env frame) to pixels.

    :param position: world point shown at pixel ``anchor`` [m]
    :param heading: world direction that points up in the image [rad]
    :param scale: pixels per metre
    :param size: (height, width) in pixels
    :param anchor: (column, row) pixel of ``position``
    """

    position: np.ndarray
    heading: float
    scale: float
    size: tuple[int, int]
    anchor: tuple[float, float]

    def to_pixels(self, points: np.ndarray) -> np.ndarray:
        """World (N, 2) points -> fixed-point (N, 2) int32 pixel coordinates for cv2."""
        d = np.asarray(points, dtype=np.float64) - self.position
        c, s = np.cos(self.heading), np.sin(self.heading)
        forward = d[:, 0] * c + d[:, 1] * s
        right = -d[:, 0] * s + d[:, 1] * c
        col = self.anchor[0] + self.scale * right
        row = self.anchor[1] - self.scale * forward
        return np.rint(np.stack([col, row], axis=1) * _ONE).astype(np.int32)


def rectangle(center: np.ndarray, heading: float, length: float, width: float) -> np.ndarray:
    """Corners (4, 2) of a rotated rectangle in the world frame."""
    c, s = np.cos(heading), np.sin(heading)
    hl, hw = 0.5 * length, 0.5 * width
    local = np.array([[-hl, -hw], [-hl, hw], [hl, hw], [hl, -hw]])
    return local @ np.array([[c, s], [-s, c]]) + center


@dataclass
class SceneObject:
    """Something to draw: a rotated rectangle with a semantic class."""

    cls: str
    position: np.ndarray
    heading: float
    length: float
    width: float


class SemanticView:
    """Rasteriser of the straight road, its markings and the objects on it.

    :param y_left: highway-env y of the left road boundary [m]
    :param y_right: highway-env y of the right road boundary [m]
    :param lane_lines_y: y of the striped lines between lanes [m]
    :param road_length: the road spans x in [0, road_length] [m]
    :param dash: (length, gap) of striped lane lines [m]
    """

    def __init__(
        self,
        y_left: float,
        y_right: float,
        lane_lines_y: list[float],
        road_length: float,
        dash: tuple[float, float] = (3.0, 4.5),
    ) -> None:
        self.y_left = y_left
        self.y_right = y_right
        self.lane_lines_y = list(lane_lines_y)
        self.road_length = road_length
        self.dash = dash

    def draw(
        self,
        camera: Camera,
        objects: list[SceneObject],
        palette: dict[str, int] | dict[str, tuple[int, int, int]] = GRAY,
        view_radius: float | None = None,
    ) -> np.ndarray:
        """Rasterise the scene.

        :param camera: the camera
        :param objects: objects to draw, painted in order (later ones on top)
        :param palette: :data:`GRAY` (one channel) or :data:`COLOUR` (RGB)
        :param view_radius: only road within this distance of the camera is drawn [m]
            (default: the image diagonal)
        :return: (H, W) uint8 for a gray palette, (H, W, 3) uint8 for a colour one
        """
        h, w = camera.size
        colour = isinstance(palette["road"], tuple)
        img = np.empty((h, w, 3) if colour else (h, w), dtype=np.uint8)
        img[...] = palette["off_road"]
        radius = view_radius if view_radius is not None else np.hypot(h, w) / camera.scale + 1.0
        x0 = max(camera.position[0] - radius, 0.0)
        x1 = min(camera.position[0] + radius, self.road_length)
        thickness = max(1, int(round(0.25 * camera.scale)))  # lines: 1 px at 64x64
        if x1 > x0:
            road = np.array([[x0, self.y_left], [x1, self.y_left], [x1, self.y_right], [x0, self.y_right]])
            cv2.fillPoly(img, [camera.to_pixels(road)], palette["road"], cv2.LINE_8, _SHIFT)
            period = self.dash[0] + self.dash[1]
            starts = np.arange(int(np.floor(x0 / period)), int(np.ceil(x1 / period))) * period
            a, b = np.maximum(starts, x0), np.minimum(starts + self.dash[0], x1)
            a, b = a[b > a], b[b > a]
            # all striped dashes, then the two continuous road boundaries, in one transform
            segments = [[[ai, y], [bi, y]] for y in self.lane_lines_y for ai, bi in zip(a, b)]
            segments += [[[x0, y], [x1, y]] for y in (self.y_left, self.y_right)]
            pixels = camera.to_pixels(np.asarray(segments, dtype=np.float64).reshape(-1, 2)).reshape(-1, 2, 2)
            n_dashes = len(pixels) - 2
            for index, (p, q) in enumerate(pixels):
                value = palette["lane_marking"] if index < n_dashes else palette["boundary"]
                cv2.line(img, tuple(p), tuple(q), value, thickness, cv2.LINE_8, _SHIFT)
        if objects:
            corners = np.stack([rectangle(o.position, o.heading, o.length, o.width) for o in objects])
            pixels = camera.to_pixels(corners.reshape(-1, 2)).reshape(-1, 4, 2)
            for cls in ("vehicle", "pedestrian", "ego"):  # later classes painted on top
                polygons = [p for p, o in zip(pixels, objects) if o.cls == cls]
                if polygons:
                    cv2.fillPoly(img, polygons, palette[cls], cv2.LINE_8, _SHIFT)
        return img
