"""The optional decision space: the g_dec head, its token slices, the queue's decision codes and the DEC loss."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from workbench.agent.positives import dec_positive_mask, decision_codes, mirror_decision_codes
from workbench.errors import ConfigError
from workbench.models.encoder import EncoderConfig, SceneEncoder, split_token, token_slices
from workbench.models.moco import KeySet, MoCo, MoCoConfig, labelled_contrastive_loss

TINY = dict(image_size_px=32, patch_size_px=8, vit_layers=1, vit_width=32, vit_heads=2, vit_mlp_dim=64,
            scene_dim=48, ego_dim=16, head_dim=24)


def test_decision_dim_zero_keeps_the_two_space_encoder_exactly():
    torch.manual_seed(0)
    plain = SceneEncoder(EncoderConfig(**TINY))
    torch.manual_seed(0)
    zero = SceneEncoder(EncoderConfig(decision_dim=0, **TINY))
    assert list(plain.state_dict()) == list(zero.state_dict())
    assert all(torch.equal(a, b) for a, b in zip(plain.state_dict().values(), zero.state_dict().values()))
    assert not any(k.startswith("g_dec.") for k in zero.state_dict())
    assert zero.cfg.token_dim == 48


def test_decision_head_is_a_third_l2_normalised_slice():
    torch.manual_seed(0)
    enc = SceneEncoder(EncoderConfig(decision_dim=16, **TINY)).eval()
    assert enc.cfg.token_dim == 2 * 24 + 16
    tok = enc(torch.rand(3, 3, 32, 32), torch.rand(3, 9))
    assert tok.shape == (3, 64)
    act, acc, dec = split_token(tok, head_dim=24)
    assert (act.shape[1], acc.shape[1], dec.shape[1]) == (24, 24, 16)
    for part in (act, acc, dec):
        assert torch.allclose(part.norm(dim=1), torch.ones(3), atol=1e-5)
    # The whole token has norm sqrt(3): its cosine is the mean of the three spaces' cosines.
    assert torch.allclose(tok.norm(dim=1), torch.full((3,), 3 ** 0.5), atol=1e-5)
    assert {k.split(".")[0] for k in enc.state_dict()} >= {"g_act", "g_acc", "g_dec"}
    assert token_slices(24, 64) == {"act": slice(0, 24), "acc": slice(24, 48), "dec": slice(48, 64)}
    assert token_slices(24, 48) == {"act": slice(0, 24), "acc": slice(24, 48)}
    with pytest.raises(ConfigError):
        EncoderConfig(decision_dim=-1).validate()


def test_decision_codes_masks_and_mirror():
    codes = decision_codes(["AC", None, "LCL", "LCR", "nonsense", "STOP"])
    assert codes.tolist() == [0, -1, 2, 3, -1, 5]
    assert mirror_decision_codes(codes).tolist() == [0, -1, 3, 2, -1, 5]
    pos, neg = dec_positive_mask([0, -1, 2], [0, 2, -1])
    assert pos.tolist() == [[True, False, False], [False, False, False], [False, True, False]]
    assert neg.tolist() == [[False, True, False], [False, False, False], [True, False, False]]


def _encoder_pair(d=4):
    class Lin(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.w = torch.nn.Linear(d, 3 * d)

        def forward(self, x):
            return self.w(x)

    return Lin()


def test_queue_keeps_decision_codes_in_fifo_order():
    moco = MoCo(_encoder_pair(), dim=12, queue_size=5, momentum=0.9, decisions=True)
    assert moco.queue_decision.tolist() == [-1] * 5  # empty slots: unknown
    x = torch.randn(3, 4)
    moco((x,), (x,), torch.zeros(3), torch.zeros(3, dtype=torch.bool), k_decision=torch.tensor([0, 4, -1]))
    assert moco.queue_decision.tolist() == [0, 4, -1, -1, -1]
    _, keys = moco((x,), (x,), torch.zeros(3), torch.zeros(3, dtype=torch.bool), k_decision=torch.tensor([5, 1, 2]))
    # the key set: this batch's codes, then the queue as it was before this step's enqueue
    assert keys.decision.tolist() == [5, 1, 2, 0, 4, -1, -1, -1]
    assert moco.queue_decision.tolist() == [2, 4, -1, 5, 1]  # wrapped around the ring
    assert "queue_decision" in moco.state_dict()
    with pytest.raises(ValueError, match="k_decision"):
        moco((x,), (x,), torch.zeros(3), torch.zeros(3, dtype=torch.bool))
    assert "queue_decision" not in MoCo(_encoder_pair(), dim=12, queue_size=5).state_dict()


def _tokens(n, h=4, d=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    parts = [F.normalize(torch.randn(n, w, generator=g, dtype=torch.float64), dim=1) for w in (h, h, d)]
    return torch.cat(parts, dim=1)


def test_decision_loss_is_the_paper_loss_on_the_tail_and_masked_labels_give_no_gradient():
    h = 4
    q = _tokens(4, h, seed=1).requires_grad_(True)
    keys = _tokens(6, h, seed=2)
    ks = KeySet(keys, torch.zeros(6, dtype=torch.float64), torch.zeros(6, dtype=torch.bool),
                torch.ones(6, dtype=torch.bool), decision=torch.tensor([0, 0, 1, 1, -1, 4]))
    q_dec = torch.tensor([0, -1, 1, -1])
    cfg = MoCoConfig(temperature=0.5, sigma_act=0.04, lambda_act=0.0, lambda_acc=0.0, lambda_dec=1.0)
    loss, stats = labelled_contrastive_loss(q, torch.zeros(4, dtype=torch.float64), torch.zeros(4, dtype=torch.bool),
                                            ks, cfg, head_dim=h, q_decision=q_dec)
    # direct: queries 0 and 2, positives same code, negatives known other codes (key 4 is unknown: neither)
    qd, kd = q[:, 2 * h:].detach(), keys[:, 2 * h:]
    expect = []
    for i, pos in ((0, [0, 1]), (2, [2, 3])):
        neg = [j for j in (0, 1, 2, 3, 5) if j not in pos]
        sp = sum(torch.exp(qd[i] @ kd[j] / 0.5) for j in pos)
        sn = sum(torch.exp(qd[i] @ kd[j] / 0.5) for j in neg)
        expect.append(float(-torch.log(sp / sn)))
    assert stats["loss_dec"] == pytest.approx(np.mean(expect), abs=1e-9)
    assert stats["skipped_dec"] == 2 and float(loss.detach()) == pytest.approx(np.mean(expect), abs=1e-9)
    loss.backward()
    assert torch.all(q.grad[[1, 3]] == 0)  # unknown decisions: no gradient at all
    assert q.grad[0, 2 * h:].abs().sum() > 0 and torch.all(q.grad[:, :2 * h] == 0)  # only the tail trains


def test_a_decision_token_needs_decision_labels():
    q, keys = _tokens(2), _tokens(3)
    ks = KeySet(keys, torch.zeros(3), torch.zeros(3, dtype=torch.bool), torch.ones(3, dtype=torch.bool))
    with pytest.raises(ValueError, match="decision"):
        labelled_contrastive_loss(q, torch.zeros(2), torch.zeros(2, dtype=torch.bool), ks, MoCoConfig(), head_dim=4)
    with pytest.raises(ConfigError):
        MoCoConfig(lambda_dec=-1).validate()


def test_ego_only_decision_head_ignores_the_image_and_the_folder_round_trips(tmp_path):
    from workbench.models.embed import FrameEmbedder
    from workbench.models.encoder_io import Preprocess, load_encoder, save_encoder

    torch.manual_seed(0)
    enc = SceneEncoder(EncoderConfig(decision_dim=8, decision_input="ego", **TINY)).eval()
    e = torch.rand(2, 9)
    a, b = enc(torch.rand(2, 3, 32, 32), e), enc(torch.rand(2, 3, 32, 32), e)
    assert torch.allclose(a[:, 48:], b[:, 48:], atol=1e-6) and not torch.allclose(a[:, :48], b[:, :48])
    save_encoder(enc, tmp_path / "enc", Preprocess())
    back = load_encoder(tmp_path / "enc")
    assert back.cfg.decision_dim == 8 and back.cfg.decision_input == "ego"
    assert torch.allclose(back(torch.zeros(1, 3, 32, 32), e[:1]), enc(torch.zeros(1, 3, 32, 32), e[:1]), atol=1e-6)
    assert FrameEmbedder.from_folder(tmp_path / "enc").dim == 56  # the bundle and the runner see the new width
    with pytest.raises(ConfigError):
        EncoderConfig(decision_dim=8, decision_input="ego", use_ego=False).validate()
