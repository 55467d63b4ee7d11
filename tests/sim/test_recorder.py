"""Collection: determinism, parallel = serial, box projection against the image, atomic resume, round trip, stats."""

from __future__ import annotations

import hashlib
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from workbench.agent.vocabulary import OBSTACLES
from workbench.errors import ConfigError
from workbench.logs.native import NativeReader, finished_episode_dirs
from workbench.logs.schema import CATEGORIES, LANE_RELATIONS, META_ACTIONS, NAV_COMMANDS, Frame
from workbench.sim.highway import SimConfig
from workbench.sim.recorder import CollectConfig, collect, episode_seed, plan
from workbench.sim.stats import collection_stats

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
    mixed = plan(CollectConfig(scenarios=SCENARIOS, episodes=16, seed=11, policy="mix"))
    assert [t.policy for t in mixed] == (["expert"] * 4 + ["teacher"] * 4) * 2  # every scenario gets both
    assert [t.seed for t in mixed] == [t.seed for t in plan(_cfg(16))]
    with pytest.raises(ConfigError, match="unknown"):
        CollectConfig(policy="expert,human").validate()


def test_act_chance_level_counts_other_episodes_only():
    from workbench.sim.stats import act_chance_level

    assert act_chance_level([[0.0, 0.0], [0.0, 0.5]]) == pytest.approx((0.5 + 0.5 + 1.0 + 0.0) / 4)
    assert act_chance_level([[0.0, 0.03], [0.05]]) == pytest.approx((0.0 + 1.0 + 0.5) / 3)  # |Δ| < 0.04
    assert act_chance_level([[0.1]]) is None


