"""The documented label rules, on numbers and on scripted manoeuvres in the simulator."""

from __future__ import annotations

import json
import math

import pytest

from workbench.sim import labels
from workbench.sim.env import ClosedLoopEnv, ContinuousAction
from workbench.sim.episode import EpisodeTask, record_episode
from workbench.sim.highway import SimConfig
from workbench.sim.policies import ExpertPolicy, RandomPolicy, ScriptedPolicy
from workbench.sim.stats import collection_stats


def test_controls_scaling_and_sign():
    c = labels.controls_from(math.pi / 6, 1.5)
    assert c.steer == pytest.approx(0.5) and c.throttle == pytest.approx(0.5) and c.brake == 0 and not c.brake_on
    c = labels.controls_from(-2.0, -9.0)
    assert c.steer == -1.0 and c.throttle == 0 and c.brake == 1.0 and c.brake_on
    assert not labels.controls_from(0.0, -0.2).brake_on  # coasting is not braking
    assert labels.controls_from(0.0, -3.0).brake == pytest.approx(0.5)


def test_meta_action_rules():
    ma = labels.meta_action
    assert ma(20.0, 20.1, 0.2, [0] * 5) == "IDLE"
    assert ma(20.0, 20.5, 1.0, [0] * 5) == "AC"
    assert ma(20.0, 19.5, -1.0, [0] * 5) == "DC"
    assert ma(20.0, 20.0, 0.0, [0, -1, -1, 0, 0]) == "LCL"
    assert ma(20.0, 20.0, 0.0, [1, 1, 0, 0, 0]) == "LCR"
    assert ma(20.0, 21.0, 2.0, [-1] * 5) == "LCL"  # lane change wins over speed change
    assert ma(1.5, 0.5, -2.0, [-1] * 5) == "STOP"  # stopping wins over everything
    assert ma(0.3, 0.2, 0.0, [0] * 5) == "STOP"  # holding a standstill
    # STOP only when the logged speeds really reach a standstill within the horizon; else a deceleration.
    assert ma(6.0, 3.0, -6.0, [0] * 5) == "DC"  # no look-ahead (closed loop): not stopped yet
    assert ma(6.0, 3.0, -6.0, [0] * 5, future_min_speed_mps=0.0) == "STOP"
    assert ma(6.0, 3.0, -6.0, [0] * 5, future_min_speed_mps=2.5) == "DC"  # slowed down, did not stop
    assert ma(6.0, 6.1, 0.2, [0] * 5, future_min_speed_mps=0.0) == "IDLE"  # stops later, not braking now


def test_turn_and_command_rules():
    assert labels.turn_direction(math.radians(90)) == "RIGHT"  # highway-env headings are clockwise
    assert labels.turn_direction(math.radians(-90)) == "LEFT"
    assert labels.turn_direction(math.radians(10)) == "STRAIGHT"
    assert labels.turn_direction(math.radians(180)) == "LEFT"
    # The command comes from the route only: a turn ahead, a lane that ends; never a chosen lane change.
    assert labels.nav_command() == "LANE_FOLLOW"
    kw = {"turn": "LEFT", "on_entry_road": True, "on_exit_road": False}
    assert labels.nav_command(entry_remaining_m=80.0, **kw) == "LANE_FOLLOW"
    assert labels.nav_command(entry_remaining_m=30.0, **kw) == "LEFT"
    assert labels.nav_command(turn="LEFT", on_entry_road=False, on_exit_road=True) == "LANE_FOLLOW"
    assert labels.nav_command(lane_drop_side=-1, lane_drop_remaining_m=80.0) == "CHANGE_LANE_LEFT"
    assert labels.nav_command(lane_drop_side=1, lane_drop_remaining_m=10.0) == "CHANGE_LANE_RIGHT"
    assert labels.nav_command(lane_drop_side=-1, lane_drop_remaining_m=400.0) == "LANE_FOLLOW"  # far ahead


def _env(steps: int = 30) -> ClosedLoopEnv:
    return ClosedLoopEnv(config=SimConfig(scenario="highway", vehicles=1, image_width=160, image_height=90,
                                          pixels_per_metre=2.0, hard_brake_prob=0.0, steps=steps))


