"""Reader for CARLA frame folders in the layout of TransFuser / TCP-style datasets (source ``"carla"``).

Layout
------
```
ROOT/                                a dataset root: route folders at any depth (≤ 4), each one episode
  Town05_route_00/                   episode_id = path relative to ROOT ("." parts joined with "/")
    rgb/0000.png  or rgb_front/ ...  one folder per camera; the camera name is the folder name, mapped by
    rgb_left/0000.png ...            ``Options.camera_names`` (rgb/rgb_front -> CAM_FRONT, rgb_left ->
    rgb_right/ rgb_rear/             CAM_FRONT_LEFT, rgb_right -> CAM_FRONT_RIGHT, rgb_rear -> CAM_BACK)
    measurements/0000.json           one per saved frame; the frame number is the file stem
    boxes/0000.json                  optional 3D boxes (also found as 3d_bbs/ or label_raw/)
    results.json                     optional leaderboard result, kept in Episode.extras["results"]
```
A ROOT that is itself a route folder (it holds ``measurements/``) is read as one episode. Each folder is
listed once (``os.scandir``), so a 100k-frame set costs one directory listing per camera, no O(N²).

Measurements (``measurements/NNNN.json``)
-----------------------------------------
``x, y, theta, speed, steer, throttle, brake, command`` are required; everything else
(``target_speed``, ``x_command``/``y_command``, ``target_point``, ``gps_x``, ``next_command`` ...) is
kept verbatim in ``Frame.extras``. TransFuser's 2022 ``pos_global`` ([x, y], same convention as x/y) is
used when ``x``/``y`` are absent. TransFuser's 2021 agent writes ``str(dict)`` (a Python literal, not
JSON) into these files; that is accepted too.

* **Pose** (``Options.pose_convention``):

  - ``"gps"`` (default; what TransFuser and TCP save: ``x, y = _get_position(gps)`` = (latitude,
    longitude) offsets in metres, so x points **north** and y **east**; ``theta`` = the IMU compass in
    radians, 0 = north, **clockwise** positive). World position = (y, x) (east, north), heading =
    π/2 − theta.
  - ``"carla"``: ``x, y`` in the CARLA world frame (left-handed: x east, **y south**, i.e. y points to
    the right of x) and ``theta`` = the CARLA yaw in radians (positive turns from +x towards +y,
    clockwise seen from above). World position = (x, −y), heading = −theta.

  Both give the same right-handed world frame: X = CARLA +x (east), Y = CARLA −y (north), heading
  counter-clockwise positive, z = 0 (the files carry no altitude). A car driving along CARLA +y
  therefore moves along our −Y with heading −π/2.
* ``speed`` m/s. Ego velocity in the ego frame is (speed, 0): the saved frames are 0.5 s apart, and a
  finite difference of positions over a curve points along the chord, not the heading, so it would
  invent a side-slip. ``Options.velocity_from_positions`` switches to central differences of the world
  positions rotated into the ego frame (vx, vy) with ``speed`` kept from the file. ``yaw_rate`` (rad/s)
  and ``acceleration[0]`` (m/s², from speed) are always central differences; ``acceleration[1]`` = 0.
* ``steer`` in [-1, 1], positive = right: the CARLA convention is the schema's, no conversion.
  ``throttle`` [0, 1]; ``brake`` a float [0, 1] or a bool (TransFuser's autopilot saves a bool);
  ``brake_on`` = brake > ``Options.brake_threshold`` (default 0.5).
* ``command``: CARLA ``RoadOption`` 1..6 = LEFT, RIGHT, STRAIGHT, LANEFOLLOW, CHANGELANELEFT,
  CHANGELANERIGHT, mapped in that order to ``NAV_COMMANDS``; -1 (VOID) gives ``None`` with a warning.
* Timestamps: frame number / ``Options.frame_rate_hz`` in µs. Default 2.0 Hz: TransFuser's and TCP's
  agents run CARLA at 20 Hz and save every 10th step (``frame = self.step // 10``).

Cameras
-------
Intrinsics from the horizontal field of view, camera mounts (``Options.mounts``; default TransFuser's 2021
autopilot sensors) and ``cam_to_ego``: see :mod:`workbench.logs.carla_geometry`.
Image width/height come from the image header (PIL opens lazily and never decodes pixels), by default
from the first image of each camera in each route (CARLA's resolution is fixed per sensor;
``size_check="every"`` reads every header), or from the mount when ``trust_options_size``.

3D boxes (``boxes/NNNN.json``, ``3d_bbs/`` or ``label_raw/``)
--------------------------------------------------------------
Read, converted to our ego frame and projected into the cameras (``boxes_2d``; ``project_boxes: false``
turns that off) as described in :mod:`workbench.logs.carla_boxes`.

Bad input
---------
Malformed JSON, a missing or non-finite field, an unknown command or a missing camera image raise
:class:`LogError` naming the file, the frame number and the field. With ``skip_bad`` the frame (or, for a
missing image, only that camera) is dropped with a warning and counted in ``warning_counts``
(``summary_extras()``).
"""

