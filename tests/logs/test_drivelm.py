"""DriveLM reader on the real DriveLM-nuScenes excerpt (tests/fixtures/drivelm) and on quirk files derived from it."""

from __future__ import annotations

import copy
import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest

from workbench.errors import LogError
from workbench.logs.base import detect_source, open_reader
from workbench.logs.ctags import find_ctags, parse_ctag
from workbench.logs.drivelm import (
    DriveLMReader,
    map_name_from_log,
    parse_image_name,
    refine_category,
)
from workbench.logs.native import NativeReader, write_episode
from workbench.logs.schema import Box2D, Box3D, Camera, Ego, Frame, Object
from workbench.logs.spec import load_spec

REPO = Path(__file__).resolve().parents[2]
FIX = REPO / "tests" / "fixtures" / "drivelm"
JSON = FIX / "data" / "train_sample.json"
SCENE = "54cdaaae372d421fa4734d66f51a8c48"
WITH_IMAGES = "542eaf1fc9b34895a9e55fab57cb4cf4"  # the one key frame whose 6 images the fixture carries
ORDER = ["0dd14c14cea14dc1b0c0c9b0c9c7c4c3", WITH_IMAGES, "1b45a97a0e5e49fe9cd345dd4bd729c3",
         "d5e16062410f4e329d31a881b28e5c1c", "7abe79e5d3d745bcb237a4b7e03d1577"]


@pytest.fixture(scope="module")
def real():
    r = DriveLMReader(JSON)
    [ep] = list(r.iter_episodes())
    return r, ep


def _copy_fixture(tmp_path: Path) -> Path:
    """A writable copy of the fixture (JSON + images, same relative layout); returns the JSON path."""
    shutil.copytree(FIX, tmp_path / "drivelm")
    return tmp_path / "drivelm" / "data" / "train_sample.json"


def test_counts_of_the_real_excerpt(real):
    r, ep = real
    assert ep.episode_id == SCENE and ep.source == "drivelm"
    assert ep.extras["scene_description"].startswith("The ego vehicle proceeds along the current road")
    assert ep.extras["log_name"] == "n015-2018-08-03-15-00-36+0800" and ep.map_name == ""
    assert [f.token for f in ep] == ORDER  # sorted by the CAM_FRONT utime, not by file order
    assert [f.index for f in ep] == list(range(5))
    assert sum(len(f.objects) for f in ep) == 23
    assert [len(f.qa) for f in ep] == [92, 104, 99, 100, 84]
    f = ep.frames[1]
    kinds = [q.kind for q in f.qa]
    assert [kinds.count(k) for k in ("perception", "prediction", "planning", "behavior")] == [43, 37, 23, 1]
    assert f.controls is None and f.command is None and f.objects[0].box is None


def test_timestamps_from_cam_front_file_names(real):
    _, ep = real
    ts = [f.timestamp_us for f in ep]
    assert ts == [1533280036162460, 1533280039162460, 1533280042612460, 1533280045112460, 1533280048162460]
    assert all(b > a for a, b in zip(ts, ts[1:], strict=False))
    assert parse_image_name("../x/n015-2018-08-03-15-00-36+0800__CAM_BACK__1533280039187525.jpg") == (
        "n015-2018-08-03-15-00-36+0800", "CAM_BACK", 1533280039187525)
    assert parse_image_name("frame_0001.jpg") is None
    assert map_name_from_log("n008-2018-08-01-15-16-36-0400") == "boston-seaport"
    assert map_name_from_log("n015-2018-08-03-15-00-36+0800") == ""


def test_cameras_and_missing_images(real):
    r, ep = real
    f = ep.frames[1]
    assert sorted(f.cameras) == sorted(["CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK",
                                        "CAM_BACK_LEFT", "CAM_BACK_RIGHT"])
    cam = f.cameras["CAM_FRONT"]
    assert (cam.width, cam.height) == (1600, 900) and cam.intrinsics is None
    assert Path(cam.image_path).is_file() and Path(cam.image_path).is_absolute()
    # The other 4 key frames' images are not in the fixture: 24 warnings, cameras left out, no crash.
    assert all(not g.cameras for g in ep.frames if g.token != WITH_IMAGES)
    assert r.warning_counts["missing_image"] == 24
    assert r.summary_extras()["warnings"]["missing_image"] == 24


