"""Camera geometry of the CARLA reader (:mod:`workbench.logs.carla`): camera mounts and the default
TransFuser sensor rig, FOV intrinsics, ``cam_to_ego`` transforms, and angle wrapping.

Intrinsics from the horizontal field of view and the image size: f = W / (2 tan(FOV/2)), cx = W/2,
cy = H/2 (CARLA's pinhole camera has square pixels and no distortion). The mount of each camera
(``Options.mounts``, CARLA vehicle frame: x forward, **y right**, z up, metres; yaw/pitch/roll degrees,
yaw positive = to the right, pitch positive = up) defaults to TransFuser's 2021 autopilot sensors: rgb /
rgb_front at (1.3, 0, 2.3) yaw 0, rgb_left yaw -60, rgb_right yaw 60, rgb_rear at (-1.3, 0, 2.3)
yaw 180, all 400×300 px, FOV 100°. ``cam_to_ego`` maps OpenCV camera axes (x right, y down, z forward)
to our ego frame (x forward, y left, z up): the mount's y and yaw change sign.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# OpenCV camera axes (x right, y down, z forward) expressed in a camera body frame (x fwd, y left, z up).
_BODY_FROM_CV = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass
class CameraMount:
    """A camera's mount in the CARLA vehicle frame (x forward, y right, z up; m) and its optics.

    ``yaw``/``pitch``/``roll`` in degrees, CARLA convention (yaw positive = right, pitch positive = up);
    ``fov`` the horizontal field of view in degrees; ``width``/``height`` pixels (used only when
    ``trust_options_size``)."""

    x: float = 1.3
    y: float = 0.0
    z: float = 2.3
    yaw: float = 0.0
    pitch: float = 0.0
    roll: float = 0.0
    fov: float = 100.0
    width: int = 400
    height: int = 300


#: TransFuser 2021 autopilot sensors (team_code/auto_pilot.py in autonomousvision/transfuser).
DEFAULT_MOUNTS: dict[str, CameraMount] = {
    "rgb": CameraMount(),
    "rgb_front": CameraMount(),
    "rgb_left": CameraMount(yaw=-60.0),
    "rgb_right": CameraMount(yaw=60.0),
    "rgb_rear": CameraMount(x=-1.3, yaw=180.0),
    "rgb_back": CameraMount(x=-1.3, yaw=180.0),
}
DEFAULT_CAMERA_NAMES: dict[str, str] = {
    "rgb": "CAM_FRONT", "rgb_front": "CAM_FRONT", "rgb_left": "CAM_FRONT_LEFT", "rgb_right": "CAM_FRONT_RIGHT",
    "rgb_rear": "CAM_BACK", "rgb_back": "CAM_BACK",
}


def intrinsics_from_fov(width: int, height: int, fov_deg: float) -> list[list[float]]:
    """3×3 pinhole matrix (pixels) of a CARLA camera: f = W / (2 tan(FOV/2)), principal point at the centre."""
    f = width / (2.0 * math.tan(math.radians(fov_deg) / 2.0))
    return [[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]]


def cam_to_ego_from_mount(mount: CameraMount) -> list[list[float]]:
    """4×4 transform from OpenCV camera axes to our ego frame (x fwd, y left, z up) for a CARLA mount."""
    yaw, pitch, roll = (math.radians(a) for a in (-mount.yaw, -mount.pitch, mount.roll))
    cz, sz = math.cos(yaw), math.sin(yaw)
    cy, sy = math.cos(pitch), math.sin(pitch)
    cx, sx = math.cos(roll), math.sin(roll)
    rz = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])  # negative angle about y(left) = nose up
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    out = np.eye(4)
    out[:3, :3] = rz @ ry @ rx @ _BODY_FROM_CV
    out[:3, 3] = (mount.x, -mount.y, mount.z)
    return [[float(v) for v in row] for row in out]


def _wrap(a: float) -> float:
    """Angle in [-π, π) (never -0.0)."""
    return (a + math.pi) % (2 * math.pi) - math.pi + 0.0
