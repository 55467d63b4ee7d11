"""Contrastive ACT/ACC sets for the scene encoder: one record per frame, split by episode/scene.

``workbench build contrastive --spec datasets/X.yaml --out DIR [key=value ...]`` writes::

    DIR/
      train.parquet, val.parquet   one record per frame (or .jsonl with format=jsonl); load_contrastive(DIR, split)
      stats.json                   label histograms, positive fractions at sigma, near-duplicate rate, warnings
      config.yaml                  the resolved ContrastiveConfig + the input specs
      README.md                    dataset card

A record (all units in the field names or below):

``id`` ``"<dataset>/<episode>/<frame index>"``; ``images`` absolute image paths (one per camera in ``cameras``;
the front camera by default); ``ego_state`` the 9-value ``ego_state_vector`` (``EGO_STATE_LAYOUT``);
``steer`` normalised [-1, 1] (positive right); ``brake_on`` bool; ``brake`` / ``throttle`` in [0, 1];
``speed_mps``; ``meta_action`` (``labels.meta_action_from_trajectory``); ``episode_id``, ``frame_index``,
``timestamp_us``; ``dataset`` (spec name), ``source`` (reader source: carla, nuscenes, ...); ``split``;
``steer_bin``; ``weight`` a sampling weight (class balancing x per-dataset mixing, mean 1 per split).

Splits come from each spec's ``split`` (by episode: 70/30 by a stable hash with the default
``split.mode: fraction, val_fraction: 0.3``; nuScenes specs should use ``split.mode: source`` for the
official train/val scene split). Positive rules live in :mod:`workbench.builders.positives`.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np
from tqdm import tqdm

from workbench.builders.labels import LabelConfig, label_episode
from workbench.builders.positives import SIGMA_ACT, acc_positive_mask, act_positive_mask
from workbench.config import check, save_config, to_dict
from workbench.errors import ConfigError
from workbench.logs.schema import Frame, ego_state_vector
from workbench.logs.spec import DatasetSpec

log = logging.getLogger(__name__)

Format = Literal["parquet", "jsonl"]
FORMATS = get_args(Format)
#: Camera names tried, in order, when no camera is configured ("the front camera").
FRONT_CAMERAS = ("CAM_FRONT", "front", "rgb_front", "FRONT", "camera_front", "rgb")


@dataclass
class ContrastiveConfig:
    """Options of the contrastive-set builder."""

    cameras: list[str] | None = None  # None: the front camera (FRONT_CAMERAS, a name with "front", a lone camera)
    stride: int = 1  # keep every stride-th frame of each episode
    sigma_act: float = SIGMA_ACT  # ACT positive threshold on |Δsteer| (normalised steer)
    steer_bins: int = 20  # equal-width bins over [-1, 1] for the histogram and balancing
    balance: bool = True  # class-balanced sampling weights over (steer bin, brake_on)
    balance_power: float = 1.0  # weight ∝ frequency^-power (1: fully balanced, 0.5: square root)
    max_balance_weight: float = 20.0  # clip of a balancing weight relative to the mean
    # Mixing: spec name -> share of the sampling mass (unnamed datasets: 1); empty: mass ∝ dataset size.
    dataset_weights: dict[str, float] = field(default_factory=dict)
    require_images: bool = True  # skip frames without the chosen camera(s) (counted in stats)
    labels: LabelConfig = field(default_factory=LabelConfig)
    format: Format = "parquet"
    overwrite: bool = False
    stats_max_queries: int = 4096  # queries sampled per split for the positive fractions
    stats_sigmas: list[float] = field(default_factory=lambda: [0.02, 0.04, 0.08])  # ACT fractions also at these
    degenerate_fraction: float = 0.95  # warn when one brake state / one steer bin holds at least this share
    near_duplicate_steer: float = 1e-3  # consecutive records closer than this in steer ...
    near_duplicate_ego: float = 0.05  # ... and in every ego-state value, with equal brake_on, are near-duplicates
    seed: int = 0

    def validate(self) -> None:
        if self.stride < 1:
            raise ConfigError(f"stride must be >= 1, got {self.stride}")
        if self.sigma_act <= 0:
            raise ConfigError(f"sigma_act must be > 0, got {self.sigma_act}")
        if self.steer_bins < 1:
            raise ConfigError(f"steer_bins must be >= 1, got {self.steer_bins}")
        bad = {k: v for k, v in self.dataset_weights.items() if v < 0}
        if bad:
            raise ConfigError(f"dataset_weights must be >= 0, got {bad}")
        self.labels.validate()


def pick_cameras(frame: Frame, cameras: list[str] | None) -> list[str] | None:
    """The camera names to use for ``frame`` (``None`` when one is missing)."""
    if cameras:
        return cameras if all(c in frame.cameras for c in cameras) else None
    for name in FRONT_CAMERAS:
        if name in frame.cameras:
            return [name]
    fronts = sorted(n for n in frame.cameras if "front" in n.lower() and not any(s in n.lower() for s in ("left", "right")))
    if fronts:
        return [fronts[0]]
    # A lone camera (e.g. the simulator's "top") is used unless its name says it looks elsewhere.
    if len(frame.cameras) == 1:
        only = next(iter(frame.cameras))
        if not any(s in only.lower() for s in ("back", "rear", "left", "right", "side")):
            return [only]
    return None


def steer_bin(steer: np.ndarray, bins: int) -> np.ndarray:
    """Equal-width bin index in [0, bins) of normalised steer values (clipped to [-1, 1])."""
    s = np.clip(np.asarray(steer, dtype=np.float64), -1.0, 1.0)
    return np.minimum(((s + 1.0) / 2.0 * bins).astype(int), bins - 1)


def _records_of_spec(spec: DatasetSpec, cfg: ContrastiveConfig, skipped: Counter) -> list[dict]:
    out: list[dict] = []
    for ep in tqdm(spec.reader().iter_episodes(), desc=f"contrastive {spec.name}", unit="episode"):
        split = spec.split_of(ep)
        actions = label_episode(ep.frames, cfg.labels)
        for k, f in enumerate(ep.frames):
            if k % cfg.stride:
                continue
            if f.controls is None:
                skipped["no_controls"] += 1
                continue
            cams = pick_cameras(f, cfg.cameras)
            if cams is None and cfg.require_images:
                skipped["no_camera"] += 1
                continue
            cams = cams or []
            out.append({
                "id": f"{spec.name}/{ep.episode_id}/{f.index}",
                "images": [f.cameras[c].image_path for c in cams], "cameras": cams,
                "ego_state": [float(v) for v in ego_state_vector(f)],
                "steer": float(np.clip(f.controls.steer, -1.0, 1.0)), "brake_on": bool(f.controls.brake_on),
                "brake": float(f.controls.brake), "throttle": float(f.controls.throttle),
                "speed_mps": float(f.ego.speed), "meta_action": actions[k],
                "episode_id": ep.episode_id, "frame_index": f.index, "timestamp_us": f.timestamp_us,
                "dataset": spec.name, "source": ep.source, "split": split,
            })
    return out


def _assign_weights(records: list[dict], cfg: ContrastiveConfig) -> None:
    """Class-balancing x dataset-mixing weights, mean 1 within each split.

    Within a dataset, weight ∝ freq(steer_bin, brake_on)^-balance_power (clipped). A dataset's total mass is
    ∝ its record count when ``dataset_weights`` is empty, else ∝ ``dataset_weights.get(name, 1.0)`` (so
    ``carla=1 nuscenes=1`` samples both equally whatever their sizes, ``carla=3`` alone gives CARLA 3/4 of a
    two-dataset mix). A name that matches no input dataset is an error (a typo would silently do nothing).
    """
    for split in sorted({r["split"] for r in records}):
        rows = [r for r in records if r["split"] == split]
        by_ds: dict[str, list[dict]] = {}
        for r in rows:
            by_ds.setdefault(r["dataset"], []).append(r)
        mass = {ds: (float(cfg.dataset_weights.get(ds, 1.0)) if cfg.dataset_weights else float(len(rs)))
                for ds, rs in by_ds.items()}
        total_mass = sum(mass.values()) or 1.0
        for ds, rs in by_ds.items():
            keys = [(r["steer_bin"], r["brake_on"]) for r in rs]
            if cfg.balance:
                freq = Counter(keys)
                w = np.array([freq[k] ** -cfg.balance_power for k in keys], dtype=np.float64)
                w = np.minimum(w / w.mean(), cfg.max_balance_weight)
            else:
                w = np.ones(len(rs))
            w = w / w.sum() * (mass[ds] / total_mass) * len(rows)
            for r, wi in zip(rs, w, strict=True):
                r["weight"] = float(wi)


def _split_stats(rows: list[dict], cfg: ContrastiveConfig, rng: np.random.Generator) -> dict[str, Any]:
    n = len(rows)
    steer = np.array([r["steer"] for r in rows], dtype=np.float64)
    brake = np.array([r["brake_on"] for r in rows], dtype=bool)
    hist = np.bincount(steer_bin(steer, cfg.steer_bins), minlength=cfg.steer_bins) if n else np.zeros(cfg.steer_bins, int)
    stats: dict[str, Any] = {
        "records": n, "episodes": len({(r["dataset"], r["episode_id"]) for r in rows}),
        "steer_histogram": {"edges": np.linspace(-1, 1, cfg.steer_bins + 1).round(6).tolist(), "counts": hist.tolist()},
        "brake_on": {"true": int(brake.sum()), "false": int(n - brake.sum())},
        "meta_action": dict(sorted(Counter(r["meta_action"] for r in rows).items())),
        "datasets": dict(sorted(Counter(r["dataset"] for r in rows).items())),
    }
    # Mean fraction of positives per query (self excluded), on up to stats_max_queries sampled queries.
    act_frac = acc_frac = 0.0
    by_sigma: dict[str, float] = {}
    if n >= 2:
        q = rng.choice(n, size=min(n, cfg.stats_max_queries), replace=False)
        sigmas = [cfg.sigma_act, *cfg.stats_sigmas]
        act_hits = [0] * len(sigmas)
        acc_hits = 0
        for start in range(0, len(q), 512):
            qi = q[start:start + 512]
            for k, sg in enumerate(sigmas):
                act_hits[k] += int(act_positive_mask(steer[qi], steer, sg).sum()) - len(qi)
            acc_hits += int(acc_positive_mask(brake[qi], brake).sum()) - len(qi)
        denom = len(q) * (n - 1)
        act_frac, acc_frac = act_hits[0] / denom, acc_hits / denom
        by_sigma = {f"{sg:g}": round(h / denom, 6) for sg, h in zip(sigmas[1:], act_hits[1:], strict=True)}
    stats["positive_fraction"] = {"act": round(act_frac, 6), "acc": round(acc_frac, 6), "sigma_act": cfg.sigma_act,
                                  "act_by_sigma": by_sigma}
    # Near-duplicates: consecutive kept records of one episode with (almost) the same labels and ego state.
    dup = pairs = 0
    for a, b in zip(rows, rows[1:], strict=False):
        if (a["dataset"], a["episode_id"]) != (b["dataset"], b["episode_id"]):
            continue
        pairs += 1
        if (abs(a["steer"] - b["steer"]) < cfg.near_duplicate_steer and a["brake_on"] == b["brake_on"]
                and max(abs(x - y) for x, y in zip(a["ego_state"], b["ego_state"], strict=True)) < cfg.near_duplicate_ego):
            dup += 1
    stats["near_duplicate_rate"] = round(dup / pairs, 6) if pairs else 0.0
    warnings = []
    if n:
        top = max(stats["brake_on"].values()) / n
        if top >= cfg.degenerate_fraction:
            state = "braking" if brake.mean() >= 0.5 else "not braking"
            warnings.append(f"ACC space is degenerate: {top:.1%} of records are {state}")
        if hist.max() / n >= cfg.degenerate_fraction:
            warnings.append(f"ACT space is degenerate: {hist.max() / n:.1%} of records fall in one steer bin")
        if act_frac >= cfg.degenerate_fraction:
            warnings.append(f"ACT space is degenerate: {act_frac:.1%} of pairs are positives at sigma={cfg.sigma_act}")
    stats["warnings"] = warnings
    return stats


def _write_rows(rows: list[dict], path: Path, fmt: str) -> None:
    if fmt == "jsonl":
        with open(path, "w") as fh:
            for r in rows:
                fh.write(json.dumps(r, separators=(",", ":")) + "\n")
        return
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(pa.Table.from_pylist(rows, schema=_SCHEMA()), path)


def _SCHEMA():  # noqa: N802 - a lazily built constant
    import pyarrow as pa

    return pa.schema([
        ("id", pa.string()), ("images", pa.list_(pa.string())), ("cameras", pa.list_(pa.string())),
        ("ego_state", pa.list_(pa.float32())), ("steer", pa.float32()), ("brake_on", pa.bool_()),
        ("brake", pa.float32()), ("throttle", pa.float32()), ("speed_mps", pa.float32()),
        ("meta_action", pa.string()), ("episode_id", pa.string()), ("frame_index", pa.int64()),
        ("timestamp_us", pa.int64()), ("dataset", pa.string()), ("source", pa.string()), ("split", pa.string()),
        ("steer_bin", pa.int32()), ("weight", pa.float32()),
    ])


_CARD = """# Contrastive ACT/ACC set: {name}