def test_three_cluster_tasks_give_the_bytes_of_one(collected, tmp_path):
    """``--num-tasks 3 --task-index I`` as three separate processes into one folder: the union is the
    1-task collection byte for byte, and the last task to finish writes the same stats.json."""
    out = tmp_path / "tasks"
    base = [sys.executable, "-m", "workbench.cli", "collect", "--scenario", ",".join(SCENARIOS), "--episodes", "4",
            "--seed", "11", "--out", str(out), "--no-progress", *[f"sim.{k}={v}" for k, v in SIM.items()]]
    env = {**os.environ, "SLURM_ARRAY_TASK_COUNT": "3", "SLURM_ARRAY_TASK_ID": "2"}  # the flags win
    procs = [subprocess.Popen([*base, "--num-tasks", "3", "--task-index", str(i)], cwd=REPO, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(3)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0], outs
    assert "task 0 of 3: episodes 0..0" in outs[0][0] and "task 2 of 3: episodes 2..3" in outs[2][0]
    a = {d.name: _digest(d) for d in finished_episode_dirs(collected)}
    b = {d.name: _digest(d) for d in finished_episode_dirs(out)}
    assert a == b and len(b) == 4
    assert (out / "stats.json").read_bytes() == (collected / "stats.json").read_bytes()
    assert (out / "collect_config.yaml").read_bytes() == (collected / "collect_config.yaml").read_bytes()
    # From a Slurm array's environment alone (task ids starting at 1): task 2 of 3 is the last range.
    env = {**os.environ, "SLURM_ARRAY_TASK_COUNT": "3", "SLURM_ARRAY_TASK_ID": "3", "SLURM_ARRAY_TASK_MIN": "1"}
    res = subprocess.run(base[:-len(SIM)] + ["--out", str(tmp_path / "slurm"), *base[-len(SIM):]], cwd=REPO,
                         env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert sorted(d.name for d in finished_episode_dirs(tmp_path / "slurm")) == ["intersection-11-00003",
                                                                                  "roundabout-11-00002"]
    assert not (tmp_path / "slurm" / "stats.json").exists()  # episodes 0-1 are missing: no stats yet


def test_plain_highway_command_carries_no_lane_change(tmp_path):
    """On the plain highway every lane change is discretionary: the command is never CHANGE_LANE_* and so
    says nothing about the LCL / LCR labels, though the expert does change lanes."""
    out = tmp_path / "hw"
    collect(CollectConfig(scenarios=["highway"], episodes=3, seed=4, sim=SimConfig(**{**SIM, "steps": 30})), out, progress=False)
    frames = [f for ep in NativeReader(out).iter_episodes() for f in ep.frames]
    assert {f.command for f in frames} == {"LANE_FOLLOW"}
    assert {"LCL", "LCR"} & {f.meta_action for f in frames}


def test_forced_merge_from_the_on_ramp_is_the_only_lane_change_command(tmp_path):
    """Merge scenario, ego on the on-ramp: the acceleration lane ends, so the route commands
    CHANGE_LANE_LEFT there, until the ego is in a lane that continues."""
    out = tmp_path / "merge"
    collect(CollectConfig(scenarios=["merge"], episodes=2, seed=3, sim=SimConfig(**{**SIM, "steps": 30, "merge_ramp_prob": 1.0})),
            out, progress=False)
    saw = 0
    for ep in NativeReader(out).iter_episodes():
        assert ep.extras["params"]["ramp_start_m"] is not None
        for f in ep.frames:
            lane = tuple(f.extras["lane_index"])
            assert (f.command == "CHANGE_LANE_LEFT") == (lane == ("b", "c", 2)), (f.token, lane, f.command)
            saw += f.command == "CHANGE_LANE_LEFT"
    assert saw >= 2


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


def test_vehicle_accelerations_are_logged_and_match_the_speed_change(collected):
    """extras.object_acceleration_mps2: each logged vehicle's acceleration now (static objects have none). It
    changes within a 0.5 s interval, so it is compared with the speed change between frames in aggregate: they
    correlate, and a vehicle braking hard at both ends of an interval slows down over it."""
    logged, changes = [], []
    for ep in NativeReader(collected).iter_episodes():
        for f, g in zip(ep.frames, ep.frames[1:], strict=False):
            acc, nxt_acc = f.extras["object_acceleration_mps2"], g.extras["object_acceleration_mps2"]
            assert set(acc) <= {o.track_id for o in f.objects}
            assert {o.track_id for o in f.objects if o.category not in OBSTACLES} <= set(acc)
            for o in f.objects:
                nxt = next((p for p in g.objects if p.track_id == o.track_id), None)
                if o.track_id not in acc or nxt is None or o.track_id not in nxt_acc:
                    continue
                logged.append((acc[o.track_id] + nxt_acc[o.track_id]) / 2)
                changes.append((math.hypot(*nxt.velocity) - math.hypot(*o.velocity)) / 0.5)
    logged, changes = np.asarray(logged), np.asarray(changes)
    assert len(logged) >= 50 and np.abs(logged).max() > 1.0
    assert np.corrcoef(logged, changes)[0, 1] > 0.7
    hard = logged <= -3.0
    assert (changes[hard] < 0).all()


def test_inspect_check_passes(collected, capsys):
    from workbench.cli import main
    from workbench.logs.check import check_episodes

    assert [p for p in check_episodes(NativeReader(collected)) if p.severity == "error"] == []
    capsys.readouterr()
    assert main(["inspect", str(collected), "--check"]) == 0  # decodes every image too
    assert "check: 0 error(s)" in capsys.readouterr().out


@pytest.fixture(scope="module")
def collected_world(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim_world") / "c"
    collect(CollectConfig(scenarios=["highway", "roundabout"], episodes=2, seed=11, sim=SimConfig(**{**SIM, "view": "world"})),
            out, progress=False)
    return out


def test_world_view_boxes_cover_the_rendered_vehicles(collected_world):
    """sim.view=world: highway-env's own render; boxes from the renderer's transform, checked pixel-exactly."""
    import cv2
    from highway_env.vehicle.graphics import VehicleGraphics as VG

    colours = [VG.BLUE, VG.YELLOW, VG.RED]
    colours += [tuple(VG.lighten(c)) for c in colours]  # headlights
    checked = 0
    for ep_dir in finished_episode_dirs(collected_world):
        assert json.loads((ep_dir / "episode.json").read_text())["extras"]["cameras"]["BEV"]["view"] == "world"
        for line in (ep_dir / "frames.jsonl").read_text().splitlines():
            f = json.loads(line)
            assert "bev_origin" in f["extras"]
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


def test_ego_view_boxes_match_the_projected_positions(collected):
    """Default view: ego-centred, heading-up. Every object's box centre is its ego-frame position projected
    with the documented formula (u = u0 - left * s, v = v0 - forward * s), and a car is drawn there."""
    import cv2

    checked = drawn = 0
    for ep_dir in finished_episode_dirs(collected):
        cam = json.loads((ep_dir / "episode.json").read_text())["extras"]["cameras"]["BEV"]
        u0, v0 = cam["ego_pixel"]  # the D view's centering (0.5, 68 / 106) of 320x180
        assert cam["view"] == "ego" and (u0, v0) == pytest.approx((160.0, 180 * 68 / 106))
        s = cam["pixels_per_metre"]
        for line in (ep_dir / "frames.jsonl").read_text().splitlines():
            f = json.loads(line)
            assert "bev_origin" not in f["extras"]
            img = cv2.imread(str(ep_dir / f["cameras"]["BEV"]["image_path"])).astype(int)
            for o in f["objects"]:
                b = o["boxes_2d"].get("BEV")
                fwd, left = o["box"]["center"][:2]
                u, v = u0 - left * s, v0 - fwd * s
                if b is None:  # outside the image
                    assert not (0 <= u < 320 and 0 <= v < 180) or max(o["box"]["size"][:2]) * s < 2
                    continue
                if b["visibility"] < 1.0:
                    continue
                x1, y1, x2, y2 = b["xyxy"]
                assert (x1 + x2) / 2 == pytest.approx(u, abs=0.02) and (y1 + y2) / 2 == pytest.approx(v, abs=0.02)
                length, width = o["box"]["size"][:2]
                assert width * s - 0.1 <= min(x2 - x1, y2 - y1) and max(x2 - x1, y2 - y1) <= length * s * 1.5 + 0.1
                checked += 1
                drawn += int(np.abs(img[int(v), int(u)] - 100).max() > 40)  # not road grey at the centre
        ego_px = img[int(v0), int(u0)][::-1]  # BGR -> RGB
        assert ego_px[1] > 150 and ego_px[0] < 150  # the green ego at the documented pixel
    assert checked >= 10 and drawn >= 0.9 * checked


def test_default_view_shows_what_d_names_at_encoder_resolution():
    from workbench.sim.highway import SimConfig
    from workbench.sim.view import BevView

    cfg = SimConfig()  # the image size is the scenario's (HighwaySim builds BevView.for_scenario)
    assert (cfg.view, cfg.image_width, cfg.image_height, cfg.pixels_per_metre) == ("ego", None, None, 5.0)
    lane, junction = BevView.for_scenario("ego", "merge"), BevView.for_scenario("ego", "roundabout")
    assert (lane.width, lane.height, junction.width, junction.height) == (160, 530, 630, 530)
    ahead_m, behind_m = lane.centering[1] * 530 / 5.0, (1 - lane.centering[1]) * 530 / 5.0
    assert (ahead_m, behind_m, 160 / 5.0 / 2, 630 / 5.0 / 2) == pytest.approx((68, 38, 16, 63))
    car_px_at_128 = 5.0 * cfg.pixels_per_metre * 128 / max(junction.width, junction.height)
    assert car_px_at_128 >= 5  # a 5 m car, at any distance, when the junction frame is squeezed into 128 x 128
    world = BevView.for_scenario("world", "highway")
    assert (SimConfig(view="world").pixels_per_metre, world.width, world.height) == (5.5, 640, 360)


def test_stats_show_diverse_labels(collected):
    stats = collection_stats(collected)
    assert sorted(stats) == sorted(SCENARIOS + ["all"])
    assert stats["all"]["frames"] == sum(stats[sc]["frames"] for sc in SCENARIOS)
    assert 0.0 < stats["all"]["act_chance_level"] < 1.0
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
    from workbench.sim.episode import EpisodeTask, record_episode
    from workbench.sim.highway import SimConfig

    cfg = SimConfig(scenario="highway", steps=4, image_width=96, image_height=64, vehicles=4)
    for mode in (True, False):
        timings: dict[str, float] = {}
        record_episode(EpisodeTask(0, "highway", 5, "ep"), cfg, tmp_path / str(mode), write_thread=mode, timings=timings)
        assert set(timings) == {"simulate", "render", "observe", "write"} and timings["write"] > 0
    assert _digest(tmp_path / "True" / "ep") == _digest(tmp_path / "False" / "ep")
