"""3D boxes of the CARLA reader (:mod:`workbench.logs.carla`): box files read into ego-frame objects, and
their projection into the cameras (``boxes_2d``).

3D boxes (``boxes/NNNN.json``, ``3d_bbs/`` or ``label_raw/``)
--------------------------------------------------------------
A JSON list of ``{"class", "extent" | "size", "position", "yaw", "speed", "id"}`` per frame, in the
CARLA ego frame (x forward, y right, z up; TransFuser's ``label_raw`` layout): ``extent`` is CARLA's
half-size (length/2, width/2, height/2), ``size`` the full (length, width, height) in m; ``position`` the
box centre (m); ``yaw`` rad relative to the ego heading, clockwise positive; ``speed`` m/s along the
object's heading. Converted: y -> −y, yaw -> −yaw, velocity = speed·(cos yaw, sin yaw) in the ego frame
(absolute speed expressed in ego axes, not relative to the ego), distance = hypot(x, y). Entries whose
class is ``ego_car``/``ego`` are dropped. ``class`` maps through ``categories.CARLA``. ``boxes_2d``: each box
projected into every camera through its ``cam_to_ego`` and FOV intrinsics, clipped to the image with the
visibility of :func:`workbench.logs.geometry.project_boxes` (``project_boxes: false`` turns it off).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from workbench.errors import LogError
from workbench.logs.carla_files import _load_json_or_literal
from workbench.logs.carla_geometry import _wrap
from workbench.logs.categories import map_category
from workbench.logs.geometry import box_corners, project_boxes
from workbench.logs.schema import Box2D, Box3D, Camera, Object

EGO_CLASSES = ("ego_car", "ego", "ego_vehicle")


def _project_into_cameras(objects: list[Object], cameras: dict[str, Camera]) -> None:
    """Fill ``Object.boxes_2d`` of ego-frame 3D boxes for every camera (all cameras in one vectorised call),
    with the clipping and visibility convention of :func:`workbench.logs.geometry.project_boxes`."""
    n = len(objects)
    centers = np.array([o.box.center for o in objects], dtype=float)
    lwh = np.array([o.box.size for o in objects], dtype=float)
    yaw = np.array([o.box.yaw for o in objects], dtype=float)
    c, s = np.cos(yaw), np.sin(yaw)
    rots = np.zeros((n, 3, 3))
    rots[:, 0, 0], rots[:, 0, 1], rots[:, 1, 0], rots[:, 1, 1], rots[:, 2, 2] = c, -s, s, c, 1.0
    names = list(cameras)
    corners, centers_cam, ks, ws, hs = [], [], [], [], []
    for name in names:
        cam = cameras[name]
        pose = np.asarray(cam.cam_to_ego, dtype=float)
        r_c, t_c = pose[:3, :3], pose[:3, 3]
        c_cam = (centers - t_c) @ r_c  # ego -> camera
        corners.append(box_corners(c_cam, lwh, np.einsum("ji,njk->nik", r_c, rots)))
        centers_cam.append(c_cam)
        ks.append(np.broadcast_to(np.asarray(cam.intrinsics, dtype=float), (n, 3, 3)))
        ws.append(np.full(n, cam.width, dtype=float))
        hs.append(np.full(n, cam.height, dtype=float))
    p = project_boxes(np.concatenate(corners), np.concatenate(ks), np.concatenate(ws), np.concatenate(hs),
                      np.concatenate(centers_cam))
    valid, xyxy, vis, depth = p.valid.tolist(), p.xyxy.tolist(), p.visibility.tolist(), p.depth.tolist()
    for j, name in enumerate(names):
        for i, obj in enumerate(objects):
            r = j * n + i
            if valid[r]:
                obj.boxes_2d[name] = Box2D(xyxy=tuple(xyxy[r]), visibility=vis[r], depth=depth[r])


def _read_boxes(path: Path, frame_no: int) -> list[Object]:
    """Objects of one box file (CARLA ego frame) in our ego frame; ego entries dropped."""
    data = _load_json_or_literal(path, frame_no)
    if isinstance(data, dict) and isinstance(data.get("boxes"), list):
        data = data["boxes"]
    if not isinstance(data, list):
        raise LogError("expected a JSON list of boxes", file=str(path), record=frame_no)
    out: list[Object] = []
    for i, b in enumerate(data):
        where = f"[{i}]"
        if not isinstance(b, dict):
            raise LogError("expected an object", file=str(path), record=frame_no, field=where)
        cls = str(b.get("class", ""))
        if cls in EGO_CLASSES:
            continue
        category = map_category("carla", cls, file=str(path), record=frame_no, field=f"{where}.class")
        try:
            pos = [float(v) for v in b["position"]]
            if "size" in b:
                size = [float(v) for v in b["size"]]
            else:
                size = [2.0 * float(v) for v in b["extent"]]
            yaw = -float(b.get("yaw", 0.0))
            speed = float(b.get("speed", 0.0))
        except KeyError as e:
            raise LogError("missing field", file=str(path), record=frame_no, field=f"{where}.{e.args[0]}") from None
        except (TypeError, ValueError) as e:
            raise LogError(str(e), file=str(path), record=frame_no, field=where) from None
        if len(pos) != 3 or len(size) != 3 or not all(math.isfinite(v) for v in (*pos, *size, yaw, speed)):
            raise LogError("position/size need 3 finite values", file=str(path), record=frame_no, field=where)
        center = (pos[0] + 0.0, -pos[1] + 0.0, pos[2] + 0.0)
        out.append(Object(track_id=str(b.get("id", i)), category=category,
                          box=Box3D(center=center, size=(size[0], size[1], size[2]), yaw=_wrap(yaw)),
                          velocity=(speed * math.cos(yaw), speed * math.sin(yaw)),
                          distance=math.hypot(center[0], center[1]), source_category=cls))
    return out
