"""A synthetic multi-camera native log with known geometry (the fixture of the instruction builder and of
``workbench bench build-instruct``).

``make_synthetic_log(root, ...)`` writes native episodes (three front cameras, a lead car, a red traffic
light, a crossing pedestrian, a car in the left lane and a far car) whose 2-D boxes come from a pinhole
projection of the 3-D boxes, so tests can check rendered text against known geometry.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from workbench.logs.native import write_episode
from workbench.logs.schema import Box2D, Box3D, Camera, Controls, Ego, Episode, Frame, Object

SYNTH_CAMERAS = ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT")
_YAW = {"CAM_FRONT": 0.0, "CAM_FRONT_LEFT": math.radians(55), "CAM_FRONT_RIGHT": math.radians(-55)}


def project_box(center: tuple[float, float, float], size: tuple[float, float, float], camera: str,
                width: int, height: int) -> tuple[float, float, float, float] | None:
    """Pixel xyxy of an ego-frame box (centre, l/w/h m) in a synthetic camera (yaw about ego z,
    focal = width / 2), clipped to the image; None when behind the camera or outside."""
    yaw = _YAW[camera]
    x, y, z = center
    # rotate into the camera's heading: forward = depth, left = -u
    d = math.cos(yaw) * x + math.sin(yaw) * y
    left = -math.sin(yaw) * x + math.cos(yaw) * y
    if d < 1.0:
        return None
    f = width / 2
    u, v = width / 2 - f * left / d, height / 2 - f * (z - 1.0) / d
    hw, hh = f * max(size[0], size[1]) / 2 / d, f * size[2] / 2 / d
    x1, y1, x2, y2 = max(0.0, u - hw), max(0.0, v - hh), min(float(width), u + hw), min(float(height), v + hh)
    if x2 - x1 < 2 or y2 - y1 < 2:
        return None
    return (round(x1, 1), round(y1, 1), round(x2, 1), round(y2, 1))


def synthetic_episode(episode_id: str, n_frames: int = 6, *, width: int = 320, height: int = 180,
                      cameras: tuple[str, ...] = SYNTH_CAMERAS, hz: float = 2.0, seed: int = 0,
                      command: str = "STRAIGHT") -> tuple[Episode, dict[int, dict[str, np.ndarray]]]:
    """One synthetic episode and its images (RGB uint8 per frame and camera)."""
    import cv2

    rng = np.random.default_rng(seed)
    frames, images = [], {}
    colours = {"car": (200, 30, 30), "traffic_light": (255, 0, 0), "pedestrian": (30, 200, 30), "truck": (30, 30, 200)}
    for i in range(n_frames):
        t = i / hz
        ego_v = 6.0
        objs_spec = [  # track, category, centre (m), size (m), velocity (m/s), attributes
            ("lead", "car", (14.0 - 1.0 * t, 0.2, 0.8), (4.5, 1.9, 1.6), (5.0 - 0.5 * t, 0.0), []),
            ("light", "traffic_light", (30.0 - ego_v * t / 4, -3.0, 4.0), (0.8, 0.8, 2.0), (0.0, 0.0), ["traffic_light.red"]),
            ("ped", "pedestrian", (11.0, -4.5 + 0.6 * t, 0.9), (0.6, 0.6, 1.8), (0.0, 1.2), ["pedestrian.moving"]),
            ("left", "truck", (6.0, 3.6, 1.5), (8.0, 2.5, 3.0), (6.0, 0.0), []),
            ("far", "car", (85.0, -0.3, 0.8), (4.5, 1.9, 1.6), (6.0, 0.0), []),
        ]
        objects = []
        frame_imgs = {}
        for cam in cameras:
            img = np.full((height, width, 3), 110, np.uint8)
            img[: height // 2] = (150, 170, 200)
            img = np.clip(img.astype(np.int16) + rng.integers(-12, 12, img.shape), 0, 255).astype(np.uint8)
            frame_imgs[cam] = img
        for tid, cat, c, s, v, attrs in objs_spec:
            boxes = {}
            for cam in cameras:
                xyxy = project_box(c, s, cam, width, height)
                if xyxy is not None:
                    boxes[cam] = Box2D(xyxy, 1.0, None)
                    x1, y1, x2, y2 = (int(round(q)) for q in xyxy)
                    cv2.rectangle(frame_imgs[cam], (x1, y1), (x2, y2), colours[cat], -1)
            objects.append(Object(track_id=tid, category=cat, box=Box3D(c, s, 0.0), velocity=v, attributes=attrs,
                                  boxes_2d=boxes, distance=round(math.hypot(c[0], c[1]), 3)))
        cams = {cam: Camera(cam, f"{cam}/{i:06d}.png", width, height) for cam in cameras}
        frames.append(Frame(episode_id=episode_id, index=i, timestamp_us=1_000_000 + int(i * 1e6 / hz),
                            token=f"{episode_id}-{i}", cameras=cams,
                            ego=Ego(speed=ego_v, velocity=(ego_v, 0.0)), controls=Controls(throttle=0.3),
                            command=command, objects=objects))
        images[i] = frame_imgs
    return Episode(episode_id=episode_id, source="native", map_name="synthetic", frame_rate_hz=hz, frames=frames), images


def make_synthetic_log(root: str | Path, n_episodes: int = 2, n_frames: int = 6, *, width: int = 320,
                       height: int = 180, cameras: tuple[str, ...] = SYNTH_CAMERAS, image_ext: str = ".png",
                       seed: int = 0) -> Path:
    """Write ``n_episodes`` synthetic native episodes (``ep000``, ``ep001`` …) under ``root``."""
    root = Path(root)
    for e in range(n_episodes):
        ep, imgs = synthetic_episode(f"ep{e:03d}", n_frames, width=width, height=height, cameras=cameras, seed=seed + e)
        if not (root / ep.episode_id).exists():
            write_episode(ep, root, images=imgs, image_ext=image_ext)
    return root
