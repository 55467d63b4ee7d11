"""The fast system's prompt: system prompt (role, traffic rules, actions, answer format), the user turn
(retrieved experiences, the current scene D, the ego-state text) and the parser of its answer
``## Reasoning … ## Decision X``.

Three layouts (``LAYOUTS``), each with its own version (``PROMPT_VERSIONS``):

* ``compact`` (``fast-v4``, the default, ``PROMPT_VERSION``): a short system prompt (role, the six actions, the
  answer format; no rule list — R quotes the rule that applies), exemplars as scene D + decision only, then the
  current D and ego state. About 450 tokens at k = 0 and 1,000 at k = 3 (answer included) with the scratch
  tokenizer, against 1,800 for ``paper`` (which made the CPU recipe drop long examples and run past its time
  budget).
* ``terse`` (``fast-v4-terse``): ``compact`` with a one-line system prompt (the six action codes). For a model
  trained from scratch, to which the role and the format are no information: the system prompt is 89 of the ~480
  tokens of a k = 0 example, the same in every row, and costs a fifth of each step (``fewshot.layout=terse``).
* ``paper`` (``fast-v4-paper``): the LeapAD layout — system prompt with every traffic rule, exemplars
  with their D, ego state, full reasoning and decision. For the Qwen LoRA recipes (``fewshot.layout=paper``).

Builders write the version into their outputs (memory ``stats.json``, every SFT example); a trained model keeps
it (``workbench_model.json``), and the runner builds its prompt with :func:`layout_of` that version, so the LLM
always sees the layout it was trained on. Bump a version whenever a change here (or in the D templates of
``facts_text`` / ``scene_text``) changes that layout's prompts.

The parser is tolerant of markdown variations (``## Decision``, ``**Decision:**``, ``Decision: <AC>.``, case,
trailing punctuation, ``<think>`` blocks, code fences) but strict about the label: an unknown, disallowed or
ambiguous action (``DC or STOP``, two different decisions, a negation) gives ``decision=None`` with the
reason in ``error`` — never a guessed label. ``exact=True`` accepts only the canonical layout written by
:func:`answer_text` and keeps the reasoning verbatim (imports that must round-trip byte for byte).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal, Protocol, get_args

from workbench.agent.facts_text import LIMIT_WORDS, difference_text
from workbench.agent.vocabulary import ACTION_WORDS, META_ACTIONS, TRAFFIC_RULES
from workbench.errors import ConfigError
from workbench.logs.schema import Frame

#: layout -> version. fast-v2: the rule table's traffic-rule sentences, D from scene facts (one layout, the
#: paper's); fast-v3: two layouts (compact: short system prompt, exemplars as D + decision; paper: unchanged) and
#: the ego state's margin to the speed limit.
#: fast-v4: D ends with the ego lane ahead and states the speed differences and the stop margin the rules compare.
#: fast-v4-terse: the compact layout with a one-line system prompt.
Layout = Literal["compact", "terse", "paper"]  # the type of a layout option (config fields use it)
LAYOUTS: tuple[str, ...] = get_args(Layout)
PROMPT_VERSIONS: dict[str, str] = {"compact": "fast-v4", "terse": "fast-v4-terse", "paper": "fast-v4-paper"}
assert tuple(PROMPT_VERSIONS) == LAYOUTS, "every layout has one version"
DEFAULT_LAYOUT = "compact"
PROMPT_VERSION = PROMPT_VERSIONS[DEFAULT_LAYOUT]


def check_layout(layout: str) -> str:
    if layout not in PROMPT_VERSIONS:
        raise ConfigError(f"unknown prompt layout {layout!r} (one of {list(LAYOUTS)})")
    return layout


def prompt_version(layout: str = DEFAULT_LAYOUT) -> str:
    """The version string of ``layout``'s prompts."""
    return PROMPT_VERSIONS[check_layout(layout)]


def layout_of(version: str | None) -> str:
    """The layout a prompt version names (None: the default layout); an unknown version is an error, since the
    model would be sent a prompt it was not trained on."""
    if version is None:
        return DEFAULT_LAYOUT
    for layout, v in PROMPT_VERSIONS.items():
        if v == version:
            return layout
    raise ConfigError(f"unknown prompt version {version!r} (known: {sorted(PROMPT_VERSIONS.values())})")

NAV_TEXT: dict[str | None, str] = {
    "LEFT": "turn left at the next intersection", "RIGHT": "turn right at the next intersection",
    "STRAIGHT": "go straight at the next intersection", "LANE_FOLLOW": "follow the lane",
    "CHANGE_LANE_LEFT": "change to the left lane", "CHANGE_LANE_RIGHT": "change to the right lane", None: "none"}


