"""The fast system's deadline in a batch: per decision, judged on each answer's share of the batch's time."""

import time

from workbench.agent.memory import Experience
from workbench.runner.fast import FastSystem

ANSWER = "## Reasoning\nThe lane ahead is free.\n## Decision\nAC"


class _BatchClient:
    """Answers every conversation after ``per_answer_s`` each, all in one call, and records the time it got."""

    name = "batch"

    def __init__(self, per_answer_s: float):
        self.per_answer_s = per_answer_s
        self.max_time_s: list[float | None] = []

    def complete(self, messages):
        time.sleep(self.per_answer_s)
        return ANSWER, None

    def complete_many(self, batch, max_time_s=None):
        self.max_time_s.append(max_time_s)
        time.sleep(self.per_answer_s * len(batch))
        return [(ANSWER, None)] * len(batch)


def _queries(n: int) -> tuple[list[Experience], list[list[Experience]]]:
    qs = [Experience(id=f"q{i}", source_ref=None, description="Ego lane: free.", ego_text="Your speed is 20 m/s.",
                     reasoning="", decision=None) for i in range(n)]
    return qs, [[] for _ in qs]


def test_a_batch_within_the_per_decision_deadline_keeps_every_answer():
    client = _BatchClient(per_answer_s=0.05)
    fast = FastSystem(client, deadline_s=0.15)
    answers = fast.decide_many(*_queries(4))  # 0.2 s in all: over one deadline, within four
    assert [a.decision for a in answers] == ["AC"] * 4
    assert [a.fallback for a in answers] == [None] * 4
    assert client.max_time_s == [0.15 * 4]
    assert all(0.04 < a.latency_s < 0.15 for a in answers)


def test_a_batch_slower_than_its_deadlines_falls_back_on_every_answer():
    fast = FastSystem(_BatchClient(per_answer_s=0.2), deadline_s=0.1)
    answers = fast.decide_many(*_queries(3))
    assert [a.fallback for a in answers] == ["deadline"] * 3
    assert [a.decision for a in answers] == ["DC"] * 3
