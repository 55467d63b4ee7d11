"""The fast system in the loop: the bundle's LLM, in-process or behind an OpenAI-compatible endpoint, asked with
exactly the few-shot prompt of its SFT data, answering ``## Reasoning … ## Decision X``.

The prompt is the SFT row of ``agent.prompts.sft_example`` (system prompt, retrieved experiences, current D + ego
state) minus its answer turn (``agent.prompts.prompt_messages``), rendered in-process with the tokenizer's chat
template by ``agent.prompts.render_prompt`` — the text the model was trained on and the one
``workbench eval llm`` scores. An endpoint gets the same messages and applies its own template.

Any failure becomes the **fallback** action (``DC``: slow down, the safe choice in every scene of the rule
table but a stop) with its reason counted: an error or no reply (``error``), an answer the shared parser rejects
— unparseable, out of vocabulary, ambiguous (``unparseable``) — or a reply later than ``deadline_s``
(``deadline``; in-process generation is also cut at that time by ``generate(max_time=...)``). Episodes
driven in lockstep ask in batches; the deadline stays per decision (``FastSystem.decide_many``).
"""

from __future__ import annotations

import copy
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from workbench.agent.memory import Experience
from workbench.agent.prompts import DEFAULT_LAYOUT, parse_answer, render_prompt, sft_example
from workbench.agent.prompts import prompt_messages as without_answer
from workbench.agent.teacher_llm import LLMTeacher, LLMTeacherConfig

FALLBACK_ACTION = "DC"


class ChatClient(Protocol):
    name: str

    def complete(self, messages: list[dict]) -> tuple[str | None, str | None]: ...


def prompt_messages(query: Experience, exemplars: list[Experience], layout: str = DEFAULT_LAYOUT) -> list[dict]:
    """The SFT example's messages without the answer, in the layout the bundle's LLM was trained on."""
    return without_answer(sft_example(query, exemplars, layout=layout))


class InProcessLLM:
    """transformers ``generate`` (greedy, the export's generation config) with the chat template."""

    name = "inprocess"

    def __init__(self, model_dir: str | Path, max_new_tokens: int = 320, max_time_s: float | None = None,
                 threads: int = 0):
        import torch
        from transformers import AutoModelForCausalLM, AutoTokenizer, GenerationConfig

        if threads:
            torch.set_num_threads(threads)
        self.tok = AutoTokenizer.from_pretrained(model_dir, local_files_only=True)
        # float32 whatever the stored precision: CPU kernels are float32 (a half-precision bundle is upcast)
        self.model = AutoModelForCausalLM.from_pretrained(model_dir, local_files_only=True,
                                                          dtype=torch.float32).eval()
        self.gen = GenerationConfig.from_pretrained(model_dir)
        self.gen.max_new_tokens = max_new_tokens
        self.gen.max_time = max_time_s  # generation stops at the deadline (the answer is then late or cut)
        self.last_tokens = 0

    def complete(self, messages: list[dict]) -> tuple[str | None, str | None]:
        return self.complete_many([messages])[0]

    def complete_many(self, batch: list[list[dict]], max_time_s: float | None = None,
                      ) -> list[tuple[str | None, str | None]]:
        """Answers of every conversation in one batched ``generate`` (left-padded; greedy, so each answer is the
        one it gets alone), cut at ``max_time_s`` (default: the one-answer deadline)."""
        import torch

        self.tok.padding_side = "left"
        if self.tok.pad_token is None:
            self.tok.pad_token = self.tok.eos_token
        enc = self.tok([render_prompt(self.tok, m) for m in batch], return_tensors="pt", padding=True,
                       add_special_tokens=False)
        self.gen.pad_token_id = self.tok.pad_token_id
        gen = self.gen
        if max_time_s is not None:
            gen = copy.copy(self.gen)
            gen.max_time = max_time_s
        with torch.inference_mode():
            ids = self.model.generate(**enc, generation_config=gen)
        out, eos = [], self.tok.eos_token_id
        for row in ids[:, enc["input_ids"].shape[1]:].tolist():
            n = row.index(eos) + 1 if eos in row else len(row)
            out.append((self.tok.decode(row[:n], skip_special_tokens=True), None))
        self.last_tokens = n
        return out


