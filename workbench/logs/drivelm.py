"""Reader for DriveLM-nuScenes QA files (source ``"drivelm"``), alone or joined with the nuScenes tables.

Input
-----
A DriveLM JSON file (``train_sample.json``, ``v1_1_train_nus.json`` ...) or a folder holding one
(``Options.json_file`` picks one when the folder holds several)::

    {scene_token: {"scene_description": str,
                   "key_frames": {sample_token: {"key_object_infos": {c_tag: {...}}, "QA": {...},
                                                 "image_paths": {"CAM_FRONT": "../nuscenes/samples/...", ...}}}}}

The file is parsed once (it holds text only; images stay on disk). ``image_paths`` are relative to the
JSON's folder (or to ``Options.image_root``).

Mapping (DriveLM alone)
-----------------------
* One :class:`Episode` per scene token (``episode_id`` = scene token; ``extras``: ``scene_description``,
  ``log_name``). ``map_name`` is derived from the nuScenes log name where it is unambiguous (``n008-*``
  logs are all ``boston-seaport``; Singapore logs ``n015-*`` span three maps, so ``""``).
* One :class:`Frame` per key frame: ``token`` = sample token, ``timestamp_us`` parsed from the CAM_FRONT
  file name ``<log>__<CAM>__<utime>.jpg`` (the nuScenes sample_data timestamp, µs), frames sorted by it.
  ``controls`` and ``command`` are None (DriveLM has neither).
* Cameras: the six image paths; width/height from the image header (never decoded); no intrinsics.
* Objects from ``key_object_infos``: the c-tag ``<c1,CAM_FRONT,714.3,503.6>`` gives ``track_id`` ("c1"),
  the camera and the point (pixel centre); ``Category`` maps through ``categories.DRIVELM``, and
  "Traffic element" is refined from ``Visual_description`` (light -> traffic_light, stop sign ->
  stop_sign, cone -> traffic_cone, barrier -> barrier, else traffic_sign), and "Vehicle" likewise
  (truck -> truck, bus -> bus, motorcycle -> motorcycle, bicycle -> bicycle, else car). ``Status`` becomes an
  attribute (``vehicle.moving``, ``pedestrian.standing`` ...; a traffic light's colour
  ``traffic_light.red``); ``2d_bbox`` becomes ``boxes_2d[camera]`` clipped to the image with visibility 1;
  ``box``/``distance`` None. The raw c-tag, point, status and visual description are kept in
  ``Frame.extras["drivelm_objects"][track_id]``.
* QA: every Q/A pair as ``QA(kind, question, answer)`` for kind in perception/prediction/planning/behavior,
  text verbatim (c-tags intact; the instruction builder renders them).

Joined with nuScenes (``Options.nuscenes_root``)
------------------------------------------------
The nuScenes reader (``open_reader("nuscenes", nuscenes_root, ...)``) is streamed once and the frame of
each DriveLM key-frame token is taken as the base (full ego, calibrated cameras, controls when its
``can_bus_root`` is set, command, 3D objects; its timestamp is the nuScenes sample timestamp; the episode's
``map_name`` its log location). Each
DriveLM key object is matched to the nuScenes object whose 2D box in the c-tag's camera has the highest
IoU with the DriveLM ``2d_bbox`` (≥ ``Options.join_iou``, default 0.5; boxes are projected from the 3D
box when the nuScenes object has none in that camera). Joined camera images that do not exist under the
nuScenes root are replaced by DriveLM's copy of the same camera image. A matched key object **adopts** the nuScenes
object's 3D box, velocity, distance, lane relation and attributes (DriveLM's attribute first) and the
match is recorded in ``extras["drivelm_objects"][cN]`` (``nuscenes_track_id``, ``iou``); the matched
nuScenes object is then dropped from the list so nothing is counted twice. ``Frame.objects`` = key objects
(in c-tag order), then the unmatched nuScenes objects. Tokens the tables do not have fall back, with a
warning, to DriveLM-alone frames.

DriveLM alone with the CAN bus (``Options.can_bus_scenes`` + ``can_bus_root``)
----------------------------------------------------------------------------
DriveLM scenes are nuScenes scenes, so the nuScenes CAN bus expansion has their ego speed even without the
tables: ``can_bus_scenes: {DRIVELM_SCENE_TOKEN: scene-0368}`` names the ``scene-XXXX_vehicle_monitor.json``
of each scene (the mapping is the user's: e.g. found by matching the key frames' timestamps to the CAN time
ranges). Each key frame then gets ``ego.speed``/``velocity`` (forward), the longitudinal ``acceleration``
and ``controls`` (the nuScenes reader's conversion) at its CAM_FRONT timestamp, ``extras["ego_known"] = True``
and ``extras["ego_source"]``; position and heading stay unknown (zero).

Quirks tolerated (a ``logging`` warning per record, counted in ``warning_counts`` / ``summary_extras()``)
-------------------------------------------------------------------------------------------------------
c-tags with an odd number of coordinates (the first two are kept when there are ≥ 2), unparsable c-tags
(object dropped), missing images (camera left out), malformed ``2d_bbox`` (no 2D box), unknown categories
(``other``), QA entries without Q or A, unknown QA kinds, key frames without a parsable timestamp (placed
after the others, 0.5 s apart), duplicate timestamps (bumped by 1 µs). Structural errors (not JSON, not
a mapping of scenes) raise :class:`LogError`. ``check()`` (``inspect --check``) lists each quirk record
(``scene_token/key_frame_token``, the key frame's JSON field, the quirk name in brackets) as a warning; an image
that exists but cannot be read (``bad_image``) is an error.
"""

