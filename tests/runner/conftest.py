"""A real OpenAI-compatible chat server on 127.0.0.1 (``http.server``) whose replies a test chooses."""

from __future__ import annotations

import json
import re
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

ANSWERS = {
    "ac": "## Reasoning\nThe road ahead is clear and I am below the limit.\n## Decision\nAC",
    "garbage": "I think the weather is nice today.",
    "oov": "## Reasoning\nclear\n## Decision\nFLY",
}


def reflection_answer(mode: str, user: str) -> str:
    """The slow system's answer to a reflection prompt (its user turn lists ``### t-<s>s`` blocks): ``stop``
    corrects every queued decision to STOP; ``mixed`` also adds a block for a time not queued and one with an
    out-of-vocabulary action; ``nothing`` says no decision needs correcting; ``garbage`` is prose."""
    times = re.findall(r"^### t-([\d.]+)s$", user, re.MULTILINE)
    blocks = [f"### t-{t}s\n## Reasoning\nReflection: a vehicle ahead is close, I must stop.\n## Decision\nSTOP"
              for t in times]
    if mode == "mixed":
        blocks += ["### t-99s\n## Reasoning\nToo early.\n## Decision\nSTOP",
                   f"### t-{times[0]}s\n## Reasoning\nFly over it.\n## Decision\nFLY"]
    return {"stop": "\n\n".join(blocks), "mixed": "\n\n".join(blocks), "nothing": "No decision needs correcting.",
            "garbage": "The accident was unfortunate."}[mode]


def recall_answer(user: str) -> str:
    """A fast system that reads its memories and nothing else: the decision of a memory whose scene is word for
    word the current one, else AC (which crashes into slower traffic)."""
    current = re.search(r"### Current scene\nScene: (.*)\n", user)
    for scene, decision in re.findall(r"### Experience \d+\nScene: (.*)\nDecision: (\w+)", user):
        if current and scene == current.group(1):
            return f"## Reasoning\nI have been here before.\n## Decision\n{decision}"
    return ANSWERS["ac"]


class ChatServer:
    """``mode``: a key of ANSWERS, ``recall`` (:func:`recall_answer`), or ``slow`` (sleeps ``delay_s`` then answers
    AC). Counts requests.
    ``reflect``: how reflection prompts (system prompt of the slow system) are answered
    (:func:`reflection_answer`); they are counted in ``reflections`` and their messages kept."""

    def __init__(self, mode: str = "ac", delay_s: float = 2.0, reflect: str = "stop"):
        self.mode, self.delay_s, self.requests, self.reflect = mode, delay_s, 0, reflect
        self.reflections: list[list[dict]] = []
        server = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):  # noqa: N802 - http.server's name
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                assert body["messages"][0]["role"] == "system"
                server.requests += 1
                if body["messages"][0]["content"].startswith("You are the slow system"):
                    server.reflections.append(body["messages"])
                    text = reflection_answer(server.reflect, body["messages"][-1]["content"])
                else:
                    if server.mode == "slow":
                        time.sleep(server.delay_s)
                    if server.mode == "recall":
                        text = recall_answer(body["messages"][-1]["content"])
                    else:
                        text = ANSWERS["ac" if server.mode == "slow" else server.mode]
                data = json.dumps({"choices": [{"message": {"role": "assistant", "content": text}}]}).encode()
                try:
                    self.send_response(200)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(data)))
                    self.end_headers()
                    self.wfile.write(data)
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client gave up (its deadline)

            def log_message(self, *a):
                pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture
def chat_server():
    servers = []

    def start(mode: str = "ac", delay_s: float = 2.0, reflect: str = "stop") -> ChatServer:
        s = ChatServer(mode, delay_s, reflect)
        servers.append(s)
        return s

    yield start
    for s in servers:
        s.close()
