"""One OpenAI-compatible chat-completions endpoint: HTTP with retries, a reply cache, key redaction, counters.

The LLM teacher (:mod:`workbench.agent.teacher_llm`, whose docstring states the behaviour) and the
closed-loop runner's endpoint client ask through it. HTTP is httpx; ``timeout_s`` is the **total** wall-clock
time of one attempt (connect, send, every read): a server that drips its answer byte by byte is cut at the
deadline like one that never answers, since a per-read timeout alone would wait for it forever.
"""

from __future__ import annotations

import hashlib
import json
import logging
import socket
import threading
import time
import urllib.parse
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx

from workbench.fileio import write_text_atomic

logger = logging.getLogger(__name__)


def cache_key(model: str, messages: list[dict], temperature: float, max_tokens: int) -> str:
    """sha256 hex of the request fields that determine the reply."""
    blob = json.dumps({"model": model, "messages": messages, "temperature": float(temperature),
                       "max_tokens": int(max_tokens)}, sort_keys=True, ensure_ascii=False)
    return hashlib.sha256(blob.encode("utf-8")).hexdigest()


@dataclass
class Reply:
    content: str | None  # None when no usable reply
    attempts: int = 0
    latency_s: float = 0.0
    cached: bool = False
    error: str | None = None
    reached: bool = True  # False when the endpoint could not be connected to at all


class _Retryable(Exception):
    def __init__(self, message: str, retry_after: float | None = None, reached: bool = True):
        super().__init__(message)
        self.retry_after = retry_after
        self.reached = reached


class _Fatal(Exception):
    pass


def safe_url(url: str) -> str:
    """The URL without user:password@ and query string (either could carry a secret)."""
    p = urllib.parse.urlsplit(url)
    return urllib.parse.urlunsplit((p.scheme, p.hostname + (f":{p.port}" if p.port else "") if p.hostname else "",
                                    p.path, "", ""))


def _shut_down(resp: httpx.Response) -> None:
    stream = resp.extensions.get("network_stream")
    sock = stream.get_extra_info("socket") if stream is not None else None
    if sock is not None:
        try:
            sock.shutdown(socket.SHUT_RDWR)
        except OSError:  # already closed
            pass


