"""``stats.json`` and the dataset card of a contrastive set: label histograms, positive fractions, the
chance-level P@1 of each space, near-duplicates and warnings.

The chance-level P@1 (:func:`workbench.agent.positives.chance_p_at_1`) is what retrieval by a random
encoder scores: per query, the share of the bank (the same split, the query's own episode left out) that is
positive, averaged over every query. An encoder's P@1 means something only above it; when it exceeds
``chance_warn_above`` (0.7 by default) the space is nearly degenerate (most pairs are positives) and a warning
says so. Non-train splits also get it against the train split as the bank (``chance_p_at_1_vs_train``), the
retrieval the runner does.
"""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np

from workbench.agent.positives import acc_positive_mask, act_positive_mask, chance_p_at_1, steer_bin


def _groups(rows: list[dict]) -> np.ndarray:
    return np.array([f"{r['dataset']}/{r['episode_id']}" for r in rows], dtype=object)


def chance_levels(rows: list[dict], sigma_act: float, bank: list[dict] | None = None) -> dict[str, float | None]:
    """``{"act", "acc"}`` chance-level P@1 of ``rows`` as queries against ``bank`` (default: themselves)."""
    bank = rows if bank is None else bank
    out = {}
    for space, key in (("act", "steer"), ("acc", "brake_on")):
        p = chance_p_at_1([r[key] for r in rows], _groups(rows), [r[key] for r in bank], _groups(bank),
                          space=space, sigma=sigma_act)
        out[space] = None if p is None else round(p, 6)
    return out


def decision_histogram(rows: list[dict]) -> dict[str, int]:
    """Records per teacher decision; ``"null"`` counts the frames the teacher could not decide."""
    counts = Counter("null" if r.get("decision") is None else r["decision"] for r in rows)
    return dict(sorted(counts.items()))


def _positive_fractions(steer: np.ndarray, brake: np.ndarray, cfg: Any, rng: np.random.Generator) -> dict:
    """Mean fraction of positives per query over all pairs (self excluded), on up to stats_max_queries queries."""
    n = len(steer)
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
    return {"act": round(act_frac, 6), "acc": round(acc_frac, 6), "sigma_act": cfg.sigma_act, "act_by_sigma": by_sigma}


def _near_duplicate_rate(rows: list[dict], cfg: Any) -> float:
    """Consecutive kept records of one episode with (almost) the same labels and ego state."""
    dup = pairs = 0
    for a, b in zip(rows, rows[1:], strict=False):
        if (a["dataset"], a["episode_id"]) != (b["dataset"], b["episode_id"]):
            continue
        pairs += 1
        if (abs(a["steer"] - b["steer"]) < cfg.near_duplicate_steer and a["brake_on"] == b["brake_on"]
                and max(abs(x - y) for x, y in zip(a["ego_state"], b["ego_state"], strict=True)) < cfg.near_duplicate_ego):
            dup += 1
    return round(dup / pairs, 6) if pairs else 0.0


def _warnings(stats: dict, cfg: Any) -> list[str]:
    out = []
    chance, pf = stats["chance_p_at_1"], stats["positive_fraction"]
    for space, name in (("act", "ACT"), ("acc", "ACC")):
        level, how = chance[space], "chance-level P@1"
        if level is None:  # one episode: only within-episode pairs exist
            level, how = pf[space], "positive fraction (one episode, within-episode pairs)"
        if stats["records"] and level > cfg.chance_warn_above:
            extra = (f" at sigma={cfg.sigma_act}" if space == "act" else
                     f"; brake_on true {stats['brake_on']['true']}, false {stats['brake_on']['false']}")
            out.append(f"{name} space is degenerate: {how} {level:.3f} > {cfg.chance_warn_above:g} "
                       f"(random retrieval scores that){extra}")
    return out


