"""Memory-bank build throughput on synthetic episodes (``workbench bench build-memory``).

:func:`synthetic_episode` makes a deterministic highway-like episode with the schema dataclasses: an ego car
on a straight road (world x), a lead car in the ego lane with a varying gap, a car in the left lane, now and
then a red light or a crossing pedestrian, speed changes with consistent throttle/brake, optional lane changes
and an optional crash at the end (the ego runs into the lead car). It is also the test fixture of the memory
and contrastive builders.
"""

from __future__ import annotations

import math
import os
import random
import tempfile
import time
from pathlib import Path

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
    from workbench.logs.native import write_episode

    root = Path(root)
    for e in range(episodes):
        crash = bool(crash_every) and e % crash_every == crash_every - 1
        ep = synthetic_episode(f"ep{e:05d}", frames_per_episode, seed=seed,
                               crash=crash, lane_change=e % 4 == 1 and not crash)
        write_episode(ep, root)
    return root


def bench_memory(records: int = 20000, workers: tuple[int, ...] = (1, 2), frames_per_episode: int = 100,
                 out_root: str | None = None, fewshot_key: str | None = None) -> dict:
    """Build a bank of ``records`` experiences from synthetic native logs at each worker count; records/s.

    With ``fewshot_key`` (``text`` | ``ego`` | ``auto``) each build also writes the SFT examples with that
    retrieval key; ``fewshot_s`` is that step alone (the text key embeds every distinct description once,
    in the main process, so it does not scale with ``workers``; each build embeds with its own text key, so nothing is cached across runs).
    """
    from workbench.builders.memory.bank import build_memory
    from workbench.builders.memory.config import MemoryConfig
    from workbench.logs.native import write_episode
    from workbench.logs.spec import adhoc_spec
    from workbench.runtime.memory import MemoryBank

    res: dict = {"records_requested": records, "frames_per_episode": frames_per_episode,
                 "cpu_count": os.cpu_count(), "runs": []}
    with tempfile.TemporaryDirectory(dir=out_root) as tmp:
        t0 = time.perf_counter()
        logs = Path(tmp) / "logs"
        total = e = 0
        while total < records:  # crashed episodes end early: add episodes until exactly `records` frames
            ep = synthetic_episode(f"ep{e:05d}", frames_per_episode, crash=e % 10 == 9, lane_change=e % 4 == 1)
            ep.frames = ep.frames[: records - total]
            write_episode(ep, logs)
            total += len(ep.frames)
            e += 1
        res["episodes"] = e
        res["write_logs_s"] = round(time.perf_counter() - t0, 2)
        spec = adhoc_spec("native", str(logs))
        for w in workers:
            cfg = MemoryConfig(workers=w, shard_size=10)
            if fewshot_key is not None:
                cfg.fewshot.enabled, cfg.fewshot.key = True, fewshot_key
            t0 = time.perf_counter()
            stats = build_memory(spec, Path(tmp) / f"bank-w{w}", cfg)
            s = time.perf_counter() - t0
            n = sum(stats["build"]["counters"].get(k, 0) for k in ("experiences",))
            run = {"workers": w, "records": n, "seconds": round(s, 2), "records_per_s": round(n / s, 1),
                   "shards_s": stats["build"]["shards_s"]}
            if fewshot_key is not None:
                texts = len({e.description for e in MemoryBank.load(Path(tmp) / f"bank-w{w}")})
                run.update(fewshot_key=fewshot_key, fewshot_s=stats["fewshot"]["seconds"], distinct_descriptions=texts,
                           sft_examples=sum(stats["fewshot"]["examples"].values()))
            res["runs"].append(run)
    return res
