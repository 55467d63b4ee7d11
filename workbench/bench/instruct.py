"""Benchmark of ``build instruct`` against an image-codec floor.

``bench_build_instruct(...)`` builds the same input at 1 and 2 workers and, in the same run, times the
floor: decoding + resizing + encoding exactly the images the build writes, with cv2, in as many
processes, right after each build (``repeats`` interleaved rounds, medians reported, so a change in the
machine's load hits build and floor alike). Reported: samples/s, images/s and ``ratio = build images/s /
floor images/s`` per worker count (goal ≥ 0.8, roughly linear in workers). The builder decodes large
JPEGs at half resolution (``IMREAD_REDUCED_COLOR_2``), so a second floor with that same decode gives
``ratio_same_decode``.

The synthetic input is :func:`workbench.testing.camera_logs.make_synthetic_log`.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import statistics
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from workbench.builders.instruct import InstructConfig, build_instruct, parquet_schema
from workbench.config import load_config
from workbench.logs.spec import adhoc_spec
from workbench.testing.camera_logs import make_synthetic_log

__all__ = ["bench_build_instruct"]


def _floor_one(job: tuple[str, str, int, int, int, bool]) -> int:
    import cv2

    src, dst, w, h, quality, reduced = job
    img = cv2.imread(src, cv2.IMREAD_REDUCED_COLOR_2 if reduced else cv2.IMREAD_COLOR)
    img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    Path(dst).write_bytes(buf.tobytes())
    return 1


def _half_decode(src: str, target: int) -> bool:
    """Whether the builder decodes ``src`` at half resolution (a JPEG at least twice ``target`` per side)."""
    from PIL import Image

    if not src.lower().endswith((".jpg", ".jpeg")):
        return False
    with Image.open(src) as im:  # reads the header only
        w, h = im.size
    return target * 2 <= w and target * 2 <= h


def floor_images_per_s(jobs: list[tuple[str, str, int, int, int, bool]], workers: int) -> float:
    """Images/s of bare cv2 decode (full, or half-resolution JPEG decode when a job says so) + resize +
    encode + write over ``jobs``, in ``workers`` processes."""
    t0 = time.perf_counter()
    if workers <= 1:
        for j in jobs:
            _floor_one(j)
    else:
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("fork")) as pool:
            list(pool.map(_floor_one, jobs, chunksize=max(1, len(jobs) // (4 * workers))))
    return len(jobs) / (time.perf_counter() - t0)


def bench_build_instruct(input_dir: str | Path | None = None, *, workers: tuple[int, ...] = (1, 2),
                         n_episodes: int = 4, n_frames: int = 20, width: int = 1600, height: int = 900,
                         overrides: list[str] | None = None, work_dir: str | Path | None = None,
                         repeats: int = 1) -> dict:
    """Time ``build_instruct`` and the cv2 floor at each worker count (see the module docstring).

    ``input_dir``: a native log (default: a synthetic one of ``n_episodes × n_frames`` frames with three
    ``width×height`` JPEG cameras). ``repeats``: build + floors are run that many times, interleaved, and
    the medians reported (use 3 or more on a shared machine). Returns ``{"images", "samples", "runs": [{workers, samples_per_s,
    images_per_s, floor_images_per_s, ratio}]}``.
    """
    tmp = Path(work_dir or tempfile.mkdtemp(prefix="bench-instruct-"))
    tmp.mkdir(parents=True, exist_ok=True)
    if input_dir is None:
        input_dir = make_synthetic_log(tmp / "log", n_episodes, n_frames, width=width, height=height, image_ext=".jpg")
    spec = adhoc_spec("native", str(input_dir))
    # Warm the imports both sides use (pyarrow pulls in pandas) so neither timing pays them.
    import cv2  # noqa: F401
    import pyarrow.parquet  # noqa: F401

    pyarrow.Table.from_pylist([], schema=parquet_schema())
    runs = []
    result: dict[str, Any] = {"input": str(input_dir), "cpu_count": os.cpu_count(), "repeats": repeats}
    for w in workers:
        cfg = load_config(InstructConfig, {}, list(overrides or []) + [f"workers={w}", "shard_size=4"])
        out = tmp / f"out-w{w}"
        builds, floors, sames = [], [], []
        for _ in range(repeats):  # build and floor interleaved, so a change in machine load hits both
            shutil.rmtree(out, ignore_errors=True)
            t0 = time.perf_counter()
            stats = build_instruct(spec, out, cfg, progress=False)
            builds.append(time.perf_counter() - t0)
            n_samples = sum(stats["samples"].values())
            written = sorted((out / "images").rglob(f"*{cfg.image_ext}"))
            # The floor redoes exactly the images the build wrote, from the same sources, at the same size.
            jobs = []
            floor_dir = tmp / f"floor-w{w}"
            shutil.rmtree(floor_dir, ignore_errors=True)
            floor_dir.mkdir()
            for k, p in enumerate(written):
                rel = p.relative_to(out / "images")
                ep, cam, name = rel.parts
                src = next((Path(input_dir) / ep / "images" / cam).glob(Path(name).stem + ".*"))
                jobs.append((str(src), str(floor_dir / f"{k}.jpg"), cfg.image_size, cfg.image_size, cfg.jpeg_quality,
                             False))
            floors.append(floor_images_per_s(jobs, w))
            # The same floor with the builder's own decode (half-resolution JPEG decode where it applies), so
            # the ratio is not flattered by the faster decode alone.
            same = [j[:5] + (_half_decode(j[0], cfg.image_size),) for j in jobs]
            sames.append(floor_images_per_s(same, w))
        dt, floor, floor_same = statistics.median(builds), statistics.median(floors), statistics.median(sames)
        ips = len(written) / dt
        runs.append({"workers": w, "seconds": round(dt, 3), "samples_per_s": round(n_samples / dt, 2),
                     "images_per_s": round(ips, 2), "floor_images_per_s": round(floor, 2),
                     "ratio": round(ips / floor, 3), "floor_same_decode_images_per_s": round(floor_same, 2),
                     "ratio_same_decode": round(ips / floor_same, 3)})
        result.update(images=len(written), samples=n_samples)
    result["runs"] = runs
    if len(runs) >= 2:
        result["speedup"] = round(runs[-1]["images_per_s"] / runs[0]["images_per_s"], 3)
    (tmp / "bench.json").write_text(json.dumps(result, indent=1))
    return result
