"""Shared fixtures: paths of the committed fixtures, a small synthetic native log, and the tiny models of
:mod:`workbench.testing` (each built once per test run, session-scoped, into a temporary folder)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

REPO = Path(__file__).resolve().parents[1]
FIXTURES = REPO / "tests" / "fixtures"


@pytest.fixture(scope="session")
def fixtures_dir() -> Path:
    return FIXTURES


def make_episode(episode_id: str = "ep0", n: int = 6, *, image_size: tuple[int, int] = (64, 48), seed: int = 0,
                 steer: list[float] | None = None, brake_on: list[bool] | None = None):
    """A synthetic episode at 2 Hz with one front camera (images returned separately as arrays)."""
    from workbench.logs.schema import Box2D, Box3D, Camera, Controls, Ego, Episode, Frame, Object

    rng = np.random.default_rng(seed)
    w, h = image_size
    frames, images = [], {}
    for i in range(n):
        s = steer[i] if steer else float(rng.uniform(-0.3, 0.3))
        b = brake_on[i] if brake_on else bool(i % 3 == 0)
        speed = 5.0 + i
        f = Frame(
            episode_id=episode_id, index=i, timestamp_us=1_000_000 + i * 500_000, token=f"{episode_id}-{i}",
            cameras={"CAM_FRONT": Camera("CAM_FRONT", f"CAM_FRONT/{i:06d}.png", w, h,
                                         intrinsics=[[50.0, 0, w / 2], [0, 50.0, h / 2], [0, 0, 1]])},
            ego=Ego(position=(i * 2.5, 0.0, 0.0), heading=0.0, speed=speed, velocity=(speed, 0.0),
                    acceleration=(1.0, 0.0), yaw_rate=0.0),
            controls=Controls(steer=s, throttle=0.0 if b else 0.4, brake=0.6 if b else 0.0, brake_on=b),
            command="LANE_FOLLOW",
            objects=[Object(track_id="car-1", category="car", box=Box3D((12.0, 1.0, 0.8), (4.5, 1.9, 1.6), 0.1),
                            velocity=(3.0, 0.0), attributes=["vehicle.moving"],
                            boxes_2d={"CAM_FRONT": Box2D((10.0, 12.0, 30.5, 40.0), 1.0, 12.0)},
                            distance=12.04, lane_relation="ego_lane", source_category="vehicle.car")],
            meta_action="IDLE", extras={"lane_index": 1},
        )
        frames.append(f)
        images[i] = {"CAM_FRONT": rng.integers(0, 255, (h, w, 3), dtype=np.uint8)}
    return Episode(episode_id, "native", "synthetic-town", 2.0, frames, split=None, extras={"note": "synthetic"}), images


@pytest.fixture
def native_log(tmp_path: Path) -> Path:
    """A native-format folder with two synthetic episodes."""
    from workbench.logs.native import write_episode

    root = tmp_path / "native"
    for k in range(2):
        ep, images = make_episode(f"ep{k}", seed=k)
        write_episode(ep, root, images=images)
    return root


@pytest.fixture
def episode_factory():
    """``episode_factory(episode_id, n, ...) -> (Episode, {index: {camera: RGB array}})``."""
    return make_episode


@pytest.fixture(scope="session")
def tiny_qwen25vl_processor_dir(tmp_path_factory) -> Path:
    """A tiny Qwen2.5-VL processor folder (tokenizer + image processor, pixel bounds 56²..448²)."""
    from workbench.testing.tiny_models import build_tiny_qwen25vl_processor

    out = tmp_path_factory.mktemp("tiny_qwen25vl_processor")
    build_tiny_qwen25vl_processor(out, min_pixels=56 * 56, max_pixels=448 * 448)
    return out


@pytest.fixture(scope="session")
def tiny_qwen25vl_dir(tmp_path_factory) -> Path:
    """A random-weight tiny Qwen2.5-VL model + processor folder (pixel bounds 56²..112²: 16 tokens per image)."""
    from workbench.testing.tiny_models import build_tiny_qwen25vl_model

    out = tmp_path_factory.mktemp("tiny_qwen25vl")
    build_tiny_qwen25vl_model(out, min_pixels=56 * 56, max_pixels=112 * 112)
    return out


@pytest.fixture(scope="session")
def tiny_causal_lm_dir(tmp_path_factory) -> Path:
    """A random-weight tiny Qwen2 causal LM + ChatML tokenizer folder (AutoModelForCausalLM / AutoTokenizer)."""
    from workbench.testing.tiny_models import build_tiny_causal_lm

    out = tmp_path_factory.mktemp("tiny_causal_lm")
    build_tiny_causal_lm(out)
    return out


@pytest.fixture(scope="session")
def tiny_vit_dir(tmp_path_factory) -> Path:
    """A random-weight tiny torchvision ViT (2 layers, width 64, 32 px) as config.json + model.safetensors."""
    from workbench.testing.tiny_vision import build_tiny_vit

    out = tmp_path_factory.mktemp("tiny_vit")
    build_tiny_vit(out)
    return out


@pytest.fixture(scope="session")
def tiny_bundle_parts(tmp_path_factory):
    """``(bundle folder, {sim, memory, contrastive, encoder, llm})``: a real export bundle of tiny parts
    (:mod:`workbench.testing.tiny_bundle`). Tests that change a bundle copy it first."""
    from workbench.testing.tiny_bundle import build_tiny_bundle

    return build_tiny_bundle(tmp_path_factory.mktemp("tiny_bundle"))