def split_stats(rows: list[dict], cfg: Any, rng: np.random.Generator, train: list[dict] | None = None) -> dict:
    """``stats.json`` entry of one split (``train``: the train split's rows, the bank for ``*_vs_train``)."""
    n = len(rows)
    steer = np.array([r["steer"] for r in rows], dtype=np.float64)
    brake = np.array([r["brake_on"] for r in rows], dtype=bool)
    hist = np.bincount(steer_bin(steer, cfg.steer_bins), minlength=cfg.steer_bins) if n else np.zeros(cfg.steer_bins, int)
    stats: dict[str, Any] = {
        "records": n, "episodes": len({(r["dataset"], r["episode_id"]) for r in rows}),
        "steer_histogram": {"edges": np.linspace(-1, 1, cfg.steer_bins + 1).round(6).tolist(), "counts": hist.tolist()},
        "brake_on": {"true": int(brake.sum()), "false": int(n - brake.sum())},
        "meta_action": dict(sorted(Counter(r["meta_action"] for r in rows).items())),
        "decision": decision_histogram(rows),
        "datasets": dict(sorted(Counter(r["dataset"] for r in rows).items())),
        "positive_fraction": _positive_fractions(steer, brake, cfg, rng),
        "chance_p_at_1": {**chance_levels(rows, cfg.sigma_act), "sigma_act": cfg.sigma_act,
                          "bank": "same split, the query's episode excluded"},
    }
    if train is not None and train is not rows:
        stats["chance_p_at_1_vs_train"] = {**chance_levels(rows, cfg.sigma_act, train), "sigma_act": cfg.sigma_act,
                                           "bank": "train split"}
    stats["near_duplicate_rate"] = _near_duplicate_rate(rows, cfg)
    stats["warnings"] = _warnings(stats, cfg)
    return stats


CARD = """# Contrastive ACT/ACC set: {name}

Built by `workbench build contrastive` from {datasets}. One record per frame (stride {stride}),
cameras: {cameras}. Splits by episode/scene. Images: {images}.

| split | records | episodes | brake_on | ACT chance P@1 (σ={sigma}) | ACC chance P@1 | ACT positives/query | ACC positives/query | near-duplicates |
|---|---|---|---|---|---|---|---|---|
{rows}

Chance P@1: the P@1 of random retrieval (per query, the share of positives among the split's records of other
episodes); an encoder must beat it. Positive rules (`workbench.agent.positives`): ACT positive when
|Δsteer| < σ (steer normalised [-1, 1], positive right; strict); ACC positive when both frames brake or both
do not.

Columns: `id`, `images` (paths relative to {image_base}), `cameras`, `ego_state` (9 values: one-hot LEFT,
RIGHT, STRAIGHT, LANE_FOLLOW, CHANGE_LANE_LEFT, CHANGE_LANE_RIGHT, then vx, vy, speed in m/s), `steer`,
`brake_on`, `brake`, `throttle`, `speed_mps`, `meta_action`, `episode_id`, `frame_index`, `timestamp_us`,
`dataset`, `source`, `split`, `steer_bin`, `weight` (class-balanced x dataset-mixing sampling weight, mean 1
per split), `decision` (the analytic teacher's meta-action, the memory bank's S of the same frame id; null where
it cannot decide). All formats: `docs/formats.md`.

Decisions per split: {decisions}

Load: `workbench.data.load_dataset_dir(DIR)` (a `ContrastiveDataset`: rows with absolute image paths, numpy
arrays, a `datasets.Dataset`).

Warnings: {warnings}
"""


def _fmt(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.3f}"


def render_card(name: str, names: list[str], cfg: Any, stats: dict) -> str:
    table = "\n".join(
        f"| {s} | {st['records']} | {st['episodes']} | {st['brake_on']['true']} | {_fmt(st['chance_p_at_1']['act'])} | "
        f"{_fmt(st['chance_p_at_1']['acc'])} | {st['positive_fraction']['act']:.3f} | "
        f"{st['positive_fraction']['acc']:.3f} | {st['near_duplicate_rate']:.3f} |" for s, st in stats["splits"].items())
    copied = cfg.images == "copy"
    size = ("original size" if not cfg.image_size else f"{cfg.image_size}×{cfg.image_size} px" if cfg.resize_mode == "square"
            else f"longest side {cfg.image_size} px")
    images = (f"copied into `images/` ({size}, `{cfg.image_ext}`)" if copied else
              "referenced in the source logs (roots in `manifest.json` `info.image_roots`)")
    return CARD.format(name=name, datasets=", ".join(f"`{n}`" for n in names), stride=cfg.stride,
                       cameras=cfg.cameras or "front", sigma=cfg.sigma_act, rows=table, images=images,
                       image_base="this folder" if copied else "the dataset's image root",
                       decisions="; ".join(f"{s} {st['decision']}" for s, st in stats["splits"].items()),
                       warnings="; ".join(stats["warnings"]) or "none")
