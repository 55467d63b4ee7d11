"""The checklist reasoning: the same decisions as the cited one, each check's verdict, D's numbers only."""

import random

import pytest

from tests.agent.test_rules import SCENES, _numbers, car, frame
from workbench.agent.checklist import PULLS_AWAY, VERDICTS
from workbench.agent.facts import facts_from_frame
from workbench.agent.facts_text import describe_facts, lead_sentence
from workbench.agent.memory_config import MemoryConfig
from workbench.agent.prompts import limit_margin_text
from workbench.agent.rules import RULE_IDS, decide
from workbench.agent.teachers import AnalyticTeacher, AnalyticTeacherConfig, TeachRequest
from workbench.agent.vocabulary import ACTION_WORDS, TRAFFIC_RULES
from workbench.errors import ConfigError


@pytest.mark.parametrize("style", ["checklist", "quoted", "verdicts"])
@pytest.mark.parametrize("rule_id", RULE_IDS)
def test_checklist_decides_as_the_table_and_cites_only_d(rule_id, style):
    facts = facts_from_frame(SCENES[rule_id])
    cited, checked = decide(facts), decide(facts, reasoning=style)
    assert (checked.action, checked.rule_id, checked.traffic_rule) == (cited.action, cited.rule_id, cited.traffic_rule)
    assert checked.reasoning.startswith("Lanes: left ")
    assert checked.reasoning.endswith(f"Rule: {TRAFFIC_RULES[checked.traffic_rule]} Therefore I should "
                                      f"{ACTION_WORDS[checked.action]} ({checked.action}).")
    last = checked.reasoning.split(" Rule: ")[0].rsplit(". ", 1)[-1]  # the last check: "Label: verdict (facts)."
    if rule_id != "keep":  # keep: no check acts; every other rule's verdict opens the last check
        assert last.split(": ", 1)[1].startswith(VERDICTS[rule_id]), (rule_id, checked.reasoning)
    ego_line = ("" if facts.speed_limit_mps is None else f"The speed limit is {facts.speed_limit_mps:.1f} m/s "
                f"({limit_margin_text(facts.ego_speed_mps, facts.speed_limit_mps)}).")  # prompts.ego_text's words
    for seed in range(3):
        d = describe_facts(facts, random.Random(seed))
        assert _numbers(checked.reasoning) <= _numbers(f"{d} {ego_line}")
        if style == "quoted":  # each check's text is a phrase of D (or of the ego line), word for word
            for line in checked.reasoning.split(" Rule: ")[0].split(". ")[1:]:
                label, verdict_text = line.split(": ", 1)
                text = verdict_text.split(": ", 1)[1].rstrip(".") if ": " in verdict_text else ""
                for part in text.removeprefix("it is free, ").split("; "):
                    if _numbers(part):
                        assert part.lower() in f"{d} {ego_line}".lower(), part
    if style == "verdicts":  # the checklist's lines without their parentheses: the same verdicts, no number
        head = checked.reasoning.split(" Rule: ")[0]
        assert not _numbers(head) and "(" not in head
        full = decide(facts, reasoning="checklist").reasoning.split(" Rule: ")[0]
        assert [line.rstrip(".") for line in head.split(". ")] == [line.split(" (")[0].rstrip(".")
                                                                  for line in full.split(". ")]


def test_checks_before_the_deciding_one_state_their_quiet_verdicts():
    # a lead pulling away (no headway rule) too near to call the road clear, then the speed check decides
    over = decide(facts_from_frame(frame(28.0, [car("a", 58.0, vx=30.0, lane="ego_lane")])), reasoning="checklist")
    assert over.rule_id == "over_limit"
    head = over.reasoning.split(" Rule: ")[0]
    assert head.index("Lead: safe (a car 53 m ahead in the ego lane at 30.0 m/s, 5.0 m/s above the speed limit, time gap "
                      "1.9 s, pulling away at 2.0 m/s).") < head.index("Speed: over the limit (I drive at 28.0 m/s, the limit is 25.0 m/s).")
    keep = decide(facts_from_frame(SCENES["keep"]), reasoning="checklist")
    assert "Speed: near the limit" in keep.reasoning and "I speed up" not in keep.reasoning
    wait = decide(facts_from_frame(SCENES["route_wait"]), reasoning="checklist").reasoning
    assert wait.index("Navigation: not yet (it asks for the left lane, which is not free).") < wait.index(
        "Navigation: I wait for a gap.")


