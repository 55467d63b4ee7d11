"""LLM-endpoint teacher: asks any OpenAI-compatible chat-completions server for ``## Reasoning … ## Decision X``.

Works with GPT-4o, vLLM (``vllm serve``), Ollama (``/v1``), ``transformers serve`` and anything else that speaks
``POST {base_url}/chat/completions``. HTTP goes through :mod:`workbench.agent.llm_client` (httpx, a total deadline per attempt).

Behaviour:

* **Prompt**: a system prompt with the traffic rules (``vocabulary.TRAFFIC_RULES``) and the allowed actions, then one user turn
  with D and the ego text laid out as in the fast system's prompt (:func:`user_text`). ``temperature`` defaults to 0 so reruns are reproducible.
* **Retries**: timeouts, connection errors, HTTP 429 and 5xx are retried up to ``max_retries`` times with
  exponential backoff (``backoff_s * 2**attempt``, capped at ``backoff_max_s``; a ``Retry-After`` header is
  honoured within the cap). Other 4xx (bad request, auth) are not retried.
* **Cache**: every HTTP-successful reply is stored under ``cache_dir`` keyed by the sha256 of
  (model, messages, temperature, max_tokens), written atomically; a rerun with the same inputs makes no
  requests. The raw text is cached, not the parse, so a better parser re-reads old replies for free.
  Transport failures are not cached (a rerun tries again).
* **Parsing** (``workbench.agent.prompts.parse_answer``, the runner's parser too): tolerant of markdown variations (``## Decision``, ``**Decision:**``,
  ``Decision: <AC>.``, case, trailing punctuation, ``<think>`` blocks, code fences) but strict about the
  label: an unknown, disallowed or ambiguous action (``DC or STOP``, two different decisions, a negation)
  gives ``failed=True`` with the raw text kept and ``decision=None`` — never a guessed label.
* **Expert labels** (``on_disagreement``): the LLM is first asked without the label. When it agrees, its
  reasoning is used. When it disagrees, the expert label always wins (the teacher contract); the policy only
  decides the reasoning: ``"explain"`` (default) asks once more, in the same conversation, for a reasoning
  that leads to the expert action and uses it if the reply's decision equals the expert's (else the result
  fails); ``"keep"`` keeps the LLM's own reasoning (it may argue for the other action); ``"fail"`` marks the
  result failed. In every case ``meta["llm_decision"]`` and ``meta["disagrees"]`` record the disagreement.
* **Secrets**: the API key is read from the environment variable named by ``api_key_env`` and is never
  written to configs, logs, cache files or error texts (it is redacted from anything a server echoes).
* **Concurrency**: at most ``concurrency`` requests are in flight per teacher (a thread pool of that size;
  a build with ``workers=W`` processes has at most ``W * concurrency``). The cache is safe to share between
  processes (atomic renames).
"""

from __future__ import annotations

import logging
import os
import re
import threading
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

from tqdm import tqdm

from workbench.agent.llm_client import ChatEndpoint, Reply, safe_url
from workbench.agent.memory import Experience
from workbench.agent.prompts import parse_answer, rules_text, user_prompt
from workbench.agent.teachers import TeachRequest, TeachResult
from workbench.agent.vocabulary import ACTION_WORDS, META_ACTIONS
from workbench.config import from_dict
from workbench.errors import ConfigError, WorkbenchError

logger = logging.getLogger(__name__)

OnDisagreement = Literal["explain", "keep", "fail"]
ON_DISAGREEMENT = get_args(OnDisagreement)


