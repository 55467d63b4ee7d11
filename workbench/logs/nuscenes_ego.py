"""Ego signals of a nuScenes / Lyft scene derived after the frames are read: kinematics from the poses
(:func:`_fill_kinematics`), the navigation command, and the CAN bus controls and speed (see the mapping in
:mod:`workbench.logs.nuscenes`).

:class:`NuScenesEgoMixin` is a base of :class:`workbench.logs.nuscenes.NuScenesReader`; it uses the reader's
``options`` and its ``_scenes`` / ``_ordered_samples`` methods.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from workbench.logs import canbus
from workbench.logs.schema import Frame


def _fill_kinematics(frames: list[Frame]) -> None:
    """Ego velocity/acceleration (ego frame) and yaw rate from the frames' world poses by finite differences."""
    n = len(frames)
    if n < 2:
        return
    ts = np.array([f.timestamp_us for f in frames], dtype=float) * 1e-6
    pos = np.array([f.ego.position[:2] for f in frames], dtype=float)
    yaw = np.unwrap(np.array([f.ego.heading for f in frames], dtype=float))
    vel = np.gradient(pos, ts, axis=0)  # central inside, one-sided at the ends
    acc = np.gradient(vel, ts, axis=0)
    yaw_rate = np.gradient(yaw, ts)
    for i, f in enumerate(frames):
        c, s = math.cos(f.ego.heading), math.sin(f.ego.heading)
        rot = np.array([[c, s], [-s, c]])  # world -> ego (2D)
        v, a = rot @ vel[i], rot @ acc[i]
        f.ego.velocity = (float(v[0]), float(v[1]))
        f.ego.acceleration = (float(a[0]), float(a[1]))
        f.ego.speed = float(np.hypot(*vel[i]))
        f.ego.yaw_rate = float(yaw_rate[i])


class NuScenesEgoMixin:
    """The command and CAN bus methods of the nuScenes / Lyft reader."""

    # ---- command -------------------------------------------------------------------------------------------
    def _fill_commands(self, frames: list[Frame]) -> None:
        o = self.options
        if not frames:
            return
        ts = np.array([f.timestamp_us for f in frames], dtype=float) * 1e-6
        xy = np.array([f.ego.position[:2] for f in frames], dtype=float)
        prev: str | None = None
        for i, f in enumerate(frames):
            ahead = ts[-1] - ts[i]
            if ahead < o.command_min_horizon_s:
                f.command = prev
                continue
            target_t = ts[i] + min(o.command_horizon_s, ahead)
            target = np.array([np.interp(target_t, ts, xy[:, 0]), np.interp(target_t, ts, xy[:, 1])])
            d = target - xy[i]
            c, s = math.cos(f.ego.heading), math.sin(f.ego.heading)
            lateral = -s * d[0] + c * d[1]  # + left, ego frame
            f.command = "LEFT" if lateral > o.command_lateral_m else "RIGHT" if lateral < -o.command_lateral_m \
                else o.straight_command
            f.extras["command_lateral_m"] = float(lateral)
            prev = f.command

    # ---- CAN bus -------------------------------------------------------------------------------------------
    def _can_for_scene(self, scene_name: str, timestamps: list[int]) -> dict | None:
        """None without a CAN root; else ``{"status": {...}, "aligned": Aligned | None}``."""
        o = self.options
        if not o.can_bus_root:
            return None
        if canbus.is_blacklisted(scene_name):
            return {"status": {"state": "blacklisted"}, "aligned": None}
        path = canbus.find_file(o.can_bus_root, scene_name)
        if path is None:
            return {"status": {"state": "no_file"}, "aligned": None}
        vm = canbus.load_vehicle_monitor(path)
        al = canbus.align(vm, timestamps, o.can_max_gap_s)
        missing = [i for i, ok in enumerate(al.ok) if not ok]
        return {"status": {"state": "ok", "file": str(path), "frames_without_can": missing,
                           "warnings": list(vm.warnings)}, "aligned": al}

    def _apply_can(self, frames: list[Frame], al: canbus.Aligned) -> None:
        o = self.options
        for i, f in enumerate(frames):
            f.extras["can_gap_s"] = float(al.gap_s[i])
            if not al.ok[i]:
                continue
            v = {k: float(a[i]) for k, a in al.values.items()}
            f.controls = canbus.controls_from_can(
                v, steer_sign=o.steer_sign, steer_deg_full_scale=o.steer_deg_full_scale,
                brake_pressure_full_scale=o.brake_pressure_full_scale,
                brake_pressure_threshold=o.brake_pressure_threshold)
            speed = abs(v["vehicle_speed"]) / 3.6
            # The CAN speed is the measured one: keep the pose-derived direction of travel, take its magnitude
            # from CAN (forward when the poses give none, e.g. a one-sample scene), so speed == |velocity|.
            vx, vy = f.ego.velocity
            norm = math.hypot(vx, vy)
            f.ego.velocity = (vx / norm * speed, vy / norm * speed) if norm > 0.1 else (speed, 0.0)
            f.ego.speed = speed
            f.extras["steering_deg"] = v["steering"]

    def summary_extras(self) -> dict[str, Any]:
        """CAN coverage: blacklisted scenes, scenes without a file, frames with no message within the max gap."""
        if not self.options.can_bus_root:
            return {"can_bus": None}
        out: dict[str, Any] = {"can_blacklisted_scenes": [], "scenes_without_can_file": [], "frames_without_can": []}
        for scene in self._scenes():
            name = str(scene.get("name") or scene["token"])
            samples = self._ordered_samples(scene)
            can = self._can_for_scene(name, [int(round(s["timestamp"])) for s in samples])
            state = can["status"]["state"] if can else "none"
            if state == "blacklisted":
                out["can_blacklisted_scenes"].append(name)
            elif state == "no_file":
                out["scenes_without_can_file"].append(name)
            elif state == "ok":
                out["frames_without_can"] += [
                    {"episode_id": name, "index": i, "token": samples[i]["token"]}
                    for i in can["status"]["frames_without_can"]]
        return out