class EndpointLLM:
    """Any OpenAI-compatible chat-completions server (vLLM, ...), through the agent layer's HTTP client
    (``LLMTeacher``: no retries here — a late answer is a missed deadline, not something to wait for)."""

    name = "endpoint"

    def __init__(self, base_url: str, model: str, timeout_s: float, max_tokens: int = 320, api_key_env: str = ""):
        self.client = LLMTeacher(LLMTeacherConfig(base_url=base_url, model=model, timeout_s=timeout_s, max_retries=0,
                                                  max_tokens=max_tokens, api_key_env=api_key_env))

    def complete(self, messages: list[dict]) -> tuple[str | None, str | None]:
        return self.client.complete(messages)

    def complete_many(self, batch: list[list[dict]], max_time_s: float | None = None,
                      ) -> list[tuple[str | None, str | None]]:
        """Concurrent requests (a serving engine batches them itself), each under the one-answer timeout."""
        with ThreadPoolExecutor(max_workers=min(16, len(batch))) as pool:
            return list(pool.map(self.complete, batch))


@dataclass
class FastAnswer:
    decision: str
    reasoning: str
    raw: str | None
    fallback: str | None  # None | "error" | "unparseable" | "deadline"
    detail: str | None
    latency_s: float


class FastSystem:
    def __init__(self, client: ChatClient, deadline_s: float, fallback_action: str = FALLBACK_ACTION,
                 layout: str = DEFAULT_LAYOUT):
        self.client = client
        self.layout = layout
        self.deadline_s = deadline_s
        self.fallback_action = fallback_action

    def decide(self, query: Experience, exemplars: list[Experience]) -> FastAnswer:
        """Never raises for a bad model or endpoint: every failure is a counted fallback (module docstring)."""
        messages = prompt_messages(query, exemplars, self.layout)
        t0 = time.perf_counter()
        try:
            raw, err = self.client.complete(messages)
        except Exception as e:  # a broken model or client must not end the episode
            raw, err = None, f"{type(e).__name__}: {e}"
        return self._judge(raw, err, time.perf_counter() - t0)

    def decide_many(self, queries: list[Experience], exemplars: list[list[Experience]]) -> list[FastAnswer]:
        """:meth:`decide` for many queries with one batched call of the client (its ``complete_many``, else one
        call each). The deadline stays per decision: a batch of n answers may take n deadlines, and each answer
        is judged on its share of the batch's time (batching is an evaluation device; one car asks once)."""
        many = getattr(self.client, "complete_many", None)
        if many is None or len(queries) == 1:
            return [self.decide(q, ex) for q, ex in zip(queries, exemplars, strict=True)]
        batch = [prompt_messages(q, ex, self.layout) for q, ex in zip(queries, exemplars, strict=True)]
        t0 = time.perf_counter()
        try:
            replies = many(batch, max_time_s=self.deadline_s * len(batch))
        except Exception as e:  # a broken model or client must not end the episodes
            replies = [(None, f"{type(e).__name__}: {e}")] * len(batch)
        share_s = (time.perf_counter() - t0) / len(batch)
        return [self._judge(raw, err, share_s) for raw, err in replies]

    def _judge(self, raw: str | None, err: str | None, dt: float) -> FastAnswer:
        if raw is None:  # a socket timeout at the deadline is a missed deadline, anything else an error
            return self._fallback("deadline" if dt >= self.deadline_s else "error", err or "no reply", None, dt)
        if dt > self.deadline_s:
            return self._fallback("deadline", f"answered after {dt:.2f} s (deadline {self.deadline_s:g} s)", raw, dt)
        parsed = parse_answer(raw)
        if not parsed.ok:
            return self._fallback("unparseable", parsed.error, raw, dt)
        return FastAnswer(parsed.decision, parsed.reasoning, raw, None, None, dt)

    def _fallback(self, kind: str, detail: str | None, raw: str | None, dt: float) -> FastAnswer:
        return FastAnswer(self.fallback_action, f"Fallback ({kind}: {detail}); I slow down, the safe action.",
                          raw, kind, detail, dt)
