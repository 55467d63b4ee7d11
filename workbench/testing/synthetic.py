"""Synthetic nuScenes-scale table sets and CARLA frame folders for ``workbench bench read``.

The bundled samples hold one nuScenes sample and 30 CARLA frames, so a throughput figure measured on them is
dominated by table loading and start-up. These generators write sets shaped like the real ones, fast and
deterministically (no pixels are read by the readers, so images are placeholders or 1-pixel PNGs):

* :func:`make_nuscenes_tables`: ``n_scenes`` scenes of ``samples_per_scene`` 2 Hz key frames, LIDAR_TOP + the 6
  nuScenes cameras with real scene-0061 calibrations, ``objects_per_sample`` tracked annotations per sample (the
  nuScenes trainval average is about 34 boxes per sample) scattered around a straight ego drive. The defaults
  (10 scenes × 40 samples × 40 boxes) give 400 samples, 2,800 key-frame sample_data and 16,000 annotations: one
  fiftieth of trainval's 34k samples, enough that loading and per-frame reading are timed apart.
* :func:`make_carla_routes`: ``n_routes`` TransFuser/TCP-style route folders of ``frames_per_route`` frames with
  ``measurements/NNNN.json``, one PNG per camera (the same tiny file, since only headers are read) and
  ``boxes/NNNN.json`` with ``boxes_per_frame`` boxes.

Example::

    python -c "from workbench.testing.synthetic import make_nuscenes_tables as m; m('/tmp/nus', n_scenes=20)"
"""

from __future__ import annotations

import io
import json
import math
import shutil
from pathlib import Path

import numpy as np

NUSCENES_CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT")
# (translation m, rotation quaternion w x y z) of each camera in the ego frame, scene-0061's calibration.
_CAM_CALIB = {
    "CAM_FRONT": ([1.70079, 0.01594, 1.51095], [0.49980, -0.50303, 0.49978, -0.49737]),
    "CAM_FRONT_RIGHT": ([1.55084, -0.49340, 1.49574], [0.20603, -0.20269, 0.68245, -0.67136]),
    "CAM_BACK_RIGHT": ([1.03570, -0.48406, 1.59101], [0.12281, -0.13240, -0.70043, 0.69050]),
    "CAM_BACK": ([0.02833, 0.00345, 1.57910], [0.50379, -0.49740, -0.49419, 0.50455]),
    "CAM_BACK_LEFT": ([1.03524, 0.48406, 1.59101], [0.69325, -0.70696, 0.09803, -0.09840]),
    "CAM_FRONT_LEFT": ([1.52387, 0.49463, 1.50932], [0.67615, -0.67649, 0.21981, -0.21615]),
}
_K = [[1266.417203046554, 0.0, 816.2670197447984], [0.0, 1266.417203046554, 491.50706579294757], [0.0, 0.0, 1.0]]
_CATEGORIES = ("vehicle.car", "human.pedestrian.adult", "movable_object.barrier", "movable_object.trafficcone",
               "vehicle.truck", "vehicle.bicycle", "vehicle.bus.rigid", "vehicle.motorcycle")


