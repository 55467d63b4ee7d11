import hashlib
import json

import pytest

from workbench.errors import LogError
from workbench.logs.base import detect_source, open_reader
from workbench.logs.native import EpisodeWriter, NativeReader, write_episode


def test_round_trip_is_lossless(tmp_path, episode_factory):
    ep, images = episode_factory("route_a", n=4)
    out = write_episode(ep, tmp_path, images=images)
    assert (out / "episode.json").exists() and (out / "frames.jsonl").exists()
    [back] = list(NativeReader(tmp_path).iter_episodes())
    assert back.meta_dict() == ep.meta_dict()
    for a, b in zip(ep.frames, back.frames):
        da, db = a.to_dict(), b.to_dict()
        for d in (da, db):
            for cam in d["cameras"].values():
                cam.pop("image_path")
        assert da == db
    # Images are byte-exact PNGs of the arrays written.
    import cv2

    img = cv2.imread(back.frames[2].cameras["CAM_FRONT"].image_path)[:, :, ::-1]
    assert (img == images[2]["CAM_FRONT"]).all()
    # Writing the read-back episode again gives identical files (relative paths, same bytes).
    out2 = write_episode(back, tmp_path / "again")
    h = [hashlib.sha256((d / "frames.jsonl").read_bytes()).hexdigest() for d in (out, out2)]
    assert h[0] == h[1]


def test_finished_episode_is_never_overwritten(tmp_path, episode_factory):
    ep, images = episode_factory("e", n=2)
    write_episode(ep, tmp_path, images=images)
    with pytest.raises(FileExistsError):
        write_episode(ep, tmp_path, images=images)
    write_episode(ep, tmp_path, images=images, overwrite=True)


def test_killed_writer_leaves_no_episode(tmp_path, episode_factory):
    ep, images = episode_factory("e", n=3)
    w = EpisodeWriter(tmp_path, ep)
    w.add_frame(ep.frames[0], images[0])
    # No close(): a crash mid-episode. The reader sees nothing; a new writer starts the episode over.
    assert NativeReader(tmp_path).episode_ids() == []
    with pytest.raises(LogError, match="no native episodes"):
        list(NativeReader(tmp_path).iter_episodes())
    write_episode(ep, tmp_path, images=images)
    assert NativeReader(tmp_path).episode_ids() == ["e"]


def test_writer_rejects_non_increasing_timestamps(tmp_path, episode_factory):
    ep, images = episode_factory("e", n=2)
    ep.frames[1].timestamp_us = ep.frames[0].timestamp_us
    with pytest.raises(LogError) as e:
        write_episode(ep, tmp_path, images=images)
    assert e.value.field == "timestamp_us" and e.value.record == 1
    assert not (tmp_path / "e").exists() and not list(tmp_path.glob(".e*"))


def test_malformed_line_names_file_and_line(native_log):
    frames = native_log / "ep0" / "frames.jsonl"
    lines = frames.read_text().splitlines()
    lines[2] = lines[2][:40]
    frames.write_text("\n".join(lines) + "\n")
    with pytest.raises(LogError) as e:
        list(open_reader("native", native_log).iter_episodes())
    assert e.value.file == str(frames) and e.value.record == "line 3"


def test_unknown_field_names_field(native_log):
    frames = native_log / "ep1" / "frames.jsonl"
    lines = frames.read_text().splitlines()
    d = json.loads(lines[0])
    d["ego"]["sped"] = 3.0
    lines[0] = json.dumps(d)
    frames.write_text("\n".join(lines) + "\n")
    reader = open_reader("native", native_log / "ep1")
    with pytest.raises(LogError) as e:
        list(reader.iter_episodes())
    assert e.value.field == "ego.sped" and e.value.record == "line 1"


def test_detect_native(native_log):
    assert detect_source(native_log) == "native"
    assert detect_source(native_log / "ep0") == "native"
    assert open_reader("native", native_log, cameras=["NOPE"]).iter_frames().__next__().cameras == {}


def test_nested_episode_ids_round_trip(tmp_path, episode_factory):
    ep, images = episode_factory("weather_1/Town03_route_02", n=2)
    out = write_episode(ep, tmp_path, images=images)
    assert out.name == "weather_1__Town03_route_02"
    reader = NativeReader(tmp_path)
    assert reader.episode_ids() == ["weather_1/Town03_route_02"]
    assert next(reader.iter_episodes()).episode_id == "weather_1/Town03_route_02"


@pytest.mark.parametrize("encoder", ["fpng", "cv2"])
def test_png_encoders_are_lossless(tmp_path, monkeypatch, encoder):
    import cv2
    import numpy as np

    from workbench.logs import native

    if encoder == "fpng":
        pytest.importorskip("fpng")
    else:
        monkeypatch.setattr(native, "_fpng", lambda: None)
    img = np.random.default_rng(1).integers(0, 255, (37, 53, 3), dtype=np.uint8)
    img[5:20, 5:30] = (200, 30, 90)  # a flat patch, like a rendered vehicle
    native._encode_image(tmp_path / "a.png", img)
    assert (cv2.imread(str(tmp_path / "a.png"))[:, :, ::-1] == img).all()


def test_an_unfinished_collection_is_refused_until_finished(tmp_path, capsys):
    """A collection killed before its last episode (no stats.json yet) is not built into a finished bank."""
    from workbench.agent.memory_config import MemoryConfig
    from workbench.builders.memory.bank import build_memory
    from workbench.cli import main
    from workbench.config import load_config
    from workbench.errors import LogError
    from workbench.logs.spec import adhoc_spec
    from workbench.sim.recorder import CollectConfig, collect

    out = tmp_path / "sim"
    collect(load_config(CollectConfig, None, ["episodes=2", "sim.steps=3"]), out, progress=False)
    (out / "stats.json").unlink()  # as if killed before the last episode's stats
    with pytest.raises(LogError, match=r"unfinished collection \(2 of 2 planned"):
        build_memory(adhoc_spec("native", str(out)), tmp_path / "m", MemoryConfig())
    with pytest.raises(LogError, match="unfinished collection"):
        list(NativeReader(out).iter_episodes())
    assert main(["inspect", str(out), "--check", "--no-decode"]) == 1
    assert "unfinished collection" in capsys.readouterr().out
    spec = adhoc_spec("native", str(out), overrides=["options.allow_unfinished=true"])
    assert build_memory(spec, tmp_path / "m2", MemoryConfig())["records"] > 0