Built by `workbench build contrastive` from {datasets}. One record per frame (stride {stride}),
cameras: {cameras}. Splits by episode/scene.

| split | records | episodes | brake_on | ACT positives/query (σ={sigma}) | ACC positives/query | near-duplicates |
|---|---|---|---|---|---|---|
{rows}

Positive rules (`workbench.builders.positives`): ACT positive when |Δsteer| < σ (steer normalised [-1, 1],
positive right; strict); ACC positive when both frames brake or both do not.

Columns: `id`, `images` (absolute paths), `cameras`, `ego_state` (9 values: one-hot LEFT, RIGHT, STRAIGHT,
LANE_FOLLOW, CHANGE_LANE_LEFT, CHANGE_LANE_RIGHT, then vx, vy, speed in m/s), `steer`, `brake_on`, `brake`,
`throttle`, `speed_mps`, `meta_action`, `episode_id`, `frame_index`, `timestamp_us`, `dataset`, `source`,
`split`, `steer_bin`, `weight` (class-balanced x dataset-mixing sampling weight, mean 1 per split).

Load: `workbench.builders.contrastive.load_contrastive(DIR, "train")` (a `datasets.Dataset`).

Warnings: {warnings}
"""


def build_contrastive(specs: list[DatasetSpec], out_dir: str | os.PathLike, cfg: ContrastiveConfig | None = None) -> dict:
    """Build the contrastive set of ``specs`` (one or more datasets, mixed) into ``out_dir``; returns stats.

    The folder is built under a temporary name and renamed into place, so it is either complete or absent;
    an existing finished folder is only replaced with ``cfg.overwrite``.
    """
    cfg = cfg or ContrastiveConfig()
    check(cfg)
    if not specs:
        raise ConfigError("build contrastive: no input dataset")
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise ConfigError(f"build contrastive: dataset names must be unique, got {names}")
    unknown = sorted(set(cfg.dataset_weights) - set(names))
    if unknown:
        raise ConfigError(f"dataset_weights name unknown dataset(s) {unknown}; the inputs are {names}")
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()) and not cfg.overwrite:
        raise ConfigError(f"{out} already exists and is not empty; pass overwrite=true to replace it")
    for spec in specs:
        if spec.source == "nuscenes" and spec.split.mode != "source":
            log.warning("%s: nuScenes input split by %r; the paper uses the official train/val scenes "
                        "(split.mode=source)", spec.name, spec.split.mode)
    skipped: Counter = Counter()
    records: list[dict] = []
    for spec in specs:
        records.extend(_records_of_spec(spec, cfg, skipped))
    if not records:
        raise ConfigError(f"build contrastive: no usable frame in {names} (skipped: {dict(skipped)})")
    bins = steer_bin(np.array([r["steer"] for r in records]), cfg.steer_bins)
    for r, b in zip(records, bins, strict=True):
        r["steer_bin"] = int(b)
    _assign_weights(records, cfg)

    tmp = out.with_name(f".{out.name}.partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    rng = np.random.default_rng(cfg.seed)
    stats: dict[str, Any] = {"datasets": names, "skipped_frames": dict(skipped), "splits": {}}
    for split in sorted({r["split"] for r in records}):
        rows = [r for r in records if r["split"] == split]
        _write_rows(rows, tmp / f"{split}.{cfg.format}", cfg.format)
        stats["splits"][split] = _split_stats(rows, cfg, rng)
    stats["warnings"] = [f"{s}: {w}" for s, st in stats["splits"].items() for w in st["warnings"]]
    for w in stats["warnings"]:
        log.warning(w)
    (tmp / "stats.json").write_text(json.dumps(stats, indent=1))
    save_config({"contrastive": to_dict(cfg), "specs": [to_dict(s) for s in specs]}, tmp / "config.yaml")
    table = "\n".join(
        f"| {s} | {st['records']} | {st['episodes']} | {st['brake_on']['true']} | {st['positive_fraction']['act']:.3f} | "
        f"{st['positive_fraction']['acc']:.3f} | {st['near_duplicate_rate']:.3f} |" for s, st in stats["splits"].items())
    (tmp / "README.md").write_text(_CARD.format(
        name=out.name, datasets=", ".join(f"`{n}`" for n in names), stride=cfg.stride,
        cameras=cfg.cameras or "front", sigma=cfg.sigma_act, rows=table,
        warnings="; ".join(stats["warnings"]) or "none"))
    if out.exists():
        shutil.rmtree(out)
    os.replace(tmp, out)
    return stats


def load_contrastive(out_dir: str | os.PathLike, split: str = "train"):
    """A built split as an in-memory ``datasets.Dataset`` (parquet or jsonl, whichever the folder holds)."""
    import datasets

    out = Path(out_dir)
    if (out / f"{split}.parquet").exists():
        import pyarrow.parquet as pq

        return datasets.Dataset(pq.read_table(out / f"{split}.parquet"))
    if (out / f"{split}.jsonl").exists():
        with open(out / f"{split}.jsonl") as fh:
            return datasets.Dataset.from_list([json.loads(line) for line in fh if line.strip()])
    have = sorted(p.stem for p in out.glob("*.parquet")) + sorted(p.stem for p in out.glob("*.jsonl"))
    raise ConfigError(f"{out}: no {split}.parquet or {split}.jsonl (splits here: {have})")
