import json
import shutil
from pathlib import Path

import pytest

from workbench.cli import main
from workbench.testing.synthetic import make_nuscenes_tables


def test_inspect_json_and_check_exit_codes(native_log, capsys):
    assert main(["inspect", str(native_log), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["summary"]["source"] == "native" and out["summary"]["frames"] == 12
    assert main(["inspect", str(native_log), "--check"]) == 0
    assert "0 error(s)" in capsys.readouterr().out
    (native_log / "ep1" / "images" / "CAM_FRONT" / "000003.png").unlink()
    assert main(["inspect", str(native_log), "--check", "--json"]) == 1
    res = json.loads(capsys.readouterr().out)
    assert res["errors"] == 1 and res["problems"][0]["record"] == "ep1/3"


def test_inspect_bad_path_is_a_clear_error(tmp_path, capsys):
    assert main(["inspect", str(tmp_path / "nope")]) == 2
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["inspect", str(tmp_path / "empty")]) == 2
    assert "cannot tell the source type" in capsys.readouterr().err


def test_inspect_spec_with_unknown_key(tmp_path, native_log, capsys):
    spec = tmp_path / "s.yaml"
    spec.write_text(f"name: x\nsource: native\ninput: {native_log}\ncolour: red\n")
    assert main(["inspect", str(spec)]) == 2
    assert "unknown key(s) ['colour']" in capsys.readouterr().err
    spec.write_text(f"name: x\nsource: native\ninput: {native_log}\n")
    assert main(["inspect", str(spec), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["summary"]["episodes"] == 2


# ---------------------------------------------------------------- the bad-input corpus, per source, through the CLI
FIX = Path(__file__).resolve().parents[1] / "fixtures"


def _check(capsys, *args) -> tuple[int, list[dict]]:
    rc = main(["inspect", *map(str, args), "--check", "--json"])
    res = json.loads(capsys.readouterr().out)
    return rc, [p for p in res["problems"] if p["severity"] == "error"]


def _nus(tmp_path: Path) -> Path:
    make_nuscenes_tables(tmp_path / "nus", n_scenes=1, samples_per_scene=4, objects_per_sample=2, write_images=True)
    return tmp_path / "nus"


def _edit_table(root: Path, table: str, fn) -> None:
    path = root / "v1.0-trainval" / f"{table}.json"
    rows = json.loads(path.read_text())
    fn(rows)
    path.write_text(json.dumps(rows))


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])


def _cam_file(root: Path, i: int) -> Path:
    return sorted((root / "samples" / "CAM_FRONT").glob("*.jpg"))[i]


NUSCENES_CASES = {
    # name: (edit, expected file name, record, field, message part)
    "truncated_jpeg": (lambda r: _truncate(_cam_file(r, 2)), "scene-0001__CAM_FRONT__1530000001008000.jpg",
                       "scene-0001/2", "cameras.CAM_FRONT.image_path",
                       "does not decode"),
    "missing_camera_file": (lambda r: _cam_file(r, 1).unlink(), "sample_data.json", "sd0_1_CAM_FRONT", "filename",
                            "image file missing"),
    "nan_pose": (lambda r: _edit_table(r, "ego_pose", lambda rows: rows[8]["translation"].__setitem__(1, float("nan"))),
                 "ego_pose.json", "sd0_1_CAM_FRONT", "translation", "finite"),
    "nan_box_size": (lambda r: _edit_table(r, "sample_annotation", lambda rows: rows[3]["size"].__setitem__(0, -1.0)),
                     "sample_annotation.json", "a0_1_1", "size", "> 0"),
    "duplicate_timestamps": (lambda r: _edit_table(r, "sample", lambda rows: rows[2].__setitem__(
        "timestamp", rows[1]["timestamp"])), "sample.json", "s0_2", "timestamp", "strictly increasing"),
    "unknown_category": (lambda r: _edit_table(r, "category", lambda rows: rows[0].__setitem__("name", "vehicle.ufo")),
                         "category.json", "cat0", "name", "unknown nuscenes category 'vehicle.ufo'"),
    "malformed_json": (lambda r: (r / "v1.0-trainval" / "instance.json").write_text("[{"), "instance.json", None, None,
                       "cannot read table"),
    "broken_reference": (lambda r: _edit_table(r, "sample_annotation", lambda rows: rows[0].__setitem__(
        "instance_token", "gone")), "sample_annotation.json", "a0_0_0", "instance_token", "'gone' points to no instance"),
}


def test_clean_synthetic_nuscenes_has_no_problems(tmp_path, capsys):
    rc, errors = _check(capsys, _nus(tmp_path))
    assert (rc, errors) == (0, [])


@pytest.mark.parametrize("case", sorted(NUSCENES_CASES))
def test_nuscenes_bad_input_corpus(tmp_path, capsys, case):
    edit, file, record, field, message = NUSCENES_CASES[case]
    root = _nus(tmp_path)
    edit(root)
    rc, errors = _check(capsys, root)
    assert rc == 1
    hits = [e for e in errors if e["record"] == record and e["field"] == field and message in e["message"]]
    assert hits, errors
    assert file is None or Path(hits[0]["file"]).name == file
    assert len({e["message"] for e in errors if e["record"] == record}) == len(
        [e for e in errors if e["record"] == record])  # never the same finding twice


def _can(root: Path, fn=None) -> Path:
    samples = json.loads((root / "v1.0-trainval" / "sample.json").read_text())
    t0, t1 = samples[0]["timestamp"], samples[-1]["timestamp"]
    msgs = [{"utime": t, "vehicle_speed": 36.0, "steering": 10.0, "brake": 0, "brake_switch": 1, "throttle": 100}
            for t in range(t0 - 100_000, t1 + 100_000, 20_000)]
    if fn:
        fn(msgs)
    (root / "can_bus").mkdir()
    (root / "can_bus" / "scene-0001_vehicle_monitor.json").write_text(json.dumps(msgs))
    return root / "can_bus"


def test_can_bus_nan_and_duplicate_utime(tmp_path, capsys):
    root = _nus(tmp_path)
    can = _can(root, lambda m: m[7].__setitem__("steering", float("nan")))
    rc, errors = _check(capsys, root, "--source", "nuscenes", f"can_bus_root={can}")
    assert rc == 1 and [(Path(e["file"]).name, e["record"], e["field"]) for e in errors] == [
        ("scene-0001_vehicle_monitor.json", 7, "steering")]
    assert "not a finite number: nan" in errors[0]["message"]
    shutil.rmtree(can)
    _can(root, lambda m: m[5].__setitem__("utime", m[4]["utime"]))
    assert main(["inspect", str(root), "--source", "nuscenes", f"can_bus_root={can}", "--check", "--json"]) == 0
    [w] = [p for p in json.loads(capsys.readouterr().out)["problems"] if p["field"] == "utime"]
    assert w["severity"] == "warning" and "1 duplicate utime, first at message 5" in w["message"]


def _carla(tmp_path: Path) -> Path:
    shutil.copytree(FIX / "carla_tiny", tmp_path / "carla")
    return tmp_path / "carla"


def _measurement(root: Path, i: int, **kw) -> Path:
    path = root / "Town05_route_00" / "measurements" / f"{i:04d}.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), **kw}))
    return path


CARLA_CASES = {
    "truncated_png": (lambda r: (r / "Town05_route_00" / "rgb_left" / "0004.png").write_bytes(
        (r / "Town05_route_00" / "rgb_left" / "0004.png").read_bytes()[:40]), "Town05_route_00/4",
        "cameras.CAM_FRONT_LEFT.image_path", "does not decode"),
    "missing_camera_file": (lambda r: (r / "Town05_route_00" / "rgb_front" / "0003.png").unlink(), 3,
                            "cameras.CAM_FRONT", "missing camera image"),
    "nan": (lambda r: _measurement(r, 5, speed=float("nan")), 5, "speed", "non-finite"),
    "malformed_json": (lambda r: (r / "Town05_route_00" / "measurements" / "0002.json").write_text("{x"), 2, None,
                       "malformed JSON"),
    "unknown_command": (lambda r: _measurement(r, 1, command=9), 1, "command", "not a RoadOption"),
}


@pytest.mark.parametrize("case", sorted(CARLA_CASES))
def test_carla_bad_input_corpus(tmp_path, capsys, case):
    edit, record, field, message = CARLA_CASES[case]
    root = _carla(tmp_path)
    edit(root)
    rc, errors = _check(capsys, root)
    assert rc == 1 and any(e["record"] == record and e["field"] == field and message in e["message"]
                           and "Town05_route_00" in e["file"] for e in errors), errors
    if case == "truncated_png":  # an image problem names the image file
        assert errors[0]["file"].endswith("Town05_route_00/rgb_left/0004.png")


def test_native_malformed_json_under_check_is_reported_as_json(native_log, capsys):
    path = native_log / "ep1" / "frames.jsonl"
    lines = path.read_text().splitlines()
    lines[2] = lines[2][:-5]
    path.write_text("\n".join(lines) + "\n")
    rc, errors = _check(capsys, native_log)
    assert rc == 1 and [(Path(e["file"]).name, e["record"]) for e in errors] == [("frames.jsonl", "line 3")]
    assert "malformed JSON" in errors[0]["message"] and "ep1" in errors[0]["file"]


def test_drivelm_bad_inputs(tmp_path, capsys):
    shutil.copytree(FIX / "drivelm", tmp_path / "dl")
    js = tmp_path / "dl" / "data" / "train_sample.json"
    rc, errors = _check(capsys, js)
    assert (rc, errors) == (0, [])
    img = sorted((tmp_path / "dl" / "nuscenes" / "samples" / "CAM_FRONT").glob("*.jpg"))[0]
    img.write_bytes(img.read_bytes()[:60])  # header gone: the reader cannot even size it
    rc, errors = _check(capsys, js)
    assert rc == 1 and len(errors) == 1 and errors[0]["field"] == "image_paths" and "[bad_image]" in errors[0]["message"]
    assert errors[0]["record"].count("/") == 1 and img.name in errors[0]["message"]  # scene/key_frame
    js.write_text('{"scene": ')
    rc, errors = _check(capsys, js)
    assert rc == 1 and errors[0]["file"] == str(js) and "malformed JSON" in errors[0]["message"]


def test_text_output_caps_each_kind_of_problem():
    from workbench.logs.inspect import format_problems

    probs = [{"severity": "error", "message": f"'t{i}' points to no sample record", "file": "/d/sample.json",
              "record": f"s{i}", "field": "next"} for i in range(25)]
    probs.append({"severity": "warning", "message": "no CAN", "file": None, "record": "scene-0001", "field": "can_bus"})
    lines = format_problems(probs).splitlines()
    assert lines[0] == "[error] /d/sample.json:s0:next: 't0' points to no sample record"
    assert len(lines) == 12 and lines[10] == "[warning] scene-0001:can_bus: no CAN"
    assert lines[11] == "[error] ... 15 more sample.json:next problem(s) like the above (--json lists all)"


def test_inspect_check_verifies_a_built_folder(tmp_path, capsys):
    from workbench.testing.tiny_contrastive import make_tiny_contrastive

    built = make_tiny_contrastive(tmp_path / "con", {"train": 2, "val": 1})
    assert main(["inspect", str(built), "--check"]) == 0
    assert "every file matches its sha256" in capsys.readouterr().out
    first = next(built.glob("images/*/*.png"))
    first.write_bytes(first.read_bytes()[:-1] + b"\0")  # same size, other bytes
    assert main(["inspect", str(built)]) == 0  # sizes only
    assert main(["inspect", str(built), "--check"]) == 2
    assert "changed since the build" in capsys.readouterr().err
    (built / "manifest.json").unlink()
    (built / "shards").mkdir()
    assert main(["inspect", str(built), "--check"]) == 2
    assert "an unfinished build" in capsys.readouterr().err
