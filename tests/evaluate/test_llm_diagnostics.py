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


def test_number_copy_sets_the_stepwise_thresholds_aside():
    # "under 2 s" is the table's threshold, not a number R copies: the teacher's stepwise R copies all of its own
    import random

    from tests.agent.test_rules import car, frame
    from workbench.agent.facts import facts_from_frame
    from workbench.agent.facts_text import describe_facts
    from workbench.agent.rules import decide

    facts = facts_from_frame(frame(16.0, [car("a", 30.0, vx=14.0, lane="ego_lane")], left=False, right=False))
    answer = f"## Reasoning\n{decide(facts, reasoning='stepwise').reasoning}\n## Decision\nDC"
    assert "time gap 1.6 s, under 2 s; time to collision 12.5 s, 10 s or more" in answer
    got = number_copy_rate([describe_facts(facts, random.Random(0))], [answer])
    assert got["rate"] == 1.0 and got["numbers"] == 4  # the lead's 25 m, 1.6 s, 12.5 s and 11.0 m/s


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


def test_first_wrong_check_names_the_check_a_wrong_answer_departs_at():
    from workbench.evaluate.llm_diagnostics import first_wrong_check

    teacher = ("## Reasoning\nLanes: left free, right none. Lead: a car 40 m ahead (time gap 2.5 s), so safe. "
               "Speed: the speed limit is 25.0 m/s (you are 3.0 m/s below it), so below the limit. Road: the way is "
               "clear, I speed up. Rule: r. Therefore I should accelerate (AC).\n## Decision\nAC")
    too_close = "## Reasoning\nLanes: left free, right none. Lead: a car 40 m ahead (time gap 1.5 s), so too close. Rule: r.\n## Decision\nDC"
    skipped = "## Reasoning\nLanes: left free, right none. Speed: ..., so over the limit. Rule: r.\n## Decision\nDC"
    same = teacher.replace("## Decision\nAC", "## Decision\nIDLE")
    cited = "## Reasoning\nThe lead is 40 m ahead. Rule: r.\n## Decision\nAC"
    got = first_wrong_check([teacher, teacher, teacher, teacher, teacher, cited],
                            [too_close, too_close, skipped, same, None, "## Decision\nDC"],
                            ["AC"] * 6, ["DC", "DC", "DC", "IDLE", None, "DC"])
    assert got["wrong"] == 5  # the cited teacher R has no checks: not counted
    assert got["by_check"] == {"Lead": 3, "Lanes": 1, "(same verdicts)": 1}  # no answer: missing from the first check
    assert got["top"][0] == {"check": "Lead", "teacher": "safe", "model": "too close", "count": 2}
    assert {"check": "Lead", "teacher": "safe", "model": "(other check: Speed)", "count": 1} in got["top"]
    assert {"check": "Lanes", "teacher": "left free, right none", "model": "(missing)", "count": 1} in got["top"]
    assert first_wrong_check([teacher], [teacher], ["AC"], ["AC"]) is None
    lines = report_lines({"first_wrong_check": got})
    assert "| Lead | safe | too close | 2 |" in lines