from __future__ import annotations

import collections
import json
import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from workbench.errors import LogError
from workbench.logs.base import LogReader, Problem, register_reader

# The c-tag grammar is logs.ctags (one definition, shared with the builders).
from workbench.logs.ctags import parse_ctag

# The parsing helpers and the nuScenes join live in drivelm_parse / drivelm_nuscenes; their names are
# re-exported here so ``workbench.logs.drivelm`` keeps offering them.
from workbench.logs.drivelm_nuscenes import DriveLMNuScenesMixin as DriveLMNuScenesMixin
from workbench.logs.drivelm_nuscenes import _iou as _iou
from workbench.logs.drivelm_parse import _FILE_RE as _FILE_RE
from workbench.logs.drivelm_parse import _GROUPS as _GROUPS
from workbench.logs.drivelm_parse import _PEEK_BYTES as _PEEK_BYTES
from workbench.logs.drivelm_parse import _STATES as _STATES
from workbench.logs.drivelm_parse import _image_size as _image_size
from workbench.logs.drivelm_parse import _looks_like_drivelm as _looks_like_drivelm
from workbench.logs.drivelm_parse import clip_box as clip_box
from workbench.logs.drivelm_parse import map_name_from_log as map_name_from_log
from workbench.logs.drivelm_parse import parse_image_name as parse_image_name
from workbench.logs.drivelm_parse import refine_category as refine_category
from workbench.logs.drivelm_parse import status_attributes as status_attributes
from workbench.logs.schema import QA, QA_KINDS, Box2D, Camera, Episode, Frame, Object

logger = logging.getLogger(__name__)

MAX_QUIRKS_KEPT = 10_000  # quirk records kept for check(); the counts are always complete
# quirks ``inspect --check`` counts as errors: a key frame without images cannot be built into anything
ERROR_QUIRKS = frozenset({"bad_image", "missing_image_paths"})
QUIRK_FIELDS = {  # the JSON field of a key frame each quirk concerns
    "bad_key_frame": "key_frames", "not_in_nuscenes": "key_frames", "duplicate_timestamp": "image_paths",
    "bad_image_paths": "image_paths", "missing_image": "image_paths", "bad_image": "image_paths",
    "timestamp_not_cam_front": "image_paths", "no_timestamp": "image_paths",
    "bad_key_object_infos": "key_object_infos", "bad_ctag": "key_object_infos", "ctag_coords": "key_object_infos",
    "unknown_category": "key_object_infos", "bad_2d_bbox": "key_object_infos", "duplicate_ctag": "key_object_infos",
    "join_unmatched": "key_object_infos", "bad_qa": "QA", "unknown_qa_kind": "QA", "can_gap": "image_paths",
    "missing_image_paths": "image_paths", "missing_qa": "QA", "missing_key_object_infos": "key_object_infos",
    "missing_2d_bbox": "key_object_infos",
}

CAMERAS = ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
_FALLBACK_STEP_US = 500_000  # DriveLM key frames are ~0.5-3 s apart; only used when no timestamp parses