from __future__ import annotations

import collections
import json
import logging
import math
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from workbench.errors import ConfigError, LogError
from workbench.logs.base import LogReader, Problem, register_reader

# Moved to carla_boxes / carla_files / carla_geometry and imported back, so every name stays importable
# from here ("X as X": re-exported only, unused in this module).
from workbench.logs.carla_boxes import EGO_CLASSES as EGO_CLASSES
from workbench.logs.carla_boxes import _project_into_cameras, _read_boxes
from workbench.logs.carla_files import (
    BOX_DIRS,
    IMAGE_EXTS,
    MEASUREMENTS_DIR,
    _finite,
    _frame_files,
    _image_size,
    _is_route_dir,
    _load_json_or_literal,
    _Route,
    find_route_dirs,
)
from workbench.logs.carla_files import MAX_DEPTH as MAX_DEPTH
from workbench.logs.carla_geometry import _BODY_FROM_CV as _BODY_FROM_CV
from workbench.logs.carla_geometry import (
    DEFAULT_CAMERA_NAMES,
    DEFAULT_MOUNTS,
    CameraMount,
    _wrap,
    cam_to_ego_from_mount,
    intrinsics_from_fov,
)
from workbench.logs.schema import NAV_COMMANDS, Camera, Controls, Ego, Episode, Frame, Object

logger = logging.getLogger(__name__)

REQUIRED_FIELDS = ("x", "y", "theta", "speed", "steer", "throttle", "brake", "command")
_TOWN_RE = re.compile(r"town(\d+)(hd)?", re.IGNORECASE)


@dataclass
class CarlaOptions:
    """Options of the CARLA frame-folder reader (``options:`` in a dataset spec)."""

    frame_rate_hz: float = 2.0  # saved frames per second (TransFuser/TCP: 20 Hz simulation, every 10th step)
    pose_convention: Literal["gps", "carla"] = "gps"  # gps (TransFuser/TCP: x north, y east, theta = compass) | carla (world x, y, yaw)
    camera_names: dict[str, str] = field(default_factory=dict)  # folder -> camera name; merged over the defaults
    mounts: dict[str, CameraMount] = field(default_factory=dict)  # folder -> mount; merged over DEFAULT_MOUNTS
    default_mount: CameraMount = field(default_factory=CameraMount)  # for camera folders in neither table
    trust_options_size: bool = False  # width/height from the mount instead of the image header
    size_check: Literal["first", "every"] = "first"  # first (header of each camera's first image per route) | every
    brake_threshold: float = 0.5  # brake_on = brake > this
    velocity_from_positions: bool = False  # (vx, vy) from central differences of positions instead of (speed, 0)
    map_name: str = ""  # CARLA town; default: "TownNN" found in the route path, else ""
    skip_bad: bool = False  # warn and count bad frames/images instead of raising
    project_boxes: bool = True  # Object.boxes_2d: 3D boxes projected into each camera (devkit convention)

    def validate(self) -> None:
        if not self.frame_rate_hz > 0:
            raise ConfigError(f"carla.options.frame_rate_hz must be > 0, got {self.frame_rate_hz}")