def _q_yaw(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def make_nuscenes_tables(root: str | Path, *, n_scenes: int = 10, samples_per_scene: int = 40,
                         objects_per_sample: int = 40, seed: int = 0, version: str = "v1.0-trainval",
                         write_images: bool = False) -> dict:
    """Write a nuScenes v1.0 table set under ``root/version``; returns its counts (samples, annotations ...).

    ``write_images`` also writes each camera key frame as a small valid JPEG (for ``inspect --check`` tests;
    the width/height in the tables stay 1600×900, which only the header-free readers ever use)."""
    rng = np.random.default_rng(seed)
    root = Path(root)
    folder = root / version
    folder.mkdir(parents=True, exist_ok=True)
    T: dict[str, list[dict]] = {k: [] for k in ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor",
                                                 "sensor", "sample_annotation", "instance", "category", "log",
                                                 "attribute", "visibility")}
    T["log"].append({"token": "log0", "logfile": "synthetic", "vehicle": "n000", "date_captured": "2020-01-01",
                     "location": "boston-seaport"})
    T["attribute"].append({"token": "att0", "name": "vehicle.moving", "description": ""})
    T["visibility"].append({"token": "4", "level": "v80-100", "description": ""})
    T["category"] = [{"token": f"cat{i}", "name": n, "description": ""} for i, n in enumerate(_CATEGORIES)]
    channels = ("LIDAR_TOP", *NUSCENES_CAMERAS)
    for ch in channels:
        T["sensor"].append({"token": f"sen_{ch}", "channel": ch, "modality": "lidar" if ch == "LIDAR_TOP" else "camera"})
        t, q = _CAM_CALIB.get(ch, ([0.943, 0.0, 1.84], [0.7071, 0.0, 0.0, -0.7071]))
        T["calibrated_sensor"].append({"token": f"cs_{ch}", "sensor_token": f"sen_{ch}", "translation": t,
                                       "rotation": q, "camera_intrinsic": _K if ch != "LIDAR_TOP" else []})
    n_cat = len(_CATEGORIES)
    for sc in range(n_scenes):
        name = f"scene-{sc + 1:04d}"
        t0 = 1_530_000_000_000_000 + sc * 100_000_000
        heading = float(rng.uniform(-math.pi, math.pi))
        speed = float(rng.uniform(0.0, 12.0))
        start = rng.uniform(-500.0, 500.0, 2)
        # Tracks: fixed world positions around the ego's path, one instance each.
        path_len = speed * 0.5 * samples_per_scene
        along = rng.uniform(-30.0, path_len + 50.0, objects_per_sample)
        side = rng.uniform(-25.0, 25.0, objects_per_sample)
        cx = start[0] + along * math.cos(heading) - side * math.sin(heading)
        cy = start[1] + along * math.sin(heading) + side * math.cos(heading)
        yaws = rng.uniform(-math.pi, math.pi, objects_per_sample)
        cats = rng.integers(0, n_cat, objects_per_sample)
        wlh = np.column_stack([rng.uniform(0.5, 2.5, objects_per_sample), rng.uniform(0.5, 10.0, objects_per_sample),
                               rng.uniform(0.8, 3.5, objects_per_sample)])
        sample_toks = [f"s{sc}_{i}" for i in range(samples_per_scene)]
        T["scene"].append({"token": f"sc{sc}", "name": name, "log_token": "log0", "nbr_samples": samples_per_scene,
                           "description": "synthetic", "first_sample_token": sample_toks[0],
                           "last_sample_token": sample_toks[-1]})
        for k in range(objects_per_sample):
            T["instance"].append({"token": f"i{sc}_{k}", "category_token": f"cat{int(cats[k])}",
                                  "nbr_annotations": samples_per_scene,
                                  "first_annotation_token": f"a{sc}_{k}_0",
                                  "last_annotation_token": f"a{sc}_{k}_{samples_per_scene - 1}"})
        for i, tok in enumerate(sample_toks):
            ts = t0 + i * 500_000
            x = start[0] + speed * 0.5 * i * math.cos(heading)
            y = start[1] + speed * 0.5 * i * math.sin(heading)
            T["sample"].append({"token": tok, "timestamp": ts, "scene_token": f"sc{sc}",
                                "prev": sample_toks[i - 1] if i else "",
                                "next": sample_toks[i + 1] if i + 1 < samples_per_scene else ""})
            for j, ch in enumerate(channels):
                sd_ts = ts + j * 8_000  # cameras fire a few ms apart, each with its own ego pose
                sd_tok = f"sd{sc}_{i}_{ch}"
                dx = speed * j * 0.008
                T["ego_pose"].append({"token": sd_tok, "timestamp": sd_ts,
                                      "translation": [x + dx * math.cos(heading), y + dx * math.sin(heading), 0.0],
                                      "rotation": _q_yaw(heading)})
                cam = ch != "LIDAR_TOP"
                T["sample_data"].append({
                    "token": sd_tok, "sample_token": tok, "ego_pose_token": sd_tok, "calibrated_sensor_token": f"cs_{ch}",
                    "timestamp": sd_ts, "fileformat": "jpg" if cam else "pcd", "is_key_frame": True,
                    "width": 1600 if cam else 0, "height": 900 if cam else 0,
                    "filename": f"samples/{ch}/{name}__{ch}__{sd_ts}.{'jpg' if cam else 'pcd.bin'}",
                    "prev": "", "next": ""})
                if cam and write_images:
                    img = root / T["sample_data"][-1]["filename"]
                    img.parent.mkdir(parents=True, exist_ok=True)
                    img.write_bytes(_tiny_jpeg())
            for k in range(objects_per_sample):
                T["sample_annotation"].append({
                    "token": f"a{sc}_{k}_{i}", "sample_token": tok, "instance_token": f"i{sc}_{k}",
                    "visibility_token": "4", "attribute_tokens": ["att0"] if cats[k] in (0, 4, 6) else [],
                    "translation": [float(cx[k]), float(cy[k]), 1.0], "size": [float(v) for v in wlh[k]],
                    "rotation": _q_yaw(float(yaws[k])), "prev": f"a{sc}_{k}_{i - 1}" if i else "",
                    "next": f"a{sc}_{k}_{i + 1}" if i + 1 < samples_per_scene else "",
                    "num_lidar_pts": 10, "num_radar_pts": 0})
    # nuscenes-devkit's NuScenes() needs a map table (bench read times it on these tables too).
    T["map"] = [{"token": "map0", "log_tokens": ["log0"], "category": "semantic_prior", "filename": ""}]
    for k, rows in T.items():
        (folder / f"{k}.json").write_text(json.dumps(rows))
    return {"path": str(root), "version": version, "scenes": n_scenes, "samples": len(T["sample"]),
            "sample_data": len(T["sample_data"]), "annotations": len(T["sample_annotation"]),
            "cameras": len(NUSCENES_CAMERAS)}


