"""Diagnostics of the fast-system evaluation, by hand: R's copied numbers and the accuracy per teacher rule."""

import pytest

from workbench.evaluate.llm_diagnostics import number_copy_rate, per_rule, reasoning_head, report_lines


def test_number_copy_counts_r_numbers_before_the_quoted_rule():
    prompt = "Ego drives at 25.0 m/s; the lead is 12 m ahead (time gap 0.5 s)."
    good = "## Reasoning\nLead: too close (12 m ahead, time gap 0.5 s). Rule: keep 2 s. Therefore DC.\n## Decision\nDC"
    bad = "## Reasoning\nSpeed: I drive at 25.0 m/s, the limit is 23.1 m/s. Rule: 1 m/s.\n## Decision\nDC"
    assert reasoning_head(good) == "## Reasoning\nLead: too close (12 m ahead, time gap 0.5 s)."
    # good: 12, 0.5 found; bad: 25.0 found, 23.1 not; the rule's 2 and 1 are not counted; None cites nothing
    got = number_copy_rate([prompt, prompt, prompt], [good, bad, None])
    assert got == {"rate": pytest.approx(3 / 4), "numbers": 4, "answers": 3}
    assert number_copy_rate([prompt], ["## Decision\nIDLE"])["rate"] is None


def test_per_rule_accuracy_and_wrong_answers():
    ids = ["a", "b", "c", "d", "e"]
    rule_of = {"a": "headway", "b": "headway", "c": "headway", "d": "keep"}
    got = per_rule(ids, ["DC", "DC", "DC", "IDLE", "AC"], ["DC", "IDLE", None, "IDLE", "AC"], rule_of)
    assert list(got) == ["headway", "keep", "unknown"]
    assert got["headway"] == {"n": 3, "accuracy": pytest.approx(1 / 3), "wrong": {"IDLE": 1, "INVALID": 1}}
    assert got["keep"] == {"n": 1, "accuracy": 1.0, "wrong": {}} and got["unknown"]["n"] == 1
    lines = report_lines({"number_copy": {"rate": 0.25, "numbers": 8, "answers": 2}, "per_rule": got})
    assert any("0.250 of 8" in x for x in lines) and "| headway | 3 | 0.333 | IDLE 1, INVALID 1 |" in lines
    assert "The answers' R cite no numbers." in report_lines({"number_copy": {"rate": None, "numbers": 0, "answers": 1}})