def test_scripted_lane_changes_speed_changes_and_stop_are_labelled():
    with _env() as env:
        obs = env.reset(seed=5)
        lane = obs.frame.extras["lane_id"]
        action = "LCL" if lane > 0 else "LCR"
        obs, ev = env.step(action)
        assert ev.meta_action == action
        assert obs.frame.command == "LANE_FOLLOW"  # a chosen lane change is not in the command
        steer_sign = -1 if action == "LCL" else 1  # schema: positive = right
        assert ev.controls.steer * steer_sign > 0.001
        seen = [action]
        for _ in range(8):
            obs, ev = env.step("IDLE")
            seen.append(ev.meta_action)
        assert obs.frame.extras["lane_id"] == lane + (-1 if action == "LCL" else 1)
        # The whole lateral move is labelled (3-5 frames at 2 Hz), then the ego keeps its lane.
        n = seen.index("IDLE")
        assert 3 <= n <= 5 and set(seen[:n]) == {action} and set(seen[n:]) == {"IDLE"}
        assert ev.meta_action == "IDLE" and obs.frame.command == "LANE_FOLLOW"
        _, ev = env.step("AC")
        assert ev.meta_action == "AC" and ev.controls.throttle > 0
        for _ in range(3):
            env.step("IDLE")
        _, ev = env.step("DC")
        assert ev.meta_action == "DC" and ev.controls.brake > 0 and ev.controls.brake_on
        speeds, labels_seen = [env.sim.ego.speed], []
        for _ in range(14):
            obs, ev = env.step("STOP")
            speeds.append(obs.ego.speed)
            labels_seen.append(ev.meta_action)
            assert ev.controls.brake <= 1.0
        # bounded deceleration: at most 6 m/s² * 0.5 s per decision, and the car really stops
        assert max(a - b for a, b in zip(speeds, speeds[1:], strict=False)) <= 3.0 + 1e-6
        assert speeds[-1] < 0.5 and labels_seen[-1] == "STOP" and labels_seen[0] == "DC"
        for _ in range(3):  # standing still: wheels straight, whatever is commanded
            obs, ev = env.step(ContinuousAction(steer=-1.0, acceleration=0.0))
            assert ev.controls.steer == 0.0 and obs.ego.speed < 0.2


def test_continuous_mode_is_bounded_and_reset_is_reproducible():
    with _env() as env:
        a = env.reset(seed=3)
        v0 = a.ego.speed
        obs, ev = env.step(ContinuousAction(steer=0.0, acceleration=-50.0))
        assert v0 - obs.ego.speed == pytest.approx(3.0, abs=1e-6)  # clipped to 6 m/s² over 0.5 s
        assert ev.controls.brake == pytest.approx(1.0) and ev.meta_action == "DC"
        obs, ev = env.step(ContinuousAction(steer=0.05, acceleration=0.0))
        assert ev.controls.steer == pytest.approx(0.05, abs=1e-6) and obs.ego.yaw_rate < 0  # right turn: CW
        b = env.reset(seed=3)
        assert b.frame.to_dict() == a.frame.to_dict() and (b.image == a.image).all()
        with pytest.raises(ValueError, match="unknown decision"):
            env.step("JUMP")


def test_episode_ends_on_max_steps_and_events_are_consistent():
    with _env(steps=3) as env:
        env.reset(seed=1)
        evs = [env.step("IDLE")[1] for _ in range(3)]
        assert [e.done for e in evs] == [False, False, True] and evs[-1].reason == "max_steps"
        assert all(not e.collision and not e.off_road for e in evs)