def ego_text(frame: Frame) -> str:
    """The ego-state text of the fast system's prompt.

    ``"Your current speed is 8.3 m/s, acceleration 0.4 m/s², navigation: follow the lane."`` (speed and the
    forward acceleration in m/s and m/s², ego frame); a speed limit in ``frame.extras["speed_limit_mps"]``
    is appended when the source gives one, with the speed's margin to it (:func:`limit_margin_text`):
    ``" The speed limit is 13.9 m/s (you are 5.6 m/s below it)."``
    """
    text = (f"Your current speed is {frame.ego.speed:.1f} m/s, acceleration {frame.ego.acceleration[0]:.1f} m/s², "
            f"navigation: {NAV_TEXT.get(frame.command, 'none')}.")
    limit = frame.extras.get("speed_limit_mps")
    if isinstance(limit, (int, float)):
        text += f" The speed limit is {float(limit):.1f} m/s ({limit_margin_text(frame.ego.speed, float(limit))})."
    return text


def limit_margin_text(speed_mps: float, limit_mps: float) -> str:
    """``"you are 2.3 m/s below it"`` / ``"… above it"`` / ``"you are at it"``: the speedometer's reading against
    the limit. A model trained from scratch reads "AC or DC or IDLE" off this one number more easily than it learns
    to subtract two numbers written digit by digit."""
    return "you are " + difference_text(speed_mps, limit_mps, "it", LIMIT_WORDS)


def rules_text() -> str:
    """The traffic rules as a bullet list (shared by every system prompt)."""
    return "\n".join(f"- {r}" for r in TRAFFIC_RULES.values())


def system_prompt(layout: str = DEFAULT_LAYOUT) -> str:
    """Role + action vocabulary + answer format of the fast system (``paper``: also the traffic rules)."""
    if check_layout(layout) == "terse":
        return f"Decide the next meta-action: {', '.join(META_ACTIONS)}."
    actions = "\n".join(f"- {a}: {ACTION_WORDS[a]}" for a in META_ACTIONS)
    if layout == "compact":
        return ("You are the fast system of an autonomous driving agent. Read the scene and decide the next "
                f"meta-action, exactly one of:\n{actions}\n"
                "Answer in this format:\n## Reasoning\n<why, citing the rule that applies>\n## Decision\n<ACTION>")
    return ("You are the fast system of an autonomous driving agent. Given a description of the current scene, "
            "the ego state, and similar past experiences, decide the next meta-action.\n"
            f"Traffic rules:\n{rules_text()}\n"
            f"Actions (answer with exactly one):\n{actions}\n"
            "Answer in this format:\n## Reasoning\n<why, citing the rule that applies>\n## Decision\n<ACTION>")


SYSTEM_PROMPT = system_prompt()  # the default layout's


class Shot(Protocol):
    """What the user turn reads of an experience (``memory.Experience`` is one)."""

    description: str
    ego_text: str
    reasoning: str
    decision: str | None


def answer_text(reasoning: str, decision: str | None) -> str:
    """The assistant turn: ``## Reasoning\\n…\\n## Decision\\n<ACTION>`` (the canonical layout)."""
    return f"## Reasoning\n{reasoning}\n## Decision\n{decision}"


def user_prompt(query: Shot, exemplars: Sequence[Shot], layout: str = DEFAULT_LAYOUT) -> str:
    """The user turn: the retrieved experiences, then the current scene and ego state (see the module
    docstring for what each layout shows of an experience)."""
    compact = check_layout(layout) in ("compact", "terse")  # terse differs in the system prompt only
    parts = []
    if exemplars:
        parts.append("Similar past experiences:")
        for i, e in enumerate(exemplars, 1):
            parts.append(f"### Experience {i}\nScene: {e.description}\nDecision: {e.decision}" if compact else
                         f"### Experience {i}\nScene: {e.description}\nEgo state: {e.ego_text}\n"
                         f"{answer_text(e.reasoning, e.decision)}")
    parts.append(f"### Current scene\nScene: {query.description}\nEgo state: {query.ego_text}")
    if not compact:
        parts.append("Give your reasoning and your decision.")
    return "\n\n".join(parts)


def chat_messages(query: Shot, exemplars: Sequence[Shot], layout: str = DEFAULT_LAYOUT) -> list[dict]:
    """``[system, user]`` messages of one decision in ``layout`` (the SFT builder, the eval and the runner)."""
    return [{"role": "system", "content": system_prompt(layout)},
            {"role": "user", "content": user_prompt(query, exemplars, layout)}]


def sft_example(query: Any, exemplars: Sequence[Any], scores: Sequence[float] | None = None,
                layout: str = DEFAULT_LAYOUT) -> dict:
    """One decision as an SFT row in ``messages`` format (an :class:`~workbench.agent.memory.Experience` and its
    retrieved ones): what the memory builder writes, ``eval llm`` scores and the runner sends without its answer."""
    return {"id": query.id, "split": query.split, "prompt_version": prompt_version(layout),
            "exemplar_ids": [e.id for e in exemplars],
            "exemplar_scores": [round(float(s), 6) for s in (scores or [])],
            "messages": [*chat_messages(query, exemplars, layout),
                         {"role": "assistant", "content": query.answer_text()}]}


def prompt_messages(row: dict) -> list[dict]:
    """Every message of an SFT row before its final assistant turn."""
    return [{"role": m["role"], "content": m["content"]} for m in row["messages"][:-1]]


