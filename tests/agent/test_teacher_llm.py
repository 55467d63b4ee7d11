"""LLMTeacher against a real HTTP server on 127.0.0.1 started by the test (scripted good / bad / slow replies)."""

from __future__ import annotations

import json
import logging
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from workbench.agent.llm_client import cache_key
from workbench.agent.teacher_llm import (
    LLMTeacher,
    LLMTeacherConfig,
    user_text,
)
from workbench.agent.teachers import TeachRequest, get_teacher
from workbench.errors import ConfigError, WorkbenchError

KEY_ENV = "WB_TEST_LLM_KEY"
SECRET = "sk-test-SECRET-0123456789"
SLOW_S = 0.8  # the server's delay on a "slow" first attempt; the client times out well before
TIMEOUT_S = 0.3


def _answer(reasoning: str, action: str) -> str:
    return f"## Reasoning\n{reasoning}\n## Decision\n{action}"


class _Server(ThreadingHTTPServer):
    daemon_threads = True

    def __init__(self):
        super().__init__(("127.0.0.1", 0), _Handler)
        self.lock = threading.Lock()
        self.requests = 0  # POSTs received
        self.per_tag: dict[str, int] = {}
        self.in_flight = 0
        self.max_in_flight = 0
        self.auth: list[str] = []
        self.bodies: list[dict] = []

    def handle_error(self, request, client_address):  # the client hung up on a slow reply: expected
        pass


class _Handler(BaseHTTPRequestHandler):
    server: _Server

    def log_message(self, *args):  # keep pytest output clean
        pass

    def _send(self, code: int, payload: dict | str, headers: dict | None = None) -> None:
        body = (payload if isinstance(payload, str) else json.dumps(payload)).encode()
        self.send_response(code)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        self._done()  # before the reply leaves: the client may send its next request as soon as it has it
        self.end_headers()
        self.wfile.write(body)

    def _done(self) -> None:
        if not getattr(self, "_counted_out", False):
            self._counted_out = True
            with self.server.lock:
                self.server.in_flight -= 1

    def _reply(self, text: str) -> None:
        self._send(200, {"id": "x", "object": "chat.completion", "model": "m",
                         "choices": [{"index": 0, "finish_reason": "stop",
                                      "message": {"role": "assistant", "content": text}}]})

    def do_POST(self):  # noqa: N802 (http.server API)
        srv = self.server
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        first, last = body["messages"][1]["content"], body["messages"][-1]["content"]
        tag = first.split("[", 1)[1].split("]", 1)[0] if "[" in first else "good"
        follow_up = "expert driver's decision" in last
        with srv.lock:
            srv.requests += 1
            n = srv.per_tag[tag] = srv.per_tag.get(tag, 0) + 1
            srv.in_flight += 1
            srv.max_in_flight = max(srv.max_in_flight, srv.in_flight)
            srv.auth.append(self.headers.get("Authorization", ""))
            srv.bodies.append(body)
        try:
            if self.path != "/v1/chat/completions":
                return self._send(404, {"error": "not found"})
            if tag == "good":
                return self._reply(_answer("The road ahead is clear and the speed is low.", "AC"))
            if tag == "malformed":
                return self._reply("I think we should probably slow down a bit, maybe stop.")
            if tag == "ambiguous":
                return self._reply(_answer("A car is ahead.", "DC or STOP"))
            if tag == "slow":
                if n == 1:
                    time.sleep(SLOW_S)
                return self._reply(_answer("A pedestrian is crossing 10 m ahead.", "STOP"))
            if tag == "500":
                if n == 1:
                    return self._send(500, {"error": "overloaded"})
                return self._reply(_answer("A car is 20 m ahead in my lane.", "DC"))
            if tag == "429":
                if n == 1:
                    return self._send(429, {"error": "rate limited"}, {"Retry-After": "0"})
                return self._reply(_answer("Nothing changes ahead.", "IDLE"))
            if tag == "always500":
                return self._send(503, {"error": "down"})
            if tag == "echo401":  # a server that echoes the credentials it got
                return self._send(401, {"error": f"bad key {self.headers.get('Authorization')}"})
            if tag == "echo200":  # a 200 reply that echoes the credentials in its (malformed) text
                return self._reply(f"Your key is {self.headers.get('Authorization')}, maybe DC.")
            if tag == "busy":
                time.sleep(0.1)
                return self._reply(_answer("Clear road.", "AC"))
            if tag == "disagree":
                if follow_up:
                    return self._reply(_answer("Given the slow lead car, slowing down keeps the gap.", "DC"))
                return self._reply(_answer("The road looks clear.", "AC"))
            if tag == "stubborn":
                return self._reply(_answer("The road looks clear.", "AC"))
            if tag == "markdown":
                return self._reply("<think>hmm</think>\n**Reasoning:** Red light ahead.\n\n**Decision:** `<STOP>`.")
            return self._send(400, {"error": f"unknown tag {tag}"})
        finally:
            self._done()