def test_policies_drive_a_recorded_episode(tmp_path):
    cfg = SimConfig(scenario="highway", vehicles=2, image_width=96, image_height=64, steps=4)
    script = ScriptedPolicy(["AC", "STOP"], then="IDLE")
    out = record_episode(EpisodeTask(0, "highway", 9, "scripted"), cfg, tmp_path, script)
    assert out["frames"] == 4 and out["meta_actions"].get("AC") == 1
    # A scripted lane change in a recorded log: labelled LCL / LCR; the command (the route's) stays LANE_FOLLOW.
    lane = json.loads((tmp_path / "scripted" / "frames.jsonl").read_text().splitlines()[0])["extras"]["lane_id"]
    action = "LCL" if lane > 0 else "LCR"
    record_episode(EpisodeTask(0, "highway", 9, "lc"), cfg, tmp_path, ScriptedPolicy([action]))
    frames = [json.loads(line) for line in (tmp_path / "lc" / "frames.jsonl").read_text().splitlines()]
    assert [f["meta_action"] for f in frames[:3]] == [action] * 3
    assert {f["command"] for f in frames} == {"LANE_FOLLOW"}
    assert record_episode(EpisodeTask(0, "highway", 9, "expert"), cfg, tmp_path, ExpertPolicy())["frames"] == 4
    r1, r2 = RandomPolicy(), RandomPolicy()
    r1.reset(4)
    r2.reset(4)
    assert [r1(i, None) for i in range(10)] == [r2(i, None) for i in range(10)]


def test_hard_braking_leader_gives_a_bounded_stop_then_drives_off(tmp_path):
    cfg = SimConfig(scenario="merge", steps=36, hard_brake_prob=1.0, image_width=64, image_height=48,
                    pixels_per_metre=2.0)
    record_episode(EpisodeTask(0, "merge", 2, "hb"), cfg, tmp_path)
    frames = [json.loads(line) for line in (tmp_path / "hb" / "frames.jsonl").read_text().splitlines()]
    actions = [f["meta_action"] for f in frames]
    first_stop = actions.index("STOP")
    assert actions[first_stop - 1] == "DC" and "AC" in actions[first_stop:]  # brake, stop, wait, go
    speeds = [f["ego"]["speed"] for f in frames]
    assert min(speeds[first_stop:]) < 0.5  # really stopped
    assert all(-6.0 - 1e-9 <= f["extras"]["accel_mps2"] <= 3.0 + 1e-9 for f in frames)
    assert max(f["controls"]["brake"] for f in frames) > 0.5 and all(f["controls"]["brake"] <= 1.0 for f in frames)
    params = json.loads((tmp_path / "hb" / "episode.json").read_text())["extras"]["params"]
    assert params["hard_brake_step"] is not None and params["vehicles"] >= 4


def test_closed_loop_expert_reproduces_the_logged_frames(tmp_path):
    """The env's observations carry the logged frame fields: driving EXPERT from the same seed gives the
    recorded episode's ego, objects, flags, image; the interval labels come back in Events."""
    import cv2

    cfg = SimConfig(scenario="highway", vehicles=6, image_width=96, image_height=64, steps=5)
    record_episode(EpisodeTask(0, "highway", 9, "ep"), cfg, tmp_path)
    logged = [json.loads(line) for line in (tmp_path / "ep" / "frames.jsonl").read_text().splitlines()]
    interval_keys = {"decision", "steer_rad", "accel_mps2"}
    with ClosedLoopEnv(config=cfg) as env:
        obs = env.reset(seed=9)
        for i, row in enumerate(logged):
            got = obs.frame.to_dict()
            assert got["controls"] is None and got["meta_action"] is None
            for key in ("ego", "objects", "crashed", "off_road", "timestamp_us"):
                assert got[key] == row[key], (i, key)
            assert got["extras"] == {k: v for k, v in row["extras"].items() if k not in interval_keys}
            png = cv2.imread(str(tmp_path / "ep" / row["cameras"]["BEV"]["image_path"]))[:, :, ::-1]
            assert (obs.image == png).all()
            obs, ev = env.step("EXPERT")
            assert ev.meta_action == row["meta_action"] and ev.controls.to_dict() == row["controls"]
            assert {k: ev.extras[k] for k in interval_keys} == {k: row["extras"][k] for k in interval_keys}


