"""The decision space in the scene-encoder recipe: decision codes read from the set, mirrored views, a run that
trains g_dec and keeps the codes in its queue, and the per-epoch decision check."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from workbench.errors import ConfigError
from workbench.testing.tiny_contrastive import (
    add_decisions,
    make_tiny_contrastive,
    make_tiny_decision_set,
    tiny_decision_label,
    tiny_recipe,
)
from workbench.train import data as D
from workbench.train.harness import read_metrics, train


@pytest.fixture(scope="module")
def dec_set(tmp_path_factory):
    return make_tiny_decision_set(tmp_path_factory.mktemp("tinydec") / "con")


def test_rows_carry_decision_codes_and_old_sets_have_none(dec_set, tmp_path):
    rows = D.load_contrastive_split(dec_set, "train")
    expect = [tiny_decision_label(s, b, i) for s, b, i in zip(rows.steer, rows.brake_on, rows.frame_index)]
    codes = {"DC": 1, "LCL": 2, "LCR": 3, "IDLE": 4, None: -1}
    assert rows.decision.tolist() == [codes[e] for e in expect]
    assert rows.has_decisions and rows.subset(np.array([6, 0])).decision.tolist() == [-1, codes[expect[0]]]
    old = D.load_contrastive_split(make_tiny_contrastive(tmp_path / "old"), "train")
    assert old.decision is None and not old.has_decisions


def test_a_mirrored_view_swaps_the_lane_change_decisions():
    gen = torch.Generator().manual_seed(0)
    images = torch.zeros(4, 1, 3, 8, 8, dtype=torch.uint8)
    cfg = D.AugmentConfig(crop_margin=0.0, flip_prob=1.0)
    _, _, steer, flip = D.augment_view(images, torch.zeros(4, 9), torch.tensor([0.1, 0.2, -0.3, 0.0]), 8, cfg, gen)
    assert flip.all() and steer.tolist() == pytest.approx([-0.1, -0.2, 0.3, 0.0])
    dec = torch.tensor([2, 3, 0, -1])  # LCL, LCR, AC, unknown
    assert D.augment_decisions(dec, flip).tolist() == [3, 2, 0, -1]
    assert D.augment_decisions(dec, torch.zeros(4, dtype=torch.bool)).tolist() == [2, 3, 0, -1]
    # augment() draws exactly what augment_view() draws: a two-space run's views are unchanged
    a = D.augment(images, torch.zeros(4, 9), torch.ones(4), 8, cfg, torch.Generator().manual_seed(3))
    b = D.augment_view(images, torch.zeros(4, 9), torch.ones(4), 8, cfg, torch.Generator().manual_seed(3))
    assert all(torch.equal(x, y) for x, y in zip(a, b[:3]))


def test_a_decision_run_trains_g_dec_keeps_codes_in_the_queue_and_checks_decisions(dec_set, tmp_path):
    from workbench.models.encoder_io import load_encoder

    r = tiny_recipe(tmp_path, dec_set, "dec", model__decision_dim=16, optim__epochs=3, data__val_max_queries=20,
                moco__lambda_dec=1.0)
    summary = train(r)
    metrics = read_metrics(tmp_path / "dec")
    steps = [m for m in metrics if "loss_dec" in m]
    assert len(steps) == summary["steps"] and all(np.isfinite(m["loss_dec"]) for m in steps)
    assert all(m["skipped_dec"] >= 0 for m in steps) and steps[-1]["pos_frac_dec"] > 0
    checks = [m for m in metrics if "val_agreement_k3_dec" in m]
    assert len(checks) == 3 and all(0.0 <= m["val_agreement_k3_dec"] <= 1.0 for m in checks)
    enc = load_encoder(tmp_path / "dec")
    assert enc.cfg.decision_dim == 16 and enc.cfg.token_dim == 2 * 32 + 16
    state = torch.load(sorted((tmp_path / "dec" / "checkpoints").glob("*.pt"))[-1], weights_only=False)
    queue = state["moco"]["queue_decision"]
    rows = D.load_contrastive_split(dec_set, "train")
    # a full queue (40 slots, 48 frames x 3 epochs went through) holds the known codes of this set and -1 only
    assert set(queue.tolist()) <= set(rows.decision.tolist()) and (queue >= 0).any()


def test_decision_dim_needs_a_decision_column(tmp_path):
    old = make_tiny_contrastive(tmp_path / "old")
    with pytest.raises(ConfigError, match="decision"):
        train(tiny_recipe(tmp_path, old, "x", model__decision_dim=8))


def test_quick_check_uses_the_heads_and_the_whole_token_for_decisions(dec_set):
    from workbench.train.encoder import quick_p_at_1

    b = D.load_contrastive_split(dec_set, "train")
    q = D.load_contrastive_split(dec_set, "val")
    rng = np.random.default_rng(0)

    def tokens(rows):  # act head = steer, acc head = brake, dec head = decision one-hot
        act = np.c_[np.cos(rows.steer), np.sin(rows.steer)]
        acc = np.c_[rows.brake_on, ~rows.brake_on].astype(float)
        dec = np.eye(7)[rows.decision + 1] * 5.0  # dominant: the whole token ranks by decision first
        return np.c_[act, acc, dec] + rng.normal(0, 1e-3, (len(rows), 11))

    m = quick_p_at_1(tokens(q), q, tokens(b), b, 0.04, head_dim=2)
    assert m["val_p_at_1_acc"] == 1.0 and m["val_p_at_1_dec"] == 1.0 and m["val_agreement_k3_dec"] == 1.0


def test_near_duplicates_are_the_records_that_repeat_their_previous_one():
    ego = np.zeros((6, 9), np.float32)
    ego[:, 8] = [5.0, 5.01, 5.02, 7.0, 7.0, 7.0]
    rows = D.FrameRows(ids=[str(i) for i in range(6)], images=[[]] * 6, ego=ego,
                       steer=np.float32([0.0, 0.0, 0.2, 0.0, 0.0, 0.0]), brake_on=np.array([0, 0, 0, 0, 0, 1], bool),
                       groups=["a", "a", "a", "b", "b", "b"], weight=np.ones(6, np.float32),
                       frame_index=np.array([0, 1, 2, 0, 1, 2]), dataset_dir="", split="train",
                       decision=np.array([4, 4, 4, 0, 1, 1]))
    # 1 repeats 0; 2 steers; 3 starts an episode; 4 changes decision; 5 brakes
    assert D.near_duplicate_mask(rows).tolist() == [False, True, False, False, False, False]
    rows.decision = None
    assert D.near_duplicate_mask(rows).tolist() == [False, True, False, False, True, False]


def test_dropping_near_duplicates_trains_on_fewer_records(tmp_path):
    root = make_tiny_contrastive(tmp_path / "con")
    for split in ("train", "val"):  # every odd frame repeats the labels and ego state of the frame before it
        rows = [json.loads(line) for line in (root / f"{split}.jsonl").read_text().splitlines()]
        for a, b in zip(rows[::2], rows[1::2]):
            b.update({k: a[k] for k in ("steer", "brake_on", "ego_state", "steer_bin")})
        (root / f"{split}.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    add_decisions(root)
    rows = D.load_contrastive_split(root, "train")
    dup = D.near_duplicate_mask(rows)
    assert dup.sum() == sum(1 for i in range(1, len(rows), 2) if rows.decision[i] == rows.decision[i - 1])
    summary = train(tiny_recipe(tmp_path, root, "dd", data__drop_near_duplicates=True, optim__epochs=1))
    assert summary["steps"] == int(np.ceil((len(rows) - dup.sum()) / 16)) < int(np.ceil(len(rows) / 16))