def test_ctags_objects_and_2d_boxes(real):
    _, ep = real
    tag = parse_ctag("<c1,CAM_FRONT,714.3,503.6>")
    assert (tag.id, tag.camera, tag.point, tag.num_coords) == ("c1", "CAM_FRONT", (714.3, 503.6), 2)
    assert parse_ctag("not a tag") is None
    odd = parse_ctag("<c3,CAM_BACK,1142.5,537.5,>")
    assert (odd.point, odd.num_coords) == ((1142.5, 537.5), 3)
    assert parse_ctag("<c4,CAM_BACK,x,1>").num_coords == -1
    f = ep.frames[1]
    objs = {o.track_id: o for o in f.objects}
    assert list(objs) == ["c1", "c2", "c3", "c4", "c5"]
    c1 = objs["c1"]
    assert (c1.category, c1.source_category, c1.attributes) == ("car", "Vehicle", ["vehicle.moving"])
    assert c1.boxes_2d["CAM_FRONT"].xyxy == (624.3, 469.4, 814.8, 537.8)
    assert c1.boxes_2d["CAM_FRONT"].visibility == 1.0 and c1.distance is None
    info = f.extras["drivelm_objects"]["c1"]
    assert info["camera"] == "CAM_FRONT" and info["point"] == [714.3, 503.6]
    assert info["visual_description"] == "Red car." and info["tag"] == "<c1,CAM_FRONT,714.3,503.6>"
    c5 = objs["c5"]  # "Traffic element" / "Red light."
    assert (c5.category, c5.attributes) == ("traffic_light", ["traffic_light.red"])
    # "No entry." is a sign; "White truck." a truck; an object in CAM_FRONT_RIGHT keeps its camera.
    d5 = {o.track_id: o for o in ep.frames[3].objects}
    assert d5["c5"].category == "traffic_sign" and d5["c1"].category == "truck"
    assert list(d5["c1"].boxes_2d) == ["CAM_FRONT_RIGHT"]
    assert refine_category("Traffic element", "Stop sign.") == "stop_sign"
    assert refine_category("Traffic element", "Orange traffic cone.") == "traffic_cone"
    assert refine_category("Traffic element", "Concrete barrier.") == "barrier"
    assert refine_category("Vehicle", "Motorbike rider.") == "motorcycle"
    assert refine_category("vehicle", "A blue bus.") == "bus"
    assert refine_category("Spaceship", "") is None


def test_qa_text_keeps_ctags_verbatim(real):
    _, ep = real
    raw = json.loads(JSON.read_text())[SCENE]["key_frames"][WITH_IMAGES]["QA"]
    f = ep.frames[1]
    assert [(q.question, q.answer) for q in f.qa if q.kind == "planning"] == [
        (x["Q"], x["A"]) for x in raw["planning"]]
    tagged = [q for q in f.qa if find_ctags(q.question + q.answer)]
    assert tagged, "the excerpt has QA mentioning c-tags"
    assert all(t in (q.question + q.answer) for q in tagged for t in find_ctags(q.question + q.answer))
    assert any("<c1,CAM_FRONT,714.3,503.6>" in q.question + q.answer for q in f.qa)