def test_the_memory_builder_chooses_the_style():
    facts = facts_from_frame(SCENES["headway"])
    req = TeachRequest(id="r", description=describe_facts(facts, random.Random(0)), ego_text="", facts=facts)
    res = AnalyticTeacher(AnalyticTeacherConfig(reasoning="checklist")).teach([req])[0]
    assert res.reasoning == decide(facts, reasoning="checklist").reasoning and "Lead: too close (" in res.reasoning
    assert AnalyticTeacher().teach([req])[0].reasoning == decide(facts).reasoning
    with pytest.raises(ConfigError, match="analytic.reasoning"):
        MemoryConfig(analytic=AnalyticTeacherConfig(reasoning="bullets")).validate()
    with pytest.raises(ValueError, match="reasoning"):
        decide(facts, reasoning="bullets")


def test_the_obstacle_check_states_the_time_gap_that_decides_passing_it():
    # The left lane is free both times; only the obstacle's time gap (>= 1.5 s to pass) tells LCL from STOP.
    for x_m, action in ((50.0, "LCL"), (35.0, "STOP")):
        facts = facts_from_frame(frame(25.0, [car("c", x_m, lane="ego_lane", attrs=["vehicle.crashed"])], left=True))
        d = decide(facts, reasoning="checklist")
        gap_s = round(facts.obstacle.gap_m / 25.0, 1)
        assert d.action == action and (gap_s >= 1.5) == (action == "LCL")
        assert f"time gap {gap_s:.1f} s" in d.reasoning.split("Obstacle: ")[1].split(" Rule: ")[0]


@pytest.mark.parametrize("style", ["checklist", "quoted"])
def test_the_keep_right_check_states_the_time_gap_it_weighs(style):
    # The right lane is free both times; its vehicle ahead over 3 s away: keep right; under 2 s: stay.
    for x_m, verdict in ((55.0, "I keep right"), (30.0, "I stay")):
        facts = facts_from_frame(frame(15.0, [car("r", x_m, y=-3.5, vx=20.0, lane="right_lane")], limit=15.0,
                                       right=True))
        gap_s = facts.right.ahead_time_gap_s
        assert (gap_s >= 3.0 if verdict == "I keep right" else gap_s < 2.0), gap_s
        r = decide(facts, reasoning=style).reasoning
        check = r.split("Right lane: ")[1]
        assert check.startswith(verdict) and f"({gap_s:.1f} s away)" in check.split(" Rule: ")[0]
        assert f"at 20.0 m/s, 5.0 m/s above the speed limit ({gap_s:.1f} s away)" in describe_facts(facts, random.Random(0))


@pytest.mark.parametrize("style", ["checklist", "quoted", "verdicts"])
def test_the_lead_check_says_why_a_slow_lead_is_not_overtaken(style):
    from workbench.agent.checklist import OVERTAKE_RIGHT_PAST_LEFT

    # A lead slow enough to overtake (14 m/s against the 25 m/s limit, 2.8 s away, no headway rule), the left lane
    # free but its car ahead slower than the lead and nearer (35 m against 40 m bumper to bumper): the rule keeps
    # the lane, and R says why.
    lead = car("a", 45.0, vx=14.0, lane="ego_lane")
    left_car = car("l", 40.0, y=3.5, vx=13.5, lane="left_lane")
    facts = facts_from_frame(frame(16.0, [lead, left_car], left=True, right=False))
    d = decide(facts, reasoning=style)
    assert (d.action, d.rule_id) == ("IDLE", "keep")
    check = d.reasoning.split("Lead: ")[1].split(" Rule: ")[0]
    assert check.startswith("safe, slower than my target, but no free lane is better")
    description = describe_facts(facts, random.Random(0))
    if style == "checklist":
        assert "; a car 35 m ahead in the left lane, 0.5 m/s slower than the lead)." in check
    if style == "quoted":  # D's own phrase for that car
        phrase = check.split("; ")[-1].split(". ")[0]
        assert phrase.startswith("a car 35 m ahead in the left lane at 13.5 m/s") and phrase in description
    ego_line = f"The speed limit is 25.0 m/s ({limit_margin_text(16.0, 25.0)})."  # prompts.ego_text's words
    assert _numbers(d.reasoning) <= _numbers(f"{description} {ego_line}")
    # With a free right lane and nothing ahead there, the rule overtakes on the right and says why not left.
    d = decide(facts_from_frame(frame(16.0, [lead, left_car], left=True, right=True)), reasoning=style)
    assert (d.action, d.rule_id) == ("LCR", "overtake_right")
    assert d.reasoning.split("Lead: ")[1].startswith(OVERTAKE_RIGHT_PAST_LEFT)
    # A better left lane (its car 1 m/s or more faster than the lead): overtake there, no lane passed over.
    faster = car("l", 40.0, y=3.5, vx=15.5, lane="left_lane")
    d = decide(facts_from_frame(frame(16.0, [lead, faster], left=True, right=True)), reasoning=style)
    assert d.rule_id == "overtake_left" and "no better" not in d.reasoning.split(" Rule: ")[0]
    # Too close to that slow lead (25 m at 16 m/s) with the no-better left lane free: headway slows down, and R
    # says why it does not overtake.
    close = car("a", 30.0, vx=14.0, lane="ego_lane")
    slow_left = car("l", 37.0, y=3.5, vx=13.5, lane="left_lane")  # 7 m beyond the lead: no better
    d = decide(facts_from_frame(frame(16.0, [close, slow_left], left=True, right=False)), reasoning=style)
    assert (d.action, d.rule_id) == ("DC", "headway")
    assert d.reasoning.split("Lead: ")[1].startswith("too close, slower than my target, but no free lane is better")
    if style != "verdicts":
        assert "left lane" in d.reasoning.split("Lead: ")[1].split(" Rule: ")[0]


