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
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from workbench.errors import ConfigError, LogError
from workbench.logs import canbus
from workbench.logs.base import LogReader, Problem, register_reader
from workbench.logs.categories import lookup, map_category
from workbench.logs.geometry import (
    box_corners,
    global_boxes_to_sensor,
    project_boxes,
    quaternion_to_matrix,
    transform_matrix,
    yaw_of,
)
from workbench.logs.schema import NAV_COMMANDS, Box2D, Box3D, Camera, Ego, Episode, Frame, Object

REQUIRED_TABLES = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor",
                   "sample_annotation", "instance", "category", "log")
OPTIONAL_TABLES = ("attribute", "visibility", "map")

# Reference fields whose name does not say the table they point to.
_REF_TARGETS = {"first_sample_token": "sample", "last_sample_token": "sample",
                "first_annotation_token": "sample_annotation", "last_annotation_token": "sample_annotation",
                "log_tokens": "log", "attribute_tokens": "attribute"}
_CHAINED = ("sample", "sample_data", "sample_annotation")  # tables with prev/next links to themselves
_CHAIN_FIELDS = frozenset({"prev", "next", "first_sample_token", "last_sample_token", "first_annotation_token",
                           "last_annotation_token"})
_CHAIN_HINT = (" (a prev/next/first/last link: expected in an excerpt of a larger table set; samples are "
               "ordered by timestamp, box velocity needs the links)")
_MAX_VELOCITY_DT_S = 1.5  # the devkit's box_velocity max_time_diff
# Numeric fields whose values must all be finite (checked by ``check``; size must also be > 0).
_NUMERIC_FIELDS = {"ego_pose": ("translation", "rotation"), "calibrated_sensor": ("translation", "rotation"),
                   "sample_annotation": ("translation", "size", "rotation")}


def _ranges(spec: list[tuple[int, int]]) -> frozenset[str]:
    return frozenset(f"scene-{n:04d}" for a, b in spec for n in range(a, b + 1))


# Official scene splits, from nuscenes-devkit 1.2.0 python-sdk/nuscenes/utils/splits.py (val, test as ranges;
# every other trainval scene is train).
NUSCENES_VAL = _ranges([(3, 3), (12, 18), (35, 36), (38, 39), (92, 110), (221, 221), (268, 278), (329, 332),
                        (344, 346), (519, 524), (552, 565), (625, 627), (629, 630), (632, 638), (770, 771),
                        (775, 775), (777, 778), (780, 784), (794, 800), (802, 802), (904, 917), (919, 931),
                        (962, 963), (966, 969), (971, 972), (1059, 1073)])
NUSCENES_TEST = _ranges([(77, 91), (111, 119), (140, 140), (142, 148), (265, 266), (279, 282), (307, 314),
                         (333, 343), (481, 498), (547, 551), (601, 604), (606, 624), (827, 831), (833, 842),
                         (844, 846), (932, 933), (935, 943), (1026, 1043)])
NUSCENES_MINI_TRAIN = frozenset(["scene-0061", "scene-0553", "scene-0655", "scene-0757", "scene-0796", "scene-1077",
                                 "scene-1094", "scene-1100"])
NUSCENES_MINI_VAL = frozenset(["scene-0103", "scene-0916"])


def official_split(scene_name: str, version: str | None) -> str | None:
    """train / val / test of a nuScenes scene by the devkit's official lists, for the given table version."""
    v = (version or "").lower()
    if "mini" in v:
        return "train" if scene_name in NUSCENES_MINI_TRAIN else "val" if scene_name in NUSCENES_MINI_VAL else None
    if "test" in v:
        return "test"
    if canbus.scene_number(scene_name) is None:
        return None
    return "val" if scene_name in NUSCENES_VAL else "test" if scene_name in NUSCENES_TEST else "train"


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