def test_collision_and_off_road_end_the_episode():
    cfg = SimConfig(scenario="highway", vehicles=20, image_width=64, image_height=48, pixels_per_metre=2.0,
                    hard_brake_prob=0.0, steps=40)
    with ClosedLoopEnv(config=cfg) as env:
        env.reset(seed=0)
        for _ in range(40):  # full throttle into the traffic ahead
            obs, ev = env.step(ContinuousAction(steer=0.0, acceleration=3.0))
            if ev.done:
                break
        assert ev.reason == "collision" and ev.collision and not ev.off_road and obs.frame.crashed and ev.step < 40
        hit = [o for o in obs.frame.objects if "vehicle.crashed" in o.attributes]
        assert hit and all(o.distance < 8.0 for o in hit)  # the car it hit is marked crashed
        for _ in range(10):  # crashed cars come to a stop (highway-env: speed decays at 1/s)
            obs, _ = env.step("IDLE")
        assert any({"vehicle.crashed", "vehicle.stopped"} <= set(o.attributes) for o in obs.frame.objects)
        env.reset(seed=0)
        for _ in range(20):  # steer left off the road
            obs, ev = env.step(ContinuousAction(steer=-0.1, acceleration=0.0))
            if ev.done:
                break
        assert ev.reason == "off_road" and ev.off_road and not ev.collision and obs.frame.off_road


def test_stop_label_looks_ahead_in_recorded_logs(tmp_path):
    """A hard stop from ~20 m/s: only the frames from which the ego really stands still within 2 s are STOP;
    the earlier braking frames are DC. Braking that releases before a standstill stays DC throughout."""
    cfg = SimConfig(scenario="highway", vehicles=1, image_width=64, image_height=96, hard_brake_prob=0.0, steps=12)
    brake = ContinuousAction(steer=0.0, acceleration=-6.0)
    record_episode(EpisodeTask(0, "highway", 5, "stop"), cfg, tmp_path, ScriptedPolicy([brake] * 12))
    frames = [json.loads(line) for line in (tmp_path / "stop" / "frames.jsonl").read_text().splitlines()]
    speeds = [f["ego"]["speed"] for f in frames] + [0.0]
    for i, f in enumerate(frames):
        stops = min(speeds[i + 1:i + 5]) < labels.STOP_SPEED_MPS
        assert f["meta_action"] == ("STOP" if stops else "DC"), (i, speeds)
    assert frames[0]["meta_action"] == "DC" and frames[-1]["meta_action"] == "STOP" and speeds[0] > 15
    record_episode(EpisodeTask(0, "highway", 5, "slow"), cfg, tmp_path, ScriptedPolicy([brake] * 3, then="IDLE"))
    frames = [json.loads(line) for line in (tmp_path / "slow" / "frames.jsonl").read_text().splitlines()]
    assert [f["meta_action"] for f in frames[:3]] == ["DC"] * 3 and "STOP" not in {f["meta_action"] for f in frames}


def test_teacher_policy_drives_with_its_decisions(tmp_path):
    """``--policy teacher`` takes any ``decide(frame)``; the recorded frames carry its decisions, made from
    the observation frame (here: keep to the speed limit), and the ego follows them as meta-actions."""
    from workbench.sim.policies import TeacherPolicy

    seen = []

    def decide(frame):
        seen.append((frame.index, frame.controls, frame.meta_action))
        limit = frame.extras["speed_limit_mps"]
        return "AC" if frame.ego.speed < limit - 2 else "DC" if frame.ego.speed > limit + 2 else "IDLE"

    cfg = SimConfig(scenario="highway", vehicles=2, image_width=64, image_height=96, hard_brake_prob=0.0, steps=6)
    out = record_episode(EpisodeTask(0, "highway", 9, "teacher", "teacher"), cfg, tmp_path, TeacherPolicy(decide))
    frames = [json.loads(line) for line in (tmp_path / "teacher" / "frames.jsonl").read_text().splitlines()]
    assert out["policy"] == "teacher" and [i for i, _, _ in seen] == list(range(out["frames"]))
    assert all(c is None and m is None for _, c, m in seen)  # the teacher sees no labels
    for f in frames:
        lim, v = f["extras"]["speed_limit_mps"], f["ego"]["speed"]
        assert f["extras"]["decision"] == ("AC" if v < lim - 2 else "DC" if v > lim + 2 else "IDLE")
    meta = json.loads((tmp_path / "teacher" / "episode.json").read_text())
    assert meta["extras"]["policy"] == "teacher"

    class Decision:  # the rule table's result type: .action and .reasoning
        def __init__(self, action):
            self.action, self.reasoning = action, "test"

    teacher = TeacherPolicy(lambda f: Decision("STOP"))
    assert teacher(0, None) == "STOP" and teacher.reasoning == "test"
    assert "reasoning" not in frames[0]["extras"]  # a bare string decision has no reasoning to log
    record_episode(EpisodeTask(0, "highway", 9, "why", "teacher"), cfg, tmp_path, TeacherPolicy(lambda f: Decision("IDLE")))
    first = json.loads((tmp_path / "why" / "frames.jsonl").read_text().splitlines()[0])
    assert first["extras"]["decision"] == "IDLE" and first["extras"]["reasoning"] == "test"
    with pytest.raises(ValueError, match="teacher returned 'BRAKE'"):
        TeacherPolicy(lambda f: "BRAKE")(0, None)