@dataclass
class DriveLMOptions:
    """Options of the DriveLM reader (``options:`` in a dataset spec)."""

    json_file: str = ""  # which JSON in an input folder (needed only when it holds several DriveLM files)
    image_root: str = ""  # base folder of image_paths (default: the JSON's folder)
    nuscenes_root: str = ""  # join with the nuScenes tables here (empty: DriveLM alone)
    nuscenes_version: str = ""  # the nuScenes reader's ``version`` (table folder); empty = its auto-detection
    can_bus_root: str = ""  # passed to the nuScenes reader (controls) when joining
    nuscenes_options: dict[str, Any] = field(default_factory=dict)  # more options for the nuScenes reader
    join_iou: float = 0.5  # minimum 2D IoU to match a DriveLM key object to a nuScenes object
    # DriveLM alone + the nuScenes CAN bus: {DriveLM scene token: nuScenes scene name}, files under can_bus_root
    can_bus_scenes: dict[str, str] = field(default_factory=dict)
    can_max_gap_s: float = 0.5  # a key frame farther than this from every CAN message gets no ego state
    steer_deg_full_scale: float = 780.0  # steering-wheel degrees at |steer| = 1 (as for nuScenes)
    steer_sign: float = -1.0  # nuScenes wheel degrees are + for left turns; schema steer is + right
    brake_pressure_threshold: float = 1.0  # bar: brake_on above this (or brake_switch >= 2)
    brake_pressure_full_scale: float = 126.0  # bar at brake = 1


