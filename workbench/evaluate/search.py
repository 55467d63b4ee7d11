"""Cosine top-k search over a bank of vectors, one interface for exact and FAISS search.

``VectorIndex(bank, groups=..., backend="exact")`` L2-normalises the bank; ``search(queries, k,
query_groups=...)`` returns ``(indices [Q, k], scores [Q, k])`` best first, never a bank row of the query's
own group (its episode), padded with -1 / -inf. Backends:

* ``exact`` (default): chunked float32 matmul + ``argpartition`` (numpy), exact;
* ``faiss``: ``faiss_index="flat"`` (exact inner product), ``"ivf"`` (IVF-Flat, ``nlist`` cells, ``nprobe``
  visited; trained on up to ``train_size`` bank rows) or ``"hnsw"`` (``hnsw_m`` links, ``ef_search``).
  Group exclusion over-fetches ``k + largest group`` candidates (capped by ``max_fetch``) and filters.

Pure numpy (+ optional faiss-cpu), so the agent layer can take it as is.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from workbench.errors import ConfigError

BACKENDS = ("exact", "faiss")
FAISS_INDEXES = ("flat", "ivf", "hnsw")


def normalise(x: np.ndarray) -> np.ndarray:
    x = np.ascontiguousarray(x, dtype=np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def top_k(sims: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Best ``k`` columns per row of a score matrix (``-inf`` entries are never returned: -1 instead)."""
    q, n = sims.shape
    idx = np.full((q, k), -1, dtype=np.int64)
    sc = np.full((q, k), -np.inf, dtype=np.float32)
    k_eff = min(k, n)
    if q == 0 or k_eff == 0:
        return idx, sc
    part = np.argpartition(-sims, k_eff - 1, axis=1)[:, :k_eff]
    ps = np.take_along_axis(sims, part, axis=1)
    order = np.argsort(-ps, axis=1, kind="stable")
    part, ps = np.take_along_axis(part, order, axis=1), np.take_along_axis(ps, order, axis=1)
    idx[:, :k_eff] = np.where(np.isfinite(ps), part, -1)
    sc[:, :k_eff] = ps
    return idx, sc


class VectorIndex:
    """Cosine top-k over ``bank`` [N, D] with optional per-row ``groups`` excluded for same-group queries."""

    def __init__(self, bank: np.ndarray, groups: Sequence[str] | None = None, backend: str = "exact", *,
                 faiss_index: str = "flat", nlist: int = 1024, nprobe: int = 16, train_size: int = 65536,
                 hnsw_m: int = 32, ef_search: int = 64, max_fetch: int = 4096, seed: int = 0):
        if backend not in BACKENDS:
            raise ConfigError(f"search backend {backend!r} is not one of {BACKENDS}")
        self.bank = normalise(bank)
        codes: dict[str, int] = {}
        self.group_codes = (np.asarray([codes.setdefault(g, len(codes)) for g in groups], np.int64)
                            if groups is not None else np.full(len(self.bank), -2, np.int64))
        if len(self.group_codes) != len(self.bank):
            raise ConfigError(f"{len(self.group_codes)} groups for {len(self.bank)} bank vectors")
        self._codes = codes
        self.max_group = int(np.bincount(self.group_codes).max()) if groups is not None and len(self.bank) else 0
        self.max_fetch = max_fetch
        self.backend = backend
        self.index = None
        if backend == "faiss":
            self.index = self._build_faiss(faiss_index, nlist, nprobe, train_size, hnsw_m, ef_search, seed)

    def _build_faiss(self, kind, nlist, nprobe, train_size, hnsw_m, ef_search, seed):
        try:
            import faiss
        except ImportError:
            raise ConfigError("backend=faiss needs the faiss-cpu package (pip install '.[faiss]')") from None
        if kind not in FAISS_INDEXES:
            raise ConfigError(f"faiss_index {kind!r} is not one of {FAISS_INDEXES}")
        d = self.bank.shape[1]
        if kind == "flat":
            index = faiss.IndexFlatIP(d)
        elif kind == "hnsw":
            index = faiss.IndexHNSWFlat(d, hnsw_m, faiss.METRIC_INNER_PRODUCT)
            index.hnsw.efSearch = ef_search
        else:
            nlist = max(1, min(nlist, len(self.bank) // 39))  # faiss wants >= 39 training points per cell
            index = faiss.IndexIVFFlat(faiss.IndexFlatIP(d), d, nlist, faiss.METRIC_INNER_PRODUCT)
            rng = np.random.default_rng(seed)
            sample = self.bank[rng.choice(len(self.bank), min(train_size, len(self.bank)), replace=False)]
            index.train(sample)
            index.nprobe = nprobe
        index.add(self.bank)
        return index

    def search(self, queries: np.ndarray, k: int, query_groups: Sequence[str] | None = None,
               chunk: int = 1024) -> tuple[np.ndarray, np.ndarray]:
        q = normalise(queries)
        qcodes = (np.asarray([self._codes.get(g, -1) for g in query_groups], np.int64)
                  if query_groups is not None else np.full(len(q), -1, np.int64))
        if self.index is not None:
            return self._search_faiss(q, k, qcodes)
        idx = np.full((len(q), k), -1, np.int64)
        sc = np.full((len(q), k), -np.inf, np.float32)
        for s in range(0, len(q), chunk):
            qc = q[s:s + chunk]
            # One query (the runner's case) is a matrix-vector product: BLAS runs bank @ v much faster than
            # v @ bank.T or bank @ v[:, None].
            sims = (self.bank @ qc[0])[None, :] if len(qc) == 1 else qc @ self.bank.T
            if query_groups is not None:
                sims[self.group_codes[None, :] == qcodes[s:s + chunk, None]] = -np.inf
            idx[s:s + chunk], sc[s:s + chunk] = top_k(sims, k)
        return idx, sc

    def _search_faiss(self, q: np.ndarray, k: int, qcodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        excluding = bool((qcodes >= 0).any())
        fetch = min(len(self.bank), k + (min(self.max_group, self.max_fetch) if excluding else 0))
        d, i = self.index.search(q, fetch)
        if not excluding:
            return i[:, :k].astype(np.int64), np.where(i[:, :k] >= 0, d[:, :k], -np.inf).astype(np.float32)
        ok = (i >= 0) & (self.group_codes[np.maximum(i, 0)] != qcodes[:, None])
        idx = np.full((len(q), k), -1, np.int64)
        sc = np.full((len(q), k), -np.inf, np.float32)
        for r in range(len(q)):
            keep = np.flatnonzero(ok[r])[:k]
            idx[r, :len(keep)], sc[r, :len(keep)] = i[r, keep], d[r, keep]
        return idx, sc
