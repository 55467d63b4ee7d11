"""2D projection speed: our vectorised :mod:`workbench.logs.geometry` vs nuscenes-devkit, same boxes, one run.

The devkit side repeats its ``get_2d_boxes`` loop (``Box`` → translate/rotate by the ego pose and the camera
calibration → ``Box.corners`` → drop corners behind the camera → ``view_points`` → ``post_process_coords``) box by
box. nuscenes-devkit pins numpy<2, so it runs in a subprocess with the python of a throwaway venv
(``devkit_python``); without one the devkit side is reported as skipped. Rates are boxes/s (wall clock, best of
repeated passes over at least ``min_seconds``); ``ratio`` = ours / devkit (> 1: we are faster).

Example::

    python -c "from workbench.bench.projection import bench_projection as b; print(b(2000, '/tmp/devkit-venv/bin/python'))"
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from workbench.bench.timing import best_of
from workbench.logs.geometry import (
    box_corners,
    global_boxes_to_sensor,
    matrix_to_quaternion,
    project_boxes,
    quaternion_to_matrix,
    transform_matrix,
)

# A real camera: scene-0061 CAM_FRONT (intrinsics px, calibration and ego pose from the reconstructed tables).
_K = [[1266.417203046554, 0.0, 816.2670197447984], [0.0, 1266.417203046554, 491.50706579294757], [0.0, 0.0, 1.0]]
_WH = (1600, 900)
_CS = {"translation": [1.7007912397384644, 0.01594563201069832, 1.5109575986862183],
       "rotation": [0.4998015430554756, -0.5030316162514282, 0.4997798114411506, -0.497370838194892]}
_POSE = {"translation": [411.41997584800345, 1181.197177405937, 8.711842003350512e-08],
         "rotation": [0.572006347574845, -0.0021434842496863586, 0.011564094807842372, -0.8201648709379304]}

_DEVKIT_WORKER = r'''
import json, sys, time
import numpy as np
from pyquaternion import Quaternion
from nuscenes.utils.data_classes import Box
from nuscenes.utils.geometry_utils import view_points
from nuscenes.scripts.export_2d_annotations_as_json import post_process_coords

job = json.load(open(sys.argv[1]))
K = np.array(job["K"]); W, H = job["wh"]
pt, pq = np.array(job["pose"]["translation"]), Quaternion(job["pose"]["rotation"])
ct, cq = np.array(job["cs"]["translation"]), Quaternion(job["cs"]["rotation"])
boxes = job["boxes"]

def one_pass():
    out = []
    for b in boxes:
        box = Box(b["translation"], b["size"], Quaternion(b["rotation"]))
        box.translate(-pt); box.rotate(pq.inverse)
        box.translate(-ct); box.rotate(cq.inverse)
        corners = box.corners()
        corners = corners[:, np.argwhere(corners[2, :] > 0).flatten()]
        coords = view_points(corners, K, True).T[:, :2].tolist()
        try:
            r = post_process_coords(coords, (W, H))
        except Exception:
            r = None
        out.append(None if r is None else [float(v) for v in r])
    return out

best, passes, t_start = float("inf"), 0, time.perf_counter()
while True:
    t0 = time.perf_counter(); res = one_pass(); dt = time.perf_counter() - t0
    best = min(best, dt); passes += 1
    if time.perf_counter() - t_start >= job["min_seconds"]:
        break
from importlib.metadata import version
json.dump({"best_s": best, "passes": passes, "boxes": res, "numpy": np.__version__,
           "devkit": version("nuscenes-devkit")}, open(sys.argv[2], "w"))
'''


def make_boxes(n_boxes: int, seed: int = 0) -> list[dict]:
    """``n_boxes`` global-frame nuScenes-style boxes (translation m, size [w, l, h] m, rotation [w, x, y, z])
    scattered around the camera: in front, beside and behind it, so clipping and behind-camera cases occur."""
    rng = np.random.default_rng(seed)
    r_pose = quaternion_to_matrix(_POSE["rotation"])
    ego_xy = rng.uniform([-20.0, -40.0], [70.0, 40.0], size=(n_boxes, 2))
    z = rng.uniform(-0.5, 1.5, size=n_boxes)
    centers = np.column_stack([ego_xy, z]) @ r_pose.T + np.asarray(_POSE["translation"])
    wlh = np.column_stack([rng.uniform(0.5, 3.0, n_boxes), rng.uniform(0.5, 12.0, n_boxes),
                           rng.uniform(0.8, 4.0, n_boxes)])
    yaw_pose = math.atan2(r_pose[1, 0], r_pose[0, 0])
    yaw = rng.uniform(-math.pi, math.pi, n_boxes) + yaw_pose
    out = []
    for c, s, y in zip(centers, wlh, yaw):
        rz = np.array([[math.cos(y), -math.sin(y), 0.0], [math.sin(y), math.cos(y), 0.0], [0.0, 0.0, 1.0]])
        out.append({"translation": [float(v) for v in c], "size": [float(v) for v in s],
                    "rotation": [float(v) for v in matrix_to_quaternion(rz)]})
    return out


def _ours(boxes: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    centers = np.array([b["translation"] for b in boxes], dtype=float)
    wlh = np.array([b["size"] for b in boxes], dtype=float)
    rots = quaternion_to_matrix(np.array([b["rotation"] for b in boxes], dtype=float))
    pose = transform_matrix(_POSE["translation"], _POSE["rotation"])
    cs = transform_matrix(_CS["translation"], _CS["rotation"])
    c_cam, r_cam = global_boxes_to_sensor(centers, rots, pose, cs)
    p = project_boxes(box_corners(c_cam, wlh[:, [1, 0, 2]], r_cam), np.asarray(_K), *_WH, c_cam)
    return p.xyxy, p.valid


def bench_projection(n_boxes: int = 2000, devkit_python: str | None = None, min_seconds: float = 1.0,
                     seed: int = 0, timeout_s: float = 600.0) -> dict[str, Any]:
    """Time our projection and (with ``devkit_python``) the devkit's on the same ``n_boxes`` boxes.

    Returns ``{"n_boxes", "ours_boxes_per_s", "devkit_boxes_per_s", "ratio", "n_valid", "agree", "max_abs_diff_px",
    ...}``; the devkit keys are None and ``devkit_skipped`` says why when it is not run."""
    boxes = make_boxes(n_boxes, seed)
    best, passes, (xyxy, valid) = best_of(lambda: _ours(boxes), min_seconds)
    out: dict[str, Any] = {"bench": "projection", "n_boxes": n_boxes, "camera": "scene-0061 CAM_FRONT 1600x900",
                           "ours_boxes_per_s": round(n_boxes / best, 1), "ours_passes": passes,
                           "n_valid": int(valid.sum()), "devkit_boxes_per_s": None, "ratio": None,
                           "agree": None, "max_abs_diff_px": None, "devkit_skipped": None}
    if not devkit_python:
        out["devkit_skipped"] = "no devkit_python given (nuscenes-devkit needs numpy<2: use a throwaway venv)"
        return out
    with tempfile.TemporaryDirectory() as tmp:
        job, res = Path(tmp) / "job.json", Path(tmp) / "res.json"
        job.write_text(json.dumps({"K": _K, "wh": list(_WH), "pose": _POSE, "cs": _CS, "boxes": boxes,
                                   "min_seconds": min_seconds}))
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
        proc = subprocess.run([devkit_python, "-c", _DEVKIT_WORKER, str(job), str(res)], capture_output=True,
                              text=True, timeout=timeout_s, env=env)
        if proc.returncode != 0:
            out["devkit_skipped"] = f"devkit worker failed (exit {proc.returncode}): {proc.stderr.strip()[-500:]}"
            return out
        dk = json.loads(res.read_text())
    dk_valid = np.array([b is not None and b[2] > b[0] and b[3] > b[1] for b in dk["boxes"]])
    dk_xyxy = np.array([b if v else [np.nan] * 4 for b, v in zip(dk["boxes"], dk_valid)], dtype=float)
    both = valid & dk_valid
    out.update(devkit_boxes_per_s=round(n_boxes / dk["best_s"], 1), devkit_passes=dk["passes"],
               devkit_version=dk["devkit"], devkit_numpy=dk["numpy"],
               ratio=round(dk["best_s"] / best, 2), agree=bool(np.array_equal(valid, dk_valid)),
               max_abs_diff_px=float(np.abs(xyxy[both] - dk_xyxy[both]).max()) if both.any() else 0.0)
    return out