def command_from_road_option(value: Any) -> str | None:
    """CARLA RoadOption 1..6 -> NAV_COMMANDS name; -1 (VOID) -> None. Raises ValueError otherwise."""
    if isinstance(value, bool):
        raise ValueError(f"command {value!r} is not a RoadOption 1..6")
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if not isinstance(value, int):
        raise ValueError(f"command {value!r} is not a RoadOption 1..6")
    if value == -1:
        return None
    if 1 <= value <= len(NAV_COMMANDS):
        return NAV_COMMANDS[value - 1]
    raise ValueError(f"command {value} is not a RoadOption 1..6 (or -1 VOID)")


@register_reader
class CarlaReader(LogReader):
    """Streams one Episode per CARLA route folder (see the module docstring for layout and conventions)."""

    source = "carla"
    Options = CarlaOptions

    def __init__(self, input_path: str | Path, cameras: list[str] | None = None, options: Any = None):
        super().__init__(input_path, cameras, options)
        self.warning_counts: collections.Counter[str] = collections.Counter()
        self._names = {**DEFAULT_CAMERA_NAMES, **self.options.camera_names}
        self._mounts = {**DEFAULT_MOUNTS, **self.options.mounts}
        self._calib: dict[tuple[str, int, int], tuple[list, list]] = {}

    # -- discovery ----------------------------------------------------------------------------------
    def _routes(self) -> list[Path]:
        routes = find_route_dirs(self.input_path.resolve())  # absolute image paths, as the schema wants
        if not routes:
            raise LogError("no CARLA route folders here (expected ROUTE/measurements/NNNN.json)",
                           file=str(self.input_path))
        return routes

    def _episode_id(self, route: Path) -> str:
        rel = route.relative_to(self.input_path.resolve()).as_posix()
        return route.name if rel == "." else rel

    def camera_name(self, folder: str) -> str:
        return self._names.get(folder, folder)

    def _scan(self, route: Path) -> _Route:
        cams: dict[str, dict[int, str]] = {}
        boxes_dir = None
        with os.scandir(route) as it:
            subdirs = sorted(e.name for e in it if e.is_dir())
        for name in subdirs:
            if name.startswith("rgb"):
                if self.cameras is not None and self.camera_name(name) not in self.cameras and name not in self.cameras:
                    continue
                cams[name] = _frame_files(route / name, IMAGE_EXTS)
            elif name in BOX_DIRS and boxes_dir is None:
                boxes_dir = name
        if self.cameras is not None:
            have = {self.camera_name(n) for n in cams} | set(cams)
            missing = [c for c in self.cameras if c not in have]
            if missing:
                msg = (f"camera(s) {missing} not in this route; it has "
                       f"{sorted(self.camera_name(n) for n in subdirs if n.startswith('rgb'))}")
                if not self.options.skip_bad:
                    raise LogError(msg, file=str(route), field="cameras")
                self._warn("missing_camera", f"{route}: {msg}")
        return _Route(route, self._episode_id(route), _frame_files(route / MEASUREMENTS_DIR, (".json",)), cams,
                      boxes_dir, _frame_files(route / boxes_dir, (".json",)) if boxes_dir else {})

    def episode_ids(self) -> list[str]:
        return [self._episode_id(r) for r in self._routes()]

    # -- reading ------------------------------------------------------------------------------------
    def _warn(self, key: str, msg: str) -> None:
        self.warning_counts[key] += 1
        logger.warning(msg)

    def iter_episodes(self) -> Iterator[Episode]:
        for route in self._routes():
            yield self.read_route(route)

    def _map_name(self, route: Path) -> str:
        if self.options.map_name:
            return self.options.map_name
        m = None
        for part in reversed(route.resolve().parts):
            m = _TOWN_RE.search(part)
            if m:
                break
        return f"Town{int(m.group(1)):02d}{'HD' if m.group(2) else ''}" if m else ""

    def read_route(self, route: Path) -> Episode:
        """Read one route folder into an Episode (frames hold image paths only)."""
        r = self._scan(route)
        frames: list[Frame] = []
        sizes: dict[str, tuple[int, int]] = {}
        for frame_no in sorted(r.measurements):
            try:
                frame = self._read_frame(r, frame_no, sizes)
            except LogError as e:
                if not self.options.skip_bad:
                    raise
                self._warn("bad_frame", f"skipping frame: {e}")
                continue
            frame.index = len(frames)
            frames.append(frame)
        self._derivatives(frames)
        extras: dict[str, Any] = {"route_path": str(route)}
        results = route / "results.json"
        if results.exists():
            try:
                extras["results"] = json.loads(results.read_text())
            except json.JSONDecodeError as e:
                if not self.options.skip_bad:
                    raise LogError(f"malformed JSON: {e.msg}", file=str(results)) from None
                self._warn("bad_results_json", f"{results}: malformed JSON, ignored")
        return Episode(episode_id=r.episode_id, source=self.source, map_name=self._map_name(route),
                       frame_rate_hz=self.options.frame_rate_hz, frames=frames, extras=extras)

    def _read_frame(self, r: _Route, frame_no: int, sizes: dict[str, tuple[int, int]]) -> Frame:
        path = r.path / MEASUREMENTS_DIR / r.measurements[frame_no]
        m = _load_json_or_literal(path, frame_no)
        if not isinstance(m, dict):
            raise LogError(f"expected a JSON object, got {type(m).__name__}", file=str(path), record=frame_no)
        if "x" not in m and "y" not in m and isinstance(m.get("pos_global"), (list, tuple)) and len(m["pos_global"]) >= 2:
            m = {**m, "x": m["pos_global"][0], "y": m["pos_global"][1]}  # TransFuser 2022 layout
        vals = {k: _finite(m, k, path, frame_no) for k in REQUIRED_FIELDS if k != "command"}
        if "command" not in m:
            raise LogError("missing field", file=str(path), record=frame_no, field="command")
        try:
            command = command_from_road_option(m["command"])
        except ValueError as e:
            raise LogError(str(e), file=str(path), record=frame_no, field="command") from None
        if command is None:
            self._warn("void_command", f"{path}: command -1 (VOID), frame {frame_no} has no command")
        if self.options.pose_convention == "gps":
            position = (vals["y"] + 0.0, vals["x"] + 0.0, 0.0)  # + 0.0 turns -0.0 into 0.0
            heading = _wrap(math.pi / 2 - vals["theta"])
        else:
            position = (vals["x"] + 0.0, -vals["y"] + 0.0, 0.0)
            heading = _wrap(-vals["theta"])
        speed = vals["speed"]
        if speed < 0:
            raise LogError(f"negative speed {speed}", file=str(path), record=frame_no, field="speed")
        if not -1.0 - 1e-6 <= vals["steer"] <= 1.0 + 1e-6:
            raise LogError(f"steer {vals['steer']} outside [-1, 1]", file=str(path), record=frame_no, field="steer")
        controls = Controls(steer=max(-1.0, min(1.0, vals["steer"])), throttle=vals["throttle"], brake=vals["brake"],
                            brake_on=vals["brake"] > self.options.brake_threshold)
        extras = {k: v for k, v in m.items() if k not in REQUIRED_FIELDS}
        extras["frame_number"] = frame_no
        cameras, objects = self._cameras(r, frame_no, sizes), self._objects(r, frame_no)
        if self.options.project_boxes and cameras and objects:
            _project_into_cameras(objects, cameras)
        return Frame(episode_id=r.episode_id, index=0,
                     timestamp_us=round(frame_no * 1e6 / self.options.frame_rate_hz),
                     token=os.path.splitext(r.measurements[frame_no])[0], cameras=cameras,
                     ego=Ego(position=position, heading=heading, speed=speed, velocity=(speed, 0.0)),
                     controls=controls, command=command, objects=objects, extras=extras)

    def _cameras(self, r: _Route, frame_no: int, sizes: dict[str, tuple[int, int]]) -> dict[str, Camera]:
        out: dict[str, Camera] = {}
        for folder, files in r.cameras.items():
            name = self.camera_name(folder)
            fname = files.get(frame_no)
            if fname is None:
                where = r.path / folder
                if not self.options.skip_bad:
                    raise LogError(f"missing camera image for frame {frame_no}", file=str(where), record=frame_no,
                                   field=f"cameras.{name}")
                self._warn("missing_camera_file", f"{where}: no image for frame {frame_no}, camera {name} left out")
                continue
            img = os.path.join(r.path, folder, fname)
            mount = self._mounts.get(folder, self.options.default_mount)
            if self.options.trust_options_size:
                w, h = mount.width, mount.height
            elif self.options.size_check == "first" and folder in sizes:
                w, h = sizes[folder]
            else:
                try:
                    w, h = _image_size(Path(img))
                except OSError as e:
                    raise LogError(f"cannot read image header: {e}", file=img, record=frame_no,
                                   field=f"cameras.{name}") from None
                sizes[folder] = (w, h)
            k, pose = self._calibration(folder, mount, w, h)
            out[name] = Camera(name=name, image_path=img, width=w, height=h,
                               intrinsics=[row[:] for row in k], cam_to_ego=[row[:] for row in pose])
        return out

    def _calibration(self, folder: str, mount: CameraMount, w: int, h: int) -> tuple[list, list]:
        # Cached: the same for every frame of a camera (copied per frame so frames never share lists).
        key = (folder, w, h)
        if key not in self._calib:
            self._calib[key] = (intrinsics_from_fov(w, h, mount.fov), cam_to_ego_from_mount(mount))
        return self._calib[key]

    def _objects(self, r: _Route, frame_no: int) -> list[Object]:
        fname = r.boxes.get(frame_no)
        if fname is None or r.boxes_dir is None:
            return []
        return _read_boxes(r.path / r.boxes_dir / fname, frame_no)

    def _derivatives(self, frames: list[Frame]) -> None:
        """Central differences (one-sided at the ends) for yaw rate, acceleration and optionally velocity."""
        n = len(frames)
        if n < 2:
            return
        for i, f in enumerate(frames):
            a, b = frames[max(i - 1, 0)], frames[min(i + 1, n - 1)]
            dt = (b.timestamp_us - a.timestamp_us) / 1e6
            yaw_rate = _wrap(b.ego.heading - a.ego.heading) / dt
            accel = (b.ego.speed - a.ego.speed) / dt
            velocity = f.ego.velocity
            if self.options.velocity_from_positions:
                dx = (b.ego.position[0] - a.ego.position[0]) / dt
                dy = (b.ego.position[1] - a.ego.position[1]) / dt
                c, s = math.cos(f.ego.heading), math.sin(f.ego.heading)
                velocity = (c * dx + s * dy, -s * dx + c * dy)
            f.ego = Ego(position=f.ego.position, heading=f.ego.heading, speed=f.ego.speed, velocity=velocity,
                        acceleration=(accel, 0.0), yaw_rate=yaw_rate)

    # -- inspection ---------------------------------------------------------------------------------
    def check(self) -> list[Problem]:
        """Listing-level problems (frames without measurements, cameras with missing frames) and every
        measurement/box file that does not parse."""
        problems: list[Problem] = []
        for route in self._routes():
            r = self._scan(route)
            mset = set(r.measurements)
            if not r.cameras:
                problems.append(Problem("warning", "route has no rgb* camera folder", file=str(route)))
            for folder, files in r.cameras.items():
                missing = sorted(mset - set(files))
                if missing:
                    problems.append(Problem("error", f"{len(missing)} frame(s) with measurements but no image "
                                            f"(first: {missing[:5]})", file=str(route / folder), record=missing[0]))
                orphans = sorted(set(files) - mset)
                if orphans:
                    problems.append(Problem("warning", f"{len(orphans)} image(s) without measurements "
                                            f"(first: {orphans[:5]})", file=str(route / folder), record=orphans[0]))
            for frame_no in sorted(mset):
                try:
                    self._read_frame(_Route(r.path, r.episode_id, r.measurements, {}, r.boxes_dir, r.boxes),
                                     frame_no, {})
                except LogError as e:
                    problems.append(Problem.from_error(e))
        return problems

    def summary_extras(self) -> dict[str, Any]:
        return {"warnings": dict(self.warning_counts)}

    @classmethod
    def detect(cls, path: Path) -> bool:
        path = Path(path)
        if not path.is_dir():
            return False
        routes = [path] if _is_route_dir(path) else find_route_dirs(path)[:1]
        if not routes:
            return False
        r = routes[0]
        with os.scandir(r) as it:
            has_cam = any(e.is_dir() and e.name.startswith("rgb") for e in it)
        return has_cam and bool(_frame_files(r / MEASUREMENTS_DIR, (".json",)))
