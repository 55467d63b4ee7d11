"""The top-down camera ``BEV``: highway-env's own render, world-fixed or ego-centred and heading-up, and
whether an object of a logged frame is drawn in it (:func:`visible`).

``view="ego"`` (default). The image is centred on the ego and turned with it: the ego is drawn at
``centering`` (fractions of width, height) looking up. A point at ``forward`` / ``left`` metres in the ego frame
(``Object.box.center``) projects to

    u = u0 - left * s,   v = v0 - forward * s,   (u0, v0) = (centering[0] * W, centering[1] * H)

with s = ``pixels_per_metre``. The view covers every object the scene description D can name
(:func:`d_extent_m`, from ``agent.facts.FactsConfig``): vehicles in the ego and neighbour lanes up to
``range_ahead_m`` (60 m) ahead and ``range_behind_m`` (30 m) behind, bumper to bumper, so 68 m ahead and 38 m
behind the ego's centre; sideways the whole road on the highway and the merge (±16 m: four 4 m lanes from the
outermost one), and at a roundabout or an intersection the crossing and oncoming traffic D names within 60 m
(±63 m). At the default 5 px/m (:func:`ego_view_geometry`) that is 160 x 530 px (highway, merge) and 630 x 530 px
(roundabout, intersection), the ego at (0.5, 0.642); a car is 25 x 10 px at any distance. highway-env renders a
world-aligned square around the ego big enough for every heading; it is rotated and cropped with one affine warp
(bilinear). Boxes come from the vehicles' rectangles through the same transform: exact up to the renderer's
truncation of vehicle centres to whole pixels (< 1 px).

``view="world"``. The highway-env render itself, north-up and world-aligned (not rotated with the ego):
image x = highway-env x, image y = highway-env y; ``u = (x - ox) * s``, ``v = (y - oy) * s`` with (ox, oy)
the view origin logged per frame as ``extras.bev_origin`` (highway-env coordinates, metres). Boxes use the
renderer's own transform (vehicle centres truncated to whole pixels, headings under 2° drawn unrotated).

**Drawn.** :func:`drawn_fraction` projects a logged object's footprint (``Object.box``: ego-frame centre, size,
yaw) with the camera's geometry (a :class:`BevView`, or the ``episode.json`` camera entry that
:meth:`BevView.describe` writes) and returns the share of its pixel box inside the image, as the logged
``Box2D.visibility``; :func:`visible` says whether at least half of it is drawn. The memory build's quality check
(``builders.memory.quality``) reports the share of D-named objects drawn with it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from workbench.agent.facts import EGO_HALF_LENGTH_M, FactsConfig

VIEWS = ("ego", "world")
ROAD_GREY = (100, 100, 100)  # highway-env's background colour, for pixels outside its render
CAMERA = "BEV"
VEHICLE_LENGTH_M = 5.0  # highway-env's vehicles, the longest objects the simulator logs
LANE_ROAD_HALF_WIDTH_M = 16.0  # highway / merge: four 4 m lanes seen from the outermost one, and the on-ramp
LANE_SCENARIOS = ("highway", "merge")  # the others are junctions, with crossing and oncoming traffic
DRAWN_FRACTION = 0.5  # visible(): at least this share of an object's pixel box is inside the image
EGO_PIXELS_PER_METRE = 5.0
WORLD_DEFAULTS = {"width": 640, "height": 360, "pixels_per_metre": 5.5}


def d_extent_m(scenario: str, facts_cfg: FactsConfig | None = None) -> dict[str, float]:
    """The ego-frame region (metres from the ego's centre: ``ahead``, ``behind``, ``left``, ``right``) that holds
    every object D names in ``scenario``, whole objects included, rounded up to whole metres.

    D names lane vehicles up to ``range_ahead_m`` / ``range_behind_m`` bumper to bumper (``agent.facts``: gap =
    centre distance - half the object - ``EGO_HALF_LENGTH_M``), hence the ego's and one vehicle's length on top.
    Sideways, on a lane road only the road itself holds objects; at a junction D names crossing / oncoming traffic
    and stopped vehicles within ``range_ahead_m`` of the ego, seen from any side."""
    cfg = facts_cfg or FactsConfig()
    ahead = math.ceil(cfg.range_ahead_m + EGO_HALF_LENGTH_M + VEHICLE_LENGTH_M)
    behind = math.ceil(cfg.range_behind_m + EGO_HALF_LENGTH_M + VEHICLE_LENGTH_M)
    side = LANE_ROAD_HALF_WIDTH_M if scenario in LANE_SCENARIOS else math.ceil(cfg.range_ahead_m + VEHICLE_LENGTH_M / 2)
    return {"ahead": float(ahead), "behind": float(behind), "left": float(side), "right": float(side)}


def ego_view_geometry(scenario: str, pixels_per_metre: float = EGO_PIXELS_PER_METRE,
                      facts_cfg: FactsConfig | None = None) -> tuple[int, int, tuple[float, float]]:
    """(width px, height px, centering) of the ego view that shows :func:`d_extent_m` at ``pixels_per_metre``."""
    e = d_extent_m(scenario, facts_cfg)
    width_m, height_m = e["left"] + e["right"], e["ahead"] + e["behind"]
    width, height = math.ceil(width_m * pixels_per_metre - 1e-9), math.ceil(height_m * pixels_per_metre - 1e-9)
    return width, height, (e["left"] / width_m, e["ahead"] / height_m)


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

    @classmethod
    def for_scenario(cls, view: str, scenario: str, width: int | None = None, height: int | None = None,
                     pixels_per_metre: float | None = None, centering: tuple[float, float] | None = None) -> BevView:
        """The camera of ``scenario`` with every setting left None at its default: the ego view shows what D
        names (:func:`ego_view_geometry`), the world view is highway-env's 640 x 360 px at 5.5 px/m, the ego at
        (0.3, 0.5) on a lane road and (0.5, 0.5) at a junction."""
        if view == "ego":
            scale = EGO_PIXELS_PER_METRE if pixels_per_metre is None else float(pixels_per_metre)
            w, h, c = ego_view_geometry(scenario, scale)
        else:
            scale = WORLD_DEFAULTS["pixels_per_metre"] if pixels_per_metre is None else float(pixels_per_metre)
            w, h = WORLD_DEFAULTS["width"], WORLD_DEFAULTS["height"]
            c = (0.3, 0.5) if scenario in LANE_SCENARIOS else (0.5, 0.5)
        return cls(view, w if width is None else width, h if height is None else height, scale,
                   c if centering is None else centering)

    @classmethod
    def from_description(cls, camera: Mapping[str, Any]) -> BevView:
        """The camera an ``episode.json`` entry (``extras.cameras.BEV``, :meth:`describe`) was recorded with."""
        return cls(str(camera["view"]), int(camera["width"]), int(camera["height"]),
                   float(camera["pixels_per_metre"]), tuple(camera["ego_centering"]))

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


# ------------------------------------------------------------------------------------- drawn objects of a log

def _footprint_ego_m(obj: Any) -> np.ndarray:
    """The 4 corners (forward, left) m of a logged object's box in the ego frame."""
    b = obj.box
    c, sn = math.cos(b.yaw), math.sin(b.yaw)
    half_l, half_w = b.size[0] / 2, b.size[1] / 2
    return np.array([[b.center[0] + a * half_l * c - w * half_w * sn, b.center[1] + a * half_l * sn + w * half_w * c]
                     for a in (-1, 1) for w in (-1, 1)])


def footprint_pixels(frame: Any, obj: Any, camera: BevView | Mapping[str, Any]) -> np.ndarray:
    """Pixel (u, v) of the corners of a logged object's footprint (4 x 2), in the view of ``camera``."""
    view = camera if isinstance(camera, BevView) else BevView.from_description(camera)
    fl = _footprint_ego_m(obj)
    if view.view == "ego":
        u0, v0 = view.centering[0] * view.width, view.centering[1] * view.height
        return np.stack([u0 - fl[:, 1] * view.scale, v0 - fl[:, 0] * view.scale], axis=1)
    # world view: ego frame -> world (x east, y north; Ego.heading CCW) -> highway-env (x, -y) -> pixels
    h = float(frame.ego.heading)
    wx = frame.ego.position[0] + fl[:, 0] * math.cos(h) - fl[:, 1] * math.sin(h)
    wy = frame.ego.position[1] + fl[:, 0] * math.sin(h) + fl[:, 1] * math.cos(h)
    ox, oy = frame.extras["bev_origin"]
    return np.stack([(wx - ox) * view.scale, (-wy - oy) * view.scale], axis=1)


def drawn_fraction(frame: Any, obj: Any, camera: BevView | Mapping[str, Any]) -> float:
    """Share of ``obj``'s pixel box (the box of its projected footprint) inside the image of ``camera``: 1.0 fully
    drawn, 0.0 off-image, as ``Box2D.visibility``; 0.0 for an object without a 3-D box."""
    if obj.box is None:
        return 0.0
    view = camera if isinstance(camera, BevView) else BevView.from_description(camera)
    uv = footprint_pixels(frame, obj, view)
    (u1, v1), (u2, v2) = uv.min(axis=0), uv.max(axis=0)
    full = (u2 - u1) * (v2 - v1)
    if full <= 0:
        return 0.0
    inside = max(0.0, min(u2, view.width) - max(u1, 0.0)) * max(0.0, min(v2, view.height) - max(v1, 0.0))
    return float(inside / full)


def visible(frame: Any, obj: Any, camera: BevView | Mapping[str, Any], min_fraction: float = DRAWN_FRACTION) -> bool:
    """Whether at least ``min_fraction`` of ``obj`` (an ``Object`` of ``frame``) is drawn in the image of ``camera``
    (a :class:`BevView` or its ``episode.json`` entry)."""
    return drawn_fraction(frame, obj, camera) >= min_fraction
