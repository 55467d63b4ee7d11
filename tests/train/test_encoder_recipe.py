"""The scene-encoder recipe on a tiny learnable set: loss falls, P@1 beats chance, exact resume, augmentation."""


import numpy as np
import pytest
import torch

from workbench.data import parse_data_ref
from workbench.models.encoder_io import temporal_inputs
from workbench.testing.tiny_contrastive import make_tiny_contrastive, tiny_recipe
from workbench.train import data as D
from workbench.train.harness import read_metrics, train


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory):
    return make_tiny_contrastive(tmp_path_factory.mktemp("tiny") / "con")


@pytest.fixture(scope="module")
def trained(tiny_set, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("runs")
    summary = train(tiny_recipe(tmp, tiny_set, "fit", optim__epochs=8))
    return summary, tmp / "fit"


def test_loss_falls_and_retrieval_beats_chance(trained, tiny_set):
    from workbench.models.encoder_io import embed_images, load_encoder
    from workbench.train.encoder import quick_p_at_1

    summary, run_dir = trained
    losses = [m["loss"] for m in read_metrics(run_dir) if "loss" in m]
    assert len(losses) == summary["steps"] == 8 * 3
    assert np.mean(losses[-4:]) < np.mean(losses[:4]) - 0.3
    assert (run_dir / "encoder.safetensors").exists() and (run_dir / "config.yaml").exists()
    enc = load_encoder(run_dir)
    q, b = D.load_contrastive_split(tiny_set, "val"), D.load_contrastive_split(tiny_set, "train")
    qt = embed_images(enc, D.decode_images(q, 32), q.ego)
    bt = embed_images(enc, D.decode_images(b, 32), b.ego)
    p = quick_p_at_1(qt, q, bt, b, 0.04)
    chance_act = np.mean(np.abs(q.steer[:, None] - b.steer[None, :]) < 0.04)
    chance_acc = np.mean(q.brake_on[:, None] == b.brake_on[None, :])
    assert p["val_p_at_1_act"] > chance_act + 0.2
    assert p["val_p_at_1_acc"] > chance_acc + 0.2


def test_resumed_run_equals_uninterrupted_run(tiny_set, tmp_path):
    full = train(tiny_recipe(tmp_path, tiny_set, "full", optim__epochs=2))
    part = tiny_recipe(tmp_path, tiny_set, "part", optim__epochs=2)
    part["run"]["max_steps"] = 4  # stops mid-epoch 2 (3 batches per epoch)
    train(part)
    part["run"]["max_steps"] = 0
    resumed = train(part)
    a = [(m["step"], m["loss"]) for m in read_metrics(tmp_path / "full")]
    b = [(m["step"], m["loss"]) for m in read_metrics(tmp_path / "part")]
    assert resumed["steps"] == full["steps"] == 6
    assert [s for s, _ in b] == [1, 2, 3, 4, 5, 6]
    assert [s for s, _ in a] == [s for s, _ in b]
    assert [v for _, v in b] == pytest.approx([v for _, v in a], abs=1e-6)
    from safetensors.torch import load_file

    wa, wb = load_file(str(tmp_path / "full" / "encoder.safetensors")), load_file(str(tmp_path / "part" / "encoder.safetensors"))
    assert all(torch.allclose(wa[k], wb[k], atol=1e-6) for k in wa)


def test_flip_negates_steer_and_swaps_left_right_in_the_ego_vector():
    gen = torch.Generator().manual_seed(0)
    images = torch.zeros(2, 1, 3, 10, 10, dtype=torch.uint8)
    images[:, :, :, :, :3] = 255  # bright left edge
    ego = torch.tensor([[1, 0, 0, 0, 1, 0, 5.0, 1.5, 5.2], [0, 1, 0, 0, 0, 1, 3.0, -0.5, 3.0]])
    steer = torch.tensor([0.3, -0.1])
    cfg = D.AugmentConfig(crop_margin=0.0, brightness=0.0, contrast=0.0, saturation=0.0, flip_prob=1.0)
    x, e, s = D.augment(images, ego, steer, 10, cfg, gen)
    assert s.tolist() == pytest.approx([-0.3, 0.1])
    assert e[0].tolist() == pytest.approx([0, 1, 0, 0, 0, 1, 5.0, -1.5, 5.2])
    assert e[1].tolist() == pytest.approx([1, 0, 0, 0, 1, 0, 3.0, 0.5, 3.0])
    assert x[..., -3:].min() == 1.0 and x[..., :3].max() == 0.0  # the bright edge moved right
    keep = D.AugmentConfig(flip_prob=0.0)
    x2, e2, s2 = D.augment(images.repeat(1, 1, 1, 1, 1), ego, steer, 8, keep, gen)
    assert x2.shape == (2, 1, 3, 8, 8) and torch.equal(e2, ego) and torch.equal(s2, steer)


def test_relative_image_paths_resolve_against_the_dataset(tiny_set):
    rows = D.load_contrastive_split(tiny_set, "train")
    assert rows.images[0][0].startswith(str(tiny_set)) and len(set(rows.groups)) == 4
    assert parse_data_ref(f"{tiny_set}:val", "train") == (str(tiny_set), "val")
    assert parse_data_ref(str(tiny_set), "train") == (str(tiny_set), "train")


def test_rank_batches_cover_the_epoch_with_equal_counts():
    order = torch.arange(11)
    b0, b1 = D.rank_batches(order, 4, 0, 2), D.rank_batches(order, 4, 1, 2)
    assert len(b0) == len(b1) == 2 and all(len(b) > 0 for b in b0 + b1)
    assert set(torch.cat(b0 + b1).tolist()) == set(range(11))


def test_frozen_backbone_trains_on_cached_patch_features(tiny_set, tmp_path):
    from workbench.models.encoder import SceneEncoder
    from workbench.models.encoder_io import load_encoder

    r = tiny_recipe(tmp_path, tiny_set, "frozen", model__freeze_backbone=True, optim__epochs=2)
    summary = train(r)
    run_dir = tmp_path / "frozen"
    cache = np.load(run_dir / "cache" / "patches-train.npy")
    assert cache.shape == (48, 16, 32) and cache.dtype == np.float16  # 48 frames, (32/8)^2 patches, width 32
    enc = load_encoder(run_dir)
    torch.manual_seed(0)  # the run's seed: the backbone it started from
    init = SceneEncoder(enc.cfg)
    assert all(torch.equal(v, init.backbone.state_dict()[k]) for k, v in enc.backbone.state_dict().items())
    assert not torch.equal(enc.g_act[0].weight, init.g_act[0].weight)
    assert summary["steps"] == 6


def test_previous_rows_and_two_frame_inputs(tiny_set):
    rows = D.load_contrastive_split(tiny_set, "train")
    prev = rows.prev_index
    groups = np.asarray(rows.groups)
    for i, p in enumerate(prev):
        first = rows.frame_index[i] == rows.frame_index[groups == groups[i]].min()
        assert groups[p] == groups[i] and rows.frame_index[p] == rows.frame_index[i] - (0 if first else 1)
    images = torch.arange(len(rows), dtype=torch.uint8).view(-1, 1, 1, 1, 1).expand(-1, 1, 3, 4, 4).contiguous()
    idx = np.array([0, 5, 13])
    ims, ego = temporal_inputs(images, rows.ego, idx, prev, 2)
    assert ims.shape == (3, 1, 6, 4, 4) and ego.shape == (3, 12)
    assert ims[:, 0, 0, 0, 0].tolist() == idx.tolist() and ims[:, 0, 3, 0, 0].tolist() == prev[idx].tolist()
    assert np.allclose(ego[:, 9:].numpy(), rows.ego[idx, 6:9] - rows.ego[prev[idx], 6:9])
    again = temporal_inputs(ims, ego.numpy(), np.arange(3), None, 2)  # already stacked: passes through
    assert torch.equal(again[0], ims) and torch.equal(again[1], ego)
    with pytest.raises(Exception, match="previous rows"):
        temporal_inputs(images, rows.ego, idx, None, 2)
    one_ims, one_ego = temporal_inputs(images, rows.ego, idx, None, 1)
    assert one_ims.shape == (3, 1, 3, 4, 4) and one_ego.shape == (3, 9)
    # augmentation crops, jitters and flips both stacked frames alike; a flip negates both lateral velocities
    gen = torch.Generator().manual_seed(0)
    cfg = D.AugmentConfig(crop_margin=0.0, flip_prob=1.0)
    pair = torch.randint(0, 255, (2, 1, 3, 6, 6), dtype=torch.uint8).repeat(1, 1, 2, 1, 1)
    x, e, _ = D.augment(pair, ego[:2], torch.zeros(2), 6, cfg, gen)
    assert x.shape == (2, 1, 6, 6, 6) and torch.allclose(x[:, :, :3], x[:, :, 3:])
    assert torch.allclose(e[:, [7, 10]], -ego[:2, [7, 10]])


def test_two_frame_recipe_trains_and_evaluates(tiny_set, tmp_path):
    from workbench.evaluate.retrieval import RetrievalEvalConfig, evaluate_retrieval
    from workbench.models.encoder_io import load_encoder

    summary = train(tiny_recipe(tmp_path, tiny_set, "two", model__frames=2, optim__epochs=2))
    assert summary["steps"] == 6
    enc = load_encoder(tmp_path / "two")
    assert enc.cfg.frames == 2
    r = evaluate_retrieval(RetrievalEvalConfig(bank=f"{tiny_set}:train", queries=f"{tiny_set}:val",
                                               encoders=[str(tmp_path / "two")], out=str(tmp_path / "ev"),
                                               baselines=["ego", "ego_prev", "untrained"], tsne=False))
    assert {"ego", "ego_prev", "untrained", "two"} <= set(r["methods"])


def test_holdout_mask_holds_whole_episodes_out_in_a_fixed_order():
    from workbench.errors import ConfigError

    groups = [f"sim/ep{i // 5}" for i in range(50)]  # 10 episodes x 5 rows
    mask = D.holdout_mask(groups, 0.2)
    held = {g for g, h in zip(groups, mask) if h}
    assert len(held) == 2 and mask.sum() == 10
    assert all(mask[i] == (groups[i] in held) for i in range(50))
    assert (D.holdout_mask(groups[::-1], 0.2)[::-1] == mask).all()  # not a function of the row order
    assert D.holdout_mask(groups, 0.01).sum() == 5  # at least one episode ...
    assert D.holdout_mask(groups, 0.99).sum() == 45  # ... and one kept
    with pytest.raises(ConfigError, match="episode"):
        D.holdout_mask(["sim/ep0"] * 3, 0.5)


def _selecting(tmp, data, name, **over):
    return tiny_recipe(tmp, data, name, optim__epochs=4, data__holdout_episodes=0.5, data__select_by="acc",
                   data__val_max_queries=100, **over)


def test_select_by_makes_the_best_holdout_epoch_the_runs_encoder(tiny_set, tmp_path):
    from safetensors.torch import load_file

    from workbench.errors import ConfigError

    summary = train(_selecting(tmp_path, tiny_set, "sel"))
    run = tmp_path / "sel"
    # 2 of the 4 training episodes are held out: 24 rows, 2 batches of 16 per epoch (3 with all 48 rows)
    assert summary["holdout_episodes"] == 2 and summary["steps"] == 4 * 2
    checks = [m for m in read_metrics(run) if "val_p_at_1_acc" in m]
    assert [m["epoch"] for m in checks] == [1, 2, 3, 4]
    scores = [m["val_p_at_1_acc"] for m in checks]
    assert summary["selected_epoch"] == int(np.argmax(scores)) + 1
    assert summary["selected_score"] == pytest.approx(max(scores))
    final, best, last = (load_file(str(p / "encoder.safetensors")) for p in (run, run / "best", run / "last"))
    assert all(torch.equal(final[k], best[k]) for k in final)
    if summary["selected_epoch"] != 4:
        assert any(not torch.equal(final[k], last[k]) for k in final)
    with pytest.raises(ConfigError, match="holdout_episodes"):  # selecting on val_split would tune on the test
        train(tiny_recipe(tmp_path, tiny_set, "bad", data__select_by="acc", data__val_max_queries=100))


def test_select_by_survives_a_resume(tiny_set, tmp_path):
    from safetensors.torch import load_file

    full = train(_selecting(tmp_path, tiny_set, "full"))
    part = _selecting(tmp_path, tiny_set, "part")
    part["run"]["max_steps"] = 5  # stops in epoch 3, after two checks
    train(part)
    part["run"]["max_steps"] = 0
    resumed = train(part)
    assert (resumed["selected_epoch"], resumed["selected_score"]) == (full["selected_epoch"], full["selected_score"])
    wa, wb = (load_file(str(tmp_path / n / "encoder.safetensors")) for n in ("full", "part"))
    assert all(torch.allclose(wa[k], wb[k], atol=1e-6) for k in wa)