def test_deadlock_ends_the_episode(tmp_path):
    cfg = SimConfig(scenario="highway", vehicles=1, image_width=64, image_height=96, hard_brake_prob=0.0, steps=40,
                    deadlock_s=2.0)
    out = record_episode(EpisodeTask(0, "highway", 5, "dl"), cfg, tmp_path, ScriptedPolicy([], then="STOP"))
    frames = [json.loads(line) for line in (tmp_path / "dl" / "frames.jsonl").read_text().splitlines()]
    assert out["end"] == "deadlock" and len(frames) < 40
    stopped = [f for f in frames if f["ego"]["speed"] < labels.STOP_SPEED_MPS]
    assert 3 <= len(stopped) <= 5  # 2 s at 2 Hz, then the episode ends
    assert all(f["controls"]["steer"] == 0.0 for f in stopped)
    meta = json.loads((tmp_path / "dl" / "episode.json").read_text())
    assert meta["extras"]["end"] == "deadlock"


def _scene(t_s: float, objects=(), lane_id: int = 1, episode: str = "e", **extra):
    """A 3-lane highway frame at ``t_s`` (ego at 25 m/s, limit 25 m/s) in lane ``lane_id``, settled there."""
    from workbench.logs.schema import Ego, Frame

    lane = ["a", "b", lane_id]
    ex = {"speed_limit_mps": 25.0, "lane_id": lane_id, "lane_count": 3, "lane_index": lane,
          "target_lane_index": list(lane), **extra}
    return Frame(episode, round(t_s * 2), round(t_s * 1e6), ego=Ego(speed=25.0, velocity=(25.0, 0.0)),
                 command="LANE_FOLLOW", objects=list(objects), extras=ex)


def test_teacher_policy_carries_a_lane_change_through_and_holds_it():
    """The teacher's state (the same in collection and ``workbench drive``): a lane change is continued until the
    ego has settled, then not undone within the hold time."""
    from tests.agent.test_rules import car
    from workbench.agent.rule_predicates import RuleConfig
    from workbench.sim.policies import LANE_CHANGE_S, TeacherPolicy

    slow = car("s", 40.0, vx=18.0, lane="ego_lane")  # closing at 7 m/s: reached in 5 s
    right_car = car("r", 80.0, y=-3.5, vx=20.0, lane="right_lane")  # 3 s ahead: keep_right would go back right
    hold_s = RuleConfig().lane_change_hold_s
    teacher = TeacherPolicy()
    assert teacher(0, _scene(0.0, [slow], lane_id=1)) == "LCL" and "overtake" in teacher.reasoning.lower()
    # the ego has crossed into lane 0 within the interval: the change is under way (the label says LCL)
    decisions = [teacher(k, _scene(k / 2, [right_car], lane_id=0)) for k in range(1, round(LANE_CHANGE_S * 2))]
    assert decisions == ["LCL"] * len(decisions) and "complete the change" in teacher.reasoning
    held = [teacher(k, _scene(k / 2, [right_car], lane_id=0)) for k in range(round(LANE_CHANGE_S * 2), round(hold_s * 2))]
    assert held and "LCR" not in held and "LCL" not in held  # settled; keep_right is held back
    assert teacher(99, _scene(hold_s, [right_car], lane_id=0)) == "LCR"  # the hold is over
    # the frame's own lane-change state wins over the time estimate, both ways
    teacher = TeacherPolicy()
    teacher(0, _scene(0.0, [slow], lane_id=1))
    assert teacher(1, _scene(3.0, [right_car], lane_id=0, lane_change=-1)) == "LCL"
    assert teacher(2, _scene(3.5, [right_car], lane_id=0, lane_change=0)) != "LCL"
    # a lane change the ego did not make (the lane did not change) is not under way
    teacher = TeacherPolicy()
    teacher(0, _scene(0.0, [slow], lane_id=1))
    assert teacher(1, _scene(0.5, [right_car], lane_id=1)) != "LCL"
    # a new episode starts from nothing, announced (reset) or not
    teacher = TeacherPolicy()
    teacher(0, _scene(0.0, [slow], lane_id=1))
    assert teacher(0, _scene(0.0, [right_car], lane_id=0, episode="other")) == "LCR"
    teacher(0, _scene(0.0, [slow], lane_id=1))
    teacher.reset(1)
    assert teacher(0, _scene(0.5, [right_car], lane_id=0)) == "LCR"


