"""Retrieval metrics and the search interface on hand-made inputs."""

import numpy as np
import pytest

from workbench.evaluate import metrics as M
from workbench.evaluate.search import VectorIndex, top_k


def test_precision_at_k_chance_and_balanced_p_at_1():
    rel = np.array([[1, 0, 1, 0], [0, 0, 0, 1], [1, 1, 1, 1]], dtype=bool)
    top = np.array([[0, 1, 2], [3, 0, -1], [2, 1, 0]])
    p, p1 = M.precision_at_k(top, rel, [1, 3])
    assert p1.tolist() == [1.0, 1.0, 1.0]
    assert p["3"] == pytest.approx((2 / 3 + 1 / 3 + 1) / 3)  # the -1 (nothing allowed) is a miss
    allowed = np.array([[1, 1, 1, 1], [1, 1, 0, 1], [0, 0, 0, 0]], dtype=bool)
    assert M.chance_level(rel & allowed, allowed).tolist() == pytest.approx([0.5, 1 / 3, 0.0])
    per = np.array([1.0, 1.0, 1.0, 0.0])
    steer = np.array([0.0, 0.001, 0.002, 0.8])  # three straight queries, one hard right
    assert M.balanced_mean(per, steer, 20) == pytest.approx(0.5)
    assert per.mean() == pytest.approx(0.75)


def test_best_constant_level_is_the_majority_share_not_chance():
    # 7 of 10 queries do not brake: always returning one non-braking bank frame scores 0.7, chance 0.58.
    q_brake = np.array([False] * 7 + [True] * 3)
    b_brake = np.array([False, True, False, True])
    rel = M.relevance("acc", np.zeros(10), q_brake, np.zeros(4), b_brake, 0.04)
    allowed = np.ones_like(rel)
    assert M.best_constant_level(rel, allowed) == pytest.approx(0.7)
    assert M.chance_level(rel, allowed).mean() == pytest.approx(0.5)
    allowed[:, 0] = False  # entry 0 excluded for every query (own episode): entry 2 still scores 0.7
    assert M.best_constant_level(rel, allowed) == pytest.approx(0.7)
    allowed[:7, 2] = False
    assert M.best_constant_level(rel, allowed) == pytest.approx(0.3)
    # balanced over steer bins: 3 straight queries, 1 hard right; an entry matching only the straight ones
    # scores 1 in one bin and 0 in the other
    q_steer, b_steer = np.array([0.0, 0.01, 0.02, 0.8]), np.array([0.0, 0.79])
    rel = M.relevance("act", q_steer, np.zeros(4, bool), b_steer, np.zeros(2, bool), 0.04)
    ones = np.ones_like(rel)
    assert M.best_constant_level(rel, ones) == pytest.approx(0.75)
    assert M.best_constant_level(rel, ones, q_steer, 20) == pytest.approx(0.5)


def test_act_relevance_uses_the_shared_positive_rule():
    rel = M.relevance("act", [0.0, 0.5], [True, False], [0.039, 0.04, 0.5], [True, True, False], 0.04)
    assert rel.tolist() == [[True, False, False], [False, False, True]]
    acc = M.relevance("acc", [0.0, 0.5], [True, False], [0.039, 0.04, 0.5], [True, True, False], 0.04)
    assert acc.tolist() == [[True, True, False], [False, False, True]]


def test_average_precision_of_a_perfect_and_a_reversed_ranking():
    labels = np.array([1, 1, 0, 0, 0], dtype=bool)
    ap, curve = M.pr_and_ap(np.array([5.0, 4, 3, 2, 1]), labels)
    assert ap == pytest.approx(1.0) and curve["recall"]
    ap_bad, _ = M.pr_and_ap(np.array([1.0, 2, 3, 4, 5]), labels)
    assert ap_bad < 0.5
    qi, bj = M.sample_pairs(np.ones((30, 40), bool), 100, 0)
    assert len(qi) == 100 and np.array_equal((qi, bj), M.sample_pairs(np.ones((30, 40), bool), 100, 0))


def test_exact_search_matches_brute_force_and_excludes_the_query_group():
    rng = np.random.default_rng(0)
    bank, q = rng.standard_normal((50, 8)), rng.standard_normal((7, 8))
    groups = [f"ep{i // 10}" for i in range(50)]
    qgroups = ["ep0", "ep1", "ep2", "ep3", "ep4", "new", "ep0"]
    idx, sc = VectorIndex(bank, groups).search(q, 3, query_groups=qgroups)
    bn = bank / np.linalg.norm(bank, axis=1, keepdims=True)
    qn = q / np.linalg.norm(q, axis=1, keepdims=True)
    for r in range(7):
        s = bn @ qn[r]
        s[[i for i in range(50) if groups[i] == qgroups[r]]] = -np.inf
        assert idx[r].tolist() == np.argsort(-s)[:3].tolist()
        assert sc[r] == pytest.approx(np.sort(s)[::-1][:3], abs=1e-5)
    i2, _ = top_k(np.array([[0.1, -np.inf, 0.3]]), 3)
    assert i2.tolist() == [[2, 0, -1]]


def test_faiss_backends_agree_with_exact():
    pytest.importorskip("faiss")
    rng = np.random.default_rng(1)
    bank, q = rng.standard_normal((2000, 16)).astype(np.float32), rng.standard_normal((20, 16)).astype(np.float32)
    groups = [f"g{i % 50}" for i in range(2000)]
    exact, _ = VectorIndex(bank, groups).search(q, 3, query_groups=["g1"] * 20)
    flat, _ = VectorIndex(bank, groups, backend="faiss", faiss_index="flat").search(q, 3, query_groups=["g1"] * 20)
    assert np.array_equal(exact, flat)
    ivf, _ = VectorIndex(bank, backend="faiss", faiss_index="ivf", nlist=8, nprobe=8).search(q, 3)
    assert np.array_equal(ivf, VectorIndex(bank).search(q, 3)[0])  # every cell visited: exact
