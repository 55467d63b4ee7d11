"""The fast system's prompt and the one answer parser."""

from __future__ import annotations

import pytest

from workbench.agent.memory import Experience
from workbench.agent.prompts import (
    PROMPT_VERSION,
    SYSTEM_PROMPT,
    answer_text,
    chat_messages,
    ego_text,
    layout_of,
    parse_answer,
    prompt_version,
    system_prompt,
    user_prompt,
)
from workbench.agent.vocabulary import ACTION_WORDS, META_ACTIONS, TRAFFIC_RULES
from workbench.errors import ConfigError
from workbench.logs.schema import Ego, Frame


def test_prompt_version_and_system_prompt():
    assert isinstance(PROMPT_VERSION, str) and PROMPT_VERSION == "fast-v4" == prompt_version("compact")
    assert prompt_version("paper") == "fast-v4-paper"
    assert layout_of("fast-v4") == "compact" and layout_of("fast-v4-paper") == "paper" and layout_of(None) == "compact"
    with pytest.raises(ConfigError, match="unknown prompt version"):
        layout_of("fast-v2")
    with pytest.raises(ConfigError, match="unknown prompt layout"):
        system_prompt("long")
    paper = system_prompt("paper")
    for text in (SYSTEM_PROMPT, paper):
        assert all(f"- {a}: {ACTION_WORDS[a]}" in text for a in META_ACTIONS)
        assert text.endswith("## Reasoning\n<why, citing the rule that applies>\n## Decision\n<ACTION>")
    assert all(r in paper for r in TRAFFIC_RULES.values())
    assert not any(r in SYSTEM_PROMPT for r in TRAFFIC_RULES.values())  # compact: R quotes the rule it applies
    assert len(SYSTEM_PROMPT) < len(paper) / 4


def test_terse_layout_is_compact_with_a_one_line_system_prompt():
    assert prompt_version("terse") == "fast-v4-terse" and layout_of("fast-v4-terse") == "terse"
    terse = system_prompt("terse")
    assert "\n" not in terse and all(a in terse for a in META_ACTIONS) and len(terse) < len(SYSTEM_PROMPT) / 4

    class S:
        description, ego_text, reasoning, decision = "a car 20 m ahead", "Your current speed is 3.0 m/s.", "R", "DC"

    assert user_prompt(S(), [S()], "terse") == user_prompt(S(), [S()], "compact")


def test_ego_text_units_and_limit():
    f = Frame("e", 0, 0, ego=Ego(speed=8.26, acceleration=(0.44, 0.0, 0.0)), command="LANE_FOLLOW")
    assert ego_text(f) == "Your current speed is 8.3 m/s, acceleration 0.4 m/s², navigation: follow the lane."
    f.extras["speed_limit_mps"] = 13.9
    assert ego_text(f).endswith(" The speed limit is 13.9 m/s (you are 5.6 m/s below it).")
    f.ego.speed = 15.04
    assert ego_text(f).endswith(" The speed limit is 13.9 m/s (you are 1.1 m/s above it).")
    f.ego.speed = 13.93
    assert ego_text(f).endswith(" The speed limit is 13.9 m/s (you are at it).")
    f.command = None
    assert "navigation: none." in ego_text(f)


def test_user_prompt_layout():
    ex = Experience("a", None, "D1", "E1", "R1", "DC")
    q = Experience("q", None, "Dq", "Eq", "", None)
    text = user_prompt(q, [ex], "paper")
    assert text == ("Similar past experiences:\n\n### Experience 1\nScene: D1\nEgo state: E1\n## Reasoning\nR1\n"
                    "## Decision\nDC\n\n### Current scene\nScene: Dq\nEgo state: Eq\n\n"
                    "Give your reasoning and your decision.")
    assert user_prompt(q, [], "paper").startswith("### Current scene\nScene: Dq")
    assert user_prompt(q, [ex]) == ("Similar past experiences:\n\n### Experience 1\nScene: D1\nDecision: DC\n\n"
                                    "### Current scene\nScene: Dq\nEgo state: Eq")
    assert user_prompt(q, []) == "### Current scene\nScene: Dq\nEgo state: Eq"
    assert chat_messages(q, [ex], "paper") == [{"role": "system", "content": system_prompt("paper")},
                                               {"role": "user", "content": text}]


@pytest.mark.parametrize("text, decision", [
    ("## Reasoning\nClear.\n## Decision\nAC", "AC"),
    ("## Reasoning\nClear.\n## Decision\nAC\n", "AC"),
    ("## reasoning\nClear.\n## decision\nac.", "AC"),
    ("## Reasoning:\nClear.\n## Decision:\n**IDLE**", "IDLE"),
    ("**Reasoning**: Clear.\n**Decision**: <DC>", "DC"),
    ("Reasoning: Clear.\nDecision: `STOP`!", "STOP"),
    ("### Reasoning\nClear.\n### Final Decision\nLCL (change to the left lane)", "LCL"),
    ("```markdown\n## Reasoning\nClear.\n## Decision\nLCR\n```", "LCR"),
    ("<think>maybe DC</think>\n## Reasoning\nClear.\n## Decision\nAC", "AC"),
    ("## Reasoning\nDecision making matters here. Clear.\n## Decision\nAC", "AC"),
    ("Clear road, no hazards.\n## Decision\nAC", "AC"),  # no Reasoning heading: the text before Decision
    ("## Reasoning\nClear.\n## Decision\nAC\n## Decision\nAC", "AC"),
    ("## Reasoning\nClear.\n## Decision\nDC or STOP", None),
    ("## Reasoning\nClear.\n## Decision\nSTOP, not AC", None),
    ("## Reasoning\nClear.\n## Decision\nnot STOP", None),
    ("## Reasoning\nClear.\n## Decision\nAC\n## Decision\nDC", None),
    ("## Reasoning\nClear.\n## Decision\nACCELERATE", None),
    ("## Reasoning\nClear.\n## Decision\nturn left", None),
    ("## Reasoning\nClear.", None),
    ("## Reasoning\n\n## Decision\nAC", None),  # no reasoning
    ("", None),
])
def test_parse_answer(text, decision):
    p = parse_answer(text)
    assert p.decision == decision
    assert p.ok == (decision is not None) and (p.error is None) == (decision is not None)
    if decision is not None:
        assert p.reasoning in ("Clear.", "Clear road, no hazards.", "Decision making matters here. Clear.")


def test_parse_respects_allowed_actions():
    p = parse_answer("## Reasoning\nGo left.\n## Decision\nLCL", actions=["AC", "DC", "IDLE", "STOP"])
    assert p.decision is None and "not allowed" in p.error


def test_exact_mode_round_trips_the_canonical_layout():
    reasoning = "  Two spaces in front,\n\nblank lines and ## inside ##  "
    for a in META_ACTIONS:
        p = parse_answer(answer_text(reasoning, a), exact=True)
        assert (p.reasoning, p.decision) == (reasoning, a)
    assert parse_answer("## Reasoning\nok\n## Decision\nSPEED", exact=True).error == \
        f"decision 'SPEED' is not one of {META_ACTIONS}"
    assert parse_answer("## Reasoning\n \n## Decision\nAC", exact=True).error == "empty reasoning"
    assert parse_answer("no sections", exact=True).error == "no '## Decision' section"
    # The tolerant mode reads the same text, but strips the reasoning.
    assert parse_answer(answer_text(reasoning, "DC")).reasoning == reasoning.strip()
