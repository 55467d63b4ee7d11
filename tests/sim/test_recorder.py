"""Collection: determinism, parallel = serial, box projection against the image, atomic resume, round trip, stats."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from workbench.errors import ConfigError
from workbench.logs.native import NativeReader, finished_episode_dirs
from workbench.logs.schema import CATEGORIES, LANE_RELATIONS, META_ACTIONS, NAV_COMMANDS, Frame
from workbench.sim.highway import SimConfig
from workbench.sim.recorder import CollectConfig, collect, collection_stats, episode_seed, plan

REPO = Path(__file__).resolve().parents[2]
SIM = {"steps": 10, "image_width": 320, "image_height": 180, "pixels_per_metre": 4.0, "vehicles": 8}
SCENARIOS = ["highway", "merge", "roundabout", "intersection"]


def _cfg(episodes: int = 4) -> CollectConfig:
    return CollectConfig(scenarios=SCENARIOS, episodes=episodes, seed=11, sim=SimConfig(**SIM))


def _digest(ep_dir: Path) -> dict[str, str]:
    out = {"frames.jsonl": hashlib.sha256((ep_dir / "frames.jsonl").read_bytes()).hexdigest()}
    for p in sorted((ep_dir / "images").rglob("*.png")):
        out[str(p.relative_to(ep_dir))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


@pytest.fixture(scope="module")
def collected(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "c"
    summary = collect(_cfg(), out, workers=1, progress=False)
    assert summary["written"] == 4 and summary["skipped"] == 0
    return out


def test_episode_seeds_are_independent_of_the_plan_size():
    assert [t.seed for t in plan(_cfg(3))] == [t.seed for t in plan(_cfg(6))][:3]
    assert len({episode_seed(11, i) for i in range(100)}) == 100
    assert [t.scenario for t in plan(_cfg(5))] == SCENARIOS + ["highway"]


def test_same_seed_same_bytes_and_parallel_equals_serial(collected, tmp_path):
    again = tmp_path / "again"
    summary = collect(_cfg(), again, workers=2, progress=False)  # spawned workers, episodes out of order
    assert summary["written"] == 4
    a = {d.name: _digest(d) for d in finished_episode_dirs(collected)}
    b = {d.name: _digest(d) for d in finished_episode_dirs(again)}
    assert sorted(a) == sorted(b) and len(a) == 4
    assert a == b


def test_round_trip_through_native_reader(collected):
    episodes = list(NativeReader(collected).iter_episodes())
    assert sorted(e.map_name for e in episodes) == sorted(SCENARIOS)
    for ep in episodes:
        assert ep.source == "highway" and ep.frame_rate_hz == 2.0
        assert ep.extras["cameras"]["BEV"]["pixels_per_metre"] == 4.0
        lines = (collected / ep.episode_id / "frames.jsonl").read_text().splitlines()
        assert len(lines) == len(ep.frames) >= 2
        for line, frame in zip(lines, ep.frames, strict=True):
            d = json.loads(line)
            again = Frame.from_dict(d).to_dict()
            assert again == d  # strict schema round trip, nothing lost
            assert frame.timestamp_us == frame.index * 500_000
            assert frame.meta_action in META_ACTIONS and frame.command in NAV_COMMANDS
            assert -1.0 <= frame.controls.steer <= 1.0 and 0 <= frame.controls.brake <= 1
            assert not (frame.controls.throttle > 0 and frame.controls.brake > 0)
            assert abs(frame.extras["accel_mps2"]) <= 6.0 + 1e-9  # bounded acceleration
            assert os.path.isfile(frame.cameras["BEV"].image_path)
            assert frame.cameras["BEV"].width == 320 and frame.cameras["BEV"].height == 180
            for o in frame.objects:
                assert o.category in CATEGORIES and o.lane_relation in LANE_RELATIONS
                assert o.distance <= 60.0
        ids = [o.track_id for f in ep.frames for o in f.objects]
        assert ids and all(i[0] in "vo" for i in ids)


def test_relative_velocity_is_logged_and_matches_the_motion(collected):
    """extras.object_relative_velocity = Object.velocity - Ego.velocity (ego frame), for every object; on the
    straight highway it matches the change of the relative position between frames."""
    ep = next(e for e in NativeReader(collected).iter_episodes() if e.map_name == "highway")
    compared = 0
    for f, g in zip(ep.frames, ep.frames[1:], strict=False):
        rel = f.extras["object_relative_velocity"]
        assert sorted(rel) == sorted(o.track_id for o in f.objects)
        for o in f.objects:
            assert rel[o.track_id] == pytest.approx([o.velocity[0] - f.ego.velocity[0], o.velocity[1] - f.ego.velocity[1]],
                                                    abs=2e-4)
            nxt = next((p for p in g.objects if p.track_id == o.track_id), None)
            straight = max(abs(f.ego.heading), abs(g.ego.heading), abs(f.ego.yaw_rate), abs(g.ego.yaw_rate)) < 0.005
            if nxt is None or not straight:  # the ego frame rotates while the ego changes lane
                continue
            moved = (nxt.box.center[0] - o.box.center[0]) / 0.5
            mean_rel = (rel[o.track_id][0] + g.extras["object_relative_velocity"][o.track_id][0]) / 2
            assert moved == pytest.approx(mean_rel, abs=0.5)
            compared += 1
    assert compared >= 3


def test_inspect_check_passes(collected, capsys):
    from workbench.cli import main
    from workbench.logs.check import check_episodes

    assert [p for p in check_episodes(NativeReader(collected)) if p.severity == "error"] == []
    capsys.readouterr()
    assert main(["inspect", str(collected), "--check"]) == 0  # decodes every image too
    assert "check: 0 error(s)" in capsys.readouterr().out


def test_boxes_cover_the_rendered_vehicles(collected):
    import cv2
    from highway_env.vehicle.graphics import VehicleGraphics as VG

    colours = [VG.BLUE, VG.YELLOW, VG.RED]
    colours += [tuple(VG.lighten(c)) for c in colours]  # headlights
    checked = 0
    for ep_dir in finished_episode_dirs(collected):
        for line in (ep_dir / "frames.jsonl").read_text().splitlines():
            f = json.loads(line)
            img = cv2.imread(str(ep_dir / f["cameras"]["BEV"]["image_path"]))[:, :, ::-1]
            mask = np.zeros(img.shape[:2], bool)
            for c in colours:
                mask |= np.all(img == np.array(c[:3], np.uint8), axis=2)
            any_car = mask | np.all(img == np.array(VG.EGO_COLOR, np.uint8), axis=2)  # the ego may cover a car
            covered = np.zeros_like(mask)
            for o in f["objects"]:
                b = o["boxes_2d"].get("BEV")
                if b is None:
                    continue
                x1, y1, x2, y2 = b["xyxy"]
                covered[max(0, int(np.floor(y1 - 1.5))):int(np.ceil(y2 + 1.5)),
                        max(0, int(np.floor(x1 - 1.5))):int(np.ceil(x2 + 1.5))] = True
                if b["visibility"] == 1.0 and o["source_category"] != "Obstacle":
                    # A rotated car fills only part of its axis-aligned box: compare with the exact fill.
                    length, width = o["box"]["size"][:2]
                    fill = length * width * 4.0**2 / ((x2 - x1) * (y2 - y1))
                    inner = any_car[int(np.ceil(y1)):int(np.floor(y2)), int(np.ceil(x1)):int(np.floor(x2))]
                    assert inner.mean() > 0.6 * fill, (ep_dir.name, f["index"], o["track_id"])  # the box is on the car
                    checked += 1
            stray = mask & ~covered
            assert stray.sum() == 0, (ep_dir.name, f["index"], np.argwhere(stray)[:5])  # every car pixel is boxed
    assert checked >= 10


def test_stats_show_diverse_labels(collected):
    stats = collection_stats(collected)
    assert sorted(stats) == sorted(SCENARIOS)
    for s in stats.values():
        assert sum(s["meta_action"].values()) == s["frames"] == sum(s["steer"].values()) == sum(s["brake"].values())
    seen = {a for s in stats.values() for a, n in s["meta_action"].items() if n}
    assert len(seen) >= 3
    turning = sum(n for sc in ("roundabout", "intersection") for k, n in stats[sc]["steer"].items()
                  if k in ("[-1,-0.1)", "[0.1,1)"))
    assert turning > 0  # junctions give real steering
    commands = {c for s in stats.values() for c in s["command"]}
    assert commands & {"LEFT", "RIGHT", "STRAIGHT"} and "LANE_FOLLOW" in commands


def test_killed_collection_keeps_finished_episodes_and_resumes(collected, tmp_path):
    out = tmp_path / "killed"
    args = [sys.executable, "-m", "workbench.cli", "collect", "--scenario", ",".join(SCENARIOS), "--episodes", "40",
            "--seed", "11", "--out", str(out), "--no-progress", "--workers", "2",
            *[f"sim.{k}={v}" for k, v in SIM.items()]]
    proc = subprocess.Popen(args, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    children_file = Path(f"/proc/{proc.pid}/task/{proc.pid}/children")
    workers: list[int] = []
    try:
        deadline = time.time() + 60
        while time.time() < deadline and len(finished_episode_dirs(out)) < 1:
            time.sleep(0.05)
        if children_file.exists():
            workers = [int(x) for x in children_file.read_text().split()]
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    # The spawned workers die with the collection instead of finishing their episodes as orphans.
    deadline = time.time() + 10
    while time.time() < deadline and any(Path(f"/proc/{w}").exists() for w in workers):
        time.sleep(0.1)
    assert not [w for w in workers if Path(f"/proc/{w}").exists()]
    finished = finished_episode_dirs(out)
    assert 1 <= len(finished) < 40
    for d in finished:  # every published episode is whole
        meta = json.loads((d / "episode.json").read_text())
        assert meta["num_frames"] == len((d / "frames.jsonl").read_text().splitlines())
    # Resume the first four (same settings; a larger --episodes earlier is fine) and compare with a clean run.
    summary = collect(_cfg(), out, workers=1, progress=False)
    assert summary["skipped"] == min(4, len(finished)) and summary["written"] == 4 - summary["skipped"]
    for d in finished_episode_dirs(collected):
        assert _digest(out / d.name) == _digest(d)
    with pytest.raises(ConfigError, match="different settings"):
        collect(CollectConfig(scenarios=SCENARIOS, episodes=4, seed=12, sim=SimConfig(**SIM)), out, progress=False)


def test_headless_rendering_is_forced(monkeypatch, collected):
    from workbench.sim import ensure_headless

    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")  # dummy renders black frames with highway-env 1.12
    ensure_headless()
    assert os.environ["SDL_VIDEODRIVER"] == "offscreen"
    assert os.environ["SDL_NO_SIGNAL_HANDLERS"] == "1"  # else SDL swallows SIGTERM: `kill PID` would not stop it
    import cv2

    img = cv2.imread(str(next((collected / "highway-11-00000" / "images" / "BEV").glob("*.png"))))
    assert img.std() > 10  # road, lane markings and cars, not a black frame


def test_writer_thread_and_inline_write_the_same_bytes(tmp_path):
    from workbench.sim.highway import SimConfig
    from workbench.sim.recorder import EpisodeTask, record_episode

    cfg = SimConfig(scenario="highway", steps=4, image_width=96, image_height=64, vehicles=4)
    for mode in (True, False):
        timings: dict[str, float] = {}
        record_episode(EpisodeTask(0, "highway", 5, "ep"), cfg, tmp_path / str(mode), write_thread=mode, timings=timings)
        assert set(timings) == {"simulate", "render", "observe", "write"} and timings["write"] > 0
    assert _digest(tmp_path / "True" / "ep") == _digest(tmp_path / "False" / "ep")