class Tables:
    """The JSON tables of one version folder, each a list of rows, with a token index (``get``)."""

    def __init__(self, folder: Path):
        self.folder = folder
        self.rows: dict[str, list[dict]] = {}
        self.index: dict[str, dict[str, dict]] = {}
        self.duplicates: list[Problem] = []
        self._files = {n: str(folder / f"{n}.json") for n in REQUIRED_TABLES + OPTIONAL_TABLES}
        for name in REQUIRED_TABLES + OPTIONAL_TABLES:
            path = folder / f"{name}.json"
            if not path.is_file():
                if name in REQUIRED_TABLES:
                    raise LogError(f"missing table {name}.json", file=str(path))
                self.rows[name], self.index[name] = [], {}
                continue
            try:
                rows = json.loads(path.read_text())
            except (OSError, json.JSONDecodeError) as e:
                raise LogError(f"cannot read table: {e}", file=str(path)) from None
            if not isinstance(rows, list):
                raise LogError(f"a table must be a JSON list, got {type(rows).__name__}", file=str(path))
            idx: dict[str, dict] = {}
            for i, r in enumerate(rows):
                if not isinstance(r, dict) or not isinstance(r.get("token"), str):
                    raise LogError("record has no string token", file=str(path), record=i, field="token")
                if r["token"] in idx:
                    self.duplicates.append(Problem("error", "duplicate token", str(path), r["token"], "token"))
                idx[r["token"]] = r
            self.rows[name], self.index[name] = rows, idx

    def file(self, table: str) -> str:
        return self._files.get(table) or str(self.folder / f"{table}.json")

    def get(self, table: str, token: str, *, src_table: str | None = None, src_record: str | None = None,
            field: str | None = None) -> dict:
        """The record ``token`` of ``table``; LogError naming the referring file/record/field when absent."""
        try:
            return self.index[table][token]
        except KeyError:
            raise LogError(f"{field or 'token'} {token!r} points to no {table} record",
                           file=self.file(src_table or table), record=src_record or token, field=field) from None

    def field(self, table: str, row: dict, name: str) -> Any:
        if name not in row:
            raise LogError("missing field", file=self.file(table), record=row.get("token"), field=name)
        return row[name]


def _find_version_folder(root: Path, version: str | None) -> tuple[Path, str | None]:
    if version:
        folder = root / version
        if not (folder / "scene.json").is_file():
            raise LogError(f"no scene.json in version folder {version!r}", file=str(folder))
        return folder, version
    candidates = sorted(p for p in root.glob("v1.0*") if (p / "scene.json").is_file())
    candidates += sorted(p for p in root.glob("v1.01*") if (p / "scene.json").is_file() and p not in candidates)
    if len(candidates) == 1:
        return candidates[0], candidates[0].name
    if len(candidates) > 1:
        raise LogError(f"several table versions {[c.name for c in candidates]}; set options.version", file=str(root))
    if (root / "scene.json").is_file():
        return root, None
    raise LogError("no nuScenes tables (scene.json) in this folder or a v1.0-*/v1.01-* folder below it",
                   file=str(root))


def _pose_matrix(rec: dict) -> np.ndarray:
    return transform_matrix(rec["translation"], rec["rotation"])


