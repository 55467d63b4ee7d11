"""``inspect --check`` of the nuScenes / Lyft reader: broken references between tables, duplicate tokens, sample
chains out of time order, non-finite numbers, unmapped categories, missing camera images and CAN bus problems.

:class:`NuScenesCheckMixin` is a base of :class:`workbench.logs.nuscenes.NuScenesReader`; it uses the reader's
``tables``, indices (``samples_by_scene``, ``keyframes``), cameras, ``dataroot``, ``options`` and its
``_scenes`` / ``_ordered_samples`` / ``_can_for_scene`` methods.
"""

from __future__ import annotations

import math

import numpy as np

from workbench.errors import LogError
from workbench.logs.base import Problem
from workbench.logs.categories import lookup

# Reference fields whose name does not say the table they point to.
_REF_TARGETS = {"first_sample_token": "sample", "last_sample_token": "sample",
                "first_annotation_token": "sample_annotation", "last_annotation_token": "sample_annotation",
                "log_tokens": "log", "attribute_tokens": "attribute"}
_CHAINED = ("sample", "sample_data", "sample_annotation")  # tables with prev/next links to themselves
_CHAIN_FIELDS = frozenset({"prev", "next", "first_sample_token", "last_sample_token", "first_annotation_token",
                           "last_annotation_token"})
_CHAIN_HINT = (" (a prev/next/first/last link: expected in an excerpt of a larger table set; samples are "
               "ordered by timestamp, box velocity needs the links)")
# Numeric fields whose values must all be finite (checked by ``check``; size must also be > 0).
_NUMERIC_FIELDS = {"ego_pose": ("translation", "rotation"), "calibrated_sensor": ("translation", "rotation"),
                   "sample_annotation": ("translation", "size", "rotation")}


class NuScenesCheckMixin:
    """The ``check`` methods of the nuScenes / Lyft reader."""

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
