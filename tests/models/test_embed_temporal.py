"""A temporal encoder (frames=2) embeds bank frames and live frames with the previous frame, as in training."""

import numpy as np
import pytest
import torch

from workbench.agent.memory import load_experiences
from workbench.logs.native import episode_folder_name, read_episode_dir
from workbench.logs.schema import ego_state_vector
from workbench.models.embed import FrameEmbedder, _read_rgb, bank_tokens, squash
from workbench.models.encoder import EncoderConfig, build_encoder
from workbench.models.encoder_io import Preprocess, embed_images, save_encoder

TINY = dict(backbone="vit_small", image_size_px=32, patch_size_px=8, vit_layers=1, vit_width=32, vit_heads=2,
            vit_mlp_dim=64, scene_dim=32, ego_dim=16, head_dim=16)


@pytest.fixture(scope="module")
def temporal_folder(tmp_path_factory):
    torch.manual_seed(0)
    enc = build_encoder(EncoderConfig(**TINY, frames=2))
    folder = tmp_path_factory.mktemp("enc2")
    save_encoder(enc, folder, Preprocess(crop_margin=0.1))
    return folder


def _manual(emb: FrameEmbedder, now_rgb, prev_rgb, ego, prev_ego):
    """The token from the stacked inputs training builds: this frame's channels, then the previous frame's;
    the ego vector plus the change of vx, vy, speed."""
    arr = np.concatenate([squash(now_rgb, emb.stored_px)[None], squash(prev_rgb, emb.stored_px)[None]], axis=1)[None]
    e = np.concatenate([ego, ego[6:9] - prev_ego[6:9]])[None].astype(np.float32)
    return embed_images(emb.encoder, torch.from_numpy(arr), e)[0]


def test_live_embedding_uses_the_previous_frame(temporal_folder):
    emb = FrameEmbedder.from_folder(temporal_folder)
    assert emb.frames == 2
    rng = np.random.default_rng(0)
    now, prev = (rng.integers(0, 255, (40, 60, 3), dtype=np.uint8) for _ in range(2))
    ego = np.array([0, 0, 0, 1, 0, 0, 9.0, 0.1, 9.0], np.float32)
    prev_ego = np.array([0, 0, 0, 1, 0, 0, 11.0, 0.0, 11.0], np.float32)
    tok = emb.embed([now], ego, prev_views=[prev], prev_ego=prev_ego)
    np.testing.assert_allclose(tok, _manual(emb, now, prev, ego, prev_ego), atol=1e-5)
    # without a previous frame (an episode's first) the frame is its own previous one
    np.testing.assert_allclose(emb.embed([now], ego), _manual(emb, now, now, ego, ego), atol=1e-5)
    assert np.abs(tok - emb.embed([now], ego)).max() > 1e-4  # the previous frame changes the token


def test_bank_tokens_pair_each_record_with_its_previous_frame(tiny_bundle_parts, temporal_folder):
    _, parts = tiny_bundle_parts
    exps = load_experiences(parts["memory"])[:6]
    emb = FrameEmbedder.from_folder(temporal_folder)
    got = bank_tokens(parts["memory"], emb, exps)
    ep_dir = parts["sim"] / episode_folder_name(exps[0].source_ref.episode_id)
    frames = sorted(read_episode_dir(ep_dir).frames, key=lambda f: f.index)
    pos = {f.index: i for i, f in enumerate(frames)}
    for row, e in enumerate(exps):
        if e.source_ref.episode_id != exps[0].source_ref.episode_id:
            continue
        f = frames[pos[e.source_ref.frame_index]]
        p = frames[max(pos[f.index] - 1, 0)]
        def img(fr, rec=e.id):
            return _read_rgb(next(iter(fr.cameras.values())).image_path, rec)

        want = _manual(emb, img(f), img(p), np.asarray(ego_state_vector(f), np.float32),
                       np.asarray(ego_state_vector(p), np.float32))
        np.testing.assert_allclose(got[row], want, atol=1e-5)
