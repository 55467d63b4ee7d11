"""The DriveLM reader's use of nuScenes data (a mixin of :class:`~workbench.logs.drivelm.DriveLMReader`): the
join of DriveLM key frames with the nuScenes tables (2D-IoU matching of key objects, 3D box projection) and,
for DriveLM alone, the ego state from the nuScenes CAN bus expansion."""

from __future__ import annotations

import copy
import os
from typing import TYPE_CHECKING, Any

import numpy as np

from workbench.errors import LogError
from workbench.logs import canbus
from workbench.logs.base import open_reader
from workbench.logs.geometry import project_boxes
from workbench.logs.schema import Box2D, Camera, Ego, Episode, Frame, Object


def _iou(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


class DriveLMNuScenesMixin:
    """Methods of :class:`~workbench.logs.drivelm.DriveLMReader` that read nuScenes data (see its module
    docstring: "Joined with nuScenes" and "DriveLM alone with the CAN bus")."""

    if TYPE_CHECKING:  # provided by DriveLMReader
        options: Any
        cameras: list[str] | None

        def _warn(self, key: str, record: str, msg: str) -> None: ...

    # -- CAN bus (DriveLM alone) --------------------------------------------------------------------
    def _apply_can(self, ep: Episode, scene_name: str) -> None:
        """Ego speed, longitudinal acceleration and controls of DriveLM-alone frames from the scene's CAN bus
        ``vehicle_monitor`` (speed interpolated at the key frame's CAM_FRONT time; acceleration the speed
        difference over ±0.5 s). Frames with no message within ``can_max_gap_s`` keep no ego state."""
        o = self.options
        path = canbus.find_file(o.can_bus_root, scene_name)
        if path is None:
            raise LogError(f"no {scene_name}_vehicle_monitor.json under options.can_bus_root", file=o.can_bus_root,
                           field=f"options.can_bus_scenes.{ep.episode_id}")
        vm = canbus.load_vehicle_monitor(path)
        ts = np.array([f.timestamp_us for f in ep.frames], dtype=np.int64)
        now = canbus.align(vm, ts, o.can_max_gap_s)
        before, after = (canbus.align(vm, ts + d, o.can_max_gap_s) for d in (-500_000, 500_000))
        for i, f in enumerate(ep.frames):
            f.extras["can_gap_s"] = float(now.gap_s[i])
            if not now.ok[i]:
                self._warn("can_gap", f"{ep.episode_id}/{f.token}", f"no CAN message within {o.can_max_gap_s} s")
                continue
            v = {k: float(a[i]) for k, a in now.values.items()}
            speed = abs(v["vehicle_speed"]) / 3.6
            ok_acc = before.ok[i] and after.ok[i]
            acc = (after.values["vehicle_speed"][i] - before.values["vehicle_speed"][i]) / 3.6 if ok_acc else 0.0
            f.ego = Ego(speed=speed, velocity=(speed, 0.0), acceleration=(float(acc), 0.0))
            f.controls = canbus.controls_from_can(
                v, steer_sign=o.steer_sign, steer_deg_full_scale=o.steer_deg_full_scale,
                brake_pressure_full_scale=o.brake_pressure_full_scale,
                brake_pressure_threshold=o.brake_pressure_threshold)
            f.extras.update(ego_known=True, ego_source=f"can_bus:{scene_name}", steering_deg=v["steering"])
        ep.extras["can_bus_scene"] = scene_name

    # -- join with nuScenes -------------------------------------------------------------------------
    def _nuscenes_frames(self, data: dict) -> dict[str, Frame]:
        """The nuScenes frames of every DriveLM key-frame token (one pass over the nuScenes reader)."""
        wanted = {t for s in data.values() if isinstance(s, dict) and isinstance(s.get("key_frames"), dict)
                  for t in s["key_frames"]}
        opts: dict[str, Any] = dict(self.options.nuscenes_options)
        if self.options.nuscenes_version:
            opts["version"] = self.options.nuscenes_version
        if self.options.can_bus_root:
            opts["can_bus_root"] = self.options.can_bus_root
        reader = open_reader("nuscenes", self.options.nuscenes_root, cameras=self.cameras, options=opts)
        found: dict[str, Frame] = {}
        for ep in reader.iter_episodes():
            for f in ep.frames:
                if f.token in wanted:
                    f.extras = {**f.extras, "nuscenes_episode_id": ep.episode_id, "nuscenes_map_name": ep.map_name}
                    found[f.token] = f
            if len(found) == len(wanted):
                break
        return found

    def _join(self, dl: Frame, base: Frame, record: str) -> Frame:
        f = copy.deepcopy(base)
        f.episode_id = dl.episode_id
        f.token = dl.token
        f.qa = dl.qa
        for name, cam in f.cameras.items():
            # Tables without their images (or images moved): DriveLM's copy of the same file is as good.
            if name in dl.cameras and not os.path.exists(cam.image_path):
                cam.image_path = dl.cameras[name].image_path
        infos = dl.extras["drivelm_objects"]
        remaining = list(f.objects)
        keys: list[Object] = []
        for obj in dl.objects:
            cam_name = infos[obj.track_id]["camera"]
            dl_box = obj.boxes_2d.get(cam_name)
            cam = f.cameras.get(cam_name)
            best, best_iou = None, 0.0
            if dl_box is not None and cam is not None:
                for cand in remaining:
                    b2 = cand.boxes_2d.get(cam_name) or self._project(cand, cam)
                    if b2 is None:
                        continue
                    iou = _iou(dl_box.xyxy, b2.xyxy)
                    if iou > best_iou:
                        best, best_iou = cand, iou
            if best is not None and best_iou >= self.options.join_iou:
                remaining.remove(best)
                obj.box, obj.velocity, obj.distance = best.box, best.velocity, best.distance
                obj.lane_relation = best.lane_relation
                obj.attributes = list(dict.fromkeys(obj.attributes + best.attributes))
                obj.boxes_2d = {**best.boxes_2d, cam_name: dl_box}
                infos[obj.track_id].update(nuscenes_track_id=best.track_id, iou=round(best_iou, 4),
                                           nuscenes_category=best.category)
            else:
                self._warn("join_unmatched", record, f"key object {obj.track_id} has no nuScenes box with IoU >= "
                           f"{self.options.join_iou} (best {best_iou:.2f})")
                infos[obj.track_id].update(nuscenes_track_id=None, iou=round(best_iou, 4))
            keys.append(obj)
        f.objects = keys + remaining
        f.extras = {**f.extras, **dl.extras, "drivelm_objects": infos, "ego_known": True}
        return f

    @staticmethod
    def _project(obj: Object, cam: Camera) -> Box2D | None:
        """2D box of an object's 3D box in ``cam`` (devkit convention), when the camera is calibrated."""
        if obj.box is None or cam.intrinsics is None or cam.cam_to_ego is None:
            return None

        ego_to_cam = np.linalg.inv(np.asarray(cam.cam_to_ego, dtype=float))
        corners = obj.box.corners()
        corners_cam = ego_to_cam[:3, :3] @ corners + ego_to_cam[:3, 3:4]
        p = project_boxes(corners_cam[None], np.asarray(cam.intrinsics), cam.width, cam.height)
        if not p.valid[0]:
            return None
        return Box2D(xyxy=tuple(float(v) for v in p.xyxy[0]), visibility=float(p.visibility[0]))