def render_prompt(tokenizer: Any, messages: list[dict]) -> str:
    """The generation prompt in the tokenizer's chat template (what the model sees at inference)."""
    if not getattr(tokenizer, "chat_template", None):
        raise ConfigError(f"tokenizer {getattr(tokenizer, 'name_or_path', '')!r} has no chat template")
    return tokenizer.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)


# ----------------------------------------------------------------------------------------------- parsing

@dataclass
class ParsedAnswer:
    """A parsed answer: ``decision`` is one of the allowed actions, or None with the reason in ``error``."""

    reasoning: str
    decision: str | None
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.decision is not None


_THINK = re.compile(r"<think>.*?(?:</think>|\Z)", re.S | re.I)
_FENCE = re.compile(r"^[ \t]*```[\w-]*[ \t]*$", re.M)
_HEADING = re.compile(
    r"^[ \t>]*(?P<hash>#{1,6})?[ \t]*(?P<b1>[*_]{1,3})?[ \t]*(?:final[ \t]+)?(?P<label>reasoning|decision)"
    r"[ \t]*(?P<c1>[:：])?[ \t]*(?P<b2>[*_]{1,3})?[ \t]*(?P<c2>[:：])?[ \t]*(?P<rest>.*?)[ \t]*$",
    re.I | re.M,
)
_DECOR = " \t*_`'\"<>[]{}"
_NEGATION = re.compile(r"\b(not|no|never|don't|do not|avoid|instead|rather|or|either|unless)\b", re.I)


def _is_heading(m: re.Match) -> bool:
    # "Decision making is hard" in running text is not a heading: a heading is marked by '#', bold, a colon,
    # or stands alone on its line.
    return bool(m.group("hash") or m.group("b1") or m.group("c1") or m.group("c2") or not m.group("rest"))


def _action(value: str, allowed: tuple[str, ...]) -> tuple[str | None, str | None]:
    """``(action, error)`` from the text of a decision section's first line."""
    s = value.strip().strip(_DECOR).rstrip(".!;,").strip(_DECOR)
    m = re.match(r"([A-Za-z_]+)(.*)$", s, re.S)
    if not m:
        return None, f"no action in decision {value!r}"
    token, tail = m.group(1), m.group(2).strip().strip(_DECOR + ".!;,:-–—()")
    action = token.upper()
    if action not in META_ACTIONS:
        return None, f"unknown action {token!r} (expected one of {list(allowed)})"
    if action not in allowed:
        return None, f"action {action!r} is not allowed here (allowed: {list(allowed)})"
    if tail:
        others = {a for a in META_ACTIONS if a != action and re.search(rf"\b{a}\b", tail)}
        if others or _NEGATION.search(tail):
            return None, f"ambiguous decision {value.strip()!r}"
    return action, None


def _parse_exact(text: str, allowed: tuple[str, ...]) -> ParsedAnswer:
    """The canonical layout of :func:`answer_text`; the reasoning is kept verbatim (trailing newlines aside)."""
    d = text.rfind("## Decision\n")
    if d < 0:
        return ParsedAnswer("", None, "no '## Decision' section")
    decision = text[d + len("## Decision\n"):].strip()
    head = text[:d]
    r = head.find("## Reasoning\n")
    reasoning = (head[r + len("## Reasoning\n"):] if r >= 0 else head).rstrip("\n")
    if decision not in allowed:
        return ParsedAnswer(reasoning, None, f"decision {decision!r} is not one of {allowed}")
    if not reasoning.strip():
        return ParsedAnswer("", None, "empty reasoning")
    return ParsedAnswer(reasoning, decision)


def parse_answer(text: str, actions: Sequence[str] = META_ACTIONS, *, exact: bool = False) -> ParsedAnswer:
    """Parse ``## Reasoning … ## Decision X``; see the module docstring for what is accepted."""
    allowed = tuple(actions)
    if exact:
        return _parse_exact(text, allowed)
    body = _FENCE.sub("", _THINK.sub("", text or ""))
    heads = [m for m in _HEADING.finditer(body) if _is_heading(m)]
    decisions = [(i, m) for i, m in enumerate(heads) if m.group("label").lower() == "decision"]
    if not decisions:
        return ParsedAnswer("", None, "no '## Decision' section")
    first_i, first_m = decisions[0]
    reason_heads = [m for m in heads[:first_i] if m.group("label").lower() == "reasoning"]
    if reason_heads:
        r = reason_heads[-1]
        reasoning = (r.group("rest") + "\n" + body[r.end():first_m.start()]).strip()
    else:
        reasoning = body[:first_m.start()].strip()
    found: list[str] = []
    for i, m in decisions:
        end = heads[i + 1].start() if i + 1 < len(heads) else len(body)
        value = m.group("rest") or next((ln for ln in body[m.end():end].splitlines() if ln.strip()), "")
        action, err = _action(value, allowed)
        if err:
            return ParsedAnswer(reasoning, None, err)
        found.append(action)  # type: ignore[arg-type]
    if len(set(found)) > 1:
        return ParsedAnswer(reasoning, None, f"conflicting decisions {found}")
    if not reasoning:
        return ParsedAnswer("", None, "empty reasoning")
    return ParsedAnswer(reasoning, found[0])
