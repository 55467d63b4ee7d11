"""Objects of a nuScenes / Lyft frame from ``sample_annotation``: ego-frame 3D boxes, categories, devkit-style box
velocities and per-camera 2D boxes (see the mapping in :mod:`workbench.logs.nuscenes`).

:class:`NuScenesObjectsMixin` is a base of :class:`workbench.logs.nuscenes.NuScenesReader`; it uses the reader's
``tables``, ``anns_by_sample``, ``category_source`` and ``options``.
"""

from __future__ import annotations

import numpy as np

from workbench.errors import LogError
from workbench.logs.categories import map_category
from workbench.logs.geometry import box_corners, global_boxes_to_sensor, project_boxes, quaternion_to_matrix
from workbench.logs.schema import Box2D, Box3D, Object

_MAX_VELOCITY_DT_S = 1.5  # the devkit's box_velocity max_time_diff


class NuScenesObjectsMixin:
    """The object (annotation) methods of the nuScenes / Lyft reader."""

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
