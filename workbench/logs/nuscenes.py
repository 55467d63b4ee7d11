"""nuScenes v1.0 (and Lyft Level 5, same schema) table reader: one Episode per scene, one Frame per key-frame sample.

Input layout: ``<input>/<version>/*.json`` (``v1.0-mini``, ``v1.0-trainval``, ``v1.01-train`` ...; auto-detected when
exactly one such folder exists) or the tables directly in ``<input>``. Images are ``<image_root or input>/<filename>``
(the ``sample_data.filename``); a missing image is reported by :meth:`NuScenesReader.check`, never read.

Tables are loaded once and indexed by token (like the devkit's ``NuScenes.get``) plus three reverse indices
(samples per scene, key-frame sample_data per sample, annotations per sample), so reading is O(records).

Mapping into the schema (``workbench.logs.schema``):

* Frame ego = the ego pose of the sample's ``LIDAR_TOP`` key frame (the sample timestamp; else the key-frame
  sample_data closest in time): position (m, global), heading = yaw of the rotation (rad). velocity (m/s),
  acceleration (m/s²) in the ego frame and yaw rate (rad/s) by finite differences across samples (central inside the
  scene, one-sided at its ends, zero for one-sample scenes). With CAN: ``speed = vehicle_speed / 3.6`` m/s.
* Objects from ``sample_annotation``: box in that ego frame (size l, w, h from the table's ``[w, l, h]``),
  ``velocity`` from the prev/next annotation difference like the devkit's ``box_velocity`` (max 1.5 s, doubled for a
  central difference), rotated into the ego frame; (0, 0) where the devkit gives NaN. ``boxes_2d`` per camera with
  the devkit convention of :mod:`workbench.logs.geometry`, using the ego pose *of each camera's sample_data*
  (global → ego at camera time → sensor), exactly as the devkit does.
* Controls from the CAN bus ``vehicle_monitor`` (:mod:`workbench.logs.canbus`): ``steer = steer_sign · steering_deg /
  steer_deg_full_scale`` clipped to [-1, 1] — the schema's steer is positive = right while nuScenes wheel degrees are
  positive for a left turn (scene-0061, a left turn, has +214°), hence the default ``steer_sign = -1``;
  ``throttle = throttle / 1000``; ``brake = brake_bar / brake_pressure_full_scale`` (126 bar), clipped to [0, 1];
  ``brake_on = brake_switch >= 2 or brake_bar > brake_pressure_threshold``. None without CAN, for scenes on the
  devkit's CAN blacklist, and for frames with no message within ``can_max_gap_s``.
* Navigation command (nuScenes has none): from the ego position ``command_horizon_s`` (3 s) ahead, interpolated on
  the sample poses, in the current ego frame: lateral offset ``y > command_lateral_m`` (2 m, the threshold of VAD /
  ST-P3 style nuScenes planning setups) → LEFT, ``y < -command_lateral_m`` → RIGHT, else ``straight_command``
  (LANE_FOLLOW). With less than ``command_min_horizon_s`` of future left the previous frame's command is repeated
  (None for a one-sample scene); between that and the full horizon the last pose is used.
* Episode split: the official devkit ``splits.py`` lists (mini_train/mini_val for ``*mini*`` versions, test for
  ``*test*``, else train/val of trainval); Lyft: None.

Code layout: this module holds the options and the readers (indices, scenes, frames, cameras); the rest lives in
:mod:`~workbench.logs.nuscenes_tables` (tables, version folder, official splits),
:mod:`~workbench.logs.nuscenes_objects` (annotations → objects), :mod:`~workbench.logs.nuscenes_ego` (kinematics,
command, CAN bus) and :mod:`~workbench.logs.nuscenes_check` (``check``). The public names of ``nuscenes_tables`` are
re-exported here.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from workbench.errors import ConfigError, LogError
from workbench.logs.base import LogReader, register_reader
from workbench.logs.geometry import transform_matrix, yaw_of
from workbench.logs.nuscenes_check import NuScenesCheckMixin
from workbench.logs.nuscenes_ego import NuScenesEgoMixin, _fill_kinematics
from workbench.logs.nuscenes_objects import NuScenesObjectsMixin
from workbench.logs.nuscenes_tables import (  # noqa: F401  (re-exported: these names were defined here)
    NUSCENES_MINI_TRAIN,
    NUSCENES_MINI_VAL,
    NUSCENES_TEST,
    NUSCENES_VAL,
    OPTIONAL_TABLES,
    REQUIRED_TABLES,
    Tables,
    _find_version_folder,
    official_split,
)
from workbench.logs.schema import NAV_COMMANDS, Camera, Ego, Episode, Frame


@dataclass
class NuScenesOptions:
    """Options of the nuScenes / Lyft table reader (dataset spec ``options:``)."""

    version: str | None = None  # table folder, e.g. v1.0-mini; None = auto-detect (one v1.0-*/v1.01-* folder or flat)
    image_root: str | None = None  # folder the sample_data filenames are relative to; None = the input folder
    can_bus_root: str | None = None  # folder with scene-XXXX_vehicle_monitor.json (or can_bus/ below it)
    steer_deg_full_scale: float = 780.0  # steering-wheel degrees that map to |steer| = 1
    steer_sign: int = -1  # schema steer = steer_sign * degrees / full scale; -1: nuScenes + degrees = left turn
    brake_pressure_threshold: float = 1.0  # bar; above it brake_on is True even with brake_switch 1
    brake_pressure_full_scale: float = 126.0  # bar that map to brake = 1
    can_max_gap_s: float = 0.5  # a frame with no CAN message closer than this gets no controls (and is reported)
    command_horizon_s: float = 3.0  # look-ahead of the derived navigation command
    command_min_horizon_s: float = 1.0  # less future than this: repeat the previous command
    command_lateral_m: float = 2.0  # lateral offset (m, ego frame, + left) beyond which the command is a turn
    straight_command: str = "LANE_FOLLOW"  # command when |offset| <= command_lateral_m
    key_frames_only: bool = True  # only key frames (2 Hz samples) are supported
    project_boxes: bool = True  # compute Object.boxes_2d


def _pose_matrix(rec: dict) -> np.ndarray:
    return transform_matrix(rec["translation"], rec["rotation"])


@register_reader
class NuScenesReader(NuScenesObjectsMixin, NuScenesEgoMixin, NuScenesCheckMixin, LogReader):
    """Reads nuScenes v1.0 tables (+ optional CAN bus) into episodes; see the module docstring."""

    source: ClassVar[str] = "nuscenes"
    Options: ClassVar[type] = NuScenesOptions
    category_source: ClassVar[str] = "nuscenes"
    frame_rate_hz: ClassVar[float] = 2.0
    lidar_channel: ClassVar[str] = "LIDAR_TOP"
    reports_missing_images: ClassVar[bool] = True  # check() names the sample_data record of a missing image

    def __init__(self, input_path: str | Path, cameras: list[str] | None = None, options: Any = None):
        super().__init__(input_path, cameras=cameras, options=options)
        o = self.options
        if not o.key_frames_only:
            raise ConfigError(f"{self.source}.options.key_frames_only: only key frames are supported")
        if o.steer_sign not in (-1, 1):
            raise ConfigError(f"{self.source}.options.steer_sign must be -1 or 1, got {o.steer_sign}")
        if o.steer_deg_full_scale <= 0 or o.brake_pressure_full_scale <= 0:
            raise ConfigError(f"{self.source}.options: full scales must be > 0")
        if o.straight_command not in NAV_COMMANDS:
            raise ConfigError(f"{self.source}.options.straight_command {o.straight_command!r} not in {NAV_COMMANDS}")
        if o.command_horizon_s <= 0 or o.command_min_horizon_s > o.command_horizon_s:
            raise ConfigError(f"{self.source}.options: need 0 < command_min_horizon_s <= command_horizon_s")
        self.folder, self.version = _find_version_folder(self.input_path, o.version)
        self.dataroot = Path(o.image_root) if o.image_root else self.input_path
        self.tables = Tables(self.folder)
        self._build_indices()
        if self.cameras:
            unknown = sorted(set(self.cameras) - set(self.camera_channels))
            if unknown:
                raise LogError(f"camera(s) {unknown} not in this source; it has {sorted(self.camera_channels)}",
                               file=self.tables.file("sensor"), field="channel")

    # ---- indices -------------------------------------------------------------------------------------------
    def _build_indices(self) -> None:
        t = self.tables
        self.samples_by_scene: dict[str, list[dict]] = defaultdict(list)
        for s in t.rows["sample"]:
            self.samples_by_scene[s.get("scene_token", "")].append(s)
        self.anns_by_sample: dict[str, list[dict]] = defaultdict(list)
        for a in t.rows["sample_annotation"]:
            self.anns_by_sample[a.get("sample_token", "")].append(a)
        self.channel_of_cs: dict[str, tuple[str, str]] = {}
        for cs in t.rows["calibrated_sensor"]:
            sensor = t.index["sensor"].get(cs.get("sensor_token", ""))
            if sensor is not None:
                self.channel_of_cs[cs["token"]] = (sensor.get("channel", ""), sensor.get("modality", ""))
        self.camera_channels = sorted({c for c, m in self.channel_of_cs.values() if m == "camera"})
        self._cs_matrix: dict[str, np.ndarray] = {}
        self.keyframes: dict[str, dict[str, dict]] = defaultdict(dict)  # sample -> channel -> sample_data
        for sd in t.rows["sample_data"]:
            if not sd.get("is_key_frame", False):
                continue
            ch = self.channel_of_cs.get(sd.get("calibrated_sensor_token", ""))
            if ch is not None:
                self.keyframes[sd.get("sample_token", "")][ch[0]] = sd

    def _scenes(self) -> list[dict]:
        return sorted(self.tables.rows["scene"], key=lambda s: (str(s.get("name", "")), s["token"]))

    def episode_ids(self) -> list[str]:
        return [str(s.get("name") or s["token"]) for s in self._scenes()]

    def _ordered_samples(self, scene: dict) -> list[dict]:
        """Samples of a scene in time order; duplicate timestamps raise (the schema needs strictly increasing)."""
        samples = self.samples_by_scene.get(scene["token"], [])
        for s in samples:
            ts = self.tables.field("sample", s, "timestamp")
            if isinstance(ts, bool) or not isinstance(ts, (int, float)):
                raise LogError(f"timestamp {ts!r} is not a number (µs)", file=self.tables.file("sample"),
                               record=s["token"], field="timestamp")
        samples = sorted(samples, key=lambda s: s["timestamp"])
        for a, b in zip(samples, samples[1:]):
            if int(round(a["timestamp"])) >= int(round(b["timestamp"])):
                raise LogError(f"timestamp equal to sample {a['token']}'s; frames need strictly increasing times",
                               file=self.tables.file("sample"), record=b["token"], field="timestamp")
        return samples

    # ---- reading -------------------------------------------------------------------------------------------
    def iter_episodes(self) -> Iterator[Episode]:
        for scene in self._scenes():
            yield self._read_scene(scene)

    def _split(self, scene_name: str) -> str | None:
        return official_split(scene_name, self.version)

    def _read_scene(self, scene: dict) -> Episode:
        t = self.tables
        name = str(scene.get("name") or scene["token"])
        log = t.index["log"].get(scene.get("log_token", ""), {})
        samples = self._ordered_samples(scene)
        frames = [self._read_frame(name, i, s) for i, s in enumerate(samples)]
        _fill_kinematics(frames)
        self._fill_commands(frames)
        extras: dict[str, Any] = {"scene_token": scene["token"], "description": scene.get("description", ""),
                                  "log": log.get("logfile", ""), "tables_version": self.version}
        can = self._can_for_scene(name, [f.timestamp_us for f in frames])
        if can is not None:
            extras["can"] = can["status"]
            if can["aligned"] is not None:
                self._apply_can(frames, can["aligned"])
        return Episode(episode_id=name, source=self.source, map_name=str(log.get("location", "")),
                       frame_rate_hz=self.frame_rate_hz, frames=frames, split=self._split(name), extras=extras)

    def _reference_sd(self, sample: dict) -> dict:
        kf = self.keyframes.get(sample["token"], {})
        if self.lidar_channel in kf:
            return kf[self.lidar_channel]
        if not kf:
            raise LogError("sample has no key-frame sample_data", file=self.tables.file("sample"),
                           record=sample["token"])
        ts = sample["timestamp"]
        return min(kf.values(), key=lambda sd: abs(sd["timestamp"] - ts))

    def _pose_of(self, sd: dict) -> np.ndarray:
        rec = self.tables.get("ego_pose", sd.get("ego_pose_token", ""), src_table="sample_data",
                              src_record=sd["token"], field="ego_pose_token")
        try:
            return _pose_matrix(rec)
        except (KeyError, ValueError, TypeError) as e:
            raise LogError(f"bad pose: {e!r}", file=self.tables.file("ego_pose"), record=rec["token"],
                           field="translation/rotation") from None

    def _read_frame(self, episode_id: str, index: int, sample: dict) -> Frame:
        t = self.tables
        ref_pose = self._pose_of(self._reference_sd(sample))
        kf = self.keyframes.get(sample["token"], {})
        cameras: dict[str, Camera] = {}
        cam_geo: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, int, int]] = {}
        for ch in self.cameras or self.camera_channels:
            sd = kf.get(ch)
            if sd is None or self.channel_of_cs[sd["calibrated_sensor_token"]][1] != "camera":
                continue
            cs = t.get("calibrated_sensor", sd["calibrated_sensor_token"], src_table="sample_data",
                       src_record=sd["token"], field="calibrated_sensor_token")
            k = np.asarray(cs.get("camera_intrinsic") or [], dtype=float)
            if k.shape != (3, 3):
                raise LogError("camera needs a 3x3 camera_intrinsic", file=t.file("calibrated_sensor"),
                               record=cs["token"], field="camera_intrinsic")
            to_ego = self._cs_matrix.get(cs["token"])
            if to_ego is None:  # calibrations are shared by many frames: convert each once
                to_ego = self._cs_matrix[cs["token"]] = transform_matrix(cs["translation"], cs["rotation"])
            w, h = int(sd.get("width") or 0), int(sd.get("height") or 0)
            cameras[ch] = Camera(name=ch, image_path=str(self.dataroot / t.field("sample_data", sd, "filename")),
                                 width=w, height=h, intrinsics=k.tolist(), cam_to_ego=to_ego.tolist())
            cam_geo[ch] = (self._pose_of(sd), to_ego, k, w, h)
        objects = self._objects(sample, ref_pose, cam_geo)
        return Frame(episode_id=episode_id, index=index, timestamp_us=int(round(sample["timestamp"])),
                     token=sample["token"], cameras=cameras,
                     ego=Ego(position=tuple(float(v) for v in ref_pose[:3, 3]), heading=yaw_of(ref_pose[:3, :3])),
                     objects=objects)

    @classmethod
    def detect(cls, path: Path) -> bool:
        path = Path(path)
        if not path.is_dir():
            return False
        try:
            folder, _ = _find_version_folder(path, None)
        except LogError:
            return False
        return all((folder / f"{n}.json").is_file() for n in ("sample", "sample_data", "sensor"))


@register_reader
class LyftReader(NuScenesReader):
    """Lyft Level 5 tables (the nuScenes schema; cameras CAM_FRONT_ZOOMED etc.; categories via ``categories.LYFT``).

    Samples are 5 Hz; there is no CAN bus and no official split (``split`` None)."""

    source: ClassVar[str] = "lyft"
    category_source: ClassVar[str] = "lyft"
    frame_rate_hz: ClassVar[float] = 5.0

    def __init__(self, input_path: str | Path, cameras: list[str] | None = None, options: Any = None):
        super().__init__(input_path, cameras=cameras, options=options)
        if self.options.can_bus_root:
            raise ConfigError("lyft.options.can_bus_root: Lyft Level 5 has no CAN bus data")

    def _split(self, scene_name: str) -> str | None:
        return None

    @classmethod
    def detect(cls, path: Path) -> bool:
        """Lyft tables: a ``v1.01-*`` folder, ``host-*`` scene names or a CAM_FRONT_ZOOMED sensor."""
        if not NuScenesReader.detect(path):
            return False
        folder, version = _find_version_folder(Path(path), None)
        if version and version.startswith("v1.01"):
            return True
        try:
            scenes = json.loads((folder / "scene.json").read_text())
            sensors = json.loads((folder / "sensor.json").read_text())
        except (OSError, json.JSONDecodeError):
            return False
        return (any(str(r.get("name", "")).startswith("host-") for r in scenes if isinstance(r, dict))
                or any(r.get("channel") == "CAM_FRONT_ZOOMED" for r in sensors if isinstance(r, dict)))
