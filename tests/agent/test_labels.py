import math

import pytest

from workbench.agent.labels import LabelConfig, label_episode, meta_action_from_trajectory
from workbench.config import load_config
from workbench.errors import ConfigError, LogError
from workbench.logs.schema import Controls, Ego, Frame


def traj(speeds, hz=10.0, ys=None, headings=None, command="LANE_FOLLOW", controls=None, meta=None):
    """Frames along world x with the given speeds (m/s), optional y offsets (m) and headings (rad)."""
    frames, x = [], 0.0
    for i, v in enumerate(speeds):
        y = ys[i] if ys else 0.0
        h = headings[i] if headings else 0.0
        frames.append(Frame("e", i, int(i * 1e6 / hz), ego=Ego(position=(x, y, 0.0), heading=h, speed=v),
                            controls=controls[i] if controls else None, command=command,
                            meta_action=meta[i] if meta else None))
        x += v / hz
    return frames


def test_speed_profiles():
    assert meta_action_from_trajectory(traj([8.0] * 20), 0) == "IDLE"
    assert meta_action_from_trajectory(traj([8.0 + 0.1 * i for i in range(20)]), 0) == "AC"  # +1 m/s²
    assert meta_action_from_trajectory(traj([8.0 - 0.1 * i for i in range(20)]), 0) == "DC"  # -1 m/s²
    assert meta_action_from_trajectory(traj([max(3.0 - 0.4 * i, 0.0) for i in range(20)]), 0) == "STOP"
    assert meta_action_from_trajectory(traj([0.0] * 20), 5) == "STOP"


def test_acceleration_threshold_boundary():
    # +0.5 m/s² exactly over 1 s is AC (>=), +0.4 m/s² is IDLE.
    assert meta_action_from_trajectory(traj([8.0 + 0.05 * i for i in range(20)]), 0) == "AC"
    assert meta_action_from_trajectory(traj([8.0 + 0.04 * i for i in range(20)]), 0) == "IDLE"
    cfg = LabelConfig(accel_mps2=0.3)
    assert meta_action_from_trajectory(traj([8.0 + 0.04 * i for i in range(20)]), 0, cfg) == "AC"


def test_lane_changes_left_and_right():
    ys = [min(0.175 * i, 3.5) for i in range(30)]  # 3.5 m left in 2 s
    assert meta_action_from_trajectory(traj([10.0] * 30, ys=ys), 0) == "LCL"
    assert meta_action_from_trajectory(traj([10.0] * 30, ys=[-y for y in ys]), 0) == "LCR"
    # A small drift is no lane change; with a CHANGE_LANE command half the offset suffices.
    drift = [0.04 * i for i in range(30)]  # 0.8 m in 2 s
    assert meta_action_from_trajectory(traj([10.0] * 30, ys=drift), 0) == "IDLE"
    assert meta_action_from_trajectory(traj([10.0] * 30, ys=drift, command="CHANGE_LANE_LEFT"), 0) == "LCL"


def test_a_turn_is_not_a_lane_change():
    ys = [0.3 * i for i in range(30)]
    heads = [min(i * math.radians(5), math.pi / 2) for i in range(30)]
    assert meta_action_from_trajectory(traj([8.0] * 30, ys=ys, headings=heads), 0) not in ("LCL", "LCR")


def test_lane_change_in_a_rotated_world_frame():
    # Driving along world +y (heading 90°), moving to world -x is moving left.
    frames = []
    for i in range(30):
        frames.append(Frame("e", i, i * 100_000, ego=Ego(position=(-min(0.175 * i, 3.5), 1.0 * i, 0.0),
                                                          heading=math.pi / 2, speed=10.0)))
    assert meta_action_from_trajectory(frames, 0) == "LCL"


def test_source_label_preferred_and_checked():
    frames = traj([8.0] * 20, meta=["LCR"] * 20)
    assert meta_action_from_trajectory(frames, 0) == "LCR"
    assert meta_action_from_trajectory(frames, 0, LabelConfig(prefer_source_label=False)) == "IDLE"
    bad = traj([8.0] * 3, meta=["FAST"] * 3)
    with pytest.raises(LogError, match="meta_action"):
        meta_action_from_trajectory(bad, 1)


def test_end_of_log_falls_back_to_controls():
    ctl = [Controls(brake=0.6, brake_on=True)] * 3
    assert meta_action_from_trajectory(traj([8.0, 8.0, 8.0], controls=ctl), 2) == "DC"
    assert meta_action_from_trajectory(traj([0.2, 0.2, 0.2], controls=ctl), 2) == "STOP"
    ctl = [Controls(throttle=0.7)] * 3
    assert meta_action_from_trajectory(traj([8.0, 8.0, 8.0], controls=ctl), 2) == "AC"
    assert meta_action_from_trajectory(traj([8.0, 8.0, 8.0]), 2) == "IDLE"
    # 0.6 s of future (>= min_horizon_s 0.5) is still used: a slowdown there is DC, not the throttle.
    speeds = [8.0] * 4 + [7.0, 6.5, 6.0, 5.5, 5.0, 4.5]
    ctl = [Controls(throttle=0.7)] * 10
    assert meta_action_from_trajectory(traj(speeds, controls=ctl), 3) == "DC"


def test_label_episode_and_config_validation():
    assert label_episode(traj([8.0 + 0.1 * i for i in range(12)]))[:2] == ["AC", "AC"]
    with pytest.raises(ConfigError):
        load_config(LabelConfig, {"min_horizon_s": 2.0, "speed_horizon_s": 1.0})
    with pytest.raises(ConfigError):
        load_config(LabelConfig, {}, ["accel_mps2=0"])


def test_boundaries_stop_and_lane_offset():
    # v1 = 0.5 m/s exactly is not STOP (strict); just below is.
    assert meta_action_from_trajectory(traj([0.5] * 20), 0) == "IDLE"
    assert meta_action_from_trajectory(traj([0.49] * 20), 0) == "STOP"
    # Exactly -0.5 m/s² over 1 s is DC (inclusive).
    assert meta_action_from_trajectory(traj([8.0 - 0.05 * i for i in range(20)]), 0) == "DC"
    # Lateral offset exactly 1.2 m after 2 s is a lane change (>=); 1.1 m is not.
    for y_end, expected in ((1.2, "LCL"), (1.1, "IDLE")):
        ys = [y_end * min(i / 20, 1.0) for i in range(30)]
        assert meta_action_from_trajectory(traj([10.0] * 30, ys=ys), 0) == expected


def test_two_hz_keyframes_with_jitter_like_nuscenes():
    # nuScenes key frames: ~2 Hz with a few ms jitter; a -1 m/s² slowdown is DC, the last frame uses the controls.
    times = [0, 499_000, 1_002_000, 1_498_000, 2_003_000]
    speeds = [10.0, 9.5, 9.0, 8.5, 8.0]
    frames, x = [], 0.0
    for i, (t, v) in enumerate(zip(times, speeds, strict=True)):
        frames.append(Frame("scene", i, t, ego=Ego(position=(x, 0.0, 0.0), speed=v),
                            controls=Controls(brake=0.4, brake_on=True)))
        x += v * 0.5
    assert label_episode(frames) == ["DC", "DC", "DC", "DC", "DC"]
    # 1.002 s ahead is used at frame 0 (the first frame at least 1 s ahead), not 0.499 s.
    frames[1].ego.speed = 10.0
    assert meta_action_from_trajectory(frames, 0) == "DC"
    frames[2].ego.speed = 10.2
    assert meta_action_from_trajectory(frames, 0) == "IDLE"