def _quoted_first_scenes():
    lead, left_car = car("a", 45.0, vx=14.0, lane="ego_lane"), car("l", 40.0, y=3.5, vx=13.5, lane="left_lane")
    passed_over = {"keep_past_left": frame(16.0, [lead, left_car], left=True, right=False),
                   "overtake_right_past_left": frame(16.0, [lead, left_car], left=True, right=True)}
    return {**SCENES, **passed_over}


@pytest.mark.parametrize("name", sorted(_quoted_first_scenes()))
def test_quoted_first_writes_the_quoted_phrases_before_their_verdicts(name):
    # quoted "Label: verdict: phrases." and quoted_first "Label: phrases, so verdict.": the same checks, verdicts
    # and phrases of D, the order within each check reversed; the same decision and rule sentence.
    facts = facts_from_frame(_quoted_first_scenes()[name])
    quoted, first = decide(facts, reasoning="quoted"), decide(facts, reasoning="quoted_first")
    assert (first.action, first.rule_id) == (quoted.action, quoted.rule_id)
    q_head, q_rule = quoted.reasoning.split(" Rule: ")
    f_head, f_rule = first.reasoning.split(" Rule: ")
    assert f_rule == q_rule
    expected = []
    for line in q_head.split(". "):
        label, rest = line.rstrip(".").split(": ", 1)
        verdict, _, text = rest.partition(": ")
        expected.append(f"{label}: {text}, so {verdict}" if text and label != "Lanes" else f"{label}: {rest}")
    assert [line.rstrip(".") for line in f_head.split(". ")] == expected
    if name == "headway":  # the deciding number comes before the verdict it decides
        lead_check = f_head.split("Lead: ")[1]
        assert lead_check.index("time gap ") < lead_check.index(", so too close")


@pytest.mark.parametrize("name", sorted(_quoted_first_scenes()))
def test_check_verdicts_reads_the_same_verdicts_in_every_checklist_style(name):
    from workbench.agent.checklist import check_verdicts

    facts = facts_from_frame(_quoted_first_scenes()[name])
    head = decide(facts, reasoning="verdicts").reasoning.split(" Rule: ")[0]  # "Label: verdict." lines, no numbers
    expected = [tuple(line.rstrip(".").split(": ", 1)) for line in head.split(". ")]
    for style in ("checklist", "quoted", "quoted_first", "stepwise"):
        answer = f"## Reasoning\n{decide(facts, reasoning=style).reasoning}\n## Decision\nIDLE"
        assert check_verdicts(answer) == expected, style
    assert check_verdicts(f"## Reasoning\n{decide(facts).reasoning}\n## Decision\nIDLE") == []  # a cited R


