"""Memory following in ``workbench eval llm``: does the model take over the decision of a memory of its own scene?

After a reflection the runner retrieves the corrected memory of the very scene the ego is in (similarity 1.0, the
first exemplar), and reflection improves driving only if the fast model then decides what that memory says. Two
probes on the held-out queries of the evaluation, each showing the query's own experience first (its D verbatim)
and then the k - 1 best exemplars of the base retrieval (scene tokens when the evaluation has them, else random;
never from the query's episode):

* ``own``: the memory carries the query's target decision. ``accuracy``: a model that reads its memories is near 1.
* ``other``: the memory carries another decision, the kind a reflection writes instead (:data:`PROBE_DECISION`:
  AC / IDLE -> DC, LCL / LCR -> IDLE, DC -> STOP, STOP -> DC), with a reasoning saying so in layouts that show
  one. ``takeover_rate``: the share answering the memory's decision; ``kept_rate``: the share still answering
  the target (what D leads to). A model that ignores memories takes over about 0, one that copies blindly 1;
  a corrected memory helps only as far as it is taken over. ``by_target``: both per target class.

The probe's decision contradicts D, so ``other`` is no accuracy measure: it asks how far a memory of the same scene
outweighs D, which is what a correction needs (``fewshot.same_scene_share`` rows teach it).
"""

from __future__ import annotations

import dataclasses
from collections import Counter

from workbench.agent.memory import MemoryBank
from workbench.agent.prompts import prompt_messages, user_prompt
from workbench.agent.vocabulary import ACTION_WORDS
from workbench.builders.memory.fewshot import OVERRIDE_DECISION
from workbench.evaluate.decision_metrics import decision_of
from workbench.evaluate.llm_memory import Setting, setting_prompts

#: The decisions the few-shot builder's override rows show instead (the more cautious one a reflection writes),
#: and for STOP, which those rows never override, DC.
PROBE_DECISION = {**OVERRIDE_DECISION, "STOP": "DC"}
PROBES = ("own", "other")


def probe_reasoning(original: str, shown: str) -> str:
    """The R of the ``other`` probe's memory (layouts that show R): a correction's, in the agent's words."""
    return (f"Reflection: in this scene I chose {original} ({ACTION_WORDS[original]}), which led to a collision; "
            f"{shown} avoids it. Therefore I should {ACTION_WORDS[shown]} ({shown}).")


def probe_exemplars(rows: list[dict], bank: MemoryBank, layout: str, k: int, *, tokens: str | None,
                    pool_rows: list[int], seed: int = 0) -> list[list[str]]:
    """The ids of the k - 1 exemplars of the base retrieval each row shows after its own memory (both probes)."""
    if k <= 1:
        return [[] for _ in rows]
    base = Setting("tokens", "tokens") if tokens else Setting("random", "random")
    return setting_prompts(rows, base, bank, layout, k - 1, tokens=tokens, pool_rows=pool_rows, seed=seed)[1]


def probe_prompts(rows: list[dict], targets: list[str], bank: MemoryBank, layout: str, k: int, probe: str, *,
                  tokens: str | None, pool_rows: list[int], seed: int = 0,
                  exemplar_ids: list[list[str]] | None = None) -> tuple[list[list[dict]], list[str]]:
    """(prompt messages, the decision the own memory shows) of every row for ``probe`` (module docstring);
    ``exemplar_ids``: :func:`probe_exemplars` already retrieved (else retrieved here)."""
    if probe not in PROBES:
        raise ValueError(f"probe {probe!r}: expected one of {PROBES}")
    by_id = {e.id: e for e in bank.experiences}
    ex_ids = exemplar_ids if exemplar_ids is not None else probe_exemplars(
        rows, bank, layout, k, tokens=tokens, pool_rows=pool_rows, seed=seed)
    msgs, shown = [], []
    for r, t, ids in zip(rows, targets, ex_ids, strict=True):
        q = by_id[r["id"]]
        own = dataclasses.replace(q, decision=t)
        if probe == "other":
            d = PROBE_DECISION[t]
            own = dataclasses.replace(q, decision=d, reasoning=probe_reasoning(t, d))
        m = prompt_messages(r)
        m[-1] = {"role": "user", "content": user_prompt(q, [own, *(by_id[i] for i in ids)], layout)}
        msgs.append(m)
        shown.append(own.decision)
    return msgs, shown


def following_scores(targets: list[str], shown: list[str], answers: list[str | None]) -> dict:
    """``takeover_rate`` (answer = the memory's decision), ``kept_rate`` (answer = the target), the parse-failure
    rate and both rates per target class."""
    pred = [decision_of(a) for a in answers]
    n = len(targets)
    if not n:
        return {"n": 0}
    by: dict[str, Counter] = {}
    for t, s, p in zip(targets, shown, pred, strict=True):
        c = by.setdefault(t, Counter())
        c["n"] += 1
        c["takeover"] += p == s
        c["kept"] += p == t
    return {"n": n, "takeover_rate": round(sum(p == s for p, s in zip(pred, shown, strict=True)) / n, 4),
            "kept_rate": round(sum(p == t for p, t in zip(pred, targets, strict=True)) / n, 4),
            "parse_failure_rate": round(sum(p is None for p in pred) / n, 4),
            "by_target": {t: {"n": c["n"], "takeover_rate": round(c["takeover"] / c["n"], 4),
                              "kept_rate": round(c["kept"] / c["n"], 4)} for t, c in sorted(by.items())}}


def report_lines(following: dict) -> list[str]:
    """The report's section on memory following (empty when it was not measured)."""
    if not following:
        return []
    if "skipped" in following:
        return ["", "## Memory following", "", f"Skipped: {following['skipped']}."]
    own, other = following["own"], following["other"]
    lines = ["", "## Memory following (the query's own scene shown first)", "",
             f"k = {following['k']}: the query's own experience, then {following['k'] - 1} exemplar(s) of "
             f"{following['base']} retrieval. `own`: that memory carries the target decision; `other`: it carries "
             "the decision a reflection would write instead ("
             + ", ".join(f"{a}→{d}" for a, d in PROBE_DECISION.items()) + ").", "",
             "| probe | n | answers the memory's decision | answers the target | parse failures |", "|---|---|---|---|---|",
             f"| own | {own['n']} | {own['takeover_rate']:.3f} | {own['kept_rate']:.3f} | "
             f"{own['parse_failure_rate']:.3f} |",
             f"| other | {other['n']} | {other['takeover_rate']:.3f} | {other['kept_rate']:.3f} | "
             f"{other['parse_failure_rate']:.3f} |", "",
             "| target | n | other: takes over | other: keeps the target |", "|---|---|---|---|"]
    lines += [f"| {t} | {v['n']} | {v['takeover_rate']:.3f} | {v['kept_rate']:.3f} |"
              for t, v in other["by_target"].items()]
    return lines
