"""MoCo with a labelled queue: the loss against a direct float64 computation, queue masking and FIFO order."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from workbench.models.moco import KeySet, MoCo, MoCoConfig, labelled_contrastive_loss, space_loss


def _direct(q, keys, q_lab, k_lab, valid, positive, tau):
    """-log(sum_P exp(s/tau) / sum_N exp(s/tau)) per usable query, float64, no tricks."""
    losses, skipped = [], 0
    for i in range(len(q)):
        sp = sn = 0.0
        n_p = n_n = 0
        for j in range(len(keys)):
            if not valid[j]:
                continue
            e = math.exp(float(np.dot(q[i], keys[j])) / tau)
            if positive(q_lab[i], k_lab[j]):
                sp, n_p = sp + e, n_p + 1
            else:
                sn, n_n = sn + e, n_n + 1
        if n_p == 0 or n_n == 0:
            skipped += 1
            continue
        losses.append(-math.log(sp / sn))
    return float(np.mean(losses)), skipped


def _batch(seed=0, nq=6, nk=11, d=8):
    g = torch.Generator().manual_seed(seed)
    q = F.normalize(torch.randn(nq, 2 * d, generator=g, dtype=torch.float64).view(nq, 2, d), dim=2).view(nq, 2 * d)
    keys = F.normalize(torch.randn(nk, 2 * d, generator=g, dtype=torch.float64).view(nk, 2, d), dim=2).view(nk, 2 * d)
    q_steer = torch.tensor([0.0, 0.1, -0.5, 0.9, 0.3, 0.31], dtype=torch.float64)[:nq]
    k_steer = torch.tensor([0.01, 0.5, -0.52, 0.2, 0.0, 0.33, -0.9, 0.12, 0.0, 0.9, 0.3], dtype=torch.float64)[:nk]
    q_brake = torch.tensor([1, 0, 1, 0, 0, 1], dtype=torch.bool)[:nq]
    k_brake = torch.tensor([1, 0, 0, 0, 1, 1, 0, 1, 0, 1, 0], dtype=torch.bool)[:nk]
    valid = torch.tensor([1, 1, 1, 1, 1, 1, 1, 0, 0, 1, 1], dtype=torch.bool)[:nk]
    return q, keys, q_steer, k_steer, q_brake, k_brake, valid


def test_loss_matches_direct_float64_computation():
    q, keys, qs, ks, qb, kb, valid = _batch()
    cfg = MoCoConfig(temperature=0.2, sigma_act=0.04, lambda_act=1.0, lambda_acc=0.5)
    loss, stats = labelled_contrastive_loss(q, qs, qb, KeySet(keys, ks, kb, valid), cfg)
    d = q.shape[1] // 2
    qa, ka, qc, kc = q[:, :d].numpy(), keys[:, :d].numpy(), q[:, d:].numpy(), keys[:, d:].numpy()
    act, skip_act = _direct(qa, ka, qs.numpy(), ks.numpy(), valid.numpy(), lambda a, b: abs(a - b) < 0.04, 0.2)
    acc, skip_acc = _direct(qc, kc, qb.numpy(), kb.numpy(), valid.numpy(), lambda a, b: a == b, 0.2)
    assert stats["loss_act"] == pytest.approx(act, abs=1e-9)
    assert stats["loss_acc"] == pytest.approx(acc, abs=1e-9)
    assert float(loss) == pytest.approx(act + 0.5 * acc, abs=1e-9)
    assert skip_act >= 1  # the batch has a query with no valid ACT positive (steer 0.1: key 0.12 is masked)
    assert stats["skipped_act"] == skip_act and stats["skipped_acc"] == skip_acc


def test_queries_without_positive_or_negative_are_skipped_and_counted():
    logits = torch.zeros(3, 4)
    pos = torch.tensor([[1, 0, 0, 0], [0, 0, 0, 0], [1, 1, 1, 1]], dtype=torch.bool)
    loss, skipped = space_loss(logits, pos, ~pos)
    assert skipped == 2  # row 1: no positive; row 2: no negative
    assert float(loss) == pytest.approx(-math.log(1 / 3))
    loss, skipped = space_loss(logits, torch.zeros(3, 4, dtype=torch.bool), torch.ones(3, 4, dtype=torch.bool))
    assert skipped == 3 and float(loss) == 0.0


def test_loss_is_stable_at_tiny_temperature_and_supcon_matches_direct():
    q, keys, qs, ks, qb, kb, valid = _batch(seed=1)
    loss, _ = labelled_contrastive_loss(q.float(), qs, qb, KeySet(keys.float(), ks, kb, valid),
                                        MoCoConfig(temperature=1e-4))
    assert torch.isfinite(loss)
    # SupCon: -mean over positives of (s_p - log sum over all valid keys)
    d = q.shape[1] // 2
    cfg = MoCoConfig(temperature=0.5, loss="supcon", lambda_act=0.0)
    _, stats = labelled_contrastive_loss(q, qs, qb, KeySet(keys, ks, kb, valid), cfg)
    s = (q[:, d:] @ keys[:, d:].T / 0.5).numpy()
    per = []
    for i in range(len(q)):
        v = valid.numpy()
        p = (kb.numpy() == qb.numpy()[i]) & v
        lse = math.log(np.exp(s[i][v]).sum())
        per.append(-np.mean(s[i][p] - lse))
    assert stats["loss_acc"] == pytest.approx(float(np.mean(per)), abs=1e-9)


def test_invalid_queue_slots_do_not_change_the_loss():
    q, keys, qs, ks, qb, kb, valid = _batch(seed=2)
    cfg = MoCoConfig(temperature=0.3)
    base, _ = labelled_contrastive_loss(q, qs, qb, KeySet(keys, ks, kb, valid), cfg)
    keys2, ks2, kb2 = keys.clone(), ks.clone(), kb.clone()
    keys2[~valid] = q[0]  # would be a perfect match ...
    ks2[~valid] = qs[0]   # ... with a matching label, if empty slots took part
    kb2[~valid] = qb[0]
    other, _ = labelled_contrastive_loss(q, qs, qb, KeySet(keys2, ks2, kb2, valid), cfg)
    assert float(other) == pytest.approx(float(base), abs=1e-12)


class _Lin(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.lin = torch.nn.Linear(3, 4)

    def forward(self, x):
        return F.normalize(self.lin(x), dim=1)


def test_queue_is_fifo_wraps_any_k_and_masks_empty_slots():
    moco = MoCo(_Lin(), dim=4, queue_size=5)
    assert not moco.queue_valid.any()
    keys = torch.arange(12, dtype=torch.float32).view(3, 4)
    moco.enqueue(keys, torch.tensor([0.1, 0.2, 0.3]), torch.tensor([True, False, True]))
    assert moco.queue_valid.tolist() == [True, True, True, False, False] and int(moco.queue_ptr) == 3
    moco.enqueue(keys[:2] + 100, torch.tensor([0.4, 0.5]), torch.tensor([False, False]))
    moco.enqueue(keys[:1] + 200, torch.tensor([0.6]), torch.tensor([True]))  # wraps to slot 0
    assert moco.queue_steer.tolist() == pytest.approx([0.6, 0.2, 0.3, 0.4, 0.5])
    assert moco.queue[0].tolist() == (keys[0] + 200).tolist() and int(moco.queue_ptr) == 1
    big = torch.arange(7 * 4, dtype=torch.float32).view(7, 4)  # more keys than K: the last K stay
    moco.enqueue(big, torch.arange(7, dtype=torch.float32), torch.zeros(7, dtype=torch.bool))
    assert sorted(moco.queue_steer.tolist()) == [2.0, 3.0, 4.0, 5.0, 6.0] and moco.queue_valid.all()


def test_forward_returns_batch_keys_then_queue_snapshot_and_momentum_update():
    torch.manual_seed(0)
    moco = MoCo(_Lin(), dim=4, queue_size=6, momentum=0.5)
    k_before = moco.encoder_k.lin.weight.clone()
    with torch.no_grad():
        moco.encoder_q.lin.weight.add_(1.0)
    x = torch.randn(4, 3)
    q, ks = moco((x,), (x,), torch.tensor([0.0, 0.1, 0.2, 0.3]), torch.tensor([True, False, True, False]))
    assert q.shape == (4, 4) and q.requires_grad
    assert torch.allclose(moco.encoder_k.lin.weight, 0.5 * k_before + 0.5 * moco.encoder_q.lin.weight)
    assert len(ks.keys) == 4 + 6 and ks.valid.tolist() == [True] * 4 + [False] * 6  # snapshot before enqueue
    assert moco.queue_valid.sum() == 4
    q.sum().backward()  # the enqueue after the snapshot leaves autograd intact
    _, ks2 = moco((x,), (x,), torch.zeros(4), torch.zeros(4, dtype=torch.bool))
    assert ks2.valid.sum() == 8 and torch.allclose(ks2.keys[4:8], ks.keys[:4])