@register_reader
class DriveLMReader(DriveLMNuScenesMixin, LogReader):
    """Streams one Episode per DriveLM scene (see the module docstring)."""

    source = "drivelm"
    Options = DriveLMOptions

    def __init__(self, input_path: str | Path, cameras: list[str] | None = None, options: Any = None):
        super().__init__(input_path, cameras, options)
        unknown = sorted(set(self.cameras or []) - set(CAMERAS))
        if unknown:
            raise LogError(f"camera(s) {unknown} not in DriveLM-nuScenes; it has {list(CAMERAS)}", field="cameras")
        self.json_path = self._find_json(self.input_path.resolve())
        self.image_root = Path(self.options.image_root).resolve() if self.options.image_root else self.json_path.parent
        self.warning_counts: collections.Counter[str] = collections.Counter()
        self.quirks: list[tuple[str, str, str]] = []  # (key, record, message), the first MAX_QUIRKS_KEPT
        self._data: dict | None = None

    # -- input --------------------------------------------------------------------------------------
    def _find_json(self, path: Path) -> Path:
        if path.is_file():
            return path
        if self.options.json_file:
            p = path / self.options.json_file
            if not p.is_file():
                raise LogError("options.json_file not found", file=str(p))
            return p
        found = sorted(p for p in path.glob("*.json") if _looks_like_drivelm(p))
        if not found:
            found = sorted(p for p in path.glob("*/*.json") if _looks_like_drivelm(p))
        if len(found) == 1:
            return found[0]
        if not found:
            raise LogError("no DriveLM JSON here (expected {scene: {key_frames: ...}})", file=str(path))
        raise LogError(f"several DriveLM JSON files here {[p.name for p in found]}; set options.json_file",
                       file=str(path))

    def _load(self) -> dict:
        if self._data is None:
            try:
                with open(self.json_path) as fh:
                    data = json.load(fh)
            except json.JSONDecodeError as e:
                raise LogError(f"malformed JSON: {e.msg} (line {e.lineno})", file=str(self.json_path)) from None
            if not isinstance(data, dict):
                raise LogError(f"expected a mapping of scene tokens, got {type(data).__name__}",
                               file=str(self.json_path))
            self._data = data
        return self._data

    def _warn(self, key: str, record: str, msg: str) -> None:
        self.warning_counts[key] += 1
        if len(self.quirks) < MAX_QUIRKS_KEPT:
            self.quirks.append((key, record, msg))
        logger.warning("%s:%s: %s", self.json_path, record, msg)

    def episode_ids(self) -> list[str]:
        return list(self._load())

    # -- reading ------------------------------------------------------------------------------------
    def iter_episodes(self) -> Iterator[Episode]:
        data = self._load()
        o = self.options
        if o.can_bus_scenes and (o.nuscenes_root or not o.can_bus_root):
            raise LogError("options.can_bus_scenes needs options.can_bus_root and no nuscenes_root (a join with "
                           "the nuScenes tables takes its CAN bus from can_bus_root)", field="options.can_bus_scenes")
        nus = self._nuscenes_frames(data) if o.nuscenes_root else None
        for scene_token, scene in data.items():
            ep = self._episode(scene_token, scene, nus)
            if scene_token in o.can_bus_scenes:
                self._apply_can(ep, o.can_bus_scenes[scene_token])
            yield ep

    def _episode(self, scene_token: str, scene: Any, nus: dict[str, Frame] | None) -> Episode:
        if not isinstance(scene, dict) or not isinstance(scene.get("key_frames"), dict):
            raise LogError("scene has no key_frames mapping", file=str(self.json_path), record=scene_token,
                           field="key_frames")
        frames: list[Frame] = []
        log_name = ""
        for sample_token, kf in scene["key_frames"].items():
            record = f"{scene_token}/{sample_token}"
            if not isinstance(kf, dict):
                self._warn("bad_key_frame", record, "key frame is not an object; skipped")
                continue
            frame = self._frame(scene_token, sample_token, kf, record)
            log_name = log_name or frame.extras.get("log_name", "")
            if nus is not None:
                base = nus.get(sample_token)
                if base is None:
                    self._warn("not_in_nuscenes", record, "sample token not in the nuScenes tables; DriveLM-only frame")
                else:
                    frame = self._join(frame, base, record)
            frames.append(frame)
        # Sort by time; frames without a timestamp (-1) go last, in file order.
        timed = sorted((f for f in frames if f.timestamp_us >= 0), key=lambda f: f.timestamp_us)
        untimed = [f for f in frames if f.timestamp_us < 0]
        last = timed[-1].timestamp_us if timed else 0
        for f in untimed:
            last += _FALLBACK_STEP_US
            f.timestamp_us = last
        frames = timed + untimed
        for i, f in enumerate(frames):
            if i and f.timestamp_us <= frames[i - 1].timestamp_us:
                self._warn("duplicate_timestamp", f"{scene_token}/{f.token}", "timestamp not increasing; bumped")
                f.timestamp_us = frames[i - 1].timestamp_us + 1
            f.index = i
        desc = scene.get("scene_description")
        map_name = next((f.extras["nuscenes_map_name"] for f in frames if f.extras.get("nuscenes_map_name")),
                        map_name_from_log(log_name))
        return Episode(episode_id=scene_token, source=self.source, map_name=map_name,
                       frame_rate_hz=0.0, frames=frames,
                       extras={"scene_description": desc if isinstance(desc, str) else "", "log_name": log_name,
                               "drivelm_json": str(self.json_path), "joined_nuscenes": nus is not None})

    def _frame(self, scene_token: str, sample_token: str, kf: dict, record: str) -> Frame:
        cameras: dict[str, Camera] = {}
        timestamp = -1
        log_name = ""
        # A key frame without one of DriveLM's fields is kept but said (builds drop what they cannot use).
        for key, quirk, what in (("image_paths", "missing_image_paths", "no cameras: no sample can be built from it"),
                                 ("QA", "missing_qa", "no QA: left out of drivelm_qa dialogues"),
                                 ("key_object_infos", "missing_key_object_infos", "no objects: nothing to refer to")):
            if not kf.get(key):
                self._warn(quirk, record, f"key frame has no {key} ({what})")
        paths = kf.get("image_paths") or {}
        if not isinstance(paths, dict):
            self._warn("bad_image_paths", record, "image_paths is not a mapping; no cameras")
            paths = {}
        times: dict[str, int] = {}
        for cam, rel in paths.items():
            if not isinstance(rel, str):
                self._warn("bad_image_paths", record, f"image path of {cam} is not a string")
                continue
            parsed = parse_image_name(rel)
            if parsed:
                log_name = log_name or parsed[0]
                times[cam] = parsed[2]
            if self.cameras is not None and cam not in self.cameras:
                continue
            img = (self.image_root / rel).resolve()
            try:
                w, h = _image_size(img)
            except FileNotFoundError:
                self._warn("missing_image", record, f"missing image {img}; camera {cam} left out")
                continue
            except OSError as e:
                self._warn("bad_image", record, f"unreadable image {img} ({e}); camera {cam} left out")
                continue
            cameras[cam] = Camera(name=cam, image_path=str(img), width=w, height=h)
        if "CAM_FRONT" in times:
            timestamp = times["CAM_FRONT"]
        elif times:
            timestamp = min(times.values())
            self._warn("timestamp_not_cam_front", record, "no CAM_FRONT file name; timestamp from another camera")
        else:
            self._warn("no_timestamp", record, "no image file name with a timestamp; placed after the others")
        objects, infos = self._objects(kf.get("key_object_infos") or {}, cameras, record)
        qa = self._qa(kf.get("QA") or {}, record)
        # DriveLM alone has no ego state: Ego() is a placeholder that descriptions must not read as 0 m/s.
        extras: dict[str, Any] = {"log_name": log_name, "drivelm_objects": infos, "ego_known": False}
        return Frame(episode_id=scene_token, index=0, timestamp_us=timestamp, token=sample_token, cameras=cameras,
                     controls=None, command=None, objects=objects, qa=qa, extras=extras)

    def _objects(self, infos: Any, cameras: dict[str, Camera], record: str) -> tuple[list[Object], dict]:
        objects: list[Object] = []
        kept: dict[str, dict] = {}
        if not isinstance(infos, dict):
            self._warn("bad_key_object_infos", record, "key_object_infos is not a mapping")
            return objects, kept
        for tag_text, info in infos.items():
            tag = parse_ctag(tag_text)
            if tag is None or tag.num_coords < 0:
                self._warn("bad_ctag", record, f"unparsable c-tag {tag_text!r}; object dropped")
                continue
            if tag.num_coords != 2:
                self._warn("ctag_coords", record, f"c-tag {tag_text!r} has {tag.num_coords} coordinates (expected 2)")
            info = info if isinstance(info, dict) else {}
            src_cat = str(info.get("Category") or "")
            desc = str(info.get("Visual_description") or "")
            status = info.get("Status")
            category = refine_category(src_cat, desc)
            if category is None:
                self._warn("unknown_category", record, f"unknown DriveLM category {src_cat!r} for {tag.id}; 'other'")
                category = "other"
            boxes: dict[str, Box2D] = {}
            bbox = info.get("2d_bbox")
            box = self._clip_box(bbox, cameras.get(tag.camera))
            if box is not None:
                boxes[tag.camera] = Box2D(xyxy=box, visibility=1.0)
            elif bbox is not None:
                self._warn("bad_2d_bbox", record, f"unusable 2d_bbox {bbox!r} for {tag.id}")
            else:
                self._warn("missing_2d_bbox", record, f"{tag.id} has no 2d_bbox: it has no box to ground")
            if tag.id in kept:
                self._warn("duplicate_ctag", record, f"c-tag id {tag.id} appears twice; second kept as {tag.id}_dup")
                tag.id = f"{tag.id}_dup"
            objects.append(Object(track_id=tag.id, category=category, attributes=status_attributes(category, status, desc),
                                  boxes_2d=boxes, source_category=src_cat or None))
            kept[tag.id] = {"tag": tag.raw, "camera": tag.camera, "point": list(tag.point) if tag.point else None,
                            "status": status, "visual_description": desc}
        return objects, kept

    _clip_box = staticmethod(clip_box)  # the 2d_bbox clip (drivelm_parse), still a method of the reader

    def _qa(self, qa: Any, record: str) -> list[QA]:
        out: list[QA] = []
        if not isinstance(qa, dict):
            self._warn("bad_qa", record, "QA is not a mapping")
            return out
        for kind in qa:
            if kind not in QA_KINDS:
                self._warn("unknown_qa_kind", record, f"unknown QA kind {kind!r}; skipped")
        for kind in QA_KINDS:
            for i, item in enumerate(qa.get(kind) or []):
                if not isinstance(item, dict) or not isinstance(item.get("Q"), str) or not isinstance(item.get("A"), str):
                    self._warn("bad_qa", record, f"QA {kind}[{i}] has no Q/A strings; skipped")
                    continue
                out.append(QA(kind=kind, question=item["Q"], answer=item["A"]))
        return out

    # -- inspection ---------------------------------------------------------------------------------
    def check(self) -> list[Problem]:
        """Reads every scene and reports each quirk record (``scene/key_frame``) with the JSON field it concerns:
        a warning, except an image that exists but cannot be read (an error: the data is broken, not quirky);
        structural errors are errors. Past ``MAX_QUIRKS_KEPT`` records, one line per quirk gives the count."""
        self.warning_counts.clear()
        self.quirks.clear()
        problems: list[Problem] = []
        try:
            for _ in self.iter_episodes():
                pass
        except LogError as e:
            problems.append(Problem.from_error(e))
        file = str(self.json_path)
        for key, record, msg in self.quirks:
            problems.append(Problem("error" if key in ERROR_QUIRKS else "warning", f"{msg} [{key}]", file, record,
                                    QUIRK_FIELDS.get(key)))
        if sum(self.warning_counts.values()) > len(self.quirks):
            for key, n in sorted(self.warning_counts.items()):
                problems.append(Problem("error" if key in ERROR_QUIRKS else "warning",
                                        f"{n} record(s) with DriveLM quirk {key!r} in all (first "
                                        f"{MAX_QUIRKS_KEPT} listed)", file))
        return problems

    def summary_extras(self) -> dict[str, Any]:
        return {"warnings": dict(self.warning_counts), "json_file": str(self.json_path)}

    @classmethod
    def detect(cls, path: Path) -> bool:
        path = Path(path)
        if path.is_file():
            return path.suffix.lower() == ".json" and _looks_like_drivelm(path)
        if path.is_dir():
            return any(_looks_like_drivelm(p) for p in path.glob("*.json")) or \
                any(_looks_like_drivelm(p) for p in path.glob("*/*.json"))
        return False
