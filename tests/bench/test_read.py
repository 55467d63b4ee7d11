"""``workbench bench read``: load time and frames/s reported apart, on the bundled specs and on synthetic sets."""

import json
import sys
from pathlib import Path

import pytest

from workbench.bench.read import bench_devkit_tables, bench_synthetic, check_devkit_python
from workbench.cli import main
from workbench.errors import WorkbenchError
from workbench.logs.base import detect_source, open_reader
from workbench.logs.check import check_episodes
from workbench.testing.synthetic import make_carla_routes, make_nuscenes_tables

REPO = Path(__file__).resolve().parents[2]


def test_synthetic_nuscenes_tables_are_consistent_and_dense(tmp_path):
    info = make_nuscenes_tables(tmp_path, n_scenes=2, samples_per_scene=5, objects_per_sample=7, write_images=True)
    assert (info["samples"], info["sample_data"], info["annotations"]) == (10, 70, 70)
    assert detect_source(tmp_path) == "nuscenes"
    reader = open_reader("nuscenes", tmp_path)
    assert check_episodes(reader) == []  # references, numbers, timestamps, categories and images all clean
    eps = list(reader.iter_episodes())
    assert [len(e) for e in eps] == [5, 5] and all(len(f.cameras) == 6 and len(f.objects) == 7 for e in eps for f in e)
    # Tracks are static in the world: one instance per object across a scene, box velocity 0.
    f = eps[0].frames[2]
    assert len({o.track_id for o in f.objects}) == 7 and all(abs(o.velocity[0]) < 1e-9 for o in f.objects)
    assert sum(len(o.boxes_2d) for e in eps for g in e for o in g.objects) > 0


def test_synthetic_carla_routes_read(tmp_path):
    info = make_carla_routes(tmp_path, n_routes=2, frames_per_route=6, boxes_per_frame=3)
    assert info["frames"] == 12 and detect_source(tmp_path) == "carla"
    reader = open_reader("carla", tmp_path)
    assert check_episodes(reader) == []
    eps = list(reader.iter_episodes())
    assert [len(e) for e in eps] == [6, 6] and all(len(f.objects) == 3 and len(f.cameras) == 3 for e in eps for f in e)


def test_bench_synthetic_reports_load_and_frames_per_s_apart(tmp_path):
    nus, carla = bench_synthetic(tmp_path, nus_scenes=1, carla_routes=1, min_seconds=0.0)
    assert (nus["name"], nus["frames"], nus["objects"]) == ("synthetic-nuscenes", 40, 1600)
    assert nus["synthetic"]["cameras"] == 6 and nus["boxes_2d"] > 0
    assert nus["load_s"] > 0 and nus["read_s"] > 0
    assert nus["frames_per_s"] == pytest.approx(40 / nus["read_s"], rel=1e-2)  # read_s is rounded
    assert nus["frames_per_s_with_load"] == pytest.approx(40 / (nus["read_s"] + nus["load_s"]), rel=1e-2)
    assert nus["frames_per_s_with_load"] < nus["frames_per_s"]
    assert (carla["frames"], carla["objects"]) == (500, 5000) and carla["boxes_2d"] > 0


def test_cli_prints_a_table_and_writes_json(tmp_path, capsys):
    out = tmp_path / "read.json"
    assert main(["bench", "read", "--spec", str(REPO / "datasets" / "carla-tiny.yaml"), "--no-synthetic",
                 "--no-projection", "--min-seconds", "0", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "load s" in text and "frames/s" in text and "carla-tiny" in text
    [r] = json.loads(out.read_text())["readers"]
    assert (r["frames"], r["episodes"], r["images_checked"], r["images_ok"]) == (30, 3, 64, 64)


def test_devkit_tables_side_fails_loudly(tmp_path):
    make_nuscenes_tables(tmp_path, n_scenes=1, samples_per_scene=2, objects_per_sample=1)
    assert (tmp_path / "v1.0-trainval" / "map.json").is_file()  # the devkit's NuScenes() needs it
    with pytest.raises(WorkbenchError, match=r"(?s)nuscenes-devkit worker .* failed .*exit 1.*nuscenes"):
        bench_devkit_tables(sys.executable, tmp_path)  # this python has no nuscenes-devkit


def test_a_devkit_python_without_the_devkit_is_an_error_not_a_skip(tmp_path, capsys):
    out = tmp_path / "read.json"
    rc = main(["bench", "read", "--devkit-python", sys.executable, "--spec", str(REPO / "datasets" / "carla-tiny.yaml"),
               "--no-synthetic", "--min-seconds", "0", "--out", str(out)])
    assert rc == 2
    err = capsys.readouterr().err
    assert f"--devkit-python {sys.executable} cannot import nuscenes-devkit" in err and "devkit_venv.sh" in err
    assert not out.exists()
    with pytest.raises(WorkbenchError, match="cannot run it"):
        check_devkit_python(str(tmp_path / "no-such-python"))