def _tiny_jpeg() -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (64, 36), (90, 120, 150)).save(buf, format="JPEG")
    return buf.getvalue()


def _tiny_png() -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (400, 300)).save(buf, format="PNG")
    return buf.getvalue()


def make_carla_routes(root: str | Path, *, n_routes: int = 4, frames_per_route: int = 500,
                      cameras: tuple[str, ...] = ("rgb_front", "rgb_left", "rgb_right"), boxes_per_frame: int = 10,
                      seed: int = 0) -> dict:
    """Write ``n_routes`` TransFuser-style route folders under ``root``; returns their counts."""
    rng = np.random.default_rng(seed)
    root = Path(root)
    png = _tiny_png()
    for r in range(n_routes):
        route = root / f"Town0{r % 7 + 1}_route_{r:02d}"
        for sub in (*cameras, "measurements", "boxes"):
            (route / sub).mkdir(parents=True, exist_ok=True)
        first = route / cameras[0] / "0000.png"
        first.write_bytes(png)
        x = y = 0.0
        theta = float(rng.uniform(0, 2 * math.pi))
        for i in range(frames_per_route):
            speed = float(rng.uniform(0.0, 8.0))
            theta = (theta + float(rng.normal(0.0, 0.02))) % (2 * math.pi)
            x += 0.5 * speed * math.cos(theta)
            y += 0.5 * speed * math.sin(theta)
            m = {"x": x, "y": y, "theta": theta, "speed": speed, "steer": float(rng.uniform(-0.3, 0.3)),
                 "throttle": float(rng.uniform(0, 1)), "brake": float(rng.random() < 0.1),
                 "command": int(rng.integers(1, 7)), "target_point": [5.0, 0.0]}
            (route / "measurements" / f"{i:04d}.json").write_text(json.dumps(m))
            boxes = [{"class": "car" if b % 3 else "walker", "extent": [2.2, 0.9, 0.8],
                      "position": [float(v) for v in rng.uniform([-20, -20, 0], [40, 20, 1])],
                      "yaw": float(rng.uniform(-math.pi, math.pi)), "speed": float(rng.uniform(0, 10)), "id": b}
                     for b in range(boxes_per_frame)]
            (route / "boxes" / f"{i:04d}.json").write_text(json.dumps(boxes))
            for cam in cameras:
                p = route / cam / f"{i:04d}.png"
                if not p.exists():
                    shutil.copyfile(first, p)
    return {"path": str(root), "routes": n_routes, "frames": n_routes * frames_per_route, "cameras": len(cameras)}