@register_reader
class NuScenesReader(LogReader):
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

    def _category(self, ann: dict) -> tuple[str, str]:
        t = self.tables
        inst = t.get("instance", ann.get("instance_token", ""), src_table="sample_annotation",
                     src_record=ann["token"], field="instance_token")
        cat = t.get("category", inst.get("category_token", ""), src_table="instance", src_record=inst["token"],
                    field="category_token")
        name = str(cat.get("name", ""))
        return map_category(self.category_source, name, file=t.file("category"), record=cat["token"],
                            field="name"), name

    def _velocity(self, ann: dict) -> np.ndarray | None:
        """Global velocity (m/s, 3) like the devkit's ``box_velocity``; None where it gives NaN."""
        idx = self.tables.index["sample_annotation"]
        prev, nxt = idx.get(ann.get("prev") or ""), idx.get(ann.get("next") or "")
        if prev is None and nxt is None:
            return None
        first, last = prev or ann, nxt or ann
        s_idx = self.tables.index["sample"]
        if first.get("sample_token") not in s_idx or last.get("sample_token") not in s_idx:
            return None
        dt = (s_idx[last["sample_token"]]["timestamp"] - s_idx[first["sample_token"]]["timestamp"]) * 1e-6
        max_dt = _MAX_VELOCITY_DT_S * (2 if prev is not None and nxt is not None else 1)
        if dt <= 0 or dt > max_dt:
            return None
        return (np.asarray(last["translation"], float) - np.asarray(first["translation"], float)) / dt

    def _objects(self, sample: dict, ref_pose: np.ndarray,
                 cam_geo: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, int, int]]) -> list[Object]:
        t = self.tables
        anns = sorted(self.anns_by_sample.get(sample["token"], []), key=lambda a: a["token"])
        if not anns:
            return []
        f = t.file("sample_annotation")
        try:
            centers = np.array([a["translation"] for a in anns], dtype=float).reshape(-1, 3)
            wlh = np.array([a["size"] for a in anns], dtype=float).reshape(-1, 3)
            rots = quaternion_to_matrix(np.array([a["rotation"] for a in anns], dtype=float).reshape(-1, 4))
        except (KeyError, ValueError) as e:
            bad = next((a for a in anns if any(k not in a for k in ("translation", "size", "rotation"))), anns[0])
            raise LogError(f"bad box fields: {e}", file=f, record=bad["token"], field="translation/size/rotation") \
                from None
        lwh = wlh[:, [1, 0, 2]]
        r_e, t_e = ref_pose[:3, :3], ref_pose[:3, 3]
        c_ego = (centers - t_e) @ r_e
        rot_ego = np.einsum("ji,njk->nik", r_e, rots)
        yaws = np.arctan2(rot_ego[:, 1, 0], rot_ego[:, 0, 0]).tolist()
        dist = np.hypot(c_ego[:, 0], c_ego[:, 1]).tolist()
        c_list, lwh_list = c_ego.tolist(), lwh.tolist()
        # All cameras in one vectorised call: rows [j*N:(j+1)*N] are camera j's projections of the N boxes.
        chans = list(cam_geo) if self.options.project_boxes else []
        proj: tuple[list, list, list, list] = ([], [], [], [])
        if chans:
            corners, centers_cam, ks, ws, hs = [], [], [], [], []
            for ch in chans:
                pose, to_ego, k, w, h = cam_geo[ch]
                c_cam, r_cam = global_boxes_to_sensor(centers, rots, pose, to_ego)
                corners.append(box_corners(c_cam, lwh, r_cam))
                centers_cam.append(c_cam)
                ks.append(np.broadcast_to(k, (len(anns), 3, 3)))
                ws.append(np.full(len(anns), w, dtype=float))
                hs.append(np.full(len(anns), h, dtype=float))
            p = project_boxes(np.concatenate(corners), np.concatenate(ks), np.concatenate(ws), np.concatenate(hs),
                              np.concatenate(centers_cam))
            proj = (p.valid.tolist(), p.xyxy.tolist(), p.visibility.tolist(), p.depth.tolist())  # fast scalar access
        attr_idx = t.index["attribute"]
        out = []
        for i, a in enumerate(anns):
            cat, src_cat = self._category(a)
            v = self._velocity(a)
            vel = (0.0, 0.0) if v is None else tuple(float(x) for x in (r_e.T @ v)[:2])
            b2d = {}
            for j, ch in enumerate(chans):
                r = j * len(anns) + i
                if proj[0][r]:
                    b2d[ch] = Box2D(xyxy=tuple(proj[1][r]), visibility=proj[2][r], depth=proj[3][r])
            attrs = [str(attr_idx[tok]["name"]) for tok in a.get("attribute_tokens") or [] if tok in attr_idx]
            out.append(Object(
                track_id=str(a.get("instance_token", "")), category=cat, source_category=src_cat,
                box=Box3D(center=tuple(c_list[i]), size=tuple(lwh_list[i]), yaw=yaws[i]),
                velocity=vel, attributes=attrs, boxes_2d=b2d, distance=dist[i]))
        return out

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

    # ---- check ---------------------------------------------------------------------------------------------
    def check(self) -> list[Problem]:
        """Broken references between tables (each naming file, record and field), duplicate tokens, sample
        chains out of time order, unmapped categories, missing camera images and CAN bus problems."""
        t = self.tables
        problems: list[Problem] = list(t.duplicates)
        for table, rows in t.rows.items():
            f = t.file(table)
            for r in rows:
                for field, value in r.items():
                    target = _REF_TARGETS.get(field)
                    if target is None and field in ("prev", "next") and table in _CHAINED:
                        target = table
                    if target is None and field.endswith("_token") and field != "token":
                        target = field[: -len("_token")]
                    if target is None:
                        continue
                    if target not in t.index:
                        continue  # a reference to a table this schema does not define
                    values = value if isinstance(value, list) else [value]
                    for v in values:
                        if v in ("", None):
                            continue  # "" is the schema's null (no prev/next, unknown visibility)
                        if v not in t.index[target]:
                            hint = _CHAIN_HINT if field in _CHAIN_FIELDS else ""
                            problems.append(Problem("error", f"{v!r} points to no {target} record{hint}", f,
                                                    r["token"], field))
        problems += self._check_numbers()
        # Sample chains vs timestamps.
        for s in t.rows["sample"]:
            if isinstance(s.get("timestamp"), bool) or not isinstance(s.get("timestamp"), (int, float)):
                problems.append(Problem("error", f"timestamp {s.get('timestamp')!r} is not a number (µs)",
                                        t.file("sample"), s["token"], "timestamp"))
        for scene in t.rows["scene"]:
            samples = sorted((s for s in self.samples_by_scene.get(scene["token"], [])
                              if isinstance(s.get("timestamp"), (int, float))), key=lambda s: s["timestamp"])
            for a, b in zip(samples, samples[1:]):
                if a.get("next") not in ("", None, b["token"]) and a.get("next") in t.index["sample"]:
                    problems.append(Problem("error", f"next is {a['next']!r} but the next sample in time is "
                                                     f"{b['token']!r} (chain out of time order)",
                                            t.file("sample"), a["token"], "next"))
                if int(round(a.get("timestamp", 0))) >= int(round(b.get("timestamp", 0))):
                    problems.append(Problem("error", f"timestamp equal to sample {a['token']}'s; frames need strictly "
                                                     "increasing times",
                                            t.file("sample"), b["token"], "timestamp"))
        for cat in t.rows["category"]:
            if lookup(self.category_source, str(cat.get("name", ""))) is None:
                problems.append(Problem("error", f"unknown {self.category_source} category {cat.get('name')!r} "
                                                 "(add it to workbench/logs/categories.py)",
                                        t.file("category"), cat["token"], "name"))
        wanted = self.cameras or self.camera_channels
        for sample in t.rows["sample"]:
            kf = self.keyframes.get(sample["token"], {})
            for ch in wanted:
                sd = kf.get(ch)
                if sd is None:
                    problems.append(Problem("warning", f"no key-frame image for camera {ch}", t.file("sample"),
                                            sample["token"], "sample_data"))
                    continue
                img = self.dataroot / str(sd.get("filename", ""))
                if not img.is_file():
                    problems.append(Problem("error", f"image file missing: {img}", t.file("sample_data"),
                                            sd["token"], "filename"))
        if self.options.can_bus_root:
            problems += self._check_can()
        return problems

    def _check_numbers(self) -> list[Problem]:
        """NaN/inf (and non-positive sizes) in poses, calibrations and boxes; vectorised per field, per-row only
        for a field that does not form a numeric array."""
        t = self.tables
        out: list[Problem] = []
        for table, fields in _NUMERIC_FIELDS.items():
            rows = t.rows[table]
            for fld in fields:
                n = 3 if fld in ("translation", "size") else 4
                try:
                    arr = np.array([r[fld] for r in rows], dtype=float).reshape(len(rows), n)
                except (KeyError, TypeError, ValueError):
                    arr = None
                if arr is not None:
                    bad = ~np.isfinite(arr).all(axis=1)
                    if fld == "size":
                        bad |= ~(arr > 0).all(axis=1)
                    bad_rows = np.flatnonzero(bad).tolist()
                else:
                    bad_rows = []
                    for i, r in enumerate(rows):
                        v = r.get(fld)
                        try:
                            ok = len(v) == n and all(math.isfinite(float(x)) and (fld != "size" or x > 0) for x in v)
                        except (TypeError, ValueError):
                            ok = False
                        if not ok:
                            bad_rows.append(i)
                for i in bad_rows:
                    what = f"{n} finite numbers" + (" > 0" if fld == "size" else "")
                    out.append(Problem("error", f"{rows[i].get(fld)!r} is not {what}", t.file(table),
                                       rows[i]["token"], fld))
        return out

    def _check_can(self) -> list[Problem]:
        out: list[Problem] = []
        for scene in self._scenes():
            name = str(scene.get("name") or scene["token"])
            try:
                samples = self._ordered_samples(scene)
                can = self._can_for_scene(name, [int(round(s["timestamp"])) for s in samples])
            except LogError as e:
                out.append(Problem.from_error(e))
                continue
            state = can["status"]["state"] if can else "none"
            if state == "blacklisted":
                out.append(Problem("warning", "scene is on the nuScenes CAN blacklist (no usable CAN data); "
                                              "no controls", None, name, "can_bus"))
            elif state == "no_file":
                out.append(Problem("warning", f"no {name}_vehicle_monitor.json under {self.options.can_bus_root}",
                                   None, name, "can_bus"))
            elif state == "ok":
                for w in can["status"]["warnings"]:
                    out.append(Problem("warning", w, can["status"]["file"], None, "utime"))
                for i in can["status"]["frames_without_can"]:
                    out.append(Problem("warning", f"no CAN message within {self.options.can_max_gap_s} s of frame {i}",
                                       can["status"]["file"], samples[i]["token"], "utime"))
        return out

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
