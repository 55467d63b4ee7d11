"""The top-down camera ``BEV``: highway-env's own render, world-fixed or ego-centred and heading-up.

``view="ego"`` (default). The image is centred on the ego and turned with it: the ego is drawn at
``centering`` (fractions of width, height; default (0.5, 0.8): bottom centre) looking up. A point at
``forward`` / ``left`` metres in the ego frame (``Object.box.center``) projects to

    u = u0 - left * s,   v = v0 - forward * s,   (u0, v0) = (centering[0] * W, centering[1] * H)

with s = ``pixels_per_metre``. The defaults (160 x 352 px at 5 px/m) show 56 m ahead, 14 m behind and
±16 m to each side, so at a 128 px encoder input a car (5 m) is about 9 px long at any distance, and road
curvature, the lead vehicle and the neighbouring lanes are in view. highway-env renders a world-aligned
square around the ego big enough for every heading; it is rotated and cropped with one affine warp
(bilinear). Boxes come from the vehicles' rectangles through the same transform: exact up to the
renderer's truncation of vehicle centres to whole pixels (< 1 px).

``view="world"``. The highway-env render itself, north-up and world-aligned (not rotated with the ego):
image x = highway-env x, image y = highway-env y; ``u = (x - ox) * s``, ``v = (y - oy) * s`` with (ox, oy)
the view origin logged per frame as ``extras.bev_origin`` (highway-env coordinates, metres). Boxes use the
renderer's own transform (vehicle centres truncated to whole pixels, headings under 2° drawn unrotated).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

VIEWS = ("ego", "world")
ROAD_GREY = (100, 100, 100)  # highway-env's background colour, for pixels outside its render


class BevView:
    """The camera of one :class:`~workbench.sim.highway.SimConfig`: highway-env's viewer settings, the image
    of the current state, and the pixel box of a road object in it."""

    def __init__(self, view: str, width: int, height: int, pixels_per_metre: float, centering: tuple[float, float]):
        self.view = view
        self.width, self.height = int(width), int(height)
        self.scale = float(pixels_per_metre)
        self.centering = (float(centering[0]), float(centering[1]))
        if view == "ego":
            cx, cy = self.centering[0] * self.width, self.centering[1] * self.height
            reach_px = math.hypot(max(cx, self.width - cx), max(cy, self.height - cy))
            self.render_px = 2 * math.ceil(reach_px) + 2  # square, even: the ego is drawn at its exact centre

    def env_config(self) -> dict[str, Any]:
        """highway-env's screen settings for this view."""
        if self.view == "world":
            return {"screen_width": self.width, "screen_height": self.height, "scaling": self.scale,
                    "centering_position": list(self.centering)}
        return {"screen_width": self.render_px, "screen_height": self.render_px, "scaling": self.scale,
                "centering_position": [0.5, 0.5]}

    def image(self, env: Any, surface_rgb: np.ndarray) -> np.ndarray:
        """The camera image from highway-env's rendered surface (H×W×3 RGB) of the current state."""
        if self.view == "world":
            return surface_rgb
        import cv2

        return cv2.warpAffine(surface_rgb, self._warp_matrix(float(env.vehicle.heading)), (self.width, self.height),
                              flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=ROAD_GREY)

    def _warp_matrix(self, heading: float) -> np.ndarray:
        """Rendered-surface pixel -> image pixel: right of the ego -> +u, ahead -> -v (the ego is drawn at
        the surface's centre)."""
        c, s = math.cos(heading), math.sin(heading)
        half = self.render_px / 2
        u0, v0 = self.centering[0] * self.width, self.centering[1] * self.height
        return np.array([[-s, c, u0 + s * half - c * half],
                         [-c, -s, v0 + c * half + s * half]])

    def origin(self, env: Any) -> tuple[float, float] | None:
        """The world view's origin (highway-env metres) for ``extras.bev_origin``; None in the ego view."""
        if self.view != "world":
            return None
        o = env.viewer.sim_surface.origin if env.viewer is not None else np.zeros(2)
        return float(o[0]), float(o[1])

    def project(self, env: Any, xy: np.ndarray) -> np.ndarray:
        """Pixel (u, v) of highway-env points ``xy`` (N×2) in this view (continuous, no truncation)."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        if self.view == "world":
            return (xy - np.asarray(env.viewer.sim_surface.origin, dtype=float)) * self.scale
        ego = env.vehicle
        h = float(ego.heading)
        d = xy - np.asarray(ego.position, dtype=float)
        forward = d @ np.array([math.cos(h), math.sin(h)])
        right = d @ np.array([-math.sin(h), math.cos(h)])
        u0, v0 = self.centering[0] * self.width, self.centering[1] * self.height
        return np.stack([u0 + right * self.scale, v0 - forward * self.scale], axis=1)

    def pixel_box(self, env: Any, obj: Any) -> tuple[float, float, float, float]:
        """The unclipped xyxy pixel box of ``obj``'s drawn rectangle."""
        if self.view == "world":
            surf = env.viewer.sim_surface
            cx, cy = surf.pos2pix(obj.position[0], obj.position[1])
            h = obj.heading if abs(obj.heading) > 2 * math.pi / 180 else 0.0
            c, sn = abs(math.cos(h)), abs(math.sin(h))
            ex = (obj.LENGTH / 2 * c + obj.WIDTH / 2 * sn) * self.scale
            ey = (obj.LENGTH / 2 * sn + obj.WIDTH / 2 * c) * self.scale
            return (cx - ex, cy - ey, cx + ex, cy + ey)
        h = float(obj.heading)
        fwd, side = np.array([math.cos(h), math.sin(h)]), np.array([-math.sin(h), math.cos(h)])
        corners = [np.asarray(obj.position, dtype=float) + a * obj.LENGTH / 2 * fwd + b * obj.WIDTH / 2 * side
                   for a in (-1, 1) for b in (-1, 1)]
        uv = self.project(env, np.array(corners))
        return (float(uv[:, 0].min()), float(uv[:, 1].min()), float(uv[:, 0].max()), float(uv[:, 1].max()))

    def describe(self) -> dict[str, Any]:
        """The camera's entry in ``episode.json`` extras."""
        if self.view == "world":
            return {"kind": "top-down render", "view": "world", "pixels_per_metre": self.scale,
                    "width": self.width, "height": self.height,
                    "orientation": "north-up, world-aligned: image x = highway-env x, image y = highway-env y "
                                   "(= -world y); not rotated with the ego",
                    "ego_centering": list(self.centering),
                    "projection": "u = (x - bev_origin[0]) * pixels_per_metre, v = (y - bev_origin[1]) * "
                                  "pixels_per_metre, x/y in highway-env coordinates (world x, -world y)"}
        u0, v0 = self.centering[0] * self.width, self.centering[1] * self.height
        return {"kind": "top-down render", "view": "ego", "pixels_per_metre": self.scale,
                "width": self.width, "height": self.height,
                "orientation": "ego-centred, heading-up: the ego looks up the image, its left is image left",
                "ego_centering": list(self.centering), "ego_pixel": [u0, v0],
                "extent_m": {"ahead": round(v0 / self.scale, 3), "behind": round((self.height - v0) / self.scale, 3),
                             "left": round(u0 / self.scale, 3), "right": round((self.width - u0) / self.scale, 3)},
                "projection": "u = ego_pixel[0] - left * pixels_per_metre, v = ego_pixel[1] - forward * "
                              "pixels_per_metre, (forward, left) in the ego frame (m), as Object.box.center"}
