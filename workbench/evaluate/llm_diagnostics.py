"""Why a fast-system model is wrong: accuracy per rule of the teacher's table and how faithfully R copies D.

* :func:`per_rule` — decision accuracy per ``teacher.rule_id`` of the bank record behind each SFT example, with
  what the wrong answers said. A class-level recall hides which check fails: DC is the verdict of five rules
  (light, obstacle, yield, headway, over the limit), and a model that never reads the lead's time gap loses
  ``headway`` only.
* :func:`number_copy_rate` — the share of the numbers an answer's R cites (before ``Rule:``) that occur in its
  prompt. The teacher's R cites D's numbers only (``builders.memory.quality``: ``r_cites_absent`` 0), so a
  model that reads D copies them; one that stalled in training writes plausible numbers of its own (a
  from-scratch CPU run that failed copied 23 % of them, where a good one copies most).
* :func:`first_wrong_check` — for the wrong decisions of a checklist R, the first check whose verdict departs
  from the teacher's (``Lead: safe`` answered ``too close``): the step of the table the model misreads.
"""

from __future__ import annotations

import re
from collections import Counter
from pathlib import Path

from workbench.agent.checklist import THRESHOLD_PHRASE_RE, check_verdicts
from workbench.agent.memory import load_experiences
from workbench.train.sft_data import answer

NUMBER_RE = re.compile(r"\d+(?:\.\d+)?")


def reasoning_head(answer: str) -> str:
    """R up to the quoted rule, without the stepwise checklist's thresholds (``under 2 s``): the part that
    restates the scene (the rule's thresholds are not D's numbers)."""
    body = answer.split("## Decision")[0]
    return THRESHOLD_PHRASE_RE.sub(" ", body.split(" Rule: ")[0])


def number_copy_rate(prompts: list[str], answers: list[str | None]) -> dict:
    """``{"rate": share of R's numbers found in the prompt, "numbers": how many R cited, "answers": n}``."""
    found = cited = 0
    for prompt, text in zip(prompts, answers, strict=True):
        have = set(NUMBER_RE.findall(prompt))
        nums = NUMBER_RE.findall(reasoning_head(text or ""))
        cited += len(nums)
        found += sum(x in have for x in nums)
    return {"rate": found / cited if cited else None, "numbers": cited, "answers": len(answers)}


def per_rule(ids: list[str], targets: list[str], predictions: list[str | None],
             rule_of: dict[str, str]) -> dict[str, dict]:
    """``{rule_id: {"n", "accuracy", "wrong": {predicted or "INVALID": count}}}``, most frequent rule first;
    examples whose id the bank does not hold count under ``"unknown"``."""
    n, hits, wrong = Counter(), Counter(), {}
    for i, t, p in zip(ids, targets, predictions, strict=True):
        rule = rule_of.get(i, "unknown")
        n[rule] += 1
        if p == t:
            hits[rule] += 1
        else:
            wrong.setdefault(rule, Counter())[p or "INVALID"] += 1
    return {r: {"n": c, "accuracy": hits[r] / c, "wrong": dict(wrong.get(r, Counter()).most_common())}
            for r, c in n.most_common()}


def first_wrong_check(target_answers: list[str], answers: list[str | None], targets: list[str],
                      predictions: list[str | None], top: int = 10) -> dict | None:
    """``{"wrong": n, "by_check": {label: count}, "top": [{"check", "teacher", "model", "count"}]}`` over the wrong
    decisions whose teacher R is a checklist; ``None`` when none is. ``model`` is the model's verdict at that check,
    ``"(other check: Label)"`` when it ran another check there, ``"(missing)"`` when its R ended before it; a wrong
    decision after the same verdicts counts under ``"(same verdicts)"``."""
    by_check, pairs, wrong = Counter(), Counter(), 0
    for want_text, got_text, t, p in zip(target_answers, answers, targets, predictions, strict=True):
        if p == t:
            continue
        want = check_verdicts(want_text)
        if not want:
            continue
        wrong += 1
        got = check_verdicts(got_text or "")
        for k, (label, verdict) in enumerate(want):
            g = got[k] if k < len(got) else None
            if g != (label, verdict):
                model = "(missing)" if g is None else g[1] if g[0] == label else f"(other check: {g[0]})"
                by_check[label] += 1
                pairs[(label, verdict, model)] += 1
                break
        else:
            by_check["(same verdicts)"] += 1
    if not wrong:
        return None
    return {"wrong": wrong, "by_check": dict(by_check.most_common()),
            "top": [{"check": c, "teacher": v, "model": m, "count": n} for (c, v, m), n in pairs.most_common(top)]}


def rules_from_bank(bank_dir: Path) -> dict[str, str]:
    """SFT id -> the teacher's rule id, from ``bank.jsonl`` (empty when the bank has no rule ids)."""
    return {e.id: e.teacher["rule_id"] for e in load_experiences(bank_dir) if e.teacher.get("rule_id")}


def diagnostics(rows: list[dict], prompts: list[str], answers: list[str | None], targets: list[str],
                predictions: list[str | None], bank_dir: Path | None) -> dict:
    """``{"number_copy": ..., "first_wrong_check": ..., "per_rule": ...}`` (``first_wrong_check`` only for a
    checklist R, ``per_rule`` only with a bank that names its rules)."""
    out: dict = {"number_copy": number_copy_rate(prompts, answers)}
    checks = first_wrong_check([answer(r) for r in rows], answers, targets, predictions)
    if checks:
        out["first_wrong_check"] = checks
    if bank_dir is not None and (bank_dir / "bank.jsonl").exists():
        rule_of = rules_from_bank(bank_dir)
        if rule_of:
            out["per_rule"] = per_rule([r["id"] for r in rows], targets, predictions, rule_of)
    return out


def report_lines(diag: dict) -> list[str]:
    """The report.md section of :func:`diagnostics`' output."""
    lines = ["", "## Diagnostics", ""]
    copy = diag.get("number_copy")
    if copy and copy["rate"] is not None:
        lines.append(f"Numbers R cites that are in the prompt: {copy['rate']:.3f} of {copy['numbers']} (the teacher's "
                     "R: 1.0; far below it the model writes numbers of its own instead of reading D).")
    elif copy:
        lines.append("The answers' R cite no numbers.")
    rules = diag.get("per_rule") or {}
    if rules:
        lines += ["", "| teacher rule | n | accuracy | wrong answers |", "|---|---|---|---|"]
        for r, v in rules.items():
            wrong = ", ".join(f"{k} {c}" for k, c in v["wrong"].items())
            lines.append(f"| {r} | {v['n']} | {v['accuracy']:.3f} | {wrong} |")
    checks = diag.get("first_wrong_check")
    if checks:
        lines += ["", f"First check whose verdict departs from the teacher's, over {checks['wrong']} wrong decisions: "
                  + ", ".join(f"{k} {c}" for k, c in checks["by_check"].items()) + ".", "",
                  "| check | teacher's verdict | model's verdict | wrong decisions |", "|---|---|---|---|"]
        lines += [f"| {x['check']} | {x['teacher']} | {x['model']} | {x['count']} |" for x in checks["top"]]
    return lines
