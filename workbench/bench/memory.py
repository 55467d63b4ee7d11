"""Memory-bank build throughput on synthetic episodes (``workbench bench build-memory``); the episodes come
from :mod:`workbench.testing.drive_logs`.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

from workbench.agent.memory import MemoryBank
from workbench.agent.memory_config import MemoryConfig
from workbench.builders.memory.bank import build_memory
from workbench.logs.native import write_episode
from workbench.logs.spec import adhoc_spec
from workbench.testing.drive_logs import synthetic_episode

__all__ = ["bench_memory"]


def bench_memory(records: int = 20000, workers: tuple[int, ...] = (1, 2), frames_per_episode: int = 100,
                 out_root: str | None = None, fewshot_key: str | None = None) -> dict:
    """Build a bank of ``records`` experiences from synthetic native logs at each worker count; records/s.

    With ``fewshot_key`` (``text`` | ``ego`` | ``auto``) each build also writes the SFT examples with that
    retrieval key; ``fewshot_s`` is that step alone (the text key embeds every distinct description once,
    in the main process, so it does not scale with ``workers``; each build embeds with its own text key, so nothing is cached across runs).
    """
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