@dataclass
class LLMTeacherConfig:
    """Settings of :class:`LLMTeacher`. Times in seconds. The API key itself never appears here."""

    base_url: str = "http://127.0.0.1:8000/v1"  # the server's OpenAI-compatible root (…/v1)
    model: str = "gpt-4o"
    api_key_env: str = ""  # NAME of the env var holding the key ("" = send no Authorization header)
    temperature: float = 0.0
    max_tokens: int = 512
    timeout_s: float = 60.0  # total wall-clock time of one attempt (connect, send, every read)
    max_retries: int = 4  # extra attempts after the first, on timeouts / connection errors / 429 / 5xx
    backoff_s: float = 1.0  # first retry delay; doubles each retry
    backoff_max_s: float = 30.0  # cap of one retry delay (also caps Retry-After)
    concurrency: int = 4  # requests in flight at most
    cache_dir: str | None = None  # None = no cache
    actions: list[str] = field(default_factory=lambda: list(META_ACTIONS))  # allowed decisions
    on_disagreement: OnDisagreement = "explain"  # see the module docstring
    system_prompt: str | None = None  # None = :func:`default_system_prompt` for ``actions``

    def validate(self) -> None:
        if not re.match(r"^https?://", self.base_url):
            raise ConfigError(f"teacher.base_url {self.base_url!r} must start with http:// or https://")
        bad = [a for a in self.actions if a not in META_ACTIONS]
        if bad or not self.actions:
            raise ConfigError(f"teacher.actions {self.actions!r} must be a non-empty subset of {META_ACTIONS}")
        for name in ("timeout_s", "max_tokens", "concurrency"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"teacher.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("max_retries", "backoff_s", "backoff_max_s", "temperature"):
            if getattr(self, name) < 0:
                raise ConfigError(f"teacher.{name} must be >= 0, got {getattr(self, name)!r}")
        if self.api_key_env and not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", self.api_key_env):
            # Guards against pasting the key itself into the config.
            raise ConfigError("teacher.api_key_env must be the NAME of an environment variable, not a key")


@dataclass
class LLMTeachResult(TeachResult):
    """A :class:`TeachResult` plus what the endpoint did: ``meta`` holds ``model``, ``cached``, ``attempts``
    (HTTP attempts made, 0 when cached), ``latency_s``, ``llm_decision``, ``expert_decision``, ``disagrees``,
    ``policy`` (the ``on_disagreement`` applied, ``None`` without disagreement), ``asked`` (an HTTP request
    was needed) and ``unreachable`` (the endpoint refused the connection)."""

    meta: dict[str, Any] = field(default_factory=dict)


def default_system_prompt(actions: list[str] | tuple[str, ...] = META_ACTIONS) -> str:
    """The teacher's system prompt: role, allowed actions, the traffic rules and the answer format."""
    acts = "\n".join(f" - {a}: {ACTION_WORDS[a]}." for a in actions)
    rules = rules_text()
    return (
        "You are a careful driving expert. You receive a description of the current driving scene from the "
        "onboard camera and the ego vehicle's state. Reason about the scene, then choose one action.\n"
        "Put all of your reasoning in the `## Reasoning` section; in the `## Decision` section write only the "
        f"name of one action, e.g. `{actions[0]}`.\n\n"
        f"## Available Actions\n{acts}\n\n"
        f"You must obey these traffic rules:\n{rules}\n\n"
        "Your answer must follow this format exactly:\n\n"
        "## Reasoning\n<your reasoning about the scene>\n## Decision\n<one action name, nothing else>\n"
    )


def user_text(req: TeachRequest) -> str:
    """The user turn sent for one request: the fast system's own user turn without exemplars
    (``agent.prompts.user_prompt``), so the teacher reads D and the ego state exactly as the student will."""
    query = Experience(id=req.id, source_ref=None, description=req.description, ego_text=req.ego_text,
                       reasoning="", decision=None)
    return user_prompt(query, [])


class LLMTeacher:
    """Teacher backed by an OpenAI-compatible chat-completions endpoint (see the module docstring).

    ``stats`` (cumulative over ``teach`` calls): ``requests`` (HTTP attempts), ``retries``, ``cache_hits``,
    ``failed``, ``disagreements``, ``http_errors`` ({status: count}), ``latency_s_total``, ``latency_s_max``.
    """

    name = "llm"

    def __init__(self, cfg: LLMTeacherConfig | dict | None = None):
        if cfg is None:
            cfg = LLMTeacherConfig()
        elif isinstance(cfg, dict):
            cfg = from_dict(LLMTeacherConfig, cfg, "teacher")
        cfg.validate()
        self.cfg = cfg
        key: str | None = None
        if cfg.api_key_env:
            key = os.environ.get(cfg.api_key_env)
            if not key:
                raise ConfigError(f"teacher.api_key_env: environment variable {cfg.api_key_env} is not set")
        self.system_prompt = cfg.system_prompt if cfg.system_prompt is not None else default_system_prompt(cfg.actions)
        self._lock = threading.Lock()
        self.stats: dict[str, Any] = {"requests": 0, "retries": 0, "cache_hits": 0, "failed": 0, "disagreements": 0,
                                      "http_errors": {}, "latency_s_total": 0.0, "latency_s_max": 0.0}
        self.endpoint = ChatEndpoint(cfg, key, self.stats, self._lock)  # HTTP, retries, cache, redaction

    # -- public ----------------------------------------------------------------------------------------
    def teach(self, batch: list[TeachRequest]) -> list[TeachResult]:
        """One result per request, in order. Raises WorkbenchError only if the endpoint is unreachable for
        every request that needed it."""
        results: list[LLMTeachResult | None] = [None] * len(batch)
        before = dict(self.stats)
        t0 = time.monotonic()
        with ThreadPoolExecutor(max_workers=self.cfg.concurrency, thread_name_prefix="llm-teacher") as pool, \
                tqdm(total=len(batch), desc="llm teacher", unit="req", disable=None, leave=False) as bar:
            futures = {pool.submit(self._teach_one, r): i for i, r in enumerate(batch)}
            for fut in as_completed(futures):
                results[futures[fut]] = fut.result()
                bar.update(1)
        out = [r for r in results if r is not None]
        asked = [r for r in out if r.meta.get("asked")]
        if asked and all(r.meta.get("unreachable") for r in asked):
            raise WorkbenchError(f"LLM endpoint {safe_url(self.endpoint.url)} is unreachable: {asked[-1].error}")
        n_req = self.stats["requests"] - before["requests"]
        logger.info("llm teacher %s model=%s: %d results, %d HTTP requests (%d retries), %d cache hits, %d failed, "
                    "%d disagreements with the expert, %.1f s wall, max latency %.2f s",
                    safe_url(self.endpoint.url), self.cfg.model, len(out), n_req, self.stats["retries"] - before["retries"],
                    self.stats["cache_hits"] - before["cache_hits"], sum(r.failed for r in out),
                    sum(bool(r.meta.get("disagrees")) for r in out), time.monotonic() - t0, self.stats["latency_s_max"])
        return list(out)

    def complete(self, messages: list[dict]) -> tuple[str | None, str | None]:
        """``(reply text, None)`` or ``(None, error)`` for one chat completion (cache, retries and redaction as
        above); the closed-loop runner's endpoint client."""
        reply = self.endpoint.ask(messages)
        return reply.content, reply.error

    # -- one request -----------------------------------------------------------------------------------
    def _teach_one(self, req: TeachRequest) -> LLMTeachResult:
        expert = req.expert_decision
        meta: dict[str, Any] = {"model": self.cfg.model, "expert_decision": expert, "policy": None,
                                "llm_decision": None, "disagrees": False, "asked": False}
        if expert is not None and expert not in META_ACTIONS:
            return self._fail(req, "", f"expert decision {expert!r} is not one of {META_ACTIONS}", meta)
        messages = [{"role": "system", "content": self.system_prompt}, {"role": "user", "content": user_text(req)}]
        reply = self.endpoint.ask(messages)
        self._note(meta, reply)
        if reply.content is None:
            return self._fail(req, "", reply.error or "no reply", meta)
        parsed = parse_answer(reply.content, self.cfg.actions)
        if parsed.decision is None:
            return self._fail(req, reply.content, f"unparsable answer: {parsed.error}", meta, parsed.reasoning)
        meta["llm_decision"] = parsed.decision
        if expert is None or parsed.decision == expert:
            return LLMTeachResult(parsed.reasoning, parsed.decision, raw=reply.content, meta=meta)
        # The LLM disagrees with the expert: the expert label wins; the policy decides the reasoning.
        meta["disagrees"] = True
        meta["policy"] = self.cfg.on_disagreement
        with self._lock:
            self.stats["disagreements"] += 1
        if self.cfg.on_disagreement == "keep":
            return LLMTeachResult(parsed.reasoning, expert, raw=reply.content, meta=meta)
        if self.cfg.on_disagreement == "fail":
            return self._fail(req, reply.content, f"LLM decided {parsed.decision}, the expert {expert}", meta,
                              parsed.reasoning)
        follow = messages + [
            {"role": "assistant", "content": reply.content},
            {"role": "user", "content": f"The expert driver's decision in this scene was {expert} "
                                        f"({ACTION_WORDS[expert]}). Write the reasoning that leads to {expert}, "
                                        f"in the same format, ending with:\n## Decision\n{expert}"},
        ]
        reply2 = self.endpoint.ask(follow)
        self._note(meta, reply2)
        raw = reply.content + "\n\n---\n\n" + (reply2.content or "")
        if reply2.content is None:
            return self._fail(req, raw, f"explaining the expert decision failed: {reply2.error}", meta)
        p2 = parse_answer(reply2.content, self.cfg.actions)
        if p2.decision != expert:
            why = p2.error or f"it answered {p2.decision}"
            return self._fail(req, raw, f"LLM decided {parsed.decision}, the expert {expert}, and it could not "
                                        f"explain {expert} ({why})", meta, p2.reasoning)
        return LLMTeachResult(p2.reasoning, expert, raw=raw, meta=meta)

    def _note(self, meta: dict, reply: Reply) -> None:
        meta["asked"] = meta["asked"] or not reply.cached
        meta["cached"] = meta.get("cached", True) and reply.cached
        meta["attempts"] = meta.get("attempts", 0) + reply.attempts
        meta["latency_s"] = round(meta.get("latency_s", 0.0) + reply.latency_s, 4)
        meta["unreachable"] = not reply.reached

    def _fail(self, req: TeachRequest, raw: str, error: str, meta: dict, reasoning: str = "") -> LLMTeachResult:
        with self._lock:
            self.stats["failed"] += 1
        logger.debug("llm teacher: request %s failed: %s", req.id, error)
        return LLMTeachResult(reasoning, None, failed=True, raw=raw, error=error, meta=meta)
