"""SceneEncoder: token shape and normalisation, variants, local pretrained weights, frozen backbone."""

import pytest
import torch

from workbench.errors import ConfigError
from workbench.models.encoder import EncoderConfig, SceneEncoder, split_token

TINY = dict(image_size_px=32, patch_size_px=8, vit_layers=1, vit_width=32, vit_heads=2, vit_mlp_dim=64,
            scene_dim=48, ego_dim=16, head_dim=24)


@pytest.mark.parametrize("pooling,use_ego", [("max", True), ("attention", True), ("max", False)])
def test_token_is_two_l2_normalised_halves(pooling, use_ego):
    torch.manual_seed(0)
    enc = SceneEncoder(EncoderConfig(pooling=pooling, use_ego=use_ego, **TINY))
    tok = enc(torch.rand(3, 3, 32, 32), torch.rand(3, 9) if use_ego else None)
    assert tok.shape == (3, 48)
    act, acc = split_token(tok)
    assert torch.allclose(act.norm(dim=1), torch.ones(3), atol=1e-5)
    assert torch.allclose(acc.norm(dim=1), torch.ones(3), atol=1e-5)
    assert not torch.allclose(act, acc[:, :24])


def test_ego_changes_the_token_and_multi_camera_input_works():
    torch.manual_seed(0)
    enc = SceneEncoder(EncoderConfig(**TINY)).eval()
    x = torch.rand(2, 2, 3, 32, 32)  # two cameras
    e = torch.zeros(2, 9)
    e2 = e.clone()
    e2[:, 8] = 20.0
    assert enc(x, e).shape == (2, 48)
    assert not torch.allclose(enc(x, e), enc(x, e2))
    with pytest.raises(ValueError, match="ego"):
        enc(x, None)


def test_resnet_backbone_gives_tokens():
    enc = SceneEncoder(EncoderConfig(backbone="resnet18", image_size_px=64, scene_dim=32, ego_dim=16, head_dim=16))
    assert enc(torch.rand(2, 3, 64, 64), torch.rand(2, 9)).shape == (2, 32)


def test_pretrained_backbone_from_local_safetensors_and_state_dict(tmp_path):
    from safetensors.torch import save_file

    torch.manual_seed(1)
    src = SceneEncoder(EncoderConfig(**TINY))
    sd = {k: v.contiguous() for k, v in src.backbone.net.state_dict().items()}
    save_file(sd, str(tmp_path / "model.safetensors"))
    torch.save({"state_dict": sd}, tmp_path / "vit.pth")
    torch.manual_seed(2)
    for path in (tmp_path / "model.safetensors", tmp_path / "vit.pth", tmp_path):
        enc = SceneEncoder(EncoderConfig(pretrained=str(path), **TINY))
        for k, v in enc.backbone.net.state_dict().items():
            assert torch.equal(v, sd[k]), k
    with pytest.raises(ConfigError, match="do not fit"):
        SceneEncoder(EncoderConfig(pretrained=str(tmp_path / "vit.pth"), **{**TINY, "vit_width": 64}))
    with pytest.raises(ConfigError, match="no such"):
        SceneEncoder(EncoderConfig(pretrained=str(tmp_path / "missing.safetensors"), **TINY))


def test_pretrained_vit_position_embedding_is_interpolated(tmp_path):
    from safetensors.torch import save_file

    src = SceneEncoder(EncoderConfig(**TINY))
    save_file({k: v.contiguous() for k, v in src.backbone.net.state_dict().items()}, str(tmp_path / "w.safetensors"))
    enc = SceneEncoder(EncoderConfig(pretrained=str(tmp_path / "w.safetensors"), **{**TINY, "image_size_px": 48}))
    assert enc.backbone.net.encoder.pos_embedding.shape[1] == 1 + 36
    assert enc(torch.rand(1, 3, 48, 48), torch.rand(1, 9)).shape == (1, 48)


def test_frozen_backbone_does_not_train():
    torch.manual_seed(0)
    enc = SceneEncoder(EncoderConfig(freeze_backbone=True, **TINY)).train()
    before = {k: v.clone() for k, v in enc.backbone.state_dict().items()}
    opt = torch.optim.SGD([p for p in enc.parameters() if p.requires_grad], lr=0.5)
    enc(torch.rand(4, 3, 32, 32), torch.rand(4, 9)).sum().backward()
    opt.step()
    assert not enc.backbone.training
    assert all(torch.equal(v, before[k]) for k, v in enc.backbone.state_dict().items())
    assert enc.g_act[0].weight.grad is not None


def test_bad_config_is_an_error():
    with pytest.raises(ConfigError, match="backbone"):
        EncoderConfig(backbone="vit_huge").validate()
    with pytest.raises(ConfigError, match="multiple"):
        EncoderConfig(image_size_px=100, patch_size_px=16).validate()


def test_two_frame_encoder_takes_stacked_channels_and_previous_velocities(tmp_path):
    from safetensors.torch import save_file

    torch.manual_seed(0)
    enc = SceneEncoder(EncoderConfig(frames=2, **TINY)).eval()
    assert enc.backbone.net.conv_proj.in_channels == 6 and enc.ego[0].in_features == 12
    x, e = torch.rand(2, 6, 32, 32), torch.rand(2, 12)
    x2 = x.clone()
    x2[:, 3:] = 0.0  # another previous frame
    e2 = e.clone()
    e2[:, 11] += 5.0  # another previous speed
    assert enc(x, e).shape == (2, 48)
    assert not torch.allclose(enc(x, e), enc(x2, e)) and not torch.allclose(enc(x, e), enc(x, e2))
    # RGB weights of a 1-frame backbone load into a 2-frame one, tiled over the frames and halved
    src = SceneEncoder(EncoderConfig(**TINY))
    w = src.backbone.net.conv_proj.weight
    save_file({k: v.contiguous() for k, v in src.backbone.net.state_dict().items()}, str(tmp_path / "m.safetensors"))
    two = SceneEncoder(EncoderConfig(frames=2, pretrained=str(tmp_path / "m.safetensors"), **TINY))
    got = two.backbone.net.conv_proj.weight
    assert torch.allclose(got[:, :3], w / 2) and torch.allclose(got[:, 3:], w / 2)
    with pytest.raises(ConfigError, match="frames"):
        SceneEncoder(EncoderConfig(frames=3, **TINY))


@pytest.mark.parametrize("backbone,size", [("vit_small", 32), ("resnet18", 64)])
def test_flatten_pooling_keeps_the_patch_layout(backbone, size):
    from workbench.models.encoder import n_patches

    torch.manual_seed(0)
    cfg = EncoderConfig(backbone=backbone, pooling="flatten", **{**TINY, "image_size_px": size})
    enc = SceneEncoder(cfg).eval()
    x = torch.rand(2, 3, size, size)
    assert enc.patch_features(x).shape[1] == n_patches(cfg)
    assert enc(x, torch.rand(2, 9)).shape == (2, 48)
    assert enc(torch.rand(2, 2, 3, size, size), torch.rand(2, 9)).shape == (2, 48)  # two cameras
    # the same patch features in another order give another token: position matters
    p = enc.patch_features(x)
    e = torch.rand(2, 9)
    assert not torch.allclose(enc.from_patches(p, e), enc.from_patches(p.flip(1), e))
