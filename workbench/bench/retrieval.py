"""``workbench bench retrieval``: ms/query of cosine top-3 at 18.1k and 1M scene tokens (256-d float32).

Per bank size, measured side by side in one run, one query at a time (the runner retrieves per frame):

* ``numpy``: a bare ``bank @ q`` + ``argpartition`` (the floor);
* ``exact``: :class:`workbench.evaluate.search.VectorIndex` with the exact backend (goal: within 1.2x of numpy);
* ``faiss``: IVF-Flat (``nlist`` cells, ``nprobe`` visited) at the large size, with recall@3 against exact
  (goal: >= 20x faster than exact at 1M with recall@3 >= 0.95), plus its build time.

The bank is synthetic but shaped like scene tokens: unit vectors around ``clusters`` centres (driving frames
come in runs of near-duplicates), queries drawn the same way. On structureless Gaussian noise no
approximate index reaches a useful recall, and real tokens are far from that.
"""

from __future__ import annotations

import time

import numpy as np

from workbench.evaluate.search import VectorIndex, normalise


def clustered_tokens(n: int, centres: np.ndarray, spread: float, rng: np.random.Generator) -> np.ndarray:
    """``n`` unit vectors, each a random centre plus Gaussian noise of norm about ``spread``."""
    clusters, dim = centres.shape
    out = np.empty((n, dim), np.float32)
    for s in range(0, n, 65536):  # in chunks: a 1M x 256 float32 bank is 1 GB already
        m = min(65536, n - s)
        c = rng.integers(0, clusters, m)
        out[s:s + m] = centres[c] + spread * rng.standard_normal((m, dim), dtype=np.float32) / np.sqrt(dim)
    return normalise(out)


def _per_query(fn, queries: np.ndarray, min_seconds: float) -> tuple[float, list]:
    """Mean over queries of each query's best time (ms), over passes for at least ``min_seconds``: the call
    least disturbed by other load on a shared machine; and the results of one pass."""
    best = np.full(len(queries), np.inf)
    results: list = [None] * len(queries)
    start = time.perf_counter()
    while True:
        for i, q in enumerate(queries):
            t0 = time.perf_counter()
            results[i] = fn(q[None, :])
            best[i] = min(best[i], time.perf_counter() - t0)
        if time.perf_counter() - start >= min_seconds:
            return 1000.0 * float(best.mean()), results


def bench_retrieval(sizes: tuple[int, ...] = (18_100, 1_000_000), dim: int = 256, k: int = 3, queries: int = 32,
                    clusters: int = 8192, spread: float = 0.5, nlist: int = 1024, nprobe: int = 16,
                    faiss_min_size: int = 100_000, min_seconds: float = 2.0, rounds: int = 3, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    out: dict = {"dim": dim, "k": k, "queries": queries, "clusters": clusters, "spread": spread, "sizes": {}}
    for n in sizes:
        centres = normalise(rng.standard_normal((clusters, dim), dtype=np.float32))
        bank = clustered_tokens(n, centres, spread, rng)
        qs = clustered_tokens(queries, centres, spread, rng)
        row: dict = {}

        def bare(q, bank=bank):
            s = (bank @ q[0])
            part = np.argpartition(-s, k - 1)[:k]
            return part[np.argsort(-s[part])]

        index = VectorIndex(bank)
        # Alternate the two in rounds and keep each one's best, so a burst of load hits neither alone.
        row["numpy_ms_per_query"] = row["exact_ms_per_query"] = float("inf")
        for _ in range(rounds):
            t_np, _ = _per_query(bare, qs, min_seconds / rounds)
            t_ex, exact_res = _per_query(lambda q, ix=index: ix.search(q, k)[0][0], qs, min_seconds / rounds)
            row["numpy_ms_per_query"] = min(row["numpy_ms_per_query"], t_np)
            row["exact_ms_per_query"] = min(row["exact_ms_per_query"], t_ex)
        row["exact_over_numpy"] = round(row["exact_ms_per_query"] / row["numpy_ms_per_query"], 3)
        if n >= faiss_min_size:
            t0 = time.perf_counter()
            fi = VectorIndex(bank, backend="faiss", faiss_index="ivf", nlist=nlist, nprobe=nprobe, seed=seed)
            row["faiss_build_s"] = round(time.perf_counter() - t0, 2)
            row["faiss_ms_per_query"], f_res = _per_query(lambda q, ix=fi: ix.search(q, k)[0][0], qs,
                                                              min_seconds)
            row["faiss_speedup_over_exact"] = round(row["exact_ms_per_query"] / row["faiss_ms_per_query"], 2)
            row["faiss_recall_at_k"] = float(np.mean([len(set(a.tolist()) & set(b.tolist())) / k
                                                      for a, b in zip(exact_res, f_res)]))
            row["faiss"] = {"index": "IVFFlat", "nlist": fi.index.nlist, "nprobe": nprobe}
        for key in [k_ for k_ in row if k_.endswith("_ms_per_query")]:
            row[key] = round(row[key], 4)
        out["sizes"][str(n)] = row
        bank = index = None  # free the large size before the next one
    big = out["sizes"].get(str(max(sizes)), {})
    small = out["sizes"].get(str(min(sizes)), {})
    out["goals"] = {
        "exact_within_1.2x_of_numpy_at_small": small.get("exact_over_numpy", float("inf")) <= 1.2,
        "faiss_20x_at_large": big.get("faiss_speedup_over_exact", 0.0) >= 20.0,
        "faiss_recall_at_k_0.95_at_large": big.get("faiss_recall_at_k", 0.0) >= 0.95,
    }
    return out
