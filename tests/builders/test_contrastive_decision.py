"""The contrastive set's ``decision`` column: the memory bank's S of the same frame, its histogram in stats.json,
the card and the manifest; ``decisions=false`` leaves it null."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import pytest

from workbench.agent.memory import MemoryBank
from workbench.agent.memory_config import MemoryConfig
from workbench.agent.retrieval import TextEmbeddingKey
from workbench.builders.contrastive import (
    DECISION_SOURCE,
    ContrastiveConfig,
    build_contrastive,
    load_contrastive,
)
from workbench.builders.memory.bank import build_memory
from workbench.logs.schema import META_ACTIONS
from workbench.logs.spec import adhoc_spec


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory) -> Path:
    """Four short simulated episodes, one per scenario (small top-down images)."""
    from workbench.sim.highway import SimConfig
    from workbench.sim.recorder import CollectConfig, collect

    out = tmp_path_factory.mktemp("sim") / "log"
    sim = SimConfig(steps=12, image_width=160, image_height=90, pixels_per_metre=3.0, vehicles=8)
    collect(CollectConfig(scenarios=["highway", "merge", "roundabout", "intersection"], episodes=4, seed=5,
                          policy="mix", sim=sim), out, workers=1, progress=False)
    return out


@pytest.fixture(scope="module")
def built(sim_log, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("built")
    spec = adhoc_spec("native", str(sim_log), overrides=["split.val_fraction=0.5"])
    stats = build_contrastive([spec], tmp / "con", ContrastiveConfig(image_size=32), progress=False)
    with pytest.MonkeyPatch.context() as mp:  # the bank's S needs no text model (importing one takes ~15 s)
        mp.setattr(TextEmbeddingKey, "available", staticmethod(lambda: False))
        build_memory(spec, tmp / "mem", MemoryConfig())
    return stats, tmp / "con", MemoryBank.load(tmp / "mem")


def _splits(con: Path) -> list[str]:
    return sorted(json.loads((con / "manifest.json").read_text())["counts"])


def test_decision_equals_the_memory_banks_s_on_every_shared_frame(built):
    _, con, bank = built
    rows = [r for split in _splits(con) for r in load_contrastive(con, split)]
    s_of = {e.id: e.decision for e in bank}
    shared = [r for r in rows if r["id"] in s_of]
    assert len(shared) == len(rows) > 10  # every record is a bank frame
    assert [r["decision"] for r in shared] == [s_of[r["id"]] for r in shared]
    assert all(r["decision"] in META_ACTIONS for r in rows)
    assert len({r["decision"] for r in rows}) >= 3  # the collection's scenes call for several decisions


def test_decision_histogram_in_stats_card_and_manifest(built):
    stats, con, _ = built
    on_disk = json.loads((con / "stats.json").read_text())
    manifest = json.loads((con / "manifest.json").read_text())
    for split in _splits(con):
        rows = load_contrastive(con, split)
        expect = dict(sorted(Counter(rows["decision"]).items()))
        assert on_disk["splits"][split]["decision"] == expect == stats["splits"][split]["decision"]
        assert manifest["info"]["decision"]["histogram"][split] == expect
        assert sum(expect.values()) == len(rows)
    assert manifest["info"]["decision"]["source"] == DECISION_SOURCE
    assert "`decision`" in (con / "README.md").read_text()


def test_decisions_off_gives_a_null_column_and_the_rest_unchanged(sim_log, built, tmp_path):
    _, con, _ = built
    spec = adhoc_spec("native", str(sim_log), overrides=["split.val_fraction=0.5"])
    build_contrastive([spec], tmp_path / "off", ContrastiveConfig(image_size=32, decisions=False), progress=False)
    on, off = load_contrastive(con, "train"), load_contrastive(tmp_path / "off", "train")
    assert set(off["decision"]) == {None}
    assert json.loads((tmp_path / "off" / "stats.json").read_text())["splits"]["train"]["decision"] == {"null": len(off)}
    assert on.column_names == off.column_names and on.column_names[-1] == "decision"  # a new last column only
    for col in on.column_names:
        if col not in ("decision", "images"):
            assert on[col] == off[col], col