@pytest.mark.parametrize("style", ["stepwise", "stepwise_quoted"])
@pytest.mark.parametrize("name", sorted(_quoted_first_scenes()))
def test_stepwise_is_quoted_first_with_the_lead_check_taken_apart(name, style):
    # every check but the lead's word for word quoted_first's; the lead's the same verdict after its steps; the
    # same decision; every number D's once the table's thresholds ("under 2 s") are set aside
    from workbench.builders.memory.quality import unsupported_mentions

    facts = facts_from_frame(_quoted_first_scenes()[name])
    first, steps = decide(facts, reasoning="quoted_first"), decide(facts, reasoning=style)
    assert (steps.action, steps.rule_id) == (first.action, first.rule_id)
    f_lines, s_lines = (d.reasoning.split(" Rule: ")[0].split(". ") for d in (first, steps))
    assert len(f_lines) == len(s_lines)
    for f_line, s_line in zip(f_lines, s_lines):
        if f_line.startswith("Lead: a") or f_line.startswith("Lead: an"):
            assert s_line.rsplit(", so ", 1)[1] == f_line.rsplit(", so ", 1)[1]
            opening = lead_sentence(facts) if style == "stepwise_quoted" else facts.lead.phrase()  # D's phrase
            assert s_line.startswith(f"Lead: {opening}; time gap ") or facts.ego_standing
        else:
            assert s_line == f_line
    ego_line = f"The speed limit is {facts.speed_limit_mps:.1f} m/s" if facts.speed_limit_mps is not None else ""
    d = describe_facts(facts, random.Random(0))
    assert unsupported_mentions(steps.reasoning, f"{d} {ego_line} "
                                f"({limit_margin_text(facts.ego_speed_mps, facts.speed_limit_mps or 0.0)})") == []


def _band_of(value, cuts, last=None):
    lo, mid = cuts
    if value < lo:
        return "low"
    if value < mid:
        return "mid"
    return "high" if last is None or value <= last else "beyond"


@pytest.mark.parametrize("style", ["stepwise", "stepwise_quoted"])
def test_stepwise_lead_bands_follow_the_numbers_they_follow(style):
    # random lead scenes: each band names the side of its threshold the printed number is on, the speed step
    # says "slower than my target" exactly when the lead is at least 1 m/s below the limit, a free lane is
    # judged only for a slow lead within 4 s, and the verdict is the table's
    import re

    from workbench.agent.checklist import check_verdicts

    rng, seen = random.Random(7), set()
    bands = {"under 2 s": "low", "2 to 3 s": "mid", "3 to 4 s": "high", "over 4 s": "beyond", "under 6 s": "low",
             "6 to 10 s": "mid", "10 s or more": "high"}
    for _ in range(400):
        v = rng.uniform(3.0, 30.0)
        objs = [car("a", rng.uniform(10.0, 120.0), vx=rng.uniform(2.0, 32.0), lane="ego_lane")]
        if rng.random() < 0.6:
            objs.append(car("l", rng.uniform(10.0, 120.0), y=3.5, vx=rng.uniform(2.0, 32.0), lane="left_lane"))
        facts = facts_from_frame(frame(v, objs, left=rng.random() < 0.6, right=rng.random() < 0.5))
        d = decide(facts, reasoning=style)
        assert check_verdicts(f"## Reasoning\n{d.reasoning}") == check_verdicts(
            f"## Reasoning\n{decide(facts, reasoning='quoted_first').reasoning}")
        lead = d.reasoning.split("Lead: ")[1].split(", so ")[0]
        own = re.split(r"; (?:left|right) lane: ", lead)[0].partition("; ")[2]  # the lead's steps, before any lane's
        if m := re.search(r"time gap ([\d.]+) s, ([^;]+)", own):
            assert bands[m.group(2)] == _band_of(float(m.group(1)), (2.0, 3.0), 4.0), lead
            seen.add(m.group(2))
        if m := re.search(r"time to collision ([\d.]+) s, ([^;]+)", own):
            assert bands[m.group(2)] == _band_of(float(m.group(1)), (6.0, 10.0)), lead
            seen.add(m.group(2))
        if m := re.search(r"pulling away at ([\d.]+) m/s, ([^;]+)", own):
            assert (m.group(2) == "1 m/s or more") == (float(m.group(1)) >= 1.0), lead
        if m := re.search(r"([\d.]+) m/s below the speed limit, ([^;]+)", own):
            assert (m.group(2) == "slower than my target") == (float(m.group(1)) >= 1.0), lead
        slow = "the speed limit, slower than my target" in lead
        gap_ok = bool(re.search(r"time gap [\d.]+ s, (under 2|2 to 3|3 to 4)", lead))
        away = "pulling away at" in own  # a lead getting away is not overtaken: no lane is judged for it
        assert (" lane: " in lead) == (slow and gap_ok and not away and (facts.left.free or facts.right.free)), lead
        verdict = d.reasoning.split("Lead: ")[1].split(" Rule: ")[0].split(", so ")[1]
        assert (PULLS_AWAY in verdict) == (slow and gap_ok and away), verdict
    assert seen == set(bands)  # every band occurs
