"""The endpoint client's deadline is total wall-clock time per attempt: a server on 127.0.0.1 that drips its
answer byte by byte, or stalls after the headers, is cut at the deadline like one that never answers."""

from __future__ import annotations

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from types import SimpleNamespace

import pytest

from workbench.agent.llm_client import ChatEndpoint

ANSWER = json.dumps({"choices": [{"message": {"content": "## Reasoning\nclear\n## Decision\nAC"}}]}).encode()


class _Drip(BaseHTTPRequestHandler):
    def log_message(self, *args):
        pass

    def do_POST(self):  # noqa: N802 (http.server API)
        self.rfile.read(int(self.headers.get("Content-Length", 0)))
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(ANSWER)))
        self.end_headers()
        try:
            for i, b in enumerate(ANSWER):
                self.wfile.write(bytes([b]))
                self.wfile.flush()
                if self.server.mode == "drip":
                    time.sleep(0.1)  # every read gets a byte in time: a per-read timeout never fires
                elif self.server.mode == "stall" and i == 3:
                    time.sleep(20)
        except OSError:  # the client hung up at its deadline
            pass


@pytest.fixture
def server():
    srv = ThreadingHTTPServer(("127.0.0.1", 0), _Drip)
    srv.daemon_threads = True
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    yield srv
    srv.shutdown()


def _ask(srv, mode: str, timeout_s: float = 1.0):
    srv.mode = mode
    cfg = SimpleNamespace(base_url=f"http://127.0.0.1:{srv.server_port}/v1", cache_dir=None, timeout_s=timeout_s,
                          model="m", temperature=0.0, max_tokens=16, max_retries=0, backoff_s=0.1, backoff_max_s=0.1)
    stats = {"requests": 0, "retries": 0, "cache_hits": 0, "http_errors": {}, "latency_s_total": 0.0,
             "latency_s_max": 0.0}
    t0 = time.monotonic()
    reply = ChatEndpoint(cfg, None, stats, threading.Lock()).ask([{"role": "user", "content": "hi"}])
    return reply, time.monotonic() - t0


def test_a_prompt_answer_is_read_whole(server):
    reply, _ = _ask(server, "fast")
    assert reply.content.endswith("## Decision\nAC") and reply.error is None


@pytest.mark.parametrize("mode", ["drip", "stall"])
def test_a_slow_drip_or_a_stall_is_cut_at_the_deadline(server, mode):
    reply, took_s = _ask(server, mode, timeout_s=1.0)
    assert reply.content is None and "timed out after 1.0 s" in reply.error
    assert 0.9 <= took_s < 1.6  # the drip would take ~5.5 s, the stall 20 s
