"""One OpenAI-compatible chat-completions endpoint: HTTP with retries, a reply cache, key redaction, counters.

The LLM teacher (:mod:`workbench.agent.teacher_llm`, whose docstring states the behaviour) and the
closed-loop runner's endpoint client ask through it. Only the standard library is used for HTTP.
"""

from __future__ import annotations

import hashlib
import http.client
import json
import logging
import socket
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import Any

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


class ChatEndpoint:
    """``POST {base_url}/chat/completions`` for ``cfg`` (the teacher config's model, sampling, timeout, retry and
    cache fields); ``stats`` and ``lock`` are the owner's counters (requests, retries, cache_hits, http_errors,
    latency_s_total, latency_s_max), updated in place."""

    def __init__(self, cfg: Any, key: str | None, stats: dict[str, Any], lock: threading.Lock):
        self.cfg, self._key, self.stats, self._lock = cfg, key, stats, lock
        self.url = cfg.base_url.rstrip("/") + "/chat/completions"
        self.cache_dir = Path(cfg.cache_dir) if cfg.cache_dir else None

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
        request = urllib.request.Request(self.url, data=payload, headers=headers, method="POST")
        try:
            with urllib.request.urlopen(request, timeout=self.cfg.timeout_s) as resp:
                body = resp.read()
        except urllib.error.HTTPError as e:
            text = e.read().decode("utf-8", "replace")[:500]
            with self._lock:
                self.stats["http_errors"][e.code] = self.stats["http_errors"].get(e.code, 0) + 1
            if e.code == 429 or e.code >= 500:
                retry_after = None
                try:
                    retry_after = float(e.headers.get("Retry-After", ""))
                except (TypeError, ValueError):
                    pass
                raise _Retryable(f"HTTP {e.code}: {text}", retry_after) from None
            raise _Fatal(f"HTTP {e.code} (not retried): {text}") from None
        except urllib.error.URLError as e:
            refused = isinstance(e.reason, (ConnectionRefusedError, socket.gaierror))
            raise _Retryable(f"connection error: {e.reason}", reached=not refused) from None
        except TimeoutError:  # socket.timeout is an alias
            raise _Retryable(f"timed out after {self.cfg.timeout_s} s") from None
        except (ConnectionError, http.client.HTTPException, OSError) as e:
            raise _Retryable(f"connection error: {type(e).__name__}: {e}") from None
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