@pytest.fixture
def server():
    srv = _Server()
    t = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    t.start()
    yield srv
    srv.shutdown()
    srv.server_close()


@pytest.fixture
def key_env(monkeypatch):
    monkeypatch.setenv(KEY_ENV, SECRET)


def _cfg(server, **kw) -> LLMTeacherConfig:
    base = dict(base_url=f"http://127.0.0.1:{server.server_address[1]}/v1", model="test-model",
                api_key_env=KEY_ENV, timeout_s=TIMEOUT_S, max_retries=2, backoff_s=0.01, backoff_max_s=0.05,
                concurrency=4)
    base.update(kw)
    return LLMTeacherConfig(**base)


def _req(tag: str, i: int = 0, expert: str | None = None) -> TeachRequest:
    return TeachRequest(id=f"{tag}-{i}", description=f"## Scene Description\n[{tag}] scene {i}.",
                        ego_text="Your current speed is 3.0 m/s.", expert_decision=expert)


def test_scripted_replies(server, key_env, caplog):
    caplog.set_level(logging.DEBUG)
    teacher = LLMTeacher(_cfg(server))
    tags = ["good", "malformed", "ambiguous", "slow", "500", "429", "markdown"]
    t0 = time.monotonic()
    res = teacher.teach([_req(t) for t in tags])
    elapsed = time.monotonic() - t0
    by = dict(zip(tags, res))

    assert (by["good"].decision, by["good"].failed) == ("AC", False)
    assert by["good"].reasoning == "The road ahead is clear and the speed is low."
    assert by["good"].meta["attempts"] == 1 and by["good"].meta["cached"] is False
    for bad in ("malformed", "ambiguous"):  # failed, raw kept, never a label
        assert by[bad].failed and by[bad].decision is None and by[bad].raw and by[bad].error
    assert by["malformed"].raw == "I think we should probably slow down a bit, maybe stop."
    assert "ambiguous" in by["ambiguous"].error
    # slow: first attempt times out (client gives up after TIMEOUT_S, not SLOW_S), the retry is answered
    assert (by["slow"].decision, by["slow"].meta["attempts"]) == ("STOP", 2)
    assert (by["500"].decision, by["500"].meta["attempts"]) == ("DC", 2)
    assert (by["429"].decision, by["429"].meta["attempts"]) == ("IDLE", 2)
    assert by["markdown"].decision == "STOP" and by["markdown"].reasoning == "Red light ahead."
    assert server.per_tag == {"good": 1, "malformed": 1, "ambiguous": 1, "slow": 2, "500": 2, "429": 2,
                              "markdown": 1}
    assert teacher.stats["retries"] == 3 and teacher.stats["http_errors"] == {500: 1, 429: 1}
    assert elapsed < SLOW_S + 0.5
    # the key was sent to the server but never logged
    assert server.auth and all(a == f"Bearer {SECRET}" for a in server.auth)
    assert "HTTP requests" in caplog.text and SECRET not in caplog.text
    # the request is standard chat-completions with the rules in the system prompt
    body = server.bodies[0]
    assert body["model"] == "test-model" and body["temperature"] == 0.0 and body["messages"][0]["role"] == "system"
    assert "## Decision" in body["messages"][0]["content"] and "Yield to pedestrians" in body["messages"][0]["content"]


def test_retry_limits_and_non_retryable(server, key_env, caplog):
    caplog.set_level(logging.DEBUG)
    teacher = LLMTeacher(_cfg(server, max_retries=2))
    down, echo = teacher.teach([_req("always500"), _req("echo401")])
    assert down.failed and down.meta["attempts"] == 3 and "503" in down.error
    assert server.per_tag["always500"] == 3
    assert echo.failed and echo.meta["attempts"] == 1 and server.per_tag["echo401"] == 1  # 401 is not retried
    assert "401" in echo.error and SECRET not in echo.error and "***" in echo.error
    assert SECRET not in caplog.text


