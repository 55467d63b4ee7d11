"""Synthetic highway-like driving episodes without images (the fixture of the memory and contrastive builders
and of ``workbench bench build-memory``).

:func:`synthetic_episode` makes a deterministic episode with the schema dataclasses: an ego car on a straight
road (world x), a lead car in the ego lane with a varying gap, a car in the left lane, now and then a red light
or a crossing pedestrian, speed changes with consistent throttle/brake, optional lane changes and an optional
crash at the end (the ego runs into the lead car). :func:`write_synthetic_logs` writes such episodes in the
native format.
"""

from __future__ import annotations

import math
import os
import random
from pathlib import Path

from workbench.logs.native import write_episode
from workbench.logs.schema import Box3D, Controls, Ego, Episode, Frame, Object


def synthetic_episode(episode_id: str, num_frames: int = 50, hz: float = 10.0, seed: int = 0, *,
                      crash: bool = False, lane_change: bool = False, source: str = "synthetic") -> Episode:
    """A deterministic synthetic episode (see the module docstring). Units: m, m/s, s."""
    rng = random.Random(f"{seed}:{episode_id}")
    dt = 1.0 / hz
    v = rng.uniform(4.0, 14.0)
    x = y = 0.0
    lead_x = rng.uniform(15.0, 60.0)
    lead_v = rng.uniform(3.0, 14.0)
    light_at = rng.uniform(40.0, 150.0) if rng.random() < 0.3 else None
    ped = rng.random() < 0.2
    frames = []
    lc_start = num_frames // 3 if lane_change else num_frames + 1  # never, without a lane change
    i_crash = max(int(num_frames * 0.85), 2)
    for i in range(num_frames):
        phase = math.sin(i / 15.0 + rng.random() * 0.1)
        target = 8.0 + 5.0 * phase
        if crash:
            # The gap to the lead car closes linearly from 32 m to 4 m (a collision) at frame i_crash.
            def crash_gap(k: int) -> float:
                return max(32.0 - 28.0 * k / i_crash, 4.0)

            lead_x = x + crash_gap(i)
            lead_v = max(v + (crash_gap(i + 1) - crash_gap(i)) / dt, 0.0)
        acc = max(min(target - v, 2.0), -3.0)
        steer = 0.0
        vy = 0.0
        if lc_start <= i < lc_start + int(3 * hz):
            vy = 3.5 / 3.0  # 3.5 m to the left in 3 s
            steer = -0.08  # steer is positive right: a left change steers negative
        steer += rng.gauss(0.0, 0.01)
        gap = lead_x - x
        objects = [
            Object("lead", "car", Box3D((gap, -y, 0.8), (4.5, 1.9, 1.5)), velocity=(lead_v, 0.0),
                   attributes=["vehicle.moving" if lead_v > 0.5 else "vehicle.stopped"]),
            Object("left", "car", Box3D((rng.uniform(-8, 20), 3.5 - y, 0.8), (4.5, 1.9, 1.5)), velocity=(v + 1.0, 0.0)),
        ]
        if light_at is not None and 0 < light_at - x < 60:
            objects.append(Object("tl", "traffic_light", Box3D((light_at - x, 4.0, 5.0), (0.5, 0.5, 1.0)),
                                  attributes=["traffic_light.red"]))
        if ped and num_frames // 2 <= i < num_frames // 2 + 20:
            objects.append(Object("ped", "pedestrian", Box3D((18.0 - (i - num_frames // 2) * v * dt, 3.0 - 0.15 *
                                                              (i - num_frames // 2), 0.9), (0.6, 0.6, 1.8)),
                                  velocity=(0.0, -1.5)))
        crashed = crash and gap - 4.5 <= 0.5
        frames.append(Frame(
            episode_id=episode_id, index=i, timestamp_us=int(round(i * dt * 1e6)), token=f"{episode_id}-{i}",
            ego=Ego(position=(x, y, 0.0), heading=0.0, speed=v, velocity=(v, vy), acceleration=(acc, 0.0)),
            controls=Controls(steer=max(min(steer, 1.0), -1.0), throttle=max(acc, 0.0) / 2.0,
                              brake=max(-acc, 0.0) / 3.0, brake_on=acc < -0.3),
            command="CHANGE_LANE_LEFT" if lc_start <= i < lc_start + int(3 * hz) else "LANE_FOLLOW",
            objects=objects, crashed=crashed, extras={"speed_limit_mps": 13.9},
        ))
        if crashed:
            break
        x += v * dt
        y += vy * dt
        v = max(v + acc * dt, 0.0)
        lead_x += lead_v * dt
        if gap < 8 and not crash:
            lead_x += 20.0  # keep the non-crash episodes from colliding
    return Episode(episode_id=episode_id, source=source, map_name="synthetic-straight", frame_rate_hz=hz, frames=frames)


def write_synthetic_logs(root: str | os.PathLike, episodes: int, frames_per_episode: int = 50, *,
                         crash_every: int = 0, seed: int = 0) -> Path:
    """Write ``episodes`` synthetic episodes in the native format under ``root`` (every ``crash_every``-th crashes)."""
    root = Path(root)
    for e in range(episodes):
        crash = bool(crash_every) and e % crash_every == crash_every - 1
        ep = synthetic_episode(f"ep{e:05d}", frames_per_episode, seed=seed,
                               crash=crash, lane_change=e % 4 == 1 and not crash)
        write_episode(ep, root)
    return root