class ChatEndpoint:
    """``POST {base_url}/chat/completions`` for ``cfg`` (the teacher config's model, sampling, timeout, retry and
    cache fields); ``stats`` and ``lock`` are the owner's counters (requests, retries, cache_hits, http_errors,
    latency_s_total, latency_s_max), updated in place."""

    def __init__(self, cfg: Any, key: str | None, stats: dict[str, Any], lock: threading.Lock):
        self.cfg, self._key, self.stats, self._lock = cfg, key, stats, lock
        self.url = cfg.base_url.rstrip("/") + "/chat/completions"
        self.cache_dir = Path(cfg.cache_dir) if cfg.cache_dir else None
        # One client (connection pool) per endpoint; the environment's proxy settings are not applied, so a
        # local server is reached directly.
        self._client = httpx.Client(timeout=httpx.Timeout(cfg.timeout_s), trust_env=False)

    def redact(self, text: str) -> str:
        return text.replace(self._key, "***") if self._key and len(self._key) >= 4 else text

    def ask(self, messages: list[dict]) -> Reply:
        """The reply text of one chat completion: from the cache, or by HTTP with retries."""
        cfg = self.cfg
        key = cache_key(cfg.model, messages, cfg.temperature, cfg.max_tokens)
        cached = self._cache_get(key)
        if cached is not None:
            with self._lock:
                self.stats["cache_hits"] += 1
            return Reply(cached, cached=True)
        payload = json.dumps({"model": cfg.model, "messages": messages, "temperature": cfg.temperature,
                              "max_tokens": cfg.max_tokens, "stream": False}).encode("utf-8")
        attempts, latency, error, reached = 0, 0.0, None, True
        for attempt in range(cfg.max_retries + 1):
            attempts += 1
            t0 = time.monotonic()
            try:
                content = self.redact(self._post(payload))  # a server that echoes the key never leaks it
            except _Retryable as e:
                error, reached = self.redact(str(e)), e.reached
                dt = time.monotonic() - t0
                self._count(dt)
                latency += dt
                if attempt == cfg.max_retries:
                    break
                delay = min(cfg.backoff_s * 2 ** attempt, cfg.backoff_max_s)
                if e.retry_after is not None:
                    delay = max(delay, min(e.retry_after, cfg.backoff_max_s))
                with self._lock:
                    self.stats["retries"] += 1
                logger.debug("llm endpoint: attempt %d failed (%s); retrying in %.2f s", attempts, error, delay)
                time.sleep(delay)
                continue
            except _Fatal as e:
                dt = time.monotonic() - t0
                self._count(dt)
                return Reply(None, attempts, latency + dt, error=self.redact(str(e)))
            dt = time.monotonic() - t0
            self._count(dt)
            self._cache_put(key, content)
            return Reply(content, attempts, latency + dt)
        return Reply(None, attempts, latency, error=f"gave up after {attempts} attempts: {error}", reached=reached)

    def _count(self, dt: float) -> None:
        with self._lock:
            self.stats["requests"] += 1
            self.stats["latency_s_total"] += dt
            self.stats["latency_s_max"] = max(self.stats["latency_s_max"], dt)

    def _post(self, payload: bytes) -> str:
        headers = {"Content-Type": "application/json", "Accept": "application/json"}
        if self._key:
            headers["Authorization"] = f"Bearer {self._key}"
        timeout_s = self.cfg.timeout_s
        deadline = time.monotonic() + timeout_s
        try:
            with self._client.stream("POST", self.url, content=payload, headers=headers) as resp:
                # At the deadline the watchdog shuts the socket down, which ends a read still waiting for bytes.
                watchdog = threading.Timer(max(0.0, deadline - time.monotonic()), _shut_down, (resp,))
                watchdog.daemon = True
                watchdog.start()
                try:
                    body = b""
                    for chunk in resp.iter_bytes():
                        body += chunk
                        if time.monotonic() > deadline:
                            raise TimeoutError
                finally:
                    watchdog.cancel()
                status = resp.status_code
                retry_after_header = resp.headers.get("Retry-After", "")
        except (TimeoutError, httpx.TimeoutException):
            raise _Retryable(f"timed out after {timeout_s} s") from None
        except httpx.ConnectError as e:
            raise _Retryable(f"connection error: {e}", reached=False) from None
        except (httpx.HTTPError, OSError) as e:
            if time.monotonic() >= deadline:  # the watchdog closed it
                raise _Retryable(f"timed out after {timeout_s} s") from None
            raise _Retryable(f"connection error: {type(e).__name__}: {e}") from None
        if status >= 400:
            text = body.decode("utf-8", "replace")[:500]
            with self._lock:
                self.stats["http_errors"][status] = self.stats["http_errors"].get(status, 0) + 1
            if status == 429 or status >= 500:
                try:
                    retry_after = float(retry_after_header)
                except (TypeError, ValueError):
                    retry_after = None
                raise _Retryable(f"HTTP {status}: {text}", retry_after)
            raise _Fatal(f"HTTP {status} (not retried): {text}")
        try:
            data = json.loads(body)
        except ValueError:
            raise _Retryable(f"response is not JSON: {body[:200]!r}") from None
        try:
            content = data["choices"][0]["message"]["content"]
        except (KeyError, IndexError, TypeError):
            raise _Fatal(f"unexpected response shape: {json.dumps(data)[:300]}") from None
        if isinstance(content, list):  # content parts
            content = "".join(p.get("text", "") for p in content if isinstance(p, dict))
        if not isinstance(content, str):
            raise _Fatal(f"response has no text content: {json.dumps(data)[:300]}")
        return content

    # -- cache -----------------------------------------------------------------------------------------
    def _cache_path(self, key: str) -> Path:
        assert self.cache_dir is not None
        return self.cache_dir / key[:2] / f"{key}.json"

    def _cache_get(self, key: str) -> str | None:
        if self.cache_dir is None:
            return None
        path = self._cache_path(key)
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
            return data["content"] if data.get("key") == key else None
        except FileNotFoundError:
            return None
        except (ValueError, KeyError, TypeError, OSError) as e:
            logger.warning("llm endpoint: ignoring unreadable cache entry %s (%s)", path, e)
            return None

    def _cache_put(self, key: str, content: str) -> None:
        if self.cache_dir is None:
            return
        path = self._cache_path(key)
        write_text_atomic(path, json.dumps({"key": key, "model": self.cfg.model, "content": self.redact(content),
                                            "created_unix": time.time()}, ensure_ascii=False))