def test_exponential_backoff(server, key_env):
    teacher = LLMTeacher(_cfg(server, max_retries=3, backoff_s=0.05, backoff_max_s=0.15))
    t0 = time.monotonic()
    (res,) = teacher.teach([_req("always500")])
    elapsed = time.monotonic() - t0
    assert res.failed and res.meta["attempts"] == 4 and teacher.stats["retries"] == 3
    assert 0.05 + 0.10 + 0.15 <= elapsed < 1.5  # delays 0.05, 0.10, then capped at 0.15


def test_cache_second_run_makes_no_requests(server, key_env, tmp_path):
    cfg = _cfg(server, cache_dir=str(tmp_path / "cache"))
    reqs = [_req("good", i) for i in range(3)] + [_req("malformed"), _req("500")]
    first = LLMTeacher(cfg).teach(reqs)
    n = server.requests
    assert n == 6  # 3 good + 1 malformed + 500-then-good
    again = LLMTeacher(cfg)
    second = again.teach(reqs)
    assert server.requests == n  # zero new requests
    assert again.stats["cache_hits"] == 5 and again.stats["requests"] == 0
    assert [(r.decision, r.reasoning, r.failed, r.raw) for r in first] == \
           [(r.decision, r.reasoning, r.failed, r.raw) for r in second]
    assert all(r.meta["cached"] for r in second)
    files = sorted((tmp_path / "cache").rglob("*.json"))
    assert len(files) == 5 and not list((tmp_path / "cache").rglob("*.tmp"))
    msgs = [{"role": "system", "content": again.system_prompt}, {"role": "user", "content": user_text(reqs[0])}]
    assert "[good] scene 0." in msgs[1]["content"] and "Your current speed is 3.0 m/s." in msgs[1]["content"]
    assert (tmp_path / "cache" / cache_key("test-model", msgs, 0.0, 512)[:2]).is_dir()
    assert all(SECRET not in f.read_text() for f in files)
    # a different model is a different cache key
    LLMTeacher(_cfg(server, cache_dir=str(tmp_path / "cache"), model="other")).teach([_req("good", 0)])
    assert server.requests == n + 1


def test_concurrency_bound(server, key_env):
    # a generous timeout: on a loaded machine a timed-out attempt's retry would overlap the server's first handler
    res = LLMTeacher(_cfg(server, concurrency=2, timeout_s=10.0)).teach([_req("busy", i) for i in range(8)])
    assert [r.decision for r in res] == ["AC"] * 8
    assert server.max_in_flight == 2


def test_expert_label_wins_and_disagreement_is_recorded(server, key_env):
    agree, explained, stubborn = LLMTeacher(_cfg(server)).teach(
        [_req("good", expert="AC"), _req("disagree", expert="DC"), _req("stubborn", expert="STOP")])
    assert agree.decision == "AC" and not agree.meta["disagrees"]
    # explain (default): asked once more, the reasoning now leads to the expert action
    assert explained.decision == "DC" and not explained.failed
    assert explained.meta["disagrees"] and explained.meta["llm_decision"] == "AC"
    assert explained.reasoning.startswith("Given the slow lead car") and "The road looks clear." in explained.raw
    assert explained.meta["attempts"] == 2
    # the LLM keeps arguing for another action: failed rather than a reasoning that contradicts the label
    assert stubborn.failed and stubborn.decision is None and "could not explain STOP" in stubborn.error
    keep = LLMTeacher(_cfg(server, on_disagreement="keep")).teach([_req("stubborn", 1, expert="STOP")])[0]
    assert keep.decision == "STOP" and keep.meta["llm_decision"] == "AC" and keep.meta["policy"] == "keep"
    fail = LLMTeacher(_cfg(server, on_disagreement="fail")).teach([_req("stubborn", 2, expert="STOP")])[0]
    assert fail.failed and fail.decision is None and fail.meta["disagrees"]


def test_unreachable_endpoint_raises(key_env):
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    teacher = LLMTeacher(LLMTeacherConfig(base_url=f"http://127.0.0.1:{port}/v1", max_retries=1, backoff_s=0.01,
                                          timeout_s=TIMEOUT_S))
    with pytest.raises(WorkbenchError, match="unreachable"):
        teacher.teach([_req("good")])