def test_quirks_are_warned_counted_and_survived(tmp_path, caplog):
    path = _copy_fixture(tmp_path)
    data = json.loads(path.read_text())
    kf = data[SCENE]["key_frames"][WITH_IMAGES]
    infos = kf["key_object_infos"]
    new = {}
    for k, v in infos.items():
        if k.startswith("<c1,"):
            k = "<c1,CAM_FRONT,714.3>"  # one coordinate
        elif k.startswith("<c2,"):
            k = "<c2,CAM_FRONT,993.3,503.3,7.0>"  # three coordinates
        elif k.startswith("<c3,"):
            v = dict(v, **{"2d_bbox": [1500.0, 480.0, 1700.0, 583.4]})  # crosses the right image border
        elif k.startswith("<c4,"):
            v = dict(v, **{"2d_bbox": [1.0, 2.0]})  # malformed
        new[k] = v
    new["<c6,CAM_FRONT,abc,def>"] = {"Category": "Vehicle", "Status": None, "Visual_description": "", "2d_bbox": None}
    kf["key_object_infos"] = new
    kf["image_paths"]["CAM_BACK"] = "../nuscenes/samples/CAM_BACK/gone__CAM_BACK__1.jpg"
    kf["QA"]["perception"].append({"Q": "Where is the answer?"})
    kf["QA"]["smalltalk"] = [{"Q": "hi", "A": "hello"}]
    path.write_text(json.dumps(data))
    r = DriveLMReader(path)
    with caplog.at_level(logging.WARNING, logger="workbench.logs.drivelm"):
        [ep] = list(r.iter_episodes())
    f = next(g for g in ep if g.token == WITH_IMAGES)
    objs = {o.track_id: o for o in f.objects}
    assert sorted(objs) == ["c1", "c2", "c3", "c4", "c5"]  # c6 (unparsable) dropped
    assert f.extras["drivelm_objects"]["c1"]["point"] is None
    assert f.extras["drivelm_objects"]["c2"]["point"] == [993.3, 503.3]
    assert objs["c1"].boxes_2d["CAM_FRONT"].xyxy == (624.3, 469.4, 814.8, 537.8)  # box kept despite the tag
    assert objs["c3"].boxes_2d["CAM_FRONT"].xyxy == (1500.0, 480.0, 1600.0, 583.4)  # clipped to the image
    assert objs["c4"].boxes_2d == {}
    assert "CAM_BACK" not in f.cameras and len(f.cameras) == 5
    assert len(f.qa) == 104  # the Q without A and the unknown kind are skipped
    w = r.warning_counts
    assert (w["ctag_coords"], w["bad_ctag"], w["bad_2d_bbox"], w["missing_image"]) == (2, 1, 1, 25)
    assert (w["bad_qa"], w["unknown_qa_kind"]) == (1, 1)
    assert sum(w.values()) == len([rec for rec in caplog.records if rec.levelno == logging.WARNING])
    problems = DriveLMReader(path).check()
    assert {p.severity for p in problems} == {"warning"} and any("ctag_coords" in p.message for p in problems)


def test_frames_without_timestamps_go_last(tmp_path):
    path = _copy_fixture(tmp_path)
    data = json.loads(path.read_text())
    kf = data[SCENE]["key_frames"]["0dd14c14cea14dc1b0c0c9b0c9c7c4c3"]
    kf["image_paths"] = {c: f"../nuscenes/samples/{c}/renamed.jpg" for c in kf["image_paths"]}
    path.write_text(json.dumps(data))
    r = DriveLMReader(path)
    [ep] = list(r.iter_episodes())
    assert ep.frames[-1].token == "0dd14c14cea14dc1b0c0c9b0c9c7c4c3"
    assert ep.frames[-1].timestamp_us == 1533280048162460 + 500_000
    assert r.warning_counts["no_timestamp"] == 1


