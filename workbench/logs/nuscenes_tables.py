"""nuScenes / Lyft table loading: the table names, the JSON tables of one version folder with their token index
(:class:`Tables`), finding the version folder, and the official devkit scene splits (:func:`official_split`).

Used by :mod:`workbench.logs.nuscenes` (the reader); the names are re-exported there.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from workbench.errors import LogError
from workbench.logs import canbus
from workbench.logs.base import Problem, read_json_list

REQUIRED_TABLES = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor",
                   "sample_annotation", "instance", "category", "log")
OPTIONAL_TABLES = ("attribute", "visibility", "map")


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
            rows = read_json_list(path, "table")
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