def test_config_checks(monkeypatch):
    monkeypatch.delenv("WB_TEST_MISSING_KEY", raising=False)
    with pytest.raises(ConfigError, match="WB_TEST_MISSING_KEY"):
        LLMTeacher(LLMTeacherConfig(api_key_env="WB_TEST_MISSING_KEY"))
    with pytest.raises(ConfigError, match="NAME of an environment variable"):
        LLMTeacher(LLMTeacherConfig(api_key_env="sk-abc-123"))
    with pytest.raises(ConfigError, match="unknown key"):
        LLMTeacher({"base_url": "http://127.0.0.1:1/v1", "api_key": "x"})
    with pytest.raises(ConfigError, match="actions"):
        LLMTeacher(LLMTeacherConfig(actions=["AC", "JUMP"]))
    t = get_teacher("llm", {"model": "m", "actions": ["AC", "DC", "IDLE", "STOP"]})
    assert isinstance(t, LLMTeacher) and "LCL" not in t.system_prompt and "STOP" in t.system_prompt


def test_key_echoed_in_a_reply_is_redacted(server, key_env, tmp_path):
    teacher = LLMTeacher(_cfg(server, cache_dir=str(tmp_path / "cache")))
    (res,) = teacher.teach([_req("echo200")])
    assert res.failed and res.decision is None and "***" in res.raw and SECRET not in res.raw
    assert all(SECRET not in f.read_text() for f in (tmp_path / "cache").rglob("*.json"))


def test_build_memory_cli_with_llm_teacher(server, key_env, tmp_path, capsys, caplog):
    """``workbench build memory teacher=llm llm.…`` end to end: wiring, and no key in any file."""
    from workbench.agent.memory import MemoryBank
    from workbench.cli import main
    from workbench.testing.drive_logs import write_synthetic_logs

    caplog.set_level(logging.DEBUG)
    logs = write_synthetic_logs(tmp_path / "logs", 2, 8)
    port = server.server_address[1]
    argv = ["build", "memory", "--source", "native", "--input", str(logs), "--out", str(tmp_path / "bank"),
            "teacher=llm", f"llm.base_url=http://127.0.0.1:{port}/v1", f"llm.api_key_env={KEY_ENV}",
            "llm.model=test-model", "llm.max_retries=0", "llm.on_disagreement=keep",
            f"llm.cache_dir={tmp_path / 'cache'}", "expert_labels=never"]
    assert main(argv) == 0
    bank = MemoryBank.load(tmp_path / "bank")
    assert len(bank) == 16 and {e.origin for e in bank} == {"llm"} and {e.decision for e in bank} == {"AC"}
    assert all(e.teacher["model"] == "test-model" and e.extras["decision_source"] == "teacher" for e in bank)
    assert server.auth and all(a == f"Bearer {SECRET}" for a in server.auth)
    n = server.requests
    assert main(argv + ["overwrite=true"]) == 0 and server.requests == n  # all answers from the cache
    files = [f for f in tmp_path.rglob("*") if f.is_file() and f.suffix in (".json", ".jsonl", ".yaml", ".md")]
    assert files and all(SECRET not in f.read_text() for f in files)
    assert SECRET not in capsys.readouterr().out + caplog.text


def test_a_teacher_that_fails_every_frame_fails_the_build(key_env, tmp_path, capsys):
    """An endpoint answering 503 to everything: the build stops with an error naming the failure share; no
    bank of decision-less records is written."""
    from workbench.cli import main
    from workbench.testing.drive_logs import write_synthetic_logs

    class Down(BaseHTTPRequestHandler):
        def log_message(self, *args):
            pass

        def do_POST(self):  # noqa: N802 (http.server API)
            self.rfile.read(int(self.headers["Content-Length"]))
            self.send_response(503)
            self.send_header("Content-Length", "2")
            self.end_headers()
            self.wfile.write(b"{}")

    srv = ThreadingHTTPServer(("127.0.0.1", 0), Down)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    try:
        logs = write_synthetic_logs(tmp_path / "logs", 2, 6)
        rc = main(["build", "memory", "--source", "native", "--input", str(logs), "--out", str(tmp_path / "bank"),
                   "teacher=llm", f"llm.base_url=http://127.0.0.1:{srv.server_address[1]}/v1",
                   f"llm.api_key_env={KEY_ENV}", "llm.max_retries=0", "expert_labels=never"])
    finally:
        srv.shutdown()
    assert rc == 2
    assert "the llm teacher failed on 12 of 12 frames" in capsys.readouterr().err
    assert not (tmp_path / "bank" / "manifest.json").exists() and not (tmp_path / "bank" / "bank.jsonl").exists()