def test_structural_errors_raise_with_the_file(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"scene": {"key_frames": ')
    with pytest.raises(LogError) as e:
        list(DriveLMReader(bad).iter_episodes())
    assert e.value.file == str(bad)
    bad.write_text(json.dumps({"scene": {"scene_description": "x", "key_frames": [1, 2]}}))
    with pytest.raises(LogError) as e:
        list(DriveLMReader(bad).iter_episodes())
    assert (e.value.record, e.value.field) == ("scene", "key_frames")


def test_detect_and_folder_input(tmp_path):
    assert DriveLMReader.detect(JSON) and DriveLMReader.detect(FIX / "data") and DriveLMReader.detect(FIX)
    assert detect_source(JSON) == "drivelm" and detect_source(FIX) == "drivelm"
    assert not DriveLMReader.detect(REPO / "tests" / "fixtures" / "carla_tiny")
    assert not DriveLMReader.detect(FIX / "PROVENANCE.md")
    assert DriveLMReader(FIX).json_path == JSON.resolve()
    # Two DriveLM files in one folder: ambiguous unless options.json_file says which.
    path = _copy_fixture(tmp_path)
    shutil.copy(path, path.with_name("test.json"))
    with pytest.raises(LogError, match="json_file"):
        DriveLMReader(path.parent)
    r = open_reader("drivelm", path.parent, options={"json_file": "test.json"})
    assert r.json_path.name == "test.json" and len(next(iter(r.iter_episodes()))) == 5
    with pytest.raises(LogError, match="CAM_TOP"):
        DriveLMReader(JSON, cameras=["CAM_TOP"])


def test_round_trip_through_native(tmp_path):
    r = DriveLMReader(JSON, cameras=["CAM_FRONT", "CAM_BACK"])
    [ep] = list(r.iter_episodes())
    ep.frames = [f for f in ep.frames if f.cameras]  # the frame whose images the fixture carries
    write_episode(ep, tmp_path)
    [back] = list(NativeReader(tmp_path).iter_episodes())
    assert back.meta_dict() == ep.meta_dict()
    for fa, fb in zip(ep.frames, back.frames, strict=True):
        da, db = fa.to_dict(), fb.to_dict()
        for d in (da, db):
            for cam in d["cameras"].values():
                cam.pop("image_path")
        assert json.loads(json.dumps(da)) == db
        assert sorted(fb.cameras) == ["CAM_BACK", "CAM_FRONT"]
        assert Path(fb.cameras["CAM_FRONT"].image_path).read_bytes() == Path(fa.cameras["CAM_FRONT"].image_path).read_bytes()


def test_dataset_spec():
    spec = load_spec(REPO / "datasets" / "drivelm-sample.yaml")
    r = spec.reader()
    [ep] = list(r.iter_episodes())
    assert len(ep) == 5 and all(len(f.cameras) == 6 for f in ep)  # every camera of every key frame
    assert r.warning_counts["missing_image"] == 0


def test_can_bus_scene_gives_ego_state():
    """DriveLM alone + scene-0368's CAN bus (named in the spec): speed, acceleration and controls per key frame.
    CAN speeds at the key frames (fixture PROVENANCE): 20.04, 11.41, 0, 0, 0 km/h; brake 0, 0, 5, 25, 25 bar."""
    spec = load_spec(REPO / "datasets" / "drivelm-sample.yaml")
    [ep] = list(spec.reader().iter_episodes())
    assert ep.extras["can_bus_scene"] == "scene-0368"
    speeds = [f.ego.speed for f in ep.frames]
    assert speeds == pytest.approx([20.04 / 3.6, 11.41 / 3.6, 0.0, 0.0, 0.0], abs=0.35)
    assert all(f.extras["ego_known"] and f.extras["ego_source"] == "can_bus:scene-0368" for f in ep.frames)
    assert ep.frames[0].ego.acceleration[0] < -0.5  # slowing down for the light
    assert [f.controls.brake_on for f in ep.frames][2:] == [True, True, True]
    assert ep.frames[0].controls.brake_on is False
    # Alone, without the CAN bus, the ego state stays unknown (and the descriptions say nothing about it).
    plain = load_spec(REPO / "datasets" / "drivelm-sample.yaml")
    plain.options = {}
    [ep2] = list(plain.reader().iter_episodes())
    assert not any(f.extras["ego_known"] for f in ep2.frames) and all(f.controls is None for f in ep2.frames)
    bad = load_spec(REPO / "datasets" / "drivelm-sample.yaml")
    bad.options = {**bad.options, "can_bus_scenes": {ep.episode_id: "scene-9999"}}
    with pytest.raises(LogError, match="scene-9999_vehicle_monitor.json"):
        list(bad.reader().iter_episodes())


def _nuscenes_like_frame(cam: Camera) -> Frame:
    """A calibrated frame as the nuScenes reader gives it: one car straight ahead whose 3D box projects onto
    DriveLM's c1 box, one with its own 2D box elsewhere."""
    # Car 20 m ahead; with a pinhole camera at the ego origin the box projects near the image centre.
    car = Object(track_id="inst-car", category="car", box=Box3D((20.0, 0.0, 0.0), (4.0, 2.0, 1.5), 0.0),
                 velocity=(3.0, 0.0), attributes=["vehicle.moving"], distance=20.0, source_category="vehicle.car")
    other = Object(track_id="inst-ped", category="pedestrian", box=Box3D((8.0, 5.0, 0.0), (0.6, 0.6, 1.8)),
                   boxes_2d={"CAM_FRONT": Box2D((10.0, 10.0, 40.0, 90.0))}, distance=9.4)
    return Frame(episode_id="scene-0368", index=0, timestamp_us=1533280039150000, token=WITH_IMAGES,
                 cameras={"CAM_FRONT": cam}, ego=Ego(position=(1.0, 2.0, 0.0), speed=3.2), objects=[car, other],
                 extras={"nuscenes_episode_id": "scene-0368"})


def test_join_adopts_nuscenes_box_of_best_iou_match():
    # The join logic on a hand-built nuScenes-style frame (the nuScenes reader is tested in test_nuscenes.py).
    k = np.array([[1000.0, 0.0, 800.0], [0.0, 1000.0, 450.0], [0.0, 0.0, 1.0]])
    cam_to_ego = np.eye(4)
    cam_to_ego[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]
    cam = Camera("CAM_FRONT", "/nowhere.jpg", 1600, 900, intrinsics=k.tolist(), cam_to_ego=cam_to_ego.tolist())
    base = _nuscenes_like_frame(cam)
    proj = DriveLMReader._project(base.objects[0], cam)
    assert proj is not None
    r = DriveLMReader(JSON)
    data = copy.deepcopy(r._load())
    kf = data[SCENE]["key_frames"][WITH_IMAGES]
    first = next(iter(kf["key_object_infos"]))
    kf["key_object_infos"][first]["2d_bbox"] = [v + 3.0 for v in proj.xyxy]  # a near-perfect match for c1
    ep = r._episode(SCENE, data[SCENE], {WITH_IMAGES: base})
    f = next(g for g in ep if g.token == WITH_IMAGES)
    assert f.ego.speed == 3.2 and f.timestamp_us == 1533280039150000 and f.cameras["CAM_FRONT"].intrinsics
    assert f.episode_id == SCENE and len(f.qa) == 104
    c1 = f.objects[0]
    assert c1.track_id == "c1" and c1.box == base.objects[0].box and c1.distance == 20.0
    assert c1.attributes == ["vehicle.moving"]
    info = f.extras["drivelm_objects"]["c1"]
    assert info["nuscenes_track_id"] == "inst-car" and info["iou"] > 0.8
    assert f.extras["drivelm_objects"]["c2"]["nuscenes_track_id"] is None
    # Key objects first, then the unmatched nuScenes objects; the matched one is not repeated.
    assert [o.track_id for o in f.objects] == ["c1", "c2", "c3", "c4", "c5", "inst-ped"]
    assert r.warning_counts["join_unmatched"] == 4
    # Tokens the tables lack fall back to DriveLM-only frames with a warning.
    assert r.warning_counts["not_in_nuscenes"] == 4
    assert next(g for g in ep if g.token == ORDER[0]).controls is None


def _write_nuscenes_tables(root: Path, tokens: list[str], t0_us: list[int]) -> Path:
    """A minimal v1.0 table set (1 scene, one sample per token, CAM_FRONT + LIDAR_TOP, one car 20 m ahead)."""
    folder = root / "v1.0-mini"
    folder.mkdir(parents=True)
    t: dict[str, list[dict]] = {k: [] for k in ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor",
                                                "sensor", "sample_annotation", "instance", "category", "log",
                                                "attribute", "visibility", "map")}
    t["log"].append({"token": "log0", "logfile": "n015-2018-08-03-15-00-36+0800", "vehicle": "n015",
                     "date_captured": "2018-08-03", "location": "singapore-onenorth"})
    t["map"].append({"token": "map0", "log_tokens": ["log0"], "category": "semantic_prior", "filename": ""})
    t["sensor"] += [{"token": "s_cam", "channel": "CAM_FRONT", "modality": "camera"},
                    {"token": "s_lid", "channel": "LIDAR_TOP", "modality": "lidar"}]
    t["calibrated_sensor"] += [
        {"token": "cs_cam", "sensor_token": "s_cam", "translation": [0.0, 0.0, 1.5],
         "rotation": [0.5, -0.5, 0.5, -0.5], "camera_intrinsic": [[1000.0, 0, 800.0], [0, 1000.0, 450.0], [0, 0, 1]]},
        {"token": "cs_lid", "sensor_token": "s_lid", "translation": [0.0, 0.0, 1.8], "rotation": [1.0, 0, 0, 0],
         "camera_intrinsic": []}]
    t["category"].append({"token": "cat_car", "name": "vehicle.car", "description": ""})
    t["attribute"].append({"token": "att_mov", "name": "vehicle.moving", "description": ""})
    t["visibility"].append({"token": "4", "level": "v80-100", "description": ""})
    n = len(tokens)
    t["instance"].append({"token": "inst_car", "category_token": "cat_car", "nbr_annotations": n,
                          "first_annotation_token": "ann0", "last_annotation_token": f"ann{n - 1}"})
    t["scene"].append({"token": SCENE, "log_token": "log0", "nbr_samples": n, "first_sample_token": tokens[0],
                       "last_sample_token": tokens[-1], "name": "scene-0368", "description": "synthetic"})
    for i, (tok, ts) in enumerate(zip(tokens, t0_us, strict=True)):
        prev_tok, next_tok = (tokens[i - 1] if i else ""), (tokens[i + 1] if i + 1 < n else "")
        t["sample"].append({"token": tok, "timestamp": ts, "prev": prev_tok, "next": next_tok, "scene_token": SCENE})
        t["ego_pose"].append({"token": f"ep{i}", "timestamp": ts, "translation": [5.0 * i, 0.0, 0.0],
                              "rotation": [1.0, 0, 0, 0]})
        for ch, cs, fname in (("CAM_FRONT", "cs_cam", f"samples/CAM_FRONT/x__CAM_FRONT__{ts}.jpg"),
                              ("LIDAR_TOP", "cs_lid", f"samples/LIDAR_TOP/x__LIDAR_TOP__{ts}.pcd.bin")):
            t["sample_data"].append({
                "token": f"sd_{ch}_{i}", "sample_token": tok, "ego_pose_token": f"ep{i}",
                "calibrated_sensor_token": cs, "timestamp": ts, "fileformat": fname.rsplit(".", 1)[-1],
                "is_key_frame": True, "height": 900 if ch == "CAM_FRONT" else 0,
                "width": 1600 if ch == "CAM_FRONT" else 0, "filename": fname,
                "prev": f"sd_{ch}_{i - 1}" if i else "", "next": f"sd_{ch}_{i + 1}" if i + 1 < n else ""})
        t["sample_annotation"].append({
            "token": f"ann{i}", "sample_token": tok, "instance_token": "inst_car", "visibility_token": "4",
            "attribute_tokens": ["att_mov"], "translation": [5.0 * i + 20.0, 0.0, 1.5], "size": [2.0, 4.0, 1.5],
            "rotation": [1.0, 0, 0, 0], "prev": f"ann{i - 1}" if i else "", "next": f"ann{i + 1}" if i + 1 < n else "",
            "num_lidar_pts": 100, "num_radar_pts": 0})
    for name, rows in t.items():
        (folder / f"{name}.json").write_text(json.dumps(rows))
    return root


def test_join_with_nuscenes_tables(tmp_path):
    path = _copy_fixture(tmp_path)
    data = json.loads(path.read_text())
    kf = data[SCENE]["key_frames"][WITH_IMAGES]
    c1 = next(k for k in kf["key_object_infos"] if k.startswith("<c1,"))
    # The synthetic car (4 x 2 x 1.5 m, 20 m ahead, camera 1.5 m up) projects to about [744.4, 408.3, 855.6, 491.7].
    kf["key_object_infos"][c1]["2d_bbox"] = [746.0, 410.0, 854.0, 490.0]
    path.write_text(json.dumps(data))
    tokens = ORDER[:3]
    ts = [1533280036150000, 1533280039150000, 1533280042600000]
    nus = _write_nuscenes_tables(tmp_path / "nuscenes_tables", tokens, ts)
    r = DriveLMReader(path, options={"nuscenes_root": str(nus)})
    [ep] = list(r.iter_episodes())
    assert ep.episode_id == SCENE and ep.map_name == "singapore-onenorth" and ep.extras["joined_nuscenes"]
    assert [f.token for f in ep] == ORDER
    f = ep.frames[1]
    assert f.timestamp_us == ts[1] and f.ego.position == pytest.approx((5.0, 0.0, 0.0))
    assert f.cameras["CAM_FRONT"].intrinsics[0][0] == 1000.0
    # The tables carry no images: the joined camera falls back to DriveLM's copy of the same image.
    assert Path(f.cameras["CAM_FRONT"].image_path).is_file()
    assert len(f.qa) == 104 and f.extras["nuscenes_episode_id"] == "scene-0368"
    c1o = f.objects[0]
    assert c1o.track_id == "c1" and c1o.box.center == pytest.approx((20.0, 0.0, 1.5))
    assert c1o.distance == pytest.approx(20.0) and "vehicle.moving" in c1o.attributes
    info = f.extras["drivelm_objects"]["c1"]
    assert info["nuscenes_track_id"] == "inst_car" and info["iou"] > 0.9
    assert c1o.boxes_2d["CAM_FRONT"].xyxy == (746.0, 410.0, 854.0, 490.0)  # DriveLM's own box is kept
    assert f.command == "LANE_FOLLOW"  # from the nuScenes reader
    assert len(f.objects) == 5  # the matched nuScenes car is not listed twice
    # Frames 0 and 2 are joined but their key objects match nothing (no car there in DriveLM's boxes).
    assert ep.frames[0].objects[-1].box is not None  # the unmatched nuScenes car is kept after the key objects
    assert r.warning_counts["not_in_nuscenes"] == 2
    assert all(g.controls is None and g.cameras == {} for g in ep.frames[3:])
    assert ep.frames[3].timestamp_us == 1533280045112460


def test_key_frames_missing_a_field_are_said_not_dropped_silently(tmp_path):
    path = _copy_fixture(tmp_path)
    data = json.loads(path.read_text())
    frames = list(data[SCENE]["key_frames"].values())
    del frames[0]["QA"]
    frames[1]["key_object_infos"] = {}
    del frames[2]["image_paths"]
    first = next(iter(frames[3]["key_object_infos"].values()))
    first.pop("2d_bbox", None)
    path.write_text(json.dumps(data))
    problems = DriveLMReader(path).check()
    quirks = {p.message.rsplit("[", 1)[-1].rstrip("]"): p for p in problems}
    assert {"missing_qa", "missing_key_object_infos", "missing_image_paths", "missing_2d_bbox"} <= set(quirks)
    assert quirks["missing_image_paths"].severity == "error" and quirks["missing_qa"].severity == "warning"
    assert quirks["missing_image_paths"].field == "image_paths" and quirks["missing_qa"].field == "QA"