def test_teacher_policy_carries_a_stop_through():
    from tests.agent.test_rules import car
    from workbench.sim.policies import TeacherPolicy

    crashed = car("c", 50.0, lane="ego_lane", attrs=["vehicle.crashed"])  # 25² / 2(43 - 2) = 7.6 m/s²: STOP
    teacher = TeacherPolicy()
    assert teacher(0, _scene(0.0, [crashed], adjacent_lanes={"left": False, "right": False})) == "STOP"
    # the crashed car is out of sight a moment later (say): the stop still completes
    assert teacher(1, _scene(0.5, [])) == "STOP" and "complete the stop" in teacher.reasoning


def test_teacher_episodes_decide_what_they_execute(tmp_path):
    """Recorded teacher episodes: every IDLE holds the speed, AC / DC change it their way, a STOP from 12 m/s or
    less stands within 2 s, and no lane change is undone within the hold time."""
    from workbench.agent.rule_predicates import RuleConfig

    cfg = SimConfig(scenario="highway", image_width=64, image_height=96, steps=30)
    frames = []
    for seed in (3, 11):
        record_episode(EpisodeTask(0, "highway", seed, f"t{seed}", "teacher"), cfg, tmp_path, "teacher")
        frames.append([json.loads(line) for line in (tmp_path / f"t{seed}" / "frames.jsonl").read_text().splitlines()])
    hold = round(RuleConfig().lane_change_hold_s * cfg.policy_hz)
    seen = set()
    for ep in frames:
        dec = [f["extras"]["decision"] for f in ep]
        for i, f in enumerate(ep):
            dv = f["extras"]["accel_mps2"] * 0.5
            seen.add(dec[i])
            if dec[i] == "IDLE":
                assert abs(dv) <= labels.SPEED_CHANGE_MPS, (i, f["meta_action"])
            elif dec[i] in ("AC", "DC"):
                assert dv * (1 if dec[i] == "AC" else -1) > labels.SPEED_CHANGE_MPS, i
            elif dec[i] == "STOP" and f["ego"]["speed"] <= 12.0:
                assert f["meta_action"] == "STOP"
            if dec[i] in ("LCL", "LCR") and (i == 0 or dec[i - 1] != dec[i]):
                assert ({"LCL", "LCR"} - {dec[i]}).isdisjoint(dec[i + 1:i + hold]), (i, dec)
    assert {"IDLE", "AC", "DC"} <= seen and seen & {"LCL", "LCR"}


def test_a_stop_behind_a_wreck_across_the_route_ends_blocked_not_deadlocked(tmp_path):
    # intersection-7121-00039 (teacher): two crashed cars lie across the junction on the ego's straight route; the
    # teacher stops before them and stands. That ends the episode as "blocked" (not a deadlock).
    cfg = SimConfig(scenario="intersection", steps=30, image_width=64, image_height=48)
    out = record_episode(EpisodeTask(39, "intersection", 2073179976, "blk", "teacher"), cfg, tmp_path, "teacher")
    assert out["end"] == "blocked"
    frames = [json.loads(line) for line in (tmp_path / "blk" / "frames.jsonl").read_text().splitlines()]
    assert len(frames) < 30 and frames[-1]["ego"]["speed"] < labels.STOP_SPEED_MPS
    assert not any(f["crashed"] for f in frames)
    stats = collection_stats(tmp_path)
    assert stats["all"]["blocked"] == 1 and stats["all"]["deadlocks"] == 0
