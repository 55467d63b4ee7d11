"""The memory-following probes of ``eval llm``: the query's own scene first, with its target or another decision."""

from __future__ import annotations

import re

import pytest

from workbench.agent.memory import MemoryBank
from workbench.evaluate.llm_following import PROBE_DECISION, following_scores, probe_prompts, report_lines
from workbench.evaluate.llm_memory import pool_of
from workbench.testing.tiny_sft import tiny_experiences


def _rows(bank: MemoryBank, split: str) -> list[dict]:
    return [{"id": e.id, "messages": [{"role": "system", "content": "S"}, {"role": "user", "content": "U"},
                                      {"role": "assistant", "content": "A"}]}
            for e in bank.experiences if e.split == split]


@pytest.mark.parametrize("layout", ["terse", "paper"])
def test_probe_prompts_show_the_own_scene_first(layout):
    bank = MemoryBank(tiny_experiences({"train": 4, "val": 2}, frames=6))
    rows = _rows(bank, "val")
    by_id = {e.id: e for e in bank.experiences}
    targets = [by_id[r["id"]].decision for r in rows]
    for probe in ("own", "other"):
        msgs, shown = probe_prompts(rows, targets, bank, layout, 3, probe, tokens=None, pool_rows=pool_of(bank))
        assert shown == (targets if probe == "own" else [PROBE_DECISION[t] for t in targets])
        for r, m, s in zip(rows, msgs, shown, strict=True):
            q = by_id[r["id"]]
            user = m[-1]["content"]
            blocks = user.split("### Experience ")[1:]
            assert len(blocks) == 3 and blocks[0].startswith(f"1\nScene: {q.description}\n")
            assert re.search(rf"## Decision\n{s}$|Decision: {s}$", blocks[0].split("\n\n")[0].strip())
            assert f"### Current scene\nScene: {q.description}\n" in user
            if probe == "other" and layout == "paper":
                assert "led to a collision" in blocks[0] and f"({s})" in blocks[0]
            assert m[:-1] == [{"role": "system", "content": "S"}]
    with pytest.raises(ValueError, match="probe"):
        probe_prompts(rows, targets, bank, "terse", 3, "mine", tokens=None, pool_rows=pool_of(bank))


def test_following_scores_count_takeovers_per_target():
    targets = ["IDLE", "IDLE", "AC", "AC"]
    shown = ["DC", "DC", "DC", "DC"]
    answers = ["## Reasoning\nx\n## Decision\nDC", "## Reasoning\nx\n## Decision\nIDLE",
               "## Reasoning\nx\n## Decision\nAC", "garbage"]
    s = following_scores(targets, shown, answers)
    assert (s["takeover_rate"], s["kept_rate"], s["parse_failure_rate"]) == (0.25, 0.5, 0.25)
    assert s["by_target"] == {"AC": {"n": 2, "takeover_rate": 0.0, "kept_rate": 0.5},
                              "IDLE": {"n": 2, "takeover_rate": 0.5, "kept_rate": 0.5}}
    lines = "\n".join(report_lines({"k": 3, "base": "random", "own": s, "other": s}))
    assert "| other | 4 | 0.250 | 0.500 | 0.250 |" in lines and "| IDLE | 2 | 0.500 | 0.500 |" in lines
    assert report_lines({}) == [] and "Skipped: no bank." in report_lines({"skipped": "no bank"})
