"""SFT rows for the fast LLM: square-root class balancing of the rarer decisions."""

from __future__ import annotations

import math

import pytest

from workbench.errors import ConfigError, LogError
from workbench.train.sft_data import balance_repeats, target_decisions


def _row(i: int, decision: str) -> dict:
    return {"id": f"r{i}", "messages": [{"role": "user", "content": "scene"},
                                        {"role": "assistant", "content": f"## Reasoning\nwhy\n## Decision\n{decision}"}]}


def test_rare_decisions_are_repeated_by_the_square_root_of_their_rarity_up_to_the_cap():
    decisions = ["IDLE"] * 100 + ["AC"] * 40 + ["DC"] * 20 + ["LCR"] * 3 + ["STOP"] * 1
    items = list(range(len(decisions)))
    out, repeats = balance_repeats(items, decisions, max_repeat=4)
    # sqrt(100/40) = 1.58 -> 2, sqrt(5) = 2.24 -> 2, sqrt(33.3) = 5.8 -> capped at 4, sqrt(100) = 10 -> 4
    assert repeats == {"AC": 2, "DC": 2, "IDLE": 1, "LCR": 4, "STOP": 4}
    assert len(out) == 100 + 80 + 40 + 12 + 4
    assert out[:100] == list(range(100)) and out[100:104] == [100, 100, 101, 101]  # copies follow their original
    assert out[-4:] == [163] * 4
    assert balance_repeats(items, decisions, max_repeat=1)[0] == items  # a cap of 1 turns it off
    uncapped = balance_repeats(items, decisions, max_repeat=50)[1]
    assert uncapped["STOP"] == 10 and uncapped["LCR"] == round(math.sqrt(100 / 3))


def test_decision_is_read_from_the_answer_and_a_row_without_one_is_named():
    assert target_decisions([_row(0, "LCL"), _row(1, "STOP")], "train.jsonl") == ["LCL", "STOP"]
    with pytest.raises(LogError, match="train.jsonl.*r7.*messages"):
        target_decisions([_row(0, "LCL"), _row(7, "TURN")], "train.jsonl")
    with pytest.raises(ConfigError, match="balance_max_repeat"):
        balance_repeats([1], ["AC"], 0)
